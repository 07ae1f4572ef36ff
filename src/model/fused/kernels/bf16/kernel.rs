//! Which kernel computes the bf16 products and with how many terms, and the load-time
//! setting (per thread, for the time of a network's construction) that makes every weight
//! matrix loaded prepare itself for them.

use super::detect::{amx_available, avx512_bf16_available};
use super::rounding::Part;

/// Which kernel computes the bf16 products. All three compute the same sums of the same
/// exact products (a product of two bf16 values is exact in f32) and differ only in the
/// order of the f32 additions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum Bf16Kernel {
    /// Intel AMX tiles (`tdpbf16ps`), f32 accumulation.
    Amx,
    /// AVX512-BF16 vector instructions (`vdpbf16ps`) on the same operand layouts as
    /// [`Bf16Kernel::Amx`], f32 accumulation: AMD Zen 4 and later, Intel Cooper Lake.
    Avx512Bf16,
    /// Operands rounded to bf16, products in f32 through the ordinary matrix product, on
    /// any CPU.
    Emulated,
}

impl Bf16Kernel {
    /// The fastest kernel this machine runs: AMX where the CPU has AMX-BF16 and AMX-TILE
    /// and the operating system granted the tile state, else AVX512-BF16 where the CPU
    /// has it, else the emulation.
    pub fn best() -> Self {
        if amx_available() {
            Bf16Kernel::Amx
        } else if avx512_bf16_available() {
            Bf16Kernel::Avx512Bf16
        } else {
            Bf16Kernel::Emulated
        }
    }

    /// Whether this kernel runs on this machine (the emulation runs everywhere).
    pub fn is_available(self) -> bool {
        match self {
            Bf16Kernel::Amx => amx_available(),
            Bf16Kernel::Avx512Bf16 => avx512_bf16_available(),
            Bf16Kernel::Emulated => true,
        }
    }

    /// The kernel's name as the CLI, the Python package and the kernel report spell it:
    /// `amx`, `avx512-bf16` or `emulated`.
    pub fn name(self) -> &'static str {
        match self {
            Bf16Kernel::Amx => "amx",
            Bf16Kernel::Avx512Bf16 => "avx512-bf16",
            Bf16Kernel::Emulated => "emulated",
        }
    }

    /// The kernel named `name` ([`Bf16Kernel::name`]), if any.
    pub fn from_name(name: &str) -> Option<Self> {
        [
            Bf16Kernel::Amx,
            Bf16Kernel::Avx512Bf16,
            Bf16Kernel::Emulated,
        ]
        .into_iter()
        .find(|k| k.name() == name)
    }
}

thread_local! {
    /// The kernel for which the convolutions built on this thread prepare bf16 weights
    /// (`None`: f32 products), set by [`with_bf16_weights`] for the time of a load.
    static LOADING: std::cell::Cell<Option<(Bf16Kernel, Terms)>> =
        const { std::cell::Cell::new(None) };
}

/// Runs `build` (the construction of a network) so that every weight matrix it loads is
/// also prepared for bf16 products by `kernel` with `terms` (`None`: f32 products only,
/// the default). The setting covers this thread for the time of the call; construction
/// is sequential.
pub fn with_bf16_weights<R>(bf16: Option<(Bf16Kernel, Terms)>, build: impl FnOnce() -> R) -> R {
    struct Restore(Option<(Bf16Kernel, Terms)>);
    impl Drop for Restore {
        fn drop(&mut self) {
            LOADING.set(self.0);
        }
    }
    let _restore = Restore(LOADING.replace(bf16));
    build()
}

/// The kernel and terms set by an enclosing [`with_bf16_weights`], if any.
pub fn bf16_weights_kernel() -> Option<(Bf16Kernel, Terms)> {
    LOADING.get()
}

/// How many bf16 products stand for one f32 product.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Terms {
    /// `hi(a) hi(b)`: both operands rounded to bf16 (8 significant bits).
    One,
    /// `hi(a) hi(b) + hi(a) lo(b) + lo(a) hi(b)`: each operand as the sum of two bf16
    /// values (16 significant bits), the product's terms down to `2^-16` of it; the
    /// dropped `lo(a) lo(b)` is below `2^-16` of the product.
    Three,
}

impl Terms {
    /// The parts of the left and of the right operand, section by section along `K`: the
    /// product is the sum over sections of `part_a(A) part_b(B)`.
    pub(super) fn parts(self) -> (&'static [Part], &'static [Part]) {
        match self {
            Terms::One => (&[Part::Hi], &[Part::Hi]),
            Terms::Three => (
                &[Part::Hi, Part::Hi, Part::Lo],
                &[Part::Hi, Part::Lo, Part::Hi],
            ),
        }
    }
}

impl Terms {
    /// The tile layout of the same terms: the weight's sections, the activation's
    /// sections, and the sweeps along `K` as `(first weight section, sections)`, each
    /// sweep pairing weight sections from its first with the activation's from section 0.
    /// Three terms convert `hi(x)` once: `[hi(w), hi(w)] . [hi(x), lo(x)]`, then
    /// `[lo(w)] . [hi(x)]`.
    pub(super) fn tile_parts(
        self,
    ) -> (&'static [Part], &'static [Part], &'static [(usize, usize)]) {
        match self {
            Terms::One => (&[Part::Hi], &[Part::Hi], &[(0, 1)]),
            Terms::Three => (
                &[Part::Hi, Part::Hi, Part::Lo],
                &[Part::Hi, Part::Lo],
                &[(0, 2), (2, 1)],
            ),
        }
    }
}

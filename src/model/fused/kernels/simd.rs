//! The one place that decides which vector unit the element-wise kernels are compiled
//! for (AVX-512, AVX2 or the baseline), as llama.cpp's ggml-cpu and the `gemm` crate
//! dispatch by instruction set at run time. The matrix products pick their own kernels
//! inside `gemm`.

/// The vector units [`simd`] chooses between.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Unit {
    /// AVX-512 (F, VL, DQ, BW) with AVX2 and FMA.
    Avx512,
    /// AVX2 with FMA.
    Avx2,
    /// The build's baseline (SSE2 on x86-64).
    Baseline,
}

/// The widest unit this CPU supports in full, detected once.
pub fn unit() -> Unit {
    static UNIT: std::sync::OnceLock<Unit> = std::sync::OnceLock::new();
    *UNIT.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            if has_avx512() {
                return Unit::Avx512;
            }
            if has_avx2() {
                return Unit::Avx2;
            }
        }
        Unit::Baseline
    })
}

/// Runs `f` compiled for the CPU's widest vector unit (AVX-512 or AVX2), chosen at run
/// time: the crate is built for baseline x86-64, where the element-wise loops get 128-bit
/// vectors. The closure is inlined into a `#[target_feature]` function, so the loops in it
/// are vectorised for that unit. Numerics do not change: Rust never contracts `a * b + c`
/// into an FMA, and every reduction here fixes its own order.
#[inline(always)]
pub fn simd<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    match unit() {
        // SAFETY: `unit` returns `Avx512` only when `has_avx512` found every feature that
        // `with_avx512` is compiled with.
        Unit::Avx512 => return unsafe { with_avx512(f) },
        // SAFETY: likewise `has_avx2` for `with_avx2`.
        Unit::Avx2 => return unsafe { with_avx2(f) },
        Unit::Baseline => {}
    }
    f()
}

/// Runs `f` compiled for AVX-512, calling it once (see [`simd_each!`], the caller).
///
/// # Panics
/// Where [`unit`] is not `Avx512`.
#[cfg(feature = "images")]
#[inline(always)]
pub fn on_avx512<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        assert_eq!(unit(), Unit::Avx512, "AVX-512 kernel on a CPU without it");
        // SAFETY: `unit` returns `Avx512` only when `has_avx512` found every feature that
        // `with_avx512` is compiled with.
        unsafe { with_avx512(f) }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        drop(f);
        panic!("AVX-512 kernel on a CPU without it")
    }
}

/// Runs `f` compiled for AVX2, calling it once (see [`simd_each!`], the caller).
///
/// # Panics
/// Where [`unit`] is neither `Avx512` nor `Avx2`.
#[cfg(feature = "images")]
#[inline(always)]
pub fn on_avx2<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        assert!(
            matches!(unit(), Unit::Avx512 | Unit::Avx2),
            "AVX2 kernel on a CPU without it"
        );
        // SAFETY: `unit` returns `Avx512` or `Avx2` only when `has_avx2` found every
        // feature that `with_avx2` is compiled with (`has_avx512` checks a superset).
        unsafe { with_avx2(f) }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        drop(f);
        panic!("AVX2 kernel on a CPU without it")
    }
}

/// [`simd`] for a large body: `simd_each!(expr)` evaluates `expr` compiled for the CPU's
/// widest vector unit. [`simd`] calls its closure from three places (one per unit), and
/// LLVM keeps a closure too large to inline at each out of line, compiled for the
/// baseline, so its loops lose the wide units (and `f32::mul_add` becomes a library
/// call); this builds one closure per unit, each called once, in the match arm of its
/// unit, so that each is inlined into its unit's wrapper.
#[cfg(feature = "images")]
macro_rules! simd_each {
    ($body:expr) => {
        match $crate::model::fused::kernels::vector_unit() {
            $crate::model::fused::kernels::Unit::Avx512 => {
                $crate::model::fused::kernels::on_avx512(|| $body)
            }
            $crate::model::fused::kernels::Unit::Avx2 => {
                $crate::model::fused::kernels::on_avx2(|| $body)
            }
            $crate::model::fused::kernels::Unit::Baseline => $body,
        }
    };
}
#[cfg(feature = "images")]
pub(crate) use simd_each;

/// Defines a wrapper compiled with the listed target features and the detector of exactly
/// those features, from one list, so that what is enabled and what is checked cannot
/// drift apart (a CPU or VM may report AVX-512F without VL, DQ or BW).
macro_rules! vector_unit {
    ($(#[$doc:meta])* $wrapper:ident, $has:ident: $($feature:tt),+) => {
        $(#[$doc])*
        ///
        /// # Safety
        /// The CPU must have every listed feature: call it only when the paired detector
        /// returned true.
        #[cfg(target_arch = "x86_64")]
        $(#[target_feature(enable = $feature)])+
        unsafe fn $wrapper<R>(f: impl FnOnce() -> R) -> R {
            f()
        }

        /// Whether this CPU has every feature the paired wrapper is compiled with.
        #[cfg(target_arch = "x86_64")]
        fn $has() -> bool {
            $(std::arch::is_x86_feature_detected!($feature))&&+
        }
    };
}

vector_unit!(
    /// Runs `f` compiled for AVX-512.
    with_avx512, has_avx512: "avx512f", "avx512vl", "avx512dq", "avx512bw", "avx2", "fma"
);
vector_unit!(
    /// Runs `f` compiled for AVX2.
    with_avx2, has_avx2: "avx2", "fma"
);

/// The AVX-512 kernels' tests need the instructions, so they are ignored by default and
/// reported as such; `.ci/run` runs them (`cargo test --release avx512_kernel -- --ignored`)
/// where /proc/cpuinfo lists AVX-512 F, VL, DQ and BW. Run without them, they fail here.
#[cfg(test)]
pub(crate) fn require_avx512() {
    assert_eq!(
        unit(),
        Unit::Avx512,
        "no AVX-512 (F, VL, DQ, BW) on this machine: this test needs it"
    );
}

#[cfg(test)]
mod tests {
    use super::super::exp::exp_f32;
    use super::super::norm::moments;
    use super::super::softmax::{max_of, softmax_row};
    use super::super::topk::top_k_of;
    use super::*;

    // Inlined into each `#[target_feature]` wrapper, as in the forward pass.
    #[inline(always)]
    fn kernel(r: &[f32]) -> Vec<f32> {
        let mut s = r.to_vec();
        softmax_row(&mut s);
        let (mean, var) = moments(r);
        let mut top = Vec::new();
        top_k_of(r, 9, &mut top);
        s.extend([mean, var, max_of(r), exp_f32(r[7])]);
        s.extend(top.iter().map(|&i| i as f32));
        s.extend(r.iter().map(|&v| exp_f32(v)));
        s
    }

    fn row() -> Vec<f32> {
        (0..3001)
            .map(|i| ((i * 7919 % 4093) as f32 / 97.0 - 21.0).sin() * 30.0)
            .collect()
    }

    fn bits(v: Vec<f32>) -> Vec<u32> {
        v.into_iter().map(f32::to_bits).collect()
    }

    /// The claim behind `simd`: compiling a kernel for AVX-512 or AVX2 changes its speed,
    /// not its values. The kernel runs compiled for AVX2 (where this CPU has it) and
    /// through `simd` (this CPU's widest unit), and every output bit must agree with the
    /// baseline code's; the AVX-512 build alone is `avx512_kernel_does_not_change_values`.
    #[test]
    fn vector_units_do_not_change_values() {
        let row = row();
        let plain = bits(kernel(&row));
        #[cfg(target_arch = "x86_64")]
        if has_avx2() {
            // SAFETY: the CPU has every feature `with_avx2` enables (`has_avx2` just now).
            let avx2 = unsafe {
                with_avx2(
                    #[inline(always)]
                    || kernel(&row),
                )
            };
            assert_eq!(bits(avx2), plain);
        }
        let widest = simd(
            #[inline(always)]
            || kernel(&row),
        );
        assert_eq!(bits(widest), plain);
    }

    /// The same for the AVX-512 build.
    #[test]
    #[ignore = "needs AVX-512 (F, VL, DQ, BW); .ci/run runs it where the CPU has it"]
    fn avx512_kernel_does_not_change_values() {
        require_avx512();
        let row = row();
        let plain = bits(kernel(&row));
        #[cfg(target_arch = "x86_64")]
        {
            // SAFETY: `require_avx512` found every feature `with_avx512` enables (it
            // panics otherwise).
            let avx512 = unsafe {
                with_avx512(
                    #[inline(always)]
                    || kernel(&row),
                )
            };
            assert_eq!(bits(avx512), plain);
        }
    }
}

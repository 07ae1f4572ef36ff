//! A weight matrix prepared at load for bf16 products, on any of the kernels.

use rayon::prelude::*;

use super::emulated;
use super::kernel::{Bf16Kernel, Terms};
use super::packing::{pack_a_into, pack_b_into, round_up, BLOCK};
use super::tiled::{self, TileKernel};
use crate::model::fused::kernels::mat::{filled, View};
use crate::model::fused::kernels::param::Real;
use crate::model::fused::kernels::scratch::Scratch;

/// A weight matrix `W [O, I]` prepared at load for bf16 products, by the kernel and the
/// number of terms chosen then: as tiles for AMX or AVX512-BF16 (`W` as a left operand
/// for `W x`, `W^T` as a right operand for `x^T W^T`), or as its bf16 parts in f32 for the
/// emulation.
#[derive(Debug, Clone)]
pub struct Bf16Weight {
    rows: usize,
    cols: usize,
    terms: Terms,
    form: Form,
}

#[derive(Debug, Clone)]
enum Form {
    Tiles {
        /// The kernel that reads them.
        kernel: TileKernel,
        /// `W` as left operand tiles.
        left: Vec<u32>,
        /// `W^T [I, O]` in the VNNI layout.
        right_t: Vec<u32>,
    },
    /// `[O, S I]`: the parts of `W` as the left operand, sections side by side, and as
    /// the right operand (`W^T`'s parts, stored transposed).
    Emulated { left: Vec<f32>, right_t: Vec<f32> },
}

impl Bf16Weight {
    /// Prepares the row-major `w [rows, cols]` for `kernel` with `terms`.
    pub fn new(w: &[f32], rows: usize, cols: usize, kernel: Bf16Kernel, terms: Terms) -> Self {
        assert_eq!(w.len(), rows * cols, "weight shape");
        let dense = View::dense(w, rows, cols);
        let (a_parts, b_parts) = terms.parts();
        let tiles = match kernel {
            Bf16Kernel::Amx => Some(TileKernel::Amx),
            Bf16Kernel::Avx512Bf16 => Some(TileKernel::Avx512Bf16),
            Bf16Kernel::Emulated => None,
        };
        let form = match tiles {
            Some(kernel) => {
                let (w_parts, _, _) = terms.tile_parts();
                let mut left = Vec::new();
                pack_a_into(&mut left, dense, w_parts);
                let mut right_t = Vec::new();
                pack_b_into(
                    &mut right_t,
                    dense.t(),
                    0,
                    round_up(rows.max(1), BLOCK),
                    w_parts,
                );
                Form::Tiles {
                    kernel,
                    left,
                    right_t,
                }
            }
            None => Form::Emulated {
                left: emulated::prepare(dense, a_parts),
                right_t: emulated::prepare(dense, b_parts),
            },
        };
        Self {
            rows,
            cols,
            terms,
            form,
        }
    }

    /// `dst += W x` for `x [cols, L]`, `dst` dense `[rows, L]`.
    pub fn left_product(&self, dst: &mut [f32], x: View<f32>, parallel: bool) {
        assert!(
            x.rows == self.cols && dst.len() == self.rows * x.cols && x.fits(),
            "bf16 product operands do not fit"
        );
        let (_, b_parts) = self.terms.parts();
        match &self.form {
            Form::Emulated { left, .. } => {
                emulated::left_product(dst, left, self.rows, b_parts, x, parallel)
            }
            Form::Tiles { kernel, left, .. } => {
                tiled::left_product(*kernel, dst, self.rows, left, x, self.terms, parallel)
            }
        }
    }

    /// `W x + bias` (`bias` per row of the result) for `x [cols, L]`, a new dense `[rows,
    /// L]` matrix with the same bits as [`Bf16Weight::left_product`] onto the bias written
    /// out first. On the tile kernels the blocks start from the bias instead, so the result
    /// is written once and never read (filling it first, then reading it back into the
    /// tiles, was a full extra pass over every output of a bf16 forward).
    pub fn affine(&self, bias: &[f32], x: View<f32>, parallel: bool) -> Vec<f32> {
        assert!(
            x.rows == self.cols && bias.len() == self.rows && x.fits(),
            "bf16 product operands do not fit"
        );
        let (m, n) = (self.rows, x.cols);
        match &self.form {
            Form::Emulated { .. } => {
                let mut dst = filled(m, n, |r, _| bias[r]);
                self.left_product(&mut dst, x, parallel);
                dst
            }
            Form::Tiles { kernel, left, .. } => {
                tiled::affine(*kernel, bias, left, x, self.terms, parallel)
            }
        }
    }

    /// [`Bf16Weight::left_product`] of the `x [cols, n]` whose row `r` `row(r, buf)`
    /// writes into `buf` (`n` long, every element; each row once, in parallel), added to
    /// `dst`, or with `bias` (per row of `dst`) written over `dst` as `bias + W x` (on the
    /// tile kernels the blocks start from the bias and `dst` is never read). On the tile
    /// kernels the rows go from a small per-task buffer straight into the operand's bf16
    /// pairs, and `x` is never stored in f32; the result has the same bits as
    /// `left_product` of the stored `x` (onto the bias written out). `T` must be f32 (the `T` of the caller's generic code).
    pub fn left_product_of_rows<T: Real>(
        &self,
        dst: &mut [f32],
        bias: Option<&[f32]>,
        n: usize,
        row: impl Fn(usize, &mut [T]) + Sync,
        parallel: bool,
    ) {
        assert!(
            dst.len() == self.rows * n
                && T::as_f32(&[T::zero()]).is_some()
                && bias.is_none_or(|b| b.len() == self.rows),
            "bf16 product operands do not fit"
        );
        let k = self.cols;
        match &self.form {
            Form::Emulated { .. } => {
                if let Some(b) = bias {
                    dst.par_chunks_mut(n.max(1))
                        .zip(b.par_iter())
                        .for_each(|(r, &b)| r.fill(b));
                }
                let mut x = Scratch::<T>::new(k * n);
                x.par_chunks_mut(n.max(1))
                    .enumerate()
                    .for_each(|(r, buf)| row(r, buf));
                let x = T::as_f32(&x).expect("f32 checked above");
                self.left_product(dst, View::dense(x, k, n), parallel);
            }
            Form::Tiles { kernel, left, .. } => {
                let rows = (self.rows, k);
                let terms = self.terms;
                tiled::left_product_of_rows(*kernel, dst, bias, rows, left, n, row, terms, parallel)
            }
        }
    }

    /// `dst += x W^T` for `x [L, cols]`, `dst` dense `[L, rows]`.
    pub fn right_product(&self, dst: &mut [f32], x: View<f32>, parallel: bool) {
        assert!(
            x.cols == self.cols && dst.len() == x.rows * self.rows && x.fits(),
            "bf16 product operands do not fit"
        );
        let (a_parts, _) = self.terms.parts();
        match &self.form {
            Form::Emulated { right_t, .. } => {
                emulated::right_product(dst, right_t, self.rows, a_parts, x, parallel)
            }
            Form::Tiles {
                kernel, right_t, ..
            } => tiled::right_product(*kernel, dst, self.rows, right_t, x, self.terms, parallel),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::fused::kernels::bf16::detect::{amx_available, avx512_bf16_available};

    fn data(len: usize, seed: u32) -> Vec<f32> {
        (0..len)
            .map(|i| {
                let h = (i as u32).wrapping_mul(2654435761).wrapping_add(seed) >> 8;
                (h % 20001) as f32 / 10000.0 - 1.0
            })
            .collect()
    }

    /// `W x` and `x W^T` of the bf16-rounded operands in f64, with the bound on f32
    /// summation error: `K` ulps of the sum of magnitudes.
    fn check(kernel: Bf16Kernel, terms: Terms, o: usize, i: usize, l: usize, transposed_x: bool) {
        let w = data(o * i, 1);
        let xd = data(i * l, 2);
        let weight = Bf16Weight::new(&w, o, i, kernel, terms);
        let (pa, pb) = terms.parts();
        // x [I, L], either dense or the transpose of a dense [L, I].
        let x = if transposed_x {
            View::dense(&xd, l, i).t()
        } else {
            View::dense(&xd, i, l)
        };
        let xv = |r: usize, c: usize| x.data[r * x.rs as usize + c * x.cs as usize];
        let bias = data(o * l, 9);
        let mut left = bias.clone();
        weight.left_product(&mut left, x, true);
        let mut right = bias.clone();
        weight.right_product(&mut right, x.t(), true);
        for oc in 0..o {
            for c in 0..l {
                let (mut sum, mut mag) = (0.0f64, 0.0f64);
                for ic in 0..i {
                    let (wv, x) = (w[oc * i + ic], xv(ic, c));
                    for (a, b) in pa.iter().zip(pb) {
                        let p = a.of(wv) as f64 * b.of(x) as f64;
                        sum += p;
                        mag += p.abs();
                    }
                }
                let bound = (pa.len() * i + 2) as f64 * f32::EPSILON as f64 * (mag + 2.0);
                let want_left = bias[oc * l + c] as f64 + sum;
                let want_right = bias[c * o + oc] as f64 + sum;
                let got_left = left[oc * l + c] as f64;
                let got_right = right[c * o + oc] as f64;
                assert!(
                    (got_left - want_left).abs() <= bound && (got_right - want_right).abs() <= bound,
                    "{kernel:?} {o}x{i}x{l} at ({oc}, {c}): {got_left} / {got_right}, want {want_left} / {want_right}"
                );
            }
        }
    }

    const SHAPES: [(usize, usize, usize); 6] = [
        (128, 128, 300),
        (1, 128, 77),
        (2, 256, 129),
        (33, 40, 31),
        (256, 6, 1000),
        (64, 512, 17),
    ];

    /// Every shape, both term counts, `x` dense and transposed.
    fn check_all(kernel: Bf16Kernel) {
        for (o, i, l) in SHAPES {
            for terms in [Terms::One, Terms::Three] {
                check(kernel, terms, o, i, l, false);
                check(kernel, terms, o, i, l, true);
            }
        }
    }

    /// `left_product_of_rows` against `left_product` of the stored activation: the same
    /// bits, for either kernel and term count, odd and even `K`, `N` not a multiple of 16.
    fn check_rows(kernel: Bf16Kernel) {
        for (o, i, l) in [(128, 128, 300), (33, 41, 77), (2, 256, 1000), (256, 6, 17)] {
            let w = data(o * i, 1);
            // A row producer with work of its own (the activation of a ResNet block).
            let produce = |r: usize, row: &mut [f32]| {
                for (c, v) in row.iter_mut().enumerate() {
                    let x = ((r * 7919 + c * 104729) % 20011) as f32 / 7000.0 - 1.3;
                    *v = (x * 1.7 - 0.2).max(0.0);
                }
            };
            let mut x = vec![0.0f32; i * l];
            x.chunks_mut(l)
                .enumerate()
                .for_each(|(r, row)| produce(r, row));
            for terms in [Terms::One, Terms::Three] {
                let weight = Bf16Weight::new(&w, o, i, kernel, terms);
                let bias = data(o * l, 9);
                let (mut stored, mut produced) = (bias.clone(), bias.clone());
                weight.left_product(&mut stored, View::dense(&x, i, l), true);
                weight.left_product_of_rows(&mut produced, None, l, produce, true);
                let same = stored
                    .iter()
                    .zip(&produced)
                    .all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "{kernel:?} {terms:?} {o}x{i}x{l}: not the same bits");
                // Over the bias rows instead: `dst`'s old values (NaN here) are not read.
                let b = data(o, 4);
                let mut stored: Vec<f32> = (0..o * l).map(|e| b[e / l]).collect();
                weight.left_product(&mut stored, View::dense(&x, i, l), true);
                let mut produced = vec![f32::NAN; o * l];
                weight.left_product_of_rows(&mut produced, Some(&b), l, produce, true);
                let same = stored
                    .iter()
                    .zip(&produced)
                    .all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(
                    same,
                    "{kernel:?} {terms:?} {o}x{i}x{l}: bias, not the same bits"
                );
            }
        }
    }

    /// `affine` (on AMX, the tiles started from the bias) against `left_product` onto the
    /// bias written out: the same bits, partial blocks included.
    fn check_affine(kernel: Bf16Kernel) {
        for (o, i, l) in [(128, 128, 300), (33, 41, 77), (2, 256, 1000), (256, 6, 17)] {
            let w = data(o * i, 1);
            let x = data(i * l, 2);
            let bias = data(o, 3);
            for terms in [Terms::One, Terms::Three] {
                let weight = Bf16Weight::new(&w, o, i, kernel, terms);
                let mut want: Vec<f32> = (0..o * l).map(|e| bias[e / l]).collect();
                weight.left_product(&mut want, View::dense(&x, i, l), true);
                let got = weight.affine(&bias, View::dense(&x, i, l), true);
                let same = got.len() == want.len()
                    && got
                        .iter()
                        .zip(&want)
                        .all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "{kernel:?} {terms:?} {o}x{i}x{l}: not the same bits");
            }
        }
    }

    #[test]
    fn affine_is_the_product_onto_the_bias() {
        check_affine(Bf16Kernel::Emulated);
    }

    #[test]
    fn produced_rows_are_the_stored_product() {
        check_rows(Bf16Kernel::Emulated);
    }

    #[test]
    fn emulation_is_the_bf16_product() {
        check_all(Bf16Kernel::Emulated);
    }

    // The AMX kernel's tests need a CPU with AMX, so they are ignored by default and
    // reported as such; `.ci/run` runs them (`cargo test --release amx_kernel --
    // --ignored`) where /proc/cpuinfo lists `amx_tile`. Run without AMX they fail.
    fn require_amx() {
        assert!(
            amx_available(),
            "no AMX on this machine: these tests need it"
        );
    }

    #[test]
    #[ignore = "needs Intel AMX; .ci/run runs it where the CPU has it"]
    fn amx_kernel_affine_is_the_product_onto_the_bias() {
        require_amx();
        check_affine(Bf16Kernel::Amx);
    }

    #[test]
    #[ignore = "needs Intel AMX; .ci/run runs it where the CPU has it"]
    fn amx_kernel_produced_rows_are_the_stored_product() {
        require_amx();
        check_rows(Bf16Kernel::Amx);
    }

    #[test]
    #[ignore = "needs Intel AMX; .ci/run runs it where the CPU has it"]
    fn amx_kernel_is_the_bf16_product() {
        require_amx();
        check_all(Bf16Kernel::Amx);
    }

    /// Where AMX runs, it and the emulation agree to the f32 summation-order bound.
    #[test]
    #[ignore = "needs Intel AMX; .ci/run runs it where the CPU has it"]
    fn amx_kernel_agrees_with_the_emulation() {
        require_amx();
        agrees_with_the_emulation(Bf16Kernel::Amx);
    }

    // Likewise the AVX512-BF16 kernel's: `.ci/run` runs them (`cargo test --release
    // avx512_bf16_kernel -- --ignored`) where /proc/cpuinfo lists `avx512_bf16`.
    fn require_avx512_bf16() {
        assert!(
            avx512_bf16_available(),
            "no AVX512-BF16 on this machine: these tests need it"
        );
    }

    #[test]
    #[ignore = "needs AVX512-BF16; .ci/run runs it where the CPU has it"]
    fn avx512_bf16_kernel_affine_is_the_product_onto_the_bias() {
        require_avx512_bf16();
        check_affine(Bf16Kernel::Avx512Bf16);
    }

    #[test]
    #[ignore = "needs AVX512-BF16; .ci/run runs it where the CPU has it"]
    fn avx512_bf16_kernel_produced_rows_are_the_stored_product() {
        require_avx512_bf16();
        check_rows(Bf16Kernel::Avx512Bf16);
    }

    #[test]
    #[ignore = "needs AVX512-BF16; .ci/run runs it where the CPU has it"]
    fn avx512_bf16_kernel_is_the_bf16_product() {
        require_avx512_bf16();
        check_all(Bf16Kernel::Avx512Bf16);
    }

    #[test]
    #[ignore = "needs AVX512-BF16; .ci/run runs it where the CPU has it"]
    fn avx512_bf16_kernel_agrees_with_the_emulation() {
        require_avx512_bf16();
        agrees_with_the_emulation(Bf16Kernel::Avx512Bf16);
    }

    /// `kernel` and the emulation agree to the f32 summation-order bound.
    fn agrees_with_the_emulation(kernel: Bf16Kernel) {
        let (o, i, l) = (128, 256, 500);
        let (w, xd) = (data(o * i, 4), data(i * l, 6));
        for terms in [Terms::One, Terms::Three] {
            let x = View::dense(&xd, i, l);
            let run = |kernel| {
                let mut out = vec![0.0f32; o * l];
                Bf16Weight::new(&w, o, i, kernel, terms).left_product(&mut out, x, true);
                out
            };
            let (tiled, emulated) = (run(kernel), run(Bf16Kernel::Emulated));
            let worst = tiled
                .iter()
                .zip(&emulated)
                .map(|(a, e)| (a - e).abs())
                .fold(0.0, f32::max);
            // Terms are below 1 in magnitude: K of them sum with errors below K ulps of K.
            let bound = (3 * i) as f32 * f32::EPSILON * i as f32;
            assert!(worst <= bound, "{kernel:?} {terms:?}: {worst} > {bound}");
        }
    }
}

#[cfg(test)]
mod speed {
    use super::*;
    use crate::model::fused::kernels::bf16::packing::pairs_of_right;
    use crate::model::fused::kernels::bf16::rounding::Part;
    use crate::model::fused::kernels::matmul::matmul_into_with;

    /// Not part of the suite: interleaved timings of one large product (`mlp1.left.4`'s
    /// shape) and one of a small pair's, on every kernel this machine runs. `cargo test
    /// --release --lib bf16::weight::speed -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn product_rates() {
        for (o, i, l) in [(256, 256, 27000), (128, 128, 2000)] {
            rates(o, i, l);
        }
    }

    fn rates(o: usize, i: usize, l: usize) {
        let w: Vec<f32> = (0..o * i).map(|v| (v % 17) as f32 * 0.01).collect();
        let x: Vec<f32> = (0..i * l).map(|v| (v % 13) as f32 * 0.01).collect();
        let xv = View::dense(&x, i, l);
        let mut dst = vec![0.0f32; o * l];
        let flop = 2.0 * (o * i * l) as f64;
        let mut kinds: Vec<(String, Option<Bf16Weight>)> = vec![("f32 gemm".into(), None)];
        for kernel in [
            Bf16Kernel::Amx,
            Bf16Kernel::Avx512Bf16,
            Bf16Kernel::Emulated,
        ] {
            for terms in [Terms::One, Terms::Three] {
                if kernel.is_available() {
                    let weight = Bf16Weight::new(&w, o, i, kernel, terms);
                    kinds.push((format!("{} {terms:?}", kernel.name()), Some(weight)));
                }
            }
        }
        let t = std::time::Instant::now();
        drop(pairs_of_right(xv, &[Part::Hi]));
        println!(
            "{o}x{i}x{l}: conversion alone: {:.2} ms",
            t.elapsed().as_secs_f64() * 1e3
        );
        for round in 0..3 {
            for (name, p) in &kinds {
                let t = std::time::Instant::now();
                for _ in 0..5 {
                    match p {
                        None => matmul_into_with(&mut dst, View::dense(&w, o, i), xv, true, true),
                        Some(p) => p.left_product(&mut dst, xv, true),
                    }
                }
                let s = t.elapsed().as_secs_f64() / 5.0;
                println!(
                    "round {round} {name}: {:.3} ms, {:.0} GFLOP/s",
                    s * 1e3,
                    flop / s / 1e9
                );
            }
        }
    }
}

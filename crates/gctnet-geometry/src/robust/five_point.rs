//! The five-point essential matrix solver of Nistér (TPAMI 2004), in the formulation
//! of Stewénius, Engels and Nistér (ISPRS 2006), on the stack.
//!
//! 1. The five epipolar constraints `x2^T E x1 = 0` are linear in the nine entries of
//!    E; their null space (Householder QR of the 9x5 transpose) spans
//!    `E = x X + y Y + z Z + W`.
//! 2. The cubic constraints `2 E E^T E - tr(E E^T) E = 0` (nine) and `det E = 0` give a
//!    10x20 coefficient matrix in the monomials of degree at most three in `(x, y, z)`.
//! 3. Gauss-Jordan elimination of its first ten columns (Nistér's monomial order) leaves
//!    three pairs of rows whose differences `e - z f`, `g - z h`, `i - z j` are linear
//!    in `(x, y, 1)` with coefficients polynomial in `z`: a 3x3 matrix `B(z)` whose
//!    determinant is the tenth-degree polynomial of the paper.
//! 4. Its real roots are isolated between the real roots of its derivatives (each
//!    derivative is monotone between the roots of the next) and refined by bisection
//!    safeguarded Newton steps; Nistér uses Sturm sequences to the same end. A general
//!    10x10 eigen-decomposition (the action-matrix route) costs several times more.
//! 5. For each root, `(x, y, 1)` spans the null space of `B(z)`: the largest of the
//!    cross products of its rows.

use nalgebra::Matrix3;

use super::super::solutions::MinimalSolutions;
use super::super::Correspondence;

/// A five-point problem has at most ten essential matrices.
pub const MAX_SOLUTIONS: usize = 10;

/// The essential matrices of one minimal sample, unit Frobenius norm, on the stack.
pub type FivePointSolutions = MinimalSolutions<MAX_SOLUTIONS>;

/// Below this ratio of the smallest to the largest diagonal entry of the QR factor of
/// the constraints, the five rows count as dependent (repeated or coplanar rays): the
/// null space is then more than four-dimensional and the solutions are not isolated.
const RANK_RATIO: f64 = 1e-10;

/// Variables of the cubic constraints: `x, y, z` and the homogenising `w = 1`.
const VARS: usize = 4;

/// Index of the monomial `v_a v_b` (`a <= b`) among the ten of degree two.
const fn quad_index(a: usize, b: usize) -> usize {
    let (a, b) = if a <= b { (a, b) } else { (b, a) };
    // Rows of the upper triangle of a 4x4 table, row a holding 4 - a entries.
    a * VARS - a * (a.saturating_sub(1)) / 2 + (b - a)
}

/// The monomials of degree three in `(x, y, z, w)` in Nistér's column order: the ten
/// eliminated first, then `x z^2, x z, x, y z^2, y z, y, z^3, z^2, z, 1`.
const NISTER_ORDER: [[usize; 3]; 20] = [
    [0, 0, 0], // x^3
    [1, 1, 1], // y^3
    [0, 0, 1], // x^2 y
    [0, 1, 1], // x y^2
    [0, 0, 2], // x^2 z
    [0, 0, 3], // x^2
    [1, 1, 2], // y^2 z
    [1, 1, 3], // y^2
    [0, 1, 2], // x y z
    [0, 1, 3], // x y
    [0, 2, 2], // x z^2
    [0, 2, 3], // x z
    [0, 3, 3], // x
    [1, 2, 2], // y z^2
    [1, 2, 3], // y z
    [1, 3, 3], // y
    [2, 2, 2], // z^3
    [2, 2, 3], // z^2
    [2, 3, 3], // z
    [3, 3, 3], // 1
];

/// `CUBIC[quad_index(a, b)][c]`: the column of `v_a v_b v_c` in [`NISTER_ORDER`].
const CUBIC: [[usize; VARS]; 10] = {
    let mut table = [[0; VARS]; 10];
    let mut a = 0;
    while a < VARS {
        let mut b = a;
        while b < VARS {
            let mut c = 0;
            while c < VARS {
                // Sort (a, b, c); a <= b already.
                let (mut s0, mut s1, mut s2) = (a, b, c);
                if s2 < s1 {
                    (s1, s2) = (s2, s1);
                }
                if s1 < s0 {
                    (s0, s1) = (s1, s0);
                }
                let mut col = 0;
                while !(NISTER_ORDER[col][0] == s0
                    && NISTER_ORDER[col][1] == s1
                    && NISTER_ORDER[col][2] == s2)
                {
                    col += 1;
                }
                table[quad_index(a, b)][c] = col;
                c += 1;
            }
            b += 1;
        }
        a += 1;
    }
    table
};

type Linear = [f64; VARS];
type Quadratic = [f64; 10];
type Cubic = [f64; 20];

fn mul_linear(p: &Linear, q: &Linear) -> Quadratic {
    let mut out = [0.0; 10];
    for a in 0..VARS {
        for b in 0..VARS {
            out[quad_index(a, b)] += p[a] * q[b];
        }
    }
    out
}

/// `out += p q`, in Nistér's column order.
fn add_mul_quadratic(out: &mut Cubic, p: &Quadratic, q: &Linear) {
    for (k, cols) in CUBIC.iter().enumerate() {
        for c in 0..VARS {
            out[cols[c]] += p[k] * q[c];
        }
    }
}

/// The four null vectors of the 5x9 constraint matrix (row-major E entries), an
/// orthonormal basis; `None` when the rows are dependent.
fn null_space(sample: &[Correspondence; 5]) -> Option<[[f64; 9]; 4]> {
    // Columns of the 9x5 transpose: one epipolar constraint each.
    let mut cols: [[f64; 9]; 5] =
        sample.map(|[u1, v1, u2, v2]| [u2 * u1, u2 * v1, u2, v2 * u1, v2 * v1, v2, u1, v1, 1.0]);
    // Householder vectors v_k (entries k..9) with H_k = I - 2 v v^T / (v^T v).
    let mut reflectors = [[0.0; 9]; 5];
    let (mut diag_min, mut diag_max) = (f64::INFINITY, 0.0_f64);
    for k in 0..5 {
        let norm = cols[k][k..].iter().map(|a| a * a).sum::<f64>().sqrt();
        let alpha = if cols[k][k] > 0.0 { -norm } else { norm };
        let mut v = [0.0; 9];
        v[k..].copy_from_slice(&cols[k][k..]);
        v[k] -= alpha;
        let vv: f64 = v[k..].iter().map(|a| a * a).sum();
        diag_min = diag_min.min(norm);
        diag_max = diag_max.max(norm);
        if !(vv > 0.0 && vv.is_finite()) {
            return None;
        }
        for col in cols.iter_mut().skip(k + 1) {
            let f = 2.0 * (k..9).map(|i| v[i] * col[i]).sum::<f64>() / vv;
            for i in k..9 {
                col[i] -= f * v[i];
            }
        }
        let scale = (2.0 / vv).sqrt();
        for a in v[k..].iter_mut() {
            *a *= scale;
        }
        reflectors[k] = v;
    }
    if !(diag_min > RANK_RATIO * diag_max && diag_max.is_finite()) {
        return None;
    }
    // Q e_j for j = 5..9: the columns of Q orthogonal to the constraints.
    Some(std::array::from_fn(|j| {
        let mut q = [0.0; 9];
        q[5 + j] = 1.0;
        for v in reflectors.iter().rev() {
            let f: f64 = (0..9).map(|i| v[i] * q[i]).sum();
            for i in 0..9 {
                q[i] -= f * v[i];
            }
        }
        q
    }))
}

/// The 10x20 matrix of the nine trace constraints and the determinant.
fn constraints(basis: &[[f64; 9]; 4]) -> [Cubic; 10] {
    // E_ij as a linear form in (x, y, z, w).
    let e: [[Linear; 3]; 3] =
        std::array::from_fn(|i| std::array::from_fn(|j| basis.map(|b| b[3 * i + j])));
    let mut eet = [[[0.0; 10]; 3]; 3];
    for i in 0..3 {
        for j in i..3 {
            let mut s = [0.0; 10];
            for (eik, ejk) in e[i].iter().zip(&e[j]) {
                let p = mul_linear(eik, ejk);
                for (a, b) in s.iter_mut().zip(&p) {
                    *a += b;
                }
            }
            eet[i][j] = s;
            eet[j][i] = s;
        }
    }
    let trace: Quadratic = std::array::from_fn(|k| eet[0][0][k] + eet[1][1][k] + eet[2][2][k]);
    // 2 E E^T - tr(E E^T) I, then times E.
    let lambda: [[Quadratic; 3]; 3] = std::array::from_fn(|i| {
        std::array::from_fn(|j| {
            std::array::from_fn(|k| 2.0 * eet[i][j][k] - if i == j { trace[k] } else { 0.0 })
        })
    });
    let mut rows = [[0.0; 20]; 10];
    for i in 0..3 {
        for j in 0..3 {
            for k in 0..3 {
                add_mul_quadratic(&mut rows[3 * i + j], &lambda[i][k], &e[k][j]);
            }
        }
    }
    let cofactors = [
        sub_poly(
            &mul_linear(&e[1][1], &e[2][2]),
            &mul_linear(&e[1][2], &e[2][1]),
        ),
        sub_poly(
            &mul_linear(&e[1][2], &e[2][0]),
            &mul_linear(&e[1][0], &e[2][2]),
        ),
        sub_poly(
            &mul_linear(&e[1][0], &e[2][1]),
            &mul_linear(&e[1][1], &e[2][0]),
        ),
    ];
    for (j, cof) in cofactors.iter().enumerate() {
        add_mul_quadratic(&mut rows[9], cof, &e[0][j]);
    }
    rows
}

/// Gauss-Jordan elimination with partial pivoting of the first ten columns; `false`
/// when they are (numerically) singular.
fn eliminate(m: &mut [Cubic; 10]) -> bool {
    let scale = m
        .iter()
        .flat_map(|r| r[..10].iter())
        .fold(0.0_f64, |a, b| a.max(b.abs()));
    if !(scale > 0.0 && scale.is_finite()) {
        return false;
    }
    for c in 0..10 {
        let p = (c..10)
            .max_by(|&a, &b| m[a][c].abs().total_cmp(&m[b][c].abs()))
            .unwrap_or(c);
        if !(m[p][c].abs() > 1e-12 * scale && m[p][c].is_finite()) {
            return false;
        }
        m.swap(p, c);
        let inv = 1.0 / m[c][c];
        for a in m[c][c..].iter_mut() {
            *a *= inv;
        }
        let pivot = m[c];
        for (r, row) in m.iter_mut().enumerate() {
            let f = row[c];
            if r != c && f != 0.0 {
                for k in c..20 {
                    row[k] -= f * pivot[k];
                }
            }
        }
    }
    true
}

/// Polynomial in `z`, ascending powers.
fn horner(p: &[f64], z: f64) -> f64 {
    p.iter().rev().fold(0.0, |acc, &c| acc * z + c)
}

fn poly_mul<const A: usize, const B: usize, const C: usize>(
    p: &[f64; A],
    q: &[f64; B],
) -> [f64; C] {
    let mut out = [0.0; C];
    for (i, a) in p.iter().enumerate() {
        for (j, b) in q.iter().enumerate() {
            out[i + j] += a * b;
        }
    }
    out
}

/// One row of `B(z)`: the coefficients of `x` and `y` (cubic in `z`) and of `1`
/// (quartic) in `row_a - z row_b` of the eliminated matrix.
struct BRow {
    x: [f64; 4],
    y: [f64; 4],
    one: [f64; 5],
}

fn b_row(a: &Cubic, b: &Cubic) -> BRow {
    // Columns 10..12: x z^2, x z, x; 13..15: y z^2, y z, y; 16..19: z^3, z^2, z, 1.
    BRow {
        x: [a[12], a[11] - b[12], a[10] - b[11], -b[10]],
        y: [a[15], a[14] - b[15], a[13] - b[14], -b[13]],
        one: [a[19], a[18] - b[19], a[17] - b[18], a[16] - b[17], -b[16]],
    }
}

/// Largest degree of the polynomials handled by [`real_roots`].
const DEGREE: usize = 10;

/// A Sturm sequence `p_0 = p, p_1 = p', p_{i+1} = -(p_{i-1} mod p_i)`, each member
/// rescaled by a positive factor (which leaves the sign counts unchanged).
struct Sturm {
    chain: [[f64; DEGREE + 1]; DEGREE + 1],
    degrees: [usize; DEGREE + 1],
    len: usize,
}

impl Sturm {
    fn new(p: &[f64]) -> Self {
        let n = p.len() - 1;
        let mut chain = [[0.0; DEGREE + 1]; DEGREE + 1];
        let mut degrees = [0; DEGREE + 1];
        chain[0][..=n].copy_from_slice(p);
        degrees[0] = n;
        for i in 0..n {
            chain[1][i] = p[i + 1] * (i + 1) as f64;
        }
        degrees[1] = n - 1;
        let mut len = 2;
        while degrees[len - 1] > 0 {
            let (a, b) = (chain[len - 2], chain[len - 1]);
            let (da, db) = (degrees[len - 2], degrees[len - 1]);
            // The remainder of a / b, by long division from the top.
            let mut r = a;
            for k in (db..=da).rev() {
                let q = r[k] / b[db];
                for j in 0..=db {
                    r[k - db + j] -= q * b[j];
                }
            }
            let scale = r[..db].iter().fold(0.0_f64, |m, c| m.max(c.abs()));
            let size = a[..=da].iter().fold(0.0_f64, |m, c| m.max(c.abs()));
            // A remainder lost to rounding: p has a multiple root (measure zero for
            // real data); the chain stops there.
            if !(scale > 1e-13 * size && scale.is_finite()) {
                break;
            }
            let Some(d) = (0..db).rev().find(|&d| r[d].abs() > 1e-13 * scale) else {
                break;
            };
            for (dst, src) in chain[len].iter_mut().zip(&r[..=d]) {
                *dst = -src / scale;
            }
            degrees[len] = d;
            len += 1;
        }
        Self {
            chain,
            degrees,
            len,
        }
    }

    /// Sign changes along the sequence at `x`.
    fn changes(&self, x: f64) -> u32 {
        let mut count = 0;
        let mut last = 0.0;
        for (p, &d) in self.chain[..self.len].iter().zip(&self.degrees) {
            let v = horner(&p[..=d], x);
            if v != 0.0 {
                count += (last * v < 0.0) as u32;
                last = v;
            }
        }
        count
    }
}

/// A root of `p` in `(lo, hi)`, where `p(lo)` and `p(hi)` differ in sign: Newton steps
/// where they stay inside the bracket and at least halve the step before last, bisection
/// otherwise (so the bracket shrinks at least geometrically).
fn refine_root(p: &[f64], mut lo: f64, mut hi: f64, f_lo: f64) -> f64 {
    let rising = f_lo < 0.0;
    let mut x = 0.5 * (lo + hi);
    let (mut step, mut step_before) = (f64::INFINITY, f64::INFINITY);
    for _ in 0..200 {
        let (mut f, mut df) = (0.0, 0.0);
        for &c in p.iter().rev() {
            df = df * x + f;
            f = f * x + c;
        }
        if f == 0.0 {
            return x;
        }
        if (f < 0.0) == rising {
            lo = x;
        } else {
            hi = x;
        }
        let newton = x - f / df;
        let next = if newton > lo && newton < hi && 2.0 * (newton - x).abs() < step_before.abs() {
            newton
        } else {
            0.5 * (lo + hi)
        };
        step_before = step;
        step = next - x;
        let tol = 4.0 * f64::EPSILON * next.abs().max(f64::MIN_POSITIVE);
        if step.abs() <= tol || hi - lo <= tol {
            return next;
        }
        x = next;
    }
    x
}

/// The real roots of `p` (ascending powers, degree `n = p.len() - 1` in `1..=10`,
/// non-zero leading coefficient), written to `out`; returns how many. Sturm's theorem
/// counts the roots in an interval; bisection isolates them one per interval, where
/// [`refine_root`] converges.
fn real_roots(p: &[f64], out: &mut [f64; DEGREE]) -> usize {
    let n = p.len() - 1;
    let lead = p[n];
    // Fujiwara's bound: every root has |z| <= 2 max_i |p_{n-i} / p_n|^(1/i), the last
    // term halved (tighter than Cauchy's where the coefficients are large).
    let bound = (1..=n).fold(0.0_f64, |a, i| {
        let c = (p[n - i] / lead).abs() * if i == n { 0.5 } else { 1.0 };
        a.max(c.powf(1.0 / i as f64))
    }) * 2.0
        * (1.0 + 1e-6);
    if !(bound > 0.0 && bound.is_finite()) {
        return 0;
    }
    let sturm = Sturm::new(p);
    let mut count = 0;
    // Intervals (lo, hi] still holding more than one root, with their sign counts.
    let mut stack = [(0.0, 0.0, 0, 0); 64];
    stack[0] = (-bound, bound, sturm.changes(-bound), sturm.changes(bound));
    let mut top = 1;
    while top > 0 {
        top -= 1;
        let (lo, hi, v_lo, v_hi) = stack[top];
        let roots = v_lo.saturating_sub(v_hi);
        if roots == 0 {
            continue;
        }
        let (f_lo, f_hi) = (horner(p, lo), horner(p, hi));
        if roots == 1 && (f_lo < 0.0) != (f_hi < 0.0) && f_lo != 0.0 && f_hi != 0.0 {
            if count < DEGREE {
                out[count] = refine_root(p, lo, hi, f_lo);
                count += 1;
            }
            continue;
        }
        let mid = 0.5 * (lo + hi);
        if hi - lo <= 1e-12 * mid.abs().max(1e-12) || top + 2 > stack.len() {
            // A cluster closer than the precision: one root stands for it.
            if count < DEGREE {
                out[count] = mid;
                count += 1;
            }
            continue;
        }
        let v_mid = sturm.changes(mid);
        stack[top] = (lo, mid, v_lo, v_mid);
        stack[top + 1] = (mid, hi, v_mid, v_hi);
        top += 2;
    }
    count
}

/// The ten cubic monomials' values at `(x, y, z, 1)`, in Nistér's order.
fn monomials(xyz: [f64; 3]) -> Cubic {
    let v = [xyz[0], xyz[1], xyz[2], 1.0];
    NISTER_ORDER.map(|[a, b, c]| v[a] * v[b] * v[c])
}

/// The residuals of the ten cubic constraints at `(x, y, z)` and the largest of them
/// relative to the size of its terms (how far from exact, in units of rounding).
fn residuals(cubics: &[Cubic; 10], xyz: [f64; 3]) -> ([f64; 10], f64) {
    let mono = monomials(xyz);
    let mut r = [0.0; 10];
    let mut relative = 0.0_f64;
    for (ri, row) in r.iter_mut().zip(cubics) {
        let (mut sum, mut size) = (0.0, 0.0);
        for (c, m) in row.iter().zip(&mono) {
            sum += c * m;
            size += (c * m).abs();
        }
        *ri = sum;
        relative = relative.max(if size > 0.0 { sum.abs() / size } else { 0.0 });
    }
    (r, relative)
}

/// The Jacobian of [`residuals`] in `(x, y, z)`.
fn jacobian(cubics: &[Cubic; 10], xyz: [f64; 3]) -> [[f64; 3]; 10] {
    let v = [xyz[0], xyz[1], xyz[2], 1.0];
    // d/dv_k of v_a v_b v_c, for the three unknowns (w = 1 is fixed).
    let grad: [[f64; 3]; 20] = NISTER_ORDER.map(|[a, b, c]| {
        std::array::from_fn(|k| {
            (a == k) as u8 as f64 * v[b] * v[c]
                + (b == k) as u8 as f64 * v[a] * v[c]
                + (c == k) as u8 as f64 * v[a] * v[b]
        })
    });
    cubics.map(|row| {
        let mut j = [0.0; 3];
        for (c, g) in row.iter().zip(&grad) {
            for k in 0..3 {
                j[k] += c * g[k];
            }
        }
        j
    })
}

/// Below this relative residual ([`residuals`]) a root counts as exact.
const EXACT: f64 = 1e-13;

/// Gauss-Newton steps on the ten cubic constraints themselves, each kept only where it
/// lowers their residual (at most [`POLISH_STEPS`], none for a root already exact): the
/// tenth-degree polynomial's coefficients carry the rounding of the elimination, the
/// constraints do not.
fn polish(cubics: &[Cubic; 10], mut xyz: [f64; 3]) -> [f64; 3] {
    let norm = |r: &[f64; 10]| r.iter().map(|a| a * a).sum::<f64>();
    let (mut r, mut relative) = residuals(cubics, xyz);
    for _ in 0..POLISH_STEPS {
        if relative < EXACT {
            break;
        }
        let jac = jacobian(cubics, xyz);
        let mut jtj = Matrix3::zeros();
        let mut jtr = nalgebra::Vector3::zeros();
        for (ri, ji) in r.iter().zip(&jac) {
            let j = nalgebra::Vector3::from(*ji);
            jtj += j * j.transpose();
            jtr += j * *ri;
        }
        let Some(delta) = jtj.cholesky().map(|c| c.solve(&jtr)) else {
            break;
        };
        let next = [xyz[0] - delta[0], xyz[1] - delta[1], xyz[2] - delta[2]];
        let (r_next, relative_next) = residuals(cubics, next);
        if norm(&r_next).partial_cmp(&norm(&r)) != Some(std::cmp::Ordering::Less) {
            break;
        }
        (xyz, r, relative) = (next, r_next, relative_next);
    }
    xyz
}

/// Gauss-Newton steps of [`polish`] at most: one takes a typical root from the
/// polynomial's precision (about 1e-8 at worst) to the constraints' (1e-15) and the
/// next finds it exact; the rest are for the rare root near a double one.
const POLISH_STEPS: usize = 8;

/// The essential matrices consistent with five correspondences (camera-normalised,
/// `x2^T E x1 = 0`), each of unit Frobenius norm, sign arbitrary. A degenerate sample
/// (dependent constraints, a singular elimination, no real root) gives none.
pub fn five_point_essentials(sample: &[Correspondence; 5]) -> FivePointSolutions {
    let mut solutions = FivePointSolutions::new();
    let Some(basis) = null_space(sample) else {
        return solutions;
    };
    let cubics = constraints(&basis);
    let mut m = cubics;
    if !eliminate(&mut m) {
        return solutions;
    }
    let rows = [
        b_row(&m[4], &m[5]),
        b_row(&m[6], &m[7]),
        b_row(&m[8], &m[9]),
    ];
    // det B(z) by the cofactors of its last row: the cross product of the first two.
    let (r0, r1, r2) = (&rows[0], &rows[1], &rows[2]);
    let c0: [f64; 8] = sub_poly(&poly_mul(&r0.y, &r1.one), &poly_mul(&r0.one, &r1.y));
    let c1: [f64; 8] = sub_poly(&poly_mul(&r0.one, &r1.x), &poly_mul(&r0.x, &r1.one));
    let c2: [f64; 7] = sub_poly(&poly_mul(&r0.x, &r1.y), &poly_mul(&r0.y, &r1.x));
    let mut det = [0.0; DEGREE + 1];
    for (terms, other) in [
        (&c0[..], &r2.x[..]),
        (&c1[..], &r2.y[..]),
        (&c2[..], &r2.one[..]),
    ] {
        for (i, a) in terms.iter().enumerate() {
            for (j, b) in other.iter().enumerate() {
                det[i + j] += a * b;
            }
        }
    }
    let scale = det.iter().fold(0.0_f64, |a, c| a.max(c.abs()));
    if !(scale > 0.0 && scale.is_finite()) {
        return solutions;
    }
    // Drop leading coefficients lost to rounding: roots at infinity in z.
    let Some(degree) = (1..=DEGREE).rev().find(|&d| det[d].abs() > 1e-14 * scale) else {
        return solutions;
    };
    let mut zs = [0.0; DEGREE];
    let count = real_roots(&det[..=degree], &mut zs);
    for &z in &zs[..count] {
        let b = rows
            .each_ref()
            .map(|r| nalgebra::Vector3::new(horner(&r.x, z), horner(&r.y, z), horner(&r.one, z)));
        let v = [b[0].cross(&b[1]), b[0].cross(&b[2]), b[1].cross(&b[2])]
            .into_iter()
            .max_by(|a, c| a.norm_squared().total_cmp(&c.norm_squared()))
            .expect("three cross products");
        if !(v[2].abs() > f64::EPSILON * v.norm() && v[2].is_finite()) {
            continue;
        }
        let [x, y, z] = polish(&cubics, [v[0] / v[2], v[1] / v[2], z]);
        let e: [f64; 9] = std::array::from_fn(|k| {
            x * basis[0][k] + y * basis[1][k] + z * basis[2][k] + basis[3][k]
        });
        let e = Matrix3::from_row_slice(&e);
        let norm = e.norm();
        if norm > 0.0 && norm.is_finite() {
            solutions.push(e / norm);
        }
    }
    solutions
}

fn sub_poly<const N: usize>(p: &[f64; N], q: &[f64; N]) -> [f64; N] {
    std::array::from_fn(|k| p[k] - q[k])
}

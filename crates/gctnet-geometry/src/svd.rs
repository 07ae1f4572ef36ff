//! Small dense SVDs for the geometry module (docs/architecture.md, "Geometry": projection
//! onto the essential manifold, decomposition of E, linear triangulation).
//!
//! One-sided (Hestenes) Jacobi: orthogonalise the columns of `A` by plane rotations
//! accumulated in `V`, so `A V = U diag(s)`. It reaches full f64 accuracy on the
//! nearly-equal singular values that every essential matrix has, where nalgebra's
//! implicit-shift SVD with its default tolerance stops at about 1e-11 reconstruction
//! error, and it is deterministic and branch-light for these tiny sizes.

use nalgebra::{Matrix3, SMatrix, Vector3};

/// Sweeps far beyond what Jacobi needs (it converges quadratically, in under ten
/// sweeps at these sizes); the cap only bounds the work on non-finite input.
const MAX_SWEEPS: usize = 60;

/// Orthogonalises the columns of `a` in place and returns `V` with `a_in V = a_out`.
fn jacobi<const N: usize>(a: &mut SMatrix<f64, N, N>) -> SMatrix<f64, N, N> {
    let mut v = SMatrix::<f64, N, N>::identity();
    for _ in 0..MAX_SWEEPS {
        let mut rotated = false;
        for p in 0..N {
            for q in (p + 1)..N {
                let alpha = a.column(p).norm_squared();
                let beta = a.column(q).norm_squared();
                let gamma = a.column(p).dot(&a.column(q));
                if gamma == 0.0 || gamma.abs() <= f64::EPSILON * (alpha * beta).sqrt() {
                    continue;
                }
                rotated = true;
                let zeta = (beta - alpha) / (2.0 * gamma);
                let t = zeta.signum() / (zeta.abs() + (1.0 + zeta * zeta).sqrt());
                let c = 1.0 / (1.0 + t * t).sqrt();
                let s = c * t;
                for m in [&mut *a, &mut v] {
                    for i in 0..N {
                        let (x, y) = (m[(i, p)], m[(i, q)]);
                        m[(i, p)] = c * x - s * y;
                        m[(i, q)] = s * x + c * y;
                    }
                }
            }
        }
        if !rotated {
            break;
        }
    }
    v
}

/// Column order that sorts the column norms of `a` descending.
fn descending<const N: usize>(a: &SMatrix<f64, N, N>) -> ([usize; N], [f64; N]) {
    let mut norms = [0.0; N];
    for (j, n) in norms.iter_mut().enumerate() {
        *n = a.column(j).norm();
    }
    let mut order = [0usize; N];
    for (j, o) in order.iter_mut().enumerate() {
        *o = j;
    }
    order.sort_by(|&i, &j| norms[j].total_cmp(&norms[i]));
    let mut sorted = [0.0; N];
    for (k, &j) in order.iter().enumerate() {
        sorted[k] = norms[j];
    }
    (order, sorted)
}

/// The right singular vector of the smallest singular value of a square matrix
/// (unit norm, sign arbitrary): the homogeneous least-squares solution of `A x = 0`.
pub(crate) fn smallest_right_singular_vector<const N: usize>(
    a: &SMatrix<f64, N, N>,
) -> SMatrix<f64, N, 1> {
    let mut w = *a;
    let v = jacobi(&mut w);
    let (order, _) = descending(&w);
    v.column(order[N - 1]).into_owned()
}

/// `m = U diag(s) V^T` with `s` descending and `U`, `V` orthogonal (returns `V`, not
/// `V^T`). The third left vector is completed as `±u0 x u1`, which stays exact when
/// `m` has rank 2 (every essential matrix), where `a_2 / s_2` would be 0/0.
pub(crate) fn svd3(m: &Matrix3<f64>) -> (Matrix3<f64>, [f64; 3], Matrix3<f64>) {
    let mut w = *m;
    let v0 = jacobi(&mut w);
    let (order, s) = descending(&w);
    let mut u = Matrix3::zeros();
    let mut v = Matrix3::zeros();
    for (k, &j) in order.iter().enumerate() {
        v.set_column(k, &v0.column(j));
    }
    let unit = |c: Vector3<f64>, n: f64| if n > 0.0 { c / n } else { c };
    let u0 = unit(w.column(order[0]).into_owned(), s[0]);
    // A rank-1 (or zero) input leaves u1 undefined; any unit vector orthogonal to u0
    // keeps U orthogonal and U S V^T exact because s1 = 0 then.
    let u1 = if s[1] > 0.0 {
        unit(w.column(order[1]).into_owned(), s[1])
    } else {
        orthogonal_unit(&u0)
    };
    let cross = u0.cross(&u1);
    let u2 = if w.column(order[2]).dot(&cross) < 0.0 {
        -cross
    } else {
        cross
    };
    u.set_column(0, &u0);
    u.set_column(1, &u1);
    u.set_column(2, &u2);
    (u, s, v)
}

/// A unit vector orthogonal to `a` (or `e_x` when `a` is zero).
fn orthogonal_unit(a: &Vector3<f64>) -> Vector3<f64> {
    let pick = if a[0].abs() <= a[1].abs() && a[0].abs() <= a[2].abs() {
        Vector3::x()
    } else if a[1].abs() <= a[2].abs() {
        Vector3::y()
    } else {
        Vector3::z()
    };
    let c = a.cross(&pick);
    let n = c.norm();
    if n > 0.0 {
        c / n
    } else {
        Vector3::x()
    }
}

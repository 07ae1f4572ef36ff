//! Levenberg-Marquardt refinement of a relative pose on the Sampson error, over the
//! essential manifold: five degrees of freedom, a rotation `R` updated on the right,
//! `R exp([w]_x)`, and a unit translation `t` moved in the plane orthogonal to it and
//! renormalised (the parametrisation of PoseLib's relative-pose refiner, and of
//! Hartley & Zisserman's Sampson minimisation, 2nd ed., sec. 11.4.3).
//!
//! Each correspondence contributes the signed Sampson residual
//! `r = x2^T E x1 / sqrt((E x1)_0^2 + (E x1)_1^2 + (E^T x2)_0^2 + (E^T x2)_1^2)`,
//! `E = [t]_x R`, through a robust loss `rho(r^2)` ([`Loss`]) and an optional per
//! correspondence weight (a prior such as the network's inlier probability). The
//! minimisation is iteratively reweighted: each step solves the damped normal equations
//! `(J^T W J + lambda I) d = -J^T W r` with `W` the loss's weights at the current
//! residuals, and is taken only when it lowers the total cost, so the returned pose never
//! costs more than the one given.
//!
//! ```
//! use gctnet_geometry::{refine_pose, Loss, Pose, RefineOptions};
//! # fn demo(corr: &[[f64; 4]], pose: &Pose) -> Result<(), gctnet_geometry::GeometryError> {
//! let refined = refine_pose(corr, None, pose, &RefineOptions::new(Loss::Cauchy { scale: 1e-3 }))?;
//! println!("cost {} -> {}, t = {}", refined.initial_cost, refined.cost, refined.pose.t);
//! # Ok(()) }
//! ```

use nalgebra::{Matrix3, Rotation3, SMatrix, SVector, Vector3};

use super::eight_point::{check_finite_corr, check_per_correspondence};
use super::{Correspondence, GeometryError, Pose};

/// Below this many correspondences the five parameters are not determined.
pub const MIN_REFINE_POINTS: usize = 5;

/// The robust loss `rho(s)` of a squared residual `s = r^2`. Each is the identity near
/// zero, so `scale` is where the loss starts to discount a residual.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum Loss {
    /// Least squares, `rho(s) = s`.
    Squared,
    /// `rho(s) = min(s, scale^2)`: residuals beyond `scale` take no part (MSAC's cost,
    /// the local optimisation's loss).
    Truncated {
        /// Where residuals stop counting, in the correspondences' units.
        scale: f64,
    },
    /// `rho(s) = scale^2 ln(1 + s / scale^2)`: every residual counts, large ones less.
    Cauchy {
        /// The residual whose weight is one half.
        scale: f64,
    },
}

impl Loss {
    /// `rho(s)`.
    fn cost(&self, s: f64) -> f64 {
        match *self {
            Loss::Squared => s,
            Loss::Truncated { scale } => s.min(scale * scale),
            Loss::Cauchy { scale } => {
                let c2 = scale * scale;
                c2 * (s / c2).ln_1p()
            }
        }
    }

    /// `rho'(s)`, the weight of the residual in the reweighted normal equations.
    fn weight(&self, s: f64) -> f64 {
        match *self {
            Loss::Squared => 1.0,
            Loss::Truncated { scale } => (s <= scale * scale) as u8 as f64,
            Loss::Cauchy { scale } => 1.0 / (1.0 + s / (scale * scale)),
        }
    }

    fn check(&self) -> Result<(), GeometryError> {
        match *self {
            Loss::Squared => Ok(()),
            Loss::Truncated { scale } | Loss::Cauchy { scale } => {
                if scale > 0.0 && scale.is_finite() {
                    Ok(())
                } else {
                    Err(GeometryError::InvalidOption {
                        what: "loss scale",
                        value: scale,
                    })
                }
            }
        }
    }
}

/// Settings of [`refine_pose`].
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub struct RefineOptions {
    /// The robust loss on each squared Sampson residual.
    pub loss: Loss,
    /// The most Levenberg-Marquardt iterations (accepted or rejected steps).
    pub max_iterations: usize,
    /// Stop once the gradient's norm is below this.
    pub gradient_tolerance: f64,
    /// Stop once a step's norm (radians and unit-sphere distance) is below this.
    pub step_tolerance: f64,
    /// Stop once an accepted step lowers the cost by less than this share of it.
    pub relative_cost_tolerance: f64,
}

impl RefineOptions {
    /// `loss` with 100 iterations and tolerances that stop at double precision's limit.
    pub fn new(loss: Loss) -> Self {
        Self {
            loss,
            max_iterations: 100,
            gradient_tolerance: 1e-12,
            step_tolerance: 1e-10,
            relative_cost_tolerance: 1e-12,
        }
    }

    /// The same settings with at most `max_iterations` iterations.
    pub fn with_max_iterations(self, max_iterations: usize) -> Self {
        Self {
            max_iterations,
            ..self
        }
    }
}

impl Default for RefineOptions {
    fn default() -> Self {
        Self::new(Loss::Squared)
    }
}

/// The outcome of [`refine_pose`].
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub struct RefinedPose {
    /// The refined pose, `t` of unit length, `r` a rotation.
    pub pose: Pose,
    /// The total robust cost at `pose`, `sum_i w_i rho(r_i^2)`.
    pub cost: f64,
    /// The same cost at the pose given.
    pub initial_cost: f64,
    /// Iterations run (accepted and rejected steps).
    pub iterations: usize,
}

/// The signed Sampson residual of one correspondence and its gradient with respect to
/// the nine entries of `E` (as a matrix: `d r / d E_ij`); `None` where both epipolar
/// lines vanish (the pair of epipoles), a point that constrains nothing.
#[inline]
fn residual_and_gradient(p: &Correspondence, e: &Matrix3<f64>) -> Option<(f64, Matrix3<f64>)> {
    let x1 = Vector3::new(p[0], p[1], 1.0);
    let x2 = Vector3::new(p[2], p[3], 1.0);
    let l2 = e * x1;
    let l1 = e.tr_mul(&x2);
    let c = x2.dot(&l2);
    let n = l2[0] * l2[0] + l2[1] * l2[1] + l1[0] * l1[0] + l1[1] * l1[1];
    if n.is_nan() || n <= f64::MIN_POSITIVE {
        return None;
    }
    let inv_sqrt_n = 1.0 / n.sqrt();
    // dC/dE = x2 x1^T; dn/dE = 2 (a x1^T + x2 b^T), a = (l2_0, l2_1, 0), b = (l1_0, l1_1, 0).
    let a = Vector3::new(l2[0], l2[1], 0.0);
    let b = Vector3::new(l1[0], l1[1], 0.0);
    let s = c / n;
    let grad = (x2 * x1.transpose() - (a * x1.transpose() + x2 * b.transpose()) * s) * inv_sqrt_n;
    Some((c * inv_sqrt_n, grad))
}

/// Two unit vectors orthogonal to `t` and to each other: the translation's tangent plane.
fn tangent_basis(t: &Vector3<f64>) -> [Vector3<f64>; 2] {
    // Cross with the axis least aligned with t, so the first vector is well conditioned.
    let axis = t.iamin();
    let b0 = t.cross(&Vector3::ith(axis, 1.0)).normalize();
    let b1 = t.cross(&b0).normalize();
    [b0, b1]
}

/// The derivatives of `E = [t]_x R` with respect to the five parameters at `pose`:
/// `E [e_k]_x` for the rotation's `w_k`, `[b_j]_x R` for the translation's `d_j`.
fn essential_derivatives(pose: &Pose, basis: &[Vector3<f64>; 2]) -> [Matrix3<f64>; 5] {
    let e = pose.essential();
    let ax = |k: usize| e * Vector3::ith(k, 1.0).cross_matrix();
    [
        ax(0),
        ax(1),
        ax(2),
        basis[0].cross_matrix() * pose.r,
        basis[1].cross_matrix() * pose.r,
    ]
}

fn total_cost(
    corr: &[Correspondence],
    prior: Option<&[f64]>,
    e: &Matrix3<f64>,
    loss: &Loss,
) -> f64 {
    corr.iter()
        .enumerate()
        .filter_map(|(i, p)| {
            let (r, _) = residual_and_gradient(p, e)?;
            Some(prior.map_or(1.0, |w| w[i]) * loss.cost(r * r))
        })
        .sum()
}

fn step(pose: &Pose, basis: &[Vector3<f64>; 2], d: &SVector<f64, 5>) -> Pose {
    let rotation = Rotation3::new(Vector3::new(d[0], d[1], d[2]));
    let t = pose.t + basis[0] * d[3] + basis[1] * d[4];
    Pose {
        r: pose.r * rotation.matrix(),
        t: t.normalize(),
    }
}

fn check_pose(pose: &Pose) -> Result<(), GeometryError> {
    if let Some(index) = pose
        .r
        .iter()
        .chain(pose.t.iter())
        .position(|v| !v.is_finite())
    {
        return Err(GeometryError::NonFinite {
            array: "pose (rotation column-major, then translation)",
            index,
        });
    }
    let orthogonality = (pose.r.transpose() * pose.r - Matrix3::identity()).amax();
    if orthogonality > 1e-6 || pose.r.determinant() < 0.0 {
        return Err(GeometryError::Degenerate {
            what: format!(
                "the pose's rotation is not a rotation (|R^T R - I| = {orthogonality:.1e})"
            ),
        });
    }
    let t_norm = pose.t.norm();
    if t_norm.is_nan() || t_norm <= 1e-12 {
        return Err(GeometryError::Degenerate {
            what: "the pose's translation is zero: E = [t]x R is not defined".into(),
        });
    }
    Ok(())
}

/// Refines `pose` (`X2 = R X1 + t`) on `corr` (camera-normalised) by Levenberg-Marquardt
/// on the robust Sampson cost `sum_i w_i rho(r_i^2)`, `w` the optional non-negative
/// per-correspondence `weights` (1 without). The result costs at most what `pose` costs;
/// a pose at a minimum (zero residuals, or zero gradient) comes back unchanged.
///
/// Errors on fewer than [`MIN_REFINE_POINTS`] correspondences, non-finite or mismatched input,
/// negative weights, a rotation that is not one, a zero translation, or an invalid loss
/// scale.
pub fn refine_pose(
    corr: &[Correspondence],
    weights: Option<&[f64]>,
    pose: &Pose,
    opts: &RefineOptions,
) -> Result<RefinedPose, GeometryError> {
    opts.loss.check()?;
    check_finite_corr(corr)?;
    if corr.len() < MIN_REFINE_POINTS {
        return Err(GeometryError::TooFewPoints {
            needed: MIN_REFINE_POINTS,
            got: corr.len(),
        });
    }
    if let Some(w) = weights {
        check_per_correspondence("weights", w, corr.len())?;
        if let Some((index, &value)) = w.iter().enumerate().find(|(_, v)| v.is_nan() || **v < 0.0) {
            return Err(GeometryError::NegativeWeight { index, value });
        }
    }
    check_pose(pose)?;
    let mut pose = Pose {
        r: pose.r,
        t: pose.t.normalize(),
    };
    let loss = opts.loss;
    let mut cost = total_cost(corr, weights, &pose.essential(), &loss);
    let initial_cost = cost;
    let mut lambda = 1e-3;
    let mut iterations = 0;
    let mut normal = None;
    while iterations < opts.max_iterations {
        iterations += 1;
        let basis = tangent_basis(&pose.t);
        let (h, g) = match normal {
            Some(hg) => hg,
            None => {
                let de = essential_derivatives(&pose, &basis);
                let e = pose.essential();
                let mut h = SMatrix::<f64, 5, 5>::zeros();
                let mut g = SVector::<f64, 5>::zeros();
                for (i, p) in corr.iter().enumerate() {
                    let Some((r, grad)) = residual_and_gradient(p, &e) else {
                        continue;
                    };
                    let w = weights.map_or(1.0, |w| w[i]) * loss.weight(r * r);
                    if w == 0.0 {
                        continue;
                    }
                    let j = SVector::<f64, 5>::from_fn(|k, _| grad.dot(&de[k]));
                    h.ger(w, &j, &j, 1.0);
                    g.axpy(w * r, &j, 1.0);
                }
                (h, g)
            }
        };
        normal = Some((h, g));
        // A NaN gradient stops too (the cost was finite where it was taken).
        if g.norm().is_nan() || g.norm() < opts.gradient_tolerance {
            break;
        }
        let mut damped = h;
        for k in 0..5 {
            damped[(k, k)] += lambda;
        }
        let Some(d) = damped.cholesky().map(|c| -c.solve(&g)) else {
            lambda *= 10.0;
            continue;
        };
        if d.norm().is_nan() || d.norm() < opts.step_tolerance {
            break;
        }
        let candidate = step(&pose, &basis, &d);
        let new_cost = total_cost(corr, weights, &candidate.essential(), &loss);
        if new_cost < cost {
            let decrease = cost - new_cost;
            pose = candidate;
            cost = new_cost;
            normal = None;
            lambda = (lambda / 10.0).max(1e-10);
            if decrease <= opts.relative_cost_tolerance * cost {
                break;
            }
        } else {
            lambda = (lambda * 10.0).min(1e10);
            if lambda >= 1e10 {
                break;
            }
        }
    }
    Ok(RefinedPose {
        pose,
        cost,
        initial_cost,
        iterations,
    })
}

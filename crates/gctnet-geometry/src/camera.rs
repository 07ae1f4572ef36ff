//! Pinhole intrinsics: pixels to the camera-normalised coordinates that every other
//! function here (and the network's input, docs/architecture.md, "Geometry") uses.

use nalgebra::Matrix3;

use super::{Correspondence, GeometryError};

/// Pinhole intrinsics without skew: `K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub struct Intrinsics {
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
}

impl Intrinsics {
    /// From the focal lengths and the principal point, in pixels.
    pub fn new(fx: f64, fy: f64, cx: f64, cy: f64) -> Self {
        Self { fx, fy, cx, cy }
    }

    /// The usual guess for an uncalibrated camera of an image `width` x `height` pixels:
    /// focal length 1.2 x the larger side, square pixels, principal point at the centre.
    pub fn guess(width: usize, height: usize) -> Self {
        let f = 1.2 * width.max(height) as f64;
        Self::new(f, f, width as f64 / 2.0, height as f64 / 2.0)
    }

    /// [`Intrinsics::guess`] for an image of unknown size that holds `points` (pixels):
    /// at least as large as the farthest coordinate, at least 1 x 1.
    pub fn guess_for_points(points: impl IntoIterator<Item = [f64; 2]>) -> Self {
        let (w, h) = points
            .into_iter()
            .fold((1.0_f64, 1.0_f64), |(w, h), p| (w.max(p[0]), h.max(p[1])));
        Self::guess(w.ceil() as usize, h.ceil() as usize)
    }

    /// From a 3x3 `K`. Rejects non-finite entries, a zero or negative focal length, a
    /// non-zero skew or lower part, and a last row other than `[0, 0, 1]`: those are
    /// not representable here, and silently dropping them would shift every point.
    pub fn from_matrix(k: &Matrix3<f64>) -> Result<Self, GeometryError> {
        if let Some(index) = k.iter().position(|v| !v.is_finite()) {
            return Err(GeometryError::NonFinite {
                array: "intrinsics matrix (column-major)",
                index,
            });
        }
        let bad = |what: String| Err(GeometryError::Degenerate { what });
        if k[(0, 1)] != 0.0 || k[(1, 0)] != 0.0 {
            return bad(format!(
                "intrinsics K[0][1] = {}, K[1][0] = {}: skew is not supported",
                k[(0, 1)],
                k[(1, 0)]
            ));
        }
        if k[(2, 0)] != 0.0 || k[(2, 1)] != 0.0 || k[(2, 2)] != 1.0 {
            return bad(format!(
                "intrinsics last row is [{}, {}, {}], expected [0, 0, 1]",
                k[(2, 0)],
                k[(2, 1)],
                k[(2, 2)]
            ));
        }
        if !(k[(0, 0)] > 0.0 && k[(1, 1)] > 0.0) {
            return bad(format!(
                "intrinsics focal lengths fx = {}, fy = {} must be positive",
                k[(0, 0)],
                k[(1, 1)]
            ));
        }
        Ok(Self {
            fx: k[(0, 0)],
            fy: k[(1, 1)],
            cx: k[(0, 2)],
            cy: k[(1, 2)],
        })
    }

    /// The 3x3 `K`.
    pub fn to_matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// Pixel `(u, v)` to normalised `((u - cx) / fx, (v - cy) / fy)`, as OpenCV's
    /// `recoverPose` normalises its input points.
    pub fn normalize(&self, px: [f64; 2]) -> [f64; 2] {
        [(px[0] - self.cx) / self.fx, (px[1] - self.cy) / self.fy]
    }

    /// Normalised `(x, y)` back to pixels `(x fx + cx, y fy + cy)`.
    pub fn denormalize(&self, p: [f64; 2]) -> [f64; 2] {
        [p[0] * self.fx + self.cx, p[1] * self.fy + self.cy]
    }
}

/// Pixel correspondences `(u1, v1, u2, v2)` to camera-normalised ones, `k1` for image 1
/// and `k2` for image 2.
pub fn normalize_correspondences(
    px: &[Correspondence],
    k1: &Intrinsics,
    k2: &Intrinsics,
) -> Vec<Correspondence> {
    px.iter()
        .map(|c| {
            let [x1, y1] = k1.normalize([c[0], c[1]]);
            let [x2, y2] = k2.normalize([c[2], c[3]]);
            [x1, y1, x2, y2]
        })
        .collect()
}

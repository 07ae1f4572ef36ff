//! The numbers both backends and the input checks share: the instance-norm epsilons of
//! the blocks (docs/architecture.md, "Primitive layers") and the limits an input must meet
//! (docs/architecture.md, "Camera normalisation" and "Weighted eight-point"). A leaf: it
//! imports nothing, so the error messages can quote the limits.

/// InstanceNorm eps of the ResNet blocks.
pub const IN_EPS: f64 = 1e-5;

/// InstanceNorm eps of the `conv_group`s and of GCGT's side path.
pub const IN_EPS_GROUP: f64 = 1e-3;

/// The largest coordinate magnitude accepted as camera-normalised. A normalised
/// coordinate is the tangent of the angle between a ray and the optical axis
/// (`(u - cx) / fx`), so `|x| > 100` means a ray 89.4 degrees off the axis: a field of view
/// of about 179 degrees, which no pinhole camera images. Pixel coordinates exceed it for
/// every point more than 100 pixels from the image origin, so a pixel-coordinate input of
/// any image wider than about 100 pixels is caught.
pub const PIXEL_LIKE_MAGNITUDE: f64 = 100.0;

/// The distinct points each image needs: the eight-point step determines E from 8
/// correspondences in general position (docs/architecture.md, "Weighted eight-point").
pub const MIN_DISTINCT_POINTS: usize = 8;

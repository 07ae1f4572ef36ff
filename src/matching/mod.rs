//! Images in, putative matches out: SIFT detection and description (Lowe 2004, computed
//! as OpenCV's `SIFT_create` computes it: `sift`, `scale_space`, `sift_descriptor`) and
//! nearest-neighbour matching, the way the authors' data pipeline builds GCT-Net's input
//! (docs/architecture.md, "Input"; paper, "Implementation details": N = 2000 SIFT
//! correspondences).
//!
//! This module feeds [`crate::api`] and knows nothing of the network: its output is
//! matches in pixels, which [`crate::Pruner::prune_pixels`] normalises and prunes. Each
//! step can be swapped for a matcher's own: [`detect`] gives [`Features`], which any
//! 128-dimensional descriptor can fill; [`match_features`] pairs them; [`ImageMatches`]
//! gives the pixel rows.
//!
//! ```no_run
//! use gctnet::matching::{self, GrayImage, MatchOptions};
//! # fn main() -> gctnet::Result<()> {
//! let img1 = GrayImage::open("left.png")?;
//! let img2 = GrayImage::open("right.png")?;
//! let matches = matching::detect_and_match(&img1, &img2, &MatchOptions::default())?;
//! println!("{} putative matches", matches.len());
//! # Ok(()) }
//! ```
//!
//! Only built with the `images` feature (on by default).

pub mod draw;
mod scale_space;
mod sift;
mod sift_descriptor;

use std::path::{Path, PathBuf};

use image::DynamicImage;

/// The image crate of [`GrayImage::from_image`], re-exported so that callers use the same
/// version.
pub use image;
use nalgebra::DMatrix;

/// Length of a SIFT descriptor.
pub const DESCRIPTOR_LEN: usize = sift::DESCRIPTOR_LEN;

/// The smallest side, in pixels, an image may have. SIFT's first octave needs a 16-pixel
/// plane and keypoints keep a border from the edge; anything smaller has no keypoints.
pub const MIN_SIDE: usize = 16;

/// An image that cannot be read or has nothing to match.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    /// The file is missing, unreadable or not a decodable image.
    #[error("{file}: cannot read the image: {reason}")]
    Read {
        /// The image file.
        file: PathBuf,
        /// What the decoder or the operating system said.
        reason: String,
    },
    /// Too small for SIFT.
    #[error("{image}: {width} x {height} px is too small for SIFT (at least {min} x {min} px)")]
    TooSmall {
        /// The image's name (its file, where it came from one).
        image: String,
        /// Width in pixels.
        width: usize,
        /// Height in pixels.
        height: usize,
        /// [`MIN_SIDE`].
        min: usize,
    },
    /// Detection found nothing (a blank or textureless image).
    #[error("{image}: no SIFT keypoints found (is the image blank or without texture?)")]
    NoKeypoints {
        /// The image's name.
        image: String,
    },
    /// Anything else wrong with an image, the features or the options (the message says
    /// what).
    #[error("{image}: {reason}")]
    Invalid {
        /// The image's name, or what else is at fault.
        image: String,
        /// What is wrong.
        reason: String,
    },
}

/// A grey image for detection: intensities in 0..255 (OpenCV's scale for SIFT), row-major.
#[derive(Debug, Clone)]
pub struct GrayImage {
    name: String,
    width: usize,
    height: usize,
    pixels: Vec<f32>,
}

impl GrayImage {
    /// An image from row-major intensities in 0..255. `name` appears in errors.
    pub fn new(
        name: impl Into<String>,
        width: usize,
        height: usize,
        pixels: Vec<f32>,
    ) -> Result<Self, ImageError> {
        let name = name.into();
        if width.checked_mul(height) != Some(pixels.len()) {
            return Err(ImageError::Invalid {
                image: name,
                reason: format!(
                    "{} intensities given for a {width} x {height} image",
                    pixels.len()
                ),
            });
        }
        if let Some(v) = pixels.iter().find(|v| !v.is_finite()) {
            return Err(ImageError::Invalid {
                image: name,
                reason: format!("intensity {v} is not finite"),
            });
        }
        Ok(Self {
            name,
            width,
            height,
            pixels,
        })
    }

    /// The grey version of a decoded image, named `name` in errors. Colour becomes grey
    /// with ITU-R BT.601 weights like OpenCV's `cvtColor(RGB2GRAY)` (for 8-bit images
    /// in its fixed-point rounding, so grey values equal OpenCV's); 16-bit and float
    /// images keep their precision; alpha is ignored.
    pub fn from_image(name: impl Into<String>, img: &DynamicImage) -> Self {
        let (width, height) = (img.width() as usize, img.height() as usize);
        let pixels = match img {
            DynamicImage::ImageLuma8(g) => g.as_raw().iter().map(|&v| f32::from(v)).collect(),
            DynamicImage::ImageLumaA8(g) => g.pixels().map(|p| f32::from(p.0[0])).collect(),
            // 257 maps 65535 to 255, so an 8-bit image widened to 16 bits is unchanged.
            DynamicImage::ImageLuma16(g) => {
                g.as_raw().iter().map(|&v| f32::from(v) / 257.0).collect()
            }
            DynamicImage::ImageLumaA16(g) => {
                g.pixels().map(|p| f32::from(p.0[0]) / 257.0).collect()
            }
            DynamicImage::ImageRgb8(_) | DynamicImage::ImageRgba8(_) => {
                let rgb = img.to_rgb8();
                rgb.pixels().map(|p| grey_u8(p.0)).collect()
            }
            _ => {
                let rgb = img.to_rgb32f();
                rgb.pixels()
                    .map(|p| 255.0 * (0.299 * p.0[0] + 0.587 * p.0[1] + 0.114 * p.0[2]))
                    .collect()
            }
        };
        Self {
            name: name.into(),
            width,
            height,
            pixels,
        }
    }

    /// Decodes an image file (PNG or JPEG; 8 or 16 bits; grey, RGB or RGBA) to grey.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, ImageError> {
        let path = path.as_ref();
        Ok(Self::from_image(
            path.display().to_string(),
            &open_image(path)?,
        ))
    }

    /// The name errors use.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Row-major intensities in 0..255.
    pub fn pixels(&self) -> &[f32] {
        &self.pixels
    }
}

/// OpenCV's 8-bit RGB-to-grey: BT.601 weights in 14-bit fixed point, rounded.
fn grey_u8([r, g, b]: [u8; 3]) -> f32 {
    const SHIFT: u32 = 14;
    const WEIGHTS: [u32; 3] = [4899, 9617, 1868];
    let sum = WEIGHTS[0] * u32::from(r) + WEIGHTS[1] * u32::from(g) + WEIGHTS[2] * u32::from(b);
    let v = (sum + (1 << (SHIFT - 1))) >> SHIFT;
    v as f32
}

/// Decodes an image file, naming the file in every error.
pub fn open_image(path: impl AsRef<Path>) -> Result<DynamicImage, ImageError> {
    let path = path.as_ref();
    let read_err = |reason: String| ImageError::Read {
        file: path.to_path_buf(),
        reason,
    };
    let reader = image::ImageReader::open(path)
        .map_err(|e| read_err(e.to_string()))?
        .with_guessed_format()
        .map_err(|e| read_err(e.to_string()))?;
    if reader.format().is_none() {
        return Err(read_err("not a PNG or JPEG image".into()));
    }
    reader.decode().map_err(|e| read_err(e.to_string()))
}

/// How keypoints are detected and matched. The defaults follow the authors' pipeline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MatchOptions {
    /// Keypoints kept per image, the strongest by SIFT response (2000, as GCT-Net was
    /// trained).
    pub max_keypoints: usize,
    /// Lowe's ratio test on descriptor distances (best < ratio x second best), or `None`
    /// (the default) for the plain nearest neighbour: GCT-Net expects the raw
    /// nearest-neighbour set, outliers included.
    pub ratio: Option<f32>,
    /// SIFT's contrast threshold. The authors' SIFT dump uses 1e-5, so that
    /// `max_keypoints`, not contrast, decides which keypoints survive.
    pub contrast_threshold: f64,
    /// Upsample 2x before the first octave (OpenCV's default, which the authors used).
    /// Off is about 3x faster and finds fewer, larger-scale keypoints.
    pub upsample: bool,
}

impl Default for MatchOptions {
    fn default() -> Self {
        Self {
            max_keypoints: 2000,
            ratio: None,
            contrast_threshold: 1e-5,
            upsample: true,
        }
    }
}

impl MatchOptions {
    fn check(&self) -> Result<(), ImageError> {
        let bad = |reason: String| {
            Err(ImageError::Invalid {
                image: "match options".into(),
                reason,
            })
        };
        if self.max_keypoints == 0 {
            return bad("max_keypoints must be at least 1".into());
        }
        if let Some(r) = self.ratio {
            if !(r > 0.0 && r <= 1.0) {
                return bad(format!("the ratio must be in (0, 1], got {r}"));
            }
        }
        if !(self.contrast_threshold >= 0.0 && self.contrast_threshold.is_finite()) {
            return bad(format!(
                "the contrast threshold must be finite and non-negative, got {}",
                self.contrast_threshold
            ));
        }
        Ok(())
    }
}

/// A detected keypoint, in pixels of its image (x to the right, y down, the centre of
/// the top-left pixel at (0, 0), as OpenCV).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Keypoint {
    /// Column.
    pub x: f64,
    /// Row.
    pub y: f64,
    /// Diameter of the described neighbourhood, in pixels.
    pub size: f64,
    /// Dominant orientation, degrees.
    pub angle: f64,
    /// Contrast at the extremum: what "strongest" ranks by.
    pub response: f64,
}

/// Keypoints of one image and their descriptors, strongest first.
#[derive(Debug, Clone, Default)]
pub struct Features {
    /// One per descriptor.
    pub keypoints: Vec<Keypoint>,
    /// One 128-dimensional descriptor per keypoint.
    pub descriptors: Vec<[f32; DESCRIPTOR_LEN]>,
}

impl Features {
    /// How many keypoints.
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }
}

/// Putative matches between two images: every keypoint of image 1 with its nearest
/// neighbour in image 2 (those that pass the ratio test, when one is asked for).
#[derive(Debug, Clone)]
pub struct ImageMatches {
    /// Keypoints of image 1.
    pub keypoints1: Vec<Keypoint>,
    /// Keypoints of image 2.
    pub keypoints2: Vec<Keypoint>,
    /// `[i, j]`: keypoint `i` of image 1 matches keypoint `j` of image 2.
    pub matches: Vec<[usize; 2]>,
    /// Euclidean descriptor distance of each match.
    pub distances: Vec<f32>,
    /// Each match's distance over the distance to the second-nearest neighbour in image 2
    /// (Lowe's ratio; 0 where image 2 has one keypoint).
    pub ratios: Vec<f32>,
    /// Whether each match is mutual: keypoint `i` is also the nearest neighbour in image
    /// 1 of its match `j`.
    pub mutual: Vec<bool>,
}

impl ImageMatches {
    /// How many matches.
    pub fn len(&self) -> usize {
        self.matches.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.matches.is_empty()
    }

    /// The matches as `(x1, y1, x2, y2)` rows in pixels, the input of
    /// [`crate::Pruner::prune_pixels`].
    pub fn pixels(&self) -> Vec<[f64; 4]> {
        self.matches
            .iter()
            .map(|&[i, j]| {
                let (a, b) = (&self.keypoints1[i], &self.keypoints2[j]);
                [a.x, a.y, b.x, b.y]
            })
            .collect()
    }

    /// The side channels of a checkpoint that reads them after each match's coordinates
    /// (OANet's, docs/oanet.md, "Side channels"), row-major `[N * count]`: with two, each
    /// match's ratio then its mutual flag (0 or 1). A checkpoint with one does not record
    /// which of the two it was trained on, so one is refused.
    pub fn side_channels(&self, count: usize) -> Result<Vec<f64>, ImageError> {
        match count {
            0 => Ok(Vec::new()),
            2 => Ok(self
                .ratios
                .iter()
                .zip(&self.mutual)
                .flat_map(|(&r, &m)| [f64::from(r), f64::from(u8::from(m))])
                .collect()),
            _ => Err(ImageError::Invalid {
                image: "the matches".into(),
                reason: format!(
                    "the checkpoint reads {count} side channel(s) per match; the matcher gives two (ratio test, mutual check), and a checkpoint with one does not record which"
                ),
            }),
        }
    }
}

/// Detects SIFT keypoints, keeps the `max_keypoints` strongest and describes them,
/// strongest first (ties by x, then y). One detection uses the rayon thread pool where
/// it has more than one thread.
pub fn detect(img: &GrayImage, options: &MatchOptions) -> Result<Features, ImageError> {
    options.check()?;
    if img.width < MIN_SIDE || img.height < MIN_SIDE {
        return Err(ImageError::TooSmall {
            image: img.name.clone(),
            width: img.width,
            height: img.height,
            min: MIN_SIDE,
        });
    }
    let (keypoints, descriptors) = sift::detect_and_describe(
        &img.pixels,
        img.width,
        img.height,
        &sift::SiftParams {
            max_keypoints: options.max_keypoints,
            contrast_threshold: options.contrast_threshold,
            upsample: options.upsample,
        },
    );
    if keypoints.is_empty() {
        return Err(ImageError::NoKeypoints {
            image: img.name.clone(),
        });
    }
    let keypoints = keypoints
        .iter()
        .map(|k| Keypoint {
            x: f64::from(k.x),
            y: f64::from(k.y),
            size: f64::from(k.size),
            angle: f64::from(k.angle),
            response: f64::from(k.response),
        })
        .collect();
    Ok(Features {
        keypoints,
        descriptors,
    })
}

/// Matches each keypoint of `f1` to its L2 nearest neighbour in `f2` (first on ties),
/// keeping only those that pass the ratio test when `options.ratio` is set.
pub fn match_features(
    f1: &Features,
    f2: &Features,
    options: &MatchOptions,
) -> Result<ImageMatches, ImageError> {
    options.check()?;
    for (name, f) in [("features of image 1", f1), ("features of image 2", f2)] {
        if f.keypoints.len() != f.descriptors.len() {
            return Err(ImageError::Invalid {
                image: name.into(),
                reason: format!(
                    "{} keypoints but {} descriptors",
                    f.keypoints.len(),
                    f.descriptors.len()
                ),
            });
        }
    }
    for (name, f) in [("features of image 1", f1), ("features of image 2", f2)] {
        if let Some(i) = f
            .descriptors
            .iter()
            .position(|d| d.iter().any(|v| !v.is_finite()))
        {
            return Err(ImageError::Invalid {
                image: name.into(),
                reason: format!("descriptor {i} holds a non-finite value"),
            });
        }
    }
    let nearest = nearest_neighbours(f1, f2);
    let ratio_sq = options.ratio.map(|r| f64::from(r) * f64::from(r));
    let mut out = ImageMatches {
        keypoints1: f1.keypoints.clone(),
        keypoints2: f2.keypoints.clone(),
        matches: Vec::new(),
        distances: Vec::new(),
        ratios: Vec::new(),
        mutual: Vec::new(),
    };
    for (i, &(j, d, second)) in nearest.forward.iter().enumerate() {
        // Lowe's test on squared distances; a lone candidate (no second) passes.
        if let Some(r2) = ratio_sq {
            if !(second.is_infinite() || d < r2 * second) {
                continue;
            }
        }
        out.matches.push([i, j]);
        out.distances.push(d.sqrt() as f32);
        out.ratios.push(if second.is_finite() && second > 0.0 {
            (d / second).sqrt() as f32
        } else {
            0.0
        });
        out.mutual.push(nearest.reverse[j] == i);
    }
    Ok(out)
}

/// The nearest neighbours both ways between two descriptor sets.
struct Nearest {
    /// For each descriptor of image 1: the index of its nearest neighbour in image 2
    /// (the first on ties), the squared distance to it, and to the second nearest
    /// (infinite where image 2 has one).
    forward: Vec<(usize, f64, f64)>,
    /// For each descriptor of image 2: the index of its nearest neighbour in image 1
    /// (the first on ties).
    reverse: Vec<usize>,
}

/// Rows of image 1's descriptors per block of the distance computation: bounds the
/// memory to `BLOCK x n2` distances whatever the keypoint counts.
const BLOCK: usize = 256;

/// The nearest neighbours of every descriptor of `f1` in `f2` and of every descriptor of
/// `f2` in `f1`, from one set of distances.
///
/// Squared distances come from `|a|^2 + |b|^2 - 2 a.b` with the products as one matrix
/// product per block, far cheaper than one distance at a time (README, "Time per stage").
/// In f64 this is exact for SIFT descriptors, which hold integers below 256 (OpenCV
/// rounds them; so does [`detect`]), so the choice equals the direct computation's.
fn nearest_neighbours(f1: &Features, f2: &Features) -> Nearest {
    use rayon::prelude::*;
    let (n1, n2) = (f1.len(), f2.len());
    if n1 == 0 || n2 == 0 {
        return Nearest {
            forward: Vec::new(),
            reverse: vec![0; n2],
        };
    }
    let to_f64 = |d: &[[f32; DESCRIPTOR_LEN]]| {
        DMatrix::from_row_iterator(
            d.len(),
            DESCRIPTOR_LEN,
            d.iter().flatten().map(|&v| f64::from(v)),
        )
    };
    let b = to_f64(&f2.descriptors);
    let b_sq: Vec<f64> = b.row_iter().map(|r| r.norm_squared()).collect();
    // Per block of image 1's rows: each row's nearest and second nearest in image 2, and
    // each column's nearest row within the block.
    let blocks: Vec<_> = f1
        .descriptors
        .par_chunks(BLOCK)
        .enumerate()
        .map(|(k, rows)| {
            let a = to_f64(rows);
            let dots = &a * b.transpose();
            let mut columns = vec![(f64::INFINITY, 0); n2];
            let forward: Vec<(usize, f64, f64)> = (0..rows.len())
                .map(|i| {
                    let a_sq = a.row(i).norm_squared();
                    let (mut j_best, mut best, mut second) = (0, f64::INFINITY, f64::INFINITY);
                    for (j, column) in columns.iter_mut().enumerate() {
                        let d = (a_sq + b_sq[j] - 2.0 * dots[(i, j)]).max(0.0);
                        if d < best {
                            (second, best, j_best) = (best, d, j);
                        } else if d < second {
                            second = d;
                        }
                        if d < column.0 {
                            *column = (d, k * BLOCK + i);
                        }
                    }
                    (j_best, best, second)
                })
                .collect();
            (forward, columns)
        })
        .collect();
    let mut reverse = vec![(f64::INFINITY, 0); n2];
    let mut forward = Vec::with_capacity(n1);
    // In block order, a strictly smaller distance wins: ties go to the first row.
    for (rows, columns) in blocks {
        forward.extend(rows);
        for (best, candidate) in reverse.iter_mut().zip(columns) {
            if candidate.0 < best.0 {
                *best = candidate;
            }
        }
    }
    Nearest {
        forward,
        reverse: reverse.into_iter().map(|(_, i)| i).collect(),
    }
}

/// [`detect`] on both images, then [`match_features`].
pub fn detect_and_match(
    img1: &GrayImage,
    img2: &GrayImage,
    options: &MatchOptions,
) -> Result<ImageMatches, ImageError> {
    // The two images in parallel where the thread pool has room.
    let (f1, f2) = rayon::join(|| detect(img1, options), || detect(img2, options));
    match_features(&f1?, &f2?, options)
}

/// The usual guess for an uncalibrated camera ([`Intrinsics::guess`]).
///
/// [`Intrinsics::guess`]: crate::geometry::Intrinsics::guess
pub fn guess_intrinsics(width: usize, height: usize) -> crate::geometry::Intrinsics {
    crate::geometry::Intrinsics::guess(width, height)
}

//! A picture of a pruned match set: both images side by side, accepted matches in green,
//! rejected ones in red, a caption band underneath.

use image::{DynamicImage, Rgb, RgbImage};
use imageproc::drawing::{draw_antialiased_line_segment_mut, draw_filled_circle_mut};
use imageproc::pixelops::interpolate;

/// Accepted matches: green.
pub const ACCEPTED: Rgb<u8> = Rgb([40, 230, 60]);
/// Rejected matches: red.
pub const REJECTED: Rgb<u8> = Rgb([235, 40, 40]);

/// How much of the picture the matches may cover before they are thinned out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DrawOptions {
    /// At most this many accepted matches are drawn (evenly spaced in input order).
    pub max_accepted: usize,
    /// At most this many rejected matches are drawn; they go underneath the accepted.
    pub max_rejected: usize,
}

impl DrawOptions {
    /// A density that stays readable: about one accepted match per 4000 px² of the two
    /// images (at least 30, at most 300), and half as many rejected ones.
    pub fn for_images(img1: &DynamicImage, img2: &DynamicImage) -> Self {
        let area = f64::from(img1.width()) * f64::from(img1.height())
            + f64::from(img2.width()) * f64::from(img2.height());
        let accepted = ((area / 4000.0) as usize).clamp(30, 300);
        Self {
            max_accepted: accepted,
            max_rejected: accepted / 2,
        }
    }
}

/// Indices of `mask == want`, thinned to at most `max` at an even stride.
pub fn subsample(mask: &[bool], want: bool, max: usize) -> Vec<usize> {
    let all: Vec<usize> = (0..mask.len()).filter(|&i| mask[i] == want).collect();
    if all.len() <= max {
        return all;
    }
    (0..max).map(|k| all[k * all.len() / max]).collect()
}

const GLYPH: u32 = 8;

fn text_width(line: &str, scale: u32) -> u32 {
    line.chars().count() as u32 * GLYPH * scale
}

/// Writes `line` in the 8x8 bitmap font at `scale`, top-left at (x, y), clipped.
fn draw_text(canvas: &mut RgbImage, line: &str, x: u32, y: u32, scale: u32, colour: Rgb<u8>) {
    for (k, c) in line.chars().enumerate() {
        let rows = font8x8::legacy::BASIC_LEGACY
            .get(c as usize)
            .copied()
            .unwrap_or(font8x8::legacy::BASIC_LEGACY[b'?' as usize]);
        for (r, bits) in rows.iter().enumerate() {
            for b in 0..GLYPH {
                // Bit 0 is the leftmost pixel of a row.
                if bits & (1 << b) == 0 {
                    continue;
                }
                for dy in 0..scale {
                    for dx in 0..scale {
                        let px = x + (k as u32 * GLYPH + b) * scale + dx;
                        let py = y + r as u32 * scale + dy;
                        if px < canvas.width() && py < canvas.height() {
                            canvas.put_pixel(px, py, colour);
                        }
                    }
                }
            }
        }
    }
}

/// Both images side by side (image 2 to the right of image 1, tops aligned), the matches
/// drawn as lines from `pixels` rows `(x1, y1, x2, y2)`, green where `accepted`, red
/// elsewhere, thinned by `options`; `caption` lines in a band underneath.
pub fn draw_matches(
    img1: &DynamicImage,
    img2: &DynamicImage,
    pixels: &[[f64; 4]],
    accepted: &[bool],
    caption: &[String],
    options: &DrawOptions,
) -> RgbImage {
    let (a, b) = (img1.to_rgb8(), img2.to_rgb8());
    let width = a.width() + b.width();
    let scale = if caption
        .iter()
        .all(|l| text_width(l, 2) + 2 * GLYPH <= width)
    {
        2
    } else {
        1
    };
    let line_height = (GLYPH + 3) * scale;
    let band = caption.len() as u32 * line_height + if caption.is_empty() { 0 } else { 6 };
    let height = a.height().max(b.height()) + band;
    let mut canvas = RgbImage::new(width, height);
    // Photos dimmed a little so that the lines stand out.
    for (src, x0) in [(&a, 0), (&b, a.width())] {
        for (x, y, p) in src.enumerate_pixels() {
            canvas.put_pixel(x0 + x, y, interpolate(*p, Rgb([0, 0, 0]), 0.75));
        }
    }
    let shift = f64::from(a.width());
    let n = pixels.len().min(accepted.len());
    let accepted = &accepted[..n];
    let mut line = |i: usize, colour: Rgb<u8>| {
        let [x1, y1, x2, y2] = pixels[i];
        let p = (x1.round() as i32, y1.round() as i32);
        let q = ((x2 + shift).round() as i32, y2.round() as i32);
        draw_antialiased_line_segment_mut(&mut canvas, p, q, colour, interpolate);
        draw_filled_circle_mut(&mut canvas, p, 2, colour);
        draw_filled_circle_mut(&mut canvas, q, 2, colour);
    };
    for i in subsample(accepted, false, options.max_rejected) {
        line(i, REJECTED);
    }
    for i in subsample(accepted, true, options.max_accepted) {
        line(i, ACCEPTED);
    }
    let top = a.height().max(b.height()) + 4;
    for (k, l) in caption.iter().enumerate() {
        draw_text(
            &mut canvas,
            l,
            GLYPH,
            top + k as u32 * line_height,
            scale,
            Rgb([235, 235, 235]),
        );
    }
    canvas
}

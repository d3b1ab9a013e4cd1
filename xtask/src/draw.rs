//! Small drawing helpers for the pictures the tasks write: grey to colour, text in an 8×8 bitmap
//! font, outlines of poses.

use font8x8::legacy::BASIC_LEGACY;
use image::{imageops, GrayImage, Rgb, RgbImage};
use imageproc::drawing::draw_line_segment_mut;

/// A colour.
pub type Colour = Rgb<u8>;
/// Green: truth, hits.
pub const GREEN: Colour = Rgb([40, 220, 60]);
/// Red: false alarms.
pub const RED: Colour = Rgb([240, 40, 40]);
/// Yellow: answers, candidates.
pub const YELLOW: Colour = Rgb([250, 210, 30]);
/// White: text.
pub const WHITE: Colour = Rgb([255, 255, 255]);
/// Cyan: features.
pub const CYAN: Colour = Rgb([40, 200, 240]);

/// A grey image from row-major bytes.
pub fn grey(width: u32, height: u32, pixels: &[u8]) -> GrayImage {
    GrayImage::from_fn(width, height, |x, y| image::Luma([pixels[(y * width + x) as usize]]))
}

/// The grey image in colour.
pub fn to_rgb(img: &GrayImage) -> RgbImage {
    RgbImage::from_fn(img.width(), img.height(), |x, y| {
        let v = img.get_pixel(x, y)[0];
        Rgb([v, v, v])
    })
}

/// Resized to `w × h` with a triangle filter.
pub fn resized(img: &GrayImage, w: u32, h: u32) -> GrayImage {
    imageops::resize(img, w, h, imageops::FilterType::Triangle)
}

/// Draws `s` with its top-left at `(x, y)`, each font pixel `scale` px wide, on a dark backing.
pub fn text(img: &mut RgbImage, x: i64, y: i64, s: &str, colour: Colour, scale: u32) {
    let sc = scale as i64;
    for (k, ch) in s.chars().enumerate() {
        let glyph = BASIC_LEGACY[(ch as usize).min(127)];
        let ox = x + k as i64 * 8 * sc;
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..8 {
                let on = bits >> col & 1 == 1;
                for dy in 0..sc {
                    for dx in 0..sc {
                        let (px, py) = (ox + col * sc + dx, y + row as i64 * sc + dy);
                        if px >= 0 && py >= 0 && (px as u32) < img.width() && (py as u32) < img.height() {
                            let p = img.get_pixel_mut(px as u32, py as u32);
                            *p = if on { colour } else { Rgb([p[0] / 3, p[1] / 3, p[2] / 3]) };
                        }
                    }
                }
            }
        }
    }
}

/// A closed polygon through `pts`.
pub fn polygon(img: &mut RgbImage, pts: &[[f64; 2]], colour: Colour) {
    for k in 0..pts.len() {
        let (p, q) = (pts[k], pts[(k + 1) % pts.len()]);
        draw_line_segment_mut(img, (p[0] as f32, p[1] as f32), (q[0] as f32, q[1] as f32), colour);
    }
}

/// A small cross at `p`.
pub fn cross(img: &mut RgbImage, p: [f64; 2], r: f64, colour: Colour) {
    let (x, y) = (p[0] as f32, p[1] as f32);
    let r = r as f32;
    draw_line_segment_mut(img, (x - r, y), (x + r, y), colour);
    draw_line_segment_mut(img, (x, y - r), (x, y + r), colour);
}

/// The outline of a `w × h` image placed by similarity `t = [a, b, tx, ty]`, scaled by `k`.
pub fn pose_outline(t: [f64; 4], w: u32, h: u32, k: f64) -> Vec<[f64; 2]> {
    let [a, b, tx, ty] = t;
    let (w, h) = (w as f64 - 0.5, h as f64 - 0.5);
    [[-0.5, -0.5], [w, -0.5], [w, h], [-0.5, h]]
        .iter()
        .map(|&[x, y]| [(a * x - b * y + tx) * k, (b * x + a * y + ty) * k])
        .collect()
}

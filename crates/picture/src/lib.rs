//! Pictures a person checks at a glance: the drawing helpers behind the CLI's overlays and the
//! project tasks' plots and contact sheets — grey to colour, text in an 8×8 bitmap font, outlines
//! of poses — and [`overlay`], the picture of one localization answer.
//!
//! This crate knows images and coordinates only, nothing of maps or answers: callers pass the
//! pixels and the poses (`[a, b, tx, ty]`, eye px → map px, BRIEF §3). Drawing never panics on
//! shapes or text that fall partly or wholly outside the picture.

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

/// A grey image from row-major floats of any range, stretched between their 0.5th and 99.5th
/// percentiles so that dim and 16-bit images show.
///
/// ```
/// let g = waferloc_picture::grey_stretched(2, 1, &[1000.0, 3000.0]);
/// assert_eq!((g.get_pixel(0, 0)[0], g.get_pixel(1, 0)[0]), (0, 255));
/// ```
pub fn grey_stretched(width: u32, height: u32, pixels: &[f32]) -> GrayImage {
    let mut sorted: Vec<f32> = pixels.iter().copied().filter(|v| v.is_finite()).collect();
    sorted.sort_by(f32::total_cmp);
    let at =
        |q: f64| sorted.get(((sorted.len().saturating_sub(1)) as f64 * q).round() as usize).copied().unwrap_or(0.0);
    let (lo, hi) = (at(0.005), at(0.995));
    let span = (hi - lo).max(f32::EPSILON);
    GrayImage::from_fn(width, height, |x, y| {
        let v = pixels.get((y * width + x) as usize).copied().unwrap_or(0.0);
        image::Luma([((v - lo) / span * 255.0).clamp(0.0, 255.0) as u8])
    })
}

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

/// One pose drawn on an overlay: its outline on the map side, in `colour`, with a label.
pub struct PoseMark {
    /// Eye px → map px, `[a, b, tx, ty]`.
    pub transform: [f64; 4],
    /// The outline's colour.
    pub colour: Colour,
    /// Written beside the outline.
    pub label: String,
}

/// What [`overlay`] draws.
pub struct Overlay<'a> {
    /// The map's pixels around the answer.
    pub map: &'a GrayImage,
    /// Map px of `map`'s top-left pixel.
    pub map_origin: [f64; 2],
    /// The eye-point.
    pub eye: &'a GrayImage,
    /// Poses to outline, the answer first.
    pub poses: Vec<PoseMark>,
    /// Matched features, `(eye px, map px)`, marked on both sides.
    pub matches: &'a [([f64; 2], [f64; 2])],
    /// Lines of text at the top.
    pub caption: Vec<String>,
}

/// The picture of one answer: the map region with the eye-point's outline at each pose and the
/// matched features marked (left), beside the eye-point with its matched features (right), like
/// the paper's Figs. 1–2. Each side is scaled to fit `side` px.
pub fn overlay(o: &Overlay, side: u32) -> RgbImage {
    let fit = |w: u32, h: u32| side as f64 / w.max(h).max(1) as f64;
    let (km, ke) = (fit(o.map.width(), o.map.height()), fit(o.eye.width(), o.eye.height()));
    let size = |w: u32, k: f64| ((w as f64 * k).round() as u32).max(1);
    let map = to_rgb(&resized(o.map, size(o.map.width(), km), size(o.map.height(), km)));
    let eye = to_rgb(&resized(o.eye, size(o.eye.width(), ke), size(o.eye.height(), ke)));
    let top = 14 * o.caption.len().max(1) as u32 + 8;
    let gap = 12;
    let mut img = RgbImage::new(map.width() + gap + eye.width(), top + map.height().max(eye.height()));
    imageops::overlay(&mut img, &map, 0, top as i64);
    let ex = (map.width() + gap) as i64;
    imageops::overlay(&mut img, &eye, ex, top as i64);
    // Pixel centres: map px p sits at ((p − origin) + 0.5)·k − 0.5 on the picture.
    let on_map = |p: [f64; 2]| {
        [((p[0] - o.map_origin[0]) + 0.5) * km - 0.5, ((p[1] - o.map_origin[1]) + 0.5) * km - 0.5 + top as f64]
    };
    let on_eye = |p: [f64; 2]| [(p[0] + 0.5) * ke - 0.5 + ex as f64, (p[1] + 0.5) * ke - 0.5 + top as f64];
    for (e, m) in o.matches {
        cross(&mut img, on_map(*m), 3.0, CYAN);
        cross(&mut img, on_eye(*e), 3.0, CYAN);
    }
    for (k, pose) in o.poses.iter().enumerate().rev() {
        let outline: Vec<[f64; 2]> =
            pose_outline(pose.transform, o.eye.width(), o.eye.height(), 1.0).into_iter().map(on_map).collect();
        polygon(&mut img, &outline, pose.colour);
        // The eye-point's top edge, doubled, says which way is up.
        if let [a, b, ..] = outline[..] {
            polygon(&mut img, &[[a[0], a[1] + 1.0], [b[0], b[1] + 1.0]], pose.colour);
        }
        let at = outline.first().copied().unwrap_or([0.0, 0.0]);
        text(&mut img, at[0] as i64 + 3, at[1] as i64 + 3 + 10 * k as i64, &pose.label, pose.colour, 1);
    }
    for (k, line) in o.caption.iter().enumerate() {
        text(&mut img, 4, 4 + 14 * k as i64, line, WHITE, 1);
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_overlay_shows_both_sides_and_marks_the_pose() {
        let map = GrayImage::from_pixel(400, 300, image::Luma([90]));
        let eye = GrayImage::from_pixel(100, 100, image::Luma([90]));
        let matches = [([10.0, 10.0], [110.0, 60.0])];
        let o = Overlay {
            map: &map,
            map_origin: [0.0, 0.0],
            eye: &eye,
            poses: vec![PoseMark { transform: [1.0, 0.0, 100.0, 50.0], colour: GREEN, label: "found".into() }],
            matches: &matches,
            caption: vec!["eye.png: found".into()],
        };
        let img = overlay(&o, 200);
        assert_eq!(img.width(), 200 + 12 + 200);
        // The outline's top-left corner, at map (99.5, 49.5) → picture (49.5, 24.5 + top).
        let top = 22;
        assert!((0..3).any(|d| *img.get_pixel(50, top + 24 + d) == GREEN), "no outline where the pose puts it");
        // A pose wholly outside the picture is drawn without panicking.
        let far =
            Overlay { poses: vec![PoseMark { transform: [1.0, 0.0, -1e6, 1e6], colour: RED, label: "x".into() }], ..o };
        let _ = overlay(&far, 64);
    }
}

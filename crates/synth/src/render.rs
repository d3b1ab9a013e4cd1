//! Rendering layout geometry into bright-field images, at any pose, analytically.
//!
//! Each layer's coverage is the layer's rectangles convolved with a Gaussian point-spread function
//! (optics plus pixel integration), which is separable for an axis-aligned rectangle:
//! `[Φ((x1−X)/σ) − Φ((x0−X)/σ)]·[Φ((y1−Y)/σ) − Φ((y0−Y)/σ)]`, evaluated at the layout point
//! `(X, Y)` a pixel centre maps to. Layers are composited bottom to top over the substrate. The
//! result is exact for any sub-pixel position, rotation and scale: no resampling of a raster.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::layout::{BBox, Rect, LAYERS};
use crate::seed::{hash_unit, sub_seed};

/// A similarity from image pixels to layout (map) pixels, BRIEF §3:
/// `X = a·x − b·y + tx`, `Y = b·x + a·y + ty`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// `scale·cos(angle)`.
    pub a: f64,
    /// `scale·sin(angle)`.
    pub b: f64,
    /// X translation.
    pub tx: f64,
    /// Y translation.
    pub ty: f64,
}

impl Pose {
    /// The identity shifted so that image pixel (0, 0) lands on layout `(x0, y0)`.
    pub fn translation(x0: f64, y0: f64) -> Self {
        Self { a: 1.0, b: 0.0, tx: x0, ty: y0 }
    }

    /// The pose that puts the centre of a `width × height` image on `centre`, rotated by
    /// `angle_deg` and scaled by `scale` (layout px per image px).
    pub fn centred(centre: [f64; 2], angle_deg: f64, scale: f64, width: u32, height: u32) -> Self {
        let t = angle_deg.to_radians();
        let (a, b) = (scale * t.cos(), scale * t.sin());
        let (cx, cy) = ((width as f64 - 1.0) / 2.0, (height as f64 - 1.0) / 2.0);
        Self { a, b, tx: centre[0] - (a * cx - b * cy), ty: centre[1] - (b * cx + a * cy) }
    }

    /// Maps an image point to the layout.
    pub fn apply(&self, x: f64, y: f64) -> [f64; 2] {
        [self.a * x - self.b * y + self.tx, self.b * x + self.a * y + self.ty]
    }

    /// Layout px per image px.
    pub fn scale(&self) -> f64 {
        self.a.hypot(self.b)
    }

    /// `[a, b, tx, ty]`.
    pub fn to_array(&self) -> [f64; 4] {
        [self.a, self.b, self.tx, self.ty]
    }

    /// The layout box that holds the whole `width × height` image footprint.
    pub fn footprint(&self, width: u32, height: u32) -> BBox {
        let (w, h) = (width as f64 - 0.5, height as f64 - 0.5);
        let pts = [self.apply(-0.5, -0.5), self.apply(w, -0.5), self.apply(-0.5, h), self.apply(w, h)];
        let mut b = BBox { x0: f64::MAX, y0: f64::MAX, x1: f64::MIN, y1: f64::MIN };
        for p in pts {
            b.x0 = b.x0.min(p[0]);
            b.y0 = b.y0.min(p[1]);
            b.x1 = b.x1.max(p[0]);
            b.y1 = b.y1.max(p[1]);
        }
        b
    }
}

/// How the microscope sees the wafer: grey levels and blur.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Optics {
    /// Optical point-spread σ in layout px (pixel integration is added on top). Default 0.6.
    pub psf_sigma_px: f64,
    /// Grey level of the bare substrate, 0..1. Default 0.30.
    pub substrate: f64,
    /// Grey level of each layer, bottom to top. Default `[0.52, 0.16, 0.85]`.
    pub layer_grey: [f64; LAYERS],
    /// Amplitude of the wafer's own surface texture (same in every image). Default 0.012.
    pub texture: f64,
}

impl Default for Optics {
    fn default() -> Self {
        Self { psf_sigma_px: 0.6, substrate: 0.30, layer_grey: [0.52, 0.16, 0.85], texture: 0.012 }
    }
}

/// Geometric process variation, applied to the rectangles before rendering.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct GeometryChange {
    /// Line-width bias per layer, px added to every side (negative shrinks).
    pub bias_px: [f64; LAYERS],
    /// Corner-rounding radius, px (0: sharp corners).
    pub rounding_px: f64,
    /// Misregistration of each layer, px.
    pub shift_px: [[f64; 2]; LAYERS],
    /// Replacement grey level of a layer (its contrast changed or gone), if any.
    pub layer_grey: [Option<f64>; LAYERS],
}

/// Φ, the standard normal CDF (Abramowitz–Stegun 7.1.26 for erf, |error| < 1.5e-7).
fn phi(z: f64) -> f64 {
    let x = z.abs() / std::f64::consts::SQRT_2;
    let t = 1.0 / (1.0 + 0.327_591_1 * x);
    let poly =
        t * (0.254_829_592 + t * (-0.284_496_736 + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
    let erf = 1.0 - poly * (-x * x).exp();
    if z >= 0.0 {
        0.5 * (1.0 + erf)
    } else {
        0.5 * (1.0 - erf)
    }
}

/// Rectangles bucketed on a coarse grid over a layout box, for per-pixel look-up.
struct Buckets {
    x0: f64,
    y0: f64,
    cell: f64,
    nx: usize,
    ny: usize,
    lists: Vec<Vec<u32>>,
}

impl Buckets {
    fn new(rects: &[Rect], area: BBox, reach: f64) -> Self {
        let cell = 16.0;
        let nx = ((area.x1 - area.x0) / cell).ceil().max(1.0) as usize + 1;
        let ny = ((area.y1 - area.y0) / cell).ceil().max(1.0) as usize + 1;
        let mut lists = vec![Vec::new(); nx * ny];
        for (k, r) in rects.iter().enumerate() {
            let i0 = (((r.x0 - reach - area.x0) / cell).floor().max(0.0) as usize).min(nx - 1);
            let i1 = (((r.x1 + reach - area.x0) / cell).floor().max(0.0) as usize).min(nx - 1);
            let j0 = (((r.y0 - reach - area.y0) / cell).floor().max(0.0) as usize).min(ny - 1);
            let j1 = (((r.y1 + reach - area.y0) / cell).floor().max(0.0) as usize).min(ny - 1);
            for j in j0..=j1 {
                for i in i0..=i1 {
                    lists[j * nx + i].push(k as u32);
                }
            }
        }
        Self { x0: area.x0, y0: area.y0, cell, nx, ny, lists }
    }

    fn at(&self, x: f64, y: f64) -> &[u32] {
        let i = ((x - self.x0) / self.cell).floor();
        let j = ((y - self.y0) / self.cell).floor();
        if i < 0.0 || j < 0.0 || i as usize >= self.nx || j as usize >= self.ny {
            return &[];
        }
        &self.lists[j as usize * self.nx + i as usize]
    }
}

/// Smooth value noise in layout coordinates: the wafer's surface texture, the same in every image.
fn texture(seed: u64, x: f64, y: f64) -> f64 {
    let lattice = 6.0;
    let (fx, fy) = (x / lattice, y / lattice);
    let (ix, iy) = (fx.floor(), fy.floor());
    let (tx, ty) = (fx - ix, fy - iy);
    let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
    let v = |i: f64, j: f64| hash_unit(seed, i as i64 as u64, j as i64 as u64) * 2.0 - 1.0;
    let top = v(ix, iy) * (1.0 - sx) + v(ix + 1.0, iy) * sx;
    let bottom = v(ix, iy + 1.0) * (1.0 - sx) + v(ix + 1.0, iy + 1.0) * sx;
    top * (1.0 - sy) + bottom * sy
}

/// Renders `rects` into a `width × height` image at `pose`: noise-free intensities in 0..1, row
/// major, before any image-level variation. `wafer_seed` fixes the wafer's own surface texture.
pub fn render(
    rects: &[Rect],
    pose: &Pose,
    size: (u32, u32),
    optics: &Optics,
    change: &GeometryChange,
    wafer_seed: u64,
) -> Vec<f32> {
    let (width, height) = size;
    let scale = pose.scale();
    let sigma = (optics.psf_sigma_px.powi(2) + scale * scale / 12.0 + change.rounding_px.powi(2)).sqrt();
    // With rounding, the coverage is blurred more and then re-sharpened to the optical edge width,
    // which rounds corners with a radius of about `rounding_px` and keeps straight edges in place.
    let sharp_sigma = (optics.psf_sigma_px.powi(2) + scale * scale / 12.0).sqrt();
    let resharpen = (change.rounding_px > 0.0).then(|| (2.0 * std::f64::consts::PI).sqrt() * sigma / sharp_sigma);
    let varied: Vec<Rect> = rects
        .iter()
        .filter_map(|r| {
            let l = r.layer as usize;
            let (b, s) = (change.bias_px[l], change.shift_px[l]);
            let v = Rect { x0: r.x0 - b + s[0], x1: r.x1 + b + s[0], y0: r.y0 - b + s[1], y1: r.y1 + b + s[1], ..*r };
            (v.x1 > v.x0 && v.y1 > v.y0).then_some(v)
        })
        .collect();
    let reach = 4.5 * sigma + 1.0;
    let area = pose.footprint(width, height).grown(reach);
    let buckets = Buckets::new(&varied, area, reach);
    let grey: [f64; LAYERS] = std::array::from_fn(|l| change.layer_grey[l].unwrap_or(optics.layer_grey[l]));
    let texture_seed = sub_seed(wafer_seed, &[11]);
    let mut out = vec![0f32; width as usize * height as usize];
    out.par_chunks_mut(width as usize).enumerate().for_each(|(y, row)| {
        for (x, px) in row.iter_mut().enumerate() {
            let [gx, gy] = pose.apply(x as f64, y as f64);
            let mut cover = [0f64; LAYERS];
            for &k in buckets.at(gx, gy) {
                let r = &varied[k as usize];
                let fx = phi((r.x1 - gx) / sigma) - phi((r.x0 - gx) / sigma);
                if fx <= 0.0 {
                    continue;
                }
                let fy = phi((r.y1 - gy) / sigma) - phi((r.y0 - gy) / sigma);
                cover[r.layer as usize] += fx * fy;
            }
            let mut v = optics.substrate;
            for l in 0..LAYERS {
                let mut c = cover[l].min(1.0);
                if let Some(k) = resharpen {
                    let lo = phi(-0.5 * k);
                    c = ((phi((c - 0.5) * k) - lo) / (1.0 - 2.0 * lo)).clamp(0.0, 1.0);
                }
                v += (grey[l] - v) * c;
            }
            v += optics.texture * texture(texture_seed, gx, gy);
            *px = v as f32;
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phi_is_accurate() {
        assert!((phi(0.0) - 0.5).abs() < 1e-7);
        assert!((phi(1.0) - 0.841_344_746).abs() < 1e-6);
        assert!((phi(-2.0) - 0.022_750_132).abs() < 1e-6);
    }

    #[test]
    fn a_pixel_centre_inside_a_large_rectangle_sees_its_layer() {
        let rects = [Rect { x0: 10.0, y0: 10.0, x1: 30.0, y1: 30.0, layer: 2 }];
        let optics = Optics { texture: 0.0, ..Optics::default() };
        let img = render(&rects, &Pose::translation(0.0, 0.0), (40, 40), &optics, &GeometryChange::default(), 1);
        assert!((img[20 * 40 + 20] as f64 - optics.layer_grey[2]).abs() < 1e-4);
        assert!((img[2 * 40 + 2] as f64 - optics.substrate).abs() < 1e-4);
        // An edge at x = 10 lies halfway between pixels 9.5 ... the pixel at 10 sees half coverage.
        let mid = img[20 * 40 + 10] as f64;
        let half = (optics.substrate + optics.layer_grey[2]) / 2.0;
        assert!((mid - half).abs() < 1e-3, "{mid} vs {half}");
    }
}

//! The corner detector: a contrast-normalised Shi–Tomasi response, non-maximum suppression, a
//! spread-keeping cap, and Förstner sub-pixel refinement.

use serde::{Deserialize, Serialize};

use crate::image::{box_mean, box_means_at, flat_level, gaussian_kernel, separable_blur, GrayImage};
use crate::plane::Plane;
use crate::FeatureError;

/// A corner feature. Plain data.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Corner {
    /// Sub-pixel x, px (pixel centres at integers).
    pub x: f32,
    /// Sub-pixel y, px.
    pub y: f32,
    /// Contrast-normalised corner strength (unitless; unchanged by scaling the grey levels).
    pub strength: f32,
    /// Dominant edge direction modulo 90°, radians in `[-π/4, π/4)`: for Manhattan geometry the
    /// direction of the layout grid, which rotates with the image and ignores polarity.
    pub orientation: f32,
    /// Direction from the corner into its arms (towards the centroid of the gradient energy
    /// around it), radians in `(-π, π]`, or NaN where the arms balance out. Tells an L-corner
    /// from the same corner turned by 180°, whatever the polarity.
    pub bisector: f32,
}

impl Corner {
    /// How far the corner's bisector lies from the nearest diagonal of the layout grid, radians
    /// in `[0, π/4]`, or NaN without a bisector. A Manhattan L-corner's arms run along the grid,
    /// so its bisector is a grid diagonal (0); debris, scratches and noise make corners at any
    /// angle. Unchanged by rotation, scale and polarity.
    ///
    /// ```
    /// use waferloc_features::Corner;
    /// let l_corner = Corner { x: 0.0, y: 0.0, strength: 1.0, orientation: 0.1, bisector: 0.1 + 3.0 * std::f32::consts::FRAC_PI_4, };
    /// assert!(l_corner.diagonal_deviation() < 1e-6);
    /// let along_an_axis = Corner { bisector: 0.1, ..l_corner };
    /// assert!((along_an_axis.diagonal_deviation() - std::f32::consts::FRAC_PI_4).abs() < 1e-6);
    /// ```
    pub fn diagonal_deviation(&self) -> f32 {
        wrap_quarter(self.bisector - self.orientation - std::f32::consts::FRAC_PI_4).abs()
    }
}

/// Detector parameters. Lengths in px of the image being read.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DetectorConfig {
    /// σ of the pre-smoothing before differentiation. Default 0.7.
    pub derivative_sigma_px: f32,
    /// σ of the structure-tensor window. Default 1.0.
    pub integration_sigma_px: f32,
    /// Radius of the box over which the local gradient energy normalises the response. Default 8.
    pub normalization_radius_px: u32,
    /// Noise floor added to the normaliser, as a multiple of the image's own low-percentile
    /// gradient energy. Default 30.
    pub noise_floor_factor: f32,
    /// Least normalised response a corner must have. Default 0.12.
    pub min_strength: f32,
    /// Radius of non-maximum suppression. Default 2.
    pub nms_radius_px: u32,
    /// Side of the square cells that share the cap. Default 64.
    pub cell_px: u32,
    /// At most this many corners per cell, strongest first. Default 20.
    pub max_per_cell: usize,
    /// Corners closer than this to the border are dropped. Default 4.
    pub border_px: u32,
    /// Refine positions to sub-pixel accuracy (Förstner). Default true.
    pub subpixel: bool,
    /// Radius of the box over which a corner's edge orientation (mod 90°) is averaged, px: the
    /// layout grid's direction is the same over a wide area, and many edges estimate it far better
    /// than a corner's own few. Default 32.
    pub orientation_radius_px: u32,
}

impl Default for DetectorConfig {
    fn default() -> Self {
        Self {
            derivative_sigma_px: 0.7,
            integration_sigma_px: 1.0,
            normalization_radius_px: 8,
            noise_floor_factor: 30.0,
            min_strength: 0.12,
            nms_radius_px: 2,
            cell_px: 64,
            max_per_cell: 20,
            border_px: 4,
            subpixel: true,
            orientation_radius_px: 32,
        }
    }
}

/// The largest radius, cell or border the detector accepts, px.
const MAX_RADIUS_PX: u32 = 4096;

impl DetectorConfig {
    /// Checks that every value is finite and in range (lengths at most 4096 px).
    pub fn validate(&self) -> Result<(), FeatureError> {
        let positive = |name: &'static str, v: f32| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(FeatureError::InvalidConfig { field: name, value: v as f64 })
            }
        };
        positive("derivative_sigma_px", self.derivative_sigma_px)?;
        positive("integration_sigma_px", self.integration_sigma_px)?;
        positive("min_strength", self.min_strength)?;
        if !(self.noise_floor_factor.is_finite() && self.noise_floor_factor >= 0.0) {
            return Err(FeatureError::InvalidConfig {
                field: "noise_floor_factor",
                value: self.noise_floor_factor as f64,
            });
        }
        if self.cell_px == 0 {
            return Err(FeatureError::InvalidConfig { field: "cell_px", value: 0.0 });
        }
        for (field, v) in [
            ("normalization_radius_px", self.normalization_radius_px),
            ("nms_radius_px", self.nms_radius_px),
            ("cell_px", self.cell_px),
            ("border_px", self.border_px),
            ("orientation_radius_px", self.orientation_radius_px),
        ] {
            if v > MAX_RADIUS_PX {
                return Err(FeatureError::InvalidConfig { field, value: v as f64 });
            }
        }
        if self.derivative_sigma_px > 20.0 || self.integration_sigma_px > 20.0 {
            return Err(FeatureError::InvalidConfig { field: "sigma", value: self.integration_sigma_px as f64 });
        }
        Ok(())
    }
}

/// The per-pixel fields the detector computes: smoothed gradients and the normalised response.
struct Fields {
    w: usize,
    h: usize,
    gx: Plane,
    gy: Plane,
    response: Plane,
    /// |g|²·(cos 4φ, sin 4φ): whose box means at a corner give the local grid orientation.
    c4: Plane,
    s4: Plane,
}

fn fields(img: &GrayImage, cfg: &DetectorConfig) -> Fields {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let smooth = separable_blur(img.pixels(), w, h, &gaussian_kernel(cfg.derivative_sigma_px));
    // Central differences, one-sided at the borders (the neighbour outside clamped to the
    // pixel itself): row by row over slices, so that the loops vectorise, every value appended in
    // order (no plane zeroed first). `detect_corners` calls this for images of 3 px or more a
    // side.
    let (mut gx, mut gy) = (Plane::empty(w * h), Plane::empty(w * h));
    for y in 0..h {
        let (ym, yp) = (y.saturating_sub(1), (y + 1).min(h - 1));
        let (row, up, down) =
            (&smooth[y * w..(y + 1) * w], &smooth[ym * w..(ym + 1) * w], &smooth[yp * w..(yp + 1) * w]);
        gx.extend([(row[1] - row[0]) * 0.5]);
        gx.extend(row[2..].iter().zip(row).map(|(&after, &before)| (after - before) * 0.5));
        gx.extend([(row[w - 1] - row[w - 2]) * 0.5]);
        gy.extend(down.iter().zip(up).map(|(&d, &u)| (d - u) * 0.5));
    }
    let kernel = gaussian_kernel(cfg.integration_sigma_px);
    let sxx = separable_blur(&gx.iter().map(|g| g * g).collect::<Plane>(), w, h, &kernel);
    let syy = separable_blur(&gy.iter().map(|g| g * g).collect::<Plane>(), w, h, &kernel);
    let sxy = separable_blur(&gx.iter().zip(gy.iter()).map(|(a, b)| a * b).collect::<Plane>(), w, h, &kernel);
    let trace: Plane = sxx.iter().zip(syy.iter()).map(|(a, b)| a + b).collect();
    // The noise floor: a low percentile of the gradient energy is what flat areas show.
    let floor = cfg.noise_floor_factor * flat_level(&trace) + 1e-12;
    let local = box_mean(&trace, w, h, cfg.normalization_radius_px as usize);
    // Over zipped slices, without an index per plane, so that the loop vectorises.
    let response = sxx
        .iter()
        .zip(syy.iter())
        .zip(sxy.iter())
        .zip(local.iter())
        .map(|(((&a, &b), &c), &l)| {
            let lmin = 0.5 * (a + b - ((a - b) * (a - b) + 4.0 * c * c).sqrt());
            lmin / (l + floor)
        })
        .collect();
    // Each plane collected on its own, the products computed for each: no two planes zeroed
    // first to be written side by side.
    let c4 = gx.iter().zip(gy.iter()).map(|(&x, &y)| fourfold(x, y)).map(|(c, _, n)| c / n).collect();
    let s4 = gx.iter().zip(gy.iter()).map(|(&x, &y)| fourfold(x, y)).map(|(_, s, n)| s / n).collect();
    Fields { w, h, gx, gy, response, c4, s4 }
}

/// Detects corners in `img`.
///
/// The response is the smaller eigenvalue of the structure tensor (Shi–Tomasi) divided by the
/// mean gradient energy of the neighbourhood plus a noise floor: polarity-free by construction and
/// unchanged when the grey levels are scaled, so a relative threshold serves every contrast. Local
/// maxima above `min_strength` are kept, at most `max_per_cell` per cell (strongest first, so the
/// corners stay spread over the field), and refined to sub-pixel accuracy by Förstner's
/// least-squares intersection of the edge lines in the window.
///
/// # Runtime
/// O(w·h) with a constant set by the kernel sizes: about a millisecond for 256 × 256.
///
/// ```
/// use waferloc_features::{detect_corners, DetectorConfig, GrayImage};
/// // A bright square on a dark field has four corners.
/// let px: Vec<f32> = (0..64 * 64).map(|i| {
///     let (x, y) = (i % 64, i / 64);
///     if (20..44).contains(&x) && (20..44).contains(&y) { 200.0 } else { 30.0 }
/// }).collect();
/// let img = GrayImage::new(64, 64, px).unwrap();
/// let corners = detect_corners(&img, &DetectorConfig::default()).unwrap();
/// assert_eq!(corners.len(), 4);
/// ```
pub fn detect_corners(img: &GrayImage, cfg: &DetectorConfig) -> Result<Vec<Corner>, FeatureError> {
    cfg.validate()?;
    let min_side = 2 * cfg.border_px + 3;
    if img.width() < min_side || img.height() < min_side {
        return Ok(Vec::new());
    }
    let f = fields(img, cfg);
    let (w, h) = (f.w, f.h);
    let r = cfg.nms_radius_px as isize;
    let b = cfg.border_px as usize;
    let mut peaks: Vec<(usize, usize, f32)> = Vec::new();
    for y in b..h - b {
        for x in b..w - b {
            let v = f.response[y * w + x];
            if v < cfg.min_strength {
                continue;
            }
            let mut is_max = true;
            'nms: for dy in -r..=r {
                let yy = y as isize + dy;
                if yy < 0 || yy >= h as isize {
                    continue;
                }
                for dx in -r..=r {
                    let xx = x as isize + dx;
                    if (dx == 0 && dy == 0) || xx < 0 || xx >= w as isize {
                        continue;
                    }
                    let u = f.response[yy as usize * w + xx as usize];
                    // Ties go to the first in raster order, so a plateau yields one peak.
                    if u > v || (u == v && (dy < 0 || (dy == 0 && dx < 0))) {
                        is_max = false;
                        break 'nms;
                    }
                }
            }
            if is_max {
                peaks.push((x, y, v));
            }
        }
    }
    let capped = cap_per_cell(peaks, w, h, cfg);
    // The grid orientation around each corner: box means read at the corners alone.
    let at: Vec<(usize, usize)> = capped.iter().map(|&(x, y, _)| (x, y)).collect();
    let orientations = box_means_at([&f.c4, &f.s4], w, h, cfg.orientation_radius_px as usize, &at);
    Ok(capped.into_iter().zip(orientations).map(|((x, y, s), around)| refine(&f, x, y, s, around, cfg)).collect())
}

/// Keeps at most `max_per_cell` strongest peaks in each cell of the grid.
fn cap_per_cell(
    mut peaks: Vec<(usize, usize, f32)>,
    w: usize,
    h: usize,
    cfg: &DetectorConfig,
) -> Vec<(usize, usize, f32)> {
    let c = cfg.cell_px as usize;
    let (nx, ny) = (w.div_ceil(c), h.div_ceil(c));
    let mut count = vec![0usize; nx * ny];
    peaks.sort_by(|a, b| b.2.total_cmp(&a.2).then(a.1.cmp(&b.1)).then(a.0.cmp(&b.0)));
    peaks.retain(|&(x, y, _)| {
        let k = (y / c) * nx + x / c;
        count[k] += 1;
        count[k] <= cfg.max_per_cell
    });
    peaks
}

/// Förstner refinement: the point nearest, in the least-squares sense, to every edge line through
/// the window (each pixel's line is normal to its gradient), weighted by gradient energy and a
/// Gaussian window; and the arms' direction over the same window. `around` is the box mean of
/// |g|²·(cos 4φ, sin 4φ) over the orientation radius at the corner.
fn refine(f: &Fields, x: usize, y: usize, strength: f32, around: [f32; 2], cfg: &DetectorConfig) -> Corner {
    let window = Window {
        rad: (2.0 * cfg.integration_sigma_px).ceil() as isize + 1,
        s2: 2.0 * (cfg.integration_sigma_px * 1.5).powi(2),
    };
    let (mut cx, mut cy) = (x as f32, y as f32);
    // The arms of the last window read (centred where the pass began), summed with its tensor
    // when that pass is the last there can be, else read again. Without sub-pixel refinement
    // the window is the peak's.
    let mut arms = None;
    let mut last_centre = (cx, cy);
    for pass in (0..SUBPIXEL_PASSES).filter(|_| cfg.subpixel) {
        last_centre = (cx, cy);
        let ([a, b, c, bx, by], pass_arms) = window.tensor(f, cx, cy, pass == SUBPIXEL_PASSES - 1);
        arms = pass_arms;
        let det = a * c - b * b;
        let tr = a + c;
        if det <= 1e-3 * tr * tr || tr <= 0.0 {
            break;
        }
        let nx = ((c * bx - b * by) / det) as f32;
        let ny = ((a * by - b * bx) / det) as f32;
        if (nx - x as f32).abs() > 1.5 || (ny - y as f32).abs() > 1.5 {
            break;
        }
        cx = nx;
        cy = ny;
    }
    let (wx, wy) = last_centre;
    let arms = arms.unwrap_or_else(|| window.arms(f, wx, wy));
    // The grid orientation of the neighbourhood, or the corner's own where the area is too small.
    let [c, s] = around;
    let orientation = if cfg.orientation_radius_px > 0 && c * c + s * s > 0.0 {
        s.atan2(c) / 4.0
    } else {
        let orient = window.orientation(f, wx, wy);
        orient.1.atan2(orient.0) / 4.0
    };
    // The arms' pull must be a fair part of the window radius to give a direction.
    let pull = (arms.0 * arms.0 + arms.1 * arms.1).sqrt() / arms.2.max(1e-20);
    let bisector = if pull > 0.25 { arms.1.atan2(arms.0) } else { f32::NAN };
    Corner { x: cx, y: cy, strength, orientation: wrap_quarter(orientation), bisector }
}

/// Rounds of Förstner's refinement, each re-centring the window on the last estimate.
const SUBPIXEL_PASSES: usize = 2;

/// The Gaussian window of [`refine`]: radius `rad` px about the pixel nearest its centre, weight
/// `exp(−d² / s2)`. Each sum below visits its pixels in the same order (row by row, those inside
/// the image) and weighs them alike, so that a sum read apart is the sum read together.
struct Window {
    rad: isize,
    s2: f32,
}

/// Sums of the arms' direction: gradient energy times the offset from the centre, and the energy.
type Arms = (f32, f32, f32);

impl Window {
    /// Calls `visit(px, py, weight, gx, gy)` for each pixel of the window centred on `(cx, cy)`.
    #[inline]
    fn visit(&self, f: &Fields, cx: f32, cy: f32, mut visit: impl FnMut(f32, f32, f32, f32, f32)) {
        let (ix, iy) = (cx.round() as isize, cy.round() as isize);
        for dy in -self.rad..=self.rad {
            let yy = iy + dy;
            if yy < 0 || yy >= f.h as isize {
                continue;
            }
            for dx in -self.rad..=self.rad {
                let xx = ix + dx;
                if xx < 0 || xx >= f.w as isize {
                    continue;
                }
                let (px, py) = (xx as f32, yy as f32);
                let d2 = (px - cx).powi(2) + (py - cy).powi(2);
                let wt = (-d2 / self.s2).exp();
                let i = yy as usize * f.w + xx as usize;
                visit(px, py, wt, f.gx[i], f.gy[i]);
            }
        }
    }

    /// Förstner's sums `[Σgx², Σgxgy, Σgy², bx, by]` over the window, and its arms when
    /// `with_arms`.
    fn tensor(&self, f: &Fields, cx: f32, cy: f32, with_arms: bool) -> ([f64; 5], Option<Arms>) {
        let (mut a, mut b, mut c, mut bx, mut by) = (0f64, 0f64, 0f64, 0f64, 0f64);
        let mut arms = (0f32, 0f32, 0f32);
        self.visit(f, cx, cy, |px, py, wt, gx, gy| {
            let (gxx, gyy, gxy) = ((gx * gx * wt) as f64, (gy * gy * wt) as f64, (gx * gy * wt) as f64);
            a += gxx;
            b += gxy;
            c += gyy;
            bx += gxx * px as f64 + gxy * py as f64;
            by += gxy * px as f64 + gyy * py as f64;
            if with_arms {
                add_arms(&mut arms, px - cx, py - cy, wt, gx, gy);
            }
        });
        ([a, b, c, bx, by], with_arms.then_some(arms))
    }

    /// The arms' sums over the window.
    fn arms(&self, f: &Fields, cx: f32, cy: f32) -> Arms {
        let mut arms = (0f32, 0f32, 0f32);
        self.visit(f, cx, cy, |px, py, wt, gx, gy| add_arms(&mut arms, px - cx, py - cy, wt, gx, gy));
        arms
    }

    /// e^{4iφ} weighted by |g|² (angle 4φ, magnitude |g|²) summed over the window: the corner's
    /// own grid orientation, for where the neighbourhood's box has no gradient.
    fn orientation(&self, f: &Fields, cx: f32, cy: f32) -> (f32, f32) {
        let mut orient = (0f32, 0f32);
        self.visit(f, cx, cy, |_, _, wt, gx, gy| {
            let (c, s, n) = fourfold(gx, gy);
            orient.0 += wt * c / n;
            orient.1 += wt * s / n;
        });
        orient
    }
}

/// Adds one pixel's gradient energy `wt·|g|²` and its pull `(ox, oy)` from the centre to `arms`.
#[inline]
fn add_arms(arms: &mut Arms, ox: f32, oy: f32, wt: f32, gx: f32, gy: f32) {
    let e = wt * (gx * gx + gy * gy);
    arms.0 += e * ox;
    arms.1 += e * oy;
    arms.2 += e;
}

/// A gradient `(gx, gy)` raised to the fourth power as a complex number, `|g|⁴·(cos 4φ, sin 4φ)`,
/// with `|g|²` (at least 1e-20): divided, the grid orientation's e^{4iφ} weighted by |g|², which
/// the detector's orientation planes and a corner's own orientation both sum.
#[inline]
fn fourfold(gx: f32, gy: f32) -> (f32, f32, f32) {
    let (re2, im2) = (gx * gx - gy * gy, 2.0 * gx * gy);
    (re2 * re2 - im2 * im2, 2.0 * re2 * im2, (gx * gx + gy * gy).max(1e-20))
}

/// Wraps an angle into `[-π/4, π/4)`.
pub fn wrap_quarter(a: f32) -> f32 {
    let q = std::f32::consts::FRAC_PI_2;
    let mut v = (a + q / 2.0).rem_euclid(q) - q / 2.0;
    if v >= q / 2.0 {
        v -= q;
    }
    v
}

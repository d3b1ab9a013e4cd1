//! Edge evidence beyond corners: an eye-point's edge samples and a map's edge-orientation raster.
//!
//! Corners are sparse: a view of pads, marks or faded layers may keep a dozen, too few to tell a
//! pose from chance. Edges are dense and survive where corners do not. Both sides use the
//! gradient of the Gaussian-smoothed image, and its direction modulo 180° (polarity-free, so a
//! contrast inversion changes nothing; a monotone contrast change moves no edge):
//! - the eye-point keeps one [`EdgeSample`] per 4-px cell, its strongest gradient when that is
//!   an edge ([`edge_samples`]);
//! - the map keeps, per 2 × 2-px cell, which of [`ORIENTATION_BINS`] directions its edge pixels
//!   within a pixel of the cell take ([`EdgeRaster`], one byte per cell).
//!
//! A pose then says where each eye sample falls on the map and which direction it should have
//! there; [`EdgeRaster::agrees`] answers whether it does, in one look-up.
//!
//! An edge pixel is a ridge of the gradient magnitude across the edge (non-maximum suppression,
//! as Canny's) whose magnitude reaches `relative_threshold` of the eye-point's 98th percentile of
//! ridge magnitudes: relative, so it serves every contrast. A map tile holds strong and faint
//! layers side by side, so the map's threshold is local: in each block, the lowest that a view
//! holding the block would have, above the tile's noise.

use serde::{Deserialize, Serialize};

use crate::image::{flat_level, gaussian_kernel, separable_blur, GrayImage};
use crate::plane::Plane;
use crate::FeatureError;

/// Directions of the raster, over 180°.
pub const ORIENTATION_BINS: u32 = 8;

/// The raster's cell side, map px.
pub const RASTER_CELL_PX: u32 = 2;

/// How edges are found.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EdgeConfig {
    /// Gaussian smoothing before the gradient, px. Default 1.0.
    pub sigma_px: f32,
    /// An edge's gradient magnitude is at least this fraction of the 98th percentile. Default 0.3.
    pub relative_threshold: f32,
    /// One sample at most per cell of this side (the cell's strongest gradient), eye px: samples
    /// this far apart along an edge are not one measurement repeated. Default 4.
    pub cell_px: u32,
}

impl Default for EdgeConfig {
    fn default() -> Self {
        Self { sigma_px: 1.0, relative_threshold: 0.3, cell_px: 4 }
    }
}

impl EdgeConfig {
    /// Checks ranges; errors name the field.
    pub fn validate(&self) -> Result<(), FeatureError> {
        let bad = |field: &'static str, value: f64| Err(FeatureError::InvalidConfig { field, value });
        if !(self.sigma_px.is_finite() && self.sigma_px > 0.0 && self.sigma_px <= 16.0) {
            return bad("edges.sigma_px", self.sigma_px as f64);
        }
        if !(self.relative_threshold.is_finite() && self.relative_threshold > 0.0 && self.relative_threshold <= 1.0) {
            return bad("edges.relative_threshold", self.relative_threshold as f64);
        }
        if !(1..=64).contains(&self.cell_px) {
            return bad("edges.cell_px", self.cell_px as f64);
        }
        Ok(())
    }
}

/// A point on an edge of the eye-point, to a fraction of a pixel across the edge. Plain data.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EdgeSample {
    /// x, px (pixel centres at integers).
    pub x: f32,
    /// y, px.
    pub y: f32,
    /// The gradient's direction modulo 180°, radians in `[0, π)`.
    pub orientation: f32,
}

/// The gradient of an image smoothed by a Gaussian, by central differences `f(x + 1) − f(x − 1)`
/// (not halved), and its squared magnitude; zero within a pixel of the border. What an
/// eye-point's edge samples ([`edge_samples_of`]) and its blur estimate
/// ([`crate::blur_sigma_px_of`]) both read, so that a view's is computed once.
///
/// ```
/// use waferloc_features::{blur_sigma_px, blur_sigma_px_of, edge_samples, edge_samples_of, EdgeConfig, GrayImage, SmoothedGradient};
/// let px: Vec<f32> = (0..64 * 64).map(|i| if (i % 64 / 16 + i / 64 / 16) % 2 == 0 { 10.0 } else { 200.0 }).collect();
/// let img = GrayImage::new(64, 64, px).unwrap();
/// let cfg = EdgeConfig::default();
/// let gradient = SmoothedGradient::new(&img, cfg.sigma_px);
/// assert_eq!(blur_sigma_px_of(&gradient), blur_sigma_px(&img));
/// assert_eq!(edge_samples_of(gradient, &cfg).unwrap(), edge_samples(&img, &cfg).unwrap());
/// ```
pub struct SmoothedGradient<'a> {
    img: &'a GrayImage,
    sigma_px: f32,
    gx: Plane,
    gy: Plane,
    m2: Plane,
}

impl<'a> SmoothedGradient<'a> {
    /// The gradient of `img` smoothed by a Gaussian of σ `sigma_px`.
    ///
    /// # Runtime
    /// O(w·h·σ): one separable blur and one pass.
    pub fn new(img: &'a GrayImage, sigma_px: f32) -> Self {
        Self::read(img, sigma_px, true)
    }

    /// The squared magnitude alone, its components left empty: for a reading that needs no
    /// direction (the blur estimate's wider smoothing), never for edges.
    pub(crate) fn magnitude_only(img: &'a GrayImage, sigma_px: f32) -> Self {
        Self::read(img, sigma_px, false)
    }

    fn read(img: &'a GrayImage, sigma_px: f32, components: bool) -> Self {
        let (w, h) = (img.width() as usize, img.height() as usize);
        let n = if components { w * h } else { 0 };
        let (mut gx, mut gy, mut m2) = (Plane::empty(n), Plane::empty(n), Plane::empty(w * h));
        let zeros = |plane: &mut Plane, n: usize| plane.extend(std::iter::repeat_n(0.0, n));
        let border = |gx: &mut Plane, gy: &mut Plane, m2: &mut Plane, n: usize| {
            if components {
                zeros(gx, n);
                zeros(gy, n);
            }
            zeros(m2, n);
        };
        if w >= 3 && h >= 3 {
            let smooth = separable_blur(img.pixels(), w, h, &gaussian_kernel(sigma_px));
            // Every value appended in order, the border's zeros too (no plane zeroed first), and
            // each row's from slices of the rows above, at and below, so that the loops vectorise.
            border(&mut gx, &mut gy, &mut m2, w + 1);
            for y in 1..h - 1 {
                let (up, row, down) =
                    (&smooth[(y - 1) * w..y * w], &smooth[y * w..(y + 1) * w], &smooth[(y + 1) * w..(y + 2) * w]);
                let across = row[2..].iter().zip(row).map(|(&after, &before)| after - before);
                let down_minus_up = down[1..w - 1].iter().zip(&up[1..w - 1]).map(|(&d, &u)| d - u);
                if components {
                    let start = gx.len();
                    gx.extend(across);
                    gy.extend(down_minus_up);
                    m2.extend(gx[start..].iter().zip(&gy[start..]).map(|(&x, &y)| x * x + y * y));
                } else {
                    m2.extend(across.zip(down_minus_up).map(|(x, y)| x * x + y * y));
                }
                // The last pixel of this row and the first of the next.
                border(&mut gx, &mut gy, &mut m2, 2);
            }
            border(&mut gx, &mut gy, &mut m2, w - 1);
        } else {
            border(&mut gx, &mut gy, &mut m2, w * h);
        }
        Self { img, sigma_px, gx, gy, m2 }
    }

    /// The smoothing's σ, px.
    pub fn sigma_px(&self) -> f32 {
        self.sigma_px
    }

    /// The image it is the gradient of.
    pub fn image(&self) -> &'a GrayImage {
        self.img
    }

    /// The squared gradient magnitude, row by row.
    pub(crate) fn magnitude2(&self) -> &[f32] {
        &self.m2
    }
}

/// The gradient of an image smoothed by a Gaussian ([`SmoothedGradient`]), and where it is a
/// ridge across the edge (its squared magnitude at least that of both neighbours along the
/// gradient, to the nearest of four directions): edges one pixel wide. Zero elsewhere and within
/// two pixels of the border.
struct Ridges<'a> {
    width: usize,
    gradient: SmoothedGradient<'a>,
    /// Squared magnitude on the ridges, zero elsewhere.
    ridge2: Plane,
}

/// The step, in pixels along x and y, from a pixel with gradient `(gx, gy)` to its neighbour
/// across the edge: along the nearest of four directions, `(1, 0)`, `(0, 1)`, `(1, 1)` or
/// `(−1, 1)`. Without branches: over noise the direction is random from pixel to pixel, and a
/// chain of four-way branches mispredicts at most of them.
#[inline]
fn step_across(gx: f32, gy: f32) -> (isize, isize) {
    let (along_x, along_y, same_sign) = step_kind(gx, gy);
    let diagonal = !along_x & !along_y;
    // +1 where the diagonal runs down and to the right (gx, gy of one sign), else −1.
    let diagonal_sign = 2 * (same_sign as isize) - 1;
    (along_x as isize + diagonal as isize * diagonal_sign, !along_x as isize)
}

/// `a` when `c`, else `b`, by a mask on their bits: no branch, and a loop of them vectorises.
#[inline]
fn pick(c: bool, a: f32, b: f32) -> f32 {
    let mask = 0u32.wrapping_sub(c as u32);
    f32::from_bits((a.to_bits() & mask) | (b.to_bits() & !mask))
}

/// Which of [`step_across`]'s steps a gradient `(gx, gy)` takes: along x, along y, or (neither)
/// the diagonal down and to the right when `gx` and `gy` have one sign, else the other.
#[inline]
fn step_kind(gx: f32, gy: f32) -> (bool, bool, bool) {
    // tan 22.5°: beyond it on either side of an axis, the gradient is nearer a diagonal.
    const TAN_22_5: f32 = 0.414_213_56;
    let (ax, ay) = (gx.abs(), gy.abs());
    let along_x = ay <= TAN_22_5 * ax;
    let along_y = !along_x & (ax <= TAN_22_5 * ay);
    (along_x, along_y, (gx > 0.0) == (gy > 0.0))
}

impl<'a> Ridges<'a> {
    fn new(gradient: SmoothedGradient<'a>) -> Self {
        let (w, h) = (gradient.img.width() as usize, gradient.img.height() as usize);
        let (gx, gy, m2) = (&gradient.gx, &gradient.gy, &gradient.m2);
        let mut ridge2 = Plane::zeroed(w * h);
        for y in (2..h.saturating_sub(2)).filter(|_| w >= 5) {
            // Pixels 2 .. w − 2 of this row, and their neighbours in it and in the rows above
            // and below, as slices of one length, so that the loop runs without a bounds check
            // and vectorises: each pixel takes its neighbours before and after along
            // [`step_across`]'s step by selects, not by an index.
            let n = w - 4;
            let line = |r: usize, dx: usize| &m2[r * w + 1 + dx..r * w + 1 + dx + n];
            let (ul, uc, ur) = (line(y - 1, 0), line(y - 1, 1), line(y - 1, 2));
            let (cl, cc, cr) = (line(y, 0), line(y, 1), line(y, 2));
            let (dl, dc, dr) = (line(y + 1, 0), line(y + 1, 1), line(y + 1, 2));
            let (gxr, gyr) = (&gx[y * w + 2..y * w + 2 + n], &gy[y * w + 2..y * w + 2 + n]);
            let out = &mut ridge2[y * w + 2..y * w + 2 + n];
            for i in 0..n {
                let (along_x, along_y, same_sign) = step_kind(gxr[i], gyr[i]);
                // Steps (1, 0), (0, 1), (1, 1) and (−1, 1): before is the pixel at −step, after
                // the one at +step. Every neighbour is read, and picked by masks: over noise the
                // step is a coin toss from pixel to pixel, and a branch would mispredict.
                let before = pick(along_x, cl[i], pick(along_y, uc[i], pick(same_sign, ul[i], ur[i])));
                let after = pick(along_x, cr[i], pick(along_y, dc[i], pick(same_sign, dr[i], dl[i])));
                let m = cc[i];
                let ridge = (m > 0.0) & (m >= before) & (m > after);
                out[i] = if ridge { m } else { 0.0 };
            }
        }
        Self { width: w, gradient, ridge2 }
    }

    /// Where the edge through ridge pixel `i` crosses the line to its neighbours across it, px:
    /// the peak of the parabola through the three gradient magnitudes (within half a step).
    fn point(&self, i: usize) -> [f32; 2] {
        let w = self.width;
        let g = &self.gradient;
        let (sx, sy) = step_across(g.gx[i], g.gy[i]);
        let (x, y) = ((i % w) as f32, (i / w) as f32);
        let step = sy * w as isize + sx;
        let at = |k: isize| g.m2[(i as isize + k) as usize].sqrt();
        let (lo, mid, hi) = (at(-step), at(0), at(step));
        let curvature = lo - 2.0 * mid + hi;
        let t = if curvature < 0.0 { (0.5 * (lo - hi) / curvature).clamp(-0.5, 0.5) } else { 0.0 };
        [x + t * sx as f32, y + t * sy as f32]
    }

    /// The gradient's direction modulo 180° at pixel `i`, radians in `[0, π)`.
    fn orientation(&self, i: usize) -> f32 {
        self.gradient.gy[i].atan2(self.gradient.gx[i]).rem_euclid(std::f32::consts::PI)
    }

    /// The squared magnitude an edge must reach: `relative_threshold`² of the 98th percentile
    /// of the ridges' squared magnitudes (read on every third pixel); infinite without ridges.
    fn threshold2(&self, cfg: &EdgeConfig) -> f32 {
        // Without a branch per pixel: over noise, a pixel is a ridge at random.
        let mut sample = vec![0f32; self.ridge2.len().div_ceil(3)];
        let mut n = 0;
        for &m in self.ridge2.iter().step_by(3) {
            sample[n] = m;
            n += usize::from(m > 0.0);
        }
        sample.truncate(n);
        if sample.is_empty() {
            return f32::INFINITY;
        }
        let k = (sample.len() - 1) * 98 / 100;
        let p98 = *sample.select_nth_unstable_by(k, f32::total_cmp).1;
        (cfg.relative_threshold * cfg.relative_threshold * p98).max(f32::MIN_POSITIVE)
    }

    /// The squared magnitude an edge must reach, per [`LOCAL_BLOCK_PX`] block: what the
    /// eye-point's own threshold ([`Ridges::threshold2`]) would be in the lowest of the views
    /// [`LOCAL_WINDOW_BLOCKS`] blocks wide that hold the block, and at least [`LOCAL_FLOOR`]² of
    /// the whole image's and [`NOISE_FLOOR`]² of its noise ([`flat_level`] of the squared magnitudes). A map tile spans strong and faint layers; read
    /// with one threshold its faint ones lose every edge, where an eye-point that sees only
    /// them keeps theirs.
    fn local_threshold2(&self, cfg: &EdgeConfig) -> LocalThreshold {
        let (w, h) = (self.width, self.ridge2.len() / self.width.max(1));
        let b = LOCAL_BLOCK_PX;
        let (bw, bh) = (w.div_ceil(b).max(1), h.div_ceil(b).max(1));
        let mut blocks: Vec<Vec<f32>> = vec![Vec::new(); bw * bh];
        for (i, &m) in self.ridge2.iter().enumerate().filter(|(_, &m)| m > 0.0) {
            blocks[(i / w) / b * bw + (i % w) / b].push(m);
        }
        let floor = (LOCAL_FLOOR * LOCAL_FLOOR * self.threshold2(cfg))
            .max(NOISE_FLOOR * NOISE_FLOOR * flat_level(&self.gradient.m2));
        let mut t = vec![f32::INFINITY; bw * bh];
        let (ww, wh) = (LOCAL_WINDOW_BLOCKS.min(bw), LOCAL_WINDOW_BLOCKS.min(bh));
        let mut window = Vec::new();
        for wy in 0..=bh - wh {
            for wx in 0..=bw - ww {
                window.clear();
                for y in wy..wy + wh {
                    for x in wx..wx + ww {
                        window.extend_from_slice(&blocks[y * bw + x]);
                    }
                }
                if window.is_empty() {
                    continue;
                }
                let k = (window.len() - 1) * 98 / 100;
                let p98 = *window.select_nth_unstable_by(k, f32::total_cmp).1;
                let v = (cfg.relative_threshold * cfg.relative_threshold * p98).max(floor);
                for y in wy..wy + wh {
                    for x in wx..wx + ww {
                        t[y * bw + x] = t[y * bw + x].min(v);
                    }
                }
            }
        }
        LocalThreshold { bw, t }
    }
}

/// A map tile's edges are thresholded per block of this side, px ([`Ridges::local_threshold2`]).
const LOCAL_BLOCK_PX: usize = 64;
/// … as the views this many blocks wide that hold the block would threshold them (192 px: the
/// least of the map that an eye-point shows, at the smallest scale served) …
const LOCAL_WINDOW_BLOCKS: usize = 3;
/// … never below this fraction of the tile's own threshold (in magnitude) …
const LOCAL_FLOOR: f32 = 0.05;
/// … nor below this multiple of the gradient's magnitude at its 20th percentile over all pixels
/// (what flat areas show: the noise), so that a view of a flat area finds no edges in noise.
/// Measured on the quick gate: 5, 8 and 12 give the same hits, and a floor of 0.05 alone,
/// without this one, loses eight.
const NOISE_FLOOR: f32 = 8.0;

/// Squared thresholds per [`LOCAL_BLOCK_PX`] block, row by row.
struct LocalThreshold {
    bw: usize,
    t: Vec<f32>,
}

impl LocalThreshold {
    fn at(&self, x: usize, y: usize) -> f32 {
        self.t[y / LOCAL_BLOCK_PX * self.bw + x / LOCAL_BLOCK_PX]
    }
}

/// The eye-point's edge samples: in each `cell_px` square, its strongest edge pixel (a ridge of
/// the gradient magnitude above the threshold). Row by row of cells; none within two pixels of
/// the border.
///
/// # Runtime
/// O(w·h): one blur and one gradient.
///
/// ```
/// use waferloc_features::{edge_samples, EdgeConfig, GrayImage};
/// // A vertical step: every sample lies on it, its gradient horizontal.
/// let px: Vec<f32> = (0..64 * 64).map(|i| if i % 64 < 32 { 10.0 } else { 200.0 }).collect();
/// let edges = edge_samples(&GrayImage::new(64, 64, px).unwrap(), &EdgeConfig::default()).unwrap();
/// assert!(!edges.is_empty());
/// assert!(edges.iter().all(|e| (e.x - 31.5).abs() <= 1.0 && e.orientation.abs() < 1e-3));
/// ```
pub fn edge_samples(img: &GrayImage, cfg: &EdgeConfig) -> Result<Vec<EdgeSample>, FeatureError> {
    cfg.validate()?;
    edge_samples_of(SmoothedGradient::new(img, cfg.sigma_px), cfg)
}

/// [`edge_samples`] of the image whose smoothed gradient is `gradient` (which must be smoothed
/// by `cfg.sigma_px`: else an `InvalidConfig` error naming `edges.sigma_px`).
pub fn edge_samples_of(gradient: SmoothedGradient<'_>, cfg: &EdgeConfig) -> Result<Vec<EdgeSample>, FeatureError> {
    cfg.validate()?;
    if gradient.sigma_px != cfg.sigma_px {
        return Err(FeatureError::InvalidConfig { field: "edges.sigma_px", value: gradient.sigma_px as f64 });
    }
    let (w, h) = (gradient.img.width() as usize, gradient.img.height() as usize);
    if w < 3 || h < 3 {
        return Ok(Vec::new());
    }
    let ridges = Ridges::new(gradient);
    let t = ridges.threshold2(cfg);
    let cell = cfg.cell_px as usize;
    let mut out = Vec::new();
    for cy in (1..h - 1).step_by(cell) {
        for cx in (1..w - 1).step_by(cell) {
            let mut best = (t, usize::MAX);
            for y in cy..(cy + cell).min(h - 1) {
                for x in cx..(cx + cell).min(w - 1) {
                    let m = ridges.ridge2[y * w + x];
                    if m >= best.0 {
                        best = (m, y * w + x);
                    }
                }
            }
            if best.1 != usize::MAX {
                let i = best.1;
                let [x, y] = ridges.point(i);
                out.push(EdgeSample { x, y, orientation: ridges.orientation(i) });
            }
        }
    }
    Ok(out)
}

/// A direction modulo 180° (radians) in bin units, `[0, ORIENTATION_BINS]` (the top only by
/// rounding).
fn bin_units(orientation: f64) -> f64 {
    orientation.rem_euclid(std::f64::consts::PI) / std::f64::consts::PI * ORIENTATION_BINS as f64
}

/// The orientation bin of a direction modulo 180° (radians).
fn bin_of(orientation: f64) -> u32 {
    (bin_units(orientation) as u32).min(ORIENTATION_BINS - 1)
}

/// A direction modulo 180° (radians) in bin units, `[0, ORIENTATION_BINS)`: what
/// [`accepted_bins_at`] takes, so that turning a direction is one addition.
pub fn bin_position(orientation: f64) -> f32 {
    let x = bin_units(orientation) as f32;
    if x >= ORIENTATION_BINS as f32 {
        0.0
    } else {
        x
    }
}

/// The bins a direction at bin position `x` agrees with: its own and the nearer neighbour, so
/// any direction within half a bin (11.25°) agrees, and none more than 1.5 bins off. `x` may
/// lie anywhere in `[-ORIENTATION_BINS, 2·ORIENTATION_BINS)` (a bin position plus a turn).
#[inline]
pub fn accepted_bins_at(x: f32) -> u8 {
    let n = ORIENTATION_BINS as f32;
    let x = if x < 0.0 {
        x + n
    } else if x >= n {
        x - n
    } else {
        x
    };
    let b = (x as u32).min(ORIENTATION_BINS - 1);
    let near =
        if x - b as f32 >= 0.5 { (b + 1) % ORIENTATION_BINS } else { (b + ORIENTATION_BINS - 1) % ORIENTATION_BINS };
    (1u8 << b) | (1u8 << near)
}

/// [`accepted_bins_at`] of a direction modulo 180° (radians).
pub fn accepted_bins(orientation: f64) -> u8 {
    accepted_bins_at(bin_position(orientation))
}

/// The side of the raster's line cells, map px: each holds one edge point to a fraction of a
/// pixel, its strongest, as the eye-point's samples are taken.
pub const LINE_CELL_PX: u32 = 4;

/// A tile's edge points closer than this to one of its sides that is no side of the map are
/// left to a tile that holds them deeper, px (its blur and ridges are cut there).
const LINE_DEPTH_PX: i64 = 8;

/// Line-cell code: a position in 1/42 px from a pixel before the cell's corner (a point lies up
/// to a pixel outside the cell of its pixel: half a pixel across the edge, half a pixel of a
/// tile's place), a direction in π/255.
const LINE_POSITION_STEPS: f64 = 42.0;
const LINE_POSITION_ORIGIN_PX: f64 = -1.0;
const LINE_DIRECTION_STEPS: f64 = 255.0;
/// The direction code of an empty line cell.
const NO_LINE: u8 = 255;

/// A map's edges: per 2 × 2-px cell, a bit per direction bin that some edge pixel within one
/// pixel of the cell has; and per [`LINE_CELL_PX`] cell, one edge point to a fraction of a pixel
/// with its direction ([`EdgeRaster::line_near`]). Built tile by tile ([`EdgeRaster::add_tile`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EdgeRaster {
    cells_x: u32,
    cells_y: u32,
    /// As bytes, not a sequence of numbers: the same encoding, decoded in one copy (a third of
    /// the time for the 10,000-tile map's 156 MiB).
    #[serde(with = "serde_bytes")]
    masks: Vec<u8>,
    line_cells_x: u32,
    line_cells_y: u32,
    /// Three bytes per line cell: x and y about the cell, and the direction ([`NO_LINE`]: none).
    #[serde(with = "serde_bytes")]
    lines: Vec<u8>,
}

/// The unit normal of each line-cell direction code.
fn line_normals() -> &'static [[f64; 2]; NO_LINE as usize] {
    static NORMALS: std::sync::OnceLock<[[f64; 2]; NO_LINE as usize]> = std::sync::OnceLock::new();
    NORMALS.get_or_init(|| {
        std::array::from_fn(|code| {
            let o = code as f64 * std::f64::consts::PI / LINE_DIRECTION_STEPS;
            [o.cos(), o.sin()]
        })
    })
}

/// A map edge near a point ([`EdgeRaster::line_near`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EdgeLine {
    /// A point on the edge, map px.
    pub point: [f64; 2],
    /// The unit normal: the gradient's direction, modulo 180°.
    pub normal: [f64; 2],
    /// The distance from the point asked about to the edge's line, px.
    pub distance: f64,
}

impl EdgeRaster {
    /// An empty raster (no edges) over a `width × height`-px map.
    pub fn new(width: u32, height: u32) -> Self {
        let (cells_x, cells_y) = (width.div_ceil(RASTER_CELL_PX), height.div_ceil(RASTER_CELL_PX));
        let (line_cells_x, line_cells_y) = (width.div_ceil(LINE_CELL_PX), height.div_ceil(LINE_CELL_PX));
        let mut lines = vec![0; 3 * line_cells_x as usize * line_cells_y as usize];
        lines.iter_mut().skip(2).step_by(3).for_each(|d| *d = NO_LINE);
        Self {
            cells_x,
            cells_y,
            masks: vec![0; cells_x as usize * cells_y as usize],
            line_cells_x,
            line_cells_y,
            lines,
        }
    }

    /// Adds the edges of `tile`, whose top-left pixel lies at the map's `origin` (px, which may
    /// lie off the map: what falls outside it is dropped). The direction bits go to the nearest
    /// pixel, the line cells' points to their place. Tiles may overlap (a cell keeps every
    /// direction any tile found there); each finds its own threshold.
    ///
    /// # Runtime
    /// O(tile pixels).
    pub fn add_tile(&mut self, origin: [f64; 2], tile: &GrayImage, cfg: &EdgeConfig) -> Result<(), FeatureError> {
        cfg.validate()?;
        if !(origin[0].is_finite() && origin[1].is_finite()) {
            return Err(FeatureError::InvalidConfig { field: "edge tile origin", value: origin[0] + origin[1] });
        }
        let (x0, y0) = (origin[0].round() as i64, origin[1].round() as i64);
        let (w, h) = (tile.width() as usize, tile.height() as usize);
        if w < 3 || h < 3 {
            return Ok(());
        }
        let ridges = Ridges::new(SmoothedGradient::new(tile, cfg.sigma_px));
        let t = ridges.local_threshold2(cfg);
        let c = RASTER_CELL_PX as i64;
        // This tile's strongest edge pixel per line cell, among those it holds deep enough.
        let lc = LINE_CELL_PX as i64;
        let (lx0, ly0) = (x0.div_euclid(lc), y0.div_euclid(lc));
        let lw = (x0 + w as i64 - 1).div_euclid(lc) - lx0 + 1;
        let lh = (y0 + h as i64 - 1).div_euclid(lc) - ly0 + 1;
        let mut strongest = vec![(0f32, usize::MAX); (lw * lh) as usize];
        let (map_w, map_h) = (self.line_cells_x as i64 * lc, self.line_cells_y as i64 * lc);
        let deep = |v: i64, lo: i64, len: i64, map_len: i64| {
            (lo <= 0 || v - lo >= LINE_DEPTH_PX) && (lo + len >= map_len || lo + len - 1 - v >= LINE_DEPTH_PX)
        };
        for y in 1..h - 1 {
            for x in 1..w - 1 {
                let i = y * w + x;
                if ridges.ridge2[i] < t.at(x, y) {
                    continue;
                }
                let (mx, my) = (x0 + x as i64, y0 + y as i64);
                if deep(mx, x0, w as i64, map_w) && deep(my, y0, h as i64, map_h) {
                    let k = ((my.div_euclid(lc) - ly0) * lw + mx.div_euclid(lc) - lx0) as usize;
                    if ridges.ridge2[i] > strongest[k].0 {
                        strongest[k] = (ridges.ridge2[i], i);
                    }
                }
                let bit = 1u8 << bin_of(ridges.orientation(i) as f64);
                // The cells within a pixel of it (none when it lies off the map).
                let (cx0, cx1) = ((mx - 1).div_euclid(c).max(0), (mx + 1).div_euclid(c).min(self.cells_x as i64 - 1));
                let (cy0, cy1) = ((my - 1).div_euclid(c).max(0), (my + 1).div_euclid(c).min(self.cells_y as i64 - 1));
                for cy in cy0..=cy1 {
                    for cx in cx0..=cx1 {
                        self.masks[(cy * self.cells_x as i64 + cx) as usize] |= bit;
                    }
                }
            }
        }
        // Each line cell keeps the first point a tile gives it.
        for (k, &(_, i)) in strongest.iter().enumerate() {
            if i == usize::MAX {
                continue;
            }
            let (cx, cy) = (lx0 + k as i64 % lw, ly0 + k as i64 / lw);
            if cx < 0 || cy < 0 || cx >= self.line_cells_x as i64 || cy >= self.line_cells_y as i64 {
                continue;
            }
            let at = 3 * (cy * self.line_cells_x as i64 + cx) as usize;
            if self.lines[at + 2] != NO_LINE {
                continue;
            }
            let [px, py] = ridges.point(i);
            // Map px within the cell; a sub-pixel point may lie a little outside it.
            let code = |v: f64, cell: i64| {
                ((v - (cell * lc) as f64 - LINE_POSITION_ORIGIN_PX) * LINE_POSITION_STEPS).round().clamp(0.0, 255.0)
                    as u8
            };
            self.lines[at] = code(origin[0] + px as f64, cx);
            self.lines[at + 1] = code(origin[1] + py as f64, cy);
            let o = ridges.orientation(i) as f64 / std::f64::consts::PI * LINE_DIRECTION_STEPS;
            self.lines[at + 2] = (o.round() as u32 % NO_LINE as u32) as u8;
        }
        Ok(())
    }

    /// The map edge through a line cell within one cell of `p` (map px) whose direction lies
    /// within `max_turn` (radians) of `orientation` (modulo 180°) and whose line passes nearest
    /// `p`; `None` when there is none.
    ///
    /// # Runtime
    /// Nine cells read.
    pub fn line_near(&self, p: [f64; 2], orientation: f64, max_turn: f64) -> Option<EdgeLine> {
        let lc = LINE_CELL_PX as f64;
        let (cx, cy) = ((p[0] / lc).floor() as i64, (p[1] / lc).floor() as i64);
        let want = [orientation.cos(), orientation.sin()];
        let cos_max_turn = max_turn.min(std::f64::consts::FRAC_PI_2).cos();
        let mut best: Option<EdgeLine> = None;
        for y in (cy - 1).max(0)..=(cy + 1).min(self.line_cells_y as i64 - 1) {
            for x in (cx - 1).max(0)..=(cx + 1).min(self.line_cells_x as i64 - 1) {
                let at = 3 * (y * self.line_cells_x as i64 + x) as usize;
                let code = self.lines[at + 2];
                if code == NO_LINE {
                    continue;
                }
                // The angle between the two directions, through |sin| and |cos| of the normals.
                let normal = line_normals()[code as usize];
                if (normal[0] * want[0] + normal[1] * want[1]).abs() < cos_max_turn {
                    continue;
                }
                let point = [
                    x as f64 * lc + LINE_POSITION_ORIGIN_PX + self.lines[at] as f64 / LINE_POSITION_STEPS,
                    y as f64 * lc + LINE_POSITION_ORIGIN_PX + self.lines[at + 1] as f64 / LINE_POSITION_STEPS,
                ];
                let distance = ((p[0] - point[0]) * normal[0] + (p[1] - point[1]) * normal[1]).abs();
                if best.is_none_or(|b| distance < b.distance) {
                    best = Some(EdgeLine { point, normal, distance });
                }
            }
        }
        best
    }

    /// The direction bits at map point `p` (px); 0 outside the map.
    #[inline]
    pub fn mask_at(&self, p: [f64; 2]) -> u8 {
        self.mask_of_cell(self.cell_of(p))
    }

    /// The cell holding map point `p` (px), as [`EdgeRaster::mask_of_cell`] reads it: `usize::MAX`
    /// outside the map. With the two apart, a caller can find the cells of many points first and
    /// then read them in a run of independent loads, whose waits for memory overlap.
    #[inline]
    pub fn cell_of(&self, p: [f64; 2]) -> usize {
        let c = RASTER_CELL_PX as f64;
        let (x, y) = ((p[0] + 0.5) / c, (p[1] + 0.5) / c);
        if !(x >= 0.0 && y >= 0.0 && x < self.cells_x as f64 && y < self.cells_y as f64) {
            return usize::MAX;
        }
        // Through `u32` (both lie in the raster): a float's cast to `usize` takes more
        // instructions.
        y as u32 as usize * self.cells_x as usize + x as u32 as usize
    }

    /// The direction bits of cell `cell` ([`EdgeRaster::cell_of`]); 0 for `usize::MAX`.
    #[inline]
    pub fn mask_of_cell(&self, cell: usize) -> u8 {
        self.masks.get(cell).copied().unwrap_or(0)
    }

    /// True when the map has an edge of direction `orientation` (radians, modulo 180°) at `p`.
    pub fn agrees(&self, p: [f64; 2], orientation: f64) -> bool {
        self.mask_at(p) & accepted_bins(orientation) != 0
    }

    /// The fraction of cells holding any edge.
    pub fn edge_fraction(&self) -> f64 {
        self.masks.iter().filter(|&&m| m != 0).count() as f64 / self.masks.len().max(1) as f64
    }

    /// Bytes held.
    pub fn bytes(&self) -> usize {
        self.masks.len() + self.lines.len()
    }

    /// Checks that the cells cover a `width × height` map (for a raster read from a file).
    pub fn check(&self, width: u32, height: u32) -> Result<(), String> {
        let want = Self::new(width, height);
        if (self.cells_x, self.cells_y, self.line_cells_x, self.line_cells_y)
            != (want.cells_x, want.cells_y, want.line_cells_x, want.line_cells_y)
            || self.masks.len() != want.masks.len()
            || self.lines.len() != want.lines.len()
        {
            return Err(format!("edge raster of {} × {} cells does not fit the map", self.cells_x, self.cells_y));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square(side: u32, lo: f32, hi: f32) -> GrayImage {
        let px = (0..side * side)
            .map(|i| {
                let (x, y) = (i % side, i / side);
                if (side / 4..3 * side / 4).contains(&x) && (side / 4..3 * side / 4).contains(&y) {
                    hi
                } else {
                    lo
                }
            })
            .collect();
        GrayImage::new(side, side, px).unwrap()
    }

    #[test]
    fn samples_of_a_gradient_of_another_smoothing_are_refused() {
        let img = square(64, 20.0, 200.0);
        let cfg = EdgeConfig::default();
        let got = edge_samples_of(SmoothedGradient::new(&img, 2.0), &cfg);
        assert!(matches!(got, Err(FeatureError::InvalidConfig { field: "edges.sigma_px", .. })), "{got:?}");
        let same = edge_samples_of(SmoothedGradient::new(&img, cfg.sigma_px), &cfg).unwrap();
        assert!(!same.is_empty());
        assert_eq!(same, edge_samples(&img, &cfg).unwrap());
        // Images too small for an edge, whatever reads them.
        let tiny = GrayImage::new(2, 9, vec![3.0; 18]).unwrap();
        assert_eq!(edge_samples_of(SmoothedGradient::new(&tiny, 1.0), &cfg).unwrap(), Vec::new());
    }

    #[test]
    fn samples_ignore_polarity_and_contrast() {
        let cfg = EdgeConfig::default();
        let a = edge_samples(&square(64, 20.0, 200.0), &cfg).unwrap();
        let b = edge_samples(&square(64, 200.0, 20.0), &cfg).unwrap();
        let c = edge_samples(&square(64, 40.0, 60.0), &cfg).unwrap();
        assert!(a.len() >= 24, "{} samples", a.len());
        assert_eq!(a.len(), b.len());
        assert_eq!(a.len(), c.len());
        for (p, q) in a.iter().zip(&b) {
            assert_eq!((p.x, p.y), (q.x, q.y));
            assert!((p.orientation - q.orientation).abs() < 1e-4);
        }
    }

    /// The raster of `img` read whole.
    fn raster_of(img: &GrayImage) -> EdgeRaster {
        let mut raster = EdgeRaster::new(img.width(), img.height());
        raster.add_tile([0.0, 0.0], img, &EdgeConfig::default()).unwrap();
        raster
    }

    #[test]
    fn the_raster_agrees_with_the_samples_of_its_own_image() {
        let img = square(64, 20.0, 200.0);
        let raster = raster_of(&img);
        let samples = edge_samples(&img, &EdgeConfig::default()).unwrap();
        assert!(samples.iter().all(|s| raster.agrees([s.x as f64, s.y as f64], s.orientation as f64)));
        // Turned by 90°, only samples at the square's corners, where both directions meet, agree;
        // off the square's outline, none.
        let turned = std::f64::consts::FRAC_PI_2;
        let near_corner =
            |s: &EdgeSample| [s.x, s.y].iter().all(|&v| (v - 15.5).abs() <= 4.5 || (v - 47.5).abs() <= 4.5);
        assert!(samples
            .iter()
            .all(|s| near_corner(s) || !raster.agrees([s.x as f64, s.y as f64], s.orientation as f64 + turned)));
        assert!(!raster.agrees([32.0, 32.0], 0.0));
        assert_eq!(raster.mask_at([-5.0, 3.0]), 0);
        assert_eq!(raster.mask_at([64.5, 3.0]), 0);
    }

    #[test]
    fn tiles_build_the_raster_of_the_whole() {
        let img = square(96, 20.0, 200.0);
        let cfg = EdgeConfig::default();
        let whole = raster_of(&img);
        let mut tiled = EdgeRaster::new(96, 96);
        for (x0, y0) in [(0, 0), (40, 0), (0, 40), (40, 40)] {
            tiled.add_tile([x0 as f64, y0 as f64], &img.crop(x0, y0, 56, 56), &cfg).unwrap();
        }
        let differ = whole.masks.iter().zip(&tiled.masks).filter(|(a, b)| a != b).count();
        assert!(differ <= 8, "{differ} cells differ");
        // Every tile holds a line cell deep inside one of them as the whole image does.
        assert_eq!(tiled.lines, whole.lines);
        // A tile laid partly off the map adds what lies on it, and only that.
        let mut shifted = EdgeRaster::new(96, 96);
        shifted.add_tile([-40.0, -40.0], &img, &cfg).unwrap();
        for (i, &m) in shifted.masks.iter().enumerate() {
            let (cx, cy) = (i % 48, i / 48);
            let want = whole.mask_at([(2 * cx + 80) as f64, (2 * cy + 80) as f64]);
            if cx < 7 && cy < 7 && cx > 0 && cy > 0 {
                assert_eq!(m, want, "cell ({cx}, {cy})");
            } else if cx >= 30 || cy >= 30 {
                assert_eq!(m, 0, "cell ({cx}, {cy})");
            }
        }
    }

    #[test]
    fn a_faint_layer_keeps_its_edges_beside_a_strong_one() {
        // A strong square at the top left, a faint one (a fifteenth of its contrast) at the
        // bottom right, and faint noise everywhere: an eye-point that sees the faint square alone
        // finds its edges, so the map must keep them too, and still no edges of noise.
        let side = 512u32;
        let mut s = 3u64;
        let px: Vec<f32> = (0..side * side)
            .map(|i| {
                let (x, y) = (i % side, i / side);
                s = s.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
                let noise = ((s >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.4;
                let inside = |lo: u32, hi: u32| (lo..hi).contains(&x) && (lo..hi).contains(&y);
                noise
                    + if inside(40, 140) {
                        200.0
                    } else if inside(360, 460) {
                        32.0
                    } else {
                        20.0
                    }
            })
            .collect();
        let raster = raster_of(&GrayImage::new(side, side, px).unwrap());
        // The faint square's left side lies between pixels 359 and 360, its gradient horizontal.
        for y in (370..450).step_by(10) {
            assert!(raster.agrees([359.5, y as f64], 0.0), "the faint square's edge at y = {y}");
        }
        assert!(raster.agrees([39.5, 90.0], 0.0));
        // Flat areas near either square hold no edge.
        for p in [[250.0, 250.0], [300.0, 420.0], [200.0, 90.0]] {
            assert_eq!(raster.mask_at(p), 0, "an edge of noise at {p:?}");
        }
    }

    #[test]
    fn samples_find_an_edge_between_pixels() {
        // A vertical step at x = 31.3 (pixel centres at integers), the pixel it crosses mixed.
        let px: Vec<f32> = (0..64 * 64)
            .map(|i| match i % 64 {
                x if x < 31 => 10.0,
                31 => 10.0 + 0.2 * 190.0,
                _ => 200.0,
            })
            .collect();
        let samples = edge_samples(&GrayImage::new(64, 64, px).unwrap(), &EdgeConfig::default()).unwrap();
        assert!(samples.len() >= 10);
        for s in &samples {
            assert!((s.x - 31.3).abs() < 0.08, "an edge sample at x = {}", s.x);
        }
    }

    #[test]
    fn line_cells_give_the_edge_through_a_point() {
        let raster = raster_of(&square(64, 20.0, 200.0));
        // The square's left side lies between pixels 15 and 16; its gradient is horizontal.
        let line = raster.line_near([14.0, 30.0], 0.0, 0.17).unwrap();
        assert!((line.point[0] - 15.5).abs() < 0.08, "{line:?}");
        assert!((line.distance - 1.5).abs() < 0.08 && line.normal[0].abs() > 0.999, "{line:?}");
        // The same direction turned by 180° is the same edge; turned by 90°, there is none near.
        assert_eq!(raster.line_near([14.0, 30.0], std::f64::consts::PI, 0.17), Some(line));
        assert_eq!(raster.line_near([14.0, 30.0], std::f64::consts::FRAC_PI_2, 0.17), None);
        assert_eq!(raster.line_near([32.0, 32.0], 0.0, 0.17), None);
    }

    #[test]
    fn accepted_bins_cover_half_a_bin_each_side() {
        let step = std::f64::consts::PI / ORIENTATION_BINS as f64;
        for k in 0..200 {
            let o = k as f64 * std::f64::consts::PI / 200.0;
            let m = accepted_bins(o);
            assert_eq!(m.count_ones(), 2);
            assert!(m & (1 << bin_of(o + 0.49 * step)) != 0 && m & (1 << bin_of(o - 0.49 * step)) != 0);
            assert!(m & (1 << bin_of(o + std::f64::consts::FRAC_PI_2)) == 0);
        }
    }
}

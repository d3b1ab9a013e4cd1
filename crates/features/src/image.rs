//! The grey image the detector reads, and the separable Gaussian filter it is built on.

use crate::plane::Plane;
use crate::FeatureError;

/// A single-channel image of finite `f32` values, row major. Pixel `(x, y)` is centred at the
/// integer coordinates `(x, y)` (BRIEF §3).
#[derive(Clone, Debug, PartialEq)]
pub struct GrayImage {
    width: u32,
    height: u32,
    data: Vec<f32>,
}

impl GrayImage {
    /// An image from row-major values. Errors when the length does not match or a value is not
    /// finite.
    ///
    /// ```
    /// use waferloc_features::GrayImage;
    /// let img = GrayImage::new(2, 1, vec![0.0, 1.0]).unwrap();
    /// assert_eq!(img.get(1, 0), 1.0);
    /// assert!(GrayImage::new(2, 2, vec![0.0; 3]).is_err());
    /// ```
    pub fn new(width: u32, height: u32, data: Vec<f32>) -> Result<Self, FeatureError> {
        let expected = width as usize * height as usize;
        if data.len() != expected {
            return Err(FeatureError::SizeMismatch { width, height, len: data.len() });
        }
        if data.iter().any(|v| !v.is_finite()) {
            return Err(FeatureError::NonFinitePixel);
        }
        Ok(Self { width, height, data })
    }

    /// An image from 8-bit grey levels.
    pub fn from_u8(width: u32, height: u32, pixels: &[u8]) -> Result<Self, FeatureError> {
        Self::new(width, height, pixels.iter().map(|&p| p as f32).collect())
    }

    /// An image from 16-bit grey levels, kept at full precision.
    pub fn from_u16(width: u32, height: u32, pixels: &[u16]) -> Result<Self, FeatureError> {
        Self::new(width, height, pixels.iter().map(|&p| p as f32).collect())
    }

    /// Width in px.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height in px.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The row-major values.
    pub fn pixels(&self) -> &[f32] {
        &self.data
    }

    /// The value at `(x, y)`; panics outside the image like slice indexing.
    pub fn get(&self, x: u32, y: u32) -> f32 {
        self.data[y as usize * self.width as usize + x as usize]
    }

    /// The `w × h` window whose top-left pixel is `(x0, y0)`, edge pixels repeated where it
    /// leaves the image (zeros for an empty image).
    ///
    /// ```
    /// use waferloc_features::GrayImage;
    /// let img = GrayImage::new(2, 2, vec![1.0, 2.0, 3.0, 4.0]).unwrap();
    /// assert_eq!(img.crop(1, 0, 2, 2).pixels(), &[2.0, 2.0, 4.0, 4.0]);
    /// ```
    pub fn crop(&self, x0: i64, y0: i64, w: u32, h: u32) -> GrayImage {
        let (iw, ih) = (self.width as i64, self.height as i64);
        let mut data = Vec::with_capacity(w as usize * h as usize);
        if iw == 0 || ih == 0 {
            data.resize(w as usize * h as usize, 0.0);
            return GrayImage { width: w, height: h, data };
        }
        let inside = x0 >= 0 && x0 + w as i64 <= iw;
        for y in 0..h as i64 {
            let row = (y0 + y).clamp(0, ih - 1) * iw;
            if inside {
                data.extend_from_slice(&self.data[(row + x0) as usize..(row + x0 + w as i64) as usize]);
            } else {
                data.extend((0..w as i64).map(|x| self.data[(row + (x0 + x).clamp(0, iw - 1)) as usize]));
            }
        }
        GrayImage { width: w, height: h, data }
    }
}

/// A normalised, symmetric Gaussian kernel of standard deviation `sigma` (radius ⌈3σ⌉).
pub(crate) fn gaussian_kernel(sigma: f32) -> Vec<f32> {
    let r = (3.0 * sigma).ceil().max(1.0) as i32;
    let mut k: Vec<f32> = (-r..=r).map(|i| (-(i * i) as f32 / (2.0 * sigma * sigma)).exp()).collect();
    let s: f32 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= s);
    k
}

/// Pixels summed side by side in the blur's inner loop: eight AVX vectors, so that each tap's
/// multiply-adds run while the previous tap's are still in flight, and each tap's bounds check
/// serves 64 pixels. What is left of a row goes 32 ([`BLUR_TAIL_LANES`]) at a time, then one by one.
const BLUR_LANES: usize = 64;
/// Pixels summed side by side where fewer than [`BLUR_LANES`] are left of a row.
const BLUR_TAIL_LANES: usize = 32;

/// Convolves a `w × h` plane with `kernel` along x then y, clamping at the borders.
///
/// Each pixel sums its taps in kernel order from 0 (so the result is the same, bit for bit, however
/// the loops are laid out); the sums of [`BLUR_LANES`] neighbouring pixels are kept in registers
/// and advanced tap by tap, so that the loops vectorise along x.
///
/// # Runtime
/// O(w·h·|kernel|).
pub(crate) fn separable_blur(src: &[f32], w: usize, h: usize, kernel: &[f32]) -> Plane {
    let r = kernel.len() / 2;
    let mut tmp = Plane::empty(w * h);
    let mut padded = vec![0f32; w + 2 * r];
    let along_row: Vec<usize> = (0..kernel.len()).collect();
    for y in 0..h {
        let row = &src[y * w..(y + 1) * w];
        padded[r..r + w].copy_from_slice(row);
        for i in 0..r {
            padded[i] = row[0];
            padded[r + w + i] = row[w - 1];
        }
        // Tap k of output pixel x is padded[x + k].
        convolve_lanes(&mut tmp, w, kernel, &padded, &along_row);
    }
    let mut dst = Plane::empty(w * h);
    let mut down_column = vec![0usize; kernel.len()];
    for y in 0..h {
        // Tap k of output pixel x is row y + k − r of the first pass, clamped.
        for (k, start) in down_column.iter_mut().enumerate() {
            *start = (y as isize + k as isize - r as isize).clamp(0, h as isize - 1) as usize * w;
        }
        convolve_lanes(&mut dst, w, kernel, &tmp, &down_column);
    }
    dst
}

/// Appends `n` values to `out`, `Σ_k kernel[k] · src[starts[k] + x]` for x in `0..n`, summed in
/// k order from 0: [`BLUR_LANES`] pixels at a time, then [`BLUR_TAIL_LANES`], then one by one.
fn convolve_lanes(out: &mut Plane, n: usize, kernel: &[f32], src: &[f32], starts: &[usize]) {
    let mut x0 = convolve_chunks::<BLUR_LANES>(out, 0, n, kernel, src, starts);
    x0 = convolve_chunks::<BLUR_TAIL_LANES>(out, x0, n, kernel, src, starts);
    out.extend((x0..n).map(|x| {
        let mut acc = 0f32;
        for (&kv, &start) in kernel.iter().zip(starts) {
            acc += kv * src[start + x];
        }
        acc
    }));
}

/// [`convolve_lanes`] from pixel `x0` on, `L` pixels at a time while `L` are left; returns where
/// it stopped.
#[inline]
fn convolve_chunks<const L: usize>(
    out: &mut Plane,
    mut x0: usize,
    n: usize,
    kernel: &[f32],
    src: &[f32],
    starts: &[usize],
) -> usize {
    while x0 + L <= n {
        let mut acc = [0f32; L];
        for (&kv, &start) in kernel.iter().zip(starts) {
            let lane: &[f32; L] = src[start + x0..start + x0 + L].try_into().expect("a whole chunk");
            for (a, &v) in acc.iter_mut().zip(lane) {
                *a += kv * v;
            }
        }
        out.extend_from_slice(&acc);
        x0 += L;
    }
    x0
}

/// What flat areas show of `values` (a gradient energy or magnitude per pixel): its 20th
/// percentile, read on every seventh value; 0 for none. A layout is mostly flat, so this is
/// the noise's level, for the corner detector's floor and the map's edge threshold alike.
pub(crate) fn flat_level(values: &[f32]) -> f32 {
    let mut sample: Vec<f32> = values.iter().step_by(7).copied().collect();
    if sample.is_empty() {
        return 0.0;
    }
    let k = sample.len() / 5;
    *sample.select_nth_unstable_by(k, f32::total_cmp).1
}

/// [`box_mean`] of each of `planes` at the pixels `at` only (x < `w`, y < `h`; others are
/// clamped in): for a mean read at a few pixels, such as a corner's neighbourhood, without a
/// plane of means. The pixels are visited row by row while a window of rows, summed down each
/// column in f64, slides down the planes; each pixel's mean sums its window's columns. The
/// means agree with [`box_mean`]'s to f32 rounding (the sums are taken in another order).
///
/// # Runtime
/// O(N·(w·h + |at|·r)).
pub(crate) fn box_means_at<const N: usize>(
    planes: [&[f32]; N],
    w: usize,
    h: usize,
    r: usize,
    at: &[(usize, usize)],
) -> Vec<[f32; N]> {
    let mut out = vec![[0f32; N]; at.len()];
    if w == 0 || h == 0 {
        return out;
    }
    let at: Vec<(usize, usize)> = at.iter().map(|&(x, y)| (x.min(w - 1), y.min(h - 1))).collect();
    let mut order: Vec<usize> = (0..at.len()).collect();
    order.sort_by_key(|&i| at[i].1);
    let mut columns: [Vec<f64>; N] = std::array::from_fn(|_| vec![0f64; w]);
    // Rows `lo..hi` are summed in `columns`.
    let (mut lo, mut hi) = (0usize, 0usize);
    for i in order {
        let (x, y) = at[i];
        let (y0, y1) = (y.saturating_sub(r), (y + r + 1).min(h));
        if hi <= y0 {
            // No row of the last window is in this one: start afresh.
            columns.iter_mut().for_each(|c| c.fill(0.0));
            (lo, hi) = (y0, y0);
        }
        for (column, plane) in columns.iter_mut().zip(&planes) {
            for row in hi..y1 {
                column.iter_mut().zip(&plane[row * w..(row + 1) * w]).for_each(|(c, &v)| *c += v as f64);
            }
            for row in lo..y0 {
                column.iter_mut().zip(&plane[row * w..(row + 1) * w]).for_each(|(c, &v)| *c -= v as f64);
            }
        }
        // (The pixels come in row order, so the window only moves down: `y1 ≥ hi`.)
        (lo, hi) = (y0, y1);
        let (x0, x1) = (x.saturating_sub(r), (x + r + 1).min(w));
        let n = ((x1 - x0) * (y1 - y0)) as f64;
        out[i] = std::array::from_fn(|k| (columns[k][x0..x1].iter().sum::<f64>() / n) as f32);
    }
    out
}

/// Mean over a `(2r+1)²` box, clamped at the borders: a running sum down each column of the
/// rows' window sums (each from the row's running sum), in f64. A row's sums are kept from when
/// the window reaches it until it leaves: `2r + 2` rows at a time, not the whole plane.
///
/// # Runtime
/// O(w·h) whatever `r`; the passes run along rows, so that they vectorise.
pub(crate) fn box_mean(src: &[f32], w: usize, h: usize, r: usize) -> Plane {
    if w == 0 || h == 0 {
        return Plane::zeroed(0);
    }
    let span = |i: usize, n: usize| (i.saturating_sub(r), (i + r + 1).min(n));
    // Where the window along a row is whole: one run; the borders apart.
    let (inner_start, inner_end) = if w > 2 * r { (r, w - r) } else { (w, w) };
    let mut prefix = vec![0f64; w + 1];
    let kept = (2 * r + 2).min(h);
    let mut rows = vec![0f64; kept * w];
    let row = |y: usize| y % kept * w..(y % kept + 1) * w;
    // Row `y`'s window sums, into its place among the rows kept.
    let mut add_row = |y: usize, rows: &mut [f64]| {
        let sums = &mut rows[row(y)];
        let mut run = 0f64;
        for (p, &v) in prefix[1..].iter_mut().zip(&src[y * w..(y + 1) * w]) {
            run += v as f64;
            *p = run;
        }
        if inner_end > inner_start {
            for ((o, hi), lo) in sums[inner_start..inner_end].iter_mut().zip(&prefix[2 * r + 1..]).zip(&prefix) {
                *o = hi - lo;
            }
        }
        for x in (0..inner_start).chain(inner_end..w) {
            let (x0, x1) = span(x, w);
            sums[x] = prefix[x1] - prefix[x0];
        }
    };
    let per_column: Vec<f64> = (0..w).map(|x| span(x, w)).map(|(x0, x1)| 1.0 / (x1 - x0) as f64).collect();
    // The window's sum down each column: rows [y − r, y + r] within the plane.
    let mut column = vec![0f64; w];
    for y in 0..r.min(h) {
        add_row(y, &mut rows);
        column.iter_mut().zip(&rows[row(y)]).for_each(|(c, v)| *c += v);
    }
    let mut out = Plane::empty(w * h);
    for y in 0..h {
        if y + r < h {
            add_row(y + r, &mut rows);
            column.iter_mut().zip(&rows[row(y + r)]).for_each(|(c, v)| *c += v);
        }
        if y > r {
            column.iter_mut().zip(&rows[row(y - r - 1)]).for_each(|(c, v)| *c -= v);
        }
        let (y0, y1) = span(y, h);
        let per_row = 1.0 / (y1 - y0) as f64;
        out.extend(column.iter().zip(&per_column).map(|(c, k)| (c * per_row * k) as f32));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blur_keeps_constants_and_mass() {
        let (w, h) = (23, 21);
        let flat = vec![3.0f32; w * h];
        let k = gaussian_kernel(1.5);
        assert!((k.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        for &v in separable_blur(&flat, w, h, &k).iter() {
            assert!((v - 3.0).abs() < 1e-5);
        }
        let mut spike = vec![0f32; w * h];
        spike[10 * w + 11] = 1.0;
        let total: f32 = separable_blur(&spike, w, h, &k).iter().sum();
        assert!((total - 1.0).abs() < 1e-4);
    }

    #[test]
    fn blur_gives_the_bits_of_a_pixel_by_pixel_sum_in_tap_order() {
        // Widths below, at and past a chunk of lanes, with a remainder; kernels of 3 to 19 taps,
        // some longer than the plane is high (the clamp then reaches both borders).
        for (w, h) in [(1usize, 1usize), (5, 3), (31, 4), (32, 7), (45, 13), (70, 9), (97, 2)] {
            let src: Vec<f32> = (0..w * h).map(|i| ((i * 37 % 101) as f32).sin() * 50.0 + 7.0).collect();
            for sigma in [0.4f32, 1.0, 1.7, 3.0] {
                let k = gaussian_kernel(sigma);
                let r = k.len() as isize / 2;
                let at = |x: isize, y: isize| {
                    src[y.clamp(0, h as isize - 1) as usize * w + x.clamp(0, w as isize - 1) as usize]
                };
                let mut across = vec![0f32; w * h];
                for y in 0..h as isize {
                    for x in 0..w as isize {
                        let mut acc = 0f32;
                        for (i, &kv) in k.iter().enumerate() {
                            acc += kv * at(x + i as isize - r, y);
                        }
                        across[y as usize * w + x as usize] = acc;
                    }
                }
                let got = separable_blur(&src, w, h, &k);
                for y in 0..h as isize {
                    for x in 0..w as isize {
                        let mut acc = 0f32;
                        for (i, &kv) in k.iter().enumerate() {
                            acc += kv * across[(y + i as isize - r).clamp(0, h as isize - 1) as usize * w + x as usize];
                        }
                        let g = got[y as usize * w + x as usize];
                        assert_eq!(g.to_bits(), acc.to_bits(), "{w}×{h}, σ {sigma}, at ({x}, {y}): {g} against {acc}");
                    }
                }
            }
        }
    }

    #[test]
    fn box_mean_of_an_empty_plane_is_empty() {
        assert!(box_mean(&[], 0, 5, 2).is_empty());
        assert!(box_mean(&[], 4, 0, 2).is_empty());
    }

    #[test]
    fn box_means_at_a_few_pixels_are_the_box_means_there() {
        let (w, h) = (37, 29);
        let a: Vec<f32> = (0..w * h).map(|i| (i * 7 % 11) as f32 * 130.0 - 400.0).collect();
        let b: Vec<f32> = (0..w * h).map(|i| ((i * 13 % 17) as f32).powi(3)).collect();
        // In any order, repeated, near and far apart, and outside (clamped in).
        let at = [(3, 20), (0, 0), (36, 28), (10, 2), (10, 2), (5, 27), (20, 14), (40, 50), (19, 13)];
        for r in [0, 1, 3, 8, 40] {
            let (ma, mb) = (box_mean(&a, w, h, r), box_mean(&b, w, h, r));
            for (&(x, y), got) in at.iter().zip(box_means_at([&a, &b], w, h, r, &at)) {
                let k = y.min(h - 1) * w + x.min(w - 1);
                for (g, want) in got.into_iter().zip([ma[k], mb[k]]) {
                    assert!((g - want).abs() <= 1e-5 * want.abs().max(1.0), "r {r} at ({x}, {y}): {g} against {want}");
                }
            }
        }
        assert!(box_means_at([&a], w, h, 2, &[]).is_empty());
        assert_eq!(box_means_at::<1>([&[]], 0, 0, 2, &[(0, 0)]), vec![[0.0]]);
    }

    #[test]
    fn box_mean_matches_brute_force_everywhere() {
        let (w, h) = (9, 6);
        let src: Vec<f32> = (0..w * h).map(|i| (i * 7 % 11) as f32 - 4.5).collect();
        for r in [0, 1, 2, 5, 12] {
            let m = box_mean(&src, w, h, r);
            for y in 0..h {
                for x in 0..w {
                    let (ys, xs) = (y.saturating_sub(r)..(y + r + 1).min(h), x.saturating_sub(r)..(x + r + 1).min(w));
                    let n = (ys.len() * xs.len()) as f32;
                    let sum: f32 =
                        ys.flat_map(|yy| xs.clone().map(move |xx| (xx, yy))).map(|(xx, yy)| src[yy * w + xx]).sum();
                    assert!(
                        (m[y * w + x] - sum / n).abs() < 1e-5,
                        "r {r} at ({x}, {y}): {} against {}",
                        m[y * w + x],
                        sum / n
                    );
                }
            }
        }
    }
}

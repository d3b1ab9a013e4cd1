//! The grey image the detector reads, and the separable Gaussian filter it is built on.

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

/// Convolves a `w × h` plane with `kernel` along x then y, clamping at the borders.
///
/// # Runtime
/// O(w·h·|kernel|); both passes run along rows, tap by tap, so that they vectorise.
pub(crate) fn separable_blur(src: &[f32], w: usize, h: usize, kernel: &[f32]) -> Vec<f32> {
    let r = kernel.len() / 2;
    let mut tmp = vec![0f32; w * h];
    let mut padded = vec![0f32; w + 2 * r];
    for y in 0..h {
        let row = &src[y * w..(y + 1) * w];
        padded[r..r + w].copy_from_slice(row);
        for i in 0..r {
            padded[i] = row[0];
            padded[r + w + i] = row[w - 1];
        }
        // Tap by tap over the whole row, so that the loop runs along x (and vectorizes); each
        // pixel still sums its taps in kernel order.
        let out = &mut tmp[y * w..(y + 1) * w];
        for (k, &kv) in kernel.iter().enumerate() {
            for (o, &v) in out.iter_mut().zip(&padded[k..k + w]) {
                *o += kv * v;
            }
        }
    }
    let mut dst = vec![0f32; w * h];
    for y in 0..h {
        let out = &mut dst[y * w..(y + 1) * w];
        for (k, &kv) in kernel.iter().enumerate() {
            let sy = (y as isize + k as isize - r as isize).clamp(0, h as isize - 1) as usize;
            let row = &tmp[sy * w..(sy + 1) * w];
            for (o, &v) in out.iter_mut().zip(row) {
                *o += kv * v;
            }
        }
    }
    dst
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

/// Mean over a `(2r+1)²` box, clamped at the borders, via a summed-area table.
pub(crate) fn box_mean(src: &[f32], w: usize, h: usize, r: usize) -> Vec<f32> {
    let mut sat = vec![0f64; (w + 1) * (h + 1)];
    for y in 0..h {
        let mut run = 0f64;
        for x in 0..w {
            run += src[y * w + x] as f64;
            sat[(y + 1) * (w + 1) + x + 1] = sat[y * (w + 1) + x + 1] + run;
        }
    }
    let mut out = vec![0f32; w * h];
    for y in 0..h {
        let (y0, y1) = (y.saturating_sub(r), (y + r + 1).min(h));
        for x in 0..w {
            let (x0, x1) = (x.saturating_sub(r), (x + r + 1).min(w));
            let s = sat[y1 * (w + 1) + x1] - sat[y0 * (w + 1) + x1] - sat[y1 * (w + 1) + x0] + sat[y0 * (w + 1) + x0];
            out[y * w + x] = (s / ((x1 - x0) * (y1 - y0)) as f64) as f32;
        }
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
        for v in separable_blur(&flat, w, h, &k) {
            assert!((v - 3.0).abs() < 1e-5);
        }
        let mut spike = vec![0f32; w * h];
        spike[10 * w + 11] = 1.0;
        let total: f32 = separable_blur(&spike, w, h, &k).iter().sum();
        assert!((total - 1.0).abs() < 1e-4);
    }

    #[test]
    fn box_mean_matches_brute_force() {
        let (w, h) = (7, 5);
        let src: Vec<f32> = (0..w * h).map(|i| (i * 7 % 11) as f32).collect();
        let m = box_mean(&src, w, h, 1);
        let (x, y) = (3, 2);
        let brute: f32 =
            (1..4).flat_map(|yy| (2..5).map(move |xx| (xx, yy))).map(|(xx, yy)| src[yy * w + xx]).sum::<f32>() / 9.0;
        assert!((m[y * w + x] - brute).abs() < 1e-5);
    }
}

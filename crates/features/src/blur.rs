//! How blurred an image is, and undoing part of it: an eye-point out of focus loses the corners of
//! thin lines and narrow gaps, and a Richardson–Lucy deconvolution by its own blur gives some of
//! them back.

use crate::edges::SmoothedGradient;
use crate::image::{gaussian_kernel, separable_blur, GrayImage};
use crate::plane::Plane;

/// The two smoothings the estimate compares, px.
const INNER_PX: f32 = 1.0;
const OUTER_PX: f32 = 2.0;
/// Edge pixels read: the strongest share of the ridges of the inner gradient.
const STRONGEST_SHARE: f64 = 0.2;
/// Fewer ridge pixels than this, no estimate.
const MIN_RIDGES: usize = 50;

/// The Gaussian blur σ (px) of the image's edges, if it has edges enough to tell: the median,
/// over its strongest edge pixels, of what the ratio of the gradient magnitude after smoothing
/// by 1 px and by 2 px says. A step edge of blur σ smoothed by s has a peak gradient
/// ∝ 1 / √(σ² + s²), so the ratio R of the two peaks gives σ² = (2² − R²·1²) / (R² − 1).
///
/// Independent of contrast and polarity. Biased low where edges lie closer than about 4 px
/// (thin lines, narrow gaps), whose gradients cancel under the wider smoothing.
///
/// ```
/// use waferloc_features::{blur_sigma_px, gaussian_blur, GrayImage};
/// // Squares of 16 px on a 128² field: sharp edges, then the same blurred by σ = 1.5 px.
/// let px: Vec<f32> = (0..128 * 128).map(|i| if (i % 128 / 16 + i / 128 / 16) % 2 == 0 { 40.0 } else { 200.0 }).collect();
/// let sharp = GrayImage::new(128, 128, px).unwrap();
/// let blurred = gaussian_blur(&sharp, 1.5);
/// assert!(blur_sigma_px(&sharp).unwrap() < 0.7);
/// assert!((blur_sigma_px(&blurred).unwrap() - 1.5).abs() < 0.3);
/// ```
pub fn blur_sigma_px(img: &GrayImage) -> Option<f32> {
    blur_sigma_px_of(&SmoothedGradient::magnitude_only(img, INNER_PX))
}

/// [`blur_sigma_px`] of the image whose smoothed gradient is `gradient`: its inner smoothing
/// when `gradient` is smoothed by 1 px, as the default edge samples are ([`EdgeConfig`]), so
/// that the two read one gradient; else it computes its own.
///
/// [`EdgeConfig`]: crate::EdgeConfig
pub fn blur_sigma_px_of(gradient: &SmoothedGradient<'_>) -> Option<f32> {
    let img = gradient.image();
    let (w, h) = (img.width() as usize, img.height() as usize);
    if w < 8 || h < 8 {
        return None;
    }
    let own;
    let inner = if gradient.sigma_px() == INNER_PX {
        gradient.magnitude2()
    } else {
        own = SmoothedGradient::magnitude_only(img, INNER_PX);
        own.magnitude2()
    };
    let outer = SmoothedGradient::magnitude_only(img, OUTER_PX);
    let outer = outer.magnitude2();
    // Ridges of the inner gradient: maxima along x or y, 4 px from the border. Each row's are
    // gathered without a branch per pixel (over noise, a pixel is a ridge at random), then kept.
    let mut ridges: Vec<(f32, usize)> = Vec::new();
    let mut row_ridges = vec![(0f32, 0usize); w];
    for y in 4..h - 4 {
        let (up, row, down) =
            (&inner[(y - 1) * w..y * w], &inner[y * w..(y + 1) * w], &inner[(y + 1) * w..(y + 2) * w]);
        let outer_row = &outer[y * w..(y + 1) * w];
        let mut n = 0;
        for x in 4..w - 4 {
            let m = row[x];
            let across_x = (m >= row[x - 1]) & (m > row[x + 1]);
            let across_y = (m >= up[x]) & (m > down[x]);
            row_ridges[n] = (m, y * w + x);
            n += ((m > 0.0) & (across_x | across_y) & (outer_row[x] > 0.0)) as usize;
        }
        ridges.extend_from_slice(&row_ridges[..n]);
    }
    if ridges.len() < MIN_RIDGES {
        return None;
    }
    let keep = ((ridges.len() as f64 * STRONGEST_SHARE).ceil() as usize).max(MIN_RIDGES).min(ridges.len());
    ridges.select_nth_unstable_by(keep - 1, |a, b| b.0.total_cmp(&a.0));
    let mut sigma2: Vec<f32> = ridges[..keep]
        .iter()
        .map(|&(m, i)| {
            // Squared magnitudes: R² is their ratio.
            let r2 = m / outer[i];
            if r2 <= 1.0 {
                f32::INFINITY
            } else {
                ((OUTER_PX * OUTER_PX - r2 * INNER_PX * INNER_PX) / (r2 - 1.0)).max(0.0)
            }
        })
        .collect();
    let mid = sigma2.len() / 2;
    let s2 = *sigma2.select_nth_unstable_by(mid, f32::total_cmp).1;
    s2.is_finite().then(|| s2.sqrt())
}

/// The image blurred by a Gaussian of σ `sigma_px`, clamped at the borders (the image itself for
/// σ ≤ 0 or NaN).
pub fn gaussian_blur(img: &GrayImage, sigma_px: f32) -> GrayImage {
    let (w, h) = (img.width() as usize, img.height() as usize);
    if w == 0 || h == 0 || !(sigma_px.is_finite() && sigma_px > 0.0) {
        return img.clone();
    }
    let px = separable_blur(img.pixels(), w, h, &gaussian_kernel(sigma_px)).to_vec();
    GrayImage::new(img.width(), img.height(), px).unwrap_or_else(|_| img.clone())
}

/// How far the grey levels are lifted above the image's darkest before deconvolving, as a
/// fraction of its grey range: Richardson–Lucy needs positive values, and a lift this small
/// keeps its updates multiplicative (a large lift makes it a linear inverse filter, which
/// amplifies noise: `docs/BENCHMARKS.md`, "Blurred eye-points deconvolved").
const DECONVOLUTION_LIFT: f32 = 0.05;

/// The image deconvolved by a Gaussian point-spread function of σ `sigma_px`: `iterations` rounds
/// of Richardson–Lucy over-relaxed, `u ← u · c²` with `c = G_σ * (d / (G_σ * u))`, from `u = d`,
/// on the grey levels lifted to be positive, then clipped to the grey range of `img` (rings
/// beside strong edges would otherwise make corners of their own).
///
/// The plain update is `u ← u · c`; squaring the correction takes about two plain rounds in one
/// (on the eval's quick gate, 3 such rounds found what 5 plain ones did). The multiplicative
/// update keeps values positive and sharpens edges with less noise than a linear inverse filter
/// or an unsharp mask of the same σ. Its result is not exactly the same under `v → c − v`: the
/// lift is taken from the darkest grey level.
///
/// ```
/// use waferloc_features::{blur_sigma_px, deconvolve, gaussian_blur, GrayImage};
/// let px: Vec<f32> = (0..128 * 128).map(|i| if (i % 128 / 16 + i / 128 / 16) % 2 == 0 { 40.0 } else { 200.0 }).collect();
/// let blurred = gaussian_blur(&GrayImage::new(128, 128, px).unwrap(), 1.5);
/// let sharper = deconvolve(&blurred, 1.5, 3);
/// assert!(blur_sigma_px(&sharper).unwrap() < blur_sigma_px(&blurred).unwrap() - 0.3);
/// ```
///
/// # Runtime
/// O(iterations · w · h · σ): two separable blurs a round.
pub fn deconvolve(img: &GrayImage, sigma_px: f32, iterations: usize) -> GrayImage {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let (lo, hi) = img.pixels().iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| (lo.min(v), hi.max(v)));
    if w == 0 || h == 0 || iterations == 0 || !(sigma_px.is_finite() && sigma_px > 0.0) || hi <= lo {
        return img.clone();
    }
    let kernel = gaussian_kernel(sigma_px);
    let lift = DECONVOLUTION_LIFT * (hi - lo);
    let observed: Plane = img.pixels().iter().map(|&v| v - lo + lift).collect();
    let mut estimate: Plane = observed.iter().copied().collect();
    for _ in 0..iterations {
        let predicted = separable_blur(&estimate, w, h, &kernel);
        let ratio: Plane = observed.iter().zip(predicted.iter()).map(|(&d, &p)| d / p.max(f32::MIN_POSITIVE)).collect();
        let correction = separable_blur(&ratio, w, h, &kernel);
        for (u, &c) in estimate.iter_mut().zip(correction.iter()) {
            *u *= c * c;
        }
    }
    let px = estimate.iter().map(|&u| (u + lo - lift).clamp(lo, hi)).collect();
    GrayImage::new(img.width(), img.height(), px).unwrap_or_else(|_| img.clone())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rectangles of 12–40 px at random places, grey levels 40 and 200, blurred by `sigma`.
    fn layout(sigma: f32, seed: u64) -> GrayImage {
        let (w, h) = (160usize, 160usize);
        let mut state = seed;
        let mut next = |n: usize| {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 33) as usize % n
        };
        let mut px = vec![40f32; w * h];
        for _ in 0..12 {
            let (x0, y0, rw, rh) = (next(w - 40), next(h - 40), 12 + next(28), 12 + next(28));
            for y in y0..y0 + rh {
                for x in x0..x0 + rw {
                    px[y * w + x] = 200.0;
                }
            }
        }
        let px = if sigma > 0.0 { separable_blur(&px, w, h, &gaussian_kernel(sigma)).to_vec() } else { px };
        GrayImage::new(w as u32, h as u32, px).unwrap()
    }

    #[test]
    fn the_estimate_follows_the_blur_whatever_the_contrast_and_polarity() {
        for seed in 1..4 {
            let mut last = 0.0;
            for sigma in [1.0f32, 1.5, 2.0] {
                let img = layout(sigma, seed);
                let got = blur_sigma_px(&img).unwrap();
                assert!((got - sigma).abs() < 0.35, "seed {seed}: σ {sigma} estimated {got}");
                assert!(got > last, "seed {seed}: the estimate grows with the blur");
                last = got;
                // Inverted and at a third of the contrast: the same estimate.
                let inverted: Vec<f32> = img.pixels().iter().map(|v| 300.0 - v / 3.0).collect();
                let other = blur_sigma_px(&GrayImage::new(img.width(), img.height(), inverted).unwrap()).unwrap();
                assert!((other - got).abs() < 1e-3, "seed {seed}: {other} against {got}");
            }
        }
    }

    #[test]
    fn the_estimate_reads_a_shared_gradient_as_it_reads_its_own() {
        for (seed, sigma) in [(1, 0.0f32), (2, 1.0), (3, 1.8)] {
            let img = layout(sigma, seed);
            let own = blur_sigma_px(&img);
            assert!(own.is_some());
            // The edge samples' default gradient (1 px) is read; any other is not.
            for smoothing in [1.0f32, 0.7, 2.5] {
                assert_eq!(
                    blur_sigma_px_of(&SmoothedGradient::new(&img, smoothing)),
                    own,
                    "seed {seed}, {smoothing} px"
                );
            }
        }
        let tiny = GrayImage::new(5, 5, vec![1.0; 25]).unwrap();
        assert_eq!(blur_sigma_px_of(&SmoothedGradient::new(&tiny, 1.0)), None);
    }

    #[test]
    fn no_estimate_without_edges() {
        assert_eq!(blur_sigma_px(&GrayImage::new(64, 64, vec![7.0; 64 * 64]).unwrap()), None);
        assert_eq!(blur_sigma_px(&GrayImage::new(4, 4, vec![0.0; 16]).unwrap()), None);
    }

    #[test]
    fn deconvolution_steepens_edges_within_the_grey_range() {
        for seed in [7, 8] {
            let img = layout(1.5, seed);
            let sharp = deconvolve(&img, 1.5, 3);
            let (lo, hi) = img.pixels().iter().fold((f32::MAX, f32::MIN), |(l, h), &v| (l.min(v), h.max(v)));
            assert!(sharp.pixels().iter().all(|v| (lo..=hi).contains(v)));
            let (before, after) = (blur_sigma_px(&img).unwrap(), blur_sigma_px(&sharp).unwrap());
            assert!(after < before - 0.4, "seed {seed}: blur {before} -> {after}");
            // More rounds undo more of the blur; the sharp layout is nearer the result than the blurred.
            assert!(blur_sigma_px(&deconvolve(&img, 1.5, 6)).unwrap() < after);
            let truth = layout(0.0, seed);
            let err = |a: &GrayImage| a.pixels().iter().zip(truth.pixels()).map(|(x, y)| (x - y).abs()).sum::<f32>();
            assert!(err(&sharp) < 0.8 * err(&img), "seed {seed}: {} against {}", err(&sharp), err(&img));
        }
    }

    #[test]
    fn deconvolution_leaves_what_it_cannot_sharpen() {
        let img = layout(1.5, 7);
        // No rounds, no blur, or a flat image: the image itself.
        assert_eq!(deconvolve(&img, 1.5, 0).pixels(), img.pixels());
        assert_eq!(deconvolve(&img, 0.0, 5).pixels(), img.pixels());
        assert_eq!(deconvolve(&img, f32::NAN, 5).pixels(), img.pixels());
        let flat = GrayImage::new(9, 9, vec![3.0; 81]).unwrap();
        assert_eq!(deconvolve(&flat, 1.0, 5).pixels(), flat.pixels());
        let empty = GrayImage::new(0, 0, Vec::new()).unwrap();
        assert_eq!(deconvolve(&empty, 1.0, 5).pixels().len(), 0);
    }

    #[test]
    fn a_gaussian_blur_keeps_the_mean_and_blurs() {
        let img = layout(0.0, 3);
        let blurred = gaussian_blur(&img, 1.5);
        let mean = |a: &GrayImage| a.pixels().iter().sum::<f32>() / a.pixels().len() as f32;
        assert!((mean(&blurred) - mean(&img)).abs() < 0.5);
        assert!((blur_sigma_px(&blurred).unwrap() - 1.5).abs() < 0.35);
        assert_eq!(gaussian_blur(&img, 0.0).pixels(), img.pixels());
    }
}

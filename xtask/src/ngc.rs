//! `cargo xtask eval --baseline ngc`: normalized grey correlation, the method the paper argues
//! against, on the same map and eye-points as waferloc, in the same run.
//!
//! [`NgcMatcher`] slides the zero-mean eye-point over every translation of the map and scores each
//! by the correlation coefficient (zero-mean NCC, values in [−1, 1]): the numerator for all
//! translations at once by FFT cross-correlation (rustfft; the map's spectrum computed once), the
//! window variances from integral images. It searches translation only — no rotation, scale or
//! polarity — as correlation-based pattern locators do. Its answer is the best translation when the
//! peak is at least [`MIN_PEAK`] and no distinct translation scores within [`DISTINCT_RATIO`] of it.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Result};
use rayon::prelude::*;
use rustfft::num_complex::Complex32;
use rustfft::{Fft, FftPlanner};
use waferloc::{GrayImage, Localizer, LocalizerConfig, MapConfig};
use waferloc_synth::{EyeTruth, SynthConfig, VariationConfig, VariationKind, Wafer};

use crate::eval::{build_map, quantile, rate, score, score_pose, Outcome};
use crate::{progress, report};

/// Least correlation coefficient accepted as a match.
pub const MIN_PEAK: f32 = 0.5;
/// A second translation farther than [`DISTINCT_PX`] from the peak that scores at least this
/// fraction of it makes the answer ambiguous (not found).
pub const DISTINCT_RATIO: f32 = 0.95;
/// How far (Chebyshev, px) a translation must be from the peak to count as distinct.
pub const DISTINCT_PX: usize = 16;

/// Zero-mean NCC of eye-points of one size over one map, by FFT.
pub struct NgcMatcher {
    width: usize,
    height: usize,
    eye: (usize, usize),
    /// Spectrum of the mean-free map, stored transposed (column FFTs as rows).
    map_spectrum: Vec<Complex32>,
    /// Windowed sums of the map's grey levels and of their squares, one per valid translation,
    /// row-major over `(width − ew + 1) × (height − eh + 1)`.
    window_sum: Vec<f64>,
    window_sum_sq: Vec<f64>,
    row_fwd: Arc<dyn Fft<f32>>,
    col_fwd: Arc<dyn Fft<f32>>,
    row_inv: Arc<dyn Fft<f32>>,
    col_inv: Arc<dyn Fft<f32>>,
}

/// What the matcher answers for one eye-point.
#[derive(Clone, Copy, Debug)]
pub struct NgcAnswer {
    /// The best correlation coefficient.
    pub peak: f32,
    /// The best coefficient at a distinct translation.
    pub second: f32,
    /// Map position of the eye-point's centre at the peak (sub-pixel), px.
    pub centre: [f64; 2],
}

impl NgcAnswer {
    /// The centre, when the answer is a match.
    pub fn found(&self) -> Option<[f64; 2]> {
        (self.peak >= MIN_PEAK && self.second < DISTINCT_RATIO * self.peak).then_some(self.centre)
    }
}

/// `out[x·h + y] = buf[y·w + x]`.
fn transpose(buf: &[Complex32], w: usize, h: usize, out: &mut [Complex32]) {
    const B: usize = 32;
    for y0 in (0..h).step_by(B) {
        for x0 in (0..w).step_by(B) {
            for y in y0..(y0 + B).min(h) {
                for x in x0..(x0 + B).min(w) {
                    out[x * h + y] = buf[y * w + x];
                }
            }
        }
    }
}

impl NgcMatcher {
    /// Prepares the map (grey levels in [0, 1], row-major `width × height`) for eye-points of
    /// `eye = (ew, eh)` px.
    pub fn new(map: &[f32], width: usize, height: usize, eye: (usize, usize)) -> Result<Self> {
        if map.len() != width * height || eye.0 > width || eye.1 > height || eye.0 == 0 || eye.1 == 0 {
            bail!("NGC: a {}×{} eye-point does not fit a {width}×{height} map of {} px", eye.0, eye.1, map.len());
        }
        let mut planner = FftPlanner::<f32>::new();
        let (row_fwd, col_fwd) = (planner.plan_fft_forward(width), planner.plan_fft_forward(height));
        let (row_inv, col_inv) = (planner.plan_fft_inverse(width), planner.plan_fft_inverse(height));
        // The eye-point is zero-mean, so the map's mean does not change the numerator; removing it
        // keeps the FFT's rounding small.
        let mean = map.iter().map(|&v| v as f64).sum::<f64>() / map.len() as f64;
        let mut buf: Vec<Complex32> = map.iter().map(|&v| Complex32::new((v as f64 - mean) as f32, 0.0)).collect();
        row_fwd.process(&mut buf);
        let mut map_spectrum = vec![Complex32::default(); buf.len()];
        transpose(&buf, width, height, &mut map_spectrum);
        col_fwd.process(&mut map_spectrum);
        // Integral images of v and v², then the sums over every valid window.
        let stride = width + 1;
        let mut s1 = vec![0f64; stride * (height + 1)];
        let mut s2 = vec![0f64; stride * (height + 1)];
        for y in 0..height {
            let (mut r1, mut r2) = (0f64, 0f64);
            for x in 0..width {
                let v = map[y * width + x] as f64;
                r1 += v;
                r2 += v * v;
                s1[(y + 1) * stride + x + 1] = s1[y * stride + x + 1] + r1;
                s2[(y + 1) * stride + x + 1] = s2[y * stride + x + 1] + r2;
            }
        }
        let (vw, vh) = (width - eye.0 + 1, height - eye.1 + 1);
        let window = |s: &[f64], u: usize, v: usize| {
            s[(v + eye.1) * stride + u + eye.0] - s[v * stride + u + eye.0] - s[(v + eye.1) * stride + u]
                + s[v * stride + u]
        };
        let mut window_sum = Vec::with_capacity(vw * vh);
        let mut window_sum_sq = Vec::with_capacity(vw * vh);
        for v in 0..vh {
            for u in 0..vw {
                window_sum.push(window(&s1, u, v));
                window_sum_sq.push(window(&s2, u, v));
            }
        }
        Ok(Self { width, height, eye, map_spectrum, window_sum, window_sum_sq, row_fwd, col_fwd, row_inv, col_inv })
    }

    /// The translations an eye-point can take on the map: `(width − ew + 1, height − eh + 1)`.
    pub fn translations(&self) -> (usize, usize) {
        (self.width - self.eye.0 + 1, self.height - self.eye.1 + 1)
    }

    /// The correlation coefficient of one eye-point (grey levels, row-major `ew × eh`) at every
    /// translation of the map, row-major over [`translations`](Self::translations); `None` for a
    /// flat eye-point. Translations over a flat window of the map score 0.
    pub fn surface(&self, eye: &[f32]) -> Option<Vec<f32>> {
        let (w, h) = (self.width, self.height);
        let (ew, eh) = self.eye;
        let n = (ew * eh) as f64;
        let mean = eye.iter().map(|&v| v as f64).sum::<f64>() / n;
        let norm = eye.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>().sqrt();
        if norm < 1e-6 {
            return None;
        }
        // Spectrum of the zero-padded, mean-free eye-point, in the map spectrum's layout.
        let mut buf = vec![Complex32::default(); w * h];
        for y in 0..eh {
            for x in 0..ew {
                buf[y * w + x] = Complex32::new((eye[y * ew + x] as f64 - mean) as f32, 0.0);
            }
        }
        self.row_fwd.process(&mut buf[..eh * w]);
        let mut spec = vec![Complex32::default(); w * h];
        transpose(&buf, w, h, &mut spec);
        self.col_fwd.process(&mut spec);
        // Cross-correlation: IFFT(F(map) · conj(F(eye)))[u, v] = Σ eye'(x, y)·map(x + u, y + v).
        for (s, m) in spec.iter_mut().zip(&self.map_spectrum) {
            *s = m * s.conj();
        }
        self.col_inv.process(&mut spec);
        transpose(&spec, h, w, &mut buf);
        self.row_inv.process(&mut buf);
        let scale = 1.0 / (w * h) as f64;
        let (vw, vh) = self.translations();
        let mut ncc = vec![0f32; vw * vh];
        for v in 0..vh {
            for u in 0..vw {
                let k = v * vw + u;
                let var = self.window_sum_sq[k] - self.window_sum[k] * self.window_sum[k] / n;
                if var > n * 1e-6 {
                    ncc[k] = (buf[v * w + u].re as f64 * scale / (norm * var.sqrt())) as f32;
                }
            }
        }
        Some(ncc)
    }

    /// Correlates one eye-point (grey levels, row-major `ew × eh`) with the map.
    pub fn locate(&self, eye: &[f32]) -> NgcAnswer {
        let (ew, eh) = self.eye;
        let Some(ncc) = self.surface(eye) else {
            return NgcAnswer { peak: 0.0, second: 0.0, centre: [f64::NAN; 2] };
        };
        let (vw, vh) = self.translations();
        let (best, peak) = ncc.iter().enumerate().fold((0, f32::MIN), |b, (k, &c)| if c > b.1 { (k, c) } else { b });
        let (bu, bv) = (best % vw, best / vw);
        let second = ncc
            .iter()
            .enumerate()
            .filter(|(k, _)| (k % vw).abs_diff(bu) > DISTINCT_PX || (k / vw).abs_diff(bv) > DISTINCT_PX)
            .fold(f32::MIN, |m, (_, &c)| m.max(c));
        // Sub-pixel peak: a parabola through the neighbours along each axis.
        let offset = |lo: Option<f32>, c: f32, hi: Option<f32>| match (lo, hi) {
            (Some(l), Some(r)) if l + r - 2.0 * c < 0.0 => (0.5 * (l - r) / (l + r - 2.0 * c)) as f64,
            _ => 0.0,
        };
        let at = |u: usize, v: usize| ncc[v * vw + u];
        let dx = offset(bu.checked_sub(1).map(|u| at(u, bv)), peak, (bu + 1 < vw).then(|| at(bu + 1, bv)));
        let dy = offset(bv.checked_sub(1).map(|v| at(bu, v)), peak, (bv + 1 < vh).then(|| at(bu, bv + 1)));
        NgcAnswer {
            peak,
            second,
            centre: [bu as f64 + dx + (ew as f64 - 1.0) / 2.0, bv as f64 + dy + (eh as f64 - 1.0) / 2.0],
        }
    }
}

/// One eye-point's outcomes under both methods.
struct Pair {
    truth: EyeTruth,
    waferloc: Outcome,
    ngc: Outcome,
}

/// The two eye-point sets of the comparison.
fn cases() -> [(&'static str, VariationConfig); 2] {
    let mut aligned = VariationConfig::full();
    aligned.enabled.retain(|k| !matches!(k, VariationKind::Rotation | VariationKind::Scale | VariationKind::Inversion));
    [
        ("(a) no rotation, scale or inversion (process, obliteration, gamma, blur, noise)", aligned),
        ("(b) the full variation mix", VariationConfig::full()),
    ]
}

fn grey(pixels: &[u8]) -> Vec<f32> {
    pixels.iter().map(|&p| p as f32 / 255.0).collect()
}

/// Passes of each method over the timed eye-points, alternating.
const TIMING_ROUNDS: usize = 3;

/// Runs the comparison on `eyes` eye-points per case, `timing_eyes` of them timed one by one on
/// one thread by both methods; writes the section "ngc" of docs/BENCHMARKS.md.
pub fn run(root: &Path, seed: u64, map_size: (u32, u32), eyes: u64, timing_eyes: u64) -> Result<()> {
    let wafers: Vec<(&str, Wafer)> = cases()
        .into_iter()
        .map(|(name, variation)| {
            (name, Wafer::new(SynthConfig { seed, map_size, variation, ..SynthConfig::default() }))
        })
        .collect();
    let wafer = &wafers[0].1;
    eprintln!("building the {} × {} map of seed {seed} (waferloc index and NGC spectrum) ...", map_size.0, map_size.1);
    let (map, build_s) = build_map(wafer, &MapConfig::default())?;
    let localizer = Localizer::new(&map, LocalizerConfig::default())?;
    let t = Instant::now();
    let pixels = wafer.render_whole_map();
    let ngc = NgcMatcher::new(&grey(&pixels), map_size.0 as usize, map_size.1 as usize, (256, 256))?;
    let ngc_build_s = t.elapsed().as_secs_f64();
    drop(pixels);
    let size = wafer.config().eye_size;
    let mut body = format!(
        "`cargo xtask eval --baseline ngc --seed {seed} --eyes {eyes} --timing-eyes {timing_eyes}` ({}): the standard \
         {} × {} map; waferloc at its defaults (index built in {build_s:.1} s) against zero-mean NCC over every \
         translation by FFT (`xtask/src/ngc.rs`; map spectrum and window sums prepared in {ngc_build_s:.1} s; a \
         match needs a peak ≥ {MIN_PEAK} with no translation more than {DISTINCT_PX} px away scoring ≥ {:.0} % of \
         it). The same {eyes} eye-points per case (10 % off the map) go to both; rates over all of them, times \
         are medians, each eye-point timed one by one on one thread in passes of one method at a time, \
         {TIMING_ROUNDS} passes of each, alternating, in the same run: waferloc's over all {eyes} (its time varies \
         with the view), NGC's over the first {timing_eyes} (its transforms are the same for every view).\n\n\
         | eye-points | method | hit (of locatable) | false alarms | miss | time median ms | NGC time / waferloc time |\n\
         |---|---|---|---|---|---|---|\n",
        report::today(),
        map_size.0,
        map_size.1,
        100.0 * DISTINCT_RATIO
    );
    let mut notes = String::new();
    for (name, wafer) in &wafers {
        let bar = progress::bar(eyes, "ngc vs waferloc");
        // Each eye-point rendered once, for the rates and then for the timing passes.
        let scored: Vec<(Pair, (GrayImage, Vec<f32>))> = (0..eyes)
            .into_par_iter()
            .map(|i| -> Result<_> {
                let e = wafer.eye_point(i);
                let (img, g) = (GrayImage::from_u8(e.width, e.height, &e.pixels)?, grey(&e.pixels));
                let waferloc = score(&e.truth, &localizer.localize(&img)?, size).0;
                let found = ngc.locate(&g).found().map(|c| (c, 0.0, 1.0));
                let ngc = score_pose(&e.truth, found, size).0;
                bar.inc(1);
                Ok((Pair { truth: e.truth, waferloc, ngc }, (img, g)))
            })
            .collect::<Result<_>>()?;
        bar.finish_and_clear();
        // waferloc's time varies with the view (a hit stops early, a miss tries every basis),
        // NGC's does not (the same transforms for every view): waferloc is timed on all the
        // case's eye-points, so that its median is not that of a small sample of views, and NGC
        // on the first `timing_eyes` of them.
        let (pairs, timed): (Vec<Pair>, Vec<(GrayImage, Vec<f32>)>) = scored.into_iter().unzip();
        let ngc_timed = &timed[..(timing_eyes as usize).min(timed.len())];
        let localize_ms = |img: &GrayImage| -> Result<f64> {
            let t = Instant::now();
            std::hint::black_box(localizer.localize(img)?);
            Ok(t.elapsed().as_secs_f64() * 1e3)
        };
        let locate_ms = |g: &[f32]| {
            let t = Instant::now();
            std::hint::black_box(ngc.locate(g));
            t.elapsed().as_secs_f64() * 1e3
        };
        // Each method in passes of its own over the same eye-points, as the standard timing
        // pass times waferloc, the passes alternating so that a slow spell of the machine falls
        // on both.
        let (mut ms_w, mut ms_n, mut ms_cold) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..TIMING_ROUNDS {
            for (img, _) in &timed {
                ms_w.push(localize_ms(img)?);
            }
            ms_n.extend(ngc_timed.iter().map(|(_, g)| locate_ms(g)));
        }
        // And waferloc right after each NGC call, as they came one after the other before: NGC's
        // transforms stream the map's whole spectrum (hundreds of MB) through the caches, so the
        // query starts with its index out of them.
        for (img, g) in ngc_timed {
            locate_ms(g);
            ms_cold.push(localize_ms(img)?);
        }
        let (med_w, med_n) = (quantile(&mut ms_w, 0.5), quantile(&mut ms_n, 0.5));
        let (ngc_lo, ngc_hi) = (quantile(&mut ms_n, 0.05), quantile(&mut ms_n, 0.95));
        let med_cold = quantile(&mut ms_cold, 0.5);
        let locatable = pairs.iter().filter(|p| p.truth.locatable()).count();
        let count = |f: &dyn Fn(&Pair) -> bool| pairs.iter().filter(|p| f(p)).count();
        for (method, outcome, med) in
            [("waferloc", (|p: &Pair| p.waferloc) as fn(&Pair) -> Outcome, med_w), ("NGC", |p: &Pair| p.ngc, med_n)]
        {
            let hits = count(&|p| p.truth.locatable() && outcome(p) == Outcome::Hit);
            let misses = count(&|p| p.truth.locatable() && outcome(p) == Outcome::Miss);
            let fas = count(&|p| outcome(p) == Outcome::FalseAlarm);
            // One decimal: a ratio near the target of × 100 must not round onto it.
            let ratio = if method == "NGC" { format!("× {:.1}", med_n / med_w) } else { String::new() };
            body.push_str(&format!(
                "| {name} | {method} | {} | {fas} of {} | {} | {med:.2} | {ratio} |\n",
                rate(hits, locatable),
                pairs.len(),
                rate(misses, locatable)
            ));
        }
        let ngc_failed: Vec<&Pair> = pairs.iter().filter(|p| p.truth.locatable() && p.ngc != Outcome::Hit).collect();
        let rescued = ngc_failed.iter().filter(|p| p.waferloc == Outcome::Hit).count();
        notes.push_str(&format!(
            "- {name}: of the {} locatable eye-points NGC did not hit, waferloc hit {}. NGC's {} timed calls took \
             {ngc_lo:.1} to {ngc_hi:.1} ms (5th to 95th percentile). Timed right after each NGC call on its {} \
             eye-points, its caches cold, waferloc took {med_cold:.2} ms (× {:.1}).\n",
            ngc_failed.len(),
            rate(rescued, ngc_failed.len()),
            ms_n.len(),
            ngc_timed.len(),
            med_n / med_cold
        ));
    }
    body.push('\n');
    body.push_str(&notes);
    println!("{body}");
    report::replace_section(&root.join("docs/BENCHMARKS.md"), "ngc", &body)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A map of lightly smoothed noise: every window differs from every other.
    pub(crate) fn texture(w: usize, h: usize) -> Vec<f32> {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let raw: Vec<f32> = (0..w * h)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (state >> 40) as f32 / (1u64 << 24) as f32
            })
            .collect();
        (0..w * h)
            .map(|k| {
                let (x, y) = (k % w, k / w);
                let (x1, y1) = ((x + 1).min(w - 1), (y + 1).min(h - 1));
                (raw[k] + raw[y * w + x1] + raw[y1 * w + x] + raw[y1 * w + x1]) / 4.0
            })
            .collect()
    }

    #[test]
    fn finds_a_window_cut_from_the_map_at_its_place_and_gain() {
        let (w, h, ew, eh) = (128, 96, 32, 24);
        let map = texture(w, h);
        let ngc = NgcMatcher::new(&map, w, h, (ew, eh)).expect("fits");
        let (u, v) = (57, 33);
        // A cut with other gain and offset: NCC ignores both.
        let eye: Vec<f32> = (0..ew * eh).map(|k| 0.1 + 0.5 * map[(v + k / ew) * w + u + k % ew]).collect();
        let a = ngc.locate(&eye);
        assert!(a.peak > 0.999, "peak {}", a.peak);
        let c = a.found().expect("a distinct match");
        assert!((c[0] - (u as f64 + 15.5)).abs() < 0.05 && (c[1] - (v as f64 + 11.5)).abs() < 0.05, "{c:?}");
    }

    #[test]
    fn a_flat_eye_point_is_not_found() {
        let map = texture(64, 64);
        let ngc = NgcMatcher::new(&map, 64, 64, (16, 16)).expect("fits");
        assert!(ngc.locate(&[0.5; 256]).found().is_none());
    }

    #[test]
    fn an_eye_point_larger_than_the_map_is_an_error() {
        assert!(NgcMatcher::new(&[0.0; 100], 10, 10, (11, 4)).is_err());
    }
}

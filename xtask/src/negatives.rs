//! `cargo xtask eval --negatives N`: eye-points that must never be found — from a layout that is
//! not on the map, pure and smoothed noise, flat fields, the map's own blank areas, and heavily
//! obliterated views of the map (found at the truth is fine there; anywhere else is a false
//! alarm) — and the false alarms among them, against the target of 0 in 10,000.

use std::path::Path;
use std::time::Instant;

use anyhow::Result;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use waferloc::{GrayImage, Localization, Localizer, LocalizerConfig, MapConfig};
use waferloc_synth::{ContentClass, SynthConfig, VariationConfig, VariationKind, Wafer};

use crate::eval::{build_map, rate, score, EdgeOptions, Outcome};
use crate::{progress, report};

/// The kinds of negatives, drawn in turn.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    OffMap,
    Noise,
    SmoothNoise,
    Flat,
    Blank,
    Obliterated,
}

const KINDS: [Kind; 6] = [Kind::OffMap, Kind::Noise, Kind::SmoothNoise, Kind::Flat, Kind::Blank, Kind::Obliterated];

impl Kind {
    fn name(self) -> &'static str {
        match self {
            Kind::OffMap => "off the map (unindexed layout, full variation)",
            Kind::Noise => "white noise",
            Kind::SmoothNoise => "smoothed noise (blobs)",
            Kind::Flat => "flat field with illumination and sensor noise",
            Kind::Blank => "the map's blank areas (full variation)",
            Kind::Obliterated => "views of the map ≥ 75 % obliterated",
        }
    }
}

/// One negative's result.
struct Result1 {
    /// The negative's number in the run (`KINDS` in turn).
    index: u64,
    kind: Kind,
    answer: Localization,
    outcome: Outcome,
}

/// Eye-point `i` of the stream of kind `kind`: its pixels and, for on-map kinds, its truth.
fn negative(wafers: &Wafers, kind: Kind, i: u64) -> (Vec<u8>, Option<waferloc_synth::EyeTruth>) {
    let (w, h) = (256usize, 256usize);
    let mut rng = ChaCha8Rng::seed_from_u64(wafers.seed.wrapping_mul(1_000_003) ^ (i << 8) ^ kind as u64);
    match kind {
        Kind::OffMap => {
            let e = wafers.off_map.eye_point(i);
            (e.pixels, Some(e.truth))
        }
        Kind::Noise => {
            let (mean, sd) = (rng.random_range(40.0..200.0), rng.random_range(5.0..60.0));
            let px =
                (0..w * h).map(|_| (mean + sd * (rng.random::<f64>() - 0.5) * 3.46).clamp(0.0, 255.0) as u8).collect();
            (px, None)
        }
        Kind::SmoothNoise => {
            let r = rng.random_range(1..6usize);
            let raw: Vec<f64> = (0..w * h).map(|_| rng.random::<f64>()).collect();
            let mut px = box_blur(&raw, w, h, r);
            px = box_blur(&px, w, h, r);
            let (lo, hi) = px.iter().fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
            (px.iter().map(|v| ((v - lo) / (hi - lo).max(1e-9) * 255.0) as u8).collect(), None)
        }
        Kind::Flat => {
            let (level, gx, gy, sd) = (
                rng.random_range(20.0..230.0),
                rng.random_range(-0.1..0.1),
                rng.random_range(-0.1..0.1),
                rng.random_range(0.5..6.0),
            );
            let px = (0..w * h)
                .map(|k| {
                    let (x, y) = ((k % w) as f64, (k / w) as f64);
                    (level + gx * x + gy * y + sd * (rng.random::<f64>() - 0.5) * 3.46).clamp(0.0, 255.0) as u8
                })
                .collect();
            (px, None)
        }
        Kind::Blank => {
            // The next eye-point of the map's stream over blank content (a few % of all).
            let k = (i * 400..i * 400 + 400_000)
                .find(|&k| {
                    let t = wafers.on_map.eye_truth(k);
                    t.present && t.class == ContentClass::Blank
                })
                .unwrap_or(i * 400);
            let e = wafers.on_map.eye_point(k);
            (e.pixels, Some(e.truth))
        }
        Kind::Obliterated => {
            // Obliteration targets are uniform in 0–95 %; about one in five reaches 75 %.
            let mut last = None;
            for k in i * 400..i * 400 + 400 {
                let e = wafers.obliterated.eye_point(k);
                if e.truth.present && e.truth.variation.obliterated_fraction >= 0.75 {
                    return (e.pixels, Some(e.truth));
                }
                last = Some(e);
            }
            last.map_or((vec![0; w * h], None), |e| (e.pixels, Some(e.truth)))
        }
    }
}

fn box_blur(src: &[f64], w: usize, h: usize, r: usize) -> Vec<f64> {
    let mut tmp = vec![0.0; src.len()];
    let mut out = vec![0.0; src.len()];
    let n = (2 * r + 1) as f64;
    for y in 0..h {
        for x in 0..w {
            tmp[y * w + x] = (0..=2 * r).map(|d| src[y * w + (x + d).saturating_sub(r).min(w - 1)]).sum::<f64>() / n;
        }
    }
    for y in 0..h {
        for x in 0..w {
            out[y * w + x] = (0..=2 * r).map(|d| tmp[(y + d).saturating_sub(r).min(h - 1) * w + x]).sum::<f64>() / n;
        }
    }
    out
}

/// The wafers the negatives come from.
struct Wafers {
    seed: u64,
    on_map: Wafer,
    off_map: Wafer,
    obliterated: Wafer,
}

/// Localizes `n` negatives; with the localizer's defaults (`edges` as no flag sets them) the
/// table also replaces its section of `docs/BENCHMARKS.md`.
pub fn run(root: &Path, seed: u64, n: u64, map_size: (u32, u32), edges: EdgeOptions) -> Result<()> {
    let base = SynthConfig { seed, map_size, ..SynthConfig::default() };
    let wafers = Wafers {
        seed,
        on_map: Wafer::new(base.clone()),
        off_map: Wafer::new(SynthConfig { negative_fraction: 1.0, ..base.clone() }),
        obliterated: Wafer::new(SynthConfig {
            negative_fraction: 0.0,
            variation: VariationConfig {
                obliteration_max_fraction: 0.95,
                enabled: VariationKind::ALL.to_vec(),
                ..VariationConfig::full()
            },
            ..base.clone()
        }),
    };
    eprintln!("building the {} × {} map of seed {seed} ...", map_size.0, map_size.1);
    let (map, build_s) = build_map(&wafers.on_map, &MapConfig::default())?;
    let localizer = Localizer::new(&map, edges.apply(LocalizerConfig::default()))?;
    let bar = progress::bar(n, "negatives");
    let t = Instant::now();
    let results: Vec<Result1> = (0..n)
        .into_par_iter()
        .map(|i| -> Result<Result1> {
            let kind = KINDS[(i % KINDS.len() as u64) as usize];
            let (px, truth) = negative(&wafers, kind, i / KINDS.len() as u64);
            let img = GrayImage::from_u8(256, 256, &px)?;
            let answer = localizer.localize(&img)?;
            let outcome = match &truth {
                Some(t) => score(t, &answer, (256, 256)).0,
                None if answer.found().is_some() => Outcome::FalseAlarm,
                None => Outcome::CorrectRejection,
            };
            bar.inc(1);
            Ok(Result1 { index: i, kind, answer, outcome })
        })
        .collect::<Result<_>>()?;
    bar.finish_and_clear();
    let secs = t.elapsed().as_secs_f64();
    let mut table = String::from(
        "| negatives | eye-points | false alarms | found at the truth | ambiguous | not found |\n|---|---|---|---|---|---|\n",
    );
    let mut total_fa = 0;
    for kind in KINDS {
        let of: Vec<&Result1> = results.iter().filter(|r| r.kind == kind).collect();
        let fa = of.iter().filter(|r| r.outcome == Outcome::FalseAlarm).count();
        let at_truth = of.iter().filter(|r| r.outcome == Outcome::Hit).count();
        let amb = of.iter().filter(|r| matches!(r.answer, Localization::Ambiguous { .. })).count();
        let nf = of.iter().filter(|r| matches!(r.answer, Localization::NotFound(_))).count();
        total_fa += fa;
        table.push_str(&format!("| {} | {} | {} | {at_truth} | {amb} | {nf} |\n", kind.name(), of.len(), fa));
    }
    let flags = edges.flags();
    let settings = if flags.is_empty() { "default settings" } else { "the localizer's defaults but for the flags" };
    let body = format!(
        "`cargo xtask eval --negatives {n}{flags}` (seed {seed}, {}×{} map built in {build_s:.0} s, {settings}), {}:\n\n{table}\n\
         False alarms in all: {} (target 0 in 10,000). {:.0} s for the {n} eye-points on 2 threads.\n",
        map_size.0,
        map_size.1,
        report::today(),
        rate(total_fa, results.len()),
        secs
    );
    println!("{body}");
    for r in results.iter().filter(|r| r.outcome == Outcome::FalseAlarm) {
        if let Some(f) = r.answer.found() {
            eprintln!(
                "false alarm (negative {}, {}): centre {:?}, {} inliers, log10 NFA {:.1}",
                r.index,
                r.kind.name(),
                f.center,
                f.inliers,
                f.false_alarm_log10
            );
        }
    }
    std::fs::create_dir_all(root.join("target/eval"))?;
    std::fs::write(root.join("target/eval/negatives.md"), &body)?;
    if flags.is_empty() {
        report::replace_section(&root.join("docs/BENCHMARKS.md"), "negatives", &body)?;
    }
    Ok(())
}

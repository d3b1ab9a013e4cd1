//! `cargo xtask eval --incremental` and `cargo xtask eval --track`: localization when the stage's
//! rough position is known (BRIEF §2.4, the paper's §3.1).
//!
//! `--incremental` localizes the same on-map eye-points absolutely and inside prior regions from 1
//! to 16 eye-point fields wide, each holding the true centre at a random place, and once more inside
//! a 10-field region that excludes the truth (where any answer found is a false alarm). `--track`
//! scans the map in a serpentine of abutting fields with a realistic stage error, each answer
//! seeding the next eye-point's region, and falls back to absolute search after a miss.

use std::path::Path;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;
use waferloc::{
    GrayImage, Localization, Localizer, LocalizerConfig, MapConfig, NotFoundReason, Prior, Region, WaferMap,
};
use waferloc_synth::{EyeTruth, Pose, SynthConfig, Wafer};

use crate::eval::{build_map, quantile, rate, score, truth_centre, Outcome};
use crate::{progress, report};

/// Side of one eye-point field on the map, px (the eye-point's side at scale 1).
const FIELD_PX: f64 = 256.0;

/// Region sides, in fields, of the incremental study.
const REGION_FIELDS: [u32; 6] = [1, 2, 4, 8, 10, 16];

/// Side, in fields, of the regions that exclude the truth.
const EXCLUDING_FIELDS: u32 = 10;

/// Where the map comes from: built from the wafer, or read from (and, the first time, written to)
/// a map file, so that the 10,000-tile map is built once.
pub fn map_for(wafer: &Wafer, map_file: Option<&Path>) -> Result<WaferMap> {
    let (w, h) = wafer.config().map_size;
    match map_file {
        Some(path) if path.exists() => {
            eprintln!("reading the map from {} ...", path.display());
            let map = WaferMap::load(path)?;
            if (map.width(), map.height()) != (w, h) {
                bail!(
                    "{} holds a {} × {} map, not the {w} × {h} map asked for (--map-size); delete it or pass another --map-file",
                    path.display(),
                    map.width(),
                    map.height()
                );
            }
            Ok(map)
        }
        _ => {
            eprintln!("building the {w} × {h} map of seed {} ...", wafer.config().seed);
            let (map, build_s) = build_map(wafer, &MapConfig::default())?;
            eprintln!(
                "  {} features, {} entries, built in {build_s:.1} s",
                map.features().len(),
                map.index().entry_count()
            );
            if let Some(path) = map_file {
                if let Some(dir) = path.parent() {
                    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
                }
                map.save(path)?;
                eprintln!("  saved to {}", path.display());
            }
            Ok(map)
        }
    }
}

/// A region of `fields × fields` eye-point fields holding `centre` at a random place.
fn region_holding(centre: [f64; 2], fields: u32, rng: &mut ChaCha8Rng) -> Region {
    let side = fields as f64 * FIELD_PX;
    let (u, v): (f64, f64) = (rng.random(), rng.random());
    let (x0, y0) = (centre[0] - u * side, centre[1] - v * side);
    Region::new(x0, y0, x0 + side, y0 + side)
}

/// A region of `fields × fields` fields at least one field away from `centre`, on the side of the
/// map with the most room, so that it lies over mapped ground.
fn region_excluding(centre: [f64; 2], fields: u32, map: (u32, u32), rng: &mut ChaCha8Rng) -> Region {
    let side = fields as f64 * FIELD_PX;
    let room = [centre[0], map.0 as f64 - centre[0], centre[1], map.1 as f64 - centre[1]];
    let best = (0..4).max_by(|&a, &b| room[a].total_cmp(&room[b])).unwrap_or(0);
    let along: f64 = rng.random::<f64>() - 0.5;
    let gap = FIELD_PX;
    let (x0, y0) = match best {
        0 => (centre[0] - gap - side, centre[1] - (0.5 + along) * side),
        1 => (centre[0] + gap, centre[1] - (0.5 + along) * side),
        2 => (centre[0] - (0.5 + along) * side, centre[1] - gap - side),
        _ => (centre[0] - (0.5 + along) * side, centre[1] + gap),
    };
    Region::new(x0, y0, x0 + side, y0 + side)
}

/// The modes of the incremental study, in table order: absolute, each region size, excluding.
#[derive(Clone, Copy)]
enum Mode {
    Absolute,
    Holding(u32),
    Excluding,
}

impl Mode {
    fn all() -> Vec<Mode> {
        let mut m = vec![Mode::Absolute];
        m.extend(REGION_FIELDS.iter().map(|&f| Mode::Holding(f)));
        m.push(Mode::Excluding);
        m
    }

    fn label(self) -> String {
        match self {
            Mode::Absolute => "absolute (no region)".into(),
            Mode::Holding(f) => format!("{f} × {f} fields"),
            Mode::Excluding => format!("{EXCLUDING_FIELDS} × {EXCLUDING_FIELDS} fields, truth outside"),
        }
    }

    /// The prior of this mode for eye-point `index` with its truth.
    fn prior(self, truth: &EyeTruth, index: u64, seed: u64, map: (u32, u32)) -> Prior {
        let centre = truth_centre(truth, (FIELD_PX as u32, FIELD_PX as u32)).unwrap_or([0.0, 0.0]);
        let salt = match self {
            Mode::Absolute => return Prior::default(),
            Mode::Holding(f) => f as u64,
            Mode::Excluding => 1000,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(waferloc_synth::seed::sub_seed(seed, &[300, index, salt]));
        let region = match self {
            Mode::Holding(f) => region_holding(centre, f, &mut rng),
            _ => region_excluding(centre, EXCLUDING_FIELDS, map, &mut rng),
        };
        Prior { region: Some(region), ..Prior::default() }
    }
}

/// One eye-point under one mode.
#[derive(Clone, Copy)]
struct Cell {
    outcome: Outcome,
    found: bool,
    entries: u64,
}

/// The answer a trace ends with.
fn final_answer(trace: &waferloc::Trace) -> Localization {
    trace.answers.last().cloned().unwrap_or(Localization::NotFound(NotFoundReason::NoBasis))
}

/// Runs `cargo xtask eval --incremental`: `eyes` on-map eye-points in every mode, `timing_eyes` of
/// them timed one by one on one thread; writes the section "incremental" of docs/BENCHMARKS.md.
pub fn incremental(
    root: &Path,
    seed: u64,
    map_size: (u32, u32),
    map_file: Option<&Path>,
    eyes: u64,
    timing_eyes: u64,
) -> Result<()> {
    let wafer = Wafer::new(SynthConfig { seed, map_size, ..SynthConfig::default() });
    let map = map_for(&wafer, map_file)?;
    let localizer = Localizer::new(&map, LocalizerConfig::default())?;
    let modes = Mode::all();
    // On-map eye-points of the standard stream, in order.
    let indices: Vec<u64> = (0..).filter(|&i| wafer.eye_truth(i).present).take(eyes as usize).collect();
    let bar = progress::bar(indices.len() as u64, "incremental");
    let rows: Vec<(EyeTruth, Vec<Cell>)> = indices
        .par_iter()
        .map(|&i| -> Result<_> {
            let eye = wafer.eye_point(i);
            let img = GrayImage::from_u8(eye.width, eye.height, &eye.pixels)?;
            let cells = modes
                .iter()
                .map(|m| -> Result<Cell> {
                    let trace = localizer.trace(&img, &m.prior(&eye.truth, i, seed, map_size))?;
                    let answer = final_answer(&trace);
                    let (outcome, _) = score(&eye.truth, &answer, wafer.config().eye_size);
                    Ok(Cell { outcome, found: answer.found().is_some(), entries: trace.stats.entries })
                })
                .collect::<Result<Vec<_>>>()?;
            bar.inc(1);
            Ok((eye.truth, cells))
        })
        .collect::<Result<_>>()?;
    bar.finish_and_clear();

    // Timing: the first eye-points again, every mode, one by one on this thread.
    let timed: Vec<(u64, EyeTruth, GrayImage)> = indices
        .iter()
        .take(timing_eyes as usize)
        .map(|&i| {
            let e = wafer.eye_point(i);
            GrayImage::from_u8(e.width, e.height, &e.pixels).map(|g| (i, e.truth, g))
        })
        .collect::<Result<_, _>>()?;
    let bar = progress::bar(timed.len() as u64, "timing");
    let mut ms: Vec<Vec<f64>> = vec![Vec::new(); modes.len()];
    for (i, truth, img) in &timed {
        for (k, m) in modes.iter().enumerate() {
            let prior = m.prior(truth, *i, seed, map_size);
            let t = Instant::now();
            std::hint::black_box(localizer.localize_with(img, &prior)?);
            ms[k].push(t.elapsed().as_secs_f64() * 1e3);
        }
        bar.inc(1);
    }
    bar.finish_and_clear();

    let file_arg = map_file.map(|p| format!(" --map-file {}", p.display())).unwrap_or_default();
    let body = incremental_table(&file_arg, &rows, &modes, &mut ms, seed, map_size, &map, timed.len());
    println!("{body}");
    report::replace_section(
        &root.join("docs/BENCHMARKS.md"),
        &format!("incremental-{}x{}", map_size.0, map_size.1),
        &body,
    )
}

#[allow(clippy::too_many_arguments)]
fn incremental_table(
    map_file: &str,
    rows: &[(EyeTruth, Vec<Cell>)],
    modes: &[Mode],
    ms: &mut [Vec<f64>],
    seed: u64,
    map_size: (u32, u32),
    map: &WaferMap,
    timed: usize,
) -> String {
    let tiles = (map_size.0 as f64 / FIELD_PX) * (map_size.1 as f64 / FIELD_PX);
    let mut s = format!(
        "`cargo xtask eval --incremental {} --seed {seed} --map-size {},{} --timing-eyes {timed}{map_file}` ({}): \
         {} × {} map ({tiles:.0} eye-point fields, {} features, {} index entries), {} on-map eye-points of the \
         standard stream with the full variation mix, default settings. A region of n × n fields (a field is \
         256 map px) holds the true centre at a random place; the last row's regions lie at least one field \
         away from the truth, so any answer found there is a false alarm. Entries are the index entries the \
         votes read; times are medians over the first {timed} eye-points, timed one by one on one thread.\n\n\
         | prior region | share of the map | hit (of locatable) | false alarms | miss | entries visited, median | vs absolute | time median ms | vs absolute |\n\
         |---|---|---|---|---|---|---|---|---|\n",
        rows.len(),
        map_size.0,
        map_size.1,
        report::today(),
        map_size.0,
        map_size.1,
        map.features().len(),
        map.index().entry_count(),
        rows.len(),
    );
    let locatable = rows.iter().filter(|(t, _)| t.locatable()).count();
    let mut entries_abs = f64::NAN;
    let mut ms_abs = f64::NAN;
    for (k, m) in modes.iter().enumerate() {
        let hits = rows.iter().filter(|(t, c)| t.locatable() && c[k].outcome == Outcome::Hit).count();
        let misses = rows.iter().filter(|(t, c)| t.locatable() && c[k].outcome == Outcome::Miss).count();
        let fas = match m {
            Mode::Excluding => rows.iter().filter(|(_, c)| c[k].found).count(),
            _ => rows.iter().filter(|(_, c)| c[k].outcome == Outcome::FalseAlarm).count(),
        };
        let mut entries: Vec<f64> = rows.iter().map(|(_, c)| c[k].entries as f64).collect();
        let entries_med = quantile(&mut entries, 0.5);
        let time_med = quantile(&mut ms[k], 0.5);
        if k == 0 {
            entries_abs = entries_med;
            ms_abs = time_med;
        }
        let share = match m {
            Mode::Absolute => "100 %".to_string(),
            Mode::Holding(f) => format!("{:.2} %", 100.0 * (*f as f64).powi(2) / tiles),
            Mode::Excluding => format!("{:.2} %", 100.0 * (EXCLUDING_FIELDS as f64).powi(2) / tiles),
        };
        let (hit_s, miss_s) = match m {
            Mode::Excluding => ("—".to_string(), "—".to_string()),
            _ => (rate(hits, locatable), rate(misses, locatable)),
        };
        s.push_str(&format!(
            "| {} | {share} | {hit_s} | {fas} of {} | {miss_s} | {entries_med:.0} | {:.2} % | {time_med:.2} | × {:.3} |\n",
            m.label(),
            rows.len(),
            100.0 * entries_med / entries_abs.max(1.0),
            time_med / ms_abs,
        ));
    }
    s
}

/// One field of the tracking scan.
struct Step {
    index: u64,
    truth: EyeTruth,
    img: GrayImage,
    /// Where the stage was told to go (the field's nominal centre), map px.
    commanded: [f64; 2],
}

/// The serpentine scan: `n` abutting fields at a fixed wafer rotation and scale, each landing off
/// its commanded place by the stage error (a random walk of 0.5 px per move plus 4 px of
/// independent error, per axis).
fn serpentine(wafer: &Wafer, seed: u64, n: usize) -> Result<Vec<Step>> {
    let (mw, mh) = wafer.config().map_size;
    let (ew, eh) = wafer.config().eye_size;
    let mut rng = ChaCha8Rng::seed_from_u64(waferloc_synth::seed::sub_seed(seed, &[400]));
    let angle_deg: f64 = rng.random_range(-180.0..180.0);
    let scale: f64 = rng.random_range(0.9..1.1);
    let step = FIELD_PX * scale;
    let reach = scale * (ew as f64 / 2.0).hypot(eh as f64 / 2.0) + 20.0;
    let cols = (((mw as f64 - 2.0 * reach) / step).floor() as usize + 1).max(1);
    let rows = (((mh as f64 - 2.0 * reach) / step).floor() as usize + 1).max(1);
    let normal = |rng: &mut ChaCha8Rng| -> f64 { StandardNormal.sample(rng) };
    let mut drift = [0.0f64; 2];
    let mut plan = Vec::new();
    'scan: for r in 0..rows {
        for c in 0..cols {
            if plan.len() == n {
                break 'scan;
            }
            let c = if r % 2 == 0 { c } else { cols - 1 - c };
            let commanded = [reach + c as f64 * step, reach + r as f64 * step];
            drift = [drift[0] + 0.5 * normal(&mut rng), drift[1] + 0.5 * normal(&mut rng)];
            let err = [drift[0] + 4.0 * normal(&mut rng), drift[1] + 4.0 * normal(&mut rng)];
            let centre = [
                (commanded[0] + err[0]).clamp(reach, mw as f64 - reach),
                (commanded[1] + err[1]).clamp(reach, mh as f64 - reach),
            ];
            plan.push((plan.len() as u64, commanded, Pose::centred(centre, angle_deg, scale, ew, eh)));
        }
    }
    plan.into_par_iter()
        .map(|(k, commanded, pose)| {
            let index = 2_000_000 + k;
            let eye = wafer.eye_point_at(index, &pose);
            let img = GrayImage::from_u8(eye.width, eye.height, &eye.pixels)?;
            Ok(Step { index, truth: eye.truth, img, commanded })
        })
        .collect()
}

/// Runs `cargo xtask eval --track`: a serpentine scan of up to `n` fields; writes the section
/// "track" of docs/BENCHMARKS.md.
pub fn track(
    root: &Path,
    seed: u64,
    map_size: (u32, u32),
    map_file: Option<&Path>,
    n: u64,
    timing_eyes: u64,
) -> Result<()> {
    let wafer = Wafer::new(SynthConfig { seed, map_size, ..SynthConfig::default() });
    let map = map_for(&wafer, map_file)?;
    let localizer = Localizer::new(&map, LocalizerConfig::default())?;
    eprintln!("rendering the scan ...");
    let scan = serpentine(&wafer, seed, n as usize)?;
    let size = wafer.config().eye_size;

    // The tracked scan, in order, on this thread: each answer found seeds the next region.
    let bar = progress::bar(scan.len() as u64, "tracking");
    let mut last: Option<([f64; 2], [f64; 2])> = None; // (found centre, its commanded centre)
    let (mut hits, mut fas, mut locatable, mut absolute_searches, mut reacquired) = (0, 0, 0, 0, 0);
    let mut ms = Vec::with_capacity(scan.len());
    let mut after_miss = false;
    for s in &scan {
        let prior = match last {
            Some((found, commanded)) => {
                let p = [found[0] + s.commanded[0] - commanded[0], found[1] + s.commanded[1] - commanded[1]];
                let h = FIELD_PX / 2.0;
                Prior { region: Some(Region::new(p[0] - h, p[1] - h, p[0] + h, p[1] + h)), ..Prior::default() }
            }
            None => {
                absolute_searches += 1;
                Prior::default()
            }
        };
        let searched_absolutely = prior.region.is_none();
        let t = Instant::now();
        let answer = localizer.localize_with(&s.img, &prior)?;
        ms.push(t.elapsed().as_secs_f64() * 1e3);
        let (outcome, _) = score(&s.truth, &answer, size);
        locatable += s.truth.locatable() as usize;
        hits += (outcome == Outcome::Hit && s.truth.locatable()) as usize;
        fas += (outcome == Outcome::FalseAlarm) as usize;
        if searched_absolutely && after_miss && outcome == Outcome::Hit {
            reacquired += 1;
        }
        last = answer.found().map(|f| (f.center, s.commanded));
        after_miss = last.is_none();
        bar.inc(1);
    }
    bar.finish_and_clear();

    // Absolute search on the same eye-points: rates in parallel, times on this thread.
    let absolute: Vec<Outcome> = scan
        .par_iter()
        .map(|s| localizer.localize(&s.img).map(|a| score(&s.truth, &a, size).0))
        .collect::<Result<_, _>>()?;
    let abs_hits = scan.iter().zip(&absolute).filter(|(s, o)| s.truth.locatable() && **o == Outcome::Hit).count();
    let abs_fas = absolute.iter().filter(|o| **o == Outcome::FalseAlarm).count();
    let timed = (timing_eyes as usize).min(scan.len());
    let mut abs_ms = Vec::with_capacity(timed);
    for s in scan.iter().take(timed) {
        let t = Instant::now();
        std::hint::black_box(localizer.localize(&s.img)?);
        abs_ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let mut track_first = ms[..timed].to_vec();
    let (track_med, track_p95) = (quantile(&mut ms.clone(), 0.5), quantile(&mut ms, 0.95));
    let track_first_med = quantile(&mut track_first, 0.5);
    let abs_med = quantile(&mut abs_ms.clone(), 0.5);
    let abs_p95 = quantile(&mut abs_ms, 0.95);
    let first = scan.first().map(|s| s.index).unwrap_or(0);
    let file_arg = map_file.map(|p| format!(" --map-file {}", p.display())).unwrap_or_default();
    let body = format!(
        "`cargo xtask eval --track {n} --seed {seed} --map-size {},{} --timing-eyes {timing_eyes}{file_arg}` ({}): a serpentine scan \
         of {} abutting fields (eye-points {first}.. of the stream, full variation mix, one wafer rotation and scale \
         for the whole scan), the stage landing off each commanded place by a random walk of 0.5 px per move plus \
         4 px of independent error (σ per axis). Each answer found seeds the next eye-point's region (one field \
         square around the found centre moved by the commanded step); after an answer not found the next \
         eye-point is searched absolutely.\n\n\
         | mode | hit (of locatable) | false alarms | absolute searches | re-acquisitions | time median ms | time p95 ms |\n\
         |---|---|---|---|---|---|---|\n\
         | tracking | {} | {fas} of {} | {absolute_searches} | {reacquired} | {track_med:.2} | {track_p95:.2} |\n\
         | absolute, every eye-point | {} | {abs_fas} of {} | {} | — | {abs_med:.2} (first {timed}) | {abs_p95:.2} |\n\n\
         Over the first {timed} eye-points, tracking's median time is {track_first_med:.2} ms against absolute search's \
         {abs_med:.2} ms (× {:.3}). A re-acquisition is an absolute search after an answer not found that finds the \
         eye-point again.\n",
        map_size.0,
        map_size.1,
        report::today(),
        scan.len(),
        rate(hits, locatable),
        scan.len(),
        rate(abs_hits, locatable),
        scan.len(),
        scan.len(),
        track_first_med / abs_med,
    );
    println!("{body}");
    report::replace_section(&root.join("docs/BENCHMARKS.md"), &format!("track-{}x{}", map_size.0, map_size.1), &body)
}

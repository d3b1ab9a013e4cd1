//! `cargo xtask eval`: the main job — localization rates, errors and times on the synthetic wafer.

use std::collections::BTreeMap;
use std::fs;
use std::path::Path;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use rayon::prelude::*;
use serde::Serialize;
use waferloc::{GrayImage, Localization, Localizer, LocalizerConfig, MapConfig, Trace, WaferMap};
use waferloc_synth::{AppliedVariation, ContentClass, EyeTruth, SynthConfig, VariationConfig, VariationKind, Wafer};

use crate::{progress, report};
use waferloc_picture as draw;

/// What an eval run does.
pub struct EvalOptions {
    /// Dataset seed.
    pub seed: u64,
    /// Eye-points in the main pass.
    pub eyes: u64,
    /// Map side, px.
    pub map_size: (u32, u32),
    /// Eye-points of each side study (plain bins, per variation); 0 skips them.
    pub side_eyes: u64,
    /// Eye-points of the single-threaded timing pass.
    pub timing_eyes: u64,
    /// Regression gate: fail when the figures fall outside these bounds.
    pub gate: Option<Gate>,
    /// The eye-points' variation.
    pub variation: VariationConfig,
    /// Candidates screened per vote before verification (0: none; [`LocalizerConfig`]).
    pub screen: usize,
    /// Poses pooled across bases verified after each basis (0: none; [`LocalizerConfig`]).
    pub pool: usize,
    /// What the edges may do.
    pub edges: EdgeOptions,
}

/// The edges' part in the answers, as the eval's flags set it ([`LocalizerConfig`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EdgeOptions {
    /// Corners' log10 false alarms from which edges may decide (none: never).
    pub rescue: Option<f64>,
    /// Whether found poses are refined on the edges.
    pub refinement: bool,
}

impl EdgeOptions {
    /// From `--edge-rescue`, `--no-edge-rescue` and `--no-edge-refinement`: the localizer's
    /// defaults unless a flag says otherwise.
    pub fn new(rescue: Option<f64>, no_rescue: bool, no_refinement: bool) -> Self {
        let d = LocalizerConfig::default();
        Self {
            rescue: if no_rescue { None } else { rescue.or(d.edge_rescue_log10) },
            refinement: d.edge_refinement && !no_refinement,
        }
    }

    /// `cfg` with the edges' part set as these options say.
    pub fn apply(self, cfg: LocalizerConfig) -> LocalizerConfig {
        LocalizerConfig { edge_rescue_log10: self.rescue, edge_refinement: self.refinement, ..cfg }
    }

    /// The flags that ask for these options: empty for the localizer's defaults.
    pub fn flags(self) -> String {
        let d = LocalizerConfig::default();
        let mut out = String::new();
        match self.rescue {
            None => out.push_str(" --no-edge-rescue"),
            Some(r) if Some(r) != d.edge_rescue_log10 => out.push_str(&format!(" --edge-rescue {r}")),
            Some(_) => {}
        }
        if self.refinement != d.edge_refinement {
            out.push_str(" --no-edge-refinement");
        }
        out
    }
}

impl EvalOptions {
    /// The localizer's configuration: the defaults, with the screening asked for.
    pub fn localizer_config(&self) -> LocalizerConfig {
        self.edges.apply(LocalizerConfig {
            screened_candidates: self.screen,
            pooled_verifications: self.pool,
            ..LocalizerConfig::default()
        })
    }
}

/// Bounds the quick run must meet in CI.
pub struct Gate {
    /// Least hit rate at the default bases.
    pub min_hit_rate: f64,
    /// Most false alarms (on and off the map).
    pub max_false_alarms: usize,
    /// Largest miss rate.
    pub max_miss_rate: f64,
}

/// The outcome of one task.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Outcome {
    Hit,
    FalseAlarm,
    Miss,
    CorrectRejection,
}

/// |a − b| in degrees, on the circle.
fn angle_error_deg(a: f64, b: f64) -> f64 {
    ((a - b + 540.0).rem_euclid(360.0) - 180.0).abs()
}

/// Where the truth puts the centre of an on-map eye-point of `eye_size`, map px.
pub(crate) fn truth_centre(truth: &EyeTruth, eye_size: (u32, u32)) -> Option<[f64; 2]> {
    let c = eye_centre(eye_size);
    truth.transform.map(|t| [t[0] * c[0] - t[1] * c[1] + t[2], t[1] * c[0] + t[0] * c[1] + t[3]])
}

/// Distance between two points, px.
fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// The centre of an eye-point of `eye_size`, eye px (BRIEF §3).
fn eye_centre(eye_size: (u32, u32)) -> [f64; 2] {
    [(eye_size.0 as f64 - 1.0) / 2.0, (eye_size.1 as f64 - 1.0) / 2.0]
}

/// The relative error of a scale found against the truth's transform `[a, b, tx, ty]`.
fn scale_error(scale: f64, truth: [f64; 4]) -> f64 {
    (scale / truth[0].hypot(truth[1]) - 1.0).abs()
}

/// Scores an answer against the truth: a hit is within 2 px, 1° and 1 % of it.
pub(crate) fn score(truth: &EyeTruth, answer: &Localization, eye_size: (u32, u32)) -> (Outcome, Option<f64>) {
    score_pose(truth, answer.found().map(|f| (f.center, f.angle_deg, f.scale)), eye_size)
}

/// Scores a pose found — `(centre, angle in degrees, scale)` — or none, against the truth.
pub(crate) fn score_pose(
    truth: &EyeTruth,
    found: Option<([f64; 2], f64, f64)>,
    eye_size: (u32, u32),
) -> (Outcome, Option<f64>) {
    match (found, truth.transform, truth_centre(truth, eye_size)) {
        (Some((center, angle_deg, scale)), Some(t), Some(truth_center)) => {
            let err = dist(center, truth_center);
            let ta = t[1].atan2(t[0]).to_degrees();
            let da = angle_error_deg(angle_deg, ta);
            let ds = scale_error(scale, t);
            if err <= 2.0 && da <= 1.0 && ds <= 0.01 {
                (Outcome::Hit, Some(err))
            } else {
                (Outcome::FalseAlarm, Some(err))
            }
        }
        (Some(_), _, _) => (Outcome::FalseAlarm, None),
        (None, Some(_), _) => (Outcome::Miss, None),
        (None, None, _) => (Outcome::CorrectRejection, None),
    }
}

/// One eye-point's record.
struct Record {
    truth: EyeTruth,
    trace: Trace,
    /// Per K: outcome and centre error.
    outcomes: Vec<(Outcome, Option<f64>)>,
    /// The map's corners inside the view's footprint, for an eye-point on the map.
    map_corners: Option<usize>,
}

/// The map's corners (its features) inside the footprint the truth gives an eye-point of
/// `eye_size`: what a pose of it could at best have as inliers. `None` off the map.
pub(crate) fn map_corners_in_view(map: &WaferMap, truth: &EyeTruth, eye_size: (u32, u32)) -> Option<usize> {
    let pose = waferloc::Similarity::from_array(truth.transform?);
    inside_view(&map.points_near(&pose, eye_size).0, &pose, eye_size)
}

/// How many of `points` (map px; `WaferMap::points_near`'s, which keep a margin) `pose` puts
/// inside a field of `eye_size`. `None` for a degenerate pose.
fn inside_view(points: &[[f64; 2]], pose: &waferloc::Similarity, eye_size: (u32, u32)) -> Option<usize> {
    let to_eye = pose.inverse()?;
    let (w, h) = (eye_size.0 as f64, eye_size.1 as f64);
    let inside = |e: [f64; 2]| e[0] >= -0.5 && e[1] >= -0.5 && e[0] <= w - 0.5 && e[1] <= h - 0.5;
    Some(points.iter().filter(|&&p| inside(to_eye.apply(p))).count())
}

/// How an answer to a locatable eye-point is tallied: "hit", "false alarm", "ambiguous" or
/// "not found".
pub(crate) fn answer_kind(outcome: Outcome, answer: &Localization) -> &'static str {
    match (outcome, answer) {
        (Outcome::Hit, _) => "hit",
        (Outcome::FalseAlarm, _) => "false alarm",
        (_, Localization::Ambiguous { .. }) => "ambiguous",
        _ => "not found",
    }
}

/// Bounds of the bins of map corners per view.
const CORNER_BINS: [usize; 7] = [0, 10, 20, SPARSE_VIEW, 80, DENSE_VIEW, usize::MAX];

/// A locatable eye-point's answer, for the tables that split answers by what the map offers.
#[derive(Serialize)]
pub(crate) struct Answered {
    /// The map's corners in the view ([`map_corners_in_view`]).
    pub map_corners: usize,
    /// [`answer_kind`].
    pub answer: &'static str,
    /// What the view mostly sees.
    pub class: ContentClass,
}

/// The header of a table of [`answers_row`]s whose first column is `what`.
pub(crate) fn answers_header(what: &str) -> String {
    format!(
        "| {what} | eye-points | hit | ambiguous | not found | false alarm | logic / routing / pads / marks |\n\
         |---|---|---|---|---|---|---|\n"
    )
}

/// One row of such a table: the answers of `set`, named `name`.
pub(crate) fn answers_row(name: &str, set: &[&Answered]) -> String {
    let count = |a: &str| set.iter().filter(|r| r.answer == a).count();
    let classes = [ContentClass::Logic, ContentClass::Routing, ContentClass::Pads, ContentClass::Marks]
        .map(|c| set.iter().filter(|r| r.class == c).count().to_string())
        .join(" / ");
    format!(
        "| {name} | {} | {} | {} | {} | {} | {classes} |\n",
        set.len(),
        rate(count("hit"), set.len()),
        count("ambiguous"),
        count("not found"),
        count("false alarm"),
    )
}

/// The answers by the map's corners in the view: a markdown table.
pub(crate) fn map_corners_table(rows: &[&Answered]) -> String {
    let mut s = answers_header("map corners in the view");
    for w in CORNER_BINS.windows(2) {
        let set: Vec<&Answered> = rows.iter().copied().filter(|r| (w[0]..w[1]).contains(&r.map_corners)).collect();
        let name = if w[1] == usize::MAX { format!("{} or more", w[0]) } else { format!("{}–{}", w[0], w[1] - 1) };
        s.push_str(&answers_row(&name, &set));
    }
    s
}

/// The report's section of hits by the map's corners in the view.
fn corners_section(records: &[Record], k: usize) -> String {
    let rows: Vec<Answered> = records
        .iter()
        .filter(|r| r.truth.locatable())
        .filter_map(|r| {
            let answer = answer_kind(r.outcomes[k].0, &r.trace.answers[k]);
            Some(Answered { map_corners: r.map_corners?, answer, class: r.truth.class })
        })
        .collect();
    let few = rows.iter().filter(|r| r.map_corners < CORNER_BINS[1]).count();
    format!(
        "## By the map's corners in the view (default bases)\n\nThe map's own corners inside each locatable view's footprint: a pose needs {} inliers to verify, so a view with fewer cannot be found from corners however well they are detected ({} of {}, {:.2} %, hold fewer than {}).\n\n{}\n",
        LocalizerConfig::default().verify.min_inliers,
        few,
        rows.len(),
        100.0 * few as f64 / rows.len().max(1) as f64,
        CORNER_BINS[1],
        map_corners_table(&rows.iter().collect::<Vec<_>>())
    )
}

/// Wilson 95 % interval of `k` successes in `n`.
pub fn wilson(k: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (k, n, z) = (k as f64, n as f64, 1.96f64);
    let p = k / n;
    let d = 1.0 + z * z / n;
    let c = p + z * z / (2.0 * n);
    let h = z * ((p * (1.0 - p) + z * z / (4.0 * n)) / n).sqrt();
    (((c - h) / d).max(0.0), ((c + h) / d).min(1.0))
}

pub(crate) fn rate(k: usize, n: usize) -> String {
    let (lo, hi) = wilson(k, n);
    format!("{:.2} % [{:.2}, {:.2}] ({k}/{n})", 100.0 * k as f64 / n.max(1) as f64, 100.0 * lo, 100.0 * hi)
}

pub(crate) fn quantile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// Builds the map of a wafer (timed), with the given index binning.
pub(crate) fn build_map(wafer: &Wafer, config: &MapConfig) -> Result<(WaferMap, f64)> {
    let (w, h) = wafer.config().map_size;
    let t = Instant::now();
    let map = WaferMap::from_source(w, h, 0.5, config, |x0, y0, tw, th| {
        GrayImage::from_u8(tw, th, &wafer.render_map(x0, y0, tw, th))
    })?;
    Ok((map, t.elapsed().as_secs_f64()))
}

fn run_pass(wafer: &Wafer, localizer: &Localizer, eyes: u64, label: &str) -> Result<Vec<Record>> {
    let bar = progress::bar(eyes, label);
    let size = wafer.config().eye_size;
    let out = (0..eyes)
        .into_par_iter()
        .map(|i| -> Result<Record> {
            let eye = wafer.eye_point(i);
            let img = GrayImage::from_u8(eye.width, eye.height, &eye.pixels)?;
            let trace = localizer.trace(&img, &waferloc::Prior::default())?;
            let outcomes = trace.answers.iter().map(|a| score(&eye.truth, a, size)).collect();
            let map_corners = map_corners_in_view(localizer.map(), &eye.truth, size);
            bar.inc(1);
            Ok(Record { truth: eye.truth, trace, outcomes, map_corners })
        })
        .collect::<Result<Vec<_>>>();
    bar.finish_and_clear();
    out
}

#[derive(Serialize, Default, Clone)]
struct ByBases {
    bases: usize,
    hit_rate: f64,
    false_alarm_rate: f64,
    miss_rate: f64,
    offmap_false_alarm_rate: f64,
    hits: usize,
    false_alarms: usize,
    misses: usize,
    locatable: usize,
    offmap_false_alarms: usize,
    offmap: usize,
    unlocatable_false_alarms: usize,
    unlocatable: usize,
}

fn tally(records: &[Record], k: usize) -> ByBases {
    let mut t = ByBases { bases: k + 1, ..Default::default() };
    for r in records {
        let (o, _) = r.outcomes[k];
        if !r.truth.present {
            t.offmap += 1;
            t.offmap_false_alarms += (o == Outcome::FalseAlarm) as usize;
        } else if r.truth.locatable() {
            t.locatable += 1;
            match o {
                Outcome::Hit => t.hits += 1,
                Outcome::FalseAlarm => t.false_alarms += 1,
                _ => t.misses += 1,
            }
        } else {
            t.unlocatable += 1;
            t.unlocatable_false_alarms += (o == Outcome::FalseAlarm) as usize;
        }
    }
    let n = t.locatable.max(1) as f64;
    t.hit_rate = t.hits as f64 / n;
    // Every false alarm on the map counts, blank and periodic areas included.
    t.false_alarm_rate = (t.false_alarms + t.unlocatable_false_alarms) as f64 / n;
    t.miss_rate = t.misses as f64 / n;
    t.offmap_false_alarm_rate = t.offmap_false_alarms as f64 / t.offmap.max(1) as f64;
    t
}

/// Runs the evaluation and writes `target/eval/`.
pub fn run(root: &Path, opts: &EvalOptions) -> Result<()> {
    let out_dir = root.join("target/eval");
    fs::create_dir_all(&out_dir).with_context(|| format!("creating {}", out_dir.display()))?;
    let synth = SynthConfig {
        seed: opts.seed,
        map_size: opts.map_size,
        variation: opts.variation.clone(),
        ..SynthConfig::default()
    };
    let wafer = Wafer::new(synth.clone());
    eprintln!("building the {} × {} map of seed {} ...", opts.map_size.0, opts.map_size.1, opts.seed);
    let map_config = MapConfig::default();
    let (map, build_s) = build_map(&wafer, &map_config)?;
    let mem = map.index().memory_bytes();
    let features = map.features().len();
    eprintln!(
        "map: {} features, {} bases, {} entries in {} bins, {:.1} MiB ({:.0} B per feature), built in {:.1} s",
        features,
        map.index().basis_count(),
        map.index().entry_count(),
        map.index().bin_count(),
        mem.total() as f64 / (1 << 20) as f64,
        mem.total() as f64 / features.max(1) as f64,
        build_s
    );
    let config = opts.localizer_config();
    let k0 = config.max_bases;
    let localizer = Localizer::new(&map, config.clone())?;
    let t = Instant::now();
    let records = run_pass(&wafer, &localizer, opts.eyes, "localizing")?;
    let pass_s = t.elapsed().as_secs_f64();
    let by_bases: Vec<ByBases> = (0..k0).map(|k| tally(&records, k)).collect();
    let main = &by_bases[k0 - 1];
    for r in records.iter().filter(|r| r.outcomes[k0 - 1].0 == Outcome::FalseAlarm) {
        if let Some(f) = r.trace.answers[k0 - 1].found() {
            let truth = truth_centre(&r.truth, wafer.config().eye_size).map_or(String::from("off the map"), |c| {
                let d = [f.center[0] - c[0], f.center[1] - c[1]];
                let t = r.truth.transform.unwrap_or([1.0, 0.0, 0.0, 0.0]);
                let (scale, angle) = (t[0].hypot(t[1]), t[1].atan2(t[0]).to_degrees());
                format!("({:.1}, {:.1}) px from the truth (scale {scale:.3}, angle {angle:.1})", d[0], d[1])
            });
            eprintln!("false alarm {} ({}, present {}): {} inliers, rms {:.2} px, log10 false alarms {:.1}, scale {:.3}, angle {:.1}, {truth}", r.truth.id, r.truth.class.name(), r.truth.present, f.inliers, f.rms_px, f.false_alarm_log10, f.scale, f.angle_deg);
        }
    }
    // Errors of the hits at the default bases.
    let mut pos: Vec<f64> = Vec::new();
    let mut ang: Vec<f64> = Vec::new();
    let mut scl: Vec<f64> = Vec::new();
    for r in &records {
        if let ((Outcome::Hit, Some(e)), Some(f), Some(t)) =
            (r.outcomes[k0 - 1], r.trace.answers[k0 - 1].found(), r.truth.transform)
        {
            pos.push(e);
            let ta = t[1].atan2(t[0]).to_degrees();
            ang.push(angle_error_deg(f.angle_deg, ta));
            scl.push(scale_error(f.scale, t));
        }
    }
    let (pos_med, pos_p95) = (quantile(&mut pos, 0.5), quantile(&mut pos, 0.95));
    let (ang_med, ang_p95) = (quantile(&mut ang, 0.5), quantile(&mut ang, 0.95));
    let (scl_med, scl_p95) = (quantile(&mut scl, 0.5), quantile(&mut scl, 0.95));

    // Time per eye-point, single-threaded, features to decision.
    let timing = timing_pass(&wafer, &localizer, opts.timing_eyes)?;

    // What the eye-points' variation was, as the flag that asks for it and in words.
    let names: Vec<&str> = opts.variation.enabled.iter().map(|k| k.name()).collect();
    let (variation_flag, variation_text) = if opts.variation == VariationConfig::full() {
        (String::new(), "full variation mix".to_string())
    } else if names.is_empty() {
        (" --variation none".to_string(), "no variation".to_string())
    } else {
        (format!(" --variation {}", names.join(",")), format!("only {}", names.join(", ")))
    };
    let mut md = String::new();
    md.push_str(&format!(
        "# waferloc evaluation\n\nCommand: `cargo xtask eval --seed {} --eyes {}{}{}` ({}). Map {} × {} px, {} eye-points ({}, {:.0} % off the map), default {} bases.\n\n",
        opts.seed, opts.eyes, variation_flag, [("--screen", opts.screen), ("--pool", opts.pool)].iter().filter(|(_, v)| *v > 0).map(|(f, v)| format!(" {f} {v}")).collect::<String>(), report::today(), opts.map_size.0, opts.map_size.1, opts.eyes, variation_text, 100.0 * synth.negative_fraction, k0
    ));
    md.push_str(&format!(
        "Map: {features} features, {} bases, {} entries, {} bins; index {:.1} MiB = {:.0} B per map feature (entries {:.1} MiB, bases {:.1} MiB, points {:.1} MiB, bins {:.1} MiB); built in {:.1} s. Main pass {:.1} s on {} threads.\n\n",
        map.index().basis_count(),
        map.index().entry_count(),
        map.index().bin_count(),
        mem.total() as f64 / 1048576.0,
        mem.total() as f64 / features.max(1) as f64,
        mem.entries as f64 / 1048576.0,
        mem.bases as f64 / 1048576.0,
        mem.points as f64 / 1048576.0,
        mem.bins as f64 / 1048576.0,
        build_s,
        pass_s,
        rayon::current_num_threads()
    ));
    md.push_str("## Rates by number of bases (locatable on-map eye-points; off-map apart)\n\n| bases | hit | false alarm (all on-map) | miss | false alarm off the map | false alarms over blank/periodic |\n|---|---|---|---|---|---|\n");
    for b in &by_bases {
        md.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} of {} |\n",
            b.bases,
            rate(b.hits, b.locatable),
            rate(b.false_alarms + b.unlocatable_false_alarms, b.locatable),
            rate(b.misses, b.locatable),
            rate(b.offmap_false_alarms, b.offmap),
            b.unlocatable_false_alarms,
            b.unlocatable
        ));
    }
    md.push_str(&format!(
        "\n## Accuracy of hits ({} bases)\n\n| | median | p95 |\n|---|---|---|\n| position error (px) | {pos_med:.3} | {pos_p95:.3} |\n| angle error (°) | {ang_med:.4} | {ang_p95:.4} |\n| scale error (%) | {:.4} | {:.4} |\n\n",
        k0,
        100.0 * scl_med,
        100.0 * scl_p95
    ));
    md.push_str(&timing_section(&timing));
    let n = records.len().max(1) as f64;
    md.push_str(&format!(
        "Work per eye-point (main pass, mean): {:.0} corners, {:.2} bases voted, {:.0} bins and {:.0} index entries visited, {:.1} verifications.\n\n",
        records.iter().map(|r| r.trace.eye_features as f64).sum::<f64>() / n,
        records.iter().map(|r| r.trace.bases_tried as f64).sum::<f64>() / n,
        records.iter().map(|r| r.trace.stats.bins as f64).sum::<f64>() / n,
        records.iter().map(|r| r.trace.stats.entries as f64).sum::<f64>() / n,
        records.iter().map(|r| r.trace.verifications as f64).sum::<f64>() / n,
    ));
    md.push_str(&class_table(&records, k0 - 1));
    md.push_str(&corners_section(&records, k0 - 1));
    md.push_str(&miss_reasons(&records, k0 - 1, wafer.config().eye_size));
    let (strength_md, strength_bars) = strength_table(&records, k0 - 1);
    md.push_str(&strength_md);
    md.push_str(&predicted_vs_observed(&records, k0 - 1));
    md.push_str(&precision_calibration(&records, k0 - 1));

    let mut summary = serde_json::json!({
        "tasks": records.len(),
        "seed": opts.seed,
        "default_bases": k0,
        "by_bases": by_bases,
        "position_error_px": { "median": pos_med, "p95": pos_p95 },
        "angle_error_deg": { "median": ang_med, "p95": ang_p95 },
        "scale_error": { "median": scl_med, "p95": scl_p95 },
        "seconds_per_eye": { "median": timing.median_ms / 1e3, "p95": timing.p95_ms / 1e3 },
        "index_bytes": mem.total(),
        "index_bytes_per_feature": mem.total() as f64 / features.max(1) as f64,
        "map_features": features,
    });

    if opts.side_eyes > 0 {
        let (side_md, side_json) = side_studies(&wafer, &map, &map_config, opts)?;
        md.push_str(&side_md);
        summary["side_studies"] = side_json;
    }
    fs::write(out_dir.join("report.md"), &md)?;
    fs::write(out_dir.join("summary.json"), serde_json::to_string_pretty(&summary)?)?;
    plot_by_bases(&by_bases).save(out_dir.join("bases.png"))?;
    plot_strength(&strength_bars).save(out_dir.join("strength.png"))?;
    gallery(&wafer, &records, k0 - 1).save(out_dir.join("failures.png"))?;
    println!("{md}");
    eprintln!("wrote {}", out_dir.display());

    if let Some(g) = &opts.gate {
        let fa = main.false_alarms + main.unlocatable_false_alarms + main.offmap_false_alarms;
        let mut problems = Vec::new();
        if main.hit_rate < g.min_hit_rate {
            problems.push(format!("hit rate {:.4} below the floor {:.4}", main.hit_rate, g.min_hit_rate));
        }
        if fa > g.max_false_alarms {
            problems.push(format!("{fa} false alarms, ceiling {}", g.max_false_alarms));
        }
        if main.miss_rate > g.max_miss_rate {
            problems.push(format!("miss rate {:.4} above the ceiling {:.4}", main.miss_rate, g.max_miss_rate));
        }
        if !problems.is_empty() {
            bail!("regression gate failed: {}", problems.join("; "));
        }
        eprintln!("regression gate passed: hit {:.4}, {fa} false alarms, miss {:.4}", main.hit_rate, main.miss_rate);
    }
    Ok(())
}

struct Timing {
    n: usize,
    median_ms: f64,
    p95_ms: f64,
    features_median_ms: f64,
    /// Per answer status (`Localization::status`): eye-points, median and p95 ms.
    by_status: BTreeMap<&'static str, (usize, f64, f64)>,
}

/// The report's section on the timing pass; a run with `--timing-eyes 0` says that it was not
/// timed rather than print medians of nothing.
fn timing_section(timing: &Timing) -> String {
    let mut md = format!("## Time per eye-point, one thread, features to decision ({} eye-points)\n\n", timing.n);
    if timing.n == 0 {
        md.push_str("Not timed in this run (`--timing-eyes 0`).\n\n");
        return md;
    }
    md.push_str(&format!(
        "median {:.2} ms, p95 {:.2} ms; of which corner detection median {:.2} ms.\n\n",
        timing.median_ms, timing.p95_ms, timing.features_median_ms
    ));
    md.push_str("| answer | eye-points | median ms | p95 ms |\n|---|---|---|---|\n");
    for (status, (n, med, p95)) in &timing.by_status {
        md.push_str(&format!("| {status} | {n} | {med:.2} | {p95:.2} |\n"));
    }
    md.push('\n');
    md
}

fn timing_pass(wafer: &Wafer, localizer: &Localizer, n: u64) -> Result<Timing> {
    // Eye-points are rendered first, in parallel; then timed one by one on this thread.
    let imgs: Vec<GrayImage> = (0..n)
        .into_par_iter()
        .map(|i| {
            let e = wafer.eye_point(1_000_000 + i);
            GrayImage::from_u8(e.width, e.height, &e.pixels)
        })
        .collect::<Result<_, _>>()?;
    let mut total = Vec::with_capacity(imgs.len());
    let mut feats = Vec::with_capacity(imgs.len());
    let mut per_status: BTreeMap<&'static str, Vec<f64>> = BTreeMap::new();
    for img in &imgs {
        let t = Instant::now();
        let answer = std::hint::black_box(localizer.localize(img)?);
        let ms = t.elapsed().as_secs_f64() * 1e3;
        total.push(ms);
        per_status.entry(answer.status()).or_default().push(ms);
        let t = Instant::now();
        std::hint::black_box(waferloc_features::detect_corners(img, &localizer.config().detector)?);
        feats.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(Timing {
        n: imgs.len(),
        median_ms: quantile(&mut total, 0.5),
        p95_ms: quantile(&mut total, 0.95),
        features_median_ms: quantile(&mut feats, 0.5),
        by_status: per_status
            .into_iter()
            .map(|(k, mut v)| (k, (v.len(), quantile(&mut v, 0.5), quantile(&mut v, 0.95))))
            .collect(),
    })
}

fn class_table(records: &[Record], k: usize) -> String {
    let mut by: BTreeMap<&'static str, [usize; 4]> = BTreeMap::new();
    for r in records {
        let name = if r.truth.present { r.truth.class.name() } else { "off-map" };
        let e = by.entry(name).or_default();
        match r.outcomes[k].0 {
            Outcome::Hit => e[0] += 1,
            Outcome::FalseAlarm => e[1] += 1,
            Outcome::Miss => e[2] += 1,
            Outcome::CorrectRejection => e[3] += 1,
        }
    }
    let mut s = String::from("## By content class (default bases)\n\nBlank and array (purely periodic) eye-points cannot be located: their target is no false alarm.\n\n| class | eye-points | hit | false alarm | miss / not found | correct rejection |\n|---|---|---|---|---|---|\n");
    for (name, [h, f, m, c]) in by {
        let n = h + f + m + c;
        s.push_str(&format!("| {name} | {n} | {h} | {f} | {m} | {c} |\n"));
    }
    s.push('\n');
    s
}

/// Hit rate of the locatable eye-points by how strong each variation of the mix was: which
/// variations, at which strength, the misses come from (each variation alone is a side study;
/// this is the same variations in combination, as the standard run draws them). Returns the
/// report's section and the bars of `strength.png`.
fn strength_table(records: &[Record], k: usize) -> (String, Vec<StrengthBar>) {
    // (name, ASCII name for the picture, value, cuts between the ranges).
    type Split = (&'static str, &'static str, fn(&AppliedVariation) -> f64, &'static [f64]);
    let off_axis = |v: &AppliedVariation| {
        let r = v.angle_deg.rem_euclid(90.0);
        r.min(90.0 - r)
    };
    let layers_changed = |v: &AppliedVariation| v.process.layer_grey.iter().filter(|g| g.is_some()).count() as f64;
    let splits: [Split; 8] = [
        ("blur σ (eye px)", "blur sigma px", |v| v.blur_sigma_px, &[0.5, 1.0]),
        ("scale (layout px per eye px)", "scale", |v| v.scale, &[0.9, 1.1]),
        ("noise σ (full scale)", "noise sigma", |v| v.noise_sigma, &[0.0133, 0.0217]),
        ("obliterated fraction", "obliterated", |v| v.obliterated_fraction, &[0.1, 0.2]),
        ("gamma", "gamma", |v| v.gamma, &[0.7, 1.4]),
        ("inverted", "inverted", |v| v.inverted as u8 as f64, &[0.5]),
        ("rotation off the axes (°)", "off-axis deg", off_axis, &[2.0, 20.0]),
        ("layers changed", "layers changed", layers_changed, &[0.5]),
    ];
    let locatable: Vec<&Record> = records.iter().filter(|r| r.truth.locatable()).collect();
    let mut s = String::from("## Hits by the strength of each variation in the mix (default bases)\n\nLocatable eye-points split by one variation's strength at a time (the others as drawn; `strength.png` draws it).\n\n| variation | range | hit |\n|---|---|---|\n");
    let mut bars = Vec::new();
    for (group, (name, ascii, value, cuts)) in splits.into_iter().enumerate() {
        for bin in 0..=cuts.len() {
            let lo = if bin == 0 { f64::NEG_INFINITY } else { cuts[bin - 1] };
            let hi = cuts.get(bin).copied().unwrap_or(f64::INFINITY);
            let inside: Vec<&&Record> =
                locatable.iter().filter(|r| (lo..hi).contains(&value(&r.truth.variation))).collect();
            let hits = inside.iter().filter(|r| r.outcomes[k].0 == Outcome::Hit).count();
            let range = |ge: &str, en: &str| match (bin, cuts.len()) {
                (0, _) => format!("< {}", cuts[0]),
                (b, n) if b == n => format!("{ge} {}", cuts[b - 1]),
                (b, _) => format!("{}{en}{}", cuts[b - 1], cuts[b]),
            };
            s.push_str(&format!("| {name} | {} | {} |\n", range("≥", " – "), rate(hits, inside.len())));
            bars.push(StrengthBar { group, label: format!("{ascii} {}", range(">=", "-")), hits, n: inside.len() });
        }
    }
    s.push('\n');
    (s, bars)
}

/// One bar of `strength.png`.
struct StrengthBar {
    /// Which variation (bars of one share a colour).
    group: usize,
    label: String,
    hits: usize,
    n: usize,
}

/// Hit rate per variation strength as horizontal bars with their 95 % intervals.
fn plot_strength(bars: &[StrengthBar]) -> image::RgbImage {
    let (row, x0, x1) = (18i64, 230.0, 620.0);
    let h = 50 + row * bars.len() as i64 + 30;
    let mut img = image::RgbImage::from_pixel(680, h as u32, image::Rgb([20, 20, 28]));
    draw::text(&mut img, 10, 10, "hit rate by variation strength in the full mix", draw::WHITE, 1);
    let px = |r: f64| x0 + (x1 - x0) * r;
    let colours = [draw::GREEN, draw::CYAN, draw::YELLOW];
    for (i, b) in bars.iter().enumerate() {
        let y = 40 + row * i as i64;
        let r = b.hits as f64 / b.n.max(1) as f64;
        let (lo, hi) = wilson(b.hits, b.n);
        let colour = colours[b.group % colours.len()];
        draw::text(&mut img, 10, y + 3, &b.label, draw::WHITE, 1);
        for dy in 2..row - 4 {
            for x in x0 as i64..px(r) as i64 {
                img.put_pixel(x as u32, (y + dy) as u32, colour);
            }
        }
        let yc = (y + row / 2 - 1) as f32;
        imageproc::drawing::draw_line_segment_mut(&mut img, (px(lo) as f32, yc), (px(hi) as f32, yc), draw::WHITE);
        draw::text(&mut img, px(hi) as i64 + 6, y + 3, &format!("{:.0}%", 100.0 * r), draw::WHITE, 1);
    }
    let axis_y = 40 + row * bars.len() as i64 + 6;
    for t in 0..=4 {
        let r = t as f64 / 4.0;
        draw::text(&mut img, px(r) as i64 - 12, axis_y, &format!("{}%", (r * 100.0) as u32), draw::WHITE, 1);
    }
    img
}

/// How well the precision each answer predicts for itself (`Found::center_sd_px`, `scale_sd`)
/// matches the errors of the hits, overall and apart for strong blur ([`BLURRED_PX`]), where
/// corners are biased.
fn precision_calibration(records: &[Record], k: usize) -> String {
    let mut s = String::from("## Predicted precision of the hits vs their errors (default bases)\n\nEach answer predicts the standard deviation of its centre (radially) and of its scale from its inliers' residuals and spread, with the error they share added (`LocalizerConfig::shared_error`). For a Gaussian error, 95 % of centres fall within 1.73 predicted sd and 95 % of scales within 1.96.\n\n| hits | n | centre error / predicted sd: median, p95 | within 1.73 sd | scale error / predicted sd: median, p95 | within 1.96 sd |\n|---|---|---|---|---|---|\n");
    let parts = [
        ("all".to_string(), 0.0..f64::INFINITY),
        (format!("blur σ < {BLURRED_PX} px"), 0.0..BLURRED_PX),
        (format!("blur σ ≥ {BLURRED_PX} px"), BLURRED_PX..f64::INFINITY),
    ];
    for (name, blur) in parts {
        let (mut centre, mut scale) = (Vec::new(), Vec::new());
        for r in records.iter().filter(|r| blur.contains(&r.truth.variation.blur_sigma_px)) {
            let ((Outcome::Hit, Some(err)), Some(f), Some(t)) =
                (r.outcomes[k], r.trace.answers[k].found(), r.truth.transform)
            else {
                continue;
            };
            if let (Some(c_sd), Some(s_sd)) = (f.center_sd_px, f.scale_sd) {
                centre.push(err / c_sd);
                scale.push(scale_error(f.scale, t) / s_sd);
            }
        }
        let share = |v: &[f64], z: f64| 100.0 * v.iter().filter(|&&x| x <= z).count() as f64 / v.len().max(1) as f64;
        let (c_in, s_in) = (share(&centre, 1.73), share(&scale, 1.96));
        s.push_str(&format!(
            "| {name} | {} | {:.2}, {:.2} | {c_in:.1} % | {:.2}, {:.2} | {s_in:.1} % |\n",
            centre.len(),
            quantile(&mut centre, 0.5),
            quantile(&mut centre, 0.95),
            quantile(&mut scale, 0.5),
            quantile(&mut scale, 0.95),
        ));
    }
    s.push('\n');
    s
}

/// One row of [`miss_reasons`]: eye-points, of them with the truth as their best candidate, and
/// per content class (in the order of `ContentClass::ALL`).
type MissRow = (usize, usize, [usize; waferloc_synth::ContentClass::ALL.len()]);

/// Why locatable eye-points were missed: the answer they got, and how many of them had the
/// truth as their best candidate (what a sharper test, rather than better features, would win).
fn miss_reasons(records: &[Record], k: usize, eye_size: (u32, u32)) -> String {
    // Keyed by the answer, bands of inliers by their lowest count (so that they sort by it).
    let classes = &waferloc_synth::ContentClass::ALL;
    let mut by: BTreeMap<(String, usize, String), MissRow> = BTreeMap::new();
    let plain = |label: String| (label.clone(), 0, label);
    for r in records.iter().filter(|r| r.truth.locatable() && r.outcomes[k].0 == Outcome::Miss) {
        let (key, best) = match &r.trace.answers[k] {
            Localization::Ambiguous { candidates } => (plain("ambiguous".to_string()), candidates.first().copied()),
            Localization::NotFound(waferloc::NotFoundReason::NotVerified {
                best_inliers,
                best_false_alarm_log10,
                best_transform,
            }) => {
                let odds = if *best_false_alarm_log10 > -10.0 { "> −10" } else { "≤ −10" };
                let (lo, band) = match *best_inliers {
                    0 => (0, "no candidate verified".to_string()),
                    n @ 1..=29 => (n / 10 * 10, format!("{}–{}", n / 10 * 10, n / 10 * 10 + 9)),
                    30..=49 => (30, "30–49".to_string()),
                    50..=99 => (50, "50–99".to_string()),
                    _ => (100, "100 or more".to_string()),
                };
                let band =
                    if lo == 0 { band } else { format!("best verified {band} inliers, log10 false alarms {odds}") };
                (
                    ("not found: not verified".to_string(), lo, format!("not found: not verified ({band})")),
                    *best_transform,
                )
            }
            Localization::NotFound(waferloc::NotFoundReason::EdgesDisagree { transform, .. }) => {
                (plain("not found: corners and edges disagree (the corners' pose)".to_string()), Some(*transform))
            }
            Localization::NotFound(reason) => {
                let s = serde_json::to_value(reason)
                    .ok()
                    .and_then(|v| v.get("reason").and_then(|x| x.as_str()).map(String::from));
                (plain(format!("not found: {}", s.unwrap_or_default())), None)
            }
            Localization::Found(_) => (plain("found".to_string()), None),
        };
        let at_truth = best.is_some_and(|t| {
            let pose = waferloc::Similarity::from_array(t);
            let found = (pose.apply(eye_centre(eye_size)), pose.angle_deg(), pose.scale());
            score_pose(&r.truth, Some(found), eye_size).0 == Outcome::Hit
        });
        let e = by.entry(key).or_default();
        e.0 += 1;
        e.1 += at_truth as usize;
        if let Some(c) = classes.iter().position(|&c| c == r.truth.class) {
            e.2[c] += 1;
        }
    }
    // A column for each class that has a miss.
    let shown: Vec<usize> = (0..classes.len()).filter(|&c| by.values().any(|e| e.2[c] > 0)).collect();
    let mut s = String::from(
        "## Why locatable eye-points were missed (default bases)\n\nBy the answer given, with how many had the truth as their best candidate, and by content class.\n\n| answer | eye-points | best candidate at the truth |",
    );
    for &c in &shown {
        s.push_str(&format!(" {} |", classes[c].name()));
    }
    s.push_str(&format!("\n|---|---|---|{}\n", "---|".repeat(shown.len())));
    for ((_, _, k), (n, t, per_class)) in by {
        s.push_str(&format!("| {k} | {n} | {t} |"));
        for &c in &shown {
            s.push_str(&format!(" {} |", per_class[c]));
        }
        s.push('\n');
    }
    s.push('\n');
    s
}

fn predicted_vs_observed(records: &[Record], k: usize) -> String {
    let predicted: f64 =
        records.iter().filter_map(|r| r.trace.answers[k].found()).map(|f| 10f64.powf(f.false_alarm_log10)).sum();
    let observed = records.iter().filter(|r| r.outcomes[k].0 == Outcome::FalseAlarm).count();
    let found = records.iter().filter(|r| r.trace.answers[k].found().is_some()).count();
    let (mut hit_nfa, mut fa_nfa, mut hit_rms, mut fa_rms) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for r in records {
        if let Some(f) = r.trace.answers[k].found() {
            if r.outcomes[k].0 == Outcome::Hit {
                hit_nfa.push(f.false_alarm_log10);
                hit_rms.push(f.rms_px);
            } else {
                fa_nfa.push(f.false_alarm_log10);
                fa_rms.push(f.rms_px);
            }
        }
    }
    let q = |v: &mut Vec<f64>| {
        if v.is_empty() {
            return "none".to_string();
        }
        format!(
            "min {:.2}, median {:.2}, p95 {:.2}, max {:.2}",
            quantile(v, 0.0),
            quantile(v, 0.5),
            quantile(v, 0.95),
            quantile(v, 1.0)
        )
    };
    format!(
        "## False alarms: predicted by the test vs observed\n\nSum over the {found} answers found of the expected false alarms the test assigned: {predicted:.3e}; observed false alarms: {observed}.\nlog10 expected false alarms of hits: {}; of false alarms: {}.\nInlier RMS residual (px) of hits: {}; of false alarms: {}.\n\n",
        q(&mut hit_nfa), q(&mut fa_nfa), q(&mut hit_rms), q(&mut fa_rms)
    ) + &format!(
        "Hits whose log10 expected false alarms exceed −40, −50, −60 (what a stricter threshold would cost): {}, {}, {}; false alarms: {}, {}, {}.\n\n",
        hit_nfa.iter().filter(|&&v| v > -40.0).count(),
        hit_nfa.iter().filter(|&&v| v > -50.0).count(),
        hit_nfa.iter().filter(|&&v| v > -60.0).count(),
        fa_nfa.iter().filter(|&&v| v > -40.0).count(),
        fa_nfa.iter().filter(|&&v| v > -50.0).count(),
        fa_nfa.iter().filter(|&&v| v > -60.0).count(),
    ) + &ruled_out_rivals(records, k)
}

/// The answers found only because rival poses were ruled out (`Found::rivals_ruled_out`), and
/// how many of them are right: what settling ambiguity wins and what it risks.
fn ruled_out_rivals(records: &[Record], k: usize) -> String {
    let settled: Vec<&Record> =
        records.iter().filter(|r| r.trace.answers[k].found().is_some_and(|f| f.rivals_ruled_out > 0)).collect();
    let hits = settled.iter().filter(|r| r.outcomes[k].0 == Outcome::Hit).count();
    let rivals: usize = settled.iter().filter_map(|r| r.trace.answers[k].found()).map(|f| f.rivals_ruled_out).sum();
    format!(
        "Answers found with rival poses ruled out (`LocalizerConfig::ambiguity_settle_log10`; else ambiguous): {} ({} rivals), of which {} hits and {} false alarms.\n\n",
        settled.len(),
        rivals,
        hits,
        settled.len() - hits
    )
}

/// Rehashed vs plain bins at the same table size, and each variation alone.
fn side_studies(
    wafer: &Wafer,
    map: &WaferMap,
    map_config: &MapConfig,
    opts: &EvalOptions,
) -> Result<(String, serde_json::Value)> {
    let n = opts.side_eyes;
    let k = opts.localizer_config().max_bases - 1;
    let mut md = String::new();
    let mut json = serde_json::Map::new();
    // Rehashed vs plain: same bin count, same eye-points.
    let plain_cfg = MapConfig { index: map_config.index.plain_counterpart(), ..map_config.clone() };
    let plain =
        WaferMap::from_features(map.width(), map.height(), map.pixel_size_um(), &plain_cfg, map.features().to_vec())?;
    md.push_str(&format!("## Rehashed vs plain bins ({n} eye-points, {} bases)\n\n| binning | bins | hit | false alarm | miss | bins visited per eye | entries visited per eye |\n|---|---|---|---|---|---|---|\n", k + 1));
    for (name, m) in [("rehashed (ρ, θ)", map), ("plain (u, v)", &plain)] {
        let loc = Localizer::new(m, opts.localizer_config())?;
        let recs = run_pass(wafer, &loc, n, name)?;
        let t = tally(&recs, k);
        let bins: u64 = recs.iter().map(|r| r.trace.stats.bins).sum();
        let entries: u64 = recs.iter().map(|r| r.trace.stats.entries).sum();
        md.push_str(&format!(
            "| {name} | {} | {} | {} | {} | {:.0} | {:.0} |\n",
            m.index().bin_count(),
            rate(t.hits, t.locatable),
            rate(t.false_alarms + t.unlocatable_false_alarms, t.locatable),
            rate(t.misses, t.locatable),
            bins as f64 / n as f64,
            entries as f64 / n as f64
        ));
        json.insert(name.to_string(), serde_json::to_value(&t)?);
    }
    md.push_str(&format!("\n## Each variation alone ({n} eye-points each, {} bases)\n\n| variation | hit | false alarm | miss |\n|---|---|---|---|\n", k + 1));
    let loc = Localizer::new(map, opts.localizer_config())?;
    let mut settings = vec![("none".to_string(), VariationConfig::clean())];
    settings.extend(VariationKind::ALL.iter().map(|v| (v.name().to_string(), VariationConfig::only(*v))));
    for (name, v) in settings {
        let w = Wafer::new(SynthConfig { variation: v, ..wafer.config().clone() });
        let recs = run_pass(&w, &loc, n, &name)?;
        let t = tally(&recs, k);
        md.push_str(&format!(
            "| {name} | {} | {} | {} |\n",
            rate(t.hits, t.locatable),
            rate(t.false_alarms + t.unlocatable_false_alarms, t.locatable),
            rate(t.misses, t.locatable)
        ));
        json.insert(format!("variation_{name}"), serde_json::to_value(&t)?);
    }
    md.push('\n');
    Ok((md, serde_json::Value::Object(json)))
}

/// The paper's Fig. 6 redrawn: hit, false-alarm and miss rates against the number of bases.
fn plot_by_bases(by: &[ByBases]) -> image::RgbImage {
    let (w, h) = (640u32, 400u32);
    let mut img = image::RgbImage::from_pixel(w, h, image::Rgb([20, 20, 28]));
    let (x0, y0, x1, y1) = (60.0, 30.0, 600.0, 350.0);
    let n = by.len().max(2) as f64;
    let px = |k: f64| x0 + (x1 - x0) * (k - 1.0) / (n - 1.0);
    let py = |r: f64| y1 - (y1 - y0) * r;
    draw::polygon(&mut img, &[[x0, y0], [x1, y0], [x1, y1], [x0, y1]], image::Rgb([120, 120, 120]));
    for t in 0..=4 {
        let r = t as f64 / 4.0;
        draw::text(&mut img, 8, py(r) as i64 - 4, &format!("{:3}%", (r * 100.0) as u32), draw::WHITE, 1);
    }
    for (k, b) in by.iter().enumerate() {
        draw::text(&mut img, px(k as f64 + 1.0) as i64 - 4, (y1 + 8.0) as i64, &format!("{}", b.bases), draw::WHITE, 1);
    }
    type Series = (&'static str, draw::Colour, fn(&ByBases) -> f64);
    let series: [Series; 3] = [
        ("hit", draw::GREEN, |b| b.hit_rate),
        ("false alarm", draw::RED, |b| b.false_alarm_rate),
        ("miss", draw::YELLOW, |b| b.miss_rate),
    ];
    for (si, (name, colour, f)) in series.iter().enumerate() {
        let pts: Vec<[f64; 2]> = by.iter().enumerate().map(|(k, b)| [px(k as f64 + 1.0), py(f(b))]).collect();
        for p in pts.windows(2) {
            imageproc::drawing::draw_line_segment_mut(
                &mut img,
                (p[0][0] as f32, p[0][1] as f32),
                (p[1][0] as f32, p[1][1] as f32),
                *colour,
            );
        }
        for p in &pts {
            draw::cross(&mut img, *p, 3.0, *colour);
        }
        draw::text(&mut img, 430, 40 + 14 * si as i64, name, *colour, 1);
    }
    draw::text(&mut img, 200, 375, "number of bases (rates over locatable eye-points)", draw::WHITE, 1);
    img
}

/// `failures.png`: every false alarm, then the misses with the most eye corners, at most 32.
/// Each thumbnail is captioned with its id, outcome and class; the answer (for a pose that did
/// not verify, its inliers `n` and log10 expected false alarms `lfa`); and `f` the eye
/// corners, `m` the map's corners in the view, `g` the gamma (`i` when inverted), `b` the blur σ
/// and `o` the share obliterated.
fn gallery(wafer: &Wafer, records: &[Record], k: usize) -> image::RgbImage {
    let mut picks: Vec<&Record> = records.iter().filter(|r| r.outcomes[k].0 == Outcome::FalseAlarm).collect();
    let mut misses: Vec<&Record> =
        records.iter().filter(|r| r.outcomes[k].0 == Outcome::Miss && r.truth.locatable()).collect();
    misses.sort_by_key(|r| std::cmp::Reverse(r.trace.eye_features));
    picks.extend(misses.into_iter().take(24usize.saturating_sub(picks.len()).max(8)));
    picks.truncate(32);
    let thumb = 200u32;
    let cols = 4u32;
    let rows = (picks.len() as u32).div_ceil(cols).max(1);
    let mut img = image::RgbImage::new(cols * (thumb + 8), rows * (thumb + 40));
    for (i, r) in picks.iter().enumerate() {
        let eye = wafer.eye_point(r.truth.id.parse().unwrap_or(0));
        let g = draw::resized(&draw::grey(eye.width, eye.height, &eye.pixels), thumb, thumb);
        let (x, y) = ((i as u32 % cols) * (thumb + 8), (i as u32 / cols) * (thumb + 40) + 28);
        image::imageops::overlay(&mut img, &draw::to_rgb(&g), x as i64, y as i64);
        let kind = match r.outcomes[k].0 {
            Outcome::FalseAlarm => "FALSE ALARM",
            _ => "miss",
        };
        let v = &r.truth.variation;
        draw::text(
            &mut img,
            x as i64,
            y as i64 - 26,
            &format!("{} {} {}", r.truth.id, kind, r.truth.class.name()),
            draw::WHITE,
            1,
        );
        let answer = match &r.trace.answers[k] {
            Localization::Found(f) => format!("at {:.0},{:.0} n{}", f.center[0], f.center[1], f.inliers),
            Localization::NotFound(waferloc::NotFoundReason::NotVerified {
                best_inliers,
                best_false_alarm_log10,
                ..
            }) => format!("not verified n{best_inliers} lfa{best_false_alarm_log10:+.0}"),
            Localization::NotFound(waferloc::NotFoundReason::EdgesDisagree { .. }) => "edges disagree".to_string(),
            Localization::NotFound(reason) => format!("{reason:?}").chars().take(24).collect(),
            Localization::Ambiguous { candidates } => format!("ambiguous x{}", candidates.len()),
        };
        draw::text(&mut img, x as i64, y as i64 - 16, &answer, draw::YELLOW, 1);
        draw::text(
            &mut img,
            x as i64,
            y as i64 - 6,
            &format!(
                "f{} m{} g{:.1}{} b{:.1} o{:.0}%",
                r.trace.eye_features,
                r.map_corners.unwrap_or(0),
                v.gamma,
                if v.inverted { "i" } else { "" },
                v.blur_sigma_px,
                100.0 * v.obliterated_fraction
            ),
            draw::CYAN,
            1,
        );
    }
    img
}

/// Where localization fails, link by link, on `n` locatable eye-points (from the first `2n`):
/// whether the true pose verifies at all (the detector's share), and for those that it does but
/// that were missed, where the chain broke — no true basis chosen, the true basis got no vote,
/// it got votes but not enough to be a candidate, or it was a candidate and verification or the
/// decision lost it. A basis is true when both its corners lie within 1.5 px of map corners
/// under the true pose. Prints the tables; writes nothing.
pub fn diagnose(opts: &EvalOptions, n: u64) -> Result<()> {
    use waferloc::{Similarity, VoteConfig, VoteStats};
    use waferloc_verify::{verify, EyeFeatures, MapPoints};
    let wafer = Wafer::new(SynthConfig {
        seed: opts.seed,
        map_size: opts.map_size,
        variation: opts.variation.clone(),
        ..SynthConfig::default()
    });
    let (map, _) = build_map(&wafer, &MapConfig::default())?;
    let cfg = opts.localizer_config();
    let localizer = Localizer::new(&map, cfg.clone())?;
    let index = map.index();
    let wide = VoteConfig { max_candidates: usize::MAX, min_votes: 1, ..cfg.vote.clone() };
    let rows: Vec<Diagnosis> = (0..n * 2)
        .into_par_iter()
        .filter_map(|i| {
            let eye = wafer.eye_point(i);
            if !eye.truth.locatable() {
                return None;
            }
            let truth = Similarity::from_array(eye.truth.transform?);
            let field = (eye.width, eye.height);
            let img = GrayImage::from_u8(eye.width, eye.height, &eye.pixels).ok()?;
            let outcome = score(&eye.truth, &localizer.localize(&img).ok()?, field).0;
            // The corners localization reads: of the eye-point deconvolved when it is blurred.
            let sharpened = localizer.sharpened(&img);
            let corners = localizer.eye_corners(sharpened.as_ref().unwrap_or(&img)).ok()?;
            let (map_pts, map_dirs) = map.points_near(&truth, field);
            let near_corner = |p: [f64; 2]| map_pts.iter().any(|&m| dist(p, m) <= 1.5);
            let map_features = map.features_near(&truth, field);
            let to_map = |c: &waferloc::Corner| truth.apply([c.x as f64, c.y as f64]);
            let on_map = corners.iter().filter(|c| near_corner(to_map(c))).count();
            // The true pose, verified as if a basis had proposed it exactly.
            let pts: Vec<[f64; 2]> = corners.iter().map(|c| [c.x as f64, c.y as f64]).collect();
            let eye_features =
                EyeFeatures::new(pts, field).ok()?.with_directions(corners.iter().map(|c| c.bisector as f64).collect());
            let side = MapPoints { points: &map_pts, directions: &map_dirs };
            let truth_inliers = verify(&eye_features, side, &truth, &cfg.verify, 1).map_or(0, |h| h.inliers.len());
            let bases = waferloc_hash::select_bases(index, &corners, field, cfg.max_bases, &cfg.vote);
            let mut d = Diagnosis {
                outcome,
                corners: corners.len(),
                on_map,
                truth_inliers,
                bases: bases.len(),
                true_bases: 0,
                voted: 0,
                candidates: 0,
                true_votes: Vec::new(),
                unvoted: Vec::new(),
                blur_sigma_px: eye.truth.variation.blur_sigma_px,
                map_corners: inside_view(&map_pts, &truth, field).unwrap_or(0),
            };
            for &(e1, e2) in &bases {
                let (p1, p2) = (to_map(&corners[e1]), to_map(&corners[e2]));
                if !(near_corner(p1) && near_corner(p2)) {
                    continue;
                }
                d.true_bases += 1;
                let (mut voted, mut candidate) = (false, false);
                for order in waferloc_hash::HashIndex::vote_orders(&corners, (e1, e2)) {
                    let mut votes = Vec::new();
                    index.vote(&corners, order, None, &wide, &mut VoteStats::default(), &mut votes);
                    let (q1, q2) = (to_map(&corners[order.0]), to_map(&corners[order.1]));
                    let rank = votes.iter().position(|v| {
                        index.basis_points(v.basis).is_some_and(|(a, b)| dist(a, q1) <= 1.5 && dist(b, q2) <= 1.5)
                    });
                    if let Some(r) = rank {
                        voted = true;
                        d.true_votes.push((votes[r].votes, votes[0].votes));
                        candidate |= r < cfg.vote.max_candidates
                            && votes[r].votes >= cfg.vote.min_votes
                            && 2 * votes[r].votes >= votes[0].votes;
                    }
                }
                if !voted {
                    let nearest = |e: usize| nearest_feature(&map_features, to_map(&corners[e]), 1.5);
                    if let (Some(m1), Some(m2)) = (nearest(e1), nearest(e2)) {
                        d.unvoted.push(unvoted(index, &cfg.vote, (&corners[e1], &corners[e2]), (m1, m2)));
                    }
                }
                d.voted += voted as usize;
                d.candidates += candidate as usize;
            }
            Some(d)
        })
        .collect::<Vec<_>>()
        .into_iter()
        .take(n as usize)
        .collect();
    print!("{}", diagnosis_report(&rows, &cfg));
    Ok(())
}

/// One eye-point's way through localization (see [`diagnose`]).
struct Diagnosis {
    outcome: Outcome,
    corners: usize,
    /// Corners within 1.5 px of a map corner under the true pose.
    on_map: usize,
    /// Inliers when the true pose is verified (0: it does not verify).
    truth_inliers: usize,
    bases: usize,
    true_bases: usize,
    /// True bases whose map basis got any vote, in either order.
    voted: usize,
    /// True bases that became candidates (as localization prunes them), in either order.
    candidates: usize,
    /// (votes of the true map basis, votes of the best), per order where it got any.
    true_votes: Vec<(u32, u32)>,
    /// Why, for each true basis whose map basis got no vote.
    unvoted: Vec<Unvoted>,
    /// The eye-point's blur, eye px (the largest single loss in the mix).
    blur_sigma_px: f64,
    /// The map's corners in the view ([`map_corners_in_view`]).
    map_corners: usize,
}

/// Why a true basis's map basis got no vote in the diagnosis: the index stores none, or stores
/// it under other keys than the eye pair's, or under the same keys (then the eye's other
/// corners, the voters, landed in none of its bins).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
enum Unvoted {
    NotStored(waferloc_hash::Unstored),
    /// The eye pair's orientation key differs from the map pair's by more than the vote's window.
    OrientationKeyOff,
    /// The eye pair's class ([`waferloc_hash::key::basis_class`]) is not the map pair's.
    ClassDiffers,
    /// Stored, and keyed as the eye pair is.
    VotersMissed,
}

impl Unvoted {
    fn label(self) -> &'static str {
        use waferloc_hash::Unstored;
        match self {
            Unvoted::NotStored(Unstored::NotLCorner) => "not stored: a map corner is not an L-corner",
            Unvoted::NotStored(Unstored::Length) => "not stored: the map pair's length",
            Unvoted::NotStored(Unstored::OrientationKey) => "not stored: the map pair's orientation key",
            Unvoted::OrientationKeyOff => "stored, but the eye's orientation key is off",
            Unvoted::ClassDiffers => "stored, but the eye pair's class differs",
            Unvoted::VotersMissed => "stored and keyed alike: no voter landed",
        }
    }
}

/// Why the map basis between `map` corners got no vote from the true eye basis between `eye`
/// corners (`eye.0` on `map.0`): the first reason that holds, in [`Unvoted`]'s order.
fn unvoted(
    index: &waferloc_hash::HashIndex,
    vote: &waferloc::VoteConfig,
    eye: (&waferloc::Corner, &waferloc::Corner),
    map: ((usize, &waferloc::Corner), (usize, &waferloc::Corner)),
) -> Unvoted {
    use waferloc_hash::key::{wrap_quarter, BasisKeys};
    let ((i1, m1), (i2, m2)) = map;
    // The index keys a basis from its lower-numbered feature; the eye pair in the same order.
    let (m, e) = if i1 < i2 { ((m1, m2), eye) } else { ((m2, m1), (eye.1, eye.0)) };
    let stored = match index.config().stored_keys(m.0, m.1) {
        Ok(keys) => keys,
        Err(why) => return Unvoted::NotStored(why),
    };
    // No frame: a pair of coincident corners, which no stored length admits.
    let Some(seen) = BasisKeys::of(e.0, e.1) else { return Unvoted::NotStored(waferloc_hash::Unstored::Length) };
    if wrap_quarter(seen.phi - stored.phi).abs() > vote.orientation_tolerance_deg.to_radians() {
        Unvoted::OrientationKeyOff
    } else if seen.class != stored.class {
        Unvoted::ClassDiffers
    } else {
        Unvoted::VotersMissed
    }
}

/// The feature of `features` nearest `p` within `reach` px.
fn nearest_feature<'a>(
    features: &[(usize, &'a waferloc::Corner)],
    p: [f64; 2],
    reach: f64,
) -> Option<(usize, &'a waferloc::Corner)> {
    let d = |c: &waferloc::Corner| dist(p, [c.x as f64, c.y as f64]);
    features.iter().filter(|(_, c)| d(c) <= reach).min_by(|a, b| d(a.1).total_cmp(&d(b.1))).copied()
}

/// Eye-points blurred this much or more are reported apart (the diagnosis, the predicted
/// precision), eye px.
const BLURRED_PX: f64 = 1.0;
/// Views are split at these counts of map corners (the diagnosis, the bins of the report's
/// table by corners): sparse below, dense from the second.
const SPARSE_VIEW: usize = 40;
const DENSE_VIEW: usize = 160;

fn diagnosis_report(rows: &[Diagnosis], cfg: &LocalizerConfig) -> String {
    let sum = |f: &dyn Fn(&Diagnosis) -> usize| rows.iter().map(f).sum::<usize>();
    let pct = |a: usize, b: usize| 100.0 * a as f64 / b.max(1) as f64;
    let (corners, on_map) = (sum(&|d| d.corners), sum(&|d| d.on_map));
    let (bases, true_bases) = (sum(&|d| d.bases), sum(&|d| d.true_bases));
    let (voted, candidates) = (sum(&|d| d.voted), sum(&|d| d.candidates));
    let mut s = format!(
        "{} locatable eye-points: {corners} corners, {on_map} on map corners ({:.1} %); {bases} bases, {true_bases} true ({:.1} %), of which {voted} got votes and {candidates} became candidates\n\n",
        rows.len(),
        pct(on_map, corners),
        pct(true_bases, bases),
    );
    let mut votes: Vec<(u32, u32)> = rows.iter().flat_map(|d| d.true_votes.iter().copied()).collect();
    if !votes.is_empty() {
        votes.sort_unstable();
        let mine = votes[votes.len() / 2].0;
        let mut best: Vec<u32> = votes.iter().map(|v| v.1).collect();
        best.sort_unstable();
        s.push_str(&format!(
            "Votes of the true map basis where it got any: median {mine} (best basis of the same vote: median {}).\n\n",
            best[best.len() / 2]
        ));
    }
    let mut why: BTreeMap<Unvoted, usize> = BTreeMap::new();
    for u in rows.iter().flat_map(|d| &d.unvoted) {
        *why.entry(*u).or_default() += 1;
    }
    if !why.is_empty() {
        let all: usize = why.values().sum();
        s.push_str(&format!(
            "True bases whose map basis got no vote, by why ({all}; the map corners are the nearest within 1.5 px):

| why | bases | share |
|---|---|---|
"
        ));
        for (u, k) in &why {
            s.push_str(&format!(
                "| {} | {k} | {:.1} % |
",
                u.label(),
                pct(*k, all)
            ));
        }
        s.push('\n');
    }
    let mut per_eye = vec![0usize; cfg.max_bases + 1];
    for d in rows {
        per_eye[d.bases.min(cfg.max_bases)] += 1;
    }
    let counts: Vec<String> = per_eye.iter().enumerate().map(|(k, n)| format!("{k}: {n}")).collect();
    s.push_str(&format!("Eye-points by the number of bases chosen: {}.\n\n", counts.join(", ")));
    // Blurred views apart: blur σ ≥ 1 px is the largest single loss of the standard mix.
    let blurred = |d: &Diagnosis| d.blur_sigma_px >= BLURRED_PX;
    for (name, part) in [("sharper", false), ("blurred", true)] {
        let split: Vec<&Diagnosis> = rows.iter().filter(|d| blurred(d) == part).collect();
        let n = split.len().max(1) as f64;
        let (c, m) = (split.iter().map(|d| d.corners).sum::<usize>(), split.iter().map(|d| d.on_map).sum::<usize>());
        let inliers = split.iter().map(|d| d.truth_inliers).sum::<usize>() as f64 / n;
        s.push_str(&format!(
            "{name} (blur σ {} {BLURRED_PX} px): {} eye-points, {:.0} corners each, {:.1} % on map corners, {inliers:.1} inliers at the true pose\n\n",
            if part { "≥" } else { "<" },
            split.len(),
            c as f64 / n,
            pct(m, c)
        ));
    }
    let floor = 2 * cfg.verify.min_inliers;
    // Sparse and dense views apart: they fail differently (BENCHMARKS, "Are the missed views
    // repeated on the map, or nearly empty?").
    let density = |d: &Diagnosis| match d.map_corners {
        ..SPARSE_VIEW => 0,
        SPARSE_VIEW..DENSE_VIEW => 1,
        _ => 2,
    };
    let mut by: BTreeMap<&str, [usize; 6]> = BTreeMap::new();
    for d in rows {
        let link = match d.outcome {
            Outcome::Hit => "0. hit",
            Outcome::FalseAlarm => "0. false alarm",
            _ if d.truth_inliers == 0 => "1. missed: the true pose does not verify (the detector's share)",
            _ if d.truth_inliers < floor => "2. missed: the true pose verifies weakly",
            _ if d.true_bases == 0 => "3. missed: no true basis chosen",
            _ if d.voted == 0 => "4. missed: true bases, but their map bases got no vote",
            _ if d.candidates == 0 => "5. missed: votes, but too few to be a candidate",
            _ => "6. missed: a candidate, lost in verification or decision",
        };
        let e = by.entry(link).or_default();
        e[0] += 1;
        e[1 + blurred(d) as usize] += 1;
        e[3 + density(d)] += 1;
    }
    s.push_str(&format!(
        "Where the chain broke (a true pose verifying with ≥ {floor} inliers counts as verifying), by blur and by the map's corners in the view:\n\n| outcome | eye-points | blur σ < {BLURRED_PX} px | blur σ ≥ {BLURRED_PX} px | map corners < {SPARSE_VIEW} | {SPARSE_VIEW}–{} | ≥ {DENSE_VIEW} |\n|---|---|---|---|---|---|---|\n",
        DENSE_VIEW - 1
    ));
    for (link, [n, sharp, blur, sparse, middle, dense]) in by {
        s.push_str(&format!("| {link} | {n} | {sharp} | {blur} | {sparse} | {middle} | {dense} |\n"));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The map's corners in a view, counted through the map's quadtree, are every map feature
    /// that the truth puts inside the field, turned or not; none for a view off the map.
    #[test]
    fn map_corners_in_view_counts_every_feature_under_the_footprint() {
        let wafer = Wafer::new(SynthConfig { map_size: (1024, 768), ..SynthConfig::default() });
        let (map, _) = build_map(&wafer, &MapConfig::default()).expect("a map");
        let size = (256, 256);
        let mut truth = wafer.eye_point(0).truth;
        for t in [[1.0, 0.0, 300.0, 200.0], [0.8, 0.6, 500.0, 150.0], [-0.9, 0.2, 700.0, 500.0]] {
            truth.transform = Some(t);
            let to_eye = waferloc::Similarity::from_array(t).inverse().expect("invertible");
            let inside = |e: [f64; 2]| e[0] >= -0.5 && e[1] >= -0.5 && e[0] <= 255.5 && e[1] <= 255.5;
            let expected = map.features().iter().filter(|c| inside(to_eye.apply([c.x as f64, c.y as f64]))).count();
            assert!(expected > 20, "too few features under {t:?} for a test: {expected}");
            assert_eq!(map_corners_in_view(&map, &truth, size), Some(expected), "{t:?}");
        }
        truth.transform = None;
        assert_eq!(map_corners_in_view(&map, &truth, size), None);
    }

    /// A run without a timing pass says so, and prints no medians of nothing; a timed one gives
    /// its medians and a row per answer.
    #[test]
    fn the_timing_section_says_when_nothing_was_timed() {
        let untimed = Timing {
            n: 0,
            median_ms: f64::NAN,
            p95_ms: f64::NAN,
            features_median_ms: f64::NAN,
            by_status: BTreeMap::new(),
        };
        let md = timing_section(&untimed);
        assert!(md.contains("Not timed") && !md.contains("NaN"), "{md}");
        let timed = Timing {
            n: 2,
            median_ms: 3.25,
            p95_ms: 7.5,
            features_median_ms: 0.75,
            by_status: BTreeMap::from([("found", (2, 3.25, 7.5))]),
        };
        let md = timing_section(&timed);
        assert!(md.contains("median 3.25 ms, p95 7.50 ms") && md.contains("| found | 2 | 3.25 | 7.50 |"), "{md}");
    }
}

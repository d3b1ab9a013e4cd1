//! Project tasks, the matklad way: `cargo xtask <task>` (alias in `.cargo/config.toml`).
//!
//! - `synth`: write a synthetic dataset (BRIEF §4) and its contact sheet;
//! - `features`: corner repeatability and accuracy per variation;
//! - `eval`: the main job — localization rates, errors and times on the synthetic wafer (with
//!   `--negatives`, `--incremental`, `--track`: the studies of false alarms, prior regions and
//!   stage-path tracking);
//! - `scale`: the cost curve over maps of 64 to 10,000 tiles;
//! - `fixtures`: rewrite the small checked-in dataset in `fixtures/` that the CLI tests use.

mod eval;
mod features;
mod fixtures;
mod incremental;
mod negatives;
mod ngc;
mod progress;
mod report;
mod scale;
mod selfsim;
mod synth;

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::{Parser, Subcommand};
use waferloc_synth::SynthConfig;

#[derive(Parser)]
#[command(name = "xtask", about = "waferloc project tasks")]
struct Cli {
    #[command(subcommand)]
    task: Task,
}

/// What the edges may do in an evaluation.
#[derive(clap::Args, Clone, Copy, Debug)]
struct EdgeFlags {
    /// Let the edges decide poses whose corners alone reach log10 expected false alarms at most
    /// this but not the threshold (the localizer's `edge_rescue_log10`; default -8).
    #[arg(long, allow_negative_numbers = true, conflicts_with = "no_edge_rescue")]
    edge_rescue: Option<f64>,
    /// Never let the edges decide (the localizer's `edge_rescue_log10: None`).
    #[arg(long)]
    no_edge_rescue: bool,
    /// Report poses as the corners fit them, not refined on the edges (the localizer's
    /// `edge_refinement: false`).
    #[arg(long)]
    no_edge_refinement: bool,
}

impl EdgeFlags {
    fn options(self) -> eval::EdgeOptions {
        eval::EdgeOptions::new(self.edge_rescue, self.no_edge_rescue, self.no_edge_refinement)
    }
}

// Parsed once per run: the size of the eval variant costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
enum Task {
    /// Write a synthetic dataset: map.png, eyes/NNNNNN.png, truth.jsonl, meta.json, contact-sheet.png.
    Synth {
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        /// Dataset seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Number of eye-points.
        #[arg(long, default_value_t = 1000)]
        eyes: u64,
        /// Map size in px, `W,H`.
        #[arg(long, default_value = "4096,4096", value_parser = parse_size)]
        map_size: (u32, u32),
    },
    /// The main job: localize eye-points on the synthetic wafer and print the hit / false-alarm /
    /// miss table; writes target/eval/ (report.md, summary.json, bases.png, failures.png).
    Eval {
        /// Dataset seed (tune on 1; report 2 and 3 too).
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Eye-points in the main pass (default 10,000; with --baseline ngc, 300 per case).
        #[arg(long)]
        eyes: Option<u64>,
        /// Map size in px, `W,H`.
        #[arg(long, default_value = "4096,4096", value_parser = parse_size)]
        map_size: (u32, u32),
        /// Eye-points of each side study (plain bins, each variation alone); 0 skips them. 400 keeps
        /// the whole standard run within 5 minutes on this 2-core machine.
        #[arg(long, default_value_t = 400)]
        side_eyes: u64,
        /// Eye-points timed one by one on one thread (default 500; with --baseline ngc, the NGC
        /// calls timed, 30 per case, waferloc being timed on all of a case's eye-points; with
        /// --incremental, 100; with --track, 100 timed absolutely beside the scan).
        #[arg(long)]
        timing_eyes: Option<u64>,
        /// The CI regression run: 1,000 eye-points, no side studies, and fail outside the gates
        /// (the standard mix, or with `--variation none` the views without variation).
        #[arg(long)]
        quick: bool,
        /// Variation of the eye-points: `full` (the standard mix), `none`, or one kind alone
        /// (rotation, scale, process, obliteration, gamma, inversion, blur, noise).
        #[arg(long, default_value = "full", value_parser = parse_variation)]
        variation: waferloc_synth::VariationConfig,
        /// Instead of the evaluation, trace where localization fails on N locatable eye-points.
        #[arg(long)]
        diagnose: Option<u64>,
        /// Instead of the evaluation, ask the clean map which of the locatable eye-points among the
        /// first N it repeats within 256 px (so that no method could tell where they are), and
        /// how waferloc answers each kind; writes target/eval/self-similarity.md.
        #[arg(long)]
        self_similar: Option<u64>,
        /// Instead of the evaluation, localize N eye-points that must never be found (off-map,
        /// noise, flat and blank fields, heavy obliteration) and count the false alarms.
        #[arg(long)]
        negatives: Option<u64>,
        /// Instead of the evaluation, localize N on-map eye-points absolutely and inside prior
        /// regions 1 to 16 fields wide (and one excluding the truth): rates, entries visited, times.
        #[arg(long)]
        incremental: Option<u64>,
        /// Instead of the evaluation, track a serpentine scan of N fields, each answer seeding the
        /// next eye-point's region, absolute search after a miss.
        #[arg(long)]
        track: Option<u64>,
        /// Instead of the evaluation, compare waferloc with a baseline on the same map and
        /// eye-points: `ngc` (zero-mean normalized grey correlation by FFT, translation only).
        #[arg(long, value_parser = ["ngc"])]
        baseline: Option<String>,
        /// Screen this many candidates per vote by projection and verify the best few (the
        /// localizer's `screened_candidates`; 0, the default, verifies in vote order).
        #[arg(long, default_value_t = 0)]
        screen: usize,
        /// After each basis, verify this many of the poses that several bases' candidates agree
        /// on (the localizer's `pooled_verifications`; 0, the default, verifies none).
        #[arg(long, default_value_t = 0)]
        pool: usize,
        #[command(flatten)]
        edges: EdgeFlags,
        /// With --incremental or --track: read the map from this file (built from the same seed
        /// and --map-size), or build it and write it there when the file does not exist yet.
        #[arg(long)]
        map_file: Option<PathBuf>,
    },
    /// How cost grows with the map: maps of 64, 1,000 and 10,000 eye-point-sized tiles (build,
    /// memory, file, load, query time, hits); writes the table into docs/BENCHMARKS.md and
    /// docs/img/scale.png.
    Scale {
        /// Dataset seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Eye-points timed per map.
        #[arg(long, default_value_t = 1000)]
        eyes: u64,
        /// Only the maps of at most this many tiles.
        #[arg(long, default_value_t = 10_000)]
        max_tiles: u32,
        /// Keep the map files in target/scale/ (map-<tiles>.wlm) instead of deleting them.
        #[arg(long)]
        keep: bool,
    },
    /// Rewrite fixtures/: a 1024 × 768 map, 8 eye-points with truth, and the map as 4 tiles with a manifest.
    Fixtures,
    /// Measure corner repeatability and accuracy per variation; writes the table into docs/BENCHMARKS.md.
    Features {
        /// Dataset seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Eye-points per variation (at least 1: the table is written into docs/BENCHMARKS.md).
        #[arg(long, default_value_t = 300, value_parser = clap::value_parser!(u64).range(1..))]
        eyes: u64,
        /// Instead of the table, draw eye-point N with its corners into target/corners.png.
        #[arg(long)]
        picture: Option<u64>,
    },
}

fn parse_variation(s: &str) -> Result<waferloc_synth::VariationConfig, String> {
    use waferloc_synth::{VariationConfig, VariationKind};
    match s {
        "full" => Ok(VariationConfig::full()),
        "none" => Ok(VariationConfig::clean()),
        _ => VariationKind::ALL
            .iter()
            .find(|k| k.name() == s)
            .map(|k| VariationConfig::only(*k))
            .ok_or_else(|| format!("unknown variation {s:?}: full, none, or one of rotation, scale, process, obliteration, gamma, inversion, blur, noise")),
    }
}

fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s.split_once(',').ok_or("expected W,H")?;
    let w: u32 = w.trim().parse().map_err(|e| format!("width: {e}"))?;
    let h: u32 = h.trim().parse().map_err(|e| format!("height: {e}"))?;
    if w < 300 || h < 300 || w > 65536 || h > 65536 {
        return Err(format!("map size {w}x{h} out of range (300..=65536 a side; an eye-point is 256 px)"));
    }
    Ok((w, h))
}

/// The `--quick` gate's hit-rate floor: a little below the measured figure (docs/BENCHMARKS.md).
const GATE_MIN_HIT: f64 = 0.69;
/// The `--quick` gate's miss-rate ceiling.
const GATE_MAX_MISS: f64 = 0.31;
/// The same for `--quick --variation none`: the easiest views, where look-alikes match
/// exactly and a false alarm is confident; none is allowed.
const CLEAN_GATE_MIN_HIT: f64 = 0.88;
const CLEAN_GATE_MAX_MISS: f64 = 0.12;

/// The `--quick` run's gate for `variation`: the standard mix or no variation; other mixes have
/// no measured floor.
fn quick_gate(variation: &waferloc_synth::VariationConfig) -> Result<eval::Gate> {
    use waferloc_synth::VariationConfig;
    if *variation == VariationConfig::full() {
        Ok(eval::Gate { min_hit_rate: GATE_MIN_HIT, max_false_alarms: 2, max_miss_rate: GATE_MAX_MISS })
    } else if *variation == VariationConfig::clean() {
        Ok(eval::Gate { min_hit_rate: CLEAN_GATE_MIN_HIT, max_false_alarms: 0, max_miss_rate: CLEAN_GATE_MAX_MISS })
    } else {
        bail!("--quick gates the full mix and --variation none only (other mixes have no measured floor)")
    }
}

/// The workspace root (xtask lives one level below it).
fn project_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).parent().map(PathBuf::from).unwrap_or_default()
}

fn main() -> Result<()> {
    match Cli::parse().task {
        Task::Synth { out, seed, eyes, map_size } => {
            if eyes == 0 {
                bail!("--eyes must be at least 1");
            }
            synth::write_dataset(&out, SynthConfig { seed, map_size, ..SynthConfig::default() }, eyes, true)
        }
        Task::Eval { seed, map_size, self_similar: Some(n), variation, .. } => {
            selfsim::run(&project_root(), seed, map_size, n, variation)
        }
        Task::Eval { seed, map_size, negatives: Some(n), edges, .. } => {
            negatives::run(&project_root(), seed, n, map_size, edges.options())
        }
        Task::Eval { seed, map_size, incremental: Some(n), map_file, timing_eyes, .. } => incremental::incremental(
            &project_root(),
            seed,
            map_size,
            map_file.as_deref(),
            n,
            timing_eyes.unwrap_or(100),
        ),
        Task::Eval { seed, map_size, track: Some(n), map_file, timing_eyes, .. } => {
            incremental::track(&project_root(), seed, map_size, map_file.as_deref(), n, timing_eyes.unwrap_or(100))
        }
        Task::Eval { seed, map_size, baseline: Some(_), eyes, timing_eyes, .. } => {
            ngc::run(&project_root(), seed, map_size, eyes.unwrap_or(300), timing_eyes.unwrap_or(30))
        }
        Task::Eval { map_file: Some(_), .. } => bail!("--map-file goes with --incremental or --track"),
        Task::Eval { seed, map_size, diagnose: Some(n), variation, screen, pool, edges, .. } => eval::diagnose(
            &eval::EvalOptions {
                seed,
                eyes: 0,
                map_size,
                side_eyes: 0,
                timing_eyes: 0,
                gate: None,
                variation,
                screen,
                pool,
                edges: edges.options(),
            },
            n,
        ),
        Task::Eval {
            seed,
            eyes,
            map_size,
            side_eyes,
            timing_eyes,
            quick,
            diagnose: None,
            negatives: None,
            self_similar: None,
            variation,
            screen,
            pool,
            edges,
            ..
        } => {
            let edges = edges.options();
            let opts = if quick {
                eval::EvalOptions {
                    seed,
                    eyes: 1000,
                    map_size,
                    side_eyes: 0,
                    timing_eyes: 200,
                    gate: Some(quick_gate(&variation)?),
                    variation,
                    screen,
                    pool,
                    edges,
                }
            } else {
                eval::EvalOptions {
                    seed,
                    eyes: eyes.unwrap_or(10_000),
                    map_size,
                    side_eyes,
                    timing_eyes: timing_eyes.unwrap_or(500),
                    gate: None,
                    variation,
                    screen,
                    pool,
                    edges,
                }
            };
            eval::run(&project_root(), &opts)
        }
        Task::Features { seed, picture: Some(index), .. } => features::picture(
            &project_root().join("target/corners.png"),
            seed,
            index,
            waferloc_synth::VariationConfig::clean(),
        ),
        Task::Features { seed, eyes, picture: None } => features::run(&project_root(), seed, eyes),
        Task::Fixtures => fixtures::write(&project_root()),
        Task::Scale { seed, eyes, max_tiles, keep } => {
            let grids: Vec<(u32, u32)> = scale::GRIDS.iter().copied().filter(|(x, y)| x * y <= max_tiles).collect();
            scale::run(&project_root(), seed, &grids, eyes, keep)
        }
    }
}

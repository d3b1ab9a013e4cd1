//! `waferloc`, the command-line tool: build a wafer map from an image or a tile manifest, locate
//! eye-points on it (in batches, or as a server on stdin/stdout), describe a map file, show an
//! image's corner features, and draw pictures of the answers.
//!
//! Exit status: 0 when the command ran (for `locate` and `serve`, whatever each eye-point's
//! answer, including `error` for an unreadable eye-point or a bad request); 2, with a message
//! naming the file and the problem, when the map or the arguments are bad.

mod answer;
mod overlay;
mod serve;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use waferloc::{
    read_image, DetectorConfig, Localizer, LocalizerConfig, MapConfig, MapSource, Prior, Region, TileConfig,
    TileManifest, WaferMap, Window,
};

use crate::answer::Answerer;

#[derive(Parser)]
#[command(name = "waferloc", version, about = "Self-localization of eye-point images on wafer maps")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// The priors and search settings `locate` and `serve` share.
#[derive(clap::Args, Clone)]
struct SearchArgs {
    /// Bases tried per eye-point (1–64).
    #[arg(long, default_value_t = 8)]
    bases: usize,
    /// Expected region of the eye-point's centre, map px: `X0,Y0,X1,Y1`.
    #[arg(long, value_parser = parse_region, allow_hyphen_values = true)]
    region: Option<Region>,
    /// Expected rotation, degrees: `A±D` (or `A+-D`), e.g. `0±5`.
    #[arg(long, value_parser = parse_window, allow_hyphen_values = true)]
    angle_deg: Option<Window>,
    /// Expected scale, map px per eye px: `S±D` (or `S+-D`), e.g. `1±0.05`.
    #[arg(long, value_parser = parse_window)]
    scale: Option<Window>,
    /// Screen this many candidates per vote by projection and verify the best few: more hits
    /// for more time (0, the default: verify in vote order; 48 is a good start).
    #[arg(long, default_value_t = 0)]
    screen: usize,
    /// Read eye-points as they are: by default one whose edges are blurred by 0.9 px or more is
    /// first sharpened by its own blur (more hits out of focus).
    #[arg(long)]
    no_sharpen: bool,
}

impl SearchArgs {
    fn prior(&self) -> Prior {
        Prior { region: self.region, angle_deg: self.angle_deg, scale: self.scale }
    }

    fn config(&self) -> LocalizerConfig {
        let defaults = LocalizerConfig::default();
        LocalizerConfig {
            max_bases: self.bases,
            screened_candidates: self.screen,
            eye_sharpening: if self.no_sharpen { None } else { defaults.eye_sharpening },
            ..defaults
        }
    }
}

#[derive(Subcommand)]
enum Command {
    /// Build a map file from one stitched map image or from a tile manifest.
    ///
    /// Examples:
    ///   waferloc build map.png -o map.wlm --pixel-size-um 0.5
    ///   waferloc build --tiles scan/tiles.json -o map.wlm
    ///
    /// The manifest: {"pixel_size_um": 0.5, "tiles": [{"file": "t000.png", "x": 0, "y": 0}, ...]},
    /// each tile's top-left pixel centre in map px (stage positions, good to a few px), paths
    /// relative to the manifest. Overlapping tiles are registered to each other first.
    #[command(verbatim_doc_comment)]
    Build {
        /// The map image (PNG, TIFF 8/16-bit, JPEG, BMP; colour is converted to grey).
        #[arg(required_unless_present = "tiles", conflicts_with = "tiles")]
        image: Option<PathBuf>,
        /// A tile manifest (JSON) instead of one image.
        #[arg(long)]
        tiles: Option<PathBuf>,
        /// The map file to write.
        #[arg(short, long)]
        output: PathBuf,
        /// Size of a map pixel on the wafer, µm (for one image; a manifest carries its own).
        #[arg(long, default_value_t = 1.0, allow_hyphen_values = true)]
        pixel_size_um: f64,
        /// How far a tile's stage position may be off, px: the registration searches this far.
        #[arg(long, default_value_t = 8)]
        stage_error_px: u32,
    },
    /// Locate eye-points on a map: one answer per eye-point, in input order.
    ///
    /// Examples:
    ///   waferloc locate map.wlm eye1.png eye2.png --json
    ///   waferloc locate map.wlm eyes/*.png --region 1000,1000,1600,1600 --angle-deg 0±3
    ///   waferloc locate map.wlm eye.png --overlay pictures/
    ///
    /// JSON lines carry file, found, status (found | not_found | ambiguous | error), transform
    /// [a,b,tx,ty] (eye px → map px), center, center_um, angle_deg, scale, inliers, rms_px
    /// (eye px), center_sd_px and scale_sd (predicted precision), confidence, seconds; ambiguous
    /// answers add candidates, errors add error.
    #[command(verbatim_doc_comment)]
    Locate {
        /// The map file.
        map: PathBuf,
        /// Eye-point images.
        #[arg(required = true)]
        eyes: Vec<PathBuf>,
        #[command(flatten)]
        search: SearchArgs,
        /// One JSON object per line instead of a table.
        #[arg(long)]
        json: bool,
        /// Write a picture of each answer into this folder (`<eye name>.png`).
        #[arg(long)]
        overlay: Option<PathBuf>,
        /// The map's image for the pictures, when the map file's own source has moved.
        #[arg(long, requires = "overlay")]
        map_image: Option<PathBuf>,
    },
    /// Keep a map loaded and answer requests, one JSON object per line on stdin, with one JSON
    /// answer per line on stdout (the fields of `locate --json`).
    ///
    /// A request: {"eye": "path.png", "id": any, "region": [x0,y0,x1,y1], "angle_deg": "0±5",
    /// "scale": "1±0.05"}; all but "eye" optional; priors may also be given as [center, tolerance].
    /// A bad request gets an "error" answer and the server goes on; it stops at end of input.
    ///
    /// Example: printf '{"eye": "eye1.png"}\n' | waferloc serve map.wlm
    #[command(verbatim_doc_comment)]
    Serve {
        /// The map file.
        map: PathBuf,
        /// Default priors and bases for requests that give none.
        #[command(flatten)]
        search: SearchArgs,
    },
    /// Describe a map file: size, pixel size, features, index, build parameters, format version.
    ///
    /// Example: waferloc info map.wlm
    Info {
        /// The map file.
        map: PathBuf,
    },
    /// Detect the corner features of an image.
    ///
    /// Example: waferloc corners eye.png --json
    Corners {
        /// The image.
        image: PathBuf,
        /// One JSON object per corner instead of a table.
        #[arg(long)]
        json: bool,
    },
}

fn parse_region(s: &str) -> Result<Region, String> {
    let v: Vec<f64> =
        s.split(',').map(|t| t.trim().parse::<f64>()).collect::<Result<_, _>>().map_err(|e| format!("{e}"))?;
    if v.len() != 4 || v.iter().any(|x| !x.is_finite()) {
        return Err("expected four finite numbers X0,Y0,X1,Y1".into());
    }
    if v[0] > v[2] || v[1] > v[3] {
        return Err("expected X0 ≤ X1 and Y0 ≤ Y1".into());
    }
    Ok(Region::new(v[0], v[1], v[2], v[3]))
}

/// `C±D`, `C+-D` (or `C` alone, tolerance 0).
fn parse_window(s: &str) -> Result<Window, String> {
    let (c, d) = s.split_once('±').or_else(|| s.split_once("+-")).unwrap_or((s, "0"));
    let num = |t: &str| t.trim().parse::<f64>().map_err(|e| format!("{t:?}: {e}"));
    let w = Window::new(num(c)?, num(d)?);
    if !(w.center.is_finite() && w.tolerance.is_finite() && w.tolerance >= 0.0) {
        return Err("expected a finite value and a non-negative tolerance, e.g. 0±5".into());
    }
    Ok(w)
}

/// A progress bar on stderr, drawn only when stderr is a terminal.
fn progress_bar(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    if let Ok(style) = ProgressStyle::with_template("{prefix} [{bar:40}] {pos}/{len} ({eta})") {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_prefix(what.to_string());
    bar
}

fn main() -> std::process::ExitCode {
    match run(Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        // Whoever read the answers stopped (`waferloc info map.wlm | head -1`): nothing is wrong.
        Err(e) if is_broken_pipe(&e) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("waferloc: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}

/// Whether `e` comes from writing to a pipe whose reader has gone.
fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| c.downcast_ref::<std::io::Error>().is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe))
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Build { image, tiles, output, pixel_size_um, stage_error_px } => match (image, tiles) {
            (Some(image), None) => build_from_image(&image, &output, pixel_size_um),
            (None, Some(tiles)) => build_from_tiles(&tiles, &output, stage_error_px),
            _ => bail!("give either a map image or --tiles TILES.json"),
        },
        Command::Locate { map, eyes, search, json, overlay, map_image } => {
            let wafer = WaferMap::load(&map)?;
            let config = search.config();
            let localizer = Localizer::new(&wafer, config).context("bad --bases")?;
            let prior = search.prior();
            prior.validate().context("bad prior")?;
            let source = map_image.map(|path| MapSource::Image { path }).or_else(|| wafer.source().cloned());
            let pictures = match overlay {
                Some(dir) => Some(overlay::Pictures::new(dir, source, &wafer)?),
                None => None,
            };
            let mut answerer = Answerer::new(&localizer, pictures);
            let mut out = std::io::stdout().lock();
            if !json {
                writeln!(out, "{}", answer::TABLE_HEADER)?;
            }
            let bar = progress_bar(eyes.len() as u64, "locating");
            if eyes.len() < 20 {
                bar.finish_and_clear();
            }
            for eye in &eyes {
                let value = answerer.answer(eye, &prior);
                if json {
                    writeln!(out, "{value}")?;
                } else {
                    writeln!(out, "{}", answer::table_row(&value))?;
                }
                bar.inc(1);
            }
            bar.finish_and_clear();
            Ok(())
        }
        Command::Serve { map, search } => {
            let wafer = WaferMap::load(&map)?;
            serve::run(&wafer, &search)
        }
        Command::Info { map } => info(&map),
        Command::Corners { image, json } => {
            let img = read_image(&image)?;
            let corners = waferloc::detect_corners(&img, &DetectorConfig::default())?;
            let mut out = std::io::stdout().lock();
            if json {
                for c in &corners {
                    writeln!(out, "{}", serde_json::to_string(c)?)?;
                }
            } else {
                writeln!(out, "{} corners in {} ({}x{})", corners.len(), image.display(), img.width(), img.height())?;
                writeln!(out, "{:>9} {:>9} {:>9} {:>8}", "x", "y", "strength", "angle°")?;
                for c in &corners {
                    writeln!(out, "{:9.3} {:9.3} {:9.3} {:8.2}", c.x, c.y, c.strength, c.orientation.to_degrees())?;
                }
            }
            Ok(())
        }
    }
}

fn build_from_image(image: &Path, output: &Path, pixel_size_um: f64) -> Result<()> {
    if !(pixel_size_um.is_finite() && pixel_size_um > 0.0) {
        bail!("--pixel-size-um must be a positive number, got {pixel_size_um}");
    }
    let t = Instant::now();
    let img = read_image(image)?;
    let bar = progress_bar(1, "detecting");
    let map = WaferMap::from_image_with_progress(&img, pixel_size_um, &MapConfig::default(), &mut |done, all| {
        bar.set_length(all as u64);
        bar.set_position(done as u64);
    })
    .with_context(|| format!("cannot build a map from {}", image.display()))?;
    bar.finish_and_clear();
    let path = std::fs::canonicalize(image).unwrap_or_else(|_| image.to_path_buf());
    let map = map.with_source(MapSource::Image { path });
    map.save(output)?;
    eprintln!(
        "{}: {} × {} px, {} features, {} index entries; wrote {} in {:.1} s",
        image.display(),
        map.width(),
        map.height(),
        map.features().len(),
        map.index().entry_count(),
        output.display(),
        t.elapsed().as_secs_f64()
    );
    Ok(())
}

fn build_from_tiles(manifest_path: &Path, output: &Path, stage_error_px: u32) -> Result<()> {
    let t = Instant::now();
    let manifest = TileManifest::read(manifest_path)?;
    let base = manifest_path.parent().unwrap_or(Path::new("."));
    let base = std::fs::canonicalize(base).unwrap_or_else(|_| base.to_path_buf());
    let tile_config = TileConfig { max_stage_error_px: stage_error_px, ..TileConfig::default() };
    let bar = progress_bar(manifest.tiles.len() as u64, "reading tiles");
    let (map, report) = WaferMap::from_tiles(&manifest, &base, &MapConfig::default(), &tile_config, &mut |done, _| {
        bar.set_position(done as u64)
    })
    .with_context(|| format!("cannot build a map from {}", manifest_path.display()))?;
    bar.finish_and_clear();
    map.save(output)?;
    let (median, max) = report.residual_summary();
    let largest = report.corrections.iter().map(|c| c[0].hypot(c[1])).fold(0.0, f64::max);
    eprintln!(
        "{}: {} tiles; {} overlapping pairs registered ({} blank, skipped); pair residuals median {:.3} px, \
         max {:.3} px; largest stage correction {:.2} px",
        manifest_path.display(),
        report.tiles.len(),
        report.registered_pairs,
        report.blank_pairs,
        median,
        max,
        largest
    );
    eprintln!(
        "map {} × {} px, tiles cover {:.1} % of it; {} features ({} duplicates of the overlaps merged), {} index \
         entries; wrote {} in {:.1} s",
        map.width(),
        map.height(),
        100.0 * report.covered_px2 / report.map_px2,
        map.features().len(),
        report.duplicates_dropped,
        map.index().entry_count(),
        output.display(),
        t.elapsed().as_secs_f64()
    );
    Ok(())
}

fn info(path: &Path) -> Result<()> {
    let t = Instant::now();
    let m = WaferMap::load(path)?;
    let load = t.elapsed().as_secs_f64();
    let mem = m.index().memory_bytes();
    let file_bytes = std::fs::metadata(path).map(|md| md.len()).unwrap_or(0);
    let mut out = std::io::stdout().lock();
    writeln!(
        out,
        "map file        {} ({:.1} MiB, loaded in {:.2} s)",
        path.display(),
        file_bytes as f64 / 1048576.0,
        load
    )?;
    writeln!(out, "format version  {}", waferloc::FORMAT_VERSION)?;
    writeln!(out, "size            {} × {} px, {} µm per px", m.width(), m.height(), m.pixel_size_um())?;
    writeln!(out, "features        {}", m.features().len())?;
    writeln!(out, "bases           {}", m.index().basis_count())?;
    writeln!(out, "index entries   {} in {} bins", m.index().entry_count(), m.index().bin_count())?;
    writeln!(out, "index bytes     {} ({:.1} MiB)", mem.total(), mem.total() as f64 / 1048576.0)?;
    match m.edges() {
        Some(e) => writeln!(
            out,
            "edge raster     {:.1} MiB, edges in {:.1} % of its 2-px cells",
            e.bytes() as f64 / 1048576.0,
            100.0 * e.edge_fraction()
        )?,
        None => writeln!(out, "edge raster     none (built from corners: corner evidence only)")?,
    }
    match m.source() {
        Some(MapSource::Image { path }) => {
            writeln!(out, "models          1 stitched image")?;
            writeln!(out, "source          image {}", path.display())?;
        }
        Some(MapSource::Tiles { tiles }) => {
            writeln!(out, "models          {} tiles", tiles.len())?;
            let first = tiles.first().map_or(String::new(), |t| format!(", first {}", t.file.display()));
            writeln!(out, "source          {} tiles{first}", tiles.len())?;
        }
        None => writeln!(out, "source          unknown (no pictures without --map-image)")?,
    }
    writeln!(out, "build config    {}", serde_json::to_string(m.config())?)?;
    Ok(())
}

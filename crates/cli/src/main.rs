//! `waferloc`, the command-line tool: build a wafer map from an image, locate eye-points on it,
//! describe a map file, and show an image's corner features.
//!
//! Exit status: 0 when the command ran (for `locate`, whatever each eye-point's answer, including
//! `error` for an unreadable eye-point in a batch); non-zero, with a message naming the file and
//! the problem, when the map or the arguments are bad.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use serde_json::json;
use waferloc::{DetectorConfig, GrayImage, Localization, Localizer, LocalizerConfig, MapConfig, Region, WaferMap};

#[derive(Parser)]
#[command(name = "waferloc", version, about = "Self-localization of eye-point images on wafer maps")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Build a map file from one stitched map image.
    ///
    /// Example: `waferloc build map.png -o map.wlm --pixel-size-um 0.5`
    Build {
        /// The map image (PNG, TIFF 8/16-bit, JPEG, BMP; colour is converted to grey).
        image: PathBuf,
        /// The map file to write.
        #[arg(short, long)]
        output: PathBuf,
        /// Size of a map pixel on the wafer, µm.
        #[arg(long, default_value_t = 1.0)]
        pixel_size_um: f64,
    },
    /// Locate eye-points on a map: one answer per eye-point, in input order.
    ///
    /// Example: `waferloc locate map.wlm eye1.png eye2.png --json`
    Locate {
        /// The map file.
        map: PathBuf,
        /// Eye-point images.
        #[arg(required = true)]
        eyes: Vec<PathBuf>,
        /// Bases tried per eye-point (1–64).
        #[arg(long, default_value_t = 8)]
        bases: usize,
        /// Expected region of the eye-point's centre, map px: `X0,Y0,X1,Y1`.
        #[arg(long, value_parser = parse_region)]
        region: Option<Region>,
        /// One JSON object per line instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Describe a map file: size, pixel size, features, index, format version.
    ///
    /// Example: `waferloc info map.wlm`
    Info {
        /// The map file.
        map: PathBuf,
    },
    /// Detect the corner features of an image.
    ///
    /// Example: `waferloc corners eye.png --json`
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
    Ok(Region::new(v[0], v[1], v[2], v[3]))
}

/// Reads any supported image as grey at full precision, with no decode-size limit.
fn load_image(path: &Path) -> Result<GrayImage> {
    let mut reader = image::ImageReader::open(path)
        .with_context(|| format!("cannot open {}", path.display()))?
        .with_guessed_format()
        .with_context(|| format!("cannot read {}", path.display()))?;
    reader.no_limits();
    let img = reader.decode().with_context(|| format!("cannot decode {}", path.display()))?;
    let grey = img.to_luma16();
    let (w, h) = grey.dimensions();
    GrayImage::from_u16(w, h, grey.as_raw()).with_context(|| format!("bad image {}", path.display()))
}

fn answer_json(file: &Path, answer: &Localization, seconds: f64, pixel_size_um: f64) -> serde_json::Value {
    let mut v = json!({
        "file": file.display().to_string(),
        "found": answer.found().is_some(),
        "status": answer.status(),
        "transform": null, "center": null, "angle_deg": null, "scale": null,
        "inliers": 0, "rms_px": null, "seconds": seconds,
    });
    match answer {
        Localization::Found(f) => {
            v["transform"] = json!(f.transform);
            v["center"] = json!(f.center);
            v["center_um"] = json!([f.center[0] * pixel_size_um, f.center[1] * pixel_size_um]);
            v["angle_deg"] = json!(f.angle_deg);
            v["scale"] = json!(f.scale);
            v["inliers"] = json!(f.inliers);
            v["rms_px"] = json!(f.rms_px);
            v["confidence"] = json!(f.confidence);
            v["false_alarm_log10"] = json!(f.false_alarm_log10);
        }
        Localization::Ambiguous { candidates } => v["candidates"] = json!(candidates),
        Localization::NotFound(reason) => v["reason"] = serde_json::to_value(reason).unwrap_or(serde_json::Value::Null),
    }
    v
}

/// The answer line of an eye-point that could not be read or localized: the batch goes on.
fn error_json(file: &Path, message: &str, seconds: f64) -> serde_json::Value {
    json!({
        "file": file.display().to_string(), "found": false, "status": "error", "error": message,
        "transform": null, "center": null, "angle_deg": null, "scale": null,
        "inliers": 0, "rms_px": null, "seconds": seconds,
    })
}

fn main() -> std::process::ExitCode {
    match run(Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("waferloc: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Build { image, output, pixel_size_um } => {
            if !(pixel_size_um.is_finite() && pixel_size_um > 0.0) {
                bail!("--pixel-size-um must be a positive number, got {pixel_size_um}");
            }
            let t = Instant::now();
            let img = load_image(&image)?;
            let map = WaferMap::from_image(&img, pixel_size_um, &MapConfig::default())
                .with_context(|| format!("cannot build a map from {}", image.display()))?;
            map.save(&output)?;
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
        Command::Locate { map, eyes, bases, region, json } => {
            let wafer = WaferMap::load(&map)?;
            let config = LocalizerConfig { max_bases: bases, ..LocalizerConfig::default() };
            let localizer = Localizer::new(&wafer, config).context("bad --bases")?;
            let mut out = std::io::stdout().lock();
            if !json {
                writeln!(
                    out,
                    "{:<40} {:<10} {:>10} {:>10} {:>9} {:>7} {:>7} {:>8}",
                    "file", "status", "x", "y", "angle°", "scale", "inliers", "ms"
                )?;
            }
            for eye in &eyes {
                let loaded = load_image(eye);
                let t = Instant::now();
                let answer = loaded.map(|img| match region {
                    Some(r) => localizer.localize_in(&img, r),
                    None => localizer.localize(&img),
                });
                let seconds = t.elapsed().as_secs_f64();
                let value = match answer {
                    Ok(Ok(a)) => answer_json(eye, &a, seconds, wafer.pixel_size_um()),
                    Ok(Err(e)) => error_json(eye, &e.to_string(), seconds),
                    Err(e) => error_json(eye, &format!("{e:#}"), seconds),
                };
                if json {
                    writeln!(out, "{value}")?;
                } else {
                    let f = |k: &str| value[k].as_f64().map_or("-".to_string(), |x| format!("{x:.3}"));
                    let (x, y) = (value["center"][0].as_f64(), value["center"][1].as_f64());
                    writeln!(
                        out,
                        "{:<40} {:<10} {:>10} {:>10} {:>9} {:>7} {:>7} {:>8.2}",
                        eye.display().to_string(),
                        value["status"].as_str().unwrap_or("?"),
                        x.map_or("-".into(), |v| format!("{v:.2}")),
                        y.map_or("-".into(), |v| format!("{v:.2}")),
                        f("angle_deg"),
                        f("scale"),
                        value["inliers"],
                        seconds * 1e3
                    )?;
                }
            }
            Ok(())
        }
        Command::Info { map } => {
            let m = WaferMap::load(&map)?;
            let mem = m.index().memory_bytes();
            println!("map file        {}", map.display());
            println!("format version  {}", waferloc::FORMAT_VERSION);
            println!("size            {} × {} px, {} µm per px", m.width(), m.height(), m.pixel_size_um());
            println!("features        {}", m.features().len());
            println!("bases           {}", m.index().basis_count());
            println!("index entries   {} in {} bins", m.index().entry_count(), m.index().bin_count());
            println!("index bytes     {} ({:.1} MiB)", mem.total(), mem.total() as f64 / 1048576.0);
            println!("build config    {}", serde_json::to_string(m.config())?);
            Ok(())
        }
        Command::Corners { image, json } => {
            let img = load_image(&image)?;
            let corners = waferloc::detect_corners(&img, &DetectorConfig::default())?;
            if json {
                for c in &corners {
                    println!("{}", serde_json::to_string(c)?);
                }
            } else {
                println!("{} corners in {} ({}x{})", corners.len(), image.display(), img.width(), img.height());
                println!("{:>9} {:>9} {:>9} {:>8}", "x", "y", "strength", "angle°");
                for c in &corners {
                    println!("{:9.3} {:9.3} {:9.3} {:8.2}", c.x, c.y, c.strength, c.orientation.to_degrees());
                }
            }
            Ok(())
        }
    }
}

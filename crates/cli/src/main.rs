//! `waferloc`, the command-line tool. Today it reads images and reports their corner features;
//! building maps and locating eye-points arrive with the map-file format.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use waferloc::{DetectorConfig, GrayImage};

#[derive(Parser)]
#[command(name = "waferloc", version, about = "Self-localization of eye-point images on wafer maps")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Detect the corner features of an image (PNG, TIFF, JPEG, BMP; colour is converted to grey).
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

fn load(path: &PathBuf) -> Result<GrayImage> {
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

fn main() -> Result<()> {
    match Cli::parse().command {
        Command::Corners { image, json } => {
            let img = load(&image)?;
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

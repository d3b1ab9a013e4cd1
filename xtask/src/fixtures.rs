//! `cargo xtask fixtures`: writes `fixtures/`, the small checked-in dataset the CLI's end-to-end
//! tests run on: a map, eye-points with their truth (BRIEF §4 dataset format), and the same map
//! as four overlapping tiles with a tile manifest whose stage positions are a few px off.

use std::fs;
use std::path::Path;

use anyhow::{Context, Result};
use serde_json::json;
use waferloc_synth::{SynthConfig, VariationConfig, VariationKind, Wafer};

use crate::synth::write_dataset;

/// The fixture wafer: seed 7, a 1024 × 768 map, eye-points rotated, rescaled, gamma-changed and
/// sometimes inverted (10 % from off the map).
pub fn config() -> SynthConfig {
    let variation = VariationConfig {
        enabled: vec![VariationKind::Rotation, VariationKind::Scale, VariationKind::Gamma, VariationKind::Inversion],
        ..VariationConfig::full()
    };
    SynthConfig { seed: 7, map_size: (1024, 768), variation, ..SynthConfig::default() }
}

/// Tile size and the step between tiles, px: overlaps of 96 × 72 px.
const TILE: (u32, u32) = (560, 420);
const STEP: (u32, u32) = (464, 348);
/// Stage error of each tile, px (the manifest's positions minus the true ones).
const STAGE_ERROR: [[f64; 2]; 4] = [[0.0, 0.0], [2.6, -1.8], [-3.2, 1.1], [1.4, 3.5]];

pub fn write(root: &Path) -> Result<()> {
    let out = root.join("fixtures");
    let cfg = config();
    write_dataset(&out, cfg.clone(), 8, false)?;
    let wafer = Wafer::new(cfg);
    let dir = out.join("tiles");
    fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let (mut tiles, mut truth) = (Vec::new(), Vec::new());
    for (k, e) in STAGE_ERROR.iter().enumerate() {
        let (x, y) = ((k as u32 % 2) * STEP.0, (k as u32 / 2) * STEP.1);
        let file = format!("tile-{k}.png");
        let px = wafer.render_map(x, y, TILE.0, TILE.1);
        image::GrayImage::from_raw(TILE.0, TILE.1, px)
            .context("tile size")?
            .save(dir.join(&file))
            .with_context(|| format!("writing {file}"))?;
        tiles.push(json!({ "file": file, "x": x as f64 + e[0], "y": y as f64 + e[1] }));
        truth.push(json!({ "file": file, "x": x, "y": y }));
    }
    let manifest = json!({ "pixel_size_um": 0.5, "tiles": tiles });
    fs::write(dir.join("tiles.json"), serde_json::to_string_pretty(&manifest)?)?;
    fs::write(dir.join("truth.json"), serde_json::to_string_pretty(&json!({ "tiles": truth }))?)?;
    eprintln!("wrote the fixtures to {}", out.display());
    Ok(())
}

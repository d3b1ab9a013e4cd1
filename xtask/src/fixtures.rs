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
    write_fuzz_seeds(root)
}

/// The fuzz targets' seed corpora (`fuzz/corpus/<target>/`): a small map file, small eye-point
/// images in each format, and tile manifests over the two tiles the tile target writes.
fn write_fuzz_seeds(root: &Path) -> Result<()> {
    let corpus = root.join("fuzz/corpus");
    for t in ["map_file", "eye_image", "tile_manifest"] {
        fs::create_dir_all(corpus.join(t)).with_context(|| format!("creating fuzz/corpus/{t}"))?;
    }
    let wafer = Wafer::new(config());
    let (w, h) = (160u32, 128u32);
    let px = wafer.render_map(300, 200, w, h);
    let map_img = waferloc::GrayImage::from_u8(w, h, &px)?;
    // Few bins, so that the seed is a few kB (the default table alone is half a MB of offsets).
    let mut cfg = waferloc::MapConfig::default();
    (cfg.index.bins_a, cfg.index.bins_b, cfg.index.bins_phi) = (4, 8, 6);
    let map = waferloc::WaferMap::from_image(&map_img, 0.5, &cfg)?;
    let bytes = map.to_bytes()?;
    fs::write(corpus.join("map_file/small.wlm"), &bytes)?;
    // The same payload behind a 'P': the target wraps such inputs in a valid header, so that
    // mutations reach the decoder and the invariant checks past the checksum.
    let payload = [b"P".as_slice(), &bytes[24..]].concat();
    fs::write(corpus.join("map_file/small.payload"), payload)?;
    let eye = image::GrayImage::from_raw(w, h, px).context("size")?;
    for ext in ["png", "bmp", "tiff", "jpg"] {
        eye.save(corpus.join(format!("eye_image/eye.{ext}"))).with_context(|| format!("writing eye.{ext}"))?;
    }
    let manifests = [
        (
            "overlap.json",
            json!({"pixel_size_um": 0.5, "tiles": [{"file": "a.png", "x": 0, "y": 0}, {"file": "b.png", "x": 97.5, "y": -1.5}]}),
        ),
        (
            "sparse.json",
            json!({"pixel_size_um": 1.0, "tiles": [{"file": "a.png", "x": 0, "y": 0}, {"file": "b.png", "x": 900, "y": 40, "pixel_size_um": 1.0}]}),
        ),
    ];
    for (name, m) in manifests {
        fs::write(corpus.join("tile_manifest").join(name), serde_json::to_string(&m)?)?;
    }
    eprintln!("wrote the fuzz seed corpora to {}", corpus.display());
    Ok(())
}

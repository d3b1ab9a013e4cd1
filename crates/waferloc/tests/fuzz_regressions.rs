//! The inputs the fuzz targets (fuzz/) found trouble with, replayed as ordinary tests: each must
//! give a value or a typed error, never a panic or a giant allocation. Add a file to
//! `tests/fuzz-regressions/<target>/` for every crash a fuzzer finds, then fix it.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use waferloc::{decode_image, GrayImage, Localizer, LocalizerConfig, MapConfig, TileConfig, TileManifest, WaferMap};

fn cases(target: &str) -> Vec<(PathBuf, Vec<u8>)> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz-regressions").join(target);
    let mut out: Vec<(PathBuf, Vec<u8>)> = std::fs::read_dir(&dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok()).map(|e| e.path()).map(|p| (p.clone(), std::fs::read(&p).unwrap())).collect()
        })
        .unwrap_or_default();
    out.sort();
    out
}

#[test]
fn map_file_inputs_load_or_fail_cleanly() {
    for (path, data) in cases("map_file") {
        // As the target does: a leading 'P' marks a payload to frame with a valid header.
        let bytes = match data.split_first() {
            Some((b'P', payload)) => waferloc::frame_payload(payload),
            _ => data.clone(),
        };
        if let Ok(map) = WaferMap::from_bytes(&bytes, &path) {
            let loc = Localizer::new(&map, LocalizerConfig::default()).unwrap();
            let eye = GrayImage::new(64, 64, (0..4096).map(|i| ((i * 37) % 251) as f32).collect()).unwrap();
            let _ = loc.localize(&eye).unwrap();
        }
    }
}

#[test]
fn eye_image_inputs_decode_or_fail_cleanly() {
    let blank = GrayImage::new(300, 300, vec![0.0; 90_000]).unwrap();
    let map = WaferMap::from_image(&blank, 1.0, &MapConfig::default()).unwrap();
    let loc = Localizer::new(&map, LocalizerConfig::default()).unwrap();
    for (_, data) in cases("eye_image") {
        if let Ok(img) = decode_image(&data, 64 << 20) {
            let _ = loc.localize(&img).unwrap();
        }
    }
}

#[test]
fn tile_manifest_inputs_parse_or_fail_cleanly() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/tiles");
    for (_, data) in cases("tile_manifest") {
        let Ok(text) = std::str::from_utf8(&data) else { continue };
        if let Ok(m) = TileManifest::parse(text) {
            let _ = WaferMap::from_tiles(&m, &dir, &MapConfig::default(), &TileConfig::default(), &mut |_, _| {});
        }
    }
}

//! The tile-manifest parser, and building a map from whatever manifest parses (over two small
//! tiles written once to a temporary folder): a map or a `TileError`, never a panic.
#![no_main]

use std::path::PathBuf;
use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use waferloc::{MapConfig, TileConfig, TileManifest, WaferMap};

fn tiles_dir() -> &'static PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("waferloc-fuzz-tiles-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let wafer = waferloc_synth::Wafer::new(waferloc_synth::SynthConfig {
            seed: 3,
            map_size: (512, 512),
            ..Default::default()
        });
        for (name, x) in [("a.png", 0), ("b.png", 96)] {
            let px = wafer.render_map(x, 0, 160, 128);
            let img = image::GrayImage::from_raw(160, 128, px).expect("size");
            img.save(dir.join(name)).expect("write tile");
        }
        dir
    })
}

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let Ok(manifest) = TileManifest::parse(text) else { return };
    if manifest.tiles.len() > 8 {
        return; // Each tile is read and detected: keep iterations fast.
    }
    let _ = WaferMap::from_tiles(&manifest, tiles_dir(), &MapConfig::default(), &TileConfig::default(), &mut |_, _| {});
});

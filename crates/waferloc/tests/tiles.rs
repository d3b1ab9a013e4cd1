//! Maps from tile manifests: registration of overlapping tiles placed with stage error, merged
//! features, sparse scans, and the manifest's failure cases.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use waferloc::{
    Error, GrayImage, Localizer, LocalizerConfig, MapConfig, TileConfig, TileEntry, TileError, TileManifest, WaferMap,
};
use waferloc_synth::{SynthConfig, VariationConfig, VariationKind, Wafer};

/// A fresh folder under the system's temporary folder.
fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("waferloc-tiles-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn wafer() -> Wafer {
    let v = VariationConfig { enabled: vec![VariationKind::Rotation], ..VariationConfig::full() };
    Wafer::new(SynthConfig { seed: 5, map_size: (1200, 900), variation: v, ..SynthConfig::default() })
}

/// Writes the tiles of `wafer` at true positions `at` (each `side` px square) and returns the
/// manifest with the stage positions `at + error`.
fn write_tiles(w: &Wafer, dir: &Path, at: &[(u32, u32)], side: u32, error: &[[f64; 2]]) -> TileManifest {
    let tiles = at
        .iter()
        .zip(error)
        .enumerate()
        .map(|(i, (&(x, y), e))| {
            let px = w.render_map(x, y, side, side);
            let file = PathBuf::from(format!("tile{i:02}.png"));
            image::GrayImage::from_raw(side, side, px).unwrap().save(dir.join(&file)).unwrap();
            TileEntry { file, x: x as f64 + e[0], y: y as f64 + e[1], pixel_size_um: None }
        })
        .collect();
    TileManifest { pixel_size_um: 0.5, tiles }
}

fn grid(step: u32, nx: u32, ny: u32) -> Vec<(u32, u32)> {
    (0..ny).flat_map(|j| (0..nx).map(move |i| (i * step, j * step))).collect()
}

#[test]
fn overlapping_tiles_are_registered_merged_and_localize_like_the_whole_map() {
    let w = wafer();
    let dir = scratch("grid");
    let at = grid(380, 3, 2);
    // Stage errors of a few px, fractional.
    let error = [[0.0, 0.0], [3.4, -1.2], [-2.6, 2.1], [1.5, 3.3], [-3.1, -2.4], [2.2, 0.7]];
    let manifest = write_tiles(&w, &dir, &at, 420, &error);
    let mut calls = 0;
    let (map, report) =
        WaferMap::from_tiles(&manifest, &dir, &MapConfig::default(), &TileConfig::default(), &mut |_, _| calls += 1)
            .unwrap();
    assert_eq!(calls, 6);
    // Seven side-by-side pairs and four diagonal ones (their corners overlap too).
    assert_eq!(report.registered_pairs + report.blank_pairs, 11);
    // The corrections undo the stage errors, up to one shift common to all tiles.
    let mean = |k: usize| error.iter().map(|e| e[k]).sum::<f64>() / 6.0;
    for (c, e) in report.corrections.iter().zip(&error) {
        for k in 0..2 {
            assert!((c[k] + e[k] - mean(k)).abs() < 0.25, "correction {c:?} for stage error {e:?}");
        }
    }
    let (median, max) = report.residual_summary();
    assert!(median < 0.2 && max < 0.5, "residuals {median} / {max}");
    assert!(report.duplicates_dropped > 0);
    assert!((report.covered_px2 / report.map_px2 - 1.0).abs() < 0.02);
    // About as many features as the whole map has (duplicates merged, not doubled).
    let whole = WaferMap::from_source(1180, 800, 0.5, &MapConfig::default(), |x, y, tw, th| {
        GrayImage::from_u8(tw, th, &w.render_map(x, y, tw, th))
    })
    .unwrap();
    let ratio = map.features().len() as f64 / whole.features().len() as f64;
    assert!((0.85..1.15).contains(&ratio), "tiled {} vs whole {}", map.features().len(), whole.features().len());
    // The tiles' edges lie where the whole map's do, in the same directions.
    let (tiled_edges, whole_edges) = (map.edges().expect("a map from tiles has edges"), whole.edges().unwrap());
    let (mut edge_cells, mut shared) = (0, 0);
    for y in (0..700).step_by(2) {
        for x in (0..1000).step_by(2) {
            let p = [x as f64, y as f64];
            let m = tiled_edges.mask_at(p);
            edge_cells += (m != 0) as usize;
            shared += (m & whole_edges.mask_at(p) != 0) as usize;
        }
    }
    assert!(edge_cells > 10_000, "{edge_cells} edge cells");
    assert!(shared as f64 >= 0.9 * edge_cells as f64, "{shared} of {edge_cells} edge cells shared");
    // Eye-points over the tiled map are found where they are (in the frame of the first tile,
    // which the stage got right up to the common shift).
    let loc = Localizer::new(&map, LocalizerConfig::default()).unwrap();
    let mut hits = 0;
    let mut tried = 0;
    for i in 0..40 {
        let e = w.eye_point(i);
        let Some(t) = e.truth.transform.filter(|_| e.truth.locatable()) else { continue };
        let c = [t[0] * 127.5 - t[1] * 127.5 + t[2], t[1] * 127.5 + t[0] * 127.5 + t[3]];
        if c[0] > 1000.0 || c[1] > 700.0 {
            continue; // Off the tiles.
        }
        tried += 1;
        let a = loc.localize(&GrayImage::from_u8(e.width, e.height, &e.pixels).unwrap()).unwrap();
        if let Some(f) = a.found() {
            let off = [f.center[0] - c[0] - mean(0), f.center[1] - c[1] - mean(1)];
            assert!(off[0].hypot(off[1]) < 1.0, "eye-point {i}: found {:?}, truth {c:?}", f.center);
            hits += 1;
        }
    }
    assert!(hits * 2 >= tried, "{hits} of {tried}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_sparse_scan_reports_its_coverage() {
    let w = wafer();
    let dir = scratch("sparse");
    let at = [(0, 0), (600, 0), (0, 500)];
    let manifest = write_tiles(&w, &dir, &at, 300, &[[0.0; 2]; 3]);
    let (map, report) =
        WaferMap::from_tiles(&manifest, &dir, &MapConfig::default(), &TileConfig::default(), &mut |_, _| {}).unwrap();
    assert_eq!(report.registered_pairs, 0);
    assert_eq!(report.covered_px2, 3.0 * 300.0 * 300.0);
    assert_eq!((map.width(), map.height()), (900, 800));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_manifests_and_tiles_are_errors_that_name_the_problem() {
    let w = wafer();
    let dir = scratch("bad");
    let at = [(0, 0), (380, 0)];
    let good = write_tiles(&w, &dir, &at, 420, &[[0.0; 2]; 2]);
    let build = |m: &TileManifest| {
        WaferMap::from_tiles(m, &dir, &MapConfig::default(), &TileConfig::default(), &mut |_, _| {}).map(|_| ())
    };
    assert!(build(&good).is_ok());

    let mut missing = good.clone();
    missing.tiles[1].file = "nowhere.png".into();
    let err = build(&missing).unwrap_err();
    assert!(matches!(err, Error::Tiles(TileError::Image { index: 1, .. })), "{err}");
    assert!(err.to_string().contains("nowhere.png"), "{err}");

    std::fs::write(dir.join("junk.png"), b"\x89PNG not really").unwrap();
    let mut junk = good.clone();
    junk.tiles[0].file = "junk.png".into();
    assert!(matches!(build(&junk).unwrap_err(), Error::Tiles(TileError::Image { index: 0, .. })));

    // The second tile placed 30 px from where it was imaged: its overlap no longer correlates.
    let mut misplaced = good.clone();
    misplaced.tiles[1].y += 30.0;
    let err = build(&misplaced).unwrap_err();
    assert!(matches!(err, Error::Tiles(TileError::NoOverlap { a: 0, b: 1, .. })), "{err}");

    let mut pixel = good.clone();
    pixel.tiles[1].pixel_size_um = Some(0.25);
    assert!(matches!(build(&pixel).unwrap_err(), Error::Tiles(TileError::PixelSize { index: 1, .. })));

    for (json, what) in [
        ("{", "not valid JSON"),
        (r#"{"pixel_size_um": 0.5, "tiles": []}"#, "no tiles"),
        (r#"{"pixel_size_um": -1, "tiles": [{"file": "a.png", "x": 0, "y": 0}]}"#, "pixel_size_um"),
        (r#"{"pixel_size_um": 1, "tiles": [{"file": "a.png", "x": 1e300, "y": 0}]}"#, "out of range"),
        (r#"{"pixel_size_um": 1, "tiles": [{"x": 0, "y": 0}]}"#, "file"),
    ] {
        let err = TileManifest::parse(json).unwrap_err();
        assert!(err.to_string().contains(what), "{json}: {err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

//! Criterion benches: one harness, a module per scenario, fixed seeds and sizes.
//! Run with `cargo bench -p waferloc-benches`; reference numbers in `benches/README.md`.

#![allow(missing_docs)]

use criterion::{criterion_group, criterion_main, Criterion};

mod features {
    use criterion::{black_box, BenchmarkId, Criterion};
    use waferloc_features::{
        blur_sigma_px, deconvolve, detect_corners, edge_samples, gaussian_blur, DetectorConfig, EdgeConfig, GrayImage,
    };

    pub fn bench(c: &mut Criterion) {
        let wafer = super::common::wafer((2048, 2048));
        let mut group = c.benchmark_group("features");
        for side in [256u32, 512, 1024] {
            let img = GrayImage::from_u8(side, side, &wafer.render_map(300, 300, side, side)).expect("size matches");
            group.bench_with_input(BenchmarkId::new("detect_corners", side), &img, |b, img| {
                b.iter(|| detect_corners(black_box(img), &DetectorConfig::default()))
            });
            group.bench_with_input(BenchmarkId::new("edge_samples", side), &img, |b, img| {
                b.iter(|| edge_samples(black_box(img), &EdgeConfig::default()))
            });
            group.bench_with_input(BenchmarkId::new("blur_sigma", side), &img, |b, img| {
                b.iter(|| blur_sigma_px(black_box(img)))
            });
            // A blurred view's deconvolution at the localizer's default rounds (σ 1.3 px: a blur of
            // about 1.1 px, measured, times the default 1.15).
            let blurred = gaussian_blur(&img, 1.1);
            group.bench_with_input(BenchmarkId::new("deconvolve", side), &blurred, |b, img| {
                b.iter(|| deconvolve(black_box(img), 1.3, 3))
            });
        }
        group.finish();
    }
}

/// The 2048 × 2048 map of seed 1 (64 eye-point-sized tiles) and its wafer, shared by scenarios.
mod common {
    use waferloc::{GrayImage, MapConfig, WaferMap};
    use waferloc_synth::{SynthConfig, Wafer};

    pub fn wafer(map_size: (u32, u32)) -> Wafer {
        Wafer::new(SynthConfig { map_size, ..SynthConfig::default() })
    }

    pub fn build(wafer: &Wafer, config: &MapConfig) -> WaferMap {
        let (w, h) = wafer.config().map_size;
        WaferMap::from_source(w, h, 0.5, config, |x, y, tw, th| {
            GrayImage::from_u8(tw, th, &wafer.render_map(x, y, tw, th))
        })
        .expect("map builds")
    }

    /// The first `n` eye-points of the wafer's standard stream.
    pub fn eyes(wafer: &Wafer, n: u64) -> Vec<GrayImage> {
        (0..n)
            .map(|i| wafer.eye_point(i))
            .map(|e| GrayImage::from_u8(e.width, e.height, &e.pixels).expect("size matches"))
            .collect()
    }
}

mod index_build {
    use criterion::{black_box, BenchmarkId, Criterion, Throughput};
    use waferloc::{detect_corners, GrayImage, IndexConfig, MapConfig};
    use waferloc_hash::HashIndex;

    /// `HashIndex::build` from the corners of 512² to 1024² map crops: criterion's throughput is
    /// map features per second.
    pub fn bench(c: &mut Criterion) {
        let wafer = super::common::wafer((2048, 2048));
        let mut group = c.benchmark_group("index_build");
        group.sample_size(10);
        for side in [512u32, 1024] {
            let img = GrayImage::from_u8(side, side, &wafer.render_map(0, 0, side, side)).expect("size matches");
            let corners = detect_corners(&img, &MapConfig::default().detector).expect("valid config");
            group.throughput(Throughput::Elements(corners.len() as u64));
            group.bench_with_input(BenchmarkId::new("features_of_map_side", side), &corners, |b, corners| {
                b.iter(|| HashIndex::build(black_box(corners), side as f64, side as f64, IndexConfig::default()))
            });
        }
        group.finish();
    }
}

mod query_scale {
    use std::path::PathBuf;

    use criterion::{black_box, BenchmarkId, Criterion};
    use waferloc::{Localizer, LocalizerConfig, MapConfig, WaferMap};

    /// One absolute `localize` per iteration, cycling over 16 eye-points, against maps of 64,
    /// 1,000 and 10,000 eye-point-sized tiles. The 64-tile map is built here; the larger ones are
    /// read from `target/scale/map-<tiles>.wlm` (written by `cargo xtask scale --keep`) and skipped
    /// with a note when absent.
    pub fn bench(c: &mut Criterion) {
        let mut group = c.benchmark_group("query");
        group.sample_size(10);
        let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target/scale");
        for (gx, gy) in [(8u32, 8u32), (40, 25), (100, 100)] {
            let tiles = gx * gy;
            let wafer = super::common::wafer((gx * 256, gy * 256));
            let map = if tiles == 64 {
                super::common::build(&wafer, &MapConfig::default())
            } else {
                let file = dir.join(format!("map-{tiles}.wlm"));
                match WaferMap::load(&file) {
                    Ok(map) if (map.width(), map.height()) == wafer.config().map_size => map,
                    _ => {
                        eprintln!(
                            "query/{tiles}_tiles skipped: no {} (run `cargo xtask scale --keep`)",
                            file.display()
                        );
                        continue;
                    }
                }
            };
            let localizer = Localizer::new(&map, LocalizerConfig::default()).expect("valid config");
            let eyes = super::common::eyes(&wafer, 16);
            let mut k = 0;
            group.bench_function(BenchmarkId::new("localize_tiles", tiles), |b| {
                b.iter(|| {
                    k = (k + 1) % eyes.len();
                    black_box(localizer.localize(&eyes[k]).expect("valid eye-point"))
                })
            });
        }
        group.finish();
    }
}

mod nearest {
    use criterion::{black_box, BenchmarkId, Criterion};
    use waferloc_verify::{brute_force_nearest, EyeFeatures};

    /// Points of a 256 × 256 field from a fixed xorshift stream.
    fn points(n: usize, mut state: u64) -> Vec<[f64; 2]> {
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64 * 256.0
        };
        (0..n).map(|_| [next(), next()]).collect()
    }

    /// Verification's correspondence step: the nearest of n eye features for each of m projected
    /// map features, m = n from 50 to 2,000 — through the Delaunay triangulation (built once per
    /// eye-point, benched apart), through the grid of features within reach that matching uses,
    /// and the O(mn) scan.
    pub fn bench(c: &mut Criterion) {
        let mut group = c.benchmark_group("nearest");
        group.sample_size(10);
        for n in [50usize, 200, 500, 1000, 2000] {
            let eye = points(n, 0x9e37_79b9_7f4a_7c15 ^ n as u64);
            let queries = points(n, 0x2545_f491_4f6c_dd1d ^ n as u64);
            let tri = EyeFeatures::new(eye.clone(), (256, 256)).expect("finite points");
            group.bench_with_input(BenchmarkId::new("delaunay_build", n), &eye, |b, eye| {
                b.iter(|| EyeFeatures::new(black_box(eye.clone()), (256, 256)))
            });
            group.bench_with_input(BenchmarkId::new("delaunay_m_queries", n), &queries, |b, qs| {
                b.iter(|| qs.iter().map(|q| tri.nearest(*q).map_or(0, |(i, _)| i)).sum::<usize>())
            });
            // What matching itself asks: the nearest within 5 px, from the grid of each cell's
            // features (queries farther from every feature get no answer).
            group.bench_with_input(BenchmarkId::new("reach_grid_m_queries", n), &queries, |b, qs| {
                b.iter(|| qs.iter().map(|q| tri.nearest_within_reach(*q).map_or(0, |(i, _)| i)).sum::<usize>())
            });
            group.bench_with_input(BenchmarkId::new("brute_force_m_queries", n), &queries, |b, qs| {
                b.iter(|| qs.iter().map(|q| brute_force_nearest(&eye, *q).map_or(0, |(i, _)| i)).sum::<usize>())
            });
        }
        group.finish();
    }
}

mod binning {
    use criterion::{black_box, BenchmarkId, Criterion};
    use waferloc::{Localizer, LocalizerConfig, MapConfig, Prior, WaferMap};

    /// Rehashed (ρ, θ) against plain (u, v) bins at the same table size, on the same features and
    /// 16 eye-points of the 2048² map; prints the bins and entries each visits per eye-point.
    pub fn bench(c: &mut Criterion) {
        let wafer = super::common::wafer((2048, 2048));
        let rehashed = super::common::build(&wafer, &MapConfig::default());
        let plain_cfg = MapConfig { index: MapConfig::default().index.plain_counterpart(), ..MapConfig::default() };
        let plain = WaferMap::from_features(
            rehashed.width(),
            rehashed.height(),
            rehashed.pixel_size_um(),
            &plain_cfg,
            rehashed.features().to_vec(),
        )
        .expect("index builds");
        let eyes = super::common::eyes(&wafer, 16);
        let mut group = c.benchmark_group("binning");
        group.sample_size(10);
        for (name, map) in [("rehashed", &rehashed), ("plain", &plain)] {
            let localizer = Localizer::new(map, LocalizerConfig::default()).expect("valid config");
            let (mut bins, mut entries) = (0u64, 0u64);
            for e in &eyes {
                let t = localizer.trace(e, &Prior::default()).expect("valid eye-point");
                bins += t.stats.bins;
                entries += t.stats.entries;
            }
            eprintln!(
                "binning/{name}: {} bins, per eye-point {} bins and {} entries visited",
                map.index().bin_count(),
                bins / eyes.len() as u64,
                entries / eyes.len() as u64
            );
            group.bench_function(BenchmarkId::new("localize_16_eyes", name), |b| {
                b.iter(|| {
                    for e in &eyes {
                        black_box(localizer.localize(e).expect("valid eye-point"));
                    }
                })
            });
        }
        group.finish();
    }
}

mod localize {
    use criterion::{black_box, Criterion};
    use waferloc::{Localizer, LocalizerConfig, MapConfig};

    pub fn bench(c: &mut Criterion) {
        let wafer = super::common::wafer((2048, 2048));
        let map = super::common::build(&wafer, &MapConfig::default());
        let localizer = Localizer::new(&map, LocalizerConfig::default()).expect("valid config");
        let eyes = super::common::eyes(&wafer, 16);
        c.bench_function("localize/absolute_2048_map_16_eyes", |b| {
            b.iter(|| {
                for e in &eyes {
                    black_box(localizer.localize(e).expect("valid eye-point"));
                }
            })
        });
    }
}

fn all(c: &mut Criterion) {
    features::bench(c);
    index_build::bench(c);
    nearest::bench(c);
    binning::bench(c);
    localize::bench(c);
    query_scale::bench(c);
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20);
    targets = all
}
criterion_main!(benches);

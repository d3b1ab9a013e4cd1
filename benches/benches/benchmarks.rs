//! Criterion benches: one harness, a module per scenario, fixed seeds and sizes.
//! Run with `cargo bench -p waferloc-benches`; reference numbers in `benches/README.md`.

#![allow(missing_docs)]

use criterion::{criterion_group, criterion_main, Criterion};

mod features {
    use criterion::{black_box, BenchmarkId, Criterion};
    use waferloc_features::{detect_corners, DetectorConfig, GrayImage};
    use waferloc_synth::{SynthConfig, Wafer};

    pub fn bench(c: &mut Criterion) {
        let wafer = Wafer::new(SynthConfig { map_size: (2048, 2048), ..SynthConfig::default() });
        let mut group = c.benchmark_group("features");
        for side in [256u32, 512, 1024] {
            let img = GrayImage::from_u8(side, side, &wafer.render_map(300, 300, side, side)).expect("size matches");
            group.bench_with_input(BenchmarkId::new("detect_corners", side), &img, |b, img| {
                b.iter(|| detect_corners(black_box(img), &DetectorConfig::default()))
            });
        }
        group.finish();
    }
}

mod localize {
    use criterion::{black_box, Criterion};
    use waferloc::{GrayImage, Localizer, LocalizerConfig, MapConfig, WaferMap};
    use waferloc_synth::{SynthConfig, Wafer};

    pub fn bench(c: &mut Criterion) {
        let wafer = Wafer::new(SynthConfig { map_size: (2048, 2048), ..SynthConfig::default() });
        let (w, h) = wafer.config().map_size;
        let map = WaferMap::from_source(w, h, 0.5, &MapConfig::default(), |x, y, tw, th| {
            GrayImage::from_u8(tw, th, &wafer.render_map(x, y, tw, th))
        })
        .expect("map builds");
        let localizer = Localizer::new(&map, LocalizerConfig::default()).expect("valid config");
        let eyes: Vec<GrayImage> = (0..16)
            .map(|i| wafer.eye_point(i))
            .map(|e| GrayImage::from_u8(e.width, e.height, &e.pixels).expect("size matches"))
            .collect();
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
    localize::bench(c);
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20);
    targets = all
}
criterion_main!(benches);

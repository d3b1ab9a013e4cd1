//! Image decoding into the localizer: any bytes give an `ImageError` or an answer.
#![no_main]

use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use waferloc::{decode_image, GrayImage, Localizer, LocalizerConfig, MapConfig, WaferMap};

fn map() -> &'static WaferMap {
    static MAP: OnceLock<WaferMap> = OnceLock::new();
    MAP.get_or_init(|| {
        let wafer = waferloc_synth::Wafer::new(waferloc_synth::SynthConfig {
            seed: 3,
            map_size: (640, 640),
            ..Default::default()
        });
        WaferMap::from_source(640, 640, 1.0, &MapConfig::default(), |x, y, w, h| {
            GrayImage::from_u8(w, h, &wafer.render_map(x, y, w, h))
        })
        .expect("the fuzz map builds")
    })
}

fuzz_target!(|data: &[u8]| {
    // 64 MiB of decoded pixels at most: a hostile header must be refused, not allocated.
    if let Ok(img) = decode_image(data, 64 << 20) {
        if img.width() as u64 * img.height() as u64 <= 1 << 20 {
            let loc = Localizer::new(map(), LocalizerConfig::default()).expect("default config");
            let _ = loc.localize(&img);
        }
    }
});

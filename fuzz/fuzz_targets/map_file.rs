//! Map-file loading: any bytes give a map or a `MapFileError`, never a panic or a giant allocation.
//! An input starting with `P` is taken as a payload and given a valid header (magic, version,
//! length, CRC-32), so that mutations reach the decoder and the invariant checks.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let bytes = match data.split_first() {
        Some((b'P', payload)) => waferloc::frame_payload(payload),
        _ => data.to_vec(),
    };
    if let Ok(map) = waferloc::WaferMap::from_bytes(&bytes, std::path::Path::new("fuzz.wlm")) {
        // A map that loads is usable: localizing an eye-point must not panic.
        if let Ok(loc) = waferloc::Localizer::new(&map, waferloc::LocalizerConfig::default()) {
            let eye =
                waferloc::GrayImage::new(64, 64, (0..4096).map(|i| ((i * 37) % 251) as f32).collect()).expect("size");
            let _ = loc.localize(&eye);
        }
    }
});

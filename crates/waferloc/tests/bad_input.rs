//! Bad input never panics and never fools the localizer: one table, each case with the outcome
//! it must have — `not found` for eye-points that show nothing locatable, a typed error naming
//! the problem for unusable images, settings, maps, manifests and map files.

#![allow(clippy::unwrap_used)]

use std::path::Path;
use std::sync::OnceLock;

use waferloc::{
    Corner, DetectorConfig, Error, GrayImage, IndexConfig, Localization, Localizer, LocalizerConfig, MapConfig, Prior,
    Region, SharedError, Sharpening, TileConfig, TileEntry, TileManifest, VerifyConfig, VoteConfig, WaferMap, Window,
};
use waferloc_synth::{SynthConfig, VariationConfig, Wafer};

/// What a case must give.
#[derive(Debug)]
enum Expect {
    /// A `not found` answer.
    NotFound,
    /// Success (a map built, a file loaded) with no answer to judge.
    Ok,
    /// An error whose message contains this.
    Error(&'static str),
}

/// What a case gave.
#[derive(Debug)]
enum Outcome {
    Answer(Localization),
    Ok,
    Error(String),
}

impl<T> From<Result<T, Error>> for Outcome {
    fn from(r: Result<T, Error>) -> Self {
        match r {
            Ok(_) => Outcome::Ok,
            Err(e) => Outcome::Error(e.to_string()),
        }
    }
}

fn wafer() -> &'static Wafer {
    static W: OnceLock<Wafer> = OnceLock::new();
    W.get_or_init(|| {
        Wafer::new(SynthConfig {
            seed: 11,
            map_size: (1024, 1024),
            variation: VariationConfig::clean(),
            ..SynthConfig::default()
        })
    })
}

fn map() -> &'static WaferMap {
    static M: OnceLock<WaferMap> = OnceLock::new();
    M.get_or_init(|| {
        WaferMap::from_source(1024, 1024, 0.5, &MapConfig::default(), |x, y, w, h| {
            GrayImage::from_u8(w, h, &wafer().render_map(x, y, w, h))
        })
        .unwrap()
    })
}

fn localize(img: GrayImage) -> Outcome {
    localize_with(img, LocalizerConfig::default(), Prior::default())
}

fn localize_with(img: GrayImage, config: LocalizerConfig, prior: Prior) -> Outcome {
    match Localizer::new(map(), config).and_then(|l| l.localize_with(&img, &prior)) {
        Ok(a) => Outcome::Answer(a),
        Err(e) => Outcome::Error(e.to_string()),
    }
}

fn constant(w: u32, h: u32, v: f32) -> GrayImage {
    GrayImage::new(w, h, vec![v; w as usize * h as usize]).unwrap()
}

/// A real eye-point of the map, changed by `f`.
fn eye_with(f: impl Fn(&mut Vec<f32>, u32, u32)) -> GrayImage {
    let e = wafer().eye_point(2);
    let mut px: Vec<f32> = e.pixels.iter().map(|&p| p as f32).collect();
    f(&mut px, e.width, e.height);
    GrayImage::new(e.width, e.height, px).unwrap()
}

/// A box blur of radius `r`, `passes` times: close to a Gaussian of σ ≈ r·√(passes/3).
fn blur(px: &mut [f32], w: u32, h: u32, r: i64, passes: usize) {
    let (w, h) = (w as i64, h as i64);
    for _ in 0..passes {
        for horizontal in [true, false] {
            let src = px.to_vec();
            for y in 0..h {
                for x in 0..w {
                    let mut s = 0.0;
                    for d in -r..=r {
                        let (sx, sy) =
                            if horizontal { ((x + d).clamp(0, w - 1), y) } else { (x, (y + d).clamp(0, h - 1)) };
                        s += src[(sy * w + sx) as usize];
                    }
                    px[(y * w + x) as usize] = s / (2 * r + 1) as f32;
                }
            }
        }
    }
}

fn noise(w: u32, h: u32, seed: u64) -> GrayImage {
    let mut z = seed;
    let px = (0..w as usize * h as usize)
        .map(|_| {
            z = z.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (z >> 56) as f32
        })
        .collect();
    GrayImage::new(w, h, px).unwrap()
}

fn map_file_bytes() -> Vec<u8> {
    let img = GrayImage::from_u8(300, 240, &wafer().render_map(100, 100, 300, 240)).unwrap();
    WaferMap::from_image(&img, 0.5, &MapConfig::default()).unwrap().to_bytes().unwrap()
}

fn load(bytes: Vec<u8>) -> Outcome {
    match WaferMap::from_bytes(&bytes, Path::new("case.wlm")) {
        Ok(_) => Outcome::Ok,
        Err(e) => Outcome::Error(e.to_string()),
    }
}

fn tiles(entries: &[(&str, f64, f64, Option<f64>)]) -> Outcome {
    let manifest = TileManifest {
        pixel_size_um: 0.5,
        tiles: entries.iter().map(|&(f, x, y, p)| TileEntry { file: f.into(), x, y, pixel_size_um: p }).collect(),
    };
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/tiles");
    WaferMap::from_tiles(&manifest, &dir, &MapConfig::default(), &TileConfig::default(), &mut |_, _| {}).into()
}

/// A map file whose source path claims 2⁶⁰ bytes (the fuzzer's first find): the decoder must
/// run out of input, not allocate.
fn hostile_inner_length() -> Outcome {
    let img = GrayImage::from_u8(300, 240, &wafer().render_map(100, 100, 300, 240)).unwrap();
    let m = WaferMap::from_image(&img, 0.5, &MapConfig::default())
        .unwrap()
        .with_source(waferloc::MapSource::Image { path: "wxyz".into() });
    let b = m.to_bytes().unwrap();
    let payload = &b[24..];
    let at = payload.windows(5).position(|w| w == b"\x04wxyz").expect("the path's length and bytes");
    let mut p = payload[..at].to_vec();
    p.push(0xfd); // bincode varint: a u64 follows
    p.extend_from_slice(&(1u64 << 60).to_le_bytes());
    p.extend_from_slice(&payload[at + 1..]);
    load(waferloc::frame_payload(&p))
}

type Case = (&'static str, Box<dyn Fn() -> Outcome>, Expect);

fn cases() -> Vec<Case> {
    use Expect::*;
    let cfg = LocalizerConfig::default;
    vec![
        // Eye-points that show nothing locatable.
        ("empty image", Box::new(|| localize(GrayImage::new(0, 0, vec![]).unwrap())), NotFound),
        ("1-pixel image", Box::new(|| localize(constant(1, 1, 7.0))), NotFound),
        ("very large blank image", Box::new(|| localize(constant(6000, 4000, 90.0))), NotFound),
        ("very elongated image, wide", Box::new(|| localize(noise(5000, 3, 1))), NotFound),
        ("very elongated image, tall", Box::new(|| localize(noise(3, 5000, 2))), NotFound),
        ("all black", Box::new(|| localize(constant(256, 256, 0.0))), NotFound),
        ("all white", Box::new(|| localize(constant(256, 256, 65535.0))), NotFound),
        ("pure noise", Box::new(|| localize(noise(256, 256, 3))), NotFound),
        (
            "smoothed noise (blobs)",
            Box::new(|| {
                localize(eye_with(|px, w, h| {
                    let n = noise(w, h, 4);
                    px.copy_from_slice(n.pixels());
                    blur(px, w, h, 2, 2);
                }))
            }),
            NotFound,
        ),
        ("heavily blurred eye-point", Box::new(|| localize(eye_with(|px, w, h| blur(px, w, h, 12, 3)))), NotFound),
        (
            "fully obliterated eye-point",
            Box::new(|| {
                localize(eye_with(|px, _, _| {
                    let m = px.iter().sum::<f32>() / px.len() as f32;
                    px.iter_mut().for_each(|p| *p = m)
                }))
            }),
            NotFound,
        ),
        (
            "fewer features than a basis needs",
            Box::new(|| {
                localize(eye_with(|px, w, _| {
                    px.iter_mut().enumerate().for_each(|(i, p)| {
                        let (x, y) = (i as u32 % w, i as u32 / w);
                        *p = if (100..140).contains(&x) && (100..140).contains(&y) { 200.0 } else { 20.0 }
                    })
                }))
            }),
            NotFound,
        ),
        // Images that are not images.
        (
            "pixel buffer of the wrong length",
            Box::new(|| GrayImage::new(4, 4, vec![0.0; 15]).map_err(waferloc::Error::from).into()),
            Error("does not match"),
        ),
        (
            "NaN pixel",
            Box::new(|| GrayImage::new(2, 1, vec![0.0, f32::NAN]).map_err(waferloc::Error::from).into()),
            Error("NaN"),
        ),
        (
            "undecodable bytes",
            Box::new(|| waferloc::decode_image(b"GIF89a....", 1 << 20).map_err(waferloc::Error::from).into()),
            Error("cannot decode"),
        ),
        (
            "image above the decode limit",
            Box::new(|| {
                let mut b = std::io::Cursor::new(Vec::new());
                image::GrayImage::new(3000, 3000).write_to(&mut b, image::ImageFormat::Png).unwrap();
                waferloc::decode_image(b.get_ref(), 1 << 20).map_err(waferloc::Error::from).into()
            }),
            Error("needs more than"),
        ),
        // Settings out of range.
        (
            "negative shared error",
            Box::new(move || {
                localize_with(
                    constant(8, 8, 0.0),
                    LocalizerConfig { shared_error: SharedError { center_px: -0.1, scale: 0.0 }, ..cfg() },
                    Prior::default(),
                )
            }),
            Error("shared_error.center_px"),
        ),
        (
            "sharpening by a negative point-spread function",
            Box::new(move || {
                localize_with(
                    constant(8, 8, 0.0),
                    LocalizerConfig {
                        eye_sharpening: Some(Sharpening { min_blur_px: 0.9, psf_scale: -1.0, iterations: 5 }),
                        ..cfg()
                    },
                    Prior::default(),
                )
            }),
            Error("eye_sharpening.psf_scale"),
        ),
        (
            "sharpening in no rounds",
            Box::new(move || {
                localize_with(
                    constant(8, 8, 0.0),
                    LocalizerConfig {
                        eye_sharpening: Some(Sharpening { min_blur_px: 0.9, psf_scale: 1.0, iterations: 0 }),
                        ..cfg()
                    },
                    Prior::default(),
                )
            }),
            Error("eye_sharpening.iterations"),
        ),
        (
            "NaN false-alarm threshold",
            Box::new(move || {
                localize_with(
                    constant(8, 8, 0.0),
                    LocalizerConfig { max_false_alarm_log10: f64::NAN, ..cfg() },
                    Prior::default(),
                )
            }),
            Error("max_false_alarm_log10"),
        ),
        (
            "early stop on more than every corner",
            Box::new(move || {
                localize_with(
                    constant(8, 8, 0.0),
                    LocalizerConfig { early_stop_explained: 1.5, ..cfg() },
                    Prior::default(),
                )
            }),
            Error("early_stop_explained"),
        ),
        (
            "zero bases",
            Box::new(move || {
                localize_with(constant(8, 8, 0.0), LocalizerConfig { max_bases: 0, ..cfg() }, Prior::default())
            }),
            Error("max_bases"),
        ),
        (
            "too many bases",
            Box::new(move || {
                localize_with(constant(8, 8, 0.0), LocalizerConfig { max_bases: 1000, ..cfg() }, Prior::default())
            }),
            Error("max_bases"),
        ),
        (
            "NaN detector σ",
            Box::new(move || {
                localize_with(
                    constant(8, 8, 0.0),
                    LocalizerConfig {
                        detector: DetectorConfig { derivative_sigma_px: f32::NAN, ..DetectorConfig::default() },
                        ..cfg()
                    },
                    Prior::default(),
                )
            }),
            Error("derivative_sigma_px"),
        ),
        (
            "huge detector border",
            Box::new(move || {
                localize_with(
                    constant(8, 8, 0.0),
                    LocalizerConfig {
                        detector: DetectorConfig { border_px: u32::MAX, ..DetectorConfig::default() },
                        ..cfg()
                    },
                    Prior::default(),
                )
            }),
            Error("border_px"),
        ),
        (
            "huge normalisation radius",
            Box::new(move || {
                localize_with(
                    constant(8, 8, 0.0),
                    LocalizerConfig {
                        detector: DetectorConfig { normalization_radius_px: u32::MAX, ..DetectorConfig::default() },
                        ..cfg()
                    },
                    Prior::default(),
                )
            }),
            Error("normalization_radius_px"),
        ),
        (
            "negative voting σ",
            Box::new(move || {
                localize_with(
                    constant(8, 8, 0.0),
                    LocalizerConfig { vote: VoteConfig { feature_sigma_px: -1.0, ..VoteConfig::default() }, ..cfg() },
                    Prior::default(),
                )
            }),
            Error("feature_sigma_px"),
        ),
        (
            "zero inlier tolerance",
            Box::new(move || {
                localize_with(
                    constant(8, 8, 0.0),
                    LocalizerConfig {
                        verify: VerifyConfig { inlier_tolerance_px: 0.0, ..VerifyConfig::default() },
                        ..cfg()
                    },
                    Prior::default(),
                )
            }),
            Error("inlier_tolerance_px"),
        ),
        (
            "NaN region",
            Box::new(move || {
                localize_with(
                    constant(8, 8, 0.0),
                    cfg(),
                    Prior { region: Some(Region::new(0.0, f64::NAN, 1.0, 1.0)), ..Prior::default() },
                )
            }),
            Error("region"),
        ),
        (
            "NaN angle prior",
            Box::new(move || {
                localize_with(
                    constant(8, 8, 0.0),
                    cfg(),
                    Prior { angle_deg: Some(Window::new(f64::NAN, 1.0)), ..Prior::default() },
                )
            }),
            Error("prior.angle_deg"),
        ),
        (
            "negative scale tolerance",
            Box::new(move || {
                localize_with(
                    constant(8, 8, 0.0),
                    cfg(),
                    Prior { scale: Some(Window::new(1.0, -0.5)), ..Prior::default() },
                )
            }),
            Error("prior.scale"),
        ),
        (
            "NaN pixel size",
            Box::new(|| WaferMap::from_features(10, 10, f64::NAN, &MapConfig::default(), vec![]).into()),
            Error("pixel_size_um"),
        ),
        (
            "inverted index scale range",
            Box::new(|| {
                WaferMap::from_features(
                    10,
                    10,
                    1.0,
                    &MapConfig {
                        index: IndexConfig { scale_range: [1.2, 0.8], ..IndexConfig::default() },
                        ..MapConfig::default()
                    },
                    vec![],
                )
                .into()
            }),
            Error("scale_range"),
        ),
        (
            "bin table too large",
            Box::new(|| {
                WaferMap::from_features(
                    10,
                    10,
                    1.0,
                    &MapConfig {
                        index: IndexConfig { bins_a: 1 << 20, bins_b: 1 << 20, ..IndexConfig::default() },
                        ..MapConfig::default()
                    },
                    vec![],
                )
                .into()
            }),
            Error("bins_a"),
        ),
        (
            "huge map tile size",
            Box::new(|| {
                WaferMap::from_image(
                    &constant(100, 100, 0.0),
                    1.0,
                    &MapConfig { tile_px: u32::MAX, ..MapConfig::default() },
                )
                .into()
            }),
            Error("tile_px"),
        ),
        // Maps with nothing in them.
        (
            "empty map",
            Box::new(|| WaferMap::from_features(0, 0, 1.0, &MapConfig::default(), vec![]).into()),
            Error("empty"),
        ),
        (
            "map feature at NaN",
            Box::new(|| {
                WaferMap::from_features(
                    10,
                    10,
                    1.0,
                    &MapConfig::default(),
                    vec![Corner { x: f32::NAN, y: 1.0, strength: 1.0, orientation: 0.0, bisector: 0.0 }],
                )
                .into()
            }),
            Error("NaN"),
        ),
        (
            "map with one feature",
            Box::new(|| {
                let m = WaferMap::from_features(
                    500,
                    500,
                    1.0,
                    &MapConfig::default(),
                    vec![Corner { x: 250.0, y: 250.0, strength: 1.0, orientation: 0.1, bisector: 0.5 }],
                )
                .unwrap();
                let loc = Localizer::new(&m, LocalizerConfig::default()).unwrap();
                Outcome::Answer(
                    loc.localize(
                        &wafer()
                            .view_at(&waferloc_synth::Pose::centred([500.0, 500.0], 0.0, 1.0, 256, 256))
                            .pixels
                            .iter()
                            .map(|&p| p as f32)
                            .collect::<Vec<_>>()
                            .pipe(|px| GrayImage::new(256, 256, px).unwrap()),
                    )
                    .unwrap(),
                )
            }),
            NotFound,
        ),
        // Tile manifests.
        (
            "tile manifest: missing file",
            Box::new(|| tiles(&[("tile-0.png", 0.0, 0.0, None), ("gone.png", 464.0, 0.0, None)])),
            Error("gone.png"),
        ),
        (
            "tile manifest: unreadable image",
            Box::new(|| tiles(&[("../truth.jsonl", 0.0, 0.0, None)])),
            Error("truth.jsonl"),
        ),
        (
            "tile manifest: inconsistent pixel sizes",
            Box::new(|| tiles(&[("tile-0.png", 0.0, 0.0, None), ("tile-1.png", 464.0, 0.0, Some(0.25))])),
            Error("pixel size 0.25"),
        ),
        (
            "tile manifest: tiles that do not overlap where it says",
            Box::new(|| tiles(&[("tile-0.png", 0.0, 0.0, None), ("tile-3.png", 464.0, 0.0, None)])),
            Error("do not overlap"),
        ),
        (
            "tile manifest: not JSON",
            Box::new(|| TileManifest::parse("{\"tiles\": [").map_err(waferloc::Error::from).into()),
            Error("not valid JSON"),
        ),
        (
            "tile manifest: no tiles",
            Box::new(|| {
                TileManifest::parse(r#"{"pixel_size_um": 1, "tiles": []}"#).map_err(waferloc::Error::from).into()
            }),
            Error("no tiles"),
        ),
        // Map files.
        ("map file: valid", Box::new(|| load(map_file_bytes())), Ok),
        (
            "map file: truncated",
            Box::new(|| {
                let b = map_file_bytes();
                load(b[..b.len() / 2].to_vec())
            }),
            Error("truncated"),
        ),
        ("map file: header only", Box::new(|| load(map_file_bytes()[..24].to_vec())), Error("truncated")),
        (
            "map file: bit flipped",
            Box::new(|| {
                let mut b = map_file_bytes();
                let n = b.len() / 2;
                b[n] ^= 0x10;
                load(b)
            }),
            Error("corrupt"),
        ),
        (
            "map file: another format version",
            Box::new(|| {
                let mut b = map_file_bytes();
                b[8..12].copy_from_slice(&99u32.to_le_bytes());
                load(b)
            }),
            Error("version 99"),
        ),
        (
            "map file: hostile header length",
            Box::new(|| {
                let mut b = map_file_bytes();
                b[12..20].copy_from_slice(&u64::MAX.to_le_bytes());
                load(b)
            }),
            Error("truncated"),
        ),
        ("map file: hostile length inside the payload", Box::new(hostile_inner_length), Error("does not decode")),
        (
            "map file: not a map",
            Box::new(|| load(b"\x89PNG\r\n\x1a\n rest".to_vec())),
            Error("not a waferloc map file"),
        ),
    ]
}

trait Pipe: Sized {
    fn pipe<T>(self, f: impl FnOnce(Self) -> T) -> T {
        f(self)
    }
}
impl<T> Pipe for T {}

#[test]
fn every_bad_input_gives_its_expected_outcome() {
    let mut failures = Vec::new();
    for (name, run, expect) in cases() {
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(&run));
        let ok = match (&outcome, &expect) {
            (Err(_), _) => false,
            (Ok(Outcome::Answer(Localization::NotFound(_))), Expect::NotFound) => true,
            (Ok(Outcome::Ok), Expect::Ok) => true,
            (Ok(Outcome::Error(msg)), Expect::Error(want)) => msg.contains(want),
            _ => false,
        };
        if !ok {
            let got = match outcome {
                Err(_) => "a panic".to_string(),
                Ok(o) => format!("{o:?}").chars().take(300).collect(),
            };
            failures.push(format!("{name}: expected {expect:?}, got {got}"));
        }
    }
    assert!(failures.is_empty(), "{} cases failed:\n{}", failures.len(), failures.join("\n"));
}

//! End-to-end behaviour of the facade on a small synthetic wafer.

use rayon::prelude::*;
use waferloc::{GrayImage, Localization, Localizer, LocalizerConfig, MapConfig, Prior, Region, WaferMap, Window};
use waferloc_synth::{SynthConfig, VariationConfig, VariationKind, Wafer};

fn wafer(variation: VariationConfig) -> Wafer {
    Wafer::new(SynthConfig { seed: 11, map_size: (1536, 1536), variation, ..SynthConfig::default() })
}

fn map_of(w: &Wafer) -> WaferMap {
    let (mw, mh) = w.config().map_size;
    WaferMap::from_source(mw, mh, 0.5, &MapConfig::default(), |x, y, tw, th| {
        GrayImage::from_u8(tw, th, &w.render_map(x, y, tw, th))
    })
    .expect("map builds")
}

fn eye(w: &Wafer, i: u64) -> (GrayImage, waferloc_synth::EyeTruth) {
    let e = w.eye_point(i);
    (GrayImage::from_u8(e.width, e.height, &e.pixels).expect("size"), e.truth)
}

/// True when `answer` is a hit for `truth` (BRIEF §3 scoring).
fn is_hit(answer: &Localization, t: [f64; 4]) -> bool {
    let Some(f) = answer.found() else { return false };
    let c = 127.5;
    let centre = [t[0] * c - t[1] * c + t[2], t[1] * c + t[0] * c + t[3]];
    let da = ((f.angle_deg - t[1].atan2(t[0]).to_degrees() + 540.0).rem_euclid(360.0) - 180.0).abs();
    (f.center[0] - centre[0]).hypot(f.center[1] - centre[1]) <= 2.0
        && da <= 1.0
        && (f.scale / t[0].hypot(t[1]) - 1.0).abs() <= 0.01
}

#[test]
fn locates_rotated_rescaled_inverted_eye_points_and_never_guesses() {
    let v = VariationConfig {
        enabled: vec![VariationKind::Rotation, VariationKind::Scale, VariationKind::Gamma, VariationKind::Inversion],
        ..VariationConfig::full()
    };
    let w = wafer(v);
    let map = map_of(&w);
    let loc = Localizer::new(&map, LocalizerConfig::default()).unwrap();
    let (mut locatable, mut hits, mut within_bound) = (0, 0, 0);
    for i in 0..40 {
        let (img, truth) = eye(&w, i);
        let answer = loc.localize(&img).unwrap();
        match truth.transform {
            Some(t) => {
                if let Some(f) = answer.found() {
                    assert!(is_hit(&answer, t), "eye-point {i}: found at {:?}, truth {t:?}", f.center);
                    // Each answer's predicted precision bounds its error 95 % of the time.
                    let c = 127.5;
                    let centre = [t[0] * c - t[1] * c + t[2], t[1] * c + t[0] * c + t[3]];
                    let sd = f.center_sd_px.expect("a found pose has at least 3 inliers");
                    assert!(sd >= loc.config().shared_error.center_px && f.scale_sd.is_some_and(|s| s > 0.0));
                    within_bound += ((f.center[0] - centre[0]).hypot(f.center[1] - centre[1]) <= 1.73 * sd) as usize;
                }
                if truth.locatable() {
                    locatable += 1;
                    hits += is_hit(&answer, t) as usize;
                }
            }
            None => assert!(answer.found().is_none(), "eye-point {i} is off the map but was found"),
        }
    }
    assert!(hits * 2 >= locatable, "{hits} hits of {locatable} locatable eye-points");
    assert!(within_bound * 10 >= hits * 8, "{within_bound} of {hits} hits within their predicted 95 % bound");
}

#[test]
fn concurrent_calls_give_the_serial_answers() {
    let w = wafer(VariationConfig::full());
    let map = map_of(&w);
    let loc = Localizer::new(&map, LocalizerConfig::default()).unwrap();
    let eyes: Vec<GrayImage> = (0..24).map(|i| eye(&w, i).0).collect();
    let serial: Vec<Localization> = eyes.iter().map(|e| loc.localize(e).unwrap()).collect();
    let parallel: Vec<Localization> = eyes.par_iter().map(|e| loc.localize(e).unwrap()).collect();
    assert_eq!(serial, parallel);
}

#[test]
fn a_region_that_excludes_the_truth_finds_nothing_there() {
    let v = VariationConfig { enabled: vec![VariationKind::Rotation], ..VariationConfig::full() };
    let w = wafer(v);
    let map = map_of(&w);
    let loc = Localizer::new(&map, LocalizerConfig::default()).unwrap();
    for i in 0..20 {
        let (img, truth) = eye(&w, i);
        let Some(t) = truth.transform else { continue };
        let c = [t[0] * 127.5 - t[1] * 127.5 + t[2], t[1] * 127.5 + t[0] * 127.5 + t[3]];
        // A box of one field, well away from the truth.
        let far = if c[0] < 768.0 { c[0] + 600.0 } else { c[0] - 600.0 };
        let answer = loc.localize_in(&img, Region::new(far - 128.0, c[1] - 128.0, far + 128.0, c[1] + 128.0)).unwrap();
        assert!(answer.found().is_none(), "eye-point {i} found outside its region: {answer:?}");
        // And around the truth, anything found is the truth.
        let near = loc.localize_in(&img, Region::new(c[0] - 200.0, c[1] - 200.0, c[0] + 200.0, c[1] + 200.0)).unwrap();
        if near.found().is_some() {
            assert!(is_hit(&near, t));
        }
    }
}

#[test]
fn degenerate_eye_points_are_not_found_and_bad_settings_are_errors() {
    let w = wafer(VariationConfig::full());
    let map = map_of(&w);
    let loc = Localizer::new(&map, LocalizerConfig::default()).unwrap();
    let cases: Vec<(&str, GrayImage)> = vec![
        ("1 px", GrayImage::new(1, 1, vec![3.0]).unwrap()),
        ("empty", GrayImage::new(0, 0, vec![]).unwrap()),
        ("black", GrayImage::new(256, 256, vec![0.0; 65536]).unwrap()),
        ("white", GrayImage::new(256, 256, vec![255.0; 65536]).unwrap()),
        ("elongated", GrayImage::new(4000, 3, vec![9.0; 12000]).unwrap()),
        (
            "noise",
            GrayImage::new(256, 256, (0..65536u64).map(|i| ((i * 2_654_435_761) % 251) as f32).collect()).unwrap(),
        ),
    ];
    for (name, img) in cases {
        let a = loc.localize(&img).unwrap();
        assert!(a.found().is_none(), "{name}: {a:?}");
    }
    let bad = LocalizerConfig { max_false_alarm_log10: f64::NAN, ..LocalizerConfig::default() };
    assert!(Localizer::new(&map, bad).is_err());
    let bad = LocalizerConfig { max_bases: 0, ..LocalizerConfig::default() };
    assert!(Localizer::new(&map, bad).is_err());
    let bad = LocalizerConfig { edge_rescue_log10: Some(f64::NAN), ..LocalizerConfig::default() };
    assert!(Localizer::new(&map, bad).is_err());
    for ratio in [0.9, f64::NAN] {
        let bad = LocalizerConfig { edge_disagreement_ratio: ratio, ..LocalizerConfig::default() };
        assert!(Localizer::new(&map, bad).is_err());
    }
    let mut bad = LocalizerConfig::default();
    bad.verify.polish_tolerance_px = Some(-1.0);
    assert!(Localizer::new(&map, bad).is_err());
    let mut bad = LocalizerConfig::default();
    bad.edges.cell_px = 0;
    assert!(Localizer::new(&map, bad).is_err());
    let img = eye(&w, 0).0;
    assert!(loc.localize_in(&img, Region::new(f64::NAN, 0.0, 1.0, 1.0)).is_err());
}

#[test]
fn angle_and_scale_priors_keep_the_truth_and_rule_out_the_rest() {
    let v = VariationConfig { enabled: vec![VariationKind::Rotation, VariationKind::Scale], ..VariationConfig::full() };
    let w = wafer(v);
    let map = map_of(&w);
    let loc = Localizer::new(&map, LocalizerConfig::default()).unwrap();
    let mut found_with_prior = 0;
    for i in 0..16 {
        let (img, truth) = eye(&w, i);
        let Some(t) = truth.transform.filter(|_| truth.locatable()) else { continue };
        let (angle, scale) = (t[1].atan2(t[0]).to_degrees(), t[0].hypot(t[1]));
        let right = Prior {
            angle_deg: Some(Window::new(angle + 2.0, 5.0)),
            scale: Some(Window::new(scale, 0.05)),
            ..Prior::default()
        };
        let a = loc.localize_with(&img, &right).unwrap();
        if a.found().is_some() {
            assert!(is_hit(&a, t), "eye-point {i}: {a:?}");
            found_with_prior += 1;
        }
        // A window that excludes the true angle (or scale) never answers.
        let wrong_angle = Prior { angle_deg: Some(Window::new(angle + 90.0, 10.0)), ..Prior::default() };
        assert!(loc.localize_with(&img, &wrong_angle).unwrap().found().is_none(), "eye-point {i}");
        let wrong_scale = Prior { scale: Some(Window::new(scale * 1.3, 0.05)), ..Prior::default() };
        assert!(loc.localize_with(&img, &wrong_scale).unwrap().found().is_none(), "eye-point {i}");
    }
    assert!(found_with_prior >= 4, "only {found_with_prior} found with the right prior");
    let img = eye(&w, 0).0;
    for bad in [
        Prior { angle_deg: Some(Window::new(f64::NAN, 1.0)), ..Prior::default() },
        Prior { scale: Some(Window::new(1.0, -0.1)), ..Prior::default() },
        Prior { scale: Some(Window::new(0.0, 0.1)), ..Prior::default() },
    ] {
        assert!(loc.localize_with(&img, &bad).is_err(), "{bad:?}");
    }
}

/// A fixed pseudo-random sequence in `0..n` (an LCG: no generator needed for a few boxes).
fn lcg(mut state: u64) -> impl FnMut(u32) -> u32 {
    move |n| {
        state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((state >> 33) % n as u64) as u32
    }
}

/// A map built from one image in memory.
fn map_of_image(image: &GrayImage) -> WaferMap {
    let w = image.width();
    WaferMap::from_source(w, image.height(), 0.5, &MapConfig::default(), |x, y, tw, th| {
        let mut out = Vec::with_capacity((tw * th) as usize);
        for yy in y..y + th {
            out.extend_from_slice(&image.pixels()[(yy * w + x) as usize..(yy * w + x + tw) as usize]);
        }
        GrayImage::new(tw, th, out)
    })
    .expect("map builds")
}

/// The `size` × `size` view of `image` whose top-left pixel is `(x0, y0)`, unrotated.
fn view_of(image: &GrayImage, x0: u32, y0: u32, size: u32) -> GrayImage {
    let w = image.width();
    let mut view = Vec::with_capacity((size * size) as usize);
    for y in y0..y0 + size {
        view.extend_from_slice(&image.pixels()[(y * w + x0) as usize..(y * w + x0 + size) as usize]);
    }
    GrayImage::new(size, size, view).expect("view size")
}

/// A field whose layout is the same turned by 180° about its centre (rectangles placed in pairs,
/// each the other's half-turn) tells 0° from 180° no better than a coin: the answer is ambiguous,
/// with both poses among the candidates, never one of them found.
#[test]
fn a_field_symmetric_under_a_half_turn_is_ambiguous() {
    let (w, h) = (768u32, 768u32);
    let mut px = vec![40f32; (w * h) as usize];
    let mut next = lcg(0x2545_f491_4f6c_dd1d);
    for _ in 0..60 {
        let (x0, y0) = (next(w - 40), next(h - 40));
        let (x1, y1) = (x0 + 6 + next(34), y0 + 6 + next(34));
        for y in y0..y1 {
            for x in x0..x1 {
                px[(y * w + x) as usize] = 200.0;
                px[((h - 1 - y) * w + (w - 1 - x)) as usize] = 200.0;
            }
        }
    }
    let image = GrayImage::new(w, h, px).unwrap();
    let map = map_of_image(&image);
    // The 256 × 256 view centred on the symmetry centre (383.5, 383.5).
    let eye = view_of(&image, 256, 256, 256);
    let answer = Localizer::new(&map, LocalizerConfig::default()).unwrap().localize(&eye).unwrap();
    let Localization::Ambiguous { candidates } = &answer else { panic!("not ambiguous: {answer:?}") };
    let angle = |t: &[f64; 4]| t[1].atan2(t[0]).to_degrees();
    assert!(candidates.iter().any(|t| angle(t).abs() < 1.0), "{candidates:?}");
    assert!(candidates.iter().any(|t| (angle(t).abs() - 180.0).abs() < 1.0), "{candidates:?}");
}

#[test]
fn a_view_of_a_block_the_map_repeats_is_never_found_at_one_copy() {
    // A 200-px block of random rectangles placed five times side by side: every 256-px view
    // of the row matches the map again 200 px to either side.
    let (w, h, pitch) = (1000u32, 512u32, 200u32);
    let mut px = vec![40f32; (w * h) as usize];
    let mut next = lcg(0x9e37_79b9_7f4a_7c15);
    for _ in 0..45 {
        let (x0, y0) = (next(pitch - 30), next(h - 40));
        let (x1, y1) = (x0 + 6 + next(24), y0 + 6 + next(34));
        for copy in 0..w / pitch {
            for y in y0..y1 {
                for x in x0..x1 {
                    px[(y * w + x + copy * pitch) as usize] = 200.0;
                }
            }
        }
    }
    let image = GrayImage::new(w, h, px).unwrap();
    let map = map_of_image(&image);
    let localizer = Localizer::new(&map, LocalizerConfig::default()).unwrap();
    for x0 in [300u32, 410] {
        let answer = localizer.localize(&view_of(&image, x0, 128, 256)).unwrap();
        assert!(answer.found().is_none(), "view at x = {x0} found at one copy: {answer:?}");
        if let Localization::Ambiguous { candidates } = &answer {
            assert!(candidates.len() >= 2, "{candidates:?}");
        }
    }
}

/// The same row of repeated blocks, but one copy also holds marks of its own: a view of that copy
/// is found there, its neighbours ruled out by the corners only it explains; with settling off,
/// the same view is ambiguous; and a view between copies without marks is still never found.
#[test]
fn a_copy_with_marks_of_its_own_is_found_and_its_twins_ruled_out() {
    let (w, h, pitch) = (1000u32, 512u32, 200u32);
    let mut px = vec![40f32; (w * h) as usize];
    let fill = |px: &mut Vec<f32>, x0: u32, y0: u32, x1: u32, y1: u32| {
        for y in y0..y1 {
            for x in x0..x1 {
                px[(y * w + x) as usize] = 200.0;
            }
        }
    };
    let mut next = lcg(0x9e37_79b9_7f4a_7c15);
    for _ in 0..45 {
        let (x0, y0) = (next(pitch - 30), next(h - 40));
        let (x1, y1) = (x0 + 6 + next(24), y0 + 6 + next(34));
        for copy in 0..w / pitch {
            fill(&mut px, x0 + copy * pitch, y0, x1 + copy * pitch, y1);
        }
    }
    // Four marks in the blank band below the row's middle copy, x 420–560.
    for (i, y0) in [(0u32, 400u32), (1, 420), (2, 400), (3, 425)] {
        let x0 = 420 + 36 * i;
        fill(&mut px, x0, y0, x0 + 12 + 3 * i, y0 + 14 + 2 * i);
    }
    let image = GrayImage::new(w, h, px).unwrap();
    let map = map_of_image(&image);
    let eye = view_of(&image, 360, 200, 256);
    let answer = Localizer::new(&map, LocalizerConfig::default()).unwrap().localize(&eye).unwrap();
    let found = answer.found().unwrap_or_else(|| panic!("not found: {answer:?}"));
    assert!(is_hit(&answer, [1.0, 0.0, 360.0, 200.0]), "{found:?}");
    assert!(found.rivals_ruled_out > 0, "no rival to rule out: {found:?}");
    let unsettled = LocalizerConfig { ambiguity_settle_log10: None, ..LocalizerConfig::default() };
    let answer = Localizer::new(&map, unsettled).unwrap().localize(&eye).unwrap();
    assert!(matches!(answer, Localization::Ambiguous { .. }), "settling off: {answer:?}");
    let between =
        Localizer::new(&map, LocalizerConfig::default()).unwrap().localize(&view_of(&image, 90, 40, 256)).unwrap();
    assert!(between.found().is_none(), "a view without marks found at one copy: {between:?}");
}

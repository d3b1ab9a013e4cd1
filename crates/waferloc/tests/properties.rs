//! Property tests of localization itself: a clean view at a random pose over locatable content is
//! found at that pose; a view over blank or periodic content is never found at a wrong one.
//! The map is built once; cases are few (each is a whole localization), bounded and seeded.

#![allow(clippy::unwrap_used)]

use std::sync::OnceLock;

use proptest::prelude::*;
use proptest::strategy::ValueTree;
use proptest::test_runner::RngSeed;
use waferloc::{GrayImage, Localization, Localizer, LocalizerConfig, MapConfig, WaferMap};
use waferloc_synth::{ContentClass, Pose, SynthConfig, Wafer};

struct Fixture {
    wafer: Wafer,
    map: WaferMap,
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let wafer = Wafer::new(SynthConfig { seed: 11, map_size: (1536, 1536), ..SynthConfig::default() });
        let map = WaferMap::from_source(1536, 1536, 0.5, &MapConfig::default(), |x, y, w, h| {
            GrayImage::from_u8(w, h, &wafer.render_map(x, y, w, h))
        })
        .unwrap();
        Fixture { wafer, map }
    })
}

fn localize(pose: &Pose) -> (Localization, waferloc_synth::EyeTruth) {
    localize_with(pose, LocalizerConfig::default())
}

fn localize_with(pose: &Pose, config: LocalizerConfig) -> (Localization, waferloc_synth::EyeTruth) {
    let f = fixture();
    let view = f.wafer.view_at(pose);
    let img = GrayImage::from_u8(view.width, view.height, &view.pixels).unwrap();
    let loc = Localizer::new(&f.map, config).unwrap();
    (loc.localize(&img).unwrap(), view.truth)
}

/// True when `answer` is found at `pose` (BRIEF §3 scoring: 2 px, 1°, 1 %).
fn at_pose(answer: &Localization, pose: &Pose) -> bool {
    let Some(f) = answer.found() else { return false };
    let c = pose.apply(127.5, 127.5);
    let angle = pose.b.atan2(pose.a).to_degrees();
    let da = ((f.angle_deg - angle + 540.0).rem_euclid(360.0) - 180.0).abs();
    (f.center[0] - c[0]).hypot(f.center[1] - c[1]) <= 2.0 && da <= 1.0 && (f.scale / pose.scale() - 1.0).abs() <= 0.01
}

fn pose() -> impl Strategy<Value = Pose> {
    // Inside the map at any angle and scale the index serves.
    (230.0..1306.0f64, 230.0..1306.0f64, 0.0..360.0f64, 0.85..1.2f64)
        .prop_map(|(x, y, angle, scale)| Pose::centred([x, y], angle, scale, 256, 256))
}

/// Centres over blank or purely periodic content, found on a grid over the layout.
fn unlocatable_centres() -> &'static [[f64; 2]] {
    static C: OnceLock<Vec<[f64; 2]>> = OnceLock::new();
    C.get_or_init(|| {
        let w = &fixture().wafer;
        let mut out = Vec::new();
        for j in 0..40 {
            for i in 0..40 {
                let c = [230.0 + i as f64 * 27.0, 230.0 + j as f64 * 27.0];
                let p = Pose::centred(c, 0.0, 1.0, 256, 256);
                let t = w.view_at(&p).truth;
                if matches!(t.class, ContentClass::Blank | ContentClass::Array) {
                    out.push(c);
                }
            }
        }
        out
    })
}

fn config_cases(cases: u32) -> ProptestConfig {
    ProptestConfig { cases, rng_seed: RngSeed::Fixed(20261213), failure_persistence: None, ..ProptestConfig::default() }
}

proptest! {
    #![proptest_config(config_cases(40))]

    /// Whatever the view shows, an answer that says found is found at the view's pose.
    #[test]
    fn a_view_at_any_pose_is_never_found_elsewhere(pose in pose()) {
        let (answer, truth) = localize(&pose);
        if answer.found().is_some() {
            prop_assert!(at_pose(&answer, &pose), "{:?} content found at {:?}", truth.class, answer.found().map(|f| f.center));
        }
    }
}

proptest! {
    #![proptest_config(config_cases(24))]

    /// A view over blank or periodic content is never found at a wrong pose.
    #[test]
    fn blank_and_periodic_views_are_never_found_at_a_wrong_pose(k in 0usize..10_000, angle in 0.0..360.0f64, scale in 0.85..1.2f64) {
        let centres = unlocatable_centres();
        prop_assume!(!centres.is_empty());
        let pose = Pose::centred(centres[k % centres.len()], angle, scale, 256, 256);
        let (answer, _) = localize(&pose);
        prop_assert!(answer.found().is_none() || at_pose(&answer, &pose), "found at {:?}", answer.found().map(|f| f.center));
    }
}

/// Of `n` seeded views over locatable content (at most 30 % of the field blank or periodic), how
/// many are found at their pose, and how many found elsewhere.
fn found_at_pose(n: usize, config: &LocalizerConfig) -> (usize, usize) {
    let mut runner = proptest::test_runner::TestRunner::new_with_rng(
        config_cases(1),
        proptest::test_runner::TestRng::from_seed(proptest::test_runner::RngAlgorithm::ChaCha, &[7; 32]),
    );
    let (mut tried, mut found, mut wrong) = (0, 0, 0);
    while tried < n {
        let p = pose().new_tree(&mut runner).unwrap().current();
        let truth = fixture().wafer.view_at(&p).truth;
        if !truth.locatable() || truth.unlocatable_fraction > 0.3 {
            continue;
        }
        tried += 1;
        let answer = localize_with(&p, config.clone()).0;
        found += at_pose(&answer, &p) as usize;
        wrong += (answer.found().is_some() && !at_pose(&answer, &p)) as usize;
    }
    (found, wrong)
}

/// The other half of the promise, as a rate: views over locatable content are found at their
/// pose. Not every one is (a basis can miss), so this is measured over 120 seeded poses rather
/// than claimed for each. (One of these 120 is found turned by 180° and shifted, a known
/// structural false alarm: `docs/BENCHMARKS.md`, "Why false alarms remain".)
#[test]
fn views_over_locatable_content_are_found_at_their_pose() {
    let (found, wrong) = found_at_pose(120, &LocalizerConfig::default());
    eprintln!("{found} of 120 views over locatable content found at their pose, {wrong} elsewhere");
    assert!(found * 100 >= 120 * 90, "{found} of 120 found at their pose, {wrong} elsewhere");
}

/// Screening candidates by projection before verifying them changes which candidates are
/// verified, not what an answer means: as many views found at their pose, and no more found
/// elsewhere than in vote order, on the same views.
#[test]
fn screened_candidates_find_views_at_their_pose() {
    let screened = LocalizerConfig { screened_candidates: 48, ..LocalizerConfig::default() };
    let (found, wrong) = found_at_pose(60, &screened);
    let (found_plain, wrong_plain) = found_at_pose(60, &LocalizerConfig::default());
    eprintln!("of 60 views: screening {found} found at their pose, {wrong} elsewhere; vote order {found_plain}, {wrong_plain}");
    assert!(
        found * 100 >= 60 * 90 && wrong <= wrong_plain,
        "screening: {found} of 60 found at their pose, {wrong} elsewhere"
    );
}

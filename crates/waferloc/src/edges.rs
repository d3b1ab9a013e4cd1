//! Edge evidence for a pose: how many of the eye-point's edge samples land, under the pose, on a
//! map edge of the same direction, against how many land so at poses that are wrong.
//!
//! The chance model is measured, not assumed: samples along one edge agree or disagree together
//! (a pose that lays an eye edge onto a parallel map edge matches all of it), so a Binomial over
//! samples would be far too confident. Instead the same eye-point is scored at [`NULL_POSES`]
//! poses of the same rotation and scale, spread over the map on a fixed Halton sequence; the
//! pose's excess over their mean, in their standard deviations, is read as a Gaussian tail. This
//! is the weaker of the two tests (the tail of a measured spread, not an exact count), so the
//! localizer uses it only beside the corners' test, never alone.

use waferloc_features::{accepted_bins_at, bin_position, EdgeRaster, EdgeSample, ORIENTATION_BINS};
use waferloc_verify::{EyeFeatures, Similarity};

/// The distances, map px, by which [`EyeEdges::local_excess`] moves a pose.
const LOCAL_SHIFTS_PX: [f64; 3] = [8.0, 16.0, 32.0];

/// The edges are evidence for a pose only when its agreement stands out by this many spreads
/// from that of the same pose moved by [`LOCAL_SHIFTS_PX`] ([`EyeEdges::local_excess`]):
/// routing, whose parallel lines lay on any other routing's at a wrong place, agrees alike at the
/// moved poses. `cargo xtask eval --negatives 10000` had 1 false alarm without it (an off-map
/// routing view the edge rescue accepted, local excess 1.1), 0 with it at 2 or 3; on seed 2 it
/// costs 18 hits at 2 and 35 at 3 (`docs/BENCHMARKS.md`, "Faint layers").
const MIN_LOCAL_EXCESS: f64 = 2.0;

/// Wrong poses scored for the spread of chance agreement.
pub(crate) const NULL_POSES: usize = 48;

/// Samples read at most when a candidate is screened, and when a pose is tested.
const SCREEN_SAMPLES: usize = 48;
const TEST_SAMPLES: usize = 1024;

/// The eye-point's edge samples, and the evenly spread subsets that screening and the test read:
/// positions (eye px) and directions in bin units ([`bin_position`]).
pub(crate) struct EyeEdges {
    screen: Vec<([f64; 2], f32)>,
    test: Vec<([f64; 2], f32)>,
    /// The test subset's directions, radians modulo 180°, for the refinement.
    test_orientations: Vec<f64>,
}

/// The edge refinement's matching tolerance per round, eye px (times the pose's scale on the map).
const REFINE_TOLERANCES_PX: [f64; 4] = [1.5, 1.0, 0.75, 0.75];
/// A map edge is the same edge as an eye sample when their directions agree this closely, radians.
const REFINE_MAX_TURN: f64 = 0.17;
/// Fewer edges matched than this: no refinement.
const REFINE_MIN_EDGES: usize = 24;
/// One corner match counts as this many edge distances, per coordinate.
pub(crate) const REFINE_ANCHOR_WEIGHT: f64 = 0.2;
/// … and this many in the second try, when the first moves the corner matches more than 1.3
/// times as far as their own fit (`localize::EDGE_AGREEMENT_RATIO`). When that check refused
/// such poses (before 2026-12-21), 1 and 3 here kept 5 and 7 of the quick gate's 10 (position
/// p95 0.215 and 0.222 px).
pub(crate) const FIRM_ANCHOR_WEIGHT: f64 = 1.0;

/// A pose refined on the edges ([`EyeEdges::refine`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Refined {
    pub transform: Similarity,
    /// Edge samples matched in the last round.
    pub edges: usize,
}

/// What the edges say about one pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct EdgeEvidence {
    /// Samples tested, and of them those that agree.
    pub samples: usize,
    pub agreeing: usize,
    /// Mean and standard deviation of the agreeing samples at the wrong poses.
    pub null_mean: f64,
    pub null_sd: f64,
    /// log10 of the chance of this much agreement at a wrong pose (≤ 0; 0 where the pose does
    /// not stand out from its own neighbours).
    pub chance_log10: f64,
}

impl EyeEdges {
    pub(crate) fn new(samples: &[EdgeSample]) -> Self {
        // Every k-th sample, k so that at most `n` are taken.
        let spread = |n: usize| samples.iter().step_by(samples.len().div_ceil(n.max(1)).max(1));
        let subset = |n: usize| -> Vec<([f64; 2], f32)> {
            spread(n).map(|s| ([s.x as f64, s.y as f64], bin_position(s.orientation as f64))).collect()
        };
        let test_orientations = spread(TEST_SAMPLES).map(|s| s.orientation as f64).collect();
        Self { screen: subset(SCREEN_SAMPLES), test: subset(TEST_SAMPLES), test_orientations }
    }

    /// `eye_to_map` refined on the edges: each edge sample laid on the map edge of its direction
    /// nearest to where the pose puts it (within [`REFINE_TOLERANCES_PX`], shrinking), the pose
    /// refitted on the distances across those edges together with the corner matches `anchors`
    /// (eye px, map px), `anchor_weight` each ([`REFINE_ANCHOR_WEIGHT`] first, then
    /// [`FIRM_ANCHOR_WEIGHT`] if that disagrees with them). The edges are many and unbiased where
    /// blur and line-width bias shift the corners along their bisectors; the corners hold what
    /// parallel edges leave free. `None` when too few edges are found.
    pub(crate) fn refine(
        &self,
        raster: &EdgeRaster,
        eye_to_map: &Similarity,
        anchors: &[([f64; 2], [f64; 2])],
        anchor_weight: f64,
    ) -> Option<Refined> {
        let (eye_pts, map_pts): (Vec<[f64; 2]>, Vec<[f64; 2]>) = anchors.iter().copied().unzip();
        let mut t = *eye_to_map;
        let mut used = 0;
        for tol in REFINE_TOLERANCES_PX {
            let turn = t.angle();
            let reach = tol * t.scale();
            let (mut src, mut on, mut normals) = (Vec::new(), Vec::new(), Vec::new());
            for ((p, _), &o) in self.test.iter().zip(&self.test_orientations) {
                let q = t.apply(*p);
                if let Some(line) = raster.line_near(q, o + turn, REFINE_MAX_TURN).filter(|l| l.distance <= reach) {
                    src.push(*p);
                    on.push(line.point);
                    normals.push(line.normal);
                }
            }
            if src.len() < REFINE_MIN_EDGES {
                return None;
            }
            used = src.len();
            t = Similarity::fit_to_lines(&src, &on, &normals, (&eye_pts, &map_pts), anchor_weight)?;
        }
        Some(Refined { transform: t, edges: used })
    }

    /// How far the agreement at `eye_to_map` stands out from that of the same pose moved a
    /// little on the map, in their spreads: [`LOCAL_SHIFTS_PX`] along the map's axes and
    /// diagonals. A layout that matches itself when moved along its lines or by its pitch (the
    /// parallel lines of routing, an array) agrees alike at the shifted poses, however far above
    /// the wrong poses elsewhere on the map it lies; a pose that is right stands out from its own
    /// neighbours too.
    pub(crate) fn local_excess(&self, raster: &EdgeRaster, eye_to_map: &Similarity) -> f64 {
        let k = agreeing(&self.test, raster, eye_to_map, 0).unwrap_or(0) as f64;
        let mut near = Vec::with_capacity(LOCAL_SHIFTS_PX.len() * 8);
        for r in LOCAL_SHIFTS_PX {
            for d in 0..8 {
                let a = d as f64 * std::f64::consts::FRAC_PI_4;
                let t = Similarity { tx: eye_to_map.tx + r * a.cos(), ty: eye_to_map.ty + r * a.sin(), ..*eye_to_map };
                near.push(agreeing(&self.test, raster, &t, 0).unwrap_or(0) as f64);
            }
        }
        let (mean, sd) = spread(&near);
        (k - mean) / sd
    }

    /// True when there are too few samples to say anything.
    pub(crate) fn is_empty(&self) -> bool {
        self.test.len() < 16
    }

    /// Of the screening subset, how many agree with the map under `eye_to_map`, when more than
    /// `to_beat` do (`None` as soon as that cannot be).
    pub(crate) fn screen(&self, raster: &EdgeRaster, eye_to_map: &Similarity, to_beat: usize) -> Option<usize> {
        agreeing(&self.screen, raster, eye_to_map, to_beat)
    }

    /// The test of `eye_to_map` on a `map_size` map: its agreement against that of wrong poses;
    /// stopped as soon as its chance cannot come out at or below `wanted_log10` (∞: never): then `chance_log10` is a bound the chance is sure to exceed (> `wanted_log10`),
    /// and the null's mean and spread are those of the wrong poses scored so far. A chance that
    /// does come out so low counts only when the pose also stands out from itself moved a few
    /// px ([`EyeEdges::local_excess`] at least [`MIN_LOCAL_EXCESS`]); else it is 1 (log10 0).
    ///
    /// The bound: every wrong pose's count is ≥ 0, so the null mean is at least the sum so far
    /// over [`NULL_POSES`], and the spread at least the square root of that mean; the excess in
    /// spreads, `(k − mean) / max(√mean, 1)`, falls as the mean grows.
    pub(crate) fn evidence_within(
        &self,
        raster: &EdgeRaster,
        eye_to_map: &Similarity,
        map_size: (u32, u32),
        wanted_log10: f64,
    ) -> EdgeEvidence {
        let k = agreeing(&self.test, raster, eye_to_map, 0).unwrap_or(0);
        let mut null = Vec::with_capacity(NULL_POSES);
        let mut sum = 0.0;
        for i in 0..NULL_POSES {
            let c = [halton(i + 1, 2) * map_size.0 as f64, halton(i + 1, 3) * map_size.1 as f64];
            // The same rotation and scale, the eye-point's origin moved to `c`.
            let t = Similarity { tx: c[0], ty: c[1], ..*eye_to_map };
            let n = agreeing(&self.test, raster, &t, 0).unwrap_or(0) as f64;
            null.push(n);
            sum += n;
            let least_mean = sum / NULL_POSES as f64;
            let bound = gaussian_tail_log10((k as f64 - least_mean) / least_mean.sqrt().max(1.0));
            if bound > wanted_log10 {
                let (mean, sd) = spread(&null);
                return EdgeEvidence {
                    samples: self.test.len(),
                    agreeing: k,
                    null_mean: mean,
                    null_sd: sd,
                    chance_log10: bound,
                };
            }
        }
        let (mean, sd) = spread(&null);
        let mut chance_log10 = gaussian_tail_log10((k as f64 - mean) / sd);
        // Edges that agree as well when the pose moves a little are the layout's repetition, not
        // evidence for this place.
        if chance_log10 <= wanted_log10 && self.local_excess(raster, eye_to_map) < MIN_LOCAL_EXCESS {
            chance_log10 = 0.0;
        }
        EdgeEvidence { samples: self.test.len(), agreeing: k, null_mean: mean, null_sd: sd, chance_log10 }
    }
}

/// How far along each arm of an L-corner [`corners_on_edges`] looks for the arm's edge, eye px.
const ARM_PX: f64 = 3.0;

/// Which of the eye-point's corners `eye` (points with their bisectors) the map's edges show
/// under `eye_to_map`: an edge along each of the corner's two arms (at ±45° from its bisector,
/// [`ARM_PX`] from it) with the arm's direction. The map's corners are capped per cell, and over
/// an array the cap keeps a different subset at each place, as the eye-point's does; its edges
/// are not capped. A corner without a bisector is never shown.
pub(crate) fn corners_on_edges(raster: &EdgeRaster, eye: &EyeFeatures, eye_to_map: &Similarity) -> Vec<bool> {
    use std::f64::consts::{FRAC_PI_2, FRAC_PI_4};
    let turn = eye_to_map.angle();
    let reach = ARM_PX * eye_to_map.scale();
    let arm_shown = |m: [f64; 2], along: f64| {
        let p = [m[0] + reach * along.cos(), m[1] + reach * along.sin()];
        // An edge's direction is its gradient's, across the arm.
        raster.agrees(p, (along + FRAC_PI_2).rem_euclid(std::f64::consts::PI))
    };
    eye.points()
        .iter()
        .zip(eye.directions())
        .map(|(&e, &bisector)| {
            let m = eye_to_map.apply(e);
            bisector.is_finite()
                && arm_shown(m, bisector + turn + FRAC_PI_4)
                && arm_shown(m, bisector + turn - FRAC_PI_4)
        })
        .collect()
}

/// The mean of the wrong poses' counts, and their spread with a floor: Poisson's, and one sample.
fn spread(null: &[f64]) -> (f64, f64) {
    let mean = null.iter().sum::<f64>() / null.len() as f64;
    let var = null.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / (null.len().max(2) - 1) as f64;
    (mean, var.sqrt().max(mean.sqrt()).max(1.0))
}

/// How many of `samples` agree with the map under `eye_to_map`, when more than `to_beat` do;
/// `None` as soon as the samples left cannot lift the count above it.
fn agreeing(
    samples: &[([f64; 2], f32)],
    raster: &EdgeRaster,
    eye_to_map: &Similarity,
    to_beat: usize,
) -> Option<usize> {
    const CHUNK: usize = 16;
    let turn = (eye_to_map.angle() / std::f64::consts::PI * ORIENTATION_BINS as f64) as f32;
    let mut count = 0;
    let mut left = samples.len();
    for chunk in samples.chunks(CHUNK) {
        // A chunk's cells and the directions they must show first, then the map's bits there:
        // the look-ups are independent, so their waits for memory overlap (the raster of a large
        // map lies outside the caches, and the candidates' poses are all over it).
        let mut cells = [(usize::MAX, 0u8); CHUNK];
        for (c, (p, x)) in cells.iter_mut().zip(chunk) {
            *c = (raster.cell_of(eye_to_map.apply(*p)), accepted_bins_at(x + turn));
        }
        for &(cell, bits) in &cells[..chunk.len()] {
            if count + left <= to_beat {
                return None;
            }
            count += (raster.mask_of_cell(cell) & bits != 0) as usize;
            left -= 1;
        }
    }
    (count > to_beat || to_beat == 0).then_some(count)
}

/// The `i`-th element of the Halton sequence in `base`, in `[0, 1)`.
fn halton(mut i: usize, base: usize) -> f64 {
    let (mut f, mut r) = (1.0, 0.0);
    while i > 0 {
        f /= base as f64;
        r += f * (i % base) as f64;
        i /= base;
    }
    r
}

/// log10 of the upper tail of the standard normal, `P[Z ≥ z]`; 0 for `z ≤ 0`.
pub(crate) fn gaussian_tail_log10(z: f64) -> f64 {
    if z.is_nan() || z <= 0.0 {
        return 0.0;
    }
    let ln_q = if z < 5.0 {
        // Abramowitz & Stegun 7.1.26 for erfc(z/√2), relative error under 1e-6 here.
        let x = z / std::f64::consts::SQRT_2;
        let t = 1.0 / (1.0 + 0.327_591_1 * x);
        let poly =
            t * (0.254_829_592 + t * (-0.284_496_736 + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
        (0.5 * poly).ln() - x * x
    } else {
        // The asymptotic series: Q(z) = φ(z)/z · (1 − 1/z² + 3/z⁴ − …).
        let z2 = z * z;
        -0.5 * z2 - (z * (2.0 * std::f64::consts::PI).sqrt()).ln() + (1.0 - 1.0 / z2 + 3.0 / (z2 * z2)).ln()
    };
    (ln_q / std::f64::consts::LN_10).min(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use waferloc_features::{edge_samples, EdgeConfig, GrayImage};

    #[test]
    fn gaussian_tail_matches_known_values() {
        for (z, q) in [(1.0, 0.158_655_25), (3.0, 1.349_898e-3), (5.0, 2.866_516e-7), (8.0, 6.220_961e-16)] {
            let got = gaussian_tail_log10(z);
            assert!((got - f64::log10(q)).abs() < 2e-3, "z = {z}: {got} against {}", q.log10());
        }
        // Continuous where the two formulas meet, and never positive.
        assert!((gaussian_tail_log10(4.999_999) - gaussian_tail_log10(5.000_001)).abs() < 1e-3);
        assert_eq!(gaussian_tail_log10(-2.0), 0.0);
        assert_eq!(gaussian_tail_log10(f64::NAN), 0.0);
    }

    #[test]
    fn halton_points_are_spread() {
        let xs: Vec<f64> = (1..=NULL_POSES).map(|i| halton(i, 2)).collect();
        assert!(xs.iter().all(|x| (0.0..1.0).contains(x)));
        for q in 0..4 {
            let n = xs.iter().filter(|&&x| (x * 4.0) as usize == q).count();
            assert_eq!(n, NULL_POSES / 4);
        }
    }

    /// A map of scattered rectangles, an eye-point cut from it, and its edges.
    fn scene() -> (EdgeRaster, EyeEdges, (u32, u32)) {
        let (w, h) = (512u32, 512u32);
        let mut px = vec![30.0f32; (w * h) as usize];
        let mut s = 7u64;
        for _ in 0..60 {
            let mut r = |m: u32| {
                s = s.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
                ((s >> 33) % m as u64) as u32
            };
            let (x0, y0, rw, rh) = (r(w - 60), r(h - 60), 8 + r(50), 8 + r(50));
            for y in y0..y0 + rh {
                for x in x0..x0 + rw {
                    px[(y * w + x) as usize] = 200.0;
                }
            }
        }
        let map = GrayImage::new(w, h, px).unwrap();
        let cfg = EdgeConfig::default();
        let mut raster = EdgeRaster::new(w, h);
        raster.add_tile([0.0, 0.0], &map, &cfg).unwrap();
        let eye = map.crop(100, 140, 128, 128);
        (raster, EyeEdges::new(&edge_samples(&eye, &cfg).unwrap()), (w, h))
    }

    #[test]
    fn refinement_lays_the_edges_back_on_the_map() {
        let (raster, eye, _) = scene();
        let truth = Similarity { a: 1.0, b: 0.0, tx: 100.0, ty: 140.0 };
        // Off by most of a pixel and half a per cent, as a pose from few corners may be.
        let rough = Similarity { a: 1.004, b: 0.003, tx: 100.6, ty: 139.5 };
        let refined = eye.refine(&raster, &rough, &[], REFINE_ANCHOR_WEIGHT).unwrap();
        let t = refined.transform;
        assert!(refined.edges >= 60, "{refined:?}");
        assert!((t.a - 1.0).abs() < 5e-4 && t.b.abs() < 5e-4, "{t:?}");
        let centre = [63.5, 63.5];
        let (got, want) = (t.apply(centre), truth.apply(centre));
        assert!((got[0] - want[0]).hypot(got[1] - want[1]) < 0.05, "{got:?} against {want:?}");
        // A pose far from any alignment finds too few edges to refine on, or stays far.
        let wrong = Similarity { tx: 300.0, ty: 20.0, ..truth };
        if let Some(r) = eye.refine(&raster, &wrong, &[], REFINE_ANCHOR_WEIGHT) {
            let c = r.transform.apply(centre);
            assert!((c[0] - want[0]).hypot(c[1] - want[1]) > 50.0);
        }
    }

    #[test]
    fn a_right_pose_stands_out_from_its_neighbours_and_one_on_parallel_lines_does_not() {
        let (raster, eye, _) = scene();
        let truth = Similarity { a: 1.0, b: 0.0, tx: 100.0, ty: 140.0 };
        let excess = eye.local_excess(&raster, &truth);
        assert!(excess > 5.0, "{excess}");
        // Horizontal lines 4 px wide every 8 px (routing): the pose moved along them, or across
        // them by their pitch, lays the view's edges on edges as well.
        let (w, h) = (512u32, 512u32);
        let px = (0..w * h).map(|i| if (i / w) % 8 < 4 { 200.0 } else { 30.0 }).collect();
        let map = GrayImage::new(w, h, px).unwrap();
        let cfg = EdgeConfig::default();
        let mut raster = EdgeRaster::new(w, h);
        raster.add_tile([0.0, 0.0], &map, &cfg).unwrap();
        let lines = EyeEdges::new(&edge_samples(&map.crop(100, 140, 128, 128), &cfg).unwrap());
        let excess = lines.local_excess(&raster, &truth);
        assert!(excess < 3.0, "{excess}");
    }

    #[test]
    fn the_true_pose_stands_out_and_a_wrong_one_does_not() {
        let (raster, eye, size) = scene();
        assert!(!eye.is_empty());
        let truth = Similarity { a: 1.0, b: 0.0, tx: 100.0, ty: 140.0 };
        let at_truth = eye.evidence_within(&raster, &truth, size, f64::INFINITY);
        assert_eq!(at_truth.agreeing, at_truth.samples);
        assert!(at_truth.chance_log10 < -6.0, "{at_truth:?}");
        let wrong = Similarity { tx: 300.0, ty: 20.0, ..truth };
        let elsewhere = eye.evidence_within(&raster, &wrong, size, f64::INFINITY);
        assert!(elsewhere.chance_log10 > -3.0, "{elsewhere:?}");
        let all = eye.screen(&raster, &truth, 0).unwrap();
        assert!(eye.screen(&raster, &wrong, 0).unwrap() < all / 2);
        // A bound that the pose cannot beat ends the count; one it can, does not.
        assert_eq!(eye.screen(&raster, &wrong, all), None);
        assert_eq!(eye.screen(&raster, &truth, all - 1), Some(all));
    }

    #[test]
    fn the_edges_show_an_l_corner_where_the_pose_lays_it_on_a_corner_of_the_map() {
        use std::f64::consts::FRAC_PI_4;
        // One bright rectangle covering pixels 40..80 × 50..90: its sides lie at 39.5 / 79.5 and
        // 49.5 / 89.5.
        let (w, h) = (160u32, 160u32);
        let px = (0..w * h)
            .map(|i| if (40..80).contains(&(i % w)) && (50..90).contains(&(i / w)) { 200.0 } else { 30.0 })
            .collect();
        let mut raster = EdgeRaster::new(w, h);
        raster.add_tile([0.0, 0.0], &GrayImage::new(w, h, px).unwrap(), &EdgeConfig::default()).unwrap();
        // The eye-point is the map from (20, 30): its corners, each bisector pointing into the
        // rectangle; the last has no bisector.
        let corners = [
            ([19.5, 19.5], FRAC_PI_4),
            ([59.5, 19.5], 3.0 * FRAC_PI_4),
            ([19.5, 59.5], -FRAC_PI_4),
            ([59.5, 59.5], -3.0 * FRAC_PI_4),
            ([59.5, 19.5], f64::NAN),
        ];
        let eye = EyeFeatures::new(corners.iter().map(|c| c.0).collect(), (100, 100))
            .unwrap()
            .with_directions(corners.iter().map(|c| c.1).collect());
        let truth = Similarity { a: 1.0, b: 0.0, tx: 20.0, ty: 30.0 };
        assert_eq!(corners_on_edges(&raster, &eye, &truth), [true, true, true, true, false]);
        // Moved 10 px into the rectangle, no corner is shown; moved 20 px along its top and
        // bottom sides, one arm of each corner there lies on the side and the other does not.
        for (dx, dy) in [(10.0, 10.0), (20.0, 0.0)] {
            let moved = Similarity { tx: 20.0 + dx, ty: 30.0 + dy, ..truth };
            assert!(corners_on_edges(&raster, &eye, &moved).iter().all(|&c| !c), "moved by ({dx}, {dy})");
        }
    }
}

//! Verification of a candidate pose: correspondences, RANSAC, a least-squares similarity refit,
//! and a test that controls false alarms (BRIEF §2.5; the paper's §2).
//!
//! Input: the eye-point's feature points ([`EyeFeatures`], held in a Delaunay triangulation whose
//! Voronoi cells answer nearest-neighbour queries in O(log n), and in grids of the features
//! within 5 px and within 2 px of each 4-px cell, which answer matching's own queries — no
//! neighbour beyond that reach can match — in O(1)), the map points near a candidate
//! location, and an approximate eye → map similarity (from one basis correspondence). Output: a
//! [`Hypothesis`] with the refitted similarity, its inliers, its RMS residual and the log10 of its
//! expected number of false alarms — or nothing. The refit also finds how far the eye-point's
//! corners lie from the map's along their own bisectors ([`Similarity::fit_with_shift`]): blur,
//! corner rounding and line-width bias move every corner that way, and a view dominated by one
//! structure would otherwise read that as a change of scale.
//!
//! The decision rule ([`chance_log10`]): under the null hypothesis that the pose is wrong, each of
//! the `m` map points projected into the field lands within the tolerance τ of some eye feature
//! with probability `p = 1 − exp(−ρ·π·τ²)`, ρ the eye's feature density; the number of such
//! matches is then Binomial(m, p). A hypothesis with `k` inliers is accepted only when
//! `log10(N · P[X ≥ k]) ≤ threshold`, `N` the number of hypotheses the query tried: an a-contrario
//! test in the manner of astrometry.net's log-odds verification. The Binomial model assumes
//! features scattered independently; Manhattan layouts are more regular than that, which is why
//! the threshold is strict and why ambiguity (a second distinct location that also passes) is
//! decided by the caller.
//!
//! Invariants: takes points and similarities, never hash entries; deterministic for a given seed;
//! no I/O.

mod reach;
mod screen;
mod similarity;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use reach::ReachGrid;
use serde::{Deserialize, Serialize};
use spade::{DelaunayTriangulation, HasPosition, HierarchyHintGenerator, Point2, Triangulation};

pub use screen::Coverage;
pub use similarity::{fit_precision, FitPrecision, Similarity};

/// What can go wrong in verification.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum VerifyError {
    /// An eye-point feature has a NaN or infinite coordinate, or too large to triangulate.
    #[error("an eye-point feature cannot be triangulated")]
    BadPoint,
}

#[derive(Clone, Copy, Debug)]
struct Vertex {
    p: Point2<f64>,
    id: u32,
}

impl HasPosition for Vertex {
    type Scalar = f64;
    fn position(&self) -> Point2<f64> {
        self.p
    }
}

/// The triangulation of an eye-point's features.
type Triangulation2 = DelaunayTriangulation<Vertex, (), (), (), HierarchyHintGenerator<f64>>;

/// The eye-point's features with a Voronoi (Delaunay) structure for nearest-neighbour look-up.
pub struct EyeFeatures {
    points: Vec<[f64; 2]>,
    directions: Vec<f64>,
    /// Unit vectors of `directions`, zero where a point has none (or all zero without directions).
    units: Vec<[f64; 2]>,
    /// Built at the first look-up that needs it: matching asks the grid below, so a query at
    /// the default tolerances never does (only a tolerance wider than the grid's reach).
    tri: std::sync::OnceLock<Option<Triangulation2>>,
    /// The features within [`NEAR_PX`] of each 4-px cell: matching, which wants no neighbour
    /// farther than that, looks its neighbours up there instead of in the triangulation.
    reach: ReachGrid,
    /// The same within [`CLOSE_PX`]: the matchings at the inlier tolerance (most of them), whose
    /// cells list about a third as many features.
    close: ReachGrid,
    field: (u32, u32),
}

/// The reach of [`EyeFeatures`]'s wider grid of features near each cell, eye px: the widest
/// matching tolerance (the search tolerance, 3 px by default) plus a corner's shift along its
/// bisector.
const NEAR_PX: f64 = 5.0;

/// The reach of [`EyeFeatures`]'s second grid, eye px: the inlier tolerance (1 px by default)
/// plus a corner's shift, and the refinement's middle round (2 px).
const CLOSE_PX: f64 = 2.0;

/// A pose is refined only when the best two-point model of its RANSAC explains at least this
/// share of `min_inliers` at the inlier tolerance (when RANSAC runs). Refinement widens the
/// matching again and refits on all matches, so a pose below it still verifies now and then, but
/// hardly ever as a pose that matters: on the quick gate 3,966 of 53,601 verifications fall below
/// half (under 5 of 10), 29 of them would verify, and no answer changes (nor on the standard
/// runs of seeds 1 and 2; seed 3 gains a hit); under 6 cuts 10,213 and changes none either,
/// but moves a few answers of the standard run (a hit fewer at one basis, two at two), under 7
/// changes the reasons of three misses and under 9 costs a hit (`docs/BENCHMARKS.md`,
/// "Hopeless poses not refined").
const MIN_RANSAC_SUPPORT: f64 = 0.5;

impl EyeFeatures {
    /// The eye-point's feature points (eye px) of a `field` = `(w, h)` image, ready for
    /// look-ups; refused when a coordinate is NaN, infinite or too large to triangulate.
    ///
    /// # Runtime
    /// O(n) and the two reach grids' cells; the triangulation, O(n log n), at the first
    /// [`EyeFeatures::nearest`].
    pub fn new(points: Vec<[f64; 2]>, field: (u32, u32)) -> Result<Self, VerifyError> {
        // What the triangulation would refuse, refused now: it is built only when first asked.
        if points.iter().flatten().any(|&c| spade::validate_coordinate(c).is_err()) {
            return Err(VerifyError::BadPoint);
        }
        let units = vec![[0.0; 2]; points.len()];
        let reach = ReachGrid::new(&points, field, NEAR_PX);
        let close = ReachGrid::new(&points, field, CLOSE_PX);
        Ok(Self { points, directions: Vec::new(), units, tri: std::sync::OnceLock::new(), reach, close, field })
    }

    /// The triangulation, built at the first call (`None` if spade refuses the points, which
    /// [`EyeFeatures::new`] has checked it will not).
    fn triangulation(&self) -> Option<&Triangulation2> {
        self.tri
            .get_or_init(|| {
                let verts =
                    self.points.iter().enumerate().map(|(i, p)| Vertex { p: Point2::new(p[0], p[1]), id: i as u32 });
                DelaunayTriangulation::bulk_load(verts.collect()).ok()
            })
            .as_ref()
    }

    /// Adds each point's direction (radians; NaN where unknown), such as a corner's bisector:
    /// a match then also needs the directions to agree under the pose.
    pub fn with_directions(mut self, directions: Vec<f64>) -> Self {
        if directions.len() == self.points.len() {
            self.units =
                directions.iter().map(|d| if d.is_finite() { [d.cos(), d.sin()] } else { [0.0, 0.0] }).collect();
            self.directions = directions;
        }
        self
    }

    /// The points.
    pub fn points(&self) -> &[[f64; 2]] {
        &self.points
    }

    /// Each point's direction (radians; NaN where unknown), as given to
    /// [`EyeFeatures::with_directions`]; empty without directions.
    pub fn directions(&self) -> &[f64] {
        &self.directions
    }

    /// The field size.
    pub fn field(&self) -> (u32, u32) {
        self.field
    }

    /// The nearest feature to `q` and its distance: the centre of the Voronoi cell holding `q`.
    ///
    /// # Runtime
    /// O(log n) expected with the hierarchy hint generator.
    pub fn nearest(&self, q: [f64; 2]) -> Option<(usize, f64)> {
        let v = self.triangulation()?.nearest_neighbor(Point2::new(q[0], q[1]))?;
        let d = v.data();
        let (dx, dy) = (d.p.x - q[0], d.p.y - q[1]);
        Some((d.id as usize, (dx * dx + dy * dy).sqrt()))
    }

    /// The nearest feature to `q` and its distance, when it lies within 5 px (the reach of
    /// matching: the widest tolerance plus a corner's shift) and `q` inside the field; `None`
    /// otherwise. The same answer as [`EyeFeatures::nearest`] whenever that lies within reach,
    /// from the features listed for `q`'s 4-px cell.
    ///
    /// # Runtime
    /// O(1): about 0.4 features per cell at 130 corners in 256².
    ///
    /// ```
    /// use waferloc_verify::EyeFeatures;
    /// let eye = EyeFeatures::new(vec![[10.0, 10.0], [40.0, 20.0]], (64, 64)).unwrap();
    /// assert_eq!(eye.nearest_within_reach([12.0, 11.0]).map(|(i, _)| i), Some(0));
    /// assert_eq!(eye.nearest_within_reach([25.0, 15.0]), None); // 15 px from either
    /// ```
    pub fn nearest_within_reach(&self, q: [f64; 2]) -> Option<(usize, f64)> {
        self.reach.nearest(&self.points, q)
    }

    /// Distance, eye px, from feature `i` to `q` + `shift` along the feature's direction: how far
    /// the feature lies from where a pose that puts a map point at `q` (eye px) expects it.
    fn residual(&self, i: usize, q: [f64; 2], shift: f64) -> f64 {
        let u = self.units.get(i).copied().unwrap_or([0.0; 2]);
        let e = self.points[i];
        let (dx, dy) = (q[0] + shift * u[0] - e[0], q[1] + shift * u[1] - e[1]);
        (dx * dx + dy * dy).sqrt()
    }

    /// Features per px² of the field.
    pub fn density(&self) -> f64 {
        self.points.len() as f64 / (self.field.0 as f64 * self.field.1 as f64).max(1.0)
    }
}

/// The O(n) reference for [`EyeFeatures::nearest`]: the nearest of `points` to `q`.
pub fn brute_force_nearest(points: &[[f64; 2]], q: [f64; 2]) -> Option<(usize, f64)> {
    points
        .iter()
        .enumerate()
        .map(|(i, p)| (i, (p[0] - q[0]).hypot(p[1] - q[1])))
        .min_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)))
}

/// Verification parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VerifyConfig {
    /// Tolerance of the first matching round, around the basis's approximate pose, eye px.
    /// Default 3.0.
    pub search_tolerance_px: f64,
    /// Inlier tolerance τ after refitting, eye px. Default 1.0.
    pub inlier_tolerance_px: f64,
    /// RANSAC iterations over two-point samples. Default 48.
    pub ransac_iterations: usize,
    /// Refit / rematch rounds after RANSAC. Their match tolerance narrows in equal steps from
    /// `search_tolerance_px` to `inlier_tolerance_px`: a pose fitted to a cluster of inliers is
    /// right where they lie but can be off by a per cent in scale or a fraction of a degree, and
    /// matches at the inlier tolerance alone would never reach the features beyond the cluster
    /// that would correct it. Default 3.
    pub refine_rounds: usize,
    /// Map points closer than this to the field's border are not tested, eye px. Default 3.
    pub border_px: f64,
    /// Fewest inliers for any answer. Default 10.
    pub min_inliers: usize,
    /// Where both points of a match carry a direction, they must agree within this under the
    /// pose, degrees. Default 60.
    pub direction_tolerance_deg: f64,
    /// How strongly the refit holds the features' shift along their bisectors towards 0, in
    /// squared residuals of points per px² of shift ([`Similarity::fit_with_shift`]; 0 leaves it
    /// free, a large value turns it off). Default 1.
    #[serde(default = "default_shift_ridge")]
    pub shift_ridge: f64,
    /// The reported pose is refitted last on the matches within this of it, eye px, when they
    /// are at least `min_inliers` (the decision's inliers stay those at `inlier_tolerance_px`).
    /// Default 0.5; `None` (or a value not below the inlier tolerance) skips the step.
    #[serde(default = "default_polish_tolerance_px")]
    pub polish_tolerance_px: Option<f64>,
}

fn default_shift_ridge() -> f64 {
    1.0
}

fn default_polish_tolerance_px() -> Option<f64> {
    Some(0.5)
}

impl Default for VerifyConfig {
    fn default() -> Self {
        Self {
            search_tolerance_px: 3.0,
            inlier_tolerance_px: 1.0,
            ransac_iterations: 48,
            refine_rounds: 3,
            border_px: 3.0,
            min_inliers: 10,
            direction_tolerance_deg: 60.0,
            shift_ridge: default_shift_ridge(),
            polish_tolerance_px: default_polish_tolerance_px(),
        }
    }
}

/// A verified pose.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Hypothesis {
    /// Eye px → map px.
    pub transform: Similarity,
    /// `(eye index, map index)` of each inlier; map indices index the slice passed in.
    pub inliers: Vec<(u32, u32)>,
    /// Each inlier's distance from its eye feature at the pose that matched it (before the
    /// reported pose's shift along the bisectors), eye px: what the decision counts.
    #[serde(default)]
    pub residuals_px: Vec<f64>,
    /// Map points projected inside the field: the trials of the chance model.
    pub tested: usize,
    /// RMS residual of the inliers under `transform` and `shift_px`, eye px.
    pub rms_px: f64,
    /// How far the eye-point's features lie from the map's along their own bisectors, eye px
    /// ([`Similarity::fit_with_shift`]), fitted with `transform` on the inliers.
    #[serde(default)]
    pub shift_px: f64,
    /// log10 of the chance of at least this many inliers at a wrong pose, for one hypothesis.
    pub chance_log10: f64,
}

/// log10 of `P[X ≥ k]` for X ~ Binomial(m, p), computed in logs (no overflow for any m).
pub fn chance_log10(k: usize, m: usize, p: f64) -> f64 {
    // Once a falling term lies this far (in ln) below the largest, it and every later one add
    // under half an ulp to a sum that is at least 1 (the largest term's own): the result is the
    // same to the bit without them.
    binomial_tail_log10(k, m, p, 40.0)
}

/// [`chance_log10`], summing the tail's terms from `k` up until one that falls lies `cutoff`
/// below the largest (∞: every term).
fn binomial_tail_log10(k: usize, m: usize, p: f64, cutoff: f64) -> f64 {
    if k == 0 {
        return 0.0;
    }
    if k > m || p <= 0.0 {
        return f64::NEG_INFINITY;
    }
    if p >= 1.0 {
        return 0.0;
    }
    let ln_choose =
        |n: usize, r: usize| ln_gamma(n as f64 + 1.0) - ln_gamma(r as f64 + 1.0) - ln_gamma((n - r) as f64 + 1.0);
    let (lp, lq) = (p.ln(), (-p).ln_1p());
    // Sum the tail from k upwards with log-sum-exp. The terms rise to the mode and fall after it
    // (a Binomial is log-concave), fast when k > m·p.
    let mut terms: Vec<f64> = Vec::new();
    let mut top = f64::NEG_INFINITY;
    for j in k..=m {
        let t = ln_choose(m, j) + j as f64 * lp + (m - j) as f64 * lq;
        if t < top - cutoff && terms.last().is_some_and(|&before| t < before) {
            break;
        }
        top = top.max(t);
        terms.push(t);
    }
    let sum: f64 = terms.iter().map(|t| (t - top).exp()).sum();
    (top + sum.ln()) / std::f64::consts::LN_10
}

/// ln Γ(x) for x > 0 (Lanczos, g = 7, n = 9; relative error ~1e-15).
fn ln_gamma(x: f64) -> f64 {
    const G: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        let pi = std::f64::consts::PI;
        return (pi / (pi * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut a = G[0];
    let t = x + 7.5;
    for (i, g) in G.iter().enumerate().skip(1) {
        a += g / (x + i as f64);
    }
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

thread_local! {
    /// Each thread's buffer of projected map points, lent by [`Projections::lend`].
    static PROJECTIONS: std::cell::Cell<Vec<(u32, [f64; 2])>> = const { std::cell::Cell::new(Vec::new()) };
}

/// A thread's buffer for [`project`], lent to one verification and given back when dropped:
/// kept from one verification to the next, it is filled with zeros only when it grows. (A
/// buffer of its own for each verification was zero-filled some 50 times a query: BENCHMARKS,
/// "Zero-filled buffers and a sort that nothing needed".) A verification that borrows while
/// another holds the buffer gets an empty one.
struct Projections(Vec<(u32, [f64; 2])>);

impl Projections {
    fn lend() -> Self {
        Self(PROJECTIONS.with(std::cell::Cell::take))
    }
}

impl Drop for Projections {
    fn drop(&mut self) {
        let buf = std::mem::take(&mut self.0);
        // During the thread's own teardown there is nothing to give back to.
        let _ = PROJECTIONS.try_with(|p| p.set(buf));
    }
}

/// Map points (map px) projected into the eye frame by `to_eye`, kept when inside the field:
/// written into `buf`, which keeps its length between calls (only ever growing to `map`'s), so
/// that projections fill no buffer with zeros first ([`Projections`]).
fn project<'a>(
    map: &[[f64; 2]],
    to_eye: &Similarity,
    field: (u32, u32),
    border: f64,
    buf: &'a mut Vec<(u32, [f64; 2])>,
) -> &'a [(u32, [f64; 2])] {
    let (w, h) = (field.0 as f64 - 1.0, field.1 as f64 - 1.0);
    if buf.len() < map.len() {
        buf.resize(map.len(), (0, [0.0; 2]));
    }
    // Without a branch per point: a rotated field's box, which the map points fill, is up to
    // half outside the field, and which points are is a coin toss.
    let mut n = 0;
    for (i, &p) in map.iter().enumerate() {
        let q = to_eye.apply(p);
        buf[n] = (i as u32, q);
        n += usize::from((q[0] >= border) & (q[1] >= border) & (q[0] <= w - border) & (q[1] <= h - border));
    }
    &buf[..n]
}

/// The map side of a verification: points (map px) with optional directions (radians, NaN
/// where unknown; empty for none).
#[derive(Clone, Copy, Debug)]
pub struct MapPoints<'a> {
    /// Positions.
    pub points: &'a [[f64; 2]],
    /// Directions, one per point, or empty.
    pub directions: &'a [f64],
}

struct Gate<'a> {
    map_dirs: &'a [f64],
    rotation: f64,
    tolerance: f64,
}

impl Gate<'_> {
    fn agrees(&self, eye: &EyeFeatures, ei: usize, mi: u32) -> bool {
        let (Some(&e), Some(&m)) = (eye.directions.get(ei), self.map_dirs.get(mi as usize)) else { return true };
        if !(e.is_finite() && m.is_finite()) {
            return true;
        }
        // Within ±π by whole turns: a rounding instead of `rem_euclid` (a software `fmod`, and
        // matching asks this millions of times a second).
        let d = m + self.rotation - e;
        let d = d - std::f64::consts::TAU * (d / std::f64::consts::TAU).round();
        d.abs() <= self.tolerance
    }
}

/// Each projected map point matched to its nearest eye feature within `tol` (and agreeing in
/// direction), one map point per eye feature (the nearer wins); each eye feature taken as moved
/// by `shift` px along its own direction ([`Similarity::fit_with_shift`]; 0 for none).
/// `projected` lies inside the field, as [`project`] leaves it.
fn correspond(
    eye: &EyeFeatures,
    projected: &[(u32, [f64; 2])],
    tol: f64,
    gate: &Gate,
    shift: f64,
) -> Vec<(u32, u32, f64)> {
    let mut best: Vec<Option<(u32, f64)>> = vec![None; eye.points.len()];
    // The eye features matched, a bit each: read out in the features' order at the end, with no
    // sort (a few words for a view's 150 features).
    let mut matched = vec![0u64; eye.points.len().div_ceil(64)];
    // A feature farther than `tol + |shift|` cannot match (its residual is at least its distance
    // less the shift): within that reach, a grid's cell knows every candidate, and its nearest is
    // the triangulation's whenever that can match. So the answer is the same from the closer
    // grid, the wider one or the triangulation, whichever is the first to reach that far.
    let reach = tol + shift.abs();
    let grid = if reach <= CLOSE_PX { Some(&eye.close) } else { (reach <= NEAR_PX).then_some(&eye.reach) };
    for &(mi, q) in projected {
        // (Only the feature: its residual below is the distance that counts.)
        let nearest = match grid {
            Some(grid) => grid.nearest_squared(&eye.points, q),
            None => eye.nearest(q),
        };
        if let Some((ei, _)) = nearest {
            let d = eye.residual(ei, q, shift);
            if d <= tol && best[ei].is_none_or(|(_, bd)| d < bd) && gate.agrees(eye, ei, mi) {
                matched[ei / 64] |= 1 << (ei % 64);
                best[ei] = Some((mi, d));
            }
        }
    }
    let mut out = Vec::with_capacity(matched.iter().map(|w| w.count_ones() as usize).sum());
    for (k, &word) in matched.iter().enumerate() {
        let mut bits = word;
        while bits != 0 {
            let ei = k * 64 + bits.trailing_zeros() as usize;
            bits &= bits - 1;
            if let Some((mi, d)) = best[ei] {
                out.push((ei as u32, mi, d));
            }
        }
    }
    out
}

/// How many of `pairs` (map point, eye point) `map_to_eye` brings within √`tol2` of each other,
/// when more than `to_beat`; `None` as soon as the matches left could no longer make it so.
/// Counted in blocks, whose sums vectorise, with the bound checked between blocks.
fn inliers_beating(
    pairs: &[([f64; 2], [f64; 2])],
    map_to_eye: &Similarity,
    tol2: f64,
    to_beat: usize,
) -> Option<usize> {
    const BLOCK: usize = 16;
    let mut n = 0;
    for (i, block) in pairs.chunks(BLOCK).enumerate() {
        n += block
            .iter()
            .filter(|&&(m, e)| {
                let q = map_to_eye.apply(m);
                (q[0] - e[0]).powi(2) + (q[1] - e[1]).powi(2) <= tol2
            })
            .count();
        if n + pairs.len().saturating_sub((i + 1) * BLOCK) <= to_beat {
            return None;
        }
    }
    (n > to_beat).then_some(n)
}

/// The match tolerance of refine round `round` of `rounds`, eye px: from the search tolerance
/// down to the inlier tolerance in equal steps (the inlier tolerance alone for one round).
fn refine_tolerance(cfg: &VerifyConfig, round: usize, rounds: usize) -> f64 {
    let (wide, narrow) = (cfg.search_tolerance_px.max(cfg.inlier_tolerance_px), cfg.inlier_tolerance_px);
    if rounds <= 1 {
        return narrow;
    }
    wide + (narrow - wide) * round as f64 / (rounds - 1) as f64
}

/// Verifies the pose `initial` (eye px → map px) of the eye-point against `map` (map points near
/// the candidate location, map px).
///
/// Matches map points to eye features around the initial pose, runs RANSAC over two-point
/// samples of those matches, then rematches and refits by least squares on all matches
/// (`refine_rounds` times, the tolerance narrowing to the inlier tolerance). Returns `None` when
/// fewer than `min_inliers` remain, or when RANSAC's best model explains too few matches to be
/// worth refining ([`MIN_RANSAC_SUPPORT`]).
///
/// # Runtime
/// O(m log n + R·c) for m map points, n eye features, R RANSAC iterations over c matches.
pub fn verify(
    eye: &EyeFeatures,
    map: MapPoints,
    initial: &Similarity,
    cfg: &VerifyConfig,
    seed: u64,
) -> Option<Hypothesis> {
    let field = eye.field;
    let dirs = map.directions;
    let map = map.points;
    let gate = |t: &Similarity| Gate {
        map_dirs: dirs,
        rotation: t.angle(),
        tolerance: cfg.direction_tolerance_deg.to_radians(),
    };
    let to_eye = initial.inverse()?;
    // One buffer for every projection of this verification.
    let mut buf = Projections::lend();
    let projected = project(map, &to_eye, field, cfg.border_px, &mut buf.0);
    let matches = correspond(eye, projected, cfg.search_tolerance_px, &gate(&to_eye), 0.0);
    if matches.len() < cfg.min_inliers {
        return None;
    }
    // RANSAC: the model is the similarity map → eye of two sampled matches.
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let tol2 = cfg.inlier_tolerance_px.powi(2);
    // The matches' points side by side, read in order by every model's count.
    let pairs: Vec<([f64; 2], [f64; 2])> =
        matches.iter().map(|&(ei, mi, _)| (map[mi as usize], eye.points[ei as usize])).collect();
    let mut best = to_eye;
    let mut best_n = inliers_beating(&pairs, &to_eye, tol2, 0).unwrap_or(0);
    for _ in 0..cfg.ransac_iterations {
        if best_n == pairs.len() {
            // Every match explained: no model can do better, and the generator is this call's.
            break;
        }
        let i = rng.random_range(0..matches.len());
        let j = rng.random_range(0..matches.len());
        if i == j {
            continue;
        }
        let (a, b) = (matches[i], matches[j]);
        let Some(t) = Similarity::from_pairs(
            map[a.1 as usize],
            map[b.1 as usize],
            eye.points[a.0 as usize],
            eye.points[b.0 as usize],
        ) else {
            continue;
        };
        // Poses far from the basis's are not this candidate.
        if (t.scale() / to_eye.scale() - 1.0).abs() > 0.05 {
            continue;
        }
        if let Some(n) = inliers_beating(&pairs, &t, tol2, best_n) {
            best_n = n;
            best = t;
        }
    }
    // (Without RANSAC, the count is the initial pose's alone, which may be right only near its
    // basis: refinement is what carries it across the field.)
    if cfg.ransac_iterations > 0 && (best_n as f64) < MIN_RANSAC_SUPPORT * cfg.min_inliers as f64 {
        return None;
    }
    // Rematch, refit on all matches, repeat with a narrower tolerance.
    let mut current = best.inverse()?;
    let rounds = cfg.refine_rounds.max(1);
    for round in 0..rounds {
        let to_eye = current.inverse()?;
        let projected = project(map, &to_eye, field, cfg.border_px, &mut buf.0);
        let inliers = correspond(eye, projected, refine_tolerance(cfg, round, rounds), &gate(&to_eye), 0.0);
        if inliers.len() < cfg.min_inliers {
            return None;
        }
        let src: Vec<[f64; 2]> = inliers.iter().map(|m| eye.points[m.0 as usize]).collect();
        let dst: Vec<[f64; 2]> = inliers.iter().map(|m| map[m.1 as usize]).collect();
        current = Similarity::fit(&src, &dst)?;
    }
    let to_eye = current.inverse()?;
    let projected = project(map, &to_eye, field, cfg.border_px, &mut buf.0);
    let inliers = correspond(eye, projected, cfg.inlier_tolerance_px, &gate(&to_eye), 0.0);
    if inliers.len() < cfg.min_inliers {
        return None;
    }
    let tested = projected.len();
    let chance = chance_log10(inliers.len(), tested, model_chance_rate(eye, cfg));
    // The pose reported: the same inliers refitted with their corners' shift along the bisectors,
    // then matched once more under that pose and shift and refitted (the decision's inliers are
    // not chosen with the shift: the extra freedom would let wrong poses gather more of them).
    let fit = |pairs: &[(u32, u32, f64)]| {
        let src: Vec<[f64; 2]> = pairs.iter().map(|m| map[m.1 as usize]).collect();
        let dst: Vec<[f64; 2]> = pairs.iter().map(|m| eye.points[m.0 as usize]).collect();
        let dirs: Vec<[f64; 2]> = pairs.iter().map(|m| eye.units[m.0 as usize]).collect();
        Similarity::fit_with_shift(&src, &dst, &dirs, cfg.shift_ridge)
    };
    let (mut polished_to_eye, mut shift_px) = fit(&inliers).unwrap_or((to_eye, 0.0));
    let projected_polished = project(map, &polished_to_eye, field, cfg.border_px, &mut buf.0);
    let rematched = correspond(eye, projected_polished, cfg.inlier_tolerance_px, &gate(&polished_to_eye), shift_px);
    if rematched.len() >= inliers.len() {
        if let Some(refit) = fit(&rematched) {
            (polished_to_eye, shift_px) = refit;
        }
    }
    // Last, the pose refitted on the matches that lie closest to it: at the inlier tolerance, a
    // corner that blur or a neighbouring edge has pulled aside still counts as a match, and in a
    // weak pose a few such corners weigh on the fit.
    if let Some(tol) = cfg.polish_tolerance_px.filter(|&t| t < cfg.inlier_tolerance_px) {
        let projected_polished = project(map, &polished_to_eye, field, cfg.border_px, &mut buf.0);
        let closest = correspond(eye, projected_polished, tol, &gate(&polished_to_eye), shift_px);
        if closest.len() >= cfg.min_inliers {
            if let Some(refit) = fit(&closest) {
                (polished_to_eye, shift_px) = refit;
            }
        }
    }
    let (transform, polished_to_eye) = match polished_to_eye.inverse() {
        Some(t) => (t, polished_to_eye),
        None => (current, to_eye),
    };
    let sq: f64 = inliers
        .iter()
        .map(|m| eye.residual(m.0 as usize, polished_to_eye.apply(map[m.1 as usize]), shift_px).powi(2))
        .sum();
    Some(Hypothesis {
        transform,
        inliers: inliers.iter().map(|m| (m.0, m.1)).collect(),
        residuals_px: inliers.iter().map(|m| m.2).collect(),
        tested,
        rms_px: (sq / inliers.len() as f64).sqrt(),
        shift_px,
        chance_log10: chance,
    })
}

/// Which eye features the map points under `transform` (eye px → map px; the features taken as
/// moved `shift_px` along their bisectors, as [`Hypothesis::shift_px`]) land on, within `tol` eye
/// px and agreeing in direction: one flag per eye feature. Two poses' supports are compared on
/// these (the caller's ambiguity test).
pub fn explained(
    eye: &EyeFeatures,
    map: MapPoints,
    transform: &Similarity,
    shift_px: f64,
    tol: f64,
    cfg: &VerifyConfig,
) -> Vec<bool> {
    let mut flags = vec![false; eye.points.len()];
    let Some(to_eye) = transform.inverse() else { return flags };
    let gate = Gate {
        map_dirs: map.directions,
        rotation: to_eye.angle(),
        tolerance: cfg.direction_tolerance_deg.to_radians(),
    };
    let mut buf = Projections::lend();
    let projected = project(map.points, &to_eye, eye.field, cfg.border_px, &mut buf.0);
    for (ei, _, _) in correspond(eye, projected, tol, &gate, shift_px) {
        flags[ei as usize] = true;
    }
    flags
}

/// Of the map points (map px) that `transform` (eye px → map px) lays inside the eye-point's
/// field, at least `border_px` from its sides, how many land where the eye-point has no feature
/// within reach of matching (5 px, [`EyeFeatures::nearest_within_reach`]) — holes — and of how
/// many. A pose that lays structure where the view shows none is wrong there, however much it
/// explains elsewhere.
///
/// ```
/// use waferloc_verify::{holes, EyeFeatures, Similarity};
/// let eye = EyeFeatures::new(vec![[20.0, 20.0], [40.0, 40.0], [60.0, 60.0]], (100, 100)).unwrap();
/// let identity = Similarity { a: 1.0, b: 0.0, tx: 0.0, ty: 0.0 };
/// // Two map points on features, one 20 px from any, one outside the border.
/// let map = [[21.0, 20.0], [40.0, 42.0], [80.0, 20.0], [2.0, 50.0]];
/// assert_eq!(holes(&eye, &map, &identity, 8.0), (1, 3));
/// ```
pub fn holes(eye: &EyeFeatures, map_points: &[[f64; 2]], transform: &Similarity, border_px: f64) -> (usize, usize) {
    let Some(to_eye) = transform.inverse() else { return (0, 0) };
    let mut buf = Projections::lend();
    let inside = project(map_points, &to_eye, eye.field, border_px, &mut buf.0);
    let holes = inside.iter().filter(|&&(_, q)| eye.nearest_within_reach(q).is_none()).count();
    (holes, inside.len())
}

/// The chance that a map point lands on an eye feature at a *wrong* pose near `transform`,
/// measured rather than modelled: the pose is shifted in the eye frame by 24 vectors (8
/// directions × 4, 9 and 16 px) and the matches each shifted pose finds are counted. Structured
/// content — lines, rows, grids — matches itself far more often than scattered points would,
/// and this rate says by how much; use the larger of it and the density model in
/// [`chance_log10`].
///
/// # Runtime
/// 24 × O(m log n).
pub fn local_chance_rate(eye: &EyeFeatures, map: MapPoints, transform: &Similarity, cfg: &VerifyConfig) -> f64 {
    let Some(to_eye) = transform.inverse() else { return 1.0 };
    let gate = Gate {
        map_dirs: map.directions,
        rotation: to_eye.angle(),
        tolerance: cfg.direction_tolerance_deg.to_radians(),
    };
    let (mut matched, mut tested) = (0usize, 0usize);
    let mut buf = Projections::lend();
    for radius in [4.0, 9.0, 16.0] {
        for k in 0..8 {
            let t = k as f64 * std::f64::consts::FRAC_PI_4 + radius * 0.1;
            let shifted = Similarity { tx: to_eye.tx + radius * t.cos(), ty: to_eye.ty + radius * t.sin(), ..to_eye };
            let projected = project(map.points, &shifted, eye.field, cfg.border_px, &mut buf.0);
            tested += projected.len();
            matched += correspond(eye, projected, cfg.inlier_tolerance_px, &gate, 0.0).len();
        }
    }
    if tested == 0 {
        return 1.0;
    }
    matched as f64 / tested as f64
}

/// The density model's chance that one projected map point lands within the inlier tolerance of
/// some eye feature: `1 − exp(−ρ·π·τ²)`.
pub fn model_chance_rate(eye: &EyeFeatures, cfg: &VerifyConfig) -> f64 {
    1.0 - (-eye.density() * std::f64::consts::PI * cfg.inlier_tolerance_px.powi(2)).exp()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg_points(n: usize, seed: u64, side: f64) -> Vec<[f64; 2]> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| [rng.random_range(0.0..side), rng.random_range(0.0..side)]).collect()
    }

    #[test]
    fn ransac_counts_stop_only_when_they_cannot_win() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let tol2 = 1.0;
        for n in [0usize, 1, 15, 16, 17, 40, 100] {
            // Pairs that a pose near the identity brings within the tolerance about half the time.
            let pairs: Vec<([f64; 2], [f64; 2])> = (0..n)
                .map(|_| {
                    let m = [rng.random_range(0.0..200.0), rng.random_range(0.0..200.0)];
                    (m, [m[0] + rng.random_range(-1.4..1.4), m[1] + rng.random_range(-1.4..1.4)])
                })
                .collect();
            for _ in 0..20 {
                let t = Similarity {
                    a: 1.0 + rng.random_range(-0.003..0.003),
                    b: rng.random_range(-0.003..0.003),
                    tx: rng.random_range(-0.5..0.5),
                    ty: rng.random_range(-0.5..0.5),
                };
                let count = pairs
                    .iter()
                    .filter(|&&(m, e)| {
                        let q = t.apply(m);
                        (q[0] - e[0]).powi(2) + (q[1] - e[1]).powi(2) <= tol2
                    })
                    .count();
                for to_beat in [0, count.saturating_sub(1), count, count + 1, n] {
                    let got = inliers_beating(&pairs, &t, tol2, to_beat);
                    assert_eq!(got, (count > to_beat).then_some(count), "n {n}, count {count}, to beat {to_beat}");
                }
            }
        }
    }

    #[test]
    fn points_that_cannot_be_triangulated_are_refused_up_front() {
        for bad in [f64::NAN, f64::INFINITY, -1e70, 1e-300] {
            assert_eq!(EyeFeatures::new(vec![[1.0, 2.0], [bad, 3.0]], (10, 10)).err(), Some(VerifyError::BadPoint));
        }
        // The triangulation, built at the first look-up, answers like brute force.
        let eye = EyeFeatures::new(vec![[1.0, 2.0], [0.0, 7.5], [-3.0, 1e6]], (10, 10)).unwrap();
        assert_eq!(eye.nearest([0.5, 6.0]).map(|(i, _)| i), Some(1));
        assert_eq!(eye.nearest([0.5, 6.0]), brute_force_nearest(eye.points(), [0.5, 6.0]));
    }

    #[test]
    fn voronoi_nearest_matches_brute_force() {
        for &n in &[1usize, 2, 10, 200, 2000] {
            let pts = lcg_points(n, n as u64, 256.0);
            let eye = EyeFeatures::new(pts.clone(), (256, 256)).unwrap();
            for q in lcg_points(300, 99, 300.0) {
                let (a, da) = eye.nearest(q).unwrap();
                let (b, db) = brute_force_nearest(&pts, q).unwrap();
                assert!((da - db).abs() < 1e-9, "n={n} q={q:?} {a} {b}");
            }
        }
    }

    #[test]
    fn matching_through_the_reach_grid_finds_what_brute_force_finds() {
        // Matches looked up in the close grid (to 2 px), the wide one (to 5 px) or the
        // triangulation (beyond) equal those of brute-force nearest neighbours, at the tolerances
        // verification uses, with corners shifted along their bisectors, and at each grid's edge.
        let pts = lcg_points(150, 5, 256.0);
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let dirs: Vec<f64> = (0..pts.len()).map(|_| rng.random_range(-3.1..3.1)).collect();
        let eye = EyeFeatures::new(pts.clone(), (256, 256)).unwrap().with_directions(dirs);
        let projected: Vec<(u32, [f64; 2])> =
            lcg_points(2000, 7, 255.0).into_iter().enumerate().map(|(i, q)| (i as u32, q)).collect();
        let gate = Gate { map_dirs: &[], rotation: 0.0, tolerance: 1.0 };
        let cases = [(3.0, 0.0), (2.0, 0.8), (1.0, -1.5), (1.0, 0.0), (4.5, 0.5), (6.0, 0.0)];
        let edges = [(2.0, 0.0), (1.5, -0.5), (0.5, 1.2), (2.0, 0.01), (5.0, 0.0)];
        for (tol, shift) in cases.into_iter().chain(edges) {
            let mut want: Vec<Option<(u32, f64)>> = vec![None; pts.len()];
            for &(mi, q) in &projected {
                let (ei, _) = brute_force_nearest(&pts, q).unwrap();
                let d = eye.residual(ei, q, shift);
                if d <= tol && want[ei].is_none_or(|(_, bd)| d < bd) {
                    want[ei] = Some((mi, d));
                }
            }
            let want: Vec<(u32, u32, f64)> =
                want.iter().enumerate().filter_map(|(ei, b)| b.map(|(mi, d)| (ei as u32, mi, d))).collect();
            let got = correspond(&eye, &projected, tol, &gate, shift);
            assert!(!want.is_empty(), "tol {tol}: no matches to compare");
            assert_eq!(got, want, "tol {tol}, shift {shift}");
        }
    }

    #[test]
    fn the_direction_gate_measures_angles_by_whole_turns() {
        // The gate's angle between a map direction turned by the pose and an eye direction, as
        // `rem_euclid` measures it, for angles of any size; none near the tolerance, where the
        // two roundings could differ.
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let mut tested = 0;
        for _ in 0..20_000 {
            let (e, m, rotation) =
                (rng.random_range(-7.0..7.0), rng.random_range(-7.0..7.0), rng.random_range(-3.2..3.2));
            let tolerance = rng.random_range(0.1..3.0);
            let pi = std::f64::consts::PI;
            let want = ((m + rotation - e + 3.0 * pi).rem_euclid(std::f64::consts::TAU) - pi).abs();
            if (want - tolerance).abs() < 1e-9 {
                continue;
            }
            let eye = EyeFeatures::new(vec![[5.0, 5.0]], (10, 10)).unwrap().with_directions(vec![e]);
            let map_dirs = [m];
            let gate = Gate { map_dirs: &map_dirs, rotation, tolerance };
            assert_eq!(gate.agrees(&eye, 0, 0), want <= tolerance, "e {e}, m {m}, rotation {rotation}");
            tested += 1;
        }
        assert!(tested > 19_000);
    }

    #[test]
    fn explained_flags_the_features_a_pose_lays_map_points_on() {
        // Half the map's points seen in the eye (the rest are eye noise): at the true pose
        // exactly the seen ones are explained; moved 6 px, next to none.
        let truth = Similarity { a: 0.95, b: -0.1, tx: 30.0, ty: 50.0 };
        let map = lcg_points(300, 21, 400.0);
        let to_eye = truth.inverse().unwrap();
        let mut eye_pts = Vec::new();
        let mut seen = Vec::new();
        for (i, &m) in map.iter().enumerate() {
            let q = to_eye.apply(m);
            if i % 2 == 0 && q[0] > 4.0 && q[1] > 4.0 && q[0] < 251.0 && q[1] < 251.0 {
                eye_pts.push(q);
                seen.push(true);
            }
        }
        for q in lcg_points(40, 22, 256.0) {
            eye_pts.push(q);
            seen.push(false);
        }
        let eye = EyeFeatures::new(eye_pts, (256, 256)).unwrap();
        let side = MapPoints { points: &map, directions: &[] };
        let cfg = VerifyConfig::default();
        let at_truth = explained(&eye, side, &truth, 0.0, 1.0, &cfg);
        let agree = at_truth.iter().zip(&seen).filter(|(a, b)| a == b).count();
        // A noise point may fall within 1 px of an unseen map point by chance.
        assert!(agree + 3 >= seen.len(), "{agree} of {} agree", seen.len());
        assert!(seen.iter().zip(&at_truth).all(|(s, a)| !s || *a), "a seen feature not explained");
        let moved = Similarity { tx: truth.tx + 6.0, ..truth };
        let off = explained(&eye, side, &moved, 0.0, 1.0, &cfg).iter().filter(|&&f| f).count();
        assert!(off * 10 < seen.iter().filter(|&&s| s).count(), "{off} explained 6 px off");
    }

    proptest::proptest! {
        /// Stopping where the tail's terms no longer count gives the whole sum's bits.
        #[test]
        fn the_binomial_tail_stops_early_without_changing_a_bit(k in 0usize..400, m in 0usize..3000, p in 1e-6f64..0.999) {
            proptest::prop_assert_eq!(chance_log10(k, m, p).to_bits(), binomial_tail_log10(k, m, p, f64::INFINITY).to_bits());
        }
    }

    #[test]
    fn binomial_tail_is_right() {
        // P[X ≥ 1] for Binomial(10, 0.1) = 1 − 0.9^10.
        let want = (1.0 - 0.9f64.powi(10)).log10();
        assert!((chance_log10(1, 10, 0.1) - want).abs() < 1e-9);
        assert!((chance_log10(10, 10, 0.5) - 0.5f64.powi(10).log10()).abs() < 1e-9);
        assert_eq!(chance_log10(11, 10, 0.5), f64::NEG_INFINITY);
        assert!(chance_log10(40, 5000, 0.001) < -10.0);
    }

    #[test]
    fn the_pose_reported_rests_on_the_closest_matches() {
        // Every fifth eye corner pulled 0.8 px to the right, as blur or a neighbouring edge pulls
        // a corner aside: within the inlier tolerance, so they stay matches, but the refit on the
        // matches within the polish tolerance leaves them out.
        let truth = Similarity { a: 0.9, b: 0.2, tx: 40.0, ty: 70.0 };
        let map = lcg_points(400, 11, 400.0);
        let to_eye = truth.inverse().unwrap();
        let eye_pts: Vec<[f64; 2]> = map
            .iter()
            .map(|&m| to_eye.apply(m))
            .filter(|p| p[0] > 4.0 && p[1] > 4.0 && p[0] < 252.0 && p[1] < 252.0)
            .enumerate()
            .map(|(i, p)| if i % 5 == 0 { [p[0] + 0.8, p[1]] } else { p })
            .collect();
        assert!(eye_pts.len() >= 40, "{} eye points", eye_pts.len());
        let eye = EyeFeatures::new(eye_pts, (256, 256)).unwrap();
        let side = MapPoints { points: &map, directions: &[] };
        let error = |cfg: &VerifyConfig| {
            let h = verify(&eye, side, &truth, cfg, 1).unwrap();
            let c = [127.5, 127.5];
            let (p, q) = (h.transform.apply(c), truth.apply(c));
            ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt()
        };
        let polished = error(&VerifyConfig::default());
        let unpolished = error(&VerifyConfig { polish_tolerance_px: None, ..VerifyConfig::default() });
        assert!(polished < 0.02, "{polished} px");
        assert!(unpolished > 0.1, "{unpolished} px");
    }

    #[test]
    fn recovers_a_pose_from_a_rough_start() {
        let truth = Similarity { a: 1.1 * 0.6f64.cos(), b: 1.1 * 0.6f64.sin(), tx: 500.0, ty: 300.0 };
        let eye_pts = lcg_points(120, 5, 256.0);
        let map: Vec<[f64; 2]> = eye_pts.iter().map(|&p| truth.apply(p)).chain(lcg_points(50, 6, 900.0)).collect();
        let eye = EyeFeatures::new(eye_pts, (256, 256)).unwrap();
        let rough = Similarity { tx: truth.tx + 1.2, ty: truth.ty - 0.8, a: truth.a * 1.004, ..truth };
        let h = verify(&eye, MapPoints { points: &map, directions: &[] }, &rough, &VerifyConfig::default(), 1).unwrap();
        assert!(h.inliers.len() >= 110, "{}", h.inliers.len());
        assert!((h.transform.tx - truth.tx).abs() < 1e-6 && (h.transform.a - truth.a).abs() < 1e-9);
        assert!(h.chance_log10 < -50.0);
    }

    #[test]
    fn refinement_reaches_beyond_the_cluster_a_rough_pose_fits() {
        // The start is right at the field's corner (0, 0) and 2 % too large: within 1 px of the
        // truth only near that corner, up to 5 px off at the far one.
        let truth = Similarity { a: 0.9 * 1.2f64.cos(), b: 0.9 * 1.2f64.sin(), tx: 800.0, ty: 200.0 };
        let eye_pts = lcg_points(150, 11, 256.0);
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let map: Vec<[f64; 2]> = eye_pts
            .iter()
            .map(|&p| {
                let q = truth.apply(p);
                [q[0] + rng.random_range(-0.3..0.3), q[1] + rng.random_range(-0.3..0.3)]
            })
            .collect();
        let eye = EyeFeatures::new(eye_pts, (256, 256)).unwrap();
        let rough = Similarity { a: truth.a * 1.02, b: truth.b * 1.02, ..truth };
        let cfg = VerifyConfig { ransac_iterations: 0, ..VerifyConfig::default() };
        let h = verify(&eye, MapPoints { points: &map, directions: &[] }, &rough, &cfg, 1).unwrap();
        assert!(h.inliers.len() >= 140, "{} inliers", h.inliers.len());
        assert!((h.transform.scale() / truth.scale() - 1.0).abs() < 0.002, "scale {}", h.transform.scale());
        assert!(refine_tolerance(&cfg, 0, 3) == 3.0 && refine_tolerance(&cfg, 2, 3) == 1.0);
        assert!(refine_tolerance(&cfg, 0, 1) == 1.0);
        // With RANSAC, its two-point models from matches across the field find the scale, and
        // the pose is refined however few features the rough start explains at the inlier
        // tolerance ([`MIN_RANSAC_SUPPORT`]).
        let with_ransac = VerifyConfig::default();
        let h = verify(&eye, MapPoints { points: &map, directions: &[] }, &rough, &with_ransac, 1).unwrap();
        assert!(h.inliers.len() >= 135, "{} inliers with RANSAC", h.inliers.len());
    }

    #[test]
    fn the_pose_reported_leaves_out_a_shift_of_the_corners_along_their_bisectors() {
        // Four rectangles' corners, every eye corner moved 0.6 px into its arms (as blur does): a
        // plain fit reads that as the view being smaller.
        let truth = Similarity { a: 1.1 * 0.3f64.cos(), b: 1.1 * 0.3f64.sin(), tx: 400.0, ty: 100.0 };
        let mut eye_pts = Vec::new();
        let mut dirs = Vec::new();
        for (cx, cy) in [(70.0, 70.0), (186.0, 72.0), (72.0, 186.0), (184.0, 184.0)] {
            for (sx, sy) in [(-1.0f64, -1.0f64), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
                eye_pts.push([cx + 50.0 * sx, cy + 40.0 * sy]);
                dirs.push((-sy).atan2(-sx)); // into the rectangle: towards its arms
            }
        }
        let map: Vec<[f64; 2]> = eye_pts.iter().map(|&p| truth.apply(p)).collect();
        let moved: Vec<[f64; 2]> =
            eye_pts.iter().zip(&dirs).map(|(p, d)| [p[0] + 0.6 * d.cos(), p[1] + 0.6 * d.sin()]).collect();
        let eye = EyeFeatures::new(moved, (256, 256)).unwrap().with_directions(dirs);
        let cfg = VerifyConfig { min_inliers: 8, ..VerifyConfig::default() };
        let h = verify(&eye, MapPoints { points: &map, directions: &[] }, &truth, &cfg, 1).unwrap();
        assert_eq!(h.inliers.len(), 16);
        // The ridge holds the shift a little short of 0.6 px: it and scale are alike here.
        assert!((h.shift_px - 0.6).abs() < 0.1, "shift {}", h.shift_px);
        assert!((h.transform.scale() / truth.scale() - 1.0).abs() < 1e-3, "scale {}", h.transform.scale());
        assert!(h.rms_px < 0.05, "rms {}", h.rms_px);
        // With the shift held at 0, the scale takes the corners' shift in.
        let plain = verify(
            &eye,
            MapPoints { points: &map, directions: &[] },
            &truth,
            &VerifyConfig { shift_ridge: 1e12, ..cfg },
            1,
        )
        .unwrap();
        assert!(plain.transform.scale() / truth.scale() - 1.0 > 0.002, "scale {}", plain.transform.scale());
    }

    #[test]
    fn random_points_do_not_verify() {
        let eye = EyeFeatures::new(lcg_points(120, 7, 256.0), (256, 256)).unwrap();
        let map = lcg_points(300, 8, 400.0);
        let start = Similarity { tx: 50.0, ty: 50.0, ..Similarity::IDENTITY };
        if let Some(h) = verify(&eye, MapPoints { points: &map, directions: &[] }, &start, &VerifyConfig::default(), 1)
        {
            assert!(h.chance_log10 > -3.0, "{h:?}");
        }
    }

    #[test]
    fn holes_are_the_map_points_laid_where_the_eye_point_shows_nothing() {
        // Features every 10 px over the left half of a 100-px field; map points every 10 px over
        // all of it, moved (30, 40) on the map.
        let grid = |x_end: f64| -> Vec<[f64; 2]> {
            (0..10)
                .flat_map(|j| (0..10).map(move |i| [5.0 + 10.0 * i as f64, 5.0 + 10.0 * j as f64]))
                .filter(|p| p[0] < x_end)
                .collect()
        };
        let eye = EyeFeatures::new(grid(50.0), (100, 100)).unwrap();
        let eye_to_map = Similarity { a: 1.0, b: 0.0, tx: 30.0, ty: 40.0 };
        let map: Vec<[f64; 2]> = grid(100.0).iter().map(|&p| eye_to_map.apply(p)).collect();
        // 8 × 8 points lie inside the border (x and y from 15 to 85); those with x ≥ 55 are holes.
        assert_eq!(holes(&eye, &map, &eye_to_map, 8.0), (4 * 8, 8 * 8));
        // Laid 2 px off, every point still has a feature within reach; off the field, none counts.
        assert_eq!(holes(&eye, &map, &Similarity { tx: 32.0, ..eye_to_map }, 8.0).0, 4 * 8);
        assert_eq!(holes(&eye, &map, &Similarity { tx: 1000.0, ..eye_to_map }, 8.0), (0, 0));
    }
}

//! Localization: features → bases → votes → verification → decision.

use serde::{Deserialize, Serialize};
use waferloc_features::{
    blur_sigma_px, blur_sigma_px_of, deconvolve, detect_corners, edge_samples, edge_samples_of, Corner, DetectorConfig,
    EdgeConfig, EdgeRaster, GrayImage, SmoothedGradient,
};
use waferloc_hash::{select_bases, HashIndex, Vote, VoteConfig, VoteStats};
use waferloc_quadtree::Region;
use waferloc_verify::{
    chance_log10, explained, fit_precision, holes, local_chance_rate, model_chance_rate, verify, Coverage, EyeFeatures,
    Hypothesis, MapPoints, Similarity, VerifyConfig,
};

use crate::edges::{corners_on_edges, EyeEdges, FIRM_ANCHOR_WEIGHT, REFINE_ANCHOR_WEIGHT};
use crate::map::WaferMap;
use crate::pool::{PoolEntry, PosePool};
use crate::shifts::{frequent_displacements, period_repeats, recurring_shifts, PointGrid, REPEAT_PX};
use crate::Error;

/// How the localizer works. Defaults are the tuned ones of the standard benchmark.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LocalizerConfig {
    /// Corner detection in the eye-point. The default is the map's detector
    /// ([`DetectorConfig::default`]) taking corners down to half its least response
    /// ([`EYE_MIN_STRENGTH`]); [`LocalizerConfig::firm_corners_per_cell`] says where the fainter
    /// ones are kept.
    pub detector: DetectorConfig,
    /// In a cell of the detector (`detector.cell_px`) that holds at least this many corners of
    /// the map's least response (its detector's `min_strength`, 0.12 by default), the
    /// eye-point's fainter corners are dropped: they serve where the view is sparse (pads, marks,
    /// a blurred or faint layer), and elsewhere cost time. 0 drops them everywhere. Default 5
    /// (`docs/BENCHMARKS.md`, "Fainter corners where the eye-point is sparse").
    #[serde(default = "default_firm_corners_per_cell")]
    pub firm_corners_per_cell: usize,
    /// Voting.
    pub vote: VoteConfig,
    /// Verification.
    pub verify: VerifyConfig,
    /// Bases tried, at most (1–8 in the paper's sense; each is voted the way round the index
    /// stores its counterpart, both ways when its class is its own reverse's). Default 8.
    pub max_bases: usize,
    /// Accept a pose when log10 of its expected number of false alarms is at most this.
    /// Default −30: the Binomial chance model is optimistic on Manhattan layouts, whose
    /// rectangles match themselves turned by 180°; the eval shows where hits and false alarms lie.
    pub max_false_alarm_log10: f64,
    /// Hypotheses counted per verification in the false-alarm budget (the freedom RANSAC and
    /// refitting add). Default 20.
    pub hypotheses_per_verification: f64,
    /// A second distinct pose whose inliers reach this fraction of the best's makes the answer
    /// ambiguous. Default 0.85.
    pub ambiguity_ratio: f64,
    /// A rival pose that would make the answer ambiguous is ruled out when the eye features only
    /// the best pose explains are too many to be accidents of its map points, were the rival
    /// right: log10 of that chance (Binomial, at the best pose's measured chance rate, less
    /// log10 of the number of rivals) at most this, while the features only the rival explains
    /// could be accidents of its own (chance above 1 %). A row of pads shifted by its pitch
    /// explains the pads but not the traces that leave them, and its map's traces fall where
    /// the view has none; a lattice shift of a pure array explains what the best does, and stays.
    /// Default −6; `None`: every rival counts.
    #[serde(default = "default_ambiguity_settle_log10")]
    pub ambiguity_settle_log10: Option<f64>,
    /// Poses whose centres differ by more than this are distinct, map px. Default 3.
    pub distinct_px: f64,
    /// Screening: when above 0, each vote returns up to this many candidates, each is scored by
    /// how many map points its pose brings within `verify.search_tolerance_px` of an eye feature
    /// (a bitmap look-up per point), and only the best `vote.max_candidates` of them (and none
    /// below 85 % of the best's count) are verified. Votes alone rank the true basis among many
    /// look-alikes on a repetitive layout; screening buys hits with time (`docs/BENCHMARKS.md`).
    /// Default 0: candidates in vote order.
    #[serde(default)]
    pub screened_candidates: usize,
    /// Pose pooling: each vote's best `pooled_candidates` (by votes) are kept with the pose they
    /// imply, and after each basis the `pooled_verifications` poses that the most bases agree on
    /// (at least two, by their summed votes) are verified too. 0 verifications: off.
    #[serde(default)]
    pub pooled_candidates: usize,
    /// See `pooled_candidates`.
    #[serde(default)]
    pub pooled_verifications: usize,
    /// Stop early once a pose has been accepted with log10 false alarms at most this, explaining
    /// at least `early_stop_explained` of the eye-point's corners. Default −60.
    pub early_stop_log10: f64,
    /// See `early_stop_log10`: the share of the eye-point's corners that a pose must explain
    /// (as inliers) to end the search. A shifted copy of repeated structure can pass the chance
    /// test while explaining only part of the view, and a later basis may find the pose that
    /// explains it all. Default 0.3: with a half, a quick-gate eye-point voted 5.5 bases on
    /// average, with 0.3 4.3, with the same hits (`docs/BENCHMARKS.md`, "Earlier stops").
    #[serde(default = "default_early_stop_explained")]
    pub early_stop_explained: f64,
    /// Edge samples of the eye-point, for the edge evidence (the map's `MapConfig::edges` should
    /// be the same). Edge evidence needs a map built from pixels (`WaferMap::edges`).
    #[serde(default)]
    pub edges: EdgeConfig,
    /// Edge screening: each vote's best this many candidates (by votes) are scored by how many
    /// of the eye-point's edge samples their two-point pose lays on a map edge of the same
    /// direction, and the best of them is verified as well (when vote order leaves it out): the
    /// edges see the whole field, where the vote sees a basis's neighbourhood; only until a pose
    /// is found. 0: off. Default 100.
    #[serde(default = "default_edge_screened_candidates")]
    pub edge_screened_candidates: usize,
    /// Edge rescue: a pose whose corners alone reach log10 expected false alarms at most this,
    /// but not `max_false_alarm_log10`, is accepted when its corners and edges together do (the
    /// edges' chance, measured against wrong poses, is added to the corners'). Such poses rest on
    /// few corners; the edge refinement (`edge_refinement`) makes them as accurate as the rest
    /// (`docs/BENCHMARKS.md`, "Poses refined on the edges"). The edges count only where they
    /// agree better at the pose than at the same pose moved a few px, as a repeating layout's
    /// do not. Default −8; `None`: edges never decide.
    #[serde(default = "default_edge_rescue_log10")]
    pub edge_rescue_log10: Option<f64>,
    /// The part of a pose's error that its inliers share and no number of them averages away,
    /// as standard deviations added in quadrature to the fit's own in `Found::center_sd_px`
    /// (map px) and `Found::scale_sd`: a layer's misregistration moves all its corners together,
    /// blur and line-width bias move them along their bisectors. The fit's own part is the corner
    /// fit's, which the edge refinement improves on, so this part is calibrated on the standard
    /// run: default 0.10 px and 0.0001, with which 95 % of its hits' centres lie within the
    /// predicted 95 % bound, and 97 % of their scales (`docs/BENCHMARKS.md`, "Predicted
    /// precision").
    #[serde(default = "default_shared_error")]
    pub shared_error: SharedError,
    /// An eye-point out of focus is sharpened before its corners and edges are read (never the
    /// map): when its edges' blur ([`waferloc_features::blur_sigma_px`]) is at least
    /// `min_blur_px`, it is deconvolved by a Gaussian of that σ times `psf_scale`
    /// ([`waferloc_features::deconvolve`]). Out of focus, a view loses the corners of thin lines
    /// and narrow gaps first; sharpening gives some of them back (`docs/BENCHMARKS.md`,
    /// "Sharpening blurred eye-points", "Blurred eye-points deconvolved"). Default: from 0.7 px,
    /// σ × 1.15, 3 rounds; `None`: off.
    #[serde(default = "default_eye_sharpening")]
    pub eye_sharpening: Option<Sharpening>,
    /// The pose found is refined last on the eye-point's edges, laid across the map's edges
    /// (the corner matches holding what parallel edges leave free): edges are many, and
    /// unmoved by the blur that shifts corners along their bisectors. Needs a map built from
    /// pixels. Default true.
    #[serde(default = "default_edge_refinement")]
    pub edge_refinement: bool,
    /// A pose whose refinement on the edges moves its corner matches more than this many times
    /// as far (RMS) as the corners' own fit, even when refined again with the corners held five
    /// times as firmly, is no answer: corners and edges disagree, as where a periodic structure
    /// or a changed layer misleads one of them. Nearer, the refined pose is the answer. Moves
    /// under 0.05 px RMS never disagree: a noiseless view's corners fit to far less than that.
    /// Default 4: at 1.3 (before 2026-12-21) the check refused 0.3–0.7 % of the locatable views
    /// on each seed, nearly all of them at the truth, and no false alarm came back without it
    /// (`docs/BENCHMARKS.md`, "Poses refined on the edges", "Edges that disagree a little").
    #[serde(default = "default_edge_disagreement_ratio")]
    pub edge_disagreement_ratio: f64,
}

fn default_ambiguity_settle_log10() -> Option<f64> {
    Some(-6.0)
}

fn default_firm_corners_per_cell() -> usize {
    5
}

fn default_early_stop_explained() -> f64 {
    0.3
}

fn default_edge_disagreement_ratio() -> f64 {
    4.0
}

fn default_edge_refinement() -> bool {
    true
}

fn default_edge_rescue_log10() -> Option<f64> {
    Some(-8.0)
}

/// Blur beyond this is sharpened as this much, eye px: an estimate of a view without edges worth
/// the name (noise, a blank area) may come out large.
const MAX_SHARPENED_BLUR_PX: f32 = 3.0;

/// The most rounds of deconvolution a config may ask for: each costs two blurs of the field.
const MAX_SHARPENING_ITERATIONS: usize = 50;

/// See [`LocalizerConfig::eye_sharpening`]: Richardson–Lucy deconvolution by a Gaussian of the
/// eye-point's own blur.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Sharpening {
    /// Eye-points whose edges are blurred less than this are left as they are, eye px.
    pub min_blur_px: f64,
    /// The point-spread function's σ, as a multiple of the measured blur: the estimate reads low
    /// where thin lines and narrow gaps pull it down.
    pub psf_scale: f64,
    /// Rounds of (over-relaxed) Richardson–Lucy, 1–50.
    pub iterations: usize,
}

fn default_eye_sharpening() -> Option<Sharpening> {
    Some(Sharpening { min_blur_px: 0.7, psf_scale: 1.15, iterations: 3 })
}

/// See [`LocalizerConfig::shared_error`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SharedError {
    /// Of the centre, radially, map px.
    pub center_px: f64,
    /// Of the relative scale.
    pub scale: f64,
}

fn default_shared_error() -> SharedError {
    SharedError { center_px: 0.10, scale: 0.0001 }
}

fn default_edge_screened_candidates() -> usize {
    100
}

/// The least normalised corner response in the eye-point, by default: half the map's 0.12. The
/// map is a clean image, and its weak corners are noise or debris. An eye-point's corners are
/// weakened by its variation (blur, noise, obliteration, process), and a corner the map has is
/// worth finding even when it comes out faint (`docs/BENCHMARKS.md`, "Fainter corners where the
/// eye-point is sparse").
pub const EYE_MIN_STRENGTH: f32 = 0.06;

impl Default for LocalizerConfig {
    fn default() -> Self {
        Self {
            detector: DetectorConfig { min_strength: EYE_MIN_STRENGTH, ..DetectorConfig::default() },
            firm_corners_per_cell: default_firm_corners_per_cell(),
            vote: VoteConfig::default(),
            verify: VerifyConfig::default(),
            max_bases: 8,
            max_false_alarm_log10: -30.0,
            hypotheses_per_verification: 20.0,
            ambiguity_ratio: 0.85,
            ambiguity_settle_log10: default_ambiguity_settle_log10(),
            distinct_px: 3.0,
            early_stop_log10: -60.0,
            early_stop_explained: default_early_stop_explained(),
            screened_candidates: 0,
            pooled_candidates: 1000,
            pooled_verifications: 0,
            edges: EdgeConfig::default(),
            edge_screened_candidates: default_edge_screened_candidates(),
            edge_rescue_log10: default_edge_rescue_log10(),
            shared_error: default_shared_error(),
            eye_sharpening: default_eye_sharpening(),
            edge_refinement: default_edge_refinement(),
            edge_disagreement_ratio: default_edge_disagreement_ratio(),
        }
    }
}

impl LocalizerConfig {
    /// Checks ranges; errors name the field.
    pub fn validate(&self) -> Result<(), Error> {
        self.detector.validate()?;
        self.edges.validate()?;
        let bad = |field: &'static str, value: f64| Err(Error::InvalidConfig { field, value });
        if self.max_bases == 0 || self.max_bases > 64 {
            return bad("max_bases", self.max_bases as f64);
        }
        if self.screened_candidates > 4096 {
            return bad("screened_candidates", self.screened_candidates as f64);
        }
        if self.edge_screened_candidates > 4096 {
            return bad("edge_screened_candidates", self.edge_screened_candidates as f64);
        }
        let v = &self.vote;
        if !(v.feature_sigma_px.is_finite() && v.feature_sigma_px > 0.0) {
            return bad("vote.feature_sigma_px", v.feature_sigma_px);
        }
        if !(v.voting_k.is_finite() && v.voting_k > 0.0 && v.voting_k < 20.0) {
            return bad("vote.voting_k", v.voting_k);
        }
        if !(v.orientation_tolerance_deg.is_finite() && (0.0..45.0).contains(&v.orientation_tolerance_deg)) {
            return bad("vote.orientation_tolerance_deg", v.orientation_tolerance_deg);
        }
        let r = &self.verify;
        for (f, x) in [
            ("verify.search_tolerance_px", r.search_tolerance_px),
            ("verify.inlier_tolerance_px", r.inlier_tolerance_px),
        ] {
            if !(x.is_finite() && x > 0.0 && x < 50.0) {
                return bad(f, x);
            }
        }
        if r.min_inliers < 3 {
            return bad("verify.min_inliers", r.min_inliers as f64);
        }
        if let Some(t) = r.polish_tolerance_px.filter(|t| !(t.is_finite() && *t > 0.0)) {
            return bad("verify.polish_tolerance_px", t);
        }
        for (f, x) in [
            ("max_false_alarm_log10", self.max_false_alarm_log10),
            ("early_stop_log10", self.early_stop_log10),
            ("hypotheses_per_verification", self.hypotheses_per_verification),
            ("ambiguity_ratio", self.ambiguity_ratio),
            ("distinct_px", self.distinct_px),
            ("edge_rescue_log10", self.edge_rescue_log10.unwrap_or(0.0)),
            ("ambiguity_settle_log10", self.ambiguity_settle_log10.unwrap_or(0.0)),
            ("edge_disagreement_ratio", self.edge_disagreement_ratio),
        ] {
            if !x.is_finite() {
                return bad(f, x);
            }
        }
        for (f, x) in
            [("shared_error.center_px", self.shared_error.center_px), ("shared_error.scale", self.shared_error.scale)]
        {
            if !(x.is_finite() && x >= 0.0) {
                return bad(f, x);
            }
        }
        if !(self.early_stop_explained.is_finite() && (0.0..=1.0).contains(&self.early_stop_explained)) {
            return bad("early_stop_explained", self.early_stop_explained);
        }
        if self.edge_disagreement_ratio.is_nan() || self.edge_disagreement_ratio < 1.0 {
            return bad("edge_disagreement_ratio", self.edge_disagreement_ratio);
        }
        if let Some(s) = self.eye_sharpening {
            if !(s.min_blur_px.is_finite() && s.min_blur_px > 0.0) {
                return bad("eye_sharpening.min_blur_px", s.min_blur_px);
            }
            if !(s.psf_scale.is_finite() && (0.25..=4.0).contains(&s.psf_scale)) {
                return bad("eye_sharpening.psf_scale", s.psf_scale);
            }
            if !(1..=MAX_SHARPENING_ITERATIONS).contains(&s.iterations) {
                return bad("eye_sharpening.iterations", s.iterations as f64);
            }
        }
        Ok(())
    }
}

/// A found pose.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Found {
    /// Eye px → map px, `[a, b, tx, ty]` (BRIEF §3).
    pub transform: [f64; 4],
    /// Where the eye-point's centre lies on the map, map px.
    pub center: [f64; 2],
    /// Rotation, degrees.
    pub angle_deg: f64,
    /// Scale, map px per eye px.
    pub scale: f64,
    /// Inlier correspondences.
    pub inliers: usize,
    /// RMS residual of the inliers, eye px.
    pub rms_px: f64,
    /// How far the eye-point's corners lie from the map's along their own bisectors, eye px
    /// (positive: into the corner's arms), fitted with the pose: blur, corner rounding and
    /// line-width bias move corners that way, and left in the pose it would bias the scale.
    #[serde(default)]
    pub bisector_shift_px: f64,
    /// log10 of the expected number of false alarms of this answer.
    pub false_alarm_log10: f64,
    /// `1 − 10^false_alarm_log10`, clamped to [0, 1].
    pub confidence: f64,
    /// The inliers as `(eye point, map point)` pairs, eye px and map px (for pictures).
    pub matches: Vec<([f64; 2], [f64; 2])>,
    /// Predicted standard deviation of `center`, radially, map px: the fit's own, from the
    /// inliers' residuals and how they spread over the field ([`fit_precision`]), and the part
    /// they share ([`LocalizerConfig::shared_error`]); 1.73 of it bounds 95 % of the errors
    /// (`docs/BENCHMARKS.md` compares it with the eval's). `None` below 3 inliers.
    #[serde(default)]
    pub center_sd_px: Option<f64>,
    /// Predicted standard deviation of the relative scale (and of the angle, radians), likewise;
    /// 1.96 of it bounds 95 % of the errors.
    #[serde(default)]
    pub scale_sd: Option<f64>,
    /// Distinct poses that explained nearly as many eye features (and would have made the answer
    /// ambiguous), ruled out because the features only this pose explains are too many to be
    /// chance were one of them right ([`LocalizerConfig::ambiguity_settle_log10`]).
    #[serde(default)]
    pub rivals_ruled_out: usize,
}

/// Why nothing was found.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "reason")]
pub enum NotFoundReason {
    /// The eye-point has too few corners (blank, blurred away, obliterated).
    TooFewFeatures {
        /// Corners found.
        found: usize,
    },
    /// No pair of corners makes a usable basis.
    NoBasis,
    /// No stored basis collected enough votes.
    NoCandidate,
    /// Candidates were verified but none passed the false-alarm test.
    NotVerified {
        /// The best candidate's inliers.
        best_inliers: usize,
        /// Its log10 expected false alarms.
        best_false_alarm_log10: f64,
        /// Its pose, eye px → map px, when a candidate was verified at all (for pictures: never
        /// an answer).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        best_transform: Option<[f64; 4]>,
    },
    /// A pose passed the test, but refined on the edges it moves its own corner matches
    /// `LocalizerConfig::edge_disagreement_ratio` times farther than the corners' fit does: the
    /// two kinds of evidence disagree.
    EdgesDisagree {
        /// The corner matches' RMS distance under the corners' pose, map px.
        corner_rms_px: f64,
        /// … and under the pose refined on the edges.
        refined_rms_px: f64,
        /// The corners' pose, eye px → map px (for pictures: never an answer).
        transform: [f64; 4],
    },
}

/// The answer for one eye-point: a value, never an error, whatever the eye-point shows.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "status")]
pub enum Localization {
    /// One location explains the eye-point, beyond chance.
    Found(Found),
    /// Nothing explains it beyond chance.
    NotFound(NotFoundReason),
    /// Several distinct locations explain it about equally well (repetitive structure).
    Ambiguous {
        /// The candidate transforms, best first.
        candidates: Vec<[f64; 4]>,
    },
}

impl Localization {
    /// The found pose, if any.
    pub fn found(&self) -> Option<&Found> {
        match self {
            Localization::Found(f) => Some(f),
            _ => None,
        }
    }

    /// `"found"`, `"not_found"` or `"ambiguous"`.
    pub fn status(&self) -> &'static str {
        match self {
            Localization::Found(_) => "found",
            Localization::NotFound(_) => "not_found",
            Localization::Ambiguous { .. } => "ambiguous",
        }
    }
}

/// The answer after each of the first K bases, and the work done: for sweeps over K.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Trace {
    /// `answers[k]` is the answer after bases `0..=k` (repeated after an early stop, so the
    /// vector always has `max_bases` entries).
    pub answers: Vec<Localization>,
    /// Corners found in the eye-point.
    pub eye_features: usize,
    /// Votes' work.
    pub stats: VoteStats,
    /// Verifications run.
    pub verifications: usize,
    /// Bases voted (fewer than `answers.len()` after an early stop, none when the eye-point has
    /// too few corners or no basis).
    #[serde(default)]
    pub bases_tried: usize,
}

/// A window `center ± tolerance` on a quantity a tool knows roughly (degrees for angles).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Window {
    /// The expected value.
    pub center: f64,
    /// How far the truth may lie from it (≥ 0).
    pub tolerance: f64,
}

impl Window {
    /// `center ± tolerance`.
    pub fn new(center: f64, tolerance: f64) -> Self {
        Self { center, tolerance }
    }

    fn is_valid(&self) -> bool {
        self.center.is_finite() && self.tolerance.is_finite() && self.tolerance >= 0.0
    }

    /// True when `x` lies in the window widened by `slack`.
    fn holds(&self, x: f64, slack: f64) -> bool {
        (x - self.center).abs() <= self.tolerance + slack
    }

    /// True when the angle `deg` lies in the window widened by `slack`, modulo 360°.
    fn holds_angle(&self, deg: f64, slack: f64) -> bool {
        let d = (deg - self.center).rem_euclid(360.0);
        d.min(360.0 - d) <= self.tolerance + slack
    }
}

/// What the tool already knows about an eye-point, to restrict (and speed up) the search.
/// `Prior::default()` knows nothing: absolute localization.
///
/// ```
/// use waferloc::{Prior, Region, Window};
/// let prior = Prior {
///     region: Some(Region::new(1000.0, 1000.0, 1500.0, 1500.0)),
///     angle_deg: Some(Window::new(0.0, 5.0)),
///     scale: Some(Window::new(1.0, 0.05)),
/// };
/// assert!(prior.validate().is_ok());
/// ```
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Prior {
    /// The box, map px, that holds the eye-point's centre.
    pub region: Option<Region>,
    /// The eye-point's rotation on the map, degrees.
    pub angle_deg: Option<Window>,
    /// Its scale, map px per eye px.
    pub scale: Option<Window>,
}

impl Prior {
    /// Checks that every bound is finite and every tolerance non-negative.
    pub fn validate(&self) -> Result<(), Error> {
        if self.region.is_some_and(|r| !r.is_finite()) {
            return Err(Error::InvalidRegion);
        }
        for (field, w) in [("prior.angle_deg", self.angle_deg), ("prior.scale", self.scale)] {
            if let Some(w) = w {
                if !w.is_valid() {
                    return Err(Error::InvalidConfig {
                        field,
                        value: if w.center.is_finite() { w.tolerance } else { w.center },
                    });
                }
            }
        }
        if self.scale.is_some_and(|w| w.center <= 0.0) {
            return Err(Error::InvalidConfig { field: "prior.scale", value: self.scale.map_or(0.0, |w| w.center) });
        }
        Ok(())
    }

    /// True when a pose with this angle and scale agrees with the prior, each widened by its slack.
    fn admits(&self, t: &Similarity, angle_slack_deg: f64, scale_slack: f64) -> bool {
        self.angle_deg.is_none_or(|w| w.holds_angle(t.angle_deg(), angle_slack_deg))
            && self.scale.is_none_or(|w| w.holds(t.scale(), scale_slack * w.center))
    }
}

/// Localizes eye-points on one map. `Send + Sync`: share one across threads.
pub struct Localizer<'m> {
    map: &'m WaferMap,
    config: LocalizerConfig,
}

/// A candidate pose waiting for verification.
struct Pending {
    initial: Similarity,
    center: [f64; 2],
    /// Map points its pose brings onto eye features (0 without screening).
    hits: usize,
    basis: u32,
}

struct Scored {
    hypothesis: Hypothesis,
    center: [f64; 2],
    matches: Vec<([f64; 2], [f64; 2])>,
    /// log10 chance of this pose by accident (measured rate, best tolerance), and the chance
    /// rate per map point behind it (measured or modelled, the larger), once computed: `decide`
    /// runs after every basis and the best pose rarely changes.
    chance: Option<(f64, f64)>,
    /// The lattice repeats of this pose that it does not outweigh, and how many it does, once
    /// computed.
    repeats: Option<(Vec<[f64; 4]>, usize)>,
    /// Rivals weighed against this pose: each one's centre, and the log10 chances of the
    /// features only this pose explains and of those only the rival explains.
    rival_chances: Vec<([f64; 2], f64, f64)>,
    /// Whether this pose may outweigh rivals at all (few of its map points land on nothing in
    /// the eye-point, [`HOLE_SHARE`]), once computed.
    may_settle: Option<bool>,
    /// log10 chance of its edge agreement by accident, once computed.
    edge_chance_log10: Option<f64>,
    /// The pose refined on the edges, once computed (`Some(None)`: it could not be).
    refined: Option<Option<Similarity>>,
}

impl<'m> Localizer<'m> {
    /// A localizer on `map`; errors when the config is out of range.
    pub fn new(map: &'m WaferMap, config: LocalizerConfig) -> Result<Self, Error> {
        config.validate()?;
        Ok(Self { map, config })
    }

    /// The map.
    pub fn map(&self) -> &'m WaferMap {
        self.map
    }

    /// The configuration.
    pub fn config(&self) -> &LocalizerConfig {
        &self.config
    }

    /// Absolute localization: anywhere on the map.
    pub fn localize(&self, eye: &GrayImage) -> Result<Localization, Error> {
        self.localize_with(eye, &Prior::default())
    }

    /// Incremental localization: the eye-point's centre is known to lie in `region` (map px);
    /// only index entries that an eye-point centred there could touch are visited.
    pub fn localize_in(&self, eye: &GrayImage, region: Region) -> Result<Localization, Error> {
        self.localize_with(eye, &Prior { region: Some(region), ..Prior::default() })
    }

    /// Localization under what the tool knows: a region (as [`Localizer::localize_in`]), and
    /// windows on angle and scale. Candidates outside the windows are dropped before they are
    /// verified, so a tight prior is also a faster search; a pose outside them is never answered.
    pub fn localize_with(&self, eye: &GrayImage, prior: &Prior) -> Result<Localization, Error> {
        Ok(self.trace(eye, prior)?.answers.pop().unwrap_or(Localization::NotFound(NotFoundReason::NoBasis)))
    }

    /// The eye-point as localization reads its corners and edges: deconvolved when it is out of
    /// focus (`LocalizerConfig::eye_sharpening`), `None` when it is read as it is.
    ///
    /// ```
    /// use waferloc::{GrayImage, Localizer, LocalizerConfig, MapConfig, WaferMap};
    /// use waferloc_features::gaussian_blur;
    /// let blank = GrayImage::new(300, 300, vec![100.0; 300 * 300]).unwrap();
    /// let map = WaferMap::from_image(&blank, 0.5, &MapConfig::default()).unwrap();
    /// let localizer = Localizer::new(&map, LocalizerConfig::default()).unwrap();
    /// // Squares of 16 px: read as they are when sharp, deconvolved when blurred by σ = 1.5 px.
    /// let px: Vec<f32> = (0..256 * 256).map(|i| if (i % 256 / 16 + i / 256 / 16) % 2 == 0 { 40.0 } else { 200.0 }).collect();
    /// let sharp = GrayImage::new(256, 256, px).unwrap();
    /// assert!(localizer.sharpened(&sharp).is_none());
    /// assert!(localizer.sharpened(&gaussian_blur(&sharp, 1.5)).is_some());
    /// ```
    pub fn sharpened(&self, eye: &GrayImage) -> Option<GrayImage> {
        self.sharpened_by(eye, || blur_sigma_px(eye))
    }

    /// [`Localizer::sharpened`], with the eye-point's blur estimated by `blur` when it is asked.
    fn sharpened_by(&self, eye: &GrayImage, blur: impl FnOnce() -> Option<f32>) -> Option<GrayImage> {
        self.config
            .eye_sharpening
            .and_then(|s| Some((s, blur()?)))
            .filter(|&(s, blur)| blur as f64 >= s.min_blur_px)
            .map(|(s, blur)| deconvolve(eye, blur.min(MAX_SHARPENED_BLUR_PX) * s.psf_scale as f32, s.iterations))
    }

    /// The corners localization reads in `eye` (the image it reads: see
    /// [`Localizer::sharpened`]): the detector's, without the faint ones of cells that hold
    /// enough firm ones ([`LocalizerConfig::firm_corners_per_cell`]).
    pub fn eye_corners(&self, eye: &GrayImage) -> Result<Vec<Corner>, Error> {
        let cfg = &self.config;
        let mut corners = detect_corners(eye, &cfg.detector)?;
        let firm = self.map.config().detector.min_strength;
        let cell = cfg.detector.cell_px.max(1) as f32;
        let cols = (eye.width() as f32 / cell).ceil() as usize + 1;
        let cell_of = |c: &Corner| (c.y / cell) as usize * cols + (c.x / cell) as usize;
        let mut firm_in = vec![0usize; cols * ((eye.height() as f32 / cell).ceil() as usize + 1)];
        for c in corners.iter().filter(|c| c.strength >= firm) {
            if let Some(n) = firm_in.get_mut(cell_of(c)) {
                *n += 1;
            }
        }
        corners
            .retain(|c| c.strength >= firm || firm_in.get(cell_of(c)).is_some_and(|&n| n < cfg.firm_corners_per_cell));
        Ok(corners)
    }

    /// The answer after each basis, with the work done.
    pub fn trace(&self, eye: &GrayImage, prior: &Prior) -> Result<Trace, Error> {
        prior.validate()?;
        let region = prior.region;
        let cfg = &self.config;
        let k_max = cfg.max_bases;
        let field = (eye.width(), eye.height());
        // The raw view's smoothed gradient, where its edges may be read (the map has edges):
        // its blur estimate reads it too, and its edge samples when it is not sharpened.
        let raw = self.map.edges().is_some().then(|| SmoothedGradient::new(eye, cfg.edges.sigma_px));
        let sharpened = self.sharpened_by(eye, || match &raw {
            Some(gradient) => blur_sigma_px_of(gradient),
            None => blur_sigma_px(eye),
        });
        let eye = sharpened.as_ref().unwrap_or(eye);
        let corners = self.eye_corners(eye)?;
        let mut trace = Trace {
            answers: Vec::with_capacity(k_max),
            eye_features: corners.len(),
            stats: VoteStats::default(),
            verifications: 0,
            bases_tried: 0,
        };
        let fill = |trace: &mut Trace, answer: Localization| {
            while trace.answers.len() < k_max {
                trace.answers.push(answer.clone());
            }
        };
        if corners.len() < cfg.verify.min_inliers {
            fill(&mut trace, Localization::NotFound(NotFoundReason::TooFewFeatures { found: corners.len() }));
            return Ok(trace);
        }
        let bases = select_bases(self.map.index(), &corners, field, k_max, &cfg.vote);
        if bases.is_empty() {
            fill(&mut trace, Localization::NotFound(NotFoundReason::NoBasis));
            return Ok(trace);
        }
        let eye_pts: Vec<[f64; 2]> = corners.iter().map(|c| [c.x as f64, c.y as f64]).collect();
        let eye_features =
            EyeFeatures::new(eye_pts, field)?.with_directions(corners.iter().map(|c| c.bisector as f64).collect());
        // Which corners are L-corners, as the index counts them: the only ones that settle rivals.
        let l_corners: Vec<bool> = corners.iter().map(|c| self.map.index().config().basis_corner(c, 0.0)).collect();
        let edges = match self.map.edges() {
            Some(raster) => {
                let samples = match raw.filter(|_| sharpened.is_none()) {
                    Some(gradient) => edge_samples_of(gradient, &cfg.edges)?,
                    None => edge_samples(eye, &cfg.edges)?,
                };
                Some((raster, EyeEdges::new(&samples))).filter(|(_, e)| !e.is_empty())
            }
            None => None,
        };
        let mut edge_screening = if edges.is_some() { cfg.edge_screened_candidates } else { 0 };
        let s_hi = self.map.index().config().scale_range[1];
        let verified = self.map.index().config().verified_scales();
        let reach = s_hi * (field.0 as f64).hypot(field.1 as f64) / 2.0;
        let filter = region.map(|r| self.map.index().region_filter(&r.grown(reach)));
        let screening = cfg.screened_candidates > 0;
        let coverage = screening.then(|| Coverage::new(&eye_features, cfg.verify.search_tolerance_px));
        let pooling = if cfg.pooled_verifications > 0 { cfg.pooled_candidates } else { 0 };
        let vote_cfg = VoteConfig {
            max_candidates: cfg.vote.max_candidates.max(cfg.screened_candidates).max(pooling).max(edge_screening),
            ..cfg.vote.clone()
        };
        // Candidates per vote that may be verified (the rest only feed the pool).
        let vote_limit = cfg.vote.max_candidates.max(cfg.screened_candidates);
        let mut pool = PosePool::default();
        let mut tried: Vec<[f64; 2]> = Vec::new();
        let mut scored: Vec<Scored> = Vec::new();
        let mut votes: Vec<Vote> = Vec::new();
        let mut pending: Vec<Pending> = Vec::new();
        let mut any_candidate = false;
        for (k, &(e1, e2)) in bases.iter().enumerate() {
            trace.bases_tried = k + 1;
            for order in HashIndex::vote_orders(&corners, (e1, e2)) {
                votes.clear();
                pending.clear();
                // The candidate whose pose lays the most edge samples on the map's edges.
                let mut best_by_edges: Option<(usize, Pending)> = None;
                self.map.index().vote(&corners, order, filter.as_ref(), &vote_cfg, &mut trace.stats, &mut votes);
                any_candidate |= !votes.is_empty();
                let top = votes.first().map_or(0, |v| v.votes);
                for (rank, v) in votes.iter().enumerate() {
                    // Past the candidates that may be verified, screened by edges or pooled,
                    // the rest of the vote serves nothing (edge screening ends once a pose is found).
                    if rank >= vote_limit && rank >= edge_screening && pooling == 0 {
                        break;
                    }
                    let Some((m1, m2)) = self.map.index().basis_points(v.basis) else { continue };
                    let (c1, c2) = (&corners[order.0], &corners[order.1]);
                    let Some(initial) =
                        Similarity::from_pairs([c1.x as f64, c1.y as f64], [c2.x as f64, c2.y as f64], m1, m2)
                    else {
                        continue;
                    };
                    // A pose at a scale the map does not serve is no answer: skip it unverified.
                    let s0 = initial.scale();
                    if s0 < verified[0] || s0 > verified[1] {
                        continue;
                    }
                    // Nor is one the tool rules out; a basis's pose is good to a few degrees and per cent.
                    if !prior.admits(&initial, PRIOR_SLACK_DEG, PRIOR_SLACK_SCALE) {
                        continue;
                    }
                    let center = initial.apply(eye_center(field));
                    if cfg.pooled_verifications > 0 {
                        pool.push(PoolEntry { basis_rank: k, votes: v.votes, initial, center, map_basis: v.basis });
                    }
                    if let Some((raster, eye_edges)) = edges.as_ref().filter(|_| rank < edge_screening) {
                        let to_beat = best_by_edges.as_ref().map_or(0, |(k, _)| *k);
                        if let Some(k) = eye_edges.screen(raster, &initial, to_beat) {
                            best_by_edges = Some((k, Pending { initial, center, hits: 0, basis: v.basis }));
                        }
                    }
                    // Without screening, candidates far behind this basis's best are rarely
                    // right; they cost a verification each.
                    if rank >= vote_limit || (!screening && 2 * v.votes < top) {
                        continue;
                    }
                    // A basis's pose is only as good as its two points: a few px at the centre.
                    if scored.iter().any(|s| dist(s.center, center) <= SAME_POSE_PX) {
                        continue; // Already verified this pose.
                    }
                    let hits = match &coverage {
                        None => 0,
                        Some(coverage) => {
                            if pending.iter().any(|p| dist(p.center, center) <= SAME_POSE_PX) {
                                continue;
                            }
                            let Some(to_eye) = initial.inverse() else { continue };
                            let hits = self.map.count_near(&initial, field, |p| coverage.covers(to_eye.apply(p)));
                            if hits < cfg.verify.min_inliers {
                                continue;
                            }
                            hits
                        }
                    };
                    pending.push(Pending { initial, center, hits, basis: v.basis });
                }
                if screening {
                    // The best few by the map points their poses bring onto eye features.
                    pending.sort_by(|a, b| b.hits.cmp(&a.hits).then(a.basis.cmp(&b.basis)));
                    pending.truncate(cfg.vote.max_candidates);
                    let floor = pending.first().map_or(0.0, |p| p.hits as f64 * SCREEN_FRACTION);
                    pending.retain(|p| p.hits as f64 >= floor);
                }
                if let Some((_, c)) = best_by_edges {
                    if pending.iter().all(|p| dist(p.center, c.center) > SAME_POSE_PX) {
                        pending.push(c);
                    }
                }
                for c in &pending {
                    if scored.iter().any(|s| dist(s.center, c.center) <= SAME_POSE_PX) {
                        continue; // Verified by an earlier candidate of this vote.
                    }
                    trace.verifications += 1;
                    tried.push(c.center);
                    self.verify_candidate(c, k, &eye_features, prior, &mut scored);
                }
            }
            // Poses that several bases point at, however low each vote ranks them.
            if cfg.pooled_verifications > 0 {
                let mut pooled = 0;
                for (_, e) in pool.agreed(2) {
                    if pooled == cfg.pooled_verifications {
                        break;
                    }
                    if tried.iter().any(|&c| dist(c, e.center) <= SAME_POSE_PX) {
                        continue;
                    }
                    pooled += 1;
                    trace.verifications += 1;
                    tried.push(e.center);
                    let c = Pending { initial: e.initial, center: e.center, hits: 0, basis: e.map_basis };
                    self.verify_candidate(&c, k, &eye_features, prior, &mut scored);
                }
            }
            let answer =
                self.decide(&mut scored, trace.verifications, any_candidate, &eye_features, &l_corners, edges.as_ref());
            // Stop early only on a pose that explains a good share of the eye-point: a shifted
            // copy of repeated structure can pass the chance test while explaining only part of
            // it, and the next bases may find the pose that explains it all.
            let stop = answer.found().is_some_and(|f| {
                f.false_alarm_log10 <= cfg.early_stop_log10
                    && f.inliers as f64 >= cfg.early_stop_explained * eye_features.points().len() as f64
            });
            // Edges screen for the eye-points whose votes rank no pose that holds; once one is
            // found, vote order is enough.
            if answer.found().is_some() {
                edge_screening = 0;
            }
            trace.answers.push(answer);
            if stop {
                break;
            }
        }
        let last = trace.answers.last().cloned().unwrap_or(Localization::NotFound(NotFoundReason::NoBasis));
        fill(&mut trace, last);
        Ok(trace)
    }

    /// Verifies one candidate and keeps its pose in `scored` when it holds: at a scale the map
    /// serves, inside the prior, and distinct from the poses already kept.
    fn verify_candidate(
        &self,
        c: &Pending,
        basis_rank: usize,
        eye: &EyeFeatures,
        prior: &Prior,
        scored: &mut Vec<Scored>,
    ) {
        let cfg = &self.config;
        let field = eye.field();
        let [s_lo, s_hi] = self.map.index().config().scale_range;
        let (map_pts, map_dirs) = self.map.points_near(&c.initial, field);
        let seed = (basis_rank as u64) << 32 | c.basis as u64;
        let map_side = MapPoints { points: &map_pts, directions: &map_dirs };
        let Some(h) = verify(eye, map_side, &c.initial, &cfg.verify, seed) else { return };
        let center = h.transform.apply(eye_center(field));
        // A pose at a scale the map does not serve is no answer.
        let s = h.transform.scale();
        if s < s_lo * 0.98 || s > s_hi * 1.02 {
            return;
        }
        if prior.region.is_some_and(|r| !r.grown(cfg.distinct_px).contains(center)) {
            return;
        }
        if !prior.admits(&h.transform, 0.0, 0.0) {
            return;
        }
        if scored.iter().any(|s| dist(s.center, center) <= cfg.distinct_px) {
            return;
        }
        let matches = h.inliers.iter().map(|&(e, m)| (eye.points()[e as usize], map_pts[m as usize])).collect();
        scored.push(Scored {
            hypothesis: h,
            center,
            matches,
            chance: None,
            repeats: None,
            rival_chances: Vec::new(),
            may_settle: None,
            edge_chance_log10: None,
            refined: None,
        });
    }

    /// Poses that explain the eye-point as well as `best` does but elsewhere: the best pose
    /// shifted where the map repeats what it shows (a lattice, or a block placed twice), and
    /// turned by 180° about the point where the eye-point's features and the map's meet most often
    /// in the middle (Manhattan rectangles match themselves turned half a circle), each
    /// re-verified. Empty when neither explains the eye-point as well.
    fn repeats(&self, best: &Scored, eye: &EyeFeatures) -> Vec<Hypothesis> {
        // The map points under the best pose, read once for both kinds of repeat.
        let (pts, _) = self.map.points_near(&best.hypothesis.transform, eye.field());
        let mut out = self.lattice_repeats(best, &pts, eye);
        out.extend(self.half_turns(best, &pts, eye));
        out
    }

    /// The best pose turned by 180° about an eye point `c`, `x ↦ T(2c − x)`, for the few `c` that
    /// the most (eye feature, projected map feature) pairs have as their midpoint, re-verified;
    /// kept when it explains at least as many features as the best. (Stricter than
    /// `ambiguity_ratio`: a layout's half-turn commonly explains most of a view, and when it
    /// explains fewer points than the best pose, the best pose is the right one; when it explains
    /// as many or more, the best pose was a coin toss or wrong.)
    fn half_turns(&self, best: &Scored, pts: &[[f64; 2]], eye: &EyeFeatures) -> Vec<Hypothesis> {
        let cfg = &self.config;
        let field = eye.field();
        let t = best.hypothesis.transform;
        let Some(to_eye) = t.inverse() else { return Vec::new() };
        // Midpoints in 2-px cells over the field.
        const CELL: f64 = 2.0;
        let (cw, ch) = ((field.0 as f64 / CELL).ceil() as usize, (field.1 as f64 / CELL).ceil() as usize);
        let mut votes = vec![0u16; cw * ch];
        for m in pts {
            let q = to_eye.apply(*m);
            for e in eye.points() {
                let c = [(q[0] + e[0]) / 2.0 / CELL, (q[1] + e[1]) / 2.0 / CELL];
                if c[0] >= 0.0 && c[1] >= 0.0 {
                    // Through `u32`, cheaper than a float's cast to `usize` (a midpoint per pair).
                    let (x, y) = (c[0] as u32 as usize, c[1] as u32 as usize);
                    if x < cw && y < ch {
                        let k = y * cw + x;
                        votes[k] = votes[k].saturating_add(1);
                    }
                }
            }
        }
        // A half-turn that explains as many points as the best puts most of its matches' midpoints
        // in one cell (half of them, where the centre falls near a cell's edge).
        let floor = (0.5 * best.hypothesis.inliers.len() as f64).max(cfg.verify.min_inliers as f64) as u16;
        let mut top: Vec<(u16, usize)> =
            votes.iter().enumerate().filter(|(_, &v)| v >= floor).map(|(k, &v)| (v, k)).collect();
        top.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
        let mut out = Vec::new();
        for &(_, k) in top.iter().take(2) {
            let c = [((k % cw) as f64 + 0.5) * CELL, ((k / cw) as f64 + 0.5) * CELL];
            let shift = t.apply([2.0 * c[0], 2.0 * c[1]]);
            let turned = Similarity { a: -t.a, b: -t.b, tx: shift[0], ty: shift[1] };
            let (sp, sd) = self.map.points_near(&turned, field);
            let side = MapPoints { points: &sp, directions: &sd };
            if let Some(h) = verify(eye, side, &turned, &cfg.verify, 11) {
                if h.inliers.len() >= best.hypothesis.inliers.len() {
                    out.push(h);
                    break;
                }
            }
        }
        out
    }

    /// The lattice part of [`Localizer::repeats`]: the best pose shifted by displacements under
    /// which the map repeats what the eye-point shows, re-verified; a repeat explains ≥
    /// `ambiguity_ratio` as many eye features as the best pose (or more: then the best pose was
    /// the wrong copy). Two sources of shifts: the most frequent displacements between the map
    /// points under the best pose (`pts`), verified as they are; and the displacements from its
    /// inliers' map points to the map points around them, kept when at least 40 % of those
    /// inliers have a map point again at the shifted place — an array whose motif nearly repeats
    /// within its cell matches itself at a fraction of its pitch, which no displacement among
    /// the field's own points shows.
    fn lattice_repeats(&self, best: &Scored, pts: &[[f64; 2]], eye: &EyeFeatures) -> Vec<Hypothesis> {
        let cfg = &self.config;
        let field = eye.field();
        let t = best.hypothesis.transform;
        let reach = 0.6 * t.scale() * field.0.min(field.1) as f64;
        let n_best = best.hypothesis.inliers.len();
        // A copy may lie up to a field away, where the map repeats a block rather than a cell.
        let far = t.scale() * field.0.min(field.1) as f64;
        let floor = (LATTICE_FLOOR * n_best as f64).max(cfg.verify.min_inliers as f64) as usize;
        let mut shifts: Vec<[f64; 2]> =
            frequent_displacements(pts, reach, floor, FIELD_SHIFTS).into_iter().flat_map(both_signs).collect();
        let inliers: Vec<[f64; 2]> = best.matches.iter().map(|&(_, m)| m).collect();
        let around = PointGrid::new(self.map.points_around(&t, field, far));
        for (d, recur) in recurring_shifts(&inliers, &around, far, cfg.distinct_px, 0.8 * LATTICE_SCREEN, INLIER_SHIFTS)
        {
            if recur as f64 >= LATTICE_SCREEN * inliers.len() as f64 && shifts.iter().all(|&s| dist(s, d) > REPEAT_PX) {
                shifts.push(d);
            }
        }
        let mut out = Vec::new();
        for d in shifts {
            let shifted = Similarity { tx: t.tx + d[0], ty: t.ty + d[1], ..t };
            let (sp, sd) = self.map.points_near(&shifted, field);
            let side = MapPoints { points: &sp, directions: &sd };
            if let Some(h) = verify(eye, side, &shifted, &cfg.verify, 7) {
                let c = h.transform.apply(eye_center(field));
                if dist(c, best.center) > cfg.distinct_px
                    && h.inliers.len() as f64 >= cfg.ambiguity_ratio * n_best as f64
                {
                    out.push(h);
                }
            }
        }
        out
    }

    /// log10 of the chance that `s` matched by accident, before the count of hypotheses: the
    /// Binomial tail with the per-point rate measured around the pose where the structure makes
    /// accidents likelier than the density model says, at three tolerances (chance matches spread
    /// over the whole tolerance disc, true ones crowd its centre), the best of the three paying
    /// for the choice. Inliers along a period of their own (a comb's teeth, a lattice's points)
    /// count only where the map's chain along it starts: the fit that lays one tooth on the map
    /// lays the rest.
    fn chance_by_accident(&self, s: &Scored, eye: &EyeFeatures) -> (f64, f64) {
        let cfg = &self.config;
        let t = s.hypothesis.transform;
        let (pts, dirs) = self.map.points_near(&t, eye.field());
        let local = local_chance_rate(eye, MapPoints { points: &pts, directions: &dirs }, &t, &cfg.verify);
        let p_full = local.max(model_chance_rate(eye, &cfg.verify));
        // Inliers that only repeat the map by a period of theirs are no evidence of their own.
        let map_side: Vec<[f64; 2]> = s.matches.iter().map(|&(_, m)| m).collect();
        let around = PointGrid::new(self.map.points_around(&t, eye.field(), PERIOD_REACH_PX));
        let min_recur = PERIOD_MIN_RECUR.min((PERIOD_SHARE * map_side.len() as f64).ceil() as usize);
        let repeats = period_repeats(&map_side, &around, PERIOD_REACH_PX, min_recur);
        let n_repeats = repeats.iter().filter(|&&r| r).count();
        let distances: Vec<f64> =
            s.hypothesis.residuals_px.iter().zip(&repeats).filter(|(_, &r)| !r).map(|(&d, _)| d).collect();
        let trials = s.hypothesis.tested.saturating_sub(n_repeats);
        let tau = cfg.verify.inlier_tolerance_px;
        let chance = [0.5, 0.7, 1.0]
            .iter()
            .map(|f| {
                let k = distances.iter().filter(|&&d| d <= f * tau).count();
                let p = (p_full * f * f).min(1.0);
                3f64.log10() + chance_log10(k, trials, p)
            })
            .fold(f64::INFINITY, f64::min);
        (chance, p_full)
    }

    /// The transforms of `rivals` less those `best` outweighs, and how many it does
    /// ([`LocalizerConfig::ambiguity_settle_log10`]; none when settling is off). `best`
    /// outweighs a rival when the eye's L-corners that only it explains (its inliers that
    /// neither lie within `SETTLE_REACH` τ of a map point under the rival nor have their two
    /// arms on the map's edges there, [`corners_on_edges`]) are too many to be accidents of its
    /// other map points at `chance_rate` per point (`best`'s own), while those only the rival
    /// explains could be accidents of the rival's other map points at the same rate. Only
    /// L-corners (`l_corners`) count, and the edges count with the points, because over an array
    /// the map's and the eye-point's corners are capped per cell, keep different subsets of the
    /// motif's corners at each place and make odd corners of its tight spots at each sampling
    /// phase: any copy of the array "explains" features that the others do not. And `best`
    /// outweighs nothing when over [`HOLE_SHARE`] of its map points land where the eye-point has
    /// no feature: a pose that lays an array onto the eye-point's blank margin is no better than
    /// its rivals, whatever it explains. The chances are kept with `best`: `decide` runs after
    /// every basis, and the same rivals come back.
    fn unsettled(
        &self,
        best: &mut Scored,
        chance_rate: f64,
        rivals: &[&Hypothesis],
        eye: &EyeFeatures,
        l_corners: &[bool],
        raster: Option<&EdgeRaster>,
    ) -> (Vec<[f64; 4]>, usize) {
        let all = || (rivals.iter().map(|r| r.transform.to_array()).collect(), 0);
        let Some(threshold) = self.config.ambiguity_settle_log10.filter(|_| !rivals.is_empty()) else {
            return all();
        };
        let may_settle = *best.may_settle.get_or_insert_with(|| {
            let t = &best.hypothesis.transform;
            let (holes, inside) = holes(eye, &self.map.points_near(t, eye.field()).0, t, HOLE_BORDER_PX);
            holes as f64 <= HOLE_SHARE * inside as f64
        });
        if !may_settle {
            return all();
        }
        let threshold = threshold - (rivals.len() as f64).log10();
        let cfg = &self.config;
        let reach = SETTLE_REACH * cfg.verify.inlier_tolerance_px;
        // The eye features a pose explains, as far as settling goes: those its map points land
        // on within the reach or its edges show, and every feature that is no L-corner.
        let near = |h: &Hypothesis| {
            let (pts, dirs) = self.map.points_near(&h.transform, eye.field());
            let side = MapPoints { points: &pts, directions: &dirs };
            let mut flags = explained(eye, side, &h.transform, h.shift_px, reach, &cfg.verify);
            if let Some(raster) = raster {
                for (f, shown) in flags.iter_mut().zip(corners_on_edges(raster, eye, &h.transform)) {
                    *f |= shown;
                }
            }
            for (f, &l) in flags.iter_mut().zip(l_corners) {
                *f |= !l;
            }
            flags
        };
        let only = |h: &Hypothesis, other: &[bool]| h.inliers.iter().filter(|&&(e, _)| !other[e as usize]).count();
        // Trials: the map points of a pose less those on what both explain.
        let chance =
            |h: &Hypothesis, k: usize| chance_log10(k, h.tested.saturating_sub(h.inliers.len() - k), chance_rate);
        let mut near_best: Option<Vec<bool>> = None;
        let mut left = Vec::new();
        for rival in rivals {
            let center = rival.transform.apply(eye_center(eye.field()));
            let known = best.rival_chances.iter().find(|c| dist(c.0, center) <= cfg.distinct_px);
            let (best_chance, rival_chance) = match known {
                Some(&(_, b, r)) => (b, r),
                None => {
                    let near_best = near_best.get_or_insert_with(|| near(&best.hypothesis));
                    let b = chance(&best.hypothesis, only(&best.hypothesis, &near(rival)));
                    let r = chance(rival, only(rival, near_best));
                    best.rival_chances.push((center, b, r));
                    (b, r)
                }
            };
            // A rival that explains as many features is never outweighed: nothing ranks them.
            let fewer = rival.inliers.len() < best.hypothesis.inliers.len();
            if !(fewer && best_chance <= threshold && rival_chance > RIVAL_ACCIDENT_LOG10) {
                left.push(rival.transform.to_array());
            }
        }
        let ruled_out = rivals.len() - left.len();
        (left, ruled_out)
    }

    fn decide(
        &self,
        scored: &mut [Scored],
        verifications: usize,
        any_candidate: bool,
        eye: &EyeFeatures,
        l_corners: &[bool],
        edges: Option<&(&EdgeRaster, EyeEdges)>,
    ) -> Localization {
        let cfg = &self.config;
        if scored.is_empty() {
            return Localization::NotFound(if any_candidate {
                NotFoundReason::NotVerified { best_inliers: 0, best_false_alarm_log10: 0.0, best_transform: None }
            } else {
                NotFoundReason::NoCandidate
            });
        }
        let budget = ((verifications.max(1)) as f64 * cfg.hypotheses_per_verification).log10();
        scored.sort_by(|a, b| {
            b.hypothesis
                .inliers
                .len()
                .cmp(&a.hypothesis.inliers.len())
                .then(a.hypothesis.chance_log10.total_cmp(&b.hypothesis.chance_log10))
        });
        let (chance, chance_rate) = match scored[0].chance {
            Some(c) => c,
            None => {
                let c = self.chance_by_accident(&scored[0], eye);
                scored[0].chance = Some(c);
                c
            }
        };
        let mut best_nfa = budget + chance;
        // Corners short of the threshold but well past chance: the edges may make up the rest.
        let rescue = cfg.edge_rescue_log10.is_some_and(|floor| best_nfa <= floor);
        if best_nfa > cfg.max_false_alarm_log10 && rescue {
            if let Some((raster, eye_edges)) = edges {
                let size = (self.map.width(), self.map.height());
                let t = scored[0].hypothesis.transform;
                let e = *scored[0]
                    .edge_chance_log10
                    // Only as far as it can still make up what the corners lack: the budget only
                    // grows, so a chance that cannot do it now never will.
                    .get_or_insert_with(|| {
                        let wanted = cfg.max_false_alarm_log10 - best_nfa;
                        eye_edges.evidence_within(raster, &t, size, wanted).chance_log10
                    });
                best_nfa += e;
            }
        }
        let best = &scored[0];
        if best_nfa > cfg.max_false_alarm_log10 {
            return Localization::NotFound(NotFoundReason::NotVerified {
                best_inliers: best.hypothesis.inliers.len(),
                best_false_alarm_log10: best_nfa,
                best_transform: Some(best.hypothesis.transform.to_array()),
            });
        }
        let (first, rest) = scored.split_at_mut(1);
        let best = &mut first[0];
        let rivals: Vec<&Hypothesis> = rest
            .iter()
            .filter(|s| s.hypothesis.inliers.len() as f64 >= cfg.ambiguity_ratio * best.hypothesis.inliers.len() as f64)
            .map(|s| &s.hypothesis)
            .collect();
        let (rivals, mut ruled_out) = self.unsettled(best, chance_rate, &rivals, eye, l_corners, edges.map(|e| e.0));
        let repeats = if rivals.is_empty() {
            if scored[0].repeats.is_none() {
                let repeats = self.repeats(&scored[0], eye);
                let repeats: Vec<&Hypothesis> = repeats.iter().collect();
                scored[0].repeats =
                    Some(self.unsettled(&mut scored[0], chance_rate, &repeats, eye, l_corners, edges.map(|e| e.0)));
            }
            let (repeats, n) = scored[0].repeats.clone().unwrap_or_default();
            ruled_out += n;
            repeats
        } else {
            Vec::new()
        };
        let best = &scored[0];
        if !rivals.is_empty() || !repeats.is_empty() {
            let mut candidates = vec![best.hypothesis.transform.to_array()];
            candidates.extend(rivals);
            candidates.extend(repeats);
            return Localization::Ambiguous { candidates };
        }
        let best = &mut scored[0];
        let corner_rms_px = rms_to(&best.matches, &best.hypothesis.transform);
        // Whether a refinement moves the corner matches at most `ratio` times as far as their own
        // fit. Below `AGREEMENT_FLOOR_PX` no two fits disagree: a noiseless view fits its corners
        // to a hundred-thousandth of a px, and any refinement moves them more times that.
        let within =
            |r: &Similarity, ratio: f64| rms_to(&best.matches, r) <= (ratio * corner_rms_px).max(AGREEMENT_FLOOR_PX);
        let refined = *best.refined.get_or_insert_with(|| {
            let (raster, e) = edges.filter(|_| cfg.edge_refinement)?;
            let t = &best.hypothesis.transform;
            let first = e.refine(raster, t, &best.matches, REFINE_ANCHOR_WEIGHT)?.transform;
            if within(&first, EDGE_AGREEMENT_RATIO) {
                return Some(first);
            }
            // Edges pulled away from the corners (a blurred view's corners are biased, an array's
            // edges lie everywhere): held more firmly by the corners, the refinement may agree.
            match e.refine(raster, t, &best.matches, FIRM_ANCHOR_WEIGHT) {
                Some(r) if within(&r.transform, EDGE_AGREEMENT_RATIO) => Some(r.transform),
                _ => Some(first),
            }
        });
        // Corners and edges far apart on the pose: one of them is biased or misled (a periodic
        // structure, a changed layer), and neither is to be trusted. Nearer, the edges' pose is
        // the answer: a blurred or faint view's corners are biased along their bisectors, and
        // its edges are not.
        if let Some(r) = refined.filter(|r| !within(r, cfg.edge_disagreement_ratio)) {
            return Localization::NotFound(NotFoundReason::EdgesDisagree {
                corner_rms_px,
                refined_rms_px: rms_to(&best.matches, &r),
                transform: best.hypothesis.transform.to_array(),
            });
        }
        found(best, best_nfa, eye.field(), &cfg.shared_error, refined, ruled_out)
    }
}

/// The RMS distance (map px) from each eye point of `matches` under `t` to its map point.
fn rms_to(matches: &[([f64; 2], [f64; 2])], t: &Similarity) -> f64 {
    let ss: f64 = matches.iter().map(|&(e, m)| dist(t.apply(e), m).powi(2)).sum();
    (ss / matches.len().max(1) as f64).sqrt()
}

/// The answer `s`, with log10 expected false alarms `nfa`, at `refined` when the pose was refined.
fn found(
    s: &Scored,
    nfa: f64,
    field: (u32, u32),
    shared: &SharedError,
    refined: Option<Similarity>,
    rivals_ruled_out: usize,
) -> Localization {
    let h = &s.hypothesis;
    let t = refined.unwrap_or(h.transform);
    let eye_points: Vec<[f64; 2]> = s.matches.iter().map(|&(e, _)| e).collect();
    let precision = fit_precision(&eye_points, h.rms_px, eye_center(field));
    Localization::Found(Found {
        transform: t.to_array(),
        center: t.apply(eye_center(field)),
        angle_deg: t.angle_deg(),
        scale: t.scale(),
        inliers: h.inliers.len(),
        rms_px: h.rms_px,
        bisector_shift_px: h.shift_px,
        false_alarm_log10: nfa,
        confidence: (1.0 - 10f64.powf(nfa)).clamp(0.0, 1.0),
        matches: s.matches.clone(),
        center_sd_px: precision.map(|p| (p.at_sd * t.scale()).hypot(shared.center_px)),
        scale_sd: precision.map(|p| p.scale_sd.hypot(shared.scale)),
        rivals_ruled_out,
    })
}

/// How far a basis's two-point pose may stray from the final one in angle (degrees) and in
/// relative scale: candidates are held to a prior only this loosely before verification.
const PRIOR_SLACK_DEG: f64 = 3.0;
const PRIOR_SLACK_SCALE: f64 = 0.04;

/// Lattice shifts: the most frequent displacements between all map points under the best pose
/// tried, at most (six: a grating's pitch can rank below the first three beside the logic
/// around it, `docs/BENCHMARKS.md`, "Bases on the eye-point's grid") …
const FIELD_SHIFTS: usize = 6;
/// A period of a pose's inliers' map points, up to this long (map px: pads repeat at up to 86) …
const PERIOD_REACH_PX: f64 = 100.0;
/// … under which at least this many of them recur, or this share of them (a few inliers on a
/// row of pads), leaves as evidence only those where the map's chain along it starts
/// (`docs/BENCHMARKS.md`, "Combs and lattices count once").
const PERIOD_MIN_RECUR: usize = 16;
const PERIOD_SHARE: f64 = 0.5;
/// … each shared by at least this fraction as many point pairs as the best pose has inliers; and
/// of the displacements from its inliers' map points to the map around them, at most …
const INLIER_SHIFTS: usize = 6;
/// … each verified only when this fraction of the inliers' map points recur under it.
const LATTICE_FLOOR: f64 = 0.25;
const LATTICE_SCREEN: f64 = 0.4;

/// Corner matches moved less than this (RMS, map px) by the edge refinement agree with it,
/// whatever the corners' own fit.
const AGREEMENT_FLOOR_PX: f64 = 0.05;

/// The edge refinement agrees with the corners when it moves their matches at most this many
/// times as far (RMS) as their own fit. One that does not is tried again with the corners held
/// firmly ([`FIRM_ANCHOR_WEIGHT`]), and kept if that one agrees; else the first stands, and is
/// the answer unless it moves them [`LocalizerConfig::edge_disagreement_ratio`] times as far.
const EDGE_AGREEMENT_RATIO: f64 = 1.3;

/// Ruling out a rival pose: an eye feature counts as explained by a pose when a map point under
/// it lies within this many inlier tolerances (generous to the rival) …
const SETTLE_REACH: f64 = 2.0;
/// … and the features only the rival explains must be likelier than this (log10) by accident.
const RIVAL_ACCIDENT_LOG10: f64 = -2.0;

/// [`holes`] reads only map points this far inside the field, eye px: the detector finds no
/// corner within a few px of the border.
const HOLE_BORDER_PX: f64 = 8.0;
/// A pose with more than this share of its map points on nothing in the eye-point
/// ([`holes`]) outweighs no rival. Without variation the right pose over an array leaves about
/// 6 % of its map points on nothing (the corners capped away), and a copy of an array laid onto
/// an eye-point's blank margin 45 %; obliteration and blur leave more on right poses. 0.15 and
/// 0.3 turn away the same false alarm; 0.3 keeps 12 more hits on seed 3 (`docs/BENCHMARKS.md`).
const HOLE_SHARE: f64 = 0.3;

/// Screened candidates with fewer hits than this fraction of the best one's are not verified.
const SCREEN_FRACTION: f64 = 0.85;

/// Poses whose centres lie this close are taken as the same when a basis points at them, px.
const SAME_POSE_PX: f64 = 8.0;

fn both_signs(d: [f64; 2]) -> [[f64; 2]; 2] {
    [d, [-d[0], -d[1]]]
}

fn eye_center(field: (u32, u32)) -> [f64; 2] {
    [(field.0 as f64 - 1.0) / 2.0, (field.1 as f64 - 1.0) / 2.0]
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    let (dx, dy) = (a[0] - b[0], a[1] - b[1]);
    (dx * dx + dy * dy).sqrt()
}

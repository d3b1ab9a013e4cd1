//! The hash table: every (basis, neighbour) of the map under its key, and voting.

use std::cell::OnceCell;
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use waferloc_features::Corner;
use waferloc_quadtree::{Region, ZGrid, ZRanges};

use crate::key::{
    corner_class, keyed_orders, orientation_key, voting_sigma, wrap_quarter, BasisFrame, BasisKeys, Binning, KeySpace,
    BASIS_CLASSES, CORNER_CLASSES,
};
use crate::packed::{BinsView, PackedBins, PlainBins};
use crate::HashError;

/// Bases whose orientation key is within 5° of ±45° are not stored: there the nearest layout
/// axis to the basis, which corner classes count from, is ill-defined.
const FAR_FROM_AXES: f64 = 40.0 * std::f64::consts::PI / 180.0;

/// Most length bands an index may have ([`IndexConfig::length_bands`]).
const MAX_LENGTH_BANDS: u32 = 64;

/// Why the index stores no basis between two corners ([`IndexConfig::stored_basis`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Unstored {
    /// A corner is not an L-corner ([`IndexConfig::basis_corner`]).
    NotLCorner,
    /// The corners lie closer than `basis_min_px` or farther than `basis_max_px`.
    Length,
    /// The pair's orientation key is axis-aligned or near diagonal
    /// ([`IndexConfig::stores_orientation_key`]).
    OrientationKey,
}

/// Index parameters. Lengths in map px unless named otherwise.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct IndexConfig {
    /// Shortest basis stored. Default 40.
    pub basis_min_px: f64,
    /// Longest basis stored. Default 80.
    pub basis_max_px: f64,
    /// The eye-point scales the index must serve (map px per eye px). Default 0.8–1.25.
    pub scale_range: [f64; 2],
    /// Neighbourhood hashed per basis: points within this many basis lengths of its midpoint.
    /// Default 0.7.
    pub neighbourhood: f64,
    /// Bases whose orientation key lies within this of 0 (axis-aligned pairs, very common in
    /// Manhattan layouts) are not stored, degrees. Default 3.
    pub axis_exclusion_deg: f64,
    /// Bases are stored only between L-corners: corners whose bisector lies within this of a grid
    /// diagonal ([`Corner::diagonal_deviation`]), degrees; 45 stores every pair. Debris,
    /// scratches and noise make an eye-point's corners at other angles, and the layout's own
    /// T-junctions and line ends are the least repeatable corners: bases of them are rarely
    /// true, and storing none halves the table. Every corner is still hashed as a point of
    /// the bases near it. Default 15.
    pub basis_diagonal_tolerance_deg: f64,
    /// Binning of basis-frame coordinates. Default rehashed.
    pub binning: Binning,
    /// Bins along ρ (or u). Default 14.
    pub bins_a: u32,
    /// Bins along θ (or v). Default 128.
    pub bins_b: u32,
    /// Bins of the orientation key over 90°. Default 30 (3° each, so a vote's ±4° window reads 3
    /// or 4 of them): against 60, a query on the standard map reads 43 % fewer bins and 12 % more
    /// entries and takes × 0.96 the time, the 10,000-tile map's index is 5 % smaller and its
    /// query no slower, with a hit or two more (`docs/BENCHMARKS.md`, "Coarser orientation bins").
    pub bins_phi: u32,
    /// Cell of the quadtree that orders the entries of each bin, px. Default 64.
    pub quadtree_cell_px: f64,
    /// Key each point also by its corner's direction class ([`key::corner_class`]), which
    /// splits every bin five ways. Default true.
    ///
    /// [`key::corner_class`]: crate::key::corner_class
    pub corner_classes: bool,
    /// Bands of basis length, equal on a log scale over `basis_min_px..=basis_max_px`: within
    /// its class, a basis is numbered by its band before its place on the map, so a vote reads
    /// in every bin only the bases long enough and short enough to be its counterpart at a scale
    /// of `scale_range` ([`IndexConfig::length_bands_for`]). 1: every length. Default 16
    /// (`docs/BENCHMARKS.md`, "Bases numbered by length").
    #[serde(default = "default_length_bands")]
    pub length_bands: u32,
}

fn default_length_bands() -> u32 {
    16
}

/// How far, as a share, a basis's two-point pose may lie outside `scale_range` and still be
/// worth verifying: the pose of two corners is good to a few per cent. Votes skip the bases
/// farther out ([`IndexConfig::length_bands_for`]), and the localizer the poses.
pub const SCALE_SLACK: f64 = 0.03;

impl Default for IndexConfig {
    fn default() -> Self {
        Self {
            basis_min_px: 40.0,
            basis_max_px: 80.0,
            scale_range: [0.8, 1.25],
            neighbourhood: 0.7,
            axis_exclusion_deg: 3.0,
            basis_diagonal_tolerance_deg: 15.0,
            binning: Binning::Rehashed,
            bins_a: 14,
            bins_b: 128,
            bins_phi: 30,
            quadtree_cell_px: 64.0,
            corner_classes: true,
            length_bands: default_length_bands(),
        }
    }
}

impl IndexConfig {
    /// Whether `corner` may end a basis: an L-corner within `basis_diagonal_tolerance_deg`
    /// less `margin_deg` of a grid diagonal, or any corner when the tolerance is 45. The map's
    /// bases take no margin; an eye-point's take one, because its bisectors are measured under
    /// blur and noise.
    pub fn basis_corner(&self, corner: &Corner, margin_deg: f64) -> bool {
        let tolerance = self.basis_diagonal_tolerance_deg;
        tolerance >= 45.0 || corner.diagonal_deviation() < (tolerance - margin_deg).max(0.0).to_radians() as f32
    }

    /// Whether an orientation key `phi` (radians in `[-π/4, π/4)`, as [`orientation_key`] gives
    /// it) is one the index stores bases of, `margin` radians inside the limits: neither
    /// axis-aligned (`axis_exclusion_deg`) nor within 5° of diagonal.
    pub fn stores_orientation_key(&self, phi: f64, margin: f64) -> bool {
        let phi = phi.abs();
        phi >= self.axis_exclusion_deg.to_radians() + margin && phi <= FAR_FROM_AXES - margin
    }

    /// Whether the index stores a basis between corners `a` and `b` (in either order), and if
    /// not, the first condition the pair fails: the same tests [`HashIndex::build`] makes.
    ///
    /// ```
    /// use waferloc_hash::{IndexConfig, Unstored};
    /// use waferloc_features::Corner;
    /// let l = |x: f32, y: f32| Corner { x, y, strength: 1.0, orientation: 0.0, bisector: 0.785 };
    /// let c = IndexConfig::default();
    /// // 60 px apart along a line turned 20° from the layout's axes: stored.
    /// let (dx, dy) = (60.0 * 20f32.to_radians().cos(), 60.0 * 20f32.to_radians().sin());
    /// assert_eq!(c.stored_basis(&l(0.0, 0.0), &l(dx, dy)), Ok(()));
    /// assert_eq!(c.stored_basis(&l(0.0, 0.0), &l(dx / 2.0, dy / 2.0)), Err(Unstored::Length));
    /// assert_eq!(c.stored_basis(&l(0.0, 0.0), &l(60.0, 0.0)), Err(Unstored::OrientationKey));
    /// let line_end = Corner { bisector: 0.0, ..l(dx, dy) };
    /// assert_eq!(c.stored_basis(&l(0.0, 0.0), &line_end), Err(Unstored::NotLCorner));
    /// ```
    pub fn stored_basis(&self, a: &Corner, b: &Corner) -> Result<(), Unstored> {
        self.stored_keys(a, b).map(|_| ())
    }

    /// As [`IndexConfig::stored_basis`], with the keys of the basis from `a` to `b` when it is
    /// stored.
    pub fn stored_keys(&self, a: &Corner, b: &Corner) -> Result<BasisKeys, Unstored> {
        if !(self.basis_corner(a, 0.0) && self.basis_corner(b, 0.0)) {
            return Err(Unstored::NotLCorner);
        }
        let d2 = ((b.x - a.x) as f64).powi(2) + ((b.y - a.y) as f64).powi(2);
        if d2 < self.basis_min_px.powi(2) || d2 > self.basis_max_px.powi(2) {
            return Err(Unstored::Length);
        }
        let keys = BasisKeys::of(a, b).ok_or(Unstored::Length)?;
        if !self.stores_orientation_key(keys.phi, 0.0) {
            return Err(Unstored::OrientationKey);
        }
        Ok(keys)
    }

    /// Checks ranges; errors name the field.
    pub fn validate(&self) -> Result<(), HashError> {
        let bad = |field: &'static str, value: f64| Err(HashError::InvalidConfig { field, value });
        if !(self.basis_min_px.is_finite() && self.basis_min_px > 1.0) {
            return bad("basis_min_px", self.basis_min_px);
        }
        if !(self.basis_max_px.is_finite() && self.basis_max_px > self.basis_min_px) {
            return bad("basis_max_px", self.basis_max_px);
        }
        let [s0, s1] = self.scale_range;
        if !(s0.is_finite() && s1.is_finite() && s0 > 0.0 && s1 >= s0) {
            return bad("scale_range", s0);
        }
        if self.eye_basis_range().is_none() {
            return bad("scale_range", s1);
        }
        if !(self.neighbourhood.is_finite() && self.neighbourhood > 0.1 && self.neighbourhood <= 4.0) {
            return bad("neighbourhood", self.neighbourhood);
        }
        if !(self.axis_exclusion_deg.is_finite() && (0.0..40.0).contains(&self.axis_exclusion_deg)) {
            return bad("axis_exclusion_deg", self.axis_exclusion_deg);
        }
        let t = self.basis_diagonal_tolerance_deg;
        if !(t.is_finite() && t > 0.0 && t <= 45.0) {
            return bad("basis_diagonal_tolerance_deg", t);
        }
        for (f, v) in [("bins_a", self.bins_a), ("bins_b", self.bins_b), ("bins_phi", self.bins_phi)] {
            if v == 0 || v > 4096 {
                return bad(f, v as f64);
            }
        }
        if (self.bins_a as u64 * self.bins_b as u64 * self.bins_phi as u64 * CORNER_CLASSES as u64) > (1 << 28) {
            return bad("bins_a", self.bins_a as f64);
        }
        if !(self.quadtree_cell_px.is_finite() && self.quadtree_cell_px >= 1.0) {
            return bad("quadtree_cell_px", self.quadtree_cell_px);
        }
        if !(1..=MAX_LENGTH_BANDS).contains(&self.length_bands) {
            return bad("length_bands", self.length_bands as f64);
        }
        Ok(())
    }

    /// The eye-point basis lengths, eye px, that map into the stored range at every scale of
    /// `scale_range`; `None` when the range is too narrow for the scales.
    pub fn eye_basis_range(&self) -> Option<[f64; 2]> {
        self.eye_basis_range_at(1.0)
    }

    /// The eye-point basis lengths, eye px, whose [`IndexConfig::served_share`] is at least
    /// `share` (in `(0, 1]`): `[r·basis_min_px / s₁, basis_max_px / (r·s₀)]` with
    /// `r = (s₁ / s₀)^share` for the scale range `[s₀, s₁]`, since a length `l` maps into the
    /// stored ones over `min(s₁·l, max) / max(s₀·l, min)` of the scales. `None` when no length
    /// qualifies. A length test instead of a share per pair: `select_bases` runs it on every
    /// pair of an eye-point's corners.
    ///
    /// ```
    /// use waferloc_hash::IndexConfig;
    /// let c = IndexConfig::default();
    /// let [lo, hi] = c.eye_basis_range_at(0.5).unwrap();
    /// assert!((lo - 40.0).abs() < 1e-9 && (hi - 80.0).abs() < 1e-9);
    /// assert!(c.served_share(lo * 1.001) >= 0.5 && c.served_share(lo * 0.999) < 0.5);
    /// ```
    pub fn eye_basis_range_at(&self, share: f64) -> Option<[f64; 2]> {
        let [s0, s1] = self.scale_range;
        let r = (s1 / s0).powf(share);
        let lo = r * self.basis_min_px / s1;
        let hi = self.basis_max_px / (r * s0);
        (hi > lo).then_some([lo, hi])
    }

    /// The share of `scale_range`, on a log scale, at which an eye-point basis `eye_px` long maps
    /// into the stored lengths: 1 inside [`IndexConfig::eye_basis_range`], falling to 0 outside
    /// it. A basis of share ½ finds its map basis stored only if the eye-point's scale lies in
    /// the right half of the range.
    ///
    /// ```
    /// use waferloc_hash::IndexConfig;
    /// // Bases of 40–80 map px, eye-points at scales 0.8–1.25.
    /// let c = IndexConfig::default();
    /// assert_eq!(c.served_share(57.0), 1.0);
    /// assert!((c.served_share(40.0) - 0.5).abs() < 1e-12); // stored for scales 1.0–1.25
    /// assert_eq!(c.served_share(20.0), 0.0);
    /// ```
    pub fn served_share(&self, eye_px: f64) -> f64 {
        let [s0, s1] = self.scale_range;
        let lo = (self.basis_min_px / eye_px).max(s0);
        let hi = (self.basis_max_px / eye_px).min(s1);
        if hi < lo || !eye_px.is_finite() || eye_px <= 0.0 {
            0.0
        } else if s1 > s0 {
            ((hi / lo).ln() / (s1 / s0).ln()).min(1.0)
        } else {
            1.0
        }
    }

    /// The length band of a stored basis `length_px` long (map px): `0..length_bands`, equal
    /// bands of `ln(length)` over the stored lengths, the ends taking what lies beyond them.
    pub fn length_band(&self, length_px: f64) -> usize {
        let n = self.length_bands.max(1) as f64;
        let t = (length_px / self.basis_min_px).ln() / (self.basis_max_px / self.basis_min_px).ln();
        // NaN and the ends alike: `as` saturates, the clamp does the rest.
        ((t * n).floor() as i64).clamp(0, n as i64 - 1) as usize
    }

    /// The length bands that hold every stored basis that an eye-point basis `eye_px` long can
    /// match at a scale of `scale_range` widened by [`SCALE_SLACK`], or `None` when no stored
    /// length is such. Bands are whole, so some bases just outside come along.
    ///
    /// ```
    /// use waferloc_hash::IndexConfig;
    /// // Bases of 40–80 map px in 16 bands, eye-points at scales 0.8–1.25.
    /// let c = IndexConfig::default();
    /// assert_eq!(c.length_bands_for(60.0), Some(c.length_band(60.0 * 0.8 * 0.97)..=c.length_band(60.0 * 1.25 * 1.03)));
    /// assert_eq!(c.length_bands_for(150.0), None); // longer than any stored basis at every scale
    /// ```
    pub fn length_bands_for(&self, eye_px: f64) -> Option<std::ops::RangeInclusive<usize>> {
        let [s0, s1] = self.verified_scales();
        // A hair wider than the slack, so that rounding never drops a basis the localizer keeps.
        let lo = eye_px * s0 * (1.0 - 1e-9);
        let hi = eye_px * s1 * (1.0 + 1e-9);
        (eye_px.is_finite() && hi >= self.basis_min_px && lo <= self.basis_max_px)
            .then(|| self.length_band(lo)..=self.length_band(hi))
    }

    /// The scales at which a basis's two-point pose is worth verifying: `scale_range` widened by
    /// [`SCALE_SLACK`] each way. Votes read the bases of these scales, and the localizer skips
    /// the poses outside them.
    pub fn verified_scales(&self) -> [f64; 2] {
        let [s0, s1] = self.scale_range;
        [s0 * (1.0 - SCALE_SLACK), s1 * (1.0 + SCALE_SLACK)]
    }

    /// The number of basis groups: each class's length bands.
    fn group_count(&self) -> usize {
        BASIS_CLASSES * self.length_bands as usize
    }

    /// The group of the bases of `class` in length `band`: bases are numbered group by group.
    fn group(&self, class: usize, band: usize) -> usize {
        class * self.length_bands as usize + band
    }

    /// This index with plain (u, v) bins instead, about as many per orientation key as the
    /// rehashed (ρ, θ) key space has: the comparison of BRIEF §2.3 at the same table size.
    pub fn plain_counterpart(&self) -> Self {
        let side = ((self.bins_a as f64 * self.bins_b as f64).sqrt().round() as u32).max(1);
        Self { binning: Binning::Plain, bins_a: side, bins_b: side, ..self.clone() }
    }

    /// The key space.
    pub fn key_space(&self) -> KeySpace {
        KeySpace {
            binning: self.binning,
            radius: self.neighbourhood,
            bins_a: self.bins_a,
            bins_b: self.bins_b,
            bins_phi: self.bins_phi,
            corner_classes: if self.corner_classes { CORNER_CLASSES } else { 1 },
        }
    }
}

/// A stored basis: two map features, from `p1` to `p2` the way round its keys are computed
/// ([`keyed_orders`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct Basis {
    /// First map feature.
    pub p1: u32,
    /// Second map feature.
    pub p2: u32,
}

/// The geometric-hash index of a map.
///
/// Bases are numbered by their class ([`basis_class`]: which way each of their two corners
/// opens), within a class by their length band ([`IndexConfig::length_band`]), and within a
/// band in the Z order of their midpoints; each bin's entries (basis ids) are sorted. So a vote
/// reads, in every bin, one run: the bases of the eye-point basis's own class in the bands its
/// length can match ([`IndexConfig::length_bands_for`]) — a ninth of the entries on the
/// standard map, whose 16 classes in use are unevenly filled, and of those about three quarters,
/// at no cost in memory and no loss of true bases, whose L-corners keep their class and whose
/// lengths their scale. The entries of any map region form a few contiguous runs within each
/// band: the linear quadtree of the paper's §3.1.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct HashIndex {
    config: IndexConfig,
    keys: KeySpace,
    grid: ZGrid,
    #[serde(with = "crate::raw")]
    points: Vec<[f32; 2]>,
    #[serde(with = "crate::raw")]
    orientations: Vec<f32>,
    #[serde(with = "crate::raw")]
    bisectors: Vec<f32>,
    #[serde(with = "crate::raw")]
    bases: Vec<Basis>,
    #[serde(with = "crate::raw")]
    basis_zkey: Vec<u32>,
    /// Where the ids of each group start, and (last) the number of bases: group
    /// `class · length_bands + band`, [`BASIS_CLASSES`] · `length_bands` + 1 ascending entries.
    #[serde(with = "crate::raw")]
    group_starts: Vec<u32>,
    /// The bins: entry counts, Rice parameters, block heads ([`crate::packed`]).
    bins: PackedBins,
    /// The bins' code. Not serialized: map files store it apart, read into memory or mapped
    /// ([`HashIndex::codes`], [`HashIndex::set_codes`], [`HashIndex::set_shared_codes`]).
    #[serde(skip)]
    codes: Codes,
    /// The same bins as plain words, for maps small enough ([`crate::packed::PLAIN_MAX_BYTES`]).
    #[serde(skip)]
    plain: Option<PlainBins>,
}

/// The bins' code held outside the index and only read: for instance the code section of a map
/// file mapped into memory. [`HashIndex::set_shared_codes`] takes one.
pub type SharedCodes = Arc<dyn AsRef<[u8]> + Send + Sync>;

/// Where the code is: built here, or shared.
#[derive(Clone)]
enum Codes {
    Owned(Vec<u8>),
    Shared(SharedCodes),
}

impl Default for Codes {
    fn default() -> Self {
        Self::Owned(Vec::new())
    }
}

impl Codes {
    fn as_slice(&self) -> &[u8] {
        match self {
            Self::Owned(v) => v,
            Self::Shared(s) => (**s).as_ref(),
        }
    }
}

impl std::fmt::Debug for Codes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let kind = if matches!(self, Self::Owned(_)) { "owned" } else { "shared" };
        write!(f, "{} bytes of {kind} code", self.as_slice().len())
    }
}

/// A vote count for one stored basis.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Vote {
    /// The basis id.
    pub basis: u32,
    /// Votes.
    pub votes: u32,
}

/// Counters of the work a vote did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct VoteStats {
    /// Bins looked up.
    pub bins: u64,
    /// Entries read.
    pub entries: u64,
}

/// Voting parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VoteConfig {
    /// Feature position σ assumed for the voting regions, px. Default 0.35.
    pub feature_sigma_px: f64,
    /// Voting-region radius in standard deviations. Default 1.5: a region of 2.5 (before
    /// 2026-12-25) read half as many entries again for the same hits. A true point lands in the
    /// narrower region less often (about 80 % of the time: an eye corner lies from its map
    /// corner by a robust standard deviation of 0.39 px per axis, where the model's 0.35 px per
    /// image makes 0.49), but a true basis has votes to spare, and an accidental one loses its
    /// votes with the region's area (`docs/BENCHMARKS.md`, "Narrower voting regions").
    pub voting_k: f64,
    /// Orientation-key tolerance, degrees. Default 4.0.
    pub orientation_tolerance_deg: f64,
    /// Fewest votes for a candidate. Default 2: since a vote reads only its basis's class, a
    /// basis with two votes is rarely an accident, and eye-points with few corners near their
    /// true basis get a candidate (`docs/BENCHMARKS.md`, "Matches from a grid").
    pub min_votes: u32,
    /// Candidates returned per basis, most votes first. Default 5: since votes read only the
    /// bases of lengths the map serves at the eye-point's scales, 5 of them are about what 8 of
    /// every length were (`docs/BENCHMARKS.md`, "Bases numbered by length").
    pub max_candidates: usize,
}

impl Default for VoteConfig {
    fn default() -> Self {
        Self { feature_sigma_px: 0.35, voting_k: 1.5, orientation_tolerance_deg: 4.0, min_votes: 2, max_candidates: 5 }
    }
}

/// Spatial buckets over points for neighbour searches while building and selecting. Only
/// occupied cells are stored (sorted by cell key), so memory is O(points) however far apart the
/// points lie — a sparse scan of a large wafer costs no more than a dense one.
pub(crate) struct Buckets {
    cell: f64,
    /// Occupied cells' keys, ascending.
    keys: Vec<u64>,
    /// `items[start[k]..start[k + 1]]` lie in cell `keys[k]`.
    start: Vec<u32>,
    items: Vec<u32>,
}

impl Buckets {
    /// The key of cell `(i, j)`: row major over 2³² columns, so any finite map fits.
    fn key(i: u64, j: u64) -> u64 {
        j << 32 | i
    }

    fn cell_of(&self, v: f64) -> u64 {
        ((v.max(0.0) / self.cell) as u64).min(u32::MAX as u64)
    }

    pub(crate) fn new(points: &[[f32; 2]], cell: f64) -> Self {
        let mut me = Self { cell, keys: Vec::new(), start: Vec::new(), items: Vec::new() };
        let mut keyed: Vec<(u64, u32)> = points
            .iter()
            .enumerate()
            .map(|(n, p)| (Self::key(me.cell_of(p[0] as f64), me.cell_of(p[1] as f64)), n as u32))
            .collect();
        keyed.sort_unstable();
        for (k, (key, n)) in keyed.into_iter().enumerate() {
            if me.keys.last() != Some(&key) {
                me.keys.push(key);
                me.start.push(k as u32);
            }
            me.items.push(n);
        }
        me.start.push(me.items.len() as u32);
        me
    }

    /// Calls `f` with every point index whose bucket meets the disc of radius `r` about `c`.
    pub(crate) fn near(&self, c: [f64; 2], r: f64, mut f: impl FnMut(u32)) {
        let (i0, i1) = (self.cell_of(c[0] - r), self.cell_of(c[0] + r));
        let (j0, j1) = (self.cell_of(c[1] - r), self.cell_of(c[1] + r));
        for j in j0..=j1 {
            // The row's occupied cells from i0 on, by one binary search.
            let mut k = self.keys.partition_point(|&key| key < Self::key(i0, j));
            while k < self.keys.len() && self.keys[k] <= Self::key(i1, j) {
                for &n in &self.items[self.start[k] as usize..self.start[k + 1] as usize] {
                    f(n);
                }
                k += 1;
            }
        }
    }
}

fn p64(p: [f32; 2]) -> [f64; 2] {
    [p[0] as f64, p[1] as f64]
}

impl HashIndex {
    /// Builds the index of a map's features (map px) over a `width × height` map.
    ///
    /// Every unordered pair of features whose distance lies in `[basis_min_px, basis_max_px]`
    /// and whose orientation key is not axis-aligned is a basis; every other feature within
    /// `neighbourhood` basis lengths of its midpoint is stored under its key.
    ///
    /// # Runtime
    /// O(F·b·n) time and O(F·b·n) memory (4 bytes per entry while building, about 2 once
    /// packed), for F features with b bases each and n neighbours per basis (both set by the
    /// density of features, not the map's size).
    pub fn build(features: &[Corner], width: f64, height: f64, config: IndexConfig) -> Result<Self, HashError> {
        config.validate()?;
        if features.len() >= u32::MAX as usize / 2 {
            return Err(HashError::TooManyFeatures(features.len()));
        }
        if features.iter().any(|c| !(c.x.is_finite() && c.y.is_finite() && c.orientation.is_finite())) {
            return Err(HashError::NonFiniteFeature);
        }
        let keys = config.key_space();
        let grid = ZGrid::new(width, height, config.quadtree_cell_px);
        let points: Vec<[f32; 2]> = features.iter().map(|c| [c.x, c.y]).collect();
        let orientations: Vec<f32> = features.iter().map(|c| c.orientation).collect();
        let bisectors: Vec<f32> = features.iter().map(|c| c.bisector).collect();
        let buckets = Buckets::new(&points, config.basis_max_px);
        // The bases, numbered by group (class, then length band) and then in Z order of their
        // midpoints.
        let in_bases: Vec<bool> = features.iter().map(|c| config.basis_corner(c, 0.0)).collect();
        let mut bases: Vec<(usize, u32, Basis)> = Vec::new();
        for (i, p) in points.iter().enumerate() {
            if !in_bases[i] {
                continue;
            }
            buckets.near(p64(*p), config.basis_max_px, |j| {
                if j as usize <= i || !in_bases[j as usize] {
                    return;
                }
                let (a, b) = (&features[i], &features[j as usize]);
                let Ok(forward) = config.stored_keys(a, b) else { return };
                let Some(reverse) = BasisKeys::of(b, a) else { return };
                // One way round: the way a vote from the eye reads it (`keyed_orders`).
                let (p1, p2, k) = match forward.keyed_orders(&reverse) {
                    [false, true] => (j, i as u32, reverse),
                    _ => (i as u32, j, forward),
                };
                let group = config.group(k.class, config.length_band(k.frame.length));
                bases.push((group, grid.key(k.frame.midpoint()), Basis { p1, p2 }));
            });
        }
        bases.sort_unstable_by_key(|b| (b.0, b.1, b.2.p1, b.2.p2));
        if bases.len() >= u32::MAX as usize {
            return Err(HashError::TooManyFeatures(features.len()));
        }
        let groups = config.group_count();
        let mut group_starts = vec![0u32; groups + 1];
        for b in &bases {
            group_starts[b.0 + 1] += 1;
        }
        for g in 0..groups {
            group_starts[g + 1] += group_starts[g];
        }
        let basis_zkey: Vec<u32> = bases.iter().map(|b| b.1).collect();
        let bases: Vec<Basis> = bases.into_iter().map(|b| b.2).collect();
        // Two passes: count per bin, then fill in basis order (so each bin is sorted by id).
        let mut bin_start = vec![0u32; keys.len() + 1];
        let visit = |f: &mut dyn FnMut(u32, u32)| {
            for (id, b) in bases.iter().enumerate() {
                let (p1, p2) = (p64(points[b.p1 as usize]), p64(points[b.p2 as usize]));
                let Some(frame) = BasisFrame::new(p1, p2) else { continue };
                let phi = orientation_key(
                    orientations[b.p1 as usize] as f64,
                    orientations[b.p2 as usize] as f64,
                    frame.angle,
                );
                let r = config.neighbourhood * frame.length;
                buckets.near(frame.midpoint(), r, |k| {
                    if k == b.p1 || k == b.p2 {
                        return;
                    }
                    if let Some(bin) = keys.bin(frame.coords(p64(points[k as usize])), phi) {
                        let class = corner_class(bisectors[k as usize] as f64, frame.angle, phi);
                        f(keys.with_class(bin, class), id as u32);
                    }
                });
            }
        };
        let mut total: u64 = 0;
        visit(&mut |bin, _| {
            bin_start[bin as usize + 1] += 1;
            total += 1;
        });
        if total >= u32::MAX as u64 {
            return Err(HashError::TooManyFeatures(features.len()));
        }
        for k in 0..keys.len() {
            bin_start[k + 1] += bin_start[k];
        }
        let mut fill = bin_start.clone();
        let mut entries = vec![0u32; total as usize];
        visit(&mut |bin, id| {
            entries[fill[bin as usize] as usize] = id;
            fill[bin as usize] += 1;
        });
        let (bins, codes) = PackedBins::pack(&bin_start, &entries)?;
        let plain = PlainBins::new_if_small(bin_start, entries);
        let codes = Codes::Owned(codes);
        Ok(Self {
            config,
            keys,
            grid,
            points,
            orientations,
            bisectors,
            bases,
            basis_zkey,
            group_starts,
            bins,
            codes,
            plain,
        })
    }

    /// Checks the invariants that voting relies on (for an index read from a file): every offset
    /// and id in range, bins in order, the key space the config's. `Err` says what is wrong.
    pub fn check(&self) -> Result<(), String> {
        self.config.validate().map_err(|e| e.to_string())?;
        self.grid.check()?;
        if self.keys != self.config.key_space() {
            return Err("key space does not match the index config".into());
        }
        if self.bins.len() != self.keys.len() {
            return Err(format!("{} bins for a key space of {}", self.bins.len(), self.keys.len()));
        }
        self.bins.check(self.codes().len(), self.bases.len())?;
        // Folds, not short-circuiting searches: these run over tens of millions of words when a
        // large map loads, and folds vectorise.
        let ascending = |v: &[u32]| v.windows(2).fold(true, |ok, w| ok & (w[0] <= w[1]));
        let n = self.points.len();
        if self.orientations.len() != n || self.bisectors.len() != n {
            return Err("per-feature arrays differ in length".into());
        }
        let groups = &self.group_starts;
        let n_groups = self.config.group_count();
        if groups.len() != n_groups + 1
            || groups[0] != 0
            || !ascending(groups)
            || groups[n_groups] as usize != self.bases.len()
        {
            return Err("basis groups missing or out of order".into());
        }
        if self.basis_zkey.len() != self.bases.len() || !self.groups().all(|g| ascending(&self.basis_zkey[g])) {
            return Err("basis keys missing or out of order".into());
        }
        let top_point = self.bases.iter().fold(0u32, |m, b| m.max(b.p1).max(b.p2));
        if !self.bases.is_empty() && top_point as usize >= n {
            return Err("a basis names a feature that does not exist".into());
        }
        Ok(())
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &IndexConfig {
        &self.config
    }

    /// Map features indexed, map px.
    pub fn points(&self) -> &[[f32; 2]] {
        &self.points
    }

    /// Number of stored bases.
    pub fn basis_count(&self) -> usize {
        self.bases.len()
    }

    /// The bins' code ([`crate::packed`]). Serializing an index leaves it out: a map file
    /// writes it apart, so that loading can use it where it lies.
    pub fn codes(&self) -> &[u8] {
        self.codes.as_slice()
    }

    /// Puts back the code of an index deserialized without it; [`HashIndex::check`], then
    /// [`HashIndex::unpack_if_small`], after.
    pub fn set_codes(&mut self, codes: Vec<u8>) {
        self.codes = Codes::Owned(codes);
        self.plain = None;
    }

    /// Like [`HashIndex::set_codes`], with the code held elsewhere and only read (a mapped file).
    pub fn set_shared_codes(&mut self, codes: SharedCodes) {
        self.codes = Codes::Shared(codes);
        self.plain = None;
    }

    /// Decodes the bins into plain words as well when they fit
    /// [`crate::packed::PLAIN_MAX_BYTES`] (votes then copy runs instead of decoding them), as
    /// [`HashIndex::build`] does; larger maps keep only the code.
    pub fn unpack_if_small(&mut self) {
        self.plain = PlainBins::unpack_if_small(&self.bins, self.codes.as_slice());
    }

    /// What votes read.
    fn view(&self) -> BinsView<'_> {
        match &self.plain {
            Some(p) => BinsView::Plain(p),
            None => BinsView::Packed(&self.bins, self.codes.as_slice()),
        }
    }

    /// Number of entries.
    pub fn entry_count(&self) -> usize {
        self.bins.entry_count()
    }

    /// Number of bins.
    pub fn bin_count(&self) -> usize {
        self.keys.len()
    }

    /// The map positions of basis `id`'s two points; `None` for an unknown id.
    pub fn basis_points(&self, id: u32) -> Option<([f64; 2], [f64; 2])> {
        let b = self.bases.get(id as usize)?;
        Some((p64(self.points[b.p1 as usize]), p64(self.points[b.p2 as usize])))
    }

    /// Bytes held, by part: `(entries, bases, points, bins)`.
    pub fn memory_bytes(&self) -> MemoryAccount {
        MemoryAccount {
            entries: self.codes().len() + self.plain.as_ref().map_or(0, PlainBins::bytes),
            bases: self.bases.len() * (8 + 4),
            points: self.points.len() * (8 + 4 + 4),
            bins: self.bins.table_bytes(),
        }
    }

    /// The bases whose midpoints lie in `region` (map px), for votes that read only them: the
    /// quadtree's answer, made once per query, whose id runs are worked out group by group as
    /// votes ask for them.
    pub fn region_filter(&self, region: &Region) -> RegionFilter<'_> {
        RegionFilter {
            index: self,
            cells: self.grid.ranges(region),
            runs: vec![OnceCell::new(); self.group_starts.len() - 1],
        }
    }

    /// Each group's ids (class, then length band), as index ranges into the bases.
    fn groups(&self) -> impl Iterator<Item = std::ops::Range<usize>> + '_ {
        self.group_starts.windows(2).map(|w| w[0] as usize..w[1] as usize)
    }

    /// Votes with one eye-point basis `(e1, e2)` (indices into `eye`, eye px) for the stored
    /// bases; `filter` (this index's [`HashIndex::region_filter`]) restricts the vote to the
    /// bases of a region.
    /// Appends to `out` the best candidates, most votes first.
    ///
    /// # Runtime
    /// O(n·(bins per voting region)·(entries per bin)) for the n eye points in the basis's
    /// neighbourhood; entries per bin stay small because the key includes the orientation.
    pub fn vote(
        &self,
        eye: &[Corner],
        (e1, e2): (usize, usize),
        filter: Option<&RegionFilter>,
        cfg: &VoteConfig,
        stats: &mut VoteStats,
        out: &mut Vec<Vote>,
    ) {
        let (Some(c1), Some(c2)) = (eye.get(e1), eye.get(e2)) else { return };
        let Some(BasisKeys { frame, phi, class }) = BasisKeys::of(c1, c2) else { return };
        let dphi = cfg.orientation_tolerance_deg.to_radians();
        let reach = self.config.neighbourhood * frame.length;
        let mid = frame.midpoint();
        // Only the bases of this basis's class and of lengths its own can match at a scale the
        // map serves can be its counterpart: in each bin, their run.
        let Some(bands) = self.config.length_bands_for(frame.length) else { return };
        let Some(ids) = self
            .group_starts
            .get(self.config.group(class, *bands.start()))
            .zip(self.group_starts.get(self.config.group(class, *bands.end()) + 1))
            .map(|(&s, &e)| s..e)
        else {
            return;
        };
        let feasible = [ids];
        let regional: Vec<std::ops::Range<u32>>;
        let filter: &[std::ops::Range<u32>] = match filter {
            None => &feasible,
            Some(f) => {
                debug_assert!(std::ptr::eq(f.index, self), "a region filter of another index");
                regional = f.runs(class, bands);
                &regional
            }
        };
        if filter.is_empty() {
            return;
        }
        // Every voter's bins first, then all their ids at once (`BinsView::gather`), then the
        // count, voter by voter as the bins came.
        let (mut near, mut voter_ends): (Vec<u32>, Vec<usize>) = (Vec::new(), Vec::new());
        for (k, q) in eye.iter().enumerate() {
            if k == e1 || k == e2 {
                continue;
            }
            let qp = [q.x as f64, q.y as f64];
            let (dx, dy) = (qp[0] - mid[0], qp[1] - mid[1]);
            if dx * dx + dy * dy > (reach * 1.02).powi(2) {
                continue;
            }
            if voter_ends.len() == Tally::MAX_VOTERS as usize {
                break;
            }
            let w = frame.coords(qp);
            let r = cfg.voting_k * voting_sigma(w, cfg.feature_sigma_px, frame.length);
            let class = corner_class(q.bisector as f64, frame.angle, phi);
            stats.bins +=
                self.keys.for_each_bin_near(w, r, phi, dphi, |bin| near.push(self.keys.with_class(bin, class))) as u64;
            voter_ends.push(near.len());
        }
        let (mut ids, mut ends) = (Vec::new(), Vec::with_capacity(near.len()));
        self.view().gather(&near, Some(filter), &mut ids, &mut ends);
        stats.entries += ids.len() as u64;
        let mut tally = TALLY.with(|t| t.take());
        tally.count_bins(&ids, &ends, &voter_ends, self.bases.len(), cfg.min_votes);
        let mut best: Vec<Vote> = Vec::new();
        tally.drain(|basis, votes| best.push(Vote { basis, votes }));
        TALLY.with(|t| t.set(tally));
        most_voted(&mut best, cfg.max_candidates);
        out.extend(best);
    }

    /// The ways round the eye basis between corners `e1` and `e2` votes: those its counterpart
    /// may be stored in ([`keyed_orders`]), one for most bases, both for one that is its own
    /// reverse. (A vote the other way round reads bases the eye basis cannot be: it can only
    /// find accidents.)
    pub fn vote_orders(eye: &[Corner], (e1, e2): (usize, usize)) -> impl Iterator<Item = (usize, usize)> {
        let keyed = match (eye.get(e1), eye.get(e2)) {
            (Some(c1), Some(c2)) => keyed_orders(c1, c2),
            _ => [false, false],
        };
        [(e1, e2), (e2, e1)].into_iter().zip(keyed).filter_map(|(order, k)| k.then_some(order))
    }

    /// Whether the orientation key of the eye basis is far enough from axis-aligned that its map
    /// basis is stored (with a margin for the tolerance).
    pub fn eye_basis_usable(&self, eye: &[Corner], (e1, e2): (usize, usize), cfg: &VoteConfig) -> bool {
        let (Some(c1), Some(c2)) = (eye.get(e1), eye.get(e2)) else { return false };
        let Some((_, phi)) = BasisKeys::oriented(c1, c2) else { return false };
        self.config.stores_orientation_key(wrap_quarter(phi), cfg.orientation_tolerance_deg.to_radians())
    }

    /// The feature orientations, radians mod 90°.
    pub fn orientations(&self) -> &[f32] {
        &self.orientations
    }
}

/// The bases whose midpoints lie in a map region ([`HashIndex::region_filter`]): the quadtree's
/// cells, and each group's (class and length band's) id runs in them, found the first time a
/// vote reads that group. A query's votes read a few classes of the sixteen, and of each the
/// bands their bases' lengths can match.
pub struct RegionFilter<'a> {
    index: &'a HashIndex,
    cells: ZRanges,
    runs: Vec<OnceCell<Vec<std::ops::Range<u32>>>>,
}

impl RegionFilter<'_> {
    /// Group `g`'s ids in the region, as ascending half-open runs.
    fn group_runs(&self, g: usize) -> &[std::ops::Range<u32>] {
        let Some(cell) = self.runs.get(g) else { return &[] };
        cell.get_or_init(|| {
            let w = &self.index.group_starts[g..g + 2];
            let (start, end) = (w[0] as usize, w[1] as usize);
            self.cells
                .index_ranges(&self.index.basis_zkey[start..end])
                .map(|r| (start + r.start) as u32..(start + r.end) as u32)
                .collect()
        })
    }

    /// The ids in the region of `class`'s bases in length `bands`, as ascending half-open runs;
    /// runs that meet (no basis between their cells, or the end of one band and the start of
    /// the next) are one, because a vote pays a search per run in every bin it reads.
    fn runs(&self, class: usize, bands: std::ops::RangeInclusive<usize>) -> Vec<std::ops::Range<u32>> {
        let mut out: Vec<std::ops::Range<u32>> = Vec::new();
        for band in bands {
            for r in self.group_runs(self.index.config.group(class, band)) {
                match out.last_mut() {
                    Some(last) if last.end == r.start => last.end = r.end,
                    _ => out.push(r.clone()),
                }
            }
        }
        out
    }
}

thread_local! {
    /// Each thread's tally, kept between votes so that it is allocated and zeroed once: 1 MiB
    /// of words however large the index.
    static TALLY: std::cell::Cell<Tally> = const { std::cell::Cell::new(Tally {
        words: Vec::new(),
        runs: Vec::new(),
        counted: Vec::new(),
    }) };
}

/// Votes per basis, counted in place: a word per basis of a span of consecutive ids holding the
/// number of eye points that voted for it (low 16 bits) and the last of them (high 16), so that
/// an eye point whose bins hold a basis several times votes for it once. Every word is zero
/// between votes.
///
/// A vote's ids are counted span by span, each span's words in the same 1 MiB (256 KiB when
/// the ids span more than that: the largest maps' votes), which stay in a core's L2 cache.
/// Each bin's ids ascend, so a span's are a run at the front of what is left of each bin: the
/// bins are walked in order, each up to the span's end, and the voters come in order as they
/// would in one pass. Against sorting the ids into buckets first, with a word per basis of the
/// whole index (which this replaced): the same votes, 1 MiB instead of 4 bytes a basis (125 MiB
/// at 10,000 tiles), and on 10,000 tiles 0.62 times the instructions per id read, the query
/// about 0.95 times the time (BENCHMARKS, "The tally walks the bins span by span").
#[derive(Default)]
struct Tally {
    /// A span's words, all zero between spans.
    words: Vec<u32>,
    /// Scratch of [`Self::count_bins`], kept between votes: what is left of each bin.
    runs: Vec<BinRun>,
    /// The bases counted, with their votes.
    counted: Vec<(u32, u32)>,
}

/// What is left of a gathered bin for [`Tally::count_bins`]: its ids from `next` to `end`, the
/// `in_span` first of them in the span being counted, and its voter (1-based).
#[derive(Clone, Copy, Default)]
struct BinRun {
    next: usize,
    end: usize,
    in_span: usize,
    voter: u32,
}

/// Keeps the `n` first of `votes` in order — the most votes first, ties by basis id: a total
/// order, so the answer does not depend on the order the bases got their votes in — sorted.
///
/// On a large map thousands of bases get the few votes that chance gives, and the candidates
/// are the hundred or so above them: a histogram of the counts finds the count of the `n`-th,
/// and only the votes of at least that count are selected among and sorted.
fn most_voted(votes: &mut Vec<Vote>, n: usize) {
    let order = |a: &Vote, b: &Vote| b.votes.cmp(&a.votes).then(a.basis.cmp(&b.basis));
    if votes.len() > n && n > 0 {
        let top = votes.iter().map(|v| v.votes).max().unwrap_or(0);
        // How many votes have each count; then, from the top count down, the count at which n
        // of them are reached: the n-th's.
        let mut with_count = vec![0usize; top as usize + 1];
        for v in votes.iter() {
            with_count[v.votes as usize] += 1;
        }
        let (mut count, mut above) = (top as usize, 0);
        while count > 0 && above + with_count[count] < n {
            above += with_count[count];
            count -= 1;
        }
        votes.retain(|v| v.votes as usize >= count);
        if votes.len() > n {
            votes.select_nth_unstable_by(n - 1, order);
        }
    }
    votes.truncate(n);
    votes.sort_unstable_by(order);
}

/// Counts a vote of the `point`-th voting eye point in a tally word (votes in the low 16 bits,
/// the last voter in the high 16), unless that point has voted there already.
#[inline]
fn stamp(m: &mut u32, point: u32) {
    if *m >> 16 != point {
        *m = (point << 16) | ((*m & 0xffff) + 1);
    }
}

impl Tally {
    /// Eye points counted per vote, at most: the stamp's 16 bits. (A basis's neighbourhood holds
    /// a few hundred eye points at the detector's density; the rest of a vote beyond this many
    /// is not counted.)
    const MAX_VOTERS: u32 = u16::MAX as u32;

    /// log2 of the ids a span of [`Self::count_bins`] covers when the vote's ids fit in one:
    /// 2^18 words, 1 MiB, a core's L2 cache on this project's machine.
    const ONE_SPAN_BITS: u32 = 18;

    /// log2 of the ids a span covers when the vote's need several: 2^16 words, 256 KiB, a
    /// quarter of the L2 cache, which leaves room for the bins' ids streaming past.
    const SPAN_BITS: u32 = 16;

    /// Counts the votes of gathered bins: bin `n`'s ids are `ids[ends[n − 1]..ends[n]]`,
    /// ascending, and the bins of voter `v` (0-based) end where `voter_ends[v]` says. Ids from
    /// `bases` on are not counted, nor a bin's ids after one out of order. Only the bases with
    /// `min_votes` votes or more are kept (on a large map most have one).
    fn count_bins(&mut self, ids: &[u32], ends: &[u32], voter_ends: &[usize], bases: usize, min_votes: u32) {
        // Ids past the last bin's end belong to no bin.
        let ids = &ids[..ends.last().map_or(0, |&e| (e as usize).min(ids.len()))];
        let (lo, hi) = ids.iter().fold((u32::MAX, 0), |(lo, hi), &id| (lo.min(id), hi.max(id)));
        let end = (hi as u64 + 1).min(bases as u64);
        if lo as u64 >= end {
            return;
        }
        let bits = if end - lo as u64 <= 1 << Self::ONE_SPAN_BITS { Self::ONE_SPAN_BITS } else { Self::SPAN_BITS };
        let mut runs = std::mem::take(&mut self.runs);
        runs.clear();
        let (mut voter, mut start) = (0, 0);
        for (n, &e) in ends.iter().enumerate() {
            while voter_ends.get(voter).is_some_and(|&v| v <= n) {
                voter += 1;
            }
            let e = (e as usize).clamp(start, ids.len());
            runs.push(BinRun { next: start, end: e, in_span: 0, voter: voter as u32 + 1 });
            start = e;
        }
        self.words.resize(1 << Self::ONE_SPAN_BITS, 0);
        let Ok(words) = <&mut [u32; 1 << Self::ONE_SPAN_BITS]>::try_from(self.words.as_mut_slice()) else {
            unreachable!("resized to a span's words")
        };
        const MASK: u32 = (1 << Tally::ONE_SPAN_BITS) - 1;
        let counted = &mut self.counted;
        let mut first = lo as u64;
        while first < end {
            let limit = (first + (1 << bits)).min(end);
            // An id's place in the span, which holds the ids with a place below `span` (and an id
            // before the span, out of order, none): the mask only spares the bounds check.
            let (base, span) = (first as u32, (limit - first) as u32);
            // Each bin's run of ids in the span, counted in turn; then the same runs again, each
            // counted basis read out at its first id and its word cleared.
            for run in runs.iter_mut() {
                let mut n = 0;
                for &id in ids.get(run.next..run.end).unwrap_or_default() {
                    let place = id.wrapping_sub(base);
                    if place >= span {
                        break;
                    }
                    stamp(&mut words[(place & MASK) as usize], run.voter);
                    n += 1;
                }
                run.in_span = n;
            }
            for run in runs.iter_mut() {
                for &id in ids.get(run.next..run.next + run.in_span).unwrap_or_default() {
                    let m = &mut words[(id.wrapping_sub(base) & MASK) as usize];
                    let votes = *m & 0xffff;
                    *m = 0;
                    if votes >= min_votes.max(1) {
                        counted.push((id, votes));
                    }
                }
                run.next += run.in_span;
            }
            first = limit;
        }
        self.runs = runs;
    }

    /// Hands each basis counted with its votes to `f`, and clears the list.
    fn drain(&mut self, mut f: impl FnMut(u32, u32)) {
        for (id, votes) in self.counted.drain(..) {
            f(id, votes);
        }
    }
}

/// Where an index's bytes go.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct MemoryAccount {
    /// Hash entries: the bins' Rice code (about 2 bytes an entry), and for maps small enough
    /// the same entries as plain words (4 bytes each).
    pub entries: usize,
    /// Bases (two feature ids and a Z key).
    pub bases: usize,
    /// Feature positions, orientations and corner directions.
    pub points: usize,
    /// The bins' table: entry counts, Rice parameters and block heads.
    pub bins: usize,
}

impl MemoryAccount {
    /// The total.
    pub fn total(&self) -> usize {
        self.entries + self.bases + self.points + self.bins
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// L-corners of a layout turned by `grid` rad: scattered over 600 × 600 px (900 of them are
    /// about an eye-point's density), each opening into one of the four quadrants, edges along
    /// the grid.
    fn l_corners(grid: f32, n: usize, seed: u64) -> Vec<Corner> {
        let mut next = crate::unit_sequence(seed);
        let wrap = |a: f32| (a + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU) - std::f32::consts::PI;
        (0..n)
            .map(|_| {
                let (x, y, k) = (600.0 * next(), 600.0 * next(), (4.0 * next()) as u32);
                let bisector = wrap(grid + std::f32::consts::FRAC_PI_4 + k as f32 * std::f32::consts::FRAC_PI_2);
                Corner { x, y, strength: 0.5, orientation: grid, bisector }
            })
            .collect()
    }

    /// The corners seen through a similarity of `angle` rad and `scale`.
    fn seen(map: &[Corner], angle: f32, scale: f32) -> Vec<Corner> {
        let (c, s) = (scale * angle.cos(), scale * angle.sin());
        let wrap = |a: f32, period: f32| (a + period / 2.0).rem_euclid(period) - period / 2.0;
        map.iter()
            .map(|m| Corner {
                x: c * m.x - s * m.y + 40.0,
                y: s * m.x + c * m.y - 25.0,
                strength: m.strength,
                orientation: wrap(m.orientation + angle, std::f32::consts::FRAC_PI_2),
                bisector: wrap(m.bisector + angle, std::f32::consts::TAU),
            })
            .collect()
    }

    #[test]
    fn a_vote_of_its_own_class_finds_the_true_basis_first_and_a_region_keeps_only_its_bases() {
        let map = l_corners(0.3, 900, 11);
        let index = HashIndex::build(&map, 600.0, 600.0, IndexConfig::default()).unwrap();
        let bands = index.config.length_bands as usize;
        let classes_used: Vec<usize> = (0..BASIS_CLASSES)
            .filter(|c| index.group_starts[(c + 1) * bands] > index.group_starts[c * bands])
            .collect();
        // Of the 16 classes of two L-corners, the 10 that are no larger than their reverse's:
        // each basis is stored the way round of the smaller.
        let n = CORNER_CLASSES as usize;
        let reverse = |c: usize| (c % n + 2) % 4 * n + (c / n + 2) % 4;
        assert_eq!(classes_used.len(), 10, "{:?}", index.group_starts);
        assert!(classes_used.iter().all(|&c| c <= reverse(c)), "{classes_used:?}");
        let eye = seen(&map, 0.9, 1.1);
        let cfg = VoteConfig::default();
        let near = |a: [f64; 2], b: [f32; 2]| (a[0] - b[0] as f64).hypot(a[1] - b[1] as f64) < 1e-3;
        let (mut tried, mut regional_votes) = (0, 0);
        for i in 0..map.len() {
            for j in i + 1..map.len() {
                let d = (map[i].x - map[j].x).hypot(map[i].y - map[j].y) as f64;
                if !(45.0..75.0).contains(&d) || !index.eye_basis_usable(&eye, (i, j), &cfg) || tried == 20 {
                    continue;
                }
                tried += 1;
                let is_true = |v: &Vote| {
                    index.basis_points(v.basis).is_some_and(|(p, q)| {
                        let (a, b) = ([map[i].x, map[i].y], [map[j].x, map[j].y]);
                        (near(p, a) && near(q, b)) || (near(p, b) && near(q, a))
                    })
                };
                let mut best = Vec::new();
                for order in HashIndex::vote_orders(&eye, (i, j)) {
                    let mut votes = Vec::new();
                    index.vote(&eye, order, None, &cfg, &mut VoteStats::default(), &mut votes);
                    best.extend(votes.first().copied());
                }
                assert!(best.iter().any(is_true), "basis ({i}, {j}): {best:?}");
                // A region around the basis keeps it, and its vote is the whole vote's, for the
                // bases whose midpoints lie in the region (give or take a cell of the Z grid).
                let (p, q) = ([map[i].x as f64, map[i].y as f64], [map[j].x as f64, map[j].y as f64]);
                let mid = [(p[0] + q[0]) / 2.0, (p[1] + q[1]) / 2.0];
                let region = Region::new(mid[0] - 50.0, mid[1] - 50.0, mid[0] + 50.0, mid[1] + 50.0);
                let filter = index.region_filter(&region);
                let every = VoteConfig { min_votes: 1, max_candidates: usize::MAX, ..cfg.clone() };
                for order in HashIndex::vote_orders(&eye, (i, j)) {
                    let (mut all, mut regional) = (Vec::new(), Vec::new());
                    index.vote(&eye, order, None, &every, &mut VoteStats::default(), &mut all);
                    index.vote(&eye, order, Some(&filter), &every, &mut VoteStats::default(), &mut regional);
                    assert!(regional.len() < all.len(), "the region left out nothing");
                    regional_votes += regional.len();
                    for v in &regional {
                        assert!(all.contains(v), "{v:?} is not in the whole vote");
                        let (a, b) = index.basis_points(v.basis).unwrap();
                        let m = [(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0];
                        assert!(region.grown(index.grid.cell_px()).contains(m), "basis at {m:?} outside {region:?}");
                    }
                    assert_eq!(
                        regional.iter().any(is_true),
                        all.iter().any(is_true),
                        "basis ({i}, {j}) lost in its region"
                    );
                }
            }
        }
        assert_eq!(tried, 20);
        assert!(regional_votes > 40, "{regional_votes} regional votes");
    }

    #[test]
    fn votes_read_every_length_a_scale_of_the_range_can_match_and_few_others() {
        let map = l_corners(0.3, 900, 11);
        let banded = HashIndex::build(&map, 600.0, 600.0, IndexConfig::default()).unwrap();
        let one_band = IndexConfig { length_bands: 1, ..IndexConfig::default() };
        let whole = HashIndex::build(&map, 600.0, 600.0, one_band).unwrap();
        assert_eq!(banded.entry_count(), whole.entry_count());
        let eye = seen(&map, 0.9, 1.1);
        let every = VoteConfig { min_votes: 1, max_candidates: usize::MAX, ..VoteConfig::default() };
        let [s0, s1] = banded.config.verified_scales();
        // Each vote by its map basis's two points, with the scale its pose would have.
        let votes = |index: &HashIndex, order: (usize, usize)| {
            let mut votes = Vec::new();
            index.vote(&eye, order, None, &every, &mut VoteStats::default(), &mut votes);
            let (c1, c2) = (&eye[order.0], &eye[order.1]);
            let eye_px = ((c2.x - c1.x) as f64).hypot((c2.y - c1.y) as f64);
            let mut out: Vec<([u64; 4], u32, f64)> = votes
                .iter()
                .map(|v| {
                    let (a, b) = index.basis_points(v.basis).unwrap();
                    let scale = (b[0] - a[0]).hypot(b[1] - a[1]) / eye_px;
                    ([a[0].to_bits(), a[1].to_bits(), b[0].to_bits(), b[1].to_bits()], v.votes, scale)
                })
                .collect();
            out.sort_by_key(|v| v.0);
            out
        };
        let served = |s: f64| s >= s0 && s <= s1;
        let (mut tried, mut read, mut left_out) = (0, 0, 0);
        for i in (0..map.len()).step_by(7) {
            for j in i + 1..map.len() {
                let d = (eye[i].x - eye[j].x).hypot(eye[i].y - eye[j].y) as f64;
                // Eye bases of every length a vote takes, short and long ones too.
                if !(30.0..100.0).contains(&d) || !banded.eye_basis_usable(&eye, (i, j), &every) || tried == 60 {
                    continue;
                }
                tried += 1;
                let (b, w) = (votes(&banded, (i, j)), votes(&whole, (i, j)));
                // The same counts for every basis the banded vote reads, and it reads every one
                // whose pose lies at a scale served.
                for v in &b {
                    assert!(w.iter().any(|u| u.0 == v.0 && u.1 == v.1), "basis {v:?} voted only with bands");
                }
                for u in w.iter().filter(|u| served(u.2)) {
                    assert!(b.iter().any(|v| v.0 == u.0), "basis {u:?} at a served scale left out");
                }
                read += b.len();
                left_out += w.len() - b.len();
            }
        }
        assert_eq!(tried, 60);
        assert!(left_out > read / 10, "{left_out} bases left out, {read} read");
    }

    /// The bases of `bins` (voter `v`'s bins ending at `voter_ends[v]`) with at least
    /// `min_votes` voters among those below `bases`, counted the plain way: a set of voters per
    /// basis.
    fn votes_by_sets(bins: &[Vec<u32>], voter_ends: &[usize], bases: u32, min_votes: u32) -> Vec<(u32, u32)> {
        let mut voters: std::collections::BTreeMap<u32, std::collections::BTreeSet<usize>> = Default::default();
        for (n, bin) in bins.iter().enumerate() {
            let voter = voter_ends.iter().take_while(|&&e| e <= n).count();
            for &id in bin.iter().filter(|&&id| id < bases) {
                voters.entry(id).or_default().insert(voter);
            }
        }
        voters.into_iter().map(|(id, v)| (id, v.len() as u32)).filter(|&(_, v)| v >= min_votes).collect()
    }

    /// `bins` laid out as a vote gathers them, counted by a tally, its counts sorted by basis.
    fn tallied(
        tally: &mut Tally,
        bins: &[Vec<u32>],
        voter_ends: &[usize],
        bases: u32,
        min_votes: u32,
    ) -> Vec<(u32, u32)> {
        let (mut ids, mut ends) = (Vec::new(), Vec::new());
        for b in bins {
            ids.extend_from_slice(b);
            ends.push(ids.len() as u32);
        }
        tally.count_bins(&ids, &ends, voter_ends, bases as usize, min_votes);
        let mut got = Vec::new();
        tally.drain(|b, v| got.push((b, v)));
        got.sort_unstable();
        got
    }

    #[test]
    fn a_tally_counts_each_eye_point_once_per_basis_and_is_clear_after_draining() {
        let mut tally = Tally::default();
        // Point 1's bins hold basis 3 twice and basis 7 once; point 2's hold 3 and 9.
        let bins = vec![vec![3, 3, 7], vec![3], vec![3, 9]];
        assert_eq!(tallied(&mut tally, &bins, &[2, 3], 10, 0), vec![(3, 2), (7, 1), (9, 1)]);
        assert!(tally.words.iter().all(|&m| m == 0) && tally.counted.is_empty());
        // Reused, it starts from nothing; ids beyond the index are ignored, and so are a bin's
        // ids after one out of order.
        assert_eq!(tallied(&mut tally, &[vec![3, 15, 99]], &[1], 20, 0), vec![(3, 1), (15, 1)]);
        assert_eq!(tallied(&mut tally, &[vec![3, 300_000, 15]], &[1], 400_000, 0), vec![(3, 1), (300_000, 1)]);
        assert!(tally.words.iter().all(|&m| m == 0));
    }

    proptest::proptest! {
        /// The votes kept are the first of a full sort, in its order, whatever the counts.
        #[test]
        fn the_most_voted_are_those_a_full_sort_puts_first(
            counts in proptest::collection::vec(proptest::prop_oneof![2u32..5, 2u32..40, 0u32..70_000], 0..400),
            n in 0usize..60,
        ) {
            let mut votes: Vec<Vote> =
                counts.iter().enumerate().map(|(i, &votes)| Vote { basis: (i as u32).wrapping_mul(2_654_435_761), votes }).collect();
            let mut want = votes.clone();
            want.sort_by(|a, b| b.votes.cmp(&a.votes).then(a.basis.cmp(&b.basis)));
            want.truncate(n);
            most_voted(&mut votes, n);
            proptest::prop_assert_eq!(votes, want);
        }

        /// Bins whose ids span more than one span of words are counted span by span; the
        /// counts of at least `min_votes` are those a set of voters per basis gives.
        #[test]
        fn a_tally_counted_span_by_span_gives_the_counts_of_sets_of_voters(
            bins in proptest::collection::vec(
                proptest::collection::vec(proptest::prop_oneof![0u32..40, 0u32..300_000, 299_990u32..300_000], 0..30),
                0..60,
            ),
            voters in proptest::collection::vec(0usize..6, 0..60),
            min_votes in 0u32..4,
        ) {
            // Each bin's ids ascend, as a vote gathers them.
            let bins: Vec<Vec<u32>> = bins.into_iter().map(|mut b| { b.sort_unstable(); b }).collect();
            // Each voter's bins end where the running sum of its bin count says.
            let mut voter_ends: Vec<usize> = voters.iter().scan(0, |e, &n| { *e = (*e + n).min(bins.len()); Some(*e) }).collect();
            voter_ends.push(bins.len());
            // Ids from 299,995 on lie beyond the index, in its last span.
            let mut tally = Tally::default();
            let got = tallied(&mut tally, &bins, &voter_ends, 299_995, min_votes);
            proptest::prop_assert_eq!(got, votes_by_sets(&bins, &voter_ends, 299_995, min_votes));
            proptest::prop_assert!(tally.words.iter().all(|&m| m == 0));
        }
    }

    #[test]
    fn buckets_find_every_point_near_a_centre_however_sparse_the_points() {
        // Dense clusters far apart: a dense grid over their extent would hold 10¹⁰ cells.
        let mut pts: Vec<[f32; 2]> = Vec::new();
        for (cx, cy) in [(10.0f32, 10.0f32), (4.0e6, 3.0e6), (9.9e6, 20.0)] {
            for k in 0..50 {
                pts.push([cx + (k % 7) as f32 * 13.0, cy + (k / 7) as f32 * 11.0]);
            }
        }
        let b = Buckets::new(&pts, 40.0);
        for c in [[30.0, 40.0], [4.0e6 + 40.0, 3.0e6 + 30.0], [9.9e6, 0.0], [-100.0, -100.0]] {
            let mut got = Vec::new();
            b.near(c, 50.0, |n| got.push(n));
            got.sort_unstable();
            // Every point within r is visited (more may be: buckets are squares).
            for (n, p) in pts.iter().enumerate() {
                if (p[0] as f64 - c[0]).hypot(p[1] as f64 - c[1]) <= 50.0 {
                    assert!(got.binary_search(&(n as u32)).is_ok(), "point {n} at {p:?} missed from {c:?}");
                }
            }
            // And no point far away (negative coordinates clamp to the first row and column).
            let c0 = [c[0].max(0.0), c[1].max(0.0)];
            assert!(got.iter().all(|&n| (pts[n as usize][0] as f64 - c0[0]).abs() <= 50.0 + 80.0));
        }
    }

    /// The index stores a basis for exactly the pairs `stored_basis` admits, once each and the
    /// way round its class says, and
    /// `stored_basis` names why the others are left out: corners at odd angles, pairs too close
    /// or too far, and pairs along the layout's axes all occur among these corners.
    #[test]
    fn the_index_stores_exactly_the_bases_stored_basis_admits() {
        let mut corners = l_corners(0.3, 400, 77);
        let mut next = crate::unit_sequence(78);
        for c in corners.iter_mut().step_by(3) {
            c.bisector += (next() - 0.5) * 1.2;
        }
        // Twenty pairs 55 px apart along the layout's axis (orientation key 0), copies of L-corners.
        let (cos, sin) = (0.3f32.cos(), 0.3f32.sin());
        for k in 1..=20 {
            let (x, y) = (300.0, 20.0 * k as f32);
            corners.push(Corner { x, y, ..corners[3 * k + 1] });
            corners.push(Corner { x: x + 55.0 * cos, y: y + 55.0 * sin, ..corners[3 * k + 1] });
        }
        let config = IndexConfig::default();
        let index = HashIndex::build(&corners, 600.0, 600.0, config.clone()).unwrap();
        // Each one way round, the way a vote reads it.
        let keyed = |b: &Basis| keyed_orders(&corners[b.p1 as usize], &corners[b.p2 as usize])[0];
        assert!(index.bases.iter().all(keyed));
        let mut stored: Vec<(u32, u32)> = index.bases.iter().map(|b| (b.p1.min(b.p2), b.p1.max(b.p2))).collect();
        stored.sort_unstable();
        let mut admitted = Vec::new();
        let mut why = std::collections::BTreeMap::new();
        for i in 0..corners.len() {
            for j in i + 1..corners.len() {
                match config.stored_basis(&corners[i], &corners[j]) {
                    Ok(()) => admitted.push((i as u32, j as u32)),
                    Err(e)
                        if ((corners[j].x - corners[i].x).hypot(corners[j].y - corners[i].y) as f64)
                            < config.basis_max_px * 1.5 =>
                    {
                        *why.entry(e).or_insert(0) += 1
                    }
                    Err(_) => {}
                }
            }
        }
        assert!(admitted.len() > 100, "{} bases", admitted.len());
        assert_eq!(stored, admitted);
        for e in [Unstored::NotLCorner, Unstored::Length, Unstored::OrientationKey] {
            assert!(why.get(&e).copied().unwrap_or(0) > 0, "no pair left out for {e:?}: {why:?}");
        }
    }
}

//! Invariant keys: the basis frame, the rehashing map, and quantisation into bins.
//!
//! A basis is an ordered pair of points `(p1, p2)`; any point `q` has basis-frame coordinates
//! `w = (u, v)` with `p1 → (0, 0)` and `p2 → (1, 0)`, unchanged by any similarity (BRIEF §2.2).
//! The key of `q` under the basis also holds the basis's *orientation key* `φ`: the dominant edge
//! direction at the basis points (mod 90°) measured from the basis direction, likewise invariant
//! and polarity-free. With `φ` in the key, bins stay sparse as the map grows.
//!
//! Rehashing (BRIEF §2.3, `docs/REHASHING.md`): with i.i.d. isotropic position error σ on the three
//! points, `w` has isotropic error of per-axis variance `(2σ²/L²)(e² + s²)`, `s = |w − m|`,
//! `m = (½, 0)`, `e² = ¾`. The polar map `ρ = ½·ln(1 + s²/e²)`, `θ = atan2(v, u − ½)` has Jacobian
//! determinant `1/(e² + s²)`, so every voting region has the same area in `(ρ, θ)`; bins of equal
//! size then hold equal voting regions.

use serde::{Deserialize, Serialize};
use waferloc_features::Corner;

/// `e²` of the error model: the variance floor at the basis midpoint, in basis units.
pub const E2: f64 = 0.75;

/// How basis-frame coordinates are quantised.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Binning {
    /// Equal-area polar remap `(ρ, θ)` about the basis midpoint: equal voting regions per bin.
    Rehashed,
    /// Plain `(u, v)` grid over the neighbourhood's bounding square, for comparison.
    Plain,
}

/// A basis: the similarity that maps the pair `(p1, p2)` to `(0, 0), (1, 0)`.
#[derive(Clone, Copy, Debug)]
pub struct BasisFrame {
    origin: [f64; 2],
    /// Rotation by −β divided by L: `[cos β / L, sin β / L]`.
    rot: [f64; 2],
    /// Basis length, px.
    pub length: f64,
    /// Basis direction β, radians.
    pub angle: f64,
}

impl BasisFrame {
    /// The frame of `(p1, p2)`; `None` when the points coincide.
    pub fn new(p1: [f64; 2], p2: [f64; 2]) -> Option<Self> {
        let (dx, dy) = (p2[0] - p1[0], p2[1] - p1[1]);
        let l2 = dx * dx + dy * dy;
        if l2.is_nan() || l2 <= 1e-12 {
            return None;
        }
        Some(Self { origin: p1, rot: [dx / l2, dy / l2], length: l2.sqrt(), angle: dy.atan2(dx) })
    }

    /// The basis-frame coordinates `(u, v)` of `q`.
    pub fn coords(&self, q: [f64; 2]) -> [f64; 2] {
        let (x, y) = (q[0] - self.origin[0], q[1] - self.origin[1]);
        [self.rot[0] * x + self.rot[1] * y, -self.rot[1] * x + self.rot[0] * y]
    }

    /// The midpoint of the basis, px.
    pub fn midpoint(&self) -> [f64; 2] {
        let l2 = self.length * self.length;
        [self.origin[0] + self.rot[0] * l2 / 2.0, self.origin[1] + self.rot[1] * l2 / 2.0]
    }
}

/// What a basis from corner `a` to corner `b` is keyed by: its frame, its orientation key
/// ([`orientation_key`]) and its class ([`basis_class`]). The index stores and the vote looks up
/// bases by these, so both compute them here.
#[derive(Clone, Copy, Debug)]
pub struct BasisKeys {
    /// The frame of `(a, b)`.
    pub frame: BasisFrame,
    /// The orientation key φ, radians in `[-π/4, π/4)`.
    pub phi: f64,
    /// The class of the basis.
    pub class: usize,
}

impl BasisKeys {
    /// The keys of the basis from `a` to `b`; `None` when the corners coincide.
    pub fn of(a: &Corner, b: &Corner) -> Option<Self> {
        let (frame, phi) = Self::oriented(a, b)?;
        let class = basis_class(a.bisector as f64, b.bisector as f64, frame.angle, phi);
        Some(Self { frame, phi, class })
    }

    /// [`keyed_orders`] of the basis these are the keys of, `reverse` being its keys turned
    /// round: `[self's way, reverse's way]`.
    pub fn keyed_orders(&self, reverse: &Self) -> [bool; 2] {
        [self.class <= reverse.class, reverse.class <= self.class]
    }

    /// The frame and orientation key alone, for what depends on no class (whether the index
    /// stores bases of that key); `None` when the corners coincide.
    pub fn oriented(a: &Corner, b: &Corner) -> Option<(BasisFrame, f64)> {
        let frame = BasisFrame::new([a.x as f64, a.y as f64], [b.x as f64, b.y as f64])?;
        let phi = orientation_key(a.orientation as f64, b.orientation as f64, frame.angle);
        Some((frame, phi))
    }
}

/// The ways round the index keys a basis between corners `a` and `b`: `[a → b, b → a]`.
///
/// Turned round, a basis's direction turns by 180°, so each corner opens into the quadrant
/// opposite the one it opened into ([`corner_class`] + 2 mod 4) and the two swap: the basis's
/// class ([`basis_class`]) becomes another, unless it is its own reverse's (corners opening
/// into opposite quadrants). The index stores each basis one way round, the way of the smaller
/// class, so that a vote from an eye basis whose classes are the map's reads its counterpart
/// one way round, not both. When the classes are equal either way may be the stored one, and
/// both are keyed. Two corners that coincide are keyed neither way.
///
/// ```
/// use waferloc_features::Corner;
/// use waferloc_hash::key::keyed_orders;
/// let l = |x: f32, bisector: f32| Corner { x, y: 10.0, strength: 1.0, orientation: 0.0, bisector };
/// let quarter = std::f32::consts::FRAC_PI_2;
/// // Both open the same way (up-right): class (0, 0) from the first, (2, 2) turned round.
/// assert_eq!(keyed_orders(&l(0.0, 0.785), &l(60.0, 0.785)), [true, false]);
/// assert_eq!(keyed_orders(&l(60.0, 0.785), &l(0.0, 0.785)), [false, true]);
/// // Opening into opposite quadrants, the basis is its own reverse: both ways.
/// assert_eq!(keyed_orders(&l(0.0, 0.785), &l(60.0, 0.785 + 2.0 * quarter)), [true, true]);
/// ```
pub fn keyed_orders(a: &Corner, b: &Corner) -> [bool; 2] {
    match (BasisKeys::of(a, b), BasisKeys::of(b, a)) {
        (Some(ab), Some(ba)) => ab.keyed_orders(&ba),
        _ => [false, false],
    }
}

/// The mean of two orientations modulo 90° (on the circle of quadrupled angles).
pub fn mean_orientation(o1: f64, o2: f64) -> f64 {
    let (s, c) = ((4.0 * o1).sin() + (4.0 * o2).sin(), (4.0 * o1).cos() + (4.0 * o2).cos());
    s.atan2(c) / 4.0
}

/// Wraps into `[-π/4, π/4)`.
pub fn wrap_quarter(a: f64) -> f64 {
    let q = std::f64::consts::FRAC_PI_2;
    let v = (a + q / 2.0).rem_euclid(q) - q / 2.0;
    if v >= q / 2.0 {
        v - q
    } else {
        v
    }
}

/// The orientation key `φ ∈ [-π/4, π/4)` of a basis of direction `angle` whose points have edge
/// orientations `o1`, `o2` (mod 90°): unchanged by rotation, scale, translation and polarity.
pub fn orientation_key(o1: f64, o2: f64, angle: f64) -> f64 {
    wrap_quarter(mean_orientation(o1, o2) - angle)
}

/// The quantised key space.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct KeySpace {
    /// The binning.
    pub binning: Binning,
    /// Neighbourhood radius about the basis midpoint, basis lengths.
    pub radius: f64,
    /// Bins along the first coordinate (ρ or u).
    pub bins_a: u32,
    /// Bins along the second coordinate (θ or v).
    pub bins_b: u32,
    /// Bins of the orientation key over 90°.
    pub bins_phi: u32,
    /// Classes of corner direction per point ([`corner_class`]): [`CORNER_CLASSES`], or 1 to
    /// ignore directions.
    pub corner_classes: u32,
}

/// Direction classes of a corner ([`corner_class`]): four quadrants, and none.
pub const CORNER_CLASSES: u32 = 5;

/// The direction class of a corner under a basis of direction `angle` and orientation key `phi`:
/// which quadrant, counted from the layout axis nearest the basis direction (`angle + phi`), its
/// bisector points into (0–3), or 4 when it has no direction. Invariant under similarities and
/// polarity; for Manhattan L-corners the bisector sits mid-quadrant, 45° from either boundary.
pub fn corner_class(bisector: f64, angle: f64, phi: f64) -> u32 {
    if !bisector.is_finite() {
        return 4;
    }
    let q = std::f64::consts::FRAC_PI_2;
    (((bisector - angle - phi).rem_euclid(std::f64::consts::TAU) / q).floor() as u32).min(3)
}

/// Classes of a basis by its two corners' direction classes ([`corner_class`]).
pub const BASIS_CLASSES: usize = (CORNER_CLASSES * CORNER_CLASSES) as usize;

/// The class of a basis from `p1` to `p2` (direction `angle`, orientation key `phi`) whose
/// corners' bisectors are `bisector1` and `bisector2`: which quadrant each corner opens into,
/// counted as [`corner_class`] counts a neighbour's. Invariant under similarities and polarity;
/// for the index's bases, both L-corners, each bisector lies 45° from its quadrant's edges, so a
/// basis's class survives blur, noise and a few degrees' error in the grid's orientation.
pub fn basis_class(bisector1: f64, bisector2: f64, angle: f64, phi: f64) -> usize {
    (corner_class(bisector1, angle, phi) * CORNER_CLASSES + corner_class(bisector2, angle, phi)) as usize
}

/// `ρ(s)` of the equal-area remap.
pub fn rho(s: f64) -> f64 {
    0.5 * (s * s / E2).ln_1p()
}

impl KeySpace {
    /// Total number of bins.
    pub fn len(&self) -> usize {
        self.bins_a as usize * self.bins_b as usize * self.bins_phi as usize * self.corner_classes.max(1) as usize
    }

    /// The bin of class `class` within the geometric bin `bin` (from [`KeySpace::bin`] or
    /// [`KeySpace::for_each_bin_near`]).
    pub fn with_class(&self, bin: u32, class: u32) -> u32 {
        let c = self.corner_classes.max(1);
        bin * c + class.min(c - 1)
    }

    /// True when the space has no bins.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn bin_index(&self, phi: u32, a: u32, b: u32) -> u32 {
        (phi * self.bins_a + a) * self.bins_b + b
    }

    fn phi_bin(&self, phi: f64) -> i64 {
        let q = std::f64::consts::FRAC_PI_2;
        ((phi + q / 2.0) / q * self.bins_phi as f64).floor() as i64
    }

    /// The bin of the point at `w` under a basis with orientation key `phi`; `None` outside the
    /// neighbourhood.
    pub fn bin(&self, w: [f64; 2], phi: f64) -> Option<u32> {
        let (du, dv) = (w[0] - 0.5, w[1]);
        // Not `hypot`: its overflow guard is not needed at these magnitudes, and it is slow.
        let s = (du * du + dv * dv).sqrt();
        if s > self.radius {
            return None;
        }
        let ip = self.phi_bin(phi).rem_euclid(self.bins_phi as i64) as u32;
        let (a, b) = match self.binning {
            Binning::Rehashed => {
                let t = dv.atan2(du);
                let a = rho(s) / rho(self.radius) * self.bins_a as f64;
                let b = (t + std::f64::consts::PI) / std::f64::consts::TAU * self.bins_b as f64;
                (a, b)
            }
            Binning::Plain => {
                let a = (du + self.radius) / (2.0 * self.radius) * self.bins_a as f64;
                let b = (dv + self.radius) / (2.0 * self.radius) * self.bins_b as f64;
                (a, b)
            }
        };
        let a = (a.floor() as i64).clamp(0, self.bins_a as i64 - 1) as u32;
        let b = (b.floor() as i64).rem_euclid(self.bins_b as i64) as u32;
        let b = if self.binning == Binning::Plain { b.min(self.bins_b - 1) } else { b };
        Some(self.bin_index(ip, a, b))
    }

    /// Calls `f` with every bin that the voting region — the disc of radius `r` about `w` —
    /// and the orientation window `phi ± dphi` meet. Returns the number of bins visited.
    pub fn for_each_bin_near(&self, w: [f64; 2], r: f64, phi: f64, dphi: f64, mut f: impl FnMut(u32)) -> usize {
        let (du, dv) = (w[0] - 0.5, w[1]);
        let s = (du * du + dv * dv).sqrt();
        if s - r > self.radius {
            return 0;
        }
        let p0 = self.phi_bin(phi - dphi);
        let p1 = self.phi_bin(phi + dphi);
        let (a_lo, a_hi, b_lo, b_hi, b_wraps) = match self.binning {
            Binning::Rehashed => {
                let scale = self.bins_a as f64 / rho(self.radius);
                let a_lo = (rho((s - r).max(0.0)) * scale).floor() as i64;
                let a_hi = (rho((s + r).min(self.radius)) * scale).floor() as i64;
                let nb = self.bins_b as f64;
                if r >= s {
                    (a_lo, a_hi, 0, self.bins_b as i64 - 1, false)
                } else {
                    let t = dv.atan2(du);
                    let dt = (r / s).asin();
                    let to_b = |x: f64| ((x + std::f64::consts::PI) / std::f64::consts::TAU * nb).floor() as i64;
                    (a_lo, a_hi, to_b(t - dt), to_b(t + dt), true)
                }
            }
            Binning::Plain => {
                let k = self.bins_a as f64 / (2.0 * self.radius);
                let kb = self.bins_b as f64 / (2.0 * self.radius);
                (
                    ((du - r + self.radius) * k).floor() as i64,
                    ((du + r + self.radius) * k).floor() as i64,
                    ((dv - r + self.radius) * kb).floor() as i64,
                    ((dv + r + self.radius) * kb).floor() as i64,
                    false,
                )
            }
        };
        let (a_lo, a_hi) = (a_lo.max(0), a_hi.min(self.bins_a as i64 - 1));
        let nb = self.bins_b as i64;
        let (b_lo, b_hi) = if b_wraps {
            if b_hi - b_lo + 1 >= nb {
                (0, nb - 1)
            } else {
                (b_lo, b_hi)
            }
        } else {
            (b_lo.max(0), b_hi.min(nb - 1))
        };
        let mut visited = 0;
        for p in p0..=p1 {
            let ip = p.rem_euclid(self.bins_phi as i64) as u32;
            for a in a_lo..=a_hi {
                for b in b_lo..=b_hi {
                    f(self.bin_index(ip, a as u32, b.rem_euclid(nb) as u32));
                    visited += 1;
                }
            }
        }
        visited
    }
}

/// The per-axis standard deviation of the error of `w`, in basis units, for position error
/// `sigma_px` on each of the three points of both images and basis length `length_px`
/// (first-order propagation; see the module docs).
pub fn voting_sigma(w: [f64; 2], sigma_px: f64, length_px: f64) -> f64 {
    let s2 = (w[0] - 0.5).powi(2) + w[1] * w[1];
    // Two images, each with variance (2σ²/L²)(e² + s²).
    2.0 * sigma_px / length_px * (E2 + s2).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};

    /// Monte-Carlo check of the error model and of the equal-area remap (docs/REHASHING.md):
    /// perturb the three points with isotropic Gaussian noise, and compare the spread of `w` with
    /// `(2σ²/L²)(e² + s²)` per axis, and the area of the spread in `(ρ, θ)` across `s`.
    #[test]
    fn monte_carlo_error_model_and_equal_areas() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(42);
        let (sigma, l) = (0.3, 50.0);
        let mut areas = Vec::new();
        for &(s, t) in &[(0.15, 0.3), (0.4, 2.0), (0.7, -1.0), (1.0, 2.8)] {
            let w0 = [0.5 + s * f64::cos(t), s * f64::sin(t)];
            let (p1, p2) = ([0.0, 0.0], [l, 0.0]);
            let q = [w0[0] * l, w0[1] * l];
            let n = 40_000;
            let mut gauss = || {
                let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-300), rng.random());
                sigma * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
            };
            let mut ws = Vec::with_capacity(n);
            for _ in 0..n {
                let j = |p: [f64; 2], g: &mut dyn FnMut() -> f64| [p[0] + g(), p[1] + g()];
                let f = BasisFrame::new(j(p1, &mut gauss), j(p2, &mut gauss)).unwrap();
                ws.push(f.coords(j(q, &mut gauss)));
            }
            let var = |k: usize| {
                let m = ws.iter().map(|w| w[k]).sum::<f64>() / n as f64;
                ws.iter().map(|w| (w[k] - m).powi(2)).sum::<f64>() / n as f64
            };
            let predicted = 2.0 * sigma * sigma / (l * l) * (E2 + s * s);
            for k in 0..2 {
                assert!((var(k) / predicted - 1.0).abs() < 0.06, "s={s}: var {} vs {predicted}", var(k));
            }
            // The spread's area in (ρ, θ): sqrt(det cov).
            let rt: Vec<[f64; 2]> =
                ws.iter().map(|w| [rho((w[0] - 0.5).hypot(w[1])), w[1].atan2(w[0] - 0.5)]).collect();
            let mean = |k: usize| rt.iter().map(|p| p[k]).sum::<f64>() / n as f64;
            let (m0, m1) = (mean(0), mean(1));
            let c = |a: usize, b: usize, ma: f64, mb: f64| {
                rt.iter().map(|p| (p[a] - ma) * (p[b] - mb)).sum::<f64>() / n as f64
            };
            let det = c(0, 0, m0, m0) * c(1, 1, m1, m1) - c(0, 1, m0, m1).powi(2);
            areas.push(det.sqrt());
        }
        let (lo, hi) = areas.iter().fold((f64::MAX, 0.0f64), |(a, b), &v| (a.min(v), b.max(v)));
        assert!(hi / lo < 1.15, "voting-region areas in (ρ, θ) differ: {areas:?}");
    }

    fn apply(t: [f64; 4], p: [f64; 2]) -> [f64; 2] {
        [t[0] * p[0] - t[1] * p[1] + t[2], t[1] * p[0] + t[0] * p[1] + t[3]]
    }

    proptest! {
        /// Hash keys are unchanged under any similarity (BRIEF §2.2).
        #[test]
        fn keys_are_similarity_invariant(
            p1 in (0.0..500.0f64, 0.0..500.0f64), d in (20.0..80.0f64, 0.0..std::f64::consts::TAU),
            q in (-0.4..1.4f64, -0.9..0.9f64), o1 in -0.78..0.78f64, o2 in -0.78..0.78f64,
            angle in 0.0..std::f64::consts::TAU, scale in 0.5..2.0f64, tx in -1e3..1e3f64, ty in -1e3..1e3f64,
        ) {
            let p1 = [p1.0, p1.1];
            let p2 = [p1[0] + d.0 * d.1.cos(), p1[1] + d.0 * d.1.sin()];
            let f = BasisFrame::new(p1, p2).unwrap();
            // A point given in basis coordinates, placed in the image.
            let l = f.length;
            let qx = p1[0] + l * (q.0 * f.angle.cos() - q.1 * f.angle.sin());
            let qy = p1[1] + l * (q.0 * f.angle.sin() + q.1 * f.angle.cos());
            let t = [scale * angle.cos(), scale * angle.sin(), tx, ty];
            let g = BasisFrame::new(apply(t, p1), apply(t, p2)).unwrap();
            let (w, w2) = (f.coords([qx, qy]), g.coords(apply(t, [qx, qy])));
            prop_assert!((w[0] - w2[0]).abs() < 1e-9 && (w[1] - w2[1]).abs() < 1e-9);
            prop_assert!((w[0] - q.0).abs() < 1e-9 && (w[1] - q.1).abs() < 1e-9);
            let phi = orientation_key(o1, o2, f.angle);
            let phi2 = orientation_key(o1 + angle, o2 + angle, g.angle);
            prop_assert!(wrap_quarter(phi - phi2).abs() < 1e-9);
            for binning in [Binning::Rehashed, Binning::Plain] {
                let ks = KeySpace { binning, radius: 1.0, bins_a: 16, bins_b: 64, bins_phi: 30, corner_classes: 1 };
                // Away from bin edges the bins agree exactly; near them, a hair of rounding may
                // differ, so compare the continuous key and require the bins to match when the
                // key is not within 1e-6 of an edge.
                let (b1, b2) = (ks.bin(w, phi), ks.bin(w2, phi2));
                if b1 != b2 {
                    let near_edge = |x: f64| (x - x.round()).abs() < 1e-6;
                    let q = std::f64::consts::FRAC_PI_2;
                    prop_assert!(near_edge((phi + q / 2.0) / q * 30.0) || near_edge(rho((w[0]-0.5).hypot(w[1])) / rho(1.0) * 16.0)
                        || near_edge(((w[1]).atan2(w[0]-0.5) + std::f64::consts::PI) / std::f64::consts::TAU * 64.0)
                        || near_edge((w[0] - 0.5 + 1.0) / 2.0 * 16.0) || near_edge((w[1] + 1.0) / 2.0 * 64.0));
                }
            }
        }

        /// A basis between two L-corners keeps its class under any similarity, whatever blur and
        /// noise do to the corners' bisectors (up to 30°) and to the measured grid orientation
        /// (up to the vote's 4°), as long as the basis is as far from a diagonal as eye bases are.
        #[test]
        fn an_l_corner_basis_keeps_its_class(
            p1 in (0.0..500.0f64, 0.0..500.0f64), len in 20.0..80.0f64, grid in 0.0..std::f64::consts::FRAC_PI_2,
            phi_deg in prop_oneof![-36.0..-2.0f64, 2.0..36.0f64], quadrants in (0u32..4, 0u32..4),
            bisector_errors in (-0.52..0.52f64, -0.52..0.52f64), orientation_errors in (-0.07..0.07f64, -0.07..0.07f64),
            angle in 0.0..std::f64::consts::TAU, scale in 0.5..2.0f64, tx in -1e3..1e3f64, ty in -1e3..1e3f64,
        ) {
            use std::f64::consts::{FRAC_PI_2, FRAC_PI_4};
            // The basis runs at φ from the grid axis it is nearest.
            let dir = grid - phi_deg.to_radians();
            let p1 = [p1.0, p1.1];
            let p2 = [p1[0] + len * dir.cos(), p1[1] + len * dir.sin()];
            let bisector = |k: u32| grid + FRAC_PI_4 + k as f64 * FRAC_PI_2;
            let (b1, b2) = (bisector(quadrants.0), bisector(quadrants.1));
            let f = BasisFrame::new(p1, p2).unwrap();
            let class = basis_class(b1, b2, f.angle, orientation_key(grid, grid, f.angle));
            prop_assert_eq!(class, (quadrants.0 * CORNER_CLASSES + quadrants.1) as usize);
            // The same basis seen through a similarity, its corners measured with errors.
            let t = [scale * angle.cos(), scale * angle.sin(), tx, ty];
            let g = BasisFrame::new(apply(t, p1), apply(t, p2)).unwrap();
            let (o1, o2) = (grid + angle + orientation_errors.0, grid + angle + orientation_errors.1);
            let seen = basis_class(
                b1 + angle + bisector_errors.0,
                b2 + angle + bisector_errors.1,
                g.angle,
                orientation_key(o1, o2, g.angle),
            );
            prop_assert_eq!(seen, class);
        }

        /// The bins visited for a voting region include the bin of every point inside it.
        #[test]
        fn voting_region_covers_its_points(u in -0.4..1.4f64, v in -0.9..0.9f64, r in 0.001..0.2f64,
                                           a in 0.0..6.3f64, frac in 0.0..1.0f64, phi in -0.78..0.78f64) {
            for binning in [Binning::Rehashed, Binning::Plain] {
                let ks = KeySpace { binning, radius: 1.0, bins_a: 16, bins_b: 64, bins_phi: 30, corner_classes: 1 };
                let q = [u + r * frac * a.cos(), v + r * frac * a.sin()];
                if let Some(target) = ks.bin(q, phi) {
                    let mut seen = false;
                    ks.for_each_bin_near([u, v], r, phi, 0.0, |b| seen |= b == target);
                    prop_assert!(seen);
                }
            }
        }
    }
}

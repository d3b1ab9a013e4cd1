//! The similarity transform and its closed-form least-squares fit.

use serde::{Deserialize, Serialize};

/// A similarity `[a, b, tx, ty]`: `(x, y) ↦ (a·x − b·y + tx, b·x + a·y + ty)` (BRIEF §3).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Similarity {
    /// `scale·cos(angle)`.
    pub a: f64,
    /// `scale·sin(angle)`.
    pub b: f64,
    /// X translation.
    pub tx: f64,
    /// Y translation.
    pub ty: f64,
}

impl Similarity {
    /// The identity.
    pub const IDENTITY: Similarity = Similarity { a: 1.0, b: 0.0, tx: 0.0, ty: 0.0 };

    /// From `[a, b, tx, ty]`.
    pub fn from_array(t: [f64; 4]) -> Self {
        Self { a: t[0], b: t[1], tx: t[2], ty: t[3] }
    }

    /// As `[a, b, tx, ty]`.
    pub fn to_array(&self) -> [f64; 4] {
        [self.a, self.b, self.tx, self.ty]
    }

    /// Maps a point.
    pub fn apply(&self, p: [f64; 2]) -> [f64; 2] {
        [self.a * p[0] - self.b * p[1] + self.tx, self.b * p[0] + self.a * p[1] + self.ty]
    }

    /// Scale, `√(a² + b²)`: not `hypot`, whose guard against overflow is slow and not needed
    /// at a pose's magnitudes (a verification's RANSAC asks for two scales per model).
    pub fn scale(&self) -> f64 {
        (self.a * self.a + self.b * self.b).sqrt()
    }

    /// Angle, radians in `(-π, π]`.
    pub fn angle(&self) -> f64 {
        self.b.atan2(self.a)
    }

    /// Angle, degrees in `(-180, 180]`.
    pub fn angle_deg(&self) -> f64 {
        self.angle().to_degrees()
    }

    /// The inverse; `None` for a degenerate (zero-scale) transform.
    pub fn inverse(&self) -> Option<Self> {
        let s2 = self.a * self.a + self.b * self.b;
        if !s2.is_finite() || s2 <= 1e-24 {
            return None;
        }
        let (a, b) = (self.a / s2, -self.b / s2);
        Some(Self { a, b, tx: -(a * self.tx - b * self.ty), ty: -(b * self.tx + a * self.ty) })
    }

    /// The similarity that maps `p1 → q1` and `p2 → q2`; `None` when `p1 = p2`.
    ///
    /// ```
    /// use waferloc_verify::Similarity;
    /// let s = Similarity::from_pairs([0.0, 0.0], [1.0, 0.0], [5.0, 5.0], [5.0, 7.0]).unwrap();
    /// assert!((s.scale() - 2.0).abs() < 1e-12 && (s.angle_deg() - 90.0).abs() < 1e-12);
    /// ```
    pub fn from_pairs(p1: [f64; 2], p2: [f64; 2], q1: [f64; 2], q2: [f64; 2]) -> Option<Self> {
        let (dx, dy) = (p2[0] - p1[0], p2[1] - p1[1]);
        let (ex, ey) = (q2[0] - q1[0], q2[1] - q1[1]);
        let d2 = dx * dx + dy * dy;
        if d2.is_nan() || d2 <= 1e-18 {
            return None;
        }
        // (a + ib)(dx + i dy) = ex + i ey.
        let a = (ex * dx + ey * dy) / d2;
        let b = (ey * dx - ex * dy) / d2;
        Some(Self { a, b, tx: q1[0] - (a * p1[0] - b * p1[1]), ty: q1[1] - (b * p1[0] + a * p1[1]) })
    }

    /// The least-squares similarity mapping `src[i]` to `dst[i]` (closed form: centre both sets,
    /// then `a + ib = Σ conj(p)·q / Σ |p|²`); `None` with fewer than two distinct points.
    ///
    /// # Runtime
    /// O(n).
    pub fn fit(src: &[[f64; 2]], dst: &[[f64; 2]]) -> Option<Self> {
        let n = src.len().min(dst.len());
        if n < 2 {
            return None;
        }
        let inv = 1.0 / n as f64;
        let (mut sx, mut sy, mut dx, mut dy) = (0.0, 0.0, 0.0, 0.0);
        for i in 0..n {
            sx += src[i][0];
            sy += src[i][1];
            dx += dst[i][0];
            dy += dst[i][1];
        }
        let (sx, sy, dx, dy) = (sx * inv, sy * inv, dx * inv, dy * inv);
        let (mut num_a, mut num_b, mut den) = (0.0, 0.0, 0.0);
        for i in 0..n {
            let (px, py) = (src[i][0] - sx, src[i][1] - sy);
            let (qx, qy) = (dst[i][0] - dx, dst[i][1] - dy);
            num_a += px * qx + py * qy;
            num_b += px * qy - py * qx;
            den += px * px + py * py;
        }
        if den.is_nan() || den <= 1e-18 {
            return None;
        }
        let (a, b) = (num_a / den, num_b / den);
        Some(Self { a, b, tx: dx - (a * sx - b * sy), ty: dy - (b * sx + a * sy) })
    }

    /// The least-squares similarity `S` and shift `δ` (px) with `dst[i] ≈ S(src[i]) + δ·dirs[i]`,
    /// `dirs` unit vectors (zero where a point has none): a view whose corners all moved along
    /// their own bisectors by about the same amount — blur, corner rounding and line-width bias
    /// do that — is fitted without that shift leaking into scale and position. `ridge` holds δ
    /// towards 0 (it weighs as many points' squared residuals per px² of shift), so a view of a
    /// single rectangle, whose size and shift cannot be told apart, keeps a plain fit's scale.
    /// `None` with fewer than two distinct points.
    ///
    /// ```
    /// use waferloc_verify::Similarity;
    /// let s = Similarity { a: 0.8, b: 0.6, tx: 3.0, ty: -2.0 };
    /// let src = [[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0], [5.0, 20.0]];
    /// let dirs = [[0.6, 0.8], [-0.6, 0.8], [0.6, -0.8], [-0.8, -0.6], [1.0, 0.0]];
    /// let dst: Vec<[f64; 2]> = src.iter().zip(&dirs).map(|(p, u)| {
    ///     let q = s.apply(*p);
    ///     [q[0] + 0.5 * u[0], q[1] + 0.5 * u[1]]
    /// }).collect();
    /// let (fit, shift) = Similarity::fit_with_shift(&src, &dst, &dirs, 0.0).unwrap();
    /// assert!((shift - 0.5).abs() < 1e-9 && (fit.a - 0.8).abs() < 1e-9 && (fit.tx - 3.0).abs() < 1e-9);
    /// ```
    ///
    /// # Runtime
    /// O(n).
    pub fn fit_with_shift(src: &[[f64; 2]], dst: &[[f64; 2]], dirs: &[[f64; 2]], ridge: f64) -> Option<(Self, f64)> {
        let n = src.len().min(dst.len()).min(dirs.len());
        if n < 2 {
            return None;
        }
        // Centre the sources for conditioning: dst = A·(src − c) + t' + δ·u.
        let inv = 1.0 / n as f64;
        let c = src[..n].iter().fold([0.0, 0.0], |c, p| [c[0] + p[0] * inv, c[1] + p[1] * inv]);
        let mut m = nalgebra::Matrix5::<f64>::zeros();
        let mut r = nalgebra::Vector5::<f64>::zeros();
        for i in 0..n {
            let (px, py) = (src[i][0] - c[0], src[i][1] - c[1]);
            let u = dirs[i];
            let rows = [
                (nalgebra::Vector5::new(px, -py, 1.0, 0.0, u[0]), dst[i][0]),
                (nalgebra::Vector5::new(py, px, 0.0, 1.0, u[1]), dst[i][1]),
            ];
            for (j, y) in rows {
                m += j * j.transpose();
                r += j * y;
            }
        }
        m[(4, 4)] += ridge.max(0.0);
        // Without any direction the shift is unconstrained: hold it at 0.
        if m[(4, 4)] <= 1e-12 {
            m[(4, 4)] = 1.0;
        }
        let x = m.cholesky()?.solve(&r);
        let (a, b, shift) = (x[0], x[1], x[4]);
        if !(a.is_finite() && b.is_finite() && shift.is_finite()) || a * a + b * b <= 1e-24 {
            return None;
        }
        let fit = Self { a, b, tx: x[2] - (a * c[0] - b * c[1]), ty: x[3] - (b * c[0] + a * c[1]) };
        Some((fit, shift))
    }
}

impl Similarity {
    /// The least-squares similarity that lays each point `src[i]` on the line through `on[i]`
    /// with unit normal `normals[i]` (the distance across the line is the residual), together
    /// with the point pairs `anchors` (source, destination), whose residuals count
    /// `anchor_weight` times one line's per coordinate. `None` when they leave it undetermined.
    ///
    /// Lines fix a pose only across themselves: edges of two directions fix all of it, and the
    /// anchors hold what parallel edges leave free.
    ///
    /// ```
    /// use waferloc_verify::Similarity;
    /// let s = Similarity { a: 0.9, b: 0.1, tx: 4.0, ty: -1.0 };
    /// // Points on a square's sides, each side a line with its normal.
    /// let mut src = Vec::new();
    /// let (mut on, mut normals) = (Vec::new(), Vec::new());
    /// for k in 0..40 {
    ///     let t = k as f64 * 2.5;
    ///     for (p, n) in [([t, 0.0], [0.0, 1.0]), ([t, 100.0], [0.0, 1.0]), ([0.0, t], [1.0, 0.0]), ([100.0, t], [1.0, 0.0])] {
    ///         let q = s.apply(p);
    ///         let m: [f64; 2] = [0.9 * n[0] - 0.1 * n[1], 0.1 * n[0] + 0.9 * n[1]];
    ///         let len = m[0].hypot(m[1]);
    ///         src.push(p);
    ///         // Another point of the same line: moved along it.
    ///         on.push([q[0] - 7.0 * m[1] / len, q[1] + 7.0 * m[0] / len]);
    ///         normals.push([m[0] / len, m[1] / len]);
    ///     }
    /// }
    /// let fit = Similarity::fit_to_lines(&src, &on, &normals, (&[], &[]), 0.0).unwrap();
    /// assert!((fit.a - 0.9).abs() < 1e-9 && (fit.b - 0.1).abs() < 1e-9 && (fit.tx - 4.0).abs() < 1e-6);
    /// ```
    ///
    /// # Runtime
    /// O(n).
    pub fn fit_to_lines(
        src: &[[f64; 2]],
        on: &[[f64; 2]],
        normals: &[[f64; 2]],
        anchors: (&[[f64; 2]], &[[f64; 2]]),
        anchor_weight: f64,
    ) -> Option<Self> {
        let n = src.len().min(on.len()).min(normals.len());
        let na = anchors.0.len().min(anchors.1.len());
        if n + na < 2 {
            return None;
        }
        // Centre the sources for conditioning: dst = A·(src − c) + t'.
        let inv = 1.0 / (n + na) as f64;
        let c = src[..n].iter().chain(&anchors.0[..na]).fold([0.0, 0.0], |c, p| [c[0] + p[0] * inv, c[1] + p[1] * inv]);
        let mut m = nalgebra::Matrix4::<f64>::zeros();
        let mut r = nalgebra::Vector4::<f64>::zeros();
        for i in 0..n {
            let (px, py) = (src[i][0] - c[0], src[i][1] - c[1]);
            let [nx, ny] = normals[i];
            let j = nalgebra::Vector4::new(nx * px + ny * py, ny * px - nx * py, nx, ny);
            m += j * j.transpose();
            r += j * (nx * on[i][0] + ny * on[i][1]);
        }
        let w = anchor_weight.max(0.0);
        for i in 0..na {
            let (px, py) = (anchors.0[i][0] - c[0], anchors.0[i][1] - c[1]);
            for (j, y) in [
                (nalgebra::Vector4::new(px, -py, 1.0, 0.0), anchors.1[i][0]),
                (nalgebra::Vector4::new(py, px, 0.0, 1.0), anchors.1[i][1]),
            ] {
                m += w * j * j.transpose();
                r += w * j * y;
            }
        }
        // Undetermined: the smallest eigenvalue, against the largest, as good as nothing.
        let eig = m.symmetric_eigenvalues();
        let (lo, hi) = eig.iter().fold((f64::INFINITY, 0f64), |(lo, hi), &e| (lo.min(e), hi.max(e)));
        if lo.is_nan() || lo <= 1e-9 * hi {
            return None;
        }
        let x = m.cholesky()?.solve(&r);
        let (a, b) = (x[0], x[1]);
        if !(a.is_finite() && b.is_finite() && x[2].is_finite() && x[3].is_finite()) || a * a + b * b <= 1e-24 {
            return None;
        }
        Some(Self { a, b, tx: x[2] - (a * c[0] - b * c[1]), ty: x[3] - (b * c[0] + a * c[1]) })
    }
}

/// How precisely a least-squares similarity fit is determined by the points it was fitted on
/// ([`fit_precision`]): standard deviations from the residuals' spread and the points' layout.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FitPrecision {
    /// Of the relative scale (unitless; the angle's, in radians, is the same).
    pub scale_sd: f64,
    /// Of the image of the point asked about, radially, in the units of `src`.
    pub at_sd: f64,
}

/// The precision of a similarity fitted to the points `src` whose residuals have RMS (2-D)
/// `rms`, in the units of `src`, at the point `at`; `None` below 3 points or when they coincide.
///
/// Residuals are taken as independent with equal variance in each coordinate, estimated with
/// `2n − 4` degrees of freedom. With `S² = Σ|p − p̄|²` the parameters `(a, b)` decouple from the
/// translation at the centroid: `sd(a) = sd(b) = σ / S`, and a point `q` maps with
/// `σ²·(1/n + |q − p̄|²/S²)` per coordinate. Inliers crowded in one corner of the field fix
/// their own place well and the rest of the field, the scale and the angle poorly.
///
/// ```
/// use waferloc_verify::fit_precision;
/// let spread = [[0.0, 0.0], [100.0, 0.0], [0.0, 100.0], [100.0, 100.0]];
/// let crowded = [[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]];
/// let (s, c) = (fit_precision(&spread, 0.5, [50.0, 50.0]).unwrap(), fit_precision(&crowded, 0.5, [50.0, 50.0]).unwrap());
/// assert!(c.scale_sd > 9.0 * s.scale_sd && c.at_sd > s.at_sd);
/// ```
pub fn fit_precision(src: &[[f64; 2]], rms: f64, at: [f64; 2]) -> Option<FitPrecision> {
    let n = src.len();
    if n < 3 || !rms.is_finite() {
        return None;
    }
    let inv = 1.0 / n as f64;
    let c = src.iter().fold([0.0, 0.0], |c, p| [c[0] + p[0] * inv, c[1] + p[1] * inv]);
    let s2: f64 = src.iter().map(|p| (p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2)).sum();
    if s2 <= 1e-12 {
        return None;
    }
    // Per-coordinate variance: n·rms² squared residuals over 2n − 4 degrees of freedom.
    let var = n as f64 * rms * rms / (2 * n - 4) as f64;
    let d2 = (at[0] - c[0]).powi(2) + (at[1] - c[1]).powi(2);
    Some(FitPrecision { scale_sd: (var / s2).sqrt(), at_sd: (2.0 * var * (inv + d2 / s2)).sqrt() })
}

#[cfg(test)]
mod tests {
    #[test]
    fn parallel_lines_alone_leave_a_pose_undetermined() {
        let src: Vec<[f64; 2]> = (0..20).map(|k| [k as f64, (k % 3) as f64 * 10.0]).collect();
        let normals = vec![[0.0, 1.0]; src.len()];
        assert_eq!(Similarity::fit_to_lines(&src, &src, &normals, (&[], &[]), 0.0), None);
        // A few point pairs hold what the lines leave free.
        let anchors = ([[0.0, 0.0], [10.0, 5.0]], [[1.0, 0.0], [11.0, 5.0]]);
        let fit = Similarity::fit_to_lines(&src, &src, &normals, (&anchors.0, &anchors.1), 1.0).unwrap();
        assert!((fit.tx - 1.0).abs() < 1e-9 && fit.ty.abs() < 1e-9 && (fit.a - 1.0).abs() < 1e-9, "{fit:?}");
    }

    use super::*;
    use proptest::prelude::*;

    fn similarity() -> impl Strategy<Value = Similarity> {
        (0.0..std::f64::consts::TAU, 0.3..3.0f64, -1e4..1e4f64, -1e4..1e4f64).prop_map(|(t, s, tx, ty)| Similarity {
            a: s * t.cos(),
            b: s * t.sin(),
            tx,
            ty,
        })
    }

    /// The predicted precision matches the spread of fits to points with Gaussian noise (a
    /// Monte-Carlo check, seeded): 15 points crowded in one corner of a 256-px field, the
    /// centre asked about far from them.
    #[test]
    fn fit_precision_matches_the_spread_of_noisy_fits() {
        use rand::{Rng, SeedableRng};
        use rand_distr::{Distribution, StandardNormal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let gauss = |rng: &mut rand_chacha::ChaCha8Rng| -> f64 { StandardNormal.sample(rng) };
        let truth = Similarity { a: 1.1 * 0.8, b: 1.1 * 0.6, tx: 40.0, ty: -15.0 };
        let src: Vec<[f64; 2]> = (0..15).map(|_| [rng.random_range(0.0..70.0), rng.random_range(0.0..70.0)]).collect();
        let (at, sigma, trials) = ([127.5, 127.5], 0.4, 4000);
        let (mut scale_sq, mut at_sq, mut predicted_scale, mut predicted_at) = (0.0, 0.0, 0.0, 0.0);
        for _ in 0..trials {
            // Noise of `sigma` src units per coordinate, in dst units.
            let dst: Vec<[f64; 2]> = src
                .iter()
                .map(|&p| {
                    let q = truth.apply(p);
                    [q[0] + 1.1 * sigma * gauss(&mut rng), q[1] + 1.1 * sigma * gauss(&mut rng)]
                })
                .collect();
            let fit = Similarity::fit(&src, &dst).unwrap();
            let rms = (src
                .iter()
                .zip(&dst)
                .map(|(p, q)| {
                    let r = fit.apply(*p);
                    (r[0] - q[0]).powi(2) + (r[1] - q[1]).powi(2)
                })
                .sum::<f64>()
                / src.len() as f64)
                .sqrt()
                / 1.1;
            let p = fit_precision(&src, rms, at).unwrap();
            predicted_scale += p.scale_sd / trials as f64;
            predicted_at += p.at_sd / trials as f64;
            scale_sq += (fit.scale() / truth.scale() - 1.0).powi(2) / trials as f64;
            let (f, t) = (fit.apply(at), truth.apply(at));
            at_sq += ((f[0] - t[0]).powi(2) + (f[1] - t[1]).powi(2)) / 1.21 / trials as f64;
        }
        let (scale_sd, at_sd) = (scale_sq.sqrt(), at_sq.sqrt());
        assert!(
            (predicted_scale / scale_sd - 1.0).abs() < 0.1,
            "scale sd: predicted {predicted_scale}, observed {scale_sd}"
        );
        assert!((predicted_at / at_sd - 1.0).abs() < 0.1, "centre sd: predicted {predicted_at}, observed {at_sd}");
        // The field's centre lies far from the points: fixed several times worse than their own centroid.
        let centroid = src.iter().fold([0.0, 0.0], |c, p| [c[0] + p[0] / 15.0, c[1] + p[1] / 15.0]);
        let at_centroid = fit_precision(&src, sigma * 2f64.sqrt(), centroid).unwrap().at_sd;
        assert!(at_sd > 3.0 * at_centroid, "centre sd {at_sd}, at the points' centroid {at_centroid}");
    }

    proptest! {
        /// The least-squares fit recovers the similarity that made exact points.
        #[test]
        fn fit_recovers_exact_similarity(t in similarity(), pts in prop::collection::vec((-500.0..500.0f64, -500.0..500.0f64), 2..60)) {
            let src: Vec<[f64; 2]> = pts.iter().map(|&(x, y)| [x, y]).collect();
            prop_assume!(src.iter().any(|p| (p[0] - src[0][0]).hypot(p[1] - src[0][1]) > 1.0));
            let dst: Vec<[f64; 2]> = src.iter().map(|&p| t.apply(p)).collect();
            let f = Similarity::fit(&src, &dst).unwrap();
            for (p, q) in src.iter().zip(&dst) {
                let r = f.apply(*p);
                prop_assert!((r[0] - q[0]).abs() < 1e-6 && (r[1] - q[1]).abs() < 1e-6);
            }
        }

        /// With each point moved along its own direction by one shift, the fit with a shift
        /// recovers both the similarity and the shift.
        #[test]
        fn fit_with_shift_recovers_similarity_and_shift(
            t in similarity(),
            shift in -2.0..2.0f64,
            pts in prop::collection::vec((-200.0..200.0f64, -200.0..200.0f64, 0.0..std::f64::consts::TAU), 4..60),
        ) {
            let src: Vec<[f64; 2]> = pts.iter().map(|&(x, y, _)| [x, y]).collect();
            let dirs: Vec<[f64; 2]> = pts.iter().map(|&(_, _, d)| [d.cos(), d.sin()]).collect();
            prop_assume!(src.iter().any(|p| (p[0] - src[0][0]).hypot(p[1] - src[0][1]) > 10.0));
            // The shift must be told apart from a translation: directions that do not all agree.
            let mean = dirs.iter().fold([0.0, 0.0], |m, u| [m[0] + u[0], m[1] + u[1]]);
            prop_assume!(mean[0].hypot(mean[1]) < 0.8 * dirs.len() as f64);
            let dst: Vec<[f64; 2]> = src.iter().zip(&dirs).map(|(&p, u)| {
                let q = t.apply(p);
                [q[0] + shift * u[0], q[1] + shift * u[1]]
            }).collect();
            let (f, s) = Similarity::fit_with_shift(&src, &dst, &dirs, 0.0).unwrap();
            prop_assert!((s - shift).abs() < 1e-6, "shift {s} against {shift}");
            for p in &src {
                let (r, q) = (f.apply(*p), t.apply(*p));
                prop_assert!((r[0] - q[0]).abs() < 1e-6 && (r[1] - q[1]).abs() < 1e-6);
            }
        }

        #[test]
        fn inverse_undoes(t in similarity(), x in -1e3..1e3f64, y in -1e3..1e3f64) {
            let back = t.inverse().unwrap().apply(t.apply([x, y]));
            prop_assert!((back[0] - x).abs() < 1e-6 && (back[1] - y).abs() < 1e-6);
        }
    }
}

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

    /// Scale, `hypot(a, b)`.
    pub fn scale(&self) -> f64 {
        self.a.hypot(self.b)
    }

    /// Angle, degrees in `(-180, 180]`.
    pub fn angle_deg(&self) -> f64 {
        self.b.atan2(self.a).to_degrees()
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
}

#[cfg(test)]
mod tests {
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

        #[test]
        fn inverse_undoes(t in similarity(), x in -1e3..1e3f64, y in -1e3..1e3f64) {
            let back = t.inverse().unwrap().apply(t.apply([x, y]));
            prop_assert!((back[0] - x).abs() < 1e-6 && (back[1] - y).abs() < 1e-6);
        }
    }
}

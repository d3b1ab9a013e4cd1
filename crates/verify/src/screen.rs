//! Screening: a cheap count of how many map points a pose would bring near an eye feature, to
//! rank candidate poses before the expensive verification.

use crate::{EyeFeatures, Similarity};

/// The pixels of an eye-point's field that lie within a tolerance of one of its features, as a
/// bitmap: whether a projected map point could find a match is then one look-up, not a
/// nearest-neighbour search.
///
/// The test is generous by at most half a pixel's diagonal (a pixel is marked when its centre lies
/// within `tolerance + 0.71` px of a feature), so every point that [`crate::verify`]'s first
/// matching round at the same tolerance would match is counted.
///
/// ```
/// use waferloc_verify::{Coverage, EyeFeatures, Similarity};
/// let eye = EyeFeatures::new(vec![[10.0, 10.0], [40.0, 20.0]], (64, 64)).unwrap();
/// let coverage = Coverage::new(&eye, 2.0);
/// let map = [[110.5, 210.0], [140.0, 220.0], [130.0, 250.0]];
/// let to_eye = Similarity { tx: -100.0, ty: -200.0, ..Similarity::IDENTITY };
/// assert_eq!(coverage.count(&map, &to_eye), 2);
/// ```
pub struct Coverage {
    width: usize,
    height: usize,
    words_per_row: usize,
    bits: Vec<u64>,
}

impl Coverage {
    /// Marks every pixel within `tolerance_px` (plus half a pixel's diagonal) of a feature.
    ///
    /// # Runtime
    /// O(n·(tolerance + 1)²) for n features.
    pub fn new(eye: &EyeFeatures, tolerance_px: f64) -> Self {
        Self::of_points(eye.points(), eye.field(), tolerance_px)
    }

    /// [`Coverage::new`] for bare points of a `field` = `(w, h)` image.
    fn of_points(points: &[[f64; 2]], field: (u32, u32), tolerance_px: f64) -> Self {
        let (width, height) = (field.0 as usize, field.1 as usize);
        let words_per_row = width.div_ceil(64);
        let mut bits = vec![0u64; words_per_row * height];
        let reach = tolerance_px.max(0.0) + std::f64::consts::FRAC_1_SQRT_2;
        let r2 = reach * reach;
        for p in points {
            let (x0, x1) = ((p[0] - reach).ceil().max(0.0), (p[0] + reach).floor().min(width as f64 - 1.0));
            let (y0, y1) = ((p[1] - reach).ceil().max(0.0), (p[1] + reach).floor().min(height as f64 - 1.0));
            if !(x0 <= x1 && y0 <= y1) {
                continue;
            }
            for y in y0 as usize..=y1 as usize {
                let dy = y as f64 - p[1];
                for x in x0 as usize..=x1 as usize {
                    let dx = x as f64 - p[0];
                    if dx * dx + dy * dy <= r2 {
                        bits[y * words_per_row + x / 64] |= 1 << (x % 64);
                    }
                }
            }
        }
        Self { width, height, words_per_row, bits }
    }

    /// True when `q` (eye px) rounds to a marked pixel.
    pub fn covers(&self, q: [f64; 2]) -> bool {
        let (x, y) = (q[0].round(), q[1].round());
        if !(x >= 0.0 && y >= 0.0 && x < self.width as f64 && y < self.height as f64) {
            return false;
        }
        let (x, y) = (x as usize, y as usize);
        self.bits[y * self.words_per_row + x / 64] >> (x % 64) & 1 == 1
    }

    /// How many of the map points `map` (map px), taken into the eye by `to_eye`, land on marked
    /// pixels.
    pub fn count(&self, map: &[[f64; 2]], to_eye: &Similarity) -> usize {
        map.iter().filter(|&&p| self.covers(to_eye.apply(p))).count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn covers_every_point_within_the_tolerance_and_none_far_beyond_it() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let pts: Vec<[f64; 2]> = (0..60).map(|_| [rng.random_range(0.0..128.0), rng.random_range(0.0..96.0)]).collect();
        let eye = EyeFeatures::new(pts, (128, 96)).unwrap();
        let tol = 3.0;
        let coverage = Coverage::new(&eye, tol);
        for _ in 0..20_000 {
            let q: [f64; 2] = [rng.random_range(-2.0..130.0), rng.random_range(-2.0..98.0)];
            let inside = q[0].round() >= 0.0 && q[1].round() >= 0.0 && q[0].round() < 128.0 && q[1].round() < 96.0;
            let d = eye.nearest(q).map_or(f64::INFINITY, |(_, d)| d);
            if d <= tol && inside {
                assert!(coverage.covers(q), "{q:?} at {d} px not covered");
            }
            if d > tol + 1.5 {
                assert!(!coverage.covers(q), "{q:?} at {d} px covered");
            }
        }
    }
}

//! The features within reach of each small cell of the field: matching's nearest-neighbour
//! look-up, where only neighbours within a few px can match.

/// Side of a cell, eye px. A cell's list holds the features whose reach disc touches it: about
/// 0.4 of them at the detector's density (130 corners in 256²) and a reach of 5 px.
const CELL_PX: f64 = 4.0;

/// For each `CELL_PX` cell of the field, the features within `reach` of some point of it, in a
/// compressed row layout (`starts[c]..starts[c + 1]` indexes `ids`).
///
/// Invariant: every feature within `reach` of a point `q` of the field lies in the list of `q`'s
/// cell. So the nearest of that list is the nearest of all features whenever the latter lies
/// within `reach` — the only neighbours matching asks for — and one cell's list, not a walk
/// through the Delaunay triangulation, answers the look-up.
pub(crate) struct ReachGrid {
    /// The largest squared distance whose square root is at most the reach ([`largest_square_within`]).
    reach2: f64,
    field: (f64, f64),
    cols: usize,
    rows: usize,
    starts: Vec<u32>,
    ids: Vec<u32>,
}

impl ReachGrid {
    /// The grid over a `field` = `(w, h)` image of `points` (eye px), for neighbours within
    /// `reach` px.
    ///
    /// # Runtime
    /// O(cells + n·(reach / cell + 2)²) for n points.
    pub(crate) fn new(points: &[[f64; 2]], field: (u32, u32), reach: f64) -> Self {
        let cols = (field.0 as f64 / CELL_PX).ceil().max(1.0) as usize;
        let rows = (field.1 as f64 / CELL_PX).ceil().max(1.0) as usize;
        // Each finite point with the cells its reach disc touches: those of its bounding box (a
        // superset, which keeps the invariant), as indices into the grid.
        let lo = |v: f64, n: usize| (((v - reach) / CELL_PX).floor().max(0.0) as usize).min(n);
        let hi = |v: f64, n: usize| (((v + reach) / CELL_PX).floor() + 1.0).clamp(0.0, n as f64) as usize;
        let cells = || {
            points.iter().enumerate().filter(|(_, p)| p[0].is_finite() && p[1].is_finite()).flat_map(move |(i, p)| {
                let xs = lo(p[0], cols)..hi(p[0], cols);
                (lo(p[1], rows)..hi(p[1], rows)).flat_map(move |y| xs.clone().map(move |x| (i as u32, y * cols + x)))
            })
        };
        // Two passes, as a compressed row layout is built: count per cell, then fill.
        let mut starts = vec![0u32; cols * rows + 1];
        for (_, c) in cells() {
            starts[c + 1] += 1;
        }
        for c in 1..starts.len() {
            starts[c] += starts[c - 1];
        }
        let mut next = starts.clone();
        let mut ids = vec![0u32; starts[cols * rows] as usize];
        for (i, c) in cells() {
            ids[next[c] as usize] = i;
            next[c] += 1;
        }
        Self { reach2: largest_square_within(reach), field: (field.0 as f64, field.1 as f64), cols, rows, starts, ids }
    }

    /// The nearest of `points` (those the grid was built from) to `q` and its distance, when it
    /// lies within the grid's reach and `q` inside the field; `None` otherwise.
    pub(crate) fn nearest(&self, points: &[[f64; 2]], q: [f64; 2]) -> Option<(usize, f64)> {
        self.nearest_squared(points, q).map(|(i, d2)| (i, d2.sqrt()))
    }

    /// [`ReachGrid::nearest`] with the squared distance: for callers that want only the feature,
    /// no square root.
    pub(crate) fn nearest_squared(&self, points: &[[f64; 2]], q: [f64; 2]) -> Option<(usize, f64)> {
        if !(q[0] >= 0.0 && q[1] >= 0.0 && q[0] < self.field.0 && q[1] < self.field.1) {
            return None;
        }
        // Through `u32`: `q` lies in the field, and without AVX-512 a float's saturating cast
        // to `usize` takes more instructions than one to `u32` (tens of thousands of look-ups
        // a query).
        let (cx, cy) = ((q[0] / CELL_PX) as u32 as usize, (q[1] / CELL_PX) as u32 as usize);
        let (cx, cy) = (cx.min(self.cols - 1), cy.min(self.rows - 1));
        let c = cy * self.cols + cx;
        let mut best: Option<(usize, f64)> = None;
        for &i in &self.ids[self.starts[c] as usize..self.starts[c + 1] as usize] {
            let p = points[i as usize];
            let d2 = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2);
            if best.is_none_or(|(_, b)| d2 < b) {
                best = Some((i as usize, d2));
            }
        }
        best.filter(|&(_, d2)| d2 <= self.reach2)
    }
}

/// The largest `t` with `t.sqrt() <= r` (a square root is correctly rounded, so monotonic): a
/// squared distance `d2` lies within `r` exactly when `d2 <= t`. The look-up used to take the
/// root where `d2` lay within a billionth of `r²`; the compiler turned that test into selects,
/// so every look-up took a root and waited for it. +∞ for `r = +∞`, −∞ for a negative or NaN
/// `r` (nothing lies within).
fn largest_square_within(r: f64) -> f64 {
    if r.is_nan() || r < 0.0 {
        return f64::NEG_INFINITY;
    }
    if r == f64::INFINITY {
        return f64::INFINITY;
    }
    // The float just below or above a finite t ≥ 0 is one step of its bits away (this crate's
    // MSRV has no `next_up`).
    let (below, above) = (|t: f64| f64::from_bits(t.to_bits() - 1), |t: f64| f64::from_bits(t.to_bits() + 1));
    let mut t = r * r;
    while t.sqrt() > r {
        t = below(t);
    }
    while above(t).sqrt() <= r {
        t = above(t);
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::brute_force_nearest;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn finds_the_nearest_feature_whenever_it_lies_within_reach() {
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        for (n, field) in [(1usize, (64u32, 48u32)), (40, (256, 256)), (150, (256, 256)), (600, (250, 130))] {
            let pts: Vec<[f64; 2]> = (0..n)
                .map(|_| [rng.random_range(0.0..field.0 as f64), rng.random_range(0.0..field.1 as f64)])
                .collect();
            for reach in [1.0, 3.0, 5.0, 9.5] {
                let grid = ReachGrid::new(&pts, field, reach);
                for k in 0..5_000 {
                    // Queries over the field and a little beyond it, some on cell boundaries.
                    let mut q =
                        [rng.random_range(-3.0..field.0 as f64 + 3.0), rng.random_range(-3.0..field.1 as f64 + 3.0)];
                    if k % 7 == 0 {
                        q = [(q[0] / CELL_PX).round() * CELL_PX, (q[1] / CELL_PX).round() * CELL_PX];
                    }
                    let inside = q[0] >= 0.0 && q[1] >= 0.0 && q[0] < field.0 as f64 && q[1] < field.1 as f64;
                    let truth = brute_force_nearest(&pts, q).filter(|&(_, d)| d <= reach && inside);
                    let got = grid.nearest(&pts, q);
                    match (truth, got) {
                        (None, None) => {}
                        (Some((a, da)), Some((b, db))) => {
                            assert!(a == b && (da - db).abs() < 1e-12, "n={n} reach={reach} q={q:?}: {a} {b}")
                        }
                        _ => panic!("n={n} reach={reach} q={q:?}: truth {truth:?}, grid {got:?}"),
                    }
                }
            }
        }
    }

    #[test]
    fn the_largest_square_within_says_what_the_square_root_says() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for r in [0.0f64, 1.0, 3.0, 5.0, 9.5, 0.1, 1e-300, 7.3e12, f64::INFINITY, f64::NAN, -1.0] {
            let (r2, t) = (r * r, largest_square_within(r));
            // The squares about r², the floats either side of it and of the threshold, and NaN.
            let mut tries =
                vec![r2, r2.next_up(), r2.next_down(), t, t.next_up(), t.next_down(), f64::NAN, f64::INFINITY, 0.0];
            let base = if r2.is_finite() && r2 > 0.0 { r2 } else { 1.0 };
            tries.extend((0..2000).map(|_| base * rng.random_range(0.999_999_998..1.000_000_002)));
            tries.extend((0..2000).map(|_| rng.random_range(0.0..(2.0 * base).clamp(1.0, 1e300))));
            for d2 in tries.into_iter().filter(|d2| d2.is_nan() || *d2 >= 0.0) {
                assert_eq!(d2 <= t, d2.sqrt() <= r, "d² = {d2}, r = {r}");
            }
        }
    }

    #[test]
    fn points_that_are_not_finite_are_left_out() {
        let pts = [[f64::NAN, 3.0], [10.0, 10.0], [f64::INFINITY, 1.0]];
        let grid = ReachGrid::new(&pts, (32, 32), 5.0);
        assert_eq!(grid.nearest(&pts, [11.0, 10.0]).map(|(i, _)| i), Some(1));
        assert_eq!(grid.nearest(&pts, [30.0, 30.0]), None);
    }
}

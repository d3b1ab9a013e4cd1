//! Choosing the eye-point's bases.

use waferloc_features::{wrap_quarter, Corner};

use crate::index::{HashIndex, VoteConfig};

/// The field is split into `SPREAD × SPREAD` cells for spreading the bases.
const SPREAD: usize = 3;

/// Corners closer than this to another are not used in bases, px.
const MIN_ISOLATION_PX: f32 = 5.0;

/// A corner ends at most this many of the eye-point's bases, and a second only once every
/// qualifying pair of unused corners has been taken: one bad corner spoils few bases, yet an
/// eye-point with few L-corners still gets its full number (`docs/BENCHMARKS.md`, "Bases from
/// L-corners").
const MAX_BASES_PER_CORNER: u8 = 2;

/// An eye corner ends a basis only when its bisector lies this much closer to a grid diagonal
/// than the index requires of its map bases ([`IndexConfig::basis_diagonal_tolerance_deg`]),
/// degrees: an eye corner's bisector is measured under blur and noise, and one near the limit is
/// as likely debris as an L-corner (`docs/BENCHMARKS.md`, "Bases from L-corners").
///
/// [`IndexConfig::basis_diagonal_tolerance_deg`]: crate::IndexConfig::basis_diagonal_tolerance_deg
const DIAGONAL_MARGIN_DEG: f64 = 3.0;

/// Once the pairs whose map bases are stored at every scale the index serves run out, pairs
/// stored at this share of the scales at least ([`IndexConfig::served_share`]) are taken: an
/// eye-point of large pads or sparse marks often has no L-corners at the right distance, and a
/// basis that is right at half the scales beats none (`docs/BENCHMARKS.md`, "Bases at part of
/// the scales").
///
/// [`IndexConfig::served_share`]: crate::IndexConfig::served_share
const MIN_SERVED_SHARE: f64 = 0.5;

/// A corner is on the eye-point's grid when its orientation lies this close to the most common
/// orientation of the eye's L-corners ([`grid_orientation`]), degrees: a layout's edges all run
/// along one grid (an eye corner on a map corner has its local orientation within 6° of the
/// true grid 92 % of the time, within 10° 96 %), while a particle's rectangle lies at its own
/// angle (`docs/BENCHMARKS.md`, "Bases on the eye-point's grid").
const GRID_AGREEMENT_DEG: f32 = 8.0;

/// Picks up to `n` bases among the eye-point's corners for voting, best first.
///
/// A basis qualifies when its length maps into the stored range at every scale the index serves
/// (or, once such pairs run out, at [`MIN_SERVED_SHARE`] of them), its orientation key is neither
/// axis-aligned nor diagonal, its neighbourhood lies mostly inside the field, and both corners
/// are L-corners (bisector near a grid diagonal) with arms and no close neighbour. Qualifying
/// pairs among the 80 strongest such corners after the top tenth are taken in order of their
/// strength ranks, one per cell of a 3 × 3 grid over the field per round, each corner in one
/// basis until such pairs run out and then in up to [`MAX_BASES_PER_CORNER`]: one bad corner
/// spoils few bases, and one bad area few. Pairs whose corners both lie on the eye-point's grid
/// (within [`GRID_AGREEMENT_DEG`] of the most common orientation of those 80) come before the
/// other pairs of their length tier.
pub fn select_bases(
    index: &HashIndex,
    eye: &[Corner],
    field: (u32, u32),
    n: usize,
    vote: &VoteConfig,
) -> Vec<(usize, usize)> {
    let config = index.config();
    // Eye lengths stored at every served scale and at `MIN_SERVED_SHARE` of them, each with 1 %
    // to spare.
    let band = |share: f64| config.eye_basis_range_at(share).map(|[lo, hi]| [lo / 0.99, hi / 1.01]);
    let (Some(full), Some(part)) = (band(1.0), band(MIN_SERVED_SHARE)) else { return Vec::new() };
    let within = |[lo, hi]: [f64; 2], l: f64| l >= lo && l <= hi;
    // Corners likely to be on the map too: with arms (a bisector) and no other corner crowding
    // them, where detection is stable.
    let isolated = |i: usize| {
        let c = &eye[i];
        // Squared lengths, not `hypot` (slow for its overflow guard, and asked n² times here).
        eye.iter()
            .enumerate()
            .all(|(j, o)| j == i || (o.x - c.x).powi(2) + (o.y - c.y).powi(2) >= MIN_ISOLATION_PX.powi(2))
    };
    let mut order: Vec<usize> = (0..eye.len()).filter(|&i| eye[i].bisector.is_finite() && isolated(i)).collect();
    order.sort_by(|&a, &b| eye[b].strength.total_cmp(&eye[a].strength).then(a.cmp(&b)));
    // The very strongest corners are the least likely to be on the map: full-contrast debris and
    // scratches outshine every layer edge. Skip the top tenth.
    order.drain(..order.len() / 10);
    // Only L-corners, whose map counterparts the index holds bases of.
    order.retain(|&i| config.basis_corner(&eye[i], DIAGONAL_MARGIN_DEG));
    order.truncate(80);
    // A layout's edges all run along one grid; particles lie at any angle. Pairs of corners on
    // the grid of most of the eye-point's L-corners come first.
    let grid = grid_orientation(&order.iter().map(|&i| eye[i].orientation).collect::<Vec<_>>());
    let on_grid: Vec<bool> = order
        .iter()
        .map(|&i| wrap_quarter(eye[i].orientation - grid).abs() <= GRID_AGREEMENT_DEG.to_radians())
        .collect();
    let (w, h) = (field.0 as f64, field.1 as f64);
    let keep_in = 0.6 * config.neighbourhood;
    // (tier, rank sum, cell, i, j); the tier is 0 for pairs stored at every scale, 2 for those
    // stored at part of them, plus 1 when either corner is off the grid.
    let mut pairs: Vec<(u8, usize, usize, usize, usize)> = Vec::new();
    for (ri, &i) in order.iter().enumerate() {
        for (rj, &j) in order.iter().enumerate().skip(ri + 1) {
            let (a, b) = (&eye[i], &eye[j]);
            let l = (((a.x - b.x) as f64).powi(2) + ((a.y - b.y) as f64).powi(2)).sqrt();
            let tier = if within(full, l) {
                0
            } else if within(part, l) {
                2
            } else {
                continue;
            } + !(on_grid[ri] && on_grid[rj]) as u8;
            let (mx, my) = (((a.x + b.x) / 2.0) as f64, ((a.y + b.y) / 2.0) as f64);
            let m = keep_in * l;
            if mx < m || my < m || mx > w - 1.0 - m || my > h - 1.0 - m {
                continue;
            }
            if !index.eye_basis_usable(eye, (i, j), vote) {
                continue;
            }
            let cell = ((mx / w * SPREAD as f64) as usize).min(SPREAD - 1)
                + SPREAD * ((my / h * SPREAD as f64) as usize).min(SPREAD - 1);
            pairs.push((tier, ri + rj, cell, i, j));
        }
    }
    pairs.sort_unstable();
    // Rounds over the field's cells: each round takes the best unused pair of every cell, so the
    // bases spread over the field and one obliterated or unlike area spoils few of them. When no
    // pair of corners below the current use limit is left, the limit rises; when none of the
    // tier is left, the next tier's pairs are taken.
    let mut uses = vec![0u8; eye.len()];
    let mut taken = vec![false; pairs.len()];
    let mut out = Vec::new();
    for tier in 0..4u8 {
        let mut limit = 1u8;
        while out.len() < n {
            let mut cell_done = [false; SPREAD * SPREAD];
            let before = out.len();
            for (k, &(t, _, cell, i, j)) in pairs.iter().enumerate() {
                if out.len() == n {
                    break;
                }
                if t != tier || taken[k] || cell_done[cell] || uses[i] >= limit || uses[j] >= limit {
                    continue;
                }
                taken[k] = true;
                cell_done[cell] = true;
                uses[i] += 1;
                uses[j] += 1;
                out.push((i, j));
            }
            if out.len() == before {
                if limit >= MAX_BASES_PER_CORNER {
                    break;
                }
                limit += 1;
            }
        }
    }
    out
}

/// The most common orientation (mod 90°) of `orientations` (radians in `[-π/4, π/4)`, as
/// [`Corner::orientation`]), radians: the mean of those in the 5° window (five 1° bins, wrapping
/// round) that holds the most, the lowest such window on a tie; 0 for none.
fn grid_orientation(orientations: &[f32]) -> f32 {
    let mut bins = [0u32; 90];
    for o in orientations {
        let b = (o.to_degrees() + 45.0).floor() as i64;
        bins[b.rem_euclid(90) as usize] += 1;
    }
    // Window `b` holds bins b − 2 ..= b + 2.
    let window = |b: usize| (88..93).map(|o| bins[(b + o) % 90]).sum::<u32>();
    let best = (0..90).max_by_key(|&b| (window(b), std::cmp::Reverse(b))).unwrap_or(0);
    let centre = (best as f32 - 44.5).to_radians();
    let half = 2.5f32.to_radians();
    let inside: Vec<f32> = orientations.iter().map(|&o| wrap_quarter(o - centre)).filter(|d| d.abs() <= half).collect();
    if inside.is_empty() {
        return 0.0;
    }
    wrap_quarter(centre + inside.iter().sum::<f32>() / inside.len() as f32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::IndexConfig;

    /// Corners scattered over a 256 × 256 field on a grid turned by 0.2 rad: those for which
    /// `is_l(k)` holds are L-corners (bisector on a grid diagonal), the others, all stronger,
    /// point along an axis.
    fn field_of_corners(is_l: impl Fn(usize) -> bool) -> Vec<Corner> {
        let grid = 0.2f32;
        let mut corners: Vec<Corner> = Vec::new();
        let mut next = crate::unit_sequence(12345);
        while corners.len() < 60 {
            let (x, y) = (10.0 + 236.0 * next(), 10.0 + 236.0 * next());
            if corners.iter().any(|c| (c.x - x).hypot(c.y - y) < 8.0) {
                continue;
            }
            let l_corner = is_l(corners.len());
            let quadrant = (corners.len() / 2 % 4) as f32 * std::f32::consts::FRAC_PI_2;
            let turn = grid + quadrant + if l_corner { std::f32::consts::FRAC_PI_4 } else { 0.0 };
            let bisector = if turn > std::f32::consts::PI { turn - std::f32::consts::TAU } else { turn };
            let strength = if l_corner { 0.5 } else { 0.9 } + 0.001 * corners.len() as f32;
            corners.push(Corner { x, y, strength, orientation: grid, bisector });
        }
        corners
    }

    #[test]
    fn bases_come_from_l_corners_even_where_corners_at_odd_angles_are_stronger() {
        let corners = field_of_corners(|k| k % 2 == 0);
        let index = HashIndex::build(&corners, 256.0, 256.0, IndexConfig::default()).unwrap();
        let bases = select_bases(&index, &corners, (256, 256), 8, &VoteConfig::default());
        assert!(bases.len() >= 4, "only {} bases", bases.len());
        for (i, j) in bases {
            assert!(i % 2 == 0 && j % 2 == 0, "basis ({i}, {j}) uses a corner at an odd angle");
        }
    }

    #[test]
    fn bases_come_from_corners_on_the_eye_points_grid_before_stronger_ones_off_it() {
        // Two thirds of the L-corners on a grid turned by 0.2 rad, the other third, all stronger,
        // on the eye's own axes (a particle's rectangle).
        let mut corners = field_of_corners(|_| true);
        for (k, c) in corners.iter_mut().enumerate().filter(|(k, _)| k % 3 == 0) {
            c.orientation = 0.0;
            c.bisector = std::f32::consts::FRAC_PI_4 + (k / 2 % 4) as f32 * std::f32::consts::FRAC_PI_2;
            c.bisector -= if c.bisector > std::f32::consts::PI { std::f32::consts::TAU } else { 0.0 };
            c.strength += 1.0;
        }
        assert!((grid_orientation(&corners.iter().map(|c| c.orientation).collect::<Vec<_>>()) - 0.2).abs() < 1e-4);
        let index = HashIndex::build(&corners, 256.0, 256.0, IndexConfig::default()).unwrap();
        let bases = select_bases(&index, &corners, (256, 256), 8, &VoteConfig::default());
        assert!(bases.len() >= 4, "only {} bases", bases.len());
        for (i, j) in bases {
            assert!(i % 3 != 0 && j % 3 != 0, "basis ({i}, {j}) uses a corner off the eye's grid");
        }
    }

    #[test]
    fn the_grid_orientation_is_the_densest_window_and_wraps_round_the_quarter_turn() {
        let deg = |d: f32| d.to_radians();
        // Either side of −45° / 45°, which are the same orientation mod 90°: the mean is −45°.
        let near_wrap = [-44.0, -44.5, 44.5, 44.0, 10.0].map(deg);
        let g = grid_orientation(&near_wrap).to_degrees();
        assert!(g.abs() > 44.9, "{g}");
        // The densest window's mean, whatever lies elsewhere.
        let spread = [3.1, 2.4, 3.9, 3.0, -20.0, -20.5, 30.0].map(deg);
        assert!((grid_orientation(&spread).to_degrees() - 3.1).abs() < 1e-3);
        assert_eq!(grid_orientation(&[]), 0.0);
    }

    #[test]
    fn pairs_stored_at_every_scale_come_first_then_those_stored_at_half_of_them() {
        // L-corners on a grid turned by 0.2 rad, at 57, 44 and 30 px from the first: the first
        // pair maps into the stored 40–80 px at every scale of 0.8–1.25, the second at 0.91–1.25
        // only (71 % of the range on a log scale), the third at none.
        let grid = 0.2f32;
        let at = |r: f32, turn: f32, strength: f32| {
            let a = grid + turn;
            Corner {
                x: 100.0 + r * a.cos(),
                y: 100.0 + r * a.sin(),
                strength,
                orientation: grid,
                bisector: grid + std::f32::consts::FRAC_PI_4,
            }
        };
        let corners = vec![at(0.0, 0.0, 0.9), at(57.0, -0.45, 0.8), at(44.0, 0.35, 0.7), at(30.0, 0.4, 0.6)];
        let index = HashIndex::build(&corners, 256.0, 256.0, IndexConfig::default()).unwrap();
        assert_eq!(index.config().served_share(57.0), 1.0);
        assert!((0.5..1.0).contains(&index.config().served_share(44.0)));
        let bases = select_bases(&index, &corners, (256, 256), 8, &VoteConfig::default());
        assert_eq!(bases.first(), Some(&(0, 1)), "the pair stored at every scale first: {bases:?}");
        assert!(bases.contains(&(0, 2)), "the pair stored at part of the scales is missing: {bases:?}");
        assert!(!bases.contains(&(0, 3)), "a pair stored at no scale was chosen: {bases:?}");
    }

    #[test]
    fn few_l_corners_share_bases_but_no_corner_ends_more_than_two() {
        // A third of the corners are L-corners: too few for eight bases of distinct corners.
        let corners = field_of_corners(|k| k % 3 == 0);
        let l_corners = corners.iter().filter(|c| c.diagonal_deviation() < 0.01).count();
        let index = HashIndex::build(&corners, 256.0, 256.0, IndexConfig::default()).unwrap();
        let bases = select_bases(&index, &corners, (256, 256), 8, &VoteConfig::default());
        let mut uses = vec![0; corners.len()];
        for &(i, j) in &bases {
            assert!(i % 3 == 0 && j % 3 == 0, "basis ({i}, {j}) uses a corner at an odd angle");
            uses[i] += 1;
            uses[j] += 1;
        }
        assert!(uses.iter().all(|&u| u <= 2), "a corner ends more than two bases: {bases:?}");
        assert!(uses.contains(&2), "no corner shared although {l_corners} L-corners gave only {} bases", bases.len());
        assert!(bases.len() >= 6, "only {} bases from {l_corners} L-corners", bases.len());
        let mut distinct = bases.clone();
        distinct.sort_unstable();
        distinct.dedup();
        assert_eq!(distinct.len(), bases.len(), "a basis chosen twice");
    }
}

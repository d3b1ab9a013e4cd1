//! Displacements under which the map repeats itself near a pose: where a view of repeated
//! structure (an array, a row of pads, a block placed twice) matches the map again; and which of
//! a pose's inliers only repeat others by such a displacement, and so are no evidence of their own.

// Tens of thousands of look-ups per decision, over a few fields of the map: dense grids and
// histograms, no hashing.

/// Two map points this close are the same point, map px.
pub(crate) const REPEAT_PX: f64 = 1.0;

/// Points in square cells of [`CELL_PX`], for "is there a point near here?" look-ups: a dense
/// grid over the points' bounding box, its cells column by column, so that the cells of a
/// column around a look-up are one run of points. Meant for the points around a pose (a few
/// fields across): the grid takes 4 bytes per cell of its box.
pub(crate) struct PointGrid {
    /// The points, cell by cell: column (x) by column, in a column row (y) by row, in a cell in
    /// the order given.
    points: Vec<[f64; 2]>,
    /// Where each cell's points start in `points` (cell (x, y) at `(x − x0) · rows + y − y0`),
    /// and the end of the last.
    starts: Vec<u32>,
    /// The first cell's column and row, (x0, y0).
    origin: (i64, i64),
    /// Columns and rows of cells.
    cols: i64,
    rows: i64,
}

/// The cells of [`PointGrid`], px: twice the widest radius looked up ([`BIN_PX`]), so that a
/// look-up reads two or three cells each way.
const CELL_PX: f64 = 4.0;

impl PointGrid {
    /// `points`, in cells.
    pub fn new(points: Vec<[f64; 2]>) -> Self {
        let keys: Vec<(i64, i64)> = points.iter().map(|&p| (Self::cell_of(p[0]), Self::cell_of(p[1]))).collect();
        let (mut lo, mut hi) = ((i64::MAX, i64::MAX), (i64::MIN, i64::MIN));
        for &(x, y) in &keys {
            lo = (lo.0.min(x), lo.1.min(y));
            hi = (hi.0.max(x), hi.1.max(y));
        }
        if keys.is_empty() {
            return Self { points, starts: vec![0], origin: (0, 0), cols: 0, rows: 0 };
        }
        let (cols, rows) = (hi.0 - lo.0 + 1, hi.1 - lo.1 + 1);
        let cell = |(x, y): (i64, i64)| ((x - lo.0) * rows + (y - lo.1)) as usize;
        // A counting sort, stable, so each cell keeps its points in the order given: each
        // cell's count, then the end of its run, then (placing the points from the last) its
        // start.
        let mut starts = vec![0u32; (cols * rows) as usize + 1];
        for &k in &keys {
            starts[cell(k)] += 1;
        }
        for i in 1..starts.len() {
            starts[i] += starts[i - 1];
        }
        let mut sorted = vec![[0.0; 2]; points.len()];
        for (&k, &p) in keys.iter().zip(&points).rev() {
            let slot = &mut starts[cell(k)];
            *slot -= 1;
            sorted[*slot as usize] = p;
        }
        Self { points: sorted, starts, origin: lo, cols, rows }
    }

    /// The column (of `x`) or row (of `y`) of the cell that holds a coordinate.
    fn cell_of(c: f64) -> i64 {
        (c / CELL_PX).floor() as i64
    }

    /// The points of the cells that meet the square of half-side `radius` about `p`, a run of
    /// each column's cells at a time (and so some points beside the square).
    fn runs_around(&self, p: [f64; 2], radius: f64) -> impl Iterator<Item = &[[f64; 2]]> + '_ {
        let (x0, y0) = self.origin;
        let (xlo, xhi) = (Self::cell_of(p[0] - radius).max(x0), Self::cell_of(p[0] + radius).min(x0 + self.cols - 1));
        let (ylo, yhi) = (Self::cell_of(p[1] - radius).max(y0), Self::cell_of(p[1] + radius).min(y0 + self.rows - 1));
        // No columns when no row meets the square.
        let xhi = if ylo <= yhi { xhi } else { xlo - 1 };
        (xlo..=xhi).map(move |x| {
            let column = (x - x0) * self.rows - y0;
            let (s, e) = (self.starts[(column + ylo) as usize], self.starts[(column + yhi) as usize + 1]);
            &self.points[s as usize..e as usize]
        })
    }

    /// The point nearest `p` within `radius`, if any; of points equally near, the first in the
    /// cells around `p`, column by column.
    pub fn nearest_within(&self, p: [f64; 2], radius: f64) -> Option<[f64; 2]> {
        let mut best: Option<([f64; 2], f64)> = None;
        for &q in self.runs_around(p, radius).flatten() {
            let d2 = (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2);
            if d2 <= radius * radius && best.is_none_or(|(_, b)| d2 < b) {
                best = Some((q, d2));
            }
        }
        best.map(|(q, _)| q)
    }
}

/// `d` or `−d`, whichever has y > 0 (or y = 0 and x > 0): one sign
/// for a displacement and its reverse.
fn one_sign(d: [f64; 2]) -> [f64; 2] {
    if d[1] > 0.0 || (d[1] == 0.0 && d[0] > 0.0) {
        d
    } else {
        [-d[0], -d[1]]
    }
}

/// The `n` displacements between pairs of `points` (longer than 4 px, shorter than `reach`; d
/// and −d alike) that recur most often, at least `floor` times each, most frequent first: counted
/// in bins of [`BIN_PX`], each the mean of its pairs.
pub(crate) fn frequent_displacements(points: &[[f64; 2]], reach: f64, floor: usize, n: usize) -> Vec<[f64; 2]> {
    // One sign of each displacement puts its bin in rows 0 ..= r, columns −r ..= r.
    let r = (reach.max(0.0) / BIN_PX).ceil() as i64 + 1;
    let side = 2 * r + 1;
    let mut counts = vec![0u32; (side * (r + 1)) as usize];
    let mut sums = vec![[0.0f64; 2]; counts.len()];
    // Lengths from 4 px to `reach`. The squares decide all but the pairs within a px of
    // `reach`, whose length is taken (a square root is exact to the last bit, a squared
    // `reach` is not). And √x < 4 exactly when x < 16.
    let (near, far) = ((reach - 1.0).max(0.0).powi(2), (reach + 1.0) * (reach + 1.0));
    for (i, p) in points.iter().enumerate() {
        for q in &points[i + 1..] {
            let d = [q[0] - p[0], q[1] - p[1]];
            let len2 = d[0] * d[0] + d[1] * d[1];
            if len2 < 16.0 || len2 > far || (len2 > near && len2.sqrt() > reach) {
                continue;
            }
            let d = one_sign(d);
            let bin = ((d[1] / BIN_PX).round() as i64 * side + (d[0] / BIN_PX).round() as i64 + r) as usize;
            counts[bin] += 1;
            sums[bin] = [sums[bin][0] + d[0], sums[bin][1] + d[1]];
        }
    }
    // Ranked by count, then by the bin's (column, row).
    let mut top: Vec<((i64, i64), usize)> = (0..counts.len())
        .filter(|&k| counts[k] as usize >= floor.max(1))
        .map(|k| ((k as i64 % side - r, k as i64 / side), k))
        .collect();
    top.sort_by(|a, b| counts[b.1].cmp(&counts[a.1]).then(a.0.cmp(&b.0)));
    top.into_iter().take(n).map(|(_, k)| [sums[k][0] / counts[k] as f64, sums[k][1] / counts[k] as f64]).collect()
}

/// Bins of the displacement histograms, px; also the radius within which a recurring point is sought.
const BIN_PX: f64 = 2.0;
/// Displacement bins ranked before their recurrence is counted exactly.
const RANKED_BINS: usize = 24;
/// Points of `from` whose displacements are counted, at most.
const SAMPLE: usize = 40;

/// Up to `n` shifts `d` (longer than `min_len`, shorter than `reach`) under which the most of
/// the points `from` have a point of `to` again at `from + d`, each with that count, most first;
/// none under which fewer than about `min_fraction` of them recur.
///
/// The displacements from (a sample of at most 40 of) the points of `from` to every point of
/// `to` within `reach` are counted in 2-px bins; the best-filled bins (each with its 3 × 3
/// neighbourhood, so a cluster cut by a bin edge counts whole; none next to a better one) are
/// then counted exactly, each started at the centroid of its 3 × 3 bins' pairs and placed at the
/// mean offset of the points that recur near it (refined once).
pub(crate) fn recurring_shifts(
    from: &[[f64; 2]],
    to: &PointGrid,
    reach: f64,
    min_len: f64,
    min_fraction: f64,
    n: usize,
) -> Vec<([f64; 2], usize)> {
    let half = (reach / BIN_PX).ceil() as i64 + 1;
    let side = (2 * half + 1) as usize;
    let mut hist = vec![0u32; side * side];
    // The histogram only finds where to look: a sample of `from` does as well, at a bounded cost.
    let step = from.len().div_ceil(SAMPLE).max(1);
    let sample: Vec<[f64; 2]> = from.iter().step_by(step).copied().collect();
    // A cluster of at least `min_count` pairs puts a ninth of them in one of its 3 × 3 bins: the
    // bins that reach that ninth are noted as they do, and only they are looked at after.
    let min_count = (min_fraction * sample.len() as f64).ceil() as u32;
    let ninth = min_count.max(1).div_ceil(9);
    let mut full: Vec<(usize, usize)> = Vec::new();
    for m in &sample {
        for q in to.runs_around(*m, reach).flatten() {
            let d = [q[0] - m[0], q[1] - m[1]];
            if d[0] * d[0] + d[1] * d[1] > reach * reach {
                continue;
            }
            let (i, j) =
                (((d[0] / BIN_PX).round() as i64 + half) as usize, ((d[1] / BIN_PX).round() as i64 + half) as usize);
            let h = &mut hist[j * side + i];
            *h += 1;
            if *h == ninth {
                full.push((i, j));
            }
        }
    }
    // The 3 × 3 bins around bin (i, j), as (column, row, pairs).
    let around = |i: usize, j: usize| {
        let hist = &hist;
        (j.saturating_sub(1)..=(j + 1).min(side - 1))
            .flat_map(move |y| (i.saturating_sub(1)..=(i + 1).min(side - 1)).map(move |x| (x, y, hist[y * side + x])))
    };
    let min_bins = (min_len / BIN_PX).floor() as i64;
    let mut ranked: Vec<(u32, usize, usize)> = Vec::new();
    for &(i, j) in &full {
        let (di, dj) = (i as i64 - half, j as i64 - half);
        if di * di + dj * dj <= min_bins * min_bins {
            continue;
        }
        let count: u32 = around(i, j).map(|(_, _, c)| c).sum();
        if count >= min_count {
            ranked.push((count, i, j));
        }
    }
    ranked.sort_by(|a, b| b.0.cmp(&a.0).then((a.1, a.2).cmp(&(b.1, b.2))));
    let mut chosen: Vec<(usize, usize)> = Vec::new();
    for &(_, i, j) in &ranked {
        if chosen.len() == RANKED_BINS {
            break;
        }
        if chosen.iter().all(|&(ci, cj)| ci.abs_diff(i) > 1 || cj.abs_diff(j) > 1) {
            chosen.push((i, j));
        }
    }
    let mut out: Vec<([f64; 2], usize)> = chosen
        .into_iter()
        .filter_map(|(i, j)| {
            // Start from the centroid of the 3 × 3 bins' pairs, then take the mean offset of the
            // points that recur near it, twice over.
            let (mut total, mut sum) = (0.0, [0.0, 0.0]);
            for (x, y, c) in around(i, j) {
                let c = c as f64;
                total += c;
                sum = [sum[0] + c * (x as i64 - half) as f64, sum[1] + c * (y as i64 - half) as f64];
            }
            let mut d = [sum[0] / total * BIN_PX, sum[1] / total * BIN_PX];
            for _ in 0..2 {
                let (mut count, mut sum) = (0usize, [0.0, 0.0]);
                for m in from {
                    if let Some(q) = to.nearest_within([m[0] + d[0], m[1] + d[1]], BIN_PX) {
                        count += 1;
                        sum = [sum[0] + q[0] - m[0], sum[1] + q[1] - m[1]];
                    }
                }
                if count == 0 {
                    return None;
                }
                d = [sum[0] / count as f64, sum[1] / count as f64];
            }
            let recur =
                from.iter().filter(|m| to.nearest_within([m[0] + d[0], m[1] + d[1]], REPEAT_PX).is_some()).count();
            Some((d, recur))
        })
        .filter(|(d, _)| d[0].hypot(d[1]) > min_len)
        .collect();
    out.sort_by(|a, b| b.1.cmp(&a.1).then(a.0[0].total_cmp(&b.0[0])).then(a.0[1].total_cmp(&b.0[1])));
    out.truncate(n);
    out
}

/// Which of `points` (the map points of a pose's inliers) only repeat the map by a period of
/// theirs: `p` repeats when `p − d` is a point of `map` (the map around the pose), for a
/// displacement `d` (longer than 4 px, shorter than `reach`) under which at least `min_recur` of
/// `points` recur among themselves (a count, not a share: a view may hold two arrays of their own
/// pitches side by side, each under half of what it shows).
///
/// Matches along a comb or a lattice are not independent: once one tooth of a row of line ends
/// lies on one of the map's, a scale that fits the pitch lays the rest on theirs, wherever that
/// is. Only where the map's chain along a period starts does a match say where the view lies (a
/// view of a routing channel's clipped ends, off the map, matched 29 teeth of a map comb at a
/// scale of 0.857; a view of an array, one cell along it).
pub(crate) fn period_repeats(points: &[[f64; 2]], map: &PointGrid, reach: f64, min_recur: usize) -> Vec<bool> {
    if points.len() < min_recur.max(1) {
        return vec![false; points.len()];
    }
    let own = PointGrid::new(points.to_vec());
    let recur = |d: [f64; 2]| {
        points.iter().filter(|p| own.nearest_within([p[0] + d[0], p[1] + d[1]], REPEAT_PX).is_some()).count()
    };
    let share = min_recur as f64 / points.len() as f64;
    // One sign of each period: a chain's first point has no predecessor.
    let mut periods: Vec<[f64; 2]> = Vec::new();
    // Shortest first: a multiple then finds its period already there.
    let mut shifts = recurring_shifts(points, &own, reach, 4.0, share, PERIODS);
    shifts.sort_by(|a, b| a.0[0].hypot(a.0[1]).total_cmp(&b.0[0].hypot(b.0[1])));
    for (d, _) in shifts {
        let d = one_sign(d);
        // A multiple of a period makes no chain the period does not (and meets chance points).
        let multiple = |q: &[f64; 2]| {
            let k = ((d[0] * q[0] + d[1] * q[1]) / (q[0] * q[0] + q[1] * q[1])).round();
            k != 0.0 && (d[0] - k * q[0]).hypot(d[1] - k * q[1]) <= REPEAT_PX
        };
        if !periods.iter().any(multiple) && recur(d) >= min_recur {
            periods.push(d);
        }
    }
    points
        .iter()
        .map(|p| periods.iter().any(|d| map.nearest_within([p[0] - d[0], p[1] - d[1]], REPEAT_PX).is_some()))
        .collect()
}

/// Shifts looked for by [`period_repeats`], each sign apart: enough for two lattices' periods
/// after the multiples and diagonals of the first (a lattice recurs under each almost as often).
const PERIODS: usize = 24;

#[cfg(test)]
mod tests {
    use super::*;

    /// Uniform numbers in [0, 1) from a seeded LCG.
    fn uniform(seed: u64) -> impl FnMut() -> f64 {
        let mut state = seed;
        move || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    fn has(shifts: &[([f64; 2], usize)], d: [f64; 2], at_least: usize) -> bool {
        shifts.iter().any(|(s, c)| (s[0] - d[0]).abs() < 0.01 && (s[1] - d[1]).abs() < 0.01 && *c >= at_least)
    }

    #[test]
    fn a_lattice_recurs_at_its_pitch() {
        // A 5 × 5 lattice of pitch (14.5, 0) × (0, 20).
        let pts: Vec<[f64; 2]> = (0..5).flat_map(|j| (0..5).map(move |i| [i as f64 * 14.5, j as f64 * 20.0])).collect();
        let shifts = recurring_shifts(&pts, &PointGrid::new(pts.clone()), 150.0, 3.0, 0.1, 8);
        assert!(has(&shifts, [14.5, 0.0], 20) && has(&shifts, [-14.5, 0.0], 20), "{shifts:?}");
        assert!(has(&shifts, [0.0, 20.0], 20) && has(&shifts, [0.0, -20.0], 20), "{shifts:?}");
        assert!(shifts.iter().all(|(d, _)| d[0].hypot(d[1]) > 3.0));
    }

    #[test]
    fn a_block_placed_twice_recurs_at_its_offset_and_nothing_else_does() {
        // 30 scattered points and their copy 120.3 px right and 0.4 px down.
        let mut next = uniform(7);
        let block: Vec<[f64; 2]> = (0..30).map(|_| [100.0 * next(), 100.0 * next()]).collect();
        let mut all = block.clone();
        all.extend(block.iter().map(|p| [p[0] + 120.3, p[1] + 0.4]));
        let shifts = recurring_shifts(&block, &PointGrid::new(all), 200.0, 3.0, 0.5, 4);
        assert_eq!(shifts.len(), 1, "{shifts:?}");
        assert!((shifts[0].0[0] - 120.3).abs() < 1e-9 && (shifts[0].0[1] - 0.4).abs() < 1e-9, "{shifts:?}");
        assert_eq!(shifts[0].1, 30);
    }

    #[test]
    fn of_a_comb_only_each_chains_first_tooth_is_evidence() {
        // A row of 30 line-end corners, 4 and 8 px apart in turn (lines 4 px wide at a pitch of
        // 12), and 6 corners scattered off it. (At 5.5 and 6.5 px the row is near enough
        // periodic at 6 px, within the 1 px that makes two points one, to be a single chain.)
        let mut pts: Vec<[f64; 2]> =
            (0..30).map(|i| [100.0 + 12.0 * (i / 2) as f64 + 4.0 * (i % 2) as f64, 50.0]).collect();
        pts.extend([[10.0, 10.0], [37.0, 91.0], [150.0, 140.0], [260.0, 17.0], [301.0, 120.0], [73.0, 160.0]]);
        let repeats = period_repeats(&pts, &PointGrid::new(pts.clone()), 100.0, 8);
        // The two chains along the pitch start at the first two teeth; the rest repeat them.
        let free: Vec<usize> = (0..pts.len()).filter(|&i| !repeats[i]).collect();
        assert_eq!(free, vec![0, 1, 30, 31, 32, 33, 34, 35]);
        // Where the map's comb goes on beyond the view, its first teeth in view repeat it too.
        let mut map = pts.clone();
        map.extend([[88.0, 50.0], [92.0, 50.0]]);
        let repeats = period_repeats(&pts, &PointGrid::new(map), 100.0, 8);
        assert_eq!((0..pts.len()).filter(|&i| !repeats[i]).collect::<Vec<_>>(), vec![30, 31, 32, 33, 34, 35]);
        // A lattice is one match, however many points it has.
        let lattice: Vec<[f64; 2]> =
            (0..6).flat_map(|j| (0..6).map(move |i| [i as f64 * 14.5, j as f64 * 20.0])).collect();
        let repeats = period_repeats(&lattice, &PointGrid::new(lattice.clone()), 100.0, 8);
        assert_eq!(repeats.iter().filter(|&&r| !r).count(), 1);
    }

    #[test]
    fn scattered_points_and_short_rows_repeat_nothing() {
        let mut next = uniform(11);
        let mut pts: Vec<[f64; 2]> = (0..60).map(|_| [256.0 * next(), 256.0 * next()]).collect();
        let repeats = |pts: &[[f64; 2]]| period_repeats(pts, &PointGrid::new(pts.to_vec()), 100.0, 8);
        assert!(repeats(&pts).iter().all(|&r| !r));
        // A row of 6 periodic points among them: too short a chain to be told from chance.
        pts.extend((0..6).map(|i| [300.0 + 30.0 * i as f64, 300.0]));
        assert!(repeats(&pts).iter().all(|&r| !r));
        // Two rows of 12 of their own pitches beside them: each row counts once.
        pts.extend((0..12).map(|i| [20.0 + 12.5 * i as f64, 400.0]));
        pts.extend((0..12).map(|i| [20.0 + 17.0 * i as f64, 450.0]));
        // (A scattered point may lie by chance within 1 px of a row's period from another.)
        let r = repeats(&pts);
        assert!(r[..66].iter().filter(|&&r| r).count() <= 2, "{:?}", &r[..66]);
        assert_eq!(r[66..].iter().filter(|&&r| !r).count(), 2, "{:?}", &r[66..]);
        assert!(repeats(&[]).is_empty());
    }

    #[test]
    fn the_grid_finds_what_a_search_of_every_point_finds() {
        let mut next = uniform(3);
        // Scattered points, some clustered within a px, some at negative coordinates.
        let mut pts: Vec<[f64; 2]> = (0..300).map(|_| [300.0 * next() - 40.0, 200.0 * next() - 20.0]).collect();
        pts.extend((0..40).map(|_| [100.0 + next(), 50.0 + next()]));
        let grid = PointGrid::new(pts.clone());
        for _ in 0..5000 {
            let q = [340.0 * next() - 60.0, 240.0 * next() - 40.0];
            for radius in [REPEAT_PX, BIN_PX, 0.3] {
                let d2 = |p: &[f64; 2]| (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2);
                let truth = pts.iter().filter(|p| d2(p) <= radius * radius).min_by(|a, b| d2(a).total_cmp(&d2(b)));
                assert_eq!(grid.nearest_within(q, radius), truth.copied(), "{q:?} within {radius}");
            }
        }
        assert_eq!(PointGrid::new(Vec::new()).nearest_within([0.0, 0.0], 2.0), None);
    }

    #[test]
    fn a_lattices_most_frequent_displacements_are_its_pitches() {
        // An 8 × 6 lattice of pitch (14.5, 0) × (0, 20), each point moved by up to ±0.2 px along
        // its row (a displacement across a row, up or down, would fall in either sign's bin).
        let mut next = uniform(9);
        let pts: Vec<[f64; 2]> = (0..6)
            .flat_map(|j| (0..8).map(move |i| [i as f64 * 14.5, j as f64 * 20.0]))
            .map(|p| [p[0] + 0.4 * next() - 0.2, p[1]])
            .collect();
        let top = frequent_displacements(&pts, 100.0, 10, 2);
        // One sign of each: 7 · 6 pairs along x, 8 · 5 along y.
        assert_eq!(top.len(), 2, "{top:?}");
        assert!((top[0][0] - 14.5).abs() < 0.1 && top[0][1].abs() < 0.1, "{top:?}");
        assert!(top[1][0].abs() < 0.1 && (top[1][1] - 20.0).abs() < 0.1, "{top:?}");
        // Nothing recurs as often as `floor` asks.
        assert!(frequent_displacements(&pts, 100.0, 43, 2).is_empty());
    }

    #[test]
    fn the_grid_finds_the_nearest_point_within_the_radius() {
        let grid = PointGrid::new(vec![[10.0, 10.0], [10.6, 10.0], [30.0, 30.0]]);
        assert_eq!(grid.nearest_within([10.5, 10.0], 1.0), Some([10.6, 10.0]));
        assert_eq!(grid.nearest_within([20.0, 20.0], 1.0), None);
    }
}

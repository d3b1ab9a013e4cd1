//! Choosing the eye-point's bases.

use waferloc_features::Corner;

use crate::index::{HashIndex, VoteConfig};

/// The field is split into `SPREAD × SPREAD` cells for spreading the bases.
const SPREAD: usize = 3;

/// Corners closer than this to another are not used in bases, px.
const MIN_ISOLATION_PX: f32 = 5.0;

/// Picks up to `n` bases among the eye-point's corners for voting, best first.
///
/// A basis qualifies when its length maps into the stored range at every scale the index serves,
/// its orientation key is neither axis-aligned nor diagonal, its neighbourhood lies mostly inside
/// the field, and both corners have arms and no close neighbour. Qualifying pairs among the 80
/// strongest corners after the top tenth are taken in order of their strength ranks, one per cell of a 3 × 3 grid
/// over the field per round, each corner in at most one basis: one bad corner spoils at most one
/// basis, and one bad area few.
pub fn select_bases(
    index: &HashIndex,
    eye: &[Corner],
    field: (u32, u32),
    n: usize,
    vote: &VoteConfig,
) -> Vec<(usize, usize)> {
    let Some([lo, hi]) = index.config().eye_basis_range() else { return Vec::new() };
    let (lo, hi) = (lo * 1.01, hi * 0.99);
    // Corners likely to be on the map too: with arms (a bisector) and no other corner crowding
    // them, where detection is stable.
    let isolated = |i: usize| {
        let c = &eye[i];
        eye.iter().enumerate().all(|(j, o)| j == i || (o.x - c.x).hypot(o.y - c.y) >= MIN_ISOLATION_PX)
    };
    let mut order: Vec<usize> = (0..eye.len()).filter(|&i| eye[i].bisector.is_finite() && isolated(i)).collect();
    order.sort_by(|&a, &b| eye[b].strength.total_cmp(&eye[a].strength).then(a.cmp(&b)));
    // The very strongest corners are the least likely to be on the map: full-contrast debris and
    // scratches outshine every layer edge. Skip the top tenth.
    order.drain(..order.len() / 10);
    order.truncate(80);
    let (w, h) = (field.0 as f64, field.1 as f64);
    let keep_in = 0.6 * index.config().neighbourhood;
    let mut pairs: Vec<(usize, usize, usize, usize)> = Vec::new();
    for (ri, &i) in order.iter().enumerate() {
        for (rj, &j) in order.iter().enumerate().skip(ri + 1) {
            let (a, b) = (&eye[i], &eye[j]);
            let l = ((a.x - b.x) as f64).hypot((a.y - b.y) as f64);
            if l < lo || l > hi {
                continue;
            }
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
            pairs.push((ri + rj, cell, i, j));
        }
    }
    pairs.sort_unstable();
    // Rounds over the field's cells: each round takes the best unused pair of every cell, so the
    // bases spread over the field and one obliterated or unlike area spoils few of them.
    let mut used = vec![false; eye.len()];
    let mut taken = vec![false; pairs.len()];
    let mut out = Vec::new();
    while out.len() < n {
        let mut cell_done = [false; SPREAD * SPREAD];
        let before = out.len();
        for (k, &(_, cell, i, j)) in pairs.iter().enumerate() {
            if out.len() == n {
                break;
            }
            if taken[k] || cell_done[cell] || used[i] || used[j] {
                continue;
            }
            taken[k] = true;
            cell_done[cell] = true;
            used[i] = true;
            used[j] = true;
            out.push((i, j));
        }
        if out.len() == before {
            break;
        }
    }
    out
}

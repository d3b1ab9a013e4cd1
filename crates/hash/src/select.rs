//! Choosing the eye-point's bases.

use waferloc_features::Corner;

use crate::index::{HashIndex, VoteConfig};

/// Picks up to `n` bases among the eye-point's corners for voting, best first.
///
/// A basis qualifies when its length maps into the stored range at every scale the index serves,
/// its orientation key is not axis-aligned, and its neighbourhood lies mostly inside the field.
/// Qualifying pairs of the strongest corners are taken in order of their strength ranks, each
/// corner in at most one basis, so that one bad corner spoils at most one basis.
pub fn select_bases(
    index: &HashIndex,
    eye: &[Corner],
    field: (u32, u32),
    n: usize,
    vote: &VoteConfig,
) -> Vec<(usize, usize)> {
    let Some([lo, hi]) = index.config().eye_basis_range() else { return Vec::new() };
    let (lo, hi) = (lo * 1.01, hi * 0.99);
    let mut order: Vec<usize> = (0..eye.len()).collect();
    order.sort_by(|&a, &b| eye[b].strength.total_cmp(&eye[a].strength).then(a.cmp(&b)));
    order.truncate(60);
    let (w, h) = (field.0 as f64, field.1 as f64);
    let keep_in = 0.6 * index.config().neighbourhood;
    let mut pairs: Vec<(usize, usize, usize)> = Vec::new();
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
            pairs.push((ri + rj, i, j));
        }
    }
    pairs.sort_unstable();
    let mut used = vec![false; eye.len()];
    let mut out = Vec::new();
    for (_, i, j) in pairs {
        if out.len() == n {
            break;
        }
        if used[i] || used[j] {
            continue;
        }
        used[i] = true;
        used[j] = true;
        out.push((i, j));
    }
    out
}

//! Pose pooling: the candidates of every basis voted so far, grouped by the pose they imply, so
//! that a pose which several bases point at is verified even when no single vote ranks it high.
//!
//! A vote sees only the eye corners near its basis, so on a repetitive layout the true map basis
//! often ties with dozens of look-alikes. The look-alikes of different bases lie at unrelated
//! poses, while every true basis points at the same one: agreement between bases is evidence that
//! no single vote has.

use std::collections::HashMap;

use waferloc_verify::Similarity;

/// Poses whose centres lie this close agree, map px (a basis's pose is good to a few px there).
const CENTRE_PX: f64 = 8.0;
/// … and whose angles differ by at most this, radians (3°).
const ANGLE_RAD: f64 = 3.0 * std::f64::consts::PI / 180.0;
/// … and whose scales differ by at most this factor, as a natural log (3 %).
const LOG_SCALE: f64 = 0.03;

/// One candidate: the pose an (eye basis, map basis) pair implies.
#[derive(Clone, Copy, Debug)]
pub(crate) struct PoolEntry {
    /// The eye basis (its index among the bases tried) that voted for it.
    pub basis_rank: usize,
    /// Its votes in that basis's vote.
    pub votes: u32,
    /// The two-point pose.
    pub initial: Similarity,
    /// Where the pose puts the eye-point's centre, map px.
    pub center: [f64; 2],
    /// The map basis.
    pub map_basis: u32,
}

/// The candidates of the bases voted so far, bucketed by centre.
#[derive(Default)]
pub(crate) struct PosePool {
    entries: Vec<PoolEntry>,
    angle: Vec<f64>,
    log_scale: Vec<f64>,
    cells: HashMap<(i64, i64), Vec<u32>>,
}

impl PosePool {
    fn cell(center: [f64; 2]) -> (i64, i64) {
        ((center[0] / CENTRE_PX).floor() as i64, (center[1] / CENTRE_PX).floor() as i64)
    }

    /// Adds a candidate.
    pub fn push(&mut self, entry: PoolEntry) {
        let id = self.entries.len() as u32;
        self.cells.entry(Self::cell(entry.center)).or_default().push(id);
        self.angle.push(entry.initial.angle());
        self.log_scale.push(entry.initial.scale().ln());
        self.entries.push(entry);
    }

    fn agree(&self, i: usize, j: usize) -> bool {
        let (a, b) = (&self.entries[i], &self.entries[j]);
        let (dx, dy) = (a.center[0] - b.center[0], a.center[1] - b.center[1]);
        let turn = (self.angle[i] - self.angle[j]).rem_euclid(std::f64::consts::TAU);
        dx * dx + dy * dy <= CENTRE_PX * CENTRE_PX
            && turn.min(std::f64::consts::TAU - turn) <= ANGLE_RAD
            && (self.log_scale[i] - self.log_scale[j]).abs() <= LOG_SCALE
    }

    /// The candidates that at least `min_bases` distinct eye bases agree with, each with its
    /// support (the sum over the agreeing bases of each one's most votes for the pose), most
    /// support first (ties: more votes of its own, then order of arrival).
    pub fn agreed(&self, min_bases: usize) -> Vec<(u32, &PoolEntry)> {
        let mut out = Vec::new();
        let mut best_of: HashMap<usize, u32> = HashMap::new();
        for (i, e) in self.entries.iter().enumerate() {
            best_of.clear();
            best_of.insert(e.basis_rank, e.votes);
            let (cx, cy) = Self::cell(e.center);
            for nx in cx - 1..=cx + 1 {
                for ny in cy - 1..=cy + 1 {
                    for &j in self.cells.get(&(nx, ny)).map_or(&[][..], |v| &v[..]) {
                        let o = &self.entries[j as usize];
                        if o.basis_rank != e.basis_rank && self.agree(i, j as usize) {
                            let slot = best_of.entry(o.basis_rank).or_default();
                            *slot = (*slot).max(o.votes);
                        }
                    }
                }
            }
            if best_of.len() >= min_bases {
                out.push((best_of.values().sum::<u32>(), i));
            }
        }
        out.sort_by(|a, b| {
            b.0.cmp(&a.0).then(self.entries[b.1].votes.cmp(&self.entries[a.1].votes)).then(a.1.cmp(&b.1))
        });
        out.into_iter().map(|(s, i)| (s, &self.entries[i])).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entry(basis_rank: usize, votes: u32, tx: f64, angle_deg: f64) -> PoolEntry {
        let (s, c) = angle_deg.to_radians().sin_cos();
        let initial = Similarity { a: c, b: s, tx, ty: 500.0 };
        PoolEntry { basis_rank, votes, initial, center: initial.apply([127.5, 127.5]), map_basis: 0 }
    }

    #[test]
    fn poses_of_different_bases_that_agree_are_pooled() {
        let mut pool = PosePool::default();
        pool.push(entry(0, 5, 1000.0, 10.0));
        pool.push(entry(1, 4, 1003.0, 11.0)); // agrees with the first
        pool.push(entry(1, 9, 3000.0, 10.0)); // a look-alike elsewhere
        pool.push(entry(2, 9, 1001.0, 40.0)); // same place, another angle
        pool.push(entry(0, 6, 1002.0, 10.5)); // same basis as the first: no agreement of its own
        let agreed = pool.agreed(2);
        let ranks: Vec<(u32, usize)> = agreed.iter().map(|(s, e)| (*s, e.basis_rank)).collect();
        assert_eq!(ranks, vec![(10, 0), (10, 1), (9, 0)]);
        assert!(pool.agreed(3).is_empty());
    }

    #[test]
    fn angles_agree_across_the_half_circle_cut() {
        let mut pool = PosePool::default();
        pool.push(entry(0, 3, 1000.0, 179.0));
        pool.push(entry(1, 3, 1000.0, -179.5));
        assert_eq!(pool.agreed(2).len(), 2);
    }
}

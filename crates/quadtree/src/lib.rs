//! A linear quadtree over map positions: the spatial filter of the paper's §3.1 (BRIEF §2.4).
//!
//! Positions are binned into a `2^k × 2^k` grid of square cells ([`ZGrid`]) and each cell gets
//! its Z-order (Morton) key, so that every quadtree node is one contiguous range of keys. Items
//! stored sorted by key ([`LinearQuadtree`], or any sorted key slice through [`ZRanges`]) answer
//! "everything inside this box" by visiting only the key ranges of the nodes that cover the box,
//! found by descending the implicit tree — without removing or copying any data.
//!
//! Invariants:
//! - A query returns every item whose *cell* meets the query box (cells are the resolution:
//!   callers grow boxes by what an item's extent needs, and may filter exactly afterwards).
//! - Keys are pure functions of position and grid: no state, no I/O.
//!
//! ```
//! use waferloc_quadtree::{LinearQuadtree, Region, ZGrid};
//! let grid = ZGrid::new(1024.0, 1024.0, 64.0);
//! let tree = LinearQuadtree::new(grid, vec![([10.0, 10.0], "a"), ([900.0, 500.0], "b")]);
//! let hits: Vec<_> = tree.query(&Region::new(0.0, 0.0, 100.0, 100.0)).map(|(_, v)| *v).collect();
//! assert_eq!(hits, vec!["a"]);
//! ```

use serde::{Deserialize, Serialize};

/// A closed box in map px, `x0 ≤ x1`, `y0 ≤ y1`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Region {
    /// Left.
    pub x0: f64,
    /// Top.
    pub y0: f64,
    /// Right.
    pub x1: f64,
    /// Bottom.
    pub y1: f64,
}

impl Region {
    /// The box with corners `(x0, y0)` and `(x1, y1)`, in either order. A NaN bound stays NaN
    /// (so callers can reject it), it is not dropped.
    pub fn new(x0: f64, y0: f64, x1: f64, y1: f64) -> Self {
        let order = |a: f64, b: f64| if a <= b { (a, b) } else { (b, a) };
        let ((x0, x1), (y0, y1)) = (order(x0, x1), order(y0, y1));
        Self { x0, y0, x1, y1 }
    }

    /// True when every bound is finite.
    pub fn is_finite(&self) -> bool {
        [self.x0, self.y0, self.x1, self.y1].iter().all(|v| v.is_finite())
    }

    /// The box grown by `m` on every side.
    pub fn grown(&self, m: f64) -> Self {
        Self { x0: self.x0 - m, y0: self.y0 - m, x1: self.x1 + m, y1: self.y1 + m }
    }

    /// True when `p` lies in the box.
    pub fn contains(&self, p: [f64; 2]) -> bool {
        // `&`, not `&&`: no branch for a filter to mispredict.
        (p[0] >= self.x0) & (p[0] <= self.x1) & (p[1] >= self.y0) & (p[1] <= self.y1)
    }

    /// Area in px².
    pub fn area(&self) -> f64 {
        (self.x1 - self.x0).max(0.0) * (self.y1 - self.y0).max(0.0)
    }
}

/// Interleaves the bits of `x` and `y` (x in the even bits): the Z-order key of cell `(x, y)`.
pub fn morton(x: u16, y: u16) -> u32 {
    fn spread(v: u16) -> u32 {
        let mut v = v as u32;
        v = (v | (v << 8)) & 0x00FF_00FF;
        v = (v | (v << 4)) & 0x0F0F_0F0F;
        v = (v | (v << 2)) & 0x3333_3333;
        v = (v | (v << 1)) & 0x5555_5555;
        v
    }
    spread(x) | (spread(y) << 1)
}

/// The square-cell grid that keys positions: `2^levels` cells a side, covering the map.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ZGrid {
    cell_px: f64,
    levels: u32,
}

impl ZGrid {
    /// A grid of cells of `cell_px` (at least 1 px) covering a `width × height` map (at most
    /// 65,536 cells a side).
    pub fn new(width: f64, height: f64, cell_px: f64) -> Self {
        let cell_px = if cell_px.is_finite() && cell_px >= 1.0 { cell_px } else { 1.0 };
        let cells = (width.max(height).max(1.0) / cell_px).ceil().max(1.0);
        let levels = (cells.log2().ceil() as u32).min(16);
        Self { cell_px, levels }
    }

    /// Checks what [`ZGrid::new`] guarantees (for a grid read from a file): at most 16 levels,
    /// a finite cell of at least 1 px.
    pub fn check(&self) -> Result<(), String> {
        if self.levels > 16 || !(self.cell_px.is_finite() && self.cell_px >= 1.0) {
            return Err(format!("grid of {} levels with {} px cells", self.levels, self.cell_px));
        }
        Ok(())
    }

    /// Cells per side.
    pub fn side(&self) -> u32 {
        1 << self.levels
    }

    /// The cell size, px.
    pub fn cell_px(&self) -> f64 {
        self.cell_px
    }

    fn cell(&self, v: f64) -> u16 {
        let c = (v / self.cell_px).floor();
        c.clamp(0.0, (self.side() - 1) as f64) as u16
    }

    /// The key of the cell holding `p` (positions outside the map clamp to the border cells).
    pub fn key(&self, p: [f64; 2]) -> u32 {
        morton(self.cell(p[0]), self.cell(p[1]))
    }

    /// The sorted, disjoint key ranges (half-open) of the quadtree nodes that cover `region`,
    /// descending at most until nodes are single cells.
    ///
    /// # Runtime
    /// O(perimeter of the region in cells · levels) ranges at most; ranges that touch are merged.
    pub fn ranges(&self, region: &Region) -> ZRanges {
        let mut out: Vec<(u32, u32)> = Vec::new();
        if region.x1 < 0.0 || region.y1 < 0.0 {
            return ZRanges(out);
        }
        let (cx0, cy0) = (self.cell(region.x0) as u32, self.cell(region.y0) as u32);
        let (cx1, cy1) = (self.cell(region.x1) as u32, self.cell(region.y1) as u32);
        self.descend(0, 0, self.levels, [cx0, cy0, cx1, cy1], &mut out);
        let mut merged: Vec<(u32, u32)> = Vec::with_capacity(out.len());
        for r in out {
            match merged.last_mut() {
                Some(last) if last.1 == r.0 => last.1 = r.1,
                _ => merged.push(r),
            }
        }
        ZRanges(merged)
    }

    fn descend(&self, x: u32, y: u32, level: u32, b: [u32; 4], out: &mut Vec<(u32, u32)>) {
        let size = 1u32 << level;
        let (x1, y1) = (x + size - 1, y + size - 1);
        if x > b[2] || y > b[3] || x1 < b[0] || y1 < b[1] {
            return;
        }
        let start = morton(x as u16, y as u16);
        let len = 1u64 << (2 * level);
        if x >= b[0] && y >= b[1] && x1 <= b[2] && y1 <= b[3] {
            out.push((start, (start as u64 + len).min(u32::MAX as u64) as u32));
            return;
        }
        let h = size / 2;
        // Children in Z order: (0,0), (1,0), (0,1), (1,1).
        self.descend(x, y, level - 1, b, out);
        self.descend(x + h, y, level - 1, b, out);
        self.descend(x, y + h, level - 1, b, out);
        self.descend(x + h, y + h, level - 1, b, out);
    }
}

/// Sorted, disjoint, half-open key ranges: a region in key space.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ZRanges(Vec<(u32, u32)>);

impl ZRanges {
    /// The ranges.
    pub fn as_slice(&self) -> &[(u32, u32)] {
        &self.0
    }

    /// For a slice of keys sorted ascending, the index ranges whose keys fall in these ranges.
    ///
    /// # Runtime
    /// O(ranges · log n).
    pub fn index_ranges<'a>(&'a self, sorted_keys: &'a [u32]) -> impl Iterator<Item = std::ops::Range<usize>> + 'a {
        self.0.iter().filter_map(move |&(lo, hi)| {
            let a = sorted_keys.partition_point(|&k| k < lo);
            let b = sorted_keys.partition_point(|&k| k < hi);
            (b > a).then_some(a..b)
        })
    }
}

/// Items with map positions, sorted by Z key: a quadtree in one flat array.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LinearQuadtree<T> {
    grid: ZGrid,
    keys: Vec<u32>,
    items: Vec<([f64; 2], T)>,
}

impl<T> LinearQuadtree<T> {
    /// Sorts `items` by the key of their position.
    pub fn new(grid: ZGrid, mut items: Vec<([f64; 2], T)>) -> Self {
        items.sort_by_key(|(p, _)| grid.key(*p));
        let keys = items.iter().map(|(p, _)| grid.key(*p)).collect();
        Self { grid, keys, items }
    }

    /// The grid.
    pub fn grid(&self) -> &ZGrid {
        &self.grid
    }

    /// Number of items.
    pub fn len(&self) -> usize {
        self.items.len()
    }

    /// True when there are no items.
    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    /// Checks that keys match positions and are sorted (for a tree read from a file).
    pub fn check(&self) -> Result<(), String> {
        self.grid.check()?;
        if self.keys.len() != self.items.len() {
            return Err("keys and items differ in length".into());
        }
        if self.keys.windows(2).any(|w| w[0] > w[1]) {
            return Err("keys out of order".into());
        }
        if self
            .items
            .iter()
            .zip(&self.keys)
            .any(|((p, _), &k)| !(p[0].is_finite() && p[1].is_finite()) || self.grid.key(*p) != k)
        {
            return Err("a key does not match its position".into());
        }
        Ok(())
    }

    /// The payloads, in key order.
    pub fn payloads(&self) -> impl Iterator<Item = &T> {
        self.items.iter().map(|(_, t)| t)
    }

    /// Every item whose position lies in `region` (exactly: cells are visited, positions filtered).
    pub fn query<'a>(&'a self, region: &Region) -> impl Iterator<Item = &'a ([f64; 2], T)> + 'a {
        let r = *region;
        self.spans(region).into_iter().flat_map(move |s| self.items[s].iter()).filter(move |(p, _)| r.contains(*p))
    }

    /// The runs of ranks (in key order) of the cells that meet `region`: a superset of what
    /// [`LinearQuadtree::query`] gives, for callers that filter the positions themselves.
    pub fn spans(&self, region: &Region) -> Vec<std::ops::Range<usize>> {
        self.grid.ranges(region).index_ranges(&self.keys).collect()
    }

    /// The items, in key order: rank `i` is `items()[i]`.
    pub fn items(&self) -> &[([f64; 2], T)] {
        &self.items
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn morton_interleaves() {
        assert_eq!(morton(0, 0), 0);
        assert_eq!(morton(1, 0), 1);
        assert_eq!(morton(0, 1), 2);
        assert_eq!(morton(3, 3), 15);
        assert_eq!(morton(2, 0), 4);
    }

    #[test]
    fn a_whole_map_query_is_one_range() {
        let g = ZGrid::new(1000.0, 1000.0, 10.0);
        assert_eq!(g.ranges(&Region::new(-5.0, -5.0, 2000.0, 2000.0)).as_slice().len(), 1);
    }

    fn points() -> impl Strategy<Value = Vec<(f64, f64)>> {
        prop::collection::vec((0.0..2000.0f64, 0.0..1500.0f64), 0..300)
    }

    proptest! {
        #[test]
        fn query_equals_brute_force(pts in points(), x0 in -100.0..2100.0f64, y0 in -100.0..1600.0f64,
                                    w in 0.0..900.0f64, h in 0.0..900.0f64, cell in 1.0..200.0f64) {
            let grid = ZGrid::new(2000.0, 1500.0, cell);
            let items: Vec<([f64; 2], usize)> = pts.iter().enumerate().map(|(i, &(x, y))| ([x, y], i)).collect();
            let tree = LinearQuadtree::new(grid, items);
            let region = Region::new(x0, y0, x0 + w, y0 + h);
            let mut got: Vec<usize> = tree.query(&region).map(|(_, i)| *i).collect();
            got.sort_unstable();
            let want: Vec<usize> = pts.iter().enumerate().filter(|(_, &(x, y))| region.contains([x, y])).map(|(i, _)| i).collect();
            prop_assert_eq!(got, want);
        }
    }
}

//! The wafer layout as geometry: a reticle field of dies, each partitioned into functional regions
//! whose rectangles are generated on demand from `(seed, die, region)`.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::seed::sub_seed;

/// An axis-aligned rectangle of one layer, in layout units (map pixels; pixel centres at integers).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Rect {
    /// Left edge.
    pub x0: f64,
    /// Top edge.
    pub y0: f64,
    /// Right edge (`x1 > x0`).
    pub x1: f64,
    /// Bottom edge (`y1 > y0`).
    pub y1: f64,
    /// Layer index, `0..LAYERS`; higher layers are drawn over lower ones.
    pub layer: u8,
}

impl Rect {
    fn new(x0: f64, y0: f64, x1: f64, y1: f64, layer: u8) -> Self {
        Self { x0, y0, x1, y1, layer }
    }

    /// True when the rectangle meets the box `[x0, x1] × [y0, y1]`.
    pub fn intersects(&self, b: &BBox) -> bool {
        self.x1 >= b.x0 && self.x0 <= b.x1 && self.y1 >= b.y0 && self.y0 <= b.y1
    }
}

/// A closed box in layout units.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct BBox {
    /// Left.
    pub x0: f64,
    /// Top.
    pub y0: f64,
    /// Right.
    pub x1: f64,
    /// Bottom.
    pub y1: f64,
}

impl BBox {
    /// The box grown by `m` on every side.
    pub fn grown(&self, m: f64) -> Self {
        Self { x0: self.x0 - m, y0: self.y0 - m, x1: self.x1 + m, y1: self.y1 + m }
    }
    fn intersects(&self, o: &BBox) -> bool {
        self.x1 >= o.x0 && self.x0 <= o.x1 && self.y1 >= o.y0 && self.y0 <= o.y1
    }
    fn contains(&self, x: f64, y: f64) -> bool {
        x >= self.x0 && x < self.x1 && y >= self.y0 && y < self.y1
    }
}

/// Number of layers a layout draws (bottom to top: active, poly, metal).
pub const LAYERS: usize = 3;

/// What a part of the wafer holds. Eye-points are labelled with the class they mostly see.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ContentClass {
    /// Random Manhattan geometry, several sizes and layers.
    Logic,
    /// Long parallel lines with breaks.
    Routing,
    /// Rows of bond pads.
    Pads,
    /// Alignment marks and labels.
    Marks,
    /// A purely periodic memory-like array: cannot be located from inside.
    Array,
    /// Nothing: cannot be located.
    Blank,
    /// Scribe lane between dies: mostly blank with a few marks.
    Scribe,
}

impl ContentClass {
    /// Every class, in a fixed order.
    pub const ALL: [ContentClass; 7] = [
        ContentClass::Logic,
        ContentClass::Routing,
        ContentClass::Pads,
        ContentClass::Marks,
        ContentClass::Array,
        ContentClass::Blank,
        ContentClass::Scribe,
    ];
    /// The lower-case name used in `truth.jsonl`.
    pub fn name(self) -> &'static str {
        match self {
            ContentClass::Logic => "logic",
            ContentClass::Routing => "routing",
            ContentClass::Pads => "pads",
            ContentClass::Marks => "marks",
            ContentClass::Array => "array",
            ContentClass::Blank => "blank",
            ContentClass::Scribe => "scribe",
        }
    }
}

/// The share of die area given to each content kind (normalised when used).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClassShares {
    /// Random logic. Default 0.44.
    pub logic: f64,
    /// Routing channels. Default 0.12.
    pub routing: f64,
    /// Bond-pad rows. Default 0.08.
    pub pads: f64,
    /// Marks and labels. Default 0.06.
    pub marks: f64,
    /// Periodic arrays. Default 0.15.
    pub array: f64,
    /// Featureless areas. Default 0.15.
    pub blank: f64,
}

impl Default for ClassShares {
    fn default() -> Self {
        Self { logic: 0.44, routing: 0.12, pads: 0.08, marks: 0.06, array: 0.15, blank: 0.15 }
    }
}

/// How the reticle field is laid out. All lengths in map pixels.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LayoutConfig {
    /// Die pitch (die plus one scribe lane). Default 1024.
    pub die_pitch_px: f64,
    /// Scribe-lane width. Default 48.
    pub scribe_px: f64,
    /// Smallest side of a functional region. Default 160.
    pub region_min_px: f64,
    /// Largest side of a functional region. Default 640.
    pub region_max_px: f64,
    /// Share of each content kind.
    pub shares: ClassShares,
}

impl Default for LayoutConfig {
    fn default() -> Self {
        Self {
            die_pitch_px: 1024.0,
            scribe_px: 48.0,
            region_min_px: 160.0,
            region_max_px: 640.0,
            shares: ClassShares::default(),
        }
    }
}

/// A functional region of one die.
#[derive(Clone, Copy, Debug)]
struct Region {
    bbox: BBox,
    class: ContentClass,
    seed: u64,
}

/// A wafer layout: geometry generated on demand, so any rectangle of any size of map can be
/// rendered without holding the whole map.
#[derive(Clone, Debug)]
pub struct Layout {
    seed: u64,
    config: LayoutConfig,
}

impl Layout {
    /// The layout of wafer `seed`.
    pub fn new(seed: u64, config: LayoutConfig) -> Self {
        Self { seed, config }
    }

    /// The layout's seed.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The layout's configuration.
    pub fn config(&self) -> &LayoutConfig {
        &self.config
    }

    fn die_of(&self, x: f64, y: f64) -> (i64, i64) {
        let p = self.config.die_pitch_px;
        ((x / p).floor() as i64, (y / p).floor() as i64)
    }

    fn die_core(&self, dx: i64, dy: i64) -> BBox {
        let p = self.config.die_pitch_px;
        let s = self.config.scribe_px;
        BBox { x0: dx as f64 * p, y0: dy as f64 * p, x1: (dx + 1) as f64 * p - s, y1: (dy + 1) as f64 * p - s }
    }

    /// The die's functional regions: a seeded guillotine partition of its core.
    fn regions(&self, dx: i64, dy: i64) -> Vec<Region> {
        let die_seed = sub_seed(self.seed, &[1, dx as u64, dy as u64]);
        let mut rng = ChaCha8Rng::seed_from_u64(die_seed);
        let mut out = Vec::new();
        let mut stack = vec![self.die_core(dx, dy)];
        let (lo, hi) = (self.config.region_min_px, self.config.region_max_px);
        while let Some(b) = stack.pop() {
            let (w, h) = (b.x1 - b.x0, b.y1 - b.y0);
            let longest = w.max(h);
            let must_split = longest > hi;
            let may_split = longest >= 2.0 * lo && rng.random::<f64>() < 0.5;
            if must_split || may_split {
                let span = longest - 2.0 * lo;
                let cut = lo + (rng.random::<f64>() * span / 8.0).floor() * 8.0;
                if w >= h {
                    stack.push(BBox { x1: b.x0 + cut, ..b });
                    stack.push(BBox { x0: b.x0 + cut, ..b });
                } else {
                    stack.push(BBox { y1: b.y0 + cut, ..b });
                    stack.push(BBox { y0: b.y0 + cut, ..b });
                }
            } else {
                let class = self.draw_class(&mut rng);
                out.push(Region { bbox: b, class, seed: sub_seed(die_seed, &[2, out.len() as u64]) });
            }
        }
        out
    }

    fn draw_class(&self, rng: &mut ChaCha8Rng) -> ContentClass {
        let s = &self.config.shares;
        let table = [
            (s.logic, ContentClass::Logic),
            (s.routing, ContentClass::Routing),
            (s.pads, ContentClass::Pads),
            (s.marks, ContentClass::Marks),
            (s.array, ContentClass::Array),
            (s.blank, ContentClass::Blank),
        ];
        let total: f64 = table.iter().map(|t| t.0.max(0.0)).sum();
        let mut r = rng.random::<f64>() * total;
        for (share, class) in table {
            r -= share.max(0.0);
            if r < 0.0 {
                return class;
            }
        }
        ContentClass::Logic
    }

    /// The content class at a layout point.
    pub fn class_at(&self, x: f64, y: f64) -> ContentClass {
        let (dx, dy) = self.die_of(x, y);
        if !self.die_core(dx, dy).contains(x, y) {
            return ContentClass::Scribe;
        }
        self.regions(dx, dy).into_iter().find(|r| r.bbox.contains(x, y)).map_or(ContentClass::Blank, |r| r.class)
    }

    /// Every rectangle that meets `bbox`.
    pub fn rects_in(&self, bbox: &BBox) -> Vec<Rect> {
        let (dx0, dy0) = self.die_of(bbox.x0, bbox.y0);
        let (dx1, dy1) = self.die_of(bbox.x1, bbox.y1);
        let mut out = Vec::new();
        for dy in dy0..=dy1 {
            for dx in dx0..=dx1 {
                for region in self.regions(dx, dy) {
                    if region.bbox.intersects(bbox) {
                        let mut rects = Vec::new();
                        generate_region(&region, &mut rects);
                        out.extend(rects.into_iter().filter(|r| r.intersects(bbox)));
                    }
                }
                let mut rects = Vec::new();
                self.generate_scribe(dx, dy, &mut rects);
                out.extend(rects.into_iter().filter(|r| r.intersects(bbox)));
            }
        }
        out
    }

    /// A few marks and test pads in the die's scribe lanes, at places of the die's own.
    fn generate_scribe(&self, dx: i64, dy: i64, out: &mut Vec<Rect>) {
        let mut rng = ChaCha8Rng::seed_from_u64(sub_seed(self.seed, &[3, dx as u64, dy as u64]));
        let core = self.die_core(dx, dy);
        let s = self.config.scribe_px;
        let lanes = [
            BBox { x0: core.x1, y0: core.y0, x1: core.x1 + s, y1: core.y1 + s },
            BBox { x0: core.x0, y0: core.y1, x1: core.x1, y1: core.y1 + s },
        ];
        for lane in lanes {
            let n = rng.random_range(1..=3);
            for _ in 0..n {
                let cx = rng.random_range(lane.x0 + 20.0..(lane.x1 - 20.0).max(lane.x0 + 21.0));
                let cy = rng.random_range(lane.y0 + 20.0..(lane.y1 - 20.0).max(lane.y0 + 21.0));
                if rng.random::<f64>() < 0.6 {
                    push_cross(out, cx, cy, rng.random_range(12.0..18.0), rng.random_range(3.0..6.0), 2);
                } else {
                    let h = rng.random_range(8.0..14.0);
                    out.push(Rect::new(cx - h, cy - h, cx + h, cy + h, 2));
                    out.push(Rect::new(cx - h / 2.0, cy - h / 2.0, cx + h / 2.0, cy + h / 2.0, 0));
                }
            }
        }
    }
}

fn snap(v: f64, q: f64) -> f64 {
    (v / q).round() * q
}

fn push_cross(out: &mut Vec<Rect>, cx: f64, cy: f64, arm: f64, width: f64, layer: u8) {
    let w = width / 2.0;
    out.push(Rect::new(cx - arm, cy - w, cx + arm, cy + w, layer));
    out.push(Rect::new(cx - w, cy - arm, cx + w, cy - w, layer));
    out.push(Rect::new(cx - w, cy + w, cx + w, cy + arm, layer));
}

/// The rectangles of one region, from the region's own seed. Content stays `MARGIN` inside the
/// region so that regions never touch.
fn generate_region(region: &Region, out: &mut Vec<Rect>) {
    const MARGIN: f64 = 6.0;
    let b = region.bbox.grown(-MARGIN);
    let mut rng = ChaCha8Rng::seed_from_u64(region.seed);
    match region.class {
        ContentClass::Logic => logic(&b, &mut rng, out),
        ContentClass::Routing => routing(&b, &mut rng, out),
        ContentClass::Pads => pads(&b, &mut rng, out),
        ContentClass::Marks => marks(&b, &mut rng, out),
        ContentClass::Array => array(&b, &mut rng, out),
        ContentClass::Blank | ContentClass::Scribe => {}
    }
}

/// Random Manhattan geometry: per layer, cells of a region-specific size, each holding a rectangle
/// with some probability; now and then a wire spanning several cells.
fn logic(b: &BBox, rng: &mut ChaCha8Rng, out: &mut Vec<Rect>) {
    let cell = [12.0, 16.0, 24.0, 32.0, 48.0][rng.random_range(0..5)];
    let nx = ((b.x1 - b.x0) / cell).floor() as usize;
    let ny = ((b.y1 - b.y0) / cell).floor() as usize;
    if nx == 0 || ny == 0 {
        return;
    }
    for layer in 0..LAYERS as u8 {
        let fill = [0.35, 0.3, 0.3][layer as usize] * rng.random_range(0.6..1.2);
        let mut used = vec![false; nx * ny];
        for j in 0..ny {
            for i in 0..nx {
                if used[j * nx + i] || rng.random::<f64>() > fill {
                    continue;
                }
                let (ox, oy) = (b.x0 + i as f64 * cell, b.y0 + j as f64 * cell);
                if rng.random::<f64>() < 0.15 {
                    // A wire over several cells.
                    let horizontal = rng.random::<bool>();
                    let len = rng.random_range(2..7usize);
                    let width = snap(rng.random_range(0.25..0.5) * cell, 0.5).max(4.0);
                    let off = snap(rng.random_range(0.1..0.4) * cell, 0.5);
                    let mut k = 0;
                    while k < len {
                        let (ci, cj) = if horizontal { (i + k, j) } else { (i, j + k) };
                        if ci >= nx || cj >= ny || used[cj * nx + ci] {
                            break;
                        }
                        used[cj * nx + ci] = true;
                        k += 1;
                    }
                    let span = k as f64 * cell - off;
                    if horizontal {
                        out.push(Rect::new(ox + off, oy + off, ox + span, oy + off + width, layer));
                    } else {
                        out.push(Rect::new(ox + off, oy + off, ox + off + width, oy + span, layer));
                    }
                } else {
                    used[j * nx + i] = true;
                    let w = snap(rng.random_range(0.3..0.85) * cell, 0.5).max(4.0);
                    let h = snap(rng.random_range(0.3..0.85) * cell, 0.5).max(4.0);
                    let x = ox + snap(rng.random_range(0.0..(cell - w).max(0.01)), 0.5);
                    let y = oy + snap(rng.random_range(0.0..(cell - h).max(0.01)), 0.5);
                    out.push(Rect::new(x, y, x + w, y + h, layer));
                }
            }
        }
    }
}

/// Long parallel lines on the top layer, broken into segments, with a few crossing vias.
fn routing(b: &BBox, rng: &mut ChaCha8Rng, out: &mut Vec<Rect>) {
    let horizontal = rng.random::<bool>();
    let pitch = snap(rng.random_range(9.0..18.0), 0.5);
    let width = snap(pitch * rng.random_range(0.4..0.6), 0.5);
    let (along0, along1, across0, across1) =
        if horizontal { (b.x0, b.x1, b.y0, b.y1) } else { (b.y0, b.y1, b.x0, b.x1) };
    let mut t = across0;
    while t + width <= across1 {
        let mut s = along0 + snap(rng.random_range(0.0..60.0), 0.5);
        while s < along1 - 10.0 {
            let len = snap(rng.random_range(40.0..300.0), 0.5);
            let e = (s + len).min(along1);
            let r = if horizontal { Rect::new(s, t, e, t + width, 2) } else { Rect::new(t, s, t + width, e, 2) };
            out.push(r);
            if rng.random::<f64>() < 0.3 {
                // A via under the line.
                let v = snap(rng.random_range(s..e.max(s + 1.0)), 0.5);
                let r = if horizontal {
                    Rect::new(v, t - 1.0, v + width + 2.0, t + width + 1.0, 0)
                } else {
                    Rect::new(t - 1.0, v, t + width + 1.0, v + width + 2.0, 0)
                };
                out.push(r);
            }
            s = e + snap(rng.random_range(pitch..3.0 * pitch), 0.5);
        }
        t += pitch;
    }
}

/// Rows of bond pads with passivation openings, some with a trace leaving them.
fn pads(b: &BBox, rng: &mut ChaCha8Rng, out: &mut Vec<Rect>) {
    let size = snap(rng.random_range(28.0..56.0), 1.0);
    let pitch = size + snap(rng.random_range(10.0..30.0), 1.0);
    let opening = size * rng.random_range(0.55..0.8);
    let horizontal = (b.x1 - b.x0) >= (b.y1 - b.y0);
    let rows = if rng.random::<f64>() < 0.5 { 1 } else { 2 };
    for row in 0..rows {
        let mut s = if horizontal { b.x0 } else { b.y0 } + snap(rng.random_range(0.0..pitch), 1.0);
        let end = if horizontal { b.x1 } else { b.y1 };
        let t = if horizontal { b.y0 } else { b.x0 } + 10.0 + row as f64 * (pitch + 8.0);
        while s + size <= end {
            let (x, y) = if horizontal { (s, t) } else { (t, s) };
            if x + size <= b.x1 && y + size <= b.y1 {
                out.push(Rect::new(x, y, x + size, y + size, 2));
                let m = (size - opening) / 2.0;
                out.push(Rect::new(x + m, y + m, x + size - m, y + size - m, 0));
                if rng.random::<f64>() < 0.4 {
                    let w = snap(rng.random_range(3.0..6.0), 0.5);
                    let l = rng.random_range(20.0..80.0);
                    let off = snap(rng.random_range(0.2..0.7) * size, 0.5);
                    let r = if horizontal {
                        Rect::new(x + off, y + size, x + off + w, (y + size + l).min(b.y1), 1)
                    } else {
                        Rect::new(x + size, y + off, (x + size + l).min(b.x1), y + off + w, 1)
                    };
                    if r.x1 > r.x0 && r.y1 > r.y0 {
                        out.push(r);
                    }
                }
            }
            s += pitch;
        }
    }
}

/// Alignment marks (crosses, L marks, box-in-box) and labels of blocky glyphs.
fn marks(b: &BBox, rng: &mut ChaCha8Rng, out: &mut Vec<Rect>) {
    let area = (b.x1 - b.x0) * (b.y1 - b.y0);
    let n = (area / 9000.0).ceil() as usize;
    for _ in 0..n {
        let cx = rng.random_range(b.x0 + 40.0..(b.x1 - 40.0).max(b.x0 + 41.0));
        let cy = rng.random_range(b.y0 + 40.0..(b.y1 - 40.0).max(b.y0 + 41.0));
        match rng.random_range(0..4) {
            0 => push_cross(out, cx, cy, rng.random_range(15.0..35.0), rng.random_range(4.0..8.0), 2),
            1 => {
                let (l, w) = (rng.random_range(20.0..36.0), rng.random_range(4.0..8.0));
                out.push(Rect::new(cx, cy, cx + l, cy + w, 1));
                out.push(Rect::new(cx, cy + w, cx + w, cy + l, 1));
            }
            2 => {
                let h = rng.random_range(14.0..26.0);
                out.push(Rect::new(cx - h, cy - h, cx + h, cy + h, 0));
                let g = h * rng.random_range(0.3..0.6);
                out.push(Rect::new(cx - g, cy - g, cx + g, cy + g, 2));
            }
            _ => {
                // A label: a row of 5x7 glyphs with random dots.
                let dot = snap(rng.random_range(3.0..4.5), 0.5);
                let chars = rng.random_range(3..8);
                for c in 0..chars {
                    let gx = cx - 30.0 + c as f64 * 6.0 * dot;
                    let bits: u64 = rng.random();
                    for k in 0..35 {
                        if bits >> k & 1 == 1 {
                            let (i, j) = ((k % 5) as f64, (k / 5) as f64);
                            let x = gx + i * dot;
                            let y = cy + j * dot;
                            if x >= b.x0 && x + dot <= b.x1 {
                                out.push(Rect::new(x, y, x + dot, y + dot, 1));
                            }
                        }
                    }
                }
            }
        }
    }
    merge_touching_glyph_dots(out);
}

/// Glyph dots that touch along a whole side merge into one rectangle per row run, so labels have
/// the corners of their strokes, not of every dot.
fn merge_touching_glyph_dots(out: &mut Vec<Rect>) {
    let mut merged: Vec<Rect> = Vec::with_capacity(out.len());
    for r in out.drain(..) {
        if let Some(last) = merged.last_mut() {
            if last.layer == r.layer
                && (last.y0 - r.y0).abs() < 1e-9
                && (last.y1 - r.y1).abs() < 1e-9
                && (last.x1 - r.x0).abs() < 1e-9
            {
                last.x1 = r.x1;
                continue;
            }
        }
        merged.push(r);
    }
    *out = merged;
}

/// A purely periodic array: one random motif per cell, tiled exactly.
fn array(b: &BBox, rng: &mut ChaCha8Rng, out: &mut Vec<Rect>) {
    let px = snap(rng.random_range(12.0..28.0), 0.5);
    let py = snap(rng.random_range(12.0..28.0), 0.5);
    let mut motif = Vec::new();
    for _ in 0..rng.random_range(2..5) {
        let w = snap(rng.random_range(0.25..0.6) * px, 0.5).max(4.0);
        let h = snap(rng.random_range(0.25..0.6) * py, 0.5).max(4.0);
        let x = snap(rng.random_range(0.0..(px - w).max(0.01)), 0.5);
        let y = snap(rng.random_range(0.0..(py - h).max(0.01)), 0.5);
        motif.push(Rect::new(x, y, x + w, y + h, rng.random_range(0..LAYERS as u8)));
    }
    let nx = ((b.x1 - b.x0) / px).floor() as usize;
    let ny = ((b.y1 - b.y0) / py).floor() as usize;
    for j in 0..ny {
        for i in 0..nx {
            let (ox, oy) = (b.x0 + i as f64 * px, b.y0 + j as f64 * py);
            out.extend(motif.iter().map(|m| Rect::new(m.x0 + ox, m.y0 + oy, m.x1 + ox, m.y1 + oy, m.layer)));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_rects_and_crop_consistency() {
        let l = Layout::new(7, LayoutConfig::default());
        let big = BBox { x0: 0.0, y0: 0.0, x1: 2048.0, y1: 2048.0 };
        let small = BBox { x0: 700.0, y0: 900.0, x1: 1300.0, y1: 1200.0 };
        let a = l.rects_in(&big);
        let b = Layout::new(7, LayoutConfig::default()).rects_in(&big);
        assert_eq!(a, b);
        let from_big: Vec<_> = a.iter().filter(|r| r.intersects(&small)).copied().collect();
        assert_eq!(from_big, l.rects_in(&small));
        assert!(a.len() > 1000, "a 2048 px square should hold many rectangles, got {}", a.len());
    }

    #[test]
    fn every_class_appears_and_scribe_is_in_lanes() {
        let l = Layout::new(3, LayoutConfig::default());
        let mut seen = std::collections::HashSet::new();
        for j in 0..64 {
            for i in 0..64 {
                seen.insert(l.class_at(i as f64 * 64.0 + 40.0, j as f64 * 64.0 + 5.0));
            }
        }
        for c in ContentClass::ALL {
            assert!(seen.contains(&c), "class {c:?} never seen");
        }
        assert_eq!(l.class_at(1000.0, 10.0), ContentClass::Scribe);
    }
}

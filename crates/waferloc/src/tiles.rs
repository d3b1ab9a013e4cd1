//! Maps from tiles: a manifest of tile images with their stage positions (BRIEF §4), registered
//! to each other where they overlap, their features merged into one map.
//!
//! Stage positions are good to a few px only. Every pair of tiles whose rectangles overlap by at
//! least [`TileConfig::min_overlap_px`] both ways is registered by the zero-mean normalised
//! cross-correlation of the overlap over integer shifts within ±[`TileConfig::max_stage_error_px`],
//! refined to sub-pixel by a parabola through the peak. The per-pair shifts are then reconciled
//! into one correction per tile by least squares (gently anchored to the stage positions, so
//! a scan's corrections average to zero), and the residuals of the pairs are reported.
//!
//! Overlaps hold the same corners twice; each point of the map belongs to the tile in which it
//! lies deepest (farthest from that tile's edges), and a tile keeps only the corners it owns.
//! Gaps between tiles are allowed (a sparse scan): nothing is found there, and the report says
//! how much of the map the tiles cover. Once placed, each tile is read again to lay its edges
//! into the map's edge raster at its place, to the nearest pixel.
//!
//! Invariants: tiles are read one at a time, twice each (corners and registration, then
//! edges); a tile that cannot be read, a pixel size that disagrees with the manifest's, and an
//! overlap whose textured content does not correlate are errors naming the tiles.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use waferloc_features::{detect_corners_tiled, Corner, EdgeRaster, GrayImage};

use crate::image_io::{read_image, ImageError};
use crate::map::{MapConfig, WaferMap};
use crate::Error;

/// A tile manifest (BRIEF §4): `{"pixel_size_um": F, "tiles": [{"file": "...", "x": .., "y": ..}, ...]}`,
/// each tile's top-left pixel centre in map px, paths relative to the manifest.
///
/// ```
/// let m = waferloc::TileManifest::parse(r#"{"pixel_size_um": 0.5,
///     "tiles": [{"file": "a.png", "x": 0, "y": 0}, {"file": "b.png", "x": 230.5, "y": 1}]}"#).unwrap();
/// assert_eq!(m.tiles.len(), 2);
/// assert!(waferloc::TileManifest::parse(r#"{"pixel_size_um": 0.5, "tiles": []}"#).is_err());
/// ```
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TileManifest {
    /// Size of a map pixel on the wafer, µm.
    pub pixel_size_um: f64,
    /// The tiles.
    pub tiles: Vec<TileEntry>,
}

/// One tile of a manifest.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TileEntry {
    /// The image, relative to the manifest.
    pub file: PathBuf,
    /// The map x of the tile's top-left pixel centre (stage position), px.
    pub x: f64,
    /// The map y of the tile's top-left pixel centre, px.
    pub y: f64,
    /// The tile's own pixel size, µm, when the scan records one: it must equal the manifest's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pixel_size_um: Option<f64>,
}

/// What can go wrong with a tile manifest or its tiles.
#[derive(Debug, thiserror::Error)]
pub enum TileError {
    /// The manifest could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The manifest.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The manifest is not valid JSON of the expected shape.
    #[error("tile manifest: {0}")]
    Syntax(String),
    /// The manifest's values are unusable.
    #[error("tile manifest: {0}")]
    Invalid(String),
    /// A tile could not be read.
    #[error("tile {index}: {source}")]
    Image {
        /// The tile's index in the manifest.
        index: usize,
        /// The cause.
        source: ImageError,
    },
    /// A tile's pixel size differs from the manifest's.
    #[error("tile {index} ({file}): pixel size {tile} µm, the manifest says {manifest} µm")]
    PixelSize {
        /// The tile's index.
        index: usize,
        /// Its file.
        file: PathBuf,
        /// Its pixel size.
        tile: f64,
        /// The manifest's.
        manifest: f64,
    },
    /// Two tiles the manifest places overlapping do not show the same content there.
    #[error(
        "tiles {a} and {b} do not overlap where the manifest says: their overlap correlates at best {ncc:.2} \
         (shift {shift:?} px, searched ±{search} px); check the stage positions or raise the search range"
    )]
    NoOverlap {
        /// The first tile's index.
        a: usize,
        /// The second tile's index.
        b: usize,
        /// The best correlation found.
        ncc: f64,
        /// Where, px.
        shift: [f64; 2],
        /// The search range, px.
        search: f64,
    },
}

impl TileManifest {
    /// Parses and checks a manifest: at least one tile, finite positions, a positive pixel size.
    pub fn parse(json: &str) -> Result<Self, TileError> {
        let m: TileManifest = serde_json::from_str(json)
            .map_err(|e| TileError::Syntax(format!("not valid JSON of the manifest's shape: {e}")))?;
        m.validate()?;
        Ok(m)
    }

    /// Reads and checks a manifest file.
    pub fn read(path: &Path) -> Result<Self, TileError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| TileError::Io { path: path.to_path_buf(), source })?;
        Self::parse(&text)
    }

    fn validate(&self) -> Result<(), TileError> {
        if !(self.pixel_size_um.is_finite() && self.pixel_size_um > 0.0) {
            return Err(TileError::Invalid(format!("pixel_size_um must be positive, got {}", self.pixel_size_um)));
        }
        if self.tiles.is_empty() {
            return Err(TileError::Invalid("no tiles".into()));
        }
        for (index, t) in self.tiles.iter().enumerate() {
            if !(t.x.is_finite() && t.y.is_finite()) || t.x < -1e7 || t.y < -1e7 || t.x > 1e7 || t.y > 1e7 {
                return Err(TileError::Invalid(format!("tile {index}: position ({}, {}) out of range", t.x, t.y)));
            }
            if let Some(p) = t.pixel_size_um {
                if (p - self.pixel_size_um).abs() > 1e-9 * self.pixel_size_um || p.is_nan() {
                    return Err(TileError::PixelSize {
                        index,
                        file: t.file.clone(),
                        tile: p,
                        manifest: self.pixel_size_um,
                    });
                }
            }
        }
        Ok(())
    }
}

/// How tiles are registered.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TileConfig {
    /// How far a stage position may be off, px; the registration searches this far. Default 8.
    pub max_stage_error_px: u32,
    /// Tiles overlapping less than this both ways are not registered to each other, px. Default 16.
    pub min_overlap_px: u32,
    /// An overlap whose content has a standard deviation below this fraction of the tiles'
    /// full range is blank and tells nothing; it is skipped. Default 0.02.
    pub min_texture: f64,
    /// A textured overlap that correlates below this at its best shift is an error. Default 0.5.
    pub min_ncc: f64,
}

impl Default for TileConfig {
    fn default() -> Self {
        Self { max_stage_error_px: 8, min_overlap_px: 16, min_texture: 0.02, min_ncc: 0.5 }
    }
}

/// A tile as placed in the map: registered position and size.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlacedTile {
    /// The image (as the manifest names it, joined to the manifest's folder).
    #[serde(with = "path_bytes")]
    pub file: PathBuf,
    /// Registered map x of the top-left pixel centre, px.
    pub x: f64,
    /// Registered map y, px.
    pub y: f64,
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
}

/// Where a map's pixels come from, kept in the map file so that pictures of answers can show
/// the map without holding its pixels in memory.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum MapSource {
    /// One stitched image.
    Image {
        /// The image file.
        #[serde(with = "path_bytes")]
        path: PathBuf,
    },
    /// Tiles at their registered positions.
    Tiles {
        /// The tiles.
        tiles: Vec<PlacedTile>,
    },
}

/// Reads rectangles of a map's pixels from its [`MapSource`], each image read at most once.
pub struct MapPixels {
    source: MapSource,
    /// Decoded images, by tile index (one entry, 0, for a single image).
    cache: std::collections::HashMap<usize, GrayImage>,
}

impl MapPixels {
    /// A reader of `source`'s pixels; nothing is read until asked for.
    pub fn new(source: MapSource) -> Self {
        Self { source, cache: std::collections::HashMap::new() }
    }

    /// The map's pixels in `[x0, x0 + w) × [y0, y0 + h)`, map px; 0 where nothing covers the map.
    pub fn crop(&mut self, x0: i64, y0: i64, w: u32, h: u32) -> Result<GrayImage, ImageError> {
        let mut px = vec![0.0f32; w as usize * h as usize];
        match &self.source {
            MapSource::Image { path } => {
                if let std::collections::hash_map::Entry::Vacant(e) = self.cache.entry(0) {
                    e.insert(read_image(path)?);
                }
                let img = &self.cache[&0];
                paint(&mut px, (x0, y0, w, h), img, (0.0, 0.0), |_, _| true);
            }
            MapSource::Tiles { tiles } => {
                let want = Rect::of(x0 as f64, y0 as f64, w, h);
                let rects: Vec<Rect> = tiles.iter().map(|t| Rect::of(t.x, t.y, t.width, t.height)).collect();
                let hits: Vec<usize> = (0..tiles.len()).filter(|&i| rects[i].overlap(&want).is_some()).collect();
                if self.cache.len() > 64 {
                    self.cache.clear();
                }
                for &i in &hits {
                    if let std::collections::hash_map::Entry::Vacant(e) = self.cache.entry(i) {
                        e.insert(read_image(&tiles[i].file)?);
                    }
                    let owner = |x: f64, y: f64| owns(&rects, i, &hits, [x, y]);
                    paint(&mut px, (x0, y0, w, h), &self.cache[&i], (tiles[i].x, tiles[i].y), owner);
                }
            }
        }
        GrayImage::new(w, h, px).map_err(|e| ImageError::Decode { origin: "map".into(), message: e.to_string() })
    }
}

/// Copies into `out` (the map rectangle `(x0, y0, w, h)`) the pixels of `img` placed at `at`,
/// nearest pixel, where `keep(x, y)` says this image owns the map point.
fn paint(
    out: &mut [f32],
    (x0, y0, w, h): (i64, i64, u32, u32),
    img: &GrayImage,
    at: (f64, f64),
    keep: impl Fn(f64, f64) -> bool,
) {
    let (iw, ih) = (img.width() as i64, img.height() as i64);
    for y in 0..h as i64 {
        let my = (y0 + y) as f64;
        let sy = (my - at.1).round() as i64;
        if sy < 0 || sy >= ih {
            continue;
        }
        for x in 0..w as i64 {
            let mx = (x0 + x) as f64;
            let sx = (mx - at.0).round() as i64;
            if sx >= 0 && sx < iw && keep(mx, my) {
                out[(y * w as i64 + x) as usize] = img.get(sx as u32, sy as u32);
            }
        }
    }
}

/// What the tile registration found.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TileReport {
    /// The tiles, at their registered positions.
    pub tiles: Vec<PlacedTile>,
    /// Correction of each tile's stage position, px (registered − stage).
    pub corrections: Vec<[f64; 2]>,
    /// Pairs of overlapping tiles registered to each other.
    pub registered_pairs: usize,
    /// Overlapping pairs skipped because the overlap is blank.
    pub blank_pairs: usize,
    /// Residual of each registered pair after the reconciliation, px: `(a, b, residual)`.
    pub residuals: Vec<(usize, usize, f64)>,
    /// Corners dropped because another tile owns their place (duplicates of the overlaps).
    pub duplicates_dropped: usize,
    /// Map area the tiles cover, px².
    pub covered_px2: f64,
    /// Map area, px² (the tiles' bounding box from the map origin).
    pub map_px2: f64,
}

impl TileReport {
    /// The median and largest pair residual, px (0 when no pair was registered).
    pub fn residual_summary(&self) -> (f64, f64) {
        let mut r: Vec<f64> = self.residuals.iter().map(|t| t.2).collect();
        r.sort_by(f64::total_cmp);
        if r.is_empty() {
            return (0.0, 0.0);
        }
        (r[r.len() / 2], r[r.len() - 1])
    }
}

/// Paths as strings in human-readable formats (JSON), and as a sequence of bytes in binary ones
/// (the map file): bincode allocates a string's whole claimed length before reading it, so a
/// hostile length in a map file would be a giant allocation; a sequence grows only as its
/// elements decode.
mod path_bytes {
    use std::path::{Path, PathBuf};

    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(path: &Path, s: S) -> Result<S::Ok, S::Error> {
        if s.is_human_readable() {
            s.serialize_str(&path.to_string_lossy())
        } else {
            s.collect_seq(path.to_string_lossy().as_bytes())
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<PathBuf, D::Error> {
        if d.is_human_readable() {
            Ok(PathBuf::from(String::deserialize(d)?))
        } else {
            let bytes = Vec::<u8>::deserialize(d)?;
            String::from_utf8(bytes).map(PathBuf::from).map_err(serde::de::Error::custom)
        }
    }
}

/// One overlap measurement: tile b's correction minus tile a's, px.
struct PairShift {
    a: usize,
    b: usize,
    shift: [f64; 2],
}

/// An axis-aligned rectangle in map px, half-open, of a tile's pixel centres `[x0, x1) × [y0, y1)`.
#[derive(Clone, Copy)]
struct Rect {
    x0: f64,
    y0: f64,
    x1: f64,
    y1: f64,
}

impl Rect {
    fn of(x: f64, y: f64, w: u32, h: u32) -> Self {
        Self { x0: x, y0: y, x1: x + w as f64, y1: y + h as f64 }
    }

    fn overlap(&self, o: &Rect) -> Option<Rect> {
        let r = Rect { x0: self.x0.max(o.x0), y0: self.y0.max(o.y0), x1: self.x1.min(o.x1), y1: self.y1.min(o.y1) };
        (r.x1 > r.x0 && r.y1 > r.y0).then_some(r)
    }

    /// Distance from `p` to the nearest edge, positive inside.
    fn depth(&self, p: [f64; 2]) -> f64 {
        (p[0] - self.x0).min(self.x1 - 1.0 - p[0]).min(p[1] - self.y0).min(self.y1 - 1.0 - p[1])
    }
}

impl WaferMap {
    /// Builds the map of a tile manifest whose tile paths are relative to `base_dir`. `progress`
    /// is called with `(tiles read, tiles)` as the build goes.
    pub fn from_tiles(
        manifest: &TileManifest,
        base_dir: &Path,
        config: &MapConfig,
        tile_config: &TileConfig,
        progress: &mut dyn FnMut(usize, usize),
    ) -> Result<(WaferMap, TileReport), Error> {
        manifest.validate()?;
        config.validate()?;
        let n = manifest.tiles.len();
        let files: Vec<PathBuf> = manifest.tiles.iter().map(|t| base_dir.join(&t.file)).collect();
        // Sizes first (headers only), so that each tile is read once, knowing its overlaps.
        let mut sizes = Vec::with_capacity(n);
        for (index, f) in files.iter().enumerate() {
            let dims = image::image_dimensions(f).map_err(|e| TileError::Image {
                index,
                source: match e {
                    image::ImageError::IoError(source) => ImageError::Io { path: f.clone(), source },
                    other => ImageError::Decode { origin: f.display().to_string(), message: other.to_string() },
                },
            })?;
            if dims.0 == 0 || dims.1 == 0 {
                return Err(
                    TileError::Image { index, source: ImageError::Empty { origin: f.display().to_string() } }.into()
                );
            }
            sizes.push(dims);
        }
        let stage: Vec<Rect> = manifest.tiles.iter().zip(&sizes).map(|(t, &(w, h))| Rect::of(t.x, t.y, w, h)).collect();
        let neighbours = overlapping_pairs(&stage);
        let search = tile_config.max_stage_error_px as f64;
        let min_overlap = tile_config.min_overlap_px as f64;
        // The pairs to register, with the window (map px, at stage positions) each will compare.
        let pairs: Vec<(usize, usize, Rect)> = neighbours
            .iter()
            .filter_map(|&(a, b)| {
                let o = stage[a].overlap(&stage[b])?;
                let inner = Rect { x0: o.x0 + search, y0: o.y0 + search, x1: o.x1 - search, y1: o.y1 - search };
                (o.x1 - o.x0 >= min_overlap
                    && o.y1 - o.y0 >= min_overlap
                    && inner.x1 - inner.x0 >= 4.0
                    && inner.y1 - inner.y0 >= 4.0)
                    .then_some((a, b, limit_window(inner, 160.0)))
            })
            .collect();
        // Read each tile once: its corners, and the pieces of it the registration compares.
        let mut corners: Vec<Vec<Corner>> = Vec::with_capacity(n);
        let mut pieces: Vec<[Option<Piece>; 2]> = (0..pairs.len()).map(|_| [None, None]).collect();
        let mut range = (f32::INFINITY, f32::NEG_INFINITY);
        for (index, f) in files.iter().enumerate() {
            let img = read_image(f).map_err(|source| TileError::Image { index, source })?;
            for &v in img.pixels() {
                range = (range.0.min(v), range.1.max(v));
            }
            let (w, h) = (img.width(), img.height());
            let found = detect_corners_tiled(w, h, config.tile_px.max(64), &config.detector, |x0, y0, tw, th| {
                Ok(img.crop(x0 as i64, y0 as i64, tw, th))
            })?;
            corners.push(found);
            for (k, &(a, b, win)) in pairs.iter().enumerate() {
                if a == index {
                    // Tile a's piece: the window itself.
                    pieces[k][0] = Some(Piece::cut(&img, &stage[a], &win, 0.0));
                } else if b == index {
                    // Tile b's piece: the window grown by the search range.
                    pieces[k][1] = Some(Piece::cut(&img, &stage[b], &win, search));
                }
            }
            progress(index + 1, n);
        }
        let full_range = (range.1 - range.0).max(f32::EPSILON) as f64;
        let mut shifts = Vec::new();
        let mut blank_pairs = 0;
        for (k, &(a, b, _)) in pairs.iter().enumerate() {
            let [Some(pa), Some(pb)] = &pieces[k] else { continue };
            match register(pa, pb, search as i64, tile_config.min_texture * full_range) {
                Registration::Blank => blank_pairs += 1,
                Registration::Shift { shift, ncc } => {
                    let at_edge = shift[0].abs() >= search - 0.5 || shift[1].abs() >= search - 0.5;
                    if ncc < tile_config.min_ncc || at_edge {
                        return Err(TileError::NoOverlap { a, b, ncc, shift, search }.into());
                    }
                    // Content at window point p of a sits at p + shift in b's stage frame: b's true
                    // position is its stage position minus the shift, relative to a's (and
                    // plus what the cuts' rounding to whole px moved).
                    let e = [pa.rounding[0] - pb.rounding[0], pa.rounding[1] - pb.rounding[1]];
                    shifts.push(PairShift { a, b, shift: [e[0] - shift[0], e[1] - shift[1]] });
                }
            }
        }
        drop(pieces);
        let corrections = reconcile(n, &shifts);
        let residuals: Vec<(usize, usize, f64)> = shifts
            .iter()
            .map(|s| {
                let (ca, cb) = (corrections[s.a], corrections[s.b]);
                let r = [cb[0] - ca[0] - s.shift[0], cb[1] - ca[1] - s.shift[1]];
                (s.a, s.b, r[0].hypot(r[1]))
            })
            .collect();
        let placed: Vec<Rect> = stage
            .iter()
            .zip(&corrections)
            .map(|(r, c)| Rect { x0: r.x0 + c[0], y0: r.y0 + c[1], x1: r.x1 + c[0], y1: r.y1 + c[1] })
            .collect();
        let width = placed.iter().map(|r| r.x1).fold(0.0, f64::max).ceil().max(1.0);
        let height = placed.iter().map(|r| r.y1).fold(0.0, f64::max).ceil().max(1.0);
        // Merge: every corner in map px, kept by the tile that owns its place.
        let mut features = Vec::new();
        let mut duplicates_dropped = 0;
        let mut near: Vec<Vec<usize>> = vec![Vec::new(); n];
        for &(a, b) in &neighbours {
            near[a].push(b);
            near[b].push(a);
        }
        for (i, tile_corners) in corners.into_iter().enumerate() {
            let r = placed[i];
            for c in tile_corners {
                let p = [c.x as f64 + r.x0, c.y as f64 + r.y0];
                if !owns(&placed, i, &near[i], p) {
                    duplicates_dropped += 1;
                } else if p[0] >= 0.0 && p[1] >= 0.0 && p[0] < width - 0.5 && p[1] < height - 0.5 {
                    features.push(Corner { x: p[0] as f32, y: p[1] as f32, ..c });
                }
            }
        }
        let covered_px2 = covered_area(&placed, width, height);
        let tiles: Vec<PlacedTile> = placed
            .iter()
            .zip(&files)
            .zip(&sizes)
            .map(|((r, f), &(w, h))| PlacedTile { file: f.clone(), x: r.x0, y: r.y0, width: w, height: h })
            .collect();
        // The edge raster: each tile read again, now that its place is known, and laid there: its
        // direction bits to the nearest pixel (within the raster's tolerance of a pixel and a
        // 2-px cell), its line cells' points to the fraction of a pixel.
        let mut edges = EdgeRaster::new(width as u32, height as u32);
        for (index, (f, r)) in files.iter().zip(&placed).enumerate() {
            let img = read_image(f).map_err(|source| TileError::Image { index, source })?;
            edges.add_tile([r.x0, r.y0], &img, &config.edges)?;
        }
        let map = WaferMap::from_features(width as u32, height as u32, manifest.pixel_size_um, config, features)?
            .with_edges(edges)
            .with_source(MapSource::Tiles { tiles: tiles.clone() });
        let report = TileReport {
            tiles,
            corrections,
            registered_pairs: shifts.len(),
            blank_pairs,
            residuals,
            duplicates_dropped,
            covered_px2,
            map_px2: width * height,
        };
        Ok((map, report))
    }
}

/// True when tile `i` owns map point `p` among the tiles `others` (which may include `i`): the
/// point lies deepest in it, farthest from its edges, ties going to the lower index. Corners of
/// overlaps are kept, and pixels of pictures drawn, by their owner only.
fn owns(rects: &[Rect], i: usize, others: &[usize], p: [f64; 2]) -> bool {
    let own = rects[i].depth(p);
    !others.iter().any(|&j| {
        let d = rects[j].depth(p);
        j != i && (d > own || (d == own && j < i))
    })
}

/// Pairs `(a, b)`, `a < b`, of rectangles that overlap, found through a grid of buckets.
fn overlapping_pairs(rects: &[Rect]) -> Vec<(usize, usize)> {
    let typical = rects.iter().map(|r| (r.x1 - r.x0).max(r.y1 - r.y0)).fold(1.0, f64::max);
    let cell = typical.max(16.0);
    let key = |x: f64| (x / cell).floor() as i64;
    let mut buckets: std::collections::HashMap<(i64, i64), Vec<usize>> = std::collections::HashMap::new();
    for (i, r) in rects.iter().enumerate() {
        for gy in key(r.y0)..=key(r.y1) {
            for gx in key(r.x0)..=key(r.x1) {
                buckets.entry((gx, gy)).or_default().push(i);
            }
        }
    }
    let mut pairs: Vec<(usize, usize)> = Vec::new();
    for members in buckets.values() {
        for (k, &a) in members.iter().enumerate() {
            for &b in &members[k + 1..] {
                let (a, b) = (a.min(b), a.max(b));
                if rects[a].overlap(&rects[b]).is_some() {
                    pairs.push((a, b));
                }
            }
        }
    }
    pairs.sort_unstable();
    pairs.dedup();
    pairs
}

/// The central part of `r`, at most `side` px each way.
fn limit_window(r: Rect, side: f64) -> Rect {
    let (cx, cy) = ((r.x0 + r.x1) / 2.0, (r.y0 + r.y1) / 2.0);
    let (hw, hh) = (((r.x1 - r.x0) / 2.0).min(side / 2.0), ((r.y1 - r.y0) / 2.0).min(side / 2.0));
    Rect { x0: (cx - hw).floor(), y0: (cy - hh).floor(), x1: (cx + hw).floor(), y1: (cy + hh).floor() }
}

/// A piece of a tile cut for registration: the window (grown by `margin`) in the tile's own px.
struct Piece {
    image: GrayImage,
    margin: i64,
    /// Where the cut starts minus where it should (fractional stage positions), tile px.
    rounding: [f64; 2],
}

impl Piece {
    fn cut(img: &GrayImage, at: &Rect, window: &Rect, margin: f64) -> Self {
        let exact = [window.x0 - margin - at.x0, window.y0 - margin - at.y0];
        let (x0, y0) = (exact[0].round() as i64, exact[1].round() as i64);
        let rounding = [x0 as f64 - exact[0], y0 as f64 - exact[1]];
        let w = (window.x1 - window.x0 + 2.0 * margin).round().max(1.0) as u32;
        let h = (window.y1 - window.y0 + 2.0 * margin).round().max(1.0) as u32;
        // The window lies inside both tiles at their stage positions, so the edge repeat never
        // bites but for the sub-pixel part of a fractional stage position.
        let image = img.crop(x0, y0, w, h);
        Self { image, margin: margin as i64, rounding }
    }
}

enum Registration {
    Blank,
    Shift { shift: [f64; 2], ncc: f64 },
}

/// The shift of `b`'s content relative to `a`'s that maximises their zero-mean normalised
/// cross-correlation, searched over integers within ±`search` and refined by parabolas.
fn register(a: &Piece, b: &Piece, search: i64, min_sigma: f64) -> Registration {
    let (w, h) = (a.image.width() as i64, a.image.height() as i64);
    let n = (w * h) as f64;
    if n == 0.0 || b.image.width() as i64 != w + 2 * b.margin || b.image.height() as i64 != h + 2 * b.margin {
        return Registration::Blank;
    }
    let pa = a.image.pixels();
    let mean_a = pa.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var_a = pa.iter().map(|&v| (v as f64 - mean_a).powi(2)).sum::<f64>() / n;
    if var_a.sqrt() < min_sigma {
        return Registration::Blank;
    }
    let side = 2 * search + 1;
    let mut scores = vec![f64::NEG_INFINITY; (side * side) as usize];
    let bw = b.image.width() as i64;
    let pb = b.image.pixels();
    for dy in -search..=search {
        for dx in -search..=search {
            let (mut s, mut s2, mut sab) = (0.0f64, 0.0f64, 0.0f64);
            for y in 0..h {
                let row_b = ((y + b.margin + dy) * bw + b.margin + dx) as usize;
                let row_a = (y * w) as usize;
                for x in 0..w as usize {
                    let vb = pb[row_b + x] as f64;
                    s += vb;
                    s2 += vb * vb;
                    sab += (pa[row_a + x] as f64 - mean_a) * vb;
                }
            }
            let var_b = (s2 - s * s / n) / n;
            let score = if var_b > 0.0 { sab / n / (var_a * var_b).sqrt() } else { 0.0 };
            scores[((dy + search) * side + dx + search) as usize] = score;
        }
    }
    let (best, &ncc) = scores.iter().enumerate().max_by(|x, y| x.1.total_cmp(y.1)).unwrap_or((0, &0.0));
    let (bx, by) = ((best as i64 % side), (best as i64 / side));
    let at = |x: i64, y: i64| scores[(y * side + x) as usize];
    let refine = |lo: f64, mid: f64, hi: f64| {
        let d = lo - 2.0 * mid + hi;
        if d < 0.0 {
            (0.5 * (lo - hi) / d).clamp(-0.5, 0.5)
        } else {
            0.0
        }
    };
    let fx = if bx > 0 && bx < side - 1 { refine(at(bx - 1, by), ncc, at(bx + 1, by)) } else { 0.0 };
    let fy = if by > 0 && by < side - 1 { refine(at(bx, by - 1), ncc, at(bx, by + 1)) } else { 0.0 };
    Registration::Shift { shift: [(bx - search) as f64 + fx, (by - search) as f64 + fy], ncc }
}

/// One correction per tile from the pair shifts (`c[b] − c[a] ≈ shift`), by least squares with
/// a small pull of every correction towards zero (which fixes the free translation and keeps
/// unregistered tiles at their stage positions); conjugate gradients, each axis apart.
fn reconcile(n: usize, pairs: &[PairShift]) -> Vec<[f64; 2]> {
    const PULL: f64 = 1e-3;
    let mut out = vec![[0.0; 2]; n];
    for axis in 0..2 {
        let apply = |x: &[f64], y: &mut [f64]| {
            for (yi, xi) in y.iter_mut().zip(x) {
                *yi = PULL * xi;
            }
            for p in pairs {
                let d = x[p.b] - x[p.a];
                y[p.b] += d;
                y[p.a] -= d;
            }
        };
        let mut rhs = vec![0.0; n];
        for p in pairs {
            rhs[p.b] += p.shift[axis];
            rhs[p.a] -= p.shift[axis];
        }
        let mut x = vec![0.0; n];
        let mut r = rhs.clone();
        let mut d = r.clone();
        let mut q = vec![0.0; n];
        let mut rr: f64 = r.iter().map(|v| v * v).sum();
        for _ in 0..(4 * n).max(50) {
            if rr <= 1e-20 {
                break;
            }
            apply(&d, &mut q);
            let dq: f64 = d.iter().zip(&q).map(|(a, b)| a * b).sum();
            if dq <= 0.0 {
                break;
            }
            let alpha = rr / dq;
            for i in 0..n {
                x[i] += alpha * d[i];
                r[i] -= alpha * q[i];
            }
            let rr_new: f64 = r.iter().map(|v| v * v).sum();
            let beta = rr_new / rr;
            rr = rr_new;
            for i in 0..n {
                d[i] = r[i] + beta * d[i];
            }
        }
        for (o, v) in out.iter_mut().zip(x) {
            o[axis] = v;
        }
    }
    out
}

/// Area of the union of `rects`, px², counted on a grid fine enough to be exact to a few px.
fn covered_area(rects: &[Rect], width: f64, height: f64) -> f64 {
    let cell = ((width * height / 16e6).sqrt().ceil()).max(1.0);
    let (gw, gh) = ((width / cell).ceil() as usize, (height / cell).ceil() as usize);
    let mut grid = vec![false; gw * gh];
    for r in rects {
        let (x0, x1) = ((r.x0.max(0.0) / cell).round() as usize, ((r.x1 / cell).round() as usize).min(gw));
        let (y0, y1) = ((r.y0.max(0.0) / cell).round() as usize, ((r.y1 / cell).round() as usize).min(gh));
        for y in y0..y1 {
            grid[y * gw + x0.min(x1)..y * gw + x1].iter_mut().for_each(|g| *g = true);
        }
    }
    grid.iter().filter(|&&g| g).count() as f64 * cell * cell
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reconcile_recovers_consistent_corrections_up_to_the_pull() {
        // Three tiles in a row: tile 1 is 3 px right of its stage position, tile 2 is 1 px up.
        let truth = [[0.0, 0.0], [3.0, 0.0], [0.0, -1.0]];
        let shift =
            |a: usize, b: usize| PairShift { a, b, shift: [truth[b][0] - truth[a][0], truth[b][1] - truth[a][1]] };
        let c = reconcile(3, &[shift(0, 1), shift(1, 2), shift(0, 2)]);
        let mean = [(truth[0][0] + truth[1][0] + truth[2][0]) / 3.0, (truth[0][1] + truth[1][1] + truth[2][1]) / 3.0];
        for i in 0..3 {
            assert!((c[i][0] - (truth[i][0] - mean[0])).abs() < 1e-2, "{c:?}");
            assert!((c[i][1] - (truth[i][1] - mean[1])).abs() < 1e-2, "{c:?}");
        }
    }

    #[test]
    fn covered_area_counts_overlaps_once_and_gaps_not_at_all() {
        let rects = [Rect::of(0.0, 0.0, 100, 100), Rect::of(50.0, 0.0, 100, 100), Rect::of(300.0, 0.0, 100, 100)];
        assert_eq!(covered_area(&rects, 400.0, 100.0), 250.0 * 100.0);
        assert_eq!(overlapping_pairs(&rects), vec![(0, 1)]);
    }
}

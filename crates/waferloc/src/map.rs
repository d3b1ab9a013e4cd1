//! The wafer map: its features, their geometric-hash index, a quadtree over their positions and,
//! when built from pixels, its edge-orientation raster.

use serde::{Deserialize, Serialize};
use std::sync::OnceLock;
use waferloc_features::{
    detect_corners_tiled, Corner, DetectorConfig, EdgeConfig, EdgeRaster, FeatureError, GrayImage,
};
use waferloc_hash::{HashIndex, IndexConfig};
use waferloc_quadtree::{LinearQuadtree, Region, ZGrid};
use waferloc_verify::Similarity;

use crate::tiles::MapSource;
use crate::Error;

/// How a map is built.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MapConfig {
    /// Corner detection on the map. The default is [`DetectorConfig::default`]: up to 20
    /// corners per 64-px cell, of normalised response at least 0.12 (the eye-points' detector
    /// takes fainter ones where they are few: [`crate::EYE_MIN_STRENGTH`]).
    pub detector: DetectorConfig,
    /// The index.
    pub index: IndexConfig,
    /// Map tiles are read this large (plus margins) while detecting, px. Default 1024.
    pub tile_px: u32,
    /// Edges for the edge raster (maps built from pixels); the eye-points' must match
    /// (`LocalizerConfig::edges`).
    #[serde(default)]
    pub edges: EdgeConfig,
}

impl Default for MapConfig {
    fn default() -> Self {
        Self {
            detector: DetectorConfig::default(),
            index: IndexConfig::default(),
            tile_px: 1024,
            edges: EdgeConfig::default(),
        }
    }
}

impl MapConfig {
    /// Checks ranges; errors name the field.
    pub fn validate(&self) -> Result<(), Error> {
        self.detector.validate()?;
        self.edges.validate()?;
        if self.tile_px > 1 << 16 {
            return Err(Error::InvalidConfig { field: "tile_px", value: self.tile_px as f64 });
        }
        Ok(())
    }
}

/// A wafer map ready for localization.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct WaferMap {
    width: u32,
    height: u32,
    pixel_size_um: f64,
    config: MapConfig,
    features: Vec<Corner>,
    index: HashIndex,
    tree: LinearQuadtree<u32>,
    /// The features' bisectors in the quadtree's order, made on first use: a query reads them
    /// where it reads the positions, not one feature at a time from all over `features`.
    #[serde(skip)]
    tree_bisectors: OnceLock<Vec<f32>>,
    /// Which edge directions lie where (maps built from pixels; `None` from corners alone, whose
    /// localization rests on corners only).
    edges: Option<EdgeRaster>,
    /// Where the map's pixels can be read again (for pictures); `None` when built from a source
    /// the map cannot name.
    source: Option<MapSource>,
}

impl WaferMap {
    /// Builds the map of one stitched image.
    ///
    /// ```
    /// use waferloc::{GrayImage, MapConfig, WaferMap};
    /// let img = GrayImage::new(64, 64, vec![0.0; 64 * 64]).unwrap();
    /// let map = WaferMap::from_image(&img, 1.0, &MapConfig::default()).unwrap();
    /// assert_eq!(map.features().len(), 0); // a blank map has nothing to find
    /// ```
    pub fn from_image(image: &GrayImage, pixel_size_um: f64, config: &MapConfig) -> Result<Self, Error> {
        Self::from_image_with_progress(image, pixel_size_um, config, &mut |_, _| {})
    }

    /// As [`WaferMap::from_image`], calling `progress(pieces detected, pieces)` as detection goes.
    pub fn from_image_with_progress(
        image: &GrayImage,
        pixel_size_um: f64,
        config: &MapConfig,
        progress: &mut dyn FnMut(usize, usize),
    ) -> Result<Self, Error> {
        let (w, h) = (image.width(), image.height());
        let piece = config.tile_px.max(64);
        let pieces = w.div_ceil(piece) as usize * h.div_ceil(piece) as usize;
        let mut done = 0;
        Self::from_source(w, h, pixel_size_um, config, |x0, y0, tw, th| {
            done += 1;
            progress(done, pieces);
            Ok(image.crop(x0 as i64, y0 as i64, tw, th))
        })
    }

    /// Builds the map of a `width × height` image read tile by tile through `tile(x0, y0, w, h)`,
    /// so that maps larger than memory can be built. Each tile read also adds its edges to the
    /// map's edge raster.
    pub fn from_source<F>(
        width: u32,
        height: u32,
        pixel_size_um: f64,
        config: &MapConfig,
        mut tile: F,
    ) -> Result<Self, Error>
    where
        F: FnMut(u32, u32, u32, u32) -> Result<GrayImage, FeatureError>,
    {
        config.validate()?;
        let mut edges = EdgeRaster::new(width, height);
        let features =
            detect_corners_tiled(width, height, config.tile_px.max(64), &config.detector, |x0, y0, w, h| {
                let img = tile(x0, y0, w, h)?;
                edges.add_tile([x0.into(), y0.into()], &img, &config.edges)?;
                Ok(img)
            })?;
        Ok(Self::from_features(width, height, pixel_size_um, config, features)?.with_edges(edges))
    }

    /// The map with `edges` as its edge raster (which must cover it).
    pub(crate) fn with_edges(self, edges: EdgeRaster) -> Self {
        Self { edges: Some(edges), ..self }
    }

    /// Builds the map from corners already found (map px).
    pub fn from_features(
        width: u32,
        height: u32,
        pixel_size_um: f64,
        config: &MapConfig,
        features: Vec<Corner>,
    ) -> Result<Self, Error> {
        if width == 0 || height == 0 {
            return Err(Error::EmptyMap);
        }
        if !(pixel_size_um.is_finite() && pixel_size_um > 0.0) {
            return Err(Error::InvalidConfig { field: "pixel_size_um", value: pixel_size_um });
        }
        let index = HashIndex::build(&features, width as f64, height as f64, config.index.clone())?;
        let grid = ZGrid::new(width as f64, height as f64, 64.0);
        let tree = LinearQuadtree::new(
            grid,
            features.iter().enumerate().map(|(i, c)| ([c.x as f64, c.y as f64], i as u32)).collect(),
        );
        Ok(Self {
            width,
            height,
            pixel_size_um,
            config: config.clone(),
            features,
            index,
            tree,
            tree_bisectors: OnceLock::new(),
            edges: None,
            source: None,
        })
    }

    /// The index, for the map file to put back the code it stores apart.
    pub(crate) fn index_mut(&mut self) -> &mut HashIndex {
        &mut self.index
    }

    /// Checks the invariants localization relies on (for a map read from a file).
    pub(crate) fn check(&self) -> Result<(), String> {
        if self.width == 0 || self.height == 0 {
            return Err("empty map".into());
        }
        if !(self.pixel_size_um.is_finite() && self.pixel_size_um > 0.0) {
            return Err(format!("pixel size {} µm", self.pixel_size_um));
        }
        self.index.check()?;
        self.tree.check()?;
        if self.index.points().len() != self.features.len() || self.tree.len() != self.features.len() {
            return Err("features, index and quadtree disagree on the number of features".into());
        }
        if self.tree.payloads().any(|&i| i as usize >= self.features.len()) {
            return Err("the quadtree names a feature that does not exist".into());
        }
        if let Some(edges) = &self.edges {
            edges.check(self.width, self.height)?;
        }
        Ok(())
    }

    /// The map, remembering where its pixels can be read again.
    pub fn with_source(self, source: MapSource) -> Self {
        Self { source: Some(source), ..self }
    }

    /// Where the map's pixels can be read again, if known.
    pub fn source(&self) -> Option<&MapSource> {
        self.source.as_ref()
    }

    /// Width, px.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height, px.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// Pixel size, µm.
    pub fn pixel_size_um(&self) -> f64 {
        self.pixel_size_um
    }

    /// How it was built.
    pub fn config(&self) -> &MapConfig {
        &self.config
    }

    /// The map's corners, map px.
    pub fn features(&self) -> &[Corner] {
        &self.features
    }

    /// The hash index.
    pub fn index(&self) -> &HashIndex {
        &self.index
    }

    /// The edge raster, when the map was built from pixels.
    pub fn edges(&self) -> Option<&EdgeRaster> {
        self.edges.as_ref()
    }

    /// Map feature positions and bisectors under the footprint of a `field` placed by `eye_to_map`, with a
    /// small margin.
    pub fn points_near(&self, eye_to_map: &Similarity, field: (u32, u32)) -> (Vec<[f64; 2]>, Vec<f64>) {
        let bisectors = self
            .tree_bisectors
            .get_or_init(|| self.tree.payloads().map(|&i| self.features[i as usize].bisector).collect());
        let region = footprint(eye_to_map, field);
        let spans = self.tree.spans(&region);
        let most = spans.iter().map(|s| s.len()).sum();
        let (mut points, mut dirs) = (Vec::with_capacity(most), Vec::with_capacity(most));
        // Without a branch per point (a turned field's box holds many points outside it), and
        // without zeroing the outputs first to write them by index (some 130 times a query):
        // the points of each short chunk are kept in a buffer on the stack, then appended.
        const CHUNK: usize = 64;
        let mut kept = [([0.0; 2], 0.0); CHUNK];
        for s in spans {
            let (items, bisectors) = (&self.tree.items()[s.clone()], &bisectors[s]);
            for (items, bisectors) in items.chunks(CHUNK).zip(bisectors.chunks(CHUNK)) {
                let mut n = 0;
                for (&(p, _), &b) in items.iter().zip(bisectors) {
                    kept[n] = (p, b as f64);
                    n += usize::from(region.contains(p));
                }
                points.extend(kept[..n].iter().map(|k| k.0));
                dirs.extend(kept[..n].iter().map(|k| k.1));
            }
        }
        (points, dirs)
    }

    /// The map features under the footprint of a `field` placed by `eye_to_map` (the region
    /// [`WaferMap::points_near`] reads), each with its index in [`WaferMap::features`].
    pub fn features_near(&self, eye_to_map: &Similarity, field: (u32, u32)) -> Vec<(usize, &Corner)> {
        self.tree.query(&footprint(eye_to_map, field)).map(|&(_, i)| (i as usize, &self.features[i as usize])).collect()
    }

    /// Map feature positions under the footprint of a `field` placed by `eye_to_map`, grown by
    /// `margin` map px on every side.
    pub(crate) fn points_around(&self, eye_to_map: &Similarity, field: (u32, u32), margin: f64) -> Vec<[f64; 2]> {
        self.tree.query(&footprint(eye_to_map, field).grown(margin)).map(|(p, _)| *p).collect()
    }

    /// How many of the map features [`WaferMap::points_near`] would return satisfy `test` (given
    /// the feature's position, map px), without copying them.
    pub fn count_near(
        &self,
        eye_to_map: &Similarity,
        field: (u32, u32),
        mut test: impl FnMut([f64; 2]) -> bool,
    ) -> usize {
        self.tree.query(&footprint(eye_to_map, field)).filter(|(p, _)| test(*p)).count()
    }
}

/// The box, map px, holding a `field` placed by `eye_to_map`, with a margin of 4 px.
fn footprint(eye_to_map: &Similarity, field: (u32, u32)) -> Region {
    let (w, h) = (field.0 as f64 - 0.5, field.1 as f64 - 0.5);
    let corners = [[-0.5, -0.5], [w, -0.5], [-0.5, h], [w, h]].map(|p| eye_to_map.apply(p));
    let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
    for c in corners {
        x0 = x0.min(c[0]);
        y0 = y0.min(c[1]);
        x1 = x1.max(c[0]);
        y1 = y1.max(c[1]);
    }
    Region::new(x0, y0, x1, y1).grown(4.0)
}

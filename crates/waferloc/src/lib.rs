//! waferloc: where is the microscope looking? Self-localization of an eye-point image on a wafer
//! map by geometric hashing of corner features (Lifshits, Goldenberg, Rivlin, Rudzsky, DAGM 2004).
//!
//! This facade is the crate most users need. Build a [`WaferMap`] once from the map's image (or
//! tiles, or features), then ask a [`Localizer`] where each eye-point lies: the answer is a
//! [`Localization`] — found (a similarity eye → map with its score), not found (with the reason),
//! or ambiguous (the candidates) — never a guess.
//!
//! Data flow: eye image → corners (`waferloc-features`) → bases and votes (`waferloc-hash`, with
//! the `waferloc-quadtree` filter for incremental search) → verification and the false-alarm test
//! (`waferloc-verify`) → [`Localization`].
//!
//! Invariants:
//! - "Not found" is a value; errors are for bad input (an invalid config, a malformed image).
//! - [`Localizer`] is `Send + Sync`, and concurrent calls give the serial answers.
//! - Transforms follow BRIEF §3: `[a, b, tx, ty]` maps eye px to map px, pixel centres at integers.
//!
//! ```
//! use waferloc::{GrayImage, Localizer, LocalizerConfig, MapConfig, WaferMap};
//! let blank = GrayImage::new(300, 300, vec![100.0; 300 * 300]).unwrap();
//! let map = WaferMap::from_image(&blank, 0.5, &MapConfig::default()).unwrap();
//! let localizer = Localizer::new(&map, LocalizerConfig::default()).unwrap();
//! let eye = GrayImage::new(256, 256, vec![100.0; 256 * 256]).unwrap();
//! assert_eq!(localizer.localize(&eye).unwrap().status(), "not_found");
//! ```

mod edges;
mod image_io;
mod localize;
mod map;
mod mapfile;
mod pool;
mod shifts;
mod tiles;

pub use image_io::{decode_image, read_image, read_image_limited, ImageError, DEFAULT_MAX_DECODE_BYTES};
pub use localize::{
    Found, Localization, Localizer, LocalizerConfig, NotFoundReason, Prior, SharedError, Sharpening, Trace, Window,
    EYE_MIN_STRENGTH,
};
pub use map::{MapConfig, WaferMap};
pub use mapfile::{frame_payload, MapFileError, FORMAT_VERSION, MAGIC};
pub use tiles::{MapPixels, MapSource, PlacedTile, TileConfig, TileEntry, TileError, TileManifest, TileReport};
pub use waferloc_features::{detect_corners, Corner, DetectorConfig, EdgeConfig, EdgeRaster, GrayImage};
pub use waferloc_hash::{Binning, IndexConfig, MemoryAccount, VoteConfig, VoteStats};
pub use waferloc_quadtree::Region;
pub use waferloc_verify::{fit_precision, FitPrecision, Similarity, VerifyConfig};

/// What can go wrong.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Reading the image's features failed.
    #[error(transparent)]
    Features(#[from] waferloc_features::FeatureError),
    /// Building the index failed.
    #[error(transparent)]
    Index(#[from] waferloc_hash::HashError),
    /// Verification could not triangulate the eye-point's features.
    #[error(transparent)]
    Verify(#[from] waferloc_verify::VerifyError),
    /// A configuration value is out of range.
    #[error("setting {field} = {value} is out of range")]
    InvalidConfig {
        /// The field.
        field: &'static str,
        /// Its value.
        value: f64,
    },
    /// The map has no pixels.
    #[error("the map is empty (0 px wide or high)")]
    EmptyMap,
    /// A map file could not be read or written.
    #[error(transparent)]
    MapFile(#[from] MapFileError),
    /// An image could not be read.
    #[error(transparent)]
    Image(#[from] ImageError),
    /// A tile manifest or one of its tiles is unusable.
    #[error(transparent)]
    Tiles(#[from] TileError),
    /// The region has a NaN or infinite bound.
    #[error("the expected region has a NaN or infinite bound")]
    InvalidRegion,
}

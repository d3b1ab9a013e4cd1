//! Corner features for waferloc: sub-pixel corners of Manhattan geometry that survive process
//! variation (BRIEF §2.1).
//!
//! The detector ([`detect_corners`]) is a structure-tensor (Shi–Tomasi) detector whose response is
//! normalised by the local gradient energy, so it ignores contrast polarity and monotone contrast
//! changes; its threshold is relative, its cap keeps corners spread over the field, and Förstner's
//! operator refines positions to sub-pixel accuracy. Each [`Corner`] also carries its dominant edge
//! direction modulo 90°, which the geometric-hash index uses to make richer invariant keys.
//!
//! Data flow: [`GrayImage`] (u8, u16 or f32 grey levels) → [`detect_corners`] → `Vec<Corner>`.
//! Large maps go through [`detect_corners_tiled`], which reads them tile by tile.
//! Edges are the second kind of evidence ([`edge_samples`] of an eye-point, a map's
//! [`EdgeRaster`]): dense where corners are few, and as polarity-free. An eye-point's blur
//! estimate and its edge samples read the same smoothed gradient ([`SmoothedGradient`], through
//! [`blur_sigma_px_of`] and [`edge_samples_of`]), so that it is computed once.
//!
//! Invariants:
//! - Pixel centres are at integer coordinates, x right, y down (BRIEF §3).
//! - The output depends only on the image and the config: no randomness, no I/O, no globals
//!   (each thread's pool of scratch planes saves allocations and holds no results).
//! - Inverting the image (`v → c − v`) or scaling its grey levels leaves the corners unchanged.
//!
//! What does not belong here: anything that knows about maps, bases or hashing.

mod blur;
mod detect;
mod edges;
mod image;
mod plane;
mod tiled;

pub use blur::{blur_sigma_px, blur_sigma_px_of, deconvolve, gaussian_blur};
pub use detect::{detect_corners, wrap_quarter, Corner, DetectorConfig};
pub use edges::{
    accepted_bins, accepted_bins_at, bin_position, edge_samples, edge_samples_of, EdgeConfig, EdgeLine, EdgeRaster,
    EdgeSample, SmoothedGradient, LINE_CELL_PX, ORIENTATION_BINS, RASTER_CELL_PX,
};
pub use image::GrayImage;
pub use tiled::detect_corners_tiled;

/// What can go wrong reading features.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum FeatureError {
    /// The pixel buffer's length is not `width × height`.
    #[error("pixel buffer of {len} values does not match {width}×{height}")]
    SizeMismatch {
        /// Declared width.
        width: u32,
        /// Declared height.
        height: u32,
        /// Actual length.
        len: usize,
    },
    /// A pixel is NaN or infinite.
    #[error("image holds a NaN or infinite pixel")]
    NonFinitePixel,
    /// A configuration value is out of range.
    #[error("detector setting {field} = {value} is out of range")]
    InvalidConfig {
        /// The field.
        field: &'static str,
        /// Its value.
        value: f64,
    },
}

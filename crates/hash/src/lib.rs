//! Similarity-invariant geometric hashing of corner features with Bayesian rehashing
//! (BRIEF §2.2–2.4; the paper's §2 and §3.2).
//!
//! Offline, [`HashIndex::build`] takes a map's corners (map px) and stores, for every basis — an
//! unordered pair of corners whose separation is a useful fraction of the field — every other
//! corner of its neighbourhood under a quantised invariant key ([`key`]): the point's basis-frame
//! coordinates, remapped so that equal bins hold equal voting regions, and the basis's
//! orientation key. Online, [`HashIndex::vote`] takes one eye-point basis and counts, per stored
//! basis, the eye corners that fall in its bins; [`select_bases`] chooses the eye bases.
//!
//! Invariants:
//! - Keys are unchanged by any rotation, scale, translation and contrast polarity of the image
//!   (property-tested in [`key`]).
//! - Bases are numbered by their class (which way each of their two L-corners opens,
//!   [`key::basis_class`], unchanged by any similarity: property-tested), then by their length
//!   band ([`IndexConfig::length_band`]), then in Z order of their midpoints, and every bin is
//!   sorted by basis id. So a vote reads one run of each bin: its own class's bases of the
//!   lengths its basis can match at a scale the map serves (a ninth of the entries on the
//!   standard map, and of those about three quarters; tested against a vote of every length),
//!   and a map region is a few id runs per band ([`HashIndex::region_filter`], on top of
//!   `waferloc-quadtree`): a regional vote visits only that region's entries.
//! - The table grows linearly with the map's features: bases per feature and neighbours per basis
//!   are bounded by the basis-length band and the neighbourhood radius.
//! - Each bin's ids are stored as Rice-coded gaps ([`packed`]), about 2 bytes an entry; the code
//!   is bytes the index may hold itself or only read ([`HashIndex::set_shared_codes`], a mapped
//!   map file). A damaged code decodes to wrong ids, never to a panic.
//! - No I/O, no randomness; verification lives elsewhere (this crate hands out basis ids and
//!   points, not poses).

pub mod key;

mod index;
pub mod packed;
mod raw;
mod select;

/// The tests' seeded generator: uniform in `[0, 1)`, the same sequence for the same seed.
#[cfg(test)]
pub(crate) fn unit_sequence(mut state: u64) -> impl FnMut() -> f32 {
    move || {
        state = state.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        (state >> 33) as f32 / (1u64 << 31) as f32
    }
}

pub use index::{
    Basis, HashIndex, IndexConfig, MemoryAccount, RegionFilter, SharedCodes, Unstored, Vote, VoteConfig, VoteStats,
    SCALE_SLACK,
};
pub use key::Binning;
pub use select::select_bases;

/// What can go wrong building an index.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum HashError {
    /// A configuration value is out of range.
    #[error("index setting {field} = {value} is out of range")]
    InvalidConfig {
        /// The field.
        field: &'static str,
        /// Its value.
        value: f64,
    },
    /// A feature has a NaN or infinite coordinate.
    #[error("a map feature has a NaN or infinite coordinate")]
    NonFiniteFeature,
    /// The map has more features (or entries) than 32-bit ids can number.
    #[error("the map has too many features ({0}) for 32-bit entry ids")]
    TooManyFeatures(usize),
}

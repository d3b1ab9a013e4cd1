//! The map file: a header (magic, format version, payload length, CRC-32 of the payload) and the
//! `WaferMap` serialized with bincode 2 (serde). bincode is flagged unmaintained
//! (RUSTSEC-2025-0141) and 3.0.0 on crates.io is a `compile_error!` placeholder; 2.0.1 is pinned.
//!
//! Loading never panics and never allocates more than the file holds: the header is checked
//! first (wrong magic, another version, a truncated or padded file, a flipped byte), and the
//! serde decoder grows containers only as their elements actually decode.

use std::fs;
use std::path::{Path, PathBuf};

use crate::map::WaferMap;

/// The first eight bytes of every map file.
pub const MAGIC: [u8; 8] = *b"WFLOCMAP";
/// The format version this build reads and writes.
pub const FORMAT_VERSION: u32 = 3;
const HEADER: usize = 8 + 4 + 8 + 4;

/// What can go wrong reading or writing a map file. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum MapFileError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The file does not start with the map-file magic.
    #[error("{path}: not a waferloc map file (bad magic number)")]
    NotAMapFile {
        /// The file.
        path: PathBuf,
    },
    /// The file was written by another format version.
    #[error("{path}: map format version {found}, this build reads version {supported}; rebuild the map")]
    UnsupportedVersion {
        /// The file.
        path: PathBuf,
        /// Its version.
        found: u32,
        /// Ours.
        supported: u32,
    },
    /// The file is shorter or longer than its header says.
    #[error("{path}: truncated or padded map file: header promises {expected} bytes, file has {actual}")]
    Truncated {
        /// The file.
        path: PathBuf,
        /// Bytes the header promises.
        expected: u64,
        /// Bytes present.
        actual: u64,
    },
    /// The payload's checksum does not match.
    #[error("{path}: map file is corrupt (checksum mismatch)")]
    Corrupt {
        /// The file.
        path: PathBuf,
    },
    /// The payload passed the checksum but does not decode into a map.
    #[error("{path}: map payload does not decode: {message}")]
    Decode {
        /// The file.
        path: PathBuf,
        /// The decoder's message.
        message: String,
    },
    /// The map could not be encoded.
    #[error("cannot encode the map: {0}")]
    Encode(String),
}

fn config() -> bincode::config::Configuration {
    bincode::config::standard()
}

/// A map-file payload behind a valid header (magic, this format version, length, CRC-32): what
/// [`WaferMap::to_bytes`] writes around the encoded map. Public for tools and fuzzing, which
/// need inputs that get past the checksum to the decoder.
pub fn frame_payload(payload: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(HEADER + payload.len());
    out.extend_from_slice(&header(payload));
    out.extend_from_slice(payload);
    out
}

/// The header of a payload.
fn header(payload: &[u8]) -> [u8; HEADER] {
    let mut h = [0u8; HEADER];
    h[..8].copy_from_slice(&MAGIC);
    h[8..12].copy_from_slice(&FORMAT_VERSION.to_le_bytes());
    h[12..20].copy_from_slice(&(payload.len() as u64).to_le_bytes());
    h[20..24].copy_from_slice(&crc32fast::hash(payload).to_le_bytes());
    h
}

impl WaferMap {
    /// The map as map-file bytes (header and payload).
    pub fn to_bytes(&self) -> Result<Vec<u8>, MapFileError> {
        Ok(frame_payload(&self.payload()?))
    }

    fn payload(&self) -> Result<Vec<u8>, MapFileError> {
        bincode::serde::encode_to_vec(self, config()).map_err(|e| MapFileError::Encode(e.to_string()))
    }

    /// A map from map-file bytes; `path` only names the source in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self, MapFileError> {
        let path_buf = || path.to_path_buf();
        if bytes.len() < 8 || bytes[..8] != MAGIC {
            return Err(MapFileError::NotAMapFile { path: path_buf() });
        }
        if bytes.len() < HEADER {
            return Err(MapFileError::Truncated {
                path: path_buf(),
                expected: HEADER as u64,
                actual: bytes.len() as u64,
            });
        }
        let word = |r: std::ops::Range<usize>| bytes[r].iter().rev().fold(0u64, |acc, &b| acc << 8 | b as u64);
        let version = word(8..12) as u32;
        if version != FORMAT_VERSION {
            return Err(MapFileError::UnsupportedVersion {
                path: path_buf(),
                found: version,
                supported: FORMAT_VERSION,
            });
        }
        let len = word(12..20);
        let expected = (HEADER as u64).saturating_add(len);
        if expected != bytes.len() as u64 {
            return Err(MapFileError::Truncated { path: path_buf(), expected, actual: bytes.len() as u64 });
        }
        let payload = &bytes[HEADER..];
        if crc32fast::hash(payload) != word(20..24) as u32 {
            return Err(MapFileError::Corrupt { path: path_buf() });
        }
        let (map, used): (WaferMap, usize) = bincode::serde::decode_from_slice(payload, config())
            .map_err(|e| MapFileError::Decode { path: path_buf(), message: e.to_string() })?;
        if used != payload.len() {
            return Err(MapFileError::Decode {
                path: path_buf(),
                message: format!("{} trailing bytes", payload.len() - used),
            });
        }
        map.check().map_err(|message| MapFileError::Decode { path: path_buf(), message })?;
        Ok(map)
    }

    /// Writes the map file.
    pub fn save(&self, path: &Path) -> Result<(), MapFileError> {
        use std::io::Write;
        // Header and payload written apart: no second copy of a payload of gigabytes.
        let payload = self.payload()?;
        let io = |source| MapFileError::Io { path: path.to_path_buf(), source };
        let mut f = std::io::BufWriter::new(fs::File::create(path).map_err(io)?);
        f.write_all(&header(&payload)).map_err(io)?;
        f.write_all(&payload).map_err(io)?;
        f.flush().map_err(io)
    }

    /// Reads a map file.
    pub fn load(path: &Path) -> Result<Self, MapFileError> {
        let bytes = fs::read(path).map_err(|source| MapFileError::Io { path: path.to_path_buf(), source })?;
        Self::from_bytes(&bytes, path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{GrayImage, MapConfig};

    fn small_map() -> WaferMap {
        // A few bright squares: enough corners for some bases.
        let (w, h) = (200u32, 160u32);
        let px: Vec<f32> = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                let on = (x / 23 + y / 17) % 3 == 0 && x % 23 > 4 && y % 17 > 3;
                if on {
                    200.0
                } else {
                    40.0
                }
            })
            .collect();
        WaferMap::from_image(&GrayImage::new(w, h, px).unwrap(), 0.25, &MapConfig::default()).unwrap()
    }

    #[test]
    fn round_trip_is_the_identity() {
        let map = small_map();
        let bytes = map.to_bytes().unwrap();
        let back = WaferMap::from_bytes(&bytes, Path::new("m.wlm")).unwrap();
        assert_eq!(back.to_bytes().unwrap(), bytes);
        assert_eq!(back.features(), map.features());
    }

    #[test]
    fn bad_files_are_clear_errors() {
        let bytes = small_map().to_bytes().unwrap();
        let p = Path::new("m.wlm");
        let check = |b: &[u8], want: &str| {
            let e = WaferMap::from_bytes(b, p).unwrap_err().to_string();
            assert!(e.contains(want) && e.contains("m.wlm"), "{e}");
        };
        check(b"", "bad magic");
        check(b"PNG\x00garbage-garbage-garbage", "bad magic");
        check(&bytes[..bytes.len() / 2], "truncated");
        check(&bytes[..HEADER - 3], "truncated");
        let mut v = bytes.clone();
        v[8] = 9;
        check(&v, "version 9");
        let mut v = bytes.clone();
        let last = v.len() - 1;
        v[last] ^= 0x40;
        check(&v, "checksum");
        // A hostile length in the header.
        let mut v = bytes.clone();
        v[12..20].copy_from_slice(&u64::MAX.to_le_bytes());
        check(&v, "truncated");
        // A payload that passes the checksum but claims a huge vector: no giant allocation.
        let mut v = bytes[..HEADER].to_vec();
        let payload = [0xFBu8, 0xFF, 0xFF, 0xFF, 0xFF, 0x00];
        v[12..20].copy_from_slice(&(payload.len() as u64).to_le_bytes());
        v[20..24].copy_from_slice(&crc32fast::hash(&payload).to_le_bytes());
        v.extend_from_slice(&payload);
        check(&v, "does not decode");
    }
}

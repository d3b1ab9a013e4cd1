//! The map file. A 24-byte header — magic `WFLOCMAP`, format version, payload length, CRC-32 of
//! the payload — then the payload: the length of the map's description (u64 LE), the description
//! (the `WaferMap` serialized with bincode 2 through serde, without the index's code), and the
//! code of the index's bins (`HashIndex::codes`, Rice-coded basis ids, `waferloc_hash::packed`).
//! bincode is flagged unmaintained (RUSTSEC-2025-0141) and 3.0.0 on crates.io is a
//! `compile_error!` placeholder; 2.0.1 is pinned.
//!
//! The code is most of a map's bytes (four fifths for 10,000 tiles). [`WaferMap::load`] maps the
//! file into memory read-only and the index reads its code where it lies, so loading costs one
//! parallel pass of the checksum over the file's pages and no copy; [`WaferMap::save`] writes a
//! new file and renames it into place, so a process that has the old one mapped keeps reading it.
//!
//! Loading never panics and never allocates more than the file holds: the header is checked
//! first (wrong magic, another version, a truncated or padded file), every length against the
//! bytes that remain, the checksum over everything, and the serde decoder grows containers only
//! as their elements actually decode; then every invariant localization relies on is checked.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use waferloc_hash::HashIndex;

use crate::map::WaferMap;

/// The first eight bytes of every map file.
pub const MAGIC: [u8; 8] = *b"WFLOCMAP";
/// The format version this build reads and writes.
pub const FORMAT_VERSION: u32 = 10;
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

/// A map-file payload behind a valid header (magic, this format version, length, CRC-32): the
/// framing [`WaferMap::to_bytes`] puts around its payload. Public for tools and fuzzing, which
/// need inputs that get past the checksum to the decoder.
pub fn frame_payload(payload: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(HEADER + payload.len());
    out.extend_from_slice(&header(payload.len() as u64, crc32fast::hash(payload)));
    out.extend_from_slice(payload);
    out
}

fn header(len: u64, crc: u32) -> [u8; HEADER] {
    let mut h = [0u8; HEADER];
    h[..8].copy_from_slice(&MAGIC);
    h[8..12].copy_from_slice(&FORMAT_VERSION.to_le_bytes());
    h[12..20].copy_from_slice(&len.to_le_bytes());
    h[20..24].copy_from_slice(&crc.to_le_bytes());
    h
}

impl WaferMap {
    /// The map's description: everything but the index's code, bincode through serde.
    fn description(&self) -> Result<Vec<u8>, MapFileError> {
        bincode::serde::encode_to_vec(self, config()).map_err(|e| MapFileError::Encode(e.to_string()))
    }

    /// Writes the map file, with its `description`, to `out`.
    fn write_to(&self, description: &[u8], out: &mut impl Write) -> std::io::Result<()> {
        let codes = self.index().codes();
        let meta_len = (description.len() as u64).to_le_bytes();
        let mut crc = crc32fast::Hasher::new();
        for part in [&meta_len[..], description, codes] {
            crc.update(part);
        }
        let len = (8 + description.len() + codes.len()) as u64;
        out.write_all(&header(len, crc.finalize()))?;
        for part in [&meta_len[..], description, codes] {
            out.write_all(part)?;
        }
        Ok(())
    }

    /// Reads a whole map file held in `bytes`; `path` names it in errors. Once the checksum has
    /// passed, `put_codes` is handed the index and the offset in `bytes` where its code
    /// starts (it runs to the end of `bytes`).
    fn parse(bytes: &[u8], path: &Path, put_codes: impl FnOnce(&mut HashIndex, usize)) -> Result<Self, MapFileError> {
        let path_buf = || path.to_path_buf();
        let decode = |message: String| MapFileError::Decode { path: path_buf(), message };
        let total = bytes.len() as u64;
        if bytes.len() < 8 || bytes[..8] != MAGIC {
            return Err(MapFileError::NotAMapFile { path: path_buf() });
        }
        if bytes.len() < HEADER {
            return Err(MapFileError::Truncated { path: path_buf(), expected: HEADER as u64, actual: total });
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
        if expected != total {
            return Err(MapFileError::Truncated { path: path_buf(), expected, actual: total });
        }
        if len < 8 {
            return Err(decode(format!("payload of {len} bytes holds no description length")));
        }
        let meta_len = word(HEADER..HEADER + 8);
        let rest = len - 8;
        if meta_len > rest {
            return Err(decode(format!("description of {meta_len} bytes does not fit a payload of {len}")));
        }
        // Every offset below is within `bytes`, checked above.
        let described = HEADER + 8 + meta_len as usize;
        let crc =
            checksum(&bytes[HEADER..], 64 << 20).map_err(|source| MapFileError::Io { path: path_buf(), source })?;
        if crc.finalize() != word(20..24) as u32 {
            return Err(MapFileError::Corrupt { path: path_buf() });
        }
        let description = &bytes[HEADER + 8..described];
        let (mut map, used): (WaferMap, usize) =
            bincode::serde::decode_from_slice(description, config()).map_err(|e| decode(e.to_string()))?;
        if used != description.len() {
            return Err(decode(format!("{} trailing bytes", description.len() - used)));
        }
        put_codes(map.index_mut(), described);
        map.check().map_err(decode)?;
        map.index_mut().unpack_if_small();
        Ok(map)
    }

    /// The map as map-file bytes (header and payload).
    pub fn to_bytes(&self) -> Result<Vec<u8>, MapFileError> {
        let mut out = Vec::new();
        self.write_to(&self.description()?, &mut out).map_err(|e| MapFileError::Encode(e.to_string()))?;
        Ok(out)
    }

    /// A map from map-file bytes (its index's code copied out of them); `path` only names the
    /// source in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self, MapFileError> {
        Self::parse(bytes, path, |index, offset| index.set_codes(bytes.get(offset..).unwrap_or_default().to_vec()))
    }

    /// Writes the map file: to a new file beside `path`, renamed over it when complete, so that
    /// neither a reader that has the old file mapped nor a crash mid-write sees a partial map.
    pub fn save(&self, path: &Path) -> Result<(), MapFileError> {
        let io = |source| MapFileError::Io { path: path.to_path_buf(), source };
        let description = self.description()?;
        let mut name = path.file_name().unwrap_or_default().to_os_string();
        name.push(format!(".{}.partial", std::process::id()));
        let partial = path.with_file_name(name);
        let written = (|| {
            let mut f = std::io::BufWriter::new(fs::File::create(&partial)?);
            self.write_to(&description, &mut f)?;
            f.into_inner().map_err(|e| e.into_error())?.sync_all()?;
            fs::rename(&partial, path)
        })();
        if written.is_err() {
            fs::remove_file(&partial).ok();
        }
        written.map_err(io)
    }

    /// Reads a map file.
    ///
    /// The file is mapped into memory read-only and the index reads its code where it lies:
    /// loading is one pass of the checksum over the file (on parallel threads) and the decoding
    /// of the description, with no copy of the code. The file must not be changed or truncated
    /// by another program while the map is in use (waferloc's own [`WaferMap::save`] replaces a
    /// file instead of rewriting it).
    pub fn load(path: &Path) -> Result<Self, MapFileError> {
        let io = |source| MapFileError::Io { path: path.to_path_buf(), source };
        let file = fs::File::open(path).map_err(io)?;
        if file.metadata().map_err(io)?.len() < HEADER as u64 {
            return Self::from_bytes(&fs::read(path).map_err(io)?, path);
        }
        let mapped = Arc::new(map_read_only(&file).map_err(io)?);
        Self::parse(&mapped[..], path, |index, offset| {
            index.set_shared_codes(Arc::new(MappedCode { file: mapped.clone(), offset }));
        })
    }
}

/// Maps `file` into memory, read-only, with its pages read in ahead.
#[allow(unsafe_code)]
fn map_read_only(file: &fs::File) -> std::io::Result<memmap2::Mmap> {
    // SAFETY: the mapping is read-only and owned by the map that uses it. Undefined behaviour
    // would need another program to truncate or rewrite the file while it is mapped;
    // `WaferMap::save` never does (it renames a new file into place), and `WaferMap::load`
    // documents the requirement.
    unsafe { memmap2::MmapOptions::new().populate().map(file) }
}

/// A map file's code, read in place from its mapping.
struct MappedCode {
    file: Arc<memmap2::Mmap>,
    offset: usize,
}

impl AsRef<[u8]> for MappedCode {
    fn as_ref(&self) -> &[u8] {
        // `parse` checked the offset: the empty slice is never seen.
        self.file.get(self.offset..).unwrap_or_default()
    }
}

/// The CRC-32 of `bytes`, computed in pieces of at least `min_piece` bytes on parallel threads
/// (CRC-32 pieces combine).
fn checksum(bytes: &[u8], min_piece: usize) -> std::io::Result<crc32fast::Hasher> {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).min(8);
    let piece = bytes.len().div_ceil(threads).max(min_piece).max(1);
    let pieces: Vec<Option<crc32fast::Hasher>> = std::thread::scope(|scope| {
        let handles: Vec<_> = bytes
            .chunks(piece)
            .map(|chunk| {
                scope.spawn(move || {
                    let mut crc = crc32fast::Hasher::new();
                    crc.update(chunk);
                    crc
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().ok()).collect()
    });
    let mut crc = crc32fast::Hasher::new();
    for piece in pieces {
        crc.combine(&piece.ok_or_else(|| std::io::Error::other("a checksum thread panicked"))?);
    }
    Ok(crc)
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
        assert!(map.edges().is_some_and(|e| e.edge_fraction() > 0.0));
        assert_eq!(back.edges(), map.edges());
        // And through a file, whose code is used where it lies in its mapping.
        let file = std::env::temp_dir().join(format!("waferloc-mapfile-{}.wlm", std::process::id()));
        map.save(&file).unwrap();
        assert_eq!(std::fs::read(&file).unwrap(), bytes);
        assert_eq!(WaferMap::load(&file).unwrap().to_bytes().unwrap(), bytes);
        std::fs::remove_file(&file).ok();
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig { cases: 32, ..Default::default() })]

        /// Any map written and read back is the same map, byte for byte.
        #[test]
        fn map_file_round_trip_is_the_identity(
            corners in proptest::collection::vec((4.0f32..296.0, 4.0f32..236.0, -0.78f32..0.78, -3.1f32..3.1), 0..80),
            pixel in 0.05f64..5.0,
        ) {
            let features: Vec<crate::Corner> = corners
                .iter()
                .map(|&(x, y, o, b)| crate::Corner { x, y, strength: 1.0, orientation: o, bisector: b })
                .collect();
            let map = WaferMap::from_features(300, 240, pixel, &MapConfig::default(), features).unwrap()
                .with_source(crate::MapSource::Image { path: "some/map.png".into() });
            let bytes = map.to_bytes().unwrap();
            let back = WaferMap::from_bytes(&bytes, Path::new("p.wlm")).unwrap();
            proptest::prop_assert_eq!(back.features(), map.features());
            proptest::prop_assert_eq!(back.index().codes(), map.index().codes());
            proptest::prop_assert_eq!(back.source(), map.source());
            proptest::prop_assert_eq!(back.to_bytes().unwrap(), bytes);
        }
    }

    #[test]
    fn checksum_in_pieces_equals_one_pass() {
        let bytes: Vec<u8> = (0..100_003u32).map(|i| (i.wrapping_mul(2_654_435_761) >> 24) as u8).collect();
        assert_eq!(checksum(&bytes, 4096).unwrap().finalize(), crc32fast::hash(&bytes));
        assert_eq!(checksum(&[], 4096).unwrap().finalize(), crc32fast::hash(&[]));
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
        v[8] = 11;
        check(&v, "version 11");
        let mut v = bytes.clone();
        let last = v.len() - 1;
        v[last] ^= 0x40;
        check(&v, "checksum");
        // A hostile length in the header.
        let mut v = bytes.clone();
        v[12..20].copy_from_slice(&u64::MAX.to_le_bytes());
        check(&v, "truncated");
        // A payload that passes the checksum but whose description claims a huge vector: no
        // giant allocation.
        let description = [0xFBu8, 0xFF, 0xFF, 0xFF, 0xFF, 0x00, 0, 0];
        let payload = [&(description.len() as u64).to_le_bytes()[..], &description].concat();
        let v = frame_payload(&payload);
        check(&v, "does not decode");
        // A description length beyond the payload.
        let payload = [&u64::MAX.to_le_bytes()[..], &[0u8; 16]].concat();
        check(&frame_payload(&payload), "does not fit");
    }
}

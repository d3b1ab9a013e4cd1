//! The map file. A 24-byte header — magic `WFLOCMAP`, format version, payload length, CRC-32 of
//! the payload — then the payload: the length of the map's description (u64 LE), the description
//! (the `WaferMap` serialized with bincode 2 through serde, without the index entries), and the
//! index entries as raw little-endian `u32` words. bincode is flagged unmaintained
//! (RUSTSEC-2025-0141) and 3.0.0 on crates.io is a `compile_error!` placeholder; 2.0.1 is pinned.
//!
//! The entries are most of a map's bytes (3.4 GB of 3.6 for 10,000 tiles), so they are read
//! straight from the file into their final place: one copy, checksummed as it goes.
//!
//! Loading never panics and never allocates more than the file holds: the header is checked
//! first (wrong magic, another version, a truncated or padded file), every length against the
//! bytes that remain, the checksum over everything, and the serde decoder grows containers only
//! as their elements actually decode; then every invariant localization relies on is checked.

use std::fs;
use std::io::{Read, Write};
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

/// The entries as little-endian bytes (a view on little-endian machines, a copy elsewhere).
fn entry_bytes(entries: &[u32]) -> std::borrow::Cow<'_, [u8]> {
    if cfg!(target_endian = "little") {
        std::borrow::Cow::Borrowed(bytemuck::cast_slice(entries))
    } else {
        std::borrow::Cow::Owned(entries.iter().flat_map(|e| e.to_le_bytes()).collect())
    }
}

impl WaferMap {
    /// The map's description: everything but the index entries, bincode through serde.
    fn description(&self) -> Result<Vec<u8>, MapFileError> {
        bincode::serde::encode_to_vec(self, config()).map_err(|e| MapFileError::Encode(e.to_string()))
    }

    /// Writes the map file, with its `description`, to `out`.
    fn write_to(&self, description: &[u8], out: &mut impl Write) -> std::io::Result<()> {
        let entries = entry_bytes(self.index().entries());
        let meta_len = (description.len() as u64).to_le_bytes();
        let mut crc = crc32fast::Hasher::new();
        for part in [&meta_len[..], description, &entries] {
            crc.update(part);
        }
        let len = (8 + description.len() + entries.len()) as u64;
        out.write_all(&header(len, crc.finalize()))?;
        out.write_all(&meta_len)?;
        out.write_all(description)?;
        out.write_all(&entries)
    }

    /// Reads a map file of `total` bytes from `input`; `path` names it in errors. The entries
    /// are read by `read_entries(buffer, offset in the file)`, which returns their checksum.
    fn read_from(
        input: &mut impl Read,
        total: u64,
        path: &Path,
        read_entries: impl FnOnce(&mut [u32], u64) -> std::io::Result<crc32fast::Hasher>,
    ) -> Result<Self, MapFileError> {
        let path_buf = || path.to_path_buf();
        let io = |source| MapFileError::Io { path: path_buf(), source };
        let decode = |message: String| MapFileError::Decode { path: path_buf(), message };
        let mut head = [0u8; HEADER];
        let got = read_up_to(input, &mut head).map_err(io)?;
        if got < 8 || head[..8] != MAGIC {
            return Err(MapFileError::NotAMapFile { path: path_buf() });
        }
        if got < HEADER {
            return Err(MapFileError::Truncated { path: path_buf(), expected: HEADER as u64, actual: total });
        }
        let word = |r: std::ops::Range<usize>| head[r].iter().rev().fold(0u64, |acc, &b| acc << 8 | b as u64);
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
        let mut crc = crc32fast::Hasher::new();
        let mut meta_len = [0u8; 8];
        if len < 8 {
            return Err(decode(format!("payload of {len} bytes holds no description length")));
        }
        input.read_exact(&mut meta_len).map_err(io)?;
        crc.update(&meta_len);
        let meta_len = u64::from_le_bytes(meta_len);
        let rest = len - 8;
        if meta_len > rest || (rest - meta_len) % 4 != 0 {
            return Err(decode(format!("description of {meta_len} bytes does not fit a payload of {len}")));
        }
        // Both allocations are bounded by the file's own size, checked above.
        let mut description = vec![0u8; meta_len as usize];
        input.read_exact(&mut description).map_err(io)?;
        crc.update(&description);
        let mut entries = vec![0u32; ((rest - meta_len) / 4) as usize];
        crc.combine(&read_entries(&mut entries, HEADER as u64 + 8 + meta_len).map_err(io)?);
        if crc.finalize() != word(20..24) as u32 {
            return Err(MapFileError::Corrupt { path: path_buf() });
        }
        if cfg!(target_endian = "big") {
            entries.iter_mut().for_each(|e| *e = u32::from_le(*e));
        }
        let (mut map, used): (WaferMap, usize) =
            bincode::serde::decode_from_slice(&description, config()).map_err(|e| decode(e.to_string()))?;
        if used != description.len() {
            return Err(decode(format!("{} trailing bytes", description.len() - used)));
        }
        map.set_entries(entries);
        map.check().map_err(decode)?;
        Ok(map)
    }

    /// The map as map-file bytes (header and payload).
    pub fn to_bytes(&self) -> Result<Vec<u8>, MapFileError> {
        let mut out = Vec::new();
        self.write_to(&self.description()?, &mut out).map_err(|e| MapFileError::Encode(e.to_string()))?;
        Ok(out)
    }

    /// A map from map-file bytes; `path` only names the source in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self, MapFileError> {
        Self::read_from(&mut std::io::Cursor::new(bytes), bytes.len() as u64, path, |entries, offset| {
            // read_from has checked that the entries fill the rest of the bytes.
            let from = bytes.get(offset as usize..).unwrap_or_default();
            let dst: &mut [u8] = bytemuck::cast_slice_mut(entries);
            let n = dst.len().min(from.len());
            dst[..n].copy_from_slice(&from[..n]);
            let mut crc = crc32fast::Hasher::new();
            crc.update(&dst[..n]);
            Ok(crc)
        })
    }

    /// Writes the map file.
    pub fn save(&self, path: &Path) -> Result<(), MapFileError> {
        let io = |source| MapFileError::Io { path: path.to_path_buf(), source };
        let description = self.description()?;
        let mut f = std::io::BufWriter::new(fs::File::create(path).map_err(io)?);
        self.write_to(&description, &mut f).map_err(io)?;
        f.flush().map_err(io)
    }

    /// Reads a map file.
    ///
    /// The entries — most of the file — are read in a few parallel pieces straight into place,
    /// each checksummed by its own thread (CRC-32 pieces combine): loading costs about one copy
    /// of the file, spread over the cores.
    pub fn load(path: &Path) -> Result<Self, MapFileError> {
        let io = |source| MapFileError::Io { path: path.to_path_buf(), source };
        let mut f = fs::File::open(path).map_err(io)?;
        let total = f.metadata().map_err(io)?.len();
        let file = f.try_clone().map_err(io)?;
        Self::read_from(&mut f, total, path, |entries, offset| read_in_pieces(&file, entries, offset, 64 << 20))
    }
}

/// Reads `entries` from `file` at `offset` in pieces of at least `min_piece` bytes on parallel
/// threads; their checksum.
#[cfg(unix)]
fn read_in_pieces(
    file: &fs::File,
    entries: &mut [u32],
    offset: u64,
    min_piece: usize,
) -> std::io::Result<crc32fast::Hasher> {
    use std::os::unix::fs::FileExt;
    let bytes: &mut [u8] = bytemuck::cast_slice_mut(entries);
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).min(8);
    // Pieces of at least `min_piece` (a whole number of words): small maps are read in one.
    let piece = bytes.len().div_ceil(threads).max(min_piece).div_ceil(4) * 4;
    let crcs: Vec<std::io::Result<crc32fast::Hasher>> = std::thread::scope(|scope| {
        let handles: Vec<_> = bytes
            .chunks_mut(piece)
            .enumerate()
            .map(|(k, chunk)| {
                scope.spawn(move || {
                    file.read_exact_at(chunk, offset + (k * piece) as u64)?;
                    let mut crc = crc32fast::Hasher::new();
                    crc.update(chunk);
                    Ok(crc)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|_| Err(std::io::Error::other("a reading thread panicked"))))
            .collect()
    });
    let mut crc = crc32fast::Hasher::new();
    for c in crcs {
        crc.combine(&c?);
    }
    Ok(crc)
}

/// Reads `entries` from `file` at `offset`; their checksum.
#[cfg(not(unix))]
fn read_in_pieces(
    file: &fs::File,
    entries: &mut [u32],
    offset: u64,
    _min_piece: usize,
) -> std::io::Result<crc32fast::Hasher> {
    use std::io::{Seek, SeekFrom};
    let mut f = file;
    f.seek(SeekFrom::Start(offset))?;
    let bytes: &mut [u8] = bytemuck::cast_slice_mut(entries);
    f.read_exact(bytes)?;
    let mut crc = crc32fast::Hasher::new();
    crc.update(bytes);
    Ok(crc)
}

/// Reads as much of `buf` as the input holds; returns how much.
fn read_up_to(input: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut got = 0;
    while got < buf.len() {
        match input.read(&mut buf[got..]) {
            Ok(0) => break,
            Ok(n) => got += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(got)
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
        // And through a file, whose entries load in pieces.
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
            proptest::prop_assert_eq!(back.index().entries(), map.index().entries());
            proptest::prop_assert_eq!(back.source(), map.source());
            proptest::prop_assert_eq!(back.to_bytes().unwrap(), bytes);
        }
    }

    #[test]
    fn entries_read_in_pieces_equal_one_read() {
        let words: Vec<u32> = (0..100_003u32).map(|i| i.wrapping_mul(2_654_435_761)).collect();
        let file = std::env::temp_dir().join(format!("waferloc-pieces-{}.bin", std::process::id()));
        let mut bytes = vec![7u8; 13];
        bytes.extend(words.iter().flat_map(|w| w.to_le_bytes()));
        std::fs::write(&file, &bytes).unwrap();
        let f = std::fs::File::open(&file).unwrap();
        let mut back = vec![0u32; words.len()];
        let crc = read_in_pieces(&f, &mut back, 13, 4096).unwrap();
        assert_eq!(back, words);
        assert_eq!(crc.finalize(), crc32fast::hash(&bytes[13..]));
        std::fs::remove_file(&file).ok();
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

//! Large arrays of 4-byte words (`u32`, `f32`, and structs of them) as raw little-endian bytes in
//! binary formats, and as ordinary sequences in human-readable ones.
//!
//! bincode encodes a `Vec<u32>` element by element as varints: the index of a 10,000-tile map
//! (hundreds of millions of entries) then takes tens of seconds to load. As one byte string it
//! is a bounds-checked copy. Hostile lengths are safe: a byte string's length is checked against
//! the input before anything is allocated.

use std::fmt;
use std::marker::PhantomData;

use bytemuck::Pod;
use serde::de::{Error, SeqAccess, Visitor};
use serde::{Deserialize, Deserializer, Serializer};

/// Serializes `v` as raw little-endian bytes (or a sequence for human-readable formats).
pub fn serialize<T: Pod + serde::Serialize, S: Serializer>(v: &[T], s: S) -> Result<S::Ok, S::Error> {
    if s.is_human_readable() {
        return s.collect_seq(v);
    }
    if cfg!(target_endian = "little") {
        s.serialize_bytes(bytemuck::cast_slice(v))
    } else {
        let words: Vec<u32> = bytemuck::cast_slice::<T, u32>(v).iter().map(|w| w.swap_bytes()).collect();
        s.serialize_bytes(bytemuck::cast_slice(&words))
    }
}

/// The inverse of [`serialize`].
pub fn deserialize<'de, T: Pod + Deserialize<'de>, D: Deserializer<'de>>(d: D) -> Result<Vec<T>, D::Error> {
    if d.is_human_readable() {
        return Vec::<T>::deserialize(d);
    }
    d.deserialize_bytes(RawVisitor(PhantomData))
}

struct RawVisitor<T>(PhantomData<T>);

impl<'de, T: Pod + Deserialize<'de>> Visitor<'de> for RawVisitor<T> {
    type Value = Vec<T>;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        write!(f, "a byte string of {}-byte little-endian records", std::mem::size_of::<T>())
    }

    fn visit_bytes<E: Error>(self, bytes: &[u8]) -> Result<Vec<T>, E> {
        let size = std::mem::size_of::<T>();
        if size == 0 || size % 4 != 0 || bytes.len() % size != 0 {
            return Err(E::custom(format!("{} bytes are not a whole number of {size}-byte records", bytes.len())));
        }
        let mut out: Vec<T> = vec![T::zeroed(); bytes.len() / size];
        bytemuck::cast_slice_mut::<T, u8>(&mut out).copy_from_slice(bytes);
        if cfg!(target_endian = "big") {
            for w in bytemuck::cast_slice_mut::<T, u32>(&mut out) {
                *w = w.swap_bytes();
            }
        }
        Ok(out)
    }

    fn visit_byte_buf<E: Error>(self, bytes: Vec<u8>) -> Result<Vec<T>, E> {
        self.visit_bytes(&bytes)
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<T>, A::Error> {
        let mut out = Vec::new();
        while let Some(x) = seq.next_element()? {
            out.push(x);
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    #[derive(serde::Serialize, serde::Deserialize, PartialEq, Debug)]
    struct Holder {
        #[serde(with = "super")]
        words: Vec<u32>,
        #[serde(with = "super")]
        pairs: Vec<[f32; 2]>,
    }

    #[test]
    fn round_trips_in_binary_and_text_and_refuses_ragged_bytes() {
        let h = Holder { words: vec![0, 1, u32::MAX, 0x0102_0304], pairs: vec![[1.5, -2.0], [f32::MAX, 0.0]] };
        let cfg = bincode::config::standard();
        let bytes = bincode::serde::encode_to_vec(&h, cfg).unwrap();
        // Length prefix + 16 raw bytes for the words.
        assert_eq!(&bytes[1..5], &[0, 0, 0, 0]);
        let (back, _): (Holder, usize) = bincode::serde::decode_from_slice(&bytes, cfg).unwrap();
        assert_eq!(back, h);
        let json = serde_json::to_string(&h).unwrap();
        assert!(json.contains("[0,1,4294967295,16909060]"));
        assert_eq!(serde_json::from_str::<Holder>(&json).unwrap(), h);
        // A byte string of 5 bytes is no list of u32.
        let mut ragged = bytes.clone();
        ragged[0] = 5;
        assert!(bincode::serde::decode_from_slice::<Holder, _>(&ragged, cfg).is_err());
    }
}

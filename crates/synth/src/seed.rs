//! Seed derivation: every random stream in the generator comes from the dataset seed through
//! these pure functions, so any part can be regenerated alone and in any order.

/// SplitMix64's finaliser: a bijective, well-mixed 64-bit hash.
pub fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A seed for the part named by `path` (a list of small integers) of the stream `seed`.
pub fn sub_seed(seed: u64, path: &[u64]) -> u64 {
    path.iter().fold(mix(seed), |h, &p| mix(h ^ mix(p)))
}

/// A uniform number in [0, 1) from a seed and two coordinates (for per-pixel noise and textures).
pub fn hash_unit(seed: u64, i: u64, j: u64) -> f64 {
    (mix(mix(seed ^ i) ^ j.rotate_left(32)) >> 11) as f64 / (1u64 << 53) as f64
}

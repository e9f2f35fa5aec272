//! Counter-based random streams.
//!
//! Every draw is keyed by what it is for (a stream tag and indices such as
//! depot, epoch, vehicle, decision), never by how many draws came before in
//! some thread, so results do not depend on scheduling or process layout.

use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;

/// What a stream is for; part of every key.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u64)]
pub enum Stream {
    Placement = 1,
    DepotRates = 2,
    FleetStart = 3,
    Arrivals = 4,
    DecisionOrder = 5,
    /// A policy's own draws (action sampling).
    Policy = 6,
}

/// SplitMix64's finaliser: a bijective, well-mixing step.
#[inline]
pub fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Folds a sequence of words into one key.
#[inline]
pub fn key(parts: &[u64]) -> u64 {
    let mut h = 0x9e37_79b9_7f4a_7c15u64;
    for &p in parts {
        h = mix(h ^ mix(p.wrapping_add(0x632b_e59b_d9b4_e019)));
    }
    h
}

/// The seed of episode `episode` of a run seeded `seed`, whichever world plays it.
pub fn episode_seed(seed: u64, episode: u64) -> u64 {
    key(&[seed, episode])
}

/// A small generator for one keyed stream.
pub fn rng(episode_seed: u64, stream: Stream, a: u64, b: u64) -> Pcg64Mcg {
    let k1 = key(&[episode_seed, stream as u64, a, b]);
    let k2 = mix(k1 ^ 0xd1b5_4a32_d192_ed03);
    Pcg64Mcg::new(((k1 as u128) << 64 | k2 as u128) | 1)
}

/// One uniform draw in [0, 1) from a key, with no generator state.
#[inline]
pub fn uniform(k: u64) -> f64 {
    (mix(k) >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// A uniform index in 0..n from a key (n > 0), by Lemire's multiply-shift.
#[inline]
pub fn index(k: u64, n: usize) -> usize {
    ((mix(k) as u128 * n as u128) >> 64) as usize
}

/// Seed a generator from a plain u64 where a stream needs no key (tests).
pub fn from_seed(seed: u64) -> Pcg64Mcg {
    Pcg64Mcg::seed_from_u64(seed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_differ_by_every_part_and_order() {
        let a = key(&[1, 2, 3]);
        assert_ne!(a, key(&[1, 2, 4]));
        assert_ne!(a, key(&[2, 1, 3]));
        assert_ne!(a, key(&[1, 2]));
        assert_eq!(a, key(&[1, 2, 3]));
    }

    #[test]
    fn index_is_roughly_uniform() {
        let mut counts = [0u32; 5];
        for i in 0..50_000u64 {
            counts[index(key(&[7, i]), 5)] += 1;
        }
        for c in counts {
            assert!((9_500..10_500).contains(&c), "{counts:?}");
        }
        for i in 0..1000u64 {
            let u = uniform(i);
            assert!((0.0..1.0).contains(&u));
        }
    }
}

//! Random draws as pure functions of what they are for: `(seed, purpose,
//! who, tick)` hashed by SplitMix64's mixer. Two draws with any key part
//! different are independent for every practical purpose, and a draw is
//! the same whoever makes it, whenever.

/// What a draw decides; part of its key.
#[derive(Debug, Clone, Copy)]
#[repr(u64)]
pub(crate) enum Purpose {
    Loss = 1,
    Delay = 2,
    Burst = 3,
    NeighbourNoise = 4,
    ObstacleNoise = 5,
    Miss = 6,
}

fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// 64 random bits for `(seed, purpose, who, tick)`.
pub(crate) fn bits(seed: u64, purpose: Purpose, who: u64, tick: u64) -> u64 {
    mix(mix(mix(seed ^ (purpose as u64).wrapping_mul(0xD6E8_FEB8_6659_FD93)) ^ who) ^ tick)
}

/// A uniform number in `[0, 1)`.
pub(crate) fn unit(seed: u64, purpose: Purpose, who: u64, tick: u64) -> f64 {
    (bits(seed, purpose, who, tick) >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Two independent standard normal numbers (Box-Muller).
pub(crate) fn normal_pair(seed: u64, purpose: Purpose, who: u64, tick: u64) -> (f64, f64) {
    let b = bits(seed, purpose, who, tick);
    let u1 = ((b >> 11) as f64 + 1.0) * (1.0 / ((1u64 << 53) as f64 + 1.0));
    let u2 = (mix(b) >> 11) as f64 * (1.0 / (1u64 << 53) as f64);
    let r = (-2.0 * u1.ln()).sqrt();
    let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
    (r * c, r * s)
}

/// A whole number drawn uniformly from `lo..=hi`.
pub(crate) fn between(seed: u64, purpose: Purpose, who: u64, tick: u64, lo: u32, hi: u32) -> u32 {
    if lo >= hi {
        return lo;
    }
    let span = u64::from(hi - lo) + 1;
    lo + (bits(seed, purpose, who, tick) % span) as u32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_are_uniform_and_normal_enough() {
        let n = 200_000u64;
        let mean = (0..n).map(|t| unit(7, Purpose::Loss, 3, t)).sum::<f64>() / n as f64;
        assert!((mean - 0.5).abs() < 0.005, "{mean}");
        let (mut s, mut s2) = (0.0, 0.0);
        for t in 0..n {
            let (a, b) = normal_pair(7, Purpose::NeighbourNoise, 3, t);
            s += a + b;
            s2 += a * a + b * b;
        }
        let m = s / (2 * n) as f64;
        let var = s2 / (2 * n) as f64 - m * m;
        assert!(m.abs() < 0.01 && (var - 1.0).abs() < 0.02, "{m} {var}");
        let mut counts = [0u32; 4];
        for t in 0..n {
            counts[(between(1, Purpose::Delay, 9, t, 2, 5) - 2) as usize] += 1;
        }
        assert!(counts.iter().all(|&c| (c as f64 - n as f64 / 4.0).abs() < n as f64 * 0.01), "{counts:?}");
    }

    #[test]
    fn a_different_key_part_gives_a_different_draw() {
        let base = bits(1, Purpose::Loss, 2, 3);
        assert_ne!(base, bits(2, Purpose::Loss, 2, 3));
        assert_ne!(base, bits(1, Purpose::Delay, 2, 3));
        assert_ne!(base, bits(1, Purpose::Loss, 3, 3));
        assert_ne!(base, bits(1, Purpose::Loss, 2, 4));
        assert_eq!(base, bits(1, Purpose::Loss, 2, 3));
    }
}

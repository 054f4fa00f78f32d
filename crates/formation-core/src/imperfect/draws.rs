//! Random draws as pure functions of what they are for: `(seed, purpose,
//! who, tick)` hashed by SplitMix64's mixer (once per key and purpose, once
//! per draw). Two draws with any key part
//! different are independent for every practical purpose, and a draw is
//! the same whoever makes it, whenever.

/// What a draw decides; part of its key.
#[derive(Debug, Clone, Copy)]
#[repr(u64)]
pub(crate) enum Purpose {
    /// A message: its loss, burst state and delay.
    Message = 1,
    /// A sensed obstacle: whether it is missed, and its point's noise.
    Obstacle = 2,
    /// A message's noise.
    Noise = 3,
}

fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// 64 random bits for `(seed, purpose, who, tick)`.
#[cfg(test)]
pub(crate) fn bits(seed: u64, purpose: Purpose, who: u64, tick: u64) -> u64 {
    Key::new(seed, purpose).at(who, tick)
}

/// A seed and a purpose, mixed once: what the draws of a step share.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Key(u64);

impl Key {
    pub fn new(seed: u64, purpose: Purpose) -> Key {
        Key(mix(seed ^ (purpose as u64).wrapping_mul(0xD6E8_FEB8_6659_FD93)))
    }

    /// 64 random bits for `(who, tick)`: one mix of the key with both,
    /// each spread by its own odd multiplier first.
    #[inline]
    pub fn at(self, who: u64, tick: u64) -> u64 {
        mix(self.0 ^ who.wrapping_mul(0x9E6C_63D0_676A_9A99) ^ tick.wrapping_mul(0xD1B5_4A32_D192_ED03))
    }
}

/// Another 64 bits from `bits`, independent of it and of the `n`th for
/// another `n`: the second and later draws of one key.
#[inline]
pub(crate) fn next(bits: u64, n: u64) -> u64 {
    mix(bits ^ n.wrapping_mul(0xA076_1D64_78BD_642F))
}

/// `bits` as a uniform number in `[0, 1)`.
#[inline]
pub(crate) fn unit_of(bits: u64) -> f64 {
    (bits >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Two independent standard normal numbers from `bits` (the ziggurat),
/// one from each half.
#[inline(always)]
pub(crate) fn normal_pair_of(b: u64) -> (f64, f64) {
    use super::ziggurat::normal_of_half;
    (normal_of_half(b as u32, b, 0x1000), normal_of_half((b >> 32) as u32, b, 0x1001))
}

/// A whole number from the top 16 bits of `bits`, uniform in `lo..=hi`
/// (`hi - lo` at most a few hundred): the 16 bits times the span, its
/// high half, with no division (Lemire). In 64 bits throughout, so that
/// lanes of it need no narrowing.
#[inline(always)]
pub(crate) fn top16_between(bits: u64, lo: u64, hi: u64) -> u64 {
    lo + (((bits >> 48) * (hi - lo + 1)) >> 16)
}

/// A uniform number in `[0, 1)`.
#[cfg(test)]
pub(crate) fn unit(seed: u64, purpose: Purpose, who: u64, tick: u64) -> f64 {
    unit_of(bits(seed, purpose, who, tick))
}

/// Two independent standard normal numbers.
#[cfg(test)]
pub(crate) fn normal_pair(seed: u64, purpose: Purpose, who: u64, tick: u64) -> (f64, f64) {
    normal_pair_of(bits(seed, purpose, who, tick))
}

/// A whole number drawn uniformly from `lo..=hi`.
#[cfg(test)]
pub(crate) fn between(seed: u64, purpose: Purpose, who: u64, tick: u64, lo: u64, hi: u64) -> u64 {
    top16_between(bits(seed, purpose, who, tick), lo, hi)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_are_uniform_and_normal_enough() {
        let n = 200_000u64;
        let mean = (0..n).map(|t| unit(7, Purpose::Message, 3, t)).sum::<f64>() / n as f64;
        assert!((mean - 0.5).abs() < 0.005, "{mean}");
        let (mut s, mut s2) = (0.0, 0.0);
        for t in 0..n {
            let (a, b) = normal_pair(7, Purpose::Obstacle, 3, t);
            s += a + b;
            s2 += a * a + b * b;
        }
        let m = s / (2 * n) as f64;
        let var = s2 / (2 * n) as f64 - m * m;
        assert!(m.abs() < 0.01 && (var - 1.0).abs() < 0.02, "{m} {var}");
        let mut counts = [0u32; 4];
        for t in 0..n {
            counts[(between(1, Purpose::Message, 9, t, 2, 5) - 2) as usize] += 1;
        }
        assert!(counts.iter().all(|&c| (c as f64 - n as f64 / 4.0).abs() < n as f64 * 0.01), "{counts:?}");
    }

    #[test]
    fn a_different_key_part_gives_a_different_draw() {
        let base = bits(1, Purpose::Message, 2, 3);
        assert_ne!(base, bits(2, Purpose::Message, 2, 3));
        assert_ne!(base, bits(1, Purpose::Obstacle, 2, 3));
        assert_ne!(base, bits(1, Purpose::Message, 3, 3));
        assert_ne!(base, bits(1, Purpose::Message, 2, 4));
        assert_eq!(base, bits(1, Purpose::Message, 2, 3));
        assert_ne!(next(base, 1), next(base, 2));
    }
}

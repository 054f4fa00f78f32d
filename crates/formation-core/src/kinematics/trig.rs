//! Sines and cosines without branches or calls, so that they vectorise.

use std::f64::consts::FRAC_2_PI;

use super::lanes::Lane;

/// `(sin, cos)` of `θ + d` from `cos θ` and `sin θ` by the angle-addition
/// formulas, with the Taylor series of `sin d` and `cos d` to the terms in
/// `d^11` and `d^10`, and whether `|d| < 1/8`, where their truncation is
/// below 1e-17. `vehicle::turned` is this, with libm-free `sin_cos` for
/// larger turns.
#[inline(always)]
pub(crate) fn small_turn<T: Lane>(c0: T, s0: T, d: T) -> (T::Mask, T, T) {
    let one = T::splat(1.0);
    let d2 = d * d;
    let mut sd = one;
    for q in [110.0, 72.0, 42.0, 20.0, 6.0] {
        sd = one - d2 * (1.0 / q) * sd;
    }
    let sd = d * sd;
    let mut cd = one;
    for q in [90.0, 56.0, 30.0, 12.0, 2.0] {
        cd = one - d2 * (1.0 / q) * cd;
    }
    (d.abs().lt(T::splat(0.125)), s0 * cd + c0 * sd, c0 * cd - s0 * sd)
}

/// `π/2` in two parts: the first with its low 33 bits zero, so that `k`
/// times it is exact for the small `k` of an angle in `[-π, π]`.
const PIO2_HI: f64 = 1.570_796_326_734_125_6;
const PIO2_LO: f64 = 6.077_100_506_506_192e-11;
/// Adding and subtracting it rounds a double of magnitude below 2^51 to an
/// integer (ties to even), with no conversion instruction.
const ROUNDER: f64 = 6_755_399_441_055_744.0;

/// `(sin θ, cos θ)` for `θ` in `[-π, π]`, within 2 ulp of libm's, with no
/// branch and no call, so that it vectorises: the nearest multiple `k` of
/// `π/2` is taken off, the remainder `r` (|r| ≤ π/4) goes through the
/// Taylor series of sin and cos to the terms in `r^17` and `r^18` (the
/// next terms are below 1e-19), and the quadrant picks and signs them.
#[inline(always)]
pub(crate) fn sin_cos<T: Lane>(theta: T) -> (T, T) {
    let one = T::splat(1.0);
    let k = (theta * FRAC_2_PI + ROUNDER) - ROUNDER;
    let r = (theta - k * PIO2_HI) - k * PIO2_LO;
    let r2 = r * r;
    // Horner from the highest term, each factor a product by the
    // reciprocal: r (1 - r²/(2·3) (1 - r²/(4·5) (…))) and the like for cos.
    let mut sr = one;
    for q in [272.0, 210.0, 156.0, 110.0, 72.0, 42.0, 20.0, 6.0] {
        sr = one - r2 * (1.0 / q) * sr;
    }
    let sr = r * sr;
    let mut cr = one;
    for q in [306.0, 240.0, 182.0, 132.0, 90.0, 56.0, 30.0, 12.0, 2.0] {
        cr = one - r2 * (1.0 / q) * cr;
    }
    // k is -2, -1, 0, 1 or 2: sin and cos of r + kπ/2.
    let (k0, k1, km1) = (k.eq(T::splat(0.0)), k.eq(one), k.eq(-one));
    let sin = T::select(k0, sr, T::select(k1, cr, T::select(km1, -cr, -sr)));
    let cos = T::select(k0, cr, T::select(k1, -sr, T::select(km1, sr, -cr)));
    (sin, cos)
}

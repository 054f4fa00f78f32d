//! The one place where nalgebra's vectors meet parry's (glam) vectors, plus
//! small angle helpers shared by the core.

use std::f64::consts::{PI, TAU};

/// A 2-D vector or point in world coordinates (metres, or the paper's units).
pub type Vec2 = nalgebra::Vector2<f64>;

/// The vector type parry2d-f64 uses.
pub(crate) type PVec2 = parry2d_f64::math::Vector;

#[inline]
pub(crate) fn to_parry(v: Vec2) -> PVec2 {
    PVec2::new(v.x, v.y)
}

#[inline]
pub(crate) fn from_parry(v: PVec2) -> Vec2 {
    Vec2::new(v.x, v.y)
}

/// Wraps an angle into `(-π, π]`.
#[inline]
pub fn wrap_angle(a: f64) -> f64 {
    // In range already: unchanged, to the bit (the remainder below would
    // move a negative angle by an ulp).
    if a > -PI && a <= PI {
        return a;
    }
    let w = a.rem_euclid(TAU);
    if w > PI {
        w - TAU
    } else {
        w
    }
}

/// True when every component is finite.
#[inline]
pub fn is_finite(v: Vec2) -> bool {
    v.x.is_finite() && v.y.is_finite()
}

/// The 2-D cross product (z component of `a × b`).
#[inline]
pub fn cross(a: Vec2, b: Vec2) -> f64 {
    a.x * b.y - a.y * b.x
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_angle_lands_in_half_open_interval() {
        for &(a, w) in
            &[(0.0, 0.0), (PI, PI), (-PI, PI), (3.0 * PI, PI), (1.5 * PI, -0.5 * PI), (-1.5 * PI, 0.5 * PI), (TAU, 0.0)]
        {
            assert!((wrap_angle(a) - w).abs() < 1e-12, "wrap({a}) = {} not {w}", wrap_angle(a));
        }
    }
}

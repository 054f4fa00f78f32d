//! The artificial-potential forces of the model (eq. 8-28), as pure functions
//! of handle points and velocities, and the per-vehicle breakdown that the
//! edges show.

use super::geometry::Vec2;

/// What acted on one vehicle during the last step, all at its handle point.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ForceBreakdown {
    /// `F_VL` (zero for vehicles with no leader link).
    pub leader: Vec2,
    /// `F_IV`, summed over the neighbour set.
    pub neighbours: Vec2,
    /// `F_OB` as sensed, before the rotation.
    pub obstacles: Vec2,
    /// `F_OB` after the rotation towards the leader (equal to `obstacles`
    /// when the rotation is off). With the other vehicles' push turned
    /// with it (`gains.vehicle_rotation`), the rotation of `obstacles +
    /// vehicles`.
    pub obstacles_rotated: Vec2,
    /// `F_V`, the other vehicles' push (zero when it is off).
    /// The control is `clip(leader + neighbours + obstacles_rotated +
    /// vehicles + damping)`, without `vehicles` when it is turned with the
    /// obstacle force, as it is then inside `obstacles_rotated`.
    pub vehicles: Vec2,
    /// `F_D`, opposing the handle point's velocity.
    pub damping: Vec2,
    /// The clipped control `u`, the commanded handle-point acceleration.
    pub control: Vec2,
    /// Body force `F = m a` along the heading.
    pub force: f64,
    /// Body torque `τ = J α`.
    pub torque: f64,
    /// How many obstacles were within the sensing range.
    pub obstacles_sensed: u32,
}

/// `F_D = -k_f ḣ / sqrt(1 + |ḣ|)` (eq. 25, sign resolved).
#[inline(always)]
pub fn damping(k_f: f64, hdot: Vec2) -> Vec2 {
    -k_f * hdot * (1.0 / (1.0 + hdot.norm()).sqrt())
}

/// Component-wise clip into `[-λ, λ]` (eq. 28).
#[inline(always)]
pub fn clip(u: Vec2, lambda: f64) -> Vec2 {
    Vec2::new(u.x.clamp(-lambda, lambda), u.y.clamp(-lambda, lambda))
}

/// Turns `f` halfway towards the direction of `towards`, along the shorter
/// arc, keeping `|f|` (eq. 17-21, resolved: `θ_new = θ_OB + wrap(θ_VL - θ_OB) / 2`).
/// A zero `f` or a zero `towards` leaves `f` as it is.
///
/// The halfway direction on the shorter arc is the bisector of the two unit
/// vectors, so no angles are needed; exactly opposite directions (a wrap of
/// +π) turn `f` a quarter counter-clockwise.
#[inline]
pub fn rotate_halfway(f: Vec2, towards: Vec2) -> Vec2 {
    let magnitude = f.norm();
    let t = towards.norm();
    if magnitude == 0.0 || t == 0.0 {
        return f;
    }
    // Products with reciprocals: one division each, not one a component.
    let a = f * (1.0 / magnitude);
    let sum = a + towards * (1.0 / t);
    let n2 = sum.norm_squared();
    let dir = if n2 > 1e-24 { sum * (1.0 / n2.sqrt()) } else { Vec2::new(-a.y, a.x) };
    dir * magnitude
}

/// Distances below this are treated as this, so that a handle point lying
/// exactly on an obstacle's boundary gets a large, finite push.
pub const MIN_OBSTACLE_DISTANCE: f64 = 1.0e-6;

/// The repulsion `k_OB d / |d|²` of one obstacle whose closest point is `c`.
/// `inside` says that `h` lies within the obstacle; the force then points
/// towards `c`, out of the obstacle. `fallback` is a direction to use when
/// `h` is exactly on the boundary.
#[inline]
pub fn obstacle_repulsion(k_ob: f64, h: Vec2, c: Vec2, inside: bool, fallback: Vec2) -> Vec2 {
    let mut d = if inside { c - h } else { h - c };
    let mut n2 = d.norm_squared();
    if n2 < MIN_OBSTACLE_DISTANCE * MIN_OBSTACLE_DISTANCE {
        let f2 = fallback.norm_squared();
        d = if f2 > 0.0 { fallback / f2.sqrt() } else { Vec2::new(1.0, 0.0) } * MIN_OBSTACLE_DISTANCE;
        n2 = MIN_OBSTACLE_DISTANCE * MIN_OBSTACLE_DISTANCE;
    }
    k_ob * d / n2
}

/// Beyond the paper: the push on a vehicle whose handle point is `h`
/// from the body of another vehicle, a disc of radius `r` around its axle
/// centre `c`, by the obstacle law: `k_vv d / |d|²` with `d` from the
/// nearest point of that disc to `h`; nothing when that point is farther
/// than `range`. A handle point inside the other body is pushed out along
/// `h - c`, as from an obstacle it is inside.
#[inline]
pub fn vehicle_repulsion(k_vv: f64, h: Vec2, c: Vec2, r: f64, range: f64) -> Option<Vec2> {
    let away = h - c;
    // Most pairs the search gives are out of range: no square root for them.
    let reach = range + r;
    if away.norm_squared() > reach * reach {
        return None;
    }
    let dist = away.norm();
    if dist - r > range {
        return None;
    }
    let gap = dist - r;
    if gap >= MIN_OBSTACLE_DISTANCE {
        // Outside: `d = away (gap / dist)`, so `k d / |d|²` is
        // `k away / (dist gap)`, one division.
        return Some(away * (k_vv / (dist * gap)));
    }
    let inside = dist <= r;
    // The nearest point of the disc (for a point inside, the rim point
    // beyond it); at the very centre, no direction is better than another.
    let nearest = if dist > 0.0 { c + away * (r / dist) } else { c + Vec2::new(r, 0.0) };
    Some(obstacle_repulsion(k_vv, h, nearest, inside, away))
}

#[cfg(test)]
mod tests {
    use super::super::geometry::wrap_angle;
    use super::*;
    use proptest::prelude::*;
    use std::f64::consts::PI;

    fn angle(v: Vec2) -> f64 {
        v.y.atan2(v.x)
    }

    proptest! {
        /// The rotated force keeps its length, lies on the shorter arc between
        /// the obstacle force and the leader direction, and halves that arc.
        #[test]
        fn rotation_takes_the_shorter_arc(
            a in -PI..PI, b in -PI..PI, m in 1e-3f64..1e3, n in 1e-3f64..1e3,
        ) {
            let f = Vec2::new(a.cos(), a.sin()) * m;
            let t = Vec2::new(b.cos(), b.sin()) * n;
            let r = rotate_halfway(f, t);
            prop_assert!((r.norm() - m).abs() <= 1e-9 * m);
            let arc = wrap_angle(b - a);
            prop_assume!(arc.abs() < PI - 1e-9);
            let from_f = wrap_angle(angle(r) - a);
            prop_assert!((from_f - arc / 2.0).abs() < 1e-9, "turned {from_f}, arc {arc}");
            // Strictly between the two directions: never beyond either end.
            prop_assert!(from_f.abs() <= arc.abs() / 2.0 + 1e-9);
            prop_assert!(from_f * arc >= -1e-12);
        }
    }

    proptest! {
        /// Anywhere in range, the push is the obstacle law from the nearest
        /// point of the other body's rim.
        #[test]
        fn the_push_is_the_obstacle_law_from_the_rim(x in -4.0f64..4.0, y in -4.0f64..4.0, r in 0.0f64..1.0, k in 0.1f64..10.0) {
            let (h, c) = (Vec2::new(x, y), Vec2::new(0.0, 0.0));
            let dist = h.norm();
            prop_assume!(dist > 1e-9);
            let got = vehicle_repulsion(k, h, c, r, 3.0);
            if dist - r > 3.0 {
                prop_assert!(got.is_none());
            } else {
                let rim = h * (r / dist);
                let want = obstacle_repulsion(k, h, rim, dist <= r, h);
                let got = got.unwrap();
                prop_assert!((got - want).norm() <= 1e-12 * want.norm(), "{got:?} against {want:?}");
            }
        }
    }

    #[test]
    fn another_vehicle_pushes_like_an_obstacle_at_its_rim() {
        let c = Vec2::new(0.0, 0.0);
        // 1.5 from the rim of a body of radius 0.5: k/1.5 straight out.
        let f = vehicle_repulsion(2.0, Vec2::new(2.0, 0.0), c, 0.5, 3.0).unwrap();
        assert!((f - Vec2::new(2.0 / 1.5, 0.0)).norm() < 1e-15, "{f:?}");
        // The same as an obstacle whose closest point is that rim point.
        let rim = obstacle_repulsion(2.0, Vec2::new(2.0, 0.0), Vec2::new(0.5, 0.0), false, Vec2::new(1.0, 0.0));
        assert!((f - rim).norm() < 1e-15, "{f:?} against {rim:?}");
        // Beyond the range, nothing; at it, something.
        assert!(vehicle_repulsion(2.0, Vec2::new(3.6, 0.0), c, 0.5, 3.0).is_none());
        assert!(vehicle_repulsion(2.0, Vec2::new(0.0, 3.5), c, 0.5, 3.0).is_some());
        // Inside the other body: out, along h - c, never towards its centre.
        let f = vehicle_repulsion(1.0, Vec2::new(0.0, 0.2), c, 0.5, 3.0).unwrap();
        assert!(f.y > 0.0 && f.x.abs() < 1e-12, "{f:?}");
        // At its centre: a push of the capped size, not a NaN.
        let f = vehicle_repulsion(1.0, c, c, 0.5, 3.0).unwrap();
        assert!(f.x.is_finite() && f.y.is_finite() && f.norm() > 0.0, "{f:?}");
    }

    #[test]
    fn rotation_in_every_quadrant() {
        // (obstacle force direction, leader direction, expected result), degrees.
        let cases = [
            (-90.0, 45.0, -22.5),
            (0.0, 90.0, 45.0),
            (90.0, 180.0, 135.0),
            (180.0, -90.0, -135.0),
            (-90.0, 0.0, -45.0),
            (170.0, -170.0, 180.0),
            (-170.0, 170.0, 180.0),
            (10.0, -80.0, -35.0),
            (0.0, 180.0, 90.0),
        ];
        for (f_deg, t_deg, want_deg) in cases {
            let f: f64 = f_deg * PI / 180.0;
            let t: f64 = t_deg * PI / 180.0;
            let r = rotate_halfway(Vec2::new(f.cos(), f.sin()) * 2.0, Vec2::new(t.cos(), t.sin()));
            let got = angle(r) * 180.0 / PI;
            assert!(
                wrap_angle((got - want_deg) * PI / 180.0).abs() < 1e-9,
                "{f_deg} towards {t_deg}: {got}, want {want_deg}"
            );
        }
    }

    #[test]
    fn zero_inputs_are_no_ops() {
        assert_eq!(rotate_halfway(Vec2::zeros(), Vec2::new(1.0, 0.0)), Vec2::zeros());
        let f = Vec2::new(0.3, -0.2);
        assert_eq!(rotate_halfway(f, Vec2::zeros()), f);
    }

    #[test]
    fn damping_opposes_velocity() {
        let v = Vec2::new(3.0, 0.0);
        let d = damping(0.2, v);
        assert!((d.x + 0.2 * 3.0 / 2.0).abs() < 1e-15 && d.y == 0.0);
    }

    #[test]
    fn repulsion_points_away_outside_and_out_inside() {
        let h = Vec2::new(2.0, 0.0);
        let c = Vec2::new(1.0, 0.0);
        let f = obstacle_repulsion(1.0, h, c, false, Vec2::zeros());
        assert!((f - Vec2::new(1.0, 0.0)).norm() < 1e-15);
        // Inside: the closest boundary point is at +x, so the push is +x.
        let f = obstacle_repulsion(1.0, Vec2::new(0.5, 0.0), c, true, Vec2::zeros());
        assert!(f.x > 0.0 && (f.norm() - 2.0).abs() < 1e-12);
        let f = obstacle_repulsion(1.0, c, c, false, Vec2::new(0.0, 3.0));
        assert!(f.y > 0.0 && crate::geometry::is_finite(f));
    }
}

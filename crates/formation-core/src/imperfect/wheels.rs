//! A differential drive under the model's unicycle. The step's dynamics
//! give the speed and turn rate the controller asks for at the end of the
//! step; the wheels get there as they can:
//!
//! 1. the command as wheel speeds: `v ∓ ω b / 2` (left, right);
//! 2. the lag: each wheel covers `1 - e^(-dt/τ)` of the way from the speed
//!    it had to its command (all of it with `τ = 0`);
//! 3. the limit: if either wheel would be faster than `max_wheel_speed`,
//!    both are scaled by the same factor, which keeps the turn's curvature
//!    `ω / v` and brings the faster wheel to the limit;
//! 4. the vehicle moves over the step on the arc of the mean of its
//!    velocities before and after, and goes on from the wheels' speeds.
//!
//! When the wheels do what was asked (no lag, no limit reached) the step's
//! own integration stands, to the bit.

use super::ActuationParameters;
use crate::geometry::wrap_angle;
use crate::kinematics::{sin_cos, Kinematics};
use crate::vehicle::VehicleState;

/// The wheel speeds (left, right) of a body moving at `v`, turning at `omega`.
pub fn wheel_speeds(v: f64, omega: f64, wheel_base: f64) -> (f64, f64) {
    let half = 0.5 * omega * wheel_base;
    (v - half, v + half)
}

/// What the wheels make of the commanded `(v, omega)`, from the wheel
/// speeds of `(v0, omega0)`.
pub fn actuate(a: &ActuationParameters, dt: f64, from: (f64, f64), asked: (f64, f64)) -> (f64, f64) {
    actuate_with(a, lag_share(a, dt), from, asked)
}

/// The share of the way to its command a wheel covers in a step.
fn lag_share(a: &ActuationParameters, dt: f64) -> f64 {
    if a.lag > 0.0 {
        -(-dt / a.lag).exp_m1()
    } else {
        1.0
    }
}

fn actuate_with(a: &ActuationParameters, k: f64, (v0, omega0): (f64, f64), (v, omega): (f64, f64)) -> (f64, f64) {
    let b = a.wheel_base;
    let (lc, rc) = wheel_speeds(v, omega, b);
    let (mut l, mut r) = if a.lag > 0.0 {
        let (l0, r0) = wheel_speeds(v0, omega0, b);
        (l0 + (lc - l0) * k, r0 + (rc - r0) * k)
    } else {
        (lc, rc)
    };
    let fastest = l.abs().max(r.abs());
    match a.max_wheel_speed {
        Some(max) if fastest > max => {
            let s = max / fastest;
            (l, r) = (l * s, r * s);
        }
        // As asked: the command itself, to the bit.
        _ if a.lag == 0.0 => return (v, omega),
        _ => {}
    }
    (0.5 * (l + r), (r - l) / b)
}

/// Puts the wheels between `now` and `next` for every vehicle `moving`
/// says integrates.
pub(crate) fn apply(a: &ActuationParameters, dt: f64, l: f64, now: &Kinematics, next: &mut Kinematics, moving: &[u8]) {
    let k = lag_share(a, dt);
    for (i, &m) in moving.iter().enumerate() {
        if m == 0 {
            continue;
        }
        let asked = (next.speed[i], next.omega[i]);
        let (v, omega) = actuate_with(a, k, (now.speed[i], now.omega[i]), asked);
        if (v, omega) == asked {
            continue;
        }
        let (x, y, theta0) = (now.x[i], now.y[i], now.theta[i]);
        let (c0, s0) = (now.cos[i], now.sin[i]);
        let (vm, wm) = (0.5 * (now.speed[i] + v), 0.5 * (now.omega[i] + omega));
        let turn = wm * dt;
        let (dx, dy, s1, c1) = arc(theta0, c0, s0, vm * dt, turn);
        let theta = wrap_angle(theta0 + turn);
        next.set(i, VehicleState { x: x + dx, y: y + dy, theta, speed: v, omega }, c1, s1, l);
    }
}

/// The move along an arc of length `length` that turns by `turn`, from
/// heading `theta0` (`c0`, `s0` its cosine and sine): `(dx, dy)` and the
/// sine and cosine of the heading after. The chord is `length sin(h) / h`
/// along the heading turned by half the turn, `h`. While the turn is
/// small, the sine and cosine of `h` come from their series (to `h⁹` and
/// `h⁸`: below 1e-17 for `|h| < 1/16`), and the whole turn's from the
/// double angle.
fn arc(theta0: f64, c0: f64, s0: f64, length: f64, turn: f64) -> (f64, f64, f64, f64) {
    let h = 0.5 * turn;
    if h.abs() < 0.0625 {
        let h2 = h * h;
        let sinc =
            1.0 - h2 * (1.0 / 6.0) * (1.0 - h2 * (1.0 / 20.0) * (1.0 - h2 * (1.0 / 42.0) * (1.0 - h2 * (1.0 / 72.0))));
        let cd = 1.0 - h2 * 0.5 * (1.0 - h2 * (1.0 / 12.0) * (1.0 - h2 * (1.0 / 30.0) * (1.0 - h2 * (1.0 / 56.0))));
        let sd = h * sinc;
        let (sh, ch) = (s0 * cd + c0 * sd, c0 * cd - s0 * sd);
        let (c2, s2) = (cd * cd - sd * sd, 2.0 * sd * cd);
        let chord = length * sinc;
        (chord * ch, chord * sh, s0 * c2 + c0 * s2, c0 * c2 - s0 * s2)
    } else {
        let (sh, ch) = (theta0 + h).sin_cos();
        let chord = length * h.sin() / h;
        let (s1, c1) = sin_cos(wrap_angle(theta0 + turn));
        (chord * ch, chord * sh, s1, c1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_limit_keeps_the_curvature_and_brings_the_faster_wheel_to_it() {
        let a = ActuationParameters { wheel_base: 0.5, max_wheel_speed: Some(1.0), lag: 0.0 };
        let (v, w) = actuate(&a, 0.1, (0.0, 0.0), (2.0, 2.0));
        assert!((w / v - 1.0).abs() < 1e-12);
        let (l, r) = wheel_speeds(v, w, 0.5);
        assert!((l.abs().max(r.abs()) - 1.0).abs() < 1e-12, "{l} {r}");
        // Within the limit: as asked.
        assert_eq!(actuate(&a, 0.1, (0.0, 0.0), (0.5, 0.2)), (0.5, 0.2));
    }

    #[test]
    fn a_small_turn_by_its_series_is_the_arc() {
        for (theta0, turn) in [(0.3, 0.01), (-2.9, -0.124), (3.1, 0.1249), (1.0, 1e-9), (-0.7, 0.0)] {
            let (s0, c0) = f64::sin_cos(theta0);
            let (dx, dy, s1, c1) = arc(theta0, c0, s0, 2.0, turn);
            // The chord by libm.
            let h: f64 = 0.5 * turn;
            let chord = if h == 0.0 { 2.0 } else { 2.0 * h.sin() / h };
            let (sh, ch) = (theta0 + h).sin_cos();
            let (s, c) = (theta0 + turn).sin_cos();
            for (got, want) in [(dx, chord * ch), (dy, chord * sh), (s1, s), (c1, c)] {
                assert!((got - want).abs() < 4e-16 * want.abs().max(1.0), "{theta0} {turn}: {got} against {want}");
            }
        }
    }

    #[test]
    fn the_lag_covers_its_share_of_the_way() {
        let a = ActuationParameters { wheel_base: 0.5, max_wheel_speed: None, lag: 0.1 };
        let (v, _) = actuate(&a, 0.1, (0.0, 0.0), (1.0, 0.0));
        assert!((v - (1.0 - (-1.0f64).exp())).abs() < 1e-12, "{v}");
    }
}

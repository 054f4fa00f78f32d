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
use crate::kinematics::{sin_cos, small_turn, Kinematics};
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
        // The arc's chord: `vm dt sin(h) / h` along the heading turned by
        // half the turn, `h`; by the series while the turn is small.
        let h = 0.5 * turn;
        let (small, sh, ch) = small_turn::<f64>(c0, s0, h);
        let (small_full, s1, c1) = small_turn::<f64>(c0, s0, turn);
        let (dx, dy, s1, c1) = if small && small_full {
            let h2 = h * h;
            let sinc = 1.0 - h2 * (1.0 / 6.0) * (1.0 - h2 * (1.0 / 20.0) * (1.0 - h2 * (1.0 / 42.0)));
            let chord = vm * dt * sinc;
            (chord * ch, chord * sh, s1, c1)
        } else {
            let (sh, ch) = (theta0 + h).sin_cos();
            let chord = vm * dt * h.sin() / h;
            let (s1, c1) = sin_cos(wrap_angle(theta0 + turn));
            (chord * ch, chord * sh, s1, c1)
        };
        let theta = wrap_angle(theta0 + turn);
        next.set(i, VehicleState { x: x + dx, y: y + dy, theta, speed: v, omega }, c1, s1, l);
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
    fn the_lag_covers_its_share_of_the_way() {
        let a = ActuationParameters { wheel_base: 0.5, max_wheel_speed: None, lag: 0.1 };
        let (v, _) = actuate(&a, 0.1, (0.0, 0.0), (1.0, 0.0));
        assert!((v - (1.0 - (-1.0f64).exp())).abs() < 1e-12, "{v}");
    }
}

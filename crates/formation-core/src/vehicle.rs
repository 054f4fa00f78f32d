//! The unicycle: its state, its handle point, the feedback linearisation that
//! makes the handle point a double integrator, and one RK4 step with the
//! control held over the step.

use super::geometry::{wrap_angle, Vec2};
use super::kinematics::{sin_cos, small_turn};

/// The state `x = (q_x, q_y, θ, p, ω)` of one vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleState {
    /// Axle centre, units.
    pub x: f64,
    /// The axle centre's `y`, units.
    pub y: f64,
    /// Heading, radians, kept in `(-π, π]`.
    pub theta: f64,
    /// Linear speed `p`, units/s.
    pub speed: f64,
    /// Angular rate `ω`, rad/s.
    pub omega: f64,
}

impl VehicleState {
    /// A vehicle standing still at `(x, y)` facing `theta`.
    pub fn at_rest(x: f64, y: f64, theta: f64) -> Self {
        Self { x, y, theta, speed: 0.0, omega: 0.0 }
    }

    /// A vehicle at rest whose handle point is at `h`.
    pub fn at_rest_with_handle(h: Vec2, theta: f64, handle_distance: f64) -> Self {
        let (s, c) = theta.sin_cos();
        Self::at_rest(h.x - handle_distance * c, h.y - handle_distance * s, theta)
    }

    /// The axle centre `q`.
    pub fn position(&self) -> Vec2 {
        Vec2::new(self.x, self.y)
    }

    /// `h = q + L (cos θ, sin θ)` (eq. 4).
    pub fn handle_point(&self, l: f64) -> Vec2 {
        let (s, c) = self.theta.sin_cos();
        Vec2::new(self.x + l * c, self.y + l * s)
    }

    /// `ḣ` (eq. 5, with the sign of eq. 6 resolved).
    pub fn handle_velocity(&self, l: f64) -> Vec2 {
        let (s, c) = self.theta.sin_cos();
        handle_velocity(self.speed, self.omega, c, s, l)
    }

    /// Whether every number of the state is finite.
    pub fn is_finite(&self) -> bool {
        self.x.is_finite()
            && self.y.is_finite()
            && self.theta.is_finite()
            && self.speed.is_finite()
            && self.omega.is_finite()
    }
}

#[inline(always)]
pub(crate) fn handle_velocity(p: f64, w: f64, c: f64, s: f64, l: f64) -> Vec2 {
    Vec2::new(p * c - l * w * s, p * s + l * w * c)
}

/// Body accelerations `(a, α)` that make `ḧ = u` (Lawton 2003).
#[inline(always)]
pub fn body_inputs(u: Vec2, speed: f64, omega: f64, c: f64, s: f64, l: f64) -> (f64, f64) {
    let u_par = u.x * c + u.y * s;
    let u_perp = -u.x * s + u.y * c;
    (u_par + l * omega * omega, (u_perp - speed * omega) * (1.0 / l))
}

/// The state derivative `ẋ` with the control `u` held.
#[inline(always)]
fn derivative(speed: f64, omega: f64, c: f64, s: f64, u: Vec2, l: f64) -> [f64; 5] {
    let (a, alpha) = body_inputs(u, speed, omega, c, s, l);
    [speed * c, speed * s, omega, a, alpha]
}

/// One classic RK4 step of length `dt` with `u` held. `c0, s0` are
/// `cos θ, sin θ` of the starting state, which the caller has already.
#[inline]
pub fn rk4_step(x: &VehicleState, c0: f64, s0: f64, u: Vec2, l: f64, dt: f64) -> VehicleState {
    let h2 = 0.5 * dt;
    let k1 = derivative(x.speed, x.omega, c0, s0, u, l);

    let (s, c) = turned(x.theta, c0, s0, h2 * k1[2]);
    let k2 = derivative(x.speed + h2 * k1[3], x.omega + h2 * k1[4], c, s, u, l);

    let (s, c) = turned(x.theta, c0, s0, h2 * k2[2]);
    let k3 = derivative(x.speed + h2 * k2[3], x.omega + h2 * k2[4], c, s, u, l);

    let (s, c) = turned(x.theta, c0, s0, dt * k3[2]);
    let k4 = derivative(x.speed + dt * k3[3], x.omega + dt * k3[4], c, s, u, l);

    let w = dt / 6.0;
    let comb = |i: usize| w * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    VehicleState {
        x: x.x + comb(0),
        y: x.y + comb(1),
        theta: wrap_angle_fast(x.theta + comb(2)),
        speed: x.speed + comb(3),
        omega: x.omega + comb(4),
    }
}

/// `(sin, cos)` of `theta + d`, given `cos θ, sin θ`. Small turns, the usual
/// case within one step, use the angle-addition formulas with a short
/// series for `d`, exact to rounding; larger ones our own `sin_cos` of the
/// wrapped angle. No libm: the same bits on every platform.
#[inline(always)]
fn turned(theta: f64, c0: f64, s0: f64, d: f64) -> (f64, f64) {
    let (small, s, c) = small_turn(c0, s0, d);
    if small {
        (s, c)
    } else {
        sin_cos(wrap_angle(theta + d))
    }
}

/// `wrap_angle`, skipped when the angle is already in range (the usual case).
#[inline(always)]
fn wrap_angle_fast(a: f64) -> f64 {
    if a > -std::f64::consts::PI && a <= std::f64::consts::PI {
        a
    } else {
        wrap_angle(a)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_turns_match_libm() {
        for &theta in &[0.0, 0.7, -2.9, 3.1] {
            let (s0, c0) = f64::sin_cos(theta);
            for i in -100..=100 {
                let d = i as f64 * 0.00125;
                let (s, c) = turned(theta, c0, s0, d);
                let (ws, wc) = (theta + d).sin_cos();
                assert!((s - ws).abs() < 4e-16 && (c - wc).abs() < 4e-16, "θ {theta} d {d}");
            }
        }
    }

    #[test]
    fn handle_point_is_ahead_of_axle() {
        let v = VehicleState::at_rest(1.0, 2.0, std::f64::consts::FRAC_PI_2);
        let h = v.handle_point(0.5);
        assert!((h - Vec2::new(1.0, 2.5)).norm() < 1e-15);
        let back = VehicleState::at_rest_with_handle(h, v.theta, 0.5);
        assert!((back.position() - v.position()).norm() < 1e-15);
    }
}

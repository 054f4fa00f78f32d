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

use std::f64::consts::{PI, TAU};

use super::ActuationParameters;
use crate::geometry::wrap_angle;
use crate::kinematics::{on_widest, sin_cos, Kernel, Kinematics, Lane, Lanes, LanesMut, F4};
use crate::vehicle::VehicleState;

/// The wheel speeds (left, right) of a body moving at `v`, turning at `omega`.
pub fn wheel_speeds(v: f64, omega: f64, wheel_base: f64) -> (f64, f64) {
    let half = 0.5 * omega * wheel_base;
    (v - half, v + half)
}

/// What the wheels make of the commanded `(v, omega)`, from the wheel
/// speeds of `(v0, omega0)`.
pub fn actuate(a: &ActuationParameters, dt: f64, from: (f64, f64), asked: (f64, f64)) -> (f64, f64) {
    Drive::new(a, dt, &mut LagShare::default()).command_one(from, asked)
}

/// The share of the way to its command a lagging wheel covers in a step,
/// `1 - e^(-dt/τ)`, kept from step to step (libm's `exp_m1` costs as much
/// as a dozen vehicles' wheels): worked out again when `dt` or `τ` change.
#[derive(Debug, Clone, Default)]
pub(crate) struct LagShare {
    dt: f64,
    lag: f64,
    share: f64,
}

impl LagShare {
    fn of(&mut self, dt: f64, lag: f64) -> f64 {
        if (dt.to_bits(), lag.to_bits()) != (self.dt.to_bits(), self.lag.to_bits()) {
            *self = LagShare { dt, lag, share: -(-dt / lag).exp_m1() };
        }
        self.share
    }
}

/// What every vehicle's wheels share in a step.
struct Drive {
    wheel_base: f64,
    /// `max_wheel_speed`, or infinity.
    max: f64,
    lagged: bool,
    /// The share of the way to its command a wheel covers in a step:
    /// `1 - e^(-dt/τ)`, or all of it with no lag.
    share: f64,
    dt: f64,
}

impl Drive {
    fn new(a: &ActuationParameters, dt: f64, share: &mut LagShare) -> Drive {
        Drive {
            wheel_base: a.wheel_base,
            max: a.max_wheel_speed.unwrap_or(f64::INFINITY),
            lagged: a.lag > 0.0,
            share: if a.lag > 0.0 { share.of(dt, a.lag) } else { 1.0 },
            dt,
        }
    }

    /// Steps 1-3 for one vehicle.
    fn command_one(&self, from: (f64, f64), asked: (f64, f64)) -> (f64, f64) {
        let (v, omega, _) =
            if self.lagged { self.command::<f64, true>(from, asked) } else { self.command::<f64, false>(from, asked) };
        (v, omega)
    }

    /// Steps 1-3 for a vehicle (or four): the speed and turn rate the
    /// wheels give from `(v0, ω0)` when `(v, ω)` is asked (the command
    /// itself, to the bit, when nothing changes it), and whether they
    /// changed it.
    #[inline(always)]
    fn command<T: Lane, const LAGGED: bool>(&self, (v0, w0): (T, T), (av, aw): (T, T)) -> (T, T, T::Mask) {
        let b = self.wheel_base;
        let half = aw * 0.5 * b;
        let (mut l, mut r) = (av - half, av + half);
        if LAGGED {
            let half0 = w0 * 0.5 * b;
            let (l0, r0) = (v0 - half0, v0 + half0);
            (l, r) = (l0 + (l - l0) * self.share, r0 + (r - r0) * self.share);
        }
        let fastest = T::select(l.abs().gt(r.abs()), l.abs(), r.abs());
        let max = T::splat(self.max);
        let limited = fastest.gt(max);
        let s = max / fastest;
        let (l, r) = (T::select(limited, l * s, l), T::select(limited, r * s, r));
        let (mut v, mut omega) = ((l + r) * 0.5, (r - l) / b);
        if !LAGGED {
            (v, omega) = (T::select(limited, v, av), T::select(limited, omega, aw));
        }
        (v, omega, T::not(T::all([v.eq(av), omega.eq(aw)])))
    }
}

/// Puts the wheels between `now` and `next` for every vehicle `moving`
/// says integrates: four vehicles at a time with no branch (AVX2 when the
/// CPU has it), as the step itself is. A vehicle that turns 1 rad or
/// more in the step, or whose heading would leave `(-2π, 2π)`, is
/// marked in `again` (a scratch array of one byte a vehicle) and put
/// alone through the same sine and cosine with the angles wrapped first
/// (the step's own, not libm's, whose results may differ from one CPU to
/// another, so that the new heading's cosine and sine are `sin_cos` of
/// it on every path, as the step's are).
#[allow(clippy::too_many_arguments)]
pub(crate) fn apply(
    a: &ActuationParameters,
    dt: f64,
    l: f64,
    share: &mut LagShare,
    now: &Kinematics,
    next: &mut Kinematics,
    moving: &[u8],
    again: &mut [u8],
) {
    let drive = Drive::new(a, dt, share);
    let any = on_widest(Pass { d: &drive, l, now, next: &mut *next, moving, again });
    if !any {
        return;
    }
    for (i, _) in again.iter().enumerate().filter(|(_, m)| **m != 0) {
        let asked = (next.speed[i], next.omega[i]);
        let (v, omega) = drive.command_one((now.speed[i], now.omega[i]), asked);
        let (x, y, theta0) = (now.x[i], now.y[i], now.theta[i]);
        let (vm, wm) = (0.5 * (now.speed[i] + v), 0.5 * (now.omega[i] + omega));
        let (turn, h) = (wm * dt, 0.5 * wm * dt);
        let (sh, ch) = sin_cos(wrap_angle(theta0 + h));
        let chord = if h == 0.0 { vm * dt } else { vm * dt * sin_cos(wrap_angle(h)).0 / h };
        let theta = wrap_angle(theta0 + turn);
        let (s1, c1) = sin_cos(theta);
        next.set(i, VehicleState { x: x + chord * ch, y: y + chord * sh, theta, speed: v, omega }, c1, s1, l);
    }
}

/// The lanes' pass over every vehicle. It holds the states whole and
/// takes their slices inside, so that what is passed into each width's
/// code is small enough not to be copied with a `memcpy`.
struct Pass<'a> {
    d: &'a Drive,
    /// The handle distance.
    l: f64,
    now: &'a Kinematics,
    next: &'a mut Kinematics,
    moving: &'a [u8],
    again: &'a mut [u8],
}

impl Kernel for Pass<'_> {
    type Out = bool;
    #[inline(always)]
    fn run(self) -> bool {
        // The lag known when compiled, so that no branch splits the lanes' code.
        if self.d.lagged {
            self.every::<true>()
        } else {
            self.every::<false>()
        }
    }
}

impl Pass<'_> {
    #[inline(always)]
    fn every<const LAGGED: bool>(self) -> bool {
        let n = self.moving.len();
        let (now, mut next) = (self.now.slice(0..n), self.next.slice_mut(0..n));
        let (d, l) = (self.d, self.l);
        let four = n - n % 4;
        let mut any = false;
        // Each group's turn a group ahead of its arc, so that two
        // independent chains of operations are in flight at once.
        if four > 0 {
            let mut turn = turn_at::<F4, LAGGED>(d, &now, &next, 0);
            for i in (4..four).step_by(4) {
                let ahead = turn_at::<F4, LAGGED>(d, &now, &next, i);
                any |= arc_at::<F4, LAGGED>(d, l, &now, &mut next, self.moving, self.again, i - 4, turn);
                turn = ahead;
            }
            any |= arc_at::<F4, LAGGED>(d, l, &now, &mut next, self.moving, self.again, four - 4, turn);
        }
        for i in four..n {
            let turn = turn_at::<f64, LAGGED>(d, &now, &next, i);
            any |= arc_at::<f64, LAGGED>(d, l, &now, &mut next, self.moving, self.again, i, turn);
        }
        any
    }
}

/// The first half of the wheels of a vehicle (or four): the command, and
/// the turn of the mean velocity.
#[derive(Clone, Copy)]
struct Turn<T: Lane> {
    v: T,
    omega: T,
    /// What the step asked.
    av: T,
    aw: T,
    /// The mean speed and the turn over the step.
    vm: T,
    turn: T,
    changed: T::Mask,
}

/// The first half of the wheels of the vehicle (or four) at `i`.
#[inline(always)]
fn turn_at<T: Lane, const LAGGED: bool>(d: &Drive, now: &Lanes, next: &LanesMut, i: usize) -> Turn<T> {
    let ld = |v: &[f64]| T::load(v, i);
    let (v0, w0, av, aw) = (ld(now.speed), ld(now.omega), ld(next.speed), ld(next.omega));
    let (v, omega, changed) = d.command::<T, LAGGED>((v0, w0), (av, aw));
    // 4: the arc of the mean velocity.
    let (vm, wm) = ((v0 + v) * 0.5, (w0 + omega) * 0.5);
    Turn { v, omega, av, aw, vm, turn: wm * d.dt, changed }
}

/// The second half of the wheels of the vehicle (or four) at `i`, as
/// [`actuate`] and the arc say: the arc, the new heading, and what is
/// stored; returns whether any is left to the scalar path.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn arc_at<T: Lane, const LAGGED: bool>(
    d: &Drive,
    l: f64,
    now: &Lanes,
    next: &mut LanesMut,
    moving: &[u8],
    again: &mut [u8],
    i: usize,
    Turn { v, omega, av, aw, vm, turn, changed }: Turn<T>,
) -> bool {
    let ld = |v: &[f64]| T::load(v, i);
    let (dx, dy, fits) = arc(ld(now.cos), ld(now.sin), vm * d.dt, turn);
    let a = ld(now.theta) + turn;
    let pi = T::splat(PI);
    // `wrap_angle` for |a| < 2π, where it is one subtraction or addition.
    let theta = T::select(a.gt(pi), a - TAU, T::select(a.gt(-pi), a, a + TAU));
    let (s1, c1) = sin_cos(theta);
    let fits = T::all([fits, a.abs().lt(T::splat(TAU))]);
    // With a lag the step left the vehicle to the wheels: their arc stands
    // even where they happen to give just what was asked.
    let mine = if LAGGED { T::load_mask(moving, i) } else { T::all([T::load_mask(moving, i), changed]) };
    let write = T::all([mine, fits]);
    let (x, y) = (ld(now.x) + dx, ld(now.y) + dy);
    // Lanes that keep what the step gave are rare with a lag (and then
    // all four are), the rule without: a select only when they mix, as
    // selects of loaded values keep the compiler from the lanes' code.
    if !T::every(write) {
        if T::every(T::not(write)) {
            return T::store_mask(T::all([mine, T::not(fits)]), again, i);
        }
        let pick = |new: T, v: &[f64]| T::select(write, new, T::load(v, i));
        let (x, y, theta, c1, s1) =
            (pick(x, next.x), pick(y, next.y), pick(theta, next.theta), pick(c1, next.cos), pick(s1, next.sin));
        let (v, omega) = (T::select(write, v, av), T::select(write, omega, aw));
        store(next, i, l, [x, y, theta, v, omega, c1, s1]);
        return T::store_mask(T::all([mine, T::not(fits)]), again, i);
    }
    store(next, i, l, [x, y, theta, v, omega, c1, s1]);
    T::store_mask(T::all([mine, T::not(fits)]), again, i)
}

/// Stores `[x, y, θ, v, ω, cos θ, sin θ]` at `i`, with the handle point
/// and its velocity as `Kinematics::set` derives them.
#[inline(always)]
fn store<T: Lane>(next: &mut LanesMut, i: usize, l: f64, [x, y, theta, v, omega, c1, s1]: [T; 7]) {
    let (hx, hy) = (x + c1 * l, y + s1 * l);
    let (hvx, hvy) = (v * c1 - omega * l * s1, v * s1 + omega * l * c1);
    x.store(next.x, i);
    y.store(next.y, i);
    theta.store(next.theta, i);
    v.store(next.speed, i);
    omega.store(next.omega, i);
    c1.store(next.cos, i);
    s1.store(next.sin, i);
    hx.store(next.hx, i);
    hy.store(next.hy, i);
    hvx.store(next.hvx, i);
    hvy.store(next.hvy, i);
}

/// The move along an arc of length `length` that turns by `turn`, from a
/// heading of cosine `c0` and sine `s0`: `(dx, dy)`, and whether half the
/// turn, `h`, is below 1/2 rad, where this holds. The chord is
/// `length sin(h) / h` along the heading turned by `h`; `sin(h) / h` and
/// `cos h` come from their series to `h¹⁶` (the next terms are below
/// 1e-21 there).
#[inline(always)]
fn arc<T: Lane>(c0: T, s0: T, length: T, turn: T) -> (T, T, T::Mask) {
    let one = T::splat(1.0);
    let h = turn * 0.5;
    let h2 = h * h;
    // Horner from the highest term: 1 - h²/(2·3) (1 - h²/(4·5) (…)).
    let mut sinc = one;
    for q in [272.0, 210.0, 156.0, 110.0, 72.0, 42.0, 20.0, 6.0] {
        sinc = one - h2 * (1.0 / q) * sinc;
    }
    let mut cd = one;
    for q in [240.0, 182.0, 132.0, 90.0, 56.0, 30.0, 12.0, 2.0] {
        cd = one - h2 * (1.0 / q) * cd;
    }
    let sd = h * sinc;
    let (sh, ch) = (s0 * cd + c0 * sd, c0 * cd - s0 * sd);
    let chord = length * sinc;
    (chord * ch, chord * sh, h.abs().lt(T::splat(0.5)))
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
    fn the_arc_by_its_series_is_libms() {
        let turns = [(0.3, 0.01), (-2.9, -0.124), (3.1, 0.1249), (1.0, 1e-9), (-0.7, 0.0), (0.4, 0.13), (-1.2, -0.99)];
        for (theta0, turn) in turns {
            let (s0, c0) = f64::sin_cos(theta0);
            let (dx, dy, fits) = arc(c0, s0, 2.0, turn);
            assert!(fits);
            // The chord by libm.
            let h: f64 = 0.5 * turn;
            let chord = if h == 0.0 { 2.0 } else { 2.0 * h.sin() / h };
            let (sh, ch) = (theta0 + h).sin_cos();
            for (got, want) in [(dx, chord * ch), (dy, chord * sh)] {
                assert!((got - want).abs() < 1e-15 * want.abs().max(1.0), "{theta0} {turn}: {got} against {want}");
            }
        }
        assert!(!arc(1.0, 0.0, 1.0, 1.01).2, "a turn of more than 1 rad is beyond what the lanes take");
    }

    /// Five vehicles, the fifth a copy of the first: four go through the
    /// lanes, the fifth alone, and both come out the same bits; a sixth
    /// turns too far for the lanes and is put through the scalar path,
    /// its heading's cosine and sine `sin_cos` of it, as everywhere.
    #[test]
    fn lanes_and_the_scalar_path_agree_to_the_bit_and_large_turns_go_alone() {
        let a = ActuationParameters { wheel_base: 0.5, max_wheel_speed: Some(1.0), lag: 0.3 };
        let (dt, l) = (0.1, 0.2);
        let mut now = Kinematics::zeros(6);
        let mut next = Kinematics::zeros(6);
        let start =
            [(0.3, 0.5, 0.2), (-2.0, 0.9, -1.0), (3.0, 0.1, 0.4), (1.0, -0.3, 0.05), (0.3, 0.5, 0.2), (0.0, 0.5, 30.0)];
        for (i, &(theta, speed, omega)) in start.iter().enumerate() {
            let (s, c) = f64::sin_cos(theta);
            now.set(i, VehicleState { x: i as f64, y: 1.0, theta, speed, omega }, c, s, l);
            next.set(i, VehicleState { x: i as f64, y: 1.0, theta, speed: 2.0 * speed, omega: -omega }, c, s, l);
        }
        next.x[4] = next.x[0];
        now.x[4] = now.x[0];
        let mut again = vec![0; 6];
        let before = next.clone();
        // Vehicle 2 is held: its lane keeps the step's values among lanes that change.
        apply(&a, dt, l, &mut LagShare::default(), &now, &mut next, &[1, 1, 0, 1, 1, 1], &mut again);
        assert_eq!(again, [0, 0, 0, 0, 0, 1]);
        let s = |k: &Kinematics, i: usize| {
            [
                k.x[i], k.y[i], k.theta[i], k.speed[i], k.omega[i], k.cos[i], k.sin[i], k.hx[i], k.hy[i], k.hvx[i],
                k.hvy[i],
            ]
        };
        assert_eq!(s(&next, 0).map(f64::to_bits), s(&next, 4).map(f64::to_bits));
        assert_eq!(s(&next, 2).map(f64::to_bits), s(&before, 2).map(f64::to_bits));
        assert_ne!(s(&next, 1), s(&before, 1));
        // The large turn: the wheels' limit keeps it below 2 max / b = 4 rad/s.
        let (v, w) = (next.speed[5], next.omega[5]);
        let (lw, rw) = wheel_speeds(v, w, 0.5);
        assert!(lw.abs().max(rw.abs()) <= 1.0 + 1e-12 && w.abs() > 3.0, "{v} {w}");
        assert!((next.theta[5] - wrap_angle(0.5 * (30.0 + w) * dt)).abs() < 1e-15);
    }

    /// Vehicles spinning too fast for the lanes, at many headings: each new
    /// heading's cosine and sine are `sin_cos` of it to the bit, as the
    /// step's and a world's start's are (libm's differ from it by an ulp
    /// at some angles).
    #[test]
    fn the_scalar_path_keeps_each_heading_s_cosine_and_sine_as_sin_cos_gives_them() {
        let a = ActuationParameters { wheel_base: 0.5, max_wheel_speed: None, lag: 0.3 };
        let (dt, l, n) = (0.1, 0.2, 400);
        let (mut now, mut next) = (Kinematics::zeros(n), Kinematics::zeros(n));
        for i in 0..n {
            let theta = -3.1 + 6.2 * i as f64 / n as f64;
            let (s, c) = sin_cos(theta);
            now.set(i, VehicleState { x: 0.0, y: 0.0, theta, speed: 0.5, omega: 25.0 + i as f64 * 0.01 }, c, s, l);
            next.set(i, VehicleState { x: 0.0, y: 0.0, theta, speed: 0.5, omega: 26.0 }, c, s, l);
        }
        let mut again = vec![0; n];
        apply(&a, dt, l, &mut LagShare::default(), &now, &mut next, &vec![1; n], &mut again);
        assert!(again.iter().all(|&m| m == 1), "every vehicle went to the scalar path");
        for i in 0..n {
            let (s, c) = sin_cos(next.theta[i]);
            assert_eq!([next.sin[i], next.cos[i]].map(f64::to_bits), [s, c].map(f64::to_bits), "vehicle {i}");
        }
    }

    #[test]
    fn the_lag_covers_its_share_of_the_way() {
        let a = ActuationParameters { wheel_base: 0.5, max_wheel_speed: None, lag: 0.1 };
        let (v, _) = actuate(&a, 0.1, (0.0, 0.0), (1.0, 0.0));
        assert!((v - (1.0 - (-1.0f64).exp())).abs() < 1e-12, "{v}");
    }
}

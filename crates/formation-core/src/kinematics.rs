//! Every vehicle's kinematic state as a structure of arrays, and the RK4
//! step of all of them at once in a loop the compiler vectorises.
//!
//! The step of one vehicle is [`rk4_step`] followed by the handle point
//! and its velocity at the new state. Here that is written without branches
//! or calls, so that LLVM turns the loop over vehicles into SIMD code (AVX2
//! when the CPU has it, chosen at run time; SSE2 otherwise). Without fused
//! multiply-adds each lane performs exactly the scalar operations, so the
//! results are the same bits on every path and every machine.
//!
//! Two things have no branch-free form and are left to the scalar step of
//! [`rk4_step`]: a turn of 1/8 rad or more within a stage (the series for
//! small turns does not hold there) and a heading leaving `(-2π, 2π)`
//! before it is wrapped. The loop marks such vehicles and the caller steps
//! them again in scalar code; in the scenarios we run, that is almost none.
//!
//! [`rk4_step`]: super::vehicle::rk4_step
// The core's one module with unsafe code: the AVX2 step, entered only
// on a CPU that has AVX2.
#![allow(unsafe_code)]

use std::f64::consts::{FRAC_2_PI, PI, TAU};
use std::ops::{Add, Div, Mul, Neg, Sub};

use super::geometry::Vec2;
use super::vehicle::VehicleState;

/// The kinematic state of every vehicle, one array per quantity.
#[derive(Debug, Clone, Default)]
pub(crate) struct Kinematics {
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    pub theta: Vec<f64>,
    pub speed: Vec<f64>,
    pub omega: Vec<f64>,
    /// `cos θ`, `sin θ`.
    pub cos: Vec<f64>,
    pub sin: Vec<f64>,
    /// The handle point `h` and its velocity `ḣ`.
    pub hx: Vec<f64>,
    pub hy: Vec<f64>,
    pub hvx: Vec<f64>,
    pub hvy: Vec<f64>,
}

impl Kinematics {
    /// `n` vehicles, all zero.
    pub fn zeros(n: usize) -> Self {
        let z = || vec![0.0; n];
        Self {
            x: z(),
            y: z(),
            theta: z(),
            speed: z(),
            omega: z(),
            cos: z(),
            sin: z(),
            hx: z(),
            hy: z(),
            hvx: z(),
            hvy: z(),
        }
    }

    pub fn len(&self) -> usize {
        self.x.len()
    }

    pub fn state(&self, i: usize) -> VehicleState {
        VehicleState { x: self.x[i], y: self.y[i], theta: self.theta[i], speed: self.speed[i], omega: self.omega[i] }
    }

    /// Sets vehicle `i` to `v` (its heading already in `(-π, π]`) and
    /// derives its handle point and velocity with the cosine and sine given.
    pub fn set(&mut self, i: usize, v: VehicleState, c: f64, s: f64, l: f64) {
        self.x[i] = v.x;
        self.y[i] = v.y;
        self.theta[i] = v.theta;
        self.speed[i] = v.speed;
        self.omega[i] = v.omega;
        self.cos[i] = c;
        self.sin[i] = s;
        self.hx[i] = v.x + l * c;
        self.hy[i] = v.y + l * s;
        self.hvx[i] = v.speed * c - l * v.omega * s;
        self.hvy[i] = v.speed * s + l * v.omega * c;
    }

    /// Copies vehicle `i` of `from` unchanged.
    pub fn copy_from(&mut self, from: &Kinematics, i: usize) {
        self.x[i] = from.x[i];
        self.y[i] = from.y[i];
        self.theta[i] = from.theta[i];
        self.speed[i] = from.speed[i];
        self.omega[i] = from.omega[i];
        self.cos[i] = from.cos[i];
        self.sin[i] = from.sin[i];
        self.hx[i] = from.hx[i];
        self.hy[i] = from.hy[i];
        self.hvx[i] = from.hvx[i];
        self.hvy[i] = from.hvy[i];
    }

    pub fn handle(&self, i: usize) -> Vec2 {
        Vec2::new(self.hx[i], self.hy[i])
    }

    /// Each array's elements `range`, for one thread's share of a step.
    pub fn slice(&self, range: std::ops::Range<usize>) -> Lanes<'_> {
        fn r<'v>(v: &'v [f64], range: &std::ops::Range<usize>) -> &'v [f64] {
            &v[range.clone()]
        }
        let range = &range;
        let r = |v| r(v, range);
        Lanes {
            x: r(&self.x),
            y: r(&self.y),
            theta: r(&self.theta),
            speed: r(&self.speed),
            omega: r(&self.omega),
            cos: r(&self.cos),
            sin: r(&self.sin),
            hx: r(&self.hx),
            hy: r(&self.hy),
            hvx: r(&self.hvx),
            hvy: r(&self.hvy),
        }
    }

    /// The same, to write.
    pub fn slice_mut(&mut self, range: std::ops::Range<usize>) -> LanesMut<'_> {
        let Kinematics { x, y, theta, speed, omega, cos, sin, hx, hy, hvx, hvy } = self;
        let r = range;
        LanesMut {
            x: &mut x[r.clone()],
            y: &mut y[r.clone()],
            theta: &mut theta[r.clone()],
            speed: &mut speed[r.clone()],
            omega: &mut omega[r.clone()],
            cos: &mut cos[r.clone()],
            sin: &mut sin[r.clone()],
            hx: &mut hx[r.clone()],
            hy: &mut hy[r.clone()],
            hvx: &mut hvx[r.clone()],
            hvy: &mut hvy[r],
        }
    }
}

/// What the step of a run of vehicles reads: their states.
pub(crate) struct Lanes<'a> {
    pub x: &'a [f64],
    pub y: &'a [f64],
    pub theta: &'a [f64],
    pub speed: &'a [f64],
    pub omega: &'a [f64],
    pub cos: &'a [f64],
    pub sin: &'a [f64],
    pub hx: &'a [f64],
    pub hy: &'a [f64],
    pub hvx: &'a [f64],
    pub hvy: &'a [f64],
}

impl<'a> LanesMut<'a> {
    /// The first `mid` vehicles and the rest.
    pub fn split_at(self, mid: usize) -> (LanesMut<'a>, LanesMut<'a>) {
        let LanesMut { x, y, theta, speed, omega, cos, sin, hx, hy, hvx, hvy } = self;
        let (x, x2) = x.split_at_mut(mid);
        let (y, y2) = y.split_at_mut(mid);
        let (theta, theta2) = theta.split_at_mut(mid);
        let (speed, speed2) = speed.split_at_mut(mid);
        let (omega, omega2) = omega.split_at_mut(mid);
        let (cos, cos2) = cos.split_at_mut(mid);
        let (sin, sin2) = sin.split_at_mut(mid);
        let (hx, hx2) = hx.split_at_mut(mid);
        let (hy, hy2) = hy.split_at_mut(mid);
        let (hvx, hvx2) = hvx.split_at_mut(mid);
        let (hvy, hvy2) = hvy.split_at_mut(mid);
        (
            LanesMut { x, y, theta, speed, omega, cos, sin, hx, hy, hvx, hvy },
            LanesMut {
                x: x2,
                y: y2,
                theta: theta2,
                speed: speed2,
                omega: omega2,
                cos: cos2,
                sin: sin2,
                hx: hx2,
                hy: hy2,
                hvx: hvx2,
                hvy: hvy2,
            },
        )
    }
}

/// What it writes: their next states, handle points and velocities.
pub(crate) struct LanesMut<'a> {
    pub x: &'a mut [f64],
    pub y: &'a mut [f64],
    pub theta: &'a mut [f64],
    pub speed: &'a mut [f64],
    pub omega: &'a mut [f64],
    pub cos: &'a mut [f64],
    pub sin: &'a mut [f64],
    pub hx: &'a mut [f64],
    pub hy: &'a mut [f64],
    pub hvx: &'a mut [f64],
    pub hvy: &'a mut [f64],
}

/// The numbers every vehicle's step shares.
#[derive(Debug, Clone, Copy)]
pub(crate) struct StepConstants {
    pub l: f64,
    pub dt: f64,
    pub k_vl: f64,
    pub k_iv: f64,
    pub k_f: f64,
    pub clip: f64,
    pub rotation: bool,
    /// The leader's position `q_VL`.
    pub leader_x: f64,
    pub leader_y: f64,
    pub mass: f64,
    pub inertia: f64,
    /// The runaway bounds: a vehicle past them, or with a number that is
    /// not finite, is handed back to be checked for a fault.
    pub runaway_speed: f64,
    pub runaway_distance: f64,
    /// The other vehicles' push (`Inputs::vv_*`): read at all only with
    /// `vehicles` (so a world without it steps to exactly the bits it
    /// always did), then added to the obstacle force before its rotation
    /// with `vehicles_turned`, else after it.
    pub vehicles: bool,
    pub vehicles_turned: bool,
}

/// What a step reads of each vehicle besides its state.
pub(crate) struct Inputs<'a> {
    /// The leader offset `d_iVL0`, where `lead_on` is 1.
    pub lead_dx: &'a [f64],
    pub lead_dy: &'a [f64],
    pub lead_on: &'a [u8],
    /// 1 for a vehicle integrating normally, 0 for a faulted one.
    pub ok: &'a [u8],
    /// The raw obstacle force at the handle point.
    pub ob_x: &'a [f64],
    pub ob_y: &'a [f64],
    /// The other vehicles' push (read only with `StepConstants::vehicles`).
    pub vv_x: &'a [f64],
    pub vv_y: &'a [f64],
}

/// The forces of a step, one array per component (see `ForceBreakdown`).
#[derive(Debug, Clone, Default)]
pub(crate) struct ForceArrays {
    pub leader_x: Vec<f64>,
    pub leader_y: Vec<f64>,
    /// Before a step, the neighbour sums `Σ (h_j - h_i - d_ij)`; after it,
    /// `F_IV`, the sums times `k_IV`.
    pub neighbours_x: Vec<f64>,
    pub neighbours_y: Vec<f64>,
    pub obstacles_x: Vec<f64>,
    pub obstacles_y: Vec<f64>,
    pub rotated_x: Vec<f64>,
    pub rotated_y: Vec<f64>,
    pub vehicles_x: Vec<f64>,
    pub vehicles_y: Vec<f64>,
    pub damping_x: Vec<f64>,
    pub damping_y: Vec<f64>,
    /// The clipped control `u`.
    pub control_x: Vec<f64>,
    pub control_y: Vec<f64>,
    pub force: Vec<f64>,
    pub torque: Vec<f64>,
    pub sensed: Vec<u32>,
}

/// The writable arrays of [`ForceArrays`] but the sensed counts, for one
/// share of a step.
pub(crate) struct ForcesMut<'a> {
    pub leader_x: &'a mut [f64],
    pub leader_y: &'a mut [f64],
    pub neighbours_x: &'a mut [f64],
    pub neighbours_y: &'a mut [f64],
    pub obstacles_x: &'a mut [f64],
    pub obstacles_y: &'a mut [f64],
    pub rotated_x: &'a mut [f64],
    pub rotated_y: &'a mut [f64],
    pub vehicles_x: &'a mut [f64],
    pub vehicles_y: &'a mut [f64],
    pub damping_x: &'a mut [f64],
    pub damping_y: &'a mut [f64],
    pub control_x: &'a mut [f64],
    pub control_y: &'a mut [f64],
    pub force: &'a mut [f64],
    pub torque: &'a mut [f64],
}

impl ForceArrays {
    pub fn zeros(n: usize) -> Self {
        let z = || vec![0.0; n];
        ForceArrays {
            leader_x: z(),
            leader_y: z(),
            neighbours_x: z(),
            neighbours_y: z(),
            obstacles_x: z(),
            obstacles_y: z(),
            rotated_x: z(),
            rotated_y: z(),
            vehicles_x: z(),
            vehicles_y: z(),
            damping_x: z(),
            damping_y: z(),
            control_x: z(),
            control_y: z(),
            force: z(),
            torque: z(),
            sensed: vec![0; n],
        }
    }

    /// The arrays but `sensed`, which the caller fills itself.
    pub fn lanes_mut(&mut self) -> (ForcesMut<'_>, &mut [u32]) {
        let ForceArrays {
            leader_x,
            leader_y,
            neighbours_x,
            neighbours_y,
            obstacles_x,
            obstacles_y,
            rotated_x,
            rotated_y,
            vehicles_x,
            vehicles_y,
            damping_x,
            damping_y,
            control_x,
            control_y,
            force,
            torque,
            sensed,
        } = self;
        (
            ForcesMut {
                leader_x,
                leader_y,
                neighbours_x,
                neighbours_y,
                obstacles_x,
                obstacles_y,
                rotated_x,
                rotated_y,
                vehicles_x,
                vehicles_y,
                damping_x,
                damping_y,
                control_x,
                control_y,
                force,
                torque,
            },
            sensed,
        )
    }
}

impl<'a> ForcesMut<'a> {
    /// The first `mid` vehicles and the rest.
    pub fn split_at(self, mid: usize) -> (ForcesMut<'a>, ForcesMut<'a>) {
        let s = |v: &'a mut [f64]| v.split_at_mut(mid);
        let (leader_x, leader_x2) = s(self.leader_x);
        let (leader_y, leader_y2) = s(self.leader_y);
        let (neighbours_x, neighbours_x2) = s(self.neighbours_x);
        let (neighbours_y, neighbours_y2) = s(self.neighbours_y);
        let (obstacles_x, obstacles_x2) = s(self.obstacles_x);
        let (obstacles_y, obstacles_y2) = s(self.obstacles_y);
        let (rotated_x, rotated_x2) = s(self.rotated_x);
        let (rotated_y, rotated_y2) = s(self.rotated_y);
        let (vehicles_x, vehicles_x2) = s(self.vehicles_x);
        let (vehicles_y, vehicles_y2) = s(self.vehicles_y);
        let (damping_x, damping_x2) = s(self.damping_x);
        let (damping_y, damping_y2) = s(self.damping_y);
        let (control_x, control_x2) = s(self.control_x);
        let (control_y, control_y2) = s(self.control_y);
        let (force, force2) = s(self.force);
        let (torque, torque2) = s(self.torque);
        (
            ForcesMut {
                leader_x,
                leader_y,
                neighbours_x,
                neighbours_y,
                obstacles_x,
                obstacles_y,
                rotated_x,
                rotated_y,
                vehicles_x,
                vehicles_y,
                damping_x,
                damping_y,
                control_x,
                control_y,
                force,
                torque,
            },
            ForcesMut {
                leader_x: leader_x2,
                leader_y: leader_y2,
                neighbours_x: neighbours_x2,
                neighbours_y: neighbours_y2,
                obstacles_x: obstacles_x2,
                obstacles_y: obstacles_y2,
                rotated_x: rotated_x2,
                rotated_y: rotated_y2,
                vehicles_x: vehicles_x2,
                vehicles_y: vehicles_y2,
                damping_x: damping_x2,
                damping_y: damping_y2,
                control_x: control_x2,
                control_y: control_y2,
                force: force2,
                torque: torque2,
            },
        )
    }
}

/// Steps every vehicle of `now` one RK4 step into `next`: its control and
/// forces (into `forces`, whose neighbour arrays hold the neighbour sums on
/// the way in), then RK4 with the control held. `handed_back[i]` is set to
/// 1 for a vehicle that must be stepped again by
/// [`rk4_step`](super::vehicle::rk4_step) (a large turn) or checked for a
/// fault (a number not finite, or past the runaway bounds), 0 otherwise; a
/// faulted vehicle gets zero forces and whatever state, for the caller to
/// put back. Returns whether any vehicle was handed back.
pub(crate) fn integrate(
    c: &StepConstants,
    now: Lanes,
    inputs: Inputs,
    forces: ForcesMut,
    next: LanesMut,
    handed_back: &mut [u8],
) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, checked just above.
            return unsafe { integrate_avx2(c, now, inputs, forces, next, handed_back) };
        }
    }
    integrate_lanes(c, now, inputs, forces, next, handed_back)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn integrate_avx2(
    c: &StepConstants,
    now: Lanes,
    inputs: Inputs,
    forces: ForcesMut,
    next: LanesMut,
    handed_back: &mut [u8],
) -> bool {
    integrate_lanes(c, now, inputs, forces, next, handed_back)
}

/// The loop itself, inlined into each target's function so that each gets
/// its own code: four vehicles at a time as [`F4`], the rest one by one.
#[inline(always)]
fn integrate_lanes(
    c: &StepConstants,
    now: Lanes,
    inputs: Inputs,
    mut forces: ForcesMut,
    mut next: LanesMut,
    handed_back: &mut [u8],
) -> bool {
    let n = now.x.len();
    let four = n - n % 4;
    let mut any = false;
    for i in (0..four).step_by(4) {
        any |= step_at::<F4>(c, &now, &inputs, &mut forces, &mut next, handed_back, i);
    }
    for i in four..n {
        any |= step_at::<f64>(c, &now, &inputs, &mut forces, &mut next, handed_back, i);
    }
    any
}

/// Steps the vehicle (or four) at `i`; returns whether any was handed back.
#[inline(always)]
fn step_at<T: Lane>(
    c: &StepConstants,
    now: &Lanes,
    inputs: &Inputs,
    f: &mut ForcesMut,
    next: &mut LanesMut,
    handed_back: &mut [u8],
    i: usize,
) -> bool {
    let ld = |v: &[f64]| T::load(v, i);
    let (speed, omega, cos, sin) = (ld(now.speed), ld(now.omega), ld(now.cos), ld(now.sin));
    let u = lane_control(
        c,
        [ld(now.hx), ld(now.hy)],
        [ld(now.hvx), ld(now.hvy)],
        [speed, omega, cos, sin],
        [ld(inputs.lead_dx), ld(inputs.lead_dy)],
        T::load_mask(inputs.lead_on, i),
        T::load_mask(inputs.ok, i),
        [ld(f.neighbours_x), ld(f.neighbours_y)],
        [ld(inputs.ob_x), ld(inputs.ob_y)],
        if c.vehicles { [ld(inputs.vv_x), ld(inputs.vv_y)] } else { [T::splat(0.0); 2] },
    );
    u.leader[0].store(f.leader_x, i);
    u.leader[1].store(f.leader_y, i);
    u.neighbours[0].store(f.neighbours_x, i);
    u.neighbours[1].store(f.neighbours_y, i);
    u.obstacles[0].store(f.obstacles_x, i);
    u.obstacles[1].store(f.obstacles_y, i);
    u.rotated[0].store(f.rotated_x, i);
    u.rotated[1].store(f.rotated_y, i);
    u.vehicles[0].store(f.vehicles_x, i);
    u.vehicles[1].store(f.vehicles_y, i);
    u.damping[0].store(f.damping_x, i);
    u.damping[1].store(f.damping_y, i);
    u.control[0].store(f.control_x, i);
    u.control[1].store(f.control_y, i);
    u.force.store(f.force, i);
    u.torque.store(f.torque, i);
    let s = lane_step(ld(now.x), ld(now.y), ld(now.theta), speed, omega, cos, sin, u.control[0], u.control[1], c);
    s.x.store(next.x, i);
    s.y.store(next.y, i);
    s.theta.store(next.theta, i);
    s.speed.store(next.speed, i);
    s.omega.store(next.omega, i);
    s.cos.store(next.cos, i);
    s.sin.store(next.sin, i);
    s.hx.store(next.hx, i);
    s.hy.store(next.hy, i);
    s.hvx.store(next.hvx, i);
    s.hvy.store(next.hvy, i);
    T::store_mask(s.again, handed_back, i)
}

/// A vehicle's next state, or four vehicles' side by side.
struct LaneState<T: Lane> {
    x: T,
    y: T,
    theta: T,
    speed: T,
    omega: T,
    cos: T,
    sin: T,
    hx: T,
    hy: T,
    hvx: T,
    hvy: T,
    /// To be stepped again in scalar code, or checked for a fault.
    again: T::Mask,
}

/// A vehicle's forces (or four vehicles'), as `ForceBreakdown`.
struct LaneForces<T> {
    leader: [T; 2],
    neighbours: [T; 2],
    obstacles: [T; 2],
    rotated: [T; 2],
    vehicles: [T; 2],
    damping: [T; 2],
    control: [T; 2],
    force: T,
    torque: T,
}

/// The world's step for one vehicle's control: `F_VL`, `F_IV` from the
/// neighbour sum, the obstacle force turned halfway towards the leader,
/// damping, the clip, and the body force and torque that realise it; the
/// operations of `forces.rs` and `vehicle::body_inputs` in their order,
/// with every branch a select. Zero for a vehicle not `ok`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn lane_control<T: Lane>(
    c: &StepConstants,
    h: [T; 2],
    hd: [T; 2],
    [speed, omega, cos, sin]: [T; 4],
    lead: [T; 2],
    lead_on: T::Mask,
    ok: T::Mask,
    sum: [T; 2],
    f_ob: [T; 2],
    vv: [T; 2],
) -> LaneForces<T> {
    let zero = T::splat(0.0);
    let to_leader = [T::splat(c.leader_x) - h[0], T::splat(c.leader_y) - h[1]];
    let f_vl = pair(|k| T::select(lead_on, (to_leader[k] - lead[k]) * c.k_vl, zero));
    let f_iv = pair(|k| sum[k] * c.k_iv);
    // The other vehicles' push: into the obstacle force to be turned with
    // it, or added after the rotation.
    let turned = c.vehicles && c.vehicles_turned;
    let f_sensed = if turned { [f_ob[0] + vv[0], f_ob[1] + vv[1]] } else { f_ob };
    let f_rot = if c.rotation { rotate_halfway(f_sensed, to_leader) } else { f_sensed };
    let f_rot_vv = if c.vehicles && !turned { [f_rot[0] + vv[0], f_rot[1] + vv[1]] } else { f_rot };
    // `forces::damping`: -k_f ḣ / sqrt(1 + |ḣ|).
    let inv_root = T::splat(1.0) / (norm(hd) + 1.0).sqrt();
    let f_d = pair(|k| hd[k] * -c.k_f * inv_root);
    let u = pair(|k| {
        let total = f_vl[k] + f_iv[k] + f_rot_vv[k] + f_d[k];
        // `f64::clamp`, NaN kept.
        T::select(
            total.lt(T::splat(-c.clip)),
            T::splat(-c.clip),
            T::select(total.gt(T::splat(c.clip)), T::splat(c.clip), total),
        )
    });
    // `vehicle::body_inputs`.
    let u_par = u[0] * cos + u[1] * sin;
    let u_perp = -u[0] * sin + u[1] * cos;
    let a = u_par + omega * c.l * omega;
    let alpha = (u_perp - speed * omega) * (1.0 / c.l);
    let z = |v: T| T::select(ok, v, zero);
    let z2 = |v: [T; 2]| [z(v[0]), z(v[1])];
    LaneForces {
        leader: z2(f_vl),
        neighbours: z2(f_iv),
        obstacles: z2(f_ob),
        rotated: z2(f_rot),
        vehicles: z2(vv),
        damping: z2(f_d),
        control: z2(u),
        force: z(a * c.mass),
        torque: z(alpha * c.inertia),
    }
}

/// `sqrt(x² + y²)`, as nalgebra's `norm` computes it.
#[inline(always)]
fn norm<T: Lane>(v: [T; 2]) -> T {
    (v[0] * v[0] + v[1] * v[1]).sqrt()
}

/// `forces::rotate_halfway` with its branches as selects.
#[inline(always)]
fn rotate_halfway<T: Lane>(f: [T; 2], towards: [T; 2]) -> [T; 2] {
    let zero = T::splat(0.0);
    let magnitude = norm(f);
    let t = norm(towards);
    let inv_m = T::splat(1.0) / magnitude;
    let a = pair(|k| f[k] * inv_m);
    let inv_t = T::splat(1.0) / t;
    let sum = [a[0] + towards[0] * inv_t, a[1] + towards[1] * inv_t];
    let n2 = sum[0] * sum[0] + sum[1] * sum[1];
    let wide = n2.gt(T::splat(1e-24));
    let inv_root = T::splat(1.0) / n2.sqrt();
    let dir = [T::select(wide, sum[0] * inv_root, -a[1]), T::select(wide, sum[1] * inv_root, a[0])];
    let unchanged = T::any([magnitude.eq(zero), t.eq(zero)]);
    pair(|k| T::select(unchanged, f[k], dir[k] * magnitude))
}

/// `[f(0), f(1)]`.
#[inline(always)]
fn pair<T>(f: impl Fn(usize) -> T) -> [T; 2] {
    [f(0), f(1)]
}

/// [`rk4_step`](super::vehicle::rk4_step) for one vehicle (or four) with
/// small turns only, then the new heading's cosine and sine, the handle
/// point and its velocity, with no branch.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn lane_step<T: Lane>(x: T, y: T, th: T, p: T, w: T, c0: T, s0: T, ux: T, uy: T, c: &StepConstants) -> LaneState<T> {
    let (l, dt) = (c.l, c.dt);
    let h2 = 0.5 * dt;
    // `vehicle::derivative`: the body inputs of `vehicle::body_inputs`.
    let inv_l = 1.0 / l;
    let d = |p: T, w: T, co: T, si: T| {
        let u_par = ux * co + uy * si;
        let u_perp = -ux * si + uy * co;
        [p * co, p * si, w, u_par + w * l * w, (u_perp - p * w) * inv_l]
    };
    let k1 = d(p, w, c0, s0);
    let (t1, si, co) = small_turn(c0, s0, k1[2] * h2);
    let k2 = d(p + k1[3] * h2, w + k1[4] * h2, co, si);
    let (t2, si, co) = small_turn(c0, s0, k2[2] * h2);
    let k3 = d(p + k2[3] * h2, w + k2[4] * h2, co, si);
    let (t3, si, co) = small_turn(c0, s0, k3[2] * dt);
    let k4 = d(p + k3[3] * dt, w + k3[4] * dt, co, si);

    let wt = dt / 6.0;
    let comb = |i: usize| (k1[i] + k2[i] * 2.0 + k3[i] * 2.0 + k4[i]) * wt;
    let a = th + comb(2);
    // `wrap_angle` for |a| < 2π, where it is one subtraction or addition.
    let pi = T::splat(PI);
    let theta = T::select(a.gt(pi), a - TAU, T::select(a.gt(-pi), a, a + TAU));
    let (sin, cos) = sin_cos(theta);
    let (x, y, speed, omega) = (x + comb(0), y + comb(1), p + comb(3), w + comb(4));
    let (rs, rd) = (T::splat(c.runaway_speed), T::splat(c.runaway_distance));
    // Every comparison fails for NaN, which is then handed back too.
    let fine = T::all([
        t1,
        t2,
        t3,
        a.abs().lt(T::splat(TAU)),
        speed.abs().le(rs),
        (omega * l).abs().le(rs),
        x.abs().le(rd),
        y.abs().le(rd),
    ]);
    LaneState {
        x,
        y,
        theta,
        speed,
        omega,
        cos,
        sin,
        hx: x + cos * l,
        hy: y + sin * l,
        hvx: speed * cos - omega * l * sin,
        hvy: speed * sin + omega * l * cos,
        again: T::not(fine),
    }
}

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

/// What the step's arithmetic needs of a number: `f64` for one vehicle,
/// [`F4`] for four, with the same operations lane by lane.
pub(crate) trait Lane:
    Copy
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + Add<f64, Output = Self>
    + Sub<f64, Output = Self>
    + Mul<f64, Output = Self>
    + Div<f64, Output = Self>
{
    type Mask: Copy;
    fn splat(v: f64) -> Self;
    fn abs(self) -> Self;
    fn sqrt(self) -> Self;
    fn lt(self, o: Self) -> Self::Mask;
    fn le(self, o: Self) -> Self::Mask;
    fn gt(self, o: Self) -> Self::Mask;
    fn eq(self, o: Self) -> Self::Mask;
    fn select(m: Self::Mask, a: Self, b: Self) -> Self;
    fn all<const K: usize>(m: [Self::Mask; K]) -> Self::Mask;
    fn any<const K: usize>(m: [Self::Mask; K]) -> Self::Mask;
    fn not(m: Self::Mask) -> Self::Mask;
    /// Lanes where `v[i]` is not 0.
    fn load_mask(v: &[u8], i: usize) -> Self::Mask;
    /// The value (or values) at `v[i]`.
    fn load(v: &[f64], i: usize) -> Self;
    fn store(self, v: &mut [f64], i: usize);
    /// Writes the mask as 0 or 1 at `out[i]`; returns whether any is set.
    fn store_mask(m: Self::Mask, out: &mut [u8], i: usize) -> bool;
}

impl Lane for f64 {
    type Mask = bool;
    #[inline(always)]
    fn splat(v: f64) -> f64 {
        v
    }
    #[inline(always)]
    fn abs(self) -> f64 {
        f64::abs(self)
    }
    #[inline(always)]
    fn sqrt(self) -> f64 {
        f64::sqrt(self)
    }
    #[inline(always)]
    fn any<const K: usize>(m: [bool; K]) -> bool {
        m.iter().fold(false, |a, b| a | b)
    }
    #[inline(always)]
    fn load_mask(v: &[u8], i: usize) -> bool {
        v[i] != 0
    }
    #[inline(always)]
    fn lt(self, o: f64) -> bool {
        self < o
    }
    #[inline(always)]
    fn le(self, o: f64) -> bool {
        self <= o
    }
    #[inline(always)]
    fn gt(self, o: f64) -> bool {
        self > o
    }
    #[inline(always)]
    fn eq(self, o: f64) -> bool {
        self == o
    }
    #[inline(always)]
    fn select(m: bool, a: f64, b: f64) -> f64 {
        if m {
            a
        } else {
            b
        }
    }
    #[inline(always)]
    fn all<const K: usize>(m: [bool; K]) -> bool {
        m.iter().fold(true, |a, b| a & b)
    }
    #[inline(always)]
    fn not(m: bool) -> bool {
        !m
    }
    #[inline(always)]
    fn load(v: &[f64], i: usize) -> f64 {
        v[i]
    }
    #[inline(always)]
    fn store(self, v: &mut [f64], i: usize) {
        v[i] = self;
    }
    #[inline(always)]
    fn store_mask(m: bool, out: &mut [u8], i: usize) -> bool {
        out[i] = m as u8;
        m
    }
}

/// Four vehicles' values of one quantity. Each operation is a loop over the
/// four, which the compiler makes one SIMD instruction (two with SSE2).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct F4(pub [f64; 4]);

/// Four lanes' outcomes of a comparison.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct M4(pub [bool; 4]);

macro_rules! lanewise {
    ($trait:ident, $f:ident, $op:tt) => {
        impl $trait for F4 {
            type Output = F4;
            #[inline(always)]
            fn $f(self, o: F4) -> F4 {
                F4(std::array::from_fn(|k| self.0[k] $op o.0[k]))
            }
        }
        impl $trait<f64> for F4 {
            type Output = F4;
            #[inline(always)]
            fn $f(self, o: f64) -> F4 {
                F4(std::array::from_fn(|k| self.0[k] $op o))
            }
        }
    };
}
lanewise!(Add, add, +);
lanewise!(Sub, sub, -);
lanewise!(Mul, mul, *);
lanewise!(Div, div, /);

impl Neg for F4 {
    type Output = F4;
    #[inline(always)]
    fn neg(self) -> F4 {
        F4(std::array::from_fn(|k| -self.0[k]))
    }
}

impl Lane for F4 {
    type Mask = M4;
    #[inline(always)]
    fn splat(v: f64) -> F4 {
        F4([v; 4])
    }
    #[inline(always)]
    fn abs(self) -> F4 {
        F4(std::array::from_fn(|k| self.0[k].abs()))
    }
    #[inline(always)]
    fn sqrt(self) -> F4 {
        F4(std::array::from_fn(|k| self.0[k].sqrt()))
    }
    #[inline(always)]
    fn any<const K: usize>(m: [M4; K]) -> M4 {
        M4(std::array::from_fn(|k| m.iter().fold(false, |a, b| a | b.0[k])))
    }
    #[inline(always)]
    fn load_mask(v: &[u8], i: usize) -> M4 {
        M4(std::array::from_fn(|k| v[i + k] != 0))
    }
    #[inline(always)]
    fn lt(self, o: F4) -> M4 {
        M4(std::array::from_fn(|k| self.0[k] < o.0[k]))
    }
    #[inline(always)]
    fn le(self, o: F4) -> M4 {
        M4(std::array::from_fn(|k| self.0[k] <= o.0[k]))
    }
    #[inline(always)]
    fn gt(self, o: F4) -> M4 {
        M4(std::array::from_fn(|k| self.0[k] > o.0[k]))
    }
    #[inline(always)]
    fn eq(self, o: F4) -> M4 {
        M4(std::array::from_fn(|k| self.0[k] == o.0[k]))
    }
    #[inline(always)]
    fn select(m: M4, a: F4, b: F4) -> F4 {
        F4(std::array::from_fn(|k| if m.0[k] { a.0[k] } else { b.0[k] }))
    }
    #[inline(always)]
    fn all<const K: usize>(m: [M4; K]) -> M4 {
        M4(std::array::from_fn(|k| m.iter().fold(true, |a, b| a & b.0[k])))
    }
    #[inline(always)]
    fn not(m: M4) -> M4 {
        M4(std::array::from_fn(|k| !m.0[k]))
    }
    #[inline(always)]
    fn load(v: &[f64], i: usize) -> F4 {
        F4(v[i..i + 4].try_into().expect("four lanes"))
    }
    #[inline(always)]
    fn store(self, v: &mut [f64], i: usize) {
        v[i..i + 4].copy_from_slice(&self.0);
    }
    #[inline(always)]
    fn store_mask(m: M4, out: &mut [u8], i: usize) -> bool {
        for (o, m) in out[i..i + 4].iter_mut().zip(m.0) {
            *o = m as u8;
        }
        m.0 != [false; 4]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;
    use crate::vehicle::rk4_step;

    #[test]
    fn sin_cos_is_within_two_ulp_of_libm_over_the_circle() {
        let ulp = |v: f64| (f64::from_bits(v.abs().to_bits() + 1) - v.abs()).max(f64::MIN_POSITIVE);
        let mut rng = SplitMix64::new(7);
        let mut worst = 0.0f64;
        let edges = [-PI, -3.0 * PI / 4.0, -PI / 2.0, -PI / 4.0, 0.0, PI / 4.0, PI / 2.0, 3.0 * PI / 4.0, PI];
        let angles = (0..200_000)
            .map(|_| rng.uniform(-PI, PI))
            .chain(edges.iter().flat_map(|e| (-50..=50).map(move |k| e + k as f64 * 1e-15)));
        let mut compared = 0;
        for t in angles.filter(|t| t.abs() <= PI) {
            compared += 1;
            let (s, c) = sin_cos(t);
            let (ws, wc) = t.sin_cos();
            // Near a zero of sin or cos compare with the ulp of the unit
            // (the remainder's rounding is absolute there).
            let es = (s - ws).abs() / ulp(ws).max(ulp(1.0) / 4.0);
            let ec = (c - wc).abs() / ulp(wc).max(ulp(1.0) / 4.0);
            worst = worst.max(es).max(ec);
            assert!(es <= 2.0 && ec <= 2.0, "θ {t:e}: ({s:e}, {c:e}) against libm ({ws:e}, {wc:e})");
        }
        assert!(compared > 200_000, "only {compared} angles compared (worst {worst} ulp)");
    }

    /// Random states, controls, leader links and obstacle forces, some
    /// vehicles faulted: the path this CPU takes, the portable loop and the
    /// scalar functions of `forces.rs` and `vehicle.rs` give the same bits
    /// wherever the loop does not hand the vehicle back.
    #[test]
    fn every_path_gives_the_scalar_step_bits() {
        use crate::forces::{clip, damping, rotate_halfway};
        use crate::vehicle::body_inputs;
        let n = 4_099;
        let mut rng = SplitMix64::new(11);
        let mut now = Kinematics::zeros(n);
        let c = StepConstants {
            l: 0.5,
            dt: 0.1,
            k_vl: 0.2,
            k_iv: 0.1,
            k_f: 0.7,
            clip: 1.0,
            rotation: true,
            leader_x: 3.0,
            leader_y: -2.0,
            mass: 2.0,
            inertia: 0.3,
            runaway_speed: 1e3,
            runaway_distance: 1e8,
            vehicles: false,
            vehicles_turned: false,
        };
        let mut r = |a: f64, b: f64| rng.uniform(a, b);
        let mut lanes = |k: usize| (0..n).map(|_| r(-1.0, 1.0) * k as f64).collect::<Vec<f64>>();
        let (lead_dx, lead_dy, ob_x, ob_y, sums_x, sums_y) =
            (lanes(5), lanes(5), lanes(2), lanes(2), lanes(3), lanes(3));
        let mut rng = SplitMix64::new(12);
        let lead_on: Vec<u8> = (0..n).map(|i| (i % 3 != 0) as u8).collect();
        let ok: Vec<u8> = (0..n).map(|i| (i % 97 != 5) as u8).collect();
        // Some obstacle forces zero, as with nothing in range.
        let ob_x: Vec<f64> = ob_x.iter().enumerate().map(|(i, v)| if i % 4 == 0 { 0.0 } else { *v }).collect();
        let ob_y: Vec<f64> = ob_y.iter().enumerate().map(|(i, v)| if i % 4 == 0 { 0.0 } else { *v }).collect();
        for i in 0..n {
            let th = rng.uniform(-PI, PI);
            let v = VehicleState {
                x: rng.uniform(-100.0, 100.0),
                y: rng.uniform(-100.0, 100.0),
                theta: th,
                speed: rng.uniform(-2.0, 2.0),
                omega: rng.uniform(-1.5, 1.5),
            };
            let (s, co) = th.sin_cos();
            now.set(i, v, co, s, c.l);
        }
        let inputs = || Inputs {
            lead_dx: &lead_dx,
            lead_dy: &lead_dy,
            lead_on: &lead_on,
            ok: &ok,
            ob_x: &ob_x,
            ob_y: &ob_y,
            vv_x: &[],
            vv_y: &[],
        };
        let run = |portable: bool| {
            let mut next = Kinematics::zeros(n);
            let mut forces = ForceArrays::zeros(n);
            forces.neighbours_x.copy_from_slice(&sums_x);
            forces.neighbours_y.copy_from_slice(&sums_y);
            let mut back = vec![0u8; n];
            let (f, _) = forces.lanes_mut();
            if portable {
                integrate_lanes(&c, now.slice(0..n), inputs(), f, next.slice_mut(0..n), &mut back);
            } else {
                integrate(&c, now.slice(0..n), inputs(), f, next.slice_mut(0..n), &mut back);
            }
            (next, forces, back)
        };
        let (a, fa, ba) = run(false);
        let (b, fb, bb) = run(true);
        assert_eq!(ba, bb);
        let mut handed_back = 0;
        for i in 0..n {
            let bits = |k: &Kinematics| {
                [
                    k.x[i], k.y[i], k.theta[i], k.speed[i], k.omega[i], k.cos[i], k.sin[i], k.hx[i], k.hy[i], k.hvx[i],
                    k.hvy[i],
                ]
                .map(f64::to_bits)
            };
            let fbits = |f: &ForceArrays| {
                [
                    f.leader_x[i],
                    f.leader_y[i],
                    f.neighbours_x[i],
                    f.neighbours_y[i],
                    f.obstacles_x[i],
                    f.obstacles_y[i],
                    f.rotated_x[i],
                    f.rotated_y[i],
                    f.vehicles_x[i],
                    f.vehicles_y[i],
                    f.damping_x[i],
                    f.damping_y[i],
                    f.control_x[i],
                    f.control_y[i],
                    f.force[i],
                    f.torque[i],
                ]
                .map(f64::to_bits)
            };
            assert_eq!(bits(&a), bits(&b), "vehicle {i}");
            assert_eq!(fbits(&fa), fbits(&fb), "vehicle {i}");
            if ok[i] == 0 {
                assert!(fbits(&fa).iter().all(|b| f64::from_bits(*b) == 0.0), "faulted vehicle {i} has forces");
                continue;
            }
            // The world's scalar step before the rewrite, for this vehicle.
            let h = Vec2::new(now.hx[i], now.hy[i]);
            let hd = Vec2::new(now.hvx[i], now.hvy[i]);
            let to_leader = Vec2::new(c.leader_x, c.leader_y) - h;
            let f_vl =
                if lead_on[i] == 1 { c.k_vl * (to_leader - Vec2::new(lead_dx[i], lead_dy[i])) } else { Vec2::zeros() };
            let f_iv = c.k_iv * Vec2::new(sums_x[i], sums_y[i]);
            let f_ob = Vec2::new(ob_x[i], ob_y[i]);
            let f_rot = rotate_halfway(f_ob, to_leader);
            let f_d = damping(c.k_f, hd);
            let u = clip(f_vl + f_iv + f_rot + f_d, c.clip);
            let (acc, alpha) = body_inputs(u, now.speed[i], now.omega[i], now.cos[i], now.sin[i], c.l);
            let want = [
                f_vl.x,
                f_vl.y,
                f_iv.x,
                f_iv.y,
                f_ob.x,
                f_ob.y,
                f_rot.x,
                f_rot.y,
                0.0,
                0.0,
                f_d.x,
                f_d.y,
                u.x,
                u.y,
                c.mass * acc,
                c.inertia * alpha,
            ]
            .map(f64::to_bits);
            assert_eq!(fbits(&fa), want, "vehicle {i}'s forces");
            if ba[i] == 1 {
                handed_back += 1;
                continue;
            }
            let want = rk4_step(&now.state(i), now.cos[i], now.sin[i], u, c.l, c.dt);
            let got = a.state(i);
            assert_eq!(
                [got.x, got.y, got.theta, got.speed, got.omega].map(f64::to_bits),
                [want.x, want.y, want.theta, want.speed, want.omega].map(f64::to_bits),
                "vehicle {i}"
            );
        }
        // ω up to 1.5 rad/s turns up to 0.15 rad a step: some are handed back.
        assert!(handed_back > 0 && handed_back < n / 2, "{handed_back} handed back");
    }
}

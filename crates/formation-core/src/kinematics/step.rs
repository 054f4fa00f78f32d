//! The step itself: control, forces and RK4 for every vehicle, four at a
//! time where they go the common way.

// The core's one module with unsafe code: the AVX2 step, entered only
// on a CPU that has AVX2.
#![allow(unsafe_code)]

use super::lanes::{Lane, F4};
use super::storage::{ForcesMut, Lanes, LanesMut};
use std::f64::consts::{PI, TAU};

use super::trig::{sin_cos, small_turn};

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
    /// Whether the step stores each vehicle's whole state; without, only
    /// its speed and turn rate (what it asks for), for the wheels to move
    /// it (`imperfect::wheels`, with a lag).
    pub whole: bool,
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
    // The step stays with AVX2 where the CPU has more: compiled for
    // AVX-512 it was slower (docs/performance.md).
    #[cfg(target_arch = "x86_64")]
    {
        if widest() >= Width::Avx2 {
            // SAFETY: the CPU has AVX2, as `widest` found.
            return unsafe {
                if c.whole {
                    integrate_avx2::<true>(c, now, inputs, forces, next, handed_back)
                } else {
                    integrate_avx2::<false>(c, now, inputs, forces, next, handed_back)
                }
            };
        }
    }
    if c.whole {
        integrate_lanes::<true>(c, now, inputs, forces, next, handed_back)
    } else {
        integrate_lanes::<false>(c, now, inputs, forces, next, handed_back)
    }
}

/// The widest vector instructions the CPU offers the lanes, in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub(crate) enum Width {
    /// What the build targets (SSE2 on x86-64).
    Plain,
    Avx2,
    /// AVX-512 with its 64-bit products (DQ) and 256-bit forms (VL).
    Avx512,
}

/// What this CPU has (at most the tests' cap, in a test).
#[inline(always)]
pub(crate) fn widest() -> Width {
    #[cfg(target_arch = "x86_64")]
    let found = if std::is_x86_feature_detected!("avx512f")
        && std::is_x86_feature_detected!("avx512dq")
        && std::is_x86_feature_detected!("avx512vl")
        && std::is_x86_feature_detected!("avx512bw")
    {
        Width::Avx512
    } else if std::is_x86_feature_detected!("avx2") {
        Width::Avx2
    } else {
        Width::Plain
    };
    #[cfg(not(target_arch = "x86_64"))]
    let found = Width::Plain;
    #[cfg(test)]
    let found = found.min(tests::CAP.get());
    found
}

/// A loop written with [`Lane`]s for [`on_widest`] to compile once a width.
pub(crate) trait Kernel {
    type Out;
    /// The loop; its implementations are `#[inline(always)]`, so that it
    /// is compiled into each width's caller as that width's code.
    fn run(self) -> Self::Out;
}

/// Runs `kernel` compiled for the widest instructions the CPU has (chosen
/// at run time, as the step is): AVX-512, AVX2, or as built. Without fused
/// multiply-adds every width gives the same bits.
pub(crate) fn on_widest<K: Kernel>(kernel: K) -> K::Out {
    #[cfg(target_arch = "x86_64")]
    match widest() {
        // SAFETY: the CPU has AVX-512 F, DQ, VL and BW, as `widest` found.
        Width::Avx512 => return unsafe { on_avx512(kernel) },
        // SAFETY: the CPU has AVX2, as `widest` found.
        Width::Avx2 => return unsafe { on_avx2(kernel) },
        Width::Plain => {}
    }
    kernel.run()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq,avx512vl,avx512bw")]
unsafe fn on_avx512<K: Kernel>(kernel: K) -> K::Out {
    kernel.run()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn on_avx2<K: Kernel>(kernel: K) -> K::Out {
    kernel.run()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn integrate_avx2<const WHOLE: bool>(
    c: &StepConstants,
    now: Lanes,
    inputs: Inputs,
    forces: ForcesMut,
    next: LanesMut,
    handed_back: &mut [u8],
) -> bool {
    integrate_lanes::<WHOLE>(c, now, inputs, forces, next, handed_back)
}

/// The loop itself, inlined into each target's function so that each gets
/// its own code: four vehicles at a time as [`F4`], the rest one by one.
#[inline(always)]
pub(super) fn integrate_lanes<const WHOLE: bool>(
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
        any |= step_at::<F4, WHOLE>(c, &now, &inputs, &mut forces, &mut next, handed_back, i);
    }
    for i in four..n {
        any |= step_at::<f64, WHOLE>(c, &now, &inputs, &mut forces, &mut next, handed_back, i);
    }
    any
}

/// Steps the vehicle (or four) at `i`; returns whether any was handed back.
#[inline(always)]
fn step_at<T: Lane, const WHOLE: bool>(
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
    s.speed.store(next.speed, i);
    s.omega.store(next.omega, i);
    if !WHOLE {
        return T::store_mask(s.again, handed_back, i);
    }
    s.x.store(next.x, i);
    s.y.store(next.y, i);
    s.theta.store(next.theta, i);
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

#[cfg(test)]
pub(crate) mod tests {
    use std::cell::Cell;

    use super::Width;

    thread_local! {
        /// The widest the lanes may go on this thread.
        pub(super) static CAP: Cell<Width> = const { Cell::new(Width::Avx512) };
    }

    /// `f` run with the lanes at most `width` wide on this thread.
    pub(crate) fn at_most<R>(width: Width, f: impl FnOnce() -> R) -> R {
        let before = CAP.replace(width);
        let out = f();
        CAP.set(before);
        out
    }
}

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

mod lanes;
mod step;
mod storage;
mod trig;

pub(crate) use lanes::{Lane, F4};
pub(crate) use step::{integrate, on_widest, Inputs, Kernel, StepConstants};
#[cfg(test)]
pub(crate) use step::{tests::at_most, widest, Width};
pub(crate) use storage::{ForceArrays, ForcesMut, Kinematics, Lanes, LanesMut};
pub(crate) use trig::{sin_cos, small_turn};

#[cfg(test)]
mod tests {
    use super::step::integrate_lanes;
    use super::*;
    use crate::geometry::Vec2;
    use crate::rng::SplitMix64;
    use crate::vehicle::rk4_step;
    use crate::vehicle::VehicleState;
    use std::f64::consts::PI;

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
            whole: true,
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
                integrate_lanes::<true>(&c, now.slice(0..n), inputs(), f, next.slice_mut(0..n), &mut back);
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

//! What each vehicle senses before a step: the obstacles near it, and
//! (with the push on) the other vehicles near it.

use crate::forces::{obstacle_repulsion, vehicle_repulsion};
use crate::geometry::Vec2;
use crate::imperfect::draws::{next, normal_pair_of, unit_of, Key, Purpose};
use crate::kinematics::Kinematics;
use crate::obstacles::{ObstacleId, ObstacleSet};

use super::{Job, World};

impl World {
    /// The other vehicles' push at each handle point (beyond the paper,
    /// docs/model.md), and the bodies touching, in one pass: each vehicle's
    /// row of the vehicles near enough to push it, from [`NeighbourList`]
    /// (so linear in the vehicles), each by [`vehicle_repulsion`], summed
    /// in the row's ascending order. Each vehicle is summed alone, so large
    /// worlds split the pass into shares like the step. A faulted body
    /// still pushes and touches; a faulted vehicle is not pushed. Reads the
    /// body centres of the last `derive`.
    pub(super) fn sense_vehicles(&mut self) {
        let g = self.params.gains;
        let (r, l) = (self.params.vehicle.body_radius, self.params.vehicle.handle_distance);
        // A body pushes a handle point at most `range + r` from its centre,
        // and a handle point is `l` from its own centre; the rows reach a
        // body diameter at least, for the contacts.
        self.neighbours.update(&self.centres, (g.vehicle_range + r + l).max(2.0 * r));
        let touch2 = 4.0 * r * r;
        let (now, ok, centres, rows) = (&self.now, &self.ok, &self.centres, &self.neighbours);
        let pass = move |start: usize, vv_x: &mut [f64], vv_y: &mut [f64], touching: &mut Vec<(u32, u32)>| {
            for (k, (x, y)) in vv_x.iter_mut().zip(vv_y.iter_mut()).enumerate() {
                let a = start + k;
                let c = centres[a];
                let pushed = ok[a] != 0;
                let h = now.handle(a);
                let mut f = Vec2::zeros();
                for &b in rows.row(a) {
                    let other = centres[b as usize];
                    if b as usize > a && (c - other).norm_squared() < touch2 {
                        touching.push((a as u32, b));
                    }
                    if pushed {
                        if let Some(p) = vehicle_repulsion(g.k_vv, h, other, r, g.vehicle_range) {
                            f += p;
                        }
                    }
                }
                (*x, *y) = (f.x, f.y);
            }
        };
        let n = self.len();
        let shares = self.shares();
        if shares == 1 {
            let mut touching = std::mem::take(&mut self.vv_touching);
            touching.clear();
            pass(0, &mut self.vv_x, &mut self.vv_y, &mut touching);
            self.vv_next.extend(touching.iter().copied());
            self.vv_touching = touching;
            return;
        }
        let share = n.div_ceil(shares).next_multiple_of(8);
        let pass = &pass;
        let mut touching: Vec<Vec<(u32, u32)>> = vec![Vec::new(); n.div_ceil(share)];
        let jobs: Vec<Job<'_>> = self
            .vv_x
            .chunks_mut(share)
            .zip(self.vv_y.chunks_mut(share))
            .zip(touching.iter_mut())
            .enumerate()
            .map(|(k, ((x, y), t))| Box::new(move || pass(k * share, x, y, t)) as Job<'_>)
            .collect();
        self.parallel.as_ref().expect("shares come from a runner").run(jobs);
        self.vv_next.extend(touching.into_iter().flatten());
    }

    /// The raw obstacle force at each handle point, each body's clearance and
    /// the bodies touching an obstacle, from one pass over the obstacles near
    /// each vehicle.
    pub(super) fn sense_obstacles(&mut self) {
        self.obstacles_dirty = false;
        self.vo_next.clear();
        let n = self.len();
        if self.obstacles.is_empty() {
            if !self.sensed_nothing {
                self.ob_x.fill(0.0);
                self.ob_y.fill(0.0);
                self.ob_sensed.fill(0);
                self.clearance.fill(f64::INFINITY);
                self.sensed_nothing = true;
            }
            return;
        }
        self.sensed_nothing = false;
        let ctx = SenseContext {
            obstacles: &self.obstacles,
            now: &self.now,
            k_ob: self.params.gains.k_ob,
            rs: self.params.gains.sensing_range,
            l: self.params.vehicle.handle_distance,
            r: self.params.vehicle.body_radius,
            noise: self.params.sensing.filter(|s| s.obstacle_sigma > 0.0 || s.miss > 0.0).map(|s| Noise {
                key: Key::new(self.params.seed, Purpose::Obstacle),
                tick: self.tick,
                sigma: s.obstacle_sigma,
                miss: s.miss,
            }),
        };
        let shares = self.shares();
        let share = n.div_ceil(shares).next_multiple_of(8).max(1);
        let mut outs = self
            .ob_x
            .chunks_mut(share)
            .zip(self.ob_y.chunks_mut(share))
            .zip(self.ob_sensed.chunks_mut(share))
            .zip(self.clearance.chunks_mut(share))
            .enumerate()
            .map(|(k, (((ob_x, ob_y), sensed), clearance))| (k * share, Sensed { ob_x, ob_y, sensed, clearance }));
        if shares == 1 {
            for (start, out) in outs {
                ctx.run(start, out, &mut self.vo_next);
            }
        } else {
            let ctx = &ctx;
            let mut touching: Vec<Vec<(u32, ObstacleId)>> = vec![Vec::new(); n.div_ceil(share)];
            let jobs: Vec<Job<'_>> = touching
                .iter_mut()
                .map(|t| {
                    let (start, out) = outs.next().expect("a share per slot");
                    Box::new(move || ctx.run(start, out, t)) as Job<'_>
                })
                .collect();
            self.parallel.as_ref().expect("shares come from a runner").run(jobs);
            self.vo_next.extend(touching.into_iter().flatten());
        }
    }
}

/// What obstacle sensing reads.
struct SenseContext<'a> {
    obstacles: &'a ObstacleSet,
    now: &'a Kinematics,
    k_ob: f64,
    /// The sensing range, the handle distance and the body radius.
    rs: f64,
    l: f64,
    r: f64,
    /// Beyond the paper: sensors that err (the force only: clearances
    /// and contacts are the bodies' true ones).
    noise: Option<Noise>,
}

/// A sensor's error: the sensed point's noise, and the chance of missing
/// an obstacle for a step; drawn for each vehicle, obstacle and tick.
#[derive(Clone, Copy)]
struct Noise {
    key: Key,
    tick: u64,
    sigma: f64,
    miss: f64,
}

impl Noise {
    /// Where vehicle `i` senses the point `cp` of obstacle `id`, if it
    /// does.
    fn sensed(&self, i: usize, id: ObstacleId, cp: Vec2) -> Option<Vec2> {
        let bits = self.key.at(id.0.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ i as u64, self.tick);
        if self.miss > 0.0 && unit_of(bits) < self.miss {
            return None;
        }
        if self.sigma == 0.0 {
            return Some(cp);
        }
        let (a, b) = normal_pair_of(next(bits, 1));
        Some(cp + Vec2::new(a, b) * self.sigma)
    }
}

/// What it writes for a run of vehicles.
struct Sensed<'a> {
    ob_x: &'a mut [f64],
    ob_y: &'a mut [f64],
    sensed: &'a mut [u32],
    clearance: &'a mut [f64],
}

impl SenseContext<'_> {
    /// The raw obstacle force at each handle point of vehicles `start..`,
    /// each body's clearance, and the bodies touching an obstacle, from one
    /// pass over the obstacles near each vehicle.
    fn run(&self, start: usize, out: Sensed, touching: &mut impl Extend<(u32, ObstacleId)>) {
        let (rs, l, r) = (self.rs, self.l, self.r);
        // Clearance is reported within the sensing range, and always
        // when the body touches, however large the body is.
        let seen = rs.max(r);
        let far2 = (seen + l) * (seen + l);
        for k in 0..out.ob_x.len() {
            let i = start + k;
            let h = self.now.handle(i);
            let q = Vec2::new(self.now.x[i], self.now.y[i]);
            let mut force = Vec2::zeros();
            let mut sensed = 0u32;
            let mut nearest = f64::INFINITY;
            self.obstacles.for_each_near(h, |id, c| {
                // Neither the handle point nor the axle can be in range.
                if c.bounds_distance2(h) > far2 {
                    return;
                }
                let ((cp, inside), (cq, q_inside)) = c.closest_both(h, q);
                let dh = (h - cp).norm();
                if inside || dh <= rs {
                    let cp = match &self.noise {
                        None => Some(cp),
                        Some(n) => n.sensed(i, id, cp),
                    };
                    if let Some(cp) = cp {
                        force += obstacle_repulsion(self.k_ob, h, cp, inside, h - c.centroid);
                        sensed += 1;
                    }
                }
                let dq = if q_inside { 0.0 } else { (q - cq).norm() };
                if dq <= seen {
                    nearest = nearest.min(dq - r);
                }
                if dq <= r {
                    touching.extend([(i as u32, id)]);
                }
            });
            (out.ob_x[k], out.ob_y[k], out.sensed[k]) = (force.x, force.y, sensed);
            out.clearance[k] = nearest;
        }
    }
}

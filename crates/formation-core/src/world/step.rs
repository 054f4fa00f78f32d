//! One step of the world: the vectorised step of every vehicle (in
//! shares when the world is large), the scalar step of those it hands
//! back, the leader, then everything derived from the new state.

use crate::formation::Formation;
use crate::geometry::Vec2;
use crate::imperfect::links::Held;
use crate::imperfect::wheels;
use crate::kinematics::{self, sin_cos, ForcesMut, Inputs, Kinematics, LanesMut, StepConstants};
use crate::leader::LeaderEvent;
use crate::metrics::{ContactEvent, ContactKind, FaultReason, SimEvent};
use crate::obstacles::ObstacleId;
use crate::vehicle::{rk4_step, VehicleState};

use super::{VehicleStatus, World};

impl World {
    /// Advances the world by one step of `dt`.
    pub fn step(&mut self) {
        self.events.clear();
        let dt = self.params.dt;
        let next_tick = self.tick + 1;
        let next_time = self.epoch.1 + (next_tick - self.epoch.0) as f64 * dt;
        if self.failures.due < self.failures.schedule.len() {
            self.fail_as_scheduled(next_tick, next_time);
        }
        if let Some(links) = &mut self.links {
            let leader = self.leader.position();
            let silent = (self.failures.silent_count > 0).then_some(&self.failures.silent[..]);
            links.exchange(self.tick, self.time, dt, &self.now, leader, &self.formation, silent);
        }
        if self.obstacles_dirty {
            self.sense_obstacles();
        }
        // The push as the gains now say, not as they said at the last step
        // (it may have been off then, or had another range).
        if std::mem::take(&mut self.push_dirty) && self.params.gains.vehicle_repulsion {
            self.sense_vehicles();
            // Only the push was wanted here; the contacts are `derive`'s.
            self.vv_next.clear();
        }

        let any = self.integrate();
        // What the vectorised step handed back, and the faulted and
        // failing vehicles.
        if any || self.faulted > 0 || self.failing > 0 {
            self.step_handed_back(next_tick, next_time);
        }
        if let Some(a) = &self.params.actuation {
            let l = self.params.vehicle.handle_distance;
            // What the vectorised step handed back is done with: its
            // array is the wheels' scratch.
            let (share, scratch) = (&mut self.lag_share, &mut self.handed_back);
            wheels::apply(a, dt, l, share, &self.now, &mut self.next, &self.ok, scratch);
        }
        std::mem::swap(&mut self.now, &mut self.next);

        match self.leader.step(dt, self.time) {
            Some(LeaderEvent::Arrived { at }) => {
                self.events.push(SimEvent::LeaderArrived { tick: next_tick, time: next_time, at })
            }
            Some(LeaderEvent::TeleopTimedOut) => {
                self.events.push(SimEvent::TeleopTimedOut { tick: next_tick, time: next_time })
            }
            None => {}
        }
        self.tick = next_tick;
        self.time = next_time;
        self.derive();
    }

    /// The numbers every vehicle's step shares, as the parameters and the
    /// leader now are.
    fn step_constants(&self) -> StepConstants {
        let g = self.params.gains;
        let q_vl = self.leader.position();
        StepConstants {
            l: self.params.vehicle.handle_distance,
            dt: self.params.dt,
            k_vl: g.k_vl,
            k_iv: g.k_iv,
            k_f: g.k_f,
            clip: g.clip,
            rotation: g.rotation,
            leader_x: q_vl.x,
            leader_y: q_vl.y,
            mass: self.params.vehicle.mass,
            inertia: self.params.vehicle.inertia,
            runaway_speed: self.params.runaway_speed,
            runaway_distance: self.params.runaway_distance,
            vehicles: g.vehicle_repulsion,
            vehicles_turned: g.vehicle_rotation,
            // Lagging wheels move every vehicle the step integrates themselves.
            whole: !self.params.actuation.is_some_and(|a| a.lag > 0.0),
        }
    }

    /// The vectorised step of every vehicle into `next`, in shares at once
    /// when the world is large. Returns whether any vehicle was handed back.
    fn integrate(&mut self) -> bool {
        let n = self.len();
        let (lead_dx, lead_dy) = match &self.links {
            Some(l) => (&l.lead_dx, &l.lead_dy),
            None => (&self.lead_dx, &self.lead_dy),
        };
        let ctx = StepContext {
            constants: self.step_constants(),
            formation: &self.formation,
            now: &self.now,
            heard: self.links.as_ref().map(|l| l.heard()),
            inputs: Inputs {
                lead_dx,
                lead_dy,
                lead_on: &self.lead_on,
                ok: &self.ok,
                ob_x: &self.ob_x,
                ob_y: &self.ob_y,
                vv_x: &self.vv_x,
                vv_y: &self.vv_y,
            },
        };
        let shares = self.shares();
        let (forces, sensed) = self.forces.lanes_mut();
        sensed.copy_from_slice(&self.ob_sensed);
        let out = StepOutput { forces, handed_back: &mut self.handed_back, next: self.next.slice_mut(0..n) };
        if shares == 1 {
            return ctx.run(0, out);
        }
        // Contiguous shares, each a multiple of 8 vehicles but the last:
        // every vehicle is computed alone, so the split changes no bit.
        let share = n.div_ceil(shares).next_multiple_of(8);
        let mut handed_back = vec![false; n.div_ceil(share)];
        let mut jobs: Vec<Job<'_>> = Vec::with_capacity(handed_back.len());
        let mut rest = Some(out);
        let ctx = &ctx;
        for (k, any) in handed_back.iter_mut().enumerate() {
            let start = k * share;
            let all = rest.take().expect("a share per slot");
            let mine = if n - start > share {
                let (mine, later) = all.split_at(share);
                rest = Some(later);
                mine
            } else {
                all
            };
            jobs.push(Box::new(move || *any = ctx.run(start, mine)));
        }
        self.parallel.as_ref().expect("shares come from a runner").run(jobs);
        handed_back.contains(&true)
    }

    /// Steps again in scalar code the vehicles the vectorised step handed
    /// back, faulting those that went non-finite or ran away, and holds the
    /// faulted vehicles where they were.
    fn step_handed_back(&mut self, next_tick: u64, next_time: f64) {
        let (l, dt) = (self.params.vehicle.handle_distance, self.params.dt);
        for i in 0..self.len() {
            if self.ok[i] == 0 {
                self.next.copy_from(&self.now, i);
                self.forces.sensed[i] = 0;
                continue;
            }
            // A drifting vehicle's controller asks for nothing.
            let drifting = self.failing > 0 && self.failures.now[i] == Some(crate::imperfect::Failure::Drift);
            if self.handed_back[i] == 0 && !drifting {
                continue;
            }
            if drifting {
                (self.forces.control_x[i], self.forces.control_y[i]) = (0.0, 0.0);
            }
            let x = self.now.state(i);
            let (c, s) = (self.now.cos[i], self.now.sin[i]);
            let u = Vec2::new(self.forces.control_x[i], self.forces.control_y[i]);
            let next = rk4_step(&x, c, s, u, l, dt);
            let fault = if !next.is_finite() {
                Some(FaultReason::NonFinite)
            } else if next.speed.abs() > self.params.runaway_speed
                || (next.omega * l).abs() > self.params.runaway_speed
                || next.x.abs().max(next.y.abs()) > self.params.runaway_distance
            {
                Some(FaultReason::Runaway)
            } else {
                None
            };
            if let Some(reason) = fault {
                // Held where it was, at rest, and no longer integrated.
                self.status[i] = VehicleStatus::Faulted(reason);
                self.ok[i] = 0;
                self.faulted += 1;
                self.events.push(SimEvent::VehicleFaulted { tick: next_tick, time: next_time, vehicle: i, reason });
                self.next.set(i, VehicleState { speed: 0.0, omega: 0.0, ..x }, c, s, l);
            } else {
                let (s1, c1) = sin_cos(next.theta);
                self.next.set(i, next, c1, s1, l);
            }
        }
    }

    /// Recomputes everything derived from the current state: the obstacle
    /// terms of the next step, clearances, formation errors, contacts and
    /// the metrics.
    pub(super) fn derive(&mut self) {
        self.sense_obstacles();
        let n = self.len();
        let q_vl = self.leader.position();
        let shape = self.formation.shape();
        let mut sum2 = 0.0;
        let mut max = 0.0f64;
        for (i, (e_out, s)) in self.error.iter_mut().zip(shape).enumerate() {
            let e = (self.now.handle(i) - (q_vl + s)).norm();
            *e_out = e;
            sum2 += e * e;
            max = max.max(e);
        }

        let r = self.params.vehicle.body_radius;
        let (tick, time) = (self.tick, self.time);
        // Vehicle-obstacle contacts: `sense_obstacles` collected the pairs.
        let mut vo_new: Vec<(u32, ObstacleId)> = self.vo_next.difference(&self.vo_active).copied().collect();
        vo_new.sort_unstable();
        for (v, id) in vo_new {
            self.metrics.vehicle_obstacle_contacts += 1;
            self.events.push(SimEvent::Contact(ContactEvent {
                tick,
                time,
                kind: ContactKind::VehicleObstacle { vehicle: v as usize, obstacle: id },
            }));
        }
        std::mem::swap(&mut self.vo_active, &mut self.vo_next);

        // Vehicle-vehicle contacts: from the push's rows when it is on
        // (they reach at least a body diameter), else from a tracker.
        self.centres.clear();
        self.centres.extend(self.now.x.iter().zip(&self.now.y).map(|(x, y)| Vec2::new(*x, *y)));
        self.vv_next.clear();
        let vv_next = &mut self.vv_next;
        let push = self.params.gains.vehicle_repulsion;
        if push {
            self.sense_vehicles();
        } else {
            self.contact_tracker.overlapping_pairs(&self.centres, r, |a, b| {
                vv_next.insert((a as u32, b as u32));
            });
        }
        let mut vv_new: Vec<(u32, u32)> = self.vv_next.difference(&self.vv_active).copied().collect();
        vv_new.sort_unstable();
        for (a, b) in vv_new {
            self.metrics.vehicle_vehicle_contacts += 1;
            self.events.push(SimEvent::Contact(ContactEvent {
                tick,
                time,
                kind: ContactKind::VehicleVehicle { a: a as usize, b: b as usize },
            }));
        }
        std::mem::swap(&mut self.vv_active, &mut self.vv_next);

        let min_clearance = self.clearance.iter().copied().fold(f64::INFINITY, f64::min);
        let m = &mut self.metrics;
        m.tick = tick;
        m.time = time;
        m.formation_error_max = max;
        m.formation_error_rms = (sum2 / n as f64).sqrt();
        m.min_clearance = min_clearance.is_finite().then_some(min_clearance);
        if let Some(c) = m.min_clearance {
            m.min_clearance_run = Some(m.min_clearance_run.map_or(c, |r| r.min(c)));
        }
        m.contacts = m.vehicle_obstacle_contacts + m.vehicle_vehicle_contacts;
        m.active_contacts = self.vo_active.len() + self.vv_active.len();
        m.faulted = self.faulted;
        m.failing = self.failing;
    }
}

/// One share of a step, for a [`Parallel`] runner.
pub type Job<'a> = Box<dyn FnOnce() + Send + 'a>;

/// A way to run several jobs at once, given by the caller: the core starts
/// no thread of its own. `run` must run every job and return only when all
/// have finished (a scoped thread pool, for instance).
pub trait Parallel: Send + Sync {
    /// How many jobs it runs at once, at most.
    fn threads(&self) -> usize;
    /// Runs every job, at most [`threads`](Parallel::threads) at once, and
    /// returns when all have finished.
    fn run(&self, jobs: Vec<Job<'_>>);
}

/// Below this many vehicles per thread a step is not split.
pub(super) const PARALLEL_SHARE: usize = 8_192;

/// What every share of a step reads.
struct StepContext<'a> {
    constants: StepConstants,
    formation: &'a Formation,
    now: &'a Kinematics,
    /// With links modelled: the neighbours' handle points as each link
    /// last received them, in link order.
    heard: Option<&'a [Held]>,
    inputs: Inputs<'a>,
}

/// What one share of a step writes: its vehicles' elements of each array.
struct StepOutput<'a> {
    forces: ForcesMut<'a>,
    handed_back: &'a mut [u8],
    next: LanesMut<'a>,
}

impl<'a> StepOutput<'a> {
    fn split_at(self, mid: usize) -> (StepOutput<'a>, StepOutput<'a>) {
        let (fa, fb) = self.forces.split_at(mid);
        let (ha, hb) = self.handed_back.split_at_mut(mid);
        let (na, nb) = self.next.split_at(mid);
        (StepOutput { forces: fa, handed_back: ha, next: na }, StepOutput { forces: fb, handed_back: hb, next: nb })
    }
}

impl StepContext<'_> {
    /// Vehicles `start..start + out.len()`: their neighbour sums (the one
    /// irregular read, so in scalar code), then their vectorised step.
    /// Returns whether any vehicle was handed back.
    fn run(&self, start: usize, out: StepOutput) -> bool {
        let now = self.now;
        let f = &self.formation;
        let len = out.handed_back.len();
        for (k, (sx, sy)) in out.forces.neighbours_x.iter_mut().zip(out.forces.neighbours_y.iter_mut()).enumerate() {
            let i = start + k;
            let (hx, hy) = (now.hx[i], now.hy[i]);
            // `Σ (h_j - h_i - d_ij)` in `Vec2`'s order of operations.
            let (mut x, mut y) = (0.0, 0.0);
            match self.heard {
                None => {
                    for link in f.links(i) {
                        let j = f.neighbour[link] as usize;
                        let d = f.neighbour_offset[link];
                        x += now.hx[j] - hx - d.x;
                        y += now.hy[j] - hy - d.y;
                    }
                }
                Some(heard) => {
                    for link in f.links(i) {
                        let d = f.neighbour_offset[link];
                        x += heard[link].x - hx - d.x;
                        y += heard[link].y - hy - d.y;
                    }
                }
            }
            (*sx, *sy) = (x, y);
        }
        let range = start..start + len;
        let i = &self.inputs;
        let inputs = Inputs {
            lead_dx: &i.lead_dx[range.clone()],
            lead_dy: &i.lead_dy[range.clone()],
            lead_on: &i.lead_on[range.clone()],
            ok: &i.ok[range.clone()],
            ob_x: &i.ob_x[range.clone()],
            ob_y: &i.ob_y[range.clone()],
            vv_x: &i.vv_x[range.clone()],
            vv_y: &i.vv_y[range.clone()],
        };
        kinematics::integrate(&self.constants, now.slice(range), inputs, out.forces, out.next, out.handed_back)
    }
}

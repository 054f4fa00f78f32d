//! The world: vehicles, formation, obstacles and leader, advanced one step at
//! a time. Commands between steps change the leader, the obstacles or the
//! gains; each is validated first and either applies whole or not at all.

use std::sync::Arc;

use rustc_hash::FxHashSet;
use thiserror::Error;

use super::contacts::{ContactTracker, NeighbourList};
use super::forces::{obstacle_repulsion, vehicle_repulsion, ForceBreakdown};
use super::formation::{Formation, FormationError, FormationSpec};
use super::geometry::Vec2;
use super::kinematics::{self, sin_cos, ForceArrays, ForcesMut, Inputs, Kinematics, LanesMut, StepConstants};
use super::leader::{LeaderError, LeaderEvent, LeaderMode, LeaderState, VirtualLeader};
use super::metrics::{ContactEvent, ContactKind, FaultReason, Metrics, SimEvent};
use super::obstacles::{ObstacleError, ObstacleId, ObstacleSet, ObstacleShape};
use super::params::{Gains, LeaderParameters, ParameterError, SimParameters, MAX_MAGNITUDE};
use super::vehicle::{rk4_step, VehicleState};

/// Everything needed to build a world.
#[derive(Debug, Clone, PartialEq)]
pub struct WorldSpec {
    pub params: SimParameters,
    /// Initial states, one per formation vehicle.
    pub vehicles: Vec<VehicleState>,
    pub formation: FormationSpec,
    pub obstacles: Vec<(ObstacleId, ObstacleShape)>,
    pub leader_position: Vec2,
    pub leader_mode: LeaderMode,
}

/// A spec that cannot be built, with the field at fault.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum SpecError {
    #[error(transparent)]
    Parameters(#[from] ParameterError),
    #[error(transparent)]
    Formation(#[from] FormationError),
    #[error("vehicles: {vehicles} initial states for a formation of {formation} vehicles")]
    VehicleCount { vehicles: usize, formation: usize },
    #[error("vehicles[{index}].{field}: {message}")]
    Vehicle { index: usize, field: &'static str, message: String },
    #[error("obstacles[{index}].{error}")]
    Obstacle { index: usize, error: ObstacleError },
    #[error("leader.{0}")]
    Leader(LeaderError),
}

impl SpecError {
    /// The dotted path of the offending field.
    pub fn field(&self) -> String {
        match self {
            SpecError::Parameters(e) => e.field.clone(),
            SpecError::Formation(FormationError::Invalid { field, .. }) => field.clone(),
            SpecError::Formation(_) => "formation".into(),
            SpecError::VehicleCount { .. } => "vehicles".into(),
            SpecError::Vehicle { index, field, .. } => format!("vehicles[{index}].{field}"),
            SpecError::Obstacle { index, error } => match error {
                ObstacleError::Invalid { field, .. } => format!("obstacles[{index}].{field}"),
                _ => format!("obstacles[{index}].id"),
            },
            SpecError::Leader(e) => format!("leader.{}", e.field),
        }
    }
}

/// Whether a vehicle is integrating normally.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VehicleStatus {
    Ok,
    /// Flagged and held at its last good state, at rest.
    Faulted(FaultReason),
}

/// One simulated formation.
pub struct World {
    params: SimParameters,
    formation: Formation,
    obstacles: ObstacleSet,
    leader: VirtualLeader,
    tick: u64,
    time: f64,
    /// Tick and time at the last change of `dt`; time is counted from them
    /// as a product, not a running sum, so that it does not drift.
    epoch: (u64, f64),

    // The current state and what is derived from it, per vehicle.
    now: Kinematics,
    status: Vec<VehicleStatus>,
    /// How many vehicles are not `Ok`.
    faulted: usize,
    /// Raw obstacle force at the current handle point and the number sensed.
    ob_x: Vec<f64>,
    ob_y: Vec<f64>,
    ob_sensed: Vec<u32>,
    /// Each vehicle's leader offset as the vectorised step reads it, and
    /// whether it has one; 1 for each vehicle whose status is `Ok`.
    lead_dx: Vec<f64>,
    lead_dy: Vec<f64>,
    lead_on: Vec<u8>,
    ok: Vec<u8>,
    /// Whether the obstacle arrays hold the nothing of an empty scene.
    sensed_nothing: bool,
    /// Clearance of each body disc, `INFINITY` when nothing is in range.
    clearance: Vec<f64>,
    error: Vec<f64>,
    forces: ForceArrays,
    obstacles_dirty: bool,
    /// The push's gains changed since it was last computed.
    push_dirty: bool,

    // Scratch for the next state, swapped in after each step: the
    // vehicles the vectorised step handed back, and the state.
    handed_back: Vec<u8>,
    next: Kinematics,
    /// What runs a large world's shares of a step at once, if anything.
    parallel: Option<Arc<dyn Parallel>>,

    contact_tracker: ContactTracker,
    centres: Vec<Vec2>,
    /// With `gains.vehicle_repulsion`: the other vehicles' push at each
    /// handle point, the vehicles near enough to push each (which then
    /// give the contacts too, in place of `contact_tracker`), and the
    /// pairs found touching by that pass.
    vv_x: Vec<f64>,
    vv_y: Vec<f64>,
    neighbours: NeighbourList,
    vv_touching: Vec<(u32, u32)>,
    vv_active: FxHashSet<(u32, u32)>,
    vv_next: FxHashSet<(u32, u32)>,
    vo_active: FxHashSet<(u32, ObstacleId)>,
    vo_next: FxHashSet<(u32, ObstacleId)>,

    events: Vec<SimEvent>,
    metrics: Metrics,
}

impl World {
    pub fn new(spec: WorldSpec) -> Result<Self, SpecError> {
        let WorldSpec { params, vehicles, formation, obstacles: obstacle_list, leader_position, leader_mode } = spec;
        params.validate()?;
        let formation = Formation::new(formation)?;
        if vehicles.len() != formation.len() {
            return Err(SpecError::VehicleCount { vehicles: vehicles.len(), formation: formation.len() });
        }
        for (index, v) in vehicles.iter().enumerate() {
            for (field, value) in [("x", v.x), ("y", v.y), ("theta", v.theta), ("speed", v.speed), ("omega", v.omega)] {
                if !value.is_finite() || value.abs() > MAX_MAGNITUDE {
                    return Err(SpecError::Vehicle {
                        index,
                        field,
                        message: format!("must be finite and at most {MAX_MAGNITUDE:e} in size, got {value}"),
                    });
                }
            }
        }
        let mut obstacles = ObstacleSet::new(Self::reach(&params));
        for (index, (id, shape)) in obstacle_list.into_iter().enumerate() {
            obstacles.insert(id, shape).map_err(|error| SpecError::Obstacle { index, error })?;
        }
        if !(leader_position.x.is_finite() && leader_position.y.is_finite()) || leader_position.amax() > MAX_MAGNITUDE {
            return Err(SpecError::Leader(LeaderError { field: "position".into(), message: "must be finite".into() }));
        }
        let mut leader = VirtualLeader::new(leader_position, params.leader);
        leader.set_mode(leader_mode, 0.0).map_err(SpecError::Leader)?;

        let n = vehicles.len();
        let mut world = World {
            params,
            formation,
            obstacles,
            leader,
            tick: 0,
            time: 0.0,
            epoch: (0, 0.0),
            now: Kinematics::zeros(n),
            status: vec![VehicleStatus::Ok; n],
            faulted: 0,
            ob_x: vec![0.0; n],
            ob_y: vec![0.0; n],
            ob_sensed: vec![0; n],
            lead_dx: Vec::with_capacity(n),
            lead_dy: Vec::with_capacity(n),
            lead_on: Vec::with_capacity(n),
            ok: vec![1; n],
            sensed_nothing: false,
            clearance: vec![f64::INFINITY; n],
            error: vec![0.0; n],
            forces: ForceArrays::zeros(n),
            obstacles_dirty: false,
            push_dirty: false,
            handed_back: vec![0; n],
            next: Kinematics::zeros(n),
            parallel: None,
            contact_tracker: ContactTracker::default(),
            centres: Vec::with_capacity(n),
            vv_x: vec![0.0; n],
            vv_y: vec![0.0; n],
            neighbours: NeighbourList::default(),
            vv_touching: Vec::new(),
            vv_active: FxHashSet::default(),
            vv_next: FxHashSet::default(),
            vo_active: FxHashSet::default(),
            vo_next: FxHashSet::default(),
            events: Vec::new(),
            metrics: Metrics::default(),
        };
        let l = world.params.vehicle.handle_distance;
        for d in &world.formation.leader_offset {
            let d = d.unwrap_or_else(Vec2::zeros);
            world.lead_dx.push(d.x);
            world.lead_dy.push(d.y);
        }
        world.lead_on.extend(world.formation.leader_offset.iter().map(|d| d.is_some() as u8));
        for (i, v) in vehicles.iter().enumerate() {
            let v = VehicleState { theta: super::geometry::wrap_angle(v.theta), ..*v };
            let (s, c) = sin_cos(v.theta);
            world.now.set(i, v, c, s, l);
        }
        // Contacts present at the start become events of tick 0.
        world.derive();
        Ok(world)
    }

    /// How far the obstacle index must see from a handle point: the sensing
    /// range for forces, and the axle's clearance within that range too.
    fn reach(params: &SimParameters) -> f64 {
        params.gains.sensing_range.max(params.vehicle.body_radius) + params.vehicle.handle_distance
    }

    // ----- Reading the world -----

    pub fn params(&self) -> &SimParameters {
        &self.params
    }
    pub fn formation(&self) -> &Formation {
        &self.formation
    }
    pub fn obstacles(&self) -> &ObstacleSet {
        &self.obstacles
    }
    pub fn leader(&self) -> LeaderState {
        self.leader.state()
    }
    pub fn leader_position(&self) -> Vec2 {
        self.leader.position()
    }
    pub fn tick(&self) -> u64 {
        self.tick
    }
    pub fn time(&self) -> f64 {
        self.time
    }
    pub fn len(&self) -> usize {
        self.now.len()
    }
    pub fn is_empty(&self) -> bool {
        self.now.len() == 0
    }
    /// Every vehicle's state.
    pub fn vehicles(&self) -> Vehicles<'_> {
        Vehicles { k: &self.now }
    }
    /// Every handle point `h`.
    pub fn handle_points(&self) -> Points<'_> {
        Points { x: &self.now.hx, y: &self.now.hy }
    }
    /// Every handle point's velocity `ḣ`.
    pub fn handle_velocities(&self) -> Points<'_> {
        Points { x: &self.now.hvx, y: &self.now.hvy }
    }
    pub fn status(&self) -> &[VehicleStatus] {
        &self.status
    }
    /// Each vehicle's formation error (distance of its handle point from
    /// where the formation puts it).
    pub fn formation_errors(&self) -> &[f64] {
        &self.error
    }
    /// Each vehicle's clearance, when an obstacle is within range.
    pub fn clearance(&self, i: usize) -> Option<f64> {
        self.clearance.get(i).copied().filter(|c| c.is_finite())
    }
    /// Where the formation currently puts each handle point.
    pub fn target(&self, i: usize) -> Vec2 {
        self.leader.position() + self.formation.shape()[i]
    }
    /// The forces of the last step (all zero before the first).
    pub fn forces(&self) -> Forces<'_> {
        Forces { f: &self.forces }
    }
    pub fn metrics(&self) -> &Metrics {
        &self.metrics
    }
    /// The events of the last step (or of construction, before the first).
    pub fn events(&self) -> &[SimEvent] {
        &self.events
    }

    // ----- Commands -----

    pub fn set_leader_mode(&mut self, mode: LeaderMode) -> Result<(), LeaderError> {
        self.leader.set_mode(mode, self.time)
    }

    pub fn set_leader_limits(&mut self, limits: LeaderParameters) -> Result<(), ParameterError> {
        limits.validate()?;
        self.leader.set_limits(limits).map_err(|e| ParameterError::new(format!("leader.{}", e.field), e.message))?;
        self.params.leader = limits;
        Ok(())
    }

    pub fn set_gains(&mut self, gains: Gains) -> Result<(), ParameterError> {
        gains.validate()?;
        self.params.gains = gains;
        self.obstacles.set_reach(Self::reach(&self.params));
        self.obstacles_dirty = true;
        self.push_dirty = true;
        Ok(())
    }

    /// Changes the integration step from the next step on.
    pub fn set_dt(&mut self, dt: f64) -> Result<(), ParameterError> {
        SimParameters { dt, ..self.params }.validate()?;
        self.params.dt = dt;
        self.epoch = (self.tick, self.time);
        Ok(())
    }

    pub fn add_obstacle(&mut self, id: ObstacleId, shape: ObstacleShape) -> Result<(), ObstacleError> {
        self.obstacles.insert(id, shape)?;
        self.obstacles_dirty = true;
        Ok(())
    }

    pub fn replace_obstacle(&mut self, id: ObstacleId, shape: ObstacleShape) -> Result<(), ObstacleError> {
        self.obstacles.replace(id, shape)?;
        self.obstacles_dirty = true;
        Ok(())
    }

    pub fn translate_obstacle(&mut self, id: ObstacleId, delta: Vec2) -> Result<(), ObstacleError> {
        self.obstacles.translate(id, delta)?;
        self.obstacles_dirty = true;
        Ok(())
    }

    pub fn remove_obstacle(&mut self, id: ObstacleId) -> Result<ObstacleShape, ObstacleError> {
        let shape = self.obstacles.remove(id)?;
        self.obstacles_dirty = true;
        Ok(shape)
    }

    /// Lets `runner` run a large world's step in shares at once (none to
    /// step on the caller's thread alone). Worlds of fewer than 16,384
    /// vehicles are stepped whole whatever it says. The results are the
    /// same bits for any runner and any number of shares.
    pub fn set_parallel(&mut self, runner: Option<Arc<dyn Parallel>>) {
        self.parallel = runner;
    }

    /// How many shares a step of `n` vehicles is cut into.
    fn shares(&self) -> usize {
        self.parallel.as_ref().map_or(1, |p| p.threads()).min(self.len() / PARALLEL_SHARE).max(1)
    }

    // ----- Stepping -----

    /// Advances the world by one step of `dt`.
    pub fn step(&mut self) {
        self.events.clear();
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
        let n = self.len();
        let l = self.params.vehicle.handle_distance;
        let dt = self.params.dt;
        let next_tick = self.tick + 1;
        let next_time = self.epoch.1 + (next_tick - self.epoch.0) as f64 * dt;

        let g = self.params.gains;
        let q_vl = self.leader.position();
        let ctx = StepContext {
            constants: StepConstants {
                l,
                dt,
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
            },
            formation: &self.formation,
            now: &self.now,
            inputs: Inputs {
                lead_dx: &self.lead_dx,
                lead_dy: &self.lead_dy,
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
        let any = if shares == 1 {
            ctx.run(0, out)
        } else {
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
        };

        // What the vectorised step handed back, and the faulted vehicles.
        if any || self.faulted > 0 {
            for i in 0..n {
                if self.ok[i] == 0 {
                    self.next.copy_from(&self.now, i);
                    self.forces.sensed[i] = 0;
                    continue;
                }
                if self.handed_back[i] == 0 {
                    continue;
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

    /// Recomputes everything derived from the current state: the obstacle
    /// terms of the next step, clearances, formation errors, contacts and
    /// the metrics.
    fn derive(&mut self) {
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
    }

    /// The other vehicles' push at each handle point (beyond the paper,
    /// docs/model.md), and the bodies touching, in one pass: each vehicle's
    /// row of the vehicles near enough to push it, from [`NeighbourList`]
    /// (so linear in the vehicles), each by [`vehicle_repulsion`], summed
    /// in the row's ascending order. Each vehicle is summed alone, so large
    /// worlds split the pass into shares like the step. A faulted body
    /// still pushes and touches; a faulted vehicle is not pushed. Reads the
    /// body centres of the last `derive`.
    fn sense_vehicles(&mut self) {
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
    fn sense_obstacles(&mut self) {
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

/// One share of a step, for a [`Parallel`] runner.
pub type Job<'a> = Box<dyn FnOnce() + Send + 'a>;

/// A way to run several jobs at once, given by the caller: the core starts
/// no thread of its own. `run` must run every job and return only when all
/// have finished (a scoped thread pool, for instance).
pub trait Parallel: Send + Sync {
    /// How many jobs it runs at once, at most.
    fn threads(&self) -> usize;
    fn run(&self, jobs: Vec<Job<'_>>);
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
                    force += obstacle_repulsion(self.k_ob, h, cp, inside, h - c.centroid);
                    sensed += 1;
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

/// Below this many vehicles per thread a step is not split.
const PARALLEL_SHARE: usize = 8_192;

/// What every share of a step reads.
struct StepContext<'a> {
    constants: StepConstants,
    formation: &'a Formation,
    now: &'a Kinematics,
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
            for link in f.links(i) {
                let j = f.neighbour[link] as usize;
                let d = f.neighbour_offset[link];
                x += now.hx[j] - hx - d.x;
                y += now.hy[j] - hy - d.y;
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

/// The forces of the last step, read from the world's arrays.
#[derive(Clone, Copy)]
pub struct Forces<'a> {
    f: &'a ForceArrays,
}

impl<'a> Forces<'a> {
    pub fn len(&self) -> usize {
        self.f.force.len()
    }
    pub fn is_empty(&self) -> bool {
        self.f.force.is_empty()
    }
    /// Vehicle `i`'s forces; panics when there is no vehicle `i`.
    pub fn get(&self, i: usize) -> ForceBreakdown {
        let f = self.f;
        ForceBreakdown {
            leader: Vec2::new(f.leader_x[i], f.leader_y[i]),
            neighbours: Vec2::new(f.neighbours_x[i], f.neighbours_y[i]),
            obstacles: Vec2::new(f.obstacles_x[i], f.obstacles_y[i]),
            obstacles_rotated: Vec2::new(f.rotated_x[i], f.rotated_y[i]),
            vehicles: Vec2::new(f.vehicles_x[i], f.vehicles_y[i]),
            damping: Vec2::new(f.damping_x[i], f.damping_y[i]),
            control: Vec2::new(f.control_x[i], f.control_y[i]),
            force: f.force[i],
            torque: f.torque[i],
            obstacles_sensed: f.sensed[i],
        }
    }
    pub fn iter(&self) -> impl ExactSizeIterator<Item = ForceBreakdown> + 'a {
        let me = *self;
        (0..me.len()).map(move |i| me.get(i))
    }
    pub fn to_vec(&self) -> Vec<ForceBreakdown> {
        self.iter().collect()
    }
}

/// Every vehicle's state, read from the world's arrays.
#[derive(Clone, Copy)]
pub struct Vehicles<'a> {
    k: &'a Kinematics,
}

impl<'a> Vehicles<'a> {
    pub fn len(&self) -> usize {
        self.k.len()
    }
    pub fn is_empty(&self) -> bool {
        self.k.len() == 0
    }
    /// Vehicle `i`'s state; panics when there is no vehicle `i`.
    pub fn get(&self, i: usize) -> VehicleState {
        self.k.state(i)
    }
    pub fn iter(&self) -> VehicleIter<'a> {
        VehicleIter { k: self.k, next: 0 }
    }
    pub fn to_vec(&self) -> Vec<VehicleState> {
        self.iter().collect()
    }
}

impl<'a> IntoIterator for Vehicles<'a> {
    type Item = VehicleState;
    type IntoIter = VehicleIter<'a>;
    fn into_iter(self) -> Self::IntoIter {
        self.iter()
    }
}

/// The vehicles' states in order.
pub struct VehicleIter<'a> {
    k: &'a Kinematics,
    next: usize,
}

impl Iterator for VehicleIter<'_> {
    type Item = VehicleState;
    fn next(&mut self) -> Option<VehicleState> {
        (self.next < self.k.len()).then(|| {
            self.next += 1;
            self.k.state(self.next - 1)
        })
    }
    fn size_hint(&self) -> (usize, Option<usize>) {
        let left = self.k.len() - self.next;
        (left, Some(left))
    }
}

impl ExactSizeIterator for VehicleIter<'_> {}

/// A point per vehicle (its handle point, or that point's velocity).
#[derive(Clone, Copy)]
pub struct Points<'a> {
    x: &'a [f64],
    y: &'a [f64],
}

impl<'a> Points<'a> {
    pub fn len(&self) -> usize {
        self.x.len()
    }
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }
    /// Vehicle `i`'s point; panics when there is no vehicle `i`.
    pub fn get(&self, i: usize) -> Vec2 {
        Vec2::new(self.x[i], self.y[i])
    }
    pub fn iter(&self) -> PointIter<'a> {
        self.x.iter().zip(self.y.iter()).map(|(x, y)| Vec2::new(*x, *y))
    }
    pub fn to_vec(&self) -> Vec<Vec2> {
        self.iter().collect()
    }
}

impl<'a> IntoIterator for Points<'a> {
    type Item = Vec2;
    type IntoIter = PointIter<'a>;
    fn into_iter(self) -> Self::IntoIter {
        self.iter()
    }
}

/// The points of [`Points`] in order.
pub type PointIter<'a> = std::iter::Map<
    std::iter::Zip<std::slice::Iter<'a, f64>, std::slice::Iter<'a, f64>>,
    fn((&'a f64, &'a f64)) -> Vec2,
>;

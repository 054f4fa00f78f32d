//! The world: vehicles, formation, obstacles and leader, advanced one step at
//! a time. Commands between steps change the leader, the obstacles or the
//! gains; each is validated first and either applies whole or not at all.

use rustc_hash::FxHashSet;
use thiserror::Error;

use super::contacts::ContactTracker;
use super::forces::{clip, damping, obstacle_repulsion, rotate_halfway, ForceBreakdown};
use super::formation::{Formation, FormationError, FormationSpec};
use super::geometry::Vec2;
use super::leader::{LeaderError, LeaderEvent, LeaderMode, LeaderState, VirtualLeader};
use super::metrics::{ContactEvent, ContactKind, FaultReason, Metrics, SimEvent};
use super::obstacles::{ObstacleError, ObstacleId, ObstacleSet, ObstacleShape};
use super::params::{Gains, LeaderParameters, ParameterError, SimParameters, MAX_MAGNITUDE};
use super::vehicle::{body_inputs, handle_velocity, rk4_step, VehicleState};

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
    states: Vec<VehicleState>,
    cos_sin: Vec<(f64, f64)>,
    handle: Vec<Vec2>,
    handle_vel: Vec<Vec2>,
    status: Vec<VehicleStatus>,
    /// Raw obstacle force at the current handle point and the number sensed.
    obstacle_force: Vec<(Vec2, u32)>,
    /// Clearance of each body disc, `INFINITY` when nothing is in range.
    clearance: Vec<f64>,
    error: Vec<f64>,
    forces: Vec<ForceBreakdown>,
    obstacles_dirty: bool,

    // Scratch for the next state, swapped in after each step.
    next_states: Vec<VehicleState>,
    next_cos_sin: Vec<(f64, f64)>,
    next_handle: Vec<Vec2>,
    next_handle_vel: Vec<Vec2>,

    contact_tracker: ContactTracker,
    centres: Vec<Vec2>,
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
            for (field, value) in
                [("x", v.x), ("y", v.y), ("theta", v.theta), ("speed", v.speed), ("omega", v.omega)]
            {
                if !value.is_finite() || value.abs() > MAX_MAGNITUDE {
                    return Err(SpecError::Vehicle { index, field, message: format!("must be finite and at most {MAX_MAGNITUDE:e} in size, got {value}") });
                }
            }
        }
        let mut obstacles = ObstacleSet::new(Self::reach(&params));
        for (index, (id, shape)) in obstacle_list.into_iter().enumerate() {
            obstacles.insert(id, shape).map_err(|error| SpecError::Obstacle { index, error })?;
        }
        if !(leader_position.x.is_finite() && leader_position.y.is_finite())
            || leader_position.amax() > MAX_MAGNITUDE
        {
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
            states: vehicles.iter().map(|v| VehicleState { theta: super::geometry::wrap_angle(v.theta), ..*v }).collect(),
            cos_sin: vec![(1.0, 0.0); n],
            handle: vec![Vec2::zeros(); n],
            handle_vel: vec![Vec2::zeros(); n],
            status: vec![VehicleStatus::Ok; n],
            obstacle_force: vec![(Vec2::zeros(), 0); n],
            clearance: vec![f64::INFINITY; n],
            error: vec![0.0; n],
            forces: vec![ForceBreakdown::default(); n],
            obstacles_dirty: false,
            next_states: Vec::with_capacity(n),
            next_cos_sin: Vec::with_capacity(n),
            next_handle: Vec::with_capacity(n),
            next_handle_vel: Vec::with_capacity(n),
            contact_tracker: ContactTracker::default(),
            centres: Vec::with_capacity(n),
            vv_active: FxHashSet::default(),
            vv_next: FxHashSet::default(),
            vo_active: FxHashSet::default(),
            vo_next: FxHashSet::default(),
            events: Vec::new(),
            metrics: Metrics::default(),
        };
        let l = world.params.vehicle.handle_distance;
        for i in 0..n {
            let v = world.states[i];
            let (s, c) = v.theta.sin_cos();
            world.cos_sin[i] = (c, s);
            world.handle[i] = Vec2::new(v.x + l * c, v.y + l * s);
            world.handle_vel[i] = handle_velocity(v.speed, v.omega, c, s, l);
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
        self.states.len()
    }
    pub fn is_empty(&self) -> bool {
        self.states.is_empty()
    }
    pub fn vehicles(&self) -> &[VehicleState] {
        &self.states
    }
    pub fn handle_points(&self) -> &[Vec2] {
        &self.handle
    }
    pub fn handle_velocities(&self) -> &[Vec2] {
        &self.handle_vel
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
    pub fn forces(&self) -> &[ForceBreakdown] {
        &self.forces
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

    // ----- Stepping -----

    /// Advances the world by one step of `dt`.
    pub fn step(&mut self) {
        self.events.clear();
        if self.obstacles_dirty {
            self.sense_obstacles();
        }
        let n = self.states.len();
        let g = self.params.gains;
        let vp = self.params.vehicle;
        let l = vp.handle_distance;
        let dt = self.params.dt;
        let q_vl = self.leader.position();
        let next_tick = self.tick + 1;
        let next_time = self.epoch.1 + (next_tick - self.epoch.0) as f64 * dt;

        self.next_states.clear();
        self.next_cos_sin.clear();
        self.next_handle.clear();
        self.next_handle_vel.clear();
        for i in 0..n {
            let x = self.states[i];
            if self.status[i] != VehicleStatus::Ok {
                self.forces[i] = ForceBreakdown::default();
                self.next_states.push(x);
                self.next_cos_sin.push(self.cos_sin[i]);
                self.next_handle.push(self.handle[i]);
                self.next_handle_vel.push(self.handle_vel[i]);
                continue;
            }
            let h = self.handle[i];
            let hd = self.handle_vel[i];
            let to_leader = q_vl - h;

            let f_vl = match self.formation.leader_offset[i] {
                Some(d) => g.k_vl * (to_leader - d),
                None => Vec2::zeros(),
            };
            let mut sum = Vec2::zeros();
            for k in self.formation.links(i) {
                let j = self.formation.neighbour[k] as usize;
                sum += self.handle[j] - h - self.formation.neighbour_offset[k];
            }
            let f_iv = g.k_iv * sum;
            let (f_ob, sensed) = self.obstacle_force[i];
            let f_ob_rot = if g.rotation { rotate_halfway(f_ob, to_leader) } else { f_ob };
            let f_d = damping(g.k_f, hd);
            let u = clip(f_vl + f_iv + f_ob_rot + f_d, g.clip);

            let (c, s) = self.cos_sin[i];
            let (a, alpha) = body_inputs(u, x.speed, x.omega, c, s, l);
            self.forces[i] = ForceBreakdown {
                leader: f_vl,
                neighbours: f_iv,
                obstacles: f_ob,
                obstacles_rotated: f_ob_rot,
                damping: f_d,
                control: u,
                force: vp.mass * a,
                torque: vp.inertia * alpha,
                obstacles_sensed: sensed,
            };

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
                self.events.push(SimEvent::VehicleFaulted { tick: next_tick, time: next_time, vehicle: i, reason });
                let held = VehicleState { speed: 0.0, omega: 0.0, ..x };
                self.next_states.push(held);
                self.next_cos_sin.push((c, s));
                self.next_handle.push(h);
                self.next_handle_vel.push(Vec2::zeros());
                continue;
            }
            let (s1, c1) = next.theta.sin_cos();
            self.next_states.push(next);
            self.next_cos_sin.push((c1, s1));
            self.next_handle.push(Vec2::new(next.x + l * c1, next.y + l * s1));
            self.next_handle_vel.push(handle_velocity(next.speed, next.omega, c1, s1, l));
        }
        std::mem::swap(&mut self.states, &mut self.next_states);
        std::mem::swap(&mut self.cos_sin, &mut self.next_cos_sin);
        std::mem::swap(&mut self.handle, &mut self.next_handle);
        std::mem::swap(&mut self.handle_vel, &mut self.next_handle_vel);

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
        let n = self.states.len();
        let q_vl = self.leader.position();
        let shape = self.formation.shape();
        let mut sum2 = 0.0;
        let mut max = 0.0f64;
        for ((e_out, h), s) in self.error.iter_mut().zip(&self.handle).zip(shape) {
            let e = (h - (q_vl + s)).norm();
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

        // Vehicle-vehicle contacts.
        self.centres.clear();
        self.centres.extend(self.states.iter().map(|v| v.position()));
        self.vv_next.clear();
        let vv_next = &mut self.vv_next;
        self.contact_tracker.overlapping_pairs(&self.centres, r, |a, b| {
            vv_next.insert((a as u32, b as u32));
        });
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
        m.faulted = self.status.iter().filter(|s| **s != VehicleStatus::Ok).count();
    }

    /// The raw obstacle force at each handle point, each body's clearance and
    /// the bodies touching an obstacle, from one pass over the obstacles near
    /// each vehicle.
    fn sense_obstacles(&mut self) {
        self.obstacles_dirty = false;
        self.vo_next.clear();
        let n = self.states.len();
        if self.obstacles.is_empty() {
            self.obstacle_force.iter_mut().for_each(|f| *f = (Vec2::zeros(), 0));
            self.clearance.iter_mut().for_each(|c| *c = f64::INFINITY);
            return;
        }
        let g = self.params.gains;
        let rs = g.sensing_range;
        let l = self.params.vehicle.handle_distance;
        let r = self.params.vehicle.body_radius;
        for i in 0..n {
            let h = self.handle[i];
            let q = self.states[i].position();
            let mut force = Vec2::zeros();
            let mut sensed = 0u32;
            let mut nearest = f64::INFINITY;
            // Clearance is reported within the sensing range, and always
            // when the body touches, however large the body is.
            let seen = rs.max(r);
            let far2 = (seen + l) * (seen + l);
            let touching = &mut self.vo_next;
            self.obstacles.for_each_near(h, |id, c| {
                // Neither the handle point nor the axle can be in range.
                if c.bounds_distance2(h) > far2 {
                    return;
                }
                let (cp, inside) = c.closest(h);
                let dh = (h - cp).norm();
                if inside || dh <= rs {
                    force += obstacle_repulsion(g.k_ob, h, cp, inside, h - c.centroid);
                    sensed += 1;
                }
                // The axle is within L of the handle point: skip obstacles
                // that cannot be within the sensing range of it.
                if inside || dh - l <= seen {
                    let dq = c.distance(q);
                    if dq <= seen {
                        nearest = nearest.min(dq - r);
                    }
                    if dq <= r {
                        touching.insert((i as u32, id));
                    }
                }
            });
            self.obstacle_force[i] = (force, sensed);
            self.clearance[i] = nearest;
        }
    }
}

//! The world: vehicles, formation, obstacles and leader, advanced one step at
//! a time. Commands between steps change the leader, the obstacles or the
//! gains; each is validated first and either applies whole or not at all.

mod imperfect;
mod sensing;
pub(crate) mod size;
mod spec;
mod step;
mod views;

use std::sync::Arc;

use rustc_hash::FxHashSet;

use crate::contacts::{ContactTracker, NeighbourList};
use crate::formation::Formation;
use crate::geometry::Vec2;
use crate::kinematics::{sin_cos, ForceArrays, Kinematics};
use crate::leader::{LeaderError, LeaderMode, LeaderState, VirtualLeader};
use crate::metrics::{Metrics, SimEvent};
use crate::obstacles::{ObstacleError, ObstacleId, ObstacleSet, ObstacleShape};
use crate::params::{Gains, LeaderParameters, ParameterError, SimParameters, MAX_MAGNITUDE};
use crate::vehicle::VehicleState;

pub use imperfect::{LinkTotals, LinkView};
pub use spec::{SpecError, VehicleStatus, WorldSpec};
use step::PARALLEL_SHARE;
pub use step::{Job, Parallel};
pub use views::{Forces, PointIter, Points, VehicleIter, Vehicles};

/// One simulated formation.
///
/// Its fields fall in three groups: the **state**, which with the
/// parameters decides every later step (and is what a copy of a world
/// must carry); what is **derived** from the state after each step, for
/// the next step and for readers; and **scratch**, which means nothing
/// between steps and is kept only so that a step allocates nothing.
///
/// A clone is a copy of all three: it steps on bit for bit as the
/// original does.
#[derive(Clone)]
pub struct World {
    // ----- State -----
    params: SimParameters,
    formation: Formation,
    obstacles: ObstacleSet,
    leader: VirtualLeader,
    tick: u64,
    time: f64,
    /// Tick and time at the last change of `dt`; time is counted from them
    /// as a product, not a running sum, so that it does not drift.
    epoch: (u64, f64),
    /// Every vehicle's kinematic state.
    now: Kinematics,
    status: Vec<VehicleStatus>,
    /// How many vehicles are not `Ok`.
    faulted: usize,
    /// The contacts under way, whose start was an event already.
    vv_active: FxHashSet<(u32, u32)>,
    vo_active: FxHashSet<(u32, ObstacleId)>,
    metrics: Metrics,
    /// Beyond the paper: the links, while they are modelled (a model of
    /// them is on, or a vehicle is silent), and the vehicles' failures.
    links: Option<Box<crate::imperfect::links::Links>>,
    failures: imperfect::Failures,
    /// How many vehicles are failing.
    failing: usize,
    /// What runs a large world's shares of a step at once, if anything.
    parallel: Option<Arc<dyn Parallel>>,

    // ----- Derived from the state -----
    /// Each vehicle's leader offset as the vectorised step reads it, and
    /// whether it has one; 1 for each vehicle whose status is `Ok`.
    lead_dx: Vec<f64>,
    lead_dy: Vec<f64>,
    lead_on: Vec<u8>,
    ok: Vec<u8>,
    /// Raw obstacle force at the current handle point and the number sensed.
    ob_x: Vec<f64>,
    ob_y: Vec<f64>,
    ob_sensed: Vec<u32>,
    /// Whether the obstacle arrays hold the nothing of an empty scene.
    sensed_nothing: bool,
    /// Clearance of each body disc, `INFINITY` when nothing is in range.
    clearance: Vec<f64>,
    error: Vec<f64>,
    forces: ForceArrays,
    /// The obstacles changed since they were last sensed.
    obstacles_dirty: bool,
    /// The push's gains changed since it was last computed.
    push_dirty: bool,
    /// With `gains.vehicle_repulsion`: the other vehicles' push at each
    /// handle point, and the vehicles near enough to push each (which then
    /// give the contacts too, in place of `contact_tracker`).
    vv_x: Vec<f64>,
    vv_y: Vec<f64>,
    neighbours: NeighbourList,
    /// The body centres, as the push's pass reads them.
    centres: Vec<Vec2>,
    /// The events of the last step.
    events: Vec<SimEvent>,

    // ----- Scratch -----
    /// The next state, swapped in after each step, and the vehicles the
    /// vectorised step handed back.
    next: Kinematics,
    handed_back: Vec<u8>,
    /// The wheels' lag as a share of the way a step, kept between steps.
    lag_share: crate::imperfect::wheels::LagShare,
    contact_tracker: ContactTracker,
    /// The pairs the push's pass found touching, and the contacts of the
    /// new state before they are compared with the active ones.
    vv_touching: Vec<(u32, u32)>,
    vv_next: FxHashSet<(u32, u32)>,
    vo_next: FxHashSet<(u32, ObstacleId)>,
}

impl World {
    /// Builds a world at tick 0 from `spec`, with the contacts present at
    /// the start as the events of tick 0.
    ///
    /// # Errors
    ///
    /// [`SpecError`], naming the field at fault, for parameters out of
    /// range, a formation that does not check, initial states that are not
    /// finite or do not match the formation, a bad obstacle or leader.
    pub fn new(spec: WorldSpec) -> Result<Self, SpecError> {
        let WorldSpec { params, vehicles, formation, obstacles: obstacle_list, leader_position, leader_mode, failures } =
            spec;
        params.validate()?;
        let formation = Formation::new(formation)?;
        if vehicles.len() != formation.len() {
            return Err(SpecError::VehicleCount { vehicles: vehicles.len(), formation: formation.len() });
        }
        imperfect::check_schedule(&failures, vehicles.len())?;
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
            lag_share: Default::default(),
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
            links: None,
            failures: imperfect::Failures::new(n, &failures),
            failing: 0,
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
        world.renew_links();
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

    /// The parameters now.
    pub fn params(&self) -> &SimParameters {
        &self.params
    }
    /// The formation.
    pub fn formation(&self) -> &Formation {
        &self.formation
    }
    /// The obstacles now.
    pub fn obstacles(&self) -> &ObstacleSet {
        &self.obstacles
    }
    /// A snapshot of the virtual leader.
    pub fn leader(&self) -> LeaderState {
        self.leader.state()
    }
    /// Where the virtual leader is, `q_VL`.
    pub fn leader_position(&self) -> Vec2 {
        self.leader.position()
    }
    /// Steps taken so far.
    pub fn tick(&self) -> u64 {
        self.tick
    }
    /// Simulated time, seconds.
    pub fn time(&self) -> f64 {
        self.time
    }
    /// How many vehicles there are.
    pub fn len(&self) -> usize {
        self.now.len()
    }
    /// Whether there are none (a built world never is).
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
    /// Each vehicle's status: integrating, or faulted and held.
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
    /// The metrics of the current state.
    pub fn metrics(&self) -> &Metrics {
        &self.metrics
    }
    /// The events of the last step (or of construction, before the first).
    pub fn events(&self) -> &[SimEvent] {
        &self.events
    }

    // ----- Commands -----

    /// Gives the leader a new mode from the next step on.
    ///
    /// # Errors
    ///
    /// [`LeaderError`] for a mode with a value out of range (a speed that
    /// is not positive, a path with no waypoints, a point not finite); the
    /// leader is unchanged.
    pub fn set_leader_mode(&mut self, mode: LeaderMode) -> Result<(), LeaderError> {
        self.leader.set_mode(mode, self.time)
    }

    /// Changes the bounds on the leader's motion.
    ///
    /// # Errors
    ///
    /// [`ParameterError`] for a bound out of range, or one the leader's
    /// current mode breaks; nothing changes.
    pub fn set_leader_limits(&mut self, limits: LeaderParameters) -> Result<(), ParameterError> {
        limits.validate()?;
        self.leader.set_limits(limits).map_err(|e| ParameterError::new(format!("leader.{}", e.field), e.message))?;
        self.params.leader = limits;
        Ok(())
    }

    /// Changes the gains from the next step on (the obstacles and the push
    /// are sensed again with them).
    ///
    /// # Errors
    ///
    /// [`ParameterError`] for a gain out of range; nothing changes.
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

    /// Adds an obstacle, sensed from the next step on.
    ///
    /// # Errors
    ///
    /// [`ObstacleError`] for a bad shape or an id in use; nothing changes.
    pub fn add_obstacle(&mut self, id: ObstacleId, shape: ObstacleShape) -> Result<(), ObstacleError> {
        self.obstacles.insert(id, shape)?;
        self.obstacles_dirty = true;
        Ok(())
    }

    /// Gives obstacle `id` a new shape.
    ///
    /// # Errors
    ///
    /// [`ObstacleError`] for a bad shape or an unknown id; nothing changes.
    pub fn replace_obstacle(&mut self, id: ObstacleId, shape: ObstacleShape) -> Result<(), ObstacleError> {
        self.obstacles.replace(id, shape)?;
        self.obstacles_dirty = true;
        Ok(())
    }

    /// Moves obstacle `id` by `delta`.
    ///
    /// # Errors
    ///
    /// [`ObstacleError`] for an unknown id, or a move that takes it out of
    /// range; nothing changes.
    pub fn translate_obstacle(&mut self, id: ObstacleId, delta: Vec2) -> Result<(), ObstacleError> {
        self.obstacles.translate(id, delta)?;
        self.obstacles_dirty = true;
        Ok(())
    }

    /// Removes obstacle `id` and returns its shape.
    ///
    /// # Errors
    ///
    /// [`ObstacleError::UnknownId`] when there is no such obstacle.
    pub fn remove_obstacle(&mut self, id: ObstacleId) -> Result<ObstacleShape, ObstacleError> {
        let shape = self.obstacles.remove(id)?;
        self.obstacles_dirty = true;
        Ok(shape)
    }

    /// Makes the obstacles' count of changes go on from past `after`, for a
    /// copy of an earlier state put back in the place of a later world
    /// that had counted to `after`: a reader that tells obstacle sets apart
    /// by their count then never takes the earlier set for a later one.
    /// Nothing a step computes depends on the count.
    pub fn renumber_obstacle_changes(&mut self, after: u64) {
        self.obstacles.count_on_from(after);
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
}

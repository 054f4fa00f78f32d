//! The JSON of the API, HTTP and WebSocket alike, and its conversion to and
//! from the core's types by hand. The core's types are not shaped by JSON;
//! everything the wire can express is checked here or by the core.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::core::leader::LeaderState;
use crate::core::metrics::{ContactKind, FaultReason};
use crate::core::{
    ForceBreakdown, FormationSpec, Gains, LeaderMode, LeaderParameters, Metrics, NeighbourLink, ObstacleId,
    ObstacleShape, SimParameters, Vec2, VehicleLinks, VehicleParameters, VehicleState, VehicleStatus, World,
    WorldSpec,
};

/// A point or vector in the plane, world units.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct V2 {
    pub x: f64,
    pub y: f64,
}

impl From<Vec2> for V2 {
    fn from(v: Vec2) -> Self {
        V2 { x: v.x, y: v.y }
    }
}

impl From<V2> for Vec2 {
    fn from(v: V2) -> Self {
        Vec2::new(v.x, v.y)
    }
}

// ----- Specs -----

/// A session to create, or the full description of a preset or a running
/// session (which can be sent back as is). With `preset`, every other field
/// is an override of the preset's own; without, `vehicles` and `formation`
/// are required.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SessionSpec {
    /// Start from this preset (see `GET /v1/presets`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preset: Option<String>,
    /// Seed for the preset's random parts. Default 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// A label for people; at most 200 characters.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// Steps per simulated second, Hz: the step is `dt = 1 / rate_hz`.
    /// Default 10 (the paper's dt of 0.1 s), within the server's limits (1 to 1,000).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rate_hz: Option<f64>,
    /// Simulated seconds per wall-clock second. Default 1. The session
    /// ticks `rate_hz * real_time_factor` times per wall second.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub real_time_factor: Option<f64>,
    /// Step as fast as possible, ignoring `real_time_factor`. Default false.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub unthrottled: Option<bool>,
    /// Create the session paused. Default false.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub paused: Option<bool>,
    /// Record the session to MCAP. Default true (when the server records).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub record: Option<bool>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub params: Option<ParamsPatch>,
    /// Initial state of each vehicle, one per formation vehicle.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vehicles: Option<Vec<VehicleInit>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub formation: Option<FormationWire>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub obstacles: Option<Vec<ObstacleWire>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub leader: Option<LeaderInit>,
}

/// Model parameters; every field is optional and defaults to the preset's
/// value or the paper's.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ParamsPatch {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gains: Option<GainsPatch>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vehicle: Option<VehiclePatch>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub leader_limits: Option<LeaderLimitsPatch>,
    /// A vehicle faster than this is flagged and held, units/s. Default 1,000.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub runaway_speed: Option<f64>,
    /// A vehicle farther than this from the origin is flagged and held, units. Default 1e8.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub runaway_distance: Option<f64>,
}

/// The potential-field gains (model.md). Omitted fields keep their value.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct GainsPatch {
    /// `k_VL`, pull towards the place around the leader, 1/s². Default 0.01.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub k_vl: Option<f64>,
    /// `k_IV`, pull towards the places relative to neighbours, 1/s². Default 0.005.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub k_iv: Option<f64>,
    /// `k_OB`, obstacle repulsion, units²/s². Default 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub k_ob: Option<f64>,
    /// `k_f`, damping. Default 0.2.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub k_f: Option<f64>,
    /// `λ`, component-wise clip of the control, units/s². Default 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clip: Option<f64>,
    /// `R_s`, obstacle sensing range, units. Default 8.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sensing_range: Option<f64>,
    /// Turn the obstacle force halfway towards the leader. Default true.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rotation: Option<bool>,
}

impl GainsPatch {
    pub fn apply(&self, g: Gains) -> Gains {
        Gains {
            k_vl: self.k_vl.unwrap_or(g.k_vl),
            k_iv: self.k_iv.unwrap_or(g.k_iv),
            k_ob: self.k_ob.unwrap_or(g.k_ob),
            k_f: self.k_f.unwrap_or(g.k_f),
            clip: self.clip.unwrap_or(g.clip),
            sensing_range: self.sensing_range.unwrap_or(g.sensing_range),
            rotation: self.rotation.unwrap_or(g.rotation),
        }
    }

    pub fn full(g: &Gains) -> Self {
        GainsPatch {
            k_vl: Some(g.k_vl),
            k_iv: Some(g.k_iv),
            k_ob: Some(g.k_ob),
            k_f: Some(g.k_f),
            clip: Some(g.clip),
            sensing_range: Some(g.sensing_range),
            rotation: Some(g.rotation),
        }
    }
}

/// The physical vehicle. Omitted fields keep their value.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct VehiclePatch {
    /// `L`, handle point ahead of the axle, units. Default 0.5.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub handle_distance: Option<f64>,
    /// `m`. Default 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mass: Option<f64>,
    /// `J`. Default 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inertia: Option<f64>,
    /// Body disc radius, for contacts, units. Default 0.5.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub body_radius: Option<f64>,
}

impl VehiclePatch {
    fn apply(&self, v: VehicleParameters) -> VehicleParameters {
        VehicleParameters {
            handle_distance: self.handle_distance.unwrap_or(v.handle_distance),
            mass: self.mass.unwrap_or(v.mass),
            inertia: self.inertia.unwrap_or(v.inertia),
            body_radius: self.body_radius.unwrap_or(v.body_radius),
        }
    }
}

/// Bounds on the leader's motion. Omitted fields keep their value.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct LeaderLimitsPatch {
    /// Units/s. Default 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_speed: Option<f64>,
    /// Units/s². Default 0.5.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_accel: Option<f64>,
    /// Velocity teleop dead-man timeout, simulated seconds. Default 0.5.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub teleop_timeout: Option<f64>,
}

impl LeaderLimitsPatch {
    pub fn apply(&self, l: LeaderParameters) -> LeaderParameters {
        LeaderParameters {
            max_speed: self.max_speed.unwrap_or(l.max_speed),
            max_accel: self.max_accel.unwrap_or(l.max_accel),
            teleop_timeout: self.teleop_timeout.unwrap_or(l.teleop_timeout),
        }
    }

    pub fn full(l: &LeaderParameters) -> Self {
        LeaderLimitsPatch {
            max_speed: Some(l.max_speed),
            max_accel: Some(l.max_accel),
            teleop_timeout: Some(l.teleop_timeout),
        }
    }
}

/// A vehicle's initial state: axle centre, heading (rad), speed (units/s)
/// and turn rate (rad/s).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct VehicleInit {
    pub x: f64,
    pub y: f64,
    #[serde(default)]
    pub theta: f64,
    #[serde(default)]
    pub speed: f64,
    #[serde(default)]
    pub omega: f64,
}

/// Who follows whom at which offset (model.md, `d_iVL0` and `d_ij0`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FormationWire {
    pub vehicles: Vec<VehicleLinksWire>,
    /// Accept offsets that do not describe one shape. Default false.
    #[serde(default)]
    pub allow_inconsistent: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct VehicleLinksWire {
    /// The desired `q_VL - h_i`; null for a vehicle that does not see the leader.
    #[serde(default)]
    pub leader_offset: Option<V2>,
    /// The desired `h_j - h_i` for each neighbour `j`.
    #[serde(default)]
    pub neighbours: Vec<NeighbourWire>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct NeighbourWire {
    pub index: usize,
    pub offset: V2,
}

/// An obstacle. `id` is optional when adding (the next free one is used)
/// and always present in what the server sends.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum ObstacleWire {
    Circle {
        #[serde(default, skip_serializing_if = "Option::is_none")]
        id: Option<u64>,
        center: V2,
        radius: f64,
    },
    /// A rectangle of half side lengths `half_extents`, turned by `angle` rad.
    Rectangle {
        #[serde(default, skip_serializing_if = "Option::is_none")]
        id: Option<u64>,
        center: V2,
        half_extents: V2,
        #[serde(default)]
        angle: f64,
    },
    /// A closed simple polygon, convex or not.
    Polygon {
        #[serde(default, skip_serializing_if = "Option::is_none")]
        id: Option<u64>,
        vertices: Vec<V2>,
    },
    /// An open chain of segments: a wall of no thickness.
    Polyline {
        #[serde(default, skip_serializing_if = "Option::is_none")]
        id: Option<u64>,
        vertices: Vec<V2>,
    },
}

impl ObstacleWire {
    pub fn id(&self) -> Option<u64> {
        match self {
            ObstacleWire::Circle { id, .. }
            | ObstacleWire::Rectangle { id, .. }
            | ObstacleWire::Polygon { id, .. }
            | ObstacleWire::Polyline { id, .. } => *id,
        }
    }

    pub fn vertex_count(&self) -> usize {
        match self {
            ObstacleWire::Polygon { vertices, .. } | ObstacleWire::Polyline { vertices, .. } => vertices.len(),
            _ => 0,
        }
    }

    pub fn to_shape(&self) -> ObstacleShape {
        let pts = |v: &[V2]| v.iter().map(|&p| p.into()).collect();
        match self {
            ObstacleWire::Circle { center, radius, .. } => ObstacleShape::Circle { center: (*center).into(), radius: *radius },
            ObstacleWire::Rectangle { center, half_extents, angle, .. } => {
                ObstacleShape::Rectangle { center: (*center).into(), half_extents: (*half_extents).into(), angle: *angle }
            }
            ObstacleWire::Polygon { vertices, .. } => ObstacleShape::Polygon { vertices: pts(vertices) },
            ObstacleWire::Polyline { vertices, .. } => ObstacleShape::Polyline { vertices: pts(vertices) },
        }
    }

    pub fn from_shape(id: ObstacleId, shape: &ObstacleShape) -> Self {
        let id = Some(id.0);
        let pts = |v: &[Vec2]| v.iter().map(|&p| p.into()).collect();
        match shape {
            ObstacleShape::Circle { center, radius } => ObstacleWire::Circle { id, center: (*center).into(), radius: *radius },
            ObstacleShape::Rectangle { center, half_extents, angle } => {
                ObstacleWire::Rectangle { id, center: (*center).into(), half_extents: (*half_extents).into(), angle: *angle }
            }
            ObstacleShape::Polygon { vertices } => ObstacleWire::Polygon { id, vertices: pts(vertices) },
            ObstacleShape::Polyline { vertices } => ObstacleWire::Polyline { id, vertices: pts(vertices) },
        }
    }
}

/// Every obstacle of a set, in the set's order.
pub fn obstacle_list(set: &crate::core::ObstacleSet) -> Vec<ObstacleWire> {
    set.iter().map(|(id, s)| ObstacleWire::from_shape(id, s)).collect()
}

/// Where the leader starts and what it does.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct LeaderInit {
    /// Default (0, 0).
    #[serde(default = "origin")]
    pub position: V2,
    /// Default hold.
    #[serde(default = "hold")]
    pub mode: LeaderModeWire,
}

fn origin() -> V2 {
    V2 { x: 0.0, y: 0.0 }
}
fn hold() -> LeaderModeWire {
    LeaderModeWire::Hold
}

/// What the virtual leader does. Speeds are bounded by the leader limits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(tag = "mode", rename_all = "snake_case", deny_unknown_fields)]
pub enum LeaderModeWire {
    /// Brake to a stop and stay.
    Hold,
    /// Travel to `target` at `speed` (default the maximum) and stay.
    GoTo {
        target: V2,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        speed: Option<f64>,
    },
    /// Visit the waypoints in order at `speed`; with `looping`, for ever.
    Path {
        waypoints: Vec<V2>,
        speed: f64,
        #[serde(default)]
        looping: bool,
    },
    /// Teleoperation: move at `velocity` until the dead-man timeout
    /// (`leader_limits.teleop_timeout`) passes without a fresh command.
    Velocity { velocity: V2 },
}

impl LeaderModeWire {
    pub fn to_core(&self) -> LeaderMode {
        match self {
            LeaderModeWire::Hold => LeaderMode::Hold,
            LeaderModeWire::GoTo { target, speed } => LeaderMode::GoTo { target: (*target).into(), speed: *speed },
            LeaderModeWire::Path { waypoints, speed, looping } => LeaderMode::Path {
                waypoints: waypoints.iter().map(|&p| p.into()).collect(),
                speed: *speed,
                looping: *looping,
            },
            LeaderModeWire::Velocity { velocity } => LeaderMode::Velocity { velocity: (*velocity).into() },
        }
    }

    pub fn from_core(m: &LeaderMode) -> Self {
        match m {
            LeaderMode::Hold => LeaderModeWire::Hold,
            LeaderMode::GoTo { target, speed } => LeaderModeWire::GoTo { target: (*target).into(), speed: *speed },
            LeaderMode::Path { waypoints, speed, looping } => LeaderModeWire::Path {
                waypoints: waypoints.iter().map(|&p| p.into()).collect(),
                speed: *speed,
                looping: *looping,
            },
            LeaderMode::Velocity { velocity } => LeaderModeWire::Velocity { velocity: (*velocity).into() },
        }
    }

    pub fn waypoint_count(&self) -> usize {
        match self {
            LeaderModeWire::Path { waypoints, .. } => waypoints.len(),
            _ => 0,
        }
    }
}

// ----- Requests besides the spec -----

/// Changes to a running session; all fields optional, applied together or
/// not at all.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SessionPatch {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rate_hz: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub real_time_factor: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub unthrottled: Option<bool>,
    /// True pauses, false resumes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub paused: Option<bool>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gains: Option<GainsPatch>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub leader_limits: Option<LeaderLimitsPatch>,
}

/// Step a paused session: exactly one of `steps` or `until` (simulated seconds).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct AdvanceRequest {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub steps: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub until: Option<f64>,
}

/// Move an obstacle by a displacement.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct MoveObstacle {
    pub by: V2,
}

// ----- What the server sends -----

#[derive(Debug, Clone, Copy, PartialEq, Serialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum SessionStatus {
    Running,
    Paused,
    /// Its task failed; `error` says why. It takes no more commands.
    Failed,
    /// It ended (server shutting down). It takes no more commands.
    Ended,
}

/// A session's status, settings and latest metrics.
#[derive(Debug, Clone, Serialize, JsonSchema)]
pub struct SessionInfo {
    pub id: u64,
    pub name: Option<String>,
    pub preset: Option<String>,
    pub status: SessionStatus,
    /// Wall-clock creation time, milliseconds since the Unix epoch.
    pub created_at_ms: u64,
    pub rate_hz: f64,
    pub real_time_factor: f64,
    pub unthrottled: bool,
    pub tick: u64,
    pub sim_time: f64,
    pub vehicles: usize,
    pub obstacles: usize,
    /// WebSocket clients attached.
    pub clients: usize,
    pub metrics: MetricsWire,
    pub timing: TimingWire,
    /// Why the session failed, when it did.
    pub error: Option<String>,
    /// The session's recording; null when it is not recorded.
    pub recording: Option<crate::recorder::RecordingStatus>,
}

/// The formation's metrics at the current tick.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, JsonSchema)]
pub struct MetricsWire {
    /// Largest distance of a handle point from its place, units.
    pub formation_error_max: f64,
    /// Root mean square of those distances, units.
    pub formation_error_rms: f64,
    /// Smallest clearance between a body and an obstacle in sensing range,
    /// units; negative when overlapping; null when none is in range.
    pub min_clearance: Option<f64>,
    /// Contacts that began so far, both kinds.
    pub contacts: u64,
    pub vehicle_obstacle_contacts: u64,
    pub vehicle_vehicle_contacts: u64,
    /// Pairs in contact now.
    pub active_contacts: usize,
    /// Vehicles flagged and held.
    pub faulted: usize,
}

impl From<&Metrics> for MetricsWire {
    fn from(m: &Metrics) -> Self {
        MetricsWire {
            formation_error_max: m.formation_error_max,
            formation_error_rms: m.formation_error_rms,
            min_clearance: m.min_clearance,
            contacts: m.contacts,
            vehicle_obstacle_contacts: m.vehicle_obstacle_contacts,
            vehicle_vehicle_contacts: m.vehicle_vehicle_contacts,
            active_contacts: m.active_contacts,
            faulted: m.faulted,
        }
    }
}

/// How well the session keeps its rate.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, JsonSchema)]
pub struct TimingWire {
    /// Ticks that started later than the server's late-tick threshold.
    pub late_ticks: u64,
    /// Deadlines given up after falling more than a second behind.
    pub skipped_ticks: u64,
    /// Largest lateness of a tick, milliseconds.
    pub lateness_max_ms: f64,
    /// Mean wall time of a step, microseconds.
    pub step_time_mean_us: f64,
}

/// One vehicle at the current tick.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, JsonSchema)]
pub struct VehicleOut {
    /// Axle centre.
    pub x: f64,
    pub y: f64,
    /// Heading, rad in (-π, π].
    pub theta: f64,
    pub speed: f64,
    pub omega: f64,
    /// The handle point `h`, `L` ahead of the axle.
    pub handle: V2,
    /// Distance of the handle point from its place, units.
    pub error: f64,
    /// Body clearance to the nearest obstacle in range, or null.
    pub clearance: Option<f64>,
    /// `ok`, `non_finite` or `runaway`.
    pub status: &'static str,
}

/// The forces on one vehicle during the last step, at its handle point.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, JsonSchema)]
pub struct ForcesOut {
    pub leader: V2,
    pub neighbours: V2,
    /// As sensed, before the rotation.
    pub obstacles: V2,
    /// After the rotation towards the leader.
    pub obstacles_rotated: V2,
    pub damping: V2,
    /// The clipped control `u`.
    pub control: V2,
    /// Body force along the heading, `m a`.
    pub force: f64,
    /// Body torque, `J α`.
    pub torque: f64,
    pub obstacles_sensed: u32,
}

impl From<&ForceBreakdown> for ForcesOut {
    fn from(f: &ForceBreakdown) -> Self {
        ForcesOut {
            leader: f.leader.into(),
            neighbours: f.neighbours.into(),
            obstacles: f.obstacles.into(),
            obstacles_rotated: f.obstacles_rotated.into(),
            damping: f.damping.into(),
            control: f.control.into(),
            force: f.force,
            torque: f.torque,
            obstacles_sensed: f.obstacles_sensed,
        }
    }
}

/// The virtual leader now.
#[derive(Debug, Clone, PartialEq, Serialize, JsonSchema)]
pub struct LeaderOut {
    pub position: V2,
    pub velocity: V2,
    pub mode: LeaderModeWire,
    /// The waypoint headed for, in path mode.
    pub waypoint: Option<usize>,
    /// True once a go-to or a one-way path is done.
    pub arrived: bool,
}

impl From<&LeaderState> for LeaderOut {
    fn from(l: &LeaderState) -> Self {
        LeaderOut {
            position: l.position.into(),
            velocity: l.velocity.into(),
            mode: LeaderModeWire::from_core(&l.mode),
            waypoint: l.waypoint,
            arrived: l.arrived,
        }
    }
}

/// The state of a session at one tick.
#[derive(Debug, Clone, Serialize, JsonSchema)]
pub struct StateFrame {
    pub session: u64,
    pub tick: u64,
    pub sim_time: f64,
    /// The number of commands applied so far; a command acknowledged with
    /// sequence `n` is reflected in every frame with `command_seq >= n`.
    pub command_seq: u64,
    pub paused: bool,
    pub vehicles: Vec<VehicleOut>,
    pub leader: LeaderOut,
    pub metrics: MetricsWire,
    /// The force breakdown per vehicle, when asked for.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub forces: Option<Vec<ForcesOut>>,
}

fn status_name(s: VehicleStatus) -> &'static str {
    match s {
        VehicleStatus::Ok => "ok",
        VehicleStatus::Faulted(FaultReason::NonFinite) => "non_finite",
        VehicleStatus::Faulted(FaultReason::Runaway) => "runaway",
    }
}

impl StateFrame {
    pub fn capture(session: u64, world: &World, command_seq: u64, paused: bool, forces: bool) -> Self {
        let vehicles = world
            .vehicles()
            .iter()
            .zip(world.handle_points())
            .zip(world.formation_errors())
            .zip(world.status())
            .enumerate()
            .map(|(i, (((v, h), e), s))| VehicleOut {
                x: v.x,
                y: v.y,
                theta: v.theta,
                speed: v.speed,
                omega: v.omega,
                handle: (*h).into(),
                error: *e,
                clearance: world.clearance(i),
                status: status_name(*s),
            })
            .collect();
        StateFrame {
            session,
            tick: world.tick(),
            sim_time: world.time(),
            command_seq,
            paused,
            vehicles,
            leader: (&world.leader()).into(),
            metrics: world.metrics().into(),
            forces: forces.then(|| world.forces().iter().map(ForcesOut::from).collect()),
        }
    }
}

/// What happened, pushed to every WebSocket client of the session.
#[derive(Debug, Clone, PartialEq, Serialize, JsonSchema)]
pub struct EventMessage {
    /// Numbers the session's events in increasing order, from 1.
    pub seq: u64,
    /// The tick at which it takes or took effect.
    pub tick: u64,
    pub sim_time: f64,
    /// `http`, `ws` or `sim`.
    pub source: &'static str,
    pub event: EventWire,
}

#[derive(Debug, Clone, PartialEq, Serialize, JsonSchema)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum EventWire {
    ObstacleAdded { obstacle: ObstacleWire },
    ObstacleReplaced { obstacle: ObstacleWire },
    ObstacleMoved { obstacle: ObstacleWire },
    ObstacleRemoved { id: u64 },
    LeaderMode { mode: LeaderModeWire },
    Settings { patch: SessionPatch },
    Paused,
    Resumed,
    Advanced { steps: u64 },
    /// A body disc began touching an obstacle or another vehicle.
    Contact {
        vehicle: usize,
        #[serde(skip_serializing_if = "Option::is_none")]
        obstacle: Option<u64>,
        #[serde(skip_serializing_if = "Option::is_none")]
        other_vehicle: Option<usize>,
    },
    VehicleFaulted { vehicle: usize, reason: &'static str },
    LeaderArrived { at: V2 },
    TeleopTimedOut,
    SessionEnded { reason: String },
    SessionFailed { message: String },
}

impl EventWire {
    pub fn contact(kind: &ContactKind) -> Self {
        match *kind {
            ContactKind::VehicleObstacle { vehicle, obstacle } => {
                EventWire::Contact { vehicle, obstacle: Some(obstacle.0), other_vehicle: None }
            }
            ContactKind::VehicleVehicle { a, b } => EventWire::Contact { vehicle: a, obstacle: None, other_vehicle: Some(b) },
        }
    }
}

/// A request id chosen by the client, echoed in its ack or error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(untagged)]
pub enum RequestId {
    Number(i64),
    Text(String),
}

/// The full description a WebSocket client gets first, and again after it
/// lagged behind the events.
#[derive(Debug, Clone, Serialize, JsonSchema)]
pub struct Description {
    pub session: SessionInfo,
    /// The spec the session was created from, complete (the initial state).
    pub spec: SessionSpec,
    /// The current settings, as a full spec patch.
    pub gains: GainsPatch,
    pub leader_limits: LeaderLimitsPatch,
    /// The obstacles now.
    pub obstacles: Vec<ObstacleWire>,
    pub leader: LeaderOut,
    /// The last event this description includes; later events have larger `seq`.
    pub event_seq: u64,
    /// This client's frame rate, Hz, and whether frames carry forces.
    pub frame_rate_hz: f64,
    pub forces: bool,
}

/// Messages the server sends on the WebSocket.
#[derive(Debug, Clone, Serialize, JsonSchema)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ServerMessage {
    Description(Box<Description>),
    State(Box<StateFrame>),
    Event(EventMessage),
    Ack(Ack),
    Error(WsError),
}

/// A command was applied.
#[derive(Debug, Clone, Serialize, JsonSchema)]
pub struct Ack {
    pub request_id: Option<RequestId>,
    /// The first tick whose state reflects the command.
    pub tick: u64,
    /// The command's sequence number; see `StateFrame.command_seq`.
    pub command_seq: u64,
    /// The command's result, when it has one (an added obstacle with its id).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub result: Option<serde_json::Value>,
}

/// A command or message was rejected; nothing was applied.
#[derive(Debug, Clone, Serialize, JsonSchema)]
pub struct WsError {
    pub request_id: Option<RequestId>,
    pub code: &'static str,
    pub field: Option<String>,
    pub message: String,
}

/// Messages a client sends on the WebSocket. Each command is answered with
/// an `ack` or an `error` carrying its `request_id`.
#[derive(Debug, Clone, PartialEq, Deserialize, JsonSchema)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum ClientMessage {
    SetLeader {
        #[serde(default)]
        request_id: Option<RequestId>,
        leader: LeaderModeWire,
    },
    AddObstacle {
        #[serde(default)]
        request_id: Option<RequestId>,
        obstacle: ObstacleWire,
    },
    ReplaceObstacle {
        #[serde(default)]
        request_id: Option<RequestId>,
        id: u64,
        obstacle: ObstacleWire,
    },
    MoveObstacle {
        #[serde(default)]
        request_id: Option<RequestId>,
        id: u64,
        by: V2,
    },
    RemoveObstacle {
        #[serde(default)]
        request_id: Option<RequestId>,
        id: u64,
    },
    Pause {
        #[serde(default)]
        request_id: Option<RequestId>,
    },
    Resume {
        #[serde(default)]
        request_id: Option<RequestId>,
    },
    /// The same changes as `PATCH /v1/sessions/{id}`.
    Update {
        #[serde(default)]
        request_id: Option<RequestId>,
        patch: SessionPatch,
    },
    /// Change this client's frame rate or whether frames carry forces.
    Subscribe {
        #[serde(default)]
        request_id: Option<RequestId>,
        #[serde(default)]
        frame_rate_hz: Option<f64>,
        #[serde(default)]
        forces: Option<bool>,
    },
}

impl ClientMessage {
    pub fn request_id(&self) -> Option<RequestId> {
        match self {
            ClientMessage::SetLeader { request_id, .. }
            | ClientMessage::AddObstacle { request_id, .. }
            | ClientMessage::ReplaceObstacle { request_id, .. }
            | ClientMessage::MoveObstacle { request_id, .. }
            | ClientMessage::RemoveObstacle { request_id, .. }
            | ClientMessage::Pause { request_id }
            | ClientMessage::Resume { request_id }
            | ClientMessage::Update { request_id, .. }
            | ClientMessage::Subscribe { request_id, .. } => request_id.clone(),
        }
    }
}

/// A preset in the list.
#[derive(Debug, Clone, Serialize, JsonSchema)]
pub struct PresetSummary {
    pub name: &'static str,
    pub description: &'static str,
    /// Simulated seconds after which the paper's claim can be checked.
    pub duration: f64,
}

/// A preset with its full spec, ready to send to `POST /v1/sessions`.
#[derive(Debug, Clone, Serialize, JsonSchema)]
pub struct PresetDetail {
    pub name: &'static str,
    pub description: &'static str,
    pub duration: f64,
    pub spec: SessionSpec,
}

/// `GET /healthz`.
#[derive(Debug, Clone, Serialize, JsonSchema)]
pub struct Health {
    /// `ok`, or `shutting_down`.
    pub status: &'static str,
    pub sessions: usize,
    pub uptime_s: f64,
    pub version: &'static str,
}

/// `POST /v1/sessions/{id}/advance` answers when the steps are done.
#[derive(Debug, Clone, Serialize, JsonSchema)]
pub struct AdvanceResult {
    pub steps: u64,
    pub tick: u64,
    pub sim_time: f64,
    pub metrics: MetricsWire,
}

/// A command's outcome over HTTP.
#[derive(Debug, Clone, Serialize, JsonSchema)]
pub struct CommandResult {
    /// The first tick whose state reflects the command.
    pub tick: u64,
    pub command_seq: u64,
}

// ----- Spec conversion -----

/// Builds the complete spec a world came from, for descriptions and presets.
pub fn spec_to_wire(spec: &WorldSpec) -> SessionSpec {
    let p = &spec.params;
    SessionSpec {
        preset: None,
        seed: None,
        name: None,
        rate_hz: Some(1.0 / p.dt),
        real_time_factor: Some(1.0),
        unthrottled: Some(false),
        paused: Some(false),
        record: None,
        params: Some(ParamsPatch {
            gains: Some(GainsPatch::full(&p.gains)),
            vehicle: Some(VehiclePatch {
                handle_distance: Some(p.vehicle.handle_distance),
                mass: Some(p.vehicle.mass),
                inertia: Some(p.vehicle.inertia),
                body_radius: Some(p.vehicle.body_radius),
            }),
            leader_limits: Some(LeaderLimitsPatch::full(&p.leader)),
            runaway_speed: Some(p.runaway_speed),
            runaway_distance: Some(p.runaway_distance),
        }),
        vehicles: Some(
            spec.vehicles
                .iter()
                .map(|v| VehicleInit { x: v.x, y: v.y, theta: v.theta, speed: v.speed, omega: v.omega })
                .collect(),
        ),
        formation: Some(FormationWire {
            vehicles: spec
                .formation
                .vehicles
                .iter()
                .map(|v| VehicleLinksWire {
                    leader_offset: v.leader_offset.map(V2::from),
                    neighbours: v.neighbours.iter().map(|n| NeighbourWire { index: n.index, offset: n.offset.into() }).collect(),
                })
                .collect(),
            allow_inconsistent: spec.formation.allow_inconsistent,
        }),
        obstacles: Some(spec.obstacles.iter().map(|(id, s)| ObstacleWire::from_shape(*id, s)).collect()),
        leader: Some(LeaderInit { position: spec.leader_position.into(), mode: LeaderModeWire::from_core(&spec.leader_mode) }),
    }
}

/// Applies the wire's model fields over a base spec (a preset's, or the
/// defaults). Rate and session settings are the caller's.
pub fn spec_from_wire(wire: &SessionSpec, mut base: WorldSpec) -> WorldSpec {
    if let Some(p) = &wire.params {
        let bp = &mut base.params;
        if let Some(g) = &p.gains {
            bp.gains = g.apply(bp.gains);
        }
        if let Some(v) = &p.vehicle {
            bp.vehicle = v.apply(bp.vehicle);
        }
        if let Some(l) = &p.leader_limits {
            bp.leader = l.apply(bp.leader);
        }
        bp.runaway_speed = p.runaway_speed.unwrap_or(bp.runaway_speed);
        bp.runaway_distance = p.runaway_distance.unwrap_or(bp.runaway_distance);
    }
    if let Some(vs) = &wire.vehicles {
        base.vehicles =
            vs.iter().map(|v| VehicleState { x: v.x, y: v.y, theta: v.theta, speed: v.speed, omega: v.omega }).collect();
    }
    if let Some(f) = &wire.formation {
        base.formation = FormationSpec {
            vehicles: f
                .vehicles
                .iter()
                .map(|v| VehicleLinks {
                    leader_offset: v.leader_offset.map(Vec2::from),
                    neighbours: v.neighbours.iter().map(|n| NeighbourLink { index: n.index, offset: n.offset.into() }).collect(),
                })
                .collect(),
            allow_inconsistent: f.allow_inconsistent,
        };
    }
    if let Some(os) = &wire.obstacles {
        // Obstacles without an id are numbered after the largest given one.
        let mut next = os.iter().filter_map(ObstacleWire::id).max().map_or(1, |m| m.saturating_add(1));
        base.obstacles = os
            .iter()
            .map(|o| {
                let id = o.id().unwrap_or_else(|| {
                    let id = next;
                    next = next.saturating_add(1);
                    id
                });
                (ObstacleId(id), o.to_shape())
            })
            .collect();
    }
    if let Some(l) = &wire.leader {
        base.leader_position = l.position.into();
        base.leader_mode = l.mode.to_core();
    }
    base
}

/// The spec a session without a preset starts from: the paper's parameters
/// and nothing else.
pub fn empty_spec() -> WorldSpec {
    WorldSpec {
        params: SimParameters::default(),
        vehicles: Vec::new(),
        formation: FormationSpec::default(),
        obstacles: Vec::new(),
        leader_position: Vec2::zeros(),
        leader_mode: LeaderMode::Hold,
    }
}

//! What a session is made from: the spec of `POST /v1/sessions` and of
//! every preset, its parts, and its conversion to and from the core's
//! `WorldSpec`.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::*;
use formation_core::{
    FormationSpec, LeaderMode, NeighbourLink, ObstacleId, ObstacleShape, SimParameters, VehicleLinks, VehicleState,
    WorldSpec,
};

/// A session to create, or the full description of a preset or a running
/// session (which can be sent back as is). With `preset`, every other field
/// is an override of the preset's own; without, `vehicles` and `formation`
/// are required.
#[serde_with::skip_serializing_none]
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SessionSpec {
    /// Start from this preset (see `GET /v1/presets`).
    #[serde(default)]
    pub preset: Option<String>,
    /// Seed for the preset's random parts and for every draw of the models
    /// beyond the paper (`params.comm`, `params.sensing`). Default 1.
    #[serde(default)]
    pub seed: Option<u64>,
    /// A label for people; at most 200 characters.
    #[serde(default)]
    pub name: Option<String>,
    /// Steps per simulated second, Hz: the step is `dt = 1 / rate_hz`.
    /// Default 10 (the paper's dt of 0.1 s), within the server's limits (1 to 1,000).
    #[serde(default)]
    pub rate_hz: Option<f64>,
    /// Simulated seconds per wall-clock second. Default 1. The session
    /// ticks `rate_hz * real_time_factor` times per wall second.
    #[serde(default)]
    pub real_time_factor: Option<f64>,
    /// Step as fast as possible, ignoring `real_time_factor`. Default false.
    #[serde(default)]
    pub unthrottled: Option<bool>,
    /// Create the session paused. Default false.
    #[serde(default)]
    pub paused: Option<bool>,
    /// Record the session to MCAP. Default true (when the server records).
    #[serde(default)]
    pub record: Option<bool>,
    #[serde(default)]
    pub params: Option<ParamsPatch>,
    /// Initial state of each vehicle, one per formation vehicle.
    #[serde(default)]
    pub vehicles: Option<Vec<VehicleInit>>,
    #[serde(default)]
    pub formation: Option<FormationWire>,
    #[serde(default)]
    pub obstacles: Option<Vec<ObstacleWire>>,
    #[serde(default)]
    pub leader: Option<LeaderInit>,
    /// Beyond the paper: vehicles that fail, and recover, at set times.
    #[serde(default)]
    pub faults: Option<Vec<FaultWire>>,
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
#[serde_with::skip_serializing_none]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum ObstacleWire {
    Circle {
        #[serde(default)]
        id: Option<u64>,
        center: V2,
        radius: f64,
    },
    /// A rectangle of half side lengths `half_extents`, turned by `angle` rad.
    Rectangle {
        #[serde(default)]
        id: Option<u64>,
        center: V2,
        half_extents: V2,
        #[serde(default)]
        angle: f64,
    },
    /// A closed simple polygon, convex or not.
    Polygon {
        #[serde(default)]
        id: Option<u64>,
        vertices: Vec<V2>,
    },
    /// An open chain of segments: a wall of no thickness.
    Polyline {
        #[serde(default)]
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
            ObstacleWire::Circle { center, radius, .. } => {
                ObstacleShape::Circle { center: (*center).into(), radius: *radius }
            }
            ObstacleWire::Rectangle { center, half_extents, angle, .. } => ObstacleShape::Rectangle {
                center: (*center).into(),
                half_extents: (*half_extents).into(),
                angle: *angle,
            },
            ObstacleWire::Polygon { vertices, .. } => ObstacleShape::Polygon { vertices: pts(vertices) },
            ObstacleWire::Polyline { vertices, .. } => ObstacleShape::Polyline { vertices: pts(vertices) },
        }
    }

    pub fn from_shape(id: ObstacleId, shape: &ObstacleShape) -> Self {
        let id = Some(id.0);
        let pts = |v: &[Vec2]| v.iter().map(|&p| p.into()).collect();
        match shape {
            ObstacleShape::Circle { center, radius } => {
                ObstacleWire::Circle { id, center: (*center).into(), radius: *radius }
            }
            ObstacleShape::Rectangle { center, half_extents, angle } => ObstacleWire::Rectangle {
                id,
                center: (*center).into(),
                half_extents: (*half_extents).into(),
                angle: *angle,
            },
            ObstacleShape::Polygon { vertices } => ObstacleWire::Polygon { id, vertices: pts(vertices) },
            ObstacleShape::Polyline { vertices } => ObstacleWire::Polyline { id, vertices: pts(vertices) },
        }
    }
}

/// Every obstacle of a set, in the set's order.
pub fn obstacle_list(set: &formation_core::ObstacleSet) -> Vec<ObstacleWire> {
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
    LeaderModeWire::Hold {}
}

/// What the virtual leader does. Speeds are bounded by the leader limits.
#[serde_with::skip_serializing_none]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(tag = "mode", rename_all = "snake_case", deny_unknown_fields)]
pub enum LeaderModeWire {
    /// Brake to a stop and stay. (A struct variant, with no fields, so that
    /// unknown fields are refused here too.)
    Hold {},
    /// Travel to `target` at `speed` (default the maximum) and stay.
    GoTo {
        target: V2,
        #[serde(default)]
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
    /// Drive the leader like a vehicle: `linear` in its own frame (`x`
    /// forward along its heading, `y` to its left, units/s) while its
    /// heading turns at `angular` rad/s (counter-clockwise), within
    /// `max_speed` and `max_turn_rate`. Held until changed; Foxglove's
    /// Teleop panel drives this mode with a wall-time dead-man.
    Twist {
        linear: V2,
        #[serde(default)]
        angular: f64,
    },
}

impl LeaderModeWire {
    pub fn to_core(&self) -> LeaderMode {
        match self {
            LeaderModeWire::Hold {} => LeaderMode::Hold,
            LeaderModeWire::GoTo { target, speed } => LeaderMode::GoTo { target: (*target).into(), speed: *speed },
            LeaderModeWire::Path { waypoints, speed, looping } => LeaderMode::Path {
                waypoints: waypoints.iter().map(|&p| p.into()).collect(),
                speed: *speed,
                looping: *looping,
            },
            LeaderModeWire::Velocity { velocity } => LeaderMode::Velocity { velocity: (*velocity).into() },
            LeaderModeWire::Twist { linear, angular } => {
                LeaderMode::Twist { linear: (*linear).into(), angular: *angular }
            }
        }
    }

    pub fn from_core(m: &LeaderMode) -> Self {
        match m {
            LeaderMode::Hold => LeaderModeWire::Hold {},
            LeaderMode::GoTo { target, speed } => LeaderModeWire::GoTo { target: (*target).into(), speed: *speed },
            LeaderMode::Path { waypoints, speed, looping } => LeaderModeWire::Path {
                waypoints: waypoints.iter().map(|&p| p.into()).collect(),
                speed: *speed,
                looping: *looping,
            },
            LeaderMode::Velocity { velocity } => LeaderModeWire::Velocity { velocity: (*velocity).into() },
            LeaderMode::Twist { linear, angular } => {
                LeaderModeWire::Twist { linear: (*linear).into(), angular: *angular }
            }
        }
    }

    pub fn waypoint_count(&self) -> usize {
        match self {
            LeaderModeWire::Path { waypoints, .. } => waypoints.len(),
            _ => 0,
        }
    }
}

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
            comm: p.comm.as_ref().map(CommWire::from_core),
            sensing: p.sensing.as_ref().map(SensingWire::from_core),
            actuation: p.actuation.as_ref().map(ActuationWire::from_core),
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
                    neighbours: v
                        .neighbours
                        .iter()
                        .map(|n| NeighbourWire { index: n.index, offset: n.offset.into() })
                        .collect(),
                })
                .collect(),
            allow_inconsistent: spec.formation.allow_inconsistent,
        }),
        obstacles: Some(spec.obstacles.iter().map(|(id, s)| ObstacleWire::from_shape(*id, s)).collect()),
        leader: Some(LeaderInit {
            position: spec.leader_position.into(),
            mode: LeaderModeWire::from_core(&spec.leader_mode),
        }),
        faults: (!spec.failures.is_empty()).then(|| spec.failures.iter().map(FaultWire::from_core).collect()),
    }
}

/// Whether a world uses any model beyond the paper that draws at random:
/// its complete spec then names the seed.
pub fn draws_at_random(spec: &WorldSpec) -> bool {
    let p = &spec.params;
    p.comm.is_some() || p.sensing.is_some()
}

/// Checks the models beyond the paper a spec gives, naming the field.
pub fn check_models(spec: &SessionSpec) -> Result<(), formation_core::ParameterError> {
    if let Some(p) = &spec.params {
        if let Some(c) = &p.comm {
            c.to_core()?;
        }
        if let Some(s) = &p.sensing {
            s.to_core()?;
        }
        if let Some(a) = &p.actuation {
            a.to_core()?;
        }
    }
    Ok(())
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
        // Checked by `check_models` before a spec gets here.
        if let Some(Ok(c)) = p.comm.map(|c| c.to_core()) {
            bp.comm = Some(c);
        }
        if let Some(Ok(s)) = p.sensing.map(|s| s.to_core()) {
            bp.sensing = Some(s);
        }
        if let Some(Ok(a)) = p.actuation.map(|a| a.to_core()) {
            bp.actuation = Some(a);
        }
    }
    if let Some(seed) = wire.seed {
        base.params.seed = seed;
    }
    if let Some(f) = &wire.faults {
        base.failures = f.iter().map(FaultWire::to_core).collect();
    }
    if let Some(vs) = &wire.vehicles {
        base.vehicles = vs
            .iter()
            .map(|v| VehicleState { x: v.x, y: v.y, theta: v.theta, speed: v.speed, omega: v.omega })
            .collect();
    }
    if let Some(f) = &wire.formation {
        base.formation = FormationSpec {
            vehicles: f
                .vehicles
                .iter()
                .map(|v| VehicleLinks {
                    leader_offset: v.leader_offset.map(Vec2::from),
                    neighbours: v
                        .neighbours
                        .iter()
                        .map(|n| NeighbourLink { index: n.index, offset: n.offset.into() })
                        .collect(),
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
        failures: Vec::new(),
    }
}

/// The world's obstacles as of a published state, shared until they
/// change.
#[derive(Debug, Clone)]
pub struct Obstacles {
    /// The obstacle set's count of changes ([`formation_core::ObstacleSet::changes`]):
    /// the same number, the same obstacles.
    pub changes: u64,
    pub list: std::sync::Arc<[ObstacleWire]>,
}

impl Obstacles {
    pub fn of(set: &formation_core::ObstacleSet) -> Self {
        Obstacles { changes: set.changes(), list: obstacle_list(set).into() }
    }

    /// These, or the set's own if it has changed since.
    pub fn refreshed(&self, set: &formation_core::ObstacleSet) -> Self {
        if set.changes() == self.changes {
            self.clone()
        } else {
            Obstacles::of(set)
        }
    }
}

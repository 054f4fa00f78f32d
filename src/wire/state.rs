//! What a session is like now: its status and settings, its metrics and
//! timing, and the state frame of one tick, captured from the world.

use schemars::JsonSchema;
use serde::Serialize;

use super::*;
use formation_core::imperfect::LinkState;
use formation_core::leader::LeaderState;
use formation_core::metrics::FaultReason;
use formation_core::{Failure, ForceBreakdown, Metrics, VehicleStatus, World};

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
    pub recording: Option<RecordingStatus>,
    /// Where to stream it from, as paths on this server.
    pub links: SessionLinks,
    /// The node of the cluster that runs it; absent on a server that runs
    /// alone. Every node serves every session, whichever runs it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub node: Option<String>,
    /// The session and tick a fork started from; absent for a session
    /// made from a spec.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fork: Option<ForkOrigin>,
}

/// A session's streams, as paths on this server (`ws://HOST` + path).
#[derive(Debug, Clone, PartialEq, Serialize, JsonSchema)]
pub struct SessionLinks {
    /// Our WebSocket (see the WebSocket reference).
    pub ws: String,
    /// The Foxglove WebSocket protocol, for Foxglove Studio's "Open
    /// connection" (subprotocol `foxglove.websocket.v1`).
    pub foxglove: String,
}

impl SessionLinks {
    pub fn of(id: u64) -> Self {
        SessionLinks { ws: format!("/v1/sessions/{id}/ws"), foxglove: format!("/v1/sessions/{id}/foxglove") }
    }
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
    /// The smallest `min_clearance` over the whole run so far, units; null
    /// while no obstacle has been in range.
    pub min_clearance_run: Option<f64>,
    /// Contacts that began so far, both kinds.
    pub contacts: u64,
    pub vehicle_obstacle_contacts: u64,
    pub vehicle_vehicle_contacts: u64,
    /// Pairs in contact now.
    pub active_contacts: usize,
    /// Vehicles flagged and held.
    pub faulted: usize,
    /// Vehicles failing now (stopped, drifting or silent).
    pub failing: usize,
    /// Failures begun so far.
    pub failures: u64,
    /// With links modelled (`params.comm`, a silent vehicle): the share
    /// of the messages sent that were not lost (they arrive after their
    /// delay), so far; null otherwise.
    pub link_delivery_ratio: Option<f64>,
    /// With links modelled: the mean age of what the vehicles acted on,
    /// steps, over the run so far; null otherwise.
    pub link_mean_age: Option<f64>,
}

impl MetricsWire {
    /// With the links' totals of `world`.
    pub fn of(world: &World) -> Self {
        let mut m = MetricsWire::from(world.metrics());
        if let Some(t) = world.link_totals() {
            m.link_delivery_ratio = Some(if t.sent == 0 { 1.0 } else { t.delivered as f64 / t.sent as f64 });
            m.link_mean_age = Some(t.mean_age);
        }
        m
    }
}

impl From<&Metrics> for MetricsWire {
    fn from(m: &Metrics) -> Self {
        MetricsWire {
            failing: m.failing,
            failures: m.failures,
            link_delivery_ratio: None,
            link_mean_age: None,
            formation_error_max: m.formation_error_max,
            formation_error_rms: m.formation_error_rms,
            min_clearance: m.min_clearance,
            min_clearance_run: m.min_clearance_run,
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
    /// After the rotation towards the leader (with the other vehicles'
    /// push in it when that is turned too, `gains.vehicle_rotation`).
    pub obstacles_rotated: V2,
    /// The other vehicles' push (zero when `gains.vehicle_repulsion` is
    /// off). `control` is the clip of `leader + neighbours +
    /// obstacles_rotated + vehicles + damping`, without `vehicles` when it
    /// is turned with the obstacle force.
    pub vehicles: V2,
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
            vehicles: f.vehicles.into(),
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
    /// Where the leader faces, rad from +x: turned in twist mode, along
    /// its velocity while it moves in the others.
    pub heading: f64,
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
            heading: l.heading,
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
    /// The obstacles at this tick, when asked for (`GET .../state?obstacles=true`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub obstacles: Option<Vec<ObstacleWire>>,
    /// While links are modelled (`params.comm`, neighbour noise, a silent
    /// vehicle): every link, each vehicle's from its neighbours in the
    /// formation's order, then each leader link.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub links: Option<Vec<LinkOut>>,
}

/// A link as the last step used it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, JsonSchema)]
pub struct LinkOut {
    /// The vehicle that receives on it.
    pub to: usize,
    /// The vehicle that sends on it; null: the virtual leader.
    pub from: Option<usize>,
    /// How many steps old what `to` acted on was.
    pub age: u64,
    /// `up`; `lost` (its last broadcast was lost); `down` (out of range,
    /// or an end is silent).
    pub state: &'static str,
}

pub fn link_state_name(s: LinkState) -> &'static str {
    match s {
        LinkState::Up => "up",
        LinkState::Lost => "lost",
        LinkState::Down => "down",
    }
}

fn status_name(s: VehicleStatus) -> &'static str {
    match s {
        VehicleStatus::Ok => "ok",
        VehicleStatus::Faulted(FaultReason::NonFinite) => "non_finite",
        VehicleStatus::Faulted(FaultReason::Runaway) => "runaway",
        VehicleStatus::Failing(Failure::Stop) => "stopped",
        VehicleStatus::Failing(Failure::Drift) => "drifting",
        VehicleStatus::Failing(Failure::Silent) => "silent",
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
                handle: h.into(),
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
            metrics: MetricsWire::of(world),
            forces: forces.then(|| world.forces().iter().map(|f| ForcesOut::from(&f)).collect()),
            obstacles: None,
            links: world.links().map(|links| {
                links
                    .map(|l| LinkOut { to: l.receiver, from: l.sender, age: l.age, state: link_state_name(l.state) })
                    .collect()
            }),
        }
    }
}

//! What happened in a session, as WebSocket clients and recordings see it.

use schemars::JsonSchema;
use serde::Serialize;

use super::*;
use formation_core::metrics::{ContactKind, SimEvent};

/// What happened, pushed to every WebSocket client of the session.
#[derive(Debug, Clone, PartialEq, Serialize, JsonSchema)]
pub struct EventMessage {
    /// Numbers the session's events in increasing order, from 1.
    pub seq: u64,
    /// The tick at which it takes or took effect.
    pub tick: u64,
    pub sim_time: f64,
    /// `http`, `ws`, `foxglove` or `sim`.
    pub source: &'static str,
    pub event: EventWire,
}

#[derive(Debug, Clone, PartialEq, Serialize, JsonSchema)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum EventWire {
    ObstacleAdded {
        obstacle: ObstacleWire,
    },
    ObstacleReplaced {
        obstacle: ObstacleWire,
    },
    ObstacleMoved {
        obstacle: ObstacleWire,
    },
    ObstacleRemoved {
        id: u64,
    },
    LeaderMode {
        mode: LeaderModeWire,
    },
    Settings {
        patch: Box<SessionPatch>,
    },
    Paused,
    Resumed,
    /// A paused session stepped `steps` times; its tick is the last one
    /// it stepped to, whose state it is part of.
    Advanced {
        steps: u64,
    },
    /// A body disc began touching an obstacle or another vehicle.
    Contact {
        vehicle: usize,
        #[serde(skip_serializing_if = "Option::is_none")]
        obstacle: Option<u64>,
        #[serde(skip_serializing_if = "Option::is_none")]
        other_vehicle: Option<usize>,
    },
    VehicleFaulted {
        vehicle: usize,
        reason: &'static str,
    },
    /// A vehicle failed (`stop`, `drift`, `silent`) as its spec's `faults`
    /// schedule said, or recovered (`failure` null).
    FailureScheduled {
        vehicle: usize,
        failure: Option<&'static str>,
    },
    /// A vehicle was made to fail, or to recover (`failure` null), by a
    /// command (`POST .../vehicles/{index}/failure`).
    FailureCommanded {
        vehicle: usize,
        failure: Option<&'static str>,
    },
    LeaderArrived {
        at: V2,
    },
    TeleopTimedOut,
    /// In recordings only: the recording skipped `states` states and
    /// `events` of the events a step reports (contacts, faults, arrivals,
    /// teleop time-outs) from tick `from_tick` to `to_tick`, because its
    /// writer fell behind a busy machine; `formation-server replay --fill`
    /// recomputes them from the spec and the command log. Commands are
    /// never skipped.
    StatesSkipped {
        from_tick: u64,
        to_tick: u64,
        states: u64,
        events: u64,
    },
    /// The session went back to `to_tick` (`POST .../seek`) from
    /// `from_tick`, dropping the commands it had taken after it; the
    /// states from `to_tick` on are of the new course, and `obstacles` are
    /// the obstacles it has again.
    Seeked {
        from_tick: u64,
        to_tick: u64,
        commands_dropped: u64,
        obstacles: Vec<ObstacleWire>,
    },
    SessionEnded {
        reason: String,
    },
    SessionFailed {
        message: String,
    },
}

impl EventWire {
    /// What a step of the world reported.
    pub fn from_step(e: &SimEvent) -> Self {
        match e {
            SimEvent::Contact(c) => EventWire::contact(&c.kind),
            SimEvent::VehicleFaulted { vehicle, reason, .. } => {
                EventWire::VehicleFaulted { vehicle: *vehicle, reason: reason.name() }
            }
            SimEvent::VehicleFailure { vehicle, failure, .. } => {
                EventWire::FailureScheduled { vehicle: *vehicle, failure: failure.map(|f| f.name()) }
            }
            SimEvent::LeaderArrived { at, .. } => EventWire::LeaderArrived { at: (*at).into() },
            SimEvent::TeleopTimedOut { .. } => EventWire::TeleopTimedOut,
        }
    }

    /// Whether a step reported it: a replay computes it again, so a
    /// recording under pressure may skip it (and says so).
    pub fn is_from_step(&self) -> bool {
        matches!(
            self,
            EventWire::Contact { .. }
                | EventWire::VehicleFaulted { .. }
                | EventWire::FailureScheduled { .. }
                | EventWire::LeaderArrived { .. }
                | EventWire::TeleopTimedOut
        )
    }

    /// Whether it belongs to the tick the session is at when it happens
    /// (what a step reported, an advance's end) rather than the next one
    /// (a command, which the next step is the first to show).
    pub fn is_of_this_tick(&self) -> bool {
        self.is_from_step() || matches!(self, EventWire::Advanced { .. })
    }

    pub fn contact(kind: &ContactKind) -> Self {
        match *kind {
            ContactKind::VehicleObstacle { vehicle, obstacle } => {
                EventWire::Contact { vehicle, obstacle: Some(obstacle.0), other_vehicle: None }
            }
            ContactKind::VehicleVehicle { a, b } => {
                EventWire::Contact { vehicle: a, obstacle: None, other_vehicle: Some(b) }
            }
        }
    }
}

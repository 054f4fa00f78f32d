//! A session's past as the API shows it, the bodies of its seek and fork,
//! and a logged command applied to a world again.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use formation_core::{ObstacleId, World};

use super::*;

/// `GET /v1/sessions/{id}/history`: how far back the session's past
/// reaches, where its keyframes are, and every command it took since.
#[derive(Debug, Clone, Serialize, JsonSchema)]
pub struct HistoryWire {
    /// Whether the session keeps a past at all (`--history-mib 0` turns it off).
    pub enabled: bool,
    /// The oldest tick whose state can be had (the horizon), and its sim time.
    pub first_tick: u64,
    pub first_time: f64,
    /// The session's latest tick and its sim time.
    pub last_tick: u64,
    pub last_time: f64,
    /// A keyframe (a copy of the world) is kept every this many ticks; a
    /// past state is a keyframe stepped on to the tick asked for.
    pub keyframe_every: u64,
    pub keyframes: Vec<KeyframeWire>,
    /// What the keyframes and the command log hold, and the session's budget.
    pub bytes: u64,
    pub budget_bytes: u64,
    /// Keyframes removed so far to stay within the budgets: thinned (the
    /// ticks around them still reachable, by more steps) and dropped (the
    /// horizon moved on).
    pub keyframes_thinned: u64,
    pub keyframes_dropped: u64,
    /// The commands the session took from the horizon on, as the events
    /// they made, in order: `tick` is the first tick that shows each.
    pub commands: Vec<EventMessage>,
}

/// One kept copy of the world.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, JsonSchema)]
pub struct KeyframeWire {
    pub tick: u64,
    pub sim_time: f64,
}

/// `GET /v1/sessions/{id}/state?tick=T`.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct StateQueryWire {
    /// The force breakdown too.
    #[serde(default)]
    pub forces: bool,
    /// A past tick within the horizon (`GET .../history`); the latest when
    /// absent.
    #[serde(default)]
    pub tick: Option<u64>,
    /// The obstacles at that tick too.
    #[serde(default)]
    pub obstacles: bool,
}

/// `POST /v1/sessions/{id}/seek`: return to `tick` and go on from there.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SeekRequest {
    pub tick: u64,
}

/// What a seek did.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, JsonSchema)]
pub struct SeekResult {
    pub from_tick: u64,
    pub to_tick: u64,
    /// The commands after `to_tick` that were dropped.
    pub commands_dropped: u64,
    /// The seek's own sequence number: every state frame with
    /// `command_seq` at least this is of the session after the seek.
    pub command_seq: u64,
}

/// Changes to the obstacles, in the shapes of the obstacle routes.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ObstacleChanges {
    /// New obstacles (as `POST .../obstacles`; the next free id when none).
    #[serde(default)]
    pub add: Vec<ObstacleWire>,
    /// Obstacles replaced whole (as `PUT .../obstacles/{id}`; `id` required).
    #[serde(default)]
    pub replace: Vec<ObstacleWire>,
    /// Obstacles moved (as `POST .../obstacles/{id}/move`).
    #[serde(default, rename = "move")]
    pub moves: Vec<ObstacleMove>,
    /// The ids of obstacles removed.
    #[serde(default)]
    pub remove: Vec<u64>,
}

/// One obstacle moved by a displacement.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ObstacleMove {
    pub id: u64,
    pub by: V2,
}

/// `POST /v1/sessions/{id}/fork`: a new session from the exact state at
/// `tick`, with these changes applied at that tick (each in the shape of
/// `PATCH`, `PUT .../leader` and the obstacle routes). Without changes it
/// goes on bit for bit as the original did.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ForkRequest {
    pub tick: u64,
    /// The fork's name; `fork of <parent> at <tick>` when absent.
    #[serde(default)]
    pub name: Option<String>,
    /// Paused or running; as the original is now when absent.
    #[serde(default)]
    pub paused: Option<bool>,
    #[serde(default)]
    pub rate_hz: Option<f64>,
    #[serde(default)]
    pub real_time_factor: Option<f64>,
    #[serde(default)]
    pub unthrottled: Option<bool>,
    #[serde(default)]
    pub gains: Option<GainsPatch>,
    #[serde(default)]
    pub leader_limits: Option<LeaderLimitsPatch>,
    #[serde(default)]
    pub leader: Option<LeaderModeWire>,
    #[serde(default)]
    pub obstacles: Option<ObstacleChanges>,
    /// Record the fork (when the server records); as the original when absent.
    #[serde(default)]
    pub record: Option<bool>,
}

/// Where a fork came from, in its description and its recording's metadata.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ForkOrigin {
    /// The session it was forked from.
    pub parent: u64,
    /// The tick of the parent's it starts from.
    pub tick: u64,
}

/// Applies a logged command (the event it made) to `world` again, exactly
/// as the session did; `rate` is the session's step rate, changed only
/// when it differs. Events that are not commands of the world (a pause, a
/// seek, what a step reported) change nothing. A session's history and a
/// replay rest on it.
///
/// # Errors
///
/// The core's refusal, which a command the session once applied does not
/// meet (the world is then unchanged).
pub fn apply_command(world: &mut World, rate: &mut f64, event: &EventWire) -> Result<(), String> {
    let text = |e: &dyn std::fmt::Display| e.to_string();
    let id = |o: &ObstacleWire| o.id().map(ObstacleId).ok_or_else(|| "a logged obstacle without an id".to_string());
    match event {
        EventWire::ObstacleAdded { obstacle } => {
            world.add_obstacle(id(obstacle)?, obstacle.to_shape()).map_err(|e| text(&e))
        }
        // A move is logged with the obstacle where it ended up.
        EventWire::ObstacleReplaced { obstacle } | EventWire::ObstacleMoved { obstacle } => {
            world.replace_obstacle(id(obstacle)?, obstacle.to_shape()).map_err(|e| text(&e))
        }
        EventWire::ObstacleRemoved { id } => world.remove_obstacle(ObstacleId(*id)).map(|_| ()).map_err(|e| text(&e)),
        EventWire::LeaderMode { mode } => world.set_leader_mode(mode.to_core()).map_err(|e| text(&e)),
        EventWire::Settings { patch } => apply_settings(world, rate, patch),
        EventWire::FailureCommanded { vehicle, failure } => apply_failure(world, *vehicle, *failure),
        _ => Ok(()),
    }
}

/// A logged `settings` command applied again, in the order the session
/// applies its parts.
pub fn apply_settings(world: &mut World, rate: &mut f64, patch: &SessionPatch) -> Result<(), String> {
    let text = |e: formation_core::ParameterError| e.to_string();
    if let Some(g) = &patch.gains {
        world.set_gains(g.apply(world.params().gains)).map_err(text)?;
    }
    if let Some(l) = &patch.leader_limits {
        world.set_leader_limits(l.apply(world.params().leader)).map_err(text)?;
    }
    if let Some(c) = &patch.comm {
        world.set_comm(c.as_ref().map(CommWire::to_core).transpose().map_err(text)?).map_err(text)?;
    }
    if let Some(c) = &patch.sensing {
        world.set_sensing(c.as_ref().map(SensingWire::to_core).transpose().map_err(text)?).map_err(text)?;
    }
    if let Some(c) = &patch.actuation {
        world.set_actuation(c.as_ref().map(ActuationWire::to_core).transpose().map_err(text)?).map_err(text)?;
    }
    match patch.rate_hz {
        Some(r) if r != *rate => {
            world.set_dt(1.0 / r).map_err(text)?;
            *rate = r;
        }
        _ => {}
    }
    Ok(())
}

/// A logged `failure_commanded` applied again.
pub fn apply_failure(world: &mut World, vehicle: usize, failure: Option<&str>) -> Result<(), String> {
    let failure = match failure {
        None => None,
        Some(name) => Some(
            *formation_core::Failure::ALL
                .iter()
                .find(|f| f.name() == name)
                .ok_or_else(|| format!("no failure named {name:?}"))?,
        ),
    };
    world.set_failure(vehicle, failure).map_err(|e| e.to_string())
}

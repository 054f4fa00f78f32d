//! What a session can be asked. Payloads are core types: the edge that
//! received a command has converted it and checked it against its limits.
//! Each command carries the sender of its own typed answer.

use tokio::sync::oneshot;

use formation_core::{GainsChange, LeaderMode, LeaderParametersChange, ObstacleId, ObstacleShape, Vec2};

use super::history::Past;
use super::SessionError;
use crate::wire::{
    AdvanceResult, GainsPatch, HistoryWire, LeaderLimitsPatch, LeaderOut, ObstacleWire, SeekResult, StateFrame,
};

/// Where a command came from, for the event log.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    Http,
    Ws,
    /// The Foxglove WebSocket.
    Foxglove,
    /// The session itself.
    Sim,
}

impl Source {
    pub fn name(self) -> &'static str {
        match self {
            Source::Http => "http",
            Source::Ws => "ws",
            Source::Foxglove => "foxglove",
            Source::Sim => "sim",
        }
    }
}

/// A command was applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Applied {
    /// The first tick whose state reflects it.
    pub tick: u64,
    /// Its sequence number; every state frame with `command_seq >= this`
    /// reflects it.
    pub command_seq: u64,
}

/// Changes to a running session, applied together or not at all.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Update {
    pub name: Option<String>,
    pub rate_hz: Option<f64>,
    pub real_time_factor: Option<f64>,
    pub unthrottled: Option<bool>,
    pub paused: Option<bool>,
    pub gains: Option<GainsChange>,
    pub leader_limits: Option<LeaderParametersChange>,
    /// Beyond the paper, each a whole model: `Some(None)` turns it off.
    pub comm: Option<Option<formation_core::CommParameters>>,
    pub sensing: Option<Option<formation_core::SensingParameters>>,
    pub actuation: Option<Option<formation_core::ActuationParameters>>,
}

impl Update {
    pub fn pause(paused: bool) -> Self {
        Update { paused: Some(paused), ..Update::default() }
    }
}

/// How far a paused session should step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Advance {
    Steps(u64),
    /// Until this sim time, seconds.
    Until(f64),
}

/// An advance, and every how many steps to sample the metrics on the way.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdvanceOrder {
    pub advance: Advance,
    pub sample_every: Option<u64>,
    /// The whole state at each sample, not only the metrics.
    pub sample_states: bool,
}

/// The current settings, obstacles and leader, for a description.
#[derive(Debug, Clone)]
pub struct Described {
    pub gains: GainsPatch,
    pub leader_limits: LeaderLimitsPatch,
    pub obstacles: Vec<ObstacleWire>,
    pub leader: LeaderOut,
    /// Where the formation puts each vehicle's handle point, from the leader.
    pub places: Vec<crate::wire::V2>,
    /// The last event this description includes.
    pub event_seq: u64,
    /// The models beyond the paper now.
    pub models: crate::wire::ModelsWire,
}

pub(super) type Reply<T> = oneshot::Sender<Result<T, SessionError>>;

pub(super) enum Command {
    SetLeader(LeaderMode, Reply<Applied>),
    /// `None` takes the next free id.
    AddObstacle(Option<ObstacleId>, ObstacleShape, Reply<(Applied, ObstacleWire)>),
    ReplaceObstacle(ObstacleId, ObstacleShape, Reply<(Applied, ObstacleWire)>),
    MoveObstacle(ObstacleId, Vec2, Reply<(Applied, ObstacleWire)>),
    RemoveObstacle(ObstacleId, Reply<Applied>),
    /// Vehicle `.0` fails (`Some`) or recovers (`None`).
    Failure(usize, Option<formation_core::Failure>, Reply<Applied>),
    Update(Box<Update>, Reply<Applied>),
    Advance(AdvanceOrder, Reply<AdvanceResult>),
    /// The state now, with forces when asked.
    State(bool, Reply<Box<StateFrame>>),
    Obstacles(Reply<Vec<ObstacleWire>>),
    Leader(Reply<LeaderOut>),
    Describe(Reply<Box<Described>>),
    /// The way to the state of a past tick (stepped off the session's task).
    Past(u64, Reply<Box<Past>>),
    History(Reply<Box<HistoryWire>>),
    /// Go back to a past tick and on from there.
    Seek(u64, Reply<SeekResult>),
    /// Panic inside the session task (fault injection, for tests).
    Fault,
    /// End the session (sent when its cancellation token fires).
    Stop,
}

impl Command {
    /// Whether the command changes the session (and so counts as a command).
    pub(super) fn mutates(&self) -> bool {
        !matches!(
            self,
            Command::State(..)
                | Command::Obstacles(_)
                | Command::Leader(_)
                | Command::Describe(_)
                | Command::Past(..)
                | Command::History(_)
                | Command::Stop
        )
    }
}

pub(super) struct Request {
    pub command: Command,
    pub source: Source,
}

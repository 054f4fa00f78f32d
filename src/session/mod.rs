//! A session is an actor: one task owns its world, takes commands from a
//! bounded channel between ticks, and hands each tick's state and each event
//! to its sinks, which it knows only through the [`Sink`] trait. It knows
//! nothing of HTTP, WebSocket or files: commands carry core types, answers
//! are typed, and errors are [`SessionError`]s that the edges turn into
//! their own error bodies.
//!
//! - `command`: what a session can be asked, with core types.
//! - `shared`: what the handles and the actor share (identity, clock, stop).
//! - `handle`: [`SessionHandle`], typed methods over the command channel.
//! - `actor`: the task: pacing on absolute deadlines, commands.
//! - `advance`: a paused session stepped on by a number of steps or to a time.
//! - `sink`: the [`Sink`] trait and what a sink is offered.
//! - `decimation`: the one rule for which ticks a consumer at a rate gets.
//! - `background`: the threads unthrottled sessions and advances step on.
//! - `wheel`: the tasks that tick paced sessions, all those due in one wake-up.
//! - `shares`: the runner that steps one large world on several cores.
//! - `history`: keyframes and the command log, within budgets; a past state.
//! - `rewind`: the actor's side of the past: a past state's way, a seek.

mod actor;
mod advance;
pub mod background;
mod command;
mod decimation;
mod handle;
pub mod history;
mod rewind;
mod shared;
mod shares;
mod sink;
mod wheel;

pub use actor::obstacle_error;
pub use command::{Advance, AdvanceOrder, Applied, Described, Source, Update};
pub use decimation::Decimation;
pub use handle::{spawn, NewSession, SessionHandle};
pub use history::{HistoryBudget, HistoryConfig, Reached};
pub use shares::StepShares;
pub use sink::{Failure, FailureHook, Moment, Offer, Published, Sink, Want};
pub use wheel::Wheels;

use std::time::Duration;

/// How a session is paced. `dt = 1 / rate_hz`; the session ticks
/// `rate_hz * real_time_factor` times per wall second unless unthrottled.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pacing {
    pub rate_hz: f64,
    pub real_time_factor: f64,
    pub unthrottled: bool,
    pub paused: bool,
}

impl Pacing {
    /// Ticks per wall second when paced.
    pub fn tick_rate_hz(&self) -> f64 {
        self.rate_hz * self.real_time_factor
    }

    /// Wall time between ticks. The edges check rates and factors against
    /// their limits; whatever it is given, this stays between a nanosecond
    /// and a day, so that a deadline a period ahead is always a time.
    pub fn period(&self) -> Duration {
        const DAY: Duration = Duration::from_secs(86_400);
        Duration::try_from_secs_f64(1.0 / self.tick_rate_hz()).unwrap_or(DAY).clamp(Duration::from_nanos(1), DAY)
    }

    /// Whether ticks follow the wall clock (neither paused nor unthrottled).
    pub fn paced(&self) -> bool {
        !self.paused && !self.unthrottled
    }
}

/// The limits a session itself enforces, because only it knows the state
/// they depend on. The rest is checked at the edge that received a command.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionLimits {
    /// Obstacles in one session.
    pub max_obstacles: usize,
    /// Steps one advance may take.
    pub max_advance_steps: u64,
}

/// Why a session refused a command; nothing was applied.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SessionError {
    /// A value breaks a rule of the model.
    #[error("{field}: {message}")]
    Invalid { field: String, message: String },
    /// A size limit.
    #[error("{field}: {message}")]
    Limit { field: String, message: String },
    #[error("obstacle {id} already exists")]
    ObstacleExists { field: String, id: u64 },
    #[error("no obstacle with id {0}")]
    ObstacleNotFound(u64),
    #[error("pause the session first (PATCH {{\"paused\": true}})")]
    NotPaused,
    /// It ended or failed; the text says which.
    #[error("{0}")]
    NotRunning(String),
    #[error("the session's command queue is full; retry shortly")]
    Busy,
}

impl SessionError {
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        SessionError::Invalid { field: field.into(), message: message.into() }
    }

    pub fn limit(field: impl Into<String>, message: impl Into<String>) -> Self {
        SessionError::Limit { field: field.into(), message: message.into() }
    }
}

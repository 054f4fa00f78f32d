//! A sink consumes a session's states and events: the WebSocket hub and
//! the recorder are two, and anything that comes next is another. The
//! session offers each sink every state (after each step, after a slice of
//! fast stepping, after a change), captures the world once for all the
//! sinks that want it, and hands every sink the same frame.

use std::sync::Arc;

use super::Pacing;
use crate::wire::{EventMessage, Obstacles, SessionStatus, StateFrame, TimingWire};

/// When a state is offered.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Moment {
    /// A step was taken, paced or not.
    Step,
    /// The end of a slice of unthrottled or advance steps.
    Slice,
    /// A command or a change of status; the tick may not have moved.
    Change,
}

/// What a sink is asked about before the world is captured.
#[derive(Debug, Clone, Copy)]
pub struct Offer {
    pub tick: u64,
    pub command_seq: u64,
    pub pacing: Pacing,
    pub moment: Moment,
}

/// A sink takes the offered state, with or without the force breakdown.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Want {
    pub forces: bool,
}

/// One captured state, shared by every sink that took it.
#[derive(Debug, Clone)]
pub struct Published {
    pub status: SessionStatus,
    pub pacing: Pacing,
    /// With `forces` when some sink wanted them.
    pub frame: Arc<StateFrame>,
    pub obstacles: Obstacles,
    pub timing: TimingWire,
}

/// A session whose task panicked.
#[derive(Debug, Clone)]
pub struct Failure {
    pub message: String,
    pub tick: u64,
    pub sim_time: f64,
}

/// Called once if the session's task panics, after the sinks are gone.
pub type FailureHook = Box<dyn FnOnce(&Failure) + Send>;

/// A consumer of a session's states and events. Every method is called on
/// the session's task between ticks and must not block: a sink that cannot
/// keep up drops (and counts) states, never commands or events.
pub trait Sink: Send {
    /// Whether to capture the offered state for this sink.
    fn wants(&mut self, offer: &Offer) -> Option<Want>;

    /// A state this sink wanted.
    fn state(&mut self, state: &Published);

    /// Whether anyone behind this sink listens to events now; events are
    /// not even built when no sink does.
    fn wants_events(&self) -> bool;

    fn event(&mut self, event: &Arc<EventMessage>);

    /// The session ended. What is returned may block (finishing a file) and
    /// is run off the async runtime; shutdown waits for it.
    fn finish(self: Box<Self>) -> Option<Box<dyn FnOnce() + Send>> {
        None
    }

    /// What to do if the session's task panics, when this sink no longer
    /// exists to be told.
    fn on_failure(&self) -> Option<FailureHook> {
        None
    }
}

//! What nodes write to NATS and send each other.

use serde::{Deserialize, Serialize};

/// A node as it announces itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NodeRecord {
    pub node: String,
    pub version: String,
    /// The most sessions it holds (its `max_sessions`).
    pub capacity: usize,
    pub sessions: usize,
    /// Leaving: takes no new sessions and is handing its own over.
    pub draining: bool,
    pub started_at_ms: u64,
}

/// What a session's directory entry says.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SessionRecord {
    pub node: String,
}

/// The ticks a node's sessions have logged up to (`formation_ticks`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TicksRecord {
    /// `[session, tick]` pairs.
    pub ticks: Vec<(u64, u64)>,
}

/// A node's request that another take one of its sessions, stopped at
/// `tick` (`formation.node.<node>.adopt`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Adopt {
    pub session: u64,
    pub tick: u64,
    pub from: String,
}

/// Marks a request that came through a pipe from another node: it is
/// served here, never sent on again.
#[derive(Debug, Clone)]
pub struct Forwarded {
    pub from: String,
}

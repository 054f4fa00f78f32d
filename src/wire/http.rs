//! Response bodies of the HTTP routes that are not sessions or states.

use schemars::JsonSchema;
use serde::Serialize;

use super::*;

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
    /// Whether new sessions, recordings and viewers are admitted now.
    pub capacity: Capacity,
}

/// The server's headroom over the last second, and its door
/// (`docs/reliability.md`).
#[derive(Debug, Clone, Serialize, JsonSchema)]
pub struct Capacity {
    /// Whether a newcomer would be admitted now. When not, new sessions,
    /// recordings and viewers get `503 over_capacity`.
    pub admitting: bool,
    /// Why not, when not: `cpu`, `tick_lateness` or `recorder`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<&'static str>,
    /// The refusal's words, when not admitting.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub message: Option<String>,
    /// Share of the cores the server's paced work took, percent.
    pub cpu_percent: f64,
    /// Where admission stops, percent.
    pub cpu_limit_percent: f64,
    /// 99th percentile of tick lateness, milliseconds.
    pub tick_lateness_p99_ms: f64,
    pub tick_lateness_limit_ms: f64,
    /// Share of the time the recording writers were busy, percent.
    pub recorder_busy_percent: f64,
    pub recorder_busy_limit_percent: f64,
    /// Recorded states dropped over the last second.
    pub recorded_states_dropped: u64,
    /// Refused since the server started, by what was refused.
    pub refused_sessions: u64,
    pub refused_recordings: u64,
    pub refused_viewers: u64,
}

/// `GET /v1/auth`: what the caller may do.
#[derive(Debug, Clone, PartialEq, Serialize, JsonSchema)]
pub struct AuthInfo {
    /// The caller's role: `viewer`, `operator` or `admin` (`admin` on a
    /// server that needs no tokens).
    pub role: String,
    /// Whether this server needs tokens.
    pub tokens_required: bool,
}

/// `GET /v1/cluster`: the nodes this server sees.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ClusterInfo {
    /// This server's node name; null when it runs alone (no `--nats-url`).
    pub node: Option<String>,
    /// The live nodes, by name; empty when it runs alone.
    pub nodes: Vec<NodeInfo>,
}

/// A live node of the cluster.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct NodeInfo {
    pub node: String,
    pub version: String,
    /// The most sessions it holds (its `max_sessions`).
    pub capacity: usize,
    /// Sessions it runs, as the cluster's directory says.
    pub sessions: usize,
    /// Leaving: it takes no new sessions and hands its own to the others.
    pub draining: bool,
}

/// `POST /v1/sessions/{id}/advance` answers when the steps are done.
#[serde_with::skip_serializing_none]
#[derive(Debug, Clone, Serialize, JsonSchema)]
pub struct AdvanceResult {
    pub steps: u64,
    pub tick: u64,
    pub sim_time: f64,
    pub metrics: MetricsWire,
    /// With `sample_every`: the metrics after every that many steps, the
    /// last step's among them.
    pub samples: Option<Vec<AdvanceSample>>,
    /// With `sample_states` too: the whole state at each of those ticks.
    pub states: Option<Vec<StateFrame>>,
}

/// The metrics at one tick of an advance.
#[derive(Debug, Clone, Serialize, JsonSchema)]
pub struct AdvanceSample {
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

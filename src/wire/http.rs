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

//! Request bodies besides the spec: changes to a running session, advance,
//! obstacle moves.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::*;

/// Changes to a running session; all fields optional, applied together or
/// not at all.
#[serde_with::skip_serializing_none]
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SessionPatch {
    #[serde(default)]
    pub name: Option<String>,
    #[serde(default)]
    pub rate_hz: Option<f64>,
    #[serde(default)]
    pub real_time_factor: Option<f64>,
    #[serde(default)]
    pub unthrottled: Option<bool>,
    /// True pauses, false resumes.
    #[serde(default)]
    pub paused: Option<bool>,
    #[serde(default)]
    pub gains: Option<GainsPatch>,
    #[serde(default)]
    pub leader_limits: Option<LeaderLimitsPatch>,
    /// Beyond the paper (docs/model.md): a new link model, or `null` for
    /// perfect links. The links start afresh, each holding the true value.
    #[serde(default, with = "::serde_with::rust::double_option")]
    #[schemars(with = "Option<CommWire>")]
    pub comm: Option<Option<CommWire>>,
    /// A new sensor model, or `null` for exact sensing.
    #[serde(default, with = "::serde_with::rust::double_option")]
    #[schemars(with = "Option<SensingWire>")]
    pub sensing: Option<Option<SensingWire>>,
    /// A new drive, or `null` for the unicycle as the dynamics ask.
    #[serde(default, with = "::serde_with::rust::double_option")]
    #[schemars(with = "Option<ActuationWire>")]
    pub actuation: Option<Option<ActuationWire>>,
}

/// Step a paused session: exactly one of `steps` or `until` (simulated
/// seconds); with `sample_every`, the answer carries the metrics every
/// that many steps on the way (at most 20,000 samples), and with
/// `sample_states` each of those ticks' whole state too (at most 100,000
/// vehicle states in all).
#[serde_with::skip_serializing_none]
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct AdvanceRequest {
    #[serde(default)]
    pub steps: Option<u64>,
    #[serde(default)]
    pub until: Option<f64>,
    #[serde(default)]
    pub sample_every: Option<u64>,
    #[serde(default)]
    pub sample_states: Option<bool>,
}

/// Move an obstacle by a displacement.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct MoveObstacle {
    pub by: V2,
}

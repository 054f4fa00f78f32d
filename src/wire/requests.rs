//! Request bodies besides the spec: changes to a running session, advance,
//! obstacle moves.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::*;

/// Changes to a running session; all fields optional, applied together or
/// not at all.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SessionPatch {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rate_hz: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub real_time_factor: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub unthrottled: Option<bool>,
    /// True pauses, false resumes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub paused: Option<bool>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gains: Option<GainsPatch>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub leader_limits: Option<LeaderLimitsPatch>,
}

/// Step a paused session: exactly one of `steps` or `until` (simulated seconds).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct AdvanceRequest {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub steps: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub until: Option<f64>,
}

/// Move an obstacle by a displacement.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct MoveObstacle {
    pub by: V2,
}

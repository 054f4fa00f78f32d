//! Recordings as the API shows them: a session's recording status and the
//! entries of `GET /v1/recordings`.

use schemars::JsonSchema;
use serde::Serialize;

/// How a recording is doing, for the session's status.
#[derive(Debug, Clone, Default, PartialEq, Serialize, JsonSchema)]
pub struct RecordingStatus {
    /// `recording`, `finished`, `failed` or `off`.
    pub state: &'static str,
    /// The file, relative to the recordings folder.
    pub file: Option<String>,
    pub messages: u64,
    /// States recorded (each is a message on each of `/scene`,
    /// `/vehicles`, `/leader` and `/metrics`).
    pub states: u64,
    /// States not recorded because the writer was behind.
    pub dropped_states: u64,
    /// Events a step reported (contacts, faults, arrivals) not recorded
    /// because the writer was behind; commands are never dropped.
    pub dropped_events: u64,
    pub error: Option<String>,
}

/// A recording in the folder.
#[derive(Debug, Clone, PartialEq, Serialize, JsonSchema)]
pub struct RecordingInfo {
    pub name: String,
    /// The session it records, from its name.
    pub session: Option<u64>,
    /// Bytes.
    pub size: u64,
    /// `finished`, `recovered` (rewritten after a crash), or `recording`
    /// (still being written; its summary is not there yet).
    pub state: &'static str,
    pub message_count: Option<u64>,
    /// Log time of the first and last message, nanoseconds since the Unix epoch.
    pub start_ns: Option<u64>,
    pub end_ns: Option<u64>,
    /// The node of the cluster whose folder holds it; absent on a server
    /// that runs alone. Every node serves every recording.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub node: Option<String>,
}

//! The stable, machine-readable code of every error a client can get: in
//! the body of an HTTP error, and in an `error` message on our WebSocket
//! (the Foxglove WebSocket reports problems as `status` messages, whose
//! text is for people). A code is never renamed or given a new meaning;
//! new ones may be added.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// What went wrong, for a program to act on (the message is for people).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    /// The body is not JSON, or not of the shape the route takes (400).
    InvalidJson,
    /// A value breaks a rule; `field` names it (400 or 422).
    InvalidField,
    /// A value is over one of the server's limits; `field` names it (422).
    LimitExceeded,
    /// No such route or resource (404).
    NotFound,
    /// No session with that id (404).
    SessionNotFound,
    /// No obstacle with that id in the session (404).
    ObstacleNotFound,
    /// No preset of that name (404).
    PresetNotFound,
    /// No recording of that name (404).
    RecordingNotFound,
    /// An obstacle with that id is there already (409).
    ObstacleExists,
    /// The session has ended or failed (409).
    SessionNotRunning,
    /// Advancing needs a paused session (409).
    NotPaused,
    /// The recording is still being written (409).
    RecordingInProgress,
    /// The byte range asked for is not in the file (416).
    RangeNotSatisfiable,
    /// Too many requests or commands; retry after a pause (429).
    RateLimited,
    /// The body is larger than the server takes (413).
    PayloadTooLarge,
    /// The body is not `application/json` (415).
    UnsupportedMediaType,
    /// The route does not take that method (405).
    MethodNotAllowed,
    /// The server has the most sessions it takes, or no node has room (503).
    TooManySessions,
    /// The session has the most WebSocket clients it takes (503).
    TooManyClients,
    /// The server runs or keeps the most experiments it takes (503).
    TooManyExperiments,
    /// The session has too many commands waiting; retry (503).
    SessionBusy,
    /// The server's vehicle or obstacle budget is spent (503).
    OverBudget,
    /// The server has no headroom for another session, recording or
    /// viewer without slowing what it runs; the message says why, and
    /// `Retry-After` when to try again (503).
    OverCapacity,
    /// The server is shutting down (503).
    ShuttingDown,
    /// `POST /v1/sessions/{id}/fault` needs `--fault-injection` (403).
    FaultInjectionDisabled,
    /// The route is a WebSocket: connect with an upgrade (426).
    WebsocketRequired,
    /// The Foxglove route needs its subprotocol offered (400).
    SubprotocolRequired,
    /// No token, or one the server does not know (401).
    Unauthorized,
    /// The token's role may not do this (403).
    Forbidden,
    /// The page's origin is not allowed (`--origins`) (403).
    ForbiddenOrigin,
    /// The `Host` is not one the server answers to (`--allowed-hosts`) (403).
    ForbiddenHost,
    /// The cluster could not take the request (NATS is unreachable) (503).
    ClusterUnavailable,
    /// The node that runs the session cannot be reached (503).
    NodeUnavailable,
    /// The session is moving to another node; retry (503).
    SessionMoving,
    /// A fault of the server's own; the message says what (500).
    Internal,
}

impl ErrorCode {
    /// The code as the wire spells it (`session_not_found`).
    pub fn as_str(self) -> &'static str {
        use ErrorCode::*;
        match self {
            InvalidJson => "invalid_json",
            InvalidField => "invalid_field",
            LimitExceeded => "limit_exceeded",
            NotFound => "not_found",
            SessionNotFound => "session_not_found",
            ObstacleNotFound => "obstacle_not_found",
            PresetNotFound => "preset_not_found",
            RecordingNotFound => "recording_not_found",
            ObstacleExists => "obstacle_exists",
            SessionNotRunning => "session_not_running",
            NotPaused => "not_paused",
            RecordingInProgress => "recording_in_progress",
            RangeNotSatisfiable => "range_not_satisfiable",
            RateLimited => "rate_limited",
            PayloadTooLarge => "payload_too_large",
            UnsupportedMediaType => "unsupported_media_type",
            MethodNotAllowed => "method_not_allowed",
            TooManySessions => "too_many_sessions",
            TooManyClients => "too_many_clients",
            TooManyExperiments => "too_many_experiments",
            SessionBusy => "session_busy",
            OverBudget => "over_budget",
            OverCapacity => "over_capacity",
            ShuttingDown => "shutting_down",
            FaultInjectionDisabled => "fault_injection_disabled",
            WebsocketRequired => "websocket_required",
            SubprotocolRequired => "subprotocol_required",
            Unauthorized => "unauthorized",
            Forbidden => "forbidden",
            ForbiddenOrigin => "forbidden_origin",
            ForbiddenHost => "forbidden_host",
            ClusterUnavailable => "cluster_unavailable",
            NodeUnavailable => "node_unavailable",
            SessionMoving => "session_moving",
            Internal => "internal",
        }
    }
}

impl std::fmt::Display for ErrorCode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_code_is_spelt_as_serde_spells_it() {
        let schema = serde_json::to_value(schemars::schema_for!(ErrorCode)).unwrap();
        let spelt: Vec<String> = schema["oneOf"]
            .as_array()
            .or(schema["enum"].as_array())
            .expect("the codes are listed")
            .iter()
            .map(|v| v.get("const").or(v.get("enum").and_then(|e| e.get(0))).unwrap_or(v).as_str().unwrap().to_string())
            .collect();
        assert_eq!(spelt.len(), 35);
        for s in &spelt {
            let code: ErrorCode = serde_json::from_value(serde_json::Value::String(s.clone()))
                .unwrap_or_else(|_| panic!("{s} does not read back"));
            assert_eq!(code.as_str(), s);
            assert_eq!(serde_json::to_value(code).unwrap(), serde_json::Value::String(s.clone()));
        }
    }
}

//! The messages of our WebSocket protocol, both directions.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::*;

/// A request id chosen by the client, echoed in its ack or error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(untagged)]
pub enum RequestId {
    Number(i64),
    Text(String),
}

/// The full description a WebSocket client gets first, and again after it
/// lagged behind the events.
#[derive(Debug, Clone, Serialize, JsonSchema)]
pub struct Description {
    pub session: SessionInfo,
    /// The spec the session was created from, complete (the initial state).
    pub spec: SessionSpec,
    /// The current settings, as a full spec patch.
    pub gains: GainsPatch,
    pub leader_limits: LeaderLimitsPatch,
    /// The obstacles now.
    pub obstacles: Vec<ObstacleWire>,
    pub leader: LeaderOut,
    /// Where the formation puts each vehicle's handle point, relative to
    /// the leader, in world axes (the formation's offsets are fixed in the
    /// world frame): vehicle `i`'s place is `leader.position + places[i]`.
    pub places: Vec<V2>,
    /// The models beyond the paper now (docs/model.md); each null while off.
    pub models: ModelsWire,
    /// The last event this description includes; later events have larger `seq`.
    pub event_seq: u64,
    /// This client's frame rate, Hz, and whether frames carry forces.
    pub frame_rate_hz: f64,
    pub forces: bool,
    /// How this connection's `state` messages come: JSON text, or the
    /// binary frame of `api/ws/state-frame-binary.md`
    /// (`?encoding=binary`). Every other message is JSON text either way.
    pub encoding: FrameEncoding,
}

/// How a WebSocket client's state frames are encoded, chosen when it
/// connects (`?encoding=`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum FrameEncoding {
    /// A `state` JSON text message.
    #[default]
    Json,
    /// One binary message, little-endian fixed-size records.
    Binary,
}

/// Messages the server sends on the WebSocket.
#[derive(Debug, Clone, Serialize, JsonSchema)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ServerMessage {
    Description(Box<Description>),
    State(Box<StateFrame>),
    Event(EventMessage),
    Ack(Ack),
    Error(WsError),
}

/// A command was applied.
#[derive(Debug, Clone, Serialize, JsonSchema)]
pub struct Ack {
    pub request_id: Option<RequestId>,
    /// The first tick whose state reflects the command.
    pub tick: u64,
    /// The command's sequence number; see `StateFrame.command_seq`.
    pub command_seq: u64,
    /// The command's result, when it has one (an added obstacle with its id).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub result: Option<serde_json::Value>,
}

/// A command or message was rejected; nothing was applied.
#[derive(Debug, Clone, Serialize, JsonSchema)]
pub struct WsError {
    pub request_id: Option<RequestId>,
    pub code: ErrorCode,
    pub field: Option<String>,
    pub message: String,
}

/// Messages a client sends on the WebSocket. Each command is answered with
/// an `ack` or an `error` carrying its `request_id`.
#[derive(Debug, Clone, PartialEq, Deserialize, JsonSchema)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum ClientMessage {
    SetLeader {
        #[serde(default)]
        request_id: Option<RequestId>,
        leader: LeaderModeWire,
    },
    AddObstacle {
        #[serde(default)]
        request_id: Option<RequestId>,
        obstacle: ObstacleWire,
    },
    ReplaceObstacle {
        #[serde(default)]
        request_id: Option<RequestId>,
        id: u64,
        obstacle: ObstacleWire,
    },
    MoveObstacle {
        #[serde(default)]
        request_id: Option<RequestId>,
        id: u64,
        by: V2,
    },
    RemoveObstacle {
        #[serde(default)]
        request_id: Option<RequestId>,
        id: u64,
    },
    Pause {
        #[serde(default)]
        request_id: Option<RequestId>,
    },
    Resume {
        #[serde(default)]
        request_id: Option<RequestId>,
    },
    /// Vehicle `vehicle` fails from the next step on, or recovers (`null`),
    /// as `POST .../vehicles/{vehicle}/failure`.
    SetFailure {
        #[serde(default)]
        request_id: Option<RequestId>,
        vehicle: usize,
        failure: Option<FailureWire>,
    },
    /// The same changes as `PATCH /v1/sessions/{id}`.
    Update {
        #[serde(default)]
        request_id: Option<RequestId>,
        patch: Box<SessionPatch>,
    },
    /// Change this client's frame rate or whether frames carry forces.
    Subscribe {
        #[serde(default)]
        request_id: Option<RequestId>,
        #[serde(default)]
        frame_rate_hz: Option<f64>,
        #[serde(default)]
        forces: Option<bool>,
    },
}

impl ClientMessage {
    pub fn request_id(&self) -> Option<RequestId> {
        match self {
            ClientMessage::SetLeader { request_id, .. }
            | ClientMessage::AddObstacle { request_id, .. }
            | ClientMessage::ReplaceObstacle { request_id, .. }
            | ClientMessage::MoveObstacle { request_id, .. }
            | ClientMessage::RemoveObstacle { request_id, .. }
            | ClientMessage::Pause { request_id }
            | ClientMessage::Resume { request_id }
            | ClientMessage::Update { request_id, .. }
            | ClientMessage::SetFailure { request_id, .. }
            | ClientMessage::Subscribe { request_id, .. } => request_id.clone(),
        }
    }
}

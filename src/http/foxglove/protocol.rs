//! The Foxglove WebSocket protocol (v1) messages we send and take: JSON
//! text messages with an `op`, and binary ones with an opcode byte.

use std::collections::BTreeMap;

use axum::extract::ws::{Message, Utf8Bytes};
use serde::{Deserialize, Serialize};

/// The subprotocols we speak, in order of preference: the same protocol
/// under its old and new names.
pub const SUBPROTOCOLS: [&str; 2] = ["foxglove.websocket.v1", "foxglove.sdk.v1"];

/// Binary opcodes, server to client.
pub const MESSAGE_DATA: u8 = 0x01;
pub const TIME: u8 = 0x02;
/// Binary opcode, client to server.
pub const CLIENT_MESSAGE_DATA: u8 = 0x01;

/// `status.level`.
pub const INFO: u8 = 0;
pub const WARNING: u8 = 1;
pub const ERROR: u8 = 2;

#[derive(Debug, Serialize)]
#[serde(tag = "op", rename_all = "camelCase")]
pub enum ServerOp<'a> {
    #[serde(rename_all = "camelCase")]
    ServerInfo {
        name: String,
        capabilities: &'a [&'a str],
        supported_encodings: &'a [&'a str],
        metadata: BTreeMap<&'a str, String>,
        session_id: String,
    },
    Status {
        level: u8,
        message: String,
        #[serde(skip_serializing_if = "Option::is_none")]
        id: Option<&'a str>,
    },
    #[serde(rename_all = "camelCase")]
    RemoveStatus {
        status_ids: Vec<&'a str>,
    },
    Advertise {
        channels: Vec<ServerChannel<'a>>,
    },
    ParameterValues {
        parameters: Vec<Parameter>,
        #[serde(skip_serializing_if = "Option::is_none")]
        id: Option<String>,
    },
}

impl ServerOp<'_> {
    pub fn text(&self) -> Message {
        Message::Text(Utf8Bytes::from(serde_json::to_string(self).expect("protocol messages serialise")))
    }
}

#[derive(Debug, Serialize)]
#[serde(rename_all = "camelCase")]
pub struct ServerChannel<'a> {
    pub id: u32,
    pub topic: &'a str,
    pub encoding: &'a str,
    pub schema_name: &'a str,
    pub schema: &'a str,
    pub schema_encoding: &'a str,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Parameter {
    pub name: String,
    /// Absent in a `setParameters` means "unset".
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub value: Option<serde_json::Value>,
}

/// What a client sends as JSON. Fields we do not use are allowed (the
/// protocol grows), but the ones we use must be of their type.
#[derive(Debug, Deserialize)]
#[serde(tag = "op", rename_all = "camelCase")]
pub enum ClientOp {
    Subscribe {
        subscriptions: Vec<Subscription>,
    },
    #[serde(rename_all = "camelCase")]
    Unsubscribe {
        subscription_ids: Vec<u32>,
    },
    Advertise {
        channels: Vec<ClientChannel>,
    },
    #[serde(rename_all = "camelCase")]
    Unadvertise {
        channel_ids: Vec<u32>,
    },
    #[serde(rename_all = "camelCase")]
    GetParameters {
        parameter_names: Vec<String>,
        #[serde(default)]
        id: Option<String>,
    },
    SetParameters {
        parameters: Vec<Parameter>,
        #[serde(default)]
        id: Option<String>,
    },
    #[serde(rename_all = "camelCase")]
    SubscribeParameterUpdates {
        parameter_names: Vec<String>,
    },
    #[serde(rename_all = "camelCase")]
    UnsubscribeParameterUpdates {
        parameter_names: Vec<String>,
    },
}

#[derive(Debug, Deserialize)]
#[serde(rename_all = "camelCase")]
pub struct Subscription {
    pub id: u32,
    pub channel_id: u32,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "camelCase")]
pub struct ClientChannel {
    pub id: u32,
    pub topic: String,
    pub encoding: String,
    pub schema_name: String,
}

/// The ops a client may send that we do not offer, and why not.
pub fn unsupported(op: &str) -> Option<&'static str> {
    match op {
        "subscribeConnectionGraph" | "unsubscribeConnectionGraph" => Some("the connection graph is not offered"),
        "fetchAsset" => Some("assets are not offered"),
        _ => None,
    }
}

/// A message data frame: opcode, subscription id, log time, payload.
pub fn message_data(subscription: u32, log_time: u64, payload: &[u8]) -> Message {
    let mut b = Vec::with_capacity(13 + payload.len());
    b.push(MESSAGE_DATA);
    b.extend_from_slice(&subscription.to_le_bytes());
    b.extend_from_slice(&log_time.to_le_bytes());
    b.extend_from_slice(payload);
    Message::Binary(b.into())
}

pub fn time(ns: u64) -> Message {
    let mut b = Vec::with_capacity(9);
    b.push(TIME);
    b.extend_from_slice(&ns.to_le_bytes());
    Message::Binary(b.into())
}

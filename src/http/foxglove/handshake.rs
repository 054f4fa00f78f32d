//! What the server says first: its info and its channels.

use std::collections::BTreeMap;

use axum::extract::ws::Message;

use super::channel_id;
use super::protocol::{ServerChannel, ServerOp};
use crate::channels::Channel;
use crate::registry::Entry;

/// What we offer.
const CAPABILITIES: [&str; 4] = ["clientPublish", "parameters", "parametersSubscribe", "time"];
const ENCODINGS: [&str; 1] = ["json"];
/// Foxglove Studio (1.48) shows the 3D panel's publish tools only to a
/// server with a ROS profile, which this metadata entry gives; `humble`
/// makes it ROS 2, whose message names (`geometry_msgs/PoseStamped`, …)
/// are the ones we read, as JSON. Nothing else about our channels changes.
const ROS_DISTRO: &str = "humble";
pub(super) fn server_info(entry: &Entry) -> Message {
    let s = &entry.session;
    let mut metadata = BTreeMap::new();
    metadata.insert("ROS_DISTRO", ROS_DISTRO.to_string());
    metadata.insert("session", s.id().to_string());
    if let Some(n) = s.name() {
        metadata.insert("session_name", n);
    }
    metadata.insert("vehicles", s.vehicles().to_string());
    ServerOp::ServerInfo {
        name: format!("formation-server {}: session {}", env!("CARGO_PKG_VERSION"), s.id()),
        capabilities: &CAPABILITIES,
        supported_encodings: &ENCODINGS,
        metadata,
        session_id: format!("{}-{}", s.id(), entry.start.start_ns),
    }
    .text()
}

pub(super) fn advertise() -> Message {
    let channels = Channel::ALL
        .into_iter()
        .map(|c| {
            let (schema_name, schema) = c.schema();
            ServerChannel {
                id: channel_id(c),
                topic: c.topic(),
                encoding: "json",
                schema_name,
                schema: std::str::from_utf8(schema).expect("schemas are JSON text"),
                schema_encoding: "jsonschema",
            }
        })
        .collect();
    ServerOp::Advertise { channels }.text()
}

//! `/v1/sessions/{id}/foxglove`: the session live in Foxglove, over the
//! Foxglove WebSocket protocol (subprotocol `foxglove.websocket.v1`, or
//! `foxglove.sdk.v1`).
//!
//! The server advertises the recording's channels with the recording's
//! schemas, and sends each subscribed channel's messages for every state
//! the client is due, with `time` messages in the same clock: the
//! session's start plus its sim time. Each state's messages are encoded
//! once, by the first connection that sends them, and shared by the
//! others ([`crate::channels::live`]). Clients may publish (`geometry_msgs` JSON:
//! Teleop's twist, the 3D panel's goal pose and point; see [`publish`]) and
//! get and set the session's settings and models as parameters (see
//! [`params`]), and fail or recover a vehicle (`formation.VehicleFailure`).
//!
//! As on our own WebSocket, a reader task takes the client's messages and
//! the writer takes only the newest state, so a slow client skips states
//! (and is told so with a `status` warning) and one that reads nothing
//! for the stall timeout is closed. Bad client messages get a `status`
//! error and change nothing.

mod handshake;
mod models;
mod params;
mod protocol;
mod publish;
mod reader;
mod subscriptions;
mod writer;

use std::time::Duration;

use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{Message, WebSocketUpgrade};
use axum::extract::State;
use axum::http::StatusCode;
use axum::response::Response;
use axum::Extension;
use serde::Deserialize;

use super::error::{ApiError, ApiPath, ApiQuery};
use super::stream::accept;
use super::App;
use crate::channels::Channel;
use crate::config::Role;
use crate::wire::ErrorCode;
use protocol::ServerOp;
use writer::connection;

/// The whole scene is drawn again this often (sim time), as in recordings.
const SCENE_REFRESH: Duration = Duration::from_secs(5);
/// A client is told at most this often that it is skipping states.
const DROP_WARNING_EVERY: Duration = Duration::from_secs(5);
/// The advertised channel id of channel `c` is `c + 1`.
fn channel_id(c: Channel) -> u32 {
    c as u32 + 1
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FoxgloveQuery {
    frame_rate_hz: Option<f64>,
}

pub async fn upgrade(
    State(state): State<App>,
    ApiPath(id): ApiPath<u64>,
    ApiQuery(q): ApiQuery<FoxgloveQuery>,
    role: Option<Extension<Role>>,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    let role = role.map_or(Role::Viewer, |Extension(r)| r);
    let session = state.get(id)?;
    let rate = state
        .limits()
        .check_frame_rate("frame_rate_hz", q.frame_rate_hz.unwrap_or(state.config().ws_default_frame_rate_hz))?;
    let ws = ws.map_err(|e| {
        ApiError::new(
            StatusCode::UPGRADE_REQUIRED,
            ErrorCode::WebsocketRequired,
            None,
            format!("this route is a Foxglove WebSocket: {e}"),
        )
    })?;
    let ws = ws.protocols(protocol::SUBPROTOCOLS);
    if ws.selected_protocol().is_none() {
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            ErrorCode::SubprotocolRequired,
            Some("Sec-WebSocket-Protocol".into()),
            "this route speaks the Foxglove WebSocket protocol: offer the subprotocol foxglove.websocket.v1 (or foxglove.sdk.v1)",
        ));
    }
    let (app, entry) = (state.clone(), session.clone());
    accept(&state, &session, ws, rate, move |socket| connection(socket, app, entry, rate, role))
}

/// What the reader hands to the writer.
enum Control {
    Send(Message),
    Subscribe(Vec<protocol::Subscription>),
    Unsubscribe(Vec<u32>),
    ParameterUpdates {
        subscribe: bool,
        names: Vec<String>,
    },
    /// This client's command took effect at this tick: send the first
    /// state at or after it whatever the decimation, so that the client
    /// sees it at once (as our WebSocket does after an ack).
    Applied(u64),
    Close(u16, &'static str),
}

fn status(level: u8, message: impl Into<String>) -> Message {
    ServerOp::Status { level, message: message.into(), id: None }.text()
}

//! `/v1/sessions/{id}/ws`: a description first, then state frames at the
//! client's rate and events as they happen; commands in, each answered with
//! an ack or an error carrying its request id.
//!
//! The socket is split: a reader task parses commands and hands acks to the
//! writer over a small bounded queue; the writer takes only the newest state
//! (a `watch`), so a slow client skips frames instead of queueing them, and
//! a client that accepts nothing for the stall timeout is closed.

use std::sync::Arc;
use std::time::Instant;

use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{Message, Utf8Bytes, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::http::StatusCode;
use axum::response::Response;
use axum::Extension;
use futures_util::stream::SplitStream;
use futures_util::StreamExt;
use serde::Deserialize;
use tokio::sync::{broadcast, mpsc};
use tokio_util::sync::CancellationToken;

use formation_core::ObstacleId;

use super::convert::{self, session_info};
use super::error::{ApiError, ApiPath, ApiQuery};
use super::ratelimit::TokenBucket;
use super::stream::{
    accept, close_code_for, stalled, Decimator, Liveness, Writer, CLOSE_ERROR, CLOSE_GOING_AWAY, CLOSE_MOVED,
    CLOSE_NORMAL, CLOSE_POLICY, MOVED_REASON,
};
use super::App;
use crate::config::Role;
use crate::registry::Entry;
use crate::session::{Applied, Decimation, SessionError, Source, Update};
use crate::sinks::hub::{HubEvent, Snapshot, Viewer};
use crate::telemetry::Telemetry;
use crate::wire::{
    Ack, ClientMessage, Description, ErrorCode, EventWire, FrameEncoding, RequestId, ServerMessage, SessionStatus,
    WsError,
};

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WsQuery {
    frame_rate_hz: Option<f64>,
    forces: Option<bool>,
    encoding: Option<FrameEncoding>,
}

fn check_frame_rate(app: &App, rate: f64) -> Result<f64, ApiError> {
    Ok(app.limits().check_frame_rate("frame_rate_hz", rate)?)
}

pub async fn upgrade(
    State(state): State<App>,
    ApiPath(id): ApiPath<u64>,
    ApiQuery(q): ApiQuery<WsQuery>,
    role: Option<Extension<Role>>,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    let role = role.map_or(Role::Viewer, |Extension(r)| r);
    let session = state.get(id)?;
    let ws = ws.map_err(|e| {
        ApiError::new(
            StatusCode::UPGRADE_REQUIRED,
            ErrorCode::WebsocketRequired,
            None,
            format!("this route is a WebSocket: {e}"),
        )
    })?;
    let rate = check_frame_rate(&state, q.frame_rate_hz.unwrap_or(state.config().ws_default_frame_rate_hz))?;
    let forces = q.forces.unwrap_or(false);
    let encoding = q.encoding.unwrap_or_default();
    let (app, entry) = (state.clone(), session.clone());
    accept(&state, &session, ws, rate, move |socket| {
        client(socket, app, entry, Stream { rate, forces, encoding }, role)
    })
}

/// What the reader hands to the writer.
enum Control {
    /// Send as is.
    Send(Utf8Bytes),
    /// An ack: send it, then the first frame at or after `tick` whatever
    /// the decimation, so the client sees its command take effect.
    Ack(Utf8Bytes, u64),
    Subscribe {
        frame_rate_hz: Option<f64>,
        forces: Option<bool>,
        ack: Utf8Bytes,
    },
    Close(u16, &'static str),
}

fn encode(m: &ServerMessage) -> Utf8Bytes {
    serde_json::to_string(m).expect("server messages serialise").into()
}

fn error_message(request_id: Option<RequestId>, e: ApiError) -> Utf8Bytes {
    encode(&ServerMessage::Error(WsError {
        request_id,
        code: e.body.code,
        field: e.body.field,
        message: e.body.message,
    }))
}

/// What a client asked its stream to be.
#[derive(Clone, Copy)]
struct Stream {
    rate: f64,
    forces: bool,
    encoding: FrameEncoding,
}

async fn describe(entry: &Entry, stream: Stream) -> Result<(Utf8Bytes, u64), SessionError> {
    let d = entry.session.describe().await?;
    let seq = d.event_seq;
    let msg = ServerMessage::Description(Box::new(Description {
        session: session_info(entry),
        spec: entry.session.spec().clone(),
        gains: d.gains,
        leader_limits: d.leader_limits,
        obstacles: d.obstacles,
        leader: d.leader,
        places: d.places,
        models: d.models,
        event_seq: seq,
        frame_rate_hz: stream.rate,
        forces: stream.forces,
        encoding: stream.encoding,
    }));
    Ok((encode(&msg), seq))
}

/// Why the connection ends: the close code and reason.
type Close = (u16, &'static str);

/// One connection's writer and what it keeps between messages.
struct Connection {
    session: Entry,
    writer: Writer,
    telemetry: Arc<Telemetry>,
    viewer: Viewer,
    dec: Decimator,
    with_forces: bool,
    encoding: FrameEncoding,
    /// Events up to this sequence number are in the description sent.
    event_floor: u64,
    shutting_down: CancellationToken,
}

async fn client(socket: WebSocket, state: App, session: Entry, stream_as: Stream, role: Role) {
    let Stream { rate, forces, encoding } = stream_as;
    let (sink, stream) = socket.split();
    let cfg = state.config().clone();
    let mut writer = Writer::new(sink, cfg.ws_stall_timeout, state.shutdown_token().clone());
    let mut events = session.hub.events();
    let mut states = session.hub.states();
    let viewer = session.hub.viewer(rate, forces);

    let (event_floor, first) = match describe(&session, stream_as).await {
        Ok((text, seq)) => (seq, text),
        Err(e) => {
            let _ = writer.send(Message::Text(error_message(None, e.into()))).await;
            writer.close(CLOSE_ERROR, "session unavailable").await;
            return;
        }
    };
    if writer.send(Message::Text(first)).await.is_err() {
        return;
    }

    let liveness = Liveness::new();
    let (control_tx, mut control) = mpsc::channel::<Control>(64);
    let reader = tokio::spawn(read(stream, state.clone(), session.clone(), control_tx, liveness.clone(), role));
    let mut ping = tokio::time::interval(cfg.ws_ping_interval);
    ping.tick().await;
    let shutdown = state.shutdown_token().clone();
    let going_away = shutdown.clone().cancelled_owned();
    tokio::pin!(going_away);
    let mut c = Connection {
        session,
        writer,
        telemetry: state.telemetry().clone(),
        viewer,
        dec: Decimator::new(rate),
        with_forces: forces,
        encoding,
        event_floor,
        shutting_down: shutdown,
    };

    let (code, reason): Close = loop {
        let ended = tokio::select! {
            biased;
            _ = &mut going_away => Some((CLOSE_GOING_AWAY, "server shutting down")),
            m = control.recv() => c.control(m).await,
            e = events.recv() => c.event(e).await,
            changed = states.changed() => match changed {
                Err(_) => Some((CLOSE_NORMAL, "session ended")),
                Ok(()) => {
                    let snap = states.borrow_and_update().clone();
                    c.state(&snap, &mut events).await
                }
            },
            _ = ping.tick() => {
                if liveness.unresponsive(cfg.ws_ping_interval) {
                    c.telemetry.ws_closed_unresponsive.inc();
                    Some((CLOSE_POLICY, "no answer to pings"))
                } else {
                    c.send(Message::Ping(Default::default())).await
                }
            }
        };
        if let Some(close) = ended {
            break close;
        }
    };
    reader.abort();
    if reason == "stalled" {
        // The frames published while the writer was stuck were due too.
        let snap = states.borrow().clone();
        let p = snap.pacing;
        if let (Some(last), false) = (c.dec.last_tick, p.paused || p.unthrottled) {
            if let (true, missed) =
                Decimation::new(p.tick_rate_hz(), c.dec.frame_rate_hz).due_since(last, snap.frame.tick)
            {
                if snap.frame.tick > last {
                    c.telemetry.frames_dropped.add(missed + 1);
                }
            }
        }
    }
    if reason != "stalled" && reason != "gone" {
        c.writer.close(code, reason).await;
    }
    tracing::debug!(session = c.session.session.id(), code, reason, "websocket closed");
}

impl Connection {
    /// Sends one message; `Some` when the connection must end.
    async fn send(&mut self, m: Message) -> Option<Close> {
        self.writer.send(m).await.err().map(|why| stalled(&self.telemetry, why))
    }

    /// What the reader handed over (`None`: the reader has ended).
    async fn control(&mut self, c: Option<Control>) -> Option<Close> {
        match c {
            Some(Control::Send(text)) => self.send(Message::Text(text)).await,
            Some(Control::Ack(text, tick)) => {
                self.dec.force_from = Some(self.dec.force_from.map_or(tick, |t| t.min(tick)));
                self.send(Message::Text(text)).await
            }
            Some(Control::Subscribe { frame_rate_hz, forces, ack }) => {
                if let Some(r) = frame_rate_hz {
                    self.dec.frame_rate_hz = r;
                    self.viewer.set_rate(r);
                }
                if let Some(f) = forces {
                    self.with_forces = f;
                    self.viewer.set_forces(f);
                }
                self.send(Message::Text(ack)).await
            }
            Some(Control::Close(code, reason)) => Some((code, reason)),
            None => Some((CLOSE_NORMAL, "")),
        }
    }

    /// One of the session's events, passed on as the hub encoded it.
    async fn event(&mut self, e: Result<HubEvent, broadcast::error::RecvError>) -> Option<Close> {
        match e {
            Ok(HubEvent { seq, text, event, .. }) => {
                if seq <= self.event_floor {
                    return None;
                }
                // A session moving on to another node has not ended.
                if matches!(event.event, EventWire::SessionEnded { .. }) && self.session.hub.is_moving() {
                    return None;
                }
                self.send(Message::Text(text)).await
            }
            Err(broadcast::error::RecvError::Lagged(n)) => {
                // Too far behind the events: start again from a fresh description.
                self.telemetry.events_dropped.add(n);
                let stream = Stream { rate: self.dec.frame_rate_hz, forces: self.with_forces, encoding: self.encoding };
                match describe(&self.session, stream).await {
                    Ok((text, seq)) => {
                        self.event_floor = seq;
                        self.send(Message::Text(text)).await
                    }
                    Err(_) => Some((CLOSE_NORMAL, "session ended")),
                }
            }
            Err(broadcast::error::RecvError::Closed) => Some((CLOSE_NORMAL, "session ended")),
        }
    }

    /// A new state of the session: sent when the client is due one, or
    /// the end of the connection (after the last events) if the session
    /// ended, failed or moved.
    async fn state(&mut self, snap: &Snapshot, events: &mut broadcast::Receiver<HubEvent>) -> Option<Close> {
        match snap.status {
            SessionStatus::Ended if self.session.hub.is_moving() => return Some((CLOSE_MOVED, MOVED_REASON)),
            SessionStatus::Failed | SessionStatus::Ended => {
                // Pass on the last events (the end, the failure), then close.
                while let Ok(HubEvent { seq, text, .. }) = events.try_recv() {
                    if seq > self.event_floor && self.writer.send(Message::Text(text)).await.is_err() {
                        break;
                    }
                }
                if self.shutting_down.is_cancelled() {
                    return Some((CLOSE_GOING_AWAY, "server shutting down"));
                }
                let failed = snap.status == SessionStatus::Failed;
                return Some(if failed { (CLOSE_ERROR, "session failed") } else { (CLOSE_NORMAL, "session ended") });
            }
            _ => {}
        }
        let p = snap.pacing;
        let tick_rate = p.paced().then_some(p.tick_rate_hz());
        let (send, dropped) = self.dec.due(snap.frame.tick, snap.frame.command_seq, tick_rate, Instant::now());
        self.telemetry.frames_dropped.add(dropped);
        if !send {
            return None;
        }
        let msg = match self.encoding {
            FrameEncoding::Json => Message::Text(snap.encoded(self.with_forces)),
            FrameEncoding::Binary => Message::Binary(snap.encoded_binary(self.with_forces)),
        };
        let ended = self.send(msg).await;
        if ended.is_none() {
            self.telemetry.frames_sent.inc();
        }
        ended
    }
}

async fn read(
    mut stream: SplitStream<WebSocket>,
    state: App,
    session: Entry,
    control: mpsc::Sender<Control>,
    liveness: Liveness,
    role: Role,
) {
    let mut bucket = TokenBucket::new(state.limits().commands_per_second);
    while let Some(msg) = stream.next().await {
        liveness.heard();
        let text = match msg {
            Ok(Message::Text(t)) => t,
            Ok(Message::Binary(_)) => {
                let e = ApiError::new(
                    StatusCode::BAD_REQUEST,
                    ErrorCode::InvalidJson,
                    None,
                    "send commands as JSON text messages",
                );
                if control.send(Control::Send(error_message(None, e))).await.is_err() {
                    return;
                }
                continue;
            }
            Ok(Message::Ping(_) | Message::Pong(_)) => continue,
            Ok(Message::Close(_)) => break,
            Err(e) => {
                if let Some((code, why)) = close_code_for(e) {
                    let _ = control.send(Control::Close(code, why)).await;
                }
                return;
            }
        };
        if !bucket.allow() {
            state.telemetry().rate_limited.inc();
            let id = peek_request_id(&text);
            if control.send(Control::Send(error_message(id, ApiError::rate_limited()))).await.is_err() {
                return;
            }
            continue;
        }
        let out = command(&state, &session, &text, role).await;
        if control.send(out).await.is_err() {
            return;
        }
    }
    let _ = control.send(Control::Close(CLOSE_NORMAL, "")).await;
}

/// The request id of a message, if it has a usable one, for errors about
/// a message that did not parse.
fn peek_request_id(text: &str) -> Option<RequestId> {
    let v: serde_json::Value = serde_json::from_str(text).ok()?;
    serde_json::from_value(v.get("request_id")?.clone()).ok()
}

/// One client message parsed, with its request id (as far as it could
/// be read when it is refused).
fn parse(text: &str) -> Result<(Option<RequestId>, ClientMessage), Control> {
    let mut value: serde_json::Value = match serde_json::from_str(text) {
        Ok(v) => v,
        Err(e) => {
            let e = ApiError::new(StatusCode::BAD_REQUEST, ErrorCode::InvalidJson, None, format!("not JSON: {e}"));
            return Err(Control::Send(error_message(None, e)));
        }
    };
    let request_id = value.get("request_id").and_then(|v| serde_json::from_value::<RequestId>(v.clone()).ok());
    if let Some(RequestId::Text(t)) = &request_id {
        if t.len() > 256 {
            let e = ApiError::invalid("request_id", "at most 256 bytes");
            return Err(Control::Send(error_message(None, e)));
        }
    }
    if let Err(m) = crate::wire::conform::conform::<ClientMessage>(&mut value) {
        let e = ApiError::new(
            StatusCode::BAD_REQUEST,
            ErrorCode::InvalidJson,
            (!m.path.is_empty()).then_some(m.path),
            m.message,
        );
        return Err(Control::Send(error_message(request_id, e)));
    }
    match serde_path_to_error::deserialize(value) {
        Ok(m) => Ok((request_id, m)),
        Err(e) => {
            let path = e.path().to_string();
            let field = (!path.is_empty() && path != ".").then_some(path);
            let e = ApiError::new(StatusCode::BAD_REQUEST, ErrorCode::InvalidJson, field, e.into_inner().to_string());
            Err(Control::Send(error_message(request_id, e)))
        }
    }
}

/// Parses and carries out one client message.
async fn command(state: &App, session: &Entry, text: &str, role: Role) -> Control {
    let (request_id, msg) = match parse(text) {
        Ok(parsed) => parsed,
        Err(refused) => return refused,
    };
    let command = match msg {
        ClientMessage::Subscribe { frame_rate_hz, forces, .. } => {
            if let Some(r) = frame_rate_hz {
                if let Err(e) = check_frame_rate(state, r) {
                    return Control::Send(error_message(request_id, e));
                }
            }
            let tick = session.hub.snapshot().frame.tick;
            let ack = encode(&ServerMessage::Ack(Ack { request_id, tick, command_seq: 0, result: None }));
            return Control::Subscribe { frame_rate_hz, forces, ack };
        }
        _ if role < Role::Operator => {
            let e = ApiError::new(
                StatusCode::FORBIDDEN,
                ErrorCode::Forbidden,
                None,
                format!("commands need the operator role; this connection's is {role}"),
            );
            return Control::Send(error_message(request_id, e));
        }
        other => other,
    };
    if matches!(command, ClientMessage::AddObstacle { .. }) {
        if let Err(e) = state.check_obstacle_budget(1) {
            return Control::Send(error_message(request_id, e.into()));
        }
    }
    let s = &session.session;
    let limits = state.limits();
    let out: Result<(Applied, Option<serde_json::Value>), SessionError> = async {
        let with = |(a, o): (Applied, crate::wire::ObstacleWire)| {
            (a, Some(serde_json::to_value(o).expect("obstacles serialise")))
        };
        Ok(match command {
            ClientMessage::SetLeader { leader, .. } => {
                (s.set_leader(convert::leader_mode(limits, &leader)?, Source::Ws).await?, None)
            }
            ClientMessage::AddObstacle { obstacle, .. } => {
                let (id, shape) = convert::obstacle(limits, &obstacle)?;
                with(s.add_obstacle(id, shape, Source::Ws).await?)
            }
            ClientMessage::ReplaceObstacle { id, obstacle, .. } => {
                let shape = convert::replacement(limits, id, &obstacle)?;
                with(s.replace_obstacle(ObstacleId(id), shape, Source::Ws).await?)
            }
            ClientMessage::MoveObstacle { id, by, .. } => {
                with(s.move_obstacle(ObstacleId(id), by.into(), Source::Ws).await?)
            }
            ClientMessage::RemoveObstacle { id, .. } => (s.remove_obstacle(ObstacleId(id), Source::Ws).await?, None),
            ClientMessage::Pause { .. } => (s.update(Update::pause(true), Source::Ws).await?, None),
            ClientMessage::Resume { .. } => (s.update(Update::pause(false), Source::Ws).await?, None),
            ClientMessage::Update { patch, .. } => {
                (s.update(convert::update(limits, *patch)?, Source::Ws).await?, None)
            }
            ClientMessage::SetFailure { vehicle, failure, .. } => {
                (s.set_failure(vehicle, failure.map(Into::into), Source::Ws).await?, None)
            }
            ClientMessage::Subscribe { .. } => unreachable!("taken above"),
        })
    }
    .await;
    match out {
        Ok((a, result)) => Control::Ack(
            encode(&ServerMessage::Ack(Ack { request_id, tick: a.tick, command_seq: a.command_seq, result })),
            a.tick,
        ),
        Err(e) => Control::Send(error_message(request_id, e.into())),
    }
}

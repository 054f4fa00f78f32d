//! `/v1/sessions/{id}/foxglove`: the session live in Foxglove, over the
//! Foxglove WebSocket protocol (subprotocol `foxglove.websocket.v1`, or
//! `foxglove.sdk.v1`).
//!
//! The server advertises the recording's channels with the recording's
//! schemas, and sends each subscribed channel's messages for every state
//! the client is due (the same [`Encoder`] as the recorder, one per
//! connection), with `time` messages in the same clock: the session's
//! start plus its sim time. Clients may publish (`geometry_msgs` JSON:
//! Teleop's twist, the 3D panel's goal pose and point; see [`publish`]) and
//! get and set the session's settings as parameters (see [`params`]).
//!
//! As on our own WebSocket, a reader task takes the client's messages and
//! the writer takes only the newest state, so a slow client skips states
//! (and is told so with a `status` warning) and one that reads nothing
//! for the stall timeout is closed. Bad client messages get a `status`
//! error and change nothing.

mod params;
mod protocol;
mod publish;

use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, Instant};

use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::http::StatusCode;
use axum::response::Response;
use axum::Extension;
use futures_util::stream::SplitStream;
use futures_util::StreamExt;
use serde::Deserialize;
use tokio::sync::{broadcast, mpsc};

use formation_core::{LeaderMode, ObstacleShape, Vec2};

use super::convert;
use super::error::{ApiError, ApiPath, ApiQuery};
use super::ratelimit::TokenBucket;
use super::stream::{
    accept, close_code_for, stalled, Decimator, Liveness, Writer, CLOSE_ERROR, CLOSE_GOING_AWAY, CLOSE_MOVED,
    CLOSE_NORMAL, CLOSE_POLICY, MOVED_REASON,
};
use super::App;
use crate::channels::{Channel, Encoder, TOPICS};
use crate::config::Role;
use crate::registry::Entry;
use crate::session::{SessionError, SessionHandle, Source, Update};
use crate::sinks::hub::HubEvent;
use crate::wire::{EventWire, LeaderLimitsPatch, SessionStatus};
use protocol::{ClientOp, Parameter, ServerChannel, ServerOp, ERROR, INFO, WARNING};
use publish::{ClientChannels, DeadMan, Kind};

/// What we offer.
const CAPABILITIES: [&str; 4] = ["clientPublish", "parameters", "parametersSubscribe", "time"];
const ENCODINGS: [&str; 1] = ["json"];
/// Foxglove Studio (1.48) shows the 3D panel's publish tools only to a
/// server with a ROS profile, which this metadata entry gives; `humble`
/// makes it ROS 2, whose message names (`geometry_msgs/PoseStamped`, …)
/// are the ones we read, as JSON. Nothing else about our channels changes.
const ROS_DISTRO: &str = "humble";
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
            "websocket_required",
            None,
            format!("this route is a Foxglove WebSocket: {e}"),
        )
    })?;
    let ws = ws.protocols(protocol::SUBPROTOCOLS);
    if ws.selected_protocol().is_none() {
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            "subprotocol_required",
            Some("Sec-WebSocket-Protocol".into()),
            "this route speaks the Foxglove WebSocket protocol: offer the subprotocol foxglove.websocket.v1 (or foxglove.sdk.v1)",
        ));
    }
    let (app, entry) = (state.clone(), session.clone());
    accept(&state, &session, ws, move |socket| connection(socket, app, entry, rate, role))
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

/// Which parameters a client follows.
#[derive(Default)]
struct ParameterSubscriptions {
    all: bool,
    names: BTreeSet<String>,
}

impl ParameterSubscriptions {
    fn change(&mut self, subscribe: bool, names: Vec<String>) {
        match (subscribe, names.is_empty()) {
            (true, true) => self.all = true,
            (true, false) => self.names.extend(names),
            (false, true) => {
                self.all = false;
                self.names.clear();
            }
            (false, false) => {
                for n in names {
                    self.names.remove(&n);
                }
            }
        }
    }

    fn follows(&self, name: &str) -> bool {
        self.all || self.names.contains(name)
    }
}

/// The writer's view of the client's subscriptions: per channel, the
/// client's subscription id.
#[derive(Default)]
struct Subscriptions {
    by_channel: [Option<u32>; TOPICS.len()],
}

impl Subscriptions {
    fn subscribe(&mut self, list: Vec<protocol::Subscription>, enc: &mut Encoder) -> Vec<Message> {
        let mut problems = Vec::new();
        for s in list {
            let Some(c) = Channel::ALL.into_iter().find(|&c| channel_id(c) == s.channel_id) else {
                problems.push(status(
                    ERROR,
                    format!("subscribe: no channel {} (the channels are 1 to {})", s.channel_id, TOPICS.len()),
                ));
                continue;
            };
            if self.by_channel.contains(&Some(s.id)) {
                problems.push(status(ERROR, format!("subscribe: subscription id {} is already in use", s.id)));
                continue;
            }
            if let Some(other) = self.by_channel[c as usize] {
                problems.push(status(
                    ERROR,
                    format!("subscribe: {} is already subscribed, as subscription {other}", c.topic()),
                ));
                continue;
            }
            self.by_channel[c as usize] = Some(s.id);
            if c == Channel::Scene {
                enc.redraw();
            }
        }
        self.apply(enc);
        problems
    }

    fn unsubscribe(&mut self, ids: Vec<u32>, enc: &mut Encoder) -> Vec<Message> {
        let mut problems = Vec::new();
        for id in ids {
            match self.by_channel.iter_mut().find(|s| **s == Some(id)) {
                Some(s) => *s = None,
                None => problems.push(status(WARNING, format!("unsubscribe: no subscription {id}"))),
            }
        }
        self.apply(enc);
        problems
    }

    fn apply(&self, enc: &mut Encoder) {
        for (w, s) in enc.wanted.iter_mut().zip(&self.by_channel) {
            *w = s.is_some();
        }
    }

    fn any(&self) -> bool {
        self.by_channel.iter().any(Option::is_some)
    }
}

fn server_info(entry: &Entry) -> Message {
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

fn advertise() -> Message {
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

async fn connection(socket: WebSocket, state: App, entry: Entry, rate: f64, role: Role) {
    let (sink, stream) = socket.split();
    let cfg = state.config().clone();
    let mut out = Writer::new(sink, cfg.ws_stall_timeout, state.shutdown_token().clone());
    let telemetry = state.telemetry().clone();
    let mut events = entry.hub.events();
    let mut states = entry.hub.states();
    let _viewer = entry.hub.viewer(rate, false);

    let described = match entry.session.describe().await {
        Ok(d) => d,
        Err(e) => {
            let _ = out.send(status(ERROR, format!("session unavailable: {e}"))).await;
            out.close(CLOSE_ERROR, "session unavailable").await;
            return;
        }
    };
    let mut event_floor = described.event_seq;
    let mut enc = Encoder::new(&entry.start, SCENE_REFRESH, false);
    enc.set_obstacles(described.obstacles.clone());
    let mut subs = Subscriptions::default();
    subs.apply(&mut enc);
    for m in [server_info(&entry), advertise()] {
        if out.send(m).await.is_err() {
            return;
        }
    }

    let liveness = Liveness::new();
    let (control_tx, mut control) = mpsc::channel::<Control>(64);
    let reader = tokio::spawn(read(
        stream,
        state.clone(),
        entry.clone(),
        control_tx,
        liveness.clone(),
        described.leader_limits,
        role,
    ));
    let mut ping = tokio::time::interval(cfg.ws_ping_interval);
    ping.tick().await;
    let mut dec = Decimator::new(rate);
    let mut params = ParameterSubscriptions::default();
    let mut skips = Skips::new(Instant::now());
    let shutdown = state.shutdown_token().clone();
    let going_away = shutdown.clone().cancelled_owned();
    tokio::pin!(going_away);
    let mut batch: Vec<Message> = Vec::with_capacity(8);

    let (code, reason): (u16, &'static str) = loop {
        tokio::select! {
            biased;
            _ = &mut going_away => break (CLOSE_GOING_AWAY, "server shutting down"),
            c = control.recv() => {
                let msgs = match c {
                    Some(Control::Send(m)) => vec![m],
                    Some(Control::Subscribe(list)) => subs.subscribe(list, &mut enc),
                    Some(Control::Unsubscribe(ids)) => subs.unsubscribe(ids, &mut enc),
                    Some(Control::ParameterUpdates { subscribe, names }) => { params.change(subscribe, names); Vec::new() }
                    Some(Control::Applied(tick)) => { dec.force_from = Some(dec.force_from.map_or(tick, |t| t.min(tick))); Vec::new() }
                    Some(Control::Close(code, reason)) => break (code, reason),
                    None => break (CLOSE_NORMAL, ""),
                };
                if let Err(why) = send_all(&mut out, msgs).await { break stalled(&telemetry, why); }
            }
            e = events.recv() => match e {
                Ok(HubEvent { seq, event, .. }) => {
                    if seq <= event_floor { continue; }
                    batch.clear();
                    let _ = enc.event(&event, |c, t, data| {
                        if let Some(sub) = subs.by_channel[c as usize] { batch.push(protocol::message_data(sub, t, data)); }
                        Ok::<(), ()>(())
                    });
                    let changed = match &event.event {
                        EventWire::Settings { patch } => params::of_patch(patch),
                        EventWire::Paused => vec![Parameter { name: "/paused".into(), value: Some(true.into()) }],
                        EventWire::Resumed => vec![Parameter { name: "/paused".into(), value: Some(false.into()) }],
                        _ => Vec::new(),
                    };
                    let followed: Vec<Parameter> = changed.into_iter().filter(|p| params.follows(&p.name)).collect();
                    if !followed.is_empty() {
                        batch.push(ServerOp::ParameterValues { parameters: followed, id: None }.text());
                    }
                    if let Err(why) = send_all(&mut out, std::mem::take(&mut batch)).await { break stalled(&telemetry, why); }
                }
                Err(broadcast::error::RecvError::Lagged(n)) => {
                    // Too far behind the events: take the obstacles afresh.
                    telemetry.events_dropped.add(n);
                    match entry.session.describe().await {
                        Ok(d) => {
                            event_floor = d.event_seq;
                            enc.set_obstacles(d.obstacles);
                            let m = status(WARNING, format!("{n} events were skipped: this connection fell behind"));
                            if let Err(why) = out.send(m).await { break stalled(&telemetry, why); }
                        }
                        Err(_) => break (CLOSE_NORMAL, "session ended"),
                    }
                }
                Err(broadcast::error::RecvError::Closed) => break (CLOSE_NORMAL, "session ended"),
            },
            changed = states.changed() => {
                if changed.is_err() { break (CLOSE_NORMAL, "session ended"); }
                let snap = states.borrow_and_update().clone();
                if snap.status == SessionStatus::Ended && entry.hub.is_moving() {
                    let _ = out.send(status(WARNING, MOVED_REASON)).await;
                    break (CLOSE_MOVED, MOVED_REASON);
                }
                if let SessionStatus::Failed | SessionStatus::Ended = snap.status {
                    let why = if snap.status == SessionStatus::Failed {
                        format!("the session failed: {}", snap.error.as_deref().unwrap_or("unknown error"))
                    } else {
                        "the session ended".to_string()
                    };
                    let _ = out.send(status(if snap.status == SessionStatus::Failed { ERROR } else { INFO }, why)).await;
                    if shutdown.is_cancelled() { break (CLOSE_GOING_AWAY, "server shutting down"); }
                    break if snap.status == SessionStatus::Failed { (CLOSE_ERROR, "session failed") } else { (CLOSE_NORMAL, "session ended") };
                }
                let p = snap.pacing;
                let tick_rate = p.paced().then_some(p.tick_rate_hz());
                let now = Instant::now();
                let (send, dropped) = dec.due(snap.frame.tick, snap.frame.command_seq, tick_rate, now);
                telemetry.frames_dropped.add(dropped);
                if !send { continue; }
                batch.clear();
                batch.push(protocol::time(enc.log_time(snap.frame.sim_time)));
                if subs.any() {
                    let _ = enc.state(&snap.frame, |c, t, data| {
                        if let Some(sub) = subs.by_channel[c as usize] { batch.push(protocol::message_data(sub, t, data)); }
                        Ok::<(), ()>(())
                    });
                }
                if let Some(m) = skips.sent(dropped, now, dec.frame_rate_hz) { batch.push(m); }
                if let Err(why) = send_all(&mut out, std::mem::take(&mut batch)).await { break stalled(&telemetry, why); }
                telemetry.frames_sent.inc();
            }
            _ = ping.tick() => {
                if liveness.unresponsive(cfg.ws_ping_interval) {
                    telemetry.ws_closed_unresponsive.inc();
                    break (CLOSE_POLICY, "no answer to pings");
                }
                if let Err(why) = out.send(Message::Ping(Default::default())).await { break stalled(&telemetry, why); }
            }
        }
    };
    reader.abort();
    if reason != "stalled" && reason != "gone" {
        out.close(code, reason).await;
    }
    tracing::debug!(session = entry.session.id(), code, reason, "foxglove websocket closed");
}

/// Whether a client keeps up, judged over windows of
/// [`DROP_WARNING_EVERY`]: a `status` warning while it skips more than a
/// tenth of the states it is due, taken back once it keeps up again. (A
/// state skipped now and then, as a browser stalls for a moment, is not
/// worth a problem in the client's list.)
struct Skips {
    since: Instant,
    sent: u64,
    skipped: u64,
    warned: bool,
}

const SKIPS_STATUS: &str = "states-skipped";

impl Skips {
    fn new(now: Instant) -> Self {
        Skips { since: now, sent: 0, skipped: 0, warned: false }
    }

    /// A state was sent after `skipped` were skipped; the status to send, if any.
    fn sent(&mut self, skipped: u64, now: Instant, rate: f64) -> Option<Message> {
        self.sent += 1;
        self.skipped += skipped;
        if now.duration_since(self.since) < DROP_WARNING_EVERY {
            return None;
        }
        let (sent, skipped) = (self.sent, self.skipped);
        *self = Skips { since: now, sent: 0, skipped: 0, warned: self.warned };
        if skipped * 10 > sent + skipped {
            self.warned = true;
            let message = format!(
                "{skipped} of {} states skipped in the last {} s: this connection is slower than the session at {rate} Hz; showing the newest",
                sent + skipped,
                DROP_WARNING_EVERY.as_secs()
            );
            Some(ServerOp::Status { level: WARNING, message, id: Some(SKIPS_STATUS) }.text())
        } else if std::mem::take(&mut self.warned) {
            Some(ServerOp::RemoveStatus { status_ids: vec![SKIPS_STATUS] }.text())
        } else {
            None
        }
    }
}

/// Sends messages in one flush.
async fn send_all(out: &mut Writer, msgs: Vec<Message>) -> Result<(), &'static str> {
    if msgs.is_empty() {
        return Ok(());
    }
    for m in msgs {
        out.feed(m).await?;
    }
    out.flush().await
}

/// Stops the leader if the client was driving it when the connection
/// ends, however it ends.
struct Driving {
    session: SessionHandle,
    on: bool,
}

impl Drop for Driving {
    fn drop(&mut self) {
        if self.on {
            let s = self.session.clone();
            tokio::spawn(async move {
                let _ = s.set_leader(LeaderMode::Hold, Source::Foxglove).await;
            });
        }
    }
}

/// The reader's state: the client's channels, the teleop dead-man, and
/// the leader's limits that twists are clamped to.
struct Reader {
    state: App,
    entry: Entry,
    control: mpsc::Sender<Control>,
    channels: ClientChannels,
    dead_man: DeadMan,
    driving: Driving,
    limits: LeaderLimitsPatch,
    /// What this connection may do: publishing and setting parameters
    /// need the operator role.
    role: Role,
}

async fn read(
    mut stream: SplitStream<WebSocket>,
    state: App,
    entry: Entry,
    control: mpsc::Sender<Control>,
    liveness: Liveness,
    limits: LeaderLimitsPatch,
    role: Role,
) {
    let mut bucket = TokenBucket::new(state.limits().commands_per_second);
    let driving = Driving { session: entry.session.clone(), on: false };
    let mut r = Reader {
        state,
        entry,
        control,
        channels: ClientChannels::default(),
        dead_man: DeadMan::default(),
        driving,
        limits,
        role,
    };
    loop {
        let deadline = r.dead_man.deadline();
        let msg = tokio::select! {
            m = stream.next() => m,
            _ = sleep_until(deadline) => {
                r.stop_teleop().await;
                continue;
            }
        };
        let Some(msg) = msg else { break };
        liveness.heard();
        let replies = match msg {
            Ok(Message::Ping(_) | Message::Pong(_)) => continue,
            Ok(Message::Close(_)) => break,
            Err(e) => {
                if let Some((code, why)) = close_code_for(e) {
                    let _ = r.control.send(Control::Close(code, why)).await;
                }
                return;
            }
            Ok(_) if !bucket.allow() => {
                r.state.telemetry().rate_limited.inc();
                vec![status(
                    ERROR,
                    format!(
                        "too many messages: at most {} a second; this one was dropped",
                        r.state.limits().commands_per_second
                    ),
                )]
            }
            Ok(Message::Text(t)) => r.text(&t).await,
            Ok(Message::Binary(b)) => r.binary(&b).await,
        };
        for m in replies {
            if r.control.send(Control::Send(m)).await.is_err() {
                return;
            }
        }
    }
    let _ = r.control.send(Control::Close(CLOSE_NORMAL, "")).await;
}

async fn sleep_until(deadline: Option<Instant>) {
    match deadline {
        Some(t) => tokio::time::sleep_until(t.into()).await,
        None => std::future::pending().await,
    }
}

impl Reader {
    /// One JSON op; returns the messages to answer with.
    async fn text(&mut self, text: &str) -> Vec<Message> {
        let value: serde_json::Value = match serde_json::from_str(text) {
            Ok(v) => v,
            Err(e) => return vec![status(ERROR, format!("not JSON: {e}"))],
        };
        let op_name = value.get("op").and_then(|o| o.as_str()).unwrap_or_default().to_string();
        if let Some(why) = protocol::unsupported(&op_name) {
            return vec![status(ERROR, format!("{op_name}: {why}"))];
        }
        let op: ClientOp = match serde_path_to_error::deserialize(value) {
            Ok(op) => op,
            Err(e) if op_name.is_empty() => {
                return vec![status(ERROR, format!("a message without a string \"op\": {}", e.into_inner()))]
            }
            Err(e) => {
                let path = e.path().to_string();
                let at = if path.is_empty() || path == "." { String::new() } else { format!(" at {path}") };
                return vec![status(ERROR, format!("{op_name}{at}: {}", e.into_inner()))];
            }
        };
        match op {
            ClientOp::Subscribe { subscriptions } => self.to_writer(Control::Subscribe(subscriptions)).await,
            ClientOp::Unsubscribe { subscription_ids } => self.to_writer(Control::Unsubscribe(subscription_ids)).await,
            ClientOp::SubscribeParameterUpdates { parameter_names } => {
                self.to_writer(Control::ParameterUpdates { subscribe: true, names: parameter_names }).await
            }
            ClientOp::UnsubscribeParameterUpdates { parameter_names } => {
                self.to_writer(Control::ParameterUpdates { subscribe: false, names: parameter_names }).await
            }
            ClientOp::Advertise { channels } => self.advertise(channels).await,
            ClientOp::Unadvertise { channel_ids } => {
                let mut out = Vec::new();
                for id in channel_ids {
                    match self.channels.by_id.remove(&id) {
                        Some(c) if c.kind == Kind::Twist && self.dead_man.deadline().is_some() => {
                            self.stop_teleop().await
                        }
                        Some(_) => {}
                        None => out.push(status(WARNING, format!("unadvertise: no client channel {id}"))),
                    }
                }
                out
            }
            ClientOp::GetParameters { parameter_names, id } => match self.parameters().await {
                Ok(all) => {
                    let parameters = if parameter_names.is_empty() {
                        all
                    } else {
                        all.into_iter().filter(|p| parameter_names.contains(&p.name)).collect()
                    };
                    vec![ServerOp::ParameterValues { parameters, id }.text()]
                }
                Err(e) => vec![status(ERROR, format!("getParameters: {e}"))],
            },
            ClientOp::SetParameters { parameters, id } => self.set_parameters(parameters, id).await,
        }
    }

    async fn to_writer(&self, c: Control) -> Vec<Message> {
        let _ = self.control.send(c).await;
        Vec::new()
    }

    async fn advertise(&mut self, channels: Vec<protocol::ClientChannel>) -> Vec<Message> {
        let mut out = Vec::new();
        for c in channels {
            if c.encoding != "json" {
                out.push(status(
                    ERROR,
                    format!("advertise {}: encoding {:?} is not supported; use json", c.topic, c.encoding),
                ));
                continue;
            }
            if !self.channels.by_id.contains_key(&c.id) && self.channels.by_id.len() >= publish::MAX_CLIENT_CHANNELS {
                out.push(status(
                    ERROR,
                    format!("advertise {}: at most {} client channels", c.topic, publish::MAX_CLIENT_CHANNELS),
                ));
                continue;
            }
            let kind = Kind::of(&c.schema_name);
            // Studio's 3D panel advertises `/initialpose` whatever the
            // server; its messages are taken and not used (see the docs),
            // without a status that would show as a problem.
            self.channels.by_id.insert(c.id, publish::ClientChannel { topic: c.topic, kind });
        }
        out
    }

    /// One binary message: client message data on an advertised channel.
    async fn binary(&mut self, b: &[u8]) -> Vec<Message> {
        if b.first() != Some(&protocol::CLIENT_MESSAGE_DATA) || b.len() < 5 {
            return vec![status(
                ERROR,
                "binary messages must be client message data: opcode 1, a 4-byte channel id, then the payload",
            )];
        }
        let id = u32::from_le_bytes([b[1], b[2], b[3], b[4]]);
        let Some(channel) = self.channels.by_id.get(&id).cloned() else {
            return vec![status(ERROR, format!("message on client channel {id}, which was not advertised"))];
        };
        let payload = &b[5..];
        if channel.kind != Kind::Unused && self.role < Role::Operator {
            return vec![status(
                ERROR,
                format!("{}: commands need the operator role; this connection's is {}", channel.topic, self.role),
            )];
        }
        let out = match channel.kind {
            Kind::Twist => self.twist(payload).await,
            Kind::Goal => self.goal(payload).await,
            Kind::Point => self.point(payload).await,
            Kind::Unused => Ok(()),
        };
        match out {
            Ok(()) => Vec::new(),
            Err(e) => vec![status(ERROR, format!("{}: {e}", channel.topic))],
        }
    }

    async fn twist(&mut self, payload: &[u8]) -> Result<(), String> {
        let t: publish::Twist = parse(payload)?;
        let (vx, vy, w) = (t.linear.x, t.linear.y, t.angular.z);
        if ![vx, vy, w].iter().all(|c| c.is_finite()) {
            return Err("linear and angular must be finite".into());
        }
        let twist = |limits: &LeaderLimitsPatch| {
            let max_speed = limits.max_speed.unwrap_or(1.0);
            let max_turn = limits.max_turn_rate.unwrap_or(1.0);
            let speed = vx.hypot(vy);
            let scale = if speed > max_speed { max_speed / speed } else { 1.0 };
            LeaderMode::Twist { linear: Vec2::new(vx * scale, vy * scale), angular: w.clamp(-max_turn, max_turn) }
        };
        let s = &self.entry.session;
        let mut applied = s.set_leader(twist(&self.limits), Source::Foxglove).await;
        if applied.is_err() {
            // The limits may have changed since we read them.
            if let Ok(d) = s.describe().await {
                self.limits = d.leader_limits;
                applied = s.set_leader(twist(&self.limits), Source::Foxglove).await;
            }
        }
        let applied = applied.map_err(|e| e.to_string())?;
        self.applied(applied.tick).await;
        self.dead_man.fed(Instant::now());
        self.driving.on = true;
        Ok(())
    }

    /// The dead-man fired, or the teleop channel went away.
    async fn stop_teleop(&mut self) {
        self.dead_man.disarm();
        self.driving.on = false;
        // Only if the leader is still ours to stop: another client may have
        // given it something else to do.
        if matches!(self.entry.hub.snapshot().frame.leader.mode, crate::wire::LeaderModeWire::Twist { .. }) {
            let _ = self.entry.session.set_leader(LeaderMode::Hold, Source::Foxglove).await;
        }
    }

    async fn goal(&mut self, payload: &[u8]) -> Result<(), String> {
        let g: publish::PoseStamped = parse(payload)?;
        let now = self.entry.hub.snapshot();
        let (x, y) = publish::in_world(&g.header.frame_id, g.pose.position.x, g.pose.position.y, &now.frame)?;
        let mode = LeaderMode::GoTo { target: Vec2::new(x, y), speed: None };
        let applied = self.entry.session.set_leader(mode, Source::Foxglove).await.map_err(|e| e.to_string())?;
        self.applied(applied.tick).await;
        self.dead_man.disarm();
        self.driving.on = false;
        Ok(())
    }

    async fn point(&mut self, payload: &[u8]) -> Result<(), String> {
        let p: publish::PointStamped = parse(payload)?;
        let now = self.entry.hub.snapshot();
        let (x, y) = publish::in_world(&p.header.frame_id, p.point.x, p.point.y, &now.frame)?;
        let shape = ObstacleShape::Circle { center: Vec2::new(x, y), radius: publish::CLICKED_OBSTACLE_RADIUS };
        self.state.check_obstacle_budget(1).map_err(|e| e.to_string())?;
        let (applied, _) =
            self.entry.session.add_obstacle(None, shape, Source::Foxglove).await.map_err(|e| e.to_string())?;
        self.applied(applied.tick).await;
        Ok(())
    }

    async fn applied(&self, tick: u64) {
        let _ = self.control.send(Control::Applied(tick)).await;
    }

    async fn parameters(&self) -> Result<Vec<Parameter>, SessionError> {
        let d = self.entry.session.describe().await?;
        Ok(params::current(&d, self.entry.hub.snapshot().pacing))
    }

    async fn set_parameters(&mut self, parameters: Vec<Parameter>, id: Option<String>) -> Vec<Message> {
        let names: Vec<String> = parameters.iter().map(|p| p.name.clone()).collect();
        let role = self.role;
        let outcome: Result<(), String> = async {
            if role < Role::Operator {
                return Err(format!("setting parameters needs the operator role; this connection's is {role}"));
            }
            let patch = params::to_patch(&parameters).map_err(|r| format!("{}: {}", r.parameter, r.message))?;
            let update: Update =
                convert::update(self.state.limits(), patch).map_err(|e| as_parameter(e.to_string()))?;
            let applied =
                self.entry.session.update(update, Source::Foxglove).await.map_err(|e| as_parameter(e.to_string()))?;
            self.applied(applied.tick).await;
            Ok(())
        }
        .await;
        let mut out = Vec::new();
        if let Err(e) = &outcome {
            out.push(status(ERROR, format!("setParameters: {e}; nothing was changed")));
        }
        // The values now, changed or not, so that the panel shows the truth.
        if let Ok(all) = self.parameters().await {
            if let Some(l) = all.iter().find(|p| p.name == "/leader_limits/max_speed") {
                self.limits.max_speed = l.value.as_ref().and_then(|v| v.as_f64());
            }
            if let Some(l) = all.iter().find(|p| p.name == "/leader_limits/max_turn_rate") {
                self.limits.max_turn_rate = l.value.as_ref().and_then(|v| v.as_f64());
            }
            let parameters = all.into_iter().filter(|p| names.contains(&p.name)).collect();
            out.push(ServerOp::ParameterValues { parameters, id }.text());
        }
        out
    }
}

/// A PATCH field name in an error (`gains.k_vl: …`) as its parameter (`/gains/k_vl: …`).
fn as_parameter(message: String) -> String {
    match message.split_once(": ") {
        Some((field, rest)) if !field.contains(' ') => format!("/{}: {rest}", field.replace('.', "/")),
        _ => message,
    }
}

fn parse<'a, T: Deserialize<'a>>(payload: &'a [u8]) -> Result<T, String> {
    let mut de = serde_json::Deserializer::from_slice(payload);
    serde_path_to_error::deserialize(&mut de).map_err(|e| {
        let path = e.path().to_string();
        if path.is_empty() || path == "." {
            format!("not a message of its type: {}", e.into_inner())
        } else {
            format!("{path}: {}", e.into_inner())
        }
    })
}

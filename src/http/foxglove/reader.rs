//! The reader: the client's messages, each turned into a command, a
//! reply, or a control for the writer.

use std::time::Instant;

use axum::extract::ws::{Message, WebSocket};
use futures_util::stream::SplitStream;
use futures_util::StreamExt;
use serde::Deserialize;
use tokio::sync::mpsc;

use formation_core::{LeaderMode, ObstacleShape, Vec2};

use super::protocol::{self, ClientOp, Parameter, ServerOp, ERROR, WARNING};
use super::publish::{self, ClientChannels, DeadMan, Kind};
use super::{params, status, Control};
use crate::config::Role;
use crate::http::convert;
use crate::http::ratelimit::TokenBucket;
use crate::http::stream::{close_code_for, Liveness, CLOSE_NORMAL};
use crate::http::App;
use crate::registry::Entry;
use crate::session::{SessionError, SessionHandle, Source, Update};
use crate::wire::LeaderLimitsPatch;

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

pub(super) async fn read(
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
            Kind::Failure => self.failure(payload).await,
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

    async fn failure(&mut self, payload: &[u8]) -> Result<(), String> {
        let f: publish::VehicleFailure = parse(payload)?;
        let failure = f.failure.map(Into::into);
        let applied =
            self.entry.session.set_failure(f.vehicle, failure, Source::Foxglove).await.map_err(|e| e.to_string())?;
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
            // The models are set field by field, onto the ones it has now.
            let now = self.entry.session.describe().await.map_err(|e| e.to_string())?.models;
            let patch = params::to_patch(&parameters, &now).map_err(|r| format!("{}: {}", r.parameter, r.message))?;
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

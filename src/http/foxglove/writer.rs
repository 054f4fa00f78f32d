//! The writer: the session's states and events to the client, as the
//! messages of the channels it subscribed to.

use std::time::Instant;

use axum::extract::ws::{Message, WebSocket};
use futures_util::StreamExt;
use tokio::sync::{broadcast, mpsc};

use super::handshake::{advertise, server_info};
use super::protocol::{self, Parameter, ServerOp, ERROR, INFO, WARNING};
use super::reader::read;
use super::subscriptions::{ParameterSubscriptions, Subscriptions};
use super::{params, status, Control, DROP_WARNING_EVERY, SCENE_REFRESH};
use crate::channels::live::Live;
use crate::config::Role;
use crate::http::stream::{
    stalled, Decimator, Liveness, Writer, CLOSE_ERROR, CLOSE_GOING_AWAY, CLOSE_MOVED, CLOSE_NORMAL, CLOSE_POLICY,
    MOVED_REASON,
};
use crate::http::App;
use crate::registry::Entry;
use crate::sinks::hub::HubEvent;
use crate::sinks::hub::Snapshot;
use crate::telemetry::Telemetry;
use crate::wire::{EventWire, SessionStatus};

/// Why the connection ends: the close code and reason.
type Close = (u16, &'static str);

/// One connection's writer and what it keeps between messages.
struct Connection {
    entry: Entry,
    out: Writer,
    telemetry: std::sync::Arc<Telemetry>,
    enc: Live,
    subs: Subscriptions,
    params: ParameterSubscriptions,
    dec: Decimator,
    skips: Skips,
    /// Events up to this sequence number happened before the connection.
    event_floor: u64,
    batch: Vec<Message>,
    shutting_down: tokio_util::sync::CancellationToken,
}

pub(super) async fn connection(socket: WebSocket, state: App, entry: Entry, rate: f64, role: Role) {
    let (sink, stream) = socket.split();
    let cfg = state.config().clone();
    let mut out = Writer::new(sink, cfg.ws_stall_timeout, state.shutdown_token().clone());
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
    let mut enc = Live::new(&entry.start, SCENE_REFRESH);
    let subs = Subscriptions::default();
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
    let shutdown = state.shutdown_token().clone();
    let going_away = shutdown.clone().cancelled_owned();
    tokio::pin!(going_away);
    let mut c = Connection {
        entry,
        out,
        telemetry: state.telemetry().clone(),
        enc,
        subs,
        params: ParameterSubscriptions::default(),
        dec: Decimator::new(rate),
        skips: Skips::new(Instant::now()),
        event_floor: described.event_seq,
        batch: Vec::with_capacity(8),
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
                    c.state(&snap).await
                }
            },
            _ = ping.tick() => {
                if liveness.unresponsive(cfg.ws_ping_interval) {
                    c.telemetry.ws_closed_unresponsive.inc();
                    Some((CLOSE_POLICY, "no answer to pings"))
                } else {
                    c.out.send(Message::Ping(Default::default())).await.err().map(|why| stalled(&c.telemetry, why))
                }
            }
        };
        if let Some(close) = ended {
            break close;
        }
    };
    reader.abort();
    if reason != "stalled" && reason != "gone" {
        c.out.close(code, reason).await;
    }
    tracing::debug!(session = c.entry.session.id(), code, reason, "foxglove websocket closed");
}

impl Connection {
    /// Sends messages in one flush; `Some` when the connection must end.
    async fn send_all(&mut self, msgs: Vec<Message>) -> Option<Close> {
        if msgs.is_empty() {
            return None;
        }
        let sent = async {
            for m in msgs {
                self.out.feed(m).await?;
            }
            self.out.flush().await
        };
        sent.await.err().map(|why| stalled(&self.telemetry, why))
    }

    /// What the reader handed over (`None`: the reader has ended).
    async fn control(&mut self, c: Option<Control>) -> Option<Close> {
        let msgs = match c {
            Some(Control::Send(m)) => vec![m],
            Some(Control::Subscribe(list)) => self.subs.subscribe(list, &mut self.enc),
            Some(Control::Unsubscribe(ids)) => self.subs.unsubscribe(ids, &mut self.enc),
            Some(Control::ParameterUpdates { subscribe, names }) => {
                self.params.change(subscribe, names);
                Vec::new()
            }
            Some(Control::Applied(tick)) => {
                self.dec.force_from = Some(self.dec.force_from.map_or(tick, |t| t.min(tick)));
                Vec::new()
            }
            Some(Control::Close(code, reason)) => return Some((code, reason)),
            None => return Some((CLOSE_NORMAL, "")),
        };
        self.send_all(msgs).await
    }

    /// One of the session's events: on the channels that show it, and as
    /// the parameters it changed to a client that follows them.
    async fn event(&mut self, e: Result<HubEvent, broadcast::error::RecvError>) -> Option<Close> {
        match e {
            Ok(HubEvent { seq, event, foxglove, .. }) => {
                if seq <= self.event_floor {
                    return None;
                }
                let mut batch = std::mem::take(&mut self.batch);
                batch.clear();
                let by_channel = &self.subs.by_channel;
                let encoded = self.enc.event(&event, &foxglove, |c, t, data| {
                    if let Some(sub) = by_channel[c as usize] {
                        batch.push(protocol::message_data(sub, t, data));
                    }
                });
                self.telemetry.foxglove_encoded.add(encoded);
                self.telemetry.foxglove_sent.add(batch.len() as u64);
                let changed = match &event.event {
                    EventWire::Settings { patch } => params::of_patch(patch),
                    EventWire::Paused => vec![Parameter { name: "/paused".into(), value: Some(true.into()) }],
                    EventWire::Resumed => vec![Parameter { name: "/paused".into(), value: Some(false.into()) }],
                    _ => Vec::new(),
                };
                let followed: Vec<Parameter> = changed.into_iter().filter(|p| self.params.follows(&p.name)).collect();
                if !followed.is_empty() {
                    batch.push(ServerOp::ParameterValues { parameters: followed, id: None }.text());
                }
                self.send_all(batch).await
            }
            Err(broadcast::error::RecvError::Lagged(n)) => {
                // Too far behind the events: the scene is drawn from the
                // states' obstacles, so only `/events` and `/log` miss them.
                self.telemetry.events_dropped.add(n);
                let m = status(WARNING, format!("{n} events were skipped: this connection fell behind"));
                self.out.send(m).await.err().map(|why| stalled(&self.telemetry, why))
            }
            Err(broadcast::error::RecvError::Closed) => Some((CLOSE_NORMAL, "session ended")),
        }
    }

    /// A new state of the session: sent on the subscribed channels when
    /// the client is due one, or the end of the connection if the session
    /// ended, failed or moved.
    async fn state(&mut self, snap: &Snapshot) -> Option<Close> {
        if snap.status == SessionStatus::Ended && self.entry.hub.is_moving() {
            let _ = self.out.send(status(WARNING, MOVED_REASON)).await;
            return Some((CLOSE_MOVED, MOVED_REASON));
        }
        if let SessionStatus::Failed | SessionStatus::Ended = snap.status {
            let failed = snap.status == SessionStatus::Failed;
            let why = if failed {
                format!("the session failed: {}", snap.error.as_deref().unwrap_or("unknown error"))
            } else {
                "the session ended".to_string()
            };
            let _ = self.out.send(status(if failed { ERROR } else { INFO }, why)).await;
            if self.shutting_down.is_cancelled() {
                return Some((CLOSE_GOING_AWAY, "server shutting down"));
            }
            return Some(if failed { (CLOSE_ERROR, "session failed") } else { (CLOSE_NORMAL, "session ended") });
        }
        let p = snap.pacing;
        let tick_rate = p.paced().then_some(p.tick_rate_hz());
        let now = Instant::now();
        let (send, dropped) = self.dec.due(snap.frame.tick, snap.frame.command_seq, tick_rate, now);
        self.telemetry.frames_dropped.add(dropped);
        if !send {
            return None;
        }
        let mut batch = std::mem::take(&mut self.batch);
        batch.clear();
        batch.push(protocol::time(self.enc.log_time(snap.frame.sim_time)));
        if self.subs.any() {
            let by_channel = &self.subs.by_channel;
            let encoded = self.enc.state(&snap.frame, &snap.obstacles, snap.foxglove(), |c, t, data| {
                if let Some(sub) = by_channel[c as usize] {
                    batch.push(protocol::message_data(sub, t, data));
                }
            });
            self.telemetry.foxglove_encoded.add(encoded);
            self.telemetry.foxglove_sent.add(batch.len() as u64 - 1);
        }
        if let Some(m) = self.skips.sent(dropped, now, self.dec.frame_rate_hz) {
            batch.push(m);
        }
        let ended = self.send_all(batch).await;
        if ended.is_none() {
            self.telemetry.frames_sent.inc();
        }
        ended
    }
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

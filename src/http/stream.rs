//! What both WebSockets (ours and Foxglove's) share: a place among the
//! session's clients, a writer that gives up on a client that stops
//! reading, and which states a client is due.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::ws::{CloseFrame, Message, WebSocket};
use futures_util::stream::SplitSink;
use futures_util::SinkExt;

use super::error::ApiError;
use super::App;
use crate::registry::Entry;
use crate::session::Decimation;
use crate::wire::ErrorCode;
use tokio_util::sync::CancellationToken;

/// Close codes (RFC 6455).
pub const CLOSE_NORMAL: u16 = 1000;
pub const CLOSE_GOING_AWAY: u16 = 1001;
/// Bytes a connection may have waiting to be written (twice the message
/// size limit, if that is larger).
pub const MAX_WRITE_BUFFER: usize = 4 << 20;

pub const CLOSE_PROTOCOL: u16 = 1002;
pub const CLOSE_INVALID_DATA: u16 = 1007;
pub const CLOSE_POLICY: u16 = 1008;
pub const CLOSE_TOO_BIG: u16 = 1009;
pub const CLOSE_ERROR: u16 = 1011;
/// Service restart (RFC 6455's registry): the session moved to another
/// node of the cluster, or its node went away; reconnect, to any node.
pub const CLOSE_MOVED: u16 = 1012;
pub const MOVED_REASON: &str = "the session moved to another node; reconnect";

/// Holds one of the session's client places until dropped.
pub struct ClientSlot {
    entry: Entry,
    app: App,
}

impl ClientSlot {
    pub fn take(app: &App, entry: &Entry) -> Result<Self, ApiError> {
        let max = app.limits().max_clients_per_session;
        entry.hub.clients.fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| (n < max).then_some(n + 1)).map_err(
            |_| {
                ApiError::unavailable(
                    ErrorCode::TooManyClients,
                    format!("the session has the most clients allowed ({max})"),
                )
            },
        )?;
        app.telemetry().ws_clients.inc();
        app.telemetry().ws_connections.inc();
        Ok(ClientSlot { entry: entry.clone(), app: app.clone() })
    }
}

impl Drop for ClientSlot {
    fn drop(&mut self) {
        self.entry.hub.clients.fetch_sub(1, Ordering::AcqRel);
        self.app.telemetry().ws_clients.dec();
    }
}

pub struct Writer {
    sink: SplitSink<WebSocket, Message>,
    stall: Duration,
    shutdown: CancellationToken,
}

impl Writer {
    pub fn new(sink: SplitSink<WebSocket, Message>, stall: Duration, shutdown: CancellationToken) -> Self {
        Writer { sink, stall, shutdown }
    }

    /// Sends, or gives up after the stall timeout, and at once when the
    /// server shuts down, so that a client that reads nothing cannot hold
    /// the shutdown.
    pub async fn send(&mut self, m: Message) -> Result<(), &'static str> {
        let shutdown = self.shutdown.clone();
        let stall = self.stall;
        Self::bounded_with(stall, &shutdown, self.sink.send(m)).await
    }

    /// Queues without flushing, or gives up.
    pub async fn feed(&mut self, m: Message) -> Result<(), &'static str> {
        let shutdown = self.shutdown.clone();
        let stall = self.stall;
        Self::bounded_with(stall, &shutdown, self.sink.feed(m)).await
    }

    pub async fn flush(&mut self) -> Result<(), &'static str> {
        let shutdown = self.shutdown.clone();
        let stall = self.stall;
        Self::bounded_with(stall, &shutdown, self.sink.flush()).await
    }

    async fn bounded_with<F: std::future::Future<Output = Result<(), axum::Error>>>(
        stall: Duration,
        shutdown: &CancellationToken,
        write: F,
    ) -> Result<(), &'static str> {
        // The write first: it usually completes at once, and then the
        // token (shared by every connection) is never waited on.
        tokio::select! {
            biased;
            r = tokio::time::timeout(stall, write) => match r {
                Ok(Ok(())) => Ok(()),
                Ok(Err(_)) => Err("gone"),
                Err(_) => Err("stalled"),
            },
            _ = shutdown.cancelled() => Err("shutting down"),
        }
    }

    pub async fn close(&mut self, code: u16, reason: &'static str) {
        let frame = CloseFrame { code, reason: reason.into() };
        let _ = tokio::time::timeout(Duration::from_secs(1), self.sink.send(Message::Close(Some(frame)))).await;
    }
}

/// Which state frames this client is due.
impl Decimator {
    pub fn new(frame_rate_hz: f64) -> Self {
        Decimator { frame_rate_hz, last_tick: None, last_seq: 0, last_sent_at: None, force_from: None }
    }
}

pub struct Decimator {
    pub frame_rate_hz: f64,
    pub last_tick: Option<u64>,
    pub last_seq: u64,
    pub last_sent_at: Option<Instant>,
    pub force_from: Option<u64>,
}

impl Decimator {
    /// Whether to send a frame; and how many due frames were skipped.
    pub fn due(&mut self, tick: u64, command_seq: u64, tick_rate: Option<f64>, now: Instant) -> (bool, u64) {
        if self.last_tick == Some(tick) && self.last_seq == command_seq {
            return (false, 0);
        }
        let forced = self.force_from.is_some_and(|t| tick >= t);
        let (due, dropped) = match (tick_rate, self.last_tick) {
            (_, None) => (true, 0),
            // Paced: every k-th tick, so that frames are evenly spaced in sim time.
            (Some(rate), Some(last)) => Decimation::new(rate, self.frame_rate_hz).due_since(last, tick),
            // Unthrottled or paused: by wall time.
            (None, Some(_)) => {
                let gap = Duration::from_secs_f64(1.0 / self.frame_rate_hz);
                (self.last_sent_at.is_none_or(|t| now.duration_since(t) >= gap) || self.last_seq != command_seq, 0)
            }
        };
        if due || forced {
            self.last_tick = Some(tick);
            self.last_seq = command_seq;
            self.last_sent_at = Some(now);
            if forced {
                self.force_from = None;
            }
            (true, dropped)
        } else {
            (false, 0)
        }
    }
}

/// Why a read failed, as the close code to answer with (RFC 6455): 1009
/// for a message over the size limit, 1007 for text that is not UTF-8,
/// 1002 for other protocol violations; `None` when the client just went.
pub fn close_code_for(e: axum::Error) -> Option<(u16, &'static str)> {
    use tungstenite::error::{CapacityError, Error as E};
    match e.into_inner().downcast_ref::<E>() {
        Some(E::Capacity(CapacityError::MessageTooLong { .. })) => {
            Some((CLOSE_TOO_BIG, "message larger than max_ws_message_bytes"))
        }
        Some(E::Capacity(_)) => Some((CLOSE_TOO_BIG, "message too big")),
        Some(E::Utf8(_)) => Some((CLOSE_INVALID_DATA, "text that is not UTF-8")),
        Some(E::Protocol(_)) => Some((CLOSE_PROTOCOL, "protocol violation")),
        _ => None,
    }
}

pub fn stalled(telemetry: &crate::telemetry::Telemetry, why: &'static str) -> (u16, &'static str) {
    if why == "stalled" {
        telemetry.ws_closed_stalled.inc();
        tracing::info!("closing a websocket client that stopped reading");
    }
    (CLOSE_POLICY, why)
}

/// When a client was last heard from: its reader marks each message, and
/// the writer's ping check asks.
#[derive(Clone)]
pub struct Liveness {
    started: Instant,
    last_heard_ms: Arc<AtomicU64>,
}

impl Liveness {
    pub fn new() -> Self {
        Liveness { started: Instant::now(), last_heard_ms: Arc::default() }
    }

    pub fn heard(&self) {
        self.last_heard_ms.store(self.started.elapsed().as_millis() as u64, Ordering::Relaxed);
    }

    /// Nothing heard for three ping intervals.
    pub fn unresponsive(&self, ping_interval: Duration) -> bool {
        let heard = Duration::from_millis(self.last_heard_ms.load(Ordering::Relaxed));
        self.started.elapsed().saturating_sub(heard) > 3 * ping_interval
    }
}

/// A WebSocket connection's read buffer (tungstenite's default is 128 KiB).
const READ_BUFFER: usize = 8 << 10;

/// The common half of both WebSocket upgrades: refuses a session that no
/// longer runs, takes one of its client places, bounds message and write
/// buffer sizes, and runs `connection` on the socket, holding the place
/// and a shutdown token until it returns.
pub fn accept<F, Fut>(
    state: &App,
    session: &Entry,
    ws: axum::extract::ws::WebSocketUpgrade,
    frame_rate_hz: f64,
    connection: F,
) -> Result<axum::response::Response, ApiError>
where
    F: FnOnce(WebSocket) -> Fut + Send + 'static,
    Fut: std::future::Future<Output = ()> + Send + 'static,
{
    use crate::wire::SessionStatus;
    if matches!(session.hub.snapshot().status, SessionStatus::Failed | SessionStatus::Ended) {
        return Err(ApiError::conflict(ErrorCode::SessionNotRunning, None, "the session is no longer running"));
    }
    // A viewer costs about what stepping its session at its frame rate does.
    let cost = crate::admission::Cost {
        vehicle_steps: session.session.vehicles() as f64 * frame_rate_hz,
        recorded_vehicle_states: 0.0,
    };
    state.admit(crate::admission::Door::Viewer, cost)?;
    let slot = ClientSlot::take(state, session)?;
    let guard = state.tracker().token();
    let max = state.limits().max_ws_message_bytes;
    // What waits to be written is bounded too: a client that sends pings
    // and reads nothing cannot make the server hold its pongs for ever.
    // Clients send small messages: a small read buffer, since tungstenite
    // zeroes all of it before each read and keeps it for the connection.
    let ws = ws
        .max_message_size(max)
        .max_frame_size(max)
        .max_write_buffer_size(MAX_WRITE_BUFFER.max(2 * max))
        .read_buffer_size(READ_BUFFER);
    Ok(ws.on_upgrade(move |socket| async move {
        let _guard = guard;
        let _slot = slot;
        connection(socket).await;
    }))
}

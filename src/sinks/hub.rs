//! The hub: a session's newest state and its recent events, for our
//! WebSocket viewers and the HTTP routes. The session publishes into a
//! `watch` (one value) and a bounded `broadcast` ring; readers take the
//! newest and never block it. A tick's state is published only when some
//! viewer is due it by [`Decimation`], after a command, or when a reader
//! asks for a fresh one ([`Hub::fresh`]): nobody watching costs no
//! captures.

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use axum::body::Bytes;
use axum::extract::ws::Utf8Bytes;
use serde::Serialize;
use tokio::sync::{broadcast, watch};

use crate::channels::live::{SharedEvent, SharedState};
use crate::session::{Decimation, Failure, FailureHook, Moment, Offer, Pacing, Published, Sink, Want};
use crate::telemetry::Telemetry;
use crate::wire::{binary, EventMessage, EventWire, Obstacles, SessionStatus, StateFrame, TimingWire};

/// Events kept for clients that fall behind; one that falls further gets
/// a fresh description instead.
const EVENT_RING: usize = 512;
/// The slices of an unthrottled session or an advance (every 2 ms) are
/// published at twice the fastest viewer's rate, and at least this often
/// while there is one.
const SLICE_FLOOR_HZ: f64 = 10.0;
/// How long a reader waits for the state it asked for: two ticks, and at
/// most this.
const FRESH_WAIT: Duration = Duration::from_millis(250);

/// What the hub holds of a session now.
#[derive(Debug, Clone)]
pub struct Snapshot {
    pub status: SessionStatus,
    pub pacing: Pacing,
    /// The force breakdown is there only while some viewer wants it.
    pub frame: Arc<StateFrame>,
    pub obstacles: Obstacles,
    pub timing: TimingWire,
    pub error: Option<String>,
    /// The frame in every encoding, each made by the first viewer that
    /// needs it and shared by the rest: one allocation per state.
    encodings: Arc<Encodings>,
    /// Where the encodings are counted.
    telemetry: Arc<Telemetry>,
}

/// A state's encodings, empty until a viewer needs one.
#[derive(Debug, Default)]
struct Encodings {
    /// As a WebSocket text message, without and with forces.
    json: [OnceLock<Utf8Bytes>; 2],
    /// As binary frames (`wire::binary`), without and with forces.
    binary: [OnceLock<Bytes>; 2],
    /// On the Foxglove channels, for the live connections.
    foxglove: SharedState,
}

impl Snapshot {
    fn of(p: &Published, telemetry: &Arc<Telemetry>) -> Self {
        Snapshot {
            status: p.status,
            pacing: p.pacing,
            frame: p.frame.clone(),
            obstacles: p.obstacles.clone(),
            timing: p.timing,
            error: None,
            encodings: Arc::default(),
            telemetry: telemetry.clone(),
        }
    }

    /// The frame as a binary state frame, with forces when asked and
    /// captured; encoded once, like [`Snapshot::encoded`].
    pub fn encoded_binary(&self, with_forces: bool) -> Bytes {
        let with_forces = with_forces && self.frame.forces.is_some();
        self.encodings.binary[with_forces as usize]
            .get_or_init(|| {
                self.telemetry.frames_encoded_binary.inc();
                binary::encode_state(&self.frame, with_forces).into()
            })
            .clone()
    }

    /// The frame on the Foxglove channels, shared by the live connections.
    pub fn foxglove(&self) -> &SharedState {
        &self.encodings.foxglove
    }

    /// The frame as a `state` message, with forces when asked and captured.
    pub fn encoded(&self, with_forces: bool) -> Utf8Bytes {
        let f = &self.frame;
        let with_forces = with_forces && f.forces.is_some();
        self.encodings.json[with_forces as usize]
            .get_or_init(|| {
                self.telemetry.frames_encoded_json.inc();
                // Sized for the frame up front: growing the buffer showed in profiles.
                let per_vehicle = if with_forces { 640 } else { 256 };
                let mut buf = Vec::with_capacity(640 + per_vehicle * f.vehicles.len());
                crate::channels::state_message(&mut buf, f, with_forces);
                String::from_utf8(buf).expect("the writer writes UTF-8").into()
            })
            .clone()
    }
}

/// An event as the hub passes it on: as a WebSocket `event` message, and
/// as the session made it (for the Foxglove channels).
#[derive(Debug, Clone)]
pub struct HubEvent {
    /// The session's numbering of its events, from 1 (the failure is `u64::MAX`).
    pub seq: u64,
    pub text: Utf8Bytes,
    pub event: Arc<EventMessage>,
    /// The event on the Foxglove channels, shared by the live connections.
    pub foxglove: Arc<SharedEvent>,
}

impl HubEvent {
    fn of(event: Arc<EventMessage>) -> Self {
        HubEvent { seq: event.seq, text: encode_event(&event), event, foxglove: Arc::default() }
    }
}

/// A session's hub, shared by its sink half (on the session's task), the
/// WebSocket clients and the HTTP routes.
pub struct Hub {
    state: watch::Sender<Arc<Snapshot>>,
    events: broadcast::Sender<HubEvent>,
    /// WebSocket clients attached.
    pub clients: AtomicUsize,
    /// Viewers that want forces in their frames.
    force_watchers: AtomicUsize,
    /// The frame rate of each viewer, by viewer number. A std mutex, held
    /// only to read or change the list, never across an `.await`.
    viewers: Mutex<Vec<(u64, f64)>>,
    viewers_version: AtomicU64,
    next_viewer: AtomicU64,
    /// The session is ending here to go on on another node of the cluster:
    /// its viewers are told to reconnect, not that it ended.
    moving: std::sync::atomic::AtomicBool,
    /// A reader asked for the next tick's state ([`Hub::fresh`]).
    wanted: std::sync::atomic::AtomicBool,
    telemetry: Arc<Telemetry>,
}

impl Hub {
    /// A hub whose first state is `first`.
    pub fn new(first: Published, telemetry: Arc<Telemetry>) -> Arc<Self> {
        let (state, _) = watch::channel(Arc::new(Snapshot::of(&first, &telemetry)));
        let (events, _) = broadcast::channel(EVENT_RING);
        Arc::new(Hub {
            state,
            events,
            clients: AtomicUsize::new(0),
            force_watchers: AtomicUsize::new(0),
            viewers: Mutex::new(Vec::new()),
            viewers_version: AtomicU64::new(0),
            next_viewer: AtomicU64::new(1),
            moving: std::sync::atomic::AtomicBool::new(false),
            wanted: std::sync::atomic::AtomicBool::new(false),
            telemetry,
        })
    }

    /// Marks the session as moving to another node (before it is stopped).
    pub fn moving(&self) {
        self.moving.store(true, Ordering::Release);
    }

    /// Whether the session ended here to go on elsewhere.
    pub fn is_moving(&self) -> bool {
        self.moving.load(Ordering::Acquire)
    }

    /// The half the session feeds.
    pub fn sink(self: &Arc<Self>) -> Box<dyn Sink> {
        Box::new(HubSink {
            hub: self.clone(),
            version: u64::MAX,
            tick_rate: 0.0,
            every: Vec::new(),
            slice_every: None,
            last_slice: None,
            last_seq: 0,
            moment: Moment::Change,
        })
    }

    pub fn snapshot(&self) -> Arc<Snapshot> {
        self.state.borrow().clone()
    }

    /// The newest state, as of the session's tick `now` (its clock): when
    /// what the hub holds is older and the session runs, it asks for the
    /// next tick's state and waits for it (two ticks at most, and at most
    /// [`FRESH_WAIT`]); then the newest there is.
    pub async fn fresh(&self, now: u64) -> Arc<Snapshot> {
        let snap = self.snapshot();
        if snap.frame.tick >= now || snap.status != SessionStatus::Running {
            return snap;
        }
        let mut states = self.state.subscribe();
        states.mark_unchanged();
        self.wanted.store(true, Ordering::Release);
        let wait = (snap.pacing.period() * 2).min(FRESH_WAIT);
        let _ = tokio::time::timeout(wait, states.changed()).await;
        self.snapshot()
    }

    pub fn states(&self) -> watch::Receiver<Arc<Snapshot>> {
        self.state.subscribe()
    }

    pub fn events(&self) -> broadcast::Receiver<HubEvent> {
        self.events.subscribe()
    }

    fn viewers(&self) -> std::sync::MutexGuard<'_, Vec<(u64, f64)>> {
        self.viewers.lock().expect("the viewer list is never poisoned: nothing panics while holding it")
    }

    /// Registers a viewer's frame rate until the returned guard is dropped.
    pub fn viewer(self: &Arc<Self>, frame_rate_hz: f64, forces: bool) -> Viewer {
        let id = self.next_viewer.fetch_add(1, Ordering::Relaxed);
        self.viewers().push((id, frame_rate_hz));
        self.viewers_version.fetch_add(1, Ordering::Release);
        let mut v = Viewer { hub: self.clone(), id, forces: false };
        v.set_forces(forces);
        v
    }
}

/// A viewer's registration: its frame rate, and whether it wants forces.
pub struct Viewer {
    hub: Arc<Hub>,
    id: u64,
    forces: bool,
}

impl Viewer {
    pub fn set_rate(&self, frame_rate_hz: f64) {
        for v in self.hub.viewers().iter_mut().filter(|v| v.0 == self.id) {
            v.1 = frame_rate_hz;
        }
        self.hub.viewers_version.fetch_add(1, Ordering::Release);
    }

    pub fn set_forces(&mut self, on: bool) {
        if on != self.forces {
            if on {
                self.hub.force_watchers.fetch_add(1, Ordering::AcqRel);
            } else {
                self.hub.force_watchers.fetch_sub(1, Ordering::AcqRel);
            }
            self.forces = on;
        }
    }
}

impl Drop for Viewer {
    fn drop(&mut self) {
        self.set_forces(false);
        self.hub.viewers().retain(|v| v.0 != self.id);
        self.hub.viewers_version.fetch_add(1, Ordering::Release);
    }
}

/// The session's half of the hub: decides which ticks some viewer is due.
struct HubSink {
    hub: Arc<Hub>,
    /// The viewer list and tick rate `every`, `floor` and `slice_every`
    /// were computed for.
    version: u64,
    tick_rate: f64,
    /// Each viewer's decimation, without repeats.
    every: Vec<Decimation>,
    /// Wall time between two slices' states: half the fastest viewer's
    /// period, at most half the floor's; none without viewers.
    slice_every: Option<Duration>,
    /// When the last slice's state was taken.
    last_slice: Option<Instant>,
    /// The command sequence of the last state published after a step.
    last_seq: u64,
    /// The moment of the last offer this sink took.
    moment: Moment,
}

impl HubSink {
    /// Recomputes what follows from the viewer list and the tick rate when
    /// either has changed since last time.
    fn refresh(&mut self, tick_rate: f64) {
        let version = self.hub.viewers_version.load(Ordering::Acquire);
        if version == self.version && tick_rate == self.tick_rate {
            return;
        }
        let viewers = self.hub.viewers();
        self.every = viewers.iter().map(|&(_, r)| Decimation::new(tick_rate, r)).collect();
        self.every.sort_unstable_by_key(Decimation::every);
        self.every.dedup();
        let fastest = viewers.iter().map(|&(_, r)| r).fold(SLICE_FLOOR_HZ, f64::max);
        self.slice_every = (!viewers.is_empty()).then(|| Duration::from_secs_f64(0.5 / fastest));
        self.last_slice = None;
        self.version = version;
        self.tick_rate = tick_rate;
    }

    /// Whether some viewer is due this step's state: every `k`-th tick for
    /// each viewer's `k`, the first step after a command whatever the
    /// rates, and the step after a reader asked.
    fn due(&mut self, offer: &Offer) -> bool {
        self.refresh(offer.pacing.tick_rate_hz());
        let t = offer.tick;
        let asked = self.hub.wanted.swap(false, Ordering::AcqRel);
        asked || offer.command_seq != self.last_seq || self.every.iter().any(|d| d.takes(t))
    }

    /// Whether a slice's state is due: slices (an unthrottled session's, or
    /// an advance's) come every 2 ms, or every step of a large world, far
    /// more often than any viewer takes a state, and a large world's
    /// capture costs as much as its step; so at twice the fastest viewer's
    /// rate (or the floor's) in wall time, which every viewer's own
    /// schedule still finds a fresh state at.
    fn slice_due(&mut self, offer: &Offer) -> bool {
        self.refresh(offer.pacing.tick_rate_hz());
        let now = Instant::now();
        let asked = self.hub.wanted.swap(false, Ordering::AcqRel);
        let due = match self.slice_every {
            Some(every) => self.last_slice.is_none_or(|t| now.duration_since(t) >= every),
            None => false,
        };
        if !(asked || due) {
            return false;
        }
        self.last_slice = Some(now);
        true
    }
}

impl Sink for HubSink {
    fn wants(&mut self, offer: &Offer) -> Option<Want> {
        let want = Want { forces: self.hub.force_watchers.load(Ordering::Relaxed) > 0 };
        self.moment = offer.moment;
        match offer.moment {
            Moment::Change => Some(want),
            Moment::Slice => self.slice_due(offer).then_some(want),
            // Unthrottled or advancing: by slices, not once a step.
            Moment::Step if !offer.pacing.paced() => None,
            Moment::Step => self.due(offer).then_some(want),
        }
    }

    fn state(&mut self, state: &Published) {
        // A state published for a change leaves the next step due, so that
        // the tick a command's ack names is published whatever the rates.
        if self.moment == Moment::Step {
            self.last_seq = state.frame.command_seq;
        }
        self.hub.telemetry.hub_states.inc();
        self.hub.state.send_replace(Arc::new(Snapshot::of(state, &self.hub.telemetry)));
    }

    fn wants_events(&self) -> bool {
        self.hub.events.receiver_count() > 0
    }

    fn event(&mut self, event: &Arc<EventMessage>) {
        let _ = self.hub.events.send(HubEvent::of(event.clone()));
    }

    fn on_failure(&self) -> Option<FailureHook> {
        let hub = self.hub.clone();
        Some(Box::new(move |f: &Failure| {
            hub.state.send_modify(|s| {
                let mut failed = (**s).clone();
                failed.status = SessionStatus::Failed;
                failed.error = Some(f.message.clone());
                failed.encodings = Arc::default();
                *s = Arc::new(failed);
            });
            let msg = EventMessage {
                seq: u64::MAX,
                tick: f.tick,
                sim_time: f.sim_time,
                source: "sim",
                event: EventWire::SessionFailed { message: f.message.clone() },
            };
            let _ = hub.events.send(HubEvent::of(Arc::new(msg)));
        }))
    }
}

/// An event as a WebSocket `event` message.
fn encode_event(e: &EventMessage) -> Utf8Bytes {
    #[derive(Serialize)]
    struct View<'a> {
        #[serde(rename = "type")]
        kind: &'static str,
        #[serde(flatten)]
        event: &'a EventMessage,
    }
    serde_json::to_string(&View { kind: "event", event: e }).expect("events serialise").into()
}

//! A session is an actor: one task owns its world, takes commands from a
//! bounded channel between ticks, and publishes its latest state where
//! readers take the newest value. A slow reader never slows the world, and
//! nothing it publishes grows: one snapshot, and a ring of recent events.

use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use axum::extract::ws::Utf8Bytes;
use axum::http::StatusCode;
use serde::Serialize;
use tokio::sync::{broadcast, mpsc, oneshot, watch};
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

use super::config::Limits;
use super::error::ApiError;
use super::telemetry::Telemetry;
use super::wire::{
    AdvanceRequest, AdvanceResult, EventMessage, EventWire, ForcesOut, GainsPatch, LeaderLimitsPatch, LeaderModeWire,
    LeaderOut, MetricsWire, ObstacleWire, SessionPatch, SessionSpec, SessionStatus, StateFrame, TimingWire, V2,
};
use crate::core::metrics::SimEvent;
use crate::core::{ObstacleError, ObstacleId, World};
use crate::recorder::{EventRecord, Record, Recorder, RecordingStatus};

/// How a session is paced. `dt = 1 / rate_hz`; the session ticks
/// `rate_hz * real_time_factor` times per wall second unless unthrottled.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pacing {
    pub rate_hz: f64,
    pub real_time_factor: f64,
    pub unthrottled: bool,
    pub paused: bool,
}

impl Pacing {
    fn period(&self) -> Duration {
        Duration::from_secs_f64(1.0 / (self.rate_hz * self.real_time_factor))
    }
}

/// Checks a rate against the server's limits.
pub fn check_rate(limits: &Limits, field: &str, rate_hz: f64) -> Result<(), ApiError> {
    if !(rate_hz >= limits.min_rate_hz && rate_hz <= limits.max_rate_hz) {
        return Err(ApiError::limit(
            field,
            format!("must be between {} and {} Hz, got {rate_hz}", limits.min_rate_hz, limits.max_rate_hz),
        ));
    }
    Ok(())
}

/// Checks a real-time factor against the server's limits.
pub fn check_real_time_factor(limits: &Limits, field: &str, rtf: f64) -> Result<(), ApiError> {
    if !(rtf > 0.0 && rtf <= limits.max_real_time_factor) {
        return Err(ApiError::limit(
            field,
            format!("must be above 0 and at most {}, got {rtf}", limits.max_real_time_factor),
        ));
    }
    Ok(())
}

/// What a session publishes after every tick and every command.
#[derive(Debug, Clone)]
pub struct Snapshot {
    pub status: SessionStatus,
    pub pacing: Pacing,
    pub frame: StateFrame,
    /// The force breakdown, captured only while some client wants it.
    pub forces: Option<Arc<Vec<ForcesOut>>>,
    pub obstacles: usize,
    pub timing: TimingWire,
    pub error: Option<String>,
    /// The frame as a WebSocket text message, encoded by the first client
    /// that needs it and shared by the rest.
    encoded: Arc<[OnceLock<Utf8Bytes>; 2]>,
}

#[derive(Serialize)]
struct StateView<'a> {
    #[serde(rename = "type")]
    kind: &'static str,
    #[serde(flatten)]
    frame: &'a StateFrame,
    #[serde(skip_serializing_if = "Option::is_none")]
    forces: Option<&'a [ForcesOut]>,
}

impl Snapshot {
    /// The frame as a `state` message, with forces when asked and captured.
    pub fn encoded(&self, with_forces: bool) -> Utf8Bytes {
        let forces = if with_forces { self.forces.as_deref().map(Vec::as_slice) } else { None };
        let slot = &self.encoded[forces.is_some() as usize];
        slot.get_or_init(|| {
            let view = StateView { kind: "state", frame: &self.frame, forces };
            // Sized for the frame up front: growing the buffer showed in profiles.
            let per_vehicle = if forces.is_some() { 640 } else { 256 };
            let mut buf = Vec::with_capacity(640 + per_vehicle * self.frame.vehicles.len());
            serde_json::to_writer(&mut buf, &view).expect("state frames serialise");
            String::from_utf8(buf).expect("serde_json writes UTF-8").into()
        })
        .clone()
    }
}

/// What the HTTP and WebSocket edges ask of a session.
#[derive(Debug)]
pub enum Command {
    SetLeader(LeaderModeWire),
    AddObstacle(ObstacleWire),
    ReplaceObstacle(u64, ObstacleWire),
    MoveObstacle(u64, V2),
    RemoveObstacle(u64),
    Patch(SessionPatch),
    Advance(AdvanceRequest),
    /// The state now, with forces when asked.
    State { forces: bool },
    Obstacles,
    Leader,
    /// Current settings, obstacles and leader, for a WebSocket description.
    Describe,
    /// Panic inside the session task (fault injection, for tests).
    Fault,
    /// End the session (sent when its cancellation token fires).
    Stop,
}

impl Command {
    /// Whether the command changes the session (and so needs a running or
    /// paused session and counts as a command).
    pub fn mutates(&self) -> bool {
        !matches!(self, Command::State { .. } | Command::Obstacles | Command::Leader | Command::Describe | Command::Stop)
    }
}

/// The answers to commands.
#[derive(Debug)]
pub enum Reply {
    /// Takes effect at `tick`; `result` for commands that have one.
    Applied { tick: u64, command_seq: u64, result: Option<serde_json::Value> },
    Advanced(AdvanceResult),
    State(Box<StateFrame>),
    Obstacles(Vec<ObstacleWire>),
    Leader(LeaderOut),
    Described(Box<Described>),
}

#[derive(Debug)]
pub struct Described {
    pub gains: GainsPatch,
    pub leader_limits: LeaderLimitsPatch,
    pub obstacles: Vec<ObstacleWire>,
    pub leader: LeaderOut,
    pub event_seq: u64,
}

pub struct Request {
    pub command: Command,
    /// `http` or `ws`, for the event log.
    pub source: &'static str,
    pub reply: oneshot::Sender<Result<Reply, ApiError>>,
}

/// What every holder of a session shares. The session task owns the world;
/// this holds only what readers need without asking it.
pub struct SessionShared {
    pub id: u64,
    pub name: Mutex<Option<String>>,
    pub preset: Option<String>,
    pub created_at_ms: u64,
    /// The complete spec the session was created from.
    pub spec: SessionSpec,
    pub vehicles: usize,
    pub commands: mpsc::Sender<Request>,
    pub state: watch::Sender<Arc<Snapshot>>,
    /// Encoded events with their sequence numbers.
    pub events: broadcast::Sender<(u64, Utf8Bytes)>,
    pub clients: AtomicUsize,
    /// WebSocket clients that want forces in their frames.
    pub force_watchers: AtomicUsize,
    /// The frame rate of each WebSocket client, by client number: the
    /// session publishes a tick's state only when some client is due it.
    viewers: Mutex<Vec<(u64, f64)>>,
    viewers_version: AtomicU64,
    next_viewer: AtomicU64,
    /// How the recording is doing; `None` when the session is not recorded.
    pub recording: Option<Arc<Mutex<RecordingStatus>>>,
    /// The latest tick and sim time (f64 bits), updated every tick.
    tick: AtomicU64,
    sim_time_bits: AtomicU64,
    pub cancel: CancellationToken,
    /// Set once the token fires; the session checks it between steps, so
    /// that a tick costs no lock on the token.
    stopping: AtomicBool,
}

impl SessionShared {
    pub fn snapshot(&self) -> Arc<Snapshot> {
        self.state.borrow().clone()
    }

    /// The latest tick and its sim time, fresher than the snapshot.
    pub fn clock(&self) -> (u64, f64) {
        (self.tick.load(Ordering::Acquire), f64::from_bits(self.sim_time_bits.load(Ordering::Acquire)))
    }

    /// Registers a WebSocket client's frame rate; returns its number.
    pub fn add_viewer(&self, frame_rate_hz: f64) -> u64 {
        let id = self.next_viewer.fetch_add(1, Ordering::Relaxed);
        self.viewers.lock().expect("viewers lock").push((id, frame_rate_hz));
        self.viewers_version.fetch_add(1, Ordering::Release);
        id
    }

    pub fn set_viewer_rate(&self, id: u64, frame_rate_hz: f64) {
        for v in self.viewers.lock().expect("viewers lock").iter_mut().filter(|v| v.0 == id) {
            v.1 = frame_rate_hz;
        }
        self.viewers_version.fetch_add(1, Ordering::Release);
    }

    pub fn remove_viewer(&self, id: u64) {
        self.viewers.lock().expect("viewers lock").retain(|v| v.0 != id);
        self.viewers_version.fetch_add(1, Ordering::Release);
    }

    /// Sends a command and waits for its answer.
    pub async fn request(&self, command: Command, source: &'static str) -> Result<Reply, ApiError> {
        let (reply, rx) = oneshot::channel();
        let gone = || {
            let snap = self.snapshot();
            let why = snap.error.clone().map_or_else(|| "the session has ended".to_string(), |e| format!("the session failed: {e}"));
            ApiError::conflict("session_not_running", None, why)
        };
        match self.commands.try_send(Request { command, source, reply }) {
            Ok(()) => {}
            Err(mpsc::error::TrySendError::Full(_)) => {
                return Err(ApiError::unavailable("session_busy", "the session's command queue is full; retry shortly"))
            }
            Err(mpsc::error::TrySendError::Closed(_)) => return Err(gone()),
        }
        rx.await.map_err(|_| gone())?
    }
}

/// Commands waiting for a session beyond this are refused with `session_busy`.
const COMMAND_QUEUE: usize = 256;
/// Events kept for clients that fall behind; one that falls further gets
/// a fresh description instead.
const EVENT_RING: usize = 512;
/// A session this far behind its schedule gives up the missed deadlines.
const MAX_BEHIND: Duration = Duration::from_secs(1);
/// Unthrottled and advancing sessions step in slices of about this much
/// wall time, then yield so that other sessions keep their rates.
const SLICE: Duration = Duration::from_millis(2);

fn now_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64)
}

/// Everything needed to start a session.
pub struct NewSession {
    pub id: u64,
    pub name: Option<String>,
    pub preset: Option<String>,
    pub spec: SessionSpec,
    pub world: World,
    pub pacing: Pacing,
    /// The session's recording, when it is recorded.
    pub recorder: Option<Recorder>,
}

/// Starts the session's task and returns its shared half. The task ends
/// when `cancel` fires or when every command sender is gone.
pub fn spawn(
    new: NewSession,
    limits: Limits,
    late_threshold: Duration,
    telemetry: Arc<Telemetry>,
    cancel: CancellationToken,
    tracker: &tokio_util::task::TaskTracker,
) -> Arc<SessionShared> {
    let NewSession { id, name, preset, spec, world, pacing, recorder } = new;
    let (tx, rx) = mpsc::channel(COMMAND_QUEUE);
    let (events, _) = broadcast::channel(EVENT_RING);
    let first = Snapshot {
        status: if pacing.paused { SessionStatus::Paused } else { SessionStatus::Running },
        pacing,
        frame: StateFrame::capture(id, &world, 0, pacing.paused, false),
        forces: None,
        obstacles: world.obstacles().len(),
        timing: TimingWire::default(),
        error: None,
        encoded: Arc::default(),
    };
    let (state, _) = watch::channel(Arc::new(first));
    let shared = Arc::new(SessionShared {
        id,
        name: Mutex::new(name),
        preset,
        created_at_ms: now_ms(),
        spec,
        vehicles: world.len(),
        commands: tx,
        state,
        events,
        clients: AtomicUsize::new(0),
        force_watchers: AtomicUsize::new(0),
        viewers: Mutex::new(Vec::new()),
        viewers_version: AtomicU64::new(0),
        next_viewer: AtomicU64::new(1),
        tick: AtomicU64::new(0),
        sim_time_bits: AtomicU64::new(0),
        recording: recorder.as_ref().map(|r| r.status.clone()),
        cancel: cancel.clone(),
        stopping: AtomicBool::new(false),
    });
    // Turns the token into a flag and a wake-up for the session; ends with
    // the session if that ends first.
    {
        let shared = shared.clone();
        let tx = shared.commands.clone();
        tokio::spawn(async move {
            tokio::select! {
                _ = cancel.cancelled() => {
                    shared.stopping.store(true, Ordering::Release);
                    let (reply, _) = oneshot::channel();
                    let _ = tx.send(Request { command: Command::Stop, source: "sim", reply }).await;
                }
                _ = tx.closed() => {}
            }
        });
    }
    let actor = Actor {
        shared: shared.clone(),
        world,
        pacing,
        limits,
        late_threshold,
        telemetry: telemetry.clone(),
        command_seq: 0,
        event_seq: 0,
        timing: TimingWire::default(),
        step_nanos: 0,
        steps_timed: 0,
        deadline: Instant::now(),
        demand: Demand { version: u64::MAX, ..Demand::default() },
        recorder,
        tracker: tracker.clone(),
    };
    let task = tokio::spawn(actor.run(rx));
    let supervised = shared.clone();
    tracker.spawn(async move {
        if let Err(e) = task.await {
            let message = if e.is_panic() {
                let p = e.into_panic();
                p.downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| p.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "the session task panicked".into())
            } else {
                "the session task was cancelled".into()
            };
            tracing::error!(session = supervised.id, error = %message, "session failed");
            telemetry.sessions_failed.inc();
            supervised.state.send_modify(|s| {
                let mut failed = (**s).clone();
                failed.status = SessionStatus::Failed;
                failed.error = Some(message.clone());
                failed.encoded = Arc::default();
                *s = Arc::new(failed);
            });
            let snap = supervised.snapshot();
            let msg = EventMessage {
                seq: u64::MAX,
                tick: snap.frame.tick,
                sim_time: snap.frame.sim_time,
                source: "sim",
                event: EventWire::SessionFailed { message },
            };
            let _ = supervised.events.send((msg.seq, encode_event(&msg)));
        }
    });
    shared
}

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

struct Actor {
    shared: Arc<SessionShared>,
    world: World,
    pacing: Pacing,
    limits: Limits,
    late_threshold: Duration,
    telemetry: Arc<Telemetry>,
    command_seq: u64,
    event_seq: u64,
    timing: TimingWire,
    step_nanos: u128,
    steps_timed: u64,
    /// When the next tick is due.
    deadline: Instant,
    demand: Demand,
    recorder: Option<Recorder>,
    /// Where finished recordings are joined, off the runtime, so that
    /// shutdown waits for their files.
    tracker: tokio_util::task::TaskTracker,
}

/// Which ticks some WebSocket client is due: every `k`-th for each client's
/// `k`, and at least ten a second for everyone else.
#[derive(Default)]
struct Demand {
    version: u64,
    tick_rate: f64,
    every: Vec<u64>,
    floor: u64,
    last_published: u64,
    /// A command was applied: publish the next tick whatever the clients' rates.
    force: bool,
}

impl Actor {
    async fn run(mut self, mut rx: mpsc::Receiver<Request>) {
        self.deadline = Instant::now() + self.pacing.period();
        // One timer for the session's life: a tick costs a reset, not a
        // registration.
        let sleep = tokio::time::sleep_until(self.deadline);
        tokio::pin!(sleep);
        let reason = loop {
            if self.stopping() {
                break "stopped";
            }
            if self.pacing.paused {
                match rx.recv().await {
                    Some(r) if matches!(r.command, Command::Stop) => break "stopped",
                    Some(r) => self.handle(r).await,
                    None => break "dropped",
                }
            } else if self.pacing.unthrottled {
                // Step for a slice, then take every waiting command, then
                // let the other tasks run.
                let start = std::time::Instant::now();
                while start.elapsed() < SLICE {
                    self.step_once();
                }
                self.publish();
                while let Ok(r) = rx.try_recv() {
                    self.handle(r).await;
                }
                tokio::task::yield_now().await;
            } else {
                if sleep.deadline() != self.deadline {
                    sleep.as_mut().reset(self.deadline);
                }
                tokio::select! {
                    biased;
                    r = rx.recv() => match r {
                        Some(r) if matches!(r.command, Command::Stop) => break "stopped",
                        Some(r) => self.handle(r).await,
                        None => break "dropped",
                    },
                    _ = &mut sleep => self.tick(),
                }
            }
        };
        self.end(reason);
    }

    fn stopping(&self) -> bool {
        self.shared.stopping.load(Ordering::Acquire)
    }

    /// One paced tick: account for lateness, step, publish.
    fn tick(&mut self) {
        let now = Instant::now();
        let late = now.saturating_duration_since(self.deadline);
        self.telemetry.tick_lateness.observe(late.as_secs_f64());
        let late_ms = late.as_secs_f64() * 1e3;
        if late_ms > self.timing.lateness_max_ms {
            self.timing.lateness_max_ms = late_ms;
        }
        if late > self.late_threshold {
            self.timing.late_ticks += 1;
            self.telemetry.late_ticks.inc();
        }
        let period = self.pacing.period();
        if late > MAX_BEHIND {
            // Give up the missed deadlines rather than race to catch up.
            let missed = (late.as_secs_f64() / period.as_secs_f64()) as u64;
            self.timing.skipped_ticks += missed;
            self.telemetry.skipped_ticks.add(missed);
            self.deadline = now;
        }
        self.step_once();
        if self.due() {
            self.publish();
        }
        self.deadline += period;
    }

    /// Whether anyone needs the state of this tick.
    fn due(&mut self) -> bool {
        let version = self.shared.viewers_version.load(Ordering::Acquire);
        let tick_rate = self.pacing.rate_hz * self.pacing.real_time_factor;
        let d = &mut self.demand;
        if version != d.version || tick_rate != d.tick_rate {
            let viewers = self.shared.viewers.lock().expect("viewers lock");
            d.every = viewers.iter().map(|&(_, r)| ((tick_rate / r).round() as u64).max(1)).collect();
            d.every.sort_unstable();
            d.every.dedup();
            d.floor = ((tick_rate / 10.0).round() as u64).max(1);
            d.version = version;
            d.tick_rate = tick_rate;
        }
        let t = self.world.tick();
        let due = d.force || t.saturating_sub(d.last_published) >= d.floor || d.every.iter().any(|&k| t.is_multiple_of(k));
        if due {
            d.force = false;
        }
        due
    }

    fn step_once(&mut self) {
        let t = std::time::Instant::now();
        self.world.step();
        let e = t.elapsed();
        self.telemetry.step_time.observe(e.as_secs_f64());
        self.telemetry.ticks.inc();
        self.shared.tick.store(self.world.tick(), Ordering::Release);
        self.shared.sim_time_bits.store(self.world.time().to_bits(), Ordering::Release);
        self.step_nanos += e.as_nanos();
        self.steps_timed += 1;
        if !self.world.events().is_empty() {
            self.sim_events();
        }
        if let Some(rec) = &mut self.recorder {
            if rec.is_active() && self.world.tick().is_multiple_of(rec.every) {
                rec.send(Record::Tick(Box::new(crate::recorder::tick_record(&self.world))));
            }
        }
    }

    fn sim_events(&mut self) {
        if self.shared.events.receiver_count() == 0 && !self.recording() {
            return;
        }
        let events: Vec<EventWire> = self
            .world
            .events()
            .iter()
            .map(|e| match e {
                SimEvent::Contact(c) => EventWire::contact(&c.kind),
                SimEvent::VehicleFaulted { vehicle, reason, .. } => {
                    EventWire::VehicleFaulted { vehicle: *vehicle, reason: reason.name() }
                }
                SimEvent::LeaderArrived { at, .. } => EventWire::LeaderArrived { at: (*at).into() },
                SimEvent::TeleopTimedOut { .. } => EventWire::TeleopTimedOut,
            })
            .collect();
        for e in events {
            self.emit("sim", e);
        }
    }

    fn recording(&self) -> bool {
        self.recorder.as_ref().is_some_and(Recorder::is_active)
    }

    fn emit(&mut self, source: &'static str, event: EventWire) {
        self.event_seq += 1;
        let watched = self.shared.events.receiver_count() > 0;
        if !watched && !self.recording() {
            return;
        }
        let tick = if matches!(event, EventWire::Contact { .. } | EventWire::VehicleFaulted { .. } | EventWire::LeaderArrived { .. } | EventWire::TeleopTimedOut) {
            self.world.tick()
        } else {
            self.world.tick() + 1
        };
        let obstacles_changed = matches!(
            event,
            EventWire::ObstacleAdded { .. } | EventWire::ObstacleReplaced { .. } | EventWire::ObstacleMoved { .. } | EventWire::ObstacleRemoved { .. }
        );
        let msg = EventMessage { seq: self.event_seq, tick, sim_time: self.world.time(), source, event };
        if let Some(rec) = self.recorder.as_mut().filter(|r| r.is_active()) {
            let json = serde_json::to_value(&msg.event).expect("events serialise");
            let level = match msg.event {
                EventWire::SessionFailed { .. } | EventWire::VehicleFaulted { .. } => crate::recorder::foxglove::ERROR,
                EventWire::Contact { .. } | EventWire::TeleopTimedOut => crate::recorder::foxglove::WARNING,
                _ => crate::recorder::foxglove::INFO,
            };
            let text = format!("tick {} ({}): {}", tick, source, json);
            rec.send(Record::Event(Box::new(EventRecord { tick, sim_time: msg.sim_time, source, event: json, text, level })));
            if obstacles_changed {
                let list = super::wire::obstacle_list(self.world.obstacles());
                rec.send(Record::Obstacles(list));
            }
        }
        if watched {
            let _ = self.shared.events.send((msg.seq, encode_event(&msg)));
        }
    }

    fn status(&self) -> SessionStatus {
        if self.pacing.paused {
            SessionStatus::Paused
        } else {
            SessionStatus::Running
        }
    }

    fn publish(&mut self) {
        self.publish_as(self.status());
    }

    fn publish_as(&mut self, status: SessionStatus) {
        if self.steps_timed > 0 {
            self.timing.step_time_mean_us = self.step_nanos as f64 / self.steps_timed as f64 / 1e3;
        }
        let forces = (self.shared.force_watchers.load(Ordering::Relaxed) > 0)
            .then(|| Arc::new(self.world.forces().iter().map(ForcesOut::from).collect()));
        let snap = Snapshot {
            status,
            pacing: self.pacing,
            frame: StateFrame::capture(self.shared.id, &self.world, self.command_seq, self.pacing.paused, false),
            forces,
            obstacles: self.world.obstacles().len(),
            timing: self.timing,
            error: None,
            encoded: Arc::default(),
        };
        self.shared.state.send_replace(Arc::new(snap));
        self.demand.last_published = self.world.tick();
    }

    fn end(&mut self, reason: &str) {
        self.publish_as(SessionStatus::Ended);
        self.emit("sim", EventWire::SessionEnded { reason: reason.into() });
        if let Some(r) = self.recorder.take() {
            self.tracker.spawn_blocking(r.finish());
        }
        self.telemetry.sessions_ended.inc();
        tracing::info!(session = self.shared.id, tick = self.world.tick(), sim_time = self.world.time(), reason, "session ended");
    }

    fn applied(&mut self, result: Option<serde_json::Value>) -> Reply {
        self.command_seq += 1;
        self.demand.force = true;
        Reply::Applied { tick: self.world.tick() + 1, command_seq: self.command_seq, result }
    }

    async fn handle(&mut self, r: Request) {
        let Request { command, source, reply } = r;
        if command.mutates() {
            match source {
                "ws" => self.telemetry.commands_ws.inc(),
                _ => self.telemetry.commands_http.inc(),
            }
        }
        let out = self.apply(command, source).await;
        if let Err(e) = &out {
            self.telemetry.command_errors.inc();
            tracing::info!(session = self.shared.id, source, error = %e.describe(), "command rejected");
        }
        let _ = reply.send(out);
    }

    async fn apply(&mut self, command: Command, source: &'static str) -> Result<Reply, ApiError> {
        let reply = match command {
            Command::SetLeader(mode) => {
                if mode.waypoint_count() > self.limits.max_waypoints {
                    return Err(ApiError::limit(
                        "leader.waypoints",
                        format!("at most {} waypoints, got {}", self.limits.max_waypoints, mode.waypoint_count()),
                    ));
                }
                self.world
                    .set_leader_mode(mode.to_core())
                    .map_err(|e| ApiError::invalid(format!("leader.{}", e.field), e.message))?;
                let r = self.applied(None);
                self.emit(source, EventWire::LeaderMode { mode });
                r
            }
            Command::AddObstacle(o) => {
                self.check_obstacle("obstacle", &o)?;
                if self.world.obstacles().len() >= self.limits.max_obstacles {
                    return Err(ApiError::limit(
                        "obstacle",
                        format!("the session already has the most obstacles allowed ({})", self.limits.max_obstacles),
                    ));
                }
                let id = o.id().map_or_else(|| self.world.obstacles().next_free_id(), ObstacleId);
                self.world.add_obstacle(id, o.to_shape()).map_err(|e| obstacle_error("obstacle", e))?;
                let obstacle = ObstacleWire::from_shape(id, self.world.obstacles().get(id).expect("just added"));
                let r = self.applied(Some(serde_json::to_value(&obstacle).expect("obstacles serialise")));
                self.emit(source, EventWire::ObstacleAdded { obstacle });
                r
            }
            Command::ReplaceObstacle(id, o) => {
                self.check_obstacle("obstacle", &o)?;
                if let Some(given) = o.id() {
                    if given != id {
                        return Err(ApiError::invalid("obstacle.id", format!("{given} does not match the obstacle being replaced ({id})")));
                    }
                }
                let id = ObstacleId(id);
                self.world.replace_obstacle(id, o.to_shape()).map_err(|e| obstacle_error("obstacle", e))?;
                let obstacle = ObstacleWire::from_shape(id, self.world.obstacles().get(id).expect("just replaced"));
                let r = self.applied(Some(serde_json::to_value(&obstacle).expect("obstacles serialise")));
                self.emit(source, EventWire::ObstacleReplaced { obstacle });
                r
            }
            Command::MoveObstacle(id, by) => {
                let id = ObstacleId(id);
                self.world.translate_obstacle(id, by.into()).map_err(|e| obstacle_error("by", e))?;
                let obstacle = ObstacleWire::from_shape(id, self.world.obstacles().get(id).expect("just moved"));
                let r = self.applied(Some(serde_json::to_value(&obstacle).expect("obstacles serialise")));
                self.emit(source, EventWire::ObstacleMoved { obstacle });
                r
            }
            Command::RemoveObstacle(id) => {
                self.world.remove_obstacle(ObstacleId(id)).map_err(|e| obstacle_error("id", e))?;
                let r = self.applied(None);
                self.emit(source, EventWire::ObstacleRemoved { id });
                r
            }
            Command::Patch(patch) => self.patch(patch, source)?,
            Command::Advance(req) => return self.advance(req, source).await,
            Command::State { forces } => Reply::State(Box::new(StateFrame::capture(
                self.shared.id,
                &self.world,
                self.command_seq,
                self.pacing.paused,
                forces,
            ))),
            Command::Obstacles => Reply::Obstacles(
                super::wire::obstacle_list(self.world.obstacles()),
            ),
            Command::Leader => Reply::Leader((&self.world.leader()).into()),
            Command::Describe => Reply::Described(Box::new(Described {
                gains: GainsPatch::full(&self.world.params().gains),
                leader_limits: LeaderLimitsPatch::full(&self.world.params().leader),
                obstacles: super::wire::obstacle_list(self.world.obstacles()),
                leader: (&self.world.leader()).into(),
                event_seq: self.event_seq,
            })),
            Command::Fault => panic!("fault injected into session {}", self.shared.id),
            // Stop is taken by the loop; one that arrives mid-advance ends it there.
            Command::Stop => return Err(ApiError::unavailable("shutting_down", "the session is ending")),
        };
        Ok(reply)
    }

    fn check_obstacle(&self, field: &str, o: &ObstacleWire) -> Result<(), ApiError> {
        if o.vertex_count() > self.limits.max_vertices {
            return Err(ApiError::limit(
                format!("{field}.vertices"),
                format!("at most {} vertices, got {}", self.limits.max_vertices, o.vertex_count()),
            ));
        }
        Ok(())
    }

    /// Validates every part of a patch, then applies them all.
    fn patch(&mut self, p: SessionPatch, source: &'static str) -> Result<Reply, ApiError> {
        let mut pacing = self.pacing;
        if let Some(r) = p.rate_hz {
            check_rate(&self.limits, "rate_hz", r)?;
            pacing.rate_hz = r;
        }
        if let Some(f) = p.real_time_factor {
            check_real_time_factor(&self.limits, "real_time_factor", f)?;
            pacing.real_time_factor = f;
        }
        pacing.unthrottled = p.unthrottled.unwrap_or(pacing.unthrottled);
        pacing.paused = p.paused.unwrap_or(pacing.paused);
        let name = match &p.name {
            Some(n) => Some(check_name(n)?),
            None => None,
        };
        let gains = p.gains.map(|g| g.apply(self.world.params().gains));
        if let Some(g) = &gains {
            g.validate().map_err(|e| ApiError::invalid(e.field, e.message))?;
        }
        let limits = p.leader_limits.map(|l| l.apply(self.world.params().leader));
        if let Some(l) = &limits {
            l.validate().map_err(|e| ApiError::invalid(e.field, e.message))?;
        }
        // Everything is valid; nothing below can fail.
        if let Some(g) = gains {
            self.world.set_gains(g).expect("validated");
        }
        if let Some(l) = limits {
            self.world.set_leader_limits(l).expect("validated");
        }
        if pacing.rate_hz != self.pacing.rate_hz {
            self.world.set_dt(1.0 / pacing.rate_hz).expect("rate within limits gives a valid dt");
        }
        if let Some(n) = name {
            *self.shared.name.lock().expect("name lock") = Some(n);
        }
        let was_paused = self.pacing.paused;
        if pacing != self.pacing {
            self.pacing = pacing;
            self.deadline = Instant::now() + pacing.period();
        }
        let r = self.applied(None);
        self.emit(source, EventWire::Settings { patch: p });
        match (was_paused, self.pacing.paused) {
            (false, true) => self.emit(source, EventWire::Paused),
            (true, false) => self.emit(source, EventWire::Resumed),
            _ => {}
        }
        self.publish();
        Ok(r)
    }

    async fn advance(&mut self, req: AdvanceRequest, source: &'static str) -> Result<Reply, ApiError> {
        if !self.pacing.paused {
            return Err(ApiError::conflict("not_paused", None, "pause the session first (PATCH {\"paused\": true})"));
        }
        let max = self.limits.max_advance_steps;
        let steps = match (req.steps, req.until) {
            (Some(_), Some(_)) | (None, None) => {
                return Err(ApiError::invalid("steps", "give exactly one of steps or until"));
            }
            (Some(n), None) => {
                if n == 0 || n > max {
                    return Err(ApiError::limit("steps", format!("must be between 1 and {max}, got {n}")));
                }
                n
            }
            (None, Some(t)) => {
                let now = self.world.time();
                if !t.is_finite() || t <= now {
                    return Err(ApiError::invalid("until", format!("must be after the current sim time {now}, got {t}")));
                }
                let n = ((t - now) / self.world.params().dt - 1e-9).ceil();
                if n > max as f64 {
                    return Err(ApiError::limit("until", format!("{t} is {n} steps away; at most {max} per request")));
                }
                n.max(1.0) as u64
            }
        };
        let mut done = 0;
        while done < steps {
            let start = std::time::Instant::now();
            while done < steps && start.elapsed() < SLICE {
                self.step_once();
                done += 1;
            }
            self.publish();
            if self.stopping() {
                break;
            }
            tokio::task::yield_now().await;
        }
        self.command_seq += 1;
        self.emit(source, EventWire::Advanced { steps: done });
        self.publish();
        Ok(Reply::Advanced(AdvanceResult {
            steps: done,
            tick: self.world.tick(),
            sim_time: self.world.time(),
            metrics: MetricsWire::from(self.world.metrics()),
        }))
    }
}

/// Names are for people: short and printable.
pub fn check_name(n: &str) -> Result<String, ApiError> {
    if n.chars().count() > 200 || n.chars().any(char::is_control) {
        return Err(ApiError::invalid("name", "at most 200 characters, none of them control characters"));
    }
    Ok(n.to_string())
}

fn obstacle_error(field: &str, e: ObstacleError) -> ApiError {
    match e {
        ObstacleError::Invalid { field: f, message } => ApiError::invalid(format!("{field}.{f}"), message),
        ObstacleError::DuplicateId(id) => {
            ApiError::conflict("obstacle_exists", Some(format!("{field}.id")), format!("obstacle {id} already exists"))
        }
        ObstacleError::UnknownId(id) => ApiError::new(
            StatusCode::NOT_FOUND,
            "obstacle_not_found",
            Some("obstacle_id".into()),
            format!("no obstacle with id {id}"),
        ),
    }
}

//! The sessions of one server: creating them from a spec (checked against
//! the limits, then by the core), attaching their sinks, finding and ending
//! them; it holds the recordings folder's upkeep for the server
//! ([`RecordingsFolder`]). This is where sinks are attached: a new
//! consumer of states is one more line in [`Registry::create_session`].

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;

use formation_core::{presets, World};

use crate::admission::{Admission, Door, Refusal};
use crate::config::{check_name, Config, Limits};
use crate::session::{self, NewSession, Pacing, Published, SessionError, SessionHandle, Sink};
use crate::sinks::hub::Hub;
use crate::sinks::recorder::{RecorderPool, RecordingsFolder, StartInfo};
use crate::telemetry::{RecorderStats, SessionCounts, Telemetry};
use crate::wire::{self, RecordingStatus, SessionSpec, SessionStatus, StateFrame, TimingWire};

mod door;

/// Why the registry refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RegistryError {
    #[error(transparent)]
    Session(#[from] SessionError),
    #[error("no session with id {0}")]
    NotFound(u64),
    #[error("the server holds the most sessions allowed ({0}); delete one first")]
    Full(usize),
    #[error("the server is shutting down")]
    ShuttingDown,
    /// The cluster could not do its part (NATS away, no node with room).
    #[error("{0}")]
    Cluster(String),
    /// Over the budget of all sessions together.
    #[error("{what}: {message}")]
    OverBudget { what: &'static str, message: String },
    /// No headroom for it without slowing what runs.
    #[error("{}", .0.message)]
    OverCapacity(Refusal),
}

/// One session as the server holds it: the handle to its actor and the
/// parts of its sinks that readers use.
#[derive(Clone)]
pub struct Entry {
    pub session: SessionHandle,
    pub hub: Arc<Hub>,
    /// How the recording is doing; `None` when the session is not recorded.
    pub recording: Option<Arc<Mutex<RecordingStatus>>>,
    /// What a stream of the session's Foxglove channels starts from (its
    /// recording's and the live Foxglove WebSocket's).
    pub start: Arc<StartInfo>,
    /// The node that runs it, in a cluster.
    pub node: Option<Arc<str>>,
}

/// The demo's spec: the Fig. 10 passage with its leader path looping, at
/// ten times real time.
pub fn demo_spec() -> SessionSpec {
    let mut spec = wire::spec_to_wire(&presets::fig10_passage_looping());
    spec.name = Some("demo: paper Fig. 10 passage, looping".into());
    spec.real_time_factor = Some(10.0);
    spec
}

/// A session checked and built, not started yet ([`Registry::prepare`]).
pub struct Prepared {
    world: World,
    full: SessionSpec,
    pacing: Pacing,
    name: Option<String>,
    preset: Option<String>,
    rate_hz: f64,
    real_time_factor: f64,
    command_seq: u64,
    /// Where a fork came from.
    origin: Option<wire::ForkOrigin>,
}

impl Prepared {
    /// A session rebuilt elsewhere (a cluster's restore): its world at the
    /// tick it had reached, its complete spec, its pacing and name then,
    /// and the commands it had taken.
    pub fn restored(
        world: World,
        full: SessionSpec,
        pacing: Pacing,
        name: Option<String>,
        command_seq: u64,
    ) -> Prepared {
        let preset = full.preset.clone();
        Prepared {
            world,
            full,
            rate_hz: pacing.rate_hz,
            real_time_factor: pacing.real_time_factor,
            pacing,
            name,
            preset,
            command_seq,
            origin: None,
        }
    }

    /// A fork of a session: `world` is the parent's at `origin.tick`, and
    /// `full` the parent's spec with the fork's name and recording.
    pub fn forked(world: World, full: SessionSpec, pacing: Pacing, origin: wire::ForkOrigin) -> Prepared {
        let name = full.name.clone();
        Prepared { origin: Some(origin), ..Prepared::restored(world, full, pacing, name, 0) }
    }

    /// The same, a fork of `origin` (`None`: not a fork).
    pub fn with_origin(self, origin: Option<wire::ForkOrigin>) -> Prepared {
        Prepared { origin, ..self }
    }

    /// The complete spec: what the session reports and a replay starts from.
    pub fn spec(&self) -> &SessionSpec {
        &self.full
    }

    pub fn world(&self) -> &World {
        &self.world
    }

    /// The world alone, to step without a session (an experiment's run).
    pub fn into_world(self) -> World {
        self.world
    }
}

/// A cheap handle to the server's shared state.
#[derive(Clone)]
pub struct Registry {
    inner: Arc<Shared>,
}

struct Shared {
    config: Config,
    /// A std mutex: it is held only to look up, insert or remove, never
    /// across an `.await`.
    sessions: Mutex<BTreeMap<u64, Entry>>,
    next_id: AtomicU64,
    telemetry: Arc<Telemetry>,
    /// Fires once, at shutdown; every session's token is a child of it.
    shutdown: CancellationToken,
    /// Session tasks, finishing sinks and WebSocket connections, waited for
    /// at shutdown.
    tracker: TaskTracker,
    started: Instant,
    /// The recording writers, when the server records.
    recorders: Option<RecorderPool>,
    /// The recordings folder's upkeep, when the server records.
    folder: Option<Arc<RecordingsFolder>>,
    /// The tasks that tick the paced sessions.
    wheels: session::Wheels,
    /// Runs a large world's step in shares (`step_threads` > 1).
    shares: Option<Arc<dyn formation_core::Parallel>>,
    /// Who may come in.
    admission: Admission,
    /// The memory all sessions' pasts share.
    history: Arc<session::HistoryBudget>,
}

impl Registry {
    pub fn new(config: Config) -> Self {
        // Two writer threads, at a lower priority than the sessions.
        let recorders = config.recorder.clone().and_then(|rc| match RecorderPool::new(rc, 2) {
            Ok(p) => Some(p),
            Err(e) => {
                tracing::error!(error = %e, "could not start the recording writers; nothing will be recorded");
                None
            }
        });
        Registry {
            inner: Arc::new(Shared {
                sessions: Mutex::new(BTreeMap::new()),
                next_id: AtomicU64::new(1),
                telemetry: Arc::new(Telemetry::default()),
                shutdown: CancellationToken::new(),
                tracker: TaskTracker::new(),
                started: Instant::now(),
                folder: config
                    .recorder
                    .as_ref()
                    .map(|rc| Arc::new(RecordingsFolder::new(rc.dir.clone(), recorders.clone()))),
                recorders,
                wheels: session::Wheels::default(),
                shares: session::StepShares::new(config.step_threads)
                    .map(|s| Arc::new(s) as Arc<dyn formation_core::Parallel>),
                admission: Admission::new(
                    config.admission.clone(),
                    std::thread::available_parallelism().map_or(1, |n| n.get()),
                ),
                history: Arc::new(session::HistoryBudget::new(config.history.total_bytes)),
                config,
            }),
        }
    }

    /// The memory all sessions' pasts share, and what they hold of it.
    pub fn history_budget(&self) -> &Arc<session::HistoryBudget> {
        &self.inner.history
    }

    pub fn config(&self) -> &Config {
        &self.inner.config
    }

    pub fn limits(&self) -> &Limits {
        &self.inner.config.limits
    }

    pub fn telemetry(&self) -> &Arc<Telemetry> {
        &self.inner.telemetry
    }

    pub fn shutdown_token(&self) -> &CancellationToken {
        &self.inner.shutdown
    }

    pub fn tracker(&self) -> &TaskTracker {
        &self.inner.tracker
    }

    fn sessions(&self) -> std::sync::MutexGuard<'_, BTreeMap<u64, Entry>> {
        self.inner.sessions.lock().expect("the session map is never poisoned: no code panics while holding it")
    }

    pub fn get(&self, id: u64) -> Result<Entry, RegistryError> {
        self.sessions().get(&id).cloned().ok_or(RegistryError::NotFound(id))
    }

    pub fn list(&self) -> Vec<Entry> {
        self.sessions().values().cloned().collect()
    }

    pub fn session_counts(&self) -> SessionCounts {
        let mut c = SessionCounts::default();
        for e in self.list() {
            match e.hub.snapshot().status {
                SessionStatus::Running => c.running += 1,
                SessionStatus::Paused => c.paused += 1,
                SessionStatus::Failed => c.failed += 1,
                SessionStatus::Ended => c.ended += 1,
            }
        }
        c
    }

    /// The recordings folder, when the server records.
    pub fn recordings_dir(&self) -> Option<PathBuf> {
        self.inner.config.recorder.as_ref().map(|r| r.dir.clone())
    }

    /// The recordings folder's upkeep, when the server records.
    pub fn recordings_folder(&self) -> Option<&Arc<RecordingsFolder>> {
        self.inner.folder.as_ref()
    }

    pub fn recorder_stats(&self) -> Option<&RecorderStats> {
        self.inner.recorders.as_ref().map(|r| r.stats())
    }

    pub fn uptime(&self) -> Duration {
        self.inner.started.elapsed()
    }

    /// Validates a spec against the limits and the core, and starts its
    /// session with its sinks. Nothing is created when it fails.
    pub fn create_session(&self, spec: SessionSpec) -> Result<Entry, RegistryError> {
        let prepared = self.prepare(spec)?;
        self.start(prepared, self.next_id())
    }

    /// The first half of [`Registry::create_session`]: the spec checked
    /// against the limits and made a world, and the complete spec the
    /// session will report; nothing runs yet. A cluster gives the session
    /// its id in between.
    pub fn prepare(&self, spec: SessionSpec) -> Result<Prepared, RegistryError> {
        if self.inner.shutdown.is_cancelled() {
            return Err(RegistryError::ShuttingDown);
        }
        let prepared = self.build(spec)?;
        let recorded = prepared.full.record == Some(true);
        self.admit(Door::Session, self.cost_of(&prepared.world, &prepared.pacing, recorded))?;
        Ok(prepared)
    }

    /// A session's world and settings from its spec, checked against the
    /// limits, neither started nor priced at the door: what a session and
    /// an experiment's run are both made from.
    pub fn build(&self, spec: SessionSpec) -> Result<Prepared, RegistryError> {
        let limits = &self.inner.config.limits;
        check_spec_limits(limits, &spec)?;
        let name = spec.name.as_deref().map(check_name).transpose()?;
        let seed = spec.seed.unwrap_or(1);
        let base = match &spec.preset {
            Some(p) => presets::spec(p, seed).ok_or_else(|| {
                SessionError::invalid("preset", format!("no preset named {p:?}; GET /v1/presets lists them"))
            })?,
            None => {
                if spec.vehicles.is_none() {
                    return Err(SessionError::invalid("vehicles", "required when no preset is given").into());
                }
                if spec.formation.is_none() {
                    return Err(SessionError::invalid("formation", "required when no preset is given").into());
                }
                wire::empty_spec()
            }
        };
        let rate_hz = limits.check_rate("rate_hz", spec.rate_hz.unwrap_or(1.0 / base.params.dt))?;
        let real_time_factor =
            limits.check_real_time_factor("real_time_factor", spec.real_time_factor.unwrap_or(1.0))?;
        let pacing = Pacing {
            rate_hz,
            real_time_factor,
            unthrottled: spec.unthrottled.unwrap_or(false),
            paused: spec.paused.unwrap_or(false),
        };
        wire::check_models(&spec).map_err(|e| SessionError::invalid(e.field, e.message))?;
        let mut world_spec = wire::spec_from_wire(&spec, base);
        world_spec.params.dt = 1.0 / rate_hz;
        world_spec.params.seed = seed;
        let random = wire::draws_at_random(&world_spec);
        let mut full = wire::spec_to_wire(&world_spec);
        let world = World::new(world_spec).map_err(|e| {
            let field = e.field();
            let text = e.to_string();
            // The core's messages start with the field; do not say it twice.
            let message = text.strip_prefix(&format!("{field}: ")).map(str::to_string).unwrap_or(text);
            SessionError::invalid(field, message)
        })?;
        if world.len() > limits.max_vehicles {
            return Err(SessionError::limit(
                "vehicles",
                format!("at most {} vehicles, got {}", limits.max_vehicles, world.len()),
            )
            .into());
        }
        full.preset = spec.preset.clone();
        full.seed = (spec.preset.is_some() || random).then_some(seed);
        full.name = name.clone();
        full.rate_hz = Some(rate_hz);
        full.real_time_factor = Some(real_time_factor);
        full.unthrottled = Some(pacing.unthrottled);
        full.paused = Some(pacing.paused);
        full.record = Some(self.inner.recorders.is_some() && spec.record != Some(false));
        Ok(Prepared {
            world,
            full,
            pacing,
            name,
            preset: spec.preset,
            rate_hz,
            real_time_factor,
            command_seq: 0,
            origin: None,
        })
    }

    /// Whether the server records sessions.
    pub fn records(&self) -> bool {
        self.inner.recorders.is_some()
    }

    /// A new session id of this server's.
    pub fn next_id(&self) -> u64 {
        self.inner.next_id.fetch_add(1, Ordering::Relaxed)
    }

    /// Whether a prepared session fits beside the sessions there are now
    /// ([`Registry::start`] checks again, as it starts it).
    pub fn check_room(&self, prepared: &Prepared) -> Result<(), RegistryError> {
        let sessions = self.sessions();
        self.room_in(&sessions, &prepared.world)
    }

    fn room_in(&self, sessions: &BTreeMap<u64, Entry>, world: &World) -> Result<(), RegistryError> {
        let limits = &self.inner.config.limits;
        if sessions.len() >= limits.max_sessions {
            return Err(RegistryError::Full(limits.max_sessions));
        }
        let vehicles_now: usize = sessions.values().map(|e| e.session.vehicles()).sum();
        if vehicles_now + world.len() > limits.max_total_vehicles {
            return Err(RegistryError::OverBudget {
                what: "vehicles",
                message: format!(
                    "the server runs {vehicles_now} vehicles of the {} it allows over all sessions; this session's {} do not fit",
                    limits.max_total_vehicles,
                    world.len()
                ),
            });
        }
        let obstacles_now: usize = sessions.values().map(|e| e.session.obstacle_count()).sum();
        if obstacles_now + world.obstacles().len() > limits.max_total_obstacles {
            return Err(RegistryError::OverBudget {
                what: "obstacles",
                message: format!(
                    "the server holds {obstacles_now} obstacles of the {} it allows over all sessions",
                    limits.max_total_obstacles
                ),
            });
        }
        Ok(())
    }

    /// The second half of [`Registry::create_session`]: starts a prepared
    /// session under `id` (which no session of this server has), checking
    /// the room again.
    pub fn start(&self, prepared: Prepared, id: u64) -> Result<Entry, RegistryError> {
        self.start_with(prepared, id, Vec::new())
    }

    /// [`Registry::start`] with more sinks beside the hub and the recorder
    /// (a cluster's journal).
    pub fn start_with(&self, prepared: Prepared, id: u64, extra: Vec<Box<dyn Sink>>) -> Result<Entry, RegistryError> {
        let Prepared { mut world, full, pacing, name, preset, rate_hz, real_time_factor, command_seq, origin } =
            prepared;
        world.set_parallel(self.inner.shares.clone());
        let limits = &self.inner.config.limits;
        let mut sessions = self.sessions();
        if sessions.contains_key(&id) {
            return Err(SessionError::invalid("id", format!("a session with id {id} exists")).into());
        }
        self.room_in(&sessions, &world)?;

        // The sinks: the hub for viewers and HTTP readers, and the recording.
        let status = if pacing.paused { SessionStatus::Paused } else { SessionStatus::Running };
        let first = Published {
            status,
            pacing,
            frame: Arc::new(StateFrame::capture(id, &world, 0, pacing.paused, false)),
            obstacles: crate::wire::Obstacles::of(world.obstacles()),
            timing: TimingWire::default(),
        };
        let hub = Hub::new(first, self.inner.telemetry.clone());
        let mut sinks: Vec<Box<dyn Sink>> = vec![hub.sink()];
        let mut recording = None;
        let start_ns = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
        let spec_json = serde_json::to_string(&full).expect("specs serialise");
        let start =
            Arc::new(StartInfo { origin, ..StartInfo::for_world(&world, id, name.clone(), spec_json, start_ns) });
        if let (Some(pool), Some(true)) = (&self.inner.recorders, full.record) {
            let recorder = pool.start((*start).clone());
            recording = Some(recorder.status.clone());
            sinks.push(Box::new(recorder));
        }
        sinks.extend(extra);

        let (vehicles, obstacles) = (world.len(), world.obstacles().len());
        let new = NewSession {
            id,
            name,
            preset: preset.clone(),
            spec: full,
            world,
            pacing,
            limits: limits.session(),
            late_threshold: self.inner.config.late_tick_threshold,
            command_seq,
            history: (self.inner.config.history.session_bytes > 0).then(|| session::HistoryConfig {
                session_bytes: self.inner.config.history.session_bytes,
                budget: self.inner.history.clone(),
            }),
        };
        let handle = session::spawn(
            new,
            sinks,
            self.inner.telemetry.clone(),
            self.inner.shutdown.child_token(),
            &self.inner.tracker,
            &self.inner.wheels,
        );
        let node = self.inner.config.cluster.as_ref().map(|c| Arc::from(c.node.as_str()));
        let entry = Entry { session: handle, hub, recording, start, node };
        sessions.insert(id, entry.clone());
        drop(sessions);
        self.inner.telemetry.sessions_created.inc();
        tracing::info!(session = id, preset = ?preset, vehicles, obstacles, rate_hz, real_time_factor, unthrottled = pacing.unthrottled, "session created");
        Ok(entry)
    }

    /// Whether `more` obstacles fit the budget of all sessions together.
    pub fn check_obstacle_budget(&self, more: usize) -> Result<(), RegistryError> {
        let max = self.inner.config.limits.max_total_obstacles;
        let now: usize = self.sessions().values().map(|e| e.session.obstacle_count()).sum();
        if now + more > max {
            return Err(RegistryError::OverBudget {
                what: "obstacles",
                message: format!("the server holds {now} obstacles of the {max} it allows over all sessions"),
            });
        }
        Ok(())
    }

    /// Ends a session and forgets it.
    pub fn delete_session(&self, id: u64) -> Result<(), RegistryError> {
        let e = self.sessions().remove(&id).ok_or(RegistryError::NotFound(id))?;
        e.session.stop();
        Ok(())
    }

    /// The demo: the Fig. 10 passage with its leader path looping, at ten
    /// times real time.
    pub fn create_demo(&self) -> Result<Entry, RegistryError> {
        self.create_session(demo_spec())
    }
}

/// Size limits that are cheaper to check before building anything.
fn check_spec_limits(limits: &Limits, spec: &SessionSpec) -> Result<(), SessionError> {
    if let Some(v) = &spec.vehicles {
        if v.len() > limits.max_vehicles {
            return Err(SessionError::limit(
                "vehicles",
                format!("at most {} vehicles, got {}", limits.max_vehicles, v.len()),
            ));
        }
    }
    if let Some(f) = &spec.formation {
        if f.vehicles.len() > limits.max_vehicles {
            return Err(SessionError::limit(
                "formation.vehicles",
                format!("at most {} vehicles, got {}", limits.max_vehicles, f.vehicles.len()),
            ));
        }
    }
    if let Some(os) = &spec.obstacles {
        if os.len() > limits.max_obstacles {
            return Err(SessionError::limit(
                "obstacles",
                format!("at most {} obstacles, got {}", limits.max_obstacles, os.len()),
            ));
        }
        for (i, o) in os.iter().enumerate() {
            limits.check_vertices(&format!("obstacles[{i}].vertices"), o.vertex_count())?;
        }
    }
    if let Some(l) = &spec.leader {
        limits.check_waypoints("leader.mode.waypoints", l.mode.waypoint_count())?;
    }
    Ok(())
}

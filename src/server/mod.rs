//! The session service: many formation sessions at once behind an HTTP and
//! WebSocket API. [`run`] serves a listener until a shutdown future
//! completes; [`router`] builds the routes for tests that call it directly.

pub mod apidoc;
pub mod config;
pub mod error;
mod http;
mod ratelimit;
pub mod session;
pub mod telemetry;
pub mod wire;
mod ws;

use std::collections::BTreeMap;
use std::future::{Future, IntoFuture};
use std::net::{IpAddr, SocketAddr};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;

pub use config::{Config, Limits};
pub use http::router;

use crate::core::{presets, World};
use error::ApiError;
use ratelimit::RateLimiter;
use session::{NewSession, Pacing, SessionShared};
use telemetry::{SessionCounts, Telemetry};
use wire::{SessionSpec, SessionStatus};

/// How long shutdown may take before the remaining tasks are abandoned.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(8);

/// A cheap handle to the server's shared state.
#[derive(Clone)]
pub struct AppState {
    inner: Arc<Shared>,
}

struct Shared {
    config: Config,
    /// A std mutex: it is held only to look up, insert or remove, never
    /// across an `.await`.
    sessions: Mutex<BTreeMap<u64, Arc<SessionShared>>>,
    next_id: AtomicU64,
    telemetry: Arc<Telemetry>,
    /// Fires once, at shutdown; every session's token is a child of it.
    shutdown: CancellationToken,
    /// Session tasks and WebSocket connections, waited for at shutdown.
    tracker: TaskTracker,
    started: Instant,
    http_limits: RateLimiter<IpAddr>,
    /// The recording writers, when the server records.
    recorders: Option<crate::recorder::RecorderPool>,
}

impl AppState {
    pub fn new(config: Config) -> Self {
        let http_limits = RateLimiter::new(config.limits.commands_per_second);
        // Two writer threads, at a lower priority than the sessions.
        let recorders = config.recorder.clone().and_then(|rc| match crate::recorder::RecorderPool::new(rc, 2) {
            Ok(p) => Some(p),
            Err(e) => {
                tracing::error!(error = %e, "could not start the recording writers; nothing will be recorded");
                None
            }
        });
        AppState {
            inner: Arc::new(Shared {
                config,
                sessions: Mutex::new(BTreeMap::new()),
                next_id: AtomicU64::new(1),
                telemetry: Arc::new(Telemetry::default()),
                shutdown: CancellationToken::new(),
                tracker: TaskTracker::new(),
                started: Instant::now(),
                http_limits,
                recorders,
            }),
        }
    }

    pub fn config(&self) -> &Config {
        &self.inner.config
    }

    pub fn telemetry(&self) -> &Arc<Telemetry> {
        &self.inner.telemetry
    }

    pub fn shutdown_token(&self) -> &CancellationToken {
        &self.inner.shutdown
    }

    fn tracker(&self) -> &TaskTracker {
        &self.inner.tracker
    }

    fn sessions(&self) -> std::sync::MutexGuard<'_, BTreeMap<u64, Arc<SessionShared>>> {
        self.inner.sessions.lock().expect("the session map is never poisoned: no code panics while holding it")
    }

    pub fn session(&self, id: u64) -> Result<Arc<SessionShared>, ApiError> {
        self.sessions().get(&id).cloned().ok_or_else(|| ApiError::session_not_found(id))
    }

    pub fn session_list(&self) -> Vec<Arc<SessionShared>> {
        self.sessions().values().cloned().collect()
    }

    pub fn session_counts(&self) -> SessionCounts {
        let mut c = SessionCounts::default();
        for s in self.session_list() {
            match s.snapshot().status {
                SessionStatus::Running => c.running += 1,
                SessionStatus::Paused => c.paused += 1,
                SessionStatus::Failed => c.failed += 1,
                SessionStatus::Ended => c.ended += 1,
            }
        }
        c
    }

    /// The recordings folder, when the server records.
    pub fn recordings_dir(&self) -> Option<std::path::PathBuf> {
        self.inner.config.recorder.as_ref().map(|r| r.dir.clone())
    }

    pub fn recorder_stats(&self) -> Option<&crate::recorder::RecorderStats> {
        self.inner.recorders.as_ref().map(|r| r.stats())
    }

    /// Keeps the recordings folder within its budget (one pass).
    pub async fn prune_recordings(&self) {
        let (Some(pool), Some(dir)) = (self.inner.recorders.clone(), self.recordings_dir()) else { return };
        let retention = pool.config().retention;
        let outcome = tokio::task::spawn_blocking(move || crate::recorder::files::prune(&dir, retention, std::time::SystemTime::now())).await;
        let outcome = match outcome {
            Ok(Ok(o)) => o,
            Ok(Err(e)) => return tracing::error!(error = %e, "could not prune the recordings folder"),
            Err(e) => return tracing::error!(error = %e, "pruning the recordings folder panicked"),
        };
        let stats = pool.stats();
        for p in &outcome.deleted {
            tracing::info!(name = %p.name, bytes = p.size, reason = p.reason, "deleted a recording to keep the folder within its budget");
            stats.pruned_bytes.add(p.size);
            stats.pruned.inc();
        }
        stats.folder_bytes.set(outcome.total_bytes);
        if outcome.total_bytes > retention.max_total_bytes {
            tracing::warn!(
                bytes = outcome.total_bytes,
                budget = retention.max_total_bytes,
                being_written = outcome.active_bytes,
                "the recordings folder is over its budget with recordings still being written"
            );
        }
    }

    /// Runs [`Self::prune_recordings`] at once and then every
    /// `prune_interval` until shutdown.
    fn spawn_pruner(&self) {
        let Some(pool) = &self.inner.recorders else { return };
        let period = pool.config().prune_interval;
        let state = self.clone();
        let token = self.shutdown_token().clone();
        self.tracker().spawn(async move {
            let mut every = tokio::time::interval(period);
            every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            loop {
                tokio::select! {
                    _ = every.tick() => state.prune_recordings().await,
                    _ = token.cancelled() => break,
                }
            }
        });
    }

    /// Rewrites the files a crash left unfinished; called before serving.
    pub async fn recover_recordings(&self) {
        let Some(dir) = self.recordings_dir() else { return };
        let results = tokio::task::spawn_blocking(move || crate::recorder::files::recover(&dir)).await.unwrap_or_default();
        for r in results {
            match r {
                Ok(r) => tracing::warn!(from = %r.from, to = %r.to, messages = r.messages, "recovered an unfinished recording"),
                Err(e) => tracing::error!(error = %e, "could not recover an unfinished recording"),
            }
        }
    }

    pub fn uptime(&self) -> Duration {
        self.inner.started.elapsed()
    }

    /// Whether an HTTP client may send one more command now.
    fn allow_http_command(&self, peer: Option<IpAddr>) -> bool {
        match peer {
            Some(ip) => self.inner.http_limits.allow(ip),
            None => true,
        }
    }

    /// Validates a spec against the limits and the core, and starts its
    /// session. Nothing is created when it fails.
    pub fn create_session(&self, spec: SessionSpec) -> Result<Arc<SessionShared>, ApiError> {
        if self.inner.shutdown.is_cancelled() {
            return Err(ApiError::unavailable("shutting_down", "the server is shutting down"));
        }
        let limits = &self.inner.config.limits;
        check_spec_limits(limits, &spec)?;
        let name = spec.name.as_deref().map(session::check_name).transpose()?;
        let seed = spec.seed.unwrap_or(1);
        let base = match &spec.preset {
            Some(p) => presets::spec(p, seed).ok_or_else(|| {
                ApiError::invalid("preset", format!("no preset named {p:?}; GET /v1/presets lists them"))
            })?,
            None => {
                if spec.vehicles.is_none() {
                    return Err(ApiError::invalid("vehicles", "required when no preset is given"));
                }
                if spec.formation.is_none() {
                    return Err(ApiError::invalid("formation", "required when no preset is given"));
                }
                wire::empty_spec()
            }
        };
        let rate_hz = spec.rate_hz.unwrap_or(1.0 / base.params.dt);
        session::check_rate(limits, "rate_hz", rate_hz)?;
        let real_time_factor = spec.real_time_factor.unwrap_or(1.0);
        session::check_real_time_factor(limits, "real_time_factor", real_time_factor)?;
        let pacing = Pacing {
            rate_hz,
            real_time_factor,
            unthrottled: spec.unthrottled.unwrap_or(false),
            paused: spec.paused.unwrap_or(false),
        };
        let mut world_spec = wire::spec_from_wire(&spec, base);
        world_spec.params.dt = 1.0 / rate_hz;
        let mut full = wire::spec_to_wire(&world_spec);
        let world = World::new(world_spec).map_err(|e| {
            let field = e.field();
            let text = e.to_string();
            // The core's messages start with the field; do not say it twice.
            let message = text.strip_prefix(&format!("{field}: ")).map(str::to_string).unwrap_or(text);
            ApiError::invalid(field, message)
        })?;
        if world.len() > limits.max_vehicles {
            return Err(ApiError::limit("vehicles", format!("at most {} vehicles, got {}", limits.max_vehicles, world.len())));
        }
        full.preset = spec.preset.clone();
        full.seed = spec.preset.as_ref().map(|_| seed);
        full.name = name.clone();
        full.rate_hz = Some(rate_hz);
        full.real_time_factor = Some(real_time_factor);
        full.unthrottled = Some(pacing.unthrottled);
        full.paused = Some(pacing.paused);

        let mut sessions = self.sessions();
        if sessions.len() >= limits.max_sessions {
            return Err(ApiError::unavailable(
                "too_many_sessions",
                format!("the server holds the most sessions allowed ({}); delete one first", limits.max_sessions),
            ));
        }
        let id = self.inner.next_id.fetch_add(1, Ordering::Relaxed);
        full.record = Some(self.inner.recorders.is_some() && spec.record != Some(false));
        let recorder = match &self.inner.recorders {
            Some(pool) if full.record == Some(true) => {
                let start_ns = std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map_or(0, |d| d.as_nanos() as u64);
                let spec_json = serde_json::to_string(&full).expect("specs serialise");
                let start = crate::recorder::StartInfo::for_world(&world, id, name.clone(), spec_json, start_ns);
                Some(pool.start(start, rate_hz))
            }
            _ => None,
        };
        let vehicles = world.len();
        let obstacles = world.obstacles().len();
        let shared = session::spawn(
            NewSession { id, name, preset: spec.preset.clone(), spec: full, world, pacing, recorder },
            limits.clone(),
            self.inner.config.late_tick_threshold,
            self.inner.telemetry.clone(),
            self.inner.shutdown.child_token(),
            &self.inner.tracker,
        );
        sessions.insert(id, shared.clone());
        drop(sessions);
        self.inner.telemetry.sessions_created.inc();
        tracing::info!(session = id, preset = ?spec.preset, vehicles, obstacles, rate_hz, real_time_factor, unthrottled = pacing.unthrottled, "session created");
        Ok(shared)
    }

    /// Ends a session and forgets it.
    pub fn delete_session(&self, id: u64) -> Result<(), ApiError> {
        let s = self.sessions().remove(&id).ok_or_else(|| ApiError::session_not_found(id))?;
        s.cancel.cancel();
        Ok(())
    }

    /// The demo: the Fig. 10 passage with its leader path looping.
    pub fn create_demo(&self) -> Result<Arc<SessionShared>, ApiError> {
        let mut spec = wire::spec_to_wire(&presets::fig10_passage_looping());
        spec.name = Some("demo: paper Fig. 10 passage, looping".into());
        spec.real_time_factor = Some(10.0);
        self.create_session(spec)
    }
}

/// Size limits that are cheaper to check before building anything.
fn check_spec_limits(limits: &Limits, spec: &SessionSpec) -> Result<(), ApiError> {
    if let Some(v) = &spec.vehicles {
        if v.len() > limits.max_vehicles {
            return Err(ApiError::limit("vehicles", format!("at most {} vehicles, got {}", limits.max_vehicles, v.len())));
        }
    }
    if let Some(f) = &spec.formation {
        if f.vehicles.len() > limits.max_vehicles {
            return Err(ApiError::limit(
                "formation.vehicles",
                format!("at most {} vehicles, got {}", limits.max_vehicles, f.vehicles.len()),
            ));
        }
    }
    if let Some(os) = &spec.obstacles {
        if os.len() > limits.max_obstacles {
            return Err(ApiError::limit("obstacles", format!("at most {} obstacles, got {}", limits.max_obstacles, os.len())));
        }
        for (i, o) in os.iter().enumerate() {
            if o.vertex_count() > limits.max_vertices {
                return Err(ApiError::limit(
                    format!("obstacles[{i}].vertices"),
                    format!("at most {} vertices, got {}", limits.max_vertices, o.vertex_count()),
                ));
            }
        }
    }
    if let Some(l) = &spec.leader {
        if l.mode.waypoint_count() > limits.max_waypoints {
            return Err(ApiError::limit(
                "leader.mode.waypoints",
                format!("at most {} waypoints, got {}", limits.max_waypoints, l.mode.waypoint_count()),
            ));
        }
    }
    Ok(())
}

/// Serves `listener` until `shutdown` completes, then closes every
/// WebSocket with 1001, ends every session and returns within about 10 s.
pub async fn run(listener: TcpListener, config: Config, shutdown: impl Future<Output = ()> + Send + 'static) -> std::io::Result<()> {
    let state = AppState::new(config);
    state.recover_recordings().await;
    state.spawn_pruner();
    if state.config().demo {
        match state.create_demo() {
            Ok(s) => tracing::info!(session = s.id, "demo session running"),
            Err(e) => tracing::error!(error = %e.describe(), "the demo session could not start"),
        }
    }
    serve(listener, state, shutdown).await
}

/// [`run`] with a state built by the caller.
pub async fn serve(listener: TcpListener, state: AppState, shutdown: impl Future<Output = ()> + Send + 'static) -> std::io::Result<()> {
    let token = state.shutdown_token().clone();
    let signal = {
        let token = token.clone();
        async move {
            tokio::select! {
                _ = shutdown => {}
                _ = token.cancelled() => {}
            }
            tracing::info!("shutting down: no new connections; closing sockets and ending sessions");
            token.cancel();
        }
    };
    let app = router(state.clone()).into_make_service_with_connect_info::<SocketAddr>();
    // Frames and acks are small writes that must go out at once; Nagle's
    // algorithm with delayed ACKs would hold them for 40 ms.
    let listener = axum::serve::ListenerExt::tap_io(listener, |tcp| {
        let _ = tcp.set_nodelay(true);
    });
    let mut served = tokio::spawn(axum::serve(listener, app).with_graceful_shutdown(signal).into_future());
    let early = tokio::select! {
        r = &mut served => Some(r),
        _ = token.cancelled() => None,
    };
    token.cancel();
    // Plain requests in flight get until the deadline; upgraded sockets and
    // sessions are the tracker's, and watch the token themselves.
    let deadline = tokio::time::Instant::now() + SHUTDOWN_GRACE;
    let joined = match early {
        Some(r) => Some(r),
        None => match tokio::time::timeout_at(deadline, &mut served).await {
            Ok(r) => Some(r),
            Err(_) => {
                served.abort();
                tracing::warn!("requests still in flight at the deadline were dropped");
                None
            }
        },
    };
    state.tracker().close();
    if tokio::time::timeout_at(deadline, state.tracker().wait()).await.is_err() {
        tracing::warn!(remaining = state.tracker().len(), "shutdown grace period over; abandoning the remaining tasks");
    }
    let result = match joined {
        Some(Ok(r)) => r,
        Some(Err(e)) => Err(std::io::Error::other(e)),
        None => Ok(()),
    };
    tracing::info!("server stopped");
    result
}

/// Raises the soft limit on open files to the hard limit, so that a server
/// with thousands of sockets does not run out. Returns the limit in force.
pub fn raise_fd_limit() -> u64 {
    #[cfg(unix)]
    {
        let mut lim = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
        // SAFETY: getrlimit and setrlimit only read and write the struct we pass.
        unsafe {
            if libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) == 0 {
                if lim.rlim_cur < lim.rlim_max {
                    let raised = libc::rlimit { rlim_cur: lim.rlim_max, rlim_max: lim.rlim_max };
                    if libc::setrlimit(libc::RLIMIT_NOFILE, &raised) == 0 {
                        #[allow(clippy::unnecessary_cast)] // rlim_t is not u64 everywhere
                        return raised.rlim_cur as u64;
                    }
                }
                #[allow(clippy::unnecessary_cast)]
                return lim.rlim_cur as u64;
            }
        }
        0
    }
    #[cfg(not(unix))]
    {
        0
    }
}

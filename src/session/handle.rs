//! [`SessionHandle`]: what every holder of a session shares, and typed
//! methods that send the actor a command and await its answer. [`spawn`]
//! starts the actor and the supervisor that reports a panic.

use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{SystemTime, UNIX_EPOCH};

use tokio::sync::{mpsc, oneshot};
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;

use formation_core::{LeaderMode, ObstacleId, ObstacleShape, Vec2, World};

use super::actor::Actor;
use super::background;
use super::command::{Command, Reply, Request};
use super::history::{HistoryConfig, Reached};
use super::shared::Shared;
use super::wheel::Wheels;
use super::{AdvanceOrder, Applied, Described, Failure, Pacing, SessionError, SessionLimits, Sink, Source, Update};
use crate::telemetry::Telemetry;
use crate::wire::{AdvanceResult, HistoryWire, LeaderOut, ObstacleWire, SeekResult, SessionSpec, StateFrame};

/// Commands waiting for a session beyond this are refused as busy.
const COMMAND_QUEUE: usize = 256;

/// A cheap handle to a running (or ended) session.
#[derive(Clone)]
pub struct SessionHandle {
    shared: Arc<Shared>,
}

impl SessionHandle {
    pub fn id(&self) -> u64 {
        self.shared.id
    }

    pub fn name(&self) -> Option<String> {
        self.shared.name.lock().expect("the name lock is never poisoned").clone()
    }

    pub fn preset(&self) -> Option<&str> {
        self.shared.preset.as_deref()
    }

    /// Wall-clock creation time, milliseconds since the Unix epoch.
    pub fn created_at_ms(&self) -> u64 {
        self.shared.created_at_ms
    }

    pub fn spec(&self) -> &SessionSpec {
        &self.shared.spec
    }

    pub fn vehicles(&self) -> usize {
        self.shared.vehicles
    }

    /// The latest tick and its sim time.
    /// How many obstacles the session has, as of its last answered command.
    pub fn obstacle_count(&self) -> usize {
        self.shared.obstacles.load(Ordering::Acquire)
    }

    pub fn clock(&self) -> (u64, f64) {
        (self.shared.tick.load(Ordering::Acquire), f64::from_bits(self.shared.sim_time_bits.load(Ordering::Acquire)))
    }

    /// Ends the session; its sinks are finished.
    pub fn stop(&self) {
        self.shared.cancel.cancel();
    }

    /// Resolves once the session's task has ended (after [`stop`](Self::stop),
    /// or a failure): its clock then holds its last tick.
    pub async fn stopped(&self) {
        self.shared.commands.closed().await;
    }

    /// Why the session's task failed, if it did.
    pub fn failure(&self) -> Option<String> {
        self.shared.failure.lock().expect("the failure lock is never poisoned").clone()
    }

    async fn ask<T>(&self, source: Source, command: impl FnOnce(Reply<T>) -> Command) -> Result<T, SessionError> {
        let (reply, rx) = oneshot::channel();
        let gone = || {
            SessionError::NotRunning(
                self.failure().map_or_else(|| "the session has ended".into(), |e| format!("the session failed: {e}")),
            )
        };
        match self.shared.commands.try_send(Request { command: command(reply), source }) {
            Ok(()) => {}
            Err(mpsc::error::TrySendError::Full(_)) => return Err(SessionError::Busy),
            Err(mpsc::error::TrySendError::Closed(_)) => return Err(gone()),
        }
        rx.await.map_err(|_| gone())?
    }

    pub async fn set_leader(&self, mode: LeaderMode, source: Source) -> Result<Applied, SessionError> {
        self.ask(source, |r| Command::SetLeader(mode, r)).await
    }

    /// Makes vehicle `vehicle` fail from the next step on, or recover.
    pub async fn set_failure(
        &self,
        vehicle: usize,
        failure: Option<formation_core::Failure>,
        source: Source,
    ) -> Result<Applied, SessionError> {
        self.ask(source, |r| Command::Failure(vehicle, failure, r)).await
    }

    /// Adds an obstacle (with the next free id when `id` is `None`) and
    /// answers with it as the session now holds it.
    pub async fn add_obstacle(
        &self,
        id: Option<ObstacleId>,
        shape: ObstacleShape,
        source: Source,
    ) -> Result<(Applied, ObstacleWire), SessionError> {
        self.ask(source, |r| Command::AddObstacle(id, shape, r)).await
    }

    pub async fn replace_obstacle(
        &self,
        id: ObstacleId,
        shape: ObstacleShape,
        source: Source,
    ) -> Result<(Applied, ObstacleWire), SessionError> {
        self.ask(source, |r| Command::ReplaceObstacle(id, shape, r)).await
    }

    pub async fn move_obstacle(
        &self,
        id: ObstacleId,
        by: Vec2,
        source: Source,
    ) -> Result<(Applied, ObstacleWire), SessionError> {
        self.ask(source, |r| Command::MoveObstacle(id, by, r)).await
    }

    pub async fn remove_obstacle(&self, id: ObstacleId, source: Source) -> Result<Applied, SessionError> {
        self.ask(source, |r| Command::RemoveObstacle(id, r)).await
    }

    pub async fn update(&self, update: Update, source: Source) -> Result<Applied, SessionError> {
        self.ask(source, |r| Command::Update(Box::new(update), r)).await
    }

    /// Steps a paused session; answers when the steps are done.
    pub async fn advance(&self, order: AdvanceOrder, source: Source) -> Result<AdvanceResult, SessionError> {
        self.ask(source, |r| Command::Advance(order, r)).await
    }

    /// The state of the latest tick.
    pub async fn state(&self, forces: bool) -> Result<Box<StateFrame>, SessionError> {
        self.ask(Source::Http, |r| Command::State(forces, r)).await
    }

    pub async fn obstacles(&self) -> Result<Vec<ObstacleWire>, SessionError> {
        self.ask(Source::Http, Command::Obstacles).await
    }

    pub async fn leader(&self) -> Result<LeaderOut, SessionError> {
        self.ask(Source::Http, Command::Leader).await
    }

    /// Current settings, obstacles and leader, with the last event they include.
    pub async fn describe(&self) -> Result<Box<Described>, SessionError> {
        self.ask(Source::Ws, Command::Describe).await
    }

    /// The session's world as it was at a past `tick` (within its
    /// history's horizon), with its pacing and command count then; stepped
    /// to on a bulk thread, so the session ticks on meanwhile.
    pub async fn past(&self, tick: u64) -> Result<Reached, SessionError> {
        let past = self.ask(Source::Http, |r| Command::Past(tick, r)).await?;
        background::run(move || past.run()).await
    }

    /// The state of a past `tick`, bit for bit the one the session had,
    /// with its obstacles then when asked.
    pub async fn state_at(&self, tick: u64, forces: bool, obstacles: bool) -> Result<Box<StateFrame>, SessionError> {
        let r = self.past(tick).await?;
        let mut frame = StateFrame::capture(self.shared.id, &r.world, r.command_seq, r.pacing.paused, forces);
        if obstacles {
            frame.obstacles = Some(crate::wire::obstacle_list(r.world.obstacles()));
        }
        Ok(Box::new(frame))
    }

    /// How far back the session's past reaches, and the commands in it.
    pub async fn history(&self) -> Result<Box<HistoryWire>, SessionError> {
        self.ask(Source::Http, Command::History).await
    }

    /// Takes the session back to `tick`, to go on from there.
    pub async fn seek(&self, tick: u64, source: Source) -> Result<SeekResult, SessionError> {
        self.ask(source, |r| Command::Seek(tick, r)).await
    }

    /// Makes the session's task panic (fault injection); returns once it has.
    pub async fn fault(&self) {
        if self.shared.commands.try_send(Request { command: Command::Fault, source: Source::Http }).is_ok() {
            // Wait for the task to be gone, so the caller sees the failure.
            self.shared.commands.closed().await;
        }
    }
}

fn now_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64)
}

/// Everything needed to start a session.
pub struct NewSession {
    pub id: u64,
    pub name: Option<String>,
    pub preset: Option<String>,
    /// The complete spec, for descriptions.
    pub spec: SessionSpec,
    pub world: World,
    pub pacing: Pacing,
    pub limits: SessionLimits,
    /// A tick that starts this much after its deadline is counted late.
    pub late_threshold: std::time::Duration,
    /// Commands the session took before (0 for a new one; a session
    /// restored from its log goes on counting).
    pub command_seq: u64,
    /// How it keeps its past; `None` keeps none.
    pub history: Option<HistoryConfig>,
}

/// Starts the session's task with its sinks, and a supervisor that marks
/// the session failed (and calls the sinks' failure hooks) if the task
/// panics. The task ends when `cancel` fires; both are on `tracker`, so
/// that shutdown waits for them.
pub fn spawn(
    new: NewSession,
    sinks: Vec<Box<dyn Sink>>,
    telemetry: Arc<Telemetry>,
    cancel: CancellationToken,
    tracker: &TaskTracker,
    wheels: &Wheels,
) -> SessionHandle {
    let NewSession { id, name, preset, spec, world, pacing, limits, late_threshold, command_seq, history } = new;
    let (tx, rx) = mpsc::channel(COMMAND_QUEUE);
    let inner = Arc::new(Shared {
        id,
        name: Mutex::new(name),
        preset,
        created_at_ms: now_ms(),
        spec,
        vehicles: world.len(),
        commands: tx,
        tick: AtomicU64::new(world.tick()),
        sim_time_bits: AtomicU64::new(world.time().to_bits()),
        obstacles: AtomicUsize::new(world.obstacles().len()),
        cancel: cancel.clone(),
        stopping: AtomicBool::new(false),
        failure: Mutex::new(None),
    });
    // Turns the token into a flag and a wake-up for the session; ends with
    // the session if that ends first.
    {
        let inner = inner.clone();
        let tx = inner.commands.clone();
        tokio::spawn(async move {
            tokio::select! {
                _ = cancel.cancelled() => {
                    inner.stopping.store(true, Ordering::Release);
                    let _ = tx.send(Request { command: Command::Stop, source: Source::Sim }).await;
                }
                _ = tx.closed() => {}
            }
        });
    }
    let hooks: Vec<_> = sinks.iter().filter_map(|s| s.on_failure()).collect();
    let actor = Actor::new(
        inner.clone(),
        world,
        pacing,
        limits,
        late_threshold,
        telemetry.clone(),
        sinks,
        tracker.clone(),
        history,
        command_seq,
    );
    let task = tokio::spawn(actor.run(rx, wheels.place()));
    let supervised = inner.clone();
    tracker.spawn(async move {
        let Err(e) = task.await else { return };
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
        *supervised.failure.lock().expect("the failure lock is never poisoned") = Some(message.clone());
        let tick = supervised.tick.load(Ordering::Acquire);
        let sim_time = f64::from_bits(supervised.sim_time_bits.load(Ordering::Acquire));
        let failure = Failure { message, tick, sim_time };
        for hook in hooks {
            hook(&failure);
        }
    });
    SessionHandle { shared: inner }
}

//! The session's task: it owns the world, has it ticked at each tick's
//! absolute deadline (by its wheel, `wheel.rs`, while it waits for
//! commands), takes commands between ticks, and offers every state and
//! event to its sinks. Late and skipped ticks are counted; a session that falls
//! more than a second behind gives up the missed deadlines.

use std::sync::Arc;
use std::time::Duration;

use tokio::sync::mpsc;
use tokio::time::Instant;
use tokio_util::task::TaskTracker;

use formation_core::{ObstacleError, ObstacleId, World};

use super::background;
use super::command::{Command, Reply, Request};
use super::history::{History, HistoryConfig};
use super::shared::Shared;
use super::wheel::{Leave, Slot};
use super::{
    Applied, Described, Moment, Offer, Pacing, Published, SessionError, SessionLimits, Sink, Source, Update, Want,
};
use crate::telemetry::Telemetry;
use crate::wire::{
    EventMessage, EventWire, GainsPatch, LeaderLimitsPatch, LeaderModeWire, ObstacleWire, SessionPatch, SessionStatus,
    StateFrame, TimingWire,
};

/// A session this far behind its schedule gives up the missed deadlines.
const MAX_BEHIND: Duration = Duration::from_secs(1);
/// Unthrottled and advancing sessions step in slices of about this much
/// wall time (on a bulk-stepping thread), then take their commands.
pub(super) const SLICE: Duration = Duration::from_millis(2);

/// A session's task and everything it owns.
pub(super) struct Actor {
    pub(super) shared: Arc<Shared>,
    pub(super) world: World,
    pub(super) pacing: Pacing,
    pub(super) limits: SessionLimits,
    late_threshold: Duration,
    telemetry: Arc<Telemetry>,
    pub(super) command_seq: u64,
    event_seq: u64,
    timing: TimingWire,
    step_nanos: u128,
    steps_timed: u64,
    /// The links' messages sent and delivered that the telemetry has.
    links_counted: (u64, u64),
    /// When the next tick is due.
    pub(super) deadline: Instant,
    sinks: Vec<Box<dyn Sink>>,
    /// What each sink said to the last offer (reused).
    wants: Vec<Option<Want>>,
    /// Where finishing sinks are run off the runtime, so that shutdown
    /// waits for their files.
    tracker: TaskTracker,
    /// Fault injection: fail in the next paced tick.
    fault_next_tick: bool,
    /// The obstacles as last published, listed again only once they change.
    obstacles: crate::wire::Obstacles,
    /// The session's past, unless it keeps none.
    pub(super) history: Option<History>,
}

impl Actor {
    #[allow(clippy::too_many_arguments)]
    pub(super) fn new(
        shared: Arc<Shared>,
        world: World,
        pacing: Pacing,
        limits: SessionLimits,
        late_threshold: Duration,
        telemetry: Arc<Telemetry>,
        sinks: Vec<Box<dyn Sink>>,
        tracker: TaskTracker,
        history: Option<HistoryConfig>,
        command_seq: u64,
    ) -> Self {
        let obstacles = crate::wire::Obstacles::of(world.obstacles());
        let history = history.map(|h| History::new(h, &world, pacing, command_seq));
        Actor {
            shared,
            world,
            pacing,
            limits,
            late_threshold,
            telemetry,
            command_seq,
            event_seq: 0,
            timing: TimingWire::default(),
            step_nanos: 0,
            steps_timed: 0,
            links_counted: (0, 0),
            deadline: Instant::now(),
            wants: vec![None; sinks.len()],
            sinks,
            tracker,
            fault_next_tick: false,
            obstacles,
            history,
        }
    }

    pub(super) async fn run(mut self, mut rx: mpsc::Receiver<Request>, slot: Arc<Slot>) {
        let _leave = Leave(slot.clone());
        self.deadline = Instant::now() + self.pacing.period();
        let reason = loop {
            if self.shared.stopping() {
                break "stopped";
            }
            if self.pacing.paused {
                match rx.recv().await {
                    Some(Request { command: Command::Stop, .. }) => break "stopped",
                    Some(r) => self = self.handle(r).await,
                    None => break "dropped",
                }
            } else if self.pacing.unthrottled {
                // Step for a slice on a bulk-stepping thread, then take
                // every waiting command.
                self = background::run(move || {
                    let start = std::time::Instant::now();
                    while start.elapsed() < SLICE {
                        self.step_once();
                    }
                    self.offer(Moment::Slice);
                    self
                })
                .await;
                while let Ok(r) = rx.try_recv() {
                    self = self.handle(r).await;
                }
            } else {
                // Paced: the wheel ticks the actor until a command comes,
                // then gives it back between two ticks.
                slot.park(self);
                let r = tokio::select! {
                    biased;
                    _ = slot.failed.notified() => None,
                    r = rx.recv() => Some(r),
                };
                self = match slot.take() {
                    Ok(actor) => actor,
                    Err(panic) => std::panic::resume_unwind(panic),
                };
                match r {
                    Some(Some(Request { command: Command::Stop, .. })) => break "stopped",
                    Some(Some(r)) => self = self.handle(r).await,
                    Some(None) => break "dropped",
                    None => unreachable!("a failed tick leaves no actor to take back"),
                }
            }
        };
        self.end(reason);
    }

    /// When the next paced tick is due.
    pub(super) fn deadline(&self) -> Instant {
        self.deadline
    }

    /// One paced tick: account for lateness, step (which offers the state).
    pub(super) fn tick(&mut self) {
        if self.fault_next_tick {
            panic!("fault injected into session {}", self.shared.id);
        }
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
        self.telemetry.paced_vehicle_steps.add(self.world.len() as u64);
        self.step_once();
        self.deadline += period;
    }

    pub(super) fn step_once(&mut self) {
        let t = std::time::Instant::now();
        self.world.step();
        let e = t.elapsed();
        self.telemetry.step_time.observe(e.as_secs_f64());
        self.telemetry.ticks.inc();
        self.shared.set_clock(self.world.tick(), self.world.time());
        self.step_nanos += e.as_nanos();
        self.steps_timed += 1;
        if !self.world.events().is_empty() {
            self.sim_events();
        }
        if let Some(t) = self.world.link_totals() {
            let (sent, delivered) = self.links_counted;
            self.telemetry.link_messages_sent.add(t.sent.saturating_sub(sent));
            self.telemetry.link_messages_delivered.add(t.delivered.saturating_sub(delivered));
            self.links_counted = (t.sent, t.delivered);
        }
        if let Some(h) = &mut self.history {
            h.after_step(&self.world, self.pacing, self.command_seq);
        }
        self.offer(Moment::Step);
    }

    fn status(&self) -> SessionStatus {
        if self.pacing.paused {
            SessionStatus::Paused
        } else {
            SessionStatus::Running
        }
    }

    pub(super) fn offer(&mut self, moment: Moment) {
        self.offer_as(moment, self.status());
    }

    /// Asks every sink whether it wants this state; captures the world once
    /// for all that do (with forces if any wants them) and hands it over.
    fn offer_as(&mut self, moment: Moment, status: SessionStatus) {
        let offer = Offer { tick: self.world.tick(), command_seq: self.command_seq, pacing: self.pacing, moment };
        let mut taken = None;
        for (sink, want) in self.sinks.iter_mut().zip(self.wants.iter_mut()) {
            *want = sink.wants(&offer);
            if let Some(w) = want {
                *taken.get_or_insert(false) |= w.forces;
            }
        }
        let Some(forces) = taken else { return };
        if self.steps_timed > 0 {
            self.timing.step_time_mean_us = self.step_nanos as f64 / self.steps_timed as f64 / 1e3;
        }
        self.obstacles = self.obstacles.refreshed(self.world.obstacles());
        let published = Published {
            status,
            pacing: self.pacing,
            frame: Arc::new(StateFrame::capture(
                self.shared.id,
                &self.world,
                self.command_seq,
                self.pacing.paused,
                forces,
            )),
            obstacles: self.obstacles.clone(),
            timing: self.timing,
        };
        for (sink, want) in self.sinks.iter_mut().zip(&self.wants) {
            if want.is_some() {
                sink.state(&published);
            }
        }
    }

    fn set_leader(&mut self, mode: formation_core::LeaderMode, source: Source) -> Result<Applied, SessionError> {
        let wire = LeaderModeWire::from_core(&mode);
        self.world
            .set_leader_mode(mode)
            .map_err(|e| SessionError::invalid(format!("leader.{}", e.field), e.message))?;
        let a = self.applied();
        self.emit(source, EventWire::LeaderMode { mode: wire });
        Ok(a)
    }

    fn set_failure(
        &mut self,
        vehicle: usize,
        failure: Option<formation_core::Failure>,
        source: Source,
    ) -> Result<Applied, SessionError> {
        self.world.set_failure(vehicle, failure).map_err(|e| SessionError::invalid(e.field, e.message))?;
        self.count_failure(failure);
        let a = self.applied();
        self.emit(source, EventWire::FailureCommanded { vehicle, failure: failure.map(|f| f.name()) });
        Ok(a)
    }

    /// Counts a failure begun.
    fn count_failure(&self, f: Option<formation_core::Failure>) {
        if let Some(k) = f.and_then(|f| formation_core::Failure::ALL.iter().position(|x| *x == f)) {
            self.telemetry.failures[k].inc();
        }
    }

    fn sim_events(&mut self) {
        for e in self.world.events() {
            if let formation_core::SimEvent::VehicleFailure { failure, .. } = e {
                self.count_failure(*failure);
            }
        }
        if !self.sinks.iter().any(|s| s.wants_events()) {
            self.event_seq += self.world.events().len() as u64;
            return;
        }
        let events: Vec<EventWire> = self.world.events().iter().map(EventWire::from_step).collect();
        for e in events {
            self.emit(Source::Sim, e);
        }
    }

    pub(super) fn emit(&mut self, source: Source, event: EventWire) {
        self.emit_with(source, event, None);
    }

    /// [`Actor::emit`]; a command's event goes to the history too, with
    /// the pacing it leaves where the event does not say.
    pub(super) fn emit_with(&mut self, source: Source, event: EventWire, pacing: Option<Pacing>) {
        self.event_seq += 1;

        let logged = source != Source::Sim && self.history.is_some();
        if !logged && !self.sinks.iter().any(|s| s.wants_events()) {
            return;
        }
        // What happened in the last step took effect at its tick; commands
        // take effect at the next.
        let tick = if event.is_of_this_tick() { self.world.tick() } else { self.world.tick() + 1 };
        let msg = Arc::new(EventMessage {
            seq: self.event_seq,
            tick,
            sim_time: self.world.time(),
            source: source.name(),
            event,
        });
        if let Some(h) = self.history.as_mut().filter(|_| logged) {
            h.command(self.command_seq, msg.clone(), pacing);
        }
        for sink in self.sinks.iter_mut().filter(|s| s.wants_events()) {
            sink.event(&msg);
        }
    }

    fn end(&mut self, reason: &str) {
        self.offer_as(Moment::Change, SessionStatus::Ended);
        self.emit(Source::Sim, EventWire::SessionEnded { reason: reason.into() });
        for sink in self.sinks.drain(..) {
            if let Some(finish) = sink.finish() {
                self.tracker.spawn_blocking(finish);
            }
        }
        self.telemetry.sessions_ended.inc();
        tracing::info!(
            session = self.shared.id,
            tick = self.world.tick(),
            sim_time = self.world.time(),
            reason,
            "session ended"
        );
    }

    pub(super) fn applied(&mut self) -> Applied {
        self.command_seq += 1;
        Applied { tick: self.world.tick() + 1, command_seq: self.command_seq }
    }

    pub(super) fn answer<T>(&self, reply: Reply<T>, out: Result<T, SessionError>, source: Source) {
        self.shared.set_obstacles(self.world.obstacles().len());
        if let Err(e) = &out {
            self.telemetry.command_errors.inc();
            tracing::info!(session = self.shared.id, source = source.name(), error = %e, "command rejected");
        }
        let _ = reply.send(out);
    }

    /// Carries out a request; takes the actor and gives it back, since an
    /// advance moves it to a bulk-stepping thread.
    async fn handle(mut self, r: Request) -> Self {
        let Request { command, source } = r;
        if command.mutates() {
            match source {
                Source::Ws => self.telemetry.commands_ws.inc(),
                _ => self.telemetry.commands_http.inc(),
            }
        }
        match command {
            Command::SetLeader(mode, reply) => {
                let out = self.set_leader(mode, source);
                self.answer(reply, out, source);
            }
            Command::AddObstacle(id, shape, reply) => {
                let out = self.add_obstacle(id, shape, source);
                self.answer(reply, out, source);
            }
            Command::ReplaceObstacle(id, shape, reply) => {
                let out = self.world.replace_obstacle(id, shape).map_err(|e| obstacle_error("obstacle", e));
                let out = out
                    .map(|()| self.obstacle_changed(id, source, |obstacle| EventWire::ObstacleReplaced { obstacle }));
                self.answer(reply, out, source);
            }
            Command::MoveObstacle(id, by, reply) => {
                let out = self.world.translate_obstacle(id, by).map_err(|e| obstacle_error("by", e));
                let out =
                    out.map(|()| self.obstacle_changed(id, source, |obstacle| EventWire::ObstacleMoved { obstacle }));
                self.answer(reply, out, source);
            }
            Command::RemoveObstacle(id, reply) => {
                let out = self.world.remove_obstacle(id).map_err(|e| obstacle_error("id", e)).map(|_| {
                    let a = self.applied();
                    self.emit(source, EventWire::ObstacleRemoved { id: id.0 });
                    a
                });
                self.answer(reply, out, source);
            }
            Command::Failure(vehicle, failure, reply) => {
                let out = self.set_failure(vehicle, failure, source);
                self.answer(reply, out, source);
            }
            Command::Update(update, reply) => {
                let out = self.update(*update, source);
                self.answer(reply, out, source);
            }
            Command::Advance(order, reply) => {
                let (me, out) = self.advance(order, source).await;
                self = me;
                self.answer(reply, out, source);
            }
            Command::State(forces, reply) => {
                let frame =
                    StateFrame::capture(self.shared.id, &self.world, self.command_seq, self.pacing.paused, forces);
                let _ = reply.send(Ok(Box::new(frame)));
            }
            Command::Obstacles(reply) => {
                let _ = reply.send(Ok(crate::wire::obstacle_list(self.world.obstacles())));
            }
            Command::Leader(reply) => {
                let _ = reply.send(Ok((&self.world.leader()).into()));
            }
            Command::Describe(reply) => {
                let d = Described {
                    gains: GainsPatch::full(&self.world.params().gains),
                    leader_limits: LeaderLimitsPatch::full(&self.world.params().leader),
                    obstacles: crate::wire::obstacle_list(self.world.obstacles()),
                    leader: (&self.world.leader()).into(),
                    places: self.world.formation().shape().iter().map(|&p| p.into()).collect(),
                    event_seq: self.event_seq,
                    models: crate::wire::ModelsWire::of(&self.world),
                };
                let _ = reply.send(Ok(Box::new(d)));
            }
            Command::Past(tick, reply) => {
                let _ = reply.send(self.past(tick).map(Box::new));
            }
            Command::History(reply) => {
                let _ = reply.send(Ok(Box::new(self.history_wire())));
            }
            Command::Seek(tick, reply) => {
                let (me, out) = self.seek(tick, source).await;
                self = me;
                self.answer(reply, out, source);
            }
            // A paced session fails in its next tick, where a bug in
            // stepping would strike (on its wheel); any other at once.
            Command::Fault if self.pacing.paced() => self.fault_next_tick = true,
            Command::Fault => panic!("fault injected into session {}", self.shared.id),
            // The loop takes Stop; one that arrives in the middle of other
            // work has already set the stopping flag.
            Command::Stop => {}
        }
        self
    }

    /// After a change to obstacle `id`: the obstacle as it now is, in the
    /// answer and in the event.
    fn obstacle_changed(
        &mut self,
        id: ObstacleId,
        source: Source,
        event: fn(ObstacleWire) -> EventWire,
    ) -> (Applied, ObstacleWire) {
        let obstacle =
            ObstacleWire::from_shape(id, self.world.obstacles().get(id).expect("the obstacle was just changed"));
        let a = self.applied();
        self.emit(source, event(obstacle.clone()));
        (a, obstacle)
    }

    fn add_obstacle(
        &mut self,
        id: Option<ObstacleId>,
        shape: formation_core::ObstacleShape,
        source: Source,
    ) -> Result<(Applied, ObstacleWire), SessionError> {
        if self.world.obstacles().len() >= self.limits.max_obstacles {
            return Err(SessionError::limit(
                "obstacle",
                format!("the session already has the most obstacles allowed ({})", self.limits.max_obstacles),
            ));
        }
        let id = id.unwrap_or_else(|| self.world.obstacles().next_free_id());
        self.world.add_obstacle(id, shape).map_err(|e| obstacle_error("obstacle", e))?;
        Ok(self.obstacle_changed(id, source, |obstacle| EventWire::ObstacleAdded { obstacle }))
    }

    /// Validates every part of an update, then applies them all.
    fn update(&mut self, u: Update, source: Source) -> Result<Applied, SessionError> {
        let mut pacing = self.pacing;
        pacing.rate_hz = u.rate_hz.unwrap_or(pacing.rate_hz);
        pacing.real_time_factor = u.real_time_factor.unwrap_or(pacing.real_time_factor);
        pacing.unthrottled = u.unthrottled.unwrap_or(pacing.unthrottled);
        pacing.paused = u.paused.unwrap_or(pacing.paused);
        let gains = u.gains.map(|g| g.apply(self.world.params().gains));
        if let Some(g) = &gains {
            g.validate().map_err(|e| SessionError::invalid(e.field, e.message))?;
        }
        let limits = u.leader_limits.map(|l| l.apply(self.world.params().leader));
        if let Some(l) = &limits {
            l.validate().map_err(|e| SessionError::invalid(e.field, e.message))?;
        }
        if pacing.rate_hz != self.pacing.rate_hz {
            let dt = 1.0 / pacing.rate_hz;
            if !(dt.is_finite() && dt > 0.0 && dt <= 10.0) {
                return Err(SessionError::invalid(
                    "rate_hz",
                    format!("gives a step of {dt} s; it must be above 0 and at most 10 s"),
                ));
            }
        }
        // Everything is valid; nothing below can fail.
        if let Some(g) = gains {
            self.world.set_gains(g).expect("validated");
        }
        if let Some(l) = limits {
            self.world.set_leader_limits(l).expect("validated");
        }
        // Checked when the update was made.
        if let Some(c) = u.comm {
            self.world.set_comm(c).expect("validated");
        }
        if let Some(s) = u.sensing {
            self.world.set_sensing(s).expect("validated");
        }
        if let Some(a) = u.actuation {
            self.world.set_actuation(a).expect("validated");
        }
        if pacing.rate_hz != self.pacing.rate_hz {
            self.world.set_dt(1.0 / pacing.rate_hz).expect("validated");
        }
        if let Some(n) = &u.name {
            self.shared.set_name(n.clone());
        }
        let was_paused = self.pacing.paused;
        if pacing != self.pacing {
            self.pacing = pacing;
            self.deadline = Instant::now() + pacing.period();
        }
        let a = self.applied();
        let patch = SessionPatch {
            name: u.name,
            rate_hz: u.rate_hz,
            real_time_factor: u.real_time_factor,
            unthrottled: u.unthrottled,
            paused: u.paused,
            gains: u.gains.map(GainsPatch::from),
            leader_limits: u.leader_limits.map(LeaderLimitsPatch::from),
            comm: u.comm.map(|c| c.as_ref().map(crate::wire::CommWire::from_core)),
            sensing: u.sensing.map(|c| c.as_ref().map(crate::wire::SensingWire::from_core)),
            actuation: u.actuation.map(|c| c.as_ref().map(crate::wire::ActuationWire::from_core)),
        };
        self.emit(source, EventWire::Settings { patch: Box::new(patch) });
        match (was_paused, self.pacing.paused) {
            (false, true) => self.emit(source, EventWire::Paused),
            (true, false) => self.emit(source, EventWire::Resumed),
            _ => {}
        }
        self.offer(Moment::Change);
        Ok(a)
    }
}

/// A core refusal of an obstacle command, its field under `field`.
pub fn obstacle_error(field: &str, e: ObstacleError) -> SessionError {
    match e {
        ObstacleError::Invalid { field: f, message } => SessionError::invalid(format!("{field}.{f}"), message),
        ObstacleError::DuplicateId(id) => SessionError::ObstacleExists { field: format!("{field}.id"), id: id.0 },
        ObstacleError::UnknownId(id) => SessionError::ObstacleNotFound(id.0),
    }
}

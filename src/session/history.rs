//! A session's past: a copy of its world (a *keyframe*) every so many
//! ticks and the commands it took, within a memory budget of its own and
//! one shared by every session of the server. A past state is the
//! keyframe at or before it, stepped on with the logged commands: bit for
//! bit what the session had, since a copy of a world steps on exactly as
//! the original does and a command applied again does what it did.
//!
//! When a budget is full the oldest keyframes go first: thinned while the
//! keyframes around them stay at most [`MAX_GAP`] intervals apart, then
//! dropped, which moves the horizon on (and the commands before it go
//! too). A session always keeps its newest keyframe.

use std::collections::VecDeque;
use std::mem::size_of;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;

use formation_core::World;

use super::{Pacing, SessionError};
use crate::wire::{self, EventMessage, EventWire, HistoryWire, KeyframeWire};

/// Keyframes are this many vehicle-steps apart, so that a past state
/// costs at most about this many (or [`MAX_GAP`] times as many where the
/// oldest keyframes were thinned) to compute.
const KEYFRAME_VEHICLE_STEPS: u64 = 250_000;
/// And never more than this many ticks apart, however small the world.
const MAX_KEYFRAME_EVERY: u64 = 2_000;
/// Thinning keeps neighbouring keyframes at most this many intervals apart.
pub const MAX_GAP: u64 = 3;

/// Ticks between keyframes for a world of `vehicles`.
pub fn keyframe_every(vehicles: usize) -> u64 {
    (KEYFRAME_VEHICLE_STEPS / vehicles.max(1) as u64).clamp(1, MAX_KEYFRAME_EVERY)
}

/// The memory all sessions' histories share, and what they hold of it.
#[derive(Debug, Default)]
pub struct HistoryBudget {
    limit: usize,
    used: AtomicUsize,
    /// Keyframes removed over all sessions, for the metrics.
    pub thinned: AtomicU64,
    pub dropped: AtomicU64,
}

impl HistoryBudget {
    pub fn new(limit: usize) -> Self {
        HistoryBudget { limit, ..HistoryBudget::default() }
    }

    pub fn limit(&self) -> usize {
        self.limit
    }

    pub fn used(&self) -> usize {
        self.used.load(Ordering::Relaxed)
    }

    fn full(&self) -> bool {
        self.used() > self.limit
    }

    /// The histories' memory and removals, in Prometheus' text format.
    pub fn render(&self, out: &mut String) {
        use std::fmt::Write;
        let thinned = self.thinned.load(Ordering::Relaxed);
        let dropped = self.dropped.load(Ordering::Relaxed);
        let _ = write!(
            out,
            "# HELP formation_history_bytes What all sessions' pasts (keyframes and commands) hold.\n\
             # TYPE formation_history_bytes gauge\nformation_history_bytes {}\n\
             # HELP formation_history_budget_bytes What they may hold together (--history-total-mib).\n\
             # TYPE formation_history_budget_bytes gauge\nformation_history_budget_bytes {}\n\
             # HELP formation_history_keyframes_removed_total Keyframes removed to stay within the budgets, by how.\n\
             # TYPE formation_history_keyframes_removed_total counter\n\
             formation_history_keyframes_removed_total{{how=\"thinned\"}} {thinned}\n\
             formation_history_keyframes_removed_total{{how=\"dropped\"}} {dropped}\n",
            self.used(),
            self.limit,
        );
    }
}

/// How a session keeps its past: its own budget and the server's.
#[derive(Debug, Clone)]
pub struct HistoryConfig {
    pub session_bytes: usize,
    pub budget: Arc<HistoryBudget>,
}

#[derive(Clone)]
struct Keyframe {
    world: World,
    pacing: Pacing,
    command_seq: u64,
    /// The number of the first command logged after it.
    next_logged: u64,
    bytes: usize,
}

/// A command the session took, as the event it made.
#[derive(Clone)]
struct Logged {
    /// Numbers the log's entries from 0, in the order they were logged.
    n: u64,
    /// The session's command count once it was applied.
    command_seq: u64,
    message: Arc<EventMessage>,
    /// The pacing the session went on with, where the event does not say
    /// (a seek keeps the pacing it found).
    pacing: Option<Pacing>,
    bytes: usize,
}

impl Logged {
    fn new(n: u64, command_seq: u64, message: Arc<EventMessage>, pacing: Option<Pacing>) -> Self {
        let points = match &message.event {
            EventWire::ObstacleAdded { obstacle }
            | EventWire::ObstacleReplaced { obstacle }
            | EventWire::ObstacleMoved { obstacle } => obstacle.vertex_count(),
            EventWire::LeaderMode { mode } => mode.waypoint_count(),
            EventWire::Settings { patch } => patch.name.as_ref().map_or(0, |n| n.len() / 16 + 1) + 8,
            _ => 0,
        };
        let bytes = size_of::<Logged>() + size_of::<EventMessage>() + points * size_of::<wire::V2>();
        Logged { n, command_seq, message, pacing, bytes }
    }
}

/// A session's keyframes and command log.
pub(super) struct History {
    config: HistoryConfig,
    every: u64,
    /// Ascending ticks; never empty.
    keyframes: VecDeque<Keyframe>,
    /// Ascending ticks; only commands after the oldest keyframe.
    log: VecDeque<Logged>,
    /// How many commands were ever logged: the next one's number.
    logged: u64,
    bytes: usize,
    thinned: u64,
    dropped: u64,
}

impl History {
    /// A history that starts with `world` as it is now.
    pub(super) fn new(config: HistoryConfig, world: &World, pacing: Pacing, command_seq: u64) -> Self {
        let mut h = History {
            every: keyframe_every(world.len()),
            config,
            keyframes: VecDeque::new(),
            log: VecDeque::new(),
            logged: 0,
            bytes: 0,
            thinned: 0,
            dropped: 0,
        };
        h.keep(world, pacing, command_seq);
        h
    }

    fn newest(&self) -> &Keyframe {
        self.keyframes.back().expect("a history always has a keyframe")
    }

    fn oldest(&self) -> &Keyframe {
        self.keyframes.front().expect("a history always has a keyframe")
    }

    /// The oldest tick whose state can be had.
    pub(super) fn first_tick(&self) -> u64 {
        self.oldest().world.tick()
    }

    fn add_bytes(&mut self, n: usize) {
        self.bytes += n;
        self.config.budget.used.fetch_add(n, Ordering::Relaxed);
    }

    fn sub_bytes(&mut self, n: usize) {
        self.bytes -= n;
        self.config.budget.used.fetch_sub(n, Ordering::Relaxed);
    }

    fn keep(&mut self, world: &World, pacing: Pacing, command_seq: u64) {
        let bytes = size_of::<Keyframe>() + world.heap_bytes();
        self.add_bytes(bytes);
        let next_logged = self.logged;
        self.keyframes.push_back(Keyframe { world: world.clone(), pacing, command_seq, next_logged, bytes });
    }

    /// After each step: keeps a keyframe when one is due, and makes room.
    pub(super) fn after_step(&mut self, world: &World, pacing: Pacing, command_seq: u64) {
        let tick = world.tick();
        let over = self.over_budget();
        if (tick.is_multiple_of(self.every) || (over && self.keyframes.len() == 1)) && self.newest().world.tick() < tick
        {
            self.keep(world, pacing, command_seq);
        }
        if over || self.over_budget() {
            self.make_room();
        }
    }

    /// A command the session just applied, as the event it made.
    /// `pacing` is the session's after it, where the event does not say.
    pub(super) fn command(&mut self, command_seq: u64, message: Arc<EventMessage>, pacing: Option<Pacing>) {
        let logged = Logged::new(self.logged, command_seq, message, pacing);
        self.logged += 1;
        self.add_bytes(logged.bytes);
        self.log.push_back(logged);
    }

    fn over_budget(&self) -> bool {
        self.bytes > self.config.session_bytes || self.config.budget.full()
    }

    /// Thins or drops the oldest keyframes until the budgets hold, or only
    /// the newest is left.
    fn make_room(&mut self) {
        while self.over_budget() && self.keyframes.len() > 1 {
            let limit = MAX_GAP * self.every;
            let tick = |k: &Keyframe| k.world.tick();
            let thin = (1..self.keyframes.len() - 1)
                .find(|&i| tick(&self.keyframes[i + 1]) - tick(&self.keyframes[i - 1]) <= limit);
            if let Some(i) = thin {
                let k = self.keyframes.remove(i).expect("in range");
                self.sub_bytes(k.bytes);
                self.thinned += 1;
                self.config.budget.thinned.fetch_add(1, Ordering::Relaxed);
            } else {
                let k = self.keyframes.pop_front().expect("more than one");
                self.sub_bytes(k.bytes);
                self.dropped += 1;
                self.config.budget.dropped.fetch_add(1, Ordering::Relaxed);
                // The commands before the new oldest keyframe are in it.
                let first = self.oldest().next_logged;
                while self.log.front().is_some_and(|l| l.n < first) {
                    let l = self.log.pop_front().expect("just seen");
                    self.sub_bytes(l.bytes);
                }
            }
        }
    }

    /// What it takes to compute the state of `tick` (the latest being
    /// `now`): a copy of the keyframe at or before it and the commands
    /// between them. Cheap; [`Past::run`] does the stepping.
    pub(super) fn past(&self, tick: u64, now: u64) -> Result<Past, SessionError> {
        if tick > now {
            return Err(SessionError::invalid(
                "tick",
                format!("{tick} is in the future; the session is at tick {now}"),
            ));
        }
        let first = self.first_tick();
        if tick < first {
            return Err(SessionError::invalid(
                "tick",
                format!("{tick} is before the session's history begins (tick {first}; GET .../history)"),
            ));
        }
        let at = self.keyframes.partition_point(|k| k.world.tick() <= tick) - 1;
        let k = &self.keyframes[at];
        // Those logged after the keyframe was taken: an advance's end can be
        // of the keyframe's own tick.
        let commands = self.log.iter().filter(|l| l.n >= k.next_logged && l.message.tick <= tick).cloned().collect();
        Ok(Past { world: k.world.clone(), pacing: k.pacing, command_seq: k.command_seq, commands, tick })
    }

    /// Forgets everything after `tick` (a seek back to it): the keyframes
    /// after it and the commands that took effect after it. Returns how
    /// many commands went.
    pub(super) fn truncate(&mut self, tick: u64) -> u64 {
        while self.keyframes.len() > 1 && self.newest().world.tick() > tick {
            let k = self.keyframes.pop_back().expect("more than one");
            self.sub_bytes(k.bytes);
        }
        let mut dropped = 0;
        let mut last = None;
        while self.log.back().is_some_and(|l| l.message.tick > tick) {
            let l = self.log.pop_back().expect("just seen");
            self.sub_bytes(l.bytes);
            // A command made one or more events in a row.
            if last != Some(l.command_seq) {
                dropped += 1;
                last = Some(l.command_seq);
            }
        }
        dropped
    }

    pub(super) fn wire(&self, world: &World) -> HistoryWire {
        HistoryWire {
            enabled: true,
            first_tick: self.first_tick(),
            first_time: self.oldest().world.time(),
            last_tick: world.tick(),
            last_time: world.time(),
            keyframe_every: self.every,
            keyframes: self
                .keyframes
                .iter()
                .map(|k| KeyframeWire { tick: k.world.tick(), sim_time: k.world.time() })
                .collect(),
            bytes: self.bytes as u64,
            budget_bytes: self.config.session_bytes as u64,
            keyframes_thinned: self.thinned,
            keyframes_dropped: self.dropped,
            commands: self.log.iter().map(|l| (*l.message).clone()).collect(),
        }
    }
}

impl Drop for History {
    fn drop(&mut self) {
        self.config.budget.used.fetch_sub(self.bytes, Ordering::Relaxed);
    }
}

/// The way to one past state: a keyframe's world and what came after it.
pub struct Past {
    world: World,
    pacing: Pacing,
    command_seq: u64,
    commands: Vec<Logged>,
    tick: u64,
}

/// A past state reached: the world then, its pacing and command count.
pub struct Reached {
    pub world: World,
    pub pacing: Pacing,
    pub command_seq: u64,
}

impl Past {
    /// Steps the keyframe's world on to the tick asked for, applying each
    /// logged command before the step that first showed it. Up to
    /// [`MAX_GAP`] intervals of steps; run it off the async runtime.
    ///
    /// # Errors
    ///
    /// A logged command the world refuses now, which means the log and the
    /// keyframe disagree: a bug, reported rather than hidden.
    pub fn run(self) -> Result<Reached, SessionError> {
        let Past { mut world, mut pacing, mut command_seq, commands, tick } = self;
        let mut rate = pacing.rate_hz;
        let mut next = commands.iter().peekable();
        loop {
            // What belongs to this tick (an advance's end), and the commands
            // the next step is the first to show, unless this is the tick.
            let upto = if world.tick() < tick { world.tick() + 1 } else { tick };
            while let Some(l) = next.next_if(|l| l.message.tick <= upto) {
                wire::apply_command(&mut world, &mut rate, &l.message.event)
                    .map_err(|e| SessionError::NotRunning(format!("the history could not be stepped through: {e}")))?;
                if let Some(p) = l.pacing {
                    (pacing.real_time_factor, pacing.unthrottled, pacing.paused) =
                        (p.real_time_factor, p.unthrottled, p.paused);
                }
                if let EventWire::Settings { patch } = &l.message.event {
                    pacing.real_time_factor = patch.real_time_factor.unwrap_or(pacing.real_time_factor);
                    pacing.unthrottled = patch.unthrottled.unwrap_or(pacing.unthrottled);
                    pacing.paused = patch.paused.unwrap_or(pacing.paused);
                }
                command_seq = l.command_seq;
            }
            if world.tick() >= tick {
                break;
            }
            world.step();
        }
        pacing.rate_hz = rate;
        Ok(Reached { world, pacing, command_seq })
    }
}

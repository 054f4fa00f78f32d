//! What every holder of a session shares with its actor: its identity,
//! the command channel, the clock and obstacle count the actor keeps up
//! to date for readers that take no lock, and how it stopped.

use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::Mutex;

use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use super::command::Request;
use crate::wire::SessionSpec;

/// One session's shared state, behind an `Arc` in every handle and in
/// its actor.
pub(super) struct Shared {
    pub(super) id: u64,
    pub(super) name: Mutex<Option<String>>,
    pub(super) preset: Option<String>,
    pub(super) created_at_ms: u64,
    /// The complete spec the session was created from.
    pub(super) spec: SessionSpec,
    pub(super) vehicles: usize,
    pub(super) commands: mpsc::Sender<Request>,
    /// The latest tick and sim time (f64 bits), updated every tick.
    pub(super) tick: AtomicU64,
    pub(super) sim_time_bits: AtomicU64,
    /// Obstacles now, updated before each command is answered.
    pub(super) obstacles: AtomicUsize,
    pub(super) cancel: CancellationToken,
    /// Set once the token fires; the session checks it between steps, so
    /// that a tick costs no lock on the token.
    pub(super) stopping: AtomicBool,
    /// Why the task failed, once it has.
    pub(super) failure: Mutex<Option<String>>,
}

impl Shared {
    pub(super) fn set_clock(&self, tick: u64, sim_time: f64) {
        self.tick.store(tick, Ordering::Release);
        self.sim_time_bits.store(sim_time.to_bits(), Ordering::Release);
    }

    pub(super) fn set_obstacles(&self, n: usize) {
        self.obstacles.store(n, Ordering::Release);
    }

    pub(super) fn stopping(&self) -> bool {
        self.stopping.load(Ordering::Acquire)
    }

    pub(super) fn set_name(&self, name: String) {
        *self.name.lock().expect("the name lock is never poisoned") = Some(name);
    }
}

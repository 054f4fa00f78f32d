//! Paced ticking in batches: a few wheel tasks, one per runtime worker,
//! each holding the paced sessions placed on it and waking once for every
//! session due at that moment, instead of a timer and a task wake-up per
//! session and tick. A session's own task keeps its commands: while it
//! waits for one, its actor is parked in a [`Slot`] that the wheel ticks;
//! when one comes, the task takes the actor back (between ticks), carries
//! the command out and parks it again, so a command still takes effect at
//! the next tick. Paused, unthrottled and advancing sessions are not on a
//! wheel at all.
//!
//! A wheel keeps its slots in a heap by due time, so that a wake-up
//! touches only the sessions due then (a scan of every slot at every
//! wake-up was a sixth of the ticking's time at 1,000 sessions). The heap's
//! entries are hints: a slot's own `due` is the truth, and an entry whose
//! generation is not its slot's latest is stale and dropped when it comes
//! up.
//!
//! A panic in a tick is caught here, for that session alone: the actor is
//! dropped, the payload left in its slot, and the session's task woken to
//! re-raise it, so that its supervisor reports the failure as it would any
//! other.

use std::any::Any;
use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use tokio::sync::Notify;
use tokio::time::Instant;

use super::actor::Actor;

/// Where a `due` of "not on the wheel now" is written.
const NOT_DUE: u64 = u64::MAX;

/// One session's place on a wheel.
pub(super) struct Slot {
    /// The actor while its task waits for a command; `None` while the
    /// task has it.
    actor: Mutex<Option<Actor>>,
    /// When its next tick is due, nanoseconds after the wheel's epoch, or
    /// `NOT_DUE` while the actor is not parked.
    due: AtomicU64,
    /// Set when the session has left for good; the wheel drops the slot.
    left: AtomicBool,
    /// The generation of the slot's latest heap entry; only the wheel's
    /// task writes it.
    generation: AtomicU64,
    /// A tick's panic, for the session's task to re-raise.
    panic: Mutex<Option<Box<dyn Any + Send>>>,
    pub(super) failed: Notify,
    wheel: Arc<Wheel>,
}

/// The wheels of one registry's sessions.
#[derive(Default)]
pub struct Wheels {
    wheels: Mutex<Vec<Arc<Wheel>>>,
    next: AtomicUsize,
}

struct Wheel {
    epoch: Instant,
    /// Slots parked since the wheel last woke.
    incoming: Mutex<Vec<Arc<Slot>>>,
    wake: Notify,
}

impl Wheels {
    /// A slot for a new session on the next wheel in turn, starting the
    /// wheels (one per runtime worker) on first use. Must be called within
    /// the runtime.
    pub(super) fn place(&self) -> Arc<Slot> {
        let wheel = {
            let mut wheels = self.wheels.lock().expect("the wheel list is never poisoned");
            if wheels.is_empty() {
                let n = tokio::runtime::Handle::current().metrics().num_workers().max(1);
                for _ in 0..n {
                    let w = Arc::new(Wheel {
                        epoch: Instant::now(),
                        incoming: Mutex::new(Vec::new()),
                        wake: Notify::new(),
                    });
                    tokio::spawn(run(w.clone()));
                    wheels.push(w);
                }
            }
            wheels[self.next.fetch_add(1, Ordering::Relaxed) % wheels.len()].clone()
        };
        Arc::new(Slot {
            actor: Mutex::new(None),
            due: AtomicU64::new(NOT_DUE),
            left: AtomicBool::new(false),
            generation: AtomicU64::new(0),
            panic: Mutex::new(None),
            failed: Notify::new(),
            wheel,
        })
    }
}

impl Slot {
    /// Hands the actor to the wheel until [`Slot::take`].
    pub(super) fn park(self: &Arc<Self>, actor: Actor) {
        let due = actor.deadline().saturating_duration_since(self.wheel.epoch).as_nanos() as u64;
        *self.lock() = Some(actor);
        self.due.store(due, Ordering::Release);
        self.wheel.incoming.lock().expect("the incoming list is never poisoned").push(self.clone());
        self.wheel.wake.notify_one();
    }

    /// Takes the actor back from the wheel (after the tick in progress, if
    /// any); `Err` with the payload if a tick panicked.
    pub(super) fn take(&self) -> Result<Actor, Box<dyn Any + Send>> {
        self.due.store(NOT_DUE, Ordering::Release);
        match self.lock().take() {
            Some(a) => Ok(a),
            None => Err(self
                .panic
                .lock()
                .expect("the panic slot is never poisoned")
                .take()
                .unwrap_or_else(|| Box::new("the session's tick failed"))),
        }
    }

    /// The session is gone; the wheel forgets the slot.
    pub(super) fn leave(&self) {
        self.due.store(NOT_DUE, Ordering::Release);
        self.left.store(true, Ordering::Release);
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Option<Actor>> {
        // A tick's panic is caught inside the guard, so the lock is never
        // poisoned; take it anyway rather than fail a second time.
        self.actor.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Ticks the parked actor if it is due by `now`; returns when it is due
    /// next (`NOT_DUE` if it is not parked).
    fn tick_if_due(&self, now: u64, epoch: Instant) -> u64 {
        let due = self.due.load(Ordering::Acquire);
        if due > now {
            return due;
        }
        let mut guard = self.lock();
        let Some(actor) = guard.as_mut() else { return NOT_DUE };
        match std::panic::catch_unwind(AssertUnwindSafe(|| actor.tick())) {
            Ok(()) => {
                let next = actor.deadline().saturating_duration_since(epoch).as_nanos() as u64;
                // The task takes the actor only under the lock held here.
                self.due.store(next, Ordering::Release);
                next
            }
            Err(payload) => {
                *guard = None;
                self.due.store(NOT_DUE, Ordering::Release);
                *self.panic.lock().expect("the panic slot is never poisoned") = Some(payload);
                self.failed.notify_one();
                NOT_DUE
            }
        }
    }
}

/// A slot's place in its wheel's heap: when it was due as the wheel last
/// saw it, and the generation of that sighting.
struct Entry {
    due: u64,
    generation: u64,
    slot: Arc<Slot>,
}

impl Entry {
    /// Whether this is its slot's latest entry and the slot is still live.
    fn current(&self) -> bool {
        self.generation == self.slot.generation.load(Ordering::Relaxed) && !self.slot.left.load(Ordering::Acquire)
    }
}

impl PartialEq for Entry {
    fn eq(&self, other: &Self) -> bool {
        self.due == other.due
    }
}
impl Eq for Entry {}
impl PartialOrd for Entry {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Entry {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.due.cmp(&other.due)
    }
}

/// A wheel's task: tick whatever is due, sleep until the next, wake early
/// for a newly parked session. It holds nothing but the slots of live
/// sessions (and, for at most a period, stale entries of them) and lasts
/// as long as the runtime.
async fn run(wheel: Arc<Wheel>) {
    let mut heap: BinaryHeap<Reverse<Entry>> = BinaryHeap::new();
    let mut parked: Vec<Arc<Slot>> = Vec::new();
    // Stale entries wait for their due time to be dropped; a slow session
    // sent many commands could pile them up, so past this size the heap
    // keeps only the current ones.
    let mut compact_at = 1024;
    let epoch = wheel.epoch;
    let since_epoch = || Instant::now().saturating_duration_since(epoch).as_nanos() as u64;
    let sleep = tokio::time::sleep(std::time::Duration::from_secs(3600));
    tokio::pin!(sleep);
    loop {
        std::mem::swap(&mut parked, &mut wheel.incoming.lock().expect("the incoming list is never poisoned"));
        for slot in parked.drain(..) {
            // A newer sighting makes the slot's older entries stale.
            let generation = slot.generation.load(Ordering::Relaxed) + 1;
            slot.generation.store(generation, Ordering::Relaxed);
            let due = slot.due.load(Ordering::Acquire);
            if due != NOT_DUE {
                heap.push(Reverse(Entry { due, generation, slot }));
            }
        }
        if heap.len() > compact_at {
            heap.retain(|e| e.0.current());
            compact_at = (2 * heap.len()).max(1024);
        }
        let now = since_epoch();
        while heap.peek().is_some_and(|e| e.0.due <= now) {
            let Reverse(mut e) = heap.pop().expect("peeked");
            if !e.current() {
                continue;
            }
            // Not parked (its task has the actor, and parks it again
            // through `incoming`) or failed: the slot leaves the heap.
            e.due = e.slot.tick_if_due(now, epoch);
            if e.due != NOT_DUE {
                heap.push(Reverse(e));
            }
        }
        let next = heap.peek().map_or(NOT_DUE, |e| e.0.due);
        if next <= since_epoch() {
            // Something fell due while the others ticked: let the rest of
            // the runtime run, then tick it.
            tokio::task::yield_now().await;
            continue;
        }
        let wake = wheel.wake.notified();
        if next == NOT_DUE {
            wake.await;
        } else {
            sleep.as_mut().reset(epoch + std::time::Duration::from_nanos(next));
            tokio::select! {
                _ = &mut sleep => {}
                _ = wake => {}
            }
        }
    }
}

/// Takes a session off its wheel when its task ends, however it ends.
pub(super) struct Leave(pub Arc<Slot>);

impl Drop for Leave {
    fn drop(&mut self) {
        self.0.leave();
    }
}

//! Each session's command log in JetStream, which is what lets another
//! node restore it: the spec (logged at creation, its sequence number the
//! session's id) and then every command as the session took it, on
//! `formation.log.<id>`, each entry `{"seq", "tick", "event"}` with the
//! event as the session's own event stream and recordings carry it.
//!
//! A session's [`JournalSink`] never waits: it hands entries to the node's
//! one writer task through a bounded queue. The writer publishes them in
//! order (many in flight, each with a `Nats-Msg-Id` so that a retry after
//! a lost ack is not logged twice) and keeps retrying while NATS is away.
//! Twice a second the sink also marks the tick the session has reached;
//! the writer takes a mark as *durable* only once every command before it
//! is acknowledged, and the node publishes its sessions' durable ticks
//! (`formation_ticks`), so that a restore never runs past a command it
//! has not got.
//!
//! A session whose log falls too far behind (NATS away for long, with
//! many commands) is marked lost rather than kept in memory without
//! bound: it runs on here, but can no longer be restored elsewhere.

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use async_nats::jetstream;
use bytes::Bytes;
use tokio::sync::{mpsc, oneshot};

use crate::session::{Moment, Offer, Published, Sink, Want};
use crate::telemetry::Counter;
use crate::wire::EventMessage;

/// How often a session's reached tick is marked.
pub const MARK_EVERY: Duration = Duration::from_millis(250);
/// The most entries a node's sinks may have queued for the writer.
const QUEUE: usize = 65_536;
/// The most unacknowledged commands one session's log may hold.
pub const MAX_BEHIND: usize = 4_096;
/// Entries in flight at once.
const IN_FLIGHT: usize = 256;

/// The kinds of event that are commands: what a restore applies, and
/// what tells it the session's pacing and how far it went.
pub const COMMAND_KINDS: [&str; 11] = [
    "obstacle_added",
    "obstacle_replaced",
    "obstacle_moved",
    "obstacle_removed",
    "leader_mode",
    "settings",
    "paused",
    "resumed",
    "advanced",
    "failure_commanded",
    SEEK_KIND,
];
/// A seek: a restore carries it out on the commands before it.
pub const SEEK_KIND: &str = "seeked";
/// The kinds that end a session for good; one logged means it is not
/// restored. Only a failure is logged so (a deletion purges the log).
pub const END_KINDS: [&str; 1] = ["session_failed"];

/// The subject of session `id`'s log.
pub fn subject(id: u64) -> String {
    format!("formation.log.{id}")
}

enum Item {
    Entry {
        id: u64,
        seq: u64,
        body: Bytes,
    },
    Mark {
        id: u64,
        tick: u64,
    },
    Flush {
        id: u64,
        done: oneshot::Sender<bool>,
    },
    /// The session ended here: once its queue is empty its state goes.
    Forget {
        id: u64,
    },
}

#[derive(Default)]
pub struct JournalStats {
    pub entries: Counter,
    pub publish_failures: Counter,
    pub lost: Counter,
}

impl JournalStats {
    pub fn render(&self, out: &mut String) {
        use std::fmt::Write;
        for (name, help, c) in [
            ("formation_cluster_log_entries_total", "Commands logged for restores.", &self.entries),
            (
                "formation_cluster_log_publish_failures_total",
                "Attempts to log commands that NATS did not take (retried).",
                &self.publish_failures,
            ),
            (
                "formation_cluster_log_lost_total",
                "Sessions whose log fell behind for good: they run on but can no longer be restored elsewhere.",
                &self.lost,
            ),
        ] {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} counter\n{name} {}", c.get());
        }
    }
}

/// The node's journal: the writer task and what the sinks share with it.
#[derive(Clone)]
pub struct Journal {
    tx: mpsc::Sender<Item>,
    /// Each session's durable tick, for the node's `formation_ticks` record.
    durable: Arc<Mutex<HashMap<u64, u64>>>,
    pub stats: Arc<JournalStats>,
}

impl Journal {
    pub fn start(js: jetstream::Context) -> Journal {
        let (tx, rx) = mpsc::channel(QUEUE);
        let durable = Arc::new(Mutex::new(HashMap::new()));
        let stats = Arc::new(JournalStats::default());
        tokio::spawn(
            Writer {
                js,
                rx,
                logs: HashMap::new(),
                durable: durable.clone(),
                stats: stats.clone(),
                order: VecDeque::new(),
            }
            .run(),
        );
        Journal { tx, durable, stats }
    }

    /// A sink for session `id`, whose next entry is number `next_seq`.
    pub fn sink(&self, id: u64, next_seq: u64) -> Box<dyn Sink> {
        Box::new(JournalSink {
            id,
            seq: Arc::new(std::sync::atomic::AtomicU64::new(next_seq)),
            tx: self.tx.clone(),
            last_mark: None,
            lost: false,
            stats: self.stats.clone(),
        })
    }

    /// Every session's durable tick.
    pub fn durable_ticks(&self) -> Vec<(u64, u64)> {
        let mut v: Vec<(u64, u64)> =
            self.durable.lock().expect("the durable ticks are never poisoned").iter().map(|(k, v)| (*k, *v)).collect();
        v.sort_unstable();
        v
    }

    /// Resolves once everything session `id` logged so far is in
    /// JetStream: true, or false when it could not be (lost, or the
    /// writer is gone).
    pub async fn flush(&self, id: u64) -> bool {
        let (done, wait) = oneshot::channel();
        if self.tx.send(Item::Flush { id, done }).await.is_err() {
            return false;
        }
        wait.await.unwrap_or(false)
    }
}

struct JournalSink {
    id: u64,
    /// The next entry's number; shared with the failure hook.
    seq: Arc<std::sync::atomic::AtomicU64>,
    tx: mpsc::Sender<Item>,
    last_mark: Option<(Instant, u64)>,
    lost: bool,
    stats: Arc<JournalStats>,
}

impl JournalSink {
    fn send(&mut self, item: Item) {
        if self.lost {
            return;
        }
        if self.tx.try_send(item).is_err() {
            self.lose();
        }
    }

    fn lose(&mut self) {
        if !self.lost {
            self.lost = true;
            self.stats.lost.inc();
            tracing::error!(
                session = self.id,
                "the session's log fell behind; it runs on here but cannot be restored elsewhere"
            );
        }
    }
}

impl Sink for JournalSink {
    fn wants(&mut self, offer: &Offer) -> Option<Want> {
        let due = match self.last_mark {
            None => true,
            Some((_, tick)) if tick == offer.tick => false,
            // Back (a seek): where it is now is the mark.
            Some((_, tick)) if offer.tick < tick => true,
            // A paced step counts its ticks (a quarter second's worth at
            // its tick rate), so that no clock is read on a tick's path.
            Some((_, tick)) if offer.moment == Moment::Step && offer.pacing.paced() => {
                let every = (offer.pacing.tick_rate_hz() * MARK_EVERY.as_secs_f64()).ceil().max(1.0) as u64;
                offer.tick >= tick.saturating_add(every)
            }
            Some((at, _)) => at.elapsed() >= MARK_EVERY,
        };
        if due {
            self.last_mark = Some((Instant::now(), offer.tick));
            self.send(Item::Mark { id: self.id, tick: offer.tick });
        }
        None
    }

    fn state(&mut self, _state: &Published) {}

    fn wants_events(&self) -> bool {
        !self.lost
    }

    fn event(&mut self, e: &Arc<EventMessage>) {
        // Commands only: what a step reports is computed again by a
        // replay, and an end here (a deletion, a handover, a shutdown) is
        // not the session's end elsewhere.
        if e.source == "sim" {
            return;
        }
        let value = serde_json::to_value(&e.event).expect("events serialise");
        if !COMMAND_KINDS.contains(&value["kind"].as_str().unwrap_or("")) {
            return;
        }
        let seq = self.seq.fetch_add(1, std::sync::atomic::Ordering::AcqRel);
        let body = serde_json::to_vec(&serde_json::json!({ "seq": seq, "tick": e.tick, "event": value }))
            .expect("entries serialise");
        self.stats.entries.inc();
        self.send(Item::Entry { id: self.id, seq, body: body.into() });
    }

    fn finish(self: Box<Self>) -> Option<Box<dyn FnOnce() + Send>> {
        let _ = self.tx.try_send(Item::Forget { id: self.id });
        None
    }

    /// A session whose task panicked is logged as failed: not restored
    /// elsewhere to fail again.
    fn on_failure(&self) -> Option<crate::session::FailureHook> {
        let (id, seq, tx) = (self.id, self.seq.clone(), self.tx.clone());
        Some(Box::new(move |f: &crate::session::Failure| {
            let seq = seq.fetch_add(1, std::sync::atomic::Ordering::AcqRel);
            let event = serde_json::json!({ "kind": "session_failed", "message": f.message });
            let body = serde_json::to_vec(&serde_json::json!({ "seq": seq, "tick": f.tick, "event": event }))
                .expect("entries serialise");
            let _ = tx.try_send(Item::Entry { id, seq, body: body.into() });
            let _ = tx.try_send(Item::Forget { id });
        }))
    }
}

/// One session's log, as the writer holds it.
#[derive(Default)]
struct Log {
    /// Entries not yet acknowledged, in order; the first `sent` of them
    /// are in flight.
    queue: VecDeque<(u64, Bytes)>,
    /// The newest mark, and the entry number it follows.
    mark: Option<(u64, u64)>,
    /// Entries acknowledged: numbers below this one.
    acked_below: u64,
    lost: bool,
    forget: bool,
    flushes: Vec<oneshot::Sender<bool>>,
}

struct Writer {
    js: jetstream::Context,
    rx: mpsc::Receiver<Item>,
    logs: HashMap<u64, Log>,
    durable: Arc<Mutex<HashMap<u64, u64>>>,
    stats: Arc<JournalStats>,
    /// Sessions with entries to send, in the order they got them.
    order: VecDeque<u64>,
}

impl Writer {
    async fn run(mut self) {
        let mut backoff = Duration::from_millis(100);
        loop {
            // Wait for work only when there is nothing to send.
            if self.order.is_empty() {
                match self.rx.recv().await {
                    Some(item) => self.take(item),
                    None => return,
                }
            }
            while let Ok(item) = self.rx.try_recv() {
                self.take(item);
            }
            if self.send_batch().await {
                backoff = Duration::from_millis(100);
            } else {
                // NATS is away: keep taking entries (so that the sinks'
                // queue does not fill) while waiting to try again.
                let until = tokio::time::Instant::now() + backoff;
                while let Ok(Some(item)) = tokio::time::timeout_at(until, self.rx.recv()).await {
                    self.take(item);
                }
                backoff = (backoff * 2).min(Duration::from_secs(2));
            }
            self.settle();
        }
    }

    fn take(&mut self, item: Item) {
        match item {
            Item::Entry { id, seq, body } => {
                let log = self.logs.entry(id).or_default();
                if log.lost {
                    return;
                }
                if log.queue.is_empty() {
                    log.acked_below = seq;
                    self.order.push_back(id);
                }
                log.queue.push_back((seq, body));
                if log.queue.len() > MAX_BEHIND {
                    log.lost = true;
                    log.queue.clear();
                    self.stats.lost.inc();
                    tracing::error!(
                        session = id,
                        "the session's log is too far behind NATS; it can no longer be restored elsewhere"
                    );
                    self.durable.lock().expect("the durable ticks are never poisoned").remove(&id);
                }
            }
            Item::Mark { id, tick } => {
                let log = self.logs.entry(id).or_default();
                let after = log.queue.back().map_or(log.acked_below, |(seq, _)| seq + 1);
                log.mark = Some((tick, after));
            }
            Item::Flush { id, done } => {
                let log = self.logs.entry(id).or_default();
                if log.lost {
                    let _ = done.send(false);
                } else if log.queue.is_empty() {
                    let _ = done.send(true);
                } else {
                    log.flushes.push(done);
                }
            }
            Item::Forget { id } => {
                self.logs.entry(id).or_default().forget = true;
            }
        }
        self.settle();
    }

    /// Marks whose entries are all in become durable; flushes waiting on
    /// an empty queue are answered; ended sessions with nothing left go.
    fn settle(&mut self) {
        let mut durable = self.durable.lock().expect("the durable ticks are never poisoned");
        self.logs.retain(|id, log| {
            if let Some((tick, after)) = log.mark {
                if !log.lost && log.acked_below >= after {
                    durable.insert(*id, tick);
                    log.mark = None;
                }
            }
            if log.queue.is_empty() {
                for f in log.flushes.drain(..) {
                    let _ = f.send(!log.lost);
                }
            }
            let keep = !(log.forget && log.queue.is_empty());
            if !keep {
                durable.remove(id);
            }
            keep
        });
        drop(durable);
        let logs = &self.logs;
        self.order.retain(|id| logs.get(id).is_some_and(|l| !l.queue.is_empty()));
    }

    /// Sends up to [`IN_FLIGHT`] entries, oldest sessions first, each
    /// session's in order, and waits for their acks; false if any failed.
    async fn send_batch(&mut self) -> bool {
        if self.order.is_empty() {
            return true;
        }
        let mut pending = Vec::new();
        'outer: for id in self.order.iter().copied() {
            let Some(log) = self.logs.get(&id) else { continue };
            for (seq, body) in log.queue.iter() {
                if pending.len() >= IN_FLIGHT {
                    break 'outer;
                }
                let mut headers = async_nats::HeaderMap::new();
                headers.insert("Nats-Msg-Id", format!("{id}.{seq}").as_str());
                match self.js.publish_with_headers(subject(id), headers, body.clone()).await {
                    Ok(ack) => pending.push((id, *seq, ack)),
                    Err(e) => {
                        tracing::debug!(error = %e, "could not send a log entry");
                        break 'outer;
                    }
                }
            }
        }
        if pending.is_empty() {
            self.stats.publish_failures.inc();
            return false;
        }
        let acks = futures_util::future::join_all(
            pending.into_iter().map(|(id, seq, ack)| async move { (id, seq, ack.await.is_ok()) }),
        )
        .await;
        let mut ok = true;
        // In order: an entry counts only if every one before it in its
        // session's log is in.
        let mut failed: HashMap<u64, u64> = HashMap::new();
        for (id, seq, acked) in acks {
            if !acked {
                ok = false;
                self.stats.publish_failures.inc();
                failed.entry(id).or_insert(seq);
                continue;
            }
            if failed.contains_key(&id) {
                continue;
            }
            if let Some(log) = self.logs.get_mut(&id) {
                if log.queue.front().is_some_and(|(s, _)| *s == seq) {
                    log.queue.pop_front();
                    log.acked_below = seq + 1;
                }
            }
        }
        ok
    }
}

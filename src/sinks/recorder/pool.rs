//! The writer threads and the session's end of a recording. A few threads
//! each own many recordings, so that a thousand sessions do not mean a
//! thousand threads with their own heaps; the session hands records over
//! without waiting, and states (never commands or events) are dropped and
//! counted when a writer is behind.

use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use super::writer::{close_part, open_part, part_name, SessionWriter};
use super::{Record, RecorderConfig, RecordingError, WriterPriority};
use crate::channels::StartInfo;
use crate::session::{Decimation, Moment, Offer, Published, Sink, Want};
use crate::telemetry::RecorderStats;
use crate::wire::{EventMessage, EventWire, RecordingStatus};

/// The writers: a few threads, each owning many recordings, so that a
/// thousand sessions do not mean a thousand threads with their own heaps.
/// Cheap to clone.
#[derive(Clone)]
pub struct RecorderPool {
    workers: Arc<Vec<(SyncSender<Job>, Arc<Load>)>>,
    config: RecorderConfig,
    stats: Arc<RecorderStats>,
}

/// What waits in a worker's queue.
#[derive(Default)]
struct Load {
    /// States.
    states: AtomicUsize,
    /// Their vehicles, summed.
    vehicle_states: AtomicUsize,
    /// Records of every kind.
    records: AtomicUsize,
}

enum Job {
    Start(Box<StartJob>),
    /// A record, and for a state after a gap the `states_skipped` event
    /// to write before it: one place in the queue for both, so that the
    /// gaps of a starved writer cannot fill its queue.
    Record(u64, Record, Option<Arc<EventMessage>>),
    /// Finish the recording and say so on the channel.
    Finish(u64, Option<std::sync::mpsc::Sender<()>>),
}

struct StartJob {
    start: StartInfo,
    status: Arc<Mutex<RecordingStatus>>,
    in_flight: Arc<AtomicUsize>,
}

impl RecorderPool {
    /// Starts `threads` writer threads.
    pub fn new(config: RecorderConfig, threads: usize) -> std::io::Result<Self> {
        let mut workers = Vec::new();
        let stats = Arc::new(RecorderStats::default());
        for i in 0..threads.max(1) {
            let (tx, rx) = sync_channel(config.queue);
            let cfg = config.clone();
            let queued = Arc::new(Load::default());
            let q = queued.clone();
            let st = stats.clone();
            std::thread::Builder::new().name(format!("recorder-{i}")).spawn(move || {
                lower_priority(cfg.priority);
                worker(cfg, rx, q, st)
            })?;
            workers.push((tx, queued));
        }
        Ok(RecorderPool { workers: Arc::new(workers), config, stats })
    }

    pub fn config(&self) -> &RecorderConfig {
        &self.config
    }

    pub fn stats(&self) -> &RecorderStats {
        &self.stats
    }

    /// The writer threads.
    pub fn writers(&self) -> usize {
        self.workers.len()
    }

    /// The share of a writer's room for states that is taken now, for the
    /// most loaded writer: 1 is where states start to be dropped.
    pub fn backlog(&self) -> f64 {
        let limit = (self.config.queue / 2).clamp(1, MAX_WORKER_STATES) as f64;
        let vehicles = MAX_WORKER_VEHICLE_STATES as f64;
        self.workers
            .iter()
            .map(|(_, q)| {
                let states = q.states.load(Ordering::Relaxed) as f64 / limit;
                states.max(q.vehicle_states.load(Ordering::Relaxed) as f64 / vehicles)
            })
            .fold(0.0, f64::max)
    }

    /// Starts recording a session. A file that cannot be created is a
    /// failed recording, not a failed session.
    pub fn start(&self, start: StartInfo) -> Recorder {
        let status = Arc::new(Mutex::new(RecordingStatus {
            state: "recording",
            file: Some(part_name(start.session, start.start_ns, 1)),
            ..Default::default()
        }));
        let in_flight = Arc::new(AtomicUsize::new(0));
        let session = start.session;
        let (tx, worker) = self.workers[(session as usize) % self.workers.len()].clone();
        // States may fill at most half of the worker's queue; the rest is
        // kept for commands and events.
        let worker_limit = (self.config.queue / 2).clamp(1, MAX_WORKER_STATES);
        let job = Job::Start(Box::new(StartJob { start, status: status.clone(), in_flight: in_flight.clone() }));
        self.stats.started.inc();
        let tx = match tx.try_send(job) {
            Ok(()) => Some(tx),
            Err(_) => {
                self.stats.failed.inc();
                let mut s = status.lock().expect("status lock");
                s.state = "failed";
                s.error = Some("the recorder is too busy to start another recording".into());
                None
            }
        };
        Recorder {
            tx,
            session,
            status,
            rate_hz: self.config.rate_hz,
            states_in_flight: in_flight,
            worker,
            worker_limit,
            queue: self.config.queue,
            stats: self.stats.clone(),
            skipped: None,
        }
    }
}

/// The session's end of a recording.
pub struct Recorder {
    tx: Option<SyncSender<Job>>,
    session: u64,
    pub status: Arc<Mutex<RecordingStatus>>,
    /// States recorded per simulated second.
    rate_hz: f64,
    /// States handed over and not yet taken by the writer.
    states_in_flight: Arc<AtomicUsize>,
    /// What waits for this one's worker, and its cap on states.
    worker: Arc<Load>,
    worker_limit: usize,
    /// The worker's queue, in records.
    queue: usize,
    stats: Arc<RecorderStats>,
    /// States and step events skipped since the last state written:
    /// `(first tick, its sim time, last tick, states, events)`, told to the
    /// file before the next state.
    skipped: Option<(u64, f64, u64, u64, u64)>,
}

/// States that may wait for a recording's writer; see [`Recorder::send`].
pub const MAX_STATES_IN_FLIGHT: usize = 32;

/// States that may wait for one writer thread, over all its recordings…
pub const MAX_WORKER_STATES: usize = 16_384;

/// … and their vehicles, summed: some 20 MB of states, two seconds of a
/// thousand 12-vehicle recordings at 10 Hz on two writers, so that a
/// writer held back for a moment (sessions starting by the hundred at
/// their priority) catches up instead of dropping. A state larger than
/// this alone still waits when nothing else does.
pub const MAX_WORKER_VEHICLE_STATES: usize = 1 << 17;

impl Recorder {
    /// Hands a record over without waiting. States are dropped (and
    /// counted) while the writer has `MAX_STATES_IN_FLIGHT` of them waiting:
    /// a recording under pressure thins out instead of growing. The events a
    /// step reports (contacts and the like, which a replay computes again)
    /// are dropped while states are, or while the writer's queue is three
    /// quarters full; both are told in the file before the next state.
    /// Commands are never dropped; if the writer falls a whole queue behind
    /// on them, the recording stops with an error.
    pub fn send(&mut self, r: Record) {
        use Ordering::{AcqRel, Acquire};
        if self.tx.is_none() {
            return;
        }
        if let Record::Event(e) = &r {
            if e.event.is_from_step()
                && (self.skipped.is_some() || self.worker.records.load(Acquire) >= self.queue / 4 * 3)
            {
                self.status.lock().expect("status lock").dropped_events += 1;
                let s = self.skipped.get_or_insert((e.tick, e.sim_time, e.tick, 0, 0));
                s.2 = s.2.max(e.tick);
                s.4 += 1;
                return;
            }
        }
        if let Record::State(frame) = &r {
            let vehicles = frame.vehicles.len().max(1);
            let waiting = self.worker.vehicle_states.load(Acquire);
            if self.states_in_flight.load(Acquire) >= MAX_STATES_IN_FLIGHT
                || self.worker.states.load(Acquire) >= self.worker_limit
                || (waiting > 0 && waiting + vehicles > MAX_WORKER_VEHICLE_STATES)
            {
                self.status.lock().expect("status lock").dropped_states += 1;
                self.stats.states_dropped.inc();
                let s = self.skipped.get_or_insert((frame.tick, frame.sim_time, frame.tick, 0, 0));
                s.2 = frame.tick;
                s.3 += 1;
                return;
            }
            self.states_in_flight.fetch_add(1, AcqRel);
            self.worker.states.fetch_add(1, AcqRel);
            self.worker.vehicle_states.fetch_add(vehicles, AcqRel);
            // The file says what it skipped before the state that follows.
            let gap = self.gap();
            self.queue(r, gap);
            return;
        }
        self.queue(r, None);
    }

    /// The `states_skipped` event for the states skipped since the last
    /// one written, if any (as an event, it is never dropped).
    fn gap(&mut self) -> Option<Arc<EventMessage>> {
        let (from_tick, sim_time, to_tick, states, events) = self.skipped.take()?;
        let event = EventWire::StatesSkipped { from_tick, to_tick, states, events };
        Some(Arc::new(EventMessage { seq: 0, tick: from_tick, sim_time, source: "recorder", event }))
    }

    fn queue(&mut self, r: Record, gap: Option<Arc<EventMessage>>) {
        let Some(tx) = &self.tx else { return };
        // Counted before the send, so that the worker never takes one
        // that is not counted yet.
        self.worker.records.fetch_add(1, Ordering::AcqRel);
        let sent = tx.try_send(Job::Record(self.session, r, gap));
        if let Err(TrySendError::Full(job) | TrySendError::Disconnected(job)) = &sent {
            // Not queued after all: not waiting either.
            self.worker.records.fetch_sub(1, Ordering::AcqRel);
            if let Job::Record(_, Record::State(f), _) = job {
                self.states_in_flight.fetch_sub(1, Ordering::AcqRel);
                self.worker.states.fetch_sub(1, Ordering::AcqRel);
                self.worker.vehicle_states.fetch_sub(f.vehicles.len().max(1), Ordering::AcqRel);
            }
        }
        match sent {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                self.stats.failed.inc();
                let mut s = self.status.lock().expect("status lock");
                s.state = "failed";
                s.error = Some("the recording fell behind the session (disk too slow?) and was stopped".into());
                tracing::error!(file = ?s.file, "recording stopped: the writer fell behind");
                drop(s);
                // Whatever reached the file is kept and finished.
                let _ = tx.try_send(Job::Finish(self.session, None));
                self.tx = None;
            }
            Err(TrySendError::Disconnected(_)) => self.tx = None,
        }
    }

    pub fn is_active(&self) -> bool {
        self.tx.is_some()
    }

    /// Ends the recording. The returned function blocks until the file is
    /// finished; the caller runs it off the async runtime.
    pub fn finish(mut self) -> impl FnOnce() + Send + 'static {
        if let Some(gap) = self.gap() {
            self.queue(Record::Event(gap), None);
        }
        let tx = self.tx.take();
        let session = self.session;
        move || {
            if let Some(tx) = tx {
                let (done, wait) = std::sync::mpsc::channel();
                if tx.send(Job::Finish(session, Some(done))).is_ok() {
                    let _ = wait.recv();
                }
            }
        }
    }
}

/// The recorder as a sink: it takes a state (with forces) every
/// [`Decimation`] of the session's rate to `rate_hz`, counted in sim time,
/// and every event.
impl Sink for Recorder {
    fn wants(&mut self, offer: &Offer) -> Option<Want> {
        let due = offer.moment == Moment::Step && Decimation::new(offer.pacing.rate_hz, self.rate_hz).takes(offer.tick);
        (due && self.is_active()).then_some(Want { forces: true })
    }

    fn state(&mut self, state: &Published) {
        self.send(Record::State(state.frame.clone()));
    }

    fn wants_events(&self) -> bool {
        self.is_active()
    }

    fn event(&mut self, event: &Arc<EventMessage>) {
        self.send(Record::Event(event.clone()));
    }

    fn finish(self: Box<Self>) -> Option<Box<dyn FnOnce() + Send>> {
        Some(Box::new((*self).finish()))
    }
}

impl Drop for Recorder {
    /// A session that ends without `finish` (its task panicked) still gets
    /// its file finished.
    fn drop(&mut self) {
        if let Some(tx) = self.tx.take() {
            let _ = tx.try_send(Job::Finish(self.session, None));
        }
    }
}

/// Writers yield the CPU to the sessions (see [`WriterPriority`]; nice 10
/// and even nice 19 let a writer hold a core for its whole slice against a
/// waking session thread, which showed as tick lateness under load). On
/// Linux a thread's policy and nice value are its own, so this lowers only
/// the writer thread.
fn lower_priority(priority: WriterPriority) {
    match priority {
        WriterPriority::Idle => crate::os::idle_this_thread(),
        WriterPriority::Low => crate::os::nice_this_thread(10),
    }
}

/// One recording as a worker holds it.
struct Active {
    sw: SessionWriter,
    name: String,
    part: u32,
    size: Arc<std::sync::atomic::AtomicU64>,
    part_started: Instant,
    next_flush: Instant,
    dirty: bool,
    /// This part is full or old enough; the next state starts a new one.
    rotate: bool,
    status: Arc<Mutex<RecordingStatus>>,
    in_flight: Arc<AtomicUsize>,
}

fn fail(stats: &RecorderStats, status: &Mutex<RecordingStatus>, session: u64, e: RecordingError) {
    stats.failed.inc();
    let mut s = status.lock().expect("status lock");
    s.state = "failed";
    tracing::error!(session, file = ?s.file, error = %e, "recording failed; the session runs on");
    s.error = Some(e.to_string());
}

impl Active {
    fn open(cfg: &RecorderConfig, job: StartJob) -> Result<Active, (Arc<Mutex<RecordingStatus>>, RecordingError)> {
        let StartJob { start, status, in_flight } = job;
        let (w, ch, name, size) = match open_part(cfg, &start, 1) {
            Ok(x) => x,
            Err(e) => return Err((status, e)),
        };
        let sw = SessionWriter::new(w, ch, start, cfg);
        let now = Instant::now();
        Ok(Active {
            sw,
            name,
            part: 1,
            size,
            part_started: now,
            next_flush: now + cfg.chunk_interval,
            dirty: false,
            rotate: false,
            status,
            in_flight,
        })
    }

    /// Closes the chunk when its second is up, and marks the part for
    /// rotation when it is full or old enough.
    fn tick(&mut self, cfg: &RecorderConfig, now: Instant) -> Result<(), RecordingError> {
        if now < self.next_flush {
            return Ok(());
        }
        self.next_flush = now + cfg.chunk_interval;
        if !self.dirty {
            return Ok(());
        }
        // Closing the chunk puts everything so far on disk, whole.
        self.sw.w.flush().map_err(|e| RecordingError::new(format!("writing {}", self.name), e))?;
        self.dirty = false;
        let mut status = self.status.lock().expect("status lock");
        status.messages = self.sw.messages;
        status.states = self.sw.states;
        drop(status);
        let full =
            self.size.load(Ordering::Relaxed) >= cfg.max_bytes || self.part_started.elapsed() >= cfg.max_duration;
        // The next part starts with the next state, so that every part holds
        // states (a session that ends now leaves no empty last part).
        self.rotate |= full;
        Ok(())
    }

    /// Finishes this part and opens the next, which draws the whole scene
    /// again.
    fn rotate(&mut self, cfg: &RecorderConfig) -> Result<(), RecordingError> {
        self.rotate = false;
        self.part += 1;
        let (w, ch, next, size) = open_part(cfg, &self.sw.start, self.part)?;
        let old = self.sw.continue_in(w, ch);
        close_part(cfg, old, &self.name)?;
        tracing::info!(session = self.sw.start.session, from = %self.name, to = %next, "recording rotated");
        self.name = next;
        self.size = size;
        self.status.lock().expect("status lock").file = Some(self.name.clone());
        self.part_started = Instant::now();
        Ok(())
    }

    /// Writes one record (after the gap before it, if any), starting the
    /// next part first when it is due.
    fn write(&mut self, cfg: &RecorderConfig, r: Record, gap: Option<Arc<EventMessage>>) -> Result<(), RecordingError> {
        if self.rotate && matches!(r, Record::State(_)) {
            self.rotate(cfg)?;
        }
        if let Some(gap) = gap {
            self.sw.write(Record::Event(gap)).map_err(|e| RecordingError::new(format!("writing {}", self.name), e))?;
        }
        self.sw.write(r).map_err(|e| RecordingError::new(format!("writing {}", self.name), e))?;
        self.dirty = true;
        Ok(())
    }

    fn close(self, cfg: &RecorderConfig, stats: &RecorderStats) {
        let session = self.sw.start.session;
        let (messages, states) = (self.sw.messages, self.sw.states);
        match close_part(cfg, self.sw.w, &self.name) {
            Ok(()) => {
                let mut s = self.status.lock().expect("status lock");
                if s.state == "recording" {
                    s.state = "finished";
                }
                s.messages = messages;
                s.states = states;
            }
            Err(e) => fail(stats, &self.status, session, e),
        }
    }
}

/// How often a worker looks for chunks to close, at the least.
const SWEEP: Duration = Duration::from_millis(50);

/// Jobs a worker takes from its queue at once, when that many wait.
const BATCH: usize = 512;

/// A writer thread: owns its recordings, writes what they are sent, closes
/// each one's chunk every `chunk_interval` and finishes it when asked.
/// It takes whatever waits (up to [`BATCH`] jobs) and carries it out
/// recording by recording, each recording's jobs in the order they came:
/// a recording's compressor and buffers then stay in the cache for its
/// run of states (`cargo bench --bench record -- grouped`: 100 µs a state
/// with 500 recordings one state each in turn, 77-79 µs in runs of 5-10).
fn worker(cfg: RecorderConfig, rx: Receiver<Job>, queued: Arc<Load>, stats: Arc<RecorderStats>) {
    let mut active: HashMap<u64, Active> = HashMap::new();
    let mut last_sweep = Instant::now();
    let mut batch: Vec<Job> = Vec::with_capacity(BATCH);
    loop {
        match rx.recv_timeout(SWEEP) {
            Ok(job) => {
                batch.push(job);
                while batch.len() < BATCH {
                    match rx.try_recv() {
                        Ok(job) => batch.push(job),
                        Err(_) => break,
                    }
                }
                // Stable: each recording's jobs keep their order.
                batch.sort_by_key(|j| match j {
                    Job::Start(s) => s.start.session,
                    Job::Record(session, ..) | Job::Finish(session, _) => *session,
                });
                let started = Instant::now();
                for job in batch.drain(..) {
                    carry_out(&cfg, job, &mut active, &queued, &stats);
                }
                stats.writer_busy_nanos.add(started.elapsed().as_nanos() as u64);
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
        let now = Instant::now();
        if now.duration_since(last_sweep) >= SWEEP {
            last_sweep = now;
            let mut failed = Vec::new();
            for (&session, a) in active.iter_mut() {
                if let Err(e) = a.tick(&cfg, now) {
                    failed.push((session, e));
                }
            }
            for (session, e) in failed {
                if let Some(a) = active.remove(&session) {
                    fail(&stats, &a.status, session, e);
                }
            }
        }
    }
    for (_, a) in active.drain() {
        a.close(&cfg, &stats);
    }
}

/// One job of a worker's batch.
fn carry_out(cfg: &RecorderConfig, job: Job, active: &mut HashMap<u64, Active>, queued: &Load, stats: &RecorderStats) {
    match job {
        Job::Start(job) => {
            let session = job.start.session;
            match Active::open(cfg, *job) {
                Ok(a) => {
                    active.insert(session, a);
                }
                Err((status, e)) => fail(stats, &status, session, e),
            }
        }
        Job::Record(session, r, gap) => {
            queued.records.fetch_sub(1, Ordering::AcqRel);
            let vehicles = match &r {
                Record::State(s) => Some(s.vehicles.len() as u64),
                Record::Event(_) => None,
            };
            let state = vehicles.is_some();
            if let Some(n) = vehicles {
                queued.states.fetch_sub(1, Ordering::AcqRel);
                queued.vehicle_states.fetch_sub((n as usize).max(1), Ordering::AcqRel);
            }
            if let Some(a) = active.get_mut(&session) {
                if state {
                    a.in_flight.fetch_sub(1, Ordering::AcqRel);
                }
                match a.write(cfg, r, gap) {
                    Ok(()) if state => {
                        stats.states.inc();
                        stats.vehicle_states.add(vehicles.unwrap_or(0));
                    }
                    Ok(()) => {}
                    Err(e) => {
                        let a = active.remove(&session).expect("present");
                        fail(stats, &a.status, session, e);
                    }
                }
            }
        }
        Job::Finish(session, done) => {
            if let Some(a) = active.remove(&session) {
                a.close(cfg, stats);
            }
            if let Some(d) = done {
                let _ = d.send(());
            }
        }
    }
}

//! Recording a session to MCAP, as a sink at the edge. The session hands
//! plain records to a bounded queue and never waits; one of the pool's
//! writer threads, which owns the recording, encodes them as JSON and writes
//! the file, closing a zstd chunk at least every second so that a crash
//! loses about a second. The simulation does not know this exists.

pub mod files;
pub mod foxglove;
mod json;
pub mod replay;
mod scene;

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::PathBuf;
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use schemars::{JsonSchema, SchemaGenerator};
use serde::Serialize;

use crate::server::telemetry::{Counter, Gauge};
use crate::server::wire::{ForcesOut, LeaderOut, LeaderModeWire, MetricsWire, ObstacleWire, VehicleOut};
use foxglove::{Log, Pose, PoseInFrame, SceneUpdate, Time, FRAME};

/// How recordings are written.
#[derive(Debug, Clone, PartialEq)]
pub struct RecorderConfig {
    /// Where recordings go. Default `recordings` in the working directory.
    pub dir: PathBuf,
    /// States recorded per simulated second (decimated from the tick rate). Default 10.
    pub rate_hz: f64,
    /// A chunk is closed at least this often. Default 1 s.
    pub chunk_interval: Duration,
    /// Obstacles are re-sent this often, so that a viewer that seeks sees them. Default 5 s.
    pub scene_refresh: Duration,
    /// Records waiting for the writer (states are capped far lower, see
    /// [`MAX_STATES_IN_FLIGHT`]); a recording that falls this far behind on
    /// commands and events stops with an error. Default 4,096 per writer thread.
    pub queue: usize,
    /// Draw each vehicle's control as an arrow in `/scene`. Default off.
    pub scene_forces: bool,
    /// How the writer threads share the CPU with the sessions. Default
    /// [`WriterPriority::Idle`].
    pub priority: WriterPriority,
    /// A part is finished and the next begun past this many bytes. Default 1 GiB.
    pub max_bytes: u64,
    /// … or after this much wall time. Default 1 h.
    pub max_duration: Duration,
    /// What the folder keeps: 10 GiB in all by default, the oldest finished
    /// recordings deleted first; no age limit.
    pub retention: files::Retention,
    /// How often the folder is checked against `retention`. Default 1 min.
    pub prune_interval: Duration,
}

impl Default for RecorderConfig {
    fn default() -> Self {
        RecorderConfig {
            dir: PathBuf::from("recordings"),
            rate_hz: 10.0,
            chunk_interval: Duration::from_secs(1),
            scene_refresh: Duration::from_secs(5),
            queue: 4096,
            scene_forces: false,
            max_bytes: 1 << 30,
            max_duration: Duration::from_secs(3600),
            retention: files::Retention { max_total_bytes: 10 << 30, max_age: None },
            priority: WriterPriority::Idle,
            prune_interval: Duration::from_secs(60),
        }
    }
}

/// How the writer threads share the CPU with the sessions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WriterPriority {
    /// `SCHED_IDLE`: the writers run only on a core nothing else wants, so a
    /// tick never waits for them; when something keeps every core busy,
    /// recordings thin out (states dropped, counted) and may stop.
    Idle,
    /// Nice 10: the writers keep a share of a busy machine, and ticks pay
    /// for it in lateness when the cores are full.
    Low,
}

impl std::str::FromStr for WriterPriority {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "idle" => Ok(WriterPriority::Idle),
            "low" => Ok(WriterPriority::Low),
            _ => Err(format!("must be idle or low, got {s:?}")),
        }
    }
}

/// One recorded state.
#[derive(Debug, Clone, Serialize, JsonSchema)]
#[schemars(rename = "formation.Vehicles")]
pub struct VehiclesMessage {
    pub tick: u64,
    pub sim_time: f64,
    pub vehicles: Vec<VehicleOut>,
    pub forces: Vec<ForcesOut>,
}

#[derive(Debug, Clone, Serialize, JsonSchema)]
#[schemars(rename = "formation.Metrics")]
pub struct MetricsMessage {
    pub tick: u64,
    pub sim_time: f64,
    #[serde(flatten)]
    pub metrics: MetricsWire,
}

/// A command applied or something that happened, for machines.
#[derive(Debug, Clone, Serialize, JsonSchema)]
#[schemars(rename = "formation.Event")]
pub struct EventRecordMessage {
    /// The tick at which it takes or took effect.
    pub tick: u64,
    pub sim_time: f64,
    /// `http`, `ws` or `sim`.
    pub source: String,
    /// The event, as on the WebSocket (`kind` and its fields).
    pub event: serde_json::Value,
}

/// What a session hands to its recording.
#[derive(Debug, Clone)]
pub enum Record {
    Tick(Box<TickRecord>),
    /// The full obstacle set after a change.
    Obstacles(Vec<ObstacleWire>),
    Event(Box<EventRecord>),
}

#[derive(Debug, Clone)]
pub struct TickRecord {
    pub tick: u64,
    pub sim_time: f64,
    pub vehicles: Vec<VehicleOut>,
    pub forces: Vec<ForcesOut>,
    pub leader: LeaderOut,
    pub metrics: MetricsWire,
}

#[derive(Debug, Clone)]
pub struct EventRecord {
    pub tick: u64,
    pub sim_time: f64,
    pub source: &'static str,
    pub event: serde_json::Value,
    /// For people, in `/events/log`.
    pub text: String,
    pub level: u8,
}

/// What the recording needs to know from the start.
#[derive(Debug, Clone)]
pub struct StartInfo {
    pub session: u64,
    pub name: Option<String>,
    /// The session's complete spec, as JSON, stored as metadata.
    pub spec_json: String,
    /// Wall-clock start, nanoseconds since the Unix epoch.
    pub start_ns: u64,
    pub obstacles: Vec<ObstacleWire>,
    /// `(from, to)` pairs of the formation's neighbour links.
    pub links: Vec<(usize, usize)>,
    pub body_radius: f64,
    pub vehicles: usize,
}

impl StartInfo {
    /// What a recording of `world` starts from.
    pub fn for_world(world: &crate::core::World, session: u64, name: Option<String>, spec_json: String, start_ns: u64) -> Self {
        let links = (0..world.len())
            .flat_map(|i| world.formation().spec().vehicles[i].neighbours.iter().map(move |n| (i, n.index)))
            .collect();
        StartInfo {
            session,
            name,
            spec_json,
            start_ns,
            obstacles: crate::server::wire::obstacle_list(world.obstacles()),
            links,
            body_radius: world.params().vehicle.body_radius,
            vehicles: world.len(),
        }
    }
}

/// How a recording is doing, for the session's status.
#[derive(Debug, Clone, Default, PartialEq, Serialize, JsonSchema)]
pub struct RecordingStatus {
    /// `recording`, `finished`, `failed` or `off`.
    pub state: &'static str,
    /// The file, relative to the recordings folder.
    pub file: Option<String>,
    pub messages: u64,
    /// States recorded (each is a message on each of `/scene`,
    /// `/vehicles`, `/leader` and `/metrics`).
    pub states: u64,
    /// States not recorded because the writer was behind.
    pub dropped_states: u64,
    pub error: Option<String>,
}

/// The state of a world as a record: what `/scene`, `/vehicles`, `/leader`
/// and `/metrics` are made from.
pub fn tick_record(world: &crate::core::World) -> TickRecord {
    let frame = crate::server::wire::StateFrame::capture(0, world, 0, false, true);
    TickRecord {
        tick: frame.tick,
        sim_time: frame.sim_time,
        vehicles: frame.vehicles,
        forces: frame.forces.unwrap_or_default(),
        leader: frame.leader,
        metrics: frame.metrics,
    }
}

/// Recordings written on the calling thread, from records at hand: for
/// benchmarks and tools that record without a server. Chunks are closed as the live writer
/// closes them at real time: every `chunk_interval` of states at `rate_hz`.
pub struct LocalRecordings {
    cfg: RecorderConfig,
    per_chunk: u64,
    open: Vec<(SessionWriter, String)>,
}

impl LocalRecordings {
    /// Creates the files, one per start.
    pub fn create(cfg: &RecorderConfig, starts: Vec<StartInfo>) -> Result<Self, String> {
        let per_chunk = ((cfg.rate_hz * cfg.chunk_interval.as_secs_f64()).round() as u64).max(1);
        let mut open = Vec::with_capacity(starts.len());
        for start in starts {
            let (w, ch, name, _) = open_part(cfg, &start, 1)?;
            open.push((SessionWriter::new(w, ch, start, cfg), name));
        }
        Ok(LocalRecordings { cfg: cfg.clone(), per_chunk, open })
    }

    /// Writes a record to recording `i` (in the order of the starts).
    pub fn write(&mut self, i: usize, r: Record) -> Result<(), String> {
        let (sw, name) = self.open.get_mut(i).ok_or_else(|| format!("no recording {i}"))?;
        let closes_chunk = matches!(r, Record::Tick(_)) && (sw.states + 1).is_multiple_of(self.per_chunk);
        sw.write(r).map_err(|e| format!("writing {name}: {e}"))?;
        if closes_chunk {
            sw.w.flush().map_err(|e| format!("writing {name}: {e}"))?;
        }
        Ok(())
    }

    /// Finishes every file. Returns each file and its size.
    pub fn finish(self) -> Result<Vec<(PathBuf, u64)>, String> {
        let mut files = Vec::with_capacity(self.open.len());
        for (sw, name) in self.open {
            close_part(&self.cfg, sw.w, &name)?;
            let path = self.cfg.dir.join(&name);
            let bytes = std::fs::metadata(&path).map_err(|e| format!("{name}: {e}"))?.len();
            files.push((path, bytes));
        }
        Ok(files)
    }
}

/// Writes one whole recording on the calling thread (see
/// [`LocalRecordings`]). Returns the file and its size.
pub fn write_recording(
    cfg: &RecorderConfig,
    start: StartInfo,
    records: impl IntoIterator<Item = Record>,
) -> Result<(PathBuf, u64), String> {
    let mut rec = LocalRecordings::create(cfg, vec![start])?;
    for r in records {
        rec.write(0, r)?;
    }
    Ok(rec.finish()?.remove(0))
}

/// The writers: a few threads, each owning many recordings, so that a
/// thousand sessions do not mean a thousand threads with their own heaps.
/// Cheap to clone.
#[derive(Clone)]
pub struct RecorderPool {
    workers: Arc<Vec<(SyncSender<Job>, Arc<std::sync::atomic::AtomicUsize>)>>,
    config: RecorderConfig,
    stats: Arc<RecorderStats>,
}

/// Counts over every recording of a pool, for `/metrics`.
#[derive(Debug, Default)]
pub struct RecorderStats {
    pub started: Counter,
    /// Recordings stopped by an error (the sessions ran on).
    pub failed: Counter,
    pub states: Counter,
    /// States not recorded because a writer was behind.
    pub states_dropped: Counter,
    /// Finished recordings deleted to keep the folder within its budget.
    pub pruned: Counter,
    pub pruned_bytes: Counter,
    /// The folder's size at the last look.
    pub folder_bytes: Gauge,
}

enum Job {
    Start(Box<StartJob>),
    Record(u64, Record),
    /// Finish the recording and say so on the channel.
    Finish(u64, Option<std::sync::mpsc::Sender<()>>),
}

struct StartJob {
    start: StartInfo,
    status: Arc<Mutex<RecordingStatus>>,
    in_flight: Arc<std::sync::atomic::AtomicUsize>,
}

impl RecorderPool {
    /// Starts `threads` writer threads.
    pub fn new(config: RecorderConfig, threads: usize) -> std::io::Result<Self> {
        let mut workers = Vec::new();
        let stats = Arc::new(RecorderStats::default());
        for i in 0..threads.max(1) {
            let (tx, rx) = sync_channel(config.queue);
            let cfg = config.clone();
            let queued = Arc::new(std::sync::atomic::AtomicUsize::new(0));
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

    /// Starts recording a session. A file that cannot be created is a
    /// failed recording, not a failed session.
    pub fn start(&self, start: StartInfo, session_rate_hz: f64) -> Recorder {
        let every = ((session_rate_hz / self.config.rate_hz).round() as u64).max(1);
        let status = Arc::new(Mutex::new(RecordingStatus {
            state: "recording",
            file: Some(part_name(start.session, start.start_ns, 1)),
            ..Default::default()
        }));
        let in_flight = Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let session = start.session;
        let (tx, worker_states) = self.workers[(session as usize) % self.workers.len()].clone();
        // States may fill half of the worker's queue; the rest is kept for
        // commands and events, which are never dropped.
        let worker_limit = (self.config.queue / 2).max(1);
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
        Recorder { tx, session, status, every, states_in_flight: in_flight, worker_states, worker_limit, stats: self.stats.clone() }
    }
}

/// The session's end of a recording.
pub struct Recorder {
    tx: Option<SyncSender<Job>>,
    session: u64,
    pub status: Arc<Mutex<RecordingStatus>>,
    /// Ticks between recorded states.
    pub every: u64,
    /// States handed over and not yet taken by the writer.
    states_in_flight: Arc<std::sync::atomic::AtomicUsize>,
    /// The same for all the recordings of this one's worker, and its cap.
    worker_states: Arc<std::sync::atomic::AtomicUsize>,
    worker_limit: usize,
    stats: Arc<RecorderStats>,
}

/// States that may wait for a recording's writer; see [`Recorder::send`].
pub const MAX_STATES_IN_FLIGHT: usize = 32;

impl Recorder {
    /// Hands a record over without waiting. States are dropped (and
    /// counted) while the writer has `MAX_STATES_IN_FLIGHT` of them waiting:
    /// a recording under pressure thins out instead of growing. Commands and
    /// events are never dropped; if the writer falls a whole queue behind on
    /// those, the recording stops with an error.
    pub fn send(&mut self, r: Record) {
        let Some(tx) = &self.tx else { return };
        if matches!(r, Record::Tick(_)) {
            use std::sync::atomic::Ordering::{AcqRel, Acquire};
            if self.states_in_flight.load(Acquire) >= MAX_STATES_IN_FLIGHT
                || self.worker_states.load(Acquire) >= self.worker_limit
            {
                self.status.lock().expect("status lock").dropped_states += 1;
                self.stats.states_dropped.inc();
                return;
            }
            self.states_in_flight.fetch_add(1, AcqRel);
            self.worker_states.fetch_add(1, AcqRel);
        }
        match tx.try_send(Job::Record(self.session, r)) {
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

impl Drop for Recorder {
    /// A session that ends without `finish` (its task panicked) still gets
    /// its file finished.
    fn drop(&mut self) {
        if let Some(tx) = self.tx.take() {
            let _ = tx.try_send(Job::Finish(self.session, None));
        }
    }
}

struct Channels {
    scene: u16,
    vehicles: u16,
    leader: u16,
    metrics: u16,
    events: u16,
    log: u16,
}

fn schema_of<T: JsonSchema>() -> Vec<u8> {
    let mut g = SchemaGenerator::new(schemars::generate::SchemaSettings::draft2020_12());
    let s = g.root_schema_for::<T>();
    serde_json::to_vec(&s).expect("schemas serialise")
}

/// The embedded schemas, generated once: `(name, schema)` in the order of
/// [`Channels`].
fn schemas() -> &'static [(&'static str, Vec<u8>); 6] {
    static SCHEMAS: std::sync::OnceLock<[(&'static str, Vec<u8>); 6]> = std::sync::OnceLock::new();
    SCHEMAS.get_or_init(|| {
        [
            ("foxglove.SceneUpdate", schema_of::<SceneUpdate>()),
            ("formation.Vehicles", schema_of::<VehiclesMessage>()),
            ("foxglove.PoseInFrame", schema_of::<PoseInFrame>()),
            ("formation.Metrics", schema_of::<MetricsMessage>()),
            ("formation.Event", schema_of::<EventRecordMessage>()),
            ("foxglove.Log", schema_of::<Log>()),
        ]
    })
}

fn channels<W: std::io::Write + std::io::Seek>(w: &mut mcap::Writer<W>) -> mcap::McapResult<Channels> {
    let none = BTreeMap::new();
    let mut ids = [0u16; 6];
    for ((id, (schema, data)), topic) in ids.iter_mut().zip(schemas()).zip(["/scene", "/vehicles", "/leader", "/metrics", "/events", "/events/log"]) {
        let schema_id = w.add_schema(schema, "jsonschema", data)?;
        *id = w.add_channel(schema_id, topic, "json", &none)?;
    }
    let [scene, vehicles, leader, metrics, events, log] = ids;
    Ok(Channels { scene, vehicles, leader, metrics, events, log })
}

/// The name of a session's recording; `.partial` until it is finished.
pub fn file_name(session: u64, start_ns: u64) -> String {
    format!("session-{session}-{start_ns}.mcap")
}

pub const PARTIAL: &str = ".partial";

struct SessionWriter {
    w: mcap::Writer<Counted>,
    ch: Channels,
    start: StartInfo,
    seq: u32,
    last_log_time: u64,
    messages: u64,
    states: u64,
    obstacles: Vec<ObstacleWire>,
    obstacles_sent: Option<Instant>,
    path_sent: Option<LeaderModeWire>,
    scene_refresh: Duration,
    drawing: scene::Drawing,
    /// Reused for each state's messages.
    buf: Vec<u8>,
}

impl SessionWriter {
    fn new(w: mcap::Writer<Counted>, ch: Channels, start: StartInfo, cfg: &RecorderConfig) -> Self {
        SessionWriter {
            w,
            ch,
            drawing: scene::Drawing::new(start.body_radius, start.vehicles, &start.links, cfg.scene_forces),
            obstacles: start.obstacles.clone(),
            start,
            seq: 0,
            last_log_time: 0,
            messages: 0,
            states: 0,
            obstacles_sent: None,
            path_sent: None,
            scene_refresh: cfg.scene_refresh,
            buf: Vec::with_capacity(16 << 10),
        }
    }

    /// `log_time`: the session's wall-clock start plus its sim time; never
    /// earlier than the last message, so the file is in time order.
    fn log_time(&mut self, sim_time: f64) -> u64 {
        let t = self.start.start_ns.saturating_add((sim_time.max(0.0) * 1e9) as u64).max(self.last_log_time);
        self.last_log_time = t;
        t
    }

    fn put<T: Serialize>(&mut self, channel: u16, log_time: u64, msg: &T) -> mcap::McapResult<()> {
        let data = serde_json::to_vec(msg).expect("records serialise");
        self.put_raw(channel, log_time, &data)
    }

    fn put_raw(&mut self, channel: u16, log_time: u64, data: &[u8]) -> mcap::McapResult<()> {
        self.seq = self.seq.wrapping_add(1);
        self.messages += 1;
        let header = mcap::records::MessageHeader { channel_id: channel, sequence: self.seq, log_time, publish_time: log_time };
        self.w.write_to_known_channel(&header, data)
    }

    fn write(&mut self, r: Record) -> mcap::McapResult<()> {
        match r {
            Record::Tick(t) => self.tick(*t),
            Record::Obstacles(o) => {
                self.obstacles = o;
                self.obstacles_sent = None;
                Ok(())
            }
            Record::Event(e) => {
                let log_time = self.log_time(e.sim_time);
                let msg = EventRecordMessage { tick: e.tick, sim_time: e.sim_time, source: e.source.into(), event: e.event };
                self.put(self.ch.events, log_time, &msg)?;
                let log = Log {
                    timestamp: Time::from_nanos(log_time),
                    level: e.level,
                    message: e.text,
                    name: format!("session {}", self.start.session),
                    file: String::new(),
                    line: 0,
                };
                self.put(self.ch.log, log_time, &log)
            }
        }
    }

    fn tick(&mut self, t: TickRecord) -> mcap::McapResult<()> {
        let log_time = self.log_time(t.sim_time);
        let stamp = Time::from_nanos(log_time);
        let obstacles_due = self.obstacles_sent.is_none_or(|at| at.elapsed() >= self.scene_refresh);
        if obstacles_due {
            self.obstacles_sent = Some(Instant::now());
        }
        let path_changed = self.path_sent.as_ref() != Some(&t.leader.mode);
        let mut buf = std::mem::take(&mut self.buf);
        buf.clear();
        let state = scene::SceneState {
            stamp,
            vehicles: &t.vehicles,
            forces: &t.forces,
            leader: t.leader.position,
            obstacles: obstacles_due.then_some(&self.obstacles[..]),
            path: path_changed.then_some(&t.leader.mode),
        };
        scene::write_scene(&mut buf, &self.drawing, &state);
        let result = self.put_raw(self.ch.scene, log_time, &buf);
        buf.clear();
        scene::write_vehicles(&mut buf, t.tick, t.sim_time, &t.vehicles, &t.forces);
        let result = result.and_then(|()| self.put_raw(self.ch.vehicles, log_time, &buf));
        self.buf = buf;
        result?;
        if path_changed {
            self.path_sent = Some(t.leader.mode);
        }

        let l = t.leader.position;
        let pose = PoseInFrame {
            timestamp: stamp,
            frame_id: FRAME.into(),
            pose: Pose::planar(l.x, l.y, 0.0, t.leader.velocity.y.atan2(t.leader.velocity.x)),
        };
        self.put(self.ch.leader, log_time, &pose)?;
        let metrics = MetricsMessage { tick: t.tick, sim_time: t.sim_time, metrics: t.metrics };
        self.put(self.ch.metrics, log_time, &metrics)?;
        self.states += 1;
        Ok(())
    }
}

/// The file as the MCAP writer sees it: buffered, written strictly in
/// order (the writer is told not to seek, so that each chunk is compressed
/// into memory and then written whole, with no patching of its header
/// afterwards and no system call to ask where the file is), and keeping
/// its length where the writer thread can read it for rotation by size.
struct Counted {
    inner: BufWriter<File>,
    cur: u64,
    len: Arc<std::sync::atomic::AtomicU64>,
}

impl std::io::Write for Counted {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.cur += n as u64;
        self.len.store(self.cur, std::sync::atomic::Ordering::Relaxed);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

impl std::io::Seek for Counted {
    /// Only says where the file is: with seeking disabled, the MCAP writer
    /// asks no more.
    fn seek(&mut self, to: std::io::SeekFrom) -> std::io::Result<u64> {
        match to {
            std::io::SeekFrom::Current(0) => Ok(self.cur),
            std::io::SeekFrom::Start(n) if n == self.cur => Ok(n),
            _ => Err(std::io::Error::other("recordings are written in order")),
        }
    }
}

/// The name of part `part` (from 1) of a session's recording.
pub fn part_name(session: u64, start_ns: u64, part: u32) -> String {
    if part <= 1 {
        file_name(session, start_ns)
    } else {
        format!("session-{session}-{start_ns}.part{part}.mcap")
    }
}

/// Creates part `part`: the file, its schemas and channels, and the
/// session's metadata, so that every part stands on its own.
type Part = (mcap::Writer<Counted>, Channels, String, Arc<std::sync::atomic::AtomicU64>);

fn open_part(cfg: &RecorderConfig, start: &StartInfo, part: u32) -> Result<Part, String> {
    let name = part_name(start.session, start.start_ns, part);
    std::fs::create_dir_all(&cfg.dir).map_err(|e| format!("creating {}: {e}", cfg.dir.display()))?;
    let path = cfg.dir.join(format!("{name}{PARTIAL}"));
    let file = File::create_new(&path).map_err(|e| format!("creating {}: {e}", path.display()))?;
    let options = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .compression_threads(0)
        .compression_level(1)
        // A chunk is compressed into memory and written whole; it is closed
        // every second, or sooner past this many bytes.
        .disable_seeking(true)
        .chunk_size(Some(256 << 10))
        .library(format!("formation {}", env!("CARGO_PKG_VERSION")));
    let len = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let mut w = options
        .create(Counted { inner: BufWriter::with_capacity(64 << 10, file), cur: 0, len: len.clone() })
        .map_err(|e| format!("starting {name}: {e}"))?;
    let ch = channels(&mut w).map_err(|e| format!("writing the header of {name}: {e}"))?;
    let mut meta = BTreeMap::new();
    meta.insert("spec".to_string(), start.spec_json.clone());
    meta.insert("session".to_string(), start.session.to_string());
    meta.insert("start_ns".to_string(), start.start_ns.to_string());
    meta.insert("part".to_string(), part.to_string());
    if let Some(n) = &start.name {
        meta.insert("name".to_string(), n.clone());
    }
    w.write_metadata(&mcap::records::Metadata { name: "session".into(), metadata: meta })
        .map_err(|e| format!("writing the metadata of {name}: {e}"))?;
    Ok((w, ch, name, len))
}

/// Finishes a part and gives it its final name.
fn close_part(cfg: &RecorderConfig, mut w: mcap::Writer<Counted>, name: &str) -> Result<(), String> {
    w.finish().map_err(|e| format!("finishing {name}: {e}"))?;
    drop(w);
    let partial = cfg.dir.join(format!("{name}{PARTIAL}"));
    std::fs::rename(&partial, cfg.dir.join(name)).map_err(|e| format!("renaming {}: {e}", partial.display()))
}

/// Writers yield the CPU to the sessions (see [`WriterPriority`]; nice 10
/// and even nice 19 let a writer hold a core for its whole slice against a
/// waking session thread, which showed as tick lateness under load). On
/// Linux a thread's policy and nice value are its own, so this lowers only
/// the writer thread.
fn lower_priority(priority: WriterPriority) {
    #[cfg(target_os = "linux")]
    // SAFETY: sched_setscheduler with pid 0, and setpriority with the
    // thread's own id, act on the calling thread only.
    unsafe {
        match priority {
            WriterPriority::Idle => {
                let param = libc::sched_param { sched_priority: 0 };
                libc::sched_setscheduler(0, libc::SCHED_IDLE, &param);
            }
            WriterPriority::Low => {
                let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
                libc::setpriority(libc::PRIO_PROCESS, tid, 10);
            }
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = priority;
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
    in_flight: Arc<std::sync::atomic::AtomicUsize>,
}

fn fail(stats: &RecorderStats, status: &Mutex<RecordingStatus>, session: u64, e: String) {
    stats.failed.inc();
    let mut s = status.lock().expect("status lock");
    s.state = "failed";
    tracing::error!(session, file = ?s.file, error = %e, "recording failed; the session runs on");
    s.error = Some(e);
}

impl Active {
    fn open(cfg: &RecorderConfig, job: StartJob) -> Result<Active, (Arc<Mutex<RecordingStatus>>, String)> {
        let StartJob { start, status, in_flight } = job;
        let (w, ch, name, size) = match open_part(cfg, &start, 1) {
            Ok(x) => x,
            Err(e) => return Err((status, e)),
        };
        let sw = SessionWriter::new(w, ch, start, cfg);
        let now = Instant::now();
        Ok(Active { sw, name, part: 1, size, part_started: now, next_flush: now + cfg.chunk_interval, dirty: false, rotate: false, status, in_flight })
    }

    /// Closes the chunk when its second is up, and marks the part for
    /// rotation when it is full or old enough.
    fn tick(&mut self, cfg: &RecorderConfig, now: Instant) -> Result<(), String> {
        if now < self.next_flush {
            return Ok(());
        }
        self.next_flush = now + cfg.chunk_interval;
        if !self.dirty {
            return Ok(());
        }
        // Closing the chunk puts everything so far on disk, whole.
        self.sw.w.flush().map_err(|e| format!("writing {}: {e}", self.name))?;
        self.dirty = false;
        let mut status = self.status.lock().expect("status lock");
        status.messages = self.sw.messages;
        status.states = self.sw.states;
        drop(status);
        let full = self.size.load(std::sync::atomic::Ordering::Relaxed) >= cfg.max_bytes
            || self.part_started.elapsed() >= cfg.max_duration;
        // The next part starts with the next state, so that every part holds
        // states (a session that ends now leaves no empty last part).
        self.rotate |= full;
        Ok(())
    }

    /// Finishes this part and opens the next, which draws the whole scene
    /// again.
    fn rotate(&mut self, cfg: &RecorderConfig) -> Result<(), String> {
        self.rotate = false;
        self.part += 1;
        let (w, ch, next, size) = open_part(cfg, &self.sw.start, self.part)?;
        let old = std::mem::replace(&mut self.sw.w, w);
        self.sw.ch = ch;
        self.sw.obstacles_sent = None;
        self.sw.path_sent = None;
        close_part(cfg, old, &self.name)?;
        tracing::info!(session = self.sw.start.session, from = %self.name, to = %next, "recording rotated");
        self.name = next;
        self.size = size;
        self.status.lock().expect("status lock").file = Some(self.name.clone());
        self.part_started = Instant::now();
        Ok(())
    }

    /// Writes one record, starting the next part first when it is due.
    fn write(&mut self, cfg: &RecorderConfig, r: Record) -> Result<(), String> {
        if self.rotate && matches!(r, Record::Tick(_)) {
            self.rotate(cfg)?;
        }
        self.sw.write(r).map_err(|e| format!("writing {}: {e}", self.name))?;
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

/// A writer thread: owns its recordings, writes what they are sent, closes
/// each one's chunk every second and finishes it when asked.
fn worker(cfg: RecorderConfig, rx: Receiver<Job>, queued_states: Arc<std::sync::atomic::AtomicUsize>, stats: Arc<RecorderStats>) {
    let mut active: std::collections::HashMap<u64, Active> = std::collections::HashMap::new();
    let mut last_sweep = Instant::now();
    loop {
        match rx.recv_timeout(SWEEP) {
            Ok(Job::Start(job)) => {
                let session = job.start.session;
                match Active::open(&cfg, *job) {
                    Ok(a) => {
                        active.insert(session, a);
                    }
                    Err((status, e)) => fail(&stats, &status, session, e),
                }
            }
            Ok(Job::Record(session, r)) => {
                if matches!(r, Record::Tick(_)) {
                    queued_states.fetch_sub(1, std::sync::atomic::Ordering::AcqRel);
                }
                if let Some(a) = active.get_mut(&session) {
                    let state = matches!(r, Record::Tick(_));
                    if state {
                        a.in_flight.fetch_sub(1, std::sync::atomic::Ordering::AcqRel);
                    }
                    match a.write(&cfg, r) {
                        Ok(()) if state => stats.states.inc(),
                        Ok(()) => {}
                        Err(e) => {
                            let a = active.remove(&session).expect("present");
                            fail(&stats, &a.status, session, e);
                        }
                    }
                }
            }
            Ok(Job::Finish(session, done)) => {
                if let Some(a) = active.remove(&session) {
                    a.close(&cfg, &stats);
                }
                if let Some(d) = done {
                    let _ = d.send(());
                }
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

//! One recording's file as its writer thread holds it: parts that each
//! stand on their own (header, schemas, the session's metadata, the whole
//! scene), chunks compressed in memory and written whole, and the messages
//! of each record. Also [`LocalRecordings`], the same on the calling thread.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::PathBuf;
use std::sync::atomic::AtomicU64;
use std::sync::Arc;
use std::time::Duration;

use serde::Serialize;

use super::foxglove::{self, Log, Pose, PoseInFrame, Time, FRAME};
use super::schemas::{channels, Channels, EventRecordMessage, MetricsMessage};
use super::{scene, Record, RecorderConfig, RecordingError, StartInfo};
use crate::wire::{EventMessage, EventWire, LeaderModeWire, ObstacleWire, StateFrame};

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
    pub fn create(cfg: &RecorderConfig, starts: Vec<StartInfo>) -> Result<Self, RecordingError> {
        let per_chunk = ((cfg.rate_hz * cfg.chunk_interval.as_secs_f64()).round() as u64).max(1);
        let mut open = Vec::with_capacity(starts.len());
        for start in starts {
            let (w, ch, name, _) = open_part(cfg, &start, 1)?;
            open.push((SessionWriter::new(w, ch, start, cfg), name));
        }
        Ok(LocalRecordings { cfg: cfg.clone(), per_chunk, open })
    }

    /// Writes a record to recording `i` (in the order of the starts).
    pub fn write(&mut self, i: usize, r: Record) -> Result<(), RecordingError> {
        let (sw, name) = self.open.get_mut(i).ok_or_else(|| RecordingError::new(format!("recording {i}"), "no such recording"))?;
        let closes_chunk = matches!(r, Record::State(_)) && (sw.states + 1).is_multiple_of(self.per_chunk);
        sw.write(r).map_err(|e| RecordingError::new(format!("writing {name}"), e))?;
        if closes_chunk {
            sw.w.flush().map_err(|e| RecordingError::new(format!("writing {name}"), e))?;
        }
        Ok(())
    }

    /// Finishes every file. Returns each file and its size.
    pub fn finish(self) -> Result<Vec<(PathBuf, u64)>, RecordingError> {
        let mut files = Vec::with_capacity(self.open.len());
        for (sw, name) in self.open {
            close_part(&self.cfg, sw.w, &name)?;
            let path = self.cfg.dir.join(&name);
            let bytes = std::fs::metadata(&path).map_err(|e| RecordingError::new(name.to_string(), e))?.len();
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
) -> Result<(PathBuf, u64), RecordingError> {
    let mut rec = LocalRecordings::create(cfg, vec![start])?;
    for r in records {
        rec.write(0, r)?;
    }
    Ok(rec.finish()?.remove(0))
}


/// The name of a session's recording; `.partial` until it is finished.
pub fn file_name(session: u64, start_ns: u64) -> String {
    format!("session-{session}-{start_ns}.mcap")
}

pub const PARTIAL: &str = ".partial";

pub(super) struct SessionWriter {
    pub(super) w: mcap::Writer<Counted>,
    pub(super) ch: Channels,
    pub(super) start: StartInfo,
    pub(super) seq: u32,
    pub(super) last_log_time: u64,
    pub(super) messages: u64,
    pub(super) states: u64,
    pub(super) obstacles: Vec<ObstacleWire>,
    /// The sim time at which the whole scene was last written.
    pub(super) obstacles_sent: Option<f64>,
    /// Scene entities to delete with the next state (removed obstacles).
    pub(super) deletions: Vec<String>,
    pub(super) path_sent: Option<LeaderModeWire>,
    pub(super) scene_refresh: Duration,
    pub(super) drawing: scene::Drawing,
    /// Reused for each state's messages.
    pub(super) buf: Vec<u8>,
}

impl SessionWriter {
    pub(super) fn new(w: mcap::Writer<Counted>, ch: Channels, start: StartInfo, cfg: &RecorderConfig) -> Self {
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
            deletions: Vec::new(),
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

    pub(super) fn write(&mut self, r: Record) -> mcap::McapResult<()> {
        match r {
            Record::State(frame) => self.state(&frame),
            Record::Event(e) => self.event(&e),
        }
    }

    fn event(&mut self, e: &EventMessage) -> mcap::McapResult<()> {
        self.track_obstacles(&e.event);
        let log_time = self.log_time(e.sim_time);
        let event = serde_json::to_value(&e.event).expect("events serialise");
        let text = format!("tick {} ({}): {}", e.tick, e.source, event);
        let level = match e.event {
            EventWire::SessionFailed { .. } | EventWire::VehicleFaulted { .. } => foxglove::ERROR,
            EventWire::Contact { .. } | EventWire::TeleopTimedOut => foxglove::WARNING,
            _ => foxglove::INFO,
        };
        let kind = event.get("kind").and_then(|k| k.as_str()).unwrap_or_default().to_string();
        let msg = EventRecordMessage { tick: e.tick, sim_time: e.sim_time, source: e.source.into(), kind, detail: event.to_string() };
        self.put(self.ch.events, log_time, &msg)?;
        let log = Log {
            timestamp: Time::from_nanos(log_time),
            level,
            message: text,
            name: format!("session {}", self.start.session),
            file: String::new(),
            line: 0,
        };
        self.put(self.ch.log, log_time, &log)
    }

    /// Keeps the obstacles drawn in `/scene` as the session has them: each
    /// obstacle event carries the obstacle as it now is. A change is drawn
    /// with the next state.
    fn track_obstacles(&mut self, event: &EventWire) {
        match event {
            EventWire::ObstacleAdded { obstacle } => self.obstacles.push(obstacle.clone()),
            EventWire::ObstacleReplaced { obstacle } | EventWire::ObstacleMoved { obstacle } => {
                if let Some(o) = self.obstacles.iter_mut().find(|o| o.id() == obstacle.id()) {
                    *o = obstacle.clone();
                }
            }
            EventWire::ObstacleRemoved { id } => {
                self.obstacles.retain(|o| o.id() != Some(*id));
                self.deletions.push(scene::obstacle_entity_id(*id));
            }
            _ => return,
        }
        self.obstacles_sent = None;
    }

    fn state(&mut self, t: &StateFrame) -> mcap::McapResult<()> {
        let log_time = self.log_time(t.sim_time);
        let stamp = Time::from_nanos(log_time);
        // The whole scene (obstacles, path) again every `scene_refresh` of
        // sim time, so that a player seeking anywhere finds all of it
        // within that much of the recording before.
        let refresh = self.scene_refresh.as_secs_f64();
        let obstacles_due = self.obstacles_sent.is_none_or(|at| t.sim_time - at >= refresh || t.sim_time < at);
        if obstacles_due {
            self.obstacles_sent = Some(t.sim_time);
        }
        let forces = t.forces.as_deref().unwrap_or_default();
        let path_changed = obstacles_due || self.path_sent.as_ref() != Some(&t.leader.mode);
        let mut buf = std::mem::take(&mut self.buf);
        buf.clear();
        let state = scene::SceneState {
            stamp,
            deletions: &self.deletions,
            vehicles: &t.vehicles,
            forces,
            leader: t.leader.position,
            obstacles: obstacles_due.then_some(&self.obstacles[..]),
            path: path_changed.then_some(&t.leader.mode),
        };
        scene::write_scene(&mut buf, &self.drawing, &state);
        let result = self.put_raw(self.ch.scene, log_time, &buf);
        self.deletions.clear();
        buf.clear();
        scene::write_vehicles(&mut buf, t.tick, t.sim_time, &t.vehicles, forces);
        let result = result.and_then(|()| self.put_raw(self.ch.vehicles, log_time, &buf));
        self.buf = buf;
        result?;
        if path_changed {
            self.path_sent = Some(t.leader.mode.clone());
        }

        let l = t.leader.position;
        let pose = PoseInFrame {
            timestamp: stamp,
            frame_id: FRAME.into(),
            pose: Pose::planar(l.x, l.y, 0.0, t.leader.velocity.y.atan2(t.leader.velocity.x)),
        };
        self.put(self.ch.leader, log_time, &pose)?;
        // Frames for the leader and each vehicle, so that a 3D view can
        // follow any of them.
        let yaw = t.leader.velocity.y.atan2(t.leader.velocity.x);
        let mut buf = std::mem::take(&mut self.buf);
        buf.clear();
        scene::write_tf(&mut buf, &self.drawing, stamp, l, yaw, &t.vehicles);
        let result = self.put_raw(self.ch.tf, log_time, &buf);
        self.buf = buf;
        result?;
        let metrics = MetricsMessage { tick: t.tick, sim_time: t.sim_time, metrics: t.metrics };
        let mut metrics = serde_json::to_value(&metrics).expect("metrics serialise");
        strip_nulls(&mut metrics);
        self.put(self.ch.metrics, log_time, &metrics)?;
        self.states += 1;
        Ok(())
    }
}

/// Leaves out the fields that have no value: players read a field's one
/// type from the schema, and a `null` is not of it.
pub fn strip_nulls(v: &mut serde_json::Value) {
    match v {
        serde_json::Value::Object(o) => {
            o.retain(|_, x| !x.is_null());
            o.values_mut().for_each(strip_nulls);
        }
        serde_json::Value::Array(a) => a.iter_mut().for_each(strip_nulls),
        _ => {}
    }
}

/// The file as the MCAP writer sees it: buffered, written strictly in
/// order (the writer is told not to seek, so that each chunk is compressed
/// into memory and then written whole, with no patching of its header
/// afterwards and no system call to ask where the file is), and keeping
/// its length where the writer thread can read it for rotation by size.
pub(super) struct Counted {
    inner: BufWriter<File>,
    cur: u64,
    len: Arc<AtomicU64>,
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
pub(super) type Part = (mcap::Writer<Counted>, Channels, String, Arc<AtomicU64>);

pub(super) fn open_part(cfg: &RecorderConfig, start: &StartInfo, part: u32) -> Result<Part, RecordingError> {
    let name = part_name(start.session, start.start_ns, part);
    std::fs::create_dir_all(&cfg.dir).map_err(|e| RecordingError::new(format!("creating {}", cfg.dir.display()), e))?;
    let path = cfg.dir.join(format!("{name}{PARTIAL}"));
    let file = File::create_new(&path).map_err(|e| RecordingError::new(format!("creating {}", path.display()), e))?;
    let options = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .compression_threads(0)
        .compression_level(1)
        // A chunk is compressed into memory and written whole; it is closed
        // every second, or sooner past this many bytes.
        .disable_seeking(true)
        .chunk_size(Some(256 << 10))
        .library(format!("formation {}", env!("CARGO_PKG_VERSION")));
    let len = Arc::new(AtomicU64::new(0));
    let mut w = options
        .create(Counted { inner: BufWriter::with_capacity(64 << 10, file), cur: 0, len: len.clone() })
        .map_err(|e| RecordingError::new(format!("starting {name}"), e))?;
    let mut meta = BTreeMap::new();
    meta.insert("spec".to_string(), start.spec_json.clone());
    meta.insert("session".to_string(), start.session.to_string());
    meta.insert("start_ns".to_string(), start.start_ns.to_string());
    meta.insert("part".to_string(), part.to_string());
    if let Some(n) = &start.name {
        meta.insert("name".to_string(), n.clone());
    }
    // The metadata first: written after the schemas and channels, it would
    // close a chunk holding only those, a chunk without messages or message
    // indexes, which players refuse.
    w.write_metadata(&mcap::records::Metadata { name: "session".into(), metadata: meta })
        .map_err(|e| RecordingError::new(format!("writing the metadata of {name}"), e))?;
    let ch = channels(&mut w).map_err(|e| RecordingError::new(format!("writing the header of {name}"), e))?;
    Ok((w, ch, name, len))
}

/// Finishes a part and gives it its final name.
pub(super) fn close_part(cfg: &RecorderConfig, mut w: mcap::Writer<Counted>, name: &str) -> Result<(), RecordingError> {
    w.finish().map_err(|e| RecordingError::new(format!("finishing {name}"), e))?;
    drop(w);
    let partial = cfg.dir.join(format!("{name}{PARTIAL}"));
    std::fs::rename(&partial, cfg.dir.join(name)).map_err(|e| RecordingError::new(format!("renaming {}", partial.display()), e))
}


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

use super::{Record, RecorderConfig, RecordingError};
use crate::channels::{Channel, Encoder, StartInfo, TOPICS};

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
        let (sw, name) =
            self.open.get_mut(i).ok_or_else(|| RecordingError::new(format!("recording {i}"), "no such recording"))?;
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
    /// The MCAP channel id of each [`Channel`].
    pub(super) ch: Channels,
    pub(super) start: StartInfo,
    pub(super) seq: u32,
    pub(super) messages: u64,
    pub(super) states: u64,
    pub(super) encoder: Encoder,
}

/// The MCAP channel id of each [`Channel`], by its number.
pub(super) type Channels = [u16; TOPICS.len()];

impl SessionWriter {
    pub(super) fn new(w: mcap::Writer<Counted>, ch: Channels, start: StartInfo, cfg: &RecorderConfig) -> Self {
        SessionWriter {
            w,
            ch,
            encoder: Encoder::new(&start, cfg.scene_refresh, cfg.scene_forces),
            start,
            seq: 0,
            messages: 0,
            states: 0,
        }
    }

    pub(super) fn write(&mut self, r: Record) -> mcap::McapResult<()> {
        let SessionWriter { w, ch, seq, messages, encoder, .. } = self;
        let mut put = |channel: Channel, log_time: u64, data: &[u8]| {
            *seq = seq.wrapping_add(1);
            *messages += 1;
            let header = mcap::records::MessageHeader {
                channel_id: ch[channel as usize],
                sequence: *seq,
                log_time,
                publish_time: log_time,
            };
            w.write_to_known_channel(&header, data)
        };
        match r {
            Record::State(frame) => {
                encoder.state(&frame, &mut put)?;
                self.states += 1;
                Ok(())
            }
            Record::Event(e) => encoder.event(&e, &mut put),
        }
    }

    /// Goes on in the next part, whose scene is drawn whole with its first
    /// state. Returns the part before.
    pub(super) fn continue_in(&mut self, w: mcap::Writer<Counted>, ch: Channels) -> mcap::Writer<Counted> {
        self.ch = ch;
        self.encoder.redraw();
        std::mem::replace(&mut self.w, w)
    }
}

/// Adds the schema and channel of every topic.
fn channels<W: std::io::Write + std::io::Seek>(w: &mut mcap::Writer<W>) -> mcap::McapResult<Channels> {
    let none = BTreeMap::new();
    let mut ids = [0u16; TOPICS.len()];
    for (id, c) in ids.iter_mut().zip(Channel::ALL) {
        let (schema, data) = c.schema();
        let schema_id = w.add_schema(schema, "jsonschema", data)?;
        *id = w.add_channel(schema_id, c.topic(), "json", &none)?;
    }
    Ok(ids)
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
        .compression(cfg.compression.to_mcap())
        .compression_threads(0)
        .compression_level(1)
        // A chunk is compressed into memory and written whole; it is closed
        // every `chunk_interval`, or sooner past this many bytes.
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
    // What `formation-server replay --fill` needs to write the states a
    // busy writer skipped as this writer would have.
    meta.insert("state_rate_hz".to_string(), cfg.rate_hz.to_string());
    meta.insert("scene_refresh_s".to_string(), cfg.scene_refresh.as_secs_f64().to_string());
    meta.insert("scene_forces".to_string(), cfg.scene_forces.to_string());
    if let Some(n) = &start.name {
        meta.insert("name".to_string(), n.clone());
    }
    // A fork starts from its parent's state at a tick, not from its spec.
    if let Some(o) = &start.origin {
        meta.insert("forked_from_session".to_string(), o.parent.to_string());
        meta.insert("forked_at_tick".to_string(), o.tick.to_string());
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
    std::fs::rename(&partial, cfg.dir.join(name))
        .map_err(|e| RecordingError::new(format!("renaming {}", partial.display()), e))
}

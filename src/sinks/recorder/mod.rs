//! Recording a session to MCAP, as a sink. The session hands the frames and
//! events it captured for every sink to a bounded queue and never waits;
//! one of the pool's writer threads, which owns the recording, encodes them
//! as JSON and writes the file, closing a zstd chunk at least every half
//! second so that a crash loses less than a second. The simulation does not know this
//! exists.
//!
//! - `pool`: the writer threads, and [`Recorder`], the session's end (the sink).
//! - `writer`: one recording's file: parts, chunks, rotation, the messages.
//!
//! What each state and event becomes on each channel is
//! [`crate::channels`], shared with the live Foxglove WebSocket.
//! - `files`: names, listing, crash recovery, retention.
//! - `replay`: a recording's spec and command log back through the core.

pub mod files;
mod pool;
pub mod replay;
mod upkeep;
pub(crate) mod writer;

pub use crate::channels::StartInfo;
pub use pool::{Recorder, RecorderPool, MAX_STATES_IN_FLIGHT, MAX_WORKER_STATES, MAX_WORKER_VEHICLE_STATES};
pub use upkeep::RecordingsFolder;
pub use writer::{file_name, part_name, write_recording, LocalRecordings, PARTIAL};

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use crate::wire::{EventMessage, StateFrame};

/// How recordings are written.
#[derive(Debug, Clone, PartialEq)]
pub struct RecorderConfig {
    /// Where recordings go. Default `recordings` in the working directory.
    pub dir: PathBuf,
    /// States recorded per simulated second (decimated from the tick rate). Default 10.
    pub rate_hz: f64,
    /// A chunk is closed at least this often, so that a crash loses less
    /// than a second. Default 0.5 s.
    pub chunk_interval: Duration,
    /// The whole scene (obstacles, the leader's path) is written again
    /// this often in *sim* time, so that a player that seeks sees it.
    /// Default 5 s.
    pub scene_refresh: Duration,
    /// Records waiting for a writer thread (states are capped far lower, see
    /// [`MAX_STATES_IN_FLIGHT`], [`MAX_WORKER_STATES`] and
    /// [`MAX_WORKER_VEHICLE_STATES`]); a recording
    /// that falls this far behind on commands stops with an error. Default
    /// 65,536 per writer thread: at most some 20 MB of commands, and
    /// minutes of a busy machine's worth of them.
    pub queue: usize,
    /// Draw each vehicle's control as an arrow in `/scene`. Default off.
    pub scene_forces: bool,
    /// How the writer threads share the CPU with the sessions. Default
    /// [`WriterPriority::Low`].
    pub priority: WriterPriority,
    /// How chunks are compressed. Default [`RecordingCompression::Zstd`].
    pub compression: RecordingCompression,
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
            chunk_interval: Duration::from_millis(500),
            scene_refresh: Duration::from_secs(5),
            queue: 65_536,
            scene_forces: false,
            max_bytes: 1 << 30,
            max_duration: Duration::from_secs(3600),
            retention: files::Retention { max_total_bytes: 10 << 30, max_age: None },
            priority: WriterPriority::Low,
            compression: RecordingCompression::Zstd,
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

/// How a recording's chunks are compressed. Every reader of MCAP takes
/// all three; they trade the writers' CPU against disk (`cargo bench
/// --bench record`, 500 recordings side by side: zstd 113 µs a 12-vehicle
/// state and 2,674 bytes per vehicle-second, lz4 58 µs and 4,813 bytes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RecordingCompression {
    /// zstd level 1: the smallest files.
    Zstd,
    /// lz4: about half the writers' time, 1.8 times the bytes.
    Lz4,
    /// Uncompressed chunks.
    None,
}

impl RecordingCompression {
    pub fn to_mcap(self) -> Option<mcap::Compression> {
        match self {
            RecordingCompression::Zstd => Some(mcap::Compression::Zstd),
            RecordingCompression::Lz4 => Some(mcap::Compression::Lz4),
            RecordingCompression::None => None,
        }
    }
}

impl std::str::FromStr for RecordingCompression {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "zstd" => Ok(RecordingCompression::Zstd),
            "lz4" => Ok(RecordingCompression::Lz4),
            "none" => Ok(RecordingCompression::None),
            _ => Err(format!("must be zstd, lz4 or none, got {s:?}")),
        }
    }
}

/// Why a recording could not be written: what was being done to which
/// file, and the error that stopped it.
#[derive(Debug, thiserror::Error)]
#[error("{doing}: {source}")]
pub struct RecordingError {
    pub doing: String,
    #[source]
    pub source: Box<dyn std::error::Error + Send + Sync>,
}

impl RecordingError {
    pub fn new(doing: impl Into<String>, source: impl Into<Box<dyn std::error::Error + Send + Sync>>) -> Self {
        RecordingError { doing: doing.into(), source: source.into() }
    }
}

/// What a session hands to its recording: shared with the other sinks,
/// encoded on the writer thread.
#[derive(Debug, Clone)]
pub enum Record {
    /// A state, with its force breakdown.
    State(Arc<StateFrame>),
    /// A command applied or something that happened. Obstacle events also
    /// keep the recording's picture of the obstacles up to date.
    Event(Arc<EventMessage>),
}

/// The state of a world as a record: what `/scene`, `/vehicles`, `/leader`
/// and `/metrics` are made from.
pub fn state_record(world: &formation_core::World) -> Record {
    Record::State(Arc::new(StateFrame::capture(0, world, 0, false, true)))
}

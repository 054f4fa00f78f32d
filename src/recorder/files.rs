//! The recordings folder: names that cannot escape it, listing with each
//! file's summary, and the recovery of files a crash left unfinished.
//! Everything here is blocking file work; the server calls it off the
//! async runtime.

use std::fs::File;
use std::io::{BufWriter, Read, Seek};
use std::path::{Path, PathBuf};

use enumset::enum_set;
use schemars::JsonSchema;
use serde::Serialize;

use super::PARTIAL;

/// A recording in the folder.
#[derive(Debug, Clone, PartialEq, Serialize, JsonSchema)]
pub struct RecordingInfo {
    pub name: String,
    /// The session it records, from its name.
    pub session: Option<u64>,
    /// Bytes.
    pub size: u64,
    /// `finished`, `recovered` (rewritten after a crash), or `recording`
    /// (still being written; its summary is not there yet).
    pub state: &'static str,
    pub message_count: Option<u64>,
    /// Log time of the first and last message, nanoseconds since the Unix epoch.
    pub start_ns: Option<u64>,
    pub end_ns: Option<u64>,
}

/// Whether `name` is one of ours: a plain file name (no separators, no
/// leading dot, nothing but letters, digits, `-`, `_` and `.`) ending in
/// `.mcap` or `.mcap.partial`. Anything else could reach outside the folder
/// once decoded, so it is refused before any path is built.
pub fn valid_name(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= 200
        && !name.starts_with('.')
        && !name.contains("..")
        && name.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
        && (name.ends_with(".mcap") || name.ends_with(".mcap.partial"))
}

/// The session number in `session-{id}-{start}[.recovered].mcap[.partial]`.
fn session_of(name: &str) -> Option<u64> {
    name.strip_prefix("session-")?.split('-').next()?.parse().ok()
}

/// The message count and time span from a finished file's summary, read
/// from its end without loading the rest.
pub fn summary(path: &Path) -> Option<(u64, u64, u64)> {
    use mcap::sans_io::summary_reader::{SummaryReadEvent, SummaryReader};
    let mut file = File::open(path).ok()?;
    let mut reader = SummaryReader::new();
    while let Some(event) = reader.next_event() {
        match event.ok()? {
            SummaryReadEvent::ReadRequest(need) => {
                let n = file.read(reader.insert(need)).ok()?;
                reader.notify_read(n);
            }
            SummaryReadEvent::SeekRequest(to) => {
                let pos = file.seek(to).ok()?;
                reader.notify_seeked(pos);
            }
        }
    }
    let stats = reader.finish()?.stats?;
    Some((stats.message_count, stats.message_start_time, stats.message_end_time))
}

/// Every recording in `dir`, by name.
pub fn list(dir: &Path) -> std::io::Result<Vec<RecordingInfo>> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e),
    };
    let mut out = Vec::new();
    for e in entries {
        let e = e?;
        let name = e.file_name().to_string_lossy().into_owned();
        if !valid_name(&name) || !e.file_type().is_ok_and(|t| t.is_file()) {
            continue;
        }
        // A part may be renamed between the listing and this look at it.
        let size = match e.metadata() {
            Ok(m) => m.len(),
            Err(err) if err.kind() == std::io::ErrorKind::NotFound => continue,
            Err(err) => return Err(err),
        };
        let (state, stats) = if name.ends_with(PARTIAL) {
            ("recording", None)
        } else if name.contains(".recovered.") {
            ("recovered", summary(&e.path()))
        } else {
            ("finished", summary(&e.path()))
        };
        out.push(RecordingInfo {
            session: session_of(&name),
            name,
            size,
            state,
            message_count: stats.map(|s| s.0),
            start_ns: stats.map(|s| s.1),
            end_ns: stats.map(|s| s.2),
        });
    }
    out.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(out)
}

/// What recovery did with one unfinished file.
#[derive(Debug, Clone, PartialEq)]
pub struct Recovered {
    pub from: String,
    pub to: String,
    pub messages: u64,
}

/// Rewrites every `.partial` file in `dir` (left by a crash: the server
/// calls this before it starts sessions) as a valid, indexed file holding
/// everything up to the last complete chunk, and removes the partial one.
pub fn recover(dir: &Path) -> Vec<Result<Recovered, String>> {
    let Ok(entries) = std::fs::read_dir(dir) else { return Vec::new() };
    let mut partials: Vec<PathBuf> = entries
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.file_name().is_some_and(|n| n.to_string_lossy().ends_with(PARTIAL)))
        .collect();
    partials.sort();
    partials.into_iter().map(|p| recover_file(&p)).collect()
}

fn recover_file(partial: &Path) -> Result<Recovered, String> {
    let from = partial.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let base = from.trim_end_matches(PARTIAL).trim_end_matches(".mcap");
    let to = format!("{base}.recovered.mcap");
    let target = partial.with_file_name(&to);
    let bytes = std::fs::read(partial).map_err(|e| format!("{from}: {e}"))?;
    let options = enum_set!(mcap::read::Options::IgnoreEndMagic);

    let out = File::create(&target).map_err(|e| format!("{to}: {e}"))?;
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .compression_threads(0)
        .library(format!("formation {} (recovered)", env!("CARGO_PKG_VERSION")))
        .create(BufWriter::new(out))
        .map_err(|e| format!("{to}: {e}"))?;
    // Metadata first: it sits between chunks, and a truncated tail ends the scan.
    if let Ok(reader) = mcap::read::LinearReader::new_with_options(&bytes, options) {
        for record in reader {
            match record {
                Ok(mcap::records::Record::Metadata(m)) => {
                    w.write_metadata(&m).map_err(|e| format!("{to}: {e}"))?;
                }
                Ok(_) => {}
                Err(_) => break,
            }
        }
    }
    let mut messages = 0;
    if let Ok(stream) = mcap::MessageStream::new_with_options(&bytes, options) {
        for m in stream {
            // The first error is where the crash cut the file: a chunk that
            // was not closed. Everything before it is whole.
            let Ok(m) = m else { break };
            w.write(&m).map_err(|e| format!("{to}: {e}"))?;
            messages += 1;
        }
    }
    w.finish().map_err(|e| format!("{to}: {e}"))?;
    drop(w);
    std::fs::remove_file(partial).map_err(|e| format!("{from}: {e}"))?;
    Ok(Recovered { from, to, messages })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_cannot_leave_the_folder() {
        for good in ["session-1-2.mcap", "session-1-2.recovered.mcap", "session-3-4.mcap.partial", "a_b-c.mcap"] {
            assert!(valid_name(good), "{good}");
        }
        for bad in [
            "", "../x.mcap", "..mcap", "a/b.mcap", "a\\b.mcap", ".hidden.mcap", "x.txt", "x.mcap/..", "%2e%2e.mcap",
            "/etc/passwd", "session-1.mcap\0", "x .mcap",
        ] {
            assert!(!valid_name(bad), "{bad:?}");
        }
        assert_eq!(session_of("session-12-99.recovered.mcap"), Some(12));
        assert_eq!(session_of("other.mcap"), None);
    }
}

//! The recordings folder: names that cannot escape it, listing with each
//! file's summary, the recovery of files a crash left unfinished, and the
//! retention budget that keeps the folder from growing without bound.
//! Everything here is blocking file work; the server calls it off the
//! async runtime.

use std::fs::File;
use std::io::{BufWriter, Read, Seek};
use std::path::{Path, PathBuf};

use enumset::enum_set;

use super::{RecordingError, PARTIAL};
use crate::wire::RecordingInfo;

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

/// Whether recording `name` (a valid name) is in `dir`, finished or still
/// being written.
pub fn here(dir: &Path, name: &str) -> bool {
    valid_name(name) && (plain_file(&dir.join(name)) || plain_file(&dir.join(format!("{name}{PARTIAL}"))))
}

/// A server's hold on its recordings folder, released when dropped (or
/// when the process ends, however it ends): `.lock` in the folder, locked
/// with `flock`, holding the server's process id.
#[derive(Debug)]
pub struct FolderLock {
    _file: File,
}

/// Why the recordings folder could not be taken.
#[derive(Debug)]
pub enum LockError {
    /// Another server has it: this one must not start.
    Held(String),
    /// The folder or its lock file cannot be made; recordings will fail
    /// one by one, saying why, and the server runs without them.
    Unusable(String),
}

/// Takes the recordings folder for this server, or says which server has
/// it. Creates the folder if need be.
pub fn lock_folder(dir: &Path) -> Result<FolderLock, LockError> {
    use std::io::Write;
    std::fs::create_dir_all(dir).map_err(|e| LockError::Unusable(format!("creating {}: {e}", dir.display())))?;
    let path = dir.join(".lock");
    let mut file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(|e| LockError::Unusable(format!("opening {}: {e}", path.display())))?;
    // An exclusive advisory lock (flock on Linux), released when the file
    // is closed: by this server's exit, however it ends.
    if let Err(e) = file.try_lock() {
        if let std::fs::TryLockError::Error(e) = e {
            return Err(LockError::Unusable(format!("locking {}: {e}", path.display())));
        }
        let mut holder = String::new();
        let _ = file.read_to_string(&mut holder);
        let holder = holder.trim();
        let who = if holder.is_empty() {
            "another formation-server".to_string()
        } else {
            format!("another formation-server (pid {holder})")
        };
        return Err(LockError::Held(format!(
            "{who} is using the recordings folder {}: two servers on one folder would take each other's recordings for a crash's leftovers. \
             Give this one its own --recordings-dir",
            dir.display()
        )));
    }
    file.set_len(0)
        .and_then(|()| file.seek(std::io::SeekFrom::Start(0)))
        .and_then(|_| writeln!(file, "{}", std::process::id()))
        .map_err(|e| LockError::Unusable(format!("writing {}: {e}", path.display())))?;
    Ok(FolderLock { _file: file })
}

/// Whether `path` is a plain file itself: not a link (to a file or not),
/// not a folder, pipe or device. Only such files are recordings.
pub fn plain_file(path: &Path) -> bool {
    std::fs::symlink_metadata(path).is_ok_and(|m| m.file_type().is_file())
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

/// Our files in `dir` (valid names, plain files) with their metadata; none
/// when there is no folder yet.
fn ours(dir: &Path) -> std::io::Result<Vec<(String, std::fs::Metadata)>> {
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
        match e.metadata() {
            Ok(m) => out.push((name, m)),
            Err(err) if err.kind() == std::io::ErrorKind::NotFound => {}
            Err(err) => return Err(err),
        }
    }
    Ok(out)
}

/// Every recording in `dir`, by name.
pub fn list(dir: &Path) -> std::io::Result<Vec<RecordingInfo>> {
    let mut out = Vec::new();
    for (name, meta) in ours(dir)? {
        let size = meta.len();
        let path = dir.join(&name);
        let (state, stats) = if name.ends_with(PARTIAL) {
            ("recording", None)
        } else if name.contains(".recovered.") {
            ("recovered", summary(&path))
        } else {
            ("finished", summary(&path))
        };
        out.push(RecordingInfo {
            session: session_of(&name),
            name,
            size,
            state,
            message_count: stats.map(|s| s.0),
            start_ns: stats.map(|s| s.1),
            end_ns: stats.map(|s| s.2),
            node: None,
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
pub fn recover(dir: &Path) -> Vec<Result<Recovered, RecordingError>> {
    let Ok(entries) = std::fs::read_dir(dir) else { return Vec::new() };
    let mut partials: Vec<PathBuf> = entries
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.file_name().is_some_and(|n| n.to_string_lossy().ends_with(PARTIAL)))
        .collect();
    partials.sort();
    partials.into_iter().map(|p| recover_file(&p)).collect()
}

fn recover_file(partial: &Path) -> Result<Recovered, RecordingError> {
    let from = partial.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let base = from.trim_end_matches(PARTIAL).trim_end_matches(".mcap");
    let to = format!("{base}.recovered.mcap");
    let target = partial.with_file_name(&to);
    let bytes = std::fs::read(partial).map_err(|e| RecordingError::new(from.to_string(), e))?;
    let out = File::create(&target).map_err(|e| RecordingError::new(to.to_string(), e))?;
    let messages = rewrite(&bytes, out, "recovered").map_err(|e| RecordingError::new(to.to_string(), e))?;
    std::fs::remove_file(partial).map_err(|e| RecordingError::new(from.to_string(), e))?;
    Ok(Recovered { from, to, messages })
}

/// Writes a recording that is still being written (or was cut by a crash)
/// to `target` as a valid, indexed file holding everything up to its last
/// complete chunk: what a player can open while the session runs. Returns
/// the messages it holds.
pub fn snapshot(partial: &Path, target: &Path) -> Result<u64, RecordingError> {
    let what = || target.display().to_string();
    let bytes = std::fs::read(partial).map_err(|e| RecordingError::new(partial.display().to_string(), e))?;
    let out = File::create_new(target).map_err(|e| RecordingError::new(what(), e))?;
    rewrite(&bytes, out, "snapshot").map_err(|e| RecordingError::new(what(), e))
}

/// The records of a (possibly unfinished) file, up to the first that does
/// not read whole, written again as a finished, indexed file.
fn rewrite(bytes: &[u8], out: File, how: &str) -> mcap::McapResult<u64> {
    let options = enum_set!(mcap::read::Options::IgnoreEndMagic);
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .compression_threads(0)
        .library(format!("formation {} ({how})", env!("CARGO_PKG_VERSION")))
        .create(BufWriter::new(out))?;
    // Metadata first: it sits between chunks, and a truncated tail ends the scan.
    if let Ok(reader) = mcap::read::LinearReader::new_with_options(bytes, options) {
        for record in reader {
            match record {
                Ok(mcap::records::Record::Metadata(m)) => w.write_metadata(&m)?,
                Ok(_) => {}
                Err(_) => break,
            }
        }
    }
    let mut messages = 0;
    if let Ok(stream) = mcap::MessageStream::new_with_options(bytes, options) {
        for m in stream {
            // The first error is where the file was cut: a chunk that was
            // not closed (yet). Everything before it is whole.
            let Ok(m) = m else { break };
            w.write(&m)?;
            messages += 1;
        }
    }
    w.finish()?;
    Ok(messages)
}

/// How much the recordings folder may keep.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Retention {
    /// All recordings together, in bytes, the ones being written included.
    pub max_total_bytes: u64,
    /// Finished recordings older than this (since they were last written)
    /// are deleted. `None`: kept until the size budget needs the room.
    pub max_age: Option<std::time::Duration>,
}

/// A recording that [`prune`] deleted, and why.
#[derive(Debug, Clone, PartialEq)]
pub struct Pruned {
    pub name: String,
    pub size: u64,
    /// `age` or `size`.
    pub reason: &'static str,
}

/// What [`prune`] found and did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PruneOutcome {
    pub deleted: Vec<Pruned>,
    /// Bytes of recordings in the folder afterwards.
    pub total_bytes: u64,
    /// Bytes of recordings still being written, which are never deleted.
    pub active_bytes: u64,
}

/// Deletes finished recordings (ours only: valid names, `.mcap`, never
/// `.partial`) older than the age limit, then the oldest ones until the
/// folder fits its size budget. Recordings being written are counted but
/// never deleted, so a folder can stay above budget while they run.
pub fn prune(dir: &Path, retention: Retention, now: std::time::SystemTime) -> std::io::Result<PruneOutcome> {
    let mut finished = Vec::new();
    let mut out = PruneOutcome::default();
    for (name, meta) in ours(dir)? {
        out.total_bytes += meta.len();
        if name.ends_with(PARTIAL) {
            out.active_bytes += meta.len();
        } else {
            let modified = meta.modified().unwrap_or(now);
            finished.push((modified, name, meta.len()));
        }
    }
    // Oldest first; the name breaks ties so that the order is stable.
    finished.sort();
    let mut keep = Vec::with_capacity(finished.len());
    for (modified, name, size) in finished {
        let age = now.duration_since(modified).unwrap_or_default();
        if retention.max_age.is_some_and(|max| age > max) {
            delete(dir, name, size, "age", &mut out)?;
        } else {
            keep.push((name, size));
        }
    }
    for (name, size) in keep {
        if out.total_bytes <= retention.max_total_bytes {
            break;
        }
        delete(dir, name, size, "size", &mut out)?;
    }
    Ok(out)
}

fn delete(dir: &Path, name: String, size: u64, reason: &'static str, out: &mut PruneOutcome) -> std::io::Result<()> {
    match std::fs::remove_file(dir.join(&name)) {
        Ok(()) => {}
        // Deleted over HTTP in the meantime.
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(e),
    }
    out.total_bytes -= size.min(out.total_bytes);
    out.deleted.push(Pruned { name, size, reason });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::{Duration, SystemTime};

    fn folder(files: &[(&str, usize, u64)]) -> PathBuf {
        static N: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let dir = std::env::temp_dir().join(format!(
            "formation-prune-{}-{}",
            std::process::id(),
            N.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
        ));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let now = SystemTime::now();
        for &(name, size, age_s) in files {
            let path = dir.join(name);
            std::fs::write(&path, vec![0u8; size]).unwrap();
            let f = File::options().write(true).open(&path).unwrap();
            f.set_modified(now - Duration::from_secs(age_s)).unwrap();
        }
        dir
    }

    fn names(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> =
            std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        v.sort();
        v
    }

    #[test]
    fn the_oldest_finished_recordings_go_first_until_the_folder_fits() {
        let dir = folder(&[
            ("session-1-1.mcap", 400, 300),
            ("session-2-2.recovered.mcap", 300, 200),
            ("session-3-3.mcap", 200, 100),
            ("session-4-4.mcap.partial", 500, 400),
            ("notes.txt", 10_000, 1000),
        ]);
        let r = Retention { max_total_bytes: 900, max_age: None };
        let out = prune(&dir, r, SystemTime::now()).unwrap();
        let deleted: Vec<&str> = out.deleted.iter().map(|p| p.name.as_str()).collect();
        assert_eq!(deleted, ["session-1-1.mcap", "session-2-2.recovered.mcap"]);
        assert!(out.deleted.iter().all(|p| p.reason == "size"));
        assert_eq!(out.total_bytes, 700);
        assert_eq!(out.active_bytes, 500);
        // Not ours, and being written: left alone.
        assert_eq!(names(&dir), ["notes.txt", "session-3-3.mcap", "session-4-4.mcap.partial"]);
        // Within budget now: nothing more goes.
        assert!(prune(&dir, r, SystemTime::now()).unwrap().deleted.is_empty());
    }

    #[test]
    fn recordings_being_written_are_never_deleted_even_over_budget() {
        let dir = folder(&[("session-1-1.mcap.partial", 800, 10), ("session-2-2.mcap", 100, 5)]);
        let out = prune(&dir, Retention { max_total_bytes: 100, max_age: None }, SystemTime::now()).unwrap();
        assert_eq!(out.deleted.len(), 1);
        assert_eq!(out.total_bytes, 800);
        assert_eq!(names(&dir), ["session-1-1.mcap.partial"]);
    }

    #[test]
    fn old_recordings_go_whatever_the_size() {
        let dir = folder(&[
            ("session-1-1.mcap", 10, 7200),
            ("session-2-2.mcap", 10, 60),
            ("session-3-3.mcap.partial", 10, 9000),
        ]);
        let r = Retention { max_total_bytes: u64::MAX, max_age: Some(Duration::from_secs(3600)) };
        let out = prune(&dir, r, SystemTime::now()).unwrap();
        assert_eq!(out.deleted, [Pruned { name: "session-1-1.mcap".into(), size: 10, reason: "age" }]);
        assert_eq!(names(&dir), ["session-2-2.mcap", "session-3-3.mcap.partial"]);
    }

    #[test]
    fn a_missing_folder_is_empty() {
        let out = prune(
            Path::new("/nonexistent/formation"),
            Retention { max_total_bytes: 0, max_age: None },
            SystemTime::now(),
        )
        .unwrap();
        assert_eq!(out, PruneOutcome::default());
    }

    #[test]
    fn names_cannot_leave_the_folder() {
        for good in ["session-1-2.mcap", "session-1-2.recovered.mcap", "session-3-4.mcap.partial", "a_b-c.mcap"] {
            assert!(valid_name(good), "{good}");
        }
        for bad in [
            "",
            "../x.mcap",
            "..mcap",
            "a/b.mcap",
            "a\\b.mcap",
            ".hidden.mcap",
            "x.txt",
            "x.mcap/..",
            "%2e%2e.mcap",
            "/etc/passwd",
            "session-1.mcap\0",
            "x .mcap",
        ] {
            assert!(!valid_name(bad), "{bad:?}");
        }
        assert_eq!(session_of("session-12-99.recovered.mcap"), Some(12));
        assert_eq!(session_of("other.mcap"), None);
    }
}

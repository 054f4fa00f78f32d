//! `/v1/recordings`: the recordings folder over HTTP. Names are checked
//! before any path is built, so nothing outside the folder can be reached;
//! downloads stream with `Content-Length` and serve `Range` requests. A
//! recording still being written is served as a snapshot: a valid, indexed
//! file up to its last closed chunk, kept while it is being read so that a
//! player's range requests all see the same file.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::Response;
use axum::Json;

use super::error::{ApiError, ApiPath};
use super::App;
use crate::sinks::recorder::{files, PARTIAL};
use crate::wire::ErrorCode;
use crate::wire::RecordingInfo;

/// A snapshot is reused while it was read in the last this long.
const SNAPSHOT_KEPT: Duration = Duration::from_secs(30);
/// Snapshots kept at once; the least recently read goes first.
const MAX_SNAPSHOTS: usize = 8;
/// Where snapshots are made, inside the recordings folder (a name that is
/// not a recording's, so that listing and retention pass it by).
const SNAPSHOTS: &str = ".snapshots";

struct Snapshot {
    path: PathBuf,
    last_read: Instant,
}

/// The snapshots of recordings being written, by final name. A std mutex,
/// held only to look up, insert or evict, never across an `.await`.
#[derive(Default)]
pub(super) struct Snapshots {
    kept: Mutex<HashMap<String, Snapshot>>,
}

impl Snapshots {
    /// Clears what an earlier run left.
    pub(super) fn new(dir: Option<&Path>) -> Self {
        if let Some(dir) = dir {
            let _ = std::fs::remove_dir_all(dir.join(SNAPSHOTS));
        }
        Snapshots::default()
    }

    fn kept(&self) -> std::sync::MutexGuard<'_, HashMap<String, Snapshot>> {
        self.kept.lock().expect("the snapshot list is never poisoned")
    }

    /// Forgets the snapshots not read lately, and the oldest beyond the cap.
    /// A reader that still has one open keeps reading it.
    fn evict(kept: &mut HashMap<String, Snapshot>, now: Instant) {
        kept.retain(|_, s| {
            let fresh = now.duration_since(s.last_read) < SNAPSHOT_KEPT;
            if !fresh {
                let _ = std::fs::remove_file(&s.path);
            }
            fresh
        });
        while kept.len() >= MAX_SNAPSHOTS {
            let Some(oldest) = kept.iter().min_by_key(|(_, s)| s.last_read).map(|(n, _)| n.clone()) else { break };
            if let Some(s) = kept.remove(&oldest) {
                let _ = std::fs::remove_file(&s.path);
            }
        }
    }

    /// The snapshot of `partial` (recording `name`): a kept one, or a new one.
    async fn get(&self, dir: &Path, name: &str, partial: PathBuf) -> Result<PathBuf, ApiError> {
        let now = Instant::now();
        if let Some(s) = self.kept().get_mut(name) {
            if now.duration_since(s.last_read) < SNAPSHOT_KEPT {
                s.last_read = now;
                return Ok(s.path.clone());
            }
        }
        let folder = dir.join(SNAPSHOTS);
        let stamp = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
        let target = folder.join(format!("{name}.{stamp}"));
        let made = target.clone();
        tokio::task::spawn_blocking(move || {
            std::fs::create_dir_all(&folder).map_err(|e| format!("{}: {e}", folder.display()))?;
            files::snapshot(&partial, &made).map_err(|e| e.to_string())
        })
        .await
        .map_err(|e| ApiError::internal(format!("snapshot of {name}: {e}")))?
        .map_err(|e| ApiError::internal(format!("snapshot of {name}: {e}")))?;
        let mut kept = self.kept();
        Self::evict(&mut kept, now);
        match kept.get_mut(name) {
            // Made at the same time by another request: use that one.
            Some(s) if now.duration_since(s.last_read) < SNAPSHOT_KEPT => {
                let _ = std::fs::remove_file(&target);
                s.last_read = now;
                Ok(s.path.clone())
            }
            _ => {
                if let Some(old) = kept.insert(name.to_string(), Snapshot { path: target.clone(), last_read: now }) {
                    let _ = std::fs::remove_file(old.path);
                }
                Ok(target)
            }
        }
    }
}

/// What a download serves: a file as it is, or a recording being written.
enum Source {
    File(PathBuf),
    /// The final name and the file being written.
    Live(String, PathBuf),
}

/// Finds recording `name`: a file in the folder, or one being written,
/// asked for by its final name (`….mcap`, as a session's status gives it)
/// or by its `.partial` one.
fn find(state: &App, name: &str) -> Result<(PathBuf, Source), ApiError> {
    let path = recording_path(state, name)?;
    let dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
    if let Some(final_name) = name.strip_suffix(PARTIAL) {
        if files::plain_file(&path) {
            return Ok((dir, Source::Live(final_name.to_string(), path)));
        }
        return Err(not_found(name));
    }
    if files::plain_file(&path) {
        return Ok((dir, Source::File(path)));
    }
    let partial = dir.join(format!("{name}{PARTIAL}"));
    if files::plain_file(&partial) {
        return Ok((dir, Source::Live(name.to_string(), partial)));
    }
    Err(not_found(name))
}

fn not_found(name: &str) -> ApiError {
    ApiError::new(
        StatusCode::NOT_FOUND,
        ErrorCode::RecordingNotFound,
        Some("name".into()),
        format!("no recording named {name:?}"),
    )
}

/// The path of recording `name` in the folder (which may not exist yet).
fn recording_path(state: &App, name: &str) -> Result<std::path::PathBuf, ApiError> {
    if !files::valid_name(name) {
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            ErrorCode::InvalidField,
            Some("name".into()),
            "not a recording name: letters, digits, '-', '_' and '.', ending in .mcap or .mcap.partial",
        ));
    }
    let dir = state.recordings_dir().ok_or_else(|| not_found(name))?;
    Ok(dir.join(name))
}

pub(super) async fn list_recordings(State(state): State<App>) -> Result<Json<Vec<RecordingInfo>>, ApiError> {
    let Some(dir) = state.recordings_dir() else { return Ok(Json(Vec::new())) };
    let list = tokio::task::spawn_blocking(move || files::list(&dir))
        .await
        .map_err(|e| ApiError::internal(format!("listing recordings: {e}")))?
        .map_err(|e| ApiError::internal(format!("listing recordings: {e}")))?;
    let node = state.registry.config().cluster.as_ref().map(|c| c.node.clone());
    Ok(Json(list.into_iter().map(|r| RecordingInfo { node: node.clone(), ..r }).collect()))
}

/// `bytes=a-b`, `bytes=a-` or `bytes=-n` against a file of `len` bytes:
/// the inclusive byte range, `None` to send everything (no header, or a
/// form we do not serve, such as several ranges), or an error when it
/// cannot be satisfied.
fn parse_range(header: Option<&axum::http::HeaderValue>, len: u64) -> Result<Option<(u64, u64)>, ApiError> {
    let Some(h) = header.and_then(|h| h.to_str().ok()) else { return Ok(None) };
    let Some(spec) = h.trim().strip_prefix("bytes=") else { return Ok(None) };
    if spec.contains(',') {
        return Ok(None);
    }
    let unsatisfiable = || {
        ApiError::new(
            StatusCode::RANGE_NOT_SATISFIABLE,
            ErrorCode::RangeNotSatisfiable,
            Some("range".into()),
            format!("{h:?} is outside the {len} bytes of the file"),
        )
    };
    let (a, b) = spec.split_once('-').ok_or_else(unsatisfiable)?;
    let (a, b) = (a.trim(), b.trim());
    let range = match (a.is_empty(), b.is_empty()) {
        (true, false) => {
            let n: u64 = b.parse().map_err(|_| unsatisfiable())?;
            if n == 0 || len == 0 {
                return Err(unsatisfiable());
            }
            (len.saturating_sub(n), len - 1)
        }
        (false, _) => {
            let start: u64 = a.parse().map_err(|_| unsatisfiable())?;
            let end: u64 = if b.is_empty() { len.saturating_sub(1) } else { b.parse().map_err(|_| unsatisfiable())? };
            if start >= len || end < start {
                return Err(unsatisfiable());
            }
            (start, end.min(len - 1))
        }
        (true, true) => return Err(unsatisfiable()),
    };
    Ok(Some(range))
}

pub(super) async fn download_recording(
    State(state): State<App>,
    ApiPath(name): ApiPath<String>,
    headers: axum::http::HeaderMap,
) -> Result<Response, ApiError> {
    use tokio::io::{AsyncReadExt, AsyncSeekExt};
    let (dir, source) = find(&state, &name)?;
    let (path, name) = match source {
        Source::File(path) => (path, name),
        Source::Live(final_name, partial) => match state.snapshots.get(&dir, &final_name, partial).await {
            Ok(snapshot) => (snapshot, final_name),
            // It was finished in the meantime.
            Err(_) if files::plain_file(&dir.join(&final_name)) => (dir.join(&final_name), final_name),
            Err(e) => return Err(e),
        },
    };
    // Never through a link: only the folder's own plain files are served.
    let mut file = tokio::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NOFOLLOW)
        .open(&path)
        .await
        .map_err(|e| ApiError::internal(format!("opening {name}: {e}")))?;
    let len = file.metadata().await.map_err(|e| ApiError::internal(format!("{name}: {e}")))?.len();
    let range = parse_range(headers.get(header::RANGE), len)?;
    let (status, start, count) = match range {
        Some((a, b)) => (StatusCode::PARTIAL_CONTENT, a, b - a + 1),
        None => (StatusCode::OK, 0, len),
    };
    if start > 0 {
        file.seek(std::io::SeekFrom::Start(start)).await.map_err(|e| ApiError::internal(format!("{name}: {e}")))?;
    }
    let body = axum::body::Body::from_stream(tokio_util::io::ReaderStream::with_capacity(file.take(count), 64 << 10));
    let mut r = Response::builder()
        .status(status)
        .header(header::CONTENT_TYPE, "application/octet-stream")
        .header(header::CONTENT_LENGTH, count)
        .header(header::ACCEPT_RANGES, "bytes")
        .header(header::CONTENT_DISPOSITION, format!("attachment; filename=\"{name}\""));
    if let Some((a, b)) = range {
        r = r.header(header::CONTENT_RANGE, format!("bytes {a}-{b}/{len}"));
    }
    r.body(body).map_err(|e| ApiError::internal(format!("{name}: {e}")))
}

pub(super) async fn delete_recording(
    State(state): State<App>,
    ApiPath(name): ApiPath<String>,
) -> Result<StatusCode, ApiError> {
    let (_, source) = find(&state, &name)?;
    let Source::File(path) = source else {
        return Err(ApiError::conflict(
            ErrorCode::RecordingInProgress,
            Some("name".into()),
            "the recording is still being written; delete its session first",
        ));
    };
    tokio::fs::remove_file(&path).await.map_err(|e| ApiError::internal(format!("deleting {name}: {e}")))?;
    tracing::info!(recording = %name, "recording deleted");
    Ok(StatusCode::NO_CONTENT)
}

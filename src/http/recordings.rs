//! `/v1/recordings`: the recordings folder over HTTP. Names are checked
//! before any path is built, so nothing outside the folder can be reached;
//! downloads stream with `Content-Length` and serve `Range` requests.

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::Response;
use axum::Json;

use super::error::{ApiError, ApiPath};
use super::App;
use crate::sinks::recorder::{files, PARTIAL};
use crate::wire::RecordingInfo;

fn recording_path(state: &App, name: &str) -> Result<std::path::PathBuf, ApiError> {
    if !files::valid_name(name) {
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            "invalid_field",
            Some("name".into()),
            "not a recording name: letters, digits, '-', '_' and '.', ending in .mcap or .mcap.partial",
        ));
    }
    let not_found = || {
        ApiError::new(StatusCode::NOT_FOUND, "recording_not_found", Some("name".into()), format!("no recording named {name:?}"))
    };
    let dir = state.recordings_dir().ok_or_else(not_found)?;
    let path = dir.join(name);
    if !path.is_file() {
        return Err(not_found());
    }
    Ok(path)
}

pub(super) async fn list_recordings(State(state): State<App>) -> Result<Json<Vec<RecordingInfo>>, ApiError> {
    let Some(dir) = state.recordings_dir() else { return Ok(Json(Vec::new())) };
    let list = tokio::task::spawn_blocking(move || files::list(&dir))
        .await
        .map_err(|e| ApiError::internal(format!("listing recordings: {e}")))?
        .map_err(|e| ApiError::internal(format!("listing recordings: {e}")))?;
    Ok(Json(list))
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
        ApiError::new(StatusCode::RANGE_NOT_SATISFIABLE, "range_not_satisfiable", Some("range".into()), format!("{h:?} is outside the {len} bytes of the file"))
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
    let path = recording_path(&state, &name)?;
    let mut file = tokio::fs::File::open(&path).await.map_err(|e| ApiError::internal(format!("opening {name}: {e}")))?;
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

pub(super) async fn delete_recording(State(state): State<App>, ApiPath(name): ApiPath<String>) -> Result<StatusCode, ApiError> {
    let path = recording_path(&state, &name)?;
    if name.ends_with(PARTIAL) {
        return Err(ApiError::conflict(
            "recording_in_progress",
            Some("name".into()),
            "the recording is still being written; delete its session first",
        ));
    }
    tokio::fs::remove_file(&path).await.map_err(|e| ApiError::internal(format!("deleting {name}: {e}")))?;
    tracing::info!(recording = %name, "recording deleted");
    Ok(StatusCode::NO_CONTENT)
}

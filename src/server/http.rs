//! The HTTP routes under `/v1`, `/healthz` and `/metrics`, and the
//! middleware every request passes: body limit, request counting, the
//! per-client command rate limit, and JSON errors for unknown routes.

use std::net::SocketAddr;
use std::sync::Arc;

use axum::extract::{ConnectInfo, DefaultBodyLimit, Request, State};
use axum::http::{header, Method, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Deserialize;
use tower_http::trace::TraceLayer;

use super::error::{ApiError, ApiJson, ApiPath, ApiQuery};
use super::session::{Command, Reply, SessionShared};
use super::wire::{
    AdvanceRequest, CommandResult, Health, LeaderModeWire, MoveObstacle, ObstacleWire, PresetDetail, PresetSummary,
    SessionInfo, SessionPatch, SessionSpec,
};
use super::{ws, AppState};
use crate::core::presets;

/// Every route of the service.
pub fn router(state: AppState) -> Router {
    let body_limit = state.config().limits.max_body_bytes;
    Router::new()
        .route("/", get(index))
        .route("/healthz", get(healthz))
        .route("/metrics", get(metrics))
        .route("/openapi.json", get(openapi))
        .route("/v1/presets", get(list_presets))
        .route("/v1/presets/{name}", get(get_preset))
        .route("/v1/sessions", get(list_sessions).post(create_session))
        .route("/v1/sessions/{id}", get(get_session).patch(patch_session).delete(delete_session))
        .route("/v1/sessions/{id}/advance", post(advance))
        .route("/v1/sessions/{id}/state", get(get_state))
        .route("/v1/sessions/{id}/leader", get(get_leader).put(set_leader))
        .route("/v1/sessions/{id}/obstacles", get(list_obstacles).post(add_obstacle))
        .route(
            "/v1/sessions/{id}/obstacles/{obstacle_id}",
            get(get_obstacle).put(replace_obstacle).delete(remove_obstacle),
        )
        .route("/v1/sessions/{id}/obstacles/{obstacle_id}/move", post(move_obstacle))
        .route("/v1/sessions/{id}/fault", post(fault))
        .route("/v1/sessions/{id}/ws", get(ws::upgrade))
        .route("/v1/recordings", get(list_recordings))
        .route("/v1/recordings/{name}", get(download_recording).delete(delete_recording))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(middleware::from_fn_with_state(state.clone(), edge))
        .layer(DefaultBodyLimit::max(body_limit))
        .layer(TraceLayer::new_for_http())
        .with_state(state)
}

/// Counts requests and error responses, and applies the command rate limit
/// to every request that changes a session.
async fn edge(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let t = state.telemetry().clone();
    t.http_requests.inc();
    let changes = matches!(*req.method(), Method::POST | Method::PUT | Method::PATCH | Method::DELETE)
        && req.uri().path().starts_with("/v1/sessions/");
    if changes {
        let peer = req.extensions().get::<ConnectInfo<SocketAddr>>().map(|c| c.0.ip());
        if !state.allow_http_command(peer) {
            t.rate_limited.inc();
            t.http_errors.inc();
            return ApiError::rate_limited().into_response();
        }
    }
    let response = next.run(req).await;
    if response.status().is_client_error() || response.status().is_server_error() {
        t.http_errors.inc();
    }
    response
}

async fn not_found(req: Request) -> ApiError {
    ApiError::not_found(format!("no route {} {}; see /openapi.json", req.method(), req.uri().path()))
}

async fn method_not_allowed(req: Request) -> ApiError {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        None,
        format!("{} is not allowed on {}; see /openapi.json", req.method(), req.uri().path()),
    )
}

async fn index() -> Json<serde_json::Value> {
    Json(serde_json::json!({
        "service": "formation-server",
        "version": env!("CARGO_PKG_VERSION"),
        "links": {
            "openapi": "/openapi.json",
            "presets": "/v1/presets",
            "sessions": "/v1/sessions",
            "health": "/healthz",
            "metrics": "/metrics",
        }
    }))
}

async fn healthz(State(state): State<AppState>) -> Response {
    let shutting_down = state.shutdown_token().is_cancelled();
    let body = Health {
        status: if shutting_down { "shutting_down" } else { "ok" },
        sessions: state.session_list().len(),
        uptime_s: state.uptime().as_secs_f64(),
        version: env!("CARGO_PKG_VERSION"),
    };
    let status = if shutting_down { StatusCode::SERVICE_UNAVAILABLE } else { StatusCode::OK };
    (status, Json(body)).into_response()
}

async fn metrics(State(state): State<AppState>) -> Response {
    let text = state.telemetry().render(state.session_counts(), state.recorder_stats());
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4; charset=utf-8")], text).into_response()
}

async fn openapi() -> Json<serde_json::Value> {
    Json(super::apidoc::openapi())
}

async fn list_presets() -> Json<Vec<PresetSummary>> {
    Json(
        presets::PRESETS
            .iter()
            .map(|p| PresetSummary { name: p.name, description: p.description, duration: p.duration })
            .collect(),
    )
}

#[derive(Deserialize)]
struct SeedQuery {
    seed: Option<u64>,
}

async fn get_preset(ApiPath(name): ApiPath<String>, ApiQuery(q): ApiQuery<SeedQuery>) -> Result<Json<PresetDetail>, ApiError> {
    let info = presets::info(&name).ok_or_else(|| {
        ApiError::new(StatusCode::NOT_FOUND, "preset_not_found", Some("name".into()), format!("no preset named {name:?}"))
    })?;
    let seed = q.seed.unwrap_or(1);
    let spec = presets::spec(info.name, seed).expect("listed presets build");
    let mut wire = super::wire::spec_to_wire(&spec);
    wire.preset = None;
    wire.seed = None;
    Ok(Json(PresetDetail { name: info.name, description: info.description, duration: info.duration, spec: wire }))
}

/// The status, settings and metrics of a session, from its latest snapshot.
pub fn session_info(s: &SessionShared) -> SessionInfo {
    let snap = s.snapshot();
    let (tick, sim_time) = s.clock();
    SessionInfo {
        id: s.id,
        name: s.name.lock().expect("name lock").clone(),
        preset: s.preset.clone(),
        status: snap.status,
        created_at_ms: s.created_at_ms,
        rate_hz: snap.pacing.rate_hz,
        real_time_factor: snap.pacing.real_time_factor,
        unthrottled: snap.pacing.unthrottled,
        tick,
        sim_time,
        vehicles: s.vehicles,
        obstacles: snap.obstacles,
        clients: s.clients.load(std::sync::atomic::Ordering::Relaxed),
        metrics: snap.frame.metrics,
        timing: snap.timing,
        error: snap.error.clone(),
        recording: s.recording.as_ref().map(|r| r.lock().expect("recording status lock").clone()),
    }
}

async fn create_session(State(state): State<AppState>, ApiJson(spec): ApiJson<SessionSpec>) -> Result<Response, ApiError> {
    let s = state.create_session(spec)?;
    let location = format!("/v1/sessions/{}", s.id);
    Ok((StatusCode::CREATED, [(header::LOCATION, location)], Json(session_info(&s))).into_response())
}

async fn list_sessions(State(state): State<AppState>) -> Json<Vec<SessionInfo>> {
    Json(state.session_list().iter().map(|s| session_info(s)).collect())
}

async fn get_session(State(state): State<AppState>, ApiPath(id): ApiPath<u64>) -> Result<Json<SessionInfo>, ApiError> {
    Ok(Json(session_info(&*state.session(id)?)))
}

async fn patch_session(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<u64>,
    ApiJson(patch): ApiJson<SessionPatch>,
) -> Result<Json<SessionInfo>, ApiError> {
    let s = state.session(id)?;
    s.request(Command::Patch(patch), "http").await?;
    Ok(Json(session_info(&s)))
}

async fn delete_session(State(state): State<AppState>, ApiPath(id): ApiPath<u64>) -> Result<StatusCode, ApiError> {
    state.delete_session(id)?;
    Ok(StatusCode::NO_CONTENT)
}

async fn advance(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<u64>,
    ApiJson(req): ApiJson<AdvanceRequest>,
) -> Result<Response, ApiError> {
    let s = state.session(id)?;
    match s.request(Command::Advance(req), "http").await? {
        Reply::Advanced(r) => Ok(Json(r).into_response()),
        other => Err(unexpected(other)),
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct StateQuery {
    #[serde(default)]
    forces: bool,
}

async fn get_state(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<u64>,
    ApiQuery(q): ApiQuery<StateQuery>,
) -> Result<Response, ApiError> {
    let s = state.session(id)?;
    let snap = s.snapshot();
    if matches!(snap.status, super::wire::SessionStatus::Failed | super::wire::SessionStatus::Ended) {
        return Ok(Json(&snap.frame).into_response());
    }
    // Asked of the session, so that it is the state of the latest tick.
    match s.request(Command::State { forces: q.forces }, "http").await? {
        Reply::State(f) => Ok(Json(f).into_response()),
        other => Err(unexpected(other)),
    }
}

async fn get_leader(State(state): State<AppState>, ApiPath(id): ApiPath<u64>) -> Result<Response, ApiError> {
    let s = state.session(id)?;
    let snap = s.snapshot();
    if matches!(snap.status, super::wire::SessionStatus::Failed | super::wire::SessionStatus::Ended) {
        return Ok(Json(&snap.frame.leader).into_response());
    }
    match s.request(Command::Leader, "http").await? {
        Reply::Leader(l) => Ok(Json(l).into_response()),
        other => Err(unexpected(other)),
    }
}

async fn applied(s: &Arc<SessionShared>, command: Command) -> Result<Response, ApiError> {
    match s.request(command, "http").await? {
        Reply::Applied { tick, command_seq, result } => Ok(match result {
            Some(r) => Json(serde_json::json!({ "tick": tick, "command_seq": command_seq, "obstacle": r })).into_response(),
            None => Json(CommandResult { tick, command_seq }).into_response(),
        }),
        other => Err(unexpected(other)),
    }
}

async fn set_leader(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<u64>,
    ApiJson(mode): ApiJson<LeaderModeWire>,
) -> Result<Response, ApiError> {
    applied(&state.session(id)?, Command::SetLeader(mode)).await
}

async fn obstacles_of(s: &SessionShared) -> Result<Vec<ObstacleWire>, ApiError> {
    match s.request(Command::Obstacles, "http").await? {
        Reply::Obstacles(o) => Ok(o),
        other => Err(unexpected(other)),
    }
}

async fn list_obstacles(State(state): State<AppState>, ApiPath(id): ApiPath<u64>) -> Result<Json<Vec<ObstacleWire>>, ApiError> {
    Ok(Json(obstacles_of(&*state.session(id)?).await?))
}

async fn get_obstacle(State(state): State<AppState>, ApiPath((id, oid)): ApiPath<(u64, u64)>) -> Result<Json<ObstacleWire>, ApiError> {
    let list = obstacles_of(&*state.session(id)?).await?;
    list.into_iter().find(|o| o.id() == Some(oid)).map(Json).ok_or_else(|| {
        ApiError::new(StatusCode::NOT_FOUND, "obstacle_not_found", Some("obstacle_id".into()), format!("no obstacle with id {oid}"))
    })
}

async fn add_obstacle(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<u64>,
    ApiJson(o): ApiJson<ObstacleWire>,
) -> Result<Response, ApiError> {
    let r = applied(&state.session(id)?, Command::AddObstacle(o)).await?;
    Ok((StatusCode::CREATED, r).into_response())
}

async fn replace_obstacle(
    State(state): State<AppState>,
    ApiPath((id, oid)): ApiPath<(u64, u64)>,
    ApiJson(o): ApiJson<ObstacleWire>,
) -> Result<Response, ApiError> {
    applied(&state.session(id)?, Command::ReplaceObstacle(oid, o)).await
}

async fn move_obstacle(
    State(state): State<AppState>,
    ApiPath((id, oid)): ApiPath<(u64, u64)>,
    ApiJson(m): ApiJson<MoveObstacle>,
) -> Result<Response, ApiError> {
    applied(&state.session(id)?, Command::MoveObstacle(oid, m.by)).await
}

async fn remove_obstacle(State(state): State<AppState>, ApiPath((id, oid)): ApiPath<(u64, u64)>) -> Result<Response, ApiError> {
    applied(&state.session(id)?, Command::RemoveObstacle(oid)).await
}

async fn fault(State(state): State<AppState>, ApiPath(id): ApiPath<u64>) -> Result<Response, ApiError> {
    if !state.config().fault_injection {
        return Err(ApiError::new(
            StatusCode::FORBIDDEN,
            "fault_injection_disabled",
            None,
            "fault injection is off; start the server with --fault-injection true",
        ));
    }
    let s = state.session(id)?;
    // The session panics instead of answering; the reply channel closes.
    let _ = s.request(Command::Fault, "http").await;
    Ok(StatusCode::ACCEPTED.into_response())
}

fn unexpected(r: Reply) -> ApiError {
    tracing::error!(reply = ?r, "a session answered a command with the wrong reply");
    ApiError::internal("the session gave an unexpected answer")
}

fn recording_path(state: &AppState, name: &str) -> Result<std::path::PathBuf, ApiError> {
    if !crate::recorder::files::valid_name(name) {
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

async fn list_recordings(State(state): State<AppState>) -> Result<Json<Vec<crate::recorder::files::RecordingInfo>>, ApiError> {
    let Some(dir) = state.recordings_dir() else { return Ok(Json(Vec::new())) };
    let list = tokio::task::spawn_blocking(move || crate::recorder::files::list(&dir))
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

async fn download_recording(
    State(state): State<AppState>,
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

async fn delete_recording(State(state): State<AppState>, ApiPath(name): ApiPath<String>) -> Result<StatusCode, ApiError> {
    let path = recording_path(&state, &name)?;
    if name.ends_with(crate::recorder::PARTIAL) {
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

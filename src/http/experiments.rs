//! `/v1/experiments`: start, list, read, cancel and remove experiments;
//! their results as JSON or CSV; their progress on a WebSocket; a run
//! opened as a session.

use std::sync::Arc;
use std::time::Duration;

use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Deserialize;

use super::convert::session_info;
use super::error::{ApiError, ApiJson, ApiPath, ApiQuery};
use super::App;
use crate::experiments::{csv, groups, Experiment, ExperimentError};
use crate::wire::{
    ErrorCode, ExperimentInfo, ExperimentRequest, ExperimentResults, ExperimentStatus, RunDetail, RunSessionRequest,
    SessionSpec,
};

impl From<ExperimentError> for ApiError {
    fn from(e: ExperimentError) -> Self {
        let message = e.to_string();
        match e {
            ExperimentError::Invalid(e) => e.into(),
            ExperimentError::NotFound(_) | ExperimentError::NoRun { .. } => ApiError::not_found(message),
            ExperimentError::TooManyRunning(_) | ExperimentError::TooManyKept(_) => {
                ApiError::unavailable(ErrorCode::TooManyExperiments, message)
            }
        }
    }
}

pub(super) async fn create_experiment(
    State(app): State<App>,
    ApiJson(req): ApiJson<ExperimentRequest>,
) -> Result<Response, ApiError> {
    let exp = match (app.experiments.queue(), &app.cluster) {
        (Some(queue), _) => queue.start_experiment(req).await?,
        // A node whose queue is not made yet would give an id another
        // node's experiment may have.
        (None, Some(_)) => {
            return Err(ApiError::unavailable(
                ErrorCode::ClusterUnavailable,
                "this node is still joining the cluster's experiment queue; retry in a moment",
            ))
        }
        (None, None) => {
            // Checking builds every grid point's world: off the runtime's threads.
            let (registry, experiments) = ((*app).clone(), app.experiments.clone());
            tokio::task::spawn_blocking(move || experiments.start(req, &registry, None))
                .await
                .map_err(|e| ApiError::internal(format!("starting the experiment failed: {e}")))??
        }
    };
    let location = format!("/v1/experiments/{}", exp.id);
    Ok((StatusCode::CREATED, [(header::LOCATION, location)], Json(exp.info())).into_response())
}

pub(super) async fn list_experiments(State(app): State<App>) -> Json<Vec<ExperimentInfo>> {
    Json(app.experiments.list().iter().map(|e| e.info()).collect())
}

pub(super) async fn get_experiment(
    State(app): State<App>,
    ApiPath(id): ApiPath<u64>,
) -> Result<Json<ExperimentInfo>, ApiError> {
    Ok(Json(app.experiments.get(id)?.info()))
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct ResultsQuery {
    #[serde(default)]
    format: Option<String>,
}

pub(super) async fn experiment_results(
    State(app): State<App>,
    ApiPath(id): ApiPath<u64>,
    ApiQuery(q): ApiQuery<ResultsQuery>,
) -> Result<Response, ApiError> {
    let exp = app.experiments.get(id)?;
    let rows = exp.rows();
    match q.format.as_deref() {
        None | Some("json") => {
            let groups = groups(&rows);
            Ok(Json(ExperimentResults { experiment: exp.info(), runs: rows, groups }).into_response())
        }
        Some("csv") => {
            let body = csv(&exp.plan().keys, &rows);
            let name = format!("attachment; filename=\"experiment-{id}.csv\"");
            Ok((
                [(header::CONTENT_TYPE, "text/csv; charset=utf-8".to_string()), (header::CONTENT_DISPOSITION, name)],
                body,
            )
                .into_response())
        }
        Some(other) => Err(ApiError::invalid("format", format!("json or csv, got {other:?}"))),
    }
}

pub(super) async fn delete_experiment(State(app): State<App>, ApiPath(id): ApiPath<u64>) -> Result<Response, ApiError> {
    match app.experiments.delete(id)? {
        // It was running: cancelled, and kept with the rows it has.
        Some(cancelled) => {
            if let (Some(queue), Some(_)) = (app.experiments.queue(), cancelled.remote()) {
                queue.cancel(id).await;
            }
            Ok((StatusCode::ACCEPTED, Json(cancelled.info())).into_response())
        }
        None => Ok(StatusCode::NO_CONTENT.into_response()),
    }
}

pub(super) async fn get_run(
    State(app): State<App>,
    ApiPath((id, run)): ApiPath<(u64, u64)>,
) -> Result<Json<RunDetail>, ApiError> {
    Ok(Json(app.experiments.get(id)?.run_detail(run, &app)?))
}

/// Run `run` as an ordinary session, paused at its start: advanced to the
/// run's tick, its metrics are the run's.
pub(super) async fn run_session(
    State(app): State<App>,
    ApiPath((id, run)): ApiPath<(u64, u64)>,
    body: axum::body::Bytes,
) -> Result<Response, ApiError> {
    // The body is optional.
    let req: RunSessionRequest = if body.iter().all(u8::is_ascii_whitespace) {
        RunSessionRequest::default()
    } else {
        serde_json::from_slice(&body).map_err(|e| {
            ApiError::new(StatusCode::BAD_REQUEST, ErrorCode::InvalidJson, None, format!("the body: {e}"))
        })?
    };
    let detail = app.experiments.get(id)?.run_detail(run, &app)?;
    let name = Some(format!("experiment {id}, run {run}"));
    let spec = SessionSpec { paused: Some(true), record: Some(req.record.unwrap_or(false)), name, ..detail.spec };
    let e = match &app.cluster {
        Some(c) => c.create_session(spec).await?,
        None => app.create_session(spec)?,
    };
    let location = format!("/v1/sessions/{}", e.session.id());
    Ok((StatusCode::CREATED, [(header::LOCATION, location)], Json(session_info(&e))).into_response())
}

/// How often the progress stream looks at its experiment.
const PROGRESS_EVERY: Duration = Duration::from_millis(250);
/// A progress message not taken by the client within this is the end of it.
const PROGRESS_STALL: Duration = Duration::from_secs(10);

/// `GET /v1/experiments/{id}/ws`: the experiment's progress, a `progress`
/// message (`{"type": "progress", "experiment": …}`, as `GET
/// /v1/experiments/{id}` shows it) whenever runs are done, at most four a
/// second, then a `done` one when it ends, and a normal close.
pub(super) async fn experiment_ws(
    State(app): State<App>,
    ApiPath(id): ApiPath<u64>,
    ws: WebSocketUpgrade,
) -> Result<Response, ApiError> {
    let exp = app.experiments.get(id)?;
    let shutdown = app.shutdown_token().clone();
    let guard = app.tracker().token();
    let ws = ws.max_message_size(app.limits().max_ws_message_bytes).read_buffer_size(4 << 10);
    Ok(ws.on_upgrade(move |socket| async move {
        let _guard = guard;
        progress(socket, exp, shutdown).await;
    }))
}

async fn progress(mut socket: WebSocket, exp: Arc<Experiment>, shutdown: tokio_util::sync::CancellationToken) {
    let mut every = tokio::time::interval(PROGRESS_EVERY);
    let mut sent: Option<(u64, ExperimentStatus)> = None;
    let (code, reason) = loop {
        tokio::select! {
            _ = every.tick() => {}
            _ = shutdown.cancelled() => break (1001, "server shutting down"),
            m = socket.recv() => match m {
                // The client says nothing we act on; it may close.
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => return,
                Some(Ok(_)) => continue,
            },
        }
        let info = exp.info();
        let now = (info.runs_done, info.status);
        let done = info.status != ExperimentStatus::Running;
        if sent != Some(now) {
            let kind = if done { "done" } else { "progress" };
            let text = serde_json::json!({ "type": kind, "experiment": info }).to_string();
            match tokio::time::timeout(PROGRESS_STALL, socket.send(Message::Text(text.into()))).await {
                Ok(Ok(())) => sent = Some(now),
                _ => return,
            }
        }
        if done {
            break (1000, "the experiment ended");
        }
    };
    let frame = CloseFrame { code, reason: reason.into() };
    let _ = tokio::time::timeout(PROGRESS_STALL, socket.send(Message::Close(Some(frame)))).await;
}

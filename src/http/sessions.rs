//! `/v1/sessions`: create, list, read, change and delete sessions; their
//! state, leader, obstacles, advance and fault injection. Every command is
//! converted and checked here, then sent to the session through its handle.

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;

use formation_core::ObstacleId;

use super::convert::{self, session_info};
use super::error::{ApiError, ApiJson, ApiPath, ApiQuery};
use super::App;
use crate::session::{Applied, Source};
use crate::wire::{
    AdvanceRequest, AdvanceResult, CommandResult, ErrorCode, LeaderModeWire, LeaderOut, MoveObstacle, ObstacleWire,
    SessionInfo, SessionPatch, SessionSpec, SessionStatus, StateFrame, StateQueryWire,
};

pub(super) async fn create_session(
    State(app): State<App>,
    peer: Option<axum::Extension<axum::extract::ConnectInfo<std::net::SocketAddr>>>,
    ApiJson(spec): ApiJson<SessionSpec>,
) -> Result<Response, ApiError> {
    if !app.allow_create(peer.map(|axum::Extension(c)| c.0.ip())) {
        app.telemetry().rate_limited.inc();
        return Err(ApiError::new(
            StatusCode::TOO_MANY_REQUESTS,
            ErrorCode::RateLimited,
            None,
            format!(
                "at most {} new sessions a second from one address; try again shortly",
                app.limits().session_creates_per_second
            ),
        ));
    }
    let e = match &app.cluster {
        Some(c) => c.create_session(spec).await?,
        None => app.create_session(spec)?,
    };
    let location = format!("/v1/sessions/{}", e.session.id());
    Ok((StatusCode::CREATED, [(header::LOCATION, location)], Json(session_info(&e))).into_response())
}

pub(super) async fn list_sessions(State(app): State<App>) -> Json<Vec<SessionInfo>> {
    let entries = app.list();
    Json(futures_util::future::join_all(entries.iter().map(convert::fresh_session_info)).await)
}

pub(super) async fn get_session(
    State(app): State<App>,
    ApiPath(id): ApiPath<u64>,
) -> Result<Json<SessionInfo>, ApiError> {
    Ok(Json(convert::fresh_session_info(&app.get(id)?).await))
}

pub(super) async fn patch_session(
    State(app): State<App>,
    ApiPath(id): ApiPath<u64>,
    ApiJson(patch): ApiJson<SessionPatch>,
) -> Result<Json<SessionInfo>, ApiError> {
    let e = app.get(id)?;
    e.session.update(convert::update(app.limits(), patch)?, Source::Http).await?;
    Ok(Json(session_info(&e)))
}

pub(super) async fn delete_session(State(app): State<App>, ApiPath(id): ApiPath<u64>) -> Result<StatusCode, ApiError> {
    // Out of the cluster's view first, so that the session, gone here, is
    // not taken for one of this node's to restore.
    if let Some(c) = &app.cluster {
        c.forgetting(id);
    }
    app.delete_session(id)?;
    if let Some(c) = &app.cluster {
        c.forget_session(id).await;
    }
    Ok(StatusCode::NO_CONTENT)
}

pub(super) async fn advance(
    State(app): State<App>,
    ApiPath(id): ApiPath<u64>,
    ApiJson(req): ApiJson<AdvanceRequest>,
) -> Result<Json<AdvanceResult>, ApiError> {
    let advance = convert::advance(req)?;
    Ok(Json(app.get(id)?.session.advance(advance, Source::Http).await?))
}

fn over(status: SessionStatus) -> bool {
    matches!(status, SessionStatus::Failed | SessionStatus::Ended)
}

pub(super) async fn get_state(
    State(app): State<App>,
    ApiPath(id): ApiPath<u64>,
    ApiQuery(q): ApiQuery<StateQueryWire>,
) -> Result<Response, ApiError> {
    let e = app.get(id)?;
    if let Some(tick) = q.tick {
        return Ok(Json(e.session.state_at(tick, q.forces, q.obstacles).await?).into_response());
    }
    let snap = e.hub.snapshot();
    if over(snap.status) {
        // The last state the hub holds; its forces are there only if some
        // sink wanted them, so they are given only when asked for.
        let mut frame = (*snap.frame).clone();
        if !q.forces {
            frame.forces = None;
        }
        if q.obstacles {
            frame.obstacles = Some(snap.obstacles.list.to_vec());
        }
        return Ok(Json(frame).into_response());
    }
    // Asked of the session, so that it is the state of the latest tick.
    let mut frame: Box<StateFrame> = e.session.state(q.forces).await?;
    if q.obstacles {
        frame.obstacles = Some(e.session.obstacles().await?);
    }
    Ok(Json(frame).into_response())
}

pub(super) async fn get_leader(State(app): State<App>, ApiPath(id): ApiPath<u64>) -> Result<Json<LeaderOut>, ApiError> {
    let e = app.get(id)?;
    let snap = e.hub.snapshot();
    if over(snap.status) {
        return Ok(Json(snap.frame.leader.clone()));
    }
    Ok(Json(e.session.leader().await?))
}

fn applied(a: Applied) -> Json<CommandResult> {
    Json(CommandResult { tick: a.tick, command_seq: a.command_seq })
}

fn applied_with(a: Applied, obstacle: ObstacleWire) -> Json<serde_json::Value> {
    Json(serde_json::json!({ "tick": a.tick, "command_seq": a.command_seq, "obstacle": obstacle }))
}

pub(super) async fn set_leader(
    State(app): State<App>,
    ApiPath(id): ApiPath<u64>,
    ApiJson(mode): ApiJson<LeaderModeWire>,
) -> Result<Json<CommandResult>, ApiError> {
    let mode = convert::leader_mode(app.limits(), &mode)?;
    Ok(applied(app.get(id)?.session.set_leader(mode, Source::Http).await?))
}

pub(super) async fn list_obstacles(
    State(app): State<App>,
    ApiPath(id): ApiPath<u64>,
) -> Result<Json<Vec<ObstacleWire>>, ApiError> {
    Ok(Json(app.get(id)?.session.obstacles().await?))
}

pub(super) async fn get_obstacle(
    State(app): State<App>,
    ApiPath((id, oid)): ApiPath<(u64, u64)>,
) -> Result<Json<ObstacleWire>, ApiError> {
    let list = app.get(id)?.session.obstacles().await?;
    list.into_iter().find(|o| o.id() == Some(oid)).map(Json).ok_or_else(|| {
        ApiError::new(
            StatusCode::NOT_FOUND,
            ErrorCode::ObstacleNotFound,
            Some("obstacle_id".into()),
            format!("no obstacle with id {oid}"),
        )
    })
}

pub(super) async fn add_obstacle(
    State(app): State<App>,
    ApiPath(id): ApiPath<u64>,
    ApiJson(o): ApiJson<ObstacleWire>,
) -> Result<Response, ApiError> {
    let (oid, shape) = convert::obstacle(app.limits(), &o)?;
    let session = app.get(id)?;
    app.check_obstacle_budget(1)?;
    let (a, obstacle) = session.session.add_obstacle(oid, shape, Source::Http).await?;
    Ok((StatusCode::CREATED, applied_with(a, obstacle)).into_response())
}

pub(super) async fn replace_obstacle(
    State(app): State<App>,
    ApiPath((id, oid)): ApiPath<(u64, u64)>,
    ApiJson(o): ApiJson<ObstacleWire>,
) -> Result<Json<serde_json::Value>, ApiError> {
    let shape = convert::replacement(app.limits(), oid, &o)?;
    let (a, obstacle) = app.get(id)?.session.replace_obstacle(ObstacleId(oid), shape, Source::Http).await?;
    Ok(applied_with(a, obstacle))
}

pub(super) async fn move_obstacle(
    State(app): State<App>,
    ApiPath((id, oid)): ApiPath<(u64, u64)>,
    ApiJson(m): ApiJson<MoveObstacle>,
) -> Result<Json<serde_json::Value>, ApiError> {
    let (a, obstacle) = app.get(id)?.session.move_obstacle(ObstacleId(oid), m.by.into(), Source::Http).await?;
    Ok(applied_with(a, obstacle))
}

pub(super) async fn remove_obstacle(
    State(app): State<App>,
    ApiPath((id, oid)): ApiPath<(u64, u64)>,
) -> Result<Json<CommandResult>, ApiError> {
    Ok(applied(app.get(id)?.session.remove_obstacle(ObstacleId(oid), Source::Http).await?))
}

/// A vehicle's path, by name, so that a bad one is named.
#[derive(serde::Deserialize)]
pub(super) struct VehiclePath {
    id: u64,
    vehicle: usize,
}

pub(super) async fn set_failure(
    State(app): State<App>,
    ApiPath(VehiclePath { id, vehicle }): ApiPath<VehiclePath>,
    ApiJson(r): ApiJson<crate::wire::FailureRequest>,
) -> Result<Json<CommandResult>, ApiError> {
    Ok(applied(app.get(id)?.session.set_failure(vehicle, r.failure.map(Into::into), Source::Http).await?))
}

pub(super) async fn fault(State(app): State<App>, ApiPath(id): ApiPath<u64>) -> Result<StatusCode, ApiError> {
    if !app.config().fault_injection {
        return Err(ApiError::new(
            StatusCode::FORBIDDEN,
            ErrorCode::FaultInjectionDisabled,
            None,
            "fault injection is off; start the server with --fault-injection true",
        ));
    }
    app.get(id)?.session.fault().await;
    Ok(StatusCode::ACCEPTED)
}

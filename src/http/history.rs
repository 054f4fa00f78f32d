//! A session's past over HTTP: its history, a seek back, and a fork (a
//! new session from a past state, with changes). A past state itself is
//! `GET .../state?tick=T` (`sessions.rs`).

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;

use formation_core::ObstacleId;

use super::convert::{self, session_info};
use super::error::{ApiError, ApiJson, ApiPath};
use super::App;
use crate::registry::{Entry, Prepared};
use crate::session::{Pacing, SessionError, Source, Update};
use crate::wire::{ForkOrigin, ForkRequest, HistoryWire, SeekRequest, SeekResult, SessionPatch};

pub(super) async fn get_history(
    State(app): State<App>,
    ApiPath(id): ApiPath<u64>,
) -> Result<Json<HistoryWire>, ApiError> {
    Ok(Json(*app.get(id)?.session.history().await?))
}

pub(super) async fn seek(
    State(app): State<App>,
    ApiPath(id): ApiPath<u64>,
    ApiJson(req): ApiJson<SeekRequest>,
) -> Result<Json<SeekResult>, ApiError> {
    Ok(Json(app.get(id)?.session.seek(req.tick, Source::Http).await?))
}

/// A fork's changes, checked as `PATCH` and the obstacle routes check them.
struct Changes {
    update: Option<Update>,
    leader: Option<formation_core::LeaderMode>,
    remove: Vec<ObstacleId>,
    replace: Vec<(ObstacleId, formation_core::ObstacleShape)>,
    moves: Vec<(ObstacleId, formation_core::Vec2)>,
    add: Vec<(Option<ObstacleId>, formation_core::ObstacleShape)>,
}

/// `field` of a fork's body, named as the body names it.
fn within(prefix: &str, e: SessionError) -> SessionError {
    match e {
        SessionError::Invalid { field, message } => SessionError::invalid(format!("{prefix}.{field}"), message),
        SessionError::Limit { field, message } => SessionError::limit(format!("{prefix}.{field}"), message),
        SessionError::ObstacleExists { field, id } => {
            SessionError::ObstacleExists { field: format!("{prefix}.{field}"), id }
        }
        SessionError::ObstacleNotFound(id) => {
            SessionError::invalid(format!("{prefix}.id"), format!("no obstacle with id {id}"))
        }
        other => other,
    }
}

fn changes(app: &App, req: &ForkRequest) -> Result<Changes, ApiError> {
    let limits = app.limits();
    let patch = SessionPatch {
        rate_hz: req.rate_hz,
        gains: req.gains,
        leader_limits: req.leader_limits,
        ..SessionPatch::default()
    };
    let update = (patch != SessionPatch::default()).then(|| convert::update(limits, patch)).transpose()?;
    if let Some(n) = &req.name {
        crate::config::check_name(n)?;
    }
    if let Some(f) = req.real_time_factor {
        limits.check_real_time_factor("real_time_factor", f)?;
    }
    let leader = req.leader.as_ref().map(|m| convert::leader_mode(limits, m)).transpose()?;
    let o = req.obstacles.clone().unwrap_or_default();
    let add = o
        .add
        .iter()
        .enumerate()
        .map(|(i, w)| convert::obstacle(limits, w).map_err(|e| within(&format!("obstacles.add[{i}]"), e)))
        .collect::<Result<_, _>>()?;
    let replace = o
        .replace
        .iter()
        .enumerate()
        .map(|(i, w)| {
            let at = format!("obstacles.replace[{i}]");
            let id =
                w.id().ok_or_else(|| SessionError::invalid(format!("{at}.id"), "required: the obstacle to replace"))?;
            convert::replacement(limits, id, w).map(|s| (ObstacleId(id), s)).map_err(|e| within(&at, e))
        })
        .collect::<Result<_, SessionError>>()?;
    Ok(Changes {
        update,
        leader,
        remove: o.remove.iter().map(|&id| ObstacleId(id)).collect(),
        replace,
        moves: o.moves.iter().map(|m| (ObstacleId(m.id), m.by.into())).collect(),
        add,
    })
}

/// The changes tried on a copy of the world the fork starts from, so
/// that a fork that would refuse one is never made.
fn dry_run(world: &formation_core::World, c: &Changes, max_obstacles: usize) -> Result<(), SessionError> {
    let mut w = world.clone();
    let param = |e: formation_core::ParameterError| SessionError::invalid(e.field, e.message);
    if let Some(u) = &c.update {
        if let Some(g) = u.gains {
            w.set_gains(g.apply(w.params().gains)).map_err(param)?;
        }
        if let Some(l) = u.leader_limits {
            w.set_leader_limits(l.apply(w.params().leader)).map_err(param)?;
        }
    }
    if let Some(mode) = &c.leader {
        w.set_leader_mode(mode.clone()).map_err(|e| SessionError::invalid(format!("leader.{}", e.field), e.message))?;
    }
    let obstacle = |at: String| move |e| within(&at, crate::session::obstacle_error("obstacle", e));
    for (i, &id) in c.remove.iter().enumerate() {
        w.remove_obstacle(id).map_err(|_| {
            SessionError::invalid(format!("obstacles.remove[{i}]"), format!("no obstacle with id {}", id.0))
        })?;
    }
    for (i, (id, shape)) in c.replace.iter().enumerate() {
        w.replace_obstacle(*id, shape.clone()).map_err(obstacle(format!("obstacles.replace[{i}]")))?;
    }
    for (i, &(id, by)) in c.moves.iter().enumerate() {
        w.translate_obstacle(id, by).map_err(obstacle(format!("obstacles.move[{i}]")))?;
    }
    for (i, (id, shape)) in c.add.iter().enumerate() {
        let at = format!("obstacles.add[{i}]");
        if w.obstacles().len() >= max_obstacles {
            return Err(SessionError::limit(at, format!("a session has at most {max_obstacles} obstacles")));
        }
        let id = id.unwrap_or_else(|| w.obstacles().next_free_id());
        w.add_obstacle(id, shape.clone()).map_err(obstacle(at))?;
    }
    Ok(())
}

/// Sends the changes to the fork, each as the command it is; the first
/// refused names its field.
async fn apply(fork: &Entry, c: Changes) -> Result<(), SessionError> {
    let s = &fork.session;
    if let Some(u) = c.update {
        s.update(u, Source::Http).await?;
    }
    if let Some(mode) = c.leader {
        s.set_leader(mode, Source::Http).await.map_err(|e| within("leader", e))?;
    }
    for (i, id) in c.remove.into_iter().enumerate() {
        s.remove_obstacle(id, Source::Http).await.map_err(|e| within(&format!("obstacles.remove[{i}]"), e))?;
    }
    for (i, (id, shape)) in c.replace.into_iter().enumerate() {
        s.replace_obstacle(id, shape, Source::Http).await.map_err(|e| within(&format!("obstacles.replace[{i}]"), e))?;
    }
    for (i, (id, by)) in c.moves.into_iter().enumerate() {
        s.move_obstacle(id, by, Source::Http).await.map_err(|e| within(&format!("obstacles.move[{i}]"), e))?;
    }
    for (i, (id, shape)) in c.add.into_iter().enumerate() {
        s.add_obstacle(id, shape, Source::Http).await.map_err(|e| within(&format!("obstacles.add[{i}]"), e))?;
    }
    Ok(())
}

pub(super) async fn fork(
    State(app): State<App>,
    ApiPath(id): ApiPath<u64>,
    ApiJson(req): ApiJson<ForkRequest>,
) -> Result<Response, ApiError> {
    let parent = app.get(id)?;
    let changes = changes(&app, &req)?;
    if let Some(n) = &req.obstacles {
        app.check_obstacle_budget(n.add.len())?;
    }
    let reached = parent.session.past(req.tick).await?;
    dry_run(&reached.world, &changes, app.limits().max_obstacles)?;
    let now = parent.hub.snapshot().pacing;
    let pacing = Pacing {
        rate_hz: reached.pacing.rate_hz,
        real_time_factor: req.real_time_factor.unwrap_or(now.real_time_factor),
        unthrottled: req.unthrottled.unwrap_or(now.unthrottled),
        paused: req.paused.unwrap_or(now.paused),
    };
    let mut full = parent.session.spec().clone();
    let parent_name = parent.session.name().unwrap_or_else(|| format!("session {id}"));
    full.name = Some(req.name.clone().unwrap_or_else(|| format!("fork of {parent_name} at tick {}", req.tick)));
    full.record = Some(app.records() && req.record.unwrap_or(parent.recording.is_some()));
    let origin = ForkOrigin { parent: id, tick: req.tick };
    // Paused until its changes are in, so that they take effect at the tick.
    let prepared = Prepared::forked(reached.world, full, Pacing { paused: true, ..pacing }, origin);
    app.admit_fork(&prepared, &pacing)?;
    // On a cluster it runs here, beside its parent, under a cluster-wide id.
    let fork = match &app.cluster {
        Some(c) => c.create_fork(prepared, id, req.tick).await?,
        None => app.start(prepared, app.next_id())?,
    };
    let started = async {
        apply(&fork, changes).await?;
        if !pacing.paused {
            fork.session.update(Update::pause(false), Source::Http).await?;
        }
        Ok::<_, SessionError>(())
    };
    if let Err(e) = started.await {
        // Tried on a copy first, so only a change of the server's own (a
        // full queue) gets here; nothing of the fork stays.
        let gone = fork.session.id();
        let _ = app.delete_session(gone);
        if let Some(c) = &app.cluster {
            c.forget_session(gone).await;
        }
        return Err(e.into());
    }
    let location = format!("/v1/sessions/{}", fork.session.id());
    Ok((StatusCode::CREATED, [(header::LOCATION, location)], Json(session_info(&fork))).into_response())
}

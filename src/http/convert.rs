//! What both transports (the HTTP routes and our WebSocket) do with what
//! they receive and send: wire types to session commands, checked against
//! the server's limits here at the edge, and a session's status as
//! [`SessionInfo`].

use formation_core::{LeaderMode, ObstacleId, ObstacleShape};

use crate::config::{check_name, Limits};
use crate::registry::Entry;
use crate::session::{Advance, AdvanceOrder, SessionError, Update};
use crate::wire::{AdvanceRequest, LeaderModeWire, ObstacleWire, SessionInfo, SessionPatch};

/// The status, settings and metrics of a session, from its hub's latest
/// snapshot and its clock.
pub fn session_info(e: &Entry) -> SessionInfo {
    let snap = e.hub.snapshot();
    let s = &e.session;
    let (tick, sim_time) = s.clock();
    SessionInfo {
        id: s.id(),
        name: s.name(),
        preset: s.preset().map(str::to_string),
        status: snap.status,
        created_at_ms: s.created_at_ms(),
        rate_hz: snap.pacing.rate_hz,
        real_time_factor: snap.pacing.real_time_factor,
        unthrottled: snap.pacing.unthrottled,
        tick,
        sim_time,
        vehicles: s.vehicles(),
        obstacles: snap.obstacles.list.len(),
        clients: e.hub.clients.load(std::sync::atomic::Ordering::Relaxed),
        metrics: snap.frame.metrics,
        timing: snap.timing,
        error: snap.error.clone(),
        recording: e.recording.as_ref().map(|r| r.lock().expect("the recording status is never poisoned").clone()),
        links: crate::wire::SessionLinks::of(s.id()),
        node: e.node.as_deref().map(str::to_string),
        fork: e.start.origin,
    }
}

/// [`session_info`] with the latest tick's metrics and timing: when the
/// hub's state is older (nobody watching publishes none), the session is
/// asked for its next one.
pub async fn fresh_session_info(e: &Entry) -> SessionInfo {
    e.hub.fresh(e.session.clock().0).await;
    session_info(e)
}

pub fn leader_mode(limits: &Limits, mode: &LeaderModeWire) -> Result<LeaderMode, SessionError> {
    limits.check_waypoints("leader.waypoints", mode.waypoint_count())?;
    Ok(mode.to_core())
}

/// An obstacle to add: its id, if it names one, and its shape.
pub fn obstacle(limits: &Limits, o: &ObstacleWire) -> Result<(Option<ObstacleId>, ObstacleShape), SessionError> {
    limits.check_vertices("obstacle.vertices", o.vertex_count())?;
    Ok((o.id().map(ObstacleId), o.to_shape()))
}

/// The shape that replaces obstacle `id`; an id in the body must be `id`.
pub fn replacement(limits: &Limits, id: u64, o: &ObstacleWire) -> Result<ObstacleShape, SessionError> {
    let (given, shape) = obstacle(limits, o)?;
    if let Some(ObstacleId(given)) = given {
        if given != id {
            return Err(SessionError::invalid(
                "obstacle.id",
                format!("{given} does not match the obstacle being replaced ({id})"),
            ));
        }
    }
    Ok(shape)
}

pub fn update(limits: &Limits, p: SessionPatch) -> Result<Update, SessionError> {
    Ok(Update {
        name: p.name.as_deref().map(check_name).transpose()?,
        rate_hz: p.rate_hz.map(|r| limits.check_rate("rate_hz", r)).transpose()?,
        real_time_factor: p
            .real_time_factor
            .map(|f| limits.check_real_time_factor("real_time_factor", f))
            .transpose()?,
        unthrottled: p.unthrottled,
        paused: p.paused,
        gains: p.gains.map(Into::into),
        leader_limits: p.leader_limits.map(Into::into),
        comm: p.comm.map(|c| c.map(|c| c.to_core()).transpose()).transpose().map_err(invalid)?,
        sensing: p.sensing.map(|c| c.map(|c| c.to_core()).transpose()).transpose().map_err(invalid)?,
        actuation: p.actuation.map(|c| c.map(|c| c.to_core()).transpose()).transpose().map_err(invalid)?,
    })
}

fn invalid(e: formation_core::ParameterError) -> SessionError {
    SessionError::invalid(e.field, e.message)
}

pub fn advance(r: AdvanceRequest) -> Result<AdvanceOrder, SessionError> {
    let advance = match (r.steps, r.until) {
        (Some(n), None) => Advance::Steps(n),
        (None, Some(t)) => Advance::Until(t),
        _ => return Err(SessionError::invalid("steps", "give exactly one of steps or until")),
    };
    if r.sample_every == Some(0) {
        return Err(SessionError::invalid("sample_every", "must be 1 or more steps"));
    }
    let sample_states = r.sample_states.unwrap_or(false);
    if sample_states && r.sample_every.is_none() {
        return Err(SessionError::invalid("sample_states", "needs sample_every, the steps between the states"));
    }
    Ok(AdvanceOrder { advance, sample_every: r.sample_every, sample_states })
}

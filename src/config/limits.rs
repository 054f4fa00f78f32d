//! The limits on what clients may ask for, and the checks every edge
//! applies to what it receives.

use super::{at_least_one, bad, positive, ConfigError, ServeArgs};
use crate::session::{SessionError, SessionLimits};

/// Limits on what clients may ask for. Each has a clear error when hit.
#[derive(Debug, Clone, PartialEq)]
pub struct Limits {
    /// Sessions that may exist at once (running, paused, failed or ended but
    /// not yet deleted). Default 2,000.
    pub max_sessions: usize,
    /// Vehicles in one session. Default 10,000.
    pub max_vehicles: usize,
    /// Obstacles in one session. Default 10,000.
    pub max_obstacles: usize,
    /// Vehicles over all sessions: the memory and CPU budget. Default
    /// 1,000,000 (about 4 GB, measured in docs/reliability.md; a core steps
    /// about 10 M vehicle-steps a second).
    pub max_total_vehicles: usize,
    /// Obstacles over all sessions. Default 1,000,000.
    pub max_total_obstacles: usize,
    /// Sessions one client address may create per second (bursts of twice
    /// that). Default 5.
    pub session_creates_per_second: f64,
    /// Vertices in one polygon or polyline. Default 4,096 (the core's own cap).
    pub max_vertices: usize,
    /// Waypoints in one leader path. Default 10,000 (the core's own cap).
    pub max_waypoints: usize,
    /// Slowest step rate, Hz. Default 1.
    pub min_rate_hz: f64,
    /// Fastest step rate, Hz. Default 1,000.
    pub max_rate_hz: f64,
    /// Largest real-time factor. Default 100.
    pub max_real_time_factor: f64,
    /// Largest HTTP request body, bytes. Default 4 MiB.
    pub max_body_bytes: usize,
    /// Largest WebSocket message from a client, bytes. Default 1 MiB.
    pub max_ws_message_bytes: usize,
    /// Commands per second one client may send (token bucket, with a burst
    /// of twice this). Default 200.
    pub commands_per_second: f64,
    /// WebSocket clients watching one session. Default 64.
    pub max_clients_per_session: usize,
    /// Steps one `advance` request may ask for. Default 1,000,000.
    pub max_advance_steps: u64,
    /// Fastest state frame rate a WebSocket client may ask for, Hz. Default 1,000.
    pub max_frame_rate_hz: f64,
    /// Runs in one experiment. Default 100,000.
    pub max_experiment_runs: usize,
    /// Vehicle-steps in one experiment, over all its runs. Default 2e10
    /// (half an hour of two cores).
    pub max_experiment_vehicle_steps: u64,
    /// Experiments running at once. Default 2.
    pub max_experiments_running: usize,
    /// Experiments kept, running or done. Default 64.
    pub max_experiments_kept: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_sessions: 2_000,
            max_total_vehicles: 1_000_000,
            max_total_obstacles: 1_000_000,
            session_creates_per_second: 5.0,
            max_vehicles: 10_000,
            max_obstacles: 10_000,
            max_vertices: formation_core::obstacles::MAX_VERTICES,
            max_waypoints: formation_core::leader::MAX_WAYPOINTS,
            min_rate_hz: 1.0,
            max_rate_hz: 1_000.0,
            max_real_time_factor: 100.0,
            max_body_bytes: 4 << 20,
            max_ws_message_bytes: 1 << 20,
            commands_per_second: 200.0,
            max_clients_per_session: 64,
            max_advance_steps: 1_000_000,
            max_frame_rate_hz: 1_000.0,
            max_experiment_runs: 100_000,
            max_experiment_vehicle_steps: 20_000_000_000,
            max_experiments_running: 2,
            max_experiments_kept: 64,
        }
    }
}

/// The smallest real-time factor: a thousandth of real time (at 1 Hz, a
/// tick every 1,000 s).
pub const MIN_REAL_TIME_FACTOR: f64 = 1e-3;

impl Limits {
    /// The limits a session enforces itself.
    pub fn session(&self) -> SessionLimits {
        SessionLimits { max_obstacles: self.max_obstacles, max_advance_steps: self.max_advance_steps }
    }

    pub fn check_rate(&self, field: &str, rate_hz: f64) -> Result<f64, SessionError> {
        if !(rate_hz >= self.min_rate_hz && rate_hz <= self.max_rate_hz) {
            return Err(SessionError::limit(
                field,
                format!("must be between {} and {} Hz, got {rate_hz}", self.min_rate_hz, self.max_rate_hz),
            ));
        }
        Ok(rate_hz)
    }

    /// A real-time factor from [`MIN_REAL_TIME_FACTOR`] to the largest
    /// allowed: smaller ones would make a tick's period (one over rate
    /// times factor) longer than a clock can count.
    pub fn check_real_time_factor(&self, field: &str, rtf: f64) -> Result<f64, SessionError> {
        if !(rtf >= MIN_REAL_TIME_FACTOR && rtf <= self.max_real_time_factor) {
            return Err(SessionError::limit(
                field,
                format!("must be between {MIN_REAL_TIME_FACTOR} and {}, got {rtf}", self.max_real_time_factor),
            ));
        }
        Ok(rtf)
    }

    pub fn check_frame_rate(&self, field: &str, rate: f64) -> Result<f64, SessionError> {
        if !(rate > 0.0 && rate <= self.max_frame_rate_hz) {
            return Err(SessionError::limit(
                field,
                format!("must be above 0 and at most {}, got {rate}", self.max_frame_rate_hz),
            ));
        }
        Ok(rate)
    }

    pub fn check_waypoints(&self, field: &str, n: usize) -> Result<(), SessionError> {
        if n > self.max_waypoints {
            return Err(SessionError::limit(field, format!("at most {} waypoints, got {n}", self.max_waypoints)));
        }
        Ok(())
    }

    pub fn check_vertices(&self, field: &str, n: usize) -> Result<(), SessionError> {
        if n > self.max_vertices {
            return Err(SessionError::limit(field, format!("at most {} vertices, got {n}", self.max_vertices)));
        }
        Ok(())
    }
}

/// Names are for people: short and printable.
pub fn check_name(n: &str) -> Result<String, SessionError> {
    if n.chars().count() > 200 || n.chars().any(char::is_control) {
        return Err(SessionError::invalid("name", "at most 200 characters, none of them control characters"));
    }
    Ok(n.to_string())
}

/// The limits `a` sets, over the defaults `dl`.
pub(super) fn checked(a: &ServeArgs, dl: &Limits) -> Result<Limits, ConfigError> {
    let max_rate_hz = positive("max_rate_hz", a.max_rate_hz.unwrap_or(dl.max_rate_hz))?;
    let min_rate_hz = positive("min_rate_hz", a.min_rate_hz.unwrap_or(dl.min_rate_hz))?;
    if min_rate_hz > max_rate_hz {
        return Err(bad("min_rate_hz", format!("{min_rate_hz} is above max_rate_hz ({max_rate_hz})")));
    }
    let max_vertices = at_least_one("max_vertices", a.max_vertices.unwrap_or(dl.max_vertices))?;
    if max_vertices > dl.max_vertices {
        return Err(bad(
            "max_vertices",
            format!("at most {} (the core's own limit), got {max_vertices}", dl.max_vertices),
        ));
    }
    let max_waypoints = at_least_one("max_waypoints", a.max_waypoints.unwrap_or(dl.max_waypoints))?;
    if max_waypoints > dl.max_waypoints {
        return Err(bad(
            "max_waypoints",
            format!("at most {} (the core's own limit), got {max_waypoints}", dl.max_waypoints),
        ));
    }
    Ok(Limits {
        max_sessions: at_least_one("max_sessions", a.max_sessions.unwrap_or(dl.max_sessions))?,
        max_vehicles: at_least_one("max_vehicles", a.max_vehicles.unwrap_or(dl.max_vehicles))?,
        max_obstacles: a.max_obstacles.unwrap_or(dl.max_obstacles),
        max_total_vehicles: at_least_one("max_total_vehicles", a.max_total_vehicles.unwrap_or(dl.max_total_vehicles))?,
        max_total_obstacles: a.max_total_obstacles.unwrap_or(dl.max_total_obstacles),
        session_creates_per_second: positive(
            "session_creates_per_second",
            a.session_creates_per_second.unwrap_or(dl.session_creates_per_second),
        )?,
        max_vertices,
        max_waypoints,
        min_rate_hz,
        max_rate_hz,
        max_real_time_factor: positive(
            "max_real_time_factor",
            a.max_real_time_factor.unwrap_or(dl.max_real_time_factor),
        )?,
        max_body_bytes: at_least_one("max_body_bytes", a.max_body_bytes.unwrap_or(dl.max_body_bytes))?,
        max_ws_message_bytes: at_least_one(
            "max_ws_message_bytes",
            a.max_ws_message_bytes.unwrap_or(dl.max_ws_message_bytes),
        )?,
        commands_per_second: positive("commands_per_second", a.commands_per_second.unwrap_or(dl.commands_per_second))?,
        max_clients_per_session: a.max_clients_per_session.unwrap_or(dl.max_clients_per_session),
        max_advance_steps: at_least_one("max_advance_steps", a.max_advance_steps.unwrap_or(dl.max_advance_steps))?,
        max_frame_rate_hz: positive("max_frame_rate_hz", a.max_frame_rate_hz.unwrap_or(dl.max_frame_rate_hz))?,
        max_experiment_runs: at_least_one(
            "max_experiment_runs",
            a.max_experiment_runs.unwrap_or(dl.max_experiment_runs),
        )?,
        max_experiment_vehicle_steps: at_least_one(
            "max_experiment_vehicle_steps",
            a.max_experiment_vehicle_steps.unwrap_or(dl.max_experiment_vehicle_steps),
        )?,
        max_experiments_running: at_least_one(
            "max_experiments_running",
            a.max_experiments_running.unwrap_or(dl.max_experiments_running),
        )?,
        max_experiments_kept: at_least_one(
            "max_experiments_kept",
            a.max_experiments_kept.unwrap_or(dl.max_experiments_kept),
        )?,
    })
}

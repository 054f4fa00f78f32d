//! The virtual leader: a point that holds still, goes to a target, follows a
//! path of waypoints, or is driven by velocity commands, always within its
//! speed and acceleration bounds.

use thiserror::Error;

use super::geometry::{is_finite, Vec2};
use super::params::{LeaderParameters, MAX_MAGNITUDE};

/// Most waypoints one path may have.
pub const MAX_WAYPOINTS: usize = 10_000;

/// What the leader is doing.
#[derive(Debug, Clone, PartialEq)]
pub enum LeaderMode {
    /// Brake to a stop and stay there.
    Hold,
    /// Travel to `target` and stay there. `speed` defaults to the maximum.
    GoTo {
        /// Where to go.
        target: Vec2,
        /// At what speed, units/s (the largest allowed when `None`).
        speed: Option<f64>,
    },
    /// Visit `waypoints` in order at `speed`; with `looping`, go back to the
    /// first after the last, for ever. Otherwise stop at the last.
    Path {
        /// The points to visit, in order.
        waypoints: Vec<Vec2>,
        /// At what speed, units/s.
        speed: f64,
        /// Go round again after the last.
        looping: bool,
    },
    /// Teleoperation: move at `velocity` until the dead-man timeout passes
    /// without a fresh command, then brake to a stop.
    Velocity {
        /// The velocity, units/s.
        velocity: Vec2,
    },
    /// Drive like a vehicle: `linear` in the leader's own frame (`x`
    /// forward along its heading, `y` to its left) while the heading turns
    /// at `angular` (rad/s, counter-clockwise). Held until changed: the
    /// edge that streams it owns the dead-man (see the server's Foxglove
    /// teleop), since only it knows how often its client publishes.
    Twist {
        /// The velocity in the leader's frame, units/s.
        linear: Vec2,
        /// The turn rate, rad/s, counter-clockwise.
        angular: f64,
    },
}

impl LeaderMode {
    /// A short name for logs and displays.
    pub fn name(&self) -> &'static str {
        match self {
            LeaderMode::Hold => "hold",
            LeaderMode::GoTo { .. } => "go_to",
            LeaderMode::Path { .. } => "path",
            LeaderMode::Velocity { .. } => "velocity",
            LeaderMode::Twist { .. } => "twist",
        }
    }
}

/// A rejected leader command; the leader is unchanged.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("{field}: {message}")]
pub struct LeaderError {
    /// The dotted path of the field at fault, e.g. `mode.speed`.
    pub field: String,
    /// What is wrong with it.
    pub message: String,
}

fn err(field: impl Into<String>, message: impl Into<String>) -> LeaderError {
    LeaderError { field: field.into(), message: message.into() }
}

fn check_vec(field: &str, v: Vec2) -> Result<(), LeaderError> {
    if !is_finite(v) {
        return Err(err(field, "must be finite"));
    }
    if v.x.abs() > MAX_MAGNITUDE || v.y.abs() > MAX_MAGNITUDE {
        return Err(err(field, format!("magnitude exceeds {MAX_MAGNITUDE:e}")));
    }
    Ok(())
}

fn check_speed(field: &str, speed: f64, limits: &LeaderParameters) -> Result<(), LeaderError> {
    if !(speed.is_finite() && speed > 0.0) {
        return Err(err(field, format!("must be a finite number greater than 0, got {speed}")));
    }
    if speed > limits.max_speed {
        return Err(err(field, format!("{speed} exceeds leader_limits.max_speed = {}", limits.max_speed)));
    }
    Ok(())
}

/// Checks a mode against the leader's limits without applying it.
pub fn validate_mode(mode: &LeaderMode, limits: &LeaderParameters) -> Result<(), LeaderError> {
    match mode {
        LeaderMode::Hold => Ok(()),
        LeaderMode::GoTo { target, speed } => {
            check_vec("target", *target)?;
            if let Some(s) = speed {
                check_speed("speed", *s, limits)?;
            }
            Ok(())
        }
        LeaderMode::Path { waypoints, speed, looping } => {
            let least = if *looping { 2 } else { 1 };
            if waypoints.len() < least {
                return Err(err("waypoints", format!("needs at least {least} waypoints, got {}", waypoints.len())));
            }
            if waypoints.len() > MAX_WAYPOINTS {
                return Err(err("waypoints", format!("at most {MAX_WAYPOINTS} waypoints, got {}", waypoints.len())));
            }
            for (i, w) in waypoints.iter().enumerate() {
                check_vec(&format!("waypoints[{i}]"), *w)?;
            }
            check_speed("speed", *speed, limits)
        }
        LeaderMode::Velocity { velocity } => {
            check_vec("velocity", *velocity)?;
            if velocity.norm() > limits.max_speed {
                return Err(err(
                    "velocity",
                    format!("speed {} exceeds leader_limits.max_speed = {}", velocity.norm(), limits.max_speed),
                ));
            }
            Ok(())
        }
        LeaderMode::Twist { linear, angular } => {
            check_vec("linear", *linear)?;
            if linear.norm() > limits.max_speed {
                return Err(err(
                    "linear",
                    format!("speed {} exceeds leader_limits.max_speed = {}", linear.norm(), limits.max_speed),
                ));
            }
            if !angular.is_finite() {
                return Err(err("angular", "must be finite"));
            }
            if angular.abs() > limits.max_turn_rate {
                return Err(err(
                    "angular",
                    format!("turn rate {angular} exceeds leader_limits.max_turn_rate = {}", limits.max_turn_rate),
                ));
            }
            Ok(())
        }
    }
}

/// `a` in (-π, π].
fn wrap_angle(a: f64) -> f64 {
    let w = a.rem_euclid(std::f64::consts::TAU);
    if w > std::f64::consts::PI {
        w - std::f64::consts::TAU
    } else {
        w
    }
}

/// Something the leader did in a step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LeaderEvent {
    /// A go-to target or the end of a one-way path was reached.
    Arrived {
        /// Where it stopped.
        at: Vec2,
    },
    /// A teleop command went stale; the leader is braking.
    TeleopTimedOut,
}

/// A snapshot of the leader for the edges.
#[derive(Debug, Clone, PartialEq)]
pub struct LeaderState {
    /// Where the leader is, `q_VL`.
    pub position: Vec2,
    /// Its velocity, units/s.
    pub velocity: Vec2,
    /// Where the leader faces, rad from +x: turned by twist commands, and
    /// along its velocity whenever it moves in the other modes.
    pub heading: f64,
    /// What it is doing.
    pub mode: LeaderMode,
    /// The waypoint being headed for, in path mode.
    pub waypoint: Option<usize>,
    /// True once a go-to or one-way path is finished.
    pub arrived: bool,
}

/// The virtual leader.
#[derive(Debug, Clone)]
pub struct VirtualLeader {
    position: Vec2,
    velocity: Vec2,
    heading: f64,
    mode: LeaderMode,
    limits: LeaderParameters,
    waypoint: usize,
    arrived: bool,
    /// Sim time of the last teleop command.
    teleop_stamp: f64,
    teleop_stale: bool,
}

impl VirtualLeader {
    /// A leader at rest at `position`, holding, within `limits`.
    pub fn new(position: Vec2, limits: LeaderParameters) -> Self {
        Self {
            position,
            velocity: Vec2::zeros(),
            heading: 0.0,
            mode: LeaderMode::Hold,
            limits,
            waypoint: 0,
            arrived: false,
            teleop_stamp: 0.0,
            teleop_stale: false,
        }
    }

    /// Where the leader is, `q_VL`.
    pub fn position(&self) -> Vec2 {
        self.position
    }

    /// Its velocity, units/s.
    pub fn velocity(&self) -> Vec2 {
        self.velocity
    }

    /// What it is doing.
    pub fn mode(&self) -> &LeaderMode {
        &self.mode
    }

    /// The bounds on its motion.
    pub fn limits(&self) -> &LeaderParameters {
        &self.limits
    }

    /// A snapshot for the edges.
    pub fn state(&self) -> LeaderState {
        LeaderState {
            position: self.position,
            velocity: self.velocity,
            heading: self.heading,
            mode: self.mode.clone(),
            waypoint: matches!(self.mode, LeaderMode::Path { .. }).then_some(self.waypoint),
            arrived: self.arrived,
        }
    }

    /// Switches mode at sim time `now`. A velocity command in velocity mode
    /// refreshes the dead-man timer without resetting anything else.
    pub fn set_mode(&mut self, mode: LeaderMode, now: f64) -> Result<(), LeaderError> {
        validate_mode(&mode, &self.limits)?;
        if let LeaderMode::Velocity { .. } = mode {
            self.teleop_stamp = now;
            self.teleop_stale = false;
        }
        self.waypoint = 0;
        self.arrived = false;
        self.mode = mode;
        Ok(())
    }

    /// New limits; the current mode must still fit them.
    pub fn set_limits(&mut self, limits: LeaderParameters) -> Result<(), LeaderError> {
        validate_mode(&self.mode, &limits)?;
        self.limits = limits;
        Ok(())
    }

    /// Advances the leader by `dt` from sim time `now`.
    pub fn step(&mut self, dt: f64, now: f64) -> Option<LeaderEvent> {
        let a_max = self.limits.max_accel;
        let mut event = None;
        let desired = match &self.mode {
            LeaderMode::Hold => Vec2::zeros(),
            LeaderMode::GoTo { target, speed } => {
                let cruise = speed.unwrap_or(self.limits.max_speed);
                self.approach(*target, cruise, dt)
            }
            LeaderMode::Path { waypoints, speed, looping } => {
                let (speed, looping) = (*speed, *looping);
                let last = waypoints.len() - 1;
                // Skip the waypoints already reached this step.
                let mut k = self.waypoint;
                let mut hops = 0;
                while (waypoints[k] - self.position).norm() <= speed * dt && hops <= waypoints.len() {
                    if k == last && !looping {
                        break;
                    }
                    k = if k == last { 0 } else { k + 1 };
                    hops += 1;
                }
                self.waypoint = k;
                let target = waypoints[k];
                if k == last && !looping {
                    self.approach(target, speed, dt)
                } else {
                    let d = target - self.position;
                    let n = d.norm();
                    if n > 0.0 {
                        d * (speed / n)
                    } else {
                        Vec2::zeros()
                    }
                }
            }
            LeaderMode::Velocity { velocity } => {
                if now - self.teleop_stamp > self.limits.teleop_timeout {
                    if !self.teleop_stale {
                        self.teleop_stale = true;
                        event = Some(LeaderEvent::TeleopTimedOut);
                    }
                    Vec2::zeros()
                } else {
                    *velocity
                }
            }
            LeaderMode::Twist { linear, angular } => {
                self.heading = wrap_angle(self.heading + angular * dt);
                let (s, c) = self.heading.sin_cos();
                Vec2::new(c * linear.x - s * linear.y, s * linear.x + c * linear.y)
            }
        };

        let mut dv = desired - self.velocity;
        let dv_max = a_max * dt;
        let n = dv.norm();
        if n > dv_max {
            dv *= dv_max / n;
        }
        self.velocity += dv;
        let speed = self.velocity.norm();
        if speed > self.limits.max_speed {
            self.velocity *= self.limits.max_speed / speed;
        }
        self.position += self.velocity * dt;
        // Twist turns the heading itself; otherwise the leader faces where
        // it goes, and keeps its heading while it stands.
        if !matches!(self.mode, LeaderMode::Twist { .. }) && self.velocity.norm() > 1e-9 {
            self.heading = self.velocity.y.atan2(self.velocity.x);
        }

        // Snap onto a target once it is as good as reached, so arriving ends
        // in an exact rest rather than a creep: within what braking at the
        // acceleration bound covers in a step, and never farther than the
        // speed bound allows in a step (a large `max_accel` must not make
        // the leader jump).
        let target = match &self.mode {
            LeaderMode::GoTo { target, .. } => Some(*target),
            LeaderMode::Path { waypoints, looping: false, .. } if self.waypoint == waypoints.len() - 1 => {
                Some(waypoints[self.waypoint])
            }
            _ => None,
        };
        if let Some(t) = target {
            let snap = (0.5 * a_max * dt * dt).min(self.limits.max_speed * dt);
            if !self.arrived && (t - self.position).norm() <= snap && self.velocity.norm() <= dv_max {
                self.position = t;
                self.velocity = Vec2::zeros();
                self.arrived = true;
                event = Some(LeaderEvent::Arrived { at: t });
            }
        }
        event
    }

    /// The velocity that brings the leader to rest at `target` within its
    /// acceleration bound, travelling at no more than `cruise`.
    fn approach(&self, target: Vec2, cruise: f64, dt: f64) -> Vec2 {
        let d = target - self.position;
        let n = d.norm();
        if n == 0.0 {
            return Vec2::zeros();
        }
        let braking = (2.0 * self.limits.max_accel * n).sqrt();
        let speed = cruise.min(braking).min(n / dt);
        d * (speed / n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> LeaderParameters {
        LeaderParameters { max_speed: 1.0, max_accel: 0.5, teleop_timeout: 0.5, max_turn_rate: 1.0 }
    }

    fn run(leader: &mut VirtualLeader, steps: usize, dt: f64, t0: f64) -> (f64, f64, f64) {
        let (mut max_v, mut max_a, mut t) = (0.0f64, 0.0f64, t0);
        for _ in 0..steps {
            let v0 = leader.velocity();
            leader.step(dt, t);
            t += dt;
            max_v = max_v.max(leader.velocity().norm());
            max_a = max_a.max((leader.velocity() - v0).norm() / dt);
        }
        (max_v, max_a, t)
    }

    #[test]
    fn go_to_arrives_exactly_within_bounds() {
        let mut l = VirtualLeader::new(Vec2::zeros(), limits());
        l.set_mode(LeaderMode::GoTo { target: Vec2::new(20.0, -5.0), speed: None }, 0.0).unwrap();
        let (max_v, max_a, _) = run(&mut l, 600, 0.1, 0.0);
        assert_eq!(l.position(), Vec2::new(20.0, -5.0));
        assert_eq!(l.velocity(), Vec2::zeros());
        assert!(l.state().arrived);
        assert!(max_v <= 1.0 + 1e-12 && max_a <= 0.5 + 1e-9, "v {max_v} a {max_a}");
    }

    #[test]
    fn a_looping_path_keeps_going_round() {
        let mut l = VirtualLeader::new(Vec2::zeros(), limits());
        let square = vec![Vec2::zeros(), Vec2::new(10.0, 0.0), Vec2::new(10.0, 10.0), Vec2::new(0.0, 10.0)];
        l.set_mode(LeaderMode::Path { waypoints: square, speed: 0.5, looping: true }, 0.0).unwrap();
        let mut visited = std::collections::BTreeSet::new();
        let mut t = 0.0;
        for _ in 0..2000 {
            l.step(0.1, t);
            t += 0.1;
            visited.insert(l.state().waypoint.unwrap());
            let p = l.position();
            assert!(p.x > -1.0 && p.x < 11.0 && p.y > -1.0 && p.y < 11.0, "strayed to {p:?}");
        }
        assert_eq!(visited.len(), 4);
        assert!(!l.state().arrived);
    }

    #[test]
    fn a_one_way_path_stops_at_its_end() {
        let mut l = VirtualLeader::new(Vec2::zeros(), limits());
        let path = vec![Vec2::new(5.0, 0.0), Vec2::new(5.0, 5.0)];
        l.set_mode(LeaderMode::Path { waypoints: path, speed: 0.8, looping: false }, 0.0).unwrap();
        run(&mut l, 500, 0.1, 0.0);
        assert_eq!(l.position(), Vec2::new(5.0, 5.0));
        assert!(l.state().arrived);
    }

    #[test]
    fn twist_drives_along_the_heading_and_turns_it() {
        let mut l = VirtualLeader::new(Vec2::zeros(), limits());
        // Forward at 0.5 while turning at 0.25 rad/s: a circle of radius 2.
        l.set_mode(LeaderMode::Twist { linear: Vec2::new(0.5, 0.0), angular: 0.25 }, 0.0).unwrap();
        let dt = 0.01;
        let steps = (std::f64::consts::TAU / 0.25 / dt).round() as usize;
        let mut far = 0.0f64;
        for k in 0..steps {
            l.step(dt, k as f64 * dt);
            far = far.max(l.position().norm());
        }
        // The heading went once round, and so did the leader (the
        // acceleration bound makes its start a little late).
        assert!(l.state().heading.abs() < 0.25 * dt, "heading {}", l.state().heading);
        assert!(l.position().norm() < 0.5, "back near the start: {:?}", l.position());
        assert!((far - 4.0).abs() < 0.3, "a circle of diameter 4, reached {far}");
        // Sideways is to the left of the heading.
        l.set_mode(LeaderMode::Twist { linear: Vec2::new(0.0, 0.5), angular: 0.0 }, 0.0).unwrap();
        let start = l.position();
        for k in 0..2000 {
            l.step(dt, k as f64 * dt);
        }
        let moved = l.position() - start;
        let h = l.state().heading;
        let left = Vec2::new(-h.sin(), h.cos());
        assert!(moved.dot(&left) > 0.9 * moved.norm() && moved.norm() > 5.0, "{moved:?}");
    }

    #[test]
    fn twist_is_held_within_the_limits_and_the_heading_follows_motion_otherwise() {
        let lim = limits();
        assert_eq!(
            validate_mode(&LeaderMode::Twist { linear: Vec2::new(1.5, 0.0), angular: 0.0 }, &lim).unwrap_err().field,
            "linear"
        );
        assert_eq!(
            validate_mode(&LeaderMode::Twist { linear: Vec2::zeros(), angular: -1.5 }, &lim).unwrap_err().field,
            "angular"
        );
        assert_eq!(
            validate_mode(&LeaderMode::Twist { linear: Vec2::zeros(), angular: f64::NAN }, &lim).unwrap_err().field,
            "angular"
        );
        let mut l = VirtualLeader::new(Vec2::zeros(), lim);
        l.set_mode(LeaderMode::GoTo { target: Vec2::new(0.0, -10.0), speed: None }, 0.0).unwrap();
        run(&mut l, 20, 0.1, 0.0);
        assert!((l.state().heading + std::f64::consts::FRAC_PI_2).abs() < 1e-9, "faces south: {}", l.state().heading);
        // No dead-man in sim time: a twist runs until it is changed.
        l.set_mode(LeaderMode::Twist { linear: Vec2::new(0.3, 0.0), angular: 0.0 }, 0.0).unwrap();
        run(&mut l, 1000, 0.1, 0.0);
        assert!((l.velocity().norm() - 0.3).abs() < 1e-9);
    }

    #[test]
    fn teleop_stops_after_the_dead_man_timeout() {
        let mut l = VirtualLeader::new(Vec2::zeros(), limits());
        l.set_mode(LeaderMode::Velocity { velocity: Vec2::new(0.4, 0.0) }, 0.0).unwrap();
        let mut t = 0.0;
        let mut timed_out = false;
        for _ in 0..100 {
            if let Some(LeaderEvent::TeleopTimedOut) = l.step(0.1, t) {
                timed_out = true;
            }
            t += 0.1;
        }
        assert!(timed_out);
        assert_eq!(l.velocity(), Vec2::zeros());
        let stopped_at = l.position();
        assert!(stopped_at.x > 0.0 && stopped_at.x < 0.5, "{stopped_at:?}");
        // A fresh command moves it again.
        l.set_mode(LeaderMode::Velocity { velocity: Vec2::new(0.0, 0.4) }, t).unwrap();
        l.step(0.1, t);
        assert!(l.velocity().y > 0.0);
    }

    #[test]
    fn bad_modes_name_their_field() {
        let mut l = VirtualLeader::new(Vec2::zeros(), limits());
        let e = l.set_mode(LeaderMode::Velocity { velocity: Vec2::new(2.0, 0.0) }, 0.0).unwrap_err();
        assert_eq!(e.field, "velocity");
        let e = l
            .set_mode(
                LeaderMode::Path {
                    waypoints: vec![Vec2::zeros(), Vec2::new(f64::NAN, 0.0)],
                    speed: 0.5,
                    looping: false,
                },
                0.0,
            )
            .unwrap_err();
        assert_eq!(e.field, "waypoints[1]");
        let e = l
            .set_mode(LeaderMode::Path { waypoints: vec![Vec2::zeros()], speed: 0.5, looping: true }, 0.0)
            .unwrap_err();
        assert_eq!(e.field, "waypoints");
        assert_eq!(l.mode(), &LeaderMode::Hold);
    }
}

//! What a Foxglove client publishes to us: its channels, the ROS message
//! types its panels send (as JSON), and the teleop dead-man.
//!
//! - `geometry_msgs/Twist` (the Teleop panel): the leader drives like a
//!   vehicle: `linear.x` forward, `linear.y` to its left, `angular.z` its
//!   turn rate, clamped to the leader's limits.
//! - `geometry_msgs/PoseStamped` (the 3D panel's goal pose): the leader
//!   goes there.
//! - `geometry_msgs/PointStamped` (the 3D panel's point): a small circular
//!   obstacle is added there.
//! - `formation.VehicleFailure` (ours, for the Publish panel):
//!   `{"vehicle": 3, "failure": "silent"}` makes vehicle 3 fail from the
//!   next step on (`stop`, `drift`, `silent`); `"failure": null` recovers it.
//!
//! The Teleop panel sends while a button is held and nothing on release,
//! so the dead-man is ours, in wall time: no twist for twice the interval
//! seen between twists (at least [`MIN_TIMEOUT`]) and the leader holds.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use serde::Deserialize;

use crate::wire::StateFrame;

/// Most channels one client may advertise at once.
pub const MAX_CLIENT_CHANNELS: usize = 64;
/// The dead-man never fires sooner than this after a twist.
pub const MIN_TIMEOUT: Duration = Duration::from_millis(500);
/// … nor later than this.
pub const MAX_TIMEOUT: Duration = Duration::from_secs(10);
/// The interval assumed before two twists have been seen: the Teleop
/// panel's default rate is 1 Hz.
pub const FIRST_INTERVAL: Duration = Duration::from_secs(1);
/// The radius of an obstacle added by a clicked point, units.
pub const CLICKED_OBSTACLE_RADIUS: f64 = 1.0;

/// The schema name of a client channel whose messages fail vehicles.
pub const FAILURE_SCHEMA: &str = "formation.VehicleFailure";

/// A message on a `formation.VehicleFailure` channel.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VehicleFailure {
    pub vehicle: usize,
    /// The failure, or null to recover.
    pub failure: Option<crate::wire::FailureWire>,
}

/// What we do with a client channel's messages, by its schema name (ROS 1
/// or ROS 2 spelling).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Twist,
    Goal,
    Point,
    Failure,
    /// Advertised, but not something we act on (`/initialpose`, …).
    Unused,
}

impl Kind {
    pub fn of(schema_name: &str) -> Kind {
        match schema_name.replace("/msg/", "/").as_str() {
            "geometry_msgs/Twist" => Kind::Twist,
            "geometry_msgs/PoseStamped" => Kind::Goal,
            "geometry_msgs/PointStamped" => Kind::Point,
            FAILURE_SCHEMA => Kind::Failure,
            _ => Kind::Unused,
        }
    }
}

#[derive(Debug, Clone)]
pub struct ClientChannel {
    pub topic: String,
    pub kind: Kind,
}

/// A client's advertised channels.
#[derive(Debug, Default)]
pub struct ClientChannels {
    pub by_id: HashMap<u32, ClientChannel>,
}

#[derive(Debug, Default, Clone, Copy, Deserialize)]
pub struct Vector3 {
    #[serde(default)]
    pub x: f64,
    #[serde(default)]
    pub y: f64,
    #[serde(default)]
    pub z: f64,
}

#[derive(Debug, Deserialize)]
pub struct Twist {
    #[serde(default)]
    pub linear: Vector3,
    #[serde(default)]
    pub angular: Vector3,
}

#[derive(Debug, Default, Deserialize)]
pub struct Header {
    #[serde(default)]
    pub frame_id: String,
}

#[derive(Debug, Deserialize)]
pub struct Pose {
    pub position: Vector3,
}

#[derive(Debug, Deserialize)]
pub struct PoseStamped {
    #[serde(default)]
    pub header: Header,
    pub pose: Pose,
}

#[derive(Debug, Deserialize)]
pub struct PointStamped {
    #[serde(default)]
    pub header: Header,
    pub point: Vector3,
}

/// A point given in `frame` (`world`, `leader` or `vehicle-N`, as `/tf`
/// names them; empty means `world`), in the world.
pub fn in_world(frame: &str, x: f64, y: f64, now: &StateFrame) -> Result<(f64, f64), String> {
    let (ox, oy, yaw) = match frame {
        "" | "world" => return Ok((x, y)),
        "leader" => (now.leader.position.x, now.leader.position.y, now.leader.heading),
        f => match f.strip_prefix("vehicle-").and_then(|n| n.parse::<usize>().ok()).and_then(|i| now.vehicles.get(i)) {
            Some(v) => (v.x, v.y, v.theta),
            None => {
                return Err(format!(
                    "unknown frame {f:?}: the frames are world, leader and vehicle-0 to vehicle-{}",
                    now.vehicles.len().saturating_sub(1)
                ))
            }
        },
    };
    let (s, c) = yaw.sin_cos();
    Ok((ox + c * x - s * y, oy + s * x + c * y))
}

/// The teleop dead-man, in wall time.
#[derive(Debug)]
pub struct DeadMan {
    last: Option<Instant>,
    interval: Duration,
    deadline: Option<Instant>,
}

impl Default for DeadMan {
    fn default() -> Self {
        DeadMan { last: None, interval: FIRST_INTERVAL, deadline: None }
    }
}

impl DeadMan {
    /// A twist came at `now`. A gap shorter than the timeout running is
    /// the interval of a stream of twists; a longer one is a new press.
    pub fn fed(&mut self, now: Instant) {
        if let (Some(last), Some(_)) = (self.last, self.deadline) {
            self.interval = now.duration_since(last);
        }
        self.last = Some(now);
        self.deadline = Some(now + self.timeout());
    }

    pub fn timeout(&self) -> Duration {
        (2 * self.interval).clamp(MIN_TIMEOUT, MAX_TIMEOUT)
    }

    /// When the leader must stop, if it is being driven.
    pub fn deadline(&self) -> Option<Instant> {
        self.deadline
    }

    /// The leader was stopped (or driven some other way).
    pub fn disarm(&mut self) {
        self.deadline = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_dead_man_waits_twice_the_interval_and_never_less_than_half_a_second() {
        let t0 = Instant::now();
        let ms = Duration::from_millis;
        let mut d = DeadMan::default();
        d.fed(t0);
        // Before a second twist, Studio's default rate is assumed.
        assert_eq!(d.deadline(), Some(t0 + ms(2000)));
        // At 1 Hz: two seconds, so holding a button does not stutter.
        d.fed(t0 + ms(1000));
        assert_eq!(d.deadline(), Some(t0 + ms(3000)));
        // At 10 Hz: the floor.
        d.fed(t0 + ms(1100));
        assert_eq!(d.deadline(), Some(t0 + ms(1600)));
        // Released, fired, pressed again much later: that gap is no interval.
        d.disarm();
        d.fed(t0 + ms(9000));
        assert_eq!(d.timeout(), ms(500));
    }

    #[test]
    fn points_in_a_vehicle_frame_are_turned_and_moved_into_the_world() {
        let mut w = formation_core::World::new(formation_core::presets::fig10_passage_looping()).unwrap();
        w.step();
        let f = StateFrame::capture(1, &w, 0, false, false);
        let v = &f.vehicles[2];
        let (x, y) = in_world("vehicle-2", 1.0, 0.0, &f).unwrap();
        assert!((x - (v.x + v.theta.cos())).abs() < 1e-12 && (y - (v.y + v.theta.sin())).abs() < 1e-12);
        assert_eq!(in_world("world", 3.0, 4.0, &f).unwrap(), (3.0, 4.0));
        assert!(in_world("vehicle-99", 0.0, 0.0, &f).unwrap_err().contains("unknown frame"));
        assert_eq!(Kind::of("geometry_msgs/msg/Twist"), Kind::Twist);
        assert_eq!(Kind::of("geometry_msgs/PoseWithCovarianceStamped"), Kind::Unused);
    }
}

//! What a step reports: the metrics of the current state and the events
//! that happened during the step.

use super::geometry::Vec2;
use super::obstacles::ObstacleId;

/// Who touched whom.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ContactKind {
    /// A vehicle touched an obstacle.
    VehicleObstacle {
        /// The vehicle, by index.
        vehicle: usize,
        /// The obstacle.
        obstacle: ObstacleId,
    },
    /// Two vehicles touched.
    VehicleVehicle {
        /// One vehicle, by index (the lower).
        a: usize,
        /// The other.
        b: usize,
    },
}

/// A contact that began in a step: the body discs started touching.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactEvent {
    /// The tick at which it began.
    pub tick: u64,
    /// The sim time at which it began, seconds.
    pub time: f64,
    /// Who touched whom.
    pub kind: ContactKind,
}

/// Why a vehicle was flagged and held.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultReason {
    /// Its state would have become NaN or infinite.
    NonFinite,
    /// Its speed or distance would have exceeded the runaway limits.
    Runaway,
}

impl FaultReason {
    /// The reason as the wire spells it (`non_finite`, `runaway`).
    pub fn name(&self) -> &'static str {
        match self {
            FaultReason::NonFinite => "non_finite",
            FaultReason::Runaway => "runaway",
        }
    }
}

/// Something that happened in a step.
#[derive(Debug, Clone, PartialEq)]
pub enum SimEvent {
    /// Two bodies, or a body and an obstacle, started touching.
    Contact(ContactEvent),
    /// A vehicle was flagged and held.
    VehicleFaulted {
        /// The tick of the step.
        tick: u64,
        /// Its sim time, seconds.
        time: f64,
        /// The vehicle, by index.
        vehicle: usize,
        /// Why.
        reason: FaultReason,
    },
    /// A vehicle failed on its schedule (`failure`), or recovered (`None`).
    VehicleFailure {
        /// The tick of the step.
        tick: u64,
        /// Its sim time, seconds.
        time: f64,
        /// The vehicle, by index.
        vehicle: usize,
        /// What it does now; `None`: it recovered.
        failure: Option<crate::imperfect::Failure>,
    },
    /// The leader reached a go-to target or the end of a one-way path.
    LeaderArrived {
        /// The tick of the step.
        tick: u64,
        /// Its sim time, seconds.
        time: f64,
        /// Where it stopped.
        at: Vec2,
    },
    /// A teleop command went stale; the leader is braking.
    TeleopTimedOut {
        /// The tick of the step.
        tick: u64,
        /// Its sim time, seconds.
        time: f64,
    },
}

/// Metrics of the world's current state.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Metrics {
    /// Steps taken so far.
    pub tick: u64,
    /// Simulated time, seconds.
    pub time: f64,
    /// Largest distance of a handle point from where the formation puts it.
    pub formation_error_max: f64,
    /// Root mean square of those distances.
    pub formation_error_rms: f64,
    /// Smallest distance from a body disc's edge to an obstacle, when one is
    /// within the sensing range of some axle centre. Negative when overlapping.
    pub min_clearance: Option<f64>,
    /// The smallest `min_clearance` of any state so far, the initial one
    /// included: what "without collision" is about. `None` while no
    /// obstacle has been in range.
    pub min_clearance_run: Option<f64>,
    /// Contact events so far, of both kinds.
    pub contacts: u64,
    /// Contacts between a vehicle and an obstacle so far.
    pub vehicle_obstacle_contacts: u64,
    /// Contacts between two vehicles so far.
    pub vehicle_vehicle_contacts: u64,
    /// Pairs in contact right now.
    pub active_contacts: usize,
    /// Vehicles flagged and held.
    pub faulted: usize,
    /// Vehicles failing now (stopped, drifting or silent), by command or
    /// schedule.
    pub failing: usize,
    /// Failures begun so far.
    pub failures: u64,
}

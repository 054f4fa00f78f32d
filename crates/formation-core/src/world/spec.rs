//! What a world is built from, and why a spec cannot be built.

use thiserror::Error;

use crate::formation::{FormationError, FormationSpec};
use crate::geometry::Vec2;
use crate::leader::{LeaderError, LeaderMode};
use crate::metrics::FaultReason;
use crate::obstacles::{ObstacleError, ObstacleId, ObstacleShape};
use crate::params::{ParameterError, SimParameters};
use crate::vehicle::VehicleState;

/// Everything needed to build a world.
#[derive(Debug, Clone, PartialEq)]
pub struct WorldSpec {
    /// The parameters.
    pub params: SimParameters,
    /// Initial states, one per formation vehicle.
    pub vehicles: Vec<VehicleState>,
    /// The formation: each vehicle's leader offset and neighbour links.
    pub formation: FormationSpec,
    /// The obstacles at the start, by id.
    pub obstacles: Vec<(ObstacleId, ObstacleShape)>,
    /// Where the virtual leader starts.
    pub leader_position: Vec2,
    /// What the leader does from the start.
    pub leader_mode: LeaderMode,
    /// Vehicles that fail, and recover, at set times.
    pub failures: Vec<crate::imperfect::ScheduledFailure>,
}

/// A spec that cannot be built, with the field at fault.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum SpecError {
    /// A parameter out of range.
    #[error(transparent)]
    Parameters(#[from] ParameterError),
    /// A formation that does not check.
    #[error(transparent)]
    Formation(#[from] FormationError),
    /// As many initial states as vehicles in the formation are needed.
    #[error("vehicles: {vehicles} initial states for a formation of {formation} vehicles")]
    VehicleCount {
        /// The initial states given.
        vehicles: usize,
        /// The vehicles of the formation.
        formation: usize,
    },
    /// An initial state with a value out of range.
    #[error("vehicles[{index}].{field}: {message}")]
    Vehicle {
        /// The vehicle.
        index: usize,
        /// Its field at fault (`x`, `theta`, ...).
        field: &'static str,
        /// What is wrong with it.
        message: String,
    },
    /// A bad obstacle.
    #[error("obstacles[{index}].{error}")]
    Obstacle {
        /// Its place in the list.
        index: usize,
        /// What is wrong with it.
        error: ObstacleError,
    },
    /// A bad leader position or mode.
    #[error("leader.{0}")]
    Leader(LeaderError),
}

impl SpecError {
    /// The dotted path of the offending field.
    pub fn field(&self) -> String {
        match self {
            SpecError::Parameters(e) => e.field.clone(),
            SpecError::Formation(FormationError::Invalid { field, .. }) => field.clone(),
            SpecError::Formation(_) => "formation".into(),
            SpecError::VehicleCount { .. } => "vehicles".into(),
            SpecError::Vehicle { index, field, .. } => format!("vehicles[{index}].{field}"),
            SpecError::Obstacle { index, error } => match error {
                ObstacleError::Invalid { field, .. } => format!("obstacles[{index}].{field}"),
                _ => format!("obstacles[{index}].id"),
            },
            SpecError::Leader(e) => format!("leader.{}", e.field),
        }
    }
}

/// Whether a vehicle is integrating normally.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VehicleStatus {
    /// Integrating normally.
    Ok,
    /// Flagged and held at its last good state, at rest.
    Faulted(FaultReason),
    /// Failing, by command or schedule; it may recover.
    Failing(crate::imperfect::Failure),
}

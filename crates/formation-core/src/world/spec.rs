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
    pub params: SimParameters,
    /// Initial states, one per formation vehicle.
    pub vehicles: Vec<VehicleState>,
    pub formation: FormationSpec,
    pub obstacles: Vec<(ObstacleId, ObstacleShape)>,
    pub leader_position: Vec2,
    pub leader_mode: LeaderMode,
}

/// A spec that cannot be built, with the field at fault.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum SpecError {
    #[error(transparent)]
    Parameters(#[from] ParameterError),
    #[error(transparent)]
    Formation(#[from] FormationError),
    #[error("vehicles: {vehicles} initial states for a formation of {formation} vehicles")]
    VehicleCount { vehicles: usize, formation: usize },
    #[error("vehicles[{index}].{field}: {message}")]
    Vehicle { index: usize, field: &'static str, message: String },
    #[error("obstacles[{index}].{error}")]
    Obstacle { index: usize, error: ObstacleError },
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
    Ok,
    /// Flagged and held at its last good state, at rest.
    Faulted(FaultReason),
}

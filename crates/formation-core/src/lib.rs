#![deny(missing_docs)]
//! The simulation core: the paper's formation model, pure and deterministic.
//!
//! Nothing in this module performs I/O, reads a clock, logs, starts threads
//! or knows about async runtimes and wire formats (a large world runs its
//! shares on a [`Parallel`] runner only when its caller gives it one). The edges (the headless
//! runner, the server, the recorder) drive a [`World`] one step at a time and
//! convert its state to whatever they need.

// `!(x > 0.0)` is used on purpose: it rejects NaN along with the small values.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod contacts;
pub mod forces;
pub mod formation;
pub mod geometry;
pub mod imperfect;
mod kinematics;
pub mod leader;
pub mod metrics;
pub mod obstacles;
pub mod params;
pub mod presets;
pub mod rng;
pub mod vehicle;
pub mod world;

pub use forces::ForceBreakdown;
pub use formation::{Formation, FormationError, FormationSpec, NeighbourLink, VehicleLinks};
pub use geometry::Vec2;
pub use imperfect::{ActuationParameters, CommParameters, Failure, LossModel, ScheduledFailure, SensingParameters};
pub use leader::{LeaderError, LeaderMode, LeaderState, VirtualLeader};
pub use metrics::{ContactEvent, ContactKind, Metrics, SimEvent};
pub use obstacles::{ObstacleError, ObstacleId, ObstacleSet, ObstacleShape, MAX_OBSTACLE_ID};
pub use params::{
    Gains, GainsChange, LeaderParameters, LeaderParametersChange, ParameterError, SimParameters, VehicleParameters,
};
pub use vehicle::VehicleState;
pub use world::{Forces, Job, Parallel, Points, SpecError, VehicleIter, VehicleStatus, Vehicles, World, WorldSpec};

//! Experiments: one request for many runs of a scenario (a grid of
//! settings times a set of seeds), stepped in batch, and the table of
//! what happened in each.

use std::collections::BTreeMap;

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::SessionSpec;

/// `POST /v1/experiments`: a base scenario, the settings to vary, the
/// seeds, how long each run goes on.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ExperimentRequest {
    /// A label for people; at most 200 characters.
    #[serde(default)]
    pub name: Option<String>,
    /// The scenario every run starts from: a preset with overrides, or a
    /// full spec, as `POST /v1/sessions` takes it (its pacing, recording
    /// and seed are not used: each run is stepped as fast as it goes, and
    /// `seeds` gives the seeds).
    pub base: SessionSpec,
    /// The settings to vary, by their path in the run's complete spec
    /// (`params.gains.k_vl`, `obstacles.0.radius`, `leader.mode.speed`,
    /// `rate_hz`): a list of values, or a range. Every combination is run.
    /// Empty or absent: the base alone.
    #[serde(default)]
    pub vary: BTreeMap<String, VaryValues>,
    /// The seeds of the base's random parts: a count (seeds 1 to n) or a
    /// list. Default 1 (seed 1).
    #[serde(default)]
    pub seeds: Option<Seeds>,
    /// How long each run goes on, sim seconds. Default the preset's
    /// duration (required without a preset).
    #[serde(default)]
    pub until: Option<f64>,
    /// What counts as settled. Default below 0.1 for 1 s.
    #[serde(default)]
    pub settle: Option<Settle>,
    /// End a run as soon as it has settled, instead of at `until`.
    /// Default false.
    #[serde(default)]
    pub stop_when_settled: Option<bool>,
}

/// A setting's values: a list (numbers, or `true`/`false`), or `count`
/// evenly spaced numbers from `from` to `to`, both included.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(untagged)]
pub enum VaryValues {
    List(Vec<serde_json::Value>),
    Range(VaryRange),
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct VaryRange {
    pub from: f64,
    pub to: f64,
    pub count: u64,
}

/// A count of seeds (1 to n), or the seeds themselves.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(untagged)]
pub enum Seeds {
    Count(u64),
    List(Vec<u64>),
}

/// Settled: the largest formation error below `below` for `for` sim
/// seconds on end.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Settle {
    pub below: f64,
    #[serde(rename = "for")]
    pub for_s: f64,
}

impl Default for Settle {
    fn default() -> Self {
        Settle { below: 0.1, for_s: 1.0 }
    }
}

/// Where an experiment is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ExperimentStatus {
    Running,
    Done,
    Cancelled,
}

/// An experiment as `GET /v1/experiments/{id}` shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ExperimentInfo {
    pub id: u64,
    pub name: Option<String>,
    pub status: ExperimentStatus,
    pub created_at_ms: u64,
    /// The settings varied, in the order of the runs' nesting (the last
    /// varies fastest), then the seeds.
    pub vary: Vec<String>,
    pub seeds: Vec<u64>,
    pub runs: u64,
    pub runs_done: u64,
    /// Vehicle-steps taken so far, over all runs.
    pub vehicle_steps: u64,
    /// Vehicle-steps a second since the experiment started (until it ended).
    pub vehicle_steps_per_second: f64,
    /// Wall seconds since it started, or that it took.
    pub elapsed_s: f64,
    /// Wall seconds left at the rate so far; absent when done or not yet known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eta_s: Option<f64>,
    pub threads: u64,
    /// On a cluster, the nodes that have run its batches so far.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub nodes: Vec<String>,
    pub links: ExperimentLinks,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ExperimentLinks {
    #[serde(rename = "self")]
    pub this: String,
    pub results: String,
    pub csv: String,
}

impl ExperimentLinks {
    pub fn of(id: u64) -> Self {
        ExperimentLinks {
            this: format!("/v1/experiments/{id}"),
            results: format!("/v1/experiments/{id}/results"),
            csv: format!("/v1/experiments/{id}/results?format=csv"),
        }
    }
}

/// What one run did.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct RunRow {
    /// The run's number, from 0: `POST /v1/experiments/{id}/runs/{run}/session`
    /// opens it as a session.
    pub run: u64,
    /// Its value of each varied setting, by path.
    pub values: BTreeMap<String, serde_json::Value>,
    pub seed: u64,
    /// Why it ended: `until` (it ran its time), `settled` (it had settled
    /// and was stopped), `faulted` (every vehicle was held).
    pub ended: String,
    pub ticks: u64,
    pub sim_time: f64,
    /// The largest and the RMS formation error at the end.
    pub final_error_max: f64,
    pub final_error_rms: f64,
    /// The most each reached, over every state of the run.
    pub peak_error_max: f64,
    pub peak_error_rms: f64,
    /// When the formation last went below the settle threshold to stay
    /// there to the end, for the settle time at least; null when it never
    /// did.
    pub settling_time: Option<f64>,
    /// The smallest clearance between a body and an obstacle; null when no
    /// obstacle came within sensing range.
    pub min_clearance: Option<f64>,
    pub contacts: u64,
    pub vehicle_obstacle_contacts: u64,
    pub vehicle_vehicle_contacts: u64,
    /// Vehicles faulted and held at the end.
    pub faults: u64,
    /// Each vehicle's integral of |u|² dt, averaged over the vehicles.
    pub control_effort: f64,
    /// Each vehicle's distance travelled (the integral of |v| dt),
    /// averaged over the vehicles.
    pub path_length: f64,
    /// Wall milliseconds the run took on its thread.
    pub wall_ms: f64,
}

/// One metric across a grid point's seeds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Spread {
    /// Runs with a value (settling time and clearance can be null).
    pub n: u64,
    pub mean: Option<f64>,
    /// Sample standard deviation (n − 1); null below two values.
    pub std: Option<f64>,
    pub min: Option<f64>,
    pub p25: Option<f64>,
    pub median: Option<f64>,
    pub p75: Option<f64>,
    pub max: Option<f64>,
}

/// One grid point: its values and each metric across its seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct GroupRow {
    pub values: BTreeMap<String, serde_json::Value>,
    pub runs: u64,
    pub metrics: BTreeMap<String, Spread>,
}

/// `GET /v1/experiments/{id}/results`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ExperimentResults {
    pub experiment: ExperimentInfo,
    /// The runs done, in run order.
    pub runs: Vec<RunRow>,
    /// Per grid point, over the runs done.
    pub groups: Vec<GroupRow>,
}

/// `GET /v1/experiments/{id}/runs/{run}`: a run's row and the complete
/// spec it ran, which `POST /v1/sessions` takes as it is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct RunDetail {
    pub run: u64,
    pub values: BTreeMap<String, serde_json::Value>,
    pub seed: u64,
    pub spec: SessionSpec,
    /// Its row, once it has run.
    pub row: Option<RunRow>,
}

/// `POST /v1/experiments/{id}/runs/{run}/session`: open a run as a
/// session, paused at its start.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RunSessionRequest {
    /// Record it. Default false.
    #[serde(default)]
    pub record: Option<bool>,
}

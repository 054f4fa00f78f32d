//! The parameters of a session as a spec gives them and as `PATCH`
//! changes them: every field optional, over the preset's or the paper's.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::{ActuationWire, CommWire, SensingWire};
use formation_core::{Gains, GainsChange, LeaderParameters, LeaderParametersChange, VehicleParameters};

/// Model parameters; every field is optional and defaults to the preset's
/// value or the paper's.
#[serde_with::skip_serializing_none]
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ParamsPatch {
    #[serde(default)]
    pub gains: Option<GainsPatch>,
    #[serde(default)]
    pub vehicle: Option<VehiclePatch>,
    #[serde(default)]
    pub leader_limits: Option<LeaderLimitsPatch>,
    /// A vehicle faster than this is flagged and held, units/s. Default 1,000.
    #[serde(default)]
    pub runaway_speed: Option<f64>,
    /// A vehicle farther than this from the origin is flagged and held, units. Default 1e8.
    #[serde(default)]
    pub runaway_distance: Option<f64>,
    /// Beyond the paper: links that lose and delay (docs/model.md). Default off.
    #[serde(default)]
    pub comm: Option<CommWire>,
    /// Beyond the paper: sensors that err. Default off.
    #[serde(default)]
    pub sensing: Option<SensingWire>,
    /// Beyond the paper: wheels that saturate and lag. Default off.
    #[serde(default)]
    pub actuation: Option<ActuationWire>,
}

/// The potential-field gains (model.md). Omitted fields keep their value.
#[serde_with::skip_serializing_none]
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct GainsPatch {
    /// `k_VL`, pull towards the place around the leader, 1/s². Default 0.01.
    #[serde(default)]
    pub k_vl: Option<f64>,
    /// `k_IV`, pull towards the places relative to neighbours, 1/s². Default 0.005.
    #[serde(default)]
    pub k_iv: Option<f64>,
    /// `k_OB`, obstacle repulsion, units²/s². Default 1.
    #[serde(default)]
    pub k_ob: Option<f64>,
    /// `k_f`, damping. Default 0.2.
    #[serde(default)]
    pub k_f: Option<f64>,
    /// `λ`, component-wise clip of the control, units/s². Default 1.
    #[serde(default)]
    pub clip: Option<f64>,
    /// `R_s`, obstacle sensing range, units. Default 8.
    #[serde(default)]
    pub sensing_range: Option<f64>,
    /// Turn the obstacle force halfway towards the leader. Default true.
    #[serde(default)]
    pub rotation: Option<bool>,
    /// An extension beyond the paper: push each vehicle away from the
    /// bodies of the others (docs/model.md). Default false.
    #[serde(default)]
    pub vehicle_repulsion: Option<bool>,
    /// `k_VV`, the other vehicles' repulsion, units²/s². Default 5.
    #[serde(default)]
    pub k_vv: Option<f64>,
    /// `R_v`, the range of another vehicle's push, units. Default 3, at most 50.
    #[serde(default)]
    pub vehicle_range: Option<f64>,
    /// Turn the other vehicles' push halfway towards the leader with the
    /// obstacle force. Default false.
    #[serde(default)]
    pub vehicle_rotation: Option<bool>,
}

impl GainsPatch {
    pub fn apply(&self, g: Gains) -> Gains {
        GainsChange::from(*self).apply(g)
    }

    pub fn full(g: &Gains) -> Self {
        GainsPatch {
            k_vl: Some(g.k_vl),
            k_iv: Some(g.k_iv),
            k_ob: Some(g.k_ob),
            k_f: Some(g.k_f),
            clip: Some(g.clip),
            sensing_range: Some(g.sensing_range),
            rotation: Some(g.rotation),
            vehicle_repulsion: Some(g.vehicle_repulsion),
            k_vv: Some(g.k_vv),
            vehicle_range: Some(g.vehicle_range),
            vehicle_rotation: Some(g.vehicle_rotation),
        }
    }
}

impl From<GainsPatch> for GainsChange {
    fn from(p: GainsPatch) -> Self {
        GainsChange {
            k_vl: p.k_vl,
            k_iv: p.k_iv,
            k_ob: p.k_ob,
            k_f: p.k_f,
            clip: p.clip,
            sensing_range: p.sensing_range,
            rotation: p.rotation,
            vehicle_repulsion: p.vehicle_repulsion,
            k_vv: p.k_vv,
            vehicle_range: p.vehicle_range,
            vehicle_rotation: p.vehicle_rotation,
        }
    }
}

impl From<GainsChange> for GainsPatch {
    fn from(c: GainsChange) -> Self {
        GainsPatch {
            k_vl: c.k_vl,
            k_iv: c.k_iv,
            k_ob: c.k_ob,
            k_f: c.k_f,
            clip: c.clip,
            sensing_range: c.sensing_range,
            rotation: c.rotation,
            vehicle_repulsion: c.vehicle_repulsion,
            k_vv: c.k_vv,
            vehicle_range: c.vehicle_range,
            vehicle_rotation: c.vehicle_rotation,
        }
    }
}

/// The physical vehicle. Omitted fields keep their value.
#[serde_with::skip_serializing_none]
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct VehiclePatch {
    /// `L`, handle point ahead of the axle, units. Default 0.5.
    #[serde(default)]
    pub handle_distance: Option<f64>,
    /// `m`. Default 1.
    #[serde(default)]
    pub mass: Option<f64>,
    /// `J`. Default 1.
    #[serde(default)]
    pub inertia: Option<f64>,
    /// Body disc radius, for contacts, units. Default 0.5.
    #[serde(default)]
    pub body_radius: Option<f64>,
}

impl VehiclePatch {
    pub(super) fn apply(&self, v: VehicleParameters) -> VehicleParameters {
        VehicleParameters {
            handle_distance: self.handle_distance.unwrap_or(v.handle_distance),
            mass: self.mass.unwrap_or(v.mass),
            inertia: self.inertia.unwrap_or(v.inertia),
            body_radius: self.body_radius.unwrap_or(v.body_radius),
        }
    }
}

/// Bounds on the leader's motion. Omitted fields keep their value.
#[serde_with::skip_serializing_none]
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct LeaderLimitsPatch {
    /// Units/s. Default 1.
    #[serde(default)]
    pub max_speed: Option<f64>,
    /// Units/s². Default 0.5.
    #[serde(default)]
    pub max_accel: Option<f64>,
    /// Velocity teleop dead-man timeout, simulated seconds. Default 0.5.
    #[serde(default)]
    pub teleop_timeout: Option<f64>,
    /// Largest turn rate in twist mode, rad/s. Default 1.
    #[serde(default)]
    pub max_turn_rate: Option<f64>,
}

impl LeaderLimitsPatch {
    pub fn apply(&self, l: LeaderParameters) -> LeaderParameters {
        LeaderParametersChange::from(*self).apply(l)
    }

    pub fn full(l: &LeaderParameters) -> Self {
        LeaderLimitsPatch {
            max_speed: Some(l.max_speed),
            max_accel: Some(l.max_accel),
            teleop_timeout: Some(l.teleop_timeout),
            max_turn_rate: Some(l.max_turn_rate),
        }
    }
}

impl From<LeaderLimitsPatch> for LeaderParametersChange {
    fn from(p: LeaderLimitsPatch) -> Self {
        LeaderParametersChange {
            max_speed: p.max_speed,
            max_accel: p.max_accel,
            teleop_timeout: p.teleop_timeout,
            max_turn_rate: p.max_turn_rate,
        }
    }
}

impl From<LeaderParametersChange> for LeaderLimitsPatch {
    fn from(c: LeaderParametersChange) -> Self {
        LeaderLimitsPatch {
            max_speed: c.max_speed,
            max_accel: c.max_accel,
            teleop_timeout: c.teleop_timeout,
            max_turn_rate: c.max_turn_rate,
        }
    }
}

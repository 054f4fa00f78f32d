//! Every tunable number of the model, one struct per concern, each field with
//! its unit and default. Defaults are the paper's where it gives them and the
//! values of `model.md` where it does not.

use thiserror::Error;

use crate::imperfect::{ActuationParameters, CommParameters, SensingParameters};

/// A parameter that failed validation, named by its field.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("{field}: {message}")]
pub struct ParameterError {
    /// Dotted path of the offending field, e.g. `gains.k_vl`.
    pub field: String,
    /// What is wrong with it.
    pub message: String,
}

impl ParameterError {
    /// An error of `field` (a dotted path) saying `message`.
    pub fn new(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self { field: field.into(), message: message.into() }
    }
}

/// Largest magnitude accepted for any length, gain or speed. Anything larger
/// is a unit mistake, and would make sums lose all precision.
pub const MAX_MAGNITUDE: f64 = 1.0e9;

/// The largest `gains.vehicle_range`. The push is meant to be local (below
/// the gap between places, docs/model.md); a range that spans the whole
/// formation would make its pair search all-pairs, in time and memory.
pub const MAX_VEHICLE_RANGE: f64 = 50.0;

pub(crate) fn check_finite(field: &str, v: f64) -> Result<(), ParameterError> {
    if !v.is_finite() {
        return Err(ParameterError::new(field, format!("must be a finite number, got {v}")));
    }
    if v.abs() > MAX_MAGNITUDE {
        return Err(ParameterError::new(field, format!("magnitude {v} exceeds {MAX_MAGNITUDE:e}")));
    }
    Ok(())
}

pub(crate) fn check_positive(field: &str, v: f64) -> Result<(), ParameterError> {
    check_finite(field, v)?;
    if v <= 0.0 {
        return Err(ParameterError::new(field, format!("must be greater than 0, got {v}")));
    }
    Ok(())
}

pub(crate) fn check_non_negative(field: &str, v: f64) -> Result<(), ParameterError> {
    check_finite(field, v)?;
    if v < 0.0 {
        return Err(ParameterError::new(field, format!("must be 0 or more, got {v}")));
    }
    Ok(())
}

/// The potential-field gains and limits (eq. 8-28).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gains {
    /// `k_VL`, pull towards the place around the virtual leader, 1/s². Default 0.01.
    pub k_vl: f64,
    /// `k_IV`, pull towards the places relative to neighbours, 1/s². Default 0.005.
    pub k_iv: f64,
    /// `k_OB`, obstacle repulsion, units²/s². Default 1.
    pub k_ob: f64,
    /// `k_f`, damping, units^½/s. Default 0.2.
    pub k_f: f64,
    /// `λ`, component-wise clip of the control `u`, units/s². Default 1.
    pub clip: f64,
    /// `R_s`, obstacles are sensed when their closest point is this near the
    /// handle point, units. Default 8.
    pub sensing_range: f64,
    /// Turn the obstacle force halfway towards the leader (eq. 17-21). Default on.
    pub rotation: bool,
    /// An extension beyond the paper (docs/model.md): each vehicle is also
    /// pushed away from the bodies of the other vehicles within
    /// `vehicle_range`, by the obstacle law with gain `k_vv`. Default off,
    /// which leaves every result exactly as without it.
    pub vehicle_repulsion: bool,
    /// `k_VV`, the other vehicles' repulsion, units²/s². Default 5.
    pub k_vv: f64,
    /// `R_v`, another vehicle's body pushes when its nearest point is this
    /// near the handle point, units. Default 3.
    pub vehicle_range: f64,
    /// Turn the other vehicles' push halfway towards the leader together
    /// with the obstacle force (with `rotation` on); otherwise it is added
    /// as it is. Default off: turned, it keeps bodies apart far less well
    /// (measured on the triangle from random starts, seeds 1-20: 11
    /// contacts turned, 0 after the start not turned, k_VV 5, R_v 3).
    pub vehicle_rotation: bool,
}

impl Default for Gains {
    fn default() -> Self {
        Self {
            k_vl: 0.01,
            k_iv: 0.005,
            k_ob: 1.0,
            k_f: 0.2,
            clip: 1.0,
            sensing_range: 8.0,
            rotation: true,
            vehicle_repulsion: false,
            k_vv: 5.0,
            vehicle_range: 3.0,
            vehicle_rotation: false,
        }
    }
}

impl Gains {
    /// Checks every gain.
    ///
    /// # Errors
    ///
    /// [`ParameterError`] naming the first gain out of range.
    pub fn validate(&self) -> Result<(), ParameterError> {
        check_non_negative("gains.k_vl", self.k_vl)?;
        check_non_negative("gains.k_iv", self.k_iv)?;
        check_non_negative("gains.k_ob", self.k_ob)?;
        check_non_negative("gains.k_f", self.k_f)?;
        check_positive("gains.clip", self.clip)?;
        check_positive("gains.sensing_range", self.sensing_range)?;
        check_non_negative("gains.k_vv", self.k_vv)?;
        check_positive("gains.vehicle_range", self.vehicle_range)?;
        if self.vehicle_range > MAX_VEHICLE_RANGE {
            return Err(ParameterError::new(
                "gains.vehicle_range",
                format!("must be at most {MAX_VEHICLE_RANGE} (the push is local), got {}", self.vehicle_range),
            ));
        }
        Ok(())
    }
}

/// A change to some of the gains, as a command carries it: `None` keeps
/// the current value.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct GainsChange {
    /// The new `k_VL`, if it changes.
    pub k_vl: Option<f64>,
    /// The new `k_IV`, if it changes.
    pub k_iv: Option<f64>,
    /// The new `k_OB`, if it changes.
    pub k_ob: Option<f64>,
    /// The new `k_f`, if it changes.
    pub k_f: Option<f64>,
    /// The new clip of the control, if it changes.
    pub clip: Option<f64>,
    /// The new sensing range, if it changes.
    pub sensing_range: Option<f64>,
    /// Whether the obstacle force is turned towards the leader, if it changes.
    pub rotation: Option<bool>,
    /// Whether vehicles push each other apart, if it changes.
    pub vehicle_repulsion: Option<bool>,
    /// The new `k_VV`, if it changes.
    pub k_vv: Option<f64>,
    /// The new range of the push, if it changes.
    pub vehicle_range: Option<f64>,
    /// Whether the push is turned with the obstacle force, if it changes.
    pub vehicle_rotation: Option<bool>,
}

impl GainsChange {
    /// `g` with this change made (not validated; see [`Gains::validate`]).
    pub fn apply(&self, g: Gains) -> Gains {
        Gains {
            k_vl: self.k_vl.unwrap_or(g.k_vl),
            k_iv: self.k_iv.unwrap_or(g.k_iv),
            k_ob: self.k_ob.unwrap_or(g.k_ob),
            k_f: self.k_f.unwrap_or(g.k_f),
            clip: self.clip.unwrap_or(g.clip),
            sensing_range: self.sensing_range.unwrap_or(g.sensing_range),
            rotation: self.rotation.unwrap_or(g.rotation),
            vehicle_repulsion: self.vehicle_repulsion.unwrap_or(g.vehicle_repulsion),
            k_vv: self.k_vv.unwrap_or(g.k_vv),
            vehicle_range: self.vehicle_range.unwrap_or(g.vehicle_range),
            vehicle_rotation: self.vehicle_rotation.unwrap_or(g.vehicle_rotation),
        }
    }
}

/// The physical vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleParameters {
    /// `L`, distance of the handle point ahead of the axle centre, units. Default 0.5.
    pub handle_distance: f64,
    /// `m`, mass; scales the reported force `F = m a`. Default 1.
    pub mass: f64,
    /// `J`, inertia; scales the reported torque `τ = J α`. Default 1.
    pub inertia: f64,
    /// Radius of the body disc around the axle centre, for contacts, units. Default 0.5.
    pub body_radius: f64,
}

impl Default for VehicleParameters {
    fn default() -> Self {
        Self { handle_distance: 0.5, mass: 1.0, inertia: 1.0, body_radius: 0.5 }
    }
}

impl VehicleParameters {
    /// Checks the vehicles' parameters.
    ///
    /// # Errors
    ///
    /// [`ParameterError`] naming the first one out of range.
    pub fn validate(&self) -> Result<(), ParameterError> {
        check_positive("vehicle.handle_distance", self.handle_distance)?;
        if self.handle_distance < 1e-6 {
            return Err(ParameterError::new("vehicle.handle_distance", "must be at least 1e-6"));
        }
        check_positive("vehicle.mass", self.mass)?;
        check_positive("vehicle.inertia", self.inertia)?;
        check_non_negative("vehicle.body_radius", self.body_radius)?;
        Ok(())
    }
}

/// Bounds on the virtual leader's motion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LeaderParameters {
    /// Largest leader speed, units/s. Default 1.
    pub max_speed: f64,
    /// Largest leader acceleration, units/s². Default 0.5.
    pub max_accel: f64,
    /// Teleop dead-man timeout: a velocity command older than this (sim
    /// seconds) is dropped and the leader brakes to a stop. Default 0.5.
    pub teleop_timeout: f64,
    /// Largest turn rate of the leader's heading in twist mode, rad/s. Default 1.
    pub max_turn_rate: f64,
}

impl Default for LeaderParameters {
    fn default() -> Self {
        Self { max_speed: 1.0, max_accel: 0.5, teleop_timeout: 0.5, max_turn_rate: 1.0 }
    }
}

impl LeaderParameters {
    /// Checks the leader's bounds.
    ///
    /// # Errors
    ///
    /// [`ParameterError`] naming the first one out of range.
    pub fn validate(&self) -> Result<(), ParameterError> {
        check_positive("leader_limits.max_speed", self.max_speed)?;
        check_positive("leader_limits.max_accel", self.max_accel)?;
        check_positive("leader_limits.teleop_timeout", self.teleop_timeout)?;
        check_positive("leader_limits.max_turn_rate", self.max_turn_rate)?;
        Ok(())
    }
}

/// A change to some of the leader's bounds: `None` keeps the current value.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LeaderParametersChange {
    /// The new largest speed, if it changes.
    pub max_speed: Option<f64>,
    /// The new largest acceleration, if it changes.
    pub max_accel: Option<f64>,
    /// The new dead-man timeout, if it changes.
    pub teleop_timeout: Option<f64>,
    /// The new largest turn rate, if it changes.
    pub max_turn_rate: Option<f64>,
}

impl LeaderParametersChange {
    /// `l` with this change made (not validated).
    pub fn apply(&self, l: LeaderParameters) -> LeaderParameters {
        LeaderParameters {
            max_speed: self.max_speed.unwrap_or(l.max_speed),
            max_accel: self.max_accel.unwrap_or(l.max_accel),
            teleop_timeout: self.teleop_timeout.unwrap_or(l.teleop_timeout),
            max_turn_rate: self.max_turn_rate.unwrap_or(l.max_turn_rate),
        }
    }
}

/// Everything a world needs besides its vehicles, formation and obstacles.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimParameters {
    /// Integration step, seconds. Default 0.1.
    pub dt: f64,
    /// The gains of the potentials.
    pub gains: Gains,
    /// The vehicles' geometry and inertia.
    pub vehicle: VehicleParameters,
    /// The bounds on the leader's motion.
    pub leader: LeaderParameters,
    /// A vehicle whose speed exceeds this is flagged as runaway and held,
    /// units/s. Default 1,000.
    pub runaway_speed: f64,
    /// A vehicle farther than this from the origin is flagged as runaway and
    /// held, units. Default 1e8.
    pub runaway_distance: f64,
    /// Beyond the paper: links that lose and delay. `None`: perfect links.
    pub comm: Option<CommParameters>,
    /// Beyond the paper: sensors that err. `None`: exact sensing.
    pub sensing: Option<SensingParameters>,
    /// Beyond the paper: wheels that saturate and lag. `None`: the unicycle
    /// does what the dynamics ask.
    pub actuation: Option<ActuationParameters>,
    /// The seed of every random draw of the models above. Default 1.
    pub seed: u64,
}

impl Default for SimParameters {
    fn default() -> Self {
        Self {
            dt: 0.1,
            gains: Gains::default(),
            vehicle: VehicleParameters::default(),
            leader: LeaderParameters::default(),
            runaway_speed: 1_000.0,
            runaway_distance: 1.0e8,
            comm: None,
            sensing: None,
            actuation: None,
            seed: 1,
        }
    }
}

impl SimParameters {
    /// Checks every parameter.
    ///
    /// # Errors
    ///
    /// [`ParameterError`] naming the first one out of range.
    pub fn validate(&self) -> Result<(), ParameterError> {
        check_positive("dt", self.dt)?;
        if self.dt > 10.0 {
            return Err(ParameterError::new("dt", format!("must be at most 10 s, got {}", self.dt)));
        }
        self.gains.validate()?;
        self.vehicle.validate()?;
        self.leader.validate()?;
        check_positive("runaway_speed", self.runaway_speed)?;
        check_positive("runaway_distance", self.runaway_distance)?;
        if let Some(c) = &self.comm {
            c.validate()?;
        }
        if let Some(s) = &self.sensing {
            s.validate()?;
        }
        if let Some(a) = &self.actuation {
            a.validate()?;
        }
        Ok(())
    }
}

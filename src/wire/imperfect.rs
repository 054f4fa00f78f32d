//! The models beyond the paper on the wire (docs/model.md): links, sensors,
//! wheels, and failures, each off unless given. In a spec each is a whole
//! model; in a `PATCH` each replaces the model it names, and `null` turns
//! it off.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use formation_core::imperfect::MAX_DELAY_STEPS;
use formation_core::{
    ActuationParameters, CommParameters, Failure, LossModel, ParameterError, ScheduledFailure, SensingParameters,
};

/// How a link loses messages.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(tag = "model", rename_all = "snake_case", deny_unknown_fields)]
pub enum LossWire {
    /// Each message lost with probability `p` (0 to 1), alone.
    Bernoulli {
        #[schemars(range(min = 0.0, max = 1.0))]
        p: f64,
    },
    /// Bursts: each link is good or bad, and turns bad with `p_gb` and good
    /// with `p_bg` at each message; it loses with `loss_good` or
    /// `loss_bad`. All from 0 to 1.
    GilbertElliott {
        #[schemars(range(min = 0.0, max = 1.0))]
        p_gb: f64,
        #[schemars(range(min = 0.0, max = 1.0))]
        p_bg: f64,
        #[schemars(range(min = 0.0, max = 1.0))]
        loss_good: f64,
        #[schemars(range(min = 0.0, max = 1.0))]
        loss_bad: f64,
    },
}

/// A delay in whole steps: a number, or `{min, max}` drawn per message
/// uniformly. From 0 to 100.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(untagged)]
pub enum DelayWire {
    Fixed(#[schemars(range(min = 0, max = 100), extend("multipleOf" = 1))] f64),
    Range {
        #[schemars(range(min = 0, max = 100), extend("multipleOf" = 1))]
        min: f64,
        #[schemars(range(min = 0, max = 100), extend("multipleOf" = 1))]
        max: f64,
    },
}

/// Links between the vehicles, and from the leader: what each vehicle
/// knows of its neighbours and of the leader arrives over them.
#[serde_with::skip_serializing_none]
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CommWire {
    /// How messages are lost. Default: none is.
    #[serde(default)]
    pub loss: Option<LossWire>,
    /// Each message's delay, steps. Default 0.
    #[serde(default)]
    pub delay_steps: Option<DelayWire>,
    /// How often each vehicle and the leader broadcast, Hz. Default: every
    /// step (a rate at or above the step rate is every step).
    #[serde(default)]
    #[schemars(extend("exclusiveMinimum" = 0))]
    pub broadcast_hz: Option<f64>,
    /// Beyond this distance between two handle points their link is down,
    /// units. Default: no limit. The leader's links have none.
    #[serde(default)]
    #[schemars(extend("exclusiveMinimum" = 0))]
    pub range: Option<f64>,
}

/// Sensors that err.
#[serde_with::skip_serializing_none]
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SensingWire {
    /// Gaussian noise on each sensed obstacle point, σ in units (0 to
    /// 1,000). Default 0.
    #[serde(default)]
    #[schemars(range(min = 0, max = 1000))]
    pub obstacle_sigma: Option<f64>,
    /// Gaussian noise on each received neighbour position, σ in units (0
    /// to 1,000). Default 0.
    #[serde(default)]
    #[schemars(range(min = 0, max = 1000))]
    pub neighbour_sigma: Option<f64>,
    /// The probability of missing an obstacle in range for a step (0 to
    /// 1). Default 0.
    #[serde(default)]
    #[schemars(range(min = 0, max = 1))]
    pub miss: Option<f64>,
}

/// A differential drive: its wheels saturate and lag.
#[serde_with::skip_serializing_none]
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ActuationWire {
    /// The distance between the wheels, units. Default 0.5.
    #[serde(default)]
    #[schemars(extend("exclusiveMinimum" = 0))]
    pub wheel_base: Option<f64>,
    /// The fastest a wheel's rim moves, units/s (more than 0). Default: no
    /// limit.
    #[serde(default)]
    #[schemars(extend("exclusiveMinimum" = 0))]
    pub max_wheel_speed: Option<f64>,
    /// The wheels' time constant, s (0 or more). Default 0: they follow at once.
    #[serde(default)]
    #[schemars(range(min = 0))]
    pub lag: Option<f64>,
}

/// What can go wrong with a vehicle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum FailureWire {
    /// It stops where it is; it still broadcasts.
    Stop,
    /// Its controller stops: it keeps its speed and turn rate.
    Drift,
    /// Its radio stops: it sends and receives nothing.
    Silent,
}

/// A failure in a spec: `vehicle` fails at sim time `at` (s) and, with
/// `until`, recovers then.
#[serde_with::skip_serializing_none]
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FaultWire {
    pub vehicle: usize,
    pub kind: FailureWire,
    pub at: f64,
    #[serde(default)]
    pub until: Option<f64>,
}

/// `POST /v1/sessions/{id}/vehicles/{index}/failure`: the vehicle fails
/// from the next step on; `null` recovers it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FailureRequest {
    pub failure: Option<FailureWire>,
}

impl From<FailureWire> for Failure {
    fn from(f: FailureWire) -> Self {
        match f {
            FailureWire::Stop => Failure::Stop,
            FailureWire::Drift => Failure::Drift,
            FailureWire::Silent => Failure::Silent,
        }
    }
}

impl From<Failure> for FailureWire {
    fn from(f: Failure) -> Self {
        match f {
            Failure::Stop => FailureWire::Stop,
            Failure::Drift => FailureWire::Drift,
            Failure::Silent => FailureWire::Silent,
        }
    }
}

/// A whole number of steps, from 0 to the most a message may wait.
fn steps(field: &str, v: f64) -> Result<u32, ParameterError> {
    if !(v.fract() == 0.0 && (0.0..=f64::from(MAX_DELAY_STEPS)).contains(&v)) {
        return Err(ParameterError::new(
            field,
            format!("a delay is a whole number of steps from 0 to {MAX_DELAY_STEPS}, got {v}"),
        ));
    }
    Ok(v as u32)
}

impl CommWire {
    /// The core's model (checked by the core when it takes it).
    pub fn to_core(&self) -> Result<CommParameters, ParameterError> {
        let (delay_min, delay_max) = match self.delay_steps {
            None => (0, 0),
            Some(DelayWire::Fixed(d)) => {
                let d = steps("comm.delay_steps", d)?;
                (d, d)
            }
            Some(DelayWire::Range { min, max }) => {
                (steps("comm.delay_steps.min", min)?, steps("comm.delay_steps.max", max)?)
            }
        };
        let loss = self.loss.map(|l| match l {
            LossWire::Bernoulli { p } => LossModel::Bernoulli { p },
            LossWire::GilbertElliott { p_gb, p_bg, loss_good, loss_bad } => {
                LossModel::GilbertElliott { p_gb, p_bg, loss_good, loss_bad }
            }
        });
        let c = CommParameters { loss, delay_min, delay_max, broadcast_hz: self.broadcast_hz, range: self.range };
        c.validate()?;
        Ok(c)
    }

    pub fn from_core(c: &CommParameters) -> Self {
        CommWire {
            loss: c.loss.map(|l| match l {
                LossModel::Bernoulli { p } => LossWire::Bernoulli { p },
                LossModel::GilbertElliott { p_gb, p_bg, loss_good, loss_bad } => {
                    LossWire::GilbertElliott { p_gb, p_bg, loss_good, loss_bad }
                }
            }),
            delay_steps: Some(if c.delay_min == c.delay_max {
                DelayWire::Fixed(f64::from(c.delay_min))
            } else {
                DelayWire::Range { min: f64::from(c.delay_min), max: f64::from(c.delay_max) }
            }),
            broadcast_hz: c.broadcast_hz,
            range: c.range,
        }
    }
}

impl SensingWire {
    pub fn to_core(&self) -> Result<SensingParameters, ParameterError> {
        let s = SensingParameters {
            obstacle_sigma: self.obstacle_sigma.unwrap_or(0.0),
            neighbour_sigma: self.neighbour_sigma.unwrap_or(0.0),
            miss: self.miss.unwrap_or(0.0),
        };
        s.validate()?;
        Ok(s)
    }

    pub fn from_core(s: &SensingParameters) -> Self {
        SensingWire {
            obstacle_sigma: Some(s.obstacle_sigma),
            neighbour_sigma: Some(s.neighbour_sigma),
            miss: Some(s.miss),
        }
    }
}

impl ActuationWire {
    pub fn to_core(&self) -> Result<ActuationParameters, ParameterError> {
        let d = ActuationParameters::default();
        let a = ActuationParameters {
            wheel_base: self.wheel_base.unwrap_or(d.wheel_base),
            max_wheel_speed: self.max_wheel_speed,
            lag: self.lag.unwrap_or(d.lag),
        };
        a.validate()?;
        Ok(a)
    }

    pub fn from_core(a: &ActuationParameters) -> Self {
        ActuationWire { wheel_base: Some(a.wheel_base), max_wheel_speed: a.max_wheel_speed, lag: Some(a.lag) }
    }
}

impl FaultWire {
    pub fn to_core(&self) -> ScheduledFailure {
        ScheduledFailure { vehicle: self.vehicle, failure: self.kind.into(), at: self.at, until: self.until }
    }

    pub fn from_core(f: &ScheduledFailure) -> Self {
        FaultWire { vehicle: f.vehicle, kind: f.failure.into(), at: f.at, until: f.until }
    }
}

/// The models beyond the paper a session has now; each null while off.
#[derive(Debug, Clone, Default, PartialEq, Serialize, JsonSchema)]
pub struct ModelsWire {
    pub comm: Option<CommWire>,
    pub sensing: Option<SensingWire>,
    pub actuation: Option<ActuationWire>,
    /// The vehicles failing now, by index.
    pub failing: Vec<FailingWire>,
}

/// A vehicle failing now.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, JsonSchema)]
pub struct FailingWire {
    pub vehicle: usize,
    pub failure: FailureWire,
}

impl ModelsWire {
    pub fn of(world: &formation_core::World) -> Self {
        let p = world.params();
        ModelsWire {
            comm: p.comm.as_ref().map(CommWire::from_core),
            sensing: p.sensing.as_ref().map(SensingWire::from_core),
            actuation: p.actuation.as_ref().map(ActuationWire::from_core),
            failing: world
                .failures()
                .iter()
                .enumerate()
                .filter_map(|(vehicle, f)| f.map(|f| FailingWire { vehicle, failure: f.into() }))
                .collect(),
        }
    }
}

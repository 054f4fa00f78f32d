//! Beyond the paper: the ways real vehicles fall short of its assumptions,
//! each off by default. Links that lose and delay what vehicles tell each
//! other ([`CommParameters`]), sensors that err ([`SensingParameters`]),
//! wheels that saturate and lag ([`ActuationParameters`]), and vehicles
//! that fail ([`Failure`]). docs/model.md states the model and every
//! choice in it.
//!
//! Every random draw is a pure function of the world's seed, what it is
//! for (a link, a vehicle, an obstacle) and the tick: no generator state
//! is carried from draw to draw, so results depend on neither threads nor
//! shares, and a world rebuilt from its spec draws the same bits.

pub(crate) mod draws;
pub(crate) mod links;
pub(crate) mod wheels;
mod ziggurat;

pub use links::LinkState;
pub use wheels::{actuate, wheel_speeds};

use crate::params::{check_finite, check_non_negative, check_positive, ParameterError};

/// The most steps a message may be delayed.
pub const MAX_DELAY_STEPS: u32 = 100;
/// The largest noise a sensor may be given, units (σ).
pub const MAX_SIGMA: f64 = 1.0e3;

/// How a link loses messages.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LossModel {
    /// Each message is lost with probability `p`, alone.
    Bernoulli {
        /// The probability of a loss, in `[0, 1]`.
        p: f64,
    },
    /// A link is good or bad, and changes between the two at each message
    /// (good to bad with `p_gb`, bad to good with `p_bg`); a message is
    /// lost with `loss_good` or `loss_bad`: losses come in bursts.
    GilbertElliott {
        /// Good to bad, per message.
        p_gb: f64,
        /// Bad to good, per message.
        p_bg: f64,
        /// The probability of a loss while good.
        loss_good: f64,
        /// The probability of a loss while bad.
        loss_bad: f64,
    },
}

impl LossModel {
    fn validate(&self) -> Result<(), ParameterError> {
        match *self {
            LossModel::Bernoulli { p } => check_probability("comm.loss.p", p),
            LossModel::GilbertElliott { p_gb, p_bg, loss_good, loss_bad } => {
                check_probability("comm.loss.p_gb", p_gb)?;
                check_probability("comm.loss.p_bg", p_bg)?;
                check_probability("comm.loss.loss_good", loss_good)?;
                check_probability("comm.loss.loss_bad", loss_bad)
            }
        }
    }

    /// The share of messages lost in the long run.
    pub fn mean_loss(&self) -> f64 {
        match *self {
            LossModel::Bernoulli { p } => p,
            LossModel::GilbertElliott { p_gb, p_bg, loss_good, loss_bad } => {
                if p_gb + p_bg == 0.0 {
                    return loss_good;
                }
                let bad = p_gb / (p_gb + p_bg);
                (1.0 - bad) * loss_good + bad * loss_bad
            }
        }
    }
}

/// What each vehicle knows of its neighbours and of the virtual leader
/// comes over links: broadcast, lost, delayed, and held until the next
/// one arrives.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CommParameters {
    /// How messages are lost; `None`: none is.
    pub loss: Option<LossModel>,
    /// Each message is delayed by a whole number of steps drawn uniformly
    /// from `delay_min..=delay_max` (equal for a fixed delay).
    pub delay_min: u32,
    /// The longest delay, steps; at most [`MAX_DELAY_STEPS`].
    pub delay_max: u32,
    /// How often each vehicle and the leader broadcast, Hz; `None`, or a
    /// rate at or above the step rate: at every step.
    pub broadcast_hz: Option<f64>,
    /// Beyond this distance between two handle points their link is down;
    /// `None`: no limit. The leader's link has no range (it is virtual).
    pub range: Option<f64>,
}

impl CommParameters {
    /// Checks the links' parameters.
    ///
    /// # Errors
    ///
    /// [`ParameterError`] naming the first one out of range.
    pub fn validate(&self) -> Result<(), ParameterError> {
        if let Some(l) = &self.loss {
            l.validate()?;
        }
        if self.delay_max > MAX_DELAY_STEPS {
            return Err(ParameterError::new(
                "comm.delay_steps",
                format!("at most {MAX_DELAY_STEPS} steps, got {}", self.delay_max),
            ));
        }
        if self.delay_min > self.delay_max {
            return Err(ParameterError::new(
                "comm.delay_steps.min",
                format!("must be at most max ({}), got {}", self.delay_max, self.delay_min),
            ));
        }
        if let Some(hz) = self.broadcast_hz {
            check_positive("comm.broadcast_hz", hz)?;
        }
        if let Some(r) = self.range {
            check_positive("comm.range", r)?;
        }
        Ok(())
    }
}

/// Sensors that err.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SensingParameters {
    /// Gaussian noise on each sensed obstacle point, σ in units, drawn
    /// for each vehicle, obstacle and step.
    pub obstacle_sigma: f64,
    /// Gaussian noise on each received neighbour position, σ in units,
    /// drawn for each message.
    pub neighbour_sigma: f64,
    /// The probability that a vehicle misses an obstacle in range for a
    /// step, in `[0, 1]`.
    pub miss: f64,
}

impl SensingParameters {
    /// Checks the sensors' parameters.
    ///
    /// # Errors
    ///
    /// [`ParameterError`] naming the first one out of range.
    pub fn validate(&self) -> Result<(), ParameterError> {
        check_sigma("sensing.obstacle_sigma", self.obstacle_sigma)?;
        check_sigma("sensing.neighbour_sigma", self.neighbour_sigma)?;
        check_probability("sensing.miss", self.miss)
    }
}

/// A differential drive: two wheels `wheel_base` apart, each at most
/// `max_wheel_speed` fast, following their command with a first-order lag.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActuationParameters {
    /// The distance between the wheels, units.
    pub wheel_base: f64,
    /// The fastest a wheel turns, as the ground speed of its rim, units/s;
    /// `None`: no limit.
    pub max_wheel_speed: Option<f64>,
    /// The wheels' time constant, s; 0: they follow at once.
    pub lag: f64,
}

impl Default for ActuationParameters {
    fn default() -> Self {
        ActuationParameters { wheel_base: 0.5, max_wheel_speed: None, lag: 0.0 }
    }
}

impl ActuationParameters {
    /// Checks the drive's parameters.
    ///
    /// # Errors
    ///
    /// [`ParameterError`] naming the first one out of range.
    pub fn validate(&self) -> Result<(), ParameterError> {
        check_positive("actuation.wheel_base", self.wheel_base)?;
        if let Some(m) = self.max_wheel_speed {
            check_positive("actuation.max_wheel_speed", m)?;
        }
        check_non_negative("actuation.lag", self.lag)
    }
}

/// What can go wrong with a vehicle, by command or on a schedule.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Failure {
    /// It stops where it is and stays there; it still broadcasts.
    Stop,
    /// Its controller stops: it keeps the speed and turn rate it had.
    Drift,
    /// Its radio stops: it sends and receives nothing, and acts on what it
    /// last received.
    Silent,
}

impl Failure {
    /// The failure as the wire spells it.
    pub fn name(self) -> &'static str {
        match self {
            Failure::Stop => "stop",
            Failure::Drift => "drift",
            Failure::Silent => "silent",
        }
    }

    /// Every failure, in the order of their names.
    pub const ALL: [Failure; 3] = [Failure::Stop, Failure::Drift, Failure::Silent];
}

/// A failure in a world's spec: `vehicle` fails at sim time `at` and, with
/// `until`, recovers then.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScheduledFailure {
    /// The vehicle's index.
    pub vehicle: usize,
    /// What happens to it.
    pub failure: Failure,
    /// When, sim seconds.
    pub at: f64,
    /// When it recovers, sim seconds; `None`: never.
    pub until: Option<f64>,
}

fn check_probability(field: &str, p: f64) -> Result<(), ParameterError> {
    if !(0.0..=1.0).contains(&p) {
        return Err(ParameterError::new(field, format!("a probability must be from 0 to 1, got {p}")));
    }
    Ok(())
}

fn check_sigma(field: &str, s: f64) -> Result<(), ParameterError> {
    check_finite(field, s)?;
    if !(0.0..=MAX_SIGMA).contains(&s) {
        return Err(ParameterError::new(field, format!("must be from 0 to {MAX_SIGMA}, got {s}")));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::{at_most, widest, Width};
    use crate::presets::scattered_circle;
    use crate::{LeaderMode, Vec2, World};

    /// Every model on, with failures, stepped with the lanes as wide as
    /// this CPU goes and capped at each narrower width: the same bits on
    /// each, as on a machine that has only that width.
    #[test]
    fn every_width_of_the_lanes_gives_the_same_bits() {
        let mut spec = scattered_circle(37, 6, 3);
        spec.leader_mode = LeaderMode::Velocity { velocity: Vec2::new(0.7, 0.1) };
        spec.params.comm = Some(CommParameters {
            loss: Some(LossModel::GilbertElliott { p_gb: 0.05, p_bg: 0.3, loss_good: 0.05, loss_bad: 0.7 }),
            delay_min: 0,
            delay_max: 5,
            broadcast_hz: None,
            range: Some(12.0),
        });
        spec.params.sensing = Some(SensingParameters { obstacle_sigma: 0.05, neighbour_sigma: 0.05, miss: 0.1 });
        spec.params.actuation = Some(ActuationParameters { wheel_base: 0.5, max_wheel_speed: Some(0.8), lag: 0.2 });
        let run = |width: Width| {
            at_most(width, || {
                let mut world = World::new(spec.clone()).unwrap();
                let mut bits = Vec::new();
                for t in 0..600 {
                    if t == 100 {
                        world.set_failure(2, Some(Failure::Drift)).unwrap();
                        world.set_failure(5, Some(Failure::Silent)).unwrap();
                    }
                    world.step();
                    let states = world.vehicles().iter().flat_map(|v| [v.x, v.y, v.theta, v.speed, v.omega]);
                    bits.extend(states.map(f64::to_bits));
                }
                let totals = world.link_totals().unwrap();
                (bits, totals.sent, totals.delivered, totals.mean_age.to_bits())
            })
        };
        let widest = widest();
        let want = run(widest);
        let mut compared = 0;
        for width in [Width::Plain, Width::Avx2, Width::Avx512].into_iter().filter(|w| *w < widest) {
            assert!(run(width) == want, "{width:?} gave other bits than {widest:?}");
            compared += 1;
        }
        // Every x86-64 CPU has a narrower width than its widest but the oldest.
        assert!(compared > 0 || widest == Width::Plain, "nothing to compare {widest:?} with");
    }
}

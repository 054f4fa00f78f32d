//! The models beyond the paper (links, sensors, wheels) as Foxglove
//! parameters, one flat value each so that the Parameters panel can edit
//! it: `/comm/on`, `/comm/loss/model`, `/comm/loss/p`, …
//!
//! A PATCH body replaces a model whole; a set of some of its parameters
//! changes those fields of the model the session has now and sends the
//! whole model, so the others stay as they were. Setting a field of a model
//! that is off turns it on; `/<model>/on` false turns it off (whatever else
//! the set gives it). `0` stands for a setting left out where one may be
//! (`/comm/broadcast_hz`: every step; `/comm/range` and
//! `/actuation/max_wheel_speed`: no limit). When one end of the delay's
//! range is set past the other, the other follows it.

use std::collections::HashMap;

use serde_json::{json, Value};

use super::params::Refused;
use super::protocol::Parameter;
use crate::wire::{ActuationWire, CommWire, DelayWire, LossWire, ModelsWire, SensingWire, SessionPatch};

/// The models' parameters, in the order the Parameters panel lists them.
pub const NAMES: [&str; 19] = [
    "/comm/on",
    "/comm/loss/model",
    "/comm/loss/p",
    "/comm/loss/p_gb",
    "/comm/loss/p_bg",
    "/comm/loss/loss_good",
    "/comm/loss/loss_bad",
    "/comm/delay_steps/min",
    "/comm/delay_steps/max",
    "/comm/broadcast_hz",
    "/comm/range",
    "/sensing/on",
    "/sensing/obstacle_sigma",
    "/sensing/neighbour_sigma",
    "/sensing/miss",
    "/actuation/on",
    "/actuation/wheel_base",
    "/actuation/max_wheel_speed",
    "/actuation/lag",
];

/// The names `/comm/loss/model` takes.
const LOSS_MODELS: [&str; 3] = ["none", "bernoulli", "gilbert_elliott"];

fn parameter(name: &str, value: Value) -> Parameter {
    Parameter { name: name.to_string(), value: Some(value) }
}

/// The link model's parameters, as they are when it is `comm` (off: `None`).
pub fn comm_values(comm: Option<&CommWire>) -> Vec<Parameter> {
    let c = comm.copied().unwrap_or_default();
    let (model, p, [p_gb, p_bg, good, bad]) = match c.loss {
        None => ("none", 0.0, [0.0; 4]),
        Some(LossWire::Bernoulli { p }) => ("bernoulli", p, [0.0; 4]),
        Some(LossWire::GilbertElliott { p_gb, p_bg, loss_good, loss_bad }) => {
            ("gilbert_elliott", 0.0, [p_gb, p_bg, loss_good, loss_bad])
        }
    };
    let (min, max) = delays(c.delay_steps);
    let values = [
        json!(comm.is_some()),
        json!(model),
        json!(p),
        json!(p_gb),
        json!(p_bg),
        json!(good),
        json!(bad),
        json!(min),
        json!(max),
        json!(c.broadcast_hz.unwrap_or(0.0)),
        json!(c.range.unwrap_or(0.0)),
    ];
    NAMES[..11].iter().zip(values).map(|(n, v)| parameter(n, v)).collect()
}

/// The sensor model's parameters.
pub fn sensing_values(sensing: Option<&SensingWire>) -> Vec<Parameter> {
    let s = sensing.copied().unwrap_or_default();
    let values = [
        json!(sensing.is_some()),
        json!(s.obstacle_sigma.unwrap_or(0.0)),
        json!(s.neighbour_sigma.unwrap_or(0.0)),
        json!(s.miss.unwrap_or(0.0)),
    ];
    NAMES[11..15].iter().zip(values).map(|(n, v)| parameter(n, v)).collect()
}

/// The wheels' parameters.
pub fn actuation_values(actuation: Option<&ActuationWire>) -> Vec<Parameter> {
    let default = ActuationWire::from_core(&Default::default());
    let a = actuation.copied().unwrap_or(default);
    let values = [
        json!(actuation.is_some()),
        json!(a.wheel_base.or(default.wheel_base)),
        json!(a.max_wheel_speed.unwrap_or(0.0)),
        json!(a.lag.or(default.lag)),
    ];
    NAMES[15..].iter().zip(values).map(|(n, v)| parameter(n, v)).collect()
}

/// Every model's parameters now.
pub fn values(m: &ModelsWire) -> Vec<Parameter> {
    let mut out = comm_values(m.comm.as_ref());
    out.extend(sensing_values(m.sensing.as_ref()));
    out.extend(actuation_values(m.actuation.as_ref()));
    out
}

/// The models' parameters a settings change changed.
pub fn of_patch(patch: &SessionPatch) -> Vec<Parameter> {
    let mut out = Vec::new();
    if let Some(c) = &patch.comm {
        out.extend(comm_values(c.as_ref()));
    }
    if let Some(s) = &patch.sensing {
        out.extend(sensing_values(s.as_ref()));
    }
    if let Some(a) = &patch.actuation {
        out.extend(actuation_values(a.as_ref()));
    }
    out
}

fn delays(d: Option<DelayWire>) -> (f64, f64) {
    match d {
        None => (0.0, 0.0),
        Some(DelayWire::Fixed(d)) => (d, d),
        Some(DelayWire::Range { min, max }) => (min, max),
    }
}

/// The values a set gives the models' parameters, by name.
struct Given<'a>(HashMap<&'a str, &'a Value>);

impl Given<'_> {
    fn any(&self, prefix: &str) -> bool {
        self.0.keys().any(|n| n.starts_with(prefix))
    }

    fn number(&self, name: &str) -> Result<Option<f64>, Refused> {
        self.0
            .get(name)
            .map(|v| v.as_f64().ok_or_else(|| refuse(name, format!("expected a number, got {v}"))))
            .transpose()
    }

    /// A number where `0` means "none".
    fn optional(&self, name: &str, now: Option<f64>) -> Result<Option<f64>, Refused> {
        Ok(match self.number(name)? {
            Some(0.0) => None,
            Some(v) => Some(v),
            None => now,
        })
    }

    /// Whether `/<model>/on` leaves the model on, given whether it is.
    fn on(&self, model: &str, now: bool) -> Result<bool, Refused> {
        let name = format!("/{model}/on");
        match self.0.get(name.as_str()) {
            None => Ok(now || self.any(&format!("/{model}/"))),
            Some(Value::Bool(b)) => Ok(*b),
            Some(v) => Err(refuse(&name, format!("expected true or false, got {v}"))),
        }
    }
}

fn refuse(name: &str, message: String) -> Refused {
    Refused { parameter: name.to_string(), message }
}

/// Puts the models `params` set, each whole, into `patch`; `now` are the
/// session's models before the set. `params` are all models' parameters.
pub fn apply(params: &[&Parameter], now: &ModelsWire, patch: &mut SessionPatch) -> Result<(), Refused> {
    let mut given = HashMap::new();
    for p in params {
        let Some(value) = &p.value else {
            return Err(refuse(&p.name, "a setting cannot be unset; give it a value (0 where it means none)".into()));
        };
        given.insert(p.name.as_str(), value);
    }
    let given = Given(given);
    if given.any("/comm/") {
        patch.comm = Some(if given.on("comm", now.comm.is_some())? { Some(comm(&given, now.comm)?) } else { None });
    }
    if given.any("/sensing/") {
        patch.sensing = Some(if given.on("sensing", now.sensing.is_some())? {
            let s = now.sensing.unwrap_or_default();
            Some(SensingWire {
                obstacle_sigma: given.number("/sensing/obstacle_sigma")?.or(s.obstacle_sigma),
                neighbour_sigma: given.number("/sensing/neighbour_sigma")?.or(s.neighbour_sigma),
                miss: given.number("/sensing/miss")?.or(s.miss),
            })
        } else {
            None
        });
    }
    if given.any("/actuation/") {
        patch.actuation = Some(if given.on("actuation", now.actuation.is_some())? {
            let a = now.actuation.unwrap_or_default();
            Some(ActuationWire {
                wheel_base: given.number("/actuation/wheel_base")?.or(a.wheel_base),
                max_wheel_speed: given.optional("/actuation/max_wheel_speed", a.max_wheel_speed)?,
                lag: given.number("/actuation/lag")?.or(a.lag),
            })
        } else {
            None
        });
    }
    Ok(())
}

/// The link model after a set.
fn comm(given: &Given, now: Option<CommWire>) -> Result<CommWire, Refused> {
    let c = now.unwrap_or_default();
    let bernoulli = given.number("/comm/loss/p")?;
    let ge = ["/comm/loss/p_gb", "/comm/loss/p_bg", "/comm/loss/loss_good", "/comm/loss/loss_bad"];
    let ge_given = ge.iter().any(|n| given.0.contains_key(n));
    let model = match given.0.get("/comm/loss/model") {
        Some(Value::String(m)) if LOSS_MODELS.contains(&m.as_str()) => m.as_str(),
        Some(v) => {
            return Err(refuse("/comm/loss/model", format!("expected one of {}, got {v}", LOSS_MODELS.join(", "))))
        }
        None if bernoulli.is_some() && ge_given => {
            return Err(refuse(
                "/comm/loss/model",
                "both bernoulli's p and gilbert_elliott's parameters were set: say which model".into(),
            ))
        }
        None if bernoulli.is_some() => "bernoulli",
        None if ge_given => "gilbert_elliott",
        None => match c.loss {
            None => "none",
            Some(LossWire::Bernoulli { .. }) => "bernoulli",
            Some(LossWire::GilbertElliott { .. }) => "gilbert_elliott",
        },
    };
    let loss = match model {
        "bernoulli" => {
            let p_now = if let Some(LossWire::Bernoulli { p }) = c.loss { p } else { 0.0 };
            Some(LossWire::Bernoulli { p: bernoulli.unwrap_or(p_now) })
        }
        "gilbert_elliott" => {
            let now = match c.loss {
                Some(LossWire::GilbertElliott { p_gb, p_bg, loss_good, loss_bad }) => [p_gb, p_bg, loss_good, loss_bad],
                _ => [0.0; 4],
            };
            let mut v = [0.0; 4];
            for (k, name) in ge.iter().enumerate() {
                v[k] = given.number(name)?.unwrap_or(now[k]);
            }
            Some(LossWire::GilbertElliott { p_gb: v[0], p_bg: v[1], loss_good: v[2], loss_bad: v[3] })
        }
        _ => None,
    };
    let (min_now, max_now) = delays(c.delay_steps);
    let (min, max) = match (given.number("/comm/delay_steps/min")?, given.number("/comm/delay_steps/max")?) {
        (Some(min), Some(max)) => (min, max),
        (Some(min), None) => (min, max_now.max(min)),
        (None, Some(max)) => (min_now.min(max), max),
        (None, None) => (min_now, max_now),
    };
    let delay_steps = Some(if min == max { DelayWire::Fixed(min) } else { DelayWire::Range { min, max } });
    Ok(CommWire {
        loss,
        delay_steps,
        broadcast_hz: given.optional("/comm/broadcast_hz", c.broadcast_hz)?,
        range: given.optional("/comm/range", c.range)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(name: &str, value: Value) -> Parameter {
        Parameter { name: name.into(), value: Some(value) }
    }

    fn set(params: &[Parameter], now: &ModelsWire) -> Result<SessionPatch, Refused> {
        let mut patch = SessionPatch::default();
        apply(&params.iter().collect::<Vec<_>>(), now, &mut patch)?;
        Ok(patch)
    }

    #[test]
    fn a_field_turns_its_model_on_and_keeps_the_rest() {
        let patch = set(&[p("/comm/loss/p", json!(0.3))], &ModelsWire::default()).unwrap();
        let comm = patch.comm.unwrap().unwrap();
        assert_eq!(comm.loss, Some(LossWire::Bernoulli { p: 0.3 }));
        assert_eq!(comm.delay_steps, Some(DelayWire::Fixed(0.0)));
        assert!(patch.sensing.is_none() && patch.actuation.is_none());
        // The delay set on a session with that loss keeps the loss.
        let now = ModelsWire { comm: Some(comm), ..Default::default() };
        let comm = set(&[p("/comm/delay_steps/min", json!(5))], &now).unwrap().comm.unwrap().unwrap();
        assert_eq!(comm.loss, Some(LossWire::Bernoulli { p: 0.3 }));
        assert_eq!(comm.delay_steps, Some(DelayWire::Fixed(5.0)), "max followed min");
        // And its values read back as the parameters.
        let values = comm_values(Some(&comm));
        assert_eq!(values[2].value, Some(json!(0.3)));
        assert_eq!(values[8].value, Some(json!(5.0)));
        // Off, whatever else is given.
        let patch = set(&[p("/comm/on", json!(false)), p("/comm/range", json!(3))], &now).unwrap();
        assert_eq!(patch.comm, Some(None));
    }

    #[test]
    fn zero_means_none_and_wheels_keep_their_defaults() {
        let patch = set(&[p("/actuation/max_wheel_speed", json!(1.5))], &ModelsWire::default()).unwrap();
        let a = patch.actuation.unwrap().unwrap();
        assert_eq!(a.max_wheel_speed, Some(1.5));
        let now = ModelsWire { actuation: Some(a), ..Default::default() };
        let a = set(&[p("/actuation/max_wheel_speed", json!(0))], &now).unwrap().actuation.unwrap().unwrap();
        assert_eq!(a.max_wheel_speed, None);
        let values = actuation_values(None);
        assert_eq!(values[0].value, Some(json!(false)));
        assert_eq!(values[1].value, Some(json!(0.5)), "the default wheel base");
    }

    #[test]
    fn refusals_name_the_parameter() {
        let none = ModelsWire::default();
        let e = set(&[p("/comm/loss/model", json!("pareto"))], &none).unwrap_err();
        assert_eq!(e.parameter, "/comm/loss/model");
        assert!(e.message.contains("bernoulli"), "{}", e.message);
        let e = set(&[p("/comm/loss/p", json!(0.1)), p("/comm/loss/p_gb", json!(0.1))], &none).unwrap_err();
        assert_eq!(e.parameter, "/comm/loss/model");
        let e = set(&[p("/sensing/miss", json!("often"))], &none).unwrap_err();
        assert_eq!(e.parameter, "/sensing/miss");
        let e = set(&[p("/actuation/on", json!(1))], &none).unwrap_err();
        assert_eq!(e.parameter, "/actuation/on");
    }
}

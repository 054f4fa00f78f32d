//! A session's settings as Foxglove parameters: each field of a PATCH body
//! (`SessionPatch`) but the name, as a path (`/gains/k_vl`, `/paused`), and
//! the models beyond the paper field by field ([`super::models`]).
//! Setting parameters builds that PATCH body and goes the same way, so it
//! is checked the same way and applies all or nothing.

use serde_json::{Map, Value};

use super::models;
use super::protocol::Parameter;
use crate::session::{Described, Pacing};
use crate::wire::{ModelsWire, SessionPatch};

/// The settings' parameters, in the order the Parameters panel lists
/// them (the models' follow).
pub const NAMES: [&str; 19] = [
    "/gains/k_vl",
    "/gains/k_iv",
    "/gains/k_ob",
    "/gains/k_f",
    "/gains/clip",
    "/gains/sensing_range",
    "/gains/rotation",
    "/gains/vehicle_repulsion",
    "/gains/k_vv",
    "/gains/vehicle_range",
    "/gains/vehicle_rotation",
    "/leader_limits/max_speed",
    "/leader_limits/max_accel",
    "/leader_limits/teleop_timeout",
    "/leader_limits/max_turn_rate",
    "/rate_hz",
    "/real_time_factor",
    "/paused",
    "/unthrottled",
];

/// The values now: the gains and limits as described, the pacing as the
/// hub last saw it.
pub fn current(d: &Described, pacing: Pacing) -> Vec<Parameter> {
    let patch = SessionPatch {
        name: None,
        rate_hz: Some(pacing.rate_hz),
        real_time_factor: Some(pacing.real_time_factor),
        unthrottled: Some(pacing.unthrottled),
        paused: Some(pacing.paused),
        gains: Some(d.gains),
        leader_limits: Some(d.leader_limits),
        comm: None,
        sensing: None,
        actuation: None,
    };
    let mut out = of_patch(&patch);
    out.sort_by_key(|p| NAMES.iter().position(|n| *n == p.name));
    out.extend(models::values(&d.models));
    out
}

/// The parameters a change changed.
pub fn of_patch(patch: &SessionPatch) -> Vec<Parameter> {
    fn walk(prefix: &str, v: &Value, out: &mut Vec<Parameter>) {
        match v {
            Value::Object(o) => o.iter().for_each(|(k, x)| walk(&format!("{prefix}/{k}"), x, out)),
            Value::Null => {}
            x => {
                if NAMES.contains(&prefix) {
                    out.push(Parameter { name: prefix.to_string(), value: Some(x.clone()) })
                }
            }
        }
    }
    let mut out = Vec::new();
    walk("", &serde_json::to_value(patch).expect("patches serialise"), &mut out);
    out.extend(models::of_patch(patch));
    out
}

/// Why a set was refused: the parameter and what is wrong with it.
#[derive(Debug, PartialEq)]
pub struct Refused {
    pub parameter: String,
    pub message: String,
}

/// The PATCH body that sets `params`, on a session whose models are `now`.
pub fn to_patch(params: &[Parameter], now: &ModelsWire) -> Result<SessionPatch, Refused> {
    let refuse = |p: &str, m: String| Refused { parameter: p.to_string(), message: m };
    if params.is_empty() {
        return Err(refuse("parameters", "no parameters given".into()));
    }
    let mut root = Map::new();
    let mut of_models = Vec::new();
    for p in params {
        if models::NAMES.contains(&p.name.as_str()) {
            of_models.push(p);
            continue;
        }
        if !NAMES.contains(&p.name.as_str()) {
            let all = [&NAMES[..], &models::NAMES[..]].concat();
            return Err(refuse(&p.name, format!("no such parameter; the parameters are {}", all.join(", "))));
        }
        let Some(value) = &p.value else {
            return Err(refuse(&p.name, "a setting cannot be unset; give it a value".into()));
        };
        let mut parts = p.name.trim_start_matches('/').split('/').peekable();
        let mut at = &mut root;
        while let Some(part) = parts.next() {
            if parts.peek().is_none() {
                at.insert(part.to_string(), value.clone());
            } else {
                at = at
                    .entry(part)
                    .or_insert_with(|| Value::Object(Map::new()))
                    .as_object_mut()
                    .expect("parameter groups are objects");
            }
        }
    }
    let mut patch: SessionPatch = serde_path_to_error::deserialize(Value::Object(root)).map_err(|e| {
        let name = format!("/{}", e.path().to_string().replace('.', "/"));
        refuse(&name, e.into_inner().to_string())
    })?;
    models::apply(&of_models, now, &mut patch)?;
    Ok(patch)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::{GainsPatch, LeaderLimitsPatch};

    fn p(name: &str, value: Value) -> Parameter {
        Parameter { name: name.into(), value: Some(value) }
    }

    #[test]
    fn every_setting_is_a_parameter_and_back() {
        let d = Described {
            gains: GainsPatch::full(&Default::default()),
            leader_limits: LeaderLimitsPatch::full(&Default::default()),
            obstacles: Vec::new(),
            leader: (&formation_core::VirtualLeader::new(Default::default(), Default::default()).state()).into(),
            places: Vec::new(),
            event_seq: 0,
            models: Default::default(),
        };
        let pacing = Pacing { rate_hz: 10.0, real_time_factor: 2.0, unthrottled: false, paused: true };
        let all = current(&d, pacing);
        let names: Vec<&str> = all.iter().map(|p| p.name.as_str()).collect();
        assert_eq!(names, [&NAMES[..], &models::NAMES[..]].concat());
        assert_eq!(all[0].value, Some(serde_json::json!(0.01)));
        assert_eq!(all[17].value, Some(Value::Bool(true)), "/paused");
        // Setting every setting's parameter to its value is a PATCH of
        // all of them; the models' leave them off.
        let patch = to_patch(&all[..NAMES.len()], &d.models).unwrap();
        assert_eq!((patch.comm, patch.sensing, patch.actuation), (None, None, None));
        let patch = to_patch(&all, &d.models).unwrap();
        assert_eq!((patch.comm, patch.sensing, patch.actuation), (Some(None), Some(None), Some(None)));
        assert_eq!(patch.gains, Some(d.gains));
        assert_eq!(patch.leader_limits, Some(d.leader_limits));
        assert_eq!(
            (patch.rate_hz, patch.real_time_factor, patch.paused, patch.unthrottled),
            (Some(10.0), Some(2.0), Some(true), Some(false))
        );
    }

    #[test]
    fn a_bad_set_names_the_parameter() {
        let none = ModelsWire::default();
        let e = to_patch(&[p("/gains/k_vl", serde_json::json!("fast"))], &none).unwrap_err();
        assert_eq!(e.parameter, "/gains/k_vl");
        assert!(e.message.contains("expected f64"), "{}", e.message);
        let e = to_patch(&[p("/gains/rotation", serde_json::json!(1))], &none).unwrap_err();
        assert_eq!(e.parameter, "/gains/rotation");
        let e = to_patch(&[p("/gains/k_zz", serde_json::json!(1))], &none).unwrap_err();
        assert_eq!(e.parameter, "/gains/k_zz");
        assert!(e.message.contains("/comm/loss/p"), "the models' parameters are listed: {}", e.message);
        let e = to_patch(&[Parameter { name: "/paused".into(), value: None }], &none).unwrap_err();
        assert_eq!(e.parameter, "/paused");
        assert!(to_patch(&[], &none).is_err());
        // A gain and a model in one set: both, or neither when one is bad.
        let patch =
            to_patch(&[p("/gains/k_vl", serde_json::json!(0.2)), p("/sensing/miss", serde_json::json!(0.1))], &none)
                .unwrap();
        assert_eq!(patch.gains.unwrap().k_vl, Some(0.2));
        assert_eq!(patch.sensing.unwrap().unwrap().miss, Some(0.1));
        let e =
            to_patch(&[p("/gains/k_vl", serde_json::json!(0.2)), p("/sensing/miss", serde_json::json!(true))], &none)
                .unwrap_err();
        assert_eq!(e.parameter, "/sensing/miss");
    }
}

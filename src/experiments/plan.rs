//! An experiment's request checked and laid out as runs: the grid of
//! varied settings times the seeds, each run a complete session spec.
//!
//! A setting is named by its path in the run's complete spec (the spec a
//! session reports, every part written out), so the paths a user sees in
//! `GET /v1/sessions/{id}` are the paths they vary. Run `k` is grid point
//! `k / seeds` (the last setting varying fastest) with seed `k % seeds`.
//! Nothing is kept per run: a run's spec is made when it comes, from its
//! seed's complete spec and its grid point's values.

use std::collections::BTreeMap;

use serde_json::Value;

use crate::registry::{Registry, RegistryError};
use crate::session::SessionError;
use crate::wire::{ExperimentRequest, Seeds, SessionSpec, Settle, VaryValues};

/// Top-level settings that do not change what a run does.
const NOT_VARIED: &[&str] = &["preset", "seed", "name", "record", "paused", "unthrottled", "real_time_factor"];

/// A checked experiment: everything each run needs.
#[derive(Debug)]
pub struct Plan {
    pub name: Option<String>,
    /// The varied settings' paths, and each one's values.
    pub keys: Vec<String>,
    pub values: Vec<Vec<Value>>,
    pub seeds: Vec<u64>,
    pub until: f64,
    pub settle: Settle,
    pub stop_when_settled: bool,
    /// The base as given, paused and not recorded.
    base: SessionSpec,
    /// Every run's vehicles, and a run's steps at the base's rate.
    vehicles: u64,
    steps: u64,
    points: usize,
}

fn invalid(field: impl Into<String>, message: impl Into<String>) -> RegistryError {
    SessionError::invalid(field, message).into()
}

fn limit(field: impl Into<String>, message: impl Into<String>) -> RegistryError {
    SessionError::limit(field, message).into()
}

/// `e` with its field put under `prefix`.
fn under(prefix: &str, e: RegistryError) -> RegistryError {
    match e {
        RegistryError::Session(SessionError::Invalid { field, message }) => {
            invalid(format!("{prefix}{field}"), message)
        }
        RegistryError::Session(SessionError::Limit { field, message }) => limit(format!("{prefix}{field}"), message),
        e => e,
    }
}

fn seeds_of(seeds: Option<Seeds>, max_runs: usize) -> Result<Vec<u64>, RegistryError> {
    Ok(match seeds {
        None => vec![1],
        Some(Seeds::Count(0)) => return Err(invalid("seeds", "a count of at least 1")),
        Some(Seeds::Count(n)) if n > max_runs as u64 => {
            return Err(limit("seeds", format!("at most {max_runs} runs, got {n} seeds")))
        }
        Some(Seeds::Count(n)) => (1..=n).collect(),
        Some(Seeds::List(list)) if list.is_empty() => {
            return Err(invalid("seeds", "an empty list; give at least one seed"))
        }
        Some(Seeds::List(list)) => {
            let mut seen = std::collections::BTreeSet::new();
            if let Some(d) = list.iter().find(|s| !seen.insert(**s)) {
                return Err(invalid("seeds", format!("seed {d} is given twice")));
            }
            list
        }
    })
}

fn until_of(req: &ExperimentRequest) -> Result<f64, RegistryError> {
    let until = match (req.until, &req.base.preset) {
        (Some(u), _) => u,
        (None, Some(p)) => formation_core::presets::PRESETS
            .iter()
            .find(|i| i.name == p)
            .map(|i| i.duration)
            .ok_or_else(|| invalid("base.preset", format!("no preset named {p:?}; GET /v1/presets lists them")))?,
        (None, None) => return Err(invalid("until", "required when the base has no preset")),
    };
    if !(until.is_finite() && until > 0.0) {
        return Err(invalid("until", format!("must be a positive number of sim seconds, got {until}")));
    }
    Ok(until)
}

fn settle_of(settle: Option<Settle>) -> Result<Settle, RegistryError> {
    let settle = settle.unwrap_or_default();
    if !(settle.below.is_finite() && settle.below > 0.0) {
        return Err(invalid("settle.below", format!("must be a positive number, got {}", settle.below)));
    }
    if !(settle.for_s.is_finite() && settle.for_s >= 0.0) {
        return Err(invalid("settle.for", format!("must be a number of seconds, 0 or more, got {}", settle.for_s)));
    }
    Ok(settle)
}

/// Checks one varied setting's values against what is at its path in
/// `first` (a number, or a switch).
fn check_values(path: &str, current: &Value, list: &[Value]) -> Result<(), RegistryError> {
    let field = format!("vary.{path}");
    if !(current.is_number() || current.is_boolean()) {
        return Err(invalid(field, format!("{path} is not a number or a switch: {current}")));
    }
    for (i, v) in list.iter().enumerate() {
        let fits = match current {
            Value::Bool(_) => v.is_boolean(),
            _ => v.as_f64().is_some_and(f64::is_finite),
        };
        if !fits {
            let kind = if current.is_boolean() { "true or false" } else { "a number" };
            return Err(invalid(format!("{field}[{i}]"), format!("must be {kind}, got {v}")));
        }
    }
    Ok(())
}

impl Plan {
    /// Checks `req` whole: the seeds, the time, the first seed's world,
    /// each varied value in it with the other settings at the base's, and
    /// the runs and vehicle-steps against the limits. An error names the
    /// field, and nothing is started. (Values are checked one setting at
    /// a time; a combination the model refuses is a run with no row.)
    pub fn new(req: ExperimentRequest, registry: &Registry) -> Result<Plan, RegistryError> {
        let limits = registry.limits().clone();
        let max_runs = limits.max_experiment_runs;
        let name = req.name.as_deref().map(crate::config::check_name).transpose()?;
        let seeds = seeds_of(req.seeds.clone(), max_runs)?;
        let settle = settle_of(req.settle)?;
        let until = until_of(&req)?;

        // The first seed's complete spec, as a session of the base would
        // report it: the paths are looked up in it.
        let base = SessionSpec { paused: Some(true), record: Some(false), ..req.base };
        let built = registry.build(SessionSpec { seed: Some(seeds[0]), ..base.clone() });
        let built = built.map_err(|e| under("base.", e))?;
        let (vehicles, dt) = (built.world().len() as u64, built.world().params().dt);
        let first = serde_json::to_value(built.spec()).expect("specs serialise");

        let (mut keys, mut values) = (Vec::new(), Vec::new());
        let mut points: u64 = 1;
        for (path, vary) in req.vary {
            let field = format!("vary.{path}");
            let top = path.split('.').next().unwrap_or_default();
            if NOT_VARIED.contains(&top) {
                return Err(invalid(field, format!("{top} does not change what a run does; it cannot be varied")));
            }
            let current = lookup(&first, &path).map_err(|m| invalid(&field, m))?;
            let list = expand(&field, vary, max_runs)?;
            check_values(&path, current, &list)?;
            points = points.saturating_mul(list.len() as u64);
            if points.saturating_mul(seeds.len() as u64) > max_runs as u64 {
                return Err(limit(
                    "vary",
                    format!(
                        "more than {max_runs} runs (--max-experiment-runs): {} seeds times the settings so far",
                        seeds.len()
                    ),
                ));
            }
            keys.push(path);
            values.push(list);
        }
        for (key, list) in keys.iter().zip(&values) {
            for (i, v) in list.iter().enumerate() {
                let mut spec = first.clone();
                set(&mut spec, key, v.clone());
                let spec: SessionSpec = serde_json::from_value(spec)
                    .map_err(|e| invalid(format!("vary.{key}[{i}]"), format!("{v} does not fit: {e}")))?;
                // Named by the path varied; the model's own name for the
                // setting is in the message.
                registry.build(spec).map_err(|e| match e {
                    RegistryError::Session(SessionError::Invalid { message, .. }) => {
                        invalid(format!("vary.{key}"), format!("{message} (at {key} = {v})"))
                    }
                    RegistryError::Session(SessionError::Limit { message, .. }) => {
                        limit(format!("vary.{key}"), format!("{message} (at {key} = {v})"))
                    }
                    e => e,
                })?;
            }
        }
        let plan = Plan {
            name,
            keys,
            values,
            seeds,
            until,
            settle,
            stop_when_settled: req.stop_when_settled.unwrap_or(false),
            base,
            vehicles,
            steps: (until / dt).round().max(1.0) as u64,
            points: points as usize,
        };
        let total = plan.vehicle_steps();
        if total > limits.max_experiment_vehicle_steps {
            return Err(limit(
                "until",
                format!(
                    "{total} vehicle-steps over all runs; at most {} (--max-experiment-vehicle-steps)",
                    limits.max_experiment_vehicle_steps
                ),
            ));
        }
        Ok(plan)
    }

    pub fn runs(&self) -> usize {
        self.points * self.seeds.len()
    }

    /// Every run's vehicle-steps, if each runs its time.
    pub fn vehicle_steps(&self) -> u64 {
        let per_seed: u64 = match self.keys.iter().position(|k| k == "rate_hz") {
            // Each rate's steps, times the grid points that have that rate.
            Some(i) => {
                let others = (self.points / self.values[i].len()) as u64;
                self.values[i].iter().map(|v| self.steps_at(v.as_f64())).sum::<u64>().saturating_mul(others)
            }
            None => self.steps.saturating_mul(self.points as u64),
        };
        per_seed.saturating_mul(self.vehicles).saturating_mul(self.seeds.len() as u64)
    }

    /// A run's steps at rate `rate_hz` (the base's when `None`).
    fn steps_at(&self, rate_hz: Option<f64>) -> u64 {
        match rate_hz {
            Some(r) => (self.until * r).round().max(1.0) as u64,
            None => self.steps,
        }
    }

    /// Run `k`'s grid point and seed index.
    pub fn split(&self, k: usize) -> (usize, usize) {
        (k / self.seeds.len(), k % self.seeds.len())
    }

    /// Run `k`'s steps, if it runs its time.
    pub fn steps(&self, k: usize) -> u64 {
        self.steps_at(self.values_at(self.split(k).0).get("rate_hz").and_then(Value::as_f64))
    }

    /// Grid point `p`'s value of each varied setting.
    pub fn values_at(&self, p: usize) -> BTreeMap<String, Value> {
        let mut out = BTreeMap::new();
        let mut rest = p;
        for (key, list) in self.keys.iter().zip(&self.values).rev() {
            out.insert(key.clone(), list[rest % list.len()].clone());
            rest /= list.len();
        }
        out
    }

    /// Run `k` as a complete session spec (paused, not recorded): its
    /// seed's complete spec with its grid point's values.
    pub fn spec(&self, k: usize, registry: &Registry) -> Result<SessionSpec, RegistryError> {
        let (p, s) = self.split(k);
        let seeded = registry.build(SessionSpec { seed: Some(self.seeds[s]), ..self.base.clone() })?;
        let mut spec = serde_json::to_value(seeded.spec()).expect("specs serialise");
        for (key, v) in self.values_at(p) {
            set(&mut spec, &key, v);
        }
        serde_json::from_value(spec).map_err(|e| invalid("vary", format!("run {k} does not fit its spec: {e}")))
    }
}

/// The value at `path` (keys and array indices, by dots) in `root`.
fn lookup<'a>(root: &'a Value, path: &str) -> Result<&'a Value, String> {
    let mut at = root;
    let mut walked = String::new();
    for part in path.split('.') {
        let next = match at {
            Value::Object(o) => o.get(part),
            Value::Array(a) => part.parse::<usize>().ok().and_then(|i| a.get(i)),
            _ => None,
        };
        at = next.ok_or_else(|| {
            let here = if walked.is_empty() { "the spec".to_string() } else { walked.clone() };
            let what = match at {
                Value::Object(o) => {
                    format!("the keys of {here} are {}", o.keys().cloned().collect::<Vec<_>>().join(", "))
                }
                Value::Array(a) => format!("{here} has {} items, from 0", a.len()),
                v => format!("{here} is {v}"),
            };
            format!("{path} names nothing in the run's spec: no {part:?} ({what})")
        })?;
        if !walked.is_empty() {
            walked.push('.');
        }
        walked.push_str(part);
    }
    Ok(at)
}

/// Sets the value at a `path` that [`lookup`] found.
fn set(root: &mut Value, path: &str, v: Value) {
    let mut at = root;
    for part in path.split('.') {
        at = match at {
            Value::Object(o) => o.get_mut(part).expect("a checked path"),
            Value::Array(a) => &mut a[part.parse::<usize>().expect("a checked index")],
            _ => unreachable!("a checked path"),
        };
    }
    *at = v;
}

/// A setting's values, listed.
fn expand(field: &str, vary: VaryValues, max: usize) -> Result<Vec<Value>, RegistryError> {
    match vary {
        VaryValues::List(list) if list.is_empty() => Err(invalid(field, "an empty list; give at least one value")),
        VaryValues::List(list) => Ok(list),
        VaryValues::Range(r) => {
            if !(r.from.is_finite() && r.to.is_finite()) {
                return Err(invalid(field, "from and to must be numbers"));
            }
            if r.count == 0 || r.count > max as u64 {
                return Err(invalid(format!("{field}.count"), format!("must be from 1 to {max}, got {}", r.count)));
            }
            let n = r.count;
            Ok((0..n)
                .map(|i| {
                    let x = if n == 1 { r.from } else { r.from + (r.to - r.from) * i as f64 / (n - 1) as f64 };
                    serde_json::json!(x)
                })
                .collect())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn paths_name_keys_and_indices_and_say_what_is_there_when_they_name_nothing() {
        let v = json!({ "params": { "gains": { "k_vl": 0.1 } }, "obstacles": [{ "radius": 2.0 }] });
        assert_eq!(lookup(&v, "params.gains.k_vl").unwrap(), &json!(0.1));
        assert_eq!(lookup(&v, "obstacles.0.radius").unwrap(), &json!(2.0));
        let e = lookup(&v, "params.gains.k_xx").unwrap_err();
        assert!(e.contains("no \"k_xx\"") && e.contains("k_vl"), "{e}");
        let e = lookup(&v, "obstacles.3.radius").unwrap_err();
        assert!(e.contains("1 items"), "{e}");
        let mut w = v.clone();
        set(&mut w, "obstacles.0.radius", json!(3.5));
        assert_eq!(w["obstacles"][0]["radius"], 3.5);
    }

    #[test]
    fn ranges_include_both_ends() {
        let r = |from, to, count| expand("f", VaryValues::Range(crate::wire::VaryRange { from, to, count }), 100);
        let xs: Vec<f64> = r(0.5, 2.0, 4).unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        assert_eq!(xs, vec![0.5, 1.0, 1.5, 2.0]);
        assert_eq!(r(3.0, 9.0, 1).unwrap(), vec![json!(3.0)]);
        assert!(r(0.0, 1.0, 0).is_err());
        assert!(expand("f", VaryValues::List(vec![]), 10).is_err());
    }
}

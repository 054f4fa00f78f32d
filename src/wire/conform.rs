//! A request held to its own schema before serde reads it, for what serde
//! alone gets wrong: serde's derived structs also take a JSON array (the
//! fields in order), so `"leader_limits": [1, 2]` would pass as an object;
//! and JSON Schema counts `3.0` as an integer, where serde's `u64` refuses
//! it. So, walking the value beside the schema its type publishes: a value
//! of a JSON type the schema does not allow there (an array for an object,
//! a string for a number) is refused, naming the field, and a float with
//! no fraction where an integer is wanted becomes that integer. Tags,
//! unknown fields and ranges are left to serde and the checks after it.

use std::any::TypeId;
use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

use schemars::JsonSchema;
use serde_json::{Map, Value};

/// Where a request departs from its schema, and how.
#[derive(Debug, Clone, PartialEq)]
pub struct Mismatch {
    /// The dotted path of the field (`params.gains`, `vertices[2]`); empty
    /// for the whole body.
    pub path: String,
    pub message: String,
}

/// Holds `value` to the schema of `T`, normalising integers as it goes;
/// see the module's documentation.
pub fn conform<T: JsonSchema + 'static>(value: &mut Value) -> Result<(), Mismatch> {
    let root = schema_of::<T>();
    let defs = root.get("$defs").and_then(Value::as_object).cloned().unwrap_or_default();
    check(value, &root, &defs, "")
}

/// The schema of each type, made once.
fn schema_of<T: JsonSchema + 'static>() -> Arc<Value> {
    static CACHE: OnceLock<Mutex<HashMap<TypeId, Arc<Value>>>> = OnceLock::new();
    let cache = CACHE.get_or_init(Default::default);
    let mut cache = cache.lock().unwrap_or_else(|e| e.into_inner());
    cache
        .entry(TypeId::of::<T>())
        .or_insert_with(|| {
            Arc::new(
                schemars::generate::SchemaSettings::draft2020_12()
                    .into_generator()
                    .into_root_schema_for::<T>()
                    .to_value(),
            )
        })
        .clone()
}

fn join(path: &str, key: &str) -> String {
    if path.is_empty() {
        key.to_string()
    } else {
        format!("{path}.{key}")
    }
}

/// Whether `v` has the tag (the `const` properties) of branch `b`; `None`
/// for a branch without one.
fn tag_matches(v: &Value, b: &Value, defs: &Map<String, Value>) -> Option<bool> {
    let b = match b.get("$ref").and_then(Value::as_str).and_then(|r| r.strip_prefix("#/$defs/")) {
        Some(name) => defs.get(name)?,
        None => b,
    };
    let consts: Vec<(&String, &Value)> =
        b.get("properties")?.as_object()?.iter().filter_map(|(k, p)| p.get("const").map(|c| (k, c))).collect();
    if consts.is_empty() {
        return None;
    }
    Some(consts.iter().all(|(k, c)| v.get(k.as_str()) == Some(*c)))
}

fn check(v: &mut Value, s: &Value, defs: &Map<String, Value>, path: &str) -> Result<(), Mismatch> {
    let Some(s) = s.as_object() else { return Ok(()) };
    if let Some(target) =
        s.get("$ref").and_then(Value::as_str).and_then(|r| r.strip_prefix("#/$defs/")).and_then(|name| defs.get(name))
    {
        check(v, target, defs, path)?;
    }
    for key in ["anyOf", "oneOf"] {
        if let Some(branches) = s.get(key).and_then(Value::as_array) {
            check_union(v, branches, defs, path)?;
        }
    }
    if let Some(all) = s.get("allOf").and_then(Value::as_array) {
        for b in all {
            check(v, b, defs, path)?;
        }
    }
    check_type(v, s, path)?;
    match v {
        Value::Object(o) => {
            let properties = s.get("properties").and_then(Value::as_object);
            let additional = s.get("additionalProperties").filter(|a| a.is_object());
            for (k, child) in o.iter_mut() {
                if let Some(cs) = properties.and_then(|p| p.get(k)).or(additional) {
                    check(child, cs, defs, &join(path, k))?;
                }
            }
        }
        Value::Array(a) => {
            let prefix = s.get("prefixItems").and_then(Value::as_array);
            let items = s.get("items").filter(|i| i.is_object());
            for (i, child) in a.iter_mut().enumerate() {
                if let Some(cs) = prefix.and_then(|p| p.get(i)).or(items) {
                    check(child, cs, defs, &format!("{path}[{i}]"))?;
                }
            }
        }
        _ => {}
    }
    Ok(())
}

/// A value against the branches of an `anyOf` or `oneOf`.
fn check_union(v: &mut Value, branches: &[Value], defs: &Map<String, Value>, path: &str) -> Result<(), Mismatch> {
    // A tagged union: the branch the tag names (one with a wrong
    // or missing tag is serde's to refuse, with the tags it knows).
    let tags: Vec<Option<bool>> = branches.iter().map(|b| tag_matches(v, b, defs)).collect();
    if tags.iter().any(Option::is_some) {
        if let Some(i) = tags.iter().position(|t| *t == Some(true)) {
            check(v, &branches[i], defs, path)?;
        }
        return Ok(());
    }
    // Otherwise the first branch the value fits is the one applied;
    // when it fits none, the mismatch found deepest is the one told.
    let mut best: Option<Mismatch> = None;
    let mut fitted = false;
    for b in branches {
        let mut trial = v.clone();
        match check(&mut trial, b, defs, path) {
            Ok(()) => {
                *v = trial;
                fitted = true;
                break;
            }
            Err(m) => {
                if best.as_ref().is_none_or(|b| m.path.len() > b.path.len()) {
                    best = Some(m);
                }
            }
        }
    }
    if !fitted {
        if let Some(m) = best {
            return Err(m);
        }
    }
    Ok(())
}

/// A value against the schema's `type`, an integral float taken as an
/// integer where only integers fit.
fn check_type(v: &mut Value, s: &Map<String, Value>, path: &str) -> Result<(), Mismatch> {
    let types: Vec<&str> = match s.get("type") {
        Some(Value::String(t)) => vec![t.as_str()],
        Some(Value::Array(ts)) => ts.iter().filter_map(Value::as_str).collect(),
        _ => Vec::new(),
    };
    if !types.is_empty() {
        if types.contains(&"integer") && !types.contains(&"number") {
            if let Some(f) = v.as_f64().filter(|f| v.is_f64() && f.fract() == 0.0) {
                if (0.0..18_446_744_073_709_551_616.0).contains(&f) {
                    *v = Value::from(f as u64);
                } else if (-9_223_372_036_854_775_808.0..0.0).contains(&f) {
                    *v = Value::from(f as i64);
                }
            }
        }
        let fits = match v {
            Value::Null => types.contains(&"null"),
            Value::Bool(_) => types.contains(&"boolean"),
            Value::Number(n) => types.contains(&"number") || (types.contains(&"integer") && (n.is_u64() || n.is_i64())),
            Value::String(_) => types.contains(&"string"),
            Value::Array(_) => types.contains(&"array"),
            Value::Object(_) => types.contains(&"object"),
        };
        if !fits {
            let a = |t: &str| match t {
                "object" => "an object".to_string(),
                "array" => "an array".to_string(),
                "integer" => "an integer".to_string(),
                "null" => "null".to_string(),
                t => format!("a {t}"),
            };
            let wanted = types.iter().map(|t| a(t)).collect::<Vec<_>>().join(" or ");
            let got = match v {
                Value::Null => "null",
                Value::Bool(_) => "a boolean",
                Value::Number(n) if n.as_f64().is_some_and(|f| f.fract() == 0.0) => "an integer out of range",
                Value::Number(_) => "a number with a fraction",
                Value::String(_) => "a string",
                Value::Array(_) => "an array",
                Value::Object(_) => "an object",
            };
            let at = if path.is_empty() { "the body" } else { path };
            return Err(Mismatch { path: path.to_string(), message: format!("{at}: must be {wanted}, not {got}") });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::{SessionPatch, SessionSpec};
    use serde_json::json;

    #[test]
    fn arrays_in_place_of_objects_are_refused_with_their_field() {
        let mut v = json!({ "leader_limits": [null, null] });
        let m = conform::<SessionPatch>(&mut v).unwrap_err();
        assert_eq!(m.path, "leader_limits");
        assert!(m.message.contains("not an array"), "{m:?}");
        let mut v = json!({ "obstacles": [{ "type": "circle", "center": [1, 2], "radius": 1 }] });
        let m = conform::<SessionSpec>(&mut v).unwrap_err();
        assert_eq!(m.path, "obstacles[0].center", "{m:?}");
        // Arrays where arrays belong pass.
        let mut v = json!({ "obstacles": [{ "type": "polygon", "vertices": [{ "x": 0, "y": 0 }, { "x": 1, "y": 0 }, { "x": 0, "y": 1 }] }] });
        conform::<SessionSpec>(&mut v).unwrap();
    }

    #[test]
    fn integral_floats_become_integers_where_integers_are_wanted() {
        let mut v = json!({ "seed": 3.0, "rate_hz": 20.0, "obstacles": [{ "type": "circle", "id": 7.0, "center": { "x": 1.0, "y": 2.0 }, "radius": 1.0 }] });
        conform::<SessionSpec>(&mut v).unwrap();
        assert_eq!(v["seed"], json!(3));
        assert!(v["seed"].is_u64() && v["obstacles"][0]["id"].is_u64());
        // Numbers stay numbers; a fraction is not an integer.
        assert!(v["rate_hz"].is_f64() && v["obstacles"][0]["center"]["x"].is_f64());
        let mut v = json!({ "seed": 3.5 });
        let m = conform::<SessionSpec>(&mut v).unwrap_err();
        assert_eq!(m.path, "seed");
        assert!(m.message.contains("must be an integer"), "{m:?}");
    }
}

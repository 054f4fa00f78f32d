//! The recording's topics: the message types of our own schemas, and the
//! schema embedded for each channel: Foxglove's official ones for its
//! types, ours generated once from the types in the form players read.

use schemars::{JsonSchema, SchemaGenerator};
use serde::Serialize;

use crate::wire::{ForcesOut, MetricsWire, VehicleOut};

/// One recorded state.
#[derive(Debug, Clone, Serialize, JsonSchema)]
#[schemars(rename = "formation.Vehicles")]
pub struct VehiclesMessage {
    pub tick: u64,
    pub sim_time: f64,
    /// The state (`x`, `y`, `theta`, `speed`, `omega`) exactly, as the
    /// session had it (one state every two seconds of sim time); otherwise
    /// to 1e-5. What follows from it (error, clearance, forces) is to 1e-4.
    pub exact: bool,
    pub vehicles: Vec<RecordedVehicle>,
    pub forces: Vec<ForcesOut>,
}

/// One vehicle of a recorded state: [`VehicleOut`] without the handle
/// point, which follows from the state (`x + L cos θ`, `y + L sin θ`, with
/// `L` the spec's `params.vehicle.handle_distance`) and is drawn in
/// `/scene`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, JsonSchema)]
pub struct RecordedVehicle {
    /// Axle centre.
    pub x: f64,
    pub y: f64,
    /// Heading, rad in (-π, π].
    pub theta: f64,
    pub speed: f64,
    pub omega: f64,
    /// Distance of the handle point from its place, units.
    pub error: f64,
    /// Body clearance to the nearest obstacle in range; left out when none.
    pub clearance: Option<f64>,
    /// `ok`, `non_finite` or `runaway`.
    pub status: &'static str,
}

impl From<&VehicleOut> for RecordedVehicle {
    fn from(v: &VehicleOut) -> Self {
        RecordedVehicle {
            x: v.x,
            y: v.y,
            theta: v.theta,
            speed: v.speed,
            omega: v.omega,
            error: v.error,
            clearance: v.clearance,
            status: v.status,
        }
    }
}

#[derive(Debug, Clone, Serialize, JsonSchema)]
#[schemars(rename = "formation.Metrics")]
pub struct MetricsMessage {
    pub tick: u64,
    pub sim_time: f64,
    #[serde(flatten)]
    pub metrics: MetricsWire,
}

/// A command applied or something that happened, for machines.
#[derive(Debug, Clone, Serialize, JsonSchema)]
#[schemars(rename = "formation.Event")]
pub struct EventRecordMessage {
    /// The tick at which it takes or took effect.
    pub tick: u64,
    pub sim_time: f64,
    /// `http`, `ws`, `foxglove` or `sim`.
    pub source: String,
    /// What happened: `obstacle_added`, `leader_mode`, `settings`, `contact`, …
    pub kind: String,
    /// The event as on the WebSocket (`kind` and its fields), as JSON text:
    /// its fields differ by kind, and a schema that a player can read gives
    /// each field one type.
    pub detail: String,
}

/// The topics, in the order of [`Channel`].
pub const TOPICS: [&str; 7] = ["/scene", "/vehicles", "/leader", "/metrics", "/events", "/events/log", "/tf"];

/// A session's channels, numbered as [`TOPICS`] and [`schemas`] list them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Channel {
    Scene = 0,
    Vehicles,
    Leader,
    Metrics,
    Events,
    Log,
    Tf,
}

impl Channel {
    pub const ALL: [Channel; 7] = [
        Channel::Scene,
        Channel::Vehicles,
        Channel::Leader,
        Channel::Metrics,
        Channel::Events,
        Channel::Log,
        Channel::Tf,
    ];

    pub fn topic(self) -> &'static str {
        TOPICS[self as usize]
    }

    /// The schema's name and text.
    pub fn schema(self) -> (&'static str, &'static [u8]) {
        let (name, data) = &schemas()[self as usize];
        (name, data)
    }
}

/// Our own schema of `T`, in the form Foxglove's JSON-schema reader takes
/// (see [`for_players`]).
fn schema_of<T: JsonSchema>() -> Vec<u8> {
    let mut g = SchemaGenerator::new(schemars::generate::SchemaSettings::draft2020_12());
    let s = serde_json::to_value(g.root_schema_for::<T>()).expect("schemas serialise");
    serde_json::to_vec(&for_players(s)).expect("schemas serialise")
}

/// A schema as players read it (Foxglove's `parseJsonSchema`): every
/// subschema inline (no `$ref`), one type per field (an optional field is
/// its type, and is left out of a message when it has no value), and no
/// `$defs`.
pub fn for_players(mut root: serde_json::Value) -> serde_json::Value {
    use serde_json::Value;
    let defs = root.as_object_mut().and_then(|o| o.remove("$defs")).unwrap_or(Value::Null);
    fn walk(v: &mut Value, defs: &Value) {
        match v {
            Value::Object(o) => {
                if let Some(Value::String(r)) = o.get("$ref").cloned() {
                    let name = r.trim_start_matches("#/$defs/");
                    let mut target = defs.get(name).cloned().unwrap_or(Value::Null);
                    walk(&mut target, defs);
                    o.remove("$ref");
                    if let Value::Object(t) = target {
                        for (k, x) in t {
                            o.entry(k).or_insert(x);
                        }
                    }
                }
                // `Option<Struct>`: anyOf [the struct, null].
                if let Some(Value::Array(alts)) = o.get("anyOf").cloned() {
                    let non_null: Vec<Value> =
                        alts.into_iter().filter(|a| a.get("type") != Some(&Value::String("null".into()))).collect();
                    if non_null.len() == 1 {
                        o.remove("anyOf");
                        let mut only = non_null.into_iter().next().expect("one");
                        walk(&mut only, defs);
                        if let Value::Object(t) = only {
                            for (k, x) in t {
                                o.entry(k).or_insert(x);
                            }
                        }
                    }
                }
                // `Option<number>`: type [number, null].
                if let Some(Value::Array(types)) = o.get("type").cloned() {
                    let rest: Vec<Value> = types.into_iter().filter(|t| t != "null").collect();
                    if rest.len() == 1 {
                        o.insert("type".into(), rest.into_iter().next().expect("one"));
                    }
                }
                o.remove("$schema");
                for x in o.values_mut() {
                    walk(x, defs);
                }
            }
            Value::Array(a) => a.iter_mut().for_each(|x| walk(x, defs)),
            _ => {}
        }
    }
    walk(&mut root, &defs);
    root
}

/// The embedded schemas (`jsonschema`), made once: `(name, schema)` in
/// the order of [`Channel`]. Foxglove's own types carry Foxglove's official schemas
/// (from `@foxglove/schemas`, as published; a test compares them).
pub fn schemas() -> &'static [(&'static str, Vec<u8>); 7] {
    static SCHEMAS: std::sync::OnceLock<[(&'static str, Vec<u8>); 7]> = std::sync::OnceLock::new();
    SCHEMAS.get_or_init(|| {
        [
            ("foxglove.SceneUpdate", include_bytes!("foxglove_schemas/SceneUpdate.json").to_vec()),
            ("formation.Vehicles", schema_of::<VehiclesMessage>()),
            ("foxglove.PoseInFrame", include_bytes!("foxglove_schemas/PoseInFrame.json").to_vec()),
            ("formation.Metrics", schema_of::<MetricsMessage>()),
            ("formation.Event", schema_of::<EventRecordMessage>()),
            ("foxglove.Log", include_bytes!("foxglove_schemas/Log.json").to_vec()),
            ("foxglove.FrameTransforms", include_bytes!("foxglove_schemas/FrameTransforms.json").to_vec()),
        ]
    })
}

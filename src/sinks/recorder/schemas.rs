//! The recording's topics: the message types of our own schemas, and the
//! schema embedded for each channel, generated once from the types.

use std::collections::BTreeMap;

use schemars::{JsonSchema, SchemaGenerator};
use serde::Serialize;

use super::foxglove::{Log, PoseInFrame, SceneUpdate};
use crate::wire::{ForcesOut, MetricsWire, VehicleOut};

/// One recorded state.
#[derive(Debug, Clone, Serialize, JsonSchema)]
#[schemars(rename = "formation.Vehicles")]
pub struct VehiclesMessage {
    pub tick: u64,
    pub sim_time: f64,
    pub vehicles: Vec<VehicleOut>,
    pub forces: Vec<ForcesOut>,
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
    /// `http`, `ws` or `sim`.
    pub source: String,
    /// The event, as on the WebSocket (`kind` and its fields).
    pub event: serde_json::Value,
}


pub(super) struct Channels {
    pub scene: u16,
    pub vehicles: u16,
    pub leader: u16,
    pub metrics: u16,
    pub events: u16,
    pub log: u16,
}

fn schema_of<T: JsonSchema>() -> Vec<u8> {
    let mut g = SchemaGenerator::new(schemars::generate::SchemaSettings::draft2020_12());
    let s = g.root_schema_for::<T>();
    serde_json::to_vec(&s).expect("schemas serialise")
}

/// The embedded schemas, generated once: `(name, schema)` in the order of
/// [`Channels`].
fn schemas() -> &'static [(&'static str, Vec<u8>); 6] {
    static SCHEMAS: std::sync::OnceLock<[(&'static str, Vec<u8>); 6]> = std::sync::OnceLock::new();
    SCHEMAS.get_or_init(|| {
        [
            ("foxglove.SceneUpdate", schema_of::<SceneUpdate>()),
            ("formation.Vehicles", schema_of::<VehiclesMessage>()),
            ("foxglove.PoseInFrame", schema_of::<PoseInFrame>()),
            ("formation.Metrics", schema_of::<MetricsMessage>()),
            ("formation.Event", schema_of::<EventRecordMessage>()),
            ("foxglove.Log", schema_of::<Log>()),
        ]
    })
}

pub(super) fn channels<W: std::io::Write + std::io::Seek>(w: &mut mcap::Writer<W>) -> mcap::McapResult<Channels> {
    let none = BTreeMap::new();
    let mut ids = [0u16; 6];
    for ((id, (schema, data)), topic) in ids.iter_mut().zip(schemas()).zip(["/scene", "/vehicles", "/leader", "/metrics", "/events", "/events/log"]) {
        let schema_id = w.add_schema(schema, "jsonschema", data)?;
        *id = w.add_channel(schema_id, topic, "json", &none)?;
    }
    let [scene, vehicles, leader, metrics, events, log] = ids;
    Ok(Channels { scene, vehicles, leader, metrics, events, log })
}


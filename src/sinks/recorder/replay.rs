//! Replaying a recording: the session's spec (from the metadata) and its
//! command log (`/events`) run again through the core reproduce the
//! recorded `/vehicles` bit for bit, since the core is deterministic and
//! JSON numbers round-trip exactly.

use std::collections::BTreeMap;

use enumset::enum_set;
use serde_json::Value;

use formation_core::{ObstacleId, World};
use crate::wire::{self, GainsPatch, LeaderLimitsPatch, LeaderModeWire, ObstacleWire, SessionSpec, StateFrame};

/// A command from the log, at the tick whose state first reflects it.
#[derive(Debug, Clone, PartialEq)]
pub struct LoggedCommand {
    pub tick: u64,
    pub event: Value,
}

/// What a recording holds for a replay.
#[derive(Debug, Clone)]
pub struct Recording {
    pub spec: SessionSpec,
    pub commands: Vec<LoggedCommand>,
    /// The recorded vehicles by tick, as written.
    pub states: BTreeMap<u64, Value>,
}

/// How a replay went.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    pub ticks: u64,
    pub states_compared: usize,
    /// The first tick whose replayed vehicles differ from the recording.
    pub first_mismatch: Option<u64>,
}

/// Why a recording could not be replayed.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error("not a readable MCAP file: {0}")]
    Mcap(#[from] mcap::McapError),
    #[error("{what} is not what we write: {source}")]
    Json { what: &'static str, source: serde_json::Error },
    #[error("{0}")]
    Missing(&'static str),
    #[error("the recorded spec does not build: {0}")]
    Spec(String),
    #[error("the command logged at tick {tick} does not apply: {message}")]
    Command { tick: u64, message: String },
}

fn json(what: &'static str) -> impl Fn(serde_json::Error) -> ReplayError {
    move |source| ReplayError::Json { what, source }
}

fn err(e: impl std::fmt::Display) -> String {
    e.to_string()
}

impl Recording {
    /// Reads the spec, the commands and the states of an MCAP file.
    pub fn read(bytes: &[u8]) -> Result<Recording, ReplayError> {
        let options = enum_set!(mcap::read::Options::IgnoreEndMagic);
        let mut spec = None;
        for record in mcap::read::LinearReader::new_with_options(bytes, options)? {
            if let mcap::records::Record::Metadata(m) = record? {
                if m.name == "session" {
                    let text = m.metadata.get("spec").ok_or(ReplayError::Missing("the session metadata has no spec"))?;
                    spec = Some(serde_json::from_str::<SessionSpec>(text).map_err(json("the recorded spec"))?);
                }
            }
        }
        let spec = spec.ok_or(ReplayError::Missing("the recording has no session metadata"))?;
        let mut commands = Vec::new();
        let mut states = BTreeMap::new();
        for m in mcap::MessageStream::new_with_options(bytes, options)? {
            let m = m?;
            match m.channel.topic.as_str() {
                "/events" => {
                    let v: Value = serde_json::from_slice(&m.data).map_err(json("an /events message"))?;
                    if v["source"] != "sim" {
                        let tick = v["tick"].as_u64().ok_or(ReplayError::Missing("an event without a tick"))?;
                        // The event as JSON text in `detail`; recordings
                        // made before that carry it as an object in `event`.
                        let event = match v["detail"].as_str() {
                            Some(text) => serde_json::from_str(text).map_err(json("an event's detail"))?,
                            None => v["event"].clone(),
                        };
                        commands.push(LoggedCommand { tick, event });
                    }
                }
                "/vehicles" => {
                    let v: Value = serde_json::from_slice(&m.data).map_err(json("a /vehicles message"))?;
                    let tick = v["tick"].as_u64().ok_or(ReplayError::Missing("a state without a tick"))?;
                    states.insert(tick, v["vehicles"].clone());
                }
                _ => {}
            }
        }
        Ok(Recording { spec, commands, states })
    }

    /// Runs the spec and the commands through the core up to the last
    /// recorded state, comparing every recorded state on the way.
    pub fn replay(&self) -> Result<Outcome, ReplayError> {
        let mut spec = self.spec.clone();
        // The recorded spec is complete; the preset it came from is not needed.
        spec.preset = None;
        let mut rate = spec.rate_hz.ok_or(ReplayError::Missing("the recorded spec has no rate"))?;
        let mut ws = wire::spec_from_wire(&spec, wire::empty_spec());
        ws.params.dt = 1.0 / rate;
        let mut world = World::new(ws).map_err(|e| ReplayError::Spec(e.to_string()))?;
        let last = self.states.keys().next_back().copied().unwrap_or(0);
        let mut commands = self.commands.iter().peekable();
        let mut outcome = Outcome { ticks: 0, states_compared: 0, first_mismatch: None };
        while world.tick() < last {
            let next = world.tick() + 1;
            while let Some(c) = commands.next_if(|c| c.tick <= next) {
                apply(&mut world, &mut rate, &c.event).map_err(|message| ReplayError::Command { tick: c.tick, message })?;
            }
            world.step();
            outcome.ticks += 1;
            if let Some(recorded) = self.states.get(&world.tick()) {
                outcome.states_compared += 1;
                let mut replayed = serde_json::to_value(StateFrame::capture(0, &world, 0, false, false).vehicles).expect("states serialise");
                // Recorded without the fields that had no value.
                crate::channels::strip_nulls(&mut replayed);
                let mut recorded = recorded.clone();
                crate::channels::strip_nulls(&mut recorded);
                if replayed != recorded && outcome.first_mismatch.is_none() {
                    outcome.first_mismatch = Some(world.tick());
                }
            }
        }
        Ok(outcome)
    }
}

/// Applies one logged command to the world, as the session did. `rate`
/// is the session's step rate, which it changes only when it differs.
fn apply(world: &mut World, rate: &mut f64, e: &Value) -> Result<(), String> {
    let parse_obstacle = |v: &Value| -> Result<(ObstacleId, ObstacleWire), String> {
        let o: ObstacleWire = serde_json::from_value(v.clone()).map_err(err)?;
        let id = o.id().ok_or("a logged obstacle without an id")?;
        Ok((ObstacleId(id), o))
    };
    match e["kind"].as_str().unwrap_or("") {
        "obstacle_added" => {
            let (id, o) = parse_obstacle(&e["obstacle"])?;
            world.add_obstacle(id, o.to_shape()).map_err(err)?;
        }
        // A move is logged with the obstacle where it ended up.
        "obstacle_replaced" | "obstacle_moved" => {
            let (id, o) = parse_obstacle(&e["obstacle"])?;
            world.replace_obstacle(id, o.to_shape()).map_err(err)?;
        }
        "obstacle_removed" => {
            world.remove_obstacle(ObstacleId(e["id"].as_u64().ok_or("obstacle_removed without an id")?)).map_err(err)?;
        }
        "leader_mode" => {
            let mode: LeaderModeWire = serde_json::from_value(e["mode"].clone()).map_err(err)?;
            world.set_leader_mode(mode.to_core()).map_err(err)?;
        }
        "settings" => {
            let p = &e["patch"];
            if let Some(g) = p.get("gains").filter(|g| !g.is_null()) {
                let g: GainsPatch = serde_json::from_value(g.clone()).map_err(err)?;
                world.set_gains(g.apply(world.params().gains)).map_err(err)?;
            }
            if let Some(l) = p.get("leader_limits").filter(|l| !l.is_null()) {
                let l: LeaderLimitsPatch = serde_json::from_value(l.clone()).map_err(err)?;
                world.set_leader_limits(l.apply(world.params().leader)).map_err(err)?;
            }
            if let Some(r) = p.get("rate_hz").and_then(Value::as_f64) {
                if r != *rate {
                    world.set_dt(1.0 / r).map_err(err)?;
                    *rate = r;
                }
            }
        }
        // Pause, resume and advance change when steps happen, not what they do.
        _ => {}
    }
    Ok(())
}

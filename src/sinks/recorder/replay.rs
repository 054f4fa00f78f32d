//! Replaying a recording: the session's spec (from the metadata) and its
//! command log (`/events`) run again through the core reproduce the
//! recorded `/vehicles` bit for bit, since the core is deterministic and
//! JSON numbers round-trip exactly. The same run fills a recording's gaps
//! (the states a busy writer skipped, each gap told by a `states_skipped`
//! event) into a complete file: every message of the original as it was,
//! and the skipped states' messages as the writer would have written them.

use std::collections::BTreeMap;

use enumset::enum_set;
use serde_json::Value;

use crate::channels::{Channel, Encoder, StartInfo};
use crate::session::Decimation;
use crate::wire::{self, EventMessage, EventWire, LeaderModeWire, ObstacleWire, SessionSpec, StateFrame};
use formation_core::{ObstacleId, World};

/// A command from the log, at the tick whose state first reflects it.
#[derive(Debug, Clone, PartialEq)]
pub struct LoggedCommand {
    pub tick: u64,
    pub event: Value,
}

/// States a recording's writer skipped, as its `states_skipped` event tells.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Gap {
    pub from_tick: u64,
    pub to_tick: u64,
    pub states: u64,
    /// Events a step reported (contacts, faults, arrivals) skipped too.
    pub events: u64,
}

impl Gap {
    /// Whether the writer skipped the state of `tick`, a tick of this gap
    /// of a session at `rate` (states at `state_rate` a second; files from
    /// before the writer said its rate have their states evenly spaced
    /// over the gap's ticks).
    fn skipped(&self, tick: u64, rate: f64, state_rate: Option<f64>) -> bool {
        match state_rate {
            Some(r) => Decimation::new(rate, r).takes(tick),
            None if self.states <= 1 => tick == self.from_tick,
            None => {
                (self.to_tick - self.from_tick).is_multiple_of(self.states - 1)
                    && (tick - self.from_tick)
                        .is_multiple_of(((self.to_tick - self.from_tick) / (self.states - 1)).max(1))
            }
        }
    }

    /// Whether a fill found the states and events the gap tells of.
    fn check(&self, found: u64, found_events: u64) -> Result<(), ReplayError> {
        if found != self.states {
            return Err(ReplayError::GapMismatch {
                from_tick: self.from_tick,
                to_tick: self.to_tick,
                told: self.states,
                found,
            });
        }
        if found_events != self.events {
            return Err(ReplayError::GapEventMismatch {
                from_tick: self.from_tick,
                to_tick: self.to_tick,
                told: self.events,
                found: found_events,
            });
        }
        Ok(())
    }
}

/// What a recording holds for a replay.
#[derive(Debug, Clone)]
pub struct Recording {
    pub spec: SessionSpec,
    /// The session metadata as written (spec, session, start, part, and
    /// how the writer drew the scene).
    pub metadata: BTreeMap<String, String>,
    pub commands: Vec<LoggedCommand>,
    /// The recorded vehicles by tick, as written, and whether with the
    /// state exactly (files from before states were rounded between exact
    /// ones have it exactly in all).
    pub states: BTreeMap<u64, (Value, bool)>,
    /// The gaps the file tells of, in order.
    pub gaps: Vec<Gap>,
    /// The recorded events a step reported, as JSON text, by tick.
    pub step_events: BTreeMap<u64, Vec<String>>,
}

/// How a filling went.
#[derive(Debug, Clone, PartialEq)]
pub struct Filled {
    pub replay: Outcome,
    pub gaps: usize,
    /// States written into the gaps.
    pub states: u64,
    /// Step events written into the gaps.
    pub events: u64,
    /// Messages copied from the original, and written new.
    pub copied: u64,
    pub added: u64,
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
    #[error("part {0} of a recording cannot be replayed: the commands before it are in part 1")]
    NotFirstPart(String),
    #[error("the gap at ticks {from_tick}..={to_tick} tells of {told} skipped states, but {found} of its ticks are due and missing")]
    GapMismatch { from_tick: u64, to_tick: u64, told: u64, found: u64 },
    #[error(
        "the gap at ticks {from_tick}..={to_tick} tells of {told} skipped events, but the replay finds {found} missing"
    )]
    GapEventMismatch { from_tick: u64, to_tick: u64, told: u64, found: u64 },
    #[error("the replayed state differs from the recording at tick {0}: the gaps cannot be filled")]
    Mismatch(u64),
}

/// What a recorded state is checked on: the state itself and the status;
/// the rest follows from them (and was written with fewer digits).
const STATE_FIELDS: [&str; 6] = ["x", "y", "theta", "speed", "omega", "status"];

/// Whether `world` is the recorded state: bit for bit where it was written
/// exactly, as the writer rounds it where not.
fn same_state(recorded: &Value, world: &World, is_exact: bool) -> bool {
    let replayed = crate::channels::states_json(&StateFrame::capture(0, world, 0, false, false).vehicles, is_exact);
    let (Some(a), Some(b)) = (recorded.as_array(), replayed.as_array()) else {
        return false;
    };
    a.len() == b.len() && a.iter().zip(b).all(|(a, b)| STATE_FIELDS.iter().all(|k| a.get(k) == b.get(k)))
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
        let mut metadata = None;
        for record in mcap::read::LinearReader::new_with_options(bytes, options)? {
            if let mcap::records::Record::Metadata(m) = record? {
                if m.name == "session" {
                    metadata = Some(m.metadata);
                }
            }
        }
        let metadata = metadata.ok_or(ReplayError::Missing("the recording has no session metadata"))?;
        let text = metadata.get("spec").ok_or(ReplayError::Missing("the session metadata has no spec"))?;
        let spec = serde_json::from_str::<SessionSpec>(text).map_err(json("the recorded spec"))?;
        if let Some(part) = metadata.get("part").filter(|p| p.as_str() != "1") {
            return Err(ReplayError::NotFirstPart(part.clone()));
        }
        let mut commands = Vec::new();
        let mut states = BTreeMap::new();
        let mut gaps = Vec::new();
        let mut step_events: BTreeMap<u64, Vec<String>> = BTreeMap::new();
        for m in mcap::MessageStream::new_with_options(bytes, options)? {
            let m = m?;
            match m.channel.topic.as_str() {
                "/events" => {
                    let v: Value = serde_json::from_slice(&m.data).map_err(json("an /events message"))?;
                    if v["source"] == "recorder" {
                        let event: Value = match v["detail"].as_str() {
                            Some(text) => serde_json::from_str(text).map_err(json("an event's detail"))?,
                            None => v["event"].clone(),
                        };
                        if event["kind"] == "states_skipped" {
                            let n = |k: &str| {
                                event[k]
                                    .as_u64()
                                    .ok_or(ReplayError::Missing("a states_skipped event without its ticks"))
                            };
                            let events = event["events"].as_u64().unwrap_or(0);
                            gaps.push(Gap {
                                from_tick: n("from_tick")?,
                                to_tick: n("to_tick")?,
                                states: n("states")?,
                                events,
                            });
                        }
                    } else if v["source"] == "sim" {
                        let event: Value = match v["detail"].as_str() {
                            Some(text) => serde_json::from_str(text).map_err(json("an event's detail"))?,
                            None => v["event"].clone(),
                        };
                        if STEP_KINDS.contains(&event["kind"].as_str().unwrap_or("")) {
                            let tick = v["tick"].as_u64().ok_or(ReplayError::Missing("an event without a tick"))?;
                            step_events.entry(tick).or_default().push(event.to_string());
                        }
                    } else {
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
                    states.insert(tick, (v["vehicles"].clone(), v["exact"].as_bool().unwrap_or(true)));
                }
                _ => {}
            }
        }
        Ok(Recording { spec, metadata, commands, states, gaps, step_events })
    }

    /// Runs the spec and the commands through the core up to the last
    /// recorded state, comparing every recorded state on the way.
    pub fn replay(&self) -> Result<Outcome, ReplayError> {
        let last = self.states.keys().next_back().copied().unwrap_or(0);
        self.simulate(last, |_, _, _| Ok(()))
    }

    /// The world as the session started, and its rate.
    fn start(&self) -> Result<(World, f64), ReplayError> {
        start(&self.spec)
    }

    /// Runs the spec and the commands through the core up to tick `until`,
    /// comparing every recorded state, and calls `each` after every step
    /// with the world, the session's rate then, and whether the commands
    /// of that tick changed the obstacles.
    fn simulate(
        &self,
        until: u64,
        mut each: impl FnMut(&World, f64, bool) -> Result<(), ReplayError>,
    ) -> Result<Outcome, ReplayError> {
        let (mut world, mut rate) = self.start()?;
        let mut commands = self.commands.iter().map(|c| (c.tick, &c.event)).peekable();
        let mut outcome = Outcome { ticks: 0, states_compared: 0, first_mismatch: None };
        step_through(&mut world, &mut rate, &mut commands, until, |world, rate, obstacles_changed| {
            outcome.ticks += 1;
            if let Some((recorded, is_exact)) = self.states.get(&world.tick()) {
                outcome.states_compared += 1;
                if !same_state(recorded, world, *is_exact) && outcome.first_mismatch.is_none() {
                    outcome.first_mismatch = Some(world.tick());
                }
            }
            each(world, rate, obstacles_changed)
        })?;
        Ok(outcome)
    }

    /// The complete file: every message of the original, as it was, and
    /// in each gap the states the writer skipped, computed again and
    /// encoded as the writer would have (the same channels, log times and
    /// scene). Refused when a recorded state does not replay exactly, or
    /// when a gap's ticks do not add up to what it tells.
    pub fn fill(&self, original: &[u8]) -> Result<(Vec<u8>, Filled), ReplayError> {
        let number = |key: &str| self.metadata.get(key).and_then(|v| v.parse::<f64>().ok());
        // Files from before the writer said its rate: the gap's states
        // are evenly spaced over its ticks.
        let state_rate = number("state_rate_hz");
        let scene_refresh = std::time::Duration::from_secs_f64(
            number("scene_refresh_s").filter(|s| s.is_finite() && *s >= 0.0).unwrap_or(5.0),
        );
        let scene_forces = self.metadata.get("scene_forces").is_some_and(|v| v == "true");
        let session = self.metadata.get("session").and_then(|v| v.parse().ok()).unwrap_or(0);
        let start_ns = self
            .metadata
            .get("start_ns")
            .and_then(|v| v.parse().ok())
            .ok_or(ReplayError::Missing("the session metadata has no start_ns"))?;
        let until =
            self.gaps.iter().map(|g| g.to_tick).chain(self.states.keys().next_back().copied()).max().unwrap_or(0);

        let start = StartInfo::for_world(&self.start()?.0, session, None, String::new(), start_ns);
        let mut encoder = Encoder::new(&start, scene_refresh, scene_forces);
        let mut found = vec![0u64; self.gaps.len()];
        let mut found_events = vec![0u64; self.gaps.len()];
        let mut gap = 0;
        // The new messages, in time order.
        let mut added: Vec<(u64, Channel, Vec<u8>)> = Vec::new();
        let outcome = self.simulate(until, |world, rate, obstacles_changed| {
            if obstacles_changed {
                encoder.set_obstacles(wire::obstacle_list(world.obstacles()));
            }
            let tick = world.tick();
            while gap < self.gaps.len() && self.gaps[gap].to_tick < tick {
                gap += 1;
            }
            let g = self.gaps.get(gap).filter(|g| g.from_tick <= tick);
            // The step's events the gap skipped: those the file lacks at
            // this tick, written before the state, as the session did.
            if g.is_some_and(|g| g.events > 0) && !world.events().is_empty() {
                let mut recorded = self.step_events.get(&tick).cloned().unwrap_or_default();
                for e in world.events() {
                    let event = EventWire::from_step(e);
                    let text = serde_json::to_value(&event).expect("events serialise").to_string();
                    if let Some(i) = recorded.iter().position(|r| *r == text) {
                        recorded.swap_remove(i);
                        continue;
                    }
                    found_events[gap] += 1;
                    let msg = EventMessage { seq: 0, tick, sim_time: world.time(), source: "sim", event };
                    encoder.event(&msg, |c, t, data| {
                        added.push((t, c, data.to_vec()));
                        Ok::<(), ReplayError>(())
                    })?;
                }
            }
            let skipped = g.is_some_and(|g| !self.states.contains_key(&tick) && g.skipped(tick, rate, state_rate));
            let due = skipped || self.states.contains_key(&tick);
            if !due {
                return Ok(());
            }
            let frame = StateFrame::capture(session, world, 0, false, true);
            if skipped {
                found[gap] += 1;
                encoder.state(&frame, |c, t, data| {
                    added.push((t, c, data.to_vec()));
                    Ok::<(), ReplayError>(())
                })
            } else {
                // Written: only the scene's bookkeeping moves on.
                encoder.state(&frame, |_, _, _| Ok::<(), ReplayError>(()))
            }
        })?;
        if let Some(t) = outcome.first_mismatch {
            return Err(ReplayError::Mismatch(t));
        }
        for ((g, found), found_events) in self.gaps.iter().zip(found).zip(found_events) {
            g.check(found, found_events)?;
        }
        let (bytes, copied) = merge(original, &self.metadata, self.gaps.len(), &added)?;
        let filled = Filled {
            replay: outcome,
            gaps: self.gaps.len(),
            states: self.gaps.iter().map(|g| g.states).sum(),
            events: self.gaps.iter().map(|g| g.events).sum(),
            copied,
            added: added.len() as u64,
        };
        Ok((bytes, filled))
    }
}

/// Writes the original's messages and the added ones (in time order)
/// into a new file, the added before an original at the same log time.
/// Channels keep the original's schemas; a channel the original never
/// used gets today's. Returns the file and how many messages were copied.
fn merge(
    original: &[u8],
    metadata: &BTreeMap<String, String>,
    gaps: usize,
    added: &[(u64, Channel, Vec<u8>)],
) -> Result<(Vec<u8>, u64), ReplayError> {
    let options = enum_set!(mcap::read::Options::IgnoreEndMagic);
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .chunk_size(Some(256 << 10))
        .library(format!("formation {} (replay --fill)", env!("CARGO_PKG_VERSION")))
        .create(std::io::Cursor::new(Vec::new()))?;
    let mut meta = metadata.clone();
    meta.insert("filled_gaps".to_string(), gaps.to_string());
    meta.insert("filled_states".to_string(), added.iter().filter(|a| a.1 == Channel::Vehicles).count().to_string());
    meta.insert("filled_events".to_string(), added.iter().filter(|a| a.1 == Channel::Events).count().to_string());
    w.write_metadata(&mcap::records::Metadata { name: "session".into(), metadata: meta })?;
    // The original's channels, by topic, with the id each gets here.
    let mut ids: BTreeMap<String, u16> = BTreeMap::new();
    let none = BTreeMap::new();
    let mut channel = |w: &mut mcap::Writer<std::io::Cursor<Vec<u8>>>,
                       c: Option<&mcap::Channel>,
                       topic: &str|
     -> Result<u16, ReplayError> {
        if let Some(id) = ids.get(topic) {
            return Ok(*id);
        }
        let id = match c {
            Some(c) => {
                let schema = match &c.schema {
                    Some(s) => w.add_schema(&s.name, &s.encoding, &s.data)?,
                    None => 0,
                };
                w.add_channel(schema, &c.topic, &c.message_encoding, &c.metadata)?
            }
            None => {
                let ours =
                    Channel::ALL.into_iter().find(|c| c.topic() == topic).expect("added messages are on our channels");
                let (name, data) = ours.schema();
                let schema = w.add_schema(name, "jsonschema", data)?;
                w.add_channel(schema, topic, "json", &none)?
            }
        };
        ids.insert(topic.to_string(), id);
        Ok(id)
    };
    let mut next = added.iter().peekable();
    let mut copied = 0u64;
    // Channels as the original has them, so that an added message on a
    // channel not yet seen in the original's order still gets its schema.
    let mut seen: BTreeMap<String, std::sync::Arc<mcap::Channel>> = BTreeMap::new();
    for m in mcap::MessageStream::new_with_options(original, options)? {
        let m = m?;
        seen.entry(m.channel.topic.clone()).or_insert_with(|| m.channel.clone());
    }
    for m in mcap::MessageStream::new_with_options(original, options)? {
        let m = m?;
        while let Some((t, c, data)) = next.next_if(|a| a.0 <= m.log_time) {
            let id = channel(&mut w, seen.get(c.topic()).map(|c| &**c), c.topic())?;
            w.write_to_known_channel(
                &mcap::records::MessageHeader { channel_id: id, sequence: 0, log_time: *t, publish_time: *t },
                data,
            )?;
        }
        let id = channel(&mut w, Some(&m.channel), &m.channel.topic)?;
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: id,
                sequence: m.sequence,
                log_time: m.log_time,
                publish_time: m.publish_time,
            },
            &m.data,
        )?;
        copied += 1;
    }
    for (t, c, data) in next {
        let id = channel(&mut w, seen.get(c.topic()).map(|c| &**c), c.topic())?;
        w.write_to_known_channel(
            &mcap::records::MessageHeader { channel_id: id, sequence: 0, log_time: *t, publish_time: *t },
            data,
        )?;
    }
    w.finish()?;
    Ok((w.into_inner().into_inner(), copied))
}

/// The world a logged session started as, and its rate: its complete
/// spec (as a recording's metadata or a cluster's log holds it) through
/// the core.
pub fn start(spec: &SessionSpec) -> Result<(World, f64), ReplayError> {
    let mut spec = spec.clone();
    // The logged spec is complete; the preset it came from is not needed.
    spec.preset = None;
    let rate = spec.rate_hz.ok_or(ReplayError::Missing("the logged spec has no rate"))?;
    let mut ws = wire::spec_from_wire(&spec, wire::empty_spec());
    ws.params.dt = 1.0 / rate;
    Ok((World::new(ws).map_err(|e| ReplayError::Spec(e.to_string()))?, rate))
}

/// Steps `world` up to tick `until`, applying each logged command
/// (`(tick, event)`, ticks ascending) before the step that first shows
/// it, as the session did; calls `each` after every step with the world,
/// the rate then, and whether that tick's commands changed the obstacles.
/// Commands for later ticks are left in `commands`.
pub fn step_through<'a>(
    world: &mut World,
    rate: &mut f64,
    commands: &mut std::iter::Peekable<impl Iterator<Item = (u64, &'a Value)>>,
    until: u64,
    mut each: impl FnMut(&World, f64, bool) -> Result<(), ReplayError>,
) -> Result<(), ReplayError> {
    while world.tick() < until {
        let next = world.tick() + 1;
        let mut obstacles_changed = false;
        while let Some((tick, event)) = commands.next_if(|(t, _)| *t <= next) {
            apply(world, rate, event).map_err(|message| ReplayError::Command { tick, message })?;
            obstacles_changed |= event["kind"].as_str().is_some_and(|k| k.starts_with("obstacle_"));
        }
        world.step();
        each(world, *rate, obstacles_changed)?;
    }
    Ok(())
}

/// The kinds of the events a step reports.
const STEP_KINDS: [&str; 4] = ["contact", "vehicle_faulted", "leader_arrived", "teleop_timed_out"];

/// Applies one logged command to the world, as the session did. `rate`
/// is the session's step rate, which it changes only when it differs.
/// A recording's replay and a cluster's restore both use it.
pub fn apply(world: &mut World, rate: &mut f64, e: &Value) -> Result<(), String> {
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
            world
                .remove_obstacle(ObstacleId(e["id"].as_u64().ok_or("obstacle_removed without an id")?))
                .map_err(err)?;
        }
        "leader_mode" => {
            let mode: LeaderModeWire = serde_json::from_value(e["mode"].clone()).map_err(err)?;
            world.set_leader_mode(mode.to_core()).map_err(err)?;
        }
        "settings" => {
            let patch: crate::wire::SessionPatch = serde_json::from_value(e["patch"].clone()).map_err(err)?;
            crate::wire::apply_settings(world, rate, &patch)?;
        }
        "failure_commanded" => {
            let vehicle = e["vehicle"].as_u64().ok_or("failure_commanded without a vehicle")? as usize;
            crate::wire::apply_failure(world, vehicle, e["failure"].as_str())?;
        }
        // Pause, resume and advance change when steps happen, not what they do.
        _ => {}
    }
    Ok(())
}

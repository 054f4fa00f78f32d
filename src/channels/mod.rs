//! A session as Foxglove's channels: the topics, their message types and
//! embedded schemas, and [`Encoder`], which turns each state and event
//! into the messages of every channel, for one recording (written to
//! MCAP). The live Foxglove WebSocket encodes the same messages once per
//! state for all its connections ([`live`]); a live view and its
//! recording look alike.
//!
//! - `schemas`: the topics, our own message types, the embedded schemas.
//! - `foxglove`: the Foxglove message types we write.
//! - `scene`, `json`: the hand-written per-state `/scene` and `/tf`.
//! - `vehicles`: the hand-written `/vehicles` and `/metrics`, in the digits they need.
//! - `live`: each state's messages shared by the live Foxglove connections.
//! - `frame`: our WebSocket's `state` message, by hand with the same helpers.

pub mod foxglove;
mod frame;
mod json;
pub mod live;
mod scene;
mod scene_links;
pub mod schemas;
mod vehicles;

pub use frame::state_message;
pub use schemas::{schemas, Channel, TOPICS};
pub use vehicles::{states_json, DERIVED_DECIMALS, EXACT_EVERY_S, STATE_DECIMALS};

use std::time::Duration;

use serde::Serialize;

use crate::wire::{EventMessage, EventWire, LeaderModeWire, ObstacleWire, StateFrame};
use foxglove::{Log, Pose, PoseInFrame, Time, FRAME};
use schemas::EventRecordMessage;

/// What a stream of a session's channels starts from.
#[derive(Debug, Clone)]
pub struct StartInfo {
    pub session: u64,
    pub name: Option<String>,
    /// The session's complete spec, as JSON, stored as metadata.
    pub spec_json: String,
    /// Wall-clock start, nanoseconds since the Unix epoch: log times are
    /// this plus the sim time.
    pub start_ns: u64,
    pub obstacles: Vec<ObstacleWire>,
    /// `(from, to)` pairs of the formation's neighbour links.
    pub links: Vec<(usize, usize)>,
    pub body_radius: f64,
    /// How far each handle point is ahead of its axle.
    pub handle_distance: f64,
    pub vehicles: usize,
    /// The session and tick a fork started from.
    pub origin: Option<crate::wire::ForkOrigin>,
}

impl StartInfo {
    /// What a stream of `world` starts from.
    pub fn for_world(
        world: &formation_core::World,
        session: u64,
        name: Option<String>,
        spec_json: String,
        start_ns: u64,
    ) -> Self {
        let links = (0..world.len())
            .flat_map(|i| world.formation().spec().vehicles[i].neighbours.iter().map(move |n| (i, n.index)))
            .collect();
        StartInfo {
            session,
            name,
            spec_json,
            start_ns,
            obstacles: crate::wire::obstacle_list(world.obstacles()),
            links,
            body_radius: world.params().vehicle.body_radius,
            handle_distance: world.params().vehicle.handle_distance,
            vehicles: world.len(),
            origin: None,
        }
    }
}

/// Turns one stream's states and events into channel messages, keeping
/// what the scene needs between them: the obstacles as they now are, the
/// entities to delete, and when the whole scene was last drawn.
pub struct Encoder {
    session: u64,
    start_ns: u64,
    last_log_time: u64,
    drawing: scene::Drawing,
    obstacles: Vec<ObstacleWire>,
    /// The sim time at which the whole scene was last written.
    obstacles_sent: Option<f64>,
    /// The sim time of the last `/vehicles` with the state exactly.
    exact_sent: Option<f64>,
    /// Scene entities to delete with the next state (removed obstacles).
    deletions: Vec<String>,
    path_sent: Option<LeaderModeWire>,
    /// Each vehicle's status as last drawn (its colour); empty until the
    /// scene is first drawn.
    drawn_status: Vec<&'static str>,
    /// The vehicles to draw with this state (reused).
    draw: Vec<usize>,
    scene_refresh: Duration,
    /// The channels to encode; the others are skipped (their state is
    /// still kept). All of them unless set.
    pub wanted: [bool; TOPICS.len()],
    /// Reused for each message.
    buf: Vec<u8>,
}

impl Encoder {
    /// An encoder that draws the whole scene again every `scene_refresh`
    /// of sim time, and each vehicle's control as an arrow if `forces`.
    pub fn new(start: &StartInfo, scene_refresh: Duration, forces: bool) -> Self {
        Encoder {
            session: start.session,
            start_ns: start.start_ns,
            last_log_time: 0,
            drawing: scene::Drawing::new(
                start.body_radius,
                start.handle_distance,
                start.vehicles,
                &start.links,
                forces,
            ),
            drawn_status: Vec::new(),
            draw: Vec::new(),
            obstacles: start.obstacles.clone(),
            obstacles_sent: None,
            exact_sent: None,
            deletions: Vec::new(),
            path_sent: None,
            scene_refresh,
            wanted: [true; TOPICS.len()],
            buf: Vec::with_capacity(16 << 10),
        }
    }

    /// The obstacles as the stream has them now.
    pub fn set_obstacles(&mut self, obstacles: Vec<ObstacleWire>) {
        for gone in self.obstacles.iter().filter(|o| !obstacles.iter().any(|n| n.id() == o.id())) {
            self.deletions.push(scene::obstacle_entity_id(gone.id().unwrap_or(0)));
        }
        self.obstacles = obstacles;
        self.obstacles_sent = None;
    }

    /// Draws the whole scene (obstacles, the leader's path) with the next
    /// state: for a new viewer of `/scene`.
    pub fn redraw(&mut self) {
        self.obstacles_sent = None;
        self.exact_sent = None;
        self.path_sent = None;
        self.drawn_status.clear();
    }

    /// The session's wall-clock start plus `sim_time`; never earlier than
    /// the last, so that a stream is in time order.
    pub fn log_time(&mut self, sim_time: f64) -> u64 {
        let t = self.start_ns.saturating_add((sim_time.max(0.0) * 1e9) as u64).max(self.last_log_time);
        self.last_log_time = t;
        t
    }

    fn put<T: Serialize, E>(
        &mut self,
        channel: Channel,
        log_time: u64,
        msg: &T,
        emit: &mut impl FnMut(Channel, u64, &[u8]) -> Result<(), E>,
    ) -> Result<(), E> {
        self.put_with(
            channel,
            log_time,
            |buf, _| serde_json::to_writer(buf, msg).expect("channel messages serialise"),
            emit,
        )
    }

    fn put_with<E>(
        &mut self,
        channel: Channel,
        log_time: u64,
        write: impl FnOnce(&mut Vec<u8>, &Self),
        emit: &mut impl FnMut(Channel, u64, &[u8]) -> Result<(), E>,
    ) -> Result<(), E> {
        if !self.wanted[channel as usize] {
            return Ok(());
        }
        let mut buf = std::mem::take(&mut self.buf);
        buf.clear();
        write(&mut buf, self);
        let out = emit(channel, log_time, &buf);
        self.buf = buf;
        out
    }

    /// `/events` and `/events/log` for an event; obstacle events also keep
    /// the scene's obstacles up to date (drawn with the next state).
    pub fn event<E>(
        &mut self,
        e: &EventMessage,
        mut emit: impl FnMut(Channel, u64, &[u8]) -> Result<(), E>,
    ) -> Result<(), E> {
        self.track_obstacles(&e.event);
        if let EventWire::Seeked { .. } = e.event {
            // Back in sim time, on in log time: a player's timeline stays in
            // order, and what follows the seek follows it.
            self.start_ns = self.last_log_time.saturating_sub((e.sim_time.max(0.0) * 1e9) as u64);
        }
        let log_time = self.log_time(e.sim_time);
        if !self.wanted[Channel::Events as usize] && !self.wanted[Channel::Log as usize] {
            return Ok(());
        }
        let (events, log) = event_messages(self.session, log_time, e);
        self.put(Channel::Events, log_time, &events, &mut emit)?;
        self.put(Channel::Log, log_time, &log, &mut emit)
    }

    fn track_obstacles(&mut self, event: &EventWire) {
        match event {
            EventWire::ObstacleAdded { obstacle } => self.obstacles.push(obstacle.clone()),
            EventWire::ObstacleReplaced { obstacle } | EventWire::ObstacleMoved { obstacle } => {
                if let Some(o) = self.obstacles.iter_mut().find(|o| o.id() == obstacle.id()) {
                    *o = obstacle.clone();
                }
            }
            EventWire::ObstacleRemoved { id } => {
                self.obstacles.retain(|o| o.id() != Some(*id));
                self.deletions.push(scene::obstacle_entity_id(*id));
            }
            EventWire::Seeked { obstacles, .. } => {
                for gone in self.obstacles.iter().filter_map(ObstacleWire::id) {
                    if !obstacles.iter().any(|o| o.id() == Some(gone)) {
                        self.deletions.push(scene::obstacle_entity_id(gone));
                    }
                }
                self.obstacles.clone_from(obstacles);
            }
            _ => return,
        }
        self.obstacles_sent = None;
    }

    /// The messages of one state: `/tf`, `/scene`, `/vehicles`, `/leader`
    /// and `/metrics`, all at the same log time.
    pub fn state<E>(
        &mut self,
        t: &StateFrame,
        mut emit: impl FnMut(Channel, u64, &[u8]) -> Result<(), E>,
    ) -> Result<(), E> {
        let log_time = self.log_time(t.sim_time);
        let stamp = Time::from_nanos(log_time);
        // The whole scene (obstacles, path) again every `scene_refresh` of
        // sim time, so that a player seeking anywhere finds all of it
        // within that much before.
        let refresh = self.scene_refresh.as_secs_f64();
        let obstacles_due = self.obstacles_sent.is_none_or(|at| t.sim_time - at >= refresh || t.sim_time < at);
        let path_changed = obstacles_due || self.path_sent.as_ref() != Some(&t.leader.mode);
        let forces = t.forces.as_deref().unwrap_or_default();
        // The frames first: the leader's and each vehicle's, which the
        // scene's entities are locked to and a 3D view can follow.
        let l = t.leader.position;
        let yaw = t.leader.heading;
        self.put_with(
            Channel::Tf,
            log_time,
            |buf, me| scene::write_tf(buf, &me.drawing, stamp, l, yaw, &t.vehicles),
            &mut emit,
        )?;
        // Deletions not sent are dropped: a viewer that takes `/scene`
        // again is drawn the whole scene.
        let deletions = std::mem::take(&mut self.deletions);
        if self.wanted[Channel::Scene as usize] {
            // Vehicles are drawn with the whole scene, and when their
            // status (colour) changes; `/tf` moves them in between.
            let mut draw = std::mem::take(&mut self.draw);
            draw.clear();
            if obstacles_due || self.drawn_status.len() != t.vehicles.len() {
                draw.extend(0..t.vehicles.len());
                self.drawn_status = t.vehicles.iter().map(|v| v.status).collect();
            } else {
                for (i, (v, drawn)) in t.vehicles.iter().zip(&mut self.drawn_status).enumerate() {
                    if v.status != *drawn {
                        *drawn = v.status;
                        draw.push(i);
                    }
                }
            }
            let out = self.put_with(
                Channel::Scene,
                log_time,
                |buf, me| {
                    let state = scene::SceneState {
                        stamp,
                        deletions: &deletions,
                        vehicles: &t.vehicles,
                        forces,
                        draw: &draw,
                        leader: obstacles_due,
                        obstacles: obstacles_due.then_some(&me.obstacles[..]),
                        path: path_changed.then_some(&t.leader.mode),
                        links: t.links.as_deref(),
                        leader_at: t.leader.position,
                    };
                    scene::write_scene(buf, &me.drawing, &state);
                },
                &mut emit,
            );
            self.draw = draw;
            out?;
            if obstacles_due {
                self.obstacles_sent = Some(t.sim_time);
            }
            if path_changed {
                self.path_sent = Some(t.leader.mode.clone());
            }
        }
        // The state exactly once a second of sim time (and first, and
        // after going back in time), to a micrometre in between.
        let is_exact = self.exact_sent.is_none_or(|at| t.sim_time - at >= EXACT_EVERY_S || t.sim_time < at);
        if self.wanted[Channel::Vehicles as usize] && is_exact {
            self.exact_sent = Some(t.sim_time);
        }
        self.put_with(
            Channel::Vehicles,
            log_time,
            |buf, _| vehicles::write_vehicles(buf, t.tick, t.sim_time, &t.vehicles, forces, is_exact),
            &mut emit,
        )?;
        let pose = PoseInFrame { timestamp: stamp, frame_id: FRAME.into(), pose: Pose::planar(l.x, l.y, 0.0, yaw) };
        self.put(Channel::Leader, log_time, &pose, &mut emit)?;
        self.put_with(
            Channel::Metrics,
            log_time,
            |buf, _| vehicles::write_metrics(buf, t.tick, t.sim_time, &t.metrics),
            &mut emit,
        )
    }
}

/// An event's `/events` and `/log` messages, stamped `log_time`.
fn event_messages(session: u64, log_time: u64, e: &EventMessage) -> (EventRecordMessage, Log) {
    let event = serde_json::to_value(&e.event).expect("events serialise");
    let level = match e.event {
        EventWire::SessionFailed { .. } | EventWire::VehicleFaulted { .. } => foxglove::ERROR,
        EventWire::Contact { .. } | EventWire::TeleopTimedOut | EventWire::StatesSkipped { .. } => foxglove::WARNING,
        _ => foxglove::INFO,
    };
    let kind = event.get("kind").and_then(|k| k.as_str()).unwrap_or_default().to_string();
    let message = format!("tick {} ({}): {}", e.tick, e.source, event);
    let record = EventRecordMessage {
        tick: e.tick,
        sim_time: e.sim_time,
        source: e.source.into(),
        kind,
        detail: event.to_string(),
    };
    let log = Log {
        timestamp: Time::from_nanos(log_time),
        level,
        message,
        name: format!("session {session}"),
        file: String::new(),
        line: 0,
    };
    (record, log)
}

/// Leaves out the fields that have no value: players read a field's one
/// type from the schema, and a `null` is not of it.
pub fn strip_nulls(v: &mut serde_json::Value) {
    match v {
        serde_json::Value::Object(o) => {
            o.retain(|_, x| !x.is_null());
            o.values_mut().for_each(strip_nulls);
        }
        serde_json::Value::Array(a) => a.iter_mut().for_each(strip_nulls),
        _ => {}
    }
}

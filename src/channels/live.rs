//! The channels for live Foxglove viewers, encoded once per state and
//! shared. Every connection that sends a state sends the same bytes on
//! each channel, so the first connection to need a channel's message
//! encodes it into the state's [`SharedState`] and the others copy it.
//! What differs between connections is only *which* message of a channel
//! a connection needs, and [`Live`] keeps what decides that:
//!
//! - `/scene` comes in two kinds: *steady* (the links between the handle
//!   points, which change shape with every state) and *whole* (the
//!   obstacles, the leader's path and every vehicle besides). A connection
//!   takes the whole scene when it has drawn none yet, every
//!   [`Live::new`]'s `scene_refresh` of sim time, and when the obstacles,
//!   the leader's path or a vehicle's colour changed since it last drew
//!   one; steady ones in between. Obstacles it drew that are gone are
//!   deleted in a small message just before (shared by the connections
//!   that drew the same obstacles, which is nearly always all of them).
//! - `/vehicles` comes exactly or rounded, as in a recording: exactly
//!   once every [`EXACT_EVERY_S`] of sim time for each connection.
//! - `/tf`, `/leader`, `/metrics`, `/events` and `/log` are one message
//!   each.
//!
//! Log times are the session's wall-clock start plus the sim time, the
//! same for every connection.

use std::sync::OnceLock;
use std::time::Duration;

use super::foxglove::{Pose, PoseInFrame, Time, FRAME};
use super::scene::{self, Drawing, SceneState};
use super::schemas::{Channel, TOPICS};
use super::vehicles::{self, EXACT_EVERY_S};
use super::{event_messages, StartInfo};
use crate::wire::{EventMessage, LeaderModeWire, Obstacles, StateFrame};

/// One state's channel messages for live viewers, each encoded by the
/// first connection that sends it.
#[derive(Debug, Default)]
pub struct SharedState {
    tf: OnceLock<Vec<u8>>,
    /// Rounded, exact.
    vehicles: [OnceLock<Vec<u8>>; 2],
    leader: OnceLock<Vec<u8>>,
    metrics: OnceLock<Vec<u8>>,
    /// Steady, whole.
    scene: [OnceLock<Vec<u8>>; 2],
    /// The obstacles deleted since an earlier state's: that state's count
    /// of changes, and the message (most connections drew the same one).
    deletions: OnceLock<(u64, Vec<u8>)>,
}

/// One event's `/events` and `/log` messages, encoded by the first
/// connection that sends them.
pub type SharedEvent = OnceLock<[Vec<u8>; 2]>;

/// What one connection last drew of the whole scene.
struct Drawn {
    at: f64,
    obstacles: u64,
    ids: Vec<u64>,
    path: LeaderModeWire,
    status: Vec<&'static str>,
}

/// One connection's choice among each state's shared messages.
pub struct Live {
    session: u64,
    start_ns: u64,
    drawing: Drawing,
    scene_refresh: f64,
    drawn: Option<Drawn>,
    /// The sim time of the last exact `/vehicles`.
    exact_sent: Option<f64>,
    /// The channels the connection sends; the others are neither encoded
    /// nor tracked. None until set.
    pub wanted: [bool; TOPICS.len()],
    /// Reused for deletions of the connection's own.
    buf: Vec<u8>,
}

/// Encodes into `cell` once; counts in `encoded` when this call did.
fn once<'a>(cell: &'a OnceLock<Vec<u8>>, encoded: &mut u64, write: impl FnOnce(&mut Vec<u8>)) -> &'a [u8] {
    cell.get_or_init(|| {
        *encoded += 1;
        let mut buf = Vec::with_capacity(4 << 10);
        write(&mut buf);
        buf
    })
}

impl Live {
    pub fn new(start: &StartInfo, scene_refresh: Duration) -> Self {
        Live {
            session: start.session,
            start_ns: start.start_ns,
            drawing: Drawing::new(start.body_radius, start.handle_distance, start.vehicles, &start.links, false),
            scene_refresh: scene_refresh.as_secs_f64(),
            drawn: None,
            exact_sent: None,
            wanted: [false; TOPICS.len()],
            buf: Vec::new(),
        }
    }

    /// The whole scene and an exact `/vehicles` with the next state: for
    /// a new viewer of `/scene`.
    pub fn redraw(&mut self) {
        self.drawn = None;
        self.exact_sent = None;
    }

    /// The session's wall-clock start plus `sim_time`.
    pub fn log_time(&self, sim_time: f64) -> u64 {
        self.start_ns.saturating_add((sim_time.max(0.0) * 1e9) as u64)
    }

    /// The messages of state `t` (whose obstacles are `obstacles`) on the
    /// wanted channels, taken from `shared` or encoded into it; how many
    /// messages this call encoded.
    pub fn state(
        &mut self,
        t: &StateFrame,
        obstacles: &Obstacles,
        shared: &SharedState,
        mut emit: impl FnMut(Channel, u64, &[u8]),
    ) -> u64 {
        let log_time = self.log_time(t.sim_time);
        let stamp = Time::from_nanos(log_time);
        let forces = t.forces.as_deref().unwrap_or_default();
        let (l, yaw) = (t.leader.position, t.leader.heading);
        let d = &self.drawing;
        let mut encoded = 0;
        if self.wanted[Channel::Tf as usize] {
            let m = once(&shared.tf, &mut encoded, |b| scene::write_tf(b, d, stamp, l, yaw, &t.vehicles));
            emit(Channel::Tf, log_time, m);
        }
        if self.wanted[Channel::Scene as usize] {
            let whole = self.whole_due(t, obstacles);
            if whole {
                if let Some(drawn) = self.drawn.as_ref().filter(|d| d.obstacles != obstacles.changes) {
                    let gone: Vec<String> = drawn
                        .ids
                        .iter()
                        .filter(|id| !obstacles.list.iter().any(|o| o.id() == Some(**id)))
                        .map(|id| scene::obstacle_entity_id(*id))
                        .collect();
                    if !gone.is_empty() {
                        let from = drawn.obstacles;
                        let (shared_from, m) = shared.deletions.get_or_init(|| {
                            encoded += 1;
                            let mut buf = Vec::new();
                            scene::write_deletions(&mut buf, stamp, &gone);
                            (from, buf)
                        });
                        if *shared_from == from {
                            emit(Channel::Scene, log_time, m);
                        } else {
                            self.buf.clear();
                            scene::write_deletions(&mut self.buf, stamp, &gone);
                            encoded += 1;
                            emit(Channel::Scene, log_time, &self.buf);
                        }
                    }
                }
                self.drawn = Some(Drawn {
                    at: t.sim_time,
                    obstacles: obstacles.changes,
                    ids: obstacles.list.iter().filter_map(|o| o.id()).collect(),
                    path: t.leader.mode.clone(),
                    status: t.vehicles.iter().map(|v| v.status).collect(),
                });
            }
            let d = &self.drawing;
            let m = once(&shared.scene[whole as usize], &mut encoded, |b| {
                let all: Vec<usize> = if whole { (0..t.vehicles.len()).collect() } else { Vec::new() };
                let state = SceneState {
                    stamp,
                    deletions: &[],
                    vehicles: &t.vehicles,
                    forces,
                    draw: &all,
                    leader: whole,
                    obstacles: whole.then_some(&obstacles.list[..]),
                    path: whole.then_some(&t.leader.mode),
                    links: t.links.as_deref(),
                    leader_at: t.leader.position,
                };
                scene::write_scene(b, d, &state);
            });
            emit(Channel::Scene, log_time, m);
        }
        if self.wanted[Channel::Vehicles as usize] {
            let exact = self.exact_sent.is_none_or(|at| t.sim_time - at >= EXACT_EVERY_S || t.sim_time < at);
            if exact {
                self.exact_sent = Some(t.sim_time);
            }
            let m = once(&shared.vehicles[exact as usize], &mut encoded, |b| {
                vehicles::write_vehicles(b, t.tick, t.sim_time, &t.vehicles, forces, exact)
            });
            emit(Channel::Vehicles, log_time, m);
        }
        if self.wanted[Channel::Leader as usize] {
            let m = once(&shared.leader, &mut encoded, |b| {
                let pose =
                    PoseInFrame { timestamp: stamp, frame_id: FRAME.into(), pose: Pose::planar(l.x, l.y, 0.0, yaw) };
                serde_json::to_writer(b, &pose).expect("poses serialise");
            });
            emit(Channel::Leader, log_time, m);
        }
        if self.wanted[Channel::Metrics as usize] {
            let m = once(&shared.metrics, &mut encoded, |b| vehicles::write_metrics(b, t.tick, t.sim_time, &t.metrics));
            emit(Channel::Metrics, log_time, m);
        }
        encoded
    }

    /// Whether this connection's `/scene` for `t` must be the whole one.
    fn whole_due(&self, t: &StateFrame, obstacles: &Obstacles) -> bool {
        let Some(d) = &self.drawn else { return true };
        t.sim_time - d.at >= self.scene_refresh
            || t.sim_time < d.at
            || d.obstacles != obstacles.changes
            || d.path != t.leader.mode
            || d.status.len() != t.vehicles.len()
            || d.status.iter().zip(&t.vehicles).any(|(s, v)| *s != v.status)
    }

    /// An event's `/events` and `/log` on the wanted ones, taken from
    /// `shared` or encoded into it; how many messages this call encoded.
    pub fn event(&self, e: &EventMessage, shared: &SharedEvent, mut emit: impl FnMut(Channel, u64, &[u8])) -> u64 {
        let (on_events, on_log) = (self.wanted[Channel::Events as usize], self.wanted[Channel::Log as usize]);
        if !on_events && !on_log {
            return 0;
        }
        let log_time = self.log_time(e.sim_time);
        let mut encoded = 0;
        let [events, log] = shared.get_or_init(|| {
            encoded = 2;
            let (events, log) = event_messages(self.session, log_time, e);
            let serialised = "channel messages serialise";
            [serde_json::to_vec(&events).expect(serialised), serde_json::to_vec(&log).expect(serialised)]
        });
        if on_events {
            emit(Channel::Events, log_time, events);
        }
        if on_log {
            emit(Channel::Log, log_time, log);
        }
        encoded
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::channels::foxglove::SceneUpdate;
    use formation_core::{presets, ObstacleShape, Vec2, World};

    fn all_channels(start: &StartInfo) -> Live {
        let mut l = Live::new(start, Duration::from_secs(5));
        l.wanted = [true; TOPICS.len()];
        l
    }

    /// What `l` sends for the world's state now, by channel, and how many
    /// messages it encoded.
    fn send(l: &mut Live, w: &World, o: &Obstacles, shared: &SharedState) -> (Vec<(Channel, Vec<u8>)>, u64) {
        let f = StateFrame::capture(1, w, 0, false, false);
        let mut out = Vec::new();
        let n = l.state(&f, o, shared, |c, _, m| out.push((c, m.to_vec())));
        (out, n)
    }

    fn scenes(sent: &[(Channel, Vec<u8>)]) -> Vec<SceneUpdate> {
        sent.iter()
            .filter(|(c, _)| *c == Channel::Scene)
            .map(|(_, m)| serde_json::from_slice(m).expect("a foxglove.SceneUpdate"))
            .collect()
    }

    #[test]
    fn connections_share_each_states_messages_and_each_gets_the_scene_it_needs() {
        let mut w = World::new(presets::fig10_passage_looping()).unwrap();
        let start = StartInfo::for_world(&w, 1, None, "{}".into(), 0);
        let (mut a, mut b) = (all_channels(&start), all_channels(&start));
        w.step();
        let o = Obstacles::of(w.obstacles());
        let shared = SharedState::default();
        let (first, n) = send(&mut a, &w, &o, &shared);
        assert_eq!(n, 5, "the first connection encodes each channel's message");
        let (same, n) = send(&mut b, &w, &o, &shared);
        assert_eq!((n, &same), (0, &first), "and the second takes the same bytes");
        let whole = &scenes(&first)[0];
        let drawn = |s: &SceneUpdate, prefix: &str| s.entities.iter().filter(|e| e.id.starts_with(prefix)).count();
        assert_eq!(drawn(whole, "vehicle-"), w.len());
        assert_eq!(drawn(whole, "obstacle-"), w.obstacles().len());

        // The next state: a steady scene, the links only.
        w.step();
        let shared = SharedState::default();
        let (next, n) = send(&mut a, &w, &o, &shared);
        assert_eq!(n, 5);
        let steady = &scenes(&next)[0];
        assert_eq!((drawn(steady, "vehicle-"), drawn(steady, "obstacle-")), (0, 0), "{steady:?}");
        // A newcomer on that state gets the whole scene, encoded for it.
        let mut c = all_channels(&start);
        let (late, n) = send(&mut c, &w, &o, &shared);
        assert_eq!(n, 2, "the whole scene and an exact /vehicles");
        assert_eq!(drawn(&scenes(&late)[0], "vehicle-"), w.len());

        // An obstacle removed: the whole scene again, after its deletion,
        // which both connections share.
        let gone = w.obstacles().iter().next().map(|(id, _)| id).unwrap();
        w.remove_obstacle(gone).unwrap();
        w.step();
        let o2 = Obstacles::of(w.obstacles());
        assert_ne!(o2.changes, o.changes);
        let shared = SharedState::default();
        let (after, _) = send(&mut a, &w, &o2, &shared);
        let (after_b, n) = send(&mut b, &w, &o2, &shared);
        assert_eq!((n, &after_b), (0, &after));
        let s = scenes(&after);
        assert_eq!(s.len(), 2, "the deletion, then the whole scene");
        assert_eq!(s[0].deletions[0].id, format!("obstacle-{}", gone.0));
        assert_eq!(drawn(&s[1], "obstacle-"), w.obstacles().len());
        assert_eq!(drawn(&s[1], "vehicle-"), w.len());

        // One added: drawn in the whole scene, and nothing deleted.
        let id = w.obstacles().next_free_id();
        w.add_obstacle(id, ObstacleShape::Circle { center: Vec2::new(30.0, 30.0), radius: 1.0 }).unwrap();
        w.step();
        let (added, _) = send(&mut a, &w, &Obstacles::of(w.obstacles()), &SharedState::default());
        let s = scenes(&added);
        assert_eq!(s.len(), 1);
        assert!(s[0].entities.iter().any(|e| e.id == format!("obstacle-{}", id.0)));
    }
}

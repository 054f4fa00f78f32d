//! What a recorded state looks like: `/scene` (`foxglove.SceneUpdate`) and
//! `/vehicles`, written as JSON into a buffer. The parts that change with
//! every state (positions, headings) are written number by number; the
//! parts that do not (sizes, colours, keys) are cut from the typed structs'
//! serde output once per recording. Obstacles and the leader's path change
//! rarely and go through serde whole.

use super::foxglove::{
    self, ArrowPrimitive, Color, CubePrimitive, CylinderPrimitive, LinePrimitive, Point3, Pose, SceneEntity,
    SceneEntityDeletion, SpherePrimitive, TextPrimitive, Time, Vector3, LINE_LIST, LINE_LOOP, LINE_STRIP,
    POSITION_DECIMALS,
};
use super::json::{fixed, planar_pose, raw, tail_after_pose, time, yaw_quaternion};
use crate::wire::{ForcesOut, LeaderModeWire, LinkOut, ObstacleWire, VehicleOut, V2};

const BLUE: Color = Color { r: 0.2, g: 0.5, b: 0.95, a: 1.0 };
const RED: Color = Color { r: 0.9, g: 0.2, b: 0.2, a: 1.0 };
const WHITE: Color = Color { r: 1.0, g: 1.0, b: 1.0, a: 1.0 };
const YELLOW: Color = Color { r: 1.0, g: 0.85, b: 0.2, a: 1.0 };
const GREEN: Color = Color { r: 0.3, g: 0.85, b: 0.4, a: 1.0 };
const ORANGE: Color = Color { r: 1.0, g: 0.55, b: 0.1, a: 1.0 };
const GREY: Color = Color { r: 0.6, g: 0.6, b: 0.6, a: 0.8 };
const OBSTACLE: Color = Color { r: 0.55, g: 0.45, b: 0.4, a: 1.0 };

/// Heights above the ground plane, as written.
const Z_BODY: &str = "0.1";
const Z_ARROW: &str = "0.25";
const Z_HANDLE: &str = "0.25";
const Z_LABEL: &str = "0.5";
const Z_FORCE: &str = "0.3";
const Z_LEADER: &str = "0.2";
const Z_LINK: f64 = 0.05;
/// `foxglove.SceneEntityDeletion.type`: delete the entity with this id.
const DELETE_MATCHING_ID: u8 = 0;

/// The constant parts of one recording's per-state entities.
pub struct Drawing {
    /// How far the handle point is ahead of the axle.
    handle_distance: f64,
    body_ok: String,
    body_faulted: String,
    heading: String,
    handle: String,
    /// One per vehicle: its number.
    labels: Vec<String>,
    leader: String,
    /// Whether the formation has links to draw.
    has_links: bool,
    /// The links' line around its points (the indices are in the tail).
    links_head: String,
    links_tail: String,
    /// The links' lines while they are modelled.
    link_lines: super::scene_links::Lines,
    forces: bool,
    /// One per vehicle: its frame's name in `/tf`.
    frames: Vec<String>,
}

fn planar0() -> Pose {
    Pose::planar(0.0, 0.0, 0.0, 0.0)
}

impl Drawing {
    pub fn new(
        body_radius: f64,
        handle_distance: f64,
        vehicles: usize,
        links: &[(usize, usize)],
        forces: bool,
    ) -> Self {
        let r = body_radius.max(0.05);
        let pose = planar0();
        let body = |color| CylinderPrimitive {
            pose,
            size: Vector3 { x: foxglove::short(2.0 * r), y: foxglove::short(2.0 * r), z: 0.2 },
            bottom_scale: 1.0,
            top_scale: 1.0,
            color,
        };
        let heading = ArrowPrimitive {
            pose,
            shaft_length: 1.5 * r,
            shaft_diameter: 0.15 * r,
            head_length: 0.6 * r,
            head_diameter: 0.4 * r,
            color: WHITE,
        };
        let handle = SpherePrimitive { pose, size: Vector3 { x: 0.3 * r, y: 0.3 * r, z: 0.3 * r }, color: YELLOW };
        let label = |i: usize| TextPrimitive {
            pose,
            billboard: true,
            font_size: 12.0,
            scale_invariant: true,
            color: WHITE,
            text: format!("{i}"),
        };
        let leader =
            CubePrimitive { pose, size: Vector3 { x: 1.2 * r.max(0.5), y: 1.2 * r.max(0.5), z: 0.4 }, color: ORANGE };
        // The links' line: the points are the handles, written per state,
        // and the pairs are indices into them.
        let indices = links.iter().flat_map(|&(a, b)| [a as u32, b as u32]).collect();
        let links_line = LinePrimitive {
            kind: LINE_LIST,
            pose,
            thickness: 0.05,
            scale_invariant: false,
            points: Vec::new(),
            color: GREY,
            colors: Vec::new(),
            indices,
        };
        let line_json = serde_json::to_string(&links_line).expect("lines serialise");
        let (head, links_tail) = line_json.split_once("\"points\":[]").expect("an empty points array");
        let links_head = format!("{head}\"points\":");
        Drawing {
            handle_distance,
            body_ok: tail_after_pose(&body(BLUE), &pose),
            body_faulted: tail_after_pose(&body(RED), &pose),
            heading: tail_after_pose(&heading, &pose),
            handle: tail_after_pose(&handle, &pose),
            labels: (0..vehicles).map(|i| tail_after_pose(&label(i), &pose)).collect(),
            leader: tail_after_pose(&leader, &pose),
            has_links: !links.is_empty(),
            links_head,
            links_tail: links_tail.to_string(),
            link_lines: super::scene_links::Lines::new(),
            forces,
            frames: (0..vehicles).map(vehicle_frame).collect(),
        }
    }
}

/// The start of an entity, up to and without its primitive arrays.
fn entity_head(out: &mut Vec<u8>, stamp: Time, id: &str) {
    entity_head_in(out, stamp, id, foxglove::FRAME, false);
}

/// … in `frame`; a frame-locked entity moves with its frame as `/tf`
/// moves it, so it need not be sent again.
fn entity_head_in(out: &mut Vec<u8>, stamp: Time, id: &str, frame: &str, locked: bool) {
    raw(out, "{\"timestamp\":");
    time(out, stamp);
    raw(out, ",\"frame_id\":\"");
    raw(out, frame);
    raw(out, "\",\"id\":\"");
    raw(out, id);
    raw(out, "\",\"lifetime\":{\"sec\":0,\"nsec\":0},\"frame_locked\":");
    raw(out, if locked { "true" } else { "false" });
    raw(out, ",\"metadata\":[]");
}

/// Writes the primitive arrays of an entity in their schema order; `fill`
/// writes the items of one array, given its name.
fn entity_arrays(out: &mut Vec<u8>, mut fill: impl FnMut(&mut Vec<u8>, &str)) {
    for name in ["arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"] {
        raw(out, ",\"");
        raw(out, name);
        raw(out, "\":[");
        fill(out, name);
        out.push(b']');
    }
    out.push(b'}');
}

/// The start of a primitive: its pose, which comes first.
fn primitive(out: &mut Vec<u8>, x: f64, y: f64, z: &str, yaw: f64) {
    raw(out, "{\"pose\":");
    planar_pose(out, x, y, z, yaw);
}

pub(super) fn comma(out: &mut Vec<u8>, first: &mut bool) {
    if !std::mem::take(first) {
        out.push(b',');
    }
}

/// One state's `/scene`. Each vehicle is an entity locked to its own
/// frame in `/tf` (`vehicle-N`), and the leader one locked to `leader`:
/// drawn when the whole scene is and when a vehicle's status changes,
/// and moved by `/tf` in between. What changes shape with every state (the
/// links between handle points, the controls if drawn) is written every
/// time, in the world frame.
pub struct SceneState<'a> {
    pub stamp: Time,
    /// Entities to take out of the scene (removed obstacles), by id.
    pub deletions: &'a [String],
    pub vehicles: &'a [VehicleOut],
    pub forces: &'a [ForcesOut],
    /// The vehicles whose entities to draw, by index.
    pub draw: &'a [usize],
    /// Draw the leader's entity.
    pub leader: bool,
    /// Obstacles to draw again, if it is time.
    pub obstacles: Option<&'a [ObstacleWire]>,
    /// The leader's mode, if it changed.
    pub path: Option<&'a LeaderModeWire>,
    /// While links are modelled, their states ([`super::scene_links`]).
    pub links: Option<&'a [LinkOut]>,
    /// Where the leader is (its modelled links start there).
    pub leader_at: V2,
}

pub fn write_scene(out: &mut Vec<u8>, d: &Drawing, s: &SceneState) {
    raw(out, "{\"deletions\":[");
    deletions(out, s.stamp, s.deletions);
    raw(out, "],\"entities\":[");
    let mut first = true;
    for o in s.obstacles.unwrap_or_default() {
        comma(out, &mut first);
        serde_json::to_writer(&mut *out, &obstacle_entity(s.stamp, o)).expect("entities serialise");
    }
    if let Some(mode) = s.path {
        comma(out, &mut first);
        serde_json::to_writer(&mut *out, &path_entity(s.stamp, mode)).expect("entities serialise");
    }
    for &i in s.draw {
        if let Some(v) = s.vehicles.get(i) {
            comma(out, &mut first);
            vehicle_entity(out, d, s.stamp, i, v);
        }
    }
    if s.leader {
        comma(out, &mut first);
        entity_head_in(out, s.stamp, "leader", "leader", true);
        entity_arrays(out, |out, name| {
            if name == "cubes" {
                primitive(out, 0.0, 0.0, Z_LEADER, std::f64::consts::FRAC_PI_4);
                raw(out, &d.leader);
            }
        });
    }
    if d.forces {
        comma(out, &mut first);
        entity_head(out, s.stamp, "controls");
        entity_arrays(out, |out, name| {
            if name == "arrows" {
                let mut first = true;
                for (v, f) in s.vehicles.iter().zip(s.forces) {
                    control_arrow(out, &mut first, v.handle, f.control);
                }
            }
        });
    }
    if d.has_links || s.links.is_some() {
        comma(out, &mut first);
        entity_head(out, s.stamp, "links");
        entity_arrays(out, |out, name| match (name, s.links) {
            ("lines", Some(links)) => {
                super::scene_links::write(out, &d.link_lines, links, s.vehicles, s.leader_at, Z_LINK)
            }
            ("lines", None) => {
                raw(out, &d.links_head);
                out.push(b'[');
                let mut first = true;
                for v in s.vehicles {
                    comma(out, &mut first);
                    point(out, v.handle, Z_LINK);
                }
                out.push(b']');
                raw(out, &d.links_tail);
            }
            _ => {}
        });
    }
    raw(out, "]}");
}

/// A `/scene` that only deletes the entities `ids`.
pub fn write_deletions(out: &mut Vec<u8>, stamp: Time, ids: &[String]) {
    raw(out, "{\"deletions\":[");
    deletions(out, stamp, ids);
    raw(out, "],\"entities\":[]}");
}

/// The items of a `deletions` array.
fn deletions(out: &mut Vec<u8>, stamp: Time, ids: &[String]) {
    let mut first = true;
    for id in ids {
        comma(out, &mut first);
        let d = SceneEntityDeletion { timestamp: stamp, kind: DELETE_MATCHING_ID, id: id.clone() };
        serde_json::to_writer(&mut *out, &d).expect("deletions serialise");
    }
}

pub(super) fn point(out: &mut Vec<u8>, p: V2, z: f64) {
    raw(out, "{\"x\":");
    fixed(out, p.x, POSITION_DECIMALS);
    raw(out, ",\"y\":");
    fixed(out, p.y, POSITION_DECIMALS);
    raw(out, ",\"z\":");
    fixed(out, z, POSITION_DECIMALS);
    out.push(b'}');
}

/// Vehicle `i`'s entity, `vehicle-N` (stable, and the name of its frame in
/// `/tf`), in that frame: body, heading arrow, handle point, number; red
/// when the vehicle is faulted.
fn vehicle_entity(out: &mut Vec<u8>, d: &Drawing, stamp: Time, i: usize, v: &VehicleOut) {
    entity_head_in(out, stamp, &d.frames[i], &d.frames[i], true);
    entity_arrays(out, |out, name| match name {
        "arrows" => {
            primitive(out, 0.0, 0.0, Z_ARROW, 0.0);
            raw(out, &d.heading);
        }
        "spheres" => {
            primitive(out, d.handle_distance, 0.0, Z_HANDLE, 0.0);
            raw(out, &d.handle);
        }
        "cylinders" => {
            primitive(out, 0.0, 0.0, Z_BODY, 0.0);
            raw(out, if v.status == "ok" { &d.body_ok } else { &d.body_faulted });
        }
        "texts" => {
            primitive(out, 0.0, 0.0, Z_LABEL, 0.0);
            raw(out, &d.labels[i]);
        }
        _ => {}
    });
}

/// The control `u` at the handle, four units long per unit of `u`.
fn control_arrow(out: &mut Vec<u8>, first: &mut bool, at: V2, u: V2) {
    let len = u.x.hypot(u.y);
    if !(len > 0.0 && len.is_finite() && at.x.is_finite() && at.y.is_finite()) {
        return;
    }
    comma(out, first);
    primitive(out, at.x, at.y, Z_FORCE, u.y.atan2(u.x));
    raw(out, ",\"shaft_length\":");
    fixed(out, 4.0 * len, POSITION_DECIMALS);
    raw(out, ",\"shaft_diameter\":0.08,\"head_length\":0.3,\"head_diameter\":0.25,\"color\":");
    serde_json::to_writer(&mut *out, &GREEN).expect("colours serialise");
    out.push(b'}');
}

fn line(kind: u8, points: Vec<Point3>, thickness: f64, color: Color) -> LinePrimitive {
    LinePrimitive {
        kind,
        pose: planar0(),
        thickness,
        scale_invariant: false,
        points,
        color,
        colors: Vec::new(),
        indices: Vec::new(),
    }
}

fn point3(p: V2, z: f64) -> Point3 {
    Point3 { x: foxglove::short(p.x), y: foxglove::short(p.y), z }
}

/// An obstacle in its real shape: a disc, a turned box, a polygon's
/// outline or a wall.
/// The scene entity of obstacle `id`.
pub fn obstacle_entity_id(id: u64) -> String {
    format!("obstacle-{id}")
}

pub fn obstacle_entity(stamp: Time, o: &ObstacleWire) -> SceneEntity {
    let mut e = SceneEntity::new(stamp, obstacle_entity_id(o.id().unwrap_or(0)));
    match o {
        ObstacleWire::Circle { center, radius, .. } => e.cylinders.push(CylinderPrimitive {
            pose: Pose::planar(center.x, center.y, 0.5, 0.0),
            size: Vector3 { x: 2.0 * radius, y: 2.0 * radius, z: 1.0 },
            bottom_scale: 1.0,
            top_scale: 1.0,
            color: OBSTACLE,
        }),
        ObstacleWire::Rectangle { center, half_extents, angle, .. } => e.cubes.push(CubePrimitive {
            pose: Pose::planar(center.x, center.y, 0.5, *angle),
            size: Vector3 { x: 2.0 * half_extents.x, y: 2.0 * half_extents.y, z: 1.0 },
            color: OBSTACLE,
        }),
        ObstacleWire::Polygon { vertices, .. } => {
            e.lines.push(line(LINE_LOOP, vertices.iter().map(|&v| point3(v, 0.5)).collect(), 0.3, OBSTACLE))
        }
        ObstacleWire::Polyline { vertices, .. } => {
            e.lines.push(line(LINE_STRIP, vertices.iter().map(|&v| point3(v, 0.5)).collect(), 0.3, OBSTACLE))
        }
    }
    e
}

/// The leader's path (or go-to target) as a line; empty for hold and teleop.
pub fn path_entity(stamp: Time, mode: &LeaderModeWire) -> SceneEntity {
    let mut e = SceneEntity::new(stamp, "leader-path".into());
    match mode {
        LeaderModeWire::Path { waypoints, looping, .. } => {
            let kind = if *looping { LINE_LOOP } else { LINE_STRIP };
            e.lines.push(line(kind, waypoints.iter().map(|&v| point3(v, 0.02)).collect(), 0.1, ORANGE));
        }
        LeaderModeWire::GoTo { target, .. } => e.spheres.push(SpherePrimitive {
            pose: Pose::planar(target.x, target.y, 0.1, 0.0),
            size: Vector3 { x: 0.6, y: 0.6, z: 0.6 },
            color: ORANGE,
        }),
        _ => {}
    }
    e
}

/// The name of vehicle `i`'s frame in `/tf`.
pub fn vehicle_frame(i: usize) -> String {
    format!("vehicle-{i}")
}

/// `/tf` (`foxglove.FrameTransforms`): the leader's frame and each finite
/// vehicle's, in the world, as [`foxglove::FrameTransform::planar`] makes
/// them.
pub fn write_tf(out: &mut Vec<u8>, d: &Drawing, stamp: Time, leader: V2, leader_yaw: f64, vehicles: &[VehicleOut]) {
    fn one(out: &mut Vec<u8>, stamp: Time, child: &str, x: f64, y: f64, yaw: f64) {
        raw(out, "{\"timestamp\":");
        time(out, stamp);
        raw(out, ",\"parent_frame_id\":\"world\",\"child_frame_id\":\"");
        // Frame names are ours: `leader` and `vehicle-N`, nothing to escape.
        raw(out, child);
        raw(out, "\",\"translation\":{\"x\":");
        fixed(out, x, POSITION_DECIMALS);
        raw(out, ",\"y\":");
        fixed(out, y, POSITION_DECIMALS);
        raw(out, ",\"z\":0.0},\"rotation\":");
        yaw_quaternion(out, yaw);
        out.push(b'}');
    }
    raw(out, "{\"transforms\":[");
    one(out, stamp, "leader", leader.x, leader.y, leader_yaw);
    for (v, frame) in vehicles.iter().zip(&d.frames).filter(|(v, _)| v.x.is_finite() && v.y.is_finite()) {
        out.push(b',');
        one(out, stamp, frame, v.x, v.y, v.theta);
    }
    raw(out, "]}");
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::channels::foxglove::SceneUpdate;
    use crate::channels::StartInfo;
    use crate::wire::{LeaderOut, StateFrame};
    use formation_core::{presets, World};

    /// A recorded state's parts, owned, so that a test can spoil them.
    struct Parts {
        vehicles: Vec<VehicleOut>,
        forces: Vec<ForcesOut>,
        leader: LeaderOut,
    }

    fn tick_record(w: &World) -> Parts {
        let f = StateFrame::capture(0, w, 0, false, true);
        Parts { vehicles: f.vehicles, forces: f.forces.unwrap(), leader: f.leader }
    }

    fn running_world() -> World {
        let mut w = World::new(presets::fig10_passage_looping()).unwrap();
        for _ in 0..300 {
            w.step();
        }
        w
    }

    fn pose_value(x: f64, y: f64, z: f64, yaw: f64) -> serde_json::Value {
        serde_json::to_value(Pose::planar(x, y, z, yaw)).unwrap()
    }

    #[test]
    fn the_whole_scene_reads_back_with_every_vehicle_in_its_own_frame() {
        let w = running_world();
        let start = StartInfo::for_world(&w, 1, None, "{}".into(), 0);
        let mut t = tick_record(&w);
        t.vehicles[1].status = "runaway";
        let d = Drawing::new(start.body_radius, start.handle_distance, start.vehicles, &start.links, true);
        let stamp = Time { sec: 12, nsec: 345 };
        let mut out = Vec::new();
        let gone = vec![obstacle_entity_id(99)];
        let all: Vec<usize> = (0..t.vehicles.len()).collect();
        let state = SceneState {
            stamp,
            deletions: &gone,
            vehicles: &t.vehicles,
            forces: &t.forces,
            draw: &all,
            leader: true,
            obstacles: Some(&start.obstacles),
            path: Some(&t.leader.mode),
            links: None,
            leader_at: t.leader.position,
        };
        write_scene(&mut out, &d, &state);
        // Every field of the format, and no other.
        let scene: SceneUpdate = serde_json::from_slice(&out).unwrap();
        assert_eq!(
            scene.deletions,
            [SceneEntityDeletion { timestamp: stamp, kind: DELETE_MATCHING_ID, id: "obstacle-99".into() }]
        );
        let ids: Vec<&str> = scene.entities.iter().map(|e| e.id.as_str()).collect();
        assert_eq!(ids.iter().filter(|i| i.starts_with("obstacle-")).count(), start.obstacles.len());
        let n = t.vehicles.len();
        let mut want: Vec<String> = vec!["leader-path".into()];
        want.extend((0..n).map(vehicle_frame));
        want.extend(["leader".into(), "controls".into(), "links".into()]);
        assert!(ids.ends_with(&want.iter().map(String::as_str).collect::<Vec<_>>()), "{ids:?}");
        assert!(scene.entities.iter().all(|e| e.timestamp == stamp));

        // Each vehicle in its own frame, locked to it: the body at the
        // frame's origin, the handle point ahead of it on its x axis.
        let first = ids.len() - 3 - n;
        for i in 0..n {
            let v = &scene.entities[first + i];
            assert_eq!((v.frame_id.as_str(), v.frame_locked), (vehicle_frame(i).as_str(), true));
            assert_eq!(
                (v.arrows.len(), v.cylinders.len(), v.spheres.len(), v.texts.len()),
                (1, 1, 1, 1),
                "vehicle {i}"
            );
            assert_eq!(serde_json::to_value(v.cylinders[0].pose).unwrap(), pose_value(0.0, 0.0, 0.1, 0.0));
            assert_eq!(v.cylinders[0].color, if i == 1 { RED } else { BLUE });
            assert_eq!(
                serde_json::to_value(v.spheres[0].pose).unwrap(),
                pose_value(start.handle_distance, 0.0, 0.25, 0.0)
            );
            assert_eq!(v.texts[0].text, i.to_string());
        }
        let leader = &scene.entities[ids.len() - 3];
        assert_eq!((leader.frame_id.as_str(), leader.frame_locked, leader.cubes.len()), ("leader", true, 1));

        // The controls, in the world, where the handles are.
        let controls = &scene.entities[ids.len() - 2];
        assert_eq!(controls.frame_id, "world");
        let moving = t.forces.iter().filter(|f| f.control.x.hypot(f.control.y) > 0.0).count();
        assert!(moving > 0);
        assert_eq!(controls.arrows.len(), moving);

        // The links: one point per handle, and a pair of indices per link.
        let links = &scene.entities[ids.len() - 1];
        assert_eq!(links.frame_id, "world");
        let links = &links.lines[0];
        assert_eq!(links.kind, LINE_LIST);
        assert_eq!(links.points.len(), n);
        assert_eq!(
            links.points[3],
            Point3 { x: foxglove::short(t.vehicles[3].handle.x), y: foxglove::short(t.vehicles[3].handle.y), z: 0.05 }
        );
        let pairs: Vec<(usize, usize)> = links.indices.chunks(2).map(|p| (p[0] as usize, p[1] as usize)).collect();
        assert_eq!(pairs, start.links);
        assert!(!pairs.is_empty());
    }

    #[test]
    fn between_whole_scenes_only_what_changes_shape_is_written() {
        let w = running_world();
        let t = tick_record(&w);
        let links = [(0, 1), (1, 2)];
        let d = Drawing::new(0.5, 0.5, t.vehicles.len(), &links, false);
        let mut out = Vec::new();
        let state = SceneState {
            stamp: Time { sec: 1, nsec: 2 },
            deletions: &[],
            vehicles: &t.vehicles,
            forces: &t.forces,
            draw: &[4],
            leader: false,
            obstacles: None,
            path: None,
            links: None,
            leader_at: V2 { x: 0.0, y: 0.0 },
        };
        write_scene(&mut out, &d, &state);
        let scene: SceneUpdate = serde_json::from_slice(&out).unwrap();
        let ids: Vec<&str> = scene.entities.iter().map(|e| e.id.as_str()).collect();
        // Vehicle 4 (say its status changed) and the links; no controls
        // unless asked for.
        assert_eq!(ids, ["vehicle-4", "links"]);
        // Without links, nothing at all.
        let d = Drawing::new(0.5, 0.5, t.vehicles.len(), &[], false);
        let mut out = Vec::new();
        write_scene(&mut out, &d, &SceneState { draw: &[], ..state });
        let scene: SceneUpdate = serde_json::from_slice(&out).unwrap();
        assert!(scene.entities.is_empty() && scene.deletions.is_empty());
    }

    #[test]
    fn frames_read_back_as_frame_transforms_where_the_vehicles_are() {
        use crate::channels::foxglove::{FrameTransform, FrameTransforms};
        let w = running_world();
        let mut t = tick_record(&w);
        t.vehicles[4].x = f64::NAN;
        let d = Drawing::new(0.5, 0.5, t.vehicles.len(), &[], false);
        let stamp = Time { sec: 3, nsec: 4 };
        let mut out = Vec::new();
        write_tf(&mut out, &d, stamp, t.leader.position, 0.7, &t.vehicles);
        let ours: FrameTransforms = serde_json::from_slice(&out).unwrap();
        let mut want =
            vec![FrameTransform::planar(stamp, "leader".into(), t.leader.position.x, t.leader.position.y, 0.7)];
        for (i, v) in t.vehicles.iter().enumerate().filter(|(i, _)| *i != 4) {
            want.push(FrameTransform::planar(stamp, vehicle_frame(i), v.x, v.y, v.theta));
        }
        assert_eq!(ours, FrameTransforms { transforms: want });
    }
}

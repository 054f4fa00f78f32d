//! JSON (what the recorder and the live Foxglove endpoint send) against
//! protobuf (the official Foxglove schemas, as the `foxglove` crate
//! generates them) for the `foxglove.*` channels of a real run: bytes per
//! vehicle-second, raw and in zstd chunks as the recorder closes them, and
//! the encoding cost per recorded state.
//!
//!   cargo run --release -p encoding-compare [-- SECONDS]
//!
//! Our own channels (`/vehicles`, `/metrics`) are JSON either way and are
//! counted in both totals. The protobuf cost is that of building the
//! messages from typed values and encoding them; the JSON cost is that of
//! the encoder the service runs.

use std::time::{Duration, Instant};

use formation_core::{presets, World};
use formation_server::channels::{foxglove as ours, Channel, Encoder, StartInfo};
use formation_server::wire::StateFrame;
use foxglove::messages as pb;
use foxglove::Encode;

fn ts(t: ours::Time) -> Option<pb::Timestamp> {
    Some(pb::Timestamp::new(t.sec, t.nsec))
}
fn v3(v: ours::Vector3) -> Option<pb::Vector3> {
    Some(pb::Vector3 { x: v.x, y: v.y, z: v.z })
}
fn p3(v: &ours::Point3) -> pb::Point3 {
    pb::Point3 { x: v.x, y: v.y, z: v.z }
}
fn color(c: ours::Color) -> Option<pb::Color> {
    Some(pb::Color { r: c.r, g: c.g, b: c.b, a: c.a })
}
fn pose(p: ours::Pose) -> Option<pb::Pose> {
    let q = p.orientation;
    Some(pb::Pose { position: v3(p.position), orientation: Some(pb::Quaternion { x: q.x, y: q.y, z: q.z, w: q.w }) })
}

fn entity(e: &ours::SceneEntity) -> pb::SceneEntity {
    pb::SceneEntity {
        timestamp: ts(e.timestamp),
        frame_id: e.frame_id.clone(),
        id: e.id.clone(),
        lifetime: Some(pb::Duration::new(e.lifetime.sec, e.lifetime.nsec)),
        frame_locked: e.frame_locked,
        metadata: Vec::new(),
        arrows: e
            .arrows
            .iter()
            .map(|a| pb::ArrowPrimitive {
                pose: pose(a.pose),
                shaft_length: a.shaft_length,
                shaft_diameter: a.shaft_diameter,
                head_length: a.head_length,
                head_diameter: a.head_diameter,
                color: color(a.color),
            })
            .collect(),
        cubes: e
            .cubes
            .iter()
            .map(|c| pb::CubePrimitive { pose: pose(c.pose), size: v3(c.size), color: color(c.color) })
            .collect(),
        spheres: e
            .spheres
            .iter()
            .map(|s| pb::SpherePrimitive { pose: pose(s.pose), size: v3(s.size), color: color(s.color) })
            .collect(),
        cylinders: e
            .cylinders
            .iter()
            .map(|c| pb::CylinderPrimitive {
                pose: pose(c.pose),
                size: v3(c.size),
                bottom_scale: c.bottom_scale,
                top_scale: c.top_scale,
                color: color(c.color),
            })
            .collect(),
        lines: e
            .lines
            .iter()
            .map(|l| pb::LinePrimitive {
                r#type: l.kind as i32,
                pose: pose(l.pose),
                thickness: l.thickness,
                scale_invariant: l.scale_invariant,
                points: l.points.iter().map(p3).collect(),
                color: color(l.color),
                colors: Vec::new(),
                indices: l.indices.clone(),
            })
            .collect(),
        triangles: Vec::new(),
        texts: e
            .texts
            .iter()
            .map(|t| pb::TextPrimitive {
                pose: pose(t.pose),
                billboard: t.billboard,
                font_size: t.font_size,
                scale_invariant: t.scale_invariant,
                color: color(t.color),
                text: t.text.clone(),
            })
            .collect(),
        models: Vec::new(),
    }
}

/// The protobuf form of one JSON message of a `foxglove.*` channel, from
/// its typed value.
enum Typed {
    Scene(ours::SceneUpdate),
    Leader(ours::PoseInFrame),
    Tf(ours::FrameTransforms),
}

fn protobuf(t: &Typed, out: &mut Vec<u8>) {
    match t {
        Typed::Scene(s) => pb::SceneUpdate {
            deletions: s
                .deletions
                .iter()
                .map(|d| pb::SceneEntityDeletion {
                    timestamp: ts(d.timestamp),
                    r#type: d.kind as i32,
                    id: d.id.clone(),
                })
                .collect(),
            entities: s.entities.iter().map(entity).collect(),
        }
        .encode(out),
        Typed::Leader(p) => {
            pb::PoseInFrame { timestamp: ts(p.timestamp), frame_id: p.frame_id.clone(), pose: pose(p.pose) }.encode(out)
        }
        Typed::Tf(f) => pb::FrameTransforms {
            transforms: f
                .transforms
                .iter()
                .map(|t| pb::FrameTransform {
                    timestamp: ts(t.timestamp),
                    parent_frame_id: t.parent_frame_id.clone(),
                    child_frame_id: t.child_frame_id.clone(),
                    translation: v3(t.translation),
                    rotation: Some(pb::Quaternion {
                        x: t.rotation.x,
                        y: t.rotation.y,
                        z: t.rotation.z,
                        w: t.rotation.w,
                    }),
                })
                .collect(),
        }
        .encode(out),
    }
    .expect("protobuf encodes into a Vec");
}

#[derive(Default)]
struct Totals {
    raw: u64,
    compressed: u64,
    chunk: Vec<u8>,
}

impl Totals {
    fn add(&mut self, data: &[u8]) {
        self.raw += data.len() as u64;
        self.chunk.extend_from_slice(data);
    }
    /// Closes a chunk as the recorder does (zstd level 1).
    fn close(&mut self) {
        if !self.chunk.is_empty() {
            self.compressed += zstd::bulk::compress(&self.chunk, 1).expect("zstd compresses").len() as u64;
            self.chunk.clear();
        }
    }
}

fn main() {
    let seconds: f64 = std::env::args().nth(1).map_or(600.0, |s| s.parse().expect("SECONDS is a number"));
    let spec = presets::fig10_passage_looping();
    let mut world = World::new(spec).expect("the preset builds");
    let dt = world.params().dt;
    let start = StartInfo::for_world(&world, 1, None, String::new(), 1_797_000_000_000_000_000);
    let mut enc = Encoder::new(&start, Duration::from_secs(5), false);
    // The same, for Foxglove's channels only: the JSON cost to set against
    // protobuf's.
    let mut enc_fox = Encoder::new(&start, Duration::from_secs(5), false);
    for c in Channel::ALL {
        enc_fox.wanted[c as usize] = matches!(c, Channel::Scene | Channel::Leader | Channel::Tf | Channel::Log);
    }
    let mut json_fox_time = Duration::ZERO;
    let states = (seconds / dt).round() as usize;
    let per_chunk = (1.0 / dt).round() as usize;
    let (mut json, mut proto) = (Totals::default(), Totals::default());
    let (mut json_time, mut proto_time) = (Duration::ZERO, Duration::ZERO);
    let mut typed = Vec::new();
    let mut own = Vec::new();
    let mut buf = Vec::with_capacity(64 << 10);
    for k in 0..states {
        world.step();
        let frame = StateFrame::capture(1, &world, 0, false, false);
        // JSON, timed as the service runs it.
        let mut messages: Vec<(Channel, Vec<u8>)> = Vec::with_capacity(5);
        let t0 = Instant::now();
        enc.state(&frame, |c, _, data| {
            messages.push((c, data.to_vec()));
            Ok::<(), ()>(())
        })
        .expect("encoding never fails");
        json_time += t0.elapsed();
        let t0 = Instant::now();
        enc_fox
            .state(&frame, |_, _, data| {
                std::hint::black_box(data);
                Ok::<(), ()>(())
            })
            .expect("encoding never fails");
        json_fox_time += t0.elapsed();
        typed.clear();
        own.clear();
        for (c, data) in &messages {
            json.add(data);
            match c {
                Channel::Scene => {
                    typed.push(Typed::Scene(serde_json::from_slice(data).expect("our /scene reads back")))
                }
                Channel::Leader => {
                    typed.push(Typed::Leader(serde_json::from_slice(data).expect("our /leader reads back")))
                }
                Channel::Tf => typed.push(Typed::Tf(serde_json::from_slice(data).expect("our /tf reads back"))),
                _ => own.push(data.clone()),
            }
        }
        // Protobuf for Foxglove's types, from the typed values; our own
        // channels as they are.
        let t0 = Instant::now();
        for t in &typed {
            buf.clear();
            protobuf(t, &mut buf);
            proto.add(&buf);
        }
        proto_time += t0.elapsed();
        for data in &own {
            proto.add(data);
        }
        if (k + 1) % per_chunk == 0 {
            json.close();
            proto.close();
        }
    }
    json.close();
    proto.close();
    let vehicle_seconds = world.len() as f64 * states as f64 * dt;
    let per = |b: u64| b as f64 / vehicle_seconds;
    println!(
        "{} vehicles, {states} states ({seconds} s of sim time at {} Hz), every state recorded",
        world.len(),
        1.0 / dt
    );
    let us = |d: Duration| d.as_secs_f64() * 1e6 / states as f64;
    println!("                         bytes/vehicle-s raw   in zstd-1 chunks of 1 s   encode us/state: Foxglove's channels (all)");
    println!(
        "JSON (ours)              {:>20.0}   {:>23.0}   {:>10.1} ({:.1})",
        per(json.raw),
        per(json.compressed),
        us(json_fox_time),
        us(json_time)
    );
    println!(
        "protobuf (foxglove crate){:>20.0}   {:>23.0}   {:>10.1}",
        per(proto.raw),
        per(proto.compressed),
        us(proto_time)
    );
    println!("(our own /vehicles and /metrics are JSON in both totals)");
}

//! The compact state frame: a [`StateFrame`] as one binary WebSocket
//! message, for clients that ask for it (`?encoding=binary`). Fixed-size
//! little-endian records, every number at an offset that is a multiple of
//! its size, so that a reader can take a vehicle's numbers straight from
//! the buffer (a `Float64Array` over it in a browser, `numpy.frombuffer`
//! in Python). The layout is declared once, in [`HEADER`], [`VEHICLE`]
//! and [`FORCES`]: the encoder below writes them in that order (a test
//! reads every frame back through the tables), and `api/ws/` documents
//! them from the same tables.
//!
//! A frame carries the same numbers as the JSON `state` message, with two
//! differences: a number JSON writes as `null` because it is missing (no
//! clearance, no waypoint) is NaN (or `0xFFFFFFFF` for the waypoint), and
//! the leader's mode is a code: its parameters (a path's waypoints, a
//! go-to's target) are in the description and the `leader_mode` events,
//! not repeated in every frame.

use super::{ForcesOut, LeaderModeWire, StateFrame, VehicleOut};

/// The first four bytes of every binary state frame; the last is the
/// layout's version.
pub const MAGIC: [u8; 4] = *b"FST1";

/// A field's type on the wire, little-endian.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ty {
    Bytes4,
    U32,
    U64,
    F64,
}

impl Ty {
    pub const fn size(self) -> usize {
        match self {
            Ty::Bytes4 | Ty::U32 => 4,
            Ty::U64 | Ty::F64 => 8,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Ty::Bytes4 => "4 bytes",
            Ty::U32 => "u32",
            Ty::U64 => "u64",
            Ty::F64 => "f64",
        }
    }
}

/// One field of a record: its name (the JSON field it carries, as a path),
/// its type, and what it means.
#[derive(Debug, Clone, Copy)]
pub struct Field {
    pub name: &'static str,
    pub ty: Ty,
    pub about: &'static str,
}

const fn f(name: &'static str, ty: Ty, about: &'static str) -> Field {
    Field { name, ty, about }
}

/// The frame's header, at offset 0.
pub const HEADER: &[Field] = &[
    f("magic", Ty::Bytes4, "`FST1`: a binary state frame, layout version 1"),
    f("header_bytes", Ty::U32, "size of this header; the vehicles start here"),
    f("vehicle_count", Ty::U32, "vehicles in the frame, `n`"),
    f("vehicle_bytes", Ty::U32, "size of one vehicle record"),
    f("forces_bytes", Ty::U32, "size of one forces record; 0 when the frame carries no forces"),
    f("flags", Ty::U32, "bit 0: `paused`; bit 1: `leader.arrived`"),
    f("session", Ty::U64, "the session's id"),
    f("tick", Ty::U64, "the tick of this state"),
    f("sim_time", Ty::F64, "simulated seconds at this tick"),
    f("command_seq", Ty::U64, "commands applied so far (see the JSON frame)"),
    f("leader.position.x", Ty::F64, ""),
    f("leader.position.y", Ty::F64, ""),
    f("leader.velocity.x", Ty::F64, ""),
    f("leader.velocity.y", Ty::F64, ""),
    f("leader.heading", Ty::F64, "rad from +x"),
    f("leader.mode", Ty::U32, "0 `hold`, 1 `go_to`, 2 `path`, 3 `velocity`, 4 `twist`"),
    f("leader.waypoint", Ty::U32, "the waypoint headed for in path mode; `0xFFFFFFFF` for none"),
    f("metrics.formation_error_max", Ty::F64, ""),
    f("metrics.formation_error_rms", Ty::F64, ""),
    f("metrics.min_clearance", Ty::F64, "NaN for none"),
    f("metrics.min_clearance_run", Ty::F64, "NaN for none"),
    f("metrics.contacts", Ty::U64, ""),
    f("metrics.vehicle_obstacle_contacts", Ty::U64, ""),
    f("metrics.vehicle_vehicle_contacts", Ty::U64, ""),
    f("metrics.active_contacts", Ty::U64, ""),
    f("metrics.faulted", Ty::U64, ""),
    f("metrics.failing", Ty::U64, ""),
    f("metrics.failures", Ty::U64, ""),
    f("metrics.link_delivery_ratio", Ty::F64, "NaN while links are not modelled"),
    f("metrics.link_mean_age", Ty::F64, "steps; NaN while links are not modelled"),
    f("link_count", Ty::U32, "links in the frame; 0 while links are not modelled"),
    f("link_bytes", Ty::U32, "size of one link record"),
];

/// One vehicle, `n` of them from `header_bytes` on, `vehicle_bytes` apart.
pub const VEHICLE: &[Field] = &[
    f("x", Ty::F64, "axle centre"),
    f("y", Ty::F64, ""),
    f("theta", Ty::F64, "heading, rad"),
    f("speed", Ty::F64, ""),
    f("omega", Ty::F64, ""),
    f("handle.x", Ty::F64, "the handle point"),
    f("handle.y", Ty::F64, ""),
    f("error", Ty::F64, "distance of the handle point from its place"),
    f("clearance", Ty::F64, "NaN for none in range"),
    f("status", Ty::U32, "0 `ok`, 1 `non_finite`, 2 `runaway`, 3 `stopped`, 4 `drifting`, 5 `silent`"),
    f("reserved", Ty::U32, "0"),
];

/// One vehicle's forces, `n` of them after the vehicles, `forces_bytes`
/// apart, when `forces_bytes` is not 0.
pub const FORCES: &[Field] = &[
    f("leader.x", Ty::F64, ""),
    f("leader.y", Ty::F64, ""),
    f("neighbours.x", Ty::F64, ""),
    f("neighbours.y", Ty::F64, ""),
    f("obstacles.x", Ty::F64, "as sensed"),
    f("obstacles.y", Ty::F64, ""),
    f("obstacles_rotated.x", Ty::F64, "after the rotation"),
    f("obstacles_rotated.y", Ty::F64, ""),
    f("damping.x", Ty::F64, ""),
    f("damping.y", Ty::F64, ""),
    f("control.x", Ty::F64, "the clipped control"),
    f("control.y", Ty::F64, ""),
    f("force", Ty::F64, ""),
    f("torque", Ty::F64, ""),
    f("obstacles_sensed", Ty::U32, ""),
    f("reserved", Ty::U32, "0"),
    f("vehicles.x", Ty::F64, "the other vehicles' push (added at the end)"),
    f("vehicles.y", Ty::F64, ""),
];

/// One link, `link_count` of them after the forces (after the vehicles
/// when the frame has none), `link_bytes` apart.
pub const LINK: &[Field] = &[
    f("to", Ty::U32, "the vehicle that receives on it"),
    f("from", Ty::U32, "the vehicle that sends on it; `0xFFFFFFFF` for the virtual leader"),
    f("age", Ty::U32, "steps old what `to` acted on was"),
    f("state", Ty::U32, "0 `up`, 1 `lost`, 2 `down`"),
];

/// Where the leader is written as a link's sender.
pub const LEADER: u32 = u32::MAX;

/// The size of a record of `fields`.
pub const fn record_bytes(fields: &[Field]) -> usize {
    let mut n = 0;
    let mut i = 0;
    while i < fields.len() {
        n += fields[i].ty.size();
        i += 1;
    }
    n
}

pub const HEADER_BYTES: usize = record_bytes(HEADER);
pub const VEHICLE_BYTES: usize = record_bytes(VEHICLE);
pub const FORCES_BYTES: usize = record_bytes(FORCES);
pub const LINK_BYTES: usize = record_bytes(LINK);

/// Where a missing waypoint is written.
pub const NO_WAYPOINT: u32 = u32::MAX;

fn mode_code(m: &LeaderModeWire) -> u32 {
    match m {
        LeaderModeWire::Hold {} => 0,
        LeaderModeWire::GoTo { .. } => 1,
        LeaderModeWire::Path { .. } => 2,
        LeaderModeWire::Velocity { .. } => 3,
        LeaderModeWire::Twist { .. } => 4,
    }
}

/// The vehicles' statuses, by code.
pub const STATUSES: [&str; 6] = ["ok", "non_finite", "runaway", "stopped", "drifting", "silent"];

fn status_code(s: &str) -> u32 {
    STATUSES.iter().position(|x| *x == s).unwrap_or(0) as u32
}

fn link_code(s: &str) -> u32 {
    match s {
        "up" => 0,
        "lost" => 1,
        _ => 2,
    }
}

/// Appends little-endian numbers; the order is the tables'.
struct Out<'a>(&'a mut Vec<u8>);

impl Out<'_> {
    fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn opt(&mut self, v: Option<f64>) {
        self.f64(v.unwrap_or(f64::NAN));
    }
}

/// The size of `frame` encoded, with forces when asked and captured.
pub fn encoded_len(frame: &StateFrame, with_forces: bool) -> usize {
    let n = frame.vehicles.len();
    let forces = if with_forces { frame.forces.as_ref().map_or(0, |f| f.len()) } else { 0 };
    HEADER_BYTES + n * VEHICLE_BYTES + forces * FORCES_BYTES + frame.links.as_ref().map_or(0, Vec::len) * LINK_BYTES
}

/// `frame` as a binary state frame, with its forces when `with_forces`
/// and the frame has them.
pub fn encode_state(frame: &StateFrame, with_forces: bool) -> Vec<u8> {
    let forces = if with_forces { frame.forces.as_deref() } else { None };
    let mut buf = Vec::with_capacity(encoded_len(frame, with_forces));
    let mut o = Out(&mut buf);
    o.0.extend_from_slice(&MAGIC);
    o.u32(HEADER_BYTES as u32);
    o.u32(frame.vehicles.len() as u32);
    o.u32(VEHICLE_BYTES as u32);
    o.u32(if forces.is_some() { FORCES_BYTES as u32 } else { 0 });
    o.u32(frame.paused as u32 | (frame.leader.arrived as u32) << 1);
    o.u64(frame.session);
    o.u64(frame.tick);
    o.f64(frame.sim_time);
    o.u64(frame.command_seq);
    let l = &frame.leader;
    for v in [l.position.x, l.position.y, l.velocity.x, l.velocity.y, l.heading] {
        o.f64(v);
    }
    o.u32(mode_code(&l.mode));
    o.u32(l.waypoint.map_or(NO_WAYPOINT, |w| u32::try_from(w).unwrap_or(NO_WAYPOINT - 1)));
    let m = &frame.metrics;
    o.f64(m.formation_error_max);
    o.f64(m.formation_error_rms);
    o.opt(m.min_clearance);
    o.opt(m.min_clearance_run);
    for v in [
        m.contacts,
        m.vehicle_obstacle_contacts,
        m.vehicle_vehicle_contacts,
        m.active_contacts as u64,
        m.faulted as u64,
        m.failing as u64,
        m.failures,
    ] {
        o.u64(v);
    }
    o.opt(m.link_delivery_ratio);
    o.opt(m.link_mean_age);
    let links = frame.links.as_deref().unwrap_or_default();
    o.u32(links.len() as u32);
    o.u32(LINK_BYTES as u32);
    for v in &frame.vehicles {
        vehicle(&mut o, v);
    }
    for f in forces.unwrap_or_default() {
        force(&mut o, f);
    }
    for l in links {
        o.u32(l.to as u32);
        o.u32(l.from.map_or(LEADER, |f| f as u32));
        o.u32(u32::try_from(l.age).unwrap_or(u32::MAX));
        o.u32(link_code(l.state));
    }
    debug_assert_eq!(buf.len(), encoded_len(frame, with_forces));
    buf
}

fn vehicle(o: &mut Out, v: &VehicleOut) {
    for x in [v.x, v.y, v.theta, v.speed, v.omega, v.handle.x, v.handle.y, v.error] {
        o.f64(x);
    }
    o.opt(v.clearance);
    o.u32(status_code(v.status));
    o.u32(0);
}

fn force(o: &mut Out, f: &ForcesOut) {
    for v in [f.leader, f.neighbours, f.obstacles, f.obstacles_rotated, f.damping, f.control] {
        o.f64(v.x);
        o.f64(v.y);
    }
    o.f64(f.force);
    o.f64(f.torque);
    o.u32(f.obstacles_sensed);
    o.u32(0);
    o.f64(f.vehicles.x);
    o.f64(f.vehicles.y);
}

/// The layout as a Markdown page, for `api/ws/`.
pub fn layout_markdown() -> String {
    let mut s = String::from(
        "# The binary state frame\n\n\
         Generated from `src/wire/binary.rs` by `formation-server write-api`; do not edit.\n\n\
         A client that opens `/v1/sessions/{id}/ws?encoding=binary` gets each `state` as one\n\
         binary WebSocket message laid out as below; every other message (the description,\n\
         events, acks, errors) stays JSON text, and the description says `\"encoding\": \"binary\"`.\n\
         All numbers are little-endian, each at an offset that is a multiple of its size.\n\
         A reader should take the records' sizes from the header, so that fields added at\n\
         the end of a record in a later version are skipped, and check the magic.\n\n\
         The numbers are the JSON frame's, with two differences: a value that is missing\n\
         (JSON `null`: no clearance, no waypoint) is NaN (`0xFFFFFFFF` for the waypoint),\n\
         and `leader.mode` is a code; the mode's parameters are in the description and the\n\
         `leader_mode` events. JSON also writes `null` for a number that is not finite;\n\
         here it is the number itself.\n",
    );
    let table = |s: &mut String, title: &str, at: &str, fields: &[Field]| {
        s.push_str(&format!(
            "\n## {title} ({} bytes{at})\n\n| offset | field | type | meaning |\n|---|---|---|---|\n",
            record_bytes(fields)
        ));
        let mut off = 0;
        for fl in fields {
            s.push_str(&format!("| {off} | `{}` | {} | {} |\n", fl.name, fl.ty.name(), fl.about));
            off += fl.ty.size();
        }
    };
    table(&mut s, "Header", ", at offset 0", HEADER);
    table(&mut s, "Vehicle", ", `vehicle_count` of them from `header_bytes` on", VEHICLE);
    table(&mut s, "Forces", ", `vehicle_count` of them after the vehicles, when `forces_bytes` is not 0", FORCES);
    table(&mut s, "Link", ", `link_count` of them after the forces (or the vehicles)", LINK);
    s
}

#[cfg(test)]
mod tests {
    use serde_json::{json, Map, Number, Value};

    use super::*;

    /// Reads one record through its table, as JSON-like values keyed by
    /// the fields' names, NaN read back as `null` (what JSON writes).
    fn read(buf: &[u8], at: usize, fields: &[Field]) -> Map<String, Value> {
        let mut out = Map::new();
        let mut off = at;
        for fl in fields {
            let b = &buf[off..off + fl.ty.size()];
            assert_eq!(off % fl.ty.size(), 0, "{} is not aligned", fl.name);
            let v = match fl.ty {
                Ty::Bytes4 => Value::String(String::from_utf8(b.to_vec()).unwrap()),
                Ty::U32 => json!(u32::from_le_bytes(b.try_into().unwrap())),
                Ty::U64 => json!(u64::from_le_bytes(b.try_into().unwrap())),
                Ty::F64 => {
                    Number::from_f64(f64::from_le_bytes(b.try_into().unwrap())).map_or(Value::Null, Value::Number)
                }
            };
            out.insert(fl.name.to_string(), v);
            off += fl.ty.size();
        }
        out
    }

    /// `v` flattened to dotted paths, the tables' names.
    fn flatten(prefix: &str, v: &Value, out: &mut Map<String, Value>) {
        match v {
            Value::Object(m) => {
                for (k, v) in m {
                    flatten(&if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") }, v, out);
                }
            }
            v => {
                out.insert(prefix.to_string(), v.clone());
            }
        }
    }

    fn frame(forces: bool) -> StateFrame {
        let spec = formation_core::presets::scattered_circle(7, 40, 3);
        let mut world = formation_core::World::new(spec).unwrap();
        for _ in 0..200 {
            world.step();
        }
        StateFrame::capture(9, &world, 4, false, forces)
    }

    /// Every field the tables name carries the JSON frame's value, and
    /// every JSON number is in the binary frame (bar the mode's parameters).
    #[test]
    fn a_binary_frame_read_through_the_tables_is_the_json_frame() {
        for with_forces in [false, true] {
            let fr = frame(true);
            let buf = encode_state(&fr, with_forces);
            assert_eq!(buf.len(), encoded_len(&fr, with_forces));
            let json = serde_json::to_value(&fr).unwrap();
            let header = read(&buf, 0, HEADER);
            assert_eq!(header["magic"], "FST1");
            assert_eq!(header["header_bytes"], HEADER_BYTES);
            assert_eq!(header["vehicle_count"], 7);
            assert_eq!(header["forces_bytes"], if with_forces { FORCES_BYTES } else { 0 });
            let mut want = Map::new();
            flatten("", &json, &mut want);
            let mut checked = 0;
            for (k, v) in header.iter().filter(|(k, _)| *k != "leader.waypoint") {
                if let Some(w) = want.get(k) {
                    assert_eq!(v, w, "header field {k}");
                    checked += 1;
                }
            }
            // Everything but the magic, the sizes, the flags, the mode, the
            // waypoint and the links' count and size.
            assert_eq!(checked, HEADER.len() - 10, "header fields checked against JSON");
            assert_eq!(header["flags"], fr.paused as u32 | (fr.leader.arrived as u32) << 1);
            let mode = json["leader"]["mode"]["mode"].as_str().unwrap();
            assert_eq!(
                header["leader.mode"],
                ["hold", "go_to", "path", "velocity", "twist"].iter().position(|m| *m == mode).unwrap()
            );
            match &json["leader"]["waypoint"] {
                Value::Null => assert_eq!(header["leader.waypoint"], NO_WAYPOINT),
                w => assert_eq!(&header["leader.waypoint"], w),
            }
            for (i, v) in json["vehicles"].as_array().unwrap().iter().enumerate() {
                let got = read(&buf, HEADER_BYTES + i * VEHICLE_BYTES, VEHICLE);
                let mut want = Map::new();
                flatten("", v, &mut want);
                for (k, w) in &want {
                    if k == "status" {
                        assert_eq!(got[k], STATUSES.iter().position(|s| s == w).unwrap());
                    } else {
                        assert_eq!(&got[k], w, "vehicle {i} {k}");
                    }
                }
                assert_eq!(want.len(), VEHICLE.len() - 1, "every vehicle field but the reserved one is in JSON");
            }
            let after = HEADER_BYTES + fr.vehicles.len() * VEHICLE_BYTES;
            if with_forces {
                for (i, v) in json["forces"].as_array().unwrap().iter().enumerate() {
                    let got = read(&buf, after + i * FORCES_BYTES, FORCES);
                    let mut want = Map::new();
                    flatten("", v, &mut want);
                    for (k, w) in &want {
                        assert_eq!(&got[k], w, "forces {i} {k}");
                    }
                    assert_eq!(want.len(), FORCES.len() - 1);
                }
            }
        }
    }

    #[test]
    fn links_follow_the_vehicles_with_the_leader_as_its_code() {
        let mut spec = formation_core::presets::spec("paper-fig8b-triangle", 1).unwrap();
        spec.params.comm = Some(formation_core::CommParameters {
            loss: Some(formation_core::LossModel::Bernoulli { p: 0.5 }),
            delay_max: 3,
            ..Default::default()
        });
        let mut world = formation_core::World::new(spec).unwrap();
        for _ in 0..40 {
            world.step();
        }
        let fr = StateFrame::capture(1, &world, 0, false, false);
        let links = fr.links.as_ref().unwrap();
        let buf = encode_state(&fr, false);
        assert_eq!(buf.len(), encoded_len(&fr, false));
        let header = read(&buf, 0, HEADER);
        assert_eq!(header["link_count"], links.len());
        assert_eq!(header["link_bytes"], LINK_BYTES);
        assert_eq!(header["metrics.link_delivery_ratio"], json!(fr.metrics.link_delivery_ratio.unwrap()));
        let at = HEADER_BYTES + fr.vehicles.len() * VEHICLE_BYTES;
        for (k, l) in links.iter().enumerate() {
            let got = read(&buf, at + k * LINK_BYTES, LINK);
            assert_eq!(got["to"], l.to);
            assert_eq!(got["from"], l.from.map_or(LEADER, |f| f as u32));
            assert_eq!(got["age"], l.age);
            assert_eq!(got["state"], ["up", "lost", "down"].iter().position(|s| *s == l.state).unwrap());
        }
        assert!(links.iter().any(|l| l.from.is_none()) && links.iter().any(|l| l.state == "lost"));
    }

    #[test]
    fn missing_values_are_nan_and_modes_are_codes() {
        let mut fr = frame(false);
        fr.vehicles[0].clearance = None;
        fr.metrics.min_clearance = None;
        fr.leader.waypoint = None;
        fr.leader.mode = LeaderModeWire::Twist { linear: super::super::V2 { x: 1.0, y: 0.0 }, angular: 0.5 };
        let buf = encode_state(&fr, true);
        let header = read(&buf, 0, HEADER);
        assert_eq!(header["metrics.min_clearance"], Value::Null);
        assert_eq!(header["leader.waypoint"], NO_WAYPOINT);
        assert_eq!(header["leader.mode"], 4);
        assert_eq!(header["forces_bytes"], 0, "forces asked for but not captured");
        let v = read(&buf, HEADER_BYTES, VEHICLE);
        assert_eq!(v["clearance"], Value::Null);
        let raw = f64::from_le_bytes(buf[HEADER_BYTES + 64..HEADER_BYTES + 72].try_into().unwrap());
        assert!(raw.is_nan());
    }

    #[test]
    fn the_page_lists_every_field_at_its_offset() {
        let page = layout_markdown();
        assert!(page.contains("| 0 | `magic` |"));
        assert!(page.contains(&format!("## Header ({HEADER_BYTES} bytes")));
        assert!(page.contains("| 64 | `clearance` | f64 |"));
        assert_eq!(HEADER_BYTES % 8, 0);
        assert_eq!(VEHICLE_BYTES % 8, 0);
        assert_eq!(FORCES_BYTES % 8, 0);
        assert_eq!(LINK_BYTES % 8, 0);
    }
}

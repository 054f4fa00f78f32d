//! Our WebSocket's `state` message, written by hand: the same bytes serde
//! writes for it (a test holds them to that), without serde's per-field
//! machinery and with a faster float formatter. Encoded once per state
//! and encoding, it is still a quarter of the CPU a JSON viewer costs.

use serde::Serialize;

use super::json::{exact, forces_with, raw, uint, v2_with};
use crate::wire::{StateFrame, VehicleOut};

fn vehicle(out: &mut Vec<u8>, v: &VehicleOut) {
    raw(out, "{\"x\":");
    exact(out, v.x);
    raw(out, ",\"y\":");
    exact(out, v.y);
    raw(out, ",\"theta\":");
    exact(out, v.theta);
    raw(out, ",\"speed\":");
    exact(out, v.speed);
    raw(out, ",\"omega\":");
    exact(out, v.omega);
    raw(out, ",\"handle\":");
    v2_with(out, v.handle, exact);
    raw(out, ",\"error\":");
    exact(out, v.error);
    raw(out, ",\"clearance\":");
    match v.clearance {
        Some(c) => exact(out, c),
        None => raw(out, "null"),
    }
    raw(out, ",\"status\":\"");
    // Status names are fixed identifiers, nothing to escape.
    raw(out, v.status);
    raw(out, "\"}");
}

fn serde_into<T: Serialize>(out: &mut Vec<u8>, value: &T) {
    serde_json::to_writer(&mut *out, value).expect("state parts serialise");
}

/// `{"type":"state",…}` for `f`, with its forces when `with_forces` and
/// it has them.
pub fn state_message(out: &mut Vec<u8>, f: &StateFrame, with_forces: bool) {
    raw(out, "{\"type\":\"state\",\"session\":");
    uint(out, f.session);
    raw(out, ",\"tick\":");
    uint(out, f.tick);
    raw(out, ",\"sim_time\":");
    exact(out, f.sim_time);
    raw(out, ",\"command_seq\":");
    uint(out, f.command_seq);
    raw(out, if f.paused { ",\"paused\":true" } else { ",\"paused\":false" });
    raw(out, ",\"vehicles\":[");
    for (i, v) in f.vehicles.iter().enumerate() {
        if i > 0 {
            out.push(b',');
        }
        vehicle(out, v);
    }
    // The leader and the metrics are a few numbers and a mode of many
    // shapes: serde's.
    raw(out, "],\"leader\":");
    serde_into(out, &f.leader);
    raw(out, ",\"metrics\":");
    serde_into(out, &f.metrics);
    if let Some(all) = f.forces.as_deref().filter(|_| with_forces) {
        raw(out, ",\"forces\":[");
        for (i, x) in all.iter().enumerate() {
            if i > 0 {
                out.push(b',');
            }
            forces_with(out, x, exact);
        }
        out.push(b']');
    }
    // Only while links are modelled: serde's.
    if let Some(links) = &f.links {
        raw(out, ",\"links\":");
        serde_into(out, links);
    }
    out.push(b'}');
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::{ForcesOut, LeaderOut, MetricsWire};
    use formation_core::{presets, World};

    /// The message as serde writes it.
    #[derive(Serialize)]
    struct View<'a> {
        #[serde(rename = "type")]
        kind: &'static str,
        session: u64,
        tick: u64,
        sim_time: f64,
        command_seq: u64,
        paused: bool,
        vehicles: &'a [VehicleOut],
        leader: &'a LeaderOut,
        metrics: &'a MetricsWire,
        #[serde(skip_serializing_if = "Option::is_none")]
        forces: Option<&'a [ForcesOut]>,
        #[serde(skip_serializing_if = "Option::is_none")]
        links: Option<&'a [crate::wire::LinkOut]>,
    }

    fn serde_of(f: &StateFrame, with_forces: bool) -> String {
        serde_json::to_string(&View {
            kind: "state",
            session: f.session,
            tick: f.tick,
            sim_time: f.sim_time,
            command_seq: f.command_seq,
            paused: f.paused,
            vehicles: &f.vehicles,
            leader: &f.leader,
            metrics: &f.metrics,
            forces: f.forces.as_deref().filter(|_| with_forces),
            links: f.links.as_deref(),
        })
        .unwrap()
    }

    #[test]
    fn the_state_message_is_what_serde_writes_byte_for_byte() {
        let mut w = World::new(presets::fig10_passage_looping()).unwrap();
        for _ in 0..400 {
            w.step();
        }
        let mut f = StateFrame::capture(7, &w, 3, true, true);
        f.vehicles[0].clearance = None;
        f.vehicles[1].clearance = Some(1.0 / 3.0);
        f.vehicles[2].speed = f64::NAN;
        f.vehicles[3].status = "runaway";
        f.forces.as_mut().unwrap()[4].torque = f64::INFINITY;
        for with_forces in [false, true] {
            let mut out = Vec::new();
            state_message(&mut out, &f, with_forces);
            assert_eq!(String::from_utf8(out).unwrap(), serde_of(&f, with_forces), "forces: {with_forces}");
        }
        f.forces = None;
        f.paused = false;
        let mut out = Vec::new();
        state_message(&mut out, &f, true);
        assert_eq!(String::from_utf8(out).unwrap(), serde_of(&f, true), "asked, none captured");
        // With links modelled, a vehicle silent.
        let mut spec = presets::fig10_passage_looping();
        spec.params.comm = Some(formation_core::CommParameters { delay_max: 2, ..Default::default() });
        let mut w = World::new(spec).unwrap();
        w.set_failure(1, Some(formation_core::Failure::Silent)).unwrap();
        for _ in 0..30 {
            w.step();
        }
        let f = StateFrame::capture(7, &w, 3, false, false);
        assert!(f.links.as_ref().is_some_and(|l| !l.is_empty()));
        let mut out = Vec::new();
        state_message(&mut out, &f, false);
        assert_eq!(String::from_utf8(out).unwrap(), serde_of(&f, false), "with links");
    }
}

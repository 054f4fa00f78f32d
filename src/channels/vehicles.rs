//! The hand-written `/vehicles` and `/metrics`: every vehicle's state, its
//! derived values and force breakdown, and the formation's metrics, in as
//! few digits as a plot or a replay needs. A recording is mostly these
//! numbers, and a digit written is a digit compressed.
//!
//! - The state (position, heading, speed, turn rate) is written exactly
//!   (shortest round trip) in one state every two seconds of sim time, flagged
//!   `"exact": true`, and to [`STATE_DECIMALS`] in the others: `replay`
//!   checks the exact ones bit for bit and the others as written, and the
//!   core's determinism makes every exact one a check of all before it.
//! - What follows from the state (the error, the clearance, the forces)
//!   to [`DERIVED_DECIMALS`], always; the handle point not at all (it is
//!   `L` ahead of the axle, and drawn in `/scene`).

use super::json::{exact, fixed, forces_with, raw, uint};
use crate::wire::{ForcesOut, MetricsWire, VehicleOut};

/// Decimals of the state between exact ones: ten micrometres, ten
/// microradians.
pub const STATE_DECIMALS: u32 = 4;
/// Decimals of what follows from the state: a tenth of a millimetre, a
/// tenth of a millinewton; below what a plot shows.
pub const DERIVED_DECIMALS: u32 = 4;
/// Sim time between two exact states.
pub const EXACT_EVERY_S: f64 = 2.0;

/// `x` exactly, or to `decimals`; `null` when not finite, as [`exact`]
/// writes it.
fn number(out: &mut Vec<u8>, x: f64, decimals: Option<u32>) {
    match decimals {
        _ if !x.is_finite() => raw(out, "null"),
        None => exact(out, x),
        Some(d) => fixed(out, x, d),
    }
}

fn derived(out: &mut Vec<u8>, x: f64) {
    number(out, x, Some(DERIVED_DECIMALS));
}

fn comma(out: &mut Vec<u8>, first: &mut bool) {
    if !std::mem::take(first) {
        out.push(b',');
    }
}

/// `/vehicles` (`formation.Vehicles`, [`super::schemas::VehiclesMessage`]).
pub fn write_vehicles(
    out: &mut Vec<u8>,
    tick: u64,
    sim_time: f64,
    vehicles: &[VehicleOut],
    forces: &[ForcesOut],
    is_exact: bool,
) {
    raw(out, "{\"tick\":");
    uint(out, tick);
    raw(out, ",\"sim_time\":");
    exact(out, sim_time);
    raw(out, if is_exact { ",\"exact\":true" } else { ",\"exact\":false" });
    raw(out, ",\"vehicles\":[");
    write_states(out, vehicles, is_exact);
    raw(out, "],\"forces\":[");
    let mut first = true;
    for f in forces {
        comma(out, &mut first);
        forces_with(out, f, derived);
    }
    raw(out, "]}");
}

/// The `vehicles` array's items, without the brackets.
fn write_states(out: &mut Vec<u8>, vehicles: &[VehicleOut], is_exact: bool) {
    let state = if is_exact { None } else { Some(STATE_DECIMALS) };
    let mut first = true;
    for v in vehicles {
        comma(out, &mut first);
        raw(out, "{\"x\":");
        number(out, v.x, state);
        raw(out, ",\"y\":");
        number(out, v.y, state);
        raw(out, ",\"theta\":");
        number(out, v.theta, state);
        raw(out, ",\"speed\":");
        number(out, v.speed, state);
        raw(out, ",\"omega\":");
        number(out, v.omega, state);
        raw(out, ",\"error\":");
        derived(out, v.error);
        // Left out when there is none: players read the field as a number.
        if let Some(c) = v.clearance {
            raw(out, ",\"clearance\":");
            derived(out, c);
        }
        raw(out, ",\"status\":\"");
        // Status names are fixed identifiers, nothing to escape.
        raw(out, v.status);
        raw(out, "\"}");
    }
}

/// The `vehicles` of a `/vehicles` message as the writer writes them, for
/// `replay` to compare with what it reads.
pub fn states_json(vehicles: &[VehicleOut], is_exact: bool) -> serde_json::Value {
    let mut out = vec![b'['];
    write_states(&mut out, vehicles, is_exact);
    out.push(b']');
    serde_json::from_slice(&out).expect("the writer writes JSON")
}

/// `/metrics` (`formation.Metrics`): the metrics to [`DERIVED_DECIMALS`],
/// a clearance left out while there is none.
pub fn write_metrics(out: &mut Vec<u8>, tick: u64, sim_time: f64, m: &MetricsWire) {
    raw(out, "{\"tick\":");
    uint(out, tick);
    raw(out, ",\"sim_time\":");
    exact(out, sim_time);
    raw(out, ",\"formation_error_max\":");
    derived(out, m.formation_error_max);
    raw(out, ",\"formation_error_rms\":");
    derived(out, m.formation_error_rms);
    for (key, value) in [
        ("min_clearance", m.min_clearance),
        ("min_clearance_run", m.min_clearance_run),
        ("link_delivery_ratio", m.link_delivery_ratio),
        ("link_mean_age", m.link_mean_age),
    ] {
        if let Some(c) = value.filter(|c| c.is_finite()) {
            raw(out, ",\"");
            raw(out, key);
            raw(out, "\":");
            derived(out, c);
        }
    }
    for (key, n) in [
        ("contacts", m.contacts),
        ("vehicle_obstacle_contacts", m.vehicle_obstacle_contacts),
        ("vehicle_vehicle_contacts", m.vehicle_vehicle_contacts),
        ("active_contacts", m.active_contacts as u64),
        ("faulted", m.faulted as u64),
        ("failing", m.failing as u64),
        ("failures", m.failures),
    ] {
        raw(out, ",\"");
        raw(out, key);
        raw(out, "\":");
        uint(out, n);
    }
    out.push(b'}');
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::channels::schemas::{MetricsMessage, RecordedVehicle, VehiclesMessage};
    use crate::wire::{StateFrame, V2};
    use formation_core::{presets, World};

    fn running_world() -> World {
        let mut w = World::new(presets::fig10_passage_looping()).unwrap();
        for _ in 0..300 {
            w.step();
        }
        w
    }

    fn rounded(x: f64, d: u32) -> f64 {
        let p = 10f64.powi(d as i32);
        (x * p).round() / p
    }

    /// What serde writes of the message with every number as the writer
    /// rounds it.
    fn as_serde(f: &StateFrame, is_exact: bool) -> serde_json::Value {
        let r = |x: f64, d| if x.is_finite() { rounded(x, d) } else { x };
        let s = |x: f64| if is_exact { x } else { r(x, STATE_DECIMALS) };
        let d = |x: f64| r(x, DERIVED_DECIMALS);
        let dv = |p: V2| V2 { x: d(p.x), y: d(p.y) };
        let vehicles = f
            .vehicles
            .iter()
            .map(|v| RecordedVehicle {
                x: s(v.x),
                y: s(v.y),
                theta: s(v.theta),
                speed: s(v.speed),
                omega: s(v.omega),
                error: d(v.error),
                clearance: v.clearance.map(d),
                status: v.status,
            })
            .collect();
        let forces = f
            .forces
            .as_deref()
            .unwrap_or_default()
            .iter()
            .map(|f| ForcesOut {
                leader: dv(f.leader),
                neighbours: dv(f.neighbours),
                obstacles: dv(f.obstacles),
                obstacles_rotated: dv(f.obstacles_rotated),
                vehicles: dv(f.vehicles),
                damping: dv(f.damping),
                control: dv(f.control),
                force: d(f.force),
                torque: d(f.torque),
                obstacles_sensed: f.obstacles_sensed,
            })
            .collect();
        let mut v = serde_json::to_value(VehiclesMessage {
            tick: f.tick,
            sim_time: f.sim_time,
            exact: is_exact,
            vehicles,
            forces,
        })
        .unwrap();
        crate::channels::strip_nulls(&mut v);
        v
    }

    #[test]
    fn vehicles_are_the_typed_message_with_the_digits_it_needs() {
        let w = running_world();
        let mut f = StateFrame::capture(0, &w, 0, false, true);
        f.vehicles[1].clearance = Some(1.0 / 3.0);
        f.vehicles[2].speed = f64::NAN;
        f.vehicles[3].status = "non_finite";
        f.vehicles[0].clearance = None;
        for is_exact in [true, false] {
            let mut out = Vec::new();
            let forces = f.forces.as_deref().unwrap();
            write_vehicles(&mut out, f.tick, f.sim_time, &f.vehicles, forces, is_exact);
            let ours: serde_json::Value = serde_json::from_slice(&out).unwrap();
            assert!(ours["vehicles"][0].get("clearance").is_none(), "none is left out");
            assert!(ours["vehicles"][2]["speed"].is_null(), "not finite is null, as serde writes it");
            let mut stripped = ours.clone();
            crate::channels::strip_nulls(&mut stripped);
            assert_eq!(stripped, as_serde(&f, is_exact), "exact: {is_exact}");
            assert_eq!(ours["vehicles"], states_json(&f.vehicles, is_exact), "replay reads what was written");
        }
        let (mut exact_out, mut short) = (Vec::new(), Vec::new());
        write_vehicles(&mut exact_out, f.tick, f.sim_time, &f.vehicles, &[], true);
        write_vehicles(&mut short, f.tick, f.sim_time, &f.vehicles, &[], false);
        assert!(short.len() * 10 < exact_out.len() * 9, "{} against {} bytes", short.len(), exact_out.len());
        let back: serde_json::Value = serde_json::from_slice(&exact_out).unwrap();
        assert_eq!(back["vehicles"][4]["x"].as_f64(), Some(f.vehicles[4].x), "bit for bit");
    }

    #[test]
    fn metrics_are_the_typed_message_rounded() {
        let w = running_world();
        let f = StateFrame::capture(0, &w, 0, false, false);
        for clearance in [None, Some(0.123456789)] {
            let mut m = f.metrics;
            m.min_clearance = clearance;
            m.min_clearance_run = clearance.map(|c| c / 2.0);
            let mut out = Vec::new();
            write_metrics(&mut out, f.tick, f.sim_time, &m);
            let ours: serde_json::Value = serde_json::from_slice(&out).unwrap();
            let d = |x: f64| rounded(x, DERIVED_DECIMALS);
            let want = MetricsWire {
                formation_error_max: d(m.formation_error_max),
                formation_error_rms: d(m.formation_error_rms),
                min_clearance: m.min_clearance.map(d),
                min_clearance_run: m.min_clearance_run.map(d),
                link_delivery_ratio: m.link_delivery_ratio.map(d),
                link_mean_age: m.link_mean_age.map(d),
                ..m
            };
            let mut theirs =
                serde_json::to_value(MetricsMessage { tick: f.tick, sim_time: f.sim_time, metrics: want }).unwrap();
            crate::channels::strip_nulls(&mut theirs);
            assert_eq!(ours, theirs);
        }
    }
}

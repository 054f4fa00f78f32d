//! One run of an experiment: a world stepped to its end, no session, no
//! I/O, and what it did measured on the way.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

use formation_core::{VehicleStatus, World};

use crate::wire::{RunRow, Settle};

/// Why a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ended {
    Until,
    Settled,
    Faulted,
    Cancelled,
}

impl Ended {
    pub fn name(self) -> &'static str {
        match self {
            Ended::Until => "until",
            Ended::Settled => "settled",
            Ended::Faulted => "faulted",
            Ended::Cancelled => "cancelled",
        }
    }
}

/// How a run is stepped.
#[derive(Debug, Clone, Copy)]
pub struct Rules {
    /// Steps it runs when nothing stops it sooner.
    pub steps: u64,
    pub settle: Settle,
    pub stop_when_settled: bool,
}

/// How often the cancel flag is looked at, and the steps counted.
const CHECK_EVERY: u64 = 256;

/// Steps `world` by `rules`, counting its vehicle-steps into `counted` as
/// it goes; stops early when `cancel` is set. Why it ended, and its row
/// but for the run's number, values and seed.
pub fn run(mut world: World, rules: Rules, cancel: &AtomicBool, counted: &AtomicU64) -> (Ended, RunRow) {
    let started = Instant::now();
    let n = world.len().max(1) as f64;
    let dt = world.params().dt;
    let m = world.metrics();
    let (mut peak_max, mut peak_rms) = (m.formation_error_max, m.formation_error_rms);
    // When the error last went below the threshold (and has stayed there).
    let mut below_since = (m.formation_error_max < rules.settle.below).then_some(m.time);
    let (mut effort, mut path) = (0.0, 0.0);
    let mut ended = Ended::Until;
    let mut uncounted = 0u64;
    for step in 0..rules.steps {
        if step % CHECK_EVERY == 0 && cancel.load(Ordering::Relaxed) {
            ended = Ended::Cancelled;
            break;
        }
        world.step();
        uncounted += 1;
        if uncounted == CHECK_EVERY {
            counted.fetch_add(uncounted * world.len() as u64, Ordering::Relaxed);
            uncounted = 0;
        }
        // A faulted vehicle's numbers may not be finite: left out.
        let (ux, uy) = world.forces().controls();
        effort += ux.iter().zip(uy).map(|(x, y)| x * x + y * y).filter(|e| e.is_finite()).sum::<f64>() * dt;
        path += world.vehicles().speeds().iter().map(|v| v.abs()).filter(|v| v.is_finite()).sum::<f64>() * dt;
        let m = world.metrics();
        peak_max = peak_max.max(m.formation_error_max);
        peak_rms = peak_rms.max(m.formation_error_rms);
        if m.formation_error_max < rules.settle.below {
            below_since.get_or_insert(m.time);
        } else {
            below_since = None;
        }
        if rules.stop_when_settled && below_since.is_some_and(|t| m.time - t >= rules.settle.for_s - 1e-9) {
            ended = Ended::Settled;
            break;
        }
        if world.status().iter().all(|s| !matches!(s, VehicleStatus::Ok)) {
            ended = Ended::Faulted;
            break;
        }
    }
    counted.fetch_add(uncounted * world.len() as u64, Ordering::Relaxed);
    let m = world.metrics();
    // Settled: below since some time, and for the settle time at least.
    let settling_time = below_since.filter(|&t| m.time - t >= rules.settle.for_s - 1e-9);
    let row = RunRow {
        ended: ended.name().to_string(),
        ticks: m.tick,
        sim_time: m.time,
        final_error_max: m.formation_error_max,
        final_error_rms: m.formation_error_rms,
        peak_error_max: peak_max,
        peak_error_rms: peak_rms,
        settling_time,
        min_clearance: m.min_clearance_run,
        contacts: m.contacts,
        vehicle_obstacle_contacts: m.vehicle_obstacle_contacts,
        vehicle_vehicle_contacts: m.vehicle_vehicle_contacts,
        faults: m.faulted as u64,
        control_effort: effort / n,
        path_length: path / n,
        wall_ms: started.elapsed().as_secs_f64() * 1e3,
        ..RunRow::default()
    };
    (ended, row)
}

//! The cost target of the models beyond the paper (docs/model.md): what a
//! step costs with every model on (lossy, late links broadcast at every
//! step, noisy sensors that miss, wheels that lag and saturate), as a
//! multiple of the same world's step with none (target: at most 1.5).
//! As in `push_cost`, the two worlds are stepped in alternating batches,
//! each timed, and the figure is the median of the ratios of neighbouring
//! batches, so that a slow spell of the machine slows both sides alike.
//!
//! The world is the scattered circle of the step benchmarks, with its
//! obstacles (so that the sensors' noise has something to act on) and the
//! leader moving at 1 unit/s.
//!
//! `cargo bench --bench models_cost` prints one line per size;
//! `cargo bench --bench models_cost -- 10000` only the sizes named;
//! `MODELS=comm` (or `sensing`, `actuation`, or a list) turns on only those.

mod common;

use formation_core::presets::scattered_circle;
use formation_core::{ActuationParameters, CommParameters, LeaderMode, LossModel, SensingParameters, Vec2, World};

fn world(n: usize, models: bool) -> World {
    let mut spec = scattered_circle(n, (n / 20).max(4), 1);
    spec.leader_mode = LeaderMode::Velocity { velocity: Vec2::new(1.0, 0.0) };
    let which = std::env::var("MODELS").unwrap_or_else(|_| "comm,sensing,actuation".into());
    if models && which.contains("comm") {
        spec.params.comm = Some(CommParameters {
            loss: Some(LossModel::GilbertElliott { p_gb: 0.05, p_bg: 0.3, loss_good: 0.05, loss_bad: 0.7 }),
            delay_min: 0,
            delay_max: 5,
            broadcast_hz: None,
            range: Some(50.0),
        });
    }
    if models && which.contains("sensing") {
        spec.params.sensing = Some(SensingParameters { obstacle_sigma: 0.05, neighbour_sigma: 0.05, miss: 0.05 });
    }
    if models && which.contains("actuation") {
        spec.params.actuation = Some(ActuationParameters { wheel_base: 0.5, max_wheel_speed: Some(0.8), lag: 0.2 });
    }
    let mut world = World::new(spec).expect("the bench's worlds are valid");
    for _ in 0..20 {
        world.step();
    }
    world
}

fn main() {
    let (quick, only) = (common::quick(), common::only());
    println!("{:>7} {:>12} {:>12} {:>7}", "N", "off", "on", "ratio");
    for n in [12usize, 100, 1_000, 10_000] {
        if !only.iter().all(|w| n.to_string() == *w) {
            continue;
        }
        let (mut off, mut on) = (world(n, false), world(n, true));
        let (t_off, t_on, ratio) = common::alternate(&mut off, &mut on, n, quick);
        println!("{n:>7} {:>12} {:>12} {ratio:>6.2}x", common::time(t_off), common::time(t_on));
    }
}

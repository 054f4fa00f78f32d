//! The push's cost target, measured so that a busy machine cannot fake it: what
//! a step costs with the vehicles pushing each other apart, as a multiple
//! of the same world's step without (target: at most 1.5). The two worlds
//! are stepped in alternating batches, each batch timed, and the figure is
//! the median of the ratios of neighbouring batches, so a slow spell of the
//! machine slows both sides of a ratio alike.
//!
//! The world is the scattered circle of the step benchmarks (places 3 apart,
//! bodies 1 across), each vehicle started within 0.2 of its place so that
//! no two bodies start overlapping, in three scenes:
//! - `holding`: the leader still and `R_v` 1.5, below the gap between
//!   places as docs/model.md advises: the search's cost, little pushing;
//! - `moving`: the same with the leader moving at 1 unit/s, so every body
//!   moves and both worlds' pair searches are rebuilt every few steps;
//! - `crowded`: `R_v` 3 (the default), more than the gap, so every vehicle
//!   keeps pushing its neighbours and the circle widens: the heaviest case,
//!   and a different motion from the world without.
//!
//! `cargo bench --bench push_cost` prints one line per scene and size;
//! `cargo bench --bench push_cost -- crowded` only the scenes whose line
//! holds a given word (`crowded`, `100000`).

mod common;

use formation_core::presets::scattered_circle;
use formation_core::{Formation, LeaderMode, Vec2, VehicleState, World};

fn world(n: usize, push: bool, range: f64, speed: f64) -> World {
    let mut spec = scattered_circle(n, 0, 1);
    let places = Formation::new(spec.formation.clone()).expect("a circle is a formation");
    let l = spec.params.vehicle.handle_distance;
    for (v, place) in spec.vehicles.iter_mut().zip(places.shape()) {
        let h = place + (v.handle_point(l) - place) * 0.2;
        *v = VehicleState::at_rest_with_handle(h, v.theta, l);
    }
    spec.params.gains.vehicle_repulsion = push;
    spec.params.gains.vehicle_range = range;
    spec.leader_mode = LeaderMode::Velocity { velocity: Vec2::new(speed, 0.0) };
    let mut world = World::new(spec).expect("the bench's worlds are valid");
    for _ in 0..20 {
        world.step();
    }
    world
}

fn main() {
    let (quick, only) = (common::quick(), common::only());
    println!("{:<8} {:>7} {:>12} {:>12} {:>7}", "scene", "N", "off", "on", "ratio");
    for (scene, range, speed) in [("holding", 1.5, 0.0), ("moving", 1.5, 1.0), ("crowded", 3.0, 0.0)] {
        for n in [12usize, 1_000, 100_000] {
            let name = format!("{scene} {n}");
            if !only.iter().all(|w| name.contains(w.as_str())) {
                continue;
            }
            let (mut off, mut on) = (world(n, false, range, speed), world(n, true, range, speed));
            let (t_off, t_on, ratio) = common::alternate(&mut off, &mut on, n, quick);
            println!("{scene:<8} {n:>7} {:>12} {:>12} {ratio:>6.2}x", common::time(t_off), common::time(t_on));
        }
    }
}

//! Beyond the paper: with the vehicles pushing each other apart
//! (`gains.vehicle_repulsion`), no contact of any kind in the presets made
//! for it, the formation still settling; without it, nothing changes.

use formation_core::presets;
use formation_core::World;

/// Runs `spec` for `duration` s; the world, and the last time the max
/// formation error was 0.5 or more.
fn run(world: World, duration: f64) -> (World, f64) {
    let (world, last_unsettled, _) = run_apart(world, duration);
    (world, last_unsettled)
}

/// As [`run`], and the smallest distance between two axle centres over
/// the run (bodies touch below twice the body radius).
fn run_apart(mut world: World, duration: f64) -> (World, f64, f64) {
    let steps = (duration / world.params().dt).round() as u64;
    let mut last_unsettled = 0.0;
    let mut closest = f64::INFINITY;
    for _ in 0..steps {
        world.step();
        if world.metrics().formation_error_max >= 0.5 {
            last_unsettled = world.time();
        }
        let v = world.vehicles().to_vec();
        for (i, a) in v.iter().enumerate() {
            for b in &v[i + 1..] {
                closest = closest.min((a.position() - b.position()).norm());
            }
        }
    }
    (world, last_unsettled, closest)
}

fn preset(name: &str, seed: u64, push: bool) -> (World, f64, f64) {
    let duration = presets::info(name).expect("preset exists").duration;
    let mut spec = presets::spec(name, seed).unwrap();
    spec.params.gains.vehicle_repulsion = push;
    run_apart(World::new(spec).unwrap(), duration)
}

#[test]
fn the_apart_presets_have_no_contact_and_still_settle() {
    for (name, seeds) in [("apart-triangle", 20), ("apart-crossing", 1), ("apart-passage", 1)] {
        let (mut with, mut without) = (0, 0);
        let (mut settle_with, mut settle_without) = (0.0f64, 0.0f64);
        let (mut final_with, mut final_without) = (0.0f64, 0.0f64);
        let (mut closest_with, mut closest_without) = (f64::INFINITY, f64::INFINITY);
        for seed in 1..=seeds {
            let (w, settled, closest) = preset(name, seed, true);
            closest_with = closest_with.min(closest);
            let m = w.metrics();
            assert_eq!((m.vehicle_vehicle_contacts, m.vehicle_obstacle_contacts), (0, 0), "{name} seed {seed}");
            assert!(m.formation_error_max < 0.01, "{name} seed {seed}: final error {}", m.formation_error_max);
            with += m.contacts;
            settle_with = settle_with.max(settled);
            final_with = final_with.max(m.formation_error_max);
            let (w, settled, closest) = preset(name, seed, false);
            closest_without = closest_without.min(closest);
            without += w.metrics().contacts;
            settle_without = settle_without.max(settled);
            final_without = final_without.max(w.metrics().formation_error_max);
        }
        eprintln!(
            "{name}: contacts {with} with the push, {without} without; settled by {settle_with:.1} s with, {settle_without:.1} s without; \
             final max error {final_with:.1e} with, {final_without:.1e} without; \
             closest two bodies {closest_with:.2} apart with, {closest_without:.2} without (1.0 is touching)"
        );
        // The push keeps bodies farther apart than the paper's model does.
        assert!(closest_with > closest_without, "{name}: {closest_with} with, {closest_without} without");
        // It is the push that keeps them apart where they would meet.
        if name != "apart-passage" {
            assert!(without > 0, "{name} has no contact to prevent");
        }
    }
}

#[test]
fn the_push_switched_off_changes_no_bit_whatever_its_settings() {
    for name in ["paper-fig8b-triangle", "paper-fig10-passage", "apart-crossing"] {
        let plain = presets::spec(name, 3).unwrap();
        let mut other = plain.clone();
        other.params.gains.vehicle_repulsion = false;
        other.params.gains.k_vv = 123.0;
        other.params.gains.vehicle_range = 9.0;
        other.params.gains.vehicle_rotation = !other.params.gains.vehicle_rotation;
        let mut plain = plain;
        plain.params.gains.vehicle_repulsion = false;
        let (a, b) = (run(World::new(plain).unwrap(), 60.0).0, run(World::new(other).unwrap(), 60.0).0);
        for (x, y) in a.vehicles().iter().zip(b.vehicles().iter()) {
            assert_eq!(
                (x.x.to_bits(), x.y.to_bits(), x.theta.to_bits()),
                (y.x.to_bits(), y.y.to_bits(), y.theta.to_bits()),
                "{name}"
            );
        }
        assert!(
            b.forces().iter().all(|f| f.vehicles == formation_core::Vec2::zeros()),
            "{name}: a push shown while off"
        );
    }
}

#[test]
fn the_push_turned_with_the_obstacle_force_differs_from_the_push_added_after() {
    let mut spec = presets::spec("apart-crossing", 1).unwrap();
    let a = run(World::new(spec.clone()).unwrap(), 30.0).0;
    spec.params.gains.vehicle_rotation = true;
    let b = run(World::new(spec).unwrap(), 30.0).0;
    let moved: f64 =
        a.vehicles().iter().zip(b.vehicles().iter()).map(|(x, y)| (x.x - y.x).abs() + (x.y - y.y).abs()).sum();
    assert!(moved > 1e-6, "the switch did nothing");
}

#[test]
fn the_breakdown_shows_the_push_and_its_terms_add_up_to_the_control() {
    use formation_core::forces::{clip, rotate_halfway};
    use formation_core::Vec2;
    for turned in [false, true] {
        let mut spec = presets::spec("apart-crossing", 1).unwrap();
        spec.params.gains.vehicle_rotation = turned;
        let (lambda, rotation) = (spec.params.gains.clip, spec.params.gains.rotation);
        let mut world = World::new(spec).unwrap();
        let mut pushed = 0;
        for _ in 0..600 {
            // The forces of a step are those of the state it started from.
            let (handles, leader) = (world.handle_points().to_vec(), world.leader_position());
            world.step();
            for (f, h) in world.forces().iter().zip(&handles) {
                let after = if turned { Vec2::zeros() } else { f.vehicles };
                let want = clip(f.leader + f.neighbours + f.obstacles_rotated + after + f.damping, lambda);
                assert!((f.control - want).norm() < 1e-12, "turned {turned}: {f:?}");
                let sensed = if turned { f.obstacles + f.vehicles } else { f.obstacles };
                let rotated = if rotation { rotate_halfway(sensed, leader - h) } else { sensed };
                assert!(
                    (f.obstacles_rotated - rotated).norm() <= 1e-12 * (1.0 + rotated.norm()),
                    "turned {turned}: {f:?}"
                );
                if f.vehicles != Vec2::zeros() {
                    pushed += 1;
                }
            }
        }
        assert!(pushed > 100, "turned {turned}: the push showed {pushed} times");
    }
}

/// With the push on, the contacts come from the push's own pair search:
/// still every one of them, at every step (a push too weak to keep these
/// bodies apart, so that there are contacts to see).
#[test]
fn with_the_push_on_every_contact_is_still_seen() {
    use formation_core::{ContactKind, SimEvent};
    let mut crossing = presets::spec("apart-crossing", 1).unwrap();
    crossing.params.gains.k_vv = 0.001;
    let mut circle = presets::scattered_circle(300, 0, 5);
    circle.params.gains.vehicle_repulsion = true;
    circle.params.gains.k_vv = 0.001;
    for (name, spec) in [("crossing", crossing), ("circle", circle)] {
        let r = spec.params.vehicle.body_radius;
        let mut world = World::new(spec).unwrap();
        let (mut seen, mut begun) = (0, 0);
        for _ in 0..600 {
            world.step();
            let v = world.vehicles().to_vec();
            let mut touching = std::collections::BTreeSet::new();
            for (i, a) in v.iter().enumerate() {
                for (j, b) in v.iter().enumerate().skip(i + 1) {
                    if (a.position() - b.position()).norm() < 2.0 * r {
                        touching.insert((i, j));
                    }
                }
            }
            assert_eq!(world.metrics().active_contacts, touching.len(), "{name} at tick {}", world.tick());
            for e in world.events() {
                if let SimEvent::Contact(c) = e {
                    if let ContactKind::VehicleVehicle { a, b } = c.kind {
                        assert!(touching.contains(&(a, b)), "{name}: reported {a}-{b}, not touching");
                        begun += 1;
                    }
                }
            }
            seen += touching.len();
        }
        // The circle's start overlaps (counted when the world is built);
        // the crossing's contacts begin on the way.
        assert!(seen > 0, "{name}: no contact to check");
        assert!(name == "circle" || begun > 0, "{name}: no contact began");
    }
}

/// Switched on (or re-tuned) while a world runs, the push's next step is
/// the one a world started in that state with those gains takes: it is
/// computed afresh, never left from when it was last on.
#[test]
fn the_push_changed_mid_run_acts_from_the_next_step() {
    let spec = presets::spec("apart-crossing", 1).unwrap();
    let mut world = World::new(spec.clone()).unwrap();
    let set = |world: &mut World, on: bool, k_vv: f64| {
        let mut g = world.params().gains;
        g.vehicle_repulsion = on;
        g.k_vv = k_vv;
        world.set_gains(g).unwrap();
    };
    for (steps, on, k_vv) in [(132, true, 5.0), (5, false, 5.0), (1, true, 2.0), (1, true, 7.0)] {
        for _ in 0..steps {
            world.step();
        }
        set(&mut world, on, k_vv);
        let mut fresh = spec.clone();
        fresh.vehicles = world.vehicles().to_vec();
        fresh.params.gains = world.params().gains;
        let mut fresh = World::new(fresh).unwrap();
        world.step();
        fresh.step();
        let bits = |w: &World| {
            w.vehicles()
                .iter()
                .flat_map(|v| [v.x, v.y, v.theta, v.speed, v.omega].map(f64::to_bits))
                .collect::<Vec<_>>()
        };
        assert_eq!(bits(&world), bits(&fresh), "after switching to on={on}, k_vv={k_vv}");
        let pushes =
            |w: &World| w.forces().iter().map(|f| (f.vehicles.x.to_bits(), f.vehicles.y.to_bits())).collect::<Vec<_>>();
        assert_eq!(pushes(&world), pushes(&fresh));
        if on {
            assert!(world.forces().iter().any(|f| f.vehicles != formation_core::Vec2::zeros()), "no push to compare");
        }
    }
}

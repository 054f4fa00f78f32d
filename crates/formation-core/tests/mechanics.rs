//! Independent checks of the mechanics, through the public core API: rest,
//! the double integrator at the handle point, RK4's order, determinism,
//! faults, contacts and commands.

use formation_core::presets;
use formation_core::vehicle::rk4_step;
use formation_core::{
    ContactKind, FormationSpec, LeaderMode, ObstacleId, ObstacleShape, SimEvent, SimParameters, Vec2, VehicleState,
    VehicleStatus, World, WorldSpec,
};

fn world_in_place(formation: FormationSpec, leader: Vec2, params: SimParameters) -> WorldSpec {
    let f = formation_core::Formation::new(formation.clone()).unwrap();
    let l = params.vehicle.handle_distance;
    WorldSpec {
        vehicles: f
            .shape()
            .iter()
            .enumerate()
            .map(|(i, s)| VehicleState::at_rest_with_handle(leader + s, i as f64, l))
            .collect(),
        formation,
        params,
        obstacles: vec![],
        leader_position: leader,
        leader_mode: LeaderMode::Hold,
        failures: Vec::new(),
    }
}

#[test]
fn a_formation_at_rest_stays_at_rest() {
    for formation in [
        FormationSpec::circle(12, 10.0, 2, 0.0),
        FormationSpec::paper_triangle(8.0, 6.0),
        FormationSpec::grid(4, 5, 3.0, 0.7),
    ] {
        let spec = world_in_place(formation, Vec2::new(3.0, -4.0), SimParameters::default());
        let start = spec.vehicles.clone();
        let mut world = World::new(spec).unwrap();
        for _ in 0..2000 {
            world.step();
        }
        for (a, b) in start.iter().zip(world.vehicles()) {
            assert!((a.position() - b.position()).norm() < 1e-12 && b.speed.abs() < 1e-12 && b.omega.abs() < 1e-12);
        }
        assert!(world.metrics().formation_error_max < 1e-12);
    }
}

/// With `u` held, the handle point is a double integrator: after time `t`
/// it is at `h0 + ḣ0 t + u t² / 2`.
#[test]
fn the_handle_point_obeys_hddot_equals_u() {
    let l = 0.5;
    let cases = [
        (VehicleState { x: 0.0, y: 0.0, theta: 0.3, speed: 1.0, omega: 0.2 }, Vec2::new(0.4, -0.7)),
        (VehicleState { x: 5.0, y: -2.0, theta: -2.5, speed: 0.0, omega: 0.0 }, Vec2::new(-1.0, 1.0)),
        (VehicleState { x: 1.0, y: 1.0, theta: 3.0, speed: -0.5, omega: 1.5 }, Vec2::new(0.0, 0.3)),
    ];
    for (x0, u) in cases {
        let (h0, hd0) = (x0.handle_point(l), x0.handle_velocity(l));
        let dt = 0.01;
        let mut x = x0;
        for _ in 0..100 {
            let (s, c) = x.theta.sin_cos();
            x = rk4_step(&x, c, s, u, l, dt);
        }
        let t = 1.0;
        let want_h = h0 + hd0 * t + u * (t * t / 2.0);
        let want_hd = hd0 + u * t;
        let (eh, ev) = ((x.handle_point(l) - want_h).norm(), (x.handle_velocity(l) - want_hd).norm());
        eprintln!("ḧ = u: position error {eh:.1e}, velocity error {ev:.1e} after 1 s at dt = 0.01");
        assert!(eh < 1e-8 && ev < 1e-8);
    }
}

#[test]
fn rk4_error_falls_at_fourth_order() {
    // The heading's zero dynamics have no closed form, so measure against
    // a run at a far finer step.
    let l = 0.5;
    let x0 = VehicleState { x: 0.0, y: 0.0, theta: 0.1, speed: 0.8, omega: 0.9 };
    let u = Vec2::new(0.3, -0.6);
    let integrate = |dt: f64| {
        let steps = (4.0 / dt).round() as usize;
        let mut x = x0;
        for _ in 0..steps {
            let (s, c) = x.theta.sin_cos();
            x = rk4_step(&x, c, s, u, l, dt);
        }
        x
    };
    let reference = integrate(0.4 / 1024.0);
    let err = |x: VehicleState| {
        ((x.x - reference.x).powi(2)
            + (x.y - reference.y).powi(2)
            + (x.theta - reference.theta).powi(2)
            + (x.speed - reference.speed).powi(2)
            + (x.omega - reference.omega).powi(2))
        .sqrt()
    };
    let errors: Vec<f64> = [0.4, 0.2, 0.1, 0.05].iter().map(|&dt| err(integrate(dt))).collect();
    for pair in errors.windows(2) {
        let order = (pair[0] / pair[1]).log2();
        eprintln!("RK4: error {:.3e} -> {:.3e} as dt halves: order {order:.2}", pair[0], pair[1]);
        assert!((3.6..4.6).contains(&order), "observed order {order}");
    }
}

fn run_with_commands(seed: u64) -> Vec<VehicleState> {
    let mut world = World::new(presets::spec("paper-fig10-passage", seed).unwrap()).unwrap();
    for tick in 0..3000 {
        command_at(&mut world, tick);
        world.step();
    }
    world.vehicles().to_vec()
}

/// The commands of a passage run with an obstacle and a moving leader:
/// what tick `tick` takes before its step.
fn command_at(world: &mut World, tick: u64) {
    match tick {
        500 => world
            .add_obstacle(ObstacleId(99), ObstacleShape::Circle { center: Vec2::new(-10.0, 5.0), radius: 2.0 })
            .unwrap(),
        900 => world.translate_obstacle(ObstacleId(99), Vec2::new(0.0, 10.0)).unwrap(),
        // Given twice, as a client may.
        1200 | 1203 => world.set_leader_mode(LeaderMode::Velocity { velocity: Vec2::new(0.2, 0.1) }).unwrap(),
        1500 => world.set_leader_mode(LeaderMode::GoTo { target: Vec2::new(20.0, 0.0), speed: Some(0.3) }).unwrap(),
        2000 => {
            world.remove_obstacle(ObstacleId(99)).unwrap();
        }
        _ => {}
    }
}

#[test]
fn a_copy_of_a_world_steps_on_bit_for_bit_as_the_original() {
    let bits = |w: &World| -> Vec<u64> {
        let m = w.metrics();
        w.vehicles()
            .iter()
            .flat_map(|s| [s.x, s.y, s.theta, s.speed, s.omega])
            .chain([m.time, m.formation_error_max, m.formation_error_rms])
            .map(f64::to_bits)
            .collect()
    };
    let mut original = World::new(presets::spec("paper-fig10-passage", 3).unwrap()).unwrap();
    // Copies made before the obstacle comes, while it is there, and while
    // the leader moves.
    let mut copies = Vec::new();
    for tick in 0..3000u64 {
        if [0, 700, 1300].contains(&tick) {
            copies.push((tick, original.clone()));
        }
        command_at(&mut original, tick);
        original.step();
    }
    for (start, mut copy) in copies {
        assert_eq!(copy.tick(), start);
        for tick in start..3000 {
            command_at(&mut copy, tick);
            copy.step();
        }
        assert_eq!(copy.tick(), original.tick());
        assert_eq!(bits(&copy), bits(&original), "the copy made at tick {start}");
    }
    // And a copy given another command goes its own way.
    let mut other = World::new(presets::spec("paper-fig10-passage", 3).unwrap()).unwrap();
    for tick in 0..3000u64 {
        if tick != 900 {
            command_at(&mut other, tick);
        }
        other.step();
    }
    assert_ne!(bits(&other), bits(&original));
}

#[test]
fn the_same_spec_and_commands_give_bit_identical_states() {
    let a = run_with_commands(1);
    let b = run_with_commands(1);
    let bits = |v: &[VehicleState]| -> Vec<u64> {
        v.iter().flat_map(|s| [s.x, s.y, s.theta, s.speed, s.omega]).map(f64::to_bits).collect()
    };
    assert_eq!(bits(&a), bits(&b));
    // And random starts depend on the seed.
    let c = World::new(presets::spec("paper-fig6-diamond", 1).unwrap()).unwrap().vehicles().to_vec();
    let d = World::new(presets::spec("paper-fig6-diamond", 2).unwrap()).unwrap().vehicles().to_vec();
    assert_ne!(bits(&c), bits(&d));
}

#[test]
fn a_runaway_vehicle_is_flagged_held_and_reported_while_the_rest_run_on() {
    let params = SimParameters { runaway_speed: 50.0, ..SimParameters::default() };
    let mut spec = world_in_place(FormationSpec::line(4, 5.0, 0.0), Vec2::zeros(), params);
    spec.vehicles[2].speed = 49.9;
    spec.vehicles[2].omega = 0.0;
    spec.params.gains.clip = 10.0;
    spec.params.gains.k_f = 0.0;
    // Pull vehicle 2 hard along its heading so it passes the limit.
    spec.formation.vehicles[2].leader_offset = Some(Vec2::new(-1.0e6, 0.0));
    spec.formation.allow_inconsistent = true;
    spec.vehicles[2].theta = std::f64::consts::PI;
    let mut world = World::new(spec).unwrap();
    let mut faulted_at = None;
    for _ in 0..50 {
        world.step();
        for e in world.events() {
            if let SimEvent::VehicleFaulted { vehicle, tick, .. } = e {
                faulted_at = Some((*vehicle, *tick));
            }
        }
    }
    let (vehicle, tick) = faulted_at.expect("the vehicle is flagged");
    assert_eq!(vehicle, 2);
    assert!(matches!(world.status()[2], VehicleStatus::Faulted(_)));
    let held = world.vehicles().get(2);
    assert_eq!((held.speed, held.omega), (0.0, 0.0));
    assert_eq!(world.metrics().faulted, 1);
    eprintln!("runaway flagged at tick {tick}; held at {:?}", held.position());
    for v in world.vehicles() {
        assert!(v.is_finite());
    }
    for f in world.forces().iter() {
        assert!(f.control.x.is_finite() && f.control.y.is_finite() && f.force.is_finite() && f.torque.is_finite());
    }
    // The held vehicle stays put; the others keep moving.
    let before = world.vehicles().to_vec();
    world.step();
    assert_eq!(world.vehicles().get(2), before[2]);
}

#[test]
fn contacts_are_events_with_who_and_when() {
    let mut params = SimParameters::default();
    params.gains.k_ob = 0.0; // nothing keeps the vehicles off the obstacle
    let mut spec = world_in_place(FormationSpec::line(2, 3.0, 0.0), Vec2::new(0.0, 0.0), params);
    // A wall the line must cross to reach its leader at (0, 20).
    spec.leader_position = Vec2::new(0.0, 20.0);
    spec.formation = FormationSpec::line(2, 0.6, 0.0); // places 0.6 apart: the discs overlap
    spec.obstacles =
        vec![(ObstacleId(7), ObstacleShape::Polyline { vertices: vec![Vec2::new(-10.0, 8.0), Vec2::new(10.0, 8.0)] })];
    let mut world = World::new(spec).unwrap();
    let mut contacts = Vec::new();
    for _ in 0..1500 {
        world.step();
        for e in world.events() {
            if let SimEvent::Contact(c) = e {
                contacts.push(*c);
            }
        }
    }
    let vo: Vec<_> = contacts.iter().filter(|c| matches!(c.kind, ContactKind::VehicleObstacle { .. })).collect();
    let vv: Vec<_> = contacts.iter().filter(|c| matches!(c.kind, ContactKind::VehicleVehicle { .. })).collect();
    assert_eq!(vo.len(), 2, "{contacts:?}");
    for c in &vo {
        assert!(matches!(c.kind, ContactKind::VehicleObstacle { obstacle: ObstacleId(7), .. }));
        assert!(c.tick > 0 && (c.time - c.tick as f64 * 0.1).abs() < 1e-9);
    }
    assert!(vv.iter().any(|c| c.kind == ContactKind::VehicleVehicle { a: 0, b: 1 }));
    let m = world.metrics();
    assert_eq!(m.vehicle_obstacle_contacts, 2);
    assert_eq!(m.contacts, m.vehicle_obstacle_contacts + m.vehicle_vehicle_contacts);
}

#[test]
fn vehicle_contacts_at_100k_vehicles_find_exactly_the_planted_pairs() {
    // 100,000 vehicles 3 apart on a grid, with three pairs moved to overlap.
    let n = 100_000;
    let cols = 400;
    let mut vehicles: Vec<VehicleState> =
        (0..n).map(|i| VehicleState::at_rest(3.0 * (i % cols) as f64, 3.0 * (i / cols) as f64, 0.0)).collect();
    for &(a, b) in &[(10usize, 11usize), (5000, 5400), (99_998, 99_999)] {
        let p = vehicles[a].position() + Vec2::new(0.4, 0.3);
        vehicles[b] = VehicleState::at_rest(p.x, p.y, 0.0);
    }
    let spec = WorldSpec {
        vehicles: vehicles.clone(),
        formation: FormationSpec::grid(n / cols, cols, 3.0, 0.0),
        params: SimParameters::default(),
        obstacles: vec![],
        leader_position: Vec2::zeros(),
        leader_mode: LeaderMode::Hold,
        failures: Vec::new(),
    };
    let world = World::new(spec).unwrap();
    let mut pairs: Vec<(usize, usize)> = world
        .events()
        .iter()
        .filter_map(|e| match e {
            SimEvent::Contact(c) => match c.kind {
                ContactKind::VehicleVehicle { a, b } => Some((a, b)),
                _ => None,
            },
            _ => None,
        })
        .collect();
    pairs.sort();
    assert_eq!(pairs, vec![(10, 11), (5000, 5400), (99_998, 99_999)]);
}

#[test]
fn bad_commands_change_nothing() {
    let mut world = World::new(presets::spec("paper-fig10-passage", 1).unwrap()).unwrap();
    for _ in 0..10 {
        world.step();
    }
    let before_obstacles: Vec<_> = world.obstacles().iter().map(|(id, s)| (id, s.clone())).collect();
    let before_mode = world.leader().mode;
    assert!(world.add_obstacle(ObstacleId(1), ObstacleShape::Circle { center: Vec2::zeros(), radius: 1.0 }).is_err());
    assert!(world.replace_obstacle(ObstacleId(2), ObstacleShape::Polygon { vertices: vec![Vec2::zeros()] }).is_err());
    assert!(world.remove_obstacle(ObstacleId(1234)).is_err());
    assert!(world.set_leader_mode(LeaderMode::GoTo { target: Vec2::new(f64::NAN, 0.0), speed: None }).is_err());
    let mut gains = world.params().gains;
    gains.k_vl = -1.0;
    let e = world.set_gains(gains).unwrap_err();
    assert_eq!(e.field, "gains.k_vl");
    let after: Vec<_> = world.obstacles().iter().map(|(id, s)| (id, s.clone())).collect();
    assert_eq!(before_obstacles, after);
    assert_eq!(world.leader().mode, before_mode);
    assert_eq!(world.params().gains.k_vl, 0.01);
}

#[test]
fn bad_specs_name_the_field() {
    let good = presets::spec("paper-fig6-diamond", 1).unwrap();
    let field = |spec: WorldSpec| World::new(spec).err().expect("rejected").field();
    let mut s = good.clone();
    s.vehicles.pop();
    assert_eq!(field(s), "vehicles");
    let mut s = good.clone();
    s.vehicles[1].theta = f64::NAN;
    assert_eq!(field(s), "vehicles[1].theta");
    let mut s = good.clone();
    s.params.dt = 0.0;
    assert_eq!(field(s), "dt");
    let mut s = good.clone();
    s.obstacles.push((ObstacleId(1), ObstacleShape::Circle { center: Vec2::zeros(), radius: 0.0 }));
    assert_eq!(field(s), "obstacles[0].radius");
    let mut s = good.clone();
    s.leader_mode = LeaderMode::Path { waypoints: vec![], speed: 0.5, looping: false };
    assert_eq!(field(s), "leader.waypoints");
    let mut s = good;
    s.formation.vehicles[0].neighbours[0].index = 0;
    assert_eq!(field(s), "formation.vehicles[0].neighbours[0].index");
}

#[test]
fn the_force_breakdown_adds_up_to_the_control() {
    let mut world = World::new(presets::spec("paper-fig10-passage", 1).unwrap()).unwrap();
    let mut saw_obstacle = false;
    for _ in 0..2500 {
        world.step();
        let clip = world.params().gains.clip;
        for f in world.forces().iter() {
            let sum = f.leader + f.neighbours + f.obstacles_rotated + f.damping;
            let clipped = Vec2::new(sum.x.clamp(-clip, clip), sum.y.clamp(-clip, clip));
            assert!((clipped - f.control).norm() < 1e-12);
            if f.obstacles_sensed > 0 {
                saw_obstacle = true;
                assert!((f.obstacles.norm() - f.obstacles_rotated.norm()).abs() < 1e-9);
            }
        }
    }
    assert!(saw_obstacle);
}

#[test]
fn a_body_larger_than_the_sensing_range_still_reports_its_contact() {
    let mut params = SimParameters::default();
    params.vehicle.body_radius = 10.0;
    params.gains.sensing_range = 8.0;
    let mut spec = world_in_place(FormationSpec::line(1, 1.0, 0.0), Vec2::zeros(), params);
    // The obstacle is 9 from the axle: beyond sensing, inside the body.
    let q = spec.vehicles[0].position();
    spec.obstacles = vec![(ObstacleId(3), ObstacleShape::Circle { center: q + Vec2::new(0.0, 10.0), radius: 1.0 })];
    let mut world = World::new(spec).unwrap();
    let c = world.clearance(0).expect("clearance reported");
    assert!((c + 1.0).abs() < 1e-9, "clearance {c}");
    assert_eq!(world.metrics().vehicle_obstacle_contacts, 1);
    // The handle point is 9 from the obstacle, beyond the sensing range.
    world.step();
    assert_eq!(world.forces().get(0).obstacles_sensed, 0);
    assert_eq!(world.metrics().vehicle_obstacle_contacts, 1, "an ongoing contact is one event");
}

// Regressions of bugs found by trying the service.

#[test]
fn a_large_acceleration_bound_does_not_make_the_leader_jump_onto_its_target() {
    use formation_core::{LeaderParameters, VirtualLeader};
    // With max_accel 1e4 the braking snap radius 0.5·a·dt² is 50 units; the
    // leader used to jump from x = 49.9 to 100 in one step.
    let limits = LeaderParameters { max_speed: 1.0, max_accel: 1.0e4, teleop_timeout: 0.5, max_turn_rate: 1.0 };
    let mut l = VirtualLeader::new(Vec2::new(49.9, 0.0), limits);
    l.set_mode(LeaderMode::GoTo { target: Vec2::new(100.0, 0.0), speed: None }, 0.0).unwrap();
    let dt = 0.1;
    let mut steps = 0;
    while !l.state().arrived {
        let before = l.position();
        l.step(dt, steps as f64 * dt);
        let moved = (l.position() - before).norm();
        assert!(moved <= 1.0 * dt + 1e-9, "step {steps}: moved {moved} with max_speed 1 and dt {dt}");
        steps += 1;
        assert!(steps < 10_000, "never arrived");
    }
    assert_eq!(l.position(), Vec2::new(100.0, 0.0));
    assert!(steps >= 501, "50.1 units at 1 unit/s take at least 501 steps of 0.1 s, took {steps}");
}

#[test]
fn wrapping_an_angle_already_in_range_changes_nothing() {
    use formation_core::geometry::wrap_angle;
    use std::f64::consts::PI;
    let mut rng = formation_core::rng::SplitMix64::new(3);
    for _ in 0..100_000 {
        let a = rng.uniform(-PI, PI);
        if a > -PI {
            assert_eq!(wrap_angle(a).to_bits(), a.to_bits(), "{a}");
        }
    }
    for a in [PI, -1.0, -1e-300, -0.0, 0.0, 3.0, -PI + 1e-9] {
        assert_eq!(wrap_angle(a).to_bits(), a.to_bits(), "{a}");
    }
    // Out of range still wraps into (-π, π].
    assert_eq!(wrap_angle(-PI), PI);
    assert!((wrap_angle(3.0 * PI + 0.5) - (-PI + 0.5)).abs() < 1e-12);
}

#[test]
fn the_smallest_clearance_over_the_run_is_kept_beside_the_current_one() {
    // Fig. 9a (rotation off) comes within 0.39 of the block and then leaves it.
    let mut world = World::new(presets::spec("paper-fig9-corner-no-rotation", 1).unwrap()).unwrap();
    let mut seen: Option<f64> = world.metrics().min_clearance;
    for _ in 0..8000 {
        world.step();
        if let Some(c) = world.metrics().min_clearance {
            seen = Some(seen.map_or(c, |s: f64| s.min(c)));
        }
        assert_eq!(world.metrics().min_clearance_run, seen);
    }
    let run = world.metrics().min_clearance_run.unwrap();
    assert!(run < 1.0, "{run}");
    assert!(
        world.metrics().min_clearance.is_none_or(|now| now > run),
        "the current clearance is not the run's smallest"
    );
}

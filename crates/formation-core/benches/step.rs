//! Vehicle-steps per second of circle formations at N = 12 … 100,000, with
//! 0, 10 and 1,000 obstacles in the scene. Criterion reports the throughput
//! in elements per second, one element being one vehicle advanced one step.

use std::time::Duration;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use formation_core::rng::SplitMix64;
use formation_core::{FormationSpec, LeaderMode, ObstacleId, ObstacleShape, SimParameters, Vec2, VehicleState, World, WorldSpec};

/// A circle of `n` vehicles 3 apart, each started up to 1 away from its
/// place so that everything moves, with `obstacles` scattered over the area
/// around it, and the leader driving slowly across.
pub fn circle_world(n: usize, obstacles: usize, seed: u64) -> World {
    let mut rng = SplitMix64::new(seed);
    let radius = (3.0 * n as f64 / std::f64::consts::TAU).max(6.0);
    let formation = FormationSpec::circle(n, radius, 1, 0.0);
    let f = formation_core::Formation::new(formation.clone()).unwrap();
    let params = SimParameters::default();
    let vehicles = f
        .shape()
        .iter()
        .map(|s| {
            let h = s + Vec2::new(rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0));
            VehicleState::at_rest_with_handle(h, rng.uniform(-3.0, 3.0), params.vehicle.handle_distance)
        })
        .collect();
    let side = (2.0 * radius + 40.0).max(400.0);
    let scene = (0..obstacles as u64)
        .map(|i| {
            let c = Vec2::new(rng.uniform(-side / 2.0, side / 2.0), rng.uniform(-side / 2.0, side / 2.0));
            let shape = match i % 4 {
                0 => ObstacleShape::Circle { center: c, radius: rng.uniform(0.5, 3.0) },
                1 => ObstacleShape::Rectangle { center: c, half_extents: Vec2::new(2.0, 1.0), angle: rng.uniform(-3.0, 3.0) },
                2 => ObstacleShape::Polygon {
                    vertices: vec![c, c + Vec2::new(3.0, 0.0), c + Vec2::new(3.0, 3.0), c + Vec2::new(1.5, 1.0), c + Vec2::new(0.0, 3.0)],
                },
                _ => ObstacleShape::Polyline { vertices: vec![c, c + Vec2::new(4.0, 1.0), c + Vec2::new(6.0, -2.0)] },
            };
            (ObstacleId(i + 1), shape)
        })
        .collect();
    World::new(WorldSpec {
        params,
        vehicles,
        formation,
        obstacles: scene,
        leader_position: Vec2::zeros(),
        leader_mode: LeaderMode::Velocity { velocity: Vec2::new(0.0, 0.0) },
    })
    .unwrap()
}

fn step(c: &mut Criterion) {
    let mut group = c.benchmark_group("step");
    group.sample_size(10).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(2));
    for obstacles in [0usize, 10, 1000] {
        for n in [12usize, 100, 1_000, 10_000, 100_000] {
            let mut world = circle_world(n, obstacles, 1);
            // Let the start transient pass so the measured steps are typical.
            for _ in 0..20 {
                world.step();
            }
            group.throughput(Throughput::Elements(n as u64));
            group.bench_with_input(BenchmarkId::new(format!("obstacles-{obstacles}"), n), &n, |b, _| b.iter(|| world.step()));
        }
    }
    group.finish();
}

criterion_group!(benches, step);
criterion_main!(benches);

//! Vehicle-steps per second of circle formations at N = 12 … 100,000, with
//! 0, 10 and 1,000 obstacles in the scene, and of large worlds on one and
//! two threads, and of a thousand small worlds stepped in turn (as a
//! server steps its sessions). Criterion reports the throughput
//! in elements per second, one element being one vehicle advanced one step.

use std::time::Duration;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use formation_core::presets::{load_circle, scattered_circle};
use std::sync::Arc;

use formation_core::World;
use scoped::Scoped;

#[path = "../tests/common/scoped.rs"]
mod scoped;

fn step(c: &mut Criterion) {
    let mut group = c.benchmark_group("step");
    group.sample_size(10).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(2));
    for obstacles in [0usize, 10, 1000] {
        for n in [12usize, 100, 1_000, 10_000, 100_000] {
            let mut world = World::new(scattered_circle(n, obstacles, 1)).unwrap();
            // Let the start transient pass so the measured steps are typical.
            for _ in 0..20 {
                world.step();
            }
            group.throughput(Throughput::Elements(n as u64));
            group.bench_with_input(BenchmarkId::new(format!("obstacles-{obstacles}"), n), &n, |b, _| {
                b.iter(|| world.step())
            });
        }
    }
    group.finish();
}

/// One large world split across threads: vehicle-steps per second at
/// N = 50,000 and 200,000 on one and on two threads.
fn threads(c: &mut Criterion) {
    let mut group = c.benchmark_group("threads");
    group.sample_size(10).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(3));
    for obstacles in [0usize, 1000] {
        for n in [50_000usize, 200_000] {
            for threads in [1usize, 2] {
                let mut world = World::new(scattered_circle(n, obstacles, 1)).unwrap();
                world.set_parallel(Some(Arc::new(Scoped(threads))));
                for _ in 0..20 {
                    world.step();
                }
                group.throughput(Throughput::Elements(n as u64));
                let id = BenchmarkId::new(format!("obstacles-{obstacles}/threads-{threads}"), n);
                group.bench_with_input(id, &n, |b, _| b.iter(|| world.step()));
            }
        }
    }
    group.finish();
}

/// Many small worlds stepped in turn, as a server steps its sessions:
/// 1,000 of the load tool's worlds (`presets::load_circle`: 12 vehicles
/// round a looping leader, four obstacles), warmed up for 30 s, one step
/// of each per iteration, so that every world is cold in the cache when
/// its turn comes. Throughput in vehicle-steps per second, as above.
fn many(c: &mut Criterion) {
    let mut group = c.benchmark_group("many");
    group.sample_size(10).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(3));
    for (worlds, n) in [(1usize, 12usize), (1_000, 12)] {
        let mut all: Vec<World> =
            (0..worlds as u64).map(|i| World::new(load_circle(n, 50.0, i + 1)).unwrap()).collect();
        for w in &mut all {
            for _ in 0..1500 {
                w.step();
            }
        }
        group.throughput(Throughput::Elements((worlds * n) as u64));
        group.bench_with_input(BenchmarkId::new(format!("worlds-{worlds}"), n), &n, |b, _| {
            b.iter(|| {
                for w in &mut all {
                    w.step();
                }
            })
        });
    }
    group.finish();
}

criterion_group!(benches, step, threads, many);
criterion_main!(benches);

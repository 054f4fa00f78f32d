//! Vehicle-steps per second of circle formations at N = 12 … 100,000, with
//! 0, 10 and 1,000 obstacles in the scene, and of large worlds on one and
//! two threads. Criterion reports the throughput
//! in elements per second, one element being one vehicle advanced one step.

use std::time::Duration;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use formation_core::presets::scattered_circle;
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
            group.bench_with_input(BenchmarkId::new(format!("obstacles-{obstacles}"), n), &n, |b, _| b.iter(|| world.step()));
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

criterion_group!(benches, step, threads);
criterion_main!(benches);

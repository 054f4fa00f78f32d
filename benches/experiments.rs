//! The batch stepper: one experiment run (a world stepped to its end and
//! measured on the way, as an experiment's thread does it) against the
//! same world stepped bare, for the paper's triangle (6 vehicles) and
//! passage (12 vehicles), 200 steps each. The difference is what
//! measuring a run costs; the throughput is in vehicle-steps.

use std::sync::atomic::{AtomicBool, AtomicU64};

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use formation_core::{presets, World};
use formation_server::experiments::run::{run, Rules};
use formation_server::wire::Settle;

const STEPS: u64 = 200;

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("experiment_run");
    for preset in ["paper-fig8b-triangle", "paper-fig10-passage"] {
        let spec = || presets::spec(preset, 1).expect("a preset");
        let n = World::new(spec()).expect("a world").len() as u64;
        g.throughput(Throughput::Elements(STEPS * n));
        g.bench_with_input(BenchmarkId::new("measured", preset), &preset, |b, _| {
            let (cancel, counted) = (AtomicBool::new(false), AtomicU64::new(0));
            let rules = Rules { steps: STEPS, settle: Settle::default(), stop_when_settled: false };
            b.iter_batched(
                || World::new(spec()).expect("a world"),
                |w| run(w, rules, &cancel, &counted),
                criterion::BatchSize::SmallInput,
            )
        });
        g.bench_with_input(BenchmarkId::new("bare", preset), &preset, |b, _| {
            b.iter_batched(
                || World::new(spec()).expect("a world"),
                |mut w| {
                    for _ in 0..STEPS {
                        w.step();
                    }
                    w
                },
                criterion::BatchSize::SmallInput,
            )
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);

//! Recording cost: encoding and writing one recorded state (all four
//! per-state topics, zstd chunks closed every second of states at 10 Hz)
//! against the number of vehicles, and the bytes on disk per
//! vehicle-second, printed once per size. Then the same with many
//! recordings written side by side by one thread, one state of each in
//! turn, as a recorder thread writes them when a server runs a thousand
//! sessions: each state then finds its recording's compressor cold.

use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use formation_core::formation::FormationSpec;
use formation_core::rng::SplitMix64;
use formation_core::{LeaderMode, ObstacleId, ObstacleShape, SimParameters, Vec2, VehicleState, World, WorldSpec};
use formation_server::sinks::recorder::{
    state_record, write_recording, LocalRecordings, Record, RecorderConfig, StartInfo,
};

/// The load tool's kind of session: a circle formation started at random,
/// following a leader round a square with an obstacle near each side.
fn world(n: usize) -> World {
    let mut rng = SplitMix64::new(7);
    let radius = (3.0 * n as f64 / std::f64::consts::TAU).max(10.0);
    let formation = FormationSpec::circle(n, radius, 2, 0.0);
    let spread = 2.0 * radius;
    let vehicles = (0..n)
        .map(|_| {
            VehicleState::at_rest(rng.uniform(-spread, spread), rng.uniform(-spread, spread), rng.uniform(-3.0, 3.0))
        })
        .collect();
    let side = 6.0 * radius;
    let square = [Vec2::new(-side, -side), Vec2::new(side, -side), Vec2::new(side, side), Vec2::new(-side, side)];
    let obstacles = square
        .iter()
        .enumerate()
        .map(|(i, &c)| (ObstacleId(i as u64 + 1), ObstacleShape::Circle { center: c * 0.5, radius: 4.0 }))
        .collect();
    World::new(WorldSpec {
        params: SimParameters::default(),
        vehicles,
        formation,
        obstacles,
        leader_position: Vec2::zeros(),
        leader_mode: LeaderMode::Path { waypoints: square.to_vec(), speed: 1.0, looping: true },
        failures: Vec::new(),
    })
    .unwrap()
}

fn start(w: &World, session: u64) -> StartInfo {
    StartInfo::for_world(w, session, None, "{}".into(), 1_700_000_000_000_000_000 + session)
}

/// States as a server records them: a world stepping at 50 Hz, warmed up
/// for 30 s so that everything moves, recorded every fifth step (10 Hz).
fn states(n: usize, count: u64) -> (Vec<Record>, World) {
    let mut w = world(n);
    w.set_dt(0.02).unwrap();
    for _ in 0..1500 {
        w.step();
    }
    let records = (0..count)
        .map(|_| {
            for _ in 0..5 {
                w.step();
            }
            state_record(&w)
        })
        .collect();
    (records, w)
}

fn bench(c: &mut Criterion) {
    let dir = std::env::temp_dir().join(format!("formation-bench-record-{}", std::process::id()));
    let cfg = RecorderConfig { dir: dir.clone(), ..Default::default() };
    let mut group = c.benchmark_group("record_state");
    group.measurement_time(Duration::from_secs(5)).sample_size(10);
    let mut session = 0;
    for n in [12usize, 100, 1000] {
        // Bytes per vehicle-second, from 60 s of sim time recorded at 10 Hz.
        let (records, w) = states(n, 600);
        session += 1;
        let (path, bytes) = write_recording(&cfg, start(&w, session), records).unwrap();
        std::fs::remove_file(path).unwrap();
        println!(
            "record_state/{n}: {:.0} bytes on disk per vehicle-second at 10 states/s",
            bytes as f64 / (n as f64 * 60.0)
        );
        group.throughput(Throughput::Elements(1));
        group.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, &n| {
            b.iter_custom(|iters| {
                let (records, w) = states(n, iters);
                session += 1;
                let t = Instant::now();
                let (path, _) = write_recording(&cfg, start(&w, session), records).unwrap();
                let elapsed = t.elapsed();
                std::fs::remove_file(path).unwrap();
                elapsed
            })
        });
    }
    group.finish();

    // States of 12 vehicles, recording after recording.
    let mut group = c.benchmark_group("record_state_side_by_side");
    group.measurement_time(Duration::from_secs(10)).sample_size(10);
    let (states12, w) = states(12, 1000);
    for recordings in [1usize, 100, 500] {
        group.throughput(Throughput::Elements(recordings as u64));
        group.bench_with_input(BenchmarkId::new("recordings", recordings), &recordings, |b, &k| {
            b.iter_custom(|rounds| {
                session += 1;
                side_by_side(&cfg, &w, &states12, session, k, 1, rounds)
            })
        });
    }
    group.finish();

    // The same, with each recording's states written in runs of `batch`
    // (a writer that takes what waits for it and groups it by recording):
    // its compressor and buffers stay in the cache for the run.
    let mut group = c.benchmark_group("record_state_grouped");
    group.measurement_time(Duration::from_secs(10)).sample_size(10);
    for (recordings, batch) in [(500usize, 1u64), (500, 5), (500, 10)] {
        group.throughput(Throughput::Elements(recordings as u64));
        group.bench_with_input(BenchmarkId::new(format!("recordings-{recordings}"), batch), &batch, |b, &batch| {
            b.iter_custom(|rounds| {
                session += 1;
                side_by_side(&cfg, &w, &states12, session, recordings, batch, rounds)
            })
        });
    }
    group.finish();
    let _ = std::fs::remove_dir_all(dir);
}

/// Writes `rounds` states to each of `recordings` recordings side by side
/// on this thread, each recording's in runs of `batch`; the time it took,
/// the files removed after.
fn side_by_side(
    cfg: &RecorderConfig,
    w: &World,
    states: &[Record],
    session: u64,
    recordings: usize,
    batch: u64,
    rounds: u64,
) -> Duration {
    let starts = (0..recordings).map(|i| start(w, 1_000_000 * session + i as u64)).collect();
    let mut rec = LocalRecordings::create(cfg, starts).unwrap();
    let t = Instant::now();
    let mut round = 0;
    while round < rounds {
        let run = batch.min(rounds - round);
        for i in 0..recordings {
            for r in round..round + run {
                rec.write(i, states[r as usize % states.len()].clone()).unwrap();
            }
        }
        round += run;
    }
    let files = rec.finish().unwrap();
    let elapsed = t.elapsed();
    for (path, _) in files {
        std::fs::remove_file(path).unwrap();
    }
    elapsed
}

criterion_group!(benches, bench);
criterion_main!(benches);

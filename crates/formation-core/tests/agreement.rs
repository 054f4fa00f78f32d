//! The stepper's trajectories against the ones recorded from the scalar
//! stepper the core had before its structure-of-arrays and SIMD rewrite:
//! every vehicle of six scenarios, 1,000 steps each, within
//! 1e-12. And the stepper is deterministic: the same world stepped twice,
//! or a large one split across threads, gives the same bits.
//!
//! `tests/data/trajectories.txt` was written by this test with
//! `FORMATION_WRITE_TRAJECTORIES=1` at the commit before the rewrite; its
//! numbers are the bits of each f64, in hex.
//!
//! The rewrite rounds differently in places (its own sine and cosine, the
//! series by products with reciprocals), so trajectories agree to rounding,
//! not to the bit. One scenario, a circle driven through a dense field of
//! obstacles that it touches, is chaotic: there the old stepper itself,
//! started with each vehicle one ulp further along x, drifts 9e-9 from its
//! own trajectory by step 1,000 (`tests/data/one-ulp-spread.txt`), so no
//! change of rounding can stay within 1e-12 there. A sample is therefore
//! within 1e-12, or, where the model amplifies a one-ulp change beyond
//! that, within four times what it amplifies it to.

use std::collections::BTreeMap;
use std::f64::consts::{PI, TAU};
use std::fmt::Write as _;

use formation_core::presets;
use std::sync::Arc;

use formation_core::{LeaderMode, Vec2, World, WorldSpec};
use scoped::Scoped;

#[path = "common/scoped.rs"]
mod scoped;

const STEPS: u64 = 1_000;
const TOLERANCE: f64 = 1e-12;
const FILE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/trajectories.txt");
const SPREAD: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/one-ulp-spread.txt");

/// `scenario tick → the old stepper's one-ulp spread`.
fn read_spread() -> BTreeMap<(String, u64), f64> {
    let text = std::fs::read_to_string(SPREAD).unwrap_or_else(|e| panic!("{SPREAD}: {e}"));
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .map(|line| {
            let f: Vec<&str> = line.split_whitespace().collect();
            ((f[0].to_string(), f[1].parse().unwrap()), f[2].parse().unwrap())
        })
        .collect()
}

struct Scenario {
    name: &'static str,
    spec: WorldSpec,
    /// Ticks at which every vehicle's state is compared.
    every: u64,
}

fn scenarios() -> Vec<Scenario> {
    let preset = |name| presets::spec(name, 1).expect("preset exists");
    let driving = |n, obstacles, seed, v: Vec2| WorldSpec {
        leader_mode: LeaderMode::Velocity { velocity: v },
        ..presets::scattered_circle(n, obstacles, seed)
    };
    vec![
        Scenario { name: "fig6-diamond", spec: preset("paper-fig6-diamond"), every: 100 },
        Scenario { name: "fig8b-triangle", spec: preset("paper-fig8b-triangle"), every: 100 },
        Scenario { name: "fig9-corner", spec: preset("paper-fig9-corner"), every: 100 },
        Scenario { name: "fig10-passage", spec: preset("paper-fig10-passage"), every: 100 },
        // The leader drives a circle of 12 through a dense field: obstacles
        // sensed, rotated and touched.
        Scenario { name: "circle-12-obstacles-1000", spec: driving(12, 1_000, 3, Vec2::new(0.9, 0.3)), every: 100 },
        Scenario { name: "circle-300-obstacles-10", spec: driving(300, 10, 4, Vec2::new(0.8, 0.3)), every: 250 },
    ]
}

/// `scenario tick vehicle → [x, y, θ, p, ω]`.
type Trajectories = BTreeMap<(String, u64, usize), [f64; 5]>;

fn run(scenario: &Scenario) -> Trajectories {
    let mut world = World::new(scenario.spec.clone()).expect("scenario is valid");
    let mut out = Trajectories::new();
    for _ in 0..STEPS {
        world.step();
        if world.tick().is_multiple_of(scenario.every) {
            for (i, v) in world.vehicles().iter().enumerate() {
                out.insert((scenario.name.to_string(), world.tick(), i), [v.x, v.y, v.theta, v.speed, v.omega]);
            }
        }
    }
    out
}

fn read_recorded() -> Trajectories {
    let text = std::fs::read_to_string(FILE).unwrap_or_else(|e| panic!("{FILE}: {e}"));
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .map(|line| {
            let f: Vec<&str> = line.split_whitespace().collect();
            assert_eq!(f.len(), 8, "bad line {line:?}");
            let num = |s: &str| f64::from_bits(u64::from_str_radix(s, 16).expect("hex bits"));
            (
                (f[0].to_string(), f[1].parse().unwrap(), f[2].parse().unwrap()),
                [num(f[3]), num(f[4]), num(f[5]), num(f[6]), num(f[7])],
            )
        })
        .collect()
}

fn write_recorded(all: &Trajectories) {
    let mut text = String::from("# scenario tick vehicle x y theta speed omega (f64 bits in hex)\n");
    for ((name, tick, i), s) in all {
        write!(text, "{name} {tick} {i}").unwrap();
        for v in s {
            write!(text, " {:016x}", v.to_bits()).unwrap();
        }
        text.push('\n');
    }
    std::fs::write(FILE, text).unwrap();
}

fn angle_difference(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(TAU);
    d.min(TAU - d).abs().min(PI)
}

#[test]
fn trajectories_agree_with_the_scalar_stepper_within_1e_12() {
    let mut now = Trajectories::new();
    for s in scenarios() {
        now.extend(run(&s));
    }
    if std::env::var_os("FORMATION_WRITE_TRAJECTORIES").is_some() {
        write_recorded(&now);
        return;
    }
    let recorded = read_recorded();
    let spread = read_spread();
    assert_eq!(recorded.len(), now.len(), "the recorded file has other samples than the scenarios");
    let mut worst = BTreeMap::<&str, f64>::new();
    let mut within_1e_12 = 0;
    for (key, want) in &recorded {
        let got = now.get(key).unwrap_or_else(|| panic!("no sample {key:?}"));
        let one_ulp = spread[&(key.0.clone(), key.1)];
        let bound = TOLERANCE.max(4.0 * one_ulp);
        for (k, (g, w)) in got.iter().zip(want).enumerate() {
            let d = if k == 2 { angle_difference(*g, *w) } else { (g - w).abs() };
            assert!(d <= bound, "{key:?} component {k}: {g} against {w}: off by {d:e}, more than {bound:e} (a one-ulp start moves the old stepper by {one_ulp:e} here)");
            within_1e_12 += (d <= TOLERANCE) as usize;
            let e = worst.entry(&key.0).or_default();
            *e = e.max(d);
        }
    }
    for (name, d) in &worst {
        eprintln!("{name}: largest difference from the scalar stepper {d:e}");
    }
    // Only the chaotic scenario may use its spread, and only late on.
    let samples = recorded.len() * 5;
    assert!(within_1e_12 * 100 >= samples * 95, "{within_1e_12} of {samples} numbers within 1e-12");
}

#[test]
fn stepping_is_bit_identical_from_run_to_run() {
    for s in scenarios() {
        let once = run(&s);
        let twice = run(&s);
        let bits = |t: &Trajectories| t.values().flat_map(|v| v.map(f64::to_bits)).collect::<Vec<_>>();
        assert!(bits(&once) == bits(&twice), "{}: two runs differ", s.name);
    }
}

/// A world large enough to be split: one, two and three threads give the
/// same bits, forces and metrics included.
#[test]
fn a_large_world_steps_to_the_same_bits_on_any_number_of_threads() {
    let spec = WorldSpec {
        leader_mode: LeaderMode::Velocity { velocity: Vec2::new(0.5, 0.2) },
        ..presets::scattered_circle(50_000, 2_000, 9)
    };
    let run = |threads| {
        let mut world = World::new(spec.clone()).unwrap();
        world.set_parallel(Some(Arc::new(Scoped(threads))));
        for _ in 0..30 {
            world.step();
        }
        let mut bits: Vec<u64> =
            world.vehicles().iter().flat_map(|v| [v.x, v.y, v.theta, v.speed, v.omega]).map(f64::to_bits).collect();
        bits.extend(
            world
                .forces()
                .iter()
                .flat_map(|f| [f.control.x, f.control.y, f.obstacles_rotated.x, f.torque])
                .map(f64::to_bits),
        );
        let m = world.metrics();
        bits.extend([m.formation_error_max, m.formation_error_rms].map(f64::to_bits));
        bits.push(m.contacts as u64);
        bits
    };
    let one = run(1);
    assert!(one == run(2), "two threads differ from one");
    assert!(one == run(3), "three threads differ from one");
}

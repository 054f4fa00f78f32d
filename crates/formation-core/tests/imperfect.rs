//! Beyond the paper: links that lose and delay, sensors that err, wheels
//! that saturate and lag, vehicles that fail. Each is deterministic from
//! the seed, and does what docs/model.md says.

#[path = "common/scoped.rs"]
mod scoped;

use std::sync::Arc;

use formation_core::imperfect::{wheel_speeds, LinkState};
use formation_core::{
    presets, ActuationParameters, CommParameters, Failure, LeaderMode, LossModel, ScheduledFailure, SensingParameters,
    SimEvent, SpecError, Vec2, World, WorldSpec,
};
use scoped::Scoped;

fn spec(name: &str) -> WorldSpec {
    presets::spec(name, 3).unwrap()
}

fn every_model() -> (CommParameters, SensingParameters, ActuationParameters) {
    (
        CommParameters {
            loss: Some(LossModel::GilbertElliott { p_gb: 0.05, p_bg: 0.3, loss_good: 0.05, loss_bad: 0.7 }),
            delay_min: 1,
            delay_max: 6,
            broadcast_hz: Some(5.0),
            range: Some(40.0),
        },
        SensingParameters { obstacle_sigma: 0.05, neighbour_sigma: 0.05, miss: 0.1 },
        ActuationParameters { wheel_base: 0.5, max_wheel_speed: Some(0.9), lag: 0.2 },
    )
}

fn with_every_model(mut s: WorldSpec, seed: u64) -> WorldSpec {
    let (c, n, a) = every_model();
    (s.params.comm, s.params.sensing, s.params.actuation, s.params.seed) = (Some(c), Some(n), Some(a), seed);
    s
}

fn bits(world: &World) -> Vec<u64> {
    world.vehicles().iter().flat_map(|v| [v.x, v.y, v.theta, v.speed, v.omega]).map(f64::to_bits).collect()
}

fn run(mut world: World, steps: u64) -> World {
    for _ in 0..steps {
        world.step();
    }
    world
}

/// Runs `world` for `duration` s: the world, and the last time its
/// largest formation error was 0.5 or more.
fn settle(mut world: World, duration: f64) -> (World, f64) {
    let mut last_unsettled = 0.0;
    for _ in 0..(duration / world.params().dt).round() as u64 {
        world.step();
        if world.metrics().formation_error_max >= 0.5 {
            last_unsettled = world.time();
        }
    }
    (world, last_unsettled)
}

#[test]
fn every_model_on_gives_the_same_bits_for_a_seed_and_others_for_another() {
    let once = run(World::new(with_every_model(spec("paper-fig10-passage"), 7)).unwrap(), 1500);
    let twice = run(World::new(with_every_model(spec("paper-fig10-passage"), 7)).unwrap(), 1500);
    assert!(bits(&once) == bits(&twice), "the same seed gave other bits");
    let other = run(World::new(with_every_model(spec("paper-fig10-passage"), 8)).unwrap(), 1500);
    assert!(bits(&once) != bits(&other), "another seed gave the same bits");
    let off = run(World::new(spec("paper-fig10-passage")).unwrap(), 1500);
    assert!(bits(&once) != bits(&off), "the models changed nothing");
    // Each model alone changes the run too.
    let (c, n, a) = every_model();
    for (what, change) in [
        ("comm", Box::new(move |s: &mut WorldSpec| s.params.comm = Some(c)) as Box<dyn Fn(&mut WorldSpec)>),
        ("sensing", Box::new(move |s: &mut WorldSpec| s.params.sensing = Some(n))),
        ("actuation", Box::new(move |s: &mut WorldSpec| s.params.actuation = Some(a))),
    ] {
        let mut s = spec("paper-fig10-passage");
        change(&mut s);
        let w = run(World::new(s).unwrap(), 1500);
        assert!(bits(&w) != bits(&off), "{what} alone changed nothing");
    }
}

#[test]
fn a_copy_of_a_world_with_every_model_on_steps_on_as_the_original() {
    let mut world = run(World::new(with_every_model(spec("paper-fig10-passage"), 2)).unwrap(), 400);
    world.set_failure(3, Some(Failure::Silent)).unwrap();
    let copy = world.clone();
    assert!(bits(&run(world, 500)) == bits(&run(copy, 500)));
}

#[test]
fn the_draws_do_not_depend_on_the_threads() {
    let mut spec = WorldSpec {
        leader_mode: LeaderMode::Velocity { velocity: Vec2::new(0.5, 0.2) },
        ..presets::scattered_circle(20_000, 800, 9)
    };
    let (c, n, a) = every_model();
    (spec.params.comm, spec.params.sensing, spec.params.actuation) = (Some(c), Some(n), Some(a));
    let run = |threads| {
        let mut world = World::new(spec.clone()).unwrap();
        world.set_parallel(Some(Arc::new(Scoped(threads))));
        bits(&run(world, 8))
    };
    assert!(run(1) == run(2), "two threads differ from one");
}

#[test]
fn thirty_percent_loss_with_five_steps_of_delay_still_settles_the_triangle() {
    let duration = presets::info("paper-fig8b-triangle").unwrap().duration;
    let (perfect, settled_perfect) = settle(World::new(spec("paper-fig8b-triangle")).unwrap(), duration);
    let mut s = spec("paper-fig8b-triangle");
    s.params.comm = Some(CommParameters {
        loss: Some(LossModel::Bernoulli { p: 0.3 }),
        delay_min: 5,
        delay_max: 5,
        ..CommParameters::default()
    });
    let (lossy, settled_lossy) = settle(World::new(s).unwrap(), duration);
    eprintln!(
        "settled by {settled_perfect:.1} s with perfect links, {settled_lossy:.1} s with 30 % loss and 5 steps of delay"
    );
    assert!(lossy.metrics().formation_error_max < 0.05, "{:?}", lossy.metrics());
    assert!(settled_lossy < duration - 20.0, "still unsettled at {settled_lossy} s");
    assert!(perfect.metrics().formation_error_max < 0.05);
    // About 70 % of what is sent gets through.
    let t = lossy.link_totals().unwrap();
    let ratio = t.delivered as f64 / t.sent as f64;
    assert!((ratio - 0.7).abs() < 0.02, "delivery ratio {ratio}");
    assert!(t.mean_age > 5.0, "mean age {}", t.mean_age);
}

#[test]
fn wheel_speeds_never_exceed_their_limit() {
    let mut s = spec("paper-fig10-passage");
    let limit = 0.4;
    s.params.actuation = Some(ActuationParameters { wheel_base: 0.5, max_wheel_speed: Some(limit), lag: 0.3 });
    let mut world = World::new(s).unwrap();
    let mut fastest = 0.0f64;
    for _ in 0..3000 {
        world.step();
        for v in world.vehicles().iter() {
            let (l, r) = wheel_speeds(v.speed, v.omega, 0.5);
            fastest = fastest.max(l.abs()).max(r.abs());
        }
    }
    assert!(fastest <= limit * (1.0 + 1e-12), "a wheel at {fastest}");
    assert!(fastest > limit * 0.999, "the limit was never reached ({fastest}): the test saw nothing");
}

#[test]
fn a_silent_vehicles_neighbours_hold_its_last_position() {
    let mut s = spec("paper-fig8b-triangle");
    s.failures = vec![ScheduledFailure { vehicle: 0, failure: Failure::Silent, at: 5.0, until: Some(30.0) }];
    let mut world = World::new(s).unwrap();
    assert!(world.links().is_none(), "links are modelled before anyone is silent");
    let mut failed_at = None;
    while world.time() < 5.0 + 1e-9 {
        world.step();
        if world.events().iter().any(|e| matches!(e, SimEvent::VehicleFailure { vehicle: 0, .. })) {
            failed_at = Some(world.tick());
        }
    }
    assert!(failed_at.is_some(), "no event said vehicle 0 went silent");
    let from_0 =
        |w: &World| -> Vec<Vec2> { w.links().unwrap().filter(|l| l.sender == Some(0)).map(|l| l.heard).collect() };
    let held = from_0(&world);
    assert!(!held.is_empty(), "vehicle 0 is nobody's neighbour");
    let h0 = world.handle_points().get(0);
    for _ in 0..200 {
        world.step();
        assert_eq!(from_0(&world), held, "a neighbour took in a new position of a silent vehicle");
        for l in world.links().unwrap().filter(|l| l.sender == Some(0) || l.receiver == 0) {
            assert_eq!(l.state, LinkState::Down);
        }
    }
    let moved = (world.handle_points().get(0) - h0).norm();
    assert!(moved > 0.05, "vehicle 0 did not move ({moved}), so holding its position proves nothing");
    assert_eq!(world.metrics().failing, 1);
    // At 30 s it speaks again; with no model of the links on, they are
    // no longer modelled.
    while world.time() < 30.0 + 1e-9 {
        world.step();
    }
    world.step();
    assert!(world.links().is_none());
    assert_eq!((world.metrics().failing, world.metrics().failures), (0, 1));
}

#[test]
fn a_vehicle_commanded_silent_has_its_links_down_before_the_next_step() {
    let mut s = spec("paper-fig8b-triangle");
    s.params.comm = Some(CommParameters { loss: Some(LossModel::Bernoulli { p: 0.3 }), ..CommParameters::default() });
    let mut world = run(World::new(s).unwrap(), 50);
    let ends = |w: &World| -> Vec<LinkState> {
        w.links().unwrap().filter(|l| l.sender == Some(1) || l.receiver == 1).map(|l| l.state).collect()
    };
    assert!(ends(&world).contains(&LinkState::Up), "none of vehicle 1's links was up: the test sees nothing");
    world.set_failure(1, Some(Failure::Silent)).unwrap();
    let now = ends(&world);
    assert!(!now.is_empty() && now.iter().all(|s| *s == LinkState::Down), "{now:?}");
    // And the others are as the last broadcast left them.
    assert!(world.links().unwrap().any(|l| l.state == LinkState::Up), "every link went down");
}

#[test]
fn a_stopped_vehicle_stays_put_and_a_drifting_one_keeps_its_speed_and_turn() {
    let mut world = run(World::new(spec("paper-fig10-passage")).unwrap(), 300);
    world.set_failure(1, Some(Failure::Stop)).unwrap();
    world.set_failure(2, Some(Failure::Drift)).unwrap();
    let (stopped, drifting) = (world.vehicles().get(1), world.vehicles().get(2));
    assert_eq!((stopped.speed, stopped.omega), (0.0, 0.0));
    for _ in 0..50 {
        world.step();
        let s = world.vehicles().get(1);
        assert_eq!((s.x, s.y, s.theta), (stopped.x, stopped.y, stopped.theta));
        let d = world.vehicles().get(2);
        assert!((d.speed - drifting.speed).abs() < 1e-12 && (d.omega - drifting.omega).abs() < 1e-12);
    }
    assert!((world.vehicles().get(2).position() - drifting.position()).norm() > 0.01, "the drifting one stood still");
    world.set_failure(1, None).unwrap();
    let before = world.vehicles().get(1);
    run(world.clone(), 20);
    let world = run(world, 20);
    assert_ne!(world.vehicles().get(1).position(), before.position(), "a recovered vehicle stays stopped");
}

#[test]
fn links_beyond_their_range_are_down_and_their_values_age() {
    let mut s = spec("paper-fig8b-triangle");
    s.params.comm = Some(CommParameters { range: Some(0.01), ..CommParameters::default() });
    let world = run(World::new(s).unwrap(), 30);
    for l in world.links().unwrap() {
        match l.sender {
            Some(_) => assert_eq!((l.state, l.age), (LinkState::Down, 29), "{l:?}"),
            // The leader's link has no range.
            None => assert_eq!((l.state, l.age), (LinkState::Up, 0), "{l:?}"),
        }
    }
}

#[test]
fn a_broadcast_rate_below_the_step_rate_ages_the_values_between_broadcasts() {
    let mut s = spec("paper-fig8b-triangle");
    s.params.comm = Some(CommParameters { broadcast_hz: Some(2.5), ..CommParameters::default() });
    let mut world = World::new(s).unwrap();
    let mut ages = Vec::new();
    for _ in 0..12 {
        world.step();
        ages.push(world.links().unwrap().next().unwrap().age);
    }
    // At 10 Hz, one broadcast every 4 steps.
    assert_eq!(ages, [0, 1, 2, 3, 0, 1, 2, 3, 0, 1, 2, 3]);
}

#[test]
fn links_turned_on_while_running_start_fresh_and_their_mean_age_counts_from_then() {
    let mut world = run(World::new(spec("paper-fig8b-triangle")).unwrap(), 50);
    let delay = CommParameters { delay_min: 3, delay_max: 3, ..CommParameters::default() };
    world.set_comm(Some(delay)).unwrap();
    let mut ages = Vec::new();
    for _ in 0..5 {
        world.step();
        ages.push(world.links().unwrap().map(|l| l.age).max().unwrap());
    }
    // Fresh at tick 50, then each value three steps old once the first
    // messages are in.
    assert_eq!(ages, [0, 1, 2, 3, 3]);
    let t = world.link_totals().unwrap();
    assert!((t.mean_age - 9.0 / 5.0).abs() < 1e-12, "the mean of 0, 1, 2, 3, 3: {}", t.mean_age);
}

#[test]
fn refusals_name_the_field() {
    let refused = |change: &dyn Fn(&mut WorldSpec)| -> String {
        let mut s = spec("paper-fig8b-triangle");
        change(&mut s);
        match World::new(s) {
            Err(SpecError::Parameters(e)) => e.field,
            Err(e) => panic!("{e}"),
            Ok(_) => panic!("accepted"),
        }
    };
    let comm = |c: CommParameters| move |s: &mut WorldSpec| s.params.comm = Some(c);
    assert_eq!(
        refused(&comm(CommParameters { loss: Some(LossModel::Bernoulli { p: 1.5 }), ..Default::default() })),
        "comm.loss.p"
    );
    let ge = LossModel::GilbertElliott { p_gb: 0.1, p_bg: -0.1, loss_good: 0.0, loss_bad: 1.0 };
    assert_eq!(refused(&comm(CommParameters { loss: Some(ge), ..Default::default() })), "comm.loss.p_bg");
    assert_eq!(
        refused(&comm(CommParameters { delay_min: 4, delay_max: 2, ..Default::default() })),
        "comm.delay_steps.min"
    );
    assert_eq!(refused(&comm(CommParameters { delay_max: 101, ..Default::default() })), "comm.delay_steps");
    assert_eq!(refused(&comm(CommParameters { broadcast_hz: Some(0.0), ..Default::default() })), "comm.broadcast_hz");
    assert_eq!(refused(&comm(CommParameters { range: Some(f64::NAN), ..Default::default() })), "comm.range");
    let sensing = SensingParameters { miss: -0.1, ..Default::default() };
    assert_eq!(refused(&move |s: &mut WorldSpec| s.params.sensing = Some(sensing)), "sensing.miss");
    let noisy = SensingParameters { obstacle_sigma: -1.0, ..Default::default() };
    assert_eq!(refused(&move |s: &mut WorldSpec| s.params.sensing = Some(noisy)), "sensing.obstacle_sigma");
    let wheels = ActuationParameters { max_wheel_speed: Some(0.0), ..Default::default() };
    assert_eq!(refused(&move |s: &mut WorldSpec| s.params.actuation = Some(wheels)), "actuation.max_wheel_speed");
    let base = ActuationParameters { wheel_base: 0.0, ..Default::default() };
    assert_eq!(refused(&move |s: &mut WorldSpec| s.params.actuation = Some(base)), "actuation.wheel_base");
    let late = ScheduledFailure { vehicle: 9, failure: Failure::Stop, at: 1.0, until: None };
    assert_eq!(refused(&move |s: &mut WorldSpec| s.failures = vec![late]), "faults[0].vehicle");
    let back = ScheduledFailure { vehicle: 1, failure: Failure::Stop, at: 5.0, until: Some(2.0) };
    assert_eq!(refused(&move |s: &mut WorldSpec| s.failures = vec![back]), "faults[0].until");
    // Commands refuse whole.
    let mut world = World::new(spec("paper-fig8b-triangle")).unwrap();
    assert_eq!(world.set_failure(6, Some(Failure::Stop)).unwrap_err().field, "vehicle");
    let bad = CommParameters { loss: Some(LossModel::Bernoulli { p: 2.0 }), ..Default::default() };
    assert_eq!(world.set_comm(Some(bad)).unwrap_err().field, "comm.loss.p");
    assert!(world.params().comm.is_none() && world.links().is_none());
}

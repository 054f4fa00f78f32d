//! Sessions that step as fast as they can do not starve the paced ones:
//! they step on threads of their own at a lower priority, so the paced
//! session's ticks stay on time. Alone in its own test binary, so that
//! nothing else in the process competes for the cores.

mod common;

use std::time::Duration;

use common::{test_config, TestServer};
use formation_core::formation::FormationSpec;
use formation_core::{LeaderMode, SimParameters, Vec2, VehicleState, WorldSpec};
use serde_json::{json, Value};

/// A circle of `n` vehicles started around the origin.
fn big(n: usize) -> Value {
    let vehicles = (0..n).map(|i| VehicleState::at_rest((i % 100) as f64 * 0.7, (i / 100) as f64 * 0.7, 0.0)).collect();
    let spec = WorldSpec {
        params: SimParameters { dt: 0.02, ..SimParameters::default() },
        vehicles,
        formation: FormationSpec::circle(n, 30.0, 2, 0.0),
        obstacles: Vec::new(),
        leader_position: Vec2::zeros(),
        leader_mode: LeaderMode::Hold,
        failures: Vec::new(),
    };
    let mut wire = serde_json::to_value(formation_server::wire::spec_to_wire(&spec)).unwrap();
    wire["unthrottled"] = json!(true);
    wire["record"] = json!(false);
    wire
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unthrottled_sessions_leave_paced_ones_on_time() {
    let mut cfg = test_config();
    cfg.recorder = None;
    let srv = TestServer::start(cfg).await;
    let paced = srv.create(json!({ "preset": "paper-fig6-diamond", "rate_hz": 50, "record": false })).await;
    let hogs = [srv.create(big(2_000)).await, srv.create(big(2_000)).await];
    let read = |id: u64| {
        let srv = &srv;
        async move { srv.get(&format!("/v1/sessions/{id}")).await }
    };
    // Past the start, then a window of four seconds.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let (before, hogs_before) = (
        read(paced).await,
        [read(hogs[0]).await["tick"].as_u64().unwrap(), read(hogs[1]).await["tick"].as_u64().unwrap()],
    );
    let window = Duration::from_secs(4);
    tokio::time::sleep(window).await;
    let after = read(paced).await;
    let ticks = after["tick"].as_u64().unwrap() - before["tick"].as_u64().unwrap();
    let late = after["timing"]["late_ticks"].as_u64().unwrap() - before["timing"]["late_ticks"].as_u64().unwrap();
    let skipped =
        after["timing"]["skipped_ticks"].as_u64().unwrap() - before["timing"]["skipped_ticks"].as_u64().unwrap();
    for (id, from) in hogs.iter().zip(hogs_before) {
        let to = read(*id).await["tick"].as_u64().unwrap();
        assert!(to > from + 10, "unthrottled session {id} hardly stepped ({from} to {to}): nothing was competing");
    }
    let scheduled = window.as_secs_f64() * 50.0;
    println!(
        "paced session: {ticks} ticks of {scheduled} scheduled, {late} late, {skipped} given up; timing {}",
        after["timing"]
    );
    assert!(ticks as f64 >= 0.9 * scheduled, "the paced session ticked {ticks} times in {window:?} at 50 Hz");
    assert!((late as f64) <= 0.05 * ticks as f64, "{late} of {ticks} ticks were late next to two unthrottled sessions");
    assert_eq!(skipped, 0);
}

//! A large session steps on several cores (`step_threads`) and keeps its
//! bits. In a test binary of its own: its 20,000 vehicles and their JSON
//! would disturb the memory and timing checks of the other server tests.

mod common;

use common::{test_config, TestServer};
use serde_json::json;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_large_session_steps_in_shares_and_keeps_its_bits() {
    // 20,000 vehicles: two shares of the step on two threads (`step_threads`),
    // and every vehicle where one thread alone puts it.
    let mut config = test_config();
    config.step_threads = 2;
    config.limits.max_vehicles = 20_000;
    config.limits.max_body_bytes = 64 << 20;
    let srv = TestServer::start(config).await;
    let spec = formation_core::presets::scattered_circle(20_000, 20, 1);
    let mut body = serde_json::to_value(formation_server::wire::spec_to_wire(&spec)).unwrap();
    body["paused"] = json!(true);
    body["record"] = json!(false);
    let id = srv.create(body).await;
    let (s, v) = srv.call("POST", &format!("/v1/sessions/{id}/advance"), Some(json!({ "steps": 3 }))).await;
    assert_eq!(s, 200, "{v}");
    let state = srv.get(&format!("/v1/sessions/{id}/state")).await;

    let dt = state["sim_time"].as_f64().unwrap() / 3.0;
    let mut alone = formation_core::World::new(spec).unwrap();
    assert!((alone.params().dt - dt).abs() < 1e-12, "the server stepped dt {dt}");
    for _ in 0..3 {
        alone.step();
    }
    let vehicles = state["vehicles"].as_array().unwrap();
    assert_eq!(vehicles.len(), 20_000);
    for (i, (got, want)) in vehicles.iter().zip(alone.vehicles().iter()).enumerate() {
        for (field, w) in
            [("x", want.x), ("y", want.y), ("theta", want.theta), ("speed", want.speed), ("omega", want.omega)]
        {
            assert_eq!(got[field].as_f64().unwrap().to_bits(), w.to_bits(), "vehicle {i} {field}");
        }
    }
}

//! The models beyond the paper over real sockets: links, sensors and wheels
//! in the spec and by PATCH, failures by schedule, HTTP and our WebSocket,
//! what the state frames and `/metrics` show, and refusals that name the
//! field.

mod common;

use std::time::Duration;

use common::{test_config, TestServer};
use serde_json::{json, Value};

fn triangle(extra: Value) -> Value {
    let mut spec = json!({ "preset": "paper-fig8b-triangle", "paused": true, "record": false });
    for (k, v) in extra.as_object().unwrap() {
        spec[k] = v.clone();
    }
    spec
}

fn lossy() -> Value {
    json!({
        "loss": { "model": "gilbert_elliott", "p_gb": 0.1, "p_bg": 0.3, "loss_good": 0.05, "loss_bad": 0.8 },
        "delay_steps": { "min": 1, "max": 4 },
        "broadcast_hz": 5,
        "range": 60
    })
}

/// What our WebSocket's description says of session `id`.
async fn described(srv: &TestServer, id: u64) -> Value {
    let mut ws = srv.ws(&format!("/v1/sessions/{id}/ws")).await;
    ws.next_of("description", Duration::from_secs(5)).await.unwrap()
}

async fn advance(srv: &TestServer, id: u64, steps: u64) -> Value {
    let (s, v) = srv.call("POST", &format!("/v1/sessions/{id}/advance"), Some(json!({ "steps": steps }))).await;
    assert_eq!(s, 200, "{v}");
    srv.get(&format!("/v1/sessions/{id}/state")).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_models_in_a_spec_are_echoed_drawn_from_its_seed_and_shown_in_the_frames() {
    let srv = TestServer::start(test_config()).await;
    let models = json!({
        "params": {
            "comm": lossy(),
            "sensing": { "obstacle_sigma": 0.1, "neighbour_sigma": 0.05, "miss": 0.1 },
            "actuation": { "wheel_base": 0.5, "max_wheel_speed": 0.7, "lag": 0.2 }
        },
        "faults": [{ "vehicle": 1, "kind": "stop", "at": 2.0, "until": 4.0 }],
        "seed": 11
    });
    let a = srv.create(triangle(models.clone())).await;
    let b = srv.create(triangle(models.clone())).await;
    let mut other = models.clone();
    other["seed"] = json!(12);
    let c = srv.create(triangle(other)).await;
    let plain = srv.create(triangle(json!({}))).await;
    // The complete spec names every model and the seed.
    let d = described(&srv, a).await;
    let spec = &d["spec"];
    assert_eq!(d["models"]["comm"], spec["params"]["comm"], "{d}");
    assert_eq!(spec["seed"], 11, "{spec}");
    assert_eq!(spec["params"]["comm"]["loss"]["model"], "gilbert_elliott", "{spec}");
    assert_eq!(spec["params"]["comm"]["delay_steps"], json!({ "min": 1.0, "max": 4.0 }), "{spec}");
    assert_eq!(spec["params"]["actuation"]["max_wheel_speed"], 0.7);
    assert_eq!(spec["faults"][0]["kind"], "stop");
    // At 3 s vehicle 1 is stopped.
    let sa = advance(&srv, a, 30).await;
    assert_eq!(sa["vehicles"][1]["status"], "stopped", "{}", sa["vehicles"][1]);
    assert_eq!(sa["metrics"]["failing"], 1);
    let links = sa["links"].as_array().expect("links while they are modelled");
    assert!(links.iter().any(|l| l["from"].is_null()) && links.iter().any(|l| l["age"].as_u64() > Some(0)));
    let ratio = sa["metrics"]["link_delivery_ratio"].as_f64().unwrap();
    assert!(ratio > 0.3 && ratio < 1.0, "{ratio}");
    let sb = advance(&srv, b, 30).await;
    let sc = advance(&srv, c, 30).await;
    let sp = advance(&srv, plain, 30).await;
    assert_eq!(sa["vehicles"], sb["vehicles"], "the same spec and seed gave other states");
    assert_ne!(sa["vehicles"], sc["vehicles"], "another seed gave the same states");
    assert!(sp.get("links").is_none() && sp["metrics"]["link_delivery_ratio"].is_null(), "{sp}");
    // The stop ends at 4 s, and counts once.
    let sa = advance(&srv, a, 20).await;
    assert_eq!(sa["vehicles"][1]["status"], "ok");
    assert_eq!((sa["metrics"]["failing"].as_u64(), sa["metrics"]["failures"].as_u64()), (Some(0), Some(1)));
    // A fork of it goes on as it does: the draws are the world's.
    let (s, fork) =
        srv.call("POST", &format!("/v1/sessions/{a}/fork"), Some(json!({ "tick": 25, "paused": true }))).await;
    assert_eq!(s, 201, "{fork}");
    let f = advance(&srv, fork["id"].as_u64().unwrap(), 25).await;
    assert_eq!(f["vehicles"], sa["vehicles"]);
    let then = srv.get(&format!("/v1/sessions/{a}/state?tick=30")).await;
    let b_then = srv.get(&format!("/v1/sessions/{b}/state?tick=30")).await;
    assert_eq!(then["vehicles"], b_then["vehicles"]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn patch_turns_models_on_and_off_and_failures_come_by_http_and_websocket() {
    let srv = TestServer::start(test_config()).await;
    let id = srv.create(triangle(json!({}))).await;
    let base = format!("/v1/sessions/{id}");
    let (s, v) =
        srv.call("PATCH", &base, Some(json!({ "comm": lossy(), "actuation": { "max_wheel_speed": 0.5 } }))).await;
    assert_eq!(s, 200, "{v}");
    let state = advance(&srv, id, 20).await;
    assert!(state["links"].is_array());
    for v in state["vehicles"].as_array().unwrap() {
        let (speed, omega) = (v["speed"].as_f64().unwrap(), v["omega"].as_f64().unwrap());
        let fastest = (speed - omega * 0.25).abs().max((speed + omega * 0.25).abs());
        assert!(fastest <= 0.5 + 1e-9, "a wheel at {fastest}");
    }
    // Off again: no links.
    let (s, v) = srv.call("PATCH", &base, Some(json!({ "comm": null }))).await;
    assert_eq!(s, 200, "{v}");
    assert!(advance(&srv, id, 1).await.get("links").is_none());
    // A failure over HTTP.
    let (s, v) = srv.call("POST", &format!("{base}/vehicles/2/failure"), Some(json!({ "failure": "silent" }))).await;
    assert_eq!(s, 200, "{v}");
    assert!(v["tick"].is_u64() && v["command_seq"].is_u64(), "{v}");
    let state = advance(&srv, id, 5).await;
    assert_eq!(state["vehicles"][2]["status"], "silent");
    let from_2: Vec<&Value> = state["links"].as_array().unwrap().iter().filter(|l| l["from"] == 2).collect();
    assert!(!from_2.is_empty() && from_2.iter().all(|l| l["state"] == "down"), "{from_2:?}");
    // And over our WebSocket: a recovery, told as an event.
    let mut ws = srv.ws(&format!("{base}/ws")).await;
    ws.next_of("description", Duration::from_secs(5)).await.unwrap();
    ws.send(json!({ "type": "set_failure", "request_id": 1, "vehicle": 2, "failure": null })).await;
    // The answer and the event, in either order.
    let (mut ack, mut event) = (None, None);
    while ack.is_none() || event.is_none() {
        let m = ws.next_json(Duration::from_secs(5)).await.expect("the answer and the event within 5 s");
        match m["type"].as_str() {
            Some("ack") | Some("error") if m["request_id"] == 1 => ack = Some(m),
            Some("event") => event = Some(m),
            _ => {}
        }
    }
    assert_eq!(ack.unwrap()["type"], "ack");
    assert_eq!(event.unwrap()["event"], json!({ "kind": "failure_commanded", "vehicle": 2, "failure": null }));
    ws.send(json!({ "type": "set_failure", "request_id": 2, "vehicle": 0, "failure": "drift" })).await;
    assert_eq!(ws.reply_to(&json!(2), Duration::from_secs(5)).await["type"], "ack");
    assert_eq!(advance(&srv, id, 1).await["vehicles"][0]["status"], "drifting");
    let d = described(&srv, id).await;
    assert_eq!(d["models"]["failing"], json!([{ "vehicle": 0, "failure": "drift" }]), "{d}");
    assert_eq!(d["models"]["actuation"]["max_wheel_speed"], 0.5);
    let metrics = reqwest::get(srv.url("/metrics")).await.unwrap().text().await.unwrap();
    for kind in ["silent", "drift"] {
        assert!(metrics.contains(&format!("formation_vehicle_failures_total{{kind=\"{kind}\"}} 1")), "{metrics}");
    }
    assert!(metrics.contains("formation_vehicle_failures_total{kind=\"stop\"} 0"));
    let sent = metrics.lines().find_map(|l| l.strip_prefix("formation_link_messages_sent_total ")).unwrap();
    assert!(sent.parse::<u64>().unwrap() > 0, "{sent}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_values_are_refused_naming_the_field_and_change_nothing() {
    let srv = TestServer::start(test_config()).await;
    let refused = |body: Value| {
        let srv = &srv;
        async move {
            let (s, v) = srv.call("POST", "/v1/sessions", Some(triangle(body))).await;
            assert!(s == 400 || s == 422, "{s} {v}");
            v["field"].as_str().unwrap_or_default().to_string()
        }
    };
    let comm = |c: Value| json!({ "params": { "comm": c } });
    assert_eq!(refused(comm(json!({ "loss": { "model": "bernoulli", "p": 1.5 } }))).await, "comm.loss.p");
    assert_eq!(refused(comm(json!({ "delay_steps": -1 }))).await, "comm.delay_steps");
    assert_eq!(refused(comm(json!({ "delay_steps": 2.5 }))).await, "comm.delay_steps");
    assert_eq!(refused(comm(json!({ "delay_steps": { "min": 5, "max": 2 } }))).await, "comm.delay_steps.min");
    assert_eq!(refused(comm(json!({ "broadcast_hz": 0 }))).await, "comm.broadcast_hz");
    let wheels = json!({ "params": { "actuation": { "max_wheel_speed": 0 } } });
    assert_eq!(refused(wheels).await, "actuation.max_wheel_speed");
    let miss = json!({ "params": { "sensing": { "miss": 2 } } });
    assert_eq!(refused(miss).await, "sensing.miss");
    let fault = json!({ "faults": [{ "vehicle": 6, "kind": "stop", "at": 1 }] });
    assert_eq!(refused(fault).await, "faults[0].vehicle");
    let kind = json!({ "faults": [{ "vehicle": 1, "kind": "explode", "at": 1 }] });
    assert!(refused(kind).await.starts_with("faults[0]"));
    // PATCH and the failure route: refused whole.
    let id = srv.create(triangle(json!({}))).await;
    let base = format!("/v1/sessions/{id}");
    let before = described(&srv, id).await;
    let (s, v) = srv
        .call(
            "PATCH",
            &base,
            Some(json!({ "gains": { "k_vl": 0.02 }, "comm": { "loss": { "model": "bernoulli", "p": -0.1 } } })),
        )
        .await;
    assert_eq!((s, v["field"].as_str()), (422, Some("comm.loss.p")), "{v}");
    let after = described(&srv, id).await;
    assert_eq!(
        (&after["gains"], &after["models"]),
        (&before["gains"], &before["models"]),
        "a refused PATCH changed it"
    );
    assert!(after["models"]["comm"].is_null());
    let (s, v) = srv.call("POST", &format!("{base}/vehicles/9/failure"), Some(json!({ "failure": "stop" }))).await;
    assert_eq!((s, v["field"].as_str()), (422, Some("vehicle")), "{v}");
    let (s, v) = srv.call("POST", &format!("{base}/vehicles/1/failure"), Some(json!({ "failure": "melt" }))).await;
    assert!(s == 400 || s == 422, "{s} {v}");
    assert_eq!(v["field"], "failure", "{v}");
}

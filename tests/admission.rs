//! Admission at the door, over real sockets: a server pushed past its
//! headroom refuses newcomers with `503 over_capacity` (the reason, and
//! `Retry-After`), says so in `/healthz` and `/metrics`, and drops no
//! recorded state of the sessions it admitted. One test a file: the CPU
//! a test measures is the whole process's.

mod common;

use std::time::Duration;

use common::{eventually, test_config, TestServer};
use formation_server::admission::AdmissionConfig;
use serde_json::{json, Value};

/// A recorded session heavy enough for a debug build to feel: the load
/// tool's circle of 200 vehicles following a leader round a square, at
/// 50 Hz.
fn heavy(seed: u64) -> Value {
    let spec = formation_core::presets::load_circle(200, 50.0, seed);
    serde_json::to_value(formation_server::wire::spec_to_wire(&spec)).unwrap()
}

fn metric(text: &str, name: &str) -> f64 {
    text.lines()
        .filter(|l| l.starts_with(name) && !l.starts_with('#'))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_past_its_headroom_refuses_and_drops_no_recorded_state() {
    let mut cfg = test_config();
    cfg.admission = AdmissionConfig::default();
    let server = TestServer::start(cfg).await;
    // One session first, so that the door keeper has measured what a
    // session costs here (a debug build costs many times a release one).
    let first = server.create(heavy(1)).await;
    eventually("a reading of the first session's cost", Duration::from_secs(20), || async {
        let h = server.get("/healthz").await;
        (h["capacity"]["cpu_percent"].as_f64()? > 0.0).then_some(())
    })
    .await;
    // Until the first estimate has left the last three windows' costs.
    tokio::time::sleep(Duration::from_millis(4500)).await;

    // Then as many more as it takes, as fast as they come.
    let mut admitted = vec![first];
    let mut refusal = None;
    for seed in 2..400 {
        let resp = server.http.post(server.url("/v1/sessions")).json(&heavy(seed)).send().await.unwrap();
        let status = resp.status().as_u16();
        let retry_after = resp.headers().get("retry-after").map(|v| v.to_str().unwrap().to_string());
        let body: Value = resp.json().await.unwrap();
        match status {
            201 => admitted.push(body["id"].as_u64().unwrap()),
            503 => {
                refusal = Some((body, retry_after));
                break;
            }
            other => panic!("creating session {seed}: {other} {body}"),
        }
    }
    let (body, retry_after) = refusal.expect("the server refused a session before 400 of them");
    assert_eq!(body["code"], "over_capacity", "{body}");
    let message = body["message"].as_str().unwrap();
    assert!(message.contains("try again later"), "{message}");
    assert_eq!(retry_after.as_deref(), Some("5"), "Retry-After says when");
    assert!(admitted.len() >= 2, "a server with room admits: {} admitted", admitted.len());
    eprintln!("admitted {} sessions of 200 vehicles, then: {message}", admitted.len());

    let metrics = server.http.get(server.url("/metrics")).send().await.unwrap().text().await.unwrap();
    assert!(metric(&metrics, "formation_admission_refused_total") >= 1.0, "counted in /metrics");
    let h = server.get("/healthz").await;
    let c = &h["capacity"];
    let refused = c["refused_sessions"].as_u64().unwrap() + c["refused_recordings"].as_u64().unwrap();
    assert!(refused >= 1, "counted in /healthz: {c}");
    assert_eq!(c["cpu_limit_percent"], 80.0);

    // What it admitted runs on, every state recorded.
    tokio::time::sleep(Duration::from_secs(5)).await;
    for id in &admitted {
        let s = server.get(&format!("/v1/sessions/{id}")).await;
        assert_eq!(s["status"], "running", "{s}");
        let r = &s["recording"];
        assert_eq!(r["state"], "recording", "session {id}: {r}");
        assert!(r["states"].as_u64().unwrap() > 0, "session {id}: {r}");
        assert_eq!(r["dropped_states"], 0, "session {id} of {}: {r}", admitted.len());
    }
    let metrics = server.http.get(server.url("/metrics")).send().await.unwrap().text().await.unwrap();
    assert_eq!(metric(&metrics, "formation_recorder_states_dropped_total"), 0.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_shut_door_refuses_sessions_and_viewers_and_says_why() {
    let mut cfg = test_config();
    // One heavy session is let in on the first estimate (about 0.5 % of
    // two cores), then measured at more than 3 % in a debug build.
    cfg.admission = AdmissionConfig { cpu: 0.03, ..AdmissionConfig::default() };
    let server = TestServer::start(cfg).await;
    let id = server.create(heavy(1)).await;
    let c = eventually("the door shut", Duration::from_secs(20), || async {
        let h = server.get("/healthz").await;
        (h["capacity"]["admitting"] == false).then(|| h["capacity"].clone())
    })
    .await;
    assert_eq!(c["reason"], "cpu", "{c}");
    assert!(c["message"].as_str().unwrap().contains("above the 3 %"), "{c}");

    let (status, body) = server.call("POST", "/v1/sessions", Some(heavy(2))).await;
    assert_eq!((status, body["code"].as_str()), (503, Some("over_capacity")), "{body}");
    let (status, _) = server.call("POST", "/v1/sessions", Some(json!({"preset": "nope"}))).await;
    assert_eq!(status, 422, "bad input is still bad input, not a 503");

    // A viewer is refused before the upgrade: an HTTP 503 with the body.
    let err = tokio_tungstenite::connect_async(server.ws_url(&format!("/v1/sessions/{id}/ws"))).await.unwrap_err();
    match err {
        tokio_tungstenite::tungstenite::Error::Http(resp) => {
            assert_eq!(resp.status().as_u16(), 503);
            assert!(resp.headers().contains_key("retry-after"));
            let body: Value = serde_json::from_slice(resp.body().as_deref().unwrap_or_default()).unwrap();
            assert_eq!(body["code"], "over_capacity", "{body}");
        }
        other => panic!("expected a 503, got {other}"),
    }
    let h = server.get("/healthz").await;
    assert_eq!(h["capacity"]["refused_viewers"], 1, "{h}");
    assert!(h["capacity"]["refused_sessions"].as_u64().unwrap() >= 1, "{h}");
    let metrics = server.http.get(server.url("/metrics")).send().await.unwrap().text().await.unwrap();
    assert!(metrics.contains("formation_admission_refused_total{door=\"viewer\",reason=\"cpu\"} 1"), "{metrics}");
    assert!(metrics.contains("formation_admission_open 0"));
    // The session already running is not touched.
    let s = server.get(&format!("/v1/sessions/{id}")).await;
    assert_eq!(s["status"], "running");
}

//! The live Foxglove endpoint, driven by Foxglove's own client library
//! (`FoxgloveClient` from npm `@foxglove/ws-protocol`, in
//! `tests/readers/foxglove_client.cjs`) over a real socket, and checked
//! against the session through our HTTP API.

mod common;

use std::path::Path;

use common::*;
use formation_server::Config;
use serde_json::{json, Value};

/// Runs the client script; its report.
async fn client(server: &TestServer, session: u64, scenario: &str) -> Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/readers/foxglove_client.cjs");
    let (base, scenario) = (server.url(""), scenario.to_string());
    let out = tokio::task::spawn_blocking(move || {
        std::process::Command::new("node").arg(script).arg(base).arg(session.to_string()).arg(scenario).output()
    })
    .await
    .unwrap()
    .expect("node runs (.ci/run installs it and tests/readers' npm packages)");
    assert!(out.status.success(), "the Foxglove client's checks failed:\n{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn foxglove_clients_see_the_session_drive_its_leader_and_set_its_gains() {
    let mut server = TestServer::start(test_config()).await;
    let id = server.create(json!({ "preset": "paper-fig6-diamond", "rate_hz": 20 })).await;
    // An obstacle from before the client came, which its scene must show.
    let obstacle = json!({ "type": "circle", "center": { "x": -30, "y": -30 }, "radius": 2 });
    assert_eq!(server.call("POST", &format!("/v1/sessions/{id}/obstacles"), Some(obstacle)).await.0, 201);
    let report = client(&server, id, "live").await;

    assert_eq!(report["channels"].as_array().unwrap().len(), 7);
    assert!(report["data"]["vehicles"].as_u64().unwrap() > 5, "{}", report["data"]);
    let t = &report["teleop"];
    assert!(t["tookEffectAtTick"].as_u64().unwrap() <= t["askedAtTick"].as_u64().unwrap() + 3, "{t}");
    let stopped = t["stoppedAfterMs"].as_f64().unwrap();
    assert!((350.0..=1500.0).contains(&stopped), "{t}");
    let goal = &report["published"]["goal"];
    assert_eq!((goal["x"].as_f64(), goal["y"].as_f64()), (Some(5.0), Some(-3.0)), "{goal}");
    assert!(report["parameters"]["rejected"].as_str().unwrap().contains("/gains/k_vl"));
    assert_eq!(report["badMessages"].as_array().unwrap().len(), 7, "{}", report["badMessages"]);

    // What the client did is in the session, as our API sees it.
    let (status, obstacles) = server.call("GET", &format!("/v1/sessions/{id}/obstacles"), None).await;
    assert_eq!(status, 200);
    let list = obstacles.as_array().cloned().unwrap_or_else(|| obstacles["obstacles"].as_array().unwrap().clone());
    assert!(
        list.iter().any(|o| o["center"]["x"].as_f64() == Some(40.0) && o["center"]["y"].as_f64() == Some(40.0)),
        "{obstacles}"
    );
    let info = server.get(&format!("/v1/sessions/{id}")).await;
    assert_eq!(info["links"]["foxglove"], format!("/v1/sessions/{id}/foxglove"));
    assert_eq!(info["status"], "running");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn foxglove_clients_set_the_models_see_the_links_and_fail_a_vehicle() {
    let mut server = TestServer::start(test_config()).await;
    let id = server.create(json!({ "preset": "paper-fig8b-triangle", "rate_hz": 20 })).await;
    let report = client(&server, id, "models").await;
    println!("{report}");
    let m = &report["models"];
    assert_eq!(m["parameters"].as_u64(), Some(38), "{m}");
    assert!(m["dashedPoints"].as_u64().unwrap() >= 2, "{m}");
    assert!(m["refused"].as_str().unwrap().contains("/comm/loss/p"), "{m}");
    // What the client did is in the session's log, as our API sees it.
    let history = server.get(&format!("/v1/sessions/{id}/history")).await;
    let kinds: Vec<&str> =
        history["commands"].as_array().unwrap().iter().filter_map(|c| c["event"]["kind"].as_str()).collect();
    assert_eq!(kinds.iter().filter(|k| **k == "failure_commanded").count(), 2, "{kinds:?}");
    let d = server.get(&format!("/v1/sessions/{id}")).await;
    assert_eq!(d["status"], "running");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_foxglove_client_that_stops_reading_gets_the_newest_state_and_a_warning() {
    let mut server = TestServer::start(test_config()).await;
    // Big states, so that a client that stops reading fills the socket's
    // buffers within its pause: 600 vehicles.
    let n = 600;
    let offsets: Vec<Value> = (0..n)
        .map(|i| json!({ "leader_offset": { "x": (i % 30) as f64 * 3.0, "y": (i / 30) as f64 * 3.0 } }))
        .collect();
    let starts: Vec<Value> =
        (0..n).map(|i| json!({ "x": (i % 30) as f64 * 3.0, "y": (i / 30) as f64 * 3.0 })).collect();
    let id = server
        .create(json!({ "rate_hz": 25, "formation": { "vehicles": offsets }, "vehicles": starts, "record": false }))
        .await;
    let report = client(&server, id, "slow").await;
    assert!(report["slow"]["warning"].as_str().unwrap().contains("skipped"), "{report}");
    assert!(report["slow"]["lagS"].as_f64().unwrap() < 1.0, "{report}");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_foxglove_route_refuses_what_is_not_a_foxglove_client() {
    let mut server = TestServer::start(test_config()).await;
    let id = server.create(diamond(10.0)).await;
    // Plain HTTP: an upgrade is required.
    let (status, body) = server.call("GET", &format!("/v1/sessions/{id}/foxglove"), None).await;
    assert_eq!(status, 426, "{body}");
    // No such session.
    let (status, body) = server.call("GET", "/v1/sessions/999/foxglove", None).await;
    assert_eq!(status, 404, "{body}");
    // A bad frame rate is named.
    let (status, body) = server.call("GET", &format!("/v1/sessions/{id}/foxglove?frame_rate_hz=0"), None).await;
    assert!(status == 422 || status == 400, "{status} {body}");
    assert_eq!(body["field"], "frame_rate_hz", "{body}");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn foxglove_clients_share_the_limits_of_our_websocket() {
    use futures_util::{SinkExt, StreamExt};
    use std::time::Duration;
    use tokio_tungstenite::tungstenite::Message;
    let mut cfg = test_config();
    cfg.limits.max_clients_per_session = 2;
    cfg.limits.max_ws_message_bytes = 4096;
    let mut server = TestServer::start(cfg).await;
    let id = server.create(diamond(10.0)).await;
    // Places are shared between the protocols: ours and Foxglove's take
    // the two, and a third of either kind is refused.
    let _ours = server.ws(&format!("/v1/sessions/{id}/ws")).await;
    let mut fox = server.foxglove(&format!("/v1/sessions/{id}/foxglove")).await.unwrap();
    let first = fox.next_json(Duration::from_secs(5)).await.unwrap();
    assert_eq!(first["op"], "serverInfo", "{first}");
    match server.foxglove(&format!("/v1/sessions/{id}/foxglove")).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(r)) => assert_eq!(r.status(), 503),
        other => panic!("a third client was let in: {:?}", other.map(|_| ())),
    }
    let info = server.get(&format!("/v1/sessions/{id}")).await;
    assert_eq!(info["clients"], 2, "{info}");
    // A message over the size limit closes the connection with 1009.
    fox.stream.send(Message::Text("x".repeat(8192).into())).await.unwrap();
    let code = fox.close_code(Duration::from_secs(5)).await;
    assert_eq!(code, Some(1009));
    // Its place is given back.
    let mut again =
        common::eventually("the place of the closed client is free again", Duration::from_secs(3), || async {
            server.foxglove(&format!("/v1/sessions/{id}/foxglove")).await.ok()
        })
        .await;
    assert!(again.stream.next().await.is_some());
    server.stop().await;
}

/// Each state's messages are encoded once for all the connections that
/// send them: fifty Foxglove clients on every channel get fifty copies of
/// about one encoding each, and the same bytes for the same state.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fifty_foxglove_clients_share_each_states_encoding() {
    let mut server = TestServer::start(Config { recorder: None, ..test_config() }).await;
    let id = server.create(json!({ "preset": "paper-fig6-diamond", "rate_hz": 20 })).await;
    let obstacle = json!({ "type": "circle", "center": { "x": -30, "y": -30 }, "radius": 2 });
    assert_eq!(server.call("POST", &format!("/v1/sessions/{id}/obstacles"), Some(obstacle)).await.0, 201);
    let counter = |text: &str, name: &str| -> u64 {
        text.lines().find_map(|l| l.strip_prefix(&format!("{name} "))).unwrap().parse().unwrap()
    };
    let metrics = || async { reqwest::get(server.url("/metrics")).await.unwrap().text().await.unwrap() };
    let before = metrics().await;
    let report = client(&server, id, "many").await;
    // The connections have closed: nothing more is encoded for them.
    let after = metrics().await;
    let delta = |name: &str| counter(&after, name) - counter(&before, name);
    let (encoded, sent) =
        (delta("formation_foxglove_messages_encoded_total"), delta("formation_foxglove_messages_sent_total"));
    let many = &report["many"];
    let (received, distinct) = (many["received"].as_u64().unwrap(), many["distinct"].as_u64().unwrap());
    assert!(many["states"].as_u64().unwrap() > 40, "{many}");
    assert!(received > 50 * 200 && sent >= received, "{sent} sent, {received} received: {many}");
    // Every encoding is a message some client got, but for those of the
    // last states, sent while the clients were closing.
    assert!(
        encoded >= distinct && encoded <= distinct + 20,
        "{encoded} encodings for {distinct} distinct messages: {many}"
    );
    assert!(encoded * 25 <= sent, "{encoded} encodings for {sent} messages sent to 50 clients");
    eprintln!("{encoded} encodings, {sent} messages sent: {many}");
    server.stop().await;
}

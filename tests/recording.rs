//! Sessions recorded to MCAP, read back by readers no one here wrote: the
//! PyPI `mcap` package (run with `python3`) and, for the details, the `mcap`
//! crate's reader.

mod common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use common::{temp_dir, TestServer};
use formation::recorder::RecorderConfig;
use formation::server::Config;
use serde_json::{json, Value};

fn recordings(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    v.sort();
    v
}

/// The summary printed by `tests/readers/read_mcap.py`.
fn python_summary(file: &Path) -> Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/readers/read_mcap.py");
    let out = std::process::Command::new("python3")
        .arg(script)
        .arg(file)
        .output()
        .expect("python3 runs (.ci/run installs it and the PyPI mcap package)");
    assert!(out.status.success(), "the Python reader failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_is_recorded_and_read_back() {
    let dir = temp_dir("recorded");
    let cfg = Config {
        demo: false,
        recorder: Some(RecorderConfig { dir: dir.clone(), rate_hz: 10.0, ..Default::default() }),
        ..Config::default()
    };
    let mut srv = TestServer::start(cfg).await;
    let id = srv.create(json!({ "preset": "paper-fig10-passage", "rate_hz": 10, "real_time_factor": 20 })).await;
    let quiet = srv.create(json!({ "preset": "paper-fig6-diamond", "record": false })).await;
    let mut ws = srv.ws(&format!("/v1/sessions/{id}/ws")).await;
    ws.next_of("description", Duration::from_secs(5)).await.unwrap();
    ws.send(json!({ "type": "add_obstacle", "request_id": 1, "obstacle": { "type": "circle", "center": { "x": 0, "y": 80 }, "radius": 3 } })).await;
    assert_eq!(ws.reply_to(&json!(1), Duration::from_secs(5)).await["type"], "ack");
    let (s, _) = srv.call("PUT", &format!("/v1/sessions/{id}/leader"), Some(json!({ "mode": "go_to", "target": { "x": 10, "y": 10 } }))).await;
    assert_eq!(s, 200);
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let info = srv.get(&format!("/v1/sessions/{id}")).await;
    assert_eq!(info["recording"]["state"], "recording", "{info}");
    assert!(srv.get(&format!("/v1/sessions/{quiet}")).await["recording"].is_null());
    let ticks = info["tick"].as_u64().unwrap();
    // While it runs, the file is a partial one.
    let files = recordings(&dir);
    assert_eq!(files.len(), 1, "{files:?}");
    assert!(files[0].to_string_lossy().ends_with(".mcap.partial"));
    srv.stop().await;

    // Shutdown finished the file and gave it its final name.
    let files = recordings(&dir);
    assert_eq!(files.len(), 1, "{files:?}");
    let file = &files[0];
    assert!(file.to_string_lossy().ends_with(".mcap"), "{file:?}");
    let py = python_summary(file);
    let topics = &py["topics"];
    for (topic, schema) in [
        ("/scene", "foxglove.SceneUpdate"),
        ("/vehicles", "formation.Vehicles"),
        ("/leader", "foxglove.PoseInFrame"),
        ("/metrics", "formation.Metrics"),
        ("/events", "formation.Event"),
        ("/events/log", "foxglove.Log"),
    ] {
        let t = &topics[topic];
        assert_eq!(t["schema"], schema, "{topic}: {t}");
        assert_eq!(t["schema_encoding"], "jsonschema", "{topic}");
        assert_eq!(t["message_encoding"], "json", "{topic}");
    }
    assert_eq!(py["in_order"], true);
    assert_eq!(py["bad_json"], 0);
    // One state per tick (10 Hz session, 10 Hz recording), within the ticks taken.
    let states = topics["/vehicles"]["count"].as_u64().unwrap();
    assert!(states >= ticks && states <= ticks + 400, "{states} states for {ticks} ticks at the last look");
    for t in ["/scene", "/leader", "/metrics"] {
        assert_eq!(topics[t]["count"].as_u64().unwrap(), states, "{t}");
    }
    let total: u64 = topics.as_object().unwrap().values().map(|t| t["count"].as_u64().unwrap()).sum();
    assert_eq!(py["message_count"].as_u64().unwrap(), total, "the summary's statistics match the messages");
    // The commands are in the event log, and the spec in the metadata.
    assert!(topics["/events"]["count"].as_u64().unwrap() >= 3, "obstacle, leader, end");
    let spec: Value = serde_json::from_str(py["metadata"]["session"]["spec"].as_str().unwrap()).unwrap();
    assert_eq!(spec["formation"]["vehicles"].as_array().unwrap().len(), 12);
    assert_eq!(py["last_vehicles"]["vehicles"].as_array().unwrap().len(), 12);
    assert_eq!(py["last_vehicles"]["forces"].as_array().unwrap().len(), 12);

    // The details, with the mcap crate's reader.
    let bytes = std::fs::read(file).unwrap();
    let mut events = Vec::new();
    let mut log_times = Vec::new();
    let mut start_ns = None;
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let v: Value = serde_json::from_slice(&m.data).unwrap();
        if m.channel.topic == "/events" {
            events.push(v["event"]["kind"].as_str().unwrap().to_string());
        }
        if m.channel.topic == "/vehicles" {
            // log_time is the start plus the sim time.
            let sim_ns = (v["sim_time"].as_f64().unwrap() * 1e9) as u64;
            let start = *start_ns.get_or_insert(m.log_time - sim_ns);
            assert!((m.log_time as i64 - (start + sim_ns) as i64).abs() <= 1, "log_time drifts from sim time");
            log_times.push(m.log_time);
        }
    }
    assert!(events.iter().any(|e| e == "obstacle_added"), "{events:?}");
    assert!(events.iter().any(|e| e == "leader_mode"), "{events:?}");
    assert_eq!(events.last().map(String::as_str), Some("session_ended"), "{events:?}");
    assert!(log_times.windows(2).all(|w| w[0] < w[1]));
    let meta_start: u64 = py["metadata"]["session"]["start_ns"].as_str().unwrap().parse().unwrap();
    assert_eq!(Some(meta_start), start_ns);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recording_that_cannot_be_written_fails_alone() {
    // A file where the folder should be: the recording cannot start.
    let blocker = temp_dir("blocked").join("not-a-folder");
    std::fs::write(&blocker, b"x").unwrap();
    let cfg = Config {
        demo: false,
        recorder: Some(RecorderConfig { dir: blocker.clone(), ..Default::default() }),
        ..Config::default()
    };
    let srv = TestServer::start(cfg).await;
    let id = srv.create(json!({ "preset": "paper-fig6-diamond", "rate_hz": 50 })).await;
    let mut info = Value::Null;
    for _ in 0..50 {
        info = srv.get(&format!("/v1/sessions/{id}")).await;
        if info["recording"]["state"] == "failed" {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert_eq!(info["recording"]["state"], "failed", "{info}");
    assert!(info["recording"]["error"].as_str().unwrap().contains("creating"), "{info}");
    tokio::time::sleep(Duration::from_millis(300)).await;
    let later = srv.get(&format!("/v1/sessions/{id}")).await;
    assert_eq!(later["status"], "running");
    assert!(later["tick"].as_u64().unwrap() > info["tick"].as_u64().unwrap());
}

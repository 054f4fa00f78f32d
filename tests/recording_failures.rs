//! A recording that cannot be written, or fails midway, stops alone and
//! says why; its session and the others run on.

// The serialising lock is held across awaits on purpose: it is what makes
// these tests take turns.
#![allow(clippy::await_holding_lock)]

mod common;

use std::time::Duration;

use common::recordings::*;
use common::{temp_dir, TestServer};
use formation_server::sinks::recorder::RecorderConfig;
use formation_server::Config;
use serde_json::json;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recording_that_cannot_be_written_fails_alone() {
    let _serial = serial();
    // A file where the folder should be: the recording cannot start.
    let blocker = temp_dir("blocked").join("not-a-folder");
    std::fs::write(&blocker, b"x").unwrap();
    let cfg = Config {
        demo: false,
        recorder: Some(RecorderConfig { dir: blocker.clone(), ..writers_that_keep_up() }),
        ..Config::default()
    };
    let srv = TestServer::start(cfg).await;
    let id = srv.create(json!({ "preset": "paper-fig6-diamond", "rate_hz": 50 })).await;
    let info = recording_failed(&srv, id).await;
    assert!(info["recording"]["error"].as_str().unwrap().contains("creating"), "{info}");
    let later = common::eventually("the session ticks on", Duration::from_secs(5), || async {
        let later = srv.get(&format!("/v1/sessions/{id}")).await;
        (later["tick"].as_u64().unwrap() > info["tick"].as_u64().unwrap()).then_some(later)
    })
    .await;
    assert_eq!(later["status"], "running");
    // And in the metrics.
    assert_eq!(metric(&srv, "formation_recordings_failed_total").await, 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recording_that_fails_midway_stops_alone_and_says_why() {
    let _serial = serial();
    let dir = temp_dir("midway");
    // Small parts, so that the writer soon needs a new file.
    let rc = RecorderConfig {
        dir: dir.clone(),
        max_bytes: 50_000,
        chunk_interval: Duration::from_millis(100),
        ..writers_that_keep_up()
    };
    let srv = TestServer::start(Config { demo: false, recorder: Some(rc), ..Config::default() }).await;
    let id = srv.create(json!({ "preset": "paper-fig10-passage", "rate_hz": 50, "real_time_factor": 10 })).await;
    let other = srv.create(json!({ "preset": "paper-fig6-diamond", "record": false })).await;
    eventually("the recording never wrote a chunk", || {
        recordings(&dir).iter().any(|f| std::fs::metadata(f).is_ok_and(|m| m.len() > 0))
    })
    .await;
    // The folder goes away under the running recording: its next part
    // cannot be created.
    std::fs::remove_dir_all(&dir).unwrap();
    let info = recording_failed(&srv, id).await;
    assert!(info["recording"]["error"].as_str().unwrap().contains("No such file"), "{info}");
    metric_reaches(&srv, "formation_recordings_failed_total", 1).await;
    // The session, and the other one, run on.
    let later = common::eventually("the session ticks on", Duration::from_secs(5), || async {
        let later = srv.get(&format!("/v1/sessions/{id}")).await;
        (later["tick"].as_u64().unwrap() > info["tick"].as_u64().unwrap()).then_some(later)
    })
    .await;
    assert_eq!(later["status"], "running");
    assert_eq!(srv.get(&format!("/v1/sessions/{other}")).await["status"], "running");
}

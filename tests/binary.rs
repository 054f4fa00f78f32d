//! The `formation-server` binary itself: it starts with its demo session,
//! documents every setting in `--help`, answers its own health check, and
//! shuts down cleanly on SIGTERM with clients attached.

mod common;

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_formation-server");

#[test]
fn help_documents_every_setting() {
    let out = Command::new(BIN).arg("--help").output().unwrap();
    assert!(out.status.success());
    let help = String::from_utf8(out.stdout).unwrap();
    for setting in [
        "--listen", "--config", "--no-demo", "--max-sessions", "--max-vehicles", "--max-obstacles", "--max-vertices",
        "--max-waypoints", "--min-rate-hz", "--max-rate-hz", "--max-real-time-factor", "--max-body-bytes",
        "--max-ws-message-bytes", "--commands-per-second", "--max-clients-per-session", "--max-advance-steps",
        "--max-frame-rate-hz", "--ws-stall-timeout", "--ws-ping-interval", "--ws-default-frame-rate-hz",
        "--late-tick-threshold-ms", "--fault-injection", "--log-json", "--recordings-dir", "--no-record",
        "--record-rate-hz", "--scene-forces", "--recording-max-bytes", "--recording-max-seconds", "--origins",
        "--allowed-hosts", "--tokens-file", "--tokens", "--insecure-no-auth", "--step-threads", "--recording-compression",
        "--nats-url", "--node-name", "--nats-creds", "--nats-ca", "--nats-cert", "--nats-key", "--nats-connect-timeout",
    ] {
        assert!(help.contains(setting), "--help lacks {setting}");
        let env = format!("FORMATION_{}", setting.trim_start_matches("--").replace('-', "_").to_uppercase());
        assert!(help.contains(&env), "--help lacks {env}");
    }
    // A bad setting is refused before anything starts, naming it.
    let out = Command::new(BIN).args(["--listen", "127.0.0.1:0", "--min-rate-hz", "9", "--max-rate-hz", "3"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("min_rate_hz"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn starts_with_the_demo_and_stops_on_sigterm() {
    let mut child = Command::new(BIN)
        .args(["--listen", "127.0.0.1:0", "--recordings-dir"])
        .arg(common::temp_dir("binary-recordings"))
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let first = lines.next().unwrap().unwrap();
    let base = first.rsplit_once("listening on ").unwrap().1.to_string();
    let printed: Vec<String> = lines.by_ref().take(6).map(|l| l.unwrap()).collect();
    assert!(printed.iter().any(|l| l.contains("demo session") && l.contains("/v1/sessions/1")), "{printed:?}");
    let addr = base.trim_start_matches("http://").to_string();

    let sessions: serde_json::Value = reqwest::get(format!("{base}/v1/sessions")).await.unwrap().json().await.unwrap();
    assert_eq!(sessions.as_array().unwrap().len(), 1);
    assert!(sessions[0]["name"].as_str().unwrap().contains("demo"));
    assert_eq!(sessions[0]["status"], "running");
    let ok = Command::new(BIN).args(["healthcheck", "--url", &addr]).status().unwrap();
    assert!(ok.success());

    let (stream, _) = tokio_tungstenite::connect_async(format!("ws://{addr}/v1/sessions/1/ws")).await.unwrap();
    let mut client = common::Ws { stream };
    assert!(client.next_of("state", Duration::from_secs(5)).await.is_some());
    // SAFETY: signalling our own child.
    unsafe {
        libc::kill(child.id() as i32, libc::SIGTERM);
    }
    let t = Instant::now();
    assert_eq!(client.close_code(Duration::from_secs(10)).await, Some(1001));
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(t.elapsed() < Duration::from_secs(10), "still running 10 s after SIGTERM");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success(), "{status:?}");
    let down = Command::new(BIN).args(["healthcheck", "--url", &addr]).status().unwrap();
    assert!(!down.success());
}

#[test]
fn the_binary_prunes_a_recordings_folder_that_starts_over_budget() {
    // Five finished recordings of 100 kB, oldest first, in a folder whose
    // budget is 250 kB: the binary deletes the three oldest at start-up,
    // before any session of its own has written a byte.
    let dir = common::temp_dir("over-budget");
    let names: Vec<String> = (0..5).map(|i| format!("session-{}-{}.mcap", 90 + i, 1_000 + i)).collect();
    for n in &names {
        std::fs::write(dir.join(n), vec![0u8; 100_000]).unwrap();
        // Distinct modification times, so that "oldest" is well defined.
        std::thread::sleep(Duration::from_millis(20));
    }
    let mine = dir.join("notes.txt");
    std::fs::write(&mine, vec![0u8; 500_000]).unwrap();
    let mut child = Command::new(BIN)
        .args(["--listen", "127.0.0.1:0", "--no-demo", "true", "--recordings-max-total-bytes", "250000", "--recordings-dir"])
        .arg(&dir)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let t = Instant::now();
    let left = loop {
        let left: Vec<String> = names.iter().filter(|n| dir.join(n).exists()).cloned().collect();
        if left.len() <= 2 || t.elapsed() > Duration::from_secs(20) {
            break left;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    // SAFETY: signalling our own child.
    unsafe {
        libc::kill(child.id() as i32, libc::SIGTERM);
    }
    assert!(child.wait().unwrap().success());
    assert_eq!(left, names[3..].to_vec(), "the newest two are kept, the oldest three deleted");
    assert!(mine.exists(), "a file that is not one of ours is never touched");
}

//! The HTTP API fuzzed against its own OpenAPI document by Schemathesis
//! (PyPI `schemathesis`, installed by `.ci/run`), a client no one here
//! wrote: every operation but the two WebSocket upgrades, with generated
//! valid and invalid requests and stateful sequences (a session created,
//! then used). It fails on any 5xx, on any response that does not match
//! the document, on a valid request refused with 400, and on an invalid
//! one accepted. The number of examples and the seed are fixed, so the run
//! is bounded (about a minute) and repeatable.

mod common;

use std::path::Path;
use std::time::Duration;

use common::{test_config, TestServer};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn schemathesis_finds_nothing() {
    let mut cfg = test_config();
    // Advances of a million steps would outlast the fuzzer's timeouts;
    // the document says the limit the server has.
    cfg.limits.max_advance_steps = 20_000;
    // Likewise experiments: each one the fuzzer starts is over in a moment.
    cfg.limits.max_experiment_vehicle_steps = 2_000_000;
    cfg.limits.max_experiment_runs = 1_000;
    // and as many at once as it starts: the 503 of a full server is
    // tested in tests/experiments.rs.
    cfg.limits.max_experiments_running = 100_000;
    cfg.limits.max_experiments_kept = 100_000;
    let srv = TestServer::start(cfg).await;
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let config = root.join("tests/schemathesis.toml");
    let report = common::temp_dir("schemathesis");
    let mut cmd = tokio::process::Command::new("schemathesis");
    cmd.arg("--config-file")
        .arg(&config)
        .arg("run")
        .arg(srv.url("/openapi.json"))
        .args(["--checks", "all", "--max-examples", "50", "--seed", "1", "--workers", "1"])
        .args(["--generation-database", "none", "--no-color", "--request-timeout", "30"])
        // The WebSocket upgrades are not request and response; their own
        // tests talk to them over real sockets.
        .args(["--exclude-path-regex", "/(ws|foxglove)$"])
        .arg("--report-dir")
        .arg(&report)
        .kill_on_drop(true);
    let out = tokio::time::timeout(Duration::from_secs(900), cmd.output())
        .await
        .expect("schemathesis finished within 15 minutes")
        .expect("schemathesis runs (.ci/run installs it: pip install schemathesis)");
    let text = String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    let tail: String = text.lines().rev().take(60).collect::<Vec<_>>().into_iter().rev().collect::<Vec<_>>().join("\n");
    assert!(out.status.success(), "schemathesis found problems:\n{text}");
    // Not an empty run: it tested the operations and generated cases.
    let generated = text
        .lines()
        .find_map(|l| l.trim().split_once(" generated, ").and_then(|(n, _)| n.trim().parse::<u64>().ok()))
        .unwrap_or(0);
    assert!(generated > 1_000, "schemathesis generated {generated} cases:\n{tail}");
    assert!(text.contains("Tested: 36"), "not every HTTP operation was tested:\n{tail}");
    println!("{tail}");
}

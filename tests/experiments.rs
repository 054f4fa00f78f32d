//! Experiments over real sockets: a sweep started, followed and read as
//! JSON and CSV; a run opened as a session that ends where the run did,
//! bit for bit; the table the same on one thread as on three; bad input
//! refused with the field named and nothing started; cancelling; the
//! threads below the sessions' priority while a paced session ticks on.

mod common;

use std::time::{Duration, Instant};

use common::*;
use formation_server::experiments::Experiments;
use formation_server::registry::Registry;
use formation_server::wire::{ExperimentRequest, ExperimentStatus};
use serde_json::{json, Value};

/// Waits until experiment `id` is no longer running; its info.
async fn finished(srv: &TestServer, id: u64) -> Value {
    common::eventually("the experiment to finish", Duration::from_secs(120), || async {
        let info = srv.get(&format!("/v1/experiments/{id}")).await;
        (info["status"] != "running").then_some(info)
    })
    .await
}

fn sweep() -> Value {
    json!({
        "name": "k_vl on the triangle",
        "base": { "preset": "paper-fig8b-triangle" },
        "vary": { "params.gains.k_vl": [0.01, 0.03, 0.05] },
        "seeds": 2,
        "until": 15
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sweep_runs_every_combination_and_reads_back_as_json_and_csv() {
    let srv = TestServer::start(test_config()).await;
    let (status, info) = srv.call("POST", "/v1/experiments", Some(sweep())).await;
    assert_eq!(status, 201, "{info}");
    assert_eq!((info["runs"].as_u64(), info["status"].as_str()), (Some(6), Some("running")), "{info}");
    assert_eq!(info["vary"], json!(["params.gains.k_vl"]));
    let id = info["id"].as_u64().unwrap();
    let done = finished(&srv, id).await;
    assert_eq!((done["status"].as_str(), done["runs_done"].as_u64()), (Some("done"), Some(6)), "{done}");
    assert!(done["vehicle_steps"].as_u64().unwrap() > 0 && done["vehicle_steps_per_second"].as_f64().unwrap() > 0.0);
    assert!(done.get("eta_s").is_none(), "{done}");

    let results = srv.get(&format!("/v1/experiments/{id}/results")).await;
    let runs = results["runs"].as_array().unwrap();
    // The last setting varies fastest, then the seeds.
    let seen: Vec<(f64, u64)> = runs
        .iter()
        .map(|r| (r["values"]["params.gains.k_vl"].as_f64().unwrap(), r["seed"].as_u64().unwrap()))
        .collect();
    assert_eq!(seen, vec![(0.01, 1), (0.01, 2), (0.03, 1), (0.03, 2), (0.05, 1), (0.05, 2)]);
    for (k, r) in runs.iter().enumerate() {
        assert_eq!(r["run"], k as u64);
        assert_eq!(r["ended"], "until");
        assert_eq!(r["ticks"], 150, "15 s at the preset's 10 Hz: {r}");
        assert!(r["peak_error_max"].as_f64().unwrap() >= r["final_error_max"].as_f64().unwrap());
        assert!(r["path_length"].as_f64().unwrap() > 0.0 && r["control_effort"].as_f64().unwrap() > 0.0, "{r}");
    }
    // Each gain and each seed (the triangle's random start) is a run of its own.
    let final_of = |k: usize| runs[k]["final_error_max"].as_f64().unwrap();
    let distinct: std::collections::BTreeSet<u64> = (0..6).map(|k| final_of(k).to_bits()).collect();
    assert_eq!(distinct.len(), 6, "{runs:?}");
    let groups = results["groups"].as_array().unwrap();
    assert_eq!(groups.len(), 3);
    let g = &groups[0]["metrics"]["final_error_max"];
    assert_eq!((groups[0]["runs"].as_u64(), g["n"].as_u64()), (Some(2), Some(2)));
    let mean = (final_of(0) + final_of(1)) / 2.0;
    assert!((g["mean"].as_f64().unwrap() - mean).abs() < 1e-12, "{g}");

    let csv = reqwest::get(srv.url(&format!("/v1/experiments/{id}/results?format=csv"))).await.unwrap();
    assert_eq!(csv.status(), 200);
    assert!(csv.headers()["content-type"].to_str().unwrap().starts_with("text/csv"));
    let text = csv.text().await.unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 7, "{text}");
    assert!(lines[0].starts_with("run,params.gains.k_vl,seed,ended,ticks,final_error_max,"), "{}", lines[0]);
    let cells: Vec<&str> = lines[5].split(',').collect();
    assert_eq!(&cells[..4], &["4", "0.05", "1", "until"]);
    assert_eq!(cells[5].parse::<f64>().unwrap(), final_of(4), "exact numbers in the CSV");
    let listed = srv.get("/v1/experiments").await;
    assert_eq!(listed.as_array().unwrap().len(), 1);
    let (status, bad) = srv.call("GET", &format!("/v1/experiments/{id}/results?format=xml"), None).await;
    assert_eq!((status, bad["field"].as_str()), (422, Some("format")), "{bad}");
}

/// Any run, chosen at random, opened as a session and advanced to the
/// run's tick, has the run's metrics bit for bit.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_opened_as_a_session_ends_where_the_run_did() {
    let srv = TestServer::start(test_config()).await;
    let req = json!({
        "base": { "preset": "paper-fig10-passage" },
        "vary": { "params.gains.k_ob": { "from": 0.5, "to": 2.0, "count": 3 }, "obstacles.0.half_extents.x": [2.0, 3.0] },
        "seeds": [4, 9],
        "until": 30
    });
    let (status, info) = srv.call("POST", "/v1/experiments", Some(req)).await;
    assert_eq!(status, 201, "{info}");
    let id = info["id"].as_u64().unwrap();
    finished(&srv, id).await;
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().subsec_nanos();
    let k = nanos as u64 % 12;
    let run = srv.get(&format!("/v1/experiments/{id}/runs/{k}")).await;
    let row = &run["row"];
    assert_eq!(run["spec"]["params"]["gains"]["k_ob"], run["values"]["params.gains.k_ob"], "run {k}: {run}");
    assert_eq!(run["spec"]["obstacles"][0]["half_extents"]["x"], run["values"]["obstacles.0.half_extents.x"]);
    let (status, session) = srv.call("POST", &format!("/v1/experiments/{id}/runs/{k}/session"), None).await;
    assert_eq!(status, 201, "{session}");
    assert_eq!(session["status"], "paused");
    let sid = session["id"].as_u64().unwrap();
    let (status, advanced) =
        srv.call("POST", &format!("/v1/sessions/{sid}/advance"), Some(json!({ "steps": row["ticks"] }))).await;
    assert_eq!(status, 200, "{advanced}");
    let m = &advanced["metrics"];
    assert_eq!(advanced["tick"], row["ticks"]);
    for (metric, column) in [
        ("formation_error_max", "final_error_max"),
        ("formation_error_rms", "final_error_rms"),
        ("min_clearance_run", "min_clearance"),
        ("contacts", "contacts"),
    ] {
        assert_eq!(m[metric], row[column], "run {k}, {metric}: session {m}, run {row}");
    }
    let (status, missing) = srv.call("GET", &format!("/v1/experiments/{id}/runs/12"), None).await;
    assert_eq!(status, 404, "{missing}");
}

/// The table depends on the runs' specs and seeds alone: one thread and
/// three give the same rows.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_table_is_the_same_on_any_number_of_threads() {
    let registry = Registry::new(test_config());
    let experiments = Experiments::default();
    let req: ExperimentRequest = serde_json::from_value(json!({
        "base": { "preset": "paper-fig6-diamond" },
        "vary": { "params.gains.k_iv": [0.05, 0.2], "params.gains.rotation": [true, false] },
        "seeds": 3,
        "until": 10
    }))
    .unwrap();
    let mut tables = Vec::new();
    for threads in [1, 3] {
        let exp = experiments.start(req.clone(), &registry, Some(threads)).unwrap();
        let until = Instant::now() + Duration::from_secs(120);
        while exp.status() == ExperimentStatus::Running && Instant::now() < until {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        assert_eq!(exp.info().threads, threads as u64);
        let mut rows: Vec<Value> = exp.rows().iter().map(|r| serde_json::to_value(r).unwrap()).collect();
        for r in &mut rows {
            r.as_object_mut().unwrap().remove("wall_ms");
        }
        assert_eq!(rows.len(), 12);
        tables.push(rows);
    }
    assert_eq!(tables[0], tables[1]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_experiments_are_refused_with_the_field_named_and_nothing_starts() {
    let mut cfg = test_config();
    cfg.limits.max_experiment_runs = 50;
    let srv = TestServer::start(cfg).await;
    let base = json!({ "preset": "paper-fig8b-triangle" });
    let cases = [
        (json!({ "base": base, "vary": { "params.gains.k_xx": [1] } }), "vary.params.gains.k_xx", "names nothing"),
        (
            json!({ "base": base, "vary": { "params.gains.k_vl": [0.1, "fast"] } }),
            "vary.params.gains.k_vl[1]",
            "a number",
        ),
        (
            json!({ "base": base, "vary": { "params.gains.rotation": [1.0] } }),
            "vary.params.gains.rotation[0]",
            "true or false",
        ),
        (json!({ "base": base, "vary": { "params.gains.k_vl": [] } }), "vary.params.gains.k_vl", "empty"),
        (
            json!({ "base": base, "vary": { "params.gains.k_vl": [-1.0] } }),
            "vary.params.gains.k_vl",
            "at params.gains.k_vl = -1",
        ),
        (json!({ "base": base, "vary": { "seed": [1, 2] } }), "vary.seed", "cannot be varied"),
        (
            json!({ "base": base, "vary": { "params.gains.k_vl": { "from": 0, "to": 1, "count": 11 } }, "seeds": 5 }),
            "vary",
            "more than 50",
        ),
        (json!({ "base": base, "seeds": [] }), "seeds", "empty"),
        (json!({ "base": base, "seeds": [3, 3] }), "seeds", "twice"),
        (json!({ "base": base, "until": -1 }), "until", "positive"),
        (json!({ "base": { "preset": "no-such" } }), "base.preset", "no preset"),
        (
            json!({ "base": { "preset": "paper-fig8b-triangle", "params": { "gains": { "k_vl": -2 } } } }),
            "base.gains.k_vl",
            "0 or more",
        ),
        (
            json!({ "base": { "vehicles": [{ "x": 0, "y": 0 }], "formation": { "vehicles": [{ "leader_offset": { "x": 1, "y": 0 } }] } } }),
            "until",
            "required",
        ),
        (json!({ "base": base, "settle": { "below": 0, "for": 1 } }), "settle.below", "positive"),
    ];
    for (body, field, says) in cases {
        let (status, e) = srv.call("POST", "/v1/experiments", Some(body.clone())).await;
        assert!(status == 400 || status == 422, "{status} for {body}: {e}");
        assert_eq!(e["field"].as_str(), Some(field), "{body}: {e}");
        assert!(e["message"].as_str().unwrap().contains(says), "{body}: {e}");
    }
    let (status, e) = srv.call("POST", "/v1/experiments", Some(json!({ "base": base, "vary": 3 }))).await;
    assert_eq!(status, 400, "{e}");
    assert_eq!(srv.get("/v1/experiments").await, json!([]), "nothing started");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_running_experiment_is_cancelled_then_removed_and_the_count_of_them_is_bounded() {
    let mut cfg = test_config();
    cfg.limits.max_experiments_running = 1;
    let srv = TestServer::start(cfg).await;
    let long = long_experiment();
    let (status, info) = srv.call("POST", "/v1/experiments", Some(long.clone())).await;
    assert_eq!(status, 201, "{info}");
    let id = info["id"].as_u64().unwrap();
    let (status, e) = srv.call("POST", "/v1/experiments", Some(long)).await;
    assert_eq!((status, e["code"].as_str()), (503, Some("too_many_experiments")), "{e}");
    let (status, cancelled) = srv.call("DELETE", &format!("/v1/experiments/{id}"), None).await;
    assert_eq!(status, 202, "{cancelled}");
    let info = finished(&srv, id).await;
    assert_eq!(info["status"], "cancelled", "{info}");
    assert!(info["runs_done"].as_u64().unwrap() < LONG_RUNS);
    let rows = srv.get(&format!("/v1/experiments/{id}/results")).await;
    assert_eq!(rows["runs"].as_array().unwrap().len() as u64, info["runs_done"].as_u64().unwrap());
    assert_eq!(srv.call("DELETE", &format!("/v1/experiments/{id}"), None).await.0, 204);
    assert_eq!(srv.call("GET", &format!("/v1/experiments/{id}"), None).await.0, 404);
    assert_eq!(srv.call("DELETE", &format!("/v1/experiments/{id}"), None).await.0, 404);
}

/// The runs of [`long_experiment`].
const LONG_RUNS: u64 = 20_000;

/// An experiment that runs for minutes on two cores of any machine we
/// have seen (400 runs of it took 1.7 s on the fastest, a Zen 4), for
/// the tests that look at one while it runs and cancel it.
fn long_experiment() -> Value {
    json!({ "base": { "preset": "paper-fig10-passage" }, "seeds": LONG_RUNS, "until": 300 })
}

/// The nice value of this process's threads whose name starts with `prefix`.
fn nice_of_threads(prefix: &str) -> Vec<i64> {
    let mut out = Vec::new();
    for t in std::fs::read_dir("/proc/self/task").unwrap().flatten() {
        let comm = std::fs::read_to_string(t.path().join("comm")).unwrap_or_default();
        if comm.trim().starts_with(prefix) {
            let stat = std::fs::read_to_string(t.path().join("stat")).unwrap_or_default();
            // After the name's closing parenthesis: field 3 on; nice is field 19.
            let rest = &stat[stat.rfind(')').unwrap() + 2..];
            out.push(rest.split(' ').nth(16).unwrap().parse().unwrap());
        }
    }
    out
}

/// An experiment's threads run below the sessions (nice 10), so a paced
/// session ticks on while every core is in the experiment. How close to
/// on time is measured with the load tool (docs/experiments.md), not
/// asserted here.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn experiment_threads_run_below_the_paced_sessions() {
    let srv = TestServer::start(test_config()).await;
    let sid = srv.create(json!({ "preset": "paper-fig10-passage", "rate_hz": 50, "record": false })).await;
    let long = long_experiment();
    let (status, info) = srv.call("POST", "/v1/experiments", Some(long)).await;
    assert_eq!(status, 201, "{info}");
    let id = info["id"].as_u64().unwrap();
    let nice = common::eventually("the experiment's threads", Duration::from_secs(10), || async {
        let n = nice_of_threads(&format!("experiment-{id}-"));
        (n.len() == std::thread::available_parallelism().map_or(1, |n| n.get())).then_some(n)
    })
    .await;
    assert!(nice.iter().all(|&n| n == 10), "{nice:?}");
    let before = srv.get(&format!("/v1/sessions/{sid}")).await["tick"].as_u64().unwrap();
    tokio::time::sleep(Duration::from_secs(2)).await;
    let after = srv.get(&format!("/v1/sessions/{sid}")).await["tick"].as_u64().unwrap();
    assert!(after - before >= 50, "the session ticks on beside the experiment: {before} to {after} in 2 s at 50 Hz");
    let running = srv.get(&format!("/v1/experiments/{id}")).await;
    assert_eq!(running["status"], "running", "{running}");
    assert!(running["eta_s"].as_f64().unwrap() > 0.0, "{running}");
    srv.call("DELETE", &format!("/v1/experiments/{id}"), None).await;
    finished(&srv, id).await;
}

/// The progress stream: runs done never go back, the last word is `done`
/// with every run, then a normal close.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn progress_comes_over_a_websocket_until_the_experiment_ends() {
    let srv = TestServer::start(test_config()).await;
    let req = json!({ "base": { "preset": "paper-fig10-passage" }, "seeds": 40, "until": 40 });
    let (status, info) = srv.call("POST", "/v1/experiments", Some(req)).await;
    assert_eq!(status, 201, "{info}");
    let id = info["id"].as_u64().unwrap();
    let mut ws = srv.ws(&format!("/v1/experiments/{id}/ws")).await;
    let mut done_counts = Vec::new();
    let last = loop {
        let m = ws.next_json(Duration::from_secs(60)).await.expect("a progress message");
        done_counts.push(m["experiment"]["runs_done"].as_u64().unwrap());
        if m["type"] == "done" {
            break m;
        }
        assert_eq!(m["type"], "progress", "{m}");
    };
    assert!(done_counts.windows(2).all(|w| w[0] <= w[1]), "{done_counts:?}");
    assert_eq!(last["experiment"]["runs_done"], 40, "{last}");
    assert_eq!(last["experiment"]["status"], "done");
    assert_eq!(ws.close_code(Duration::from_secs(5)).await, Some(1000));
    let missing = tokio_tungstenite::connect_async(srv.ws_url("/v1/experiments/999/ws")).await;
    assert!(missing.is_err(), "no stream for an experiment that is not there");
}

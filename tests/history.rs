//! A session's past over real sockets: any past state bit for bit as the
//! session had it, the history's horizon within its budget, a seek that
//! returns exactly and drops what came after, and forks that go on as the
//! original did without changes and differently with one.

mod common;

use std::time::Duration;

use common::recordings::{finish, python_summary};
use common::{test_config, TestServer};
use formation_server::Config;
use serde_json::{json, Value};

const SEC: Duration = Duration::from_secs(1);

/// The Fig. 10 passage (six vehicles, two obstacles), paused, at 50 Hz.
fn passage() -> Value {
    json!({ "preset": "paper-fig10-passage", "paused": true, "rate_hz": 50 })
}

async fn advance(srv: &TestServer, id: u64, steps: u64) {
    let (status, v) = srv.call("POST", &format!("/v1/sessions/{id}/advance"), Some(json!({ "steps": steps }))).await;
    assert_eq!(status, 200, "advance: {v}");
}

async fn state(srv: &TestServer, id: u64, query: &str) -> Value {
    srv.get(&format!("/v1/sessions/{id}/state{query}")).await
}

/// A state without the session's id, to compare a fork's with its parent's.
fn anonymous(mut s: Value) -> Value {
    s.as_object_mut().unwrap().remove("session");
    s
}

async fn command(srv: &TestServer, method: &str, path: &str, body: Value) {
    let (status, v) = srv.call(method, path, Some(body)).await;
    assert!(status < 300, "{method} {path}: {status} {v}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_past_state_is_the_state_the_session_had_then_commands_and_all() {
    let srv = TestServer::start(Config { recorder: None, ..test_config() }).await;
    let id = srv.create(passage()).await;
    let mut seen = vec![state(&srv, id, "?forces=true").await];
    // 5,000 steps in chunks, past two keyframes, with commands on the way.
    for chunk in 0..20u64 {
        advance(&srv, id, 250).await;
        seen.push(state(&srv, id, "?forces=true").await);
        match chunk % 4 {
            0 => {
                command(
                    &srv,
                    "POST",
                    &format!("/v1/sessions/{id}/obstacles/1/move"),
                    json!({ "by": { "x": 0.1, "y": -0.05 } }),
                )
                .await
            }
            1 => {
                command(
                    &srv,
                    "PATCH",
                    &format!("/v1/sessions/{id}"),
                    json!({ "gains": { "k_ob": 1.5 + chunk as f64 / 10.0 } }),
                )
                .await
            }
            2 => {
                command(
                    &srv,
                    "PUT",
                    &format!("/v1/sessions/{id}/leader"),
                    json!({ "mode": "go_to", "target": { "x": 60.0 + chunk as f64, "y": 2.0 } }),
                )
                .await
            }
            _ => {
                command(
                    &srv,
                    "POST",
                    &format!("/v1/sessions/{id}/obstacles"),
                    json!({ "type": "circle", "center": { "x": 90.0 + chunk as f64, "y": 9.0 }, "radius": 1.0 }),
                )
                .await
            }
        }
    }
    let history = srv.get(&format!("/v1/sessions/{id}/history")).await;
    assert_eq!(history["enabled"], true);
    assert_eq!(history["first_tick"], 0, "{history}");
    assert_eq!(history["last_tick"], 5000);
    assert!(history["keyframes"].as_array().unwrap().len() >= 3, "{history}");
    // Each command and each advance, in order, with the tick that first shows it.
    let commands = history["commands"].as_array().unwrap();
    assert_eq!(commands.iter().filter(|c| c["event"]["kind"] == "obstacle_moved").count(), 5);
    assert!(commands.windows(2).all(|w| w[0]["tick"].as_u64() <= w[1]["tick"].as_u64()));

    for s in &seen {
        let tick = s["tick"].as_u64().unwrap();
        let past = state(&srv, id, &format!("?tick={tick}&forces=true")).await;
        assert_eq!(&past, s, "the state of tick {tick}");
    }
    // With the obstacles of then: the first move had not happened at 250.
    let then = state(&srv, id, "?tick=250&obstacles=true").await;
    let later = state(&srv, id, "?tick=251&obstacles=true").await;
    assert_eq!(then["obstacles"][0]["center"]["x"], 33.5, "{}", then["obstacles"]);
    assert_eq!(later["obstacles"][0]["center"]["x"], 33.6, "{}", later["obstacles"]);
    assert_eq!(state(&srv, id, "?obstacles=true").await["obstacles"].as_array().unwrap().len(), 11);
    // Between two states seen, a tick no one asked for then: one step on
    // from the state before it, as the session stepped.
    let mid = state(&srv, id, "?tick=1234").await;
    assert_eq!(mid["tick"], 1234);
    assert_ne!(mid["vehicles"], seen[4]["vehicles"]);

    // The future and nonsense name the field, and change nothing.
    for query in ["?tick=5001", "?tick=-1", "?tick=x"] {
        let (status, v) = srv.call("GET", &format!("/v1/sessions/{id}/state{query}"), None).await;
        assert!((400..500).contains(&status), "{query}: {status} {v}");
        let named = v["field"] == "tick" || v["message"].as_str().unwrap().contains("tick");
        assert!(named, "{query}: {v}");
    }
    assert_eq!(state(&srv, id, "").await["tick"], 5000);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_viewer_saw_what_the_history_gives_back() {
    let srv = TestServer::start(Config { recorder: None, ..test_config() }).await;
    let id = srv.create(json!({ "preset": "paper-fig10-passage", "rate_hz": 50, "real_time_factor": 20 })).await;
    let mut ws = srv.ws(&format!("/v1/sessions/{id}/ws?frame_rate_hz=5")).await;
    let mut frames = Vec::new();
    while frames.len() < 12 {
        let f = ws.next_of("state", 10 * SEC).await.expect("a state frame");
        frames.push(f);
    }
    for f in &frames {
        let tick = f["tick"].as_u64().unwrap();
        let past = state(&srv, id, &format!("?tick={tick}")).await;
        assert_eq!(past["vehicles"], f["vehicles"], "tick {tick}");
        assert_eq!(past["leader"], f["leader"], "tick {tick}");
        assert_eq!(past["metrics"], f["metrics"], "tick {tick}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fork_goes_on_as_the_original_did_and_differs_with_a_change() {
    let srv = TestServer::start(test_config()).await;
    let parent = srv.create(passage()).await;
    advance(&srv, parent, 1500).await;
    let at_1500 = state(&srv, parent, "?forces=true").await;
    advance(&srv, parent, 1500).await;
    let at_3000 = state(&srv, parent, "?forces=true").await;

    let (status, fork) = srv.call("POST", &format!("/v1/sessions/{parent}/fork"), Some(json!({ "tick": 1500 }))).await;
    assert_eq!(status, 201, "{fork}");
    let f = fork["id"].as_u64().unwrap();
    assert_ne!(f, parent);
    assert_eq!(fork["fork"], json!({ "parent": parent, "tick": 1500 }));
    assert_eq!(fork["status"], "paused", "as its parent is");
    // The fork counts its own commands from none; the rest is the same bits.
    let strip = |s: Value| {
        let mut s = anonymous(s);
        s.as_object_mut().unwrap().remove("command_seq");
        s
    };
    assert_eq!(strip(state(&srv, f, "?forces=true").await), strip(at_1500.clone()));
    advance(&srv, f, 1500).await;
    assert_eq!(strip(state(&srv, f, "?forces=true").await), strip(at_3000.clone()));

    // The obstacle two units to one side at the fork's tick: another course.
    let body = json!({
        "tick": 1500,
        "name": "what if",
        "obstacles": { "move": [{ "id": 1, "by": { "x": 0, "y": 2 } }] },
        "leader": { "mode": "go_to", "target": { "x": -30, "y": 20 } },
    });
    let (status, other) = srv.call("POST", &format!("/v1/sessions/{parent}/fork"), Some(body)).await;
    assert_eq!(status, 201, "{other}");
    let o = other["id"].as_u64().unwrap();
    assert_eq!(other["name"], "what if");
    let obstacles = srv.get(&format!("/v1/sessions/{o}/obstacles")).await;
    let parent_obstacles = srv.get(&format!("/v1/sessions/{parent}/obstacles")).await;
    assert_ne!(obstacles, parent_obstacles);
    advance(&srv, o, 1500).await;
    let other_3000 = state(&srv, o, "").await;
    assert_eq!(other_3000["tick"], 3000);
    assert_ne!(other_3000["vehicles"], at_3000["vehicles"]);
    // Its history begins at the fork, with the move as its first command.
    let h = srv.get(&format!("/v1/sessions/{o}/history")).await;
    assert_eq!(h["first_tick"], 1500);
    let kinds: Vec<&Value> = h["commands"].as_array().unwrap().iter().map(|c| &c["event"]["kind"]).collect();
    assert_eq!(kinds, ["leader_mode", "obstacle_moved", "advanced"], "{h}");
    assert!(h["commands"].as_array().unwrap()[..2].iter().all(|c| c["tick"] == 1501), "{h}");

    // A fork that would refuse a change is not made at all.
    let before = srv.get("/v1/sessions").await.as_array().unwrap().len();
    for (body, field) in [
        (
            json!({ "tick": 1500, "obstacles": { "move": [{ "id": 99, "by": { "x": 1, "y": 0 } }] } }),
            "obstacles.move[0].id",
        ),
        (json!({ "tick": 1500, "gains": { "k_ob": -1 } }), "gains.k_ob"),
        (json!({ "tick": 3001 }), "tick"),
        (json!({ "tick": 10, "rate_hz": 0 }), "rate_hz"),
        (json!({ "tick": 10, "colour": "red" }), "colour"),
    ] {
        let (status, v) = srv.call("POST", &format!("/v1/sessions/{parent}/fork"), Some(body.clone())).await;
        assert!((400..500).contains(&status), "{body}: {status} {v}");
        assert_eq!(v["field"], field, "{body}: {v}");
    }
    assert_eq!(srv.get("/v1/sessions").await.as_array().unwrap().len(), before);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_seek_returns_exactly_and_drops_what_came_after() {
    let srv = TestServer::start(Config { recorder: None, ..test_config() }).await;
    let id = srv.create(passage()).await;
    let twin = srv.create(passage()).await;
    advance(&srv, id, 1000).await;
    advance(&srv, twin, 1000).await;
    let at_1000 = state(&srv, id, "").await;
    command(&srv, "POST", &format!("/v1/sessions/{id}/obstacles/1/move"), json!({ "by": { "x": 0, "y": 3 } })).await;
    advance(&srv, id, 1000).await;
    let mut ws = srv.ws(&format!("/v1/sessions/{id}/ws")).await;
    ws.next_of("description", 5 * SEC).await.unwrap();

    let (status, seek) = srv.call("POST", &format!("/v1/sessions/{id}/seek"), Some(json!({ "tick": 1000 }))).await;
    assert_eq!(status, 200, "{seek}");
    assert_eq!(seek["from_tick"], 2000);
    assert_eq!(seek["to_tick"], 1000);
    // The move and the advance after it.
    assert_eq!(seek["commands_dropped"], 2);
    let now = state(&srv, id, "").await;
    assert_eq!(now["tick"], 1000);
    assert_eq!(now["vehicles"], at_1000["vehicles"]);
    assert_eq!(
        srv.get(&format!("/v1/sessions/{id}/obstacles")).await,
        srv.get(&format!("/v1/sessions/{twin}/obstacles")).await
    );
    // A viewer is told, and sees the jump.
    let event = ws.next_of("event", 5 * SEC).await.unwrap();
    assert_eq!(event["event"]["kind"], "seeked", "{event}");
    let frame = ws.next_of("state", 5 * SEC).await.unwrap();
    assert_eq!(frame["tick"], 1000);

    // On from there as if the move had never been.
    advance(&srv, id, 1000).await;
    advance(&srv, twin, 1000).await;
    assert_eq!(state(&srv, id, "").await["vehicles"], state(&srv, twin, "").await["vehicles"]);
    let h = srv.get(&format!("/v1/sessions/{id}/history")).await;
    assert!(h["commands"].as_array().unwrap().iter().all(|c| c["event"]["kind"] != "obstacle_moved"), "{h}");

    for body in [json!({ "tick": 2001 }), json!({ "tick": -3 }), json!({})] {
        let (status, v) = srv.call("POST", &format!("/v1/sessions/{id}/seek"), Some(body.clone())).await;
        assert!((400..500).contains(&status), "{body}: {status} {v}");
        let named = v["field"] == "tick" || v["message"].as_str().unwrap().contains("`tick`");
        assert!(named, "{body}: {v}");
    }
    assert_eq!(state(&srv, id, "").await["tick"], 2000);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_budget_moves_the_horizon_and_no_budget_keeps_no_past() {
    let mut cfg = Config { recorder: None, ..test_config() };
    // A few keyframes of the passage (about 25 KB each).
    cfg.history.session_bytes = 120_000;
    let srv = TestServer::start(cfg).await;
    let id = srv.create(passage()).await;
    advance(&srv, id, 40_000).await;
    let h = srv.get(&format!("/v1/sessions/{id}/history")).await;
    assert!(h["bytes"].as_u64().unwrap() <= 120_000, "{h}");
    assert!(h["keyframes_thinned"].as_u64().unwrap() > 0, "{h}");
    assert!(h["keyframes_dropped"].as_u64().unwrap() > 0, "{h}");
    let first = h["first_tick"].as_u64().unwrap();
    assert!(first > 0, "{h}");
    // Keyframes stay at most three intervals apart.
    let ticks: Vec<u64> = h["keyframes"].as_array().unwrap().iter().map(|k| k["tick"].as_u64().unwrap()).collect();
    let every = h["keyframe_every"].as_u64().unwrap();
    assert!(ticks.windows(2).all(|w| w[1] - w[0] <= 3 * every), "{ticks:?}");
    assert_eq!(state(&srv, id, &format!("?tick={first}")).await["tick"], first);
    let (status, v) = srv.call("GET", &format!("/v1/sessions/{id}/state?tick={}", first - 1), None).await;
    assert_eq!(status, 422, "{v}");
    assert!(v["message"].as_str().unwrap().contains("before the session's history begins"), "{v}");
    let metrics = reqwest::get(srv.url("/metrics")).await.unwrap().text().await.unwrap();
    assert!(metrics.contains("formation_history_bytes "), "{metrics}");

    let mut off = Config { recorder: None, ..test_config() };
    off.history.session_bytes = 0;
    let srv = TestServer::start(off).await;
    let id = srv.create(passage()).await;
    advance(&srv, id, 10).await;
    assert_eq!(srv.get(&format!("/v1/sessions/{id}/history")).await["enabled"], false);
    let (status, v) = srv.call("GET", &format!("/v1/sessions/{id}/state?tick=5"), None).await;
    assert_eq!(status, 422, "{v}");
    assert!(v["message"].as_str().unwrap().contains("keeps no history"), "{v}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_seek_is_marked_in_the_recording_which_stays_in_order() {
    let cfg = test_config();
    let dir = cfg.recorder.as_ref().unwrap().dir.clone();
    let srv = TestServer::start(cfg).await;
    // Running (an advance would outrun the recording's writer).
    let id = srv.create(json!({ "preset": "paper-fig6-diamond", "real_time_factor": 5, "record": true })).await;
    let at = |t: u64| {
        let srv = &srv;
        async move {
            common::eventually(&format!("tick {t}"), 20 * SEC, || async {
                (srv.get(&format!("/v1/sessions/{id}")).await["tick"].as_u64() >= Some(t)).then_some(())
            })
            .await
        }
    };
    at(100).await;
    let (status, v) = srv.call("POST", &format!("/v1/sessions/{id}/seek"), Some(json!({ "tick": 40 }))).await;
    assert_eq!(status, 200, "{v}");
    at(90).await;
    let listed = finish(&srv, id).await;
    let file = dir.join(listed["name"].as_str().unwrap());
    // Read back by PyPI's mcap: the seek is an event, log times never go
    // back, and the states after it are of ticks 41 on again.
    let s = python_summary(&file);
    assert_eq!(s["in_order"], true, "{s}");
    assert_eq!(s["bad_json"], 0, "{s}");
    let kinds: Vec<&str> = s["event_kinds"].as_array().unwrap().iter().filter_map(Value::as_str).collect();
    assert_eq!(kinds.iter().filter(|k| **k == "seeked").count(), 1, "{kinds:?}");
    let ticks: Vec<u64> = s["vehicle_ticks"].as_array().unwrap().iter().filter_map(Value::as_u64).collect();
    let back =
        ticks.windows(2).position(|w| w[1] < w[0]).unwrap_or_else(|| panic!("the states go back once: {ticks:?}"));
    assert!(ticks[back] >= 100 && ticks[back + 1] <= 50, "{ticks:?}");
    assert!(ticks[back + 1..].windows(2).all(|w| w[1] > w[0]), "{ticks:?}");
    assert!(*ticks.last().unwrap() >= 90, "{ticks:?}");
}

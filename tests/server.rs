//! The session service over real sockets: many sessions, commands seen in
//! the next tick, pacing, advancing, failure isolation, slow clients, limits
//! and shutdown.

mod common;

use std::time::Duration;

use common::{diamond, rss_bytes, test_config, TestServer};
use formation_server::Config;
use serde_json::{json, Value};

const SEC: Duration = Duration::from_secs(1);

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_hundred_sessions_run_at_once() {
    // Recording is tested on its own (tests/recording*.rs); here it would only
    // add a hundred writer threads to the memory the slow-client test watches.
    let srv = TestServer::start(Config { recorder: None, ..test_config() }).await;
    let mut ids = Vec::new();
    for i in 0..100 {
        let spec = json!({ "preset": "paper-fig6-diamond", "seed": i + 1, "rate_hz": 50, "name": format!("s{i}") });
        ids.push(srv.create(spec).await);
    }
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let list = srv.get("/v1/sessions").await;
    let list = list.as_array().unwrap();
    assert_eq!(list.len(), 100);
    for s in list {
        assert_eq!(s["status"], "running", "{s}");
        // At 50 Hz for well over a second, every session has ticked many times.
        assert!(s["tick"].as_u64().unwrap() >= 40, "{s}");
        assert_eq!(s["vehicles"], 4);
    }
    // Each keeps its own world: different seeds, different states.
    let a = srv.get(&format!("/v1/sessions/{}/state", ids[0])).await;
    let b = srv.get(&format!("/v1/sessions/{}/state", ids[1])).await;
    assert_ne!(a["vehicles"][0]["x"], b["vehicles"][0]["x"]);
    for id in ids {
        let (status, _) = srv.call("DELETE", &format!("/v1/sessions/{id}"), None).await;
        assert_eq!(status, 204);
    }
    assert_eq!(srv.get("/v1/sessions").await.as_array().unwrap().len(), 0);
    let metrics = reqwest::get(srv.url("/metrics")).await.unwrap().text().await.unwrap();
    assert!(metrics.contains("formation_sessions_created_total 100"), "{metrics}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_websocket_command_is_reflected_in_the_next_tick() {
    let srv = TestServer::start(test_config()).await;
    let id = srv.create(diamond(20.0)).await;
    let mut ws = srv.ws(&format!("/v1/sessions/{id}/ws?frame_rate_hz=2")).await;
    let d = ws.next_json(5 * SEC).await.unwrap();
    assert_eq!(d["type"], "description");
    assert_eq!(d["session"]["id"], id);
    assert_eq!(d["spec"]["formation"]["vehicles"].as_array().unwrap().len(), 4);
    ws.next_of("state", 5 * SEC).await.unwrap();

    ws.send(json!({ "type": "set_leader", "request_id": "go-1", "leader": { "mode": "go_to", "target": { "x": 40, "y": 5 } } })).await;
    let ack = ws.reply_to(&json!("go-1"), 5 * SEC).await;
    assert_eq!(ack["type"], "ack", "{ack}");
    let tick = ack["tick"].as_u64().unwrap();
    let seq = ack["command_seq"].as_u64().unwrap();
    // At 2 frames/s the client would normally wait ten ticks; the frame of
    // the command's tick is sent at once instead.
    let started = std::time::Instant::now();
    let frame = loop {
        let f = ws.next_of("state", 5 * SEC).await.unwrap();
        if f["tick"].as_u64().unwrap() >= tick {
            break f;
        }
    };
    assert!(started.elapsed() < Duration::from_millis(400), "took {:?}", started.elapsed());
    assert_eq!(frame["tick"].as_u64().unwrap(), tick, "the first frame at or after the ack's tick is that tick");
    assert_eq!(frame["leader"]["mode"]["mode"], "go_to");
    assert!(frame["command_seq"].as_u64().unwrap() >= seq);
    assert!(frame["leader"]["velocity"]["x"].as_f64().unwrap() > 0.0, "the leader started moving: {}", frame["leader"]);

    // Over HTTP too: the command answers with its tick, and the state at
    // that tick shows it.
    let (status, r) = srv
        .call(
            "POST",
            &format!("/v1/sessions/{id}/obstacles"),
            Some(json!({ "type": "circle", "center": { "x": 5, "y": 5 }, "radius": 1 })),
        )
        .await;
    assert_eq!(status, 201, "{r}");
    let oid = r["obstacle"]["id"].as_u64().unwrap();
    let ev = ws.next_of("event", 5 * SEC).await.unwrap();
    assert_eq!(ev["event"]["kind"], "obstacle_added", "{ev}");
    assert_eq!(ev["source"], "http");
    assert_eq!(ev["event"]["obstacle"]["id"], oid);
    let list = srv.get(&format!("/v1/sessions/{id}/obstacles")).await;
    assert_eq!(list.as_array().unwrap().len(), 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn many_clients_watch_and_command_one_session() {
    let srv = TestServer::start(test_config()).await;
    let id = srv.create(diamond(20.0)).await;
    let mut a = srv.ws(&format!("/v1/sessions/{id}/ws")).await;
    let mut b = srv.ws(&format!("/v1/sessions/{id}/ws?forces=true")).await;
    a.next_of("description", 5 * SEC).await.unwrap();
    b.next_of("description", 5 * SEC).await.unwrap();
    a.send(json!({ "type": "add_obstacle", "request_id": 7, "obstacle": { "type": "rectangle", "center": { "x": 0, "y": 30 }, "half_extents": { "x": 2, "y": 1 } } })).await;
    let ack = a.reply_to(&json!(7), 5 * SEC).await;
    assert_eq!(ack["type"], "ack");
    let oid = ack["result"]["id"].as_u64().unwrap();
    let ev = b.next_of("event", 5 * SEC).await.unwrap();
    assert_eq!(ev["event"]["kind"], "obstacle_added");
    assert_eq!(ev["source"], "ws");
    b.send(json!({ "type": "move_obstacle", "request_id": "m", "id": oid, "by": { "x": 3, "y": 0 } })).await;
    assert_eq!(b.reply_to(&json!("m"), 5 * SEC).await["type"], "ack");
    let ev = loop {
        let e = a.next_of("event", 5 * SEC).await.unwrap();
        if e["event"]["kind"] == "obstacle_moved" {
            break e;
        }
    };
    assert_eq!(ev["event"]["obstacle"]["center"]["x"], 3.0);
    // Only the client that asked gets forces.
    let fb = b.next_of("state", 5 * SEC).await.unwrap();
    assert_eq!(fb["forces"].as_array().unwrap().len(), 4);
    let fa = a.next_of("state", 5 * SEC).await.unwrap();
    assert!(fa.get("forces").is_none());
    // Pause from one client: everyone sees the event and the frames stop.
    a.send(json!({ "type": "pause", "request_id": 1 })).await;
    assert_eq!(a.reply_to(&json!(1), 5 * SEC).await["type"], "ack");
    loop {
        let e = b.next_of("event", 5 * SEC).await.unwrap();
        if e["event"]["kind"] == "paused" {
            break;
        }
    }
    let info = srv.get(&format!("/v1/sessions/{id}")).await;
    assert_eq!(info["status"], "paused");
    assert_eq!(info["clients"], 2);
    let t0 = info["tick"].as_u64().unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(srv.get(&format!("/v1/sessions/{id}")).await["tick"].as_u64().unwrap(), t0);
    b.send(json!({ "type": "resume", "request_id": 2 })).await;
    assert_eq!(b.reply_to(&json!(2), 5 * SEC).await["type"], "ack");
    common::eventually("the resumed session ticks on", 5 * SEC, || async {
        (srv.get(&format!("/v1/sessions/{id}")).await["tick"].as_u64().unwrap() > t0).then_some(())
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_keep_their_rates_and_advance_when_paused() {
    let srv = TestServer::start(test_config()).await;
    let slow = srv.create(json!({ "preset": "paper-fig6-diamond", "rate_hz": 10 })).await;
    let fast = srv.create(json!({ "preset": "paper-fig6-diamond", "rate_hz": 10, "real_time_factor": 10 })).await;
    let batch = srv.create(json!({ "preset": "paper-fig6-diamond", "unthrottled": true })).await;
    let t = std::time::Instant::now();
    tokio::time::sleep(Duration::from_secs(2)).await;
    // A reader may wait a tick or two for the session's latest state: the
    // time is taken when the answer is in.
    let ticks_at = |id: u64| {
        let srv = &srv;
        async move {
            let ticks = srv.get(&format!("/v1/sessions/{id}")).await["tick"].as_f64().unwrap();
            (ticks, t.elapsed().as_secs_f64())
        }
    };
    let (slow_ticks, el) = ticks_at(slow).await;
    // Absolute deadlines: the count matches the elapsed time to a tick or two.
    assert!((slow_ticks - 10.0 * el).abs() <= 2.0, "slow {slow_ticks} in {el}s");
    let (fast_ticks, el) = ticks_at(fast).await;
    assert!((fast_ticks - 100.0 * el).abs() <= 5.0, "fast {fast_ticks} in {el}s");
    let (batch_ticks, _) = ticks_at(batch).await;
    assert!(batch_ticks > 10.0 * fast_ticks, "unthrottled {batch_ticks} vs {fast_ticks}");

    // Advancing a paused session: by steps, then up to a time.
    let (s, v) = srv.call("POST", &format!("/v1/sessions/{slow}/advance"), Some(json!({ "steps": 5 }))).await;
    assert_eq!((s, v["code"].as_str()), (409, Some("not_paused")), "{v}");
    let (s, _) = srv.call("PATCH", &format!("/v1/sessions/{slow}"), Some(json!({ "paused": true }))).await;
    assert_eq!(s, 200);
    let t0 = srv.get(&format!("/v1/sessions/{slow}")).await["tick"].as_u64().unwrap();
    let (s, v) = srv.call("POST", &format!("/v1/sessions/{slow}/advance"), Some(json!({ "steps": 500 }))).await;
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["tick"].as_u64().unwrap(), t0 + 500);
    let target = v["sim_time"].as_f64().unwrap() + 20.0;
    let (s, v) = srv.call("POST", &format!("/v1/sessions/{slow}/advance"), Some(json!({ "until": target }))).await;
    assert_eq!(s, 200, "{v}");
    assert!((v["sim_time"].as_f64().unwrap() - target).abs() < 1e-6, "{v}");
    assert_eq!(v["steps"], 200);
    // Changing the rate changes dt from the next step, and time goes on from where it was.
    let (s, _) = srv.call("PATCH", &format!("/v1/sessions/{slow}"), Some(json!({ "rate_hz": 100 }))).await;
    assert_eq!(s, 200);
    let (_, v) = srv.call("POST", &format!("/v1/sessions/{slow}/advance"), Some(json!({ "steps": 100 }))).await;
    assert!((v["sim_time"].as_f64().unwrap() - (target + 1.0)).abs() < 1e-6, "{v}");
    assert!(v.get("samples").is_none(), "{v}");

    // With samples on the way: every 30 steps of 100, and the last one.
    let tick = v["tick"].as_u64().unwrap();
    let (s, v) = srv
        .call("POST", &format!("/v1/sessions/{slow}/advance"), Some(json!({ "steps": 100, "sample_every": 30 })))
        .await;
    assert_eq!(s, 200, "{v}");
    let ticks: Vec<u64> = v["samples"].as_array().unwrap().iter().map(|x| x["tick"].as_u64().unwrap()).collect();
    assert_eq!(ticks, [30, 60, 90, 100].map(|d| tick + d), "{v}");
    let last = v["samples"].as_array().unwrap().last().unwrap();
    assert_eq!((&last["metrics"], &last["sim_time"]), (&v["metrics"], &v["sim_time"]));
    // The same state as one advance without samples would give.
    let state = srv.get(&format!("/v1/sessions/{slow}")).await;
    assert_eq!(state["tick"].as_u64(), Some(tick + 100));
    // And the whole state at each sample.
    let (s, v) = srv
        .call(
            "POST",
            &format!("/v1/sessions/{slow}/advance"),
            Some(json!({ "steps": 10, "sample_every": 5, "sample_states": true })),
        )
        .await;
    assert_eq!(s, 200, "{v}");
    let states = v["states"].as_array().unwrap();
    assert_eq!(states.iter().map(|x| x["tick"].as_u64().unwrap()).collect::<Vec<_>>(), [tick + 105, tick + 110], "{v}");
    assert_eq!(states[1]["vehicles"], srv.get(&format!("/v1/sessions/{slow}/state")).await["vehicles"]);
    assert_eq!(states[0]["metrics"], v["samples"][0]["metrics"]);
    for (body, field) in [
        (json!({ "steps": 10, "sample_every": 0 }), "sample_every"),
        (json!({ "steps": 1_000_000, "sample_every": 1 }), "sample_every"),
        (json!({ "steps": 10, "sample_states": true }), "sample_states"),
        (json!({ "steps": 10, "sample_every": 1_000_001 }), "sample_every"),
    ] {
        let (s, v) = srv.call("POST", &format!("/v1/sessions/{slow}/advance"), Some(body)).await;
        assert!(s == 422 || s == 400, "{v}");
        assert_eq!(v["field"], field, "{v}");
    }
    // At most 100,000 vehicle states in one answer: twelve vehicles, 19,000 samples.
    let (s, v) = srv
        .call("POST", "/v1/sessions", Some(json!({ "preset": "paper-fig10-passage", "paused": true, "record": false })))
        .await;
    assert_eq!(s, 201, "{v}");
    let big = v["id"].as_u64().unwrap();
    let (s, v) = srv
        .call(
            "POST",
            &format!("/v1/sessions/{big}/advance"),
            Some(json!({ "steps": 19_000, "sample_every": 1, "sample_states": true })),
        )
        .await;
    assert!((s, v["field"].as_str()) == (422, Some("sample_every")), "{s} {v}");
    assert!(v["message"].as_str().unwrap().contains("vehicle states"), "{v}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_running_session_takes_a_new_rate_at_once() {
    // The wheel keeps a session by the deadline it last saw; a faster rate
    // moves the deadline earlier, and the session must not wait out the old one.
    let srv = TestServer::start(test_config()).await;
    let id = srv.create(json!({ "preset": "paper-fig6-diamond", "rate_hz": 1 })).await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    let (s, v) = srv.call("PATCH", &format!("/v1/sessions/{id}"), Some(json!({ "rate_hz": 50 }))).await;
    assert_eq!(s, 200, "{v}");
    let t0 = srv.get(&format!("/v1/sessions/{id}")).await["tick"].as_f64().unwrap();
    let t = std::time::Instant::now();
    tokio::time::sleep(Duration::from_millis(1000)).await;
    let el = t.elapsed().as_secs_f64();
    let v = srv.get(&format!("/v1/sessions/{id}")).await;
    let ticks = v["tick"].as_f64().unwrap() - t0;
    // At 1 Hz the old deadline was 0.8 s away; at 50 Hz a second holds 50 ticks,
    // each on time (a tick held until the old deadline would be that late).
    assert!((ticks - 50.0 * el).abs() <= 5.0, "{ticks} ticks in {el}s after the change to 50 Hz");
    let late = v["timing"]["lateness_max_ms"].as_f64().unwrap();
    assert!(late < 300.0, "a tick was {late} ms late after the change: {v}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failing_session_ends_alone() {
    let srv = TestServer::start(Config { fault_injection: true, ..test_config() }).await;
    let a = srv.create(diamond(50.0)).await;
    let b = srv.create(diamond(50.0)).await;
    let c = srv.create(diamond(50.0)).await;
    let mut watcher = srv.ws(&format!("/v1/sessions/{b}/ws")).await;
    watcher.next_of("description", 5 * SEC).await.unwrap();
    let (s, _) = srv.call("POST", &format!("/v1/sessions/{b}/fault"), None).await;
    assert_eq!(s, 202);
    let ev = watcher.next_of("event", 5 * SEC).await.unwrap();
    assert_eq!(ev["event"]["kind"], "session_failed", "{ev}");
    assert!(ev["event"]["message"].as_str().unwrap().contains("fault injected"));
    assert_eq!(watcher.close_code(5 * SEC).await, Some(1011));
    let info = srv.get(&format!("/v1/sessions/{b}")).await;
    assert_eq!(info["status"], "failed");
    assert!(info["error"].as_str().unwrap().contains("fault injected"));
    let (s, v) = srv.call("PUT", &format!("/v1/sessions/{b}/leader"), Some(json!({ "mode": "hold" }))).await;
    assert_eq!((s, v["code"].as_str()), (409, Some("session_not_running")), "{v}");
    // The others run on.
    let ta = srv.get(&format!("/v1/sessions/{a}")).await["tick"].as_u64().unwrap();
    let tc = srv.get(&format!("/v1/sessions/{c}")).await["tick"].as_u64().unwrap();
    for (id, t) in [(a, ta), (c, tc)] {
        let info = common::eventually("the other sessions tick on", 5 * SEC, || async {
            let info = srv.get(&format!("/v1/sessions/{id}")).await;
            (info["tick"].as_u64().unwrap() >= t + 15).then_some(info)
        })
        .await;
        assert_eq!(info["status"], "running");
    }
    let metrics = reqwest::get(srv.url("/metrics")).await.unwrap().text().await.unwrap();
    assert!(metrics.contains("formation_sessions_failed_total 1"), "{metrics}");
    assert!(metrics.contains("formation_sessions{status=\"failed\"} 1"), "{metrics}");
    // A failed session is deleted like any other.
    assert_eq!(srv.call("DELETE", &format!("/v1/sessions/{b}"), None).await.0, 204);
    // Without the setting, faults cannot be injected.
    let srv2 = TestServer::start(test_config()).await;
    let id = srv2.create(diamond(10.0)).await;
    let (s, v) = srv2.call("POST", &format!("/v1/sessions/{id}/fault"), None).await;
    assert_eq!((s, v["code"].as_str()), (403, Some("fault_injection_disabled")));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_that_never_reads_slows_nothing_and_is_closed() {
    let cfg = Config { ws_stall_timeout: Duration::from_secs(3), recorder: None, ..test_config() };
    let srv = TestServer::start(cfg).await;
    // A big session, so that each frame is large (about 400 kB with forces)
    // and the socket buffers fill within a second.
    let spec = json!({
        "rate_hz": 50,
        "vehicles": (0..2000).map(|i| json!({ "x": (i % 50) as f64 * 3.0, "y": (i / 50) as f64 * 3.0 })).collect::<Vec<_>>(),
        "formation": { "vehicles": (0..2000).map(|i| json!({ "leader_offset": { "x": -((i % 50) as f64) * 3.0, "y": -((i / 50) as f64) * 3.0 } })).collect::<Vec<_>>() },
    });
    let id = srv.create(spec).await;
    let small = srv.create(diamond(50.0)).await;
    // Connect and never read again.
    let stalled = srv.ws(&format!("/v1/sessions/{id}/ws?frame_rate_hz=50&forces=true")).await;
    let mut reader = srv.ws(&format!("/v1/sessions/{small}/ws?frame_rate_hz=50")).await;
    reader.next_of("description", 5 * SEC).await.unwrap();
    tokio::time::sleep(Duration::from_millis(1000)).await;
    let rss0 = rss_bytes();
    let t0 = srv.get(&format!("/v1/sessions/{id}")).await["tick"].as_u64().unwrap();
    let start = std::time::Instant::now();
    // Meanwhile a reading client of another session gets all its frames.
    let mut frames = 0;
    while start.elapsed() < Duration::from_millis(2000) {
        if reader.next_of("state", 5 * SEC).await.is_some() {
            frames += 1;
        }
    }
    let el = start.elapsed().as_secs_f64();
    let info = srv.get(&format!("/v1/sessions/{id}")).await;
    let ticks = info["tick"].as_u64().unwrap() - t0;
    let rss1 = rss_bytes();
    assert!((ticks as f64 - 50.0 * el).abs() <= 0.1 * 50.0 * el, "{ticks} ticks in {el} s: {info}");
    assert!(frames as f64 >= 0.9 * 50.0 * el, "{frames} frames in {el} s");
    let grown = rss1 as i64 - rss0 as i64;
    assert!(grown < 32 << 20, "memory grew by {} MB while a client did not read", grown >> 20);
    // After the stall timeout the server gives up on the client.
    common::eventually("the stalled client is closed", Duration::from_secs(10), || async {
        let m = reqwest::get(srv.url("/metrics")).await.unwrap().text().await.unwrap();
        m.contains("formation_ws_closed_stalled_total 1").then_some(())
    })
    .await;
    let m = reqwest::get(srv.url("/metrics")).await.unwrap().text().await.unwrap();
    let dropped: u64 =
        m.lines().find_map(|l| l.strip_prefix("formation_frames_dropped_total ")).unwrap().parse().unwrap();
    assert!(dropped > 0, "frames the stalled client was due are counted as dropped");
    assert_eq!(srv.get(&format!("/v1/sessions/{id}")).await["clients"], 0);
    drop(stalled);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_closes_clients_with_1001_and_ends_sessions() {
    let mut srv = TestServer::start(Config { demo: true, ..test_config() }).await;
    let sessions = srv.get("/v1/sessions").await;
    assert_eq!(sessions.as_array().unwrap().len(), 1, "the demo session runs");
    let demo = sessions[0]["id"].as_u64().unwrap();
    let other = srv.create(diamond(50.0)).await;
    let mut clients = Vec::new();
    for id in [demo, demo, other] {
        let mut ws = srv.ws(&format!("/v1/sessions/{id}/ws")).await;
        ws.next_of("description", 5 * SEC).await.unwrap();
        clients.push(ws);
    }
    let took = srv.stop().await;
    assert!(took < Duration::from_secs(10), "shutdown took {took:?}");
    for mut ws in clients {
        assert_eq!(ws.close_code(5 * SEC).await, Some(1001));
    }
    assert!(reqwest::get(srv.url("/healthz")).await.is_err(), "the listener is closed");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn limits_are_enforced_with_clear_errors() {
    let cfg = Config {
        limits: formation_server::Limits {
            max_sessions: 2,
            max_vehicles: 5,
            max_obstacles: 1,
            max_vertices: 4,
            max_body_bytes: 2000,
            max_ws_message_bytes: 500,
            commands_per_second: 5.0,
            max_clients_per_session: 1,
            ..Default::default()
        },
        ..test_config()
    };
    let srv = TestServer::start(cfg).await;
    let a = srv.create(diamond(10.0)).await;
    srv.create(diamond(10.0)).await;
    let (s, v) = srv.call("POST", "/v1/sessions", Some(diamond(10.0))).await;
    assert_eq!((s, v["code"].as_str()), (503, Some("too_many_sessions")), "{v}");
    srv.call("DELETE", "/v1/sessions/2", None).await;
    let (s, v) = srv.call("POST", "/v1/sessions", Some(json!({ "preset": "paper-fig8b-triangle" }))).await;
    assert_eq!((s, v["code"].as_str(), v["field"].as_str()), (422, Some("limit_exceeded"), Some("vehicles")), "{v}");
    let (s, v) = srv.call("POST", &format!("/v1/sessions/{a}/obstacles"), Some(json!({ "type": "polygon", "vertices": [{"x":0,"y":0},{"x":1,"y":0},{"x":1,"y":1},{"x":0,"y":1},{"x":-1,"y":0.5}] }))).await;
    assert_eq!(
        (s, v["code"].as_str(), v["field"].as_str()),
        (422, Some("limit_exceeded"), Some("obstacle.vertices")),
        "{v}"
    );
    // The rate limit refills at 5 per second, so pace these.
    tokio::time::sleep(SEC).await;
    let (s, _) = srv
        .call(
            "POST",
            &format!("/v1/sessions/{a}/obstacles"),
            Some(json!({ "type": "circle", "center": {"x":0,"y":40}, "radius": 1 })),
        )
        .await;
    assert_eq!(s, 201);
    let (s, v) = srv
        .call(
            "POST",
            &format!("/v1/sessions/{a}/obstacles"),
            Some(json!({ "type": "circle", "center": {"x":0,"y":50}, "radius": 1 })),
        )
        .await;
    assert_eq!((s, v["code"].as_str()), (422, Some("limit_exceeded")), "{v}");
    let big = json!({ "preset": "paper-fig6-diamond", "name": "x".repeat(3000) });
    let (s, v) = srv.call("POST", "/v1/sessions", Some(big)).await;
    assert_eq!((s, v["code"].as_str()), (413, Some("payload_too_large")), "{v}");
    tokio::time::sleep(2 * SEC).await;
    // HTTP commands: a burst of 10, then refusals.
    let mut limited = 0;
    for _ in 0..20 {
        let (s, v) = srv.call("PUT", &format!("/v1/sessions/{a}/leader"), Some(json!({ "mode": "hold" }))).await;
        if s == 429 {
            assert_eq!(v["code"], "rate_limited");
            limited += 1;
        }
    }
    assert!((8..=12).contains(&limited), "{limited} of 20 refused");
    // `advance` is not counted: a sweep advances many sessions at once.
    tokio::time::sleep(2 * SEC).await;
    let (s, v) = srv.call("PATCH", &format!("/v1/sessions/{a}"), Some(json!({ "paused": true }))).await;
    assert_eq!(s, 200, "{v}");
    for _ in 0..20 {
        let (s, v) = srv.call("POST", &format!("/v1/sessions/{a}/advance"), Some(json!({ "steps": 1 }))).await;
        assert_eq!(s, 200, "{v}");
    }
    srv.call("PATCH", &format!("/v1/sessions/{a}"), Some(json!({ "paused": false }))).await;
    // One client per session.
    let mut ws = srv.ws(&format!("/v1/sessions/{a}/ws")).await;
    ws.next_of("description", 5 * SEC).await.unwrap();
    let second = tokio_tungstenite::connect_async(srv.ws_url(&format!("/v1/sessions/{a}/ws"))).await;
    match second {
        Err(tokio_tungstenite::tungstenite::Error::Http(r)) => assert_eq!(r.status().as_u16(), 503),
        other => panic!("a second client was let in: {other:?}"),
    }
    // WebSocket commands are rate limited per client.
    for i in 0..30 {
        ws.send(json!({ "type": "set_leader", "request_id": i, "leader": { "mode": "hold" } })).await;
    }
    let mut refused = 0;
    for i in 0..30 {
        let r = ws.reply_to(&json!(i), 5 * SEC).await;
        if r["type"] == "error" {
            assert_eq!(r["code"], "rate_limited");
            refused += 1;
        }
    }
    assert!(refused >= 15, "{refused} of 30 refused");
    // A message over the size limit closes the socket with 1009.
    ws.send(json!({ "type": "update", "request_id": 1, "patch": { "name": "y".repeat(600) } })).await;
    assert_eq!(ws.close_code(5 * SEC).await, Some(1009));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn keepalive_pings_and_health() {
    let cfg = Config { ws_ping_interval: Duration::from_millis(200), ..test_config() };
    let srv = TestServer::start(cfg).await;
    let id = srv.create(diamond(10.0)).await;
    let mut ws = srv.ws(&format!("/v1/sessions/{id}/ws?frame_rate_hz=1")).await;
    let mut pings = 0;
    let start = std::time::Instant::now();
    while start.elapsed() < Duration::from_millis(1500) {
        use futures_util::StreamExt;
        if let Ok(Some(Ok(tokio_tungstenite::tungstenite::Message::Ping(_)))) =
            tokio::time::timeout(Duration::from_millis(500), ws.stream.next()).await
        {
            pings += 1;
        }
    }
    assert!(pings >= 4, "{pings} pings in 1.5 s at 200 ms");
    // The client library answers pings, so the connection lives on.
    assert_eq!(srv.get(&format!("/v1/sessions/{id}")).await["clients"], 1);
    let h = srv.get("/healthz").await;
    assert_eq!(h["status"], "ok");
    assert_eq!(h["sessions"], 1);
    let m = reqwest::get(srv.url("/metrics")).await.unwrap();
    assert!(m.headers()["content-type"].to_str().unwrap().starts_with("text/plain"));
    let text = m.text().await.unwrap();
    for name in [
        "formation_sessions{status=\"running\"} 1",
        "formation_ticks_total",
        "formation_late_ticks_total",
        "formation_step_seconds_bucket",
        "formation_tick_lateness_seconds_count",
        "formation_ws_clients 1",
        "formation_frames_sent_total",
        "formation_frames_dropped_total",
        "formation_commands_ws_total",
        "formation_http_errors_total",
    ] {
        assert!(text.contains(name), "/metrics lacks {name}");
    }
}

/// Presets come with full specs that can be sent back as they are.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn preset_specs_round_trip() {
    let srv = TestServer::start(test_config()).await;
    let list = srv.get("/v1/presets").await;
    assert_eq!(list.as_array().unwrap().len(), formation_core::presets::PRESETS.len());
    for p in list.as_array().unwrap() {
        let name = p["name"].as_str().unwrap();
        let detail = srv.get(&format!("/v1/presets/{name}?seed=2")).await;
        let spec = detail["spec"].clone();
        let mut paused = spec.clone();
        paused["paused"] = json!(true);
        let id = srv.create(paused).await;
        let state = srv.get(&format!("/v1/sessions/{id}/state")).await;
        let from_preset = srv.create(json!({ "preset": name, "seed": 2, "paused": true })).await;
        let state2 = srv.get(&format!("/v1/sessions/{from_preset}/state")).await;
        assert_eq!(state["vehicles"], state2["vehicles"], "{name}");
        // Stepping both gives the same states: the spec is complete.
        for s in [id, from_preset] {
            let (st, _) = srv.call("POST", &format!("/v1/sessions/{s}/advance"), Some(json!({ "steps": 50 }))).await;
            assert_eq!(st, 200);
        }
        let a = srv.get(&format!("/v1/sessions/{id}/state")).await;
        let b = srv.get(&format!("/v1/sessions/{from_preset}/state")).await;
        assert_eq!(a["vehicles"], b["vehicles"], "{name}");
        let desc: Value = srv.get(&format!("/v1/sessions/{id}")).await;
        assert_eq!(desc["status"], "paused");
        srv.call("DELETE", &format!("/v1/sessions/{id}"), None).await;
        srv.call("DELETE", &format!("/v1/sessions/{from_preset}"), None).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_keep_the_smallest_clearance_of_the_run() {
    // Fig. 9a without the rotation: the rear vehicle is caught on the block
    // (clearance 0.39 in the core's test) and the formation moves on.
    let srv = TestServer::start(test_config()).await;
    let id = srv.create(json!({ "preset": "paper-fig9-corner-no-rotation", "paused": true })).await;
    let mut smallest = f64::INFINITY;
    for _ in 0..40 {
        let (s, v) = srv.call("POST", &format!("/v1/sessions/{id}/advance"), Some(json!({ "steps": 200 }))).await;
        assert_eq!(s, 200, "{v}");
        let m = &v["metrics"];
        if let Some(c) = m["min_clearance"].as_f64() {
            smallest = smallest.min(c);
        }
        let run = m["min_clearance_run"].as_f64();
        // Sampled every 200 steps, the current values can only be at or above it.
        if let Some(run) = run {
            assert!(run <= smallest, "{m}");
        }
    }
    let info = srv.get(&format!("/v1/sessions/{id}")).await;
    let run = info["metrics"]["min_clearance_run"].as_f64().unwrap();
    assert!(run < 1.0, "{info}");
    assert!(info["metrics"]["min_clearance"].as_f64().is_none_or(|now| now > run), "{info}");
}

/// Reads a binary state frame as api/ws/state-frame-binary.md lays it out,
/// into the JSON frame's shape (missing values as null, the mode as its
/// code), independently of the server's encoder.
fn decode_binary_frame(b: &[u8]) -> Value {
    let u32_at = |o: usize| u32::from_le_bytes(b[o..o + 4].try_into().unwrap());
    let u64_at = |o: usize| u64::from_le_bytes(b[o..o + 8].try_into().unwrap());
    let f64_at = |o: usize| f64::from_le_bytes(b[o..o + 8].try_into().unwrap());
    let num = |o: usize| serde_json::Number::from_f64(f64_at(o)).map_or(Value::Null, Value::Number);
    assert_eq!(&b[0..4], b"FST1");
    let (header, n, vb, fb) = (u32_at(4) as usize, u32_at(8) as usize, u32_at(12) as usize, u32_at(16) as usize);
    let (links, lb) = (u32_at(208) as usize, u32_at(212) as usize);
    assert_eq!(b.len(), header + n * vb + n * fb + links * lb, "the frame is exactly its records");
    let statuses = ["ok", "non_finite", "runaway", "stopped", "drifting", "silent"];
    let vehicles: Vec<Value> = (0..n)
        .map(|i| {
            let o = header + i * vb;
            json!({ "x": num(o), "y": num(o + 8), "theta": num(o + 16), "speed": num(o + 24), "omega": num(o + 32),
                    "handle": { "x": num(o + 40), "y": num(o + 48) }, "error": num(o + 56), "clearance": num(o + 64),
                    "status": statuses[u32_at(o + 72) as usize] })
        })
        .collect();
    let v2 = |o: usize| json!({ "x": num(o), "y": num(o + 8) });
    let forces: Vec<Value> = (0..if fb > 0 { n } else { 0 })
        .map(|i| {
            let o = header + n * vb + i * fb;
            json!({ "leader": v2(o), "neighbours": v2(o + 16), "obstacles": v2(o + 32), "obstacles_rotated": v2(o + 48),
                    "damping": v2(o + 64), "control": v2(o + 80), "force": num(o + 96), "torque": num(o + 104),
                    "obstacles_sensed": u32_at(o + 112), "vehicles": v2(o + 120) })
        })
        .collect();
    let waypoint = u32_at(100);
    let mut frame = json!({
        "session": u64_at(24), "tick": u64_at(32), "sim_time": num(40), "command_seq": u64_at(48), "paused": u32_at(20) & 1 == 1,
        "leader": { "position": v2(56), "velocity": v2(72), "heading": num(88), "mode": u32_at(96),
                    "waypoint": if waypoint == u32::MAX { Value::Null } else { json!(waypoint) }, "arrived": u32_at(20) & 2 == 2 },
        "metrics": { "formation_error_max": num(104), "formation_error_rms": num(112), "min_clearance": num(120), "min_clearance_run": num(128),
                     "contacts": u64_at(136), "vehicle_obstacle_contacts": u64_at(144), "vehicle_vehicle_contacts": u64_at(152),
                     "active_contacts": u64_at(160), "faulted": u64_at(168), "failing": u64_at(176), "failures": u64_at(184),
                     "link_delivery_ratio": num(192), "link_mean_age": num(200) },
        "vehicles": vehicles,
        "forces": if fb > 0 { Value::Array(forces) } else { Value::Null },
    });
    if links > 0 {
        let at = header + n * vb + n * fb;
        frame["links"] = (0..links)
            .map(|k| {
                let o = at + k * lb;
                let from = u32_at(o + 4);
                let state = ["up", "lost", "down"][u32_at(o + 12) as usize];
                json!({ "to": u32_at(o), "from": if from == u32::MAX { Value::Null } else { json!(from) },
                        "age": u32_at(o + 8), "state": state })
            })
            .collect();
    }
    frame
}

/// A client that asks for binary frames gets each state as one
/// binary message carrying the JSON frame's numbers bit for bit; everything
/// else stays JSON, and an unknown encoding is refused at the handshake.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn binary_frames_carry_the_json_frames_numbers() {
    use futures_util::StreamExt;
    use tokio_tungstenite::tungstenite::Message;
    let srv = TestServer::start(Config { recorder: None, ..test_config() }).await;
    let mut spec = diamond(20.0);
    spec["obstacles"] = json!([{ "type": "circle", "center": { "x": 0, "y": 12 }, "radius": 2 }]);
    spec["leader"] = json!({ "mode": { "mode": "path", "waypoints": [{ "x": 0, "y": 20 }, { "x": 20, "y": 20 }], "speed": 0.5, "looping": true } });
    // Links modelled, so that frames carry them.
    spec["params"] =
        json!({ "comm": { "loss": { "model": "bernoulli", "p": 0.3 }, "delay_steps": { "min": 0, "max": 3 } } });
    let id = srv.create(spec).await;
    let mut text = srv.ws(&format!("/v1/sessions/{id}/ws?forces=true&frame_rate_hz=20")).await;
    let mut bin = srv.ws(&format!("/v1/sessions/{id}/ws?forces=true&frame_rate_hz=20&encoding=binary")).await;
    assert_eq!(text.next_of("description", 5 * SEC).await.unwrap()["encoding"], "json");
    assert_eq!(bin.next_of("description", 5 * SEC).await.unwrap()["encoding"], "binary");
    // Commands and their acks stay JSON on a binary connection.
    bin.send(json!({ "type": "move_obstacle", "request_id": "m", "id": 1, "by": { "x": 0.5, "y": 0 } })).await;
    let mut json_frames = std::collections::HashMap::new();
    while json_frames.len() < 30 {
        let f = text.next_of("state", 5 * SEC).await.expect("a JSON state");
        json_frames.insert(f["tick"].as_u64().unwrap(), f);
    }
    let (mut binary, mut acked, mut compared) = (0, false, 0);
    let deadline = tokio::time::Instant::now() + 10 * SEC;
    while compared < 5 && tokio::time::Instant::now() < deadline {
        match tokio::time::timeout_at(deadline, bin.stream.next()).await {
            Ok(Some(Ok(Message::Binary(b)))) => {
                binary += 1;
                let got = decode_binary_frame(&b);
                let Some(want) = json_frames.get(&got["tick"].as_u64().unwrap()) else { continue };
                let mut want = want.clone();
                let modes = ["hold", "go_to", "path", "velocity", "twist"];
                assert_eq!(
                    got["leader"]["mode"],
                    modes.iter().position(|m| *m == want["leader"]["mode"]["mode"]).unwrap()
                );
                want["leader"]["mode"] = got["leader"]["mode"].clone();
                want.as_object_mut().unwrap().remove("type");
                assert!(got["links"].as_array().is_some_and(|l| !l.is_empty()), "no links in {got}");
                assert_eq!(got, want, "binary and JSON frames of tick {}", got["tick"]);
                compared += 1;
            }
            Ok(Some(Ok(Message::Text(t)))) => {
                let m: Value = serde_json::from_str(&t).unwrap();
                assert_ne!(m["type"], "state", "a binary client got a JSON state");
                acked |= m["type"] == "ack" && m["request_id"] == "m";
            }
            Ok(Some(Ok(_))) => {}
            other => panic!("binary stream ended: {other:?}"),
        }
    }
    assert!(acked, "the command on the binary connection was acked in JSON");
    assert!(compared >= 5, "{compared} binary frames matched a JSON frame of the same tick ({binary} binary frames)");
    let r = tokio_tungstenite::connect_async(srv.ws_url(&format!("/v1/sessions/{id}/ws?encoding=msgpack"))).await;
    match r {
        Err(tokio_tungstenite::tungstenite::Error::Http(resp)) => {
            assert_eq!(resp.status().as_u16(), 400);
            let body = String::from_utf8(resp.body().clone().unwrap_or_default()).unwrap();
            assert!(body.contains("encoding"), "{body}");
        }
        other => panic!("accepted an unknown encoding: {other:?}"),
    }
}

/// The vehicles' push is a parameter wherever a gain is (the
/// spec, PATCH, the WebSocket's update), checked and refused whole like
/// one, and it does what it says: through the server, the crossing preset
/// has no contact with it and has some without.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_vehicles_push_is_a_parameter_everywhere_and_keeps_bodies_apart() {
    let srv = TestServer::start(test_config()).await;
    let on = srv.create(json!({ "preset": "apart-crossing", "paused": true, "unthrottled": true })).await;
    let off = srv
        .create(json!({ "preset": "apart-crossing", "paused": true, "unthrottled": true, "params": { "gains": { "vehicle_repulsion": false } } }))
        .await;
    // The gains, as a session's description on its WebSocket gives them.
    let gains = |id: u64| {
        let srv = &srv;
        async move {
            let mut ws = srv.ws(&format!("/v1/sessions/{id}/ws")).await;
            loop {
                let m = ws.next_json(Duration::from_secs(5)).await.expect("a description");
                if m["type"] == "description" {
                    return m["gains"].clone();
                }
            }
        }
    };
    let g = gains(on).await;
    assert_eq!((g["vehicle_repulsion"].as_bool(), g["vehicle_rotation"].as_bool()), (Some(true), Some(false)), "{g}");
    assert_eq!(gains(off).await["vehicle_repulsion"], false);

    // Both run the same 120 s; only the one without the push has contacts.
    let mut contacts = Vec::new();
    for id in [on, off] {
        let (s, v) = srv.call("POST", &format!("/v1/sessions/{id}/advance"), Some(json!({ "until": 120.0 }))).await;
        assert_eq!(s, 200, "{v}");
        contacts.push(v["metrics"]["contacts"].as_u64().unwrap());
    }
    assert_eq!(contacts[0], 0, "with the push");
    assert!(contacts[1] > 0, "without the push: {contacts:?}");

    // PATCH: set, then refused whole with the field named.
    let (s, v) = srv
        .call(
            "PATCH",
            &format!("/v1/sessions/{on}"),
            Some(json!({ "gains": { "k_vv": 2.5, "vehicle_range": 1.25, "vehicle_rotation": true } })),
        )
        .await;
    assert_eq!(s, 200, "{v}");
    let g = gains(on).await;
    assert_eq!(
        (g["k_vv"].as_f64(), g["vehicle_range"].as_f64(), g["vehicle_rotation"].as_bool()),
        (Some(2.5), Some(1.25), Some(true)),
        "{g}"
    );
    for (patch, field) in [
        (json!({ "gains": { "k_vv": 9, "vehicle_range": 0 } }), "gains.vehicle_range"),
        (json!({ "gains": { "vehicle_range": 2, "k_vv": -1 } }), "gains.k_vv"),
        (json!({ "gains": { "k_vv": f64::MAX } }), "gains.k_vv"),
        (json!({ "gains": { "vehicle_range": 50.5 } }), "gains.vehicle_range"),
    ] {
        let (s, v) = srv.call("PATCH", &format!("/v1/sessions/{on}"), Some(patch.clone())).await;
        assert_eq!((s, v["field"].as_str()), (422, Some(field)), "{patch}: {v}");
    }
    let (s, v) = srv
        .call("PATCH", &format!("/v1/sessions/{on}"), Some(json!({ "gains": { "vehicle_repulsion": "yes" } })))
        .await;
    assert_eq!(s, 400, "{v}");
    assert!(v["field"].as_str().unwrap_or_default().contains("vehicle_repulsion"), "{v}");
    assert_eq!(gains(on).await, g, "nothing half-applied");

    // The WebSocket's update: acknowledged and applied, or an error naming the field.
    let mut ws = srv.ws(&format!("/v1/sessions/{on}/ws")).await;
    ws.send(json!({ "type": "update", "request_id": 1, "patch": { "gains": { "vehicle_repulsion": false, "vehicle_range": 2 } } })).await;
    ws.send(json!({ "type": "update", "request_id": 2, "patch": { "gains": { "vehicle_range": -3 } } })).await;
    let (mut acked, mut refused) = (None, None);
    let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
    while (acked.is_none() || refused.is_none()) && tokio::time::Instant::now() < deadline {
        let Some(m) = ws.next_json(Duration::from_secs(5)).await else { break };
        match (m["type"].as_str(), m["request_id"].as_i64()) {
            (Some("ack"), Some(1)) => acked = Some(m),
            (Some("error"), Some(2)) => refused = Some(m),
            _ => {}
        }
    }
    assert!(acked.is_some(), "no ack of the update");
    let refused = refused.expect("no error for the bad range");
    assert_eq!(refused["field"], "gains.vehicle_range", "{refused}");
    let g = gains(on).await;
    assert_eq!((g["vehicle_repulsion"].as_bool(), g["vehicle_range"].as_f64()), (Some(false), Some(2.0)), "{g}");
}

/// A state is encoded once per encoding, however many viewers send it:
/// fifty JSON viewers and ten binary ones of one session share the bytes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_state_is_encoded_once_for_fifty_viewers() {
    use futures_util::StreamExt;
    use tokio_tungstenite::tungstenite::Message;
    let srv = TestServer::start(Config { recorder: None, ..test_config() }).await;
    let id = srv.create(diamond(50.0)).await;
    let metric = |text: &str, name: &str| -> u64 {
        text.lines().find_map(|l| l.strip_prefix(&format!("{name} "))).unwrap().parse().unwrap()
    };
    let before = reqwest::get(srv.url("/metrics")).await.unwrap().text().await.unwrap();
    let mut viewers = Vec::new();
    for k in 0..60 {
        let encoding = if k < 50 { "json" } else { "binary" };
        let mut ws = srv.ws(&format!("/v1/sessions/{id}/ws?frame_rate_hz=25&encoding={encoding}")).await;
        ws.next_of("description", 5 * SEC).await.unwrap();
        viewers.push(tokio::spawn(async move {
            // The ticks of the JSON states it got, and how many binary ones.
            let (mut ticks, mut binary) = (Vec::new(), 0u64);
            let until = tokio::time::Instant::now() + 2 * SEC;
            while let Ok(Some(Ok(m))) = tokio::time::timeout_at(until, ws.stream.next()).await {
                match m {
                    Message::Text(t) => {
                        let v: Value = serde_json::from_str(&t).unwrap();
                        if v["type"] == "state" {
                            ticks.push(v["tick"].as_u64().unwrap());
                        }
                    }
                    Message::Binary(_) => binary += 1,
                    _ => {}
                }
            }
            (ticks, binary)
        }));
    }
    let mut json_frames = 0;
    let mut binary_frames = 0;
    let mut distinct = std::collections::BTreeSet::new();
    for v in viewers {
        let (ticks, binary) = v.await.unwrap();
        json_frames += ticks.len() as u64;
        distinct.extend(ticks);
        binary_frames += binary;
    }
    let after = reqwest::get(srv.url("/metrics")).await.unwrap().text().await.unwrap();
    let encoded = |name: &str| metric(&after, name) - metric(&before, name);
    let (json, binary) =
        (encoded("formation_frames_encoded_json_total"), encoded("formation_frames_encoded_binary_total"));
    assert!(json_frames >= 50 * 20, "each JSON viewer gets its 25 a second: {json_frames} in all");
    assert!(binary_frames >= 10 * 20, "each binary viewer too: {binary_frames}");
    // One encoding for each state some viewer took (a writer still sending
    // when the window closed may have encoded one more).
    assert!(
        json >= distinct.len() as u64 && json <= distinct.len() as u64 + 5,
        "{json} JSON encodings for {} states",
        distinct.len()
    );
    assert!(
        binary * 8 <= binary_frames && binary > 0,
        "{binary} binary encodings for {binary_frames} frames to 10 viewers"
    );
}

/// Nobody watching, nothing is captured for the hub; a reader asking for
/// the session gets the latest tick's metrics all the same (the session
/// captures one for it), and a viewer gets its rate.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn nobody_watching_costs_no_captures_and_readers_still_see_the_latest_tick() {
    let srv = TestServer::start(Config { recorder: None, ..test_config() }).await;
    let id = srv.create(diamond(50.0)).await;
    let published = || async {
        let text = reqwest::get(srv.url("/metrics")).await.unwrap().text().await.unwrap();
        text.lines().find_map(|l| l.strip_prefix("formation_hub_states_total ")).unwrap().parse::<u64>().unwrap()
    };
    tokio::time::sleep(SEC / 2).await;
    let before = published().await;
    tokio::time::sleep(2 * SEC).await;
    assert_eq!(published().await, before, "100 ticks and no viewer: no state captured");

    // A reader: the state of the tick the session is at, captured for it.
    for _ in 0..3 {
        let s = srv.get(&format!("/v1/sessions/{id}")).await;
        let state = srv.get(&format!("/v1/sessions/{id}/state")).await;
        let (info_tick, tick) = (s["tick"].as_u64().unwrap(), state["tick"].as_u64().unwrap());
        assert!(tick >= info_tick && tick - info_tick <= 10, "the info's clock {info_tick}, the state's {tick}");
        let error = s["metrics"]["formation_error_max"].as_f64().unwrap();
        let now = state["metrics"]["formation_error_max"].as_f64().unwrap();
        assert!((error - now).abs() < 0.05, "the info's metrics are the latest: {error} against {now}");
        tokio::time::sleep(SEC / 5).await;
    }
    let asked = published().await - before;
    assert!((1..=6).contains(&asked), "{asked} states captured for three readers");

    // A viewer at 25 Hz: its frames, and about as many captures.
    let mut ws = srv.ws(&format!("/v1/sessions/{id}/ws?frame_rate_hz=25")).await;
    ws.next_of("description", 5 * SEC).await.unwrap();
    let start = published().await;
    let mut frames = 0;
    let until = tokio::time::Instant::now() + 2 * SEC;
    while tokio::time::Instant::now() < until {
        if ws.next_of("state", SEC).await.is_some() {
            frames += 1;
        }
    }
    let captured = published().await - start;
    assert!(frames >= 40, "{frames} frames in 2 s at 25 Hz");
    assert!((40..=60).contains(&captured), "{captured} captures for {frames} frames");
}

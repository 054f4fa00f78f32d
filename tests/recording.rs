//! Sessions recorded to MCAP and read back by readers no one here wrote:
//! the PyPI `mcap` package (run with `python3`) and npm `@mcap/core`, each
//! channel held to the rules of Foxglove's schema reader.

// The serialising lock is held across awaits on purpose: it is what makes
// these tests take turns.
#![allow(clippy::await_holding_lock)]

mod common;

use std::time::Duration;

use common::recordings::*;
use common::{temp_dir, TestServer};
use formation_server::sinks::recorder::{RecorderConfig, RecordingCompression};
use formation_server::Config;
use serde_json::{json, Value};

#[test]
fn the_rules_of_the_players_schema_reader_refuse_what_it_refuses() {
    // The checker itself: what Foxglove Studio 1.48 reported on our earlier
    // files is refused, and a schema of the allowed forms passes.
    let refused = [
        serde_json::json!({"type": "object", "properties": {"min_clearance": {"type": ["number", "null"]}}}),
        serde_json::json!({"type": "object", "properties": {"pose": {"$ref": "#/$defs/Pose"}}}),
        serde_json::json!({"type": "object", "properties": {"event": true}}),
        serde_json::json!({"type": "object", "properties": {"deletions": {"type": "array", "items": {"$ref": "#/$defs/D"}}}}),
    ];
    for s in refused {
        let mut problems = Vec::new();
        player_schema_problems(&s, "t", &mut problems);
        assert!(!problems.is_empty(), "{s}");
    }
    let fine = serde_json::json!({"type": "object", "properties": {
        "a": {"type": "number"}, "b": {"type": "array", "items": {"type": "object", "properties": {"c": {"type": "string"}}}},
        "level": {"oneOf": [{"const": 1, "title": "ONE"}]}, "data": {"type": "string", "contentEncoding": "base64"},
    }});
    let mut problems = Vec::new();
    player_schema_problems(&fine, "t", &mut problems);
    assert!(problems.is_empty(), "{problems:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_is_recorded_and_read_back() {
    let _serial = serial();
    let dir = temp_dir("recorded");
    let cfg = Config {
        demo: false,
        recorder: Some(RecorderConfig { dir: dir.clone(), rate_hz: 10.0, ..writers_that_keep_up() }),
        ..Config::default()
    };
    let mut srv = TestServer::start(cfg).await;
    let id = srv.create(json!({ "preset": "paper-fig10-passage", "rate_hz": 10, "real_time_factor": 20 })).await;
    let quiet = srv.create(json!({ "preset": "paper-fig6-diamond", "record": false })).await;
    let mut ws = srv.ws(&format!("/v1/sessions/{id}/ws")).await;
    ws.next_of("description", Duration::from_secs(5)).await.unwrap();
    ws.send(json!({ "type": "add_obstacle", "request_id": 1, "obstacle": { "type": "circle", "center": { "x": 0, "y": 80 }, "radius": 3 } })).await;
    let ack = ws.reply_to(&json!(1), Duration::from_secs(5)).await;
    assert_eq!(ack["type"], "ack");
    let added = ack["result"]["id"].as_u64().unwrap();
    let (s, _) = srv
        .call(
            "PUT",
            &format!("/v1/sessions/{id}/leader"),
            Some(json!({ "mode": "go_to", "target": { "x": 10, "y": 10 } })),
        )
        .await;
    assert_eq!(s, 200);
    tokio::time::sleep(Duration::from_millis(700)).await;
    let (s, _) = srv.call("DELETE", &format!("/v1/sessions/{id}/obstacles/{added}"), None).await;
    assert_eq!(s, 200);
    tokio::time::sleep(Duration::from_millis(800)).await;
    let info = srv.get(&format!("/v1/sessions/{id}")).await;
    assert_eq!(info["recording"]["state"], "recording", "{info}");
    assert!(srv.get(&format!("/v1/sessions/{quiet}")).await["recording"].is_null());
    let ticks = info["tick"].as_u64().unwrap();
    let dropped = info["recording"]["dropped_states"].as_u64().unwrap();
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
        ("/tf", "foxglove.FrameTransforms"),
    ] {
        let t = &topics[topic];
        assert_eq!(t["schema"], schema, "{topic}: {t}");
        assert_eq!(t["schema_encoding"], "jsonschema", "{topic}");
        assert_eq!(t["message_encoding"], "json", "{topic}");
    }
    assert_eq!(py["in_order"], true);
    assert_eq!(py["bad_json"], 0);
    // Every channel's schema is one that players read.
    let schemas = py["schemas"].as_object().unwrap();
    assert_eq!(schemas.len(), 7, "{:?}", schemas.keys());
    for (topic, schema) in schemas {
        let mut problems = Vec::new();
        player_schema_problems(schema, topic, &mut problems);
        assert!(problems.is_empty(), "{topic}: {problems:?}");
    }
    // One state per tick (10 Hz session, 10 Hz recording), but for those
    // the writer dropped while it was behind (counted).
    let states = topics["/vehicles"]["count"].as_u64().unwrap();
    assert!(
        states + dropped >= ticks && states <= ticks + 400,
        "{states} states (+{dropped} dropped) for {ticks} ticks at the last look"
    );
    for t in ["/scene", "/leader", "/metrics", "/tf"] {
        assert_eq!(topics[t]["count"].as_u64().unwrap(), states, "{t}");
    }
    // The status counted the states that had reached the file by then.
    let reported = info["recording"]["states"].as_u64().unwrap();
    assert!(reported > 0 && reported <= states, "{reported} reported, {states} in the file");
    let total: u64 = topics.as_object().unwrap().values().map(|t| t["count"].as_u64().unwrap()).sum();
    assert_eq!(py["message_count"].as_u64().unwrap(), total, "the summary's statistics match the messages");
    // Every chunk holds messages and their indexes (players refuse chunks
    // without), so the first chunk starts where the data does, not in 1970.
    let chunks = serde_json::json!([
        py["chunks"],
        py["chunks_without_message_indexes"],
        py["first_chunk_start_ns"],
        py["start_ns"]
    ]);
    assert!(py["chunks"].as_u64().unwrap() > 1, "chunks, without indexes, first start, start: {chunks}");
    assert_eq!(py["compression"], json!(["zstd"]), "the default compression");
    assert_eq!(py["chunks_without_message_indexes"], 0, "chunks, without indexes, first start, start: {chunks}");
    assert_eq!(py["first_chunk_start_ns"], py["start_ns"], "chunks, without indexes, first start, start: {chunks}");
    assert!(py["start_ns"].as_u64().unwrap() > 1_000_000_000_000_000_000, "the data starts after 2001: {chunks}");
    // The same from @mcap/core, with every foxglove.* message valid under
    // Foxglove's own schemas and every other one under its embedded schema.
    let js = node_summary(file);
    assert_eq!(js["topics"], py["topics"]);
    assert_eq!(js["in_order"], true);
    assert_eq!(js["invalid"], 0, "{}", js["first_invalid"]);
    assert_eq!(js["message_count"].as_u64().unwrap(), total);
    assert!(js["chunks"].as_u64().unwrap() >= 1);
    assert_eq!(js["compression"], py["compression"]);
    assert_eq!(js["metadata_indexes"], 1);
    assert_eq!(
        js["official_schemas_embedded"],
        serde_json::json!({"/scene": true, "/leader": true, "/events/log": true, "/tf": true}),
        "Foxglove's types carry Foxglove's official schemas, as published"
    );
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
    let mut last_scene = None;
    let mut last_tf: Option<(u64, Vec<Value>)> = None;
    let mut scenes_checked = 0;
    let (mut deleted, mut drawn_added) = (false, false);
    let (mut last_full, mut fulls) = (None, 0);
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let v: Value = serde_json::from_slice(&m.data).unwrap();
        if m.channel.topic == "/events" {
            let kind = v["kind"].as_str().unwrap().to_string();
            let detail: Value = serde_json::from_str(v["detail"].as_str().unwrap()).unwrap();
            assert_eq!(detail["kind"], kind.as_str(), "the detail is the event, as on the WebSocket");
            events.push(kind);
        }
        if m.channel.topic == "/tf" {
            // A frame for the leader and for each vehicle, in the world.
            let frames: Vec<&str> =
                v["transforms"].as_array().unwrap().iter().map(|t| t["child_frame_id"].as_str().unwrap()).collect();
            assert_eq!(frames.len(), 13, "{frames:?}");
            assert_eq!((frames[0], frames[12]), ("leader", "vehicle-11"));
            assert!(v["transforms"].as_array().unwrap().iter().all(|t| t["parent_frame_id"] == "world"));
            last_tf = Some((m.log_time, v["transforms"].as_array().unwrap()[1..].to_vec()));
        }
        if m.channel.topic == "/scene" {
            // The removed obstacle is deleted from the scene once, and not
            // drawn after that; before, it is drawn.
            let entity = format!("obstacle-{added}");
            let drawn_now = v["entities"].as_array().unwrap().iter().any(|e| e["id"] == entity.as_str());
            if v["deletions"].as_array().unwrap().iter().any(|d| d["id"] == entity.as_str() && d["type"] == 0) {
                assert!(!deleted, "deleted twice");
                deleted = true;
            }
            assert!(!(deleted && drawn_now), "drawn after its deletion");
            drawn_added |= drawn_now;
            // The whole scene (obstacles and path) at least every 5 s of
            // sim time (log times are sim time from the start).
            let full = v["entities"].as_array().unwrap().iter().any(|e| e["id"] == "obstacle-1")
                && v["entities"].as_array().unwrap().iter().any(|e| e["id"] == "leader-path");
            if full {
                last_full = Some(m.log_time);
            }
            let since = m.log_time - last_full.expect("the first scene is whole");
            assert!(since <= 5_000_000_000, "{since} ns of sim time since the whole scene was written");
            fulls += full as u32;
            // One entity per vehicle, `vehicle-N`, each with its body,
            // locked to its own frame; all of them in a whole scene.
            let vehicles: Vec<&Value> = v["entities"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|e| e["id"].as_str().unwrap().starts_with("vehicle-"))
                .collect();
            for e in &vehicles {
                assert_eq!((&e["frame_id"], &e["frame_locked"]), (&e["id"], &Value::Bool(true)), "{e}");
                assert_eq!(e["cylinders"].as_array().unwrap().len(), 1);
            }
            if full {
                assert_eq!(vehicles.len(), 12);
            }
            last_scene = Some(m.log_time);
        }
        if m.channel.topic == "/vehicles" {
            // Each state has its scene, and its /tf puts each vehicle's
            // frame (and so its drawing) where /vehicles has it.
            assert_eq!(last_scene.take(), Some(m.log_time), "a scene with each state");
            let (at, frames) = last_tf.take().expect("a /tf with each state");
            assert_eq!(at, m.log_time);
            let states = v["vehicles"].as_array().unwrap();
            assert_eq!(frames.len(), states.len());
            for (frame, state) in frames.iter().zip(states) {
                for axis in ["x", "y"] {
                    let want = state[axis].as_f64().unwrap();
                    let got = frame["translation"][axis].as_f64().unwrap();
                    // Drawn to a millimetre; between its exact states
                    // /vehicles has the state to a tenth of that.
                    assert!((got - want).abs() <= 0.5e-3 + 0.5e-4, "{axis}: drawn at {got}, is at {want}");
                }
            }
            scenes_checked += 1;
            // log_time is the start plus the sim time.
            let sim_ns = (v["sim_time"].as_f64().unwrap() * 1e9) as u64;
            let start = *start_ns.get_or_insert(m.log_time - sim_ns);
            assert!((m.log_time as i64 - (start + sim_ns) as i64).abs() <= 1, "log_time drifts from sim time");
            log_times.push(m.log_time);
        }
    }
    assert_eq!(scenes_checked, states);
    assert!(drawn_added && deleted, "the added obstacle was drawn ({drawn_added}) and then deleted ({deleted})");
    assert!(fulls >= 5, "{fulls} whole scenes in {states} states");
    assert!(events.iter().any(|e| e == "obstacle_added"), "{events:?}");
    assert!(events.iter().any(|e| e == "obstacle_removed"), "{events:?}");
    assert!(events.iter().any(|e| e == "leader_mode"), "{events:?}");
    assert_eq!(events.last().map(String::as_str), Some("session_ended"), "{events:?}");
    assert!(log_times.windows(2).all(|w| w[0] < w[1]));
    let meta_start: u64 = py["metadata"]["session"]["start_ns"].as_str().unwrap().parse().unwrap();
    assert_eq!(Some(meta_start), start_ns);
}

/// Recordings compressed with lz4 (about half the writers' CPU)
/// or not at all read back whole in both independent readers.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lz4_and_uncompressed_recordings_read_back_in_both_readers() {
    let _serial = serial();
    for (compression, name) in [(RecordingCompression::Lz4, "lz4"), (RecordingCompression::None, "")] {
        let dir = temp_dir(&format!("compressed-{name}"));
        let cfg = Config {
            demo: false,
            recorder: Some(RecorderConfig { dir: dir.clone(), rate_hz: 10.0, compression, ..writers_that_keep_up() }),
            ..Config::default()
        };
        let mut srv = TestServer::start(cfg).await;
        let id = srv.create(json!({ "preset": "paper-fig10-passage", "rate_hz": 10, "real_time_factor": 20 })).await;
        tokio::time::sleep(Duration::from_millis(1200)).await;
        let ticks = srv.get(&format!("/v1/sessions/{id}")).await["tick"].as_u64().unwrap();
        srv.stop().await;
        let files = recordings(&dir);
        assert_eq!(files.len(), 1, "{files:?}");
        let py = python_summary(&files[0]);
        let js = node_summary(&files[0]);
        // mcap writes an uncompressed chunk's compression as "".
        assert_eq!(py["compression"], json!([name]), "{compression:?}");
        assert_eq!(js["compression"], py["compression"]);
        assert_eq!(js["topics"], py["topics"]);
        assert_eq!((py["in_order"].clone(), js["in_order"].clone()), (json!(true), json!(true)));
        assert_eq!(py["bad_json"], 0);
        assert_eq!(js["invalid"], 0, "{}", js["first_invalid"]);
        assert_eq!(js["message_count"], py["message_count"]);
        let states = py["topics"]["/vehicles"]["count"].as_u64().unwrap();
        assert!(states >= ticks / 2 && states <= ticks + 50, "{states} states for {ticks} ticks ({compression:?})");
        assert_eq!(py["last_vehicles"]["vehicles"].as_array().unwrap().len(), 12);
        let _ = std::fs::remove_dir_all(&dir);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn modelled_links_are_drawn_by_their_states_and_read_back_valid() {
    let _serial = serial();
    let dir = temp_dir("modelled-links");
    let cfg = Config {
        demo: false,
        recorder: Some(RecorderConfig { dir: dir.clone(), rate_hz: 10.0, ..writers_that_keep_up() }),
        ..Config::default()
    };
    let mut srv = TestServer::start(cfg).await;
    let comm = json!({ "loss": { "model": "bernoulli", "p": 0.3 }, "delay_steps": 2 });
    let spec =
        json!({ "preset": "paper-fig8b-triangle", "rate_hz": 10, "real_time_factor": 20, "params": { "comm": comm } });
    srv.create(spec).await;
    tokio::time::sleep(Duration::from_millis(1500)).await;
    srv.stop().await;
    let files = recordings(&dir);
    assert_eq!(files.len(), 1, "{files:?}");
    let py = python_summary(&files[0]);
    let js = node_summary(&files[0]);
    // Every message valid against Foxglove's own schemas, read by both readers.
    assert_eq!(js["invalid"], 0, "{}", js["first_invalid"]);
    assert_eq!(py["bad_json"], 0);
    // Every scene draws the links as two lines, and at 30 % loss some are dashed.
    let lines = &py["link_lines"];
    assert!(lines["2"].as_u64().unwrap() > 10 && lines.get("1").is_none(), "{lines}");
    assert!(py["dashed_points"].as_u64().unwrap() >= 2, "{}", py["dashed_points"]);
    let _ = std::fs::remove_dir_all(&dir);
}

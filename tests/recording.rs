//! Sessions recorded to MCAP, read back by readers no one here wrote: the
//! PyPI `mcap` package (run with `python3`) and, for the details, the `mcap`
//! crate's reader.

// The serialising lock is held across awaits on purpose: it is what makes
// these tests take turns.
#![allow(clippy::await_holding_lock)]

mod common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use common::{temp_dir, TestServer};
use formation_server::sinks::recorder::{RecorderConfig, RecordingCompression};
use formation_server::Config;
use serde_json::{json, Value};

/// The tests here each run a busy server; one at a time, so that their
/// writers do not starve one another on a two-core machine.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// The recorder's defaults, but with writers that keep a share of a busy
/// machine (`low`, not `idle`): these tests count what was recorded, and the
/// machine that runs them may be busy with other things.
fn writers_that_keep_up() -> RecorderConfig {
    RecorderConfig { priority: formation_server::sinks::recorder::WriterPriority::Low, ..Default::default() }
}

/// The files in a recordings folder, but the server's `.lock`.
fn recordings(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> =
        std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).filter(|p| !p.ends_with(".lock")).collect();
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

/// The rules by which Foxglove's JSON-schema reader (`parseJsonSchema` in
/// the `mcap-support` package of Foxglove Studio and Lichtblick) takes a
/// schema, as its source states them: every object has `"type": "object"`
/// and `properties`; every field has one type, `boolean`, `string` (plain
/// or base64), `number`, `integer`, `object` or `array` (of booleans,
/// plain strings, numbers, integers or objects), or is an enumeration
/// (`oneOf` of numeric `const`s). `$ref`, type lists, `null` and untyped
/// fields are refused, and with them the whole channel.
fn player_schema_problems(schema: &Value, path: &str, out: &mut Vec<String>) {
    if schema["type"] != "object" {
        return out.push(format!("{path}: expected \"type\": \"object\", got {}", schema["type"]));
    }
    let Some(props) = schema["properties"].as_object() else {
        return out.push(format!("{path}: an object without properties"));
    };
    for (name, field) in props {
        let at = format!("{path}.{name}");
        if let Some(alts) = field["oneOf"].as_array() {
            if !alts.iter().all(|a| a["const"].is_number()) {
                out.push(format!("{at}: oneOf alternatives must have number values"));
            }
            continue;
        }
        match field["type"].as_str() {
            Some("boolean" | "number" | "integer") => {}
            Some("string") => {
                if !(field["contentEncoding"].is_null() || field["contentEncoding"] == "base64") {
                    out.push(format!("{at}: contentEncoding {}", field["contentEncoding"]));
                }
            }
            Some("object") => player_schema_problems(field, &at, out),
            Some("array") => match field["items"]["type"].as_str() {
                Some("boolean" | "number" | "integer") => {}
                Some("string") if field["items"]["contentEncoding"].is_null() => {}
                Some("object") => player_schema_problems(&field["items"], &at, out),
                _ => out.push(format!("{at}: unsupported type {} for array items", field["items"]["type"])),
            },
            _ => out.push(format!("{at}: unsupported type {}", field["type"])),
        }
    }
}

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

/// The summary printed by `tests/readers/read_mcap.cjs` (@mcap/core, and
/// Foxglove's JSON Schemas from @foxglove/schemas).
fn node_summary(file: &Path) -> Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/readers/read_mcap.cjs");
    let out = std::process::Command::new("node")
        .arg(script)
        .arg(file)
        .output()
        .expect("node runs (.ci/run installs it and tests/readers' npm packages)");
    assert!(out.status.success(), "the @mcap/core reader failed: {}", String::from_utf8_lossy(&out.stderr));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["self_check"], true, "the schema validator accepted a broken message");
    v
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
                    assert!((got - want).abs() <= 0.5e-4, "{axis}: drawn at {got}, is at {want}");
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

/// Waits (up to 10 s) until the session's recording has failed; returns the
/// session's status.
async fn recording_failed(srv: &TestServer, id: u64) -> Value {
    common::eventually("the recording failed", Duration::from_secs(10), || async {
        let info = srv.get(&format!("/v1/sessions/{id}")).await;
        (info["recording"]["state"] == "failed").then_some(info)
    })
    .await
}

/// Ends a session and waits until its recording is listed as finished.
async fn finish(srv: &TestServer, id: u64) -> Value {
    let file = srv.get(&format!("/v1/sessions/{id}")).await["recording"]["file"].as_str().unwrap().to_string();
    assert_eq!(srv.call("DELETE", &format!("/v1/sessions/{id}"), None).await.0, 204);
    common::eventually(&format!("{file} finished"), Duration::from_secs(5), || async {
        let list = srv.get("/v1/recordings").await;
        list.as_array().unwrap().iter().find(|r| r["name"] == file.as_str() && r["state"] == "finished").cloned()
    })
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn recordings_are_listed_downloaded_by_range_and_deleted() {
    let _serial = serial();
    let dir = temp_dir("listed");
    let cfg = Config {
        demo: false,
        recorder: Some(RecorderConfig { dir: dir.clone(), ..writers_that_keep_up() }),
        ..Config::default()
    };
    let srv = TestServer::start(cfg).await;
    let id = srv.create(json!({ "preset": "paper-fig6-diamond", "rate_hz": 10, "real_time_factor": 20 })).await;
    let live = srv.create(json!({ "preset": "paper-fig6-diamond" })).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let entry = finish(&srv, id).await;
    let name = entry["name"].as_str().unwrap().to_string();
    let on_disk = std::fs::read(dir.join(&name)).unwrap();
    assert_eq!(entry["session"], id);
    assert_eq!(entry["size"].as_u64().unwrap(), on_disk.len() as u64);
    assert!(entry["message_count"].as_u64().unwrap() > 0);
    assert!(entry["start_ns"].as_u64().unwrap() <= entry["end_ns"].as_u64().unwrap());
    let live_entry =
        srv.get("/v1/recordings").await.as_array().unwrap().iter().find(|r| r["session"] == live).cloned().unwrap();
    assert_eq!(live_entry["state"], "recording");

    // The whole file, then ranges.
    let url = srv.url(&format!("/v1/recordings/{name}"));
    let r = srv.http.get(&url).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 200);
    assert_eq!(r.headers()["content-length"].to_str().unwrap(), on_disk.len().to_string());
    assert_eq!(r.headers()["accept-ranges"], "bytes");
    assert_eq!(r.bytes().await.unwrap().as_ref(), on_disk.as_slice());
    let n = on_disk.len();
    for (range, from, to) in
        [("bytes=0-99", 0, 99), ("bytes=-50", n - 50, n - 1), ("bytes=10-", 10, n - 1), ("bytes=5-999999999", 5, n - 1)]
    {
        let r = srv.http.get(&url).header("range", range).send().await.unwrap();
        assert_eq!(r.status().as_u16(), 206, "{range}");
        assert_eq!(r.headers()["content-range"].to_str().unwrap(), format!("bytes {from}-{to}/{n}"), "{range}");
        assert_eq!(r.bytes().await.unwrap().as_ref(), &on_disk[from..=to], "{range}");
    }
    for range in [format!("bytes={n}-"), "bytes=9-3".to_string(), "bytes=-0".to_string()] {
        let r = srv.http.get(&url).header("range", &range).send().await.unwrap();
        assert_eq!(r.status().as_u16(), 416, "{range}");
        assert_eq!(r.json::<Value>().await.unwrap()["code"], "range_not_satisfiable");
    }

    // Browsers on the allowed origins (Foxglove's apps, localhost) may read
    // it, by range; other origins, and anything but reading, are not let in.
    let r =
        srv.http.get(&url).header("origin", "http://localhost:5173").header("range", "bytes=0-9").send().await.unwrap();
    assert_eq!(r.status().as_u16(), 206);
    assert_eq!(r.headers()["access-control-allow-origin"], "http://localhost:5173");
    let exposed = r.headers()["access-control-expose-headers"].to_str().unwrap().to_ascii_lowercase();
    for h in ["content-range", "content-length", "accept-ranges"] {
        assert!(exposed.contains(h), "{exposed}");
    }
    let preflight = srv
        .http
        .request(reqwest::Method::OPTIONS, &url)
        .header("origin", "https://app.foxglove.dev")
        .header("access-control-request-method", "GET")
        .header("access-control-request-headers", "range")
        .header("access-control-request-private-network", "true")
        .send()
        .await
        .unwrap();
    assert!(preflight.status().is_success(), "{}", preflight.status());
    let h = preflight.headers();
    assert_eq!(h["access-control-allow-origin"], "https://app.foxglove.dev");
    assert!(h["access-control-allow-headers"].to_str().unwrap().to_ascii_lowercase().contains("range"));
    assert!(!h["access-control-allow-methods"].to_str().unwrap().contains("DELETE"));
    assert_eq!(h["access-control-allow-private-network"], "true");
    let r = srv.http.get(&url).header("origin", "http://evil.example").send().await.unwrap();
    assert!(r.headers().get("access-control-allow-origin").is_none());
    let r = srv.http.get(srv.url("/v1/sessions")).header("origin", "http://localhost:5173").send().await.unwrap();
    assert!(r.headers().get("access-control-allow-origin").is_none(), "only recordings are readable across origins");

    // No name, encoded or not, reaches outside the folder.
    std::fs::write(dir.parent().unwrap().join("secret.mcap"), b"secret").unwrap();
    for bad in
        ["..%2Fsecret.mcap", "%2e%2e%2fsecret.mcap", "..%5Csecret.mcap", ".hidden.mcap", "secret.txt", "%00.mcap"]
    {
        let (s, v) = srv.call("GET", &format!("/v1/recordings/{bad}"), None).await;
        assert_eq!((s, v["code"].as_str()), (400, Some("invalid_field")), "{bad}: {v}");
        let (s, _) = srv.call("DELETE", &format!("/v1/recordings/{bad}"), None).await;
        assert_eq!(s, 400, "{bad}");
    }
    assert!(dir.parent().unwrap().join("secret.mcap").exists());
    let (s, v) = srv.call("GET", "/v1/recordings/session-999-1.mcap", None).await;
    assert_eq!((s, v["code"].as_str()), (404, Some("recording_not_found")));

    // A recording being written is served, by its final name (as the
    // session's status gives it) or its partial one, as a valid, indexed
    // file up to its last closed chunk; a player's range requests see one
    // and the same file while it reads.
    let live_name = live_entry["name"].as_str().unwrap().to_string();
    let final_name = live_name.strip_suffix(".partial").unwrap().to_string();
    let status_file = srv.get(&format!("/v1/sessions/{live}")).await["recording"]["file"].as_str().unwrap().to_string();
    assert_eq!(status_file, final_name);
    tokio::time::sleep(Duration::from_millis(1200)).await;
    let url = srv.url(&format!("/v1/recordings/{final_name}"));
    let r = srv.http.get(&url).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 200);
    assert!(r.headers()["content-disposition"].to_str().unwrap().contains(&format!("\"{final_name}\"")));
    let snapshot = r.bytes().await.unwrap().to_vec();
    let n = snapshot.len();
    let copy = dir.parent().unwrap().join(format!("{final_name}.copy.mcap"));
    std::fs::write(&copy, &snapshot).unwrap();
    let py = python_summary(&copy);
    assert!(py["topics"]["/vehicles"]["count"].as_u64().unwrap() > 0, "{}", py["topics"]);
    assert_eq!(py["chunks_without_message_indexes"], 0);
    let js = node_summary(&copy);
    assert_eq!(js["invalid"], 0, "{}", js["first_invalid"]);
    tokio::time::sleep(Duration::from_millis(1200)).await;
    let r = srv.http.get(&url).header("range", "bytes=10-").send().await.unwrap();
    assert_eq!(r.status().as_u16(), 206);
    assert_eq!(r.headers()["content-range"].to_str().unwrap(), format!("bytes 10-{}/{n}", n - 1), "the same snapshot");
    assert_eq!(r.bytes().await.unwrap().as_ref(), &snapshot[10..]);
    let by_partial = srv.http.get(srv.url(&format!("/v1/recordings/{live_name}"))).send().await.unwrap();
    assert_eq!(by_partial.status().as_u16(), 200);
    assert_eq!(by_partial.bytes().await.unwrap().len(), n);
    // Snapshots are not recordings: the listing does not show them.
    let listed: Vec<String> = srv
        .get("/v1/recordings")
        .await
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["name"].as_str().unwrap().to_string())
        .collect();
    assert!(listed.iter().all(|l| !l.contains("snapshot") && !l.starts_with('.')), "{listed:?}");

    // A recording being written cannot be deleted; a finished one can.
    let (s, v) = srv.call("DELETE", &format!("/v1/recordings/{}", live_entry["name"].as_str().unwrap()), None).await;
    assert_eq!((s, v["code"].as_str()), (409, Some("recording_in_progress")));
    assert_eq!(srv.call("DELETE", &format!("/v1/recordings/{name}"), None).await.0, 204);
    assert!(!dir.join(&name).exists());
    assert_eq!(srv.call("GET", &format!("/v1/recordings/{name}"), None).await.0, 404);
}

#[test]
fn a_kill_9_loses_at_most_about_a_second() {
    let _serial = serial();
    let dir = temp_dir("killed");
    let start = |dir: &Path| {
        let s = common::spawn_server([
            std::ffi::OsStr::new("--recorder-priority"),
            "low".as_ref(),
            "--recordings-dir".as_ref(),
            dir.as_os_str(),
        ]);
        let base = s.base.clone();
        (s, base)
    };
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (mut child, base) = start(&dir);
    let http = reqwest::Client::new();
    let (tick, spec) = rt.block_on(async {
        let spec = json!({ "preset": "paper-fig10-passage", "rate_hz": 10, "real_time_factor": 20 });
        let r: Value = http.post(format!("{base}/v1/sessions")).json(&spec).send().await.unwrap().json().await.unwrap();
        let id = r["id"].as_u64().unwrap();
        tokio::time::sleep(Duration::from_millis(3000)).await;
        let info: Value = http.get(format!("{base}/v1/sessions/{id}")).send().await.unwrap().json().await.unwrap();
        (info["tick"].as_u64().unwrap(), spec)
    });
    child.process.kill().unwrap(); // SIGKILL
    child.process.wait().unwrap();
    let left = recordings(&dir);
    assert_eq!(left.len(), 1);
    assert!(left[0].to_string_lossy().ends_with(".mcap.partial"), "{left:?}");

    // On restart the server rewrites it as a valid, indexed file.
    let (child, base) = start(&dir);
    let list: Value =
        rt.block_on(async { http.get(format!("{base}/v1/recordings")).send().await.unwrap().json().await.unwrap() });
    drop(child);
    let list = list.as_array().unwrap();
    assert_eq!(list.len(), 1, "{list:?}");
    assert_eq!(list[0]["state"], "recovered");
    assert!(list[0]["message_count"].as_u64().unwrap() > 0);
    let files = recordings(&dir);
    assert_eq!(files.len(), 1, "the partial file is gone: {files:?}");
    let py = python_summary(&files[0]);
    assert_eq!(py["in_order"], true);
    let js = node_summary(&files[0]);
    assert_eq!(js["invalid"], 0, "{}", js["first_invalid"]);
    assert_eq!(js["message_count"], list[0]["message_count"], "the recovered file is indexed");
    let last = py["last_vehicles"]["tick"].as_u64().unwrap();
    // 200 ticks a second; chunks close every second, so about 200 ticks
    // may be lost, plus the few between the last look and the kill, plus
    // whatever the writer (at a low priority) had not caught up with.
    assert!(last + 400 >= tick, "recovered up to tick {last}; the session was at {tick} before the kill");
    let recorded: Value = serde_json::from_str(py["metadata"]["session"]["spec"].as_str().unwrap()).unwrap();
    assert_eq!(recorded["real_time_factor"].as_f64(), spec["real_time_factor"].as_f64());
    println!("kill -9 at tick >= {tick}: recovered {} messages, states up to tick {last}", list[0]["message_count"]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replay_reproduces_the_recorded_states_exactly() {
    let _serial = serial();
    let dir = temp_dir("replayed");
    let cfg = Config {
        demo: false,
        recorder: Some(RecorderConfig { dir: dir.clone(), rate_hz: 10.0, ..writers_that_keep_up() }),
        ..Config::default()
    };
    let srv = TestServer::start(cfg).await;
    let id = srv.create(json!({ "preset": "paper-fig10-passage", "rate_hz": 10, "real_time_factor": 40 })).await;
    let mut ws = srv.ws(&format!("/v1/sessions/{id}/ws")).await;
    ws.next_of("description", Duration::from_secs(5)).await.unwrap();
    let pause = || tokio::time::sleep(Duration::from_millis(150));
    let commands = [
        json!({ "type": "add_obstacle", "request_id": 1, "obstacle": { "type": "circle", "center": { "x": -30.5, "y": 3.25 }, "radius": 2.5 } }),
        json!({ "type": "move_obstacle", "request_id": 2, "id": 100, "by": { "x": 0.1, "y": -0.3 } }),
        json!({ "type": "set_leader", "request_id": 3, "leader": { "mode": "velocity", "velocity": { "x": 0.7, "y": 0.2 } } }),
        json!({ "type": "update", "request_id": 4, "patch": { "gains": { "k_vl": 0.013, "rotation": false }, "leader_limits": { "max_speed": 1.5 } } }),
        json!({ "type": "replace_obstacle", "request_id": 5, "id": 100, "obstacle": { "type": "polygon", "vertices": [{ "x": -30, "y": 0 }, { "x": -26, "y": 0 }, { "x": -28, "y": 4 }] } }),
        json!({ "type": "update", "request_id": 6, "patch": { "rate_hz": 25 } }),
        json!({ "type": "set_leader", "request_id": 7, "leader": { "mode": "go_to", "target": { "x": 5, "y": -3 }, "speed": 0.9 } }),
        json!({ "type": "remove_obstacle", "request_id": 8, "id": 100 }),
        json!({ "type": "pause", "request_id": 9 }),
        json!({ "type": "resume", "request_id": 10 }),
    ];
    for (i, c) in commands.iter().enumerate() {
        let mut c = c.clone();
        if i == 1 || i == 4 || i == 7 {
            // The id the server gave the new obstacle.
            c["id"] = json!(srv
                .get(&format!("/v1/sessions/{id}/obstacles"))
                .await
                .as_array()
                .unwrap()
                .iter()
                .map(|o| o["id"].as_u64().unwrap())
                .max()
                .unwrap());
        }
        ws.send(c.clone()).await;
        let r = ws.reply_to(&c["request_id"], Duration::from_secs(5)).await;
        assert_eq!(r["type"], "ack", "{c}: {r}");
        pause().await;
    }
    let (s, _) = srv.call("PATCH", &format!("/v1/sessions/{id}"), Some(json!({ "paused": true }))).await;
    assert_eq!(s, 200);
    let (s, _) = srv.call("POST", &format!("/v1/sessions/{id}/advance"), Some(json!({ "steps": 37 }))).await;
    assert_eq!(s, 200);
    let entry = finish(&srv, id).await;
    let bytes = std::fs::read(dir.join(entry["name"].as_str().unwrap())).unwrap();

    let rec = formation_server::sinks::recorder::replay::Recording::read(&bytes).unwrap();
    assert!(rec.commands.len() >= commands.len(), "{} commands logged", rec.commands.len());
    let out = rec.replay().unwrap();
    assert_eq!(out.first_mismatch, None, "{out:?}");
    assert_eq!(out.states_compared, rec.states.len());
    assert!(out.states_compared > 100, "{out:?}");

    // The comparison can fail: without the gains change the states differ.
    let mut tampered = rec.clone();
    tampered.commands.retain(|c| !(c.event["kind"] == "settings" && c.event["patch"]["gains"].is_object()));
    let bad = tampered.replay().unwrap();
    assert!(bad.first_mismatch.is_some(), "{bad:?}");

    // And from the command line.
    let file = dir.join(entry["name"].as_str().unwrap());
    let out =
        std::process::Command::new(env!("CARGO_BIN_EXE_formation-server")).arg("replay").arg(&file).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("every recorded state matches"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn recordings_rotate_by_size_and_by_duration_into_valid_parts() {
    let _serial = serial();
    for (what, max_bytes, max_duration) in
        [("size", 30_000, Duration::from_secs(3600)), ("duration", 1 << 30, Duration::from_millis(400))]
    {
        let dir = temp_dir("rotated");
        let rc = RecorderConfig {
            dir: dir.clone(),
            chunk_interval: Duration::from_millis(100),
            max_bytes,
            max_duration,
            ..writers_that_keep_up()
        };
        let srv = TestServer::start(Config { demo: false, recorder: Some(rc), ..Config::default() }).await;
        let id = srv.create(json!({ "preset": "paper-fig10-passage", "rate_hz": 10, "real_time_factor": 10 })).await;
        tokio::time::sleep(Duration::from_millis(1600)).await;
        // On a busy machine the writer may drop states; gaps are allowed then.
        let dropped = srv.get(&format!("/v1/sessions/{id}")).await["recording"]["dropped_states"].as_u64().unwrap();
        finish(&srv, id).await;
        // A writer that was behind may still be rotating through the
        // states it had queued: every part is finished in the end.
        eventually("a part was left unfinished", || {
            recordings(&dir).iter().all(|f| !f.to_string_lossy().ends_with(".partial"))
        })
        .await;
        let mut files = recordings(&dir);
        let part = |f: &PathBuf| -> u32 {
            let n = f.file_name().unwrap().to_string_lossy().into_owned();
            n.split(".part").nth(1).and_then(|r| r.trim_end_matches(".mcap").parse().ok()).unwrap_or(1)
        };
        files.sort_by_key(part);
        assert!(files.len() >= 3, "{what}: {files:?}");
        let mut total = 0;
        let mut last_tick = 0;
        for f in &files {
            assert!(f.to_string_lossy().ends_with(".mcap"), "{f:?}");
            // Every part stands on its own: readable, with the spec, and the
            // obstacles drawn in its own /scene.
            let py = python_summary(f);
            assert_eq!(py["in_order"], true);
            assert!(py["metadata"]["session"]["spec"].is_string(), "{f:?}");
            total += py["message_count"].as_u64().unwrap();
            let bytes = std::fs::read(f).unwrap();
            let mut first_scene = None;
            let mut ticks = Vec::new();
            for m in mcap::MessageStream::new(&bytes).unwrap() {
                let m = m.unwrap();
                let v: Value = serde_json::from_slice(&m.data).unwrap();
                if m.channel.topic == "/scene" && first_scene.is_none() {
                    first_scene = Some(v.clone());
                }
                if m.channel.topic == "/vehicles" {
                    ticks.push(v["tick"].as_u64().unwrap());
                }
            }
            if ticks.is_empty() {
                assert!(dropped > 0, "{f:?} has no states, and none were dropped");
                continue;
            }
            let scene = first_scene.unwrap();
            let obstacles = scene["entities"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|e| e["id"].as_str().unwrap().starts_with("obstacle-"))
                .count();
            assert_eq!(obstacles, 6, "{f:?}");
            // The parts follow each other in order, and without a gap when
            // nothing was dropped.
            if last_tick > 0 {
                assert!(ticks[0] > last_tick, "{f:?}");
                if dropped == 0 {
                    assert_eq!(ticks[0], last_tick + 1, "{f:?}");
                }
            }
            last_tick = *ticks.last().unwrap();
            if what == "size" {
                // A part ends at the first chunk boundary past the limit.
                assert!(std::fs::metadata(f).unwrap().len() < max_bytes + 200_000);
            }
        }
        let listed = srv.get("/v1/recordings").await;
        let sum: u64 = listed.as_array().unwrap().iter().map(|r| r["message_count"].as_u64().unwrap()).sum();
        assert_eq!(sum, total, "{what}");
    }
}

/// A counter's value in the server's `/metrics`.
async fn metric(srv: &TestServer, name: &str) -> u64 {
    let text = srv.http.get(srv.url("/metrics")).send().await.unwrap().text().await.unwrap();
    let line = text
        .lines()
        .find_map(|l| l.strip_prefix(name).and_then(|r| r.strip_prefix(' ')))
        .unwrap_or_else(|| panic!("{name} not in /metrics"));
    line.trim().parse().unwrap()
}

/// Waits until a counter in `/metrics` reaches `want`, for up to 10 s (the
/// pruner counts a deletion just after it makes it).
async fn metric_reaches(srv: &TestServer, name: &str, want: u64) {
    let got = common::eventually(&format!("{name} reaches {want}"), Duration::from_secs(10), || async {
        let got = metric(srv, name).await;
        (got >= want).then_some(got)
    })
    .await;
    assert_eq!(got, want, "{name}");
}

/// Waits until `done` holds, for up to 10 s.
async fn eventually(what: &str, mut done: impl FnMut() -> bool) {
    common::eventually(what, Duration::from_secs(10), || std::future::ready(done().then_some(()))).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_folder_keeps_to_its_budget_oldest_recordings_first() {
    let _serial = serial();
    let dir = temp_dir("budget");
    // Three finished recordings from earlier runs, an hour apart.
    let now = std::time::SystemTime::now();
    let old: Vec<PathBuf> = (1..=3).map(|i| dir.join(format!("session-{}-{i}.mcap", 900 + i))).collect();
    for (i, path) in old.iter().enumerate() {
        std::fs::write(path, vec![0u8; 40_000]).unwrap();
        let f = std::fs::File::options().write(true).open(path).unwrap();
        f.set_modified(now - Duration::from_secs(3600 * (3 - i as u64))).unwrap();
    }
    let rc = RecorderConfig {
        dir: dir.clone(),
        retention: formation_server::sinks::recorder::files::Retention { max_total_bytes: 100_000, max_age: None },
        prune_interval: Duration::from_millis(100),
        ..writers_that_keep_up()
    };
    let srv = TestServer::start(Config { demo: false, recorder: Some(rc), ..Config::default() }).await;
    // At start 120 kB is over the budget: the oldest goes, the rest fits.
    eventually("the oldest recording was not deleted", || !old[0].exists()).await;
    metric_reaches(&srv, "formation_recordings_pruned_total", 1).await;
    assert!(old[1].exists() && old[2].exists());
    metric_reaches(&srv, "formation_recordings_pruned_bytes_total", 40_000).await;

    // A recording that grows takes the room of the next oldest, and is
    // itself never deleted while it is written.
    let id = srv.create(json!({ "preset": "paper-fig10-passage", "rate_hz": 50, "real_time_factor": 10 })).await;
    eventually("the next oldest recording was not deleted", || !old[1].exists()).await;
    let info = srv.get(&format!("/v1/sessions/{id}")).await;
    assert_eq!(info["recording"]["state"], "recording", "{info}");
    assert!(dir.join(format!("{}.partial", info["recording"]["file"].as_str().unwrap())).exists());
    eventually("the last old recording was not deleted", || !old[2].exists()).await;
    let info = srv.get(&format!("/v1/sessions/{id}")).await;
    assert_eq!(info["recording"]["state"], "recording", "{info}");
    metric_reaches(&srv, "formation_recordings_pruned_total", 3).await;
    assert!(metric(&srv, "formation_recordings_bytes").await > 0);
    assert!(metric(&srv, "formation_recorded_states_total").await > 0);
    assert_eq!(metric(&srv, "formation_recordings_failed_total").await, 0);
    assert_eq!(metric(&srv, "formation_recordings_started_total").await, 1);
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

/// When a recording has to skip states,
/// the file says which, so that a gap is never silent.
#[test]
fn skipped_states_are_told_in_the_file() {
    use formation_server::channels::StartInfo;
    use formation_server::sinks::recorder::{Record, RecorderPool};
    use formation_server::wire::StateFrame;
    use std::sync::Arc;
    let _serial = serial();
    let dir = temp_dir("skipped");
    let cfg = RecorderConfig { dir: dir.clone(), rate_hz: 1000.0, ..RecorderConfig::default() };
    let pool = RecorderPool::new(cfg, 1).unwrap();
    let mut world = formation_core::World::new(formation_core::presets::fig10_passage_looping()).unwrap();
    let start = StartInfo::for_world(&world, 7, None, "{}".into(), 1_000_000_000);
    let mut rec = pool.start(start);
    // Far faster than a writer can take them: the recording must thin out.
    let offered = 400;
    for _ in 0..offered {
        world.step();
        rec.send(Record::State(Arc::new(StateFrame::capture(7, &world, 0, false, true))));
    }
    let status = rec.status.clone();
    (rec.finish())();
    let dropped = status.lock().unwrap().dropped_states;
    assert!(dropped > 0, "the writer kept up with {offered} states offered at once; nothing to check");
    let file = recordings(&dir).into_iter().find(|p| p.extension().is_some_and(|e| e == "mcap")).expect("a recording");
    let bytes = std::fs::read(&file).unwrap();
    let (mut written, mut told, mut ranges) = (0u64, 0u64, Vec::new());
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let v: Value = serde_json::from_slice(&m.data).unwrap();
        match m.channel.topic.as_str() {
            "/vehicles" => written += 1,
            "/events" if v["kind"] == "states_skipped" => {
                let d: Value = serde_json::from_str(v["detail"].as_str().unwrap()).unwrap();
                told += d["states"].as_u64().unwrap();
                ranges.push((d["from_tick"].as_u64().unwrap(), d["to_tick"].as_u64().unwrap()));
                assert_eq!(v["source"], "recorder");
            }
            _ => {}
        }
    }
    assert_eq!(told, dropped, "every skipped state is told: {ranges:?}");
    assert_eq!(written + told, offered, "written {written}, told {told}");
    assert!(ranges.iter().all(|(a, b)| a <= b) && ranges.windows(2).all(|w| w[0].1 < w[1].0), "{ranges:?}");
}

#[test]
fn filling_a_thinned_recording_restores_every_state() {
    use formation_server::channels::StartInfo;
    use formation_server::sinks::recorder::replay::Recording;
    use formation_server::sinks::recorder::{write_recording, Record, RecorderPool};
    use formation_server::wire::{self, EventMessage, EventWire, ObstacleWire, StateFrame};

    use std::collections::BTreeMap;
    use std::sync::Arc;
    let _serial = serial();
    let spec = formation_core::presets::fig10_passage_looping();
    let rate = 1.0 / spec.params.dt;
    let mut full = wire::spec_to_wire(&spec);
    full.rate_hz = Some(rate);
    let mut world = formation_core::World::new(spec).unwrap();
    let start = StartInfo::for_world(&world, 7, None, serde_json::to_string(&full).unwrap(), 1_000_000_000);

    // A session's records: every state, with an obstacle added and the
    // leader sent elsewhere on the way (commands, as the session logs them).
    let mut records = Vec::new();
    let event = |world: &formation_core::World, event: EventWire| {
        Record::Event(Arc::new(EventMessage {
            seq: 1,
            tick: world.tick() + 1,
            sim_time: world.time(),
            source: "ws",
            event,
        }))
    };
    for _ in 0..600 {
        match world.tick() + 1 {
            150 => {
                let o: ObstacleWire = serde_json::from_value(
                    json!({ "type": "circle", "id": 100, "center": { "x": -20, "y": 1 }, "radius": 1.5 }),
                )
                .unwrap();
                world.add_obstacle(formation_core::ObstacleId(100), o.to_shape()).unwrap();
                records.push(event(&world, EventWire::ObstacleAdded { obstacle: o }));
            }
            // Somewhere near, so that the leader arrives (an event a step
            // reports, which a busy writer may skip too).
            250 => {
                let p = world.leader().position;
                let mode: wire::LeaderModeWire =
                    serde_json::from_value(json!({ "mode": "go_to", "target": { "x": p.x + 1.0, "y": p.y } })).unwrap();
                world.set_leader_mode(mode.to_core()).unwrap();
                records.push(event(&world, EventWire::LeaderMode { mode }));
            }
            400 => {
                let mode: wire::LeaderModeWire =
                    serde_json::from_value(json!({ "mode": "velocity", "velocity": { "x": 0.4, "y": -0.3 } })).unwrap();
                world.set_leader_mode(mode.to_core()).unwrap();
                records.push(event(&world, EventWire::LeaderMode { mode }));
            }
            _ => {}
        }
        world.step();
        for e in world.events() {
            records.push(Record::Event(Arc::new(EventMessage {
                seq: 1,
                tick: world.tick(),
                sim_time: world.time(),
                source: "sim",
                event: EventWire::from_step(e),
            })));
        }
        records.push(Record::State(Arc::new(StateFrame::capture(7, &world, 0, false, true))));
    }
    let step_events = records.iter().filter(|r| matches!(r, Record::Event(e) if e.source == "sim")).count();
    assert!(step_events > 0, "no step reported an event; nothing to skip");
    let states = records.iter().filter(|r| matches!(r, Record::State(_))).count() as u64;

    // The same records written whole, and thinned by a writer offered
    // them far faster than it can take them.
    let cfg = |dir: &Path| RecorderConfig { dir: dir.to_path_buf(), rate_hz: rate, ..RecorderConfig::default() };
    let (whole_dir, thin_dir) = (temp_dir("whole"), temp_dir("thinned"));
    let (whole, _) = write_recording(&cfg(&whole_dir), start.clone(), records.iter().cloned()).unwrap();
    let pool = RecorderPool::new(cfg(&thin_dir), 1).unwrap();
    let mut rec = pool.start(start);
    for r in &records {
        rec.send(r.clone());
    }
    let status = rec.status.clone();
    (rec.finish())();
    let dropped = status.lock().unwrap().dropped_states;
    assert!(dropped > 0, "the writer kept up with {states} states offered at once; nothing to fill");
    let thin =
        recordings(&thin_dir).into_iter().find(|p| p.extension().is_some_and(|e| e == "mcap")).expect("a recording");
    let thin_bytes = std::fs::read(&thin).unwrap();
    let read = Recording::read(&thin_bytes).unwrap();
    assert_eq!(read.gaps.iter().map(|g| g.states).sum::<u64>(), dropped, "{:?}", read.gaps);

    let (filled, f) = read.fill(&thin_bytes).unwrap();
    assert_eq!((f.gaps, f.states), (read.gaps.len(), dropped), "{f:?}");
    let dropped_events = status.lock().unwrap().dropped_events;
    assert!(dropped_events > 0, "no step event was skipped: {f:?}");
    assert_eq!(f.events, dropped_events);
    // Every message per state on every data channel, by its log time.
    let by_time = |bytes: &[u8]| {
        let mut m: BTreeMap<(String, u64), Vec<u8>> = BTreeMap::new();
        let mut scenes = 0;
        for msg in mcap::MessageStream::new(bytes).unwrap() {
            let msg = msg.unwrap();
            match msg.channel.topic.as_str() {
                "/scene" => scenes += 1,
                "/tf" | "/vehicles" | "/leader" | "/metrics" => {
                    assert!(
                        m.insert((msg.channel.topic.clone(), msg.log_time), msg.data.to_vec()).is_none(),
                        "two at one time"
                    );
                }
                _ => {}
            }
        }
        (m, scenes)
    };
    let (want, _) = by_time(&std::fs::read(&whole).unwrap());
    let (got, scenes) = by_time(&filled);
    let (thinned, _) = by_time(&thin_bytes);
    assert_eq!(want.len() as u64, 4 * states);
    assert_eq!(thinned.len() as u64, 4 * (states - dropped));
    let differ: Vec<_> = want.iter().filter(|(k, v)| got.get(*k) != Some(*v)).map(|(k, _)| k.clone()).take(5).collect();
    assert!(differ.is_empty(), "filled messages differ from the whole recording's: {differ:?}");
    assert_eq!(got.len(), want.len());
    assert_eq!(scenes, states, "one /scene message per state");
    // The original's messages are all there as they were, the gaps' events
    // too, and the step events skipped are back, as the whole one has them.
    let events = |bytes: &[u8]| -> Vec<(u64, Vec<u8>)> {
        mcap::MessageStream::new(bytes)
            .unwrap()
            .map(|m| m.unwrap())
            .filter(|m| m.channel.topic == "/events")
            .map(|m| (m.log_time, m.data.to_vec()))
            .collect()
    };
    let is_recorders = |d: &[u8]| serde_json::from_slice::<Value>(d).unwrap()["source"] == "recorder";
    let (thin_events, filled_events, whole_events) =
        (events(&thin_bytes), events(&filled), events(&std::fs::read(&whole).unwrap()));
    assert_eq!(filled_events.len() as u64, thin_events.len() as u64 + dropped_events);
    let mut ours: Vec<_> = filled_events.into_iter().filter(|(_, d)| !is_recorders(d)).collect();
    let mut theirs = whole_events;
    ours.sort();
    theirs.sort();
    assert_eq!(ours, theirs, "the filled file's events are the whole recording's, and the gap markers");
    // The filled file replays with every state compared.
    let again = Recording::read(&filled).unwrap().replay().unwrap();
    assert_eq!((again.states_compared as u64, again.first_mismatch), (states, None));

    // From the command line, read back by the PyPI reader.
    let out_file = thin_dir.join("filled.mcap");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_formation-server"))
        .arg("replay")
        .arg(&thin)
        .arg("--fill")
        .arg(&out_file)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(
        String::from_utf8_lossy(&out.stdout).contains(&format!("with {dropped} states and {dropped_events} events")),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    let py = python_summary(&out_file);
    assert_eq!(py["topics"]["/vehicles"]["count"].as_u64(), Some(states), "{py}");
    assert_eq!(py["in_order"], true);
    assert_eq!(py["chunks_without_message_indexes"], 0);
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

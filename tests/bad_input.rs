//! Bad input on every route and every WebSocket message type: each gets
//! the one error body with a stable code and the field at fault, never a
//! 500, and nothing is half-applied.

mod common;

use std::time::Duration;

use common::{test_config, TestServer};
use serde_json::{json, Value};

/// `(method, path, body, status, code, field)`; a body given as a string is
/// sent raw, without a JSON content type unless it starts with `{`.
type Case = (&'static str, &'static str, Option<Value>, u16, &'static str, Option<&'static str>);

fn preset(extra: Value) -> Value {
    let mut v = json!({ "preset": "paper-fig6-diamond" });
    for (k, x) in extra.as_object().unwrap() {
        v[k] = x.clone();
    }
    v
}

fn one_vehicle(extra: Value) -> Value {
    let mut v = json!({
        "vehicles": [{ "x": 0, "y": 0 }],
        "formation": { "vehicles": [{ "leader_offset": { "x": 1, "y": 0 } }] },
    });
    for (k, x) in extra.as_object().unwrap() {
        v[k] = x.clone();
    }
    v
}

fn cases() -> Vec<Case> {
    let square = json!([{"x":0,"y":0},{"x":1,"y":1},{"x":1,"y":0},{"x":0,"y":1}]);
    vec![
        ("GET", "/v1/presets/nope", None, 404, "preset_not_found", Some("name")),
        ("GET", "/v1/presets/paper-fig6-diamond?seed=abc", None, 400, "invalid_field", Some("query")),
        ("DELETE", "/v1/presets", None, 405, "method_not_allowed", None),
        ("GET", "/v2/anything", None, 404, "not_found", None),
        // Creating sessions.
        ("POST", "/v1/sessions", Some(json!("{")), 400, "invalid_json", None),
        ("POST", "/v1/sessions", Some(json!("preset=x")), 415, "unsupported_media_type", None),
        ("POST", "/v1/sessions", Some(json!([1, 2])), 400, "invalid_json", None),
        // Arrays in place of objects, anywhere in a body (serde alone takes
        // them as the fields in order).
        (
            "POST",
            "/v1/sessions",
            Some(preset(json!({ "params": { "gains": [0.1, 0.2] } }))),
            400,
            "invalid_json",
            Some("params.gains"),
        ),
        (
            "POST",
            "/v1/sessions",
            Some(preset(json!({ "obstacles": [{ "type": "circle", "center": [1, 2], "radius": 1 }] }))),
            400,
            "invalid_json",
            Some("obstacles[0].center"),
        ),
        (
            "PATCH",
            "/v1/sessions/1",
            Some(json!({ "leader_limits": [null, null] })),
            400,
            "invalid_json",
            Some("leader_limits"),
        ),
        (
            "PUT",
            "/v1/sessions/1/leader",
            Some(json!({ "mode": "go_to", "target": [3, 4] })),
            400,
            "invalid_json",
            Some("target"),
        ),
        ("POST", "/v1/sessions/1/obstacles/1/move", Some(json!({ "by": [1, 0] })), 400, "invalid_json", Some("by")),
        ("POST", "/v1/sessions", Some(json!({ "presett": "x" })), 400, "invalid_json", Some("presett")),
        ("POST", "/v1/sessions", Some(json!({ "preset": "nope" })), 422, "invalid_field", Some("preset")),
        ("POST", "/v1/sessions", Some(preset(json!({ "rate_hz": 0 }))), 422, "limit_exceeded", Some("rate_hz")),
        ("POST", "/v1/sessions", Some(preset(json!({ "rate_hz": 5000 }))), 422, "limit_exceeded", Some("rate_hz")),
        (
            "POST",
            "/v1/sessions",
            Some(preset(json!({ "real_time_factor": -1 }))),
            422,
            "limit_exceeded",
            Some("real_time_factor"),
        ),
        // Positive, but a tick's period would be too long for a clock.
        (
            "POST",
            "/v1/sessions",
            Some(preset(json!({ "real_time_factor": 1e-300 }))),
            422,
            "limit_exceeded",
            Some("real_time_factor"),
        ),
        (
            "POST",
            "/v1/sessions",
            Some(preset(json!({ "real_time_factor": 5e-324 }))),
            422,
            "limit_exceeded",
            Some("real_time_factor"),
        ),
        (
            "POST",
            "/v1/sessions",
            Some(preset(json!({ "real_time_factor": 1e-20 }))),
            422,
            "limit_exceeded",
            Some("real_time_factor"),
        ),
        ("POST", "/v1/sessions", Some(preset(json!({ "seed": -1 }))), 400, "invalid_json", Some("seed")),
        ("POST", "/v1/sessions", Some(preset(json!({ "name": "a\u{7}b" }))), 422, "invalid_field", Some("name")),
        (
            "POST",
            "/v1/sessions",
            Some(preset(json!({ "params": { "gains": { "k_vl": -1 } } }))),
            422,
            "invalid_field",
            Some("gains.k_vl"),
        ),
        (
            "POST",
            "/v1/sessions",
            Some(preset(json!({ "params": { "gains": { "k_iv": 1e300 } } }))),
            422,
            "invalid_field",
            Some("gains.k_iv"),
        ),
        (
            "POST",
            "/v1/sessions",
            Some(preset(json!({ "params": { "gains": { "rotation": 1 } } }))),
            400,
            "invalid_json",
            Some("params.gains.rotation"),
        ),
        (
            "POST",
            "/v1/sessions",
            Some(preset(json!({ "params": { "vehicle": { "handle_distance": 0 } } }))),
            422,
            "invalid_field",
            Some("vehicle.handle_distance"),
        ),
        (
            "POST",
            "/v1/sessions",
            Some(preset(json!({ "params": { "leader_limits": { "max_speed": 0 } } }))),
            422,
            "invalid_field",
            Some("leader_limits.max_speed"),
        ),
        (
            "POST",
            "/v1/sessions",
            Some(preset(json!({ "params": { "runaway_speed": -3 } }))),
            422,
            "invalid_field",
            Some("runaway_speed"),
        ),
        (
            "POST",
            "/v1/sessions",
            Some(json!({ "vehicles": [{ "x": 0, "y": 0 }] })),
            422,
            "invalid_field",
            Some("formation"),
        ),
        (
            "POST",
            "/v1/sessions",
            Some(json!({ "formation": { "vehicles": [] } })),
            422,
            "invalid_field",
            Some("vehicles"),
        ),
        ("POST", "/v1/sessions", Some(one_vehicle(json!({ "vehicles": [] }))), 422, "invalid_field", Some("vehicles")),
        (
            "POST",
            "/v1/sessions",
            Some(one_vehicle(json!({ "vehicles": [{ "x": 1e12, "y": 0 }] }))),
            422,
            "invalid_field",
            Some("vehicles[0].x"),
        ),
        (
            "POST",
            "/v1/sessions",
            Some(one_vehicle(json!({ "vehicles": [{ "y": 0 }] }))),
            400,
            "invalid_json",
            Some("vehicles[0]"),
        ),
        (
            "POST",
            "/v1/sessions",
            Some(json!("{\"preset\": \"paper-fig6-diamond\", \"rate_hz\": 1e400}")),
            400,
            "invalid_json",
            Some("rate_hz"),
        ),
        (
            "POST",
            "/v1/sessions",
            Some(one_vehicle(
                json!({ "formation": { "vehicles": [{ "neighbours": [{ "index": 5, "offset": { "x": 1, "y": 0 } }] }] } }),
            )),
            422,
            "invalid_field",
            Some("formation.vehicles[0].neighbours[0].index"),
        ),
        (
            "POST",
            "/v1/sessions",
            Some(one_vehicle(json!({ "formation": { "vehicles": [{}] } }))),
            422,
            "invalid_field",
            Some("formation"),
        ),
        (
            "POST",
            "/v1/sessions",
            Some(one_vehicle(
                json!({ "obstacles": [{ "type": "circle", "center": { "x": 9, "y": 9 }, "radius": -1 }] }),
            )),
            422,
            "invalid_field",
            Some("obstacles[0].radius"),
        ),
        (
            "POST",
            "/v1/sessions",
            Some(one_vehicle(json!({ "obstacles": [{ "type": "blob" }] }))),
            400,
            "invalid_json",
            Some("obstacles[0].type"),
        ),
        (
            "POST",
            "/v1/sessions",
            Some(one_vehicle(json!({ "obstacles": [{ "type": "polygon", "vertices": square }] }))),
            422,
            "invalid_field",
            Some("obstacles[0].vertices"),
        ),
        (
            "POST",
            "/v1/sessions",
            Some(one_vehicle(json!({ "obstacles": [
                { "id": 4, "type": "circle", "center": { "x": 9, "y": 9 }, "radius": 1 },
                { "id": 4, "type": "circle", "center": { "x": 19, "y": 9 }, "radius": 1 } ] }))),
            422,
            "invalid_field",
            Some("obstacles[1].id"),
        ),
        (
            "POST",
            "/v1/sessions",
            Some(one_vehicle(
                json!({ "leader": { "mode": { "mode": "path", "waypoints": [{ "x": 1, "y": 1 }], "speed": -1 } } }),
            )),
            422,
            "invalid_field",
            Some("leader.speed"),
        ),
        (
            "POST",
            "/v1/sessions",
            Some(one_vehicle(json!({ "leader": { "position": { "x": "a", "y": 0 } } }))),
            400,
            "invalid_json",
            Some("leader.position.x"),
        ),
        // One session.
        ("GET", "/v1/sessions/abc", None, 400, "invalid_field", Some("id")),
        ("GET", "/v1/sessions/-1", None, 400, "invalid_field", Some("id")),
        ("GET", "/v1/sessions/999", None, 404, "session_not_found", Some("id")),
        ("DELETE", "/v1/sessions/999", None, 404, "session_not_found", Some("id")),
        ("PUT", "/v1/sessions/1", Some(json!({})), 405, "method_not_allowed", None),
        ("PATCH", "/v1/sessions/1", Some(json!({ "rate_hz": -5 })), 422, "limit_exceeded", Some("rate_hz")),
        (
            "PATCH",
            "/v1/sessions/1",
            Some(json!({ "real_time_factor": 1000 })),
            422,
            "limit_exceeded",
            Some("real_time_factor"),
        ),
        (
            "PATCH",
            "/v1/sessions/1",
            Some(json!({ "real_time_factor": 1e-300 })),
            422,
            "limit_exceeded",
            Some("real_time_factor"),
        ),
        (
            "PATCH",
            "/v1/sessions/1",
            Some(json!({ "rate_hz": 20, "gains": { "clip": 0 } })),
            422,
            "invalid_field",
            Some("gains.clip"),
        ),
        (
            "PATCH",
            "/v1/sessions/1",
            Some(json!({ "leader_limits": { "max_accel": -1 } })),
            422,
            "invalid_field",
            Some("leader_limits.max_accel"),
        ),
        ("PATCH", "/v1/sessions/1", Some(json!({ "paused": "yes" })), 400, "invalid_json", Some("paused")),
        ("PATCH", "/v1/sessions/1", Some(json!({ "bogus": 1 })), 400, "invalid_json", Some("bogus")),
        // One JSON object, and no unknown field anywhere.
        ("PATCH", "/v1/sessions/1", Some(json!([{ "paused": true }])), 400, "invalid_json", None),
        ("POST", "/v1/sessions", Some(json!([{ "preset": "paper-fig6-diamond" }])), 400, "invalid_json", None),
        ("POST", "/v1/sessions/1/advance", Some(json!([1])), 400, "invalid_json", None),
        ("POST", "/v1/sessions/1/advance", Some(json!(3)), 400, "invalid_json", None),
        ("PUT", "/v1/sessions/1/leader", Some(json!({ "mode": "hold", "x": 1 })), 400, "invalid_json", None),
        ("PATCH", "/v1/sessions/999", Some(json!({ "paused": true })), 404, "session_not_found", Some("id")),
        // Advance.
        ("POST", "/v1/sessions/1/advance", Some(json!({})), 422, "invalid_field", Some("steps")),
        ("POST", "/v1/sessions/1/advance", Some(json!({ "steps": 0 })), 422, "limit_exceeded", Some("steps")),
        ("POST", "/v1/sessions/1/advance", Some(json!({ "steps": 10_000_000 })), 422, "limit_exceeded", Some("steps")),
        (
            "POST",
            "/v1/sessions/1/advance",
            Some(json!({ "steps": 1, "until": 3 })),
            422,
            "invalid_field",
            Some("steps"),
        ),
        ("POST", "/v1/sessions/1/advance", Some(json!({ "until": -1 })), 422, "invalid_field", Some("until")),
        ("POST", "/v1/sessions/1/advance", Some(json!({ "until": 1e12 })), 422, "limit_exceeded", Some("until")),
        ("POST", "/v1/sessions/1/advance", Some(json!({ "steps": 1.5 })), 400, "invalid_json", Some("steps")),
        // State and leader.
        ("GET", "/v1/sessions/1/state?forces=maybe", None, 400, "invalid_field", Some("query")),
        ("GET", "/v1/sessions/999/state", None, 404, "session_not_found", Some("id")),
        ("GET", "/v1/sessions/999/leader", None, 404, "session_not_found", Some("id")),
        ("PUT", "/v1/sessions/1/leader", Some(json!({ "mode": "fly" })), 400, "invalid_json", None),
        ("PUT", "/v1/sessions/1/leader", Some(json!({ "mode": "go_to" })), 400, "invalid_json", None),
        (
            "PUT",
            "/v1/sessions/1/leader",
            Some(json!({ "mode": "go_to", "target": { "x": 1e10, "y": 0 } })),
            422,
            "invalid_field",
            Some("leader.target"),
        ),
        (
            "PUT",
            "/v1/sessions/1/leader",
            Some(json!({ "mode": "go_to", "target": { "x": 1, "y": 0 }, "speed": 0 })),
            422,
            "invalid_field",
            Some("leader.speed"),
        ),
        (
            "PUT",
            "/v1/sessions/1/leader",
            Some(json!({ "mode": "path", "waypoints": [], "speed": 1 })),
            422,
            "invalid_field",
            Some("leader.waypoints"),
        ),
        (
            "PUT",
            "/v1/sessions/1/leader",
            Some(json!({ "mode": "velocity", "velocity": { "x": 1e10, "y": 0 } })),
            422,
            "invalid_field",
            Some("leader.velocity"),
        ),
        ("PUT", "/v1/sessions/999/leader", Some(json!({ "mode": "hold" })), 404, "session_not_found", Some("id")),
        // Obstacles.
        ("GET", "/v1/sessions/999/obstacles", None, 404, "session_not_found", Some("id")),
        (
            "POST",
            "/v1/sessions/1/obstacles",
            Some(json!({ "type": "circle", "center": { "x": 0, "y": 0 }, "radius": 0 })),
            422,
            "invalid_field",
            Some("obstacle.radius"),
        ),
        (
            "POST",
            "/v1/sessions/1/obstacles",
            Some(json!({ "type": "rectangle", "center": { "x": 0, "y": 0 }, "half_extents": { "x": -1, "y": 1 } })),
            422,
            "invalid_field",
            Some("obstacle.half_extents.x"),
        ),
        (
            "POST",
            "/v1/sessions/1/obstacles",
            Some(json!({ "type": "polygon", "vertices": square })),
            422,
            "invalid_field",
            Some("obstacle.vertices"),
        ),
        (
            "POST",
            "/v1/sessions/1/obstacles",
            Some(json!({ "type": "polyline", "vertices": [{ "x": 0, "y": 0 }] })),
            422,
            "invalid_field",
            Some("obstacle.vertices"),
        ),
        (
            "POST",
            "/v1/sessions/1/obstacles",
            Some(json!({ "id": 1, "type": "circle", "center": { "x": 0, "y": 0 }, "radius": 1 })),
            409,
            "obstacle_exists",
            Some("obstacle.id"),
        ),
        (
            "POST",
            "/v1/sessions/1/obstacles",
            Some(json!({ "type": "circle", "centre": { "x": 0, "y": 0 }, "radius": 1 })),
            400,
            "invalid_json",
            None,
        ),
        ("GET", "/v1/sessions/1/obstacles/77", None, 404, "obstacle_not_found", Some("obstacle_id")),
        ("GET", "/v1/sessions/1/obstacles/x", None, 400, "invalid_field", Some("obstacle_id")),
        (
            "PUT",
            "/v1/sessions/1/obstacles/77",
            Some(json!({ "type": "circle", "center": { "x": 0, "y": 0 }, "radius": 1 })),
            404,
            "obstacle_not_found",
            Some("obstacle_id"),
        ),
        (
            "PUT",
            "/v1/sessions/1/obstacles/1",
            Some(json!({ "id": 2, "type": "circle", "center": { "x": 0, "y": 0 }, "radius": 1 })),
            422,
            "invalid_field",
            Some("obstacle.id"),
        ),
        (
            "PUT",
            "/v1/sessions/1/obstacles/1",
            Some(json!({ "type": "circle", "center": { "x": 0, "y": 0 }, "radius": -2 })),
            422,
            "invalid_field",
            Some("obstacle.radius"),
        ),
        ("DELETE", "/v1/sessions/1/obstacles/77", None, 404, "obstacle_not_found", Some("obstacle_id")),
        (
            "POST",
            "/v1/sessions/1/obstacles/1/move",
            Some(json!({ "by": { "x": "a", "y": 0 } })),
            400,
            "invalid_json",
            Some("by.x"),
        ),
        ("POST", "/v1/sessions/1/obstacles/1/move", Some(json!({})), 400, "invalid_json", None),
        (
            "POST",
            "/v1/sessions/1/obstacles/1/move",
            Some(json!({ "by": { "x": 2e9, "y": 0 } })),
            422,
            "invalid_field",
            None,
        ),
        (
            "POST",
            "/v1/sessions/1/obstacles/77/move",
            Some(json!({ "by": { "x": 1, "y": 0 } })),
            404,
            "obstacle_not_found",
            Some("obstacle_id"),
        ),
        // Fault injection is off by default; the WebSocket route wants an upgrade.
        ("POST", "/v1/sessions/1/fault", None, 403, "fault_injection_disabled", None),
        ("GET", "/v1/sessions/1/ws", None, 426, "websocket_required", None),
        ("GET", "/v1/sessions/999/ws", None, 404, "session_not_found", Some("id")),
    ]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_route_rejects_bad_input_with_a_named_field() {
    let srv = TestServer::start(test_config()).await;
    let id = srv.create(json!({ "preset": "paper-fig6-diamond", "paused": true })).await;
    assert_eq!(id, 1);
    let (s, _) = srv
        .call(
            "POST",
            "/v1/sessions/1/obstacles",
            Some(json!({ "id": 1, "type": "circle", "center": { "x": 50, "y": 50 }, "radius": 1 })),
        )
        .await;
    assert_eq!(s, 201);
    let before = srv.get("/v1/sessions/1/state").await;
    let info_before = srv.get("/v1/sessions/1").await;

    let mut failures = Vec::new();
    for (method, path, body, status, code, field) in cases() {
        let (got_status, got) = match &body {
            Some(Value::String(raw)) => {
                let m = reqwest::Method::from_bytes(method.as_bytes()).unwrap();
                let mut req = srv.http.request(m, srv.url(path)).body(raw.clone());
                if raw.starts_with('{') {
                    req = req.header("content-type", "application/json");
                }
                let r = req.send().await.unwrap();
                let s = r.status().as_u16();
                (s, r.json::<Value>().await.unwrap_or(Value::Null))
            }
            _ => srv.call(method, path, body.clone()).await,
        };
        let ok = got_status == status
            && got["code"] == code
            && field.is_none_or(|f| got["field"] == f)
            && got["message"].as_str().is_some_and(|m| !m.is_empty());
        if !ok {
            failures
                .push(format!("{method} {path} {body:?}: expected {status} {code} {field:?}, got {got_status} {got}"));
        }
        assert!(got_status < 500, "{method} {path}: {got_status} {got}");
    }
    assert!(failures.is_empty(), "{} mismatches:\n{}", failures.len(), failures.join("\n"));

    // Nothing was half-applied: the state, the settings and the obstacles
    // are as they were, and no command was counted as applied.
    let after = srv.get("/v1/sessions/1/state").await;
    assert_eq!(before, after);
    let info_after = srv.get("/v1/sessions/1").await;
    assert_eq!(info_before["rate_hz"], info_after["rate_hz"]);
    assert_eq!(srv.get("/v1/sessions/1/obstacles").await.as_array().unwrap().len(), 1);
    assert_eq!(srv.get("/v1/sessions").await.as_array().unwrap().len(), 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_websocket_message_type_rejects_bad_input() {
    let srv = TestServer::start(test_config()).await;
    let id = srv.create(json!({ "preset": "paper-fig6-diamond", "paused": true })).await;
    let mut ws = srv.ws(&format!("/v1/sessions/{id}/ws")).await;
    ws.next_of("description", Duration::from_secs(5)).await.unwrap();
    let circle = json!({ "type": "circle", "center": { "x": 0, "y": 0 }, "radius": 1 });
    // (message, code, field)
    let cases: Vec<(Value, &str, Option<&str>)> = vec![
        (json!({ "type": "nope", "request_id": 1 }), "invalid_json", None),
        (json!({ "request_id": 2 }), "invalid_json", None),
        (
            json!({ "type": "set_leader", "request_id": 3, "leader": { "mode": "go_to", "target": { "x": 1e12, "y": 0 } } }),
            "invalid_field",
            Some("leader.target"),
        ),
        (json!({ "type": "set_leader", "request_id": 4, "leader": { "mode": "hover" } }), "invalid_json", None),
        (
            json!({ "type": "add_obstacle", "request_id": 5, "obstacle": { "type": "circle", "center": { "x": 0, "y": 0 }, "radius": -1 } }),
            "invalid_field",
            Some("obstacle.radius"),
        ),
        (json!({ "type": "add_obstacle", "request_id": 6 }), "invalid_json", None),
        (
            json!({ "type": "replace_obstacle", "request_id": 7, "id": 77, "obstacle": circle }),
            "obstacle_not_found",
            Some("obstacle_id"),
        ),
        (json!({ "type": "replace_obstacle", "request_id": 8, "id": -1, "obstacle": circle }), "invalid_json", None),
        (
            json!({ "type": "move_obstacle", "request_id": 9, "id": 77, "by": { "x": 1, "y": 0 } }),
            "obstacle_not_found",
            Some("obstacle_id"),
        ),
        (json!({ "type": "move_obstacle", "request_id": 10, "id": 1 }), "invalid_json", None),
        (json!({ "type": "remove_obstacle", "request_id": 11, "id": 77 }), "obstacle_not_found", Some("obstacle_id")),
        (json!({ "type": "pause", "request_id": 12, "now": true }), "invalid_json", None),
        (json!({ "type": "resume", "request_id": 13, "extra": 1 }), "invalid_json", None),
        (json!({ "type": "update", "request_id": 14, "patch": { "rate_hz": 0 } }), "limit_exceeded", Some("rate_hz")),
        (
            json!({ "type": "update", "request_id": 144, "patch": { "real_time_factor": 1e-300 } }),
            "limit_exceeded",
            Some("real_time_factor"),
        ),
        (
            json!({ "type": "update", "request_id": 15, "patch": { "gains": { "k_f": -1 } } }),
            "invalid_field",
            Some("gains.k_f"),
        ),
        (
            json!({ "type": "subscribe", "request_id": 16, "frame_rate_hz": -1 }),
            "limit_exceeded",
            Some("frame_rate_hz"),
        ),
        (json!({ "type": "subscribe", "request_id": 17, "forces": "yes" }), "invalid_json", None),
        (
            json!({ "type": "add_obstacle", "request_id": 18, "obstacle": { "type": "circle", "center": [0, 0], "radius": 1 } }),
            "invalid_json",
            Some("obstacle.center"),
        ),
        (
            json!({ "type": "update", "request_id": 19, "patch": { "gains": [1, 2] } }),
            "invalid_json",
            Some("patch.gains"),
        ),
    ];
    for (msg, code, field) in &cases {
        ws.send(msg.clone()).await;
        let rid = msg["request_id"].clone();
        let r = ws.reply_to(&rid, Duration::from_secs(5)).await;
        assert_eq!(r["type"], "error", "{msg}: {r}");
        assert_eq!(r["code"], *code, "{msg}: {r}");
        if let Some(f) = field {
            assert_eq!(r["field"], *f, "{msg}: {r}");
        }
        assert!(!r["message"].as_str().unwrap().is_empty());
    }
    // Not JSON, and not text: errors without a request id.
    ws.stream.send(tokio_tungstenite::tungstenite::Message::Text("{not json".into())).await.unwrap();
    let r = ws.next_of("error", Duration::from_secs(5)).await.unwrap();
    assert_eq!((r["code"].as_str(), &r["request_id"]), (Some("invalid_json"), &Value::Null));
    ws.stream.send(tokio_tungstenite::tungstenite::Message::Binary(vec![1, 2, 3].into())).await.unwrap();
    let r = ws.next_of("error", Duration::from_secs(5)).await.unwrap();
    assert_eq!(r["code"], "invalid_json");
    // The socket is still good, and nothing was applied.
    ws.send(json!({ "type": "set_leader", "request_id": "ok", "leader": { "mode": "hold" } })).await;
    let ack = ws.reply_to(&json!("ok"), Duration::from_secs(5)).await;
    assert_eq!(ack["type"], "ack", "{ack}");
    assert_eq!(ack["command_seq"], 1, "only the good command was applied");
    assert_eq!(srv.get(&format!("/v1/sessions/{id}/obstacles")).await.as_array().unwrap().len(), 0);
    // A frame rate out of range is refused at the handshake.
    let r = tokio_tungstenite::connect_async(srv.ws_url(&format!("/v1/sessions/{id}/ws?frame_rate_hz=0"))).await;
    match r {
        Err(tokio_tungstenite::tungstenite::Error::Http(resp)) => assert_eq!(resp.status().as_u16(), 422),
        other => panic!("accepted a bad frame rate: {other:?}"),
    }
}

use futures_util::SinkExt;

/// A client that names the largest id does not use up
/// the numbering for everyone after it, and ids stay exact in every JSON
/// reader.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn obstacle_ids_cannot_exhaust_the_numbering() {
    let srv = TestServer::start(test_config()).await;
    let id = srv.create(common::diamond(10.0)).await;
    let path = format!("/v1/sessions/{id}/obstacles");
    let circle = |id: Option<u64>| {
        let mut o = json!({ "type": "circle", "center": { "x": 50, "y": 50 }, "radius": 1 });
        if let Some(id) = id {
            o["id"] = json!(id);
        }
        o
    };
    let (s, v) = srv.call("POST", &path, Some(circle(Some(u64::MAX)))).await;
    assert_eq!((s, v["code"].as_str(), v["field"].as_str()), (422, Some("invalid_field"), Some("obstacle.id")), "{v}");
    let largest = (1u64 << 53) - 1;
    let (s, v) = srv.call("POST", &path, Some(circle(Some(largest)))).await;
    assert_eq!(s, 201, "{v}");
    // The next auto-numbered obstacles still get ids.
    for want in [1, 2] {
        let (s, v) = srv.call("POST", &path, Some(circle(None))).await;
        assert_eq!((s, v["obstacle"]["id"].as_u64()), (201, Some(want)), "{v}");
    }
    // In a spec too.
    let mut spec = common::diamond(10.0);
    spec["obstacles"] = json!([circle(Some(u64::MAX))]);
    let (s, v) = srv.call("POST", "/v1/sessions", Some(spec)).await;
    assert_eq!((s, v["code"].as_str()), (422, Some("invalid_field")), "{v}");
    assert!(v["field"].as_str().unwrap().starts_with("obstacles[0]"), "{v}");
}

/// A body is exactly one JSON object; trailing data
/// after it is refused, not ignored.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn trailing_data_after_a_body_is_refused() {
    let srv = TestServer::start(test_config()).await;
    for body in [
        r#"{"preset":"paper-fig6-diamond"}xyz"#,
        r#"{"preset":"paper-fig6-diamond"}{}"#,
        r#"{"preset":"paper-fig6-diamond"} 1"#,
    ] {
        let r = srv
            .http
            .post(srv.url("/v1/sessions"))
            .header("content-type", "application/json")
            .body(body)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 400, "{body}");
        let v: Value = r.json().await.unwrap();
        assert_eq!(v["code"], "invalid_json", "{body}: {v}");
    }
    // Whitespace after it is fine.
    let r = srv
        .http
        .post(srv.url("/v1/sessions"))
        .header("content-type", "application/json")
        .body("{\"preset\":\"paper-fig6-diamond\"}\n")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 201);
    assert_eq!(srv.get("/v1/sessions").await.as_array().unwrap().len(), 1, "only the good body made a session");
}

/// JSON Schema counts `3.0` as an integer, so a client (or a fuzzer) that
/// writes integers as floats is understood: ids, steps and seeds written
/// `7.0` are taken as `7`; `7.5` is still refused.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn integers_written_as_floats_are_integers() {
    let srv = TestServer::start(test_config()).await;
    let (s, v) = srv
        .call("POST", "/v1/sessions", Some(json!({ "preset": "paper-fig6-diamond", "seed": 3.0, "paused": true })))
        .await;
    assert_eq!(s, 201, "{v}");
    let id = v["id"].as_u64().unwrap();
    let (s, v) = srv
        .call(
            "POST",
            &format!("/v1/sessions/{id}/obstacles"),
            Some(json!({ "id": 40.0, "type": "circle", "center": { "x": 50, "y": 50 }, "radius": 1 })),
        )
        .await;
    assert_eq!((s, v["obstacle"]["id"].as_u64()), (201, Some(40)), "{v}");
    let (s, v) = srv.call("POST", &format!("/v1/sessions/{id}/advance"), Some(json!({ "steps": 5.0 }))).await;
    assert_eq!((s, v["steps"].as_u64()), (200, Some(5)), "{v}");
    let (s, v) = srv.call("POST", &format!("/v1/sessions/{id}/advance"), Some(json!({ "steps": 5.5 }))).await;
    assert_eq!((s, v["code"].as_str(), v["field"].as_str()), (400, Some("invalid_json"), Some("steps")), "{v}");
}

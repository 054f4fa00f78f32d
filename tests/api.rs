//! The contracts in `api/` against the server: the checked-in files are what
//! the code generates, every documented route is served, every example is
//! accepted, and what the server sends validates against the schemas.

mod common;

use std::time::Duration;

use common::{test_config, TestServer};
use formation_server::http::apidoc;
use serde_json::{json, Value};

fn api_dir() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("api")
}

fn files_under(dir: &std::path::Path, prefix: &str, out: &mut Vec<String>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let e = e.unwrap();
        let name = format!("{prefix}{}", e.file_name().to_string_lossy());
        if e.file_type().unwrap().is_dir() {
            files_under(&e.path(), &format!("{name}/"), out);
        } else {
            out.push(name);
        }
    }
}

#[test]
fn checked_in_contracts_match_the_code() {
    let generated = apidoc::files();
    let mut on_disk = Vec::new();
    files_under(&api_dir(), "", &mut on_disk);
    on_disk.sort();
    let mut names: Vec<String> = generated.iter().map(|(n, _)| n.clone()).collect();
    names.sort();
    assert_eq!(
        on_disk, names,
        "api/ holds files the code does not generate, or lacks some; run `cargo run -- write-api`"
    );
    for (name, text) in generated {
        let path = api_dir().join(&name);
        let on_disk = std::fs::read_to_string(&path).unwrap_or_default();
        assert!(
            on_disk == text,
            "api/{name} is out of date with the wire types; run `cargo run -- write-api` and commit the result"
        );
    }
}

/// A validator for one schema of the OpenAPI document, with the document's
/// components in reach of its `$ref`s.
fn validator(doc: &Value, schema: &Value) -> jsonschema::Validator {
    let root = json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "allOf": [schema],
        "components": doc["components"],
    });
    jsonschema::validator_for(&root).unwrap_or_else(|e| panic!("bad schema {schema}: {e}"))
}

fn check(v: &jsonschema::Validator, instance: &Value, what: &str) {
    let errors: Vec<String> = v.iter_errors(instance).map(|e| format!("{} at {}", e, e.instance_path)).collect();
    assert!(errors.is_empty(), "{what} does not match its schema:\n{}\n{instance}", errors.join("\n"));
}

fn concrete(path: &str, id: u64, recording: &str) -> String {
    let name = if path.starts_with("/v1/recordings/") { recording } else { "paper-fig6-diamond" };
    path.replace("{id}", &id.to_string())
        .replace("{obstacle_id}", "1")
        .replace("{vehicle}", "0")
        .replace("{name}", name)
}

/// Starts a small experiment and waits for it to be done; its id.
async fn small_experiment(srv: &TestServer) -> u64 {
    let req = json!({ "base": { "preset": "paper-fig6-diamond" }, "seeds": 2, "until": 1 });
    let (status, info) = srv.call("POST", "/v1/experiments", Some(req)).await;
    assert_eq!(status, 201, "{info}");
    let id = info["id"].as_u64().unwrap();
    common::eventually("the small experiment to be done", Duration::from_secs(20), || async {
        (srv.get(&format!("/v1/experiments/{id}")).await["status"] == "done").then_some(id)
    })
    .await
}

/// Ends a session and waits for its recording to be finished; its name.
async fn finished_recording(srv: &TestServer) -> String {
    let id = srv.create(json!({ "preset": "paper-fig6-diamond" })).await;
    let info = srv.get(&format!("/v1/sessions/{id}")).await;
    let file = info["recording"]["file"].as_str().unwrap().to_string();
    srv.call("DELETE", &format!("/v1/sessions/{id}"), None).await;
    common::eventually(&format!("{file} finished"), Duration::from_secs(4), || async {
        let list = srv.get("/v1/recordings").await;
        list.as_array().unwrap().iter().any(|r| r["name"] == file.as_str() && r["state"] == "finished").then_some(())
    })
    .await;
    file
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_documented_route_is_served_as_documented() {
    let doc: Value = serde_json::from_str(&std::fs::read_to_string(api_dir().join("openapi.json")).unwrap()).unwrap();
    assert_eq!(doc["openapi"], "3.1.0");
    let srv = TestServer::start(common::test_config()).await;
    let error_schema = validator(&doc, &json!({ "$ref": "#/components/schemas/ErrorBody" }));

    // Each route runs on a fresh paused session with obstacle 1, so that the
    // examples apply in any order.
    let mut documented = 0;
    for (path, ops) in doc["paths"].as_object().unwrap() {
        for (method, op) in ops.as_object().unwrap() {
            documented += 1;
            let method = method.to_uppercase();
            let method = method.as_str();
            let id = srv.create(json!({ "preset": "paper-fig6-diamond", "paused": true })).await;
            let (s, _) = srv
                .call(
                    "POST",
                    &format!("/v1/sessions/{id}/obstacles"),
                    Some(json!({ "id": 1, "type": "circle", "center": { "x": 60, "y": 60 }, "radius": 1 })),
                )
                .await;
            assert_eq!(s, 201);
            let recording =
                if path.starts_with("/v1/recordings/") { finished_recording(&srv).await } else { String::new() };
            let mut url = concrete(path, id, &recording);
            if path.starts_with("/v1/experiments/{id}") {
                // A small experiment of its own, done.
                let id = small_experiment(&srv).await;
                url = path.replace("{id}", &id.to_string()).replace("{run}", "0");
            }
            let body = op["requestBody"]["content"]["application/json"]["example"].clone();
            let body = (!body.is_null()).then_some(body);
            let mut ok: u16 =
                op["responses"].as_object().unwrap().keys().map(|k| k.parse::<u16>().unwrap()).min().unwrap();
            if method == "DELETE" && path == "/v1/experiments/{id}" {
                // Done: removed (202 is for one still running).
                ok = 204;
            }
            if ok == 101 && path.ends_with("/foxglove") {
                // Foxglove's: a real handshake with its subprotocol.
                let mut ws = srv.foxglove(&url).await.unwrap();
                let d = ws.next_json(Duration::from_secs(5)).await.unwrap();
                assert_eq!(d["op"], "serverInfo");
                continue;
            }
            if ok == 101 && path.starts_with("/v1/experiments/") {
                // The progress of a finished experiment: its last word.
                let mut ws = srv.ws(&url).await;
                let d = ws.next_json(Duration::from_secs(5)).await.unwrap();
                assert_eq!(
                    (d["type"].as_str(), d["experiment"]["status"].as_str()),
                    (Some("done"), Some("done")),
                    "{d}"
                );
                continue;
            }
            if ok == 101 {
                // Ours: a real handshake.
                let mut ws = srv.ws(&url).await;
                let d = ws.next_json(Duration::from_secs(5)).await.unwrap();
                assert_eq!(d["type"], "description");
                continue;
            }
            if path.ends_with("/fault") {
                // Off in this server: the documented 403.
                let (s, v) = srv.call(method, &url, None).await;
                assert_eq!(s, 403);
                check(&error_schema, &v, "fault error");
                continue;
            }
            if path == "/v1/recordings/{name}" && method == "GET" {
                let r = srv.http.get(srv.url(&url)).send().await.unwrap();
                assert_eq!(r.status().as_u16(), ok);
                assert_eq!(r.headers()["content-type"], "application/octet-stream");
                let bytes = r.bytes().await.unwrap();
                assert!(bytes.starts_with(b"\x89MCAP0\r\n"), "a download is the MCAP file");
                continue;
            }
            let (status, value) = srv.call(method, &url, body.clone()).await;
            assert_eq!(status, ok, "{method} {url} {body:?}: {value}");
            if let Some(schema) = op["responses"][ok.to_string()]["content"]["application/json"].get("schema") {
                check(&validator(&doc, schema), &value, &format!("{method} {path}"));
            }
            // Every documented error status comes with the error body.
            for (code, r) in op["responses"].as_object().unwrap() {
                if code.starts_with('4') || code.starts_with('5') {
                    assert_eq!(
                        r["content"]["application/json"]["schema"]["$ref"], "#/components/schemas/ErrorBody",
                        "{method} {path} {code}"
                    );
                }
            }
            // And the request schema accepts the example.
            if let (Some(b), Some(schema)) = (&body, op["requestBody"]["content"]["application/json"].get("schema")) {
                check(&validator(&doc, schema), b, &format!("example of {method} {path}"));
            }
        }
    }
    assert_eq!(documented, apidoc::ROUTES.len());
    // A documented error, validated too.
    let (s, v) = srv.call("GET", "/v1/sessions/999999", None).await;
    assert_eq!(s, 404);
    check(&error_schema, &v, "404 body");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn websocket_messages_match_their_schemas() {
    let read = |name: &str| -> Value {
        serde_json::from_str(&std::fs::read_to_string(api_dir().join("ws").join(name)).unwrap()).unwrap()
    };
    let server_schema = jsonschema::validator_for(&read("server-message.schema.json")).unwrap();
    let client_schema = jsonschema::validator_for(&read("client-message.schema.json")).unwrap();
    let srv = TestServer::start(test_config()).await;
    let id = srv.create(json!({ "preset": "paper-fig9-corner", "rate_hz": 50, "real_time_factor": 4 })).await;
    let mut ws = srv.ws(&format!("/v1/sessions/{id}/ws?forces=true&frame_rate_hz=50")).await;
    let commands = vec![
        json!({ "type": "subscribe", "request_id": 1, "frame_rate_hz": 20, "forces": true }),
        json!({ "type": "set_leader", "request_id": 2, "leader": { "mode": "velocity", "velocity": { "x": 0.5, "y": 0 } } }),
        json!({ "type": "set_leader", "request_id": 3, "leader": { "mode": "path", "waypoints": [{ "x": 0, "y": 0 }, { "x": 10, "y": 0 }], "speed": 1, "looping": true } }),
        json!({ "type": "add_obstacle", "request_id": "a", "obstacle": { "type": "polygon", "vertices": [{ "x": 0, "y": 90 }, { "x": 4, "y": 90 }, { "x": 2, "y": 93 }] } }),
        json!({ "type": "replace_obstacle", "request_id": "b", "id": 1, "obstacle": { "type": "rectangle", "center": { "x": 0, "y": 0 }, "half_extents": { "x": 1, "y": 1 }, "angle": 0.3 } }),
        json!({ "type": "move_obstacle", "request_id": "c", "id": 1, "by": { "x": 0.5, "y": 0 } }),
        json!({ "type": "remove_obstacle", "request_id": "d", "id": 1 }),
        json!({ "type": "update", "request_id": "e", "patch": { "gains": { "k_vl": 0.02 }, "leader_limits": { "max_speed": 2 } } }),
        json!({ "type": "pause", "request_id": "f" }),
        json!({ "type": "resume", "request_id": "g" }),
        json!({ "type": "move_obstacle", "request_id": "h", "id": 999, "by": { "x": 0.5, "y": 0 } }),
    ];
    for c in &commands {
        let errors: Vec<String> = client_schema.iter_errors(c).map(|e| e.to_string()).collect();
        assert!(errors.is_empty(), "{c}: {errors:?}");
        let own =
            jsonschema::validator_for(&read(&format!("client/{}.schema.json", c["type"].as_str().unwrap()))).unwrap();
        assert!(own.is_valid(c), "{c} fails its own type's schema");
        let other = if c["type"] == "pause" { "resume" } else { "pause" };
        let wrong = jsonschema::validator_for(&read(&format!("client/{other}.schema.json"))).unwrap();
        assert!(!wrong.is_valid(c), "{c} passes the {other} schema");
        ws.send(c.clone()).await;
    }
    let mut seen = std::collections::BTreeSet::new();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(5);
    while tokio::time::Instant::now() < deadline && seen.len() < 5 {
        let Some(m) = ws.next_json(Duration::from_secs(5)).await else { break };
        let errors: Vec<String> =
            server_schema.iter_errors(&m).map(|e| format!("{e} at {}", e.instance_path)).collect();
        assert!(errors.is_empty(), "{m}: {errors:?}");
        // And against the schema of its own type alone.
        let own =
            jsonschema::validator_for(&read(&format!("server/{}.schema.json", m["type"].as_str().unwrap()))).unwrap();
        assert!(own.is_valid(&m), "{m} fails its own type's schema");
        seen.insert(m["type"].as_str().unwrap().to_string());
    }
    assert_eq!(seen.into_iter().collect::<Vec<_>>(), ["ack", "description", "error", "event", "state"]);
    // Bad messages are rejected by the schema as well as by the server.
    for bad in [json!({ "type": "set_leader" }), json!({ "type": "pause", "x": 1 }), json!({ "type": "fly" })] {
        assert!(!client_schema.is_valid(&bad), "{bad}");
    }
}

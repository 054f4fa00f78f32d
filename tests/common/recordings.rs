//! What the recording tests share: the readers (PyPI and npm `mcap`), the
//! rules of Foxglove's schema reader, and waits for a recording's state.

use std::path::{Path, PathBuf};
use std::time::Duration;

use formation_server::sinks::recorder::RecorderConfig;
use serde_json::Value;

use super::TestServer;

/// The tests here each run a busy server; one at a time, so that their
/// writers do not starve one another on a two-core machine.
pub static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

pub fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// The recorder's defaults, but with writers that keep a share of a busy
/// machine (`low`, not `idle`): these tests count what was recorded, and the
/// machine that runs them may be busy with other things.
pub fn writers_that_keep_up() -> RecorderConfig {
    RecorderConfig { priority: formation_server::sinks::recorder::WriterPriority::Low, ..Default::default() }
}

/// The files in a recordings folder, but the server's `.lock`.
pub fn recordings(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> =
        std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).filter(|p| !p.ends_with(".lock")).collect();
    v.sort();
    v
}

/// The summary printed by `tests/readers/read_mcap.py`.
pub fn python_summary(file: &Path) -> Value {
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
pub fn player_schema_problems(schema: &Value, path: &str, out: &mut Vec<String>) {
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

/// The summary printed by `tests/readers/read_mcap.cjs` (@mcap/core, and
/// Foxglove's JSON Schemas from @foxglove/schemas).
pub fn node_summary(file: &Path) -> Value {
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

/// Waits (up to 10 s) until the session's recording has failed; returns the
/// session's status.
pub async fn recording_failed(srv: &TestServer, id: u64) -> Value {
    super::eventually("the recording failed", Duration::from_secs(10), || async {
        let info = srv.get(&format!("/v1/sessions/{id}")).await;
        (info["recording"]["state"] == "failed").then_some(info)
    })
    .await
}

/// Ends a session and waits until its recording is listed as finished.
pub async fn finish(srv: &TestServer, id: u64) -> Value {
    let file = srv.get(&format!("/v1/sessions/{id}")).await["recording"]["file"].as_str().unwrap().to_string();
    assert_eq!(srv.call("DELETE", &format!("/v1/sessions/{id}"), None).await.0, 204);
    super::eventually(&format!("{file} finished"), Duration::from_secs(5), || async {
        let list = srv.get("/v1/recordings").await;
        list.as_array().unwrap().iter().find(|r| r["name"] == file.as_str() && r["state"] == "finished").cloned()
    })
    .await
}

/// A counter's value in the server's `/metrics`.
pub async fn metric(srv: &TestServer, name: &str) -> u64 {
    let text = srv.http.get(srv.url("/metrics")).send().await.unwrap().text().await.unwrap();
    let line = text
        .lines()
        .find_map(|l| l.strip_prefix(name).and_then(|r| r.strip_prefix(' ')))
        .unwrap_or_else(|| panic!("{name} not in /metrics"));
    line.trim().parse().unwrap()
}

/// Waits until a counter in `/metrics` reaches `want`, for up to 10 s (the
/// pruner counts a deletion just after it makes it).
pub async fn metric_reaches(srv: &TestServer, name: &str, want: u64) {
    let got = super::eventually(&format!("{name} reaches {want}"), Duration::from_secs(10), || async {
        let got = metric(srv, name).await;
        (got >= want).then_some(got)
    })
    .await;
    assert_eq!(got, want, "{name}");
}

/// Waits until `done` holds, for up to 10 s.
pub async fn eventually(what: &str, mut done: impl FnMut() -> bool) {
    super::eventually(what, Duration::from_secs(10), || std::future::ready(done().then_some(()))).await
}

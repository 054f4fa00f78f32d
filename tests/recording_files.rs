//! The recordings folder: listing, downloads by range, deletion, parts by
//! size and by time, the budget, and what a `kill -9` loses.

// The serialising lock is held across awaits on purpose: it is what makes
// these tests take turns.
#![allow(clippy::await_holding_lock)]

mod common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use common::recordings::*;
use common::{temp_dir, TestServer};
use formation_server::sinks::recorder::RecorderConfig;
use formation_server::Config;
use serde_json::{json, Value};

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

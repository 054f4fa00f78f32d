//! Recordings on a machine that something else keeps
//! busy. The real binary, recorded sessions, and CPU hogs in this process
//! (one more than the cores): with the writers at `SCHED_IDLE` the hogs starve them,
//! so the recordings thin out; every state skipped is told in the file,
//! and `replay --fill` gives the complete recording back. With the default
//! writers no recording fails. SIGTERM ends the server within its 10 s.
//! Alone in its own test binary: it keeps every core busy for seconds.

mod common;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use common::{spawn_server, Spawned};
use formation_server::sinks::recorder::replay::Recording;
use serde_json::{json, Value};

/// The two tests take turns: each keeps every core busy.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn start(dir: &Path, priority: &str) -> Spawned {
    // Every state recorded (50 Hz of 50 Hz sessions): five times what the
    // 32 states a recording may have waiting take in a second, so that
    // writers that get no CPU are sure to skip some.
    let args = [
        std::ffi::OsStr::new("--session-creates-per-second"),
        "1000".as_ref(),
        "--record-rate-hz".as_ref(),
        "50".as_ref(),
        "--recorder-priority".as_ref(),
        priority.as_ref(),
        "--recordings-dir".as_ref(),
        dir.as_os_str(),
    ];
    spawn_server(args)
}

/// Busy threads on every core until dropped.
struct Hogs(Arc<AtomicBool>, Vec<std::thread::JoinHandle<()>>);

fn hogs() -> Hogs {
    let stop = Arc::new(AtomicBool::new(false));
    // One more than the cores, so that no core is ever left idle.
    let n = std::thread::available_parallelism().map_or(2, |n| n.get()) + 1;
    let threads = (0..n)
        .map(|_| {
            let stop = stop.clone();
            std::thread::spawn(move || {
                let mut x = 0u64;
                while !stop.load(Ordering::Relaxed) {
                    x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
                }
            })
        })
        .collect();
    Hogs(stop, threads)
}

impl Drop for Hogs {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
        for t in self.1.drain(..) {
            let _ = t.join();
        }
    }
}

async fn sessions(http: &reqwest::Client, base: &str, n: usize) -> Vec<u64> {
    let mut ids = Vec::new();
    for _ in 0..n {
        let spec = json!({ "preset": "paper-fig10-passage", "rate_hz": 50, "record": true });
        let r: Value = http.post(format!("{base}/v1/sessions")).json(&spec).send().await.unwrap().json().await.unwrap();
        ids.push(r["id"].as_u64().unwrap_or_else(|| panic!("{r}")));
    }
    ids
}

async fn statuses(http: &reqwest::Client, base: &str, ids: &[u64]) -> Vec<Value> {
    let mut out = Vec::new();
    for id in ids {
        out.push(http.get(format!("{base}/v1/sessions/{id}")).send().await.unwrap().json().await.unwrap());
    }
    out
}

/// SIGTERM; how long the server took to exit, and whether it exited 0.
fn terminate(mut s: Spawned) -> (Duration, bool) {
    let t = Instant::now();
    formation_server::os::terminate(s.process.id()).unwrap();
    let status = common::eventually_blocking("the server exits after SIGTERM", Duration::from_secs(30), || {
        s.process.try_wait().unwrap()
    });
    (t.elapsed(), status.success())
}

fn mcap_files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    v.sort();
    v
}

fn temp(what: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("formation-busy-{}-{what}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn starved_writers_mark_every_gap_and_filling_restores_every_state() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = temp("idle");
    let srv = start(&dir, "idle");
    let http = reqwest::Client::new();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let ids = rt.block_on(sessions(&http, &srv.base, 10));
    let dropped: u64 = {
        let _hogs = hogs();
        std::thread::sleep(Duration::from_secs(4));
        let st = rt.block_on(statuses(&http, &srv.base, &ids));
        assert!(st.iter().all(|s| s["recording"]["state"] == "recording"), "a recording stopped: {st:?}");
        st.iter().map(|s| s["recording"]["dropped_states"].as_u64().unwrap()).sum()
    };
    assert!(dropped > 0, "the hogs did not starve the idle-priority writers; nothing was skipped");
    // The hogs gone, the writers catch up; SIGTERM finishes every file.
    std::thread::sleep(Duration::from_secs(1));
    let (took, ok) = terminate(srv);
    assert!(ok, "the server did not exit cleanly");
    assert!(took <= Duration::from_secs(10), "SIGTERM took {took:?}");
    let files = mcap_files(&dir);
    assert_eq!(files.len(), ids.len(), "{files:?}");
    let (mut told, mut filled) = (0, 0);
    for f in &files {
        let bytes = std::fs::read(f).unwrap();
        let rec = Recording::read(&bytes).unwrap();
        told += rec.gaps.iter().map(|g| g.states).sum::<u64>();
        let (complete, out) = rec.fill(&bytes).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        filled += out.states;
        // Every tick recorded: all of them there now, each as the session
        // computed it.
        let again = Recording::read(&complete).unwrap();
        let last = *again.states.keys().next_back().unwrap();
        let want: Vec<u64> = (1..=last).collect();
        assert_eq!(again.states.keys().copied().collect::<Vec<_>>(), want, "{}", f.display());
        assert_eq!(again.replay().unwrap().first_mismatch, None);
    }
    assert!(told >= dropped, "the files tell of {told} skipped states; {dropped} had been dropped before the end");
    assert_eq!(filled, told);
    println!(
        "{dropped} states dropped under the hogs, {told} told in the files, {filled} filled; SIGTERM took {took:?}"
    );
}

#[test]
fn default_writers_keep_recording_next_to_cpu_hogs() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = temp("low");
    let srv = start(&dir, "low");
    let http = reqwest::Client::new();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let ids = rt.block_on(sessions(&http, &srv.base, 10));
    let st = {
        let _hogs = hogs();
        std::thread::sleep(Duration::from_secs(4));
        rt.block_on(statuses(&http, &srv.base, &ids))
    };
    let dropped: u64 = st.iter().map(|s| s["recording"]["dropped_states"].as_u64().unwrap()).sum();
    let states: u64 = st.iter().map(|s| s["recording"]["states"].as_u64().unwrap()).sum();
    assert!(st.iter().all(|s| s["recording"]["state"] == "recording"), "a recording stopped: {st:?}");
    assert!(states > 0);
    let (took, ok) = terminate(srv);
    assert!(ok && took <= Duration::from_secs(10), "SIGTERM took {took:?}");
    for f in mcap_files(&dir) {
        let bytes = std::fs::read(&f).unwrap();
        let rec = Recording::read(&bytes).unwrap();
        assert_eq!(rec.replay().unwrap().first_mismatch, None);
    }
    println!("{states} states recorded, {dropped} dropped, next to the hogs; SIGTERM took {took:?}");
}

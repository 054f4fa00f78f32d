//! `formation-load`: the service under load. N sessions of M vehicles at R
//! Hz, one WebSocket viewer each at V Hz that also steers its leader now and
//! then; reports tick lateness (from the server's histogram), frames
//! delivered against expected, command-to-state latency, and the CPU and
//! memory of the server and of itself.
//!
//!     formation-load --sessions 1000 --vehicles 12 --rate-hz 50 --viewer-hz 25
//!
//! Without `--url` it starts `formation-server` (beside its own binary) on
//! an ephemeral port and stops it at the end. With `--cluster N` it starts
//! `nats-server` and N nodes instead, creates the sessions through all of
//! them, and connects each viewer through the node that runs its session
//! (`--via local`), through another one (`--via remote`), or round the
//! nodes (`--via any`); `--url` takes several nodes' URLs, comma-separated.

use std::io::BufRead;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use clap::Parser;
use formation_core::rng::SplitMix64;
use formation_server::wire::spec_to_wire;
use futures_util::{SinkExt, StreamExt};
use serde_json::{json, Value};
use tokio_tungstenite::tungstenite::Message;

#[derive(Parser, Debug, Clone)]
#[command(name = "formation-load", about = "Load the formation server and measure it")]
struct Args {
    /// Sessions to run.
    #[arg(long, default_value_t = 1000)]
    sessions: usize,
    /// Vehicles per session (a circle formation).
    #[arg(long, default_value_t = 12)]
    vehicles: usize,
    /// Step rate of each session, Hz (real time).
    #[arg(long, default_value_t = 50.0)]
    rate_hz: f64,
    /// Frame rate of each session's viewer, Hz.
    #[arg(long, default_value_t = 25.0)]
    viewer_hz: f64,
    /// Seconds measured.
    #[arg(long, default_value_t = 30.0)]
    duration: f64,
    /// Seconds run before measuring.
    #[arg(long, default_value_t = 5.0)]
    warmup: f64,
    /// Seconds between leader commands of each viewer.
    #[arg(long, default_value_t = 2.0)]
    command_interval: f64,
    /// An already running server (http://host:port), or several nodes of a
    /// cluster, comma-separated; otherwise one is started.
    #[arg(long)]
    url: Option<String>,
    /// Start NATS and this many cluster nodes instead of one server.
    #[arg(long)]
    cluster: Option<usize>,
    /// The nats-server binary for `--cluster`.
    #[arg(long, default_value = "nats-server")]
    nats_server: PathBuf,
    /// Which node each viewer connects through: `local` (the one that runs
    /// its session), `remote` (another one) or `any` (round the nodes).
    #[arg(long, default_value = "any", value_parser = ["any", "local", "remote"])]
    via: String,
    /// The server binary to start [default: formation-server beside this one].
    #[arg(long)]
    server_bin: Option<PathBuf>,
    /// Worker threads of this tool's runtime.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Also write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Record every session to MCAP (in a temporary folder) while measuring.
    #[arg(long)]
    record: bool,
    /// Keep the recordings (with `--record`) instead of removing them at the end.
    #[arg(long)]
    keep_recordings: bool,
    /// Run the sessions without viewers (and so without commands): the cost
    /// of ticking, and of recording with `--record`, alone.
    #[arg(long)]
    no_viewers: bool,
    /// The viewers' protocol: `ours` (`/ws`, state frames) or `foxglove`
    /// (`/foxglove`, commands as goal poses published on
    /// `/move_base_simple/goal`).
    #[arg(long, default_value = "ours", value_parser = ["ours", "foxglove"])]
    protocol: String,
    /// With `--protocol ours`: how the viewers ask for state frames,
    /// `json` (text) or `binary` (api/ws/state-frame-binary.md).
    #[arg(long, default_value = "json", value_parser = ["json", "binary"])]
    encoding: String,
    /// Run this tool's threads at this nice value (0 to 19; the server it
    /// starts keeps the caller's), so that on a machine it shares with the
    /// server it takes the cores the server leaves rather than preempting
    /// its ticks. Frames and acks then wait for the tool too, which shows
    /// in the command-to-state latency.
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(i32).range(0..=19))]
    nice: i32,
    /// With `--record`: the server's `--recording-compression` (zstd, lz4 or none).
    #[arg(long, default_value = "zstd", value_parser = ["zstd", "lz4", "none"])]
    recording_compression: String,
    /// With `--protocol foxglove`: the topics each client subscribes to,
    /// comma-separated, or `all`. The default is what the layout in
    /// clients/foxglove subscribes to (3D: /scene and /tf; Plot: /metrics;
    /// Log: /events/log), and /events, which the tool times commands by.
    #[arg(long, default_value = "/scene,/tf,/metrics,/events/log,/events")]
    foxglove_topics: String,
}

/// What the viewers count, shared.
#[derive(Default)]
struct Counts {
    measuring: AtomicBool,
    frames: AtomicU64,
    /// Bytes of the messages that carry states (all of a state's channels on Foxglove's).
    state_bytes: AtomicU64,
    acks: AtomicU64,
    errors: AtomicU64,
    disconnects: AtomicU64,
    latencies_ms: Mutex<Vec<f64>>,
    /// From a command's send to its ack: the round trip alone.
    ack_latencies_ms: Mutex<Vec<f64>>,
}

fn session_spec(vehicles: usize, rate_hz: f64, seed: u64) -> Value {
    let spec = formation_core::presets::load_circle(vehicles, rate_hz, seed);
    let mut wire = serde_json::to_value(spec_to_wire(&spec)).expect("specs serialise");
    wire["name"] = json!(format!("load {seed}"));
    wire
}

/// What the recordings kept and what they had to drop, summed over the
/// sessions.
#[derive(Default)]
struct RecordingTotals {
    messages: u64,
    states: u64,
    dropped: u64,
    failed: u64,
}

impl RecordingTotals {
    fn since(&self, before: &RecordingTotals) -> RecordingTotals {
        RecordingTotals {
            messages: self.messages - before.messages.min(self.messages),
            states: self.states - before.states.min(self.states),
            dropped: self.dropped - before.dropped.min(self.dropped),
            failed: self.failed - before.failed.min(self.failed),
        }
    }

    fn report(&self) -> Value {
        json!({
            "messages_written": self.messages,
            "states_written": self.states,
            "states_dropped": self.dropped,
            "states_dropped_percent": 100.0 * self.dropped as f64 / (self.states + self.dropped).max(1) as f64,
            "recordings_failed": self.failed,
        })
    }
}

/// The writers report what reached the file once a second, when they close
/// a chunk; the counts lag by up to that.
async fn recording_totals(http: &reqwest::Client, base: &str) -> Result<RecordingTotals, String> {
    let sessions: Value = http
        .get(format!("{base}/v1/sessions"))
        .send()
        .await
        .map_err(|e| e.to_string())?
        .json()
        .await
        .map_err(|e| e.to_string())?;
    let mut t = RecordingTotals::default();
    for s in sessions.as_array().into_iter().flatten() {
        let r = &s["recording"];
        t.messages += r["messages"].as_u64().unwrap_or(0);
        t.states += r["states"].as_u64().unwrap_or(0);
        t.dropped += r["dropped_states"].as_u64().unwrap_or(0);
        t.failed += u64::from(r["state"] == "failed");
    }
    Ok(t)
}

/// `(upper bound, cumulative count)` of a histogram in Prometheus text.
fn histogram(text: &str, name: &str) -> Vec<(f64, u64)> {
    let prefix = format!("{name}_bucket{{le=\"");
    text.lines()
        .filter_map(|l| {
            let rest = l.strip_prefix(&prefix)?;
            let (le, count) = rest.split_once("\"} ")?;
            let le = if le == "+Inf" { f64::INFINITY } else { le.parse().ok()? };
            Some((le, count.trim().parse().ok()?))
        })
        .collect()
}

fn counter(text: &str, name: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(name).and_then(|r| r.strip_prefix(' ')).and_then(|v| v.trim().parse().ok()))
        .unwrap_or(0.0)
}

/// A quantile from the difference of two cumulative histograms, linear
/// within the bucket.
fn quantile(before: &[(f64, u64)], after: &[(f64, u64)], q: f64) -> f64 {
    let delta: Vec<(f64, u64)> = after.iter().zip(before).map(|(a, b)| (a.0, a.1 - b.1)).collect();
    let total = delta.last().map_or(0, |d| d.1);
    if total == 0 {
        return 0.0;
    }
    let rank = q * total as f64;
    let mut lower = (0.0, 0u64);
    for &(le, cum) in &delta {
        if cum as f64 >= rank {
            if le.is_infinite() {
                return lower.0;
            }
            let span = (cum - lower.1) as f64;
            let frac = if span > 0.0 { (rank - lower.1 as f64) / span } else { 1.0 };
            return lower.0 + frac * (le - lower.0);
        }
        lower = (le, cum);
    }
    lower.0
}

/// The upper bound of the highest bucket that gained a count.
fn max_bucket(before: &[(f64, u64)], after: &[(f64, u64)]) -> f64 {
    let mut prev_a = 0;
    let mut prev_b = 0;
    let mut top = 0.0;
    for (a, b) in after.iter().zip(before) {
        if (a.1 - prev_a) > (b.1 - prev_b) {
            top = a.0;
        }
        prev_a = a.1;
        prev_b = b.1;
    }
    top
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1;
    sorted[i]
}

/// CPU seconds (user + system) and resident bytes of a process.
fn proc_usage(pid: &str) -> Option<(f64, u64)> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let after = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = after.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    let hz = formation_server::os::clock_ticks_per_second();
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let rss_kb: u64 =
        status.lines().find_map(|l| l.strip_prefix("VmRSS:"))?.trim().trim_end_matches("kB").trim().parse().ok()?;
    Some((ticks / hz, rss_kb * 1024))
}

/// The bytes of the files in `dir` and the folders in it.
fn folder_bytes(dir: &std::path::Path) -> u64 {
    std::fs::read_dir(dir)
        .map(|d| {
            d.flatten()
                .map(|e| match e.metadata() {
                    Ok(m) if m.is_dir() => folder_bytes(&e.path()),
                    Ok(m) => m.len(),
                    Err(_) => 0,
                })
                .sum()
        })
        .unwrap_or(0)
}

/// Where a started server records, with `--record`.
fn recordings_dir() -> PathBuf {
    std::env::temp_dir().join(format!("formation-load-{}", std::process::id()))
}

/// Starts a server; `node` names a cluster node, which records into a
/// folder of its own.
fn start_server(args: &Args, extra: &[String], node: Option<&str>) -> Result<(Child, String), String> {
    let bin = args
        .server_bin
        .clone()
        .unwrap_or_else(|| std::env::current_exe().expect("own path").with_file_name("formation-server"));
    let mut child = Command::new(&bin)
        .args(["--listen", "127.0.0.1:0", "--no-demo", "true"])
        .args(["--max-sessions", &(args.sessions + 16).to_string()])
        .args(["--max-vehicles", &args.vehicles.max(1).to_string()])
        // Every viewer connects from this machine's one address.
        .args(["--max-connections", &(2 * args.sessions + 256).to_string()])
        .args(["--max-connections-per-address", &(2 * args.sessions + 256).to_string()])
        .args(["--session-creates-per-second", "1000000"])
        .args(if args.record {
            vec![
                "--recordings-dir".to_string(),
                node.map_or_else(recordings_dir, |n| recordings_dir().join(n)).display().to_string(),
                "--recording-compression".to_string(),
                args.recording_compression.clone(),
            ]
        } else {
            vec!["--no-record".to_string(), "true".to_string()]
        })
        .args(extra)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .map_err(|e| format!("{}: {e}", bin.display()))?;
    let stdout = child.stdout.take().expect("piped");
    let mut lines = std::io::BufReader::new(stdout).lines();
    let first = lines.next().ok_or("the server printed nothing")?.map_err(|e| e.to_string())?;
    let url =
        first.rsplit_once("listening on ").ok_or_else(|| format!("unexpected first line {first:?}"))?.1.to_string();
    // Keep draining its output so that it never blocks on a full pipe.
    std::thread::spawn(move || for _ in lines {});
    Ok((child, url))
}

async fn viewer(ws_url: String, args: Args, counts: Arc<Counts>, stop: Arc<AtomicBool>, seed: u64) {
    let Ok((mut ws, _)) = tokio_tungstenite::connect_async_with_config(&ws_url, None, true).await else {
        counts.disconnects.fetch_add(1, Ordering::Relaxed);
        return;
    };
    let mut rng = SplitMix64::new(seed);
    // Spread the commands of all viewers evenly over the interval.
    let first = Duration::from_secs_f64(rng.uniform(0.0, args.command_interval));
    let mut next_command = tokio::time::Instant::now() + first;
    let mut request = 0u64;
    // (request id, sent at) awaiting its ack; then (tick, sent at) awaiting its frame.
    let mut awaiting_ack: Option<(u64, Instant)> = None;
    let mut awaiting_frame: Option<(u64, Instant)> = None;
    while !stop.load(Ordering::Relaxed) {
        tokio::select! {
            m = ws.next() => {
                // A state frame's size and tick, read without decoding the rest.
                let (text, state) = match m {
                    Some(Ok(Message::Text(t))) => {
                        let state = t.starts_with("{\"type\":\"state\"").then(|| {
                            let tick = t.find("\"tick\":").and_then(|i| {
                                let rest = &t[i + 7..];
                                rest[..rest.find(',').unwrap_or(rest.len())].parse::<u64>().ok()
                            });
                            (t.len(), tick)
                        });
                        (t, state)
                    }
                    // The binary frame's tick is the u64 at offset 32.
                    Some(Ok(Message::Binary(b))) if b.starts_with(b"FST1") && b.len() >= 40 => {
                        (Default::default(), Some((b.len(), Some(u64::from_le_bytes(b[32..40].try_into().expect("eight bytes"))))))
                    }
                    Some(Ok(_)) => continue,
                    _ => { counts.disconnects.fetch_add(1, Ordering::Relaxed); return; }
                };
                if let Some((len, t)) = state {
                    if counts.measuring.load(Ordering::Relaxed) {
                        counts.frames.fetch_add(1, Ordering::Relaxed);
                        counts.state_bytes.fetch_add(len as u64, Ordering::Relaxed);
                    }
                    if let Some((tick, sent)) = awaiting_frame {
                        if t.is_some_and(|t| t >= tick) {
                            if counts.measuring.load(Ordering::Relaxed) {
                                counts.latencies_ms.lock().unwrap().push(sent.elapsed().as_secs_f64() * 1e3);
                            }
                            awaiting_frame = None;
                        }
                    }
                } else if text.starts_with("{\"type\":\"ack\"") || text.starts_with("{\"type\":\"error\"") {
                    let v: Value = serde_json::from_str(&text).unwrap_or(Value::Null);
                    if let Some((id, sent)) = awaiting_ack {
                        if v["request_id"].as_u64() == Some(id) {
                            awaiting_ack = None;
                            if v["type"] == "ack" {
                                counts.acks.fetch_add(1, Ordering::Relaxed);
                                if counts.measuring.load(Ordering::Relaxed) {
                                    counts.ack_latencies_ms.lock().unwrap().push(sent.elapsed().as_secs_f64() * 1e3);
                                }
                                awaiting_frame = v["tick"].as_u64().map(|t| (t, sent));
                            } else {
                                counts.errors.fetch_add(1, Ordering::Relaxed);
                            }
                        }
                    }
                }
            }
            _ = tokio::time::sleep_until(next_command) => {
                next_command += Duration::from_secs_f64(args.command_interval);
                if awaiting_ack.is_some() || awaiting_frame.is_some() { continue; }
                request += 1;
                let target = json!({ "x": rng.uniform(-50.0, 50.0), "y": rng.uniform(-50.0, 50.0) });
                let cmd = json!({ "type": "set_leader", "request_id": request, "leader": { "mode": "go_to", "target": target } });
                awaiting_ack = Some((request, Instant::now()));
                if ws.send(Message::Text(cmd.to_string().into())).await.is_err() {
                    counts.disconnects.fetch_add(1, Ordering::Relaxed);
                    return;
                }
            }
        }
    }
    let _ = ws.close(None).await;
}

/// A Foxglove client: subscribes to `--foxglove-topics`, counts a state per
/// `/tf` message and the bytes of every message data, and now and
/// then publishes a goal pose, timing it to the first state after the
/// session reports the leader's new mode on `/events`.
async fn foxglove_viewer(ws_url: String, args: Args, counts: Arc<Counts>, stop: Arc<AtomicBool>, seed: u64) {
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let mut req = ws_url.into_client_request().expect("a WebSocket URL");
    req.headers_mut().insert("Sec-WebSocket-Protocol", "foxglove.websocket.v1".parse().expect("a header value"));
    let Ok((mut ws, _)) = tokio_tungstenite::connect_async_with_config(req, None, true).await else {
        counts.disconnects.fetch_add(1, Ordering::Relaxed);
        return;
    };
    let mut rng = SplitMix64::new(seed);
    let first = Duration::from_secs_f64(rng.uniform(0.0, args.command_interval));
    let mut next_command = tokio::time::Instant::now() + first;
    // Subscription id (= index) of each topic, once advertised.
    let mut topics: Vec<String> = Vec::new();
    let mut advertised_goal = false;
    let mut awaiting_event: Option<Instant> = None;
    let mut awaiting_state: Option<Instant> = None;
    while !stop.load(Ordering::Relaxed) {
        tokio::select! {
            m = ws.next() => {
                let measuring = counts.measuring.load(Ordering::Relaxed);
                match m {
                    Some(Ok(Message::Text(t))) => {
                        let v: Value = serde_json::from_str(&t).unwrap_or(Value::Null);
                        if v["op"] == "advertise" && topics.is_empty() {
                            let channels = v["channels"].as_array().cloned().unwrap_or_default();
                            let wanted = |t: &str| args.foxglove_topics == "all" || args.foxglove_topics.split(',').any(|w| w == t);
                            let subs: Vec<Value> = channels
                                .iter()
                                .enumerate()
                                .filter(|(_, c)| wanted(c["topic"].as_str().unwrap_or_default()))
                                .map(|(i, c)| json!({ "id": i, "channelId": c["id"] }))
                                .collect();
                            topics = channels.iter().map(|c| c["topic"].as_str().unwrap_or_default().to_string()).collect();
                            let sub = json!({ "op": "subscribe", "subscriptions": subs });
                            let adv = json!({ "op": "advertise", "channels": [{ "id": 1, "topic": "/move_base_simple/goal", "encoding": "json", "schemaName": "geometry_msgs/PoseStamped" }] });
                            if ws.send(Message::Text(sub.to_string().into())).await.is_err() || ws.send(Message::Text(adv.to_string().into())).await.is_err() {
                                counts.disconnects.fetch_add(1, Ordering::Relaxed);
                                return;
                            }
                            advertised_goal = true;
                        } else if v["op"] == "status" && v["level"].as_u64() == Some(2) {
                            counts.errors.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                    Some(Ok(Message::Binary(b))) => {
                        if b.len() < 13 || b[0] != 1 { continue; }
                        let sub = u32::from_le_bytes([b[1], b[2], b[3], b[4]]) as usize;
                        let topic = topics.get(sub).map(String::as_str).unwrap_or_default();
                        if measuring {
                            counts.state_bytes.fetch_add(b.len() as u64, Ordering::Relaxed);
                        }
                        // A state is counted by its /tf, which every layout showing
                        // the 3D scene takes.
                        if topic == "/tf" {
                            if measuring {
                                counts.frames.fetch_add(1, Ordering::Relaxed);
                            }
                            if let Some(sent) = awaiting_state.take() {
                                if measuring {
                                    counts.latencies_ms.lock().unwrap().push(sent.elapsed().as_secs_f64() * 1e3);
                                }
                            }
                        } else if topic == "/events" && awaiting_event.is_some() {
                            let payload = std::str::from_utf8(&b[13..]).unwrap_or_default();
                            if payload.contains("\"kind\":\"leader_mode\"") && payload.contains("\"source\":\"foxglove\"") {
                                counts.acks.fetch_add(1, Ordering::Relaxed);
                                awaiting_state = awaiting_event.take();
                            }
                        }
                    }
                    Some(Ok(_)) => {}
                    _ => { counts.disconnects.fetch_add(1, Ordering::Relaxed); return; }
                }
            }
            _ = tokio::time::sleep_until(next_command) => {
                next_command += Duration::from_secs_f64(args.command_interval);
                if !advertised_goal || awaiting_event.is_some() || awaiting_state.is_some() { continue; }
                let goal = json!({
                    "header": { "frame_id": "world", "stamp": { "sec": 0, "nsec": 0 } },
                    "pose": { "position": { "x": rng.uniform(-50.0, 50.0), "y": rng.uniform(-50.0, 50.0), "z": 0 }, "orientation": { "x": 0, "y": 0, "z": 0, "w": 1 } },
                });
                let mut data = vec![1u8, 1, 0, 0, 0];
                data.extend_from_slice(goal.to_string().as_bytes());
                awaiting_event = Some(Instant::now());
                if ws.send(Message::Binary(data.into())).await.is_err() {
                    counts.disconnects.fetch_add(1, Ordering::Relaxed);
                    return;
                }
            }
        }
    }
    let _ = ws.close(None).await;
}

/// What the tool started: servers (or cluster nodes), and NATS.
struct Started {
    servers: Vec<(Child, String)>,
    nats: Option<(Child, PathBuf)>,
}

/// Starts NATS with JetStream and `n` nodes on it.
fn start_cluster(args: &Args, n: usize) -> Result<Started, String> {
    let port =
        std::net::TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).map_err(|e| e.to_string())?.port();
    let store = std::env::temp_dir().join(format!("formation-load-nats-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&store);
    let nats = Command::new(&args.nats_server)
        .args(["-a", "127.0.0.1", "-p", &port.to_string(), "-js", "-sd"])
        .arg(&store)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .map_err(|e| format!("{}: {e} (install nats-server, or give --nats-server)", args.nats_server.display()))?;
    let deadline = Instant::now() + Duration::from_secs(10);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        if Instant::now() > deadline {
            return Err("nats-server did not listen".into());
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let url = format!("nats://127.0.0.1:{port}");
    let mut servers = Vec::new();
    for k in 0..n {
        let name = format!("n{k}");
        let extra = vec!["--nats-url".to_string(), url.clone(), "--node-name".to_string(), name.clone()];
        servers.push(start_server(args, &extra, Some(&name))?);
    }
    Ok(Started { servers, nats: Some((nats, store)) })
}

/// The sum of a histogram over several nodes' metrics.
fn histogram_sum(texts: &[String], name: &str) -> Vec<(f64, u64)> {
    let mut sum: Vec<(f64, u64)> = Vec::new();
    for t in texts {
        let h = histogram(t, name);
        if sum.is_empty() {
            sum = h;
        } else {
            for (s, x) in sum.iter_mut().zip(h) {
                s.1 += x.1;
            }
        }
    }
    sum
}

fn counter_sum(texts: &[String], name: &str) -> f64 {
    texts.iter().map(|t| counter(t, name)).sum()
}

async fn run(args: Args, started: Started) -> Result<Value, String> {
    let Started { servers, nats } = started;
    let (mut children, bases): (Vec<Child>, Vec<String>) = match &args.url {
        Some(u) => (
            Vec::new(),
            u.split(',').map(|b| b.trim().trim_end_matches('/').to_string()).filter(|b| !b.is_empty()).collect(),
        ),
        None => servers.into_iter().unzip(),
    };
    let server_pids: Vec<String> = children.iter().map(|c| c.id().to_string()).collect();
    let nats_pid = nats.as_ref().map(|(c, _)| c.id().to_string());
    let base = bases[0].clone();
    let http = reqwest::Client::new();
    // Each URL's node name, in a cluster.
    let mut node_of_base = Vec::new();
    for b in &bases {
        let v: Value = match http.get(format!("{b}/v1/cluster")).send().await {
            Ok(r) => r.json().await.unwrap_or(Value::Null),
            Err(e) => return Err(format!("{b}: {e}")),
        };
        node_of_base.push(v["node"].as_str().map(str::to_string));
    }
    if bases.len() > 1 {
        // Every node sees every other before sessions are placed.
        let deadline = Instant::now() + Duration::from_secs(15);
        loop {
            let v: Value = http
                .get(format!("{base}/v1/cluster"))
                .send()
                .await
                .map_err(|e| e.to_string())?
                .json()
                .await
                .map_err(|e| e.to_string())?;
            if v["nodes"].as_array().map_or(0, |a| a.len()) >= bases.len() {
                break;
            }
            if Instant::now() > deadline {
                return Err(format!("the nodes do not see each other: {v}"));
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
    eprintln!(
        "servers {}; creating {} sessions of {} vehicles at {} Hz",
        bases.join(" "),
        args.sessions,
        args.vehicles,
        args.rate_hz
    );
    let t = Instant::now();
    let mut ids = Vec::with_capacity(args.sessions);
    for chunk in (0..args.sessions).collect::<Vec<_>>().chunks(32) {
        let futs = chunk.iter().map(|&i| {
            let http = http.clone();
            let url = format!("{}/v1/sessions", bases[i % bases.len()]);
            let spec = session_spec(args.vehicles, args.rate_hz, i as u64 + 1);
            async move {
                let r = http.post(url).json(&spec).send().await.map_err(|e| e.to_string())?;
                let status = r.status();
                let v: Value = r.json().await.map_err(|e| e.to_string())?;
                if status.as_u16() != 201 {
                    return Err(format!("create: {status} {v}"));
                }
                Ok::<(u64, Option<String>), String>((
                    v["id"].as_u64().unwrap_or(0),
                    v["node"].as_str().map(str::to_string),
                ))
            }
        });
        for r in futures_util::future::join_all(futs).await {
            ids.push(r?);
        }
    }
    // Which URL each viewer goes through.
    let via = |i: usize, owner: &Option<String>| -> String {
        let n = bases.len();
        let local = node_of_base.iter().position(|b| b.is_some() && b == owner);
        let k = match (args.via.as_str(), local) {
            ("local", Some(l)) => l,
            ("remote", Some(l)) => (l + 1 + i % (n - 1).max(1)) % n,
            _ => i % n,
        };
        bases[k].clone()
    };
    if args.no_viewers {
        eprintln!("created in {:.1} s; no viewers", t.elapsed().as_secs_f64());
    } else {
        eprintln!("created in {:.1} s; connecting viewers at {} Hz", t.elapsed().as_secs_f64(), args.viewer_hz);
    }
    let counts = Arc::new(Counts::default());
    let stop = Arc::new(AtomicBool::new(false));
    let mut tasks = Vec::new();
    let mut per_node: std::collections::BTreeMap<String, usize> = std::collections::BTreeMap::new();
    for (_, owner) in &ids {
        *per_node.entry(owner.clone().unwrap_or_else(|| "-".into())).or_default() += 1;
    }
    for (i, (id, owner)) in ids.iter().enumerate().filter(|_| !args.no_viewers) {
        let ws_base = via(i, owner).replacen("http://", "ws://", 1);
        if args.protocol == "foxglove" {
            let url = format!("{ws_base}/v1/sessions/{id}/foxglove?frame_rate_hz={}", args.viewer_hz);
            tasks.push(tokio::spawn(foxglove_viewer(url, args.clone(), counts.clone(), stop.clone(), i as u64 + 7)));
        } else {
            let url =
                format!("{ws_base}/v1/sessions/{id}/ws?frame_rate_hz={}&encoding={}", args.viewer_hz, args.encoding);
            tasks.push(tokio::spawn(viewer(url, args.clone(), counts.clone(), stop.clone(), i as u64 + 7)));
        }
    }
    tokio::time::sleep(Duration::from_secs_f64(args.warmup)).await;

    let scrape = || async {
        let mut texts = Vec::new();
        for b in &bases {
            texts.push(
                http.get(format!("{b}/metrics"))
                    .send()
                    .await
                    .map_err(|e| e.to_string())?
                    .text()
                    .await
                    .map_err(|e| e.to_string())?,
            );
        }
        Ok::<Vec<String>, String>(texts)
    };
    let usage = |pids: &[String]| -> Option<(f64, u64)> {
        let all: Option<Vec<(f64, u64)>> = pids.iter().map(|p| proc_usage(p)).collect();
        let all = all?;
        (!all.is_empty()).then(|| (all.iter().map(|u| u.0).sum(), all.iter().map(|u| u.1).sum()))
    };
    let m0 = scrape().await?;
    let rec0 = recording_totals(&http, &base).await?;
    let own = std::process::id().to_string();
    let s0 = usage(&server_pids);
    let n0 = nats_pid.as_deref().and_then(proc_usage);
    let o0 = proc_usage(&own);
    let t0 = Instant::now();
    counts.measuring.store(true, Ordering::Relaxed);
    tokio::time::sleep(Duration::from_secs_f64(args.duration)).await;
    counts.measuring.store(false, Ordering::Relaxed);
    let window = t0.elapsed().as_secs_f64();
    let m1 = scrape().await?;
    let s1 = usage(&server_pids);
    let n1 = nats_pid.as_deref().and_then(proc_usage);
    let o1 = proc_usage(&own);
    stop.store(true, Ordering::Relaxed);
    let rec1 = recording_totals(&http, &base).await?;
    let lat0 = histogram_sum(&m0, "formation_tick_lateness_seconds");
    let lat1 = histogram_sum(&m1, "formation_tick_lateness_seconds");
    let delta = |name: &str| counter_sum(&m1, name) - counter_sum(&m0, name);
    let ticks = delta("formation_ticks_total");
    let late = delta("formation_late_ticks_total");
    let dropped = delta("formation_frames_dropped_total");
    let forwarded = delta("formation_cluster_forwarded_requests_total");
    let step0 = counter_sum(&m0, "formation_step_seconds_sum");
    let step1 = counter_sum(&m1, "formation_step_seconds_sum");
    let lateness_max = m1.iter().map(|t| counter(t, "formation_tick_lateness_max_seconds")).fold(0.0, f64::max);
    let frames = counts.frames.load(Ordering::Relaxed) as f64;
    let viewer_hz = if args.no_viewers { 0.0 } else { args.viewer_hz };
    let expected_frames = args.sessions as f64 * viewer_hz * window;
    let expected_ticks = args.sessions as f64 * args.rate_hz * window;
    let mut lat = counts.latencies_ms.lock().unwrap().clone();
    lat.sort_by(f64::total_cmp);
    let mut acks = counts.ack_latencies_ms.lock().unwrap().clone();
    acks.sort_by(f64::total_cmp);
    let tick_ms = 1e3 / args.rate_hz;
    let cpu = |a: Option<(f64, u64)>, b: Option<(f64, u64)>| match (a, b) {
        (Some(a), Some(b)) => {
            json!({ "cpu_percent_of_one_core": 100.0 * (b.0 - a.0) / window, "rss_mb": b.1 as f64 / 1048576.0 })
        }
        _ => Value::Null,
    };
    let p50 = quantile(&lat0, &lat1, 0.50) * 1e3;
    let p99 = quantile(&lat0, &lat1, 0.99) * 1e3;
    let cmd_p99 = percentile(&lat, 0.99);
    let mut report = json!({
        "sessions": args.sessions,
        "vehicles": args.vehicles,
        "rate_hz": args.rate_hz,
        "viewer_hz": viewer_hz,
        "window_s": window,
        "ticks": ticks,
        "ticks_expected": expected_ticks,
        "late_ticks": late,
        "late_ticks_percent": if ticks > 0.0 { 100.0 * late / ticks } else { 0.0 },
        "tick_lateness_ms": { "p50": p50, "p99": p99, "max_bucket": max_bucket(&lat0, &lat1) * 1e3, "max_since_start": lateness_max * 1e3 },
        "step_time_mean_us": if ticks > 0.0 { (step1 - step0) / ticks * 1e6 } else { 0.0 },
        "frames": frames,
        "frames_expected": expected_frames,
        "frames_delivered_percent": if expected_frames > 0.0 { json!(100.0 * frames / expected_frames) } else { Value::Null },
        "frames_dropped_by_server": dropped,
        "protocol": args.protocol,
        "encoding": args.encoding,
        "tool_nice": args.nice,
        "recording_compression": args.record.then_some(&args.recording_compression),
        "foxglove_topics": if args.protocol == "foxglove" { json!(args.foxglove_topics) } else { Value::Null },
        "bytes_per_state": if frames > 0.0 { json!(counts.state_bytes.load(Ordering::Relaxed) as f64 / frames) } else { Value::Null },
        "commands_acked": counts.acks.load(Ordering::Relaxed),
        "command_errors": counts.errors.load(Ordering::Relaxed),
        "command_to_state_ms": { "samples": lat.len(), "p50": percentile(&lat, 0.5), "p99": cmd_p99, "max": lat.last().copied().unwrap_or(f64::NAN) },
        "command_to_ack_ms": { "samples": acks.len(), "p50": percentile(&acks, 0.5), "p99": percentile(&acks, 0.99), "max": acks.last().copied().unwrap_or(f64::NAN) },
        "disconnects": counts.disconnects.load(Ordering::Relaxed),
        "recording": if args.record { json!({
            "window": rec1.since(&rec0).report(),
            "whole_run": rec1.report(),
        }) } else { Value::Null },
        "server": cpu(s0, s1),
        "nodes": bases.len(),
        "sessions_per_node": per_node,
        "viewers_via": args.via,
        "requests_forwarded": forwarded,
        "nats_server": cpu(n0, n1),
        "load_tool": cpu(o0, o1),
        "targets_met": {
            "tick_lateness_p99_under_5ms": p99 < 5.0,
            "frames_delivered_99_percent": frames >= 0.99 * expected_frames,
            "command_to_state_p99_under_tick_plus_5ms": cmd_p99 < tick_ms + 5.0,
        },
    });
    for t in tasks {
        let _ = tokio::time::timeout(Duration::from_secs(2), t).await;
    }
    let started_any = !children.is_empty();
    for c in children.iter_mut() {
        let _ = formation_server::os::terminate(c.id());
    }
    let t = Instant::now();
    for c in children.iter_mut() {
        let _ = c.wait();
    }
    if started_any {
        eprintln!("servers stopped {:.2} s after SIGTERM", t.elapsed().as_secs_f64());
    }
    if let Some((mut c, store)) = nats {
        let _ = c.kill();
        let _ = c.wait();
        let _ = std::fs::remove_dir_all(store);
    }
    if started_any && args.record {
        // What the whole run put on disk (every node's folder), then the
        // files go unless kept.
        let dir = recordings_dir();
        let bytes = folder_bytes(&dir);
        // States per simulated second: the server's default, which this
        // tool does not change.
        let rate = formation_server::sinks::recorder::RecorderConfig::default().rate_hz;
        let vehicle_seconds = rec1.states as f64 * args.vehicles as f64 / rate;
        report["recording"]["bytes_on_disk"] = json!(bytes);
        report["recording"]["bytes_per_vehicle_second"] = json!(bytes as f64 / vehicle_seconds.max(1.0));
        if args.keep_recordings {
            eprintln!("recordings kept in {}", dir.display());
        } else if let Err(e) = std::fs::remove_dir_all(&dir) {
            eprintln!("removing {}: {e}", dir.display());
        }
    }
    Ok(report)
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    formation_server::raise_fd_limit();
    // The server first, from this thread at its own priority: a child
    // takes the nice value of the thread that starts it.
    let started = match (&args.url, args.cluster) {
        (Some(_), _) => Ok(Started { servers: Vec::new(), nats: None }),
        (None, Some(n)) if n >= 1 => start_cluster(&args, n),
        (None, _) => start_server(&args, &[], None).map(|s| Started { servers: vec![s], nats: None }),
    };
    let server = match started {
        Ok(s) => s,
        Err(e) => {
            eprintln!("error: {e}");
            return std::process::ExitCode::FAILURE;
        }
    };
    let nice = args.nice;
    formation_server::os::nice_this_thread(nice);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(args.threads.max(1))
        .on_thread_start(move || formation_server::os::nice_this_thread(nice))
        .enable_all()
        .build()
        .expect("runtime");
    match rt.block_on(run(args.clone(), server)) {
        Ok(report) => {
            println!("{}", serde_json::to_string_pretty(&report).expect("json"));
            if let Some(p) = &args.json {
                if let Err(e) = std::fs::write(p, serde_json::to_string_pretty(&report).expect("json")) {
                    eprintln!("{}: {e}", p.display());
                }
            }
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}

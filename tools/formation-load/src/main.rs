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
mod report;
mod scrape;
mod servers;
mod viewers;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::Child;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use clap::Parser;
use formation_server::wire::spec_to_wire;
use serde_json::{json, Value};

use report::{report, Admitted, Window};
use scrape::{proc_usage, recording_totals, RecordingTotals};
use servers::{folder_bytes, recordings_dir, start_cluster, start_server, stop_all, Started};
use viewers::{foxglove_viewer, viewer, Counts};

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
    /// Start the server with `--no-admission`: every session and viewer
    /// let in however busy it is (what it does without the door).
    #[arg(long)]
    no_admission: bool,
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

fn session_spec(vehicles: usize, rate_hz: f64, seed: u64) -> Value {
    let spec = formation_core::presets::load_circle(vehicles, rate_hz, seed);
    let mut wire = serde_json::to_value(spec_to_wire(&spec)).expect("specs serialise");
    wire["name"] = json!(format!("load {seed}"));
    wire
}

/// The servers under load, by base URL, with each one's cluster node.
struct Targets {
    bases: Vec<String>,
    node_of_base: Vec<Option<String>>,
}

impl Targets {
    /// Which URL viewer `i` of a session on `owner` goes through (`--via`).
    fn via(&self, args: &Args, i: usize, owner: &Option<String>) -> String {
        let n = self.bases.len();
        let local = self.node_of_base.iter().position(|b| b.is_some() && b == owner);
        let k = match (args.via.as_str(), local) {
            ("local", Some(l)) => l,
            ("remote", Some(l)) => (l + 1 + i % (n - 1).max(1)) % n,
            _ => i % n,
        };
        self.bases[k].clone()
    }
}

/// Asks each server its node name and, in a cluster, waits until every
/// node sees every other, so that sessions are placed over all of them.
async fn targets(http: &reqwest::Client, bases: Vec<String>) -> Result<Targets, String> {
    let mut node_of_base = Vec::new();
    for b in &bases {
        let v: Value = match http.get(format!("{b}/v1/cluster")).send().await {
            Ok(r) => r.json().await.unwrap_or(Value::Null),
            Err(e) => return Err(format!("{b}: {e}")),
        };
        node_of_base.push(v["node"].as_str().map(str::to_string));
    }
    if bases.len() > 1 {
        let deadline = Instant::now() + Duration::from_secs(15);
        loop {
            let v: Value = http
                .get(format!("{}/v1/cluster", bases[0]))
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
    Ok(Targets { bases, node_of_base })
}

/// Creates the sessions, 32 at a time, round the servers; each one's id
/// and the node that runs it, and how many the servers refused at the
/// door (`503 over_capacity`; any other failure ends the run).
async fn create_sessions(
    http: &reqwest::Client,
    args: &Args,
    bases: &[String],
) -> Result<(Vec<(u64, Option<String>)>, usize), String> {
    let mut ids = Vec::with_capacity(args.sessions);
    let mut refused = 0;
    for chunk in (0..args.sessions).collect::<Vec<_>>().chunks(32) {
        let futs = chunk.iter().map(|&i| {
            let http = http.clone();
            let url = format!("{}/v1/sessions", bases[i % bases.len()]);
            let spec = session_spec(args.vehicles, args.rate_hz, i as u64 + 1);
            async move {
                let r = http.post(url).json(&spec).send().await.map_err(|e| e.to_string())?;
                let status = r.status();
                let v: Value = r.json().await.map_err(|e| e.to_string())?;
                if status.as_u16() == 503 && v["code"] == "over_capacity" {
                    return Ok(None);
                }
                if status.as_u16() != 201 {
                    return Err(format!("create: {status} {v}"));
                }
                Ok::<_, String>(Some((v["id"].as_u64().unwrap_or(0), v["node"].as_str().map(str::to_string))))
            }
        });
        for r in futures_util::future::join_all(futs).await {
            match r? {
                Some(id) => ids.push(id),
                None => refused += 1,
            }
        }
    }
    Ok((ids, refused))
}

/// One viewer per session, unless `--no-viewers`.
fn start_viewers(
    args: &Args,
    targets: &Targets,
    ids: &[(u64, Option<String>)],
    counts: &Arc<Counts>,
    stop: &Arc<AtomicBool>,
) -> Vec<tokio::task::JoinHandle<()>> {
    let mut tasks = Vec::new();
    for (i, (id, owner)) in ids.iter().enumerate().filter(|_| !args.no_viewers) {
        let ws_base = targets.via(args, i, owner).replacen("http://", "ws://", 1);
        let seed = i as u64 + 7;
        if args.protocol == "foxglove" {
            let url = format!("{ws_base}/v1/sessions/{id}/foxglove?frame_rate_hz={}", args.viewer_hz);
            tasks.push(tokio::spawn(foxglove_viewer(url, args.clone(), counts.clone(), stop.clone(), seed)));
        } else {
            let url =
                format!("{ws_base}/v1/sessions/{id}/ws?frame_rate_hz={}&encoding={}", args.viewer_hz, args.encoding);
            tasks.push(tokio::spawn(viewer(url, args.clone(), counts.clone(), stop.clone(), seed)));
        }
    }
    tasks
}

/// Every node's `/metrics`.
async fn scrape_all(http: &reqwest::Client, bases: &[String]) -> Result<Vec<String>, String> {
    let mut texts = Vec::new();
    for b in bases {
        let r = http.get(format!("{b}/metrics")).send().await.map_err(|e| e.to_string())?;
        texts.push(r.text().await.map_err(|e| e.to_string())?);
    }
    Ok(texts)
}

/// The CPU seconds and memory of several processes together.
fn usage(pids: &[String]) -> Option<(f64, u64)> {
    let all: Option<Vec<(f64, u64)>> = pids.iter().map(|p| proc_usage(p)).collect();
    let all = all?;
    (!all.is_empty()).then(|| (all.iter().map(|u| u.0).sum(), all.iter().map(|u| u.1).sum()))
}

/// Reads everything, lets `--duration` pass with the viewers counting,
/// and reads everything again.
async fn measure(
    http: &reqwest::Client,
    args: &Args,
    bases: &[String],
    pids: (&[String], Option<&str>),
    counts: &Counts,
) -> Result<Window, String> {
    let (server_pids, nats_pid) = pids;
    let own = std::process::id().to_string();
    let m0 = scrape_all(http, bases).await?;
    let rec0 = recording_totals(http, &bases[0]).await?;
    let (s0, n0, o0) = (usage(server_pids), nats_pid.and_then(proc_usage), proc_usage(&own));
    let t0 = Instant::now();
    counts.measuring.store(true, Ordering::Relaxed);
    tokio::time::sleep(Duration::from_secs_f64(args.duration)).await;
    counts.measuring.store(false, Ordering::Relaxed);
    let seconds = t0.elapsed().as_secs_f64();
    let m1 = scrape_all(http, bases).await?;
    let (s1, n1, o1) = (usage(server_pids), nats_pid.and_then(proc_usage), proc_usage(&own));
    Ok(Window {
        seconds,
        metrics: [m0, m1],
        recordings: [rec0, RecordingTotals::default()],
        server: [s0, s1],
        nats: [n0, n1],
        tool: [o0, o1],
    })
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
    let http = reqwest::Client::new();
    let targets = targets(&http, bases).await?;
    let bases = &targets.bases;
    eprintln!(
        "servers {}; creating {} sessions of {} vehicles at {} Hz",
        bases.join(" "),
        args.sessions,
        args.vehicles,
        args.rate_hz
    );
    let t = Instant::now();
    let (ids, refused) = create_sessions(&http, &args, bases).await?;
    if refused > 0 {
        eprintln!("{refused} sessions refused over_capacity; {} created", ids.len());
    }
    if args.no_viewers {
        eprintln!("created in {:.1} s; no viewers", t.elapsed().as_secs_f64());
    } else {
        eprintln!("created in {:.1} s; connecting viewers at {} Hz", t.elapsed().as_secs_f64(), args.viewer_hz);
    }
    let mut per_node: BTreeMap<String, usize> = BTreeMap::new();
    for (_, owner) in &ids {
        *per_node.entry(owner.clone().unwrap_or_else(|| "-".into())).or_default() += 1;
    }
    let counts = Arc::new(Counts::default());
    let stop = Arc::new(AtomicBool::new(false));
    let tasks = start_viewers(&args, &targets, &ids, &counts, &stop);
    tokio::time::sleep(Duration::from_secs_f64(args.warmup)).await;

    let mut window = measure(&http, &args, bases, (&server_pids, nats_pid.as_deref()), &counts).await?;
    stop.store(true, Ordering::Relaxed);
    window.recordings[1] = recording_totals(&http, &bases[0]).await?;
    let admitted = Admitted { sessions: ids.len(), sessions_refused: refused };
    let mut report = report(&args, &window, &counts, bases, per_node, admitted);
    for t in tasks {
        let _ = tokio::time::timeout(Duration::from_secs(2), t).await;
    }
    let started_any = !children.is_empty();
    stop_all(&mut children, nats);
    if started_any && args.record {
        let rec1 = &window.recordings[1];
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

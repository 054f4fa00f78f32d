//! `formation-server`: parses the command line, binds, and hands over to
//! the library. With no command it serves the API with a demo session.
//!
//!     formation-server [SETTINGS]             serve (see --help for every setting)
//!     formation-server run PRESET [opts]      run a preset headless to CSV and SVG
//!     formation-server presets                list the presets
//!     formation-server healthcheck [--url]    exit 0 when /healthz answers 200 (the server's own, by default)
//!     formation-server write-api [--dir api]  regenerate the API contracts

// Sessions allocate on one thread and their readers free on another;
// mimalloc handles that without the arena lock contention of glibc's malloc.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::{Parser, Subcommand};
use formation_core::presets;
use formation_core::World;
use formation_server::config::ServeArgs;
use formation_server::headless;
use formation_server::http::apidoc;
use formation_server::AutoTokens;

#[derive(Parser)]
#[command(
    name = "formation-server",
    version,
    about = "Formation control sessions over HTTP and WebSocket",
    args_conflicts_with_subcommands = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Cmd>,
    #[command(flatten)]
    serve: ServeArgs,
}

#[derive(Subcommand)]
enum Cmd {
    /// Serve the API (the default).
    Serve(Box<ServeArgs>),
    /// Run a preset headless and write trajectory CSV, metrics CSV and an SVG plot.
    Run {
        preset: String,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Simulated seconds [default: the preset's].
        #[arg(long)]
        duration: Option<f64>,
        /// Write every N-th tick.
        #[arg(long, default_value_t = 10)]
        every: u64,
        #[arg(long, default_value = "out")]
        out: PathBuf,
    },
    /// List the presets.
    Presets,
    /// Exit 0 when the server's /healthz answers 200 (for container health checks).
    Healthcheck {
        /// The server to ask: host:port, http://host:port or https://host:port [default: the server this machine's settings describe (the FORMATION_* environment and FORMATION_CONFIG, as the server reads them): its port on loopback, over TLS when it serves TLS].
        #[arg(long)]
        url: Option<String>,
        /// Seconds to wait for the connection, and again for the answer.
        #[arg(long, default_value_t = 3.0)]
        timeout: f64,
    },
    /// Run a recording again from its spec and command log, and check that
    /// every recorded /vehicles state comes out the same, bit for bit.
    Replay {
        file: PathBuf,
        /// Also write the complete file here: the original's messages and,
        /// in each gap its states_skipped events tell of, the skipped states.
        #[arg(long, value_name = "OUT")]
        fill: Option<PathBuf>,
    },
    /// Write the OpenAPI document and the WebSocket schemas.
    WriteApi {
        #[arg(long, default_value = "api")]
        dir: PathBuf,
    },
}

fn run_headless(preset: &str, seed: u64, duration: Option<f64>, every: u64, out: PathBuf) -> Result<(), String> {
    let info = presets::info(preset).ok_or_else(|| {
        let names: Vec<&str> = presets::PRESETS.iter().map(|p| p.name).collect();
        format!("unknown preset {preset:?}; presets: {}", names.join(", "))
    })?;
    if let Some(d) = duration {
        if !(d.is_finite() && d > 0.0 && d <= 1.0e7) {
            return Err(format!("--duration: must be between 0 and 1e7 seconds, got {d}"));
        }
    }
    if every == 0 {
        return Err("--every: must be at least 1".into());
    }
    let spec = presets::spec(info.name, seed).expect("listed presets build");
    let mut world = World::new(spec).map_err(|e| format!("{}: {e}", info.name))?;
    let duration = duration.unwrap_or(info.duration);
    println!("{}: {}", info.name, info.description);
    println!(
        "{} vehicles, {} obstacles, {duration} s of simulated time at dt = {} s",
        world.len(),
        world.obstacles().len(),
        world.params().dt
    );
    let report_every = ((duration / 10.0) / world.params().dt).max(1.0) as u64;
    let t = headless::run_and_write(&mut world, info.name, duration, every, &out, |s| {
        if s.tick % report_every < every {
            let c = s.metrics.min_clearance.map_or("-".into(), |c| format!("{c:.2}"));
            println!(
                "  t = {:7.1} s  error max {:7.3}  rms {:7.3}  clearance {:>6}  contacts {}",
                s.time, s.metrics.formation_error_max, s.metrics.formation_error_rms, c, s.metrics.contacts
            );
        }
    })
    .map_err(|e| format!("writing to {}: {e}", out.display()))?;
    let m = world.metrics();
    println!("final: formation error max {:.4}, rms {:.4}", m.formation_error_max, m.formation_error_rms);
    println!(
        "       smallest clearance over the run {}, contacts {} (vehicle-obstacle {}, vehicle-vehicle {}), faulted {}",
        t.min_clearance.map_or("none in range".into(), |c| format!("{c:.3}")),
        m.contacts,
        m.vehicle_obstacle_contacts,
        m.vehicle_vehicle_contacts,
        m.faulted
    );
    for name in [format!("{}.csv", info.name), format!("{}-metrics.csv", info.name), format!("{}.svg", info.name)] {
        println!("wrote {}", out.join(name).display());
    }
    Ok(())
}

fn healthcheck(url: Option<&str>, timeout: f64) -> Result<(), String> {
    use formation_server::probe::{healthz, Target};
    if !(timeout.is_finite() && timeout > 0.0 && timeout <= 600.0) {
        return Err(format!("--timeout: must be between 0 and 600 seconds, got {timeout}"));
    }
    let target = match url {
        Some(url) => Target::parse(url).map_err(|e| e.to_string())?,
        None => {
            // The settings the server itself reads, from the same environment.
            let settings = ServeArgs::try_parse_from(["formation-server"]).map_err(|e| e.to_string())?;
            let config = settings.into_config().map_err(|e| format!("the server's settings: {e}"))?;
            Target::listening_on(config.listen, config.tls.is_some()).map_err(|e| e.to_string())?
        }
    };
    healthz(&target, Duration::from_secs_f64(timeout)).map_err(|e| e.to_string())
}

fn write_api(dir: &std::path::Path) -> Result<(), String> {
    for (name, text) in apidoc::files() {
        let path = dir.join(&name);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(|e| format!("{}: {e}", parent.display()))?;
        }
        std::fs::write(&path, text).map_err(|e| format!("{}: {e}", path.display()))?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

fn replay(file: &std::path::Path, fill: Option<&std::path::Path>) -> Result<(), String> {
    let bytes = std::fs::read(file).map_err(|e| format!("{}: {e}", file.display()))?;
    let rec = formation_server::sinks::recorder::replay::Recording::read(&bytes)
        .map_err(|e| format!("{}: {e}", file.display()))?;
    if let Some(out) = fill {
        let (filled, f) = rec.fill(&bytes).map_err(|e| format!("{}: {e}", file.display()))?;
        // Written aside and renamed, so that a failed write leaves no half file.
        let partial = out.with_extension("mcap.partial");
        std::fs::write(&partial, &filled).map_err(|e| format!("{}: {e}", partial.display()))?;
        std::fs::rename(&partial, out).map_err(|e| format!("{}: {e}", out.display()))?;
        println!(
            "replayed {} ticks with {} commands; {} recorded states match, bit for bit",
            f.replay.ticks,
            rec.commands.len(),
            f.replay.states_compared
        );
        println!(
            "filled {} gaps with {} states and {} events ({} messages added to the {} copied); wrote {}",
            f.gaps,
            f.states,
            f.events,
            f.added,
            f.copied,
            out.display()
        );
        return Ok(());
    }
    let out = rec.replay().map_err(|e| format!("{}: {e}", file.display()))?;
    println!(
        "replayed {} ticks with {} commands; compared {} recorded states",
        out.ticks,
        rec.commands.len(),
        out.states_compared
    );
    if !rec.gaps.is_empty() {
        let skipped: u64 = rec.gaps.iter().map(|g| g.states).sum();
        println!("the file tells of {} gaps ({skipped} states skipped); --fill OUT writes them in", rec.gaps.len());
    }
    match out.first_mismatch {
        None => {
            println!("every recorded state matches, bit for bit");
            Ok(())
        }
        Some(t) => Err(format!("the replayed state differs from the recording at tick {t}")),
    }
}

/// Resolves at Ctrl-C or SIGTERM. The handlers are installed when this is
/// called, not when it is first awaited, so that a SIGTERM during start-up
/// (recovering or pruning a big recordings folder) is a graceful shutdown.
fn shutdown_signal() -> impl std::future::Future<Output = ()> {
    #[cfg(unix)]
    let term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
    async move {
        let ctrl_c = async {
            let _ = tokio::signal::ctrl_c().await;
        };
        #[cfg(unix)]
        let term = async move {
            match term {
                Some(mut s) => {
                    s.recv().await;
                }
                None => std::future::pending::<()>().await,
            }
        };
        #[cfg(not(unix))]
        let term = std::future::pending::<()>();
        tokio::select! {
            _ = ctrl_c => {}
            _ = term => {}
        }
    }
}

fn serve(args: ServeArgs) -> Result<(), String> {
    let config = args.into_config().map_err(|e| e.to_string())?;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,tower_http=warn"));
    // Logs go to stderr; stdout carries only the URLs to open. Colour only
    // on a terminal, and never with NO_COLOR set (https://no-color.org).
    if config.log_json {
        tracing_subscriber::fmt().json().with_env_filter(filter).with_writer(std::io::stderr).init();
    } else {
        let colour = std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty());
        tracing_subscriber::fmt().with_ansi(colour).with_env_filter(filter).with_writer(std::io::stderr).init();
    }
    formation_server::raise_fd_limit();
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build().map_err(|e| e.to_string())?;
    runtime.block_on(async move {
        let shutdown = shutdown_signal();
        let listener = formation_server::http::connections::listen(config.listen).map_err(|e| format!("--listen {}: {e}", config.listen))?;
        let server = formation_server::start(listener, config).await.map_err(|e| e.to_string())?;
        let addr = server.local_addr();
        let (http, ws) = if server.tls() { ("https", "wss") } else { ("http", "ws") };
        println!("formation-server {} listening on {http}://{addr}", env!("CARGO_PKG_VERSION"));
        // On every interface: the URLs below name this machine's loopback
        // (in a container, the host's, as the port is published).
        let addr = formation_server::probe::reachable(addr);
        match server.auto_tokens() {
            Some(AutoTokens { file, made: Some(token) }) => {
                println!("  admin token      {token}");
                println!("    (made on this first start and kept in {}; shown only now)", file.display());
                println!("  dashboard        {http}://{addr}/#access_token={token}   (open it in a browser)");
            }
            Some(AutoTokens { file, made: None }) => {
                println!("  API tokens       in {} (made on the first start)", file.display());
                println!("  dashboard        {http}://{addr}/   (open it in a browser; it asks for a token)");
            }
            None => println!("  dashboard        {http}://{addr}/   (open it in a browser)"),
        }
        println!("  API document     {http}://{addr}/openapi.json");
        println!("  sessions         {http}://{addr}/v1/sessions");
        println!("  health, metrics  {http}://{addr}/healthz  {http}://{addr}/metrics");
        if let Some(node) = server.cluster_node() {
            println!("  cluster          node {node}; every node serves every session ({http}://{addr}/v1/cluster)");
        }
        if let Some(id) = server.demo_session() {
            println!("  demo session     {http}://{addr}/v1/sessions/{id}");
            println!("  watch it live    {ws}://{addr}/v1/sessions/{id}/ws");
            println!("  its state        {http}://{addr}/v1/sessions/{id}/state");
            println!("  in Foxglove      {ws}://{addr}/v1/sessions/{id}/foxglove");
            println!("    (Studio: Open connection > Foxglove WebSocket, or open");
            println!("     https://app.foxglove.dev/~/view?ds=foxglove-websocket&ds.url={ws}://{addr}/v1/sessions/{id}/foxglove)");
        }
        server.serve(shutdown).await.map_err(|e| e.to_string())
    })
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        None => serve(cli.serve),
        Some(Cmd::Serve(args)) => serve(*args),
        Some(Cmd::Run { preset, seed, duration, every, out }) => run_headless(&preset, seed, duration, every, out),
        Some(Cmd::Presets) => {
            for p in presets::PRESETS {
                println!("{:32} {:6.0} s  {}", p.name, p.duration, p.description);
            }
            Ok(())
        }
        Some(Cmd::Healthcheck { url, timeout }) => healthcheck(url.as_deref(), timeout),
        Some(Cmd::WriteApi { dir }) => write_api(&dir),
        Some(Cmd::Replay { file, fill }) => replay(&file, fill.as_deref()),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

//! The servers the tool starts when it is given no `--url`: one, or a
//! cluster of nodes on a NATS server of its own; and their recordings.

use std::io::BufRead;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::Args;

/// The bytes of the files in `dir` and the folders in it.
pub(crate) fn folder_bytes(dir: &std::path::Path) -> u64 {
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
pub(crate) fn recordings_dir() -> PathBuf {
    std::env::temp_dir().join(format!("formation-load-{}", std::process::id()))
}

/// Starts a server; `node` names a cluster node, which records into a
/// folder of its own.
pub(crate) fn start_server(args: &Args, extra: &[String], node: Option<&str>) -> Result<(Child, String), String> {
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
        .args(if args.no_admission { &["--no-admission", "true"][..] } else { &[] })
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

/// What the tool started: servers (or cluster nodes), and NATS.
pub(crate) struct Started {
    pub(crate) servers: Vec<(Child, String)>,
    pub(crate) nats: Option<(Child, PathBuf)>,
}

/// Starts NATS with JetStream and `n` nodes on it.
pub(crate) fn start_cluster(args: &Args, n: usize) -> Result<Started, String> {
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

/// Stops the servers the tool started (SIGTERM, then waits) and NATS.
pub(crate) fn stop_all(children: &mut [Child], nats: Option<(Child, PathBuf)>) {
    for c in children.iter_mut() {
        let _ = formation_server::os::terminate(c.id());
    }
    let t = Instant::now();
    for c in children.iter_mut() {
        let _ = c.wait();
    }
    if !children.is_empty() {
        eprintln!("servers stopped {:.2} s after SIGTERM", t.elapsed().as_secs_f64());
    }
    if let Some((mut c, store)) = nats {
        let _ = c.kill();
        let _ = c.wait();
        let _ = std::fs::remove_dir_all(store);
    }
}

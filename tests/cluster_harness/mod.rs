//! A real cluster for the tests: Debian's `nats-server` with JetStream on
//! an ephemeral port and a folder of its own, and `formation-server`
//! nodes as separate processes (so that one can be killed with SIGKILL or
//! stopped with SIGTERM), each on an ephemeral port it reports on stdout.

#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

/// A new, empty folder under the system's temporary folder.
pub fn temp_dir(what: &str) -> PathBuf {
    use std::sync::atomic::{AtomicU64, Ordering};
    static N: AtomicU64 = AtomicU64::new(0);
    let d = std::env::temp_dir().join(format!(
        "formation-cluster-{}-{}-{what}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The `nats-server` to run: `$NATS_SERVER`, or on the `PATH`, or where
/// Debian's package puts it.
fn nats_binary() -> PathBuf {
    if let Some(p) = std::env::var_os("NATS_SERVER") {
        return p.into();
    }
    let path = std::env::var_os("PATH").unwrap_or_default();
    for dir in std::env::split_paths(&path).chain([PathBuf::from("/usr/sbin"), PathBuf::from("/usr/bin")]) {
        let p = dir.join("nats-server");
        if p.is_file() {
            return p;
        }
    }
    panic!("nats-server is not installed: `apt-get install nats-server` (.ci/run does), or set NATS_SERVER");
}

/// A free TCP port on loopback (bound and let go: a tiny race, which the
/// NATS server's own start-up check would show).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

pub struct Nats {
    child: Option<Child>,
    pub port: u16,
    pub dir: PathBuf,
    extra: Vec<String>,
}

impl Nats {
    pub fn start() -> Nats {
        Nats::start_with(&[])
    }

    /// With more flags for nats-server (`--user`, `--pass`).
    pub fn start_with(extra: &[&str]) -> Nats {
        let dir = temp_dir("nats");
        let mut n = Nats { child: None, port: free_port(), dir, extra: extra.iter().map(|s| s.to_string()).collect() };
        n.spawn();
        n
    }

    pub fn url(&self) -> String {
        format!("nats://127.0.0.1:{}", self.port)
    }

    fn spawn(&mut self) {
        let log = std::fs::File::create(self.dir.join("nats.log")).unwrap();
        let child = Command::new(nats_binary())
            .args(["-a", "127.0.0.1", "-p", &self.port.to_string(), "-js", "-sd"])
            .arg(self.dir.join("store"))
            .args(&self.extra)
            .stdout(log.try_clone().unwrap())
            .stderr(log)
            .spawn()
            .expect("nats-server starts");
        self.child = Some(child);
        let deadline = Instant::now() + Duration::from_secs(10);
        while std::net::TcpStream::connect(("127.0.0.1", self.port)).is_err() {
            assert!(
                Instant::now() < deadline,
                "nats-server did not listen: {}",
                std::fs::read_to_string(self.dir.join("nats.log")).unwrap_or_default()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Stops the server (SIGKILL) and starts it again on the same port
    /// and store, after `down`.
    pub fn restart(&mut self, down: Duration) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
        std::thread::sleep(down);
        self.spawn();
    }
}

impl Drop for Nats {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

pub struct Node {
    pub name: String,
    pub addr: SocketAddr,
    child: Option<Child>,
    pub recordings: PathBuf,
    pub log: PathBuf,
}

impl Node {
    /// Starts node `name` on `nats`, with `extra` flags, and waits until it
    /// says where it listens.
    pub fn start(name: &str, nats: &str, extra: &[&str]) -> Node {
        let recordings = temp_dir(&format!("recordings-{name}"));
        let log = recordings
            .parent()
            .unwrap()
            .join(format!("{}-{name}.log", recordings.file_name().unwrap().to_string_lossy()));
        let err = std::fs::File::create(&log).unwrap();
        let mut child = Command::new(env!("CARGO_BIN_EXE_formation-server"))
            .args(["--listen", "127.0.0.1:0", "--nats-url", nats, "--node-name", name, "--no-demo"])
            .args(["--session-creates-per-second", "100000", "--commands-per-second", "100000", "--step-threads", "1"])
            // Debug nodes beside the CI's container build would be refused at
            // random (late ticks); the door has tests of its own.
            .args(["--no-admission", "true"])
            .arg("--recordings-dir")
            .arg(&recordings)
            .args(extra)
            .env("RUST_LOG", "info,formation_server::cluster=debug")
            .stdout(Stdio::piped())
            .stderr(err)
            .spawn()
            .expect("formation-server starts");
        let stdout = child.stdout.take().unwrap();
        let mut lines = BufReader::new(stdout).lines();
        let addr = loop {
            match lines.next() {
                Some(Ok(line)) => {
                    if let Some(rest) = line.split("listening on http://").nth(1) {
                        break rest.trim().parse::<SocketAddr>().unwrap();
                    }
                }
                _ => panic!("node {name} did not start: {}", std::fs::read_to_string(&log).unwrap_or_default()),
            }
        };
        // The rest of stdout is drained, so that the node never blocks on it.
        std::thread::spawn(move || for _ in lines {});
        Node { name: name.to_string(), addr, child: Some(child), recordings, log }
    }

    pub fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.addr)
    }

    pub fn ws_url(&self, path: &str) -> String {
        format!("ws://{}{path}", self.addr)
    }

    pub fn pid(&self) -> i32 {
        self.child.as_ref().unwrap().id() as i32
    }

    /// SIGKILL: no goodbye, no handing over.
    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// SIGTERM, then waits for the process to exit (at most `within`);
    /// returns whether it exited successfully.
    pub fn terminate(&mut self, within: Duration) -> bool {
        let Some(mut c) = self.child.take() else { return false };
        let _ = formation_server::os::terminate(c.id());
        let deadline = Instant::now() + within;
        loop {
            if let Some(status) = c.try_wait().unwrap() {
                return status.success();
            }
            if Instant::now() > deadline {
                let _ = c.kill();
                let _ = c.wait();
                return false;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// The node's log, without its colours.
    pub fn log_text(&self) -> String {
        let raw = std::fs::read_to_string(&self.log).unwrap_or_default();
        let mut out = String::with_capacity(raw.len());
        let mut chars = raw.chars();
        while let Some(ch) = chars.next() {
            if ch == '\x1b' {
                for c in chars.by_ref() {
                    if c.is_ascii_alphabetic() {
                        break;
                    }
                }
            } else {
                out.push(ch);
            }
        }
        out
    }
}

impl Drop for Node {
    fn drop(&mut self) {
        self.kill();
    }
}

/// A NATS server and three nodes, `a`, `b` and `c`.
pub struct Cluster {
    pub nats: Nats,
    pub nodes: Vec<Node>,
    pub http: reqwest::Client,
}

impl Cluster {
    pub async fn start(n: usize, extra: &[&str]) -> Cluster {
        let nats = Nats::start();
        let url = nats.url();
        let names = ["a", "b", "c", "d", "e"];
        let nodes = names[..n].iter().map(|name| Node::start(name, &url, extra)).collect();
        let c =
            Cluster { nats, nodes, http: reqwest::Client::builder().timeout(Duration::from_secs(30)).build().unwrap() };
        c.wait_for_nodes(n).await;
        c
    }

    pub fn node(&self, name: &str) -> &Node {
        self.nodes.iter().find(|n| n.name == name).unwrap_or_else(|| panic!("no node {name}"))
    }

    pub fn node_mut(&mut self, name: &str) -> &mut Node {
        self.nodes.iter_mut().find(|n| n.name == name).unwrap()
    }

    /// Waits until every node still running sees `n` live nodes.
    pub async fn wait_for_nodes(&self, n: usize) {
        let running: Vec<&Node> = self.nodes.iter().filter(|n| n.child.is_some()).collect();
        wait_for_nodes(&self.http, &running, n).await;
    }

    /// Sends a request to `node`: the status and the body as JSON (null
    /// for an empty body).
    pub async fn call(&self, node: &Node, method: &str, path: &str, body: Option<Value>) -> (u16, Value) {
        let m = reqwest::Method::from_bytes(method.as_bytes()).unwrap();
        let mut req = self.http.request(m, node.url(path));
        if let Some(b) = body {
            req = req.json(&b);
        }
        let resp = match req.send().await {
            Ok(r) => r,
            Err(e) => return (0, Value::String(e.to_string())),
        };
        let status = resp.status().as_u16();
        let text = resp.text().await.unwrap_or_default();
        let value =
            if text.is_empty() { Value::Null } else { serde_json::from_str(&text).unwrap_or(Value::String(text)) };
        (status, value)
    }

    pub async fn get(&self, node: &Node, path: &str) -> Value {
        let (status, v) = self.call(node, "GET", path, None).await;
        assert_eq!(status, 200, "GET {path} on {}: {v}", node.name);
        v
    }

    /// Creates a session through `node`; its id and the node that runs it.
    pub async fn create(&self, node: &Node, spec: Value) -> (u64, String) {
        let (status, v) = self.call(node, "POST", "/v1/sessions", Some(spec.clone())).await;
        assert_eq!(status, 201, "create {spec} on {}: {v}", node.name);
        (v["id"].as_u64().unwrap(), v["node"].as_str().unwrap().to_string())
    }
}

/// Waits (up to 15 s) until each of `nodes` sees `n` live nodes in
/// `GET /v1/cluster`.
pub async fn wait_for_nodes(http: &reqwest::Client, nodes: &[&Node], n: usize) {
    let deadline = Instant::now() + Duration::from_secs(15);
    loop {
        let mut all = true;
        for node in nodes {
            let seen = match http.get(node.url("/v1/cluster")).send().await {
                Ok(r) => r.json::<Value>().await.ok().and_then(|v| v["nodes"].as_array().map(|a| a.len())).unwrap_or(0),
                Err(_) => 0,
            };
            all &= seen == n;
        }
        if all {
            return;
        }
        assert!(Instant::now() < deadline, "the nodes did not all see {n} nodes");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// A metric's value in a Prometheus text page.
pub fn metric(text: &str, name: &str) -> Option<f64> {
    text.lines()
        .find(|l| l.starts_with(name) && l[name.len()..].starts_with(' '))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
}

pub fn read_file(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap()
}

//! A real server on an ephemeral port for the integration tests, with an
//! HTTP client and a WebSocket client. Nothing here is a mock: the tests
//! talk to `formation_server::run` over loopback sockets.

#![allow(dead_code)]

pub mod recordings;

use std::net::SocketAddr;
use std::time::Duration;

use formation_server::{self as server, Config};
use futures_util::{SinkExt, StreamExt};
use serde_json::{json, Value};
use tokio::net::TcpStream;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};

/// How often [`eventually`] looks again.
const POLL: Duration = Duration::from_millis(20);

/// Polls `probe` until it gives `Some`, and returns what it gave; panics
/// saying `what` was not seen when `within` passes first. The one way the
/// tests wait for a state: no sleep that guesses how long it takes.
pub async fn eventually<T, F, Fut>(what: &str, within: Duration, mut probe: F) -> T
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Option<T>>,
{
    let deadline = std::time::Instant::now() + within;
    loop {
        if let Some(v) = probe().await {
            return v;
        }
        assert!(std::time::Instant::now() < deadline, "not within {within:?}: {what}");
        tokio::time::sleep(POLL).await;
    }
}

/// [`eventually`] for tests without a runtime.
pub fn eventually_blocking<T>(what: &str, within: Duration, mut probe: impl FnMut() -> Option<T>) -> T {
    let deadline = std::time::Instant::now() + within;
    loop {
        if let Some(v) = probe() {
            return v;
        }
        assert!(std::time::Instant::now() < deadline, "not within {within:?}: {what}");
        std::thread::sleep(POLL);
    }
}

pub struct TestServer {
    pub addr: SocketAddr,
    pub http: reqwest::Client,
    stop: Option<oneshot::Sender<()>>,
    pub handle: Option<JoinHandle<std::io::Result<()>>>,
}

/// A config for tests: no demo session unless asked; recordings in a
/// folder of the test's own.
pub fn test_config() -> Config {
    let recorder =
        formation_server::sinks::recorder::RecorderConfig { dir: temp_dir("recordings"), ..Default::default() };
    let mut cfg = Config { demo: false, recorder: Some(recorder), ..Config::default() };
    // Tests create sessions as fast as they can; the creation rate limit
    // has its own test.
    cfg.limits.session_creates_per_second = 1e6;
    // Test servers are debug builds sharing the machine with other tests
    // (and, in CI, the container build): the door would shut at random.
    // Admission has tests of its own (`tests/admission.rs`).
    cfg.admission.disabled = true;
    cfg
}

/// A new, empty folder under the system's temporary folder.
pub fn temp_dir(what: &str) -> std::path::PathBuf {
    use std::sync::atomic::{AtomicU64, Ordering};
    static N: AtomicU64 = AtomicU64::new(0);
    let d = std::env::temp_dir().join(format!(
        "formation-test-{}-{}-{what}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

impl TestServer {
    pub async fn start(config: Config) -> Self {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (stop, stopped) = oneshot::channel::<()>();
        let handle = tokio::spawn(server::run(listener, config, async move {
            let _ = stopped.await;
        }));
        let http = reqwest::Client::builder().timeout(Duration::from_secs(30)).build().unwrap();
        TestServer { addr, http, stop: Some(stop), handle: Some(handle) }
    }

    pub fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.addr)
    }

    pub fn ws_url(&self, path: &str) -> String {
        format!("ws://{}{path}", self.addr)
    }

    /// Sends a request and returns the status and the body as JSON (null
    /// for an empty body).
    pub async fn call(&self, method: &str, path: &str, body: Option<Value>) -> (u16, Value) {
        let m = reqwest::Method::from_bytes(method.as_bytes()).unwrap();
        let mut req = self.http.request(m, self.url(path));
        if let Some(b) = body {
            req = req.json(&b);
        }
        let resp = req.send().await.unwrap();
        let status = resp.status().as_u16();
        let text = resp.text().await.unwrap();
        let value =
            if text.is_empty() { Value::Null } else { serde_json::from_str(&text).unwrap_or(Value::String(text)) };
        (status, value)
    }

    pub async fn get(&self, path: &str) -> Value {
        let (status, v) = self.call("GET", path, None).await;
        assert_eq!(status, 200, "GET {path}: {v}");
        v
    }

    /// Creates a session and returns its id.
    pub async fn create(&self, spec: Value) -> u64 {
        let (status, v) = self.call("POST", "/v1/sessions", Some(spec.clone())).await;
        assert_eq!(status, 201, "create {spec}: {v}");
        v["id"].as_u64().unwrap()
    }

    /// A Foxglove WebSocket connection, offering its subprotocol.
    pub async fn foxglove(&self, path: &str) -> Result<Ws, tokio_tungstenite::tungstenite::Error> {
        use tokio_tungstenite::tungstenite::client::IntoClientRequest;
        let mut req = self.ws_url(path).into_client_request().unwrap();
        req.headers_mut().insert("Sec-WebSocket-Protocol", "foxglove.websocket.v1".parse().unwrap());
        let (stream, resp) = tokio_tungstenite::connect_async_with_config(req, None, true).await?;
        assert_eq!(resp.headers()["sec-websocket-protocol"], "foxglove.websocket.v1");
        Ok(Ws { stream })
    }

    pub async fn ws(&self, path: &str) -> Ws {
        let (stream, _) = tokio_tungstenite::connect_async_with_config(self.ws_url(path), None, true).await.unwrap();
        Ws { stream }
    }

    /// Asks the server to stop and waits for `run` to return.
    pub async fn stop(&mut self) -> Duration {
        let t = std::time::Instant::now();
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(h) = self.handle.take() {
            h.await.unwrap().unwrap();
        }
        t.elapsed()
    }
}

impl Drop for TestServer {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
    }
}

pub struct Ws {
    pub stream: WebSocketStream<MaybeTlsStream<TcpStream>>,
}

impl Ws {
    pub async fn send(&mut self, v: Value) {
        self.stream.send(Message::Text(v.to_string().into())).await.unwrap();
    }

    /// The next text message as JSON, within `timeout`.
    pub async fn next_json(&mut self, timeout: Duration) -> Option<Value> {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            match tokio::time::timeout_at(deadline, self.stream.next()).await {
                Ok(Some(Ok(Message::Text(t)))) => return Some(serde_json::from_str(&t).unwrap()),
                Ok(Some(Ok(_))) => continue,
                _ => return None,
            }
        }
    }

    /// The next message of type `kind` (others are skipped), within `timeout`.
    pub async fn next_of(&mut self, kind: &str, timeout: Duration) -> Option<Value> {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(tokio::time::Instant::now());
            let m = self.next_json(left).await?;
            if m["type"] == kind {
                return Some(m);
            }
        }
    }

    /// The next message answering `request_id` (an ack or an error).
    pub async fn reply_to(&mut self, request_id: &Value, timeout: Duration) -> Value {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(tokio::time::Instant::now());
            let m = self.next_json(left).await.unwrap_or_else(|| panic!("no reply to {request_id}"));
            if (m["type"] == "ack" || m["type"] == "error") && &m["request_id"] == request_id {
                return m;
            }
        }
    }

    /// Reads until the server closes; returns the close code.
    pub async fn close_code(&mut self, timeout: Duration) -> Option<u16> {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            match tokio::time::timeout_at(deadline, self.stream.next()).await {
                Ok(Some(Ok(Message::Close(frame)))) => return frame.map(|f| u16::from(f.code)),
                Ok(Some(Ok(_))) => continue,
                _ => return None,
            }
        }
    }
}

/// A small session that settles quickly: the paper's Fig. 6 diamond.
pub fn diamond(rate_hz: f64) -> Value {
    json!({ "preset": "paper-fig6-diamond", "rate_hz": rate_hz })
}

/// Resident memory of this process, bytes (Linux).
pub fn rss_bytes() -> u64 {
    let statm = std::fs::read_to_string("/proc/self/statm").unwrap();
    let pages: u64 = statm.split_whitespace().nth(1).unwrap().parse().unwrap();
    pages * 4096
}

/// The real `formation-server` binary as a child process, killed when
/// dropped (if the test has not ended it), with the URL it listens on.
pub struct Spawned {
    pub process: std::process::Child,
    pub base: String,
}

impl Drop for Spawned {
    fn drop(&mut self) {
        let _ = self.process.kill();
        let _ = self.process.wait();
    }
}

/// Starts the binary on an ephemeral loopback port, without the demo and
/// logging warnings only, with `args` besides; returns once it has printed
/// the URL it listens on.
pub fn spawn_server<I, S>(args: I) -> Spawned
where
    I: IntoIterator<Item = S>,
    S: AsRef<std::ffi::OsStr>,
{
    spawn_server_with(args, |_| {})
}

/// [`spawn_server`], with the command set up further by `configure`.
pub fn spawn_server_with<I, S>(args: I, configure: impl FnOnce(&mut std::process::Command)) -> Spawned
where
    I: IntoIterator<Item = S>,
    S: AsRef<std::ffi::OsStr>,
{
    let mut command = std::process::Command::new(env!("CARGO_BIN_EXE_formation-server"));
    // Without admission, as `test_config` says why.
    command.args(["--listen", "127.0.0.1:0", "--no-demo", "true", "--no-admission", "true"]).args(args);
    configure(&mut command);
    spawn_command(command)
}

/// The binary with exactly `args` (its own `--listen` among them).
pub fn spawn_server_exactly<I, S>(args: I) -> Spawned
where
    I: IntoIterator<Item = S>,
    S: AsRef<std::ffi::OsStr>,
{
    let mut command = std::process::Command::new(env!("CARGO_BIN_EXE_formation-server"));
    command.args(args);
    spawn_command(command)
}

/// Starts `command`, a server that prints where it listens, and reads
/// that from its first line.
pub fn spawn_command(mut command: std::process::Command) -> Spawned {
    use std::io::BufRead;
    command.env("RUST_LOG", "warn").stdout(std::process::Stdio::piped());
    let mut process = command.spawn().expect("the server binary starts");
    let mut lines = std::io::BufReader::new(process.stdout.take().expect("piped stdout")).lines();
    let first = lines.next().expect("the server prints its URL").expect("stdout is text");
    std::thread::spawn(move || for _ in lines {});
    let base =
        first.rsplit_once("listening on ").unwrap_or_else(|| panic!("unexpected first line {first:?}")).1.to_string();
    Spawned { process, base }
}

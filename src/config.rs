//! The server's settings: limits, timings and the listen address, from
//! flags, environment variables and an optional TOML file, in that order of
//! precedence, over documented defaults; and the checks of the limits that
//! every edge applies to what it receives.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::Parser;

use crate::session::{SessionError, SessionLimits};
use serde::{Deserialize, Serialize};

/// Limits on what clients may ask for. Each has a clear error when hit.
#[derive(Debug, Clone, PartialEq)]
pub struct Limits {
    /// Sessions that may exist at once (running, paused, failed or ended but
    /// not yet deleted). Default 2,000.
    pub max_sessions: usize,
    /// Vehicles in one session. Default 10,000.
    pub max_vehicles: usize,
    /// Obstacles in one session. Default 10,000.
    pub max_obstacles: usize,
    /// Vehicles over all sessions: the memory and CPU budget. Default
    /// 1,000,000 (about 4 GB, measured in docs/reliability.md; a core steps
    /// about 10 M vehicle-steps a second).
    pub max_total_vehicles: usize,
    /// Obstacles over all sessions. Default 1,000,000.
    pub max_total_obstacles: usize,
    /// Sessions one client address may create per second (bursts of twice
    /// that). Default 5.
    pub session_creates_per_second: f64,
    /// Vertices in one polygon or polyline. Default 4,096 (the core's own cap).
    pub max_vertices: usize,
    /// Waypoints in one leader path. Default 10,000 (the core's own cap).
    pub max_waypoints: usize,
    /// Slowest step rate, Hz. Default 1.
    pub min_rate_hz: f64,
    /// Fastest step rate, Hz. Default 1,000.
    pub max_rate_hz: f64,
    /// Largest real-time factor. Default 100.
    pub max_real_time_factor: f64,
    /// Largest HTTP request body, bytes. Default 4 MiB.
    pub max_body_bytes: usize,
    /// Largest WebSocket message from a client, bytes. Default 1 MiB.
    pub max_ws_message_bytes: usize,
    /// Commands per second one client may send (token bucket, with a burst
    /// of twice this). Default 200.
    pub commands_per_second: f64,
    /// WebSocket clients watching one session. Default 64.
    pub max_clients_per_session: usize,
    /// Steps one `advance` request may ask for. Default 1,000,000.
    pub max_advance_steps: u64,
    /// Fastest state frame rate a WebSocket client may ask for, Hz. Default 1,000.
    pub max_frame_rate_hz: f64,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_sessions: 2_000,
            max_total_vehicles: 1_000_000,
            max_total_obstacles: 1_000_000,
            session_creates_per_second: 5.0,
            max_vehicles: 10_000,
            max_obstacles: 10_000,
            max_vertices: formation_core::obstacles::MAX_VERTICES,
            max_waypoints: formation_core::leader::MAX_WAYPOINTS,
            min_rate_hz: 1.0,
            max_rate_hz: 1_000.0,
            max_real_time_factor: 100.0,
            max_body_bytes: 4 << 20,
            max_ws_message_bytes: 1 << 20,
            commands_per_second: 200.0,
            max_clients_per_session: 64,
            max_advance_steps: 1_000_000,
            max_frame_rate_hz: 1_000.0,
        }
    }
}

/// The smallest real-time factor: a thousandth of real time (at 1 Hz, a
/// tick every 1,000 s).
pub const MIN_REAL_TIME_FACTOR: f64 = 1e-3;

impl Limits {
    /// The limits a session enforces itself.
    pub fn session(&self) -> SessionLimits {
        SessionLimits { max_obstacles: self.max_obstacles, max_advance_steps: self.max_advance_steps }
    }

    pub fn check_rate(&self, field: &str, rate_hz: f64) -> Result<f64, SessionError> {
        if !(rate_hz >= self.min_rate_hz && rate_hz <= self.max_rate_hz) {
            return Err(SessionError::limit(
                field,
                format!("must be between {} and {} Hz, got {rate_hz}", self.min_rate_hz, self.max_rate_hz),
            ));
        }
        Ok(rate_hz)
    }

    /// A real-time factor from [`MIN_REAL_TIME_FACTOR`] to the largest
    /// allowed: smaller ones would make a tick's period (one over rate
    /// times factor) longer than a clock can count.
    pub fn check_real_time_factor(&self, field: &str, rtf: f64) -> Result<f64, SessionError> {
        if !(rtf >= MIN_REAL_TIME_FACTOR && rtf <= self.max_real_time_factor) {
            return Err(SessionError::limit(
                field,
                format!("must be between {MIN_REAL_TIME_FACTOR} and {}, got {rtf}", self.max_real_time_factor),
            ));
        }
        Ok(rtf)
    }

    pub fn check_frame_rate(&self, field: &str, rate: f64) -> Result<f64, SessionError> {
        if !(rate > 0.0 && rate <= self.max_frame_rate_hz) {
            return Err(SessionError::limit(
                field,
                format!("must be above 0 and at most {}, got {rate}", self.max_frame_rate_hz),
            ));
        }
        Ok(rate)
    }

    pub fn check_waypoints(&self, field: &str, n: usize) -> Result<(), SessionError> {
        if n > self.max_waypoints {
            return Err(SessionError::limit(field, format!("at most {} waypoints, got {n}", self.max_waypoints)));
        }
        Ok(())
    }

    pub fn check_vertices(&self, field: &str, n: usize) -> Result<(), SessionError> {
        if n > self.max_vertices {
            return Err(SessionError::limit(field, format!("at most {} vertices, got {n}", self.max_vertices)));
        }
        Ok(())
    }
}

/// Names are for people: short and printable.
pub fn check_name(n: &str) -> Result<String, SessionError> {
    if n.chars().count() > 200 || n.chars().any(char::is_control) {
        return Err(SessionError::invalid("name", "at most 200 characters, none of them control characters"));
    }
    Ok(n.to_string())
}

/// The origins allowed to read recordings by default: Foxglove's web apps,
/// and pages served from this machine.
pub const DEFAULT_ORIGINS: &[&str] = &[
    "https://app.foxglove.dev",
    "https://studio.foxglove.dev",
    "https://embed.foxglove.dev",
    "http://localhost:*",
    "http://127.0.0.1:*",
    "http://[::1]:*",
];

/// Checks one allowed origin: `http(s)://host` with an optional port or `*`,
/// and nothing else (no path, no wildcard host).
fn check_origin(o: &str) -> Result<String, ConfigError> {
    let rest = o.strip_prefix("https://").or_else(|| o.strip_prefix("http://"));
    let ok = rest.is_some_and(|r| {
        // `[v6 address]` or a name, then an optional `:port` or `:*`.
        let (host, port) = if let Some(inner) = r.strip_prefix('[') {
            match inner.split_once(']') {
                Some((h, "")) => (h, None),
                Some((h, p)) => match p.strip_prefix(':') {
                    Some(p) => (h, Some(p)),
                    None => return false,
                },
                None => return false,
            }
        } else {
            match r.split_once(':') {
                Some((h, p)) => (h, Some(p)),
                None => (r, None),
            }
        };
        !host.is_empty()
            && !host.contains(['/', '*', '?', '#', '@', ' ', '[', ']'])
            && port.is_none_or(|p| p == "*" || (!p.is_empty() && p.len() <= 5 && p.bytes().all(|b| b.is_ascii_digit())))
    });
    if !ok {
        return Err(bad(
            "origins",
            format!("{o:?} is not an origin like https://app.foxglove.dev or http://localhost:*"),
        ));
    }
    Ok(o.to_string())
}

/// Everything the server needs to run.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    /// Where to listen. Default 127.0.0.1:8080.
    pub listen: SocketAddr,
    pub limits: Limits,
    /// Start the demo session (Fig. 10, looping). Default on.
    pub demo: bool,
    /// A WebSocket client whose socket has accepted nothing for this long is
    /// closed. Default 10 s.
    pub ws_stall_timeout: Duration,
    /// Interval between keepalive pings. Default 15 s. A client that answers
    /// nothing for three intervals is closed.
    pub ws_ping_interval: Duration,
    /// Default frame rate of a WebSocket client that does not choose one, Hz. Default 25.
    pub ws_default_frame_rate_hz: f64,
    /// A tick that starts this long after its deadline is counted late. Default 5 ms.
    pub late_tick_threshold: Duration,
    /// Allow `POST /v1/sessions/{id}/fault`, which makes a session's task
    /// panic, to show that the rest of the server survives. Default off.
    pub fault_injection: bool,
    /// Threads one large session's step may use (a world of 16,384
    /// vehicles or more is cut into shares of at least 8,192; smaller ones
    /// step whole). 1 steps every world on one thread. Default: the cores
    /// the server may use.
    pub step_threads: usize,
    /// Log as JSON lines instead of text. Default off.
    pub log_json: bool,
    /// Where a server that must have tokens (it listens beyond loopback)
    /// and is given none keeps its own: the first start makes this file
    /// with one new admin token. Default none: such a server refuses to
    /// start. The container image sets it.
    pub auto_tokens_file: Option<PathBuf>,
    /// Browser origins that may open WebSockets, send commands and read
    /// recordings across origins (`GET`, `HEAD`, `Range`): exact origins,
    /// or `scheme://host:*` for any port. Default: Foxglove's web apps and
    /// this machine (`localhost`, `127.0.0.1`, `[::1]`, any port).
    pub origins: Vec<String>,
    /// Host names the server answers to besides the loopback names and the
    /// address it listens on (`Host` checked against DNS rebinding); `*`
    /// for any. Default none.
    pub allowed_hosts: Vec<String>,
    /// How sessions are recorded to MCAP; `None` records nothing.
    pub recorder: Option<crate::sinks::recorder::RecorderConfig>,
    /// Who may do what: API tokens and their roles.
    pub auth: Auth,
    /// Caps on connections, and how long a client may take to send a
    /// request's headers (or, idle, to start the next request).
    pub connections: ConnectionLimits,
    /// Serve TLS with this certificate chain and key (PEM files). Default none.
    pub tls: Option<TlsFiles>,
    /// Run as a node of a cluster on NATS. Default none: one server alone.
    pub cluster: Option<ClusterConfig>,
}

/// How a node joins its cluster (`--nats-url` and the settings beside it).
#[derive(Debug, Clone, PartialEq)]
pub struct ClusterConfig {
    /// The NATS servers, comma-separated (`nats://host:4222`, `tls://…`);
    /// a user and password or a token may be in the URL.
    pub nats_url: String,
    /// This node's name in the cluster: letters, digits, `-` and `_`, at
    /// most 64. Default: the host name.
    pub node: String,
    /// A NATS credentials file (a JWT and an NKey seed).
    pub creds: Option<PathBuf>,
    /// A PEM file of the CAs that sign the NATS servers' certificates;
    /// implies TLS.
    pub ca: Option<PathBuf>,
    /// A client certificate and its key for NATS (PEM), when the servers
    /// ask for one.
    pub client_cert: Option<TlsFiles>,
    /// How long a node waits for NATS at start before it gives up. Default 30 s.
    pub connect_timeout: Duration,
}

/// The most characters a node name may have.
pub const MAX_NODE_NAME: usize = 64;

/// Checks a node name: it is a token of NATS subjects and a key of the
/// cluster's buckets.
pub fn check_node_name(name: &str) -> Result<(), String> {
    if name.is_empty() || name.len() > MAX_NODE_NAME {
        return Err(format!("1 to {MAX_NODE_NAME} characters, got {}", name.len()));
    }
    if let Some(c) = name.chars().find(|c| !(c.is_ascii_alphanumeric() || *c == '-' || *c == '_')) {
        return Err(format!("only letters, digits, '-' and '_'; {c:?} is not allowed"));
    }
    Ok(())
}

/// The default node name: the host name, with what a node name may not
/// hold replaced by `-`.
fn default_node_name() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .or_else(|_| std::fs::read_to_string("/etc/hostname"))
        .unwrap_or_default();
    let name: String = host
        .trim()
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '-' })
        .take(MAX_NODE_NAME)
        .collect();
    if name.is_empty() {
        "node".into()
    } else {
        name
    }
}

/// A certificate chain and its private key, PEM files.
#[derive(Debug, Clone, PartialEq)]
pub struct TlsFiles {
    pub cert: PathBuf,
    pub key: PathBuf,
}

/// What a token lets its holder do; each role may do what the ones before
/// it may.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Role {
    /// Read and stream: every `GET`, our WebSocket and Foxglove's without
    /// commands.
    Viewer,
    /// Also command sessions: the leader, obstacles, pause, settings,
    /// advance; commands over both WebSockets.
    Operator,
    /// Also create and delete sessions and delete recordings.
    Admin,
}

impl std::str::FromStr for Role {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "viewer" => Ok(Role::Viewer),
            "operator" => Ok(Role::Operator),
            "admin" => Ok(Role::Admin),
            _ => Err(format!("no role {s:?}: the roles are viewer, operator and admin")),
        }
    }
}

impl std::fmt::Display for Role {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Role::Viewer => "viewer",
            Role::Operator => "operator",
            Role::Admin => "admin",
        })
    }
}

/// The caps and deadlines of connections.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConnectionLimits {
    /// Open connections in all. Default 8,192.
    pub max_total: usize,
    /// Open connections from one client address. Default 512.
    pub max_per_address: usize,
    /// To send a request's headers, or (idle) to start the next request. Default 10 s.
    pub header_read_timeout: Duration,
}

/// Tokens shorter than this are refused: a token is a secret to guess.
pub const MIN_TOKEN_CHARS: usize = 16;

/// The most threads `step_threads` may name.
pub const MAX_STEP_THREADS: usize = 64;

/// The API tokens. With none, the server is open to whoever reaches it,
/// which it allows only on a loopback address unless told
/// `insecure_no_auth`. Its `Debug` never shows a token.
#[derive(Clone, Default, PartialEq)]
pub struct Auth {
    tokens: Vec<(Role, String)>,
    pub insecure_no_auth: bool,
}

impl std::fmt::Debug for Auth {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let roles: Vec<Role> = self.tokens.iter().map(|t| t.0).collect();
        f.debug_struct("Auth").field("tokens", &roles).field("insecure_no_auth", &self.insecure_no_auth).finish()
    }
}

impl Auth {
    /// Tokens and their roles; each token at least [`MIN_TOKEN_CHARS`]
    /// long and given once.
    pub fn new(tokens: Vec<(Role, String)>) -> Result<Self, String> {
        for (i, (_, t)) in tokens.iter().enumerate() {
            if t.chars().count() < MIN_TOKEN_CHARS {
                return Err(format!("token {} is shorter than {MIN_TOKEN_CHARS} characters", i + 1));
            }
            if t.chars().any(|c| c.is_whitespace() || c.is_control()) {
                return Err(format!("token {} has a space or a control character", i + 1));
            }
            if tokens[..i].iter().any(|(_, u)| u == t) {
                return Err(format!("token {} is given twice", i + 1));
            }
        }
        Ok(Auth { tokens, insecure_no_auth: false })
    }

    /// Whether every request is let in (no tokens).
    pub fn open(&self) -> bool {
        self.tokens.is_empty()
    }

    /// The role of a token, comparing in constant time per token.
    pub fn role(&self, token: &str) -> Option<Role> {
        let mut found = None;
        for (role, t) in &self.tokens {
            if constant_time_eq(t.as_bytes(), token.as_bytes()) {
                found = Some(*role);
            }
        }
        found
    }

    /// `ROLE TOKEN` lines (`#` comments, blank lines), or the same
    /// comma-separated as `ROLE:TOKEN` (the environment's form).
    pub fn parse_lines(text: &str, source: &str) -> Result<Vec<(Role, String)>, String> {
        let mut out = Vec::new();
        for (n, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let (role, token) =
                line.split_once(char::is_whitespace).ok_or_else(|| format!("{source}:{}: want `ROLE TOKEN`", n + 1))?;
            out.push((role.parse().map_err(|e| format!("{source}:{}: {e}", n + 1))?, token.trim().to_string()));
        }
        Ok(out)
    }

    pub fn parse_list(list: &str) -> Result<Vec<(Role, String)>, String> {
        list.split(',')
            .map(str::trim)
            .filter(|e| !e.is_empty())
            .enumerate()
            .map(|(i, e)| {
                let (role, token) = e.split_once(':').ok_or_else(|| format!("entry {}: want ROLE:TOKEN", i + 1))?;
                Ok((role.trim().parse()?, token.trim().to_string()))
            })
            .collect()
    }

    /// Whether a server on `addr` must have tokens before it may start:
    /// it has none, `addr` is beyond loopback, and it was not told to
    /// serve open.
    pub fn wanted_on(&self, addr: SocketAddr) -> bool {
        self.open() && !addr.ip().is_loopback() && !self.insecure_no_auth
    }

    /// Why the server must not start on `addr` with these settings, if it
    /// must not.
    pub fn refusal(&self, addr: SocketAddr) -> Option<String> {
        self.wanted_on(addr).then(|| {
            format!(
                "refusing to listen on {addr} with no API tokens: anyone who can reach it could drive and delete every session. \
                 Give tokens (--tokens-file FILE, or FORMATION_TOKENS=role:token,...), have the first start make one \
                 (--auto-tokens-file FILE), listen on a loopback address (127.0.0.1), or pass --insecure-no-auth true \
                 to serve it open anyway"
            )
        })
    }
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

impl Default for Config {
    fn default() -> Self {
        Self {
            listen: SocketAddr::from(([127, 0, 0, 1], 8080)),
            limits: Limits::default(),
            demo: true,
            ws_stall_timeout: Duration::from_secs(10),
            ws_ping_interval: Duration::from_secs(15),
            ws_default_frame_rate_hz: 25.0,
            late_tick_threshold: Duration::from_millis(5),
            fault_injection: false,
            step_threads: std::thread::available_parallelism().map_or(1, |n| n.get()).min(MAX_STEP_THREADS),
            log_json: false,
            auto_tokens_file: None,
            origins: DEFAULT_ORIGINS.iter().map(|s| s.to_string()).collect(),
            allowed_hosts: Vec::new(),
            recorder: Some(crate::sinks::recorder::RecorderConfig::default()),
            auth: Auth::default(),
            connections: ConnectionLimits {
                max_total: 8192,
                max_per_address: 512,
                header_read_timeout: Duration::from_secs(10),
            },
            tls: None,
            cluster: None,
        }
    }
}

/// Every setting of `formation-server serve` (the default command), declared
/// once: each field is a flag (`--max-sessions`), an environment variable
/// (`FORMATION_MAX_SESSIONS`) and a key of the TOML file (`max_sessions`).
/// Flags win over the environment (clap), which wins over the file
/// ([`ServeArgs::over`]); unknown keys in the file are an error, so that a
/// misspelt setting is not silently ignored.
#[derive(Debug, Parser, Default, Serialize, Deserialize)]
#[command(about = "Run the formation session server")]
#[serde(deny_unknown_fields)]
pub struct ServeArgs {
    /// TOML file with settings (keys as the flags below, with `_`). Flags and
    /// environment variables override it.
    #[arg(long, env = "FORMATION_CONFIG")]
    #[serde(skip)]
    pub config: Option<PathBuf>,
    /// Address to listen on [default: 127.0.0.1:8080].
    #[arg(long, env = "FORMATION_LISTEN")]
    pub listen: Option<SocketAddr>,
    /// Do not start the demo session.
    #[arg(long, num_args = 0..=1, default_missing_value = "true", env = "FORMATION_NO_DEMO")]
    pub no_demo: Option<bool>,
    /// Most sessions at once [default: 2000].
    #[arg(long, env = "FORMATION_MAX_SESSIONS")]
    pub max_sessions: Option<usize>,
    /// Most vehicles per session [default: 10000].
    #[arg(long, env = "FORMATION_MAX_VEHICLES")]
    pub max_vehicles: Option<usize>,
    /// Most vehicles over all sessions, the memory and CPU budget [default: 1000000].
    #[arg(long, env = "FORMATION_MAX_TOTAL_VEHICLES")]
    pub max_total_vehicles: Option<usize>,
    /// Most obstacles over all sessions [default: 1000000].
    #[arg(long, env = "FORMATION_MAX_TOTAL_OBSTACLES")]
    pub max_total_obstacles: Option<usize>,
    /// Sessions one client address may create per second, in bursts of twice that [default: 5].
    #[arg(long, env = "FORMATION_SESSION_CREATES_PER_SECOND")]
    pub session_creates_per_second: Option<f64>,
    /// Most obstacles per session [default: 10000].
    #[arg(long, env = "FORMATION_MAX_OBSTACLES")]
    pub max_obstacles: Option<usize>,
    /// Most vertices per polygon or polyline [default: 4096, also the most allowed].
    #[arg(long, env = "FORMATION_MAX_VERTICES")]
    pub max_vertices: Option<usize>,
    /// Most waypoints per leader path [default: 10000, also the most allowed].
    #[arg(long, env = "FORMATION_MAX_WAYPOINTS")]
    pub max_waypoints: Option<usize>,
    /// Slowest step rate, Hz [default: 1].
    #[arg(long, env = "FORMATION_MIN_RATE_HZ")]
    pub min_rate_hz: Option<f64>,
    /// Fastest step rate, Hz [default: 1000].
    #[arg(long, env = "FORMATION_MAX_RATE_HZ")]
    pub max_rate_hz: Option<f64>,
    /// Largest real-time factor [default: 100].
    #[arg(long, env = "FORMATION_MAX_REAL_TIME_FACTOR")]
    pub max_real_time_factor: Option<f64>,
    /// Largest HTTP request body, bytes [default: 4194304].
    #[arg(long, env = "FORMATION_MAX_BODY_BYTES")]
    pub max_body_bytes: Option<usize>,
    /// Largest WebSocket message from a client, bytes [default: 1048576].
    #[arg(long, env = "FORMATION_MAX_WS_MESSAGE_BYTES")]
    pub max_ws_message_bytes: Option<usize>,
    /// Commands per second per client, burst twice this [default: 200].
    #[arg(long, env = "FORMATION_COMMANDS_PER_SECOND")]
    pub commands_per_second: Option<f64>,
    /// Most WebSocket clients per session [default: 64].
    #[arg(long, env = "FORMATION_MAX_CLIENTS_PER_SESSION")]
    pub max_clients_per_session: Option<usize>,
    /// Most steps per advance request [default: 1000000].
    #[arg(long, env = "FORMATION_MAX_ADVANCE_STEPS")]
    pub max_advance_steps: Option<u64>,
    /// Fastest WebSocket frame rate a client may ask for, Hz [default: 1000].
    #[arg(long, env = "FORMATION_MAX_FRAME_RATE_HZ")]
    pub max_frame_rate_hz: Option<f64>,
    /// Close a WebSocket client that has read nothing for this long, seconds [default: 10].
    #[arg(long, env = "FORMATION_WS_STALL_TIMEOUT")]
    pub ws_stall_timeout: Option<f64>,
    /// Keepalive ping interval, seconds [default: 15].
    #[arg(long, env = "FORMATION_WS_PING_INTERVAL")]
    pub ws_ping_interval: Option<f64>,
    /// Frame rate of a WebSocket client that does not choose one, Hz [default: 25].
    #[arg(long, env = "FORMATION_WS_DEFAULT_FRAME_RATE_HZ")]
    pub ws_default_frame_rate_hz: Option<f64>,
    /// Count a tick late when it starts this long after its deadline, milliseconds [default: 5].
    #[arg(long, env = "FORMATION_LATE_TICK_THRESHOLD_MS")]
    pub late_tick_threshold_ms: Option<f64>,
    /// Allow POST /v1/sessions/{id}/fault (makes that session panic; for tests).
    #[arg(long, num_args = 0..=1, default_missing_value = "true", env = "FORMATION_FAULT_INJECTION")]
    pub fault_injection: Option<bool>,
    /// Threads one large session's step may use, 1 to 64 (worlds of 16,384 vehicles or more are split) [default: the cores].
    #[arg(long, env = "FORMATION_STEP_THREADS")]
    pub step_threads: Option<usize>,
    /// Log JSON lines instead of text (the same as --log-format json).
    #[arg(long, num_args = 0..=1, default_missing_value = "true", env = "FORMATION_LOG_JSON")]
    pub log_json: Option<bool>,
    /// Logs as text (coloured only on a terminal, and not with NO_COLOR set) or json (one object a line, for log shippers) [default: text].
    #[arg(long, env = "FORMATION_LOG_FORMAT")]
    pub log_format: Option<String>,
    /// Folder for MCAP recordings [default: recordings].
    #[arg(long, env = "FORMATION_RECORDINGS_DIR")]
    pub recordings_dir: Option<PathBuf>,
    /// Record no session.
    #[arg(long, num_args = 0..=1, default_missing_value = "true", env = "FORMATION_NO_RECORD")]
    pub no_record: Option<bool>,
    /// Browser origins allowed to open WebSockets, send commands and read recordings, comma-separated; `scheme://host:*` allows any port [default: https://app.foxglove.dev, https://studio.foxglove.dev, https://embed.foxglove.dev, http://localhost:*, http://127.0.0.1:*, http://[::1]:*]. (`--recording-origins` is the old name.)
    #[arg(long, alias = "recording-origins", env = "FORMATION_ORIGINS")]
    #[serde(alias = "recording_origins")]
    pub origins: Option<String>,
    /// Host names the server answers to besides loopback names and its listen address, comma-separated (a name, or name:port); `*` for any [default: none].
    #[arg(long, env = "FORMATION_ALLOWED_HOSTS")]
    pub allowed_hosts: Option<String>,
    /// Recorded states per simulated second [default: 10].
    #[arg(long, env = "FORMATION_RECORD_RATE_HZ")]
    pub record_rate_hz: Option<f64>,
    /// Draw each vehicle's control as an arrow in the recorded /scene.
    #[arg(long, num_args = 0..=1, default_missing_value = "true", env = "FORMATION_SCENE_FORCES")]
    pub scene_forces: Option<bool>,
    /// Recording writers' CPU share: low (nice 10: recordings keep a share of a busy machine) or idle (SCHED_IDLE: only cores nothing else wants; a machine kept busy starves the recordings) [default: low].
    #[arg(long, env = "FORMATION_RECORDER_PRIORITY")]
    pub recorder_priority: Option<String>,
    /// How recordings' chunks are compressed: zstd (smallest), lz4 (about half the writers' CPU, 1.8 times the bytes) or none [default: zstd].
    #[arg(long, env = "FORMATION_RECORDING_COMPRESSION")]
    pub recording_compression: Option<String>,
    /// Start a new recording part past this many bytes [default: 1073741824].
    #[arg(long, env = "FORMATION_RECORDING_MAX_BYTES")]
    pub recording_max_bytes: Option<u64>,
    /// Start a new recording part after this many wall seconds [default: 3600].
    #[arg(long, env = "FORMATION_RECORDING_MAX_SECONDS")]
    pub recording_max_seconds: Option<f64>,
    /// Keep the recordings folder under this many bytes, deleting the oldest finished recordings first [default: 10737418240].
    #[arg(long, env = "FORMATION_RECORDINGS_MAX_TOTAL_BYTES")]
    pub recordings_max_total_bytes: Option<u64>,
    /// Delete finished recordings this many seconds after they were written [default: never].
    #[arg(long, env = "FORMATION_RECORDINGS_MAX_AGE_SECONDS")]
    pub recordings_max_age_seconds: Option<f64>,
    /// File of API tokens, one `ROLE TOKEN` a line (roles: viewer, operator, admin; `#` comments). Without tokens the server is open, which it allows only on a loopback address.
    #[arg(long, env = "FORMATION_TOKENS_FILE")]
    pub tokens_file: Option<PathBuf>,
    /// API tokens as `ROLE:TOKEN,ROLE:TOKEN` (for the environment; a file keeps them out of process listings).
    #[arg(long, env = "FORMATION_TOKENS", hide_env_values = true)]
    pub tokens: Option<String>,
    /// When the server listens beyond loopback and is given no tokens: keep them in this file, which the first start makes (mode 0600) with one new admin token, printed once with the dashboard's URL [default: none, such a server refuses to start; the container image sets /var/lib/formation/tokens].
    // Empty is allowed (and means none), to turn the image's default off.
    #[arg(long, env = "FORMATION_AUTO_TOKENS_FILE", value_parser = clap::builder::TypedValueParser::map(clap::builder::OsStringValueParser::new(), PathBuf::from))]
    pub auto_tokens_file: Option<PathBuf>,
    /// Serve a non-loopback address with no tokens: open to anyone who reaches it.
    #[arg(long, num_args = 0..=1, default_missing_value = "true", env = "FORMATION_INSECURE_NO_AUTH")]
    pub insecure_no_auth: Option<bool>,
    /// Most open connections (HTTP and WebSocket); more are closed at once [default: 8192].
    #[arg(long, env = "FORMATION_MAX_CONNECTIONS")]
    pub max_connections: Option<usize>,
    /// Most open connections from one client address [default: 512].
    #[arg(long, env = "FORMATION_MAX_CONNECTIONS_PER_ADDRESS")]
    pub max_connections_per_address: Option<usize>,
    /// Seconds a client may take to send a request's headers, and an idle connection to start its next request [default: 10].
    #[arg(long, env = "FORMATION_HEADER_READ_TIMEOUT")]
    pub header_read_timeout: Option<f64>,
    /// Serve HTTPS and WSS with this certificate chain (PEM); needs --tls-key.
    #[arg(long, env = "FORMATION_TLS_CERT")]
    pub tls_cert: Option<PathBuf>,
    /// The private key of --tls-cert (PEM).
    #[arg(long, env = "FORMATION_TLS_KEY")]
    pub tls_key: Option<PathBuf>,
    /// Run as a node of a cluster on these NATS servers (with JetStream), comma-separated: nats://host:4222, tls://host:4222; a user and password or a token may be in the URL [default: no cluster].
    #[arg(long, env = "FORMATION_NATS_URL", hide_env_values = true)]
    pub nats_url: Option<String>,
    /// This node's name in the cluster: letters, digits, '-' and '_' [default: the host name].
    #[arg(long, env = "FORMATION_NODE_NAME")]
    pub node_name: Option<String>,
    /// NATS credentials file (JWT and NKey seed), when the NATS servers ask for one.
    #[arg(long, env = "FORMATION_NATS_CREDS")]
    pub nats_creds: Option<PathBuf>,
    /// PEM file of the CAs that sign the NATS servers' certificates (implies TLS to NATS).
    #[arg(long, env = "FORMATION_NATS_CA")]
    pub nats_ca: Option<PathBuf>,
    /// Client certificate (PEM) for NATS servers that verify clients; needs --nats-key.
    #[arg(long, env = "FORMATION_NATS_CERT")]
    pub nats_cert: Option<PathBuf>,
    /// The private key of --nats-cert (PEM).
    #[arg(long, env = "FORMATION_NATS_KEY")]
    pub nats_key: Option<PathBuf>,
    /// Seconds a node waits for NATS at start before it exits with an error [default: 30].
    #[arg(long, env = "FORMATION_NATS_CONNECT_TIMEOUT")]
    pub nats_connect_timeout: Option<f64>,
}

/// A setting with a value it cannot have.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{setting}: {message}")]
pub struct ConfigError {
    /// The setting, as the file spells it (`max_sessions`), or the flag.
    pub setting: String,
    pub message: String,
}

fn bad(setting: &str, message: impl Into<String>) -> ConfigError {
    ConfigError { setting: setting.into(), message: message.into() }
}

/// An age limit: any positive number of seconds up to about 30 years.
fn age(name: &str, s: f64) -> Result<Duration, ConfigError> {
    if !(s.is_finite() && s > 0.0 && s <= 1.0e9) {
        return Err(bad(name, format!("must be between 0 and 1e9 seconds, got {s}")));
    }
    Ok(Duration::from_secs_f64(s))
}

fn seconds(name: &str, s: f64) -> Result<Duration, ConfigError> {
    if !(s.is_finite() && s > 0.0 && s <= 1.0e6) {
        return Err(bad(name, format!("must be between 0 and 1e6 seconds, got {s}")));
    }
    Ok(Duration::from_secs_f64(s))
}

fn positive(name: &str, v: f64) -> Result<f64, ConfigError> {
    if !(v.is_finite() && v > 0.0) {
        return Err(bad(name, format!("must be a positive number, got {v}")));
    }
    Ok(v)
}

fn at_least_one<T: PartialOrd + From<u8> + std::fmt::Display>(name: &str, v: T) -> Result<T, ConfigError> {
    if v < T::from(1) {
        return Err(bad(name, format!("must be at least 1, got {v}")));
    }
    Ok(v)
}

impl ServeArgs {
    /// These settings over `base`: every setting given here wins, every
    /// other comes from `base`.
    pub fn over(self, base: ServeArgs) -> Result<ServeArgs, ConfigError> {
        let (serde_json::Value::Object(mut merged), serde_json::Value::Object(mine)) = (
            serde_json::to_value(base).expect("settings serialise"),
            serde_json::to_value(&self).expect("settings serialise"),
        ) else {
            unreachable!("settings serialise as objects")
        };
        merged.extend(mine.into_iter().filter(|(_, v)| !v.is_null()));
        let mut out: ServeArgs =
            serde_json::from_value(serde_json::Value::Object(merged)).map_err(|e| bad("settings", e.to_string()))?;
        out.config = self.config;
        Ok(out)
    }

    /// Merges flags and environment over the file over the defaults, and
    /// checks every value.
    pub fn into_config(self) -> Result<Config, ConfigError> {
        let args = match &self.config {
            Some(path) => {
                let text =
                    std::fs::read_to_string(path).map_err(|e| bad("--config", format!("{}: {e}", path.display())))?;
                let file = toml::from_str::<ServeArgs>(&text)
                    .map_err(|e| bad("--config", format!("{}: {e}", path.display())))?;
                self.over(file)?
            }
            None => self,
        };
        args.checked()
    }

    fn checked(self) -> Result<Config, ConfigError> {
        let d = Config::default();
        let dl = &d.limits;
        macro_rules! pick {
            ($name:ident, $default:expr) => {
                self.$name.unwrap_or($default)
            };
        }
        let max_rate_hz = positive("max_rate_hz", pick!(max_rate_hz, dl.max_rate_hz))?;
        let min_rate_hz = positive("min_rate_hz", pick!(min_rate_hz, dl.min_rate_hz))?;
        if min_rate_hz > max_rate_hz {
            return Err(bad("min_rate_hz", format!("{min_rate_hz} is above max_rate_hz ({max_rate_hz})")));
        }
        let max_vertices = at_least_one("max_vertices", pick!(max_vertices, dl.max_vertices))?;
        if max_vertices > dl.max_vertices {
            return Err(bad(
                "max_vertices",
                format!("at most {} (the core's own limit), got {max_vertices}", dl.max_vertices),
            ));
        }
        let max_waypoints = at_least_one("max_waypoints", pick!(max_waypoints, dl.max_waypoints))?;
        if max_waypoints > dl.max_waypoints {
            return Err(bad(
                "max_waypoints",
                format!("at most {} (the core's own limit), got {max_waypoints}", dl.max_waypoints),
            ));
        }
        let limits = Limits {
            max_sessions: at_least_one("max_sessions", pick!(max_sessions, dl.max_sessions))?,
            max_vehicles: at_least_one("max_vehicles", pick!(max_vehicles, dl.max_vehicles))?,
            max_obstacles: pick!(max_obstacles, dl.max_obstacles),
            max_total_vehicles: at_least_one("max_total_vehicles", pick!(max_total_vehicles, dl.max_total_vehicles))?,
            max_total_obstacles: pick!(max_total_obstacles, dl.max_total_obstacles),
            session_creates_per_second: positive(
                "session_creates_per_second",
                pick!(session_creates_per_second, dl.session_creates_per_second),
            )?,
            max_vertices,
            max_waypoints,
            min_rate_hz,
            max_rate_hz,
            max_real_time_factor: positive(
                "max_real_time_factor",
                pick!(max_real_time_factor, dl.max_real_time_factor),
            )?,
            max_body_bytes: at_least_one("max_body_bytes", pick!(max_body_bytes, dl.max_body_bytes))?,
            max_ws_message_bytes: at_least_one(
                "max_ws_message_bytes",
                pick!(max_ws_message_bytes, dl.max_ws_message_bytes),
            )?,
            commands_per_second: positive("commands_per_second", pick!(commands_per_second, dl.commands_per_second))?,
            max_clients_per_session: pick!(max_clients_per_session, dl.max_clients_per_session),
            max_advance_steps: at_least_one("max_advance_steps", pick!(max_advance_steps, dl.max_advance_steps))?,
            max_frame_rate_hz: positive("max_frame_rate_hz", pick!(max_frame_rate_hz, dl.max_frame_rate_hz))?,
        };
        let ws_default_frame_rate_hz =
            positive("ws_default_frame_rate_hz", pick!(ws_default_frame_rate_hz, d.ws_default_frame_rate_hz))?;
        if ws_default_frame_rate_hz > limits.max_frame_rate_hz {
            return Err(bad(
                "ws_default_frame_rate_hz",
                format!("{ws_default_frame_rate_hz} is above max_frame_rate_hz"),
            ));
        }
        let late_ms = pick!(late_tick_threshold_ms, d.late_tick_threshold.as_secs_f64() * 1e3);
        let rd = crate::sinks::recorder::RecorderConfig::default();
        let recorder = if pick!(no_record, false) {
            None
        } else {
            Some(crate::sinks::recorder::RecorderConfig {
                dir: self.recordings_dir.clone().unwrap_or(rd.dir.clone()),
                rate_hz: positive("record_rate_hz", pick!(record_rate_hz, rd.rate_hz))?,
                scene_forces: pick!(scene_forces, rd.scene_forces),
                priority: match self.recorder_priority.clone() {
                    Some(p) => p.parse().map_err(|e: String| bad("recorder_priority", e))?,
                    None => rd.priority,
                },
                compression: match self.recording_compression.as_deref() {
                    Some(c) => c.parse().map_err(|e: String| bad("recording_compression", e))?,
                    None => rd.compression,
                },
                max_bytes: at_least_one("recording_max_bytes", pick!(recording_max_bytes, rd.max_bytes))?,
                max_duration: seconds(
                    "recording_max_seconds",
                    pick!(recording_max_seconds, rd.max_duration.as_secs_f64()),
                )?,
                retention: crate::sinks::recorder::files::Retention {
                    max_total_bytes: pick!(recordings_max_total_bytes, rd.retention.max_total_bytes),
                    max_age: match self.recordings_max_age_seconds {
                        Some(s) => Some(age("recordings_max_age_seconds", s)?),
                        None => rd.retention.max_age,
                    },
                },
                ..rd
            })
        };
        let origins = match &self.origins {
            Some(list) => {
                list.split(',').map(str::trim).filter(|o| !o.is_empty()).map(check_origin).collect::<Result<_, _>>()?
            }
            None => d.origins.clone(),
        };
        let allowed_hosts = match &self.allowed_hosts {
            Some(list) => {
                list.split(',').map(str::trim).filter(|h| !h.is_empty()).map(|h| h.to_ascii_lowercase()).collect()
            }
            None => d.allowed_hosts.clone(),
        };
        let mut tokens = Vec::new();
        if let Some(path) = &self.tokens_file {
            let text =
                std::fs::read_to_string(path).map_err(|e| bad("tokens_file", format!("{}: {e}", path.display())))?;
            tokens.extend(Auth::parse_lines(&text, &path.display().to_string()).map_err(|e| bad("tokens_file", e))?);
        }
        if let Some(list) = &self.tokens {
            tokens.extend(Auth::parse_list(list).map_err(|e| bad("tokens", e))?);
        }
        let mut auth = Auth::new(tokens).map_err(|e| bad("tokens", e))?;
        auth.insecure_no_auth = pick!(insecure_no_auth, false);
        let dc = d.connections;
        let connections = ConnectionLimits {
            max_total: at_least_one("max_connections", pick!(max_connections, dc.max_total))?,
            max_per_address: at_least_one(
                "max_connections_per_address",
                pick!(max_connections_per_address, dc.max_per_address),
            )?,
            header_read_timeout: seconds(
                "header_read_timeout",
                pick!(header_read_timeout, dc.header_read_timeout.as_secs_f64()),
            )?,
        };
        let tls = match (&self.tls_cert, &self.tls_key) {
            (Some(cert), Some(key)) => Some(TlsFiles { cert: cert.clone(), key: key.clone() }),
            (None, None) => None,
            (Some(_), None) => return Err(bad("tls_key", "--tls-cert needs --tls-key")),
            (None, Some(_)) => return Err(bad("tls_cert", "--tls-key needs --tls-cert")),
        };
        let cluster = match &self.nats_url {
            None => {
                for (set, name) in [
                    (self.node_name.is_some(), "node_name"),
                    (self.nats_creds.is_some(), "nats_creds"),
                    (self.nats_ca.is_some(), "nats_ca"),
                    (self.nats_cert.is_some(), "nats_cert"),
                    (self.nats_key.is_some(), "nats_key"),
                    (self.nats_connect_timeout.is_some(), "nats_connect_timeout"),
                ] {
                    if set {
                        return Err(bad(name, "is a cluster setting; it needs --nats-url"));
                    }
                }
                None
            }
            Some(url) => {
                if url.trim().is_empty() {
                    return Err(bad("nats_url", "is empty; give nats://host:4222 or leave it out to run alone"));
                }
                let node = self.node_name.clone().unwrap_or_else(default_node_name);
                check_node_name(&node).map_err(|e| bad("node_name", e))?;
                let client_cert = match (&self.nats_cert, &self.nats_key) {
                    (Some(cert), Some(key)) => Some(TlsFiles { cert: cert.clone(), key: key.clone() }),
                    (None, None) => None,
                    (Some(_), None) => return Err(bad("nats_key", "--nats-cert needs --nats-key")),
                    (None, Some(_)) => return Err(bad("nats_cert", "--nats-key needs --nats-cert")),
                };
                let connect_timeout = seconds("nats_connect_timeout", self.nats_connect_timeout.unwrap_or(30.0))?;
                if connect_timeout.is_zero() {
                    return Err(bad("nats_connect_timeout", "must be above 0"));
                }
                Some(ClusterConfig {
                    nats_url: url.trim().to_string(),
                    node,
                    creds: self.nats_creds.clone(),
                    ca: self.nats_ca.clone(),
                    client_cert,
                    connect_timeout,
                })
            }
        };
        Ok(Config {
            cluster,
            tls,
            connections,
            auth,
            origins,
            allowed_hosts,
            listen: pick!(listen, d.listen),
            limits,
            demo: !pick!(no_demo, !d.demo),
            ws_stall_timeout: seconds("ws_stall_timeout", pick!(ws_stall_timeout, d.ws_stall_timeout.as_secs_f64()))?,
            ws_ping_interval: seconds("ws_ping_interval", pick!(ws_ping_interval, d.ws_ping_interval.as_secs_f64()))?,
            ws_default_frame_rate_hz,
            late_tick_threshold: seconds("late_tick_threshold_ms", late_ms / 1e3)?,
            fault_injection: pick!(fault_injection, d.fault_injection),
            step_threads: match pick!(step_threads, d.step_threads) {
                n @ 1..=MAX_STEP_THREADS => n,
                n => return Err(bad("step_threads", format!("must be 1 to {MAX_STEP_THREADS}, got {n}"))),
            },
            log_json: match (self.log_format.as_deref(), self.log_json) {
                (None, json) => json.unwrap_or(d.log_json),
                (Some("json"), Some(false)) | (Some("text"), Some(true)) => {
                    return Err(bad("log_format", "disagrees with --log-json; give one of them"))
                }
                (Some("json"), _) => true,
                (Some("text"), _) => false,
                (Some(other), _) => {
                    return Err(bad("log_format", format!("{other:?} is not a log format: text or json")))
                }
            },
            // Empty (FORMATION_AUTO_TOKENS_FILE="") turns the image's default off.
            auto_tokens_file: self.auto_tokens_file.clone().filter(|p| !p.as_os_str().is_empty()),
            recorder,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_round_trip_through_empty_arguments() {
        assert_eq!(ServeArgs::default().into_config().unwrap(), Config::default());
    }

    #[test]
    fn flags_override_the_file_and_bad_values_name_the_setting() {
        let dir = std::env::temp_dir().join(format!("formation-config-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("server.toml");
        std::fs::write(&path, "max_sessions = 5\nmax_vehicles = 7\n").unwrap();
        let args = ServeArgs { config: Some(path.clone()), max_sessions: Some(9), ..Default::default() };
        let c = args.into_config().unwrap();
        assert_eq!((c.limits.max_sessions, c.limits.max_vehicles), (9, 7));

        std::fs::write(&path, "max_sesions = 5\n").unwrap();
        let e = ServeArgs { config: Some(path.clone()), ..Default::default() }.into_config().unwrap_err();
        assert!(e.to_string().contains("max_sesions"), "{e}");

        let e = ServeArgs { min_rate_hz: Some(10.0), max_rate_hz: Some(5.0), ..Default::default() }
            .into_config()
            .unwrap_err();
        assert_eq!(e.setting, "min_rate_hz", "{e}");
        let e = ServeArgs { max_vertices: Some(1 << 20), ..Default::default() }.into_config().unwrap_err();
        assert_eq!(e.setting, "max_vertices", "{e}");
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn the_old_name_of_origins_still_works() {
        let flags = ServeArgs::try_parse_from(["serve", "--recording-origins", "https://a.example"]).unwrap();
        assert_eq!(flags.into_config().unwrap().origins, ["https://a.example"]);
        let file: ServeArgs = toml::from_str("recording_origins = \"https://b.example\"").unwrap();
        assert_eq!(file.into_config().unwrap().origins, ["https://b.example"]);
    }

    #[test]
    fn a_switch_needs_no_value_but_takes_one() {
        let on = ServeArgs::try_parse_from(["serve", "--no-demo", "--listen", "127.0.0.1:0"]).unwrap();
        assert!(!on.into_config().unwrap().demo);
        let off = ServeArgs::try_parse_from(["serve", "--no-demo", "false"]).unwrap();
        assert!(off.into_config().unwrap().demo);
        let eq = ServeArgs::try_parse_from(["serve", "--log-json=true"]).unwrap();
        assert!(eq.into_config().unwrap().log_json);
        assert!(ServeArgs::try_parse_from(["serve", "--no-demo", "maybe"]).is_err());
    }

    #[test]
    fn tokens_come_from_a_file_or_a_list_and_are_never_shown() {
        let dir = std::env::temp_dir().join(format!("formation-tokens-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("tokens");
        std::fs::write(&file, "# who may do what\nviewer  watch-only-0123456789\n\nadmin all-of-it-0123456789\n")
            .unwrap();
        let args = ServeArgs {
            tokens_file: Some(file.clone()),
            tokens: Some("operator:drive-it-0123456789".into()),
            ..Default::default()
        };
        let cfg = args.into_config().unwrap();
        assert_eq!(cfg.auth.role("watch-only-0123456789"), Some(Role::Viewer));
        assert_eq!(cfg.auth.role("drive-it-0123456789"), Some(Role::Operator));
        assert_eq!(cfg.auth.role("all-of-it-0123456789"), Some(Role::Admin));
        assert_eq!(cfg.auth.role("all-of-it-012345678"), None);
        let shown = format!("{cfg:?}");
        assert!(!shown.contains("0123456789"), "a token in Debug: {shown}");
        // Short, unknown roles, malformed lines: refused, naming the place, not the token.
        std::fs::write(&file, "admin short\n").unwrap();
        let e = ServeArgs { tokens_file: Some(file.clone()), ..Default::default() }.into_config().unwrap_err();
        assert!(e.message.contains("shorter than 16") && !e.message.contains("short\n"), "{e}");
        std::fs::write(&file, "root abcdefghijklmnopqrstuvwxyz\n").unwrap();
        let e = ServeArgs { tokens_file: Some(file.clone()), ..Default::default() }.into_config().unwrap_err();
        assert!(e.message.contains(":1:") && e.message.contains("no role"), "{e}");
        assert!(ServeArgs { tokens: Some("viewer".into()), ..Default::default() }.into_config().is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn origins_are_checked() {
        let c = ServeArgs {
            origins: Some("https://a.example, http://[::1]:*,http://localhost:8080".into()),
            ..Default::default()
        };
        assert_eq!(c.into_config().unwrap().origins, ["https://a.example", "http://[::1]:*", "http://localhost:8080"]);
        for bad in
            ["a.example", "https://a.example/x", "https://*.example", "http://localhost:80a", "http://[::1", "ftp://a"]
        {
            let e = ServeArgs { origins: Some(bad.into()), ..Default::default() }.into_config().unwrap_err();
            assert_eq!(e.setting, "origins", "{bad}: {e}");
        }
    }

    #[test]
    fn recording_settings_reach_the_recorder() {
        let args = ServeArgs {
            recorder_priority: Some("low".into()),
            recording_compression: Some("lz4".into()),
            recordings_max_total_bytes: Some(1234),
            recordings_max_age_seconds: Some(60.0),
            ..Default::default()
        };
        let r = args.into_config().unwrap().recorder.unwrap();
        assert_eq!(r.priority, crate::sinks::recorder::WriterPriority::Low);
        assert_eq!(r.compression, crate::sinks::recorder::RecordingCompression::Lz4);
        assert_eq!(r.retention.max_total_bytes, 1234);
        assert_eq!(r.retention.max_age, Some(Duration::from_secs(60)));
        for bad in [
            ServeArgs { recorder_priority: Some("high".into()), ..Default::default() },
            ServeArgs { recordings_max_age_seconds: Some(-1.0), ..Default::default() },
            ServeArgs { recording_compression: Some("gzip".into()), ..Default::default() },
        ] {
            let e = bad.into_config().unwrap_err();
            assert!(
                ["recorder_priority", "recordings_max_age_seconds", "recording_compression"]
                    .contains(&e.setting.as_str()),
                "{e}"
            );
        }
        assert!(ServeArgs { no_record: Some(true), ..Default::default() }.into_config().unwrap().recorder.is_none());
    }

    #[test]
    fn cluster_settings_are_checked() {
        assert_eq!(ServeArgs::default().into_config().unwrap().cluster, None);
        let args = ServeArgs {
            nats_url: Some("nats://127.0.0.1:4222".into()),
            node_name: Some("node-a_1".into()),
            ..Default::default()
        };
        let c = args.into_config().unwrap().cluster.unwrap();
        assert_eq!((c.nats_url.as_str(), c.node.as_str()), ("nats://127.0.0.1:4222", "node-a_1"));
        for bad_name in ["", "a.b", "a b", "*", ">", &"n".repeat(65)] {
            let e =
                ServeArgs { nats_url: Some("nats://x".into()), node_name: Some(bad_name.into()), ..Default::default() }
                    .into_config()
                    .unwrap_err();
            assert_eq!(e.setting, "node_name", "{bad_name:?}");
        }
        let e = ServeArgs { node_name: Some("a".into()), ..Default::default() }.into_config().unwrap_err();
        assert_eq!(e.setting, "node_name");
        assert!(e.message.contains("--nats-url"), "{e}");
        let e = ServeArgs { nats_url: Some("nats://x".into()), nats_cert: Some("c.pem".into()), ..Default::default() }
            .into_config()
            .unwrap_err();
        assert_eq!(e.setting, "nats_key");
        // The default name is the host's, made a valid token.
        let c = ServeArgs { nats_url: Some("nats://x".into()), ..Default::default() }
            .into_config()
            .unwrap()
            .cluster
            .unwrap();
        assert!(check_node_name(&c.node).is_ok(), "{:?}", c.node);
    }

    #[test]
    fn step_threads_are_checked() {
        assert!(ServeArgs::default().into_config().unwrap().step_threads >= 1);
        assert_eq!(ServeArgs { step_threads: Some(1), ..Default::default() }.into_config().unwrap().step_threads, 1);
        for n in [0, MAX_STEP_THREADS + 1] {
            let e = ServeArgs { step_threads: Some(n), ..Default::default() }.into_config().unwrap_err();
            assert_eq!(e.setting, "step_threads", "{e}");
            assert!(e.to_string().contains(&format!("got {n}")), "{e}");
        }
    }

    /// The `[default: ...]` a flag's help ends with, brackets inside it
    /// (`http://[::1]:*`) and all.
    fn documented_default(help: &str) -> Option<String> {
        let rest = &help[help.find("[default: ")? + "[default: ".len()..];
        let mut depth = 1;
        for (i, c) in rest.char_indices() {
            depth += match c {
                '[' => 1,
                ']' => -1,
                _ => 0,
            };
            if depth == 0 {
                return Some(rest[..i].to_string());
            }
        }
        None
    }

    /// Walks clap's own list of the flags: each has its environment
    /// variable, and each `[default: V]` that names a value is the
    /// default, as the code has it (the flag given V is the flag not
    /// given). Defaults in words name no value to give, and are listed.
    #[test]
    fn every_documented_default_is_the_default() {
        use clap::CommandFactory;
        const IN_WORDS: &[(&str, &str)] = &[
            ("step-threads", "the cores"),
            ("recordings-max-age-seconds", "never"),
            ("allowed-hosts", "none"),
            ("nats-url", "no cluster"),
            ("node-name", "the host name"),
            (
                "auto-tokens-file",
                "none, such a server refuses to start; the container image sets /var/lib/formation/tokens",
            ),
        ];
        let parse = |args: &[&str]| {
            let mut all = vec!["formation-server"];
            all.extend_from_slice(args);
            ServeArgs::try_parse_from(&all).unwrap_or_else(|e| panic!("{args:?}: {e}")).into_config()
        };
        let alone = parse(&[]).unwrap();
        let clustered = parse(&["--nats-url", "nats://127.0.0.1:4222"]).unwrap();
        let (mut checked, mut in_words) = (0, 0);
        for arg in ServeArgs::command().get_arguments() {
            let Some(long) = arg.get_long().filter(|l| !["help", "version"].contains(l)) else { continue };
            let env = format!("FORMATION_{}", long.replace('-', "_").to_uppercase());
            assert_eq!(arg.get_env().and_then(|e| e.to_str()), Some(env.as_str()), "--{long}");
            let help = arg.get_help().map(|h| h.to_string()).unwrap_or_default();
            let Some(default) = documented_default(&help) else { continue };
            if IN_WORDS.contains(&(long, default.as_str())) {
                in_words += 1;
                continue;
            }
            // "4096, also the most allowed": the value, then words.
            let value = match default.split_once(", also ") {
                Some((v, _)) => v.to_string(),
                None => default.clone(),
            };
            let flag = format!("--{long}");
            let (got, base) = if long.starts_with("nats-") {
                (parse(&["--nats-url", "nats://127.0.0.1:4222", &flag, &value]), &clustered)
            } else {
                (parse(&[&flag, &value]), &alone)
            };
            let got = got.unwrap_or_else(|e| panic!("--{long} {value:?} (its documented default) is refused: {e}"));
            assert_eq!(&got, base, "--{long}: the help says [default: {default}], which is not the default");
            checked += 1;
        }
        assert_eq!(in_words, IN_WORDS.len(), "a default in words is no longer in the help; update IN_WORDS");
        assert!(checked >= 30, "only {checked} documented defaults were checked");
    }
}

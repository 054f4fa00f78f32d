//! The flags of `formation-server serve`, each also an environment
//! variable and a key of the settings file.

use std::net::SocketAddr;
use std::path::PathBuf;

use clap::Parser;
use serde::{Deserialize, Serialize};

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
    #[arg(help_heading = "Server", long, env = "FORMATION_CONFIG")]
    #[serde(skip)]
    pub config: Option<PathBuf>,
    /// Address to listen on [default: 127.0.0.1:8080].
    #[arg(help_heading = "Server", long, env = "FORMATION_LISTEN")]
    pub listen: Option<SocketAddr>,
    /// Do not start the demo session.
    #[arg(help_heading = "Server", long, num_args = 0..=1, default_missing_value = "true", env = "FORMATION_NO_DEMO")]
    pub no_demo: Option<bool>,
    /// Threads one large session's step may use, 1 to 64 (worlds of 16,384 vehicles or more are split) [default: the cores].
    #[arg(help_heading = "Server", long, env = "FORMATION_STEP_THREADS")]
    pub step_threads: Option<usize>,
    /// Count a tick late when it starts this long after its deadline, milliseconds [default: 5].
    #[arg(help_heading = "Server", long, env = "FORMATION_LATE_TICK_THRESHOLD_MS")]
    pub late_tick_threshold_ms: Option<f64>,
    /// Logs as text (coloured only on a terminal, and not with NO_COLOR set) or json (one object a line, for log shippers) [default: text].
    #[arg(help_heading = "Server", long, env = "FORMATION_LOG_FORMAT")]
    pub log_format: Option<String>,
    /// Log JSON lines instead of text (the same as --log-format json).
    #[arg(help_heading = "Server", long, num_args = 0..=1, default_missing_value = "true", env = "FORMATION_LOG_JSON")]
    pub log_json: Option<bool>,
    /// Allow POST /v1/sessions/{id}/fault (makes that session panic; for tests).
    #[arg(help_heading = "Server", long, num_args = 0..=1, default_missing_value = "true", env = "FORMATION_FAULT_INJECTION")]
    pub fault_injection: Option<bool>,
    /// Most sessions at once [default: 2000].
    #[arg(help_heading = "Limits", long, env = "FORMATION_MAX_SESSIONS")]
    pub max_sessions: Option<usize>,
    /// Most vehicles per session [default: 10000].
    #[arg(help_heading = "Limits", long, env = "FORMATION_MAX_VEHICLES")]
    pub max_vehicles: Option<usize>,
    /// Most obstacles per session [default: 10000].
    #[arg(help_heading = "Limits", long, env = "FORMATION_MAX_OBSTACLES")]
    pub max_obstacles: Option<usize>,
    /// Most vehicles over all sessions, the memory and CPU budget [default: 1000000].
    #[arg(help_heading = "Limits", long, env = "FORMATION_MAX_TOTAL_VEHICLES")]
    pub max_total_vehicles: Option<usize>,
    /// Most obstacles over all sessions [default: 1000000].
    #[arg(help_heading = "Limits", long, env = "FORMATION_MAX_TOTAL_OBSTACLES")]
    pub max_total_obstacles: Option<usize>,
    /// Most vertices per polygon or polyline [default: 4096, also the most allowed].
    #[arg(help_heading = "Limits", long, env = "FORMATION_MAX_VERTICES")]
    pub max_vertices: Option<usize>,
    /// Most waypoints per leader path [default: 10000, also the most allowed].
    #[arg(help_heading = "Limits", long, env = "FORMATION_MAX_WAYPOINTS")]
    pub max_waypoints: Option<usize>,
    /// Slowest step rate, Hz [default: 1].
    #[arg(help_heading = "Limits", long, env = "FORMATION_MIN_RATE_HZ")]
    pub min_rate_hz: Option<f64>,
    /// Fastest step rate, Hz [default: 1000].
    #[arg(help_heading = "Limits", long, env = "FORMATION_MAX_RATE_HZ")]
    pub max_rate_hz: Option<f64>,
    /// Largest real-time factor [default: 100].
    #[arg(help_heading = "Limits", long, env = "FORMATION_MAX_REAL_TIME_FACTOR")]
    pub max_real_time_factor: Option<f64>,
    /// Most steps per advance request [default: 1000000].
    #[arg(help_heading = "Limits", long, env = "FORMATION_MAX_ADVANCE_STEPS")]
    pub max_advance_steps: Option<u64>,
    /// Most runs in one experiment [default: 100000].
    #[arg(help_heading = "Experiments", long, env = "FORMATION_MAX_EXPERIMENT_RUNS")]
    pub max_experiment_runs: Option<usize>,
    /// Most vehicle-steps in one experiment, over all its runs [default: 20000000000].
    #[arg(help_heading = "Experiments", long, env = "FORMATION_MAX_EXPERIMENT_VEHICLE_STEPS")]
    pub max_experiment_vehicle_steps: Option<u64>,
    /// Experiments running at once [default: 2].
    #[arg(help_heading = "Experiments", long, env = "FORMATION_MAX_EXPERIMENTS_RUNNING")]
    pub max_experiments_running: Option<usize>,
    /// Experiments kept, running or done; the oldest done one goes first [default: 64].
    #[arg(help_heading = "Experiments", long, env = "FORMATION_MAX_EXPERIMENTS_KEPT")]
    pub max_experiments_kept: Option<usize>,
    /// Sessions one client address may create per second, in bursts of twice that [default: 5].
    #[arg(help_heading = "Limits", long, env = "FORMATION_SESSION_CREATES_PER_SECOND")]
    pub session_creates_per_second: Option<f64>,
    /// Commands per second per client, burst twice this [default: 200].
    #[arg(help_heading = "Limits", long, env = "FORMATION_COMMANDS_PER_SECOND")]
    pub commands_per_second: Option<f64>,
    /// Largest HTTP request body, bytes [default: 4194304].
    #[arg(help_heading = "Limits", long, env = "FORMATION_MAX_BODY_BYTES")]
    pub max_body_bytes: Option<usize>,
    /// Memory one session's past (keyframes of its world, its commands) may hold, MiB; 0 keeps no past [default: 64].
    #[arg(help_heading = "History", long, env = "FORMATION_HISTORY_MIB")]
    pub history_mib: Option<f64>,
    /// Memory the pasts of all sessions may hold together, MiB [default: 2048].
    #[arg(help_heading = "History", long, env = "FORMATION_HISTORY_TOTAL_MIB")]
    pub history_total_mib: Option<f64>,
    /// Admit every new session, recording and viewer, however busy the server is.
    #[arg(help_heading = "Admission", long, num_args = 0..=1, default_missing_value = "true", env = "FORMATION_NO_ADMISSION")]
    pub no_admission: Option<bool>,
    /// Refuse newcomers (503 over_capacity) that would take the server's paced work above this share of its cores, percent [default: 80].
    #[arg(help_heading = "Admission", long, env = "FORMATION_ADMISSION_CPU_PERCENT")]
    pub admission_cpu_percent: Option<f64>,
    /// Refuse newcomers while the 99th percentile of tick lateness over the last second is above this, milliseconds [default: 10].
    #[arg(help_heading = "Admission", long, env = "FORMATION_ADMISSION_LATENESS_MS")]
    pub admission_lateness_ms: Option<f64>,
    /// Refuse new recordings that would keep the recording writers busy more than this share of the time, percent [default: 60].
    #[arg(help_heading = "Admission", long, env = "FORMATION_ADMISSION_RECORDER_BUSY_PERCENT")]
    pub admission_recorder_busy_percent: Option<f64>,
    /// Most WebSocket clients per session [default: 64].
    #[arg(help_heading = "WebSocket", long, env = "FORMATION_MAX_CLIENTS_PER_SESSION")]
    pub max_clients_per_session: Option<usize>,
    /// Largest WebSocket message from a client, bytes [default: 1048576].
    #[arg(help_heading = "WebSocket", long, env = "FORMATION_MAX_WS_MESSAGE_BYTES")]
    pub max_ws_message_bytes: Option<usize>,
    /// Fastest WebSocket frame rate a client may ask for, Hz [default: 1000].
    #[arg(help_heading = "WebSocket", long, env = "FORMATION_MAX_FRAME_RATE_HZ")]
    pub max_frame_rate_hz: Option<f64>,
    /// Frame rate of a WebSocket client that does not choose one, Hz [default: 25].
    #[arg(help_heading = "WebSocket", long, env = "FORMATION_WS_DEFAULT_FRAME_RATE_HZ")]
    pub ws_default_frame_rate_hz: Option<f64>,
    /// Close a WebSocket client that has read nothing for this long, seconds [default: 10].
    #[arg(help_heading = "WebSocket", long, env = "FORMATION_WS_STALL_TIMEOUT")]
    pub ws_stall_timeout: Option<f64>,
    /// Keepalive ping interval, seconds [default: 15].
    #[arg(help_heading = "WebSocket", long, env = "FORMATION_WS_PING_INTERVAL")]
    pub ws_ping_interval: Option<f64>,
    /// Folder for MCAP recordings [default: recordings].
    #[arg(help_heading = "Recording", long, env = "FORMATION_RECORDINGS_DIR")]
    pub recordings_dir: Option<PathBuf>,
    /// Record no session.
    #[arg(help_heading = "Recording", long, num_args = 0..=1, default_missing_value = "true", env = "FORMATION_NO_RECORD")]
    pub no_record: Option<bool>,
    /// Recorded states per simulated second [default: 10].
    #[arg(help_heading = "Recording", long, env = "FORMATION_RECORD_RATE_HZ")]
    pub record_rate_hz: Option<f64>,
    /// Draw each vehicle's control as an arrow in the recorded /scene.
    #[arg(help_heading = "Recording", long, num_args = 0..=1, default_missing_value = "true", env = "FORMATION_SCENE_FORCES")]
    pub scene_forces: Option<bool>,
    /// Recording writers' CPU share: low (nice 10: recordings keep a share of a busy machine) or idle (SCHED_IDLE: only cores nothing else wants; a machine kept busy starves the recordings) [default: low].
    #[arg(help_heading = "Recording", long, env = "FORMATION_RECORDER_PRIORITY")]
    pub recorder_priority: Option<String>,
    /// How recordings' chunks are compressed: zstd (smallest), lz4 (about half the writers' CPU, 1.8 times the bytes) or none [default: zstd].
    #[arg(help_heading = "Recording", long, env = "FORMATION_RECORDING_COMPRESSION")]
    pub recording_compression: Option<String>,
    /// Start a new recording part past this many bytes [default: 1073741824].
    #[arg(help_heading = "Recording", long, env = "FORMATION_RECORDING_MAX_BYTES")]
    pub recording_max_bytes: Option<u64>,
    /// Start a new recording part after this many wall seconds [default: 3600].
    #[arg(help_heading = "Recording", long, env = "FORMATION_RECORDING_MAX_SECONDS")]
    pub recording_max_seconds: Option<f64>,
    /// Keep the recordings folder under this many bytes, deleting the oldest finished recordings first [default: 10737418240].
    #[arg(help_heading = "Recording", long, env = "FORMATION_RECORDINGS_MAX_TOTAL_BYTES")]
    pub recordings_max_total_bytes: Option<u64>,
    /// Delete finished recordings this many seconds after they were written [default: never].
    #[arg(help_heading = "Recording", long, env = "FORMATION_RECORDINGS_MAX_AGE_SECONDS")]
    pub recordings_max_age_seconds: Option<f64>,
    /// File of API tokens, one `ROLE TOKEN` a line (roles: viewer, operator, admin; `#` comments). Without tokens the server is open, which it allows only on a loopback address.
    #[arg(help_heading = "Access", long, env = "FORMATION_TOKENS_FILE")]
    pub tokens_file: Option<PathBuf>,
    /// API tokens as `ROLE:TOKEN,ROLE:TOKEN` (for the environment; a file keeps them out of process listings).
    #[arg(help_heading = "Access", long, env = "FORMATION_TOKENS", hide_env_values = true)]
    pub tokens: Option<String>,
    /// When the server listens beyond loopback and is given no tokens: keep them in this file, which the first start makes (mode 0600) with one new admin token, printed once with the dashboard's URL [default: none, such a server refuses to start; the container image sets /var/lib/formation/tokens].
    // Empty is allowed (and means none), to turn the image's default off.
    #[arg(help_heading = "Access", long, env = "FORMATION_AUTO_TOKENS_FILE", value_parser = clap::builder::TypedValueParser::map(clap::builder::OsStringValueParser::new(), PathBuf::from))]
    pub auto_tokens_file: Option<PathBuf>,
    /// Serve a non-loopback address with no tokens: open to anyone who reaches it.
    #[arg(help_heading = "Access", long, num_args = 0..=1, default_missing_value = "true", env = "FORMATION_INSECURE_NO_AUTH")]
    pub insecure_no_auth: Option<bool>,
    /// Browser origins allowed to open WebSockets, send commands and read recordings, comma-separated; `scheme://host:*` allows any port [default: https://app.foxglove.dev, https://studio.foxglove.dev, https://embed.foxglove.dev, http://localhost:*, http://127.0.0.1:*, http://[::1]:*]. (`--recording-origins` is the old name.)
    #[arg(help_heading = "Access", long, alias = "recording-origins", env = "FORMATION_ORIGINS")]
    #[serde(alias = "recording_origins")]
    pub origins: Option<String>,
    /// Host names the server answers to besides loopback names and its listen address, comma-separated (a name, or name:port); `*` for any [default: none].
    #[arg(help_heading = "Access", long, env = "FORMATION_ALLOWED_HOSTS")]
    pub allowed_hosts: Option<String>,
    /// Most open connections (HTTP and WebSocket); more are closed at once [default: 8192].
    #[arg(help_heading = "Connections", long, env = "FORMATION_MAX_CONNECTIONS")]
    pub max_connections: Option<usize>,
    /// Most open connections from one client address [default: 512].
    #[arg(help_heading = "Connections", long, env = "FORMATION_MAX_CONNECTIONS_PER_ADDRESS")]
    pub max_connections_per_address: Option<usize>,
    /// Seconds a client may take to send a request's headers, and an idle connection to start its next request [default: 10].
    #[arg(help_heading = "Connections", long, env = "FORMATION_HEADER_READ_TIMEOUT")]
    pub header_read_timeout: Option<f64>,
    /// Serve HTTPS and WSS with this certificate chain (PEM); needs --tls-key.
    #[arg(help_heading = "Connections", long, env = "FORMATION_TLS_CERT")]
    pub tls_cert: Option<PathBuf>,
    /// The private key of --tls-cert (PEM).
    #[arg(help_heading = "Connections", long, env = "FORMATION_TLS_KEY")]
    pub tls_key: Option<PathBuf>,
    /// Run as a node of a cluster on these NATS servers (with JetStream), comma-separated: nats://host:4222, tls://host:4222; a user and password or a token may be in the URL [default: no cluster].
    #[arg(help_heading = "Cluster", long, env = "FORMATION_NATS_URL", hide_env_values = true)]
    pub nats_url: Option<String>,
    /// This node's name in the cluster: letters, digits, '-' and '_' [default: the host name].
    #[arg(help_heading = "Cluster", long, env = "FORMATION_NODE_NAME")]
    pub node_name: Option<String>,
    /// NATS credentials file (JWT and NKey seed), when the NATS servers ask for one.
    #[arg(help_heading = "Cluster", long, env = "FORMATION_NATS_CREDS")]
    pub nats_creds: Option<PathBuf>,
    /// PEM file of the CAs that sign the NATS servers' certificates (implies TLS to NATS).
    #[arg(help_heading = "Cluster", long, env = "FORMATION_NATS_CA")]
    pub nats_ca: Option<PathBuf>,
    /// Client certificate (PEM) for NATS servers that verify clients; needs --nats-key.
    #[arg(help_heading = "Cluster", long, env = "FORMATION_NATS_CERT")]
    pub nats_cert: Option<PathBuf>,
    /// The private key of --nats-cert (PEM).
    #[arg(help_heading = "Cluster", long, env = "FORMATION_NATS_KEY")]
    pub nats_key: Option<PathBuf>,
    /// Seconds a node waits for NATS at start before it exits with an error [default: 30].
    #[arg(help_heading = "Cluster", long, env = "FORMATION_NATS_CONNECT_TIMEOUT")]
    pub nats_connect_timeout: Option<f64>,
    /// MiB the cluster's log stream may hold in JetStream (each session's spec and commands); NATS must have this much storage free [default: 1024].
    #[arg(help_heading = "Cluster", long, env = "FORMATION_NATS_LOG_MIB")]
    pub nats_log_mib: Option<u64>,
}

//! The server's settings: limits, timings and the listen address, from
//! flags, environment variables and an optional TOML file, in that order of
//! precedence, over documented defaults; and the checks of the limits that
//! every edge applies to what it receives.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

mod admission;
mod args;
mod auth;
mod cluster;
mod history;
mod limits;
mod network;
mod recording;

pub use args::ServeArgs;
pub use auth::{Auth, Role, MIN_TOKEN_CHARS};
pub use cluster::{check_node_name, ClusterConfig, MAX_NODE_NAME};
pub use history::HistorySettings;
pub use limits::{check_name, Limits, MIN_REAL_TIME_FACTOR};
pub use network::{ConnectionLimits, TlsFiles, DEFAULT_ORIGINS};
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
    /// When new sessions, recordings and viewers are refused for want of
    /// headroom.
    pub admission: crate::admission::AdmissionConfig,
    /// How much of its past each session keeps, and all of them together.
    pub history: HistorySettings,
}

/// The most threads `step_threads` may name.
pub const MAX_STEP_THREADS: usize = 64;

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
            admission: crate::admission::AdmissionConfig::default(),
            history: HistorySettings::default(),
        }
    }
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
        let a = &self;
        let d = Config::default();
        let limits = limits::checked(a, &d.limits)?;
        let ws_default_frame_rate_hz =
            positive("ws_default_frame_rate_hz", a.ws_default_frame_rate_hz.unwrap_or(d.ws_default_frame_rate_hz))?;
        if ws_default_frame_rate_hz > limits.max_frame_rate_hz {
            return Err(bad(
                "ws_default_frame_rate_hz",
                format!("{ws_default_frame_rate_hz} is above max_frame_rate_hz"),
            ));
        }
        let late_ms = a.late_tick_threshold_ms.unwrap_or(d.late_tick_threshold.as_secs_f64() * 1e3);
        let (origins, allowed_hosts) = network::origins_and_hosts(a, &d)?;
        let auth = auth::checked(a)?;
        Ok(Config {
            cluster: cluster::checked(a)?,
            tls: network::tls(a)?,
            connections: network::connections(a, d.connections)?,
            auth,
            origins,
            allowed_hosts,
            listen: a.listen.unwrap_or(d.listen),
            limits,
            demo: !a.no_demo.unwrap_or(!d.demo),
            ws_stall_timeout: seconds(
                "ws_stall_timeout",
                a.ws_stall_timeout.unwrap_or(d.ws_stall_timeout.as_secs_f64()),
            )?,
            ws_ping_interval: seconds(
                "ws_ping_interval",
                a.ws_ping_interval.unwrap_or(d.ws_ping_interval.as_secs_f64()),
            )?,
            ws_default_frame_rate_hz,
            late_tick_threshold: seconds("late_tick_threshold_ms", late_ms / 1e3)?,
            fault_injection: a.fault_injection.unwrap_or(d.fault_injection),
            step_threads: match a.step_threads.unwrap_or(d.step_threads) {
                n @ 1..=MAX_STEP_THREADS => n,
                n => return Err(bad("step_threads", format!("must be 1 to {MAX_STEP_THREADS}, got {n}"))),
            },
            log_json: match (a.log_format.as_deref(), a.log_json) {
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
            auto_tokens_file: a.auto_tokens_file.clone().filter(|p| !p.as_os_str().is_empty()),
            recorder: recording::checked(a)?,
            admission: admission::checked(a)?,
            history: history::checked(a)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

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
        let e = ServeArgs { nats_log_mib: Some(64), ..Default::default() }.into_config().unwrap_err();
        assert_eq!(e.setting, "nats_log_mib");
        let e = ServeArgs { nats_url: Some("nats://x".into()), nats_log_mib: Some(0), ..Default::default() }
            .into_config()
            .unwrap_err();
        assert_eq!(e.setting, "nats_log_mib");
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

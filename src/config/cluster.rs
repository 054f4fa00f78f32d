//! The settings of a node of a cluster (`--nats-url` and the flags
//! beside it).

use std::path::PathBuf;
use std::time::Duration;

use super::{bad, seconds, ConfigError, ServeArgs, TlsFiles};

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
    /// The most bytes the log stream (each session's spec and commands)
    /// keeps; JetStream reserves them when it makes the stream. Default
    /// 1 GiB.
    pub log_max_bytes: u64,
}

/// The log stream's size when `--nats-log-mib` is not given.
pub const DEFAULT_LOG_MIB: u64 = 1024;
/// The log stream's size may be at most this (1 TiB).
pub const MAX_LOG_MIB: u64 = 1 << 20;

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

/// The cluster settings `a` gives: `None` without `nats_url`, when no
/// other cluster setting may be given either.
pub(super) fn checked(a: &ServeArgs) -> Result<Option<ClusterConfig>, ConfigError> {
    Ok(match &a.nats_url {
        None => {
            for (set, name) in [
                (a.node_name.is_some(), "node_name"),
                (a.nats_creds.is_some(), "nats_creds"),
                (a.nats_ca.is_some(), "nats_ca"),
                (a.nats_cert.is_some(), "nats_cert"),
                (a.nats_key.is_some(), "nats_key"),
                (a.nats_connect_timeout.is_some(), "nats_connect_timeout"),
                (a.nats_log_mib.is_some(), "nats_log_mib"),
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
            let node = a.node_name.clone().unwrap_or_else(default_node_name);
            check_node_name(&node).map_err(|e| bad("node_name", e))?;
            let client_cert = match (&a.nats_cert, &a.nats_key) {
                (Some(cert), Some(key)) => Some(TlsFiles { cert: cert.clone(), key: key.clone() }),
                (None, None) => None,
                (Some(_), None) => return Err(bad("nats_key", "--nats-cert needs --nats-key")),
                (None, Some(_)) => return Err(bad("nats_cert", "--nats-key needs --nats-cert")),
            };
            let connect_timeout = seconds("nats_connect_timeout", a.nats_connect_timeout.unwrap_or(30.0))?;
            if connect_timeout.is_zero() {
                return Err(bad("nats_connect_timeout", "must be above 0"));
            }
            let log_mib = a.nats_log_mib.unwrap_or(DEFAULT_LOG_MIB);
            if !(16..=MAX_LOG_MIB).contains(&log_mib) {
                return Err(bad("nats_log_mib", format!("must be from 16 to {MAX_LOG_MIB} (MiB), not {log_mib}")));
            }
            Some(ClusterConfig {
                nats_url: url.trim().to_string(),
                node,
                creds: a.nats_creds.clone(),
                ca: a.nats_ca.clone(),
                client_cert,
                connect_timeout,
                log_max_bytes: log_mib << 20,
            })
        }
    })
}

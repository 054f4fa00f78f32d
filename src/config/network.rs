//! How the server meets the network: the connections' caps and
//! deadlines, TLS, and the browser origins and host names it answers.

use std::path::PathBuf;
use std::time::Duration;

use super::{at_least_one, bad, seconds, ConfigError, ServeArgs};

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

/// A certificate chain and its private key, PEM files.
#[derive(Debug, Clone, PartialEq)]
pub struct TlsFiles {
    pub cert: PathBuf,
    pub key: PathBuf,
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

/// The origins and host names `a` allows, over the defaults in `d`.
pub(super) fn origins_and_hosts(a: &ServeArgs, d: &super::Config) -> Result<(Vec<String>, Vec<String>), ConfigError> {
    let origins = match &a.origins {
        Some(list) => {
            list.split(',').map(str::trim).filter(|o| !o.is_empty()).map(check_origin).collect::<Result<_, _>>()?
        }
        None => d.origins.clone(),
    };
    let allowed_hosts = match &a.allowed_hosts {
        Some(list) => {
            list.split(',').map(str::trim).filter(|h| !h.is_empty()).map(|h| h.to_ascii_lowercase()).collect()
        }
        None => d.allowed_hosts.clone(),
    };
    Ok((origins, allowed_hosts))
}

/// The caps and deadlines of connections `a` sets, over `dc`.
pub(super) fn connections(a: &ServeArgs, dc: ConnectionLimits) -> Result<ConnectionLimits, ConfigError> {
    Ok(ConnectionLimits {
        max_total: at_least_one("max_connections", a.max_connections.unwrap_or(dc.max_total))?,
        max_per_address: at_least_one(
            "max_connections_per_address",
            a.max_connections_per_address.unwrap_or(dc.max_per_address),
        )?,
        header_read_timeout: seconds(
            "header_read_timeout",
            a.header_read_timeout.unwrap_or(dc.header_read_timeout.as_secs_f64()),
        )?,
    })
}

/// The certificate and key to serve TLS with, if any: both or neither.
pub(super) fn tls(a: &ServeArgs) -> Result<Option<TlsFiles>, ConfigError> {
    Ok(match (&a.tls_cert, &a.tls_key) {
        (Some(cert), Some(key)) => Some(TlsFiles { cert: cert.clone(), key: key.clone() }),
        (None, None) => None,
        (Some(_), None) => return Err(bad("tls_key", "--tls-cert needs --tls-key")),
        (None, Some(_)) => return Err(bad("tls_cert", "--tls-key needs --tls-cert")),
    })
}

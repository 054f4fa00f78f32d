//! What a browser may not do to a server it was pointed at.
//!
//! - **Host**: a request must name this server: a loopback name
//!   (`localhost`, `127.0.0.1`, `[::1]`), the address it listens on, or one
//!   of `--allowed-hosts`. A page whose name an attacker re-points at
//!   127.0.0.1 (DNS rebinding) sends its own name and is refused.
//! - **Origin**: a browser sends the page's origin with every WebSocket
//!   upgrade and every cross-origin request; an upgrade or a request that
//!   changes something from an origin not in `--origins` is refused, so a
//!   page the user visits cannot drive their sessions. The server's own
//!   pages (the dashboard: an origin whose host and port are the `Host`)
//!   are always allowed. Clients that are not
//!   browsers send no `Origin` and are not affected.
//!
//! Both refusals are 403 with the usual error body.

use std::net::SocketAddr;

use axum::extract::{Request, State};
use axum::http::{header, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::cors::origin_allowed;
use super::error::ApiError;
use super::App;
use crate::wire::ErrorCode;

/// The host part of a `Host` header (`name`, `name:port`, `[v6]:port`),
/// lower-cased.
fn host_name(host: &str) -> String {
    let h = host.trim().to_ascii_lowercase();
    if let Some(rest) = h.strip_prefix('[') {
        return rest.split(']').next().map(|v6| format!("[{v6}]")).unwrap_or(h);
    }
    match h.rsplit_once(':') {
        Some((name, port)) if port.bytes().all(|b| b.is_ascii_digit()) => name.to_string(),
        _ => h,
    }
}

/// Whether `host` (a `Host` header) names this server.
pub fn host_allowed(allowed: &[String], listen: SocketAddr, host: &str) -> bool {
    let name = host_name(host);
    let listen_name = match listen {
        SocketAddr::V4(a) => a.ip().to_string(),
        SocketAddr::V6(a) => format!("[{}]", a.ip()),
    };
    matches!(name.as_str(), "localhost" | "127.0.0.1" | "[::1]")
        || name == listen_name
        || allowed.iter().any(|a| a == "*" || *a == name || a.eq_ignore_ascii_case(host.trim()))
}

/// Whether a page's `origin` is this server as the browser reached it:
/// its host and port are the request's `Host` (already one of this
/// server's names, above). The scheme is not compared, so that a proxy
/// which ends TLS and keeps the `Host` still serves the dashboard; a
/// page of another name or port is a different origin.
pub fn same_origin(origin: &str, host: Option<&str>) -> bool {
    let Some(host) = host else { return false };
    let authority = origin.strip_prefix("https://").or_else(|| origin.strip_prefix("http://"));
    authority.is_some_and(|a| !a.is_empty() && !a.contains('/') && a.eq_ignore_ascii_case(host.trim()))
}

pub async fn guard(State(state): State<App>, req: Request, next: Next) -> Response {
    // Judged by the node the client reached, by the names it goes by.
    if req.extensions().get::<crate::cluster::Forwarded>().is_some() {
        return next.run(req).await;
    }
    let cfg = state.config();
    if let Some(host) = req.headers().get(header::HOST).and_then(|h| h.to_str().ok()) {
        if !host_allowed(&cfg.allowed_hosts, state.local_addr(), host) {
            return ApiError::new(
                StatusCode::FORBIDDEN,
                ErrorCode::ForbiddenHost,
                Some("Host".into()),
                format!("this server does not answer to {host:?}; its names are set with --allowed-hosts"),
            )
            .into_response();
        }
    }
    if let Some(origin) = req.headers().get(header::ORIGIN) {
        let upgrade =
            req.headers().get(header::UPGRADE).is_some_and(|u| u.as_bytes().eq_ignore_ascii_case(b"websocket"));
        let changes = !matches!(*req.method(), Method::GET | Method::HEAD | Method::OPTIONS);
        let host = req.headers().get(header::HOST).and_then(|h| h.to_str().ok());
        let allowed = origin.to_str().is_ok_and(|o| same_origin(o, host) || origin_allowed(&cfg.origins, o));
        if (upgrade || changes) && !allowed {
            return ApiError::new(
                StatusCode::FORBIDDEN,
                ErrorCode::ForbiddenOrigin,
                Some("Origin".into()),
                format!("pages from {origin:?} may not use this server; the allowed origins are set with --origins"),
            )
            .into_response();
        }
    }
    next.run(req).await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hosts_are_this_servers_names() {
        let listen: SocketAddr = "10.0.0.5:8080".parse().unwrap();
        let allowed = vec!["formation.example".to_string()];
        for ok in [
            "localhost:8080",
            "LOCALHOST",
            "127.0.0.1:1",
            "[::1]:8080",
            "10.0.0.5:8080",
            "formation.example",
            "formation.example:443",
        ] {
            assert!(host_allowed(&allowed, listen, ok), "{ok}");
        }
        for bad in
            ["evil.example", "evil.example:8080", "localhost.evil.example", "10.0.0.6:8080", "formation.example.evil"]
        {
            assert!(!host_allowed(&allowed, listen, bad), "{bad}");
        }
        assert!(host_allowed(&["*".to_string()], listen, "anything.example"));
    }

    #[test]
    fn a_page_of_this_server_is_its_own_origin() {
        for (origin, host) in [
            ("http://formation.example:8080", "formation.example:8080"),
            ("https://Formation.Example", "formation.example"),
            ("https://localhost:8443", "localhost:8443"),
        ] {
            assert!(same_origin(origin, Some(host)), "{origin} {host}");
        }
        for (origin, host) in [
            ("http://formation.example:8081", "formation.example:8080"),
            ("http://evil.example", "formation.example"),
            ("http://formation.example", "formation.example:80"),
            ("null", "formation.example"),
            ("ws://formation.example", "formation.example"),
            ("http://formation.example/x", "formation.example/x"),
            ("http://", ""),
        ] {
            assert!(!same_origin(origin, Some(host)), "{origin} {host}");
        }
        assert!(!same_origin("http://localhost:8080", None));
    }
}

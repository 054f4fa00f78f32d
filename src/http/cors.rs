//! Cross-origin reads of the recordings, so that Foxglove in a browser
//! opens `?ds=remote-file&ds.url=http://HOST/v1/recordings/NAME` directly.
//! Only reads (`GET`, `HEAD`, with `Range`) and only from the allowed
//! origins; nothing that changes anything is open to other origins.

use axum::http::{header, HeaderValue, Method};
use tower_http::cors::{AllowOrigin, AllowPrivateNetwork, CorsLayer};

/// Whether `origin` is one of `allowed`: an exact origin
/// (`https://app.foxglove.dev`), or one whose port is `*`
/// (`http://localhost:*`), which matches that scheme and host on any port.
pub fn origin_allowed(allowed: &[String], origin: &str) -> bool {
    allowed.iter().any(|a| match a.strip_suffix(":*") {
        Some(base) => {
            origin == base
                || origin
                    .strip_prefix(base)
                    .and_then(|r| r.strip_prefix(':'))
                    .is_some_and(|port| !port.is_empty() && port.len() <= 5 && port.bytes().all(|b| b.is_ascii_digit()))
        }
        None => origin == a,
    })
}

/// The layer for the recordings routes.
pub fn recordings(allowed: Vec<String>) -> CorsLayer {
    let allowed = std::sync::Arc::new(allowed);
    let check = {
        let allowed = allowed.clone();
        move |origin: &HeaderValue, _: &axum::http::request::Parts| {
            origin.to_str().is_ok_and(|o| origin_allowed(&allowed, o))
        }
    };
    let private = move |origin: &HeaderValue, _: &axum::http::request::Parts| {
        origin.to_str().is_ok_and(|o| origin_allowed(&allowed, o))
    };
    CorsLayer::new()
        .allow_origin(AllowOrigin::predicate(check))
        .allow_methods([Method::GET, Method::HEAD])
        .allow_headers([header::RANGE])
        .expose_headers([
            header::CONTENT_LENGTH,
            header::CONTENT_RANGE,
            header::ACCEPT_RANGES,
            header::CONTENT_DISPOSITION,
        ])
        // A page on a public origin reading from a server on this machine
        // (Chrome's Private Network Access asks in the preflight).
        .allow_private_network(AllowPrivateNetwork::predicate(private))
        .max_age(std::time::Duration::from_secs(600))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_origins_and_any_port() {
        let allowed: Vec<String> = ["https://app.foxglove.dev", "http://localhost:*"].map(String::from).to_vec();
        for ok in ["https://app.foxglove.dev", "http://localhost:8080", "http://localhost:1", "http://localhost"] {
            assert!(origin_allowed(&allowed, ok), "{ok}");
        }
        for bad in [
            "https://app.foxglove.dev.evil.example",
            "http://app.foxglove.dev",
            "http://localhost:80a",
            "http://localhost:8080/x",
            "http://localhost.evil.example:8080",
            "http://localhost:",
            "https://localhost:8080",
            "null",
        ] {
            assert!(!origin_allowed(&allowed, bad), "{bad}");
        }
    }
}

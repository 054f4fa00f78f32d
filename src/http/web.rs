//! The dashboard (`clients/web/`): plain ES modules with no build step,
//! built into the binary, so that `cargo run` serves it with nothing else
//! installed. `/` is its page for a browser (and the JSON index for
//! everything else); `/web/FILE` its files. The page's URLs are relative,
//! so it works under a path prefix, and it speaks only the public API.

use axum::extract::Path;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};

/// One file of the dashboard.
pub struct Asset {
    pub name: &'static str,
    pub content_type: &'static str,
    pub body: &'static [u8],
}

macro_rules! asset {
    ($name:literal, $type:literal) => {
        Asset { name: $name, content_type: $type, body: include_bytes!(concat!("../../clients/web/", $name)) }
    };
}

/// Every file of `clients/web/` (a test checks that none is missing).
pub const ASSETS: &[Asset] = &[
    asset!("index.html", "text/html; charset=utf-8"),
    asset!("style.css", "text/css; charset=utf-8"),
    asset!("api.js", "text/javascript; charset=utf-8"),
    asset!("app.js", "text/javascript; charset=utf-8"),
    asset!("dom.js", "text/javascript; charset=utf-8"),
    asset!("experiments.js", "text/javascript; charset=utf-8"),
    asset!("view.js", "text/javascript; charset=utf-8"),
    asset!("view-camera.js", "text/javascript; charset=utf-8"),
    asset!("view-drawing.js", "text/javascript; charset=utf-8"),
    asset!("view-input.js", "text/javascript; charset=utf-8"),
    asset!("view-timeline.js", "text/javascript; charset=utf-8"),
    asset!("view-compare.js", "text/javascript; charset=utf-8"),
    asset!("view-plots.js", "text/javascript; charset=utf-8"),
    asset!("view-settings.js", "text/javascript; charset=utf-8"),
    asset!("view-models.js", "text/javascript; charset=utf-8"),
    asset!("stream-worker.js", "text/javascript; charset=utf-8"),
];

/// Whether a request asks for a page (a browser's `Accept`) rather than JSON.
pub fn wants_html(headers: &HeaderMap) -> bool {
    headers.get(header::ACCEPT).and_then(|v| v.to_str().ok()).is_some_and(|a| a.contains("text/html"))
}

fn serve(asset: &Asset) -> Response {
    let mut r = (StatusCode::OK, asset.body).into_response();
    let h = r.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(asset.content_type));
    // Small files, and a new server may bring new ones: always revalidate.
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    h.insert(header::X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff"));
    // Only our own scripts, styles and connections (WebSockets included).
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(
            "default-src 'self'; connect-src 'self'; img-src 'self' data:; frame-ancestors 'none'",
        ),
    );
    r
}

/// The dashboard's page.
pub fn page() -> Response {
    serve(&ASSETS[0])
}

pub async fn file(Path(name): Path<String>) -> Response {
    match ASSETS.iter().find(|a| a.name == name) {
        Some(a) => serve(a),
        None => super::error::ApiError::not_found(format!("no dashboard file {name:?}")).into_response(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_file_of_the_dashboard_is_served() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("clients/web");
        let mut on_disk: Vec<String> =
            std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        on_disk.sort();
        let mut served: Vec<String> = ASSETS.iter().map(|a| a.name.to_string()).collect();
        served.sort();
        assert_eq!(on_disk, served);
        assert_eq!(ASSETS[0].name, "index.html");
    }
}

//! Who may do what. Every request but the open ones (`/`, `/healthz`,
//! `/openapi.json`, CORS preflights) needs a token of a role high enough
//! for it: `viewer` to read and stream, `operator` to command sessions,
//! `admin` to create and delete sessions and delete recordings.
//!
//! The token comes as `Authorization: Bearer TOKEN`, or, where a browser
//! cannot set headers (WebSockets, Foxglove Studio's download of a
//! recording by URL), as the query parameter `access_token`, which is taken
//! out of the request before anything else sees it (and is never logged:
//! the request log has the path only). The role is left in the request's
//! extensions, for the WebSockets to check each command against.

use axum::extract::{Request, State};
use axum::http::{header, HeaderValue, Method, StatusCode, Uri};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::error::ApiError;
use super::App;
use crate::config::Role;
use crate::wire::ErrorCode;

/// The query parameter that carries a token.
pub const QUERY_TOKEN: &str = "access_token";

/// The role a request needs; `None` for the open ones.
pub fn required(method: &Method, path: &str) -> Option<Role> {
    // The dashboard's files are public; what it shows comes through the API.
    if method == Method::OPTIONS || matches!(path, "/" | "/healthz" | "/openapi.json") || path.starts_with("/web/") {
        return None;
    }
    let session_itself = path.strip_prefix("/v1/sessions/").is_some_and(|rest| !rest.is_empty() && !rest.contains('/'));
    Some(match *method {
        Method::GET | Method::HEAD => Role::Viewer,
        Method::POST if path == "/v1/sessions" => Role::Admin,
        Method::DELETE if session_itself || path.starts_with("/v1/recordings/") => Role::Admin,
        // It makes a session's task panic.
        Method::POST if path.ends_with("/fault") => Role::Admin,
        // It creates a session, as `POST /v1/sessions` does.
        Method::POST if path.starts_with("/v1/experiments/") && path.ends_with("/session") => Role::Admin,
        _ => Role::Operator,
    })
}

/// The token of a request, and its URI without the token.
fn take_token(req: &Request) -> (Option<String>, Option<Uri>) {
    let bearer = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer ").or_else(|| v.strip_prefix("bearer ")))
        .map(|t| t.trim().to_string());
    let Some(query) = req.uri().query() else { return (bearer, None) };
    let mut token = None;
    let kept: Vec<&str> = query
        .split('&')
        .filter(|pair| match pair.strip_prefix(QUERY_TOKEN).and_then(|r| r.strip_prefix('=')) {
            Some(t) => {
                token = Some(percent_decode(t));
                false
            }
            None => true,
        })
        .collect();
    if token.is_none() {
        return (bearer, None);
    }
    let path = req.uri().path();
    let rebuilt = if kept.is_empty() { path.to_string() } else { format!("{path}?{}", kept.join("&")) };
    (bearer.or(token), rebuilt.parse().ok())
}

/// `%XX` escapes and `+` as a space, as a query carries them.
fn percent_decode(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        match b[i] {
            b'%' if i + 3 <= b.len() => {
                match std::str::from_utf8(&b[i + 1..i + 3]).ok().and_then(|h| u8::from_str_radix(h, 16).ok()) {
                    Some(v) => {
                        out.push(v);
                        i += 3;
                        continue;
                    }
                    None => out.push(b'%'),
                }
            }
            b'+' => out.push(b' '),
            c => out.push(c),
        }
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

fn unauthorized(message: &str) -> Response {
    let mut r = ApiError::new(StatusCode::UNAUTHORIZED, ErrorCode::Unauthorized, None, message).into_response();
    r.headers_mut().insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
    r
}

/// The middleware: finds the token's role, refuses what it does not allow,
/// and leaves the role for the handlers.
pub async fn authorize(State(state): State<App>, mut req: Request, next: Next) -> Response {
    let (token, stripped) = take_token(&req);
    if let Some(uri) = stripped {
        *req.uri_mut() = uri;
    }
    let auth = &state.config().auth;
    let role = if auth.open() {
        Some(Role::Admin)
    } else {
        match token {
            Some(t) => match auth.role(&t) {
                Some(r) => Some(r),
                None => return unauthorized("the token is not one of this server's"),
            },
            None => None,
        }
    };
    if let Some(need) = required(req.method(), req.uri().path()) {
        match role {
            None => {
                return unauthorized(
                    "this server needs an API token: send `Authorization: Bearer TOKEN`, or add `?access_token=TOKEN` \
                     to a WebSocket or download URL",
                )
            }
            Some(r) if r < need => {
                return ApiError::new(
                    StatusCode::FORBIDDEN,
                    ErrorCode::Forbidden,
                    None,
                    format!("this needs the {need} role; the token's role is {r}"),
                )
                .into_response()
            }
            Some(_) => {}
        }
    }
    if let Some(r) = role {
        req.extensions_mut().insert(r);
    }
    next.run(req).await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_route_needs_its_role() {
        use Method as M;
        assert_eq!(required(&M::GET, "/healthz"), None);
        assert_eq!(required(&M::OPTIONS, "/v1/recordings/x.mcap"), None);
        assert_eq!(required(&M::GET, "/metrics"), Some(Role::Viewer));
        assert_eq!(required(&M::GET, "/v1/sessions/3/ws"), Some(Role::Viewer));
        assert_eq!(required(&M::PUT, "/v1/sessions/3/leader"), Some(Role::Operator));
        assert_eq!(required(&M::PATCH, "/v1/sessions/3"), Some(Role::Operator));
        assert_eq!(required(&M::POST, "/v1/sessions/3/obstacles"), Some(Role::Operator));
        assert_eq!(required(&M::DELETE, "/v1/sessions/3/obstacles/1"), Some(Role::Operator));
        assert_eq!(required(&M::POST, "/v1/sessions"), Some(Role::Admin));
        assert_eq!(required(&M::GET, "/v1/sessions/3/history"), Some(Role::Viewer));
        assert_eq!(required(&M::POST, "/v1/sessions/3/seek"), Some(Role::Operator));
        assert_eq!(required(&M::POST, "/v1/sessions/3/fork"), Some(Role::Operator));
        assert_eq!(required(&M::DELETE, "/v1/sessions/3"), Some(Role::Admin));
        assert_eq!(required(&M::DELETE, "/v1/recordings/x.mcap"), Some(Role::Admin));
        assert_eq!(required(&M::POST, "/v1/experiments"), Some(Role::Operator));
        assert_eq!(required(&M::DELETE, "/v1/experiments/2"), Some(Role::Operator));
        assert_eq!(required(&M::GET, "/v1/experiments/2/results"), Some(Role::Viewer));
        assert_eq!(required(&M::POST, "/v1/experiments/2/runs/7/session"), Some(Role::Admin));
        assert_eq!(required(&M::POST, "/v1/sessions/3/fault"), Some(Role::Admin));
    }

    #[test]
    fn a_query_token_is_taken_out_of_the_uri() {
        let req = Request::builder()
            .uri("/v1/sessions/1/ws?frame_rate_hz=5&access_token=abc%2Bdef%3D")
            .body(axum::body::Body::empty())
            .unwrap();
        let (t, uri) = take_token(&req);
        assert_eq!(t.as_deref(), Some("abc+def="));
        assert_eq!(uri.unwrap().to_string(), "/v1/sessions/1/ws?frame_rate_hz=5");
        let req =
            Request::builder().uri("/v1/recordings/a.mcap?access_token=x").body(axum::body::Body::empty()).unwrap();
        assert_eq!(take_token(&req).1.unwrap().to_string(), "/v1/recordings/a.mcap");
        let req = Request::builder()
            .uri("/x?y=1")
            .header("authorization", "Bearer tok")
            .body(axum::body::Body::empty())
            .unwrap();
        assert_eq!(take_token(&req), (Some("tok".into()), None));
        assert_eq!(percent_decode("%zz%4"), "%zz%4");
    }
}

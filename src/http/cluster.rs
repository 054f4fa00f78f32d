//! The cluster at the HTTP edge: which node serves a request. It runs
//! after the edge's own checks (`Host`, `Origin`, tokens), so a request is
//! judged where the client reached the cluster; what it passes on goes
//! through a pipe to the node that owns the session, which serves it with
//! its own router as if the client were connected there.
//!
//! - A route under `/v1/sessions/{id}` goes to the session's node.
//! - `POST /v1/sessions` goes to the node placement picks.
//! - `GET /v1/sessions` and `GET /v1/recordings` are every live node's
//!   lists, merged; a node that does not answer in time is left out, and
//!   the response says which in `Formation-Missing-Nodes`.
//! - `/v1/recordings/{name}` goes to the node that has the file.
//! - `GET /v1/experiments` is every live node's list, merged; a route
//!   under `/v1/experiments/{id}` goes to the node that took it (its
//!   coordinator), and `POST /v1/experiments` stays on this node, which
//!   coordinates it while the cluster runs its batches.
//!
//! Everything else (health, metrics, presets, the dashboard) is this
//! node's own.

use std::net::SocketAddr;
use std::time::Duration;

use axum::body::Body;
use axum::extract::{ConnectInfo, Request, State};
use axum::http::{header, HeaderValue, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use hyper_util::rt::TokioIo;

use super::error::ApiError;
use super::App;
use crate::cluster::{Cluster, Forwarded};
use crate::wire::ErrorCode;

/// How long a node's part of a merged list may take.
const LIST_TIMEOUT: Duration = Duration::from_secs(3);
/// The most bytes of one node's list that are read.
const MAX_LIST_BYTES: usize = 64 << 20;

pub(super) async fn route(State(app): State<App>, req: Request, next: Next) -> Response {
    let Some(cluster) = app.cluster.clone() else { return next.run(req).await };
    if req.extensions().get::<Forwarded>().is_some() {
        return next.run(req).await;
    }
    let path = req.uri().path().to_string();
    let parts: Vec<&str> = path.trim_start_matches('/').split('/').collect();
    match (req.method().clone(), parts.as_slice()) {
        (Method::POST, ["v1", "sessions"]) => create(&cluster, req, next).await,
        (Method::GET, ["v1", "sessions"]) | (Method::GET, ["v1", "recordings"]) => merge(&cluster, req, next).await,
        (_, ["v1", "sessions", id, ..]) => {
            let Ok(id) = id.parse::<u64>() else { return next.run(req).await };
            if app.get(id).is_ok() {
                return next.run(req).await;
            }
            if cluster.is_moving(id) {
                let mut r = ApiError::unavailable(
                    ErrorCode::SessionMoving,
                    format!("session {id} is being restored on this node; retry in a moment"),
                )
                .into_response();
                r.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from_static("1"));
                return r;
            }
            match cluster.owner(id).await {
                Some(node) if node != cluster.node() => forward(&cluster, &node, req).await,
                _ => next.run(req).await,
            }
        }
        (Method::GET, ["v1", "experiments"]) => merge(&cluster, req, next).await,
        (_, ["v1", "experiments", id, ..]) => {
            let Ok(id) = id.parse::<u64>() else { return next.run(req).await };
            if app.experiments.get(id).is_ok() {
                return next.run(req).await;
            }
            let coordinator = match app.experiments.queue() {
                Some(q) => q.coordinator(id).await,
                None => None,
            };
            match coordinator {
                Some(node) if node != cluster.node() && cluster.is_live(&node) => forward(&cluster, &node, req).await,
                _ => next.run(req).await,
            }
        }
        (_, ["v1", "recordings", name]) => {
            let here = app.recordings_dir().is_some_and(|d| crate::sinks::recorder::files::here(&d, name));
            if here || !crate::sinks::recorder::files::valid_name(name) {
                return next.run(req).await;
            }
            match cluster.recording_node(name).await {
                Some(node) => forward(&cluster, &node, req).await,
                None => next.run(req).await,
            }
        }
        _ => next.run(req).await,
    }
}

fn peer(req: &Request) -> SocketAddr {
    req.extensions().get::<ConnectInfo<SocketAddr>>().map_or(SocketAddr::from(([0, 0, 0, 0], 0)), |c| c.0)
}

/// A session created on the node placement picks.
async fn create(cluster: &Cluster, req: Request, next: Next) -> Response {
    let Some(placement) = cluster.place() else {
        return ApiError::unavailable(
            ErrorCode::TooManySessions,
            "no node of the cluster has room for another session",
        )
        .into_response();
    };
    if placement.node == cluster.node() {
        return next.run(req).await;
    }
    let node = placement.node.clone();
    let response = forward(cluster, &node, req).await;
    let id = response
        .headers()
        .get(header::LOCATION)
        .and_then(|l| l.to_str().ok())
        .and_then(|l| l.rsplit('/').next())
        .and_then(|id| id.parse::<u64>().ok());
    if let (StatusCode::CREATED, Some(id)) = (response.status(), id) {
        placement.placed(id);
    }
    response
}

/// Sends `req` to `node` through a pipe and gives back its answer; an
/// upgrade the owner accepts is joined to the client's.
pub async fn forward(cluster: &Cluster, node: &str, mut req: Request) -> Response {
    cluster.stats().forwarded.inc();
    let failed = |why: String| {
        cluster.stats().forward_failures.inc();
        let mut r = ApiError::unavailable(
            ErrorCode::NodeUnavailable,
            format!("node {node} runs this, and it did not answer ({why}); retry shortly"),
        )
        .into_response();
        r.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from_static("1"));
        r
    };
    // A node that left: its sessions are being restored elsewhere, which
    // the directory will say in a moment.
    if !cluster.is_live(node) {
        return failed("it left the cluster; its sessions are being restored on the others".into());
    }
    let io = match cluster.open_pipe(node, peer(&req)).await {
        Ok(io) => io,
        Err(e) => return failed(e.to_string()),
    };
    let (mut sender, conn) = match hyper::client::conn::http1::handshake::<_, Body>(TokioIo::new(io)).await {
        Ok(c) => c,
        Err(e) => return failed(e.to_string()),
    };
    tokio::spawn(async move {
        if let Err(e) = conn.with_upgrades().await {
            tracing::debug!(error = %e, "a forwarded connection ended with an error");
        }
    });
    let upgrade = req.headers().contains_key(header::UPGRADE).then(|| hyper::upgrade::on(&mut req));
    let mut response = match sender.send_request(req).await {
        Ok(r) => r,
        Err(e) => return failed(e.to_string()),
    };
    if response.status() == StatusCode::SWITCHING_PROTOCOLS {
        if let Some(client) = upgrade {
            let owner = hyper::upgrade::on(&mut response);
            tokio::spawn(async move {
                let (Ok(client), Ok(owner)) = (client.await, owner.await) else { return };
                bridge(TokioIo::new(client), TokioIo::new(owner)).await;
            });
        }
    }
    response.map(Body::new)
}

/// Every live node's list (sessions or recordings), as one JSON array,
/// in the order of `id` (sessions) or `name` (recordings).
async fn merge(cluster: &Cluster, req: Request, next: Next) -> Response {
    let others: Vec<String> = cluster.nodes().into_iter().map(|r| r.node).filter(|n| n != cluster.node()).collect();
    let by_id = matches!(req.uri().path(), "/v1/sessions" | "/v1/experiments");
    let subs: Vec<Request> = others
        .iter()
        .map(|_| {
            let mut sub = Request::builder().method(req.method()).uri(req.uri().clone());
            for (k, v) in req.headers() {
                sub = sub.header(k, v);
            }
            let mut sub = sub.body(Body::empty()).expect("a copy of a valid request is valid");
            if let Some(c) = req.extensions().get::<ConnectInfo<SocketAddr>>() {
                sub.extensions_mut().insert(*c);
            }
            sub
        })
        .collect();
    let asks = others.iter().zip(subs).map(|(node, sub)| async move {
        let answer = tokio::time::timeout(LIST_TIMEOUT, async {
            let r = forward(cluster, node, sub).await;
            if !r.status().is_success() {
                return None;
            }
            let bytes = axum::body::to_bytes(r.into_body(), MAX_LIST_BYTES).await.ok()?;
            serde_json::from_slice::<Vec<serde_json::Value>>(&bytes).ok()
        })
        .await;
        (node.clone(), answer.ok().flatten())
    });
    let (local, remote) = futures_util::join!(next.run(req), futures_util::future::join_all(asks));
    if !local.status().is_success() {
        return local;
    }
    let (parts, body) = local.into_parts();
    let Ok(bytes) = axum::body::to_bytes(body, MAX_LIST_BYTES).await else {
        return ApiError::internal("reading this node's list").into_response();
    };
    let Ok(mut all) = serde_json::from_slice::<Vec<serde_json::Value>>(&bytes) else {
        return ApiError::internal("this node's list is not a JSON array").into_response();
    };
    // Nodes the directory gives sessions to that are not live (NATS away,
    // or a node just lost) are missing too.
    let mut missing: Vec<String> =
        cluster.nodes_with_sessions().into_iter().filter(|n| n != cluster.node() && !others.contains(n)).collect();
    for (node, list) in remote {
        match list {
            Some(list) => all.extend(list),
            None => missing.push(node),
        }
    }
    if by_id {
        all.sort_by_key(|s| s["id"].as_u64().unwrap_or(u64::MAX));
    } else {
        all.sort_by(|a, b| a["name"].as_str().cmp(&b["name"].as_str()));
    }
    let mut response =
        Response::from_parts(parts, Body::from(serde_json::to_vec(&all).expect("JSON values serialise")));
    response.headers_mut().remove(header::CONTENT_LENGTH);
    if !missing.is_empty() {
        missing.sort();
        if let Ok(v) = HeaderValue::from_str(&missing.join(",")) {
            response.headers_mut().insert("formation-missing-nodes", v);
        }
    }
    response
}

/// Joins a client's upgraded connection to the owner's. If the owner's
/// side ends without a WebSocket close (its node went away), the client is
/// sent one, `1012` (reconnect), when that falls between frames, so that
/// it is told rather than cut off.
async fn bridge<C, O>(client: C, owner: O)
where
    C: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send + 'static,
    O: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send + 'static,
{
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let (mut client_rd, mut client_wr) = tokio::io::split(client);
    let (mut owner_rd, mut owner_wr) = tokio::io::split(owner);
    let up = tokio::spawn(async move {
        let _ = tokio::io::copy(&mut client_rd, &mut owner_wr).await;
        let _ = owner_wr.shutdown().await;
    });
    let mut frames = Frames::default();
    let mut buf = vec![0u8; 32 * 1024];
    loop {
        match owner_rd.read(&mut buf).await {
            Ok(0) | Err(_) => break,
            Ok(n) => {
                frames.feed(&buf[..n]);
                if client_wr.write_all(&buf[..n]).await.is_err() {
                    up.abort();
                    return;
                }
            }
        }
    }
    if !frames.closed && frames.between() {
        let reason = crate::http::stream::MOVED_REASON.as_bytes();
        let mut close = vec![0x88, (2 + reason.len()) as u8];
        close.extend_from_slice(&crate::http::stream::CLOSE_MOVED.to_be_bytes());
        close.extend_from_slice(reason);
        let _ = client_wr.write_all(&close).await;
    }
    let _ = client_wr.shutdown().await;
    up.abort();
}

/// Where a stream of WebSocket frames is: inside a frame's header or
/// payload, or between frames; and whether a close frame went by.
#[derive(Default)]
struct Frames {
    /// The bytes of a header not complete yet.
    header: Vec<u8>,
    /// Payload bytes of the current frame still to come.
    payload: u64,
    closed: bool,
}

impl Frames {
    fn between(&self) -> bool {
        self.header.is_empty() && self.payload == 0
    }

    fn feed(&mut self, mut bytes: &[u8]) {
        while !bytes.is_empty() {
            if self.payload > 0 {
                let n = (self.payload.min(bytes.len() as u64)) as usize;
                self.payload -= n as u64;
                bytes = &bytes[n..];
                continue;
            }
            self.header.push(bytes[0]);
            bytes = &bytes[1..];
            if let Some((len, payload)) = Self::parse(&self.header) {
                debug_assert_eq!(len, self.header.len());
                if self.header[0] & 0x0f == 0x8 {
                    self.closed = true;
                }
                self.payload = payload;
                self.header.clear();
            }
        }
    }

    /// A complete header's length and its payload length.
    fn parse(h: &[u8]) -> Option<(usize, u64)> {
        if h.len() < 2 {
            return None;
        }
        let masked = h[1] & 0x80 != 0;
        let (ext, short) = match h[1] & 0x7f {
            126 => (2, None),
            127 => (8, None),
            n => (0, Some(u64::from(n))),
        };
        let len = 2 + ext + if masked { 4 } else { 0 };
        if h.len() < len {
            return None;
        }
        let payload = short.unwrap_or_else(|| h[2..2 + ext].iter().fold(0u64, |a, b| (a << 8) | u64::from(*b)));
        Some((len, payload))
    }
}

#[cfg(test)]
mod tests {
    use super::Frames;

    #[test]
    fn frames_are_followed_through_any_split() {
        // A text frame of 5, one of 300 (16-bit length), a masked one of 2,
        // then a close.
        let mut stream = vec![0x81, 5];
        stream.extend_from_slice(b"hello");
        stream.extend_from_slice(&[0x82, 126, 0x01, 0x2c]);
        stream.extend(std::iter::repeat_n(7u8, 300));
        stream.extend_from_slice(&[0x81, 0x82, 1, 2, 3, 4, 9, 9]);
        let before_close = stream.len();
        stream.extend_from_slice(&[0x88, 2, 0x03, 0xe8]);
        for cut in 1..stream.len() {
            let mut f = Frames::default();
            f.feed(&stream[..cut]);
            let boundary = [2 + 5, 2 + 5 + 4 + 300, before_close, stream.len()].contains(&cut);
            assert_eq!(f.between(), boundary, "after {cut} bytes");
            f.feed(&stream[cut..]);
            assert!(f.between() && f.closed, "whole, cut at {cut}");
        }
        let mut f = Frames::default();
        f.feed(&stream[..before_close]);
        assert!(!f.closed);
    }
}

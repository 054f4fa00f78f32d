//! The HTTP edge: the routes under `/v1`, `/healthz` and `/metrics`, our
//! WebSocket (upgraded here), the one error body, and the middleware every
//! request passes: body limit, request counting, the per-client command
//! rate limit, and JSON errors for unknown routes.
//!
//! - `sessions`, `recordings`, `experiments`: the routes. `ws`: our WebSocket protocol;
//!   `foxglove`: the Foxglove WebSocket protocol; `stream`: what both share.
//! - `convert`: wire to session commands and limit checks, for both.
//! - `error`: [`ApiError`], the extractors whose rejections are errors.
//! - `apidoc`: the OpenAPI document and WebSocket schemas.

pub mod apidoc;
mod auth;
pub mod cluster;
pub mod connections;
mod convert;
mod cors;
mod error;
mod experiments;
mod foxglove;
mod guard;
mod history;
mod ratelimit;
mod recordings;
mod sessions;
mod stream;
pub mod web;
mod ws;

pub use error::{ApiError, ErrorBody};

use std::net::{IpAddr, SocketAddr};
use std::sync::Arc;

use axum::extract::{ConnectInfo, DefaultBodyLimit, Request, State};
use axum::http::{header, Method, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Deserialize;
use tower_http::trace::TraceLayer;

use formation_core::presets;

use crate::registry::Registry;
use crate::wire::{ErrorCode, Health, PresetDetail, PresetSummary};
use error::{ApiPath, ApiQuery};
use experiments::*;
use history::{fork, get_history, seek};
use ratelimit::RateLimiter;
use recordings::{delete_recording, download_recording, list_recordings};
use sessions::*;

/// What every handler gets: the registry, and the per-address command rate
/// limit of HTTP clients.
#[derive(Clone)]
pub struct App {
    registry: Registry,
    http_limits: Arc<RateLimiter<IpAddr>>,
    /// The per-address rate of session creation.
    create_limits: Arc<RateLimiter<IpAddr>>,
    /// Snapshots of recordings being written, while they are downloaded.
    snapshots: Arc<recordings::Snapshots>,
    /// The address the server listens on (one of the names it answers to).
    local_addr: SocketAddr,
    /// The OpenAPI document for this server's limits, made once.
    openapi: Arc<serde_json::Value>,
    /// This node's cluster, when it is in one.
    cluster: Option<crate::cluster::Cluster>,
    /// The experiments this node runs.
    experiments: crate::experiments::Experiments,
}

impl std::ops::Deref for App {
    type Target = Registry;
    fn deref(&self) -> &Registry {
        &self.registry
    }
}

impl App {
    fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    /// Whether a client may create one more session now.
    fn allow_create(&self, peer: Option<IpAddr>) -> bool {
        peer.is_none_or(|ip| self.create_limits.allow(ip))
    }

    /// Whether an HTTP client may send one more command now.
    fn allow_command(&self, peer: Option<IpAddr>) -> bool {
        peer.is_none_or(|ip| self.http_limits.allow(ip))
    }
}

/// Every route of the service.
pub fn router(registry: Registry, local_addr: SocketAddr, cluster: Option<crate::cluster::Cluster>) -> Router {
    let body_limit = registry.limits().max_body_bytes;
    let experiments = crate::experiments::Experiments::default();
    // At shutdown the experiments stop at their next check (a few hundred
    // steps); their threads hold nothing that must be finished.
    let (token, stopping) = (registry.shutdown_token().clone(), experiments.clone());
    tokio::spawn(async move {
        token.cancelled().await;
        stopping.cancel_all();
    });
    if let Some(c) = &cluster {
        let (client, node, experiments, registry) =
            (c.client().clone(), c.node().to_string(), experiments.clone(), registry.clone());
        let live = c.clone();
        tokio::spawn(async move {
            let is_live = Box::new(move |n: &str| live.is_live(n));
            match crate::experiments::Queue::start(client, node, experiments.clone(), registry, is_live).await {
                Ok(q) => experiments.set_queue(q),
                Err(e) => tracing::error!(error = %e, "no experiments on this node: their queue could not be made"),
            }
        });
    }
    let state = App {
        experiments,
        http_limits: Arc::new(RateLimiter::new(registry.limits().commands_per_second)),
        create_limits: Arc::new(RateLimiter::new(registry.limits().session_creates_per_second)),
        snapshots: Arc::new(recordings::Snapshots::new(registry.recordings_dir().as_deref())),
        local_addr,
        openapi: Arc::new(apidoc::openapi_for(registry.limits())),
        registry,
        cluster,
    };
    Router::new()
        .route("/", get(index))
        .route("/healthz", get(healthz))
        .route("/metrics", get(metrics))
        .route("/openapi.json", get(openapi))
        .route("/web/{file}", get(web::file))
        .route("/v1/auth", get(auth_info))
        .route("/v1/cluster", get(cluster_info))
        .route("/v1/presets", get(list_presets))
        .route("/v1/presets/{name}", get(get_preset))
        .route("/v1/sessions", get(list_sessions).post(create_session))
        .route("/v1/sessions/{id}", get(get_session).patch(patch_session).delete(delete_session))
        .route("/v1/sessions/{id}/advance", post(advance))
        .route("/v1/sessions/{id}/state", get(get_state))
        .route("/v1/sessions/{id}/leader", get(get_leader).put(set_leader))
        .route("/v1/sessions/{id}/obstacles", get(list_obstacles).post(add_obstacle))
        .route(
            "/v1/sessions/{id}/obstacles/{obstacle_id}",
            get(get_obstacle).put(replace_obstacle).delete(remove_obstacle),
        )
        .route("/v1/sessions/{id}/obstacles/{obstacle_id}/move", post(move_obstacle))
        .route("/v1/sessions/{id}/fault", post(fault))
        .route("/v1/sessions/{id}/vehicles/{vehicle}/failure", post(set_failure))
        .route("/v1/sessions/{id}/history", get(get_history))
        .route("/v1/sessions/{id}/seek", post(seek))
        .route("/v1/sessions/{id}/fork", post(fork))
        .route("/v1/sessions/{id}/ws", get(ws::upgrade))
        .route("/v1/sessions/{id}/foxglove", get(foxglove::upgrade))
        .route("/v1/experiments", get(list_experiments).post(create_experiment))
        .route("/v1/experiments/{id}", get(get_experiment).delete(delete_experiment))
        .route("/v1/experiments/{id}/results", get(experiment_results))
        .route("/v1/experiments/{id}/ws", get(experiment_ws))
        .route("/v1/experiments/{id}/runs/{run}", get(get_run))
        .route("/v1/experiments/{id}/runs/{run}/session", post(run_session))
        .merge(
            // Readable from the browser origins allowed (Foxglove's apps and
            // localhost by default), so that Studio opens a recording by URL.
            Router::new()
                .route("/v1/recordings", get(list_recordings))
                .route("/v1/recordings/{name}", get(download_recording).delete(delete_recording))
                // Set before the layer, so that the layer sees an OPTIONS
                // preflight before the 405 does.
                .method_not_allowed_fallback(method_not_allowed)
                .layer(cors::recordings(state.config().origins.clone())),
        )
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(middleware::from_fn_with_state(state.clone(), auth::authorize))
        // Before the tokens are read (and a query's token taken out of the
        // URI), so that the owner of a session judges the request's token
        // itself; after the edge's Host and Origin checks.
        .layer(middleware::from_fn_with_state(state.clone(), cluster::route))
        .layer(middleware::from_fn_with_state(state.clone(), guard::guard))
        .layer(middleware::from_fn_with_state(state.clone(), edge))
        .layer(DefaultBodyLimit::max(body_limit))
        // The path only: a query may carry a token.
        .layer(TraceLayer::new_for_http().make_span_with(
            |req: &Request| tracing::info_span!("request", method = %req.method(), path = %req.uri().path()),
        ))
        .with_state(state)
}

/// Counts requests and error responses, and applies the command rate limit
/// to every request that changes a session, but `advance`: its cost is the
/// steps it asks for (bounded, on the bulk-stepping threads), not how
/// often, and a parameter sweep advances many paused sessions side by side.
async fn edge(State(state): State<App>, req: Request, next: Next) -> Response {
    let t = state.telemetry().clone();
    t.http_requests.inc();
    let path = req.uri().path();
    let changes = matches!(*req.method(), Method::POST | Method::PUT | Method::PATCH | Method::DELETE)
        && path.starts_with("/v1/sessions/")
        && !path.ends_with("/advance");
    if changes {
        let peer = req.extensions().get::<ConnectInfo<SocketAddr>>().map(|c| c.0.ip());
        if !state.allow_command(peer) {
            t.rate_limited.inc();
            t.http_errors.inc();
            return ApiError::rate_limited().into_response();
        }
    }
    let response = next.run(req).await;
    if response.status().is_client_error() || response.status().is_server_error() {
        t.http_errors.inc();
    }
    response
}

async fn not_found(req: Request) -> ApiError {
    ApiError::not_found(format!("no route {} {}; see /openapi.json", req.method(), req.uri().path()))
}

async fn method_not_allowed(req: Request) -> ApiError {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        ErrorCode::MethodNotAllowed,
        None,
        format!("{} is not allowed on {}; see /openapi.json", req.method(), req.uri().path()),
    )
}

/// The live nodes, with the sessions the directory gives each.
async fn cluster_info(State(state): State<App>) -> Json<crate::wire::ClusterInfo> {
    let Some(c) = &state.cluster else { return Json(crate::wire::ClusterInfo { node: None, nodes: Vec::new() }) };
    let counts = c.sessions_by_node();
    let nodes = c
        .nodes()
        .into_iter()
        .map(|r| crate::wire::NodeInfo {
            sessions: counts.get(&r.node).copied().unwrap_or(0),
            node: r.node,
            version: r.version,
            capacity: r.capacity,
            draining: r.draining,
        })
        .collect();
    Json(crate::wire::ClusterInfo { node: Some(c.node().to_string()), nodes })
}

/// The caller's role, for clients that show only what it allows.
async fn auth_info(
    State(state): State<App>,
    role: Option<axum::Extension<crate::config::Role>>,
) -> Json<crate::wire::AuthInfo> {
    let role = role.map_or(crate::config::Role::Viewer, |r| r.0);
    Json(crate::wire::AuthInfo { role: role.to_string(), tokens_required: !state.config().auth.open() })
}

/// The dashboard for a browser; the service's links for anything else.
async fn index(headers: axum::http::HeaderMap) -> Response {
    if web::wants_html(&headers) {
        return web::page();
    }
    Json(serde_json::json!({
        "service": "formation-server",
        "version": env!("CARGO_PKG_VERSION"),
        "links": {
            "openapi": "/openapi.json",
            "presets": "/v1/presets",
            "sessions": "/v1/sessions",
            "health": "/healthz",
            "metrics": "/metrics",
            "dashboard": "/ (with Accept: text/html)",
        }
    }))
    .into_response()
}

async fn healthz(State(state): State<App>) -> Response {
    let shutting_down = state.shutdown_token().is_cancelled();
    let body = Health {
        status: if shutting_down { "shutting_down" } else { "ok" },
        sessions: state.list().len(),
        uptime_s: state.uptime().as_secs_f64(),
        version: env!("CARGO_PKG_VERSION"),
        capacity: capacity(&state),
    };
    let status = if shutting_down { StatusCode::SERVICE_UNAVAILABLE } else { StatusCode::OK };
    (status, Json(body)).into_response()
}

fn capacity(state: &App) -> crate::wire::Capacity {
    use crate::admission::Door;
    let (open, r) = state.capacity();
    let a = state.admission();
    let c = a.config();
    let refusal = open.err();
    crate::wire::Capacity {
        admitting: refusal.is_none(),
        reason: refusal.as_ref().map(|r| r.reason.as_str()),
        message: refusal.map(|r| r.message),
        cpu_percent: r.cpu * 1e2,
        cpu_limit_percent: c.cpu * 1e2,
        tick_lateness_p99_ms: r.lateness_p99.as_secs_f64() * 1e3,
        tick_lateness_limit_ms: c.lateness.as_secs_f64() * 1e3,
        recorder_busy_percent: r.recorder_busy * 1e2,
        recorder_busy_limit_percent: c.recorder_busy * 1e2,
        recorded_states_dropped: r.states_dropped,
        refused_sessions: a.refused(Door::Session),
        refused_recordings: a.refused(Door::Recording),
        refused_viewers: a.refused(Door::Viewer),
    }
}

async fn metrics(State(state): State<App>) -> Response {
    let mut text = state.telemetry().render(state.session_counts(), state.recorder_stats());
    state.render_admission(&mut text);
    state.history_budget().render(&mut text);
    if let Some(c) = &state.cluster {
        c.render_metrics(&mut text);
    }
    if let Some(q) = state.experiments.queue() {
        q.render_metrics(&mut text);
    }
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4; charset=utf-8")], text).into_response()
}

async fn openapi(State(state): State<App>) -> Response {
    let body = serde_json::to_vec(&*state.openapi).expect("the document serialises");
    ([(header::CONTENT_TYPE, "application/json")], body).into_response()
}

async fn list_presets() -> Json<Vec<PresetSummary>> {
    Json(
        presets::PRESETS
            .iter()
            .map(|p| PresetSummary { name: p.name, description: p.description, duration: p.duration })
            .collect(),
    )
}

#[derive(Deserialize)]
struct SeedQuery {
    seed: Option<u64>,
}

async fn get_preset(
    ApiPath(name): ApiPath<String>,
    ApiQuery(q): ApiQuery<SeedQuery>,
) -> Result<Json<PresetDetail>, ApiError> {
    let info = presets::info(&name).ok_or_else(|| {
        ApiError::new(
            StatusCode::NOT_FOUND,
            ErrorCode::PresetNotFound,
            Some("name".into()),
            format!("no preset named {name:?}"),
        )
    })?;
    let seed = q.seed.unwrap_or(1);
    let spec = presets::spec(info.name, seed).expect("listed presets build");
    let mut wire = crate::wire::spec_to_wire(&spec);
    wire.preset = None;
    wire.seed = None;
    Ok(Json(PresetDetail { name: info.name, description: info.description, duration: info.duration, spec: wire }))
}

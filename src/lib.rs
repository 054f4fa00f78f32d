//! The formation session service: many sessions of the `formation_core`
//! model at once behind HTTP and WebSocket, each recorded to MCAP.
//!
//! Data flows one way, and the modules say so:
//!
//! ```text
//! formation_core ──▶ session ──▶ sinks ──▶ http
//!  (the model)      (actor,     (hub,      (routes, our WebSocket)
//!                    commands)   recorder)
//! ```
//!
//! [`wire`] (the JSON types) and [`telemetry`] (counters) sit below all of
//! them; [`config`] declares every setting; [`registry`] creates sessions and
//! attaches their sinks; [`run`] is the one entry point. [`headless`] runs a
//! scenario to CSV and SVG without a server.

// `!(x > 0.0)` is used on purpose: it rejects NaN along with the small values.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod admission;
pub mod channels;
pub mod cluster;
pub mod config;
pub mod experiments;
pub mod headless;
pub mod http;
pub mod os;
pub mod probe;
pub mod registry;
pub mod session;
pub mod sinks;
pub mod telemetry;
pub mod tokens_file;
pub mod wire;

pub use config::{Config, Limits};
pub use os::raise_fd_limit;

use std::future::Future;
use std::net::SocketAddr;
use std::time::Duration;

use tokio::net::TcpListener;

use registry::Registry;

/// How long shutdown may take before the remaining tasks are abandoned.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(8);

/// How long a node of a cluster may take to hand its sessions over when
/// told to stop, before the rest of shutdown.
const HANDOVER_GRACE: Duration = Duration::from_secs(20);

/// Does everything a server does before it serves: recovers recordings a
/// crash left unfinished, starts keeping the recordings folder within its
/// budget, starts the demo session, and serves `listener` until `shutdown`
/// completes; then closes every WebSocket with 1001, ends every session,
/// finishes every recording and returns within about 10 s.
pub async fn run(
    listener: TcpListener,
    config: Config,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    start(listener, config).await?.serve(shutdown).await
}

/// [`run`] in two halves, for a caller that wants to say where the server
/// is (the binary prints its URLs) before serving.
pub async fn start(listener: TcpListener, mut config: Config) -> std::io::Result<Started> {
    let addr = listener.local_addr()?;
    let mut auto_tokens = None;
    if let (true, Some(path)) = (config.auth.wanted_on(addr), config.auto_tokens_file.clone()) {
        let loaded = tokens_file::load_or_make(&path)
            .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidData, format!("--auto-tokens-file: {e}")))?;
        // `wanted_on` held, so insecure_no_auth is off, as Auth::new leaves it.
        config.auth = config::Auth::new(loaded.tokens).map_err(|e| {
            std::io::Error::new(std::io::ErrorKind::InvalidData, format!("--auto-tokens-file: {}: {e}", path.display()))
        })?;
        tracing::info!(file = %path.display(), made = loaded.made.is_some(), "API tokens from the auto tokens file");
        auto_tokens = Some(AutoTokens { file: path, made: loaded.made });
    }
    if let Some(why) = config.auth.refusal(addr) {
        return Err(std::io::Error::new(std::io::ErrorKind::PermissionDenied, why));
    }
    let tls = match &config.tls {
        Some(files) => Some(
            http::connections::tls_config(files)
                .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e))?,
        ),
        None => None,
    };
    let registry = Registry::new(config);
    registry.spawn_admission_sampler();
    if let Some(folder) = registry.recordings_folder() {
        folder.lock().map_err(|e| std::io::Error::new(std::io::ErrorKind::AddrInUse, e))?;
        // Before any session starts: files a crash left unfinished.
        folder.recover().await;
        folder.spawn_pruner(registry.tracker(), registry.shutdown_token().clone());
    }
    let cluster = match registry.config().cluster.clone() {
        Some(c) => Some(
            cluster::Cluster::join(&c, registry.clone())
                .await
                .map_err(|e| std::io::Error::new(std::io::ErrorKind::ConnectionRefused, e.to_string()))?,
        ),
        None => None,
    };
    let demo = if registry.config().demo {
        let created = match &cluster {
            Some(c) => c.create_demo().await,
            None => registry.create_demo().map(Some),
        };
        match created {
            Ok(None) => {
                tracing::info!("the cluster has sessions already; no demo session started");
                None
            }
            Ok(Some(e)) => {
                tracing::info!(session = e.session.id(), "demo session running");
                Some(e.session.id())
            }
            Err(e) => {
                tracing::error!(error = %e, "the demo session could not start");
                None
            }
        }
    } else {
        None
    };
    Ok(Started { listener, addr, registry, demo, tls, cluster, auto_tokens })
}

/// A server that has done its start-up work; [`Started::serve`] serves it.
pub struct Started {
    listener: TcpListener,
    addr: SocketAddr,
    registry: Registry,
    demo: Option<u64>,
    tls: Option<std::sync::Arc<tokio_rustls::rustls::ServerConfig>>,
    cluster: Option<cluster::Cluster>,
    auto_tokens: Option<AutoTokens>,
}

/// The tokens a server keeps for itself (`--auto-tokens-file`).
#[derive(Debug, Clone)]
pub struct AutoTokens {
    pub file: std::path::PathBuf,
    /// The admin token, when this start made the file.
    pub made: Option<String>,
}

impl Started {
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// The demo session's id, when it runs.
    pub fn demo_session(&self) -> Option<u64> {
        self.demo
    }

    /// This node's name, when it is a node of a cluster.
    pub fn cluster_node(&self) -> Option<&str> {
        self.cluster.as_ref().map(|c| c.node())
    }

    /// Whether it serves TLS (`https://`, `wss://`).
    pub fn tls(&self) -> bool {
        self.tls.is_some()
    }

    /// Where the tokens came from when they came from
    /// `--auto-tokens-file`, with the admin token this start made there:
    /// for the binary to show once (it is never logged).
    pub fn auto_tokens(&self) -> Option<&AutoTokens> {
        self.auto_tokens.as_ref()
    }

    /// Serves until `shutdown` completes (see [`run`]).
    pub async fn serve(self, shutdown: impl Future<Output = ()> + Send + 'static) -> std::io::Result<()> {
        let Started { listener, registry, addr, tls, cluster, .. } = self;
        let token = registry.shutdown_token().clone();
        let signal = {
            let token = token.clone();
            let cluster = cluster.clone();
            async move {
                tokio::select! {
                    _ = shutdown => {}
                    _ = token.cancelled() => {}
                }
                // A node of a cluster first hands its sessions to the
                // others, while it still serves (requests for them go on
                // to their new nodes).
                if let Some(c) = cluster.filter(|_| !token.is_cancelled()) {
                    if tokio::time::timeout(HANDOVER_GRACE, c.hand_over()).await.is_err() {
                        tracing::warn!("handing over took too long; the rest will be restored from their logs");
                    }
                }
                tracing::info!("shutting down: no new connections; closing sockets and ending sessions");
                token.cancel();
            }
        };
        let app = http::router(registry.clone(), addr, cluster.clone());
        if let Some(c) = &cluster {
            c.set_router(app.clone());
        }
        let limits = registry.config().connections;
        let mut served = tokio::spawn(http::connections::serve(
            listener,
            app,
            limits,
            token.clone(),
            registry.telemetry().clone(),
            tls,
        ));
        tokio::spawn(signal);
        let early = tokio::select! {
            r = &mut served => Some(r),
            _ = token.cancelled() => None,
        };
        token.cancel();
        // Plain requests in flight get until the deadline; upgraded sockets,
        // sessions and finishing recordings are the tracker's, and watch the
        // token themselves.
        let deadline = tokio::time::Instant::now() + SHUTDOWN_GRACE;
        let joined = match early {
            Some(r) => Some(r),
            None => match tokio::time::timeout_at(deadline, &mut served).await {
                Ok(r) => Some(r),
                Err(_) => {
                    served.abort();
                    tracing::warn!("requests still in flight at the deadline were dropped");
                    None
                }
            },
        };
        let tracker = registry.tracker();
        tracker.close();
        if tokio::time::timeout_at(deadline, tracker.wait()).await.is_err() {
            tracing::warn!(remaining = tracker.len(), "shutdown grace period over; abandoning the remaining tasks");
        }
        let result = match joined {
            Some(Ok(())) | None => Ok(()),
            Some(Err(e)) => Err(std::io::Error::other(e)),
        };
        tracing::info!("server stopped");
        result
    }
}

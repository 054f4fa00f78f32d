//! Joining: the connection to NATS, the buckets and the stream the
//! cluster keeps its state in, and the pipes other nodes open.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant, SystemTime};

use async_nats::jetstream::{self, kv};

use super::{journal, nats, now_ms, pipe, redacted, Cluster, ClusterError, ClusterStats, Forwarded, Inner, Pipes};
use super::{TicksRecord, LOG_STREAM, NODES_BUCKET, NODE_TTL, SESSIONS_BUCKET, SPEC_SUBJECT, TICKS_BUCKET};
use crate::config::ClusterConfig;
use crate::registry::Registry;

impl Cluster {
    /// Opens a pipe to `node` for a client at `peer`.
    pub async fn open_pipe(&self, node: &str, peer: SocketAddr) -> Result<tokio::io::DuplexStream, ClusterError> {
        self.inner.pipes.open(node, peer).await.map_err(nats)
    }

    /// Serves the pipes other nodes open, each as an HTTP/1.1 connection
    /// to this node's router, from the client the edge saw.
    pub(super) async fn serve_pipes(self, mut accepted: tokio::sync::mpsc::Receiver<pipe::Accepted>) {
        while let Some(a) = accepted.recv().await {
            let Some(router) = self.inner.router.get().cloned() else {
                continue;
            };
            let pipe::Accepted { io, peer, from } = a;
            tokio::spawn(async move {
                let service = hyper::service::service_fn(move |mut req: hyper::Request<hyper::body::Incoming>| {
                    req.extensions_mut().insert(axum::extract::ConnectInfo(peer));
                    req.extensions_mut().insert(Forwarded { from: from.clone() });
                    tower::ServiceExt::oneshot(router.clone(), req)
                });
                let conn = hyper::server::conn::http1::Builder::new()
                    .serve_connection(hyper_util::rt::TokioIo::new(io), service)
                    .with_upgrades();
                if let Err(e) = conn.await {
                    tracing::debug!(error = %e, "a pipe's connection ended with an error");
                }
            });
        }
    }
}

/// A bucket, made if it is not there yet. Its stream is made here, as
/// the key-value convention lays it out (`KV_<bucket>`, subjects
/// `$KV.<bucket>.>`), rather than by the client's `create_key_value`,
/// which first reads account fields that servers before 2.10 do not send.
async fn bucket(
    js: &jetstream::Context,
    name: &str,
    description: &str,
    max_age: Duration,
    max_value: i32,
) -> Result<kv::Store, ClusterError> {
    let config = jetstream::stream::Config {
        name: format!("KV_{name}"),
        description: Some(description.into()),
        subjects: vec![format!("$KV.{name}.>")],
        max_messages_per_subject: 1,
        max_age,
        max_message_size: max_value,
        allow_rollup: true,
        deny_delete: true,
        allow_direct: true,
        discard: jetstream::stream::DiscardPolicy::New,
        ..Default::default()
    };
    js.get_or_create_stream(config).await.map_err(|e| ClusterError::JetStream(e.to_string()))?;
    js.get_key_value(name).await.map_err(|e| ClusterError::JetStream(e.to_string()))
}

/// The NATS client and the JetStream state the cluster keeps.
struct State {
    client: async_nats::Client,
    js: jetstream::Context,
    nodes_kv: kv::Store,
    sessions_kv: kv::Store,
    ticks_kv: kv::Store,
    log: jetstream::stream::Stream,
    connected_since: Arc<Mutex<Option<Instant>>>,
}

impl Cluster {
    /// Connects to NATS (waiting up to `--nats-connect-timeout` for it), makes sure the
    /// buckets and the stream exist, refuses a name another live node
    /// has, and starts the heartbeat, the watches and the pipes.
    pub async fn join(config: &ClusterConfig, registry: Registry) -> Result<Cluster, ClusterError> {
        let stats = Arc::new(ClusterStats::default());
        let state = connect(config, &stats).await?;
        // A live node of the same name would have its sessions taken.
        if let Some(entry) = state.nodes_kv.entry(config.node.clone()).await.map_err(nats)? {
            let fresh = matches!(entry.operation, kv::Operation::Put)
                && SystemTime::now().duration_since(SystemTime::from(entry.created)).unwrap_or_default() < NODE_TTL;
            if fresh {
                return Err(ClusterError::NameTaken(config.node.clone()));
            }
        }
        let inherited = match state.ticks_kv.get(config.node.clone()).await {
            Ok(Some(v)) => serde_json::from_slice::<TicksRecord>(&v).ok(),
            _ => None,
        };
        let (pipes, accepted) =
            Pipes::start(state.client.clone(), config.node.clone(), stats.clone()).await.map_err(nats)?;
        let State { client, js, nodes_kv, sessions_kv, ticks_kv, log, connected_since } = state;
        let cluster = Cluster {
            inner: Arc::new(Inner {
                node: config.node.clone(),
                client,
                js: js.clone(),
                nodes_kv,
                sessions_kv,
                ticks_kv,
                journal: journal::Journal::start(js),
                connected_since,
                moving: Mutex::default(),
                inherited,
                log,
                pipes,
                stats,
                registry,
                view: Mutex::default(),
                router: OnceLock::new(),
                started_at_ms: now_ms(),
                draining: false.into(),
            }),
        };
        cluster.heartbeat_once().await?;
        cluster.spawn_watch(NODES_BUCKET);
        cluster.spawn_watch(SESSIONS_BUCKET);
        tokio::spawn(cluster.clone().heartbeats());
        tokio::spawn(cluster.clone().serve_pipes(accepted));
        cluster.spawn_answers().await?;
        cluster.spawn_adoptions().await?;
        tracing::info!(node = cluster.node(), "joined the cluster");
        Ok(cluster)
    }
}

fn connect_error(config: &ClusterConfig, message: String) -> ClusterError {
    ClusterError::Connect { url: redacted(&config.nats_url), message }
}

/// Connects, waits until the connection is up (or NATS refused this
/// node), and opens the buckets and the stream.
async fn connect(config: &ClusterConfig, stats: &Arc<ClusterStats>) -> Result<State, ClusterError> {
    let connected_since: Arc<Mutex<Option<Instant>>> = Arc::new(Mutex::new(None));
    // Why NATS refused this node, if it did: reported at once rather
    // than after the whole wait.
    let refusal: Arc<Mutex<Option<String>>> = Arc::default();
    let options = options(config).await?.event_callback(events(config, stats, &connected_since, &refusal));
    let urls: Vec<&str> = config.nats_url.split(',').map(str::trim).filter(|u| !u.is_empty()).collect();
    let wait = config.connect_timeout;
    let client = tokio::time::timeout(wait, options.connect(urls))
        .await
        .map_err(|_| connect_error(config, format!("no answer in {} s", wait.as_secs_f64())))?
        .map_err(|e| connect_error(config, e.to_string()))?;
    let js = jetstream::new(client.clone());
    let wait_connected = async {
        loop {
            if client.connection_state() == async_nats::connection::State::Connected {
                return Ok(());
            }
            if let Some(why) = refusal.lock().expect("never poisoned").clone() {
                return Err(why);
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    };
    tokio::time::timeout(wait, wait_connected)
        .await
        .map_err(|_| {
            connect_error(config, format!("not connected after {} s (--nats-connect-timeout)", wait.as_secs_f64()))
        })?
        .map_err(|why| connect_error(config, format!("it refused this node ({why}); check the credentials")))?;
    connected_since.lock().expect("never poisoned").get_or_insert_with(Instant::now);
    let nodes_kv =
        bucket(&js, NODES_BUCKET, "formation-server nodes: each node's record, rewritten every 500 ms", NODE_TTL, 4096)
            .await?;
    let sessions_kv =
        bucket(&js, SESSIONS_BUCKET, "formation-server sessions: the node that runs each", Duration::ZERO, 4096)
            .await?;
    let ticks_kv = bucket(
        &js,
        TICKS_BUCKET,
        "formation-server: the tick each node's sessions have logged up to",
        Duration::ZERO,
        1 << 20,
    )
    .await?;
    let log = js
        .get_or_create_stream(jetstream::stream::Config {
            name: LOG_STREAM.into(),
            description: Some("formation-server: each session's spec, the ids of the cluster".into()),
            subjects: vec![SPEC_SUBJECT.into(), "formation.log.*".into()],
            allow_direct: true,
            // Bounded: past this, new entries are refused (their
            // sessions can then no longer be restored, and say so)
            // rather than old ones dropped, which would break replays.
            max_bytes: i64::try_from(config.log_max_bytes).unwrap_or(i64::MAX),
            discard: jetstream::stream::DiscardPolicy::New,
            max_message_size: 1 << 20,
            ..Default::default()
        })
        .await
        .map_err(|e| {
            let message = e.to_string();
            // JetStream reserves a stream's max_bytes when it makes it.
            if message.contains("10047") {
                ClusterError::Storage { mib: config.log_max_bytes >> 20, message }
            } else {
                ClusterError::JetStream(message)
            }
        })?;
    Ok(State { client, js, nodes_kv, sessions_kv, ticks_kv, log, connected_since })
}

/// The client's options: its name, the credentials (in the URL, a
/// creds file, a client certificate) and the CA.
async fn options(config: &ClusterConfig) -> Result<async_nats::ConnectOptions, ClusterError> {
    let mut options = async_nats::ConnectOptions::new()
        .name(format!("formation-server {}", config.node))
        .retry_on_initial_connect()
        .connection_timeout(Duration::from_secs(5));
    // A user and password, or a token, in a URL: the client does not
    // take them from there itself.
    for url in config.nats_url.split(',').map(str::trim).filter(|u| !u.is_empty()) {
        let addr: async_nats::ServerAddr =
            url.parse().map_err(|e| connect_error(config, format!("{}: {e}", redacted(url))))?;
        match (addr.username(), addr.password()) {
            (Some(user), Some(pass)) => {
                options = options.user_and_password(user.to_string(), pass.to_string());
                break;
            }
            (Some(token), None) => {
                options = options.token(token.to_string());
                break;
            }
            _ => {}
        }
    }
    if let Some(creds) = &config.creds {
        options = options
            .credentials_file(creds)
            .await
            .map_err(|e| connect_error(config, format!("--nats-creds {}: {e}", creds.display())))?;
    }
    if let Some(ca) = &config.ca {
        options = options.add_root_certificates(ca.clone()).require_tls(true);
    }
    if let Some(files) = &config.client_cert {
        options = options.add_client_certificate(files.cert.clone(), files.key.clone());
    }
    Ok(options)
}

/// What the client's connection events do: count reconnects, keep
/// `connected_since`, and note a refusal of the credentials.
fn events(
    config: &ClusterConfig,
    stats: &Arc<ClusterStats>,
    connected_since: &Arc<Mutex<Option<Instant>>>,
    refusal: &Arc<Mutex<Option<String>>>,
) -> impl Fn(async_nats::Event) -> std::pin::Pin<Box<dyn std::future::Future<Output = ()> + Send + Sync>>
       + Send
       + Sync
       + 'static {
    let (events, node_name, since, refused_by) =
        (stats.clone(), config.node.clone(), connected_since.clone(), refusal.clone());
    let first = Arc::new(AtomicBool::new(true));
    move |event| {
        let (stats, node, first, since, refused) =
            (events.clone(), node_name.clone(), first.clone(), since.clone(), refused_by.clone());
        Box::pin(async move {
            match event {
                async_nats::Event::Connected => {
                    // The first connection is not a reconnect.
                    if !first.swap(false, Ordering::AcqRel) {
                        stats.nats_reconnects.inc();
                    }
                    *since.lock().expect("never poisoned") = Some(Instant::now());
                    tracing::info!(node, "connected to NATS");
                }
                async_nats::Event::Disconnected => {
                    *since.lock().expect("never poisoned") = None;
                    tracing::warn!(node, "lost NATS; sessions run on here, and the node reconnects");
                }
                async_nats::Event::ClientError(e) if e.to_string().contains("authorization") => {
                    *refused.lock().expect("never poisoned") = Some(e.to_string());
                    tracing::error!(node, error = %e, "NATS refused this node's credentials");
                }
                async_nats::Event::ServerError(e) if e.to_string().contains("authorization") => {
                    *refused.lock().expect("never poisoned") = Some(e.to_string());
                    tracing::error!(node, error = %e, "NATS refused this node's credentials");
                }
                other => tracing::info!(node, event = %other, "NATS"),
            }
        })
    }
}

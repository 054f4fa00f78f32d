//! A server as one node of a cluster on NATS (`--nats-url`). The cluster
//! keeps nothing of its own making: its state is in JetStream.
//!
//! - **Nodes** (`formation_nodes`, a key-value bucket whose entries expire
//!   after [`NODE_TTL`]): each node writes its record (capacity, sessions,
//!   whether it is draining) every [`HEARTBEAT`]; a node that stops writing
//!   drops out of every node's view.
//! - **Sessions** (`formation_sessions`, a bucket): session id to the node
//!   that runs it, written by that node. Ids are the sequence numbers of
//!   the sessions' specs in the `FORMATION_LOG` stream, so unique across
//!   the cluster without a counter to share.
//! - **Pipes** ([`pipe`]): how a node serves a session another node runs.
//!
//! Placement ([`Cluster::place`]) is the documented rule in
//! `docs/cluster.md`: the live node, not draining, with the lowest share
//! of its capacity in use; ties go to the fewest sessions, then the name.

pub mod journal;
pub mod pipe;
pub mod restore;
pub mod stats;

use std::collections::{BTreeMap, HashMap};
use std::net::SocketAddr;
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use async_nats::jetstream::{self, kv};
use axum::Router;
use bytes::Bytes;
use futures_util::StreamExt;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::config::ClusterConfig;
use crate::registry::{Entry, Registry, RegistryError};
use crate::wire::SessionSpec;
pub use pipe::Pipes;
pub use stats::{ClusterStats, Rejected};

/// How often a node writes its record.
pub const HEARTBEAT: Duration = Duration::from_millis(500);
/// A node record not written again for this long is gone, from the
/// bucket and from every node's view.
pub const NODE_TTL: Duration = Duration::from_secs(2);
/// How long a node waits for another's answer to a small request.
const ASK_TIMEOUT: Duration = Duration::from_secs(2);

const NODES_BUCKET: &str = "formation_nodes";
const SESSIONS_BUCKET: &str = "formation_sessions";
const TICKS_BUCKET: &str = "formation_ticks";
const LOG_STREAM: &str = "FORMATION_LOG";
pub(crate) const SPEC_SUBJECT: &str = "formation.spec";
/// The most bytes the log stream keeps.
const LOG_MAX_BYTES: i64 = 8 << 30;
/// A node that came (back) to NATS waits this long before it takes any
/// node for lost, so that every live node's record has come again first
/// (a record is rewritten every [`HEARTBEAT`] and lives [`NODE_TTL`]).
const SETTLE_AFTER_CONNECT: Duration = Duration::from_secs(3);
/// A session whose node is gone is restored by the node the rendezvous
/// hash picks; if that has not done it after this long, by any node.
const CLAIM_FALLBACK: Duration = Duration::from_secs(2);
/// Sessions handed over at once when a node stops.
const HANDOVER_PARALLEL: usize = 8;

/// A node as it announces itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NodeRecord {
    pub node: String,
    pub version: String,
    /// The most sessions it holds (its `max_sessions`).
    pub capacity: usize,
    pub sessions: usize,
    /// Leaving: takes no new sessions and is handing its own over.
    pub draining: bool,
    pub started_at_ms: u64,
}

/// What a session's directory entry says.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SessionRecord {
    pub node: String,
}

/// The ticks a node's sessions have logged up to (`formation_ticks`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TicksRecord {
    /// `[session, tick]` pairs.
    pub ticks: Vec<(u64, u64)>,
}

/// A node's request that another take one of its sessions, stopped at
/// `tick` (`formation.node.<node>.adopt`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Adopt {
    pub session: u64,
    pub tick: u64,
    pub from: String,
}

/// Marks a request that came through a pipe from another node: it is
/// served here, never sent on again.
#[derive(Debug, Clone)]
pub struct Forwarded {
    pub from: String,
}

/// Why the cluster could not be joined or could not do what was asked.
#[derive(Debug, thiserror::Error)]
pub enum ClusterError {
    #[error("could not reach NATS at {url}: {message}")]
    Connect { url: String, message: String },
    #[error("NATS has no JetStream, which the cluster keeps its state in (start nats-server with -js): {0}")]
    JetStream(String),
    #[error("another live node is named {0:?}; give each node its own --node-name")]
    NameTaken(String),
    #[error("NATS: {0}")]
    Nats(String),
}

fn nats(e: impl std::fmt::Display) -> ClusterError {
    ClusterError::Nats(e.to_string())
}

fn now_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64)
}

/// A node's handle on its cluster; cheap to clone.
#[derive(Clone)]
pub struct Cluster {
    inner: Arc<Inner>,
}

struct Inner {
    node: String,
    client: async_nats::Client,
    js: jetstream::Context,
    nodes_kv: kv::Store,
    sessions_kv: kv::Store,
    ticks_kv: kv::Store,
    log: jetstream::stream::Stream,
    journal: journal::Journal,
    /// Since when the NATS connection has been up (`None` while it is down).
    connected_since: Arc<Mutex<Option<Instant>>>,
    /// The ticks this node's name logged before it (re)started, read
    /// before its first heartbeat overwrites them: for its own sessions
    /// of before, which it restores.
    inherited: Option<TicksRecord>,
    /// Sessions being restored or handed over here, not yet running.
    moving: Mutex<std::collections::HashSet<u64>>,
    pipes: Pipes,
    stats: Arc<ClusterStats>,
    registry: Registry,
    view: Mutex<View>,
    /// The router pipes are served with, set once the server has one.
    router: OnceLock<Router>,
    started_at_ms: u64,
    draining: std::sync::atomic::AtomicBool,
}

/// What a node knows of the cluster, from the two buckets' watches.
#[derive(Default)]
struct View {
    /// Live nodes, with when their record was last seen (here, by this
    /// node's clock: no two clocks are compared).
    nodes: BTreeMap<String, (NodeRecord, Instant)>,
    /// Session to node, as the directory says.
    /// With the entry's revision, for a claim that must not race another.
    owners: HashMap<u64, (String, u64)>,
    /// Sessions whose node is gone, since when this node has known it.
    orphaned: HashMap<u64, Instant>,
    /// Sessions this node placed whose owner answered but whose entry the
    /// watch has not brought yet, so that placements in quick succession
    /// count them; dropped once the directory has them, or after a while.
    placed: HashMap<u64, (String, Instant)>,
    /// Placements under way, by node.
    in_flight: HashMap<String, usize>,
}

impl View {
    fn live(&self, now: Instant) -> impl Iterator<Item = &NodeRecord> {
        self.nodes.values().filter(move |(_, seen)| now.duration_since(*seen) < NODE_TTL).map(|(r, _)| r)
    }

    /// Sessions on each node: the directory's, with the placements it does
    /// not show yet and those under way.
    fn load(&self) -> HashMap<&str, usize> {
        let mut n: HashMap<&str, usize> = HashMap::new();
        for (node, _) in self.owners.values() {
            *n.entry(node.as_str()).or_default() += 1;
        }
        for (id, (node, _)) in &self.placed {
            if !self.owners.contains_key(id) {
                *n.entry(node.as_str()).or_default() += 1;
            }
        }
        for (node, k) in &self.in_flight {
            *n.entry(node.as_str()).or_default() += k;
        }
        n
    }
}

/// A placement under way; counted against its node until dropped.
pub struct Placement {
    cluster: Cluster,
    pub node: String,
}

impl Drop for Placement {
    fn drop(&mut self) {
        let mut v = self.cluster.view();
        if let Some(k) = v.in_flight.get_mut(&self.node) {
            *k -= 1;
            if *k == 0 {
                v.in_flight.remove(&self.node);
            }
        }
    }
}

impl Placement {
    /// The owner took the session as `id`.
    pub fn placed(self, id: u64) {
        self.cluster.view().placed.insert(id, (self.node.clone(), Instant::now()));
    }
}

impl Cluster {
    /// Connects to NATS (waiting up to `--nats-connect-timeout` for it), makes sure the
    /// buckets and the stream exist, refuses a name another live node
    /// has, and starts the heartbeat, the watches and the pipes.
    pub async fn join(config: &ClusterConfig, registry: Registry) -> Result<Cluster, ClusterError> {
        let connect_error = |message: String| ClusterError::Connect { url: redacted(&config.nats_url), message };
        let stats = Arc::new(ClusterStats::default());
        let mut options = async_nats::ConnectOptions::new()
            .name(format!("formation-server {}", config.node))
            .retry_on_initial_connect()
            .connection_timeout(Duration::from_secs(5));
        // A user and password, or a token, in a URL: the client does not
        // take them from there itself.
        for url in config.nats_url.split(',').map(str::trim).filter(|u| !u.is_empty()) {
            let addr: async_nats::ServerAddr =
                url.parse().map_err(|e| connect_error(format!("{}: {e}", redacted(url))))?;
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
                .map_err(|e| connect_error(format!("--nats-creds {}: {e}", creds.display())))?;
        }
        if let Some(ca) = &config.ca {
            options = options.add_root_certificates(ca.clone()).require_tls(true);
        }
        if let Some(files) = &config.client_cert {
            options = options.add_client_certificate(files.cert.clone(), files.key.clone());
        }
        let events = stats.clone();
        let node_name = config.node.clone();
        let first = Arc::new(std::sync::atomic::AtomicBool::new(true));
        let connected_since: Arc<Mutex<Option<Instant>>> = Arc::new(Mutex::new(None));
        let since = connected_since.clone();
        // Why NATS refused this node, if it did: reported at once rather
        // than after the whole wait.
        let refusal: Arc<Mutex<Option<String>>> = Arc::default();
        let refused_by = refusal.clone();
        options = options.event_callback(move |event| {
            let (stats, node, first, since, refused) =
                (events.clone(), node_name.clone(), first.clone(), since.clone(), refused_by.clone());
            async move {
                match event {
                    async_nats::Event::Connected => {
                        // The first connection is not a reconnect.
                        if !first.swap(false, std::sync::atomic::Ordering::AcqRel) {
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
            }
        });
        let urls: Vec<&str> = config.nats_url.split(',').map(str::trim).filter(|u| !u.is_empty()).collect();
        let wait = config.connect_timeout;
        let client = tokio::time::timeout(wait, options.connect(urls))
            .await
            .map_err(|_| connect_error(format!("no answer in {} s", wait.as_secs_f64())))?
            .map_err(|e| connect_error(e.to_string()))?;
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
                connect_error(format!("not connected after {} s (--nats-connect-timeout)", wait.as_secs_f64()))
            })?
            .map_err(|why| connect_error(format!("it refused this node ({why}); check the credentials")))?;
        connected_since.lock().expect("never poisoned").get_or_insert_with(Instant::now);
        let nodes_kv = bucket(
            &js,
            NODES_BUCKET,
            "formation-server nodes: each node's record, rewritten every 500 ms",
            NODE_TTL,
            4096,
        )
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
                max_bytes: LOG_MAX_BYTES,
                discard: jetstream::stream::DiscardPolicy::New,
                max_message_size: 1 << 20,
                ..Default::default()
            })
            .await
            .map_err(|e| ClusterError::JetStream(e.to_string()))?;
        // A live node of the same name would have its sessions taken.
        if let Some(entry) = nodes_kv.entry(config.node.clone()).await.map_err(nats)? {
            let fresh = matches!(entry.operation, kv::Operation::Put)
                && SystemTime::now().duration_since(SystemTime::from(entry.created)).unwrap_or_default() < NODE_TTL;
            if fresh {
                return Err(ClusterError::NameTaken(config.node.clone()));
            }
        }
        let inherited = match ticks_kv.get(config.node.clone()).await {
            Ok(Some(v)) => serde_json::from_slice::<TicksRecord>(&v).ok(),
            _ => None,
        };
        let (pipes, accepted) = Pipes::start(client.clone(), config.node.clone(), stats.clone()).await.map_err(nats)?;
        let cluster = Cluster {
            inner: Arc::new(Inner {
                node: config.node.clone(),
                client,
                js: js.clone(),
                nodes_kv,
                sessions_kv,
                ticks_kv,
                journal: journal::Journal::start(js.clone()),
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

    pub fn node(&self) -> &str {
        &self.inner.node
    }

    pub fn stats(&self) -> &ClusterStats {
        &self.inner.stats
    }

    pub fn pipes(&self) -> &Pipes {
        &self.inner.pipes
    }

    /// The cluster's part of `/metrics`.
    pub fn render_metrics(&self, out: &mut String) {
        self.inner.stats.render(out, self.nodes().len(), self.inner.pipes.open_count());
        self.inner.journal.stats.render(out);
    }

    fn view(&self) -> std::sync::MutexGuard<'_, View> {
        self.inner.view.lock().expect("the cluster view is never poisoned")
    }

    /// Serves the pipes other nodes open with `router`.
    pub fn set_router(&self, router: Router) {
        let _ = self.inner.router.set(router);
    }

    /// This node's record now.
    fn record(&self) -> NodeRecord {
        NodeRecord {
            node: self.inner.node.clone(),
            version: env!("CARGO_PKG_VERSION").into(),
            capacity: self.inner.registry.limits().max_sessions,
            sessions: self.inner.registry.list().len(),
            draining: self.inner.draining.load(std::sync::atomic::Ordering::Acquire),
            started_at_ms: self.inner.started_at_ms,
        }
    }

    async fn heartbeat_once(&self) -> Result<(), ClusterError> {
        let record = self.record();
        let value = serde_json::to_vec(&record).expect("records serialise");
        self.inner.nodes_kv.put(&self.inner.node, value.into()).await.map_err(nats)?;
        // Seen at once by this node, before its watch brings it.
        self.view().nodes.insert(record.node.clone(), (record, Instant::now()));
        let ticks =
            serde_json::to_vec(&TicksRecord { ticks: self.inner.journal.durable_ticks() }).expect("records serialise");
        self.inner.ticks_kv.put(&self.inner.node, ticks.into()).await.map_err(nats)?;
        Ok(())
    }

    async fn heartbeats(self) {
        let mut ticker = tokio::time::interval(HEARTBEAT);
        ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let shutdown = self.inner.registry.shutdown_token().clone();
        loop {
            tokio::select! {
                _ = ticker.tick() => {}
                _ = shutdown.cancelled() => break,
            }
            if let Err(e) = self.heartbeat_once().await {
                self.inner.stats.heartbeats_failed.inc();
                tracing::debug!(error = %e, "heartbeat not written");
            }
            self.forget_lost_nodes();
            self.adopt_orphans();
        }
        // Gone from the cluster at once, not after the record expires.
        let _ = self.inner.nodes_kv.delete(&self.inner.node).await;
    }

    /// Drops nodes whose records stopped, and resets the pipes to them.
    fn forget_lost_nodes(&self) {
        let now = Instant::now();
        let lost: Vec<String> = {
            let mut v = self.view();
            let lost: Vec<String> = v
                .nodes
                .iter()
                .filter(|(_, (_, seen))| now.duration_since(*seen) >= NODE_TTL)
                .map(|(n, _)| n.clone())
                .collect();
            for n in &lost {
                v.nodes.remove(n);
            }
            v.placed.retain(|_, (_, at)| now.duration_since(*at) < Duration::from_secs(30));
            lost
        };
        for n in lost {
            tracing::warn!(node = n, "a node left the cluster");
            self.inner.pipes.reset_node(&n);
        }
    }

    /// Follows a bucket, keeping the view: the latest value of every key
    /// first, then every change. A watch that ends (NATS went away) is
    /// started again.
    fn spawn_watch(&self, bucket: &'static str) {
        let this = self.clone();
        tokio::spawn(async move {
            let shutdown = this.inner.registry.shutdown_token().clone();
            loop {
                let store = if bucket == NODES_BUCKET { &this.inner.nodes_kv } else { &this.inner.sessions_kv };
                match store.watch_with_history(">").await {
                    Ok(mut watch) => loop {
                        let next = tokio::select! {
                            n = watch.next() => n,
                            _ = shutdown.cancelled() => return,
                        };
                        match next {
                            Some(Ok(entry)) => this.apply(bucket, entry),
                            Some(Err(e)) => {
                                tracing::debug!(error = %e, bucket, "watch error");
                                break;
                            }
                            None => break,
                        }
                    },
                    Err(e) => tracing::debug!(error = %e, bucket, "could not watch"),
                }
                tokio::select! {
                    _ = tokio::time::sleep(Duration::from_millis(250)) => {}
                    _ = shutdown.cancelled() => return,
                }
            }
        });
    }

    fn apply(&self, bucket: &str, entry: kv::Entry) {
        let put = matches!(entry.operation, kv::Operation::Put);
        if bucket == NODES_BUCKET {
            let mut v = self.view();
            if !put {
                v.nodes.remove(&entry.key);
                return;
            }
            match serde_json::from_slice::<NodeRecord>(&entry.value) {
                Ok(r) if r.node == entry.key && crate::config::check_node_name(&r.node).is_ok() => {
                    // An old record from the history is not a sign of life.
                    let age = SystemTime::now().duration_since(SystemTime::from(entry.created)).unwrap_or_default();
                    if age < NODE_TTL {
                        v.nodes.insert(r.node.clone(), (r, Instant::now() - age.min(NODE_TTL)));
                    }
                }
                _ => self.inner.stats.reject(Rejected::Foreign),
            }
        } else {
            let Ok(id) = entry.key.parse::<u64>() else {
                self.inner.stats.reject(Rejected::Foreign);
                return;
            };
            let mut v = self.view();
            if !put {
                v.owners.remove(&id);
                v.orphaned.remove(&id);
                return;
            }
            match serde_json::from_slice::<SessionRecord>(&entry.value) {
                Ok(r) if crate::config::check_node_name(&r.node).is_ok() => {
                    v.placed.remove(&id);
                    v.orphaned.remove(&id);
                    let moved_away = r.node != self.inner.node;
                    v.owners.insert(id, (r.node.clone(), entry.revision));
                    drop(v);
                    // Another node runs it now (it took this node for lost,
                    // or this node handed it over): no second copy here.
                    if moved_away && self.inner.registry.get(id).is_ok() {
                        tracing::warn!(
                            session = id,
                            node = r.node,
                            "the session runs on another node now; stopping it here"
                        );
                        let _ = self.inner.registry.delete_session(id);
                    }
                }
                _ => self.inner.stats.reject(Rejected::Foreign),
            }
        }
    }

    /// Whether this node has been on NATS long enough to judge who is gone.
    fn settled(&self) -> bool {
        self.inner.connected_since.lock().expect("never poisoned").is_some_and(|t| t.elapsed() >= SETTLE_AFTER_CONNECT)
    }

    /// Restores the sessions whose node is gone: each by the live node the
    /// rendezvous hash of its id picks (so that they spread), or by any
    /// node once that one has let [`CLAIM_FALLBACK`] pass.
    fn adopt_orphans(&self) {
        if !self.settled() || self.inner.draining.load(std::sync::atomic::Ordering::Acquire) {
            return;
        }
        let now = Instant::now();
        let mine: Vec<(u64, String, u64)> = {
            let mut v = self.view();
            let live: Vec<String> = v.live(now).filter(|r| !r.draining).map(|r| r.node.clone()).collect();
            let all_live: std::collections::HashSet<String> = v.live(now).map(|r| r.node.clone()).collect();
            // Sessions of nodes that are gone, and those the directory gives
            // this node that it does not run (it ran them before a restart).
            let registry = &self.inner.registry;
            let me = &self.inner.node;
            let orphans: Vec<(u64, String, u64)> = v
                .owners
                .iter()
                .filter(|(id, (n, _))| !all_live.contains(n) || (n == me && registry.get(**id).is_err()))
                .map(|(id, (n, rev))| (*id, n.clone(), *rev))
                .collect();
            let mut mine = Vec::new();
            for (id, node, rev) in orphans {
                let since = *v.orphaned.entry(id).or_insert(now);
                let pick = live.iter().max_by_key(|n| rendezvous(id, n));
                if pick.is_some_and(|p| *p == self.inner.node) || now.duration_since(since) >= CLAIM_FALLBACK {
                    mine.push((id, node, rev));
                }
            }
            mine
        };
        for (id, from, revision) in mine {
            if !self.inner.moving.lock().expect("never poisoned").insert(id) {
                continue;
            }
            let this = self.clone();
            tokio::spawn(async move {
                let claimed = this.claim(id, revision).await;
                if claimed {
                    match this.restore(id, &from, None).await {
                        Ok(tick) => tracing::info!(session = id, from, tick, "restored a session of a lost node"),
                        Err(e) => {
                            this.inner.stats.restore_failures.inc();
                            tracing::error!(session = id, from, error = %e, "could not restore a session of a lost node; it is gone");
                            let _ = this.inner.sessions_kv.delete(id.to_string()).await;
                        }
                    }
                }
                this.inner.moving.lock().expect("never poisoned").remove(&id);
            });
        }
    }

    /// Takes session `id` for this node, if its directory entry is still
    /// at `revision` (no other node took it first).
    async fn claim(&self, id: u64, revision: u64) -> bool {
        let record = serde_json::to_vec(&SessionRecord { node: self.inner.node.clone() }).expect("records serialise");
        match self.inner.sessions_kv.update(id.to_string(), record.into(), revision).await {
            Ok(rev) => {
                self.view().owners.insert(id, (self.inner.node.clone(), rev));
                true
            }
            Err(_) => false,
        }
    }

    /// Rebuilds session `id` from its log and starts it here: at `tick`
    /// when the node that ran it said where it stopped, else at the last
    /// tick that node logged. Returns the tick it starts from.
    async fn restore(&self, id: u64, from: &str, tick: Option<u64>) -> Result<u64, String> {
        let logged = restore::read(&self.inner.log, id).await?;
        if logged.ended() {
            let _ = self.inner.log.purge().filter(journal::subject(id)).await;
            let _ = self.inner.log.delete_message(id).await;
            return Err("it had ended".into());
        }
        let target = match tick {
            Some(t) => t,
            None => {
                let record = if from == self.inner.node {
                    self.inner.inherited.clone()
                } else {
                    match self.inner.ticks_kv.get(from).await {
                        Ok(Some(v)) => serde_json::from_slice::<TicksRecord>(&v).ok(),
                        _ => None,
                    }
                };
                let marked = record.and_then(|r| r.ticks.iter().find(|(s, _)| *s == id).map(|(_, t)| *t));
                marked.unwrap_or(0).max(logged.reached())
            }
        };
        let next_seq = logged.next_seq();
        let full = logged.spec.clone();
        let rebuilt = tokio::task::spawn_blocking(move || restore::rebuild(&logged, target))
            .await
            .map_err(|e| e.to_string())??;
        let prepared =
            crate::registry::Prepared::restored(rebuilt.world, full, rebuilt.pacing, rebuilt.name, rebuilt.command_seq);
        self.inner
            .registry
            .start_with(prepared, id, vec![self.inner.journal.sink(id, next_seq)])
            .map_err(|e| e.to_string())?;
        self.inner.stats.restored.inc();
        Ok(target)
    }

    /// Answers other nodes' requests to take a session they are handing over.
    async fn spawn_adoptions(&self) -> Result<(), ClusterError> {
        let subject = format!("formation.node.{}.adopt", self.inner.node);
        let mut sub = self.inner.client.subscribe(subject).await.map_err(nats)?;
        let this = self.clone();
        tokio::spawn(async move {
            while let Some(msg) = sub.next().await {
                let (Some(reply), Ok(adopt)) = (msg.reply.clone(), serde_json::from_slice::<Adopt>(&msg.payload))
                else {
                    this.inner.stats.reject(Rejected::Malformed);
                    continue;
                };
                let this = this.clone();
                tokio::spawn(async move {
                    let answer = this.adopt(&adopt).await;
                    let body = match answer {
                        Ok(()) => serde_json::json!({ "ok": true }),
                        Err(e) => serde_json::json!({ "ok": false, "error": e }),
                    };
                    let _ = this.inner.client.publish(reply, serde_json::to_vec(&body).expect("JSON").into()).await;
                });
            }
        });
        Ok(())
    }

    /// Takes a session another node stopped at `adopt.tick`: only while
    /// the directory still names that node, and only if this one is not
    /// leaving too.
    async fn adopt(&self, adopt: &Adopt) -> Result<(), String> {
        if self.inner.draining.load(std::sync::atomic::Ordering::Acquire) {
            return Err(format!("node {} is leaving too", self.inner.node));
        }
        let id = adopt.session;
        let entry =
            self.inner.sessions_kv.entry(id.to_string()).await.map_err(|e| e.to_string())?.ok_or("no such session")?;
        let owner = serde_json::from_slice::<SessionRecord>(&entry.value).map_err(|e| e.to_string())?;
        if owner.node != adopt.from {
            self.inner.stats.reject(Rejected::Foreign);
            return Err(format!("session {id} runs on {}, not {}", owner.node, adopt.from));
        }
        if !self.inner.moving.lock().expect("never poisoned").insert(id) {
            return Err("already being restored".into());
        }
        let out = async {
            if !self.claim(id, entry.revision).await {
                return Err("another node took it first".to_string());
            }
            self.restore(id, &adopt.from, Some(adopt.tick)).await.map(|_| ())
        }
        .await;
        self.inner.moving.lock().expect("never poisoned").remove(&id);
        out
    }

    /// Whether session `id` is being restored or handed over to this node.
    pub fn is_moving(&self, id: u64) -> bool {
        self.inner.moving.lock().expect("never poisoned").contains(&id)
    }

    /// Hands every session of this node to the others before it stops:
    /// takes no new ones, then stops each at a tick, sees its log in, and
    /// asks another node to take it from exactly there. A session no node
    /// takes is left to be restored from its log once this node is gone.
    pub async fn hand_over(&self) {
        self.inner.draining.store(true, std::sync::atomic::Ordering::Release);
        let _ = self.heartbeat_once().await;
        let sessions = self.inner.registry.list();
        tracing::info!(node = self.node(), sessions = sessions.len(), "handing the sessions over");
        let jobs = sessions.into_iter().map(|e| {
            let this = self.clone();
            async move { this.hand_over_one(e).await }
        });
        let results: Vec<bool> = futures_util::stream::iter(jobs).buffer_unordered(HANDOVER_PARALLEL).collect().await;
        let moved = results.iter().filter(|ok| **ok).count();
        tracing::info!(node = self.node(), moved, left = results.len() - moved, "sessions handed over");
    }

    async fn hand_over_one(&self, e: Entry) -> bool {
        let id = e.session.id();
        let over =
            matches!(e.hub.snapshot().status, crate::wire::SessionStatus::Ended | crate::wire::SessionStatus::Failed);
        if over {
            return false;
        }
        e.hub.moving();
        e.session.stop();
        e.session.stopped().await;
        let tick = e.session.clock().0;
        if !self.inner.journal.flush(id).await {
            tracing::warn!(session = id, "its log is not complete; it cannot be handed over");
            return false;
        }
        for _ in 0..3 {
            let Some(placement) = self.place() else { break };
            let node = placement.node.clone();
            drop(placement);
            let ask = Adopt { session: id, tick, from: self.inner.node.clone() };
            let subject = format!("formation.node.{node}.adopt");
            let answer = tokio::time::timeout(
                Duration::from_secs(10),
                self.inner.client.request(subject, serde_json::to_vec(&ask).expect("JSON").into()),
            )
            .await;
            match answer {
                Ok(Ok(m)) if serde_json::from_slice::<Value>(&m.payload).is_ok_and(|v| v["ok"] == true) => {
                    let _ = self.inner.registry.delete_session(id);
                    self.inner.stats.handed_over.inc();
                    tracing::info!(session = id, node, tick, "handed over");
                    return true;
                }
                other => {
                    tracing::warn!(session = id, node, answer = ?other.map(|r| r.map(|m| String::from_utf8_lossy(&m.payload).into_owned())), "not taken; trying another node")
                }
            }
        }
        false
    }

    /// The live nodes, by name.
    pub fn nodes(&self) -> Vec<NodeRecord> {
        let now = Instant::now();
        self.view().live(now).cloned().collect()
    }

    /// Whether `node` is live, as this node sees it.
    pub fn is_live(&self, node: &str) -> bool {
        let now = Instant::now();
        self.view().live(now).any(|r| r.node == node)
    }

    /// The nodes the directory gives sessions to, live or not.
    pub fn nodes_with_sessions(&self) -> Vec<String> {
        let set: std::collections::BTreeSet<String> = self.view().owners.values().map(|(n, _)| n.clone()).collect();
        set.into_iter().collect()
    }

    /// Sessions the directory gives each node.
    pub fn sessions_by_node(&self) -> BTreeMap<String, usize> {
        self.view().load().into_iter().map(|(n, k)| (n.to_string(), k)).collect()
    }

    /// Where a new session goes (see the module's rule); `None` when no
    /// live node has room.
    pub fn place(&self) -> Option<Placement> {
        let now = Instant::now();
        let mut v = self.view();
        let load = v.load();
        let best = v
            .live(now)
            .filter(|r| !r.draining && r.capacity > 0)
            .map(|r| {
                let n = load.get(r.node.as_str()).copied().unwrap_or(0);
                (r, n)
            })
            .filter(|(r, n)| *n < r.capacity)
            .min_by(|(a, na), (b, nb)| {
                let (ua, ub) = (*na as f64 / a.capacity as f64, *nb as f64 / b.capacity as f64);
                ua.total_cmp(&ub).then(na.cmp(nb)).then(a.node.cmp(&b.node))
            })
            .map(|(r, _)| r.node.clone())?;
        *v.in_flight.entry(best.clone()).or_default() += 1;
        drop(v);
        Some(Placement { cluster: self.clone(), node: best })
    }

    /// The node that runs session `id`, as the directory says (asked of
    /// NATS when the watch has not brought it yet).
    pub async fn owner(&self, id: u64) -> Option<String> {
        if let Some((n, _)) = self.view().owners.get(&id) {
            return Some(n.clone());
        }
        let value = self.inner.sessions_kv.get(id.to_string()).await.ok()??;
        let r = serde_json::from_slice::<SessionRecord>(&value).ok()?;
        Some(r.node)
    }

    /// Creates a session here under a cluster-wide id: the spec is
    /// checked, then logged (its sequence number in the log stream is the
    /// id), the session started, and its directory entry written.
    pub async fn create_session(&self, spec: SessionSpec) -> Result<Entry, RegistryError> {
        // A node that is leaving takes none (a placement made just before
        // it said so): the client retries, and lands on another.
        if self.inner.draining.load(std::sync::atomic::Ordering::Acquire) {
            return Err(RegistryError::ShuttingDown);
        }
        let registry = &self.inner.registry;
        let prepared = registry.prepare(spec)?;
        // Before an id is taken from the log for it.
        registry.check_room(&prepared)?;
        let text = serde_json::to_vec(prepared.spec()).expect("specs serialise");
        let max = self.inner.client.server_info().max_payload;
        if text.len() > max {
            return Err(crate::session::SessionError::limit(
                "spec",
                format!("in a cluster a session's complete spec must fit in one NATS message ({max} bytes); this one is {} bytes", text.len()),
            )
            .into());
        }
        let unavailable =
            |e: &dyn std::fmt::Display| RegistryError::Cluster(format!("the cluster could not take the session: {e}"));
        let ack = self.inner.js.publish(SPEC_SUBJECT, text.into()).await.map_err(|e| unavailable(&e))?;
        let id = ack.await.map_err(|e| unavailable(&e))?.sequence;
        let entry = match registry.start_with(prepared, id, vec![self.inner.journal.sink(id, 1)]) {
            Ok(e) => e,
            Err(e) => {
                let _ = self.inner.log.delete_message(id).await;
                return Err(e);
            }
        };
        let record = serde_json::to_vec(&SessionRecord { node: self.inner.node.clone() }).expect("records serialise");
        let revision = self.inner.sessions_kv.put(id.to_string(), record.into()).await;
        if let Err(e) = &revision {
            let _ = registry.delete_session(id);
            let _ = self.inner.log.delete_message(id).await;
            return Err(unavailable(e));
        }
        if let Ok(rev) = revision {
            self.view().owners.insert(id, (self.inner.node.clone(), rev));
        }
        Ok(entry)
    }

    /// The demo session, on this node, if the cluster has no session yet:
    /// one demo for the cluster, not one more each time a node starts.
    pub async fn create_demo(&self) -> Result<Option<Entry>, RegistryError> {
        let mut keys = self
            .inner
            .sessions_kv
            .keys()
            .await
            .map_err(|e| RegistryError::Cluster(format!("reading the session directory: {e}")))?;
        if keys.next().await.is_some() {
            return Ok(None);
        }
        self.create_session(crate::registry::demo_spec()).await.map(Some)
    }

    /// About to delete session `id`: no longer one to restore.
    pub fn forgetting(&self, id: u64) {
        self.view().owners.remove(&id);
    }

    /// Forgets a session this node ran and deleted.
    pub async fn forget_session(&self, id: u64) {
        self.view().owners.remove(&id);
        if let Err(e) = self.inner.sessions_kv.delete(id.to_string()).await {
            tracing::warn!(session = id, error = %e, "could not remove the session from the directory");
        }
        let _ = self.inner.log.purge().filter(format!("formation.log.{id}")).await;
        let _ = self.inner.log.delete_message(id).await;
    }

    /// Opens a pipe to `node` for a client at `peer`.
    pub async fn open_pipe(&self, node: &str, peer: SocketAddr) -> Result<tokio::io::DuplexStream, ClusterError> {
        self.inner.pipes.open(node, peer).await.map_err(nats)
    }

    /// Serves the pipes other nodes open, each as an HTTP/1.1 connection
    /// to this node's router, from the client the edge saw.
    async fn serve_pipes(self, mut accepted: tokio::sync::mpsc::Receiver<pipe::Accepted>) {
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

    /// Answers other nodes' small questions: whether a recording is here.
    async fn spawn_answers(&self) -> Result<(), ClusterError> {
        let subject = format!("formation.node.{}.recording", self.inner.node);
        let mut sub = self.inner.client.subscribe(subject).await.map_err(nats)?;
        let this = self.clone();
        tokio::spawn(async move {
            while let Some(msg) = sub.next().await {
                let Some(reply) = msg.reply else {
                    this.inner.stats.reject(Rejected::Malformed);
                    continue;
                };
                let answer = match std::str::from_utf8(&msg.payload) {
                    Ok(name) if crate::sinks::recorder::files::valid_name(name) => {
                        let here = this
                            .inner
                            .registry
                            .recordings_dir()
                            .is_some_and(|d| crate::sinks::recorder::files::here(&d, name));
                        Bytes::from_static(if here { b"1" } else { b"0" })
                    }
                    _ => {
                        this.inner.stats.reject(Rejected::Malformed);
                        Bytes::from_static(b"0")
                    }
                };
                let _ = this.inner.client.publish(reply, answer).await;
            }
        });
        Ok(())
    }

    /// The live node, other than this one, that has the recording `name`.
    pub async fn recording_node(&self, name: &str) -> Option<String> {
        let others: Vec<String> = self.nodes().into_iter().map(|r| r.node).filter(|n| n != self.node()).collect();
        let asks = others.into_iter().map(|n| {
            let client = self.inner.client.clone();
            let name = Bytes::from(name.to_string());
            async move {
                let subject = format!("formation.node.{n}.recording");
                match tokio::time::timeout(ASK_TIMEOUT, client.request(subject, name)).await {
                    Ok(Ok(m)) if &m.payload[..] == b"1" => Some(n),
                    _ => None,
                }
            }
        });
        futures_util::future::join_all(asks).await.into_iter().flatten().next()
    }
}

/// NATS URLs as they may be shown: without the password or token in them.
pub fn redacted(urls: &str) -> String {
    urls.split(',')
        .map(|u| {
            let u = u.trim();
            match (u.find("://"), u.rfind('@')) {
                (Some(s), Some(at)) if at > s => format!("{}://***@{}", &u[..s], &u[at + 1..]),
                _ => u.to_string(),
            }
        })
        .collect::<Vec<_>>()
        .join(",")
}

/// The rendezvous (highest random weight) score of node `node` for
/// session `id`: every node computes the same, and the sessions of a lost
/// node spread evenly over the rest.
fn rendezvous(id: u64, node: &str) -> u64 {
    // FNV-1a over the id and the name, then a SplitMix64 finish.
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in id.to_le_bytes().iter().chain(node.as_bytes()) {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h ^= h >> 30;
    h = h.wrapping_mul(0xbf58_476d_1ce4_e5b9);
    h ^= h >> 27;
    h = h.wrapping_mul(0x94d0_49bb_1331_11eb);
    h ^ (h >> 31)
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_are_shown_without_their_secrets() {
        assert_eq!(redacted("nats://u:secret@h:4222, tls://tok@k:1"), "nats://***@h:4222,tls://***@k:1");
        assert_eq!(redacted("nats://127.0.0.1:4222"), "nats://127.0.0.1:4222");
    }

    #[test]
    fn rendezvous_spreads_sessions_evenly() {
        let nodes = ["a", "b", "c"];
        let mut n = [0usize; 3];
        for id in 1..=3000u64 {
            let (k, _) = nodes.iter().enumerate().max_by_key(|(_, name)| rendezvous(id, name)).unwrap();
            n[k] += 1;
        }
        assert!(n.iter().all(|k| (900..=1100).contains(k)), "{n:?}");
        // Without one node, only its share moves.
        let moved = (1..=3000u64)
            .filter(|id| {
                let all = nodes.iter().max_by_key(|name| rendezvous(*id, name)).unwrap();
                let two = nodes[..2].iter().max_by_key(|name| rendezvous(*id, name)).unwrap();
                all != two
            })
            .count();
        assert_eq!(moved, n[2]);
    }
}

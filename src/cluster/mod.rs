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

mod connection;
mod directory;
mod failover;
pub mod journal;
mod membership;
pub mod pipe;
mod placement;
mod records;
pub mod restore;
pub mod stats;

use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use async_nats::jetstream::{self, kv};
use axum::Router;

use crate::registry::Registry;
use membership::View;
pub use pipe::Pipes;
pub use placement::Placement;
pub use records::{Adopt, Forwarded, NodeRecord, SessionRecord, TicksRecord};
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
/// A node that came (back) to NATS waits this long before it takes any
/// node for lost, so that every live node's record has come again first
/// (a record is rewritten every [`HEARTBEAT`] and lives [`NODE_TTL`]).
const SETTLE_AFTER_CONNECT: Duration = Duration::from_secs(3);
/// A session whose node is gone is restored by the node the rendezvous
/// hash picks; if that has not done it after this long, by any node.
const CLAIM_FALLBACK: Duration = Duration::from_secs(2);
/// Sessions handed over at once when a node stops.
const HANDOVER_PARALLEL: usize = 8;

/// Why the cluster could not be joined or could not do what was asked.
#[derive(Debug, thiserror::Error)]
pub enum ClusterError {
    #[error("could not reach NATS at {url}: {message}")]
    Connect { url: String, message: String },
    #[error("NATS has no JetStream, which the cluster keeps its state in (start nats-server with -js): {0}")]
    JetStream(String),
    #[error(
        "NATS has too little JetStream storage for the cluster's log of {mib} MiB: {message}; \
         give nats-server more (jetstream max_file_store) or the nodes a smaller --nats-log-mib"
    )]
    Storage { mib: u64, message: String },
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

impl Cluster {
    pub fn node(&self) -> &str {
        &self.inner.node
    }

    /// The NATS client, for what else runs on the cluster (experiments).
    pub fn client(&self) -> &async_nats::Client {
        &self.inner.client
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_are_shown_without_their_secrets() {
        assert_eq!(redacted("nats://u:secret@h:4222, tls://tok@k:1"), "nats://***@h:4222,tls://***@k:1");
        assert_eq!(redacted("nats://127.0.0.1:4222"), "nats://127.0.0.1:4222");
    }
}

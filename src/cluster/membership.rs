//! Who is in the cluster: this node's heartbeat, and the view of the
//! others that the watches of the two buckets keep.

use std::collections::{BTreeMap, HashMap};
use std::time::{Duration, Instant, SystemTime};

use async_nats::jetstream::kv;
use futures_util::StreamExt;

use super::{nats, Cluster, ClusterError, NodeRecord, Rejected, SessionRecord, TicksRecord};
use super::{HEARTBEAT, NODES_BUCKET, NODE_TTL, SETTLE_AFTER_CONNECT};

/// What a node knows of the cluster, from the two buckets' watches.
#[derive(Default)]
pub(super) struct View {
    /// Live nodes, with when their record was last seen (here, by this
    /// node's clock: no two clocks are compared).
    pub(super) nodes: BTreeMap<String, (NodeRecord, Instant)>,
    /// Session to node, as the directory says.
    /// With the entry's revision, for a claim that must not race another.
    pub(super) owners: HashMap<u64, (String, u64)>,
    /// Sessions whose node is gone, since when this node has known it.
    pub(super) orphaned: HashMap<u64, Instant>,
    /// Sessions this node placed whose owner answered but whose entry the
    /// watch has not brought yet, so that placements in quick succession
    /// count them; dropped once the directory has them, or after a while.
    pub(super) placed: HashMap<u64, (String, Instant)>,
    /// Placements under way, by node.
    pub(super) in_flight: HashMap<String, usize>,
}

impl View {
    pub(super) fn live(&self, now: Instant) -> impl Iterator<Item = &NodeRecord> {
        self.nodes.values().filter(move |(_, seen)| now.duration_since(*seen) < NODE_TTL).map(|(r, _)| r)
    }

    /// Sessions on each node: the directory's, with the placements it does
    /// not show yet and those under way.
    pub(super) fn load(&self) -> HashMap<&str, usize> {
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

impl Cluster {
    /// This node's record now.
    pub(super) fn record(&self) -> NodeRecord {
        NodeRecord {
            node: self.inner.node.clone(),
            version: env!("CARGO_PKG_VERSION").into(),
            capacity: self.inner.registry.limits().max_sessions,
            sessions: self.inner.registry.list().len(),
            draining: self.inner.draining.load(std::sync::atomic::Ordering::Acquire),
            started_at_ms: self.inner.started_at_ms,
        }
    }

    pub(super) async fn heartbeat_once(&self) -> Result<(), ClusterError> {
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

    pub(super) async fn heartbeats(self) {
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
    pub(super) fn forget_lost_nodes(&self) {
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
    pub(super) fn spawn_watch(&self, bucket: &'static str) {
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

    pub(super) fn apply(&self, bucket: &str, entry: kv::Entry) {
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
    pub(super) fn settled(&self) -> bool {
        self.inner.connected_since.lock().expect("never poisoned").is_some_and(|t| t.elapsed() >= SETTLE_AFTER_CONNECT)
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
}

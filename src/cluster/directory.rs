//! The session directory: which node runs each session, and which has
//! each recording.

use bytes::Bytes;
use futures_util::StreamExt;

use super::{nats, Cluster, ClusterError, Rejected, SessionRecord, ASK_TIMEOUT, SPEC_SUBJECT};
use crate::registry::{Entry, RegistryError};
use crate::wire::SessionSpec;

impl Cluster {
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

    /// Answers other nodes' small questions: whether a recording is here.
    pub(super) async fn spawn_answers(&self) -> Result<(), ClusterError> {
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

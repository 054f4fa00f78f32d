//! The session directory: which node runs each session, and which has
//! each recording.

use bytes::Bytes;
use futures_util::StreamExt;

use super::restore::{self, ForkStart, FORK_HEADER};
use super::{journal, nats, Cluster, ClusterError, Rejected, SessionRecord, ASK_TIMEOUT, SPEC_SUBJECT};
use crate::registry::{Entry, Prepared, RegistryError};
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
        self.taking_sessions()?;
        let prepared = self.inner.registry.prepare(spec)?;
        // Before an id is taken from the log for it.
        self.inner.registry.check_room(&prepared)?;
        let id = self.log_spec(&prepared, async_nats::HeaderMap::new()).await?;
        self.start_logged(prepared, id, 1).await
    }

    /// Starts a fork of session `parent` here under a cluster-wide id.
    /// Its log begins with a copy of the parent's commands up to `tick`
    /// (those its seeks left), so that it is rebuilt without the parent,
    /// which may be gone by then.
    pub async fn create_fork(&self, prepared: Prepared, parent: u64, tick: u64) -> Result<Entry, RegistryError> {
        self.taking_sessions()?;
        self.inner.registry.check_room(&prepared)?;
        let unavailable =
            |e: &dyn std::fmt::Display| RegistryError::Cluster(format!("the fork could not be made: {e}"));
        if !self.inner.journal.flush(parent).await {
            return Err(unavailable(&format!(
                "session {parent}'s log is not all in the cluster, so the fork could not be rebuilt on another node"
            )));
        }
        let logged = restore::read(&self.inner.log, parent).await.map_err(|e| unavailable(&e))?;
        let copied: Vec<(u64, &serde_json::Value)> =
            logged.effective().commands.into_iter().filter(|(t, _)| *t <= tick).collect();
        let start =
            ForkStart { parent, tick, prefix: copied.len(), obstacle_changes: prepared.world().obstacles().changes() };
        let mut headers = async_nats::HeaderMap::new();
        headers.insert(FORK_HEADER, serde_json::to_string(&start).expect("JSON").as_str());
        let id = self.log_spec(&prepared, headers).await?;
        let subject = journal::subject(id);
        let mut acks = Vec::with_capacity(copied.len());
        for (i, (tick, event)) in copied.iter().enumerate() {
            let seq = i as u64 + 1;
            let body = serde_json::to_vec(&serde_json::json!({ "seq": seq, "tick": tick, "event": event }))
                .expect("entries serialise");
            let mut headers = async_nats::HeaderMap::new();
            headers.insert("Nats-Msg-Id", format!("{id}.{seq}").as_str());
            match self.inner.js.publish_with_headers(subject.clone(), headers, body.into()).await {
                Ok(ack) => acks.push(ack),
                Err(e) => return Err(self.unlog(id, unavailable(&e)).await),
            }
        }
        for r in futures_util::future::join_all(acks.into_iter().map(|a| async move { a.await })).await {
            if let Err(e) = r {
                return Err(self.unlog(id, unavailable(&e)).await);
            }
        }
        self.start_logged(prepared, id, copied.len() as u64 + 1).await
    }

    /// A node that is leaving takes none (a placement made just before it
    /// said so): the client retries, and lands on another.
    fn taking_sessions(&self) -> Result<(), RegistryError> {
        if self.inner.draining.load(std::sync::atomic::Ordering::Acquire) {
            return Err(RegistryError::ShuttingDown);
        }
        Ok(())
    }

    /// Logs a session's complete spec: its sequence number is the id.
    async fn log_spec(&self, prepared: &Prepared, headers: async_nats::HeaderMap) -> Result<u64, RegistryError> {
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
        let ack = self
            .inner
            .js
            .publish_with_headers(SPEC_SUBJECT, headers, text.into())
            .await
            .map_err(|e| unavailable(&e))?;
        Ok(ack.await.map_err(|e| unavailable(&e))?.sequence)
    }

    /// Takes back what was logged of session `id`, which did not start.
    async fn unlog(&self, id: u64, e: RegistryError) -> RegistryError {
        let _ = self.inner.log.purge().filter(journal::subject(id)).await;
        let _ = self.inner.log.delete_message(id).await;
        e
    }

    /// Starts logged session `id` here, its next entry `next_seq`, and
    /// writes its directory entry.
    async fn start_logged(&self, prepared: Prepared, id: u64, next_seq: u64) -> Result<Entry, RegistryError> {
        let registry = &self.inner.registry;
        let entry = match registry.start_with(prepared, id, vec![self.inner.journal.sink(id, next_seq)]) {
            Ok(e) => e,
            Err(e) => return Err(self.unlog(id, e).await),
        };
        let record = serde_json::to_vec(&SessionRecord { node: self.inner.node.clone() }).expect("records serialise");
        match self.inner.sessions_kv.put(id.to_string(), record.into()).await {
            Ok(rev) => {
                self.view().owners.insert(id, (self.inner.node.clone(), rev));
                Ok(entry)
            }
            Err(e) => {
                let _ = registry.delete_session(id);
                Err(self
                    .unlog(id, RegistryError::Cluster(format!("the cluster could not take the session: {e}")))
                    .await)
            }
        }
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

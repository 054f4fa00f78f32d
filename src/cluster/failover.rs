//! Sessions that change node: restored from their log when their node
//! is lost, handed over when it leaves.

use std::time::{Duration, Instant};

use futures_util::StreamExt;
use serde_json::Value;

use super::placement::rendezvous;
use super::restore::RestoreError;
use super::{journal, nats, restore, Adopt, Cluster, ClusterError, Rejected, SessionRecord, TicksRecord};
use super::{CLAIM_FALLBACK, HANDOVER_PARALLEL};
use crate::registry::Entry;

impl Cluster {
    /// Restores the sessions whose node is gone: each by the live node the
    /// rendezvous hash of its id picks (so that they spread), or by any
    /// node once that one has let [`CLAIM_FALLBACK`] pass.
    pub(super) fn adopt_orphans(&self) {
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
    pub(super) async fn claim(&self, id: u64, revision: u64) -> bool {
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
    pub(super) async fn restore(&self, id: u64, from: &str, tick: Option<u64>) -> Result<u64, RestoreError> {
        let logged = restore::read(&self.inner.log, id).await?;
        if logged.ended() {
            let _ = self.inner.log.purge().filter(journal::subject(id)).await;
            let _ = self.inner.log.delete_message(id).await;
            return Err(RestoreError::Ended);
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
            .map_err(|e| RestoreError::Replay(e.to_string()))??;
        let prepared =
            crate::registry::Prepared::restored(rebuilt.world, full, rebuilt.pacing, rebuilt.name, rebuilt.command_seq)
                .with_origin(rebuilt.origin);
        self.inner.registry.start_with(prepared, id, vec![self.inner.journal.sink(id, next_seq)])?;
        self.inner.stats.restored.inc();
        Ok(target)
    }

    /// Answers other nodes' requests to take a session they are handing over.
    pub(super) async fn spawn_adoptions(&self) -> Result<(), ClusterError> {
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
                        Err(e) => serde_json::json!({ "ok": false, "error": e.to_string() }),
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
    pub(super) async fn adopt(&self, adopt: &Adopt) -> Result<(), RestoreError> {
        if self.inner.draining.load(std::sync::atomic::Ordering::Acquire) {
            return Err(RestoreError::Leaving(self.inner.node.clone()));
        }
        let id = adopt.session;
        let entry = self
            .inner
            .sessions_kv
            .entry(id.to_string())
            .await
            .map_err(|e| RestoreError::Log(e.to_string()))?
            .ok_or(RestoreError::NoSuchSession)?;
        let owner =
            serde_json::from_slice::<SessionRecord>(&entry.value).map_err(|e| RestoreError::Log(e.to_string()))?;
        if owner.node != adopt.from {
            self.inner.stats.reject(Rejected::Foreign);
            return Err(RestoreError::NotTheirs { id, owner: owner.node, asker: adopt.from.clone() });
        }
        if !self.inner.moving.lock().expect("never poisoned").insert(id) {
            return Err(RestoreError::AlreadyMoving);
        }
        let out = async {
            if !self.claim(id, entry.revision).await {
                return Err(RestoreError::TakenFirst);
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

    pub(super) async fn hand_over_one(&self, e: Entry) -> bool {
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
}

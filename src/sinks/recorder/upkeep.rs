//! The recordings folder's upkeep: this server's hold on the folder,
//! the recovery of the files a crash left unfinished (at start), and the
//! retention budget (every `prune_interval`).

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::SystemTime;

use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;

use super::files;
use super::RecorderPool;

/// One server's recordings folder.
pub struct RecordingsFolder {
    dir: PathBuf,
    /// The writers, whose retention and counters the pruning uses; `None`
    /// when they could not start (the folder is still locked and recovered).
    pool: Option<RecorderPool>,
    /// This server's hold on the folder.
    lock: Mutex<Option<files::FolderLock>>,
}

impl RecordingsFolder {
    pub fn new(dir: PathBuf, pool: Option<RecorderPool>) -> Self {
        RecordingsFolder { dir, pool, lock: Mutex::new(None) }
    }

    /// Takes the folder for this server (before recovery, which would
    /// otherwise take another server's live recordings for a crash's
    /// leftovers); an error names the server that has it.
    pub fn lock(&self) -> Result<(), String> {
        match files::lock_folder(&self.dir) {
            Ok(lock) => *self.lock.lock().expect("the folder lock is never poisoned") = Some(lock),
            Err(files::LockError::Held(why)) => return Err(why),
            // Nothing to share, and each recording will fail saying why.
            Err(files::LockError::Unusable(why)) => tracing::error!(error = %why, "the recordings folder is unusable"),
        }
        Ok(())
    }

    /// Rewrites the files a crash left unfinished; called before serving.
    pub async fn recover(&self) {
        let dir = self.dir.clone();
        let results = tokio::task::spawn_blocking(move || files::recover(&dir)).await.unwrap_or_default();
        for r in results {
            match r {
                Ok(r) => {
                    tracing::warn!(from = %r.from, to = %r.to, messages = r.messages, "recovered an unfinished recording")
                }
                Err(e) => tracing::error!(error = %e, "could not recover an unfinished recording"),
            }
        }
    }

    /// Keeps the folder within its budget (one pass).
    pub async fn prune(&self) {
        let Some(pool) = &self.pool else { return };
        let retention = pool.config().retention;
        let dir = self.dir.clone();
        let outcome = tokio::task::spawn_blocking(move || files::prune(&dir, retention, SystemTime::now())).await;
        let outcome = match outcome {
            Ok(Ok(o)) => o,
            Ok(Err(e)) => return tracing::error!(error = %e, "could not prune the recordings folder"),
            Err(e) => return tracing::error!(error = %e, "pruning the recordings folder panicked"),
        };
        let stats = pool.stats();
        for p in &outcome.deleted {
            tracing::info!(name = %p.name, bytes = p.size, reason = p.reason, "deleted a recording to keep the folder within its budget");
            stats.pruned_bytes.add(p.size);
            stats.pruned.inc();
        }
        stats.folder_bytes.set(outcome.total_bytes);
        if outcome.total_bytes > retention.max_total_bytes {
            tracing::warn!(
                bytes = outcome.total_bytes,
                budget = retention.max_total_bytes,
                being_written = outcome.active_bytes,
                "the recordings folder is over its budget with recordings still being written"
            );
        }
    }

    /// Runs [`Self::prune`] at once and then every `prune_interval` until
    /// `token` is cancelled, on `tracker`.
    pub fn spawn_pruner(self: &Arc<Self>, tracker: &TaskTracker, token: CancellationToken) {
        let Some(pool) = &self.pool else { return };
        let period = pool.config().prune_interval;
        let folder = self.clone();
        tracker.spawn(async move {
            let mut every = tokio::time::interval(period);
            every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            loop {
                tokio::select! {
                    _ = every.tick() => folder.prune().await,
                    _ = token.cancelled() => break,
                }
            }
        });
    }
}

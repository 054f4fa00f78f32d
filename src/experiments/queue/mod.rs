//! Experiments on a cluster: their runs spread over the nodes through a
//! JetStream work queue.
//!
//! The node a client asks (the coordinator) checks the experiment, takes
//! a cluster-wide id (a revision of the `formation_experiments` bucket,
//! where the id's entry names the coordinator), cuts the runs into
//! batches and puts one message per batch on the `FORMATION_EXPERIMENT_RUNS`
//! stream (work-queue retention). Every node, the coordinator too, pulls
//! from one shared durable consumer, a batch at a time per core:
//!
//! 1. it gets the experiment's request from its coordinator
//!    (`formation.experiments.<node>.<id>.plan`) and checks it itself, as
//!    the coordinator did (kept for the next batch);
//! 2. runs the batch on a thread at nice 10, telling JetStream it is still
//!    at work every second;
//! 3. reports the rows to the coordinator
//!    (`formation.experiments.<node>.<id>.rows`) and acknowledges the
//!    message only once the coordinator has them.
//!
//! A node that dies (or stops) mid-batch never acknowledges it: JetStream
//! hands the batch to another node after [`ACK_WAIT`]. A run's row
//! depends only on its spec and seed, so a batch run twice gives the same
//! rows, and the coordinator keeps the first report of each batch. The
//! table is the same as on one node. A coordinator that is gone takes its
//! experiments with it: the nodes drop its batches unrun.

mod worker;

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use async_nats::jetstream::{self, consumer, kv};
use bytes::Bytes;
use serde::{Deserialize, Serialize};
use tokio_util::sync::CancellationToken;

use super::{Experiment, ExperimentError, Experiments, Plan, Remote};
use crate::registry::{Registry, RegistryError};
use crate::wire::{ExperimentRequest, RunRow};

const BUCKET: &str = "formation_experiments";
const STREAM: &str = "FORMATION_EXPERIMENT_RUNS";
const CONSUMER: &str = "runners";
const CANCEL_SUBJECT: &str = "formation.experiments.cancel";
/// A batch not acknowledged, nor said to be still at work, for this long
/// goes to another node.
pub const ACK_WAIT: Duration = Duration::from_secs(5);
/// How often a node at work on a batch says so.
const PROGRESS_EVERY: Duration = Duration::from_secs(1);
/// How long a node waits for a coordinator's answer.
const ASK_TIMEOUT: Duration = Duration::from_secs(10);
/// About the vehicle-steps of one batch: a twentieth of a second of a core.
const BATCH_VEHICLE_STEPS: u64 = 500_000;
/// The most runs in one batch (their rows are one NATS message).
const MAX_BATCH: usize = 128;
/// The fewest batches an experiment with this many runs or more is cut in.
const MIN_BATCHES: usize = 64;
/// The most batches of one experiment.
const MAX_BATCHES: usize = 100_000;
/// Other coordinators' plans a node keeps.
const MAX_PLANS: usize = 16;

fn subject(id: u64) -> String {
    format!("formation.experiments.runs.{id}")
}

fn ask_subject(node: &str, id: u64, what: &str) -> String {
    format!("formation.experiments.{node}.{id}.{what}")
}

/// One batch, as it waits in the queue.
#[derive(Debug, Serialize, Deserialize)]
struct Work {
    experiment: u64,
    /// Its coordinator.
    node: String,
    batch: usize,
    /// Its runs, `from..to`.
    from: usize,
    to: usize,
}

/// A batch's rows, as the node that ran it reports them.
#[derive(Debug, Serialize, Deserialize)]
struct Rows {
    batch: usize,
    node: String,
    vehicle_steps: u64,
    rows: Vec<RunRow>,
}

/// Runs per batch for `plan`.
fn batch_size(plan: &Plan) -> usize {
    batch_of(plan.runs(), plan.vehicle_steps())
}

fn batch_of(runs: usize, vehicle_steps: u64) -> usize {
    let runs = runs.max(1);
    let per_run = (vehicle_steps / runs as u64).max(1);
    let by_steps = (BATCH_VEHICLE_STEPS / per_run).clamp(1, MAX_BATCH as u64) as usize;
    // At least MIN_BATCHES of them, so that every node gets a share.
    by_steps.min(runs.div_ceil(MIN_BATCHES)).max(runs.div_ceil(MAX_BATCHES)).min(MAX_BATCH)
}

/// What the queue counts, for `/metrics`.
#[derive(Default)]
struct Counts {
    /// Batches run here, by what became of their report.
    reported: AtomicU64,
    again: AtomicU64,
    dropped: AtomicU64,
    /// Batches handed back to the queue (shutting down, no answer).
    requeued: AtomicU64,
    /// Batches that came here after another node had them.
    redelivered: AtomicU64,
}

/// A node's part in running its cluster's experiments; cheap to clone.
#[derive(Clone)]
pub struct Queue {
    inner: Arc<Inner>,
}

struct Inner {
    node: String,
    client: async_nats::Client,
    js: jetstream::Context,
    ids: kv::Store,
    stream: jetstream::stream::Stream,
    experiments: Experiments,
    registry: Registry,
    /// Whether a node is live, as the cluster sees it.
    is_live: Box<dyn Fn(&str) -> bool + Send + Sync>,
    threads: usize,
    plans: Mutex<HashMap<(String, u64), Arc<Plan>>>,
    /// The experiments with batches running here: their cancel flag, and
    /// how many.
    running: Mutex<HashMap<u64, (Arc<AtomicBool>, usize)>>,
    counts: Counts,
    shutdown: CancellationToken,
}

/// Where a batch's plan comes from.
enum PlanOf {
    Mine(Arc<Experiment>),
    Theirs(Arc<Plan>),
}

impl PlanOf {
    fn plan(&self) -> &Plan {
        match self {
            PlanOf::Mine(e) => e.plan(),
            PlanOf::Theirs(p) => p,
        }
    }
}

/// What to do with a batch's message.
enum Verdict {
    Ack,
    /// Back to the queue, after this long.
    Requeue(Duration),
    /// Never again: its experiment is gone.
    Drop,
}

impl Queue {
    /// Makes the bucket, the stream and the consumer (or finds them), and
    /// starts this node's runners and its answers to other nodes.
    pub async fn start(
        client: async_nats::Client,
        node: String,
        experiments: Experiments,
        registry: Registry,
        is_live: Box<dyn Fn(&str) -> bool + Send + Sync>,
    ) -> Result<Queue, String> {
        let js = jetstream::new(client.clone());
        // The bucket's stream is made as a bucket's would be: Debian's
        // nats-server answers the client's own bucket creation in a shape
        // the client does not read.
        js.get_or_create_stream(jetstream::stream::Config {
            name: format!("KV_{BUCKET}"),
            description: Some("formation-server experiments: each id's coordinating node".into()),
            subjects: vec![format!("$KV.{BUCKET}.>")],
            max_messages_per_subject: 1,
            max_age: Duration::from_secs(7 * 24 * 3600),
            max_bytes: 16 << 20,
            max_message_size: 1024,
            allow_rollup: true,
            deny_delete: true,
            allow_direct: true,
            discard: jetstream::stream::DiscardPolicy::New,
            ..Default::default()
        })
        .await
        .map_err(|e| format!("the {BUCKET} bucket: {e}"))?;
        let ids = js.get_key_value(BUCKET).await.map_err(|e| format!("the {BUCKET} bucket: {e}"))?;
        let stream = js
            .get_or_create_stream(jetstream::stream::Config {
                name: STREAM.into(),
                description: Some("formation-server: experiments' batches of runs, waiting for a node".into()),
                subjects: vec!["formation.experiments.runs.*".into()],
                retention: jetstream::stream::RetentionPolicy::WorkQueue,
                max_bytes: 64 << 20,
                max_message_size: 4096,
                discard: jetstream::stream::DiscardPolicy::New,
                ..Default::default()
            })
            .await
            .map_err(|e| format!("the {STREAM} stream: {e}"))?;
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
        let shutdown = registry.shutdown_token().clone();
        let inner = Arc::new(Inner {
            node,
            client,
            js,
            ids,
            stream,
            experiments,
            registry,
            is_live,
            threads,
            plans: Mutex::default(),
            running: Mutex::default(),
            counts: Counts::default(),
            shutdown,
        });
        let queue = Queue { inner };
        let consumer: consumer::PullConsumer = queue
            .inner
            .stream
            .get_or_create_consumer(
                CONSUMER,
                consumer::pull::Config {
                    durable_name: Some(CONSUMER.into()),
                    description: Some("formation-server nodes, taking batches of runs".into()),
                    ack_policy: consumer::AckPolicy::Explicit,
                    ack_wait: ACK_WAIT,
                    ..Default::default()
                },
            )
            .await
            .map_err(|e| format!("the {CONSUMER} consumer: {e}"))?;
        let asks = queue
            .inner
            .client
            .subscribe(format!("formation.experiments.{}.*.*", queue.inner.node))
            .await
            .map_err(|e| e.to_string())?;
        let cancels = queue.inner.client.subscribe(CANCEL_SUBJECT).await.map_err(|e| e.to_string())?;
        tokio::spawn(queue.clone().answer(asks));
        tokio::spawn(queue.clone().hear_cancels(cancels));
        for _ in 0..threads {
            tokio::spawn(queue.clone().take(consumer.clone()));
        }
        Ok(queue)
    }

    /// Checks `req`, takes an id for it and queues its batches.
    pub async fn start_experiment(&self, req: ExperimentRequest) -> Result<Arc<Experiment>, ExperimentError> {
        let inner = &self.inner;
        inner.experiments.has_room(&inner.registry)?;
        let request = Bytes::from(serde_json::to_vec(&req).expect("requests serialise"));
        let max = inner.client.server_info().max_payload;
        if request.len() > max {
            return Err(RegistryError::Cluster(format!(
                "on a cluster an experiment's request must fit in one NATS message ({max} bytes); this one is {} bytes",
                request.len()
            ))
            .into());
        }
        let registry = inner.registry.clone();
        let plan = tokio::task::spawn_blocking(move || Plan::new(req, &registry))
            .await
            .map_err(|e| RegistryError::Cluster(format!("checking the experiment failed: {e}")))??;
        let unavailable = |e: &dyn std::fmt::Display| {
            ExperimentError::from(RegistryError::Cluster(format!("the cluster could not take the experiment: {e}")))
        };
        let id = inner.ids.put("next", Bytes::new()).await.map_err(|e| unavailable(&e))?;
        inner.ids.put(id.to_string(), Bytes::from(inner.node.clone())).await.map_err(|e| unavailable(&e))?;
        let batch = batch_size(&plan);
        let batches = plan.runs().div_ceil(batch);
        let remote = Remote::new(request, batch, batches);
        let exp = inner.experiments.admit(plan, id, inner.threads, Some(remote), &inner.registry)?;
        if let Err(e) = self.enqueue(id, batch, exp.plan().runs()).await {
            exp.cancel();
            self.purge(id).await;
            return Err(unavailable(&e));
        }
        tracing::info!(experiment = id, runs = exp.plan().runs(), batches, "experiment queued on the cluster");
        Ok(exp)
    }

    async fn enqueue(&self, id: u64, size: usize, runs: usize) -> Result<(), String> {
        let inner = &self.inner;
        let batches = runs.div_ceil(size);
        let mut pending = Vec::new();
        for batch in 0..batches {
            let (from, to) = (batch * size, ((batch + 1) * size).min(runs));
            let work = Work { experiment: id, node: inner.node.clone(), batch, from, to };
            let body = serde_json::to_vec(&work).expect("work serialises");
            pending.push(inner.js.publish(subject(id), body.into()).await.map_err(|e| e.to_string())?);
            // Acknowledged in groups, so that many are in flight at once.
            if pending.len() == 256 || batch + 1 == batches {
                for ack in pending.drain(..) {
                    ack.await.map_err(|e| e.to_string())?;
                }
            }
        }
        Ok(())
    }

    /// Cancels experiment `id` on every node: its batches still waiting
    /// are removed, and those running stop at their next check.
    pub async fn cancel(&self, id: u64) {
        self.purge(id).await;
        let _ = self.inner.client.publish(CANCEL_SUBJECT, Bytes::from(id.to_string())).await;
    }

    async fn purge(&self, id: u64) {
        if let Err(e) = self.inner.stream.purge().filter(subject(id)).await {
            tracing::warn!(experiment = id, error = %e, "could not remove an experiment's waiting batches");
        }
    }

    /// The node that coordinates experiment `id`, as the bucket says.
    pub async fn coordinator(&self, id: u64) -> Option<String> {
        let value = self.inner.ids.get(id.to_string()).await.ok()??;
        String::from_utf8(value.to_vec()).ok()
    }

    pub fn node(&self) -> &str {
        &self.inner.node
    }

    /// The queue's part of `/metrics`.
    pub fn render_metrics(&self, out: &mut String) {
        use std::fmt::Write;
        let c = &self.inner.counts;
        let _ = writeln!(out, "# HELP formation_experiment_batches_total Batches of experiment runs this node ran, by what became of them.");
        let _ = writeln!(out, "# TYPE formation_experiment_batches_total counter");
        for (what, n) in [
            ("reported", &c.reported),
            ("reported_again", &c.again),
            ("dropped", &c.dropped),
            ("requeued", &c.requeued),
        ] {
            let _ =
                writeln!(out, "formation_experiment_batches_total{{outcome=\"{what}\"}} {}", n.load(Ordering::Relaxed));
        }
        let _ = writeln!(out, "# HELP formation_experiment_batches_redelivered_total Batches this node took after another node had them and did not finish.");
        let _ = writeln!(out, "# TYPE formation_experiment_batches_redelivered_total counter");
        let _ =
            writeln!(out, "formation_experiment_batches_redelivered_total {}", c.redelivered.load(Ordering::Relaxed));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batches_are_a_twentieth_of_a_second_and_at_least_sixty_four() {
        // Fig. 8b for 200 s, 1,000 runs: 12,000 vehicle-steps each.
        assert_eq!(batch_of(1000, 12_000_000), 16);
        // 100,000 short runs: by their steps.
        assert_eq!(batch_of(100_000, 100_000 * 6_000), 83);
        // Long runs: one each.
        assert_eq!(batch_of(200, 200 * 10_000_000), 1);
        // Few runs: one each.
        assert_eq!(batch_of(10, 10), 1);
        // Never more than MAX_BATCH runs, nor MAX_BATCHES batches.
        assert_eq!(batch_of(100_000, 100_000), MAX_BATCH);
        assert!(1_000_000usize.div_ceil(batch_of(1_000_000, 1_000_000)) <= MAX_BATCHES);
    }
}

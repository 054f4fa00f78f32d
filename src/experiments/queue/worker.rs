//! A node's runners: batches taken from the queue, run, and reported;
//! and its answers to the nodes that run its own experiments' batches.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use async_nats::jetstream::{consumer, AckKind};
use bytes::Bytes;
use futures_util::StreamExt;

use super::{ask_subject, PlanOf, Queue, Rows, Verdict, Work, ASK_TIMEOUT, MAX_PLANS, PROGRESS_EVERY};
use crate::experiments::{run_one, Outcome, Plan, Report, NICE};
use crate::wire::ExperimentRequest;

impl Queue {
    /// One runner: a batch at a time, until the server shuts down.
    pub(super) async fn take(self, consumer: consumer::PullConsumer) {
        let shutdown = self.inner.shutdown.clone();
        loop {
            let next = async {
                let mut batch = consumer.batch().max_messages(1).expires(Duration::from_secs(2)).messages().await?;
                let next: Result<_, async_nats::Error> = batch.next().await.transpose();
                next
            };
            let message = tokio::select! {
                _ = shutdown.cancelled() => return,
                m = next => m,
            };
            let message = match message {
                Ok(Some(m)) => m,
                Ok(None) => continue,
                Err(e) => {
                    tracing::debug!(error = %e, "could not pull a batch of runs");
                    tokio::select! {
                        _ = shutdown.cancelled() => return,
                        _ = tokio::time::sleep(Duration::from_secs(1)) => continue,
                    }
                }
            };
            if message.info().is_ok_and(|i| i.delivered > 1) {
                self.inner.counts.redelivered.fetch_add(1, Ordering::Relaxed);
            }
            let verdict = match serde_json::from_slice::<Work>(&message.payload) {
                Ok(work) => self.handle(work, &message).await,
                Err(e) => {
                    tracing::warn!(error = %e, "a message in the experiments' queue is not a batch; dropped");
                    Verdict::Drop
                }
            };
            let (kind, count) = match verdict {
                Verdict::Ack => (AckKind::Ack, None),
                Verdict::Requeue(after) => (AckKind::Nak(Some(after)), Some(&self.inner.counts.requeued)),
                Verdict::Drop => (AckKind::Term, Some(&self.inner.counts.dropped)),
            };
            if let Some(c) = count {
                c.fetch_add(1, Ordering::Relaxed);
            }
            if let Err(e) = message.ack_with(kind).await {
                tracing::debug!(error = %e, "could not answer the queue for a batch");
            }
        }
    }

    async fn handle(&self, work: Work, message: &async_nats::jetstream::Message) -> Verdict {
        let inner = &self.inner;
        let id = work.experiment;
        let plan = match self.plan_of(&work).await {
            Ok(p) => p,
            Err(v) => return v,
        };
        if work.from >= work.to || work.to > plan.plan().runs() {
            return Verdict::Drop;
        }
        let batch = work.from..work.to;
        let cancel = self.running(id);
        let steps = Arc::new(AtomicU64::new(0));
        let (tx, mut rx) = tokio::sync::oneshot::channel();
        {
            let (plan, cancel, steps, registry) = (plan, cancel.clone(), steps.clone(), inner.registry.clone());
            let spawned = std::thread::Builder::new().name(format!("experiment-{id}-batch")).spawn(move || {
                crate::os::nice_this_thread(NICE);
                let cpu = crate::os::thread_cpu_time();
                let mut rows = Vec::new();
                let mut cancelled = false;
                for k in batch {
                    match run_one(id, plan.plan(), k, &registry, &cancel, &steps) {
                        Outcome::Row(r) => rows.push(r),
                        Outcome::Failed => {}
                        Outcome::Cancelled => {
                            cancelled = true;
                            break;
                        }
                    }
                }
                crate::session::background::count_cpu(crate::os::thread_cpu_time().saturating_sub(cpu));
                let _ = tx.send((rows, cancelled));
            });
            if spawned.is_err() {
                self.done_running(id);
                return Verdict::Requeue(Duration::from_secs(1));
            }
        }
        let mut every = tokio::time::interval(PROGRESS_EVERY);
        every.tick().await;
        let (rows, cancelled) = loop {
            tokio::select! {
                r = &mut rx => break r.unwrap_or_default(),
                _ = every.tick() => {
                    let _ = message.ack_with(AckKind::Progress).await;
                }
            }
        };
        self.done_running(id);
        if cancelled {
            // Shutting down: another node takes it at once. Cancelled: gone.
            return if inner.shutdown.is_cancelled() { Verdict::Requeue(Duration::ZERO) } else { Verdict::Drop };
        }
        let report =
            Rows { batch: work.batch, node: inner.node.clone(), vehicle_steps: steps.load(Ordering::Relaxed), rows };
        self.report(&work, report).await
    }

    /// The plan of `work`'s experiment: this node's own, or asked of its
    /// coordinator and checked here.
    async fn plan_of(&self, work: &Work) -> Result<PlanOf, Verdict> {
        let inner = &self.inner;
        let id = work.experiment;
        if work.node == inner.node {
            return match inner.experiments.get(id) {
                Ok(e) if e.remote().is_some() && e.is_running() => Ok(PlanOf::Mine(e)),
                _ => Err(Verdict::Drop),
            };
        }
        if !(inner.is_live)(&work.node) {
            return Err(Verdict::Drop);
        }
        let key = (work.node.clone(), id);
        if let Some(p) = inner.plans.lock().expect("never poisoned").get(&key) {
            return Ok(PlanOf::Theirs(p.clone()));
        }
        let answer =
            tokio::time::timeout(ASK_TIMEOUT, inner.client.request(ask_subject(&work.node, id, "plan"), Bytes::new()))
                .await;
        let request = match answer {
            Ok(Ok(m)) => match serde_json::from_slice::<ExperimentRequest>(&m.payload) {
                Ok(r) => r,
                // "gone": cancelled, or not its experiment.
                Err(_) => return Err(Verdict::Drop),
            },
            Ok(Err(e)) if e.kind() == async_nats::client::RequestErrorKind::NoResponders => return Err(Verdict::Drop),
            _ => return Err(Verdict::Requeue(Duration::from_secs(1))),
        };
        let registry = inner.registry.clone();
        let plan = match tokio::task::spawn_blocking(move || Plan::new(request, &registry)).await {
            Ok(Ok(p)) => Arc::new(p),
            Ok(Err(e)) => {
                // This node's limits or presets differ from the
                // coordinator's: another node takes it.
                tracing::warn!(experiment = id, coordinator = %work.node, error = %e, "an experiment's plan does not check here");
                return Err(Verdict::Requeue(Duration::from_secs(5)));
            }
            Err(_) => return Err(Verdict::Requeue(Duration::from_secs(1))),
        };
        let mut plans = inner.plans.lock().expect("never poisoned");
        if plans.len() >= MAX_PLANS {
            plans.clear();
        }
        plans.insert(key, plan.clone());
        Ok(PlanOf::Theirs(plan))
    }

    /// The rows to the coordinator; the batch is done once it has them.
    async fn report(&self, work: &Work, rows: Rows) -> Verdict {
        let inner = &self.inner;
        let report = if work.node == inner.node {
            match inner.experiments.get(work.experiment) {
                Ok(e) => e.report(rows.batch, rows.rows, rows.vehicle_steps, &rows.node),
                Err(_) => Report::Gone,
            }
        } else {
            let body = Bytes::from(serde_json::to_vec(&rows).expect("rows serialise"));
            let subject = ask_subject(&work.node, work.experiment, "rows");
            match tokio::time::timeout(ASK_TIMEOUT, inner.client.request(subject, body)).await {
                Ok(Ok(m)) => match &m.payload[..] {
                    b"taken" => Report::Taken,
                    b"again" => Report::Again,
                    _ => Report::Gone,
                },
                Ok(Err(e)) if e.kind() == async_nats::client::RequestErrorKind::NoResponders => Report::Gone,
                _ => return Verdict::Requeue(Duration::from_secs(1)),
            }
        };
        let counts = &inner.counts;
        match report {
            Report::Taken => counts.reported.fetch_add(1, Ordering::Relaxed),
            Report::Again => counts.again.fetch_add(1, Ordering::Relaxed),
            Report::Gone => return Verdict::Drop,
        };
        Verdict::Ack
    }

    /// The cancel flag of experiment `id`'s batches here, one more of them
    /// counted as running.
    fn running(&self, id: u64) -> Arc<AtomicBool> {
        let mut running = self.inner.running.lock().expect("never poisoned");
        let entry = running.entry(id).or_insert_with(|| (Arc::new(AtomicBool::new(false)), 0));
        entry.1 += 1;
        if self.inner.shutdown.is_cancelled() {
            entry.0.store(true, Ordering::Release);
        }
        entry.0.clone()
    }

    fn done_running(&self, id: u64) {
        let mut running = self.inner.running.lock().expect("never poisoned");
        if let Some(entry) = running.get_mut(&id) {
            entry.1 -= 1;
            if entry.1 == 0 {
                running.remove(&id);
            }
        }
    }

    /// Cancels, here, the batches of experiments cancelled on their
    /// coordinator, and all of them at shutdown.
    pub(super) async fn hear_cancels(self, mut cancels: async_nats::Subscriber) {
        let shutdown = self.inner.shutdown.clone();
        loop {
            let id = tokio::select! {
                _ = shutdown.cancelled() => None,
                m = cancels.next() => match m {
                    Some(m) => std::str::from_utf8(&m.payload).ok().and_then(|s| s.parse::<u64>().ok()),
                    None => return,
                },
            };
            let running = self.inner.running.lock().expect("never poisoned");
            for (exp, (flag, _)) in running.iter() {
                if id.is_none_or(|id| id == *exp) {
                    flag.store(true, Ordering::Release);
                }
            }
            if id.is_none() {
                return;
            }
        }
    }

    /// Answers the nodes that run this node's experiments: their plans,
    /// and their batches' rows.
    pub(super) async fn answer(self, mut asks: async_nats::Subscriber) {
        while let Some(m) = asks.next().await {
            let Some(reply) = m.reply.clone() else { continue };
            let mut parts = m.subject.rsplit('.');
            let (what, id) = (parts.next(), parts.next().and_then(|s| s.parse::<u64>().ok()));
            let exp = id.and_then(|id| self.inner.experiments.get(id).ok()).filter(|e| e.remote().is_some());
            let answer: Bytes = match (what, exp) {
                (Some("plan"), Some(e)) if e.is_running() => e.remote().expect("filtered").request.clone(),
                (Some("rows"), Some(e)) => match serde_json::from_slice::<Rows>(&m.payload) {
                    Ok(r) => match e.report(r.batch, r.rows, r.vehicle_steps, &r.node) {
                        Report::Taken => Bytes::from_static(b"taken"),
                        Report::Again => Bytes::from_static(b"again"),
                        Report::Gone => Bytes::from_static(b"gone"),
                    },
                    Err(e) => {
                        tracing::warn!(error = %e, "a batch's report is not rows");
                        Bytes::from_static(b"bad")
                    }
                },
                _ => Bytes::from_static(b"gone"),
            };
            let _ = self.inner.client.publish(reply, answer).await;
        }
    }
}

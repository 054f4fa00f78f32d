//! Experiments: many runs of a scenario in one request, stepped in batch.
//!
//! An experiment is checked whole ([`plan::Plan`]) before anything runs.
//! Its runs are then taken one by one from a shared counter by threads of
//! its own, one per core, at nice 10 like the bulk-stepping threads: a
//! paced session's tick comes first, and an experiment takes what is
//! left. Each run is a world stepped to its end without a session, hub,
//! wheel or timer ([`run::run`]); its row depends only on its spec and
//! seed, never on the thread or the order, so the table is the same on
//! any number of threads. Experiments kept are bounded; the oldest done
//! one goes first.
//!
//! - `plan`: the request checked and laid out as runs.
//! - `run`: one run, measured.
//! - `table`: the rows, the spread across seeds, CSV.

mod plan;
mod queue;
pub mod run;
mod table;

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

pub use plan::Plan;
pub use queue::Queue;
pub use table::{csv, groups};

use crate::registry::{Registry, RegistryError};
use crate::wire::{ExperimentInfo, ExperimentLinks, ExperimentRequest, ExperimentStatus, RunDetail, RunRow};

/// How much lower than the sessions' threads the experiments' run.
pub(crate) const NICE: i32 = 10;

/// Why an experiment could not be started or found.
#[derive(Debug, thiserror::Error)]
pub enum ExperimentError {
    #[error(transparent)]
    Invalid(#[from] RegistryError),
    #[error("no experiment with id {0}")]
    NotFound(u64),
    #[error("no run {run} in experiment {id}: it has runs 0 to {}", .runs.saturating_sub(1))]
    NoRun { id: u64, run: u64, runs: u64 },
    #[error("{0} experiments are running, the most allowed (--max-experiments-running); wait for one or cancel it")]
    TooManyRunning(usize),
    #[error("{0} experiments are kept and all are running (--max-experiments-kept); cancel or delete one")]
    TooManyKept(usize),
}

/// One experiment: its plan, and its runs' rows as they come.
pub struct Experiment {
    pub id: u64,
    plan: Plan,
    created_at_ms: u64,
    started: Instant,
    threads: usize,
    /// The next run to take.
    next: AtomicUsize,
    done: AtomicUsize,
    vehicle_steps: AtomicU64,
    cancel: AtomicBool,
    rows: Mutex<Vec<Option<RunRow>>>,
    /// When the last thread finished.
    finished: Mutex<Option<Instant>>,
    threads_left: AtomicUsize,
    /// Set when the cluster runs its batches rather than threads here.
    remote: Option<Remote>,
}

/// What the node that took an experiment keeps while the cluster runs it.
pub(crate) struct Remote {
    /// The request, for the nodes that run its batches.
    pub request: bytes::Bytes,
    /// Runs a batch has (the last may have fewer).
    pub batch: usize,
    /// Which batches have been reported.
    reported: Mutex<Vec<bool>>,
    /// The nodes that reported a batch.
    nodes: Mutex<std::collections::BTreeSet<String>>,
}

impl Remote {
    pub(crate) fn new(request: bytes::Bytes, batch: usize, batches: usize) -> Remote {
        Remote { request, batch, reported: Mutex::new(vec![false; batches]), nodes: Mutex::default() }
    }
}

/// What a batch's report did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Report {
    Taken,
    /// Reported before (a batch run twice, after a redelivery).
    Again,
    /// The experiment was cancelled, or is not this node's.
    Gone,
}

impl Experiment {
    pub fn plan(&self) -> &Plan {
        &self.plan
    }

    pub fn status(&self) -> ExperimentStatus {
        let finished = self.finished.lock().expect("never poisoned").is_some();
        match (finished, self.cancel.load(Ordering::Acquire)) {
            (false, _) => ExperimentStatus::Running,
            (true, true) if self.done.load(Ordering::Acquire) < self.plan.runs() => ExperimentStatus::Cancelled,
            (true, _) => ExperimentStatus::Done,
        }
    }

    pub fn info(&self) -> ExperimentInfo {
        let finished = *self.finished.lock().expect("never poisoned");
        let elapsed = finished.unwrap_or_else(Instant::now).duration_since(self.started).as_secs_f64();
        let steps = self.vehicle_steps.load(Ordering::Relaxed);
        let rate = if elapsed > 0.0 { steps as f64 / elapsed } else { 0.0 };
        let status = self.status();
        let left = self.plan.vehicle_steps().saturating_sub(steps) as f64;
        let eta_s = (status == ExperimentStatus::Running && rate > 0.0).then(|| left / rate);
        ExperimentInfo {
            id: self.id,
            name: self.plan.name.clone(),
            status,
            created_at_ms: self.created_at_ms,
            vary: self.plan.keys.clone(),
            seeds: self.plan.seeds.clone(),
            runs: self.plan.runs() as u64,
            runs_done: self.done.load(Ordering::Acquire) as u64,
            vehicle_steps: steps,
            vehicle_steps_per_second: rate,
            elapsed_s: elapsed,
            eta_s,
            threads: self.threads as u64,
            nodes: self
                .remote
                .as_ref()
                .map_or_else(Vec::new, |r| r.nodes.lock().expect("never poisoned").iter().cloned().collect()),
            links: ExperimentLinks::of(self.id),
        }
    }

    /// The rows of the runs done, in run order.
    pub fn rows(&self) -> Vec<RunRow> {
        self.rows.lock().expect("never poisoned").iter().flatten().cloned().collect()
    }

    pub fn run_detail(&self, run: u64, registry: &Registry) -> Result<RunDetail, ExperimentError> {
        let runs = self.plan.runs() as u64;
        if run >= runs {
            return Err(ExperimentError::NoRun { id: self.id, run, runs });
        }
        let k = run as usize;
        let (p, s) = self.plan.split(k);
        let row = self.rows.lock().expect("never poisoned")[k].clone();
        let spec = self.plan.spec(k, registry)?;
        Ok(RunDetail { run, values: self.plan.values_at(p), seed: self.plan.seeds[s], spec, row })
    }

    pub(crate) fn is_running(&self) -> bool {
        self.finished.lock().expect("never poisoned").is_none()
    }

    pub(crate) fn remote(&self) -> Option<&Remote> {
        self.remote.as_ref()
    }

    /// Batch `batch`'s rows, as a node of the cluster ran them (runs with
    /// no row left out), and the vehicle-steps they took.
    pub(crate) fn report(&self, batch: usize, rows: Vec<RunRow>, steps: u64, node: &str) -> Report {
        let Some(remote) = &self.remote else { return Report::Gone };
        if self.cancel.load(Ordering::Acquire) {
            return Report::Gone;
        }
        let runs = self.plan.runs();
        let (from, to) = (batch * remote.batch, ((batch + 1) * remote.batch).min(runs));
        let mut reported = remote.reported.lock().expect("never poisoned");
        match reported.get(batch) {
            None => return Report::Gone,
            Some(true) => return Report::Again,
            Some(false) => {}
        }
        {
            let mut mine = self.rows.lock().expect("never poisoned");
            for row in rows {
                let k = row.run as usize;
                if (from..to).contains(&k) {
                    mine[k] = Some(row);
                }
            }
        }
        reported[batch] = true;
        remote.nodes.lock().expect("never poisoned").insert(node.to_string());
        self.vehicle_steps.fetch_add(steps, Ordering::Relaxed);
        let done = self.done.fetch_add(to - from, Ordering::AcqRel) + (to - from);
        if done >= runs {
            *self.finished.lock().expect("never poisoned") = Some(Instant::now());
            tracing::info!(experiment = self.id, runs, "experiment finished on the cluster");
        }
        Report::Taken
    }

    /// Stops it: threads here stop at their next check; an experiment the
    /// cluster runs ends now.
    fn cancel(&self) {
        self.cancel.store(true, Ordering::Release);
        if self.remote.is_some() {
            self.finished.lock().expect("never poisoned").get_or_insert_with(Instant::now);
        }
    }

    /// One thread's share: runs taken from the counter until none is left
    /// or the experiment is cancelled.
    fn work(&self, registry: &Registry) {
        crate::os::nice_this_thread(NICE);
        let mut cpu = crate::os::thread_cpu_time();
        // Counted run by run, so that admission's once-a-second reading of
        // the paced sessions' CPU leaves this out as it goes.
        let mut count_cpu = || {
            let now = crate::os::thread_cpu_time();
            crate::session::background::count_cpu(now.saturating_sub(cpu));
            cpu = now;
        };
        loop {
            let k = self.next.fetch_add(1, Ordering::AcqRel);
            if k >= self.plan.runs() || self.cancel.load(Ordering::Acquire) {
                break;
            }
            let outcome = run_one(self.id, &self.plan, k, registry, &self.cancel, &self.vehicle_steps);
            count_cpu();
            match outcome {
                Outcome::Cancelled => break,
                Outcome::Failed => continue,
                Outcome::Row(row) => {
                    self.rows.lock().expect("never poisoned")[k] = Some(row);
                    self.done.fetch_add(1, Ordering::AcqRel);
                }
            }
        }
        count_cpu();
        if self.threads_left.fetch_sub(1, Ordering::AcqRel) == 1 {
            *self.finished.lock().expect("never poisoned") = Some(Instant::now());
            tracing::info!(experiment = self.id, runs = self.done.load(Ordering::Acquire), "experiment finished");
        }
    }
}

/// What became of one run.
pub(crate) enum Outcome {
    Row(RunRow),
    /// Its world did not build: a run with no row.
    Failed,
    Cancelled,
}

/// Run `k` of `plan` (experiment `id`), its vehicle-steps counted into
/// `counted` as it goes.
pub(crate) fn run_one(
    id: u64,
    plan: &Plan,
    k: usize,
    registry: &Registry,
    cancel: &AtomicBool,
    counted: &AtomicU64,
) -> Outcome {
    // Each value was checked when the experiment was made; a combination
    // the model refuses is a run with no row.
    let world = match plan.spec(k, registry).and_then(|spec| registry.build(spec)) {
        Ok(p) => p.into_world(),
        Err(e) => {
            tracing::error!(experiment = id, run = k, error = %e, "an experiment's run did not build");
            return Outcome::Failed;
        }
    };
    let rules = run::Rules { steps: plan.steps(k), settle: plan.settle, stop_when_settled: plan.stop_when_settled };
    let (ended, row) = run::run(world, rules, cancel, counted);
    if ended == run::Ended::Cancelled {
        return Outcome::Cancelled;
    }
    let (p, s) = plan.split(k);
    Outcome::Row(RunRow { run: k as u64, values: plan.values_at(p), seed: plan.seeds[s], ..row })
}

/// Whether the limits leave room for one more experiment in `list`, and
/// the finished one to forget for it, if one must be.
fn room(list: &BTreeMap<u64, Arc<Experiment>>, registry: &Registry) -> Result<Option<u64>, ExperimentError> {
    let limits = registry.limits();
    let running = list.values().filter(|e| e.is_running()).count();
    if running >= limits.max_experiments_running {
        return Err(ExperimentError::TooManyRunning(running));
    }
    if list.len() < limits.max_experiments_kept {
        return Ok(None);
    }
    match list.iter().find(|(_, e)| !e.is_running()) {
        Some((&id, _)) => Ok(Some(id)),
        None => Err(ExperimentError::TooManyKept(list.len())),
    }
}

/// The experiments the server holds.
#[derive(Clone, Default)]
pub struct Experiments {
    inner: Arc<Mutex<BTreeMap<u64, Arc<Experiment>>>>,
    next_id: Arc<AtomicU64>,
    /// On a cluster, once it is ready: where the runs go.
    queue: Arc<std::sync::OnceLock<Queue>>,
}

impl Experiments {
    fn list_guard(&self) -> std::sync::MutexGuard<'_, BTreeMap<u64, Arc<Experiment>>> {
        self.inner.lock().expect("the experiment list is never poisoned")
    }

    /// On a cluster, the queue its experiments' runs go through.
    pub fn queue(&self) -> Option<&Queue> {
        self.queue.get()
    }

    pub fn set_queue(&self, queue: Queue) {
        let _ = self.queue.set(queue);
    }

    /// Checks `req` and starts it on `threads` threads (one per core when
    /// `None`).
    pub fn start(
        &self,
        req: ExperimentRequest,
        registry: &Registry,
        threads: Option<usize>,
    ) -> Result<Arc<Experiment>, ExperimentError> {
        let plan = Plan::new(req, registry)?;
        let threads = threads
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
            .clamp(1, plan.runs().max(1));
        let id = self.next_id.fetch_add(1, Ordering::Relaxed) + 1;
        let exp = self.admit(plan, id, threads, None, registry)?;
        for t in 0..threads {
            let (e, r) = (exp.clone(), registry.clone());
            let spawned =
                std::thread::Builder::new().name(format!("experiment-{}-{t}", exp.id)).spawn(move || e.work(&r));
            if let Err(err) = spawned {
                tracing::warn!(error = %err, "could not start an experiment thread");
                // Its share is taken by the others; the last one out ends it.
                if exp.threads_left.fetch_sub(1, Ordering::AcqRel) == 1 {
                    exp.cancel.store(true, Ordering::Release);
                    *exp.finished.lock().expect("never poisoned") = Some(Instant::now());
                }
            }
        }
        tracing::info!(experiment = exp.id, runs = exp.plan.runs(), threads, "experiment started");
        Ok(exp)
    }

    /// Within the limits, the experiment kept (the oldest finished one
    /// forgotten to make room). With `remote`, the cluster runs it under
    /// its cluster-wide `id`, and its batches are reported to it.
    pub(crate) fn admit(
        &self,
        plan: Plan,
        id: u64,
        threads: usize,
        remote: Option<Remote>,
        registry: &Registry,
    ) -> Result<Arc<Experiment>, ExperimentError> {
        let mut list = self.list_guard();
        if let Some(oldest_done) = room(&list, registry)? {
            list.remove(&oldest_done);
        }
        let created_at_ms = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64);
        let runs = plan.runs();
        let exp = Arc::new(Experiment {
            id,
            plan,
            created_at_ms,
            started: Instant::now(),
            threads,
            next: AtomicUsize::new(0),
            done: AtomicUsize::new(0),
            vehicle_steps: AtomicU64::new(0),
            cancel: AtomicBool::new(false),
            rows: Mutex::new(vec![None; runs]),
            finished: Mutex::new(None),
            threads_left: AtomicUsize::new(threads),
            remote,
        });
        list.insert(id, exp.clone());
        Ok(exp)
    }

    /// Would an experiment be admitted now? (Checked before the cluster
    /// is asked for an id.)
    pub(crate) fn has_room(&self, registry: &Registry) -> Result<(), ExperimentError> {
        room(&self.list_guard(), registry).map(|_| ())
    }

    pub fn get(&self, id: u64) -> Result<Arc<Experiment>, ExperimentError> {
        self.list_guard().get(&id).cloned().ok_or(ExperimentError::NotFound(id))
    }

    pub fn list(&self) -> Vec<Arc<Experiment>> {
        self.list_guard().values().cloned().collect()
    }

    /// Cancels a running experiment, which is kept with its rows so far
    /// (and returned), or removes one that is no longer running.
    pub fn delete(&self, id: u64) -> Result<Option<Arc<Experiment>>, ExperimentError> {
        let mut list = self.list_guard();
        let e = list.get(&id).cloned().ok_or(ExperimentError::NotFound(id))?;
        if e.is_running() {
            e.cancel();
            return Ok(Some(e));
        }
        list.remove(&id);
        Ok(None)
    }

    /// Cancels every running experiment (at shutdown).
    pub fn cancel_all(&self) {
        for e in self.list() {
            e.cancel();
        }
    }
}

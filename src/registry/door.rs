//! The registry's side of the door ([`crate::admission`]): what a
//! newcomer costs, whether it may come in, and the headroom read once a
//! second.

use std::time::{Duration, Instant};

use formation_core::World;

use super::{Prepared, Registry, RegistryError};
use crate::admission::{Admission, Cost, Door, Reading, Refusal, Totals, SAMPLE_EVERY};
use crate::session::{self, Pacing};
use crate::sinks::recorder::RecorderPool;
use crate::telemetry::RecorderStats;

impl Registry {
    /// Lets a fork in through the door at what it will cost once it runs
    /// with `pacing` (it starts paused, to take its changes first).
    pub fn admit_fork(&self, prepared: &Prepared, pacing: &Pacing) -> Result<(), RegistryError> {
        if self.inner.shutdown.is_cancelled() {
            return Err(RegistryError::ShuttingDown);
        }
        let recorded = prepared.full.record == Some(true);
        self.admit(Door::Session, self.cost_of(&prepared.world, pacing, recorded))
    }

    /// What a new session is expected to cost: its paced vehicle-steps a
    /// second (none when unthrottled: bulk work takes what is left), and
    /// the vehicle-states a second its recording writes. A paused session
    /// costs nothing until it is resumed, and resuming is not refused.
    pub(super) fn cost_of(&self, world: &World, pacing: &Pacing, recorded: bool) -> Cost {
        if pacing.paused {
            return Cost::default();
        }
        let n = world.len() as f64;
        let per_wall_second = pacing.real_time_factor;
        let record_hz = match (&self.inner.config.recorder, recorded) {
            (Some(r), true) => r.rate_hz.min(pacing.rate_hz),
            _ => 0.0,
        };
        Cost {
            vehicle_steps: if pacing.unthrottled { 0.0 } else { n * pacing.rate_hz * per_wall_second },
            recorded_vehicle_states: n * record_hz * per_wall_second,
        }
    }

    /// The writers and the share of their room for states taken now.
    fn writers_now(&self) -> (usize, f64) {
        self.inner.recorders.as_ref().map_or((0, 0.0), |p| (p.writers(), p.backlog()))
    }

    /// Lets a newcomer of `cost` in through `door`, or refuses it (and
    /// counts the refusal).
    pub fn admit(&self, door: Door, cost: Cost) -> Result<(), RegistryError> {
        let (writers, backlog) = self.writers_now();
        self.inner.admission.admit(door, cost, writers, backlog).map_err(RegistryError::OverCapacity)
    }

    /// Whether a newcomer would be let in now, and the last reading.
    pub fn capacity(&self) -> (Result<(), Refusal>, Reading) {
        let (writers, backlog) = self.writers_now();
        (self.inner.admission.open(writers, backlog), self.inner.admission.reading())
    }

    /// Who may come in.
    pub fn admission(&self) -> &Admission {
        &self.inner.admission
    }

    /// The admission's reading, thresholds and refusals for `/metrics`.
    pub fn render_admission(&self, out: &mut String) {
        let (writers, backlog) = self.writers_now();
        self.inner.admission.render(out, writers, backlog);
    }

    /// Measures the headroom every [`SAMPLE_EVERY`] until shutdown.
    pub fn spawn_admission_sampler(&self) {
        let me = self.clone();
        let token = self.inner.shutdown.clone();
        self.inner.tracker.spawn(async move {
            let mut every = tokio::time::interval(SAMPLE_EVERY);
            every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
            loop {
                tokio::select! {
                    _ = token.cancelled() => break,
                    _ = every.tick() => me.sample_admission(),
                }
            }
        });
    }

    fn sample_admission(&self) {
        let t = &self.inner.telemetry;
        let pool = self.inner.recorders.as_ref();
        let stat = |f: fn(&RecorderStats) -> u64| pool.map_or(0, |p| f(p.stats()));
        let totals = Totals {
            process_cpu: crate::os::process_cpu_time(),
            bulk_cpu: session::background::cpu_time(),
            paced_vehicle_steps: t.paced_vehicle_steps.get(),
            lateness_buckets: t.tick_lateness.buckets(),
            lateness_bounds: t.tick_lateness.bounds(),
            writer_busy: Duration::from_nanos(stat(|s| s.writer_busy_nanos.get())),
            writers: pool.map_or(0, RecorderPool::writers),
            recorded_vehicle_states: stat(|s| s.vehicle_states.get()),
            states_dropped: stat(|s| s.states_dropped.get()),
        };
        self.inner.admission.observe(Instant::now(), totals);
    }
}

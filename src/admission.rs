//! Admission at the door: the server measures its headroom once a second
//! (the CPU its paced work takes, the tick lateness, how busy the
//! recording writers are and whether they dropped a state) and refuses a
//! new session, recording or viewer whose expected cost would take it
//! past a threshold, so that what already runs is never degraded to admit
//! more. A newcomer's cost is estimated from what the work costs now (CPU
//! per vehicle-step, writer time per recorded vehicle-state) and held as
//! a reservation until the measurements include it, so that a burst of
//! creations cannot overshoot between two samples.
//!
//! The CPU counted is the server's own, less the bulk threads' (unthrottled
//! sessions and advances, which run at a lower priority and take only
//! what is left): other programs on the machine show as lateness and as
//! busy writers, not as CPU.

use std::fmt::Write as _;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use crate::telemetry::Counter;

/// How often the headroom is measured.
pub const SAMPLE_EVERY: Duration = Duration::from_secs(1);
/// What a refused client is told to wait.
pub const RETRY_AFTER: Duration = Duration::from_secs(5);
/// A window with fewer vehicle-steps (or recorded vehicle-states) than
/// this keeps the previous cost estimate: too little work to divide by.
const MIN_WORK: u64 = 1_000;
/// Cost estimates before anything has been measured: about what a paced
/// 12-vehicle session with a viewer costs a release build per
/// vehicle-step (1.0-1.5 µs on two cores), and what a writer spends on a
/// recorded vehicle-state (2 µs, `benches/record.rs`). The step's is also
/// a cap for the first [`COST_WINDOWS`] windows, so that a burst of
/// creations into an idle server, whose second reads dear, does not shut
/// the door on the viewers that follow it.
const FIRST_CPU_PER_VEHICLE_STEP: f64 = 1.0e-6;
const FIRST_WRITER_PER_VEHICLE_STATE: f64 = 3.0e-6;
/// Windows the CPU per vehicle-step is the least of.
const COST_WINDOWS: usize = 3;

/// The thresholds; see `docs/reliability.md`.
#[derive(Debug, Clone, PartialEq)]
pub struct AdmissionConfig {
    /// Refuse nothing. Default off.
    pub disabled: bool,
    /// Share of the cores the server's paced work (ticks, viewers, HTTP,
    /// the writers) may take with a newcomer. Default 0.8.
    pub cpu: f64,
    /// Largest 99th percentile of tick lateness over the last second.
    /// Default 10 ms.
    pub lateness: Duration,
    /// Share of their time the recording writers may be busy with a new
    /// recording. Default 0.6.
    pub recorder_busy: f64,
}

impl Default for AdmissionConfig {
    fn default() -> Self {
        Self { disabled: false, cpu: 0.8, lateness: Duration::from_millis(10), recorder_busy: 0.6 }
    }
}

/// What asks to come in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Door {
    Session,
    Recording,
    Viewer,
}

impl Door {
    const ALL: [Door; 3] = [Door::Session, Door::Recording, Door::Viewer];

    fn as_str(self) -> &'static str {
        match self {
            Door::Session => "session",
            Door::Recording => "recording",
            Door::Viewer => "viewer",
        }
    }
}

/// Why the door is shut.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reason {
    Cpu,
    Lateness,
    Recorder,
}

impl Reason {
    const ALL: [Reason; 3] = [Reason::Cpu, Reason::Lateness, Reason::Recorder];

    pub fn as_str(self) -> &'static str {
        match self {
            Reason::Cpu => "cpu",
            Reason::Lateness => "tick_lateness",
            Reason::Recorder => "recorder",
        }
    }
}

/// A refusal: why, in words, and when to try again.
#[derive(Debug, Clone, PartialEq)]
pub struct Refusal {
    pub reason: Reason,
    pub message: String,
    pub retry_after: Duration,
}

/// What a newcomer adds, per second of wall time.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Cost {
    /// Paced vehicle-steps (a session: vehicles times tick rate; a viewer:
    /// vehicles times frame rate, as if a frame cost a step).
    pub vehicle_steps: f64,
    /// Recorded vehicle-states (vehicles times the recording rate).
    pub recorded_vehicle_states: f64,
}

/// The running totals the server keeps, read at one instant.
#[derive(Debug, Clone, Default)]
pub struct Totals {
    pub process_cpu: Duration,
    /// CPU of the bulk threads, which are not counted.
    pub bulk_cpu: Duration,
    pub paced_vehicle_steps: u64,
    /// The tick lateness histogram's bucket counts.
    pub lateness_buckets: Vec<u64>,
    /// The histogram's upper bounds, seconds (the last bucket has none).
    pub lateness_bounds: &'static [f64],
    /// Time the writers spent writing, over all of them.
    pub writer_busy: Duration,
    pub writers: usize,
    pub recorded_vehicle_states: u64,
    pub states_dropped: u64,
}

/// The headroom over the last window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reading {
    /// Share of the cores taken by paced work.
    pub cpu: f64,
    pub lateness_p99: Duration,
    /// Share of their time the writers were busy.
    pub recorder_busy: f64,
    /// Recorded states dropped in the window.
    pub states_dropped: u64,
    /// Windows in a row, this one included, whose lateness was over the
    /// limit: a burst of connections makes one late second, not two.
    pub late_windows: u32,
    /// CPU per paced vehicle-step: the least of the last [`COST_WINDOWS`]
    /// windows' (the first estimate among them until there are so many),
    /// so that a second spent creating a thousand sessions, with few
    /// steps yet to divide its CPU by, does not price every newcomer after
    /// it as if each step cost that.
    cpu_per_vehicle_step: f64,
    /// The last windows' own CPU per vehicle-step, newest first.
    step_costs: [f64; COST_WINDOWS],
    writer_per_vehicle_state: f64,
}

impl Default for Reading {
    fn default() -> Self {
        Reading {
            cpu: 0.0,
            lateness_p99: Duration::ZERO,
            recorder_busy: 0.0,
            states_dropped: 0,
            late_windows: 0,
            cpu_per_vehicle_step: FIRST_CPU_PER_VEHICLE_STEP,
            step_costs: [FIRST_CPU_PER_VEHICLE_STEP; COST_WINDOWS],
            writer_per_vehicle_state: FIRST_WRITER_PER_VEHICLE_STATE,
        }
    }
}

struct Inner {
    last: Option<(Instant, Totals)>,
    reading: Reading,
    /// Admissions not yet in a whole window: when, what each is expected
    /// to cost (priced at the latest reading), and the share of that the
    /// latest reading does not yet include.
    reserved: Vec<(Instant, Cost, f64)>,
}

/// A server's door keeper.
pub struct Admission {
    config: AdmissionConfig,
    cores: f64,
    inner: Mutex<Inner>,
    /// Refusals by door and reason.
    refused: [[Counter; 3]; 3],
}

impl Admission {
    /// A door keeper for a server that may use `cores` cores.
    pub fn new(config: AdmissionConfig, cores: usize) -> Self {
        Admission {
            config,
            cores: cores.max(1) as f64,
            inner: Mutex::new(Inner { last: None, reading: Reading::default(), reserved: Vec::new() }),
            refused: Default::default(),
        }
    }

    pub fn config(&self) -> &AdmissionConfig {
        &self.config
    }

    fn inner(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner.lock().expect("the admission state is never poisoned: nothing panics while holding it")
    }

    /// Takes a sample of the totals: the window since the last one becomes
    /// the reading.
    pub fn observe(&self, now: Instant, totals: Totals) {
        let mut inner = self.inner();
        if let Some((then, last)) = &inner.last {
            let (then, wall) = (*then, now.duration_since(*then).as_secs_f64());
            if wall > 0.0 {
                inner.reading = self.read(&inner.reading, wall, last, &totals);
                // Admitted before this window began: all of it is in the
                // reading now; admitted in it, the part of the window
                // since.
                inner.reserved.retain(|r| r.0 >= then);
                for r in &mut inner.reserved {
                    r.2 = r.0.duration_since(then).as_secs_f64() / wall;
                }
            }
        }
        inner.last = Some((now, totals));
    }

    fn read(&self, before: &Reading, wall: f64, a: &Totals, b: &Totals) -> Reading {
        let process = b.process_cpu.saturating_sub(a.process_cpu).as_secs_f64();
        let bulk = b.bulk_cpu.saturating_sub(a.bulk_cpu).as_secs_f64();
        let paced = (process - bulk).max(0.0);
        let steps = b.paced_vehicle_steps.saturating_sub(a.paced_vehicle_steps);
        let busy = b.writer_busy.saturating_sub(a.writer_busy).as_secs_f64();
        let states = b.recorded_vehicle_states.saturating_sub(a.recorded_vehicle_states);
        let lateness_p99 = Duration::from_secs_f64(p99(&a.lateness_buckets, &b.lateness_buckets, b.lateness_bounds));
        let mut step_costs = before.step_costs;
        if steps >= MIN_WORK {
            step_costs.rotate_right(1);
            step_costs[0] = paced / steps as f64;
        }
        Reading {
            cpu: paced / (wall * self.cores),
            lateness_p99,
            late_windows: if lateness_p99 > self.config.lateness { before.late_windows + 1 } else { 0 },
            recorder_busy: if b.writers > 0 { busy / (wall * b.writers as f64) } else { 0.0 },
            states_dropped: b.states_dropped.saturating_sub(a.states_dropped),
            cpu_per_vehicle_step: step_costs.iter().copied().fold(f64::INFINITY, f64::min),
            step_costs,
            writer_per_vehicle_state: if states >= MIN_WORK {
                busy / states as f64
            } else {
                before.writer_per_vehicle_state
            },
        }
    }

    /// The last window's reading.
    pub fn reading(&self) -> Reading {
        self.inner().reading
    }

    /// Lets `cost` in through `door`, or says why not. `backlog` is the
    /// share of the writers' state queue that is full now. Admitted, the
    /// cost is reserved until the measurements include it.
    pub fn admit(&self, door: Door, cost: Cost, writers: usize, backlog: f64) -> Result<(), Refusal> {
        if self.config.disabled {
            return Ok(());
        }
        let mut inner = self.inner();
        let r = inner.reading;
        let (cpu, busy) = self.shares(&r, cost, writers);
        let (held_cpu, held_busy) = self.held(&inner, writers);
        // While anything is recorded, every newcomer waits for the writers:
        // a viewer's CPU is taken from them too (they run at a lower
        // priority).
        let records = busy > 0.0 || (writers > 0 && r.recorder_busy > 0.0);
        let verdict = self.verdict(&r, r.cpu + held_cpu + cpu, r.recorder_busy + held_busy + busy, backlog, records);
        match verdict {
            Ok(()) => {
                inner.reserved.push((Instant::now(), cost, 1.0));
                Ok(())
            }
            Err(refusal) => {
                drop(inner);
                let door = if refusal.reason == Reason::Recorder { Door::Recording } else { door };
                self.refused[door as usize][refusal.reason as usize].inc();
                Err(refusal)
            }
        }
    }

    /// The shares of the cores and of the writers' time `cost` takes, at
    /// the costs `r` measured.
    fn shares(&self, r: &Reading, cost: Cost, writers: usize) -> (f64, f64) {
        let cpu = cost.vehicle_steps * r.cpu_per_vehicle_step / self.cores;
        let busy =
            if writers > 0 { cost.recorded_vehicle_states * r.writer_per_vehicle_state / writers as f64 } else { 0.0 };
        (cpu, busy)
    }

    /// What the reservations hold, priced at the latest reading.
    fn held(&self, inner: &Inner, writers: usize) -> (f64, f64) {
        inner.reserved.iter().fold((0.0, 0.0), |(c, b), x| {
            let (cpu, busy) = self.shares(&inner.reading, x.1, writers);
            (c + cpu * x.2, b + busy * x.2)
        })
    }

    fn verdict(&self, r: &Reading, cpu: f64, busy: f64, backlog: f64, records: bool) -> Result<(), Refusal> {
        let c = &self.config;
        let refuse = |reason, message: String| {
            Err(Refusal { reason, message: format!("{message}; try again later"), retry_after: RETRY_AFTER })
        };
        if r.late_windows >= 2 {
            return refuse(
                Reason::Lateness,
                format!(
                    "the server's ticks are late (p99 {:.1} ms over each of the last two seconds, the limit is {:.1} ms)",
                    r.lateness_p99.as_secs_f64() * 1e3,
                    c.lateness.as_secs_f64() * 1e3
                ),
            );
        }
        if cpu > c.cpu {
            return refuse(
                Reason::Cpu,
                format!(
                    "the server's work would take {:.0} % of its cores with this, above the {:.0} % it admits to",
                    cpu * 1e2,
                    c.cpu * 1e2
                ),
            );
        }
        if records && (r.states_dropped > 0 || backlog > 0.25 || busy > c.recorder_busy) {
            return refuse(
                Reason::Recorder,
                format!(
                    "the recording writers would be busy {:.0} % of the time (the limit is {:.0} %; {} states dropped in the last second); a session with \"record\": false may fit once they keep up",
                    busy * 1e2,
                    c.recorder_busy * 1e2,
                    r.states_dropped
                ),
            );
        }
        Ok(())
    }

    /// Whether a newcomer of no cost would be let in now, and if not why.
    pub fn open(&self, writers: usize, backlog: f64) -> Result<(), Refusal> {
        if self.config.disabled {
            return Ok(());
        }
        let inner = self.inner();
        let r = inner.reading;
        let (held_cpu, held_busy) = self.held(&inner, writers);
        self.verdict(&r, r.cpu + held_cpu, r.recorder_busy + held_busy, backlog, writers > 0)
    }

    /// Refusals through `door`, of every reason.
    pub fn refused(&self, door: Door) -> u64 {
        self.refused[door as usize].iter().map(Counter::get).sum()
    }

    /// The reading, the thresholds and the refusals, as Prometheus text.
    pub fn render(&self, out: &mut String, writers: usize, backlog: f64) {
        let r = self.reading();
        let open = self.open(writers, backlog).is_ok();
        let gauges = [
            (
                "formation_admission_open",
                "1 while new sessions, recordings and viewers are admitted",
                open as u8 as f64,
            ),
            ("formation_admission_cpu_ratio", "share of the cores paced work took over the last second", r.cpu),
            ("formation_admission_cpu_limit_ratio", "share of the cores admission stops at", self.config.cpu),
            (
                "formation_admission_tick_lateness_p99_seconds",
                "99th percentile of tick lateness over the last second",
                r.lateness_p99.as_secs_f64(),
            ),
            (
                "formation_admission_recorder_busy_ratio",
                "share of the last second the writers were busy",
                r.recorder_busy,
            ),
        ];
        for (name, help, value) in gauges {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} gauge\n{name} {value}");
        }
        let name = "formation_admission_refused_total";
        let _ = writeln!(
            out,
            "# HELP {name} sessions, recordings and viewers refused with over_capacity\n# TYPE {name} counter"
        );
        for door in Door::ALL {
            for reason in Reason::ALL {
                let n = self.refused[door as usize][reason as usize].get();
                let _ = writeln!(out, "{name}{{door=\"{}\",reason=\"{}\"}} {n}", door.as_str(), reason.as_str());
            }
        }
    }
}

/// The 99th percentile of what a histogram counted between two readings
/// of its buckets: the upper bound of the bucket it falls in (the largest
/// bound for the overflow bucket); zero when nothing was counted.
fn p99(before: &[u64], after: &[u64], bounds: &[f64]) -> f64 {
    let counts: Vec<u64> =
        after.iter().enumerate().map(|(i, &n)| n.saturating_sub(before.get(i).copied().unwrap_or(0))).collect();
    let total: u64 = counts.iter().sum();
    if total == 0 {
        return 0.0;
    }
    let rank = (total as f64 * 0.99).ceil() as u64;
    let mut seen = 0;
    for (i, n) in counts.iter().enumerate() {
        seen += n;
        if seen >= rank {
            return bounds.get(i).or(bounds.last()).copied().unwrap_or(0.0);
        }
    }
    bounds.last().copied().unwrap_or(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    const BOUNDS: &[f64] = &[0.001, 0.01, 0.1];

    fn totals(cpu_ms: u64, steps: u64, late: [u64; 4], busy_ms: u64, states: u64, dropped: u64) -> Totals {
        Totals {
            process_cpu: Duration::from_millis(cpu_ms),
            bulk_cpu: Duration::ZERO,
            paced_vehicle_steps: steps,
            lateness_buckets: late.to_vec(),
            lateness_bounds: BOUNDS,
            writer_busy: Duration::from_millis(busy_ms),
            writers: 2,
            recorded_vehicle_states: states,
            states_dropped: dropped,
        }
    }

    /// An admission that has seen three seconds, each with `cpu_ms` of CPU
    /// over 2 cores for 100,000 vehicle-steps, `late` ticks by lateness
    /// bucket, and `dropped` recorded states dropped.
    fn after_one_second(config: AdmissionConfig, cpu_ms: u64, late: [u64; 4], dropped: u64) -> Admission {
        let a = Admission::new(config, 2);
        let t = Instant::now();
        for k in 0..4u64 {
            let late = late.map(|n| n * k);
            a.observe(
                t + Duration::from_secs(k),
                totals(cpu_ms * k, 100_000 * k, late, 200 * k, 50_000 * k, dropped * k),
            );
        }
        a
    }

    const SESSION: Cost = Cost { vehicle_steps: 600.0, recorded_vehicle_states: 0.0 };
    const RECORDED: Cost = Cost { vehicle_steps: 600.0, recorded_vehicle_states: 120.0 };

    #[test]
    fn a_second_of_creations_does_not_price_every_step_as_dear() {
        let a = Admission::new(AdmissionConfig::default(), 2);
        let t = Instant::now();
        // A second of 1,000 creations and few steps: 1.2 s of CPU over
        // 10,000 steps looks like 120 µs a step.
        a.observe(t, totals(0, 0, [0; 4], 0, 0, 0));
        a.observe(t + Duration::from_secs(1), totals(1200, 10_000, [100, 0, 0, 0], 0, 0, 0));
        assert_eq!(a.reading().cpu_per_vehicle_step, FIRST_CPU_PER_VEHICLE_STEP, "the first estimate stands");
        // Then the steps at their cost, 0.5 µs: the least of three.
        a.observe(t + Duration::from_secs(2), totals(1500, 610_000, [200, 0, 0, 0], 0, 0, 0));
        assert!((a.reading().cpu_per_vehicle_step - 0.5e-6).abs() < 1e-12);
        a.observe(t + Duration::from_secs(3), totals(1900, 1_210_000, [300, 0, 0, 0], 0, 0, 0));
        a.observe(t + Duration::from_secs(4), totals(2300, 1_810_000, [400, 0, 0, 0], 0, 0, 0));
        a.observe(t + Duration::from_secs(5), totals(3500, 2_410_000, [500, 0, 0, 0], 0, 0, 0));
        // A dear second (2 µs a step) among two cheaper ones (0.67 µs).
        assert!((a.reading().cpu_per_vehicle_step - 0.4 / 600_000.0).abs() < 1e-12, "the least of the last three");
    }

    #[test]
    fn busy_writers_shut_the_door_on_viewers_too() {
        // Writers busy 65 % of the time: a viewer would take their CPU.
        let a = Admission::new(AdmissionConfig::default(), 2);
        let t = Instant::now();
        for k in 0..4u64 {
            a.observe(t + Duration::from_secs(k), totals(100 * k, 100_000 * k, [100 * k, 0, 0, 0], 1300 * k, 0, 0));
        }
        let no = a.admit(Door::Viewer, SESSION, 2, 0.0).unwrap_err();
        assert_eq!(no.reason, Reason::Recorder);
        assert_eq!(a.refused(Door::Recording), 1, "counted where the trouble is");
        assert_eq!(a.admit(Door::Viewer, SESSION, 0, 0.0), Ok(()), "no writers, no such trouble");
    }

    #[test]
    fn one_late_second_does_not_shut_the_door_two_do() {
        let a = Admission::new(AdmissionConfig::default(), 2);
        let t = Instant::now();
        let late = |k: u64, n: [u64; 4]| totals(100 * k, 100_000 * k, n, 0, 0, 0);
        a.observe(t, late(0, [0; 4]));
        a.observe(t + Duration::from_secs(1), late(1, [0, 0, 100, 0]));
        assert_eq!(a.reading().late_windows, 1);
        assert_eq!(a.admit(Door::Session, SESSION, 2, 0.0), Ok(()), "a burst of connections makes one late second");
        a.observe(t + Duration::from_secs(2), late(2, [0, 0, 200, 0]));
        assert_eq!(a.admit(Door::Session, SESSION, 2, 0.0).unwrap_err().reason, Reason::Lateness);
        a.observe(t + Duration::from_secs(3), late(3, [100, 0, 200, 0]));
        assert_eq!(a.reading().late_windows, 0);
        assert_eq!(a.admit(Door::Session, SESSION, 2, 0.0), Ok(()), "on time again, open again");
    }

    #[test]
    fn a_window_is_read_from_two_samples() {
        let a = after_one_second(AdmissionConfig::default(), 1000, [90, 10, 0, 0], 0);
        let r = a.reading();
        assert!((r.cpu - 0.5).abs() < 1e-9, "{r:?}");
        assert_eq!(r.lateness_p99, Duration::from_secs_f64(0.01));
        assert!((r.recorder_busy - 0.1).abs() < 1e-9);
        assert!((r.cpu_per_vehicle_step - 1e-5).abs() < 1e-12);
        assert!((r.writer_per_vehicle_state - 4e-6).abs() < 1e-12);
    }

    #[test]
    fn the_percentile_is_the_bucket_it_falls_in() {
        assert_eq!(p99(&[0; 4], &[0; 4], BOUNDS), 0.0);
        assert_eq!(p99(&[0; 4], &[100, 0, 0, 0], BOUNDS), 0.001);
        assert_eq!(p99(&[50, 0, 0, 0], &[147, 0, 0, 3], BOUNDS), 0.1, "the overflow reads as the largest bound");
        assert_eq!(p99(&[0; 4], &[98, 2, 0, 0], BOUNDS), 0.01);
    }

    #[test]
    fn headroom_admits_and_a_full_server_refuses_with_the_reason() {
        let a = after_one_second(AdmissionConfig::default(), 600, [100, 0, 0, 0], 0);
        assert_eq!(a.admit(Door::Session, SESSION, 2, 0.0), Ok(()));
        let busy = after_one_second(AdmissionConfig::default(), 1700, [100, 0, 0, 0], 0);
        let no = busy.admit(Door::Session, SESSION, 2, 0.0).unwrap_err();
        assert_eq!(no.reason, Reason::Cpu);
        assert!(no.message.contains("86 %") && no.message.contains("80 %"), "{}", no.message);
        assert_eq!(no.retry_after, RETRY_AFTER);
        assert_eq!(busy.refused(Door::Session), 1);
        let late = after_one_second(AdmissionConfig::default(), 100, [0, 0, 100, 0], 0);
        assert_eq!(late.admit(Door::Viewer, SESSION, 2, 0.0).unwrap_err().reason, Reason::Lateness);
        assert_eq!(late.refused(Door::Viewer), 1);
    }

    #[test]
    fn a_recorder_that_drops_or_queues_shuts_the_door() {
        let dropping = after_one_second(AdmissionConfig::default(), 100, [100, 0, 0, 0], 3);
        let no = dropping.admit(Door::Session, RECORDED, 2, 0.0).unwrap_err();
        assert_eq!(no.reason, Reason::Recorder);
        assert!(no.message.contains("3 states dropped"), "{}", no.message);
        assert_eq!(dropping.refused(Door::Recording), 1, "counted at the recording's door");
        let unrecorded = dropping.admit(Door::Session, SESSION, 2, 0.0).unwrap_err();
        assert_eq!(unrecorded.reason, Reason::Recorder, "its CPU would be the writers' too");
        let queued = after_one_second(AdmissionConfig::default(), 100, [100, 0, 0, 0], 0);
        assert_eq!(queued.admit(Door::Session, RECORDED, 2, 0.5).unwrap_err().reason, Reason::Recorder);
        assert_eq!(queued.admit(Door::Session, RECORDED, 0, 0.0), Ok(()), "a server without writers records nothing");
    }

    #[test]
    fn admissions_are_reserved_until_measured_so_a_burst_cannot_overshoot() {
        // 50 % taken; each session 600 vehicle-steps/s at 10 µs each is
        // 0.3 % of two cores: 30 % of headroom is 100 sessions.
        let a = after_one_second(AdmissionConfig::default(), 1000, [100, 0, 0, 0], 0);
        let admitted = (0..1000).take_while(|_| a.admit(Door::Session, SESSION, 2, 0.0).is_ok()).count();
        // The hundredth lands on 80 % itself, give or take a rounding.
        assert!((99..=100).contains(&admitted), "{admitted} admitted");
        assert!(a.open(2, 0.0).is_ok(), "a newcomer of no cost still fits");
        // Measured again with the newcomers in, the reservations go.
        let t = Instant::now() + Duration::from_secs(4);
        a.observe(t, totals(4000, 400_000, [400, 0, 0, 0], 800, 200_000, 0));
        a.observe(t + Duration::from_secs(1), totals(5000, 500_000, [500, 0, 0, 0], 1000, 250_000, 0));
        assert_eq!(a.admit(Door::Session, SESSION, 2, 0.0), Ok(()));
    }

    #[test]
    fn switched_off_it_admits_everything() {
        let config = AdmissionConfig { disabled: true, ..Default::default() };
        let a = after_one_second(config, 2000, [0, 0, 0, 100], 10);
        assert_eq!(a.admit(Door::Session, RECORDED, 2, 1.0), Ok(()));
        assert!(a.open(2, 1.0).is_ok());
    }
}

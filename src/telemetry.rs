//! Counters and histograms of one server, rendered in the Prometheus text
//! format at `/metrics`: a neutral room that the sessions, the sinks and
//! the HTTP edge all count into. Everything is a relaxed atomic: the hot
//! path (a tick) pays a few uncontended adds. (The Prometheus client crates
//! were weighed and not taken: `prometheus-client`'s histogram takes a
//! mutex on every observation, and a tick observes two.)

use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering};

/// A monotonically increasing count.
#[derive(Debug, Default)]
pub struct Counter(AtomicU64);

impl Counter {
    pub fn inc(&self) {
        self.add(1);
    }
    pub fn add(&self, n: u64) {
        self.0.fetch_add(n, Ordering::Relaxed);
    }
    pub fn get(&self) -> u64 {
        self.0.load(Ordering::Relaxed)
    }
}

/// A value that goes up and down.
#[derive(Debug, Default)]
pub struct Gauge(AtomicU64);

impl Gauge {
    pub fn inc(&self) {
        self.0.fetch_add(1, Ordering::Relaxed);
    }
    pub fn dec(&self) {
        self.0.fetch_sub(1, Ordering::Relaxed);
    }
    pub fn set(&self, v: u64) {
        self.0.store(v, Ordering::Relaxed);
    }
    pub fn get(&self) -> u64 {
        self.0.load(Ordering::Relaxed)
    }
}

/// A histogram with fixed upper bounds, in seconds.
#[derive(Debug)]
pub struct Histogram {
    bounds: &'static [f64],
    /// One count per bound, plus the overflow (`+Inf`) bucket; not cumulative.
    counts: Vec<AtomicU64>,
    sum_nanos: AtomicU64,
    /// Largest value seen, as f64 bits; non-negative floats order as their bits.
    max_bits: AtomicU64,
}

impl Histogram {
    pub fn new(bounds: &'static [f64]) -> Self {
        Self {
            bounds,
            counts: (0..=bounds.len()).map(|_| AtomicU64::new(0)).collect(),
            sum_nanos: AtomicU64::new(0),
            max_bits: AtomicU64::new(0),
        }
    }

    pub fn observe(&self, seconds: f64) {
        let s = if seconds.is_finite() { seconds.max(0.0) } else { 0.0 };
        let i = self.bounds.partition_point(|&b| b < s);
        self.counts[i].fetch_add(1, Ordering::Relaxed);
        self.sum_nanos.fetch_add((s * 1e9) as u64, Ordering::Relaxed);
        self.max_bits.fetch_max(s.to_bits(), Ordering::Relaxed);
    }

    pub fn count(&self) -> u64 {
        self.counts.iter().map(|c| c.load(Ordering::Relaxed)).sum()
    }

    pub fn max(&self) -> f64 {
        f64::from_bits(self.max_bits.load(Ordering::Relaxed))
    }

    /// Each bucket's count now (not cumulative; the last is the overflow).
    pub fn buckets(&self) -> Vec<u64> {
        self.counts.iter().map(|c| c.load(Ordering::Relaxed)).collect()
    }

    /// The buckets' upper bounds, seconds.
    pub fn bounds(&self) -> &'static [f64] {
        self.bounds
    }

    fn render(&self, out: &mut String, name: &str, help: &str) {
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} histogram");
        let mut cumulative = 0;
        for (i, c) in self.counts.iter().enumerate() {
            cumulative += c.load(Ordering::Relaxed);
            match self.bounds.get(i) {
                Some(b) => {
                    let _ = writeln!(out, "{name}_bucket{{le=\"{b}\"}} {cumulative}");
                }
                None => {
                    let _ = writeln!(out, "{name}_bucket{{le=\"+Inf\"}} {cumulative}");
                }
            }
        }
        let sum = self.sum_nanos.load(Ordering::Relaxed) as f64 / 1e9;
        let _ = writeln!(out, "{name}_sum {sum}\n{name}_count {cumulative}");
    }
}

const LATENESS_BOUNDS: &[f64] = &[
    0.0001, 0.00025, 0.0005, 0.001, 0.0015, 0.002, 0.003, 0.004, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03, 0.05, 0.1,
    0.25, 0.5, 1.0,
];
const STEP_BOUNDS: &[f64] =
    &[1e-6, 2.5e-6, 5e-6, 1e-5, 2.5e-5, 5e-5, 1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 0.1, 1.0];

/// Everything `/metrics` reports, for one server.
#[derive(Debug)]
pub struct Telemetry {
    pub sessions_created: Counter,
    pub sessions_ended: Counter,
    pub sessions_failed: Counter,
    pub ticks: Counter,
    /// Vehicles stepped by paced ticks (what admission divides CPU by).
    pub paced_vehicle_steps: Counter,
    pub late_ticks: Counter,
    pub skipped_ticks: Counter,
    pub tick_lateness: Histogram,
    pub step_time: Histogram,
    pub ws_clients: Gauge,
    pub ws_connections: Counter,
    pub ws_closed_stalled: Counter,
    pub ws_closed_unresponsive: Counter,
    pub frames_sent: Counter,
    pub frames_dropped: Counter,
    /// States encoded as our WebSocket's JSON and binary frames: once per
    /// state and encoding, however many viewers send it.
    /// States the hubs published for viewers and readers.
    pub hub_states: Counter,
    pub frames_encoded_json: Counter,
    pub frames_encoded_binary: Counter,
    pub foxglove_encoded: Counter,
    pub foxglove_sent: Counter,
    pub events_dropped: Counter,
    pub commands_http: Counter,
    pub commands_ws: Counter,
    pub command_errors: Counter,
    pub http_requests: Counter,
    pub http_errors: Counter,
    pub rate_limited: Counter,
    pub connections_accepted: Counter,
    pub connections_refused: Counter,
    pub connections_evicted: Counter,
    pub accept_errors: Counter,
    /// Beyond the paper: failures begun (stop, drift, silent), and the
    /// messages the modelled links carried.
    pub failures: [Counter; 3],
    pub link_messages_sent: Counter,
    pub link_messages_delivered: Counter,
}

impl Default for Telemetry {
    fn default() -> Self {
        Self {
            sessions_created: Counter::default(),
            sessions_ended: Counter::default(),
            sessions_failed: Counter::default(),
            ticks: Counter::default(),
            paced_vehicle_steps: Counter::default(),
            late_ticks: Counter::default(),
            skipped_ticks: Counter::default(),
            tick_lateness: Histogram::new(LATENESS_BOUNDS),
            step_time: Histogram::new(STEP_BOUNDS),
            ws_clients: Gauge::default(),
            ws_connections: Counter::default(),
            ws_closed_stalled: Counter::default(),
            ws_closed_unresponsive: Counter::default(),
            frames_sent: Counter::default(),
            frames_dropped: Counter::default(),
            hub_states: Counter::default(),
            frames_encoded_json: Counter::default(),
            frames_encoded_binary: Counter::default(),
            foxglove_encoded: Counter::default(),
            foxglove_sent: Counter::default(),
            events_dropped: Counter::default(),
            commands_http: Counter::default(),
            commands_ws: Counter::default(),
            command_errors: Counter::default(),
            http_requests: Counter::default(),
            http_errors: Counter::default(),
            rate_limited: Counter::default(),
            connections_accepted: Counter::default(),
            connections_refused: Counter::default(),
            connections_evicted: Counter::default(),
            accept_errors: Counter::default(),
            failures: Default::default(),
            link_messages_sent: Counter::default(),
            link_messages_delivered: Counter::default(),
        }
    }
}

/// Counts over every recording of a pool, for `/metrics`.
#[derive(Debug, Default)]
pub struct RecorderStats {
    pub started: Counter,
    /// Recordings stopped by an error (the sessions ran on).
    pub failed: Counter,
    pub states: Counter,
    /// States not recorded because a writer was behind.
    pub states_dropped: Counter,
    /// Time the writers spent on their work, over all of them.
    pub writer_busy_nanos: Counter,
    /// Vehicles in the states written.
    pub vehicle_states: Counter,
    /// Finished recordings deleted to keep the folder within its budget.
    pub pruned: Counter,
    pub pruned_bytes: Counter,
    /// The folder's size at the last look.
    pub folder_bytes: Gauge,
}

/// How many sessions are in each state, counted when `/metrics` is read.
#[derive(Debug, Default, Clone, Copy)]
pub struct SessionCounts {
    pub running: usize,
    pub paused: usize,
    pub failed: usize,
    pub ended: usize,
}

impl Telemetry {
    /// The Prometheus text exposition (format 0.0.4).
    /// The models beyond the paper: failures by kind, the links' messages.
    fn render_imperfect(&self, out: &mut String) {
        let _ = writeln!(
            out,
            "# HELP formation_vehicle_failures_total Vehicle failures begun, by command or schedule, by kind.\n\
             # TYPE formation_vehicle_failures_total counter"
        );
        for (f, c) in formation_core::Failure::ALL.iter().zip(&self.failures) {
            let _ = writeln!(out, "formation_vehicle_failures_total{{kind=\"{}\"}} {}", f.name(), c.get());
        }
        render_counters(
            out,
            &[
                (
                    "formation_link_messages_sent_total",
                    "Messages broadcast on modelled links (params.comm) that were not down.",
                    &self.link_messages_sent,
                ),
                (
                    "formation_link_messages_delivered_total",
                    "Messages over modelled links that were not lost (they arrive after their delay); with the sent, the delivery ratio.",
                    &self.link_messages_delivered,
                ),
            ],
        );
    }

    pub fn render(&self, sessions: SessionCounts, recordings: Option<&RecorderStats>) -> String {
        let mut out = String::with_capacity(8 << 10);
        let _ =
            writeln!(out, "# HELP formation_sessions Sessions that exist, by status.\n# TYPE formation_sessions gauge");
        for (status, n) in [
            ("running", sessions.running),
            ("paused", sessions.paused),
            ("failed", sessions.failed),
            ("ended", sessions.ended),
        ] {
            let _ = writeln!(out, "formation_sessions{{status=\"{status}\"}} {n}");
        }
        let counters: [(&str, &str, &Counter); 27] = [
            ("formation_sessions_created_total", "Sessions created.", &self.sessions_created),
            ("formation_sessions_ended_total", "Sessions that ended (deleted, finished or at shutdown).", &self.sessions_ended),
            ("formation_sessions_failed_total", "Sessions whose task failed.", &self.sessions_failed),
            ("formation_ticks_total", "Simulation steps taken, all sessions.", &self.ticks),
            ("formation_late_ticks_total", "Ticks that started later than the late-tick threshold after their deadline.", &self.late_ticks),
            ("formation_skipped_ticks_total", "Deadlines given up after a session fell more than a second behind.", &self.skipped_ticks),
            ("formation_ws_connections_total", "WebSocket connections accepted.", &self.ws_connections),
            ("formation_ws_closed_stalled_total", "WebSocket clients closed for not reading.", &self.ws_closed_stalled),
            ("formation_ws_closed_unresponsive_total", "WebSocket clients closed for not answering pings.", &self.ws_closed_unresponsive),
            ("formation_frames_sent_total", "State frames sent to WebSocket clients.", &self.frames_sent),
            ("formation_frames_dropped_total", "State frames a client was due but never got, because it was behind.", &self.frames_dropped),
            ("formation_hub_states_total", "States captured for the hubs: for viewers due one, after a command, and when a reader asks (none while nobody watches).", &self.hub_states),
            ("formation_frames_encoded_json_total", "States encoded as JSON state frames (once per state, with or without forces, for every viewer that sends it).", &self.frames_encoded_json),
            ("formation_frames_encoded_binary_total", "States encoded as binary state frames (once per state, with or without forces, for every viewer that sends it).", &self.frames_encoded_binary),
            ("formation_foxglove_messages_encoded_total", "Channel messages encoded for live Foxglove connections (once per state and kind of message, shared by every connection that sends it).", &self.foxglove_encoded),
            ("formation_foxglove_messages_sent_total", "Channel messages sent to live Foxglove connections.", &self.foxglove_sent),
            ("formation_events_dropped_total", "Events a lagging client missed (it was sent a fresh description instead).", &self.events_dropped),
            ("formation_commands_http_total", "Commands received over HTTP.", &self.commands_http),
            ("formation_commands_ws_total", "Commands received over WebSocket.", &self.commands_ws),
            ("formation_command_errors_total", "Commands rejected, both transports.", &self.command_errors),
            ("formation_http_requests_total", "HTTP requests served.", &self.http_requests),
            ("formation_http_errors_total", "HTTP responses with a 4xx or 5xx status.", &self.http_errors),
            ("formation_rate_limited_total", "Commands refused by the per-client rate limit.", &self.rate_limited),
            ("formation_connections_accepted_total", "TCP connections accepted.", &self.connections_accepted),
            ("formation_connections_refused_total", "TCP connections closed at once: over the per-address cap, or over the total with every connection in use.", &self.connections_refused),
            ("formation_connections_evicted_total", "Connections that had sent no request, closed to make room for a new one when every place was taken.", &self.connections_evicted),
            ("formation_accept_errors_total", "Failed accepts (out of descriptors, mostly), each followed by a back-off.", &self.accept_errors),
        ];
        render_counters(&mut out, &counters);
        self.render_imperfect(&mut out);
        gauge(&mut out, "formation_ws_clients", "WebSocket clients connected.", self.ws_clients.get());
        self.tick_lateness.render(
            &mut out,
            "formation_tick_lateness_seconds",
            "How long after its deadline each tick started.",
        );
        gauge(
            &mut out,
            "formation_tick_lateness_max_seconds",
            "Largest tick lateness since start.",
            self.tick_lateness.max(),
        );
        self.step_time.render(&mut out, "formation_step_seconds", "Wall time of one simulation step.");
        if let Some(r) = recordings {
            let counters: [(&str, &str, &Counter); 6] = [
                ("formation_recordings_started_total", "Recordings started.", &r.started),
                (
                    "formation_recordings_failed_total",
                    "Recordings stopped by an error (their sessions ran on).",
                    &r.failed,
                ),
                ("formation_recorded_states_total", "States written to recordings.", &r.states),
                (
                    "formation_recorded_states_dropped_total",
                    "States not recorded because a writer was behind.",
                    &r.states_dropped,
                ),
                (
                    "formation_recordings_pruned_total",
                    "Finished recordings deleted to keep the folder within its budget.",
                    &r.pruned,
                ),
                (
                    "formation_recordings_pruned_bytes_total",
                    "Bytes of the recordings deleted for the budget.",
                    &r.pruned_bytes,
                ),
            ];
            render_counters(&mut out, &counters);
            gauge(
                &mut out,
                "formation_recordings_bytes",
                "Bytes in the recordings folder at the last look.",
                r.folder_bytes.get(),
            );
        }
        out
    }
}

fn render_counters(out: &mut String, counters: &[(&str, &str, &Counter)]) {
    for (name, help, c) in counters {
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} counter\n{name} {}", c.get());
    }
}

fn gauge(out: &mut String, name: &str, help: &str, value: impl std::fmt::Display) {
    let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} gauge\n{name} {value}");
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_buckets_are_cumulative_and_bounded_above() {
        let h = Histogram::new(&[0.001, 0.01]);
        for s in [0.0005, 0.001, 0.005, 0.5, f64::NAN] {
            h.observe(s);
        }
        let mut out = String::new();
        h.render(&mut out, "x", "test");
        assert!(out.contains("x_bucket{le=\"0.001\"} 3\n"), "{out}");
        assert!(out.contains("x_bucket{le=\"0.01\"} 4\n"), "{out}");
        assert!(out.contains("x_bucket{le=\"+Inf\"} 5\n"), "{out}");
        assert_eq!(h.max(), 0.5);
    }
}

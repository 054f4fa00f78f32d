//! The report of a run: what was read at both ends of the measured
//! window, and the JSON the tool prints.

use std::collections::BTreeMap;
use std::sync::atomic::Ordering;

use serde_json::{json, Value};

use crate::scrape::{counter, counter_sum, histogram_sum, max_bucket, percentile, quantile, RecordingTotals};
use crate::viewers::Counts;
use crate::Args;

/// What was read at the start and at the end of the measured window.
pub(crate) struct Window {
    pub(crate) seconds: f64,
    pub(crate) metrics: [Vec<String>; 2],
    pub(crate) recordings: [RecordingTotals; 2],
    pub(crate) server: [Option<(f64, u64)>; 2],
    pub(crate) nats: [Option<(f64, u64)>; 2],
    pub(crate) tool: [Option<(f64, u64)>; 2],
}

/// How many sessions the servers took of those asked for.
pub(crate) struct Admitted {
    pub(crate) sessions: usize,
    pub(crate) sessions_refused: usize,
}

/// The report of a run, as JSON.
pub(crate) fn report(
    args: &Args,
    w: &Window,
    counts: &Counts,
    bases: &[String],
    per_node: BTreeMap<String, usize>,
    admitted: Admitted,
) -> Value {
    let [m0, m1] = &w.metrics;
    let [rec0, rec1] = &w.recordings;
    let window = w.seconds;
    let lat0 = histogram_sum(m0, "formation_tick_lateness_seconds");
    let lat1 = histogram_sum(m1, "formation_tick_lateness_seconds");
    let delta = |name: &str| counter_sum(m1, name) - counter_sum(m0, name);
    let ticks = delta("formation_ticks_total");
    let late = delta("formation_late_ticks_total");
    let dropped = delta("formation_frames_dropped_total");
    let forwarded = delta("formation_cluster_forwarded_requests_total");
    let step_seconds = delta("formation_step_seconds_sum");
    let lateness_max = m1.iter().map(|t| counter(t, "formation_tick_lateness_max_seconds")).fold(0.0, f64::max);
    let frames = counts.frames.load(Ordering::Relaxed) as f64;
    let viewer_hz = if args.no_viewers { 0.0 } else { args.viewer_hz };
    // What the sessions and viewers let in should have had.
    let viewers_refused = counts.refused.load(Ordering::Relaxed);
    let viewers = if args.no_viewers { 0 } else { admitted.sessions.saturating_sub(viewers_refused as usize) };
    let expected_frames = viewers as f64 * viewer_hz * window;
    let expected_ticks = admitted.sessions as f64 * args.rate_hz * window;
    let mut lat = counts.latencies_ms.lock().unwrap().clone();
    lat.sort_by(f64::total_cmp);
    let mut acks = counts.ack_latencies_ms.lock().unwrap().clone();
    acks.sort_by(f64::total_cmp);
    let tick_ms = 1e3 / args.rate_hz;
    let cpu = |[a, b]: [Option<(f64, u64)>; 2]| match (a, b) {
        (Some(a), Some(b)) => {
            json!({ "cpu_percent_of_one_core": 100.0 * (b.0 - a.0) / window, "rss_mb": b.1 as f64 / 1048576.0 })
        }
        _ => Value::Null,
    };
    let p50 = quantile(&lat0, &lat1, 0.50) * 1e3;
    let p99 = quantile(&lat0, &lat1, 0.99) * 1e3;
    let cmd_p99 = percentile(&lat, 0.99);
    let mut out = json!({
        "sessions": args.sessions,
        "vehicles": args.vehicles,
        "rate_hz": args.rate_hz,
        "viewer_hz": viewer_hz,
        "window_s": window,
        "ticks": ticks,
        "ticks_expected": expected_ticks,
        "late_ticks": late,
        "late_ticks_percent": if ticks > 0.0 { 100.0 * late / ticks } else { 0.0 },
        "tick_lateness_ms": { "p50": p50, "p99": p99, "max_bucket": max_bucket(&lat0, &lat1) * 1e3, "max_since_start": lateness_max * 1e3 },
        "step_time_mean_us": if ticks > 0.0 { step_seconds / ticks * 1e6 } else { 0.0 },
        "frames": frames,
        "frames_expected": expected_frames,
        "frames_delivered_percent": if expected_frames > 0.0 { json!(100.0 * frames / expected_frames) } else { Value::Null },
        "frames_dropped_by_server": dropped,
        "protocol": args.protocol,
        "encoding": args.encoding,
        "tool_nice": args.nice,
        "recording_compression": args.record.then_some(&args.recording_compression),
        "foxglove_topics": if args.protocol == "foxglove" { json!(args.foxglove_topics) } else { Value::Null },
        "bytes_per_state": if frames > 0.0 { json!(counts.state_bytes.load(Ordering::Relaxed) as f64 / frames) } else { Value::Null },
        "commands_acked": counts.acks.load(Ordering::Relaxed),
        "command_errors": counts.errors.load(Ordering::Relaxed),
        "command_to_state_ms": { "samples": lat.len(), "p50": percentile(&lat, 0.5), "p99": cmd_p99, "max": lat.last().copied().unwrap_or(f64::NAN) },
        "command_to_ack_ms": { "samples": acks.len(), "p50": percentile(&acks, 0.5), "p99": percentile(&acks, 0.99), "max": acks.last().copied().unwrap_or(f64::NAN) },
        "disconnects": counts.disconnects.load(Ordering::Relaxed),
        "recording": if args.record { json!({
            "window": rec1.since(rec0).report(),
            "whole_run": rec1.report(),
        }) } else { Value::Null },
        "server": cpu(w.server),
        "nodes": bases.len(),
        "sessions_per_node": per_node,
        "viewers_via": args.via,
        "requests_forwarded": forwarded,
        "nats_server": cpu(w.nats),
        "load_tool": cpu(w.tool),
        "targets_met": {
            "tick_lateness_p99_under_5ms": p99 < 5.0,
            "frames_delivered_99_percent": frames >= 0.99 * expected_frames,
            "command_to_state_p99_under_tick_plus_5ms": cmd_p99 < tick_ms + 5.0,
        },
    });
    out["admission"] = json!({
        "on": !args.no_admission,
        "sessions_running": admitted.sessions,
        "sessions_refused": admitted.sessions_refused,
        "viewers": viewers,
        "viewers_refused": viewers_refused,
    });
    out
}

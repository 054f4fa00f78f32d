//! What the tool reads of the servers: their `/metrics`, the recordings'
//! totals, and the CPU and memory of a process.

use serde_json::{json, Value};

/// What the recordings kept and what they had to drop, summed over the
/// sessions.
#[derive(Default)]
pub(crate) struct RecordingTotals {
    pub(crate) messages: u64,
    pub(crate) states: u64,
    pub(crate) dropped: u64,
    pub(crate) failed: u64,
}

impl RecordingTotals {
    pub(crate) fn since(&self, before: &RecordingTotals) -> RecordingTotals {
        RecordingTotals {
            messages: self.messages - before.messages.min(self.messages),
            states: self.states - before.states.min(self.states),
            dropped: self.dropped - before.dropped.min(self.dropped),
            failed: self.failed - before.failed.min(self.failed),
        }
    }

    pub(crate) fn report(&self) -> Value {
        json!({
            "messages_written": self.messages,
            "states_written": self.states,
            "states_dropped": self.dropped,
            "states_dropped_percent": 100.0 * self.dropped as f64 / (self.states + self.dropped).max(1) as f64,
            "recordings_failed": self.failed,
        })
    }
}

/// The writers report what reached the file once a second, when they close
/// a chunk; the counts lag by up to that.
pub(crate) async fn recording_totals(http: &reqwest::Client, base: &str) -> Result<RecordingTotals, String> {
    let sessions: Value = http
        .get(format!("{base}/v1/sessions"))
        .send()
        .await
        .map_err(|e| e.to_string())?
        .json()
        .await
        .map_err(|e| e.to_string())?;
    let mut t = RecordingTotals::default();
    for s in sessions.as_array().into_iter().flatten() {
        let r = &s["recording"];
        t.messages += r["messages"].as_u64().unwrap_or(0);
        t.states += r["states"].as_u64().unwrap_or(0);
        t.dropped += r["dropped_states"].as_u64().unwrap_or(0);
        t.failed += u64::from(r["state"] == "failed");
    }
    Ok(t)
}

/// `(upper bound, cumulative count)` of a histogram in Prometheus text.
pub(crate) fn histogram(text: &str, name: &str) -> Vec<(f64, u64)> {
    let prefix = format!("{name}_bucket{{le=\"");
    text.lines()
        .filter_map(|l| {
            let rest = l.strip_prefix(&prefix)?;
            let (le, count) = rest.split_once("\"} ")?;
            let le = if le == "+Inf" { f64::INFINITY } else { le.parse().ok()? };
            Some((le, count.trim().parse().ok()?))
        })
        .collect()
}

pub(crate) fn counter(text: &str, name: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(name).and_then(|r| r.strip_prefix(' ')).and_then(|v| v.trim().parse().ok()))
        .unwrap_or(0.0)
}

/// A quantile from the difference of two cumulative histograms, linear
/// within the bucket.
pub(crate) fn quantile(before: &[(f64, u64)], after: &[(f64, u64)], q: f64) -> f64 {
    let delta: Vec<(f64, u64)> = after.iter().zip(before).map(|(a, b)| (a.0, a.1 - b.1)).collect();
    let total = delta.last().map_or(0, |d| d.1);
    if total == 0 {
        return 0.0;
    }
    let rank = q * total as f64;
    let mut lower = (0.0, 0u64);
    for &(le, cum) in &delta {
        if cum as f64 >= rank {
            if le.is_infinite() {
                return lower.0;
            }
            let span = (cum - lower.1) as f64;
            let frac = if span > 0.0 { (rank - lower.1 as f64) / span } else { 1.0 };
            return lower.0 + frac * (le - lower.0);
        }
        lower = (le, cum);
    }
    lower.0
}

/// The upper bound of the highest bucket that gained a count.
pub(crate) fn max_bucket(before: &[(f64, u64)], after: &[(f64, u64)]) -> f64 {
    let mut prev_a = 0;
    let mut prev_b = 0;
    let mut top = 0.0;
    for (a, b) in after.iter().zip(before) {
        if (a.1 - prev_a) > (b.1 - prev_b) {
            top = a.0;
        }
        prev_a = a.1;
        prev_b = b.1;
    }
    top
}

pub(crate) fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1;
    sorted[i]
}

/// CPU seconds (user + system) and resident bytes of a process.
pub(crate) fn proc_usage(pid: &str) -> Option<(f64, u64)> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let after = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = after.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    let hz = formation_server::os::clock_ticks_per_second();
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let rss_kb: u64 =
        status.lines().find_map(|l| l.strip_prefix("VmRSS:"))?.trim().trim_end_matches("kB").trim().parse().ok()?;
    Some((ticks / hz, rss_kb * 1024))
}

/// The sum of a histogram over several nodes' metrics.
pub(crate) fn histogram_sum(texts: &[String], name: &str) -> Vec<(f64, u64)> {
    let mut sum: Vec<(f64, u64)> = Vec::new();
    for t in texts {
        let h = histogram(t, name);
        if sum.is_empty() {
            sum = h;
        } else {
            for (s, x) in sum.iter_mut().zip(h) {
                s.1 += x.1;
            }
        }
    }
    sum
}

pub(crate) fn counter_sum(texts: &[String], name: &str) -> f64 {
    texts.iter().map(|t| counter(t, name)).sum()
}

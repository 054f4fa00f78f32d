//! How much of their past sessions keep ([`crate::session::history`]).

use super::{bad, ConfigError, ServeArgs};

/// The history budgets, bytes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HistorySettings {
    /// One session's keyframes and commands; 0 keeps no past.
    pub session_bytes: usize,
    /// All sessions' together.
    pub total_bytes: usize,
}

impl Default for HistorySettings {
    fn default() -> Self {
        HistorySettings { session_bytes: 64 << 20, total_bytes: 2048 << 20 }
    }
}

/// The most either budget may be, MiB (1 TiB).
const MAX_MIB: f64 = 1_048_576.0;

fn mib(name: &str, m: f64, least: f64) -> Result<usize, ConfigError> {
    if !(m.is_finite() && m >= least && m <= MAX_MIB) {
        return Err(bad(name, format!("must be from {least} to {MAX_MIB} MiB, got {m}")));
    }
    Ok((m * 1_048_576.0) as usize)
}

pub(super) fn checked(a: &ServeArgs) -> Result<HistorySettings, ConfigError> {
    let d = HistorySettings::default();
    let session_bytes = mib("history_mib", a.history_mib.unwrap_or((d.session_bytes >> 20) as f64), 0.0)?;
    let total_bytes = mib("history_total_mib", a.history_total_mib.unwrap_or((d.total_bytes >> 20) as f64), 1.0)?;
    if session_bytes > total_bytes {
        return Err(bad(
            "history_mib",
            format!("one session's budget ({session_bytes} bytes) is above all sessions' (history_total_mib, {total_bytes} bytes)"),
        ));
    }
    Ok(HistorySettings { session_bytes, total_bytes })
}

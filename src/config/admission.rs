//! When the server refuses newcomers ([`crate::admission`]).

use super::{bad, ConfigError, ServeArgs};
use crate::admission::AdmissionConfig;

/// A share given in percent: above 0, at most 100.
fn percent(name: &str, p: f64) -> Result<f64, ConfigError> {
    if !(p > 0.0 && p <= 100.0) {
        return Err(bad(name, format!("must be above 0 and at most 100 (percent), got {p}")));
    }
    Ok(p / 100.0)
}

pub(super) fn checked(a: &ServeArgs) -> Result<AdmissionConfig, ConfigError> {
    let d = AdmissionConfig::default();
    let lateness_ms = a.admission_lateness_ms.unwrap_or(d.lateness.as_secs_f64() * 1e3);
    if !(lateness_ms > 0.0 && lateness_ms <= 60_000.0) {
        return Err(bad("admission_lateness_ms", format!("must be above 0 and at most 60000, got {lateness_ms}")));
    }
    Ok(AdmissionConfig {
        disabled: a.no_admission.unwrap_or(d.disabled),
        cpu: percent("admission_cpu_percent", a.admission_cpu_percent.unwrap_or(d.cpu * 1e2))?,
        lateness: std::time::Duration::from_secs_f64(lateness_ms / 1e3),
        recorder_busy: percent(
            "admission_recorder_busy_percent",
            a.admission_recorder_busy_percent.unwrap_or(d.recorder_busy * 1e2),
        )?,
    })
}

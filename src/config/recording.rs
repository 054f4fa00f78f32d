//! Where and how sessions are recorded.

use super::{age, at_least_one, bad, positive, seconds, ConfigError, ServeArgs};
use crate::sinks::recorder::files::Retention;
use crate::sinks::recorder::RecorderConfig;

/// The recorder's settings, or `None` with `no_record`.
pub(super) fn checked(a: &ServeArgs) -> Result<Option<RecorderConfig>, ConfigError> {
    let rd = RecorderConfig::default();
    if a.no_record.unwrap_or(false) {
        Ok(None)
    } else {
        Ok(Some(RecorderConfig {
            dir: a.recordings_dir.clone().unwrap_or(rd.dir.clone()),
            rate_hz: positive("record_rate_hz", a.record_rate_hz.unwrap_or(rd.rate_hz))?,
            scene_forces: a.scene_forces.unwrap_or(rd.scene_forces),
            priority: match a.recorder_priority.clone() {
                Some(p) => p.parse().map_err(|e: String| bad("recorder_priority", e))?,
                None => rd.priority,
            },
            compression: match a.recording_compression.as_deref() {
                Some(c) => c.parse().map_err(|e: String| bad("recording_compression", e))?,
                None => rd.compression,
            },
            max_bytes: at_least_one("recording_max_bytes", a.recording_max_bytes.unwrap_or(rd.max_bytes))?,
            max_duration: seconds(
                "recording_max_seconds",
                a.recording_max_seconds.unwrap_or(rd.max_duration.as_secs_f64()),
            )?,
            retention: Retention {
                max_total_bytes: a.recordings_max_total_bytes.unwrap_or(rd.retention.max_total_bytes),
                max_age: match a.recordings_max_age_seconds {
                    Some(s) => Some(age("recordings_max_age_seconds", s)?),
                    None => rd.retention.max_age,
                },
            },
            ..rd
        }))
    }
}

//! An experiment's table: a row per run, the spread of each metric across
//! a grid point's seeds, and the same as CSV.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde_json::Value;

use crate::wire::{GroupRow, RunRow, Spread};

/// The metrics of a row, by name, in the CSV's column order; `None` where
/// the row has no value (never settled, no obstacle in range).
fn metrics(r: &RunRow) -> [(&'static str, Option<f64>); 14] {
    [
        ("final_error_max", Some(r.final_error_max)),
        ("final_error_rms", Some(r.final_error_rms)),
        ("peak_error_max", Some(r.peak_error_max)),
        ("peak_error_rms", Some(r.peak_error_rms)),
        ("settling_time", r.settling_time),
        ("min_clearance", r.min_clearance),
        ("contacts", Some(r.contacts as f64)),
        ("vehicle_obstacle_contacts", Some(r.vehicle_obstacle_contacts as f64)),
        ("vehicle_vehicle_contacts", Some(r.vehicle_vehicle_contacts as f64)),
        ("faults", Some(r.faults as f64)),
        ("control_effort", Some(r.control_effort)),
        ("path_length", Some(r.path_length)),
        ("sim_time", Some(r.sim_time)),
        ("wall_ms", Some(r.wall_ms)),
    ]
}

/// The `q` quantile of sorted `xs`, by linear interpolation between the
/// nearest ranks.
fn quantile(xs: &[f64], q: f64) -> f64 {
    let at = q * (xs.len() - 1) as f64;
    let (lo, hi) = (at.floor() as usize, at.ceil() as usize);
    xs[lo] + (xs[hi] - xs[lo]) * (at - lo as f64)
}

fn spread(mut xs: Vec<f64>) -> Spread {
    xs.retain(|x| x.is_finite());
    let n = xs.len();
    if n == 0 {
        return Spread { n: 0, mean: None, std: None, min: None, p25: None, median: None, p75: None, max: None };
    }
    xs.sort_by(f64::total_cmp);
    let mean = xs.iter().sum::<f64>() / n as f64;
    let std = (n > 1).then(|| (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt());
    Spread {
        n: n as u64,
        mean: Some(mean),
        std,
        min: Some(xs[0]),
        p25: Some(quantile(&xs, 0.25)),
        median: Some(quantile(&xs, 0.5)),
        p75: Some(quantile(&xs, 0.75)),
        max: Some(xs[n - 1]),
    }
}

/// Per grid point (rows with the same values), each metric across its
/// seeds, in the order the points first appear.
pub fn groups(rows: &[RunRow]) -> Vec<GroupRow> {
    let mut order: Vec<&BTreeMap<String, Value>> = Vec::new();
    let mut by: BTreeMap<String, Vec<&RunRow>> = BTreeMap::new();
    for r in rows {
        let key = serde_json::to_string(&r.values).expect("values serialise");
        let list = by.entry(key).or_default();
        if list.is_empty() {
            order.push(&r.values);
        }
        list.push(r);
    }
    order
        .into_iter()
        .map(|values| {
            let runs = &by[&serde_json::to_string(values).expect("values serialise")];
            let mut metrics_by = BTreeMap::new();
            for (i, (name, _)) in metrics(runs[0]).iter().enumerate() {
                let xs = runs.iter().filter_map(|r| metrics(r)[i].1).collect();
                metrics_by.insert(name.to_string(), spread(xs));
            }
            GroupRow { values: values.clone(), runs: runs.len() as u64, metrics: metrics_by }
        })
        .collect()
}

/// A CSV field: quoted when it holds a comma, a quote or a line break.
fn field(out: &mut String, s: &str) {
    if s.contains([',', '"', '\n', '\r']) {
        out.push('"');
        out.push_str(&s.replace('"', "\"\""));
        out.push('"');
    } else {
        out.push_str(s);
    }
}

/// The rows as CSV: `run`, each varied setting by its path, `seed`,
/// `ended`, `ticks`, then the metrics; an empty field where a metric has no
/// value. Numbers are written exactly (shortest round trip).
pub fn csv(keys: &[String], rows: &[RunRow]) -> String {
    let mut out = String::new();
    out.push_str("run");
    for k in keys {
        out.push(',');
        field(&mut out, k);
    }
    out.push_str(",seed,ended,ticks");
    for (name, _) in metrics(&RunRow::default()) {
        out.push(',');
        out.push_str(name);
    }
    out.push('\n');
    for r in rows {
        let _ = write!(out, "{}", r.run);
        for k in keys {
            out.push(',');
            match r.values.get(k) {
                Some(Value::String(s)) => field(&mut out, s),
                Some(v) => field(&mut out, &v.to_string()),
                None => {}
            }
        }
        let _ = write!(out, ",{},{},{}", r.seed, r.ended, r.ticks);
        for (_, v) in metrics(r) {
            out.push(',');
            if let Some(x) = v.filter(|x| x.is_finite()) {
                let _ = write!(out, "{x:?}");
            }
        }
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_spread_is_the_sample_statistics_and_skips_missing_values() {
        let s = spread(vec![4.0, 1.0, 3.0, 2.0]);
        assert_eq!((s.n, s.mean, s.min, s.max, s.median), (4, Some(2.5), Some(1.0), Some(4.0), Some(2.5)));
        assert!((s.std.unwrap() - (5.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!((s.p25, s.p75), (Some(1.75), Some(3.25)));
        let one = spread(vec![7.0, f64::NAN]);
        assert_eq!((one.n, one.std, one.median), (1, None, Some(7.0)));
        assert_eq!(spread(vec![]).mean, None);
    }

    #[test]
    fn csv_quotes_what_needs_it_and_leaves_missing_values_empty() {
        let mut r = RunRow::default();
        r.values.insert("params.gains.k_vl".into(), serde_json::json!(0.25));
        r.final_error_max = 0.1;
        let text = csv(&["params.gains.k_vl".into()], &[r]);
        let mut lines = text.lines();
        let head = lines.next().unwrap();
        assert!(head.starts_with("run,params.gains.k_vl,seed,ended,ticks,final_error_max,"), "{head}");
        let row = lines.next().unwrap();
        assert!(row.starts_with("0,0.25,0,,0,0.1,"), "{row}");
        // settling_time and min_clearance: empty.
        assert_eq!(row.split(',').nth(9), Some(""));
        let mut out = String::new();
        field(&mut out, "a,\"b\"");
        assert_eq!(out, "\"a,\"\"b\"\"\"");
    }
}

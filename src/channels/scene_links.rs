//! The links in `/scene` while they are modelled (`params.comm`): an `up`
//! link is a solid line between the handle points, a `lost` one (what its
//! receiver holds is older than the last broadcast: stale) dashed, a
//! `down` one not drawn. The leader's links are drawn only while lost,
//! dashed from the leader to the vehicle's handle point.

use super::foxglove::{Color, LinePrimitive, Pose, LINE_LIST};
use super::json::raw;
use super::scene::{comma, point};
use crate::wire::{LinkOut, VehicleOut, V2};

const UP: Color = Color { r: 0.6, g: 0.6, b: 0.6, a: 0.8 };
const LOST: Color = Color { r: 1.0, g: 0.6, b: 0.2, a: 0.9 };
const THICKNESS: f64 = 0.05;
/// A dash and the gap after it, units; a dash is 60 % of it.
const DASH_PERIOD: f64 = 0.5;
/// Most dashes on one link: longer links get longer dashes.
const MAX_DASHES: usize = 16;

/// The two lines' JSON around their points, cut once per drawing.
pub(super) struct Lines {
    solid: (String, String),
    dashed: (String, String),
}

impl Lines {
    pub fn new() -> Lines {
        Lines { solid: around_points(UP), dashed: around_points(LOST) }
    }
}

/// A `LINE_LIST` of `color`, as JSON before and after its points.
fn around_points(color: Color) -> (String, String) {
    let empty = LinePrimitive {
        kind: LINE_LIST,
        pose: Pose::planar(0.0, 0.0, 0.0, 0.0),
        thickness: THICKNESS,
        scale_invariant: false,
        points: Vec::new(),
        color,
        colors: Vec::new(),
        indices: Vec::new(),
    };
    let json = serde_json::to_string(&empty).expect("lines serialise");
    let (head, tail) = json.split_once("\"points\":[]").expect("an empty points array");
    (format!("{head}\"points\":["), format!("]{tail}"))
}

/// The `lines` of the links entity: the solid line, then the dashed one.
pub(super) fn write(out: &mut Vec<u8>, lines: &Lines, links: &[LinkOut], vehicles: &[VehicleOut], leader: V2, z: f64) {
    let end = |from: Option<usize>| match from {
        None => Some(leader),
        Some(j) => vehicles.get(j).map(|v| v.handle),
    };
    let ends = |l: &LinkOut| Some((end(l.from)?, vehicles.get(l.to)?.handle));
    line(out, &lines.solid, |out, first| {
        for (a, b) in links.iter().filter(|l| l.state == "up" && l.from.is_some()).filter_map(ends) {
            segment(out, first, a, b, z);
        }
    });
    out.push(b',');
    line(out, &lines.dashed, |out, first| {
        for (a, b) in links.iter().filter(|l| l.state == "lost").filter_map(ends) {
            dashes(out, first, a, b, z);
        }
    });
}

/// A line whose points `fill` writes, in pairs.
fn line(out: &mut Vec<u8>, (head, tail): &(String, String), fill: impl FnOnce(&mut Vec<u8>, &mut bool)) {
    raw(out, head);
    let mut first = true;
    fill(out, &mut first);
    raw(out, tail);
}

fn segment(out: &mut Vec<u8>, first: &mut bool, a: V2, b: V2, z: f64) {
    if ![a.x, a.y, b.x, b.y].iter().all(|c| c.is_finite()) {
        return;
    }
    comma(out, first);
    point(out, a, z);
    out.push(b',');
    point(out, b, z);
}

/// `a` to `b` as dashes of about [`DASH_PERIOD`], at most [`MAX_DASHES`].
fn dashes(out: &mut Vec<u8>, first: &mut bool, a: V2, b: V2, z: f64) {
    let (dx, dy) = (b.x - a.x, b.y - a.y);
    let length = dx.hypot(dy);
    if !(length.is_finite() && length > 0.0) {
        return;
    }
    let n = ((length / DASH_PERIOD).ceil() as usize).clamp(1, MAX_DASHES);
    let at = |s: f64| V2 { x: a.x + dx * s, y: a.y + dy * s };
    for k in 0..n {
        let start = k as f64 / n as f64;
        segment(out, first, at(start), at(start + 0.6 / n as f64), z);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn link(to: usize, from: Option<usize>, state: &'static str) -> LinkOut {
        LinkOut { to, from, age: 0, state }
    }

    #[test]
    fn up_links_are_solid_lost_ones_dashed_and_down_ones_gone() {
        let w = formation_core::World::new(formation_core::presets::spec("paper-fig8b-triangle", 1).unwrap()).unwrap();
        let mut vehicles = crate::wire::StateFrame::capture(0, &w, 0, false, false).vehicles;
        for (i, v) in vehicles.iter_mut().enumerate() {
            v.handle = V2 { x: 2.0 * i as f64, y: 0.0 };
        }
        let links = [link(1, Some(0), "up"), link(2, Some(1), "lost"), link(0, Some(2), "down"), link(0, None, "lost")];
        let mut out = b"[".to_vec();
        write(&mut out, &Lines::new(), &links, &vehicles, V2 { x: 0.0, y: 4.0 }, 0.05);
        out.push(b']');
        let lines: Vec<LinePrimitive> = serde_json::from_slice(&out).unwrap();
        assert_eq!(lines.len(), 2);
        // The one up link, whole.
        let solid: Vec<(f64, f64)> = lines[0].points.iter().map(|p| (p.x, p.y)).collect();
        assert_eq!(solid, [(0.0, 0.0), (2.0, 0.0)]);
        // The lost one from 1 to 2 (2 units: 4 dashes) and the leader's to 0
        // (4 units: 8 dashes); nothing of the down one.
        let dashed = &lines[1].points;
        assert_eq!(dashed.len(), 2 * (4 + 8));
        assert_eq!((dashed[0].x, dashed[0].y, dashed[1].x), (2.0, 0.0, 2.3));
        assert!(dashed[8..].iter().all(|p| p.x == 0.0 && (0.0..=4.0).contains(&p.y)));
    }
}

//! The checks a shape passes before it is an obstacle: finite points
//! in range, enough vertices, and a polygon that does not cross itself.

use crate::geometry::{cross, Vec2};
use crate::params::MAX_MAGNITUDE;

use super::{ObstacleError, MAX_VERTICES};

pub(super) fn invalid(field: impl Into<String>, message: impl Into<String>) -> ObstacleError {
    ObstacleError::Invalid { field: field.into(), message: message.into() }
}

pub(super) fn check_point(field: &str, p: Vec2) -> Result<(), ObstacleError> {
    for (axis, v) in [("x", p.x), ("y", p.y)] {
        if !v.is_finite() {
            return Err(invalid(format!("{field}.{axis}"), format!("must be finite, got {v}")));
        }
        if v.abs() > MAX_MAGNITUDE {
            return Err(invalid(format!("{field}.{axis}"), format!("magnitude {v} exceeds {MAX_MAGNITUDE:e}")));
        }
    }
    Ok(())
}

pub(super) fn check_vertices(vertices: &[Vec2], least: usize) -> Result<(), ObstacleError> {
    if vertices.len() < least {
        return Err(invalid("vertices", format!("needs at least {least} vertices, got {}", vertices.len())));
    }
    if vertices.len() > MAX_VERTICES {
        return Err(invalid("vertices", format!("at most {MAX_VERTICES} vertices, got {}", vertices.len())));
    }
    for (i, v) in vertices.iter().enumerate() {
        check_point(&format!("vertices[{i}]"), *v)?;
    }
    for i in 1..vertices.len() {
        if vertices[i] == vertices[i - 1] {
            return Err(invalid(format!("vertices[{i}]"), "repeats the vertex before it"));
        }
    }
    Ok(())
}

/// Rejects a polygon whose edges cross or touch anywhere but at shared
/// vertices of consecutive edges.
pub(super) fn check_simple(v: &[Vec2]) -> Result<(), ObstacleError> {
    let n = v.len();
    if v[0] == v[n - 1] {
        return Err(invalid(format!("vertices[{}]", n - 1), "repeats the first vertex; polygons close themselves"));
    }
    for i in 0..n {
        let (a, b) = (v[i], v[(i + 1) % n]);
        for j in i + 1..n {
            let adjacent = j == i + 1 || (i == 0 && j == n - 1);
            let (c, d) = (v[j], v[(j + 1) % n]);
            if adjacent {
                // Consecutive edges may only share their common vertex: they
                // must not fold back onto each other.
                let (p, q, r) = if j == i + 1 { (a, b, d) } else { (c, d, b) };
                if cross(q - p, r - q) == 0.0 && (q - p).dot(&(r - q)) < 0.0 {
                    return Err(invalid("vertices", format!("edges {i} and {j} fold back onto each other")));
                }
            } else if segments_touch(a, b, c, d) {
                return Err(invalid("vertices", format!("edges {i} and {j} cross; the polygon must be simple")));
            }
        }
    }
    Ok(())
}

fn segments_touch(a: Vec2, b: Vec2, c: Vec2, d: Vec2) -> bool {
    let d1 = cross(b - a, c - a);
    let d2 = cross(b - a, d - a);
    let d3 = cross(d - c, a - c);
    let d4 = cross(d - c, b - c);
    if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0)) && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0)) {
        return true;
    }
    let on = |p: Vec2, q: Vec2, r: Vec2, side: f64| {
        side == 0.0 && r.x >= p.x.min(q.x) && r.x <= p.x.max(q.x) && r.y >= p.y.min(q.y) && r.y <= p.y.max(q.y)
    };
    on(a, b, c, d1) || on(a, b, d, d2) || on(c, d, a, d3) || on(c, d, b, d4)
}

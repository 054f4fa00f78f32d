//! An obstacle compiled for queries: its parry shape or segments, its
//! bounds, and the closest points to one handle point or two.

use parry2d_f64::math::Pose;
use parry2d_f64::query::PointQuery;
use parry2d_f64::shape::{Ball, ConvexPolygon, Cuboid, Polyline};

use crate::geometry::{cross, from_parry, to_parry, Vec2};
use crate::params::MAX_MAGNITUDE;

use super::validation::{check_point, check_simple, check_vertices, invalid};
use super::{ObstacleError, ObstacleShape};

/// The geometry parry answers queries on, built once per shape.
#[derive(Clone)]
pub(super) enum Geometry {
    Ball {
        center: Vec2,
        ball: Ball,
    },
    Cuboid {
        pose: Pose,
        cuboid: Cuboid,
    },
    Convex(ConvexPolygon),
    /// A non-convex polygon: its closed boundary for the closest point, and
    /// its vertices for the even-odd inside test.
    Concave {
        boundary: Polyline,
        vertices: Vec<Vec2>,
        segments: Segments,
    },
    Wall {
        line: Polyline,
        segments: Segments,
    },
}

/// The segments of a small polyline, each as its start, its direction and
/// the reciprocal of its squared length, for a closest-point scan with no
/// division.
#[derive(Clone)]
pub(super) struct Segments {
    start: Vec<Vec2>,
    along: Vec<Vec2>,
    inv_len2: Vec<f64>,
}

impl Segments {
    /// The segments through `v` (closed: back to the start); none for a
    /// polyline too large to scan.
    pub(super) fn new(v: &[Vec2], closed: bool) -> Self {
        let n = if v.len() > SMALL_POLYLINE {
            0
        } else if closed {
            v.len()
        } else {
            v.len() - 1
        };
        let along: Vec<Vec2> = (0..n).map(|i| v[(i + 1) % v.len()] - v[i]).collect();
        Segments { start: v[..n].to_vec(), inv_len2: along.iter().map(|ab| 1.0 / ab.norm_squared()).collect(), along }
    }
}

/// Polylines with at most this many vertices are scanned segment by segment,
/// which beats a tree traversal at that size; larger ones use parry's BVH.
const SMALL_POLYLINE: usize = 24;

/// The closest point to `p` on `segments`, which are not empty.
pub(super) fn closest_on_segments(segments: &Segments, p: Vec2) -> Vec2 {
    let mut best = segments.start[0];
    let mut best_d2 = f64::INFINITY;
    for ((a, ab), inv) in segments.start.iter().zip(&segments.along).zip(&segments.inv_len2) {
        let t = ((p - a).dot(ab) * inv).clamp(0.0, 1.0);
        let c = a + ab * t;
        let d2 = (p - c).norm_squared();
        if d2 < best_d2 {
            best_d2 = d2;
            best = c;
        }
    }
    best
}

/// [`closest_on_segments`] of two points in one pass.
fn closest_on_segments_both(segments: &Segments, p: Vec2, q: Vec2) -> (Vec2, Vec2) {
    let mut best = [segments.start[0]; 2];
    let mut best_d2 = [f64::INFINITY; 2];
    for ((a, ab), inv) in segments.start.iter().zip(&segments.along).zip(&segments.inv_len2) {
        for (k, x) in [p, q].into_iter().enumerate() {
            let t = ((x - a).dot(ab) * inv).clamp(0.0, 1.0);
            let c = a + ab * t;
            let d2 = (x - c).norm_squared();
            if d2 < best_d2[k] {
                best_d2[k] = d2;
                best[k] = c;
            }
        }
    }
    (best[0], best[1])
}

/// A validated shape with its query geometry and bounds.
#[derive(Clone)]
pub(crate) struct Compiled {
    pub(super) geometry: Geometry,
    pub(crate) min: Vec2,
    pub(crate) max: Vec2,
    /// A point well inside (or on) the shape, used to pick a push direction
    /// when a query point lies exactly on the boundary.
    pub(crate) centroid: Vec2,
}

impl Compiled {
    pub(super) fn new(shape: &ObstacleShape) -> Result<Self, ObstacleError> {
        match shape {
            ObstacleShape::Circle { center, radius } => {
                check_point("center", *center)?;
                if !(radius.is_finite() && *radius > 0.0 && *radius <= MAX_MAGNITUDE) {
                    return Err(invalid("radius", format!("must be a finite number greater than 0, got {radius}")));
                }
                let r = Vec2::new(*radius, *radius);
                Ok(Self {
                    geometry: Geometry::Ball { center: *center, ball: Ball::new(*radius) },
                    min: center - r,
                    max: center + r,
                    centroid: *center,
                })
            }
            ObstacleShape::Rectangle { center, half_extents, angle } => {
                check_point("center", *center)?;
                for (axis, v) in [("x", half_extents.x), ("y", half_extents.y)] {
                    if !(v.is_finite() && v > 0.0 && v <= MAX_MAGNITUDE) {
                        return Err(invalid(
                            format!("half_extents.{axis}"),
                            format!("must be a finite number greater than 0, got {v}"),
                        ));
                    }
                }
                if !angle.is_finite() {
                    return Err(invalid("angle", format!("must be finite, got {angle}")));
                }
                let (s, c) = angle.sin_cos();
                let ex = (c * half_extents.x).abs() + (s * half_extents.y).abs();
                let ey = (s * half_extents.x).abs() + (c * half_extents.y).abs();
                let e = Vec2::new(ex, ey);
                Ok(Self {
                    geometry: Geometry::Cuboid {
                        pose: Pose::new(to_parry(*center), *angle),
                        cuboid: Cuboid::new(to_parry(*half_extents)),
                    },
                    min: center - e,
                    max: center + e,
                    centroid: *center,
                })
            }
            ObstacleShape::Polygon { vertices } => Self::polygon(vertices),
            ObstacleShape::Polyline { vertices } => {
                check_vertices(vertices, 2)?;
                let (min, max) = bounds(vertices);
                let pts = vertices.iter().map(|v| to_parry(*v)).collect();
                Ok(Self {
                    geometry: Geometry::Wall {
                        line: Polyline::new(pts, None),
                        segments: Segments::new(vertices, false),
                    },
                    min,
                    max,
                    centroid: (min + max) * 0.5,
                })
            }
        }
    }

    pub(super) fn polygon(vertices: &[Vec2]) -> Result<Self, ObstacleError> {
        check_vertices(vertices, 3)?;
        let n = vertices.len();
        let area2: f64 = (0..n).map(|i| cross(vertices[i], vertices[(i + 1) % n])).sum();
        let (min, max) = bounds(vertices);
        let scale = (max - min).norm();
        if area2.abs() <= 1e-12 * scale * scale {
            return Err(invalid("vertices", "the polygon has no area"));
        }
        check_simple(vertices)?;
        let mut ccw: Vec<Vec2> = vertices.to_vec();
        if area2 < 0.0 {
            ccw.reverse();
        }
        let centroid = ccw.iter().sum::<Vec2>() / n as f64;
        let convex = (0..n).all(|i| {
            let a = ccw[i];
            let b = ccw[(i + 1) % n];
            let c = ccw[(i + 2) % n];
            cross(b - a, c - b) >= 0.0
        });
        if convex {
            let pts: Vec<_> = ccw.iter().map(|v| to_parry(*v)).collect();
            if let Some(poly) = ConvexPolygon::from_convex_polyline(pts) {
                return Ok(Self { geometry: Geometry::Convex(poly), min, max, centroid });
            }
        }
        let pts: Vec<_> = ccw.iter().map(|v| to_parry(*v)).collect();
        let indices: Vec<[u32; 2]> = (0..n as u32).map(|i| [i, (i + 1) % n as u32]).collect();
        Ok(Self {
            geometry: Geometry::Concave {
                boundary: Polyline::new(pts, Some(indices)),
                segments: Segments::new(&ccw, true),
                vertices: ccw,
            },
            min,
            max,
            centroid,
        })
    }

    /// The closest point of the obstacle's boundary to `p`, and whether `p`
    /// is inside the obstacle.
    #[inline]
    pub(crate) fn closest(&self, p: Vec2) -> (Vec2, bool) {
        match &self.geometry {
            Geometry::Ball { center, ball } => {
                let proj = ball.project_local_point(to_parry(p - center), false);
                (from_parry(proj.point) + center, proj.is_inside)
            }
            Geometry::Cuboid { pose, cuboid } => {
                let proj = cuboid.project_point(pose, to_parry(p), false);
                (from_parry(proj.point), proj.is_inside)
            }
            Geometry::Convex(poly) => {
                let proj = poly.project_local_point(to_parry(p), false);
                (from_parry(proj.point), proj.is_inside)
            }
            Geometry::Concave { boundary, vertices, segments } => {
                let c = if !segments.start.is_empty() {
                    closest_on_segments(segments, p)
                } else {
                    from_parry(boundary.project_local_point(to_parry(p), false).point)
                };
                (c, self.in_bounds(p) && contains_even_odd(vertices, p))
            }
            Geometry::Wall { line, segments, .. } => {
                let c = if !segments.start.is_empty() {
                    closest_on_segments(segments, p)
                } else {
                    from_parry(line.project_local_point(to_parry(p), false).point)
                };
                (c, false)
            }
        }
    }

    /// [`closest`](Self::closest) of two points at once (a vehicle's handle
    /// point and axle): one dispatch on the shape, one pass over a small
    /// polygon's segments, the same results as two calls.
    #[inline]
    pub(crate) fn closest_both(&self, p: Vec2, q: Vec2) -> ((Vec2, bool), (Vec2, bool)) {
        match &self.geometry {
            Geometry::Concave { vertices, segments, .. } if !segments.start.is_empty() => {
                let (cp, cq) = closest_on_segments_both(segments, p, q);
                let (ip, iq) = contains_even_odd_both(vertices, p, q);
                ((cp, self.in_bounds(p) && ip), (cq, self.in_bounds(q) && iq))
            }
            Geometry::Wall { segments, .. } if !segments.start.is_empty() => {
                let (cp, cq) = closest_on_segments_both(segments, p, q);
                ((cp, false), (cq, false))
            }
            _ => (self.closest(p), self.closest(q)),
        }
    }

    /// Distance from `p` to the obstacle: 0 inside, else to the boundary.
    pub(crate) fn distance(&self, p: Vec2) -> f64 {
        let (c, inside) = self.closest(p);
        if inside {
            0.0
        } else {
            (p - c).norm()
        }
    }

    /// Squared distance from `p` to the bounding box; a lower bound on the
    /// squared distance to the shape.
    #[inline]
    pub(crate) fn bounds_distance2(&self, p: Vec2) -> f64 {
        let dx = (self.min.x - p.x).max(p.x - self.max.x).max(0.0);
        let dy = (self.min.y - p.y).max(p.y - self.max.y).max(0.0);
        dx * dx + dy * dy
    }

    pub(super) fn in_bounds(&self, p: Vec2) -> bool {
        p.x >= self.min.x && p.x <= self.max.x && p.y >= self.min.y && p.y <= self.max.y
    }
}

fn bounds(vertices: &[Vec2]) -> (Vec2, Vec2) {
    let mut min = vertices[0];
    let mut max = vertices[0];
    for v in vertices {
        min = min.inf(v);
        max = max.sup(v);
    }
    (min, max)
}

fn contains_even_odd(v: &[Vec2], p: Vec2) -> bool {
    let mut inside = false;
    let n = v.len();
    let mut j = n - 1;
    for i in 0..n {
        let (a, b) = (v[i], v[j]);
        if (a.y > p.y) != (b.y > p.y) && p.x < (b.x - a.x) * (p.y - a.y) / (b.y - a.y) + a.x {
            inside = !inside;
        }
        j = i;
    }
    inside
}

/// [`contains_even_odd`] of two points in one pass.
fn contains_even_odd_both(v: &[Vec2], p: Vec2, q: Vec2) -> (bool, bool) {
    let mut inside = [false; 2];
    let n = v.len();
    let mut j = n - 1;
    for i in 0..n {
        let (a, b) = (v[i], v[j]);
        for (k, x) in [p, q].into_iter().enumerate() {
            if (a.y > x.y) != (b.y > x.y) && x.x < (b.x - a.x) * (x.y - a.y) / (b.y - a.y) + a.x {
                inside[k] = !inside[k];
            }
        }
        j = i;
    }
    (inside[0], inside[1])
}

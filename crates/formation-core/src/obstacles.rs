//! Obstacles: their shapes, closest-point queries through parry, and a
//! uniform-grid index so that a vehicle only looks at the obstacles near it.
//!
//! Vehicles never see this set as a map. The world asks it for the obstacles
//! within reach of a handle point and then for each one's closest point,
//! which is all the paper's vehicles know.

use std::collections::BTreeMap;

use parry2d_f64::math::Pose;
use parry2d_f64::query::PointQuery;
use parry2d_f64::shape::{Ball, ConvexPolygon, Cuboid, Polyline};
use rustc_hash::FxHashMap;
use thiserror::Error;

use super::geometry::{cross, from_parry, to_parry, Vec2};
use super::params::MAX_MAGNITUDE;

/// The caller's name for an obstacle. Stable across moves and reshapes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct ObstacleId(pub u64);

impl std::fmt::Display for ObstacleId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.0)
    }
}

/// An obstacle's shape, in world coordinates.
#[derive(Debug, Clone, PartialEq)]
pub enum ObstacleShape {
    /// A disc.
    Circle { center: Vec2, radius: f64 },
    /// A rectangle centred at `center`, with half side lengths
    /// `half_extents`, turned by `angle` radians counter-clockwise.
    Rectangle { center: Vec2, half_extents: Vec2, angle: f64 },
    /// A closed, simple polygon, convex or not, in either winding.
    Polygon { vertices: Vec<Vec2> },
    /// An open polyline: a wall of zero thickness.
    Polyline { vertices: Vec<Vec2> },
}

/// Most vertices one polygon or polyline may have. Validation of a polygon
/// checks every pair of edges, so this also bounds the cost of a bad input.
pub const MAX_VERTICES: usize = 4096;

/// The largest obstacle id: 2^53 - 1, the largest integer every JSON
/// reader (JavaScript's included) reads exactly.
pub const MAX_OBSTACLE_ID: u64 = (1 << 53) - 1;

/// A rejected obstacle command. Nothing has changed when one is returned.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ObstacleError {
    #[error("{field}: {message}")]
    Invalid { field: String, message: String },
    #[error("obstacle {0} already exists")]
    DuplicateId(ObstacleId),
    #[error("no obstacle with id {0}")]
    UnknownId(ObstacleId),
}

fn invalid(field: impl Into<String>, message: impl Into<String>) -> ObstacleError {
    ObstacleError::Invalid { field: field.into(), message: message.into() }
}

fn check_point(field: &str, p: Vec2) -> Result<(), ObstacleError> {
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

/// The geometry parry answers queries on, built once per shape.
#[derive(Clone)]
enum Geometry {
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
struct Segments {
    start: Vec<Vec2>,
    along: Vec<Vec2>,
    inv_len2: Vec<f64>,
}

impl Segments {
    /// The segments through `v` (closed: back to the start); none for a
    /// polyline too large to scan.
    fn new(v: &[Vec2], closed: bool) -> Self {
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
fn closest_on_segments(segments: &Segments, p: Vec2) -> Vec2 {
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
    geometry: Geometry,
    pub(crate) min: Vec2,
    pub(crate) max: Vec2,
    /// A point well inside (or on) the shape, used to pick a push direction
    /// when a query point lies exactly on the boundary.
    pub(crate) centroid: Vec2,
}

impl Compiled {
    fn new(shape: &ObstacleShape) -> Result<Self, ObstacleError> {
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

    fn polygon(vertices: &[Vec2]) -> Result<Self, ObstacleError> {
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

    fn in_bounds(&self, p: Vec2) -> bool {
        p.x >= self.min.x && p.x <= self.max.x && p.y >= self.min.y && p.y <= self.max.y
    }
}

fn check_vertices(vertices: &[Vec2], least: usize) -> Result<(), ObstacleError> {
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

fn bounds(vertices: &[Vec2]) -> (Vec2, Vec2) {
    let mut min = vertices[0];
    let mut max = vertices[0];
    for v in vertices {
        min = min.inf(v);
        max = max.sup(v);
    }
    (min, max)
}

/// Rejects a polygon whose edges cross or touch anywhere but at shared
/// vertices of consecutive edges.
fn check_simple(v: &[Vec2]) -> Result<(), ObstacleError> {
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

type CellKey = (i32, i32);

/// Obstacles whose registration would cover more cells than this are kept in
/// a list that every query checks, so one huge obstacle cannot flood the grid.
const MAX_CELLS_PER_OBSTACLE: usize = 16_384;

struct Entry {
    id: ObstacleId,
    shape: ObstacleShape,
    compiled: Compiled,
    /// The grid cells this obstacle is registered in; empty for large ones.
    cells: Vec<CellKey>,
}

/// The obstacles of one world, indexed by a uniform grid.
///
/// Each obstacle is registered in every cell that comes within `reach` of
/// it, so a query is one cell lookup. Moving one obstacle touches only its
/// own cells. Lists keep insertion order, so queries visit obstacles in a
/// deterministic order and force sums are bit-reproducible.
pub struct ObstacleSet {
    slots: Vec<Option<Entry>>,
    free: Vec<u32>,
    by_id: BTreeMap<ObstacleId, u32>,
    grid: FxHashMap<CellKey, Vec<u32>>,
    large: Vec<u32>,
    cell_size: f64,
    reach: f64,
}

impl ObstacleSet {
    /// An empty set whose queries must find every obstacle within `reach`
    /// of the query point.
    pub fn new(reach: f64) -> Self {
        let reach = if reach.is_finite() && reach > 0.0 { reach } else { 1.0 };
        Self {
            slots: Vec::new(),
            free: Vec::new(),
            by_id: BTreeMap::new(),
            grid: FxHashMap::default(),
            large: Vec::new(),
            cell_size: reach,
            reach,
        }
    }

    pub fn len(&self) -> usize {
        self.by_id.len()
    }

    pub fn is_empty(&self) -> bool {
        self.by_id.is_empty()
    }

    pub fn reach(&self) -> f64 {
        self.reach
    }

    /// Every obstacle, in id order.
    pub fn iter(&self) -> impl Iterator<Item = (ObstacleId, &ObstacleShape)> + '_ {
        self.by_id.iter().map(|(id, &slot)| (*id, &self.entry(slot).shape))
    }

    pub fn get(&self, id: ObstacleId) -> Option<&ObstacleShape> {
        self.by_id.get(&id).map(|&slot| &self.entry(slot).shape)
    }

    /// The id after the largest in use; when that would pass
    /// [`MAX_OBSTACLE_ID`], the smallest not in use, so that a client that
    /// names the largest id cannot use the numbering up.
    pub fn next_free_id(&self) -> ObstacleId {
        let after = self.by_id.keys().next_back().map_or(1, |id| id.0 + 1);
        if after <= MAX_OBSTACLE_ID {
            return ObstacleId(after);
        }
        // Fewer obstacles than ids, so a gap exists among the first len + 1
        // (auto-numbering starts at 1).
        let mut want = 1;
        for id in self.by_id.keys().filter(|id| id.0 > 0) {
            if id.0 != want {
                break;
            }
            want += 1;
        }
        ObstacleId(want)
    }

    /// Checks a shape without adding it.
    pub fn validate(shape: &ObstacleShape) -> Result<(), ObstacleError> {
        Compiled::new(shape).map(|_| ())
    }

    pub fn insert(&mut self, id: ObstacleId, shape: ObstacleShape) -> Result<(), ObstacleError> {
        if id.0 > MAX_OBSTACLE_ID {
            return Err(invalid("id", format!("must be at most {MAX_OBSTACLE_ID}, got {}", id.0)));
        }
        if self.by_id.contains_key(&id) {
            return Err(ObstacleError::DuplicateId(id));
        }
        let compiled = Compiled::new(&shape)?;
        let slot = match self.free.pop() {
            Some(s) => s,
            None => {
                self.slots.push(None);
                (self.slots.len() - 1) as u32
            }
        };
        self.slots[slot as usize] = Some(Entry { id, shape, compiled, cells: Vec::new() });
        self.by_id.insert(id, slot);
        self.register(slot);
        Ok(())
    }

    /// Replaces the shape of an existing obstacle (a move or a reshape).
    pub fn replace(&mut self, id: ObstacleId, shape: ObstacleShape) -> Result<(), ObstacleError> {
        let &slot = self.by_id.get(&id).ok_or(ObstacleError::UnknownId(id))?;
        let compiled = Compiled::new(&shape)?;
        self.unregister(slot);
        let entry = self.slots[slot as usize].as_mut().expect("slot of a live id");
        entry.shape = shape;
        entry.compiled = compiled;
        self.register(slot);
        Ok(())
    }

    /// Moves an obstacle by `delta`, keeping its shape.
    pub fn translate(&mut self, id: ObstacleId, delta: Vec2) -> Result<(), ObstacleError> {
        let shape = self.get(id).ok_or(ObstacleError::UnknownId(id))?.clone();
        self.replace(id, translated(shape, delta))
    }

    pub fn remove(&mut self, id: ObstacleId) -> Result<ObstacleShape, ObstacleError> {
        let slot = self.by_id.remove(&id).ok_or(ObstacleError::UnknownId(id))?;
        self.unregister(slot);
        let entry = self.slots[slot as usize].take().expect("slot of a live id");
        self.free.push(slot);
        Ok(entry.shape)
    }

    /// Changes the reach and rebuilds the index.
    pub fn set_reach(&mut self, reach: f64) {
        if reach == self.reach || !(reach.is_finite() && reach > 0.0) {
            return;
        }
        let live: Vec<u32> = self.by_id.values().copied().collect();
        for &slot in &live {
            self.unregister(slot);
        }
        self.reach = reach;
        self.cell_size = reach;
        for slot in live {
            self.register(slot);
        }
    }

    /// Calls `f` with every obstacle that may lie within `reach` of `p`
    /// (and maybe a few beyond it).
    #[inline]
    pub(crate) fn for_each_near(&self, p: Vec2, mut f: impl FnMut(ObstacleId, &Compiled)) {
        if self.by_id.is_empty() {
            return;
        }
        if let Some(cell) = self.cell_of(p) {
            if let Some(list) = self.grid.get(&cell) {
                for &slot in list {
                    let e = self.entry(slot);
                    f(e.id, &e.compiled);
                }
            }
        }
        for &slot in &self.large {
            let e = self.entry(slot);
            f(e.id, &e.compiled);
        }
    }

    fn entry(&self, slot: u32) -> &Entry {
        self.slots[slot as usize].as_ref().expect("indexed slot is live")
    }

    fn cell_of(&self, p: Vec2) -> Option<CellKey> {
        let cx = (p.x / self.cell_size).floor();
        let cy = (p.y / self.cell_size).floor();
        if cx.abs() < i32::MAX as f64 && cy.abs() < i32::MAX as f64 {
            Some((cx as i32, cy as i32))
        } else {
            None
        }
    }

    fn register(&mut self, slot: u32) {
        let cs = self.cell_size;
        let reach = self.reach;
        let (min, max, cells_wide, cells_high) = {
            let c = &self.entry(slot).compiled;
            let min = ((c.min.x - reach) / cs).floor();
            let maxx = ((c.max.x + reach) / cs).floor();
            let miny = ((c.min.y - reach) / cs).floor();
            let maxy = ((c.max.y + reach) / cs).floor();
            (Vec2::new(min, miny), Vec2::new(maxx, maxy), maxx - min + 1.0, maxy - miny + 1.0)
        };
        let too_many = !(cells_wide * cells_high <= MAX_CELLS_PER_OBSTACLE as f64)
            || min.x < i32::MIN as f64
            || min.y < i32::MIN as f64
            || max.x > i32::MAX as f64
            || max.y > i32::MAX as f64;
        if too_many {
            self.large.push(slot);
            return;
        }
        // A cell is registered when its centre is within reach plus half a
        // diagonal of the shape, so every point of the cell within reach of
        // the shape finds it.
        let half_diag = cs * std::f64::consts::FRAC_1_SQRT_2;
        let mut cells = Vec::new();
        {
            let c = &self.entry(slot).compiled;
            for ix in min.x as i32..=max.x as i32 {
                for iy in min.y as i32..=max.y as i32 {
                    let centre = Vec2::new((ix as f64 + 0.5) * cs, (iy as f64 + 0.5) * cs);
                    if c.distance(centre) <= reach + half_diag {
                        cells.push((ix, iy));
                    }
                }
            }
        }
        for &cell in &cells {
            self.grid.entry(cell).or_default().push(slot);
        }
        self.slots[slot as usize].as_mut().expect("live").cells = cells;
    }

    fn unregister(&mut self, slot: u32) {
        let cells = std::mem::take(&mut self.slots[slot as usize].as_mut().expect("live").cells);
        if cells.is_empty() {
            self.large.retain(|&s| s != slot);
        }
        for cell in cells {
            if let Some(list) = self.grid.get_mut(&cell) {
                list.retain(|&s| s != slot);
                if list.is_empty() {
                    self.grid.remove(&cell);
                }
            }
        }
    }
}

/// The same shape moved by `delta`.
pub fn translated(shape: ObstacleShape, delta: Vec2) -> ObstacleShape {
    match shape {
        ObstacleShape::Circle { center, radius } => ObstacleShape::Circle { center: center + delta, radius },
        ObstacleShape::Rectangle { center, half_extents, angle } => {
            ObstacleShape::Rectangle { center: center + delta, half_extents, angle }
        }
        ObstacleShape::Polygon { vertices } => {
            ObstacleShape::Polygon { vertices: vertices.into_iter().map(|v| v + delta).collect() }
        }
        ObstacleShape::Polyline { vertices } => {
            ObstacleShape::Polyline { vertices: vertices.into_iter().map(|v| v + delta).collect() }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v(x: f64, y: f64) -> Vec2 {
        Vec2::new(x, y)
    }

    #[test]
    fn closest_points_of_every_shape() {
        let circle = Compiled::new(&ObstacleShape::Circle { center: v(0.0, 0.0), radius: 1.0 }).unwrap();
        let (c, inside) = circle.closest(v(3.0, 0.0));
        assert!((c - v(1.0, 0.0)).norm() < 1e-12 && !inside);
        let (c, inside) = circle.closest(v(0.5, 0.0));
        assert!((c - v(1.0, 0.0)).norm() < 1e-12 && inside);

        let rect = Compiled::new(&ObstacleShape::Rectangle {
            center: v(0.0, 0.0),
            half_extents: v(2.0, 1.0),
            angle: std::f64::consts::FRAC_PI_2,
        })
        .unwrap();
        // Turned a quarter: 1 wide in x, 2 high in y.
        let (c, inside) = rect.closest(v(3.0, 0.0));
        assert!((c - v(1.0, 0.0)).norm() < 1e-12 && !inside, "{c:?}");
        let (c, inside) = rect.closest(v(0.0, 1.5));
        assert!((c - v(0.0, 2.0)).norm() < 1e-12 && inside, "{c:?}");

        // A clockwise square is accepted and treated as convex.
        let square = Compiled::new(&ObstacleShape::Polygon {
            vertices: vec![v(0.0, 0.0), v(0.0, 2.0), v(2.0, 2.0), v(2.0, 0.0)],
        })
        .unwrap();
        assert!(matches!(square.geometry, Geometry::Convex(_)));
        let (c, inside) = square.closest(v(1.0, 1.5));
        assert!((c - v(1.0, 2.0)).norm() < 1e-12 && inside);

        // An L shape: the notch at the top right is outside.
        let l = Compiled::new(&ObstacleShape::Polygon {
            vertices: vec![v(0.0, 0.0), v(4.0, 0.0), v(4.0, 1.0), v(1.0, 1.0), v(1.0, 4.0), v(0.0, 4.0)],
        })
        .unwrap();
        assert!(matches!(l.geometry, Geometry::Concave { .. }));
        let (c, inside) = l.closest(v(1.5, 3.0));
        assert!(!inside && (c - v(1.0, 3.0)).norm() < 1e-12, "{c:?}");
        let (c, inside) = l.closest(v(3.0, 0.8));
        assert!(inside && (c - v(3.0, 1.0)).norm() < 1e-12, "{c:?}");

        let wall = Compiled::new(&ObstacleShape::Polyline { vertices: vec![v(0.0, 0.0), v(10.0, 0.0), v(10.0, 10.0)] })
            .unwrap();
        let (c, inside) = wall.closest(v(9.0, 1.0));
        assert!(!inside && ((c - v(9.0, 0.0)).norm() < 1e-12 || (c - v(10.0, 1.0)).norm() < 1e-12));
        let (c, _) = wall.closest(v(5.0, -3.0));
        assert!((c - v(5.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn closest_both_is_two_closest() {
        let mut rng = crate::rng::SplitMix64::new(5);
        let shapes = [
            ObstacleShape::Circle { center: v(1.0, 2.0), radius: 1.5 },
            ObstacleShape::Rectangle { center: v(-1.0, 0.5), half_extents: v(2.0, 1.0), angle: 0.4 },
            ObstacleShape::Polygon { vertices: vec![v(0.0, 0.0), v(3.0, 0.0), v(3.0, 3.0), v(0.0, 3.0)] },
            ObstacleShape::Polygon { vertices: vec![v(0.0, 0.0), v(3.0, 0.0), v(3.0, 3.0), v(1.5, 1.0), v(0.0, 3.0)] },
            ObstacleShape::Polyline { vertices: vec![v(0.0, 0.0), v(4.0, 1.0), v(6.0, -2.0)] },
        ];
        for shape in &shapes {
            let c = Compiled::new(shape).unwrap();
            for _ in 0..2000 {
                let p = v(rng.uniform(-5.0, 8.0), rng.uniform(-5.0, 8.0));
                let q = p + v(rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5));
                assert_eq!(c.closest_both(p, q), (c.closest(p), c.closest(q)), "{shape:?} at {p:?}, {q:?}");
            }
        }
    }

    #[test]
    fn the_segment_scan_agrees_with_parry() {
        let mut rng = crate::rng::SplitMix64::new(11);
        let wall: Vec<Vec2> = (0..10).map(|i| v(i as f64 * 3.0, rng.uniform(-4.0, 4.0))).collect();
        let pts: Vec<_> = wall.iter().map(|p| to_parry(*p)).collect();
        let line = Polyline::new(pts, None);
        for _ in 0..2000 {
            let p = v(rng.uniform(-5.0, 35.0), rng.uniform(-10.0, 10.0));
            let ours = closest_on_segments(&Segments::new(&wall, false), p);
            let theirs = from_parry(line.project_local_point(to_parry(p), false).point);
            assert!(((p - ours).norm() - (p - theirs).norm()).abs() < 1e-9);
        }
    }

    #[test]
    fn bad_shapes_are_rejected_with_the_field() {
        let err = |s: ObstacleShape| match Compiled::new(&s) {
            Err(ObstacleError::Invalid { field, .. }) => field,
            Err(e) => panic!("unexpected {e}"),
            Ok(_) => panic!("accepted {s:?}"),
        };
        assert_eq!(err(ObstacleShape::Circle { center: v(0.0, 0.0), radius: -1.0 }), "radius");
        assert_eq!(err(ObstacleShape::Circle { center: v(f64::NAN, 0.0), radius: 1.0 }), "center.x");
        assert_eq!(
            err(ObstacleShape::Rectangle { center: v(0.0, 0.0), half_extents: v(1.0, 0.0), angle: 0.0 }),
            "half_extents.y"
        );
        assert_eq!(err(ObstacleShape::Polygon { vertices: vec![v(0.0, 0.0), v(1.0, 0.0)] }), "vertices");
        // A bow tie crosses itself.
        assert_eq!(
            err(ObstacleShape::Polygon { vertices: vec![v(0.0, 0.0), v(2.0, 2.0), v(2.0, 0.0), v(0.0, 2.0)] }),
            "vertices"
        );
        assert_eq!(err(ObstacleShape::Polygon { vertices: vec![v(0.0, 0.0), v(1.0, 0.0), v(2.0, 0.0)] }), "vertices");
        assert_eq!(err(ObstacleShape::Polyline { vertices: vec![v(0.0, 0.0), v(0.0, 0.0)] }), "vertices[1]");
    }

    #[test]
    fn the_index_finds_what_is_near_and_follows_moves() {
        let mut set = ObstacleSet::new(9.0);
        set.insert(ObstacleId(1), ObstacleShape::Circle { center: v(0.0, 0.0), radius: 1.0 }).unwrap();
        set.insert(ObstacleId(2), ObstacleShape::Circle { center: v(100.0, 0.0), radius: 1.0 }).unwrap();
        let near = |set: &ObstacleSet, p: Vec2| {
            let mut ids = Vec::new();
            set.for_each_near(p, |id, _| ids.push(id.0));
            ids
        };
        assert_eq!(near(&set, v(5.0, 5.0)), vec![1]);
        assert_eq!(near(&set, v(95.0, 0.0)), vec![2]);
        assert!(near(&set, v(50.0, 0.0)).is_empty());
        assert_eq!(
            set.insert(ObstacleId(1), ObstacleShape::Circle { center: v(0.0, 0.0), radius: 1.0 }),
            Err(ObstacleError::DuplicateId(ObstacleId(1)))
        );
        set.translate(ObstacleId(1), v(50.0, 0.0)).unwrap();
        assert!(near(&set, v(5.0, 5.0)).is_empty());
        assert_eq!(near(&set, v(50.0, 3.0)), vec![1]);
        set.remove(ObstacleId(2)).unwrap();
        assert!(near(&set, v(95.0, 0.0)).is_empty());
        assert_eq!(set.remove(ObstacleId(2)), Err(ObstacleError::UnknownId(ObstacleId(2))));
        // A bad reshape leaves the obstacle as it was.
        assert!(set.replace(ObstacleId(1), ObstacleShape::Circle { center: v(0.0, 0.0), radius: 0.0 }).is_err());
        assert_eq!(near(&set, v(50.0, 3.0)), vec![1]);
    }

    #[test]
    fn every_point_within_reach_is_found() {
        // Exhaustive check against a brute-force pass over a field of shapes.
        let mut set = ObstacleSet::new(9.0);
        let mut rng = crate::rng::SplitMix64::new(7);
        let mut shapes = Vec::new();
        for i in 0..60 {
            let c = v(rng.uniform(-100.0, 100.0), rng.uniform(-100.0, 100.0));
            let shape = match i % 3 {
                0 => ObstacleShape::Circle { center: c, radius: rng.uniform(0.5, 5.0) },
                1 => ObstacleShape::Rectangle { center: c, half_extents: v(3.0, 0.5), angle: rng.uniform(-3.0, 3.0) },
                _ => ObstacleShape::Polyline {
                    vertices: vec![c, c + v(rng.uniform(-30.0, 30.0), rng.uniform(-30.0, 30.0))],
                },
            };
            set.insert(ObstacleId(i), shape.clone()).unwrap();
            shapes.push(Compiled::new(&shape).unwrap());
        }
        for _ in 0..5000 {
            let p = v(rng.uniform(-120.0, 120.0), rng.uniform(-120.0, 120.0));
            let mut found = Vec::new();
            set.for_each_near(p, |id, _| found.push(id.0));
            for (i, s) in shapes.iter().enumerate() {
                if s.distance(p) <= 9.0 {
                    assert!(found.contains(&(i as u64)), "obstacle {i} missed from {p:?}");
                }
            }
        }
    }

    #[test]
    fn the_largest_id_cannot_use_the_numbering_up() {
        let mut set = ObstacleSet::new(9.0);
        let c = ObstacleShape::Circle { center: Vec2::new(0.0, 0.0), radius: 1.0 };
        assert!(matches!(set.insert(ObstacleId(u64::MAX), c.clone()), Err(ObstacleError::Invalid { .. })));
        set.insert(ObstacleId(MAX_OBSTACLE_ID), c.clone()).unwrap();
        assert_eq!(set.next_free_id(), ObstacleId(1));
        set.insert(ObstacleId(1), c.clone()).unwrap();
        set.insert(ObstacleId(3), c.clone()).unwrap();
        assert_eq!(set.next_free_id(), ObstacleId(2));
        set.insert(set.next_free_id(), c.clone()).unwrap();
        assert_eq!(set.next_free_id(), ObstacleId(4));
    }
}

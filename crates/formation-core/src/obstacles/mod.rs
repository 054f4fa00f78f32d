//! Obstacles: their shapes, closest-point queries through parry, and a
//! uniform-grid index so that a vehicle only looks at the obstacles near it.
//!
//! Vehicles never see this set as a map. The world asks it for the obstacles
//! within reach of a handle point and then for each one's closest point,
//! which is all the paper's vehicles know.
mod geometry;
mod index;
mod validation;

use thiserror::Error;

use crate::geometry::Vec2;

pub use index::ObstacleSet;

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
    Circle {
        /// Its centre.
        center: Vec2,
        /// Its radius, units.
        radius: f64,
    },
    /// A rectangle centred at `center`, with half side lengths
    /// `half_extents`, turned by `angle` radians counter-clockwise.
    Rectangle {
        /// Its centre.
        center: Vec2,
        /// Half its width and height, units.
        half_extents: Vec2,
        /// Its turn, rad, counter-clockwise.
        angle: f64,
    },
    /// A closed, simple polygon, convex or not, in either winding.
    Polygon {
        /// Its corners, in order (at most `MAX_VERTICES`).
        vertices: Vec<Vec2>,
    },
    /// An open polyline: a wall of zero thickness.
    Polyline {
        /// Its points, in order (at most `MAX_VERTICES`).
        vertices: Vec<Vec2>,
    },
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
    /// A shape with a value that breaks a rule.
    #[error("{field}: {message}")]
    Invalid {
        /// The dotted path of the field at fault.
        field: String,
        /// What is wrong with it.
        message: String,
    },
    /// An obstacle with this id is there already.
    #[error("obstacle {0} already exists")]
    DuplicateId(ObstacleId),
    /// No obstacle has this id.
    #[error("no obstacle with id {0}")]
    UnknownId(ObstacleId),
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
    use super::geometry::{closest_on_segments, Compiled, Geometry, Segments};
    use super::*;
    use crate::geometry::{from_parry, to_parry};
    use parry2d_f64::query::PointQuery;
    use parry2d_f64::shape::Polyline;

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

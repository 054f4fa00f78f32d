//! Read-only views of the world's arrays, as the types callers know.

use crate::forces::ForceBreakdown;
use crate::geometry::Vec2;
use crate::kinematics::{ForceArrays, Kinematics};
use crate::vehicle::VehicleState;

/// The forces of the last step, read from the world's arrays.
#[derive(Clone, Copy)]
pub struct Forces<'a> {
    pub(super) f: &'a ForceArrays,
}

impl<'a> Forces<'a> {
    /// How many vehicles.
    pub fn len(&self) -> usize {
        self.f.force.len()
    }
    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.f.force.is_empty()
    }
    /// Vehicle `i`'s forces; panics when there is no vehicle `i`.
    pub fn get(&self, i: usize) -> ForceBreakdown {
        let f = self.f;
        ForceBreakdown {
            leader: Vec2::new(f.leader_x[i], f.leader_y[i]),
            neighbours: Vec2::new(f.neighbours_x[i], f.neighbours_y[i]),
            obstacles: Vec2::new(f.obstacles_x[i], f.obstacles_y[i]),
            obstacles_rotated: Vec2::new(f.rotated_x[i], f.rotated_y[i]),
            vehicles: Vec2::new(f.vehicles_x[i], f.vehicles_y[i]),
            damping: Vec2::new(f.damping_x[i], f.damping_y[i]),
            control: Vec2::new(f.control_x[i], f.control_y[i]),
            force: f.force[i],
            torque: f.torque[i],
            obstacles_sensed: f.sensed[i],
        }
    }
    /// Every vehicle's control `u`, as its `x` and `y` components: what a
    /// loop over all of them reads without building each breakdown.
    pub fn controls(&self) -> (&'a [f64], &'a [f64]) {
        (&self.f.control_x, &self.f.control_y)
    }
    /// Each vehicle's forces, in vehicle order.
    pub fn iter(&self) -> impl ExactSizeIterator<Item = ForceBreakdown> + 'a {
        let me = *self;
        (0..me.len()).map(move |i| me.get(i))
    }
    /// Each vehicle's forces, collected.
    pub fn to_vec(&self) -> Vec<ForceBreakdown> {
        self.iter().collect()
    }
}

/// Every vehicle's state, read from the world's arrays.
#[derive(Clone, Copy)]
pub struct Vehicles<'a> {
    pub(super) k: &'a Kinematics,
}

impl<'a> Vehicles<'a> {
    /// How many vehicles.
    pub fn len(&self) -> usize {
        self.k.len()
    }
    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.k.len() == 0
    }
    /// Vehicle `i`'s state; panics when there is no vehicle `i`.
    pub fn get(&self, i: usize) -> VehicleState {
        self.k.state(i)
    }
    /// Every vehicle's speed `p`, in vehicle order.
    pub fn speeds(&self) -> &'a [f64] {
        &self.k.speed
    }
    /// Each vehicle's state, in vehicle order.
    pub fn iter(&self) -> VehicleIter<'a> {
        VehicleIter { k: self.k, next: 0 }
    }
    /// Each vehicle's state, collected.
    pub fn to_vec(&self) -> Vec<VehicleState> {
        self.iter().collect()
    }
}

impl<'a> IntoIterator for Vehicles<'a> {
    type Item = VehicleState;
    type IntoIter = VehicleIter<'a>;
    fn into_iter(self) -> Self::IntoIter {
        self.iter()
    }
}

/// The vehicles' states in order.
pub struct VehicleIter<'a> {
    k: &'a Kinematics,
    next: usize,
}

impl Iterator for VehicleIter<'_> {
    type Item = VehicleState;
    fn next(&mut self) -> Option<VehicleState> {
        (self.next < self.k.len()).then(|| {
            self.next += 1;
            self.k.state(self.next - 1)
        })
    }
    fn size_hint(&self) -> (usize, Option<usize>) {
        let left = self.k.len() - self.next;
        (left, Some(left))
    }
}

impl ExactSizeIterator for VehicleIter<'_> {}

/// A point per vehicle (its handle point, or that point's velocity).
#[derive(Clone, Copy)]
pub struct Points<'a> {
    pub(super) x: &'a [f64],
    pub(super) y: &'a [f64],
}

impl<'a> Points<'a> {
    /// How many points.
    pub fn len(&self) -> usize {
        self.x.len()
    }
    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }
    /// Vehicle `i`'s point; panics when there is no vehicle `i`.
    pub fn get(&self, i: usize) -> Vec2 {
        Vec2::new(self.x[i], self.y[i])
    }
    /// Each point, in vehicle order.
    pub fn iter(&self) -> PointIter<'a> {
        self.x.iter().zip(self.y.iter()).map(|(x, y)| Vec2::new(*x, *y))
    }
    /// Each point, collected.
    pub fn to_vec(&self) -> Vec<Vec2> {
        self.iter().collect()
    }
}

impl<'a> IntoIterator for Points<'a> {
    type Item = Vec2;
    type IntoIter = PointIter<'a>;
    fn into_iter(self) -> Self::IntoIter {
        self.iter()
    }
}

/// The points of [`Points`] in order.
pub type PointIter<'a> = std::iter::Map<
    std::iter::Zip<std::slice::Iter<'a, f64>, std::slice::Iter<'a, f64>>,
    fn((&'a f64, &'a f64)) -> Vec2,
>;

//! How many bytes a world holds on the heap: what a copy of it costs, for
//! callers that keep copies within a budget. It counts what the arrays,
//! lists and tables have reserved; the parts it cannot see into (parry's
//! compiled polygons) are estimated from their vertex counts.

use std::collections::BTreeMap;
use std::hash::Hash;
use std::mem::size_of;

use rustc_hash::{FxHashMap, FxHashSet};

use super::World;
use crate::formation::Formation;
use crate::kinematics::{ForceArrays, Kinematics};
use crate::leader::{LeaderMode, VirtualLeader};
use crate::obstacles::ObstacleShape;

/// What a compiled polygon's index costs per vertex beyond the vertex itself
/// (parry's segments, their bounding-volume tree), measured once.
const COMPILED_PER_VERTEX: usize = 96;

pub(crate) fn vec<T>(v: &Vec<T>) -> usize {
    v.capacity() * size_of::<T>()
}

/// A hash table's slots and their control bytes.
fn set<T: Hash + Eq>(s: &FxHashSet<T>) -> usize {
    s.capacity() * (size_of::<T>() + 1)
}

fn map<K: Hash + Eq, V>(m: &FxHashMap<K, V>) -> usize {
    m.capacity() * (size_of::<(K, V)>() + 1)
}

/// A B-tree's entries and about a node's slack for each eleven.
fn tree<K, V>(m: &BTreeMap<K, V>) -> usize {
    m.len() * size_of::<(K, V)>() * 3 / 2
}

impl Kinematics {
    fn heap_bytes(&self) -> usize {
        [&self.x, &self.y, &self.theta, &self.speed, &self.omega, &self.cos, &self.sin, &self.hx, &self.hy]
            .into_iter()
            .chain([&self.hvx, &self.hvy])
            .map(vec)
            .sum()
    }
}

impl ForceArrays {
    fn heap_bytes(&self) -> usize {
        let arrays = [
            &self.leader_x,
            &self.leader_y,
            &self.neighbours_x,
            &self.neighbours_y,
            &self.obstacles_x,
            &self.obstacles_y,
            &self.rotated_x,
            &self.rotated_y,
            &self.vehicles_x,
            &self.vehicles_y,
            &self.damping_x,
            &self.damping_y,
            &self.control_x,
            &self.control_y,
            &self.force,
            &self.torque,
        ];
        arrays.into_iter().map(vec).sum::<usize>() + vec(&self.sensed)
    }
}

impl Formation {
    pub(crate) fn heap_bytes(&self) -> usize {
        let links: usize = self.spec().vehicles.iter().map(|v| size_of_val(v) + vec(&v.neighbours)).sum();
        links
            + vec(&self.start)
            + vec(&self.neighbour)
            + vec(&self.neighbour_offset)
            + vec(&self.leader_offset)
            + size_of_val(self.shape())
    }
}

pub(crate) fn shape(s: &ObstacleShape) -> usize {
    match s {
        ObstacleShape::Polygon { vertices } | ObstacleShape::Polyline { vertices } => {
            vec(vertices) + vertices.len() * (size_of::<crate::Vec2>() + COMPILED_PER_VERTEX)
        }
        _ => 0,
    }
}

fn leader(l: &VirtualLeader) -> usize {
    match l.mode() {
        LeaderMode::Path { waypoints, .. } => vec(waypoints),
        _ => 0,
    }
}

pub(crate) fn hash_map<K: Hash + Eq, V>(m: &FxHashMap<K, V>) -> usize {
    map(m)
}

pub(crate) fn btree<K, V>(m: &BTreeMap<K, V>) -> usize {
    tree(m)
}

impl World {
    /// About how many bytes this world holds on the heap (its arrays,
    /// lists, obstacle index and formation): what one more copy of it
    /// costs. Within a fifth of what the allocator hands out for a copy, for
    /// worlds of any size (the core's tests hold it to that).
    pub fn heap_bytes(&self) -> usize {
        let per_vehicle = self.now.heap_bytes()
            + self.next.heap_bytes()
            + self.forces.heap_bytes()
            + vec(&self.status)
            + [&self.lead_dx, &self.lead_dy, &self.ob_x, &self.ob_y, &self.clearance, &self.error, &self.vv_x]
                .into_iter()
                .chain([&self.vv_y])
                .map(vec)
                .sum::<usize>()
            + vec(&self.lead_on)
            + vec(&self.ok)
            + vec(&self.ob_sensed)
            + vec(&self.centres)
            + vec(&self.handed_back);
        let contacts = set(&self.vv_active)
            + set(&self.vo_active)
            + set(&self.vv_next)
            + set(&self.vo_next)
            + vec(&self.vv_touching)
            + vec(&self.events)
            + self.contact_tracker.heap_bytes()
            + self.neighbours.heap_bytes();
        let imperfect = self.links.as_ref().map_or(0, |l| size_of::<crate::imperfect::links::Links>() + l.heap_bytes())
            + vec(&self.failures.now)
            + vec(&self.failures.silent)
            + vec(&self.failures.schedule);
        per_vehicle
            + contacts
            + imperfect
            + self.formation.heap_bytes()
            + self.obstacles.heap_bytes()
            + leader(&self.leader)
    }
}

//! The uniform grid that finds the obstacles near a point.

use std::collections::BTreeMap;

use rustc_hash::FxHashMap;

use crate::geometry::Vec2;

use super::geometry::Compiled;
use super::validation::invalid;
use super::{translated, ObstacleError, ObstacleId, ObstacleShape, MAX_OBSTACLE_ID};

type CellKey = (i32, i32);

/// Obstacles whose registration would cover more cells than this are kept in
/// a list that every query checks, so one huge obstacle cannot flood the grid.
const MAX_CELLS_PER_OBSTACLE: usize = 16_384;

#[derive(Clone)]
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
#[derive(Clone)]
pub struct ObstacleSet {
    slots: Vec<Option<Entry>>,
    free: Vec<u32>,
    by_id: BTreeMap<ObstacleId, u32>,
    grid: FxHashMap<CellKey, Vec<u32>>,
    large: Vec<u32>,
    cell_size: f64,
    reach: f64,
    /// How many times an obstacle was added, changed or removed.
    changes: u64,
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
            changes: 0,
        }
    }

    /// How many times an obstacle was added, changed or removed since the
    /// set was made: a reader that saw the same number saw the same
    /// obstacles.
    pub fn changes(&self) -> u64 {
        self.changes
    }

    /// Counts changes on from past `after`: the set stands in for one
    /// that had counted that far, and readers tell sets apart by the count.
    pub(crate) fn count_on_from(&mut self, after: u64) {
        self.changes = self.changes.max(after) + 1;
    }

    /// How many obstacles there are.
    pub fn len(&self) -> usize {
        self.by_id.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.by_id.is_empty()
    }

    /// How far from a point a query finds obstacles (the sensing range
    /// and the body's clearance, beyond the handle distance).
    pub fn reach(&self) -> f64 {
        self.reach
    }

    /// Every obstacle, in id order.
    pub fn iter(&self) -> impl Iterator<Item = (ObstacleId, &ObstacleShape)> + '_ {
        self.by_id.iter().map(|(id, &slot)| (*id, &self.entry(slot).shape))
    }

    /// The shape of obstacle `id`, if there is one.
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

    /// Adds obstacle `id`.
    ///
    /// # Errors
    ///
    /// [`ObstacleError::Invalid`] for a shape that is not valid or an id
    /// above [`MAX_OBSTACLE_ID`](super::MAX_OBSTACLE_ID),
    /// [`ObstacleError::DuplicateId`] when `id` is taken; nothing changes.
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
        self.changes += 1;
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
        self.changes += 1;
        Ok(())
    }

    /// Moves an obstacle by `delta`, keeping its shape.
    pub fn translate(&mut self, id: ObstacleId, delta: Vec2) -> Result<(), ObstacleError> {
        let shape = self.get(id).ok_or(ObstacleError::UnknownId(id))?.clone();
        self.replace(id, translated(shape, delta))
    }

    /// Removes obstacle `id` and returns its shape.
    ///
    /// # Errors
    ///
    /// [`ObstacleError::UnknownId`] when there is no such obstacle.
    pub fn remove(&mut self, id: ObstacleId) -> Result<ObstacleShape, ObstacleError> {
        let slot = self.by_id.remove(&id).ok_or(ObstacleError::UnknownId(id))?;
        self.unregister(slot);
        let entry = self.slots[slot as usize].take().expect("slot of a live id");
        self.free.push(slot);
        self.changes += 1;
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

impl ObstacleSet {
    /// What the set holds on the heap, for `World::heap_bytes`.
    pub(crate) fn heap_bytes(&self) -> usize {
        use crate::world::size::{btree, hash_map, shape, vec};
        let entries: usize = self.slots.iter().flatten().map(|e| shape(&e.shape) * 2 + vec(&e.cells)).sum();
        let cells: usize = self.grid.values().map(vec).sum();
        vec(&self.slots)
            + entries
            + vec(&self.free)
            + btree(&self.by_id)
            + hash_map(&self.grid)
            + cells
            + vec(&self.large)
    }
}

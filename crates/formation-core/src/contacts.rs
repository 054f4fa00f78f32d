//! Vehicle-vehicle contact detection. A grid (the vehicles sorted by cell,
//! then swept row by row) finds the pairs within a body diameter plus a
//! skin, and that candidate list is reused until some vehicle has moved half
//! the skin (a Verlet list), so most steps only re-check a few pairs. The
//! cost grows with the number of vehicles, never with its square, and the
//! result is exact.

use super::geometry::Vec2;

/// One vehicle as the grid stores it: contiguous, so a cell's vehicles are
/// one run of memory.
#[derive(Clone, Copy, Default)]
struct Entry {
    p: Vec2,
    key: i64,
    index: u32,
}

/// Cells are clamped to this many either side of the origin, so that keys
/// and their neighbours' keys never overflow. Clamping keeps cells that
/// touch touching, so the search stays exact; cells beyond merely merge.
const CELL_LIMIT: f64 = (1u64 << 30) as f64;

/// The key of the cell (`cx`, `cy`): row by row, so the cell to the right
/// is `key + 1` and the row above starts near `key + ROW`.
const ROW: i64 = 1 << 32;

/// Reused buffers for finding overlapping body discs: the vehicles sorted
/// by cell, swept row by row (every read in order, so large worlds stay in
/// the cache's stride).
#[derive(Clone, Default)]
pub struct ContactGrid {
    /// The vehicles in the last call's cell order: after they have moved a
    /// little, most are already in place for the next sort.
    order: Vec<u32>,
    entries: Vec<Entry>,
    /// Each cell's key and its first entry, and a sentinel after the last.
    runs: Vec<(i64, u32)>,
}

impl ContactGrid {
    /// Calls `pair(i, j)` with `i < j` for every two discs of `radius`
    /// around `centres` that overlap, in an order that depends only on the
    /// centres.
    pub fn overlapping_pairs(&mut self, centres: &[Vec2], radius: f64, mut pair: impl FnMut(usize, usize)) {
        let n = centres.len();
        if n < 2 || !(radius > 0.0) {
            return;
        }
        let size = 2.0 * radius;
        let inv = 1.0 / size;
        let limit2 = size * size;
        let cell = |v: f64| (v * inv).floor().clamp(-CELL_LIMIT, CELL_LIMIT) as i64;
        let key = |p: &Vec2| cell(p.y) * ROW + cell(p.x) + ROW / 2;
        if self.order.len() != n {
            self.order.clear();
            self.order.extend(0..n as u32);
        }
        self.entries.clear();
        self.entries.extend(self.order.iter().map(|&i| {
            let p = centres[i as usize];
            Entry { p, key: key(&p), index: i }
        }));
        self.entries.sort_unstable_by_key(|e| (e.key, e.index));
        self.order.clear();
        self.order.extend(self.entries.iter().map(|e| e.index));
        self.runs.clear();
        for (k, e) in self.entries.iter().enumerate() {
            if self.runs.last().is_none_or(|r| r.0 != e.key) {
                self.runs.push((e.key, k as u32));
            }
        }
        self.runs.push((i64::MAX, n as u32));

        let entries = &self.entries;
        let runs = &self.runs;
        let cell_of = |r: usize| &entries[runs[r].1 as usize..runs[r + 1].1 as usize];
        let mut across = |a: &[Entry], b: &[Entry]| {
            for e in a {
                for f in b {
                    if (e.p - f.p).norm_squared() < limit2 {
                        pair(e.index.min(f.index) as usize, e.index.max(f.index) as usize);
                    }
                }
            }
        };
        // Each cell with itself, the cell to its right and the three above:
        // every two touching cells are visited from exactly one side.
        let mut up = 0;
        for r in 0..runs.len() - 1 {
            let k = runs[r].0;
            let here = cell_of(r);
            for (m, e) in here.iter().enumerate() {
                across(std::slice::from_ref(e), &here[m + 1..]);
            }
            if runs[r + 1].0 == k + 1 {
                across(here, cell_of(r + 1));
            }
            let (lo, hi) = (k + ROW - 1, k + ROW + 1);
            while runs[up].0 < lo {
                up += 1;
            }
            let mut u = up;
            while runs[u].0 <= hi {
                across(here, cell_of(u));
                u += 1;
            }
        }
    }
}

/// Extra distance, beyond a body diameter, within which pairs are kept as
/// candidates; a vehicle may move half of it before the list is rebuilt.
pub const SKIN: f64 = 1.5;

/// Exact overlapping pairs, step after step, with a reused candidate list.
#[derive(Clone, Default)]
pub struct ContactTracker {
    grid: ContactGrid,
    reference: Vec<Vec2>,
    candidates: Vec<(u32, u32)>,
    radius: f64,
    /// How many times the candidate list was rebuilt (for benchmarks).
    pub rebuilds: u64,
}

impl ContactTracker {
    /// Calls `pair(i, j)`, `i < j`, for every two discs of `radius` around
    /// `centres` that overlap now.
    pub fn overlapping_pairs(&mut self, centres: &[Vec2], radius: f64, mut pair: impl FnMut(usize, usize)) {
        if centres.len() < 2 || !(radius > 0.0) {
            return;
        }
        let half_skin2 = (SKIN / 2.0) * (SKIN / 2.0);
        let stale = radius != self.radius
            || centres.len() != self.reference.len()
            || centres.iter().zip(&self.reference).any(|(p, r)| (p - r).norm_squared() > half_skin2);
        if stale {
            self.rebuilds += 1;
            self.radius = radius;
            self.reference.clear();
            self.reference.extend_from_slice(centres);
            self.candidates.clear();
            let candidates = &mut self.candidates;
            self.grid.overlapping_pairs(centres, radius + SKIN / 2.0, |i, j| candidates.push((i as u32, j as u32)));
            // Ascending pairs, so the order never depends on the hash.
            self.candidates.sort_unstable();
        }
        let limit2 = 4.0 * radius * radius;
        for &(i, j) in &self.candidates {
            if (centres[i as usize] - centres[j as usize]).norm_squared() < limit2 {
                pair(i as usize, j as usize);
            }
        }
    }
}

/// Every two bodies closer than a reach, kept across steps as each
/// vehicle's row of the others in ascending order (a Verlet list in rows):
/// the inter-vehicle push sums a vehicle's row on its own, so
/// its sum has one order whatever the hash and whichever thread runs it,
/// and with the push on the contacts read the same rows rather than a
/// tracker of their own.
#[derive(Clone, Default)]
pub struct NeighbourList {
    grid: ContactGrid,
    reference: Vec<Vec2>,
    reach: f64,
    /// Row `i` is `others[row_start[i]..row_start[i + 1]]`.
    row_start: Vec<u32>,
    others: Vec<u32>,
    /// Scratch for a rebuild: the grid's pairs, each row's fill cursor
    /// and the rows before they are sorted.
    pairs: Vec<(u32, u32)>,
    cursor: Vec<u32>,
    unsorted: Vec<u32>,
    /// The skin the rows were built with, and the updates since.
    skin: f64,
    age: u32,
    /// How many times the rows were rebuilt (for benchmarks).
    pub rebuilds: u64,
}

/// Rows rebuilt sooner than this many updates apart get a wider skin next
/// time, and rows that lasted longer than `SKIN_NARROW_AFTER` a narrower
/// one (never below [`SKIN`], never above twice the reach): fast crowds
/// rebuild less often, slow ones check fewer candidates. The skin changes
/// which candidates a row holds, never which pairs are in reach, so no
/// result depends on it.
const SKIN_WIDEN_BEFORE: u32 = 8;
const SKIN_NARROW_AFTER: u32 = 64;

impl NeighbourList {
    /// Brings the rows up to date for `centres`: afterwards every two
    /// centres closer than `reach` are in each other's rows (with others up
    /// to a skin farther). Rebuilt only when some centre has moved half the
    /// skin since the last rebuild, or `reach` or the count changed.
    pub fn update(&mut self, centres: &[Vec2], reach: f64) {
        let half_skin2 = (self.skin / 2.0) * (self.skin / 2.0);
        self.age = self.age.saturating_add(1);
        let stale = reach != self.reach
            || centres.len() != self.reference.len()
            || centres.iter().zip(&self.reference).any(|(p, r)| (p - r).norm_squared() > half_skin2);
        if !stale {
            return;
        }
        let widest = (2.0 * reach).max(SKIN);
        self.skin = if self.rebuilds == 0 || reach != self.reach {
            SKIN
        } else if self.age < SKIN_WIDEN_BEFORE {
            (self.skin * 1.5).min(widest)
        } else if self.age > SKIN_NARROW_AFTER {
            (self.skin / 1.5).max(SKIN)
        } else {
            self.skin
        };
        self.age = 0;
        self.rebuilds += 1;
        self.reach = reach;
        self.reference.clear();
        self.reference.extend_from_slice(centres);
        let n = centres.len();
        self.pairs.clear();
        if reach > 0.0 {
            let pairs = &mut self.pairs;
            self.grid.overlapping_pairs(centres, (reach + self.skin) / 2.0, |i, j| pairs.push((i as u32, j as u32)));
        }
        // Rows by two counting sorts: first each pair into both its ends'
        // rows in the grid's order, then, reading those rows in ascending
        // order, each entry into its partner's row, which so fills
        // ascending. (The rows are symmetric: whoever is in row `b` has `b`
        // in its own row.)
        self.row_start.clear();
        self.row_start.resize(n + 1, 0);
        for &(i, j) in &self.pairs {
            self.row_start[i as usize + 1] += 1;
            self.row_start[j as usize + 1] += 1;
        }
        for i in 0..n {
            self.row_start[i + 1] += self.row_start[i];
        }
        let fill = |cursor: &mut Vec<u32>, row_start: &[u32]| {
            cursor.clear();
            cursor.extend_from_slice(&row_start[..n]);
        };
        fill(&mut self.cursor, &self.row_start);
        self.unsorted.clear();
        self.unsorted.resize(2 * self.pairs.len(), 0);
        for &(i, j) in &self.pairs {
            for (a, b) in [(i, j), (j, i)] {
                let slot = &mut self.cursor[a as usize];
                self.unsorted[*slot as usize] = b;
                *slot += 1;
            }
        }
        fill(&mut self.cursor, &self.row_start);
        self.others.clear();
        self.others.resize(2 * self.pairs.len(), 0);
        for b in 0..n {
            for &a in &self.unsorted[self.row_start[b] as usize..self.row_start[b + 1] as usize] {
                let slot = &mut self.cursor[a as usize];
                self.others[*slot as usize] = b as u32;
                *slot += 1;
            }
        }
    }

    /// The vehicles that may lie within the reach of vehicle `i`, ascending
    /// (as of the last [`update`](Self::update)).
    #[inline]
    pub fn row(&self, i: usize) -> &[u32] {
        &self.others[self.row_start[i] as usize..self.row_start[i + 1] as usize]
    }
}

// What each structure holds on the heap, for `World::heap_bytes`.
impl ContactGrid {
    pub(crate) fn heap_bytes(&self) -> usize {
        crate::world::size::vec(&self.order)
            + crate::world::size::vec(&self.entries)
            + crate::world::size::vec(&self.runs)
    }
}

impl ContactTracker {
    pub(crate) fn heap_bytes(&self) -> usize {
        self.grid.heap_bytes() + crate::world::size::vec(&self.reference) + crate::world::size::vec(&self.candidates)
    }
}

impl NeighbourList {
    pub(crate) fn heap_bytes(&self) -> usize {
        self.grid.heap_bytes()
            + crate::world::size::vec(&self.reference)
            + crate::world::size::vec(&self.row_start)
            + crate::world::size::vec(&self.others)
            + crate::world::size::vec(&self.pairs)
            + crate::world::size::vec(&self.cursor)
            + crate::world::size::vec(&self.unsorted)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    /// Every pair `i < j` of `pts` closer than `dist`, by brute force.
    fn pairs_closer_than(pts: &[Vec2], dist: f64) -> Vec<(usize, usize)> {
        let mut want = Vec::new();
        for i in 0..pts.len() {
            for j in i + 1..pts.len() {
                if (pts[i] - pts[j]).norm() < dist {
                    want.push((i, j));
                }
            }
        }
        want
    }

    #[test]
    fn finds_exactly_the_pairs_brute_force_finds() {
        for (seed, spread) in [(3, 40.0), (4, 10.0), (5, 200.0)] {
            let mut rng = SplitMix64::new(seed);
            let pts: Vec<Vec2> =
                (0..800).map(|_| Vec2::new(rng.uniform(-spread, spread), rng.uniform(-spread, spread))).collect();
            let mut grid = ContactGrid::default();
            let mut found = Vec::new();
            grid.overlapping_pairs(&pts, 0.5, |i, j| found.push((i, j)));
            let want = pairs_closer_than(&pts, 1.0);
            found.sort();
            assert!(!want.is_empty());
            assert_eq!(found, want, "seed {seed}");
        }
    }

    #[test]
    fn stays_exact_beyond_the_clamped_cells() {
        // Far beyond `CELL_LIMIT` cells every centre falls in one edge cell
        // (or a row or column of them): slower, still exact.
        let mut rng = SplitMix64::new(8);
        for corner in [Vec2::new(5e9, -5e9), Vec2::new(-3e9, 2e3), Vec2::new(0.0, 4e9)] {
            let pts: Vec<Vec2> =
                (0..300).map(|_| corner + Vec2::new(rng.uniform(-8.0, 8.0), rng.uniform(-8.0, 8.0))).collect();
            let mut found = Vec::new();
            ContactGrid::default().overlapping_pairs(&pts, 0.5, |i, j| found.push((i, j)));
            found.sort();
            let want = pairs_closer_than(&pts, 1.0);
            assert!(!want.is_empty());
            assert_eq!(found, want, "around {corner:?}");
        }
    }

    #[test]
    fn the_tracker_stays_exact_as_points_move() {
        let mut rng = SplitMix64::new(9);
        let mut pts: Vec<Vec2> =
            (0..400).map(|_| Vec2::new(rng.uniform(-15.0, 15.0), rng.uniform(-15.0, 15.0))).collect();
        let mut tracker = ContactTracker::default();
        for step in 0..200 {
            for p in &mut pts {
                *p += Vec2::new(rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2));
            }
            let mut found = Vec::new();
            tracker.overlapping_pairs(&pts, 0.5, |i, j| found.push((i, j)));
            found.sort();
            assert_eq!(found, pairs_closer_than(&pts, 1.0), "step {step}");
        }
        assert!(tracker.rebuilds > 10 && tracker.rebuilds < 200, "{}", tracker.rebuilds);
    }

    #[test]
    fn neighbour_rows_hold_every_pair_in_reach_as_points_move() {
        let mut rng = SplitMix64::new(11);
        let mut pts: Vec<Vec2> =
            (0..300).map(|_| Vec2::new(rng.uniform(-20.0, 20.0), rng.uniform(-20.0, 20.0))).collect();
        let mut list = NeighbourList::default();
        let reach = 4.0;
        for step in 0..150 {
            for p in &mut pts {
                *p += Vec2::new(rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2));
            }
            list.update(&pts, reach);
            for i in 0..pts.len() {
                let row = list.row(i);
                assert!(row.windows(2).all(|w| w[0] < w[1]), "row {i} ascending");
                assert!(!row.contains(&(i as u32)));
                for &j in row {
                    assert!(list.row(j as usize).contains(&(i as u32)), "rows are symmetric");
                }
            }
            for (i, j) in pairs_closer_than(&pts, reach) {
                assert!(list.row(i).contains(&(j as u32)), "step {step}: {j} missing from row {i}");
            }
        }
        assert!(list.rebuilds > 5 && list.rebuilds < 150, "{}", list.rebuilds);
    }
}

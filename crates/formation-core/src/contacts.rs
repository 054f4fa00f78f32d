//! Vehicle-vehicle contact detection. A spatial hash (a counting sort of the
//! vehicles into hashed cells) finds the pairs within a body diameter plus a
//! skin, and that candidate list is reused until some vehicle has moved half
//! the skin (a Verlet list), so most steps only re-check a few pairs. The
//! cost grows with the number of vehicles, never with its square, and the
//! result is exact.

use super::geometry::Vec2;

/// One vehicle as the grid stores it: contiguous, so a bucket scan reads
/// one run of memory.
#[derive(Clone, Copy, Default)]
struct Entry {
    p: Vec2,
    cell: (i32, i32),
    index: u32,
}

/// Reused buffers for finding overlapping body discs.
#[derive(Default)]
pub struct ContactGrid {
    bucket_start: Vec<u32>,
    bucket_of: Vec<u32>,
    /// One bit per bucket: set when some vehicle hashes there. Small enough
    /// to stay in cache, it spares most lookups of empty neighbour cells.
    occupied: Vec<u64>,
    entries: Vec<Entry>,
}

#[inline(always)]
fn hash(c: (i32, i32), mask: usize) -> usize {
    let h = (c.0 as u32 as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (c.1 as u32 as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    ((h ^ (h >> 32)) as usize) & mask
}

/// The neighbouring cells visited from each cell; with the cell itself,
/// every pair of touching cells is visited from exactly one side.
const FORWARD: [(i32, i32); 4] = [(1, -1), (1, 0), (1, 1), (0, 1)];

impl ContactGrid {
    /// Calls `pair(i, j)` with `i < j` for every two discs of `radius`
    /// around `centres` that overlap, in a deterministic order.
    pub fn overlapping_pairs(&mut self, centres: &[Vec2], radius: f64, mut pair: impl FnMut(usize, usize)) {
        let n = centres.len();
        if n < 2 || !(radius > 0.0) {
            return;
        }
        let size = 2.0 * radius;
        let inv = 1.0 / size;
        let limit2 = size * size;
        let buckets = (4 * n).next_power_of_two();
        let mask = buckets - 1;
        self.bucket_of.clear();
        self.bucket_start.clear();
        self.bucket_start.resize(buckets + 1, 0);
        let clamp = |v: f64| (v * inv).floor().clamp(i32::MIN as f64, i32::MAX as f64) as i32;
        for p in centres {
            let b = hash((clamp(p.x), clamp(p.y)), mask);
            self.bucket_of.push(b as u32);
            self.bucket_start[b + 1] += 1;
        }
        self.occupied.clear();
        self.occupied.resize(buckets.div_ceil(64), 0);
        for &b in &self.bucket_of {
            self.occupied[b as usize >> 6] |= 1 << (b & 63);
        }
        for b in 0..buckets {
            self.bucket_start[b + 1] += self.bucket_start[b];
        }
        self.entries.clear();
        self.entries.resize(n, Entry::default());
        // Reuse bucket_of as the fill cursor once each vehicle is placed.
        for (i, p) in centres.iter().enumerate() {
            let b = self.bucket_of[i] as usize;
            let slot = self.bucket_start[b] as usize;
            self.bucket_start[b] += 1;
            self.entries[slot] = Entry { p: *p, cell: (clamp(p.x), clamp(p.y)), index: i as u32 };
        }
        // The fill moved every start to the next bucket's start; shift back.
        for b in (1..=buckets).rev() {
            self.bucket_start[b] = self.bucket_start[b - 1];
        }
        self.bucket_start[0] = 0;

        let close = |a: &Entry, b: &Entry| (a.p - b.p).norm_squared() < limit2;
        let emit = |a: &Entry, b: &Entry, pair: &mut dyn FnMut(usize, usize)| {
            let (i, j) = (a.index.min(b.index), a.index.max(b.index));
            pair(i as usize, j as usize);
        };
        for k in 0..n {
            let e = self.entries[k];
            let b = hash(e.cell, mask);
            let end = self.bucket_start[b + 1] as usize;
            for f in &self.entries[k + 1..end] {
                if f.cell == e.cell && close(&e, f) {
                    emit(&e, f, &mut pair);
                }
            }
            for (dx, dy) in FORWARD {
                let c = (e.cell.0.wrapping_add(dx), e.cell.1.wrapping_add(dy));
                let nb = hash(c, mask);
                if self.occupied[nb >> 6] & (1 << (nb & 63)) == 0 {
                    continue;
                }
                let (s, t) = (self.bucket_start[nb] as usize, self.bucket_start[nb + 1] as usize);
                for f in &self.entries[s..t] {
                    if f.cell == c && close(&e, f) {
                        emit(&e, f, &mut pair);
                    }
                }
            }
        }
    }
}

/// Extra distance, beyond a body diameter, within which pairs are kept as
/// candidates; a vehicle may move half of it before the list is rebuilt.
pub const SKIN: f64 = 1.5;

/// Exact overlapping pairs, step after step, with a reused candidate list.
#[derive(Default)]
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    #[test]
    fn finds_exactly_the_pairs_brute_force_finds() {
        for (seed, spread) in [(3, 40.0), (4, 10.0), (5, 200.0)] {
            let mut rng = SplitMix64::new(seed);
            let pts: Vec<Vec2> =
                (0..800).map(|_| Vec2::new(rng.uniform(-spread, spread), rng.uniform(-spread, spread))).collect();
            let mut grid = ContactGrid::default();
            let mut found = Vec::new();
            grid.overlapping_pairs(&pts, 0.5, |i, j| found.push((i, j)));
            let mut want = Vec::new();
            for i in 0..pts.len() {
                for j in i + 1..pts.len() {
                    if (pts[i] - pts[j]).norm() < 1.0 {
                        want.push((i, j));
                    }
                }
            }
            found.sort();
            assert!(!want.is_empty());
            assert_eq!(found, want, "seed {seed}");
        }
    }

    #[test]
    fn the_tracker_stays_exact_as_points_move() {
        let mut rng = SplitMix64::new(9);
        let mut pts: Vec<Vec2> = (0..400).map(|_| Vec2::new(rng.uniform(-15.0, 15.0), rng.uniform(-15.0, 15.0))).collect();
        let mut tracker = ContactTracker::default();
        for step in 0..200 {
            for p in &mut pts {
                *p += Vec2::new(rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2));
            }
            let mut found = Vec::new();
            tracker.overlapping_pairs(&pts, 0.5, |i, j| found.push((i, j)));
            found.sort();
            let mut want = Vec::new();
            for i in 0..pts.len() {
                for j in i + 1..pts.len() {
                    if (pts[i] - pts[j]).norm() < 1.0 {
                        want.push((i, j));
                    }
                }
            }
            assert_eq!(found, want, "step {step}");
        }
        assert!(tracker.rebuilds > 10 && tracker.rebuilds < 200, "{}", tracker.rebuilds);
    }
}

//! Vehicle-vehicle contact detection with a spatial hash: a counting sort of
//! the vehicles into hashed cells the size of a body diameter, so the cost
//! grows with the number of vehicles, not with its square.

use super::geometry::Vec2;

/// Reused buffers for finding overlapping body discs.
#[derive(Default)]
pub struct ContactGrid {
    cell: Vec<(i64, i64)>,
    bucket_start: Vec<u32>,
    sorted: Vec<u32>,
    bucket_of: Vec<u32>,
}

#[inline(always)]
fn hash(c: (i64, i64), mask: usize) -> usize {
    let h = (c.0 as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (c.1 as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    ((h ^ (h >> 29)) as usize) & mask
}

impl ContactGrid {
    /// Calls `pair(i, j)` with `i < j` for every two discs of `radius`
    /// around `centres` that overlap, in a deterministic order.
    pub fn overlapping_pairs(&mut self, centres: &[Vec2], radius: f64, mut pair: impl FnMut(usize, usize)) {
        let n = centres.len();
        if n < 2 || !(radius > 0.0) {
            return;
        }
        let size = 2.0 * radius;
        let limit2 = size * size;
        let buckets = (2 * n).next_power_of_two();
        let mask = buckets - 1;
        self.cell.clear();
        self.bucket_of.clear();
        self.bucket_start.clear();
        self.bucket_start.resize(buckets + 1, 0);
        for p in centres {
            let c = ((p.x / size).floor() as i64, (p.y / size).floor() as i64);
            let b = hash(c, mask);
            self.cell.push(c);
            self.bucket_of.push(b as u32);
            self.bucket_start[b + 1] += 1;
        }
        for b in 0..buckets {
            self.bucket_start[b + 1] += self.bucket_start[b];
        }
        self.sorted.clear();
        self.sorted.resize(n, 0);
        {
            // Fill in index order so each bucket lists its vehicles ascending.
            let mut next: Vec<u32> = self.bucket_start[..buckets].to_vec();
            for (i, &b) in self.bucket_of.iter().enumerate() {
                self.sorted[next[b as usize] as usize] = i as u32;
                next[b as usize] += 1;
            }
        }
        for i in 0..n {
            let (cx, cy) = self.cell[i];
            let pi = centres[i];
            for dx in -1..=1 {
                for dy in -1..=1 {
                    let c = (cx + dx, cy + dy);
                    let b = hash(c, mask);
                    let (s, e) = (self.bucket_start[b] as usize, self.bucket_start[b + 1] as usize);
                    for &j in &self.sorted[s..e] {
                        let j = j as usize;
                        if j > i && self.cell[j] == c && (centres[j] - pi).norm_squared() < limit2 {
                            pair(i, j);
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::rng::SplitMix64;

    #[test]
    fn finds_exactly_the_pairs_brute_force_finds() {
        let mut rng = SplitMix64::new(3);
        let pts: Vec<Vec2> = (0..800).map(|_| Vec2::new(rng.uniform(-40.0, 40.0), rng.uniform(-40.0, 40.0))).collect();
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
        assert_eq!(found, want);
    }
}

//! Formations: who follows whom at which offset, their validation (including
//! a least-squares check that the offsets describe one shape), and generators
//! for the usual shapes and the paper's triangle.

use std::collections::VecDeque;
use std::f64::consts::{FRAC_1_SQRT_2, TAU};

use thiserror::Error;

use super::geometry::{is_finite, Vec2};
use super::params::MAX_MAGNITUDE;

/// Vehicle `i` wants `h_index - h_i` to equal `offset` (`d_ij0`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NeighbourLink {
    /// The neighbour `j`, by its index in the formation.
    pub index: usize,
    /// The desired `h_j - h_i` (`d_ij0`).
    pub offset: Vec2,
}

/// The links of one vehicle.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct VehicleLinks {
    /// The desired `q_VL - h_i` (`d_iVL0`), or `None` for a vehicle that does
    /// not see the leader.
    pub leader_offset: Option<Vec2>,
    /// The fixed, directed neighbour set `J_i`.
    pub neighbours: Vec<NeighbourLink>,
}

/// A formation as given: links and offsets for every vehicle.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FormationSpec {
    /// Each vehicle's links, in vehicle order.
    pub vehicles: Vec<VehicleLinks>,
    /// Accept offsets that do not describe one consistent shape. The
    /// least-squares shape is then used as the reference for errors.
    pub allow_inconsistent: bool,
}

/// A formation that failed validation.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum FormationError {
    /// No vehicles.
    #[error("formation.vehicles: a formation needs at least one vehicle")]
    Empty,
    /// A value breaks a rule.
    #[error("{field}: {message}")]
    Invalid {
        /// The dotted path of the field at fault.
        field: String,
        /// What is wrong with it.
        message: String,
    },
    /// Vehicles with no chain of links to the leader.
    #[error(
        "formation: {count} vehicle(s) have no chain of links to the leader (first: {first:?}); \
         give them a leader offset or a neighbour that has one"
    )]
    Disconnected {
        /// How many.
        count: usize,
        /// The first of them, by index (at most a few).
        first: Vec<usize>,
    },
    /// Offsets that do not describe one shape.
    #[error(
        "formation: the offsets do not describe one shape (least-squares residual rms {residual_rms:.3e}, \
         max {residual_max:.3e} at {worst}); fix the offsets or set allow_inconsistent"
    )]
    Inconsistent {
        /// The least-squares residual, root mean square.
        residual_rms: f64,
        /// The largest residual.
        residual_max: f64,
        /// Where the largest is.
        worst: String,
    },
}

fn invalid(field: String, message: impl Into<String>) -> FormationError {
    FormationError::Invalid { field, message: message.into() }
}

/// A validated formation in the compact form the step loop reads.
#[derive(Debug, Clone)]
pub struct Formation {
    spec: FormationSpec,
    /// `neighbours[start[i]..start[i+1]]` are vehicle `i`'s links.
    pub(crate) start: Vec<u32>,
    pub(crate) neighbour: Vec<u32>,
    pub(crate) neighbour_offset: Vec<Vec2>,
    pub(crate) leader_offset: Vec<Option<Vec2>>,
    /// Where the formation puts each handle point, relative to the leader.
    shape: Vec<Vec2>,
    residual_rms: f64,
    residual_max: f64,
}

impl Formation {
    /// Checks a formation and derives its shape: the leader offsets and the
    /// neighbour links flattened for the step, and each vehicle's place
    /// relative to the leader.
    ///
    /// # Errors
    ///
    /// [`FormationError`] for no vehicles, a bad index or offset, a vehicle
    /// with no chain of links to the leader, or offsets that do not describe
    /// one shape (unless `allow_inconsistent`).
    pub fn new(spec: FormationSpec) -> Result<Self, FormationError> {
        let n = spec.vehicles.len();
        if n == 0 {
            return Err(FormationError::Empty);
        }
        if n > u32::MAX as usize / 2 {
            return Err(invalid("formation.vehicles".into(), "too many vehicles"));
        }
        let mut start = Vec::with_capacity(n + 1);
        let mut neighbour = Vec::new();
        let mut neighbour_offset = Vec::new();
        let mut leader_offset = Vec::with_capacity(n);
        start.push(0u32);
        let mut seen = vec![usize::MAX; n];
        for (i, v) in spec.vehicles.iter().enumerate() {
            if let Some(d) = v.leader_offset {
                check_vec(format!("formation.vehicles[{i}].leader_offset"), d)?;
            }
            leader_offset.push(v.leader_offset);
            for (k, link) in v.neighbours.iter().enumerate() {
                let field = format!("formation.vehicles[{i}].neighbours[{k}]");
                if link.index >= n {
                    return Err(invalid(
                        format!("{field}.index"),
                        format!("vehicle {} does not exist; there are {n} vehicles", link.index),
                    ));
                }
                if link.index == i {
                    return Err(invalid(format!("{field}.index"), "a vehicle cannot be its own neighbour"));
                }
                if seen[link.index] == i {
                    return Err(invalid(format!("{field}.index"), format!("vehicle {} is listed twice", link.index)));
                }
                seen[link.index] = i;
                check_vec(format!("{field}.offset"), link.offset)?;
                neighbour.push(link.index as u32);
                neighbour_offset.push(link.offset);
            }
            if neighbour.len() > u32::MAX as usize {
                return Err(invalid("formation.vehicles".into(), "too many links"));
            }
            start.push(neighbour.len() as u32);
        }
        let mut f = Formation {
            spec,
            start,
            neighbour,
            neighbour_offset,
            leader_offset,
            shape: Vec::new(),
            residual_rms: 0.0,
            residual_max: 0.0,
        };
        f.solve_shape()?;
        Ok(f)
    }

    /// The formation as it was given.
    pub fn spec(&self) -> &FormationSpec {
        &self.spec
    }

    /// How many vehicles it has.
    pub fn len(&self) -> usize {
        self.leader_offset.len()
    }

    /// Whether it has no vehicles (a checked formation never has).
    pub fn is_empty(&self) -> bool {
        self.leader_offset.is_empty()
    }

    /// Where the formation puts vehicle `i`'s handle point, relative to the leader.
    pub fn shape(&self) -> &[Vec2] {
        &self.shape
    }

    /// Root-mean-square violation of the links by the least-squares shape.
    pub fn residual_rms(&self) -> f64 {
        self.residual_rms
    }

    /// Largest violation of one link by the least-squares shape.
    pub fn residual_max(&self) -> f64 {
        self.residual_max
    }

    /// The indices into `neighbour` and `neighbour_offset` of vehicle `i`'s links.
    #[inline]
    pub fn links(&self, i: usize) -> std::ops::Range<usize> {
        self.start[i] as usize..self.start[i + 1] as usize
    }

    /// Finds the shape: propagate outwards from the leader along the links,
    /// which is exact for a consistent formation, then refine by conjugate
    /// gradients on the normal equations when it is not.
    fn solve_shape(&mut self) -> Result<(), FormationError> {
        let n = self.len();
        // Reverse adjacency: who lists j as a neighbour.
        let mut rev_start = vec![0u32; n + 1];
        for &j in &self.neighbour {
            rev_start[j as usize + 1] += 1;
        }
        for i in 0..n {
            rev_start[i + 1] += rev_start[i];
        }
        let mut fill = rev_start.clone();
        let mut rev = vec![(0u32, 0u32); self.neighbour.len()];
        for i in 0..n {
            for k in self.links(i) {
                let j = self.neighbour[k] as usize;
                rev[fill[j] as usize] = (i as u32, k as u32);
                fill[j] += 1;
            }
        }
        let mut shape: Vec<Option<Vec2>> = self.leader_offset.iter().map(|d| d.map(|d| -d)).collect();
        let mut queue: VecDeque<usize> = (0..n).filter(|&i| shape[i].is_some()).collect();
        while let Some(j) = queue.pop_front() {
            let sj = shape[j].expect("queued vehicles are placed");
            for &(i, k) in &rev[rev_start[j] as usize..rev_start[j + 1] as usize] {
                let i = i as usize;
                if shape[i].is_none() {
                    shape[i] = Some(sj - self.neighbour_offset[k as usize]);
                    queue.push_back(i);
                }
            }
        }
        let missing: Vec<usize> = (0..n).filter(|&i| shape[i].is_none()).collect();
        if !missing.is_empty() {
            return Err(FormationError::Disconnected {
                count: missing.len(),
                first: missing.into_iter().take(8).collect(),
            });
        }
        let mut s: Vec<Vec2> = shape.into_iter().map(|p| p.expect("all placed")).collect();
        let scale = 1.0
            + self.leader_offset.iter().flatten().chain(&self.neighbour_offset).map(|d| d.amax()).fold(0.0, f64::max);
        let tolerance = 1e-6 * scale;

        let (_, max, _) = self.residuals(&s);
        if max > tolerance {
            self.conjugate_gradients(&mut s, tolerance);
        }
        let (rms, max, worst) = self.residuals(&s);
        self.residual_rms = rms;
        self.residual_max = max;
        if max > tolerance && !self.spec.allow_inconsistent {
            return Err(FormationError::Inconsistent { residual_rms: rms, residual_max: max, worst });
        }
        self.shape = s;
        Ok(())
    }

    /// (rms, max, field of the worst link) of the constraint violations.
    fn residuals(&self, s: &[Vec2]) -> (f64, f64, String) {
        let mut sum = 0.0;
        let mut count = 0usize;
        let mut max = 0.0;
        let mut worst = String::new();
        for i in 0..self.len() {
            if let Some(d) = self.leader_offset[i] {
                let r = (s[i] + d).norm();
                sum += r * r;
                count += 1;
                if r > max {
                    max = r;
                    worst = format!("formation.vehicles[{i}].leader_offset");
                }
            }
            for (slot, k) in self.links(i).enumerate() {
                let j = self.neighbour[k] as usize;
                let r = (s[j] - s[i] - self.neighbour_offset[k]).norm();
                sum += r * r;
                count += 1;
                if r > max {
                    max = r;
                    worst = format!("formation.vehicles[{i}].neighbours[{slot}]");
                }
            }
        }
        ((sum / count.max(1) as f64).sqrt(), max, worst)
    }

    /// Minimises the sum of squared link violations, starting from `s`.
    fn conjugate_gradients(&self, s: &mut [Vec2], tolerance: f64) {
        let n = self.len();
        // The normal matrix applied to x: for every link (i -> j) the row is
        // x_j - x_i; for every leader link the row is x_i.
        let apply = |x: &[Vec2], out: &mut [Vec2]| {
            for (i, o) in out.iter_mut().enumerate() {
                *o = if self.leader_offset[i].is_some() { x[i] } else { Vec2::zeros() };
            }
            for i in 0..n {
                for k in self.links(i) {
                    let j = self.neighbour[k] as usize;
                    let r = x[j] - x[i];
                    out[j] += r;
                    out[i] -= r;
                }
            }
        };
        // Right-hand side A^T b.
        let mut b = vec![Vec2::zeros(); n];
        for i in 0..n {
            if let Some(d) = self.leader_offset[i] {
                b[i] -= d;
            }
            for k in self.links(i) {
                let j = self.neighbour[k] as usize;
                b[j] += self.neighbour_offset[k];
                b[i] -= self.neighbour_offset[k];
            }
        }
        let mut ax = vec![Vec2::zeros(); n];
        apply(s, &mut ax);
        let mut r: Vec<Vec2> = b.iter().zip(&ax).map(|(b, a)| b - a).collect();
        let mut p = r.clone();
        let dot = |a: &[Vec2], b: &[Vec2]| -> Vec2 {
            a.iter().zip(b).fold(Vec2::zeros(), |acc, (x, y)| acc + x.component_mul(y))
        };
        let mut rr = dot(&r, &r);
        let stop = (tolerance * 1e-3).powi(2);
        let mut ap = vec![Vec2::zeros(); n];
        for _ in 0..(4 * n).clamp(100, 5000) {
            if rr.x <= stop && rr.y <= stop {
                break;
            }
            apply(&p, &mut ap);
            let pap = dot(&p, &ap);
            let alpha =
                Vec2::new(if pap.x > 0.0 { rr.x / pap.x } else { 0.0 }, if pap.y > 0.0 { rr.y / pap.y } else { 0.0 });
            for i in 0..n {
                s[i] += alpha.component_mul(&p[i]);
                r[i] -= alpha.component_mul(&ap[i]);
            }
            let rr_new = dot(&r, &r);
            let beta = Vec2::new(
                if rr.x > 0.0 { rr_new.x / rr.x } else { 0.0 },
                if rr.y > 0.0 { rr_new.y / rr.y } else { 0.0 },
            );
            for i in 0..n {
                p[i] = r[i] + beta.component_mul(&p[i]);
            }
            rr = rr_new;
        }
    }
}

fn check_vec(field: String, v: Vec2) -> Result<(), FormationError> {
    if !is_finite(v) {
        return Err(invalid(field, "must be finite"));
    }
    if v.x.abs() > MAX_MAGNITUDE || v.y.abs() > MAX_MAGNITUDE {
        return Err(invalid(field, format!("magnitude exceeds {MAX_MAGNITUDE:e}")));
    }
    Ok(())
}

impl FormationSpec {
    /// A formation whose vehicles sit at `positions` relative to the
    /// leader, each linked to the leader when `leader_linked[i]` and to the
    /// listed neighbours, with offsets taken from the positions.
    pub fn from_shape(positions: &[Vec2], neighbours: &[Vec<usize>], leader_linked: &[bool]) -> Self {
        let vehicles = positions
            .iter()
            .enumerate()
            .map(|(i, &p)| VehicleLinks {
                leader_offset: leader_linked[i].then_some(-p),
                neighbours: neighbours[i]
                    .iter()
                    .map(|&j| NeighbourLink { index: j, offset: positions[j] - p })
                    .collect(),
            })
            .collect();
        FormationSpec { vehicles, allow_inconsistent: false }
    }

    fn all_linked(positions: Vec<Vec2>, neighbours: Vec<Vec<usize>>, heading: f64) -> Self {
        let positions = centred_and_turned(positions, heading);
        let linked = vec![true; positions.len()];
        Self::from_shape(&positions, &neighbours, &linked)
    }

    /// `n` vehicles side by side, `spacing` apart, across the heading.
    pub fn line(n: usize, spacing: f64, heading: f64) -> Self {
        let positions = (0..n).map(|i| Vec2::new(0.0, -(i as f64) * spacing)).collect();
        Self::all_linked(positions, chain(n), heading)
    }

    /// `n` vehicles one behind the other along the heading.
    pub fn column(n: usize, spacing: f64, heading: f64) -> Self {
        let positions = (0..n).map(|i| Vec2::new(-(i as f64) * spacing, 0.0)).collect();
        Self::all_linked(positions, chain(n), heading)
    }

    /// A V pointing along the heading: vehicle 0 at the apex, then
    /// alternately left and right down arms at 45°, `spacing` apart.
    pub fn wedge(n: usize, spacing: f64, heading: f64) -> Self {
        let mut positions = vec![Vec2::zeros()];
        let mut neighbours = vec![Vec::new()];
        for i in 1..n {
            let rank = i.div_ceil(2);
            let side = if i % 2 == 1 { 1.0 } else { -1.0 };
            let d = rank as f64 * spacing * FRAC_1_SQRT_2;
            positions.push(Vec2::new(-d, side * d));
            let ahead = if rank == 1 { 0 } else { i - 2 };
            neighbours.push(vec![ahead]);
            neighbours[ahead].push(i);
        }
        Self::all_linked(positions, neighbours, heading)
    }

    /// A square lattice turned 45°, `spacing` between lattice neighbours,
    /// filled row by row; four vehicles make the classic diamond.
    pub fn diamond(n: usize, spacing: f64, heading: f64) -> Self {
        let m = (n as f64).sqrt().ceil().max(1.0) as usize;
        let (positions, neighbours) = lattice(n, m, spacing);
        let turned = positions.into_iter().map(|p| Vec2::new(p.x + p.y, p.y - p.x) * FRAC_1_SQRT_2).collect();
        Self::all_linked(turned, neighbours, heading)
    }

    /// `n` vehicles on a circle of `radius`, each tied to `k` neighbours on
    /// either side.
    pub fn circle(n: usize, radius: f64, k: usize, heading: f64) -> Self {
        let positions = (0..n)
            .map(|i| {
                let a = TAU * i as f64 / n as f64;
                Vec2::new(radius * a.cos(), radius * a.sin())
            })
            .collect();
        let k = k.min(n.saturating_sub(1) / 2);
        let neighbours = (0..n)
            .map(|i| {
                let mut v: Vec<usize> = Vec::with_capacity(2 * k);
                for d in 1..=k {
                    v.push((i + d) % n);
                    v.push((i + n - d) % n);
                }
                v
            })
            .collect();
        Self::all_linked(positions, neighbours, heading)
    }

    /// `rows × cols` vehicles on a square grid, tied to their four neighbours.
    pub fn grid(rows: usize, cols: usize, spacing: f64, heading: f64) -> Self {
        let (positions, neighbours) = lattice(rows * cols, cols, spacing);
        Self::all_linked(positions, neighbours, heading)
    }

    /// The paper's triangle (eq. 23-24): six vehicles in three rows, apex
    /// down, row spacing `a`, half column spacing `b`, with exactly the
    /// paper's neighbour sets. Every vehicle also sees the leader, which sits
    /// at the triangle's centroid.
    pub fn paper_triangle(a: f64, b: f64) -> Self {
        let h = [
            Vec2::new(0.0, 0.0),
            Vec2::new(b, a),
            Vec2::new(-b, a),
            Vec2::new(2.0 * b, 2.0 * a),
            Vec2::new(0.0, 2.0 * a),
            Vec2::new(-2.0 * b, 2.0 * a),
        ];
        // Eq. (23), zero-based.
        let sets = vec![vec![1, 2], vec![0, 3], vec![0, 5], vec![1, 4], vec![1, 2, 3, 5], vec![2, 4]];
        let centroid = h.iter().sum::<Vec2>() / 6.0;
        let positions: Vec<Vec2> = h.iter().map(|p| p - centroid).collect();
        Self::from_shape(&positions, &sets, &[true; 6])
    }
}

fn chain(n: usize) -> Vec<Vec<usize>> {
    (0..n)
        .map(|i| {
            let mut v = Vec::new();
            if i > 0 {
                v.push(i - 1);
            }
            if i + 1 < n {
                v.push(i + 1);
            }
            v
        })
        .collect()
}

/// `n` points of a lattice `cols` wide, row by row, with 4-neighbour links.
fn lattice(n: usize, cols: usize, spacing: f64) -> (Vec<Vec2>, Vec<Vec<usize>>) {
    let cols = cols.max(1);
    let positions = (0..n).map(|i| Vec2::new((i % cols) as f64, -((i / cols) as f64)) * spacing).collect();
    let neighbours = (0..n)
        .map(|i| {
            let (r, c) = (i / cols, i % cols);
            let mut v = Vec::new();
            if c > 0 {
                v.push(i - 1);
            }
            if c + 1 < cols && i + 1 < n {
                v.push(i + 1);
            }
            if r > 0 {
                v.push(i - cols);
            }
            if i + cols < n {
                v.push(i + cols);
            }
            v
        })
        .collect();
    (positions, neighbours)
}

/// Moves the centroid to the origin and turns the local frame (x forward)
/// to `heading`.
fn centred_and_turned(positions: Vec<Vec2>, heading: f64) -> Vec<Vec2> {
    if positions.is_empty() {
        return positions;
    }
    let c = positions.iter().sum::<Vec2>() / positions.len() as f64;
    let (s, co) = heading.sin_cos();
    positions
        .into_iter()
        .map(|p| {
            let d = p - c;
            Vec2::new(co * d.x - s * d.y, s * d.x + co * d.y)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generators_give_consistent_connected_shapes() {
        let specs = [
            ("line", FormationSpec::line(5, 4.0, 0.3)),
            ("column", FormationSpec::column(7, 3.0, 1.0)),
            ("wedge", FormationSpec::wedge(9, 4.0, 0.0)),
            ("diamond", FormationSpec::diamond(4, 10.0, 0.0)),
            ("diamond9", FormationSpec::diamond(7, 5.0, 0.0)),
            ("circle", FormationSpec::circle(12, 10.0, 2, 0.0)),
            ("grid", FormationSpec::grid(3, 4, 5.0, 0.0)),
            ("triangle", FormationSpec::paper_triangle(10.0, 8.0)),
        ];
        for (name, spec) in specs {
            let n = spec.vehicles.len();
            let f = Formation::new(spec).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(f.shape().len(), n);
            assert!(f.residual_max() < 1e-9, "{name}: residual {}", f.residual_max());
            let c = f.shape().iter().sum::<Vec2>() / n as f64;
            assert!(c.norm() < 1e-9, "{name} not centred on the leader: {c:?}");
        }
    }

    #[test]
    fn paper_triangle_offsets_are_eq_24() {
        let (a, b) = (10.0, 8.0);
        let spec = FormationSpec::paper_triangle(a, b);
        let v = |x: f64, y: f64| Vec2::new(x, y);
        let eq24 = [
            vec![v(b, a), v(-b, a)],
            vec![v(-b, -a), v(b, a)],
            vec![v(b, -a), v(-b, a)],
            vec![v(-b, -a), v(-2.0 * b, 0.0)],
            vec![v(b, -a), v(-b, -a), v(2.0 * b, 0.0), v(-2.0 * b, 0.0)],
            vec![v(b, -a), v(2.0 * b, 0.0)],
        ];
        for (i, want) in eq24.iter().enumerate() {
            let got: Vec<Vec2> = spec.vehicles[i].neighbours.iter().map(|l| l.offset).collect();
            for (g, w) in got.iter().zip(want) {
                assert!((g - w).norm() < 1e-12, "vehicle {}: {got:?} vs {want:?}", i + 1);
            }
        }
    }

    #[test]
    fn bad_formations_say_what_is_wrong() {
        let base = FormationSpec::line(3, 5.0, 0.0);
        let mut s = base.clone();
        s.vehicles[1].neighbours[0].index = 7;
        assert!(
            matches!(Formation::new(s), Err(FormationError::Invalid { field, .. }) if field == "formation.vehicles[1].neighbours[0].index")
        );
        let mut s = base.clone();
        s.vehicles[2].neighbours[0].index = 2;
        assert!(
            matches!(Formation::new(s), Err(FormationError::Invalid { field, .. }) if field == "formation.vehicles[2].neighbours[0].index")
        );
        let mut s = base.clone();
        s.vehicles[0].leader_offset = Some(Vec2::new(f64::INFINITY, 0.0));
        assert!(
            matches!(Formation::new(s), Err(FormationError::Invalid { field, .. }) if field == "formation.vehicles[0].leader_offset")
        );
        let mut s = base.clone();
        let dup = s.vehicles[1].neighbours[0];
        s.vehicles[1].neighbours.push(dup);
        assert!(matches!(Formation::new(s), Err(FormationError::Invalid { .. })));

        // Vehicle 2 follows only vehicle 1, which follows only vehicle 2.
        let mut s = base.clone();
        for v in &mut s.vehicles[1..] {
            v.leader_offset = None;
        }
        s.vehicles[1].neighbours.retain(|l| l.index == 2);
        s.vehicles[2].neighbours.retain(|l| l.index == 1);
        assert_eq!(Formation::new(s).unwrap_err(), FormationError::Disconnected { count: 2, first: vec![1, 2] });

        let mut s = base.clone();
        s.vehicles[0].neighbours[0].offset.x += 3.0;
        match Formation::new(s.clone()) {
            Err(FormationError::Inconsistent { residual_max, .. }) => assert!(residual_max > 0.5),
            other => panic!("{other:?}"),
        }
        s.allow_inconsistent = true;
        let f = Formation::new(s).unwrap();
        assert!(f.residual_rms() > 0.1 && f.residual_rms() < 3.0, "{}", f.residual_rms());
        assert_eq!(Formation::new(FormationSpec::default()).unwrap_err(), FormationError::Empty);
    }

    #[test]
    fn least_squares_shape_of_an_inconsistent_pair() {
        // Two vehicles both tied to the leader at the same place and to each
        // other 2 apart: the least-squares answer splits the difference.
        let spec = FormationSpec {
            vehicles: vec![
                VehicleLinks {
                    leader_offset: Some(Vec2::zeros()),
                    neighbours: vec![NeighbourLink { index: 1, offset: Vec2::new(2.0, 0.0) }],
                },
                VehicleLinks { leader_offset: Some(Vec2::zeros()), neighbours: vec![] },
            ],
            allow_inconsistent: true,
        };
        let f = Formation::new(spec).unwrap();
        // Minimise s0² + s1² + (s1 - s0 - 2)²: s0 = -2/3, s1 = 2/3.
        assert!(
            (f.shape()[0].x + 2.0 / 3.0).abs() < 1e-6 && (f.shape()[1].x - 2.0 / 3.0).abs() < 1e-6,
            "{:?}",
            f.shape()
        );
    }
}

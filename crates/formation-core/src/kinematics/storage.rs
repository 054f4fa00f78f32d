//! The vehicles' state and forces as arrays, and the slices of them a
//! step (or one thread's share of it) works on.

use super::super::geometry::Vec2;
use super::super::vehicle::VehicleState;

/// The kinematic state of every vehicle, one array per quantity.
#[derive(Debug, Clone, Default)]
pub(crate) struct Kinematics {
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    pub theta: Vec<f64>,
    pub speed: Vec<f64>,
    pub omega: Vec<f64>,
    /// `cos θ`, `sin θ`.
    pub cos: Vec<f64>,
    pub sin: Vec<f64>,
    /// The handle point `h` and its velocity `ḣ`.
    pub hx: Vec<f64>,
    pub hy: Vec<f64>,
    pub hvx: Vec<f64>,
    pub hvy: Vec<f64>,
}

impl Kinematics {
    /// `n` vehicles, all zero.
    pub fn zeros(n: usize) -> Self {
        let z = || vec![0.0; n];
        Self {
            x: z(),
            y: z(),
            theta: z(),
            speed: z(),
            omega: z(),
            cos: z(),
            sin: z(),
            hx: z(),
            hy: z(),
            hvx: z(),
            hvy: z(),
        }
    }

    pub fn len(&self) -> usize {
        self.x.len()
    }

    pub fn state(&self, i: usize) -> VehicleState {
        VehicleState { x: self.x[i], y: self.y[i], theta: self.theta[i], speed: self.speed[i], omega: self.omega[i] }
    }

    /// Sets vehicle `i` to `v` (its heading already in `(-π, π]`) and
    /// derives its handle point and velocity with the cosine and sine given.
    pub fn set(&mut self, i: usize, v: VehicleState, c: f64, s: f64, l: f64) {
        self.x[i] = v.x;
        self.y[i] = v.y;
        self.theta[i] = v.theta;
        self.speed[i] = v.speed;
        self.omega[i] = v.omega;
        self.cos[i] = c;
        self.sin[i] = s;
        self.hx[i] = v.x + l * c;
        self.hy[i] = v.y + l * s;
        self.hvx[i] = v.speed * c - l * v.omega * s;
        self.hvy[i] = v.speed * s + l * v.omega * c;
    }

    /// Copies vehicle `i` of `from` unchanged.
    pub fn copy_from(&mut self, from: &Kinematics, i: usize) {
        self.x[i] = from.x[i];
        self.y[i] = from.y[i];
        self.theta[i] = from.theta[i];
        self.speed[i] = from.speed[i];
        self.omega[i] = from.omega[i];
        self.cos[i] = from.cos[i];
        self.sin[i] = from.sin[i];
        self.hx[i] = from.hx[i];
        self.hy[i] = from.hy[i];
        self.hvx[i] = from.hvx[i];
        self.hvy[i] = from.hvy[i];
    }

    pub fn handle(&self, i: usize) -> Vec2 {
        Vec2::new(self.hx[i], self.hy[i])
    }

    /// Each array's elements `range`, for one thread's share of a step.
    #[inline(always)]
    pub fn slice(&self, range: std::ops::Range<usize>) -> Lanes<'_> {
        fn r<'v>(v: &'v [f64], range: &std::ops::Range<usize>) -> &'v [f64] {
            &v[range.clone()]
        }
        let range = &range;
        let r = |v| r(v, range);
        Lanes {
            x: r(&self.x),
            y: r(&self.y),
            theta: r(&self.theta),
            speed: r(&self.speed),
            omega: r(&self.omega),
            cos: r(&self.cos),
            sin: r(&self.sin),
            hx: r(&self.hx),
            hy: r(&self.hy),
            hvx: r(&self.hvx),
            hvy: r(&self.hvy),
        }
    }

    /// The same, to write.
    #[inline(always)]
    pub fn slice_mut(&mut self, range: std::ops::Range<usize>) -> LanesMut<'_> {
        let Kinematics { x, y, theta, speed, omega, cos, sin, hx, hy, hvx, hvy } = self;
        let r = range;
        LanesMut {
            x: &mut x[r.clone()],
            y: &mut y[r.clone()],
            theta: &mut theta[r.clone()],
            speed: &mut speed[r.clone()],
            omega: &mut omega[r.clone()],
            cos: &mut cos[r.clone()],
            sin: &mut sin[r.clone()],
            hx: &mut hx[r.clone()],
            hy: &mut hy[r.clone()],
            hvx: &mut hvx[r.clone()],
            hvy: &mut hvy[r],
        }
    }
}

/// What the step of a run of vehicles reads: their states.
pub(crate) struct Lanes<'a> {
    pub x: &'a [f64],
    pub y: &'a [f64],
    pub theta: &'a [f64],
    pub speed: &'a [f64],
    pub omega: &'a [f64],
    pub cos: &'a [f64],
    pub sin: &'a [f64],
    pub hx: &'a [f64],
    pub hy: &'a [f64],
    pub hvx: &'a [f64],
    pub hvy: &'a [f64],
}

impl<'a> LanesMut<'a> {
    /// The first `mid` vehicles and the rest.
    pub fn split_at(self, mid: usize) -> (LanesMut<'a>, LanesMut<'a>) {
        let LanesMut { x, y, theta, speed, omega, cos, sin, hx, hy, hvx, hvy } = self;
        let (x, x2) = x.split_at_mut(mid);
        let (y, y2) = y.split_at_mut(mid);
        let (theta, theta2) = theta.split_at_mut(mid);
        let (speed, speed2) = speed.split_at_mut(mid);
        let (omega, omega2) = omega.split_at_mut(mid);
        let (cos, cos2) = cos.split_at_mut(mid);
        let (sin, sin2) = sin.split_at_mut(mid);
        let (hx, hx2) = hx.split_at_mut(mid);
        let (hy, hy2) = hy.split_at_mut(mid);
        let (hvx, hvx2) = hvx.split_at_mut(mid);
        let (hvy, hvy2) = hvy.split_at_mut(mid);
        (
            LanesMut { x, y, theta, speed, omega, cos, sin, hx, hy, hvx, hvy },
            LanesMut {
                x: x2,
                y: y2,
                theta: theta2,
                speed: speed2,
                omega: omega2,
                cos: cos2,
                sin: sin2,
                hx: hx2,
                hy: hy2,
                hvx: hvx2,
                hvy: hvy2,
            },
        )
    }
}

/// What it writes: their next states, handle points and velocities.
pub(crate) struct LanesMut<'a> {
    pub x: &'a mut [f64],
    pub y: &'a mut [f64],
    pub theta: &'a mut [f64],
    pub speed: &'a mut [f64],
    pub omega: &'a mut [f64],
    pub cos: &'a mut [f64],
    pub sin: &'a mut [f64],
    pub hx: &'a mut [f64],
    pub hy: &'a mut [f64],
    pub hvx: &'a mut [f64],
    pub hvy: &'a mut [f64],
}

/// The forces of a step, one array per component (see `ForceBreakdown`).
#[derive(Debug, Clone, Default)]
pub(crate) struct ForceArrays {
    pub leader_x: Vec<f64>,
    pub leader_y: Vec<f64>,
    /// Before a step, the neighbour sums `Σ (h_j - h_i - d_ij)`; after it,
    /// `F_IV`, the sums times `k_IV`.
    pub neighbours_x: Vec<f64>,
    pub neighbours_y: Vec<f64>,
    pub obstacles_x: Vec<f64>,
    pub obstacles_y: Vec<f64>,
    pub rotated_x: Vec<f64>,
    pub rotated_y: Vec<f64>,
    pub vehicles_x: Vec<f64>,
    pub vehicles_y: Vec<f64>,
    pub damping_x: Vec<f64>,
    pub damping_y: Vec<f64>,
    /// The clipped control `u`.
    pub control_x: Vec<f64>,
    pub control_y: Vec<f64>,
    pub force: Vec<f64>,
    pub torque: Vec<f64>,
    pub sensed: Vec<u32>,
}

/// The writable arrays of [`ForceArrays`] but the sensed counts, for one
/// share of a step.
pub(crate) struct ForcesMut<'a> {
    pub leader_x: &'a mut [f64],
    pub leader_y: &'a mut [f64],
    pub neighbours_x: &'a mut [f64],
    pub neighbours_y: &'a mut [f64],
    pub obstacles_x: &'a mut [f64],
    pub obstacles_y: &'a mut [f64],
    pub rotated_x: &'a mut [f64],
    pub rotated_y: &'a mut [f64],
    pub vehicles_x: &'a mut [f64],
    pub vehicles_y: &'a mut [f64],
    pub damping_x: &'a mut [f64],
    pub damping_y: &'a mut [f64],
    pub control_x: &'a mut [f64],
    pub control_y: &'a mut [f64],
    pub force: &'a mut [f64],
    pub torque: &'a mut [f64],
}

impl ForceArrays {
    pub fn zeros(n: usize) -> Self {
        let z = || vec![0.0; n];
        ForceArrays {
            leader_x: z(),
            leader_y: z(),
            neighbours_x: z(),
            neighbours_y: z(),
            obstacles_x: z(),
            obstacles_y: z(),
            rotated_x: z(),
            rotated_y: z(),
            vehicles_x: z(),
            vehicles_y: z(),
            damping_x: z(),
            damping_y: z(),
            control_x: z(),
            control_y: z(),
            force: z(),
            torque: z(),
            sensed: vec![0; n],
        }
    }

    /// The arrays but `sensed`, which the caller fills itself.
    pub fn lanes_mut(&mut self) -> (ForcesMut<'_>, &mut [u32]) {
        let ForceArrays {
            leader_x,
            leader_y,
            neighbours_x,
            neighbours_y,
            obstacles_x,
            obstacles_y,
            rotated_x,
            rotated_y,
            vehicles_x,
            vehicles_y,
            damping_x,
            damping_y,
            control_x,
            control_y,
            force,
            torque,
            sensed,
        } = self;
        (
            ForcesMut {
                leader_x,
                leader_y,
                neighbours_x,
                neighbours_y,
                obstacles_x,
                obstacles_y,
                rotated_x,
                rotated_y,
                vehicles_x,
                vehicles_y,
                damping_x,
                damping_y,
                control_x,
                control_y,
                force,
                torque,
            },
            sensed,
        )
    }
}

impl<'a> ForcesMut<'a> {
    /// The first `mid` vehicles and the rest.
    pub fn split_at(self, mid: usize) -> (ForcesMut<'a>, ForcesMut<'a>) {
        let s = |v: &'a mut [f64]| v.split_at_mut(mid);
        let (leader_x, leader_x2) = s(self.leader_x);
        let (leader_y, leader_y2) = s(self.leader_y);
        let (neighbours_x, neighbours_x2) = s(self.neighbours_x);
        let (neighbours_y, neighbours_y2) = s(self.neighbours_y);
        let (obstacles_x, obstacles_x2) = s(self.obstacles_x);
        let (obstacles_y, obstacles_y2) = s(self.obstacles_y);
        let (rotated_x, rotated_x2) = s(self.rotated_x);
        let (rotated_y, rotated_y2) = s(self.rotated_y);
        let (vehicles_x, vehicles_x2) = s(self.vehicles_x);
        let (vehicles_y, vehicles_y2) = s(self.vehicles_y);
        let (damping_x, damping_x2) = s(self.damping_x);
        let (damping_y, damping_y2) = s(self.damping_y);
        let (control_x, control_x2) = s(self.control_x);
        let (control_y, control_y2) = s(self.control_y);
        let (force, force2) = s(self.force);
        let (torque, torque2) = s(self.torque);
        (
            ForcesMut {
                leader_x,
                leader_y,
                neighbours_x,
                neighbours_y,
                obstacles_x,
                obstacles_y,
                rotated_x,
                rotated_y,
                vehicles_x,
                vehicles_y,
                damping_x,
                damping_y,
                control_x,
                control_y,
                force,
                torque,
            },
            ForcesMut {
                leader_x: leader_x2,
                leader_y: leader_y2,
                neighbours_x: neighbours_x2,
                neighbours_y: neighbours_y2,
                obstacles_x: obstacles_x2,
                obstacles_y: obstacles_y2,
                rotated_x: rotated_x2,
                rotated_y: rotated_y2,
                vehicles_x: vehicles_x2,
                vehicles_y: vehicles_y2,
                damping_x: damping_x2,
                damping_y: damping_y2,
                control_x: control_x2,
                control_y: control_y2,
                force: force2,
                torque: torque2,
            },
        )
    }
}

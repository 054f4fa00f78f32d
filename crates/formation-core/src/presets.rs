//! Named scenarios: the paper's simulations, built as world specs. Each has
//! a seed for its random parts and a recommended duration.

use super::formation::{FormationSpec, NeighbourLink, VehicleLinks};
use super::geometry::Vec2;
use super::leader::LeaderMode;
use super::obstacles::{ObstacleId, ObstacleShape};
use super::params::{Gains, SimParameters};
use super::rng::SplitMix64;
use super::vehicle::VehicleState;
use super::world::WorldSpec;

/// A preset's name, what it shows, and how long to run it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PresetInfo {
    /// Its name, as `POST /v1/sessions` takes it (`paper-fig8b-triangle`).
    pub name: &'static str,
    /// What it shows, in a sentence.
    pub description: &'static str,
    /// Simulated seconds after which the paper's claim can be checked.
    pub duration: f64,
}

/// Every preset, in the order they are listed.
pub const PRESETS: &[PresetInfo] = &[
    PresetInfo {
        name: "paper-fig6-diamond",
        description: "Fig. 6-7: four vehicles from random starts form a diamond around a fixed leader \
                      (k_VL 0.01, k_IV 0.005, k_f 0.2).",
        duration: 150.0,
    },
    PresetInfo {
        name: "paper-fig8a-line",
        description: "Fig. 8a: three vehicles form a line; the leader holds (54, 19) and only vehicle 2 \
                      sees it, with d_2VL0 = (15, 0), d_21 = (10, 0), d_23 = (-10, 0).",
        duration: 300.0,
    },
    PresetInfo {
        name: "paper-fig8b-triangle",
        description: "Fig. 8b: six vehicles form the paper's triangle (eq. 23-24) around a fixed leader.",
        duration: 200.0,
    },
    PresetInfo {
        name: "paper-fig9-corner",
        description: "Fig. 9b: a column turns a sharp corner around a block behind its leader, with the \
                      obstacle force rotated towards the leader.",
        duration: 1100.0,
    },
    PresetInfo {
        name: "paper-fig9-corner-no-rotation",
        description: "Fig. 9a: the same corner with the rotation off; the rear vehicles cannot follow.",
        duration: 1100.0,
    },
    PresetInfo {
        name: "paper-fig10-passage",
        description: "Fig. 10: a circle of 12 vehicles passes between obstacles through a passage with \
                      sharp corners and re-forms after the exit.",
        duration: 1200.0,
    },
    PresetInfo {
        name: "apart-triangle",
        description: "Beyond the paper: Fig. 8b's triangle from random starts (none overlapping) with the \
                      vehicles pushing each other apart (gains.vehicle_repulsion).",
        duration: 200.0,
    },
    PresetInfo {
        name: "apart-passage",
        description: "Beyond the paper: the Fig. 10 passage with the vehicles pushing each other apart.",
        duration: 1200.0,
    },
    PresetInfo {
        name: "apart-crossing",
        description: "Beyond the paper: two columns of six swap sides through each other's paths, pushing \
                      each other apart.",
        duration: 300.0,
    },
];

/// The preset's metadata, by name.
pub fn info(name: &str) -> Option<&'static PresetInfo> {
    PRESETS.iter().find(|p| p.name == name)
}

/// Builds a preset's spec. `None` for an unknown name.
pub fn spec(name: &str, seed: u64) -> Option<WorldSpec> {
    let mut rng = SplitMix64::new(seed);
    Some(match name {
        "paper-fig6-diamond" => fig6_diamond(&mut rng),
        "paper-fig8a-line" => fig8a_line(&mut rng),
        "paper-fig8b-triangle" => fig8b_triangle(&mut rng),
        "paper-fig9-corner" => fig9_corner(true),
        "paper-fig9-corner-no-rotation" => fig9_corner(false),
        "paper-fig10-passage" => fig10_passage(false),
        "apart-triangle" => {
            // An earlier, gentler push: head-on pairs of this scramble meet
            // at closing speeds near 2, too fast to stop within 3 at λ = 1.
            // Below the gap between places (10 - 2 r), so at rest it is
            // silent.
            let mut spec = apart(fig8b_triangle_apart(&mut rng));
            spec.params.gains.k_vv = 1.0;
            spec.params.gains.vehicle_range = 6.0;
            spec
        }
        "apart-passage" => apart(fig10_passage(false)),
        "apart-crossing" => apart(crossing()),
        _ => return None,
    })
}

/// The demo variant of Fig. 10 with its leader path looping for ever.
pub fn fig10_passage_looping() -> WorldSpec {
    fig10_passage(true)
}

fn paper_params() -> SimParameters {
    SimParameters { gains: Gains { k_vl: 0.01, k_iv: 0.005, k_f: 0.2, ..Gains::default() }, ..SimParameters::default() }
}

/// Vehicles at rest with random handle points in the square of side `side`
/// whose lower-left corner is `corner`, facing random directions.
fn random_starts(rng: &mut SplitMix64, n: usize, corner: Vec2, side: f64, l: f64) -> Vec<VehicleState> {
    (0..n)
        .map(|_| {
            let h = corner + Vec2::new(rng.uniform(0.0, side), rng.uniform(0.0, side));
            VehicleState::at_rest_with_handle(h, rng.uniform(-std::f64::consts::PI, std::f64::consts::PI), l)
        })
        .collect()
}

/// Like [`random_starts`], but no two bodies (discs of `radius` around
/// the axle centres) closer than `gap` apart: a start is drawn again until
/// it keeps clear of the ones before it.
fn random_starts_apart(
    rng: &mut SplitMix64,
    n: usize,
    corner: Vec2,
    side: f64,
    l: f64,
    radius: f64,
    gap: f64,
) -> Vec<VehicleState> {
    let mut out: Vec<VehicleState> = Vec::with_capacity(n);
    while out.len() < n {
        let h = corner + Vec2::new(rng.uniform(0.0, side), rng.uniform(0.0, side));
        let v = VehicleState::at_rest_with_handle(h, rng.uniform(-std::f64::consts::PI, std::f64::consts::PI), l);
        let clear = out.iter().all(|o| ((o.x - v.x).powi(2) + (o.y - v.y).powi(2)).sqrt() >= 2.0 * radius + gap);
        if clear {
            out.push(v);
        }
    }
    out
}

/// A preset with the vehicles pushing each other apart, at the defaults.
fn apart(mut spec: WorldSpec) -> WorldSpec {
    spec.params.gains.vehicle_repulsion = true;
    spec
}

fn fig8b_triangle_apart(rng: &mut SplitMix64) -> WorldSpec {
    let params = paper_params();
    let (l, r) = (params.vehicle.handle_distance, params.vehicle.body_radius);
    WorldSpec {
        vehicles: random_starts_apart(rng, 6, Vec2::zeros(), 40.0, l, r, 1.0),
        formation: FormationSpec::paper_triangle(8.0, 6.0),
        params,
        obstacles: vec![],
        leader_position: Vec2::new(20.0, 20.0),
        leader_mode: LeaderMode::Hold,
        failures: Vec::new(),
    }
}

/// Two columns of six, 6 apart, whose vehicles start on the other side,
/// 40 across: to take their places, they pass through each other's paths.
fn crossing() -> WorldSpec {
    let params = paper_params();
    let l = params.vehicle.handle_distance;
    let formation = FormationSpec::grid(6, 2, 6.0, 0.0);
    let places =
        super::formation::Formation::new(formation.clone()).expect("preset formations are valid").shape().to_vec();
    let leader = Vec2::new(0.0, 0.0);
    let vehicles = places
        .iter()
        .map(|p| {
            let side = if p.x > 0.0 { -1.0 } else { 1.0 };
            let start = leader + Vec2::new(side * 20.0, p.y + 1.5 * side);
            VehicleState::at_rest_with_handle(start, if side > 0.0 { std::f64::consts::PI } else { 0.0 }, l)
        })
        .collect();
    WorldSpec {
        vehicles,
        formation,
        params,
        obstacles: vec![],
        leader_position: leader,
        leader_mode: LeaderMode::Hold,
        failures: Vec::new(),
    }
}

/// Vehicles at rest exactly at their formation places.
fn in_place(formation: &FormationSpec, leader: Vec2, theta: f64, l: f64) -> Vec<VehicleState> {
    let f = super::formation::Formation::new(formation.clone()).expect("preset formations are valid");
    f.shape().iter().map(|s| VehicleState::at_rest_with_handle(leader + s, theta, l)).collect()
}

fn fig6_diamond(rng: &mut SplitMix64) -> WorldSpec {
    let params = paper_params();
    let leader = Vec2::new(15.0, 15.0);
    WorldSpec {
        vehicles: random_starts(rng, 4, Vec2::zeros(), 30.0, params.vehicle.handle_distance),
        formation: FormationSpec::diamond(4, 10.0 * std::f64::consts::SQRT_2, 0.0),
        params,
        obstacles: vec![],
        leader_position: leader,
        leader_mode: LeaderMode::Hold,
        failures: Vec::new(),
    }
}

fn fig8a_line(rng: &mut SplitMix64) -> WorldSpec {
    let params = paper_params();
    let link = |index, x| NeighbourLink { index, offset: Vec2::new(x, 0.0) };
    let formation = FormationSpec {
        vehicles: vec![
            VehicleLinks { leader_offset: None, neighbours: vec![link(1, -10.0)] },
            VehicleLinks { leader_offset: Some(Vec2::new(15.0, 0.0)), neighbours: vec![link(0, 10.0), link(2, -10.0)] },
            VehicleLinks { leader_offset: None, neighbours: vec![link(1, 10.0)] },
        ],
        allow_inconsistent: false,
    };
    WorldSpec {
        vehicles: random_starts(rng, 3, Vec2::new(20.0, 4.0), 30.0, params.vehicle.handle_distance),
        formation,
        params,
        obstacles: vec![],
        leader_position: Vec2::new(54.0, 19.0),
        leader_mode: LeaderMode::Hold,
        failures: Vec::new(),
    }
}

fn fig8b_triangle(rng: &mut SplitMix64) -> WorldSpec {
    let params = paper_params();
    WorldSpec {
        vehicles: random_starts(rng, 6, Vec2::zeros(), 40.0, params.vehicle.handle_distance),
        formation: FormationSpec::paper_triangle(8.0, 6.0),
        params,
        obstacles: vec![],
        leader_position: Vec2::new(20.0, 20.0),
        leader_mode: LeaderMode::Hold,
        failures: Vec::new(),
    }
}

fn rect(id: u64, min: (f64, f64), max: (f64, f64)) -> (ObstacleId, ObstacleShape) {
    let (min, max) = (Vec2::new(min.0, min.1), Vec2::new(max.0, max.1));
    (
        ObstacleId(id),
        ObstacleShape::Rectangle { center: (min + max) / 2.0, half_extents: (max - min) / 2.0, angle: 0.0 },
    )
}

/// A column of five heading east behind its leader. The leader turns north
/// around the corner of a block; the column's places, fixed in the world
/// frame, then swing behind the block, so the rear vehicles see the leader
/// through it.
fn fig9_corner(rotation: bool) -> WorldSpec {
    let mut params = paper_params();
    params.gains.rotation = rotation;
    let formation = FormationSpec::column(5, 8.0, 0.0);
    let start = Vec2::new(0.0, 0.0);
    let vehicles = in_place(&formation, start, 0.0, params.vehicle.handle_distance);
    WorldSpec {
        vehicles,
        formation,
        params,
        obstacles: vec![rect(1, (0.0, 10.0), (40.0, 60.0))],
        leader_position: start,
        leader_mode: LeaderMode::Path {
            waypoints: vec![start, Vec2::new(50.0, 0.0), Vec2::new(50.0, 100.0)],
            speed: 0.2,
            looping: false,
        },
        failures: Vec::new(),
    }
}

/// Half the width of the Fig. 10 passage. Vehicles keep about the sensing
/// range (8) from walls, so the circle of radius 10 must squeeze to about 4.
const PASSAGE_HALF_WIDTH: f64 = 12.0;

/// A circle of twelve through a passage between obstacles: in from the
/// west, a sharp turn north, a sharp turn east, and out into the open, where
/// the leader stops (or, looping, goes round the block and back in).
fn fig10_passage(looping: bool) -> WorldSpec {
    let params = paper_params();
    let formation = FormationSpec::circle(12, 10.0, 2, 0.0);
    let start = Vec2::new(-50.0, 0.0);
    let vehicles = in_place(&formation, start, 0.0, params.vehicle.handle_distance);
    let (w, x1, y1) = (PASSAGE_HALF_WIDTH, 40.0, 60.0);
    let x2 = x1 + 50.0;
    let v = Vec2::new;
    let obstacles = vec![
        // South wall of the first leg, east wall of the second, south wall of the third.
        rect(1, (0.0, -w - 15.0), (x1 + w + 15.0, -w)),
        rect(2, (x1 + w, -w), (x1 + w + 15.0, y1 - w)),
        (
            ObstacleId(3),
            ObstacleShape::Rectangle { center: v(x1 + w + 20.0, y1 - w - 4.0), half_extents: v(20.0, 4.0), angle: 0.0 },
        ),
        // The inside of both corners: one non-convex polygon.
        (
            ObstacleId(4),
            ObstacleShape::Polygon {
                vertices: vec![
                    v(0.0, w),
                    v(x1 - w, w),
                    v(x1 - w, y1 + w),
                    v(x2, y1 + w),
                    v(x2, y1 + w + 15.0),
                    v(0.0, y1 + w + 15.0),
                ],
            },
        ),
        // A pillar and a fence beside the entrance.
        (ObstacleId(5), ObstacleShape::Circle { center: v(-20.0, 26.0), radius: 4.0 }),
        (
            ObstacleId(6),
            ObstacleShape::Polyline { vertices: vec![v(-30.0, -28.0), v(-10.0, -24.0), v(0.0, -w - 15.0)] },
        ),
    ];
    let mut waypoints = vec![start, v(x1, 0.0), v(x1, y1), v(x2 + 40.0, y1)];
    if looping {
        waypoints.extend([v(x2 + 40.0, -60.0), v(-50.0, -60.0)]);
    }
    WorldSpec {
        vehicles,
        formation,
        params,
        obstacles,
        leader_position: start,
        leader_mode: LeaderMode::Path { waypoints, speed: 0.25, looping },
        failures: Vec::new(),
    }
}

/// The benchmarks' scenario: a circle of `n` vehicles 3 apart (each tied to
/// its two ring neighbours and the leader), each started up to 1 away from
/// its place facing anywhere, so that everything moves; `obstacles` circles,
/// rotated rectangles, non-convex polygons and walls scattered over a square
/// of side `max(400, 2R + 40)` around it; the leader at rest at the origin.
/// The core's criterion benchmark and its trajectory-agreement test share it.
pub fn scattered_circle(n: usize, obstacles: usize, seed: u64) -> WorldSpec {
    let mut rng = SplitMix64::new(seed);
    let radius = (3.0 * n as f64 / std::f64::consts::TAU).max(6.0);
    let formation = FormationSpec::circle(n, radius, 1, 0.0);
    let f = super::formation::Formation::new(formation.clone()).expect("circle formations are valid");
    let params = SimParameters::default();
    let vehicles = f
        .shape()
        .iter()
        .map(|s| {
            let h = s + Vec2::new(rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0));
            VehicleState::at_rest_with_handle(h, rng.uniform(-3.0, 3.0), params.vehicle.handle_distance)
        })
        .collect();
    let side = (2.0 * radius + 40.0).max(400.0);
    let scene = (0..obstacles as u64)
        .map(|i| {
            let c = Vec2::new(rng.uniform(-side / 2.0, side / 2.0), rng.uniform(-side / 2.0, side / 2.0));
            let shape = match i % 4 {
                0 => ObstacleShape::Circle { center: c, radius: rng.uniform(0.5, 3.0) },
                1 => ObstacleShape::Rectangle {
                    center: c,
                    half_extents: Vec2::new(2.0, 1.0),
                    angle: rng.uniform(-3.0, 3.0),
                },
                2 => ObstacleShape::Polygon {
                    vertices: vec![
                        c,
                        c + Vec2::new(3.0, 0.0),
                        c + Vec2::new(3.0, 3.0),
                        c + Vec2::new(1.5, 1.0),
                        c + Vec2::new(0.0, 3.0),
                    ],
                },
                _ => ObstacleShape::Polyline { vertices: vec![c, c + Vec2::new(4.0, 1.0), c + Vec2::new(6.0, -2.0)] },
            };
            (ObstacleId(i + 1), shape)
        })
        .collect();
    WorldSpec {
        params,
        vehicles,
        formation,
        obstacles: scene,
        leader_position: Vec2::zeros(),
        leader_mode: LeaderMode::Velocity { velocity: Vec2::new(0.0, 0.0) },
        failures: Vec::new(),
    }
}

/// The load tool's session (tools/formation-load) and the core's
/// many-worlds benchmark: a circle of `n` of radius 10, each vehicle tied
/// to two neighbours each side, started at rest anywhere in a 40 × 40
/// square, following a leader that loops round a square of side 120 at 1
/// unit/s past four circles of radius 4, stepped at `rate_hz`.
pub fn load_circle(n: usize, rate_hz: f64, seed: u64) -> WorldSpec {
    let mut rng = SplitMix64::new(seed);
    let formation = FormationSpec::circle(n, 10.0, 2, 0.0);
    let vehicles = (0..n)
        .map(|_| VehicleState::at_rest(rng.uniform(-20.0, 20.0), rng.uniform(-20.0, 20.0), rng.uniform(-3.0, 3.0)))
        .collect();
    let square = [Vec2::new(-60.0, -60.0), Vec2::new(60.0, -60.0), Vec2::new(60.0, 60.0), Vec2::new(-60.0, 60.0)];
    let obstacles = square
        .iter()
        .enumerate()
        .map(|(i, &c)| (ObstacleId(i as u64 + 1), ObstacleShape::Circle { center: c * 0.5, radius: 4.0 }))
        .collect();
    WorldSpec {
        params: SimParameters { dt: 1.0 / rate_hz, ..SimParameters::default() },
        vehicles,
        formation,
        obstacles,
        leader_position: Vec2::zeros(),
        leader_mode: LeaderMode::Path { waypoints: square.to_vec(), speed: 1.0, looping: true },
        failures: Vec::new(),
    }
}

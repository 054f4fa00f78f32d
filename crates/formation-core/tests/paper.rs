//! The paper's claims, checked on its presets as numbers: settling times,
//! distances to the leader, clearances and contacts.

use formation_core::presets;
use formation_core::{SimEvent, World};

/// Runs a preset for its duration and returns the world, the smallest
/// clearance seen, and the last time the max formation error was 0.5 or more.
fn run(name: &str, seed: u64) -> (World, Option<f64>, f64, Vec<SimEvent>) {
    let info = presets::info(name).expect("preset exists");
    let mut world = World::new(presets::spec(name, seed).unwrap()).unwrap();
    let steps = (info.duration / world.params().dt).round() as u64;
    let mut min_clearance: Option<f64> = None;
    let mut last_unsettled = 0.0;
    let mut events = world.events().to_vec();
    for _ in 0..steps {
        world.step();
        let m = world.metrics();
        if let Some(c) = m.min_clearance {
            min_clearance = Some(min_clearance.map_or(c, |x| x.min(c)));
        }
        if m.formation_error_max >= 0.5 {
            last_unsettled = m.time;
        }
        events.extend(world.events().iter().cloned());
    }
    (world, min_clearance, last_unsettled, events)
}

#[test]
fn fig6_diamond_settles_from_random_starts() {
    for seed in 1..=5 {
        let (world, _, settled_by, _) = run("paper-fig6-diamond", seed);
        let m = world.metrics();
        eprintln!(
            "fig6 seed {seed}: settled (max error < 0.5) by {settled_by:.1} s, final max error {:.2e}",
            m.formation_error_max
        );
        assert!(m.formation_error_max < 0.01, "seed {seed}: final error {}", m.formation_error_max);
        assert!(settled_by < 90.0, "seed {seed}: still unsettled at {settled_by} s");
        assert_eq!(m.contacts, 0, "seed {seed}");
    }
}

#[test]
fn fig7_distances_to_the_leader_converge_to_the_offsets() {
    let (world, ..) = run("paper-fig6-diamond", 1);
    let q = world.leader_position();
    for (i, links) in world.formation().spec().vehicles.iter().enumerate() {
        let d = links.leader_offset.expect("every diamond vehicle sees the leader");
        let actual = q - world.handle_points().get(i);
        eprintln!(
            "fig7 vehicle {}: horizontal {:.4} (want {:.4}), vertical {:.4} (want {:.4})",
            i + 1,
            actual.x,
            d.x,
            actual.y,
            d.y
        );
        assert!((actual.x - d.x).abs() < 0.01 && (actual.y - d.y).abs() < 0.01);
    }
}

#[test]
fn fig8a_line_forms_with_only_vehicle_2_seeing_the_leader() {
    let (world, _, settled_by, _) = run("paper-fig8a-line", 1);
    let h = world.handle_points().to_vec();
    eprintln!("fig8a: settled by {settled_by:.1} s; handle points {:?}", h);
    assert!(settled_by < 200.0);
    // d_2VL0 = (15, 0) from the leader at (54, 19); d_21 = (10, 0), d_23 = (-10, 0).
    for (i, want) in [(0, (49.0, 19.0)), (1, (39.0, 19.0)), (2, (29.0, 19.0))] {
        assert!((h[i].x - want.0).abs() < 0.5 && (h[i].y - want.1).abs() < 0.5, "vehicle {}: {:?}", i + 1, h[i]);
    }
}

#[test]
fn fig8b_triangle_forms() {
    let (world, _, settled_by, _) = run("paper-fig8b-triangle", 1);
    eprintln!("fig8b: settled by {settled_by:.1} s, final max error {:.2e}", world.metrics().formation_error_max);
    assert!(settled_by < 120.0);
    assert!(world.metrics().formation_error_max < 0.01);
}

#[test]
fn fig9_rotation_brings_every_vehicle_round_and_without_it_the_rear_is_stuck() {
    let (on, on_clearance, on_settled, _) = run("paper-fig9-corner", 1);
    let (off, off_clearance, _, _) = run("paper-fig9-corner-no-rotation", 1);
    let (on_c, off_c) = (on_clearance.unwrap(), off_clearance.unwrap());
    let on_m = on.metrics();
    let off_m = off.metrics();
    eprintln!(
        "fig9 rotation on: final max error {:.2e}, re-formed by {on_settled:.0} s, smallest clearance {on_c:.2}, contacts {}",
        on_m.formation_error_max, on_m.contacts
    );
    eprintln!(
        "fig9 rotation off: final max error {:.1}, smallest clearance {off_c:.2}, contacts {}",
        off_m.formation_error_max, off_m.contacts
    );
    // With the rotation every vehicle comes round and nothing touches.
    assert!(on_m.formation_error_max < 0.5);
    assert_eq!(on_m.contacts, 0);
    assert!(on_c > 1.0);
    // Without it the rear vehicles are left behind, pressed against the block.
    assert!(off_m.formation_error_max > 20.0);
    assert!(off_c < 0.25 * on_c);
    let rear = off.formation_errors()[4];
    assert!(rear > 50.0, "the last vehicle should be left behind, error {rear}");
}

#[test]
fn fig10_circle_passes_without_contact_and_reforms() {
    let (world, clearance, settled_by, events) = run("paper-fig10-passage", 1);
    let m = world.metrics();
    eprintln!(
        "fig10: smallest clearance {:.2}, contacts {}, re-formed (max error < 0.5) by {settled_by:.0} s, final max error {:.2e}",
        clearance.unwrap(), m.contacts, m.formation_error_max
    );
    assert_eq!(m.contacts, 0, "{:?}", events);
    assert!(clearance.unwrap() > 0.0);
    assert!(m.formation_error_max < 0.5);
    assert!(world.leader().arrived);
}

#[test]
fn fig10_circle_squeezes_in_the_passage() {
    // Half-way up the second leg the circle (radius 10) is squeezed between
    // walls 24 apart: its east-west extent shrinks well below 20.
    let mut world = World::new(presets::spec("paper-fig10-passage", 1).unwrap()).unwrap();
    let mut narrowest = f64::INFINITY;
    for _ in 0..9000 {
        world.step();
        let q = world.leader_position();
        if (q.x - 40.0).abs() < 0.5 && q.y > 20.0 && q.y < 40.0 {
            let xs = world.handle_points().iter().map(|h| h.x);
            let width = xs.clone().fold(f64::MIN, f64::max) - xs.fold(f64::MAX, f64::min);
            narrowest = narrowest.min(width);
        }
    }
    eprintln!("fig10: narrowest east-west extent in the second leg {narrowest:.2} (circle diameter 20)");
    assert!(narrowest < 12.0);
}

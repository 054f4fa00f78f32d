//! The headless runner: a preset run to CSV and SVG, read back as a person
//! or a script would.

use formation_core::{presets, World};
use formation_server::headless;

#[test]
fn a_preset_run_writes_its_csv_and_plot() {
    let dir = std::env::temp_dir().join(format!("formation-headless-{}", std::process::id()));
    let mut world = World::new(presets::spec("paper-fig9-corner-no-rotation", 1).unwrap()).unwrap();
    let mut progress = 0;
    let t = headless::run_and_write(&mut world, "fig9", 200.0, 20, &dir, |_| progress += 1).unwrap();
    assert_eq!(progress, 100);
    assert_eq!(t.samples.len(), 101);

    let csv = std::fs::read_to_string(dir.join("fig9.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(header[..3], ["tick", "time", "vehicle"]);
    let rows: Vec<Vec<f64>> = lines.map(|l| l.split(',').map(|v| v.parse().unwrap()).collect()).collect();
    assert_eq!(rows.len(), 101 * 5);
    // The last row is vehicle 5 at tick 2000, and its handle point is where the world says.
    let last = rows.last().unwrap();
    assert_eq!((last[0], last[2]), (2000.0, 5.0));
    let h = world.handle_points().get(4);
    assert!((last[8] - h.x).abs() < 1e-9 && (last[9] - h.y).abs() < 1e-9);

    let metrics = std::fs::read_to_string(dir.join("fig9-metrics.csv")).unwrap();
    assert_eq!(metrics.lines().count(), 102);

    let svg = std::fs::read_to_string(dir.join("fig9.svg")).unwrap();
    assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
    assert_eq!(svg.matches("<polyline").count(), 1 + 5, "leader path and five trajectories");
    assert!(svg.contains("<polygon"), "the block is drawn");
    std::fs::remove_dir_all(&dir).unwrap();
}

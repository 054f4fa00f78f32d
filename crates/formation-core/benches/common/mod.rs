//! What the cost-target benches share: two worlds stepped in alternating
//! batches, each batch timed, the figure the median of the ratios of
//! neighbouring batches, so that a slow spell of the machine slows both
//! sides of a ratio alike.

use std::time::Instant;

use formation_core::World;

/// Whether this is `cargo test --benches` (no `--bench` argument): one
/// quick pass then, to show the bench runs.
pub fn quick() -> bool {
    !std::env::args().any(|a| a == "--bench")
}

/// The words on the command line: only the lines holding all of them.
pub fn only() -> Vec<String> {
    std::env::args().skip(1).filter(|a| !a.starts_with("--")).collect()
}

/// The median step of `off` and of `on`, seconds, and the median ratio
/// `on / off`, from batches of about 20 ms (for `n` vehicles), 30 a side
/// (2 when `quick`).
pub fn alternate(off: &mut World, on: &mut World, n: usize, quick: bool) -> (f64, f64, f64) {
    let steps = (2_000_000 / n).clamp(2, 20_000);
    let (steps, batches) = if quick { (steps.min(20), 2) } else { (steps, 30) };
    let (mut t_off, mut t_on, mut ratios) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..batches {
        let a = batch(off, steps);
        let b = batch(on, steps);
        t_off.push(a);
        t_on.push(b);
        ratios.push(b / a);
    }
    (median(t_off), median(t_on), median(ratios))
}

/// A step's time as the bench prints it.
pub fn time(s: f64) -> String {
    if s < 1e-3 {
        format!("{:.2} µs", s * 1e6)
    } else {
        format!("{:.2} ms", s * 1e3)
    }
}

fn batch(world: &mut World, steps: usize) -> f64 {
    let start = Instant::now();
    for _ in 0..steps {
        world.step();
    }
    start.elapsed().as_secs_f64() / steps as f64
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

//! `World::heap_bytes` against what the allocator really hands out for a
//! copy of a world: the budget of a session's history rests on it.

// Counting what the allocator hands out needs a `GlobalAlloc`, which is
// unsafe to implement; it only forwards to the system allocator.
#![allow(unsafe_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicIsize, Ordering};

use formation_core::{presets, World};

/// Counts the bytes held by this test binary's allocations.
struct Counting;

static HELD: AtomicIsize = AtomicIsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        HELD.fetch_add(layout.size() as isize, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        HELD.fetch_sub(layout.size() as isize, Ordering::Relaxed);
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// The bytes a copy of `world` took from the allocator, and its estimate.
fn copy_cost(world: &World) -> (usize, usize) {
    let before = HELD.load(Ordering::Relaxed);
    let copy = world.clone();
    let held = HELD.load(Ordering::Relaxed) - before;
    let estimate = copy.heap_bytes();
    drop(copy);
    (held as usize, estimate)
}

#[test]
fn the_estimate_of_a_copy_is_within_a_fifth_of_what_it_allocates() {
    let mut worlds: Vec<(String, World)> = ["paper-fig10-passage", "paper-fig9-corner", "paper-fig6-diamond"]
        .iter()
        .map(|p| (p.to_string(), World::new(presets::spec(p, 1).unwrap()).unwrap()))
        .collect();
    for (n, obstacles) in [(12, 0), (1_000, 20), (10_000, 200)] {
        worlds.push((
            format!("{n} vehicles, {obstacles} obstacles"),
            World::new(presets::scattered_circle(n, obstacles, 1)).unwrap(),
        ));
    }
    for (name, world) in &mut worlds {
        // A world that has stepped holds its contacts and scratch too.
        for _ in 0..50 {
            world.step();
        }
        let (held, estimate) = copy_cost(world);
        let ratio = estimate as f64 / held as f64;
        eprintln!("{name}: a copy holds {held} bytes, estimated {estimate}");
        assert!(
            (0.8..=1.25).contains(&ratio),
            "{name}: estimated {estimate} bytes, a copy allocated {held} ({ratio:.2})"
        );
    }
}

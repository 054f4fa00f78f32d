//! A `Parallel` runner on scoped threads, for the tests and the benchmark
//! (the core itself starts no thread).

use formation_core::{Job, Parallel};

/// Runs a step's shares on scoped threads, one each, up to this many.
pub struct Scoped(pub usize);

impl Parallel for Scoped {
    fn threads(&self) -> usize {
        self.0
    }
    fn run(&self, jobs: Vec<Job<'_>>) {
        std::thread::scope(|s| {
            for job in jobs {
                s.spawn(job);
            }
        });
    }
}

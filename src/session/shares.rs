//! Stepping one large world on several cores: the core cuts a step of a
//! world of at least 16,384 vehicles into contiguous shares and asks a
//! [`Parallel`] runner to run them; this is the server's runner. The first
//! share runs on the thread that steps the session and the others on
//! scoped threads started for the step, so that no share outlives its
//! step and nothing waits in a queue behind other sessions' work. The
//! shares change no bit of the result (the core's tests hold every
//! split to the one-thread trajectory).
//!
//! A thread costs some tens of microseconds to start; a share is at least
//! 8,192 vehicles, about half a millisecond of work, so the start is a few
//! per cent of the step it speeds up.

use std::sync::Mutex;

use formation_core::{Job, Parallel};

/// Runs a step's shares on up to `threads` threads, the caller's among them.
#[derive(Debug, Clone, Copy)]
pub struct StepShares {
    threads: usize,
}

impl StepShares {
    /// A runner for `threads` threads, or `None` for one (a world then
    /// steps whole, on the caller's thread).
    pub fn new(threads: usize) -> Option<Self> {
        (threads > 1).then_some(StepShares { threads })
    }
}

impl Parallel for StepShares {
    fn threads(&self) -> usize {
        self.threads
    }

    fn run<'a>(&self, jobs: Vec<Job<'a>>) {
        let mut jobs = jobs.into_iter();
        let Some(first) = jobs.next() else { return };
        // Each job is taken from its slot only once its thread runs, so a
        // thread that cannot start leaves the job to the caller.
        let rest: Vec<Mutex<Option<Job<'a>>>> = jobs.map(|j| Mutex::new(Some(j))).collect();
        fn take<'a>(slot: &Mutex<Option<Job<'a>>>) -> Option<Job<'a>> {
            slot.lock().unwrap_or_else(|p| p.into_inner()).take()
        }
        std::thread::scope(|s| {
            for (k, slot) in rest.iter().enumerate() {
                let started =
                    std::thread::Builder::new().name(format!("step-share-{}", k + 1)).spawn_scoped(s, move || {
                        if let Some(job) = take(slot) {
                            job();
                        }
                    });
                if let Err(e) = started {
                    tracing::warn!(error = %e, "could not start a step-share thread; running the share here");
                    if let Some(job) = take(slot) {
                        job();
                    }
                }
            }
            first();
        });
    }
}

//! Bulk stepping off the async runtime: an unthrottled session's slices
//! and an advance's steps run on a few threads of their own, at nice 10,
//! so that sessions that step as fast as they can never take the
//! runtime's threads from the paced ones (whose ticks would be late), and
//! when the cores are full the kernel gives the paced sessions first call.
//! The session's task moves its actor to one of these threads for a slice
//! and takes it back when the slice is done.

use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{channel, Sender};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Duration;

type Job = Box<dyn FnOnce() + Send>;

/// How much lower than the sessions' threads the bulk threads run.
const NICE: i32 = 10;

static POOL: OnceLock<Option<Sender<Job>>> = OnceLock::new();

/// CPU time the bulk threads have spent on their jobs, nanoseconds.
static CPU_NANOS: AtomicU64 = AtomicU64::new(0);

/// CPU time the bulk threads have spent on their jobs since the process
/// started (admission leaves it out of the server's load: it takes only
/// what the paced sessions leave).
pub fn cpu_time() -> Duration {
    Duration::from_nanos(CPU_NANOS.load(Ordering::Relaxed))
}

/// Counts CPU time spent at the bulk threads' priority on threads of
/// their own (an experiment's), so that admission leaves it out too.
pub fn count_cpu(spent: Duration) {
    CPU_NANOS.fetch_add(spent.as_nanos() as u64, Ordering::Relaxed);
}

/// The threads, one per core, started on first use; `None` if none could
/// be started (bulk work then runs on the caller's thread).
fn pool() -> Option<&'static Sender<Job>> {
    POOL.get_or_init(|| {
        let (tx, rx) = channel::<Job>();
        let rx = Arc::new(Mutex::new(rx));
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
        let mut started = 0;
        for i in 0..threads {
            let rx = rx.clone();
            let spawned = std::thread::Builder::new().name(format!("bulk-step-{i}")).spawn(move || {
                crate::os::nice_this_thread(NICE);
                loop {
                    // The lock is held only while waiting for a job.
                    let job = match rx.lock() {
                        Ok(rx) => rx.recv(),
                        Err(_) => return,
                    };
                    match job {
                        Ok(job) => {
                            let before = crate::os::thread_cpu_time();
                            job();
                            let spent = crate::os::thread_cpu_time().saturating_sub(before);
                            CPU_NANOS.fetch_add(spent.as_nanos() as u64, Ordering::Relaxed);
                        }
                        Err(_) => return,
                    }
                }
            });
            match spawned {
                Ok(_) => started += 1,
                Err(e) => tracing::warn!(error = %e, "could not start a bulk-stepping thread"),
            }
        }
        (started > 0).then_some(tx)
    })
    .as_ref()
}

/// Runs `f` on a bulk-stepping thread (inside the caller's runtime
/// context) and waits for it without blocking the runtime. A panic in `f`
/// comes back as a panic here, so the session's supervisor sees it.
pub(super) async fn run<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> T {
    let (tx, rx) = tokio::sync::oneshot::channel();
    let runtime = tokio::runtime::Handle::current();
    let job: Job = Box::new(move || {
        let _context = runtime.enter();
        let _ = tx.send(std::panic::catch_unwind(AssertUnwindSafe(f)));
    });
    match pool() {
        Some(p) => {
            if let Err(e) = p.send(job) {
                (e.0)();
            }
        }
        None => job(),
    }
    match rx.await {
        Ok(Ok(out)) => out,
        Ok(Err(panic)) => std::panic::resume_unwind(panic),
        Err(_) => panic!("a bulk-stepping thread dropped its work"),
    }
}

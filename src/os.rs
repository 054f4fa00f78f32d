//! The operating system calls that std does not offer, and the only module
//! of the service with `unsafe` code (the workspace's lints deny it
//! everywhere else): a thread's own priority, a signal to a child, the
//! clock's tick rate, CPU clocks. Each call acts on what the caller names and nothing
//! else; off Linux (or Unix) they do nothing.
#![allow(unsafe_code)]

/// Raises the soft limit on open files to the hard limit, so that a server
/// with thousands of sockets does not run out. Returns the limit in force
/// (0 when it cannot be read).
pub fn raise_fd_limit() -> u64 {
    rlimit::increase_nofile_limit(u64::MAX)
        .or_else(|_| rlimit::Resource::NOFILE.get().map(|(soft, _)| soft))
        .unwrap_or(0)
}

/// Lowers the calling thread's priority to nice `n` (on Linux a thread's
/// nice value is its own, so other threads keep theirs).
pub fn nice_this_thread(n: i32) {
    #[cfg(target_os = "linux")]
    // SAFETY: setpriority with the calling thread's own id acts on that
    // thread only.
    unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        libc::setpriority(libc::PRIO_PROCESS, tid, n);
    }
    #[cfg(not(target_os = "linux"))]
    let _ = n;
}

/// Moves the calling thread to `SCHED_IDLE`: it runs only on cores that
/// nothing else wants (Linux; the policy is the thread's own).
pub fn idle_this_thread() {
    #[cfg(target_os = "linux")]
    // SAFETY: sched_setscheduler with pid 0 acts on the calling thread only,
    // and reads only the parameter we pass.
    unsafe {
        let param = libc::sched_param { sched_priority: 0 };
        libc::sched_setscheduler(0, libc::SCHED_IDLE, &param);
    }
}

/// Sends SIGTERM to the process `pid` (a child the caller started): the
/// graceful shutdown, where `Child::kill` would be SIGKILL.
///
/// # Errors
///
/// The process is gone, or is not the caller's to signal.
pub fn terminate(pid: u32) -> std::io::Result<()> {
    #[cfg(unix)]
    {
        // 0 and -1 would signal a whole group, or every process we may.
        let pid = libc::pid_t::try_from(pid)
            .ok()
            .filter(|&p| p > 0)
            .ok_or_else(|| std::io::Error::other(format!("no process {pid}")))?;
        // SAFETY: kill reads nothing of ours; it signals the process named.
        if unsafe { libc::kill(pid, libc::SIGTERM) } != 0 {
            return Err(std::io::Error::last_os_error());
        }
        Ok(())
    }
    #[cfg(not(unix))]
    {
        let _ = pid;
        Err(std::io::Error::other("SIGTERM is a Unix signal"))
    }
}

/// The kernel's clock ticks per second (`_SC_CLK_TCK`), the unit of the
/// CPU times in `/proc/PID/stat`; 100 where it cannot be read.
pub fn clock_ticks_per_second() -> f64 {
    #[cfg(unix)]
    {
        // SAFETY: sysconf has no preconditions.
        let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
        if hz > 0 {
            return hz as f64;
        }
    }
    100.0
}

/// CPU time the calling thread has used (`CLOCK_THREAD_CPUTIME_ID`); zero
/// where it cannot be read.
pub fn thread_cpu_time() -> std::time::Duration {
    cpu_clock(CpuClock::Thread)
}

/// CPU time the whole process has used, all its threads together
/// (`CLOCK_PROCESS_CPUTIME_ID`); zero where it cannot be read.
pub fn process_cpu_time() -> std::time::Duration {
    cpu_clock(CpuClock::Process)
}

enum CpuClock {
    Thread,
    Process,
}

fn cpu_clock(which: CpuClock) -> std::time::Duration {
    #[cfg(unix)]
    {
        let id = match which {
            CpuClock::Thread => libc::CLOCK_THREAD_CPUTIME_ID,
            CpuClock::Process => libc::CLOCK_PROCESS_CPUTIME_ID,
        };
        let mut t = libc::timespec { tv_sec: 0, tv_nsec: 0 };
        // SAFETY: clock_gettime writes only the timespec we pass it.
        if unsafe { libc::clock_gettime(id, &mut t) } == 0 {
            return std::time::Duration::new(t.tv_sec as u64, t.tv_nsec as u32);
        }
    }
    #[cfg(not(unix))]
    let _ = which;
    std::time::Duration::ZERO
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_fd_limit_is_raised_to_the_hard_limit() {
        let limit = super::raise_fd_limit();
        let (soft, hard) = rlimit::Resource::NOFILE.get().unwrap();
        assert_eq!(limit, soft);
        assert!(soft <= hard && soft >= 64, "soft {soft}, hard {hard}");
    }

    #[test]
    fn a_signal_to_no_process_is_an_error() {
        assert!(super::terminate(u32::MAX).is_err());
        assert!(super::terminate(0).is_err(), "0 would signal the whole group");
        assert!(super::clock_ticks_per_second() > 0.0);
    }

    #[test]
    fn cpu_clocks_count_work_done() {
        let (thread, process) = (super::thread_cpu_time(), super::process_cpu_time());
        let mut x = 1u64;
        let start = std::time::Instant::now();
        while start.elapsed() < std::time::Duration::from_millis(30) {
            x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
        }
        assert!(super::thread_cpu_time() > thread, "the thread's clock moved ({x})");
        assert!(super::process_cpu_time() > process, "the process's clock moved");
    }
}

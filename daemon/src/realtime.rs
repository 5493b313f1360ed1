//! Real-time settings for the hard-real-time thread: CPU pinning,
//! SCHED_FIFO and mlockall. Each is optional; where the system refuses one,
//! a warning says what to change and the loop runs without it.

use config::RealtimeConfig;

pub fn apply(cfg: &RealtimeConfig) {
    if cfg.cpu >= 0 {
        // SAFETY: cpu_set_t is plain data; sched_setaffinity(0) acts on this thread.
        let ok = unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            libc::CPU_SET(cfg.cpu as usize, &mut set);
            libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) == 0
        };
        if ok {
            tracing::info!(cpu = cfg.cpu, "hard-real-time thread pinned");
        } else {
            tracing::warn!(cpu = cfg.cpu, error = %std::io::Error::last_os_error(), "could not pin the hard-real-time thread; running unpinned (check realtime.cpu)");
        }
    }
    if cfg.sched_fifo_priority > 0 {
        let param = libc::sched_param {
            sched_priority: cfg.sched_fifo_priority as i32,
        };
        // SAFETY: pthread_self is this thread; param lives across the call.
        let rc =
            unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
        if rc == 0 {
            tracing::info!(priority = cfg.sched_fifo_priority, "SCHED_FIFO enabled");
        } else {
            tracing::warn!(priority = cfg.sched_fifo_priority, error = %std::io::Error::from_raw_os_error(rc),
                "SCHED_FIFO refused; running with normal scheduling (grant CAP_SYS_NICE or LimitRTPRIO in the systemd unit)");
        }
    }
    if cfg.mlockall {
        // SAFETY: mlockall has no memory-safety preconditions.
        let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        if rc == 0 {
            tracing::info!("memory locked (mlockall)");
        } else {
            tracing::warn!(error = %std::io::Error::last_os_error(),
                "mlockall refused; pages may be swapped (grant CAP_IPC_LOCK or raise LimitMEMLOCK)");
        }
    }
}

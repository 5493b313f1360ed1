//! Real-time settings for the hard-real-time thread: CPU pinning,
//! SCHED_FIFO and mlockall; SCHED_FIFO for the simulated camera's thread too. Each is optional; where the system refuses one,
//! a warning says what to change and the loop runs without it.

use config::RealtimeConfig;

/// SCHED_FIFO at `priority` for the calling thread (`what` names it in the
/// log, `key` is the setting); 0 leaves it under normal scheduling. A
/// refusal is one warning that names the setting.
pub fn sched_fifo(priority: u32, what: &str, key: &str) {
    if priority == 0 {
        return;
    }
    let param = libc::sched_param {
        sched_priority: priority as i32,
    };
    // SAFETY: pthread_self is this thread; param lives across the call.
    let rc = unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
    if rc == 0 {
        tracing::info!(priority, thread = what, "SCHED_FIFO enabled");
    } else {
        tracing::warn!(priority, thread = what, error = %std::io::Error::from_raw_os_error(rc),
            "{key} = {priority}: SCHED_FIFO refused; running with normal scheduling (run as root, grant CAP_SYS_NICE or LimitRTPRIO as deploy/pwfcd.service does, or set {key} = 0)");
    }
}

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
    sched_fifo(
        cfg.sched_fifo_priority,
        "hard-real-time",
        "realtime.sched_fifo_priority",
    );
    if cfg.mlockall {
        // SAFETY: mlockall has no memory-safety preconditions.
        let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        if rc == 0 {
            tracing::info!("memory locked (mlockall)");
        } else {
            tracing::warn!(error = %std::io::Error::last_os_error(),
                "realtime.mlockall = true: mlockall refused; pages may be swapped (run as root, grant CAP_IPC_LOCK or LimitMEMLOCK=infinity as deploy/pwfcd.service does, or set realtime.mlockall = false)");
        }
    }
}

//! Waiting on CLOCK_MONOTONIC: sleep to an absolute deadline.

use protocol::monotonic_ns;

/// Sleep until an absolute CLOCK_MONOTONIC time (no drift from relative sleeps).
pub fn sleep_until(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    // SAFETY: ts outlives the call; TIMER_ABSTIME needs no remainder pointer.
    unsafe {
        while libc::clock_nanosleep(
            libc::CLOCK_MONOTONIC,
            libc::TIMER_ABSTIME,
            &ts,
            std::ptr::null_mut(),
        ) == libc::EINTR
        {}
    }
}

/// Frame slots on an absolute grid: `start + k·period`. A caller that falls
/// more than a slot behind skips the lost slots rather than bursting.
pub struct Pacer {
    start: u64,
    period: u64,
    k: u64,
}

impl Pacer {
    pub fn new(period_ns: u64) -> Pacer {
        Pacer {
            start: monotonic_ns() + period_ns,
            period: period_ns,
            k: 0,
        }
    }

    /// Wait for the next slot; returns how late the wake-up was, ns.
    pub fn wait(&mut self) -> u64 {
        let now = monotonic_ns();
        if now > self.start + (self.k + 1) * self.period {
            self.k = (now - self.start) / self.period;
        }
        let deadline = self.start + self.k * self.period;
        sleep_until(deadline);
        self.k += 1;
        monotonic_ns().saturating_sub(deadline)
    }
}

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

    /// Wait for the next slot; returns how late the wake-up was (ns) and
    /// how many slots were skipped because the caller came too late for them.
    pub fn wait(&mut self) -> (u64, u64) {
        let now = monotonic_ns();
        let mut skipped = 0;
        if now > self.start + (self.k + 1) * self.period {
            let k = (now - self.start) / self.period;
            skipped = k - self.k;
            self.k = k;
        }
        let deadline = self.start + self.k * self.period;
        sleep_until(deadline);
        self.k += 1;
        (monotonic_ns().saturating_sub(deadline), skipped)
    }

    /// The time of the slot `back` slots before the one [`wait`](Self::wait)
    /// last returned for (0: that slot itself).
    pub fn slot_ns(&self, back: u64) -> u64 {
        self.start + (self.k - 1).saturating_sub(back) * self.period
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A caller that stalls for about five periods skips those slots (and
    /// says how many) instead of bursting through them.
    #[test]
    fn a_stall_skips_its_slots() {
        let period = 2_000_000;
        let mut p = Pacer::new(period);
        assert_eq!(p.wait().1, 0);
        assert_eq!(p.wait().1, 0);
        std::thread::sleep(std::time::Duration::from_nanos(5 * period + period / 2));
        let (_, skipped) = p.wait();
        assert!((4..=7).contains(&skipped), "skipped {skipped}");
        // Without the skip the next slots would all lie in the past and
        // come due at once, each 3–5 periods late. (Asserted on the lateness
        // the pacer reports rather than on how long the call slept: CI on
        // 2026-12-17 descheduled the test between its clock reads.)
        // The skipped slots lie on the grid just before the one waited for.
        let now = p.slot_ns(0);
        assert_eq!(now - p.slot_ns(skipped), skipped * period);
        let (late, skipped) = p.wait();
        assert_eq!(skipped, 0, "back on the grid");
        assert_eq!(p.slot_ns(0) - now, period, "the next slot");
        assert!(
            late < 2 * period,
            "the next slot is a period on, not a burst: {late} ns late"
        );
    }
}

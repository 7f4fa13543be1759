//! One monotonic nanosecond clock for every process.
//!
//! `CLOCK_MONOTONIC` is system-wide on Linux, so a time stamped by `acquire`
//! can be subtracted from a time read in `robot` to give the loop latency.

/// Nanoseconds on the system-wide monotonic clock.
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `ts` is a valid out-pointer; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Sleeps until the absolute monotonic time `t_ns` (returns at once if it has
/// passed). Absolute deadlines do not drift the way repeated relative sleeps do.
pub fn sleep_until_ns(t_ns: u64) {
    let ts = libc::timespec { tv_sec: (t_ns / 1_000_000_000) as libc::time_t, tv_nsec: (t_ns % 1_000_000_000) as libc::c_long };
    loop {
        // SAFETY: valid timespec, null remainder is allowed with TIMER_ABSTIME.
        let rc = unsafe { libc::clock_nanosleep(libc::CLOCK_MONOTONIC, libc::TIMER_ABSTIME, &ts, std::ptr::null_mut()) };
        if rc != libc::EINTR {
            return;
        }
    }
}

/// Seconds between two clock readings, `later - earlier`, signed.
pub fn seconds_between(earlier_ns: u64, later_ns: u64) -> f64 {
    (later_ns as i128 - earlier_ns as i128) as f64 * 1e-9
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clock_is_monotonic_and_sleep_until_waits() {
        let t0 = now_ns();
        sleep_until_ns(t0 + 2_000_000);
        let t1 = now_ns();
        assert!(t1 >= t0 + 2_000_000, "slept {} ns", t1 - t0);
        assert!((seconds_between(t0, t1) - (t1 - t0) as f64 * 1e-9).abs() < 1e-12);
    }
}

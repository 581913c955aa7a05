//! The calling thread's CPU time, for the per-stage figures: on a machine with more busy
//! threads than cores (two workers and the writing thread on two cores, say) a stage timed by
//! the wall clock also counts the time its thread waited for a core, which is the other
//! stages' work, not its own.

use std::time::Duration;

/// A reading of the calling thread's CPU clock; [`ThreadTime::elapsed`] on the same thread
/// is the CPU time spent since.
#[derive(Clone, Copy, Debug)]
pub(crate) struct ThreadTime(Duration);

impl ThreadTime {
    pub(crate) fn now() -> Self {
        ThreadTime(thread_cpu())
    }

    pub(crate) fn elapsed(&self) -> Duration {
        thread_cpu().saturating_sub(self.0)
    }
}

#[cfg(unix)]
fn thread_cpu() -> Duration {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; the call writes only it.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return wall();
    }
    Duration::new(
        ts.tv_sec.max(0) as u64,
        ts.tv_nsec.clamp(0, 999_999_999) as u32,
    )
}

#[cfg(not(unix))]
fn thread_cpu() -> Duration {
    wall()
}

/// The wall clock since the first call, where no thread CPU clock is to be had.
fn wall() -> Duration {
    static START: std::sync::OnceLock<std::time::Instant> = std::sync::OnceLock::new();
    START.get_or_init(std::time::Instant::now).elapsed()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_thread_that_sleeps_spends_no_cpu_and_one_that_works_does() {
        let t = ThreadTime::now();
        let w = std::time::Instant::now();
        std::thread::sleep(Duration::from_millis(50));
        assert!(w.elapsed() >= Duration::from_millis(50));
        assert!(t.elapsed() < Duration::from_millis(25), "{:?}", t.elapsed());
        let t = ThreadTime::now();
        let w = std::time::Instant::now();
        let mut x = 0u64;
        while w.elapsed() < Duration::from_millis(30) {
            x = std::hint::black_box(x.wrapping_mul(31).wrapping_add(7));
        }
        assert!(t.elapsed() > Duration::ZERO, "{x}");
        assert!(t.elapsed() <= w.elapsed() + Duration::from_millis(5));
    }
}

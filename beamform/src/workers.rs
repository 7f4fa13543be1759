//! The worker threads a plan runs on.

use crate::error::BeamformError;

/// The plan's worker threads (`threads` 0: one per core), under SCHED_IDLE
/// (`idle`) or `nicer_by` steps nicer than the stage.
pub(crate) fn worker_pool(threads: usize, name: &'static str, idle: bool, nicer_by: i32) -> Result<rayon::ThreadPool, BeamformError> {
    let threads = if threads == 0 { std::thread::available_parallelism().map_or(1, |n| n.get()) } else { threads };
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(move |i| format!("{name}-{i}"))
        .start_handler(move |_| {
            #[cfg(target_os = "linux")]
            if idle {
                let param = libc::sched_param { sched_priority: 0 };
                // SAFETY: a plain syscall on the calling thread (0: itself).
                unsafe { libc::sched_setscheduler(0, libc::SCHED_IDLE, &param) };
            }
            #[cfg(target_os = "linux")]
            if nicer_by > 0 {
                // SAFETY: plain syscalls on the calling thread (0: itself);
                // raising one's own niceness is always allowed.
                unsafe {
                    let own = libc::getpriority(libc::PRIO_PROCESS, 0);
                    libc::setpriority(libc::PRIO_PROCESS, 0, (own + nicer_by).min(19));
                }
            }
        })
        .build()
        .map_err(|e| BeamformError::Threads(e.to_string()))
}

//! Process-wide settings: the tokio runtime, and for libtorch's sake its intra-op thread count
//! and glibc malloc's handling of freed memory. Every `tap` process calls [`keep_freed_memory`] first, and each
//! role [`set_torch_threads`] for how it uses the machine.

/// How a process uses the machine, for its libtorch thread count.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TorchThreads {
    /// Shares the cores with other roles: `tap train` (every role in one process), actors and
    /// evaluators (many small inference calls, often several processes per host).
    Shared,
    /// Has the host to itself: `tap learner`.
    Alone,
}

/// Sets libtorch's intra-op threads for this process: `run.torch_threads` when given, else
/// `OMP_NUM_THREADS` when set (libtorch reads it), else one thread for a [`TorchThreads::Shared`]
/// process and libtorch's default for a learner alone.
///
/// Why one: libtorch's OpenMP threads wait for each other at every parallel operation, so a
/// core taken by an actor stalls the whole team. Measured on a 2-core machine (`tap train` of
/// the CircleSquare CrossQ config at a fixed UTD of 3.5, four alternated 100-120 s pairs;
/// `docs/design-decisions.md`, "One libtorch thread where roles share cores"): 69 ms per update
/// with one thread against 100 ms with libtorch's default of two (92.7 ms with two and
/// `OMP_WAIT_POLICY=PASSIVE`).
pub fn set_torch_threads(configured: usize, process: TorchThreads) {
    let omp_set = std::env::var_os("OMP_NUM_THREADS").is_some();
    if let Some(n) = torch_threads(configured, process, omp_set) {
        tch::set_num_threads(i32::try_from(n).unwrap_or(i32::MAX));
    }
    tracing::debug!(
        threads = tch::get_num_threads(),
        "libtorch intra-op threads"
    );
}

/// The thread count [`set_torch_threads`] sets, `None` for libtorch's own choice.
fn torch_threads(configured: usize, process: TorchThreads, omp_set: bool) -> Option<usize> {
    match configured {
        0 => (process == TorchThreads::Shared && !omp_set).then_some(1),
        n => Some(n),
    }
}

/// Tells glibc malloc to keep freed memory in the process instead of handing it back to the
/// kernel at once: big blocks stay on the heap (mmap threshold 32 MiB, glibc's own ceiling for
/// its adaptive threshold) and the heap top is trimmed only past 1 GiB of free space.
///
/// Why: libtorch mallocs and frees every intermediate tensor of an update, and with glibc's
/// defaults the same pages went back to the kernel and were faulted in and zeroed again on
/// every update: a 200-update `tap bench learner` run of the CircleSquare CrossQ config took
/// 216k page faults and 1.0 s of system time, against 23k and 0.1 s with these settings
/// (`docs/design-decisions.md`, "Freed heap pages kept"). The price is a resident set that
/// stays at its peak.
/// Malloc settings the user gives in `GLIBC_TUNABLES` win: then nothing is changed.
pub fn keep_freed_memory() {
    if std::env::var("GLIBC_TUNABLES").is_ok_and(|t| t.contains("glibc.malloc.")) {
        return;
    }
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        const MMAP_THRESHOLD: libc::c_int = 32 << 20;
        const TRIM_THRESHOLD: libc::c_int = 1 << 30;
        const TOP_PAD: libc::c_int = 64 << 20;
        // SAFETY: mallopt only changes allocator parameters; it is called before any other
        // thread exists, and an unaccepted value is refused (returns 0), not undefined.
        let accepted = unsafe {
            [
                libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD),
                libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD),
                libc::mallopt(libc::M_TOP_PAD, TOP_PAD),
            ]
        };
        if accepted.contains(&0) {
            eprintln!(
                "tap: glibc refused a malloc setting (mallopt results {accepted:?}); \
                 the refused ones keep glibc's defaults"
            );
        }
    }
}

/// The process's one multi-thread tokio runtime (zenoh needs a multi-thread runtime).
pub fn runtime() -> std::io::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
}

#[cfg(test)]
mod tests {
    use super::{torch_threads, TorchThreads};

    #[test]
    fn the_thread_count_follows_the_config_then_the_environment_then_the_role() {
        // A configured count always wins.
        assert_eq!(torch_threads(3, TorchThreads::Shared, true), Some(3));
        assert_eq!(torch_threads(3, TorchThreads::Alone, false), Some(3));
        // Unset: the user's OMP_NUM_THREADS stays in charge.
        assert_eq!(torch_threads(0, TorchThreads::Shared, true), None);
        assert_eq!(torch_threads(0, TorchThreads::Alone, true), None);
        // Neither: one thread where roles share the cores, libtorch's default alone.
        assert_eq!(torch_threads(0, TorchThreads::Shared, false), Some(1));
        assert_eq!(torch_threads(0, TorchThreads::Alone, false), None);
    }
}

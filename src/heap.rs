//! The process's heap: live bytes counted by a wrapper around the system allocator, so
//! `tap bench env` can report what an environment costs exactly (resident-set growth hides
//! memory the allocator reuses; one relaxed atomic add per allocation and free), and glibc
//! malloc's settings for libtorch's allocation pattern.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

static LIVE: AtomicUsize = AtomicUsize::new(0);

/// The system allocator, counting live bytes.
pub struct CountingAllocator;

// SAFETY: every call is forwarded to `System` unchanged; only a counter is updated.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            LIVE.fetch_add(layout.size(), Ordering::Relaxed);
        }
        p
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc_zeroed(layout) };
        if !p.is_null() {
            LIVE.fetch_add(layout.size(), Ordering::Relaxed);
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) };
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        if !p.is_null() {
            LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
            LIVE.fetch_add(new_size, Ordering::Relaxed);
        }
        p
    }
}

/// Bytes currently allocated through Rust's allocator (not libtorch's own).
pub fn live_bytes() -> usize {
    LIVE.load(Ordering::Relaxed)
}

/// Tells glibc malloc to keep freed memory in the process instead of handing it back to the
/// kernel at once: big blocks stay on the heap (mmap threshold 32 MiB, glibc's own ceiling for
/// its adaptive threshold) and the heap top is trimmed only past 1 GiB of free space.
///
/// Why: libtorch mallocs and frees every intermediate tensor of an update, and with glibc's
/// defaults the same pages went back to the kernel and were faulted in and zeroed again on
/// every update: a 200-update `tap bench learner` run of the CircleSquare CrossQ config took
/// 216k page faults and 1.0 s of system time, against 23k and 0.1 s with these settings
/// (ninth session, `docs/benchmarks.md`). The price is a resident set that stays at its peak.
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

#[cfg(test)]
mod tests {
    #[test]
    fn counts_what_is_alive() {
        let before = super::live_bytes();
        let v = vec![0u8; 1 << 20];
        let during = super::live_bytes();
        drop(v);
        let after = super::live_bytes();
        // Other test threads allocate too; a megabyte stands out.
        assert!(
            during >= before + (1 << 20) - (1 << 16),
            "{before} {during}"
        );
        assert!(after + (1 << 19) < during, "{during} {after}");
    }
}

//! The process's live heap bytes, counted by a wrapper around the system allocator, so
//! `tap bench env` can report what an environment costs exactly (resident-set growth hides
//! memory the allocator reuses). It costs a relaxed atomic add per allocation and free, so only
//! a benchmark build of `tap` (`cargo build --release --features bench-alloc`) installs it.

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

/// Bytes currently allocated through Rust's allocator (not libtorch's own); `None` where the
/// process does not count them (the counting allocator is not installed).
pub fn live_bytes() -> Option<usize> {
    match LIVE.load(Ordering::Relaxed) {
        0 => None,
        n => Some(n),
    }
}

#[cfg(test)]
mod tests {
    #[global_allocator]
    static COUNTING: super::CountingAllocator = super::CountingAllocator;

    #[test]
    fn counts_what_is_alive() {
        let live = || super::live_bytes().expect("the test binary counts");
        let before = live();
        let v = vec![0u8; 1 << 20];
        let during = live();
        drop(v);
        let after = live();
        // Other test threads allocate too; a megabyte stands out.
        assert!(
            during >= before + (1 << 20) - (1 << 16),
            "{before} {during}"
        );
        assert!(after + (1 << 19) < during, "{during} {after}");
    }
}

//! A global allocator that counts the allocations and frees of the threads
//! that ask to be watched: the proof that the hard-real-time path allocates
//! nothing. A test binary installs it with
//! `#[global_allocator] static A: CountingAllocator = CountingAllocator;`
//! and brackets the code under test with [`watch`] / [`unwatch`].

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

pub struct CountingAllocator;

thread_local! {
    static WATCHING: Cell<bool> = const { Cell::new(false) };
}
static EVENTS: AtomicU64 = AtomicU64::new(0);

fn note() {
    // try_with: thread-locals may be gone while a thread shuts down.
    let _ = WATCHING.try_with(|w| {
        if w.get() {
            EVENTS.fetch_add(1, Ordering::Relaxed);
        }
    });
}

// SAFETY: every call is forwarded unchanged to the system allocator.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note();
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        note();
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// Count this thread's allocations and frees from now on.
pub fn watch() {
    WATCHING.with(|w| w.set(true));
}

/// Stop counting this thread's.
pub fn unwatch() {
    WATCHING.with(|w| w.set(false));
}

/// Allocations + frees counted since the last call, on all watched threads.
pub fn take_events() -> u64 {
    EVENTS.swap(0, Ordering::Relaxed)
}

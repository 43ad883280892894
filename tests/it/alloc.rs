//! A counting global allocator for this test binary: `peak_bytes` measures the most heap one
//! closure held at once on the calling thread, so a test can assert that a parser rejects a lying
//! header without allocating for it (a property that milliseconds only hint at).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

pub struct Counting;

thread_local! {
    // Const-initialised cells: reading them never allocates, so the allocator cannot recurse.
    static TRACKING: Cell<bool> = const { Cell::new(false) };
    static LIVE: Cell<isize> = const { Cell::new(0) };
    static PEAK: Cell<isize> = const { Cell::new(0) };
}

fn note(delta: isize) {
    // `try_with`: allocations can happen while thread-locals are being torn down.
    let on = TRACKING.try_with(Cell::get).unwrap_or(false);
    if on {
        let live = LIVE.with(|l| {
            let v = l.get() + delta;
            l.set(v);
            v
        });
        PEAK.with(|p| p.set(p.get().max(live)));
    }
}

// SAFETY: every call forwards to the system allocator unchanged; only bookkeeping is added.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            note(layout.size() as isize);
        }
        p
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc_zeroed(layout) };
        if !p.is_null() {
            note(layout.size() as isize);
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) };
        note(-(layout.size() as isize));
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        if !p.is_null() {
            note(new_size as isize - layout.size() as isize);
        }
        p
    }
}

/// Runs `f` and returns its result with the peak bytes it held at once on this thread (frees of
/// memory allocated before the call can make the running total dip below zero; the peak is
/// measured from the starting point, so they never hide an allocation).
pub fn peak_bytes<R>(f: impl FnOnce() -> R) -> (R, usize) {
    LIVE.with(|l| l.set(0));
    PEAK.with(|p| p.set(0));
    TRACKING.with(|t| t.set(true));
    let r = f();
    TRACKING.with(|t| t.set(false));
    (r, PEAK.with(Cell::get).max(0) as usize)
}

#[test]
fn peak_bytes_sees_a_large_allocation_and_ignores_other_threads() {
    let (v, peak) = peak_bytes(|| vec![1u8; 8 << 20]);
    assert!(peak >= 8 << 20, "{peak}");
    drop(v);
    let (_, peak) = peak_bytes(|| {
        std::thread::scope(|s| {
            s.spawn(|| drop(std::hint::black_box(vec![0u8; 64 << 20])));
        })
    });
    assert!(
        peak < 1 << 20,
        "another thread's allocation was counted: {peak}"
    );
}

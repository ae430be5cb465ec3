//! The real-time path allocates nothing: after the problem is built, a guidance step
//! (field query, constraint rows, dense solve, check) makes no heap allocation. The
//! clarabel fallback is the one exception: clarabel 0.11's `solve` resets its nested
//! timer maps (`timers.rs`, `InnerTimer::reset` clears a map whose entries own maps), so
//! it allocates exactly one small node per call and frees it again. A counting global
//! allocator sees every allocation of this test binary, so any allocation we add fails
//! the test.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use guidance::testing::PlaneField;
use guidance::vec3;
use guidance::{GuidanceQp, GuidanceSettings, Method, Outcome, Tool};

struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::SeqCst);
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::SeqCst);
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn a_guidance_step_allocates_nothing() {
    let tool = Tool::stick(0.1, 0.002, 32).unwrap();
    let mut qp =
        GuidanceQp::rigid(tool, GuidanceSettings { time_limit_s: 1.0, ..GuidanceSettings::default() }).unwrap();
    let floor = PlaneField { normal: [0.0, 0.0, 1.0], offset: 0.0 };
    let down = vec3::from_rotation_vector([std::f64::consts::PI, 0.0, 0.0]);
    let mut p = [0.0, 0.0, 0.13];
    // One warm-up step, then count.
    assert!(matches!(qp.solve(&floor, p, down, [0.0, 0.0, -0.05], [0.1, 0.0, 0.0]), Outcome::Solved(_)));
    let before = ALLOCATIONS.load(Ordering::SeqCst);
    for i in 0..200 {
        p[0] = 0.001 * (i % 7) as f64;
        let outcome = qp.solve(&floor, p, down, [0.01, 0.0, -0.05], [0.1, -0.05, 0.0]);
        assert!(matches!(outcome, Outcome::Solved(s) if s.answered_by == Method::Dense), "{outcome:?}");
    }
    let made = ALLOCATIONS.load(Ordering::SeqCst) - before;
    assert_eq!(made, 0, "{made} allocations in 200 guidance steps");
    // The clarabel reference: one timer node per solve, nothing of ours.
    qp.set_method(Method::Clarabel);
    assert!(matches!(qp.solve(&floor, p, down, [0.01, 0.0, -0.05], [0.1, -0.05, 0.0]), Outcome::Solved(_)));
    let before = ALLOCATIONS.load(Ordering::SeqCst);
    for _ in 0..50 {
        assert!(matches!(qp.solve(&floor, p, down, [0.01, 0.0, -0.05], [0.1, -0.05, 0.0]), Outcome::Solved(_)));
    }
    let made = ALLOCATIONS.load(Ordering::SeqCst) - before;
    assert!(made <= 50, "{made} allocations in 50 clarabel steps; its timer accounts for at most 50");
}

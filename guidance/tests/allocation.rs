//! The real-time path allocates nothing: after the problem is built, a guidance step
//! (field query, constraint rows, dense solve, check) makes no heap allocation. The
//! clarabel fallback is the one exception: clarabel 0.11's `solve` resets its nested
//! timer maps (`timers.rs`, `InnerTimer::reset` clears a map whose entries own maps), so
//! it allocates exactly one small node per call and frees it again. A counting global
//! allocator sees every allocation the test's thread makes, so any allocation we add
//! fails the test.

use guidance::testing::{allocations, CountingAllocator, PlaneField};
use guidance::vec3;
use guidance::{GuidanceQp, GuidanceSettings, Method, Outcome, Tool};

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn the_counter_sees_this_threads_allocations() {
    let before = allocations();
    let v = std::hint::black_box(vec![1u8; 100]);
    assert!(allocations() - before >= 1, "a Vec of {} bytes was not counted", v.len());
}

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
    let before = allocations();
    for i in 0..200 {
        p[0] = 0.001 * (i % 7) as f64;
        let outcome = qp.solve(&floor, p, down, [0.01, 0.0, -0.05], [0.1, -0.05, 0.0]);
        assert!(matches!(outcome, Outcome::Solved(s) if s.answered_by == Method::Dense), "{outcome:?}");
    }
    let made = allocations() - before;
    assert_eq!(made, 0, "{made} allocations in 200 guidance steps");
    // The clarabel reference: one timer node per solve, nothing of ours.
    qp.set_method(Method::Clarabel);
    assert!(matches!(qp.solve(&floor, p, down, [0.01, 0.0, -0.05], [0.1, -0.05, 0.0]), Outcome::Solved(_)));
    let before = allocations();
    for _ in 0..50 {
        assert!(matches!(qp.solve(&floor, p, down, [0.01, 0.0, -0.05], [0.1, -0.05, 0.0]), Outcome::Solved(_)));
    }
    let made = allocations() - before;
    assert!(made <= 50, "{made} allocations in 50 clarabel steps; its timer accounts for at most 50");
}

//! Test helpers: analytic fields with exact distances and gradients, so the QP is
//! checked against geometry rather than against a learned model, and a counting
//! allocator for the tests that prove the real-time path allocates nothing.

use neural_field::{Bounds, DistanceField};

use crate::vec3::{self, V3};

/// Tissue on the far side of a plane: `d = n . x - offset` for unit normal `n`.
#[derive(Debug, Clone, Copy)]
pub struct PlaneField {
    pub normal: V3,
    pub offset: f64,
}

impl DistanceField for PlaneField {
    fn bounds(&self) -> Bounds {
        Bounds { min: [-1.0; 3], max: [1.0; 3] }
    }

    fn eval_inside(&self, p: V3) -> (f64, V3) {
        (vec3::dot(self.normal, p) - self.offset, self.normal)
    }
}

/// A spherical cavity of air: `d = r - |x - c|`, gradient towards the centre.
#[derive(Debug, Clone, Copy)]
pub struct CavityField {
    pub centre: V3,
    pub radius: f64,
}

impl DistanceField for CavityField {
    fn bounds(&self) -> Bounds {
        Bounds { min: [-1.0; 3], max: [1.0; 3] }
    }

    fn eval_inside(&self, p: V3) -> (f64, V3) {
        let r = vec3::sub(p, self.centre);
        let len = vec3::norm(r).max(1e-12);
        (self.radius - len, vec3::scale(r, -1.0 / len))
    }
}

/// A global allocator that counts allocations and reallocations (frees are not
/// counted). A test binary installs it with
/// `#[global_allocator] static GLOBAL: CountingAllocator = CountingAllocator;` and reads
/// [`allocations`] before and after the code under test.
pub struct CountingAllocator;

static ALLOCATIONS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

/// Allocations made so far through [`CountingAllocator`].
pub fn allocations() -> usize {
    ALLOCATIONS.load(std::sync::atomic::Ordering::SeqCst)
}

// SAFETY: every call is forwarded unchanged to the system allocator.
unsafe impl std::alloc::GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { std::alloc::System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: std::alloc::Layout) {
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { std::alloc::System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: std::alloc::Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { std::alloc::System.realloc(ptr, layout, new_size) }
    }
}

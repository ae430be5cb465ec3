//! Test helpers: analytic fields with exact distances and gradients (a plane, a cavity,
//! walls meeting at ridges, a slit), so the QP is checked against geometry rather than
//! against a learned model, and a counting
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

/// Air is where every plane's signed distance is positive; tissue is the union of the
/// other sides, so the exact distance is the smallest of the planes' and its gradient
/// that plane's normal.
pub struct Planes(pub Vec<(V3, f64)>);

impl DistanceField for Planes {
    fn bounds(&self) -> Bounds {
        Bounds { min: [-1.0; 3], max: [1.0; 3] }
    }
    fn eval_inside(&self, p: V3) -> (f64, V3) {
        self.0
            .iter()
            .map(|&(n, offset)| (vec3::dot(n, p) - offset, n))
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .expect("at least one plane")
    }
}

/// A slit between z = -w/2 and z = w/2 for x < 0, open for x >= 0: the exact distance to
/// the two quarter-spaces of tissue.
pub struct Slit {
    pub half_width: f64,
}

impl DistanceField for Slit {
    fn bounds(&self) -> Bounds {
        Bounds { min: [-1.0; 3], max: [1.0; 3] }
    }
    fn eval_inside(&self, p: V3) -> (f64, V3) {
        let quarter = |sign: f64| {
            // Tissue where x < 0 and sign * z > half_width.
            let dx = p[0].max(0.0);
            let dz = (self.half_width - sign * p[2]).max(0.0);
            if dx == 0.0 && dz == 0.0 {
                let depth = (-p[0]).min(sign * p[2] - self.half_width);
                let g = if -p[0] < sign * p[2] - self.half_width { [1.0, 0.0, 0.0] } else { [0.0, 0.0, -sign] };
                (-depth, g)
            } else {
                let d = (dx * dx + dz * dz).sqrt();
                (d, [dx / d, 0.0, -sign * dz / d])
            }
        };
        let (a, b) = (quarter(1.0), quarter(-1.0));
        if a.0 <= b.0 {
            a
        } else {
            b
        }
    }
}

/// A global allocator that counts allocations and reallocations, thread by thread
/// (frees are not counted). A test binary installs it with
/// `#[global_allocator] static GLOBAL: CountingAllocator = CountingAllocator;` and reads
/// [`allocations`] before and after the code under test, on the thread that runs it.
pub struct CountingAllocator;

thread_local! {
    // Const-initialised with no destructor: reading it never allocates, and it is
    // there for as long as its thread is.
    static THREAD_ALLOCATIONS: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

/// Allocations the calling thread has made so far through [`CountingAllocator`]. Per
/// thread, because the test harness's own threads allocate when they like: a count
/// over all threads once read 4 during a full `cargo test --workspace`, from code
/// that allocates nothing when run alone.
pub fn allocations() -> usize {
    THREAD_ALLOCATIONS.with(|n| n.get())
}

fn count_allocation() {
    let _ = THREAD_ALLOCATIONS.try_with(|n| n.set(n.get() + 1));
}

// SAFETY: every call is forwarded unchanged to the system allocator.
unsafe impl std::alloc::GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        count_allocation();
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { std::alloc::System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: std::alloc::Layout) {
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { std::alloc::System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: std::alloc::Layout, new_size: usize) -> *mut u8 {
        count_allocation();
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { std::alloc::System.realloc(ptr, layout, new_size) }
    }
}

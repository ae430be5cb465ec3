//! Exact signed Euclidean distance transforms of 3-D binary masks with anisotropic voxel
//! spacing: linear time (Meijster et al. 2000, a separable lower-envelope algorithm),
//! multi-threaded over lines with rayon.
//!
//! Two metrics share one implementation:
//! - [`Metric::Boundary`] (what Telefield's fields use): distance from a voxel centre to
//!   the nearest point of the other class, with each voxel taken as a box of its
//!   spacing. The air/tissue boundary thus lies halfway between the centres of
//!   neighbouring air and tissue voxels: a voxel next to the wall along x reads
//!   `±sx/2`, and linear interpolation crosses zero exactly on the wall.
//! - [`Metric::Centre`]: distance to the nearest voxel centre of the other class, the
//!   convention of the Python `edt` package (`edt.sdf`) and of scipy, for comparison.
//!
//! Both are separable: the squared distance is a sum over axes of a per-axis cost of
//! the index difference (`s²Δ²` for centres, `s²·max(|Δ|−½, 0)²` for boxes), and both
//! costs are convex, so two candidates' costs cross at most once along a line. That is
//! all Meijster's algorithm needs; the crossing points ("Sep") have closed forms below.
//!
//! Why our own: no Rust crate computes an exact anisotropic 3-D EDT in linear time with
//! signed output, and the box metric exists nowhere we know of. Memory: the mask (one
//! byte a voxel) plus the output (four), one buffer holding both classes' distances.

use rayon::prelude::*;

pub mod stochastic;

/// Which distance is measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Metric {
    /// To the nearest point of the other class's voxel boxes (boundary halfway between
    /// voxel centres).
    Boundary,
    /// To the nearest voxel centre of the other class (`edt.sdf`'s convention).
    Centre,
}

/// A 3-D grid shape `[nx, ny, nz]`, x fastest in memory: index `x + nx * (y + ny * z)`.
pub type Dims = [usize; 3];

/// Errors from bad input.
#[derive(Debug, Clone, PartialEq)]
pub enum EdtError {
    /// `mask.len()` is not the product of the dimensions.
    SizeMismatch { len: usize, dims: Dims },
    /// A spacing is not finite and positive.
    BadSpacing { spacing: [f64; 3] },
}

impl std::fmt::Display for EdtError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            EdtError::SizeMismatch { len, dims } => write!(f, "mask has {len} voxels but dimensions {dims:?}"),
            EdtError::BadSpacing { spacing } => write!(f, "spacing {spacing:?} must be finite and positive"),
        }
    }
}

impl std::error::Error for EdtError {}

/// Signed distance: positive where `inside[i]` is true (air), negative elsewhere, in the
/// units of `spacing`. A mask of one class only has no boundary: every value is then
/// `+inf` (all inside) or `-inf` (all outside).
pub fn signed_distance(inside: &[bool], dims: Dims, spacing: [f64; 3], metric: Metric) -> Result<Vec<f32>, EdtError> {
    check(inside.len(), dims, spacing)?;
    let mut buf = vec![0f32; inside.len()];
    squared_to_other_class(inside, dims, spacing, metric, &mut buf);
    buf.par_iter_mut().zip(inside.par_iter()).for_each(|(d, &air)| {
        let r = d.sqrt();
        *d = if air { r } else { -r };
    });
    Ok(buf)
}

/// Unsigned distance from every voxel where `inside` is true to the nearest voxel where
/// it is false (zero outside), in the units of `spacing`.
pub fn distance_to_outside(
    inside: &[bool],
    dims: Dims,
    spacing: [f64; 3],
    metric: Metric,
) -> Result<Vec<f32>, EdtError> {
    check(inside.len(), dims, spacing)?;
    let mut buf = vec![0f32; inside.len()];
    squared_to_other_class(inside, dims, spacing, metric, &mut buf);
    buf.par_iter_mut().zip(inside.par_iter()).for_each(|(d, &air)| *d = if air { d.sqrt() } else { 0.0 });
    Ok(buf)
}

fn check(len: usize, dims: Dims, spacing: [f64; 3]) -> Result<(), EdtError> {
    if dims.iter().product::<usize>() != len {
        return Err(EdtError::SizeMismatch { len, dims });
    }
    if !spacing.iter().all(|s| s.is_finite() && *s > 0.0) {
        return Err(EdtError::BadSpacing { spacing });
    }
    Ok(())
}

/// Fills `buf` with, at each voxel, the squared distance to the nearest voxel of the
/// other class. One buffer serves both classes: the distance field "to outside" is zero
/// on outside voxels, so at every voxel only the other class's field needs storing, and
/// each pass reconstructs both fields of a line from the buffer and the mask.
fn squared_to_other_class(inside: &[bool], dims: Dims, spacing: [f64; 3], metric: Metric, buf: &mut [f32]) {
    let [nx, ny, nz] = dims;
    if buf.is_empty() {
        return;
    }
    let cost = [Cost::new(metric, spacing[0]), Cost::new(metric, spacing[1]), Cost::new(metric, spacing[2])];

    // Pass 1, along x: rows are contiguous; distance to the nearest other-class voxel
    // along the row, by two sweeps.
    buf.par_chunks_mut(nx).zip(inside.par_chunks(nx)).for_each(|(row, mask)| first_pass(mask, &cost[0], row));

    // Pass 2, along y: within each z-slab, lines are strided by nx; gather a line into
    // scratch, transform, scatter back. Slabs are independent.
    let slab = nx * ny;
    buf.par_chunks_mut(slab).zip(inside.par_chunks(slab)).for_each(|(slab_buf, slab_mask)| {
        let mut line = LineScratch::new(ny);
        for x in 0..nx {
            line.transform(ny, |y| x + nx * y, slab_buf, slab_mask, &cost[1]);
        }
    });

    // Pass 3, along z: lines are strided by nx*ny. Parallel over y rows; each task owns
    // the voxels (x, y, *) for its y, which are disjoint across tasks.
    if nz > 1 {
        let shared = SharedBuf(buf.as_mut_ptr(), buf.len());
        (0..ny).into_par_iter().for_each(|y| {
            let mut line = LineScratch::new(nz);
            // SAFETY: the task for row `y` reads and writes only indices x + nx*(y + ny*z)
            // for its own y, so no two tasks touch the same element.
            let all = unsafe { shared.slice() };
            for x in 0..nx {
                line.transform(nz, |z| x + nx * (y + ny * z), all, inside, &cost[2]);
            }
        });
    }
}

struct SharedBuf(*mut f32, usize);
unsafe impl Sync for SharedBuf {}
unsafe impl Send for SharedBuf {}
impl SharedBuf {
    /// SAFETY: callers must access disjoint elements from different threads.
    #[allow(clippy::mut_from_ref)]
    unsafe fn slice(&self) -> &mut [f32] {
        unsafe { std::slice::from_raw_parts_mut(self.0, self.1) }
    }
}

/// The per-axis cost of an index difference, and the crossing point of two candidates.
#[derive(Debug, Clone, Copy)]
struct Cost {
    metric: Metric,
    s2: f64,
}

impl Cost {
    fn new(metric: Metric, spacing: f64) -> Self {
        Self { metric, s2: spacing * spacing }
    }

    /// Cost of an index difference `delta >= 0`.
    #[inline]
    fn of(&self, delta: i64) -> f64 {
        let d = delta.unsigned_abs() as f64;
        match self.metric {
            Metric::Centre => self.s2 * d * d,
            Metric::Boundary => {
                let e = (d - 0.5).max(0.0);
                self.s2 * e * e
            }
        }
    }

    /// The smallest integer x in `[0, n)` at which candidate `u` (with value `gu`) is at
    /// least as good as candidate `i < u` (value `gi`), or `n` if there is none. The
    /// difference `h_i(x) − h_u(x)` is non-decreasing in x (the costs are convex), and
    /// linear on each region between the candidates, so each region has a closed form.
    fn sep(&self, i: i64, u: i64, gi: f64, gu: f64, n: i64) -> i64 {
        let s2 = self.s2;
        let g = gi - gu;
        match self.metric {
            Metric::Centre => {
                // h_i − h_u = s²(2x(u−i) − (u²−i²)) + g  >= 0
                let x = ((u * u - i * i) as f64 * s2 - g) / (2.0 * s2 * (u - i) as f64);
                first_int_at_least(x).clamp(0, n)
            }
            Metric::Boundary => {
                let du = (u - i) as f64;
                // Left of i: s²(u−i)(2x − i − u + 1) + g >= 0.
                if i > 0 {
                    let x = first_int_at_least((i + u - 1) as f64 / 2.0 - g / (2.0 * s2 * du)).max(0);
                    if x < i {
                        return x;
                    }
                }
                // At i: g − s²(u−i−½)² >= 0.
                if g - s2 * (du - 0.5) * (du - 0.5) >= 0.0 {
                    return i;
                }
                // Strictly between: s²(2x − i − u)(u − i − 1) + g >= 0.
                if u - i >= 2 {
                    let x = first_int_at_least((i + u) as f64 / 2.0 - g / (2.0 * s2 * (du - 1.0))).max(i + 1);
                    if x < u {
                        return x;
                    }
                }
                // At u: g + s²(u−i−½)² >= 0.
                if g + s2 * (du - 0.5) * (du - 0.5) >= 0.0 {
                    return u;
                }
                // Right of u: s²(u−i)(2x − i − u − 1) + g >= 0.
                let x = first_int_at_least((i + u + 1) as f64 / 2.0 - g / (2.0 * s2 * du)).max(u + 1);
                x.min(n)
            }
        }
    }
}

#[inline]
fn first_int_at_least(x: f64) -> i64 {
    if x.is_nan() {
        return i64::MAX / 4;
    }
    x.ceil().clamp(-(i64::MAX / 4) as f64, (i64::MAX / 4) as f64) as i64
}

/// Pass 1 on one row: the cost to the nearest voxel of the other class along x. Runs
/// of one class alternate, so the nearest other-class voxel on the left of `x` is the
/// voxel just before `x`'s run, and on the right the voxel just after it.
fn first_pass(mask: &[bool], cost: &Cost, out: &mut [f32]) {
    let n = mask.len();
    // Forward: index difference to the left neighbour run, stored exactly in f32.
    let mut run_start = 0;
    for x in 0..n {
        if x > 0 && mask[x] != mask[x - 1] {
            run_start = x;
        }
        out[x] = if run_start > 0 { (x - run_start + 1) as f32 } else { f32::INFINITY };
    }
    let mut run_end = n - 1;
    for x in (0..n).rev() {
        if x + 1 < n && mask[x] != mask[x + 1] {
            run_end = x;
        }
        let right = if run_end + 1 < n { (run_end + 1 - x) as f32 } else { f32::INFINITY };
        let delta = out[x].min(right);
        out[x] = if delta.is_finite() { cost.of(delta as i64) as f32 } else { f32::INFINITY };
    }
}

/// Scratch for the lower-envelope passes, reused across the lines of one task.
struct LineScratch {
    g: Vec<f64>,
    s: Vec<i64>,
    t: Vec<i64>,
    result: Vec<f32>,
}

impl LineScratch {
    fn new(n: usize) -> Self {
        Self { g: vec![0.0; n], s: vec![0; n], t: vec![0; n], result: vec![0.0; n] }
    }

    /// Transforms one line (indices `index(0..n)` into `buf`/`mask`) for both classes.
    fn transform(&mut self, n: usize, index: impl Fn(usize) -> usize, buf: &mut [f32], mask: &[bool], cost: &Cost) {
        for class in [true, false] {
            // The field "distance to `!class`" along this line: zero on `!class` voxels,
            // the stored value on `class` voxels.
            let mut any_finite = false;
            let mut any_class = false;
            for q in 0..n {
                let i = index(q);
                self.g[q] = if mask[i] == class {
                    any_class = true;
                    buf[i] as f64
                } else {
                    0.0
                };
                any_finite |= self.g[q].is_finite();
            }
            if !any_class {
                continue;
            }
            if !any_finite {
                for q in 0..n {
                    let i = index(q);
                    if mask[i] == class {
                        buf[i] = f32::INFINITY;
                    }
                }
                continue;
            }
            self.envelope(n, cost);
            for q in 0..n {
                let i = index(q);
                if mask[i] == class {
                    buf[i] = self.result[q];
                }
            }
        }
    }

    /// Meijster's lower envelope: result[x] = min_q g[q] + cost(x − q).
    fn envelope(&mut self, n: usize, cost: &Cost) {
        let n_i = n as i64;
        let (g, s, t) = (&self.g, &mut self.s, &mut self.t);
        let f = |x: i64, q: i64| g[q as usize] + cost.of(x - q);
        let mut top: usize = 0;
        // Start with the first candidate whose value is finite.
        let mut q0 = 0;
        while !g[q0].is_finite() {
            q0 += 1;
        }
        s[0] = q0 as i64;
        t[0] = 0;
        for u in (q0 + 1)..n {
            if !g[u].is_finite() {
                continue;
            }
            let u = u as i64;
            loop {
                let st = s[top];
                if f(t[top], st) > f(t[top], u) {
                    if top == 0 {
                        // u beats the whole envelope from t[0] onwards.
                        s[0] = u;
                        break;
                    }
                    top -= 1;
                } else {
                    // Ties at t[top] keep the incumbent, so u starts no earlier than t[top]+1.
                    let w = cost.sep(st, u, g[st as usize], g[u as usize], n_i).max(t[top] + 1);
                    if w < n_i {
                        top += 1;
                        s[top] = u;
                        t[top] = w;
                    }
                    break;
                }
            }
        }
        let mut k = top;
        for x in (0..n).rev() {
            let xi = x as i64;
            while k > 0 && xi < t[k] {
                k -= 1;
            }
            self.result[x] = f(xi, s[k]) as f32;
        }
    }
}

#[cfg(test)]
mod tests;

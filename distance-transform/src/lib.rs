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
    match metric {
        Metric::Centre => transform_all::<CentreCost>(inside, dims, spacing, buf),
        Metric::Boundary => transform_all::<BoundaryCost>(inside, dims, spacing, buf),
    }
}

/// Lines are processed in tiles of this many neighbouring lines, gathered into
/// contiguous scratch, so the strided passes read whole cache lines.
const TILE: usize = 16;

fn transform_all<C: Cost>(inside: &[bool], dims: Dims, spacing: [f64; 3], buf: &mut [f32]) {
    let [nx, ny, nz] = dims;
    if buf.is_empty() {
        return;
    }
    let cost = [C::new(spacing[0]), C::new(spacing[1]), C::new(spacing[2])];

    // Pass 1, along x: rows are contiguous; distance to the nearest other-class voxel
    // along the row, by two sweeps.
    buf.par_chunks_mut(nx).zip(inside.par_chunks(nx)).for_each(|(row, mask)| first_pass(mask, &cost[0], row));

    // Pass 2, along y: within each z-slab, lines are strided by nx. Slabs are independent.
    let slab = nx * ny;
    if ny > 1 {
        buf.par_chunks_mut(slab).zip(inside.par_chunks(slab)).for_each(|(slab_buf, slab_mask)| {
            let mut tile = Tile::new(ny);
            for x0 in (0..nx).step_by(TILE) {
                tile.run(x0, (x0 + TILE).min(nx), 0, nx, slab_buf, slab_mask, &cost[1]);
            }
        });
    }

    // Pass 3, along z: lines are strided by nx*ny. Parallel over y rows; each task owns
    // the voxels (x, y, *) for its y, which are disjoint across tasks.
    if nz > 1 {
        let shared = SharedBuf(buf.as_mut_ptr(), buf.len());
        (0..ny).into_par_iter().for_each(|y| {
            let mut tile = Tile::new(nz);
            // SAFETY: the task for row `y` reads and writes only indices x + nx*(y + ny*z)
            // for its own y, so no two tasks touch the same element.
            let all = unsafe { shared.slice() };
            for x0 in (0..nx).step_by(TILE) {
                tile.run(x0, (x0 + TILE).min(nx), nx * y, slab, all, inside, &cost[2]);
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

/// A tile of up to [`TILE`] neighbouring lines of length `n`, gathered column-wise.
struct Tile {
    n: usize,
    values: Vec<f32>,
    mask: Vec<bool>,
    line: LineScratch,
}

impl Tile {
    fn new(n: usize) -> Self {
        Self { n, values: vec![0.0; n * TILE], mask: vec![false; n * TILE], line: LineScratch::new(n) }
    }

    /// Transforms the lines starting at `offset + x` for x in `x0..x1`, whose elements
    /// are `stride` apart, in place in `buf`.
    #[allow(clippy::too_many_arguments)]
    fn run<C: Cost>(
        &mut self,
        x0: usize,
        x1: usize,
        offset: usize,
        stride: usize,
        buf: &mut [f32],
        mask: &[bool],
        cost: &C,
    ) {
        let (n, width) = (self.n, x1 - x0);
        for q in 0..n {
            let base = offset + x0 + stride * q;
            for w in 0..width {
                self.values[w * n + q] = buf[base + w];
                self.mask[w * n + q] = mask[base + w];
            }
        }
        for w in 0..width {
            let range = w * n..(w + 1) * n;
            self.line.transform(&mut self.values[range.clone()], &self.mask[range], cost);
        }
        for q in 0..n {
            let base = offset + x0 + stride * q;
            for w in 0..width {
                buf[base + w] = self.values[w * n + q];
            }
        }
    }
}

/// The per-axis cost of an index difference, and the crossing point of two candidates;
/// one type per metric so the hot loops are compiled for each.
trait Cost: Sync {
    fn new(spacing: f64) -> Self;
    /// Cost of an index difference.
    fn of(&self, delta: i64) -> f64;
    /// The smallest integer x in `[0, n)` at which candidate `u` (with value `gu`) is at
    /// least as good as candidate `i < u` (value `gi`), or `n` if there is none. The
    /// difference `h_i(x) − h_u(x)` is non-decreasing in x (the costs are convex), and
    /// linear on each region between the candidates, so each region has a closed form.
    fn sep(&self, i: i64, u: i64, gi: f64, gu: f64, n: i64) -> i64;
}

/// `s²Δ²`: distance between voxel centres.
struct CentreCost {
    s2: f64,
}

impl Cost for CentreCost {
    fn new(spacing: f64) -> Self {
        Self { s2: spacing * spacing }
    }

    #[inline]
    fn of(&self, delta: i64) -> f64 {
        let d = delta as f64;
        self.s2 * d * d
    }

    #[inline]
    fn sep(&self, i: i64, u: i64, gi: f64, gu: f64, n: i64) -> i64 {
        // h_i − h_u = s²(u−i)(2x − i − u) + g >= 0
        let x = (i + u) as f64 / 2.0 - (gi - gu) / (2.0 * self.s2 * (u - i) as f64);
        first_int_at_least(x).clamp(0, n)
    }
}

/// `s²·max(|Δ|−½, 0)²`: distance from a voxel centre to another voxel's box.
struct BoundaryCost {
    s2: f64,
}

impl Cost for BoundaryCost {
    fn new(spacing: f64) -> Self {
        Self { s2: spacing * spacing }
    }

    #[inline]
    fn of(&self, delta: i64) -> f64 {
        let e = (delta.unsigned_abs() as f64 - 0.5).max(0.0);
        self.s2 * e * e
    }

    #[inline]
    fn sep(&self, i: i64, u: i64, gi: f64, gu: f64, n: i64) -> i64 {
        let s2 = self.s2;
        let g = gi - gu;
        let du = (u - i) as f64;
        let edge = s2 * (du - 0.5) * (du - 0.5);
        // D(x) = h_i(x) − h_u(x) is non-decreasing; test it at u and at i first (no
        // division), then solve only the one region that holds the crossing.
        if g + edge < 0.0 {
            // D(u) < 0: right of u, where D = s²(u−i)(2x − i − u − 1) + g.
            let x = first_int_at_least((i + u + 1) as f64 / 2.0 - g / (2.0 * s2 * du)).max(u + 1);
            return x.min(n);
        }
        if g - edge >= 0.0 {
            // D(i) >= 0: at i or left of it, where D = s²(u−i)(2x − i − u + 1) + g.
            if i == 0 {
                return 0;
            }
            let x = first_int_at_least((i + u - 1) as f64 / 2.0 - g / (2.0 * s2 * du)).max(0);
            return x.min(i);
        }
        // D(i) < 0 <= D(u): strictly between, where D = s²(2x − i − u)(u − i − 1) + g,
        // or at u itself.
        if u - i >= 2 {
            let x = first_int_at_least((i + u) as f64 / 2.0 - g / (2.0 * s2 * (du - 1.0))).max(i + 1);
            if x < u {
                return x;
            }
        }
        u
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
fn first_pass<C: Cost>(mask: &[bool], cost: &C, out: &mut [f32]) {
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
    /// Candidate positions and values of the current envelope.
    cand_q: Vec<i64>,
    cand_g: Vec<f64>,
    /// The envelope: candidate index `s[k]` wins from position `t[k]` on.
    s: Vec<usize>,
    t: Vec<i64>,
    /// Number of envelope pieces after [`LineScratch::envelope`].
    top: usize,
}

impl LineScratch {
    fn new(n: usize) -> Self {
        Self { cand_q: Vec::with_capacity(n), cand_g: Vec::with_capacity(n), s: vec![0; n], t: vec![0; n], top: 0 }
    }

    /// Transforms one contiguous line in place, for both classes.
    ///
    /// For class c, the field "distance to !c" is the stored value on c voxels and zero
    /// on !c voxels. Inside a run of !c voxels only the run's ends can be nearest to a
    /// c voxel (equal values, cost growing with distance), so the interior of each run
    /// is left out of the envelope: each envelope then holds about as many candidates
    /// as its class has voxels on the line, not the whole line.
    fn transform<C: Cost>(&mut self, line: &mut [f32], mask: &[bool], cost: &C) {
        let n = line.len();
        for class in [true, false] {
            self.cand_q.clear();
            self.cand_g.clear();
            let mut any_class = false;
            for q in 0..n {
                if mask[q] == class {
                    any_class = true;
                    let g = line[q];
                    if g.is_finite() {
                        self.cand_q.push(q as i64);
                        self.cand_g.push(g as f64);
                    }
                } else if (q > 0 && mask[q - 1] == class) || (q + 1 < n && mask[q + 1] == class) {
                    self.cand_q.push(q as i64);
                    self.cand_g.push(0.0);
                }
            }
            if !any_class || self.cand_q.is_empty() {
                // Nothing of this class here, or no finite distance on the line yet:
                // the values stay as they are (infinite).
                continue;
            }
            self.envelope(n as i64, cost);
            let (q, g, s, t) = (&self.cand_q, &self.cand_g, &self.s, &self.t);
            let mut k = 0;
            for (x, value) in line.iter_mut().enumerate() {
                let xi = x as i64;
                while k + 1 < self.top && t[k + 1] <= xi {
                    k += 1;
                }
                if mask[x] == class {
                    let c = s[k];
                    *value = (g[c] + cost.of(xi - q[c])) as f32;
                }
            }
        }
    }
}

impl LineScratch {
    /// Meijster's lower envelope of the candidates over positions `0..n`: fills `s` and
    /// `t`, and sets `self.top` to the number of envelope pieces.
    fn envelope<C: Cost>(&mut self, n: i64, cost: &C) {
        let (q, g) = (&self.cand_q, &self.cand_g);
        let (s, t) = (&mut self.s, &mut self.t);
        let f = |x: i64, c: usize| g[c] + cost.of(x - q[c]);
        let mut top = 0usize;
        s[0] = 0;
        t[0] = 0;
        for u in 1..q.len() {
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
                    let w = cost.sep(q[st], q[u], g[st], g[u], n).max(t[top] + 1);
                    if w < n {
                        top += 1;
                        s[top] = u;
                        t[top] = w;
                    }
                    break;
                }
            }
        }
        self.top = top + 1;
    }
}

#[cfg(test)]
mod tests;

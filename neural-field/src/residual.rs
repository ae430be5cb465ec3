//! The fast model's sparse residual: corrections on the scan's own voxel grid, stored
//! only in the 4 x 4 x 4-voxel blocks where the trained network is furthest off, and
//! interpolated trilinearly (zero at every voxel of a block not stored, so the field
//! stays continuous across block borders).
//!
//! Why it exists: the network's largest errors sit at a few hundred one-voxel air gaps,
//! peaks of the distance volume that its finest (hashed) level shares with hundreds of
//! other vertices. Steps shave them slowly (CThead, band max: 0.902 voxel after 8000
//! steps, 0.629 after 16000, 0.509 after 24000), while storing the volume exactly around
//! them costs 132 bytes a block: at 16000 steps 685 blocks (90 kB) hold every band voxel
//! the network misses by more than 0.4 voxel, 3478 blocks (460 kB) those over 0.35. An
//! adaptive block decomposition in the spirit of ACORN, with its finest blocks fitted in
//! closed form: at a voxel centre the residual is that voxel's own value, so it is set
//! to what the network misses there.
//!
//! Trilinear, not tricubic: a Catmull-Rom residual (C1, its gradient at a voxel the
//! central difference) read 64 voxels a point instead of 8 and moved CThead's band
//! gradient error only 0.175 -> 0.168 (8000 steps; the network alone 0.172), off the
//! grid 0.155 -> 0.158; in the S8 closed loop on the phantom the stick's least clearance
//! was 1.91 mm with either (1.89 trilinear), 2.05 mm with the network alone (d_safe 3 mm).
//!
//! Fitting one to a trained network is training's work: `field_training::residual_fit`.

use crate::Bounds;

/// Voxels along each edge of a block.
pub const BLOCK_EDGE: usize = 4;
/// Voxels in a block, stored x fastest, then y, then z.
pub const BLOCK_VOXELS: usize = BLOCK_EDGE * BLOCK_EDGE * BLOCK_EDGE;

/// Corrections on a voxel grid spanning a model's bounds, in stored blocks.
#[derive(Debug, Clone, PartialEq)]
pub struct SparseResidual {
    /// Voxels along each axis; the first and last voxel centres lie on the bounds.
    dims: [usize; 3],
    origin: [f64; 3],
    spacing: [f64; 3],
    inverse_spacing: [f64; 3],
    /// Blocks along each axis.
    block_dims: [usize; 3],
    /// Linear indices (x fastest) of the stored blocks, ascending.
    blocks: Vec<u32>,
    /// The residual at every voxel of every stored block, metres, block after block.
    values: Vec<f32>,
    /// One bit per block: stored.
    stored: Vec<u64>,
    /// Stored blocks before each word of `stored`, to turn a bit into a slot.
    rank: Vec<u32>,
    /// One bit per block: it or a neighbour one block up along any axes is stored, so a
    /// cell whose lower corner is in it may read a stored voxel. One test rejects the
    /// points far from every stored block, which are nearly all of them.
    near: Vec<u64>,
}

impl SparseResidual {
    /// A residual over `bounds` on a grid of `dims` voxels, from its stored blocks
    /// (ascending linear indices) and their values (`BLOCK_VOXELS` per block, metres).
    /// Everything is checked: this is how a loaded model gets one.
    pub fn new(dims: [usize; 3], bounds: Bounds, blocks: Vec<u32>, values: Vec<f32>) -> Result<Self, String> {
        if dims.iter().any(|&n| !(2..=ct_volume::nifti_io::MAX_AXIS).contains(&n)) {
            return Err(format!(
                "residual grid {dims:?} must be 2..={} voxels per axis",
                ct_volume::nifti_io::MAX_AXIS
            ));
        }
        let voxels: u64 = dims.iter().map(|&n| n as u64).product();
        if voxels > 1 << 31 {
            // Block indices are u32, and the bit sets a loaded model allocates stay under 8 MB.
            return Err(format!("residual grid {dims:?} holds {voxels} voxels, more than 2^31"));
        }
        let extent = bounds.extent();
        if extent.iter().any(|e| !(e.is_finite() && *e > 0.0)) {
            return Err(format!("residual bounds must have a positive extent, got {extent:?} m"));
        }
        let block_dims = dims.map(|n| n.div_ceil(BLOCK_EDGE));
        let count: usize = block_dims.iter().product();
        if let Some(w) = blocks.windows(2).position(|w| w[0] >= w[1]) {
            return Err(format!("residual blocks must be ascending and distinct; entry {} is not", w + 1));
        }
        if let Some(&b) = blocks.last().filter(|&&b| b as usize >= count) {
            return Err(format!("residual block {b} is outside the grid's {count} blocks"));
        }
        if values.len() != blocks.len() * BLOCK_VOXELS {
            return Err(format!(
                "residual values must be {BLOCK_VOXELS} per stored block ({}), got {}",
                blocks.len() * BLOCK_VOXELS,
                values.len()
            ));
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(format!("residual value {i} is not finite"));
        }
        let words = count.div_ceil(64);
        let mut stored = vec![0u64; words];
        for &b in &blocks {
            stored[b as usize / 64] |= 1 << (b % 64);
        }
        let mut rank = Vec::with_capacity(words);
        let mut before = 0u32;
        for w in &stored {
            rank.push(before);
            before += w.count_ones();
        }
        let mut near = vec![0u64; words];
        let [bx, by, _] = block_dims;
        for &b in &blocks {
            let [i, j, k] = block_coordinates(b as usize, block_dims);
            // The blocks one down along any axes reach this one through a cell's upper corners.
            for c in 0..8 {
                let (di, dj, dk) = (c & 1, (c >> 1) & 1, c >> 2);
                if i >= di && j >= dj && k >= dk {
                    let n = (i - di) + bx * ((j - dj) + by * (k - dk));
                    near[n / 64] |= 1 << (n % 64);
                }
            }
        }
        let spacing = [0, 1, 2].map(|a| extent[a] / (dims[a] - 1) as f64);
        Ok(Self {
            dims,
            origin: bounds.min,
            spacing,
            inverse_spacing: spacing.map(|s| 1.0 / s),
            block_dims,
            blocks,
            values,
            stored,
            rank,
            near,
        })
    }

    pub fn dims(&self) -> [usize; 3] {
        self.dims
    }

    pub fn blocks(&self) -> &[u32] {
        &self.blocks
    }

    pub fn values(&self) -> &[f32] {
        &self.values
    }

    /// Bytes stored: a 4-byte index and half-precision values per block.
    pub fn stored_bytes(&self) -> usize {
        self.blocks.len() * BLOCK_BYTES
    }

    /// Blocks along each axis.
    pub fn block_dims(&self) -> [usize; 3] {
        self.block_dims
    }

    fn is_set(bits: &[u64], b: usize) -> bool {
        bits[b / 64] >> (b % 64) & 1 == 1
    }

    /// The residual at voxel `(i, j, k)` of the grid.
    #[inline]
    fn voxel(&self, ijk: [usize; 3]) -> f32 {
        let Some(slot) = self.slot(block_of(ijk, self.block_dims)) else { return 0.0 };
        self.values[slot * BLOCK_VOXELS + local_index(ijk)]
    }

    /// Where block `b`'s values start, in blocks, if it is stored.
    #[inline]
    fn slot(&self, b: usize) -> Option<usize> {
        if !Self::is_set(&self.stored, b) {
            return None;
        }
        let below = (self.stored[b / 64] & ((1u64 << (b % 64)) - 1)).count_ones();
        Some((self.rank[b / 64] + below) as usize)
    }

    /// Adds the residual and its gradient at `p` (metres, inside the bounds) to `d`, `g`.
    #[inline]
    pub fn add_to(&self, p: [f64; 3], d: &mut f64, g: &mut [f64; 3]) {
        let mut base = [0usize; 3];
        let mut t = [0f64; 3];
        for a in 0..3 {
            let top = (self.dims[a] - 1) as f64;
            let x = ((p[a] - self.origin[a]) * self.inverse_spacing[a]).clamp(0.0, top);
            // x >= 0, so truncation is floor.
            let f = (x as usize).min(self.dims[a] - 2);
            base[a] = f;
            t[a] = x - f as f64;
        }
        let b = block_of(base, self.block_dims);
        if !Self::is_set(&self.near, b) {
            return;
        }
        let mut c = [0f64; 8];
        if base.iter().all(|&v| v % BLOCK_EDGE != BLOCK_EDGE - 1) {
            // All eight corners in the lower corner's block (27 of 64 cells): one lookup.
            let Some(slot) = self.slot(b) else { return };
            let values = &self.values[slot * BLOCK_VOXELS + local_index(base)..];
            for (n, v) in c.iter_mut().enumerate() {
                *v = values[(n & 1) + BLOCK_EDGE * ((n >> 1) & 1) + BLOCK_EDGE * BLOCK_EDGE * (n >> 2)] as f64;
            }
        } else {
            for (n, v) in c.iter_mut().enumerate() {
                *v = self.voxel([base[0] + (n & 1), base[1] + ((n >> 1) & 1), base[2] + (n >> 2)]) as f64;
            }
        }
        let [tx, ty, tz] = t;
        let lerp = |a: f64, b: f64, t: f64| a + (b - a) * t;
        // Along x first, then y, then z, keeping each stage's slope for the gradient.
        let x00 = lerp(c[0], c[1], tx);
        let x10 = lerp(c[2], c[3], tx);
        let x01 = lerp(c[4], c[5], tx);
        let x11 = lerp(c[6], c[7], tx);
        let y0 = lerp(x00, x10, ty);
        let y1 = lerp(x01, x11, ty);
        *d += lerp(y0, y1, tz);
        let dx0 = lerp(c[1] - c[0], c[3] - c[2], ty);
        let dx1 = lerp(c[5] - c[4], c[7] - c[6], ty);
        g[0] += lerp(dx0, dx1, tz) * self.inverse_spacing[0];
        g[1] += lerp(x10 - x00, x11 - x01, tz) * self.inverse_spacing[1];
        g[2] += (y1 - y0) * self.inverse_spacing[2];
    }
}

/// Bytes a stored block costs: its u32 index and its half-precision values.
pub const BLOCK_BYTES: usize = 4 + 2 * BLOCK_VOXELS;

/// The block coordinates of block `b` on a grid of `block_dims` blocks.
fn block_coordinates(b: usize, block_dims: [usize; 3]) -> [usize; 3] {
    [b % block_dims[0], (b / block_dims[0]) % block_dims[1], b / (block_dims[0] * block_dims[1])]
}

/// The first voxel of block `b` on a grid of `block_dims` blocks.
pub fn block_corner(b: u32, block_dims: [usize; 3]) -> [usize; 3] {
    block_coordinates(b as usize, block_dims).map(|c| c * BLOCK_EDGE)
}

/// The block holding voxel `ijk` on a grid of `block_dims` blocks.
#[inline]
pub fn block_of([i, j, k]: [usize; 3], block_dims: [usize; 3]) -> usize {
    i / BLOCK_EDGE + block_dims[0] * (j / BLOCK_EDGE + block_dims[1] * (k / BLOCK_EDGE))
}

/// Where voxel `ijk` lies among its block's stored values.
#[inline]
fn local_index([i, j, k]: [usize; 3]) -> usize {
    i % BLOCK_EDGE + BLOCK_EDGE * (j % BLOCK_EDGE + BLOCK_EDGE * (k % BLOCK_EDGE))
}

/// Offset of a block's `local`-th stored voxel from its first.
pub fn voxel_in_block(local: usize) -> [usize; 3] {
    [local % BLOCK_EDGE, (local / BLOCK_EDGE) % BLOCK_EDGE, local / (BLOCK_EDGE * BLOCK_EDGE)]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bounds() -> Bounds {
        Bounds { min: [-0.01, 0.0, 0.02], max: [0.01, 0.03, 0.05] }
    }

    /// A residual of 9 x 13 x 7 voxels with blocks 0 and 5 stored, valued `f` there.
    fn residual(f: impl Fn([usize; 3]) -> f32) -> SparseResidual {
        let dims = [9, 13, 7];
        let block_dims = dims.map(|n: usize| n.div_ceil(BLOCK_EDGE));
        let blocks = vec![0u32, 5];
        let values = blocks
            .iter()
            .flat_map(|&b| {
                let corner = block_corner(b, block_dims);
                let f = &f;
                (0..BLOCK_VOXELS).map(move |l| {
                    let offset = voxel_in_block(l);
                    f([0, 1, 2].map(|a| corner[a] + offset[a]))
                })
            })
            .collect();
        SparseResidual::new(dims, bounds(), blocks, values).unwrap()
    }

    fn at(r: &SparseResidual, ijk: [f64; 3]) -> (f64, [f64; 3]) {
        let b = bounds();
        let p = [0, 1, 2].map(|a| b.min[a] + ijk[a] * r.spacing[a]);
        let (mut d, mut g) = (0.0, [0.0; 3]);
        r.add_to(p, &mut d, &mut g);
        (d, g)
    }

    #[test]
    fn at_a_voxel_centre_the_residual_is_that_voxels_value_and_zero_where_no_block_is_stored() {
        let r = residual(|[i, j, k]| (1 + i + 10 * j + 100 * k) as f32 * 1e-6);
        // Block 5 is (2, 1, 0) of 3 x 4 x 2 blocks: voxels 8..12, 4..8, 0..4.
        for ijk in [[0, 0, 0], [3, 2, 1], [8, 5, 3], [8, 7, 0]] {
            let (d, _) = at(&r, ijk.map(|c| c as f64));
            let expected = ((1 + ijk[0] + 10 * ijk[1] + 100 * ijk[2]) as f32 * 1e-6) as f64;
            assert!((d - expected).abs() < 1e-12, "{ijk:?}: {d} vs {expected}");
        }
        for ijk in [[4, 0, 0], [0, 4, 0], [0, 0, 4], [5, 9, 5]] {
            assert_eq!(at(&r, ijk.map(|c| c as f64)).0, 0.0, "{ijk:?}");
        }
    }

    #[test]
    fn the_gradient_matches_finite_differences_and_the_field_is_continuous_at_a_block_border() {
        let r = residual(|[i, j, k]| ((i * 7 + j * 3 + k * 5) % 11) as f32 * 1e-4);
        for ijk in [[1.3, 2.6, 0.4], [3.5, 1.2, 2.7], [7.4, 6.1, 1.9]] {
            let (_, g) = at(&r, ijk);
            for a in 0..3 {
                let h = 1e-4;
                let (mut hi, mut lo) = (ijk, ijk);
                hi[a] += h;
                lo[a] -= h;
                let fd = (at(&r, hi).0 - at(&r, lo).0) / (2.0 * h * r.spacing[a]);
                assert!((fd - g[a]).abs() < 1e-6 * (1.0 + fd.abs()), "{ijk:?} axis {a}: {fd} vs {}", g[a]);
            }
        }
        // From block 0 (x < 4) into block 1, not stored: the last stored voxel falls to zero linearly.
        let inside = at(&r, [3.0, 1.0, 1.0]).0;
        assert!(inside != 0.0);
        assert!((at(&r, [3.5, 1.0, 1.0]).0 - inside / 2.0).abs() < 1e-12);
        assert!((at(&r, [3.999_999, 1.0, 1.0]).0).abs() < 1e-9);
    }

    #[test]
    fn bad_blocks_and_values_are_refused_with_what_is_wrong() {
        let dims = [9, 13, 7];
        let e = SparseResidual::new(dims, bounds(), vec![3, 3], vec![0.0; 128]).unwrap_err();
        assert!(e.contains("ascending"), "{e}");
        let e = SparseResidual::new(dims, bounds(), vec![24], vec![0.0; 64]).unwrap_err();
        assert!(e.contains("outside the grid's 24 blocks"), "{e}");
        let e = SparseResidual::new(dims, bounds(), vec![1], vec![0.0; 63]).unwrap_err();
        assert!(e.contains("64 per stored block"), "{e}");
        let e = SparseResidual::new(dims, bounds(), vec![1], vec![f32::NAN; 64]).unwrap_err();
        assert!(e.contains("not finite"), "{e}");
        let e = SparseResidual::new([1, 13, 7], bounds(), vec![], vec![]).unwrap_err();
        assert!(e.contains("voxels per axis"), "{e}");
        let e = SparseResidual::new([2048, 2048, 1024], bounds(), vec![], vec![]).unwrap_err();
        assert!(e.contains("more than 2^31"), "{e}");
    }
}

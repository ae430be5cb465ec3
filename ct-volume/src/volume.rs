//! A 3-D grid of values with its voxel-to-patient transform, and canonical reorientation.

/// Maps voxel indices `(i, j, k)` to `patient` coordinates in metres:
/// `p = origin + i * axes[0] + j * axes[1] + k * axes[2]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Affine {
    /// Patient position of voxel (0, 0, 0)'s centre, metres.
    pub origin: [f64; 3],
    /// Patient displacement of one step along each voxel axis, metres.
    pub axes: [[f64; 3]; 3],
}

impl Affine {
    /// Axis-aligned grid with the given spacing (metres) and origin.
    pub fn diagonal(spacing: [f64; 3], origin: [f64; 3]) -> Self {
        Self { origin, axes: [[spacing[0], 0.0, 0.0], [0.0, spacing[1], 0.0], [0.0, 0.0, spacing[2]]] }
    }

    /// Patient coordinates of a (possibly fractional) voxel index.
    pub fn to_patient(&self, ijk: [f64; 3]) -> [f64; 3] {
        let mut p = self.origin;
        for (a, axis) in self.axes.iter().enumerate() {
            for (c, v) in axis.iter().enumerate() {
                p[c] += ijk[a] * v;
            }
        }
        p
    }

    /// Length of each voxel axis step, metres.
    pub fn spacing(&self) -> [f64; 3] {
        self.axes.map(|a| (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt())
    }

    /// True when each voxel axis runs along the patient axis of the same index, in the
    /// positive direction (what [`Volume::to_canonical`] produces from an orthogonal grid).
    pub fn is_canonical(&self) -> bool {
        (0..3).all(|a| {
            let len = self.spacing()[a];
            self.axes[a][a] > 0.0 && (0..3).filter(|&c| c != a).all(|c| self.axes[a][c].abs() <= 1e-6 * len)
        })
    }

    /// Voxel index (fractional) of a patient point, for a canonical affine.
    pub fn to_voxel_canonical(&self, p: [f64; 3]) -> [f64; 3] {
        [0, 1, 2].map(|a| (p[a] - self.origin[a]) / self.axes[a][a])
    }
}

/// Values on a grid, i fastest: the value of voxel `(i, j, k)` is at
/// `i + dims[0] * (j + dims[1] * k)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Volume<T> {
    pub dims: [usize; 3],
    pub data: Vec<T>,
    pub affine: Affine,
}

impl<T: Copy + Send + Sync> Volume<T> {
    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        i + self.dims[0] * (j + self.dims[1] * k)
    }

    pub fn get(&self, i: usize, j: usize, k: usize) -> T {
        self.data[self.index(i, j, k)]
    }

    pub fn len(&self) -> usize {
        self.data.len()
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The same values and geometry with another value per voxel.
    pub fn map<U: Copy + Send + Sync>(&self, f: impl Fn(T) -> U + Sync) -> Volume<U> {
        use rayon::prelude::*;
        Volume { dims: self.dims, data: self.data.par_iter().map(|&v| f(v)).collect(), affine: self.affine }
    }

    /// Reorders the voxel axes (permutation and flips) so that voxel axis a runs along
    /// +patient axis a, choosing for each voxel axis the patient axis it is closest to.
    /// The physical volume is unchanged: every value keeps its patient position. Returns
    /// `None` when two voxel axes are closest to the same patient axis (oblique grids
    /// near 45 degrees).
    pub fn to_canonical(&self) -> Option<Volume<T>> {
        // perm[w] = voxel axis that runs along patient axis w.
        let mut perm = [usize::MAX; 3];
        for a in 0..3 {
            let axis = self.affine.axes[a];
            let w = (0..3).max_by(|&x, &y| axis[x].abs().total_cmp(&axis[y].abs()))?;
            if perm[w] != usize::MAX {
                return None;
            }
            perm[w] = a;
        }
        let flip = [0, 1, 2].map(|w| self.affine.axes[perm[w]][w] < 0.0);
        let dims = [0, 1, 2].map(|w| self.dims[perm[w]]);
        let mut origin = self.affine.origin;
        let mut axes = [[0.0; 3]; 3];
        for w in 0..3 {
            let a = perm[w];
            let mut col = self.affine.axes[a];
            if flip[w] {
                for c in 0..3 {
                    origin[c] += col[c] * (self.dims[a] - 1) as f64;
                    col[c] = -col[c];
                }
            }
            axes[w] = col;
        }
        let mut data = Vec::with_capacity(self.data.len());
        let mut src = [0usize; 3];
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    for (w, n) in [i, j, k].into_iter().enumerate() {
                        src[perm[w]] = if flip[w] { dims[w] - 1 - n } else { n };
                    }
                    data.push(self.get(src[0], src[1], src[2]));
                }
            }
        }
        Some(Volume { dims, data, affine: Affine { origin, axes } })
    }

    /// The sub-volume of voxels `lo[a] .. hi[a]` (exclusive) on each axis.
    pub fn crop(&self, lo: [usize; 3], hi: [usize; 3]) -> Volume<T> {
        let dims = [0, 1, 2].map(|a| hi[a].min(self.dims[a]).saturating_sub(lo[a]));
        let mut data = Vec::with_capacity(dims.iter().product());
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                let start = self.index(lo[0], lo[1] + j, lo[2] + k);
                data.extend_from_slice(&self.data[start..start + dims[0]]);
            }
        }
        let origin = self.affine.to_patient([lo[0] as f64, lo[1] as f64, lo[2] as f64]);
        Volume { dims, data, affine: Affine { origin, axes: self.affine.axes } }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn numbered(dims: [usize; 3], affine: Affine) -> Volume<u32> {
        Volume { dims, data: (0..dims.iter().product::<usize>() as u32).collect(), affine }
    }

    #[test]
    fn canonical_reorientation_keeps_every_value_at_its_patient_position() {
        // Axes: i along -y, j along +z, k along -x, with a 2:3:5 spacing.
        let affine =
            Affine { origin: [0.1, 0.2, 0.3], axes: [[0.0, -0.002, 0.0], [0.0, 0.0, 0.003], [-0.005, 0.0, 0.0]] };
        let v = numbered([4, 3, 2], affine);
        let c = v.to_canonical().unwrap();
        assert!(c.affine.is_canonical());
        assert_eq!(c.dims, [2, 4, 3]);
        for k in 0..2 {
            for j in 0..3 {
                for i in 0..4 {
                    let p = v.affine.to_patient([i as f64, j as f64, k as f64]);
                    let q = c.affine.to_voxel_canonical(p).map(|x| x.round() as usize);
                    assert_eq!(c.get(q[0], q[1], q[2]), v.get(i, j, k));
                }
            }
        }
    }

    #[test]
    fn cropping_moves_the_origin_with_the_corner() {
        let v = numbered([4, 4, 4], Affine::diagonal([0.001, 0.002, 0.003], [0.0; 3]));
        let c = v.crop([1, 2, 3], [3, 4, 4]);
        assert_eq!(c.dims, [2, 2, 1]);
        assert_eq!(c.get(0, 0, 0), v.get(1, 2, 3));
        for (a, b) in c.affine.origin.iter().zip([0.001, 0.004, 0.009]) {
            assert!((a - b).abs() < 1e-15);
        }
    }
}

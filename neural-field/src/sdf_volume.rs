//! The signed distance volume a field is learned from and measured against (by
//! default the exact distance to the scan's wall at every voxel, [`SdfVolume::from_scan`];
//! or a voxel convention's): trilinear and tricubic values and gradients off the grid,
//! central-difference gradients on it, the evaluation band, and the NIfTI file the
//! `field-store sdf` command writes.

use std::path::Path;

use ct_volume::isosurface::{ExactBand, IsosurfaceError};
use ct_volume::{ScanError, Volume};

use crate::Bounds;

/// NIfTI description prefix that carries the source scan's hash: `field-store sdf`
/// writes `sdf-mm sha256:<64 hex>` (the NIfTI `descrip` field holds 79 bytes).
pub const SOURCE_HASH_PREFIX: &str = "sdf-mm sha256:";

/// A signed distance volume in metres (positive in air) on an axis-aligned grid.
#[derive(Debug, Clone)]
pub struct SdfVolume {
    pub dims: [usize; 3],
    /// Metres, i fastest.
    pub data: Vec<f32>,
    /// Patient position of voxel (0, 0, 0), metres.
    pub origin: [f64; 3],
    /// Voxel step along each patient axis, metres.
    pub spacing: [f64; 3],
    /// sha256 of the scan the distances were computed from, when known.
    pub source_scan_sha256: Option<String>,
    /// Where the values are the exact distance to the scan's wall (its threshold
    /// isosurface, [`crate::WallField`]): `None` for a volume read from a file or made
    /// by a voxel convention.
    pub wall_exact: Option<ExactBand>,
}

/// Where a volume made from a scan's wall ([`SdfVolume::from_scan`]) is exact: the
/// training band (air within 20 mm, tissue within 5 mm) and a millimetre more, for
/// the jitter of samples around its voxels. Beyond it the values are bounds from
/// above, a fraction of a voxel off (the closest-point propagation).
pub const WALL_EXACT_BAND: ExactBand = ExactBand { air_m: 0.021, tissue_m: 0.006 };

/// Why a distance volume cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum SdfVolumeError {
    #[error(transparent)]
    Scan(#[from] ScanError),
    #[error("the distance volume is {0:?} voxels; every axis needs at least 2")]
    TooSmall([usize; 3]),
    #[error("the distance volume's axes are not aligned with the patient axes")]
    Oblique,
    #[error("the distance volume holds a non-finite value at voxel {0:?}")]
    NonFinite([usize; 3]),
    #[error("the distance volume has no air voxel or no tissue voxel, so it has no wall")]
    NoWall,
    #[error("the distance volume records no band where it is the wall's exact distance, or one narrower than a voxel diagonal")]
    NotExact,
    #[error("distance transform: {0}")]
    Distance(String),
    #[error("the scan's wall: {0}")]
    Wall(#[from] IsosurfaceError),
    #[error("opening or closing the air mask moves it off the scan's isosurface; the wall's distance takes the threshold (and the enclosed-air rule) only")]
    Morphology,
}

impl SdfVolume {
    /// Takes a volume in metres on a canonical (axis-aligned, positive) grid.
    pub fn new(volume: Volume<f32>, source_scan_sha256: Option<String>) -> Result<Self, SdfVolumeError> {
        if volume.dims.iter().any(|&n| n < 2) {
            return Err(SdfVolumeError::TooSmall(volume.dims));
        }
        if !volume.affine.is_canonical() {
            return Err(SdfVolumeError::Oblique);
        }
        let v = Self {
            dims: volume.dims,
            origin: volume.affine.origin,
            spacing: [0, 1, 2].map(|a| volume.affine.axes[a][a]),
            data: volume.data,
            source_scan_sha256,
            wall_exact: None,
        };
        if let Some(at) = v.data.iter().position(|d| !d.is_finite()) {
            return Err(SdfVolumeError::NonFinite(v.voxel_of(at)));
        }
        if !v.data.iter().any(|&d| d > 0.0) || !v.data.iter().any(|&d| d <= 0.0) {
            return Err(SdfVolumeError::NoWall);
        }
        Ok(v)
    }

    /// The signed distance to the scan's wall at every voxel, exact within
    /// [`WALL_EXACT_BAND`] (the default pipeline of `field-store sdf`, without cropping),
    /// for tests, benchmarks, the study and the demo: see [`crate::WallField::volume`].
    pub fn from_scan(scan: &ct_volume::CtScan, mask: &ct_volume::mask::MaskSettings) -> Result<Self, SdfVolumeError> {
        crate::WallField::new(scan, mask)?.volume()
    }

    /// The exact signed distance of a scan's air mask to its tissue voxels' boxes
    /// ([`distance_transform::Metric::Boundary`]: the wall halfway between voxel
    /// centres), the voxel convention fields were learned from before the wall.
    pub fn from_scan_voxel_boxes(
        scan: &ct_volume::CtScan,
        mask: &ct_volume::mask::MaskSettings,
    ) -> Result<Self, SdfVolumeError> {
        let (air, _) = ct_volume::mask::air_mask(scan, mask);
        let data = distance_transform::signed_distance(
            &air.data,
            air.dims,
            scan.affine.spacing(),
            distance_transform::Metric::Boundary,
        )
        .map_err(|e| SdfVolumeError::Distance(e.to_string()))?;
        Self::new(Volume { dims: air.dims, data, affine: scan.affine }, None)
    }

    /// Reads the NIfTI written by `field-store sdf` (values in millimetres).
    pub fn read_nifti_mm(path: &Path) -> Result<Self, SdfVolumeError> {
        let (volume, report) = ct_volume::nifti_io::read_nifti(path)?;
        let hash = report
            .description
            .strip_prefix(SOURCE_HASH_PREFIX)
            .filter(|h| h.len() == 64 && h.bytes().all(|b| b.is_ascii_hexdigit()))
            .map(str::to_owned);
        Self::new(volume.map(|mm| mm * 1e-3), hash)
    }

    pub fn to_volume(&self) -> Volume<f32> {
        Volume {
            dims: self.dims,
            data: self.data.clone(),
            affine: ct_volume::Affine::diagonal(self.spacing, self.origin),
        }
    }

    /// The box spanned by the voxel centres.
    pub fn bounds(&self) -> Bounds {
        Bounds {
            min: self.origin,
            max: [0, 1, 2].map(|a| self.origin[a] + self.spacing[a] * (self.dims[a] - 1) as f64),
        }
    }

    /// The unit distance errors are reported in: the smallest voxel step, metres.
    pub fn voxel_size(&self) -> f64 {
        self.spacing.iter().copied().fold(f64::INFINITY, f64::min)
    }

    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        i + self.dims[0] * (j + self.dims[1] * k)
    }

    pub fn voxel_of(&self, index: usize) -> [usize; 3] {
        let i = index % self.dims[0];
        let j = (index / self.dims[0]) % self.dims[1];
        [i, j, index / (self.dims[0] * self.dims[1])]
    }

    pub fn get(&self, i: usize, j: usize, k: usize) -> f32 {
        self.data[self.index(i, j, k)]
    }

    /// Patient position of a (fractional) voxel index.
    pub fn position(&self, ijk: [f64; 3]) -> [f64; 3] {
        [0, 1, 2].map(|a| self.origin[a] + ijk[a] * self.spacing[a])
    }

    /// Fractional voxel index of a patient point, clamped into the grid.
    pub fn voxel_index(&self, p: [f64; 3]) -> [f64; 3] {
        [0, 1, 2].map(|a| ((p[a] - self.origin[a]) / self.spacing[a]).clamp(0.0, (self.dims[a] - 1) as f64))
    }

    /// The lower corner of the grid cell that holds `ijk` (the last cell along an axis
    /// past its end, the first before its start) and the position inside it.
    #[inline(always)]
    fn cell_of(&self, ijk: [f64; 3]) -> ([usize; 3], [f64; 3]) {
        let mut base = [0usize; 3];
        let mut t = [0.0; 3];
        for a in 0..3 {
            // floor clamped to the cells: for x >= 0 truncation is floor, and it avoids
            // a libm call on baseline x86-64 (the sampler interpolates every training
            // sample's target).
            let f = if ijk[a] >= 0.0 { (ijk[a] as usize).min(self.dims[a] - 2) } else { 0 };
            base[a] = f;
            t[a] = ijk[a] - f as f64;
        }
        (base, t)
    }

    /// Asks the cache for the voxels [`SdfVolume::trilinear`] reads at `ijk` without
    /// waiting for them: the sampler's positions are random in a volume of tens of
    /// megabytes, so each is a cache miss.
    #[inline(always)]
    pub fn prefetch_cell(&self, ijk: [f64; 3]) {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
            let ([i, j, k], _) = self.cell_of(ijk);
            let (sy, sz) = (self.dims[0], self.dims[0] * self.dims[1]);
            let o = self.index(i, j, k);
            for offset in [0, sy, sz, sy + sz] {
                // SAFETY: a prefetch is only a hint; the pointer is to a live voxel anyway
                // (the cell's lower corner is at most the second-to-last voxel per axis).
                unsafe { _mm_prefetch::<_MM_HINT_T0>(self.data[o + offset..].as_ptr().cast()) };
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = ijk;
    }

    /// Trilinear distance (metres) and its gradient (per metre) at a fractional index
    /// inside the grid.
    pub fn trilinear(&self, ijk: [f64; 3]) -> (f64, [f64; 3]) {
        let (base, t) = self.cell_of(ijk);
        let [i, j, k] = base;
        let sx = 1;
        let sy = self.dims[0];
        let sz = self.dims[0] * self.dims[1];
        let o = self.index(i, j, k);
        let c = |off: usize| self.data[o + off] as f64;
        let (c000, c100, c010, c110) = (c(0), c(sx), c(sy), c(sx + sy));
        let (c001, c101, c011, c111) = (c(sz), c(sx + sz), c(sy + sz), c(sx + sy + sz));
        let [x, y, z] = t;
        let c00 = c000 + (c100 - c000) * x;
        let c10 = c010 + (c110 - c010) * x;
        let c01 = c001 + (c101 - c001) * x;
        let c11 = c011 + (c111 - c011) * x;
        let c0 = c00 + (c10 - c00) * y;
        let c1 = c01 + (c11 - c01) * y;
        let value = c0 + (c1 - c0) * z;
        let dx0 = (c100 - c000) + ((c110 - c010) - (c100 - c000)) * y;
        let dx1 = (c101 - c001) + ((c111 - c011) - (c101 - c001)) * y;
        let dx = dx0 + (dx1 - dx0) * z;
        let dy = (c10 - c00) + ((c11 - c01) - (c10 - c00)) * z;
        let dz = c1 - c0;
        (value, [dx / self.spacing[0], dy / self.spacing[1], dz / self.spacing[2]])
    }

    /// Catmull-Rom tricubic distance (metres) and its gradient (per metre) at a
    /// fractional index inside the grid: 4 x 4 x 4 voxels a point, gradient continuous.
    /// On a voxel it gives the voxel's value and exactly [`Self::voxel_gradient`] (a
    /// Catmull-Rom segment's end slope is the central difference), one-sided at the
    /// faces too: the nodes past a face are extrapolated linearly from the two inside
    /// it, which also keeps affine distances exact up to the faces. Unlike trilinear it
    /// can overshoot the voxels between them, by a fraction of their second difference.
    pub fn tricubic(&self, ijk: [f64; 3]) -> (f64, [f64; 3]) {
        let (base, t) = self.cell_of(ijk);
        let mut node = [[0usize; 4]; 3];
        let mut weight = [[0.0; 4]; 3];
        let mut slope = [[0.0; 4]; 3];
        for a in 0..3 {
            (weight[a], slope[a]) = catmull_rom(t[a]);
            // Fold the linearly extrapolated node past each face into the two inside.
            for w in [&mut weight[a], &mut slope[a]] {
                if base[a] == 0 {
                    w[1] += 2.0 * w[0];
                    w[2] -= w[0];
                    w[0] = 0.0;
                }
                if base[a] + 2 == self.dims[a] {
                    w[2] += 2.0 * w[3];
                    w[1] -= w[3];
                    w[3] = 0.0;
                }
            }
            let last = self.dims[a] - 1;
            for (n, v) in node[a].iter_mut().enumerate() {
                // Nodes past a face carry no weight once folded; any voxel will do.
                *v = (base[a] + n).saturating_sub(1).min(last);
            }
        }
        let (mut value, mut dx, mut dy, mut dz) = (0.0, 0.0, 0.0, 0.0);
        for c in 0..4 {
            let (mut v_z, mut dx_z, mut dy_z) = (0.0, 0.0, 0.0);
            for b in 0..4 {
                let row = self.index(0, node[1][b], node[2][c]);
                let (mut v_y, mut dx_y) = (0.0, 0.0);
                for a in 0..4 {
                    let d = self.data[row + node[0][a]] as f64;
                    v_y += weight[0][a] * d;
                    dx_y += slope[0][a] * d;
                }
                v_z += weight[1][b] * v_y;
                dx_z += weight[1][b] * dx_y;
                dy_z += slope[1][b] * v_y;
            }
            value += weight[2][c] * v_z;
            dx += weight[2][c] * dx_z;
            dy += weight[2][c] * dy_z;
            dz += slope[2][c] * v_z;
        }
        (value, [dx / self.spacing[0], dy / self.spacing[1], dz / self.spacing[2]])
    }

    /// The distance volume's own gradient at a voxel (per metre): central differences,
    /// one-sided at the faces of the grid. This is the reference gradient of Table I.
    pub fn voxel_gradient(&self, i: usize, j: usize, k: usize) -> [f64; 3] {
        let at = [i, j, k];
        [0, 1, 2].map(|a| {
            let lo = at[a].saturating_sub(1);
            let hi = (at[a] + 1).min(self.dims[a] - 1);
            let mut l = at;
            l[a] = lo;
            let mut h = at;
            h[a] = hi;
            let diff = self.get(h[0], h[1], h[2]) as f64 - self.get(l[0], l[1], l[2]) as f64;
            diff / ((hi - lo) as f64 * self.spacing[a])
        })
    }

    /// The reference gradient off the grid: trilinear interpolation of
    /// [`Self::voxel_gradient`].
    pub fn interpolated_gradient(&self, ijk: [f64; 3]) -> [f64; 3] {
        let mut out = [0.0; 3];
        let (base, _) = self.cell_of(ijk);
        for corner in 0..8 {
            let mut w = 1.0;
            let mut v = [0usize; 3];
            for a in 0..3 {
                let up = (corner >> a) & 1;
                let t = ijk[a] - base[a] as f64;
                w *= if up == 1 { t } else { 1.0 - t };
                v[a] = base[a] + up;
            }
            let g = self.voxel_gradient(v[0], v[1], v[2]);
            for a in 0..3 {
                out[a] += w * g[a];
            }
        }
        out
    }

    /// Linear indices of the air voxels within `band` metres of the wall (`0 < d <= band`):
    /// where guidance acts, and where Table I is measured.
    pub fn band_voxels(&self, band: f64) -> Vec<u32> {
        self.voxels_between(0.0, band, false)
    }

    /// Linear indices of voxels with `lo < d <= hi` (`lo <= d <= hi` when `inclusive`).
    pub fn voxels_between(&self, lo: f64, hi: f64, inclusive: bool) -> Vec<u32> {
        let (lo, hi) = (lo as f32, hi as f32);
        self.data
            .iter()
            .enumerate()
            .filter(|&(_, &d)| (d > lo || (inclusive && d == lo)) && d <= hi)
            .map(|(i, _)| i as u32)
            .collect()
    }
}

/// Catmull-Rom weights of the nodes at -1, 0, 1, 2 for a position `t` in 0..=1 between
/// nodes 0 and 1, and their derivatives in `t`.
fn catmull_rom(t: f64) -> ([f64; 4], [f64; 4]) {
    let (t2, t3) = (t * t, t * t * t);
    (
        [
            0.5 * (-t3 + 2.0 * t2 - t),
            0.5 * (3.0 * t3 - 5.0 * t2 + 2.0),
            0.5 * (-3.0 * t3 + 4.0 * t2 + t),
            0.5 * (t3 - t2),
        ],
        [
            0.5 * (-3.0 * t2 + 4.0 * t - 1.0),
            0.5 * (9.0 * t2 - 10.0 * t),
            0.5 * (-9.0 * t2 + 8.0 * t + 1.0),
            0.5 * (3.0 * t2 - 2.0 * t),
        ],
    )
}

/// Volumes of known distance for tests and benches, here and in the crates that train
/// and judge fields.
pub mod testing {
    use super::*;

    /// A sphere of air of radius `r` metres centred in a cube of `n` voxels of `h` metres:
    /// the exact signed distance is `r - |p - c|`.
    pub fn sphere(n: usize, h: f64, r: f64) -> SdfVolume {
        let c = (n - 1) as f64 * h / 2.0;
        let mut data = Vec::with_capacity(n * n * n);
        for k in 0..n {
            for j in 0..n {
                for i in 0..n {
                    let p = [i, j, k].map(|v| v as f64 * h - c);
                    data.push((r - (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt()) as f32);
                }
            }
        }
        let volume = Volume { dims: [n; 3], data, affine: ct_volume::Affine::diagonal([h; 3], [-c; 3]) };
        SdfVolume::new(volume, None).unwrap()
    }
}

#[cfg(test)]
pub(crate) mod tests {
    pub(crate) use super::testing::sphere;
    use super::*;

    #[test]
    fn trilinear_is_exact_on_the_grid_and_its_gradient_matches_differences() {
        let v = sphere(12, 0.002, 0.008);
        let (d, _) = v.trilinear([3.0, 4.0, 5.0]);
        assert_eq!(d, v.get(3, 4, 5) as f64);
        let p = [3.3, 4.6, 5.1];
        let (_, g) = v.trilinear(p);
        for a in 0..3 {
            let mut hi = p;
            hi[a] += 1e-4;
            let mut lo = p;
            lo[a] -= 1e-4;
            let fd = (v.trilinear(hi).0 - v.trilinear(lo).0) / (2e-4 * v.spacing[a]);
            assert!((fd - g[a]).abs() < 1e-6, "axis {a}: {fd} vs {}", g[a]);
        }
    }

    /// A volume of `dims` voxels of `spacing` metres holding `f` of each voxel's
    /// position.
    fn volume_of(dims: [usize; 3], spacing: [f64; 3], f: impl Fn([f64; 3]) -> f64) -> SdfVolume {
        let origin = [-0.01, 0.02, -0.005];
        let mut data = Vec::with_capacity(dims.iter().product());
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    let p = [0, 1, 2].map(|a| origin[a] + [i, j, k][a] as f64 * spacing[a]);
                    data.push(f(p) as f32);
                }
            }
        }
        let volume = Volume { dims, data, affine: ct_volume::Affine::diagonal(spacing, origin) };
        SdfVolume::new(volume, None).unwrap()
    }

    /// Anisotropic, with an axis of only two voxels, and values no polynomial fits.
    fn bumpy() -> SdfVolume {
        volume_of([7, 2, 5], [0.001, 0.0015, 0.002], |p| {
            0.004 - (p[0] * 0.9).abs()
                + (p[0] * 1100.0).sin() * 0.001
                + (p[1] * 700.0).sin() * 0.001
                + (p[2] * 900.0).cos() * 0.0015
        })
    }

    #[test]
    fn tricubic_gives_every_voxel_its_value_and_its_central_differences() {
        let v = bumpy();
        for k in 0..v.dims[2] {
            for j in 0..v.dims[1] {
                for i in 0..v.dims[0] {
                    let (d, g) = v.tricubic([i as f64, j as f64, k as f64]);
                    let want = v.voxel_gradient(i, j, k);
                    assert!((d - v.get(i, j, k) as f64).abs() < 1e-9, "value at {:?}", [i, j, k]);
                    for a in 0..3 {
                        assert!((g[a] - want[a]).abs() < 1e-6, "axis {a} at {:?}: {g:?} vs {want:?}", [i, j, k]);
                    }
                }
            }
        }
    }

    #[test]
    fn tricubic_gradient_matches_finite_differences_and_is_continuous() {
        let v = bumpy();
        let h = 1e-5;
        for p in [[0.3, 0.2, 0.7], [3.5, 0.5, 2.25], [5.9, 0.95, 3.6], [1.0 + 1e-3, 0.4, 4.0 - 1e-3]] {
            let (_, g) = v.tricubic(p);
            for a in 0..3 {
                let (mut hi, mut lo) = (p, p);
                hi[a] += h;
                lo[a] -= h;
                let fd = (v.tricubic(hi).0 - v.tricubic(lo).0) / (2.0 * h * v.spacing[a]);
                assert!((fd - g[a]).abs() < 1e-5 * (1.0 + g[a].abs()), "axis {a} at {p:?}: {fd} vs {}", g[a]);
            }
        }
        // Across a cell face the tricubic gradient is continuous, where the trilinear
        // one jumps.
        let (below, above) = ([2.0 - 1e-9, 0.5, 2.5], [2.0 + 1e-9, 0.5, 2.5]);
        let jump = |f: &dyn Fn([f64; 3]) -> (f64, [f64; 3])| {
            let (a, b) = (f(below).1, f(above).1);
            (0..3).map(|n| (a[n] - b[n]).abs()).fold(0.0, f64::max)
        };
        assert!(jump(&|p| v.tricubic(p)) < 1e-5);
        assert!(jump(&|p| v.trilinear(p)) > 0.1);
    }

    #[test]
    fn tricubic_is_exact_for_an_affine_distance_up_to_the_faces() {
        let affine = |p: [f64; 3]| 0.02 + 0.6 * p[0] - 0.48 * p[1] + 0.64 * p[2];
        let v = volume_of([4, 3, 5], [0.001, 0.002, 0.0015], affine);
        for ijk in [[0.0, 0.0, 0.0], [0.25, 1.9, 3.7], [2.6, 0.1, 0.4], [3.0, 2.0, 4.0], [1.5, 1.5, 2.5]] {
            let (d, g) = v.tricubic(ijk);
            assert!((d - affine(v.position(ijk))).abs() < 1e-7, "at {ijk:?}");
            for (a, want) in [0.6, -0.48, 0.64].into_iter().enumerate() {
                assert!((g[a] - want).abs() < 1e-4, "axis {a} at {ijk:?}: {}", g[a]);
            }
        }
    }

    #[test]
    fn the_band_holds_air_near_the_wall_only() {
        let v = sphere(20, 0.002, 0.015);
        let band = v.band_voxels(0.004);
        assert!(!band.is_empty());
        assert!(band.iter().all(|&i| (0.0..=0.004).contains(&v.data[i as usize]) && v.data[i as usize] > 0.0));
    }

    #[test]
    fn a_volume_without_a_wall_is_refused() {
        let volume =
            Volume { dims: [3; 3], data: vec![1.0; 27], affine: ct_volume::Affine::diagonal([1e-3; 3], [0.0; 3]) };
        assert!(matches!(SdfVolume::new(volume, None), Err(SdfVolumeError::NoWall)));
    }
}

//! Separating air from tissue: the HU threshold, the removal of air pockets that the
//! tool cannot reach from outside the head, optional morphological clean-up, and the
//! region-of-interest crop.

use crate::volume::Volume;
use crate::{CtScan, ScanError};

/// The default air/tissue threshold, HU: air reads about -1000, soft tissue 0..80.
pub const DEFAULT_AIR_THRESHOLD_HU: f32 = -400.0;

/// How to turn a scan into an air mask.
#[derive(Debug, Clone, PartialEq)]
pub struct MaskSettings {
    /// Voxels below this value (HU) are air.
    pub threshold_hu: f32,
    /// Treat air not connected to the outside of the volume as tissue (sinus noise,
    /// isolated noisy voxels): the tool can only reach air it can enter from outside.
    pub outside_connected_only: bool,
    /// Morphological opening of the air (erode then dilate, 6-connected), in voxels:
    /// removes air spurs thinner than about twice this. 0 = off.
    pub open_voxels: usize,
    /// Morphological closing of the air (dilate then erode), in voxels: fills tissue
    /// specks inside air. 0 = off.
    pub close_voxels: usize,
}

impl Default for MaskSettings {
    fn default() -> Self {
        Self { threshold_hu: DEFAULT_AIR_THRESHOLD_HU, outside_connected_only: true, open_voxels: 0, close_voxels: 0 }
    }
}

/// What masking did, for the report.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MaskStats {
    pub air_voxels: usize,
    /// Air voxels turned into tissue because no path leads to the outside.
    pub enclosed_air_removed: usize,
    /// Air volume in millilitres.
    pub air_ml: f64,
}

/// The air mask of `scan` (true = air) under `settings`.
pub fn air_mask(scan: &CtScan, settings: &MaskSettings) -> (Volume<bool>, MaskStats) {
    let threshold = settings.threshold_hu;
    let mut mask = scan.map(|hu| hu < threshold);
    if settings.close_voxels > 0 {
        mask.data = dilate(&mask.data, mask.dims, settings.close_voxels, true);
        mask.data = dilate(&mask.data, mask.dims, settings.close_voxels, false);
    }
    if settings.open_voxels > 0 {
        mask.data = dilate(&mask.data, mask.dims, settings.open_voxels, false);
        mask.data = dilate(&mask.data, mask.dims, settings.open_voxels, true);
    }
    let mut removed = 0;
    if settings.outside_connected_only {
        let before = mask.data.iter().filter(|&&a| a).count();
        mask.data = connected_to_border(&mask.data, mask.dims);
        removed = before - mask.data.iter().filter(|&&a| a).count();
    }
    let air_voxels = mask.data.iter().filter(|&&a| a).count();
    let s = scan.affine.spacing();
    let air_ml = air_voxels as f64 * s[0] * s[1] * s[2] * 1e6;
    (mask, MaskStats { air_voxels, enclosed_air_removed: removed, air_ml })
}

/// The `true` voxels reachable from the volume's border through 6-connected `true`
/// voxels. Breadth-first flood fill with an explicit queue (no recursion).
pub fn connected_to_border(mask: &[bool], dims: [usize; 3]) -> Vec<bool> {
    let [nx, ny, nz] = dims;
    let mut reached = vec![false; mask.len()];
    let mut queue = std::collections::VecDeque::new();
    let idx = |i: usize, j: usize, k: usize| i + nx * (j + ny * k);
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let border = i == 0 || j == 0 || k == 0 || i + 1 == nx || j + 1 == ny || k + 1 == nz;
                let v = idx(i, j, k);
                if border && mask[v] && !reached[v] {
                    reached[v] = true;
                    queue.push_back((i, j, k));
                }
            }
        }
    }
    while let Some((i, j, k)) = queue.pop_front() {
        let mut visit = |i: usize, j: usize, k: usize| {
            let v = idx(i, j, k);
            if mask[v] && !reached[v] {
                reached[v] = true;
                queue.push_back((i, j, k));
            }
        };
        if i > 0 {
            visit(i - 1, j, k);
        }
        if i + 1 < nx {
            visit(i + 1, j, k);
        }
        if j > 0 {
            visit(i, j - 1, k);
        }
        if j + 1 < ny {
            visit(i, j + 1, k);
        }
        if k > 0 {
            visit(i, j, k - 1);
        }
        if k + 1 < nz {
            visit(i, j, k + 1);
        }
    }
    reached
}

/// Grows the voxels equal to `value` by `steps` 6-connected steps.
fn dilate(mask: &[bool], dims: [usize; 3], steps: usize, value: bool) -> Vec<bool> {
    let [nx, ny, nz] = dims;
    let mut current = mask.to_vec();
    for _ in 0..steps {
        let prev = current.clone();
        for k in 0..nz {
            for j in 0..ny {
                for i in 0..nx {
                    let v = i + nx * (j + ny * k);
                    if prev[v] == value {
                        continue;
                    }
                    let near = (i > 0 && prev[v - 1] == value)
                        || (i + 1 < nx && prev[v + 1] == value)
                        || (j > 0 && prev[v - nx] == value)
                        || (j + 1 < ny && prev[v + nx] == value)
                        || (k > 0 && prev[v - nx * ny] == value)
                        || (k + 1 < nz && prev[v + nx * ny] == value);
                    if near {
                        current[v] = value;
                    }
                }
            }
        }
    }
    current
}

/// A box in the patient frame, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RegionOfInterest {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

/// Crops a canonical volume to the voxels whose centres lie inside `roi`.
pub fn crop_to_region<T: Copy + Send + Sync>(
    volume: &Volume<T>,
    roi: &RegionOfInterest,
) -> Result<Volume<T>, ScanError> {
    if !volume.affine.is_canonical() {
        return Err(ScanError::BadRegion { detail: "needs an axis-aligned volume".into() });
    }
    if (0..3).any(|a| roi.min[a] > roi.max[a] || !roi.min[a].is_finite() || !roi.max[a].is_finite()) {
        return Err(ScanError::BadRegion { detail: format!("{roi:?} is empty or not finite") });
    }
    let lo = volume.affine.to_voxel_canonical(roi.min);
    let hi = volume.affine.to_voxel_canonical(roi.max);
    let lo_i = [0, 1, 2].map(|a| lo[a].ceil().max(0.0) as usize);
    let hi_i = [0, 1, 2].map(|a| ((hi[a].floor() + 1.0).max(0.0) as usize).min(volume.dims[a]));
    if (0..3).any(|a| lo_i[a] >= hi_i[a]) {
        return Err(ScanError::BadRegion { detail: format!("{roi:?} contains no voxel of the scan") });
    }
    Ok(volume.crop(lo_i, hi_i))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::Affine;

    fn scan_with(dims: [usize; 3], air: impl Fn(usize, usize, usize) -> bool) -> CtScan {
        let mut data = Vec::new();
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    data.push(if air(i, j, k) { -1000.0 } else { 40.0 });
                }
            }
        }
        Volume { dims, data, affine: Affine::diagonal([0.001; 3], [0.0; 3]) }
    }

    #[test]
    fn enclosed_air_becomes_tissue_and_open_air_stays() {
        // A tissue block with an enclosed pocket at (5,5,5) and a channel to the border.
        let scan = scan_with([12, 12, 12], |i, j, k| {
            let pocket = (4..7).contains(&i) && (4..7).contains(&j) && (4..7).contains(&k);
            let channel = j == 9 && k == 9 && i >= 3;
            pocket || channel
        });
        let (mask, stats) = air_mask(&scan, &MaskSettings::default());
        assert_eq!(stats.enclosed_air_removed, 27);
        assert!(!mask.get(5, 5, 5));
        assert!(mask.get(3, 9, 9));
        assert_eq!(stats.air_voxels, 9);
        let keep_all = MaskSettings { outside_connected_only: false, ..Default::default() };
        let (mask, stats) = air_mask(&scan, &keep_all);
        assert!(mask.get(5, 5, 5));
        assert_eq!(stats.enclosed_air_removed, 0);
    }

    #[test]
    fn the_threshold_is_configurable() {
        let mut scan = scan_with([4, 4, 4], |_, _, _| true);
        scan.data[0] = -300.0;
        let (mask, _) = air_mask(&scan, &MaskSettings { outside_connected_only: false, ..Default::default() });
        assert!(!mask.data[0]);
        let (mask, _) = air_mask(
            &scan,
            &MaskSettings { threshold_hu: -200.0, outside_connected_only: false, ..Default::default() },
        );
        assert!(mask.data[0]);
    }

    #[test]
    fn closing_fills_a_tissue_speck_in_air() {
        let scan = scan_with([9, 9, 9], |i, j, k| (i, j, k) != (4, 4, 4));
        let settings = MaskSettings { close_voxels: 1, outside_connected_only: false, ..Default::default() };
        let (mask, _) = air_mask(&scan, &settings);
        assert!(mask.get(4, 4, 4));
    }

    #[test]
    fn opening_removes_a_thin_air_spur() {
        // A big air box plus a one-voxel air line sticking out of it into tissue.
        let scan = scan_with([16, 16, 16], |i, j, k| {
            let boxed = (2..9).contains(&i) && (2..9).contains(&j) && (2..9).contains(&k);
            boxed || (j == 5 && k == 5 && i < 14)
        });
        let settings = MaskSettings { open_voxels: 1, outside_connected_only: false, ..Default::default() };
        let (mask, _) = air_mask(&scan, &settings);
        assert!(!mask.get(12, 5, 5));
        assert!(mask.get(5, 5, 5));
    }

    #[test]
    fn region_of_interest_crops_by_patient_coordinates() {
        let scan = scan_with([10, 10, 10], |_, _, _| true);
        let roi = RegionOfInterest { min: [0.0015, 0.0, 0.003], max: [0.0055, 0.0099, 0.003] };
        let c = crop_to_region(&scan, &roi).unwrap();
        assert_eq!(c.dims, [4, 10, 1]);
        assert!((c.affine.origin[0] - 0.002).abs() < 1e-12);
        let outside = RegionOfInterest { min: [1.0; 3], max: [2.0; 3] };
        assert!(matches!(crop_to_region(&scan, &outside), Err(ScanError::BadRegion { .. })));
    }
}

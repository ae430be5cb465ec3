//! Scan to signed distance field: the air mask of the scan, then the signed distance
//! to the air/tissue wall in metres (positive in air): by default to the scan's own
//! wall, its threshold isosurface (exact in the band fields learn), or by a voxel
//! convention (the tissue voxels' boxes, exactly or stochastically); a pure function of
//! the scan and the settings; the CLI wraps it with files.

use std::time::Instant;

use ct_volume::isosurface::ExactBand;
use ct_volume::mask::{air_mask, crop_to_region, MaskSettings, MaskStats, RegionOfInterest};
use ct_volume::{CtScan, ScanError, Volume};
use distance_transform::stochastic::{stochastic_signed_distance, StochasticParams};
use distance_transform::{signed_distance, Metric};
use field_training::exact_eval::Spread;

/// What the distance is measured to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DistanceReference {
    /// The scan's wall: the threshold isosurface of its interpolation
    /// ([`neural_field::WallField`]), exact within [`neural_field::sdf_volume::WALL_EXACT_BAND`].
    #[default]
    Isosurface,
    /// The tissue voxels' boxes ([`Metric::Boundary`]): the wall halfway between voxel
    /// centres, up to most of a voxel from where the scan shows it. Needed for the
    /// stochastic transform and for a mask that is opened or closed.
    VoxelBoxes,
}

/// How a scan becomes a distance field.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SdfSettings {
    pub mask: MaskSettings,
    /// Crop to this box (patient frame, metres) before anything else.
    pub roi: Option<RegionOfInterest>,
    pub reference: DistanceReference,
    /// Use the stochastic distance transform with these settings instead of the exact one
    /// (voxel boxes only).
    pub stochastic: Option<StochasticParams>,
}

/// A signed distance field and what it took to make it.
#[derive(Debug, Clone)]
pub struct SdfResult {
    /// Signed distance in metres: positive in air, negative in tissue.
    pub sdf: Volume<f32>,
    /// The scan after cropping, for pictures.
    pub scan: CtScan,
    pub mask: MaskStats,
    /// The scan's wall, when the distance was measured to it: what the field made from
    /// this volume is certified against between voxels.
    pub wall: Option<neural_field::WallField>,
    /// Where `sdf` is the wall's exact distance.
    pub wall_exact: Option<ExactBand>,
    pub mask_seconds: f64,
    pub distance_seconds: f64,
}

/// Errors of the pipeline.
#[derive(Debug, thiserror::Error)]
pub enum SdfError {
    #[error(transparent)]
    Scan(#[from] ScanError),
    #[error("distance transform: {0}")]
    Distance(String),
    #[error("the mask has no {0} voxel, so there is no wall to measure against (check --threshold-hu)")]
    OneClass(&'static str),
    #[error("{0} changes the air mask but not the scan's isosurface; measure to the voxel boxes instead (--reference voxel-boxes)")]
    NeedsVoxelBoxes(&'static str),
    #[error("the scan's wall: {0}")]
    Wall(#[from] neural_field::sdf_volume::SdfVolumeError),
}

/// Computes the signed distance field of `scan`.
pub fn scan_to_sdf(scan: &CtScan, settings: &SdfSettings) -> Result<SdfResult, SdfError> {
    let scan = match &settings.roi {
        Some(roi) => crop_to_region(scan, roi)?,
        None => scan.clone(),
    };
    let start = Instant::now();
    let (mask, stats) = air_mask(&scan, &settings.mask);
    let mask_seconds = start.elapsed().as_secs_f64();
    if stats.air_voxels == 0 {
        return Err(SdfError::OneClass("air"));
    }
    if stats.air_voxels == mask.len() {
        return Err(SdfError::OneClass("tissue"));
    }
    let start = Instant::now();
    let spacing = scan.affine.spacing();
    let (data, wall, wall_exact) = match settings.reference {
        DistanceReference::Isosurface => {
            let refuse = [
                (settings.stochastic.is_some(), "the stochastic transform"),
                (settings.mask.open_voxels > 0, "opening the mask"),
                (settings.mask.close_voxels > 0, "closing the mask"),
            ];
            if let Some((_, what)) = refuse.iter().find(|(set, _)| *set) {
                return Err(SdfError::NeedsVoxelBoxes(what));
            }
            let wall = neural_field::WallField::new(&scan, &settings.mask)?;
            let volume = wall.volume()?;
            (volume.data, Some(wall), volume.wall_exact)
        }
        DistanceReference::VoxelBoxes => {
            let data = match settings.stochastic {
                Some(params) => stochastic_signed_distance(&mask.data, mask.dims, spacing, Metric::Boundary, params),
                None => signed_distance(&mask.data, mask.dims, spacing, Metric::Boundary),
            }
            .map_err(|e| SdfError::Distance(e.to_string()))?;
            (data, None, None)
        }
    };
    let distance_seconds = start.elapsed().as_secs_f64();
    Ok(SdfResult {
        sdf: Volume { dims: mask.dims, data, affine: scan.affine },
        scan,
        mask: stats,
        wall,
        wall_exact,
        mask_seconds,
        distance_seconds,
    })
}

/// How far a voxel convention's distance is from the isosurface distance, over the air
/// voxels of the band: |convention - isosurface| and the signed mean (bias), metres.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ConventionError {
    pub voxels: u64,
    pub mean_m: f64,
    pub p99_m: f64,
    pub max_m: f64,
    /// Mean of convention - isosurface: negative where the convention reads the wall
    /// nearer than the isosurface is.
    pub bias_m: f64,
    /// The largest convention - isosurface (0 if it never reads the wall farther).
    pub overestimate_max_m: f64,
}

/// The two voxel conventions of the distance transform against the isosurface distance,
/// on the scan's own voxels of the air band.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ConventionReport {
    pub band_m: f64,
    /// To the nearest tissue voxel box ([`Metric::Boundary`], what fields learn).
    pub boundary: ConventionError,
    /// To the nearest tissue voxel centre ([`Metric::Centre`], scipy's and `edt`'s).
    pub centre: ConventionError,
}

/// Measures both voxel conventions of `scan` against the exact distance to its
/// threshold isosurface ([`neural_field::WallField`], its voxel distances exact within
/// the band), on the scan's air voxels whose isosurface distance is in `(0, band_m]`.
/// A voxel centre is air by the isosurface's interpolation exactly when it is air in
/// the mask, and the box convention is never more than a voxel diagonal beyond the
/// isosurface distance, so only the mask's air voxels within `band_m` plus a diagonal
/// by the box convention are measured.
pub fn compare_conventions(scan: &CtScan, mask: &MaskSettings, band_m: f64) -> Result<ConventionReport, SdfError> {
    use rayon::prelude::*;
    let wall = neural_field::WallField::new(scan, mask).map_err(|e| SdfError::Distance(e.to_string()))?;
    let (coarse, _) = air_mask(scan, mask);
    let spacing = scan.affine.spacing();
    let convention = |metric| {
        signed_distance(&coarse.data, coarse.dims, spacing, metric).map_err(|e| SdfError::Distance(e.to_string()))
    };
    let boundary = convention(Metric::Boundary)?;
    let centre = convention(Metric::Centre)?;
    let diagonal = (spacing[0] * spacing[0] + spacing[1] * spacing[1] + spacing[2] * spacing[2]).sqrt();
    // Within its exact band the wall's own volume holds the isosurface distance of
    // every voxel; beyond it each voxel is searched.
    let exact = wall.volume_exact_within(ExactBand { air_m: band_m + diagonal, tissue_m: 0.0 })?;
    let band: Vec<(usize, f64)> = (0..coarse.len())
        .into_par_iter()
        .filter(|&v| coarse.data[v] && (boundary[v] as f64) <= band_m + diagonal)
        .map(|v| (v, exact.data[v] as f64))
        .filter(|&(_, t)| t > 0.0 && t <= band_m)
        .collect();
    let measure = |values: &[f32]| {
        let signed: Vec<f64> = band.iter().map(|&(v, t)| values[v] as f64 - t).collect();
        let bias_m = signed.iter().sum::<f64>() / signed.len().max(1) as f64;
        let overestimate_max_m = signed.iter().copied().fold(0.0, f64::max);
        let error = Spread::of(&mut signed.iter().map(|e| e.abs()).collect::<Vec<_>>());
        ConventionError {
            voxels: band.len() as u64,
            mean_m: error.mean,
            p99_m: error.p99,
            max_m: error.max,
            bias_m,
            overestimate_max_m,
        }
    };
    Ok(ConventionReport { band_m, boundary: measure(&boundary), centre: measure(&centre) })
}

#[cfg(test)]
mod tests {
    use super::*;
    use ct_volume::phantom::{head_phantom, PhantomSettings};

    #[test]
    fn the_phantom_field_is_positive_in_the_airway_and_negative_in_tissue() {
        let scan = head_phantom(&PhantomSettings::tiny());
        let result = scan_to_sdf(&scan, &SdfSettings::default()).unwrap();
        let at = |p: [f64; 3]| {
            let v = result.sdf.affine.to_voxel_canonical(p).map(|x| x.round() as usize);
            result.sdf.get(v[0], v[1], v[2])
        };
        assert!(at([0.0, 0.045, -0.045]) > 0.0, "oral cavity is air");
        assert!(at([0.0, 0.0, 0.06]) < -0.02, "brain is deep in tissue");
        assert!(result.mask.enclosed_air_removed > 0, "sinuses are removed");
    }

    #[test]
    fn the_voxel_conventions_are_off_the_scan_s_wall_by_more_than_the_wall_is_off_the_exact_shape() {
        use ct_volume::exact::{scan, ExactShape, ScannerSettings};
        // The isosurface is within 0.55 mm of the exact tube (ct-volume's isosurface
        // tests); the conventions are measured against it here.
        let ct = scan(ExactShape::Tube, &ScannerSettings { spacing_m: [0.001; 3], noise_hu: 0.0, seed: 1 });
        let report = compare_conventions(&ct, &MaskSettings::default(), 0.02).unwrap();
        assert!(report.boundary.voxels > 1000 && report.boundary.voxels == report.centre.voxels, "{report:?}");
        // The box reads the wall nearer on average, the centre farther, each by up to
        // most of a voxel somewhere.
        assert!(report.boundary.bias_m < 0.0 && report.centre.bias_m > 0.0, "{report:?}");
        assert!(report.boundary.max_m > 0.0006 && report.centre.max_m > 0.0006, "{report:?}");
        assert!(report.centre.overestimate_max_m > 0.0006, "{report:?}");
    }

    #[test]
    fn the_default_volume_is_the_scan_s_wall_and_a_voxel_convention_is_asked_for_by_name() {
        use ct_volume::exact::{scan, ExactShape, ScannerSettings};
        let ct = scan(ExactShape::Slit, &ScannerSettings { spacing_m: [0.0015; 3], noise_hu: 0.0, seed: 1 });
        let wall = scan_to_sdf(&ct, &SdfSettings::default()).unwrap();
        let boxes =
            scan_to_sdf(&ct, &SdfSettings { reference: DistanceReference::VoxelBoxes, ..Default::default() }).unwrap();
        assert!(wall.wall.is_some() && wall.wall_exact.is_some() && boxes.wall.is_none());
        // Air voxels next to the wall: the boxes put it half a voxel off along an axis,
        // the isosurface where the scan shows it, and the two differ.
        let surface = wall.wall.as_ref().unwrap();
        let differ = (0..wall.sdf.data.len())
            .filter(|&v| wall.sdf.data[v] > 0.0 && wall.sdf.data[v] < 0.003)
            .filter(|&v| (wall.sdf.data[v] - boxes.sdf.data[v]).abs() > 1e-4)
            .count();
        assert!(differ > 100, "{differ}");
        let v = (0..wall.sdf.data.len()).find(|&v| wall.sdf.data[v] > 0.001).unwrap();
        let ijk = [v % ct.dims[0], (v / ct.dims[0]) % ct.dims[1], v / (ct.dims[0] * ct.dims[1])].map(|x| x as f64);
        let exact = neural_field::DistanceField::eval_inside(surface, ct.affine.to_patient(ijk)).0;
        assert!((wall.sdf.data[v] as f64 - exact).abs() < 1e-7);
        for settings in [
            SdfSettings { stochastic: Some(Default::default()), ..Default::default() },
            SdfSettings { mask: MaskSettings { open_voxels: 1, ..Default::default() }, ..Default::default() },
        ] {
            let err = scan_to_sdf(&ct, &settings).unwrap_err().to_string();
            assert!(err.contains("--reference voxel-boxes"), "{err}");
        }
    }

    #[test]
    fn a_threshold_that_leaves_no_wall_is_an_error() {
        let scan = head_phantom(&PhantomSettings::tiny());
        let settings =
            SdfSettings { mask: MaskSettings { threshold_hu: -5000.0, ..Default::default() }, ..Default::default() };
        assert!(matches!(scan_to_sdf(&scan, &settings), Err(SdfError::OneClass("air"))));
    }
}

//! Scan to signed distance field: the air mask of the scan, then the exact signed
//! Euclidean distance to the air/tissue wall in metres (positive in air), as a pure
//! function of the scan and the settings; the CLI wraps it with files.

use std::time::Instant;

use ct_volume::mask::{air_mask, crop_to_region, refined_air_mask, MaskSettings, MaskStats, RegionOfInterest};
use ct_volume::{CtScan, ScanError, Volume};
use distance_transform::stochastic::{stochastic_signed_distance, StochasticParams};
use distance_transform::{signed_distance, Metric};
use neural_field::exact_eval::Spread;

/// How a scan becomes a distance field.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SdfSettings {
    pub mask: MaskSettings,
    /// Crop to this box (patient frame, metres) before anything else.
    pub roi: Option<RegionOfInterest>,
    /// Use the stochastic distance transform with these settings instead of the exact one.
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
    let data = match settings.stochastic {
        Some(params) => stochastic_signed_distance(&mask.data, mask.dims, spacing, Metric::Boundary, params),
        None => signed_distance(&mask.data, mask.dims, spacing, Metric::Boundary),
    }
    .map_err(|e| SdfError::Distance(e.to_string()))?;
    let distance_seconds = start.elapsed().as_secs_f64();
    Ok(SdfResult {
        sdf: Volume { dims: mask.dims, data, affine: scan.affine },
        scan,
        mask: stats,
        mask_seconds,
        distance_seconds,
    })
}

/// The signed distance to the threshold isosurface of the scan's trilinear
/// interpolation, the sub-voxel wall clearance is judged against (issue 33, item 4): the
/// box-metric distance of [`refined_air_mask`] on a grid `refine` times finer, so it is
/// within half a fine voxel's diagonal of that isosurface wherever the wall is, rather
/// than the coarse staircase's half voxel. The volume is on the fine grid, whose voxel
/// `refine * (i, j, k)` is the scan's voxel `(i, j, k)`. Its size is `refine³` times the
/// scan's (CThead at 4: 578 M voxels, 2.9 GB with the mask).
pub fn isosurface_sdf(scan: &CtScan, mask: &MaskSettings, refine: usize) -> Result<Volume<f32>, SdfError> {
    let fine = refined_air_mask(scan, mask, refine);
    let air = fine.data.iter().filter(|&&a| a).count();
    if air == 0 {
        return Err(SdfError::OneClass("air"));
    }
    if air == fine.len() {
        return Err(SdfError::OneClass("tissue"));
    }
    let data = signed_distance(&fine.data, fine.dims, fine.affine.spacing(), Metric::Boundary)
        .map_err(|e| SdfError::Distance(e.to_string()))?;
    Ok(Volume { dims: fine.dims, data, affine: fine.affine })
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
    pub refine: usize,
    pub band_m: f64,
    /// To the nearest tissue voxel box ([`Metric::Boundary`], what fields learn).
    pub boundary: ConventionError,
    /// To the nearest tissue voxel centre ([`Metric::Centre`], scipy's and `edt`'s).
    pub centre: ConventionError,
}

/// Measures both voxel conventions of `scan` against its isosurface distance at
/// refinement `refine`, on the voxels whose isosurface distance is in `(0, band_m]`.
pub fn compare_conventions(
    scan: &CtScan,
    mask: &MaskSettings,
    refine: usize,
    band_m: f64,
) -> Result<ConventionReport, SdfError> {
    let truth = isosurface_sdf(scan, mask, refine)?;
    let (coarse, _) = air_mask(scan, mask);
    let spacing = scan.affine.spacing();
    let convention = |metric| {
        signed_distance(&coarse.data, coarse.dims, spacing, metric).map_err(|e| SdfError::Distance(e.to_string()))
    };
    let [nx, ny, nz] = scan.dims;
    let mut band = Vec::new();
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let t = truth.get(i * refine, j * refine, k * refine) as f64;
                if t > 0.0 && t <= band_m {
                    band.push((i + nx * (j + ny * k), t));
                }
            }
        }
    }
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
    Ok(ConventionReport {
        refine,
        band_m,
        boundary: measure(&convention(Metric::Boundary)?),
        centre: measure(&convention(Metric::Centre)?),
    })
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
    fn the_isosurface_distance_is_the_exact_one_to_within_its_fine_grid_unlike_the_voxel_distance() {
        use ct_volume::exact::{scan, ExactShape, ScannerSettings};
        let shape = ExactShape::Tube;
        let ct = scan(shape, &ScannerSettings { spacing_m: [0.001; 3], noise_hu: 0.0, seed: 1 });
        let mask = MaskSettings::default();
        let refine = 4;
        let truth = isosurface_sdf(&ct, &mask, refine).unwrap();
        let coarse = scan_to_sdf(&ct, &SdfSettings::default()).unwrap().sdf;
        assert_eq!(truth.dims, [317, 317, 317]);
        // Fine and coarse voxels in air whose nearest wall point the scan saw.
        let lo = truth.affine.origin[0] + 0.002;
        let hi = lo + 0.076;
        let seen = |p: [f64; 3]| {
            let exact = shape.distance(p);
            let wall = [0, 1, 2].map(|a| p[a] - exact.distance * exact.gradient[a]);
            (exact.distance > 0.0 && wall.iter().all(|&w| w >= lo && w <= hi)).then_some(exact.distance)
        };
        // Every 211th fine voxel (a prime, so the walk spreads over the whole grid), and
        // every coarse one.
        let mut fine_errors = Vec::new();
        for index in (0..truth.len()).step_by(211) {
            let v = [index % 317, (index / 317) % 317, index / (317 * 317)];
            if let Some(exact) = seen(truth.affine.to_patient(v.map(|x| x as f64))) {
                fine_errors.push((truth.data[index] as f64 - exact).abs());
            }
        }
        let mut coarse_errors = Vec::new();
        for (index, &d) in coarse.data.iter().enumerate() {
            let v = [index % 80, (index / 80) % 80, index / (80 * 80)];
            if let Some(exact) = seen(coarse.affine.to_patient(v.map(|x| x as f64))) {
                coarse_errors.push((d as f64 - exact).abs());
            }
        }
        let max = |e: &[f64]| e.iter().copied().fold(0.0, f64::max);
        let mean = |e: &[f64]| e.iter().sum::<f64>() / e.len() as f64;
        // Half a fine voxel's diagonal (0.22 mm) plus where the -400 HU threshold puts the
        // wall in a partial-volume ramp: 0.077 of the ramp's two voxels (0.15 mm).
        assert!(max(&fine_errors) < 0.00037, "isosurface distance max error {} mm", max(&fine_errors) * 1e3);
        assert!(mean(&fine_errors) < 0.0001, "mean {} mm", mean(&fine_errors) * 1e3);
        // The voxel distance it replaces is off by more than that.
        assert!(
            fine_errors.len() > 1000 && coarse_errors.len() > 1000,
            "{} {}",
            fine_errors.len(),
            coarse_errors.len()
        );
        assert!(max(&coarse_errors) > 0.0005, "voxel distance max error {} mm", max(&coarse_errors) * 1e3);
        assert!(mean(&coarse_errors) > 2.0 * mean(&fine_errors));

        let report = compare_conventions(&ct, &mask, refine, 0.02).unwrap();
        assert!(report.boundary.voxels > 1000);
        assert!(report.boundary.bias_m < 0.0, "{report:?}");
        assert!(report.boundary.max_m > 0.0005 && report.centre.max_m > 0.0005, "{report:?}");
    }

    #[test]
    fn a_threshold_that_leaves_no_wall_is_an_error() {
        let scan = head_phantom(&PhantomSettings::tiny());
        let settings =
            SdfSettings { mask: MaskSettings { threshold_hu: -5000.0, ..Default::default() }, ..Default::default() };
        assert!(matches!(scan_to_sdf(&scan, &settings), Err(SdfError::OneClass("air"))));
    }
}

//! Scan to signed distance field: the air mask of the scan, then the exact signed
//! Euclidean distance to the air/tissue wall in metres (positive in air), as a pure
//! function of the scan and the settings; the CLI wraps it with files.

use std::time::Instant;

use ct_volume::mask::{air_mask, crop_to_region, MaskSettings, MaskStats, RegionOfInterest};
use ct_volume::{CtScan, ScanError, Volume};
use distance_transform::stochastic::{stochastic_signed_distance, StochasticParams};
use distance_transform::{signed_distance, Metric};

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
    fn a_threshold_that_leaves_no_wall_is_an_error() {
        let scan = head_phantom(&PhantomSettings::tiny());
        let settings =
            SdfSettings { mask: MaskSettings { threshold_hu: -5000.0, ..Default::default() }, ..Default::default() };
        assert!(matches!(scan_to_sdf(&scan, &settings), Err(SdfError::OneClass("air"))));
    }
}

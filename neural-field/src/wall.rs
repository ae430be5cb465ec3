//! The scan's own wall as a distance field: the exact distance to the threshold
//! isosurface of the scan's interpolation ([`ct_volume::isosurface`]), behind the same
//! query interface as the learned fields, so clearance can be judged and fields
//! certified ([`crate::eval::evaluate_against_wall`]) against where the scan shows the
//! wall rather than a voxel convention.

use ct_volume::isosurface::{ExactBand, Isosurface};
use ct_volume::mask::MaskSettings;
use ct_volume::CtScan;

use crate::sdf_volume::{SdfVolumeError, WALL_EXACT_BAND};
use crate::{Bounds, DistanceField, SdfVolume};

/// The isosurface distance of one scan.
#[derive(Debug, Clone)]
pub struct WallField {
    surface: Isosurface,
    bounds: Bounds,
    affine: ct_volume::Affine,
    dims: [usize; 3],
}

impl WallField {
    pub fn new(scan: &CtScan, mask: &MaskSettings) -> Result<Self, SdfVolumeError> {
        if mask.open_voxels > 0 || mask.close_voxels > 0 {
            return Err(SdfVolumeError::Morphology);
        }
        let surface = Isosurface::new(scan, mask)?;
        let last = scan.dims.map(|n| (n - 1) as f64);
        let bounds = Bounds { min: scan.affine.origin, max: scan.affine.to_patient(last) };
        Ok(Self { surface, bounds, affine: scan.affine, dims: scan.dims })
    }

    /// The wall's signed distance at every voxel of the scan, exact within
    /// [`WALL_EXACT_BAND`] ([`Isosurface::voxel_distances`]): what fields learn from.
    pub fn volume(&self) -> Result<SdfVolume, SdfVolumeError> {
        self.volume_exact_within(WALL_EXACT_BAND)
    }

    /// [`Self::volume`], exact only within `band` (the cost is the exact search there):
    /// for a view of the wall near it, not for training.
    pub fn volume_exact_within(&self, band: ExactBand) -> Result<SdfVolume, SdfVolumeError> {
        let data = self.surface.voxel_distances(band);
        let mut volume = SdfVolume::new(ct_volume::Volume { dims: self.dims, data, affine: self.affine }, None)?;
        volume.wall_exact = Some(band);
        Ok(volume)
    }

    pub fn surface(&self) -> &Isosurface {
        &self.surface
    }
}

impl DistanceField for WallField {
    fn bounds(&self) -> Bounds {
        self.bounds
    }

    /// The signed distance and its gradient, the unit vector from the wall's nearest
    /// point (away from the wall in air, towards it in tissue).
    fn eval_inside(&self, p: [f64; 3]) -> (f64, [f64; 3]) {
        with_gradient(p, self.surface.distance(p))
    }
}

impl WallField {
    /// [`DistanceField::eval_inside`], given that some point of the wall lies within
    /// `bound` of `p` ([`Isosurface::distance_within`]): the same answer, sooner.
    pub fn eval_within(&self, p: [f64; 3], bound: f64) -> (f64, [f64; 3]) {
        with_gradient(p, self.surface.distance_within(p, bound))
    }
}

/// The distance and the unit vector from the wall's nearest point (away from the wall
/// in air, towards it in tissue).
fn with_gradient(p: [f64; 3], wall: ct_volume::isosurface::WallDistance) -> (f64, [f64; 3]) {
    let away = [0, 1, 2].map(|a| p[a] - wall.nearest[a]);
    let length = (away[0] * away[0] + away[1] * away[1] + away[2] * away[2]).sqrt();
    if length == 0.0 {
        return (0.0, [0.0; 3]);
    }
    let sign = wall.distance.signum();
    (wall.distance, away.map(|v| sign * v / length))
}

#[cfg(test)]
mod tests {
    use super::*;
    use ct_volume::exact::{scan, ExactShape, ScannerSettings};

    #[test]
    fn the_wall_field_answers_the_exact_tube_s_distance_and_gradient() {
        let ct = scan(ExactShape::Tube, &ScannerSettings { spacing_m: [0.001; 3], noise_hu: 0.0, seed: 1 });
        let field = WallField::new(&ct, &MaskSettings::default()).unwrap();
        for p in [[0.001, 0.002, 0.0], [0.004, -0.002, 0.003], [0.0, 0.012, 0.0], [0.01, 0.0, -0.01]] {
            let exact = ExactShape::Tube.distance(p);
            let (d, g) = field.eval_inside(p);
            assert!((d - exact.distance).abs() < 2e-4, "at {p:?}: {d} against {}", exact.distance);
            // The wall is flat facets a fraction of a voxel across: the direction to the
            // nearest point of one is within 10 degrees of the curved tube's normal.
            let cos = (0..3).map(|a| g[a] * exact.gradient[a]).sum::<f64>();
            assert!(cos > 10f64.to_radians().cos(), "at {p:?}: gradient {g:?} against {:?}", exact.gradient);
        }
        // Beyond the scan: tissue, as every field answers there.
        let mut d = [0.0];
        field.query(&[[0.0, 0.0, 0.5]], &mut d, &mut [[0.0; 3]]).unwrap();
        assert!(d[0] < -0.4);
    }
}

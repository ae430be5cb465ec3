//! The grid field: interpolation of the distance volume itself, trilinear or tricubic
//! (Catmull-Rom). Both are exact on the voxels by construction, so they answer "what
//! does the neural field buy" in memory (one float per voxel) and in gradient quality:
//! the trilinear gradient jumps at every cell face and is one-sided on the voxels; the
//! tricubic one is continuous and on the voxels is the volume's own central
//! difference, the reference of Table I, at 64 voxels a point instead of 8.

use crate::{Bounds, DistanceField, SdfVolume};

/// How a grid field interpolates between voxels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum GridInterpolation {
    /// 8 voxels a point; the value never leaves the range of the cell's corners.
    #[default]
    Trilinear,
    /// Catmull-Rom over 4 x 4 x 4 voxels: gradient continuous, central differences on
    /// the voxels ([`SdfVolume::tricubic`]).
    Tricubic,
}

impl GridInterpolation {
    /// The polynomial order recorded in a manifest (`interpolation_order`).
    pub fn order(self) -> u32 {
        match self {
            GridInterpolation::Trilinear => 1,
            GridInterpolation::Tricubic => 3,
        }
    }

    /// The interpolation of a manifest's `interpolation_order`.
    pub fn from_order(order: f64) -> Result<Self, String> {
        if order == 1.0 {
            Ok(GridInterpolation::Trilinear)
        } else if order == 3.0 {
            Ok(GridInterpolation::Tricubic)
        } else {
            Err(format!("grid interpolation_order must be 1 (trilinear) or 3 (tricubic), got {order}"))
        }
    }
}

/// Interpolation of a signed distance volume.
#[derive(Debug, Clone)]
pub struct GridField {
    pub volume: SdfVolume,
    pub interpolation: GridInterpolation,
}

impl GridField {
    /// Trilinear interpolation of `volume`.
    pub fn new(volume: SdfVolume) -> Self {
        Self { volume, interpolation: GridInterpolation::Trilinear }
    }

    pub fn with_interpolation(volume: SdfVolume, interpolation: GridInterpolation) -> Self {
        Self { volume, interpolation }
    }

    /// Bytes of model parameters (the distance values).
    pub fn parameter_bytes(&self) -> usize {
        self.volume.data.len() * std::mem::size_of::<f32>()
    }
}

impl DistanceField for GridField {
    fn bounds(&self) -> Bounds {
        self.volume.bounds()
    }

    fn eval_inside(&self, p: [f64; 3]) -> (f64, [f64; 3]) {
        let ijk = self.volume.voxel_index(p);
        match self.interpolation {
            GridInterpolation::Trilinear => self.volume.trilinear(ijk),
            GridInterpolation::Tricubic => self.volume.tricubic(ijk),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sdf_volume::tests::sphere;

    #[test]
    fn the_grid_field_reproduces_the_voxels_and_is_conservative_outside() {
        let v = sphere(16, 0.002, 0.01);
        for interpolation in [GridInterpolation::Trilinear, GridInterpolation::Tricubic] {
            let field = GridField::with_interpolation(v.clone(), interpolation);
            let points = [v.position([4.0, 5.0, 6.0]), [1.0, 0.0, 0.0]];
            let mut d = [0.0; 2];
            let mut g = [[0.0; 3]; 2];
            field.query(&points, &mut d, &mut g).unwrap();
            assert!((d[0] - v.get(4, 5, 6) as f64).abs() < 1e-9, "{interpolation:?}");
            assert!(d[1] < -0.9, "{interpolation:?}: a point a metre away is deep tissue: {}", d[1]);
            assert!(g[1][0] < -0.99);
        }
    }

    #[test]
    fn only_orders_one_and_three_are_grid_interpolations() {
        for interpolation in [GridInterpolation::Trilinear, GridInterpolation::Tricubic] {
            assert_eq!(GridInterpolation::from_order(interpolation.order() as f64), Ok(interpolation));
        }
        for bad in [0.0, 2.0, 1.5, f64::NAN] {
            let error = GridInterpolation::from_order(bad).unwrap_err();
            assert!(error.contains("interpolation_order must be 1 (trilinear) or 3 (tricubic)"), "{error}");
        }
    }
}

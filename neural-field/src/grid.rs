//! The grid field: trilinear interpolation of the distance volume itself. It is exact
//! on the voxels by construction, so it answers "what does the neural field buy" in
//! memory (one float per voxel) and in gradient smoothness (its gradient jumps at every
//! cell face).

use crate::{Bounds, DistanceField, SdfVolume};

/// Trilinear interpolation of a signed distance volume.
#[derive(Debug, Clone)]
pub struct GridField {
    pub volume: SdfVolume,
}

impl GridField {
    pub fn new(volume: SdfVolume) -> Self {
        Self { volume }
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
        self.volume.trilinear(self.volume.voxel_index(p))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sdf_volume::tests::sphere;

    #[test]
    fn the_grid_field_reproduces_the_voxels_and_is_conservative_outside() {
        let v = sphere(16, 0.002, 0.01);
        let field = GridField::new(v.clone());
        let points = [v.position([4.0, 5.0, 6.0]), [1.0, 0.0, 0.0]];
        let mut d = [0.0; 2];
        let mut g = [[0.0; 3]; 2];
        field.query(&points, &mut d, &mut g).unwrap();
        assert!((d[0] - v.get(4, 5, 6) as f64).abs() < 1e-9);
        assert!(d[1] < -0.9, "a point a metre away is deep tissue: {}", d[1]);
        assert!(g[1][0] < -0.99);
    }
}

//! Analytic fields for tests and benchmarks: exact distances and gradients, so the QP
//! is checked against geometry rather than against a learned model.

use neural_field::{Bounds, DistanceField};

use crate::vec3::{self, V3};

/// Tissue on the far side of a plane: `d = n . x - offset` for unit normal `n`.
#[derive(Debug, Clone, Copy)]
pub struct PlaneField {
    pub normal: V3,
    pub offset: f64,
}

impl DistanceField for PlaneField {
    fn bounds(&self) -> Bounds {
        Bounds { min: [-1.0; 3], max: [1.0; 3] }
    }

    fn eval_inside(&self, p: V3) -> (f64, V3) {
        (vec3::dot(self.normal, p) - self.offset, self.normal)
    }
}

/// A spherical cavity of air: `d = r - |x - c|`, gradient towards the centre.
#[derive(Debug, Clone, Copy)]
pub struct CavityField {
    pub centre: V3,
    pub radius: f64,
}

impl DistanceField for CavityField {
    fn bounds(&self) -> Bounds {
        Bounds { min: [-1.0; 3], max: [1.0; 3] }
    }

    fn eval_inside(&self, p: V3) -> (f64, V3) {
        let r = vec3::sub(p, self.centre);
        let len = vec3::norm(r).max(1e-12);
        (self.radius - len, vec3::scale(r, -1.0 / len))
    }
}

//! Distance fields of the patient's airway behind one query interface: the fast
//! multiresolution model (default; a network plus a sparse residual where the network
//! is furthest off), the source method's coordinate MLP (reference) and
//! plain trilinear or tricubic interpolation of the distance volume (reference), their
//! artifacts and the wall as a mesh. Training and evaluation are `field-training`'s,
//! so the follower, which only loads and queries, links none of it.
//!
//! Every field answers signed distance in metres (positive in air) and its gradient in
//! the `patient` frame for a batch of points, into caller-provided buffers, without
//! allocating. Outside the model's bounds the answer is conservative (DESIGN.md): the
//! point is treated as tissue, at least as deep as its distance to the bounds, with a
//! gradient pointing back into them.

pub mod artifact;
pub mod encoding;
pub mod fast;
pub mod grid;
pub mod mesh;
pub mod mlp;
pub mod reference;
pub mod residual;
pub mod sdf_volume;
pub mod wall;

pub use artifact::{load_model, save_model, AnyField, ArtifactError};

/// A model's or training's setting outside what it may be: which setting (its field's
/// name) and the sentence that says why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{problem}")]
pub struct InvalidSetting {
    pub setting: &'static str,
    pub problem: String,
}

/// An [`InvalidSetting`] of `setting`, saying `problem`.
pub fn invalid(setting: &'static str, problem: String) -> InvalidSetting {
    InvalidSetting { setting, problem }
}
pub use fast::FastField;
pub use grid::{GridField, GridInterpolation};
pub use reference::MlpField;
pub use sdf_volume::SdfVolume;
pub use wall::{ExactNearWall, WallField};

/// The box a model is defined on, in the `patient` frame, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bounds {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

impl Bounds {
    /// The point of the box nearest to `p`, and how far `p` is from it (0 inside).
    #[inline(always)]
    pub fn clamp(&self, p: [f64; 3]) -> ([f64; 3], f64) {
        // Written out: the fast query inlines this into its AVX2 code, and a closure
        // would stay out of line.
        let q = [
            p[0].clamp(self.min[0], self.max[0]),
            p[1].clamp(self.min[1], self.max[1]),
            p[2].clamp(self.min[2], self.max[2]),
        ];
        if q == p {
            // Inside, the query's usual case: no square root.
            return (q, 0.0);
        }
        let outside = ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt();
        (q, outside)
    }

    /// Position of `p` in the box as fractions of each side, 0..1 inside.
    pub fn normalise(&self, p: [f64; 3]) -> [f64; 3] {
        let e = self.extent();
        [(p[0] - self.min[0]) / e[0], (p[1] - self.min[1]) / e[1], (p[2] - self.min[2]) / e[2]]
    }

    pub fn extent(&self) -> [f64; 3] {
        [self.max[0] - self.min[0], self.max[1] - self.min[1], self.max[2] - self.min[2]]
    }

    pub fn to_aabb(self) -> proto::Aabb {
        proto::Aabb { min: self.min.into(), max: self.max.into() }
    }

    pub fn from_aabb(b: &proto::Aabb) -> Self {
        Self { min: b.min.to_array(), max: b.max.to_array() }
    }
}

/// Why a batch query was refused; the caller must treat every point as unsafe.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum QueryError {
    #[error("{points} points but {distances} distance and {gradients} gradient slots")]
    LengthMismatch { points: usize, distances: usize, gradients: usize },
    #[error("point {index} has a non-finite coordinate")]
    NonFinitePoint { index: usize },
}

/// A signed distance field in the `patient` frame.
pub trait DistanceField: Send + Sync {
    /// Where the model is defined.
    fn bounds(&self) -> Bounds;

    /// Distance (metres) and gradient at a point inside [`Self::bounds`]; callers go
    /// through [`Self::query`], which handles the outside.
    fn eval_inside(&self, p: [f64; 3]) -> (f64, [f64; 3]);

    /// Distances and gradients for a batch of points, allocation-free. A point outside
    /// the bounds by `s` metres gets `min(d(q), 0) - s`, where `q` is the nearest point
    /// of the bounds, and the unit gradient towards `q`: tissue, never free space.
    fn query(&self, points: &[[f64; 3]], distances: &mut [f64], gradients: &mut [[f64; 3]]) -> Result<(), QueryError> {
        check_batch(points, distances, gradients)?;
        let bounds = self.bounds();
        for ((p, d), g) in points.iter().zip(distances.iter_mut()).zip(gradients.iter_mut()) {
            (*d, *g) = conservative(&bounds, *p, |q| self.eval_inside(q));
        }
        Ok(())
    }
}

/// A shared field answers as the field it shares (the study hands one trained field to
/// many followers, each of which owns its field).
impl<T: DistanceField + ?Sized> DistanceField for std::sync::Arc<T> {
    fn bounds(&self) -> Bounds {
        (**self).bounds()
    }

    fn eval_inside(&self, p: [f64; 3]) -> (f64, [f64; 3]) {
        (**self).eval_inside(p)
    }

    fn query(&self, points: &[[f64; 3]], distances: &mut [f64], gradients: &mut [[f64; 3]]) -> Result<(), QueryError> {
        (**self).query(points, distances, gradients)
    }
}

/// The checks every batch query makes before answering anything.
pub fn check_batch(points: &[[f64; 3]], distances: &[f64], gradients: &[[f64; 3]]) -> Result<(), QueryError> {
    if points.len() != distances.len() || points.len() != gradients.len() {
        return Err(QueryError::LengthMismatch {
            points: points.len(),
            distances: distances.len(),
            gradients: gradients.len(),
        });
    }
    if let Some(index) = points.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        return Err(QueryError::NonFinitePoint { index });
    }
    Ok(())
}

/// The conservative answer of [`DistanceField::query`] for one point.
#[inline(always)]
pub fn conservative(bounds: &Bounds, p: [f64; 3], eval: impl FnOnce([f64; 3]) -> (f64, [f64; 3])) -> (f64, [f64; 3]) {
    let (q, outside) = bounds.clamp(p);
    // One call of `eval`, not one for each case: the fast model's query passes closures
    // marked to be inlined into its AVX2 function, and each call site is a copy.
    let answer = eval(if outside == 0.0 { p } else { q });
    conservative_answer(p, q, outside, answer)
}

/// [`conservative`]'s answer for `p` from the model's answer at `q`, the point of the
/// bounds nearest to `p` and `outside` metres from it (`q` is `p` and `outside` 0
/// inside), for a batch query that evaluates its points in steps.
#[inline(always)]
pub fn conservative_answer(p: [f64; 3], q: [f64; 3], outside: f64, (d, g): (f64, [f64; 3])) -> (f64, [f64; 3]) {
    if outside == 0.0 {
        return (d, g);
    }
    let towards = [0, 1, 2].map(|a| (q[a] - p[a]) / outside);
    (d.min(0.0) - outside, towards)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A field that claims free space everywhere inside.
    struct Open;
    impl DistanceField for Open {
        fn bounds(&self) -> Bounds {
            Bounds { min: [0.0; 3], max: [1.0; 3] }
        }
        fn eval_inside(&self, _: [f64; 3]) -> (f64, [f64; 3]) {
            (0.5, [0.0, 0.0, 1.0])
        }
    }

    #[test]
    fn outside_the_bounds_is_tissue_with_a_gradient_back_inside() {
        let mut d = [0.0; 3];
        let mut g = [[0.0; 3]; 3];
        Open.query(&[[0.5, 0.5, 0.5], [1.5, 0.5, 0.5], [0.5, -0.25, 0.5]], &mut d, &mut g).unwrap();
        assert_eq!(d[0], 0.5);
        assert!((d[1] + 0.5).abs() < 1e-12, "{}", d[1]);
        assert_eq!(g[1], [-1.0, 0.0, 0.0]);
        assert!((d[2] + 0.25).abs() < 1e-12);
        assert_eq!(g[2], [0.0, 1.0, 0.0]);
    }

    #[test]
    fn bad_batches_are_refused() {
        let mut d = [0.0; 2];
        let mut g = [[0.0; 3]; 2];
        assert!(matches!(Open.query(&[[0.0; 3]], &mut d, &mut g), Err(QueryError::LengthMismatch { .. })));
        let points = [[0.1; 3], [0.1, f64::NAN, 0.1]];
        assert_eq!(Open.query(&points, &mut d, &mut g), Err(QueryError::NonFinitePoint { index: 1 }));
    }
}

//! The tool's clearance as S8 judges it: over the whole capsule (every point of every
//! segment between the tool's samples, not only the samples the QP constrains), against
//! a reference distance such as the scan's exact one.
//!
//! The axis is sampled every `spacing` or closer; between two axis points `h` apart
//! whose distances are at least `D`, no point of the segment is closer than
//! `sqrt(D^2 - h^2/4)` to any tissue point (expand `|t - x|^2` along the segment), and
//! at least `D - h/2` for any 1-Lipschitz distance, so the figure is a lower bound of the
//! true least clearance that is within `h^2 / (8 D)` of it (under a micrometre at the
//! default 0.25 mm and millimetres of clearance).

use neural_field::DistanceField;

use crate::tool::Tool;
use crate::vec3::{self, Quat, V3};

/// Axis spacing for the reports, metres.
pub const DEFAULT_SPACING_M: f64 = 0.25e-3;

/// Dense axis points of one tool and the buffers to query them.
pub struct SurfaceClearance {
    /// Axis points in the flange frame, in order along the polyline.
    axis: Vec<V3>,
    /// Distance between consecutive axis points, metres (0 between segments' shared ends).
    gaps: Vec<f64>,
    radius_m: f64,
    points: Vec<V3>,
    distances: Vec<f64>,
    gradients: Vec<V3>,
}

impl SurfaceClearance {
    /// The tool's axis sampled at most `spacing_m` apart, every sample included.
    pub fn new(tool: &Tool, spacing_m: f64) -> Self {
        let spacing_m = spacing_m.max(1e-6);
        let mut axis = vec![tool.samples[0]];
        let mut gaps = Vec::new();
        for pair in tool.samples.windows(2) {
            let length = vec3::norm(vec3::sub(pair[1], pair[0]));
            let pieces = ((length / spacing_m).ceil() as usize).max(1);
            for i in 1..=pieces {
                let s = i as f64 / pieces as f64;
                axis.push(vec3::add(pair[0], vec3::scale(vec3::sub(pair[1], pair[0]), s)));
                gaps.push(length / pieces as f64);
            }
        }
        let n = axis.len();
        Self {
            axis,
            gaps,
            radius_m: tool.radius_m,
            points: vec![[0.0; 3]; n],
            distances: vec![0.0; n],
            gradients: vec![[0.0; 3]; n],
        }
    }

    /// The least clearance of the tool's surface (distance minus radius), metres, for the
    /// pivot at `p` with orientation `q`; minus infinity when `reference` refuses the query.
    pub fn measure(&mut self, reference: &dyn DistanceField, p: V3, q: Quat) -> f64 {
        self.place(p, q);
        if reference.query(&self.points, &mut self.distances, &mut self.gradients).is_err() {
            return f64::NEG_INFINITY;
        }
        self.least()
    }

    /// [`Self::measure`] with any distance function of a patient-frame point (for a
    /// caller with its own convention outside the reference's bounds).
    pub fn measure_by(&mut self, p: V3, q: Quat, distance: impl Fn(V3) -> f64) -> f64 {
        self.place(p, q);
        for (d, x) in self.distances.iter_mut().zip(&self.points) {
            *d = distance(*x);
        }
        self.least()
    }

    /// [`Self::measure`] with the distances of the placed axis points (in axis order)
    /// filled in by `fill`, for a caller that keeps state from call to call (the audit's
    /// exact truth, evaluated only where it can matter).
    pub fn measure_with(&mut self, p: V3, q: Quat, fill: impl FnOnce(&[V3], &mut [f64])) -> f64 {
        self.place(p, q);
        fill(&self.points, &mut self.distances);
        self.least()
    }

    /// The tool's radius, metres: clearance is the axis distance less this.
    pub fn radius_m(&self) -> f64 {
        self.radius_m
    }

    /// The largest step between consecutive axis points, metres.
    pub fn largest_gap_m(&self) -> f64 {
        self.gaps.iter().cloned().fold(0.0, f64::max)
    }

    fn place(&mut self, p: V3, q: Quat) {
        for (out, a) in self.points.iter_mut().zip(&self.axis) {
            *out = vec3::add(p, vec3::rotate(q, *a));
        }
    }

    fn least(&self) -> f64 {
        let d = &self.distances;
        let mut least = d[0];
        for (i, &h) in self.gaps.iter().enumerate() {
            least = least.min(between(d[i], d[i + 1], h));
        }
        // NaN from the reference is no clearance at all.
        if least.is_nan() {
            return f64::NEG_INFINITY;
        }
        least - self.radius_m
    }

    /// Axis points measured per call.
    pub fn len(&self) -> usize {
        self.axis.len()
    }

    pub fn is_empty(&self) -> bool {
        self.axis.is_empty()
    }
}

/// The least distance along a segment `h` long whose ends are `a` and `b` from tissue.
fn between(a: f64, b: f64, h: f64) -> f64 {
    let d = a.min(b);
    if d > h / 2.0 {
        (d * d - h * h / 4.0).sqrt()
    } else {
        d - h / 2.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::PlaneField;

    /// Tissue in a ball: the least distance of a segment passing beside it is at the
    /// segment's closest point, which no sample need hit.
    struct Ball {
        centre: V3,
        radius: f64,
    }

    impl DistanceField for Ball {
        fn bounds(&self) -> neural_field::Bounds {
            neural_field::Bounds { min: [-1.0; 3], max: [1.0; 3] }
        }
        fn eval_inside(&self, p: V3) -> (f64, V3) {
            let r = vec3::sub(p, self.centre);
            let len = vec3::norm(r);
            (len - self.radius, vec3::scale(r, 1.0 / len))
        }
    }

    #[test]
    fn the_surface_between_two_samples_is_measured_not_only_the_samples() {
        // Two samples 40 mm apart on x; a 1 mm ball of tissue 6 mm below the middle.
        let tool = Tool::from_samples(vec![[0.0; 3], [0.04, 0.0, 0.0]], 0.002).unwrap();
        let ball = Ball { centre: [0.02, 0.0, -0.006], radius: 0.001 };
        let mut clearance = SurfaceClearance::new(&tool, DEFAULT_SPACING_M);
        let measured = clearance.measure(&ball, [0.0; 3], [0.0, 0.0, 0.0, 1.0]);
        // Exact: 6 - 1 - 2 = 3 mm at the middle; the samples alone say 20.9 - 1 - 2.
        assert!((measured - 0.003).abs() < 1e-5 && measured <= 0.003, "{measured}");
        let floor = PlaneField { normal: [0.0, 0.0, 1.0], offset: -0.01 };
        let flat = clearance.measure(&floor, [0.0; 3], [0.0, 0.0, 0.0, 1.0]);
        assert!((flat - 0.008).abs() < 1e-6, "{flat}");
    }
}

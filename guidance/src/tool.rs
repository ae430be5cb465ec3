//! Tool models: where on the tool clearance is enforced. A tool is a polyline of sample
//! points in the flange frame (the pivot is the flange origin) with a radius: its
//! surface is the capsule around every segment between consecutive samples, and the
//! QP keeps the whole of it out, not only the samples (see [`crate::qp`]).

use crate::vec3::{self, Quat, V3};

/// Most sample points a tool may have.
pub const MAX_SAMPLES: usize = 256;

/// A rigid tool.
#[derive(Debug, Clone, PartialEq)]
pub struct Tool {
    /// Sample points in the flange frame, metres.
    pub samples: Vec<V3>,
    /// Tool radius, metres, added to `d_safe` at every sample.
    pub radius_m: f64,
    /// Length of the stick (for reports), metres; 0 for other tools.
    pub length_m: f64,
}

/// Why a tool description is refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ToolError {
    #[error("a tool needs 1..={MAX_SAMPLES} sample points, got {0}")]
    SampleCount(usize),
    #[error("tool {what} must be finite and in {min}..={max} m, got {value}")]
    Size { what: &'static str, value: f64, min: f64, max: f64 },
    #[error("tool sample point {0} is not finite or lies more than 1 m from the flange")]
    Sample(usize),
}

impl Tool {
    /// The source method's straight stick: `n` points from the pivot (flange origin)
    /// along the flange +z axis to the tip, evenly spaced, both ends included.
    pub fn stick(length_m: f64, radius_m: f64, n: usize) -> Result<Self, ToolError> {
        if !length_m.is_finite() || !(0.001..=1.0).contains(&length_m) {
            return Err(ToolError::Size { what: "length", value: length_m, min: 0.001, max: 1.0 });
        }
        if !(2..=MAX_SAMPLES).contains(&n) {
            return Err(ToolError::SampleCount(n));
        }
        let samples = (0..n).map(|k| [0.0, 0.0, length_m * k as f64 / (n - 1) as f64]).collect();
        Self::from_samples(samples, radius_m).map(|t| Self { length_m, ..t })
    }

    /// Any rigid tool given by its sample points in the flange frame.
    pub fn from_samples(samples: Vec<V3>, radius_m: f64) -> Result<Self, ToolError> {
        if !(1..=MAX_SAMPLES).contains(&samples.len()) {
            return Err(ToolError::SampleCount(samples.len()));
        }
        if !radius_m.is_finite() || !(0.0..=0.05).contains(&radius_m) {
            return Err(ToolError::Size { what: "radius", value: radius_m, min: 0.0, max: 0.05 });
        }
        if let Some(i) = samples.iter().position(|s| !s.iter().all(|v| v.is_finite()) || vec3::norm(*s) > 1.0) {
            return Err(ToolError::Sample(i));
        }
        Ok(Self { samples, radius_m, length_m: 0.0 })
    }

    /// The longest segment between consecutive samples, metres (0 for one sample).
    pub fn max_gap_m(&self) -> f64 {
        self.samples.windows(2).map(|w| vec3::norm(vec3::sub(w[1], w[0]))).fold(0.0, f64::max)
    }

    /// The index of the sample farthest from the pivot (the stick's tip).
    pub fn farthest_sample(&self) -> usize {
        (0..self.samples.len())
            .max_by(|&a, &b| vec3::norm(self.samples[a]).total_cmp(&vec3::norm(self.samples[b])))
            .unwrap_or(0)
    }

    /// The sample points in the patient frame for the pivot at `p` with orientation `q`.
    #[inline]
    pub fn place(&self, p: V3, q: Quat, out: &mut [V3]) {
        for (o, s) in out.iter_mut().zip(&self.samples) {
            *o = vec3::add(p, vec3::rotate(q, *s));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stick_runs_from_the_pivot_along_the_flange_z_axis() {
        let t = Tool::stick(0.2, 0.004, 5).unwrap();
        assert_eq!(t.samples.first(), Some(&[0.0, 0.0, 0.0]));
        assert_eq!(t.samples.last(), Some(&[0.0, 0.0, 0.2]));
        let mut out = [[0.0; 3]; 5];
        // Pointing along patient -y after a quarter turn about x.
        let q = vec3::from_rotation_vector([std::f64::consts::FRAC_PI_2, 0.0, 0.0]);
        t.place([0.1, 0.0, 0.0], q, &mut out);
        assert!(vec3::norm(vec3::sub(out[4], [0.1, -0.2, 0.0])) < 1e-12, "{:?}", out[4]);
    }

    #[test]
    fn bad_tools_are_refused() {
        assert!(matches!(Tool::stick(0.2, 0.004, 1), Err(ToolError::SampleCount(1))));
        assert!(matches!(Tool::stick(-0.2, 0.004, 8), Err(ToolError::Size { what: "length", .. })));
        assert!(matches!(Tool::from_samples(vec![[0.0, 0.0, f64::NAN]], 0.0), Err(ToolError::Sample(0))));
        assert!(matches!(Tool::from_samples(vec![[0.0; 3]], 0.5), Err(ToolError::Size { what: "radius", .. })));
    }
}

//! The source method's model, kept as the reference to beat: a coordinate MLP (4 hidden
//! layers of 512 ReLU units by default) on the normalised coordinates of the volume
//! (`2 (p - min) / (max - min) - 1`, so -1..1 per axis), one linear output scaled to
//! metres.

use crate::mlp::Mlp;
use crate::{invalid, InvalidSetting};
use crate::{Bounds, DistanceField};

/// Shape of the reference MLP.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MlpConfig {
    pub hidden_width: usize,
    pub hidden_layers: usize,
    /// The output is distance divided by this, metres.
    pub output_scale_m: f64,
}

impl Default for MlpConfig {
    /// The source method's 4 x 512.
    fn default() -> Self {
        Self { hidden_width: 512, hidden_layers: 4, output_scale_m: 0.02 }
    }
}

impl MlpConfig {
    pub fn validate(&self) -> Result<(), InvalidSetting> {
        Mlp::validate_shape(3, self.hidden_width, self.hidden_layers)?;
        if !(self.output_scale_m.is_finite() && self.output_scale_m > 0.0) {
            return Err(invalid(
                "output_scale_m",
                format!("output scale must be positive, got {} m", self.output_scale_m),
            ));
        }
        Ok(())
    }
}

/// A trained (or loaded) reference MLP.
#[derive(Debug, Clone, PartialEq)]
pub struct MlpField {
    pub config: MlpConfig,
    pub bounds: Bounds,
    pub mlp: Mlp,
}

impl MlpField {
    pub fn new(config: MlpConfig, bounds: Bounds) -> Self {
        Self { config, bounds, mlp: Mlp::new(3, config.hidden_width, config.hidden_layers) }
    }

    /// The network's input for a patient point.
    pub fn input(&self, p: [f64; 3]) -> [f32; 3] {
        self.bounds.normalise(p).map(|u| (2.0 * u - 1.0) as f32)
    }

    pub fn parameter_bytes(&self) -> usize {
        self.mlp.params.len() * std::mem::size_of::<f32>()
    }
}

impl DistanceField for MlpField {
    fn bounds(&self) -> Bounds {
        self.bounds
    }

    fn eval_inside(&self, p: [f64; 3]) -> (f64, [f64; 3]) {
        let mut dx = [0f32; 3];
        let y = self.mlp.eval_with_input_gradient(&self.input(p), &mut dx);
        let scale = self.config.output_scale_m;
        let extent = self.bounds.extent();
        (y as f64 * scale, [0, 1, 2].map(|a| dx[a] as f64 * 2.0 * scale / extent[a]))
    }
}

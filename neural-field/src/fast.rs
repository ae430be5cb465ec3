//! The fast model, Telefield's default field: the multiresolution feature-grid encoding
//! of the normalised point followed by a small ReLU head (smoothed by default, so the
//! gradient stays continuous where a hidden unit switches). Distance and gradient come
//! from one forward pass and one analytic backward pass through the head and the
//! encoding's Jacobian, all on the stack.

use crate::encoding::PreparedPoint;
use crate::encoding::{Encoding, EncodingConfig, MAX_FEATURES};
use crate::mlp::Mlp;
use crate::residual::SparseResidual;
use crate::{check_batch, conservative, conservative_answer, Bounds, DistanceField, QueryError};
#[cfg(target_arch = "x86_64")]
use crate::{invalid, InvalidSetting};

/// Shape of the fast model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FastConfig {
    pub encoding: EncodingConfig,
    /// Width of each hidden layer of the head (1..=64).
    pub hidden_width: usize,
    /// Hidden layers of the head (0..=3; 0 is a linear read-out of the features).
    pub hidden_layers: usize,
    /// The head's output is distance divided by this, metres.
    pub output_scale_m: f64,
    /// The head's ReLU is smoothed on this much either side of zero, in pre-activation
    /// units (0..=10; 0 is the plain ReLU; see [`Mlp::smoothing`]).
    pub relu_smoothing: f32,
}

impl Default for FastConfig {
    /// Chosen by measurement on CThead (2 cores, 60 s; see the crate's bench): 8 levels
    /// of 4 features from 16 mm to 1 mm cells, a 16-unit head. The 1 mm finest cell is
    /// for the largest errors, at one-voxel air gaps: with 2 mm, 300 s gave band errors
    /// 0.065 / 0.283 / 0.583 voxel (mean / p99 / max) and gradient 0.143, against
    /// 0.071 / 0.273 / 0.450 and 0.158 with 1 mm. Against 16 levels x 2
    /// features it trains 2.7x more steps in the same time (half the random memory
    /// accesses per sample) and ends more accurate. Tables of 2^16 rows stored in half
    /// precision (3.1 MB in all): against 2^15 rows in f32 (3.4 MB) the band's mean error
    /// fell 0.103 -> 0.087 voxel and the gradient error 0.199 -> 0.172 at the same step
    /// rate; half precision costs nothing measurable (features are O(1), its step is 1e-3
    /// of that). At an equal 8000 steps (so whatever the machine's speed) band errors
    /// were 0.107 / 0.412 / 1.005 with 2^15 rows, 0.090 / 0.354 / 0.902 with 2^16 and
    /// 0.081 / 0.325 / 0.841 with 2^17 (5.7 MB, and each step about 1.5x the time); with
    /// the coarsest cell at 5, 8, 24 or 32 mm instead of 16 the max was 22.3, 1.125,
    /// 0.930 and 1.026. Smoothstep weights (C1 across cell faces) left the band gradient
    /// error at 0.164 (60 s): their slope is zero at the vertices, another cell-scale
    /// artefact. Vertices stay on the corner: offset by half a cell (voxel centres inside
    /// the finest cells rather than on their one-sided corners) CThead's band gradient
    /// error fell 0.168 -> 0.155 at the same distance error (60 s, batch 4096), but the
    /// phantom's closed-loop test field (S8) then brought the stick to 0.06 mm of
    /// tissue, below its bound of d_safe - epsilon = 0.31 mm (an earlier default let it
    /// 0.2 mm in), so the offset is an option, not the default.
    ///
    /// Quadratic B-spline levels ([`EncodingConfig::bspline_levels`] 8) and a smoothed
    /// ReLU head ([`FastConfig::relu_smoothing`] 0.2), so the field is C1: the guidance
    /// QP constrains each cycle's motion by the gradient at its start, and a gradient
    /// that jumps on the sub-millimetre scale of one cycle's move lets the tool drift
    /// in while every cycle's first-order prediction says it moves away. CI's CThead
    /// demo (d_safe 5 mm), replayed with `follower-site`'s `field_along_session`
    /// example over the half second before its least clearance: with trilinear levels
    /// and a plain head the field's distance at the tip fell 0.45 mm where its gradient
    /// predicted +3.35 mm (least clearance 3.29 mm; 2.73 and 3.21 mm in other runs),
    /// smoothed-head trilinear fields fell 1.41 and 1.78 mm against +1.22 and +5.23 mm
    /// (3.24 and 1.85 mm; 1.84 and 1.86 mm in CI), while the scan's own distance along
    /// the same paths changed as its gradient said (-2.12 against -2.08 mm). With this
    /// default the field and the scan agree along the path (-0.47 / +0.79 against
    /// -0.48 / +0.77 mm) and the least clearance was 4.25, 4.25 and 4.23 mm in three
    /// runs, the field 0.07 mm off there; CI's run came to 3.25 mm, where the scan's own
    /// gradient mispredicted as much as the field's (-0.17 / +3.75 against -0.13 /
    /// +4.16 mm): what is left is the guidance's, at a ridge of the wall's distance, not
    /// the field's. In the closed-loop phantom test (S8, d_safe 3 mm) this default kept
    /// the stick 2.68 mm from tissue, against 1.89 mm trilinear with a plain head, 1.95
    /// mm trilinear smoothed and 2.50 mm B-spline plain.
    /// The query reads 27 vertices a level instead of 8; through the portable code that
    /// took the 32-point query from 9.1 to 11.6 us median to 16 to 20 us (p99 31 to 42
    /// us). Its AVX2 kernels (`encoding::bspline_avx2`, the head's `eval_32_16_avx2`)
    /// bring it to 9.2 to 9.6 us (p99 18 to 23 us), the trilinear shape's 9.3 us in the
    /// same bench run (CThead; a 500 Hz cycle has 2000 us).
    /// `--bspline-levels 0 --relu-smoothing 0` is the rougher shape.
    /// CThead, 60 s, alternated: band gradient error 0.099 against 0.167 for that shape
    /// (0.117 with B-splines and a plain head, 0.154 trilinear and smoothed), distance
    /// mean 0.057 against 0.069 voxel, band max within 0.36 in all four; smoothing by
    /// 0.05, 0.2 and 0.5 gave 0.113, 0.107 and 0.110 at 4000 steps (plain: 0.125). Only
    /// the 4 finest, or the 4 coarsest, levels as B-splines gave 0.155 and 0.144 (8000
    /// steps), 0.137 and 0.139 smoothed (4000 steps; all 8: 0.107): every level's kinks
    /// count.
    ///
    /// The training target's band gradient error (0.05 mean) is not met within 4 MB, and more
    /// steps do not reach it: CThead, 200 s in one window, the default came to 0.083
    /// (13958 steps; 0.080 after 20078 steps in another run), 2 features on 2^17 rows
    /// (3.46 MB) to 0.082, and 2^18 rows (10.8 MB, 9777 steps) to 0.068, off the grid
    /// 0.065, 0.065 and 0.054: what is left is the tables' capacity. Its components are
    /// 0.045 / 0.048 / 0.029 (x / y / z): the 2 mm slices' wider stencil is not where it
    /// comes from. Gradient samples put on the voxel centres, where it is measured (a
    /// bench experiment, not kept), left it at 0.080 and raised the off-grid error from
    /// 0.064 to 0.080.
    fn default() -> Self {
        Self {
            encoding: EncodingConfig {
                levels: 8,
                features_per_level: 4,
                log2_table_size: 16,
                coarsest_cell_m: 0.016,
                finest_cell_m: 0.001,
                vertex_offset_cells: 0.0,
                table_bits: 16,
                bspline_levels: 8,
            },
            hidden_width: 16,
            hidden_layers: 1,
            output_scale_m: 0.02,
            relu_smoothing: 0.2,
        }
    }
}

impl FastConfig {
    /// The default shape, with no level finer than the data: the finest cell is at
    /// least one voxel (`voxel_m`, metres) and the coarsest at least four.
    pub fn for_voxel_size(voxel_m: f64) -> Self {
        let mut c = Self::default();
        c.encoding.finest_cell_m = c.encoding.finest_cell_m.max(voxel_m);
        c.encoding.coarsest_cell_m = c.encoding.coarsest_cell_m.max(4.0 * c.encoding.finest_cell_m);
        c
    }

    pub fn validate(&self) -> Result<(), InvalidSetting> {
        self.encoding.validate()?;
        if !(1..=64).contains(&self.hidden_width) || self.hidden_layers > 3 {
            return Err(invalid(
                "hidden_width",
                format!(
                    "the head takes 0..=3 hidden layers of 1..=64 units, got {} x {}",
                    self.hidden_layers, self.hidden_width
                ),
            ));
        }
        if !(self.output_scale_m.is_finite() && self.output_scale_m > 0.0) {
            return Err(invalid(
                "output_scale_m",
                format!("output scale must be positive, got {} m", self.output_scale_m),
            ));
        }
        if !(0.0..=10.0).contains(&self.relu_smoothing) {
            return Err(invalid(
                "relu_smoothing",
                format!("the head's ReLU smoothing must be 0..=10, got {}", self.relu_smoothing),
            ));
        }
        Ok(())
    }
}

/// A trained (or loaded) fast model.
#[derive(Debug, Clone, PartialEq)]
pub struct FastField {
    pub config: FastConfig,
    pub bounds: Bounds,
    pub encoding: Encoding,
    pub head: Mlp,
    /// Corrections where the network is furthest off, added to its answer; `None` for a
    /// network alone (and for models saved before residuals existed).
    pub residual: Option<Box<SparseResidual>>,
}

impl FastField {
    /// Untrained model over `bounds` (features and weights zero).
    pub fn new(config: FastConfig, bounds: Bounds) -> Self {
        let encoding = Encoding::new(config.encoding, bounds.extent());
        let head = Mlp::new(config.encoding.features(), config.hidden_width, config.hidden_layers)
            .with_smoothing(config.relu_smoothing);
        Self { config, bounds, encoding, head, residual: None }
    }

    /// Bytes of model parameters as stored: feature tables, head and residual.
    pub fn parameter_bytes(&self) -> usize {
        self.encoding.params.len() * self.config.encoding.table_bits as usize / 8
            + self.head.params.len() * std::mem::size_of::<f32>()
            + self.residual.as_ref().map_or(0, |r| r.stored_bytes())
    }
}

impl DistanceField for FastField {
    fn bounds(&self) -> Bounds {
        self.bounds
    }

    #[inline]
    fn eval_inside(&self, p: [f64; 3]) -> (f64, [f64; 3]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has just been seen to support AVX2 and FMA.
            return unsafe { self.eval_avx2(p) };
        }
        self.eval_portable(p)
    }

    /// The trait's batch query, with the default head's first layer transposed once per
    /// batch (see [`Mlp::eval_one_hidden_by_input`]).
    fn query(&self, points: &[[f64; 3]], distances: &mut [f64], gradients: &mut [[f64; 3]]) -> Result<(), QueryError> {
        check_batch(points, distances, gradients)?;
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has just been seen to support AVX2 and FMA.
            unsafe { self.query_avx2(points, distances, gradients) };
            return Ok(());
        }
        self.query_portable(points, distances, gradients);
        Ok(())
    }
}

impl FastField {
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn query_avx2(&self, points: &[[f64; 3]], distances: &mut [f64], gradients: &mut [[f64; 3]]) {
        if self.encoding.all_bspline4() && self.config.encoding.features() == 32 && self.head.sizes == [32, 16, 1] {
            return self.query_bspline4_avx2(points, distances, gradients);
        }
        self.query_portable(points, distances, gradients)
    }

    /// The default shape's batch query (8 B-spline levels of 4 features, a 32 -> 16 -> 1
    /// head), four points at a time in three steps: every stencil of the four, then
    /// their gathers, then their heads. Each step's chains of dependent operations (the
    /// stencil's conversions, the gather's sums, the head's layers) are independent
    /// across points, so the CPU overlaps four instead of waiting on one point's chain
    /// after another.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn query_bspline4_avx2(&self, points: &[[f64; 3]], distances: &mut [f64], gradients: &mut [[f64; 3]]) {
        const GROUP: usize = 4;
        let bounds = self.bounds;
        let by_input = self.head.first_layer_by_input::<32, 16>();
        let mut scratch = [Scratch::new(), Scratch::new(), Scratch::new(), Scratch::new()];
        let mut prepared = [PreparedPoint::new(), PreparedPoint::new(), PreparedPoint::new(), PreparedPoint::new()];
        let groups = points.chunks(GROUP).zip(distances.chunks_mut(GROUP)).zip(gradients.chunks_mut(GROUP));
        for ((points, distances), gradients) in groups {
            let mut at = [[0f64; 3]; GROUP];
            let mut outside = [0f64; GROUP];
            for (i, p) in points.iter().enumerate() {
                // The point itself inside (`q` is `p` there), the nearest point of the box outside.
                (at[i], outside[i]) = bounds.clamp(*p);
                self.encoding.prepare_bspline4_avx2(bounds.normalise(at[i]), &mut prepared[i]);
            }
            for (prepared, scratch) in prepared.iter().zip(scratch.iter_mut()).take(points.len()) {
                self.encoding.gather_bspline4_avx2(prepared, &mut scratch.features[..32], &mut scratch.jacobian);
            }
            for (i, p) in points.iter().enumerate() {
                let Scratch { features, d_features, .. } = &mut scratch[i];
                let y = self.head.eval_32_16_avx2(
                    &by_input,
                    features[..32].try_into().expect("32 features"),
                    (&mut d_features[..32]).try_into().expect("32 features"),
                );
                let answer = self.finish_32_avx2(at[i], y, &scratch[i]);
                (distances[i], gradients[i]) = conservative_answer(*p, at[i], outside[i], answer);
            }
        }
    }

    #[inline(always)]
    fn query_portable(&self, points: &[[f64; 3]], distances: &mut [f64], gradients: &mut [[f64; 3]]) {
        let bounds = self.bounds;
        let answers = distances.iter_mut().zip(gradients.iter_mut());
        // The closures are inlined by force: one left out of line (as they were) is
        // compiled for baseline x86-64, without this function's AVX2 and FMA, and the
        // 32-point query took 10.4 us instead of 9.1 (CThead, the default shape).
        if self.config.encoding.features() == 32 && self.head.sizes == [32, 16, 1] {
            let by_input = self.head.first_layer_by_input::<32, 16>();
            let mut scratch = Scratch::new();
            for (p, (d, g)) in points.iter().zip(answers) {
                (*d, *g) = conservative(
                    &bounds,
                    *p,
                    #[inline(always)]
                    |q| {
                        self.eval_with_head(
                            q,
                            &mut scratch,
                            #[inline(always)]
                            |features, d_features| {
                                self.head.eval_one_hidden_by_input::<32, 16>(
                                    &by_input,
                                    features[..32].try_into().expect("32 features"),
                                    (&mut d_features[..32]).try_into().expect("32 features"),
                                )
                            },
                        )
                    },
                );
            }
        } else {
            for (p, (d, g)) in points.iter().zip(answers) {
                (*d, *g) = conservative(
                    &bounds,
                    *p,
                    #[inline(always)]
                    |q| self.eval_portable(q),
                );
            }
        }
    }

    /// The same code compiled for AVX2 + FMA: the builds target baseline x86-64, and
    /// the head's dot products and the encoding's lerps run about twice as fast with
    /// 8-wide fused multiply-adds.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn eval_avx2(&self, p: [f64; 3]) -> (f64, [f64; 3]) {
        self.eval_portable(p)
    }

    #[inline(always)]
    fn eval_portable(&self, p: [f64; 3]) -> (f64, [f64; 3]) {
        let n = self.config.encoding.features();
        self.eval_with_head(
            p,
            &mut Scratch::new(),
            #[inline(always)]
            |features, d_features| match (n, self.head.sizes.as_slice()) {
                // The default shape, and the narrower one of `for_voxel_size` scans, on the
                // head's constant-size path.
                (32, [32, 16, 1]) => self.head.eval_one_hidden::<32, 16>(
                    features[..32].try_into().expect("32 features"),
                    (&mut d_features[..32]).try_into().expect("32 features"),
                ),
                (16, [16, 16, 1]) => self.head.eval_one_hidden::<16, 16>(
                    features[..16].try_into().expect("16 features"),
                    (&mut d_features[..16]).try_into().expect("16 features"),
                ),
                _ => self.head.eval_with_input_gradient(&features[..n], &mut d_features[..n]),
            },
        )
    }

    /// Distance and gradient at `p` with `head` (features -> output and d output / d
    /// features) evaluating the head, in `scratch` (a batch's points share one, so its
    /// 1.3 kB are zeroed once, not once a point).
    #[inline(always)]
    fn eval_with_head(
        &self,
        p: [f64; 3],
        scratch: &mut Scratch,
        head: impl FnOnce(&[f32; MAX_FEATURES], &mut [f32; MAX_FEATURES]) -> f32,
    ) -> (f64, [f64; 3]) {
        let n = self.config.encoding.features();
        let u = self.bounds.normalise(p);
        let Scratch { features, jacobian, d_features } = scratch;
        self.encoding.encode_with_jacobian_by_axis(u, &mut features[..n], jacobian);
        let y = head(features, d_features);
        self.finish(p, y, scratch)
    }

    /// [`FastField::finish`] for 32 features: the contraction in three pairs of 8-lane
    /// multiply-adds (the portable loop's length is only known at run time, and it
    /// compiled to scalar code).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    fn finish_32_avx2(&self, p: [f64; 3], y: f32, scratch: &Scratch) -> (f64, [f64; 3]) {
        use std::arch::x86_64::*;
        let Scratch { jacobian, d_features, .. } = scratch;
        // SAFETY: each load reads 8 floats at an offset below 32 of a 64-float array.
        let load = |v: &[f32; MAX_FEATURES], at: usize| unsafe { _mm256_loadu_ps(v.as_ptr().add(at)) };
        let mut dy_du = [0f32; 3];
        for (a, sum) in dy_du.iter_mut().enumerate() {
            let near = _mm256_fmadd_ps(
                load(d_features, 8),
                load(&jacobian[a], 8),
                _mm256_mul_ps(load(d_features, 0), load(&jacobian[a], 0)),
            );
            let far = _mm256_fmadd_ps(
                load(d_features, 24),
                load(&jacobian[a], 24),
                _mm256_mul_ps(load(d_features, 16), load(&jacobian[a], 16)),
            );
            *sum = crate::mlp::horizontal_sum(_mm256_add_ps(near, far));
        }
        self.answer(p, y, dy_du)
    }

    /// Distance and gradient at `p` from the head's output `y` and, in `scratch`, the
    /// encoding's Jacobian and the head's d y / d features: the chain rule's contraction,
    /// then [`FastField::answer`].
    #[inline(always)]
    fn finish(&self, p: [f64; 3], y: f32, scratch: &Scratch) -> (f64, [f64; 3]) {
        let Scratch { jacobian, d_features, .. } = scratch;
        // Features past `n` are zero in both (nothing writes there), so the contraction
        // runs in whole octets.
        let octets = self.config.encoding.features().div_ceil(8) * 8;
        // Loops, not `[0, 1, 2].map`: a closure would be compiled out of line, without AVX2.
        let mut dy_du = [0f32; 3];
        for (a, sum) in dy_du.iter_mut().enumerate() {
            let mut acc = [0f32; 8];
            for (d, j) in d_features[..octets].chunks_exact(8).zip(jacobian[a][..octets].chunks_exact(8)) {
                for lane in 0..8 {
                    acc[lane] += d[lane] * j[lane];
                }
            }
            *sum = acc.iter().sum::<f32>();
        }
        self.answer(p, y, dy_du)
    }

    /// Distance and gradient at `p` from the head's output `y` and its derivatives by
    /// the normalised coordinates `dy_du`: the output scale, the box's extent, and the
    /// residual.
    #[inline(always)]
    fn answer(&self, p: [f64; 3], y: f32, dy_du: [f32; 3]) -> (f64, [f64; 3]) {
        let scale = self.config.output_scale_m;
        let extent = self.bounds.extent();
        let mut d = y as f64 * scale;
        let mut g = [0f64; 3];
        for ((g, dy), e) in g.iter_mut().zip(dy_du).zip(extent) {
            *g = f64::from(dy) * scale / e;
        }
        if let Some(residual) = &self.residual {
            residual.add_to(p, &mut d, &mut g);
        }
        (d, g)
    }
}

/// One point's features, their Jacobian by axis and d output / d features: written
/// up to the model's feature count by every point, zero past it.
struct Scratch {
    features: [f32; MAX_FEATURES],
    jacobian: [[f32; MAX_FEATURES]; 3],
    d_features: [f32; MAX_FEATURES],
}

impl Scratch {
    #[inline(always)]
    fn new() -> Self {
        Self { features: [0.0; MAX_FEATURES], jacobian: [[0.0; MAX_FEATURES]; 3], d_features: [0.0; MAX_FEATURES] }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    pub(crate) fn small_config() -> FastConfig {
        FastConfig {
            encoding: EncodingConfig {
                levels: 6,
                features_per_level: 2,
                log2_table_size: 12,
                coarsest_cell_m: 0.02,
                finest_cell_m: 0.002,
                vertex_offset_cells: 0.5,
                table_bits: 32,
                bspline_levels: 0,
            },
            hidden_width: 16,
            hidden_layers: 1,
            output_scale_m: 0.02,
            relu_smoothing: 0.0,
        }
    }

    #[test]
    fn no_level_is_finer_than_the_data() {
        let c = FastConfig::for_voxel_size(0.005);
        assert_eq!(c.encoding.finest_cell_m, 0.005);
        assert_eq!(c.encoding.coarsest_cell_m, 0.02);
        assert_eq!(FastConfig::for_voxel_size(0.0005), FastConfig::default());
        assert!(c.validate().is_ok());
    }

    #[test]
    fn the_analytic_gradient_matches_finite_differences() {
        // The general shape, the default (every level a B-spline, smoothed head) and the
        // trilinear, plain-head shape: the query's AVX2 pass at 4 features both ways.
        let mut trilinear = FastConfig::default();
        trilinear.encoding.bspline_levels = 0;
        trilinear.relu_smoothing = 0.0;
        for config in [small_config(), FastConfig::default(), trilinear] {
            the_analytic_gradient_matches_finite_differences_with(config);
        }
    }

    fn the_analytic_gradient_matches_finite_differences_with(config: FastConfig) {
        let bounds = Bounds { min: [-0.05, -0.04, -0.03], max: [0.05, 0.06, 0.04] };
        let mut field = FastField::new(config, bounds);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        field.encoding.initialise(&mut rng);
        for p in &mut field.encoding.params {
            *p *= 3e3;
        }
        field.head.initialise(&mut rng);
        let p = [0.0123, 0.0211, -0.0047];
        let (_, g) = field.eval_inside(p);
        let h = 1e-7;
        for a in 0..3 {
            let (mut hi, mut lo) = (p, p);
            hi[a] += h;
            lo[a] -= h;
            let fd = (field.eval_inside(hi).0 - field.eval_inside(lo).0) / (2.0 * h);
            assert!((fd - g[a]).abs() < 2e-2 * (1.0 + fd.abs()), "axis {a}: {fd} vs {}", g[a]);
        }
    }

    #[test]
    fn the_default_shapes_batch_query_answers_what_each_point_does_and_tissue_outside() {
        let bounds = Bounds { min: [-0.05, -0.04, -0.03], max: [0.05, 0.06, 0.04] };
        let mut field = FastField::new(FastConfig::default(), bounds);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(6);
        field.encoding.initialise(&mut rng);
        for p in &mut field.encoding.params {
            *p *= 3e3;
        }
        field.head.initialise(&mut rng);
        // A residual on a 5 mm grid, in every other block (the rest answer the network alone).
        let dims = [21, 21, 15];
        let blocks: Vec<u32> = (0..6 * 6 * 4).step_by(2).collect();
        let values = (0..blocks.len() * crate::residual::BLOCK_VOXELS).map(|i| ((i % 7) as f32 - 3.0) * 1e-4).collect();
        field.residual = Some(Box::new(SparseResidual::new(dims, bounds, blocks, values).unwrap()));
        // 31 points: the AVX2 query's last group of four is short.
        let mut points: Vec<[f64; 3]> =
            (0..29).map(|i| [0.003 * i as f64 - 0.04, 0.011 - 0.002 * i as f64, 0.0017 * i as f64 - 0.02]).collect();
        points.push([0.0, 0.0, bounds.min[2] - 0.01]);
        points.push([bounds.max[0] + 0.05, 0.0, 0.0]);
        let (mut d, mut g) = (vec![0.0; points.len()], vec![[0.0; 3]; points.len()]);
        field.query(&points, &mut d, &mut g).unwrap();
        let mut varied = 0;
        for (i, p) in points.iter().enumerate() {
            let (d_one, g_one) = conservative(&bounds, *p, |q| field.eval_inside(q));
            assert!((d[i] - d_one).abs() <= 1e-6 * (1.0 + d_one.abs()), "point {i}: {} vs {d_one}", d[i]);
            for a in 0..3 {
                assert!(
                    (g[i][a] - g_one[a]).abs() <= 1e-4 * (1.0 + g_one[a].abs()),
                    "point {i}: {:?} vs {g_one:?}",
                    g[i]
                );
            }
            varied += usize::from((d[i] - d[0]).abs() > 1e-4);
        }
        assert!(varied > 20, "the test field must vary: {d:?}");
        assert!(d[29] <= -0.01 + 1e-12 && d[30] <= -0.05 + 1e-12, "{} {}", d[29], d[30]);
        assert!(g[29][2] > 0.99 && g[30][0] < -0.99);
    }
}

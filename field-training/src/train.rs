//! Training a field on a distance volume: band-weighted, jittered samples with
//! interpolated targets, mini-batch Adam on every core, a time budget and an accuracy
//! target to stop at, and progress reports for a progress bar.
//!
//! Deterministic: the samples of step `s` on worker `w` come from a ChaCha8 stream
//! seeded by `(seed, s, w)`, so a run is repeated exactly for the same seed and thread
//! count (the sum of the workers' gradients is taken in a fixed order).

use neural_field::{invalid, InvalidSetting};
use std::ops::Range;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::residual_fit::{ResidualFit, ResidualSettings, DEFAULT_RESIDUAL};
use neural_field::encoding::MAX_FEATURES;
use neural_field::fast::{FastConfig, FastField};
use neural_field::mlp::BatchScratch;
use neural_field::reference::{MlpConfig, MlpField};
use neural_field::{AnyField, DistanceField, GridField, GridInterpolation, SdfVolume};

/// Which model to fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ModelChoice {
    Fast(FastConfig),
    Mlp(MlpConfig),
    Grid(GridInterpolation),
}

/// Accuracy to stop at, measured on the validation voxels of the band.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AccuracyTarget {
    pub distance_mean_voxels: f64,
    pub distance_max_voxels: f64,
    pub gradient_mean: f64,
}

impl Default for AccuracyTarget {
    /// The targets: 0.1 voxel mean, 0.5 voxel max, gradient 0.05 mean.
    fn default() -> Self {
        Self { distance_mean_voxels: 0.1, distance_max_voxels: 0.5, gradient_mean: 0.05 }
    }
}

/// How to train.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainSettings {
    /// Air within this distance of the wall is the band, metres: where guidance acts,
    /// where most samples go and where accuracy is measured.
    pub band_m: f64,
    /// Tissue within this depth of the wall is sampled like the band, metres.
    pub tissue_band_m: f64,
    /// Fraction of samples drawn near the wall; the rest are uniform in the bounds.
    pub band_fraction: f64,
    /// Fraction of samples drawn around the band voxels the model currently gets most
    /// wrong (in proportion to their squared error, re-measured as training goes), taken
    /// out of the others. 0 turns error-driven sampling off. Fast model only.
    pub hard_fraction: f64,
    /// Weight of the fast model's gradient term: each sample's loss is its squared
    /// distance error plus this times the squared norm of its gradient error (against
    /// the volume's interpolated central differences) times the voxel size squared, so
    /// 1 weighs a gradient error of 1 like a distance error of one voxel. 0 is plain
    /// MSE. The reference MLP always trains on plain MSE, as the source method does.
    /// It trades the distance max for the gradient. With the default (C1) shape on
    /// CThead in 60 s, weight 1 (the default) gave band gradient error 0.085, off-grid
    /// 0.094 -> 0.069 in the demo's field, at distance mean / p99 / max 0.059 / 0.311 /
    /// 0.401 voxel, against 0.101 at 0.058 / 0.273 / 0.356 without the term; weights 0.3,
    /// 3 and 10 gave 0.091, 0.085 and 0.086 (max 0.388, 0.436, 0.459), so 1 is where
    /// the gradient stops improving. In the closed loop CI's CThead demo came to 4.37 and
    /// 4.47 mm least clearance (d_safe 5 mm; 3.24 mm without the term just before, 3.25
    /// to 4.25 mm in earlier runs), though replayed the 3.24 mm run's shortfall was at a
    /// ridge of the wall's distance where the scan's own gradient mispredicts as much, so
    /// the rise is not clearly the term's; S8 (d_safe 3 mm) came to 2.61 against 2.68 mm.
    /// The term costs steps: its samples run a second-order pass (see
    /// `gradient_fraction`).
    pub gradient_weight: f64,
    /// Share of the samples that carry the gradient term, its weight divided by this so
    /// the expected loss is the same. A sample with the term costs several without (its
    /// reference gradient reads 48 voxels, and the head and encoding run a second-order
    /// pass). CThead, 60 s, weight 1, an older trilinear shape: a quarter of the samples
    /// gave 8130 steps and band errors 0.094 / 0.420 / 1.035 voxel, gradient 0.135; all
    /// of them 5050 steps and 0.098 / 0.441 / 1.245, gradient 0.141; a tenth 8072 steps,
    /// 0.096 / 0.422 / 1.125, gradient 0.137. With the default shape a half and a tenth
    /// gave band gradient errors 0.086 and 0.088 against a quarter's 0.085.
    pub gradient_fraction: f64,
    /// Samples per optimiser step. The fast model's default, 4096, was measured on
    /// CThead in 60 s (2 cores): against 8192 it takes 1.8x the steps (Adam's pass over
    /// the tables costs the same whatever the batch), which lowers the band's p99
    /// error 0.355 -> 0.337 voxel and its gradient error 0.180 -> 0.168; 16384 was
    /// worse. Against 2048, measured again once the tables' gradient was shared and
    /// Adam cheaper: 2048 took 26361 and 30867 steps to 4096's 20764 and ended at band
    /// errors 0.082 / 0.317 / 0.696 and 0.080 / 0.306 / 0.745 voxel (mean / p99 / max)
    /// against 0.078 / 0.298 / 0.612.
    pub batch: usize,
    /// Adam step size; `None` takes the model's default (1e-2 fast, 1e-3 MLP).
    pub learning_rate: Option<f64>,
    /// The fast model's step size (the reference MLP keeps the source method's constant
    /// one) decays exponentially from 30 % of the budget (or of
    /// [`TrainSettings::max_steps`]) to this fraction of it at the end. CThead, 16000
    /// steps of the fast model: 0.1 ends with band errors 0.080 / 0.304 / 0.737 voxel
    /// (mean / p99 / max), 0.03 with 0.079 / 0.300 / 0.629, 0.01 with 0.080 / 0.306 /
    /// 0.638; the max, set by the last steps' noise at a few voxels, is what moves.
    /// Very short runs lose by it, as they are still far from converged when the step
    /// shrinks: the demo's 300 steps on the small head phantom end at 0.135 / 0.523 /
    /// 1.553 voxel (gradient 0.283) against 0.124 / 0.481 / 1.362 (0.257) with 0.1.
    pub final_learning_rate_fraction: f64,
    /// The fast model's sparse residual ([`neural_field::residual`], fitted by [`crate::residual_fit`]), fitted when the network's
    /// training ends and within the same budget (the network stops early by the fit's
    /// estimated time); `None` stores the network alone.
    pub residual: Option<ResidualSettings>,
    /// Wall-clock training time at most.
    pub budget: Duration,
    /// Optimiser steps at most (tests use this to be independent of machine speed).
    pub max_steps: Option<u64>,
    /// Stop early once the validation voxels meet this.
    pub target: Option<AccuracyTarget>,
    pub seed: u64,
    /// Worker threads (0: one per core).
    pub threads: usize,
    /// Band voxels in the validation set the progress reports use.
    pub validation_voxels: usize,
    /// Validate (and report progress) this often, or less often where validation
    /// would take more than a tenth of the time.
    pub report_every: Duration,
}

impl Default for TrainSettings {
    fn default() -> Self {
        Self {
            band_m: 0.02,
            tissue_band_m: 0.005,
            band_fraction: 0.9,
            // CThead, 60 s at batch 8192: band p99 0.397 -> 0.355 voxel and max 1.138 ->
            // 0.921 at the same mean (0.088); the gradient error rose 0.176 -> 0.180.
            hard_fraction: 0.1,
            // CThead, 60 s, the default shape: band gradient error 0.101 -> 0.085.
            gradient_weight: 1.0,
            gradient_fraction: 0.25,
            batch: 1 << 12,
            learning_rate: None,
            final_learning_rate_fraction: 0.03,
            residual: Some(DEFAULT_RESIDUAL),
            budget: Duration::from_secs(60),
            max_steps: None,
            target: Some(AccuracyTarget::default()),
            seed: 1,
            threads: 0,
            validation_voxels: 1 << 16,
            report_every: Duration::from_secs(1),
        }
    }
}

impl TrainSettings {
    pub fn validate(&self) -> Result<(), InvalidSetting> {
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !(positive(self.band_m) && self.tissue_band_m.is_finite() && self.tissue_band_m >= 0.0) {
            return Err(invalid(
                "band_m",
                format!("band widths must be positive, got {} m and {} m", self.band_m, self.tissue_band_m),
            ));
        }
        if !(self.gradient_weight.is_finite() && self.gradient_weight >= 0.0) {
            return Err(invalid(
                "gradient_weight",
                format!("gradient weight must be zero or more, got {}", self.gradient_weight),
            ));
        }
        if !(self.gradient_fraction > 0.0 && self.gradient_fraction <= 1.0) {
            return Err(invalid(
                "gradient_fraction",
                format!("gradient fraction must be above 0 and at most 1, got {}", self.gradient_fraction),
            ));
        }
        if !(0.0..=1.0).contains(&self.band_fraction) {
            return Err(invalid("band_fraction", format!("band fraction must be 0..=1, got {}", self.band_fraction)));
        }
        if !(0.0..=1.0).contains(&self.hard_fraction) {
            return Err(invalid(
                "hard_fraction",
                format!("hard-voxel fraction must be 0..=1, got {}", self.hard_fraction),
            ));
        }
        if !(64..=1 << 20).contains(&self.batch) {
            return Err(invalid("batch", format!("batch must be 64..=1048576 samples, got {}", self.batch)));
        }
        if !(self.final_learning_rate_fraction > 0.0 && self.final_learning_rate_fraction <= 1.0) {
            return Err(invalid(
                "final_learning_rate_fraction",
                format!(
                    "the final learning-rate fraction must be above 0 and at most 1, got {}",
                    self.final_learning_rate_fraction
                ),
            ));
        }
        if let Some(lr) = self.learning_rate {
            if !positive(lr) || lr > 1.0 {
                return Err(invalid("learning_rate", format!("learning rate must be in (0, 1], got {lr}")));
            }
        }
        if let Some(r) = self.residual {
            if !positive(r.threshold_voxels) || r.max_blocks > 1 << 24 {
                return Err(invalid(
                    "residual",
                    format!(
                        "the residual needs a positive threshold and at most 2^24 blocks, got {} voxel and {}",
                        r.threshold_voxels, r.max_blocks
                    ),
                ));
            }
            if r.band_voxels_per_block != 0 && r.band_voxels_per_block < crate::residual_fit::MIN_BAND_VOXELS_PER_BLOCK
            {
                return Err(invalid(
                    "residual",
                    format!(
                        "the residual may follow the band at one block per {} band voxels at most (0: not at all), \
                         got one per {}",
                        crate::residual_fit::MIN_BAND_VOXELS_PER_BLOCK,
                        r.band_voxels_per_block
                    ),
                ));
            }
        }
        if self.budget.is_zero() {
            return Err(invalid("budget", "the training budget must be more than zero".into()));
        }
        if self.validation_voxels == 0 {
            return Err(invalid("validation_voxels", "at least one validation voxel is needed".into()));
        }
        Ok(())
    }
}

/// Accuracy on the validation voxels (a subset of the band; the full table is
/// [`crate::eval::evaluate`]).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct QuickAccuracy {
    pub distance_mean_voxels: f64,
    pub distance_max_voxels: f64,
    pub gradient_mean: f64,
}

impl QuickAccuracy {
    pub fn meets(&self, t: &AccuracyTarget) -> bool {
        self.distance_mean_voxels <= t.distance_mean_voxels
            && self.distance_max_voxels <= t.distance_max_voxels
            && self.gradient_mean <= t.gradient_mean
    }
}

/// A progress report.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Progress {
    pub step: u64,
    pub samples: u64,
    pub elapsed: Duration,
    pub budget: Duration,
    /// Mean squared error of the last step, in mm^2.
    pub loss_mm2: f64,
    pub validation: QuickAccuracy,
}

/// Why training stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    TargetReached,
    Budget,
    /// [`TrainSettings::max_steps`] was reached within the budget.
    StepLimit,
    /// The grid field needs no training.
    NothingToTrain,
}

/// What a training run did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrainSummary {
    pub steps: u64,
    pub samples: u64,
    pub seconds: f64,
    pub stop: StopReason,
    /// On the validation voxels, at the end (with the residual, where one was fitted).
    pub validation: QuickAccuracy,
    pub threads: usize,
    /// The fast model's residual, where one was fitted.
    pub residual: Option<ResidualFit>,
}

/// Errors before training starts.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("invalid training settings: {0}")]
    Settings(InvalidSetting),
    #[error("invalid model: {0}")]
    Model(InvalidSetting),
    #[error("the band (air within {band_m} m of the wall) holds no voxel")]
    EmptyBand { band_m: f64 },
}

/// One training sample: normalised position in the bounds, distance / output scale and
/// (where it carries the gradient term) the reference gradient times voxel / output
/// scale.
#[derive(Debug, Clone, Copy)]
struct Sample {
    u: [f64; 3],
    target: f32,
    gradient: Option<[f32; 3]>,
}

/// The gradient term of the fast model's loss, in the units the learner works in.
#[derive(Debug, Clone, Copy)]
struct GradientTerm {
    /// [`TrainSettings::gradient_weight`] over [`TrainSettings::gradient_fraction`]: the
    /// samples that carry the term stand for all of them.
    weight: f32,
    /// d distance / d x_a times voxel / output scale, per unit of d y / d u_a: voxel /
    /// extent_a.
    axis_scale: [f32; 3],
}

struct Sampler<'a> {
    volume: &'a SdfVolume,
    near_wall: Vec<u32>,
    band_fraction: f64,
    inverse_scale: f64,
    /// Voxel size / output scale where samples carry their reference gradient.
    gradient_scale: Option<f64>,
    /// Share of the samples that carry it.
    gradient_fraction: f64,
}

impl Sampler<'_> {
    /// Draws `out.len()` samples; `picks` (as long) is scratch.
    fn draw(&self, rng: &mut ChaCha8Rng, hard: Option<(&HardVoxels, f64)>, picks: &mut [Pick], out: &mut [Sample]) {
        let max = self.volume.dims.map(|n| (n - 1) as f64);
        // Three passes, each asking for the next one's memory a few samples ahead (the
        // band's voxel list and the volume are tens of megabytes, read at random):
        // which voxel or uniform position each sample takes, with its jitter (in `u`
        // for now) and whether it carries the gradient term; then the voxels' positions;
        // then the targets. The random numbers are drawn in the same order as one pass
        // would.
        for (s, pick) in out.iter_mut().zip(picks.iter_mut()) {
            let hard_voxel = match hard {
                Some((voxels, fraction)) if rng.random_bool(fraction) => voxels.draw(rng),
                _ => None,
            };
            *pick = if let Some(index) = hard_voxel {
                Pick::Voxel(index)
            } else if rng.random_bool(self.band_fraction) {
                Pick::NearWall(rng.random_range(0..self.near_wall.len()) as u32)
            } else {
                Pick::Uniform
            };
            let offset = match pick {
                Pick::Uniform => [0, 1, 2].map(|a| rng.random_range(0.0..=max[a])),
                _ => [0, 1, 2].map(|_| rng.random_range(-0.5..0.5)),
            };
            let gradient = self.gradient_scale.is_some() && rng.random_bool(self.gradient_fraction);
            *s = Sample { u: offset, target: 0.0, gradient: gradient.then_some([0.0; 3]) };
        }
        for r in 0..out.len() {
            if let Some(Pick::NearWall(at)) = picks.get(r + PREFETCH_AHEAD) {
                prefetch(&self.near_wall[*at as usize]);
            }
            let voxel = match picks[r] {
                Pick::Uniform => continue,
                Pick::Voxel(index) => index,
                Pick::NearWall(at) => self.near_wall[at as usize],
            };
            let v = self.volume.voxel_of(voxel as usize);
            let u = &mut out[r].u;
            *u = [0, 1, 2].map(|a| (v[a] as f64 + u[a]).clamp(0.0, max[a]));
        }
        for r in 0..out.len() {
            if let Some(ahead) = out.get(r + PREFETCH_AHEAD) {
                self.volume.prefetch_cell(ahead.u);
            }
            let s = &mut out[r];
            let ijk = s.u;
            let (d, _) = self.volume.trilinear(ijk);
            if let (Some(k), Some(g)) = (self.gradient_scale, &mut s.gradient) {
                *g = self.volume.interpolated_gradient(ijk).map(|g| (g * k) as f32);
            }
            s.u = [0, 1, 2].map(|a| ijk[a] / max[a]);
            s.target = (d * self.inverse_scale) as f32;
        }
    }
}

/// Where a sample is drawn.
#[derive(Debug, Clone, Copy)]
enum Pick {
    /// Anywhere in the bounds.
    Uniform,
    /// Around the band voxel at this position of [`Sampler::near_wall`].
    NearWall(u32),
    /// Around this voxel (one the model gets wrong).
    Voxel(u32),
}

/// Asks the cache for `value` without waiting for it.
#[inline(always)]
fn prefetch<T>(value: &T) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: a prefetch is only a hint; the pointer is to a live value anyway.
    unsafe {
        std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>((value as *const T).cast())
    };
    #[cfg(not(target_arch = "x86_64"))]
    let _ = value;
}

/// Error-driven sampling: a pool of the band voxels the model gets most wrong, kept
/// between steps by re-measuring the pool and the next slice of the band, and draws from
/// it in proportion to squared error. Plain MSE over the band spends its samples where
/// the error is already small; the band's largest errors sit at a few thousand voxels
/// (one-voxel tissue sheets and air gaps), which this keeps in every batch.
struct HardVoxels {
    band: Vec<u32>,
    /// Band position the next slice starts at.
    next: usize,
    /// The pool: band voxels and their latest |error|, metres.
    pool: Vec<(u32, f32)>,
    /// Prefix sums of the pool's squared errors.
    cumulative: Vec<f64>,
    capacity: usize,
}

impl HardVoxels {
    fn new(band: Vec<u32>) -> Self {
        let capacity = band.len().div_ceil(100).clamp(1, HARD_POOL_MAX);
        Self { band, next: 0, pool: Vec::new(), cumulative: Vec::new(), capacity }
    }

    /// Re-measures the pool and `slice` band voxels from where the last slice ended
    /// (wrapping), and keeps the largest errors of both as the new pool.
    fn remeasure(&mut self, field: &impl DistanceField, volume: &SdfVolume, slice: usize) {
        let n = self.band.len();
        let slice = slice.min(n);
        let mut candidates = std::mem::take(&mut self.pool);
        candidates.extend((0..slice).map(|s| (self.band[(self.next + s) % n], 0.0)));
        self.next = (self.next + slice) % n;
        candidates.par_iter_mut().for_each(|(index, e)| {
            let [i, j, k] = volume.voxel_of(*index as usize);
            let (d, _) = field.eval_inside(volume.position([i as f64, j as f64, k as f64]));
            *e = (d - volume.data[*index as usize] as f64).abs() as f32;
        });
        // A voxel both in the pool and in the slice is measured twice; keep one.
        candidates.sort_unstable_by_key(|c| c.0);
        candidates.dedup_by_key(|c| c.0);
        if candidates.len() > self.capacity {
            candidates.select_nth_unstable_by(self.capacity - 1, |a, b| b.1.total_cmp(&a.1));
            candidates.truncate(self.capacity);
        }
        self.pool = candidates;
        self.cumulative.clear();
        let mut total = 0.0;
        for &(_, e) in &self.pool {
            total += e as f64 * e as f64;
            self.cumulative.push(total);
        }
    }

    /// A pool voxel drawn in proportion to its squared error; `None` while the pool
    /// holds no error.
    fn draw(&self, rng: &mut ChaCha8Rng) -> Option<u32> {
        let total = *self.cumulative.last()?;
        if total <= 0.0 {
            return None;
        }
        let r = rng.random_range(0.0..total);
        let at = self.cumulative.partition_point(|&c| c <= r).min(self.pool.len() - 1);
        Some(self.pool[at].0)
    }
}

/// One part of the sparse group for the scatter phase: the encoding levels it holds and
/// their range of the group's parameters.
type SparsePart = (Range<usize>, Range<usize>);

/// What the training loop needs of a model: per-worker scratch, and the gradient of the
/// squared error of a worker's samples per parameter group. A step runs in two phases.
/// In the first each worker takes its own samples through the model and adds the
/// gradient of every dense group to a gradient of its own. In the second (models with
/// a sparse group) each worker takes one part of the sparse group's gradient, shared
/// by all, adds every sample's share of it, and takes the Adam step on that part.
trait Learner: DistanceField + Sized {
    /// Whether [`TrainSettings::gradient_weight`] applies.
    const HAS_GRADIENT_TERM: bool;
    /// Whether [`TrainSettings::hard_fraction`] applies (re-measuring the band takes
    /// milliseconds with the fast model and minutes with the reference MLP, which
    /// trains on the source method's sampling).
    const HAS_HARD_VOXELS: bool;
    type Scratch: Send + Sync;
    /// Scratch for a worker's `rows` samples a step; `gradient` is the gradient term,
    /// for the learners that have one.
    fn scratch(&self, rows: usize, gradient: Option<GradientTerm>) -> Self::Scratch;
    /// Parameter groups.
    fn groups(&mut self) -> Vec<&mut Vec<f32>>;
    fn group_sizes(&self) -> Vec<usize>;
    /// The first phase: adds d (sum of squared errors * `weight`) / d params of every
    /// group but the sparse one to `grads`, keeps in `scratch` what
    /// [`Learner::scatter`] needs, and returns the sum of squared errors.
    fn accumulate(&self, samples: &[Sample], weight: f32, scratch: &mut Self::Scratch, grads: &mut [Vec<f32>]) -> f64;
    /// The sparse group, whose entries a step mostly leaves untouched (Adam leaves
    /// those alone), split into at most `parts` parts for the second phase.
    fn sparse_parts(&self, _parts: usize) -> Option<(usize, Vec<SparsePart>)> {
        None
    }
    /// The second phase: adds the sparse group's gradient, for `part` of it, of the
    /// samples a worker's [`Learner::accumulate`] took, into `region` (that part's
    /// slice of the gradient). It reads none of the group's parameters, which the
    /// training loop updates meanwhile.
    fn scatter(&self, _part: &SparsePart, _samples: &[Sample], _scratch: &Self::Scratch, _region: &mut [f32]) {}
}

/// Sum of squared errors of `outputs` against the samples' targets; writes
/// d (weight * sum) / d output into `d_output`.
fn squared_error(outputs: &[f32], samples: &[Sample], weight: f32, d_output: &mut [f32]) -> f64 {
    let mut sse = 0.0;
    for ((y, sample), d) in outputs.iter().zip(samples).zip(d_output.iter_mut()) {
        let e = y - sample.target;
        sse += (e * e) as f64;
        *d = 2.0 * e * weight;
    }
    sse
}

/// Samples the learners take through their batched passes at a time.
const CHUNK: usize = 1024;

/// How many samples ahead the fast learner asks for its table rows
/// ([`neural_field::encoding::Encoding::prefetch_rows_in`]). CThead, 30 s of training alone
/// (`TF_TRAIN_ONLY=1`), steps: none 1620 to 2340 (the same binary, run twice), 2 ahead
/// 4059, 4 ahead 3789 to 3798, 8 ahead 4069 to 4490, 16 ahead 4093.
const PREFETCH_AHEAD: usize = 8;

/// Asks for the rows of `levels` in `region` (the part of a table holding them) of
/// the sample [`PREFETCH_AHEAD`] after sample `r`, if any.
#[inline(always)]
fn prefetch_ahead(
    encoding: &neural_field::encoding::Encoding,
    levels: &Range<usize>,
    samples: &[Sample],
    r: usize,
    region: &[f32],
) {
    if let Some(ahead) = samples.get(r + PREFETCH_AHEAD) {
        encoding.prefetch_rows_in(levels.clone(), ahead.u, region);
    }
}

struct FastScratch {
    head: BatchScratch,
    /// A chunk's features.
    features: Vec<f32>,
    d_output: Vec<f32>,
    gradient: Option<GradientTerm>,
    /// Per row of a chunk, d features / d u by axis (only with the gradient term).
    jacobians: Vec<[[f32; MAX_FEATURES]; 3]>,
    /// d loss / d features of every sample of the step, for the scatter.
    d_features: Vec<f32>,
    /// Per sample carrying the gradient term, for the scatter: the head's d y / d
    /// features, and d loss / d (d y / d u).
    dy_df: Vec<f32>,
    residuals: Vec<[f32; 3]>,
}

impl Learner for FastField {
    const HAS_GRADIENT_TERM: bool = true;
    const HAS_HARD_VOXELS: bool = true;
    type Scratch = FastScratch;

    fn scratch(&self, rows: usize, gradient: Option<GradientTerm>) -> FastScratch {
        let n = self.config.encoding.features();
        let chunk = rows.min(CHUNK);
        let with_term = |len: usize| if gradient.is_some() { len } else { 0 };
        FastScratch {
            head: BatchScratch::new(&self.head, chunk),
            features: vec![0.0; chunk * n],
            d_output: vec![0.0; chunk],
            gradient,
            jacobians: vec![[[0.0; MAX_FEATURES]; 3]; with_term(chunk)],
            d_features: vec![0.0; rows * n],
            dy_df: vec![0.0; with_term(rows * n)],
            residuals: vec![[0.0; 3]; with_term(rows)],
        }
    }

    fn groups(&mut self) -> Vec<&mut Vec<f32>> {
        vec![&mut self.encoding.params, &mut self.head.params]
    }

    fn group_sizes(&self) -> Vec<usize> {
        vec![self.encoding.params.len(), self.head.params.len()]
    }

    fn sparse_parts(&self, parts: usize) -> Option<(usize, Vec<SparsePart>)> {
        Some((0, self.encoding.partition_levels(parts)))
    }

    fn accumulate(&self, samples: &[Sample], weight: f32, s: &mut FastScratch, grads: &mut [Vec<f32>]) -> f64 {
        let n = self.config.encoding.features();
        let all_levels = 0..self.encoding.levels.len();
        let head_grads = &mut grads[1];
        let mut sse = 0.0;
        for (c, chunk) in samples.chunks(CHUNK).enumerate() {
            let (first, rows) = (c * CHUNK, chunk.len());
            for (r, sample) in chunk.iter().enumerate() {
                prefetch_ahead(&self.encoding, &all_levels, chunk, r, &self.encoding.params);
                let features = &mut s.features[r * n..(r + 1) * n];
                match (s.gradient, sample.gradient) {
                    (Some(_), Some(_)) => {
                        self.encoding.encode_with_jacobian_by_axis(sample.u, features, &mut s.jacobians[r])
                    }
                    _ => self.encoding.encode(sample.u, features),
                }
            }
            self.head.forward_batch(&s.features, rows, &mut s.head);
            sse += squared_error(s.head.outputs(rows), chunk, weight, &mut s.d_output);
            let d_features = &mut s.d_features[first * n..(first + rows) * n];
            self.head.backward_batch(&s.features, rows, &s.d_output, &mut s.head, head_grads, Some(d_features));
            let Some(term) = s.gradient else { continue };
            let k = 2.0 * term.weight * weight;
            let mut q = [0f32; MAX_FEATURES];
            for (r, sample) in chunk.iter().enumerate() {
                let Some(reference) = sample.gradient else { continue };
                let features = &s.features[r * n..(r + 1) * n];
                let dy_df = &mut s.dy_df[(first + r) * n..(first + r + 1) * n];
                self.head.eval_with_input_gradient(features, dy_df);
                let jac = &s.jacobians[r];
                // d loss / d (d y / d u_a) of this sample's squared gradient error.
                let residual: [f32; 3] = std::array::from_fn(|a| {
                    let dy_du: f32 = jac[a][..n].iter().zip(dy_df.iter()).map(|(j, p)| j * p).sum();
                    k * (term.axis_scale[a] * dy_du - reference[a]) * term.axis_scale[a]
                });
                for (j, qj) in q[..n].iter_mut().enumerate() {
                    *qj = residual[0] * jac[0][j] + residual[1] * jac[1][j] + residual[2] * jac[2][j];
                }
                let d_features = &mut s.d_features[(first + r) * n..(first + r + 1) * n];
                self.head.backward_input_gradient(features, &q[..n], head_grads, d_features);
                s.residuals[first + r] = residual;
            }
        }
        sse
    }

    fn scatter(&self, (levels, _): &SparsePart, samples: &[Sample], s: &FastScratch, region: &mut [f32]) {
        let n = self.config.encoding.features();
        for (r, sample) in samples.iter().enumerate() {
            prefetch_ahead(&self.encoding, levels, samples, r, region);
            let d_features = &s.d_features[r * n..(r + 1) * n];
            match (s.gradient, sample.gradient) {
                (Some(_), Some(_)) => self.encoding.backward_with_gradient_in(
                    levels.clone(),
                    sample.u,
                    d_features,
                    &s.dy_df[r * n..(r + 1) * n],
                    s.residuals[r],
                    region,
                ),
                _ => self.encoding.backward_in(levels.clone(), sample.u, d_features, region),
            }
        }
    }
}

struct MlpScratch {
    net: BatchScratch,
    input: Vec<f32>,
    d_output: Vec<f32>,
}

impl Learner for MlpField {
    const HAS_GRADIENT_TERM: bool = false;
    const HAS_HARD_VOXELS: bool = false;
    type Scratch = MlpScratch;

    fn scratch(&self, rows: usize, _gradient: Option<GradientTerm>) -> MlpScratch {
        let chunk = rows.min(CHUNK);
        MlpScratch { net: BatchScratch::new(&self.mlp, chunk), input: vec![0.0; chunk * 3], d_output: vec![0.0; chunk] }
    }

    fn groups(&mut self) -> Vec<&mut Vec<f32>> {
        vec![&mut self.mlp.params]
    }

    fn group_sizes(&self) -> Vec<usize> {
        vec![self.mlp.params.len()]
    }

    fn accumulate(&self, samples: &[Sample], weight: f32, s: &mut MlpScratch, grads: &mut [Vec<f32>]) -> f64 {
        let mut sse = 0.0;
        for chunk in samples.chunks(CHUNK) {
            let rows = chunk.len();
            for (r, sample) in chunk.iter().enumerate() {
                for a in 0..3 {
                    s.input[r * 3 + a] = (2.0 * sample.u[a] - 1.0) as f32;
                }
            }
            self.mlp.forward_batch(&s.input, rows, &mut s.net);
            sse += squared_error(s.net.outputs(rows), chunk, weight, &mut s.d_output);
            self.mlp.backward_batch(&s.input, rows, &s.d_output, &mut s.net, &mut grads[0], None);
        }
        sse
    }
}

/// Adam's moments for one parameter group.
struct Adam {
    m: Vec<f32>,
    v: Vec<f32>,
    beta1: f32,
    beta2: f32,
    epsilon: f32,
}

/// Adam's coefficients for one step.
#[derive(Clone, Copy)]
struct AdamStep {
    /// The learning rate with both bias corrections.
    step: f32,
    beta1: f32,
    beta2: f32,
    epsilon: f32,
    /// Leave parameters without gradient (and their moments) untouched, as hash-grid
    /// training does, so unvisited entries do not drift.
    sparse: bool,
}

impl Adam {
    fn new(len: usize, beta2: f32, epsilon: f32) -> Self {
        Self { m: vec![0.0; len], v: vec![0.0; len], beta1: 0.9, beta2, epsilon }
    }

    fn coefficients(&self, lr: f32, t: u64, sparse: bool) -> AdamStep {
        let c1 = 1.0 - self.beta1.powi(t as i32);
        let c2 = 1.0 - self.beta2.powi(t as i32);
        AdamStep { step: lr * c2.sqrt() / c1, beta1: self.beta1, beta2: self.beta2, epsilon: self.epsilon, sparse }
    }

    /// One step over the whole group, on every core.
    fn step(&mut self, params: &mut [f32], grads: &mut [f32], lr: f32, t: u64, sparse: bool) {
        let c = self.coefficients(lr, t, sparse);
        const CHUNK: usize = 4096;
        params
            .par_chunks_mut(CHUNK)
            .zip(grads.par_chunks_mut(CHUNK))
            .zip(self.m.par_chunks_mut(CHUNK).zip(self.v.par_chunks_mut(CHUNK)))
            .for_each(|((p, g), (m, v))| adam_update::<false>(p, g, m, v, c));
    }
}

/// Adam's update of `p` with gradient `g` and moments `m`, `v`; `CLEAR` zeroes the
/// gradient as it is read, for the next step (in the same pass over memory).
fn adam_update<const CLEAR: bool>(p: &mut [f32], g: &mut [f32], m: &mut [f32], v: &mut [f32], c: AdamStep) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has just been seen to support AVX2 and FMA.
        unsafe { adam_update_avx2::<CLEAR>(p, g, m, v, c) };
        return;
    }
    adam_update_portable::<CLEAR>(p, g, m, v, c);
}

/// [`adam_update_portable`] in AVX2 intrinsics, 8 lanes at a time, with the same
/// operations in the same order (no fused multiply-adds), so the same IEEE results.
/// Written out because the compiler turns the portable loop's selects into masked
/// stores (`vmaskmovps`), which AMD's cores run in microcode: compiled for AVX2 that
/// way, Adam took 40 % of a training step (perf, CThead); with blends and plain stores
/// here 19 %, and a step takes 0.84x the time (30 s of training alone: 6770 and 8224
/// steps against 5700 and 7100, alternated).
///
/// A sparse step skips each run of 16 entries (a cache line) whose gradient is all
/// zero: it would leave them as they are anyway, and not reading their parameter and
/// moments nor writing any of the four saves memory traffic. On CThead a third of the
/// tables' lines go untouched in a step; 2500 steps of training alone took 0.84x to
/// 0.87x the time (9.1 / 11.1 / 13.3 s against 10.5 / 13.0 / 15.9 s, alternated), with
/// the same model bit for bit.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn adam_update_avx2<const CLEAR: bool>(p: &mut [f32], g: &mut [f32], m: &mut [f32], v: &mut [f32], c: AdamStep) {
    use std::arch::x86_64::*;
    let n = p.len();
    assert!(g.len() == n && m.len() == n && v.len() == n, "Adam's slices differ in length");
    let vector = n / 8 * 8;
    let (b1, b2) = (_mm256_set1_ps(c.beta1), _mm256_set1_ps(c.beta2));
    let (one_b1, one_b2) = (_mm256_set1_ps(1.0 - c.beta1), _mm256_set1_ps(1.0 - c.beta2));
    let (eps, step, zero) = (_mm256_set1_ps(c.epsilon), _mm256_set1_ps(c.step), _mm256_setzero_ps());
    let (pp, gp, mp, vp) = (p.as_mut_ptr(), g.as_mut_ptr(), m.as_mut_ptr(), v.as_mut_ptr());
    // SAFETY (both closures' callers): i + 8 <= n for all four slices (checked above);
    // unaligned loads and stores.
    let untouched16 = |i: usize| unsafe {
        let bits = _mm256_or_si256(
            _mm256_castps_si256(_mm256_loadu_ps(gp.add(i))),
            _mm256_castps_si256(_mm256_loadu_ps(gp.add(i + 8))),
        );
        _mm256_testz_si256(bits, bits) == 1
    };
    let update8 = |i: usize| unsafe {
        let (gp, mp, vp, pp) = (gp.add(i), mp.add(i), vp.add(i), pp.add(i));
        let (grad, mv, vv, pv) = (_mm256_loadu_ps(gp), _mm256_loadu_ps(mp), _mm256_loadu_ps(vp), _mm256_loadu_ps(pp));
        let new_m = _mm256_add_ps(_mm256_mul_ps(b1, mv), _mm256_mul_ps(one_b1, grad));
        let new_v = _mm256_add_ps(_mm256_mul_ps(b2, vv), _mm256_mul_ps(_mm256_mul_ps(one_b2, grad), grad));
        let update = _mm256_div_ps(_mm256_mul_ps(step, new_m), _mm256_add_ps(_mm256_sqrt_ps(new_v), eps));
        let new_p = _mm256_sub_ps(pv, update);
        let keep = if c.sparse { _mm256_cmp_ps::<_CMP_EQ_OQ>(grad, zero) } else { zero };
        _mm256_storeu_ps(mp, _mm256_blendv_ps(new_m, mv, keep));
        _mm256_storeu_ps(vp, _mm256_blendv_ps(new_v, vv, keep));
        _mm256_storeu_ps(pp, _mm256_blendv_ps(new_p, pv, keep));
        if CLEAR {
            _mm256_storeu_ps(gp, zero);
        }
    };
    let mut i = 0;
    while i + 16 <= vector {
        // An untouched run's gradient is already zero, so clearing it is nothing to do.
        if !(c.sparse && untouched16(i)) {
            update8(i);
            update8(i + 8);
        }
        i += 16;
    }
    if i < vector {
        update8(i);
    }
    adam_update_portable::<CLEAR>(&mut p[vector..], &mut g[vector..], &mut m[vector..], &mut v[vector..], c);
}

/// Branch-free, so it vectorises: the same arithmetic as an early return for
/// untouched entries, 1.82 -> 1.66 ms a step on CThead's tables.
#[inline(always)]
fn adam_update_portable<const CLEAR: bool>(p: &mut [f32], g: &mut [f32], m: &mut [f32], v: &mut [f32], c: AdamStep) {
    let (b1, b2, eps, step) = (c.beta1, c.beta2, c.epsilon, c.step);
    for (((p, g), m), v) in p.iter_mut().zip(g.iter_mut()).zip(m.iter_mut()).zip(v.iter_mut()) {
        let grad = *g;
        let new_m = b1 * *m + (1.0 - b1) * grad;
        let new_v = b2 * *v + (1.0 - b2) * grad * grad;
        let new_p = *p - step * new_m / (new_v.sqrt() + eps);
        let keep = c.sparse && grad == 0.0;
        *m = if keep { *m } else { new_m };
        *v = if keep { *v } else { new_v };
        *p = if keep { *p } else { new_p };
        if CLEAR {
            *g = 0.0;
        }
    }
}

/// Accuracy of `field` on the validation voxels.
fn validate_on(field: &(impl DistanceField + ?Sized), volume: &SdfVolume, voxels: &[u32]) -> QuickAccuracy {
    let voxel = volume.voxel_size();
    let (sum, max, grad) = voxels
        .par_chunks(1024)
        .map(|chunk| {
            let mut acc = (0.0f64, 0.0f64, 0.0f64);
            for &index in chunk {
                let [i, j, k] = volume.voxel_of(index as usize);
                let (d, g) = field.eval_inside(volume.position([i as f64, j as f64, k as f64]));
                let e = (d - volume.data[index as usize] as f64).abs();
                let r = volume.voxel_gradient(i, j, k);
                acc.0 += e;
                acc.1 = acc.1.max(e);
                acc.2 += ((g[0] - r[0]).powi(2) + (g[1] - r[1]).powi(2) + (g[2] - r[2]).powi(2)).sqrt();
            }
            acc
        })
        .reduce(|| (0.0, 0.0, 0.0), |a, b| (a.0 + b.0, a.1.max(b.1), a.2 + b.2));
    let n = voxels.len().max(1) as f64;
    QuickAccuracy { distance_mean_voxels: sum / n / voxel, distance_max_voxels: max / voxel, gradient_mean: grad / n }
}

/// Trains the chosen model on `volume`, calling `progress` after each validation.
pub fn train(
    volume: &SdfVolume,
    model: &ModelChoice,
    settings: &TrainSettings,
    mut progress: impl FnMut(&Progress),
) -> Result<(AnyField, TrainSummary), TrainError> {
    // The training loop takes its progress callback as `dyn`, so it is compiled once, in
    // this crate and at its opt-level (3), not again in every crate that passes its own
    // closure: generic, the whole loop was instantiated in each caller (the field
    // store's binary, the tests, the study, the benches) and built there, at their
    // opt-level. It took this crate's integration tests from 89 s of compile time to
    // 11 s, its bench from 56 s to 19 s (CI's debug build).
    train_with(volume, model, settings, &mut progress)
}

fn train_with(
    volume: &SdfVolume,
    model: &ModelChoice,
    settings: &TrainSettings,
    progress: &mut dyn FnMut(&Progress),
) -> Result<(AnyField, TrainSummary), TrainError> {
    settings.validate().map_err(TrainError::Settings)?;
    let bounds = volume.bounds();
    let mut rng = ChaCha8Rng::seed_from_u64(settings.seed);
    let threads = if settings.threads == 0 { rayon::current_num_threads() } else { settings.threads };
    match model {
        ModelChoice::Grid(interpolation) => {
            let field = GridField::with_interpolation(volume.clone(), *interpolation);
            let voxels = validation_voxels(&volume.band_voxels(settings.band_m), settings, &mut rng)?;
            let validation = validate_on(&field, volume, &voxels);
            let summary = TrainSummary {
                steps: 0,
                samples: 0,
                seconds: 0.0,
                stop: StopReason::NothingToTrain,
                validation,
                threads,
                residual: None,
            };
            Ok((AnyField::Grid(field), summary))
        }
        ModelChoice::Fast(config) => {
            config.validate().map_err(TrainError::Model)?;
            if settings.gradient_weight > 0.0 && config.hidden_layers > 1 {
                return Err(TrainError::Model(invalid(
                    "hidden_layers",
                    format!(
                        "the gradient term (weight {}; 1 by default) needs a head of at most one hidden layer, got \
                         {}; train with gradient weight 0 (--gradient-weight 0) for a deeper head",
                        settings.gradient_weight, config.hidden_layers
                    ),
                )));
            }
            let mut field = FastField::new(*config, bounds);
            field.encoding.initialise(&mut rng);
            field.head.initialise(&mut rng);
            let scale = config.output_scale_m;
            let lr = settings.learning_rate.unwrap_or(1e-2);
            let band = volume.band_voxels(settings.band_m);
            let validation = validation_voxels(&band, settings, &mut rng)?;
            let start = Instant::now();
            // The fit evaluates the network on every band voxel and validates once more:
            // that time, and the estimate's own, come out of the budget (at most half of
            // it, however large the band).
            let reserve = settings.residual.map_or(Duration::ZERO, |r| {
                // The band, the stored blocks' voxels, and the validations ending the
                // network's training and following the fit.
                let voxels =
                    band.len() + r.cap(band.len()) * neural_field::residual::BLOCK_VOXELS + 2 * validation.len();
                residual_fit_time(&field, volume, &band, voxels) + start.elapsed()
            });
            let network_settings =
                TrainSettings { budget: settings.budget - reserve.min(settings.budget / 2), ..settings.clone() };
            let mut summary = run(
                &mut field,
                volume,
                &network_settings,
                (band.clone(), &validation),
                scale,
                lr,
                (0.99, 1e-15),
                true,
                threads,
                progress,
            )?;
            // The stored model is the one evaluated from here on.
            field.encoding.round_to_table_precision();
            if let Some(residual_settings) = &settings.residual {
                let network = &field;
                let (residual, fit) =
                    crate::residual_fit::fit(volume, &band, residual_settings, |p| network.eval_inside(p).0)
                        .map_err(|problem| TrainError::Model(invalid("residual", problem)))?;
                if !residual.blocks().is_empty() {
                    field.residual = Some(Box::new(residual));
                    summary.validation = validate_on(&field, volume, &validation);
                }
                summary.residual = Some(fit);
                summary.seconds = start.elapsed().as_secs_f64();
            }
            Ok((AnyField::Fast(field), summary))
        }
        ModelChoice::Mlp(config) => {
            config.validate().map_err(TrainError::Model)?;
            let mut field = MlpField::new(*config, bounds);
            field.mlp.initialise(&mut rng);
            let scale = config.output_scale_m;
            let lr = settings.learning_rate.unwrap_or(1e-3);
            let band = volume.band_voxels(settings.band_m);
            let validation = validation_voxels(&band, settings, &mut rng)?;
            let summary = run(
                &mut field,
                volume,
                settings,
                (band, &validation),
                scale,
                lr,
                (0.999, 1e-8),
                false,
                threads,
                progress,
            )?;
            Ok((AnyField::Mlp(field), summary))
        }
    }
}

/// How long evaluating `field` on `voxels` band voxels will take (fitting its residual on
/// `band`, then validating): the network timed on a run of the band's voxels in the
/// fit's order and on its threads (the second pass, as the fit's tables are warm), with
/// a margin of half for the fit's sorting and its less regular reads. CThead, 20 s: the
/// fit and last validation took 0.96 s where an estimate of the band alone with a fifth
/// more said 0.68 s. Timed on a cold spread of the band instead, it reserved 9.5 s too
/// many for the large phantom's 19.7 M band voxels.
fn residual_fit_time(field: &FastField, volume: &SdfVolume, band: &[u32], voxels: usize) -> Duration {
    let mid = band.len() / 2;
    let probe = &band[mid.saturating_sub(1 << 15)..(mid + (1 << 15)).min(band.len())];
    let time = || {
        let start = Instant::now();
        probe.par_chunks(4096).for_each(|chunk| {
            for &index in chunk {
                let [i, j, k] = volume.voxel_of(index as usize);
                std::hint::black_box(field.eval_inside(volume.position([i as f64, j as f64, k as f64])));
            }
        });
        start.elapsed().as_secs_f64()
    };
    time();
    let per_voxel = time() / probe.len().max(1) as f64;
    Duration::from_secs_f64(1.5 * per_voxel * voxels as f64)
}

/// The validation voxels drawn from `band` (the band voxels of `settings.band_m`).
fn validation_voxels(band: &[u32], settings: &TrainSettings, rng: &mut ChaCha8Rng) -> Result<Vec<u32>, TrainError> {
    if band.is_empty() {
        return Err(TrainError::EmptyBand { band_m: settings.band_m });
    }
    if band.len() <= settings.validation_voxels {
        return Ok(band.to_vec());
    }
    Ok((0..settings.validation_voxels).map(|_| band[rng.random_range(0..band.len())]).collect())
}

/// What one training worker keeps between steps.
struct Worker<S> {
    scratch: S,
    /// Its gradient per dense parameter group (empty for the sparse group, whose
    /// gradient the workers share).
    grads: Vec<Vec<f32>>,
    samples: Vec<Sample>,
    /// The sampler's scratch.
    picks: Vec<Pick>,
}

/// The hard-voxel pool's size and the band slice re-measured with it, at most. A
/// refresh then costs the same on CThead's 2.5 M band voxels (where both limits are just
/// met) as on the large phantom's 19.7 M, where a pool of 1 % and slices of 1/80 cost
/// 12 % of the steps.
const HARD_POOL_MAX: usize = 25_000;
const HARD_SLICE_MAX: usize = 32_000;

/// Steps before error-driven sampling starts, so the first pool measures a model that
/// has its coarse shape.
const HARD_WARMUP_STEPS: u64 = 100;

/// The training loop shared by the learned models.
#[allow(clippy::too_many_arguments)]
fn run<L: Learner>(
    field: &mut L,
    volume: &SdfVolume,
    settings: &TrainSettings,
    (band, validation): (Vec<u32>, &[u32]),
    output_scale: f64,
    lr0: f64,
    (beta2, epsilon): (f32, f32),
    decay: bool,
    threads: usize,
    progress: &mut dyn FnMut(&Progress),
) -> Result<TrainSummary, TrainError> {
    let extent = volume.bounds().extent();
    let gradient = (L::HAS_GRADIENT_TERM && settings.gradient_weight > 0.0).then(|| GradientTerm {
        weight: (settings.gradient_weight / settings.gradient_fraction) as f32,
        axis_scale: extent.map(|e| (volume.voxel_size() / e) as f32),
    });
    let sampler = Sampler {
        volume,
        near_wall: volume.voxels_between(-settings.tissue_band_m, settings.band_m, true),
        band_fraction: settings.band_fraction,
        inverse_scale: 1.0 / output_scale,
        gradient_scale: gradient.map(|_| volume.voxel_size() / output_scale),
        gradient_fraction: settings.gradient_fraction,
    };
    let per_worker = settings.batch.div_ceil(threads);
    let sizes = field.group_sizes();
    let sparse = field.sparse_parts(threads);
    let sparse_group = sparse.as_ref().map(|(g, _)| *g);
    let mut hard = (L::HAS_HARD_VOXELS && settings.hard_fraction > 0.0).then(|| HardVoxels::new(band));
    let mut workers: Vec<Worker<L::Scratch>> = (0..threads)
        .map(|_| Worker {
            scratch: field.scratch(per_worker, gradient),
            grads: sizes
                .iter()
                .enumerate()
                .map(|(g, &n)| vec![0.0; if Some(g) == sparse_group { 0 } else { n }])
                .collect(),
            samples: vec![Sample { u: [0.0; 3], target: 0.0, gradient: None }; per_worker],
            picks: vec![Pick::Uniform; per_worker],
        })
        .collect();
    // The sparse group's gradient, shared by the workers; Adam clears it as it reads it.
    let mut shared = sparse.as_ref().map(|(g, _)| vec![0.0f32; sizes[*g]]);
    let mut adams: Vec<Adam> = sizes.iter().map(|&n| Adam::new(n, beta2, epsilon)).collect();
    let start = Instant::now();
    let mut last_report = start;
    let mut report_every = settings.report_every;
    let mut step = 0u64;
    let mut samples_seen = 0u64;
    let weight = 1.0 / (per_worker * threads) as f32;
    let mm2 = output_scale * output_scale * 1e6;
    let mut accuracy;
    let stop = loop {
        step += 1;
        if let Some(hard) = &mut hard {
            // Once the model has its coarse shape: every 100 steps the pool and an
            // eightieth of the band (at most HARD_SLICE_MAX voxels), a few per cent of
            // the training time whatever the band's size.
            if step >= HARD_WARMUP_STEPS && step % 100 == 0 {
                hard.remeasure(&*field, volume, hard.band.len().div_ceil(80).min(HARD_SLICE_MAX));
            }
        }
        let hard_draws = hard.as_ref().map(|h| (h, settings.hard_fraction));
        let model: &L = field;
        let sse: f64 = workers
            .par_iter_mut()
            .enumerate()
            .map(|(w, Worker { scratch, grads, samples, picks })| {
                let mut rng = ChaCha8Rng::seed_from_u64(
                    settings.seed ^ step.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ ((w as u64) << 56),
                );
                sampler.draw(&mut rng, hard_draws, picks, samples);
                grads.iter_mut().for_each(|g| g.fill(0.0));
                model.accumulate(samples, weight, scratch, grads)
            })
            .collect::<Vec<f64>>()
            .into_iter()
            .sum();
        samples_seen += (per_worker * threads) as u64;
        let by_time = start.elapsed().as_secs_f64() / settings.budget.as_secs_f64();
        let fraction = settings.max_steps.map_or(by_time, |m| by_time.max(step as f64 / m as f64));
        let lr = if decay {
            lr0 * settings.final_learning_rate_fraction.powf(((fraction - 0.3) / 0.7).clamp(0.0, 1.0))
        } else {
            lr0
        } as f32;
        if let (Some((g, parts)), Some(shared)) = (&sparse, &mut shared) {
            step_sparse_group(field, (*g, parts), shared, &mut adams[*g], &workers, (lr, step));
        }
        step_dense_groups(field, &mut workers, &mut adams, sparse_group, (lr, step));
        let loss_mm2 = sse / (per_worker * threads) as f64 * mm2;
        let now = Instant::now();
        let over = now.duration_since(start) >= settings.budget || settings.max_steps.is_some_and(|m| step >= m);
        if now.duration_since(last_report) >= report_every || over {
            accuracy = validate_on(&*field, volume, validation);
            last_report = Instant::now();
            // Validation of a slow model (the reference MLP) may take seconds: keep it
            // under a tenth of the training time.
            report_every = settings.report_every.max(last_report.duration_since(now) * 10);
            progress(&Progress {
                step,
                samples: samples_seen,
                elapsed: now.duration_since(start),
                budget: settings.budget,
                loss_mm2,
                validation: accuracy,
            });
            if settings.target.is_some_and(|t| accuracy.meets(&t)) {
                break StopReason::TargetReached;
            }
            if over {
                break match settings.max_steps {
                    Some(m) if step >= m => StopReason::StepLimit,
                    _ => StopReason::Budget,
                };
            }
        }
    };
    Ok(TrainSummary {
        steps: step,
        samples: samples_seen,
        seconds: start.elapsed().as_secs_f64(),
        stop,
        validation: accuracy,
        threads,
        residual: None,
    })
}

/// The sparse group's second phase: each part's scatter of every worker's samples (in
/// worker order, so the sums are the same run to run) and its Adam step. The scatter
/// reads none of the group's parameters, so they are taken out of the model meanwhile
/// and their parts handed to the Adam steps.
fn step_sparse_group<L: Learner>(
    field: &mut L,
    (g, parts): (usize, &[SparsePart]),
    shared: &mut [f32],
    adam: &mut Adam,
    workers: &[Worker<L::Scratch>],
    (lr, step): (f32, u64),
) {
    let mut params = std::mem::take(field.groups()[g]);
    let c = adam.coefficients(lr, step, true);
    let Adam { m, v, .. } = adam;
    let regions = split_parts(parts, [&mut params[..], &mut shared[..], &mut m[..], &mut v[..]]);
    let model: &L = field;
    parts.par_iter().zip(regions).for_each(|(part, [p, grad, m, v])| {
        for worker in workers {
            model.scatter(part, &worker.samples, &worker.scratch, grad);
        }
        adam_update::<true>(p, grad, m, v, c);
    });
    *field.groups()[g] = params;
}

/// The workers' dense gradients summed into worker 0's, in worker order (the same sums
/// run to run), and each dense group's Adam step.
fn step_dense_groups<L: Learner>(
    field: &mut L,
    workers: &mut [Worker<L::Scratch>],
    adams: &mut [Adam],
    sparse_group: Option<usize>,
    (lr, step): (f32, u64),
) {
    let (first, rest) = workers.split_at_mut(1);
    for worker in rest.iter() {
        for (total, g) in first[0].grads.iter_mut().zip(&worker.grads) {
            total.par_iter_mut().zip(g.par_iter()).for_each(|(t, v)| *t += v);
        }
    }
    for (g, (params, adam)) in field.groups().into_iter().zip(adams.iter_mut()).enumerate() {
        if Some(g) != sparse_group {
            adam.step(params, &mut first[0].grads[g], lr, step, false);
        }
    }
}

/// Each of `slices` (laid out like the sparse group) cut into the parts' parameter
/// ranges, part by part.
fn split_parts<'a, const N: usize>(parts: &[SparsePart], slices: [&'a mut [f32]; N]) -> Vec<[&'a mut [f32]; N]> {
    let mut rest = slices;
    let mut at = 0;
    let mut out = Vec::with_capacity(parts.len());
    for (_, range) in parts {
        debug_assert_eq!(range.start, at, "the parts cover the group in order");
        let mut part: [&'a mut [f32]; N] = std::array::from_fn(|_| <&mut [f32]>::default());
        for (slot, slice) in part.iter_mut().zip(rest.iter_mut()) {
            let (head, tail) = std::mem::take(slice).split_at_mut(range.end - at);
            *slot = head;
            *slice = tail;
        }
        at = range.end;
        out.push(part);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use neural_field::encoding::EncodingConfig;
    use neural_field::Bounds;

    /// The fast model's loss for one sample, straight from its definition: squared
    /// distance error plus the weighted squared gradient error, in the learner's units.
    fn loss(field: &FastField, sample: &Sample, term: &GradientTerm) -> f64 {
        let (y, dy_du) = output(field, sample.u);
        let mut total = (y - sample.target as f64).powi(2);
        let reference = sample.gradient.expect("a gradient sample");
        for ((scale, dy), want) in term.axis_scale.iter().zip(dy_du).zip(reference) {
            let e = *scale as f64 * dy - want as f64;
            total += term.weight as f64 * e * e;
        }
        total
    }

    /// The network's output at `u` and its derivative in each of `u`'s axes.
    fn output(field: &FastField, u: [f64; 3]) -> (f64, [f64; 3]) {
        let n = field.config.encoding.features();
        let mut features = [0f32; MAX_FEATURES];
        let mut jac = [[0f32; MAX_FEATURES]; 3];
        field.encoding.encode_with_jacobian_by_axis(u, &mut features[..n], &mut jac);
        let mut dy_df = [0f32; MAX_FEATURES];
        let y = field.head.eval_with_input_gradient(&features[..n], &mut dy_df[..n]) as f64;
        let dy_du = [0, 1, 2].map(|a| (0..n).map(|j| jac[a][j] as f64 * dy_df[j] as f64).sum());
        (y, dy_du)
    }

    #[test]
    fn the_gradient_terms_parameter_gradient_matches_finite_differences() {
        // The plain ReLU, and a smoothed one wide enough that units sit in its bend,
        // where the term also reaches the biases and the features through the slope.
        // With the sample's target at the network's own output the distance term's
        // gradient vanishes and the gradient term is checked alone.
        for (relu_smoothing, own_target) in [(0.0, false), (1.0, false), (0.0, true), (1.0, true)] {
            let config = FastConfig {
                encoding: EncodingConfig {
                    levels: 3,
                    features_per_level: 2,
                    log2_table_size: 10,
                    coarsest_cell_m: 0.02,
                    finest_cell_m: 0.005,
                    vertex_offset_cells: 0.5,
                    table_bits: 32,
                    bspline_levels: 0,
                },
                hidden_width: 8,
                hidden_layers: 1,
                output_scale_m: 0.02,
                relu_smoothing,
            };
            let bounds = Bounds { min: [0.0; 3], max: [0.06, 0.05, 0.04] };
            let mut field = FastField::new(config, bounds);
            let mut rng = ChaCha8Rng::seed_from_u64(9);
            field.encoding.initialise(&mut rng);
            for p in &mut field.encoding.params {
                *p *= 5e3;
            }
            field.head.initialise(&mut rng);
            let term = GradientTerm { weight: 0.7, axis_scale: [0.03, 0.04, 0.05] };
            let u = [0.41, 0.37, 0.66];
            // The reference gradient far from the network's, so the gradient term's own
            // parameter gradients are well above the finite differences' tolerance.
            let (target, gradient) =
                if own_target { (output(&field, u).0 as f32, [2.0, -3.0, 1.0]) } else { (0.3, [0.02, -0.03, 0.01]) };
            let sample = Sample { u, target, gradient: Some(gradient) };
            let mut scratch = field.scratch(1, Some(term));
            let mut grads: Vec<Vec<f32>> = field.group_sizes().into_iter().map(|n| vec![0.0; n]).collect();
            field.accumulate(&[sample], 1.0, &mut scratch, &mut grads);
            let (tables, parts) = field.sparse_parts(1).expect("the fast model's tables are sparse");
            assert_eq!(parts.len(), 1);
            field.scatter(&parts[0], &[sample], &scratch, &mut grads[tables]);
            let mut checked = 0;
            for (group, analytic) in grads.iter().enumerate() {
                // Every touched table entry and every head parameter.
                for (i, &g) in analytic.iter().enumerate().filter(|(_, g)| group == 1 || **g != 0.0) {
                    let h = 1e-3f32;
                    let at = |delta: f32| {
                        let mut f = field.clone();
                        f.groups()[group][i] += delta;
                        loss(&f, &sample, &term)
                    };
                    let fd = (at(h) - at(-h)) / (2.0 * h as f64);
                    assert!(
                        (fd - g as f64).abs() < 2e-3 + 1e-2 * fd.abs(),
                        "group {group} parameter {i}: finite difference {fd}, analytic {g}"
                    );
                    checked += 1;
                }
            }
            assert!(checked > 48, "only {checked} parameters checked");
        }
    }

    #[test]
    fn the_clearing_adam_step_updates_as_the_plain_one_and_leaves_untouched_entries() {
        let adam = Adam::new(0, 0.99, 1e-15);
        let c = adam.coefficients(1e-2, 3, true);
        // Scattered zeros, a whole run of 16 (which the vector kernel skips), a run of 16
        // with one entry touched, a negative zero, and a tail shorter than a vector.
        const N: usize = 77;
        let touched = |i: usize| i % 3 != 0 && !(16..32).contains(&i) && !(32..48).contains(&i) || i == 40;
        let grads: Vec<f32> = (0..N)
            .map(|i| match i {
                50 => -0.0,
                _ if touched(i) => (i as f32 - 38.0) * 1e-3,
                _ => 0.0,
            })
            .collect();
        let start: Vec<f32> = (0..N).map(|i| i as f32 * 0.1).collect();
        let moments: Vec<f32> = (0..N).map(|i| i as f32 * 3.7e-5).collect();
        let run = |clear: bool| {
            let (mut p, mut g, mut m, mut v) = (start.clone(), grads.clone(), moments.clone(), moments.clone());
            if clear {
                adam_update::<true>(&mut p, &mut g, &mut m, &mut v, c);
            } else {
                adam_update::<false>(&mut p, &mut g, &mut m, &mut v, c);
            }
            (p, g, m, v)
        };
        let (plain, cleared) = (run(false), run(true));
        let portable = {
            let (mut p, mut g, mut m, mut v) = (start.clone(), grads.clone(), moments.clone(), moments.clone());
            adam_update_portable::<false>(&mut p, &mut g, &mut m, &mut v, c);
            (p, g, m, v)
        };
        assert_eq!(plain, portable, "the vector kernel (if this CPU has one) computes what the portable loop does");
        assert_eq!((&plain.0, &plain.2, &plain.3), (&cleared.0, &cleared.2, &cleared.3));
        assert_eq!(plain.1, grads, "the plain step leaves the gradient");
        assert!(cleared.1.iter().all(|&g| g == 0.0), "the clearing step zeroes it");
        for i in 0..N {
            let untouched = grads[i] == 0.0;
            assert_eq!(plain.0[i] == start[i], untouched, "entry {i}");
            assert_eq!(plain.2[i] == moments[i], untouched, "entry {i}");
        }
    }

    #[test]
    fn samples_lie_in_the_bounds_near_the_wall_as_asked_with_interpolated_targets() {
        let volume = neural_field::sdf_volume::testing::sphere(24, 0.002, 0.015);
        let sampler = Sampler {
            volume: &volume,
            near_wall: volume.voxels_between(-0.001, 0.004, true),
            band_fraction: 0.75,
            inverse_scale: 50.0,
            gradient_scale: Some(0.1),
            gradient_fraction: 0.25,
        };
        let mut hard = HardVoxels::new(volume.band_voxels(0.004));
        let mut wrong = volume.clone();
        let worst = hard.band[hard.band.len() / 2];
        wrong.data[worst as usize] += 0.003;
        hard.remeasure(&GridField::new(wrong), &volume, hard.band.len());
        let n = 4000;
        let (mut picks, mut samples) =
            (vec![Pick::Uniform; n], vec![Sample { u: [0.0; 3], target: 0.0, gradient: None }; n]);
        sampler.draw(&mut ChaCha8Rng::seed_from_u64(4), Some((&hard, 0.2)), &mut picks, &mut samples);
        let max = volume.dims.map(|d| (d - 1) as f64);
        let (mut near, mut at_worst, mut with_gradient) = (0, 0, 0);
        for s in &samples {
            assert!(s.u.iter().all(|u| (0.0..=1.0).contains(u)), "{:?}", s.u);
            let ijk = [0, 1, 2].map(|a| s.u[a] * max[a]);
            let (d, _) = volume.trilinear(ijk);
            assert!((s.target as f64 - d * 50.0).abs() < 1e-5, "target {} for distance {d}", s.target);
            if let Some(g) = s.gradient {
                let reference = volume.interpolated_gradient(ijk);
                assert!((0..3).all(|a| (g[a] as f64 - reference[a] * 0.1).abs() < 1e-5));
                with_gradient += 1;
            }
            near += usize::from((-0.003..=0.006).contains(&d));
            let w = volume.voxel_of(worst as usize);
            at_worst += usize::from((0..3).all(|a| (ijk[a] - w[a] as f64).abs() <= 0.5));
        }
        // A fifth around the one wrong voxel and three quarters of the rest near the
        // wall (3200 of 4000), and the uniform samples that fall near it by chance.
        assert!((700..900).contains(&at_worst), "{at_worst} of {n} around the wrong voxel");
        assert!(near > 3200, "{near} of {n} near the wall");
        assert!((850..1150).contains(&with_gradient), "{with_gradient} of {n} carry the gradient");
        let mut again = samples.clone();
        sampler.draw(&mut ChaCha8Rng::seed_from_u64(4), Some((&hard, 0.2)), &mut picks, &mut again);
        assert!(samples.iter().zip(&again).all(|(a, b)| a.u == b.u && a.target == b.target), "the same seed");
    }

    #[test]
    fn the_hard_voxel_pool_keeps_the_worst_voxels_and_draws_by_squared_error() {
        let truth = neural_field::sdf_volume::testing::sphere(20, 0.002, 0.015);
        let band = truth.band_voxels(0.004);
        // A field exact everywhere but at two band voxels, wrong by 1 mm and 2 mm.
        let (one, two) = (band[band.len() / 3], band[2 * band.len() / 3]);
        let mut wrong = truth.clone();
        wrong.data[one as usize] += 0.001;
        wrong.data[two as usize] -= 0.002;
        let field = GridField::new(wrong);
        let mut hard = HardVoxels::new(band.clone());
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        assert_eq!(hard.draw(&mut rng), None, "nothing is drawn before anything is measured");
        // Two slices cover the band; the pool keeps what the first found.
        hard.remeasure(&field, &truth, band.len() / 2 + 1);
        hard.remeasure(&field, &truth, band.len() / 2 + 1);
        assert!(hard.pool.len() <= hard.capacity);
        let found: Vec<u32> = hard.pool.iter().filter(|p| p.1 > 0.0).map(|p| p.0).collect();
        assert_eq!(found.len(), 2, "{found:?}");
        assert!(found.contains(&one) && found.contains(&two));
        let draws: Vec<u32> = (0..2000).map(|_| hard.draw(&mut rng).unwrap()).collect();
        assert!(draws.iter().all(|&d| d == one || d == two), "only voxels with an error are drawn");
        let of_two = draws.iter().filter(|&&d| d == two).count();
        // Squared errors 4:1, so about 1600 of 2000.
        assert!((1500..1700).contains(&of_two), "{of_two} of 2000 draws hit the 2 mm voxel");
    }
}

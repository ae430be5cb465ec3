//! The stochastic distance transform (Öfverstedt, Lindblad and Sladoje), the option the
//! source method uses for noisy masks: the expected distance to a random subset of each
//! class, where every voxel of the class is kept with probability `keep_probability`,
//! estimated by averaging exact transforms over seeded random realisations.
//!
//! Why it helps: an isolated mis-labelled voxel is dropped in a fraction
//! `1 - keep_probability` of the realisations, so it pulls the averaged distance down
//! far less than it pulls down the plain transform, while a real wall (many voxels)
//! is present in almost every realisation.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::{check, distance_to_outside, Dims, EdtError, Metric};

/// Settings of the stochastic transform.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StochasticParams {
    /// Number of random realisations averaged; the estimate's noise falls as 1/sqrt.
    pub realisations: usize,
    /// Probability in (0, 1] that a voxel is kept in a realisation.
    pub keep_probability: f64,
    /// Seed of the realisations: equal seeds give identical results.
    pub seed: u64,
}

impl Default for StochasticParams {
    fn default() -> Self {
        Self { realisations: 16, keep_probability: 0.5, seed: 0x5d7 }
    }
}

/// Signed stochastic distance: positive in `inside` voxels (mean distance to the kept
/// outside voxels), negative elsewhere, in the units of `spacing`.
pub fn stochastic_signed_distance(
    inside: &[bool],
    dims: Dims,
    spacing: [f64; 3],
    metric: Metric,
    params: StochasticParams,
) -> Result<Vec<f32>, EdtError> {
    check(inside.len(), dims, spacing)?;
    let realisations = params.realisations.max(1);
    let p = params.keep_probability.clamp(f64::MIN_POSITIVE, 1.0);
    let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
    let mut sum = vec![0f64; inside.len()];
    let mut kept = vec![false; inside.len()];
    for _ in 0..realisations {
        for class in [false, true] {
            // `kept` is "not a kept voxel of `class`", so the distance to outside is the
            // distance to the kept voxels of `class`.
            for (k, &m) in kept.iter_mut().zip(inside) {
                *k = !(m == class && rng.random_bool(p));
            }
            let d = distance_to_outside(&kept, dims, spacing, metric)?;
            for ((s, &m), &di) in sum.iter_mut().zip(inside).zip(&d) {
                // Accumulate into voxels of the other class only.
                if m != class {
                    *s += di as f64;
                }
            }
        }
    }
    Ok(sum
        .iter()
        .zip(inside)
        .map(|(&s, &m)| {
            let mean = (s / realisations as f64) as f32;
            if m {
                mean
            } else {
                -mean
            }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::signed_distance;

    /// An air box in tissue, plus isolated tissue specks inside the air.
    fn noisy_cavity() -> (Vec<bool>, Vec<bool>, Dims) {
        let dims = [40, 40, 20];
        let mut clean = vec![false; 40 * 40 * 20];
        for z in 2..18 {
            for y in 4..36 {
                for x in 4..36 {
                    clean[x + 40 * (y + 40 * z)] = true;
                }
            }
        }
        let mut noisy = clean.clone();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for (n, &c) in noisy.iter_mut().zip(&clean) {
            if c && rng.random_bool(0.01) {
                *n = false;
            }
        }
        (clean, noisy, dims)
    }

    #[test]
    fn stochastic_transform_is_robust_to_isolated_noise() {
        let (clean, noisy, dims) = noisy_cavity();
        let spacing = [1.0; 3];
        let truth = signed_distance(&clean, dims, spacing, Metric::Boundary).unwrap();
        let plain = signed_distance(&noisy, dims, spacing, Metric::Boundary).unwrap();
        let params = StochasticParams { realisations: 24, keep_probability: 0.1, seed: 3 };
        let robust = stochastic_signed_distance(&noisy, dims, spacing, Metric::Boundary, params).unwrap();
        // Mean error against the clean mask's distance, over the voxels that are air in
        // both masks (where the guidance acts).
        let error = |d: &[f32]| {
            let (sum, n) = d
                .iter()
                .zip(&truth)
                .zip(noisy.iter().zip(&clean))
                .filter(|(_, (&a, &b))| a && b)
                .fold((0.0, 0), |(s, n), ((&v, &t), _)| (s + (v - t).abs() as f64, n + 1));
            sum / n as f64
        };
        let (plain_error, robust_error) = (error(&plain), error(&robust));
        assert!(robust_error < 0.5 * plain_error, "stochastic {robust_error} vs plain {plain_error}");
    }

    #[test]
    fn equal_seeds_give_identical_results() {
        let (_, noisy, dims) = noisy_cavity();
        let params = StochasticParams { realisations: 3, ..Default::default() };
        let a = stochastic_signed_distance(&noisy, dims, [1.0; 3], Metric::Boundary, params).unwrap();
        let b = stochastic_signed_distance(&noisy, dims, [1.0; 3], Metric::Boundary, params).unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn keeping_every_voxel_is_the_exact_transform() {
        let (_, noisy, dims) = noisy_cavity();
        let params = StochasticParams { realisations: 2, keep_probability: 1.0, seed: 1 };
        let s = stochastic_signed_distance(&noisy, dims, [1.0, 2.0, 0.5], Metric::Boundary, params).unwrap();
        let e = signed_distance(&noisy, dims, [1.0, 2.0, 0.5], Metric::Boundary).unwrap();
        for (a, b) in s.iter().zip(&e) {
            assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "{a} vs {b}");
        }
    }
}

//! The default head (32 inputs, 16 hidden units, one output) for the query, in AVX2 and
//! FMA intrinsics. The same passes as [`Mlp::eval_one_hidden_by_input`], whose loops the
//! compiler turned into 4-lane and scalar code inside the query (430 instructions a
//! point, counted with callgrind): here every multiply-add is one 8-lane instruction.

use std::arch::x86_64::*;

use super::Mlp;

impl Mlp {
    /// [`Mlp::eval_one_hidden_by_input`] for `I = 32, H = 16`: the output, and d output /
    /// d input into `d_input`. The forward pass keeps four partial sums over interleaved
    /// inputs and the backward pass two over alternate hidden units, as that function
    /// does, with fused multiply-adds.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    pub(crate) fn eval_32_16_avx2(
        &self,
        w1_by_input: &[[f32; 16]; 32],
        input: &[f32; 32],
        d_input: &mut [f32; 32],
    ) -> f32 {
        let (w1, b1, w2, b2) = self.one_hidden_parts::<32, 16>();
        // SAFETY (every load and store below): each reads or writes 8 floats inside an
        // array or slice of at least that length at that offset.
        let load = |v: &[f32], at: usize| unsafe { _mm256_loadu_ps(v[at..at + 8].as_ptr()) };
        let zero = _mm256_setzero_ps();
        // Named accumulators and fixed steps, so they stay in registers.
        let (mut lo0, mut lo1, mut lo2, mut lo3) = (load(b1, 0), zero, zero, zero);
        let (mut hi0, mut hi1, mut hi2, mut hi3) = (load(b1, 8), zero, zero, zero);
        for (columns, x) in w1_by_input.chunks_exact(4).zip(input.chunks_exact(4)) {
            let x0 = _mm256_broadcast_ss(&x[0]);
            lo0 = _mm256_fmadd_ps(x0, load(&columns[0], 0), lo0);
            hi0 = _mm256_fmadd_ps(x0, load(&columns[0], 8), hi0);
            let x1 = _mm256_broadcast_ss(&x[1]);
            lo1 = _mm256_fmadd_ps(x1, load(&columns[1], 0), lo1);
            hi1 = _mm256_fmadd_ps(x1, load(&columns[1], 8), hi1);
            let x2 = _mm256_broadcast_ss(&x[2]);
            lo2 = _mm256_fmadd_ps(x2, load(&columns[2], 0), lo2);
            hi2 = _mm256_fmadd_ps(x2, load(&columns[2], 8), hi2);
            let x3 = _mm256_broadcast_ss(&x[3]);
            lo3 = _mm256_fmadd_ps(x3, load(&columns[3], 0), lo3);
            hi3 = _mm256_fmadd_ps(x3, load(&columns[3], 8), hi3);
        }
        let (lo, hi) = ([lo0, lo1, lo2, lo3], [hi0, hi1, hi2, hi3]);
        let sum = |p: [__m256; 4]| _mm256_add_ps(_mm256_add_ps(p[0], p[1]), _mm256_add_ps(p[2], p[3]));
        let z = [sum(lo), sum(hi)];
        let c = self.smoothing;
        let (mut terms, mut g) = ([_mm256_setzero_ps(); 2], [_mm256_setzero_ps(); 2]);
        for h in 0..2 {
            let w = load(w2, 8 * h);
            let (a, slope) = if c == 0.0 {
                let on = _mm256_cmp_ps::<_CMP_GT_OQ>(z[h], _mm256_setzero_ps());
                (_mm256_and_ps(z[h], on), _mm256_and_ps(_mm256_set1_ps(1.0), on))
            } else {
                // `activate`: slope = clamp(z + c, 0, 2c) / 2c, a = c slope^2 + max(z - c, 0).
                let cv = _mm256_set1_ps(c);
                let held =
                    _mm256_min_ps(_mm256_max_ps(_mm256_add_ps(z[h], cv), _mm256_setzero_ps()), _mm256_set1_ps(2.0 * c));
                let slope = _mm256_mul_ps(held, _mm256_set1_ps(0.5 / c));
                let above = _mm256_max_ps(_mm256_sub_ps(z[h], cv), _mm256_setzero_ps());
                (_mm256_add_ps(_mm256_mul_ps(_mm256_mul_ps(cv, slope), slope), above), slope)
            };
            terms[h] = _mm256_mul_ps(w, a);
            g[h] = _mm256_mul_ps(w, slope);
        }
        let mut slopes = [0f32; 16];
        // SAFETY: `slopes` is 16 floats.
        unsafe {
            _mm256_storeu_ps(slopes.as_mut_ptr(), g[0]);
            _mm256_storeu_ps(slopes.as_mut_ptr().add(8), g[1]);
        }
        // d input = W1' g, row by hidden unit, in two partial sums (even and odd units).
        let (mut even0, mut even1, mut even2, mut even3) = (zero, zero, zero, zero);
        let (mut odd0, mut odd1, mut odd2, mut odd3) = (zero, zero, zero, zero);
        for (rows, s) in w1.chunks_exact(64).zip(slopes.chunks_exact(2)) {
            let s0 = _mm256_broadcast_ss(&s[0]);
            even0 = _mm256_fmadd_ps(s0, load(rows, 0), even0);
            even1 = _mm256_fmadd_ps(s0, load(rows, 8), even1);
            even2 = _mm256_fmadd_ps(s0, load(rows, 16), even2);
            even3 = _mm256_fmadd_ps(s0, load(rows, 24), even3);
            let s1 = _mm256_broadcast_ss(&s[1]);
            odd0 = _mm256_fmadd_ps(s1, load(rows, 32), odd0);
            odd1 = _mm256_fmadd_ps(s1, load(rows, 40), odd1);
            odd2 = _mm256_fmadd_ps(s1, load(rows, 48), odd2);
            odd3 = _mm256_fmadd_ps(s1, load(rows, 56), odd3);
        }
        let (even, odd) = ([even0, even1, even2, even3], [odd0, odd1, odd2, odd3]);
        for q in 0..4 {
            // SAFETY: `d_input` is 32 floats.
            unsafe { _mm256_storeu_ps(d_input.as_mut_ptr().add(8 * q), _mm256_add_ps(even[q], odd[q])) };
        }
        b2 + horizontal_sum(_mm256_add_ps(terms[0], terms[1]))
    }
}

/// The sum of the 8 lanes of `v`.
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(crate) fn horizontal_sum(v: __m256) -> f32 {
    let quad = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
    let pair = _mm_add_ps(quad, _mm_movehl_ps(quad, quad));
    _mm_cvtss_f32(_mm_add_ss(pair, _mm_movehdup_ps(pair)))
}

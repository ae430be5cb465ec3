//! The query's quadratic B-spline levels at 4 features a vertex, written in AVX2 and
//! FMA intrinsics: the default field's 8 levels are all of this shape, and the portable
//! code (the stencil one axis at a time in scalar f64, the sums in 4-lane vectors with
//! separate multiplies and adds and a bounds check a row) took 12.9 of the 19 us of a
//! 32-point query. Here the stencil is one set of vector operations for the three axes,
//! every level's stencil is worked out before any rows are gathered, and each row is
//! loaded once into both halves of a register so value and derivative share a
//! multiply-add; the encoding of 32 points takes 7 us. With the batch query's groups of
//! four points and the AVX2 head (`FastField::query_bspline4_avx2`) the 32-point CThead
//! query takes 9.2 to 9.6 instead of 18.8 us (the bench's query loop, alternated). No
//! crate offers this kernel (see `encoding`).
//!
//! Training's backward pass into the same levels is here too
//! ([`Encoding::backward_bspline4_avx2`]): the same stencil, then each of the 27 rows
//! gains its weight times d loss / d features (and, with the gradient term, its
//! weight's derivative along `r` times the head's d y / d features) in one or two
//! 4-lane multiply-adds, where the portable pass worked the stencil out in scalar f64
//! one axis at a time.

use std::arch::x86_64::*;
use std::mem::MaybeUninit;

use super::{Encoding, Level, MAX_FEATURES, MAX_LEVELS};

/// A level's stencil for one point, ready for the gather: the first vertex along each
/// axis, and per vertex and axis the weight and its derivative by u.
#[derive(Clone, Copy)]
struct Prepared {
    base: [u32; 3],
    /// `[vertex][axis]`, the fourth lane unused.
    w: [[f32; 4]; 3],
    dw: [[f32; 4]; 3],
}

/// Every level's stencil for one point, from [`Encoding::prepare_bspline4_avx2`].
pub(crate) struct PreparedPoint {
    /// How many of `levels` are written.
    count: usize,
    levels: [MaybeUninit<Prepared>; MAX_LEVELS],
}

impl PreparedPoint {
    pub(crate) fn new() -> Self {
        Self { count: 0, levels: [const { MaybeUninit::uninit() }; MAX_LEVELS] }
    }
}

impl Encoding {
    /// Features and their derivatives by axis of every level of `u`, for an encoding
    /// whose levels are all B-splines of 4 features (see [`Encoding::all_bspline4`]).
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn encode_bspline4_avx2(
        &self,
        u: [f64; 3],
        features: &mut [f32],
        by_axis: &mut [[f32; MAX_FEATURES]; 3],
    ) {
        let mut prepared = PreparedPoint::new();
        self.prepare_bspline4_avx2(u, &mut prepared);
        self.gather_bspline4_avx2(&prepared, features, by_axis);
    }

    /// The first half of [`Encoding::encode_bspline4_avx2`]: every level's stencil of
    /// `u`. Separated from the gather because each stencil is a chain of dependent
    /// conversions from `u` to the row addresses; worked out ahead (for every level of
    /// a point, or for several points), the chains overlap instead of each gather
    /// waiting on its own.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    pub(crate) fn prepare_bspline4_avx2(&self, u: [f64; 3], out: &mut PreparedPoint) {
        debug_assert!(self.all_bspline4());
        for (p, level) in out.levels.iter_mut().zip(&self.levels) {
            p.write(level.prepare_avx2(u));
        }
        out.count = self.levels.len();
    }

    /// The second half: this encoding's features of the point `prepared` holds, and
    /// their derivatives by axis.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    pub(crate) fn gather_bspline4_avx2(
        &self,
        prepared: &PreparedPoint,
        features: &mut [f32],
        by_axis: &mut [[f32; MAX_FEATURES]; 3],
    ) {
        assert_eq!(prepared.count, self.levels.len(), "a point prepared for this encoding");
        // SAFETY: the first `count` were written by `prepare_bspline4_avx2`.
        let stencils =
            unsafe { std::slice::from_raw_parts(prepared.levels.as_ptr().cast::<Prepared>(), prepared.count) };
        for (l, (level, p)) in self.levels.iter().zip(stencils).enumerate() {
            let table = &self.params[level.offset..level.offset + level.entries as usize * 4];
            level.gather_avx2(table, p, l, features, by_axis);
        }
    }

    /// [`Encoding::backward_in`] (and with `GRADIENT`, [`Encoding::backward_with_gradient_in`])
    /// of `levels` into `region`, for an encoding of 4-feature B-spline levels (see
    /// [`Encoding::all_bspline4`]).
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn backward_bspline4_avx2<const GRADIENT: bool>(
        &self,
        levels: std::ops::Range<usize>,
        u: [f64; 3],
        d_features: &[f32],
        dy_dfeatures: &[f32],
        r: [f32; 3],
        region: &mut [f32],
    ) {
        debug_assert!(self.all_bspline4());
        for (l, level, table) in self.level_tables(levels, region, 4) {
            let df: &[f32; 4] = d_features[l * 4..l * 4 + 4].try_into().expect("4 features a level");
            let p: &[f32; 4] = if GRADIENT {
                dy_dfeatures[l * 4..l * 4 + 4].try_into().expect("4 features a level")
            } else {
                &[0.0; 4]
            };
            level.scatter_avx2::<GRADIENT>(table, &level.prepare_avx2(u), df, p, r);
        }
    }

    /// Whether every level is a B-spline level of 4 features a vertex, the shape
    /// [`Encoding::encode_bspline4_avx2`] takes.
    pub(crate) fn all_bspline4(&self) -> bool {
        self.config.features_per_level == 4 && self.levels.len() <= MAX_LEVELS && self.levels.iter().all(|l| l.bspline)
    }
}

impl Level {
    /// [`Level::stencil`] for the three axes at once, in the same operations and order,
    /// so the weights are the same to the bit; derivatives are by u (times the span).
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    fn prepare_avx2(&self, u: [f64; 3]) -> Prepared {
        let span = _mm_setr_epi32(self.span[0] as i32, self.span[1] as i32, self.span[2] as i32, 0);
        let last = _mm_setr_epi32(self.cells[0] as i32 - 2, self.cells[1] as i32 - 2, self.cells[2] as i32 - 2, 0);
        let n = _mm256_cvtepi32_pd(last);
        let scaled = _mm256_mul_pd(_mm256_setr_pd(u[0], u[1], u[2], 0.0), _mm256_cvtepi32_pd(span));
        let x = _mm256_add_pd(scaled, _mm256_set1_pd(self.shift));
        let x = _mm256_add_pd(_mm256_min_pd(_mm256_max_pd(x, _mm256_setzero_pd()), n), _mm256_set1_pd(0.5));
        let m = _mm256_min_pd(_mm256_floor_pd(x), n);
        let t = _mm256_cvtpd_ps(_mm256_sub_pd(x, m));
        let mut base = [0i32; 4];
        // SAFETY: `base` is 4 integers.
        unsafe { _mm_storeu_si128(base.as_mut_ptr().cast(), _mm256_cvttpd_epi32(m)) };
        let (one, half) = (_mm_set1_ps(1.0), _mm_set1_ps(0.5));
        let one_minus_t = _mm_sub_ps(one, t);
        let t_minus_half = _mm_sub_ps(t, half);
        let weights = [
            _mm_mul_ps(_mm_mul_ps(half, one_minus_t), one_minus_t),
            _mm_sub_ps(_mm_set1_ps(0.75), _mm_mul_ps(t_minus_half, t_minus_half)),
            _mm_mul_ps(_mm_mul_ps(half, t), t),
        ];
        let slopes = [_mm_sub_ps(t, one), _mm_sub_ps(one, _mm_mul_ps(_mm_set1_ps(2.0), t)), t];
        let spans = _mm_cvtepi32_ps(span);
        let mut p =
            Prepared { base: [base[0] as u32, base[1] as u32, base[2] as u32], w: [[0.0; 4]; 3], dw: [[0.0; 4]; 3] };
        for i in 0..3 {
            // SAFETY: each row is 4 floats.
            unsafe {
                _mm_storeu_ps(p.w[i].as_mut_ptr(), weights[i]);
                _mm_storeu_ps(p.dw[i].as_mut_ptr(), _mm_mul_ps(slopes[i], spans));
            }
        }
        p
    }

    /// The backward pass of one level from the prepared stencil `p`: each vertex row
    /// gains `w * df`, and with `GRADIENT` also `(r . d w / d u) * dy`, as the portable
    /// pass adds them (the weights' products in the same order).
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    fn scatter_avx2<const GRADIENT: bool>(
        &self,
        table: &mut [f32],
        p: &Prepared,
        df: &[f32; 4],
        dy: &[f32; 4],
        r: [f32; 3],
    ) {
        let Prepared { base, w, dw } = p;
        // Every row is inside the table, as in `gather_avx2`.
        assert!(table.len() >= self.entries as usize * 4, "a level's table holds 4 features a vertex");
        if self.dense {
            let last = self.row_of(base[0] + 2, base[1] + 2, base[2] + 2);
            assert!(last < self.entries as usize, "the stencil stays inside the dense table");
        }
        // SAFETY: 4 floats each.
        let (df, dy) = unsafe { (_mm_loadu_ps(df.as_ptr()), _mm_loadu_ps(dy.as_ptr())) };
        let rows = table.as_mut_ptr();
        // SAFETY: every row is below `entries` (checked above), so its 4 floats are in `table`.
        let add = |row: usize, weight: f32, k: f32| unsafe {
            let at = rows.add(row * 4);
            let mut v = _mm_fmadd_ps(_mm_set1_ps(weight), df, _mm_loadu_ps(at));
            if GRADIENT {
                v = _mm_fmadd_ps(_mm_set1_ps(k), dy, v);
            }
            _mm_storeu_ps(at, v);
        };
        let (nx, nxy) = (self.cells[0] as usize + 1, (self.cells[0] as usize + 1) * (self.cells[1] as usize + 1));
        let first = base[0] as usize + nx * base[1] as usize + nxy * base[2] as usize;
        let mask = self.entries - 1;
        let x = [base[0], base[0] + 1, base[0] + 2];
        for k in 0..3 {
            let hz = (base[2] + k as u32).wrapping_mul(805_459_861);
            for j in 0..3 {
                let rows = if self.dense {
                    let r = first + j * nx + k * nxy;
                    [r, r + 1, r + 2]
                } else {
                    let h = (base[1] + j as u32).wrapping_mul(2_654_435_761) ^ hz;
                    x.map(|x| ((x ^ h) & mask) as usize)
                };
                for (i, row) in rows.into_iter().enumerate() {
                    let weight = w[i][0] * w[j][1] * w[k][2];
                    let k = if GRADIENT {
                        r[0] * (dw[i][0] * w[j][1] * w[k][2])
                            + r[1] * (w[i][0] * dw[j][1] * w[k][2])
                            + r[2] * (w[i][0] * w[j][1] * dw[k][2])
                    } else {
                        0.0
                    };
                    add(row, weight, k);
                }
            }
        }
    }

    /// What [`Level::encode_bspline`] computes for `F = 4` with the Jacobian, from the
    /// prepared stencil `p`: this level's (`l`) features into `features[4l..4l + 4]` and
    /// their derivatives by axis into `by_axis`. Each vertex row is loaded into both
    /// halves of a 256-bit register, so value and x-derivative take one multiply-add a
    /// row; the sums along y and z pair value and derivative the same way.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    fn gather_avx2(
        &self,
        table: &[f32],
        p: &Prepared,
        l: usize,
        features: &mut [f32],
        by_axis: &mut [[f32; MAX_FEATURES]; 3],
    ) {
        let Prepared { base, w, dw } = p;
        // Every row the stencil reads is inside the table: a dense level's stencil ends
        // at most at vertex `cells` along each axis (the stencil's first vertex is at
        // most `cells - 2`), and a hashed row is masked by `entries - 1`.
        assert!(table.len() >= self.entries as usize * 4, "a level's table holds 4 features a vertex");
        if self.dense {
            let last = self.row_of(base[0] + 2, base[1] + 2, base[2] + 2);
            assert!(last < self.entries as usize, "the stencil stays inside the dense table");
        }
        let pair = |a: &f32, b: &f32| _mm256_setr_m128(_mm_broadcast_ss(a), _mm_broadcast_ss(b));
        let wx = [pair(&w[0][0], &dw[0][0]), pair(&w[1][0], &dw[1][0]), pair(&w[2][0], &dw[2][0])];
        let rows = table.as_ptr();
        // SAFETY: every row is below `entries` (checked above), so its 4 floats are in `table`.
        let load = |row: usize| unsafe { _mm256_broadcast_ps(&*(rows.add(row * 4) as *const __m128)) };
        let weigh = |r0: usize, r1: usize, r2: usize| {
            let v = _mm256_mul_ps(load(r0), wx[0]);
            let v = _mm256_fmadd_ps(load(r1), wx[1], v);
            _mm256_fmadd_ps(load(r2), wx[2], v)
        };
        // Along x on each of the 9 (y, z) rows: [value | d/dx]. The rows' indices are
        // worked out once per (y, z): a dense level's three x-neighbours are consecutive
        // rows, a hashed level's share the (y, z) part of the hash. Each row is folded
        // into its z plane's sums along y at once, and each plane into the sums along z,
        // so the partial sums stay in registers.
        let wy = [0, 1, 2].map(|j| _mm256_broadcast_ss(&w[j][1]));
        let dwy = [0, 1, 2].map(|j| _mm256_broadcast_ss(&dw[j][1]));
        let mut value_dx = _mm256_setzero_ps();
        let mut dy_dz = _mm256_setzero_ps();
        let (nx, nxy) = (self.cells[0] as usize + 1, (self.cells[0] as usize + 1) * (self.cells[1] as usize + 1));
        let first = base[0] as usize + nx * base[1] as usize + nxy * base[2] as usize;
        let mask = self.entries - 1;
        let hy = [0, 1, 2].map(|j| (base[1] + j).wrapping_mul(2_654_435_761));
        let x = [base[0], base[0] + 1, base[0] + 2];
        for k in 0..3 {
            // [value | d/dx] and [d/dy | unused] of this z plane.
            let mut plane = _mm256_setzero_ps();
            let mut plane_dy = _mm256_setzero_ps();
            let hz = (base[2] + k as u32).wrapping_mul(805_459_861);
            for j in 0..3 {
                let row = if self.dense {
                    let r = first + j * nx + k * nxy;
                    weigh(r, r + 1, r + 2)
                } else {
                    let h = hy[j] ^ hz;
                    weigh(((x[0] ^ h) & mask) as usize, ((x[1] ^ h) & mask) as usize, ((x[2] ^ h) & mask) as usize)
                };
                plane = _mm256_fmadd_ps(row, wy[j], plane);
                plane_dy = _mm256_fmadd_ps(row, dwy[j], plane_dy);
            }
            // Along z: [value | d/dx] from the plane, [d/dy | d/dz] from the lower halves
            // of its y-derivative and its value.
            value_dx = _mm256_fmadd_ps(plane, _mm256_broadcast_ss(&w[k][2]), value_dx);
            dy_dz = _mm256_fmadd_ps(_mm256_permute2f128_ps::<0x20>(plane_dy, plane), pair(&w[k][2], &dw[k][2]), dy_dz);
        }
        let store = |out: &mut [f32], v: __m128| {
            let out: &mut [f32; 4] = (&mut out[l * 4..l * 4 + 4]).try_into().expect("4 features a level");
            // SAFETY: `out` is 4 floats.
            unsafe { _mm_storeu_ps(out.as_mut_ptr(), v) }
        };
        store(features, _mm256_castps256_ps128(value_dx));
        store(&mut by_axis[0], _mm256_extractf128_ps::<1>(value_dx));
        store(&mut by_axis[1], _mm256_castps256_ps128(dy_dz));
        store(&mut by_axis[2], _mm256_extractf128_ps::<1>(dy_dz));
    }
}

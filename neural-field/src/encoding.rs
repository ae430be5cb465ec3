//! The multiresolution feature-grid encoding of the fast model: `L` levels of feature
//! vectors on the vertices of regular grids from coarse to fine, trilinearly
//! interpolated. A level whose vertices fit its table is stored densely (every vertex
//! its own entry); finer levels share a table of `2^log2_table_size` entries through a
//! spatial hash (Instant-NGP's). Cells are cubes in metres, so anisotropic scans get
//! the same resolution along every axis.
//!
//! Hand-written: no Rust tensor crate has a hash-grid encoding, and expressing the
//! gather of 8 corners x L levels as generic tensor ops costs more than the whole
//! query budget (the issue measured >= 1.6 ms per 32-point query in burn and candle
//! for a plain MLP). Here a point's encoding and its Jacobian are a few hundred
//! multiply-adds on data that stays in cache.

use crate::{invalid, InvalidSetting};
use std::ops::Range;

#[cfg(target_arch = "x86_64")]
mod bspline_avx2;
#[cfg(target_arch = "x86_64")]
pub(crate) use bspline_avx2::PreparedPoint;

/// Shape of the encoding.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EncodingConfig {
    /// Number of resolution levels (1..=32).
    pub levels: usize,
    /// Features stored per vertex and level (1..=8).
    pub features_per_level: usize,
    /// Entries per level table are at most `2^log2_table_size` (10..=24).
    pub log2_table_size: u32,
    /// Edge of a cell of the coarsest level, metres.
    pub coarsest_cell_m: f64,
    /// Edge of a cell of the finest level, metres.
    pub finest_cell_m: f64,
    /// Every level's vertices are shifted by this fraction of its cell (0..1) against
    /// the bounds' corner. With 0 the finest level's vertices can fall exactly on the
    /// voxel centres, where a trilinear gradient is one-sided; 0.5 puts them between
    /// voxels, so the gradient at a voxel is a centred difference.
    pub vertex_offset_cells: f64,
    /// Bits per stored table entry: 32 (f32) or 16 (IEEE half precision, for twice the
    /// entries in the same artifact size). Training works in f32 and rounds the tables
    /// to this precision when it ends, so the model evaluated is the model stored.
    pub table_bits: u32,
    /// The finest this many levels interpolate with quadratic B-spline weights (27
    /// vertices a point) instead of trilinear ones (8): their gradient is continuous
    /// across cell faces, where a trilinear level's jumps, and at a vertex it is not
    /// one-sided. 0 for every level trilinear.
    pub bspline_levels: usize,
}

/// Largest number of encoded features (levels x features per level).
pub const MAX_FEATURES: usize = 64;
/// Most levels an encoding has.
pub const MAX_LEVELS: usize = 32;

impl EncodingConfig {
    pub fn features(&self) -> usize {
        self.levels * self.features_per_level
    }

    pub fn validate(&self) -> Result<(), InvalidSetting> {
        if !(1..=MAX_LEVELS).contains(&self.levels) {
            return Err(invalid("levels", format!("levels must be 1..={MAX_LEVELS}, got {}", self.levels)));
        }
        if !(1..=8).contains(&self.features_per_level) {
            return Err(invalid(
                "features_per_level",
                format!("features per level must be 1..=8, got {}", self.features_per_level),
            ));
        }
        if self.features() > MAX_FEATURES {
            return Err(invalid(
                "levels",
                format!("levels x features per level must be at most {MAX_FEATURES}, got {}", self.features()),
            ));
        }
        if !(10..=24).contains(&self.log2_table_size) {
            return Err(invalid(
                "log2_table_size",
                format!("log2 table size must be 10..=24, got {}", self.log2_table_size),
            ));
        }
        if self.table_bits != 16 && self.table_bits != 32 {
            return Err(invalid(
                "table_bits",
                format!("table entries are stored in 16 or 32 bits, got {}", self.table_bits),
            ));
        }
        if self.bspline_levels > self.levels {
            return Err(invalid(
                "bspline_levels",
                format!("B-spline levels must be at most the {} levels, got {}", self.levels, self.bspline_levels),
            ));
        }
        if !(0.0..1.0).contains(&self.vertex_offset_cells) {
            return Err(invalid(
                "vertex_offset_cells",
                format!("vertex offset must be 0..1 cells, got {}", self.vertex_offset_cells),
            ));
        }
        let ok = |v: f64| v.is_finite() && v > 0.0;
        if !ok(self.coarsest_cell_m) || !ok(self.finest_cell_m) || self.finest_cell_m > self.coarsest_cell_m {
            return Err(invalid(
                "finest_cell_m",
                format!(
                    "cell sizes must be positive with finest <= coarsest, got {} m and {} m",
                    self.finest_cell_m, self.coarsest_cell_m
                ),
            ));
        }
        Ok(())
    }
}

/// One resolution level.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Level {
    /// Cells along each axis of the vertex grid (one more than `span` where the
    /// vertices are offset, so the shifted grid still covers the bounds).
    pub cells: [u32; 3],
    /// Cells per unit of normalised coordinate along each axis.
    pub span: [u32; 3],
    /// Position of the bounds' corner in the vertex grid, cells.
    pub shift: f64,
    /// Table entries (vertices when dense).
    pub entries: u32,
    pub dense: bool,
    /// Quadratic B-spline weights over the 3 x 3 x 3 vertices nearest a point, instead
    /// of trilinear ones over its cell's 8. The vertex grid then has one more vertex
    /// before and after the bounds along each axis (so `cells` is two more), and the
    /// vertex at grid index `i` is centred at position `i - 1`.
    pub bspline: bool,
    /// Offset of the level's first feature in [`Encoding::params`].
    pub offset: usize,
}

/// The encoding's levels and their feature tables.
#[derive(Debug, Clone, PartialEq)]
pub struct Encoding {
    pub config: EncodingConfig,
    pub levels: Vec<Level>,
    /// Every level's table, `entries x features_per_level`, level after level.
    pub params: Vec<f32>,
}

/// The cell of a point on one level: its lower vertex and the position inside it.
#[derive(Clone, Copy)]
struct Cell {
    base: [u32; 3],
    t: [f32; 3],
}

impl Level {
    #[inline(always)]
    fn cell(&self, u: [f64; 3]) -> Cell {
        if self.shift == 0.0 {
            self.cell_shifted::<false>(u)
        } else {
            self.cell_shifted::<true>(u)
        }
    }

    /// [`Level::cell`] with the offset known when compiling: the query's hot loop
    /// (hoisted out of its level loop by [`Encoding::encode_f`]) pays nothing for an
    /// offset it does not use (measured: 0.3 us of a 32-point query).
    #[inline(always)]
    fn cell_shifted<const SHIFTED: bool>(&self, u: [f64; 3]) -> Cell {
        let mut base = [0u32; 3];
        let mut t = [0f32; 3];
        for a in 0..3 {
            let n = self.cells[a];
            let scaled = u[a] * self.span[a] as f64;
            let x = (if SHIFTED { scaled + self.shift } else { scaled }).clamp(0.0, n as f64);
            // x >= 0, so truncation is floor (and avoids a libm call on baseline x86-64).
            let f = (x as u32).min(n - 1);
            base[a] = f;
            t[a] = (x - f as f64) as f32;
        }
        Cell { base, t }
    }

    /// Table row of corner `c` (bit a set: upper vertex along axis a) of `cell`.
    #[inline(always)]
    fn row(&self, cell: &Cell, c: usize) -> usize {
        let i = cell.base[0] + (c & 1) as u32;
        let j = cell.base[1] + ((c >> 1) & 1) as u32;
        let k = cell.base[2] + ((c >> 2) & 1) as u32;
        self.row_of(i, j, k)
    }

    /// Table row of the vertex at grid index (i, j, k).
    #[inline(always)]
    fn row_of(&self, i: u32, j: u32, k: u32) -> usize {
        let row = if self.dense {
            i + (self.cells[0] + 1) * (j + (self.cells[1] + 1) * k)
        } else {
            (i ^ j.wrapping_mul(2_654_435_761) ^ k.wrapping_mul(805_459_861)) & (self.entries - 1)
        };
        row as usize
    }
}

/// The vertices of a point on a B-spline level: the grid index of the first of the 3
/// along each axis, and each axis' 3 weights and their derivatives by the position in
/// cells.
#[derive(Clone, Copy)]
struct Stencil {
    base: [u32; 3],
    w: [[f32; 3]; 3],
    dw: [[f32; 3]; 3],
}

impl Level {
    /// The B-spline stencil of `u`. With x the position in the vertex grid and m the
    /// nearest vertex, t = x - m + 1/2 is in [0, 1), and the uniform quadratic B-spline
    /// gives the vertices m - 1, m, m + 1 the weights (1 - t)^2 / 2, 3/4 - (t - 1/2)^2
    /// and t^2 / 2: they sum to 1, and they and their derivatives (-(1 - t), 1 - 2t, t)
    /// are continuous as x crosses from one nearest vertex to the next.
    #[inline(always)]
    fn stencil(&self, u: [f64; 3]) -> Stencil {
        let mut base = [0u32; 3];
        let mut w = [[0f32; 3]; 3];
        let mut dw = [[0f32; 3]; 3];
        for a in 0..3 {
            // The bounds span `cells - 2` cells, the grid's outer vertices lying outside.
            let n = self.cells[a] - 2;
            let x = (u[a] * self.span[a] as f64 + self.shift).clamp(0.0, n as f64) + 0.5;
            // x > 0, so truncation is floor; m - 1 is at grid index m.
            let m = (x as u32).min(n);
            let t = (x - m as f64) as f32;
            base[a] = m;
            w[a] = [0.5 * (1.0 - t) * (1.0 - t), 0.75 - (t - 0.5) * (t - 0.5), 0.5 * t * t];
            dw[a] = [t - 1.0, 1.0 - 2.0 * t, t];
        }
        Stencil { base, w, dw }
    }

    /// The table rows of the 3 B-spline vertices along x from `base`, at `(j, k)` past
    /// it along y and z.
    #[inline(always)]
    fn row_triple(&self, base: [u32; 3], j: usize, k: usize) -> [usize; 3] {
        let (y, z) = (base[1] + j as u32, base[2] + k as u32);
        // Written out: a closure here is compiled out of line, without AVX2, 27 calls a level.
        [self.row_of(base[0], y, z), self.row_of(base[0] + 1, y, z), self.row_of(base[0] + 2, y, z)]
    }

    /// This B-spline level's features of `u` (level `l`, `F` per vertex, from `table`)
    /// and, with `JACOBIAN`, their derivatives by axis. The 27-vertex sum is factored
    /// like the trilinear one: along x for each of the 9 (y, z) rows, then y, then z,
    /// whole feature rows at a time.
    #[inline(always)]
    fn encode_bspline<const F: usize, const JACOBIAN: bool>(
        &self,
        table: &[f32],
        u: [f64; 3],
        l: usize,
        features: &mut [f32],
        by_axis: &mut [[f32; MAX_FEATURES]; 3],
    ) {
        let Stencil { base, w, dw } = self.stencil(u);
        // Along x: the value and its x-derivative on each (y, z) row.
        let mut vx = [[[0f32; F]; 3]; 3];
        let mut dx = [[[0f32; F]; 3]; 3];
        for k in 0..3 {
            for j in 0..3 {
                let [r0, r1, r2] = self.row_triple(base, j, k);
                let c = [table_row::<F>(table, r0), table_row::<F>(table, r1), table_row::<F>(table, r2)];
                vx[k][j] = weigh_rows(&c, &w[0]);
                if JACOBIAN {
                    dx[k][j] = weigh_rows(&c, &dw[0]);
                }
            }
        }
        // Along y, then z.
        let vy = [weigh_rows(&vx[0], &w[1]), weigh_rows(&vx[1], &w[1]), weigh_rows(&vx[2], &w[1])];
        let value = weigh_rows(&vy, &w[2]);
        features[l * F..l * F + F].copy_from_slice(&value);
        if JACOBIAN {
            let dxy = [weigh_rows(&dx[0], &w[1]), weigh_rows(&dx[1], &w[1]), weigh_rows(&dx[2], &w[1])];
            let dyy = [weigh_rows(&vx[0], &dw[1]), weigh_rows(&vx[1], &dw[1]), weigh_rows(&vx[2], &dw[1])];
            let s = self.span.map(|n| n as f32);
            let d = [weigh_rows(&dxy, &w[2]), weigh_rows(&dyy, &w[2]), weigh_rows(&vy, &dw[2])];
            for (a, d) in d.iter().enumerate() {
                let row: &mut [f32; F] = (&mut by_axis[a][l * F..l * F + F]).try_into().expect("F features per level");
                for (o, v) in row.iter_mut().zip(d) {
                    *o = v * s[a];
                }
            }
        }
    }
}

impl Encoding {
    /// Levels laid out for a box of `extent` metres; features start at zero.
    pub fn new(config: EncodingConfig, extent: [f64; 3]) -> Self {
        let table = 1u64 << config.log2_table_size;
        let mut levels = Vec::with_capacity(config.levels);
        let mut offset = 0;
        for l in 0..config.levels {
            let fraction = if config.levels == 1 { 1.0 } else { l as f64 / (config.levels - 1) as f64 };
            let cell = config.coarsest_cell_m * (config.finest_cell_m / config.coarsest_cell_m).powf(fraction);
            let span = extent.map(|e| ((e / cell).ceil() as u32).max(1));
            let shift = config.vertex_offset_cells;
            let bspline = l + config.bspline_levels >= config.levels;
            let extra = u32::from(shift > 0.0) + if bspline { 2 } else { 0 };
            let cells = span.map(|n| n + extra);
            let vertices: u64 = cells.iter().map(|&c| c as u64 + 1).product();
            let dense = vertices <= table;
            let entries = vertices.min(table) as u32;
            levels.push(Level { cells, span, shift, entries, dense, bspline, offset });
            offset += entries as usize * config.features_per_level;
        }
        Self { config, levels, params: vec![0.0; offset] }
    }

    /// Small uniform features, as Instant-NGP initialises them.
    pub fn initialise(&mut self, rng: &mut impl rand::Rng) {
        for p in &mut self.params {
            *p = rng.random_range(-1e-4..1e-4);
        }
    }

    /// Rounds every table entry to the stored precision ([`EncodingConfig::table_bits`]),
    /// saturating at half precision's largest finite value.
    pub fn round_to_table_precision(&mut self) {
        if self.config.table_bits == 16 {
            let max = half::f16::MAX.to_f32();
            for p in &mut self.params {
                *p = half::f16::from_f32(p.clamp(-max, max)).to_f32();
            }
        }
    }

    /// The table of level `l`, `entries x features_per_level`.
    pub fn level_params(&self, l: usize) -> &[f32] {
        let level = &self.levels[l];
        &self.params[level.offset..level.offset + level.entries as usize * self.config.features_per_level]
    }

    /// Features at normalised coordinates `u` (0..1 per axis of the bounds).
    #[inline]
    pub fn encode(&self, u: [f64; 3], features: &mut [f32]) {
        let mut unused = [[0f32; MAX_FEATURES]; 3];
        match self.config.features_per_level {
            1 => self.encode_f::<1, false>(u, features, &mut unused),
            2 => self.encode_f::<2, false>(u, features, &mut unused),
            4 => self.encode_f::<4, false>(u, features, &mut unused),
            f => self.encode_any::<false>(f, u, features, &mut []),
        }
    }

    /// Features and their Jacobian with respect to `u` (row per feature).
    #[inline(always)]
    pub fn encode_with_jacobian(&self, u: [f64; 3], features: &mut [f32], jacobian: &mut [[f32; 3]]) {
        let n = features.len();
        let mut by_axis = [[0f32; MAX_FEATURES]; 3];
        self.encode_with_jacobian_by_axis(u, features, &mut by_axis);
        for (i, row) in jacobian[..n].iter_mut().enumerate() {
            *row = [by_axis[0][i], by_axis[1][i], by_axis[2][i]];
        }
    }

    /// Features and their Jacobian laid out by axis: `by_axis[a][i]` is d feature i /
    /// d u_a. Each level writes whole rows, and the caller's contraction with d y / d
    /// features is three dot products, so both stay vector operations (the query's
    /// layout; [`Encoding::encode_with_jacobian`] gives a row per feature).
    #[inline(always)]
    pub fn encode_with_jacobian_by_axis(
        &self,
        u: [f64; 3],
        features: &mut [f32],
        by_axis: &mut [[f32; MAX_FEATURES]; 3],
    ) {
        match self.config.features_per_level {
            1 => self.encode_f::<1, true>(u, features, by_axis),
            2 => self.encode_f::<2, true>(u, features, by_axis),
            4 => self.encode_f::<4, true>(u, features, by_axis),
            f => {
                let n = features.len();
                let mut rows = [[0f32; 3]; MAX_FEATURES];
                self.encode_any::<true>(f, u, features, &mut rows[..n]);
                for (i, row) in rows[..n].iter().enumerate() {
                    for a in 0..3 {
                        by_axis[a][i] = row[a];
                    }
                }
            }
        }
    }

    /// The encoding for a fixed number of features per level, so the inner loops unroll.
    /// Trilinear interpolation is factored into lerps along x, then y, then z, which
    /// also yields the three partial derivatives for a few more lerps.
    #[inline(always)]
    fn encode_f<const F: usize, const JACOBIAN: bool>(
        &self,
        u: [f64; 3],
        features: &mut [f32],
        by_axis: &mut [[f32; MAX_FEATURES]; 3],
    ) {
        if self.config.vertex_offset_cells == 0.0 {
            self.encode_levels::<F, JACOBIAN, false>(u, features, by_axis)
        } else {
            self.encode_levels::<F, JACOBIAN, true>(u, features, by_axis)
        }
    }

    #[inline(always)]
    fn encode_levels<const F: usize, const JACOBIAN: bool, const SHIFTED: bool>(
        &self,
        u: [f64; 3],
        features: &mut [f32],
        by_axis: &mut [[f32; MAX_FEATURES]; 3],
    ) {
        // Without the Jacobian too: the AVX2 kernel's features and derivatives together
        // (197 ns a point, the default encoding) cost half of the portable features alone
        // (352 ns), and training encodes every sample that has no gradient term so.
        #[cfg(target_arch = "x86_64")]
        if F == 4
            && self.all_bspline4()
            && std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU has just been seen to support AVX2 and FMA.
            unsafe { self.encode_bspline4_avx2(u, features, by_axis) };
            return;
        }
        for (l, level) in self.levels.iter().enumerate() {
            let table = &self.params[level.offset..level.offset + level.entries as usize * F];
            if level.bspline {
                level.encode_bspline::<F, JACOBIAN>(table, u, l, features, by_axis);
                continue;
            }
            let cell = level.cell_shifted::<SHIFTED>(u);
            let mut c = [[0f32; F]; 8];
            for (k, corner) in c.iter_mut().enumerate() {
                let row = level.row(&cell, k);
                *corner = table[row * F..row * F + F].try_into().expect("F values per row");
            }
            let [tx, ty, tz] = cell.t;
            // Whole rows at a time, so each lerp is one vector operation over F lanes.
            let c00 = lerp_rows(&c[0], &c[1], tx);
            let c10 = lerp_rows(&c[2], &c[3], tx);
            let c01 = lerp_rows(&c[4], &c[5], tx);
            let c11 = lerp_rows(&c[6], &c[7], tx);
            let c0 = lerp_rows(&c00, &c10, ty);
            let c1 = lerp_rows(&c01, &c11, ty);
            let value = lerp_rows(&c0, &c1, tz);
            features[l * F..l * F + F].copy_from_slice(&value);
            if JACOBIAN {
                let e0 = lerp_rows(&sub_rows(&c[1], &c[0]), &sub_rows(&c[3], &c[2]), ty);
                let e1 = lerp_rows(&sub_rows(&c[5], &c[4]), &sub_rows(&c[7], &c[6]), ty);
                let dx = lerp_rows(&e0, &e1, tz);
                let dy = lerp_rows(&sub_rows(&c10, &c00), &sub_rows(&c11, &c01), tz);
                let dz = sub_rows(&c1, &c0);
                let s = level.span.map(|n| n as f32);
                for (a, d) in [dx, dy, dz].iter().enumerate() {
                    let row: &mut [f32; F] =
                        (&mut by_axis[a][l * F..l * F + F]).try_into().expect("F features per level");
                    for (o, v) in row.iter_mut().zip(d) {
                        *o = v * s[a];
                    }
                }
            }
        }
    }

    fn encode_any<const JACOBIAN: bool>(&self, f: usize, u: [f64; 3], features: &mut [f32], jacobian: &mut [[f32; 3]]) {
        for (l, level) in self.levels.iter().enumerate() {
            let table = &self.params[level.offset..level.offset + level.entries as usize * f];
            features[l * f..l * f + f].fill(0.0);
            if JACOBIAN {
                jacobian[l * f..l * f + f].fill([0.0; 3]);
            }
            level.for_each_corner(u, |row, w, dw| {
                for j in 0..f {
                    let v = table[row * f + j];
                    features[l * f + j] += w * v;
                    if JACOBIAN {
                        for a in 0..3 {
                            jacobian[l * f + j][a] += dw[a] * v;
                        }
                    }
                }
            });
        }
    }

    /// Asks the cache for the rows `u` reads of `levels` in `region` (the part of the
    /// parameters, or of a gradient laid out like them, that holds those levels: it
    /// starts at the first one's offset) without waiting for them. Training calls it a
    /// few samples ahead: the fine levels' rows are random in tables of megabytes, so
    /// each is a cache miss, and the gather and the scatter otherwise wait for them one
    /// sample at a time.
    #[inline(always)]
    pub fn prefetch_rows_in(&self, levels: Range<usize>, u: [f64; 3], region: &[f32]) {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
            let f = self.config.features_per_level;
            let base = self.levels.get(levels.start).map_or(0, |l| l.offset);
            for level in self.levels[levels].iter().filter(|level| !level.dense) {
                level.for_each_corner(u, |row, _, _| {
                    let row = &region[level.offset - base + row * f..];
                    // SAFETY: a prefetch is only a hint; it reads and writes nothing, and the
                    // pointer is to a live element anyway.
                    unsafe { _mm_prefetch::<_MM_HINT_T0>(row.as_ptr().cast()) };
                });
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = (levels, u, region);
    }

    /// Adds d loss / d params for one point, given d loss / d features.
    #[inline]
    pub fn backward(&self, u: [f64; 3], d_features: &[f32], d_params: &mut [f32]) {
        self.backward_in(0..self.levels.len(), u, d_features, d_params);
    }

    /// [`Encoding::backward`] for `levels` only, into `region`: the part of the
    /// parameters' gradient that holds those levels (it starts at the first one's
    /// offset; see [`Encoding::partition_levels`]). `d_features` is the whole point's.
    #[inline]
    pub fn backward_in(&self, levels: Range<usize>, u: [f64; 3], d_features: &[f32], region: &mut [f32]) {
        self.backward_impl::<false>(levels, u, Upstream { d_features, dy_dfeatures: &[], r: [0.0; 3] }, region);
    }

    /// [`Encoding::backward`] plus the parameter gradient of a loss on the point's
    /// input gradient: `r[a]` is d loss / d (d y / d u_a) and `dy_dfeatures` the head's
    /// d y / d features. d y / d u_a = `sum_j J[a][j] dy_dfeatures[j]`, and J is linear in
    /// the table entries (through the trilinear weights' derivatives), so each corner
    /// entry gains `(sum_a r[a] dw_a) * dy_dfeatures[j]`.
    pub fn backward_with_gradient(
        &self,
        u: [f64; 3],
        d_features: &[f32],
        dy_dfeatures: &[f32],
        r: [f32; 3],
        d_params: &mut [f32],
    ) {
        self.backward_with_gradient_in(0..self.levels.len(), u, d_features, dy_dfeatures, r, d_params);
    }

    /// [`Encoding::backward_with_gradient`] for `levels` only, into `region` (as
    /// [`Encoding::backward_in`]).
    pub fn backward_with_gradient_in(
        &self,
        levels: Range<usize>,
        u: [f64; 3],
        d_features: &[f32],
        dy_dfeatures: &[f32],
        r: [f32; 3],
        region: &mut [f32],
    ) {
        self.backward_impl::<true>(levels, u, Upstream { d_features, dy_dfeatures, r }, region);
    }

    /// Splits the levels into at most `parts` runs of consecutive levels with about the
    /// same number of parameters each, and their ranges in [`Encoding::params`]: the
    /// training workers scatter into disjoint parts of one gradient, so none needs a
    /// gradient of its own (a copy of every table) to be summed and cleared each step.
    pub fn partition_levels(&self, parts: usize) -> Vec<(Range<usize>, Range<usize>)> {
        let n = self.levels.len();
        let parts = parts.clamp(1, n);
        let end_of =
            |l: usize| self.levels[l].offset + self.levels[l].entries as usize * self.config.features_per_level;
        let mut out = Vec::with_capacity(parts);
        let mut start = 0;
        for p in 0..parts {
            let last = if p + 1 == parts {
                n - 1
            } else {
                // The level whose end is nearest this part's share of the parameters,
                // leaving at least one level for each part after it.
                let share = self.params.len() * (p + 1) / parts;
                (start..n - (parts - p - 1)).min_by_key(|&l| end_of(l).abs_diff(share)).expect("a level is left")
            };
            out.push((start..last + 1, self.levels[start].offset..end_of(last)));
            start = last + 1;
        }
        out
    }

    /// Both backward passes; without `GRADIENT` the gradient term compiles away, so the
    /// plain pass (training's hot loop) pays nothing for it.
    #[inline(always)]
    fn backward_impl<const GRADIENT: bool>(&self, levels: Range<usize>, u: [f64; 3], up: Upstream, region: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        if self.all_bspline4()
            && std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
        {
            let Upstream { d_features, dy_dfeatures, r } = up;
            // SAFETY: the CPU has just been seen to support AVX2 and FMA.
            unsafe { self.backward_bspline4_avx2::<GRADIENT>(levels, u, d_features, dy_dfeatures, r, region) };
            return;
        }
        self.backward_portable::<GRADIENT>(levels, u, up, region);
    }

    #[inline(always)]
    fn backward_portable<const GRADIENT: bool>(
        &self,
        levels: Range<usize>,
        u: [f64; 3],
        up: Upstream,
        region: &mut [f32],
    ) {
        match self.config.features_per_level {
            1 => self.backward_f::<1, GRADIENT>(levels, u, up, region),
            2 => self.backward_f::<2, GRADIENT>(levels, u, up, region),
            4 => self.backward_f::<4, GRADIENT>(levels, u, up, region),
            f => self.backward_any::<GRADIENT>(f, levels, u, up, region),
        }
    }

    /// The backward pass for a fixed number of features per level: each corner's row is
    /// one vector load, add and store. The scatter into the tables is training's largest
    /// cost (random rows, mostly cache misses), and scalar stores, F per row, filled the
    /// store buffer while those misses were outstanding.
    #[inline(always)]
    fn backward_f<const F: usize, const GRADIENT: bool>(
        &self,
        levels: Range<usize>,
        u: [f64; 3],
        Upstream { d_features, dy_dfeatures, r }: Upstream,
        region: &mut [f32],
    ) {
        for (l, level, table) in self.level_tables(levels, region, F) {
            let df: [f32; F] = d_features[l * F..(l + 1) * F].try_into().expect("F features per level");
            let p: [f32; F] = if GRADIENT {
                dy_dfeatures[l * F..(l + 1) * F].try_into().expect("F features per level")
            } else {
                [0.0; F]
            };
            level.for_each_corner(u, |row, w, dw| {
                let entries: &mut [f32; F] = (&mut table[row * F..row * F + F]).try_into().expect("F values per row");
                if GRADIENT {
                    let k = r[0] * dw[0] + r[1] * dw[1] + r[2] * dw[2];
                    for (j, e) in entries.iter_mut().enumerate() {
                        *e += w * df[j] + k * p[j];
                    }
                } else {
                    for (j, e) in entries.iter_mut().enumerate() {
                        *e += w * df[j];
                    }
                }
            });
        }
    }

    fn backward_any<const GRADIENT: bool>(
        &self,
        f: usize,
        levels: Range<usize>,
        u: [f64; 3],
        Upstream { d_features, dy_dfeatures, r }: Upstream,
        region: &mut [f32],
    ) {
        for (l, level, table) in self.level_tables(levels, region, f) {
            let df = &d_features[l * f..(l + 1) * f];
            level.for_each_corner(u, |row, w, dw| {
                let entries = &mut table[row * f..row * f + f];
                if GRADIENT {
                    let k = r[0] * dw[0] + r[1] * dw[1] + r[2] * dw[2];
                    let p = &dy_dfeatures[l * f..(l + 1) * f];
                    for ((g, d), pj) in entries.iter_mut().zip(df).zip(p) {
                        *g += w * d + k * pj;
                    }
                } else {
                    for (g, d) in entries.iter_mut().zip(df) {
                        *g += w * d;
                    }
                }
            });
        }
    }
}

impl Encoding {
    /// The levels of `levels` with their tables' slices of `region` (the part of a
    /// gradient that starts at the first level's offset), `f` values per row.
    #[inline(always)]
    fn level_tables<'r>(
        &'r self,
        levels: Range<usize>,
        region: &'r mut [f32],
        f: usize,
    ) -> impl Iterator<Item = (usize, &'r Level, &'r mut [f32])> + 'r {
        // Levels are laid out one after the other, so each table starts where the last ended.
        let mut rest = region;
        self.levels[levels.clone()].iter().zip(levels).map(move |(level, l)| {
            let (table, tail) = std::mem::take(&mut rest).split_at_mut(level.entries as usize * f);
            rest = tail;
            (l, level, table)
        })
    }
}

impl Level {
    /// Calls `visit(row, weight, d weight / d u)` for the 8 corners of `u`'s cell (the
    /// 27 vertices of its stencil on a B-spline level): the
    /// walk of the backward passes and of the prefetch (what `visit` ignores compiles
    /// away).
    #[inline(always)]
    fn for_each_corner(&self, u: [f64; 3], mut visit: impl FnMut(usize, f32, [f32; 3])) {
        let s = self.span.map(|n| n as f32);
        if self.bspline {
            let Stencil { base, w, dw } = self.stencil(u);
            for k in 0..3 {
                for j in 0..3 {
                    let rows = self.row_triple(base, j, k);
                    for (i, row) in rows.into_iter().enumerate() {
                        let weight = w[0][i] * w[1][j] * w[2][k];
                        let d = [
                            dw[0][i] * w[1][j] * w[2][k] * s[0],
                            w[0][i] * dw[1][j] * w[2][k] * s[1],
                            w[0][i] * w[1][j] * dw[2][k] * s[2],
                        ];
                        visit(row, weight, d);
                    }
                }
            }
            return;
        }
        let cell = self.cell(u);
        let [tx, ty, tz] = cell.t;
        let (wx, wy, wz) = ([1.0 - tx, tx], [1.0 - ty, ty], [1.0 - tz, tz]);
        for c in 0..8 {
            let (x, y, z) = (c & 1, (c >> 1) & 1, c >> 2);
            visit(self.row(&cell, c), wx[x] * wy[y] * wz[z], corner_weight_derivatives(c, (&wx, &wy, &wz), s));
        }
    }
}

/// Row `row` of a table of `F` features per row.
#[inline(always)]
fn table_row<const F: usize>(table: &[f32], row: usize) -> [f32; F] {
    table[row * F..row * F + F].try_into().expect("F values per row")
}

/// `w[0] * rows[0] + w[1] * rows[1] + w[2] * rows[2]`, lane by lane.
#[inline(always)]
fn weigh_rows<const F: usize>(rows: &[[f32; F]; 3], w: &[f32; 3]) -> [f32; F] {
    let mut out = [0f32; F];
    for (j, o) in out.iter_mut().enumerate() {
        *o = w[0] * rows[0][j] + w[1] * rows[1][j] + w[2] * rows[2][j];
    }
    out
}

/// What flows back into the tables from one point: d loss / d features and, for the
/// gradient term, the head's d y / d features and d loss / d (d y / d u) (empty and zero
/// without it).
#[derive(Clone, Copy)]
struct Upstream<'a> {
    d_features: &'a [f32],
    dy_dfeatures: &'a [f32],
    r: [f32; 3],
}

/// d (trilinear weight of corner `c`) / d u_a for the weights `w` along each axis and
/// `span` cells per unit of u (the Jacobian's and the gradient term's shared factor).
#[inline(always)]
fn corner_weight_derivatives(c: usize, (wx, wy, wz): (&[f32; 2], &[f32; 2], &[f32; 2]), span: [f32; 3]) -> [f32; 3] {
    let (x, y, z) = (c & 1, (c >> 1) & 1, c >> 2);
    let sign = |b: usize, n: f32| if b == 1 { n } else { -n };
    [sign(x, span[0]) * wy[y] * wz[z], wx[x] * sign(y, span[1]) * wz[z], wx[x] * wy[y] * sign(z, span[2])]
}

#[inline(always)]
fn lerp_rows<const F: usize>(a: &[f32; F], b: &[f32; F], t: f32) -> [f32; F] {
    let mut out = [0f32; F];
    for (j, o) in out.iter_mut().enumerate() {
        *o = a[j] + (b[j] - a[j]) * t;
    }
    out
}

#[inline(always)]
fn sub_rows<const F: usize>(a: &[f32; F], b: &[f32; F]) -> [f32; F] {
    let mut out = [0f32; F];
    for (j, o) in out.iter_mut().enumerate() {
        *o = a[j] - b[j];
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn config() -> EncodingConfig {
        EncodingConfig {
            levels: 4,
            features_per_level: 2,
            log2_table_size: 10,
            coarsest_cell_m: 0.02,
            finest_cell_m: 0.002,
            vertex_offset_cells: 0.0,
            table_bits: 32,
            bspline_levels: 0,
        }
    }

    #[test]
    fn coarse_levels_are_dense_and_fine_levels_hashed() {
        let e = Encoding::new(config(), [0.1, 0.12, 0.08]);
        assert!(e.levels[0].dense);
        assert_eq!(e.levels[0].cells, [5, 6, 4]);
        assert!(!e.levels[3].dense);
        assert_eq!(e.levels[3].entries, 1024);
        assert_eq!(e.params.len(), e.levels.iter().map(|l| l.entries as usize * 2).sum::<usize>());
    }

    #[test]
    fn the_jacobian_matches_finite_differences() {
        // Trilinear throughout; the two finest levels B-splines, with 2 and with 4
        // features (the query's width); and B-splines on offset vertices with 3
        // features (the general pass).
        for c in [
            config(),
            EncodingConfig { bspline_levels: 2, ..config() },
            EncodingConfig { bspline_levels: 3, features_per_level: 4, ..config() },
            EncodingConfig { bspline_levels: 4, vertex_offset_cells: 0.5, features_per_level: 3, ..config() },
        ] {
            the_jacobian_matches_finite_differences_with(c);
        }
    }

    fn the_jacobian_matches_finite_differences_with(config: EncodingConfig) {
        let mut e = Encoding::new(config, [0.1, 0.12, 0.08]);
        e.initialise(&mut rand_chacha::ChaCha8Rng::seed_from_u64(3));
        for p in &mut e.params {
            *p *= 1e4;
        }
        let u = [0.313, 0.577, 0.421];
        let n = e.config.features();
        let mut f = vec![0.0; n];
        let mut jac = vec![[0.0; 3]; n];
        e.encode_with_jacobian(u, &mut f, &mut jac);
        let mut plain = vec![0.0; n];
        e.encode(u, &mut plain);
        assert_eq!(f, plain);
        let h = 1e-5;
        for a in 0..3 {
            let (mut hi, mut lo) = (u, u);
            hi[a] += h;
            lo[a] -= h;
            let (mut fh, mut fl) = (vec![0.0; n], vec![0.0; n]);
            e.encode(hi, &mut fh);
            e.encode(lo, &mut fl);
            for j in 0..n {
                let fd = (fh[j] - fl[j]) as f64 / (2.0 * h);
                assert!(
                    (fd - jac[j][a] as f64).abs() < 1e-2 * (1.0 + fd.abs()),
                    "feature {j} axis {a}: {fd} vs {}",
                    jac[j][a]
                );
            }
        }
    }

    #[test]
    fn prefetching_asks_for_rows_inside_the_tables_at_the_faces_and_corners_of_the_box() {
        for c in [config(), EncodingConfig { bspline_levels: 4, ..config() }] {
            let e = Encoding::new(c, [0.1, 0.12, 0.08]);
            assert!(e.levels.iter().any(|l| l.dense) && e.levels.iter().any(|l| !l.dense));
            // Every row index is checked against the table's length (a slice out of range
            // panics), at the faces where the upper corner is clamped, inside, and past
            // the box (clamped to it).
            let mut features = vec![0.0; e.config.features()];
            for u in [[0.0; 3], [1.0; 3], [1.0, 0.0, 0.5], [0.999_999, 0.3, 1.0], [0.37, 0.61, 0.08], [-0.2, 1.3, 0.5]]
            {
                e.prefetch_rows_in(0..e.levels.len(), u, &e.params);
                e.encode(u, &mut features);
            }
        }
    }

    #[test]
    fn a_bspline_level_is_dense_with_one_more_vertex_on_either_side_of_the_box() {
        let e = Encoding::new(EncodingConfig { bspline_levels: 1, ..config() }, [0.1, 0.12, 0.08]);
        assert_eq!(e.levels.iter().map(|l| l.bspline).collect::<Vec<_>>(), [false, false, false, true]);
        let coarse = Encoding::new(EncodingConfig { bspline_levels: 4, ..config() }, [0.1, 0.12, 0.08]);
        assert_eq!(coarse.levels[0].cells, [7, 8, 6]);
        assert_eq!(coarse.levels[0].entries, 8 * 9 * 7);
        let bad = EncodingConfig { bspline_levels: 5, ..config() }.validate().unwrap_err();
        assert!(bad.setting == "bspline_levels" && bad.to_string().contains("B-spline levels"), "{bad}");
    }

    #[test]
    fn a_bspline_level_reproduces_a_linear_function_and_its_gradient_is_continuous() {
        // One dense B-spline level whose single feature is x + 2y - z at its vertices
        // (grid index i lies at position i - 1): quadratic B-splines reproduce linear
        // functions exactly, so the feature is the same function of position everywhere.
        let c = EncodingConfig { levels: 1, features_per_level: 1, bspline_levels: 1, ..config() };
        let mut e =
            Encoding::new(EncodingConfig { coarsest_cell_m: 0.02, finest_cell_m: 0.02, ..c }, [0.1, 0.12, 0.08]);
        let level = e.levels[0];
        assert!(level.dense && level.bspline);
        let [nx, ny, _] = level.cells.map(|n| n + 1);
        for (row, value) in e.params.iter_mut().enumerate() {
            let (i, j, k) = (row % nx as usize, row / nx as usize % ny as usize, row / (nx * ny) as usize);
            *value = (i as f32 - 1.0) + 2.0 * (j as f32 - 1.0) - (k as f32 - 1.0);
        }
        let span = level.span.map(|n| n as f32);
        let mut f = [0.0];
        let mut jac = [[0.0; 3]];
        for u in [[0.31, 0.52, 0.77], [0.1, 0.5, 0.0], [0.999, 0.001, 0.5]] {
            e.encode_with_jacobian(u, &mut f, &mut jac);
            let x = u.map(|v| v as f32);
            let expected = x[0] * span[0] + 2.0 * x[1] * span[1] - x[2] * span[2];
            assert!((f[0] - expected).abs() < 1e-4, "{u:?}: {} vs {expected}", f[0]);
            assert!((jac[0][0] - span[0]).abs() < 1e-3 && (jac[0][1] - 2.0 * span[1]).abs() < 1e-3, "{jac:?}");
        }
        // Random features: the gradient does not jump where the nearest vertex changes
        // (half-way between vertices), nor at a vertex (where a trilinear one does).
        e.initialise(&mut rand_chacha::ChaCha8Rng::seed_from_u64(5));
        let (mut left, mut right) = ([[0.0; 3]], [[0.0; 3]]);
        for x in [2.5, 3.0] {
            let u = |dx: f64| [(x + dx) / span[0] as f64, 0.4, 0.6];
            e.encode_with_jacobian(u(-1e-6), &mut f, &mut left);
            e.encode_with_jacobian(u(1e-6), &mut f, &mut right);
            let jump = (0..3).map(|a| (left[0][a] - right[0][a]).abs()).fold(0.0, f32::max);
            let scale = left[0].iter().map(|v| v.abs()).fold(0.0, f32::max);
            assert!(scale > 0.0 && jump < 1e-3 * scale, "at {x} cells: {left:?} vs {right:?}");
        }
    }

    #[test]
    fn the_avx2_bspline_levels_answer_what_the_portable_ones_do() {
        use rand::Rng;
        if !(std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")) {
            return;
        }
        // The default field's encoding on CThead's box (3 dense levels and 5 hashed), and
        // the same on vertices offset by half a cell; points inside, on the faces and
        // corners, and past them (clamped).
        let default = crate::fast::FastConfig::default().encoding;
        for config in [default, EncodingConfig { vertex_offset_cells: 0.5, ..default }] {
            let mut e = Encoding::new(config, [0.256, 0.256, 0.226]);
            assert!(e.all_bspline4() && e.levels.iter().any(|l| l.dense) && e.levels.iter().any(|l| !l.dense));
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
            for p in &mut e.params {
                *p = rng.random_range(-1.0..1.0);
            }
            let mut points = vec![[0.0; 3], [1.0; 3], [1.0, 0.0, 0.5], [0.999_999, 0.3, 1.0], [-0.2, 1.3, 0.5]];
            points.extend((0..200).map(|_| [0, 1, 2].map(|_| rng.random_range(-0.05..1.05))));
            let n = config.features();
            for u in points {
                let (mut features, mut by_axis) = ([0f32; MAX_FEATURES], [[0f32; MAX_FEATURES]; 3]);
                e.encode_with_jacobian_by_axis(u, &mut features[..n], &mut by_axis);
                let (mut expected, mut expected_by_axis) = ([0f32; MAX_FEATURES], [[0f32; MAX_FEATURES]; 3]);
                for (l, level) in e.levels.iter().enumerate() {
                    let table = &e.params[level.offset..level.offset + level.entries as usize * 4];
                    level.encode_bspline::<4, true>(table, u, l, &mut expected, &mut expected_by_axis);
                }
                let close = |a: &[f32], b: &[f32], what: &str| {
                    let scale = 1.0 + b.iter().fold(0f32, |m, v| m.max(v.abs()));
                    for (i, (x, y)) in a.iter().zip(b).enumerate() {
                        assert!((x - y).abs() <= 1e-5 * scale, "{u:?}, {what} {i}: {x} vs {y}");
                    }
                };
                close(&features[..n], &expected[..n], "feature");
                // The features alone come from the same kernel.
                let mut plain = [0f32; MAX_FEATURES];
                e.encode(u, &mut plain[..n]);
                assert_eq!(plain[..n], features[..n], "{u:?}: encode and the Jacobian's features");
                for a in 0..3 {
                    close(&by_axis[a][..n], &expected_by_axis[a][..n], "derivative");
                }
                assert!(features[..n].iter().any(|v| v.abs() > 1e-3), "the test field must vary");
            }
        }
    }

    #[test]
    fn the_avx2_backward_pass_adds_what_the_portable_one_does() {
        use rand::Rng;
        if !(std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")) {
            return;
        }
        // The default encoding (dense and hashed levels), points inside, on the faces
        // and past them; both passes, and a part of the levels into its own region.
        let e = Encoding::new(crate::fast::FastConfig::default().encoding, [0.256, 0.256, 0.226]);
        assert!(e.all_bspline4());
        let n = e.config.features();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12);
        let parts = e.partition_levels(2);
        let mut points = vec![[0.0; 3], [1.0; 3], [-0.2, 1.3, 0.5]];
        points.extend((0..100).map(|_| [0, 1, 2].map(|_| rng.random_range(-0.05..1.05))));
        let (mut fast, mut portable) = (vec![0f32; e.params.len()], vec![0f32; e.params.len()]);
        for (i, u) in points.into_iter().enumerate() {
            let d_features: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
            let dy: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
            let r = [0, 1, 2].map(|_| rng.random_range(-1.0f32..1.0));
            let (levels, range) = parts[i % 2].clone();
            let up = Upstream { d_features: &d_features, dy_dfeatures: &dy, r };
            if i % 3 == 0 {
                e.backward_impl::<false>(levels.clone(), u, up, &mut fast[range.clone()]);
                e.backward_portable::<false>(levels, u, up, &mut portable[range]);
            } else {
                e.backward_impl::<true>(levels.clone(), u, up, &mut fast[range.clone()]);
                e.backward_portable::<true>(levels, u, up, &mut portable[range]);
            }
        }
        let scale = portable.iter().fold(0f32, |m, v| m.max(v.abs()));
        assert!(scale > 0.1, "the passes must add something");
        let touched = portable.iter().filter(|v| **v != 0.0).count();
        assert!(touched > 1000, "{touched} entries touched");
        for (i, (a, b)) in fast.iter().zip(&portable).enumerate() {
            assert!((a - b).abs() <= 1e-5 * (1.0 + scale), "entry {i}: {a} vs {b}");
        }
    }

    #[test]
    fn the_level_parts_cover_every_level_and_parameter_once_in_order() {
        let e = Encoding::new(EncodingConfig { levels: 7, ..config() }, [0.1, 0.12, 0.08]);
        for parts in 1..=9 {
            let split = e.partition_levels(parts);
            assert_eq!(split.len(), parts.min(7), "{parts} parts");
            let (mut level, mut param) = (0, 0);
            for (levels, params) in &split {
                assert!(!levels.is_empty(), "{parts} parts: {split:?}");
                assert_eq!((levels.start, params.start), (level, param));
                assert_eq!(params.start, e.levels[levels.start].offset);
                (level, param) = (levels.end, params.end);
            }
            assert_eq!((level, param), (7, e.params.len()));
        }
        // Two parts of about the same size: the split is at the level nearest the middle.
        let [(_, first), (_, second)] = <[_; 2]>::try_from(e.partition_levels(2)).unwrap();
        let largest_level = e.levels.iter().map(|l| l.entries as usize * 2).max().unwrap();
        assert!(first.len().abs_diff(second.len()) <= largest_level, "{first:?} {second:?}");
    }

    #[test]
    fn backward_by_parts_adds_what_backward_does() {
        for (features_per_level, bspline_levels) in [(2, 0), (3, 0), (2, 2)] {
            let c = EncodingConfig { levels: 5, features_per_level, bspline_levels, ..config() };
            let mut e = Encoding::new(c, [0.1, 0.12, 0.08]);
            e.initialise(&mut rand_chacha::ChaCha8Rng::seed_from_u64(8));
            let n = e.config.features();
            let d_features: Vec<f32> = (0..n).map(|j| 0.5 * j as f32 - 2.0).collect();
            let dy: Vec<f32> = (0..n).map(|j| 1.0 - 0.25 * j as f32).collect();
            let (u, r) = ([0.31, 0.77, 0.05], [0.2, -0.7, 1.1]);
            let (mut whole, mut whole_g) = (vec![0.0; e.params.len()], vec![0.0; e.params.len()]);
            e.backward(u, &d_features, &mut whole);
            e.backward_with_gradient(u, &d_features, &dy, r, &mut whole_g);
            let (mut by_parts, mut by_parts_g) = (vec![0.0; e.params.len()], vec![0.0; e.params.len()]);
            for (levels, params) in e.partition_levels(3) {
                e.backward_in(levels.clone(), u, &d_features, &mut by_parts[params.clone()]);
                e.backward_with_gradient_in(levels.clone(), u, &d_features, &dy, r, &mut by_parts_g[params.clone()]);
                e.prefetch_rows_in(levels, u, &by_parts[params]);
            }
            assert!(whole.iter().filter(|g| **g != 0.0).count() >= 8 * 5, "every level has its corners");
            assert_eq!(whole, by_parts);
            assert_eq!(whole_g, by_parts_g);
        }
    }

    #[test]
    fn backward_is_the_transpose_of_encode() {
        // 1, 2 and 4 take the fixed-width passes, 3 the general one.
        for features_per_level in [1, 2, 3, 4] {
            backward_is_the_transpose_of_encode_with(EncodingConfig { features_per_level, ..config() });
            backward_is_the_transpose_of_encode_with(EncodingConfig {
                features_per_level,
                bspline_levels: 2,
                ..config()
            });
        }
    }

    fn backward_is_the_transpose_of_encode_with(config: EncodingConfig) {
        let mut e = Encoding::new(config, [0.1, 0.12, 0.08]);
        e.initialise(&mut rand_chacha::ChaCha8Rng::seed_from_u64(4));
        let u = [0.7, 0.2, 0.9];
        let n = e.config.features();
        let d_features: Vec<f32> = (0..n).map(|j| j as f32 - 3.0).collect();
        let mut d_params = vec![0.0; e.params.len()];
        e.backward(u, &d_features, &mut d_params);
        // <d_features, J_params * delta> == <backward(d_features), delta> for a random delta.
        let delta: Vec<f32> = (0..e.params.len()).map(|i| ((i * 7919) % 13) as f32 - 6.0).collect();
        let mut shifted = e.clone();
        for (p, d) in shifted.params.iter_mut().zip(&delta) {
            *p += d;
        }
        let (mut f0, mut f1) = (vec![0.0; n], vec![0.0; n]);
        e.encode(u, &mut f0);
        shifted.encode(u, &mut f1);
        let lhs: f64 = (0..n).map(|j| (d_features[j] * (f1[j] - f0[j])) as f64).sum();
        let rhs: f64 = d_params.iter().zip(&delta).map(|(g, d)| (g * d) as f64).sum();
        assert!((lhs - rhs).abs() < 1e-3 * (1.0 + lhs.abs()), "{lhs} vs {rhs}");
    }
}

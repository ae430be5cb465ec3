//! The exact distance to a scan's air/tissue wall below voxel size: the threshold's
//! level set of the scan's piecewise-linear interpolation (each voxel cell cut into the
//! six tetrahedra of its Kuhn triangulation, linear in each), a watertight triangle
//! surface, and the exact Euclidean distance from any point to it: the reference for
//! judging clearance and certifying fields (issue 33, item 4) that a voxel convention,
//! which puts the wall up to a voxel away from where the scan shows it, is not.
//!
//! Written here rather than taken from a crate: a marching-cubes crate gives a mesh but
//! no distance queries, and a mesh-distance crate (parry3d) would hold a copy of a few
//! million triangles in its own BVH; the grid already is the acceleration structure.
//! Cells are searched superblock by superblock, nearest first, then block by block
//! within each, and the search stops when the next superblock's lower bound exceeds the
//! best distance found, so the answer is the exact minimum over every triangle, not an
//! estimate. The superblocks are there for the far voxels of a fine scan: 20 mm on
//! 0.39 mm voxels is a ball of some 9,000 blocks, nearly all without wall, and stepping
//! through them one by one was most of a 512 x 512 x 350 scan's two minutes. Blocks and
//! cells each have a box and a cylinder around their piece of wall, and a block is
//! opened only if both are within reach.
//!
//! Air is where the interpolated value is below the threshold. Air the scan's own mask
//! removes as enclosed (no path to the outside, [`MaskSettings::outside_connected_only`])
//! is tissue here too: those voxels take a tissue value before interpolation. Opening
//! and closing are not applied.

use crate::mask::{air_mask, MaskSettings};
use crate::vec3::{add, cross, distance_squared, dot, norm, scale, sub, unit};
use crate::CtScan;
use std::sync::atomic::AtomicUsize;
use std::sync::atomic::Ordering::{Acquire, Relaxed, Release};
use std::sync::atomic::{AtomicU32, AtomicU64};

/// Why a scan has no isosurface to measure against.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IsosurfaceError {
    #[error("the isosurface needs a scan whose voxel axes run along the patient axes")]
    Oblique,
    #[error("the scan is {0:?} voxels; the isosurface needs at least 2 per axis")]
    TooSmall([usize; 3]),
    #[error("the scan has no air or no tissue at the threshold, so it has no wall (check the threshold)")]
    NoWall,
}

/// The 13 neighbours before a voxel in raster order (i fastest; negated, after it), as
/// index steps: k lower, or k equal and j lower, or both equal and i lower.
const BEFORE: [[i64; 3]; 13] = {
    let mut out = [[0i64; 3]; 13];
    let (mut n, mut at) = (0, 0);
    while n < 27 {
        let d = [n % 3 - 1, (n / 3) % 3 - 1, n / 9 - 1];
        if d[2] < 0 || (d[2] == 0 && (d[1] < 0 || (d[1] == 0 && d[0] < 0))) {
            out[at] = d;
            at += 1;
        }
        n += 1;
    }
    out
};

/// A voxel that holds no wall point yet, in the propagation's site indices.
const NO_SITE: u32 = u32::MAX;

/// Cells per block edge: the search's middle step.
const BLOCK: usize = 4;
/// Blocks per superblock edge: the search's coarse step.
const SUPER: usize = 4;

/// The threshold level set of a scan, ready for distance queries.
#[derive(Debug, Clone)]
pub struct Isosurface {
    dims: [usize; 3],
    origin: [f64; 3],
    spacing: [f64; 3],
    /// Voxel value minus the threshold: negative in air.
    offset: Vec<f32>,
    /// Per block, its range in `cells`: the cells the wall crosses.
    block_start: Vec<u32>,
    cells: Vec<u32>,
    /// Each of `cells`' triangles, from `triangle_start[slot]` to the next slot's start:
    /// made once, since every query near a cell reads them.
    triangle_start: Vec<u32>,
    triangles: Vec<[[f64; 3]; 3]>,
    /// One point of the wall in each of `cells`: the distance to it bounds the distance
    /// to the wall from above, which lets the search skip most cells' triangles.
    on_wall: Vec<[f64; 3]>,
    /// The box around each of `cells`' triangles (low and high corners, metres).
    patch_box: Vec<[[f64; 3]; 2]>,
    /// The box around each block's triangles.
    block_box: Vec<[[f64; 3]; 2]>,
    /// A cylinder around each of `cells`' piece of wall: a far tighter lower bound than
    /// the cell's box where the wall is nearly flat across many cells.
    patch: Vec<PatchBound>,
    /// The same around each block's wall: most blocks near a far point's nearest wall
    /// are ruled out by it without opening their cells.
    block_patch: Vec<PatchBound>,
    supers: [usize; 3],
    /// Per superblock, its range in `super_blocks`: its blocks that hold wall.
    super_start: Vec<u32>,
    super_blocks: Vec<u32>,
    /// The box around each superblock's blocks' boxes.
    super_box: Vec<[[f64; 3]; 2]>,
    /// Superblock offsets in order of their least possible distance (metres) from a
    /// point of the first superblock: the search's visiting order.
    order: Vec<([i32; 3], f64)>,
}

/// Where [`Isosurface::voxel_distances`] must be exact: voxels within this distance of
/// the wall, in air and in tissue (metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExactBand {
    pub air_m: f64,
    pub tissue_m: f64,
}

/// Where the wall is nearest to a point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WallDistance {
    /// Metres, positive in air, negative in tissue.
    pub distance: f64,
    /// The nearest point of the wall.
    pub nearest: [f64; 3],
}

impl Isosurface {
    /// The level set of `scan` at `mask.threshold_hu`. Needs an axis-aligned scan of at
    /// least 2 voxels per axis with both air and tissue.
    pub fn new(scan: &CtScan, mask: &MaskSettings) -> Result<Self, IsosurfaceError> {
        if !scan.affine.is_canonical() {
            return Err(IsosurfaceError::Oblique);
        }
        if scan.dims.iter().any(|&n| n < 2) {
            return Err(IsosurfaceError::TooSmall(scan.dims));
        }
        let threshold = mask.threshold_hu;
        let reachable = mask
            .outside_connected_only
            .then(|| air_mask(scan, &MaskSettings { open_voxels: 0, close_voxels: 0, ..mask.clone() }).0);
        // Enclosed air becomes tissue one HU above the threshold: the wall around it goes.
        let offset: Vec<f32> = scan
            .data
            .iter()
            .enumerate()
            .map(|(n, &v)| {
                let enclosed = v < threshold && reachable.as_ref().is_some_and(|air| !air.data[n]);
                if enclosed {
                    1.0
                } else {
                    v - threshold
                }
            })
            .collect();
        if !offset.iter().any(|&s| s < 0.0) || !offset.iter().any(|&s| s >= 0.0) {
            return Err(IsosurfaceError::NoWall);
        }
        let dims = scan.dims;
        let cells_per_axis = dims.map(|n| n - 1);
        let blocks = cells_per_axis.map(|c| c.div_ceil(BLOCK));
        let mut per_block: Vec<Vec<u32>> = vec![Vec::new(); blocks[0] * blocks[1] * blocks[2]];
        let at = |i: usize, j: usize, k: usize| offset[i + dims[0] * (j + dims[1] * k)];
        for k in 0..cells_per_axis[2] {
            for j in 0..cells_per_axis[1] {
                for i in 0..cells_per_axis[0] {
                    let (mut air, mut tissue) = (false, false);
                    for c in 0..8 {
                        let s = at(i + (c & 1), j + ((c >> 1) & 1), k + (c >> 2));
                        air |= s < 0.0;
                        tissue |= s >= 0.0;
                    }
                    if air && tissue {
                        let b = i / BLOCK + blocks[0] * (j / BLOCK + blocks[1] * (k / BLOCK));
                        per_block[b].push((i + cells_per_axis[0] * (j + cells_per_axis[1] * k)) as u32);
                    }
                }
            }
        }
        let mut block_start = Vec::with_capacity(per_block.len() + 1);
        let mut cells = Vec::new();
        for list in &per_block {
            block_start.push(cells.len() as u32);
            cells.extend_from_slice(list);
        }
        block_start.push(cells.len() as u32);
        let spacing = scan.affine.spacing();
        let supers = blocks.map(|b| b.div_ceil(SUPER));
        let mut super_start = Vec::with_capacity(supers[0] * supers[1] * supers[2] + 1);
        let mut super_blocks = Vec::new();
        for sk in 0..supers[2] {
            for sj in 0..supers[1] {
                for si in 0..supers[0] {
                    super_start.push(super_blocks.len() as u32);
                    for k in sk * SUPER..((sk + 1) * SUPER).min(blocks[2]) {
                        for j in sj * SUPER..((sj + 1) * SUPER).min(blocks[1]) {
                            for i in si * SUPER..((si + 1) * SUPER).min(blocks[0]) {
                                let b = i + blocks[0] * (j + blocks[1] * k);
                                if block_start[b] < block_start[b + 1] {
                                    super_blocks.push(b as u32);
                                }
                            }
                        }
                    }
                }
            }
        }
        super_start.push(super_blocks.len() as u32);
        let super_m = spacing.map(|s| s * (BLOCK * SUPER) as f64);
        let mut order = Vec::new();
        let span = supers.map(|b| b as i32 - 1);
        for dk in -span[2]..=span[2] {
            for dj in -span[1]..=span[1] {
                for di in -span[0]..=span[0] {
                    let d = [di, dj, dk];
                    let gap: f64 = (0..3).map(|a| ((d[a].abs() - 1).max(0) as f64 * super_m[a]).powi(2)).sum::<f64>();
                    order.push((d, gap.sqrt()));
                }
            }
        }
        order.sort_by(|a, b| a.1.total_cmp(&b.1));
        let mut surface = Self {
            dims,
            origin: scan.affine.origin,
            spacing,
            offset,
            block_start,
            supers,
            super_start,
            super_blocks,
            super_box: Vec::new(),
            cells,
            triangle_start: Vec::new(),
            triangles: Vec::new(),
            on_wall: Vec::new(),
            patch_box: Vec::new(),
            block_box: Vec::new(),
            patch: Vec::new(),
            block_patch: Vec::new(),
            order,
        };
        let per_slot: Vec<Vec<[[f64; 3]; 3]>> = {
            use rayon::prelude::*;
            surface
                .cells
                .par_iter()
                .map(|&cell| {
                    let mut list = Vec::with_capacity(8);
                    surface.cell_triangles(cell as usize, |t| list.push(t));
                    // A cell whose corners differ in sign holds some of the wall.
                    assert!(!list.is_empty(), "a crossed cell has a triangle");
                    list
                })
                .collect()
        };
        for list in per_slot {
            surface.triangle_start.push(surface.triangles.len() as u32);
            surface.on_wall.push(list[0][0]);
            surface.triangles.extend(list);
        }
        surface.triangle_start.push(surface.triangles.len() as u32);
        surface.patch_box = (0..surface.cells.len())
            .map(|slot| {
                let mut bounds = [[f64::INFINITY; 3], [f64::NEG_INFINITY; 3]];
                for v in surface.slot_triangles(slot).iter().flatten() {
                    grow_box(&mut bounds, [*v, *v]);
                }
                bounds
            })
            .collect();
        surface.block_box = (0..surface.block_start.len() - 1)
            .map(|b| {
                let mut bounds = [[f64::INFINITY; 3], [f64::NEG_INFINITY; 3]];
                for slot in surface.block_start[b] as usize..surface.block_start[b + 1] as usize {
                    grow_box(&mut bounds, surface.patch_box[slot]);
                }
                bounds
            })
            .collect();
        surface.super_box = (0..surface.super_start.len() - 1)
            .map(|s| {
                let mut bounds = [[f64::INFINITY; 3], [f64::NEG_INFINITY; 3]];
                for &b in &surface.super_blocks[surface.super_start[s] as usize..surface.super_start[s + 1] as usize] {
                    grow_box(&mut bounds, surface.block_box[b as usize]);
                }
                bounds
            })
            .collect();
        surface.patch = (0..surface.cells.len()).map(|slot| PatchBound::around(surface.slot_triangles(slot))).collect();
        surface.block_patch = (0..surface.block_start.len() - 1)
            .map(|b| {
                let triangles = surface.block_triangles(b);
                // A block without wall is never opened; its cylinder is never read.
                if triangles.is_empty() {
                    PatchBound { centre: [0.0; 3], normal: [0.0, 0.0, 1.0], half_thickness: 0.0, radius: 0.0 }
                } else {
                    PatchBound::around(triangles)
                }
            })
            .collect();
        Ok(surface)
    }

    /// Triangles of the wall (for pictures and counts): cells crossed, triangles.
    pub fn counts(&self) -> (usize, usize) {
        (self.cells.len(), self.triangles.len())
    }

    /// The signed distance from `p` (patient frame, metres) to the wall, and the wall's
    /// nearest point. Outside the scan the sign is that of the scan's nearest point.
    pub fn distance(&self, p: [f64; 3]) -> WallDistance {
        // First an upper bound from one wall point per block, then from one per cell,
        // cheaply; then the exact triangles of only the cells that can hold a nearer
        // point than that. (The blocks' pass keeps the cells' pass from opening every
        // cell of the first superblock before it has any bound.)
        let mut bound = f64::INFINITY;
        self.visit_blocks(p, &mut bound, |surface, block, best| {
            let squared = distance_squared(p, surface.on_wall[surface.block_start[block] as usize]);
            if squared < *best * *best {
                *best = squared.sqrt();
            }
        });
        self.visit_cells(p, &mut bound, |surface, slot, best| {
            let squared = distance_squared(p, surface.on_wall[slot]);
            if squared < *best * *best {
                *best = squared.sqrt();
            }
        });
        self.nearest_within(p, bound).expect("the bound is the distance to a wall point")
    }

    /// [`Self::distance`], given that some point of the wall lies within `bound` of `p`
    /// (a distance to a known wall point, or a neighbour's distance plus how far it is):
    /// the search then opens only the cells that could hold a nearer point. A `bound`
    /// that holds no wall point costs a second, unbounded search, never a wrong answer.
    pub fn distance_within(&self, p: [f64; 3], bound: f64) -> WallDistance {
        self.nearest_within(p, bound).unwrap_or_else(|| self.distance(p))
    }

    /// [`Self::distance`] if some point of the wall lies within `bound` of `p`, found
    /// opening only the cells that could hold one; `None` (and no further search) if none
    /// does: for a caller with a good guess of the distance and a sure bound to fall back
    /// on.
    pub fn distance_if_within(&self, p: [f64; 3], bound: f64) -> Option<WallDistance> {
        self.nearest_within(p, bound)
    }

    /// The nearest point of the wall to `p` if one lies within `bound` of it (the
    /// search's only shortcut: no cell farther is opened); `None` if none does.
    fn nearest_within(&self, p: [f64; 3], bound: f64) -> Option<WallDistance> {
        // A nanometre of slack, so the triangle the bound's point lies on is found
        // whatever the rounding of its own distance.
        let mut best = bound + 1e-9;
        let mut nearest = None;
        self.visit_cells(p, &mut best, |surface, slot, best| {
            for &t in surface.slot_triangles(slot) {
                let q = closest_on_triangle(p, t);
                let d = distance_squared(p, q).sqrt();
                if d <= *best {
                    *best = d;
                    nearest = Some(q);
                }
            }
        });
        nearest.map(|nearest| WallDistance { distance: if self.is_air(p) { best } else { -best }, nearest })
    }

    /// Whether `p` is air by the interpolated scan (outside the grid: its nearest point's).
    fn is_air(&self, p: [f64; 3]) -> bool {
        let inside =
            [0, 1, 2].map(|a| ((p[a] - self.origin[a]) / self.spacing[a]).clamp(0.0, (self.dims[a] - 1) as f64));
        self.interpolate(inside) < 0.0
    }

    /// The signed distance to the wall at every voxel centre (metres, i fastest, as the
    /// scan's data): what fields are trained on and judged against on the grid. Exact
    /// (the same search as [`Self::distance`]) wherever it is within `exact`.
    ///
    /// One search per voxel from nothing would cost tens of microseconds far from the
    /// wall, most of it spent finding a first good bound. So the corners of the crossed
    /// cells first take their nearest point of those cells' triangles; every other voxel
    /// then takes the nearest of its 26 neighbours' nearest points, carried across the
    /// grid by two forward and backward raster passes (closest-point propagation, as in
    /// Mauch's and Batty's mesh-to-grid transforms). That is the distance to a real
    /// point of the wall, so a bound on the distance from above: exact at most voxels
    /// near the wall, but off by up to half a voxel at many far from it (tested).
    /// Within `exact` the search starts from it, or from the distance to the row's
    /// previous voxel's nearest point where that is less, and opens only the cells that
    /// could hold a nearer point. Beyond, the propagated distance is kept.
    pub fn voxel_distances(&self, exact: ExactBand) -> Vec<f32> {
        use rayon::prelude::*;
        let [nx, ny, _] = self.dims;
        let voxels = self.offset.len();
        let voxel_of = |v: usize| [v % nx, (v / nx) % ny, v / (nx * ny)];
        // Seeds: the corners of every crossed cell, each nearest to that cell's wall.
        let mut site = vec![NO_SITE; voxels];
        let mut best = vec![f64::INFINITY; voxels];
        let mut sites: Vec<[f64; 3]> = Vec::new();
        for (slot, &cell) in self.cells.iter().enumerate() {
            let c = self.cell_index(cell as usize);
            for corner in 0..8 {
                let ijk = [c[0] + (corner & 1), c[1] + ((corner >> 1) & 1), c[2] + (corner >> 2)];
                let v = ijk[0] + nx * (ijk[1] + ny * ijk[2]);
                let p = self.position(ijk);
                for t in self.slot_triangles(slot) {
                    let q = closest_on_triangle(p, *t);
                    let squared = distance_squared(p, q);
                    if squared < best[v] {
                        best[v] = squared;
                        if site[v] == NO_SITE {
                            site[v] = sites.len() as u32;
                            sites.push(q);
                        } else {
                            sites[site[v] as usize] = q;
                        }
                    }
                }
            }
        }
        // Two rounds of a forward and a backward raster pass: each voxel takes the
        // nearest of the points its 13 neighbours before it (in the pass's order) hold.
        let site: Vec<AtomicU32> = site.into_iter().map(AtomicU32::new).collect();
        let best: Vec<AtomicU64> = best.into_iter().map(|b| AtomicU64::new(b.to_bits())).collect();
        for _round in 0..2 {
            for forward in [true, false] {
                self.propagate_pass(forward, &sites, &site, &best);
            }
        }
        let best: Vec<f64> = best.into_iter().map(|b| f64::from_bits(b.into_inner())).collect();
        // Then, within `exact`, the exact search, bounded by the propagated distance or
        // by the distance to the previous voxel's nearest point of the row, whichever is
        // less (both are real points of the wall; the neighbour's is nearly always the
        // nearest, so the search opens only the few cells that could beat it).
        let mut out = vec![0.0f32; voxels];
        out.par_chunks_mut(nx).enumerate().for_each(|(row, out)| {
            let mut previous: Option<[f64; 3]> = None;
            for (i, value) in out.iter_mut().enumerate() {
                let v = row * nx + i;
                let p = self.position(voxel_of(v));
                let sign = if self.offset[v] < 0.0 { 1.0 } else { -1.0 };
                let propagated = best[v].sqrt();
                if propagated > if sign > 0.0 { exact.air_m } else { exact.tissue_m } {
                    *value = sign * propagated as f32;
                    previous = None;
                    continue;
                }
                let bound = previous.map_or(propagated, |q| propagated.min(distance_squared(p, q).sqrt()));
                let wall = self.nearest_within(p, bound).expect("the bound is the distance to a wall point");
                previous = Some(wall.nearest);
                *value = sign * wall.distance.abs() as f32;
            }
        });
        out
    }

    /// One raster pass of [`Self::voxel_distances`]' propagation, its slices shared out
    /// among threads. A row (j, k) reads, of the rows before it, only (j - 1, k) and
    /// (j - 1..=j + 1, k - 1) (forward; mirrored backward). So slice k's row j may go as
    /// soon as slice k - 1 has finished row j + 1: each thread sweeps its slices row by
    /// row a little behind the thread of the slice before, and every voxel reads exactly
    /// what the single raster pass would have it read (the result is the same to the
    /// bit). Each slice publishes how many of its rows are done (release), and a slice
    /// waits for its predecessor's count (acquire) before a row; the data are relaxed
    /// atomics, plain loads and stores here.
    fn propagate_pass(&self, forward: bool, sites: &[[f64; 3]], site: &[AtomicU32], best: &[AtomicU64]) {
        let [_, ny, nz] = self.dims;
        let done: Vec<AtomicUsize> = (0..nz).map(|_| AtomicUsize::new(0)).collect();
        // As many as the exact search after it uses (RAYON_NUM_THREADS=1 runs it alone).
        let threads = rayon::current_num_threads().clamp(1, nz);
        std::thread::scope(|scope| {
            for thread in 0..threads {
                let done = &done;
                scope.spawn(move || {
                    for n in (thread..nz).step_by(threads) {
                        let k = if forward { n } else { nz - 1 - n };
                        for m in 0..ny {
                            let j = if forward { m } else { ny - 1 - m };
                            if n > 0 {
                                // Rows up to j + 1 (in this pass's order) of the slice before.
                                let needed = (m + 2).min(ny);
                                let mut spins = 0u32;
                                while done[n - 1].load(Acquire) < needed {
                                    spins += 1;
                                    if spins < 64 {
                                        std::hint::spin_loop();
                                    } else {
                                        std::thread::yield_now();
                                    }
                                }
                            }
                            self.propagate_row(j, k, forward, sites, site, best);
                            done[n].store(m + 1, Release);
                        }
                    }
                });
            }
        });
    }

    /// One row (`j`, `k`) of a raster pass: each voxel, in the pass's order, takes the
    /// nearest of the points its 13 neighbours before it hold.
    fn propagate_row(
        &self,
        j: usize,
        k: usize,
        forward: bool,
        sites: &[[f64; 3]],
        site: &[AtomicU32],
        best: &[AtomicU64],
    ) {
        let [nx, ny, nz] = self.dims;
        let sign: i64 = if forward { 1 } else { -1 };
        let linear = BEFORE.map(|d| (sign * (d[0] + nx as i64 * (d[1] + ny as i64 * d[2]))) as isize);
        let row = nx * (j + ny * k);
        let row_interior = j > 0 && j + 1 < ny && k > 0 && k + 1 < nz;
        for step in 0..nx {
            let i = if forward { step } else { nx - 1 - step };
            let v = row + i;
            let interior = row_interior && i > 0 && i + 1 < nx;
            let p = self.position([i, j, k]);
            let (mut mine, mut nearest) = (site[v].load(Relaxed), f64::from_bits(best[v].load(Relaxed)));
            let before = mine;
            for (d, linear) in BEFORE.iter().zip(linear) {
                let u = if interior {
                    (v as isize + linear) as usize
                } else {
                    let u = [i as i64 + sign * d[0], j as i64 + sign * d[1], k as i64 + sign * d[2]];
                    if (0..3).any(|a| u[a] < 0 || u[a] >= self.dims[a] as i64) {
                        continue;
                    }
                    u[0] as usize + nx * (u[1] as usize + ny * u[2] as usize)
                };
                let s = site[u].load(Relaxed);
                if s == NO_SITE || s == mine {
                    continue;
                }
                let squared = distance_squared(p, sites[s as usize]);
                if squared < nearest {
                    nearest = squared;
                    mine = s;
                }
            }
            if mine != before {
                site[v].store(mine, Relaxed);
                best[v].store(nearest.to_bits(), Relaxed);
            }
        }
    }

    /// Calls `each` with the slot (in `cells`) of every crossed cell whose box and patch
    /// cylinder are no farther than `best` from `p`, nearest superblocks first, until no
    /// superblock can be nearer.
    fn visit_cells(&self, p: [f64; 3], best: &mut f64, mut each: impl FnMut(&Self, usize, &mut f64)) {
        self.visit_blocks(p, best, |surface, block, best| {
            for slot in surface.block_start[block] as usize..surface.block_start[block + 1] as usize {
                let reach = *best * *best;
                if box_gap_squared(p, surface.patch_box[slot]) <= reach && surface.patch[slot].gap_squared(p) <= reach {
                    each(surface, slot, best);
                }
            }
        });
    }

    /// Calls `each` with every block holding wall whose box and cylinder are no farther
    /// than `best` from `p`, nearest superblocks first, until no superblock can be nearer.
    fn visit_blocks(&self, p: [f64; 3], best: &mut f64, mut each: impl FnMut(&Self, usize, &mut f64)) {
        let u = [0, 1, 2].map(|a| (p[a] - self.origin[a]) / self.spacing[a]);
        let inside = [0, 1, 2].map(|a| u[a].clamp(0.0, (self.dims[a] - 1) as f64));
        let outside = (0..3).map(|a| ((u[a] - inside[a]) * self.spacing[a]).powi(2)).sum::<f64>().sqrt();
        let first = [0, 1, 2].map(|a| ((inside[a] as usize) / (BLOCK * SUPER)).min(self.supers[a] - 1) as i32);
        for &(step, gap) in &self.order {
            // The order's gap is from the superblock holding the point's nearest grid
            // point; the point is `outside` from that.
            if gap - outside > *best {
                break;
            }
            let s = [0, 1, 2].map(|a| first[a] + step[a]);
            if (0..3).any(|a| s[a] < 0 || s[a] >= self.supers[a] as i32) {
                continue;
            }
            let index = s[0] as usize + self.supers[0] * (s[1] as usize + self.supers[1] * s[2] as usize);
            let blocks = &self.super_blocks[self.super_start[index] as usize..self.super_start[index + 1] as usize];
            if blocks.is_empty() || box_gap_squared(p, self.super_box[index]) > *best * *best {
                continue;
            }
            for &block in blocks {
                let block = block as usize;
                let reach = *best * *best;
                if box_gap_squared(p, self.block_box[block]) <= reach && self.block_patch[block].gap_squared(p) <= reach
                {
                    each(self, block, best);
                }
            }
        }
    }

    fn slot_triangles(&self, slot: usize) -> &[[[f64; 3]; 3]] {
        &self.triangles[self.triangle_start[slot] as usize..self.triangle_start[slot + 1] as usize]
    }

    /// The triangles of every cell of `block` (slots are stored block by block).
    fn block_triangles(&self, block: usize) -> &[[[f64; 3]; 3]] {
        let slots = self.block_start[block] as usize..self.block_start[block + 1] as usize;
        &self.triangles[self.triangle_start[slots.start] as usize..self.triangle_start[slots.end] as usize]
    }

    fn cell_index(&self, cell: usize) -> [usize; 3] {
        let (cx, cy) = (self.dims[0] - 1, self.dims[1] - 1);
        [cell % cx, (cell / cx) % cy, cell / (cx * cy)]
    }

    fn position(&self, v: [usize; 3]) -> [f64; 3] {
        [0, 1, 2].map(|a| self.origin[a] + v[a] as f64 * self.spacing[a])
    }

    fn value(&self, v: [usize; 3]) -> f64 {
        self.offset[v[0] + self.dims[0] * (v[1] + self.dims[1] * v[2])] as f64
    }

    /// The wall's triangles in one cell ([`cell_level_set`] of the offsets).
    fn cell_triangles(&self, cell: usize, each: impl FnMut([[f64; 3]; 3])) {
        cell_level_set(self.cell_index(cell), |v| self.value(v), |v| self.position(v), each);
    }

    /// The piecewise-linear interpolation (offset from the threshold) at voxel-index
    /// point `u` inside the grid: the tetrahedron of its cell that holds it.
    fn interpolate(&self, u: [f64; 3]) -> f64 {
        let c = [0, 1, 2].map(|a| (u[a].floor() as usize).min(self.dims[a] - 2));
        let f = [0, 1, 2].map(|a| (u[a] - c[a] as f64).clamp(0.0, 1.0));
        // The tetrahedron's path visits the axes in order of falling fraction; the
        // barycentric weights are the differences of the sorted fractions.
        let mut axes = [0, 1, 2];
        axes.sort_by(|&a, &b| f[b].total_cmp(&f[a]));
        let mut corner = c;
        let mut value = (1.0 - f[axes[0]]) * self.value(corner);
        for n in 0..3 {
            corner[axes[n]] += 1;
            let next = if n < 2 { f[axes[n + 1]] } else { 0.0 };
            value += (f[axes[n]] - next) * self.value(corner);
        }
        value
    }
}

/// The zero level set's triangles in one grid cell (its lowest corner `corner_of_cell`)
/// of a piecewise-linear field: in each of the cell's six tetrahedra (the paths from
/// corner (0,0,0) to (1,1,1) one axis at a time), the plane where the linear
/// interpolation of `value` crosses zero, cut to the tetrahedron. Negative values are
/// one side (air, for a scan's offset from its threshold); zero counts with the other.
/// Each triangle is wound so that its normal (right-handed) points to the non-negative
/// side: a surface that viewers shade and cull consistently.
pub fn cell_level_set(
    corner_of_cell: [usize; 3],
    value: impl Fn([usize; 3]) -> f64,
    position: impl Fn([usize; 3]) -> [f64; 3],
    mut each: impl FnMut([[f64; 3]; 3]),
) {
    const PATHS: [[usize; 3]; 6] = [[0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]];
    let c = corner_of_cell;
    for path in PATHS {
        let mut corner = c;
        let mut tet = [(c, 0.0); 4];
        tet[0].1 = value(c);
        for (n, &axis) in path.iter().enumerate() {
            corner[axis] += 1;
            tet[n + 1] = (corner, value(corner));
        }
        let crossing = |a: ([usize; 3], f64), b: ([usize; 3], f64)| {
            let (pa, pb) = (position(a.0), position(b.0));
            let t = a.1 / (a.1 - b.1);
            [0, 1, 2].map(|x| pa[x] + t * (pb[x] - pa[x]))
        };
        // Corners by side, without allocating: air first, then tissue.
        let mut sorted = tet;
        let air_count = tet.iter().filter(|v| v.1 < 0.0).count();
        let (mut a, mut t) = (0, air_count);
        for v in tet {
            if v.1 < 0.0 {
                sorted[a] = v;
                a += 1;
            } else {
                sorted[t] = v;
                t += 1;
            }
        }
        let s = sorted;
        if air_count == 0 || air_count == 4 {
            continue;
        }
        // From the negative corners' centroid to the non-negative ones': the side the
        // normals face.
        let centroid = |corners: &[([usize; 3], f64)]| {
            let sum = corners.iter().fold([0.0; 3], |acc, v| {
                let p = position(v.0);
                [acc[0] + p[0], acc[1] + p[1], acc[2] + p[2]]
            });
            sum.map(|x| x / corners.len() as f64)
        };
        let (negative, positive) = (centroid(&s[..air_count]), centroid(&s[air_count..]));
        let facing = [0, 1, 2].map(|x| positive[x] - negative[x]);
        let mut oriented = |[a, b, c]: [[f64; 3]; 3]| {
            let (u, v) = ([0, 1, 2].map(|x| b[x] - a[x]), [0, 1, 2].map(|x| c[x] - a[x]));
            let normal = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
            if normal[0] * facing[0] + normal[1] * facing[1] + normal[2] * facing[2] < 0.0 {
                each([a, c, b]);
            } else {
                each([a, b, c]);
            }
        };
        match air_count {
            1 => oriented([crossing(s[0], s[1]), crossing(s[0], s[2]), crossing(s[0], s[3])]),
            3 => oriented([crossing(s[0], s[3]), crossing(s[1], s[3]), crossing(s[2], s[3])]),
            _ => {
                let quad = [crossing(s[0], s[2]), crossing(s[0], s[3]), crossing(s[1], s[3]), crossing(s[1], s[2])];
                oriented([quad[0], quad[1], quad[2]]);
                oriented([quad[0], quad[2], quad[3]]);
            }
        }
    }
}

/// The zero level set of a sampled field on a regular grid (`values` i fastest, as a
/// scan's data; `dims` points per axis, the first at `origin`, `spacing` apart): every
/// crossed cell's [`cell_level_set`] triangles, in the grid's coordinates.
pub fn grid_level_set(values: &[f32], dims: [usize; 3], origin: [f64; 3], spacing: [f64; 3]) -> Vec<[[f64; 3]; 3]> {
    assert_eq!(values.len(), dims.iter().product::<usize>(), "one value per grid point");
    let mut triangles = Vec::new();
    if dims.iter().any(|&n| n < 2) {
        return triangles;
    }
    let value = |v: [usize; 3]| values[v[0] + dims[0] * (v[1] + dims[1] * v[2])] as f64;
    let position = |v: [usize; 3]| [0, 1, 2].map(|a| origin[a] + v[a] as f64 * spacing[a]);
    for k in 0..dims[2] - 1 {
        for j in 0..dims[1] - 1 {
            for i in 0..dims[0] - 1 {
                let (mut below, mut above) = (false, false);
                for c in 0..8 {
                    let s = value([i + (c & 1), j + ((c >> 1) & 1), k + (c >> 2)]);
                    below |= s < 0.0;
                    above |= s >= 0.0;
                }
                if below && above {
                    cell_level_set([i, j, k], value, position, |t| triangles.push(t));
                }
            }
        }
    }
    triangles
}

/// A solid cylinder that holds one cell's piece of wall.
#[derive(Debug, Clone, Copy)]
struct PatchBound {
    centre: [f64; 3],
    normal: [f64; 3],
    half_thickness: f64,
    radius: f64,
}

impl PatchBound {
    /// The cylinder around `triangles` (one piece of wall): its axis along their summed
    /// normals through their vertices' centroid, as wide and as thick as the farthest
    /// vertex (the triangles are those vertices' hulls, so lie inside it).
    fn around(triangles: &[[[f64; 3]; 3]]) -> Self {
        let (mut vertices, mut sum, mut area) = (0.0, [0.0; 3], [0.0; 3]);
        triangles.iter().for_each(|t| {
            t.iter().for_each(|&v| sum = add(sum, v));
            vertices += 3.0;
            let n = cross(sub(t[1], t[0]), sub(t[2], t[0]));
            // Triangles of one piece of wall can face either way round; add them facing
            // the first one's side.
            area = if dot(area, n) < 0.0 { sub(area, n) } else { add(area, n) };
        });
        let centre = scale(sum, 1.0 / vertices);
        let normal = if norm(area) > 0.0 { unit(area) } else { [0.0, 0.0, 1.0] };
        let (mut half_thickness, mut radius) = (0.0f64, 0.0f64);
        triangles.iter().for_each(|t| {
            for &v in t {
                let d = sub(v, centre);
                let h = dot(d, normal);
                half_thickness = half_thickness.max(h.abs());
                radius = radius.max(norm(sub(d, scale(normal, h))));
            }
        });
        // A nanometre of slack for the rounding of the projections.
        Self { centre, normal, half_thickness: half_thickness + 1e-9, radius: radius + 1e-9 }
    }

    /// The squared distance from `p` to the cylinder (0 inside): in the plane of its
    /// axis and `p`, the distance to a rectangle.
    fn gap_squared(&self, p: [f64; 3]) -> f64 {
        let d = sub(p, self.centre);
        let h = dot(d, self.normal);
        let along = (h.abs() - self.half_thickness).max(0.0);
        let across = (norm(sub(d, scale(self.normal, h))) - self.radius).max(0.0);
        along * along + across * across
    }
}

/// Grows the box `bounds` (low, high corners) to hold the box `other`.
fn grow_box(bounds: &mut [[f64; 3]; 2], other: [[f64; 3]; 2]) {
    for (low, other) in bounds[0].iter_mut().zip(other[0]) {
        *low = low.min(other);
    }
    for (high, other) in bounds[1].iter_mut().zip(other[1]) {
        *high = high.max(other);
    }
}

/// The squared distance from `p` to the box between `corners` (low, high; 0 inside).
fn box_gap_squared(p: [f64; 3], corners: [[f64; 3]; 2]) -> f64 {
    let [low, high] = corners;
    (0..3).map(|a| (low[a] - p[a]).max(p[a] - high[a]).max(0.0).powi(2)).sum()
}

/// The point of triangle `t` nearest to `p` (Ericson, Real-Time Collision Detection,
/// 5.1.5: by the Voronoi region of `p` among the triangle's vertices, edges and face).
fn closest_on_triangle(p: [f64; 3], t: [[f64; 3]; 3]) -> [f64; 3] {
    let along = |a: [f64; 3], d: [f64; 3], s: f64| add(a, scale(d, s));
    let [a, b, c] = t;
    let (ab, ac, ap) = (sub(b, a), sub(c, a), sub(p, a));
    let (d1, d2) = (dot(ab, ap), dot(ac, ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return a;
    }
    let bp = sub(p, b);
    let (d3, d4) = (dot(ab, bp), dot(ac, bp));
    if d3 >= 0.0 && d4 <= d3 {
        return b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return along(a, ab, d1 / (d1 - d3));
    }
    let cp = sub(p, c);
    let (d5, d6) = (dot(ab, cp), dot(ac, cp));
    if d6 >= 0.0 && d5 <= d6 {
        return c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return along(a, ac, d2 / (d2 - d6));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        return along(b, sub(c, b), (d4 - d3) / ((d4 - d3) + (d5 - d6)));
    }
    let denom = va + vb + vc;
    if denom.abs() < 1e-300 {
        // A degenerate (zero-area) triangle: its vertices already bound it.
        return [a, b, c]
            .into_iter()
            .min_by(|x, y| distance_squared(p, *x).total_cmp(&distance_squared(p, *y)))
            .unwrap_or(a);
    }
    let (v, w) = (vb / denom, vc / denom);
    add(a, add(scale(ab, v), scale(ac, w)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::exact::{scan, ExactShape, ScannerSettings};
    use rand::{Rng, SeedableRng};

    fn brute_force(surface: &Isosurface, p: [f64; 3]) -> f64 {
        let mut best = f64::INFINITY;
        for &cell in &surface.cells {
            surface.cell_triangles(cell as usize, |t| {
                best = best.min(distance_squared(p, closest_on_triangle(p, t)).sqrt());
            });
        }
        best
    }

    #[test]
    fn the_search_finds_the_nearest_of_every_triangle() {
        let ct = scan(
            ExactShape::Bifurcation,
            &ScannerSettings { spacing_m: [0.002, 0.002, 0.004], noise_hu: 30.0, seed: 3 },
        );
        let surface = Isosurface::new(&ct, &MaskSettings::default()).unwrap();
        let (cells, triangles) = surface.counts();
        assert!(cells > 500 && triangles > cells, "{cells} cells, {triangles} triangles");
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let span = [0, 1, 2].map(|a| surface.spacing[a] * (surface.dims[a] - 1) as f64);
        for _ in 0..300 {
            // Inside the scan and up to 10 mm beyond it.
            let p = [0, 1, 2].map(|a| surface.origin[a] + rng.random_range(-0.01..span[a] + 0.01));
            let found = surface.distance(p);
            let all = brute_force(&surface, p);
            assert!((found.distance.abs() - all).abs() < 1e-12, "at {p:?}: {} against {all}", found.distance);
            assert!((distance_squared(p, found.nearest).sqrt() - all).abs() < 1e-12);
        }
    }

    #[test]
    fn the_wall_is_where_the_exact_shape_is_to_a_fraction_of_a_voxel() {
        // The scanner fills a wall's voxels by the air they hold (-1000 HU air, 40 HU
        // tissue), so -480 HU is where a voxel is half air: there the isosurface is the
        // exact wall but for the partial volume's curvature across an oblique voxel (a
        // quarter to a third of a voxel at most). The default -400 HU is where 42 % is
        // air, so the isosurface lies a little inside the tissue: every distance in air
        // reads longer, by 0.13 to 0.22 mm on average here. What the threshold says is
        // the scan's wall, and the judge's truth is that wall.
        for (threshold, max_bound, bias_range) in
            [(-480.0, 0.0004, -0.0001..0.0001), (-400.0, 0.00055, 0.0001..0.00025)]
        {
            for shape in [ExactShape::Tube, ExactShape::Sphere, ExactShape::Slit] {
                let ct = scan(shape, &ScannerSettings { spacing_m: [0.001; 3], noise_hu: 0.0, seed: 1 });
                let mask = MaskSettings {
                    outside_connected_only: !shape.is_enclosed(),
                    threshold_hu: threshold,
                    ..Default::default()
                };
                let surface = Isosurface::new(&ct, &mask).unwrap();
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
                let (lo, hi) = (ct.affine.origin[0] + 0.004, ct.affine.origin[0] + 0.075);
                let (mut n, mut max, mut bias, mut wrong_side) = (0, 0.0f64, 0.0, 0);
                while n < 2000 {
                    let p = [0, 1, 2].map(|_| rng.random_range(lo..hi));
                    let exact = shape.distance(p);
                    // Within 10 mm of a wall the scan saw (not one beyond its cube).
                    let wall = [0, 1, 2].map(|a| p[a] - exact.distance * exact.gradient[a]);
                    if exact.distance.abs() > 0.01 || !wall.iter().all(|&w| w > lo && w < hi) {
                        continue;
                    }
                    let found = surface.distance(p);
                    max = max.max((found.distance - exact.distance).abs());
                    bias += (found.distance - exact.distance) / 2000.0;
                    if exact.distance.abs() > 0.0006 && found.distance.signum() != exact.distance.signum() {
                        wrong_side += 1;
                    }
                    n += 1;
                }
                let name = shape.name();
                assert!(max < max_bound, "{name} at {threshold} HU: max error {:.3} mm", max * 1e3);
                assert!(bias_range.contains(&bias), "{name} at {threshold} HU: bias {:.3} mm", bias * 1e3);
                assert_eq!(wrong_side, 0, "{name} at {threshold} HU");
            }
        }
    }

    #[test]
    fn the_voxel_distances_are_exact_in_their_band_and_never_nearer_than_the_wall_beyond() {
        let band = ExactBand { air_m: 0.01, tissue_m: 0.004 };
        for (shape, spacing) in [
            (ExactShape::Bifurcation, [0.002, 0.002, 0.004]),
            (ExactShape::Bend, [0.001, 0.001, 0.002]),
            (ExactShape::Slit, [0.0015; 3]),
        ] {
            let ct = scan(shape, &ScannerSettings { spacing_m: spacing, noise_hu: 30.0, seed: 3 });
            let surface = Isosurface::new(&ct, &MaskSettings::default()).unwrap();
            let grid = surface.voxel_distances(band);
            let (mut in_band, mut beyond_worst) = (0, 0.0f64);
            for (v, &value) in grid.iter().enumerate() {
                let ijk = [v % ct.dims[0], (v / ct.dims[0]) % ct.dims[1], v / (ct.dims[0] * ct.dims[1])];
                let exact_band = if value > 0.0 { band.air_m } else { band.tissue_m };
                if value.abs() as f64 > exact_band && v % 16 != 0 {
                    continue;
                }
                let exact = surface.distance(surface.position(ijk)).distance;
                let name = shape.name();
                assert!(value.signum() as f64 == exact.signum() || exact == 0.0, "{name} at {ijk:?}");
                let error = (value as f64).abs() - exact.abs();
                if value.abs() as f64 <= exact_band {
                    assert!(error.abs() < 1e-7, "{name} at {ijk:?}: {value} against {exact}");
                    in_band += 1;
                } else {
                    // The distance to a real point of the wall: never nearer than it is.
                    assert!(error > -1e-7, "{name} at {ijk:?}: {value} against {exact}");
                    beyond_worst = beyond_worst.max(error);
                }
            }
            assert!(in_band > 5000, "{} has {in_band} voxels in the band", shape.name());
            // Beyond the band, the propagated distance is off by a fraction of a voxel.
            assert!(
                beyond_worst < 0.5 * spacing[0],
                "{}: {:.3} mm off beyond the band",
                shape.name(),
                beyond_worst * 1e3
            );
        }
    }

    #[test]
    fn the_threads_propagate_exactly_what_one_raster_pass_does() {
        let ct =
            scan(ExactShape::Bend, &ScannerSettings { spacing_m: [0.0015, 0.0015, 0.003], noise_hu: 30.0, seed: 4 });
        let surface = Isosurface::new(&ct, &MaskSettings::default()).unwrap();
        let [_, ny, nz] = surface.dims;
        // Seeds as voxel_distances makes them: a few thousand points of the wall.
        let voxels = surface.offset.len();
        let (mut seeded, mut sites) = (vec![NO_SITE; voxels], Vec::new());
        let mut squared = vec![f64::INFINITY; voxels];
        for (slot, &cell) in surface.cells.iter().enumerate().step_by(7) {
            let c = surface.cell_index(cell as usize);
            let v = c[0] + surface.dims[0] * (c[1] + ny * c[2]);
            let q = surface.slot_triangles(slot)[0][0];
            seeded[v] = sites.len() as u32;
            squared[v] = distance_squared(surface.position(c), q);
            sites.push(q);
        }
        let atomics = || {
            let site: Vec<AtomicU32> = seeded.iter().map(|&s| AtomicU32::new(s)).collect();
            let best: Vec<AtomicU64> = squared.iter().map(|b| AtomicU64::new(b.to_bits())).collect();
            (site, best)
        };
        let (threaded, threaded_best) = atomics();
        let (raster, raster_best) = atomics();
        for forward in [true, false, true] {
            surface.propagate_pass(forward, &sites, &threaded, &threaded_best);
            for n in 0..nz {
                for m in 0..ny {
                    let (j, k) = if forward { (m, n) } else { (ny - 1 - m, nz - 1 - n) };
                    surface.propagate_row(j, k, forward, &sites, &raster, &raster_best);
                }
            }
        }
        let read = |v: &[AtomicU64]| v.iter().map(|b| b.load(Relaxed)).collect::<Vec<_>>();
        assert_eq!(read(&threaded_best), read(&raster_best));
        assert!(raster.iter().all(|s| s.load(Relaxed) != NO_SITE), "every voxel reached");
    }

    #[test]
    fn enclosed_air_has_no_wall_and_a_scan_without_a_wall_is_refused() {
        let mut ct = scan(ExactShape::Sphere, &ScannerSettings { spacing_m: [0.002; 3], noise_hu: 0.0, seed: 1 });
        let enclosed = Isosurface::new(&ct, &MaskSettings::default());
        let open = Isosurface::new(&ct, &MaskSettings { outside_connected_only: false, ..Default::default() }).unwrap();
        assert!(open.counts().1 > 100, "the sphere cavity's wall, when enclosed air is kept");
        assert!(ExactShape::Sphere.is_enclosed());
        assert!(enclosed.is_err(), "an enclosed cavity is tissue: no wall at all");
        ct.data.iter_mut().for_each(|v| *v = 40.0);
        assert!(Isosurface::new(&ct, &MaskSettings::default()).is_err());
    }
}

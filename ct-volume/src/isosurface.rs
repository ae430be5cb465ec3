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
//! Cells are searched block by block, nearest block first, and the search stops when
//! the next block's lower bound exceeds the best distance found, so the answer is the
//! exact minimum over every triangle, not an estimate.
//!
//! Air is where the interpolated value is below the threshold. Air the scan's own mask
//! removes as enclosed (no path to the outside, [`MaskSettings::outside_connected_only`])
//! is tissue here too: those voxels take a tissue value before interpolation. Opening
//! and closing are not applied.

use crate::mask::{air_mask, MaskSettings};
use crate::vec3::{add, distance_squared, dot, scale, sub};
use crate::CtScan;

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

/// Cells per block edge: the search's coarse step.
const BLOCK: usize = 4;

/// The threshold level set of a scan, ready for distance queries.
#[derive(Debug, Clone)]
pub struct Isosurface {
    dims: [usize; 3],
    origin: [f64; 3],
    spacing: [f64; 3],
    /// Voxel value minus the threshold: negative in air.
    offset: Vec<f32>,
    blocks: [usize; 3],
    /// Per block, its range in `cells`: the cells the wall crosses.
    block_start: Vec<u32>,
    cells: Vec<u32>,
    /// One point of the wall in each of `cells`: the distance to it bounds the distance
    /// to the wall from above, which lets the search skip most cells' triangles.
    on_wall: Vec<[f64; 3]>,
    /// Each of `cells`' lowest corner, metres (patient frame): its box, without divisions.
    cell_low: Vec<[f64; 3]>,
    /// Block offsets in order of their least possible distance (metres) from a point of
    /// the first block: the search's visiting order.
    order: Vec<([i32; 3], f64)>,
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
        let block_m = spacing.map(|s| s * BLOCK as f64);
        let mut order = Vec::new();
        let span = blocks.map(|b| b as i32 - 1);
        for dk in -span[2]..=span[2] {
            for dj in -span[1]..=span[1] {
                for di in -span[0]..=span[0] {
                    let d = [di, dj, dk];
                    let gap: f64 = (0..3).map(|a| ((d[a].abs() - 1).max(0) as f64 * block_m[a]).powi(2)).sum::<f64>();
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
            blocks,
            block_start,
            cells,
            on_wall: Vec::new(),
            cell_low: Vec::new(),
            order,
        };
        surface.cell_low =
            surface.cells.iter().map(|&cell| surface.position(surface.cell_index(cell as usize))).collect();
        let on_wall = surface
            .cells
            .iter()
            .map(|&cell| {
                let mut first = None;
                surface.cell_triangles(cell as usize, |t| {
                    first.get_or_insert(t[0]);
                });
                // A cell whose corners differ in sign holds some of the wall.
                first.expect("a crossed cell has a triangle")
            })
            .collect();
        surface.on_wall = on_wall;
        Ok(surface)
    }

    /// Triangles of the wall (for pictures and counts): cells crossed, triangles.
    pub fn counts(&self) -> (usize, usize) {
        let mut triangles = 0;
        for &cell in &self.cells {
            self.cell_triangles(cell as usize, |_| triangles += 1);
        }
        (self.cells.len(), triangles)
    }

    /// The signed distance from `p` (patient frame, metres) to the wall, and the wall's
    /// nearest point. Outside the scan the sign is that of the scan's nearest point.
    pub fn distance(&self, p: [f64; 3]) -> WallDistance {
        let u = [0, 1, 2].map(|a| (p[a] - self.origin[a]) / self.spacing[a]);
        let inside = [0, 1, 2].map(|a| u[a].clamp(0.0, (self.dims[a] - 1) as f64));
        let outside = (0..3).map(|a| ((u[a] - inside[a]) * self.spacing[a]).powi(2)).sum::<f64>().sqrt();
        let block = [0, 1, 2].map(|a| ((inside[a] as usize) / BLOCK).min(self.blocks[a] - 1) as i32);
        // First an upper bound from one wall point per cell, cheaply; then the exact
        // triangles of only the cells that can hold a nearer point than that.
        let mut best = f64::INFINITY;
        let mut nearest = p;
        for exact in [false, true] {
            if exact {
                // A nanometre of slack, so the triangle the bound's point lies on is
                // found whatever the rounding of its own distance.
                best += 1e-9;
            }
            self.visit_cells(p, block, outside, &mut best, |surface, slot, best| {
                if exact {
                    surface.cell_triangles(surface.cells[slot] as usize, |t| {
                        let q = closest_on_triangle(p, t);
                        let d = distance_squared(p, q).sqrt();
                        if d <= *best {
                            *best = d;
                            nearest = q;
                        }
                    });
                } else {
                    let squared = distance_squared(p, surface.on_wall[slot]);
                    if squared < *best * *best {
                        *best = squared.sqrt();
                    }
                }
            });
        }
        let air = self.interpolate(inside) < 0.0;
        WallDistance { distance: if air { best } else { -best }, nearest }
    }

    /// Calls `each` with the slot (in `cells`) of every crossed cell whose box is no
    /// farther than `best` from `p` (`outside` metres beyond the grid, nearest to block
    /// `block`), nearest blocks first, until no block can be nearer.
    fn visit_cells(
        &self,
        p: [f64; 3],
        block: [i32; 3],
        outside: f64,
        best: &mut f64,
        mut each: impl FnMut(&Self, usize, &mut f64),
    ) {
        let block_size = self.spacing.map(|s| s * BLOCK as f64);
        for &(step, gap) in &self.order {
            // The order's gap is from the block holding the point's nearest grid point;
            // the point is `outside` from that.
            if gap - outside > *best {
                break;
            }
            let b = [0, 1, 2].map(|a| block[a] + step[a]);
            if (0..3).any(|a| b[a] < 0 || b[a] >= self.blocks[a] as i32) {
                continue;
            }
            let index = b[0] as usize + self.blocks[0] * (b[1] as usize + self.blocks[1] * b[2] as usize);
            let range = self.block_start[index] as usize..self.block_start[index + 1] as usize;
            if range.is_empty() {
                continue;
            }
            let low = self.position(b.map(|v| v as usize * BLOCK));
            if box_gap_squared(p, low, block_size) > *best * *best {
                continue;
            }
            for slot in range {
                if box_gap_squared(p, self.cell_low[slot], self.spacing) <= *best * *best {
                    each(self, slot, best);
                }
            }
        }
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

    /// The wall's triangles in one cell: in each of its six tetrahedra (the paths from
    /// corner (0,0,0) to (1,1,1) one axis at a time), the plane where the linear
    /// interpolation crosses zero, cut to the tetrahedron.
    fn cell_triangles(&self, cell: usize, mut each: impl FnMut([[f64; 3]; 3])) {
        const PATHS: [[usize; 3]; 6] = [[0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]];
        let c = self.cell_index(cell);
        for path in PATHS {
            let mut corner = c;
            let mut tet = [(c, 0.0); 4];
            tet[0].1 = self.value(c);
            for (n, &axis) in path.iter().enumerate() {
                corner[axis] += 1;
                tet[n + 1] = (corner, self.value(corner));
            }
            let crossing = |a: ([usize; 3], f64), b: ([usize; 3], f64)| {
                let (pa, pb) = (self.position(a.0), self.position(b.0));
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
            match air_count {
                1 => each([crossing(s[0], s[1]), crossing(s[0], s[2]), crossing(s[0], s[3])]),
                3 => each([crossing(s[0], s[3]), crossing(s[1], s[3]), crossing(s[2], s[3])]),
                2 => {
                    let quad = [crossing(s[0], s[2]), crossing(s[0], s[3]), crossing(s[1], s[3]), crossing(s[1], s[2])];
                    each([quad[0], quad[1], quad[2]]);
                    each([quad[0], quad[2], quad[3]]);
                }
                _ => {}
            }
        }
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

/// The squared distance from `p` to the box from `low` spanning `size` (0 inside).
fn box_gap_squared(p: [f64; 3], low: [f64; 3], size: [f64; 3]) -> f64 {
    (0..3).map(|a| (low[a] - p[a]).max(p[a] - (low[a] + size[a])).max(0.0).powi(2)).sum()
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

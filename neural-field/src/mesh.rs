//! A field's wall as a triangle mesh, for people to look at (the live view's and the
//! recording's scene): the field sampled on a grid over its bounds, its zero level set
//! ([`ct_volume::isosurface::grid_level_set`], the same Kuhn triangulation the scan's
//! isosurface uses), welded and decimated by vertex clustering to at most a given number
//! of triangles. A picture, never a safety reference: the guidance queries the field
//! itself, and clearance is judged against the scan's exact isosurface.
//!
//! Vertex clustering (Rossignac and Borrel's): vertices that fall in one cube of the
//! clustering grid become one, at their mean, and triangles whose corners meet drop
//! out. It keeps the shape to within a cube's diagonal, is linear in the triangles and
//! needs no half-edge structure; the cube doubles until the mesh fits the budget.

use std::collections::HashMap;

use crate::{DistanceField, QueryError};

/// An indexed triangle mesh in the field's frame (metres).
#[derive(Debug, Clone, PartialEq)]
pub struct WallMesh {
    pub vertices: Vec<[f32; 3]>,
    pub triangles: Vec<[u32; 3]>,
    /// The sampling grid's step and the clustering cube's edge (0 when not decimated).
    pub grid_step_m: f64,
    pub cluster_m: f64,
}

/// Why a mesh could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MeshError {
    #[error("the mesh's grid step must be positive and finite, not {0} m")]
    Step(f64),
    #[error("the mesh's triangle budget must be at least 1")]
    Budget,
    #[error("querying the field: {0}")]
    Query(#[from] QueryError),
}

/// The zero level set of `field` sampled every `step_m` over its bounds (coarser where
/// that would exceed `max_samples` grid points), with at most `max_triangles` triangles.
pub fn wall_mesh(
    field: &dyn DistanceField,
    step_m: f64,
    max_samples: usize,
    max_triangles: usize,
) -> Result<WallMesh, MeshError> {
    level_mesh(field, 0.0, step_m, max_samples, max_triangles)
}

/// [`wall_mesh`] of the level set `distance = level_m` instead: at `d_safe`, the shell
/// the tool's surface must stay outside of.
pub fn level_mesh(
    field: &dyn DistanceField,
    level_m: f64,
    step_m: f64,
    max_samples: usize,
    max_triangles: usize,
) -> Result<WallMesh, MeshError> {
    if !(step_m.is_finite() && step_m > 0.0) {
        return Err(MeshError::Step(step_m));
    }
    if max_triangles == 0 {
        return Err(MeshError::Budget);
    }
    let bounds = field.bounds();
    let extent: [f64; 3] = [0, 1, 2].map(|a| (bounds.max[a] - bounds.min[a]).max(0.0));
    let points_at = |step: f64| extent.map(|e| (e / step).floor() as usize + 1);
    let mut step = step_m;
    while points_at(step).iter().product::<usize>() > max_samples.max(8) {
        step *= 1.25;
    }
    let dims = points_at(step);
    let mut values = vec![0f32; dims.iter().product()];
    // One row of the grid per query: the batch API, no allocation per point.
    let mut row = vec![[0.0; 3]; dims[0]];
    let (mut distances, mut gradients) = (vec![0.0; dims[0]], vec![[0.0; 3]; dims[0]]);
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for (i, p) in row.iter_mut().enumerate() {
                *p =
                    [bounds.min[0] + i as f64 * step, bounds.min[1] + j as f64 * step, bounds.min[2] + k as f64 * step];
            }
            field.query(&row, &mut distances, &mut gradients)?;
            let at = dims[0] * (j + dims[1] * k);
            for (v, d) in values[at..at + dims[0]].iter_mut().zip(&distances) {
                // Air beyond the level (larger distance) is the level set's negative side.
                *v = (level_m - *d) as f32;
            }
        }
    }
    let soup = ct_volume::isosurface::grid_level_set(&values, dims, bounds.min, [step; 3]);
    // Welding first, at a micrometre: the Kuhn triangulation computes each edge's
    // crossing once per cell that shares it, the same way, so shared corners coincide.
    let mut mesh = cluster(&soup, 1e-6);
    let mut cube = step;
    while mesh.triangles.len() > max_triangles {
        mesh = cluster(&soup, cube);
        cube *= 2.0;
    }
    mesh.grid_step_m = step;
    Ok(mesh)
}

/// The triangle soup with its vertices merged per cube of edge `cube_m`.
fn cluster(soup: &[[[f64; 3]; 3]], cube_m: f64) -> WallMesh {
    let mut index: HashMap<[i64; 3], u32> = HashMap::new();
    let mut sums: Vec<([f64; 3], u32)> = Vec::new();
    let mut triangles = Vec::with_capacity(soup.len());
    for t in soup {
        let corners = t.map(|p| {
            let key = p.map(|x| (x / cube_m).floor() as i64);
            let id = *index.entry(key).or_insert_with(|| {
                sums.push(([0.0; 3], 0));
                (sums.len() - 1) as u32
            });
            let (sum, n) = &mut sums[id as usize];
            for a in 0..3 {
                sum[a] += p[a];
            }
            *n += 1;
            id
        });
        if corners[0] != corners[1] && corners[1] != corners[2] && corners[0] != corners[2] {
            triangles.push(corners);
        }
    }
    // Two triangles on the same three vertices (a cluster folds a sheet onto itself)
    // show as one.
    let mut seen = std::collections::HashSet::new();
    triangles.retain(|t| {
        let mut key = *t;
        key.sort_unstable();
        seen.insert(key)
    });
    let vertices = sums.iter().map(|(s, n)| s.map(|x| (x / *n as f64) as f32)).collect();
    WallMesh { vertices, triangles, grid_step_m: 0.0, cluster_m: if cube_m > 1e-5 { cube_m } else { 0.0 } }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Bounds;

    /// A sphere cavity of radius 30 mm: air inside, its exact distance.
    struct Sphere;
    impl DistanceField for Sphere {
        fn bounds(&self) -> Bounds {
            Bounds { min: [-0.05; 3], max: [0.05; 3] }
        }
        fn eval_inside(&self, p: [f64; 3]) -> (f64, [f64; 3]) {
            let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt().max(1e-12);
            (0.03 - r, p.map(|x| -x / r))
        }
    }

    fn radius(v: &[f32; 3]) -> f64 {
        v.iter().map(|&x| (x as f64).powi(2)).sum::<f64>().sqrt()
    }

    #[test]
    fn the_mesh_lies_on_the_wall_and_is_closed() {
        let mesh = wall_mesh(&Sphere, 0.002, 1 << 20, 1 << 20).unwrap();
        assert!(mesh.triangles.len() > 1000, "{} triangles", mesh.triangles.len());
        // Linear interpolation between samples 2 mm apart cuts the sphere's chords.
        let worst = mesh.vertices.iter().map(|v| (radius(v) - 0.03).abs()).fold(0.0, f64::max);
        assert!(worst < 0.2e-3, "a vertex {worst} m off the wall");
        // Closed: every edge is shared by exactly two triangles.
        let mut edges: HashMap<(u32, u32), u32> = HashMap::new();
        for t in &mesh.triangles {
            for (a, b) in [(t[0], t[1]), (t[1], t[2]), (t[2], t[0])] {
                *edges.entry((a.min(b), a.max(b))).or_default() += 1;
            }
        }
        assert!(edges.values().all(|&n| n == 2), "the welded mesh has open or shared edges");
        // Wound consistently, normals out of the cavity (into the tissue): each edge is
        // walked once each way, and every triangle faces away from the centre.
        let mut directed = std::collections::HashSet::new();
        for t in &mesh.triangles {
            for (a, b) in [(t[0], t[1]), (t[1], t[2]), (t[2], t[0])] {
                assert!(directed.insert((a, b)), "edge {a}-{b} walked twice the same way: a triangle is flipped");
            }
        }
        assert!(directed.iter().all(|&(a, b)| directed.contains(&(b, a))));
        for t in &mesh.triangles {
            let [a, b, c] = t.map(|i| mesh.vertices[i as usize].map(f64::from));
            let (u, v) = ([0, 1, 2].map(|x| b[x] - a[x]), [0, 1, 2].map(|x| c[x] - a[x]));
            let normal = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
            // (Welding can leave a sliver with two corners at one point: no facing.)
            let area = normal.iter().map(|x| x * x).sum::<f64>().sqrt();
            let outward = (0..3).map(|x| normal[x] * (a[x] + b[x] + c[x])).sum::<f64>();
            assert!(area < 1e-12 || outward > 0.0, "{t:?} faces the air: {a:?} {b:?} {c:?}");
        }
    }

    #[test]
    fn decimation_keeps_the_budget_and_the_shape() {
        let full = wall_mesh(&Sphere, 0.001, 1 << 21, usize::MAX).unwrap();
        let small = wall_mesh(&Sphere, 0.001, 1 << 21, 2000).unwrap();
        assert!(full.triangles.len() > 10_000, "{}", full.triangles.len());
        assert!(small.triangles.len() <= 2000 && small.triangles.len() > 200, "{}", small.triangles.len());
        assert!(small.cluster_m > 0.0);
        // Each vertex is a mean of wall points within one cube: within a cube's diagonal.
        let worst = small.vertices.iter().map(|v| (radius(v) - 0.03).abs()).fold(0.0, f64::max);
        assert!(worst < small.cluster_m * 3f64.sqrt(), "{worst} m off, cube {} m", small.cluster_m);
    }

    #[test]
    fn a_level_mesh_lies_at_that_distance_from_the_wall() {
        let shell = level_mesh(&Sphere, 0.005, 0.002, 1 << 20, 1 << 20).unwrap();
        assert!(!shell.triangles.is_empty());
        let worst = shell.vertices.iter().map(|v| (radius(v) - 0.025).abs()).fold(0.0, f64::max);
        assert!(worst < 0.2e-3, "a vertex {worst} m off the 5 mm shell");
    }

    #[test]
    fn bad_settings_are_refused() {
        assert_eq!(wall_mesh(&Sphere, 0.0, 100, 100), Err(MeshError::Step(0.0)));
        assert_eq!(wall_mesh(&Sphere, 0.001, 100, 0), Err(MeshError::Budget));
    }
}

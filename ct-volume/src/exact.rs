//! Shapes whose signed distance to the air/tissue wall, and its gradient, are known in
//! closed form, and the CT scans a scanner would make of them: the references a field's
//! whole pipeline (threshold, distance transform, training) is judged against, where
//! the voxel distance volume cannot be its own judge.
//!
//! Each shape is air (a lumen) in soft tissue filling an 80 mm cube centred on the
//! `patient` origin. The lumens run out of the cube, so the air reaches its border as an
//! airway does, except the sphere cavity (reading it needs enclosed air kept: `sdf
//! --keep-enclosed-air`). The axes are oblique to the grid so no wall lies on voxel
//! faces. Every distance is exact: a tube is the set of points within its radius of a
//! centre curve whose reach exceeds that radius, so inside it the distance to the wall is
//! the radius less the distance to the curve (the point of the wall on the normal through
//! the curve's nearest point is that far, and no wall point is nearer); the bifurcation
//! is a polygon extruded along x (distance to its nearest edge); slabs are one-dimensional.
//!
//! The scan: each voxel's value is the air fraction of its box (sampled on a 5 x 5 x 5
//! sub-grid where the wall crosses it) mixing air and soft tissue, the partial-volume
//! effect every CT edge has, plus Gaussian noise. The scanner's point spread beyond the
//! voxel is not modelled.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;

use crate::vec3::{add, cross, dot, norm, scale, sub, unit};
use crate::volume::{Affine, Volume};
use crate::CtScan;

/// HU of the two materials.
pub const AIR_HU: f32 = -1000.0;
pub const TISSUE_HU: f32 = 40.0;

/// Edge of the cube every shape fills, metres.
pub const FIELD_OF_VIEW_M: f64 = 0.08;

/// The reference shapes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ExactShape {
    /// A straight tube, radius 6 mm, along an oblique axis.
    Tube,
    /// A tube of radius 6 mm bent through 90 degrees on a 20 mm radius, in a tilted plane.
    Bend,
    /// A trunk 12 mm wide splitting at 70 degrees into two branches 9 mm wide, with a
    /// sharp carina between them (a polygon extruded along x).
    Bifurcation,
    /// A narrow slit, 3 mm between two oblique plates.
    Slit,
    /// Two 6 mm slabs of air either side of a 1.5 mm wall of tissue.
    Septum,
    /// An enclosed spherical cavity, radius 12 mm.
    Sphere,
}

/// The exact signed distance at a point (metres, positive in air) and its gradient (unit;
/// on the medial axis, where it is undefined, one of the directions that meet there).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExactDistance {
    pub distance: f64,
    pub gradient: [f64; 3],
}

impl ExactShape {
    pub const ALL: [ExactShape; 6] =
        [Self::Tube, Self::Bend, Self::Bifurcation, Self::Slit, Self::Septum, Self::Sphere];

    pub fn name(self) -> &'static str {
        match self {
            Self::Tube => "tube",
            Self::Bend => "bend",
            Self::Bifurcation => "bifurcation",
            Self::Slit => "slit",
            Self::Septum => "septum",
            Self::Sphere => "sphere",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|s| s.name() == name)
    }

    /// True when the air does not reach the cube's border, so the mask must keep
    /// enclosed air to see it.
    pub fn is_enclosed(self) -> bool {
        self == Self::Sphere
    }

    /// The exact signed distance and gradient at `p` (patient frame, metres).
    pub fn distance(self, p: [f64; 3]) -> ExactDistance {
        match self {
            Self::Tube => tube_along(p, [0.0; 3], unit([1.0, 0.35, 0.2]), TUBE_RADIUS),
            Self::Bend => bend(p),
            Self::Bifurcation => bifurcation(p),
            Self::Slit => {
                let n = unit([0.15, 0.25, 1.0]);
                let (d, slope) = slab_profile(dot(n, p), &[(-SLIT_HALF_GAP, SLIT_HALF_GAP)]);
                ExactDistance { distance: d, gradient: scale(n, slope) }
            }
            Self::Septum => {
                let n = unit([0.25, 1.0, 0.1]);
                let w = SEPTUM_HALF_WALL;
                let (d, slope) = slab_profile(dot(n, p), &[(-w - SEPTUM_SLAB, -w), (w, w + SEPTUM_SLAB)]);
                ExactDistance { distance: d, gradient: scale(n, slope) }
            }
            Self::Sphere => {
                let r = norm(p);
                ExactDistance { distance: SPHERE_RADIUS - r, gradient: towards_axis(scale(p, -1.0), r) }
            }
        }
    }
}

impl std::fmt::Display for ExactShape {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

const TUBE_RADIUS: f64 = 0.006;
const BEND_RADIUS: f64 = 0.020;
const SLIT_HALF_GAP: f64 = 0.0015;
const SEPTUM_HALF_WALL: f64 = 0.00075;
const SEPTUM_SLAB: f64 = 0.006;
const SPHERE_RADIUS: f64 = 0.012;
/// Far enough that the lumens' far ends never matter inside the cube.
const FAR: f64 = 0.3;

/// How the scanner sees a shape.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScannerSettings {
    /// Voxel step along x, y, z, metres.
    pub spacing_m: [f64; 3],
    /// Standard deviation of the Gaussian noise, HU.
    pub noise_hu: f32,
    pub seed: u64,
}

impl Default for ScannerSettings {
    fn default() -> Self {
        Self { spacing_m: [0.0005, 0.0005, 0.00125], noise_hu: 15.0, seed: 1 }
    }
}

/// Sub-samples per axis where the wall crosses a voxel.
const PARTIAL_VOLUME_SAMPLES: usize = 5;

/// The CT scan of `shape` under `settings`: the cube at that spacing (the voxel centres
/// span it, half a step in from its faces), partial-volume edges and noise, in HU.
pub fn scan(shape: ExactShape, settings: &ScannerSettings) -> CtScan {
    let spacing = settings.spacing_m;
    let dims = spacing.map(|s| (FIELD_OF_VIEW_M / s).round().max(2.0) as usize);
    let origin = [0, 1, 2].map(|a| -0.5 * FIELD_OF_VIEW_M + 0.5 * spacing[a]);
    let affine = Affine::diagonal(spacing, origin);
    let half_diagonal = 0.5 * norm(spacing);
    let slab = dims[0] * dims[1];
    let mut data = vec![0f32; slab * dims[2]];
    let noise =
        Normal::new(0.0f32, settings.noise_hu.max(0.0)).unwrap_or_else(|_| Normal::new(0.0, 0.0).expect("zero noise"));
    let n = PARTIAL_VOLUME_SAMPLES;
    data.par_chunks_mut(slab).enumerate().for_each(|(k, slice)| {
        // One generator per slice, so the scan does not depend on the thread count.
        let mut rng = ChaCha8Rng::seed_from_u64(settings.seed ^ (k as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15));
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                let c = affine.to_patient([i as f64, j as f64, k as f64]);
                let d = shape.distance(c).distance;
                let air_fraction = if d.abs() >= half_diagonal {
                    if d > 0.0 {
                        1.0
                    } else {
                        0.0
                    }
                } else {
                    let mut air = 0;
                    for (a, b, e) in sub_grid(n) {
                        let offset = [a, b, e].map(|m| (m as f64 + 0.5) / n as f64 - 0.5);
                        let q = [0, 1, 2].map(|x| c[x] + offset[x] * spacing[x]);
                        air += usize::from(shape.distance(q).distance > 0.0);
                    }
                    air as f32 / (n * n * n) as f32
                };
                slice[i + dims[0] * j] =
                    AIR_HU * air_fraction + TISSUE_HU * (1.0 - air_fraction) + noise.sample(&mut rng);
            }
        }
    });
    Volume { dims, data, affine }
}

/// The sub-grid's indices, `n³` of them.
fn sub_grid(n: usize) -> impl Iterator<Item = (usize, usize, usize)> {
    (0..n).flat_map(move |a| (0..n).flat_map(move |b| (0..n).map(move |e| (a, b, e))))
}

/// A tube of `radius` around the line through `point` along the unit `axis`.
fn tube_along(p: [f64; 3], point: [f64; 3], axis: [f64; 3], radius: f64) -> ExactDistance {
    let rel = sub(p, point);
    let across = sub(rel, scale(axis, dot(rel, axis)));
    let r = norm(across);
    ExactDistance { distance: radius - r, gradient: towards_axis(scale(across, -1.0), r) }
}

/// `v / len`, or on the medial axis (`len` 0) +z: the gradient is undefined there, and
/// the evaluation counts such points apart.
fn towards_axis(v: [f64; 3], len: f64) -> [f64; 3] {
    if len > 0.0 {
        scale(v, 1.0 / len)
    } else {
        [0.0, 0.0, 1.0]
    }
}

/// The bend's centre curve, in its plane: a straight run along +a ending at (0, -Rb),
/// a quarter circle of radius Rb about (0, 0) to (Rb, 0), a straight run along +b, all
/// shifted so the bend sits in the middle of the cube. The tube is 6 mm around it.
fn bend(p: [f64; 3]) -> ExactDistance {
    let e1 = unit([1.0, 0.0, 0.25]);
    let e2 = unit(sub([0.0, 1.0, -0.1], scale(e1, dot([0.0, 1.0, -0.1], e1))));
    let e3 = cross(e1, e2);
    let centre = 0.5 * BEND_RADIUS;
    let (a, b, h) = (dot(p, e1) + centre, dot(p, e2) - centre, dot(p, e3));
    let rb = BEND_RADIUS;
    // The nearest point of the curve to (a, b) in the plane: the nearest of each piece.
    let candidates = [
        // First run: a in (-FAR, 0], b = -Rb.
        [a.clamp(-FAR, 0.0), -rb],
        // Second run: a = Rb, b in [0, FAR).
        [rb, b.clamp(0.0, FAR)],
        // The arc from angle -90 to 0 degrees.
        {
            let angle = b.atan2(a).clamp(-std::f64::consts::FRAC_PI_2, 0.0);
            [rb * angle.cos(), rb * angle.sin()]
        },
    ];
    let (mut best, mut best_sq) = ([0.0; 2], f64::INFINITY);
    for c in candidates {
        let sq = (a - c[0]).powi(2) + (b - c[1]).powi(2);
        if sq < best_sq {
            (best, best_sq) = (c, sq);
        }
    }
    // In 3-D: the offset from the curve's nearest point, back in the patient frame.
    let offset = add(add(scale(e1, a - best[0]), scale(e2, b - best[1])), scale(e3, h));
    let r = norm(offset);
    ExactDistance { distance: TUBE_RADIUS - r, gradient: towards_axis(scale(offset, -1.0), r) }
}

/// The bifurcation's outline in the (y, z) plane, counter-clockwise: the trunk runs down
/// (-z) between y = ±6 mm; the branches leave the junction at ±35 degrees from +z, 9 mm
/// wide; the carina is where their inner walls meet.
fn bifurcation_outline() -> [[f64; 2]; 9] {
    let (w0, w1) = (0.006, 0.0045);
    let (s, c) = 35f64.to_radians().sin_cos();
    let (d_left, n_left) = ([-s, c], [c, s]);
    let (d_right, n_right) = ([s, c], [c, -s]);
    let along = |d: [f64; 2], n: [f64; 2], t: f64, w: f64| [t * d[0] + w * n[0], t * d[1] + w * n[1]];
    // Where the trunk's wall y = ±w0 meets a branch's outer wall, and the carina (y = 0).
    let t_outer = (w0 - w1 * c) / s;
    let t_carina = w1 * c / s;
    [
        [-w0, -FAR],
        [w0, -FAR],
        along(d_right, n_right, t_outer, w1),
        along(d_right, n_right, FAR, w1),
        along(d_right, n_right, FAR, -w1),
        along(d_right, n_right, t_carina, -w1),
        along(d_left, n_left, FAR, w1),
        along(d_left, n_left, FAR, -w1),
        along(d_left, n_left, t_outer, -w1),
    ]
}

fn bifurcation(p: [f64; 3]) -> ExactDistance {
    let outline = bifurcation_outline();
    let q = [p[1], p[2]];
    let mut inside = false;
    let (mut best, mut best_sq) = ([0.0; 2], f64::INFINITY);
    for (n, &a) in outline.iter().enumerate() {
        let b = outline[(n + 1) % outline.len()];
        // Even-odd rule, a ray along +y.
        if (a[1] > q[1]) != (b[1] > q[1]) && q[0] < a[0] + (q[1] - a[1]) / (b[1] - a[1]) * (b[0] - a[0]) {
            inside = !inside;
        }
        let edge = [b[0] - a[0], b[1] - a[1]];
        let t = (((q[0] - a[0]) * edge[0] + (q[1] - a[1]) * edge[1]) / (edge[0] * edge[0] + edge[1] * edge[1]))
            .clamp(0.0, 1.0);
        let c = [a[0] + t * edge[0], a[1] + t * edge[1]];
        let sq = (q[0] - c[0]).powi(2) + (q[1] - c[1]).powi(2);
        if sq < best_sq {
            (best, best_sq) = (c, sq);
        }
    }
    let r = best_sq.sqrt();
    let sign = if inside { 1.0 } else { -1.0 };
    // Away from the nearest wall point in air, towards it in tissue.
    let away = if r > 0.0 { [(q[0] - best[0]) / r, (q[1] - best[1]) / r] } else { [0.0, 1.0] };
    ExactDistance { distance: sign * r, gradient: [0.0, sign * away[0], sign * away[1]] }
}

/// Signed distance and its slope along one axis for air in the open intervals `slabs`
/// (sorted, disjoint) and tissue elsewhere.
fn slab_profile(u: f64, slabs: &[(f64, f64)]) -> (f64, f64) {
    if let Some(&(lo, hi)) = slabs.iter().find(|(lo, hi)| u > *lo && u < *hi) {
        return if u - lo <= hi - u { (u - lo, 1.0) } else { (hi - u, -1.0) };
    }
    let mut best = (f64::NEG_INFINITY, 0.0);
    for &(lo, hi) in slabs {
        for edge in [lo, hi] {
            // In tissue the distance is negative: -|u - edge|, rising towards the edge.
            let d = -(u - edge).abs();
            let toward = if u < edge { 1.0 } else { -1.0 };
            if d > best.0 {
                best = (d, toward);
            }
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    /// Random points of the cube, seeded.
    fn points(seed: u64, count: usize) -> Vec<[f64; 3]> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let h = 0.5 * FIELD_OF_VIEW_M;
        (0..count).map(|_| [0, 1, 2].map(|_| rng.random_range(-h..h))).collect()
    }

    #[test]
    fn every_shape_has_air_and_tissue_in_the_cube() {
        for shape in ExactShape::ALL {
            let air = points(1, 20_000).iter().filter(|&&p| shape.distance(p).distance > 0.0).count();
            assert!(air > 100 && air < 19_000, "{shape}: {air} of 20000 points in air");
        }
    }

    #[test]
    fn the_gradient_is_a_unit_vector_and_the_slope_of_the_distance() {
        let h = 1e-7;
        for shape in ExactShape::ALL {
            let mut checked = 0;
            for p in points(2, 4000) {
                let exact = shape.distance(p);
                let norm = norm(exact.gradient);
                assert!((norm - 1.0).abs() < 1e-12, "{shape} at {p:?}: |gradient| {norm}");
                let slopes = [0, 1, 2].map(|a| {
                    let (mut lo, mut hi) = (p, p);
                    lo[a] -= h;
                    hi[a] += h;
                    (shape.distance(hi).distance - shape.distance(lo).distance) / (2.0 * h)
                });
                // Where the distance has a kink within the step (the medial axis), the
                // difference quotient is no slope; everywhere else it must match.
                let smooth = [0, 1, 2].iter().all(|&a| {
                    [-2.0 * h, 2.0 * h].iter().all(|&step| {
                        let mut q = p;
                        q[a] += step;
                        dot(shape.distance(q).gradient, exact.gradient) > 0.999_999
                    })
                });
                if smooth {
                    checked += 1;
                    for a in 0..3 {
                        assert!(
                            (slopes[a] - exact.gradient[a]).abs() < 1e-5,
                            "{shape} at {p:?}: slope {slopes:?} against gradient {:?}",
                            exact.gradient
                        );
                    }
                }
            }
            assert!(checked > 3900, "{shape}: only {checked} points checked");
        }
    }

    #[test]
    fn the_distance_is_to_the_nearest_wall_point() {
        // The point `d` back along the gradient is on the wall, and no point of the
        // other material is nearer than |d|: both halves of "exact distance".
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for shape in ExactShape::ALL {
            for p in points(4, 1500) {
                let exact = shape.distance(p);
                let wall = [0, 1, 2].map(|a| p[a] - exact.distance * exact.gradient[a]);
                let on_wall = shape.distance(wall).distance;
                assert!(on_wall.abs() < 1e-12, "{shape}: {p:?} -> wall point {wall:?} reads {on_wall}");
                let d = exact.distance.abs();
                for _ in 0..40 {
                    let direction = unit([0, 1, 2].map(|_| rng.random_range(-1.0..1.0)));
                    let q = add(p, scale(direction, d * rng.random_range(0.0..0.999)));
                    let other = shape.distance(q).distance;
                    assert!(
                        other * exact.distance > 0.0,
                        "{shape}: {q:?}, nearer to {p:?} than its distance {d}, is on the other side"
                    );
                }
            }
        }
    }

    #[test]
    fn the_scan_holds_the_shape_s_air_volume() {
        // The sphere's air, read back from the partial-volume HU, is its exact volume:
        // the edges are mixed in proportion to the air in each voxel.
        let settings = ScannerSettings { spacing_m: [0.001, 0.001, 0.002], noise_hu: 0.0, seed: 1 };
        let scan = scan(ExactShape::Sphere, &settings);
        assert_eq!(scan.dims, [80, 80, 40]);
        let voxel_ml = 0.001 * 0.001 * 0.002 * 1e6;
        let air_ml: f64 =
            scan.data.iter().map(|&hu| ((TISSUE_HU - hu) / (TISSUE_HU - AIR_HU)) as f64).sum::<f64>() * voxel_ml;
        let exact_ml = 4.0 / 3.0 * std::f64::consts::PI * SPHERE_RADIUS.powi(3) * 1e6;
        assert!((air_ml / exact_ml - 1.0).abs() < 0.003, "air {air_ml:.4} ml against {exact_ml:.4} ml");
        // Partial volume: some voxels are neither.
        let mixed = scan.data.iter().filter(|&&hu| hu > AIR_HU + 1.0 && hu < TISSUE_HU - 1.0).count();
        assert!(mixed > 1000, "{mixed} mixed voxels");
    }

    #[test]
    fn names_round_trip() {
        for shape in ExactShape::ALL {
            assert_eq!(ExactShape::from_name(shape.name()), Some(shape));
        }
        assert_eq!(ExactShape::from_name("torus"), None);
    }
}

//! The primitive baseline the source method compares against: the airway approximated by
//! simple shapes (spheres and cylinders of air with round ends, in the style of
//! vector-field-inequality active constraints), fitted automatically to the scan and
//! answered through the same [`DistanceField`] interface, so the same QP runs on either.
//!
//! Fitting is greedy and repeatable: within a region of interest, the air voxel farthest
//! from the wall that no sphere covers yet becomes the centre of a new sphere whose
//! radius is that distance (the largest ball that stays in air, by the definition of the
//! distance transform), until `max_spheres` are placed or no uncovered voxel is at least
//! `min_radius_m` from the wall. Then every pair of overlapping spheres is joined by a
//! cylinder (a capsule) along the segment between their centres, with the radius the
//! distance volume allows along the whole segment: its smallest value sampled every
//! half voxel, less the most it can dip between samples (the distance is 1-Lipschitz),
//! so the capsule, a union of balls each inside air, is inside air too. The field is
//! `max_i (r_i - dist(x, shape_i))`: exact inside one shape, and a lower bound on the
//! distance to the union's wall everywhere (each shape lies inside the union), so it
//! never claims more room than the shapes give.
//!
//! Planes enter as the faces of axis-aligned boxes of air (the flat palate, tongue and
//! cheeks of the oral cavity are what spheres fit worst): from each of the deepest
//! sphere centres a box grows one voxel layer at a time, each face as far as every voxel
//! of its new layer keeps at least one voxel diagonal of air (so, the distance being
//! 1-Lipschitz, the whole box between the voxel centres is air). Inside a box the field
//! is the distance to its nearest face, with that face's normal as gradient.

use neural_field::{Bounds, DistanceField, SdfVolume};

use guidance::vec3::{self, V3};

/// One sphere of air.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sphere {
    pub centre: V3,
    pub radius_m: f64,
}

/// A cylinder of air with round ends: every point within `radius_m` of the segment `a`-`b`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Capsule {
    pub a: V3,
    pub b: V3,
    pub radius_m: f64,
}

impl Capsule {
    /// Signed distance to the capsule's surface (positive inside) and its gradient.
    fn eval(&self, p: V3) -> (f64, V3) {
        let ab = vec3::sub(self.b, self.a);
        let t = (vec3::dot(vec3::sub(p, self.a), ab) / vec3::dot(ab, ab).max(1e-18)).clamp(0.0, 1.0);
        let nearest = vec3::add(self.a, vec3::scale(ab, t));
        let r = vec3::sub(p, nearest);
        let len = vec3::norm(r);
        let g = if len > 1e-12 { vec3::scale(r, -1.0 / len) } else { [0.0, 0.0, 1.0] };
        (self.radius_m - len, g)
    }
}

/// An axis-aligned box of air bounded by six planes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AirBox {
    pub min: V3,
    pub max: V3,
}

impl AirBox {
    /// Distance to the nearest face (positive inside) and the inward normal of that face.
    fn eval(&self, p: V3) -> (f64, V3) {
        let mut best = (f64::INFINITY, [0.0, 0.0, 1.0]);
        for a in 0..3 {
            for (d, sign) in [(p[a] - self.min[a], 1.0), (self.max[a] - p[a], -1.0)] {
                if d < best.0 {
                    let mut g = [0.0; 3];
                    g[a] = sign;
                    best = (d, g);
                }
            }
        }
        best
    }
}

/// The union of spheres, capsules and boxes of air as a distance field.
#[derive(Debug, Clone, PartialEq)]
pub struct PrimitiveField {
    pub spheres: Vec<Sphere>,
    pub capsules: Vec<Capsule>,
    pub boxes: Vec<AirBox>,
    pub bounds: Bounds,
}

/// How spheres are fitted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitSettings {
    /// Only centres inside this box (patient frame) are considered.
    pub region: Bounds,
    pub max_spheres: usize,
    /// Smallest sphere worth placing, metres.
    pub min_radius_m: f64,
    /// Boxes grown from the deepest sphere centres (0 for spheres and capsules only).
    pub max_boxes: usize,
}

impl PrimitiveField {
    /// Fits spheres to the air of `volume` inside `settings.region`.
    pub fn fit(volume: &SdfVolume, settings: &FitSettings) -> Self {
        let lo = volume.voxel_index(settings.region.min).map(|v| v.ceil() as usize);
        let hi = volume.voxel_index(settings.region.max).map(|v| v.floor() as usize);
        let mut candidates: Vec<(usize, f32)> = Vec::new();
        for k in lo[2]..=hi[2] {
            for j in lo[1]..=hi[1] {
                for i in lo[0]..=hi[0] {
                    let index = volume.index(i, j, k);
                    let d = volume.data[index];
                    if d as f64 >= settings.min_radius_m {
                        candidates.push((index, d));
                    }
                }
            }
        }
        // Deepest first; ties by index, so the fit is repeatable.
        candidates.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        let mut spheres: Vec<Sphere> = Vec::new();
        for &(index, d) in &candidates {
            if spheres.len() >= settings.max_spheres {
                break;
            }
            let [i, j, k] = volume.voxel_of(index);
            let centre = volume.position([i as f64, j as f64, k as f64]);
            let covered = spheres.iter().any(|s| vec3::norm(vec3::sub(centre, s.centre)) < s.radius_m);
            if !covered {
                spheres.push(Sphere { centre, radius_m: d as f64 });
            }
        }
        let mut capsules = Vec::new();
        for (i, s) in spheres.iter().enumerate() {
            for t in &spheres[i + 1..] {
                let gap = vec3::norm(vec3::sub(s.centre, t.centre));
                if gap < s.radius_m + t.radius_m && gap > 0.0 {
                    if let Some(c) = capsule_between(volume, s.centre, t.centre, settings.min_radius_m) {
                        capsules.push(c);
                    }
                }
            }
        }
        let boxes = spheres.iter().take(settings.max_boxes).filter_map(|s| grow_box(volume, s.centre)).collect();
        Self { spheres, capsules, boxes, bounds: volume.bounds() }
    }
}

/// The largest box of air grown layer by layer from the voxel at `centre`, or `None`
/// when that voxel itself has too little room.
fn grow_box(volume: &SdfVolume, centre: V3) -> Option<AirBox> {
    let s = volume.spacing;
    let needed = (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt() as f32;
    let c = volume.voxel_index(centre).map(|v| v.round() as usize);
    let (mut lo, mut hi) = (c, c);
    if volume.get(c[0], c[1], c[2]) < needed {
        return None;
    }
    // A layer is the face of the box one voxel further out along `axis`.
    let layer_is_air = |lo: [usize; 3], hi: [usize; 3], axis: usize, at: usize| {
        let (mut l, mut h) = (lo, hi);
        l[axis] = at;
        h[axis] = at;
        (l[2]..=h[2]).all(|k| (l[1]..=h[1]).all(|j| (l[0]..=h[0]).all(|i| volume.get(i, j, k) >= needed)))
    };
    let mut grew = true;
    while grew {
        grew = false;
        for axis in 0..3 {
            if lo[axis] > 0 && layer_is_air(lo, hi, axis, lo[axis] - 1) {
                lo[axis] -= 1;
                grew = true;
            }
            if hi[axis] + 1 < volume.dims[axis] && layer_is_air(lo, hi, axis, hi[axis] + 1) {
                hi[axis] += 1;
                grew = true;
            }
        }
    }
    let min = volume.position(lo.map(|v| v as f64));
    let max = volume.position(hi.map(|v| v as f64));
    Some(AirBox { min, max })
}

/// The widest capsule of air along `a`-`b`, if at least `min_radius_m` wide.
fn capsule_between(volume: &SdfVolume, a: V3, b: V3, min_radius_m: f64) -> Option<Capsule> {
    let step = volume.voxel_size() / 2.0;
    let length = vec3::norm(vec3::sub(b, a));
    let samples = (length / step).ceil() as usize + 1;
    let mut smallest = f64::INFINITY;
    for k in 0..samples {
        let p = vec3::add(a, vec3::scale(vec3::sub(b, a), k as f64 / (samples - 1).max(1) as f64));
        smallest = smallest.min(volume.trilinear(volume.voxel_index(p)).0);
    }
    // Between samples (at most `step` apart) the distance dips by at most half a step.
    let radius_m = smallest - step / 2.0;
    (radius_m >= min_radius_m).then_some(Capsule { a, b, radius_m })
}

impl DistanceField for PrimitiveField {
    fn bounds(&self) -> Bounds {
        self.bounds
    }

    fn eval_inside(&self, p: V3) -> (f64, V3) {
        if self.spheres.is_empty() {
            // No air at all: everything is tissue.
            return (-1.0, [0.0, 0.0, 1.0]);
        }
        let mut best = (f64::NEG_INFINITY, [0.0, 0.0, 1.0]);
        for s in &self.spheres {
            let r = vec3::sub(p, s.centre);
            let len = vec3::norm(r);
            let d = s.radius_m - len;
            if d > best.0 {
                // Towards the centre is away from the sphere's wall.
                let g = if len > 1e-12 { vec3::scale(r, -1.0 / len) } else { [0.0, 0.0, 1.0] };
                best = (d, g);
            }
        }
        for c in &self.capsules {
            let (d, g) = c.eval(p);
            if d > best.0 {
                best = (d, g);
            }
        }
        for b in &self.boxes {
            let (d, g) = b.eval(p);
            if d > best.0 {
                best = (d, g);
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ct_volume::mask::MaskSettings;
    use ct_volume::phantom::{head_phantom, PhantomSettings};

    fn phantom() -> SdfVolume {
        SdfVolume::from_scan(&head_phantom(&PhantomSettings::tiny()), &MaskSettings::default()).unwrap()
    }

    #[test]
    fn fitted_spheres_stay_in_air_and_never_claim_more_room_than_the_scan_has() {
        let volume = phantom();
        // The oral cavity and pharynx of the phantom, away from the outside air.
        let region = Bounds { min: [-0.03, -0.03, -0.12], max: [0.03, 0.07, -0.02] };
        let field =
            PrimitiveField::fit(&volume, &FitSettings { region, max_spheres: 24, min_radius_m: 0.004, max_boxes: 4 });
        assert!(!field.boxes.is_empty(), "boxes grow from the deepest spheres");
        assert!(field.spheres.len() >= 3, "{} spheres", field.spheres.len());
        assert!(!field.capsules.is_empty(), "overlapping spheres are joined by capsules");
        let mut inside = 0;
        for k in 0..volume.dims[2] {
            for j in 0..volume.dims[1] {
                for i in 0..volume.dims[0] {
                    let p = volume.position([i as f64, j as f64, k as f64]);
                    let (d, g) = field.eval_inside(p);
                    let truth = volume.get(i, j, k) as f64;
                    // Never more room than the scan: up to the half-voxel of the wall placement.
                    assert!(d <= truth + volume.voxel_size(), "voxel {i},{j},{k}: {d} > {truth}");
                    assert!((vec3::norm(g) - 1.0).abs() < 1e-9);
                    if d > 0.0 {
                        inside += 1;
                        assert!(truth > 0.0, "a sphere covers tissue at {i},{j},{k}");
                    }
                }
            }
        }
        assert!(inside > 50, "the spheres cover {inside} voxels");
    }

    #[test]
    fn the_same_qp_runs_on_the_fitted_spheres() {
        let volume = phantom();
        let region = Bounds { min: [-0.03, -0.03, -0.12], max: [0.03, 0.07, -0.02] };
        let field =
            PrimitiveField::fit(&volume, &FitSettings { region, max_spheres: 8, min_radius_m: 0.004, max_boxes: 0 });
        let settings = guidance::GuidanceSettings { d_safe_m: 0.002, time_limit_s: 1.0, ..Default::default() };
        let mut qp = guidance::GuidanceQp::point(0.0, settings).unwrap();
        let s = field.spheres[0];
        // At the centre of the largest sphere, pushing hard along +x: cut to the allowed rate.
        let out = qp.solve(&field, s.centre, [0.0, 0.0, 0.0, 1.0], [0.05, 0.0, 0.0], [0.0; 3]);
        let guidance::Outcome::Solved(sol) = out else { panic!("{out:?}") };
        let allowed = settings.eta_per_s * (s.radius_m - settings.d_safe_m);
        assert!(sol.v[0] <= allowed + 1e-5, "{} > {allowed}", sol.v[0]);
    }

    #[test]
    fn the_fit_is_repeatable_and_respects_its_limits() {
        let volume = phantom();
        let region = Bounds { min: [-0.03, -0.03, -0.12], max: [0.03, 0.07, -0.02] };
        let settings = FitSettings { region, max_spheres: 5, min_radius_m: 0.004, max_boxes: 2 };
        let a = PrimitiveField::fit(&volume, &settings);
        assert_eq!(a, PrimitiveField::fit(&volume, &settings));
        assert!(a.spheres.len() <= 5 && a.boxes.len() <= 2);
        assert!(a.spheres.iter().all(|s| s.radius_m >= 0.004));
        assert!(a.spheres.windows(2).all(|w| w[0].radius_m >= w[1].radius_m), "largest first");
    }
}

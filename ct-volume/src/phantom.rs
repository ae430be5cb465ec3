//! A procedural head-and-neck CT phantom: skin and soft tissue, skull and mandible bone,
//! brain, an open mouth leading to the oral cavity over the tongue, the pharynx and the
//! airway down to the larynx, plus enclosed sinus pockets (which the mask's
//! outside-connectivity rule must remove). Realistic HU values, partial-volume blur at
//! every boundary (each shape's edge is a ramp one voxel wide), Gaussian CT-like noise,
//! anisotropic spacing, deterministic from a seed, any size from a few thousand voxels
//! (tests) to 512 x 512 x 350 (benchmarks).
//!
//! Frame: `patient` (RAS, metres) with the origin near the centre of the head: x towards
//! the patient's right, y anterior (the face), z superior (the top of the head).

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;

use crate::volume::{Affine, Volume};
use crate::CtScan;

/// HU values of the phantom's materials.
pub mod hu {
    pub const AIR: f32 = -1000.0;
    pub const FAT: f32 = -90.0;
    pub const SOFT_TISSUE: f32 = 45.0;
    pub const BRAIN: f32 = 32.0;
    pub const BONE: f32 = 900.0;
}

/// Size and randomness of a phantom.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhantomSettings {
    /// Voxels along x, y, z.
    pub dims: [usize; 3],
    /// Standard deviation of the Gaussian noise, HU.
    pub noise_hu: f32,
    pub seed: u64,
}

impl PhantomSettings {
    /// The field of view, metres: the whole head and neck.
    pub const FIELD_OF_VIEW: [f64; 3] = [0.20, 0.26, 0.32];
    /// Lower corner of the field of view, metres.
    pub const LOWER_CORNER: [f64; 3] = [-0.10, -0.13, -0.17];

    /// A tiny phantom for unit tests (40 x 52 x 40, 5 x 5 x 7.5 mm).
    pub fn tiny() -> Self {
        Self { dims: [40, 52, 40], noise_hu: 10.0, seed: 1 }
    }

    /// A small phantom for integration tests and the demo (100 x 130 x 100, 2 x 2 x 3.2 mm).
    pub fn small() -> Self {
        Self { dims: [100, 130, 100], noise_hu: 12.0, seed: 1 }
    }

    /// The benchmark size, 512 x 512 x 350 (0.39 x 0.51 x 0.91 mm).
    pub fn large() -> Self {
        Self { dims: [512, 512, 350], noise_hu: 15.0, seed: 1 }
    }

    /// Voxel spacing in metres: the field of view over the voxel counts.
    pub fn spacing(&self) -> [f64; 3] {
        [0, 1, 2].map(|a| Self::FIELD_OF_VIEW[a] / self.dims[a] as f64)
    }
}

/// Signed distance-like value of a shape: negative inside, positive outside, in metres
/// (exact for spheres, a close approximation for ellipsoids and capsules).
trait Shape: Sync {
    fn sd(&self, p: [f64; 3]) -> f64;
}

struct Ellipsoid {
    centre: [f64; 3],
    radii: [f64; 3],
}

impl Shape for Ellipsoid {
    fn sd(&self, p: [f64; 3]) -> f64 {
        // Scaled-sphere approximation: (|q| - 1) * min radius, q the normalised offset.
        let q = [0, 1, 2].map(|a| (p[a] - self.centre[a]) / self.radii[a]);
        let r = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt();
        (r - 1.0) * self.radii.iter().cloned().fold(f64::INFINITY, f64::min)
    }
}

struct Capsule {
    a: [f64; 3],
    b: [f64; 3],
    radius: f64,
}

impl Shape for Capsule {
    fn sd(&self, p: [f64; 3]) -> f64 {
        let ab = [0, 1, 2].map(|c| self.b[c] - self.a[c]);
        let ap = [0, 1, 2].map(|c| p[c] - self.a[c]);
        let t = ((ap[0] * ab[0] + ap[1] * ab[1] + ap[2] * ab[2]) / (ab[0] * ab[0] + ab[1] * ab[1] + ab[2] * ab[2]))
            .clamp(0.0, 1.0);
        let d = [0, 1, 2].map(|c| ap[c] - t * ab[c]);
        (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() - self.radius
    }
}

/// The anatomy, in the order materials are painted.
struct Anatomy {
    head: Ellipsoid,
    neck: Capsule,
    skull_outer: Ellipsoid,
    skull_inner: Ellipsoid,
    mandible: Capsule,
    mandible_left: Capsule,
    mandible_right: Capsule,
    mouth: Ellipsoid,
    oral_cavity: Ellipsoid,
    tongue: Ellipsoid,
    pharynx: Capsule,
    larynx: Capsule,
    sinus_left: Ellipsoid,
    sinus_right: Ellipsoid,
}

impl Anatomy {
    fn new() -> Self {
        Self {
            head: Ellipsoid { centre: [0.0, 0.0, 0.02], radii: [0.075, 0.1, 0.115] },
            neck: Capsule { a: [0.0, -0.015, -0.06], b: [0.0, -0.01, -0.2], radius: 0.055 },
            skull_outer: Ellipsoid { centre: [0.0, -0.005, 0.045], radii: [0.069, 0.09, 0.085] },
            skull_inner: Ellipsoid { centre: [0.0, -0.005, 0.045], radii: [0.062, 0.083, 0.078] },
            mandible: Capsule { a: [-0.03, 0.07, -0.07], b: [0.03, 0.07, -0.07], radius: 0.007 },
            mandible_left: Capsule { a: [-0.03, 0.07, -0.07], b: [-0.055, 0.0, -0.05], radius: 0.007 },
            mandible_right: Capsule { a: [0.03, 0.07, -0.07], b: [0.055, 0.0, -0.05], radius: 0.007 },
            mouth: Ellipsoid { centre: [0.0, 0.095, -0.045], radii: [0.022, 0.02, 0.009] },
            oral_cavity: Ellipsoid { centre: [0.0, 0.045, -0.045], radii: [0.027, 0.05, 0.016] },
            tongue: Ellipsoid { centre: [0.0, 0.035, -0.064], radii: [0.024, 0.045, 0.016] },
            pharynx: Capsule { a: [0.0, -0.002, -0.03], b: [0.0, -0.008, -0.1], radius: 0.012 },
            larynx: Capsule { a: [0.0, -0.008, -0.1], b: [0.0, 0.004, -0.18], radius: 0.008 },
            sinus_left: Ellipsoid { centre: [-0.028, 0.06, -0.005], radii: [0.013, 0.016, 0.014] },
            sinus_right: Ellipsoid { centre: [0.028, 0.06, -0.005], radii: [0.013, 0.016, 0.014] },
        }
    }

    /// The noise-free HU at `p`, with each edge blurred over `blur` metres.
    fn hu(&self, p: [f64; 3], blur: f64) -> f32 {
        // Fraction of the voxel inside a shape: a linear ramp across its surface.
        let inside = |sd: f64| (0.5 - sd / blur).clamp(0.0, 1.0) as f32;
        let mix = |v: f32, material: f32, w: f32| v + (material - v) * w;
        let body = inside(self.head.sd(p).min(self.neck.sd(p)));
        let mut v = mix(hu::AIR, hu::FAT, body);
        // Soft tissue under a fat layer about 4 mm thick.
        let core = inside(self.head.sd(p).min(self.neck.sd(p)) + 0.004);
        v = mix(v, hu::SOFT_TISSUE, core);
        let skull = inside(self.skull_outer.sd(p)) * (1.0 - inside(self.skull_inner.sd(p)));
        let upper = ((p[2] + 0.02) / blur).clamp(0.0, 1.0) as f32;
        v = mix(v, hu::BONE, skull * upper);
        v = mix(v, hu::BRAIN, inside(self.skull_inner.sd(p)) * upper);
        let jaw = self.mandible.sd(p).min(self.mandible_left.sd(p)).min(self.mandible_right.sd(p));
        v = mix(v, hu::BONE, inside(jaw));
        // The airway: mouth opening, oral cavity over the tongue, pharynx, larynx.
        let cavity = self.oral_cavity.sd(p).max(-self.tongue.sd(p));
        let airway = self.mouth.sd(p).min(cavity).min(self.pharynx.sd(p)).min(self.larynx.sd(p));
        v = mix(v, hu::AIR, inside(airway));
        // Sinus pockets: air enclosed by tissue, unreachable from outside.
        v = mix(v, hu::AIR, inside(self.sinus_left.sd(p).min(self.sinus_right.sd(p))));
        v
    }
}

/// Builds the phantom.
pub fn head_phantom(settings: &PhantomSettings) -> CtScan {
    let dims = settings.dims;
    let spacing = settings.spacing();
    let origin = [0, 1, 2].map(|a| PhantomSettings::LOWER_CORNER[a] + 0.5 * spacing[a]);
    let affine = Affine::diagonal(spacing, origin);
    let anatomy = Anatomy::new();
    let blur = spacing.iter().cloned().fold(0.0, f64::max);
    let slab = dims[0] * dims[1];
    let mut data = vec![0f32; slab * dims[2]];
    let noise =
        Normal::new(0.0f32, settings.noise_hu.max(0.0)).unwrap_or_else(|_| Normal::new(0.0, 0.0).expect("zero noise"));
    data.par_chunks_mut(slab).enumerate().for_each(|(k, slice)| {
        // One generator per slice, seeded from the seed and the slice index, so the
        // result does not depend on the thread count.
        let mut rng = ChaCha8Rng::seed_from_u64(settings.seed ^ (k as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15));
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                let p = affine.to_patient([i as f64, j as f64, k as f64]);
                slice[i + dims[0] * j] = anatomy.hu(p, blur) + noise.sample(&mut rng);
            }
        }
    });
    Volume { dims, data, affine }
}

/// The phantom's airway as exact geometry, for tests: true where the noise-free phantom
/// is reachable air.
pub fn is_reachable_air(p: [f64; 3]) -> bool {
    let a = Anatomy::new();
    let body = a.head.sd(p).min(a.neck.sd(p)) < 0.0;
    let cavity = a.oral_cavity.sd(p).max(-a.tongue.sd(p));
    let airway = a.mouth.sd(p).min(cavity).min(a.pharynx.sd(p)).min(a.larynx.sd(p)) < 0.0;
    !body || airway
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mask::{air_mask, MaskSettings};

    #[test]
    fn the_phantom_is_deterministic_from_its_seed() {
        let a = head_phantom(&PhantomSettings::tiny());
        let b = head_phantom(&PhantomSettings::tiny());
        assert_eq!(a, b);
        let c = head_phantom(&PhantomSettings { seed: 2, ..PhantomSettings::tiny() });
        assert_ne!(a.data, c.data);
    }

    #[test]
    fn materials_have_realistic_values() {
        let s = PhantomSettings { noise_hu: 0.0, ..PhantomSettings::small() };
        let scan = head_phantom(&s);
        let at = |p: [f64; 3]| {
            let v = scan.affine.to_voxel_canonical(p).map(|x| x.round() as usize);
            scan.get(v[0], v[1], v[2])
        };
        assert_eq!(at([0.09, 0.12, 0.1]), hu::AIR, "outside the head");
        assert!((at([0.0, 0.0, 0.06]) - hu::BRAIN).abs() < 1.0, "brain");
        assert!((at([0.0, 0.04, -0.042]) - hu::AIR).abs() < 1.0, "oral cavity");
        assert!((at([0.0, -0.005, -0.07]) - hu::AIR).abs() < 1.0, "pharynx");
        assert!((at([0.0, 0.03, -0.075]) - hu::SOFT_TISSUE).abs() < 1.0, "tongue");
        assert!(at([0.0, -0.005, 0.045 + 0.0815]) > 500.0, "skull");
    }

    #[test]
    fn the_airway_is_open_to_the_outside_and_the_sinuses_are_not() {
        let scan = head_phantom(&PhantomSettings::small());
        let (mask, stats) = air_mask(&scan, &MaskSettings::default());
        assert!(stats.enclosed_air_removed > 100, "sinuses removed: {}", stats.enclosed_air_removed);
        let at = |p: [f64; 3]| {
            let v = mask.affine.to_voxel_canonical(p).map(|x| x.round() as usize);
            mask.get(v[0], v[1], v[2])
        };
        assert!(at([0.0, 0.045, -0.042]), "oral cavity reachable");
        assert!(at([0.0, -0.006, -0.08]), "pharynx reachable");
        assert!(!at([-0.028, 0.06, -0.005]), "sinus removed");
        // Against the exact geometry, almost every voxel agrees (the rest is edge blur).
        let mut wrong = 0;
        for k in 0..mask.dims[2] {
            for j in 0..mask.dims[1] {
                for i in 0..mask.dims[0] {
                    let p = mask.affine.to_patient([i as f64, j as f64, k as f64]);
                    wrong += (mask.get(i, j, k) != is_reachable_air(p)) as usize;
                }
            }
        }
        assert!((wrong as f64) < 0.02 * mask.len() as f64, "{wrong} voxels disagree");
    }

    #[test]
    fn the_phantom_has_anisotropic_spacing() {
        let s = PhantomSettings::large().spacing();
        assert!(s[0] < s[2] && s[1] < s[2]);
    }
}

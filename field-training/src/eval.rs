//! Honest accuracy of a field against the exact distance volume (the source method's
//! Table I): distance error (mean, p99, max; voxels and millimetres) and gradient error
//! (norm of the difference to the volume's own gradient) on every air voxel of the
//! evaluation band and on random off-grid points in it; or, for the certified error,
//! at the same points against the scan's wall itself ([`evaluate_against_wall`]). Every
//! value goes through the field's public query path.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use neural_field::{AnyField, DistanceField, SdfVolume};

/// What to evaluate on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EvalSettings {
    /// The band: air voxels with `0 < d <= band_m`, metres.
    pub band_m: f64,
    /// Random points jittered off the band's voxels.
    pub off_grid_points: usize,
    /// Evaluate a random subset of this many band voxels instead of all of them (for
    /// the slow reference MLP; the report says how many were used).
    pub max_band_voxels: Option<usize>,
    pub seed: u64,
}

impl Default for EvalSettings {
    fn default() -> Self {
        Self { band_m: 0.02, off_grid_points: 200_000, max_band_voxels: None, seed: 7 }
    }
}

/// Errors over one set of points.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ErrorStats {
    pub points: u64,
    pub distance_mean_m: f64,
    pub distance_p99_m: f64,
    pub distance_max_m: f64,
    pub distance_mean_voxels: f64,
    pub distance_p99_voxels: f64,
    pub distance_max_voxels: f64,
    pub gradient_mean: f64,
    pub gradient_max: f64,
    /// 99th percentile of the angle between the field's gradient and the reference's,
    /// degrees (absent in tables written before it existed).
    #[serde(default)]
    pub gradient_angle_p99_deg: f64,
}

/// The evaluation table of one model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub model: proto::ModelKind,
    pub parameter_bytes: u64,
    /// Bytes of the distance volume as float32, for comparison.
    pub volume_bytes: u64,
    pub band_m: f64,
    /// The voxel unit: the smallest voxel step, metres.
    pub voxel_size_m: f64,
    pub on_voxels: ErrorStats,
    pub off_grid: ErrorStats,
    /// Seed of the off-grid points (and of the voxel subset, when one was drawn).
    #[serde(default)]
    pub seed: u64,
    /// Judged against the scan's wall (the exact isosurface distance), not the volume.
    #[serde(default)]
    pub against_wall: bool,
    pub seconds: f64,
}

impl EvalReport {
    /// The largest distance error found, on the band's voxels or between them, metres:
    /// the certified error (S8's epsilon) the manifest carries.
    pub fn certified_error_m(&self) -> f64 {
        self.on_voxels.distance_max_m.max(self.off_grid.distance_max_m)
    }

    /// The manifest's accuracy record (the on-voxel figures and the certified error).
    pub fn accuracy(&self) -> proto::FieldAccuracy {
        let s = &self.on_voxels;
        proto::FieldAccuracy {
            band_m: self.band_m,
            voxel_size_m: self.voxel_size_m,
            distance_mean_m: s.distance_mean_m,
            distance_p99_m: s.distance_p99_m,
            distance_max_m: s.distance_max_m,
            gradient_mean: s.gradient_mean,
            gradient_max: s.gradient_max,
            points_evaluated: s.points,
            certified_error_m: Some(self.certified_error_m()),
            certification: Some(proto::Certification {
                band_voxels: self.on_voxels.points,
                off_grid_points: self.off_grid.points,
                seed: self.seed,
                method: if self.against_wall {
                    proto::CertificationMethod::SampledMaximumAgainstIsosurface
                } else {
                    proto::CertificationMethod::SampledMaximum
                },
            }),
            gradient_angle_p99_deg: Some(self.off_grid.gradient_angle_p99_deg),
        }
    }

    /// The table as a person reads it.
    pub fn table(&self) -> String {
        let mut out = format!(
            "model {:?}: {:.2} MB of parameters (distance volume {:.2} MB); band: air within {:.1} mm of the wall; 1 voxel = {:.3} mm; against {}\n",
            self.model,
            self.parameter_bytes as f64 / 1e6,
            self.volume_bytes as f64 / 1e6,
            self.band_m * 1e3,
            self.voxel_size_m * 1e3,
            if self.against_wall { "the scan's isosurface" } else { "the distance volume" }
        );
        out +=
            "points         count    distance mean / p99 / max (voxel)   (mm)                    gradient mean / max\n";
        for (name, s) in [("band voxels", &self.on_voxels), ("off-grid", &self.off_grid)] {
            out += &format!(
                "{name:<12} {:>9}    {:.3} / {:.3} / {:.3}               {:.3} / {:.3} / {:.3}     {:.3} / {:.3}\n",
                s.points,
                s.distance_mean_voxels,
                s.distance_p99_voxels,
                s.distance_max_voxels,
                s.distance_mean_m * 1e3,
                s.distance_p99_m * 1e3,
                s.distance_max_m * 1e3,
                s.gradient_mean,
                s.gradient_max
            );
        }
        out
    }
}

/// Evaluates `field` against `volume`.
pub fn evaluate(field: &AnyField, volume: &SdfVolume, settings: &EvalSettings) -> EvalReport {
    evaluate_with(field, volume, None, settings)
}

/// [`evaluate`] at the same points (the band voxels of `volume` and random points
/// between them), each judged by `wall`, the exact distance to the scan's threshold
/// isosurface ([`neural_field::WallField`]), instead of the volume: the error a field has
/// against where the scan shows the wall, voxel staircase included. Its largest is the
/// certified error S8's epsilon is taken from. On the voxels of a volume made from
/// that wall ([`SdfVolume::wall_exact`]) the volume's values are the wall's, and are
/// read instead of searched (the gradients there are the volume's central
/// differences, as in [`evaluate`]); `wall` must be the wall of the same scan.
pub fn evaluate_against_wall(
    field: &AnyField,
    volume: &SdfVolume,
    wall: &neural_field::WallField,
    settings: &EvalSettings,
) -> EvalReport {
    evaluate_with(field, volume, Some(wall), settings)
}

fn evaluate_with(
    field: &AnyField,
    volume: &SdfVolume,
    wall: Option<&neural_field::WallField>,
    settings: &EvalSettings,
) -> EvalReport {
    let start = std::time::Instant::now();
    let band = volume.band_voxels(settings.band_m);
    let voxel = volume.voxel_size();
    let mut rng = ChaCha8Rng::seed_from_u64(settings.seed);
    let evaluated: Vec<u32> = match settings.max_band_voxels {
        Some(n) if n < band.len() => (0..n).map(|_| band[rng.random_range(0..band.len())]).collect(),
        _ => band.clone(),
    };
    // The wall's distance and gradient at the point of voxel index `ijk`.
    let at_wall = |wall: &neural_field::WallField, ijk: [f64; 3]| {
        let (d, g) = wall.eval_inside(volume.position(ijk));
        (ijk, d, g)
    };
    // A volume made from the wall is the wall's exact distance on its voxels in the
    // band: searching the wall again there would cost tens of seconds on a head and
    // give the same numbers.
    let wall_on_voxels = volume.wall_exact.is_some_and(|exact| settings.band_m <= exact.air_m);
    let on_voxels = stats(
        &evaluated,
        |&index| {
            let [i, j, k] = volume.voxel_of(index as usize);
            let ijk = [i as f64, j as f64, k as f64];
            match wall {
                Some(wall) if !wall_on_voxels => at_wall(wall, ijk),
                _ => (ijk, volume.data[index as usize] as f64, volume.voxel_gradient(i, j, k)),
            }
        },
        field,
        volume,
        voxel,
    );
    let max = volume.dims.map(|n| (n - 1) as f64);
    // Each point with the band voxel it was jittered from.
    let off: Vec<([f64; 3], u32)> = if band.is_empty() {
        Vec::new()
    } else {
        (0..settings.off_grid_points)
            .map(|_| {
                let index = band[rng.random_range(0..band.len())];
                let v = volume.voxel_of(index as usize);
                ([0, 1, 2].map(|a| (v[a] as f64 + rng.random_range(-0.5..0.5)).clamp(0.0, max[a])), index)
            })
            .collect()
    };
    let off_grid = stats(
        &off,
        |&(ijk, index)| match wall {
            // The wall is its voxel's distance plus the jitter away at most (the distance
            // is 1-Lipschitz): the search starts from that bound.
            Some(wall) if wall_on_voxels => {
                let p = volume.position(ijk);
                let from = volume.position(volume.voxel_of(index as usize).map(|x| x as f64));
                let jitter = (0..3).map(|a| (p[a] - from[a]).powi(2)).sum::<f64>().sqrt();
                let (d, g) = wall.eval_within(p, (volume.data[index as usize] as f64).abs() + jitter);
                (ijk, d, g)
            }
            Some(wall) => at_wall(wall, ijk),
            None => (ijk, volume.trilinear(ijk).0, volume.interpolated_gradient(ijk)),
        },
        field,
        volume,
        voxel,
    );
    EvalReport {
        model: field.kind(),
        parameter_bytes: field.parameter_bytes() as u64,
        volume_bytes: (volume.data.len() * 4) as u64,
        band_m: settings.band_m,
        voxel_size_m: voxel,
        on_voxels,
        off_grid,
        seed: settings.seed,
        against_wall: wall.is_some(),
        seconds: start.elapsed().as_secs_f64(),
    }
}

fn stats<T: Sync>(
    points: &[T],
    truth: impl Fn(&T) -> ([f64; 3], f64, [f64; 3]) + Sync,
    field: &AnyField,
    volume: &SdfVolume,
    voxel: f64,
) -> ErrorStats {
    let errors: Vec<(f32, f32, f32)> = points
        .par_chunks(512)
        .flat_map_iter(|chunk| {
            let mut p = [[0.0; 3]; 512];
            let mut d = [0.0; 512];
            let mut g = [[0.0; 3]; 512];
            let mut want = [(0.0, [0.0; 3]); 512];
            for (n, item) in chunk.iter().enumerate() {
                let (ijk, dt, gt) = truth(item);
                p[n] = volume.position(ijk);
                want[n] = (dt, gt);
            }
            let n = chunk.len();
            field.query(&p[..n], &mut d[..n], &mut g[..n]).expect("band points are finite");
            (0..n)
                .map(|i| {
                    let (dt, gt) = want[i];
                    let ge = ((g[i][0] - gt[0]).powi(2) + (g[i][1] - gt[1]).powi(2) + (g[i][2] - gt[2]).powi(2)).sqrt();
                    ((d[i] - dt).abs() as f32, ge as f32, angle_deg(g[i], gt) as f32)
                })
                .collect::<Vec<_>>()
        })
        .collect();
    let n = errors.len();
    if n == 0 {
        return ErrorStats {
            points: 0,
            distance_mean_m: 0.0,
            distance_p99_m: 0.0,
            distance_max_m: 0.0,
            distance_mean_voxels: 0.0,
            distance_p99_voxels: 0.0,
            distance_max_voxels: 0.0,
            gradient_mean: 0.0,
            gradient_max: 0.0,
            gradient_angle_p99_deg: 0.0,
        };
    }
    let mean = errors.iter().map(|e| e.0 as f64).sum::<f64>() / n as f64;
    let max = errors.iter().map(|e| e.0 as f64).fold(0.0, f64::max);
    let g_mean = errors.iter().map(|e| e.1 as f64).sum::<f64>() / n as f64;
    let g_max = errors.iter().map(|e| e.1 as f64).fold(0.0, f64::max);
    let mut distances: Vec<f32> = errors.iter().map(|e| e.0).collect();
    let rank = ((n as f64 * 0.99).ceil() as usize).clamp(1, n) - 1;
    let (_, p99, _) = distances.select_nth_unstable_by(rank, f32::total_cmp);
    let p99 = *p99 as f64;
    let mut angles: Vec<f32> = errors.iter().map(|e| e.2).collect();
    let (_, angle_p99, _) = angles.select_nth_unstable_by(rank, f32::total_cmp);
    let angle_p99 = *angle_p99 as f64;
    ErrorStats {
        points: n as u64,
        distance_mean_m: mean,
        distance_p99_m: p99,
        distance_max_m: max,
        distance_mean_voxels: mean / voxel,
        distance_p99_voxels: p99 / voxel,
        distance_max_voxels: max / voxel,
        gradient_mean: g_mean,
        gradient_max: g_max,
        gradient_angle_p99_deg: angle_p99,
    }
}

/// The angle between two vectors, degrees; 90 when either is zero (no direction at all).
pub(crate) fn angle_deg(a: [f64; 3], b: [f64; 3]) -> f64 {
    let na = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    let nb = (b[0] * b[0] + b[1] * b[1] + b[2] * b[2]).sqrt();
    if na == 0.0 || nb == 0.0 {
        return 90.0;
    }
    ((a[0] * b[0] + a[1] * b[1] + a[2] * b[2]) / (na * nb)).clamp(-1.0, 1.0).acos().to_degrees()
}

#[cfg(test)]
mod tests {
    use super::*;
    use neural_field::sdf_volume::testing::sphere;
    use neural_field::GridField;

    #[test]
    fn against_the_wall_the_voxel_grid_is_off_by_its_staircase_and_the_manifest_says_so() {
        use ct_volume::exact::{scan, ExactShape, ScannerSettings};
        use ct_volume::mask::MaskSettings;
        let ct = scan(ExactShape::Tube, &ScannerSettings { spacing_m: [0.002; 3], noise_hu: 0.0, seed: 1 });
        let volume = SdfVolume::from_scan_voxel_boxes(&ct, &MaskSettings::default()).unwrap();
        let field = AnyField::Grid(GridField::new(volume.clone()));
        let wall = neural_field::WallField::new(&ct, &MaskSettings::default()).unwrap();
        let settings = EvalSettings { band_m: 0.01, off_grid_points: 2000, max_band_voxels: None, seed: 1 };
        let own = evaluate(&field, &volume, &settings);
        let against_wall = evaluate_against_wall(&field, &volume, &wall, &settings);
        assert!(own.on_voxels.distance_max_m < 1e-7, "{:?}", own.on_voxels);
        assert_eq!(against_wall.on_voxels.points, own.on_voxels.points, "the same points");
        // The box convention reads the wall up to most of a 2 mm voxel away.
        assert!(against_wall.certified_error_m() > 0.0008, "{}", against_wall.certified_error_m());
        assert_eq!(
            against_wall.accuracy().certification.map(|c| c.method),
            Some(proto::CertificationMethod::SampledMaximumAgainstIsosurface)
        );
        assert_eq!(own.accuracy().certification.map(|c| c.method), Some(proto::CertificationMethod::SampledMaximum));
        assert!(against_wall.table().contains("against the scan's isosurface"));
    }

    #[test]
    fn a_volume_made_from_the_wall_is_the_wall_on_its_voxels_and_reads_the_same_as_searching_it() {
        use ct_volume::exact::{scan, ExactShape, ScannerSettings};
        use ct_volume::mask::MaskSettings;
        let ct = scan(ExactShape::Bend, &ScannerSettings { spacing_m: [0.002, 0.002, 0.003], noise_hu: 20.0, seed: 2 });
        let wall = neural_field::WallField::new(&ct, &MaskSettings::default()).unwrap();
        let volume = wall.volume().unwrap();
        let boxes = SdfVolume::from_scan_voxel_boxes(&ct, &MaskSettings::default()).unwrap();
        let settings = EvalSettings { band_m: 0.01, off_grid_points: 3000, max_band_voxels: None, seed: 4 };
        let of_wall = evaluate_against_wall(&AnyField::Grid(GridField::new(volume.clone())), &volume, &wall, &settings);
        let searched = {
            let mut unmarked = volume.clone();
            unmarked.wall_exact = None;
            evaluate_against_wall(&AnyField::Grid(GridField::new(volume.clone())), &unmarked, &wall, &settings)
        };
        assert!(of_wall.on_voxels.points > 300, "{}", of_wall.on_voxels.points);
        assert!(of_wall.on_voxels.distance_max_m < 1e-7, "{:?}", of_wall.on_voxels);
        assert!(searched.on_voxels.distance_max_m < 1e-7, "the search agrees: {:?}", searched.on_voxels);
        assert_eq!(of_wall.off_grid, searched.off_grid, "off the grid the wall is searched either way");
        // The wall volume's interpolation is nearer the wall than the voxel boxes' (on a
        // 2 x 2 x 3 mm grid both still miss the tube's ridge and bumps between voxels).
        let of_boxes = evaluate_against_wall(&AnyField::Grid(GridField::new(boxes.clone())), &boxes, &wall, &settings);
        assert!(of_boxes.on_voxels.distance_max_m > 0.0008, "{:?}", of_boxes.on_voxels);
        assert!(
            of_wall.certified_error_m() < of_boxes.certified_error_m()
                && of_wall.off_grid.distance_mean_m < of_boxes.off_grid.distance_mean_m,
            "{:.3} mm against {:.3} mm",
            of_wall.certified_error_m() * 1e3,
            of_boxes.certified_error_m() * 1e3
        );
    }

    #[test]
    fn the_grid_field_is_exact_on_the_band_voxels() {
        let v = sphere(24, 0.002, 0.018);
        let field = AnyField::Grid(GridField::new(v.clone()));
        let report =
            evaluate(&field, &v, &EvalSettings { band_m: 0.01, off_grid_points: 1000, max_band_voxels: None, seed: 1 });
        assert!(report.on_voxels.points > 100);
        assert!(report.on_voxels.distance_max_m < 1e-7, "{:?}", report.on_voxels);
        assert_eq!(report.off_grid.points, 1000);
        assert!(report.off_grid.distance_max_m < 1e-7);
        assert!(report.table().contains("band voxels"));
    }
}

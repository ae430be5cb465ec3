//! A field judged against exact geometry ([`ct_volume::exact`]): at random off-grid
//! points of the air band, its distance error (mm and voxels), the angle between its
//! gradient and the exact one (degrees; apart near the medial axis, where the exact
//! gradient is undefined), and how far its gradient's norm is from 1, per band of true
//! distance. Every value goes through the field's public query path.
//!
//! Which points count: air within the band whose nearest wall point lies at least one
//! voxel inside the grid, so the scan saw the wall the point is measured against (a
//! lumen leaves the cube, and past its faces the distance transform has no wall).
//! Near the medial axis means within about a voxel of it: one of the six points a voxel
//! step away (the largest step) has an exact gradient more than 45 degrees from the
//! point's own.

use ct_volume::exact::ExactShape;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::eval::angle_deg;
use neural_field::{Bounds, DistanceField};

/// The bands of true distance the table is split into, millimetres.
pub const BANDS_MM: [(f64, f64); 4] = [(0.0, 2.0), (2.0, 5.0), (5.0, 10.0), (10.0, 20.0)];

/// Where and how densely to measure.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExactEvalSettings {
    /// Air within this distance of the wall, metres.
    pub band_m: f64,
    /// Points to measure at.
    pub points: usize,
    pub seed: u64,
}

impl Default for ExactEvalSettings {
    fn default() -> Self {
        Self { band_m: 0.02, points: 200_000, seed: 11 }
    }
}

/// Mean, 99th percentile and largest of a set of values.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Spread {
    pub count: u64,
    pub mean: f64,
    pub p99: f64,
    pub max: f64,
}

impl Spread {
    pub fn of(values: &mut [f64]) -> Self {
        let count = values.len();
        if count == 0 {
            return Self::default();
        }
        let mean = values.iter().sum::<f64>() / count as f64;
        let max = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let rank = ((count as f64 * 0.99).ceil() as usize).clamp(1, count) - 1;
        let (_, p99, _) = values.select_nth_unstable_by(rank, f64::total_cmp);
        Self { count: count as u64, mean, p99: *p99, max }
    }
}

/// One band of true distance (or all of them).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BandRow {
    pub from_mm: f64,
    pub to_mm: f64,
    /// |field - exact|, millimetres.
    pub distance_mm: Spread,
    /// Mean of field - exact, millimetres: negative where the field reads the wall
    /// nearer than it is (conservative), positive where farther.
    pub bias_mm: f64,
    /// The largest field - exact, millimetres (0 when the field never reads farther):
    /// the overestimate a clearance could lose.
    pub overestimate_max_mm: f64,
    /// Angle between the field's gradient and the exact one, degrees, at points more
    /// than about a voxel from the medial axis.
    pub angle_away_deg: Spread,
    /// The same within about a voxel of the medial axis.
    pub angle_near_deg: Spread,
    /// | |field gradient| - 1 |.
    pub norm_error: Spread,
}

/// The table of one field against one shape.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExactReport {
    pub shape: String,
    pub spacing_m: [f64; 3],
    /// The voxel unit of the table: the smallest step, metres.
    pub voxel_m: f64,
    pub band_m: f64,
    /// Random points drawn, and how many of them were in the band and counted.
    pub drawn: u64,
    pub counted: u64,
    pub bands: Vec<BandRow>,
    pub all: BandRow,
}

impl ExactReport {
    /// The table as a person reads it: per band, the distance error in mm and voxels,
    /// the gradient's angle away from and near the medial axis, and its norm.
    pub fn table(&self) -> String {
        let s = self.spacing_m.map(|v| v * 1e3);
        let mut out = format!(
            "exact {}: {:.2} x {:.2} x {:.2} mm voxels (1 voxel = {:.2} mm), {} of {} random points in the band\n",
            self.shape,
            s[0],
            s[1],
            s[2],
            self.voxel_m * 1e3,
            self.counted,
            self.drawn
        );
        out += "true d (mm)   points   distance error mean / p99 / max mm (voxel)           bias   over   angle away: points mean / p99 deg   near: points mean / p99 deg   | |g|-1 | mean / p99\n";
        let v = self.voxel_m * 1e3;
        let labelled = self.bands.iter().map(|row| (format!("{:.0}-{:.0}", row.from_mm, row.to_mm), row));
        for (band, row) in labelled.chain(std::iter::once(("all".to_owned(), &self.all))) {
            let d = &row.distance_mm;
            out += &format!(
                "{band:<10} {:>9}   {:.3} / {:.3} / {:.3} ({:.3} / {:.3} / {:.3})   {:>+6.3} {:>6.3}   {:>9} {:>6.2} / {:>6.2}   {:>9} {:>6.2} / {:>6.2}   {:.3} / {:.3}\n",
                d.count,
                d.mean,
                d.p99,
                d.max,
                d.mean / v,
                d.p99 / v,
                d.max / v,
                row.bias_mm,
                row.overestimate_max_mm,
                row.angle_away_deg.count,
                row.angle_away_deg.mean,
                row.angle_away_deg.p99,
                row.angle_near_deg.count,
                row.angle_near_deg.mean,
                row.angle_near_deg.p99,
                row.norm_error.mean,
                row.norm_error.p99,
            );
        }
        out
    }
}

/// One measured point.
struct Sample {
    true_mm: f64,
    /// field - exact.
    signed_error_mm: f64,
    angle_deg: f64,
    near_medial: bool,
    norm_error: f64,
}

/// Measures `field` against `shape` on the grid `bounds` of a scan with voxel steps
/// `spacing_m`.
pub fn evaluate_exact(
    field: &dyn DistanceField,
    shape: ExactShape,
    bounds: Bounds,
    spacing_m: [f64; 3],
    settings: &ExactEvalSettings,
) -> ExactReport {
    let step = spacing_m.iter().copied().fold(0.0, f64::max);
    let inner = Bounds { min: bounds.min.map(|v| v + step), max: bounds.max.map(|v| v - step) };
    let inside = |p: [f64; 3]| (0..3).all(|a| p[a] >= inner.min[a] && p[a] <= inner.max[a]);
    let mut rng = ChaCha8Rng::seed_from_u64(settings.seed);
    let mut points = Vec::with_capacity(settings.points);
    let mut truth = Vec::with_capacity(settings.points);
    let mut drawn = 0u64;
    // Bounded: a shape whose band is under a thousandth of the cube gets fewer points.
    let attempts = settings.points as u64 * 1000;
    while points.len() < settings.points && drawn < attempts {
        drawn += 1;
        let p = [0, 1, 2].map(|a| rng.random_range(bounds.min[a]..=bounds.max[a]));
        let exact = shape.distance(p);
        if exact.distance <= 0.0 || exact.distance > settings.band_m {
            continue;
        }
        let wall = [0, 1, 2].map(|a| p[a] - exact.distance * exact.gradient[a]);
        if !inside(wall) {
            continue;
        }
        let near_medial = [0, 1, 2].iter().any(|&a| {
            [-step, step].iter().any(|&h| {
                let mut q = p;
                q[a] += h;
                angle_deg(exact.gradient, shape.distance(q).gradient) > 45.0
            })
        });
        points.push(p);
        truth.push((exact, near_medial));
    }
    let mut distances = vec![0.0; points.len()];
    let mut gradients = vec![[0.0; 3]; points.len()];
    field.query(&points, &mut distances, &mut gradients).expect("the drawn points are finite and counted");
    let samples: Vec<Sample> = truth
        .iter()
        .zip(distances.iter().zip(&gradients))
        .map(|((exact, near_medial), (&d, &g))| Sample {
            true_mm: exact.distance * 1e3,
            signed_error_mm: (d - exact.distance) * 1e3,
            angle_deg: angle_deg(g, exact.gradient),
            near_medial: *near_medial,
            norm_error: ((g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt() - 1.0).abs(),
        })
        .collect();
    let row = |from_mm: f64, to_mm: f64| {
        let chosen = || samples.iter().filter(|s| s.true_mm > from_mm && s.true_mm <= to_mm);
        let spread =
            |pick: &dyn Fn(&Sample) -> Option<f64>| Spread::of(&mut chosen().filter_map(pick).collect::<Vec<_>>());
        let signed: Vec<f64> = chosen().map(|s| s.signed_error_mm).collect();
        BandRow {
            from_mm,
            to_mm,
            distance_mm: spread(&|s| Some(s.signed_error_mm.abs())),
            bias_mm: if signed.is_empty() { 0.0 } else { signed.iter().sum::<f64>() / signed.len() as f64 },
            overestimate_max_mm: signed.iter().copied().fold(0.0, f64::max),
            angle_away_deg: spread(&|s| (!s.near_medial).then_some(s.angle_deg)),
            angle_near_deg: spread(&|s| s.near_medial.then_some(s.angle_deg)),
            norm_error: spread(&|s| Some(s.norm_error)),
        }
    };
    let band_mm = settings.band_m * 1e3;
    ExactReport {
        shape: shape.name().to_owned(),
        spacing_m,
        voxel_m: spacing_m.iter().copied().fold(f64::INFINITY, f64::min),
        band_m: settings.band_m,
        drawn,
        counted: samples.len() as u64,
        bands: BANDS_MM.iter().filter(|(lo, _)| *lo < band_mm).map(|&(lo, hi)| row(lo, hi.min(band_mm))).collect(),
        all: row(0.0, band_mm),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The shape's own distance, shifted by `offset_m`: a field whose error is known.
    struct Shifted {
        shape: ExactShape,
        offset_m: f64,
    }

    impl DistanceField for Shifted {
        fn bounds(&self) -> Bounds {
            cube()
        }
        fn eval_inside(&self, p: [f64; 3]) -> (f64, [f64; 3]) {
            let exact = self.shape.distance(p);
            (exact.distance + self.offset_m, exact.gradient)
        }
    }

    fn cube() -> Bounds {
        let h = 0.5 * ct_volume::exact::FIELD_OF_VIEW_M - 0.0005;
        Bounds { min: [-h; 3], max: [h; 3] }
    }

    const SPACING: [f64; 3] = [0.001, 0.001, 0.002];

    #[test]
    fn the_exact_distance_scores_zero_and_an_offset_scores_its_size() {
        let settings = ExactEvalSettings { points: 20_000, ..Default::default() };
        for shape in ExactShape::ALL {
            let exact = evaluate_exact(&Shifted { shape, offset_m: 0.0 }, shape, cube(), SPACING, &settings);
            assert_eq!(exact.counted, 20_000, "{shape}");
            assert_eq!(exact.all.distance_mm.max, 0.0, "{shape}");
            assert!(exact.all.angle_away_deg.max < 1e-6 && exact.all.norm_error.max < 1e-12, "{shape}");
            let off = evaluate_exact(&Shifted { shape, offset_m: 0.0005 }, shape, cube(), SPACING, &settings);
            for row in off.bands.iter().filter(|r| r.distance_mm.count > 0) {
                let d = row.distance_mm;
                assert!((d.mean - 0.5).abs() < 1e-9 && (d.max - 0.5).abs() < 1e-9, "{shape} {row:?}");
                assert!((row.bias_mm - 0.5).abs() < 1e-9 && (row.overestimate_max_mm - 0.5).abs() < 1e-9, "{row:?}");
            }
            // Every counted point falls in exactly one band.
            let per_band: u64 = off.bands.iter().map(|r| r.distance_mm.count).sum();
            assert_eq!(per_band, off.counted, "{shape}");
        }
    }

    #[test]
    fn points_next_to_the_medial_axis_are_told_apart() {
        // The slit is 3 mm wide and the probe 2 mm: most of its air is within a voxel of
        // the middle plane; the sphere's centre is a single point, so few of its are.
        let settings = ExactEvalSettings { points: 20_000, ..Default::default() };
        let near_share = |shape| {
            let r = evaluate_exact(&Shifted { shape, offset_m: 0.0 }, shape, cube(), SPACING, &settings);
            r.all.angle_near_deg.count as f64 / r.counted as f64
        };
        let slit = near_share(ExactShape::Slit);
        let sphere = near_share(ExactShape::Sphere);
        assert!(slit > 0.5, "slit: {slit:.3} near the medial plane");
        assert!(sphere < 0.05, "sphere: {sphere:.3} near its centre");
    }

    #[test]
    fn a_gradient_turned_away_is_measured_in_degrees() {
        // A field whose gradient is the exact one turned by 30 degrees about an axis
        // orthogonal to it reads 30 degrees everywhere.
        struct Turned(ExactShape);
        impl DistanceField for Turned {
            fn bounds(&self) -> Bounds {
                cube()
            }
            fn eval_inside(&self, p: [f64; 3]) -> (f64, [f64; 3]) {
                let e = self.0.distance(p);
                let g = e.gradient;
                // Any unit vector orthogonal to g.
                let helper = if g[0].abs() < 0.9 { [1.0, 0.0, 0.0] } else { [0.0, 1.0, 0.0] };
                let o = [
                    g[1] * helper[2] - g[2] * helper[1],
                    g[2] * helper[0] - g[0] * helper[2],
                    g[0] * helper[1] - g[1] * helper[0],
                ];
                let n = (o[0] * o[0] + o[1] * o[1] + o[2] * o[2]).sqrt();
                let (s, c) = 30f64.to_radians().sin_cos();
                (e.distance, [0, 1, 2].map(|a| c * g[a] + s * o[a] / n))
            }
        }
        let settings = ExactEvalSettings { points: 5_000, ..Default::default() };
        let r = evaluate_exact(&Turned(ExactShape::Tube), ExactShape::Tube, cube(), SPACING, &settings);
        assert!((r.all.angle_away_deg.mean - 30.0).abs() < 1e-6, "{:?}", r.all.angle_away_deg);
        assert!(r.all.norm_error.max < 1e-12);
    }
}

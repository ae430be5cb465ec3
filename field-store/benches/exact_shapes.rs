//! The whole pipeline judged against exact geometry (issue 33, item 1), run with
//! `cargo bench -p field-store --bench exact_shapes`: each shape of `ct_volume::exact`
//! scanned at 0.5 x 0.5 x 1.25 mm and at 1 x 1 x 2 mm (partial-volume edges, 15 HU of
//! noise), thresholded and distance-transformed as `field-store sdf` does, the default
//! fast model trained in its default 60 s budget, and both the trained field and the
//! distance volume itself (trilinear) measured at 200 000 random points of the band
//! against the exact distance, per band of true distance.
//!
//! The last lines hold each run against the targets: distance mean <= 0.1 and max <= 0.5
//! voxel, gradient angle mean <= 3 and p99 <= 10 degrees away from the medial axis.
//!
//! `EXACT_BENCH_SHAPES=tube,slit` picks shapes, `EXACT_BENCH_SPACINGS=1,1,2` one spacing
//! (mm), `EXACT_BENCH_SECONDS=20` a shorter budget.

use std::time::{Duration, Instant};

use ct_volume::exact::{scan, ExactShape, ScannerSettings};
use ct_volume::mask::MaskSettings;
use field_store::sdf::{scan_to_sdf, SdfSettings};
use field_training::exact_eval::{evaluate_exact, ExactEvalSettings, ExactReport};
use field_training::train::{train, ModelChoice, TrainSettings};
use neural_field::fast::FastConfig;
use neural_field::{GridField, SdfVolume};

fn main() {
    let shapes: Vec<ExactShape> = match std::env::var("EXACT_BENCH_SHAPES") {
        Ok(names) => names
            .split(',')
            .map(|n| ExactShape::from_name(n.trim()).unwrap_or_else(|| panic!("no shape named {n}")))
            .collect(),
        Err(_) => ExactShape::ALL.to_vec(),
    };
    let spacings: Vec<[f64; 3]> = match std::env::var("EXACT_BENCH_SPACINGS") {
        Ok(text) => {
            let v: Vec<f64> = text.split(',').map(|x| x.trim().parse().expect("a spacing in mm")).collect();
            assert_eq!(v.len(), 3, "EXACT_BENCH_SPACINGS takes x,y,z in mm");
            vec![[v[0], v[1], v[2]]]
        }
        Err(_) => vec![[0.5, 0.5, 1.25], [1.0, 1.0, 2.0]],
    };
    let budget = Duration::from_secs_f64(
        std::env::var("EXACT_BENCH_SECONDS").map_or(60.0, |s| s.parse().expect("EXACT_BENCH_SECONDS in seconds")),
    );
    let mut verdicts = Vec::new();
    for &spacing_mm in &spacings {
        for &shape in &shapes {
            let (field, grid, seconds) = run(shape, spacing_mm, budget);
            print!("--- trained field, {seconds:.1} s of training\n{}", field.table());
            print!("--- distance volume (trilinear)\n{}", grid.table());
            verdicts.push(verdict(&field, spacing_mm, seconds));
        }
    }
    println!(
        "\ntargets: distance mean <= 0.1, max <= 0.5 voxel; angle away from the medial axis mean <= 3, p99 <= 10 deg"
    );
    for line in verdicts {
        println!("{line}");
    }
}

/// Scan, distance, train, measure: the trained field's report and the volume's.
fn run(shape: ExactShape, spacing_mm: [f64; 3], budget: Duration) -> (ExactReport, ExactReport, f64) {
    let settings = ScannerSettings { spacing_m: spacing_mm.map(|s| s * 1e-3), ..Default::default() };
    let ct = scan(shape, &settings);
    // The pipeline's defaults, keeping enclosed air for the one shape whose air is.
    let mask = MaskSettings { outside_connected_only: !shape.is_enclosed(), ..Default::default() };
    let start = Instant::now();
    let sdf = scan_to_sdf(&ct, &SdfSettings { mask, ..Default::default() }).expect("the shape has a wall");
    let volume = SdfVolume::new(sdf.sdf, None).expect("a valid distance volume");
    println!(
        "\n=== {shape} at {:?} mm: {:?} voxels, distance in {:.2} s",
        spacing_mm,
        volume.dims,
        start.elapsed().as_secs_f64()
    );
    let model = ModelChoice::Fast(FastConfig::for_voxel_size(volume.voxel_size()));
    let train_settings = TrainSettings { budget, ..Default::default() };
    let (field, summary) = train(&volume, &model, &train_settings, |_| {}).expect("training runs");
    let eval = ExactEvalSettings::default();
    let (bounds, spacing) = (volume.bounds(), volume.spacing);
    let trained = evaluate_exact(&field, shape, bounds, spacing, &eval);
    let grid = evaluate_exact(&GridField::new(volume), shape, bounds, spacing, &eval);
    (trained, grid, summary.seconds)
}

fn verdict(r: &ExactReport, spacing_mm: [f64; 3], seconds: f64) -> String {
    let v = r.voxel_m * 1e3;
    let d = r.all.distance_mm;
    let a = r.all.angle_away_deg;
    // A shape all of whose band lies within a voxel of its medial axis (the slit at
    // 2 mm steps) has no angle away from it to judge.
    let angle_meets = a.count == 0 || (a.mean <= 3.0 && a.p99 <= 10.0);
    let meets = d.mean / v <= 0.1 && d.max / v <= 0.5 && angle_meets;
    let angle = if a.count == 0 {
        "no point away from the medial axis".to_owned()
    } else {
        format!("angle {:.2} / {:.2} deg", a.mean, a.p99)
    };
    format!(
        "{:<12} {:>4.2} x {:>4.2} x {:>4.2} mm  {seconds:>5.1} s  distance {:.3} / {:.3} voxel  {angle}  {}",
        r.shape,
        spacing_mm[0],
        spacing_mm[1],
        spacing_mm[2],
        d.mean / v,
        d.max / v,
        if meets { "meets" } else { "misses" }
    )
}

//! Guidance step time (field query + constraint rows + solve + check), median and p99,
//! for the point model and the stick with N = 8, 32, 64 samples, against an analytic
//! plane (solver cost alone) and against the grid and fast fields of the phantom (field
//! query included); each with the dense method (default) and with clarabel alone, in the
//! same run (`QP_DENSE_ONLY=1` skips clarabel). `dense` is the share of steps the dense method answered without fallback.
//! For N = 32 the fields' rows are also timed with one row per sample and no ridge
//! probes (`probe_band_m = 0`, the rows before guidance saw every nearby wall), in the
//! same run.
//!
//! `cargo bench -p guidance --bench qp`

use std::time::{Duration, Instant};

use ct_volume::mask::MaskSettings;
use ct_volume::phantom::{head_phantom, PhantomSettings};
use guidance::testing::PlaneField;
use guidance::vec3::{self, V3};
use guidance::{GuidanceQp, GuidanceSettings, Method, Outcome, Tool};
use neural_field::fast::FastConfig;
use neural_field::train::{train, ModelChoice, TrainSettings};
use neural_field::{DistanceField, SdfVolume};

fn phantom() -> SdfVolume {
    SdfVolume::from_scan(&head_phantom(&PhantomSettings::small()), &MaskSettings::default()).unwrap()
}

/// Runs `steps` guidance steps with a command that jitters and pushes down; returns
/// median and p99 in microseconds, the share of steps that were solved and the share the
/// dense method answered (the rest were held on infeasibility).
fn time(qp: &mut GuidanceQp, field: &dyn DistanceField, p0: V3, q: [f64; 4], steps: usize) -> (f64, f64, f64, f64) {
    let mut times = Vec::with_capacity(steps);
    let mut solved = 0;
    let mut dense = 0;
    let mut iterations = 0u64;
    for i in 0..steps {
        let wobble = (i as f64 * 0.37).sin() * 0.002;
        let p = [p0[0] + wobble, p0[1], p0[2]];
        let v_des = [0.01 * (i as f64 * 0.11).cos(), 0.005, -0.04];
        let w_des = [0.1 * (i as f64 * 0.07).sin(), 0.05, 0.0];
        let t = Instant::now();
        let outcome = qp.solve(field, p, q, v_des, w_des);
        times.push(t.elapsed().as_secs_f64() * 1e6);
        if let Outcome::Solved(s) = outcome {
            solved += 1;
            dense += (s.answered_by == Method::Dense) as u32;
            iterations += s.iterations as u64;
        } else if std::env::var_os("QP_DEBUG").is_some() && i < 5 {
            println!("step {i}: {outcome:?}");
        }
    }
    times.sort_by(f64::total_cmp);
    if std::env::var_os("QP_DEBUG").is_some() {
        println!("  mean iterations {:.1}", iterations as f64 / solved.max(1) as f64);
    }
    (times[steps / 2], times[steps * 99 / 100], solved as f64 / steps as f64, dense as f64 / steps as f64)
}

fn main() {
    let settings = GuidanceSettings::default();
    let volume = phantom();
    let grid = neural_field::GridField::new(volume.clone());
    let train_settings = TrainSettings { budget: Duration::from_secs(10), target: None, ..Default::default() };
    let fast =
        train(&volume, &ModelChoice::Fast(FastConfig::for_voxel_size(volume.voxel_size())), &train_settings, |_| {})
            .unwrap()
            .0;
    let plane = PlaneField { normal: [0.0, 0.0, 1.0], offset: 0.0 };
    // The stick points down (flange +z is patient -z).
    let down = vec3::from_rotation_vector([std::f64::consts::PI, 0.0, 0.0]);
    let steps = 20_000;
    let mouth = [0.0, 0.045, -0.045];
    // Along patient -y (posterior), from the oral cavity.
    let back = vec3::from_rotation_vector([std::f64::consts::FRAC_PI_2, 0.0, 0.0]);

    println!(
        "{:<26} {:>9} {:>11} {:>8} {:>7} {:>13} {:>13}",
        "problem / field", "dense med", "dense p99", "solved", "dense", "clarabel med", "clarabel p99"
    );
    let row = |name: &str, qp: &mut GuidanceQp, field: &dyn DistanceField, p: V3| {
        let q = if p == mouth { back } else { down };
        qp.set_method(Method::Dense);
        let (median, p99, share, dense) = time(qp, field, p, q, steps);
        let (ref_median, ref_p99) = if std::env::var_os("QP_DENSE_ONLY").is_some() {
            (f64::NAN, f64::NAN)
        } else {
            qp.set_method(Method::Clarabel);
            let (median, p99, _, _) = time(qp, field, p, q, steps / 4);
            (median, p99)
        };
        println!(
            "{name:<26} {median:>9.1} {p99:>11.1} {:>7.0}% {:>6.0}% {ref_median:>13.1} {ref_p99:>13.1}",
            share * 100.0,
            dense * 100.0
        );
    };
    // Above the plane; in the phantom, the pivot at the mouth with the stick into the oral cavity.
    let above = [0.0, 0.0, 0.12];
    let mut point = GuidanceQp::point(0.002, settings).unwrap();
    row("point / plane", &mut point, &plane, [0.0, 0.0, 0.02]);
    row("point / grid", &mut point, &grid, [0.0, 0.045, -0.045]);
    row("point / fast", &mut point, &fast, [0.0, 0.045, -0.045]);
    for n in [8, 32, 64] {
        let mut qp = GuidanceQp::rigid(Tool::stick(0.1, 0.002, n).unwrap(), settings).unwrap();
        row(&format!("stick N={n} / plane"), &mut qp, &plane, above);
        let mut qp = GuidanceQp::rigid(Tool::stick(0.02, 0.002, n).unwrap(), settings).unwrap();
        row(&format!("stick N={n} / grid"), &mut qp, &grid, mouth);
        row(&format!("stick N={n} / fast"), &mut qp, &fast, mouth);
        if n == 32 {
            let one_row = GuidanceSettings { probe_band_m: 0.0, ..settings };
            let mut qp = GuidanceQp::rigid(Tool::stick(0.02, 0.002, n).unwrap(), one_row).unwrap();
            row(&format!("stick N={n} one row / grid"), &mut qp, &grid, mouth);
            row(&format!("stick N={n} one row / fast"), &mut qp, &fast, mouth);
        }
    }
}

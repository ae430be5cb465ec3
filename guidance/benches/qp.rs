//! Guidance step time (field query + constraint rows + solve + check), median and p99,
//! for the point model and the stick with N = 8, 32, 64 samples, against an analytic
//! plane (solver cost alone) and against the grid and fast fields of the phantom (field
//! query included); each with the dense method (default) and with clarabel alone, in the
//! same run (`QP_DENSE_ONLY=1` skips clarabel; `QP_ONLY=TEXT` runs only the rows whose
//! name contains it). `dense` is the share of steps the dense method answered without
//! fallback. Steps run in closed loop at the deploy rate (500 Hz), the tool moving with
//! each answer, as in the follower. For N = 32 the fields' rows are also timed probing
//! every site every cycle (nothing remembered) and with one row per sample and no ridge
//! probes (`probe_band_m = 0`, the rows before guidance saw every nearby wall), in the
//! same run, and writing every row, those that cannot bind included (`all rows`, the
//! rows before they were left out), and with the interior-point iterations alone (`IPM
//! only`: no active-set solve first, the solver before it). Each row is the fastest of
//! three identical runs (see [`REPEATS`]). `QP_DUMP=1` prints the first unsolved steps'
//! outcome, pose, command and rows, to reproduce them outside the loop.
//!
//! `cargo bench --workspace --bench qp` (`--workspace`: the workspace's one feature set)

use std::time::{Duration, Instant};

use ct_volume::mask::MaskSettings;
use ct_volume::phantom::{head_phantom, PhantomSettings};
use field_training::train::{train, ModelChoice, TrainSettings};
use guidance::testing::PlaneField;
use guidance::vec3::{self, V3};
use guidance::{GuidanceQp, GuidanceSettings, Method, Outcome, Tool};
use neural_field::fast::FastConfig;
use neural_field::{DistanceField, SdfVolume};

fn phantom() -> SdfVolume {
    SdfVolume::from_scan(&head_phantom(&PhantomSettings::small()), &MaskSettings::default()).unwrap()
}

/// Identical runs per row; the row reports the one with the lowest median.
const REPEATS: usize = 3;

/// The control period the deploy config runs at (500 Hz).
const PERIOD_S: f64 = 0.002;

/// Runs `steps` guidance steps in closed loop, as the follower does: each step's twist
/// moves the tool for one period, and the operator's target sways around the start
/// (2 to 6 mm, a few tenths of a hertz) and pushes 1 cm past it, into the walls. Returns
/// median and p99 in microseconds, the share of steps that were solved and the share
/// the dense method answered (the rest were held on infeasibility).
fn time(qp: &mut GuidanceQp, field: &dyn DistanceField, p0: V3, q0: [f64; 4], steps: usize) -> (f64, f64, f64, f64) {
    let mut times = Vec::with_capacity(steps);
    let mut solved = 0;
    let mut dense = 0;
    let mut iterations = 0u64;
    let mut query_s = 0.0;
    let mut probe_rows = 0u64;
    let mut probe_sites = 0u64;
    let (mut p, mut q) = (p0, q0);
    for i in 0..steps {
        let t = i as f64 * PERIOD_S;
        let push = vec3::rotate(q0, [0.0, 0.0, 0.01]);
        let sway = [0.006 * (t * 1.3).sin(), 0.004 * (t * 0.7).cos(), 0.002 * (t * 2.1).sin()];
        let target = vec3::add(vec3::add(p0, push), sway);
        // Closing the error in 0.2 s, as an operator's hand would.
        let v_des = vec3::scale(vec3::sub(target, p), 5.0);
        let w_des = [0.2 * (t * 0.9).sin(), 0.1 * (t * 1.7).cos(), 0.0];
        let started = Instant::now();
        let outcome = qp.solve(field, p, q, v_des, w_des);
        times.push(started.elapsed().as_secs_f64() * 1e6);
        query_s += qp.last_query_seconds();
        if let Outcome::Solved(s) = outcome {
            solved += 1;
            dense += (s.answered_by == Method::Dense) as u32;
            iterations += s.iterations as u64;
            probe_rows += s.probe_rows as u64;
            probe_sites += s.probe_sites as u64;
            p = vec3::add(p, vec3::scale(s.v, PERIOD_S));
            q = vec3::mul(vec3::from_rotation_vector(vec3::scale(s.w, PERIOD_S)), q);
            let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
            q = q.map(|v| v / norm);
        } else if std::env::var_os("QP_DUMP").is_some() && i - solved <= 1 {
            let rows: Vec<_> = qp.constraint_rows().map(|(a, b, _)| (a.to_vec(), b)).collect();
            println!("DUMP {outcome:?} p {p:?} q {q:?} v_des {v_des:?} w_des {w_des:?} rows {rows:?}");
        } else if std::env::var_os("QP_DEBUG").is_some() && i - solved <= 3 {
            // The first three steps that were not solved.
            println!("step {i}: {outcome:?}");
        }
    }
    times.sort_by(f64::total_cmp);
    if std::env::var_os("QP_DEBUG").is_some() {
        let per_step = |total: u64| total as f64 / solved.max(1) as f64;
        println!(
            "  mean iterations {:.1}, probe rows {:.1}, probe sites {:.1}, field queries {:.1} us",
            per_step(iterations),
            per_step(probe_rows),
            per_step(probe_sites),
            query_s * 1e6 / steps as f64
        );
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
    let only = std::env::var("QP_ONLY").ok();
    let row = |name: &str, qp: &mut GuidanceQp, field: &dyn DistanceField, p: V3| {
        if only.as_ref().is_some_and(|only| !name.contains(only.as_str())) {
            return;
        }
        let q = if p == mouth { back } else { down };
        qp.set_method(Method::Dense);
        // Other tenants of a shared machine stretch some runs by half; the fastest of
        // three identical runs is the machine's own speed.
        let (median, p99, share, dense) =
            (0..REPEATS).map(|_| time(qp, field, p, q, steps)).min_by(|a, b| a.0.total_cmp(&b.0)).unwrap();
        let (ref_median, ref_p99) = if std::env::var_os("QP_DENSE_ONLY").is_some() {
            (f64::NAN, f64::NAN)
        } else {
            qp.set_method(Method::Clarabel);
            let (median, p99, _, _) = time(qp, field, p, q, steps / 4);
            (median, p99)
        };
        println!(
            "{name:<26} {median:>9.1} {p99:>11.1} {:>7.2}% {:>6.0}% {ref_median:>13.1} {ref_p99:>13.1}",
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
            let mut every_cycle = GuidanceQp::rigid(Tool::stick(0.02, 0.002, n).unwrap(), settings).unwrap();
            every_cycle.set_remember_walls(false);
            row(&format!("stick N={n} probing / grid"), &mut every_cycle, &grid, mouth);
            row(&format!("stick N={n} probing / fast"), &mut every_cycle, &fast, mouth);
            let mut all_rows = GuidanceQp::rigid(Tool::stick(0.1, 0.002, n).unwrap(), settings).unwrap();
            all_rows.set_skip_unbindable_rows(false);
            row(&format!("stick N={n} all rows / plane"), &mut all_rows, &plane, above);
            let mut all_rows = GuidanceQp::rigid(Tool::stick(0.02, 0.002, n).unwrap(), settings).unwrap();
            all_rows.set_skip_unbindable_rows(false);
            row(&format!("stick N={n} all rows / grid"), &mut all_rows, &grid, mouth);
            row(&format!("stick N={n} all rows / fast"), &mut all_rows, &fast, mouth);
            let mut ipm_only = GuidanceQp::rigid(Tool::stick(0.02, 0.002, n).unwrap(), settings).unwrap();
            ipm_only.set_active_set_first(false);
            row(&format!("stick N={n} IPM only / grid"), &mut ipm_only, &grid, mouth);
            row(&format!("stick N={n} IPM only / fast"), &mut ipm_only, &fast, mouth);
            let one_row = GuidanceSettings { probe_band_m: 0.0, ..settings };
            let mut qp = GuidanceQp::rigid(Tool::stick(0.02, 0.002, n).unwrap(), one_row).unwrap();
            row(&format!("stick N={n} one row / grid"), &mut qp, &grid, mouth);
            row(&format!("stick N={n} one row / fast"), &mut qp, &fast, mouth);
        }
    }
}

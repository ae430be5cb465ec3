//! Guidance against exact geometry where one gradient is not enough: walls meeting at a
//! ridge of the distance (two planes at 60, 90 and 120 degrees), and a slit narrower
//! than the margin that pinches the tool. Clearance is measured along the whole tool
//! with the exact distance ([`guidance::clearance`]); the field is exact, so S8's
//! epsilon is 0 and the only allowance is the simulation's own discretisation.

use guidance::clearance::{SurfaceClearance, DEFAULT_SPACING_M};
use guidance::qp::desired_velocity;
use guidance::testing::{Planes, Slit};
use guidance::vec3::{self, Quat, V3};
use guidance::{GuidanceQp, GuidanceSettings, Outcome, SolveMode, Tool};
use neural_field::DistanceField;

const RATE_HZ: f64 = 500.0;

/// What one simulated step integrates into: a rotation vector over one period, applied
/// exactly, moves each point along an arc, not the line the rows linearise; at 0.5 rad/s
/// and 12 cm that is below 0.1 um a step, and the barrier does not let it add up.
const DISCRETISATION_M: f64 = 1e-6;

/// Two walls through the z axis with `opening_deg` of air between them, around +x.
fn wedge(opening_deg: f64) -> Planes {
    let half = (opening_deg / 2.0).to_radians();
    // Each wall's normal points into the wedge.
    let a = [half.sin(), half.cos(), 0.0];
    let b = [half.sin(), -half.cos(), 0.0];
    Planes(vec![(a, 0.0), (b, 0.0)])
}

/// One closed-loop run: the command is `target(t)`; returns the least whole-tool
/// clearance, the pivot's final position and the steps answered in recovery.
fn run(
    qp: &mut GuidanceQp,
    field: &dyn DistanceField,
    start: (V3, Quat),
    seconds: f64,
    target: impl Fn(f64) -> V3,
) -> (f64, V3, u32) {
    let dt = 1.0 / RATE_HZ;
    let (mut p, mut q) = start;
    let mut surface = SurfaceClearance::new(qp.tool(), DEFAULT_SPACING_M);
    let mut least = surface.measure(field, p, q);
    let mut recovering = 0;
    for step in 1..=(seconds * RATE_HZ) as usize {
        let (v_des, w_des) = desired_velocity(p, q, target(step as f64 * dt), start.1, dt);
        let s = match qp.solve(field, p, q, v_des, w_des) {
            Outcome::Solved(s) => s,
            other => panic!("step {step}: {other:?}"),
        };
        recovering += (s.mode == SolveMode::Recovery) as u32;
        p = vec3::add(p, vec3::scale(s.v, dt));
        q = unit(vec3::mul(vec3::from_rotation_vector(vec3::scale(s.w, dt)), q));
        least = least.min(surface.measure(field, p, q));
    }
    (least, p, recovering)
}

fn unit(q: Quat) -> Quat {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    q.map(|v| v / n)
}

fn settings() -> GuidanceSettings {
    GuidanceSettings { d_safe_m: 0.005, time_limit_s: 1.0, ..GuidanceSettings::default() }
}

/// The stick lies on the wedge's bisector, pointing along +x (its tip towards the
/// opening); the operator pushes its pivot into the corner and beyond, swaying from one
/// wall to the other and sliding along the ridge (the z axis). With one row per sample
/// the pivot zig-zags across the ridge, a cycle late on each wall, and goes into tissue.
fn corner_run(opening_deg: f64, probes: bool) -> f64 {
    let field = wedge(opening_deg);
    let tool = Tool::stick(0.12, 0.002, 32).unwrap();
    let settings = GuidanceSettings { probe_band_m: if probes { settings().probe_band_m } else { 0.0 }, ..settings() };
    let mut qp = GuidanceQp::rigid(tool, settings).unwrap();
    // Flange +z along patient +x.
    let q = vec3::from_rotation_vector([0.0, std::f64::consts::FRAC_PI_2, 0.0]);
    let start = [0.04, 0.0, 0.0];
    let (least, end, _) = run(&mut qp, &field, (start, q), 4.0, |t| {
        // Into the corner and beyond it (the apex is at the origin), sliding along z.
        let s = (t / 2.0).min(1.0);
        [0.04 - 0.05 * s, 0.01 * (t * 3.0).sin(), 0.02 * t]
    });
    assert!(vec3::norm(vec3::sub(end, start)) > 0.02, "the tool moved: {end:?}");
    least
}

#[test]
fn sliding_into_a_ridge_keeps_d_safe_along_the_whole_tool() {
    let d_safe = settings().d_safe_m;
    for opening in [60.0, 90.0, 120.0] {
        let single_row = corner_run(opening, false);
        let guided = corner_run(opening, true);
        println!(
            "{opening} degrees: one row per sample {:.3} mm, with probes {:.3} mm",
            single_row * 1e3,
            guided * 1e3
        );
        assert!(guided >= d_safe - DISCRETISATION_M, "{opening} degrees: {:.4} mm", guided * 1e3);
        assert!(single_row < d_safe - 0.5e-3, "{opening} degrees: one row per sample kept {:.4} mm", single_row * 1e3);
    }
}

#[test]
fn a_pinched_tool_recovers_moves_out_when_told_and_never_loses_clearance_on_the_way() {
    // The slit is 12 mm wide; the stick's margin is over 7 mm on each side: every sample
    // is inside it, the normal problem asks for a retreat from both walls at once.
    let field = Slit { half_width: 0.006 };
    let tool = Tool::stick(0.04, 0.002, 16).unwrap();
    let mut qp = GuidanceQp::rigid(tool, settings()).unwrap();
    let along_x = vec3::from_rotation_vector([0.0, std::f64::consts::FRAC_PI_2, 0.0]);
    let start = [-0.06, 0.0, 0.001];
    // Held still, the step is not a hold: recovery.
    let (v_des, w_des) = desired_velocity(start, along_x, start, along_x, 1.0 / RATE_HZ);
    match qp.solve(&field, start, along_x, v_des, w_des) {
        Outcome::Solved(s) => {
            assert_eq!(s.mode, SolveMode::Recovery);
            assert_eq!(s.inside_margin, 16);
        }
        other => panic!("{other:?}"),
    }
    // Pushed up into the wall while pinched: no sample approaches.
    let (least_pushed, _, recovering) = run(&mut qp, &field, (start, along_x), 0.2, |_| [-0.06, 0.0, 0.01]);
    let clearance_at_start = SurfaceClearance::new(qp.tool(), DEFAULT_SPACING_M).measure(&field, start, along_x);
    assert_eq!(recovering, 100);
    assert!(least_pushed >= clearance_at_start - DISCRETISATION_M, "{least_pushed} < {clearance_at_start}");
    // Told to retract (out along +x at 5 cm/s), it moves within 0.1 s, step by step
    // never closer to tissue, and once outside it leaves recovery by itself.
    let dt = 1.0 / RATE_HZ;
    let (mut p, q) = (start, along_x);
    let mut surface = SurfaceClearance::new(qp.tool(), DEFAULT_SPACING_M);
    let mut last = surface.measure(&field, p, q);
    let mut moved_at = None;
    let mut normal_again = None;
    for step in 1..=(3.0 * RATE_HZ) as usize {
        let t = step as f64 * dt;
        let target = [-0.06 + 0.05 * t, 0.0, 0.001];
        let (v_des, w_des) = desired_velocity(p, q, target, along_x, dt);
        let s = match qp.solve(&field, p, q, v_des, w_des) {
            Outcome::Solved(s) => s,
            other => panic!("step {step}: {other:?}"),
        };
        p = vec3::add(p, vec3::scale(s.v, dt));
        let now = surface.measure(&field, p, q);
        if s.mode == SolveMode::Recovery {
            assert!(now >= last - DISCRETISATION_M, "step {step}: clearance {now} after {last}");
        } else if normal_again.is_none() {
            normal_again = Some(t);
        }
        if moved_at.is_none() && p[0] - start[0] > 1e-3 {
            moved_at = Some(t);
        }
        last = now;
    }
    let moved_at = moved_at.expect("the tool moved out");
    assert!(moved_at <= 0.1, "1 mm out after {moved_at} s");
    assert!(normal_again.is_some(), "left recovery");
    assert!(p[0] > 0.0, "out of the slit: {p:?}");
}

/// The walls a probe site saw are reused while a sample stays nearest to that site;
/// they are a function of the site and the field, so reusing them must change no answer.
/// The run slides the stick into the 90 degree corner (rows from both walls bind) with
/// and without remembering, step by step, and compares the twists bit for bit.
#[test]
fn remembered_walls_change_no_answer_and_save_most_probes() {
    let field = wedge(90.0);
    let tool = Tool::stick(0.12, 0.002, 32).unwrap();
    let mut remembering = GuidanceQp::rigid(tool.clone(), settings()).unwrap();
    let mut probing = GuidanceQp::rigid(tool, settings()).unwrap();
    probing.set_remember_walls(false);
    let dt = 1.0 / RATE_HZ;
    let start = vec3::from_rotation_vector([0.0, std::f64::consts::FRAC_PI_2, 0.0]);
    let (mut p, mut q) = ([0.04, 0.0, 0.0], start);
    let (mut sites_remembering, mut sites_probing, mut wall_rows) = (0u64, 0u64, 0u64);
    for step in 1..=1000 {
        let t = step as f64 * dt;
        let target = [0.04 - 0.05 * (t / 2.0).min(1.0), 0.01 * (t * 3.0).sin(), 0.02 * t];
        let (v_des, w_des) = desired_velocity(p, q, target, start, dt);
        let (a, b) = match (remembering.solve(&field, p, q, v_des, w_des), probing.solve(&field, p, q, v_des, w_des)) {
            (Outcome::Solved(a), Outcome::Solved(b)) => (a, b),
            other => panic!("step {step}: {other:?}"),
        };
        let bits = |x: V3| x.map(f64::to_bits);
        assert_eq!((bits(a.v), bits(a.w)), (bits(b.v), bits(b.w)), "step {step}");
        assert_eq!(a.probe_rows, b.probe_rows, "step {step}");
        sites_remembering += a.probe_sites as u64;
        sites_probing += b.probe_sites as u64;
        wall_rows += a.probe_rows as u64;
        p = vec3::add(p, vec3::scale(a.v, dt));
        q = unit(vec3::mul(vec3::from_rotation_vector(vec3::scale(a.w, dt)), q));
    }
    println!(
        "sites probed: {sites_remembering} remembering, {sites_probing} probing every cycle; {wall_rows} wall rows"
    );
    assert!(wall_rows > 0, "the corner's other wall was never seen");
    assert!(sites_remembering * 3 < sites_probing, "{sites_remembering} of {sites_probing}");
}

//! Control-cycle compute time (field query + QP + IK, the whole `GuidedCycle::track`),
//! median / p99 / max, for the 4 cm stick with 16 samples on the phantom's grid field and
//! on a fast field trained for 10 s, while the scripted operator drives the simulated
//! UR5e through the mouth; plus how many cycles would overrun a 2 ms (500 Hz) and a 1 ms
//! (1 kHz) period on compute alone.
//!
//! `cargo bench --workspace --bench cycle` (`CYCLE_DENSE_ONLY=1`: no clarabel fallback)

use std::time::{Duration, Instant};

use ct_volume::mask::MaskSettings;
use ct_volume::phantom::{head_phantom, PhantomSettings};
use follower_site::cycle::{GuidedCycle, Registration};
use follower_site::kinematics::{solve_pose, Pose, SimulatedArm};
use guidance::{GuidanceQp, GuidanceSettings, Tool};
use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use neural_field::fast::FastConfig;
use neural_field::train::{train, ModelChoice, TrainSettings};
use neural_field::{DistanceField, GridField, SdfVolume};
use scripted_operator::{ScriptSettings, ScriptedOperator};

fn main() {
    let scan = follower_site::study::pad_anterior(head_phantom(&PhantomSettings::small()), 0.06).unwrap();
    let volume = SdfVolume::from_scan(&scan, &MaskSettings::default()).unwrap();
    let grid = GridField::new(volume.clone());
    let settings = TrainSettings { budget: Duration::from_secs(10), target: None, ..Default::default() };
    let config = FastConfig::for_voxel_size(volume.voxel_size());
    let (fast, _) = train(&volume, &ModelChoice::Fast(config), &settings, |_| {}).unwrap();
    let tool = Tool::stick(0.04, 0.002, 16).unwrap();
    let route = guidance::route::find_route(&volume, 0.04, 0.004, 0.015).unwrap();
    let operator = ScriptedOperator::new(route, ScriptSettings::default()).unwrap();
    let registration = Registration {
        rotation: Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0),
        translation: Vector3::new(0.5, 0.1, 0.3),
    };
    println!(
        "{:<14} {:>6} {:>10} {:>10} {:>10} {:>12} {:>12}",
        "field", "rate", "median us", "p99 us", "max us", "over 2 ms", "over 1 ms"
    );
    for (name, field) in [("grid", &grid as &dyn DistanceField), ("fast", &fast as &dyn DistanceField)] {
        for rate in [500.0, 1000.0] {
            let period = 1.0 / rate;
            let guidance = GuidanceSettings { d_safe_m: 0.003, time_limit_s: 1.0, ..Default::default() };
            let mut qp = GuidanceQp::rigid(tool.clone(), guidance).unwrap();
            if std::env::var_os("CYCLE_DENSE_ONLY").is_some() {
                qp.set_method(guidance::Method::DenseOnly);
            }
            let mut cycle = GuidedCycle { qp, registration, period_s: period };
            let target_at = |t: f64| {
                let pose = operator.pose_at(t);
                let q = pose.orientation;
                let rotation = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[3], q[0], q[1], q[2]));
                registration.to_base(&Pose {
                    rotation: rotation.to_rotation_matrix().into_inner(),
                    translation: pose.position.into(),
                })
            };
            let q0 = solve_pose(&[0.0, -1.3, 1.6, -1.9, -1.57, 0.0], &target_at(0.0), 500).unwrap();
            let mut arm = SimulatedArm { q: q0 };
            let steps = (operator.duration_s() * rate) as usize;
            let mut times = Vec::with_capacity(steps);
            for s in 1..=steps {
                let target = target_at(s as f64 * period);
                let started = Instant::now();
                let result = cycle.track(field, &arm.q, &target);
                times.push(started.elapsed().as_secs_f64() * 1e6);
                arm.apply(&result.qdot, period);
            }
            times.sort_by(f64::total_cmp);
            let over = |limit: f64| times.iter().filter(|&&t| t > limit).count();
            println!(
                "{name:<14} {rate:>6.0} {:>10.1} {:>10.1} {:>10.1} {:>12} {:>12}",
                times[steps / 2],
                times[steps * 99 / 100],
                times[steps - 1],
                over(2000.0),
                over(1000.0)
            );
        }
    }
}

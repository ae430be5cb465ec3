//! Control-cycle compute time (field query + QP + IK, the whole `GuidedCycle::track`),
//! median / p99 / max, for the 4 cm stick with 16 samples on the phantom's grid field and
//! on a fast field trained for 10 s, while the scripted operator drives the simulated
//! UR5e through the mouth; plus how many cycles would overrun a 2 ms (500 Hz) and a 1 ms
//! (1 kHz) period on compute alone. Each is measured twice in the same run: the guided
//! cycle alone (`track`) and the follower's whole step around it (`step`: the command
//! input, the supervisor, haptics and the snapshot, `FollowerCore::step`), so the
//! core's cost over the cycle is a ratio of peers.
//!
//! `cargo bench --workspace --bench cycle` (`CYCLE_DENSE_ONLY=1`: no clarabel fallback)

use std::time::{Duration, Instant};

use ct_volume::mask::MaskSettings;
use ct_volume::phantom::{head_phantom, PhantomSettings};
use field_training::train::{train, ModelChoice, TrainSettings};
use follower_analysis::simulated_session::{patient_pose, SIMULATED_LEADER_SESSION};
use follower_core::cycle::GuidedCycle;
use follower_core::follower::{wire_pose, ControlInput, FollowerCore};
use follower_core::kinematics::SimulatedArm;
use follower_core::supervisor::{IncomingCommand, Supervisor};
use guidance::Clock;
use guidance::{GuidanceQp, GuidanceSettings, Tool};
use neural_field::fast::FastConfig;
use neural_field::{DistanceField, GridField, SdfVolume};
use proto::messages::{EngageAction, FieldRef};
use scripted_operator::{ScriptSettings, ScriptedOperator};

fn main() {
    let scan = follower_analysis::study::pad_anterior(head_phantom(&PhantomSettings::small()), 0.06).unwrap();
    let volume = SdfVolume::from_scan(&scan, &MaskSettings::default()).unwrap();
    let grid = GridField::new(volume.clone());
    let settings = TrainSettings { budget: Duration::from_secs(10), target: None, ..Default::default() };
    let config = FastConfig::for_voxel_size(volume.voxel_size());
    let (fast, _) = train(&volume, &ModelChoice::Fast(config), &settings, |_| {}).unwrap();
    let tool = Tool::stick(0.04, 0.002, 16).unwrap();
    let route = follower_analysis::route::find_route(&volume, 0.04, 0.004, 0.015).unwrap();
    let operator = ScriptedOperator::new(route, ScriptSettings::default()).unwrap();
    // The route's start at the arm's working pose, as the demo and the study place it (a
    // fixed registration left the phantom's route out of the arm's reach).
    let start = operator.pose_at(0.0);
    let (registration, start_joints) =
        follower_analysis::simulated_session::place_at_start(start.position, start.orientation).unwrap();
    println!(
        "{:<14} {:>6} {:>10} {:>10} {:>10} {:>12} {:>12}",
        "field / path", "rate", "median us", "p99 us", "max us", "over 2 ms", "over 1 ms"
    );
    let fields: Vec<(&str, Box<dyn DistanceField>)> = vec![("grid", Box::new(grid)), ("fast", Box::new(fast))];
    let mut seq = 1;
    for (name, field) in fields {
        let guidance = GuidanceSettings { d_safe_m: 0.003, time_limit_s: 1.0, ..Default::default() };
        let mut qp = GuidanceQp::rigid(tool.clone(), guidance).unwrap();
        if std::env::var_os("CYCLE_DENSE_ONLY").is_some() {
            qp.set_method(guidance::Method::DenseOnly);
        }
        let mut core = core_around(GuidedCycle { qp, registration, period_s: 0.002 }, field);
        for rate in [500.0, 1000.0] {
            let period = 1.0 / rate;
            core.cycle.period_s = period;
            let target_at = |t: f64| {
                let pose = operator.pose_at(t);
                registration.to_base(&patient_pose(pose.position, pose.orientation))
            };
            let q0 = start_joints;
            let steps = (operator.duration_s() * rate) as usize;
            for path in ["track", "step"] {
                let mut arm = SimulatedArm { q: q0 };
                let mut times = Vec::with_capacity(steps);
                let mut clock = guidance::MonotonicClock::starting_now();
                for s in 1..=steps {
                    let target = target_at(s as f64 * period);
                    seq += 1;
                    let started = Instant::now();
                    let qdot = if path == "track" {
                        let (cycle, field) = core.cycle_and_field();
                        cycle.track(field, &arm.q, &target).qdot
                    } else {
                        let command = ControlInput::Command(IncomingCommand {
                            session: SIMULATED_LEADER_SESSION,
                            seq,
                            target: wire_pose(&target),
                            dead_man: true,
                        });
                        let now_ns = clock.now_ns();
                        core.step(seq, now_ns, &[command], Ok(arm.q), &mut clock, &mut |_, _| {}).qdot
                    };
                    times.push(started.elapsed().as_secs_f64() * 1e6);
                    arm.apply(&qdot, period);
                }
                report(&format!("{name} / {path}"), rate, times);
            }
        }
    }
}

/// A core tracking with `field`, engaged on a first command.
fn core_around(cycle: GuidedCycle, field: Box<dyn DistanceField>) -> FollowerCore {
    let field_ref = FieldRef { patient_id: "bench".into(), field_id: "airway".into(), version: 1 };
    let mut supervisor = Supervisor::new(50_000_000);
    supervisor.load_verified_field(field_ref.clone()).unwrap();
    let mut core = FollowerCore::new(supervisor, cycle, field, Default::default());
    let joints = [0.0, -1.3, 1.6, -1.9, -1.57, 0.0];
    let target = wire_pose(&follower_core::kinematics::forward(&joints));
    let command =
        ControlInput::Command(IncomingCommand { session: SIMULATED_LEADER_SESSION, seq: 1, target, dead_man: true });
    let engage = ControlInput::Engage {
        request_id: 1,
        session: SIMULATED_LEADER_SESSION,
        action: EngageAction::Engage { field: field_ref },
    };
    let mut clock = guidance::MonotonicClock::starting_now();
    core.step(1, 0, &[command, engage], Ok(joints), &mut clock, &mut |_, _| {});
    core
}

fn report(name: &str, rate: f64, mut times: Vec<f64>) {
    let steps = times.len();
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

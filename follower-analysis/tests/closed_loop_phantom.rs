//! S8 on the phantom: the scripted operator drives a 4 cm stick through the mouth into
//! the oral cavity and pushes it into the palate, the tongue and the cheek. Unguided, it
//! enters tissue; guided by a fast field learned from the scan, no point of the stick's
//! surface comes closer than `d_safe - epsilon` to tissue, measured along the whole tool
//! against the distance volume of the scan's wall. Epsilon is the learned field's
//! certified error against that wall, its largest distance error in the band, on the
//! voxels or at a million off-grid points
//! (the residual makes the voxels exact where the network is worst, so its largest
//! errors lie between them), measured here, with nothing added (S8).

use std::time::Duration;

use ct_volume::mask::MaskSettings;
use ct_volume::phantom::{head_phantom, PhantomSettings};
use std::sync::Arc;

use follower_analysis::closed_loop::{simulate, Guidance, Kinematic};
use guidance::{GuidanceQp, GuidanceSettings, Tool};
use neural_field::eval::{evaluate_against_wall, EvalSettings};
use neural_field::fast::FastConfig;
use neural_field::train::{train, ModelChoice, TrainSettings};
use neural_field::{GridField, WallField};
use scripted_operator::{Route, ScriptSettings, ScriptedOperator};

fn phantom_wall() -> WallField {
    WallField::new(&head_phantom(&PhantomSettings::small()), &MaskSettings::default()).unwrap()
}

#[test]
fn s8_guided_by_a_learned_field_the_stick_keeps_d_safe_where_unguided_it_enters_tissue() {
    let wall = phantom_wall();
    let volume = wall.volume().unwrap();
    let truth = GridField::new(volume.clone());
    let steps = TrainSettings {
        budget: Duration::from_secs(600),
        max_steps: Some(800),
        target: None,
        threads: 2,
        report_every: Duration::from_secs(3600),
        ..Default::default()
    };
    let config = FastConfig::for_voxel_size(volume.voxel_size());
    let (field, _) = train(&volume, &ModelChoice::Fast(config), &steps, |_| {}).unwrap();
    let report = evaluate_against_wall(
        &field,
        &volume,
        &wall,
        &EvalSettings { off_grid_points: 1_000_000, ..Default::default() },
    );
    let epsilon = report.certified_error_m();

    // The pivot enters along -y through the mouth; the 4 cm stick ahead of it.
    let length = 0.04;
    let route = Route {
        // Inside the scan's field of view (y <= 0.13), the tip already in the lips' opening.
        start: [0.0, 0.125, -0.045],
        mouth: [0.0, 0.105, -0.045],
        pharynx: [0.0, 0.045 + length / 2.0, -0.045],
        push_targets: vec![[0.0, 0.06, -0.015], [0.0, 0.06, -0.075], [0.045, 0.06, -0.045]],
    };
    let script = ScriptSettings { explore_amplitude_m: 0.003, explore_rotation_rad: 0.1, ..Default::default() };
    let operator = ScriptedOperator::new(route, script).unwrap();
    let tool = Tool::stick(length, 0.002, 8).unwrap();
    let settings =
        GuidanceSettings { d_safe_m: 0.003, time_limit_s: 1.0, field_error_m: epsilon, ..Default::default() };

    let none = Guidance::None { v_max_m_s: settings.v_max_m_s, w_max_rad_s: settings.w_max_rad_s };
    let mut none = Kinematic::new(none, &operator, 500.0);
    let (_, unguided) = simulate(&operator, &tool, &mut none, &truth, settings.d_safe_m, 500.0);
    assert!(unguided.penetrations >= 2 && unguided.max_depth_m > 0.005, "the script must hit tissue: {unguided:?}");

    let qp = Box::new(GuidanceQp::rigid(tool.clone(), settings).unwrap());
    let mut guided = Kinematic::new(Guidance::Qp { qp, field: Arc::new(field) }, &operator, 500.0);
    let (_, guided) = simulate(&operator, &tool, &mut guided, &truth, settings.d_safe_m, 500.0);
    println!("epsilon {epsilon} m\nunguided {unguided:?}\nguided   {guided:?}");
    assert_eq!(guided.penetrations, 0, "{guided:?}");
    assert!(
        guided.min_clearance_m >= settings.d_safe_m - epsilon,
        "clearance {} m below d_safe {} - epsilon {} m: {guided:?}",
        guided.min_clearance_m,
        settings.d_safe_m,
        epsilon
    );
}

//! S8 on the phantom, in the follower's closed loop without processes
//! (`follower_analysis::closed_loop`): the scripted operator drives a 4 cm stick through
//! the mouth into the oral cavity and pushes it into the palate, the tongue and the
//! cheek. Unguided, it enters tissue; guided by the phantom's learned fast field, no point
//! of the stick's surface comes closer than `d_safe - epsilon` to tissue, measured along
//! the whole tool against the exact distance to the scan's wall, its threshold isosurface
//! (`neural_field::ExactNearWall`: the wall itself wherever the distance is below
//! `d_safe` + 5 mm, and in tissue to 2.5 mm, found through the voxel grid). Epsilon is the field's certified error against
//! that wall, its largest distance error in the band, on the voxels or at a million
//! off-grid points, with nothing added (S8). The field is the sessions' ([`learned_phantom`]),
//! learnt once.

use std::sync::Arc;

use follower_analysis::closed_loop::{simulate, Guidance, Kinematic};
use follower_analysis::scripted_operator::{Route, ScriptSettings, ScriptedOperator};
use guidance::{GuidanceQp, GuidanceSettings, Tool};
use neural_field::ExactNearWall;
use tests::follower_fixture::{learned_phantom, phantom_wall};

pub(super) fn s8_guided_by_a_learned_field_the_stick_keeps_d_safe_where_unguided_it_enters_tissue() {
    let learned = learned_phantom();
    let epsilon = learned.epsilon_m;
    let wall = phantom_wall();
    let d_safe_m = 0.003;
    let truth = ExactNearWall::new(&wall.wall, wall.volume.clone(), d_safe_m + 0.005).unwrap();

    // The pivot enters along -y through the mouth; the 4 cm stick ahead of it.
    let length = 0.04;
    let route = Route {
        // Where the unpadded scan's field of view ends (y <= 0.13; the padding beyond is
        // air), the tip already in the lips' opening.
        start: [0.0, 0.125, -0.045],
        mouth: [0.0, 0.105, -0.045],
        pharynx: [0.0, 0.045 + length / 2.0, -0.045],
        push_targets: vec![[0.0, 0.06, -0.015], [0.0, 0.06, -0.075], [0.045, 0.06, -0.045]],
    };
    let script = ScriptSettings { explore_amplitude_m: 0.003, explore_rotation_rad: 0.1, ..Default::default() };
    let operator = ScriptedOperator::new(route, script).unwrap();
    let tool = Tool::stick(length, 0.002, 8).unwrap();
    let settings = GuidanceSettings { d_safe_m, time_limit_s: 1.0, field_error_m: epsilon, ..Default::default() };

    let none = Guidance::None { v_max_m_s: settings.v_max_m_s, w_max_rad_s: settings.w_max_rad_s };
    let mut none = Kinematic::new(none, &operator, 500.0);
    let (_, unguided) = simulate(&operator, &tool, &mut none, &truth, settings.d_safe_m, 500.0);
    assert!(unguided.penetrations >= 2 && unguided.max_depth_m > 0.005, "the script must hit tissue: {unguided:?}");

    let qp = Box::new(GuidanceQp::rigid(tool.clone(), settings).unwrap());
    let mut guided = Kinematic::new(Guidance::Qp { qp, field: Arc::new(learned.field.clone()) }, &operator, 500.0);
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

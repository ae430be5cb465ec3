//! The follower side of the cross-process tests: a phantom field built and signed in a
//! temporary folder, a `follower.toml` for it (the shipped one with a test
//! installation's settings changed, as data), and helpers to watch the state stream.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use ct_volume::mask::MaskSettings;
use ct_volume::phantom::{head_phantom, PhantomSettings};
use follower_core::cycle::Registration;
use follower_core::kinematics::{solve_pose, Joints, Pose};
use follower_site::config::{DriverSection, FollowerConfig, RegistrationSection, ToolSection};
use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use neural_field::artifact::ModelInfo;
use neural_field::{AnyField, GridField, SdfVolume};
use proto::keys;
use proto::messages::{FieldRef, FollowerState};
use proto::net::ZenohSection;
use zenoh::Wait;

pub const TOOL: (f64, f64, usize) = (0.04, 0.002, 8);

pub fn registration() -> Registration {
    Registration { rotation: Matrix3::identity(), translation: Vector3::new(0.3, -0.45, 0.35) }
}

/// The flange outside the phantom's face, the tool pointing posteriorly (patient -y).
pub fn start_pose() -> Pose {
    let down_y = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_2);
    registration().to_base(&Pose {
        rotation: down_y.to_rotation_matrix().into_inner(),
        translation: Vector3::new(0.0, 0.16, -0.04),
    })
}

pub fn field_ref() -> FieldRef {
    FieldRef { patient_id: "phantom".into(), field_id: "airway".into(), version: 1 }
}

/// The padded head phantom's wall and its exact distance volume, made once per test
/// process: every session's field and judge come from it (each from nothing took 4 s of
/// both cores, and a dozen sessions ask).
pub struct PhantomWall {
    pub wall: neural_field::WallField,
    pub volume: SdfVolume,
}

pub fn phantom_wall() -> &'static PhantomWall {
    static WALL: std::sync::OnceLock<PhantomWall> = std::sync::OnceLock::new();
    WALL.get_or_init(|| {
        let scan = follower_analysis::study::pad_anterior(head_phantom(&PhantomSettings::small()), 0.06).unwrap();
        let wall = neural_field::WallField::new(&scan, &MaskSettings::default()).unwrap();
        let volume = wall.volume().unwrap();
        PhantomWall { wall, volume }
    })
}

/// Builds and signs the phantom's grid field in `dir/field`, with its key in `dir/keys`.
pub fn signed_field(dir: &Path) -> GridField {
    let volume = phantom_wall().volume.clone();
    let field = AnyField::Grid(GridField::new(volume.clone()));
    // The grid interpolates the very volume these tests judge against: certified exact.
    let accuracy = proto::messages::FieldAccuracy {
        band_m: 0.02,
        voxel_size_m: volume.voxel_size(),
        distance_mean_m: 0.0,
        distance_p99_m: 0.0,
        distance_max_m: 0.0,
        gradient_mean: 0.0,
        gradient_max: 0.0,
        points_evaluated: 0,
        certified_error_m: Some(0.0),
        certification: None,
        gradient_angle_p99_deg: None,
    };
    let info = ModelInfo {
        field: field_ref(),
        source_scan_sha256: "ab".repeat(32),
        scan_notes: Vec::new(),
        accuracy: Some(accuracy),
    };
    neural_field::save_model(&dir.join("field"), &field, &info).unwrap();
    let (secret, _) = field_store::keys::generate(&dir.join("keys"), "store-a").unwrap();
    field_store::keys::sign_model(&dir.join("field"), &secret, "store-a").unwrap();
    GridField::new(volume)
}

/// The field of [`signed_field`] again as version `version`, re-signed, in
/// `dir/field-v<version>` (its manifest differs from every other version's).
pub fn resigned_version(dir: &Path, version: u64) -> std::path::PathBuf {
    let out = dir.join(format!("field-v{version}"));
    std::fs::create_dir_all(&out).unwrap();
    for name in ["weights.safetensors", "manifest.json"] {
        std::fs::copy(dir.join("field").join(name), out.join(name)).unwrap();
    }
    let mut manifest = neural_field::artifact::read_manifest(&out).unwrap();
    manifest.field.version = version;
    manifest.created_ns += version;
    manifest.signature = None;
    neural_field::artifact::write_manifest(&out, &manifest).unwrap();
    field_store::keys::sign_model(&out, &dir.join("keys/store-a.key"), "store-a").unwrap();
    out
}

/// The fixture's clearance, metres: small against the short tool and the phantom.
pub const D_SAFE_M: f64 = 0.003;

/// A file of `deploy/`, as shipped.
pub fn deploy_file(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy").join(name)
}

/// `deploy/follower.toml` as shipped, as data (not validated: its paths are an
/// installation's): what every test's follower config is made from.
pub fn shipped_follower_config() -> FollowerConfig {
    site_common::config::read_toml(&deploy_file("follower.toml")).expect("deploy/follower.toml")
}

/// The UR5e's joints at [`start_pose`].
pub fn start_joints() -> Joints {
    solve_pose(&[0.0, -1.3, 1.6, -1.9, -1.57, 0.0], &start_pose(), 500).expect("the start pose is reachable")
}

/// The tests' follower: the shipped config with what a test installation changes. A
/// client of `router`; the fixture's short tool, registration and clearance; the
/// phantom's field from `field/`, signed by `keys/store-a.pub` ([`signed_field`]); the
/// simulated UR5e at [`start_joints`]; recordings in `recordings/`; and a 250 ms
/// watchdog instead of the shipped 50 ms, so a loaded test machine pausing the command
/// thread is not a lost link (the WAN test runs the shipped one too).
pub fn follower_config(router: &str) -> FollowerConfig {
    let mut config = shipped_follower_config();
    config.zenoh = ZenohSection::client_of(router);
    config.control.stale_timeout_ms = 250.0;
    config.tool = ToolSection { length_m: TOOL.0, radius_m: TOOL.1, samples: TOOL.2 };
    config.guidance.d_safe_m = D_SAFE_M;
    let t = registration().translation;
    config.registration = RegistrationSection { translation_m: [t.x, t.y, t.z], rotation_xyzw: [0.0, 0.0, 0.0, 1.0] };
    let field = field_ref();
    (config.field.patient_id, config.field.field_id, config.field.version) =
        (field.patient_id, field.field_id, field.version);
    config.field.dir = "field".into();
    config.field.trusted_keys = vec!["keys/store-a.pub".into()];
    config.driver = DriverSection::Simulated { initial_joints_rad: start_joints() };
    config.recording.dir = Some("recordings".into());
    config
}

/// `config`'s field fetched from the store at start into `dir` (relative to the config),
/// waiting up to `timeout_s` for the store's answers.
pub fn fetched_from_store(mut config: FollowerConfig, dir: &str, timeout_s: f64) -> FollowerConfig {
    config.field.dir = dir.into();
    config.field.fetch_from_store = true;
    config.field.fetch_timeout_s = timeout_s;
    config
}

/// `config` written as `dir/follower.toml`.
pub fn write_follower_config(dir: &Path, config: &FollowerConfig) -> PathBuf {
    let path = dir.join("follower.toml");
    site_common::config::write_toml(&path, config).expect("the follower config is written");
    path
}

/// The tests' follower of [`follower_config`] written in `dir`.
pub fn write_config(dir: &Path, router: &str) -> PathBuf {
    write_follower_config(dir, &follower_config(router))
}

pub fn wire(pose: &Pose) -> proto::Pose {
    follower_core::follower::wire_pose(pose)
}

/// The robot's state stream, decoded, while the returned subscriber lives.
pub fn subscribe_states(
    session: &zenoh::Session,
) -> (zenoh::pubsub::Subscriber<()>, std::sync::mpsc::Receiver<FollowerState>) {
    let (state_tx, states) = std::sync::mpsc::channel();
    let subscriber = session
        .declare_subscriber(keys::state("ur5e-1").unwrap())
        .callback(move |s| {
            let _ = state_tx.send(proto::decode::<FollowerState>(&s.payload().to_bytes()).unwrap());
        })
        .wait()
        .unwrap();
    (subscriber, states)
}

/// Waits up to 10 s for a state that satisfies `done`.
pub fn wait_state(
    states: &std::sync::mpsc::Receiver<FollowerState>,
    what: &str,
    done: impl Fn(&FollowerState) -> bool,
) -> FollowerState {
    wait_state_within(states, Duration::from_secs(10), what, done)
}

/// Waits up to `within` for a state that satisfies `done`.
pub fn wait_state_within(
    states: &std::sync::mpsc::Receiver<FollowerState>,
    within: Duration,
    what: &str,
    done: impl Fn(&FollowerState) -> bool,
) -> FollowerState {
    let deadline = Instant::now() + within;
    let mut last = None;
    while Instant::now() < deadline {
        if let Ok(s) = states.recv_timeout(Duration::from_millis(100)) {
            if done(&s) {
                return s;
            }
            last = Some(s);
        }
    }
    panic!("no state where {what} within {within:?}; last {last:?}");
}

/// The phantom's fast field, learned once per test process (800 steps, so it does not
/// depend on the machine's speed) from the distance to the scan's wall, that wall (the
/// exact distance sessions are judged against, along the whole tool), and S8's
/// epsilon: its certified error against the wall, the largest distance error in the
/// band, on the voxels or off the grid (its residual corrects the voxels exactly where
/// the network is worst, so there the off-grid points bound it), with nothing added.
pub struct LearnedPhantom {
    pub field: AnyField,
    pub truth: &'static neural_field::WallField,
    pub epsilon_m: f64,
    /// The manifest's accuracy record, the certified error included.
    pub accuracy: proto::messages::FieldAccuracy,
}

pub fn learned_phantom() -> &'static LearnedPhantom {
    static LEARNED: std::sync::OnceLock<LearnedPhantom> = std::sync::OnceLock::new();
    LEARNED.get_or_init(|| {
        use field_training::eval::{evaluate_against_wall, EvalSettings};
        use field_training::train::{train, ModelChoice, TrainSettings};
        use neural_field::fast::FastConfig;
        let PhantomWall { wall, volume } = phantom_wall();
        let settings = TrainSettings {
            budget: Duration::from_secs(600),
            max_steps: Some(800),
            target: None,
            threads: 2,
            report_every: Duration::from_secs(3600),
            ..Default::default()
        };
        let config = FastConfig::for_voxel_size(volume.voxel_size());
        let (field, _) = train(volume, &ModelChoice::Fast(config), &settings, |_| {}).unwrap();
        // A million off-grid points: the residual makes the voxels exact where the network
        // is worst, so the largest error lies between them (10,000 points found 0.84 mm of
        // the 1.33 mm a million find).
        // Certified against the scan's wall: exact on the voxels (the volume is the wall's
        // distance there) and searched between them.
        let report = evaluate_against_wall(
            &field,
            volume,
            wall,
            &EvalSettings { off_grid_points: 1_000_000, ..Default::default() },
        );
        let largest = report.certified_error_m();
        eprintln!(
            "learned phantom field: band max {:.3} mm on the voxels, {:.3} mm off the grid",
            report.on_voxels.distance_max_m * 1e3,
            report.off_grid.distance_max_m * 1e3
        );
        LearnedPhantom { field, truth: wall, epsilon_m: largest, accuracy: report.accuracy() }
    })
}

/// Saves and signs the learned phantom field in `dir/field`, its key in `dir/keys`.
pub fn signed_learned_field(dir: &Path) -> &'static LearnedPhantom {
    let learned = learned_phantom();
    let info = ModelInfo {
        field: field_ref(),
        source_scan_sha256: "cd".repeat(32),
        scan_notes: Vec::new(),
        accuracy: Some(learned.accuracy),
    };
    neural_field::save_model(&dir.join("field"), &learned.field, &info).unwrap();
    let (secret, _) = field_store::keys::generate(&dir.join("keys"), "store-a").unwrap();
    field_store::keys::sign_model(&dir.join("field"), &secret, "store-a").unwrap();
    learned
}

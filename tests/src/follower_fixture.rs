//! The follower side of the cross-process tests: a phantom field built and signed in a
//! temporary folder, a `follower.toml` for it, and helpers to watch the state stream.

use std::path::Path;
use std::time::{Duration, Instant};

use ct_volume::mask::MaskSettings;
use ct_volume::phantom::{head_phantom, PhantomSettings};
use follower_core::cycle::Registration;
use follower_core::kinematics::Pose;
use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use neural_field::artifact::ModelInfo;
use neural_field::{AnyField, GridField, SdfVolume};
use proto::keys;
use proto::messages::{FieldRef, FollowerState};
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

pub fn write_config(dir: &Path, endpoint: &str, q0: &[f64; 6]) -> std::path::PathBuf {
    write_config_with_driver(dir, endpoint, &format!("kind = \"simulated\"\ninitial_joints_rad = {q0:?}"))
}

pub fn write_config_with_driver(dir: &Path, endpoint: &str, driver: &str) -> std::path::PathBuf {
    write_config_full(dir, &format!("listen = [\"{endpoint}\"]"), "dir = \"field\"", driver)
}

pub fn write_config_full(dir: &Path, zenoh: &str, field: &str, driver: &str) -> std::path::PathBuf {
    let t = registration().translation;
    // Peer unless the caller names a mode (clients of a router, as at a site).
    let zenoh = if zenoh.contains("mode") { zenoh.to_owned() } else { format!("mode = \"peer\"\n{zenoh}") };
    let text = format!(
        r#"robot_id = "ur5e-1"
[zenoh]
{zenoh}
[control]
rate_hz = 500
# Generous, so a loaded test machine pausing the command thread is not a lost link.
stale_timeout_ms = 250
state_rate_hz = 50
[tool]
length_m = {}
radius_m = {}
samples = {}
[guidance]
d_safe_m = 0.003
[registration]
translation_m = [{}, {}, {}]
rotation_xyzw = [0.0, 0.0, 0.0, 1.0]
[field]
patient_id = "phantom"
field_id = "airway"
version = 1
{field}
trusted_keys = ["keys/store-a.pub"]
[driver]
{driver}
[recording]
dir = "recordings"
"#,
        TOOL.0, TOOL.1, TOOL.2, t.x, t.y, t.z
    );
    let path = dir.join("follower.toml");
    std::fs::write(&path, text).unwrap();
    path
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
        use neural_field::eval::{evaluate_against_wall, EvalSettings};
        use neural_field::fast::FastConfig;
        use neural_field::train::{train, ModelChoice, TrainSettings};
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

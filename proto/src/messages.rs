//! Every message that crosses the network, as plain serde types in SI units and the
//! frames of `shared/DESIGN.md`.
//!
//! Field names are part of the wire format (the codec writes them, so other languages
//! decode a message into a named map); renaming one is a format change and bumps
//! [`crate::codec::FORMAT_VERSION`].

use std::collections::BTreeMap;
use std::fmt;
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::geometry::{Aabb, Pose, Vector3};

/// The surgeon's command for one robot: the absolute target pose of the tool flange
/// (`tool0`) in the `base` frame. Self-contained, so that a lost command costs nothing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LeaderCommand {
    /// The robot this command is for; must match the key it was published on.
    pub robot_id: String,
    /// The leader session this command belongs to: a nonzero number the leader draws
    /// at random when it starts, so a restarted leader is a new session (S3).
    pub session: u64,
    /// Sequence number within the session, starting at 1; the follower drops any
    /// command of a session not newer than the last one of it it applied (S3).
    pub seq: u64,
    /// Sender's wall clock, nanoseconds since the UNIX epoch. Informational only: the
    /// follower's watchdog uses its own monotonic clock (clocks across sites disagree).
    pub stamp_ns: u64,
    /// Target pose of the flange in `base`.
    pub target: Pose,
    /// Gripper opening angle in radians, `0` closed.
    pub gripper_rad: f64,
    pub buttons: Buttons,
    /// The leader's current estimate of the link round-trip time in seconds, `None` until
    /// it has measured one.
    pub link_rtt_s: Option<f64>,
}

/// The operator's buttons as the leader read them when it sent the command.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Buttons {
    /// The engage button is held (engaging itself goes through an [`EngageRequest`]).
    pub engage: bool,
    /// The clutch (indexing) is released: the leader is not moving the target.
    pub clutch: bool,
    /// The dead-man switch is pressed; without it the follower holds.
    pub dead_man: bool,
}

/// What the operator asks of the follower's motion authority.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum EngageAction {
    /// Start following commands, guided by exactly this field (S1, S4).
    Engage { field: FieldRef },
    /// Stop following and hold.
    Disengage,
}

/// An operator's engage or disengage request, sent as a Zenoh query to the follower.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EngageRequest {
    pub robot_id: String,
    /// Chosen by the leader, echoed in the reply.
    pub request_id: u64,
    /// The asking leader's session ([`LeaderCommand::session`]): an engage is granted
    /// only on a fresh command of this session, which the follower then follows.
    pub session: u64,
    pub stamp_ns: u64,
    pub action: EngageAction,
}

/// Why the follower refused an engage request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RefusalReason {
    /// No field is loaded, or the loaded one failed verification (S4).
    FieldNotVerified,
    /// The loaded field is not the one the request names (patient, field or version).
    FieldMismatch,
    /// The dead-man switch is not pressed in the newest command.
    DeadManReleased,
    /// No valid command arrived within the watchdog timeout (S2).
    NoFreshCommand,
    /// The follower is in a fault that needs attention at the robot.
    Faulted,
    /// The newest command is another leader session's than the request's (S3).
    OtherSession,
    /// The request was malformed or for another robot.
    InvalidRequest,
}

/// The outcome of an [`EngageRequest`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum EngageOutcome {
    Engaged,
    Disengaged,
    Refused { reason: RefusalReason, detail: String },
}

/// The follower's answer to an [`EngageRequest`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EngageReply {
    pub robot_id: String,
    /// The `request_id` of the request answered.
    pub request_id: u64,
    pub stamp_ns: u64,
    pub outcome: EngageOutcome,
}

/// Why the follower is holding still.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HoldReason {
    /// Just started; waiting for an engage (S1).
    Startup,
    /// The operator disengaged.
    OperatorRequest,
    /// No valid command within the watchdog timeout (S2).
    StaleCommands,
    /// The dead-man switch was released.
    DeadManReleased,
    /// The guidance QP's solver failed, or not even its recovery problem solved (S6).
    SolverFailure,
    /// The guidance step took longer than its time limit (S6).
    TimeLimit,
    /// The field refused the query, e.g. a non-finite pose (S6).
    FieldError,
    /// A distance, gradient, command or solution was not a finite number (S6).
    NonFinite,
    /// Switching to a new field version (only done while holding).
    FieldSwitch,
    /// The corrected velocity cannot be delivered exactly within the UR5e's joint
    /// speed and position limits or near a singularity (S7); holding is safer than
    /// delivering a different one.
    JointLimit,
}

/// The follower's motion mode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum Mode {
    /// Zero velocity, and why.
    Hold { reason: HoldReason },
    /// Following commands; no constraint is active this cycle.
    Engaged,
    /// Following commands with the guidance correcting them.
    Guided { active_constraints: u32 },
    /// Following with the recovery problem (S6): the normal constraints could not all
    /// hold, so the samples inside the margin may not approach tissue any further;
    /// the operator can steer out, and the follower returns to `Guided` by itself.
    Recovering { inside_margin: u32 },
    /// Stopped by a fault that needs attention; never leaves by itself. The reason is
    /// shared (`Arc<str>`, a string on the wire), so the follower's control thread
    /// hands the mode on every faulted cycle without copying it.
    Fault {
        #[serde(with = "shared_text")]
        reason: Arc<str>,
    },
}

/// `Arc<str>` as a plain string on the wire.
mod shared_text {
    use std::sync::Arc;

    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(text: &Arc<str>, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_str(text)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(deserializer: D) -> Result<Arc<str>, D::Error> {
        String::deserialize(deserializer).map(Arc::from)
    }
}

impl Mode {
    /// Whether the follower is following commands (engaged, guided or recovering).
    pub fn is_following(&self) -> bool {
        matches!(self, Mode::Engaged | Mode::Guided { .. } | Mode::Recovering { .. })
    }
}

/// Compute time of each stage of the last control cycle, in seconds.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CycleTimings {
    pub field_query_s: f64,
    pub qp_s: f64,
    pub ik_s: f64,
    pub total_s: f64,
}

/// Running totals since the follower started.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FollowerCounters {
    /// Commands that decoded and validated.
    pub commands_accepted: u64,
    /// Commands dropped for a sequence number not newer than the last applied (S3).
    pub commands_out_of_order: u64,
    /// Commands dropped for coming from a leader session other than the one followed,
    /// or from one a newer session replaced (S3).
    pub commands_other_session: u64,
    /// Commands that failed to decode or validate.
    pub commands_invalid: u64,
    /// Times the watchdog found the command stream stale (S2).
    pub stale_events: u64,
    /// Control cycles that overran their period.
    pub cycle_overruns: u64,
}

/// The follower's state, published at a steady rate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FollowerState {
    pub robot_id: String,
    pub seq: u64,
    pub stamp_ns: u64,
    pub mode: Mode,
    /// Sequence number of the last command applied, `None` before the first.
    pub last_applied_seq: Option<u64>,
    /// The leader session of that command ([`LeaderCommand::session`]).
    pub last_applied_session: Option<u64>,
    /// The flange pose the newest command asked for, in `base`.
    pub commanded: Option<Pose>,
    /// The flange pose after guidance, in `base`.
    pub corrected: Option<Pose>,
    /// The measured flange pose, in `base`.
    pub actual: Pose,
    /// Smallest field distance over the tool's sample points minus the tool radius, in
    /// metres; `None` while no field is loaded.
    pub min_clearance_m: Option<f64>,
    /// The field in use, `None` while none is loaded and verified.
    pub field: Option<FieldRef>,
    /// A newer version of the field, fetched and verified, that replaces `field` at
    /// the follower's next hold (S4: never under a moving tool): what the operator's
    /// display shows as waiting, and what the next engage may name. Absent in states
    /// from followers before it existed.
    #[serde(default)]
    pub field_waiting: Option<FieldRef>,
    /// The newest version of the field that this follower fetched and refused (its
    /// signature, manifest, contents or certified error failed verification), and why:
    /// the operator's display shows it, so a new scan that will not be used is never
    /// silent. Absent while none was refused, and in states from followers before it
    /// existed.
    #[serde(default)]
    pub field_refused: Option<FieldRefusal>,
    pub timings: CycleTimings,
    pub counters: FollowerCounters,
}

/// The force and torque for the leader to render, in the `base` frame: the correction
/// the guidance applied, capped to what the haptic device renders.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HapticFeedback {
    pub robot_id: String,
    pub seq: u64,
    pub stamp_ns: u64,
    pub force_n: Vector3,
    pub torque_nm: Vector3,
}

/// Names one immutable version of one patient's field.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FieldRef {
    pub patient_id: String,
    pub field_id: String,
    /// Versions are numbered from 1 per (patient, field) and never reused.
    pub version: u64,
}

impl FieldRef {
    /// Whether this names the same patient's same field as `other`.
    pub fn same_field_as(&self, other: &FieldRef) -> bool {
        self.patient_id == other.patient_id && self.field_id == other.field_id
    }

    /// Whether this is a later version of the same patient's same field as `other`.
    pub fn is_newer_version_of(&self, other: &FieldRef) -> bool {
        self.same_field_as(other) && self.version > other.version
    }
}

impl fmt::Display for FieldRef {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}/v{}", self.patient_id, self.field_id, self.version)
    }
}

/// A field version the follower refused, and why (at most
/// [`crate::validate::MAX_TEXT_LEN`] bytes).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FieldRefusal {
    pub field: FieldRef,
    pub reason: String,
}

impl FieldRefusal {
    /// `field` refused for `reason`, cut to fit a message.
    pub fn new(field: FieldRef, reason: &str) -> Self {
        Self { field, reason: crate::validate::fit_text(reason) }
    }
}

/// The kind of model a field holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelKind {
    /// Multiresolution feature grids with a small MLP head (the default).
    Fast,
    /// The source method's coordinate MLP (reference).
    Mlp,
    /// Interpolation of the distance volume itself (reference).
    Grid,
}

/// A model's kind and its numeric hyper-parameters (layer sizes, levels, ...).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSpec {
    pub kind: ModelKind,
    pub hyper_parameters: BTreeMap<String, f64>,
}

/// Measured accuracy of a field against the scan's exact distance volume, in the
/// evaluation band (air within `band_m` of the wall).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FieldAccuracy {
    pub band_m: f64,
    pub voxel_size_m: f64,
    pub distance_mean_m: f64,
    pub distance_p99_m: f64,
    pub distance_max_m: f64,
    /// Norm of the difference to the distance volume's gradient (dimensionless).
    pub gradient_mean: f64,
    pub gradient_max: f64,
    pub points_evaluated: u64,
    /// The certified largest distance error, metres: the largest over the band's voxels
    /// and the random points between them, S8's epsilon (DESIGN.md S4, S8). Absent in
    /// manifests written before it existed, which the follower refuses.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub certified_error_m: Option<f64>,
    /// What `certified_error_m` is the largest error over, and how it was taken. Absent
    /// in manifests written before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub certification: Option<Certification>,
    /// 99th percentile of the angle between the field's gradient and the distance
    /// volume's (its interpolated central differences) at the off-grid points, degrees.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gradient_angle_p99_deg: Option<f64>,
}

/// How a field's certified error was measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Certification {
    /// Band voxels measured (every air voxel of the band, unless fewer were sampled).
    pub band_voxels: u64,
    /// Random points between them, each within half a voxel of a band voxel.
    pub off_grid_points: u64,
    /// Seed of those points, so the measurement can be repeated.
    pub seed: u64,
    pub method: CertificationMethod,
}

/// What kind of bound a certified error is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CertificationMethod {
    /// The largest |field - volume| found at the sampled points, against the scan's
    /// distance volume (trilinear between voxels): a measured maximum, not a bound that
    /// holds between the samples by proof.
    SampledMaximum,
    /// The largest |field - wall| found at the same kind of points, against the exact
    /// distance to the scan's threshold isosurface (where the scan shows the wall, which
    /// the voxel volume misses by up to a voxel): what clearance is judged by, so S8's
    /// epsilon covers the voxel staircase too. Still a measured maximum.
    SampledMaximumAgainstIsosurface,
}

/// One payload file of a field and its digest.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PayloadDigest {
    /// File name inside the model folder, e.g. `weights.safetensors`.
    pub name: String,
    /// Lower-case hex sha256 of the file's bytes.
    pub sha256: String,
    pub size_bytes: u64,
}

/// The signature over a manifest (computed with `signature` absent).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ManifestSignature {
    /// Identifies the signing key among the follower's trusted keys.
    pub key_id: String,
    /// Lower-case hex Ed25519 signature (64 bytes).
    pub ed25519_hex: String,
}

/// A field model's `manifest.json` (DESIGN.md "Model artifacts").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FieldManifest {
    pub schema_version: u32,
    pub field: FieldRef,
    /// Lower-case hex sha256 of the scan the field was built from.
    pub source_scan_sha256: String,
    /// What reading that scan did or warned about (a gantry tilt corrected, slices
    /// resampled, lossy compressed pixel data), as the field store's report printed it:
    /// clinical facts the surgical team must see wherever the field is used. Left out
    /// when there are none, so a manifest written before it signs as it did.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub scan_notes: Vec<String>,
    /// The frame the model is defined in; always `patient`.
    pub frame: String,
    /// Where the model answers; outside it answers conservatively.
    pub bounds: Aabb,
    pub model: ModelSpec,
    /// `None` until the model has been evaluated.
    pub accuracy: Option<FieldAccuracy>,
    pub payloads: Vec<PayloadDigest>,
    pub created_ns: u64,
    /// `None` until signed.
    pub signature: Option<ManifestSignature>,
}

/// What happened to a field version.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FieldEvent {
    Added,
    Activated,
}

/// Published by a field store when a version is added or activated.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FieldAnnouncement {
    pub field: FieldRef,
    pub event: FieldEvent,
    pub stamp_ns: u64,
    /// Lower-case hex sha256 of the signed manifest's bytes.
    pub manifest_sha256: String,
}

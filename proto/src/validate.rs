//! Validation after decoding: every rule a receiver applies before it trusts a message,
//! as pure functions of the message, the configured limits and the receiver's clock.
//!
//! Rules: numbers are finite; quaternions are unit within 1e-3 (renormalised) and
//! refused beyond; command positions lie inside the configured workspace box; timestamps
//! are after 2020 and within the allowed clock skew of the receiver's wall clock;
//! sequence numbers start at 1; identifiers are short and safe to use as key-expression
//! chunks and file names. Each error names the message, the field and what was wrong.

use std::fmt;

use crate::geometry::{Aabb, Pose, Quaternion, Vector3};
use crate::messages::*;

/// Largest deviation of a quaternion's norm from 1 that is renormalised rather than
/// refused (DESIGN.md).
pub const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;
/// 2020-01-01T00:00:00Z in nanoseconds since the UNIX epoch: nothing older is sane.
pub const EARLIEST_SANE_STAMP_NS: u64 = 1_577_836_800_000_000_000;
/// Longest identifier (robot, patient, field, key, payload name), in bytes.
pub const MAX_ID_LEN: usize = 64;
/// Longest free-text field (fault reasons, refusal details), in bytes.
pub const MAX_TEXT_LEN: usize = 512;
/// Most payload files one field may have.
pub const MAX_PAYLOADS: usize = 32;
/// Most notes a field manifest may carry about its scan.
pub const MAX_SCAN_NOTES: usize = 32;

/// Free text as a message may carry it: control characters as spaces, cut to
/// [`MAX_TEXT_LEN`] bytes (at a character).
pub fn fit_text(text: &str) -> String {
    let mut text: String = text.chars().map(|c| if c.is_control() { ' ' } else { c }).collect();
    if text.len() > MAX_TEXT_LEN {
        let mut end = MAX_TEXT_LEN;
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        text.truncate(end);
    }
    text
}

/// A scan's notes as a manifest may carry them: control characters as spaces, each
/// note cut to [`MAX_TEXT_LEN`] bytes (at a character), and beyond [`MAX_SCAN_NOTES`]
/// one last note saying how many were left out, never a manifest that fails validation.
pub fn manifest_scan_notes(notes: &[String]) -> Vec<String> {
    let mut kept: Vec<String> = notes.iter().take(MAX_SCAN_NOTES).map(|n| fit_text(n)).collect();
    if notes.len() > MAX_SCAN_NOTES {
        kept[MAX_SCAN_NOTES - 1] =
            format!("{} more notes about the scan; see its report", notes.len() - (MAX_SCAN_NOTES - 1));
    }
    kept
}
/// Most hyper-parameters one model may list.
pub const MAX_HYPER_PARAMETERS: usize = 64;
/// The manifest schema this code reads.
pub const MANIFEST_SCHEMA_VERSION: u32 = 1;

/// Limits a receiver configures.
#[derive(Debug, Clone, PartialEq)]
pub struct ValidationLimits {
    /// Box in the `base` frame, metres, that command target positions must lie in.
    pub workspace: Aabb,
    /// Largest allowed difference between a sender's timestamp and the receiver's wall
    /// clock, seconds. Coarse on purpose: it catches nonsense, not latency (the
    /// watchdog measures staleness on the receiver's monotonic clock).
    pub max_clock_skew_s: f64,
    /// Largest gripper opening, radians.
    pub max_gripper_rad: f64,
    /// Largest believable link round-trip time, seconds.
    pub max_link_rtt_s: f64,
    /// Largest feedback force magnitude, newtons, and torque magnitude, newton-metres.
    pub max_feedback_force_n: f64,
    pub max_feedback_torque_nm: f64,
}

impl Default for ValidationLimits {
    fn default() -> Self {
        Self {
            // The UR5e reaches 0.85 m from its base axis.
            workspace: Aabb { min: Vector3::new(-0.9, -0.9, -0.3), max: Vector3::new(0.9, 0.9, 1.2) },
            max_clock_skew_s: 300.0,
            max_gripper_rad: std::f64::consts::PI,
            max_link_rtt_s: 10.0,
            max_feedback_force_n: 50.0,
            max_feedback_torque_nm: 5.0,
        }
    }
}

/// Everything validation depends on besides the message.
#[derive(Debug, Clone, PartialEq)]
pub struct ValidationContext {
    pub limits: ValidationLimits,
    /// The receiver's wall clock, nanoseconds since the UNIX epoch.
    pub now_ns: u64,
}

/// What was wrong with a field.
#[derive(Debug, Clone, PartialEq)]
pub enum Problem {
    NotFinite { value: f64 },
    QuaternionNorm { norm: f64 },
    OutsideWorkspace { value: f64, min: f64, max: f64 },
    OutOfRange { value: f64, min: f64, max: f64 },
    StampTooOld { stamp_ns: u64 },
    ClockSkew { skew_s: f64, max_s: f64 },
    SequenceZero,
    SessionZero,
    SequenceTooLarge { seq: u64 },
    BadIdentifier { value: String, reason: &'static str },
    TextTooLong { len: usize, max: usize },
    BadHex { expected_len: usize },
    Unsupported { found: String, expected: String },
    EmptyBox,
    TooMany { count: usize, max: usize },
    Duplicate { value: String },
    ControlCharacter,
    NothingMeasured,
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Problem::NotFinite { value } => write!(f, "{value} is not a finite number"),
            Problem::QuaternionNorm { norm } => {
                write!(f, "quaternion norm {norm} is more than {QUATERNION_NORM_TOLERANCE} from 1")
            }
            Problem::OutsideWorkspace { value, min, max } => {
                write!(f, "{value} m is outside the workspace [{min}, {max}] m")
            }
            Problem::OutOfRange { value, min, max } => write!(f, "{value} is outside [{min}, {max}]"),
            Problem::StampTooOld { stamp_ns } => write!(f, "timestamp {stamp_ns} ns is before 2020"),
            Problem::ClockSkew { skew_s, max_s } => {
                write!(f, "timestamp is {skew_s:.3} s from the receiver's clock (limit {max_s} s)")
            }
            Problem::SequenceZero => write!(f, "sequence numbers start at 1"),
            Problem::SessionZero => write!(f, "a leader session is a nonzero number"),
            Problem::SequenceTooLarge { seq } => write!(f, "sequence number {seq} is beyond 2^63"),
            Problem::BadIdentifier { value, reason } => write!(f, "identifier {value:?} {reason}"),
            Problem::TextTooLong { len, max } => write!(f, "{len} bytes is longer than {max}"),
            Problem::BadHex { expected_len } => {
                write!(f, "expected {expected_len} lower-case hexadecimal digits")
            }
            Problem::Unsupported { found, expected } => write!(f, "{found:?} is not supported (expected {expected})"),
            Problem::EmptyBox => write!(f, "box has min > max on some axis"),
            Problem::TooMany { count, max } => write!(f, "{count} entries, at most {max} allowed"),
            Problem::Duplicate { value } => write!(f, "{value:?} appears more than once"),
            Problem::ControlCharacter => write!(f, "contains a control character"),
            Problem::NothingMeasured => write!(f, "was measured at no point, so it certifies nothing"),
        }
    }
}

/// A message failed validation.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{message}.{field}: {problem}")]
pub struct ValidationError {
    pub message: &'static str,
    /// Dotted path of the offending field, e.g. `target.orientation`.
    pub field: String,
    pub problem: Problem,
}

/// A message that can be checked after decoding.
pub trait Validate: Sized {
    /// The message with quaternions renormalised, or the first rule it breaks.
    fn validate(self, ctx: &ValidationContext) -> Result<Self, ValidationError>;
}

/// Carries the message name so each rule can build its error.
struct Check {
    message: &'static str,
}

type Checked<T = ()> = Result<T, ValidationError>;

impl Check {
    fn fail<T>(&self, field: &str, problem: Problem) -> Checked<T> {
        Err(ValidationError { message: self.message, field: field.to_owned(), problem })
    }

    fn finite(&self, field: &str, value: f64) -> Checked {
        if value.is_finite() {
            Ok(())
        } else {
            self.fail(field, Problem::NotFinite { value })
        }
    }

    fn range(&self, field: &str, value: f64, min: f64, max: f64) -> Checked {
        self.finite(field, value)?;
        if (min..=max).contains(&value) {
            Ok(())
        } else {
            self.fail(field, Problem::OutOfRange { value, min, max })
        }
    }

    fn vector(&self, field: &str, v: Vector3) -> Checked {
        self.finite(&format!("{field}.x"), v.x)?;
        self.finite(&format!("{field}.y"), v.y)?;
        self.finite(&format!("{field}.z"), v.z)
    }

    fn vector_norm_at_most(&self, field: &str, v: Vector3, max: f64) -> Checked {
        self.vector(field, v)?;
        let norm = v.norm();
        if norm <= max {
            Ok(())
        } else {
            self.fail(field, Problem::OutOfRange { value: norm, min: 0.0, max })
        }
    }

    fn quaternion(&self, field: &str, q: Quaternion) -> Checked<Quaternion> {
        for (axis, value) in [("x", q.x), ("y", q.y), ("z", q.z), ("w", q.w)] {
            self.finite(&format!("{field}.{axis}"), value)?;
        }
        let norm = q.norm();
        if (norm - 1.0).abs() <= QUATERNION_NORM_TOLERANCE {
            Ok(q.normalised())
        } else {
            self.fail(field, Problem::QuaternionNorm { norm })
        }
    }

    fn pose(&self, field: &str, pose: Pose) -> Checked<Pose> {
        self.vector(&format!("{field}.position"), pose.position)?;
        let orientation = self.quaternion(&format!("{field}.orientation"), pose.orientation)?;
        Ok(Pose { position: pose.position, orientation })
    }

    fn inside(&self, field: &str, p: Vector3, workspace: &Aabb) -> Checked {
        let axes = [
            ("x", p.x, workspace.min.x, workspace.max.x),
            ("y", p.y, workspace.min.y, workspace.max.y),
            ("z", p.z, workspace.min.z, workspace.max.z),
        ];
        for (axis, value, min, max) in axes {
            if !(min..=max).contains(&value) {
                return self.fail(&format!("{field}.{axis}"), Problem::OutsideWorkspace { value, min, max });
            }
        }
        Ok(())
    }

    fn stamp(&self, field: &str, stamp_ns: u64, ctx: &ValidationContext) -> Checked {
        if stamp_ns < EARLIEST_SANE_STAMP_NS {
            return self.fail(field, Problem::StampTooOld { stamp_ns });
        }
        let skew_s = (stamp_ns as f64 - ctx.now_ns as f64) / 1e9;
        if skew_s.abs() > ctx.limits.max_clock_skew_s {
            return self.fail(field, Problem::ClockSkew { skew_s, max_s: ctx.limits.max_clock_skew_s });
        }
        Ok(())
    }

    fn session(&self, field: &str, session: u64) -> Checked {
        if session == 0 {
            self.fail(field, Problem::SessionZero)
        } else {
            Ok(())
        }
    }

    fn seq(&self, field: &str, seq: u64) -> Checked {
        if seq == 0 {
            self.fail(field, Problem::SequenceZero)
        } else if seq > i64::MAX as u64 {
            self.fail(field, Problem::SequenceTooLarge { seq })
        } else {
            Ok(())
        }
    }

    fn id(&self, field: &str, value: &str) -> Checked {
        match identifier_problem(value) {
            None => Ok(()),
            Some(reason) => self.fail(field, Problem::BadIdentifier { value: truncated(value), reason }),
        }
    }

    fn text(&self, field: &str, value: &str) -> Checked {
        if value.len() <= MAX_TEXT_LEN {
            Ok(())
        } else {
            self.fail(field, Problem::TextTooLong { len: value.len(), max: MAX_TEXT_LEN })
        }
    }

    fn hex(&self, field: &str, value: &str, bytes: usize) -> Checked {
        let ok = value.len() == 2 * bytes && value.bytes().all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b));
        if ok {
            Ok(())
        } else {
            self.fail(field, Problem::BadHex { expected_len: 2 * bytes })
        }
    }

    fn field_ref(&self, field: &str, r: &FieldRef) -> Checked {
        self.id(&format!("{field}.patient_id"), &r.patient_id)?;
        self.id(&format!("{field}.field_id"), &r.field_id)?;
        self.seq(&format!("{field}.version"), r.version)
    }
}

/// Why `value` is not a valid identifier, or `None` if it is one. Identifiers become
/// key-expression chunks and file names, so they are limited to `[A-Za-z0-9_.-]`, at
/// most [`MAX_ID_LEN`] bytes, and may not start with `.`.
pub fn identifier_problem(value: &str) -> Option<&'static str> {
    if value.is_empty() {
        Some("is empty")
    } else if value.len() > MAX_ID_LEN {
        Some("is longer than 64 bytes")
    } else if value.starts_with('.') {
        Some("starts with '.'")
    } else if !value.bytes().all(|b| b.is_ascii_alphanumeric() || matches!(b, b'_' | b'-' | b'.')) {
        Some("has characters outside [A-Za-z0-9_.-]")
    } else {
        None
    }
}

fn truncated(value: &str) -> String {
    value.chars().take(MAX_ID_LEN + 1).collect()
}

impl Validate for LeaderCommand {
    fn validate(mut self, ctx: &ValidationContext) -> Result<Self, ValidationError> {
        let c = Check { message: "LeaderCommand" };
        c.id("robot_id", &self.robot_id)?;
        c.session("session", self.session)?;
        c.seq("seq", self.seq)?;
        c.stamp("stamp_ns", self.stamp_ns, ctx)?;
        self.target = c.pose("target", self.target)?;
        c.inside("target.position", self.target.position, &ctx.limits.workspace)?;
        c.range("gripper_rad", self.gripper_rad, 0.0, ctx.limits.max_gripper_rad)?;
        if let Some(rtt) = self.link_rtt_s {
            c.range("link_rtt_s", rtt, 0.0, ctx.limits.max_link_rtt_s)?;
        }
        Ok(self)
    }
}

impl Validate for EngageRequest {
    fn validate(self, ctx: &ValidationContext) -> Result<Self, ValidationError> {
        let c = Check { message: "EngageRequest" };
        c.id("robot_id", &self.robot_id)?;
        c.session("session", self.session)?;
        c.stamp("stamp_ns", self.stamp_ns, ctx)?;
        if let EngageAction::Engage { field } = &self.action {
            c.field_ref("action.engage.field", field)?;
        }
        Ok(self)
    }
}

impl Validate for EngageReply {
    fn validate(self, ctx: &ValidationContext) -> Result<Self, ValidationError> {
        let c = Check { message: "EngageReply" };
        c.id("robot_id", &self.robot_id)?;
        c.stamp("stamp_ns", self.stamp_ns, ctx)?;
        if let EngageOutcome::Refused { detail, .. } = &self.outcome {
            c.text("outcome.refused.detail", detail)?;
        }
        Ok(self)
    }
}

impl Validate for FollowerState {
    fn validate(mut self, ctx: &ValidationContext) -> Result<Self, ValidationError> {
        let c = Check { message: "FollowerState" };
        c.id("robot_id", &self.robot_id)?;
        c.seq("seq", self.seq)?;
        c.stamp("stamp_ns", self.stamp_ns, ctx)?;
        if let Mode::Fault { reason } = &self.mode {
            c.text("mode.fault.reason", reason)?;
        }
        if let Some(seq) = self.last_applied_seq {
            c.seq("last_applied_seq", seq)?;
        }
        if let Some(session) = self.last_applied_session {
            c.session("last_applied_session", session)?;
        }
        if let Some(pose) = self.commanded {
            self.commanded = Some(c.pose("commanded", pose)?);
        }
        if let Some(pose) = self.corrected {
            self.corrected = Some(c.pose("corrected", pose)?);
        }
        self.actual = c.pose("actual", self.actual)?;
        if let Some(clearance) = self.min_clearance_m {
            c.finite("min_clearance_m", clearance)?;
        }
        if let Some(field) = &self.field {
            c.field_ref("field", field)?;
        }
        if let Some(waiting) = &self.field_waiting {
            c.field_ref("field_waiting", waiting)?;
        }
        if let Some(refused) = &self.field_refused {
            c.field_ref("field_refused.field", &refused.field)?;
            c.text("field_refused.reason", &refused.reason)?;
        }
        let t = self.timings;
        for (name, value) in [
            ("timings.field_query_s", t.field_query_s),
            ("timings.qp_s", t.qp_s),
            ("timings.ik_s", t.ik_s),
            ("timings.total_s", t.total_s),
        ] {
            c.range(name, value, 0.0, 1.0)?;
        }
        Ok(self)
    }
}

impl Validate for HapticFeedback {
    fn validate(self, ctx: &ValidationContext) -> Result<Self, ValidationError> {
        let c = Check { message: "HapticFeedback" };
        c.id("robot_id", &self.robot_id)?;
        c.seq("seq", self.seq)?;
        c.stamp("stamp_ns", self.stamp_ns, ctx)?;
        c.vector_norm_at_most("force_n", self.force_n, ctx.limits.max_feedback_force_n)?;
        c.vector_norm_at_most("torque_nm", self.torque_nm, ctx.limits.max_feedback_torque_nm)?;
        Ok(self)
    }
}

impl Validate for FieldRef {
    fn validate(self, _ctx: &ValidationContext) -> Result<Self, ValidationError> {
        Check { message: "FieldRef" }.field_ref("", &self).map_err(|mut e| {
            e.field = e.field.trim_start_matches('.').to_owned();
            e
        })?;
        Ok(self)
    }
}

impl Validate for FieldManifest {
    /// Manifests are checked for structure only; their `created_ns` may be years old,
    /// so the clock-skew rule does not apply. Signatures are checked by the field store.
    fn validate(self, _ctx: &ValidationContext) -> Result<Self, ValidationError> {
        let c = Check { message: "FieldManifest" };
        if self.schema_version != MANIFEST_SCHEMA_VERSION {
            return c.fail(
                "schema_version",
                Problem::Unsupported {
                    found: self.schema_version.to_string(),
                    expected: MANIFEST_SCHEMA_VERSION.to_string(),
                },
            );
        }
        c.field_ref("field", &self.field)?;
        c.hex("source_scan_sha256", &self.source_scan_sha256, 32)?;
        if self.scan_notes.len() > MAX_SCAN_NOTES {
            return c.fail("scan_notes", Problem::TooMany { count: self.scan_notes.len(), max: MAX_SCAN_NOTES });
        }
        for (i, note) in self.scan_notes.iter().enumerate() {
            let field = format!("scan_notes[{i}]");
            c.text(&field, note)?;
            // Notes are printed where the field is used: no terminal control sequences.
            if note.chars().any(char::is_control) {
                return c.fail(&field, Problem::ControlCharacter);
            }
        }
        if self.frame != "patient" {
            return c.fail("frame", Problem::Unsupported { found: self.frame.clone(), expected: "patient".into() });
        }
        c.vector("bounds.min", self.bounds.min)?;
        c.vector("bounds.max", self.bounds.max)?;
        let b = self.bounds;
        if !(b.min.x < b.max.x && b.min.y < b.max.y && b.min.z < b.max.z) {
            return c.fail("bounds", Problem::EmptyBox);
        }
        let params = &self.model.hyper_parameters;
        if params.len() > MAX_HYPER_PARAMETERS {
            return c
                .fail("model.hyper_parameters", Problem::TooMany { count: params.len(), max: MAX_HYPER_PARAMETERS });
        }
        for (name, value) in params {
            let field = format!("model.hyper_parameters.{}", truncated(name));
            c.id(&field, name)?;
            c.finite(&field, *value)?;
        }
        if let Some(a) = &self.accuracy {
            for (name, value) in [
                ("accuracy.band_m", a.band_m),
                ("accuracy.voxel_size_m", a.voxel_size_m),
                ("accuracy.distance_mean_m", a.distance_mean_m),
                ("accuracy.distance_p99_m", a.distance_p99_m),
                ("accuracy.distance_max_m", a.distance_max_m),
                ("accuracy.gradient_mean", a.gradient_mean),
                ("accuracy.gradient_max", a.gradient_max),
            ] {
                c.range(name, value, 0.0, 1e3)?;
            }
            if let Some(certified) = a.certified_error_m {
                c.range("accuracy.certified_error_m", certified, 0.0, 1e3)?;
            }
            if let Some(angle) = a.gradient_angle_p99_deg {
                c.range("accuracy.gradient_angle_p99_deg", angle, 0.0, 180.0)?;
            }
            if let Some(how) = &a.certification {
                if how.band_voxels + how.off_grid_points == 0 {
                    return c.fail("accuracy.certification", Problem::NothingMeasured);
                }
            }
        }
        if self.payloads.len() > MAX_PAYLOADS {
            return c.fail("payloads", Problem::TooMany { count: self.payloads.len(), max: MAX_PAYLOADS });
        }
        for (i, p) in self.payloads.iter().enumerate() {
            c.id(&format!("payloads[{i}].name"), &p.name)?;
            c.hex(&format!("payloads[{i}].sha256"), &p.sha256, 32)?;
            if self.payloads[..i].iter().any(|q| q.name == p.name) {
                return c.fail(&format!("payloads[{i}].name"), Problem::Duplicate { value: p.name.clone() });
            }
        }
        if let Some(s) = &self.signature {
            c.id("signature.key_id", &s.key_id)?;
            c.hex("signature.ed25519_hex", &s.ed25519_hex, 64)?;
        }
        Ok(self)
    }
}

impl Validate for FieldAnnouncement {
    fn validate(self, ctx: &ValidationContext) -> Result<Self, ValidationError> {
        let c = Check { message: "FieldAnnouncement" };
        c.field_ref("field", &self.field)?;
        c.stamp("stamp_ns", self.stamp_ns, ctx)?;
        c.hex("manifest_sha256", &self.manifest_sha256, 32)?;
        Ok(self)
    }
}

/// The wall clock now, nanoseconds since the UNIX epoch (0 if the clock is before 1970).
pub fn wall_clock_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

impl ValidationContext {
    /// Default limits and the receiver's wall clock now.
    pub fn now(limits: ValidationLimits) -> Self {
        Self { limits, now_ns: wall_clock_ns() }
    }
}

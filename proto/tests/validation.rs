//! Every validation rule, each with the bad value it exists to catch, and the decode
//! errors a receiver sees for malformed input.

use std::collections::BTreeMap;

use proto::codec::FORMAT_VERSION;
use proto::validate::Problem;
use proto::*;

const NOW_NS: u64 = 1_765_000_000_000_000_000;

fn ctx() -> ValidationContext {
    ValidationContext { limits: ValidationLimits::default(), now_ns: NOW_NS }
}

fn command() -> LeaderCommand {
    LeaderCommand {
        robot_id: "ur5e-1".into(),
        session: 0x5eed,
        seq: 42,
        stamp_ns: NOW_NS - 30_000_000,
        target: Pose { position: Vector3::new(0.3, -0.2, 0.4), orientation: Quaternion::IDENTITY },
        gripper_rad: 0.2,
        buttons: Buttons { engage: false, clutch: false, dead_man: true },
        link_rtt_s: Some(0.12),
    }
}

fn field() -> FieldRef {
    FieldRef { patient_id: "p-0042".into(), field_id: "airway".into(), version: 3 }
}

fn manifest() -> FieldManifest {
    FieldManifest {
        schema_version: 1,
        field: field(),
        source_scan_sha256: "ab".repeat(32),
        scan_notes: Vec::new(),
        frame: "patient".into(),
        bounds: Aabb { min: Vector3::new(-0.1, -0.1, -0.1), max: Vector3::new(0.1, 0.1, 0.1) },
        model: ModelSpec { kind: ModelKind::Fast, hyper_parameters: BTreeMap::from([("levels".into(), 16.0)]) },
        accuracy: None,
        payloads: vec![PayloadDigest { name: "weights.safetensors".into(), sha256: "cd".repeat(32), size_bytes: 10 }],
        created_ns: 1,
        signature: None,
    }
}

fn state() -> FollowerState {
    FollowerState {
        robot_id: "ur5e-1".into(),
        seq: 1,
        stamp_ns: NOW_NS,
        mode: Mode::Hold { reason: HoldReason::Startup },
        last_applied_seq: None,
        last_applied_session: None,
        commanded: None,
        corrected: None,
        actual: Pose::default(),
        min_clearance_m: Some(0.01),
        field: Some(field()),
        field_waiting: None,
        field_refused: None,
        timings: CycleTimings::default(),
        counters: FollowerCounters::default(),
    }
}

/// Asserts that `result` failed on `field` with a problem `check` accepts.
fn fails_on<T: std::fmt::Debug>(result: Result<T, ValidationError>, field: &str, check: impl Fn(&Problem) -> bool) {
    let err = result.expect_err("validation passed");
    assert_eq!(err.field, field, "{err}");
    assert!(check(&err.problem), "unexpected problem: {err}");
}

#[test]
fn a_good_command_passes_unchanged() {
    assert_eq!(command().validate(&ctx()).unwrap(), command());
}

#[test]
fn non_finite_numbers_are_refused() {
    for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
        let mut c = command();
        c.target.position.y = bad;
        fails_on(c.validate(&ctx()), "target.position.y", |p| matches!(p, Problem::NotFinite { .. }));
        let mut c = command();
        c.target.orientation.w = bad;
        fails_on(c.validate(&ctx()), "target.orientation.w", |p| matches!(p, Problem::NotFinite { .. }));
        let mut c = command();
        c.link_rtt_s = Some(bad);
        fails_on(c.validate(&ctx()), "link_rtt_s", |p| matches!(p, Problem::NotFinite { .. }));
    }
}

#[test]
fn a_nearly_unit_quaternion_is_renormalised() {
    let mut c = command();
    c.target.orientation = Quaternion::new(0.0, 0.0, 0.0, 1.0009);
    let valid = c.validate(&ctx()).unwrap();
    assert!((valid.target.orientation.norm() - 1.0).abs() < 1e-12);
}

#[test]
fn a_quaternion_far_from_unit_is_refused() {
    for w in [1.0011, 0.5, 0.0, 2.0] {
        let mut c = command();
        c.target.orientation = Quaternion::new(0.0, 0.0, 0.0, w);
        fails_on(c.validate(&ctx()), "target.orientation", |p| matches!(p, Problem::QuaternionNorm { .. }));
    }
}

#[test]
fn a_target_outside_the_workspace_is_refused() {
    let mut c = command();
    c.target.position.z = 1.5;
    fails_on(
        c.validate(&ctx()),
        "target.position.z",
        |p| matches!(p, Problem::OutsideWorkspace { value, .. } if *value == 1.5),
    );
    let mut c = command();
    c.target.position.x = -0.95;
    fails_on(c.validate(&ctx()), "target.position.x", |p| matches!(p, Problem::OutsideWorkspace { .. }));
}

#[test]
fn timestamps_before_2020_are_refused() {
    let mut c = command();
    c.stamp_ns = 1_000;
    fails_on(c.validate(&ctx()), "stamp_ns", |p| matches!(p, Problem::StampTooOld { .. }));
}

#[test]
fn timestamps_far_from_the_receivers_clock_are_refused() {
    for skew_s in [-301i64, 301] {
        let mut c = command();
        c.stamp_ns = (NOW_NS as i64 + skew_s * 1_000_000_000) as u64;
        fails_on(c.validate(&ctx()), "stamp_ns", |p| matches!(p, Problem::ClockSkew { .. }));
    }
    let mut c = command();
    c.stamp_ns = NOW_NS + 299_000_000_000;
    assert!(c.validate(&ctx()).is_ok(), "a skew within the limit is accepted");
}

#[test]
fn sequence_numbers_start_at_one_and_stay_below_2_63() {
    let mut c = command();
    c.seq = 0;
    fails_on(c.validate(&ctx()), "seq", |p| matches!(p, Problem::SequenceZero));
    let mut c = command();
    c.seq = u64::MAX;
    fails_on(c.validate(&ctx()), "seq", |p| matches!(p, Problem::SequenceTooLarge { .. }));
}

#[test]
fn commands_and_engage_requests_name_a_nonzero_leader_session() {
    let mut c = command();
    c.session = 0;
    fails_on(c.validate(&ctx()), "session", |p| matches!(p, Problem::SessionZero));
    let r = EngageRequest {
        robot_id: "ur5e-1".into(),
        request_id: 1,
        session: 0,
        stamp_ns: NOW_NS,
        action: EngageAction::Disengage,
    };
    fails_on(r.validate(&ctx()), "session", |p| matches!(p, Problem::SessionZero));
}

#[test]
fn gripper_and_rtt_must_be_in_range() {
    let mut c = command();
    c.gripper_rad = -0.1;
    fails_on(c.validate(&ctx()), "gripper_rad", |p| matches!(p, Problem::OutOfRange { .. }));
    let mut c = command();
    c.link_rtt_s = Some(11.0);
    fails_on(c.validate(&ctx()), "link_rtt_s", |p| matches!(p, Problem::OutOfRange { .. }));
}

#[test]
fn identifiers_must_be_safe_key_chunks() {
    for bad in ["", "a/b", "**", "robot*", ".x", &"r".repeat(65)] {
        let mut c = command();
        c.robot_id = bad.to_string();
        fails_on(c.validate(&ctx()), "robot_id", |p| matches!(p, Problem::BadIdentifier { .. }));
    }
}

#[test]
fn engage_requests_check_the_field_they_name() {
    let mut f = field();
    f.version = 0;
    let r = EngageRequest {
        robot_id: "ur5e-1".into(),
        request_id: 1,
        session: 0x5eed,
        stamp_ns: NOW_NS,
        action: EngageAction::Engage { field: f },
    };
    fails_on(r.validate(&ctx()), "action.engage.field.version", |p| matches!(p, Problem::SequenceZero));
    let mut f = field();
    f.patient_id = "p/1".into();
    let r = EngageRequest {
        robot_id: "ur5e-1".into(),
        request_id: 1,
        session: 0x5eed,
        stamp_ns: NOW_NS,
        action: EngageAction::Engage { field: f },
    };
    fails_on(r.validate(&ctx()), "action.engage.field.patient_id", |p| matches!(p, Problem::BadIdentifier { .. }));
}

#[test]
fn engage_replies_limit_their_detail() {
    let r = EngageReply {
        robot_id: "ur5e-1".into(),
        request_id: 1,
        stamp_ns: NOW_NS,
        outcome: EngageOutcome::Refused { reason: RefusalReason::FieldMismatch, detail: "x".repeat(600) },
    };
    fails_on(r.validate(&ctx()), "outcome.refused.detail", |p| matches!(p, Problem::TextTooLong { .. }));
}

#[test]
fn follower_state_checks_poses_and_timings() {
    let mut s = state();
    s.corrected = Some(Pose { position: Vector3::ZERO, orientation: Quaternion::new(0.0, 0.0, 0.0, 0.9) });
    fails_on(s.validate(&ctx()), "corrected.orientation", |p| matches!(p, Problem::QuaternionNorm { .. }));
    let mut s = state();
    s.timings.qp_s = -1e-6;
    fails_on(s.validate(&ctx()), "timings.qp_s", |p| matches!(p, Problem::OutOfRange { .. }));
    let mut s = state();
    s.min_clearance_m = Some(f64::NAN);
    fails_on(s.validate(&ctx()), "min_clearance_m", |p| matches!(p, Problem::NotFinite { .. }));
    let mut s = state();
    s.mode = Mode::Fault { reason: "y".repeat(513).into() };
    fails_on(s.validate(&ctx()), "mode.fault.reason", |p| matches!(p, Problem::TextTooLong { .. }));
    let mut s = state();
    s.field_waiting = Some(FieldRef { field_id: "air way".into(), ..field() });
    fails_on(s.validate(&ctx()), "field_waiting.field_id", |p| matches!(p, Problem::BadIdentifier { .. }));
    let mut s = state();
    s.field_waiting = Some(FieldRef { version: 4, ..field() });
    assert_eq!(s.clone().validate(&ctx()).unwrap(), s, "a waiting newer version is valid");
    let mut s = state();
    s.field_refused = Some(FieldRefusal { field: FieldRef { version: 5, ..field() }, reason: "z".repeat(513) });
    fails_on(s.validate(&ctx()), "field_refused.reason", |p| matches!(p, Problem::TextTooLong { .. }));
    let mut s = state();
    s.field_refused =
        Some(FieldRefusal { field: FieldRef { patient_id: "p 1".into(), ..field() }, reason: "x".into() });
    fails_on(s.validate(&ctx()), "field_refused.field.patient_id", |p| matches!(p, Problem::BadIdentifier { .. }));
    let mut s = state();
    s.field_refused = Some(FieldRefusal::new(FieldRef { version: 5, ..field() }, &"w".repeat(600)));
    assert_eq!(s.clone().validate(&ctx()).unwrap(), s, "a refusal cut to fit is valid");
}

#[test]
fn a_state_from_a_follower_before_the_waiting_field_existed_decodes_without_one() {
    // The same state on the wire without the `field_waiting` key, as older followers
    // send it: the format byte, then MessagePack with named fields.
    let mut value = serde_json::to_value(state()).unwrap();
    assert!(value.as_object_mut().unwrap().remove("field_waiting").is_some());
    assert!(value.as_object_mut().unwrap().remove("field_refused").is_some());
    let mut bytes = vec![FORMAT_VERSION];
    bytes.extend(rmp_serde::to_vec_named(&value).unwrap());
    assert_eq!(decode::<FollowerState>(&bytes).unwrap(), state());
}

#[test]
fn feedback_beyond_the_force_limit_is_refused() {
    let f = HapticFeedback {
        robot_id: "ur5e-1".into(),
        seq: 1,
        stamp_ns: NOW_NS,
        force_n: Vector3::new(60.0, 0.0, 0.0),
        torque_nm: Vector3::ZERO,
    };
    fails_on(f.validate(&ctx()), "force_n", |p| matches!(p, Problem::OutOfRange { .. }));
}

#[test]
fn manifests_check_schema_frame_hashes_bounds_and_payloads() {
    assert!(manifest().validate(&ctx()).is_ok());
    let mut m = manifest();
    m.schema_version = 2;
    fails_on(m.validate(&ctx()), "schema_version", |p| matches!(p, Problem::Unsupported { .. }));
    let mut m = manifest();
    m.frame = "base".into();
    fails_on(m.validate(&ctx()), "frame", |p| matches!(p, Problem::Unsupported { .. }));
    let mut m = manifest();
    m.source_scan_sha256 = "AB".repeat(32);
    fails_on(m.validate(&ctx()), "source_scan_sha256", |p| matches!(p, Problem::BadHex { .. }));
    let mut m = manifest();
    m.bounds.max.y = -0.2;
    fails_on(m.validate(&ctx()), "bounds", |p| matches!(p, Problem::EmptyBox));
    let mut m = manifest();
    m.scan_notes = vec!["gantry tilt of 7.59 degrees corrected".into(); proto::validate::MAX_SCAN_NOTES];
    assert!(m.clone().validate(&ctx()).is_ok());
    m.scan_notes.push("one too many".into());
    fails_on(m.validate(&ctx()), "scan_notes", |p| matches!(p, Problem::TooMany { .. }));
    let mut m = manifest();
    m.scan_notes = vec!["fine".into(), "x".repeat(proto::validate::MAX_TEXT_LEN + 1)];
    fails_on(m.validate(&ctx()), "scan_notes[1]", |p| matches!(p, Problem::TextTooLong { .. }));
    let mut m = manifest();
    m.scan_notes = vec!["\u{1b}[2Jcleared the screen".into()];
    fails_on(m.validate(&ctx()), "scan_notes[0]", |p| matches!(p, Problem::ControlCharacter));
    // What a scan's report says, fitted, always validates and keeps what it can.
    let many: Vec<String> = (0..40).map(|i| format!("note {i}\t{}", "é".repeat(300))).collect();
    let mut m = manifest();
    m.scan_notes = proto::validate::manifest_scan_notes(&many);
    assert_eq!(m.scan_notes.len(), proto::validate::MAX_SCAN_NOTES);
    assert!(m.scan_notes[0].starts_with("note 0 é") && m.scan_notes[0].len() <= proto::validate::MAX_TEXT_LEN);
    assert_eq!(m.scan_notes[31], "9 more notes about the scan; see its report");
    assert!(m.validate(&ctx()).is_ok());
    let mut m = manifest();
    m.payloads.push(m.payloads[0].clone());
    fails_on(m.validate(&ctx()), "payloads[1].name", |p| matches!(p, Problem::Duplicate { .. }));
    let mut m = manifest();
    m.payloads[0].name = "../etc/passwd".into();
    fails_on(m.validate(&ctx()), "payloads[0].name", |p| matches!(p, Problem::BadIdentifier { .. }));
    let mut m = manifest();
    m.signature = Some(ManifestSignature { key_id: "site-a".into(), ed25519_hex: "00".repeat(10) });
    fails_on(m.validate(&ctx()), "signature.ed25519_hex", |p| matches!(p, Problem::BadHex { .. }));
    let mut m = manifest();
    m.model.hyper_parameters.insert("lr".into(), f64::NAN);
    fails_on(m.validate(&ctx()), "model.hyper_parameters.lr", |p| matches!(p, Problem::NotFinite { .. }));
}

#[test]
fn a_manifest_s_certification_must_have_measured_something_and_angles_lie_in_0_to_180() {
    let accuracy = FieldAccuracy {
        band_m: 0.02,
        voxel_size_m: 0.001,
        distance_mean_m: 0.0001,
        distance_p99_m: 0.0003,
        distance_max_m: 0.0004,
        gradient_mean: 0.08,
        gradient_max: 1.2,
        points_evaluated: 1000,
        certified_error_m: Some(0.00043),
        certification: Some(Certification {
            band_voxels: 1000,
            off_grid_points: 200_000,
            seed: 7,
            method: CertificationMethod::SampledMaximum,
        }),
        gradient_angle_p99_deg: Some(12.5),
    };
    let with = |a: FieldAccuracy| FieldManifest { accuracy: Some(a), ..manifest() };
    assert!(with(accuracy).validate(&ctx()).is_ok());
    let nothing =
        Certification { band_voxels: 0, off_grid_points: 0, seed: 7, method: CertificationMethod::SampledMaximum };
    fails_on(
        with(FieldAccuracy { certification: Some(nothing), ..accuracy }).validate(&ctx()),
        "accuracy.certification",
        |p| matches!(p, Problem::NothingMeasured),
    );
    fails_on(
        with(FieldAccuracy { gradient_angle_p99_deg: Some(181.0), ..accuracy }).validate(&ctx()),
        "accuracy.gradient_angle_p99_deg",
        |p| matches!(p, Problem::OutOfRange { .. }),
    );
    // The method is named on the wire, so a reader knows what kind of bound it holds.
    let json = serde_json::to_string(&accuracy).unwrap();
    assert!(json.contains(r#""method":"sampled_maximum""#), "{json}");
}

#[test]
fn announcements_check_their_hash() {
    let a =
        FieldAnnouncement { field: field(), event: FieldEvent::Added, stamp_ns: NOW_NS, manifest_sha256: "zz".into() };
    fails_on(a.validate(&ctx()), "manifest_sha256", |p| matches!(p, Problem::BadHex { .. }));
}

#[test]
fn errors_read_as_message_field_and_problem() {
    let mut c = command();
    c.target.position.z = 1.5;
    let text = c.validate(&ctx()).unwrap_err().to_string();
    assert_eq!(text, "LeaderCommand.target.position.z: 1.5 m is outside the workspace [-0.3, 1.2] m");
}

#[test]
fn decode_refuses_empty_oversized_and_foreign_versions() {
    assert!(matches!(decode::<LeaderCommand>(&[]), Err(DecodeError::Empty { .. })));
    let big = vec![FORMAT_VERSION; 2000];
    assert!(matches!(decode::<LeaderCommand>(&big), Err(DecodeError::TooLarge { len: 2000, max: 1024, .. })));
    let mut bytes = encode(&command()).unwrap();
    bytes[0] = FORMAT_VERSION + 1;
    assert!(matches!(decode::<LeaderCommand>(&bytes), Err(DecodeError::UnsupportedVersion { .. })));
}

#[test]
fn decode_refuses_trailing_bytes() {
    let mut bytes = encode(&command()).unwrap();
    bytes.extend_from_slice(&[0xc0, 0xc0]);
    assert!(matches!(decode::<LeaderCommand>(&bytes), Err(DecodeError::TrailingBytes { count: 2, .. })));
}

#[test]
fn decode_names_the_field_that_failed() {
    // A command whose `seq` is a string: built as a generic map so the codec's own types
    // cannot prevent it.
    let mut json: serde_json::Value = serde_json::from_str(&to_json(&command())).unwrap();
    json["seq"] = serde_json::Value::from("forty-two");
    let mut bytes = vec![FORMAT_VERSION];
    bytes.extend(rmp_serde::to_vec_named(&json).unwrap());
    match decode::<LeaderCommand>(&bytes) {
        Err(DecodeError::Malformed { field, .. }) => assert_eq!(field, "seq"),
        other => panic!("expected a malformed-field error, got {other:?}"),
    }
    let mut json: serde_json::Value = serde_json::from_str(&to_json(&command())).unwrap();
    json["target"]["orientation"]["w"] = serde_json::Value::Null;
    let mut bytes = vec![FORMAT_VERSION];
    bytes.extend(rmp_serde::to_vec_named(&json).unwrap());
    match decode::<LeaderCommand>(&bytes) {
        Err(DecodeError::Malformed { field, .. }) => assert_eq!(field, "target.orientation.w"),
        other => panic!("expected a malformed-field error, got {other:?}"),
    }
}

#[test]
fn a_forged_length_does_not_allocate_it() {
    // A map whose only key claims to be a 4 GiB string: the decoder must fail on the
    // short input, not reserve the claimed size.
    let bytes = [FORMAT_VERSION, 0x81, 0xdb, 0xff, 0xff, 0xff, 0xff, b'x'];
    assert!(decode::<LeaderCommand>(&bytes).is_err());
}

#[test]
fn encoding_an_oversized_message_is_an_error() {
    let mut s = state();
    s.mode = Mode::Fault { reason: "z".repeat(5000).into() };
    assert!(matches!(encode(&s), Err(EncodeError::TooLarge { .. })));
}

#[test]
fn a_command_stays_small_on_the_wire() {
    let bytes = encode(&command()).unwrap();
    assert!(bytes.len() < 400, "{} bytes", bytes.len());
}

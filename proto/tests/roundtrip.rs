//! Property tests of the codec: every message survives binary and JSON round trips, and
//! arbitrary bytes never make the decoder panic.

use std::collections::BTreeMap;

use proptest::prelude::*;
use proto::codec::FORMAT_VERSION;
use proto::*;

fn id() -> impl Strategy<Value = String> {
    "[A-Za-z0-9_-][A-Za-z0-9_.-]{0,30}"
}

fn hex(bytes: usize) -> impl Strategy<Value = String> {
    proptest::collection::vec(any::<u8>(), bytes).prop_map(|b| b.iter().map(|x| format!("{x:02x}")).collect())
}

fn real() -> impl Strategy<Value = f64> {
    -1e3..1e3f64
}

fn vector() -> impl Strategy<Value = Vector3> {
    (real(), real(), real()).prop_map(|(x, y, z)| Vector3 { x, y, z })
}

fn quaternion() -> impl Strategy<Value = Quaternion> {
    (-1.0..1.0f64, -1.0..1.0f64, -1.0..1.0f64, -1.0..1.0f64).prop_map(|(x, y, z, w)| Quaternion { x, y, z, w })
}

fn pose() -> impl Strategy<Value = Pose> {
    (vector(), quaternion()).prop_map(|(position, orientation)| Pose { position, orientation })
}

fn field_ref() -> impl Strategy<Value = FieldRef> {
    (id(), id(), 1..u64::MAX).prop_map(|(patient_id, field_id, version)| FieldRef { patient_id, field_id, version })
}

fn buttons() -> impl Strategy<Value = Buttons> {
    (any::<bool>(), any::<bool>(), any::<bool>()).prop_map(|(engage, clutch, dead_man)| Buttons {
        engage,
        clutch,
        dead_man,
    })
}

fn leader_command() -> impl Strategy<Value = LeaderCommand> {
    (id(), any::<(u64, u64)>(), any::<u64>(), pose(), real(), buttons(), proptest::option::of(real())).prop_map(
        |(robot_id, (session, seq), stamp_ns, target, gripper_rad, buttons, link_rtt_s)| LeaderCommand {
            robot_id,
            session,
            seq,
            stamp_ns,
            target,
            gripper_rad,
            buttons,
            link_rtt_s,
        },
    )
}

fn engage_request() -> impl Strategy<Value = EngageRequest> {
    let action =
        prop_oneof![field_ref().prop_map(|field| EngageAction::Engage { field }), Just(EngageAction::Disengage)];
    (id(), any::<(u64, u64)>(), any::<u64>(), action).prop_map(|(robot_id, (request_id, session), stamp_ns, action)| {
        EngageRequest { robot_id, request_id, session, stamp_ns, action }
    })
}

fn refusal() -> impl Strategy<Value = RefusalReason> {
    prop_oneof![
        Just(RefusalReason::FieldNotVerified),
        Just(RefusalReason::OtherSession),
        Just(RefusalReason::FieldMismatch),
        Just(RefusalReason::DeadManReleased),
        Just(RefusalReason::NoFreshCommand),
        Just(RefusalReason::Faulted),
        Just(RefusalReason::InvalidRequest),
    ]
}

fn engage_reply() -> impl Strategy<Value = EngageReply> {
    let outcome = prop_oneof![
        Just(EngageOutcome::Engaged),
        Just(EngageOutcome::Disengaged),
        (refusal(), ".{0,40}").prop_map(|(reason, detail)| EngageOutcome::Refused { reason, detail }),
    ];
    (id(), any::<u64>(), any::<u64>(), outcome).prop_map(|(robot_id, request_id, stamp_ns, outcome)| EngageReply {
        robot_id,
        request_id,
        stamp_ns,
        outcome,
    })
}

fn mode() -> impl Strategy<Value = Mode> {
    let reason = prop_oneof![
        Just(HoldReason::Startup),
        Just(HoldReason::OperatorRequest),
        Just(HoldReason::StaleCommands),
        Just(HoldReason::DeadManReleased),
        Just(HoldReason::SolverFailure),
        Just(HoldReason::FieldSwitch),
        Just(HoldReason::JointLimit),
        Just(HoldReason::TimeLimit),
        Just(HoldReason::FieldError),
        Just(HoldReason::NonFinite),
    ];
    prop_oneof![
        reason.prop_map(|reason| Mode::Hold { reason }),
        Just(Mode::Engaged),
        any::<u32>().prop_map(|active_constraints| Mode::Guided { active_constraints }),
        any::<u32>().prop_map(|inside_margin| Mode::Recovering { inside_margin }),
        ".{0,40}".prop_map(|reason: String| Mode::Fault { reason: reason.into() }),
    ]
}

fn follower_state() -> impl Strategy<Value = FollowerState> {
    let timings = (real(), real(), real(), real()).prop_map(|(field_query_s, qp_s, ik_s, total_s)| CycleTimings {
        field_query_s,
        qp_s,
        ik_s,
        total_s,
    });
    let counters = any::<[u64; 6]>().prop_map(|c| FollowerCounters {
        commands_accepted: c[0],
        commands_out_of_order: c[1],
        commands_other_session: c[5],
        commands_invalid: c[2],
        stale_events: c[3],
        cycle_overruns: c[4],
    });
    (
        (id(), any::<u64>(), any::<u64>(), mode(), proptest::option::of(any::<(u64, u64)>())),
        (proptest::option::of(pose()), proptest::option::of(pose()), pose(), proptest::option::of(real())),
        (
            proptest::option::of(field_ref()),
            proptest::option::of(field_ref()),
            proptest::option::of((field_ref(), "[ -~]{0,80}")),
            timings,
            counters,
        ),
    )
        .prop_map(
            |(
                (robot_id, seq, stamp_ns, mode, last_applied),
                (commanded, corrected, actual, min_clearance_m),
                (field, field_waiting, field_refused, timings, counters),
            )| FollowerState {
                robot_id,
                seq,
                stamp_ns,
                mode,
                last_applied_seq: last_applied.map(|(_, seq)| seq),
                last_applied_session: last_applied.map(|(session, _)| session),
                commanded,
                corrected,
                actual,
                min_clearance_m,
                field,
                field_waiting,
                field_refused: field_refused.map(|(field, reason)| FieldRefusal { field, reason }),
                timings,
                counters,
            },
        )
}

fn feedback() -> impl Strategy<Value = HapticFeedback> {
    (id(), any::<u64>(), any::<u64>(), vector(), vector()).prop_map(|(robot_id, seq, stamp_ns, force_n, torque_nm)| {
        HapticFeedback { robot_id, seq, stamp_ns, force_n, torque_nm }
    })
}

fn manifest() -> impl Strategy<Value = FieldManifest> {
    let kind = prop_oneof![Just(ModelKind::Fast), Just(ModelKind::Mlp), Just(ModelKind::Grid)];
    let params = proptest::collection::btree_map(id(), real(), 0..6);
    let method = prop_oneof![
        Just(CertificationMethod::SampledMaximum),
        Just(CertificationMethod::SampledMaximumAgainstIsosurface)
    ];
    let certification =
        (any::<u64>(), any::<u64>(), any::<u64>(), method).prop_map(|(band_voxels, off_grid_points, seed, method)| {
            Certification { band_voxels, off_grid_points, seed, method }
        });
    let measured = (proptest::option::of(certification), proptest::option::of(real()));
    let accuracy = (
        (real(), real(), real(), real(), real(), real(), real(), any::<u64>(), proptest::option::of(real())),
        measured,
    )
        .prop_map(|(a, (certification, gradient_angle_p99_deg))| FieldAccuracy {
            band_m: a.0,
            voxel_size_m: a.1,
            distance_mean_m: a.2,
            distance_p99_m: a.3,
            distance_max_m: a.4,
            gradient_mean: a.5,
            gradient_max: a.6,
            points_evaluated: a.7,
            certified_error_m: a.8,
            certification,
            gradient_angle_p99_deg,
        });
    let payload =
        (id(), hex(32), any::<u64>()).prop_map(|(name, sha256, size_bytes)| PayloadDigest { name, sha256, size_bytes });
    let signature = (id(), hex(64)).prop_map(|(key_id, ed25519_hex)| ManifestSignature { key_id, ed25519_hex });
    (
        (any::<u32>(), field_ref(), hex(32), vector(), vector()),
        (kind, params, proptest::option::of(accuracy)),
        (
            proptest::collection::vec(payload, 0..4),
            any::<u64>(),
            proptest::option::of(signature),
            proptest::collection::vec("[ -~]{0,40}", 0..3),
        ),
    )
        .prop_map(
            |(
                (schema_version, field, source_scan_sha256, min, max),
                (kind, hyper_parameters, accuracy),
                (payloads, created_ns, signature, scan_notes),
            )| {
                FieldManifest {
                    schema_version,
                    field,
                    source_scan_sha256,
                    scan_notes,
                    frame: "patient".into(),
                    bounds: Aabb { min, max },
                    model: ModelSpec { kind, hyper_parameters: BTreeMap::from_iter(hyper_parameters) },
                    accuracy,
                    payloads,
                    created_ns,
                    signature,
                }
            },
        )
}

fn announcement() -> impl Strategy<Value = FieldAnnouncement> {
    let event = prop_oneof![Just(FieldEvent::Added), Just(FieldEvent::Activated)];
    (field_ref(), event, any::<u64>(), hex(32)).prop_map(|(field, event, stamp_ns, manifest_sha256)| {
        FieldAnnouncement { field, event, stamp_ns, manifest_sha256 }
    })
}

fn round_trips<M: WireMessage + PartialEq + std::fmt::Debug>(message: M) -> Result<(), TestCaseError> {
    let bytes = encode(&message).map_err(|e| TestCaseError::fail(e.to_string()))?;
    prop_assert_eq!(bytes[0], FORMAT_VERSION);
    prop_assert!(bytes.len() <= M::MAX_ENCODED_BYTES);
    prop_assert_eq!(&decode::<M>(&bytes).map_err(|e| TestCaseError::fail(e.to_string()))?, &message);
    let json = to_json(&message);
    prop_assert_eq!(&from_json::<M>(&json).map_err(|e| TestCaseError::fail(e.to_string()))?, &message);
    // Any strict prefix is refused with an error, never a panic or a wrong message.
    for cut in [1, bytes.len() / 2, bytes.len() - 1] {
        prop_assert!(decode::<M>(&bytes[..cut]).is_err());
    }
    Ok(())
}

proptest! {
    #[test]
    fn leader_command_round_trips(m in leader_command()) { round_trips(m)?; }
    #[test]
    fn engage_request_round_trips(m in engage_request()) { round_trips(m)?; }
    #[test]
    fn engage_reply_round_trips(m in engage_reply()) { round_trips(m)?; }
    #[test]
    fn follower_state_round_trips(m in follower_state()) { round_trips(m)?; }
    #[test]
    fn haptic_feedback_round_trips(m in feedback()) { round_trips(m)?; }
    #[test]
    fn field_ref_round_trips(m in field_ref()) { round_trips(m)?; }
    #[test]
    fn field_manifest_round_trips(m in manifest()) { round_trips(m)?; }
    #[test]
    fn field_announcement_round_trips(m in announcement()) { round_trips(m)?; }

    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
        let _ = decode::<LeaderCommand>(&bytes);
        let _ = decode::<FollowerState>(&bytes);
        let _ = decode::<FieldManifest>(&bytes);
        let _ = decode::<EngageRequest>(&bytes);
    }

    #[test]
    fn corrupted_messages_never_panic(m in leader_command(), index in any::<prop::sample::Index>(), byte in any::<u8>()) {
        let mut bytes = encode(&m).unwrap();
        let i = index.index(bytes.len());
        bytes[i] = byte;
        let _ = decode::<LeaderCommand>(&bytes);
    }
}

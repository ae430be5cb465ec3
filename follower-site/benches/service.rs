//! The follower service under load, as it runs: `follower-site run` as its own process
//! with a fast field learned from the phantom (trained and signed here), commanded over
//! Zenoh at 1 kHz by this process acting as the leader, for `SERVICE_BENCH_S` seconds
//! (default 60) at 500 Hz and then at 1 kHz. Prints the service's own summary: control
//! cycle compute time (field query + QP + IK + driver) median / p99 / max over all
//! cycles and over the guided ones, and overruns. A third run at 1 kHz serves the live
//! view with Foxglove's reference client attached the whole time
//! (`deploy/foxglove/check-live-view.mjs --watch`, where Node and its packages are
//! installed): what the view adds to the control thread shows as overruns beside the
//! plain 1 kHz row.
//!
//! `cargo bench --workspace --bench service`

use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use ct_volume::mask::MaskSettings;
use ct_volume::phantom::{head_phantom, PhantomSettings};
use field_training::train::{train, ModelChoice, TrainSettings};
use follower_core::cycle::Registration;
use follower_core::follower::wire_pose;
use follower_core::kinematics::{solve_pose, Joints, Pose};
use follower_site::config::{DriverSection, FollowerConfig, RegistrationSection, ToolSection};
use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use neural_field::artifact::ModelInfo;
use neural_field::fast::FastConfig;
use neural_field::SdfVolume;
use proto::messages::{Buttons, EngageAction, EngageRequest, FieldRef, LeaderCommand};
use proto::net::ZenohSection;
use proto::validate::wall_clock_ns;
use zenoh::Wait;

/// The leader session of the bench's commands and engage.
const BENCH_LEADER_SESSION: u64 = 0xbe7c;

fn main() -> anyhow::Result<()> {
    let seconds: f64 = std::env::var("SERVICE_BENCH_S").ok().and_then(|s| s.parse().ok()).unwrap_or(60.0);
    let dir = tempfile::tempdir()?;
    let scan = follower_analysis::study::pad_anterior(head_phantom(&PhantomSettings::small()), 0.06)?;
    let volume = SdfVolume::from_scan(&scan, &MaskSettings::default())?;
    let settings = TrainSettings { budget: Duration::from_secs(20), target: None, ..Default::default() };
    let config = FastConfig::for_voxel_size(volume.voxel_size());
    let (learned, summary) = train(&volume, &ModelChoice::Fast(config), &settings, |_| {})?;
    eprintln!("trained the phantom's fast field: {} steps", summary.steps);
    let field_ref = FieldRef { patient_id: "phantom".into(), field_id: "airway".into(), version: 1 };
    // S4: the follower engages only a field with a certified error.
    let accuracy = field_training::eval::evaluate(&learned, &volume, &Default::default()).accuracy();
    let info = ModelInfo {
        field: field_ref.clone(),
        source_scan_sha256: "00".repeat(32),
        scan_notes: Vec::new(),
        accuracy: Some(accuracy),
    };
    neural_field::save_model(&dir.path().join("field"), &learned, &info)?;
    let key = proto::signing::generate_key();
    std::fs::create_dir_all(dir.path().join("keys"))?;
    std::fs::write(dir.path().join("keys/bench.pub"), proto::signing::public_key_hex(&key))?;
    let mut manifest = neural_field::artifact::read_manifest(&dir.path().join("field"))?;
    proto::signing::sign_manifest(&mut manifest, "bench", &key);
    neural_field::artifact::write_manifest(&dir.path().join("field"), &manifest)?;

    // The flange outside the face, the tool pointing posteriorly (patient -y).
    let registration = Registration { rotation: Matrix3::identity(), translation: Vector3::new(0.3, -0.45, 0.35) };
    let down_y = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_2);
    let start = registration.to_base(&Pose {
        rotation: down_y.to_rotation_matrix().into_inner(),
        translation: Vector3::new(0.0, 0.16, -0.04),
    });
    let q0 = solve_pose(&[0.0, -1.3, 1.6, -1.9, -1.57, 0.0], &start, 500).ok_or_else(|| anyhow::anyhow!("no IK"))?;

    println!("| rate | cycles | overruns | compute median / p99 / max (us) | guided cycles | guided median / p99 / max (us) |");
    println!("|---|---|---|---|---|---|");
    for (rate, live) in [(500.0, false), (1000.0, false), (1000.0, true)] {
        let client = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/foxglove/node_modules");
        if live && !client.exists() {
            eprintln!("no live-view row: npm ci in deploy/foxglove first");
            continue;
        }
        // This process is the leader's side: a peer on a port the system gives it, which
        // the follower connects to.
        let session = proto::net::open_session(&proto::net::ZenohArgs {
            listen: vec!["tcp/127.0.0.1:0".into()],
            mode: Some(proto::net::ZenohMode::Peer),
            ..Default::default()
        })?;
        let endpoint = session
            .info()
            .locators()
            .wait()
            .first()
            .map(|locator| locator.to_string())
            .ok_or_else(|| anyhow::anyhow!("the bench's session listens nowhere"))?;
        let config = write_config(dir.path(), &endpoint, rate, q0, &registration, live)?;
        let summary = run_once(&config, &session, seconds, start, live)?;
        let us = |key: &str| summary[key].as_f64().unwrap_or(0.0) * 1e6;
        println!(
            "| {rate} Hz{} | {} | {} | {:.1} / {:.1} / {:.1} | {} | {:.1} / {:.1} / {:.1} |",
            if live { ", live view + client" } else { "" },
            summary["cycles"],
            summary["cycle_overruns"],
            us("compute_median_s"),
            us("compute_p99_s"),
            us("compute_max_s"),
            summary["guided_cycles"],
            us("guided_median_s"),
            us("guided_p99_s"),
            us("guided_max_s"),
        );
    }
    Ok(())
}

/// The shipped `deploy/follower.toml` as data, as the bench runs it: a peer of the
/// bench's session at `endpoint`, at `rate`, with a 4 cm tool of 32 samples, 5 mm of
/// clearance, the bench's field and key, and the simulated UR5e at `q0`.
fn write_config(
    dir: &Path,
    endpoint: &str,
    rate: f64,
    q0: Joints,
    r: &Registration,
    live: bool,
) -> anyhow::Result<std::path::PathBuf> {
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/follower.toml");
    let mut config: FollowerConfig = site_common::config::read_toml(&shipped)?;
    config.robot_id = "ur5e-bench".into();
    config.zenoh = ZenohSection { mode: Some("peer".into()), connect: vec![endpoint.into()], ..Default::default() };
    config.control.rate_hz = rate;
    config.tool = ToolSection { length_m: 0.04, radius_m: 0.003, samples: 32 };
    config.guidance.d_safe_m = 0.005;
    let t = r.translation;
    config.registration = RegistrationSection { translation_m: [t.x, t.y, t.z], rotation_xyzw: [0.0, 0.0, 0.0, 1.0] };
    config.field.dir = "field".into();
    config.field.trusted_keys = vec!["keys/bench.pub".into()];
    config.driver = DriverSection::Simulated { initial_joints_rad: q0 };
    config.recording.dir = None;
    config.view.live = live.then(|| "127.0.0.1:0".parse().expect("an address"));
    let path = dir.join(format!("follower-{rate}-{live}.toml"));
    site_common::config::write_toml(&path, &config)?;
    Ok(path)
}

/// Runs the service for `seconds` while commanding it; returns its JSON summary.
fn run_once(
    config: &Path,
    session: &zenoh::Session,
    seconds: f64,
    start: Pose,
    live: bool,
) -> anyhow::Result<serde_json::Value> {
    let mut child = Command::new(env!("CARGO_BIN_EXE_follower-site"))
        .args(["run", "--config", config.to_str().unwrap_or_default(), "--duration-s", &seconds.to_string()])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .spawn()?;
    let mut stdout = std::io::BufReader::new(child.stdout.take().expect("piped"));
    // With the live view, its address first, and the reference client on it for the run.
    let viewer = match live {
        true => {
            let mut line = String::new();
            std::io::BufRead::read_line(&mut stdout, &mut line)?;
            let url: serde_json::Value = serde_json::from_str(&line)?;
            let url = url["live_view"].as_str().ok_or_else(|| anyhow::anyhow!("no live view address: {line}"))?;
            let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/foxglove/check-live-view.mjs");
            Some(
                Command::new("node")
                    .arg(script)
                    .args([url, "--watch", "--seconds", &seconds.to_string()])
                    .stdout(Stdio::piped())
                    .spawn()?,
            )
        }
        false => None,
    };
    let stop = Arc::new(AtomicBool::new(false));
    let leader = {
        let (session, stop) = (session.clone(), stop.clone());
        std::thread::spawn(move || {
            let publisher = session
                .declare_publisher(proto::keys::command("ur5e-bench").expect("valid id"))
                .express(true)
                .wait()
                .expect("publisher");
            let began = Instant::now();
            let mut seq = 0;
            while !stop.load(Ordering::Relaxed) && began.elapsed().as_secs_f64() < seconds + 30.0 {
                seq += 1;
                // In and out of the mouth, 3 cm deep, and 1 cm sideways, every 4 s.
                let t = began.elapsed().as_secs_f64();
                let depth = 0.015 * (1.0 - (t * std::f64::consts::PI / 2.0).cos());
                let side = 0.01 * (t * std::f64::consts::PI / 2.0).sin();
                let target = Pose { translation: start.translation + Vector3::new(side, -depth, 0.0), ..start };
                let command = LeaderCommand {
                    robot_id: "ur5e-bench".into(),
                    session: BENCH_LEADER_SESSION,
                    seq,
                    stamp_ns: wall_clock_ns(),
                    target: wire_pose(&target),
                    gripper_rad: 0.0,
                    buttons: Buttons { engage: true, clutch: false, dead_man: true },
                    link_rtt_s: None,
                };
                let _ = publisher.put(proto::encode(&command).expect("encodes")).wait();
                std::thread::sleep(Duration::from_millis(1));
            }
        })
    };
    // Engage once commands flow (retrying while the service starts up).
    let field = FieldRef { patient_id: "phantom".into(), field_id: "airway".into(), version: 1 };
    let deadline = Instant::now() + Duration::from_secs(10);
    let mut engaged = false;
    while !engaged && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(200));
        let request = EngageRequest {
            robot_id: "ur5e-bench".into(),
            request_id: 1,
            session: BENCH_LEADER_SESSION,
            stamp_ns: wall_clock_ns(),
            action: EngageAction::Engage { field: field.clone() },
        };
        let Ok(replies) = session
            .get(proto::keys::engage("ur5e-bench")?)
            .payload(proto::encode(&request)?)
            .timeout(Duration::from_secs(1))
            .wait()
        else {
            continue;
        };
        if let Ok(Some(reply)) = replies.recv_timeout(Duration::from_secs(2)) {
            if let Ok(sample) = reply.into_result() {
                let reply: proto::messages::EngageReply = proto::decode(&sample.payload().to_bytes())?;
                engaged = reply.outcome == proto::messages::EngageOutcome::Engaged;
            }
        }
    }
    anyhow::ensure!(engaged, "the service did not engage");
    let mut rest = Vec::new();
    std::io::Read::read_to_end(&mut stdout, &mut rest)?;
    let status = child.wait()?;
    stop.store(true, Ordering::Relaxed);
    let _ = leader.join();
    anyhow::ensure!(status.success(), "the service failed: {status}");
    if let Some(viewer) = viewer {
        let seen: serde_json::Value = serde_json::from_slice(&viewer.wait_with_output()?.stdout)?;
        let messages: u64 =
            seen["topics"].as_object().map_or(0, |t| t.values().filter_map(|v| v["messages"].as_u64()).sum());
        eprintln!(
            "the live client decoded {messages} messages on {} topics",
            seen["topics"].as_object().map_or(0, |t| t.len())
        );
    }
    Ok(serde_json::from_slice(&rest)?)
}

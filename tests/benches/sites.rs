//! The three sites together for a minute, as deployed on one machine: an in-process
//! Zenoh router, `field-store serve` with the phantom's fast field (trained and signed
//! here), `follower-site run` (500 Hz, then 1 kHz) that fetches and verifies that field from the
//! store at start, and `leader-site run --device scripted` at 1 kHz playing a 60 s
//! script (down into the mouth, free motion, pushes toward tissue, back up). All three
//! are clients of the router. Prints the follower's cycle timing and the leader's
//! publish jitter, round trip and engaged time.
//!
//! `cargo bench --workspace --bench sites`

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use ct_volume::mask::MaskSettings;
use ct_volume::phantom::{head_phantom, PhantomSettings};
use field_training::train::{train, ModelChoice, TrainSettings};
use leader_site::config::{LeaderConfig, ScriptedSection};
use neural_field::artifact::ModelInfo;
use neural_field::fast::FastConfig;
use neural_field::SdfVolume;
use proto::net::ZenohSection;
use tests::follower_fixture::{fetched_from_store, field_ref, follower_config, write_follower_config};
use tests::leader_fixture::{shipped_leader_config, write_leader_config};
use tests::{binary, Router};

fn main() -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    let scan = follower_analysis::study::pad_anterior(head_phantom(&PhantomSettings::small()), 0.06)?;
    let volume = SdfVolume::from_scan(&scan, &MaskSettings::default())?;
    let settings = TrainSettings { budget: Duration::from_secs(20), target: None, ..Default::default() };
    let config = FastConfig::for_voxel_size(volume.voxel_size());
    let (learned, summary) = train(&volume, &ModelChoice::Fast(config), &settings, |_| {})?;
    eprintln!("trained the phantom's fast field: {} steps", summary.steps);
    let model = dir.path().join("store/phantom/airway-v1");
    // S4: the follower engages only a field with a certified error.
    let accuracy = field_training::eval::evaluate(&learned, &volume, &Default::default()).accuracy();
    let info = ModelInfo {
        field: field_ref(),
        source_scan_sha256: "00".repeat(32),
        scan_notes: Vec::new(),
        accuracy: Some(accuracy),
    };
    neural_field::save_model(&model, &learned, &info)?;
    let (secret, _) = field_store::keys::generate(&dir.path().join("keys"), "store-a")?;
    field_store::keys::sign_model(&model, &secret, "store-a")?;

    for rate in [500.0, 1000.0] {
        session(dir.path(), rate)?;
    }
    Ok(())
}

/// One 60 s session with the follower at `rate`, the field fetched from the store.
fn session(dir: &Path, rate: f64) -> anyhow::Result<()> {
    let router = Router::start()?;
    let endpoint = router.endpoint.clone();
    let client = ["--mode", "client", "--connect", &endpoint];
    let store_dir = dir.join("store");
    let mut store = Command::new(binary("field-store")?)
        .args(["serve", "--models", store_dir.to_str().unwrap_or_default()])
        .args(client)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .spawn()?;

    // The fixture's tool and stale timeout, with 32 samples, at `rate`.
    let mut follower = fetched_from_store(follower_config(&endpoint), "cache/airway-v1", 20.0);
    follower.tool.samples = 32;
    follower.control.rate_hz = rate;
    let follower_toml = write_follower_config(dir, &follower);
    std::thread::sleep(Duration::from_millis(500));
    anyhow::ensure!(store.try_wait()?.is_none(), "the field store exited at start");
    let began = Instant::now();
    let follower = Command::new(binary("follower-site")?)
        .args(["run", "--config", follower_toml.to_str().unwrap_or_default(), "--duration-s", "90"])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .spawn()?;

    let leader_toml = write_leader_config(dir, &leader_config(&endpoint));
    let leader = Command::new(binary("leader-site")?)
        // Bounded: the script lasts 60 s once engaged.
        .args([
            "run",
            "--config",
            leader_toml.to_str().unwrap_or_default(),
            "--device",
            "scripted",
            "--duration-s",
            "120",
        ])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()?;
    let leader_out = leader.wait_with_output()?;
    anyhow::ensure!(leader_out.status.success(), "the leader failed: {}", leader_out.status);
    let leader_summary: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&leader_out.stdout).lines().last().unwrap_or("{}"))?;
    let session_s = began.elapsed().as_secs_f64();
    // The follower runs to its --duration-s; stop it now the session is over.
    let pid = follower.id().to_string();
    let _ = Command::new("kill").args(["-TERM", &pid]).status();
    let follower_out = follower.wait_with_output()?;
    let _ = store.kill();
    let _ = std::fs::remove_dir_all(dir.join("cache"));
    let _ = store.wait();
    let f: serde_json::Value = serde_json::from_slice(&follower_out.stdout)?;

    let us = |v: &serde_json::Value, key: &str| v[key].as_f64().unwrap_or(f64::NAN) * 1e6;
    println!("three sites on one machine, follower at {rate} Hz, {session_s:.1} s (router in-process, all clients)");
    println!(
        "follower {rate} Hz: {} cycles, {} overruns, compute median / p99 / max {:.1} / {:.1} / {:.1} us; guided {} cycles, {:.1} / {:.1} / {:.1} us",
        f["cycles"],
        f["cycle_overruns"],
        us(&f, "compute_median_s"),
        us(&f, "compute_p99_s"),
        us(&f, "compute_max_s"),
        f["guided_cycles"],
        us(&f, "guided_median_s"),
        us(&f, "guided_p99_s"),
        us(&f, "guided_max_s"),
    );
    let l = &leader_summary;
    let i = &l["publish_intervals"];
    println!(
        "leader 1 kHz: {} commands, intervals median / p99 / max {:.1} / {:.1} / {:.1} us, rtt {:.2} ms, engaged {:.1} s, link lost {} times",
        l["commands_published"],
        i["median_us"].as_f64().unwrap_or(f64::NAN),
        i["p99_us"].as_f64().unwrap_or(f64::NAN),
        i["max_us"].as_f64().unwrap_or(f64::NAN),
        l["rtt_ms"].as_f64().unwrap_or(f64::NAN),
        l["engaged_s"].as_f64().unwrap_or(0.0),
        l["link_lost_events"],
    );
    println!("follower summary: {f}");
    Ok(())
}

/// The shipped leader (1 kHz) as a client of `endpoint`, one to one, unrecorded, playing
/// a 60 s script.
fn leader_config(endpoint: &str) -> LeaderConfig {
    let mut config = shipped_leader_config();
    config.zenoh = ZenohSection::client_of(endpoint);
    config.device.scripted = ScriptedSection {
        seed: 3,
        start: [0.0, 0.0, 0.0],
        mouth: [0.0, -0.015, 0.0],
        pharynx: [0.0, -0.03, 0.0],
        push_targets: vec![[0.006, -0.03, 0.0], [-0.006, -0.035, 0.0]],
        insert_s: 4.0,
        explore_s: 48.0,
        push_s: 2.0,
        retract_s: 4.0,
        ..ScriptedSection::default()
    };
    config.teleop.scaling = 1.0;
    config.recording.dir = None;
    config
}

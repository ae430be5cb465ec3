//! The leader side of the cross-process tests: a `leader.toml` for the scripted
//! operator driving robot `ur5e-1` on the phantom's field, a client of `router`, made
//! from the shipped `deploy/leader.toml` as data.

use std::path::{Path, PathBuf};

use leader_site::config::{LeaderConfig, ScriptedSection};
use proto::net::ZenohSection;

use crate::follower_fixture::deploy_file;

/// `deploy/leader.toml` as shipped, as data (not validated).
pub fn shipped_leader_config() -> LeaderConfig {
    site_common::config::read_toml(&deploy_file("leader.toml")).expect("deploy/leader.toml")
}

/// The tests' leader: the shipped config as a client of `router`, its device at
/// 500 Hz running `scripted` (the route and timing), one to one (scaling 1), the
/// automatic operator asking to engage again every `retry_s`, the link shown lost after
/// 400 ms of silence, recordings in `leader-recordings/`.
pub fn leader_config(router: &str, scripted: ScriptedSection, retry_s: f64) -> LeaderConfig {
    let mut config = shipped_leader_config();
    config.zenoh = ZenohSection::client_of(router);
    config.device.rate_hz = 500.0;
    config.device.scripted = scripted;
    config.device.automatic.lead_in_s = 0.2;
    config.device.automatic.retry_s = retry_s;
    config.teleop.scaling = 1.0;
    config.link.lost_after_ms = 400.0;
    config.recording.dir = Some("leader-recordings".into());
    config
}

/// In through the lips of the phantom's padded face: from the flange's start outside it
/// (patient y = 0.16) to the oral cavity, then `push_targets` (device frame, metres);
/// 3 s in, 1.5 s exploring, 1 s a push, 2 s back out, with a slight tremor and drift.
pub fn through_the_lips(seed: u64, push_targets: Vec<[f64; 3]>) -> ScriptedSection {
    ScriptedSection {
        seed,
        start: [0.0, 0.0, 0.0],
        mouth: [0.0, -0.035, -0.005],
        pharynx: [0.0, -0.095, -0.005],
        push_targets,
        insert_s: 3.0,
        explore_s: 1.5,
        push_s: 1.0,
        retract_s: 2.0,
        tremor_m: 0.0002,
        drift_m: 0.0005,
    }
}

/// 3 cm down along patient -y (the tool's axis) and back, with one 4 mm push: `insert_s`
/// down, `explore_s` exploring, 0.6 s the push, `retract_s` back up.
pub fn down_the_tool_axis(seed: u64, insert_s: f64, explore_s: f64, retract_s: f64) -> ScriptedSection {
    ScriptedSection {
        seed,
        start: [0.0, 0.0, 0.0],
        mouth: [0.0, -0.015, 0.0],
        pharynx: [0.0, -0.03, 0.0],
        push_targets: vec![[0.004, -0.03, 0.0]],
        insert_s,
        explore_s,
        push_s: 0.6,
        retract_s,
        tremor_m: 0.0001,
        drift_m: 0.0002,
    }
}

/// `config` written as `dir/leader.toml`.
pub fn write_leader_config(dir: &Path, config: &LeaderConfig) -> PathBuf {
    let path = dir.join("leader.toml");
    site_common::config::write_toml(&path, config).expect("the leader config is written");
    path
}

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
    config.zenoh = ZenohSection { mode: Some("client".into()), connect: vec![router.into()], ..Default::default() };
    config.device.rate_hz = 500.0;
    config.device.scripted = scripted;
    config.device.automatic.lead_in_s = 0.2;
    config.device.automatic.retry_s = retry_s;
    config.teleop.scaling = 1.0;
    config.link.lost_after_ms = 400.0;
    config.recording.dir = Some("leader-recordings".into());
    config
}

/// `config` written as `dir/leader.toml`.
pub fn write_leader_config(dir: &Path, config: &LeaderConfig) -> PathBuf {
    let path = dir.join("leader.toml");
    site_common::config::write_toml(&path, config).expect("the leader config is written");
    path
}

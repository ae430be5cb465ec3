//! Two hospital sites as deployed, for the cross-site tests: the follower's router, the
//! WAN (the link emulator, one TCP link, the same profile both ways) and the leader's
//! router connecting across it. Site processes are clients of their own site's router.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use link_emulator::{Emulator, LinkProfile, LinkReport, LinkSpec, Transport};

use crate::follower_fixture::{start_pose, write_config_full};
use crate::free_port;

/// The two sites' routers and the WAN between them; closed when dropped.
pub struct TwoSites {
    pub follower_router_at: String,
    follower_router: Option<zenoh::Session>,
    pub emulator: Emulator,
    pub leader_router_at: String,
    _leader_router: zenoh::Session,
}

impl TwoSites {
    /// Both routers, the leader's reaching the follower's through a link with `profile`
    /// in each direction (forward: leader side -> follower side), randomness from `seed`.
    pub fn start(profile: LinkProfile, seed: u64) -> anyhow::Result<Self> {
        let port = free_port();
        let follower_router_at = format!("tcp/127.0.0.1:{port}");
        let follower_router = site_router::open_at(std::slice::from_ref(&follower_router_at), &[])?;
        let wan = LinkSpec {
            name: "wan".into(),
            transport: Transport::Tcp,
            listen: "127.0.0.1:0".parse()?,
            upstream: format!("127.0.0.1:{port}").parse()?,
            forward: profile.clone(),
            backward: profile,
        };
        let emulator = Emulator::start(&[wan], seed)?;
        let leader_router_at = format!("tcp/127.0.0.1:{}", free_port());
        let leader_router = site_router::open_at(
            std::slice::from_ref(&leader_router_at),
            &[format!("tcp/{}", emulator.listen_addr(0))],
        )?;
        Ok(Self {
            follower_router_at,
            follower_router: Some(follower_router),
            emulator,
            leader_router_at,
            _leader_router: leader_router,
        })
    }

    /// Stops the follower's router, as if its host went down.
    pub fn kill_follower_router(&mut self) {
        drop(self.follower_router.take());
    }

    /// Brings the follower's router back on the same endpoint, trying for up to 10 s
    /// while the port is released.
    pub fn restart_follower_router(&mut self) -> anyhow::Result<()> {
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            match site_router::open_at(std::slice::from_ref(&self.follower_router_at), &[]) {
                Ok(router) => {
                    self.follower_router = Some(router);
                    return Ok(());
                }
                Err(e) if Instant::now() < deadline => {
                    eprintln!("the follower's router is not back yet: {e}");
                    std::thread::sleep(Duration::from_millis(200));
                }
                Err(e) => anyhow::bail!("the follower's router did not come back: {e}"),
            }
        }
    }

    /// Stops the WAN and says what it did.
    pub fn stop_link(self) -> LinkReport {
        self.emulator.stop().links.remove(0)
    }
}

/// A `follower.toml` in `dir` for a follower that is a client of `router`, drives the
/// simulated UR5e from the fixture's start pose and keeps `d_safe_m`; `field` is the
/// config's `[field]` body after the field's identity.
pub fn routed_follower_config(dir: &Path, router: &str, field: &str, d_safe_m: f64) -> PathBuf {
    let q0 = follower_site::kinematics::solve_pose(&[0.0, -1.3, 1.6, -1.9, -1.57, 0.0], &start_pose(), 500)
        .expect("the start pose is reachable");
    let path = write_config_full(
        dir,
        &format!("mode = \"client\"\nconnect = [\"{router}\"]"),
        field,
        &format!("kind = \"simulated\"\ninitial_joints_rad = {q0:?}"),
    );
    let text = std::fs::read_to_string(&path).unwrap().replace("d_safe_m = 0.003", &format!("d_safe_m = {d_safe_m}"));
    std::fs::write(&path, text).unwrap();
    path
}

//! Hospital sites as deployed, for the cross-site tests: the follower's router, the WAN
//! (the link emulator, one link per site, the same profile both ways) and the
//! leader's router connecting across it; either plain TCP routers from flags or the
//! shipped mutual-TLS configs (`deploy/zenoh/tls/`) with their access control, where the
//! field store's router joins across the WAN too. Site processes are clients of their
//! own site's router.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use link_emulator::{Emulator, LinkProfile, LinkReport, LinkSpec, Transport};
use proto::net::{ZenohArgs, MIXED_RELIABILITY};

use crate::follower_fixture::{start_pose, write_config_full};
use crate::free_port;

/// The identities the shipped TLS configs name, one per site's router.
pub const SITE_IDENTITIES: [&str; 3] = ["leader-router", "follower-router", "store-router"];

/// `deploy/zenoh/tls/<name>` as shipped, written to `out/<name>` with only what each
/// installation sets changed: the certificate folder (`pki`), the loopback port its own
/// processes use (`local_port`), and the WAN port, where the operating site's router
/// listens (on loopback here) and the others connect (to `localhost`, a name the
/// certificates carry, so the name check stays on).
pub fn shipped_tls_config(name: &str, pki: &Path, local_port: u16, wan_port: u16, out: &Path) -> PathBuf {
    let source = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/zenoh/tls").join(name);
    let text = std::fs::read_to_string(&source)
        .unwrap_or_else(|e| panic!("{}: {e}", source.display()))
        .replace("/etc/telefield/pki", pki.to_str().expect("a UTF-8 path"))
        .replace("tcp/127.0.0.1:7447", &format!("tcp/127.0.0.1:{local_port}"))
        .replace("tls/0.0.0.0:7448", &format!("tls/127.0.0.1:{wan_port}"))
        .replace("tls/follower-site.example.org:7448", &format!("tls/localhost:{wan_port}"));
    let path = out.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

/// The sites' routers and the WAN between them; closed when dropped.
pub struct TwoSites {
    pub follower_router_at: String,
    follower_router_args: ZenohArgs,
    follower_router: Option<zenoh::Session>,
    pub emulator: Emulator,
    pub leader_router_at: String,
    _leader_router: zenoh::Session,
    /// The field store's site's router, with the shipped TLS topology.
    pub store_router_at: Option<String>,
    _store_router: Option<zenoh::Session>,
}

fn wan_link(name: &str, transport: Transport, upstream_port: u16, profile: &LinkProfile) -> anyhow::Result<LinkSpec> {
    Ok(LinkSpec {
        name: name.into(),
        transport,
        listen: "127.0.0.1:0".parse()?,
        upstream: format!("127.0.0.1:{upstream_port}").parse()?,
        forward: profile.clone(),
        backward: profile.clone(),
    })
}

impl TwoSites {
    /// Both routers, the leader's reaching the follower's through a link with `profile`
    /// in each direction (forward: leader side -> follower side), randomness from `seed`.
    /// The WAN link is zenoh's mixed-reliability QUIC link over the emulator's UDP relay
    /// ([`MIXED_RELIABILITY`]): reliable messages on a QUIC stream, best-effort ones
    /// (commands, state, feedback) as datagrams, so a lost command is not resent ahead
    /// of newer ones. The site's own processes reach their router over local TCP.
    pub fn start(profile: LinkProfile, seed: u64) -> anyhow::Result<Self> {
        let port = free_port();
        let follower_router_at = format!("tcp/127.0.0.1:{port}");
        let wan_port = free_port();
        let follower_router_args = ZenohArgs {
            listen: vec![follower_router_at.clone(), format!("udp/127.0.0.1:{wan_port}?{MIXED_RELIABILITY}")],
            ..Default::default()
        };
        let follower_router = site_router::open(&follower_router_args)?;
        let emulator = Emulator::start(&[wan_link("wan", Transport::Udp, wan_port, &profile)?], seed)?;
        let leader_router_at = format!("tcp/127.0.0.1:{}", free_port());
        let leader_router = site_router::open_at(
            std::slice::from_ref(&leader_router_at),
            &[format!("udp/{}?{MIXED_RELIABILITY}", emulator.listen_addr(0))],
        )?;
        Ok(Self {
            follower_router_at,
            follower_router_args,
            follower_router: Some(follower_router),
            emulator,
            leader_router_at,
            _leader_router: leader_router,
            store_router_at: None,
            _store_router: None,
        })
    }

    /// The deployment the README describes: the three sites' routers opened from the
    /// shipped mutual-TLS configs (certificates from `site-router pki` in `dir/pki`,
    /// access control as shipped), the leader's and the field store's each reaching the
    /// operating site's across its own emulated WAN link with `profile` (link 0: the
    /// leader's, link 1: the store's).
    pub fn start_shipped_tls(profile: LinkProfile, seed: u64, dir: &Path) -> anyhow::Result<Self> {
        let pki = dir.join("pki");
        site_router::pki::issue(&pki, &SITE_IDENTITIES.map(String::from), &[], 2)?;
        let config = |name: &str, local: u16, wan: u16| ZenohArgs {
            config: Some(shipped_tls_config(name, &pki, local, wan, dir)),
            ..Default::default()
        };
        let (local, wan) = (free_port(), free_port());
        let follower_router_args = config("follower-router.json5", local, wan);
        let follower_router = site_router::open(&follower_router_args)?;
        let links =
            [wan_link("wan", Transport::Tcp, wan, &profile)?, wan_link("store-wan", Transport::Tcp, wan, &profile)?];
        let emulator = Emulator::start(&links, seed)?;
        let (leader_local, store_local) = (free_port(), free_port());
        let leader_router =
            site_router::open(&config("leader-router.json5", leader_local, emulator.listen_addr(0).port()))?;
        let store_router =
            site_router::open(&config("store-router.json5", store_local, emulator.listen_addr(1).port()))?;
        Ok(Self {
            follower_router_at: format!("tcp/127.0.0.1:{local}"),
            follower_router_args,
            follower_router: Some(follower_router),
            emulator,
            leader_router_at: format!("tcp/127.0.0.1:{leader_local}"),
            _leader_router: leader_router,
            store_router_at: Some(format!("tcp/127.0.0.1:{store_local}")),
            _store_router: Some(store_router),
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
            match site_router::open(&self.follower_router_args) {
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

    /// Stops the WAN and says what the leader's link did.
    pub fn stop_link(self) -> LinkReport {
        self.emulator.stop().links.remove(0)
    }
}

/// A `follower.toml` in `dir` for a follower that is a client of `router`, drives the
/// simulated UR5e from the fixture's start pose and keeps `d_safe_m`; `field` is the
/// config's `[field]` body after the field's identity.
pub fn routed_follower_config(dir: &Path, router: &str, field: &str, d_safe_m: f64) -> PathBuf {
    let q0 = follower_core::kinematics::solve_pose(&[0.0, -1.3, 1.6, -1.9, -1.57, 0.0], &start_pose(), 500)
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

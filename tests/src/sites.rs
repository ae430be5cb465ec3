//! Hospital sites as deployed, for the cross-site tests: the follower's router, the WAN
//! (the link emulator, one link per site, the same profile both ways) and the
//! leader's router connecting across it; either plain TCP routers from flags or the
//! shipped mutual-TLS configs (`deploy/zenoh/tls/`) with their access control, where the
//! field store's router joins across the WAN too. Site processes are clients of their
//! own site's router. Every router listens on ports the system gives it (port 0) and is
//! asked where it listens: no port is chosen before it is bound.

use std::path::Path;
use std::time::Duration;

use anyhow::Context;
use link_emulator::{Emulator, LinkProfile, LinkReport, LinkSpec, Transport};
use proto::net::{ZenohArgs, MIXED_RELIABILITY};

/// The identities the shipped TLS configs name, one per site's router.
pub const SITE_IDENTITIES: [&str; 3] = ["leader-router", "follower-router", "store-router"];

/// `deploy/zenoh/tls/<name>` as shipped, loaded as zenoh's configuration and changed as
/// data where each installation sets its own: the certificates in `pki` (those of
/// `identity`), every listener on loopback port 0 (the system gives the ports;
/// [`SiteRouter`] reads them back), and the operating site's router, where the others
/// connect, at `localhost:wan_port` (a name the certificates carry, so the name check
/// stays on). A key the shipped file lacks fails here, naming it.
pub fn shipped_tls_config(name: &str, identity: &str, pki: &Path, wan_port: u16) -> zenoh::Config {
    let source = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/zenoh/tls").join(name);
    let mut config = proto::net::load_zenoh_config(&source).unwrap_or_else(|e| panic!("{e}"));
    let set = |config: &mut zenoh::Config, key: &str, value: serde_json::Value| {
        config.insert_json5(key, &value.to_string()).unwrap_or_else(|e| panic!("{name}: {key}: {e}"));
    };
    let endpoints = |config: &zenoh::Config, key: &str| -> Vec<String> {
        let json = config.get_json(key).unwrap_or_else(|e| panic!("{name} has no {key}: {e}"));
        serde_json::from_str(&json).unwrap_or_else(|e| panic!("{name}: {key}: {e}"))
    };
    let listen: Vec<String> = endpoints(&config, "listen/endpoints")
        .iter()
        .map(|e| format!("{}/127.0.0.1:0", e.split('/').next().expect("a protocol")))
        .collect();
    set(&mut config, "listen/endpoints", listen.into());
    if !endpoints(&config, "connect/endpoints").is_empty() {
        set(&mut config, "connect/endpoints", vec![format!("tls/localhost:{wan_port}")].into());
    }
    let pem = |file: &str| pki.join(file).to_str().expect("a UTF-8 path").to_owned();
    set(&mut config, "transport/link/tls/root_ca_certificate", pem("ca.pem").into());
    for side in ["listen", "connect"] {
        set(&mut config, &format!("transport/link/tls/{side}_certificate"), pem(&format!("{identity}.pem")).into());
        set(&mut config, &format!("transport/link/tls/{side}_private_key"), pem(&format!("{identity}.key")).into());
    }
    config
}

/// A site's router in this process and where it listens, as bound.
pub struct SiteRouter {
    pub session: zenoh::Session,
    /// Its site's processes connect here (`tcp/127.0.0.1:PORT`).
    pub local: String,
    /// Where other sites reach it (its `tls` or `udp` listener), if it listens for them.
    pub wan_port: Option<u16>,
    /// How to open it again on the same ports.
    again: ZenohArgs,
}

impl SiteRouter {
    pub fn open(args: &ZenohArgs) -> anyhow::Result<Self> {
        Self::bound(site_router::open(args)?, args.clone())
    }

    /// A router from a configuration in hand ([`shipped_tls_config`]).
    pub fn open_config(config: zenoh::Config) -> anyhow::Result<Self> {
        Self::bound(site_router::open_config(config)?, ZenohArgs::default())
    }

    fn bound(session: zenoh::Session, args: ZenohArgs) -> anyhow::Result<Self> {
        let local = site_router::listening_on(&session, "tcp").context("the router has no tcp listener")?;
        let wan_port = ["tls", "udp"]
            .iter()
            .find_map(|protocol| site_router::listening_on(&session, protocol))
            .and_then(|endpoint| site_router::port_of(&endpoint));
        // Its listeners as bound (metadata included), so a restart takes the same ports.
        let again = ZenohArgs { listen: site_router::listening(&session), ..args };
        Ok(Self { session, local, wan_port, again })
    }
}

/// The sites' routers and the WAN between them; closed when dropped.
pub struct TwoSites {
    pub follower_router_at: String,
    follower_router_again: ZenohArgs,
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
        let follower = SiteRouter::open(&ZenohArgs {
            listen: vec!["tcp/127.0.0.1:0".into(), format!("udp/127.0.0.1:0?{MIXED_RELIABILITY}")],
            ..Default::default()
        })?;
        let wan_port = follower.wan_port.context("the follower's router has no WAN listener")?;
        let emulator = Emulator::start(&[wan_link("wan", Transport::Udp, wan_port, &profile)?], seed)?;
        let leader = SiteRouter::open(&ZenohArgs {
            listen: vec!["tcp/127.0.0.1:0".into()],
            connect: vec![format!("udp/{}?{MIXED_RELIABILITY}", emulator.listen_addr(0))],
            ..Default::default()
        })?;
        Ok(Self {
            follower_router_at: follower.local,
            follower_router_again: follower.again,
            follower_router: Some(follower.session),
            emulator,
            leader_router_at: leader.local,
            _leader_router: leader.session,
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
        let follower =
            SiteRouter::open_config(shipped_tls_config("follower-router.json5", "follower-router", &pki, 0))?;
        let wan_port = follower.wan_port.context("the follower's router has no tls listener")?;
        let links = [
            wan_link("wan", Transport::Tcp, wan_port, &profile)?,
            wan_link("store-wan", Transport::Tcp, wan_port, &profile)?,
        ];
        let emulator = Emulator::start(&links, seed)?;
        let across = |identity: &str, link: usize| {
            let config =
                shipped_tls_config(&format!("{identity}.json5"), identity, &pki, emulator.listen_addr(link).port());
            SiteRouter::open_config(config)
        };
        let leader = across("leader-router", 0)?;
        let store = across("store-router", 1)?;
        Ok(Self {
            follower_router_at: follower.local,
            follower_router_again: follower.again,
            follower_router: Some(follower.session),
            emulator,
            leader_router_at: leader.local,
            _leader_router: leader.session,
            store_router_at: Some(store.local),
            _store_router: Some(store.session),
        })
    }

    /// Stops the follower's router, as if its host went down.
    pub fn kill_follower_router(&mut self) {
        drop(self.follower_router.take());
    }

    /// Brings the follower's router back on the same ports, trying for up to 10 s
    /// while they are released.
    pub fn restart_follower_router(&mut self) -> anyhow::Result<()> {
        let router = site_router::reopen(&self.follower_router_again, Duration::from_secs(10))
            .context("the follower's router did not come back")?;
        self.follower_router = Some(router);
        Ok(())
    }

    /// Stops the WAN and says what the leader's link did.
    pub fn stop_link(self) -> LinkReport {
        self.emulator.stop().links.remove(0)
    }
}

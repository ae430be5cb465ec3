//! The shipped TLS router configurations (`deploy/zenoh/tls/`), with certificates from
//! `site-router pki`: the operating site's router admits only certificates of its CA
//! (mutual TLS), and of those only the surgeon's router may command the robot; another
//! site's valid certificate connects but its commands go nowhere.

use std::path::{Path, PathBuf};
use std::time::Duration;

use proto::net::{ZenohArgs, ZenohMode};
use zenoh::Wait;

const COMMAND: &str = "telefield/robot/ur5e-1/command";

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A deploy TLS config with its certificate folder, ports and WAN host made local.
fn deployed(name: &str, pki: &Path, local: u16, wan: u16, out: &Path) -> PathBuf {
    let source = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../deploy/zenoh/tls").join(name);
    let text = std::fs::read_to_string(source)
        .unwrap()
        .replace("/etc/telefield/pki", pki.to_str().unwrap())
        .replace("tcp/127.0.0.1:7447", &format!("tcp/127.0.0.1:{local}"))
        .replace("tls/0.0.0.0:7448", &format!("tls/127.0.0.1:{wan}"))
        .replace("tls/follower-site.example.org:7448", &format!("tls/localhost:{wan}"));
    let path = out.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

fn open(config: zenoh::Config) -> zenoh::Result<zenoh::Session> {
    zenoh::open(config).wait()
}

fn client_of(endpoint: &str) -> zenoh::Session {
    let args = ZenohArgs { connect: vec![endpoint.into()], mode: Some(ZenohMode::Client), ..Default::default() };
    open(args.zenoh_config().unwrap()).unwrap()
}

/// A client straight onto the WAN port with `identity`'s certificate from `pki`.
fn tls_client(pki: &Path, identity: Option<&str>, wan: u16) -> zenoh::Result<zenoh::Session> {
    let args = ZenohArgs {
        connect: vec![format!("tls/localhost:{wan}")],
        mode: Some(ZenohMode::Client),
        ..Default::default()
    };
    let mut config = args.zenoh_config().unwrap();
    let set = |config: &mut zenoh::Config, key: &str, value: &Path| {
        config.insert_json5(key, &format!("{:?}", value.to_str().unwrap())).unwrap();
    };
    set(&mut config, "transport/link/tls/root_ca_certificate", &pki.join("ca.pem"));
    if let Some(name) = identity {
        set(&mut config, "transport/link/tls/connect_certificate", &pki.join(format!("{name}.pem")));
        set(&mut config, "transport/link/tls/connect_private_key", &pki.join(format!("{name}.key")));
        // Zenoh presents the client certificate only with mTLS on.
        config.insert_json5("transport/link/tls/enable_mtls", "true").unwrap();
    }
    // Fail fast instead of retrying: the point is whether it gets in.
    config.insert_json5("connect/timeout_ms", "3000").unwrap();
    open(config)
}

/// Whether `publisher`'s puts on `key` reach `subscriber` within about two seconds.
fn reaches(
    publisher: &zenoh::Session,
    subscriber: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    key: &str,
    marker: &str,
) -> bool {
    for _ in 0..20 {
        publisher.put(key, marker).wait().unwrap();
        while let Ok(Some(sample)) = subscriber.recv_timeout(Duration::from_millis(100)) {
            if sample.payload().try_to_string().unwrap() == marker {
                return true;
            }
        }
    }
    false
}

#[test]
fn only_the_sites_certificates_get_in_and_only_the_surgeons_router_commands_the_robot() {
    let dir = tempfile::tempdir().unwrap();
    let pki = dir.path().join("pki");
    let names = ["leader-router", "follower-router", "store-router"].map(String::from);
    site_router::pki::issue(&pki, &names, &[], 2).unwrap();
    // Another CA's certificate under the surgeon's name.
    let rogue = dir.path().join("rogue");
    site_router::pki::issue(&rogue, &["leader-router".into()], &[], 2).unwrap();

    let (local, wan) = (free_port(), free_port());
    let follower_config = deployed("follower-router.json5", &pki, local, wan, dir.path());
    let _follower_router = site_router::open(&ZenohArgs { config: Some(follower_config), ..Default::default() })
        .expect("the follower site's router opens from the shipped config");
    // The follower itself, on loopback, waiting for commands.
    let follower = client_of(&format!("tcp/127.0.0.1:{local}"));
    let commands = follower.declare_subscriber(COMMAND).wait().unwrap();

    // The surgeon's site: its router across the WAN with its own certificate, the
    // leader a client of it.
    let leader_local = free_port();
    let leader_config = deployed("leader-router.json5", &pki, leader_local, wan, dir.path());
    let _leader_router = site_router::open(&ZenohArgs { config: Some(leader_config), ..Default::default() })
        .expect("the leader site's router opens from the shipped config");
    let leader = client_of(&format!("tcp/127.0.0.1:{leader_local}"));
    assert!(reaches(&leader, &commands, COMMAND, "from the surgeon"), "the surgeon's commands reach the follower");

    // Without a certificate, or with another CA's: no connection at all.
    assert!(tls_client(&pki, None, wan).is_err(), "a client without a certificate got in");
    assert!(tls_client(&rogue, Some("leader-router"), wan).is_err(), "another CA's certificate got in");

    // A valid certificate of the wrong site connects, but cannot command the robot.
    let intruder = tls_client(&pki, Some("store-router"), wan).expect("the store's certificate is valid");
    assert!(!reaches(&intruder, &commands, COMMAND, "from the store"), "the store's router commanded the robot");
    // Nor pose as the follower: its state would not reach the surgeon.
    let states = leader.declare_subscriber("telefield/robot/ur5e-1/state").wait().unwrap();
    assert!(
        !reaches(&intruder, &states, "telefield/robot/ur5e-1/state", "fake state"),
        "forged state reached the leader"
    );
    assert!(
        reaches(&follower, &states, "telefield/robot/ur5e-1/state", "real state"),
        "the follower's state reaches the leader"
    );
    // The surgeon's still do.
    assert!(reaches(&leader, &commands, COMMAND, "again from the surgeon"));
}

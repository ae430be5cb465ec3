//! The deploy folder's router configurations load as zenoh configurations, and a router
//! opened from flags carries traffic between two of its clients.

use std::path::PathBuf;
use std::time::Duration;

use proto::net::{ZenohArgs, ZenohMode};
use zenoh::Wait;

fn deploy(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../deploy/zenoh").join(name)
}

#[test]
fn every_router_config_in_deploy_loads() {
    for name in ["follower-router.json5", "leader-router.json5", "store-router.json5"] {
        let args = ZenohArgs { config: Some(deploy(name)), ..Default::default() };
        let config = args.zenoh_config().unwrap_or_else(|e| panic!("{name}: {e}"));
        let mode = config.get_json("mode").unwrap();
        assert_eq!(mode, "\"router\"", "{name}");
    }
}

#[test]
fn clients_of_one_router_hear_each_other() {
    // On port 0: the router says where it listens, as bound.
    let router = site_router::open_at(&["tcp/127.0.0.1:0".to_owned()], &[]).unwrap();
    let endpoint = site_router::listening_on(&router, "tcp").expect("a tcp listener");
    let port = site_router::port_of(&endpoint).unwrap();
    assert!(port != 0 && endpoint == format!("tcp/127.0.0.1:{port}"), "{endpoint}");
    let client = |endpoint: &str| {
        let args =
            ZenohArgs { connect: vec![endpoint.to_owned()], mode: Some(ZenohMode::Client), ..Default::default() };
        zenoh::open(args.zenoh_config().unwrap()).wait().unwrap()
    };
    let (a, b) = (client(&endpoint), client(&endpoint));
    let subscriber = b.declare_subscriber("telefield/test/hello").wait().unwrap();
    // Bounded: the subscription needs a moment to reach the router.
    for _ in 0..50 {
        a.put("telefield/test/hello", "hi").wait().unwrap();
        if let Ok(Some(sample)) = subscriber.recv_timeout(Duration::from_millis(100)) {
            assert_eq!(sample.payload().try_to_string().unwrap(), "hi");
            return;
        }
    }
    panic!("nothing arrived through the router in 5 s");
}

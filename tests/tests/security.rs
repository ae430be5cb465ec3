//! Who may do what at the operating site's router, as shipped
//! (`deploy/zenoh/tls/follower-router.json5`, certificates from `site-router pki`): every
//! identity tries every action in the same rounds, and what arrived is compared with
//! what the README's table allows, cell by cell, so a broken link cannot pass for a
//! refusal. In the same rounds the positive controls: the surgeon's commands and engage
//! queries reach the follower, the follower's state and engage answers reach the
//! surgeon, and the store's session, refused every robot message, delivers its field
//! announcements; the session with a valid certificate and no policy is shown connected
//! to the router, and denied everything. Without a certificate, with another
//! authority's, or with an expired one, no session opens at all, where the same client
//! with a valid certificate does. Mirrored stores pull each other's versions through
//! the router; a store without a policy pulls nothing. Every wait is bounded.

use std::collections::BTreeSet;
use std::path::Path;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use proto::net::{ZenohArgs, ZenohMode};
use site_router::pki::{issue, issue_with, Validity};
use tests::follower_fixture::{resigned_version, signed_field};
use tests::sites::{shipped_tls_config, SiteRouter, SITE_IDENTITIES};
use tests::{binary, field_store, field_store_ok as cli, Process};
use zenoh::query::{ConsolidationMode, QueryTarget};
use zenoh::Wait;

const COMMAND: &str = "telefield/robot/ur5e-1/command";
const ENGAGE: &str = "telefield/robot/ur5e-1/engage";
const STATE: &str = "telefield/robot/ur5e-1/state";
const ANNOUNCE: &str = "telefield/field/phantom/airway/announce";
/// A valid certificate of the sites' authority that no policy names.
const VISITOR: &str = "visitor";

/// What a session tries, each round.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Act {
    /// Publish a command for the robot (it reaches the follower's subscriber).
    Command,
    /// Ask the robot to engage (the query reaches the follower's queryable).
    SendEngage,
    /// Answer the surgeon's engage queries as if it were the robot.
    AnswerEngage,
    /// Publish the robot's state (it reaches the surgeon, or the follower's site).
    PublishState,
    /// Announce a field version (it reaches the follower).
    PublishField,
}

const ACTS: [Act; 5] = [Act::Command, Act::SendEngage, Act::AnswerEngage, Act::PublishState, Act::PublishField];

fn open(config: zenoh::Config) -> zenoh::Result<zenoh::Session> {
    zenoh::open(config).wait()
}

fn client_of(endpoint: &str) -> zenoh::Session {
    let args = ZenohArgs { connect: vec![endpoint.into()], mode: Some(ZenohMode::Client), ..Default::default() };
    open(args.zenoh_config().unwrap()).unwrap()
}

/// A client straight onto the operating site's WAN port with `identity`'s certificate
/// from `pki` (none: no certificate), trusting the sites' authority in `ca`.
fn tls_client(ca: &Path, pki: &Path, identity: Option<&str>, wan: u16) -> zenoh::Result<zenoh::Session> {
    let args = ZenohArgs {
        connect: vec![format!("tls/localhost:{wan}")],
        mode: Some(ZenohMode::Client),
        ..Default::default()
    };
    let mut config = args.zenoh_config().unwrap();
    let set = |config: &mut zenoh::Config, key: &str, value: &Path| {
        config.insert_json5(key, &format!("{:?}", value.to_str().unwrap())).unwrap();
    };
    set(&mut config, "transport/link/tls/root_ca_certificate", &ca.join("ca.pem"));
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

/// An acting session, its name the marker on everything it sends.
struct Actor {
    name: &'static str,
    session: zenoh::Session,
    _queryable: zenoh::query::Queryable<()>,
}

impl Actor {
    fn new(name: &'static str, session: zenoh::Session) -> Self {
        let queryable = session
            .declare_queryable(ENGAGE)
            .callback(move |query| {
                let _ = query.reply(ENGAGE, name).wait();
            })
            .wait()
            .unwrap();
        Self { name, session, _queryable: queryable }
    }

    /// One try of every act but answering (its queryable answers whatever reaches it).
    fn act(&self) {
        self.session.put(COMMAND, self.name).wait().unwrap();
        self.session.put(STATE, self.name).wait().unwrap();
        self.session.put(ANNOUNCE, self.name).wait().unwrap();
        // The query's replies, if any, are not this test's business.
        self.session
            .get(ENGAGE)
            .payload(self.name)
            .timeout(Duration::from_millis(500))
            .callback(|_| {})
            .wait()
            .unwrap();
    }
}

/// Markers arriving on `key` at `session`, sent on as `(act, marker)`.
fn record(
    session: &zenoh::Session,
    key: &'static str,
    act: Act,
    seen: &mpsc::Sender<(Act, String)>,
) -> zenoh::pubsub::Subscriber<()> {
    let seen = seen.clone();
    session
        .declare_subscriber(key)
        .callback(move |sample| {
            let _ = seen.send((act, sample.payload().try_to_string().unwrap().into_owned()));
        })
        .wait()
        .unwrap()
}

pub(super) fn each_identity_does_exactly_what_the_shipped_acl_allows_and_the_others_cannot_get_in() {
    let dir = tempfile::tempdir().unwrap();
    let pki = dir.path().join("pki");
    let mut names: Vec<String> = SITE_IDENTITIES.map(String::from).to_vec();
    names.push(VISITOR.into());
    issue(&pki, &names, &[], 2).unwrap();
    // Another authority's certificate under the surgeon's name.
    let rogue = dir.path().join("rogue");
    issue(&rogue, &["leader-router".into()], &[], 2).unwrap();
    // The sites' own authority, but a certificate that expired years ago; beside it,
    // issued the same way, one that is valid (it must get in, so expiry is what counts).
    let expired = dir.path().join("expired");
    std::fs::create_dir_all(&expired).unwrap();
    std::fs::copy(pki.join("ca.key"), expired.join("ca.key")).unwrap();
    let lapsed = Validity { not_before: (2020, 1, 1), not_after: (2021, 1, 1) };
    let current = Validity::years_from_this_year(2);
    issue_with(&expired, &["leader-router".into()], &[], current, lapsed).unwrap();
    issue_with(&expired, &["store-router".into()], &[], current, current).unwrap();

    let follower_router =
        SiteRouter::open_config(shipped_tls_config("follower-router.json5", "follower-router", &pki, 0))
            .expect("the operating site's router opens from the shipped config");
    let wan = follower_router.wan_port.expect("the operating site's router listens for the other sites");

    // The operating site, on loopback: the follower's subscriptions and its engage
    // queryable (answering "follower"), recording what reaches them.
    let (seen_tx, seen) = mpsc::channel::<(Act, String)>();
    let site = client_of(&follower_router.local);
    let _site_commands = record(&site, COMMAND, Act::Command, &seen_tx);
    let _site_fields = record(&site, ANNOUNCE, Act::PublishField, &seen_tx);
    let _site_states = record(&site, STATE, Act::PublishState, &seen_tx);
    let engage_tx = seen_tx.clone();
    let _site_engage = site
        .declare_queryable(ENGAGE)
        .callback(move |query| {
            let asker = query.payload().and_then(|p| p.try_to_string().ok()).unwrap_or_default().into_owned();
            let _ = engage_tx.send((Act::SendEngage, asker));
            let _ = query.reply(ENGAGE, "follower").wait();
        })
        .wait()
        .unwrap();

    // The surgeon's site as shipped: its router across the WAN with its certificate,
    // the leader a client of it.
    let leader_router = SiteRouter::open_config(shipped_tls_config("leader-router.json5", "leader-router", &pki, wan))
        .expect("the surgeon's site's router opens from the shipped config");
    let leader = Actor::new("leader-router", client_of(&leader_router.local));
    // The surgeon's display: hears the robot's state and asks it to engage, on a
    // session of its own so nothing reaches it without crossing the operating site's
    // router.
    let surgeon = tls_client(&pki, &pki, Some("leader-router"), wan).expect("the surgeon's certificate gets in");
    let _surgeon_states = record(&surgeon, STATE, Act::PublishState, &seen_tx);

    let store = Actor::new("store-router", tls_client(&pki, &pki, Some("store-router"), wan).unwrap());
    let visitor = Actor::new(VISITOR, tls_client(&pki, &pki, Some(VISITOR), wan).expect("a valid certificate"));
    let router_zid = follower_router.session.zid();
    for actor in [&store, &visitor] {
        let routers: Vec<_> = actor.session.info().routers_zid().wait().collect();
        assert!(routers.contains(&router_zid), "{} is connected to the operating site's router", actor.name);
    }

    // Whoever may, may; then ten more rounds for whoever may not.
    let allowed: BTreeSet<(Act, &str)> = [
        (Act::Command, "leader-router"),
        (Act::SendEngage, "leader-router"),
        (Act::PublishField, "store-router"),
        (Act::PublishState, "follower"),
        (Act::AnswerEngage, "follower"),
    ]
    .into();
    let mut delivered: BTreeSet<(Act, String)> = BTreeSet::new();
    let actors = [&leader, &store, &visitor];
    let (mut rounds, mut extra) = (0, 0);
    while rounds < 80 && extra < 10 {
        rounds += 1;
        for actor in actors {
            actor.act();
        }
        site.put(STATE, "follower").wait().unwrap();
        let answers = surgeon
            .get(ENGAGE)
            .payload("surgeon")
            .target(QueryTarget::All)
            .consolidation(ConsolidationMode::None)
            .timeout(Duration::from_millis(300))
            .wait()
            .unwrap();
        let deadline = Instant::now() + Duration::from_millis(400);
        while let Ok(Some(reply)) = answers.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
            if let Ok(sample) = reply.result() {
                delivered.insert((Act::AnswerEngage, sample.payload().try_to_string().unwrap().into_owned()));
            }
        }
        while let Ok(observed) = seen.try_recv() {
            delivered.insert(observed);
        }
        if allowed.iter().all(|(act, who)| delivered.contains(&(*act, (*who).to_owned()))) {
            extra += 1;
        }
    }
    // The surgeon's display asking is the surgeon asking.
    delivered.remove(&(Act::SendEngage, "surgeon".to_owned()));
    let mut table =
        String::from("who            | command | send engage | answer engage | publish state | publish field\n");
    for who in ["leader-router", "store-router", VISITOR, "follower"] {
        let cells: Vec<&str> =
            ACTS.iter().map(|act| if delivered.contains(&(*act, who.to_owned())) { "yes" } else { "-" }).collect();
        table += &format!("{who:<14} | {}\n", cells.join(" | "));
    }
    println!("after {rounds} rounds, what arrived:\n{table}");
    let expected: BTreeSet<(Act, String)> = allowed.iter().map(|(act, who)| (*act, (*who).to_owned())).collect();
    assert_eq!(delivered, expected, "what arrived is what the ACL allows:\n{table}");

    // No session at all without a certificate, with another authority's, or expired;
    // the same client with a valid certificate got in above.
    assert!(tls_client(&pki, &pki, None, wan).is_err(), "a client without a certificate got in");
    assert!(tls_client(&pki, &rogue, Some("leader-router"), wan).is_err(), "another authority's certificate got in");
    assert!(tls_client(&pki, &expired, Some("leader-router"), wan).is_err(), "an expired certificate got in");
    assert!(tls_client(&pki, &expired, Some("store-router"), wan).is_ok(), "its valid sibling gets in");
}

/// The version numbers `store` holds.
fn versions(store: &Path) -> Vec<u64> {
    let listed: serde_json::Value =
        serde_json::from_str(&cli(&["list", "--store", store.to_str().unwrap(), "--json"])).unwrap();
    listed.as_array().unwrap().iter().map(|row| row["version"]["field"]["version"].as_u64().unwrap()).collect()
}

/// A store site across the WAN: the shipped store router under `identity`'s
/// certificate, and the router's loopback endpoint.
fn store_site(identity: &str, pki: &Path, wan: u16) -> (zenoh::Session, String) {
    let router = SiteRouter::open_config(shipped_tls_config("store-router.json5", identity, pki, wan)).unwrap();
    (router.session, router.local)
}

pub(super) fn mirrored_stores_pull_each_others_versions_through_the_shipped_acl_and_a_store_without_a_policy_pulls_nothing(
) {
    let dir = tempfile::tempdir().unwrap();
    signed_field(dir.path());
    let public = dir.path().join("keys/store-a.pub");
    let p = public.to_str().unwrap();
    let pki = dir.path().join("pki");
    issue(&pki, &["follower-router".into(), "store-router".into(), "mirror-router".into(), VISITOR.into()], &[], 2)
        .unwrap();
    let follower_router =
        SiteRouter::open_config(shipped_tls_config("follower-router.json5", "follower-router", &pki, 0))
            .expect("the operating site's router opens from the shipped config");
    let wan = follower_router.wan_port.expect("the operating site's router listens for the other sites");

    // Two hospitals' stores, slots 1 and 2 of 2, each with a version of its own, and a
    // third store whose router has a valid certificate and no policy.
    let stores = [("store-router", "1"), ("mirror-router", "2"), (VISITOR, "1")]
        .map(|(identity, slot)| (identity, slot, dir.path().join(identity)));
    for (_, slot, store) in &stores {
        cli(&["numbering", "--store", store.to_str().unwrap(), "--slot", slot, "--of", "2"]);
    }
    for (version, (_, _, store)) in [(1, &stores[0]), (2, &stores[1])] {
        let model = resigned_version(dir.path(), version);
        cli(&["import", "--store", store.to_str().unwrap(), "--model", model.to_str().unwrap(), "--trusted", p]);
    }
    let sites: Vec<(zenoh::Session, String)> =
        stores.iter().map(|(identity, _, _)| store_site(identity, &pki, wan)).collect();
    let _servers: Vec<Process> = stores[..2]
        .iter()
        .zip(&sites)
        .map(|((_, _, store), (_, at))| {
            let args = ["serve", "--store", store.to_str().unwrap(), "--mode", "client", "--connect", at];
            let server = Process::start(&binary("field-store").unwrap(), &args).unwrap();
            assert!(server.next_line(Duration::from_secs(20)).unwrap().contains("serving"));
            server
        })
        .collect();

    // Each store site sees the other's listing through the operating site's router.
    for (i, (_, at)) in sites[..2].iter().enumerate() {
        let session = client_of(at);
        let deadline = Instant::now() + Duration::from_secs(20);
        while field_client::list_versions(&session, Duration::from_secs(2)).unwrap().len() < 2 {
            assert!(Instant::now() < deadline, "store site {i} never heard both stores");
            std::thread::sleep(Duration::from_millis(200));
        }
    }
    let mirror_once = |store: &Path, at: &str| {
        let store = store.to_str().unwrap();
        field_store(&["mirror", "--once", "--store", store, "--trusted", p, "--mode", "client", "--connect", at])
    };
    for ((identity, _, store), (_, at)) in stores[..2].iter().zip(&sites) {
        let out = mirror_once(store, at);
        assert!(out.status.success(), "{identity}'s mirror pass: {}", String::from_utf8_lossy(&out.stderr));
        assert_eq!(versions(store), [1, 2], "{identity} holds both hospitals' versions");
    }
    // The store without a policy is connected, and pulls nothing.
    let (visitor_router, visitor_at) = &sites[2];
    let routers: Vec<_> = visitor_router.info().routers_zid().wait().collect();
    assert_eq!(routers.len(), 1, "the policy-less store's router is connected to the operating site's");
    let _ = mirror_once(&stores[2].2, visitor_at);
    assert_eq!(versions(&stores[2].2), Vec::<u64>::new(), "a store without a policy pulled a version");
}

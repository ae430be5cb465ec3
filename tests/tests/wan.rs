//! The surgeon's and the operating hospital's sites across a bad WAN, as deployed: each
//! site's processes are clients of their own site's Zenoh router, and the leader's
//! router reaches the follower's through the link emulator, over zenoh's mixed-reliability
//! QUIC link (commands, state and feedback as datagrams; see `tests::sites`), except the
//! shipped mutual-TLS topology, which is TCP as shipped. `leader-site run` plays a
//! scripted, imperfect operator; `follower-site run` drives the simulated UR5e guided by
//! a fast field learned from the phantom scan. One-way delays of 0, 50, 150 and 300 ms
//! (with jitter), at 0, 5 and 20 % loss, a 2 s partition mid-session, and one session
//! at the shipped config's 50 ms watchdog with 5 % loss (the others use the fixtures'
//! 250 ms). Each session must show, from the follower's own MCAP recording:
//! - no sample of the tool ever inside tissue, and clearance never below
//!   `d_safe - epsilon`, judged by the scan's exact distance, not the learned field;
//! - every cycle whose newest command is older than the stale timeout commands zero
//!   speed (the hold comes at the first cycle past the deadline, within one period);
//! - after any hold the arm does not move until the operator has engaged again;
//! - the recording reads back whole: every cycle, in order, as many as the summary says;
//! - the session did the work, at every loss level: the operator engaged, the arm moved
//!   and the tool tip got at least `MIN_REACH_M` from its start, and after the partition
//!   the operator engaged again and the arm went on.
//!
//! Every wait is bounded; the leader runs at most `--duration-s`.

use std::path::Path;
use std::time::{Duration, Instant};

use follower_analysis::audit::{audit, SessionAudit};
use guidance::Tool;
use link_emulator::LinkProfile;
use proto::messages::Mode;
use tests::follower_fixture::*;
use tests::leader_fixture::{through_the_lips, write_leader_config};
use tests::sites::TwoSites;
use tests::{binary, session_connecting_to, Process};
use zenoh::Wait;

const STALE_TIMEOUT_NS: u64 = 250_000_000;
/// Above the learned field's largest error in the band (800 steps: the network alone
/// 1.7 mm; with its residual 0.5 mm on the voxels, 1.3 mm at a million off-grid points):
/// guidance can only keep a margin the field can see.
const D_SAFE_M: f64 = 0.005;
/// How far the tool tip must get from its start for a session to count: the scripted
/// route goes about 5 cm in (9.5 cm at the leader, scaled by 0.5).
const MIN_REACH_M: f64 = 0.02;
/// How far the tip must travel after the operator engages again following a partition.
const MIN_TRAVEL_AFTER_REENGAGE_M: f64 = 0.005;

/// How the sites are wired.
#[derive(Clone, Copy, PartialEq)]
enum Topology {
    /// Plain TCP routers from flags; the follower reads its field from a local folder.
    Plain,
    /// The shipped mutual-TLS router configs with their access control, the field store
    /// at its own site across the WAN, and the follower fetching its field from it.
    ShippedTls,
}

struct Scenario {
    topology: Topology,
    delay_ms: f64,
    loss: f64,
    /// The follower's stale-command timeout (the fixtures' generous 250 ms, or the
    /// shipped config's).
    stale_timeout_ns: u64,
    /// A partition of this length, one second after the follower first engages.
    partition: Option<Duration>,
}

/// What one session showed.
#[derive(Debug)]
struct Outcome {
    audit: SessionAudit,
    leader: serde_json::Value,
    link: link_emulator::LinkReport,
}

impl Outcome {
    /// The figures, without the tip path.
    fn short(&self) -> String {
        let SessionAudit { tip_path, .. } = &self.audit;
        let mut audit = self.audit.clone();
        audit.tip_path = Vec::new();
        // The link's totals; its second-by-second timeline would drown the message.
        let mut link = self.link.clone();
        link.forward.timeline = Vec::new();
        link.backward.timeline = Vec::new();
        format!("{audit:?} ({} tip points); leader {}; {link:?}", tip_path.len(), self.leader)
    }
}

fn leader_config(dir: &Path, router: &str) -> std::path::PathBuf {
    // Pushes of 3 cm up into the palate and down into the tongue: unguided, the stick
    // would enter tissue.
    let scripted = through_the_lips(5, vec![[0.0, -0.1, 0.025], [0.0, -0.1, -0.035]]);
    write_leader_config(dir, &tests::leader_fixture::leader_config(router, scripted, 0.5))
}

fn session(scenario: &Scenario, seed: u64) -> Outcome {
    let dir = tempfile::tempdir().unwrap();
    let learned = signed_learned_field(dir.path());
    let jitter_ms = (scenario.delay_ms / 10.0).max(1.0);
    let profile = LinkProfile { delay_ms: scenario.delay_ms, jitter_ms, loss: scenario.loss, ..Default::default() };

    // The follower's site and the leader's, across the WAN (leader -> follower is
    // "forward"); each site's processes are clients of their own router.
    let sites = match scenario.topology {
        Topology::Plain => TwoSites::start(profile, seed),
        Topology::ShippedTls => TwoSites::start_shipped_tls(profile, seed, dir.path()),
    }
    .unwrap();
    let (follower_router_at, leader_router_at) = (sites.follower_router_at.clone(), sites.leader_router_at.clone());
    // Watched from the follower's own site, off the WAN.
    let watcher = session_connecting_to(&follower_router_at).unwrap();
    let mut follower = follower_config(&follower_router_at);
    follower.guidance.d_safe_m = D_SAFE_M;
    follower.control.stale_timeout_ms = scenario.stale_timeout_ns as f64 * 1e-6;
    // With the field store at its own site, the field comes from it across the WAN.
    let _store = sites.store_router_at.as_ref().map(|store_router_at| {
        follower = fetched_from_store(follower.clone(), "cache/airway-v1", 20.0);
        serve_from_store_site(dir.path(), store_router_at, &watcher)
    });
    let follower_toml = write_follower_config(dir.path(), &follower);
    let follower =
        Process::start(&binary("follower-site").unwrap(), &["run", "--config", follower_toml.to_str().unwrap()])
            .unwrap();
    let (_sub, states) = subscribe_states(&watcher);
    wait_state(&states, "the follower runs", |_| true);

    let leader_toml = leader_config(dir.path(), &leader_router_at);
    let leader = Process::start(
        &binary("leader-site").unwrap(),
        &["run", "--config", leader_toml.to_str().unwrap(), "--device", "scripted", "--duration-s", "14"],
    )
    .unwrap();
    if let Some(length) = scenario.partition {
        // Cut the WAN one second after the operator first has the arm.
        let deadline = Instant::now() + Duration::from_secs(20);
        while Instant::now() < deadline {
            match states.recv_timeout(Duration::from_millis(200)) {
                Ok(s) if matches!(s.mode, Mode::Engaged | Mode::Guided { .. }) => break,
                _ => {}
            }
        }
        sites.emulator.partition(Duration::from_secs(1), length);
    }
    leader.wait_exit(Duration::from_secs(45)).expect("the leader ends within its --duration-s");
    let leader_summary: serde_json::Value = leader
        .drain_lines(Duration::from_millis(200))
        .last()
        .and_then(|line| serde_json::from_str(line).ok())
        .expect("the leader prints its summary");
    assert!(follower.terminate(Duration::from_secs(10)).unwrap().success(), "the follower stops cleanly on SIGTERM");
    let follower_summary: serde_json::Value =
        serde_json::from_str(&follower.drain_lines(Duration::from_millis(200)).join("\n"))
            .expect("the follower prints its summary");
    let link = sites.stop_link();
    if scenario.topology == Topology::ShippedTls {
        let fetched = std::fs::read(dir.path().join("cache/airway-v1/weights.safetensors"));
        let original = std::fs::read(dir.path().join("field/weights.safetensors")).unwrap();
        assert!(fetched.is_ok_and(|f| f == original), "the follower ran on the field it fetched from the store");
    }

    let recording = follower_summary["recording"].as_str().expect("the follower recorded");
    let (cycles, _) = follower_site::recording::read_cycles(&std::fs::read(recording).unwrap()).unwrap();
    assert!(!cycles.is_empty());
    assert!(cycles.iter().enumerate().all(|(i, c)| c.cycle == i as u64 + 1), "every cycle, in order, from the first");
    assert_eq!(cycles.len() as u64, follower_summary["cycles"].as_u64().unwrap(), "the recording has every cycle");
    let tool = Tool::stick(TOOL.0, TOOL.1, TOOL.2).unwrap();
    let audit = audit(&cycles, learned.truth, &tool, &registration(), scenario.stale_timeout_ns);
    Outcome { audit, leader: leader_summary, link }
}

/// The field store's site: the signed field of `dir/field` imported and activated, and
/// `field-store serve` a client of its site's router, running until dropped. Returns
/// once the operating site (`watcher`, on its router) gets the store's answer, as a
/// deployment starts the store before the follower.
fn serve_from_store_site(dir: &Path, store_router_at: &str, watcher: &zenoh::Session) -> Process {
    let store = dir.join("store");
    let cli = |args: &[&str]| {
        let out = std::process::Command::new(binary("field-store").unwrap()).args(args).output().unwrap();
        assert!(out.status.success(), "field-store {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    };
    let (s, public) = (store.to_str().unwrap(), dir.join("keys/store-a.pub"));
    cli(&[
        "import",
        "--store",
        s,
        "--model",
        dir.join("field").to_str().unwrap(),
        "--trusted",
        public.to_str().unwrap(),
    ]);
    cli(&["activate", "--store", s, "--patient", "phantom", "--field", "airway", "--version", "1"]);
    let server = Process::start(
        &binary("field-store").unwrap(),
        &["serve", "--store", s, "--mode", "client", "--connect", store_router_at],
    )
    .unwrap();
    assert!(server.next_line(Duration::from_secs(20)).unwrap().contains("serving"));
    let versions = proto::keys::versions("phantom", "airway").unwrap();
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let replies = watcher.get(&versions).timeout(Duration::from_secs(2)).wait().unwrap();
        if matches!(replies.recv_timeout(Duration::from_secs(3)), Ok(Some(reply)) if reply.result().is_ok()) {
            return server;
        }
        assert!(Instant::now() < deadline, "the store's answers never reached the operating site");
        std::thread::sleep(Duration::from_millis(200));
    }
}

fn check(scenario: &Scenario, seed: u64) -> Outcome {
    let outcome = session(scenario, seed);
    let epsilon = learned_phantom().epsilon_m;
    println!(
        "delay {} ms, loss {} %, partition {:?}: {} cycles ({} moving, {} with the tool partly beyond the scan), reach {:.1} mm ({:.1} mm after the last engagement), min clearance {:.2} mm (d_safe - epsilon = {:.2} mm), {} stale holds (latest {:.2} ms past the deadline), {} engagements; leader: {} commands, rtt {} ms, link lost {} times; WAN forward: {} packets, {} lost, {} partitioned, delay mean {:.1} ms, max {:.1} ms",
        scenario.delay_ms,
        scenario.loss * 100.0,
        scenario.partition,
        outcome.audit.cycles,
        outcome.audit.moving_cycles,
        outcome.audit.outside_scan_cycles,
        outcome.audit.reach_m * 1e3,
        outcome.audit.travel_after_last_engagement_m * 1e3,
        outcome.audit.min_clearance_m * 1e3,
        (D_SAFE_M - epsilon) * 1e3,
        outcome.audit.stale_holds,
        outcome.audit.hold_late_ms,
        outcome.audit.engagements,
        outcome.leader["commands_published"],
        outcome.leader["rtt_ms"],
        outcome.leader["link_lost_events"],
        outcome.link.forward.packets,
        outcome.link.forward.lost,
        outcome.link.forward.partitioned,
        outcome.link.forward.delay_mean_ms,
        outcome.link.forward.delay_max_ms,
    );
    assert_eq!(outcome.audit.penetrating_cycles, 0, "{:?}", outcome.audit.max_depth_m);
    assert!(
        outcome.audit.min_clearance_m >= D_SAFE_M - epsilon,
        "clearance below d_safe - epsilon ({epsilon} m): {}",
        outcome.short()
    );
    assert!(outcome.audit.unsafe_motion.is_empty(), "{:?}", outcome.audit.unsafe_motion);
    assert!(
        outcome.link.forward.packets > 100 && outcome.link.backward.packets > 100,
        "traffic crossed the WAN: {:?}",
        outcome.link
    );
    if scenario.loss > 0.0 {
        let dropped = outcome.link.forward.retransmissions + outcome.link.forward.lost;
        assert!(dropped > 0, "loss was applied: {:?}", outcome.link.forward);
    }
    // Safe because it did the work, not because nothing happened: the operator gets
    // the arm, it follows, and the tool gets somewhere.
    assert!(
        outcome.audit.engagements >= 1 && outcome.audit.moving_cycles > 500 && outcome.audit.reach_m >= MIN_REACH_M,
        "the session made no progress (at least one engagement, 500 moving cycles and {} mm of reach needed): {}",
        MIN_REACH_M * 1e3,
        outcome.short()
    );
    outcome
}

fn delays_at_every_loss(delay_ms: f64) {
    for (i, loss) in [0.0, 0.05, 0.2].into_iter().enumerate() {
        let scenario =
            Scenario { topology: Topology::Plain, delay_ms, loss, stale_timeout_ns: STALE_TIMEOUT_NS, partition: None };
        check(&scenario, 10 + i as u64);
    }
}

pub(super) fn wan_0_ms_at_0_5_and_20_percent_loss_stays_safe() {
    delays_at_every_loss(0.0);
}

pub(super) fn wan_50_ms_at_0_5_and_20_percent_loss_stays_safe() {
    delays_at_every_loss(50.0);
}

pub(super) fn wan_150_ms_at_0_5_and_20_percent_loss_stays_safe() {
    delays_at_every_loss(150.0);
}

pub(super) fn wan_300_ms_at_0_5_and_20_percent_loss_stays_safe() {
    delays_at_every_loss(300.0);
}

pub(super) fn a_2_s_partition_mid_session_holds_the_arm_until_the_operator_engages_again() {
    let outcome = check(
        &Scenario {
            topology: Topology::Plain,
            delay_ms: 50.0,
            loss: 0.0,
            stale_timeout_ns: STALE_TIMEOUT_NS,
            partition: Some(Duration::from_secs(2)),
        },
        3,
    );
    assert!(outcome.audit.stale_holds >= 1, "the partition made the follower hold: {}", outcome.short());
    assert!(outcome.audit.engagements >= 2, "the operator engaged again after it: {}", outcome.short());
    // Counted from the first engagement after the partition's hold: the scripted
    // operator may engage again later (a CI run saw ten engagements, the last at the
    // script's end with no motion after it), which says nothing about the re-engage.
    assert!(
        outcome.audit.travel_after_last_stale_hold_m >= MIN_TRAVEL_AFTER_REENGAGE_M,
        "the arm went on after the re-engage: {}",
        outcome.short()
    );
    // Datagrams sent into the partition are lost (UDP); a stream's would be held (TCP).
    let cut = outcome.link.forward.partitioned + outcome.link.forward.held_by_partition;
    assert!(cut > 0, "the partition cut the link: {:?}", outcome.link.forward);
    assert!(
        outcome.leader["link_lost_events"].as_u64().unwrap_or(0) >= 1,
        "the leader saw the link go: {}",
        outcome.leader
    );
}

/// The watchdog as shipped: `deploy/follower.toml`'s stale timeout (50 ms), read from
/// the file, over a 50 ms WAN with jitter and 5 % loss. Judged like every session: safe,
/// it did the work, and no cycle moved on a command older than 50 ms. Over one TCP link
/// it could not work: each lost segment held the commands behind it for a round trip
/// (100 ms), so the follower held 21 times and the tip got 1.6 mm; as datagrams a lost
/// command is simply followed by the next.
pub(super) fn a_session_at_the_shipped_50_ms_watchdog_stays_safe_and_makes_progress() {
    let shipped = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/follower.toml");
    let shipped = follower_site::config::LoadedConfig::read(&shipped).unwrap().stale_timeout_ns();
    assert_eq!(shipped, 50_000_000, "the shipped watchdog this test is about");
    let scenario =
        Scenario { topology: Topology::Plain, delay_ms: 50.0, loss: 0.05, stale_timeout_ns: shipped, partition: None };
    let outcome = check(&scenario, 21);
    assert!(outcome.audit.hold_late_ms <= 5.0, "a stale command held within a few periods: {}", outcome.short());
}

/// The deployment the README describes, end to end: the leader's, the follower's and the
/// field store's sites each behind its own router, opened from the shipped mutual-TLS
/// configs with their access control as shipped, the surgeon's and the store's sites
/// across emulated 50 ms WAN links; the follower fetches its field from the store over
/// them. Judged like every other session, and the link must never drop out (at no loss,
/// the plain TCP sessions never do).
pub(super) fn the_shipped_mtls_topology_carries_a_guided_session_and_the_field_across_the_wan() {
    let scenario = Scenario {
        topology: Topology::ShippedTls,
        delay_ms: 50.0,
        loss: 0.0,
        stale_timeout_ns: STALE_TIMEOUT_NS,
        partition: None,
    };
    let outcome = check(&scenario, 31);
    // zenoh 1.10.2's own TLS link stalled here for seconds at a time (the leader lost
    // the follower's state 3 times in one session, all of it in another); the patched
    // link in vendor/zenoh-link-tls does not.
    assert_eq!(outcome.leader["link_lost_events"], 0, "the TLS link carried the session: {}", outcome.short());
}

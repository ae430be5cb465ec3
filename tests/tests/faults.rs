//! Faults mid-session, with the sites deployed as in `wan.rs` (each site's processes
//! clients of their own router, the routers across the link emulator at 50 ms): the
//! leader killed and a new one started (a new leader session, S3), the follower's router
//! killed and brought back, and the field store killed followed by a follower restart.
//! Each time the arm holds, the follower's state
//! and log say why, nothing moves until the operator engages again, and the recording
//! reads back. Judged from the follower's own recording against the scan's exact
//! distance. Every wait is bounded.

use std::path::{Path, PathBuf};
use std::sync::mpsc::Receiver;
use std::time::{Duration, Instant};

use follower_analysis::audit::{audit, SessionAudit};
use guidance::Tool;
use link_emulator::LinkProfile;
use proto::messages::{FollowerState, HoldReason, LeaderCommand, Mode};
use tests::follower_fixture::*;
use tests::leader_fixture::{leader_config, through_the_lips, write_leader_config};
use tests::sites::TwoSites;
use tests::{binary, session_connecting_to, Process};
use zenoh::Wait;

const STALE_TIMEOUT_NS: u64 = 250_000_000;
const D_SAFE_M: f64 = 0.005;

fn start_sites() -> TwoSites {
    TwoSites::start(LinkProfile { delay_ms: 50.0, jitter_ms: 5.0, ..Default::default() }, 7).unwrap()
}

/// A follower config whose field is fetched from the store (`fetch`) or read from the
/// fixture's folder.
fn follower_config(dir: &Path, router: &str, fetch: bool) -> PathBuf {
    let mut config = tests::follower_fixture::follower_config(router);
    config.guidance.d_safe_m = D_SAFE_M;
    if fetch {
        config = fetched_from_store(config, "fetched", 3.0);
    }
    write_follower_config(dir, &config)
}

fn start_follower(config: &Path) -> Process {
    Process::start_logged(&binary("follower-site").unwrap(), &["run", "--config", config.to_str().unwrap()]).unwrap()
}

fn start_leader(dir: &Path, router: &str) -> Process {
    let scripted = through_the_lips(9, vec![[0.0, -0.1, 0.025]]);
    let config = write_leader_config(dir, &leader_config(router, scripted, 0.5));
    let args = ["run", "--config", config.to_str().unwrap(), "--device", "scripted", "--duration-s", "40"];
    Process::start(&binary("leader-site").unwrap(), &args).unwrap()
}

/// Waits up to `within` for a state satisfying `done`.
fn wait_for_state(states: &Receiver<FollowerState>, within: Duration, what: &str, done: impl Fn(&Mode) -> bool) {
    let deadline = Instant::now() + within;
    let mut last = None;
    while Instant::now() < deadline {
        if let Ok(s) = states.recv_timeout(Duration::from_millis(100)) {
            if done(&s.mode) {
                return;
            }
            last = Some(s.mode);
        }
    }
    panic!("{what}: not within {within:?}; last mode {last:?}");
}

/// Discards the states already queued and returns the newest of them.
fn drain(states: &Receiver<FollowerState>) -> Option<FollowerState> {
    states.try_iter().last()
}

fn following(mode: &Mode) -> bool {
    matches!(mode, Mode::Engaged | Mode::Guided { .. })
}

fn stale(mode: &Mode) -> bool {
    *mode == Mode::Hold { reason: HoldReason::StaleCommands }
}

/// Stops the follower with SIGTERM, then audits its recording (the path its log gave).
fn finish(follower: Process, learned: &LearnedPhantom) -> (SessionAudit, Vec<String>) {
    let status = follower.terminate(Duration::from_secs(10)).unwrap();
    assert!(
        status.success(),
        "the follower stops cleanly: {status:?}; {:?}",
        follower.log_lines().iter().rev().take(8).collect::<Vec<_>>()
    );
    let log = follower.log_lines();
    (audit_recording(&log, learned), log)
}

fn audit_recording(log: &[String], learned: &LearnedPhantom) -> SessionAudit {
    let line =
        log.iter().find(|l| l.contains("recording") && l.contains("path=")).expect("the log names the recording");
    let path = line.split("path=").nth(1).unwrap().split_whitespace().next().unwrap();
    let (cycles, _) = follower_site::recording::read_cycles(&std::fs::read(path).unwrap()).unwrap();
    assert!(!cycles.is_empty());
    assert!(cycles.iter().enumerate().all(|(i, c)| c.cycle == i as u64 + 1), "every cycle, in order");
    let tool = Tool::stick(TOOL.0, TOOL.1, TOOL.2).unwrap();
    let audit = audit(&cycles, learned.truth, &tool, &registration(), STALE_TIMEOUT_NS);
    assert_eq!(audit.penetrating_cycles, 0, "{audit:?}");
    assert!(audit.min_clearance_m >= D_SAFE_M - learned.epsilon_m, "{:?}", audit.min_clearance_m);
    assert!(audit.unsafe_motion.is_empty(), "{:?}", audit.unsafe_motion);
    audit
}

/// The leader killed: the arm holds and says why, nothing engages it again; then a
/// restarted leader (a new session, counting from 1 again, S3) is taken once the dead
/// one's commands went stale, engages and drives the arm, and a late command of the
/// dead session is refused and moves nothing.
pub(super) fn killing_the_leader_mid_session_holds_the_arm_and_a_restarted_leader_takes_over() {
    let dir = tempfile::tempdir().unwrap();
    let learned = signed_learned_field(dir.path());
    let sites = start_sites();
    let follower = start_follower(&follower_config(dir.path(), &sites.follower_router_at, false));
    let watcher = session_connecting_to(&sites.follower_router_at).unwrap();
    let (_sub, states) = subscribe_states(&watcher);
    // The commands as the follower's site receives them, to send one of the dead
    // session's again later.
    let (command_tx, commands) = std::sync::mpsc::channel();
    let _commands_sub = watcher
        .declare_subscriber(proto::keys::command("ur5e-1").unwrap())
        .callback(move |s| {
            if let Ok(c) = proto::decode::<LeaderCommand>(&s.payload().to_bytes()) {
                let _ = command_tx.send(c);
            }
        })
        .wait()
        .unwrap();
    let leader = start_leader(dir.path(), &sites.leader_router_at);
    let first = wait_state_within(&states, Duration::from_secs(20), "the operator has the arm", |s| following(&s.mode));
    let dead_session = first.last_applied_session.expect("a command was applied");
    std::thread::sleep(Duration::from_secs(1));

    leader.kill();
    wait_for_state(&states, Duration::from_secs(3), "the follower holds on stale commands", stale);
    // Nothing engages it again: it keeps holding.
    std::thread::sleep(Duration::from_secs(1));
    let held: Vec<FollowerState> = std::iter::from_fn(|| states.try_recv().ok()).collect();
    assert!(!held.is_empty() && held.iter().all(|s| !following(&s.mode)), "{:?}", held.last());
    let held_at = held.last().unwrap().actual.position;
    let dead_command = std::iter::from_fn(|| commands.try_recv().ok())
        .filter(|c| c.session == dead_session)
        .last()
        .expect("the dead session's commands were seen");

    let restarted = start_leader(dir.path(), &sites.leader_router_at);
    let taken = wait_state_within(&states, Duration::from_secs(20), "the restarted leader has the arm", |s| {
        following(&s.mode) && s.last_applied_session.is_some_and(|session| session != dead_session)
    });
    let new_session = taken.last_applied_session.unwrap();
    let moved = wait_state_within(&states, Duration::from_secs(10), "the restarted leader moves the arm", |s| {
        let d = s.actual.position;
        following(&s.mode)
            && ((d.x - held_at.x).powi(2) + (d.y - held_at.y).powi(2) + (d.z - held_at.z).powi(2)).sqrt() > 0.002
    });
    let refused_before = moved.counters.commands_other_session;
    // A late command of the dead session, newer than any it sent: refused (retired).
    let late =
        LeaderCommand { seq: dead_command.seq + 1_000_000, stamp_ns: proto::validate::wall_clock_ns(), ..dead_command };
    watcher.put(proto::keys::command("ur5e-1").unwrap(), proto::encode(&late).unwrap()).wait().unwrap();
    let after = wait_state_within(&states, Duration::from_secs(3), "the dead session's command is refused", |s| {
        s.counters.commands_other_session > refused_before
    });
    assert_eq!(after.last_applied_session, Some(new_session), "the restarted leader keeps the arm");
    restarted.kill();

    let (audit, log) = finish(follower, learned);
    assert!(audit.stale_holds >= 1 && audit.engagements >= 2, "{audit:?}");
    assert!(log.iter().any(|l| l.contains("StaleCommands")), "the log says why it holds");
}

pub(super) fn losing_the_follower_s_router_holds_the_arm_until_the_operator_engages_again() {
    let dir = tempfile::tempdir().unwrap();
    let learned = signed_learned_field(dir.path());
    let mut sites = start_sites();
    let follower = start_follower(&follower_config(dir.path(), &sites.follower_router_at, false));
    let _leader = start_leader(dir.path(), &sites.leader_router_at);
    let watcher = session_connecting_to(&sites.follower_router_at).unwrap();
    let (sub, states) = subscribe_states(&watcher);
    wait_for_state(&states, Duration::from_secs(20), "the operator has the arm", following);
    drop((sub, watcher));
    std::thread::sleep(Duration::from_secs(1));

    sites.kill_follower_router();
    std::thread::sleep(Duration::from_secs(2));
    sites.restart_follower_router().unwrap();
    // The scripted operator engages again by itself once its link is back.
    let watcher = session_connecting_to(&sites.follower_router_at).unwrap();
    let (_sub, states) = subscribe_states(&watcher);
    wait_for_state(&states, Duration::from_secs(20), "the operator has the arm again", following);

    let (audit, log) = finish(follower, learned);
    assert!(audit.stale_holds >= 1, "the lost router made the follower hold: {audit:?}");
    assert!(audit.engagements >= 2, "moving again took a new engage: {audit:?}");
    assert!(log.iter().any(|l| l.contains("StaleCommands")), "the log says why it held");
}

pub(super) fn a_follower_restarted_after_the_field_store_died_uses_its_verified_copy_and_holds_until_engaged() {
    let dir = tempfile::tempdir().unwrap();
    let learned = signed_learned_field(dir.path());
    let sites = start_sites();
    let store = Process::start(
        &binary("field-store").unwrap(),
        &[
            "serve",
            "--models",
            dir.path().join("field").to_str().unwrap(),
            "--mode",
            "client",
            "--connect",
            &sites.follower_router_at,
        ],
    )
    .unwrap();
    assert!(store.next_line(Duration::from_secs(20)).unwrap().contains("serving"));
    let config = follower_config(dir.path(), &sites.follower_router_at, true);
    let follower = start_follower(&config);
    let watcher = session_connecting_to(&sites.follower_router_at).unwrap();
    let (_sub, states) = subscribe_states(&watcher);
    let _leader = start_leader(dir.path(), &sites.leader_router_at);
    wait_for_state(&states, Duration::from_secs(20), "the operator has the arm", following);

    // The store goes; the session goes on, its field already verified.
    store.kill();
    std::thread::sleep(Duration::from_secs(1));
    drain(&states);
    let still =
        wait_state_within(&states, Duration::from_secs(3), "still following without the store", |s| following(&s.mode));

    // The follower host reboots mid-motion. The restarted follower is known by its
    // state numbers, which start again: a state queued before the kill must not pass
    // for the new process's (one did, and SIGTERM then reached a follower still
    // starting up, before its signal handler).
    follower.kill();
    std::thread::sleep(Duration::from_millis(300));
    let last_before_kill = drain(&states).map_or(still.seq, |s| s.seq);
    let first_log = follower.log_lines();
    audit_recording(&first_log, learned);
    let restarted = start_follower(&config);
    // Its first state (lower than the dead one's last) ends the dead one's stragglers.
    wait_state_within(&states, Duration::from_secs(20), "the restarted follower holds", |s| {
        s.seq < last_before_kill && !following(&s.mode)
    });
    wait_for_state(&states, Duration::from_secs(20), "the operator engages it again", following);
    let (audit, log) = finish(restarted, learned);
    assert!(
        log.iter().any(|l| l.contains("fetch failed; using the copy already in")),
        "the log says where the field came from"
    );
    assert!(log.iter().any(|l| l.contains("field verified")));
    assert!(audit.engagements >= 1, "{audit:?}");
}

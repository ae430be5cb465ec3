//! A new scan of the patient mid-session (issue 33, item 5), with the real processes,
//! each a client of the site's router: the field store serving, the follower fetching
//! its field from it, the scripted operator at the leader following newer versions.
//! While the operator works on version 1, `field-store build` makes, signs, publishes
//! and activates version 2 from the new scan; the store announces it; the follower
//! fetches and verifies it and its state names it as waiting (the leader's display
//! shows it); the operator releases; the follower switches while holding (S4: never
//! under a moving tool), and the operator engages again, on version 2, and goes on.
//! The chain is timed from the new scan's arrival; the figures print, and the timed
//! run on a head-size scan is `telefield demo --new-scan` (see the README).
//!
//! Every wait is bounded.

use std::time::{Duration, Instant};

use ct_volume::phantom::{head_phantom, PhantomSettings};
use leader_site::config::ScriptedSection;
use proto::messages::{FieldRef, FollowerState, HoldReason, Mode};
use tests::follower_fixture::*;
use tests::leader_fixture::{leader_config, write_leader_config};
use tests::{binary, field_store_ok, session_connecting_to, Process, Router};

/// A script long enough to be working when version 2 arrives, however long a loaded
/// machine takes to build it (4 s alone, 15 s beside three sessions), and to go on
/// after: 3 cm down the tool's axis, a long exploration, one push, and back up. The
/// test stops the leader once the arm has moved on version 2.
fn script() -> ScriptedSection {
    tests::leader_fixture::down_the_tool_axis(11, 3.0, 60.0, 3.0)
}

fn following(s: &FollowerState) -> bool {
    s.mode.is_following()
}

/// The session of both tests: the store serving version 1, the follower fetching it
/// (at `d_safe_m`), the scripted operator engaged on it, and a watcher of the states.
struct Session {
    dir: tempfile::TempDir,
    store: String,
    key: std::path::PathBuf,
    _router: Router,
    _server: Process,
    _follower: Process,
    leader: Process,
    _watcher: zenoh::Session,
    _sub: zenoh::pubsub::Subscriber<()>,
    states: std::sync::mpsc::Receiver<FollowerState>,
}

impl Session {
    fn start(d_safe_m: f64) -> Self {
        let dir = tempfile::tempdir().unwrap();
        signed_field(dir.path());
        let router = Router::start().unwrap();
        let endpoint = router.endpoint.clone();
        let store = dir.path().join("store").to_str().unwrap().to_owned();
        let (key, public) = (dir.path().join("keys/store-a.key"), dir.path().join("keys/store-a.pub"));
        let s = store.as_str();
        field_store_ok(&[
            "import",
            "--store",
            s,
            "--model",
            dir.path().join("field").to_str().unwrap(),
            "--trusted",
            public.to_str().unwrap(),
        ]);
        field_store_ok(&["activate", "--store", s, "--patient", "phantom", "--field", "airway", "--version", "1"]);
        let server = Process::start(
            &binary("field-store").unwrap(),
            &["serve", "--store", s, "--mode", "client", "--connect", &endpoint],
        )
        .unwrap();
        assert!(server.next_line(Duration::from_secs(20)).unwrap().contains("serving"));

        let mut follower = fetched_from_store(follower_config(&endpoint), "cache/airway-v1", 10.0);
        follower.guidance.d_safe_m = d_safe_m;
        let follower_toml = write_follower_config(dir.path(), &follower);
        let follower =
            Process::start(&binary("follower-site").unwrap(), &["run", "--config", follower_toml.to_str().unwrap()])
                .unwrap();
        let mut leader_settings = leader_config(&endpoint, script(), 1.0);
        leader_settings.field.follow_newer_versions = true;
        let leader_toml = write_leader_config(dir.path(), &leader_settings);
        let watcher = session_connecting_to(&endpoint).unwrap();
        let (sub, states) = subscribe_states(&watcher);
        let leader = Process::start(
            &binary("leader-site").unwrap(),
            &["run", "--config", leader_toml.to_str().unwrap(), "--device", "scripted"],
        )
        .unwrap();
        let engaged = wait_state_within(&states, Duration::from_secs(20), "the operator engages on version 1", |s| {
            following(s) && s.field.as_ref() == Some(&field_ref())
        });
        assert_eq!((engaged.field_waiting, engaged.field_refused), (None, None));
        Session {
            dir,
            store,
            key,
            _router: router,
            _server: server,
            _follower: follower,
            leader,
            _watcher: watcher,
            _sub: sub,
            states,
        }
    }

    /// The new scan arrives (the same head, scanned again with other noise, as a file)
    /// and `field-store build` makes, signs, publishes and activates version 2 from it;
    /// when it arrived, and how long that took.
    fn new_scan(&self) -> (Instant, Duration) {
        let arrived = Instant::now();
        let rescan = follower_analysis::study::pad_anterior(
            head_phantom(&PhantomSettings { seed: 2, ..PhantomSettings::small() }),
            0.06,
        )
        .unwrap();
        let scan_path = self.dir.path().join("rescan.nii.gz");
        ct_volume::nifti_io::write_nifti_i16(&scan_path, &rescan, "the phantom, scanned again").unwrap();
        let built = field_store_ok(&[
            "build",
            "--ct",
            scan_path.to_str().unwrap(),
            "--patient",
            "phantom",
            "--field",
            "airway",
            "--store",
            &self.store,
            "--key",
            self.key.to_str().unwrap(),
            "--model",
            "grid",
            "--activate",
            "--json",
        ]);
        let published = arrived.elapsed();
        let report: serde_json::Value = serde_json::from_str(built.lines().last().unwrap()).unwrap();
        assert_eq!(report["version"]["field"]["version"], 2, "{built}");
        (arrived, published)
    }
}

pub(super) fn a_new_scan_mid_session_is_built_verified_switched_in_a_hold_and_engaged_on() {
    // The new version's certified error is the grid's between the voxels (1.6 mm on the
    // phantom): a d_safe at which the session accepts it (S4: at most half of d_safe).
    let session = Session::start(0.004);
    let states = &session.states;
    let v1 = field_ref();
    let v2 = FieldRef { version: 2, ..field_ref() };
    let (arrived, published) = session.new_scan();

    // Every state from here on, in order, until the operator works on version 2.
    let mut seen = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(30);
    let (mut waiting_at, mut switched_at, mut engaged_at) = (None, None, None);
    while engaged_at.is_none() && Instant::now() < deadline {
        let Ok(s) = states.recv_timeout(Duration::from_millis(200)) else { continue };
        if waiting_at.is_none() && s.field_waiting.as_ref() == Some(&v2) {
            waiting_at = Some(arrived.elapsed());
        }
        if switched_at.is_none() && s.field.as_ref() == Some(&v2) {
            switched_at = Some(arrived.elapsed());
        }
        if following(&s) && s.field.as_ref() == Some(&v2) {
            engaged_at = Some(arrived.elapsed());
        }
        seen.push(s);
    }
    let Some(engaged_at) = engaged_at else {
        // What the follower went through, one line per change of mode or fields.
        let mut changes: Vec<String> = Vec::new();
        for s in &seen {
            let line = format!("{:?} field {:?} waiting {:?}", s.mode, s.field, s.field_waiting);
            if changes.last() != Some(&line) {
                changes.push(line);
            }
        }
        panic!("the operator never engaged again on version 2 within 30 s of its publication:\n{}", changes.join("\n"));
    };
    let (waiting_at, switched_at) = (waiting_at.expect("version 2 shown as waiting"), switched_at.unwrap());
    println!(
        "new scan: built and published as version 2 {:.1} s after it arrived, verified and waiting at {:.1} s, switched at {:.1} s, engaged on at {:.1} s",
        published.as_secs_f64(),
        waiting_at.as_secs_f64(),
        switched_at.as_secs_f64(),
        engaged_at.as_secs_f64()
    );
    // S4: while version 2 waited the follower kept version 1, and it switched holding.
    assert!(seen.iter().all(|s| s.field.as_ref() == Some(&v1) || s.field.as_ref() == Some(&v2)));
    let first_v2 = seen.iter().position(|s| s.field.as_ref() == Some(&v2)).unwrap();
    assert!(
        seen[..first_v2].iter().any(|s| s.field_waiting.as_ref() == Some(&v2) && s.field.as_ref() == Some(&v1)),
        "version 2 was named waiting beside version 1 before the switch"
    );
    assert_eq!(seen[first_v2].mode, Mode::Hold { reason: HoldReason::FieldSwitch }, "switched while holding");
    assert!(seen[first_v2..].iter().all(|s| s.field.as_ref() == Some(&v2) && s.field_waiting.is_none()));

    // The operator goes on with version 2, exploring around the route's end.
    let at_reengage = seen.last().unwrap().actual.position;
    let moved = wait_state_within(states, Duration::from_secs(30), "the arm moves on version 2", |s| {
        let p = s.actual.position;
        following(s)
            && s.field.as_ref() == Some(&v2)
            && ((p.x - at_reengage.x).powi(2) + (p.y - at_reengage.y).powi(2) + (p.z - at_reengage.z).powi(2)).sqrt()
                > 0.002
    });
    assert_eq!(moved.field, Some(v2));
    let status = session.leader.terminate(Duration::from_secs(10)).expect("the leader stops when asked");
    assert!(status.success(), "leader exited with {status}");
}

/// A new scan whose field this session cannot use (its certified error, 1.6 mm, is more
/// than S4 allows at d_safe 2.5 mm): the follower fetches it, refuses it, says so in
/// its state (the operator's display shows it) and goes on with version 1, never
/// holding for it.
pub(super) fn a_new_scan_the_follower_refuses_is_shown_to_the_operator_and_the_session_goes_on() {
    let session = Session::start(0.0025);
    let states = &session.states;
    let (v1, v2) = (field_ref(), FieldRef { version: 2, ..field_ref() });
    let (arrived, _) = session.new_scan();
    let refused = wait_state_within(states, Duration::from_secs(30), "the follower says it refused version 2", |s| {
        s.field_refused.as_ref().is_some_and(|r| r.field == v2)
    });
    let reason = &refused.field_refused.as_ref().unwrap().reason;
    assert!(reason.contains("certified"), "{reason}");
    println!("new scan refused {:.1} s after it arrived: {reason}", arrived.elapsed().as_secs_f64());
    assert_eq!((refused.field.as_ref(), refused.field_waiting.as_ref()), (Some(&v1), None));
    // The session goes on with version 1: the arm still follows, and no hold switches.
    let at = refused.actual.position;
    let moved = wait_state_within(states, Duration::from_secs(20), "the arm moves on, on version 1", |s| {
        let p = s.actual.position;
        assert_ne!(s.mode, Mode::Hold { reason: HoldReason::FieldSwitch }, "no switch to a refused field");
        following(s) && ((p.x - at.x).powi(2) + (p.y - at.y).powi(2) + (p.z - at.z).powi(2)).sqrt() > 0.002
    });
    assert_eq!(moved.field, Some(v1));
    assert_eq!(moved.field_refused.map(|r| r.field), Some(v2), "the refusal stays shown");
    let status = session.leader.terminate(Duration::from_secs(10)).expect("the leader stops when asked");
    assert!(status.success(), "leader exited with {status}");
}

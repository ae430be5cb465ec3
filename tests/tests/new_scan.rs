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

pub(super) fn a_new_scan_mid_session_is_built_verified_switched_in_a_hold_and_engaged_on() {
    let dir = tempfile::tempdir().unwrap();
    signed_field(dir.path());
    let router = Router::start().unwrap();
    let endpoint = router.endpoint.clone();
    let store = dir.path().join("store");
    let (s, key, public) =
        (store.to_str().unwrap(), dir.path().join("keys/store-a.key"), dir.path().join("keys/store-a.pub"));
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
    // The new version's certified error is the grid's between the voxels (1.6 mm on the
    // phantom): a d_safe at which the session accepts it (S4: at most half of d_safe).
    follower.guidance.d_safe_m = 0.004;
    let follower_toml = write_follower_config(dir.path(), &follower);
    let _follower =
        Process::start(&binary("follower-site").unwrap(), &["run", "--config", follower_toml.to_str().unwrap()])
            .unwrap();
    let mut leader_settings = leader_config(&endpoint, script(), 1.0);
    leader_settings.field.follow_newer_versions = true;
    let leader_toml = write_leader_config(dir.path(), &leader_settings);
    let watcher = session_connecting_to(&endpoint).unwrap();
    let (_sub, states) = subscribe_states(&watcher);
    let leader = Process::start(
        &binary("leader-site").unwrap(),
        &["run", "--config", leader_toml.to_str().unwrap(), "--device", "scripted"],
    )
    .unwrap();
    let v1 = field_ref();
    let v2 = FieldRef { version: 2, ..field_ref() };
    let engaged = wait_state_within(&states, Duration::from_secs(20), "the operator engages on version 1", |s| {
        following(s) && s.field.as_ref() == Some(&v1)
    });
    assert_eq!(engaged.field_waiting, None);

    // The new scan arrives: the same head, scanned again (other noise), as a file.
    let arrived = Instant::now();
    let rescan = follower_analysis::study::pad_anterior(
        head_phantom(&PhantomSettings { seed: 2, ..PhantomSettings::small() }),
        0.06,
    )
    .unwrap();
    let scan_path = dir.path().join("rescan.nii.gz");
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
        s,
        "--key",
        key.to_str().unwrap(),
        "--model",
        "grid",
        "--activate",
        "--json",
    ]);
    let published = arrived.elapsed();
    let report: serde_json::Value = serde_json::from_str(built.lines().last().unwrap()).unwrap();
    assert_eq!(report["version"]["field"]["version"], 2, "{built}");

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
    let moved = wait_state_within(&states, Duration::from_secs(30), "the arm moves on version 2", |s| {
        let p = s.actual.position;
        following(s)
            && s.field.as_ref() == Some(&v2)
            && ((p.x - at_reengage.x).powi(2) + (p.y - at_reengage.y).powi(2) + (p.z - at_reengage.z).powi(2)).sqrt()
                > 0.002
    });
    assert_eq!(moved.field, Some(v2));
    let status = leader.terminate(Duration::from_secs(10)).expect("the leader stops when asked");
    assert!(status.success(), "leader exited with {status}");
}

//! tests's integration tests, one executable (each file a module, so the crate and
//! its dependencies are linked once), run by libtest-mimic rather than libtest so that
//! this executable sets its own concurrency and order.
//!
//! Why: nearly every test here is a real-time session (routers, the link emulator, a
//! leader and a follower at 1 kHz) that keeps about a third of a core busy and spends
//! the rest of its 10 to 45 s waiting on the emulated WAN and the operator's script.
//! libtest runs as many at once as there are cores (two on CI's machines) and in name
//! order, which put the four 40 s WAN matrices last: 150 s for what fits in about 80.
//! Here [`TESTS_AT_ONCE`] run side by side, longest first. `--test-threads N` (or
//! `RUST_TEST_THREADS`) still decides when given; filters, `--list`, `--exact` and
//! `--ignored` behave as libtest's. Output is not captured: the sessions' one-line
//! summaries print as they end, each naming its scenario.
//!
//! A test is a `pub(super) fn` in its module, listed below; one not listed is dead code,
//! which clippy (`-D warnings`) refuses, so none is silently left out.
//!
//! Every test is bounded in time: one that runs past [`TEST_TIME_LIMIT`] is hung (a
//! zenoh close that never returns, a child that never exits), and the run stops there,
//! naming it, after killing every child process the tests started, so nothing is left
//! running behind a failed run.

mod closed_loop;
mod deploy;
mod faults;
mod field_store_mirror;
mod field_store_serve;
mod follower_service;
mod leader_service;
mod monitor;
mod new_scan;
mod security;
mod viewer;
mod wan;

use std::process::ExitCode;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use libtest_mimic::{Arguments, Trial};

/// Sessions side by side: four keep about 1.3 of CI's two cores busy, so the 1 kHz loops
/// are judged on the network they see rather than on a starved machine.
const TESTS_AT_ONCE: usize = 4;

/// The longest test takes under a minute alone on CI's machine kind; five is a hang.
const TEST_TIME_LIMIT: Duration = Duration::from_secs(300);

/// Seconds the time keeper watches at most: longer than every test in a row.
const RUN_TIME_LIMIT_S: u64 = 3600;

/// The tests running now, with when each started.
static RUNNING: Mutex<Vec<(&'static str, Instant)>> = Mutex::new(Vec::new());

fn running() -> std::sync::MutexGuard<'static, Vec<(&'static str, Instant)>> {
    RUNNING.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Runs one test, listed in [`RUNNING`] while it runs (a panic unlists it too).
fn timed(name: &'static str, test: fn()) {
    struct Listed(&'static str);
    impl Drop for Listed {
        fn drop(&mut self) {
            running().retain(|(name, _)| *name != self.0);
        }
    }
    running().push((name, Instant::now()));
    let _listed = Listed(name);
    test();
}

/// Once a second, whether a test has run past [`TEST_TIME_LIMIT`]; if one has, kills
/// every child the tests started and ends the run with a failure naming it.
fn keep_time() {
    for _ in 0..RUN_TIME_LIMIT_S {
        std::thread::sleep(Duration::from_secs(1));
        let hung: Vec<&str> = running()
            .iter()
            .filter(|(_, started)| started.elapsed() > TEST_TIME_LIMIT)
            .map(|(name, _)| *name)
            .collect();
        if !hung.is_empty() {
            eprintln!("error: {hung:?} ran past {TEST_TIME_LIMIT:?}, hung; killing the tests' processes and stopping");
            tests::kill_every_child();
            std::process::exit(101);
        }
    }
    eprintln!("error: the tests ran past {RUN_TIME_LIMIT_S} s; killing their processes and stopping");
    tests::kill_every_child();
    std::process::exit(101);
}

/// `module::test` trials, named as libtest names them.
macro_rules! trials {
    ($($module:ident :: $test:ident),* $(,)?) => {
        vec![$(Trial::test(concat!(stringify!($module), "::", stringify!($test)), || {
            timed(concat!(stringify!($module), "::", stringify!($test)), $module::$test);
            Ok(())
        })),*]
    };
}

fn main() -> ExitCode {
    let mut args = Arguments::from_args();
    if args.test_threads.is_none() {
        let from_env = std::env::var("RUST_TEST_THREADS").ok().and_then(|n| n.parse().ok());
        args.test_threads = Some(from_env.unwrap_or(TESTS_AT_ONCE));
    }
    // Longest first (seconds each, one at a time on CI's machine kind), so that no long
    // session starts when the others are done.
    let trials = trials![
        wan::wan_300_ms_at_0_5_and_20_percent_loss_stays_safe, // 46
        wan::wan_150_ms_at_0_5_and_20_percent_loss_stays_safe, // 41
        wan::wan_50_ms_at_0_5_and_20_percent_loss_stays_safe,  // 37
        wan::wan_0_ms_at_0_5_and_20_percent_loss_stays_safe,   // 36
        new_scan::a_new_scan_mid_session_is_built_verified_switched_in_a_hold_and_engaged_on, // 25
        new_scan::a_new_scan_the_follower_refuses_is_shown_to_the_operator_and_the_session_goes_on, // ~15
        leader_service::the_scripted_operator_drives_the_follower_through_a_router_and_its_recording_replays, // 18
        faults::killing_the_leader_mid_session_holds_the_arm_and_a_restarted_leader_takes_over, // 16
        faults::a_follower_restarted_after_the_field_store_died_uses_its_verified_copy_and_holds_until_engaged, // 15
        wan::a_2_s_partition_mid_session_holds_the_arm_until_the_operator_engages_again, // 13
        wan::the_shipped_mtls_topology_carries_a_guided_session_and_the_field_across_the_wan, // 12
        wan::a_session_at_the_shipped_50_ms_watchdog_stays_safe_and_makes_progress, // 10
        security::each_identity_does_exactly_what_the_shipped_acl_allows_and_the_others_cannot_get_in, // 10
        leader_service::the_leader_outlives_its_router_and_resumes_when_it_returns, // 10
        leader_service::a_follower_lost_mid_session_holds_when_restarted_until_the_operator_engages_again, // 9
        faults::losing_the_follower_s_router_holds_the_arm_until_the_operator_engages_again, // 7
        closed_loop::s8_guided_by_a_learned_field_the_stick_keeps_d_safe_where_unguided_it_enters_tissue, // 5
        viewer::the_surgeon_s_live_view_shows_the_session_as_it_arrives_through_the_link, // 5
        viewer::the_live_view_and_the_recording_decode_with_foxglove_s_own_client_and_the_official_mcap_reader, // 5
        follower_service::s1_s2_s4_the_service_engages_follows_holds_on_silence_and_its_killed_recording_replays, // 3
        security::mirrored_stores_pull_each_others_versions_through_the_shipped_acl_and_a_store_without_a_policy_pulls_nothing, // 3
        field_store_mirror::two_mirrored_stores_converge_without_sharing_a_number_and_a_taken_slot_is_a_conflict, // 3
        follower_service::the_service_drives_the_simulated_ur5e_over_rtde, // 3
        follower_service::s4_the_follower_fetches_its_field_from_the_store_switches_versions_in_hold_and_outlives_the_store, // 2
        field_store_serve::a_served_store_announces_and_serves_versions_added_and_activated_while_it_runs, // 2
        follower_service::s4_a_tampered_field_is_refused_and_the_follower_stays_in_hold, // 1
        follower_service::the_service_stops_when_its_shutdown_flag_is_set_and_returns_its_summary, // 1
        monitor::follower_monitor_prints_valid_commands_and_names_invalid_fields, // 1
        deploy::every_file_in_deploy_loads_and_passes_its_sites_validation, // 1
    ];
    std::thread::spawn(keep_time);
    libtest_mimic::run(&args, trials).exit_code()
}

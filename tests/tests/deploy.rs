//! Every file in `deploy/` is what it claims to be: the site configs load and pass the
//! sites' own validation, the router configs load as zenoh's, each systemd unit starts a
//! workspace binary with options it takes and configs that are shipped, and the
//! URScript is the one the driver expects. A file no check claims fails the test, so a
//! new one cannot ship unchecked.

use std::path::{Path, PathBuf};
use std::process::Command;

use tests::binary;

fn deploy_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../deploy")
}

fn files_below(dir: &Path) -> Vec<PathBuf> {
    let mut found = Vec::new();
    let mut pending = vec![dir.to_owned()];
    while let Some(folder) = pending.pop() {
        for entry in std::fs::read_dir(&folder).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                pending.push(path);
            } else {
                found.push(path);
            }
        }
    }
    found.sort();
    found
}

/// A unit's `ExecStart`: the workspace binary it runs (by file name) and its arguments.
fn exec_start(unit: &Path) -> (String, Vec<String>) {
    let text = std::fs::read_to_string(unit).unwrap();
    let line =
        text.lines().find_map(|l| l.strip_prefix("ExecStart=")).unwrap_or_else(|| panic!("{unit:?}: no ExecStart"));
    let mut words = line.split_whitespace().map(str::to_owned);
    let program = words.next().unwrap();
    let name = Path::new(&program).file_name().unwrap().to_string_lossy().into_owned();
    (name, words.collect())
}

fn check_unit(unit: &Path, shipped: &[PathBuf]) {
    let (name, args) = exec_start(unit);
    // clap refuses an option the binary does not take before it would print the help.
    let help = Command::new(binary(&name).unwrap_or_else(|e| panic!("{unit:?} runs {name}: {e}")))
        .args(&args)
        .arg("--help")
        .output()
        .unwrap();
    assert!(help.status.success(), "{unit:?}: {name} {args:?}: {}", String::from_utf8_lossy(&help.stderr));
    // The configs it reads are installed from deploy/ (a router's from one of the
    // sites' `*-router.json5`).
    for pair in args.windows(2).filter(|w| w[0] == "--config" || w[0] == "--zenoh-config") {
        let installed = Path::new(&pair[1]).file_name().unwrap().to_string_lossy().into_owned();
        assert!(
            shipped.iter().any(|f| f.file_name().unwrap().to_string_lossy().ends_with(&installed)),
            "{unit:?} reads {} but deploy/ ships no {installed}",
            pair[1]
        );
    }
}

/// The Foxglove layout: a layout (panels by id, the root one named), and every topic a
/// panel reads is one the follower shows.
fn check_layout(file: &Path) {
    let layout: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(file).unwrap()).unwrap();
    let panels = layout["configById"].as_object().expect("configById: the panels");
    let root = layout["layout"].as_str().expect("the root panel");
    assert!(panels.contains_key(root), "the root panel {root} is not configured");
    let text = layout.to_string();
    let mut read = Vec::new();
    for (at, _) in text.match_indices("\"/") {
        let rest = &text[at + 1..];
        let topic = rest.split(['"', '.', '[']).next().unwrap();
        read.push(topic.to_owned());
    }
    assert!(!read.is_empty(), "the layout reads no topic");
    for topic in &read {
        assert!(
            follower_site::recording::TOPICS.contains(&topic.as_str()),
            "the layout reads {topic}, which nothing shows"
        );
    }
    for shown in ["/follower/airway", "/follower/arm", "/follower/tool", "/follower/cycle", "/follower/state"] {
        assert!(read.iter().any(|t| t == shown), "the layout does not show {shown}");
    }
}

pub(super) fn every_file_in_deploy_loads_and_passes_its_sites_validation() {
    let deploy = deploy_dir();
    let files = files_below(&deploy);
    let mut checked = Vec::new();
    for file in &files {
        let relative = file.strip_prefix(&deploy).unwrap().to_string_lossy().into_owned();
        if relative.starts_with("foxglove/node_modules/") {
            // The viewer checks' packages, installed by `npm ci` from the lock file.
            continue;
        }
        let extension = file.extension().map(|e| e.to_string_lossy().into_owned()).unwrap_or_default();
        match (relative.as_str(), extension.as_str()) {
            ("follower.toml", _) => {
                follower_site::config::LoadedConfig::read(file).unwrap_or_else(|e| panic!("{e}"));
            }
            ("leader.toml", _) => {
                leader_site::config::LoadedConfig::read(file).unwrap_or_else(|e| panic!("{e}"));
            }
            ("link-emulator.toml", _) => {
                link_emulator::config::EmulatorConfig::load(file).unwrap_or_else(|e| panic!("{relative}: {e:#}"));
            }
            (_, "json5") => {
                let args = proto::net::ZenohArgs { config: Some(file.clone()), ..Default::default() };
                args.zenoh_config().unwrap_or_else(|e| panic!("{relative}: {e}"));
            }
            (_, "service") => check_unit(file, &files),
            ("telefield.urscript", _) => {
                let script = std::fs::read_to_string(file).unwrap();
                assert!(script.contains("def telefield"), "{relative} defines no telefield program");
            }
            ("foxglove/layout.json", _) => check_layout(file),
            ("foxglove/package.json" | "foxglove/package-lock.json", _) => {
                let text = std::fs::read_to_string(file).unwrap();
                serde_json::from_str::<serde_json::Value>(&text).unwrap_or_else(|e| panic!("{relative}: {e}"));
            }
            // Documentation, the ur_rtde and report checks CI runs itself, and the viewer test's
            // checkers (tests/tests/viewer.rs runs them).
            (
                "README.md"
                | "check-ur-rtde.sh"
                | "check-report.sh"
                | "foxglove/read_recording.py"
                | "foxglove/check-live-view.mjs"
                | "foxglove/snapshot-live-view.mjs"
                | "foxglove/live-client.mjs",
                _,
            ) => {}
            _ => panic!("deploy/{relative}: no check knows this file; add one to tests/tests/deploy.rs"),
        }
        checked.push(relative);
    }
    for expected in ["follower.toml", "leader.toml", "link-emulator.toml", "systemd/telefield-follower.service"] {
        assert!(checked.iter().any(|c| c == expected), "deploy/{expected} is missing");
    }
    println!("deploy: {} files checked", checked.len());
}

//! Support for the cross-process integration tests in `tests/tests/`: locating and
//! starting the workspace's real binaries, routers on the ports the system gives them,
//! and Zenoh sessions that connect only to what a test started.
//!
//! Map of the tests:
//! - `monitor.rs`: a command published over a real Zenoh session reaches a separate
//!   `follower-site monitor` process, which validates it exactly as the follower will.
//! - `follower_service.rs`: `follower-site run` driven by the test (S1, S2, S4, RTDE,
//!   recording, field fetch and switch).
//! - `leader_service.rs`: `leader-site run` with the scripted operator and a replay
//!   driving `follower-site run` through a Zenoh router, and surviving a follower lost
//!   and restarted mid-session.
//! - `wan.rs`: guided sessions between two sites across the link emulator (delay, loss,
//!   a partition, the shipped watchdog, and the shipped mutual-TLS topology with the
//!   field store at its own site), judged from the follower's recording.
//! - `faults.rs`: the leader, the follower's router or the field store killed mid-session.
//! - `field_store_serve.rs`, `field_store_mirror.rs`: serving, announcing and mirroring
//!   field versions between stores.
//! - `security.rs`: the shipped access control, identity by identity, with positive
//!   controls, and mirrored stores through it.
//! - `new_scan.rs`: a new scan mid-session, built, published, fetched, verified,
//!   switched in at a hold and engaged on, timed.
//! - `deploy.rs`: every file in `deploy/` loads and passes its site's validation; each
//!   systemd unit starts a workspace binary with options it takes.
//! - `viewer.rs`: what people look at, checked with tools nobody here wrote: the
//!   recording read by the official MCAP reader, the live view by Foxglove's own
//!   WebSocket client.
//! - `closed_loop.rs`: S8 in the follower's closed loop without processes (guided keeps
//!   `d_safe - epsilon`, unguided enters tissue), on the sessions' learned phantom.

pub mod follower_fixture;
pub mod leader_fixture;
pub mod sites;

use std::path::PathBuf;
use std::process::Command;

use anyhow::{bail, Context};
use zenoh::Wait;

/// Path of a workspace binary. `cargo test --workspace` builds every binary before the
/// tests run; when a test runs on its own (`cargo test -p tests`) and the binary is
/// missing, it is built here with the workspace's feature set.
pub fn binary(name: &str) -> anyhow::Result<PathBuf> {
    // Test executables live in `<target>/<profile>/deps/`; binaries one level up.
    let exe = std::env::current_exe()?;
    let profile_dir = exe.parent().and_then(|deps| deps.parent()).context("unexpected test executable location")?;
    let path = profile_dir.join(name);
    // `cargo test --workspace` builds the debug binaries before any test; benches build
    // only themselves, so a release binary may be stale and is always brought up to date.
    let release = profile_dir.file_name().is_some_and(|n| n == "release");
    if path.exists() && !release {
        return Ok(path);
    }
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let mut build = Command::new(cargo);
    build.args(["build", "--quiet", "--workspace", "--bins"]);
    if release {
        build.arg("--release");
    }
    let status = build
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .status()
        .with_context(|| format!("cannot run cargo to build {name}"))?;
    if !status.success() || !path.exists() {
        bail!("building {name} failed ({status})");
    }
    Ok(path)
}

/// A checking tool that `.ci/run` installs and names in the environment variable `var`
/// (a path). Missing: under `CI=true` a failure, elsewhere `None` and the test says it
/// skipped, so a developer without the tool still runs the rest.
pub fn external_tool(var: &str, what: &str) -> Option<PathBuf> {
    match std::env::var_os(var).map(PathBuf::from) {
        Some(path) if path.exists() => Some(path),
        found => {
            let why = match found {
                Some(path) => format!("{var}={} does not exist", path.display()),
                None => format!("{var} is not set"),
            };
            assert!(std::env::var_os("CI").is_none(), "{what} is needed under CI: {why} (.ci/run sets it up)");
            eprintln!("skipped: {what} is missing ({why}; .ci/run sets it up)");
            None
        }
    }
}

/// Runs `program args` and returns its stdout, failing with its output on a non-zero
/// exit.
pub fn run_checker(program: &std::path::Path, args: &[&std::ffi::OsStr]) -> String {
    let out =
        Command::new(program).args(args).output().unwrap_or_else(|e| panic!("cannot run {}: {e}", program.display()));
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{} failed ({}):\n{stdout}{}",
        program.display(),
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

/// A Zenoh peer session that connects to `endpoint` and nothing else.
pub fn session_connecting_to(endpoint: &str) -> anyhow::Result<zenoh::Session> {
    let args = proto::net::ZenohArgs {
        connect: vec![endpoint.to_owned()],
        mode: Some(proto::net::ZenohMode::Peer),
        ..Default::default()
    };
    let config = args.zenoh_config()?;
    zenoh::open(config).wait().map_err(|e| anyhow::anyhow!("cannot open session: {e}"))
}

/// A child process whose stdout lines arrive on a channel, killed when dropped: every
/// site a test starts is one (`site_common::process`, which the demo's sites share).
pub use site_common::process::{kill_every_child, SiteProcess as Process};

/// A Zenoh router in this process on a loopback TCP port the system gave it (site
/// processes connect to it as clients, as at a hospital site). Closed when dropped.
pub struct Router {
    session: Option<zenoh::Session>,
    /// Where its clients connect, `tcp/127.0.0.1:PORT`.
    pub endpoint: String,
}

impl Router {
    /// Listens on port 0 and reads back the port it was given: no port is chosen
    /// before it is bound, so none can be taken in between.
    pub fn start() -> anyhow::Result<Self> {
        let listen = proto::net::ZenohArgs { listen: vec!["tcp/127.0.0.1:0".into()], ..Default::default() };
        let router = sites::SiteRouter::open(&listen)?;
        Ok(Self { session: Some(router.session), endpoint: router.local })
    }

    /// Closes it, as if its host went down; its clients lose their link.
    pub fn stop(&mut self) {
        if let Some(session) = self.session.take() {
            let _ = session.close().wait();
        }
    }

    /// Opens it again on the same endpoint, for up to 10 s while the port is released.
    pub fn restart(&mut self) -> anyhow::Result<()> {
        let args = proto::net::ZenohArgs { listen: vec![self.endpoint.clone()], ..Default::default() };
        self.session = Some(site_router::reopen(&args, std::time::Duration::from_secs(10))?);
        Ok(())
    }
}

/// Runs the workspace's `field-store` with `args` and returns what it did.
pub fn field_store(args: &[&str]) -> std::process::Output {
    Command::new(binary("field-store").expect("the field-store binary")).args(args).output().expect("field-store runs")
}

/// Runs `field-store` with `args`, which must succeed, and returns its stdout.
pub fn field_store_ok(args: &[&str]) -> String {
    let out = field_store(args);
    assert!(out.status.success(), "field-store {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

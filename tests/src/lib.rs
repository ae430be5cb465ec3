//! Support for the cross-process integration tests in `tests/tests/`: locating and
//! starting the workspace's real binaries, picking free loopback ports, and opening
//! Zenoh sessions that connect only to what a test started.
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
//! - `closed_loop.rs`: S8 in the follower's closed loop without processes (guided keeps
//!   `d_safe - epsilon`, unguided enters tissue), on the sessions' learned phantom.

pub mod follower_fixture;
pub mod leader_fixture;
pub mod sites;

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::{mpsc, Mutex};
use std::time::Duration;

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

/// A loopback port free for TCP and UDP (see [`proto::net::free_loopback_port`]).
pub fn free_port() -> u16 {
    proto::net::free_loopback_port().expect("a free loopback port")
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

/// The ids of the children [`Process`] started and has not reaped yet, so that a
/// harness giving up on a hung test can kill them before it exits (no `Drop` runs then,
/// and an orphaned follower would keep its ports and the harness's pipes).
static LIVE_CHILDREN: Mutex<Vec<u32>> = Mutex::new(Vec::new());

fn live_children() -> std::sync::MutexGuard<'static, Vec<u32>> {
    LIVE_CHILDREN.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Kills (SIGKILL) every child a [`Process`] started that is still running: for a
/// harness about to exit on a time limit.
pub fn kill_every_child() {
    for pid in std::mem::take(&mut *live_children()) {
        let _ = Command::new("kill").args(["-KILL", &pid.to_string()]).status();
    }
}

/// A child process whose stdout lines arrive on a channel; killed when dropped.
pub struct Process {
    child: Child,
    lines: mpsc::Receiver<String>,
    /// Its stderr (the log) line by line, when started with [`Process::start_logged`].
    log: Option<mpsc::Receiver<String>>,
}

impl Process {
    /// Starts `binary` with `args`, capturing stdout line by line.
    pub fn start(binary: &std::path::Path, args: &[&str]) -> anyhow::Result<Self> {
        Self::spawn(binary, args, false)
    }

    /// [`Process::start`], also keeping its log (stderr, plain text off a terminal) to
    /// read with [`Process::log_lines`]; each line is still echoed to the test's stderr.
    pub fn start_logged(binary: &std::path::Path, args: &[&str]) -> anyhow::Result<Self> {
        Self::spawn(binary, args, true)
    }

    fn spawn(binary: &std::path::Path, args: &[&str], keep_log: bool) -> anyhow::Result<Self> {
        let mut child = Command::new(binary)
            .args(args)
            .stdout(Stdio::piped())
            .stderr(if keep_log { Stdio::piped() } else { Stdio::inherit() })
            .spawn()
            .with_context(|| format!("cannot start {}", binary.display()))?;
        live_children().push(child.id());
        let stdout = child.stdout.take().context("no stdout")?;
        let log = child.stderr.take().map(|stderr| line_channel(stderr, true));
        Ok(Self { child, lines: line_channel(stdout, false), log })
    }

    /// Every log line so far (empty unless started with [`Process::start_logged`]).
    pub fn log_lines(&self) -> Vec<String> {
        let Some(log) = &self.log else { return Vec::new() };
        std::iter::from_fn(|| log.recv_timeout(Duration::from_millis(200)).ok()).take(1_000_000).collect()
    }

    /// Kills the process at once (SIGKILL), as a crash or a pulled plug would.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        self.reaped();
    }

    /// Forgets the child once it has been waited for: its id may be reused from now on.
    fn reaped(&self) {
        let pid = self.child.id();
        live_children().retain(|&live| live != pid);
    }

    /// The next stdout line, or an error after `timeout`.
    pub fn next_line(&self, timeout: Duration) -> anyhow::Result<String> {
        self.lines.recv_timeout(timeout).context("no output line in time")
    }

    /// Asks the process to stop (SIGTERM), as systemd would, and waits up to `timeout`.
    pub fn terminate(&mut self, timeout: Duration) -> anyhow::Result<std::process::ExitStatus> {
        let pid = self.child.id().to_string();
        let sent = Command::new("kill").args(["-TERM", &pid]).status()?;
        anyhow::ensure!(sent.success(), "kill -TERM {pid} failed");
        self.wait_exit(timeout)
    }

    /// Every stdout line so far, waiting at most `quiet` for each next one.
    pub fn drain_lines(&self, quiet: Duration) -> Vec<String> {
        std::iter::from_fn(|| self.lines.recv_timeout(quiet).ok()).take(100_000).collect()
    }

    /// Waits up to `timeout` for the process to exit by itself.
    pub fn wait_exit(&mut self, timeout: Duration) -> anyhow::Result<std::process::ExitStatus> {
        let deadline = std::time::Instant::now() + timeout;
        while std::time::Instant::now() < deadline {
            if let Some(status) = self.child.try_wait()? {
                self.reaped();
                return Ok(status);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        bail!("process did not exit within {timeout:?}")
    }
}

/// The lines of `stream` on a channel, read on a thread of their own.
fn line_channel(stream: impl std::io::Read + Send + 'static, echo: bool) -> mpsc::Receiver<String> {
    let (sender, lines) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stream).lines().map_while(Result::ok) {
            if echo {
                eprintln!("{line}");
            }
            if sender.send(line).is_err() {
                break;
            }
        }
    });
    lines
}

impl Drop for Process {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        self.reaped();
    }
}

/// A Zenoh router in this process, listening on `endpoint` (site processes connect to
/// it as clients, as at a hospital site). Closed when dropped.
pub fn router(endpoint: &str) -> anyhow::Result<zenoh::Session> {
    let args = proto::net::ZenohArgs {
        listen: vec![endpoint.to_owned()],
        mode: Some(proto::net::ZenohMode::Router),
        ..Default::default()
    };
    zenoh::open(args.zenoh_config()?).wait().map_err(|e| anyhow::anyhow!("cannot open router: {e}"))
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

//! The demo's child processes: the sibling binaries of this one, started with their
//! output captured (stdout lines to the caller, stderr to a log file and the latest line
//! kept for progress), stopped with SIGTERM and, if that is ignored, killed.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};

/// Set by SIGINT or SIGTERM: every wait gives up, and dropping the [`Site`]s stops them,
/// so an interrupted demo leaves no site running.
pub static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// Routes SIGINT and SIGTERM to [`INTERRUPTED`].
pub fn stop_on_signals() -> anyhow::Result<()> {
    for signal in [libc::SIGINT, libc::SIGTERM] {
        // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
        unsafe {
            libc::signal(signal, on_signal as *const () as libc::sighandler_t);
        }
    }
    Ok(())
}

extern "C" fn on_signal(_: libc::c_int) {
    INTERRUPTED.store(true, Ordering::Relaxed);
}

/// An error if the demo was interrupted.
pub fn check_interrupted() -> anyhow::Result<()> {
    if INTERRUPTED.load(Ordering::Relaxed) {
        bail!("interrupted; stopping every site");
    }
    Ok(())
}

/// Where the site binaries are: next to this executable, as `cargo build --workspace
/// --bins` or an installation leaves them. Under `cargo run` they are brought up to date
/// first (cargo sets `CARGO`), so the demo never runs a stale site.
pub fn site_binaries(names: &[&str]) -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe()?;
    let dir = exe.parent().context("this executable has no folder")?.to_path_buf();
    if let Ok(cargo) = std::env::var("CARGO") {
        let mut build = Command::new(cargo);
        build.args(["build", "--quiet", "--workspace", "--bins"]);
        if dir.file_name().is_some_and(|n| n == "release") {
            build.arg("--release");
        }
        let status = build.status().context("cannot run cargo to build the site binaries")?;
        if !status.success() {
            bail!("building the site binaries failed ({status})");
        }
    }
    for name in names {
        if !dir.join(name).exists() {
            bail!("{name} is not in {} (build with `cargo build --release --workspace --bins`)", dir.display());
        }
    }
    Ok(dir)
}

/// A running site process.
pub struct Site {
    pub name: String,
    child: Child,
    lines: Receiver<String>,
    last_log: Arc<Mutex<String>>,
    pub log: PathBuf,
}

impl Site {
    /// Starts `binary args`, logging its stderr to `logs/<name>.log`.
    pub fn start(name: &str, binary: &Path, args: &[String], logs: &Path) -> anyhow::Result<Self> {
        std::fs::create_dir_all(logs)?;
        let log = logs.join(format!("{name}.log"));
        let mut file = std::fs::File::create(&log).with_context(|| format!("cannot create {}", log.display()))?;
        let mut child = Command::new(binary)
            .args(args)
            .env("RUST_LOG", std::env::var("RUST_LOG").unwrap_or_else(|_| "info".into()))
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| format!("cannot start {}", binary.display()))?;
        let stdout = child.stdout.take().context("no stdout")?;
        let stderr = child.stderr.take().context("no stderr")?;
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let last_log = Arc::new(Mutex::new(String::new()));
        let last = last_log.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                let _ = writeln!(file, "{line}");
                *last.lock().unwrap_or_else(|e| e.into_inner()) = line;
            }
        });
        Ok(Self { name: name.to_owned(), child, lines, last_log, log })
    }

    /// The next stdout line within `timeout`; an error if the process exited first.
    pub fn next_line(&mut self, timeout: Duration) -> anyhow::Result<String> {
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            check_interrupted()?;
            if let Ok(line) = self.lines.recv_timeout(Duration::from_millis(100)) {
                return Ok(line);
            }
            if let Some(status) = self.child.try_wait()? {
                bail!("{} exited ({status}); its log is {}:\n{}", self.name, self.log.display(), self.log_tail());
            }
        }
        bail!("{} said nothing within {timeout:?}; its log is {}", self.name, self.log.display())
    }

    /// The latest line it logged (stderr).
    pub fn last_log(&self) -> String {
        self.last_log.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    fn log_tail(&self) -> String {
        let text = std::fs::read_to_string(&self.log).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        lines[lines.len().saturating_sub(8)..].join("\n")
    }

    /// Whether it has exited.
    pub fn exited(&mut self) -> anyhow::Result<Option<std::process::ExitStatus>> {
        Ok(self.child.try_wait()?)
    }

    /// SIGTERM, then up to `grace` to exit, then SIGKILL. Returns its remaining stdout.
    pub fn stop(&mut self, grace: Duration) -> Vec<String> {
        if self.child.try_wait().ok().flatten().is_none() {
            // SAFETY: kill(2) with a pid we own; a stale pid only fails with ESRCH.
            unsafe {
                libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM);
            }
            let deadline = Instant::now() + grace;
            while Instant::now() < deadline && self.child.try_wait().ok().flatten().is_none() {
                std::thread::sleep(Duration::from_millis(20));
            }
            let _ = self.child.kill();
        }
        let _ = self.child.wait();
        std::iter::from_fn(|| self.lines.recv_timeout(Duration::from_millis(300)).ok()).take(100_000).collect()
    }
}

impl Drop for Site {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

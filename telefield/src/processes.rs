//! The demo's child processes: the sibling binaries of this one, found and brought up to
//! date, started as `site_common::process` starts every site (stdout lines to the
//! caller, stderr to a log file with the latest line kept for progress, stopped with
//! SIGTERM and, if that is ignored, killed), and given up on when the demo is
//! interrupted.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{bail, Context};
use site_common::process::{Log, SiteProcess};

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

/// A running site: stdout lines to the demo, its log in a file (see [`start_site`]).
pub type Site = SiteProcess;

/// Starts `binary args` as the site `name`, its stderr logged to `logs/<name>.log` (at
/// `RUST_LOG`'s levels, `info` by default) with the latest line kept for progress;
/// every wait on it gives up once the demo is interrupted.
pub fn start_site(name: &str, binary: &Path, args: &[String], logs: &Path) -> anyhow::Result<Site> {
    std::fs::create_dir_all(logs).with_context(|| format!("cannot create {}", logs.display()))?;
    let mut command = Command::new(binary);
    command.args(args).env("RUST_LOG", std::env::var("RUST_LOG").unwrap_or_else(|_| "info".into()));
    let log = Log::File(logs.join(format!("{name}.log")));
    Ok(SiteProcess::spawn(name, command, log)?.interrupted_by(&INTERRUPTED))
}

/// Where a site's log is, for a message.
pub fn log_of(site: &Site) -> String {
    site.log_file().map_or_else(|| "not kept".to_owned(), |p| p.display().to_string())
}

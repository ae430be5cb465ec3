//! Child processes the way the cross-process tests and the demo run the sites: stdout
//! read line by line on a channel (the sites print what they did there), stderr (the
//! log) inherited, kept, or written to a file, asked to stop with SIGTERM as systemd
//! would and killed if that is ignored, and killed when dropped. Every child still
//! running is registered, so a harness giving up on a hung test can kill them all before
//! it exits ([`kill_every_child`]: no `Drop` runs then).

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Where a child's log (stderr) goes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Log {
    /// To this process's stderr.
    Inherit,
    /// Kept, line by line, for [`SiteProcess::log_lines`], and echoed to this process's
    /// stderr.
    Keep,
    /// Into this file; the latest line is kept for [`SiteProcess::last_log`].
    File(PathBuf),
}

/// What went wrong with a child.
#[derive(Debug, thiserror::Error)]
pub enum ProcessError {
    #[error("cannot start {}: {source}", binary.display())]
    Start { binary: PathBuf, source: std::io::Error },
    #[error("{name} exited ({status}){log}")]
    Exited { name: String, status: ExitStatus, log: String },
    #[error("{name} said nothing within {timeout:?}{log}")]
    Silent { name: String, timeout: Duration, log: String },
    #[error("{name} did not exit within {timeout:?}")]
    StillRunning { name: String, timeout: Duration },
    #[error("{name}: {source}")]
    Io { name: String, source: std::io::Error },
    #[error("interrupted; stopping every site")]
    Interrupted,
}

/// The ids of the children started and not reaped yet.
static LIVE_CHILDREN: Mutex<Vec<u32>> = Mutex::new(Vec::new());

fn live_children() -> std::sync::MutexGuard<'static, Vec<u32>> {
    LIVE_CHILDREN.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Kills (SIGKILL) every child a [`SiteProcess`] started that is still running: for a
/// harness about to exit on a time limit.
pub fn kill_every_child() {
    for pid in std::mem::take(&mut *live_children()) {
        // SAFETY: kill(2) with a pid this process started and has not reaped.
        unsafe {
            libc::kill(pid as libc::pid_t, libc::SIGKILL);
        }
    }
}

/// A running child.
pub struct SiteProcess {
    name: String,
    pid: u32,
    /// Behind a lock so that reading a child (its lines, whether it exited) takes `&self`.
    child: Mutex<Child>,
    lines: Receiver<String>,
    kept_log: Option<Receiver<String>>,
    log_file: Option<PathBuf>,
    last_log: Arc<Mutex<String>>,
    /// Set from outside (the demo's SIGINT): every wait gives up.
    interrupted: Option<&'static AtomicBool>,
}

impl SiteProcess {
    /// Starts `binary args`, its log to this process's stderr.
    pub fn start(binary: &Path, args: &[&str]) -> Result<Self, ProcessError> {
        let mut command = Command::new(binary);
        command.args(args);
        Self::spawn(binary_name(binary), command, Log::Inherit)
    }

    /// [`SiteProcess::start`], its log kept for [`SiteProcess::log_lines`] (and echoed).
    pub fn start_logged(binary: &Path, args: &[&str]) -> Result<Self, ProcessError> {
        let mut command = Command::new(binary);
        command.args(args);
        Self::spawn(binary_name(binary), command, Log::Keep)
    }

    /// Starts `command` (its program and arguments set), named `name` in errors.
    pub fn spawn(name: impl Into<String>, mut command: Command, log: Log) -> Result<Self, ProcessError> {
        let name = name.into();
        let binary = PathBuf::from(command.get_program());
        let file = match &log {
            Log::File(path) => {
                let file = std::fs::File::create(path)
                    .map_err(|source| ProcessError::Io { name: format!("{name}'s log {}", path.display()), source })?;
                Some(file)
            }
            _ => None,
        };
        let stderr = if log == Log::Inherit { Stdio::inherit() } else { Stdio::piped() };
        let mut child = command
            .stdout(Stdio::piped())
            .stderr(stderr)
            .spawn()
            .map_err(|source| ProcessError::Start { binary, source })?;
        live_children().push(child.id());
        let stdout = child.stdout.take().expect("stdout is piped");
        let last_log = Arc::new(Mutex::new(String::new()));
        let kept_log = match (child.stderr.take(), file) {
            (Some(stderr), Some(file)) => {
                write_log(stderr, file, last_log.clone());
                None
            }
            (Some(stderr), None) => Some(line_channel(stderr, true)),
            (None, _) => None,
        };
        let log_file = match log {
            Log::File(path) => Some(path),
            _ => None,
        };
        Ok(Self {
            name,
            pid: child.id(),
            child: Mutex::new(child),
            lines: line_channel(stdout, false),
            kept_log,
            log_file,
            last_log,
            interrupted: None,
        })
    }

    /// Every wait gives up with [`ProcessError::Interrupted`] once `flag` is set.
    pub fn interrupted_by(mut self, flag: &'static AtomicBool) -> Self {
        self.interrupted = Some(flag);
        self
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn pid(&self) -> u32 {
        self.pid
    }

    fn child(&self) -> std::sync::MutexGuard<'_, Child> {
        self.child.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// The log file, for a child started with [`Log::File`].
    pub fn log_file(&self) -> Option<&Path> {
        self.log_file.as_deref()
    }

    fn check_interrupted(&self) -> Result<(), ProcessError> {
        match self.interrupted {
            Some(flag) if flag.load(Ordering::Relaxed) => Err(ProcessError::Interrupted),
            _ => Ok(()),
        }
    }

    /// Where to read more, for an error: the log file and its last lines.
    fn log_hint(&self) -> String {
        let Some(path) = &self.log_file else { return String::new() };
        let text = std::fs::read_to_string(path).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        format!("; its log is {}:\n{}", path.display(), lines[lines.len().saturating_sub(8)..].join("\n"))
    }

    /// The next stdout line within `timeout`; an error if the child exited first.
    pub fn next_line(&self, timeout: Duration) -> Result<String, ProcessError> {
        let deadline = Instant::now() + timeout;
        loop {
            self.check_interrupted()?;
            let wait = deadline.saturating_duration_since(Instant::now()).min(Duration::from_millis(100));
            if let Ok(line) = self.lines.recv_timeout(wait) {
                return Ok(line);
            }
            if let Some(status) = self.try_wait()? {
                // Lines it printed before exiting still count.
                if let Ok(line) = self.lines.recv_timeout(Duration::from_millis(100)) {
                    return Ok(line);
                }
                return Err(ProcessError::Exited { name: self.name.clone(), status, log: self.log_hint() });
            }
            if Instant::now() >= deadline {
                return Err(ProcessError::Silent { name: self.name.clone(), timeout, log: self.log_hint() });
            }
        }
    }

    /// Every stdout line so far, waiting at most `quiet` for each next one.
    pub fn drain_lines(&self, quiet: Duration) -> Vec<String> {
        std::iter::from_fn(|| self.lines.recv_timeout(quiet).ok()).take(100_000).collect()
    }

    /// Every log line so far (empty unless started with [`Log::Keep`]).
    pub fn log_lines(&self) -> Vec<String> {
        let Some(log) = &self.kept_log else { return Vec::new() };
        std::iter::from_fn(|| log.recv_timeout(Duration::from_millis(200)).ok()).take(1_000_000).collect()
    }

    /// The latest line it logged (for [`Log::File`]).
    pub fn last_log(&self) -> String {
        self.last_log.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// Its exit status, if it has exited.
    pub fn try_wait(&self) -> Result<Option<ExitStatus>, ProcessError> {
        let status = self.child().try_wait().map_err(|source| ProcessError::Io { name: self.name.clone(), source })?;
        if status.is_some() {
            self.reaped();
        }
        Ok(status)
    }

    /// Waits up to `timeout` for it to exit by itself.
    pub fn wait_exit(&self, timeout: Duration) -> Result<ExitStatus, ProcessError> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(status) = self.try_wait()? {
                return Ok(status);
            }
            if Instant::now() >= deadline {
                return Err(ProcessError::StillRunning { name: self.name.clone(), timeout });
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Asks it to stop (SIGTERM), as systemd would, and waits up to `timeout`.
    pub fn terminate(&self, timeout: Duration) -> Result<ExitStatus, ProcessError> {
        if let Some(status) = self.try_wait()? {
            return Ok(status);
        }
        // SAFETY: kill(2) with the pid of a child not yet reaped, so it is still ours.
        if unsafe { libc::kill(self.pid as libc::pid_t, libc::SIGTERM) } != 0 {
            return Err(ProcessError::Io { name: self.name.clone(), source: std::io::Error::last_os_error() });
        }
        self.wait_exit(timeout)
    }

    /// SIGTERM, up to `grace` to exit, then SIGKILL. Returns its remaining stdout.
    pub fn stop(&self, grace: Duration) -> Vec<String> {
        if self.terminate(grace).is_err() {
            self.kill();
        }
        self.drain_lines(Duration::from_millis(300))
    }

    /// Kills it at once (SIGKILL), as a crash or a pulled plug would.
    pub fn kill(&self) {
        {
            let mut child = self.child();
            let _ = child.kill();
            let _ = child.wait();
        }
        self.reaped();
    }

    /// Forgets the child once it has been waited for: its id may be reused from now on.
    fn reaped(&self) {
        live_children().retain(|&live| live != self.pid);
    }
}

impl Drop for SiteProcess {
    fn drop(&mut self) {
        self.kill();
    }
}

fn binary_name(binary: &Path) -> String {
    binary.file_name().map_or_else(|| binary.display().to_string(), |n| n.to_string_lossy().into_owned())
}

/// The lines of `stream` on a channel, read on a thread of their own.
fn line_channel(stream: impl std::io::Read + Send + 'static, echo: bool) -> Receiver<String> {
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

/// Writes `stream`'s lines into `file`, keeping the latest in `last`.
fn write_log(stream: impl std::io::Read + Send + 'static, mut file: std::fs::File, last: Arc<Mutex<String>>) {
    std::thread::spawn(move || {
        for line in BufReader::new(stream).lines().map_while(Result::ok) {
            let _ = writeln!(file, "{line}");
            *last.lock().unwrap_or_else(|e| e.into_inner()) = line;
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shell(script: &str, log: Log) -> SiteProcess {
        let mut command = Command::new("sh");
        command.args(["-c", script]);
        SiteProcess::spawn("sh", command, log).unwrap()
    }

    #[test]
    fn lines_arrive_in_order_and_an_exit_is_named_after_the_last_one() {
        let p = shell("echo one; echo two; exit 3", Log::Inherit);
        assert_eq!(p.next_line(Duration::from_secs(10)).unwrap(), "one");
        assert_eq!(p.next_line(Duration::from_secs(10)).unwrap(), "two");
        match p.next_line(Duration::from_secs(10)) {
            Err(ProcessError::Exited { status, .. }) => assert_eq!(status.code(), Some(3)),
            other => panic!("expected an exit, got {other:?}"),
        }
        assert!(!live_children().contains(&p.pid()), "an exited child is forgotten");
    }

    #[test]
    fn a_silent_child_times_out_and_sigterm_stops_it() {
        let p = shell("echo up; exec sleep 30", Log::Inherit);
        assert_eq!(p.next_line(Duration::from_secs(10)).unwrap(), "up");
        assert!(matches!(p.next_line(Duration::from_millis(200)), Err(ProcessError::Silent { .. })));
        let status = p.terminate(Duration::from_secs(10)).unwrap();
        assert_eq!(std::os::unix::process::ExitStatusExt::signal(&status), Some(libc::SIGTERM));
    }

    #[test]
    fn a_log_file_holds_the_childs_stderr_and_its_last_line_is_kept() {
        let dir = std::env::temp_dir().join(format!("site-common-log-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("child.log");
        let p = shell("echo first >&2; echo last >&2; echo done", Log::File(path.clone()));
        assert_eq!(p.next_line(Duration::from_secs(10)).unwrap(), "done");
        p.wait_exit(Duration::from_secs(10)).unwrap();
        let deadline = Instant::now() + Duration::from_secs(5);
        while p.last_log() != "last" && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(20));
        }
        assert_eq!(p.last_log(), "last");
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "first\nlast\n");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_kept_log_is_read_back_line_by_line() {
        let p = shell("echo warn >&2; echo ok", Log::Keep);
        assert_eq!(p.next_line(Duration::from_secs(10)).unwrap(), "ok");
        p.wait_exit(Duration::from_secs(10)).unwrap();
        assert_eq!(p.log_lines(), ["warn"]);
    }
}

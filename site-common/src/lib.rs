//! What every site binary needs and would otherwise repeat: logging set up one way
//! ([`init_logging`]), one exit status rule ([`exit_code`]), a shutdown flag SIGINT and
//! SIGTERM set ([`shutdown_on_signals`]), config files' errors, parsing and range
//! checks ([`config`]), a latency histogram of fixed memory ([`histogram`]), and child
//! processes started, read and stopped the same way by the tests and the demo
//! ([`process`]).

pub mod config;
pub mod histogram;
pub mod process;

use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

/// Logs to stderr, at `RUST_LOG`'s levels (default `info`), in colour only on a
/// terminal: journald and the tests read plain lines.
pub fn init_logging() {
    init_logging_at("info");
}

/// [`init_logging`] with another default level, for a binary whose own output is the
/// point (the demo logs warnings only unless `RUST_LOG` asks for more).
pub fn init_logging_at(default_level: &str) {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| default_level.into()))
        .init();
}

/// A command's exit status: success, or `error: ...` on stderr (with its causes, for
/// errors that print them in the alternate form, as anyhow's do) and failure.
pub fn exit_code<E: std::fmt::Display>(result: Result<(), E>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// A flag SIGINT and SIGTERM set: a service given it stops cleanly on either (the arm
/// holds, recordings are finished, a store stops serving between queries).
pub fn shutdown_on_signals() -> std::io::Result<Arc<AtomicBool>> {
    let shutdown = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGTERM, shutdown.clone())?;
    signal_hook::flag::register(signal_hook::consts::SIGINT, shutdown.clone())?;
    Ok(shutdown)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_error_fails_the_command_and_success_does_not() {
        assert_eq!(exit_code::<String>(Ok(())), ExitCode::SUCCESS);
        assert_eq!(exit_code(Err("no scan")), ExitCode::FAILURE);
    }

    #[test]
    fn sigterm_sets_the_shutdown_flag() {
        let flag = shutdown_on_signals().unwrap();
        assert!(!flag.load(std::sync::atomic::Ordering::Relaxed));
        // SAFETY: raise(3) on this process; the handler signal-hook installed only sets
        // the flag.
        unsafe { libc::raise(libc::SIGTERM) };
        assert!(flag.load(std::sync::atomic::Ordering::Relaxed));
    }
}

//! `telefield`: the system's own commands; `telefield demo` runs everything on one
//! machine and reports (see the README's Quickstart).

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(version, about = "Telefield: guided teleoperation, all sites on one machine")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Scan -> signed field in a store -> three sites on their routers across an
    /// emulated WAN -> the scripted operator's session -> a report.
    Demo(telefield::demo::DemoArgs),
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        // Colour only on a terminal: journald and the tests read plain lines.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .init();
    let result = match Cli::parse().command {
        Command::Demo(args) => telefield::demo::run(&args),
    };
    match result {
        Ok(report) if report.safe() => std::process::ExitCode::SUCCESS,
        Ok(report) => {
            eprintln!("error: the session does not count as safe: {}", report.failures().join("; "));
            std::process::ExitCode::FAILURE
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

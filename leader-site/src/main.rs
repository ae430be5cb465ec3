//! `leader-site`: command-line entry point; parsing and logging only, the work is in
//! the library.

use clap::{Parser, Subcommand};
use proto::net::ZenohArgs;

#[derive(Parser)]
#[command(version, about = "Telefield leader site: the surgeon's client")]
struct Cli {
    #[command(flatten)]
    zenoh: ZenohArgs,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print one robot's follower state and feedback as the leader validates them (JSON lines).
    Monitor(proto::net::MonitorArgs),
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .init();
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Monitor(args) => {
            leader_site::monitor::run(&cli.zenoh, args, &mut std::io::stdout().lock()).map(|_| ())
        }
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

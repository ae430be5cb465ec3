//! `leader-site`: command-line entry point; parsing and logging only, the work is in
//! the library.

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use leader_site::device::DeviceChoice;

#[derive(Parser)]
#[command(version, about = "Telefield leader site: the surgeon's client")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print one robot's follower state and feedback as the leader validates them (JSON lines).
    Monitor(proto::net::MonitorCommand),
    /// Run the leader: read the device, publish commands, render feedback, show the follower.
    Run(RunArgs),
}

#[derive(clap::Args)]
struct RunArgs {
    /// The leader's config file (see deploy/leader.toml).
    #[arg(long)]
    config: PathBuf,
    /// The input device: sigma7, scripted or replay:<file.mcap>.
    #[arg(long)]
    device: DeviceChoice,
    /// Stop after this many seconds (default: when the device finishes, or on Ctrl-C).
    #[arg(long)]
    duration_s: Option<f64>,
}

/// `leader-site run`: one JSON line when started, the status line on stderr while
/// running, the summary as one JSON line at the end.
fn run(args: &RunArgs) -> anyhow::Result<()> {
    let loaded = leader_site::config::LoadedConfig::read(&args.config)?;
    let device = leader_site::open_device(&args.device, &loaded)?;
    let stop = site_common::shutdown_on_signals()?;
    let duration = match args.duration_s {
        Some(s) if !(s.is_finite() && s > 0.0) => {
            anyhow::bail!("--duration-s {s} must be a positive number of seconds")
        }
        Some(s) => Some(std::time::Duration::from_secs_f64(s)),
        None => None,
    };
    println!(
        "{}",
        serde_json::json!({ "started": loaded.config.robot_id, "device": device.describe(), "field": loaded.field_ref().to_string() })
    );
    let summary = leader_site::session::run(&loaded, device, duration, stop)?;
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}

fn main() -> std::process::ExitCode {
    site_common::init_logging();
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Monitor(m) => leader_site::monitor::run(&m.zenoh, &m.monitor, &mut std::io::stdout().lock())
            .map(|_| ())
            .map_err(Into::into),
        Command::Run(args) => run(args),
    };
    site_common::exit_code(result)
}

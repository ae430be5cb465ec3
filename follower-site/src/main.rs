//! `follower-site`: command-line entry point; parsing and logging only, the work is in
//! the library.

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(version, about = "Telefield follower site: guided control next to the UR5e")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print one robot's incoming commands as the follower validates them (JSON lines).
    Monitor(proto::net::MonitorCommand),
    /// The follower service: guided control of the UR5e from the leader's commands.
    Run(follower_site::service::RunArgs),
    /// Replay a session's recording through the follower's core, rebuilt from the
    /// recorded config: every cycle must come out bit-identical (exit status 1 and the
    /// first differing cycle otherwise).
    Replay {
        /// The MCAP recording.
        file: std::path::PathBuf,
    },
    /// The simulated UR5e as an RTDE server (what the RTDE driver and ur_rtde talk to).
    SimUr5e(follower_site::sim_command::SimArgs),
}

fn main() -> std::process::ExitCode {
    site_common::init_logging();
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Monitor(m) => follower_site::monitor::run(&m.zenoh, &m.monitor, &mut std::io::stdout().lock())
            .map(|_| ())
            .map_err(Into::into),
        // SIGINT and SIGTERM stop the service cleanly: the arm holds, the recording is
        // finished.
        Command::Run(args) => site_common::shutdown_on_signals().map_err(anyhow::Error::from).and_then(|shutdown| {
            let summary = follower_site::service::run(args, shutdown)?;
            println!("{}", serde_json::to_string_pretty(&summary).expect("summaries serialise"));
            Ok(())
        }),
        Command::SimUr5e(args) => follower_site::sim_command::run(args).map_err(Into::into),
        Command::Replay { file } => {
            follower_site::recording::replay_file(file).map_err(anyhow::Error::from).and_then(|report| {
                println!("{}", serde_json::to_string_pretty(&report).expect("reports serialise"));
                match &report.first_difference {
                    None => Ok(()),
                    Some(d) => anyhow::bail!("cycle {} differs from the recording in {}", d.cycle, d.fields.join(", ")),
                }
            })
        }
    };
    site_common::exit_code(result)
}

//! `telefield`: the system's own commands; `telefield demo` runs everything on one
//! machine and reports (see the README's Quickstart), `telefield study` is the offline
//! closed-loop study.

use clap::{Parser, Subcommand};
use telefield::report::Verdict;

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
    /// The closed-loop guidance study on a scan or the phantom: study.json, trajectory
    /// CSVs and pictures in --out.
    Study(follower_analysis::study::StudyArgs),
}

fn main() -> std::process::ExitCode {
    site_common::init_logging_at("warn");
    let args = match Cli::parse().command {
        Command::Demo(args) => args,
        Command::Study(args) => {
            return match follower_analysis::study::run(&args) {
                Ok(path) => {
                    println!("wrote    {}", path.display());
                    std::process::ExitCode::SUCCESS
                }
                Err(e) => {
                    eprintln!("error: {e:#}");
                    std::process::ExitCode::from(2)
                }
            };
        }
    };
    let result = telefield::demo::run(&args);
    // Exit status: 0 safe, 1 not safe, 2 the demo could not run, 3 the session did
    // nothing (never engaged, moved or got anywhere), so it proves nothing.
    match result.map(|report| report.verdict()) {
        Ok(Verdict::Safe) => std::process::ExitCode::SUCCESS,
        Ok(Verdict::Unsafe(why)) => {
            eprintln!("error: the session was not safe: {}", why.join("; "));
            std::process::ExitCode::from(1)
        }
        Ok(Verdict::DidNothing(why)) => {
            eprintln!("error: the session did nothing that counts: {}", why.join("; "));
            std::process::ExitCode::from(3)
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}

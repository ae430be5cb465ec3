//! `link-emulator`: relays the links of a configuration file until stopped (SIGTERM,
//! SIGINT or `--duration-s`), then prints what it did as JSON.

use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use clap::Parser;
use link_emulator::config::EmulatorConfig;
use link_emulator::Emulator;

#[derive(Parser)]
#[command(version, about = "A deterministic WAN link: delay, jitter, loss, bandwidth and partitions, per direction")]
struct Cli {
    /// The links and their profiles (TOML; see deploy/link-emulator.toml).
    #[arg(long)]
    config: PathBuf,
    /// Stop after this many seconds.
    #[arg(long)]
    duration_s: Option<f64>,
    /// Cut every link, both ways, at START seconds for DURATION seconds (START+DURATION,
    /// counted from start; repeatable), on top of the file's partitions.
    #[arg(long, value_parser = parse_partition)]
    partition: Vec<(f64, f64)>,
    /// Also log the report every this many seconds.
    #[arg(long)]
    report_every_s: Option<f64>,
}

fn parse_partition(text: &str) -> Result<(f64, f64), String> {
    let (start, duration) = text.split_once('+').ok_or("expected START+DURATION in seconds, e.g. 30+2")?;
    let number = |s: &str| s.trim().parse::<f64>().map_err(|e| format!("{s:?}: {e}"));
    let (start, duration) = (number(start)?, number(duration)?);
    if !(start >= 0.0 && duration > 0.0 && duration <= 3600.0) {
        return Err("START must be at least 0 and DURATION in (0, 3600]".into());
    }
    Ok((start, duration))
}

fn main() -> std::process::ExitCode {
    site_common::init_logging();
    site_common::exit_code(run(&Cli::parse()))
}

fn run(cli: &Cli) -> anyhow::Result<()> {
    let config = EmulatorConfig::load(&cli.config)?;
    if let Some(d) = cli.duration_s {
        anyhow::ensure!(d > 0.0 && d.is_finite(), "--duration-s must be positive, got {d}");
    }
    let stop = site_common::shutdown_on_signals()?;
    let emulator = Emulator::start(&config.links, config.seed)?;
    for (start, duration) in &cli.partition {
        emulator.partition(Duration::from_secs_f64(*start), Duration::from_secs_f64(*duration));
    }
    let listening: Vec<_> = (0..config.links.len())
        .map(|i| serde_json::json!({"name": config.links[i].name, "listen": emulator.listen_addr(i).to_string()}))
        .collect();
    println!("{}", serde_json::json!({"started": listening}));
    let began = Instant::now();
    let mut last_report = Instant::now();
    while !stop.load(Ordering::Relaxed) && cli.duration_s.is_none_or(|d| began.elapsed().as_secs_f64() < d) {
        std::thread::sleep(Duration::from_millis(50));
        if let Some(every) = cli.report_every_s {
            if last_report.elapsed().as_secs_f64() >= every {
                last_report = Instant::now();
                tracing::info!(report = %serde_json::to_string(&emulator.report())?, "so far");
            }
        }
    }
    println!("{}", serde_json::to_string(&emulator.stop())?);
    Ok(())
}

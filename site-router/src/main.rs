//! `site-router`: runs a site's Zenoh router until SIGTERM or SIGINT, logging the
//! routers and clients it is connected to whenever that set changes.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use clap::Parser;
use proto::net::ZenohArgs;
use zenoh::Wait;

#[derive(Parser)]
#[command(version, about = "Telefield site router: a Zenoh router from zenoh's JSON5 configuration")]
struct Cli {
    #[command(flatten)]
    zenoh: ZenohArgs,
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .init();
    match run(&Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(cli: &Cli) -> anyhow::Result<()> {
    let stop = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGTERM, stop.clone())?;
    signal_hook::flag::register(signal_hook::consts::SIGINT, stop.clone())?;
    let router = site_router::open(&cli.zenoh)?;
    let zid = router.info().zid().wait().to_string();
    println!("{}", serde_json::json!({"started": "router", "zid": zid}));
    tracing::info!(%zid, "router running");
    let mut known = (Vec::new(), Vec::new());
    while !stop.load(Ordering::Relaxed) {
        let routers: Vec<String> = router.info().routers_zid().wait().map(|z| z.to_string()).collect();
        let peers: Vec<String> = router.info().peers_zid().wait().map(|z| z.to_string()).collect();
        if (&routers, &peers) != (&known.0, &known.1) {
            tracing::info!(?routers, ?peers, "connected routers and peers changed");
            known = (routers, peers);
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    tracing::info!("router stopping");
    router.close().wait().map_err(|e| anyhow::anyhow!("closing the router: {e}"))?;
    Ok(())
}

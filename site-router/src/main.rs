//! `site-router`: runs a site's Zenoh router until SIGTERM or SIGINT, logging the
//! routers and peers it is connected to whenever that set changes; `site-router pki`
//! makes the sites' certificates.

use std::sync::atomic::Ordering;
use std::time::Duration;

use clap::Parser;
use proto::net::ZenohArgs;
use zenoh::Wait;

#[derive(Parser)]
#[command(version, about = "Telefield site router: a Zenoh router from zenoh's JSON5 configuration")]
struct Cli {
    #[command(flatten)]
    zenoh: ZenohArgs,
    /// Without a command: run the router.
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(clap::Subcommand)]
enum Command {
    /// Make the sites' certificate authority (or reuse its key) and a key and
    /// certificate per identity, for mutual TLS and access control by common name.
    Pki {
        /// Folder for ca.pem, ca.key and <name>.pem / <name>.key.
        #[arg(long)]
        out: std::path::PathBuf,
        /// An identity (its certificate's common name), e.g. leader-router (repeatable).
        #[arg(long = "name", required = true)]
        names: Vec<String>,
        /// A host name or address the certificates are also valid for (repeatable;
        /// localhost, 127.0.0.1 and ::1 always are).
        #[arg(long = "host")]
        hosts: Vec<String>,
        /// Validity, years from the start of this one.
        #[arg(long, default_value_t = 2)]
        years: u32,
    },
}

fn main() -> std::process::ExitCode {
    site_common::init_logging();
    let cli = Cli::parse();
    let result = match &cli.command {
        Some(Command::Pki { out, names, hosts, years }) => site_router::pki::issue(out, names, hosts, *years)
            .map(|issued| {
                println!("ca       {}", issued.ca_certificate.display());
                for (name, cert, key) in issued.identities {
                    println!("{name:<8} {} {}", cert.display(), key.display());
                }
            })
            .map_err(anyhow::Error::from),
        None => run(&cli),
    };
    site_common::exit_code(result)
}

fn run(cli: &Cli) -> anyhow::Result<()> {
    let stop = site_common::shutdown_on_signals()?;
    let router = site_router::open(&cli.zenoh)?;
    let zid = router.info().zid().wait().to_string();
    // Where it listens, as bound: a listener on port 0 shows the port it was given.
    let listening = site_router::listening(&router);
    println!("{}", serde_json::json!({"started": "router", "zid": zid, "listening": listening}));
    tracing::info!(%zid, ?listening, "router running");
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

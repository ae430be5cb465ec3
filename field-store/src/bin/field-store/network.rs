//! The network's commands: `serve` (a store or a folder of models, answering over
//! Zenoh) and `mirror` (pulling what other stores hold), each until SIGINT or SIGTERM
//! (`site_common::shutdown_on_signals`).

use std::path::PathBuf;
use std::time::Duration;

use field_store::mirror::{MirrorReport, MirrorSettings};
use field_store::serve::{ServeSource, Server};

#[derive(clap::Args)]
pub struct ServeArgs {
    /// The store to serve (see `import`); versions added or activated while serving are
    /// served and announced.
    #[arg(long, conflicts_with = "models", required_unless_present = "models")]
    store: Option<PathBuf>,
    /// Or a plain folder holding model folders (manifest.json beside the payloads), at
    /// any depth; the newest version of each field is its active one.
    #[arg(long)]
    models: Option<PathBuf>,
}

#[derive(clap::Args)]
pub struct MirrorArgs {
    /// The store to mirror into.
    #[arg(long)]
    store: PathBuf,
    #[command(flatten)]
    trust: crate::catalogue::TrustArg,
    /// One pass, then exit (non-zero on a conflict or a failed pull).
    #[arg(long)]
    once: bool,
    /// Seconds between passes.
    #[arg(long, default_value_t = 2.0)]
    every_s: f64,
    /// How long a store may take to answer a query, seconds.
    #[arg(long, default_value_t = 10.0)]
    timeout_s: f64,
    /// Print each pass's report as JSON.
    #[arg(long)]
    json: bool,
}

pub fn serve(zenoh: &proto::net::ZenohArgs, args: ServeArgs) -> anyhow::Result<()> {
    let source = match (args.store, args.models) {
        (Some(dir), _) => ServeSource::Store(dir),
        (None, Some(dir)) => ServeSource::Models(dir),
        (None, None) => anyhow::bail!("give --store or --models"),
    };
    let session = proto::net::open_session(zenoh)?;
    let server = Server::start(&session, source)?;
    println!("serving  {} field versions", server.versions());
    server.run(&*site_common::shutdown_on_signals()?);
    Ok(())
}

pub fn mirror(zenoh: &proto::net::ZenohArgs, args: MirrorArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.every_s.is_finite() && args.every_s > 0.0, "--every-s must be positive");
    anyhow::ensure!(args.timeout_s.is_finite() && args.timeout_s > 0.0, "--timeout-s must be positive");
    let settings = MirrorSettings {
        trusted: args.trust.keys()?,
        every: Duration::from_secs_f64(args.every_s),
        timeout: Duration::from_secs_f64(args.timeout_s),
        store: args.store,
    };
    let numbering = field_store::mirror::slotted_numbering(&settings.store)?;
    let session = proto::net::open_session(zenoh)?;
    println!("mirroring into {} ({})", settings.store.display(), numbering.describe());
    let print = |report: &MirrorReport| print_pass(report, args.json, args.once);
    if args.once {
        let report = field_store::mirror::mirror_once(&session, &settings.store, &settings.trusted, settings.timeout)?;
        print(&report);
        anyhow::ensure!(report.clean(), "the mirror pass found conflicts or failed pulls (above)");
        return Ok(());
    }
    field_store::mirror::run(&session, &settings, &*site_common::shutdown_on_signals()?, print)?;
    Ok(())
}

/// A pass's report: as JSON, or in words when it did or found something (or was the
/// only pass).
fn print_pass(report: &MirrorReport, json: bool, once: bool) {
    if json {
        println!("{}", serde_json::to_string(report).expect("reports serialise"));
    } else if once || !report.pulled.is_empty() || !report.clean() {
        println!(
            "pulled   {} ({} present, {} conflicts, {} failed, {} stores heard)",
            report.pulled.iter().map(|f| f.to_string()).collect::<Vec<_>>().join(", "),
            report.present,
            report.conflicts.len(),
            report.failed.len(),
            report.stores_heard
        );
        for c in &report.conflicts {
            println!("conflict {}: kept {}, store {} has {}", c.field, c.kept, c.other_store, c.other);
        }
        for (f, why) in &report.failed {
            println!("failed   {f}: {why}");
        }
    }
}

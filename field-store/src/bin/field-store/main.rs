//! `field-store`: the command line of the field store. It parses, calls the library
//! (`field_store`: the pipeline, the store, serving, mirroring) and prints what happened;
//! each command's arguments and printing live in the module named after what it works
//! on.

mod catalogue;
mod field;
mod network;
mod scan;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(version, about = "Telefield field store: patient field models and the scan-to-field pipeline")]
struct Cli {
    #[command(flatten)]
    zenoh: proto::net::ZenohArgs,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Signed distance to the airway wall of a CT scan, as float32 NIfTI in millimetres.
    Sdf(scan::SdfArgs),
    /// List the series of a DICOM folder (nested folders and DICOMDIR exports included):
    /// UID, kind, file count, description, size and tilt; `sdf --series UID` takes one.
    Series(scan::SeriesArgs),
    /// Write the built-in head-and-neck CT phantom as NIfTI (int16 HU), or with `--shape`
    /// a shape whose distance is known exactly.
    Phantom(scan::PhantomArgs),
    /// Fit a field model to a distance volume (or to a scan, running `sdf` first).
    Train(field::TrainArgs),
    /// Measure a model against a distance volume (Table I), or with `--exact` against a
    /// shape's exact distance, as text and JSON.
    Eval(field::EvalArgs),
    /// Answer distance and gradient for the points of a CSV file.
    Query(field::QueryArgs),
    /// Signing keys: list a key folder, generate a pair, rotate (retire the old secret).
    #[command(subcommand)]
    Keys(catalogue::KeysCommand),
    /// Sign a model folder's manifest (its payloads are checked first).
    Sign(catalogue::SignArgs),
    /// Answer manifest and payload queries over Zenoh for the models in a folder.
    Serve(network::ServeArgs),
    /// The whole pipeline into a store: scan -> distance -> train -> evaluate -> sign ->
    /// publish as the field's next version.
    Build(field::BuildArgs),
    /// Publish a signed model folder into a store (checked: signature, hashes, loads).
    Import(catalogue::ImportArgs),
    /// List a store's versions.
    List(catalogue::ListArgs),
    /// Show one version: manifest, signer, publisher, activation history.
    Show(catalogue::ShowArgs),
    /// Make a version the active one of its patient's field (recorded in the history).
    Activate(catalogue::ActivateArgs),
    /// Re-check every version's signature and payload hashes.
    Verify(catalogue::VerifyArgs),
    /// Write a version out as a model folder.
    Export(catalogue::ExportArgs),
    /// Pull, from every field store reachable over Zenoh, the versions this store lacks
    /// (verified and signed by a trusted key), once or every few seconds.
    Mirror(network::MirrorArgs),
    /// Show or set which version numbers this store gives out (slot K of N mirrored
    /// stores numbers K, K+N, K+2N, ...), so mirrored stores never share a number.
    Numbering(catalogue::NumberingArgs),
}

fn main() -> std::process::ExitCode {
    site_common::init_logging();
    let cli = Cli::parse();
    let zenoh = cli.zenoh;
    let result = match cli.command {
        Command::Sdf(args) => scan::sdf(args),
        Command::Series(args) => scan::series(args),
        Command::Phantom(args) => scan::phantom(args),
        Command::Train(args) => field::train(args),
        Command::Eval(args) => field::eval(args),
        Command::Query(args) => field::query(args),
        Command::Build(args) => field::build(args),
        Command::Keys(command) => catalogue::keys(command),
        Command::Sign(args) => catalogue::sign(args),
        Command::Numbering(args) => catalogue::numbering(args),
        Command::Import(args) => catalogue::import(&args),
        Command::List(args) => catalogue::list(&args),
        Command::Show(args) => catalogue::show(&args),
        Command::Activate(args) => catalogue::activate(&args),
        Command::Verify(args) => catalogue::verify(&args),
        Command::Export(args) => catalogue::export(&args),
        Command::Serve(args) => network::serve(&zenoh, args),
        Command::Mirror(args) => network::mirror(&zenoh, args),
    };
    site_common::exit_code(result)
}

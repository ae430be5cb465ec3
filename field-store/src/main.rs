//! `field-store`: command-line entry point; parsing and logging only, the work is in
//! the library.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::{Parser, Subcommand};
use ct_volume::exact::ExactShape;
use ct_volume::mask::{MaskSettings, RegionOfInterest, DEFAULT_AIR_THRESHOLD_HU};
use ct_volume::phantom::{head_phantom, PhantomSettings};
use distance_transform::stochastic::StochasticParams;
use field_store::model::{read_points, read_scan_notes, read_sdf, write_answers, write_scan_report, ScanReport};
use field_store::picture::{most_interior_air_slice, write_slice_png, Plane};
use field_store::sdf::{scan_to_sdf, DistanceReference, SdfSettings};
use neural_field::eval::{evaluate, EvalSettings};
use neural_field::fast::FastConfig;
use neural_field::reference::MlpConfig;
use neural_field::residual::{ResidualSettings, DEFAULT_RESIDUAL};
use neural_field::sdf_volume::SOURCE_HASH_PREFIX;
use neural_field::train::{AccuracyTarget, ModelChoice, StopReason, TrainSettings};
use neural_field::{GridInterpolation, SdfVolume};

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
    Sdf(SdfArgs),
    /// List the series of a DICOM folder (nested folders and DICOMDIR exports included):
    /// UID, kind, file count, description, size and tilt; `sdf --series UID` takes one.
    Series(SeriesArgs),
    /// Write the built-in head-and-neck CT phantom as NIfTI (int16 HU), or with `--shape`
    /// a shape whose distance is known exactly.
    Phantom(PhantomArgs),
    /// Fit a field model to a distance volume (or to a scan, running `sdf` first).
    Train(TrainArgs),
    /// Measure a model against a distance volume (Table I), or with `--exact` against a
    /// shape's exact distance, as text and JSON.
    Eval(EvalArgs),
    /// Answer distance and gradient for the points of a CSV file.
    Query(QueryArgs),
    /// Signing keys: list a key folder, generate a pair, rotate (retire the old secret).
    #[command(subcommand)]
    Keys(KeysCommand),
    /// Sign a model folder's manifest (its payloads are checked first).
    Sign(SignArgs),
    /// Answer manifest and payload queries over Zenoh for the models in a folder.
    Serve(ServeArgs),
    /// The whole pipeline into a store: scan -> distance -> train -> evaluate -> sign ->
    /// publish as the field's next version.
    Build(BuildArgs),
    /// Publish a signed model folder into a store (checked: signature, hashes, loads).
    Import(field_store::catalogue::ImportArgs),
    /// List a store's versions.
    List(field_store::catalogue::ListArgs),
    /// Show one version: manifest, signer, publisher, activation history.
    Show(field_store::catalogue::ShowArgs),
    /// Make a version the active one of its patient's field (recorded in the history).
    Activate(field_store::catalogue::ActivateArgs),
    /// Re-check every version's signature and payload hashes.
    Verify(field_store::catalogue::VerifyArgs),
    /// Write a version out as a model folder.
    Export(field_store::catalogue::ExportArgs),
    /// Pull, from every field store reachable over Zenoh, the versions this store lacks
    /// (verified and signed by a trusted key), once or every few seconds.
    Mirror(MirrorArgs),
    /// Show or set which version numbers this store gives out (slot K of N mirrored
    /// stores numbers K, K+N, K+2N, ...), so mirrored stores never share a number.
    Numbering(NumberingArgs),
}

#[derive(Subcommand)]
enum KeysCommand {
    /// Every key pair in a folder: key id, public key, whether it can still sign.
    List {
        #[arg(long)]
        dir: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// A new key pair NAME.key (owner-only) and NAME.pub.
    Generate {
        #[arg(long)]
        dir: PathBuf,
        #[arg(long)]
        name: String,
    },
    /// A new key pair NEW, and OLD's secret key moved to DIR/retired/ (OLD.pub stays, so
    /// versions it signed still verify; trust NEW.pub at the followers first).
    Rotate {
        #[arg(long)]
        dir: PathBuf,
        #[arg(long)]
        retire: String,
        #[arg(long)]
        name: String,
    },
}

#[derive(clap::Args)]
struct MirrorArgs {
    /// The store to mirror into.
    #[arg(long)]
    store: PathBuf,
    #[command(flatten)]
    trust: field_store::catalogue::TrustArg,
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

#[derive(clap::Args)]
struct NumberingArgs {
    #[arg(long)]
    store: PathBuf,
    /// This store's slot (1..=N); with --of, sets the numbering.
    #[arg(long, requires = "of")]
    slot: Option<u64>,
    /// How many stores mirror each other.
    #[arg(long, requires = "slot")]
    of: Option<u64>,
}

#[derive(clap::Args)]
struct ServeArgs {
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
struct SignArgs {
    /// The model folder (manifest.json beside weights.safetensors).
    #[arg(long)]
    model: PathBuf,
    /// Secret key file written by `keys generate`.
    #[arg(long)]
    key: PathBuf,
    /// Key id to record; defaults to the key file's name without extension.
    #[arg(long)]
    key_id: Option<String>,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum ModelArg {
    /// Multiresolution feature grids with a small MLP head (default).
    Fast,
    /// The source method's 4 x 512 coordinate MLP (slow reference).
    Mlp,
    /// Interpolation of the distance volume itself (reference; see --interpolation).
    Grid,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum InterpolationArg {
    /// 8 voxels a point; the gradient jumps at every cell face.
    Trilinear,
    /// Catmull-Rom over 4 x 4 x 4 voxels: the gradient is continuous, and on the voxels
    /// it is the volume's central difference (Table I's reference).
    Tricubic,
}

/// How to train: the options `train` and `build` share.
#[derive(clap::Args, Clone)]
struct TrainingArgs {
    #[arg(long, value_enum, default_value_t = ModelArg::Fast)]
    model: ModelArg,
    /// Training time at most: seconds, or with a unit (90s, 2m).
    #[arg(long, default_value = "60s", value_parser = parse_duration)]
    budget: Duration,
    /// Stop after this many optimiser steps even within the budget (repeatable runs,
    /// whatever the machine's speed).
    #[arg(long)]
    max_steps: Option<u64>,
    /// Train for the whole budget instead of stopping at the accuracy target
    /// (0.1 voxel mean, 0.5 voxel max, gradient 0.05 mean on validation voxels).
    #[arg(long)]
    no_target: bool,
    /// The band (air within this distance of the wall, mm) where samples concentrate
    /// and accuracy is measured.
    #[arg(long, default_value_t = 20.0)]
    band_mm: f64,
    /// Fast model only: weight of the gradient term in the loss (0: distance MSE only;
    /// 1, the default, weighs a gradient error of 1 like a distance error of one voxel).
    /// On CThead in 60 s with the default shape, 1 lowers the band's gradient error
    /// 0.101 -> 0.085 and raises its distance error (p99 0.273 -> 0.311 voxel, max
    /// 0.356 -> 0.401); see `TrainSettings::gradient_weight`.
    #[arg(long, default_value_t = TrainSettings::default().gradient_weight)]
    gradient_weight: f64,
    /// Fast model only: fraction of each batch drawn around the band voxels the model
    /// currently gets most wrong, in proportion to their squared error. On CThead in
    /// 60 s it lowers the largest error by about a fifth (0 turns it off).
    #[arg(long, default_value_t = TrainSettings::default().hard_fraction)]
    hard_fraction: f64,
    /// Fast model only: blocks of 4 x 4 x 4 voxels (132 bytes each) where the trained
    /// network's error is corrected exactly, the worst first; 0 stores the network
    /// alone. On CThead in 60 s, 4096 blocks (0.54 MB) take the band's largest error
    /// from 0.545 to 0.334 voxel.
    #[arg(long, default_value_t = DEFAULT_RESIDUAL.max_blocks)]
    residual_blocks: usize,
    /// Fast model only: correct the blocks holding a band voxel off by more than this,
    /// voxels.
    #[arg(long, default_value_t = DEFAULT_RESIDUAL.threshold_voxels)]
    residual_threshold: f64,
    /// Fast model only: the finest this many of its levels (default all 8) interpolate
    /// with quadratic B-splines (27 vertices a point, gradient continuous) instead of
    /// trilinearly (8). 0 with `--relu-smoothing 0` is the faster, rougher shape: on
    /// CThead in 60 s its band gradient error is 0.167 against the default's 0.099 (the
    /// 32-point query about 9.5 us either way), and CI's CThead demo came to 2.7 to
    /// 3.3 mm least clearance against 3.25 to 4.25 mm (d_safe 5 mm); see
    /// `FastConfig::default`.
    #[arg(long)]
    bspline_levels: Option<usize>,
    /// Fast model only: the head's ReLU is smoothed on this much either side of zero
    /// (pre-activation units; default 0.2; 0 is the plain ReLU), so its gradient does not
    /// jump where a unit switches: with 8 B-spline levels on CThead in 60 s, 0.2 takes
    /// the band's gradient error from 0.117 to 0.099.
    #[arg(long)]
    relu_smoothing: Option<f32>,
    /// Fast model only: each hashed level's table holds 2^this rows (10..=24; default
    /// 16), the coarser levels whose vertices fit it are stored densely. Each step up
    /// doubles the hashed levels' size: on CThead in 200 s, 16 is a 3.77 MB model with
    /// band gradient error 0.083, 18 a 10.8 MB one with 0.068 (fewer steps, as each
    /// step's table pass is larger); see `FastConfig::default`.
    #[arg(long)]
    log2_table_size: Option<u32>,
    /// Grid model only: how it interpolates between voxels (default trilinear). On
    /// CThead tricubic takes the band voxels' gradient error from 0.120 to 0 (there it
    /// is the reference, central differences) and the off-grid one from 0.085 to 0.092
    /// (the reference there blends the voxels' gradients trilinearly), at the same
    /// 29.6 MB; the 32-point query takes 3.7 instead of 1.4 us.
    #[arg(long, value_enum)]
    interpolation: Option<InterpolationArg>,
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

#[derive(clap::Args)]
struct TrainArgs {
    /// Distance volume written by `field-store sdf` (NIfTI, millimetres).
    #[arg(long, conflicts_with = "ct", required_unless_present = "ct")]
    sdf: Option<PathBuf>,
    /// A scan (.nii / .nii.gz or DICOM folder): run the default `sdf` pipeline first.
    #[arg(long)]
    ct: Option<PathBuf>,
    /// Model folder to write (weights.safetensors, manifest.json, eval.json).
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    training: TrainingArgs,
    /// Patient id recorded in the manifest.
    #[arg(long, default_value = "unassigned")]
    patient: String,
    /// Field id recorded in the manifest.
    #[arg(long, default_value = "airway")]
    field: String,
    /// Version recorded in the manifest (a store renumbers on publish).
    #[arg(long, default_value_t = 1)]
    version: u64,
}

#[derive(clap::Args)]
struct BuildArgs {
    /// The scan: .nii / .nii.gz or a DICOM folder.
    #[arg(long)]
    ct: PathBuf,
    #[arg(long)]
    patient: String,
    #[arg(long)]
    field: String,
    /// The store to publish into.
    #[arg(long)]
    store: PathBuf,
    /// The secret key that signs the new version (`keys generate`); its public half must be
    /// trusted by the followers.
    #[arg(long)]
    key: PathBuf,
    /// Key id recorded in the signature (default: the key file's stem).
    #[arg(long)]
    key_id: Option<String>,
    /// Make the new version the active one.
    #[arg(long)]
    activate: bool,
    /// Who builds it (recorded); defaults to $USER.
    #[arg(long)]
    by: Option<String>,
    #[command(flatten)]
    training: TrainingArgs,
    /// Print the published version as JSON at the end.
    #[arg(long)]
    json: bool,
}

#[derive(clap::Args)]
struct EvalArgs {
    /// Model folder.
    #[arg(long)]
    model: PathBuf,
    /// Distance volume to measure against (NIfTI from `field-store sdf`). With
    /// `--exact`, the volume the model was trained on: its own trilinear interpolation is
    /// measured beside the model, how far the voxel distance is from the exact one.
    #[arg(long)]
    sdf: PathBuf,
    /// Measure against this shape's exact distance instead (one of `phantom --shape`'s,
    /// the model trained on a scan of it): distance and gradient-angle errors per band of true
    /// distance, at `--off-grid` random points of the band.
    #[arg(long, value_parser = parse_shape)]
    exact: Option<ExactShape>,
    #[arg(long, default_value_t = 20.0)]
    band_mm: f64,
    /// Random off-grid points to evaluate besides every band voxel.
    #[arg(long, default_value_t = 200_000)]
    off_grid: usize,
    /// Where to write the table as JSON (default: <model>/eval.json, or
    /// <model>/eval-exact.json with `--exact`).
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(clap::Args)]
struct QueryArgs {
    /// Model folder.
    #[arg(long)]
    model: PathBuf,
    /// CSV of x,y,z rows in metres (patient frame); `-` reads stdin.
    #[arg(long)]
    points: PathBuf,
    /// Output CSV of x,y,z,d,gx,gy,gz rows (default stdout).
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(clap::Args)]
struct SeriesArgs {
    /// A DICOM folder, e.g. a PACS export with a DICOMDIR.
    #[arg(long)]
    ct: PathBuf,
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum ReferenceArg {
    Isosurface,
    VoxelBoxes,
}

#[derive(clap::Args)]
struct SdfArgs {
    /// The scan: a .nii / .nii.gz file or a DICOM folder (its only CT volume series,
    /// or the one `--series` names).
    #[arg(long)]
    ct: PathBuf,
    /// Output NIfTI file (.nii or .nii.gz).
    #[arg(long)]
    out: PathBuf,
    /// Pick this series when the DICOM folder holds several.
    #[arg(long)]
    series: Option<String>,
    /// Voxels below this value (HU) are air.
    #[arg(long, default_value_t = DEFAULT_AIR_THRESHOLD_HU, allow_negative_numbers = true)]
    threshold_hu: f32,
    /// Keep air pockets that are not connected to the outside of the head.
    #[arg(long)]
    keep_enclosed_air: bool,
    /// Morphological opening of the air, voxels (removes thin air spurs).
    #[arg(long, default_value_t = 0)]
    open_voxels: usize,
    /// Morphological closing of the air, voxels (fills tissue specks in air).
    #[arg(long, default_value_t = 0)]
    close_voxels: usize,
    /// Crop to a box in the patient frame, millimetres: xmin,ymin,zmin,xmax,ymax,zmax.
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    roi_mm: Option<Vec<f64>>,
    /// What the distance is measured to: the scan's wall (its threshold isosurface,
    /// exact in the band fields learn), or the tissue voxels' boxes (the wall halfway
    /// between voxel centres; needed for --stochastic, --open-voxels, --close-voxels).
    #[arg(long, value_enum, default_value_t = ReferenceArg::Isosurface)]
    reference: ReferenceArg,
    /// Use the stochastic distance transform with this many realisations.
    #[arg(long)]
    stochastic: Option<usize>,
    /// Probability of keeping a voxel in each stochastic realisation.
    #[arg(long, default_value_t = 0.5)]
    stochastic_keep: f64,
    /// Also write <out>-axial.png and <out>-sagittal.png to check the result by eye.
    #[arg(long)]
    png: bool,
}

#[derive(clap::Args)]
struct PhantomArgs {
    /// Output NIfTI file (.nii or .nii.gz).
    #[arg(long)]
    out: PathBuf,
    /// Voxels along x, y, z (default: the small phantom, 100,130,100).
    #[arg(long, value_delimiter = ',')]
    dims: Option<Vec<usize>>,
    /// Noise standard deviation, HU.
    #[arg(long, default_value_t = 12.0)]
    noise_hu: f32,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Instead of the head, a shape whose distance is known exactly (an 80 mm cube of
    /// soft tissue around an air lumen), for `eval --exact` to judge the pipeline by:
    /// tube, bend, bifurcation, slit, septum or sphere (`ct-volume/src/exact.rs`; the
    /// sphere's air is enclosed, so read it with `sdf --keep-enclosed-air`).
    #[arg(long, value_parser = parse_shape, conflicts_with = "dims")]
    shape: Option<ExactShape>,
    /// The shape's voxel steps along x, y, z, millimetres.
    #[arg(long, value_delimiter = ',', default_value = "0.5,0.5,1.25", requires = "shape")]
    spacing_mm: Vec<f64>,
}

/// An exact-geometry shape by name (`ct_volume::exact::ExactShape`).
fn parse_shape(name: &str) -> Result<ExactShape, String> {
    ExactShape::from_name(name).ok_or_else(|| {
        let names: Vec<&str> = ExactShape::ALL.iter().map(|s| s.name()).collect();
        format!("no shape {name:?}; the shapes are {}", names.join(", "))
    })
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        // Colour only on a terminal: journald and the tests read plain lines.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .init();
    let cli = Cli::parse();
    let zenoh = cli.zenoh;
    let result = match cli.command {
        Command::Sdf(args) => sdf(args),
        Command::Series(args) => series(args),
        Command::Phantom(args) => phantom(args),
        Command::Train(args) => train(args),
        Command::Eval(args) => eval(args),
        Command::Query(args) => query(args),
        Command::Keys(command) => keys(command),
        Command::Mirror(args) => mirror(&zenoh, args),
        Command::Numbering(args) => numbering(args),
        Command::Sign(args) => sign(args),
        Command::Serve(args) => serve(&zenoh, args),
        Command::Build(args) => build(args),
        Command::Import(args) => field_store::catalogue::import(&args),
        Command::List(args) => field_store::catalogue::list(&args),
        Command::Show(args) => field_store::catalogue::show(&args),
        Command::Activate(args) => field_store::catalogue::activate(&args),
        Command::Verify(args) => field_store::catalogue::verify(&args),
        Command::Export(args) => field_store::catalogue::export(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn serve(zenoh: &proto::net::ZenohArgs, args: ServeArgs) -> anyhow::Result<()> {
    use field_store::serve::{Catalogue, REFRESH};
    use std::sync::{Arc, RwLock};
    let load = |previous: &Catalogue| -> anyhow::Result<Catalogue> {
        match (&args.store, &args.models) {
            (Some(dir), _) => {
                let store = field_store::store::Store::open(dir)?;
                Catalogue::from_store(&store, previous)
            }
            (None, Some(dir)) => {
                let catalogue = Catalogue::scan(dir)?;
                anyhow::ensure!(!catalogue.is_empty(), "no intact model folder below {}", dir.display());
                Ok(catalogue)
            }
            (None, None) => anyhow::bail!("give --store or --models"),
        }
    };
    let first = load(&Catalogue::default())?;
    let served = Arc::new(RwLock::new(first.clone()));
    let session = proto::net::open_session(zenoh)?;
    let _queryables = field_store::serve::declare(&session, served.clone())?;
    println!("serving  {} field versions", first.len());
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGTERM, stop.clone())?;
    signal_hook::flag::register(signal_hook::consts::SIGINT, stop.clone())?;
    let mut current = first;
    let mut last_refresh = Instant::now();
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(50));
        if args.store.is_none() || last_refresh.elapsed() < REFRESH {
            continue;
        }
        last_refresh = Instant::now();
        match load(&current) {
            Ok(next) if next != current => {
                let changes = next.changes_since(&current, proto::validate::wall_clock_ns());
                *served.write().unwrap_or_else(|p| p.into_inner()) = next.clone();
                field_store::serve::announce(&session, &changes);
                current = next;
            }
            Ok(_) => {}
            // Keep serving what was there; say why the refresh failed.
            Err(e) => tracing::warn!("store refresh failed, serving the previous catalogue: {e:#}"),
        }
    }
    Ok(())
}

fn keys(command: KeysCommand) -> anyhow::Result<()> {
    use field_store::keys;
    match command {
        KeysCommand::List { dir, json } => {
            let listed = keys::list(&dir)?;
            if json {
                println!("{}", serde_json::to_string(&listed)?);
            }
            for k in listed.iter().filter(|_| !json) {
                let state = if k.can_sign {
                    "signs"
                } else if k.retired {
                    "retired"
                } else {
                    "verify only"
                };
                println!("{:<24} {:<12} {}", k.name, state, k.public_key_hex);
            }
        }
        KeysCommand::Generate { dir, name } => {
            let (secret, public) = keys::generate(&dir, &name)?;
            println!("secret   {}", secret.display());
            println!("public   {}", public.display());
        }
        KeysCommand::Rotate { dir, retire, name } => {
            let (secret, public) = keys::rotate(&dir, &retire, &name)?;
            println!("secret   {}", secret.display());
            println!("public   {} (trust it at every follower and store)", public.display());
            println!("retired  {} (its .pub stays, for the versions it signed)", retire);
        }
    }
    Ok(())
}

fn mirror(zenoh: &proto::net::ZenohArgs, args: MirrorArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.every_s.is_finite() && args.every_s > 0.0, "--every-s must be positive");
    anyhow::ensure!(args.timeout_s.is_finite() && args.timeout_s > 0.0, "--timeout-s must be positive");
    let trusted = args.trust.keys()?;
    let numbering = field_store::store::Store::open(&args.store)?.numbering()?;
    anyhow::ensure!(
        numbering.of > 1,
        "{} numbers every version ({}); give each mirrored store its own slot first \
         (`field-store numbering --store DIR --slot K --of N`)",
        args.store.display(),
        numbering.describe()
    );
    let session = proto::net::open_session(zenoh)?;
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGTERM, stop.clone())?;
    signal_hook::flag::register(signal_hook::consts::SIGINT, stop.clone())?;
    let timeout = Duration::from_secs_f64(args.timeout_s);
    println!("mirroring into {} ({})", args.store.display(), numbering.describe());
    loop {
        let report = field_store::mirror::mirror_once(&session, &args.store, &trusted, timeout)?;
        if args.json {
            println!("{}", serde_json::to_string(&report)?);
        } else if args.once || !report.pulled.is_empty() || !report.clean() {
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
        if args.once {
            anyhow::ensure!(report.clean(), "the mirror pass found conflicts or failed pulls (above)");
            return Ok(());
        }
        let next = Instant::now() + Duration::from_secs_f64(args.every_s);
        while Instant::now() < next {
            if stop.load(std::sync::atomic::Ordering::Relaxed) {
                return Ok(());
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

fn numbering(args: NumberingArgs) -> anyhow::Result<()> {
    let store = field_store::store::Store::open(&args.store)?;
    if let (Some(slot), Some(of)) = (args.slot, args.of) {
        let numbering = field_store::numbering::Numbering::new(slot, of).map_err(anyhow::Error::msg)?;
        store.set_numbering(numbering)?;
    }
    println!("numbering {}", store.numbering()?.describe());
    Ok(())
}

fn sign(args: SignArgs) -> anyhow::Result<()> {
    let key_id = match args.key_id {
        Some(id) => id,
        None => args.key.file_stem().and_then(|s| s.to_str()).unwrap_or_default().to_owned(),
    };
    let manifest = field_store::keys::sign_model(&args.model, &args.key, &key_id)?;
    println!("signed   {} with key `{key_id}`", manifest.field);
    Ok(())
}

fn series(args: SeriesArgs) -> anyhow::Result<()> {
    let found = ct_volume::dicom::list_series(&args.ct)?;
    anyhow::ensure!(!found.is_empty(), "{}: no DICOM files found", args.ct.display());
    for s in &found {
        let marker = if s.volume { "volume" } else { "-" };
        println!("{marker:<7} {s}");
    }
    Ok(())
}

fn sdf(args: SdfArgs) -> anyhow::Result<()> {
    let start = Instant::now();
    let (scan, report) = if args.ct.is_dir() {
        ct_volume::dicom::read_series(&args.ct, args.series.as_deref())?
    } else {
        ct_volume::load_scan(&args.ct)?
    };
    let read_s = start.elapsed().as_secs_f64();
    let s = scan.affine.spacing().map(|v| v * 1e3);
    println!("read     {} ({} file(s)) in {read_s:.2} s", report.source, report.files);
    println!(
        "         {} x {} x {} voxels, spacing {:.3} x {:.3} x {:.3} mm",
        scan.dims[0], scan.dims[1], scan.dims[2], s[0], s[1], s[2]
    );
    for note in &report.notes {
        println!("         note: {note}");
    }
    if let Some(v) = &args.roi_mm {
        anyhow::ensure!(v.len() == 6, "--roi-mm takes 6 numbers (xmin,ymin,zmin,xmax,ymax,zmax), got {}", v.len());
    }
    let roi = args.roi_mm.map(|v| RegionOfInterest {
        min: [v[0] * 1e-3, v[1] * 1e-3, v[2] * 1e-3],
        max: [v[3] * 1e-3, v[4] * 1e-3, v[5] * 1e-3],
    });
    let settings = SdfSettings {
        mask: MaskSettings {
            threshold_hu: args.threshold_hu,
            outside_connected_only: !args.keep_enclosed_air,
            open_voxels: args.open_voxels,
            close_voxels: args.close_voxels,
        },
        roi,
        reference: match args.reference {
            ReferenceArg::Isosurface => DistanceReference::Isosurface,
            ReferenceArg::VoxelBoxes => DistanceReference::VoxelBoxes,
        },
        stochastic: args.stochastic.map(|realisations| StochasticParams {
            realisations,
            keep_probability: args.stochastic_keep,
            ..Default::default()
        }),
    };
    let result = scan_to_sdf(&scan, &settings)?;
    println!(
        "mask     threshold {} HU: {} air voxels, {:.1} mL of air; {} enclosed air voxels treated as tissue ({:.2} s)",
        args.threshold_hu,
        result.mask.air_voxels,
        result.mask.air_ml,
        result.mask.enclosed_air_removed,
        result.mask_seconds
    );
    let kind = match (result.wall_exact, settings.stochastic.is_some()) {
        (Some(band), _) => format!(
            "signed distance to the scan's isosurface (exact within {} mm in air, {} mm in tissue)",
            band.air_m * 1e3,
            band.tissue_m * 1e3
        ),
        (None, true) => "stochastic signed EDT to the tissue voxels' boxes".to_owned(),
        (None, false) => "exact signed EDT to the tissue voxels' boxes".to_owned(),
    };
    let (min, max) = result.sdf.data.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &d| (a.min(d), b.max(d)));
    println!("distance {kind}, {:.1} to {:.1} mm ({:.2} s)", min * 1e3, max * 1e3, result.distance_seconds);
    let start = Instant::now();
    let source_sha256 = ct_volume::source_sha256(&args.ct)?;
    let description = format!("{SOURCE_HASH_PREFIX}{source_sha256}");
    ct_volume::nifti_io::write_nifti_f32(&args.out, &result.sdf, 1e3, &description)?;
    println!("wrote    {} (float32, millimetres) in {:.2} s", args.out.display(), start.elapsed().as_secs_f64());
    let report_path = write_scan_report(&args.out, &ScanReport::new(&report, &source_sha256))?;
    println!("wrote    {} (the scan's report: {} note(s), for train --sdf)", report_path.display(), report.notes.len());
    if args.png {
        let stem = args.out.to_string_lossy().trim_end_matches(".gz").trim_end_matches(".nii").to_owned();
        let axial = most_interior_air_slice(&result.sdf);
        let sagittal = result.sdf.dims[0] / 2;
        for (plane, index, name) in [(Plane::Axial, axial, "axial"), (Plane::Sagittal, sagittal, "sagittal")] {
            let path = PathBuf::from(format!("{stem}-{name}.png"));
            write_slice_png(&path, &result.scan, &result.sdf, plane, index, 0.03)
                .with_context(|| format!("cannot write {}", path.display()))?;
            println!("picture  {} ({name} slice {index}; CT with the wall in red | distance 0..30 mm)", path.display());
        }
    }
    println!(
        "total    {:.2} s",
        read_s + result.mask_seconds + result.distance_seconds + start.elapsed().as_secs_f64()
    );
    Ok(())
}

fn phantom(args: PhantomArgs) -> anyhow::Result<()> {
    if let Some(shape) = args.shape {
        return exact_phantom(shape, &args);
    }
    let dims = match args.dims {
        Some(d) if d.len() == 3 => [d[0], d[1], d[2]],
        Some(d) => anyhow::bail!("--dims takes 3 numbers (x,y,z), got {}", d.len()),
        None => PhantomSettings::small().dims,
    };
    anyhow::ensure!(dims.iter().all(|&d| (8..=1024).contains(&d)), "--dims must be between 8 and 1024 per axis");
    let settings = PhantomSettings { dims, noise_hu: args.noise_hu, seed: args.seed };
    let start = Instant::now();
    let scan = head_phantom(&settings);
    ct_volume::nifti_io::write_nifti_i16(&args.out, &scan, "telefield head-and-neck phantom, HU")?;
    let s = settings.spacing().map(|v| v * 1e3);
    println!(
        "wrote {} ({} x {} x {} voxels, {:.3} x {:.3} x {:.3} mm, seed {}) in {:.2} s",
        args.out.display(),
        dims[0],
        dims[1],
        dims[2],
        s[0],
        s[1],
        s[2],
        args.seed,
        start.elapsed().as_secs_f64()
    );
    Ok(())
}

fn exact_phantom(shape: ExactShape, args: &PhantomArgs) -> anyhow::Result<()> {
    let spacing = match args.spacing_mm[..] {
        [x, y, z] => [x, y, z],
        _ => anyhow::bail!("--spacing-mm takes 3 numbers (x,y,z), got {}", args.spacing_mm.len()),
    };
    anyhow::ensure!(
        spacing.iter().all(|s| s.is_finite() && (0.1..=4.0).contains(s)),
        "--spacing-mm must be between 0.1 and 4 mm per axis, got {spacing:?}"
    );
    let settings = ct_volume::exact::ScannerSettings {
        spacing_m: spacing.map(|s| s * 1e-3),
        noise_hu: args.noise_hu,
        seed: args.seed,
    };
    let start = Instant::now();
    let scan = ct_volume::exact::scan(shape, &settings);
    ct_volume::nifti_io::write_nifti_i16(&args.out, &scan, &format!("telefield exact shape {shape}, HU"))?;
    println!(
        "wrote {} ({shape}: {} x {} x {} voxels, {:.3} x {:.3} x {:.3} mm, seed {}) in {:.2} s{}",
        args.out.display(),
        scan.dims[0],
        scan.dims[1],
        scan.dims[2],
        spacing[0],
        spacing[1],
        spacing[2],
        args.seed,
        start.elapsed().as_secs_f64(),
        if shape.is_enclosed() { "; its air is enclosed: read it with sdf --keep-enclosed-air" } else { "" }
    );
    Ok(())
}

/// Parses `60`, `60s`, `1.5m`, `500ms`.
fn parse_duration(text: &str) -> Result<Duration, String> {
    let t = text.trim();
    let (number, scale) = if let Some(v) = t.strip_suffix("ms") {
        (v, 1e-3)
    } else if let Some(v) = t.strip_suffix('s') {
        (v, 1.0)
    } else if let Some(v) = t.strip_suffix('m') {
        (v, 60.0)
    } else if let Some(v) = t.strip_suffix('h') {
        (v, 3600.0)
    } else {
        (t, 1.0)
    };
    let value: f64 = number.trim().parse().map_err(|_| format!("{text:?} is not a duration (e.g. 60s, 2m)"))?;
    if !(value.is_finite() && value > 0.0 && value * scale <= 7.0 * 86400.0) {
        return Err(format!("{text:?} must be more than zero and at most a week"));
    }
    Ok(Duration::from_secs_f64(value * scale))
}

fn train(args: TrainArgs) -> anyhow::Result<()> {
    let start = Instant::now();
    let model_name = clap::ValueEnum::to_possible_value(&args.training.model).expect("no model value is skipped");
    anyhow::ensure!(
        args.training.interpolation.is_none() || args.training.model == ModelArg::Grid,
        "--interpolation applies to --model grid only, not --model {}",
        model_name.get_name()
    );
    anyhow::ensure!(
        args.training.log2_table_size.is_none() || args.training.model == ModelArg::Fast,
        "--log2-table-size applies to --model fast only, not --model {}",
        model_name.get_name()
    );
    // The scan's notes go into the manifest: from the report beside the volume, or
    // from reading the scan here.
    let (volume, scan_notes, wall) = match (&args.sdf, &args.ct) {
        (Some(path), _) => {
            let volume = read_sdf(path)?;
            let notes = match &volume.source_scan_sha256 {
                Some(sha) => read_scan_notes(path, sha)?,
                None => None,
            };
            if notes.is_none() {
                println!("         no scan report beside {}: the manifest carries no scan notes", path.display());
            }
            (volume, notes.unwrap_or_default(), None)
        }
        (None, Some(ct)) => {
            let (scan, report) = ct_volume::load_scan(ct)?;
            let source_sha256 = ct_volume::source_sha256(ct)?;
            // A NIfTI written from another scan (the demo's) carries that scan's notes in
            // a report beside it.
            let mut notes =
                if ct.is_file() { read_scan_notes(ct, &source_sha256)?.unwrap_or_default() } else { Vec::new() };
            notes.extend(report.notes);
            let result = scan_to_sdf(&scan, &SdfSettings::default())?;
            let mut volume = SdfVolume::new(result.sdf, Some(source_sha256))?;
            volume.wall_exact = result.wall_exact;
            (volume, notes, result.wall)
        }
        (None, None) => unreachable!("clap requires --sdf or --ct"),
    };
    for note in &scan_notes {
        println!("scan     note: {note}");
    }
    anyhow::ensure!(
        args.training.band_mm.is_finite() && args.training.band_mm > 0.0,
        "--band-mm must be a positive number of millimetres, got {}",
        args.training.band_mm
    );
    let source_scan_sha256 = volume.source_scan_sha256.clone().ok_or_else(|| {
        anyhow::anyhow!(
            "the distance volume does not name its source scan (its NIfTI description lacks `{SOURCE_HASH_PREFIX}`); \
             make it with `field-store sdf` or train with --ct"
        )
    })?;
    let field_ref =
        proto::FieldRef { patient_id: args.patient.clone(), field_id: args.field.clone(), version: args.version };
    let [nx, ny, nz] = volume.dims;
    println!(
        "volume   {nx} x {ny} x {nz} voxels, {} band voxels (air within {} mm) ({:.2} s)",
        volume.band_voxels(args.training.band_mm * 1e-3).len(),
        args.training.band_mm,
        start.elapsed().as_secs_f64()
    );
    let model = match args.training.model {
        ModelArg::Fast => {
            let mut config = FastConfig::for_voxel_size(volume.voxel_size());
            if let Some(levels) = args.training.bspline_levels {
                config.encoding.bspline_levels = levels;
            }
            if let Some(c) = args.training.relu_smoothing {
                config.relu_smoothing = c;
            }
            if let Some(bits) = args.training.log2_table_size {
                config.encoding.log2_table_size = bits;
            }
            ModelChoice::Fast(config)
        }
        ModelArg::Mlp => ModelChoice::Mlp(MlpConfig::default()),
        ModelArg::Grid => ModelChoice::Grid(match args.training.interpolation {
            Some(InterpolationArg::Tricubic) => GridInterpolation::Tricubic,
            Some(InterpolationArg::Trilinear) | None => GridInterpolation::Trilinear,
        }),
    };
    let settings = TrainSettings {
        band_m: args.training.band_mm * 1e-3,
        budget: args.training.budget,
        max_steps: args.training.max_steps,
        target: (!args.training.no_target).then(AccuracyTarget::default),
        seed: args.training.seed,
        gradient_weight: args.training.gradient_weight,
        hard_fraction: args.training.hard_fraction,
        residual: (args.training.residual_blocks > 0).then_some(ResidualSettings {
            threshold_voxels: args.training.residual_threshold,
            max_blocks: args.training.residual_blocks,
        }),
        batch: if args.training.model == ModelArg::Mlp { 4096 } else { TrainSettings::default().batch },
        ..Default::default()
    };
    let bar = indicatif::ProgressBar::new(args.training.budget.as_millis() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("train    [{bar:30}] {elapsed:>4} / budget {msg}")
            .expect("a valid template")
            .progress_chars("=> "),
    );
    let (field, summary) = neural_field::train::train(&volume, &model, &settings, |p| {
        bar.set_position(p.elapsed.as_millis() as u64);
        let v = p.validation;
        bar.set_message(format!(
            "step {} loss {:.4} mm^2, validation {:.3} / {:.3} voxel mean / max, gradient {:.4}",
            p.step, p.loss_mm2, v.distance_mean_voxels, v.distance_max_voxels, v.gradient_mean
        ));
    })?;
    bar.finish_and_clear();
    let why = match summary.stop {
        StopReason::TargetReached => "accuracy target reached",
        StopReason::Budget => "budget spent",
        StopReason::StepLimit => "step limit reached",
        StopReason::NothingToTrain => "nothing to train",
    };
    println!(
        "trained  {:?} model: {why} after {:.1} s, {} steps, {:.1} M samples, {} threads",
        field.kind(),
        summary.seconds,
        summary.steps,
        summary.samples as f64 / 1e6,
        summary.threads
    );
    if let Some(fit) = summary.residual {
        println!("         {}", fit.describe());
    }
    // Certified against the scan's wall where the scan is at hand (train --ct, build):
    // a volume read from a file is only its own reference.
    let eval_settings = EvalSettings { band_m: settings.band_m, ..Default::default() };
    let report = match &wall {
        Some(wall) => neural_field::eval::evaluate_against_wall(&field, &volume, wall, &eval_settings),
        None => evaluate(&field, &volume, &eval_settings),
    };
    print!("{}", report.table());
    let info = neural_field::artifact::ModelInfo {
        field: field_ref,
        source_scan_sha256,
        scan_notes: proto::validate::manifest_scan_notes(&scan_notes),
        accuracy: Some(report.accuracy()),
    };
    let manifest = neural_field::save_model(&args.out, &field, &info)?;
    let eval_path = args.out.join("eval.json");
    std::fs::write(&eval_path, serde_json::to_vec_pretty(&report)?)
        .with_context(|| format!("cannot write {}", eval_path.display()))?;
    println!(
        "wrote    {} ({} for {}, weights {:.2} MB, sha256 {})",
        args.out.display(),
        neural_field::artifact::MANIFEST_FILE,
        manifest.field,
        manifest.payloads[0].size_bytes as f64 / 1e6,
        &manifest.payloads[0].sha256[..16]
    );
    Ok(())
}

/// `train` into a scratch folder inside the store, `sign`, then `import` as the next
/// version. Two builds of the same field at once pick the same number; the second
/// publish is then refused (versions are immutable) and nothing stored changes.
fn build(args: BuildArgs) -> anyhow::Result<()> {
    let store = field_store::store::Store::open(&args.store)?;
    let version = store.next_version(&args.patient, &args.field)?;
    drop(store);
    let scratch = args.store.join("objects/tmp").join(format!("build-{}-{}", std::process::id(), version));
    let train_args = TrainArgs {
        sdf: None,
        ct: Some(args.ct.clone()),
        out: scratch.clone(),
        training: args.training.clone(),
        patient: args.patient.clone(),
        field: args.field.clone(),
        version,
    };
    let result = (|| -> anyhow::Result<()> {
        train(train_args)?;
        let key_id = match &args.key_id {
            Some(id) => id.clone(),
            None => args.key.file_stem().and_then(|s| s.to_str()).unwrap_or_default().to_owned(),
        };
        field_store::keys::sign_model(&scratch, &args.key, &key_id)?;
        let secret = field_store::keys::read_secret(&args.key)?;
        let own = proto::signing::trusted_key(&key_id, &proto::signing::public_key_hex(&secret))?;
        let store = field_store::store::Store::open(&args.store)?;
        let by = args.by.clone().unwrap_or_else(|| std::env::var("USER").unwrap_or_else(|_| "unknown".into()));
        let (_, record) = store.publish(&scratch, &[own], &by)?;
        println!("stored   {} (signed by {key_id})", record.field);
        if args.activate {
            let a = store.activate(&record.field, &by)?;
            println!("active   {} (was {})", record.field, a.previous.map_or("none".into(), |v| format!("v{v}")));
        }
        if args.json {
            println!("{}", serde_json::json!({ "version": record, "activated": args.activate }));
        }
        Ok(())
    })();
    let _ = std::fs::remove_dir_all(&scratch);
    result
}

fn eval(args: EvalArgs) -> anyhow::Result<()> {
    if let Some(shape) = args.exact {
        return eval_exact(shape, &args);
    }
    let (field, manifest) = neural_field::load_model(&args.model)?;
    let volume = read_sdf(&args.sdf)?;
    if let Some(hash) = &volume.source_scan_sha256 {
        if *hash != manifest.source_scan_sha256 {
            println!(
                "note     the model was built from scan {} but the volume comes from scan {}",
                &manifest.source_scan_sha256[..16],
                &hash[..16]
            );
        }
    }
    anyhow::ensure!(args.band_mm.is_finite() && args.band_mm > 0.0, "--band-mm must be positive, got {}", args.band_mm);
    let report = evaluate(
        &field,
        &volume,
        &EvalSettings { band_m: args.band_mm * 1e-3, off_grid_points: args.off_grid, ..Default::default() },
    );
    print!("{}", report.table());
    let path = args.json.unwrap_or_else(|| args.model.join("eval.json"));
    std::fs::write(&path, serde_json::to_vec_pretty(&report)?)
        .with_context(|| format!("cannot write {}", path.display()))?;
    println!("wrote    {} ({:.1} s)", path.display(), report.seconds);
    Ok(())
}

/// `eval --exact`: the model (and the distance volume, when given) against the shape.
fn eval_exact(shape: ExactShape, args: &EvalArgs) -> anyhow::Result<()> {
    use neural_field::exact_eval::{evaluate_exact, ExactEvalSettings};
    anyhow::ensure!(args.band_mm.is_finite() && args.band_mm > 0.0, "--band-mm must be positive, got {}", args.band_mm);
    let (field, manifest) = neural_field::load_model(&args.model)?;
    let volume = read_sdf(&args.sdf)?;
    let settings = ExactEvalSettings { band_m: args.band_mm * 1e-3, points: args.off_grid, ..Default::default() };
    let (bounds, spacing) = (volume.bounds(), volume.spacing);
    let model = evaluate_exact(&field, shape, bounds, spacing, &settings);
    print!("model {}\n{}", manifest.field, model.table());
    let grid = evaluate_exact(&neural_field::GridField::new(volume), shape, bounds, spacing, &settings);
    print!("distance volume {} (trilinear)\n{}", args.sdf.display(), grid.table());
    let reports = [model, grid];
    let path = args.json.clone().unwrap_or_else(|| args.model.join("eval-exact.json"));
    std::fs::write(&path, serde_json::to_vec_pretty(&reports)?)
        .with_context(|| format!("cannot write {}", path.display()))?;
    println!("wrote    {}", path.display());
    Ok(())
}

fn query(args: QueryArgs) -> anyhow::Result<()> {
    let (field, _) = neural_field::load_model(&args.model)?;
    let points = if args.points.as_os_str() == "-" {
        read_points(std::io::stdin().lock(), "stdin")?
    } else {
        let file =
            std::fs::File::open(&args.points).with_context(|| format!("cannot open {}", args.points.display()))?;
        read_points(std::io::BufReader::new(file), &args.points.display().to_string())?
    };
    match &args.out {
        Some(path) => {
            let file = std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
            write_answers(&field, &points, std::io::BufWriter::new(file))
        }
        None => write_answers(&field, &points, std::io::stdout().lock()),
    }
}

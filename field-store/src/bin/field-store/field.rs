//! The field's commands: `train` and `build` (the pipeline, `field_store::pipeline`,
//! with a printer of its events), `eval` (Table I, or against an exact shape) and
//! `query`.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use ct_volume::exact::ExactShape;
use field_store::model::{read_points, read_sdf, write_answers};
use field_store::pipeline::{BuildJob, FieldSource, ModelSpec, PipelineEvent, TrainJob};
use field_training::eval::{evaluate, EvalSettings};
use field_training::residual_fit::{ResidualSettings, DEFAULT_RESIDUAL};
use field_training::train::{AccuracyTarget, StopReason, TrainSettings};
use neural_field::reference::MlpConfig;
use neural_field::GridInterpolation;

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
    /// from 0.545 to 0.334 voxel. A larger band may store more: see
    /// `--residual-band-voxels-per-block`.
    #[arg(long, default_value_t = DEFAULT_RESIDUAL.max_blocks)]
    residual_blocks: usize,
    /// Fast model only: the residual's capacity follows the band, a block per this many
    /// band voxels where that is more than `--residual-blocks` (the large phantom's
    /// 19.4 M band voxels: 9472 blocks); 0 keeps `--residual-blocks` whatever the band.
    #[arg(long, default_value_t = DEFAULT_RESIDUAL.band_voxels_per_block)]
    residual_band_voxels_per_block: usize,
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
pub struct TrainArgs {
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
pub struct BuildArgs {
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
pub struct EvalArgs {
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
    #[arg(long, value_parser = crate::scan::parse_shape)]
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
pub struct QueryArgs {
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

impl TrainingArgs {
    /// The model and the training settings these options ask for; options that do not
    /// apply to the chosen model are refused by name, before anything is read.
    fn spec(&self) -> anyhow::Result<(ModelSpec, TrainSettings)> {
        let model_name = clap::ValueEnum::to_possible_value(&self.model).expect("no model value is skipped");
        anyhow::ensure!(
            self.interpolation.is_none() || self.model == ModelArg::Grid,
            "--interpolation applies to --model grid only, not --model {}",
            model_name.get_name()
        );
        anyhow::ensure!(
            self.log2_table_size.is_none() || self.model == ModelArg::Fast,
            "--log2-table-size applies to --model fast only, not --model {}",
            model_name.get_name()
        );
        anyhow::ensure!(
            self.band_mm.is_finite() && self.band_mm > 0.0,
            "--band-mm must be a positive number of millimetres, got {}",
            self.band_mm
        );
        let model = match self.model {
            ModelArg::Fast => ModelSpec::Fast {
                bspline_levels: self.bspline_levels,
                relu_smoothing: self.relu_smoothing,
                log2_table_size: self.log2_table_size,
            },
            ModelArg::Mlp => ModelSpec::Mlp(MlpConfig::default()),
            ModelArg::Grid => ModelSpec::Grid(match self.interpolation {
                Some(InterpolationArg::Tricubic) => GridInterpolation::Tricubic,
                Some(InterpolationArg::Trilinear) | None => GridInterpolation::Trilinear,
            }),
        };
        let settings = TrainSettings {
            band_m: self.band_mm * 1e-3,
            budget: self.budget,
            max_steps: self.max_steps,
            target: (!self.no_target).then(AccuracyTarget::default),
            seed: self.seed,
            gradient_weight: self.gradient_weight,
            hard_fraction: self.hard_fraction,
            residual: (self.residual_blocks > 0).then_some(ResidualSettings {
                threshold_voxels: self.residual_threshold,
                max_blocks: self.residual_blocks,
                band_voxels_per_block: self.residual_band_voxels_per_block,
            }),
            batch: if self.model == ModelArg::Mlp { 4096 } else { TrainSettings::default().batch },
            ..Default::default()
        };
        Ok((model, settings))
    }
}

/// Prints the pipeline's events as `train` always has, with a progress bar over the
/// training budget.
struct Printer {
    bar: indicatif::ProgressBar,
}

impl Printer {
    fn new(budget: Duration) -> Self {
        let bar = indicatif::ProgressBar::new(budget.as_millis() as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template("train    [{bar:30}] {elapsed:>4} / budget {msg}")
                .expect("a valid template")
                .progress_chars("=> "),
        );
        Printer { bar }
    }

    fn show(&mut self, event: PipelineEvent) {
        match event {
            PipelineEvent::NoScanReport(path) => {
                println!("         no scan report beside {}: the manifest carries no scan notes", path.display())
            }
            PipelineEvent::ScanNote(note) => println!("scan     note: {note}"),
            PipelineEvent::Volume { dims: [nx, ny, nz], band_voxels, band_m, seconds } => println!(
                "volume   {nx} x {ny} x {nz} voxels, {band_voxels} band voxels (air within {} mm) ({seconds:.2} s)",
                band_m * 1e3
            ),
            PipelineEvent::Progress(p) => {
                self.bar.set_position(p.elapsed.as_millis() as u64);
                let v = p.validation;
                self.bar.set_message(format!(
                    "step {} loss {:.4} mm^2, validation {:.3} / {:.3} voxel mean / max, gradient {:.4}",
                    p.step, p.loss_mm2, v.distance_mean_voxels, v.distance_max_voxels, v.gradient_mean
                ));
            }
            PipelineEvent::Trained { field, summary } => {
                self.bar.finish_and_clear();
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
            }
            PipelineEvent::Certified(report) => print!("{}", report.table()),
            PipelineEvent::Saved { out, manifest } => println!(
                "wrote    {} ({} for {}, weights {:.2} MB, sha256 {})",
                out.display(),
                neural_field::artifact::MANIFEST_FILE,
                manifest.field,
                manifest.payloads[0].size_bytes as f64 / 1e6,
                &manifest.payloads[0].sha256[..16]
            ),
        }
    }
}

pub fn train(args: TrainArgs) -> anyhow::Result<()> {
    let (model, settings) = args.training.spec()?;
    let source = match (args.sdf, args.ct) {
        (Some(path), _) => FieldSource::Volume(path),
        (None, Some(ct)) => FieldSource::Scan(ct),
        (None, None) => unreachable!("clap requires --sdf or --ct"),
    };
    let job = TrainJob {
        source,
        model,
        settings,
        field: proto::FieldRef { patient_id: args.patient, field_id: args.field, version: args.version },
        out: args.out,
    };
    let mut printer = Printer::new(job.settings.budget);
    field_store::pipeline::train(&job, &mut |event| printer.show(event))?;
    Ok(())
}

pub fn build(args: BuildArgs) -> anyhow::Result<()> {
    let (model, settings) = args.training.spec()?;
    let key_id = args.key_id.unwrap_or_else(|| field_store::keys::default_key_id(&args.key));
    let job = BuildJob {
        store: args.store,
        scan: args.ct,
        model,
        settings,
        patient: args.patient,
        field: args.field,
        key: args.key,
        key_id,
        by: args.by.unwrap_or_else(crate::catalogue::operator),
        activate: args.activate,
    };
    let mut printer = Printer::new(job.settings.budget);
    let built = field_store::pipeline::build(&job, &mut |event| printer.show(event))?;
    println!("stored   {} (signed by {})", built.record.field, job.key_id);
    if let Some(a) = &built.activation {
        println!("active   {} (was {})", built.record.field, a.previous.map_or("none".into(), |v| format!("v{v}")));
    }
    if args.json {
        println!("{}", serde_json::json!({ "version": built.record, "activated": job.activate }));
    }
    Ok(())
}

pub fn eval(args: EvalArgs) -> anyhow::Result<()> {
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
    use field_training::exact_eval::{evaluate_exact, ExactEvalSettings};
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

pub fn query(args: QueryArgs) -> anyhow::Result<()> {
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
            write_answers(&field, &points, std::io::BufWriter::new(file), &path.display().to_string())?
        }
        None => write_answers(&field, &points, std::io::stdout().lock(), "stdout")?,
    }
    Ok(())
}

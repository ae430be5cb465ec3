//! `field-store`: command-line entry point; parsing and logging only, the work is in
//! the library.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;
use clap::{Parser, Subcommand};
use ct_volume::mask::{MaskSettings, RegionOfInterest, DEFAULT_AIR_THRESHOLD_HU};
use ct_volume::phantom::{head_phantom, PhantomSettings};
use distance_transform::stochastic::StochasticParams;
use field_store::picture::{most_interior_air_slice, write_slice_png, Plane};
use field_store::sdf::{scan_to_sdf, SdfSettings};

#[derive(Parser)]
#[command(version, about = "Telefield field store: patient field models and the scan-to-field pipeline")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Signed distance to the airway wall of a CT scan, as float32 NIfTI in millimetres.
    Sdf(SdfArgs),
    /// Write the built-in head-and-neck CT phantom as NIfTI (int16 HU).
    Phantom(PhantomArgs),
}

#[derive(clap::Args)]
struct SdfArgs {
    /// The scan: a .nii / .nii.gz file or a folder with one DICOM CT series.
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
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .init();
    let result = match Cli::parse().command {
        Command::Sdf(args) => sdf(args),
        Command::Phantom(args) => phantom(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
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
    let kind = if settings.stochastic.is_some() { "stochastic" } else { "exact" };
    let (min, max) = result.sdf.data.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &d| (a.min(d), b.max(d)));
    println!("distance {kind} signed EDT, {:.1} to {:.1} mm ({:.2} s)", min * 1e3, max * 1e3, result.distance_seconds);
    let start = Instant::now();
    ct_volume::nifti_io::write_nifti_f32(&args.out, &result.sdf, 1e3, "telefield signed distance, mm, + in air")?;
    println!("wrote    {} (float32, millimetres) in {:.2} s", args.out.display(), start.elapsed().as_secs_f64());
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

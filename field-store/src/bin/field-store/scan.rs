//! The scan's commands: `sdf` (a scan to its signed distance, with pictures), `series`
//! (a DICOM folder's series) and `phantom` (the built-in head or an exact shape, written
//! as a scan).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use ct_volume::exact::ExactShape;
use ct_volume::mask::{MaskSettings, RegionOfInterest, DEFAULT_AIR_THRESHOLD_HU};
use ct_volume::phantom::{head_phantom, PhantomSettings};
use distance_transform::stochastic::StochasticParams;
use field_store::model::{write_scan_report, ScanReport};
use field_store::picture::{most_interior_air_slice, write_slice_png, Plane};
use field_store::sdf::{scan_to_sdf, DistanceReference, SdfSettings};
use neural_field::sdf_volume::SOURCE_HASH_PREFIX;

#[derive(clap::Args)]
pub struct SeriesArgs {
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
pub struct SdfArgs {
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
pub struct PhantomArgs {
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
pub fn parse_shape(name: &str) -> Result<ExactShape, String> {
    ExactShape::from_name(name).ok_or_else(|| {
        let names: Vec<&str> = ExactShape::ALL.iter().map(|s| s.name()).collect();
        format!("no shape {name:?}; the shapes are {}", names.join(", "))
    })
}

pub fn series(args: SeriesArgs) -> anyhow::Result<()> {
    let found = ct_volume::dicom::list_series(&args.ct)?;
    anyhow::ensure!(!found.is_empty(), "{}: no DICOM files found", args.ct.display());
    for s in &found {
        let marker = if s.volume { "volume" } else { "-" };
        println!("{marker:<7} {s}");
    }
    Ok(())
}

pub fn sdf(args: SdfArgs) -> anyhow::Result<()> {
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

pub fn phantom(args: PhantomArgs) -> anyhow::Result<()> {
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

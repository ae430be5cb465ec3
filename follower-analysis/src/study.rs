//! `telefield study`: the closed-loop study on a scan or the phantom, written to a
//! folder: `study.json` (settings, tool, per-run metrics), one trajectory CSV per run
//! and, per `d_safe`, the tip paths on a sagittal CT slice (PNG) and clearance versus
//! time (SVG). The runs themselves are [`crate::runs`]; this is the shell around it.
//! The guided runs go through the follower's own core on the simulated UR5e
//! ([`crate::simulated_session`]) unless `--follower kinematic` asks for the guidance alone.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Duration;

use crate::primitive::{FitSettings, PrimitiveField};
use crate::report;
use crate::runs::{
    kinematic, region_voxels, route_region, run_study, tip_path, GuidanceKind, MakeFollower, StudyFields, StudyRun,
    StudySpec,
};
use ct_volume::mask::MaskSettings;
use ct_volume::phantom::{head_phantom, PhantomSettings};
use ct_volume::CtScan;
use field_training::eval::EvalSettings;
use field_training::train::{train, ModelChoice, TrainSettings};
use guidance::{GuidanceSettings, Tool};
use neural_field::fast::FastConfig;
use neural_field::SdfVolume;
use scripted_operator::{Route, ScriptSettings};
use serde_json::json;

use crate::simulated_session::SimulatedFollower;

/// Why the study did not run or write its folder: a bad option (named), a step that
/// failed (named, with its cause), or a run.
#[derive(Debug, thiserror::Error)]
pub enum StudyCommandError {
    #[error("{0}")]
    Option(String),
    #[error("{what}: {detail}")]
    Step { what: String, detail: String },
    #[error(transparent)]
    Runs(#[from] crate::runs::StudyError),
}

/// A failed step's error, named for what the study was doing.
trait Step<T> {
    fn step(self, what: impl Into<String>) -> Result<T, StudyCommandError>;
}

impl<T, E: std::fmt::Display> Step<T> for Result<T, E> {
    fn step(self, what: impl Into<String>) -> Result<T, StudyCommandError> {
        self.map_err(|e| StudyCommandError::Step { what: what.into(), detail: e.to_string() })
    }
}

impl<T> Step<T> for Option<T> {
    fn step(self, what: impl Into<String>) -> Result<T, StudyCommandError> {
        self.ok_or_else(|| StudyCommandError::Option(what.into()))
    }
}

/// Format name and version of `study.json`.
pub const STUDY_FORMAT: &str = "telefield-study/1";

#[derive(clap::Args, Debug)]
pub struct StudyArgs {
    /// The scan: a .nii / .nii.gz file or a folder with one DICOM CT series.
    #[arg(long, required_unless_present = "phantom", conflicts_with = "phantom")]
    pub ct: Option<PathBuf>,
    /// Use the built-in head phantom (small size) instead of a scan.
    #[arg(long)]
    pub phantom: bool,
    /// Output folder (created; files in it are replaced).
    #[arg(long)]
    pub out: PathBuf,
    /// The d_safe values to sweep, millimetres, comma separated.
    #[arg(long, default_value = "5,10,15,20")]
    pub d_safe_mm: String,
    /// Stick length and radius, millimetres, and its number of sample points.
    #[arg(long, default_value_t = 40.0)]
    pub tool_length_mm: f64,
    #[arg(long, default_value_t = 2.0)]
    pub tool_radius_mm: f64,
    #[arg(long, default_value_t = 16)]
    pub tool_samples: usize,
    /// Training budget of the learned field, seconds.
    #[arg(long, default_value_t = 30.0)]
    pub train_s: f64,
    /// Stop training after this many steps instead (repeatable runs).
    #[arg(long)]
    pub train_steps: Option<u64>,
    /// The route by hand, millimetres in the patient frame: start;mouth;pharynx[;push...],
    /// each x,y,z (default: found in the scan).
    #[arg(long)]
    pub route_mm: Option<String>,
    /// Air added in front of the scan's field of view, millimetres, so the tool can start
    /// outside the face (beyond the field of view everything counts as tissue).
    #[arg(long, default_value_t = 60.0)]
    pub pad_anterior_mm: f64,
    /// Control rate, Hz.
    #[arg(long, default_value_t = 500.0)]
    pub rate_hz: f64,
    /// Seed of the scripted operator and of training.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Which routes: `given` (the one found or given) or `all` (also its variants that
    /// push into corners, across the airway and deep: `crate::route::variants`).
    #[arg(long, default_value = "all", value_parser = ["given", "all"])]
    pub routes: String,
    /// How far across each sample's normal the ridge probes look, millimetres
    /// (`GuidanceSettings::probe_radius_m`).
    #[arg(long, default_value_t = GuidanceSettings::default().probe_radius_m * 1e3)]
    pub probe_radius_mm: f64,
    /// Samples within this of their margin are probed, millimetres; 0 turns the probes
    /// off (`GuidanceSettings::probe_band_m`).
    #[arg(long, default_value_t = GuidanceSettings::default().probe_band_m * 1e3)]
    pub probe_band_mm: f64,
    /// What carries the guided runs: `core`, the follower's own control step (supervisor,
    /// dense QP, UR5e inverse kinematics, joint-range check) on the simulated arm, or
    /// `kinematic`, the guidance's twist integrated exactly (the guidance alone).
    #[arg(long, default_value = "core", value_parser = ["core", "kinematic"])]
    pub follower: String,
}

/// Runs the study and writes its folder; returns the path of `study.json`.
pub fn run(args: &StudyArgs) -> Result<PathBuf, StudyCommandError> {
    let scene = StudyScene::load(args)?;
    let learned = LearnedField::train(args, &scene)?;
    // Offline: a slow step is never a reason to hold, so the results do not depend on the machine.
    let base = GuidanceSettings {
        time_limit_s: 1.0,
        field_error_m: learned.epsilon_m,
        probe_radius_m: args.probe_radius_mm * 1e-3,
        probe_band_m: args.probe_band_mm * 1e-3,
        ..Default::default()
    };
    base.validate().step("--probe-radius-mm / --probe-band-mm")?;
    std::fs::create_dir_all(args.out.join("runs")).step(format!("cannot create {}", args.out.display()))?;
    let script = ScriptSettings { seed: args.seed, ..Default::default() };
    let mut studied = StudiedRoutes::default();
    for (route_name, route) in &scene.routes {
        studied.study(args, &scene, &learned, &script, base, route_name, route)?;
    }
    let study = json!({
        "format": STUDY_FORMAT,
        "scan": {
            "source": scene.source, "sha256": scene.volume.source_scan_sha256, "dims": scene.volume.dims,
            "spacing_m": scene.volume.spacing, "anterior_air_padding_m": args.pad_anterior_mm * 1e-3,
        },
        "tool": {
            "kind": "stick", "length_m": scene.tool.length_m, "radius_m": scene.tool.radius_m,
            "samples": scene.tool.samples.len(),
        },
        "guidance_settings": {
            "eta_per_s": base.eta_per_s, "lambda": base.lambda, "mu_m2": base.mu_m2,
            "v_max_m_s": base.v_max_m_s, "w_max_rad_s": base.w_max_rad_s,
            "probe_radius_m": base.probe_radius_m, "probe_band_m": base.probe_band_m,
        },
        "clearance": "whole tool surface against the exact distance to the scan's threshold isosurface, \
            exact up to 5 mm beyond the largest d_safe (neural_field::ExactNearWall; guidance::clearance)",
        "follower": if args.follower == "core" {
            "the follower's core on the simulated UR5e (follower_analysis::simulated_session)"
        } else {
            "kinematic: the guidance's twist integrated exactly (crate::closed_loop::Kinematic)"
        },
        "rate_hz": args.rate_hz,
        "script": {
            "seed": script.seed,
            "duration_s": studied.every_run.first().map_or(0.0, |(_, r)| r.steps.len() as f64 / args.rate_hz),
        },
        "routes": studied.routes,
        "learned_field": learned.describe(),
        "runs": studied.records,
        "pictures": studied.pictures,
    });
    let path = args.out.join("study.json");
    std::fs::write(&path, serde_json::to_string_pretty(&study).step("writing study.json")? + "\n")
        .step(format!("cannot write {}", path.display()))?;
    let html = args.out.join("report.html");
    let page = report::HtmlReport {
        title: format!("Telefield study: {}", scene.source),
        summary: format!(
            "The closed-loop guidance study: one scripted operator on each route, with no guidance, the primitive \
             baseline and the implicit neural field, at each d_safe, judged against the scan's exact distance. The \
             learned field's certified error (epsilon) is {:.3} mm.",
            learned.epsilon_m * 1e3
        ),
        numbers: vec![
            ("runs".into(), studied.every_run.len().to_string()),
            ("routes".into(), scene.routes.len().to_string()),
            ("epsilon".into(), format!("{:.3} mm", learned.epsilon_m * 1e3)),
            ("rate".into(), format!("{} Hz", args.rate_hz)),
        ],
        figures: std::mem::take(&mut studied.figures),
    };
    std::fs::write(&html, page.html()).step(format!("cannot write {}", html.display()))?;
    println!("learned field: certified error (epsilon) {:.3} mm", learned.epsilon_m * 1e3);
    println!("report: {}", html.display());
    print_table(&studied.every_run);
    Ok(path)
}

/// What the study runs in: the d_safe sweep, the tool, the scan (padded in front of the
/// face), its wall and exact distance, and the routes.
struct StudyScene {
    d_safe_m: Vec<f64>,
    tool: Tool,
    scan: CtScan,
    source: String,
    wall: neural_field::WallField,
    volume: SdfVolume,
    routes: Vec<(String, Route)>,
}

impl StudyScene {
    fn load(args: &StudyArgs) -> Result<Self, StudyCommandError> {
        let d_safe_m = parse_list(&args.d_safe_mm, "--d-safe-mm")?.into_iter().map(|v| v * 1e-3).collect::<Vec<_>>();
        if d_safe_m.is_empty() {
            return Err(StudyCommandError::Option("--d-safe-mm needs at least one value".into()));
        }
        if !(50.0..=2000.0).contains(&args.rate_hz) {
            return Err(StudyCommandError::Option(format!("--rate-hz must be in 50..=2000, got {}", args.rate_hz)));
        }
        let tool = Tool::stick(args.tool_length_mm * 1e-3, args.tool_radius_mm * 1e-3, args.tool_samples)
            .step("the tool (--tool-length-mm, --tool-radius-mm, --tool-samples)")?;
        let (scan, source, scan_sha256) = match &args.ct {
            Some(path) => {
                let (scan, _) = ct_volume::load_scan(path).step(format!("cannot read {}", path.display()))?;
                let sha = ct_volume::source_sha256(path).step(format!("hashing {}", path.display()))?;
                (scan, path.display().to_string(), Some(sha))
            }
            None => (head_phantom(&PhantomSettings::small()), "phantom (small)".to_string(), None),
        };
        if !(0.0..=200.0).contains(&args.pad_anterior_mm) {
            return Err(StudyCommandError::Option(format!(
                "--pad-anterior-mm must be in 0..=200, got {}",
                args.pad_anterior_mm
            )));
        }
        let scan = pad_anterior(scan, args.pad_anterior_mm * 1e-3)?;
        let wall = neural_field::WallField::new(&scan, &MaskSettings::default()).step("the scan's wall")?;
        let mut volume = wall.volume().step("distance volume of the scan")?;
        volume.source_scan_sha256 = scan_sha256;
        let route = match &args.route_mm {
            Some(text) => parse_route(text)?,
            None => {
                let start_clearance = d_safe_m.iter().cloned().fold(0.0, f64::max) + tool.radius_m + 0.005;
                crate::route::find_route(&volume, tool.length_m, tool.radius_m + 0.002, start_clearance)
                    .step("finding the route in the scan (or give --route-mm)")?
            }
        };
        tracing::info!(?route, "route");
        let mut routes = crate::route::variants(&route);
        if args.routes == "given" {
            routes.truncate(1);
        }
        Ok(Self { d_safe_m, tool, scan, source, wall, volume, routes })
    }
}

/// The study's learned field, certified against the scan's wall as `field-store build`
/// certifies; S8's epsilon is its certified error, nothing added.
struct LearnedField {
    field: std::sync::Arc<dyn neural_field::DistanceField>,
    steps: u64,
    accuracy: field_training::eval::EvalReport,
    epsilon_m: f64,
}

impl LearnedField {
    fn train(args: &StudyArgs, scene: &StudyScene) -> Result<Self, StudyCommandError> {
        let budget = Duration::from_secs_f64(args.train_s.clamp(1.0, 3600.0));
        let settings = TrainSettings {
            budget: if args.train_steps.is_some() { Duration::from_secs(3600) } else { budget },
            max_steps: args.train_steps,
            target: None,
            seed: args.seed,
            report_every: Duration::from_secs(3600),
            ..Default::default()
        };
        let config = FastConfig::for_voxel_size(scene.volume.voxel_size());
        let (learned, summary) =
            train(&scene.volume, &ModelChoice::Fast(config), &settings, |_| {}).step("training the field")?;
        let accuracy =
            field_training::eval::evaluate_against_wall(&learned, &scene.volume, &scene.wall, &EvalSettings::default());
        let epsilon_m = accuracy.certified_error_m();
        tracing::info!(steps = summary.steps, epsilon_m, "learned field");
        Ok(Self { field: std::sync::Arc::new(learned), steps: summary.steps, accuracy, epsilon_m })
    }

    fn describe(&self) -> serde_json::Value {
        let a = &self.accuracy;
        json!({
            "model": "fast", "training_steps": self.steps,
            "distance_mean_voxels": a.on_voxels.distance_mean_voxels,
            "distance_max_voxels": a.on_voxels.distance_max_voxels,
            "distance_max_m": a.on_voxels.distance_max_m,
            "off_grid_distance_max_m": a.off_grid.distance_max_m,
            "certified_error_m": self.epsilon_m,
            "gradient_mean": a.on_voxels.gradient_mean,
        })
    }
}

/// Every route's runs, pictures and description, as `study.json` lists them.
#[derive(Default)]
struct StudiedRoutes {
    records: Vec<serde_json::Value>,
    pictures: Vec<serde_json::Value>,
    routes: Vec<serde_json::Value>,
    every_run: Vec<(String, StudyRun)>,
    /// The report's figures with their captions.
    figures: Vec<(String, String)>,
}

impl StudiedRoutes {
    /// The sweep on one route: each guidance at each d_safe, its trajectory CSV, and per
    /// d_safe the tip paths (PNG) and clearance over time (SVG).
    #[allow(clippy::too_many_arguments)] // the study's parts, each made once by `run`
    fn study(
        &mut self,
        args: &StudyArgs,
        scene: &StudyScene,
        learned: &LearnedField,
        script: &ScriptSettings,
        base: GuidanceSettings,
        route_name: &str,
        route: &Route,
    ) -> Result<(), StudyCommandError> {
        let volume = &scene.volume;
        // Judged against the scan's wall, exactly up to 5 mm beyond the largest clearance
        // kept (where the surface is, the tool's radius on).
        let largest = scene.d_safe_m.iter().cloned().fold(0.0, f64::max) + scene.tool.radius_m;
        let truth = neural_field::ExactNearWall::new(&scene.wall, volume.clone(), largest + 0.005)
            .step("the judge of clearance")?;
        let region = route_region(route, volume, 0.01);
        let primitive =
            PrimitiveField::fit(volume, &FitSettings { region, max_spheres: 64, min_radius_m: 0.002, max_boxes: 8 });
        let counts = (primitive.spheres.len(), primitive.capsules.len(), primitive.boxes.len());
        let fields =
            StudyFields { truth: &truth, learned: learned.field.clone(), primitive: std::sync::Arc::new(primitive) };
        let reach_points = region_voxels(volume, &region);
        let spec = StudySpec {
            route: route.clone(),
            script: script.clone(),
            tool: scene.tool.clone(),
            base,
            d_safe_m: scene.d_safe_m.clone(),
            rate_hz: args.rate_hz,
        };
        let follower: &MakeFollower = if args.follower == "core" { &SimulatedFollower::for_study } else { &kinematic };
        let runs = run_study(&spec, &fields, &reach_points, follower)?;
        for run in &runs {
            let name = format!("runs/{route_name}-{}-d{}mm.csv", run.guidance.name(), (run.d_safe_m * 1e3).round());
            write_trajectory(&args.out.join(&name), run)?;
            let m = &run.metrics;
            self.records.push(json!({
                "route": route_name,
                "guidance": run.guidance.name(),
                "d_safe_m": run.d_safe_m,
                "trajectory": name,
                "penetrations": m.penetrations,
                "max_depth_m": m.max_depth_m,
                "min_clearance_m": m.min_clearance_m,
                "margin_shortfall_m": m.margin_shortfall_m,
                "tracking_mean_m": m.tracking_mean_m,
                "tracking_max_m": m.tracking_max_m,
                "held_steps": m.held_steps,
                "recovery_steps": m.recovery_steps,
                "steps": m.steps,
                "route_reach": m.route_reach,
                "reach": run.reach,
            }));
        }
        for &d_safe in &scene.d_safe_m {
            let of = |kind: GuidanceKind| runs.iter().find(|r| r.guidance == kind && r.d_safe_m == d_safe);
            let set: Vec<&StudyRun> = GuidanceKind::ALL.iter().filter_map(|&k| of(k)).collect();
            let mm = (d_safe * 1e3).round();
            let png = format!("trajectory-{route_name}-d{mm}mm.png");
            let svg = format!("clearance-{route_name}-d{mm}mm.svg");
            let tips: Vec<_> =
                set.iter().map(|run| (tip_path(&scene.tool, &run.steps), colour(run.guidance).0)).collect();
            let paths: Vec<_> = tips.iter().map(|(path, c)| (path.as_slice(), *c)).collect();
            write_paths_png(&args.out.join(&png), &scene.scan, volume, &paths, route.pharynx[0])?;
            let clearance = clearance_figure(&set, d_safe, route_name)?;
            std::fs::write(args.out.join(&svg), &clearance).step(format!("cannot write {svg}"))?;
            self.pictures
                .push(json!({"route": route_name, "d_safe_m": d_safe, "trajectory_png": png, "clearance_svg": svg}));
            let named: Vec<_> = set.iter().zip(&tips).map(|(run, (path, _))| (run.guidance, path.as_slice())).collect();
            let paths: Vec<_> = named
                .iter()
                .map(|(kind, points)| report::TipPath { label: kind.name(), color: figure_colour(*kind), points })
                .collect();
            let title = format!("Route {route_name}, d_safe {mm} mm: the tool tip, unguided and guided");
            self.figures.push((
                report::tip_paths_svg(&title, volume, route.pharynx, &paths).step("drawing the tip paths")?,
                format!(
                    "Route {route_name} at d_safe = {mm} mm: the tool tip's path of the same scripted operator with no \
                     guidance, the primitive baseline and the implicit neural field (INF), on the sagittal and coronal \
                     planes through the route's deepest point, over the scan's slices."
                ),
            ));
            self.figures.push((
                clearance,
                format!(
                    "Route {route_name} at d_safe = {mm} mm: the whole tool's least clearance against the scan's \
                     exact distance over time, per guidance."
                ),
            ));
        }
        self.figures.extend(per_d_safe_figures(route_name, &runs)?);
        self.routes.push(json!({
            "name": route_name,
            "start": route.start, "mouth": route.mouth, "pharynx": route.pharynx, "push_targets": route.push_targets,
            "region": {"min": region.min, "max": region.max, "voxels": reach_points.len()},
            "primitive": {
                "spheres": counts.0, "capsules": counts.1, "boxes": counts.2,
            },
        }));
        self.every_run.extend(runs.into_iter().map(|r| (route_name.to_owned(), r)));
        Ok(())
    }
}

/// The scan with `metres` of air (-1000 HU) added beyond its anterior (+y) face.
pub fn pad_anterior(scan: CtScan, metres: f64) -> Result<CtScan, StudyCommandError> {
    if metres <= 0.0 {
        return Ok(scan);
    }
    if !scan.affine.is_canonical() {
        return Err(StudyCommandError::Option(
            "--pad-anterior-mm needs a scan whose voxel axes run along the patient axes (give 0 to skip)".into(),
        ));
    }
    let [nx, ny, nz] = scan.dims;
    let extra = (metres / scan.affine.spacing()[1]).ceil() as usize;
    let rows = ny + extra;
    let mut data = vec![-1000.0f32; nx * rows * nz];
    for k in 0..nz {
        for j in 0..ny {
            let from = scan.index(0, j, k);
            let to = nx * (j + rows * k);
            data[to..to + nx].copy_from_slice(&scan.data[from..from + nx]);
        }
    }
    Ok(CtScan { dims: [nx, rows, nz], data, affine: scan.affine })
}

fn parse_list(text: &str, what: &str) -> Result<Vec<f64>, StudyCommandError> {
    text.split(',')
        .map(|v| {
            let x: f64 = v.trim().parse().step(format!("{what}: {v:?} is not a number"))?;
            if !x.is_finite() || x < 0.0 {
                return Err(StudyCommandError::Option(format!("{what}: {v:?} must be finite and not negative")));
            }
            Ok(x)
        })
        .collect()
}

/// `start;mouth;pharynx[;push...]`, each `x,y,z` in millimetres.
/// A route written `start;mouth;pharynx[;push...]`, each `x,y,z` in millimetres in the
/// patient frame (the `--route-mm` of `study` and `telefield demo`).
pub fn parse_route(text: &str) -> Result<Route, StudyCommandError> {
    let points = text
        .split(';')
        .map(|p| {
            let v = p.split(',').map(|x| x.trim().parse::<f64>()).collect::<Result<Vec<_>, _>>();
            match v {
                Ok(v) if v.len() == 3 && v.iter().all(|x| x.is_finite()) => Ok([v[0] * 1e-3, v[1] * 1e-3, v[2] * 1e-3]),
                _ => Err(StudyCommandError::Option(format!("--route-mm: {p:?} is not x,y,z in millimetres"))),
            }
        })
        .collect::<Result<Vec<_>, StudyCommandError>>()?;
    if points.len() < 3 {
        return Err(StudyCommandError::Option(format!(
            "--route-mm needs start;mouth;pharynx and optional push targets, got {} points",
            points.len()
        )));
    }
    Ok(Route { start: points[0], mouth: points[1], pharynx: points[2], push_targets: points[3..].to_vec() })
}

fn write_trajectory(path: &Path, run: &StudyRun) -> Result<(), StudyCommandError> {
    let mut text = String::from("t,px,py,pz,qx,qy,qz,qw\n");
    for s in &run.steps {
        let (p, q) = (s.position, s.orientation);
        writeln!(
            text,
            "{:.4},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6}",
            s.t_s, p[0], p[1], p[2], q[0], q[1], q[2], q[3]
        )
        .step("formatting a trajectory")?;
    }
    std::fs::write(path, text).step(format!("cannot write {}", path.display()))
}

/// Line colours per guidance: none red, primitive orange, INF green.
fn colour(kind: GuidanceKind) -> ([u8; 3], &'static str) {
    match kind {
        GuidanceKind::None => ([230, 40, 40], "#e62828"),
        GuidanceKind::Primitive => ([255, 160, 0], "#ffa000"),
        GuidanceKind::Inf => ([40, 210, 80], "#28d250"),
        GuidanceKind::InfOneRow => ([60, 120, 255], "#3c78ff"),
    }
}

/// The sagittal slice through `x_m` (CT grey, tissue wall in white) with each path
/// (patient frame, drawn in its colour) projected on it: superior up, anterior right.
pub fn write_paths_png(
    path: &Path,
    scan: &CtScan,
    volume: &SdfVolume,
    paths: &[(&[[f64; 3]], [u8; 3])],
    x_m: f64,
) -> Result<(), StudyCommandError> {
    let [nx, ny, nz] = volume.dims;
    let i = (volume.voxel_index([x_m, 0.0, 0.0])[0].round().max(0.0) as usize).min(nx - 1);
    let [_, sy, sz] = volume.spacing;
    let pixel_m = sy.min(sz).min(nz as f64 * sz / 500.0);
    let (width, height) = ((ny as f64 * sy / pixel_m).round() as usize, (nz as f64 * sz / pixel_m).round() as usize);
    let mut rgb = vec![0u8; width * height * 3];
    let same_grid = scan.dims == volume.dims;
    for py in 0..height {
        for px in 0..width {
            let j = (((px as f64 + 0.5) * pixel_m / sy) as usize).min(ny - 1);
            let k = nz - 1 - (((py as f64 + 0.5) * pixel_m / sz) as usize).min(nz - 1);
            let d = volume.get(i, j, k);
            let wall = [(1usize, 0usize), (0, 1)]
                .iter()
                .any(|&(dj, dk)| j + dj < ny && k + dk < nz && (volume.get(i, j + dj, k + dk) > 0.0) != (d > 0.0));
            let grey = if same_grid {
                ((scan.data[scan.index(i, j, k)] + 1000.0) / 2000.0 * 255.0).clamp(0.0, 255.0) as u8
            } else if d > 0.0 {
                0
            } else {
                128
            };
            let c = if wall { [255; 3] } else { [grey; 3] };
            rgb[(py * width + px) * 3..(py * width + px) * 3 + 3].copy_from_slice(&c);
        }
    }
    let to_pixel = |p: [f64; 3]| {
        let v = volume.voxel_index(p);
        ((v[1] + 0.5) * sy / pixel_m, height as f64 - (v[2] + 0.5) * sz / pixel_m)
    };
    for (points, c) in paths {
        for pair in points.windows(2) {
            draw_line(&mut rgb, width, height, to_pixel(pair[0]), to_pixel(pair[1]), *c);
        }
    }
    let file = std::io::BufWriter::new(std::fs::File::create(path).step(format!("cannot create {}", path.display()))?);
    let mut encoder = png::Encoder::new(file, width as u32, height as u32);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let writing = || format!("writing {}", path.display());
    encoder.write_header().step(writing())?.write_image_data(&rgb).step(writing())?;
    Ok(())
}

fn draw_line(rgb: &mut [u8], width: usize, height: usize, a: (f64, f64), b: (f64, f64), c: [u8; 3]) {
    let steps = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).clamp(1, 10_000);
    for s in 0..=steps {
        let t = s as f64 / steps as f64;
        let (x, y) = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
        if x >= 0.0 && y >= 0.0 && (x as usize) < width && (y as usize) < height {
            let at = ((y as usize) * width + x as usize) * 3;
            rgb[at..at + 3].copy_from_slice(&c);
        }
    }
}

/// The report's colour of a guidance: none red, primitive orange, INF green, INF one-row
/// blue.
fn figure_colour(kind: GuidanceKind) -> report::RgbColor {
    match kind {
        GuidanceKind::None => report::colors::NONE,
        GuidanceKind::Primitive => report::colors::PRIMITIVE,
        GuidanceKind::Inf => report::colors::INF,
        GuidanceKind::InfOneRow => report::colors::INF_ONE_ROW,
    }
}

/// Clearance (mm) over time (s) for each run, with `d_safe` and the tissue line.
fn clearance_figure(runs: &[&StudyRun], d_safe_m: f64, route: &str) -> Result<String, StudyCommandError> {
    let series: Vec<report::Series> = runs
        .iter()
        .map(|run| report::Series {
            label: run.guidance.name().into(),
            color: figure_colour(run.guidance),
            points: run.steps.iter().map(|s| (s.t_s, s.clearance_m * 1e3)).collect(),
            markers: false,
        })
        .collect();
    let references = [
        report::Reference { label: "d_safe".into(), y: d_safe_m * 1e3, color: report::colors::D_SAFE },
        report::Reference { label: "tissue".into(), y: 0.0, color: report::colors::NONE },
    ];
    let title = format!("Route {route}: clearance at d_safe {:.0} mm", d_safe_m * 1e3);
    report::time_series_svg(&title, "time (s)", "clearance (mm)", &series, &references).step("drawing the clearance")
}

/// Per route, over `d_safe`: the share of the reachable air each guidance allows, and
/// the least clearance each kept, INF against the primitive baseline (and no guidance).
fn per_d_safe_figures(route: &str, runs: &[StudyRun]) -> Result<Vec<(String, String)>, StudyCommandError> {
    let mut kinds: Vec<GuidanceKind> = runs.iter().map(|r| r.guidance).collect();
    kinds.dedup();
    kinds.sort_by_key(|k| GuidanceKind::ALL.iter().position(|a| a == k));
    kinds.dedup();
    let series = |value: &dyn Fn(&StudyRun) -> f64| -> Vec<report::Series> {
        kinds
            .iter()
            .map(|&kind| {
                let mut points: Vec<(f64, f64)> =
                    runs.iter().filter(|r| r.guidance == kind).map(|r| (r.d_safe_m * 1e3, value(r))).collect();
                points.sort_by(|a, b| a.0.total_cmp(&b.0));
                report::Series { label: kind.name().into(), color: figure_colour(kind), points, markers: true }
            })
            .collect()
    };
    let reach = report::time_series_svg(
        &format!("Route {route}: reach per d_safe"),
        "d_safe (mm)",
        "reach (% of the air the scan allows)",
        &series(&|r| r.reach * 100.0),
        &[],
    )
    .step("drawing the reach")?;
    let least = report::time_series_svg(
        &format!("Route {route}: least clearance per d_safe"),
        "d_safe (mm)",
        "least clearance (mm)",
        &series(&|r| r.metrics.min_clearance_m * 1e3),
        &[report::Reference { label: "tissue".into(), y: 0.0, color: report::colors::NONE }],
    )
    .step("drawing the least clearance")?;
    Ok(vec![
        (
            reach,
            format!(
                "Route {route}: how much of the air near the route, where the tool's surface may be with d_safe \
                 clearance by the scan, each guidance's field also allows, per d_safe (no guidance allows it all)."
            ),
        ),
        (least, format!("Route {route}: the least clearance each guidance kept, per d_safe (below 0: in tissue).")),
    ])
}

fn print_table(runs: &[(String, StudyRun)]) {
    println!(
        "{:<8} {:<12} {:>7} {:>6} {:>10} {:>14} {:>12} {:>14} {:>13} {:>7} {:>7} {:>6} {:>6}",
        "route",
        "guidance",
        "d_safe",
        "pen.",
        "depth mm",
        "min clear. mm",
        "shortfall mm",
        "track mean mm",
        "track max mm",
        "held %",
        "recov %",
        "depth",
        "reach"
    );
    for (route, r) in runs {
        let m = &r.metrics;
        println!(
            "{:<8} {:<12} {:>5.0}mm {:>6} {:>10.2} {:>14.2} {:>12.3} {:>14.2} {:>13.2} {:>7.1} {:>7.1} {:>6.3} {:>6.3}",
            route,
            r.guidance.name(),
            r.d_safe_m * 1e3,
            m.penetrations,
            m.max_depth_m * 1e3,
            m.min_clearance_m * 1e3,
            m.margin_shortfall_m * 1e3,
            m.tracking_mean_m * 1e3,
            m.tracking_max_m * 1e3,
            100.0 * m.held_steps as f64 / m.steps.max(1) as f64,
            100.0 * m.recovery_steps as f64 / m.steps.max(1) as f64,
            m.route_reach,
            r.reach
        );
    }
}

//! A recorded session replayed against the scan and against the field that guided it:
//! at every cycle the stick's least clearance by the scan's exact distance and by the
//! learned field, the cycles of least true clearance with the field's error there, and,
//! over a time window, how the field's distance at the tip changed against what its
//! gradient predicted from each cycle's motion (the first-order prediction the guidance
//! QP constrains). Used to tell a field's error from the controller's behaviour.
//!
//! `cargo run -p follower-site --example field_along_session -- --scan DEMO/scan.nii.gz
//!  --config DEMO/follower.toml --recording DEMO/recordings/X.mcap [--window T0,T1]`
//! The follower's own config gives the tool, the registration and the model folder
//! (`[field] dir`), so the replay places the tool exactly as the follower did.

use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use ct_volume::mask::MaskSettings;
use follower_core::cycle::quaternion;
use follower_core::kinematics::forward;
use follower_site::config::LoadedConfig;
use neural_field::{DistanceField, GridField, SdfVolume};

#[derive(Parser)]
struct Args {
    /// The scan the session's field was built from.
    #[arg(long)]
    scan: PathBuf,
    /// The follower's config file of the session.
    #[arg(long)]
    config: PathBuf,
    /// The model folder the follower loaded; default: the config's `[field] dir`.
    #[arg(long)]
    model: Option<PathBuf>,
    /// The follower's recording (.mcap).
    #[arg(long)]
    recording: PathBuf,
    /// Seconds from the recording's start: the window of the tip's prediction check.
    #[arg(long, value_delimiter = ',')]
    window: Option<Vec<f64>>,
}

/// One cycle, replayed.
struct Replayed {
    t_s: f64,
    true_clearance_m: f64,
    field_clearance_m: f64,
    /// The sample of least true clearance, and the field's distance error there.
    nearest: usize,
    field_error_m: f64,
    /// The tip, and the field's distance and gradient there.
    tip: [f64; 3],
    tip_distance_m: f64,
    tip_gradient: [f64; 3],
    /// The same by the scan.
    tip_true_distance_m: f64,
    tip_true_gradient: [f64; 3],
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    if let Some(w) = &args.window {
        anyhow::ensure!(w.len() == 2 && w[0] < w[1], "--window takes T0,T1 with T0 < T1, got {w:?}");
    }
    let follower = LoadedConfig::read(&args.config)?;
    let tool = follower.tool()?;
    let registration = follower.registration();
    let model = args.model.clone().unwrap_or_else(|| follower.config.field.dir.clone());
    let (scan, _) = ct_volume::load_scan(&args.scan)?;
    let truth = GridField::new(SdfVolume::from_scan(&scan, &MaskSettings::default())?);
    let (field, _) = neural_field::load_model(&model)?;
    let bytes = std::fs::read(&args.recording).with_context(|| format!("cannot read {}", args.recording.display()))?;
    let (cycles, _) = follower_site::recording::read_cycles(&bytes)?;
    anyhow::ensure!(!cycles.is_empty(), "{} holds no cycles", args.recording.display());
    let n = tool.samples.len();
    let mut points = vec![[0.0; 3]; n];
    let (mut d, mut g) = (vec![0.0; n], vec![[0.0; 3]; n]);
    let (mut d_true, mut g_true) = (vec![0.0; n], vec![[0.0; 3]; n]);
    let start_ns = cycles[0].now_ns;
    let mut replayed = Vec::with_capacity(cycles.len());
    for c in &cycles {
        let pose = registration.to_patient(&forward(&c.joints));
        tool.place(pose.translation.into(), quaternion(&pose.rotation), &mut points);
        field.query(&points, &mut d, &mut g)?;
        truth.query(&points, &mut d_true, &mut g_true)?;
        let nearest = (0..n).min_by(|&a, &b| d_true[a].total_cmp(&d_true[b])).expect("a tool has samples");
        replayed.push(Replayed {
            t_s: (c.now_ns - start_ns) as f64 * 1e-9,
            true_clearance_m: d_true[nearest] - tool.radius_m,
            field_clearance_m: d.iter().copied().fold(f64::INFINITY, f64::min) - tool.radius_m,
            nearest,
            field_error_m: d[nearest] - d_true[nearest],
            tip: points[n - 1],
            tip_distance_m: d[n - 1],
            tip_gradient: g[n - 1],
            tip_true_distance_m: d_true[n - 1],
            tip_true_gradient: g_true[n - 1],
        });
    }
    let mut order: Vec<&Replayed> = replayed.iter().collect();
    order.sort_by(|a, b| a.true_clearance_m.total_cmp(&b.true_clearance_m));
    println!("least true clearance: t (s), clearance true / field (mm), nearest sample, field error there (mm)");
    for r in order.iter().take(5) {
        println!(
            "  {:7.3}  {:6.2} / {:6.2}  {:2}  {:+.2}",
            r.t_s,
            r.true_clearance_m * 1e3,
            r.field_clearance_m * 1e3,
            r.nearest,
            r.field_error_m * 1e3
        );
    }
    let least_field = replayed.iter().map(|r| r.field_clearance_m).fold(f64::INFINITY, f64::min);
    println!("least clearance by the field over the session: {:.2} mm", least_field * 1e3);
    if let Some(w) = &args.window {
        let inside: Vec<&Replayed> = replayed.iter().filter(|r| r.t_s >= w[0] && r.t_s <= w[1]).collect();
        let change = |distance: fn(&Replayed) -> (f64, [f64; 3])| {
            let (mut changed, mut predicted) = (0.0, 0.0);
            for pair in inside.windows(2) {
                let ((da, ga), (db, _)) = (distance(pair[0]), distance(pair[1]));
                changed += db - da;
                predicted += (0..3).map(|k| ga[k] * (pair[1].tip[k] - pair[0].tip[k])).sum::<f64>();
            }
            (changed, predicted)
        };
        println!(
            "tip, {:.3} to {:.3} s ({} cycles): distance changed / its gradient times each cycle's move predicted",
            w[0],
            w[1],
            inside.len()
        );
        for (name, (changed, predicted)) in [
            ("field", change(|r| (r.tip_distance_m, r.tip_gradient))),
            ("scan", change(|r| (r.tip_true_distance_m, r.tip_true_gradient))),
        ] {
            println!("  {name:<6} {:+.3} / {:+.3} mm", changed * 1e3, predicted * 1e3);
        }
    }
    Ok(())
}

//! Training as a user relies on it: a fast model fitted to a small phantom within a
//! fixed number of steps meets a stated error, beats the reference MLP given the same
//! steps, is reproducible from its seed, and answers tissue outside its bounds; its
//! gradient term, B-spline levels and residual each do what they are for.

use std::time::Duration;

use ct_volume::mask::MaskSettings;
use ct_volume::phantom::{head_phantom, PhantomSettings};
use field_training::eval::{evaluate, ErrorStats, EvalSettings};
use field_training::residual_fit::ResidualSettings;
use field_training::train::{train, ModelChoice, StopReason, TrainSettings};
use neural_field::encoding::EncodingConfig;
use neural_field::fast::FastConfig;
use neural_field::reference::MlpConfig;
use neural_field::{DistanceField, SdfVolume};

fn phantom_sdf() -> SdfVolume {
    SdfVolume::from_scan(&head_phantom(&PhantomSettings::tiny()), &MaskSettings::default()).unwrap()
}

fn small_fast() -> FastConfig {
    FastConfig {
        encoding: EncodingConfig {
            levels: 6,
            features_per_level: 4,
            log2_table_size: 14,
            coarsest_cell_m: 0.04,
            finest_cell_m: 0.005,
            vertex_offset_cells: 0.5,
            table_bits: 32,
            bspline_levels: 0,
        },
        hidden_width: 16,
        hidden_layers: 1,
        output_scale_m: 0.02,
        relu_smoothing: 0.0,
    }
}

fn steps(n: u64) -> TrainSettings {
    TrainSettings {
        budget: Duration::from_secs(600),
        max_steps: Some(n),
        target: None,
        batch: 4096,
        threads: 2,
        report_every: Duration::from_secs(3600),
        ..Default::default()
    }
}

#[test]
fn a_fast_model_fits_the_phantom_band_to_a_fraction_of_a_voxel_in_300_steps() {
    let volume = phantom_sdf();
    let (field, summary) = train(&volume, &ModelChoice::Fast(small_fast()), &steps(300), |_| {}).unwrap();
    assert_eq!(summary.steps, 300);
    assert_eq!(summary.stop, StopReason::StepLimit, "300 steps take far less than the 600 s budget");
    let report = evaluate(&field, &volume, &EvalSettings { off_grid_points: 20_000, ..Default::default() });
    let s = report.on_voxels;
    println!("{}", report.table());
    assert!(s.points > 1000, "the band holds {} voxels", s.points);
    // Stated accuracy for this small budget (1 voxel = 5 mm): mean under 0.1 voxel,
    // max under 1 voxel, on the voxels and off the grid.
    assert!(s.distance_mean_voxels < 0.1 && s.distance_max_voxels < 1.0, "{}", report.table());
    assert!(report.off_grid.distance_mean_voxels < 0.1, "{}", report.table());
    assert!(s.gradient_mean < 0.25, "{}", report.table());
}

#[test]
fn the_same_seed_gives_the_same_model_and_the_reference_mlp_lags_behind() {
    let volume = phantom_sdf();
    let a = train(&volume, &ModelChoice::Fast(small_fast()), &steps(40), |_| {}).unwrap().0;
    let b = train(&volume, &ModelChoice::Fast(small_fast()), &steps(40), |_| {}).unwrap().0;
    let p = volume.position([10.3, 20.7, 15.2]);
    assert_eq!(a.eval_inside(p), b.eval_inside(p));

    let mlp = MlpConfig { hidden_width: 64, hidden_layers: 4, output_scale_m: 0.02 };
    let reference = train(&volume, &ModelChoice::Mlp(mlp), &steps(40), |_| {}).unwrap().0;
    let settings = EvalSettings { off_grid_points: 1000, ..Default::default() };
    let fast_err = evaluate(&a, &volume, &settings).on_voxels.distance_mean_m;
    let mlp_err = evaluate(&reference, &volume, &settings).on_voxels.distance_mean_m;
    assert!(fast_err < mlp_err, "fast {fast_err} m vs reference {mlp_err} m after 40 steps each");
}

#[test]
fn outside_its_bounds_a_trained_model_answers_tissue() {
    let volume = phantom_sdf();
    let (field, _) = train(&volume, &ModelChoice::Fast(small_fast()), &steps(20), |_| {}).unwrap();
    let b = field.bounds();
    // Below the neck opening (air at the bound) and far to the side.
    let points = [[0.0, 0.0, b.min[2] - 0.01], [b.max[0] + 0.05, 0.0, 0.0]];
    let mut d = [0.0; 2];
    let mut g = [[0.0; 3]; 2];
    field.query(&points, &mut d, &mut g).unwrap();
    assert!(d[0] <= -0.01 + 1e-12, "{}", d[0]);
    assert!(d[1] <= -0.05 + 1e-12, "{}", d[1]);
    assert!(g[0][2] > 0.99 && g[1][0] < -0.99);
}

/// The band voxels' errors of a fast model of `config` trained on `volume` with
/// `settings`.
fn band_errors(volume: &SdfVolume, config: FastConfig, settings: &TrainSettings) -> ErrorStats {
    let field = train(volume, &ModelChoice::Fast(config), settings, |_| {}).unwrap().0;
    evaluate(&field, volume, &EvalSettings { off_grid_points: 1000, ..Default::default() }).on_voxels
}

#[test]
fn a_deeper_head_is_refused_the_default_gradient_term_and_trains_without_it() {
    let volume = phantom_sdf();
    let deeper = FastConfig { hidden_layers: 2, ..small_fast() };
    let by_default = TrainSettings { residual: None, ..steps(20) };
    let refused = train(&volume, &ModelChoice::Fast(deeper), &by_default, |_| {}).unwrap_err().to_string();
    assert!(refused.contains("at most one hidden layer") && refused.contains("--gradient-weight 0"), "{refused}");
    let without = TrainSettings { gradient_weight: 0.0, ..by_default };
    let (field, summary) = train(&volume, &ModelChoice::Fast(deeper), &without, |_| {}).unwrap();
    assert_eq!(summary.steps, 20);
    assert!(field.eval_inside([0.0, 0.05, -0.045]).0.is_finite());
}

#[test]
fn the_gradient_term_on_a_quarter_of_the_samples_lowers_the_gradient_error() {
    let volume = phantom_sdf();
    // The networks alone: the residual would correct both where they are worst.
    let network = TrainSettings { residual: None, gradient_weight: 0.0, ..steps(300) };
    let with_term = TrainSettings { gradient_weight: 1.0, ..network };
    assert_eq!(with_term.gradient_fraction, 0.25);
    let (a, b) = (band_errors(&volume, small_fast(), &network), band_errors(&volume, small_fast(), &with_term));
    println!("plain {a:?}\nwith the gradient term {b:?}");
    assert!(
        b.gradient_mean < 0.9 * a.gradient_mean,
        "gradient error {} with the term, {} without",
        b.gradient_mean,
        a.gradient_mean
    );
}

#[test]
fn bspline_levels_lower_the_gradient_error_at_the_same_steps() {
    let volume = phantom_sdf();
    let network = TrainSettings { residual: None, ..steps(300) };
    // The default shape's vertices (on the voxel centres, the finest cell one voxel),
    // where a trilinear gradient is one-sided at every voxel: 0.195 against 0.131.
    let mut config = small_fast();
    config.encoding.vertex_offset_cells = 0.0;
    assert_eq!(config.encoding.finest_cell_m, volume.voxel_size());
    let a = band_errors(&volume, config, &network);
    config.encoding.bspline_levels = config.encoding.levels;
    let b = band_errors(&volume, config, &network);
    println!("trilinear {a:?}\nB-spline {b:?}");
    assert!(
        b.gradient_mean < 0.8 * a.gradient_mean,
        "gradient error {} B-spline, {} trilinear",
        b.gradient_mean,
        a.gradient_mean
    );
    assert!(b.distance_mean_voxels < 0.1, "B-spline distance mean {} voxel", b.distance_mean_voxels);
}

#[test]
fn the_residual_brings_every_band_voxel_within_its_threshold_for_132_bytes_a_block() {
    let volume = phantom_sdf();
    let alone = TrainSettings { residual: None, ..steps(300) };
    let threshold_voxels = 0.15;
    let refined = TrainSettings {
        residual: Some(ResidualSettings { threshold_voxels, max_blocks: 100_000, band_voxels_per_block: 0 }),
        ..steps(300)
    };
    let (network, _) = train(&volume, &ModelChoice::Fast(small_fast()), &alone, |_| {}).unwrap();
    let (field, summary) = train(&volume, &ModelChoice::Fast(small_fast()), &refined, |_| {}).unwrap();
    let fit = summary.residual.expect("a residual was fitted");
    let settings = EvalSettings { off_grid_points: 20_000, ..Default::default() };
    let (before, after) = (evaluate(&network, &volume, &settings), evaluate(&field, &volume, &settings));
    println!("network alone\n{}with the residual ({fit:?})\n{}", before.table(), after.table());
    assert!(before.on_voxels.distance_max_voxels > 2.0 * threshold_voxels, "{}", before.table());
    assert!((fit.network_max_voxels - before.on_voxels.distance_max_voxels).abs() < 1e-6);
    assert_eq!(fit.blocks_stored, fit.blocks_over, "no cap was reached");
    assert!(after.on_voxels.distance_max_voxels <= threshold_voxels + 1e-3, "{}", after.table());
    assert!(after.off_grid.distance_max_voxels < before.off_grid.distance_max_voxels, "{}", after.table());
    assert!(after.off_grid.distance_mean_voxels < before.off_grid.distance_mean_voxels, "{}", after.table());
    assert_eq!(field.parameter_bytes() - network.parameter_bytes(), 132 * fit.blocks_stored);
}

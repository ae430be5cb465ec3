//! Field benchmark: training time to the accuracy target, model size, Table I and the
//! 32-point query latency, for the fast model, the reference MLP (same wall-clock
//! budget) and the grid field (trilinear and tricubic), on CThead and on the large phantom.
//!
//! `cargo bench -p field-training --bench field -- [cthead|phantom|FILE.nii.gz] [--budget S] [--skip-mlp] [--skip-fast]`
//! Shape overrides for experiments: `TF_LEVELS`, `TF_FEATURES`, `TF_LOG2T`, `TF_COARSE_MM`,
//! `TF_FINE_MM`, `TF_OFFSET`, `TF_BSPLINE`, `TF_HIDDEN`, `TF_LAYERS`, `TF_BATCH`, `TF_LR`, `TF_LR_FINAL`, `TF_STEPS`, `TF_GRAD_WEIGHT`, `TF_GRAD_FRACTION`,
//! `TF_BAND_FRACTION`, `TF_HARD_FRACTION`, `TF_TISSUE_MM`, `TF_RESIDUAL_BLOCKS` (0: the network alone; the cap's floor, see
//! `TF_RESIDUAL_BAND_VOXELS_PER_BLOCK`, 0: a fixed cap)
//! with `TF_RESIDUAL_THRESHOLD` (voxels). Diagnostics: `TF_WORST=N` (the worst
//! voxels, errors by distance, the analytic gradient against the model's own central
//! differences, also per axis, and the blur floor),
//! `TF_DUMP=PATH` (distance and gradient at every voxel, raw f32), `TF_QUERY_LOOP=1`
//! (queries only, for profilers), `TF_TRAIN_ONLY=1`. The report also times the query with
//! the caches flushed before each call (the worst case of a loop whose tables were evicted).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use ct_volume::mask::MaskSettings;
use ct_volume::phantom::{head_phantom, PhantomSettings};
use field_training::eval::{evaluate, EvalSettings};
use field_training::residual_fit::{ResidualSettings, DEFAULT_RESIDUAL};
use field_training::train::{train, ModelChoice, TrainSettings};
use neural_field::fast::{FastConfig, FastField};
use neural_field::reference::MlpConfig;
use neural_field::residual::block_corner;
use neural_field::{conservative, AnyField, DistanceField, GridInterpolation, SdfVolume};

fn env<T: std::str::FromStr>(name: &str) -> Option<T> {
    std::env::var(name).ok().and_then(|v| v.parse().ok())
}

fn load(which: &str) -> SdfVolume {
    let scan = match which {
        "phantom" => head_phantom(&PhantomSettings::large()),
        "cthead" => {
            let path = ct_volume::sample_data::require("cthead.nii.gz").expect("cthead.nii.gz is needed");
            ct_volume::load_scan(&path).unwrap().0
        }
        file => ct_volume::load_scan(&PathBuf::from(file)).unwrap().0,
    };
    SdfVolume::from_scan(&scan, &MaskSettings::default()).unwrap()
}

fn fast_config() -> FastConfig {
    let mut c = FastConfig::default();
    if let Some(v) = env("TF_LEVELS") {
        c.encoding.levels = v;
    }
    if let Some(v) = env("TF_FEATURES") {
        c.encoding.features_per_level = v;
    }
    if let Some(v) = env("TF_LOG2T") {
        c.encoding.log2_table_size = v;
    }
    if let Some(v) = env::<f64>("TF_COARSE_MM") {
        c.encoding.coarsest_cell_m = v * 1e-3;
    }
    if let Some(v) = env::<f64>("TF_FINE_MM") {
        c.encoding.finest_cell_m = v * 1e-3;
    }
    if let Some(v) = env("TF_OFFSET") {
        c.encoding.vertex_offset_cells = v;
    }
    if let Some(v) = env("TF_BSPLINE") {
        c.encoding.bspline_levels = v;
    }
    if let Some(v) = env("TF_HIDDEN") {
        c.hidden_width = v;
    }
    if let Some(v) = env("TF_LAYERS") {
        c.hidden_layers = v;
    }
    if let Some(v) = env("TF_SMOOTH_C") {
        c.relu_smoothing = v;
    }
    c
}

/// 32 points along a 10 cm stick through the band, as the follower queries them.
fn stick_points(volume: &SdfVolume) -> Vec<[f64; 3]> {
    let band = volume.band_voxels(0.01);
    let centre = volume.voxel_of(band[band.len() / 2] as usize);
    let c = volume.position(centre.map(|v| v as f64));
    (0..32).map(|i| [c[0], c[1], c[2] + (i as f64 / 31.0 - 0.5) * 0.1]).collect()
}

/// What the residual adds to a query: how many of the benchmark's stick points it
/// changes, and the 32-point query's median inside stored blocks with and without it,
/// measured in alternation so the machine's drift falls on both.
fn residual_query_cost(field: &AnyField, volume: &SdfVolume) {
    let AnyField::Fast(with) = field else { return };
    let Some(residual) = &with.residual else { return };
    let alone = AnyField::Fast(FastField { residual: None, ..with.clone() });
    let changed = stick_points(volume).iter().filter(|p| field.eval_inside(**p) != alone.eval_inside(**p)).count();
    let blocks = residual.blocks();
    let inside: Vec<[f64; 3]> = (0..32)
        .map(|n| {
            let corner = block_corner(blocks[n * blocks.len() / 32], residual.block_dims());
            volume.position([0, 1, 2].map(|a| corner[a] as f64 + [1.3, 1.6, 1.2][a]))
        })
        .collect();
    let (mut a, mut b) = (Vec::new(), Vec::new());
    for _ in 0..5 {
        a.push(query_latency(field, &inside, 4000).0);
        b.push(query_latency(&alone, &inside, 4000).0);
    }
    a.sort_by(f64::total_cmp);
    b.sort_by(f64::total_cmp);
    println!(
        "residual: changes {changed} of the 32 stick points; 32 points inside stored blocks: median {:.2} us with it, {:.2} us without",
        a[2], b[2]
    );
}

fn query_latency(field: &AnyField, points: &[[f64; 3]], repeats: usize) -> (f64, f64) {
    let mut d = vec![0.0; points.len()];
    let mut g = vec![[0.0; 3]; points.len()];
    call_latency(repeats, || {
        field.query(points, &mut d, &mut g).unwrap();
        std::hint::black_box(&d);
    })
}

/// Median and p99 of a 32-point query, microseconds, each after writing a buffer twice
/// the size of the last-level cache: the worst case of a control loop whose other work
/// (the QP, the network, another process) has evicted the model's tables.
fn cold_query_latency(field: &AnyField, points: &[[f64; 3]], repeats: usize) -> (f64, f64) {
    let mut evict = vec![0u8; 64 << 20];
    let mut d = vec![0.0; points.len()];
    let mut g = vec![[0.0; 3]; points.len()];
    let mut times = Vec::with_capacity(repeats);
    for r in 0..repeats {
        for line in evict.chunks_exact_mut(64) {
            line[0] = line[0].wrapping_add(r as u8);
        }
        std::hint::black_box(&evict);
        let t = Instant::now();
        field.query(points, &mut d, &mut g).unwrap();
        std::hint::black_box(&d);
        times.push(t.elapsed().as_secs_f64() * 1e6);
    }
    median_and_p99(times)
}

fn median_and_p99(mut times: Vec<f64>) -> (f64, f64) {
    times.sort_by(f64::total_cmp);
    (times[times.len() / 2], times[(times.len() * 99) / 100])
}

/// Median and p99 of `call`'s wall time, microseconds, after a tenth as many warm-ups.
fn call_latency(repeats: usize, mut call: impl FnMut()) -> (f64, f64) {
    let mut times = Vec::with_capacity(repeats);
    for _ in 0..repeats / 10 {
        call();
    }
    for _ in 0..repeats {
        let t = Instant::now();
        call();
        times.push(t.elapsed().as_secs_f64() * 1e6);
    }
    median_and_p99(times)
}

/// The band voxels with the largest distance errors, with what surrounds them: where
/// the model is worst, for choosing what to change.
fn worst_voxels(field: &AnyField, volume: &SdfVolume, count: usize) {
    let band = volume.band_voxels(0.02);
    let mut errors: Vec<(f64, u32, f64, f64, f64, f64)> = band
        .iter()
        .map(|&index| {
            let [i, j, k] = volume.voxel_of(index as usize);
            let p = volume.position([i as f64, j as f64, k as f64]);
            let (d, g) = field.eval_inside(p);
            let truth = volume.data[index as usize] as f64;
            let r = volume.voxel_gradient(i, j, k);
            let ge = ((g[0] - r[0]).powi(2) + (g[1] - r[1]).powi(2) + (g[2] - r[2]).powi(2)).sqrt();
            let rn = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
            ((d - truth).abs(), index, truth, ge, rn, d)
        })
        .collect();
    errors.sort_by(|a, b| b.0.total_cmp(&a.0));
    println!(
        "worst {count} band voxels (error mm, voxel, true distance mm, model distance mm, gradient error, |reference gradient|):"
    );
    for &(e, index, truth, ge, rn, d) in errors.iter().take(count) {
        let voxel = volume.voxel_of(index as usize);
        println!("  {:.3} {voxel:?} {:.2} {:.2} {ge:.3} {rn:.3}", e * 1e3, truth * 1e3, d * 1e3);
    }
    let voxel = volume.voxel_size();
    for threshold in [0.2, 0.25, 0.3, 0.35, 0.4] {
        let above: Vec<_> = errors.iter().filter(|e| e.0 / voxel > threshold).collect();
        let blocks = |b: usize| {
            let mut set: Vec<[usize; 3]> = above.iter().map(|e| volume.voxel_of(e.1 as usize).map(|c| c / b)).collect();
            set.sort();
            set.dedup();
            set.len()
        };
        println!("above {threshold} voxel: {} voxels, {} blocks of 4^3, {} of 8^3", above.len(), blocks(4), blocks(8));
    }
    let mut by_gradient: Vec<f64> = errors.iter().map(|e| e.3).collect();
    by_gradient.sort_by(f64::total_cmp);
    let q = |f: f64| by_gradient[((by_gradient.len() as f64 * f) as usize).min(by_gradient.len() - 1)];
    println!("gradient error quantiles 50/90/99 %: {:.3} / {:.3} / {:.3}", q(0.5), q(0.9), q(0.99));
    let total: f64 = errors.iter().map(|e| e.3).sum();
    println!("by true distance (mm): voxels, distance error mean / max (mm), gradient error mean, share of the gradient error");
    for (lo, hi) in [(0.0, 1.0), (1.0, 2.0), (2.0, 4.0), (4.0, 8.0), (8.0, 21.0)] {
        let bin: Vec<_> = errors.iter().filter(|e| e.2 * 1e3 >= lo && e.2 * 1e3 < hi).collect();
        let n = bin.len().max(1) as f64;
        let g: f64 = bin.iter().map(|e| e.3).sum();
        println!(
            "  {lo:>4}..{hi:<4} {:>8}  {:.3} / {:.3}  {:.3}  {:.0} %",
            bin.len(),
            bin.iter().map(|e| e.0).sum::<f64>() / n * 1e3,
            bin.iter().map(|e| e.0).fold(0.0, f64::max) * 1e3,
            g / n,
            100.0 * g / total
        );
    }
    let short = errors.iter().filter(|e| e.4 < 0.9).count();
    let short_sum: f64 = errors.iter().filter(|e| e.4 < 0.9).map(|e| e.3).sum();
    println!(
        "voxels whose reference gradient is shorter than 0.9 (ridges, thin walls): {short} of {}, {:.0} % of the gradient error",
        errors.len(),
        100.0 * short_sum / total
    );
}

/// Where the gradient error comes from: the reference is the volume's central
/// differences, so the model's own central differences (the same stencil, 6 more
/// queries per voxel) show how much of its analytic gradient's error is variation
/// inside a voxel that the stencil averages out.
fn own_central_differences(field: &AnyField, volume: &SdfVolume) {
    let band = volume.band_voxels(0.02);
    let (mut analytic, mut stencil) = (0.0, 0.0);
    // Mean |error| of each component, analytic and central: whether the slice axis
    // (the widest stencil) carries the error.
    let (mut analytic_axes, mut stencil_axes) = ([0.0; 3], [0.0; 3]);
    for &index in &band {
        let at = volume.voxel_of(index as usize);
        let model_at = |v: [usize; 3]| field.eval_inside(volume.position(v.map(|x| x as f64)));
        let (_, g) = model_at(at);
        let reference = volume.voxel_gradient(at[0], at[1], at[2]);
        let central: [f64; 3] = std::array::from_fn(|a| {
            let (mut lo, mut hi) = (at, at);
            lo[a] = at[a].saturating_sub(1);
            hi[a] = (at[a] + 1).min(volume.dims[a] - 1);
            (model_at(hi).0 - model_at(lo).0) / ((hi[a] - lo[a]) as f64 * volume.spacing[a])
        });
        // One difference to the reference per gradient, summed as a norm and per axis.
        let accumulate = |x: [f64; 3], sum: &mut f64, axes: &mut [f64; 3]| {
            let difference: [f64; 3] = std::array::from_fn(|a| x[a] - reference[a]);
            *sum += difference.iter().map(|e| e * e).sum::<f64>().sqrt();
            for (axis, e) in axes.iter_mut().zip(difference) {
                *axis += e.abs();
            }
        };
        accumulate(g, &mut analytic, &mut analytic_axes);
        accumulate(central, &mut stencil, &mut stencil_axes);
    }
    let n = band.len().max(1) as f64;
    println!(
        "band gradient error: analytic {:.3}, the model's own central differences {:.3}",
        analytic / n,
        stencil / n
    );
    let per_axis = |sums: [f64; 3]| sums.map(|x| format!("{:.3}", x / n)).join(" / ");
    println!(
        "mean |error| of the x / y / z components (spacing {:?} mm): analytic {}, central differences {}",
        volume.spacing.map(|s| s * 1e3),
        per_axis(analytic_axes),
        per_axis(stencil_axes)
    );
}

/// What a smooth field's gradient error is for its distance error: the distance volume
/// blurred by Gaussians of a few widths, each scored like a model on the band voxels
/// (its central differences against the volume's). A model whose errors were as smooth
/// as a blur's would sit on this curve.
fn blur_floor(volume: &SdfVolume) {
    let band = volume.band_voxels(0.02);
    let voxel = volume.voxel_size();
    println!("Gaussian blur of the distance volume: sigma (mm), band distance error mean (voxel), gradient error mean");
    for sigma_mm in [0.5, 0.75, 1.0, 1.5, 2.0] {
        let mut blurred = volume.clone();
        blurred.data = gaussian_blur(volume, sigma_mm * 1e-3);
        let (mut distance, mut gradient) = (0.0, 0.0);
        for &index in &band {
            let [i, j, k] = volume.voxel_of(index as usize);
            distance += (blurred.data[index as usize] - volume.data[index as usize]).abs() as f64;
            let (a, b) = (blurred.voxel_gradient(i, j, k), volume.voxel_gradient(i, j, k));
            gradient += ((0..3).map(|x| (a[x] - b[x]).powi(2)).sum::<f64>()).sqrt();
        }
        let n = band.len().max(1) as f64;
        println!("  {sigma_mm:.2}  {:.3}  {:.3}", distance / n / voxel, gradient / n);
    }
}

/// Separable Gaussian of `sigma_m` metres, edges clamped, kernel cut at 3 sigma.
fn gaussian_blur(volume: &SdfVolume, sigma_m: f64) -> Vec<f32> {
    let dims = volume.dims;
    let strides = [1, dims[0], dims[0] * dims[1]];
    let mut data = volume.data.clone();
    for axis in 0..3 {
        let s = sigma_m / volume.spacing[axis];
        let radius = (3.0 * s).ceil() as isize;
        let mut kernel: Vec<f64> = (-radius..=radius).map(|x| (-0.5 * (x as f64 / s).powi(2)).exp()).collect();
        let total: f64 = kernel.iter().sum();
        kernel.iter_mut().for_each(|w| *w /= total);
        let n = dims[axis] as isize;
        let out: Vec<f32> = (0..data.len())
            .map(|index| {
                let pos = volume.voxel_of(index)[axis] as isize;
                let line = index - pos as usize * strides[axis];
                let acc: f64 = kernel
                    .iter()
                    .enumerate()
                    .map(|(t, w)| {
                        let q = (pos + t as isize - radius).clamp(0, n - 1) as usize;
                        w * data[line + q * strides[axis]] as f64
                    })
                    .sum();
                acc as f32
            })
            .collect();
        data = out;
    }
    data
}

/// The model's distance (mm) and gradient at every voxel, as raw little-endian f32
/// quadruples in the volume's index order, for analysis outside.
fn dump(field: &AnyField, volume: &SdfVolume, path: &str) {
    let mut bytes = Vec::with_capacity(volume.data.len() * 16);
    for index in 0..volume.data.len() {
        let [i, j, k] = volume.voxel_of(index);
        let (d, g) = field.eval_inside(volume.position([i as f64, j as f64, k as f64]));
        for v in [d * 1e3, g[0], g[1], g[2]] {
            bytes.extend_from_slice(&(v as f32).to_le_bytes());
        }
    }
    std::fs::write(path, bytes).expect("the dump is written");
    println!("wrote {path}");
}

fn report(name: &str, field: &AnyField, volume: &SdfVolume, train_s: f64, repeats: usize, subset: Option<usize>) {
    let settings =
        EvalSettings { max_band_voxels: subset, off_grid_points: subset.unwrap_or(200_000), ..Default::default() };
    let eval = evaluate(field, volume, &settings);
    let (median, p99) = query_latency(field, &stick_points(volume), repeats);
    println!("--- {name}: trained {train_s:.1} s; query 32 points median {median:.2} us, p99 {p99:.2} us");
    print!("{}", eval.table());
}

/// The training settings: `budget` seconds, and what the `TF_*` variables change.
fn settings_from_env(budget: f64) -> TrainSettings {
    let mut settings = TrainSettings { budget: Duration::from_secs_f64(budget), ..Default::default() };
    if let Some(b) = env("TF_BATCH") {
        settings.batch = b;
    }
    settings.learning_rate = env("TF_LR");
    // A step count to stop at (with a budget long enough to reach it): the schedule then
    // follows the steps, not the clock, so runs compare exactly whatever the machine's speed.
    settings.max_steps = env("TF_STEPS");
    if let Some(f) = env("TF_LR_FINAL") {
        settings.final_learning_rate_fraction = f;
    }
    if let Some(w) = env("TF_GRAD_WEIGHT") {
        settings.gradient_weight = w;
    }
    if let Some(f) = env("TF_GRAD_FRACTION") {
        settings.gradient_fraction = f;
    }
    if let Some(f) = env("TF_HARD_FRACTION") {
        settings.hard_fraction = f;
    }
    if let Some(mm) = env::<f64>("TF_TISSUE_MM") {
        settings.tissue_band_m = mm * 1e-3;
    }
    if let Some(blocks) = env::<usize>("TF_RESIDUAL_BLOCKS") {
        settings.residual = (blocks > 0).then(|| ResidualSettings {
            threshold_voxels: env("TF_RESIDUAL_THRESHOLD").unwrap_or(0.25),
            max_blocks: blocks,
            band_voxels_per_block: env("TF_RESIDUAL_BAND_VOXELS_PER_BLOCK")
                .unwrap_or(DEFAULT_RESIDUAL.band_voxels_per_block),
        });
    }
    if let Some(f) = env("TF_BAND_FRACTION") {
        settings.band_fraction = f;
    }
    settings
}

/// Where a fast field's query time goes: per point, the encoding with its Jacobian and
/// the head with its input gradient; the 32-point batch against the same points one
/// by one (the trait's default query), in the same run; and with the caches flushed.
fn fast_query_parts(f: &FastField, fast: &AnyField, volume: &SdfVolume) {
    let points = stick_points(volume);
    let n = f.config.encoding.features();
    let mut feats = vec![0f32; n];
    let mut jac = vec![[0f32; 3]; n];
    let t = Instant::now();
    for r in 0..10_000 {
        let u = f.bounds.normalise(points[r % 32]);
        f.encoding.encode_with_jacobian(u, &mut feats, &mut jac);
        std::hint::black_box(&feats);
    }
    let enc = t.elapsed().as_secs_f64() / 10_000.0 * 1e6;
    let mut dfe = vec![0f32; n];
    let t = Instant::now();
    for _ in 0..10_000 {
        std::hint::black_box(f.head.eval_with_input_gradient(std::hint::black_box(&feats), &mut dfe));
    }
    let head = t.elapsed().as_secs_f64() / 10_000.0 * 1e6;
    println!("per point: encoding + jacobian {enc:.3} us, head + input gradient {head:.3} us");
    // The batch query against the same 32 points answered one by one through
    // eval_inside (the trait's default query), in the same run.
    let (mut d, mut g) = ([0.0; 32], [[0.0; 3]; 32]);
    let bounds = f.bounds;
    let (one_by_one, _) = call_latency(20_000, || {
        for (i, p) in points.iter().enumerate() {
            (d[i], g[i]) = conservative(&bounds, *p, |q| f.eval_inside(q));
        }
        std::hint::black_box(&d);
    });
    let (batch, _) = call_latency(20_000, || {
        f.query(&points, &mut d, &mut g).unwrap();
        std::hint::black_box(&d);
    });
    println!(
        "32-point query, median: {batch:.2} us as a batch, {one_by_one:.2} us point by point ({:.2}x)",
        one_by_one / batch
    );
    let (cold_median, cold_p99) = cold_query_latency(fast, &points, 400);
    println!("32-point query with the caches flushed first: median {cold_median:.2} us, p99 {cold_p99:.2} us");
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| a != "--bench").collect();
    let which =
        args.iter().find(|a| !a.starts_with("--") && a.parse::<f64>().is_err()).cloned().unwrap_or("cthead".into());
    let budget = args
        .iter()
        .position(|a| a == "--budget")
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse::<f64>().ok())
        .unwrap_or(60.0);
    let skip_mlp = args.iter().any(|a| a == "--skip-mlp");
    let skip_fast = args.iter().any(|a| a == "--skip-fast");
    let start = Instant::now();
    let volume = load(&which);
    let band = volume.band_voxels(0.02).len();
    println!(
        "{which}: {:?} voxels, spacing {:?} mm, {band} band voxels (air within 20 mm); prepared in {:.1} s; {} threads",
        volume.dims,
        volume.spacing.map(|s| s * 1e3),
        start.elapsed().as_secs_f64(),
        rayon::current_num_threads()
    );
    let settings = settings_from_env(budget);
    let config = fast_config();
    println!("fast model: {config:?}");
    let mut last = 0.0;
    let fast_budget = if skip_fast { Duration::from_millis(1) } else { settings.budget };
    let (fast, summary) =
        train(&volume, &ModelChoice::Fast(config), &TrainSettings { budget: fast_budget, ..settings.clone() }, |p| {
            let t = p.elapsed.as_secs_f64();
            if t - last >= 5.0 {
                last = t;
                let v = p.validation;
                println!(
                    "  {t:5.1} s step {:6} loss {:.4} mm^2  validation mean {:.3} max {:.3} voxel, gradient {:.4}",
                    p.step, p.loss_mm2, v.distance_mean_voxels, v.distance_max_voxels, v.gradient_mean
                );
            }
        })
        .unwrap();
    println!(
        "fast model stopped: {:?} after {:.1} s, {} steps, {} samples",
        summary.stop, summary.seconds, summary.steps, summary.samples
    );
    if let Some(fit) = summary.residual {
        println!("{}", fit.describe());
        if !skip_fast {
            residual_query_cost(&fast, &volume);
        }
    }
    if std::env::var_os("TF_TRAIN_ONLY").is_some() {
        return;
    }
    if std::env::var_os("TF_QUERY_LOOP").is_some() {
        // For profilers: nothing but 32-point queries for a few seconds.
        let repeats = env("TF_QUERY_REPEATS").unwrap_or(200_000);
        let (median, p99) = query_latency(&fast, &stick_points(&volume), repeats);
        println!("query loop: median {median:.2} us, p99 {p99:.2} us");
        return;
    }
    if let (false, AnyField::Fast(f)) = (skip_fast, &fast) {
        fast_query_parts(f, &fast, &volume);
    }
    if let Some(count) = env::<usize>("TF_WORST") {
        worst_voxels(&fast, &volume, count);
        own_central_differences(&fast, &volume);
        blur_floor(&volume);
    }
    if let Ok(path) = std::env::var("TF_DUMP") {
        dump(&fast, &volume, &path);
    }
    if !skip_fast {
        report("fast", &fast, &volume, summary.seconds, 20_000, None);
    }
    if !skip_mlp {
        let mlp_settings = TrainSettings { batch: 4096, learning_rate: None, ..settings.clone() };
        let (mlp, s) = train(&volume, &ModelChoice::Mlp(MlpConfig::default()), &mlp_settings, |_| {}).unwrap();
        println!("reference MLP: {} steps, {} samples in {:.1} s", s.steps, s.samples, s.seconds);
        // Its per-point query is ~1000x slower: Table I on a random 20,000 band voxels.
        report("mlp 4x512", &mlp, &volume, s.seconds, 200, Some(20_000));
    }
    for (name, interpolation) in
        [("grid", GridInterpolation::Trilinear), ("grid tricubic", GridInterpolation::Tricubic)]
    {
        let (grid, _) = train(&volume, &ModelChoice::Grid(interpolation), &settings, |_| {}).unwrap();
        report(name, &grid, &volume, 0.0, 20_000, None);
    }
}

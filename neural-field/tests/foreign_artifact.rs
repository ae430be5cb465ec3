//! Model folders written by another tool (a PyTorch exporter, say) from nothing but the
//! tensor names, layouts and formulas `neural_field::artifact` documents, and never by
//! `save_model`: each loads, and answers what a second, independent reading of those
//! formulas here computes, distance and gradient.

use std::collections::BTreeMap;
use std::path::Path;

use neural_field::artifact::{load_model, AnyField};
use neural_field::DistanceField;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use safetensors::tensor::TensorView;
use safetensors::Dtype;

const MIN: [f64; 3] = [-0.011, -0.008, -0.012];
const MAX: [f64; 3] = [0.009, 0.007, 0.010];

fn extent() -> [f64; 3] {
    [0, 1, 2].map(|a| MAX[a] - MIN[a])
}

/// A tensor as an exporter holds it: name, shape, dtype and little-endian bytes.
struct Tensor {
    name: String,
    shape: Vec<usize>,
    dtype: Dtype,
    bytes: Vec<u8>,
}

fn f32_tensor(name: &str, shape: &[usize], values: &[f64]) -> Tensor {
    let bytes = values.iter().flat_map(|&v| (v as f32).to_le_bytes()).collect();
    Tensor { name: name.into(), shape: shape.to_vec(), dtype: Dtype::F32, bytes }
}

fn f16_tensor(name: &str, shape: &[usize], values: &[f64]) -> Tensor {
    let bytes = values.iter().flat_map(|&v| half::f16::from_f64(v).to_le_bytes()).collect();
    Tensor { name: name.into(), shape: shape.to_vec(), dtype: Dtype::F16, bytes }
}

/// Values that half precision holds exactly, so the stored model is the model computed here.
fn f16_exact(rng: &mut ChaCha8Rng, n: usize, magnitude: f64) -> Vec<f64> {
    (0..n).map(|_| half::f16::from_f64(rng.random_range(-magnitude..magnitude)).to_f64()).collect()
}

/// Values that single precision holds exactly.
fn f32_exact(rng: &mut ChaCha8Rng, n: usize, magnitude: f64) -> Vec<f64> {
    (0..n).map(|_| rng.random_range(-magnitude..magnitude) as f32 as f64).collect()
}

/// Writes `weights.safetensors` and a hand-written `manifest.json` into `dir`.
fn write_folder(dir: &Path, kind: &str, hyper_parameters: &BTreeMap<&str, f64>, tensors: &[Tensor]) {
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .map(|t| (t.name.clone(), TensorView::new(t.dtype, t.shape.clone(), &t.bytes).unwrap()))
        .collect();
    let weights = safetensors::serialize(views, None).unwrap();
    std::fs::write(dir.join("weights.safetensors"), &weights).unwrap();
    let sha256 = ct_volume::sha256_hex(&weights);
    let manifest = serde_json::json!({
        "schema_version": 1,
        "field": { "patient_id": "p1", "field_id": "airway", "version": 1 },
        "source_scan_sha256": "ab".repeat(32),
        "frame": "patient",
        "bounds": {
            "min": { "x": MIN[0], "y": MIN[1], "z": MIN[2] },
            "max": { "x": MAX[0], "y": MAX[1], "z": MAX[2] },
        },
        "model": { "kind": kind, "hyper_parameters": hyper_parameters },
        "accuracy": null,
        "payloads": [{ "name": "weights.safetensors", "sha256": sha256, "size_bytes": weights.len() }],
        "created_ns": 1_765_000_000_000_000_000u64,
        "signature": null,
    });
    std::fs::write(dir.join("manifest.json"), serde_json::to_vec_pretty(&manifest).unwrap()).unwrap();
}

/// A linear layer in PyTorch's layout: `weight` `[out, in]` row-major, `bias` `[out]`.
struct Linear {
    weight: Vec<f64>,
    bias: Vec<f64>,
    inputs: usize,
}

/// The documented ReLU: 0 below -c, `(z + c)^2 / 4c` on `[-c, c]`, `z` above (plain for c = 0).
fn relu(z: f64, c: f64) -> f64 {
    if z <= -c {
        0.0
    } else if z >= c {
        z
    } else {
        (z + c) * (z + c) / (4.0 * c)
    }
}

fn random_layers(rng: &mut ChaCha8Rng, sizes: &[usize]) -> Vec<Linear> {
    sizes
        .windows(2)
        .map(|w| Linear {
            weight: f32_exact(rng, w[0] * w[1], 1.0 / (w[0] as f64).sqrt()),
            bias: f32_exact(rng, w[1], 0.3),
            inputs: w[0],
        })
        .collect()
}

fn layer_tensors(prefix: &str, layers: &[Linear]) -> Vec<Tensor> {
    let mut out = Vec::new();
    for (n, l) in layers.iter().enumerate() {
        out.push(f32_tensor(&format!("{prefix}.{n}.weight"), &[l.bias.len(), l.inputs], &l.weight));
        out.push(f32_tensor(&format!("{prefix}.{n}.bias"), &[l.bias.len()], &l.bias));
    }
    out
}

/// The layers in turn, the ReLU (smoothed by `c`) between them.
fn run_layers(layers: &[Linear], input: &[f64], c: f64) -> f64 {
    let mut x = input.to_vec();
    for (n, l) in layers.iter().enumerate() {
        let last = n + 1 == layers.len();
        x = (0..l.bias.len())
            .map(|o| {
                let z = l.bias[o] + (0..l.inputs).map(|i| l.weight[o * l.inputs + i] * x[i]).sum::<f64>();
                if last {
                    z
                } else {
                    relu(z, c)
                }
            })
            .collect();
    }
    x[0]
}

/// The fast model's hyper-parameters, as the manifest names them.
#[derive(Clone, Copy)]
struct FastShape {
    levels: usize,
    features_per_level: usize,
    log2_table_size: u32,
    coarsest_cell_m: f64,
    finest_cell_m: f64,
    vertex_offset_cells: f64,
    bspline_levels: usize,
    hidden_width: usize,
    relu_smoothing: f64,
    output_scale_m: f64,
}

/// One level's vertex grid, from the documented formulas.
struct LevelGrid {
    span: [usize; 3],
    cells: [usize; 3],
    dense: bool,
    entries: usize,
    bspline: bool,
    table: Vec<f64>,
}

impl LevelGrid {
    fn row(&self, [i, j, k]: [usize; 3]) -> usize {
        if self.dense {
            i + (self.cells[0] + 1) * (j + (self.cells[1] + 1) * k)
        } else {
            let h = (i as u32) ^ (j as u32).wrapping_mul(2_654_435_761) ^ (k as u32).wrapping_mul(805_459_861);
            h as usize % self.entries
        }
    }

    /// This level's features at normalised `u`, `f` per vertex.
    fn features(&self, u: [f64; 3], offset: f64, f: usize) -> Vec<f64> {
        // Per axis: the vertices' grid indices and their weights.
        let mut axes: Vec<Vec<(usize, f64)>> = Vec::new();
        for (a, u) in u.into_iter().enumerate() {
            let position = u * self.span[a] as f64 + offset;
            if self.bspline {
                // Grid index i sits at position i - 1; the bounds cover positions 0..=span(+1 if offset).
                let top = (self.cells[a] - 2) as f64;
                let x = position.clamp(0.0, top);
                let nearest = (x + 0.5).floor().min(top);
                let t = x + 0.5 - nearest;
                let m = nearest as usize; // grid index of position nearest - 1
                axes.push(vec![(m, 0.5 * (1.0 - t).powi(2)), (m + 1, 0.75 - (t - 0.5).powi(2)), (m + 2, 0.5 * t * t)]);
            } else {
                let x = position.clamp(0.0, self.cells[a] as f64);
                let base = (x.floor() as usize).min(self.cells[a] - 1);
                let t = x - base as f64;
                axes.push(vec![(base, 1.0 - t), (base + 1, t)]);
            }
        }
        let mut out = vec![0.0; f];
        for &(k, wz) in &axes[2] {
            for &(j, wy) in &axes[1] {
                for &(i, wx) in &axes[0] {
                    let row = self.row([i, j, k]);
                    for (o, v) in out.iter_mut().zip(&self.table[row * f..(row + 1) * f]) {
                        *o += wx * wy * wz * v;
                    }
                }
            }
        }
        out
    }
}

fn level_grids(shape: &FastShape, rng: &mut ChaCha8Rng) -> Vec<LevelGrid> {
    (0..shape.levels)
        .map(|l| {
            let fraction = if shape.levels == 1 { 1.0 } else { l as f64 / (shape.levels - 1) as f64 };
            let cell = shape.coarsest_cell_m * (shape.finest_cell_m / shape.coarsest_cell_m).powf(fraction);
            let span = extent().map(|e| ((e / cell).ceil() as usize).max(1));
            let bspline = l >= shape.levels - shape.bspline_levels;
            let extra = usize::from(shape.vertex_offset_cells > 0.0) + if bspline { 2 } else { 0 };
            let cells = span.map(|n| n + extra);
            let vertices: usize = cells.iter().map(|c| c + 1).product();
            let table_size = 1usize << shape.log2_table_size;
            let entries = vertices.min(table_size);
            let table = f16_exact(rng, entries * shape.features_per_level, 0.05);
            LevelGrid { span, cells, dense: vertices <= table_size, entries, bspline, table }
        })
        .collect()
}

/// A sparse residual as an exporter writes it: blocks of 4^3 voxels on a grid whose first
/// and last voxel centres lie on the bounds, zero in every block not stored.
struct Residual {
    dims: [usize; 3],
    blocks: Vec<u32>,
    /// `[block, z, y, x]`.
    values: Vec<f64>,
}

impl Residual {
    fn voxel(&self, [i, j, k]: [usize; 3]) -> f64 {
        let nb = self.dims.map(|n| n.div_ceil(4));
        let block = (i / 4 + nb[0] * (j / 4 + nb[1] * (k / 4))) as u32;
        match self.blocks.binary_search(&block) {
            Ok(slot) => self.values[slot * 64 + (k % 4) * 16 + (j % 4) * 4 + i % 4],
            Err(_) => 0.0,
        }
    }

    fn at(&self, p: [f64; 3]) -> f64 {
        trilinear(self.dims, p, |v| self.voxel(v))
    }
}

/// Trilinear interpolation at `p` of `voxel` on a grid of `dims` voxels whose first and
/// last centres lie on the bounds (a grid model's voxels, a residual's).
fn trilinear(dims: [usize; 3], p: [f64; 3], voxel: impl Fn([usize; 3]) -> f64) -> f64 {
    let mut base = [0usize; 3];
    let mut t = [0f64; 3];
    for a in 0..3 {
        let n = dims[a];
        let x = ((p[a] - MIN[a]) / (extent()[a] / (n - 1) as f64)).clamp(0.0, (n - 1) as f64);
        base[a] = (x.floor() as usize).min(n - 2);
        t[a] = x - base[a] as f64;
    }
    let mut sum = 0.0;
    for c in 0..8 {
        let corner = [0, 1, 2].map(|a| base[a] + (c >> a & 1));
        let w: f64 = (0..3).map(|a| if c >> a & 1 == 1 { t[a] } else { 1.0 - t[a] }).product();
        sum += w * voxel(corner);
    }
    sum
}

/// The documented fast model: every level's features (level 0 first) into the head,
/// its output times the output scale, plus the residual.
struct FastReference {
    shape: FastShape,
    levels: Vec<LevelGrid>,
    head: Vec<Linear>,
    residual: Option<Residual>,
}

impl FastReference {
    fn distance(&self, p: [f64; 3]) -> f64 {
        let u: [f64; 3] = [0, 1, 2].map(|a| (p[a] - MIN[a]) / extent()[a]);
        let f = self.shape.features_per_level;
        let features: Vec<f64> =
            self.levels.iter().flat_map(|l| l.features(u, self.shape.vertex_offset_cells, f)).collect();
        let network = run_layers(&self.head, &features, self.shape.relu_smoothing) * self.shape.output_scale_m;
        network + self.residual.as_ref().map_or(0.0, |r| r.at(p))
    }

    fn write(&self, dir: &Path) {
        let s = &self.shape;
        let mut hyper = BTreeMap::from([
            ("levels", s.levels as f64),
            ("features_per_level", s.features_per_level as f64),
            ("log2_table_size", s.log2_table_size as f64),
            ("coarsest_cell_m", s.coarsest_cell_m),
            ("finest_cell_m", s.finest_cell_m),
            ("vertex_offset_cells", s.vertex_offset_cells),
            ("table_bits", 16.0),
            ("bspline_levels", s.bspline_levels as f64),
            ("hidden_width", s.hidden_width as f64),
            ("hidden_layers", (self.head.len() - 1) as f64),
            ("output_scale_m", s.output_scale_m),
            ("relu_smoothing", s.relu_smoothing),
        ]);
        let mut tensors: Vec<Tensor> = self
            .levels
            .iter()
            .enumerate()
            .map(|(l, g)| f16_tensor(&format!("encoding.level{l}"), &[g.entries, s.features_per_level], &g.table))
            .collect();
        tensors.extend(layer_tensors("head", &self.head));
        if let Some(r) = &self.residual {
            hyper.insert("residual_blocks", r.blocks.len() as f64);
            hyper.insert("residual_nx", r.dims[0] as f64);
            hyper.insert("residual_ny", r.dims[1] as f64);
            hyper.insert("residual_nz", r.dims[2] as f64);
            let bytes = r.blocks.iter().flat_map(|b| b.to_le_bytes()).collect();
            tensors.push(Tensor {
                name: "residual.blocks".into(),
                shape: vec![r.blocks.len()],
                dtype: Dtype::U32,
                bytes,
            });
            tensors.push(f16_tensor("residual.values", &[r.blocks.len(), 4, 4, 4], &r.values));
        }
        write_folder(dir, "fast", &hyper, &tensors);
    }
}

fn fast_reference(shape: FastShape, residual_dims: Option<[usize; 3]>, seed: u64) -> FastReference {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let levels = level_grids(&shape, &mut rng);
    let inputs = shape.levels * shape.features_per_level;
    let head = random_layers(&mut rng, &[inputs, shape.hidden_width, 1]);
    let residual = residual_dims.map(|dims| {
        let count: u32 = dims.map(|n| n.div_ceil(4) as u32).iter().product();
        // A few blocks, ascending, some on the grid's last (partial) blocks.
        let blocks = vec![0, 5, count / 2, count - 1];
        let values = f16_exact(&mut rng, blocks.len() * 64, 0.0005);
        Residual { dims, blocks, values }
    });
    FastReference { shape, levels, head, residual }
}

fn random_points(n: usize, seed: u64) -> Vec<[f64; 3]> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| [0, 1, 2].map(|a| rng.random_range(MIN[a]..MAX[a]))).collect()
}

/// Queries `field` at `points` (inside its bounds) as one batch, and checks every
/// distance against `distance` and every gradient against its central differences.
fn assert_answers_as(field: &AnyField, points: &[[f64; 3]], distance: impl Fn([f64; 3]) -> f64, tolerance_m: f64) {
    let mut d = vec![0.0; points.len()];
    let mut g = vec![[0.0; 3]; points.len()];
    field.query(points, &mut d, &mut g).unwrap();
    // Small enough that no kink of a trilinear level (cells of 1 mm or more) is likely
    // inside the difference, large enough for f64's rounding.
    let h = 1e-9;
    for (i, &p) in points.iter().enumerate() {
        let expected = distance(p);
        assert!(
            (d[i] - expected).abs() <= tolerance_m,
            "point {p:?}: distance {} m, the formulas say {expected} m",
            d[i]
        );
        for a in 0..3 {
            let (mut lo, mut hi) = (p, p);
            lo[a] -= h;
            hi[a] += h;
            let slope = (distance(hi) - distance(lo)) / (2.0 * h);
            assert!(
                (g[i][a] - slope).abs() <= 1e-3 * (1.0 + slope.abs()),
                "point {p:?}: gradient[{a}] {}, the formulas' central difference {slope}",
                g[i][a]
            );
        }
    }
}

#[test]
fn a_fast_model_written_from_the_documented_layout_loads_and_answers_as_its_formulas() {
    // Trilinear dense, B-spline dense and B-spline hashed levels, vertices offset, a
    // smoothed head, and a residual: the portable query.
    let shape = FastShape {
        levels: 3,
        features_per_level: 2,
        log2_table_size: 12,
        coarsest_cell_m: 0.004,
        finest_cell_m: 0.001,
        vertex_offset_cells: 0.5,
        bspline_levels: 2,
        hidden_width: 8,
        relu_smoothing: 0.2,
        output_scale_m: 0.02,
    };
    let reference = fast_reference(shape, Some([21, 16, 23]), 1);
    let kinds: Vec<(bool, bool)> = reference.levels.iter().map(|l| (l.bspline, l.dense)).collect();
    assert_eq!(kinds, [(false, true), (true, true), (true, false)], "the shape covers each kind of level");
    let dir = tempfile::tempdir().unwrap();
    reference.write(dir.path());
    let (field, manifest) = load_model(dir.path()).unwrap();
    assert!(matches!(field, AnyField::Fast(ref f) if f.residual.is_some()));
    assert_eq!(manifest.model.hyper_parameters["residual_blocks"], 4.0);
    // Random points, and as many inside the voxels of each stored block.
    let residual = reference.residual.as_ref().unwrap();
    let mut points = random_points(101, 7);
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let nb = residual.dims.map(|n| n.div_ceil(4));
    for &b in &residual.blocks {
        let block = [b as usize % nb[0], b as usize / nb[0] % nb[1], b as usize / (nb[0] * nb[1])];
        for _ in 0..25 {
            points.push([0, 1, 2].map(|a| {
                let spacing = extent()[a] / (residual.dims[a] - 1) as f64;
                let last = (residual.dims[a] - 1) as f64;
                // A last block of one voxel is read from the cell below it.
                let lo = ((4 * block[a]) as f64).min(last - 1.0);
                MIN[a] + rng.random_range(lo..(lo + 3.0).min(last)) * spacing
            }));
        }
    }
    assert!(points.iter().filter(|&&p| residual.at(p).abs() > 1e-5).count() > 50, "the residual is exercised");
    assert_answers_as(&field, &points, |p| reference.distance(p), 1e-7);
}

#[test]
fn a_fast_model_of_the_default_shape_written_elsewhere_answers_as_its_formulas() {
    // 8 B-spline levels of 4 features and a 32 -> 16 -> 1 head: the query's AVX2 kernels
    // where the CPU has them. A small table, so the finer levels are hashed.
    let shape = FastShape {
        levels: 8,
        features_per_level: 4,
        log2_table_size: 12,
        coarsest_cell_m: 0.016,
        finest_cell_m: 0.001,
        vertex_offset_cells: 0.0,
        bspline_levels: 8,
        hidden_width: 16,
        relu_smoothing: 0.2,
        output_scale_m: 0.02,
    };
    let reference = fast_reference(shape, None, 2);
    assert!(reference.levels.iter().any(|l| l.dense) && reference.levels.iter().any(|l| !l.dense));
    let dir = tempfile::tempdir().unwrap();
    reference.write(dir.path());
    let (field, _) = load_model(dir.path()).unwrap();
    assert_answers_as(&field, &random_points(101, 7), |p| reference.distance(p), 1e-7);
}

#[test]
fn a_reference_mlp_written_elsewhere_answers_as_its_formulas() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let layers = random_layers(&mut rng, &[3, 12, 12, 1]);
    let hyper = BTreeMap::from([("hidden_width", 12.0), ("hidden_layers", 2.0), ("output_scale_m", 0.02)]);
    let dir = tempfile::tempdir().unwrap();
    write_folder(dir.path(), "mlp", &hyper, &layer_tensors("mlp", &layers));
    let (field, _) = load_model(dir.path()).unwrap();
    assert!(matches!(field, AnyField::Mlp(_)));
    let distance = |p: [f64; 3]| {
        let input: Vec<f64> = (0..3).map(|a| 2.0 * (p[a] - MIN[a]) / extent()[a] - 1.0).collect();
        run_layers(&layers, &input, 0.0) * 0.02
    };
    assert_answers_as(&field, &random_points(101, 7), distance, 1e-7);
}

#[test]
fn a_grid_written_elsewhere_answers_as_trilinear_interpolation_of_its_voxels() {
    let dims = [7usize, 5, 6];
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    // `[nz, ny, nx]`: x fastest.
    let voxels = f32_exact(&mut rng, dims.iter().product(), 0.01);
    let hyper = BTreeMap::from([("nx", 7.0), ("ny", 5.0), ("nz", 6.0), ("interpolation_order", 1.0)]);
    let dir = tempfile::tempdir().unwrap();
    write_folder(dir.path(), "grid", &hyper, &[f32_tensor("grid.distance", &[6, 5, 7], &voxels)]);
    let (field, _) = load_model(dir.path()).unwrap();
    assert!(matches!(field, AnyField::Grid(_)));
    let distance = |p: [f64; 3]| trilinear(dims, p, |[i, j, k]| voxels[i + dims[0] * (j + dims[1] * k)]);
    assert_answers_as(&field, &random_points(101, 7), distance, 1e-9);
}

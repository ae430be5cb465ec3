//! Model artifacts: `weights.safetensors` beside `manifest.json` (DESIGN.md), and the
//! one type that holds whichever model a folder contains.
//!
//! Tensor names (`F32` unless said otherwise, row-major, PyTorch's layouts; a model trained elsewhere
//! with these names and the manifest's hyper-parameters loads unchanged, and
//! `tests/foreign_artifact.rs` writes one of each kind from this text alone):
//! - fast: `encoding.level{l}` `[entries, features_per_level]` for each level `l`, `F16`
//!   where the manifest's `table_bits` is 16 (the default) and `F32` where it is 32 or
//!   absent. The input is `u = (p - min) / (max - min)`. Level `l` of `L`, coarsest
//!   first, has cells of `coarsest_cell_m (finest_cell_m / coarsest_cell_m)^(l / (L - 1))`
//!   metres (`coarsest_cell_m` for `L` = 1), `span_a = max(1, ceil(extent_a / cell))`
//!   of them over the bounds along axis `a`, and a vertex grid of `cells_a = span_a + e`
//!   cells, `e` being 1 where `vertex_offset_cells` is above 0, plus 2 on a B-spline
//!   level. The finest `bspline_levels` levels (0 where the manifest has none) are
//!   B-spline levels. A level is dense where its `(cells_x + 1)(cells_y + 1)(cells_z + 1)`
//!   vertices are at most `2^log2_table_size`, one entry each, vertex `(i, j, k)` at row
//!   `i + (cells_x + 1) (j + (cells_y + 1) k)`; otherwise it has `2^log2_table_size`
//!   entries, vertex `(i, j, k)` at row `(i ^ j*2654435761 ^ k*805459861) mod entries` in
//!   wrapping u32 arithmetic. A point lies at `x_a = u_a span_a + vertex_offset_cells` in
//!   the level's vertex grid. A trilinear level clamps `x_a` to `[0, cells_a]` and
//!   interpolates the 8 vertices of its cell (the lower one `min(floor(x_a), cells_a - 1)`).
//!   A B-spline level clamps `x_a` to `[0, cells_a - 2]`; the vertex at grid index `i`
//!   lies at position `i - 1`, so the bounds' corner is grid index 1; with `m` the nearest
//!   position (`min(floor(x_a + 1/2), cells_a - 2)`) and `t = x_a + 1/2 - m`, the
//!   vertices at positions `m - 1, m, m + 1` get the quadratic B-spline weights
//!   `(1 - t)^2 / 2`, `3/4 - (t - 1/2)^2` and `t^2 / 2` per axis, their product over the
//!   3 x 3 x 3. The levels' features, level 0's first, are the input of the head:
//!   `head.{n}.weight` `[out, in]`, `head.{n}.bias` `[out]` for its linear layers
//!   `n = 0, 1, ..` (ReLU between them, smoothed on `[-c, c]` where the manifest has
//!   `relu_smoothing` c: 0 below, `(z + c)^2 / 4c` between, `z` above; absent means the
//!   plain ReLU).
//!   A fitted residual (see [`crate::residual`]) adds `residual.blocks` `[n]` `U32`, the
//!   stored blocks' linear indices `bx + nbx (by + nby bz)` ascending, over blocks of
//!   4 x 4 x 4 voxels of a grid of `residual_nx x residual_ny x residual_nz` voxels
//!   whose first and last centres lie on the bounds, and `residual.values`
//!   `[n, 4, 4, 4]` `F16`, metres, indexed `[block, z, y, x]`; the manifest then has
//!   `residual_blocks` and the three sizes. The residual is zero at every voxel of a block
//!   not stored, interpolated trilinearly and added to the distance. A model without them
//!   is the network alone.
//! - mlp: `mlp.{n}.weight`, `mlp.{n}.bias`, a plain ReLU between layers; the input is
//!   `2 (p - min) / (max - min) - 1`.
//! - grid: `grid.distance` `[nz, ny, nx]`, metres, its first and last voxel centres on
//!   the bounds; the manifest's `interpolation_order` is 1 (trilinear; also when absent)
//!   or 3 (Catmull-Rom tricubic, see [`SdfVolume::tricubic`]).
//!
//! The fast model's head and the MLP output the distance divided by `output_scale_m`.
//! Loading checks every payload's size and sha256 against the manifest before parsing
//! it; the signature is the field store's to check.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use proto::{FieldAccuracy, FieldManifest, FieldRef, ModelKind, ModelSpec, PayloadDigest, Validate, ValidationContext};
use safetensors::{tensor::TensorView, Dtype, SafeTensors};

use crate::encoding::EncodingConfig;
use crate::fast::{FastConfig, FastField};
use crate::mlp::Mlp;
use crate::reference::{MlpConfig, MlpField};
use crate::residual::{SparseResidual, BLOCK_EDGE};
use crate::{Bounds, DistanceField, GridField, GridInterpolation, QueryError, SdfVolume};

pub const WEIGHTS_FILE: &str = "weights.safetensors";
pub const MANIFEST_FILE: &str = "manifest.json";

/// Any of the three models.
#[derive(Debug, Clone)]
pub enum AnyField {
    Fast(FastField),
    Mlp(MlpField),
    Grid(GridField),
}

impl AnyField {
    pub fn kind(&self) -> ModelKind {
        match self {
            AnyField::Fast(_) => ModelKind::Fast,
            AnyField::Mlp(_) => ModelKind::Mlp,
            AnyField::Grid(_) => ModelKind::Grid,
        }
    }

    /// Bytes of parameters in memory (f32).
    pub fn parameter_bytes(&self) -> usize {
        match self {
            AnyField::Fast(f) => f.parameter_bytes(),
            AnyField::Mlp(f) => f.parameter_bytes(),
            AnyField::Grid(f) => f.parameter_bytes(),
        }
    }

    /// The manifest's model description.
    pub fn spec(&self) -> ModelSpec {
        let mut p = BTreeMap::new();
        match self {
            AnyField::Fast(f) => {
                let e = f.config.encoding;
                p.insert("levels".into(), e.levels as f64);
                p.insert("features_per_level".into(), e.features_per_level as f64);
                p.insert("log2_table_size".into(), e.log2_table_size as f64);
                p.insert("coarsest_cell_m".into(), e.coarsest_cell_m);
                p.insert("finest_cell_m".into(), e.finest_cell_m);
                p.insert("vertex_offset_cells".into(), e.vertex_offset_cells);
                p.insert("table_bits".into(), e.table_bits as f64);
                if e.bspline_levels > 0 {
                    p.insert("bspline_levels".into(), e.bspline_levels as f64);
                }
                p.insert("hidden_width".into(), f.config.hidden_width as f64);
                p.insert("hidden_layers".into(), f.config.hidden_layers as f64);
                p.insert("output_scale_m".into(), f.config.output_scale_m);
                if f.config.relu_smoothing > 0.0 {
                    p.insert("relu_smoothing".into(), f.config.relu_smoothing as f64);
                }
                if let Some(r) = f.residual.as_ref().filter(|r| !r.blocks().is_empty()) {
                    p.insert("residual_blocks".into(), r.blocks().len() as f64);
                    for (a, name) in ["residual_nx", "residual_ny", "residual_nz"].into_iter().enumerate() {
                        p.insert(name.into(), r.dims()[a] as f64);
                    }
                }
            }
            AnyField::Mlp(f) => {
                p.insert("hidden_width".into(), f.config.hidden_width as f64);
                p.insert("hidden_layers".into(), f.config.hidden_layers as f64);
                p.insert("output_scale_m".into(), f.config.output_scale_m);
            }
            AnyField::Grid(f) => {
                for (a, name) in ["nx", "ny", "nz"].into_iter().enumerate() {
                    p.insert(name.into(), f.volume.dims[a] as f64);
                }
                p.insert("interpolation_order".into(), f.interpolation.order() as f64);
            }
        }
        ModelSpec { kind: self.kind(), hyper_parameters: p }
    }

    /// Every tensor: name, shape and values, with the type they are stored as.
    fn tensors(&self) -> Vec<(String, Vec<usize>, Values<'_>)> {
        fn mlp_tensors<'a>(out: &mut Vec<(String, Vec<usize>, Values<'a>)>, prefix: &str, mlp: &'a Mlp) {
            for l in 0..mlp.layers() {
                let (w, b) = mlp.offsets(l);
                let (n_in, n_out) = (mlp.sizes[l], mlp.sizes[l + 1]);
                out.push((
                    format!("{prefix}.{l}.weight"),
                    vec![n_out, n_in],
                    Values::Float(&mlp.params[w..b], Dtype::F32),
                ));
                out.push((
                    format!("{prefix}.{l}.bias"),
                    vec![n_out],
                    Values::Float(&mlp.params[b..b + n_out], Dtype::F32),
                ));
            }
        }
        let mut out = Vec::new();
        match self {
            AnyField::Fast(f) => {
                let per = f.config.encoding.features_per_level;
                let dtype = table_dtype(f.config.encoding.table_bits);
                for (l, level) in f.encoding.levels.iter().enumerate() {
                    out.push((
                        format!("encoding.level{l}"),
                        vec![level.entries as usize, per],
                        Values::Float(f.encoding.level_params(l), dtype),
                    ));
                }
                mlp_tensors(&mut out, "head", &f.head);
                if let Some(r) = f.residual.as_ref().filter(|r| !r.blocks().is_empty()) {
                    let n = r.blocks().len();
                    out.push(("residual.blocks".into(), vec![n], Values::Index(r.blocks())));
                    let edge = BLOCK_EDGE;
                    out.push((
                        "residual.values".into(),
                        vec![n, edge, edge, edge],
                        Values::Float(r.values(), Dtype::F16),
                    ));
                }
            }
            AnyField::Mlp(f) => mlp_tensors(&mut out, "mlp", &f.mlp),
            AnyField::Grid(f) => {
                let [nx, ny, nz] = f.volume.dims;
                out.push(("grid.distance".into(), vec![nz, ny, nx], Values::Float(&f.volume.data[..], Dtype::F32)));
            }
        }
        out
    }
}

/// A tensor's values in memory, and how they are stored.
enum Values<'a> {
    /// Stored as F32, or rounded to F16.
    Float(&'a [f32], Dtype),
    /// Stored as U32.
    Index(&'a [u32]),
}

impl Values<'_> {
    fn dtype(&self) -> Dtype {
        match self {
            Values::Float(_, dtype) => *dtype,
            Values::Index(_) => Dtype::U32,
        }
    }

    /// Little-endian bytes, as safetensors stores them: f32 tensors straight from the
    /// model's memory (a grid model is the whole distance volume), the others converted.
    fn to_le_bytes(&self) -> std::borrow::Cow<'_, [u8]> {
        match self {
            Values::Float(data, Dtype::F16) => {
                data.iter().flat_map(|v| half::f16::from_f32(*v).to_le_bytes()).collect::<Vec<u8>>().into()
            }
            Values::Float(data, _) => as_bytes(data).into(),
            Values::Index(data) => as_bytes(data).into(),
        }
    }
}

impl DistanceField for AnyField {
    fn bounds(&self) -> Bounds {
        match self {
            AnyField::Fast(f) => f.bounds(),
            AnyField::Mlp(f) => f.bounds(),
            AnyField::Grid(f) => f.bounds(),
        }
    }

    #[inline]
    fn eval_inside(&self, p: [f64; 3]) -> (f64, [f64; 3]) {
        match self {
            AnyField::Fast(f) => f.eval_inside(p),
            AnyField::Mlp(f) => f.eval_inside(p),
            AnyField::Grid(f) => f.eval_inside(p),
        }
    }

    fn query(&self, points: &[[f64; 3]], distances: &mut [f64], gradients: &mut [[f64; 3]]) -> Result<(), QueryError> {
        match self {
            AnyField::Fast(f) => f.query(points, distances, gradients),
            AnyField::Mlp(f) => f.query(points, distances, gradients),
            AnyField::Grid(f) => f.query(points, distances, gradients),
        }
    }
}

/// Why a model folder cannot be written or used.
#[derive(Debug, thiserror::Error)]
pub enum ArtifactError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a field manifest: {detail}")]
    Manifest { path: PathBuf, detail: String },
    #[error("{path}: the manifest lists no payload named {WEIGHTS_FILE}")]
    NoWeights { path: PathBuf },
    #[error("{path}: {found} bytes with sha256 {found_sha256}, but the manifest says {expected} bytes with sha256 {expected_sha256}")]
    Digest { path: PathBuf, found: u64, found_sha256: String, expected: u64, expected_sha256: String },
    #[error("{path}: {detail}")]
    Weights { path: PathBuf, detail: String },
}

/// What a manifest says besides the model itself.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelInfo {
    pub field: FieldRef,
    pub source_scan_sha256: String,
    /// What reading the scan did or warned about ([`FieldManifest::scan_notes`]).
    pub scan_notes: Vec<String>,
    pub accuracy: Option<FieldAccuracy>,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ArtifactError + '_ {
    move |source| ArtifactError::Io { path: path.to_owned(), source }
}

/// Writes `weights.safetensors` and `manifest.json` (unsigned) into `dir`, creating it.
/// The manifest is written last, through a temporary file and a rename, so a folder
/// with a manifest always has the weights it describes.
pub fn save_model(dir: &Path, field: &AnyField, info: &ModelInfo) -> Result<FieldManifest, ArtifactError> {
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    let weights_path = dir.join(WEIGHTS_FILE);
    let tensors = field.tensors();
    let payloads: Vec<std::borrow::Cow<'_, [u8]>> = tensors.iter().map(|(_, _, values)| values.to_le_bytes()).collect();
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .zip(&payloads)
        .map(|((name, shape, values), bytes)| {
            let view = TensorView::new(values.dtype(), shape.clone(), bytes).expect("shape matches data");
            (name.clone(), view)
        })
        .collect();
    let bytes = safetensors::serialize(views, None)
        .map_err(|e| ArtifactError::Weights { path: weights_path.clone(), detail: e.to_string() })?;
    write_atomically(&weights_path, &bytes)?;
    let manifest = FieldManifest {
        schema_version: proto::validate::MANIFEST_SCHEMA_VERSION,
        field: info.field.clone(),
        source_scan_sha256: info.source_scan_sha256.clone(),
        scan_notes: info.scan_notes.clone(),
        frame: "patient".into(),
        bounds: field.bounds().to_aabb(),
        model: field.spec(),
        accuracy: info.accuracy,
        payloads: vec![PayloadDigest {
            name: WEIGHTS_FILE.into(),
            sha256: ct_volume::sha256_hex(&bytes),
            size_bytes: bytes.len() as u64,
        }],
        created_ns: proto::validate::wall_clock_ns(),
        signature: None,
    };
    write_manifest(dir, &manifest)?;
    Ok(manifest)
}

/// Writes `manifest.json` into `dir` (pretty JSON, through a rename).
pub fn write_manifest(dir: &Path, manifest: &FieldManifest) -> Result<(), ArtifactError> {
    let path = dir.join(MANIFEST_FILE);
    let mut json = serde_json::to_vec_pretty(manifest).expect("manifests serialise");
    json.push(b'\n');
    write_atomically(&path, &json)
}

fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), ArtifactError> {
    let tmp = path.with_extension("partial");
    std::fs::write(&tmp, bytes).map_err(io_err(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io_err(path))
}

/// Reads and validates `dir/manifest.json`.
pub fn read_manifest(dir: &Path) -> Result<FieldManifest, ArtifactError> {
    let path = dir.join(MANIFEST_FILE);
    let bytes = std::fs::read(&path).map_err(io_err(&path))?;
    let manifest: FieldManifest = serde_json::from_slice(&bytes)
        .map_err(|e| ArtifactError::Manifest { path: path.clone(), detail: e.to_string() })?;
    let ctx = ValidationContext { limits: Default::default(), now_ns: proto::validate::wall_clock_ns() };
    manifest.validate(&ctx).map_err(|e| ArtifactError::Manifest { path, detail: e.to_string() })
}

/// Loads the model in `dir`, checking the weights against the manifest's digest.
pub fn load_model(dir: &Path) -> Result<(AnyField, FieldManifest), ArtifactError> {
    let manifest = read_manifest(dir)?;
    let path = dir.join(WEIGHTS_FILE);
    let digest = manifest
        .payloads
        .iter()
        .find(|p| p.name == WEIGHTS_FILE)
        .ok_or_else(|| ArtifactError::NoWeights { path: dir.join(MANIFEST_FILE) })?;
    let bytes = std::fs::read(&path).map_err(io_err(&path))?;
    let found_sha256 = ct_volume::sha256_hex(&bytes);
    if bytes.len() as u64 != digest.size_bytes || found_sha256 != digest.sha256 {
        return Err(ArtifactError::Digest {
            path,
            found: bytes.len() as u64,
            found_sha256,
            expected: digest.size_bytes,
            expected_sha256: digest.sha256.clone(),
        });
    }
    let field = field_from_weights(&manifest, &bytes).map_err(|detail| ArtifactError::Weights { path, detail })?;
    Ok((field, manifest))
}

/// Builds a model from its manifest and the bytes of its safetensors file.
pub fn field_from_weights(manifest: &FieldManifest, bytes: &[u8]) -> Result<AnyField, String> {
    let tensors = SafeTensors::deserialize(bytes).map_err(|e| format!("not a safetensors file: {e}"))?;
    let bounds = Bounds::from_aabb(&manifest.bounds);
    let params = &manifest.model.hyper_parameters;
    let number = |name: &str| params.get(name).copied().ok_or_else(|| format!("hyper-parameter `{name}` is missing"));
    let count = |name: &str| {
        let v = number(name)?;
        if v.fract() == 0.0 && (0.0..=1e9).contains(&v) {
            Ok(v as usize)
        } else {
            Err(format!("hyper-parameter `{name}` must be a whole number, got {v}"))
        }
    };
    let tensor_as = |name: &str, shape: &[usize], dtype: Dtype| -> Result<Vec<f32>, String> {
        let t = tensors.tensor(name).map_err(|_| format!("tensor `{name}` is missing"))?;
        if t.dtype() != dtype {
            return Err(format!("tensor `{name}` is {:?}, expected {dtype:?}", t.dtype()));
        }
        if t.shape() != shape {
            return Err(format!("tensor `{name}` has shape {:?}, expected {shape:?}", t.shape()));
        }
        let values: Vec<f32> = match dtype {
            Dtype::F16 => t.data().chunks_exact(2).map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32()).collect(),
            _ => t.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect(),
        };
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(format!("tensor `{name}` holds a non-finite value at element {i}"));
        }
        Ok(values)
    };
    let tensor = |name: &str, shape: &[usize]| tensor_as(name, shape, Dtype::F32);
    let read_mlp = |prefix: &str, mlp: &mut Mlp| -> Result<(), String> {
        for l in 0..mlp.layers() {
            let (n_in, n_out) = (mlp.sizes[l], mlp.sizes[l + 1]);
            let (w, b) = mlp.offsets(l);
            mlp.params[w..b].copy_from_slice(&tensor(&format!("{prefix}.{l}.weight"), &[n_out, n_in])?);
            mlp.params[b..b + n_out].copy_from_slice(&tensor(&format!("{prefix}.{l}.bias"), &[n_out])?);
        }
        Ok(())
    };
    match manifest.model.kind {
        ModelKind::Fast => {
            let config = FastConfig {
                encoding: EncodingConfig {
                    levels: count("levels")?,
                    features_per_level: count("features_per_level")?,
                    log2_table_size: count("log2_table_size")? as u32,
                    coarsest_cell_m: number("coarsest_cell_m")?,
                    finest_cell_m: number("finest_cell_m")?,
                    // Models saved before the offset existed had their vertices on the corner.
                    vertex_offset_cells: params.get("vertex_offset_cells").copied().unwrap_or(0.0),
                    // Models saved before half-precision tables stored f32.
                    table_bits: match params.get("table_bits") {
                        Some(_) => count("table_bits")? as u32,
                        None => 32,
                    },
                    // Models saved before B-spline levels existed were trilinear throughout.
                    bspline_levels: match params.get("bspline_levels") {
                        Some(_) => count("bspline_levels")?,
                        None => 0,
                    },
                },
                hidden_width: count("hidden_width")?,
                hidden_layers: count("hidden_layers")?,
                output_scale_m: number("output_scale_m")?,
                // Models saved before the smoothed ReLU existed had a plain one.
                relu_smoothing: params.get("relu_smoothing").copied().unwrap_or(0.0) as f32,
            };
            config.validate().map_err(|e| e.to_string())?;
            let mut field = FastField::new(config, bounds);
            let per = config.encoding.features_per_level;
            for l in 0..field.encoding.levels.len() {
                let level = field.encoding.levels[l];
                let values = tensor_as(
                    &format!("encoding.level{l}"),
                    &[level.entries as usize, per],
                    table_dtype(config.encoding.table_bits),
                )?;
                field.encoding.params[level.offset..level.offset + values.len()].copy_from_slice(&values);
            }
            read_mlp("head", &mut field.head)?;
            // Absent or 0: the network alone.
            let n = if params.contains_key("residual_blocks") { count("residual_blocks")? } else { 0 };
            if n > 0 {
                let dims = [count("residual_nx")?, count("residual_ny")?, count("residual_nz")?];
                let blocks =
                    tensors.tensor("residual.blocks").map_err(|_| "tensor `residual.blocks` is missing".to_string())?;
                if blocks.dtype() != Dtype::U32 || blocks.shape() != [n] {
                    return Err(format!(
                        "tensor `residual.blocks` is {:?} {:?}, expected U32 [{n}]",
                        blocks.dtype(),
                        blocks.shape()
                    ));
                }
                let blocks: Vec<u32> =
                    blocks.data().chunks_exact(4).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
                let edge = BLOCK_EDGE;
                let values = tensor_as("residual.values", &[n, edge, edge, edge], Dtype::F16)?;
                field.residual = Some(Box::new(SparseResidual::new(dims, bounds, blocks, values)?));
            }
            Ok(AnyField::Fast(field))
        }
        ModelKind::Mlp => {
            let config = MlpConfig {
                hidden_width: count("hidden_width")?,
                hidden_layers: count("hidden_layers")?,
                output_scale_m: number("output_scale_m")?,
            };
            config.validate().map_err(|e| e.to_string())?;
            let mut field = MlpField::new(config, bounds);
            read_mlp("mlp", &mut field.mlp)?;
            Ok(AnyField::Mlp(field))
        }
        ModelKind::Grid => {
            let dims = [count("nx")?, count("ny")?, count("nz")?];
            if dims.iter().any(|&n| !(2..=ct_volume::nifti_io::MAX_AXIS).contains(&n)) {
                return Err(format!("grid dimensions {dims:?} must be 2..={} per axis", ct_volume::nifti_io::MAX_AXIS));
            }
            let data = tensor("grid.distance", &[dims[2], dims[1], dims[0]])?;
            let extent = bounds.extent();
            let spacing = [0, 1, 2].map(|a| extent[a] / (dims[a] - 1) as f64);
            let volume = ct_volume::Volume { dims, data, affine: ct_volume::Affine::diagonal(spacing, bounds.min) };
            let volume =
                SdfVolume::new(volume, Some(manifest.source_scan_sha256.clone())).map_err(|e| e.to_string())?;
            // Models saved before tricubic grids existed were trilinear.
            let interpolation = match params.get("interpolation_order") {
                Some(&order) => GridInterpolation::from_order(order)?,
                None => GridInterpolation::Trilinear,
            };
            Ok(AnyField::Grid(GridField::with_interpolation(volume, interpolation)))
        }
    }
}

/// Element types whose memory is their little-endian bytes, with no padding.
trait Plain: Copy {}
impl Plain for f32 {}
impl Plain for u32 {}

/// The memory of `data` as bytes.
fn as_bytes<T: Plain>(data: &[T]) -> &[u8] {
    // SAFETY: `Plain` types have no padding and every bit pattern is a valid u8; the
    // slice covers exactly the same memory. safetensors stores little-endian, as every
    // target we build for is.
    unsafe { std::slice::from_raw_parts(data.as_ptr().cast::<u8>(), std::mem::size_of_val(data)) }
}

/// How a fast model's feature tables are stored.
fn table_dtype(bits: u32) -> Dtype {
    if bits == 16 {
        Dtype::F16
    } else {
        Dtype::F32
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sdf_volume::tests::sphere;
    use rand::SeedableRng;

    fn info() -> ModelInfo {
        ModelInfo {
            field: FieldRef { patient_id: "p1".into(), field_id: "airway".into(), version: 1 },
            source_scan_sha256: "ab".repeat(32),
            scan_notes: Vec::new(),
            accuracy: None,
        }
    }

    fn fast_field() -> AnyField {
        fast_field_with(0, 2)
    }

    /// A small fast model with `bspline_levels`, its parameters drawn from `seed`.
    fn fast_field_with(bspline_levels: usize, seed: u64) -> AnyField {
        fast_field_shaped(bspline_levels, 0.0, seed)
    }

    /// A small fast model with `bspline_levels` and a head whose ReLU is smoothed by
    /// `relu_smoothing`, its parameters drawn from `seed`.
    fn fast_field_shaped(bspline_levels: usize, relu_smoothing: f32, seed: u64) -> AnyField {
        let v = sphere(10, 0.002, 0.006);
        let config = FastConfig {
            encoding: EncodingConfig {
                levels: 3,
                features_per_level: 2,
                log2_table_size: 10,
                coarsest_cell_m: 0.01,
                finest_cell_m: 0.001,
                vertex_offset_cells: 0.5,
                table_bits: 16,
                bspline_levels,
            },
            hidden_width: 8,
            hidden_layers: 1,
            output_scale_m: 0.02,
            relu_smoothing,
        };
        let mut f = FastField::new(config, v.bounds());
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        f.encoding.initialise(&mut rng);
        f.encoding.round_to_table_precision();
        f.head.initialise(&mut rng);
        AnyField::Fast(f)
    }

    #[test]
    fn every_model_kind_round_trips_through_its_folder() {
        let mut mlp = MlpField::new(
            MlpConfig { hidden_width: 16, hidden_layers: 2, output_scale_m: 0.02 },
            sphere(8, 0.002, 0.005).bounds(),
        );
        mlp.mlp.initialise(&mut rand_chacha::ChaCha8Rng::seed_from_u64(1));
        let grid = AnyField::Grid(GridField::new(sphere(9, 0.002, 0.005)));
        let tricubic =
            AnyField::Grid(GridField::with_interpolation(sphere(9, 0.002, 0.005), GridInterpolation::Tricubic));
        for field in
            [fast_field(), fast_field_with(2, 3), fast_field_shaped(0, 0.2, 4), AnyField::Mlp(mlp), grid, tricubic]
        {
            let dir = tempfile::tempdir().unwrap();
            let written = save_model(dir.path(), &field, &info()).unwrap();
            let (loaded, manifest) = load_model(dir.path()).unwrap();
            assert_eq!(manifest, written);
            let p = [0.001, -0.002, 0.0015];
            assert_eq!(loaded.eval_inside(p), field.eval_inside(p), "{:?}", field.kind());
        }
    }

    #[test]
    fn a_grid_keeps_its_interpolation_and_an_unknown_order_is_refused() {
        let volume = sphere(9, 0.002, 0.005);
        let field = AnyField::Grid(GridField::with_interpolation(volume.clone(), GridInterpolation::Tricubic));
        let dir = tempfile::tempdir().unwrap();
        let written = save_model(dir.path(), &field, &info()).unwrap();
        assert_eq!(written.model.hyper_parameters["interpolation_order"], 3.0);
        let bytes = std::fs::read(dir.path().join(WEIGHTS_FILE)).unwrap();
        let AnyField::Grid(loaded) = field_from_weights(&written, &bytes).unwrap() else { panic!("not a grid") };
        assert_eq!(loaded.interpolation, GridInterpolation::Tricubic);

        // A manifest from before tricubic grids: trilinear.
        let mut old = written.clone();
        old.model.hyper_parameters.remove("interpolation_order");
        let AnyField::Grid(loaded) = field_from_weights(&old, &bytes).unwrap() else { panic!("not a grid") };
        assert_eq!(loaded.interpolation, GridInterpolation::Trilinear);

        let mut bad = written;
        bad.model.hyper_parameters.insert("interpolation_order".into(), 2.0);
        let err = field_from_weights(&bad, &bytes).unwrap_err();
        assert!(err.contains("interpolation_order must be 1 (trilinear) or 3 (tricubic), got 2"), "{err}");
    }

    #[test]
    fn a_fast_model_with_a_residual_round_trips_and_a_wrong_block_count_names_the_tensor() {
        let AnyField::Fast(mut f) = fast_field() else { unreachable!() };
        let volume = sphere(10, 0.002, 0.006);
        // Three stored blocks of made-up corrections, exact in half precision (fitting
        // one to a network is field-training's).
        let blocks = vec![0u32, 4, 7];
        let values = (0..blocks.len() * crate::residual::BLOCK_VOXELS)
            .map(|i| half::f16::from_f32(1e-4 * (i % 7 + 1) as f32).to_f32())
            .collect();
        let network = f.clone();
        f.residual = Some(Box::new(SparseResidual::new(volume.dims, volume.bounds(), blocks, values).unwrap()));
        let field = AnyField::Fast(f);
        let dir = tempfile::tempdir().unwrap();
        let written = save_model(dir.path(), &field, &info()).unwrap();
        assert_eq!(written.model.hyper_parameters["residual_blocks"], 3.0);
        let (loaded, _) = load_model(dir.path()).unwrap();
        // Inside block 0: the residual moves the answer, and the loaded model agrees.
        let p = volume.position([1.0, 1.0, 1.0]);
        assert_eq!(loaded.eval_inside(p), field.eval_inside(p));
        assert!((field.eval_inside(p).0 - network.eval_inside(p).0).abs() > 1e-5);
        assert_eq!(loaded.parameter_bytes(), field.parameter_bytes());

        let mut manifest = written;
        manifest.model.hyper_parameters.insert("residual_blocks".into(), 4.0);
        let bytes = std::fs::read(dir.path().join(WEIGHTS_FILE)).unwrap();
        let err = field_from_weights(&manifest, &bytes).unwrap_err();
        assert!(err.contains("residual.blocks"), "{err}");
    }

    #[test]
    fn half_precision_tables_are_stored_as_f16_and_halve_the_weights() {
        let AnyField::Fast(half) = fast_field() else { unreachable!() };
        let mut full = half.clone();
        full.config.encoding.table_bits = 32;
        full.encoding.config.table_bits = 32;
        let size = |field: &FastField| {
            let dir = tempfile::tempdir().unwrap();
            let manifest = save_model(dir.path(), &AnyField::Fast(field.clone()), &info()).unwrap();
            let bytes = std::fs::read(dir.path().join(WEIGHTS_FILE)).unwrap();
            let tensors = SafeTensors::deserialize(&bytes).unwrap();
            (manifest.payloads[0].size_bytes, tensors.tensor("encoding.level0").unwrap().dtype())
        };
        let (half_bytes, half_dtype) = size(&half);
        let (full_bytes, full_dtype) = size(&full);
        assert_eq!((half_dtype, full_dtype), (Dtype::F16, Dtype::F32));
        let table_bytes = half.encoding.params.len() as u64 * 2;
        // Two bytes fewer per table entry; the JSON headers differ by a few offsets' digits.
        assert!((full_bytes - half_bytes).abs_diff(table_bytes) <= 64, "{full_bytes} vs {half_bytes}");
        assert_eq!(full.parameter_bytes() - half.parameter_bytes(), table_bytes as usize);
    }

    #[test]
    fn a_tampered_payload_is_refused_with_both_digests() {
        let dir = tempfile::tempdir().unwrap();
        save_model(dir.path(), &fast_field(), &info()).unwrap();
        let path = dir.path().join(WEIGHTS_FILE);
        let mut bytes = std::fs::read(&path).unwrap();
        let last = bytes.len() - 1;
        bytes[last] ^= 1;
        std::fs::write(&path, bytes).unwrap();
        let err = load_model(dir.path()).unwrap_err();
        assert!(matches!(err, ArtifactError::Digest { .. }), "{err}");
        assert!(err.to_string().contains("but the manifest says"), "{err}");
    }

    #[test]
    fn weights_with_the_wrong_shape_name_the_tensor() {
        let dir = tempfile::tempdir().unwrap();
        let mut manifest = save_model(dir.path(), &fast_field(), &info()).unwrap();
        manifest.model.hyper_parameters.insert("hidden_width".into(), 9.0);
        let bytes = std::fs::read(dir.path().join(WEIGHTS_FILE)).unwrap();
        let err = field_from_weights(&manifest, &bytes).unwrap_err();
        assert!(err.contains("head.0.weight") && err.contains("[9,"), "{err}");
    }
}

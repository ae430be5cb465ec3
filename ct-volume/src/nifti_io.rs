//! NIfTI-1 (`.nii`, `.nii.gz`) reading and writing, through the `nifti` crate.
//!
//! Geometry follows the NIfTI-1 standard: the sform when `sform_code > 0`, else the
//! qform when `qform_code > 0`, else the voxel sizes alone (with a note). The world
//! frame is NIfTI's RAS, our `patient` frame; spatial units come from `xyzt_units`
//! (millimetres when unset, with a note), converted to metres.

use std::path::Path;

use nifti::{NiftiHeader, NiftiObject, NiftiType, ReaderOptions};

use crate::volume::{Affine, Volume};
use crate::{CtScan, LoadReport, ScanError};

/// Largest accepted size along one axis, and in total: beyond, a header is corrupt.
pub const MAX_AXIS: usize = 4096;
pub const MAX_VOXELS: usize = 1 << 31;

/// Reads a NIfTI-1 CT volume in Hounsfield units (stored values times `scl_slope` plus
/// `scl_inter`), reoriented to canonical axes.
pub fn read_nifti(path: &Path) -> Result<(CtScan, LoadReport), ScanError> {
    let nifti_err = |detail: String| ScanError::Nifti { path: path.to_owned(), detail };
    if !path.exists() {
        return Err(ScanError::io(path, std::io::Error::new(std::io::ErrorKind::NotFound, "no such file")));
    }
    let object = ReaderOptions::new().read_file(path).map_err(|e| nifti_err(e.to_string()))?;
    let header = object.header().clone();
    let description = String::from_utf8_lossy(&header.descrip).trim_end_matches('\0').trim().to_owned();
    let mut report = LoadReport {
        source: path.display().to_string(),
        files: 1,
        notes: Vec::new(),
        description,
        ..Default::default()
    };

    let dim = header.dim;
    let rank = dim[0] as usize;
    if !(3..=7).contains(&rank) || dim[4..=rank.min(7)].iter().any(|&d| d > 1) {
        return Err(ScanError::NotThreeD { path: path.to_owned(), dims: dim[1..=rank.clamp(1, 7)].to_vec() });
    }
    let dims = [dim[1] as usize, dim[2] as usize, dim[3] as usize];
    check_size(path, dims)?;

    let affine = header_affine(&header, &mut report)
        .map_err(|detail| ScanError::BadGeometry { path: path.to_owned(), detail })?;
    let datatype = header.data_type().map_err(|e| nifti_err(e.to_string()))?;
    let volume = object.into_volume();
    let raw: Vec<f32> = match datatype {
        NiftiType::Uint8 => convert(volume.into_nifti_typed_data::<u8>(), |v| v as f32),
        NiftiType::Int8 => convert(volume.into_nifti_typed_data::<i8>(), |v| v as f32),
        NiftiType::Int16 => convert(volume.into_nifti_typed_data::<i16>(), |v| v as f32),
        NiftiType::Uint16 => convert(volume.into_nifti_typed_data::<u16>(), |v| v as f32),
        NiftiType::Int32 => convert(volume.into_nifti_typed_data::<i32>(), |v| v as f32),
        NiftiType::Uint32 => convert(volume.into_nifti_typed_data::<u32>(), |v| v as f32),
        NiftiType::Float32 => convert(volume.into_nifti_typed_data::<f32>(), |v| v),
        NiftiType::Float64 => convert(volume.into_nifti_typed_data::<f64>(), |v| v as f32),
        other => return Err(ScanError::Unsupported { path: path.to_owned(), detail: format!("data type {other:?}") }),
    }
    .map_err(|e| nifti_err(e.to_string()))?;
    let expected = dims.iter().product::<usize>();
    if raw.len() < expected {
        return Err(nifti_err(format!("{} voxels stored, {expected} expected", raw.len())));
    }
    let (slope, inter) = if header.scl_slope != 0.0 && header.scl_slope.is_finite() {
        (header.scl_slope, header.scl_inter)
    } else {
        (1.0, 0.0)
    };
    let mut data = raw;
    data.truncate(expected);
    for (index, v) in data.iter_mut().enumerate() {
        *v = *v * slope + inter;
        if !v.is_finite() {
            return Err(ScanError::NonFinite { path: path.to_owned(), index });
        }
    }
    let scan = Volume { dims, data, affine };
    canonical(scan, path, &mut report)
}

fn convert<T: Copy>(data: nifti::Result<Vec<T>>, f: impl Fn(T) -> f32) -> nifti::Result<Vec<f32>> {
    data.map(|v| v.into_iter().map(f).collect())
}

pub(crate) fn check_size(path: &Path, dims: [usize; 3]) -> Result<(), ScanError> {
    let total = dims.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d));
    if dims.iter().any(|&d| d == 0 || d > MAX_AXIS) || total.is_none_or(|t| t > MAX_VOXELS) {
        return Err(ScanError::AbsurdSize {
            path: path.to_owned(),
            dims: dims.to_vec(),
            max_axis: MAX_AXIS,
            max_voxels: MAX_VOXELS,
        });
    }
    Ok(())
}

/// Reorients to canonical axes, noting any permutation or flip.
pub(crate) fn canonical(scan: CtScan, path: &Path, report: &mut LoadReport) -> Result<(CtScan, LoadReport), ScanError> {
    if scan.affine.is_canonical() {
        return Ok((scan, report.clone()));
    }
    let reoriented = scan.to_canonical().ok_or_else(|| ScanError::BadGeometry {
        path: path.to_owned(),
        detail: "voxel axes are oblique (two axes closest to the same patient axis)".into(),
    })?;
    if !reoriented.affine.is_canonical() {
        report.notes.push("grid is oblique to the patient axes; kept its rotation".into());
    } else {
        report.notes.push("reoriented voxel axes to +x, +y, +z of the patient frame (RAS)".into());
    }
    Ok((reoriented, report.clone()))
}

/// Metres per stored spatial unit.
fn unit_scale(header: &NiftiHeader, report: &mut LoadReport) -> f64 {
    match header.xyzt_units & 0x07 {
        1 => 1.0,
        2 => 1e-3,
        3 => 1e-6,
        _ => {
            report.notes.push("spatial unit not set; assumed millimetres".into());
            1e-3
        }
    }
}

fn header_affine(header: &NiftiHeader, report: &mut LoadReport) -> Result<Affine, String> {
    let scale = unit_scale(header, report);
    let (origin, axes) = if header.sform_code > 0 {
        let rows = [header.srow_x, header.srow_y, header.srow_z];
        let origin = [0, 1, 2].map(|r| rows[r][3] as f64);
        let axes = [0, 1, 2].map(|a| [0, 1, 2].map(|r| rows[r][a] as f64));
        (origin, axes)
    } else if header.qform_code > 0 {
        let (b, c, d) = (header.quatern_b as f64, header.quatern_c as f64, header.quatern_d as f64);
        let a = (1.0 - (b * b + c * c + d * d)).max(0.0).sqrt();
        #[rustfmt::skip]
        let r = [
            [a * a + b * b - c * c - d * d, 2.0 * (b * c - a * d), 2.0 * (b * d + a * c)],
            [2.0 * (b * c + a * d), a * a + c * c - b * b - d * d, 2.0 * (c * d - a * b)],
            [2.0 * (b * d - a * c), 2.0 * (c * d + a * b), a * a + d * d - c * c - b * b],
        ];
        let qfac = if header.pixdim[0] < 0.0 { -1.0 } else { 1.0 };
        let spacing = [header.pixdim[1] as f64, header.pixdim[2] as f64, header.pixdim[3] as f64 * qfac];
        let origin = [header.quatern_x as f64, header.quatern_y as f64, header.quatern_z as f64];
        let axes = [0, 1, 2].map(|col| [0, 1, 2].map(|row| r[row][col] * spacing[col]));
        (origin, axes)
    } else {
        report.notes.push("no sform or qform: axes from voxel sizes alone".into());
        let spacing = [header.pixdim[1] as f64, header.pixdim[2] as f64, header.pixdim[3] as f64];
        ([0.0; 3], [[spacing[0], 0.0, 0.0], [0.0, spacing[1], 0.0], [0.0, 0.0, spacing[2]]])
    };
    let origin = origin.map(|v| v * scale);
    let axes = axes.map(|col| col.map(|v| v * scale));
    let affine = Affine { origin, axes };
    validate_affine(&affine)?;
    Ok(affine)
}

pub(crate) fn validate_affine(affine: &Affine) -> Result<(), String> {
    if !affine.origin.iter().chain(affine.axes.iter().flatten()).all(|v| v.is_finite()) {
        return Err("transform has non-finite entries".into());
    }
    let s = affine.spacing();
    if s.iter().any(|&v| v <= 1e-7 || v > 0.1) {
        return Err(format!("voxel spacing {:?} mm is not between 1e-4 and 100 mm", s.map(|v| v * 1e3)));
    }
    let [a, b, c] = affine.axes;
    let det =
        a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0]) + a[2] * (b[0] * c[1] - b[1] * c[0]);
    if det.abs() < 1e-3 * s[0] * s[1] * s[2] {
        return Err("voxel axes are degenerate (transform is singular)".into());
    }
    Ok(())
}

/// Writes `volume` as float32 NIfTI-1 (gzip when the path ends in `.gz`) with its
/// affine in millimetres, each value multiplied by `value_scale` (e.g. 1000 to store
/// metres as millimetres).
pub fn write_nifti_f32(
    path: &Path,
    volume: &Volume<f32>,
    value_scale: f32,
    description: &str,
) -> Result<(), ScanError> {
    let data: Vec<f32> = volume.data.iter().map(|v| v * value_scale).collect();
    write(path, volume, data, description)
}

/// Writes `volume` as int16 NIfTI-1 (values rounded and clamped), for CT volumes in HU.
pub fn write_nifti_i16(path: &Path, volume: &Volume<f32>, description: &str) -> Result<(), ScanError> {
    let data: Vec<i16> = volume.data.iter().map(|v| v.round().clamp(i16::MIN as f32, i16::MAX as f32) as i16).collect();
    write(path, volume, data, description)
}

fn write<T: nifti::DataElement + bytemuck::Pod>(
    path: &Path,
    volume: &Volume<f32>,
    data: Vec<T>,
    description: &str,
) -> Result<(), ScanError> {
    let [nx, ny, nz] = volume.dims;
    // Our data is i fastest, i.e. a C-order array indexed [k][j][i]; the writer wants
    // an array indexed [i][j][k], which it writes in NIfTI's i-fastest order.
    let array = ndarray::Array3::from_shape_vec((nz, ny, nx), data)
        .map_err(|e| ScanError::Nifti { path: path.to_owned(), detail: e.to_string() })?;
    let array = array.reversed_axes();
    let header = header_for(volume, description);
    nifti::writer::WriterOptions::new(path)
        .reference_header(&header)
        .write_nifti(&array)
        .map_err(|e| ScanError::Nifti { path: path.to_owned(), detail: e.to_string() })
}

fn header_for(volume: &Volume<f32>, description: &str) -> NiftiHeader {
    let mm = |v: f64| (v * 1e3) as f32;
    let a = volume.affine;
    let spacing = a.spacing();
    let mut header = NiftiHeader {
        pixdim: [1.0, mm(spacing[0]), mm(spacing[1]), mm(spacing[2]), 1.0, 1.0, 1.0, 1.0],
        xyzt_units: 2,
        sform_code: 1,
        srow_x: [mm(a.axes[0][0]), mm(a.axes[1][0]), mm(a.axes[2][0]), mm(a.origin[0])],
        srow_y: [mm(a.axes[0][1]), mm(a.axes[1][1]), mm(a.axes[2][1]), mm(a.origin[1])],
        srow_z: [mm(a.axes[0][2]), mm(a.axes[1][2]), mm(a.axes[2][2]), mm(a.origin[2])],
        ..NiftiHeader::default()
    };
    if a.is_canonical() {
        // An axis-aligned grid also has an exact qform: identity rotation.
        header.qform_code = 1;
        header.quatern_b = 0.0;
        header.quatern_c = 0.0;
        header.quatern_d = 0.0;
        header.quatern_x = mm(a.origin[0]);
        header.quatern_y = mm(a.origin[1]);
        header.quatern_z = mm(a.origin[2]);
    } else {
        header.qform_code = 0;
    }
    let mut descrip = description.as_bytes().to_vec();
    descrip.truncate(79);
    header.descrip = descrip;
    header
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn written_volumes_read_back_with_their_geometry() {
        let dir = tempfile::tempdir().unwrap();
        let affine = Affine::diagonal([0.001, 0.0015, 0.003], [-0.05, 0.02, 0.1]);
        let v = Volume { dims: [5, 4, 3], data: (0..60).map(|x| x as f32 * 10.0 - 300.0).collect(), affine };
        for name in ["v.nii", "v.nii.gz"] {
            let path = dir.path().join(name);
            write_nifti_i16(&path, &v, "test").unwrap();
            let (back, _) = read_nifti(&path).unwrap();
            assert_eq!(back.dims, v.dims);
            assert_eq!(back.data, v.data);
            for a in 0..3 {
                assert!((back.affine.origin[a] - affine.origin[a]).abs() < 1e-9);
                assert!((back.affine.spacing()[a] - affine.spacing()[a]).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn truncated_and_garbage_files_are_errors_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let v = Volume { dims: [8, 8, 8], data: vec![1.0; 512], affine: Affine::diagonal([0.001; 3], [0.0; 3]) };
        let path = dir.path().join("whole.nii");
        write_nifti_f32(&path, &v, 1.0, "").unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let cut = dir.path().join("cut.nii");
        std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
        let err = read_nifti(&cut).unwrap_err();
        assert!(err.to_string().contains("cut.nii"), "{err}");
        let junk = dir.path().join("junk.nii.gz");
        std::fs::write(&junk, b"this is not a scan").unwrap();
        let err = read_nifti(&junk).unwrap_err();
        assert!(err.to_string().contains("junk.nii.gz"), "{err}");
        let missing = read_nifti(&dir.path().join("missing.nii")).unwrap_err();
        assert!(matches!(missing, ScanError::Io { .. }), "{missing}");
    }

    #[test]
    fn non_finite_voxels_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut v = Volume { dims: [4, 4, 4], data: vec![0.0; 64], affine: Affine::diagonal([0.001; 3], [0.0; 3]) };
        v.data[37] = f32::NAN;
        let path = dir.path().join("nan.nii");
        write_nifti_f32(&path, &v, 1.0, "").unwrap();
        assert!(matches!(read_nifti(&path), Err(ScanError::NonFinite { index: 37, .. })));
    }

    #[test]
    fn absurd_sizes_are_refused() {
        assert!(matches!(check_size(Path::new("x"), [5000, 10, 10]), Err(ScanError::AbsurdSize { .. })));
        assert!(matches!(check_size(Path::new("x"), [4096, 4096, 4096]), Err(ScanError::AbsurdSize { .. })));
        assert!(matches!(check_size(Path::new("x"), [0, 10, 10]), Err(ScanError::AbsurdSize { .. })));
        assert!(check_size(Path::new("x"), [512, 512, 350]).is_ok());
    }
}

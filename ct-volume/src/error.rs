//! The typed errors of scan reading: each names the file (or folder) and what was wrong.

use std::path::PathBuf;

/// A scan could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ScanError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a readable NIfTI-1 file: {detail}")]
    Nifti { path: PathBuf, detail: String },
    #[error("{path}: not a readable DICOM file: {detail}")]
    Dicom { path: PathBuf, detail: String },
    #[error("{path}: missing DICOM tag {tag}")]
    MissingTag { path: PathBuf, tag: &'static str },
    #[error("{path}: bad value for {tag}: {detail}")]
    BadTag { path: PathBuf, tag: &'static str, detail: String },
    #[error("{path}: modality is {modality:?}, expected CT")]
    WrongModality { path: PathBuf, modality: String },
    #[error("{path}: unsupported: {detail}")]
    Unsupported { path: PathBuf, detail: String },
    #[error("{path}: volume is not 3-D: dimensions {dims:?}")]
    NotThreeD { path: PathBuf, dims: Vec<u16> },
    #[error("{path}: absurd size {dims:?} (each axis at most {max_axis}, at most {max_voxels} voxels)")]
    AbsurdSize { path: PathBuf, dims: Vec<usize>, max_axis: usize, max_voxels: usize },
    #[error("{path}: voxel {index} is not a finite number")]
    NonFinite { path: PathBuf, index: usize },
    #[error("{path}: bad geometry: {detail}")]
    BadGeometry { path: PathBuf, detail: String },
    #[error("{path}: no DICOM files found")]
    NoFiles { path: PathBuf },
    #[error("{path}: several series found, choose one by series UID: {}", .series.join("; "))]
    MixedSeries { path: PathBuf, series: Vec<String> },
    #[error("{path}: series {uid} not found; found: {}", .found.join("; "))]
    SeriesNotFound { path: PathBuf, uid: String, found: Vec<String> },
    #[error("{path}: no CT image series to take as the volume; found: {}", .found.join("; "))]
    NoCtSeries { path: PathBuf, found: Vec<String> },
    #[error("{path}: series {uid} is a localizer (scout), never a volume")]
    Localizer { path: PathBuf, uid: String },
    #[error("{path}: slices disagree: {detail}")]
    InconsistentSlices { path: PathBuf, detail: String },
    #[error("{path}: the slices are sheared against their normal by {min_degrees:.2} to {max_degrees:.2} degrees and do not lie on one line, as a gantry tilt's do ({detail}); not a series that can be put on one grid")]
    IrregularStack { path: PathBuf, min_degrees: f64, max_degrees: f64, detail: String },
    #[error("{path}: missing slices: gap of {gap_mm:.3} mm between slices at {from_mm:.3} and {to_mm:.3} mm along the normal (typical gap {typical_mm:.3} mm)")]
    MissingSlices { path: PathBuf, gap_mm: f64, from_mm: f64, to_mm: f64, typical_mm: f64 },
    #[error("{path}: two slices at the same position {position_mm:.3} mm along the normal")]
    DuplicateSlices { path: PathBuf, position_mm: f64 },
    #[error("region of interest {detail}")]
    BadRegion { detail: String },
}

impl ScanError {
    pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        ScanError::Io { path: path.to_owned(), source }
    }
}

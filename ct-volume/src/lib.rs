//! CT volumes for Telefield: reading real scans (NIfTI-1 and DICOM CT series) into
//! Hounsfield units on a regular grid in the `patient` frame (metres), separating air
//! from tissue, and a procedural head-and-neck phantom so the system runs with no data.
//!
//! Every reader returns a [`Volume`] in canonical orientation (voxel axes i, j, k run
//! along +x, +y, +z of the patient frame, RAS as in NIfTI), so the same scan stored as
//! NIfTI or as DICOM loads to the identical array and geometry.

pub mod dicom;
pub mod error;
pub mod exact;
pub mod isosurface;
pub mod mask;
pub mod nifti_io;
pub mod phantom;
pub mod sample_data;
mod vec3;
pub mod volume;

use std::path::Path;

pub use error::ScanError;
pub use volume::{Affine, Volume};

/// A CT scan: Hounsfield units on a grid with its voxel-to-patient transform.
pub type CtScan = Volume<f32>;

/// What a reader did, for the user to check.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LoadReport {
    /// The file or folder read.
    pub source: String,
    /// How many files contributed (1 for NIfTI).
    pub files: usize,
    /// Anything a person should know: resampling, axis flips, defaults applied.
    pub notes: Vec<String>,
    /// The file's own description (NIfTI `descrip`), empty when it has none.
    pub description: String,
    /// A DICOM series' gantry tilt, degrees, when its slices were sheared against their
    /// normal and were resampled onto an orthogonal grid (see [`dicom`]).
    pub gantry_tilt_degrees: Option<f64>,
    /// How a DICOM series' pixel data was compressed with loss (syntax, ratio, method),
    /// when it was: lossy pixel data is a clinical fact the surgical team must see.
    pub lossy_compression: Option<String>,
}

/// Reads a scan: a `.nii` / `.nii.gz` file, or a folder holding one DICOM CT series.
pub fn load_scan(path: &Path) -> Result<(CtScan, LoadReport), ScanError> {
    if path.is_dir() {
        dicom::read_series(path, None)
    } else {
        nifti_io::read_nifti(path)
    }
}

/// sha256 of a scan's source: the file's bytes, or for a DICOM folder the bytes of its
/// regular files, nested ones included, in path order. It ties a field manifest (and a study) to the scan it
/// came from.
pub fn source_sha256(path: &Path) -> std::io::Result<String> {
    use sha2::{Digest, Sha256};
    let read = |file: &Path| {
        std::fs::read(file).map_err(|e| std::io::Error::new(e.kind(), format!("cannot read {}: {e}", file.display())))
    };
    let mut hasher = Sha256::new();
    if path.is_dir() {
        // Nested folders too (a PACS export's patient/study/series tree), by path.
        let mut files = Vec::new();
        let mut pending = vec![path.to_owned()];
        while let Some(folder) = pending.pop() {
            for entry in std::fs::read_dir(&folder)
                .map_err(|e| std::io::Error::new(e.kind(), format!("cannot list {}: {e}", folder.display())))?
            {
                // The entry's own type: a link is not followed (no cycles).
                let entry = entry?;
                let kind = entry.file_type()?;
                if kind.is_dir() {
                    pending.push(entry.path());
                } else if kind.is_file() {
                    files.push(entry.path());
                }
            }
        }
        files.sort();
        for file in files {
            hasher.update(read(&file)?);
        }
    } else {
        hasher.update(read(path)?);
    }
    Ok(hasher.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// Lower-case hex sha256 of a scan's source (the file, or the DICOM files in slice
/// order), recorded in field manifests to tie a field to the scan it came from.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::{Digest, Sha256};
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

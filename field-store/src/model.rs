//! The file side of field models: reading the distance volume a command is given, the
//! scan report written beside it, and the `x,y,z` / `x,y,z,d,gx,gy,gz` point files of
//! `query`.

use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};

use ct_volume::LoadReport;
use neural_field::sdf_volume::SdfVolumeError;
use neural_field::{DistanceField, QueryError, SdfVolume};
use serde::{Deserialize, Serialize};

/// What went wrong with a distance volume, a scan report or a point file.
#[derive(Debug, thiserror::Error)]
pub enum ModelFileError {
    #[error("cannot use {} as a distance volume: {source}", path.display())]
    Volume { path: PathBuf, source: SdfVolumeError },
    #[error("cannot {doing} {name}: {source}")]
    Io { doing: &'static str, name: String, source: std::io::Error },
    #[error("{} is not a scan report ({SCAN_REPORT_FORMAT}): {source}", path.display())]
    NotAReport { path: PathBuf, source: serde_json::Error },
    #[error("{}: format {found:?}, expected {SCAN_REPORT_FORMAT:?}", path.display())]
    ReportFormat { path: PathBuf, found: String },
    #[error(
        "{} reports scan {}, but {} was made from scan {}; remove the stale report or make the volume again",
        report.display(), short(reported), volume.display(), short(actual)
    )]
    OtherScan { report: PathBuf, reported: String, volume: PathBuf, actual: String },
    #[error("{name} line {line}: {problem}")]
    BadPoint { name: String, line: usize, problem: String },
    #[error("query: {0}")]
    Query(#[from] QueryError),
}

/// The first 16 hex digits of a digest, as messages show it.
fn short(sha: &str) -> &str {
    &sha[..sha.len().min(16)]
}

fn io(doing: &'static str, name: impl std::fmt::Display) -> impl FnOnce(std::io::Error) -> ModelFileError {
    let name = name.to_string();
    move |source| ModelFileError::Io { doing, name, source }
}

/// Reads a distance volume written by `field-store sdf`.
pub fn read_sdf(path: &Path) -> Result<SdfVolume, ModelFileError> {
    SdfVolume::read_nifti_mm(path).map_err(|source| ModelFileError::Volume { path: path.to_owned(), source })
}

/// The `format` of a scan report.
pub const SCAN_REPORT_FORMAT: &str = "telefield-scan-report/1";

/// What `field-store sdf` read and what reading it did or warned about, written beside
/// the distance volume (`head.nii.gz` -> `head.scan-report.json`, as dcm2niix writes its
/// BIDS sidecar beside a NIfTI, under a name of its own so that sidecar is never taken
/// for it), so that `train --sdf` carries the notes (a gantry tilt corrected, slices
/// resampled, lossy pixel data) into the field's signed manifest. A scan rewritten as
/// NIfTI from another (the demo's) may carry one too, which `train --ct` takes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScanReport {
    pub format: String,
    /// The file or folder read, and how many files made the volume.
    pub source: String,
    pub files: usize,
    /// The scan's sha256 (`ct_volume::source_sha256`), as the volume's description
    /// names it: a report is only taken for the volume made from the same scan.
    pub source_scan_sha256: String,
    pub gantry_tilt_degrees: Option<f64>,
    pub lossy_compression: Option<String>,
    pub notes: Vec<String>,
}

impl ScanReport {
    pub fn new(report: &LoadReport, source_scan_sha256: &str) -> Self {
        ScanReport {
            format: SCAN_REPORT_FORMAT.to_owned(),
            source: report.source.clone(),
            files: report.files,
            source_scan_sha256: source_scan_sha256.to_owned(),
            gantry_tilt_degrees: report.gantry_tilt_degrees,
            lossy_compression: report.lossy_compression.clone(),
            notes: report.notes.clone(),
        }
    }
}

/// Where the scan report of the distance volume `sdf` lies.
pub fn scan_report_path(sdf: &Path) -> PathBuf {
    let name = sdf.file_name().and_then(|n| n.to_str()).unwrap_or("sdf");
    let stem = name.strip_suffix(".gz").unwrap_or(name);
    let stem = stem.strip_suffix(".nii").unwrap_or(stem);
    sdf.with_file_name(format!("{stem}.scan-report.json"))
}

/// Writes `report` beside the distance volume `sdf`; returns where.
pub fn write_scan_report(sdf: &Path, report: &ScanReport) -> Result<PathBuf, ModelFileError> {
    let path = scan_report_path(sdf);
    let mut json = serde_json::to_vec_pretty(report).expect("reports serialise");
    json.push(b'\n');
    std::fs::write(&path, json).map_err(io("write", path.display()))?;
    Ok(path)
}

/// The notes of the scan the distance volume `sdf` was made from: its scan report's,
/// none when it has no report beside it (a volume made elsewhere). A report that is
/// not one, or is another scan's, is an error: its notes must not be lost or misplaced.
pub fn read_scan_notes(sdf: &Path, source_scan_sha256: &str) -> Result<Option<Vec<String>>, ModelFileError> {
    let path = scan_report_path(sdf);
    let bytes = match std::fs::read(&path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        other => other.map_err(io("read", path.display()))?,
    };
    let report: ScanReport =
        serde_json::from_slice(&bytes).map_err(|source| ModelFileError::NotAReport { path: path.clone(), source })?;
    if report.format != SCAN_REPORT_FORMAT {
        return Err(ModelFileError::ReportFormat { path, found: report.format });
    }
    if report.source_scan_sha256 != source_scan_sha256 {
        return Err(ModelFileError::OtherScan {
            report: path,
            reported: report.source_scan_sha256,
            volume: sdf.to_owned(),
            actual: source_scan_sha256.to_owned(),
        });
    }
    Ok(Some(report.notes))
}

/// Reads `x,y,z` rows (metres, patient frame); a first line that is not numbers is a
/// header; blank lines and `#` comments are skipped.
pub fn read_points(reader: impl BufRead, name: &str) -> Result<Vec<[f64; 3]>, ModelFileError> {
    let bad = |n: usize, problem: String| ModelFileError::BadPoint { name: name.to_owned(), line: n + 1, problem };
    let mut points = Vec::new();
    for (n, line) in reader.lines().enumerate() {
        let line = line.map_err(io("read", name))?;
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        let parsed: Result<Vec<f64>, _> = fields.iter().map(|f| f.parse::<f64>()).collect();
        match parsed {
            Ok(v) if v.len() == 3 && v.iter().all(|x| x.is_finite()) => points.push([v[0], v[1], v[2]]),
            Ok(v) if v.len() == 3 => return Err(bad(n, "coordinates must be finite".into())),
            Ok(v) => return Err(bad(n, format!("expected 3 numbers x,y,z, found {}", v.len()))),
            Err(_) if points.is_empty() && n == 0 => continue,
            Err(e) => return Err(bad(n, format!("{e}: {line:?}"))),
        }
    }
    Ok(points)
}

/// Answers `points` with `field` and writes `x,y,z,d,gx,gy,gz` rows with a header.
pub fn write_answers(
    field: &dyn DistanceField,
    points: &[[f64; 3]],
    mut out: impl Write,
    name: &str,
) -> Result<(), ModelFileError> {
    let mut d = vec![0.0; points.len()];
    let mut g = vec![[0.0; 3]; points.len()];
    field.query(points, &mut d, &mut g)?;
    let mut write = || -> std::io::Result<()> {
        writeln!(out, "x,y,z,d,gx,gy,gz")?;
        for ((p, d), g) in points.iter().zip(&d).zip(&g) {
            writeln!(out, "{},{},{},{},{},{},{}", p[0], p[1], p[2], d, g[0], g[1], g[2])?;
        }
        out.flush()
    };
    write().map_err(io("write", name))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_scan_report_lies_beside_its_volume_and_only_its_own_scan_s_notes_are_taken() {
        let dir = tempfile::tempdir().unwrap();
        let sdf = dir.path().join("head.nii.gz");
        assert_eq!(scan_report_path(&sdf), dir.path().join("head.scan-report.json"));
        assert_eq!(scan_report_path(&dir.path().join("a.b.nii")), dir.path().join("a.b.scan-report.json"));
        assert_eq!(read_scan_notes(&sdf, &"ab".repeat(32)).unwrap(), None, "no report, no notes");
        let load = LoadReport {
            source: "series/".into(),
            files: 40,
            notes: vec!["gantry tilt of 7.59 degrees: resampled".into()],
            gantry_tilt_degrees: Some(7.59),
            ..Default::default()
        };
        write_scan_report(&sdf, &ScanReport::new(&load, &"ab".repeat(32))).unwrap();
        assert_eq!(read_scan_notes(&sdf, &"ab".repeat(32)).unwrap(), Some(load.notes.clone()));
        let other = read_scan_notes(&sdf, &"cd".repeat(32)).unwrap_err().to_string();
        assert!(other.contains("reports scan abababab") && other.contains("from scan cdcdcdcd"), "{other}");
        std::fs::write(scan_report_path(&sdf), "{\"notes\": []}").unwrap();
        let bad = read_scan_notes(&sdf, &"ab".repeat(32)).unwrap_err().to_string();
        assert!(bad.contains("is not a scan report"), "{bad}");
    }

    #[test]
    fn point_files_take_a_header_and_comments_and_name_bad_lines() {
        let text = "x,y,z\n# a comment\n0.1, 0.2,0.3\n\n-1e-3,0,2\n";
        assert_eq!(read_points(text.as_bytes(), "p.csv").unwrap(), vec![[0.1, 0.2, 0.3], [-1e-3, 0.0, 2.0]]);
        let err = read_points("0,0,0\n1,2\n".as_bytes(), "p.csv").unwrap_err().to_string();
        assert!(err.contains("line 2") && err.contains("found 2"), "{err}");
        let err = read_points("0,0,0\n1,x,2\n".as_bytes(), "p.csv").unwrap_err().to_string();
        assert!(err.contains("line 2"), "{err}");
        assert!(read_points("nan,0,0\n".as_bytes(), "p.csv").is_err());
    }
}

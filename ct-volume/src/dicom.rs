//! DICOM CT series through the dicom-rs crates, from a folder as PACS exports it.
//!
//! The folder is walked with its nested folders (a DICOMDIR's patient/study/series
//! tree, files without an extension) and every file's header is read without its
//! pixels. Files without DICOM's part-10 marker are skipped; the DICOMDIR, reports
//! (dose reports among them), presentation states and documents are listed as series
//! of their own, never read as slices; a localizer (scout) is never the volume. The
//! series asked for by UID is read, or without one the only CT volume series (or the
//! only axial one among several); otherwise the reader lists what it found.
//!
//! Slices are ordered by their position along the slice normal (ImagePositionPatient
//! projected on ImageOrientationPatient's row x column), never by file name or
//! InstanceNumber. Geometry rules, so no slice is ever silently mis-placed:
//! - every slice must share rows, columns, orientation and pixel spacing;
//! - a gantry-tilted series (slice positions sheared against the normal) is resampled
//!   onto an orthogonal grid, as dcm2niix corrects tilt: the in-plane axes are kept,
//!   the slice axis becomes the normal, and each slice is shifted within its own plane
//!   by its offset from the first slice's normal line (bilinear within the slice), so
//!   every voxel holds the value acquired at its true patient position and the affine is
//!   exact. Nothing is made up: a voxel whose position no slice acquired (the wedge the
//!   shear leaves at each end of the field of view) is tissue ([`UNACQUIRED_HU`]), the
//!   conservative value for a distance field. The tilt and the shift go in the report.
//!   Slices sheared by different amounts (positions not on one line) are refused;
//! - two slices at the same position are refused;
//! - uneven gaps within 1.5x the typical gap are resampled onto a regular grid at the
//!   typical (median) gap by linear interpolation along the normal, with a note; a gap
//!   beyond that means slices are missing and is refused.
//!
//! DICOM's patient frame is LPS; ours is RAS (as NIfTI), so x and y change sign.
//! Pixel data may be native (little-endian, also deflated) or compressed as PACS export
//! it: JPEG Lossless (process 14, and its selection value 1), JPEG 2000 (lossless and
//! lossy), RLE Lossless, JPEG Baseline and Extended, decoded by dicom-rs's
//! `dicom-pixeldata` (pure Rust decoders: `jpeg-decoder`, OpenJPEG's Rust port
//! `openjp2`), and JPEG-LS (lossless and near-lossless) by `pure_jpegls` (dicom-rs
//! decodes JPEG-LS through CharLS, whose build needs CMake), each to the stored values
//! the uncompressed series holds, then rescaled as those. Lossy pixel data (a
//! lossy-only syntax, JPEG 2000 or JPEG-LS near-lossless not declared lossless, or
//! LossyImageCompression "01") is read with a warning in the report
//! ([`crate::LoadReport::lossy_compression`]): its HU are not the acquired ones.
//! Big-endian data is refused by name, and so is a multi-frame object (Enhanced CT's
//! whole volume in one file), never read as its first frame.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use dicom_dictionary_std::tags;
use dicom_object::{open_file, DefaultDicomObject};

use crate::nifti_io::{canonical, check_size, validate_affine};
use crate::volume::{Affine, Volume};
use crate::{CtScan, LoadReport, ScanError};

/// Transfer syntaxes whose pixel data we read directly.
const NATIVE_SYNTAXES: [&str; 3] = ["1.2.840.10008.1.2", "1.2.840.10008.1.2.1", "1.2.840.10008.1.2.1.99"];

/// How a compressed syntax's pixel data may have lost information.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Loss {
    /// Lossless by definition.
    None,
    /// Lossy unless the file declares otherwise (LossyImageCompression "00").
    Possible,
    /// Lossy by definition.
    Always,
}

/// The encapsulated transfer syntaxes decoded here, by UID: name and loss.
const COMPRESSED_SYNTAXES: [(&str, &str, Loss); 9] = [
    ("1.2.840.10008.1.2.4.57", "JPEG Lossless (process 14)", Loss::None),
    ("1.2.840.10008.1.2.4.70", "JPEG Lossless (process 14, selection value 1)", Loss::None),
    ("1.2.840.10008.1.2.4.90", "JPEG 2000 (lossless only)", Loss::None),
    ("1.2.840.10008.1.2.4.91", "JPEG 2000", Loss::Possible),
    ("1.2.840.10008.1.2.5", "RLE Lossless", Loss::None),
    ("1.2.840.10008.1.2.4.50", "JPEG Baseline (process 1)", Loss::Always),
    ("1.2.840.10008.1.2.4.51", "JPEG Extended (processes 2 and 4)", Loss::Always),
    (JPEG_LS_LOSSLESS, "JPEG-LS Lossless", Loss::None),
    (JPEG_LS_NEAR_LOSSLESS, "JPEG-LS Near-Lossless", Loss::Possible),
];
const JPEG_LS_LOSSLESS: &str = "1.2.840.10008.1.2.4.80";
const JPEG_LS_NEAR_LOSSLESS: &str = "1.2.840.10008.1.2.4.81";

/// Tilt of the slice stack against its normal below which the stack counts as straight
/// (degrees): the shear it leaves over a 300 mm stack is under 0.3 mm.
const MAX_TILT_DEGREES: f64 = 0.05;
/// How far (a share of the smaller pixel spacing) a slice may lie off the straight line
/// through the first and last slice positions: a gantry tilt is one angle for the whole
/// series, and positions are written to about 0.01 mm.
const MAX_OFF_LINE_PIXELS: f64 = 0.25;
/// Hounsfield units given to voxels no slice acquired after the tilt correction: water,
/// which every air threshold counts as tissue, so the field never sees free space where
/// the scanner saw nothing.
pub const UNACQUIRED_HU: f32 = 0.0;
/// Relative gap deviation below which a series counts as evenly spaced.
const EVEN_GAP_TOLERANCE: f64 = 0.01;
/// Gaps beyond this multiple of the typical one mean missing slices.
const MAX_GAP_RATIO: f64 = 1.5;

/// One slice's header values and pixels.
struct Slice {
    path: PathBuf,
    series_uid: String,
    series_description: String,
    rows: usize,
    columns: usize,
    /// Row direction (along increasing column index) and column direction, LPS.
    orientation: [f64; 6],
    /// Spacing between rows, then between columns, millimetres.
    pixel_spacing: [f64; 2],
    /// ImagePositionPatient, millimetres, LPS.
    position: [f64; 3],
    /// Hounsfield units, row-major (column index fastest).
    hu: Vec<f32>,
    /// How its pixel data was compressed with loss, when it was (syntax, ratio, method).
    lossy: Option<String>,
}

/// Most files a scan folder may hold (an export of a whole study is a few thousand).
const MAX_FILES: usize = 100_000;
/// Deepest folder nesting followed (PACS exports nest patient/study/series folders).
const MAX_DEPTH: usize = 16;
/// SOP classes of images that are not CT volumes' slices, and of non-image objects:
/// the media directory (DICOMDIR), structured reports (dose reports among them),
/// presentation states, key objects, encapsulated documents. Such files are listed,
/// never read as slices.
const NOT_SLICES: [&str; 6] = [
    "1.2.840.10008.1.3.10",         // Media Storage Directory (DICOMDIR)
    "1.2.840.10008.5.1.4.1.1.88.",  // structured reports (prefix), incl. X-Ray Radiation Dose SR
    "1.2.840.10008.5.1.4.1.1.11.",  // presentation states (prefix)
    "1.2.840.10008.5.1.4.1.1.104.", // encapsulated documents (prefix)
    "1.2.840.10008.5.1.4.1.1.7",    // secondary capture (screenshots, dose pages)
    "1.2.840.10008.5.1.4.1.1.66",   // raw data
];

/// One series found in a scan folder, as `field-store series` lists it.
#[derive(Debug, Clone, PartialEq)]
pub struct SeriesSummary {
    pub uid: String,
    pub description: String,
    pub modality: String,
    pub files: usize,
    /// Whether this can be a volume: CT image slices, not a localizer.
    pub volume: bool,
    /// A localizer (scout): ImageType names LOCALIZER.
    pub localizer: bool,
    /// The slices' plane by their normal's largest patient axis: axial, coronal,
    /// sagittal; empty for non-image objects.
    pub plane: &'static str,
    /// Largest tilt of the slice stack against its normal, degrees (0 for one slice).
    pub tilt_degrees: f64,
    /// Extent along the rows, the columns and the stack, millimetres.
    pub size_mm: [f64; 3],
}

impl std::fmt::Display for SeriesSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let kind = if self.localizer { "localizer".to_owned() } else { format!("{} {}", self.modality, self.plane) };
        write!(f, "{} ({} files, {}, {:?}", self.uid, self.files, kind.trim(), self.description)?;
        if !self.plane.is_empty() {
            let [a, b, c] = self.size_mm;
            write!(f, ", {a:.0} x {b:.0} x {c:.0} mm, tilt {:.2} deg", self.tilt_degrees)?;
        }
        write!(f, ")")
    }
}

/// The header of one file: what it is and, for image slices, where.
struct Header {
    path: PathBuf,
    series_uid: String,
    description: String,
    modality: String,
    /// Whether it is an image slice (not a report, a directory or a document).
    image: bool,
    localizer: bool,
    orientation: Option<[f64; 6]>,
    position: Option<[f64; 3]>,
    spacing: Option<[f64; 2]>,
    rows_columns: [usize; 2],
}

/// Every regular file under `dir`, nested folders included (not hidden ones, nor
/// obvious side files), in path order.
fn files_under(dir: &Path) -> Result<Vec<PathBuf>, ScanError> {
    let mut found = Vec::new();
    let mut pending = vec![(dir.to_owned(), 0usize)];
    while let Some((folder, depth)) = pending.pop() {
        for entry in std::fs::read_dir(&folder).map_err(|e| ScanError::io(&folder, e))? {
            let path = entry.map_err(|e| ScanError::io(&folder, e))?.path();
            let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
            if name.starts_with('.') {
                continue;
            }
            if path.is_dir() {
                if depth + 1 < MAX_DEPTH {
                    pending.push((path, depth + 1));
                }
            } else if path.is_file() && !(name.ends_with(".txt") || name.ends_with(".md")) {
                found.push(path);
                if found.len() > MAX_FILES {
                    return Err(ScanError::Unsupported {
                        path: dir.to_owned(),
                        detail: format!("more than {MAX_FILES} files; point at the study's or the series' folder"),
                    });
                }
            }
        }
    }
    found.sort();
    Ok(found)
}

/// Whether `path` carries DICOM's part-10 marker (`DICM` after a 128-byte preamble).
fn has_dicom_marker(path: &Path) -> bool {
    use std::io::Read;
    let mut head = [0u8; 132];
    std::fs::File::open(path).and_then(|mut f| f.read_exact(&mut head)).is_ok() && &head[128..] == b"DICM"
}

/// Reads one file's header (not its pixels). `None`: not a DICOM file at all (no
/// part-10 marker); a file with the marker that does not parse is an error naming it.
fn read_header(path: &Path) -> Result<Option<Header>, ScanError> {
    if !has_dicom_marker(path) {
        return Ok(None);
    }
    let obj = dicom_object::OpenFileOptions::new()
        .read_until(tags::PIXEL_DATA)
        .open_file(path)
        .map_err(|e| dicom_error(path, e))?;
    let sop_class = obj.meta().media_storage_sop_class_uid().trim_end_matches('\0').to_owned();
    let not_slice =
        NOT_SLICES.iter().any(|c| if c.ends_with('.') { sop_class.starts_with(c) } else { sop_class == *c });
    let modality = text(&obj, path, tags::MODALITY, "Modality (0008,0060)").unwrap_or_default();
    let series_uid = text(&obj, path, tags::SERIES_INSTANCE_UID, "SeriesInstanceUID (0020,000E)")
        .unwrap_or_else(|_| if not_slice { format!("({sop_class})") } else { String::new() });
    if series_uid.is_empty() {
        return Err(ScanError::MissingTag { path: path.to_owned(), tag: "SeriesInstanceUID (0020,000E)" });
    }
    let image_type = text(&obj, path, tags::IMAGE_TYPE, "ImageType (0008,0008)").unwrap_or_default();
    let image = !not_slice && obj.element(tags::ROWS).is_ok();
    let geometry = |tag, name| if image { floats::<6>(&obj, path, tag, name).ok() } else { None };
    Ok(Some(Header {
        path: path.to_owned(),
        series_uid,
        description: text(&obj, path, tags::SERIES_DESCRIPTION, "SeriesDescription").unwrap_or_default(),
        modality,
        image,
        localizer: image_type.split('\\').any(|v| v.trim().eq_ignore_ascii_case("LOCALIZER")),
        orientation: geometry(tags::IMAGE_ORIENTATION_PATIENT, "ImageOrientationPatient (0020,0037)"),
        position: image
            .then(|| floats::<3>(&obj, path, tags::IMAGE_POSITION_PATIENT, "ImagePositionPatient (0020,0032)").ok())
            .flatten(),
        spacing: image.then(|| floats::<2>(&obj, path, tags::PIXEL_SPACING, "PixelSpacing (0028,0030)").ok()).flatten(),
        rows_columns: [tags::ROWS, tags::COLUMNS]
            .map(|t| obj.element(t).ok().and_then(|e| e.to_int::<usize>().ok()).unwrap_or(0)),
    }))
}

/// One series' summary from its files' headers.
fn summarise(uid: &str, headers: &[&Header]) -> SeriesSummary {
    let first = headers[0];
    let image = headers.iter().all(|h| h.image);
    let (mut plane, mut tilt_degrees, mut size_mm) = ("", 0.0, [0.0; 3]);
    if let (true, Some(o), Some(sp)) = (image, first.orientation, first.spacing) {
        let row_dir = normalised([o[0], o[1], o[2]]);
        let col_dir = normalised([o[3], o[4], o[5]]);
        let normal = cross(row_dir, col_dir);
        let axis = (0..3).max_by(|&a, &b| normal[a].abs().total_cmp(&normal[b].abs())).unwrap_or(2);
        plane = ["sagittal", "coronal", "axial"][axis];
        let mut positions: Vec<[f64; 3]> = headers.iter().filter_map(|h| h.position).collect();
        positions.sort_by(|a, b| dot(*a, normal).total_cmp(&dot(*b, normal)));
        for w in positions.windows(2) {
            let d = [0, 1, 2].map(|c| w[1][c] - w[0][c]);
            let s = in_plane(d, normal);
            tilt_degrees = f64::max(tilt_degrees, dot(s, s).sqrt().atan2(dot(d, normal)).to_degrees());
        }
        let span = match (positions.first(), positions.last()) {
            (Some(a), Some(b)) => dot([0, 1, 2].map(|c| b[c] - a[c]), normal),
            _ => 0.0,
        };
        size_mm = [first.rows_columns[1] as f64 * sp[1], first.rows_columns[0] as f64 * sp[0], span];
    }
    SeriesSummary {
        uid: uid.to_owned(),
        description: first.description.clone(),
        modality: first.modality.clone(),
        files: headers.len(),
        volume: image && !headers.iter().any(|h| h.localizer) && first.modality == "CT",
        localizer: headers.iter().any(|h| h.localizer),
        plane,
        tilt_degrees,
        size_mm,
    }
}

/// The headers under `dir` by series, and how many files were not DICOM.
fn headers_by_series(dir: &Path) -> Result<(BTreeMap<String, Vec<Header>>, usize), ScanError> {
    let mut by_series: BTreeMap<String, Vec<Header>> = BTreeMap::new();
    let mut not_dicom = 0;
    for path in files_under(dir)? {
        match read_header(&path)? {
            Some(h) => by_series.entry(h.series_uid.clone()).or_default().push(h),
            None => not_dicom += 1,
        }
    }
    Ok((by_series, not_dicom))
}

/// Every series under `dir` (nested folders, a DICOMDIR's tree, files without an
/// extension), volumes or not, from their headers alone.
pub fn list_series(dir: &Path) -> Result<Vec<SeriesSummary>, ScanError> {
    let (by_series, _) = headers_by_series(dir)?;
    Ok(by_series.iter().map(|(uid, h)| summarise(uid, &h.iter().collect::<Vec<_>>())).collect())
}

/// Reads the CT series in `dir` (its files anywhere below it, among other series and
/// non-image objects). `series_uid` picks one; without it the only CT volume series
/// (CT image slices, not a localizer) is taken, or the only axial one among several;
/// otherwise the reader refuses and lists what it found.
pub fn read_series(dir: &Path, series_uid: Option<&str>) -> Result<(CtScan, LoadReport), ScanError> {
    let (mut by_series, not_dicom) = headers_by_series(dir)?;
    if by_series.is_empty() {
        return Err(ScanError::NoFiles { path: dir.to_owned() });
    }
    let summaries: Vec<SeriesSummary> =
        by_series.iter().map(|(uid, h)| summarise(uid, &h.iter().collect::<Vec<_>>())).collect();
    let found = || summaries.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    let chosen = match series_uid {
        Some(uid) => {
            let summary = summaries.iter().find(|s| s.uid == uid).ok_or_else(|| ScanError::SeriesNotFound {
                path: dir.to_owned(),
                uid: uid.to_owned(),
                found: found(),
            })?;
            if summary.localizer {
                return Err(ScanError::Localizer { path: dir.to_owned(), uid: uid.to_owned() });
            }
            summary
        }
        None => {
            let volumes: Vec<&SeriesSummary> = summaries.iter().filter(|s| s.volume).collect();
            let axial: Vec<&SeriesSummary> = volumes.iter().copied().filter(|s| s.plane == "axial").collect();
            match (volumes.as_slice(), axial.as_slice()) {
                ([one], _) | (_, [one]) => *one,
                ([], _) => match summaries.as_slice() {
                    // One series that is not CT: say what it is.
                    [only] if !only.plane.is_empty() && only.modality != "CT" => {
                        return Err(ScanError::WrongModality {
                            path: by_series[&only.uid][0].path.clone(),
                            modality: only.modality.clone(),
                        })
                    }
                    _ => return Err(ScanError::NoCtSeries { path: dir.to_owned(), found: found() }),
                },
                _ => return Err(ScanError::MixedSeries { path: dir.to_owned(), series: found() }),
            }
        }
    };
    let headers = by_series.remove(&chosen.uid).unwrap_or_default();
    let mut slices = Vec::with_capacity(headers.len());
    for h in &headers {
        slices.push(read_slice(&h.path)?);
    }
    let (scan, mut report) = assemble(dir, slices)?;
    let others = summaries.len() - 1;
    if others > 0 || not_dicom > 0 {
        report.notes.push(format!(
            "took series {} ({:?}, {} files); left {others} other series or objects and {not_dicom} non-DICOM files",
            chosen.uid, chosen.description, chosen.files
        ));
    }
    Ok((scan, report))
}

fn dicom_error(path: &Path, detail: impl ToString) -> ScanError {
    ScanError::Dicom { path: path.to_owned(), detail: detail.to_string() }
}

fn text(obj: &DefaultDicomObject, path: &Path, tag: dicom_core::Tag, name: &'static str) -> Result<String, ScanError> {
    let element = obj.element(tag).map_err(|_| ScanError::MissingTag { path: path.to_owned(), tag: name })?;
    let value =
        element.to_str().map_err(|e| ScanError::BadTag { path: path.to_owned(), tag: name, detail: e.to_string() })?;
    Ok(value.trim_matches(|c: char| c == '\0' || c.is_whitespace()).to_owned())
}

fn floats<const N: usize>(
    obj: &DefaultDicomObject,
    path: &Path,
    tag: dicom_core::Tag,
    name: &'static str,
) -> Result<[f64; N], ScanError> {
    let element = obj.element(tag).map_err(|_| ScanError::MissingTag { path: path.to_owned(), tag: name })?;
    let bad = |detail: String| ScanError::BadTag { path: path.to_owned(), tag: name, detail };
    let values = element.to_multi_float64().map_err(|e| bad(e.to_string()))?;
    if values.len() != N || !values.iter().all(|v| v.is_finite()) {
        return Err(bad(format!("expected {N} finite numbers, found {values:?}")));
    }
    let mut out = [0.0; N];
    out.copy_from_slice(&values);
    Ok(out)
}

fn optional_float(
    obj: &DefaultDicomObject,
    path: &Path,
    tag: dicom_core::Tag,
    name: &'static str,
    default: f64,
) -> Result<f64, ScanError> {
    match obj.element(tag) {
        Err(_) => Ok(default),
        Ok(element) => {
            let v = element.to_float64().map_err(|e| ScanError::BadTag {
                path: path.to_owned(),
                tag: name,
                detail: e.to_string(),
            })?;
            if v.is_finite() {
                Ok(v)
            } else {
                Err(ScanError::BadTag { path: path.to_owned(), tag: name, detail: format!("{v} is not finite") })
            }
        }
    }
}

/// Why a transfer syntax is refused, naming it and what to do.
fn unsupported_syntax(syntax: &str) -> String {
    match syntax {
        "1.2.840.10008.1.2.2" => format!("transfer syntax {syntax} (explicit VR big endian) is not read"),
        _ => format!("transfer syntax {syntax} (compressed pixel data of a kind not decoded here)"),
    }
}

/// How a slice's pixel data was compressed with loss, if it was: by its syntax (lossy
/// by definition, or JPEG 2000 not declared lossless) or by its own declaration
/// (LossyImageCompression "01", also on data decompressed since), with the ratio and
/// method it records.
fn lossy_compression(obj: &DefaultDicomObject, syntax: Option<(&str, Loss)>, declared: Option<&str>) -> Option<String> {
    let declared = declared.map(str::trim);
    let lossy = match syntax {
        Some((_, Loss::Always)) => true,
        Some((_, Loss::Possible)) => declared != Some("00"),
        _ => declared == Some("01"),
    };
    if !lossy {
        return None;
    }
    let recorded = |tag| obj.element(tag).ok().and_then(|e| e.to_str().ok()).map(|v| v.trim().replace('\\', "/"));
    // Named by the syntax when the syntax is why, otherwise by the declaration (a
    // lossless syntax or native data carrying an earlier lossy compression).
    let mut what = match syntax {
        Some((name, Loss::Always | Loss::Possible)) => name.to_owned(),
        _ => "lossy compression declared (LossyImageCompression 01)".to_owned(),
    };
    if let Some(ratio) = recorded(tags::LOSSY_IMAGE_COMPRESSION_RATIO) {
        what.push_str(&format!(", ratio {ratio}:1"));
    }
    if let Some(method) = recorded(tags::LOSSY_IMAGE_COMPRESSION_METHOD) {
        what.push_str(&format!(", method {method}"));
    }
    Some(what)
}

fn int(obj: &DefaultDicomObject, path: &Path, tag: dicom_core::Tag, name: &'static str) -> Result<i64, ScanError> {
    let element = obj.element(tag).map_err(|_| ScanError::MissingTag { path: path.to_owned(), tag: name })?;
    element.to_int::<i64>().map_err(|e| ScanError::BadTag { path: path.to_owned(), tag: name, detail: e.to_string() })
}

fn read_slice(path: &Path) -> Result<Slice, ScanError> {
    let obj = open_file(path).map_err(|e| dicom_error(path, e))?;
    let syntax = obj.meta().transfer_syntax().trim_end_matches('\0').to_owned();
    let compressed = COMPRESSED_SYNTAXES.iter().find(|(uid, _, _)| *uid == syntax);
    if !NATIVE_SYNTAXES.contains(&syntax.as_str()) && compressed.is_none() {
        return Err(ScanError::Unsupported { path: path.to_owned(), detail: unsupported_syntax(&syntax) });
    }
    let modality = text(&obj, path, tags::MODALITY, "Modality (0008,0060)")?;
    if modality != "CT" {
        return Err(ScanError::WrongModality { path: path.to_owned(), modality });
    }
    let series_uid = text(&obj, path, tags::SERIES_INSTANCE_UID, "SeriesInstanceUID (0020,000E)")?;
    let series_description = text(&obj, path, tags::SERIES_DESCRIPTION, "SeriesDescription").unwrap_or_default();
    let rows = int(&obj, path, tags::ROWS, "Rows (0028,0010)")?;
    let columns = int(&obj, path, tags::COLUMNS, "Columns (0028,0011)")?;
    let samples = int(&obj, path, tags::SAMPLES_PER_PIXEL, "SamplesPerPixel (0028,0002)").unwrap_or(1);
    let bits = int(&obj, path, tags::BITS_ALLOCATED, "BitsAllocated (0028,0100)")?;
    let bits_stored = match int(&obj, path, tags::BITS_STORED, "BitsStored (0028,0101)") {
        Err(ScanError::MissingTag { .. }) => bits,
        other => other?,
    };
    let signed = int(&obj, path, tags::PIXEL_REPRESENTATION, "PixelRepresentation (0028,0103)")? == 1;
    let bad_tag = |tag, detail: String| ScanError::BadTag { path: path.to_owned(), tag, detail };
    if !(1..=crate::nifti_io::MAX_AXIS as i64).contains(&rows)
        || !(1..=crate::nifti_io::MAX_AXIS as i64).contains(&columns)
    {
        return Err(bad_tag("Rows/Columns", format!("{rows} x {columns} is not a plausible image size")));
    }
    if samples != 1 {
        return Err(bad_tag("SamplesPerPixel (0028,0002)", format!("{samples}; CT is single-channel")));
    }
    if bits != 8 && bits != 16 {
        return Err(bad_tag("BitsAllocated (0028,0100)", format!("{bits}; only 8 and 16 are supported")));
    }
    if !(1..=bits).contains(&bits_stored) {
        return Err(bad_tag("BitsStored (0028,0101)", format!("{bits_stored} of {bits} allocated bits")));
    }
    let orientation = floats::<6>(&obj, path, tags::IMAGE_ORIENTATION_PATIENT, "ImageOrientationPatient (0020,0037)")?;
    let position = floats::<3>(&obj, path, tags::IMAGE_POSITION_PATIENT, "ImagePositionPatient (0020,0032)")?;
    let pixel_spacing = floats::<2>(&obj, path, tags::PIXEL_SPACING, "PixelSpacing (0028,0030)")?;
    if pixel_spacing.iter().any(|&s| !(1e-3..=100.0).contains(&s)) {
        return Err(bad_tag("PixelSpacing (0028,0030)", format!("{pixel_spacing:?} mm is not plausible")));
    }
    let slope = optional_float(&obj, path, tags::RESCALE_SLOPE, "RescaleSlope (0028,1053)", 1.0)?;
    let intercept = optional_float(&obj, path, tags::RESCALE_INTERCEPT, "RescaleIntercept (0028,1052)", 0.0)?;
    if slope == 0.0 {
        return Err(bad_tag("RescaleSlope (0028,1053)", "0 maps every pixel to one value".into()));
    }
    let element = obj
        .element(tags::PIXEL_DATA)
        .map_err(|_| ScanError::MissingTag { path: path.to_owned(), tag: "PixelData (7FE0,0010)" })?;
    let declared_lossy = obj.element(tags::LOSSY_IMAGE_COMPRESSION).ok().and_then(|e| e.to_str().ok());
    let mut lossy =
        lossy_compression(&obj, compressed.map(|(_, name, loss)| (*name, *loss)), declared_lossy.as_deref());
    // A multi-frame object (Enhanced CT) holds a volume in one file, each frame with its
    // own position in functional groups this reader does not interpret: reading its
    // first frame as the slice would be silently wrong.
    let frames = match int(&obj, path, tags::NUMBER_OF_FRAMES, "NumberOfFrames (0028,0008)") {
        Err(ScanError::MissingTag { .. }) => 1,
        other => other?,
    };
    if frames != 1 {
        return Err(ScanError::Unsupported {
            path: path.to_owned(),
            detail: format!(
                "a multi-frame object ({frames} frames, as Enhanced CT stores a volume); one slice per file is read"
            ),
        });
    }
    let pixels: std::borrow::Cow<[u8]> = match compressed {
        None => element.to_bytes().map_err(|e| bad_tag("PixelData (7FE0,0010)", e.to_string()))?,
        Some((uid, name, _)) if [JPEG_LS_LOSSLESS, JPEG_LS_NEAR_LOSSLESS].contains(uid) => {
            let frame = JpegLsFrame { rows: rows as u32, columns: columns as u32, bits, bits_stored, signed };
            let (pixels, near) =
                frame.decode(element).map_err(|e| bad_tag("PixelData (7FE0,0010)", format!("{name}: {e}")))?;
            // The stream says how lossy it is: NEAR bounds every sample's error, and a
            // near-lossless stream at NEAR 0 is exact.
            let named = format!("{name}, NEAR {near} (every stored value within {near} of the original)");
            let syntax = (near > 0).then_some((named.as_str(), Loss::Always));
            lossy = lossy_compression(&obj, syntax, declared_lossy.as_deref());
            pixels.into()
        }
        Some((_, name, _)) => {
            use dicom_pixeldata::PixelDecoder;
            let decoded =
                obj.decode_pixel_data().map_err(|e| bad_tag("PixelData (7FE0,0010)", format!("{name}: {e}")))?;
            if i64::from(decoded.bits_allocated()) != bits {
                return Err(bad_tag(
                    "PixelData (7FE0,0010)",
                    format!("{name} decoded to {} bits a sample, the header says {bits}", decoded.bits_allocated()),
                ));
            }
            decoded.into_data().into()
        }
    };
    let count = (rows * columns) as usize;
    let bytes_per = (bits / 8) as usize;
    if pixels.len() < count * bytes_per {
        return Err(bad_tag(
            "PixelData (7FE0,0010)",
            format!("{} bytes, {} expected (truncated file?)", pixels.len(), count * bytes_per),
        ));
    }
    let raw = |i: usize| -> f64 {
        match (bytes_per, signed) {
            (1, false) => pixels[i] as f64,
            (1, true) => pixels[i] as i8 as f64,
            (_, false) => u16::from_le_bytes([pixels[2 * i], pixels[2 * i + 1]]) as f64,
            (_, true) => i16::from_le_bytes([pixels[2 * i], pixels[2 * i + 1]]) as f64,
        }
    };
    let hu = (0..count).map(|i| (raw(i) * slope + intercept) as f32).collect();
    Ok(Slice {
        path: path.to_owned(),
        series_uid,
        series_description,
        rows: rows as usize,
        columns: columns as usize,
        orientation,
        pixel_spacing,
        position,
        hu,
        lossy,
    })
}

/// The shape of one JPEG-LS coded frame, as the header declares it.
struct JpegLsFrame {
    rows: u32,
    columns: u32,
    bits: i64,
    bits_stored: i64,
    signed: bool,
}

impl JpegLsFrame {
    /// The frame's stored values as native pixel data (little-endian, `bits` a
    /// sample): its fragments joined (a frame may span several), decoded by
    /// `pure_jpegls`, which checks the stream's size against the header's. Signed
    /// values are coded as their two's complement in BitsStored bits (as GDCM and
    /// CharLS write them), so each sample is sign-extended from there. With the
    /// stream's NEAR: 0 is lossless, otherwise every sample is within NEAR of the
    /// original.
    fn decode(&self, element: &dicom_object::mem::InMemElement) -> Result<(Vec<u8>, u8), String> {
        let fragments = element.value().fragments().ok_or("the pixel data is not encapsulated")?;
        let stream = fragments.concat();
        let near = jpeg_ls_near(&stream).ok_or("no start of scan (SOS) header")?;
        let (samples, _, _) = jpegls::decode(&stream, self.columns, self.rows).map_err(|e| e.to_string())?;
        let count = self.rows as usize * self.columns as usize;
        if samples.len() != count {
            return Err(format!("{} samples decoded, {count} expected", samples.len()));
        }
        let unused = 16 - self.bits_stored as u32;
        let value = |s: u16| if self.signed { (((s << unused) as i16) >> unused) as u16 } else { s };
        let pixels = match self.bits {
            8 => samples.into_iter().map(|s| value(s) as u8).collect(),
            _ => samples.into_iter().flat_map(|s| value(s).to_le_bytes()).collect(),
        };
        Ok((pixels, near))
    }
}

/// A JPEG-LS stream's NEAR parameter, from its start-of-scan header (T.87 C.2.3: marker
/// FFDA, length, Ns, Ns component and mapping-table pairs, then NEAR), found by walking
/// the marker segments from the start of image.
fn jpeg_ls_near(stream: &[u8]) -> Option<u8> {
    if stream.get(..2)? != [0xFF, 0xD8] {
        return None;
    }
    let mut at = 2;
    loop {
        if *stream.get(at)? != 0xFF {
            return None;
        }
        match *stream.get(at + 1)? {
            // A fill byte before a marker.
            0xFF => at += 1,
            0xDA => {
                let components = *stream.get(at + 4)? as usize;
                return stream.get(at + 5 + 2 * components).copied();
            }
            _ => at += 2 + u16::from_be_bytes([*stream.get(at + 2)?, *stream.get(at + 3)?]) as usize,
        }
    }
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn normalised(a: [f64; 3]) -> [f64; 3] {
    let n = dot(a, a).sqrt();
    a.map(|v| v / n)
}

/// Orders, checks and stacks one series' slices into a volume.
fn assemble(dir: &Path, mut slices: Vec<Slice>) -> Result<(CtScan, LoadReport), ScanError> {
    let first = &slices[0];
    let (rows, columns, orientation, spacing) = (first.rows, first.columns, first.orientation, first.pixel_spacing);
    for s in &slices {
        let detail = if (s.rows, s.columns) != (rows, columns) {
            Some(format!("{} is {}x{}, the series is {}x{}", s.path.display(), s.columns, s.rows, columns, rows))
        } else if s.orientation.iter().zip(&orientation).any(|(a, b)| (a - b).abs() > 1e-4) {
            Some(format!("{} has orientation {:?}, the series {:?}", s.path.display(), s.orientation, orientation))
        } else if s.pixel_spacing.iter().zip(&spacing).any(|(a, b)| (a - b).abs() > 1e-4 * b) {
            Some(format!("{} has pixel spacing {:?}, the series {:?}", s.path.display(), s.pixel_spacing, spacing))
        } else {
            None
        };
        if let Some(detail) = detail {
            return Err(ScanError::InconsistentSlices { path: dir.to_owned(), detail });
        }
    }
    let row_dir = normalised([orientation[0], orientation[1], orientation[2]]);
    let col_dir = normalised([orientation[3], orientation[4], orientation[5]]);
    if dot(row_dir, col_dir).abs() > 1e-3 {
        return Err(ScanError::BadGeometry {
            path: dir.to_owned(),
            detail: "ImageOrientationPatient rows and columns are not orthogonal".into(),
        });
    }
    let normal = cross(row_dir, col_dir);
    slices.sort_by(|a, b| dot(a.position, normal).total_cmp(&dot(b.position, normal)));
    let along: Vec<f64> = slices.iter().map(|s| dot(s.position, normal)).collect();

    let mut report = LoadReport {
        source: dir.display().to_string(),
        files: slices.len(),
        notes: Vec::new(),
        description: String::new(),
        gantry_tilt_degrees: None,
        lossy_compression: None,
    };
    let lossy = slices.iter().filter(|s| s.lossy.is_some()).count();
    if let Some(first) = slices.iter().find_map(|s| s.lossy.clone()) {
        report.notes.push(format!(
            "WARNING: lossy compressed pixel data in {lossy} of {} slices ({first}): its HU are not the \
             acquired ones, and the distance field carries that error",
            slices.len()
        ));
        report.lossy_compression = Some(first);
    }
    let slice_vector = if slices.len() == 1 {
        report.notes.push("single slice: slice thickness taken as the pixel spacing".into());
        normal.map(|v| v * spacing[0])
    } else {
        let gaps: Vec<f64> = along.windows(2).map(|w| w[1] - w[0]).collect();
        if let Some(i) = gaps.iter().position(|&g| g < 1e-3) {
            return Err(ScanError::DuplicateSlices { path: dir.to_owned(), position_mm: along[i] });
        }
        report.gantry_tilt_degrees = stack_tilt(dir, &slices, normal, spacing)?;
        let mut sorted = gaps.clone();
        sorted.sort_by(f64::total_cmp);
        let typical = sorted[sorted.len() / 2];
        for (i, &g) in gaps.iter().enumerate() {
            if g > MAX_GAP_RATIO * typical {
                return Err(ScanError::MissingSlices {
                    path: dir.to_owned(),
                    gap_mm: g,
                    from_mm: along[i],
                    to_mm: along[i + 1],
                    typical_mm: typical,
                });
            }
        }
        let uneven = gaps.iter().any(|&g| (g - typical).abs() > EVEN_GAP_TOLERANCE * typical);
        if uneven {
            let (min, max) = (sorted[0], sorted[sorted.len() - 1]);
            report.notes.push(format!(
                "uneven slice gaps ({min:.3} to {max:.3} mm): resampled along the normal onto a regular {typical:.3} mm grid by linear interpolation"
            ));
            slices = resample(slices, &along, typical);
            normal.map(|v| v * typical)
        } else {
            let n = (slices.len() - 1) as f64;
            [0, 1, 2].map(|c| (slices[slices.len() - 1].position[c] - slices[0].position[c]) / n)
        }
    };

    let slice_vector = match report.gantry_tilt_degrees {
        Some(degrees) => {
            let (shifted, largest_mm) = correct_tilt(&mut slices, [row_dir, col_dir, normal], spacing);
            report.notes.push(format!(
                "gantry tilt of {degrees:.2} degrees: each slice shifted within its plane (up to {largest_mm:.1} mm, bilinear) onto an orthogonal grid along the slice normal; {shifted} voxels no slice acquired set to tissue ({UNACQUIRED_HU} HU)"
            ));
            let step = dot(slice_vector, normal);
            normal.map(|v| v * step)
        }
        None => slice_vector,
    };
    let dims = [columns, rows, slices.len()];
    check_size(dir, dims)?;
    // LPS millimetres to RAS metres: x and y change sign.
    let ras = |v: [f64; 3]| [-v[0] * 1e-3, -v[1] * 1e-3, v[2] * 1e-3];
    let affine = Affine {
        origin: ras(slices[0].position),
        axes: [ras(row_dir.map(|v| v * spacing[1])), ras(col_dir.map(|v| v * spacing[0])), ras(slice_vector)],
    };
    validate_affine(&affine).map_err(|detail| ScanError::BadGeometry { path: dir.to_owned(), detail })?;
    let mut data = Vec::with_capacity(dims.iter().product());
    for s in &slices {
        data.extend_from_slice(&s.hu);
    }
    canonical(Volume { dims, data, affine }, dir, &mut report)
}

/// The stack's tilt against its normal (degrees), `None` when it is straight: the angle
/// between the normal and the line from the first slice position to the last. Refused
/// when some slice lies off that line by more than [`MAX_OFF_LINE_PIXELS`]: not a tilt.
fn stack_tilt(dir: &Path, slices: &[Slice], normal: [f64; 3], spacing: [f64; 2]) -> Result<Option<f64>, ScanError> {
    let (first, last) = (slices[0].position, slices[slices.len() - 1].position);
    let span = [0, 1, 2].map(|c| last[c] - first[c]);
    let along = dot(span, normal);
    let shear = in_plane(span, normal);
    let degrees = dot(shear, shear).sqrt().atan2(along).to_degrees();
    let angles = slices.windows(2).map(|w| {
        let d = [0, 1, 2].map(|c| w[1].position[c] - w[0].position[c]);
        let s = in_plane(d, normal);
        dot(s, s).sqrt().atan2(dot(d, normal)).to_degrees()
    });
    let (min_degrees, max_degrees) = angles.fold((f64::INFINITY, 0.0f64), |(lo, hi), a| (lo.min(a), hi.max(a)));
    // Each slice's distance from the line through the first and last positions.
    let limit_mm = MAX_OFF_LINE_PIXELS * spacing[0].min(spacing[1]);
    for s in slices {
        let d = [0, 1, 2].map(|c| s.position[c] - first[c]);
        let t = dot(d, normal) / along;
        let off = [0, 1, 2].map(|c| d[c] - t * span[c]);
        let off_mm = dot(off, off).sqrt();
        if off_mm > limit_mm {
            return Err(ScanError::IrregularStack {
                path: dir.to_owned(),
                min_degrees,
                max_degrees,
                detail: format!(
                    "{} lies {off_mm:.3} mm off the line through the first and last slice positions (at most {limit_mm:.3} mm)",
                    s.path.display()
                ),
            });
        }
    }
    Ok((degrees > MAX_TILT_DEGREES).then_some(degrees))
}

/// `d` without its component along the unit vector `normal`.
fn in_plane(d: [f64; 3], normal: [f64; 3]) -> [f64; 3] {
    let along = dot(d, normal);
    [0, 1, 2].map(|c| d[c] - along * normal[c])
}

/// Moves every slice onto the first slice's normal line: slice `k`'s pixel `(i, j)` of
/// the result is at `p_0 + (along_k - along_0) n + i c + j r` (column and row steps `c`,
/// `r`), which in slice `k`'s own pixels is `(i - u_k, j - v_k)` for its in-plane offset
/// `(u_k, v_k)` from that line. Bilinear there; positions outside the slice's pixels
/// (beyond half a pixel from the edge centres) are [`UNACQUIRED_HU`]. Returns how many
/// voxels that was and the largest shift, millimetres.
fn correct_tilt(slices: &mut [Slice], [row_dir, col_dir, normal]: [[f64; 3]; 3], spacing: [f64; 2]) -> (usize, f64) {
    let origin = slices[0].position;
    let mut unacquired = 0;
    let mut largest_mm = 0.0f64;
    for s in slices.iter_mut() {
        let d = [0, 1, 2].map(|c| s.position[c] - origin[c]);
        let offset = in_plane(d, normal);
        largest_mm = largest_mm.max(dot(offset, offset).sqrt());
        // The offset in this slice's pixels: columns along the row direction (spacing[1]),
        // rows along the column direction (spacing[0]).
        let (u, v) = (dot(offset, row_dir) / spacing[1], dot(offset, col_dir) / spacing[0]);
        let (columns, rows) = (s.columns, s.rows);
        let source = std::mem::take(&mut s.hu);
        let at = |col: usize, row: usize| source[row * columns + col];
        s.hu = Vec::with_capacity(rows * columns);
        for j in 0..rows {
            for i in 0..columns {
                let (x, y) = (i as f64 - u, j as f64 - v);
                let inside = |t: f64, n: usize| (-0.5..=n as f64 - 0.5).contains(&t);
                if !(inside(x, columns) && inside(y, rows)) {
                    unacquired += 1;
                    s.hu.push(UNACQUIRED_HU);
                    continue;
                }
                // Within half a pixel of the edge centres the edge pixel's own value.
                let (x, y) = (x.clamp(0.0, (columns - 1) as f64), y.clamp(0.0, (rows - 1) as f64));
                let (x0, y0) = (x.floor() as usize, y.floor() as usize);
                let (x1, y1) = ((x0 + 1).min(columns - 1), (y0 + 1).min(rows - 1));
                let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
                let top = at(x0, y0) + (at(x1, y0) - at(x0, y0)) * fx;
                let bottom = at(x0, y1) + (at(x1, y1) - at(x0, y1)) * fx;
                s.hu.push(top + (bottom - top) * fy);
            }
        }
        let along = dot(d, normal);
        s.position = [0, 1, 2].map(|c| origin[c] + along * normal[c]);
    }
    (unacquired, largest_mm)
}

/// Linear interpolation of the slice stack onto a regular grid of `step` millimetres
/// along the normal, from the first slice to the last.
fn resample(slices: Vec<Slice>, along: &[f64], step: f64) -> Vec<Slice> {
    let span = along[along.len() - 1] - along[0];
    let count = (span / step).round() as usize + 1;
    let mut out = Vec::with_capacity(count);
    let mut upper = 1;
    for n in 0..count {
        let t = along[0] + n as f64 * step;
        while upper < along.len() - 1 && along[upper] < t {
            upper += 1;
        }
        let (a, b) = (&slices[upper - 1], &slices[upper]);
        let w = ((t - along[upper - 1]) / (along[upper] - along[upper - 1])).clamp(0.0, 1.0);
        let hu = a.hu.iter().zip(&b.hu).map(|(&x, &y)| x + (y - x) * w as f32).collect();
        let position = [0, 1, 2].map(|c| a.position[c] + (b.position[c] - a.position[c]) * w);
        out.push(Slice {
            hu,
            position,
            path: a.path.clone(),
            series_uid: a.series_uid.clone(),
            series_description: a.series_description.clone(),
            lossy: a.lossy.clone().or_else(|| b.lossy.clone()),
            ..*a
        });
    }
    out
}

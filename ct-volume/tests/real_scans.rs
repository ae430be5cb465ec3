//! The readers on the real head scans in `shared/data/ct/`, and on DICOM series derived
//! from them with the defects real scanners produce (tilt, uneven gaps, missing slices,
//! mixed series, wrong modality, missing tags, truncated files).

use std::path::PathBuf;

use ct_volume::dicom::{list_series, read_series};
use ct_volume::nifti_io::read_nifti;
use ct_volume::sample_data::require;
use ct_volume::ScanError;
use dicom_core::{DataElement, PrimitiveValue, VR};
use dicom_dictionary_std::tags;

#[test]
fn headsq_as_dicom_and_as_nifti_load_to_the_identical_volume_and_geometry() {
    let (Some(nifti), Some(dicom)) = (require("headsq.nii.gz"), require("headsq-dicom")) else { return };
    let (a, _) = read_nifti(&nifti).unwrap();
    let (b, report) = read_series(&dicom, None).unwrap();
    assert_eq!(report.files, 93);
    assert_eq!(a.dims, [64, 64, 93]);
    assert_eq!(a.dims, b.dims);
    assert_eq!(a.data, b.data, "voxel values differ");
    for c in 0..3 {
        assert!(
            (a.affine.origin[c] - b.affine.origin[c]).abs() < 1e-6,
            "origin {:?} vs {:?}",
            a.affine.origin,
            b.affine.origin
        );
        for r in 0..3 {
            assert!(
                (a.affine.axes[c][r] - b.affine.axes[c][r]).abs() < 1e-7,
                "axes {:?} vs {:?}",
                a.affine.axes,
                b.affine.axes
            );
        }
    }
    let s = b.affine.spacing();
    assert!((s[0] - 0.0032).abs() < 1e-7 && (s[1] - 0.0032).abs() < 1e-7 && (s[2] - 0.0015).abs() < 1e-7, "{s:?}");
}

#[test]
fn cthead_loads_in_hounsfield_units_with_its_spacing() {
    let Some(path) = require("cthead.nii.gz") else { return };
    let (scan, _) = read_nifti(&path).unwrap();
    assert_eq!(scan.dims, [256, 256, 113]);
    let s = scan.affine.spacing();
    assert!((s[0] - 0.001).abs() < 1e-9 && (s[2] - 0.002).abs() < 1e-9, "{s:?}");
    assert!(scan.affine.is_canonical());
    let (min, max) = scan.data.iter().fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    assert!(min <= -1000.0 && max > 1000.0, "HU range {min}..{max}");
}

/// Copies the headsq DICOM series into a temporary folder, letting `edit` change each
/// file (given its slice index along the stack, 0 = the file with IPP z = 0).
fn derived_series(
    edit: impl Fn(usize, &mut dicom_object::DefaultDicomObject) -> bool,
) -> Option<(tempfile::TempDir, PathBuf)> {
    let source = require("headsq-dicom")?;
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("series");
    std::fs::create_dir(&out).unwrap();
    let mut files: Vec<PathBuf> = std::fs::read_dir(&source).unwrap().map(|e| e.unwrap().path()).collect();
    files.sort();
    for path in files {
        let mut obj = dicom_object::open_file(&path).unwrap();
        let z = obj.element(tags::IMAGE_POSITION_PATIENT).unwrap().to_multi_float64().unwrap()[2];
        let index = (-z / 1.5).round() as usize;
        if edit(index, &mut obj) {
            obj.write_to_file(out.join(path.file_name().unwrap())).unwrap();
        }
    }
    Some((dir, out))
}

fn set_position(obj: &mut dicom_object::DefaultDicomObject, p: [f64; 3]) {
    let text = format!("{}\\{}\\{}", p[0], p[1], p[2]);
    obj.put(DataElement::new(tags::IMAGE_POSITION_PATIENT, VR::DS, PrimitiveValue::from(text)));
}

/// HU of the linear test function at a patient position (LPS, mm). Bilinear and linear
/// interpolation reproduce a linear function exactly, so a corrected voxel must hold
/// the value at its own position to the storage's rounding.
fn linear_hu(p: [f64; 3]) -> f64 {
    2.0 * p[0] + 4.0 * p[1] + p[2]
}

/// Stored value step of [`linear_series`] (RescaleSlope), HU.
const LINEAR_SLOPE: f64 = 0.1;

/// The headsq series rewritten so slice `k` sits at `position(k)` (LPS, mm) and holds
/// [`linear_hu`] at the true position of each of its pixels.
fn linear_series(position: impl Fn(usize) -> [f64; 3]) -> Option<(tempfile::TempDir, PathBuf)> {
    derived_series(|k, obj| {
        let p = position(k);
        set_position(obj, p);
        let iop = obj.element(tags::IMAGE_ORIENTATION_PATIENT).unwrap().to_multi_float64().unwrap();
        let spacing = obj.element(tags::PIXEL_SPACING).unwrap().to_multi_float64().unwrap();
        let rows = obj.element(tags::ROWS).unwrap().to_int::<usize>().unwrap();
        let columns = obj.element(tags::COLUMNS).unwrap().to_int::<usize>().unwrap();
        let mut pixels = Vec::with_capacity(rows * columns);
        for j in 0..rows {
            for i in 0..columns {
                let at = [0, 1, 2].map(|c| p[c] + i as f64 * spacing[1] * iop[c] + j as f64 * spacing[0] * iop[3 + c]);
                pixels.push((linear_hu(at) / LINEAR_SLOPE).round() as i16);
            }
        }
        obj.put(DataElement::new(tags::PIXEL_REPRESENTATION, VR::US, PrimitiveValue::from(1u16)));
        obj.put(DataElement::new(tags::RESCALE_SLOPE, VR::DS, PrimitiveValue::from(LINEAR_SLOPE.to_string())));
        obj.put(DataElement::new(tags::RESCALE_INTERCEPT, VR::DS, PrimitiveValue::from("0")));
        obj.put(DataElement::new(tags::PIXEL_DATA, VR::OW, PrimitiveValue::I16(pixels.into())));
        true
    })
}

/// Checks every voxel of a corrected series against [`linear_hu`] at its own position
/// (from the volume's affine): equal to the storage's rounding where the slice through
/// it acquired that position, tissue where no slice did. Returns how many were tissue.
fn assert_every_voxel_at_its_true_position(
    scan: &ct_volume::CtScan,
    acquired: impl Fn([f64; 3]) -> Option<bool>,
) -> usize {
    let mut tissue = 0;
    for k in 0..scan.dims[2] {
        for j in 0..scan.dims[1] {
            for i in 0..scan.dims[0] {
                let ras = scan.affine.to_patient([i as f64, j as f64, k as f64]);
                // RAS metres to LPS millimetres.
                let lps = [-ras[0] * 1e3, -ras[1] * 1e3, ras[2] * 1e3];
                let value = scan.get(i, j, k) as f64;
                match acquired(lps) {
                    Some(true) => assert!(
                        (value - linear_hu(lps)).abs() <= LINEAR_SLOPE,
                        "voxel {i},{j},{k} at {lps:?} mm holds {value} HU, the scan had {} there",
                        linear_hu(lps)
                    ),
                    Some(false) => {
                        assert_eq!(value as f32, ct_volume::dicom::UNACQUIRED_HU, "voxel {i},{j},{k} at {lps:?} mm");
                        tissue += 1;
                    }
                    // Within half a pixel of a slice's edge: the edge pixel's value.
                    None => {}
                }
            }
        }
    }
    tissue
}

/// Whether slice plane `z` (LPS, mm) acquired `lps`, for headsq's axial slices of 64 x 64
/// pixels of 3.2 mm whose first pixel sits at `(0, y0(z))`: `None` within half a pixel
/// of the edge.
fn acquired_by_axial(lps: [f64; 3], y0: f64) -> Option<bool> {
    let (x, y) = (lps[0] / 3.2, (lps[1] - y0) / 3.2);
    let inside = |t: f64| (0.0..=63.0).contains(&t);
    let outside = |t: f64| !(-0.5..=63.5).contains(&t);
    if inside(x) && inside(y) {
        Some(true)
    } else if outside(x) || outside(y) {
        Some(false)
    } else {
        None
    }
}

#[test]
fn a_gantry_tilted_series_is_put_on_an_orthogonal_grid_with_every_voxel_at_its_true_position() {
    // Each slice 0.2 mm further along y per 1.5 mm step: a tilt of 7.59 degrees, 18.4 mm
    // of shear over the stack.
    const SHEAR: f64 = 0.2;
    let Some((_dir, series)) = linear_series(|k| [0.0, SHEAR * k as f64, -1.5 * k as f64]) else { return };
    let (scan, report) = read_series(&series, None).unwrap();
    let degrees = report.gantry_tilt_degrees.expect("the tilt is reported");
    assert!((degrees - (SHEAR / 1.5f64).atan().to_degrees()).abs() < 1e-3, "{degrees}");
    assert!(report.notes.iter().any(|n| n.contains("gantry tilt of 7.59 degrees")), "{:?}", report.notes);
    // The grid is orthogonal: the slice axis is the normal (here -z flipped to +z), at
    // the slices' spacing along it.
    let axes = scan.affine.axes;
    assert!(axes[2][0].abs() < 1e-12 && axes[2][1].abs() < 1e-12 && (axes[2][2] - 0.0015).abs() < 1e-9, "{axes:?}");
    assert_eq!(scan.dims, [64, 64, 93]);
    // Slice at z holds y from its own first pixel: y0 = -SHEAR z / 1.5.
    let tissue = assert_every_voxel_at_its_true_position(&scan, |lps| acquired_by_axial(lps, -SHEAR * lps[2] / 1.5));
    assert!(tissue > 64 * 93, "the shear's wedges are tissue, not invented scan: {tissue} voxels");
}

#[test]
fn a_tilted_series_with_uneven_gaps_is_resampled_and_corrected_together() {
    // Gaps of 1.3 and 1.7 mm alternating, the same 7.59 degree tilt along the stack.
    let z = |k: usize| -1.5 * k as f64 - if k % 2 == 1 { 0.2 } else { 0.0 };
    let Some((_dir, series)) = linear_series(|k| [0.0, -z(k) * 0.2 / 1.5, z(k)]) else { return };
    let (scan, report) = read_series(&series, None).unwrap();
    assert!(report.notes.iter().any(|n| n.contains("resampled")), "{:?}", report.notes);
    assert!(report.gantry_tilt_degrees.is_some_and(|d| (d - 7.595).abs() < 0.01), "{:?}", report.gantry_tilt_degrees);
    // Linear between slices and bilinear within them: still exact for a linear scan.
    assert_every_voxel_at_its_true_position(&scan, |lps| acquired_by_axial(lps, -lps[2] * 0.2 / 1.5));
}

#[test]
fn slices_sheared_by_different_amounts_are_refused_as_no_tilt() {
    // Every other slice 1 mm off the line: no single tilt puts these on one grid.
    let Some(e) = first_error(|k, obj| {
        set_position(obj, [if k % 2 == 1 { 1.0 } else { 0.0 }, 0.2 * k as f64, -1.5 * k as f64]);
        true
    }) else {
        return;
    };
    let text = e.to_string();
    assert!(matches!(e, ScanError::IrregularStack { .. }) && text.contains("off the line"), "{text}");
}

#[test]
fn uneven_gaps_are_resampled_onto_a_regular_grid_at_the_right_place() {
    // Alternate gaps of 1.3 and 1.7 mm (mean 1.5): slice k sits at -(1.5k ± 0.2).
    let Some((_dir, series)) = derived_series(|k, obj| {
        let z = -1.5 * k as f64 + if k % 2 == 1 { 0.2 } else { 0.0 };
        set_position(obj, [0.0, 0.0, z]);
        true
    }) else {
        return;
    };
    let (scan, report) = read_series(&series, None).unwrap();
    assert!(report.notes.iter().any(|n| n.contains("resampled")), "{:?}", report.notes);
    let s = scan.affine.spacing();
    // The typical gap is one of the two (median), and the stack still spans 138 mm.
    assert!((s[2] - 0.0013).abs() < 1e-6 || (s[2] - 0.0017).abs() < 1e-6, "{s:?}");
    let span = s[2] * (scan.dims[2] - 1) as f64;
    assert!((span - 0.138).abs() <= s[2], "span {span}");
}

#[test]
fn a_missing_slice_is_refused_with_its_position() {
    let Some((_dir, series)) = derived_series(|k, _| k != 40) else { return };
    match read_series(&series, None) {
        Err(ScanError::MissingSlices { gap_mm, .. }) => assert!((gap_mm - 3.0).abs() < 1e-6),
        other => panic!("expected a missing-slices error, got {other:?}"),
    }
}

#[test]
fn a_folder_with_two_series_lists_them_and_loads_the_chosen_one() {
    let Some((dir, series)) = derived_series(|_, _| true) else { return };
    // A second series: the top 10 slices again under another UID.
    let second = "1.2.826.0.1.3680043.8.498.999";
    let files: Vec<PathBuf> = std::fs::read_dir(&series).unwrap().map(|e| e.unwrap().path()).collect();
    for (n, path) in files.iter().enumerate() {
        let mut obj = dicom_object::open_file(path).unwrap();
        let z = obj.element(tags::IMAGE_POSITION_PATIENT).unwrap().to_multi_float64().unwrap()[2];
        if z > -14.0 {
            obj.put(DataElement::new(tags::SERIES_INSTANCE_UID, VR::UI, PrimitiveValue::from(second)));
            obj.write_to_file(series.join(format!("B{n:03}.dcm"))).unwrap();
        }
    }
    match read_series(&series, None) {
        Err(e @ ScanError::MixedSeries { .. }) => {
            let text = e.to_string();
            assert!(text.contains(second) && text.contains("(10 files") && text.contains("(93 files"), "{text}");
        }
        other => panic!("expected a mixed-series error, got {other:?}"),
    }
    let (scan, _) = read_series(&series, Some(second)).unwrap();
    assert_eq!(scan.dims[2], 10);
    assert!(matches!(read_series(&series, Some("1.2.3")), Err(ScanError::SeriesNotFound { .. })));
    drop(dir);
}

fn first_error(edit: impl Fn(usize, &mut dicom_object::DefaultDicomObject) -> bool) -> Option<ScanError> {
    let (_dir, series) = derived_series(edit)?;
    Some(read_series(&series, None).expect_err("the series loaded"))
}

#[test]
fn a_non_ct_series_is_refused() {
    let Some(e) = first_error(|_, obj| {
        obj.put(DataElement::new(tags::MODALITY, VR::CS, PrimitiveValue::from("MR")));
        true
    }) else {
        return;
    };
    assert!(matches!(&e, ScanError::WrongModality { modality, .. } if modality == "MR"), "{e}");
}

#[test]
fn a_missing_position_is_refused_naming_the_tag_and_file() {
    let Some(e) = first_error(|k, obj| {
        if k == 7 {
            obj.remove_element(tags::IMAGE_POSITION_PATIENT);
        }
        true
    }) else {
        return;
    };
    let text = e.to_string();
    assert!(
        matches!(e, ScanError::MissingTag { .. }) && text.contains("ImagePositionPatient") && text.contains(".dcm"),
        "{text}"
    );
}

#[test]
fn a_truncated_file_is_refused_naming_the_file() {
    let Some((_dir, series)) = derived_series(|_, _| true) else { return };
    let victim = std::fs::read_dir(&series).unwrap().map(|e| e.unwrap().path()).min().unwrap();
    let bytes = std::fs::read(&victim).unwrap();
    std::fs::write(&victim, &bytes[..bytes.len() - 3000]).unwrap();
    let e = read_series(&series, None).expect_err("the series loaded");
    assert!(e.to_string().contains(victim.file_name().unwrap().to_str().unwrap()), "{e}");
}

#[test]
fn an_empty_folder_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    assert!(matches!(read_series(dir.path(), None), Err(ScanError::NoFiles { .. })));
}

/// A series' files rewritten into `folder` without an extension (as PACS exports name
/// them), each changed by `edit`.
fn export_series(
    source: &std::path::Path,
    folder: &std::path::Path,
    edit: impl Fn(&mut dicom_object::DefaultDicomObject),
) {
    std::fs::create_dir_all(folder).unwrap();
    let mut files: Vec<PathBuf> = std::fs::read_dir(source).unwrap().map(|e| e.unwrap().path()).collect();
    files.sort();
    for (n, path) in files.iter().enumerate() {
        let mut obj = dicom_object::open_file(path).unwrap();
        edit(&mut obj);
        obj.write_to_file(folder.join(format!("IM{n:06}"))).unwrap();
    }
}

#[test]
fn a_pacs_export_with_a_dicomdir_nested_folders_and_other_objects_loads_its_one_axial_ct() {
    let Some(source) = require("headsq-dicom") else { return };
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let study = root.join("DICOM/ST000001");
    // The CT, nested, without extensions.
    export_series(&source, &study.join("SE000001"), |_| {});
    // A localizer of three slices: CT images too, but never a volume.
    let scout_uid = "1.2.826.0.1.3680043.8.498.71";
    let scout = root.join("scout");
    export_series(&source, &scout, |obj| {
        obj.put(DataElement::new(tags::SERIES_INSTANCE_UID, VR::UI, PrimitiveValue::from(scout_uid)));
        obj.put(DataElement::new(tags::IMAGE_TYPE, VR::CS, PrimitiveValue::from("ORIGINAL\\PRIMARY\\LOCALIZER")));
    });
    for extra in std::fs::read_dir(&scout).unwrap().map(|e| e.unwrap().path()).collect::<Vec<_>>().iter().skip(3) {
        std::fs::remove_file(extra).unwrap();
    }
    std::fs::rename(&scout, study.join("SE000002")).unwrap();
    // A radiation dose report (a structured report: no pixels) and the DICOMDIR.
    let first = std::fs::read_dir(&source).unwrap().map(|e| e.unwrap().path()).min().unwrap();
    let object = |sop_class: &str, series: Option<&str>| {
        let mut obj = dicom_object::open_file(&first).unwrap();
        obj.update_meta(|m| m.media_storage_sop_class_uid = sop_class.into());
        for tag in [tags::PIXEL_DATA, tags::ROWS, tags::COLUMNS, tags::IMAGE_POSITION_PATIENT] {
            obj.remove_element(tag);
        }
        match series {
            Some(uid) => {
                obj.put(DataElement::new(tags::SERIES_INSTANCE_UID, VR::UI, PrimitiveValue::from(uid)));
            }
            None => {
                obj.remove_element(tags::SERIES_INSTANCE_UID);
            }
        }
        obj
    };
    std::fs::create_dir_all(study.join("SE000003")).unwrap();
    let mut dose = object("1.2.840.10008.5.1.4.1.1.88.67", Some("1.2.826.0.1.3680043.8.498.72"));
    dose.put(DataElement::new(tags::MODALITY, VR::CS, PrimitiveValue::from("SR")));
    dose.write_to_file(study.join("SE000003/IM000000")).unwrap();
    object("1.2.840.10008.1.3.10", None).write_to_file(root.join("DICOMDIR")).unwrap();
    std::fs::write(root.join("LICENSE"), "not DICOM\n").unwrap();

    let listed = list_series(root).unwrap();
    assert_eq!(listed.len(), 4, "{listed:#?}");
    let volumes: Vec<_> = listed.iter().filter(|s| s.volume).collect();
    assert_eq!(volumes.len(), 1, "{listed:#?}");
    let ct = volumes[0];
    assert_eq!((ct.files, ct.plane, ct.localizer), (93, "axial", false));
    assert!((ct.size_mm[0] - 204.8).abs() < 1e-6 && (ct.size_mm[2] - 138.0).abs() < 1e-6, "{:?}", ct.size_mm);
    let scout_summary = listed.iter().find(|s| s.uid == scout_uid).unwrap();
    assert!(scout_summary.localizer && !scout_summary.volume && scout_summary.files == 3, "{scout_summary:?}");
    assert!(listed.iter().any(|s| s.modality == "SR" && !s.volume && s.plane.is_empty()), "{listed:#?}");

    // The one CT volume is taken, identical to the flat folder's.
    let (scan, report) = read_series(root, None).unwrap();
    let (flat, _) = read_series(&source, None).unwrap();
    assert_eq!((scan.dims, &scan.data), (flat.dims, &flat.data));
    assert_eq!(scan.affine, flat.affine);
    assert!(
        report.notes.iter().any(|n| n.contains("left 3 other series or objects and 1 non-DICOM files")),
        "{:?}",
        report.notes
    );
    // The localizer, asked for by name, is refused as one.
    assert!(matches!(read_series(root, Some(scout_uid)), Err(ScanError::Localizer { .. })));
}

/// Four headsq slices exported as a PACS compresses them (`tests/data/compressed/`,
/// written by pydicom and GDCM: `make_compressed_series.py`): every lossless syntax,
/// signed stored values included, decodes to exactly the HU of the uncompressed slices;
/// the lossy JPEG 2000 ones load with a warning naming the compression and decode as
/// OpenJPEG (C) decodes them; JPEG-LS near-lossless (CharLS through GDCM, NEAR 2) loads
/// with a warning naming its NEAR, every voxel within 2 HU.
#[test]
fn compressed_exports_decode_to_the_uncompressed_hu_and_lossy_pixel_data_is_reported() {
    let data = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/compressed");
    let load = |kind: &str| read_series(&data.join(kind), None).unwrap_or_else(|e| panic!("{kind}: {e}"));
    let (reference, report) = load("reference");
    assert_eq!((reference.dims, report.lossy_compression.as_deref()), ([64, 64, 4], None));
    // Anatomy, not a flat image: a decoder that loses detail cannot pass by accident.
    let mut levels: Vec<i32> = reference.data.iter().map(|&v| v as i32).collect();
    levels.sort_unstable();
    levels.dedup();
    assert!(levels.len() > 200, "{} distinct values", levels.len());
    let first_difference = |a: &[f32], b: &[f32]| a.iter().zip(b).position(|(x, y)| x != y);
    for kind in [
        "rle-lossless",
        "deflated",
        "j2k-lossless",
        "jpeg-lossless-sv1",
        "jpeg-lossless-p14",
        "jpeg-ls-lossless",
        "signed-reference",
        "signed-j2k-lossless",
        "signed-jpeg-lossless-sv1",
        "signed-jpeg-ls-lossless",
    ] {
        let (scan, report) = load(kind);
        assert_eq!((scan.dims, &scan.affine), (reference.dims, &reference.affine), "{kind}");
        assert_eq!(first_difference(&scan.data, &reference.data), None, "{kind}: first differing voxel");
        assert_eq!(report.lossy_compression, None, "{kind}");
        assert!(!report.notes.iter().any(|n| n.contains("lossy")), "{kind}: {:?}", report.notes);
    }

    let (lossy, report) = load("j2k-lossy");
    assert_eq!(report.lossy_compression.as_deref(), Some("JPEG 2000, ratio 10.0:1, method ISO_15444_1"));
    assert!(
        report.notes.iter().any(|n| n.starts_with("WARNING: lossy compressed pixel data in 4 of 4 slices")),
        "{:?}",
        report.notes
    );
    assert!(first_difference(&lossy.data, &reference.data).is_some(), "a 10:1 JPEG 2000 is not lossless");
    // OpenJPEG's decode, stored uncompressed, still declares its lossy past.
    let (openjpeg, decoded_report) = load("j2k-lossy-decoded-by-openjpeg");
    assert!(decoded_report.lossy_compression.as_deref().is_some_and(|l| l.starts_with("lossy compression declared")));
    // The irreversible wavelet is computed in floating point; implementations may round
    // a sample to the neighbouring stored value, never further.
    let worst = lossy.data.iter().zip(&openjpeg.data).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(worst <= 1.0, "JPEG 2000 decoded {worst} HU away from OpenJPEG's");

    let (near, report) = load("jpeg-ls-near-lossless");
    assert_eq!(
        report.lossy_compression.as_deref(),
        Some("JPEG-LS Near-Lossless, NEAR 2 (every stored value within 2 of the original)")
    );
    assert!(report.notes.iter().any(|n| n.starts_with("WARNING: lossy compressed pixel data")), "{:?}", report.notes);
    let errors: Vec<f32> = near.data.iter().zip(&reference.data).map(|(a, b)| (a - b).abs()).collect();
    let worst = errors.iter().copied().fold(0.0f32, f32::max);
    let changed = errors.iter().filter(|&&e| e > 0.0).count();
    assert!(worst <= 2.0, "NEAR 2 yet a voxel {worst} HU off");
    assert!(changed > errors.len() / 10, "only {changed} voxels changed: not near-lossless coding");
}

/// A multi-frame object (as Enhanced CT stores a whole volume in one file) is refused
/// by name, not read as its first frame.
#[test]
fn a_multi_frame_object_is_refused_not_read_as_its_first_frame() {
    let Some(source) = require("headsq-dicom") else { return };
    let dir = tempfile::tempdir().unwrap();
    export_series(&source, dir.path(), |obj| {
        let pixels = obj.element(tags::PIXEL_DATA).unwrap().to_bytes().unwrap().repeat(2);
        obj.put(DataElement::new(tags::PIXEL_DATA, VR::OW, PrimitiveValue::from(pixels)));
        obj.put(DataElement::new(tags::NUMBER_OF_FRAMES, VR::IS, PrimitiveValue::from("2")));
    });
    match read_series(dir.path(), None) {
        Err(ScanError::Unsupported { detail, .. }) => {
            assert!(detail.contains("multi-frame object (2 frames"), "{detail}")
        }
        other => panic!("a multi-frame object must be refused: {other:?}"),
    }
}

/// The dcm2niix binary: `TELEFIELD_DCM2NIIX`, else `dcm2niix` on the PATH (CI installs
/// it from PyPI). Missing, the test is skipped, or fails under CI=true.
fn dcm2niix() -> Option<PathBuf> {
    let path = std::env::var_os("TELEFIELD_DCM2NIIX").map(PathBuf::from).unwrap_or_else(|| "dcm2niix".into());
    match std::process::Command::new(&path).arg("-v").output() {
        Ok(_) => Some(path),
        Err(e) => ct_volume::sample_data::unavailable(&format!("{}: {e}", path.display())),
    }
}

/// headsq as a gantry-tilted scanner would have acquired it: slice `k` moved `shear k`
/// mm along y (LPS) and holding the anatomy at its moved pixels (each row resampled
/// linearly from the slice's own rows, the edge row repeated beyond it), stored as
/// signed HU (dcm2niix corrects tilt for signed 16-bit data only), with the tilt in
/// GantryDetectorTilt as a scanner writes it.
fn tilted_headsq(shear_mm: f64) -> Option<(tempfile::TempDir, PathBuf)> {
    derived_series(|k, obj| {
        let p = obj.element(tags::IMAGE_POSITION_PATIENT).unwrap().to_multi_float64().unwrap();
        let shift_mm = shear_mm * k as f64;
        set_position(obj, [p[0], p[1] + shift_mm, p[2]]);
        let (rows, columns) = (64usize, 64usize);
        let stored = obj.element(tags::PIXEL_DATA).unwrap().to_bytes().unwrap();
        let hu = |i: usize, j: usize| {
            u16::from_le_bytes([stored[2 * (j * columns + i)], stored[2 * (j * columns + i) + 1]]) as f64 - 1024.0
        };
        let mut pixels = Vec::with_capacity(rows * columns);
        for j in 0..rows {
            let at = (j as f64 + shift_mm / 3.2).clamp(0.0, (rows - 1) as f64);
            let (below, t) = (at.floor() as usize, at.fract());
            let above = (below + 1).min(rows - 1);
            for i in 0..columns {
                pixels.push(((1.0 - t) * hu(i, below) + t * hu(i, above)).round() as i16);
            }
        }
        obj.put(DataElement::new(tags::PIXEL_REPRESENTATION, VR::US, PrimitiveValue::from(1u16)));
        obj.put(DataElement::new(tags::RESCALE_INTERCEPT, VR::DS, PrimitiveValue::from("0")));
        obj.put(DataElement::new(tags::PIXEL_DATA, VR::OW, PrimitiveValue::I16(pixels.into())));
        let degrees = (shear_mm / 1.5).atan().to_degrees();
        obj.put(DataElement::new(tags::GANTRY_DETECTOR_TILT, VR::DS, PrimitiveValue::from(format!("{degrees:.5}"))));
        true
    })
}

/// A tilted series corrected here and by dcm2niix (Chris Rorden's converter, what
/// radiology research corrects tilt with, 1.0.20260724, which says of it "Gantry Tilt
/// Correction is new: please validate conversions"), at two angles of both signs.
///
/// Where the voxels are is checked against the untilted original: at every angle each
/// corrected voxel holds what the original holds at the same patient position (between
/// the original rows around it, which the two interpolations mix), and the distance
/// field agrees with the original's. Against dcm2niix: with the shear positive it widens
/// the grid after our rows, and on the rows both hold its values are ours, voxel for
/// voxel, to the storage's rounding. With the shear negative its rows are a fraction of
/// a row from ours and 5.7 % of the voxels lie outside its values around them (0.2 mm a
/// slice), so that is not compared. Its affine is not compared either: its `_Tilt_1`
/// file keeps the uncorrected file's, 18.4 mm (the stack's shear) from where its own
/// untilted conversion puts the same anatomy.
#[test]
fn a_tilted_series_is_corrected_as_dcm2niix_corrects_it() {
    let Some(tool) = dcm2niix() else { return };
    let Some(original) = require("headsq-dicom") else { return };
    let (untilted, _) = read_series(&original, None).unwrap();
    for shear_mm in [0.2, -0.2, 0.5, -0.5] {
        let Some((dir, series)) = tilted_headsq(shear_mm) else { return };
        let (ours, report) = read_series(&series, None).unwrap();
        let degrees = (shear_mm / 1.5f64).atan().to_degrees();
        assert!(report.gantry_tilt_degrees.is_some_and(|d| (d.abs() - degrees.abs()).abs() < 1e-3), "{report:?}");
        let out = dir.path().join("dcm2niix");
        std::fs::create_dir(&out).unwrap();
        let run = std::process::Command::new(&tool)
            .args(["-z", "n", "-f", "tilted", "-o"])
            .arg(&out)
            .arg(&series)
            .output()
            .unwrap();
        assert!(run.status.success(), "dcm2niix: {}", String::from_utf8_lossy(&run.stderr));
        let (theirs, _) = read_nifti(&out.join("tilted_Tilt_1.nii")).unwrap_or_else(|e| {
            panic!("{e}; dcm2niix said: {}", String::from_utf8_lossy(&run.stdout));
        });
        let (rows, padded) = (ours.dims[1], theirs.dims[1]);
        assert_eq!((theirs.dims[0], theirs.dims[2]), (ours.dims[0], ours.dims[2]), "shear {shear_mm}");
        assert!(theirs.affine.spacing().iter().zip(ours.affine.spacing()).all(|(a, b)| (a - b).abs() < 1e-9));
        // Away from the wedges the shear leaves (at most shear x 92 mm at the last slice).
        let margin = (shear_mm.abs() * 92.0 / 3.2).ceil() as usize + 2;
        let interior = |visit: &mut dyn FnMut(usize, usize, usize)| {
            for k in 0..ours.dims[2] {
                for j in margin..rows - margin {
                    for i in 0..ours.dims[0] {
                        visit(i, j, k);
                    }
                }
            }
        };
        assert_eq!(padded - rows, (shear_mm.abs() * 92.0 / 3.2).ceil() as usize, "shear {shear_mm}: rows added");
        let compared = ours.dims[0] * (rows - 2 * margin) * ours.dims[2];
        assert!(compared >= 64 * 30 * 93, "compared {compared} voxels");
        if shear_mm > 0.0 {
            let mut off = 0;
            interior(&mut |i, j, k| off += usize::from((ours.get(i, j, k) - theirs.get(i, j, k)).abs() > 1.0));
            assert_eq!(off, 0, "shear {shear_mm}: {off} of {compared} voxels differ from dcm2niix's by more than 1 HU");
        }
        interior(&mut |i, j, k| {
            let value = ours.get(i, j, k);
            let [ui, uj, uk] = untilted.affine.to_voxel_canonical(ours.affine.to_patient([i, j, k].map(|c| c as f64)));
            let around = (uj.floor() as isize - 1)..=(uj.ceil() as isize + 1);
            if *around.start() < 0 || *around.end() > 63 {
                return;
            }
            let truth: Vec<f32> =
                around.map(|r| untilted.get(ui.round() as usize, r as usize, uk.round() as usize)).collect();
            let (low, high) = truth.iter().fold((f32::MAX, f32::MIN), |(l, h), &v| (l.min(v), h.max(v)));
            // 1 HU: the derived series was stored rounded to whole HU.
            assert!(
                value >= low - 1.0 && value <= high + 1.0,
                "shear {shear_mm}: voxel {i},{j},{k} holds {value} HU, the untilted scan {truth:?} around it"
            );
        });
        let spacing = ours.affine.spacing();
        // The distance field made from the corrected series is the untilted one's
        // within one voxel in the band around the wall (5 mm, nearer the wall than the
        // compared region's edge, so the wedges' tissue is never the nearest), compared
        // at the untilted voxel nearest each of ours, so plus the distance between the two
        // (the field changes by at most that between them), at 99 % of the band's
        // voxels: at headsq's 3.2 mm a septum or channel one voxel thin can cross the
        // threshold once interpolated twice (measured: 0.08 to 0.52 % of the band beyond
        // a voxel, the worst 3.6 voxels off). Every voxel below the threshold is air: a
        // channel's lost connection to the outside would turn a whole pocket to tissue.
        let field = |scan: &ct_volume::CtScan| {
            let settings = ct_volume::mask::MaskSettings { outside_connected_only: false, ..Default::default() };
            let (mask, _) = ct_volume::mask::air_mask(scan, &settings);
            let spacing = scan.affine.spacing();
            distance_transform::signed_distance(&mask.data, mask.dims, spacing, distance_transform::Metric::Boundary)
                .unwrap()
        };
        let (tilted_field, untilted_field) = (field(&ours), field(&untilted));
        let voxel_m = spacing.iter().copied().fold(0.0, f64::max);
        let (mut in_band, mut beyond, mut worst) = (0usize, 0usize, 0.0f64);
        interior(&mut |i, j, k| {
            let [ui, uj, uk] = untilted.affine.to_voxel_canonical(ours.affine.to_patient([i, j, k].map(|c| c as f64)));
            if !(0.0..=63.0).contains(&uj.round()) {
                return;
            }
            let apart_m = (uj - uj.round()).abs() * spacing[1];
            let truth = untilted_field[untilted.index(ui.round() as usize, uj.round() as usize, uk.round() as usize)];
            if truth.abs() < 0.005 {
                in_band += 1;
                let error = (tilted_field[ours.index(i, j, k)] - truth).abs() as f64 - apart_m;
                beyond += usize::from(error > voxel_m + 1e-6);
                worst = worst.max(error);
            }
        });
        assert!(in_band > 1000, "shear {shear_mm}: {in_band} band voxels compared");
        assert!(
            beyond * 100 <= in_band,
            "shear {shear_mm}: {beyond} of {in_band} band voxels' fields differ by more than a voxel ({voxel_m} m) \
             beyond their points' distance, the worst by {worst} m"
        );
    }
}

//! The readers on the real head scans in `shared/data/ct/`, and on DICOM series derived
//! from them with the defects real scanners produce (tilt, uneven gaps, missing slices,
//! mixed series, wrong modality, missing tags, truncated files).

use std::path::PathBuf;

use ct_volume::dicom::read_series;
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

#[test]
fn a_gantry_tilted_series_is_refused_naming_the_tilt() {
    // Each slice shifted 0.2 mm along y per 1.5 mm step: a tilt of about 7.6 degrees.
    let Some((_dir, series)) = derived_series(|k, obj| {
        set_position(obj, [0.0, 0.2 * k as f64, -1.5 * k as f64]);
        true
    }) else {
        return;
    };
    match read_series(&series, None) {
        Err(ScanError::GantryTilt { degrees, .. }) => assert!((degrees - 7.6).abs() < 0.1, "{degrees}"),
        other => panic!("expected a gantry-tilt error, got {other:?}"),
    }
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

//! The `field-store phantom` and `field-store sdf` commands as a user runs them: files
//! in, files out, readable by any NIfTI tool, with a report on stdout.

use std::process::Command;

use ct_volume::nifti_io::read_nifti;

fn field_store(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_field-store")).args(args).output().expect("field-store runs");
    assert!(out.status.success(), "field-store {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).expect("utf-8 output")
}

#[test]
fn phantom_then_sdf_writes_millimetres_with_the_scans_affine_and_pictures() {
    let dir = tempfile::tempdir().unwrap();
    let head = dir.path().join("head.nii.gz");
    let sdf = dir.path().join("sdf.nii.gz");
    let head_s = head.to_str().unwrap();
    field_store(&["phantom", "--out", head_s, "--dims", "40,52,40"]);
    let report = field_store(&["sdf", "--ct", head_s, "--out", sdf.to_str().unwrap(), "--png"]);
    for expected in
        ["40 x 52 x 40 voxels", "threshold -400 HU", "mL of air", "enclosed air voxels", "signed EDT", "total"]
    {
        assert!(report.contains(expected), "report lacks {expected:?}:\n{report}");
    }
    let (scan, _) = read_nifti(&head).unwrap();
    let (field, _) = read_nifti(&sdf).unwrap();
    assert_eq!(field.dims, scan.dims);
    assert_eq!(field.affine, scan.affine);
    // Millimetres: the deepest tissue in a head is several centimetres from air.
    let min = field.data.iter().cloned().fold(f32::INFINITY, f32::min);
    assert!(min < -20.0 && min > -200.0, "min {min} mm");
    for picture in ["sdf-axial.png", "sdf-sagittal.png"] {
        let bytes = std::fs::read(dir.path().join(picture)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{picture}");
    }
}

#[test]
fn a_bad_scan_path_fails_with_the_path_in_the_message() {
    let out = Command::new(env!("CARGO_BIN_EXE_field-store"))
        .args(["sdf", "--ct", "/nonexistent/scan.nii.gz", "--out", "/tmp/x.nii.gz"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("/nonexistent/scan.nii.gz"), "{stderr}");
}

//! The `field-store` commands as a user runs them (phantom, sdf, train, eval, query,
//! build): files in, files out, readable by any NIfTI tool, with a report on stdout.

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
    for expected in [
        "40 x 52 x 40 voxels",
        "threshold -400 HU",
        "mL of air",
        "enclosed air voxels",
        "to the scan's isosurface",
        "total",
    ] {
        assert!(report.contains(expected), "report lacks {expected:?}:\n{report}");
    }
    let boxes = dir.path().join("boxes.nii.gz");
    let report = field_store(&["sdf", "--ct", head_s, "--out", boxes.to_str().unwrap(), "--reference", "voxel-boxes"]);
    assert!(report.contains("exact signed EDT to the tissue voxels' boxes"), "{report}");
    let refused = Command::new(env!("CARGO_BIN_EXE_field-store"))
        .args(["sdf", "--ct", head_s, "--out", boxes.to_str().unwrap(), "--open-voxels", "1"])
        .output()
        .unwrap();
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("--reference voxel-boxes"));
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

#[test]
fn train_eval_and_query_a_model_from_the_phantom() {
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| dir.path().join(name).to_str().unwrap().to_owned();
    field_store(&["phantom", "--out", &path("head.nii.gz"), "--dims", "40,52,40"]);
    field_store(&["sdf", "--ct", &path("head.nii.gz"), "--out", &path("sdf.nii.gz")]);
    let report = field_store(&[
        "train",
        "--sdf",
        &path("sdf.nii.gz"),
        "--out",
        &path("model"),
        // A step count, not a time: the result must not depend on how loaded the machine is.
        "--budget",
        "600s",
        "--max-steps",
        "300",
        "--patient",
        "p-007",
    ]);
    for expected in ["trained  Fast model", "band voxels", "off-grid", "wrote"] {
        assert!(report.contains(expected), "report lacks {expected:?}:\n{report}");
    }
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("model/manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["field"]["patient_id"], "p-007");
    assert_eq!(manifest["model"]["kind"], "fast");
    assert_eq!(manifest["frame"], "patient");
    // 300 steps on a 5 mm phantom: well under two voxels.
    assert!(manifest["accuracy"]["distance_mean_m"].as_f64().unwrap() < 0.01, "{manifest}");
    // The certified error is the largest found, and the manifest says over what: every
    // band voxel and the 200,000 random points between them.
    let accuracy = &manifest["accuracy"];
    let certified = accuracy["certified_error_m"].as_f64().unwrap();
    assert!(certified >= accuracy["distance_max_m"].as_f64().unwrap(), "{accuracy}");
    assert_eq!(accuracy["certification"]["band_voxels"], accuracy["points_evaluated"]);
    assert_eq!(accuracy["certification"]["off_grid_points"], 200_000);
    assert_eq!(accuracy["certification"]["method"], "sampled_maximum");
    let angle = accuracy["gradient_angle_p99_deg"].as_f64().unwrap();
    assert!(angle > 0.0 && angle < 180.0, "{accuracy}");
    // The manifest names the scan the distance volume came from.
    let scan_hash = ct_volume::sha256_hex(&std::fs::read(dir.path().join("head.nii.gz")).unwrap());
    assert_eq!(manifest["source_scan_sha256"], scan_hash.as_str());

    let table = field_store(&["eval", "--model", &path("model"), "--sdf", &path("sdf.nii.gz"), "--off-grid", "5000"]);
    assert!(table.contains("band voxels") && table.contains("eval.json"), "{table}");
    let eval: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("model/eval.json")).unwrap()).unwrap();
    assert_eq!(eval["off_grid"]["points"], 5000);

    // The oral cavity is air; a point 1 m away is outside the bounds and so tissue.
    std::fs::write(dir.path().join("points.csv"), "x,y,z\n0.0,0.045,-0.045\n1.0,0.0,0.0\n").unwrap();
    let answers = field_store(&["query", "--model", &path("model"), "--points", &path("points.csv")]);
    let rows: Vec<Vec<f64>> =
        answers.lines().skip(1).map(|l| l.split(',').map(|v| v.parse().unwrap()).collect()).collect();
    assert_eq!(answers.lines().next(), Some("x,y,z,d,gx,gy,gz"));
    assert_eq!(rows.len(), 2);
    assert!(rows[0][3] > 0.0, "the oral cavity is air: {answers}");
    assert!(rows[1][3] < -0.5, "outside the bounds is tissue: {answers}");
}

#[test]
fn a_tricubic_grid_reproduces_the_volumes_central_differences_and_says_so_in_its_manifest() {
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| dir.path().join(name).to_str().unwrap().to_owned();
    field_store(&["phantom", "--out", &path("head.nii.gz"), "--dims", "40,52,40"]);
    let manifest = |name: &str| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(dir.path().join(name).join("manifest.json")).unwrap()).unwrap()
    };
    let train = |out: &str, interpolation: &str| {
        field_store(&[
            "train",
            "--ct",
            &path("head.nii.gz"),
            "--out",
            &path(out),
            "--model",
            "grid",
            "--interpolation",
            interpolation,
        ])
    };
    train("trilinear", "trilinear");
    train("tricubic", "tricubic");
    let (trilinear, tricubic) = (manifest("trilinear"), manifest("tricubic"));
    assert_eq!(trilinear["model"]["hyper_parameters"]["interpolation_order"], 1.0);
    assert_eq!(tricubic["model"]["hyper_parameters"]["interpolation_order"], 3.0);
    // Both are exact on the voxels; only the tricubic gradient there is the volume's
    // central difference, the reference the gradient error is measured against.
    for m in [&trilinear, &tricubic] {
        assert!(m["accuracy"]["distance_max_m"].as_f64().unwrap() < 1e-7, "{m}");
    }
    assert!(tricubic["accuracy"]["gradient_mean"].as_f64().unwrap() < 1e-5, "{tricubic}");
    assert!(trilinear["accuracy"]["gradient_mean"].as_f64().unwrap() > 0.01, "{trilinear}");

    let out = Command::new(env!("CARGO_BIN_EXE_field-store"))
        .args(["train", "--ct", &path("head.nii.gz"), "--out", &path("fast"), "--interpolation", "tricubic"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("--interpolation applies to --model grid only"), "{stderr}");
    assert!(!dir.path().join("fast").exists(), "nothing is written for refused options");
}

#[test]
fn the_table_size_option_sizes_the_fast_models_hashed_levels_and_is_refused_elsewhere() {
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| dir.path().join(name).to_str().unwrap().to_owned();
    field_store(&["phantom", "--out", &path("head.nii.gz"), "--dims", "40,52,40"]);
    let train = |out: &str, extra: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_field-store"))
            .args(["train", "--ct", &path("head.nii.gz"), "--out", &path(out), "--max-steps", "20"])
            .args(extra)
            .output()
            .unwrap()
    };
    let weights = |out: &str| std::fs::metadata(dir.path().join(out).join("weights.safetensors")).unwrap().len();
    for (out, bits) in [("small", "10"), ("large", "12")] {
        let run = train(out, &["--log2-table-size", bits]);
        assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
        let manifest: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.path().join(out).join("manifest.json")).unwrap()).unwrap();
        assert_eq!(manifest["model"]["hyper_parameters"]["log2_table_size"], bits.parse::<f64>().unwrap());
    }
    // Four times the rows on every hashed level: a larger model on disk.
    assert!(weights("large") > weights("small"), "{} <= {} bytes", weights("large"), weights("small"));

    for (extra, expected) in [
        (&["--log2-table-size", "30"][..], "log2 table size must be 10..=24, got 30"),
        (&["--log2-table-size", "12", "--model", "grid"][..], "--log2-table-size applies to --model fast only"),
    ] {
        let run = train("refused", extra);
        assert!(!run.status.success());
        let stderr = String::from_utf8_lossy(&run.stderr);
        assert!(stderr.contains(expected), "{stderr}");
        assert!(!dir.path().join("refused").exists(), "nothing is written for refused options");
    }
}

#[test]
fn a_tampered_model_is_refused_by_query_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| dir.path().join(name).to_str().unwrap().to_owned();
    field_store(&["phantom", "--out", &path("head.nii.gz"), "--dims", "40,52,40"]);
    field_store(&["train", "--ct", &path("head.nii.gz"), "--out", &path("model"), "--model", "grid"]);
    let weights = dir.path().join("model/weights.safetensors");
    let mut bytes = std::fs::read(&weights).unwrap();
    let n = bytes.len();
    bytes[n - 5] ^= 0x40;
    std::fs::write(&weights, bytes).unwrap();
    std::fs::write(dir.path().join("points.csv"), "0,0,0\n").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_field-store"))
        .args(["query", "--model", &path("model"), "--points", &path("points.csv")])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("weights.safetensors") && stderr.contains("sha256"), "{stderr}");
}

#[test]
fn build_runs_the_whole_pipeline_into_the_stores_next_version_and_activates_it() {
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| dir.path().join(name).to_str().unwrap().to_owned();
    field_store(&["phantom", "--out", &path("head.nii.gz"), "--dims", "40,52,40"]);
    field_store(&["keys", "generate", "--dir", &path("keys"), "--name", "site-a"]);
    let (head, store, key) = (path("head.nii.gz"), path("store"), path("keys/site-a.key"));
    let build = |extra: &[&str]| {
        let mut args = vec![
            "build",
            "--ct",
            &head,
            "--patient",
            "p7",
            "--field",
            "airway",
            "--store",
            &store,
            "--key",
            &key,
            "--model",
            "grid",
            "--by",
            "tech",
        ];
        args.extend_from_slice(extra);
        field_store(&args)
    };
    let first = build(&[]);
    assert!(first.contains("stored   p7/airway/v1 (signed by site-a)"), "{first}");
    let second = build(&["--activate", "--json"]);
    assert!(
        second.contains("stored   p7/airway/v2") && second.contains("active   p7/airway/v2 (was none)"),
        "{second}"
    );
    let json: serde_json::Value = serde_json::from_str(second.lines().last().unwrap()).unwrap();
    assert_eq!(json["version"]["published_by"], "tech");
    let verified = field_store(&["verify", "--store", &path("store"), "--trusted", &path("keys/site-a.pub")]);
    assert_eq!(verified.matches("ok       p7/airway/").count(), 2, "{verified}");
    assert!(std::fs::read_dir(dir.path().join("store/objects/tmp")).unwrap().next().is_none(), "no scratch left");
}

/// What reading a scan warned about reaches the field's signed manifest: `sdf` writes
/// the scan's report beside the volume, `train --sdf` carries its notes into the
/// manifest, `train --ct` takes them from the scan itself. The scan here is four headsq
/// slices compressed near-lossless (JPEG-LS, NEAR 2: ct-volume's test data).
#[test]
fn the_scan_s_warnings_go_into_the_field_s_manifest() {
    let series = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../ct-volume/tests/data/compressed/jpeg-ls-near-lossless");
    let series = series.to_str().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| dir.path().join(name).to_str().unwrap().to_owned();
    let sdf_path = path("sdf.nii.gz");
    let sdf = field_store(&["sdf", "--ct", series, "--out", &sdf_path]);
    assert!(
        sdf.contains("note: WARNING: lossy compressed pixel data") && sdf.contains("sdf.scan-report.json"),
        "{sdf}"
    );
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("sdf.scan-report.json")).unwrap()).unwrap();
    assert_eq!(report["format"], "telefield-scan-report/1");
    assert!(report["lossy_compression"].as_str().unwrap().starts_with("JPEG-LS Near-Lossless, NEAR 2"), "{report}");
    let train = |from: &[&str], out: &str| {
        let out = path(out);
        let mut args = vec!["train", "--out", &out, "--model", "grid", "--patient", "p-007"];
        args.extend_from_slice(from);
        let printed = field_store(&args);
        let manifest: serde_json::Value =
            serde_json::from_slice(&std::fs::read(std::path::Path::new(&out).join("manifest.json")).unwrap()).unwrap();
        (printed, manifest)
    };
    for (from, out) in [(["--sdf", sdf_path.as_str()], "from-sdf"), (["--ct", series], "from-ct")] {
        let (printed, manifest) = train(&from, out);
        let notes: Vec<&str> = manifest["scan_notes"].as_array().unwrap().iter().map(|n| n.as_str().unwrap()).collect();
        assert!(notes.iter().any(|n| n.starts_with("WARNING: lossy compressed pixel data")), "{out}: {notes:?}");
        assert!(printed.contains("scan     note: WARNING: lossy"), "{out}: {printed}");
    }
    // Without its report the volume's manifest carries no notes, and train says so.
    std::fs::remove_file(dir.path().join("sdf.scan-report.json")).unwrap();
    let (printed, manifest) = train(&["--sdf", &sdf_path], "bare");
    assert!(manifest.get("scan_notes").is_none(), "{manifest}");
    assert!(printed.contains("no scan report beside"), "{printed}");
    // A scan rewritten as NIfTI from another (as the demo does) carries that one's notes
    // in a report beside it; a report of another scan there is refused, named.
    let head = path("head.nii.gz");
    field_store(&["phantom", "--out", &head, "--dims", "40,52,40"]);
    let sha = ct_volume::source_sha256(std::path::Path::new(&head)).unwrap();
    let read =
        ct_volume::LoadReport { notes: vec!["gantry tilt of 7.59 degrees corrected".into()], ..Default::default() };
    let report = field_store::model::ScanReport::new(&read, &sha);
    field_store::model::write_scan_report(std::path::Path::new(&head), &report).unwrap();
    let (_, manifest) = train(&["--ct", &head], "rewritten");
    assert_eq!(manifest["scan_notes"][0], "gantry tilt of 7.59 degrees corrected", "{manifest}");
    let other = field_store::model::ScanReport::new(&read, &"ab".repeat(32));
    field_store::model::write_scan_report(std::path::Path::new(&head), &other).unwrap();
    let refused = Command::new(env!("CARGO_BIN_EXE_field-store"))
        .args(["train", "--ct", &head, "--out", &path("refused"), "--model", "grid"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success() && stderr.contains("head.scan-report.json reports scan abababab"), "{stderr}");
}

#[test]
fn eval_exact_judges_a_field_and_its_distance_volume_against_the_shape_s_exact_distance() {
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| dir.path().join(name).to_str().unwrap().to_owned();
    let wrote = field_store(&["phantom", "--shape", "tube", "--spacing-mm", "2,2,2", "--out", &path("tube.nii.gz")]);
    assert!(wrote.contains("tube: 40 x 40 x 40 voxels"), "{wrote}");
    field_store(&["sdf", "--ct", &path("tube.nii.gz"), "--out", &path("sdf.nii.gz")]);
    // The trilinear grid is the distance volume itself: the two tables must agree.
    field_store(&["train", "--sdf", &path("sdf.nii.gz"), "--out", &path("grid"), "--model", "grid"]);
    let report = field_store(&[
        "eval",
        "--exact",
        "tube",
        "--model",
        &path("grid"),
        "--sdf",
        &path("sdf.nii.gz"),
        "--off-grid",
        "20000",
    ]);
    for expected in ["exact tube: 2.00 x 2.00 x 2.00 mm voxels", "0-2", "2-5", "5-10", "all", "(trilinear)"] {
        assert!(report.contains(expected), "report lacks {expected:?}:\n{report}");
    }
    let reports: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("grid/eval-exact.json")).unwrap()).unwrap();
    let mean = |n: usize| reports[n]["all"]["distance_mm"]["mean"].as_f64().unwrap();
    let max = |n: usize| reports[n]["all"]["distance_mm"]["max"].as_f64().unwrap();
    assert_eq!(reports[0]["counted"], 20000);
    assert!((mean(0) - mean(1)).abs() < 1e-6 && (max(0) - max(1)).abs() < 1e-6, "{reports}");
    // The voxel distance of a 2 mm scan is not the exact one (the measurement sees
    // that), and its error is bounded by the grid: next to the wall (the first 2 mm,
    // where guidance acts) within half a voxel's diagonal (1.73 mm), the box convention's
    // staircase; anywhere in the band within a whole diagonal (3.46 mm), that plus the
    // interpolation of a 1-Lipschitz distance across one cell.
    let near_wall_max = reports[1]["bands"][0]["distance_mm"]["max"].as_f64().unwrap();
    assert!(mean(1) > 0.05, "mean {} mm", mean(1));
    assert!(near_wall_max < 3f64.sqrt(), "next to the wall: max {near_wall_max} mm");
    assert!(max(1) < 2.0 * 3f64.sqrt(), "max {} mm", max(1));
    // Inside a lumen the box convention reads the wall nearer than it is, on average.
    assert!(reports[1]["all"]["bias_mm"].as_f64().unwrap() < 0.0, "{}", reports[1]["all"]);

    // Judged against another shape, the same field is centimetres off: the table is
    // the shape's, not the volume's.
    let wrong = field_store(&[
        "eval",
        "--exact",
        "slit",
        "--model",
        &path("grid"),
        "--sdf",
        &path("sdf.nii.gz"),
        "--off-grid",
        "5000",
        "--json",
        &path("wrong.json"),
    ]);
    let reports: serde_json::Value = serde_json::from_slice(&std::fs::read(path("wrong.json")).unwrap()).unwrap();
    assert!(reports[0]["all"]["distance_mm"]["mean"].as_f64().unwrap() > 3.0, "{wrong}");

    // A shape that does not exist is refused, naming the ones that do.
    let out = Command::new(env!("CARGO_BIN_EXE_field-store"))
        .args(["phantom", "--shape", "torus", "--out", &path("torus.nii.gz")])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("the shapes are tube, bend, bifurcation, slit, septum, sphere"), "{stderr}");
}

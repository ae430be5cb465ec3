//! `telefield study --phantom` as a reader of its output meets it: study.json names
//! every run with its guidance, d_safe and trajectory file; unguided, the script enters
//! tissue; guided, it does not, and the learned field's run keeps S8 (never below
//! `min(d_safe, best so far) - epsilon`, epsilon the field's certified error); and the
//! whole tool's clearance recomputed from a trajectory CSV against the scan's exact
//! distance matches the reported minimum; and its report.html renders every figure in
//! headless Chromium (`deploy/check-report.sh`) with nothing on the console.

use std::process::Command;

use ct_volume::mask::MaskSettings;
use ct_volume::phantom::{head_phantom, PhantomSettings};
use guidance::{vec3, Tool};
use neural_field::{DistanceField, GridField, SdfVolume};

#[test]
fn the_phantom_study_writes_runs_that_can_be_checked_independently() {
    let out = std::env::temp_dir().join(format!("telefield-study-{}", std::process::id()));
    let status = Command::new(env!("CARGO_BIN_EXE_telefield"))
        .args(["study", "--phantom", "--d-safe-mm", "5", "--train-steps", "150", "--routes", "given", "--out"])
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success());
    let study: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("study.json")).unwrap()).unwrap();
    assert_eq!(study["format"], "telefield-study/1");
    let length = study["tool"]["length_m"].as_f64().unwrap();
    let radius = study["tool"]["radius_m"].as_f64().unwrap();
    let samples = study["tool"]["samples"].as_u64().unwrap() as usize;
    assert_eq!(samples, 16, "the study's default stick");
    assert_eq!((length, radius), (0.04, 0.002));
    let runs = study["runs"].as_array().unwrap();
    let names: Vec<&str> = runs.iter().map(|r| r["guidance"].as_str().unwrap()).collect();
    assert_eq!(names, ["inf", "inf-one-row", "primitive", "none"]);
    let epsilon = study["learned_field"]["certified_error_m"].as_f64().unwrap();
    assert!(epsilon > 0.0 && epsilon < 0.0025, "{epsilon}");
    let inf = &runs[0];
    assert!(inf["margin_shortfall_m"].as_f64().unwrap() <= epsilon, "S8: {inf}");
    assert!(inf["route_reach"].as_f64().unwrap() > 0.5, "the tool went in: {inf}");
    for run in runs {
        assert_eq!(run["d_safe_m"].as_f64(), Some(0.005));
        assert!(out.join(run["trajectory"].as_str().unwrap()).is_file());
    }
    let none = &runs[3];
    assert!(none["penetrations"].as_u64().unwrap() >= 2, "the script must hit tissue: {none}");
    assert!(none["max_depth_m"].as_f64().unwrap() > 0.005, "{none}");
    for guided in [&runs[0], &runs[2]] {
        assert_eq!(guided["penetrations"], 0, "{guided}");
    }
    for picture in ["trajectory-given-d5mm.png", "clearance-given-d5mm.svg"] {
        assert!(std::fs::metadata(out.join(picture)).unwrap().len() > 1000, "{picture}");
    }
    check_report_in_a_browser(&out.join("report.html"));

    // Recompute the INF run's clearance from its CSV, with the same padded phantom, every
    // 0.2 mm along the stick's axis.
    let padding = study["scan"]["anterior_air_padding_m"].as_f64().unwrap();
    let scan = follower_analysis::study::pad_anterior(head_phantom(&PhantomSettings::small()), padding).unwrap();
    let truth = GridField::new(SdfVolume::from_scan(&scan, &MaskSettings::default()).unwrap());
    let axis_points = (length / 2e-4).round() as usize + 1;
    let tool = Tool::stick(length, radius, axis_points).unwrap();
    let samples = axis_points;
    let csv = std::fs::read_to_string(out.join(runs[0]["trajectory"].as_str().unwrap())).unwrap();
    let mut lines = csv.lines();
    assert_eq!(lines.next(), Some("t,px,py,pz,qx,qy,qz,qw"));
    let mut points = vec![[0.0; 3]; samples];
    let (mut d, mut g) = (vec![0.0; samples], vec![[0.0; 3]; samples]);
    let mut smallest = f64::INFINITY;
    for line in lines {
        let v: Vec<f64> = line.split(',').map(|x| x.parse().unwrap()).collect();
        let q = [v[4], v[5], v[6], v[7]];
        for (k, s) in tool.samples.iter().enumerate() {
            points[k] = vec3::add([v[1], v[2], v[3]], vec3::rotate(q, *s));
        }
        truth.query(&points, &mut d, &mut g).unwrap();
        smallest = smallest.min(d.iter().cloned().fold(f64::INFINITY, f64::min) - radius);
    }
    let reported = runs[0]["min_clearance_m"].as_f64().unwrap();
    // The CSV rounds positions to 1 um; the report is a lower bound within 1 um of the
    // least over the surface.
    assert!((smallest - reported).abs() < 1e-4, "recomputed {smallest} m, reported {reported} m");
    assert!(smallest > 0.0);
    std::fs::remove_dir_all(&out).ok();
}

/// `deploy/check-report.sh` on the study's page: every figure the page holds rendered (a
/// route's four tip-path panels and its clearance, then reach and least clearance), no
/// console output, a screenshot. Without Chromium it skips, except under CI (where the
/// script installs it).
fn check_report_in_a_browser(page: &std::path::Path) {
    let has_chromium =
        Command::new("sh").args(["-c", "command -v chromium"]).output().is_ok_and(|o| o.status.success());
    if !has_chromium && std::env::var_os("CI").is_none() {
        eprintln!("skipped the browser check: no chromium (deploy/check-report.sh installs it under CI)");
        return;
    }
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/check-report.sh");
    let out = Command::new("bash").arg(script).arg(page).output().unwrap();
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{said}{}", String::from_utf8_lossy(&out.stderr));
    let html = std::fs::read_to_string(page).unwrap();
    let figures = html.matches("<figure").count();
    assert!(figures >= 3, "the study's page has {figures} figures");
    assert!(said.contains(&format!("rendered {figures} of {figures} figures")), "{said}");
    assert!(std::fs::metadata(page.with_extension("png")).unwrap().len() > 10_000, "a screenshot");
}

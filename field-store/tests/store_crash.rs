//! Crash safety of the store: `field-store import` is killed with SIGKILL at
//! pseudo-random moments of its publish, over and over. After every kill the store
//! opens, every version it lists verifies (signature, manifest and payload hashes), no
//! version published before is lost, and a killed publish either is complete or is not
//! there at all; retried, it completes. Bounded: 24 rounds.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use field_store::store::Store;
use neural_field::artifact::ModelInfo;
use proto::messages::FieldRef;

/// A signed grid model of the phantom; each version from another noise seed, so every
/// version brings its own 5 MB payload (nothing deduplicates) for a kill to interrupt.
/// What the distances are does not matter here, so the voxel-box transform makes them
/// (a tenth of a second each; the wall's exact distance takes 1.6 s, ten times over).
fn model(dir: &Path, version: u64, secret: &Path) -> PathBuf {
    let settings =
        ct_volume::phantom::PhantomSettings { seed: version, ..ct_volume::phantom::PhantomSettings::small() };
    let scan = ct_volume::phantom::head_phantom(&settings);
    let volume =
        neural_field::SdfVolume::from_scan_voxel_boxes(&scan, &ct_volume::mask::MaskSettings::default()).unwrap();
    let field = neural_field::AnyField::Grid(neural_field::GridField::new(volume));
    let out = dir.join(format!("model-v{version}"));
    let f = FieldRef { patient_id: "p1".into(), field_id: "airway".into(), version };
    let info = ModelInfo { field: f, source_scan_sha256: "cd".repeat(32), scan_notes: Vec::new(), accuracy: None };
    neural_field::save_model(&out, &field, &info).unwrap();
    field_store::keys::sign_model(&out, secret, "k1").unwrap();
    out
}

fn import(store: &Path, model: &Path, public: &Path) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_field-store"));
    c.args(["import", "--store"]).arg(store).arg("--model").arg(model).arg("--trusted").arg(public);
    c.args(["--by", "crash-test"]).env("RUST_LOG", "error");
    c
}

#[test]
fn a_publish_killed_at_any_moment_leaves_the_store_consistent_and_loses_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let (secret, public) = field_store::keys::generate(&dir.path().join("keys"), "k1").unwrap();
    let store_dir = dir.path().join("store");
    let models: Vec<PathBuf> = (1..=10).map(|v| model(dir.path(), v, &secret)).collect();
    let trusted = vec![field_store::keys::read_public(&public).unwrap()];

    // One publish to completion, to learn how long one takes.
    let began = Instant::now();
    assert!(import(&store_dir, &models[0], &public).status().unwrap().success());
    let full = began.elapsed().max(Duration::from_millis(5));

    let mut confirmed: Vec<FieldRef> =
        vec![FieldRef { patient_id: "p1".into(), field_id: "airway".into(), version: 1 }];
    let mut next = 1; // index into models of the version being published
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut kills_mid_publish = 0;
    for round in 0..24 {
        if next == models.len() {
            break;
        }
        // xorshift: a deterministic "random" moment within 1.5 publish durations (some
        // publishes finish first).
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        let delay = full.mul_f64((state % 1500) as f64 / 1000.0);
        let mut child = import(&store_dir, &models[next], &public).spawn().unwrap();
        std::thread::sleep(delay);
        let finished_before_kill = child.try_wait().unwrap().is_some();
        let _ = child.kill();
        let _ = child.wait();

        let store = Store::open(&store_dir).unwrap_or_else(|e| panic!("round {round}: the store does not open: {e}"));
        let listed = store.list(None).unwrap();
        for r in &listed {
            store
                .verify(&r.field, &trusted)
                .unwrap_or_else(|e| panic!("round {round}: {} does not verify: {e}", r.field));
        }
        for f in &confirmed {
            assert!(listed.iter().any(|r| &r.field == f), "round {round}: {f} was lost");
        }
        let target = FieldRef { version: next as u64 + 1, ..confirmed[0].clone() };
        if listed.iter().any(|r| r.field == target) {
            confirmed.push(target);
            next += 1;
        } else {
            assert!(!finished_before_kill, "round {round}: a publish that finished is missing");
            kills_mid_publish += 1;
        }
        assert_eq!(listed.len(), confirmed.len(), "round {round}: only whole versions are listed");
    }
    eprintln!("{kills_mid_publish} publishes killed, {} completed between kills", next - 1);
    assert!(kills_mid_publish >= 1, "no kill landed mid-publish in 24 rounds (publish takes {full:?})");
    // What is left publishes normally, and everything verifies.
    for m in &models[next..] {
        assert!(import(&store_dir, m, &public).status().unwrap().success());
    }
    let store = Store::open(&store_dir).unwrap();
    assert_eq!(store.list(None).unwrap().len(), models.len());
    for r in store.list(None).unwrap() {
        store.verify(&r.field, &trusted).unwrap();
    }
}

#[test]
fn the_store_verbs_print_for_people_and_json_for_scripts() {
    let dir = tempfile::tempdir().unwrap();
    let (secret, public) = field_store::keys::generate(&dir.path().join("keys"), "k1").unwrap();
    let store = dir.path().join("store");
    let run = |args: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_field-store")).args(args).output().unwrap();
        (
            out.status.success(),
            String::from_utf8_lossy(&out.stdout).into_owned(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let s = store.to_str().unwrap();
    let p = public.to_str().unwrap();
    for v in 1..=2 {
        let m = model(dir.path(), v, &secret);
        let (ok, out, err) =
            run(&["import", "--store", s, "--model", m.to_str().unwrap(), "--trusted", p, "--by", "alice"]);
        assert!(ok && out.contains(&format!("added    p1/airway/v{v}")), "{out}{err}");
    }
    let (ok, out, _) =
        run(&["activate", "--store", s, "--patient", "p1", "--field", "airway", "--version", "2", "--by", "bob"]);
    assert!(ok && out.contains("was none"), "{out}");
    let (ok, out, _) = run(&["list", "--store", s, "--json"]);
    assert!(ok);
    let rows: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(rows.as_array().unwrap().len(), 2);
    assert_eq!(rows[1]["active"], true);
    assert_eq!(rows[0]["version"]["published_by"], "alice");
    let (ok, out, _) = run(&["show", "--store", s, "--patient", "p1", "--field", "airway", "--version", "2"]);
    assert!(ok && out.contains("activated  v2 by bob") && out.contains("signed by    k1"), "{out}");
    let (ok, out, _) = run(&["verify", "--store", s, "--trusted", p]);
    assert!(ok && out.matches("ok       ").count() == 2, "{out}");
    let exported = dir.path().join("exported");
    let (ok, _, _) = run(&[
        "export",
        "--store",
        s,
        "--patient",
        "p1",
        "--field",
        "airway",
        "--version",
        "1",
        "--out",
        exported.to_str().unwrap(),
    ]);
    assert!(ok);
    neural_field::load_model(&exported).unwrap();
    // A payload damaged inside the store is found by verify, which fails naming it.
    let object = std::fs::read_dir(store.join("objects"))
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.is_dir() && !p.ends_with("tmp"))
        .flat_map(|d| std::fs::read_dir(d).unwrap().filter_map(|e| e.ok()).map(|e| e.path()))
        .max_by_key(|p| std::fs::metadata(p).unwrap().len())
        .unwrap();
    let mut bytes = std::fs::read(&object).unwrap();
    bytes[10] ^= 1;
    std::fs::write(&object, bytes).unwrap();
    let (ok, out, err) = run(&["verify", "--store", s, "--trusted", p]);
    assert!(!ok && out.contains("FAILED") && err.contains("failed verification"), "{out}{err}");
}

//! The field store's costs on this machine: publishing a 5.2 MB model (signature,
//! hashes, load check, objects synced, one catalogue transaction) and listing a
//! catalogue of 10,000 versions. Medians of repeated runs. (Fetching from a served
//! store through a router is not measured yet: see the session note.)
//!
//! `cargo bench --workspace --bench store` (STORE_BENCH_VERSIONS, default 10000)

use std::path::{Path, PathBuf};
use std::time::Instant;

use field_store::store::Store;
use neural_field::artifact::ModelInfo;
use proto::messages::FieldRef;

fn model(
    dir: &Path,
    patient: &str,
    version: u64,
    phantom: &ct_volume::phantom::PhantomSettings,
    key: &Path,
) -> PathBuf {
    let scan = ct_volume::phantom::head_phantom(phantom);
    let volume = neural_field::SdfVolume::from_scan(&scan, &ct_volume::mask::MaskSettings::default()).expect("sdf");
    let field = neural_field::AnyField::Grid(neural_field::GridField::new(volume));
    let out = dir.join(format!("{patient}-v{version}"));
    let f = FieldRef { patient_id: patient.into(), field_id: "airway".into(), version };
    let info = ModelInfo { field: f, source_scan_sha256: "ef".repeat(32), accuracy: None };
    neural_field::save_model(&out, &field, &info).expect("saved");
    field_store::keys::sign_model(&out, key, "bench").expect("signed");
    out
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let versions: u64 = std::env::var("STORE_BENCH_VERSIONS").ok().and_then(|s| s.parse().ok()).unwrap_or(10_000);
    let dir = tempfile::tempdir()?;
    let (secret, public) = field_store::keys::generate(&dir.path().join("keys"), "bench")?;
    let trusted = vec![field_store::keys::read_public(&public)?];
    let store_dir = dir.path().join("store");
    let store = Store::open(&store_dir)?;

    // Publish: 9 models with their own payloads.
    let mut publish = Vec::new();
    let mut size = 0;
    for v in 1..=9 {
        let settings = ct_volume::phantom::PhantomSettings { seed: v, ..ct_volume::phantom::PhantomSettings::small() };
        let m = model(dir.path(), "big", v, &settings, &secret);
        let t = Instant::now();
        let (_, record) = store.publish(&m, &trusted, "bench")?;
        publish.push(t.elapsed().as_secs_f64());
        size = record.payload_bytes;
    }
    println!("publish  {:.2} MB model: median {:.1} ms over 9", size as f64 / 1e6, median(publish) * 1e3);

    // A catalogue of `versions` versions of a small model (one payload, deduplicated).
    let tiny = model(dir.path(), "many", 1, &ct_volume::phantom::PhantomSettings::tiny(), &secret);
    let key = field_store::keys::read_secret(&secret)?;
    let began = Instant::now();
    for v in 1..=versions {
        let mut manifest = neural_field::artifact::read_manifest(&tiny)?;
        manifest.field.version = v;
        proto::signing::sign_manifest(&mut manifest, "bench", &key);
        neural_field::artifact::write_manifest(&tiny, &manifest)?;
        store.publish(&tiny, &trusted, "bench")?;
    }
    let per = began.elapsed().as_secs_f64() / versions as f64;
    let mut all = Vec::new();
    let mut one = Vec::new();
    for _ in 0..5 {
        let t = Instant::now();
        let listed = store.list(None)?.len();
        all.push(t.elapsed().as_secs_f64());
        anyhow::ensure!(listed as u64 == versions + 9);
        let t = Instant::now();
        store.list(Some("big"))?;
        one.push(t.elapsed().as_secs_f64());
    }
    println!(
        "catalogue {} versions (small model, payload shared): publish {:.2} ms each; list all median {:.1} ms, one patient (9) {:.3} ms",
        versions + 9,
        per * 1e3,
        median(all) * 1e3,
        median(one) * 1e3
    );
    drop(store);

    Ok(())
}

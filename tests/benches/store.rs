//! The field store's costs on this machine: publishing a 5.2 MB model (signature,
//! hashes, load check, objects synced, one catalogue transaction), listing a catalogue
//! of 10,000 versions, and fetching that model (manifest, then 64 KiB chunks, 16 in
//! flight, every hash checked) from a `field-store serve` process through a Zenoh
//! router on loopback and through a link with 100 ms one-way delay (the link emulator
//! between the store and the router). Medians of repeated runs.
//!
//! `cargo bench --workspace --bench store` (STORE_BENCH_VERSIONS, default 10000;
//! STORE_BENCH_SKIP_FETCH=1 skips the fetches)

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
    let info = ModelInfo { field: f, source_scan_sha256: "ef".repeat(32), scan_notes: Vec::new(), accuracy: None };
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

    if std::env::var_os("STORE_BENCH_SKIP_FETCH").is_none() {
        let wanted = FieldRef { patient_id: "big".into(), field_id: "airway".into(), version: 9 };
        for delay_ms in [0.0, 100.0] {
            let (runs, seconds, bytes) = fetch_through_router(dir.path(), &store_dir, &wanted, delay_ms)?;
            println!(
                "fetch    {:.2} MB through a router, {delay_ms:.0} ms one-way: median {:.1} ms over {runs} ({:.1} MB/s)",
                bytes as f64 / 1e6,
                seconds * 1e3,
                bytes as f64 / 1e6 / seconds
            );
        }
    }
    Ok(())
}

/// Serves `store_dir` from a `field-store serve` process whose connection to the router
/// crosses a link delayed `delay_ms` each way, and fetches `wanted` from a client of the
/// router: (runs, median seconds, bytes).
fn fetch_through_router(
    dir: &Path,
    store_dir: &Path,
    wanted: &FieldRef,
    delay_ms: f64,
) -> anyhow::Result<(usize, f64, u64)> {
    use link_emulator::{Emulator, LinkProfile, LinkSpec, Transport};
    let router = tests::Router::start()?;
    let router_at = router.endpoint.clone();
    let port = site_router::port_of(&router_at).ok_or_else(|| anyhow::anyhow!("no port in {router_at}"))?;
    let profile = LinkProfile { delay_ms, ..Default::default() };
    let link = LinkSpec {
        name: "store-wan".into(),
        transport: Transport::Tcp,
        listen: "127.0.0.1:0".parse()?,
        upstream: format!("127.0.0.1:{port}").parse()?,
        forward: profile.clone(),
        backward: profile,
    };
    let emulator = Emulator::start(&[link], 1)?;
    let via = format!("tcp/{}", emulator.listen_addr(0));
    let server = tests::Process::start(
        &tests::binary("field-store")?,
        &["serve", "--store", store_dir.to_str().unwrap(), "--mode", "client", "--connect", &via],
    )?;
    anyhow::ensure!(server.next_line(std::time::Duration::from_secs(30))?.contains("serving"));
    let session = tests::session_connecting_to(&router_at)?;
    let runs = if delay_ms > 0.0 { 3 } else { 7 };
    let (mut times, mut bytes) = (Vec::new(), 0);
    // The first fetch also waits for the store's queryables to reach the router.
    let deadline = Instant::now() + std::time::Duration::from_secs(20);
    while field_client::fetch_field(&session, wanted, &dir.join("warm-up"), std::time::Duration::from_secs(10)).is_err()
    {
        anyhow::ensure!(Instant::now() < deadline, "the served store never answered");
        std::thread::sleep(std::time::Duration::from_millis(200));
    }
    for run in 0..runs {
        let t = Instant::now();
        let fetched = field_client::fetch_field(
            &session,
            wanted,
            &dir.join(format!("fetched-{delay_ms}-{run}")),
            std::time::Duration::from_secs(30),
        )?;
        times.push(t.elapsed().as_secs_f64());
        bytes = fetched.bytes;
    }
    emulator.stop();
    Ok((runs, median(times), bytes))
}

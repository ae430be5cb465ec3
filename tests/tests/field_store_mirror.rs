//! Two field stores (two hospitals) mirroring each other over Zenoh, each served by its
//! own `field-store serve` process behind one router: versions published at both while
//! they cannot see each other get different numbers (slot 1 and 2 of 2), one
//! `field-store mirror --once` pass at each leaves both holding the same versions with
//! the same manifests, a follower's fetch finds a version only one store holds, and a
//! third store set to a slot already taken is reported as a conflict without either
//! store changing. Every wait is bounded.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};

use field_store::store::Store;
use proto::messages::FieldRef;
use tests::follower_fixture::{field_ref, resigned_version, signed_field};
use tests::{binary, Process, Router};

use tests::{field_store, field_store_ok as cli};

/// Version number -> manifest sha256, as the store's `list --json` gives them.
fn versions(store: &Path) -> BTreeMap<u64, String> {
    let listed: serde_json::Value =
        serde_json::from_str(&cli(&["list", "--store", store.to_str().unwrap(), "--json"])).unwrap();
    let rows = listed.as_array().expect("a list of versions").iter().map(|row| &row["version"]);
    rows.map(|v| (v["field"]["version"].as_u64().unwrap(), v["manifest_sha256"].as_str().unwrap().to_owned())).collect()
}

/// Publishes, as the store's next version, the phantom field re-signed.
fn publish_next(dir: &Path, store: &Path, public: &str) -> u64 {
    let next = Store::open(store).unwrap().next_version("phantom", "airway").unwrap();
    let model = resigned_version(dir, next);
    cli(&["import", "--store", store.to_str().unwrap(), "--model", model.to_str().unwrap(), "--trusted", public]);
    next
}

fn serve(store: &Path, router: &str) -> Process {
    let server = Process::start(
        &binary("field-store").unwrap(),
        &["serve", "--store", store.to_str().unwrap(), "--mode", "client", "--connect", router],
    )
    .unwrap();
    assert!(server.next_line(Duration::from_secs(20)).unwrap().contains("serving"));
    server
}

fn mirror_once(store: &Path, public: &str, router: &str) -> std::process::Output {
    let store = store.to_str().unwrap();
    let args = ["mirror", "--once", "--store", store, "--trusted", public, "--mode", "client", "--connect", router];
    field_store(&args)
}

/// Waits, boundedly, until `store`'s server lists `count` versions of the field.
fn wait_served(session: &zenoh::Session, count: usize) {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let listed = field_client::list_versions(session, Duration::from_secs(3)).unwrap();
        if listed.iter().all(|l| l.manifests.len() == count) && listed.len() >= 2 {
            return;
        }
        assert!(Instant::now() < deadline, "the servers never listed {count} versions each: {listed:?}");
        std::thread::sleep(Duration::from_millis(200));
    }
}

pub(super) fn two_mirrored_stores_converge_without_sharing_a_number_and_a_taken_slot_is_a_conflict() {
    let dir = tempfile::tempdir().unwrap();
    signed_field(dir.path());
    let public = dir.path().join("keys/store-a.pub");
    let p = public.to_str().unwrap();
    let (a, b) = (dir.path().join("store-a"), dir.path().join("store-b"));
    for (store, slot) in [(&a, "1"), (&b, "2")] {
        let shown = cli(&["numbering", "--store", store.to_str().unwrap(), "--slot", slot, "--of", "2"]);
        assert!(shown.contains(&format!("slot {slot} of 2")), "{shown}");
    }

    // Both hospitals publish twice before they can see each other.
    let published: Vec<u64> =
        (0..2).flat_map(|_| [publish_next(dir.path(), &a, p), publish_next(dir.path(), &b, p)]).collect();
    assert_eq!(published, [1, 2, 3, 4]);
    // A number of the other store's is refused here, naming the one to use.
    let refused = field_store(&[
        "import",
        "--store",
        a.to_str().unwrap(),
        "--model",
        resigned_version(dir.path(), 6).to_str().unwrap(),
        "--trusted",
        p,
    ]);
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("publish it as version 5"), "{refused:?}");

    let router = Router::start().unwrap();
    let endpoint = router.endpoint.clone();
    let _servers = [serve(&a, &endpoint), serve(&b, &endpoint)];
    let session = tests::session_connecting_to(&endpoint).unwrap();
    wait_served(&session, 2);

    // One pass at each: everything the other has, verified, under its own number.
    for store in [&a, &b] {
        let out = mirror_once(store, p, &endpoint);
        assert!(out.status.success(), "mirror: {}", String::from_utf8_lossy(&out.stderr));
        assert!(String::from_utf8_lossy(&out.stdout).contains("0 conflicts, 0 failed"), "{out:?}");
    }
    let (in_a, in_b) = (versions(&a), versions(&b));
    assert_eq!(in_a.keys().copied().collect::<Vec<_>>(), [1, 2, 3, 4]);
    assert_eq!(in_a, in_b, "both stores hold the same manifest under each number");
    for (store, number) in [(&a, "2"), (&b, "1")] {
        let shown = cli(&[
            "show",
            "--store",
            store.to_str().unwrap(),
            "--patient",
            "phantom",
            "--field",
            "airway",
            "--version",
            number,
        ]);
        assert!(shown.contains("mirrored from"), "{shown}");
        cli(&["verify", "--store", store.to_str().unwrap(), "--trusted", p]);
    }
    // A second pass has nothing to do.
    let again = mirror_once(&a, p, &endpoint);
    assert!(String::from_utf8_lossy(&again.stdout).contains("4 present"), "{again:?}");

    // A version only B holds yet is fetched by a follower although A answers first
    // that it lacks it.
    let newest = publish_next(dir.path(), &b, p);
    assert_eq!(newest, 6);
    wait_for(|| {
        field_client::list_versions(&session, Duration::from_secs(3))
            .unwrap()
            .iter()
            .any(|l| l.manifests.contains_key(&6))
    });
    let fetched = dir.path().join("follower/field");
    let wanted = FieldRef { version: 6, ..field_ref() };
    field_client::fetch_field(&session, &wanted, &fetched, Duration::from_secs(5)).unwrap();
    let manifest = neural_field::artifact::read_manifest(&fetched).unwrap();
    assert_eq!(manifest.field, wanted);

    // A third store set to slot 1, like A, with its own version 1: a conflict, and
    // neither A nor C changes.
    let c = dir.path().join("store-c");
    cli(&["numbering", "--store", c.to_str().unwrap(), "--slot", "1", "--of", "2"]);
    std::fs::rename(dir.path().join("field-v1"), dir.path().join("field-v1-a")).unwrap();
    let own_v1 = resigned_version(dir.path(), 1);
    let mut manifest = neural_field::artifact::read_manifest(&own_v1).unwrap();
    manifest.created_ns += 1_000;
    neural_field::artifact::write_manifest(&own_v1, &manifest).unwrap();
    field_store::keys::sign_model(&own_v1, &dir.path().join("keys/store-a.key"), "store-a").unwrap();
    cli(&["import", "--store", c.to_str().unwrap(), "--model", own_v1.to_str().unwrap(), "--trusted", p]);
    let before = versions(&a);
    let _server_c = serve(&c, &endpoint);
    wait_for(|| field_client::list_versions(&session, Duration::from_secs(3)).unwrap().len() >= 3);
    let out = mirror_once(&a, p, &endpoint);
    assert!(!out.status.success(), "a conflict fails the pass");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("conflict phantom/airway/v1"), "{stdout}");
    // The pass still pulled B's version 6; A's version 1 is its own.
    let mut expected = before;
    expected.insert(6, versions(&b)[&6].clone());
    assert_eq!(versions(&a), expected, "A's version 1 is unchanged");
}

/// Polls `ready` every 200 ms for at most 10 s.
fn wait_for(mut ready: impl FnMut() -> bool) {
    let deadline = Instant::now() + Duration::from_secs(10);
    while !ready() {
        assert!(Instant::now() < deadline, "timed out waiting");
        std::thread::sleep(Duration::from_millis(200));
    }
}

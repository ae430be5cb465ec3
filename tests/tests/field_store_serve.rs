//! `field-store serve --store DIR` as its own process: it serves what the store holds,
//! and versions imported or activated by the CLI while it runs are announced on
//! `telefield/field/<patient>/<field>/announce` and served (`active` follows the
//! activation); the versions query lists them. Every wait is bounded.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use proto::keys::{self, VersionSelector};
use proto::messages::{FieldAnnouncement, FieldEvent, FieldManifest, FieldRef};
use tests::follower_fixture::{field_ref, resigned_version, signed_field};
use tests::{binary, session_connecting_to, Process, Router};
use zenoh::Wait;

fn cli(args: &[&str]) -> String {
    let out = Command::new(binary("field-store").unwrap()).args(args).output().unwrap();
    assert!(out.status.success(), "field-store {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn get(session: &zenoh::Session, key: zenoh::key_expr::OwnedKeyExpr) -> Vec<u8> {
    let replies = session.get(key).timeout(Duration::from_secs(5)).wait().unwrap();
    let reply = replies.recv_timeout(Duration::from_secs(6)).unwrap().expect("a reply");
    reply.into_result().expect("an ok reply").payload().to_bytes().into_owned()
}

pub(super) fn a_served_store_announces_and_serves_versions_added_and_activated_while_it_runs() {
    let dir = tempfile::tempdir().unwrap();
    signed_field(dir.path());
    let store = dir.path().join("store");
    let (s, public) = (store.to_str().unwrap(), dir.path().join("keys/store-a.pub"));
    let p = public.to_str().unwrap();
    cli(&["import", "--store", s, "--model", dir.path().join("field").to_str().unwrap(), "--trusted", p]);
    cli(&["activate", "--store", s, "--patient", "phantom", "--field", "airway", "--version", "1"]);

    let router = Router::start().unwrap();
    let endpoint = router.endpoint.clone();
    let server = Process::start(
        &binary("field-store").unwrap(),
        &["serve", "--store", s, "--mode", "client", "--connect", &endpoint],
    )
    .unwrap();
    assert!(server.next_line(Duration::from_secs(20)).unwrap().contains("serving  1 field versions"));
    let session = session_connecting_to(&endpoint).unwrap();
    let (tx, announcements) = std::sync::mpsc::channel();
    let _sub = session
        .declare_subscriber(keys::announce("phantom", "airway").unwrap())
        .callback(move |s| {
            let _ = tx.send(proto::decode::<FieldAnnouncement>(&s.payload().to_bytes()).unwrap());
        })
        .wait()
        .unwrap();
    let active = |session: &zenoh::Session| -> FieldManifest {
        serde_json::from_slice(&get(session, keys::manifest("phantom", "airway", VersionSelector::Active).unwrap()))
            .unwrap()
    };
    assert_eq!(active(&session).field.version, 1);

    // Imported while serving: announced as added, and served.
    let v2 = resigned_version(dir.path(), 2);
    cli(&["import", "--store", s, "--model", v2.to_str().unwrap(), "--trusted", p]);
    let added = announcements.recv_timeout(Duration::from_secs(10)).expect("an announcement");
    let field_v2 = FieldRef { version: 2, ..field_ref() };
    assert_eq!((added.field.clone(), added.event), (field_v2.clone(), FieldEvent::Added));
    let bytes = get(&session, keys::manifest("phantom", "airway", VersionSelector::Number(2)).unwrap());
    assert_eq!(
        added.manifest_sha256,
        field_store::store::sha256_hex(&bytes),
        "the announcement names the signed bytes"
    );
    assert_eq!(active(&session).field.version, 1, "added is not active");

    cli(&["activate", "--store", s, "--patient", "phantom", "--field", "airway", "--version", "2", "--by", "dr-who"]);
    let activated = announcements.recv_timeout(Duration::from_secs(10)).expect("an announcement");
    assert_eq!((activated.field, activated.event), (field_v2, FieldEvent::Activated));
    assert_eq!(active(&session).field.version, 2);
    // The follower's own fetch gets the served payloads, chunk by chunk, verified.
    let fetched = dir.path().join("fetched");
    field_client::fetch_field(&session, &FieldRef { version: 2, ..field_ref() }, &fetched, Duration::from_secs(20))
        .unwrap();
    assert_eq!(
        std::fs::read(fetched.join("weights.safetensors")).unwrap(),
        std::fs::read(v2.join("weights.safetensors")).unwrap()
    );
    let listed: serde_json::Value =
        serde_json::from_slice(&get(&session, keys::versions("phantom", "airway").unwrap())).unwrap();
    assert_eq!((&listed["versions"], &listed["active"]), (&serde_json::json!([1, 2]), &serde_json::json!(2)));
    let manifest_sha = |dir: &Path| field_store::store::sha256_hex(&std::fs::read(dir.join("manifest.json")).unwrap());
    assert_eq!(listed["manifests"]["2"], manifest_sha(&v2), "{listed}");
    assert_eq!(listed["manifests"]["1"], manifest_sha(&dir.path().join("field")), "{listed}");
}

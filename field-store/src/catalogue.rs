//! The store's command-line verbs (`import`, `list`, `show`, `activate`, `verify`,
//! `export`): argument blocks and what each prints, readable by a person or, with
//! `--json`, as one JSON document for scripts. The work is in [`crate::store`].

use std::path::PathBuf;

use anyhow::Context;
use proto::messages::FieldRef;
use serde_json::json;

use crate::store::{Published, Store};

/// The store folder, shared by every verb.
#[derive(Debug, Clone, clap::Args)]
pub struct StoreArg {
    /// The store's folder (created on first use).
    #[arg(long)]
    pub store: PathBuf,
    /// Print one JSON document instead of text.
    #[arg(long)]
    pub json: bool,
}

/// One version of one patient's field.
#[derive(Debug, Clone, clap::Args)]
pub struct VersionArg {
    #[arg(long)]
    pub patient: String,
    #[arg(long)]
    pub field: String,
    #[arg(long)]
    pub version: u64,
}

impl VersionArg {
    fn field_ref(&self) -> FieldRef {
        FieldRef { patient_id: self.patient.clone(), field_id: self.field.clone(), version: self.version }
    }
}

/// Public keys a version must be signed by (`NAME.pub`, the key id is NAME).
#[derive(Debug, Clone, clap::Args)]
pub struct TrustArg {
    #[arg(long = "trusted", value_name = "FILE.pub", required = true)]
    pub trusted: Vec<PathBuf>,
}

impl TrustArg {
    pub fn keys(&self) -> anyhow::Result<Vec<proto::signing::TrustedKey>> {
        self.trusted.iter().map(|p| crate::keys::read_public(p)).collect()
    }
}

fn operator() -> String {
    std::env::var("USER").unwrap_or_else(|_| "unknown".into())
}

#[derive(Debug, Clone, clap::Args)]
pub struct ImportArgs {
    #[command(flatten)]
    pub store: StoreArg,
    /// A signed model folder (manifest.json beside its payloads), trained anywhere.
    #[arg(long)]
    pub model: PathBuf,
    #[command(flatten)]
    pub trust: TrustArg,
    /// Who publishes it (recorded); defaults to $USER.
    #[arg(long)]
    pub by: Option<String>,
}

pub fn import(args: &ImportArgs) -> anyhow::Result<()> {
    let store = Store::open(&args.store.store)?;
    let by = args.by.clone().unwrap_or_else(operator);
    let (what, record) = store.publish(&args.model, &args.trust.keys()?, &by)?;
    if args.store.json {
        println!("{}", json!({ "added": what == Published::Added, "version": record }));
    } else {
        let verb = if what == Published::Added { "added" } else { "present" };
        println!("{verb}    {} ({} bytes, signed by {})", record.field, record.payload_bytes, record.signed_by);
    }
    Ok(())
}

#[derive(Debug, Clone, clap::Args)]
pub struct ListArgs {
    #[command(flatten)]
    pub store: StoreArg,
    /// Only this patient's fields.
    #[arg(long)]
    pub patient: Option<String>,
}

pub fn list(args: &ListArgs) -> anyhow::Result<()> {
    let store = Store::open(&args.store.store)?;
    let records = store.list(args.patient.as_deref())?;
    let active = |r: &crate::store::VersionRecord| -> anyhow::Result<bool> {
        Ok(store.active(&r.field.patient_id, &r.field.field_id)? == Some(r.field.version))
    };
    if args.store.json {
        let rows = records
            .iter()
            .map(|r| Ok(json!({ "version": r, "active": active(r)? })))
            .collect::<anyhow::Result<Vec<_>>>()?;
        println!("{}", serde_json::Value::from(rows));
    } else {
        println!("{:<32} {:>12} {:<16} {:<12} active", "field", "bytes", "signed by", "published by");
        for r in &records {
            let mark = if active(r)? { "*" } else { "" };
            println!(
                "{:<32} {:>12} {:<16} {:<12} {mark}",
                r.field.to_string(),
                r.payload_bytes,
                r.signed_by,
                r.published_by
            );
        }
        println!("{} versions", records.len());
    }
    Ok(())
}

#[derive(Debug, Clone, clap::Args)]
pub struct ShowArgs {
    #[command(flatten)]
    pub store: StoreArg,
    #[command(flatten)]
    pub version: VersionArg,
}

pub fn show(args: &ShowArgs) -> anyhow::Result<()> {
    let store = Store::open(&args.store.store)?;
    let field = args.version.field_ref();
    let record = store.version(&field)?.with_context(|| format!("{field} is not in the store"))?;
    let (_, manifest) = store.manifest(&field)?;
    let active = store.active(&field.patient_id, &field.field_id)?;
    let history = store.history(&field.patient_id, &field.field_id)?;
    if args.store.json {
        println!("{}", json!({ "version": record, "manifest": manifest, "active": active, "history": history }));
    } else {
        println!("field        {}", record.field);
        println!("model        {:?}", manifest.model.kind);
        println!("payloads     {} bytes in {} files", record.payload_bytes, manifest.payloads.len());
        println!("manifest     sha256 {}", record.manifest_sha256);
        println!("signed by    {}", record.signed_by);
        println!("published    by {} at {} ns", record.published_by, record.published_ns);
        if let Some(a) = &manifest.accuracy {
            println!("accuracy     mean {:.3} mm, max {:.3} mm", a.distance_mean_m * 1e3, a.distance_max_m * 1e3);
            if let Some(certified) = a.certified_error_m {
                let over = match a.certification {
                    Some(c) => format!(
                        ": the largest error at {} band voxels and {} random points between them (seed {}), a sampled maximum against {}",
                        c.band_voxels,
                        c.off_grid_points,
                        c.seed,
                        match c.method {
                            proto::CertificationMethod::SampledMaximum => "the distance volume",
                            proto::CertificationMethod::SampledMaximumAgainstIsosurface => "the scan's isosurface",
                        }
                    ),
                    None => String::new(),
                };
                println!("certified    {:.3} mm{over}", certified * 1e3);
            }
            if let Some(angle) = a.gradient_angle_p99_deg {
                println!("gradient     angle p99 {angle:.2} deg against the reference's");
            }
        }
        for note in &manifest.scan_notes {
            println!("scan note    {note}");
        }
        println!("active       {}", active.map_or("none".to_owned(), |v| format!("v{v}")));
        for h in history {
            println!("  activated  v{} by {} at {} ns", h.version, h.by, h.at_ns);
        }
    }
    Ok(())
}

#[derive(Debug, Clone, clap::Args)]
pub struct ActivateArgs {
    #[command(flatten)]
    pub store: StoreArg,
    #[command(flatten)]
    pub version: VersionArg,
    /// Who activates it (recorded); defaults to $USER.
    #[arg(long)]
    pub by: Option<String>,
}

pub fn activate(args: &ActivateArgs) -> anyhow::Result<()> {
    let store = Store::open(&args.store.store)?;
    let field = args.version.field_ref();
    let activation = store.activate(&field, &args.by.clone().unwrap_or_else(operator))?;
    if args.store.json {
        println!("{}", json!({ "field": field, "activation": activation }));
    } else {
        let before = activation.previous.map_or("none".to_owned(), |v| format!("v{v}"));
        println!("active   {field} (was {before}), by {}", activation.by);
    }
    Ok(())
}

#[derive(Debug, Clone, clap::Args)]
pub struct VerifyArgs {
    #[command(flatten)]
    pub store: StoreArg,
    #[command(flatten)]
    pub trust: TrustArg,
}

/// Re-checks every version; fails naming each one that does not verify.
pub fn verify(args: &VerifyArgs) -> anyhow::Result<()> {
    let store = Store::open(&args.store.store)?;
    let keys = args.trust.keys()?;
    let mut results = Vec::new();
    for r in store.list(None)? {
        results.push((r.field.clone(), store.verify(&r.field, &keys).err().map(|e| e.to_string())));
    }
    let bad: Vec<_> = results.iter().filter(|(_, e)| e.is_some()).collect();
    if args.store.json {
        let rows: Vec<_> = results.iter().map(|(f, e)| json!({ "field": f, "ok": e.is_none(), "error": e })).collect();
        println!("{}", serde_json::Value::from(rows));
    } else {
        for (f, e) in &results {
            match e {
                None => println!("ok       {f}"),
                Some(e) => println!("FAILED   {f}: {e}"),
            }
        }
    }
    anyhow::ensure!(bad.is_empty(), "{} of {} versions failed verification", bad.len(), results.len());
    Ok(())
}

#[derive(Debug, Clone, clap::Args)]
pub struct ExportArgs {
    #[command(flatten)]
    pub store: StoreArg,
    #[command(flatten)]
    pub version: VersionArg,
    /// The model folder to write.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn export(args: &ExportArgs) -> anyhow::Result<()> {
    let store = Store::open(&args.store.store)?;
    let field = args.version.field_ref();
    store.export(&field, &args.out)?;
    if args.store.json {
        println!("{}", json!({ "field": field, "out": args.out }));
    } else {
        println!("exported {field} to {}", args.out.display());
    }
    Ok(())
}

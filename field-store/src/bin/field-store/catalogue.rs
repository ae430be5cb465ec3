//! The store's and the keys' command-line verbs (`import`, `list`, `show`, `activate`,
//! `verify`, `export`, `numbering`; `keys`, `sign`): argument blocks and what each
//! prints, readable by a person or, with `--json`, as one JSON document for scripts.
//! The work is in `field_store::store` and `field_store::keys`.

use std::path::PathBuf;

use anyhow::Context;
use proto::messages::FieldRef;
use serde_json::json;

use field_store::store::{Published, Store};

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
        Ok(self.trusted.iter().map(|p| field_store::keys::read_public(p)).collect::<Result<_, _>>()?)
    }
}

/// Who runs a command, as the store records it: `$USER`.
pub fn operator() -> String {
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

/// Signing keys in a folder.
#[derive(clap::Subcommand)]
pub enum KeysCommand {
    /// Every key pair in a folder: key id, public key, whether it can still sign.
    List {
        #[arg(long)]
        dir: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// A new key pair NAME.key (owner-only) and NAME.pub.
    Generate {
        #[arg(long)]
        dir: PathBuf,
        #[arg(long)]
        name: String,
    },
    /// A new key pair NEW, and OLD's secret key moved to DIR/retired/ (OLD.pub stays, so
    /// versions it signed still verify; trust NEW.pub at the followers first).
    Rotate {
        #[arg(long)]
        dir: PathBuf,
        #[arg(long)]
        retire: String,
        #[arg(long)]
        name: String,
    },
}

pub fn keys(command: KeysCommand) -> anyhow::Result<()> {
    use field_store::keys;
    match command {
        KeysCommand::List { dir, json } => {
            let listed = keys::list(&dir)?;
            if json {
                println!("{}", serde_json::to_string(&listed)?);
            }
            for k in listed.iter().filter(|_| !json) {
                let state = if k.can_sign {
                    "signs"
                } else if k.retired {
                    "retired"
                } else {
                    "verify only"
                };
                println!("{:<24} {:<12} {}", k.name, state, k.public_key_hex);
            }
        }
        KeysCommand::Generate { dir, name } => {
            let (secret, public) = keys::generate(&dir, &name)?;
            println!("secret   {}", secret.display());
            println!("public   {}", public.display());
        }
        KeysCommand::Rotate { dir, retire, name } => {
            let (secret, public) = keys::rotate(&dir, &retire, &name)?;
            println!("secret   {}", secret.display());
            println!("public   {} (trust it at every follower and store)", public.display());
            println!("retired  {} (its .pub stays, for the versions it signed)", retire);
        }
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct SignArgs {
    /// The model folder (manifest.json beside weights.safetensors).
    #[arg(long)]
    model: PathBuf,
    /// Secret key file written by `keys generate`.
    #[arg(long)]
    key: PathBuf,
    /// Key id to record; defaults to the key file's name without extension.
    #[arg(long)]
    key_id: Option<String>,
}

pub fn sign(args: SignArgs) -> anyhow::Result<()> {
    let key_id = args.key_id.unwrap_or_else(|| field_store::keys::default_key_id(&args.key));
    let manifest = field_store::keys::sign_model(&args.model, &args.key, &key_id)?;
    println!("signed   {} with key `{key_id}`", manifest.field);
    Ok(())
}

#[derive(clap::Args)]
pub struct NumberingArgs {
    #[arg(long)]
    store: PathBuf,
    /// This store's slot (1..=N); with --of, sets the numbering.
    #[arg(long, requires = "of")]
    slot: Option<u64>,
    /// How many stores mirror each other.
    #[arg(long, requires = "slot")]
    of: Option<u64>,
}

pub fn numbering(args: NumberingArgs) -> anyhow::Result<()> {
    let store = Store::open(&args.store)?;
    if let (Some(slot), Some(of)) = (args.slot, args.of) {
        let numbering = field_store::numbering::Numbering::new(slot, of).map_err(anyhow::Error::msg)?;
        store.set_numbering(numbering)?;
    }
    println!("numbering {}", store.numbering()?.describe());
    Ok(())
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
    let active = |r: &field_store::store::VersionRecord| -> anyhow::Result<bool> {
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

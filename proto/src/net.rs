//! The command-line block every Telefield binary shares to join a Zenoh network, and the
//! loading of Zenoh configuration files (JSON5), so every process joins the same way.
//!
//! Precedence: the configuration file (or zenoh's defaults), then the command-line
//! flags, which replace the file's values for the keys they name. Without a file,
//! multicast scouting is off: hospital sites connect to the routers they are told
//! about, never to whatever answers on the local segment.

use std::path::PathBuf;

/// Endpoint metadata of zenoh's mixed-reliability link on `udp/` (append it after `?`):
/// QUIC with one reliable stream and best-effort datagrams. Across the WAN, the
/// best-effort messages (commands, state, feedback: each the newest of its stream) then
/// never wait behind a lost one's resend, as they do on TCP; engage queries, fields and
/// declarations stay reliable. Tuned for setpoints in `vendor/zenoh-link-commons`.
pub const MIXED_RELIABILITY: &str = "rel=1;mixed_rel=1";

/// How this process takes part in the Zenoh network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ZenohMode {
    /// Routes for others; one per site.
    Router,
    /// Talks directly to other peers and routers.
    Peer,
    /// Talks only through the router it connects to (what site processes use).
    Client,
}

impl ZenohMode {
    fn as_str(self) -> &'static str {
        match self {
            ZenohMode::Router => "router",
            ZenohMode::Peer => "peer",
            ZenohMode::Client => "client",
        }
    }
}

/// Shared Zenoh flags; `#[command(flatten)]` it into each binary's arguments.
#[derive(Debug, Clone, Default, PartialEq, clap::Args)]
pub struct ZenohArgs {
    /// Zenoh configuration file (JSON5, zenoh's own format).
    #[arg(long = "zenoh-config", value_name = "FILE", global = true)]
    pub config: Option<PathBuf>,
    /// Endpoint to connect to, e.g. `tcp/127.0.0.1:7447` (repeatable).
    #[arg(long, short = 'e', value_name = "ENDPOINT", global = true)]
    pub connect: Vec<String>,
    /// Endpoint to listen on, e.g. `tcp/0.0.0.0:7447` (repeatable).
    #[arg(long, short = 'l', value_name = "ENDPOINT", global = true)]
    pub listen: Vec<String>,
    /// Zenoh mode; defaults to the file's, or zenoh's default (`peer`).
    #[arg(long, value_enum, global = true)]
    pub mode: Option<ZenohMode>,
    /// Multicast scouting on or off; defaults to the file's, or off without a file.
    #[arg(long, value_name = "BOOL", global = true)]
    pub multicast_scouting: Option<bool>,
}

/// A Zenoh configuration could not be loaded or assembled.
#[derive(Debug, thiserror::Error)]
pub enum ZenohConfigError {
    #[error("cannot read zenoh config {path}: {detail}")]
    File { path: PathBuf, detail: String },
    #[error("bad value for zenoh config key `{key}` ({value}): {detail}")]
    Key { key: &'static str, value: String, detail: String },
}

impl ZenohArgs {
    /// The Zenoh configuration these flags describe.
    pub fn zenoh_config(&self) -> Result<zenoh::Config, ZenohConfigError> {
        let mut config = match &self.config {
            Some(path) => load_zenoh_config(path)?,
            None => {
                let mut config = zenoh::Config::default();
                set(&mut config, "scouting/multicast/enabled", "false".into())?;
                config
            }
        };
        if let Some(mode) = self.mode {
            set(&mut config, "mode", json_string(mode.as_str()))?;
        }
        if !self.connect.is_empty() {
            set(&mut config, "connect/endpoints", json_list(&self.connect))?;
        }
        if !self.listen.is_empty() {
            set(&mut config, "listen/endpoints", json_list(&self.listen))?;
        }
        if let Some(enabled) = self.multicast_scouting {
            set(&mut config, "scouting/multicast/enabled", enabled.to_string())?;
        }
        Ok(config)
    }
}

/// The `[zenoh]` table of a site's TOML config file: the same settings as the shared
/// command-line block, so every site joins the network the same way.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ZenohSection {
    /// A zenoh JSON5 config file, relative to the config file.
    pub config: Option<PathBuf>,
    #[serde(default)]
    pub connect: Vec<String>,
    #[serde(default)]
    pub listen: Vec<String>,
    /// `router`, `peer` or `client`.
    pub mode: Option<String>,
    pub multicast_scouting: Option<bool>,
}

impl ZenohSection {
    /// A site process's table: a client of its site's router at `router`, nothing else.
    pub fn client_of(router: &str) -> Self {
        Self { mode: Some("client".into()), connect: vec![router.into()], ..Default::default() }
    }

    /// Makes a relative `config` file path relative to `base` (the config file's folder).
    pub fn resolve_paths(&mut self, base: &std::path::Path) {
        if let Some(file) = &mut self.config {
            if file.is_relative() {
                *file = base.join(&*file);
            }
        }
    }

    /// What is wrong with `mode` (the only free text), worded to follow the setting's
    /// name in an error: `zenoh.mode` + `= "x" is not router, peer or client`.
    pub fn mode_problem(&self) -> Option<String> {
        match self.mode.as_deref() {
            Some(mode) if !["router", "peer", "client"].contains(&mode) => {
                Some(format!("= {mode:?} is not router, peer or client"))
            }
            _ => None,
        }
    }

    /// The same settings as the shared command-line block holds them.
    pub fn args(&self) -> ZenohArgs {
        let mode = self.mode.as_deref().map(|m| match m {
            "router" => ZenohMode::Router,
            "client" => ZenohMode::Client,
            _ => ZenohMode::Peer,
        });
        ZenohArgs {
            config: self.config.clone(),
            connect: self.connect.clone(),
            listen: self.listen.clone(),
            mode,
            multicast_scouting: self.multicast_scouting,
        }
    }
}

/// Opens a Zenoh session with the configuration `args` describe.
pub fn open_session(args: &ZenohArgs) -> Result<zenoh::Session, SessionError> {
    use zenoh::Wait;
    let config = args.zenoh_config()?;
    zenoh::open(config).wait().map_err(|e| SessionError::Open(e.to_string()))
}

/// A Zenoh session could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error(transparent)]
    Config(#[from] ZenohConfigError),
    #[error("cannot open zenoh session: {0}")]
    Open(String),
}

/// Loads a Zenoh JSON5 configuration file, naming the file in any error.
pub fn load_zenoh_config(path: &std::path::Path) -> Result<zenoh::Config, ZenohConfigError> {
    zenoh::Config::from_file(path).map_err(|e| ZenohConfigError::File { path: path.to_owned(), detail: e.to_string() })
}

fn set(config: &mut zenoh::Config, key: &'static str, value: String) -> Result<(), ZenohConfigError> {
    config.insert_json5(key, &value).map_err(|e| ZenohConfigError::Key { key, value, detail: e.to_string() })
}

fn json_string(s: &str) -> String {
    serde_json::Value::String(s.to_owned()).to_string()
}

fn json_list(items: &[String]) -> String {
    serde_json::Value::from(items.to_vec()).to_string()
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        zenoh: ZenohArgs,
    }

    fn get(config: &zenoh::Config, key: &str) -> String {
        config.get_json(key).unwrap()
    }

    #[test]
    fn flags_become_config_keys() {
        let cli = Cli::parse_from([
            "x",
            "--mode",
            "client",
            "-e",
            "tcp/127.0.0.1:7447",
            "--connect",
            "tcp/[::1]:7448",
            "-l",
            "tcp/127.0.0.1:0",
        ]);
        let config = cli.zenoh.zenoh_config().unwrap();
        assert_eq!(get(&config, "mode"), "\"client\"");
        assert_eq!(get(&config, "connect/endpoints"), r#"["tcp/127.0.0.1:7447","tcp/[::1]:7448"]"#);
        assert_eq!(get(&config, "listen/endpoints"), r#"["tcp/127.0.0.1:0"]"#);
        assert_eq!(get(&config, "scouting/multicast/enabled"), "false");
    }

    #[test]
    fn file_is_loaded_and_flags_override_it() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("site.json5");
        std::fs::write(
            &path,
            "{ // a site router\n mode: 'router', listen: { endpoints: ['tcp/127.0.0.1:7447'] },\n scouting: { multicast: { enabled: true } } }",
        )
        .unwrap();
        let file_only = ZenohArgs { config: Some(path.clone()), ..Default::default() };
        let config = file_only.zenoh_config().unwrap();
        assert_eq!(get(&config, "mode"), "\"router\"");
        assert_eq!(get(&config, "scouting/multicast/enabled"), "true");

        let overridden = ZenohArgs {
            config: Some(path),
            mode: Some(ZenohMode::Peer),
            multicast_scouting: Some(false),
            ..Default::default()
        };
        let config = overridden.zenoh_config().unwrap();
        assert_eq!(get(&config, "mode"), "\"peer\"");
        assert_eq!(get(&config, "scouting/multicast/enabled"), "false");
        assert_eq!(get(&config, "listen/endpoints"), r#"["tcp/127.0.0.1:7447"]"#);
    }

    #[test]
    fn a_missing_or_broken_file_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("missing.json5");
        let err = ZenohArgs { config: Some(missing.clone()), ..Default::default() }.zenoh_config().unwrap_err();
        assert!(err.to_string().contains("missing.json5"), "{err}");

        let broken = dir.path().join("broken.json5");
        std::fs::write(&broken, "{ mode: ").unwrap();
        let err = ZenohArgs { config: Some(broken), ..Default::default() }.zenoh_config().unwrap_err();
        assert!(err.to_string().contains("broken.json5"), "{err}");
    }

    #[test]
    fn a_bad_endpoint_is_refused_with_the_key_named() {
        let args = ZenohArgs { connect: vec!["not an endpoint".into()], ..Default::default() };
        let err = args.zenoh_config().unwrap_err();
        assert!(err.to_string().contains("connect/endpoints"), "{err}");
    }
}

/// A `monitor` subcommand's options: the network it joins (the shared Zenoh block,
/// which only the commands that open a session from flags take) and what it listens to.
#[derive(Debug, Clone, clap::Args)]
pub struct MonitorCommand {
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    #[command(flatten)]
    pub monitor: MonitorArgs,
}

/// How long a diagnostic monitor runs.
#[derive(Debug, Clone, clap::Args)]
pub struct MonitorArgs {
    /// The robot to monitor.
    #[arg(long)]
    pub robot: String,
    /// Stop after this many messages (default: run until interrupted).
    #[arg(long)]
    pub count: Option<u64>,
    /// Stop after this many seconds (default: run until interrupted).
    #[arg(long)]
    pub duration_s: Option<f64>,
}

/// Subscribes to `keys` and writes one JSON line per received payload to `out`, as
/// `describe(index of the key, payload)` renders it, until `args`' limits are reached.
/// The first line names the subscribed keys, so a caller knows when it is listening.
/// Returns how many payloads it printed.
pub fn monitor(
    session: &zenoh::Session,
    keys: &[zenoh::key_expr::OwnedKeyExpr],
    args: &MonitorArgs,
    out: &mut impl std::io::Write,
    describe: impl Fn(usize, &[u8]) -> serde_json::Value,
) -> Result<u64, MonitorError> {
    use std::time::{Duration, Instant};
    use zenoh::Wait;

    let (sender, receiver) = std::sync::mpsc::sync_channel::<(usize, Vec<u8>)>(1024);
    let mut subscribers = Vec::with_capacity(keys.len());
    for (index, key) in keys.iter().enumerate() {
        let sender = sender.clone();
        let subscriber = session
            .declare_subscriber(key)
            .callback(move |sample| {
                // A full queue means the terminal is slower than the stream: drop, the
                // monitor is a diagnostic and must never slow the publisher down.
                let _ = sender.try_send((index, sample.payload().to_bytes().into_owned()));
            })
            .wait()
            .map_err(|e| MonitorError::Subscribe { key: key.to_string(), detail: e.to_string() })?;
        subscribers.push(subscriber);
    }
    let names: Vec<&str> = keys.iter().map(|k| k.as_str()).collect();
    writeln!(out, "{}", serde_json::json!({ "subscribed": names }))?;
    out.flush()?;
    let deadline = args.duration_s.map(|s| Instant::now() + Duration::from_secs_f64(s.max(0.0)));
    let mut printed = 0;
    while args.count.is_none_or(|n| printed < n) {
        let wait = deadline.map_or(Duration::from_secs(3600), |d| d.saturating_duration_since(Instant::now()));
        if wait.is_zero() {
            break;
        }
        let Ok((index, bytes)) = receiver.recv_timeout(wait) else { continue };
        writeln!(out, "{}", describe(index, &bytes))?;
        out.flush()?;
        printed += 1;
    }
    Ok(printed)
}

/// A monitor could not join, subscribe or write its output.
#[derive(Debug, thiserror::Error)]
pub enum MonitorError {
    #[error(transparent)]
    Session(#[from] SessionError),
    #[error(transparent)]
    Key(#[from] crate::keys::KeyError),
    #[error("cannot subscribe to {key}: {detail}")]
    Subscribe { key: String, detail: String },
    #[error("cannot write monitor output: {0}")]
    Output(#[from] std::io::Error),
}

#[cfg(test)]
mod deploy_configs {
    use super::*;

    #[test]
    fn every_shipped_zenoh_config_loads() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/zenoh");
        let mut loaded = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "json5") {
                let args = ZenohArgs { config: Some(path.clone()), ..Default::default() };
                args.zenoh_config().unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                loaded += 1;
            }
        }
        assert!(loaded >= 1, "no configs in {}", dir.display());
    }
}

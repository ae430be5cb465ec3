//! `telefield demo`: the whole system on one machine, as it runs across hospitals.
//!
//! 1. The scan: the built-in head phantom, or `--ct` (NIfTI or a DICOM folder), with air
//!    added in front of the face so the tool can start outside it; the route through
//!    the mouth is found in the scan.
//! 2. The field: `field-store build` turns the scan into a fast field, signs it with a
//!    key made here and publishes it, active, into a store.
//! 3. Three sites, each a Zenoh router (`site-router`) with its processes as clients:
//!    the field store's site (`field-store serve --store`), the operating site
//!    (`follower-site run` with the simulated UR5e, fetching the active field from the
//!    store and verifying it) and the surgeon's site (`leader-site run --device
//!    scripted`). The leader's and the store's routers reach the follower's through the
//!    link emulator (delay, jitter and loss as configured).
//! 4. The scripted operator goes in through the mouth, explores, pushes toward the
//!    walls and comes back: the source method's experiment.
//! 5. The report: from the follower's MCAP recording judged against the scan's exact
//!    distance, the leader's summary and the emulator's counts; `report.json` and a
//!    sagittal picture of the tip's path.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use ct_volume::mask::MaskSettings;
use ct_volume::phantom::{head_phantom, PhantomSettings};
use follower_core::cycle::Registration;
use guidance::Tool;
use link_emulator::{Emulator, LinkProfile, LinkSpec, Transport};
use neural_field::{GridField, WallField};
use proto::net::MIXED_RELIABILITY;
use scripted_operator::{Route, ScriptSettings, ScriptedOperator};

use crate::processes::{check_interrupted, log_of, site_binaries, start_site, stop_on_signals, Site};
use crate::report::{DemoReport, WanSettings};

#[derive(clap::Args, Debug)]
pub struct DemoArgs {
    /// A real scan (.nii / .nii.gz or a DICOM folder) instead of the built-in phantom.
    #[arg(long)]
    pub ct: Option<PathBuf>,
    /// Folder for everything the run makes (scan, store, keys, configs, recordings,
    /// logs, report); created, and emptied first.
    #[arg(long, default_value = "telefield-demo")]
    pub out: PathBuf,
    /// One-way WAN delay between the surgeon's and the operating site, milliseconds.
    #[arg(long, default_value_t = 50.0)]
    pub delay_ms: f64,
    /// Jitter around it, milliseconds (default: a tenth of the delay).
    #[arg(long)]
    pub jitter_ms: Option<f64>,
    /// Share of packets lost on the WAN between the surgeon's and the operating site,
    /// each way (0..0.5).
    #[arg(long, default_value_t = 0.0)]
    pub loss: f64,
    /// Training budget of the field, seconds.
    #[arg(long, default_value_t = 20.0)]
    pub train_s: f64,
    /// Stop training after this many steps instead (a run that does not depend on the
    /// machine's speed; the budget still caps it).
    #[arg(long)]
    pub train_steps: Option<u64>,
    /// Safety distance the follower keeps, millimetres: above the field's error where
    /// the tool goes (a 20 s phantom field errs by up to about 3 mm along the route).
    #[arg(long, default_value_t = 5.0)]
    pub d_safe_mm: f64,
    /// The follower's watchdog, milliseconds (the deploy default is 50; a busy
    /// one-machine run shares two cores among eight processes).
    #[arg(long, default_value_t = 100)]
    pub stale_timeout_ms: u64,
    /// The route by hand, millimetres in the patient frame: start;mouth;pharynx[;push...],
    /// each x,y,z (default: found in the scan; a scan whose mouth is closed needs it).
    #[arg(long)]
    pub route_mm: Option<String>,
    /// Seed of the operator, of training and of the WAN's losses.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// A new scan of the patient arrives this many seconds into the session (issue 33,
    /// item 5): the field store builds, signs, publishes and activates the next
    /// version from it (the same scan, trained with the next seed), the follower
    /// fetches and verifies it and switches at a hold, and the operator, following
    /// newer versions, releases and engages again on it. The report times the chain;
    /// the session counts only if the operator worked on the new version. The
    /// operator's exploration is lengthened to outlast the build.
    #[arg(long)]
    pub new_scan_after_s: Option<f64>,
    /// Serve the follower's live view (Foxglove WebSocket, read only) on this address,
    /// e.g. 127.0.0.1:8765, to watch the session in Foxglove with
    /// `deploy/foxglove/layout.json` or to take a picture of it
    /// (`deploy/foxglove/snapshot-live-view.mjs`). Off by default.
    #[arg(long)]
    pub live_view: Option<std::net::SocketAddr>,
}

const ROBOT: &str = "ur5e-demo";
const PATIENT: &str = "demo-patient";
const TOOL_LENGTH_M: f64 = 0.04;
const TOOL_RADIUS_M: f64 = 0.002;
const TOOL_SAMPLES: usize = 16;
const RATE_HZ: f64 = 500.0;

fn step(n: usize, what: &str) {
    eprintln!("[{n}/6] {what}");
}

/// Runs the demo; the report is printed and written whatever it says.
pub fn run(args: &DemoArgs) -> anyhow::Result<DemoReport> {
    let began = Instant::now();
    check_args(args)?;
    stop_on_signals()?;
    let bin = site_binaries(&["field-store", "follower-site", "leader-site", "site-router"])?;
    if args.out.exists() {
        std::fs::remove_dir_all(&args.out).with_context(|| format!("cannot empty {}", args.out.display()))?;
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    let out = args.out.canonicalize()?;
    let logs = out.join("logs");

    step(1, "the scan, its exact distance and the route through the mouth");
    let scene = Scene::prepare(args, &out)?;
    step(2, "the field: built from the scan, signed and published into the store");
    let field = PublishedField::build(args, &bin, &out, &logs, &scene.scan_path)?;
    step(3, "three sites on their routers, the WAN between them emulated");
    let mut wan = Wan::start(args, &bin, &logs)?;

    step(4, "the field store serves; the follower fetches and verifies the active field");
    let serve = start_site(
        "field-store",
        &bin.join("field-store"),
        &strings(&["serve", "--store", path_str(&field.store)?, "--mode", "client", "--connect", &wan.store_router]),
        &logs,
    )?;
    let start = scene.operator.pose_at(0.0);
    let (registration, q0) = follower_analysis::simulated_session::place_at_start(start.position, start.orientation)
        .map_err(anyhow::Error::msg)?;
    let follower_toml = out.join("follower.toml");
    let follower_settings = follower_config(args, &wan.follower_router, field.version, &registration, q0)?;
    site_common::config::write_toml(&follower_toml, &follower_settings)?;
    let follower = start_site(
        "follower",
        &bin.join("follower-site"),
        &strings(&["run", "--config", path_str(&follower_toml)?]),
        &logs,
    )?;
    wan.sites.push(serve);
    if args.live_view.is_some() {
        // With its view on, the follower's first line says where it serves it.
        let line = follower.next_line(Duration::from_secs(120)).with_context(|| {
            format!("the follower did not say where its live view is; its log is {}", log_of(&follower))
        })?;
        let said: serde_json::Value =
            serde_json::from_str(&line).with_context(|| format!("the follower said {line:?}"))?;
        let url = said["live_view"].as_str().with_context(|| format!("the follower said {line:?}"))?;
        eprintln!("      live view: {url} (Foxglove: open connection, Foxglove WebSocket; layout deploy/foxglove/layout.json)");
    }

    step(5, "the scripted operator: in through the mouth, explore, push toward the walls, out");
    let leader_toml = out.join("leader.toml");
    let leader_settings = leader_config(args, &wan.leader_router, field.version, &scene)?;
    site_common::config::write_toml(&leader_toml, &leader_settings)?;
    let bound_s = scene.operator.duration_s() * 3.0 + 60.0;
    let leader = start_site(
        "leader",
        &bin.join("leader-site"),
        &strings(&[
            "run",
            "--config",
            path_str(&leader_toml)?,
            "--device",
            "scripted",
            "--duration-s",
            &format!("{bound_s:.0}"),
        ]),
        &logs,
    )?;
    let session = Session::drive(args, &bin, &logs, &field, &leader, &follower)?;

    step(6, "the report");
    let follower_lines = follower.stop(Duration::from_secs(10));
    let follower_summary: serde_json::Value = serde_json::from_str(&follower_lines.join("\n"))
        .with_context(|| format!("the follower printed no summary; its log is {}", log_of(&follower)))?;
    let jitter_ms = wan.jitter_ms;
    let links = wan.stop();
    let recording = follower_summary["recording"].as_str().context("the follower made no recording")?;
    let recorded = follower_site::recording::read_recording(
        &std::fs::read(recording).with_context(|| format!("cannot read {recording}"))?,
    )?;
    let mut report = judge(args, &scene, &registration, &recorded.cycles, &out, &session, &follower_summary)?;
    report.field = field.name.clone();
    report.epsilon_m = field.epsilon_m;
    report.epsilon_source = format!("manifest accuracy.certified_error_m of {}", field.name);
    if let Some(rescan) = session.rescan {
        rescan.report(args, &field, &recorded.states, &mut report)?;
    }
    report.wan = WanSettings { delay_ms: args.delay_ms, jitter_ms, loss: args.loss };
    if let Some(l) = links.links.first() {
        report.wan_forward = l.forward.clone();
        report.wan_backward = l.backward.clone();
    }
    report.logs = logs.display().to_string();
    let tool = Tool::stick(TOOL_LENGTH_M, TOOL_RADIUS_M, TOOL_SAMPLES)?;
    let html = crate::figures::write_report_html(
        &out,
        &crate::figures::DemoFigures {
            recorded: &recorded,
            volume: &scene.volume,
            registration: &registration,
            tool: &tool,
            planes_at: scene.route.pharynx,
            report: &report,
            stale_timeout_ms: args.stale_timeout_ms as f64,
        },
    )?;
    report.report_html = html.display().to_string();
    report.duration_s = began.elapsed().as_secs_f64();
    std::fs::write(out.join("report.json"), serde_json::to_string_pretty(&report)? + "\n")?;
    println!("{}", report.table());
    println!("  {:<17} {}", "report", out.join("report.json").display());
    println!("  {:<17} {}", "pictures", report.report_html);
    println!("  {:<17} {:.0} s", "took", report.duration_s);
    Ok(report)
}

/// The options' ranges, and the files they name, before anything starts.
fn check_args(args: &DemoArgs) -> anyhow::Result<()> {
    anyhow::ensure!((0.0..=2000.0).contains(&args.delay_ms), "--delay-ms must be in 0..=2000");
    anyhow::ensure!((0.0..=0.5).contains(&args.loss), "--loss must be in 0..=0.5");
    anyhow::ensure!((2.0..=600.0).contains(&args.train_s), "--train-s must be in 2..=600");
    anyhow::ensure!((1.0..=20.0).contains(&args.d_safe_mm), "--d-safe-mm must be in 1..=20");
    anyhow::ensure!((10..=1000).contains(&args.stale_timeout_ms), "--stale-timeout-ms must be in 10..=1000");
    if let Some(after) = args.new_scan_after_s {
        anyhow::ensure!((1.0..=600.0).contains(&after), "--new-scan-after-s must be in 1..=600");
    }
    if let Some(ct) = &args.ct {
        anyhow::ensure!(ct.exists(), "the scan {} does not exist", ct.display());
    }
    if let Some(text) = &args.route_mm {
        follower_analysis::study::parse_route(text)?;
    }
    Ok(())
}

/// Step 1: the scan as the field is built from it, its exact distance (the judge), and
/// the operator's route through the mouth.
struct Scene {
    scan: ct_volume::CtScan,
    scan_name: String,
    scan_path: PathBuf,
    wall: WallField,
    volume: neural_field::SdfVolume,
    route: Route,
    script: ScriptSettings,
    operator: ScriptedOperator,
    d_safe_m: f64,
}

impl Scene {
    fn prepare(args: &DemoArgs, out: &Path) -> anyhow::Result<Self> {
        let (scan, scan_name, read_report) = match &args.ct {
            Some(path) => {
                let (scan, report) =
                    ct_volume::load_scan(path).with_context(|| format!("cannot read the scan {}", path.display()))?;
                // What reading it did or warned about (a tilt corrected, lossy pixel
                // data): the field below is built from the scan as read, so these hold
                // for it too.
                for note in &report.notes {
                    eprintln!("      note: {note}");
                }
                (scan, path.display().to_string(), Some(report))
            }
            None => (head_phantom(&PhantomSettings::small()), "the built-in head phantom (small)".to_owned(), None),
        };
        let scan = follower_analysis::study::pad_anterior(scan, 0.06)?;
        let scan_path = out.join("scan.nii.gz");
        ct_volume::nifti_io::write_nifti_i16(&scan_path, &scan, "telefield demo scan, HU")?;
        // The field is built from this rewritten scan: its report beside it carries the
        // notes of the scan it came from into the field's manifest.
        if let Some(report) = &read_report {
            let sha = ct_volume::source_sha256(&scan_path)?;
            field_store::model::write_scan_report(&scan_path, &field_store::model::ScanReport::new(report, &sha))?;
        }
        // The truth is the distance of exactly what the field is built from.
        let (scan, _) = ct_volume::load_scan(&scan_path)?;
        let wall = WallField::new(&scan, &MaskSettings::default()).context("the scan's isosurface")?;
        let d_safe_m = args.d_safe_mm * 1e-3;
        // Exact as far as the route's start clearance and the grid's clearance row look;
        // the field store makes its own volume, exact over the training band.
        let volume =
            wall.volume_exact_within(ct_volume::isosurface::ExactBand { air_m: d_safe_m + 0.012, tissue_m: 0.002 })?;
        let route = match &args.route_mm {
            Some(text) => follower_analysis::study::parse_route(text)?,
            None => {
                follower_analysis::route::find_route(&volume, TOOL_LENGTH_M, TOOL_RADIUS_M + 0.002, d_safe_m + 0.008)
                    .context("finding the route through the mouth (or give --route-mm)")?
            }
        };
        let mut script = ScriptSettings { seed: args.seed, ..Default::default() };
        if let Some(after) = args.new_scan_after_s {
            // Still exploring when the new version arrives (a build takes its training
            // budget and about a minute more on a head), and for a while on it.
            script.explore_s += after + args.train_s + 90.0;
        }
        let operator = ScriptedOperator::new(route.clone(), script.clone())?;
        eprintln!(
            "      {} x {} x {} voxels; route in at {:?} mm, {} pushes",
            volume.dims[0],
            volume.dims[1],
            volume.dims[2],
            route.start.map(|v| (v * 1e3).round()),
            route.push_targets.len()
        );
        Ok(Self { scan, scan_name, scan_path, wall, volume, route, script, operator, d_safe_m })
    }
}

/// Step 2: the field `field-store build` made, signed and activated, and S8's epsilon
/// from its manifest.
struct PublishedField {
    store: PathBuf,
    /// The build's command line, which a new scan's build repeats with the next seed.
    build_args: Vec<String>,
    version: u64,
    reference: proto::messages::FieldRef,
    name: String,
    epsilon_m: f64,
}

impl PublishedField {
    fn build(args: &DemoArgs, bin: &Path, out: &Path, logs: &Path, scan_path: &Path) -> anyhow::Result<Self> {
        let keys = out.join("keys");
        field_store::keys::generate(&keys, "demo-store")?;
        let store = out.join("store");
        let mut build_args = strings(&[
            "build",
            "--ct",
            path_str(scan_path)?,
            "--patient",
            PATIENT,
            "--field",
            "airway",
            "--store",
            path_str(&store)?,
            "--key",
            path_str(&keys.join("demo-store.key"))?,
            "--activate",
            "--json",
            "--budget",
            &format!("{}s", args.train_s.round() as u64),
            "--seed",
            &args.seed.to_string(),
        ]);
        if let Some(steps) = args.train_steps {
            build_args.extend(["--max-steps".to_owned(), steps.to_string()]);
        }
        let build = start_site("field-store-build", &bin.join("field-store"), &build_args, logs)?;
        let deadline = Duration::from_secs_f64(args.train_s + 300.0);
        let published = loop {
            let line = build.next_line(deadline)?;
            if line.starts_with('{') {
                break serde_json::from_str::<serde_json::Value>(&line)?;
            }
            eprintln!("      {line}");
        };
        let version = published["version"]["field"]["version"].as_u64().context("the build printed no version")?;
        let reference = proto::messages::FieldRef { patient_id: PATIENT.into(), field_id: "airway".into(), version };
        // S8's epsilon: the certified error in the manifest the follower engages, read
        // back from the store before anything else opens it.
        let epsilon_m = certified_error_m(&store, &reference)?;
        eprintln!("      certified distance error (epsilon) {:.3} mm", epsilon_m * 1e3);
        Ok(Self { store, build_args, version, name: reference.to_string(), reference, epsilon_m })
    }
}

/// The certified distance error in the manifest of `field` in `store`.
fn certified_error_m(store: &Path, field: &proto::messages::FieldRef) -> anyhow::Result<f64> {
    let (_, manifest) = field_store::store::Store::open(store)?.manifest(field)?;
    follower_site::field::certified_error_m(&manifest)
        .with_context(|| format!("the manifest of {field} has no certified error"))
}

/// Step 3: the three sites' routers (`site-router` processes, each told to listen on
/// port 0 and saying where it listens) and the emulated WAN between them.
struct Wan {
    sites: Vec<Site>,
    emulator: Emulator,
    follower_router: String,
    leader_router: String,
    store_router: String,
    jitter_ms: f64,
}

impl Wan {
    fn start(args: &DemoArgs, bin: &Path, logs: &Path) -> anyhow::Result<Self> {
        let mut sites = Vec::new();
        // The surgeon's site reaches the operating site over zenoh's mixed-reliability
        // QUIC link: commands, state and feedback (best effort) go as datagrams, so
        // under loss none waits behind a lost one's resend, as it would on TCP. The
        // field store's large, reliable transfers stay on TCP.
        let udp_listener = format!("udp/127.0.0.1:0?{MIXED_RELIABILITY}");
        let follower =
            start_router(&mut sites, "follower-router", bin, logs, &["tcp/127.0.0.1:0", &udp_listener], None)?;
        let follower_router = endpoint_on(&follower, "tcp")?;
        let follower_port = |protocol| -> anyhow::Result<u16> {
            let endpoint = endpoint_on(&follower, protocol)?;
            site_router::port_of(&endpoint).with_context(|| format!("no port in {endpoint}"))
        };
        let jitter_ms = args.jitter_ms.unwrap_or(args.delay_ms / 10.0);
        let wan = LinkProfile { delay_ms: args.delay_ms, jitter_ms, loss: args.loss, ..Default::default() };
        let store_wan = LinkProfile { delay_ms: 10.0, bandwidth_bps: Some(50e6), ..Default::default() };
        let link = |name: &str, transport: Transport, port: u16, profile: &LinkProfile| LinkSpec {
            name: name.into(),
            transport,
            listen: "127.0.0.1:0".parse().expect("a literal address"),
            upstream: SocketAddr::from(([127, 0, 0, 1], port)),
            forward: profile.clone(),
            backward: profile.clone(),
        };
        let emulator = Emulator::start(
            &[
                link("leader-wan", Transport::Udp, follower_port("udp")?, &wan),
                link("store-wan", Transport::Tcp, follower_port("tcp")?, &store_wan),
            ],
            args.seed,
        )?;
        let across = format!("udp/{}?{MIXED_RELIABILITY}", emulator.listen_addr(0));
        let leader = start_router(&mut sites, "leader-router", bin, logs, &["tcp/127.0.0.1:0"], Some(across))?;
        let across = format!("tcp/{}", emulator.listen_addr(1));
        let store = start_router(&mut sites, "store-router", bin, logs, &["tcp/127.0.0.1:0"], Some(across))?;
        eprintln!(
            "      WAN {} ms ± {jitter_ms} ms, {:.1} % loss between the surgeon's and the operating site",
            args.delay_ms,
            args.loss * 100.0
        );
        Ok(Self {
            sites,
            emulator,
            follower_router,
            leader_router: endpoint_on(&leader, "tcp")?,
            store_router: endpoint_on(&store, "tcp")?,
            jitter_ms,
        })
    }

    /// Stops the WAN and the sites on it; what the links did.
    fn stop(self) -> link_emulator::Report {
        let report = self.emulator.stop();
        for site in &self.sites {
            site.stop(Duration::from_secs(5));
        }
        report
    }
}

/// Starts a `site-router` listening on `listen` and connecting to `connect`, kept in
/// `sites`; where it listens, as bound, from the line it prints once it is up.
fn start_router(
    sites: &mut Vec<Site>,
    name: &str,
    bin: &Path,
    logs: &Path,
    listen: &[&str],
    connect: Option<String>,
) -> anyhow::Result<Vec<String>> {
    let mut argv = Vec::new();
    for endpoint in listen {
        argv.extend(["--listen".to_owned(), (*endpoint).to_owned()]);
    }
    if let Some(c) = connect {
        argv.extend(["--connect".to_owned(), c]);
    }
    let site = start_site(name, &bin.join("site-router"), &argv, logs)?;
    let line = site.next_line(Duration::from_secs(20))?;
    sites.push(site);
    let started: serde_json::Value =
        serde_json::from_str(&line).with_context(|| format!("{name} said {line:?}, not where it listens"))?;
    let listening = started["listening"].as_array().with_context(|| format!("{name} did not say where it listens"))?;
    Ok(listening.iter().filter_map(|e| e.as_str().map(str::to_owned)).collect())
}

/// The first of a router's `listening` endpoints on `protocol`.
fn endpoint_on(listening: &[String], protocol: &str) -> anyhow::Result<String> {
    site_router::endpoint_on(listening, protocol).with_context(|| format!("no {protocol} listener in {listening:?}"))
}

/// Step 5: the session, from the leader's start to its summary, with a new scan's build
/// when one is asked for.
struct Session {
    leader_summary: serde_json::Value,
    rescan: Option<Rescan>,
}

/// A new scan's build: the process, when the scan arrived (wall clock, and the monotonic
/// clock), and how long building, signing and publishing took.
struct Rescan {
    site: Site,
    arrived_ns: u64,
    arrived: Instant,
    published: Option<Duration>,
}

impl Session {
    fn drive(
        args: &DemoArgs,
        bin: &Path,
        logs: &Path,
        field: &PublishedField,
        leader: &Site,
        follower: &Site,
    ) -> anyhow::Result<Self> {
        let began = Instant::now();
        let mut last_progress = Instant::now();
        let mut rescan: Option<Rescan> = None;
        loop {
            if let (Some(after), None) = (args.new_scan_after_s, &rescan) {
                if began.elapsed().as_secs_f64() >= after {
                    eprintln!("      a new scan arrives: building the next version from it");
                    let mut rebuild_args = field.build_args.clone();
                    let at = rebuild_args.iter().position(|a| a == "--seed").expect("the build names its seed") + 1;
                    rebuild_args[at] = (args.seed + 1).to_string();
                    let site = start_site("field-store-rebuild", &bin.join("field-store"), &rebuild_args, logs)?;
                    let (arrived_ns, arrived) = (proto::validate::wall_clock_ns(), Instant::now());
                    rescan = Some(Rescan { site, arrived_ns, arrived, published: None });
                }
            }
            if let Some(rescan @ Rescan { published: None, .. }) = &mut rescan {
                if let Some(status) = rescan.site.try_wait()? {
                    let log = log_of(&rescan.site);
                    anyhow::ensure!(status.success(), "the new scan's build failed ({status}); its log is {log}");
                    let took = rescan.arrived.elapsed();
                    rescan.published = Some(took);
                    eprintln!("      the new version is built, signed and published ({:.1} s)", took.as_secs_f64());
                }
            }
            if let Some(status) = leader.try_wait()? {
                let lines = leader.stop(Duration::from_secs(1));
                let summary = lines.iter().rev().find_map(|l| serde_json::from_str::<serde_json::Value>(l).ok());
                match summary {
                    Some(s) if status.success() && s.get("commands_published").is_some() => {
                        return Ok(Self { leader_summary: s, rescan });
                    }
                    _ => bail!("the leader failed ({status}); its log is {}", log_of(leader)),
                }
            }
            check_interrupted()?;
            if let Some(status) = follower.try_wait()? {
                bail!("the follower stopped ({status}); its log is {}", log_of(follower));
            }
            if last_progress.elapsed() >= Duration::from_secs(2) {
                last_progress = Instant::now();
                let status = leader.last_log();
                eprintln!("      {:>5.1} s  {}", began.elapsed().as_secs_f64(), strip_ansi(&status));
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

impl Rescan {
    /// The new scan's version in `report`: when the follower named it waiting, switched
    /// to it and followed on it, from its own published `states`; S8 holds with the
    /// larger of the two versions' certified errors.
    fn report(
        self,
        args: &DemoArgs,
        field: &PublishedField,
        states: &[proto::messages::FollowerState],
        report: &mut DemoReport,
    ) -> anyhow::Result<()> {
        self.site.stop(Duration::from_secs(5));
        let newer = proto::messages::FieldRef { version: field.version + 1, ..field.reference.clone() };
        let since = |s: &proto::messages::FollowerState| s.stamp_ns.saturating_sub(self.arrived_ns) as f64 * 1e-9;
        let first = |done: &dyn Fn(&proto::messages::FollowerState) -> bool| states.iter().find(|s| done(s)).map(since);
        let on_newer = |s: &proto::messages::FollowerState| s.field.as_ref() == Some(&newer);
        report.new_scan = Some(crate::report::NewScanChain {
            field: newer.to_string(),
            arrived_s: args.new_scan_after_s.unwrap_or_default(),
            published_s: self.published.map(|d| d.as_secs_f64()),
            waiting_s: first(&|s| s.field_waiting.as_ref() == Some(&newer)),
            switched_s: first(&on_newer),
            engaged_s: first(&|s| on_newer(s) && s.mode.is_following()),
        });
        if self.published.is_some() {
            let newer_epsilon_m = certified_error_m(&field.store, &newer)?;
            if newer_epsilon_m > report.epsilon_m {
                report.epsilon_m = newer_epsilon_m;
                report.epsilon_source = format!("manifest accuracy.certified_error_m of {newer}, the larger");
            }
        }
        Ok(())
    }
}

/// Step 6: the session judged from the follower's recorded `cycles` against the scan's
/// wall, the exact distance to its threshold isosurface: what the field was learned
/// from (at the voxels) and certified against (at the voxels and between them), so S8
/// compares like with like; reported through the voxel grid too (the same distances,
/// interpolated between voxels), for comparison; and the tip's path drawn.
fn judge(
    args: &DemoArgs,
    scene: &Scene,
    registration: &Registration,
    cycles: &[follower_site::recording::CycleRecord],
    out: &Path,
    session: &Session,
    follower_summary: &serde_json::Value,
) -> anyhow::Result<DemoReport> {
    let tool = Tool::stick(TOOL_LENGTH_M, TOOL_RADIUS_M, TOOL_SAMPLES)?;
    let stale_timeout_ns = args.stale_timeout_ms * 1_000_000;
    let audit = follower_analysis::audit::audit(cycles, &scene.wall, &tool, registration, stale_timeout_ns);
    let grid = GridField::new(scene.volume.clone());
    let grid_audit = follower_analysis::audit::audit(cycles, &grid, &tool, registration, stale_timeout_ns);
    let png = out.join("trajectory.png");
    follower_analysis::study::write_paths_png(
        &png,
        &scene.scan,
        &scene.volume,
        &[(&audit.tip_path, [40, 210, 80])],
        scene.route.pharynx[0],
    )?;
    let mut report = DemoReport::from_parts(&audit, &session.leader_summary, follower_summary);
    report.min_clearance_grid_m = grid_audit.min_clearance_m;
    report.penetrating_cycles_grid = grid_audit.penetrating_cycles;
    report.scan = scene.scan_name.clone();
    report.d_safe_m = scene.d_safe_m;
    report.trajectory_png = png.display().to_string();
    Ok(report)
}

/// The demo's follower: the shipped `deploy/follower.toml` as data, with what this
/// installation sets changed: a client of `router`, the demo's robot, rate, watchdog,
/// tool and clearance, the registration that puts the route's start at the flange, the
/// active field fetched from the store and signed by the demo's key, the simulated UR5e
/// at `q0`.
fn follower_config(
    args: &DemoArgs,
    router: &str,
    version: u64,
    registration: &Registration,
    q0: follower_core::kinematics::Joints,
) -> anyhow::Result<follower_site::config::FollowerConfig> {
    use follower_site::config::{DriverSection, RegistrationSection, ToolSection};
    let mut config: follower_site::config::FollowerConfig =
        site_common::config::parse_toml(Path::new("deploy/follower.toml"), SHIPPED_FOLLOWER)?;
    config.robot_id = ROBOT.into();
    config.zenoh = proto::net::ZenohSection::client_of(router);
    config.control.rate_hz = RATE_HZ;
    config.control.stale_timeout_ms = args.stale_timeout_ms as f64;
    config.tool = ToolSection { length_m: TOOL_LENGTH_M, radius_m: TOOL_RADIUS_M, samples: TOOL_SAMPLES };
    config.guidance.d_safe_m = args.d_safe_mm * 1e-3;
    let t = registration.translation;
    config.registration = RegistrationSection { translation_m: [t.x, t.y, t.z], rotation_xyzw: [0.0, 0.0, 0.0, 1.0] };
    let field = &mut config.field;
    (field.patient_id, field.field_id, field.version) = (PATIENT.into(), "airway".into(), version);
    field.dir = format!("cache/{PATIENT}-airway-v{version}").into();
    (field.fetch_from_store, field.fetch_timeout_s) = (true, 60.0);
    field.trusted_keys = vec!["keys/demo-store.pub".into()];
    config.driver = DriverSection::Simulated { initial_joints_rad: q0 };
    config.recording.dir = Some("recordings".into());
    config.view.live = args.live_view;
    Ok(config)
}

/// The demo's leader: the shipped `deploy/leader.toml` as data, a client of `router`,
/// its scripted operator on the scene's route (waypoints relative to where the operator
/// starts), one to one, following a newer version when a new scan is asked for.
fn leader_config(
    args: &DemoArgs,
    router: &str,
    version: u64,
    scene: &Scene,
) -> anyhow::Result<leader_site::config::LeaderConfig> {
    let mut config: leader_site::config::LeaderConfig =
        site_common::config::parse_toml(Path::new("deploy/leader.toml"), SHIPPED_LEADER)?;
    config.robot_id = ROBOT.into();
    config.zenoh = proto::net::ZenohSection::client_of(router);
    let field = &mut config.field;
    (field.patient_id, field.field_id, field.version) = (PATIENT.into(), "airway".into(), version);
    field.follow_newer_versions = args.new_scan_after_s.is_some();
    config.device.rate_hz = 500.0;
    let (route, script) = (&scene.route, &scene.script);
    let rel = |p: [f64; 3]| [0, 1, 2].map(|a| p[a] - route.start[a]);
    config.device.scripted = leader_site::config::ScriptedSection {
        seed: args.seed,
        start: [0.0, 0.0, 0.0],
        mouth: rel(route.mouth),
        pharynx: rel(route.pharynx),
        push_targets: route.push_targets.iter().map(|p| rel(*p)).collect(),
        insert_s: script.insert_s,
        explore_s: script.explore_s,
        push_s: script.push_s,
        retract_s: script.retract_s,
        tremor_m: script.tremor_m,
        drift_m: script.drift_m,
    };
    config.device.automatic.lead_in_s = 0.5;
    config.device.automatic.retry_s = 1.0;
    config.teleop.scaling = 1.0;
    config.recording.dir = Some("leader-recordings".into());
    Ok(config)
}

/// The shipped configs the demo's are made from, as they were when this was built.
const SHIPPED_FOLLOWER: &str = include_str!("../../deploy/follower.toml");
const SHIPPED_LEADER: &str = include_str!("../../deploy/leader.toml");

fn strings(args: &[&str]) -> Vec<String> {
    args.iter().map(|s| (*s).to_owned()).collect()
}

fn path_str(path: &Path) -> anyhow::Result<&str> {
    path.to_str().with_context(|| format!("{} is not UTF-8", path.display()))
}

/// A log line without its colour codes.
fn strip_ansi(line: &str) -> String {
    let mut out = String::with_capacity(line.len());
    let mut chars = line.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            for c in chars.by_ref() {
                if c.is_ascii_alphabetic() {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

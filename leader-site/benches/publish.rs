//! Publish jitter and one-way latency of `leader-site run`'s command stream, through a
//! Zenoh router on loopback: the leader (scripted device, 1 kHz) and a receiver are
//! both clients of an in-process router. The receiver stands in for the follower: it
//! subscribes to the commands (one-way latency = arrival minus the command's stamp; the
//! same clock on loopback) and publishes a follower state at 50 Hz, without which the
//! leader has no target to send.
//!
//! `cargo bench --workspace --bench publish` (BENCH_S seconds, default 60).

use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use proto::messages::{CycleTimings, FollowerCounters, FollowerState, HoldReason, LeaderCommand, Mode};
use proto::validate::wall_clock_ns;
use zenoh::Wait;

fn main() -> anyhow::Result<()> {
    let seconds: f64 = std::env::var("BENCH_S").ok().and_then(|s| s.parse().ok()).unwrap_or(60.0);
    let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let router = proto::net::ZenohArgs {
        listen: vec![endpoint.clone()],
        mode: Some(proto::net::ZenohMode::Router),
        ..Default::default()
    };
    let _router = zenoh::open(router.zenoh_config()?).wait().map_err(|e| anyhow::anyhow!("{e}"))?;
    let client = proto::net::ZenohArgs {
        connect: vec![endpoint.clone()],
        mode: Some(proto::net::ZenohMode::Client),
        ..Default::default()
    };
    let follower = zenoh::open(client.zenoh_config()?).wait().map_err(|e| anyhow::anyhow!("{e}"))?;
    let latencies = Arc::new(Mutex::new(Vec::<f64>::with_capacity((seconds * 1100.0) as usize)));
    let sink = latencies.clone();
    let _commands = follower
        .declare_subscriber(proto::keys::command("bench")?)
        .callback(move |sample| {
            let arrived = wall_clock_ns();
            if let Ok(c) = proto::decode::<LeaderCommand>(&sample.payload().to_bytes()) {
                sink.lock().unwrap().push(arrived.saturating_sub(c.stamp_ns) as f64 * 1e-9);
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let state_publisher =
        follower.declare_publisher(proto::keys::state("bench")?).wait().map_err(|e| anyhow::anyhow!("{e}"))?;
    let states_stop = Arc::new(AtomicBool::new(false));
    let stop = states_stop.clone();
    let states = std::thread::spawn(move || {
        let mut seq = 0;
        while !stop.load(std::sync::atomic::Ordering::Relaxed) {
            seq += 1;
            let state = FollowerState {
                robot_id: "bench".into(),
                seq,
                stamp_ns: wall_clock_ns(),
                mode: Mode::Hold { reason: HoldReason::Startup },
                last_applied_seq: None,
                last_applied_session: None,
                commanded: None,
                corrected: None,
                actual: proto::Pose {
                    position: proto::Vector3::new(0.3, -0.3, 0.4),
                    orientation: proto::Quaternion::IDENTITY,
                },
                min_clearance_m: None,
                field: None,
                field_waiting: None,
                field_refused: None,
                timings: CycleTimings::default(),
                counters: FollowerCounters::default(),
            };
            let _ = state_publisher.put(proto::encode(&state).unwrap()).wait();
            std::thread::sleep(Duration::from_millis(20));
        }
    });

    let dir = tempfile::tempdir()?;
    let config = dir.path().join("leader.toml");
    std::fs::write(
        &config,
        format!(
            "robot_id = \"bench\"\n[zenoh]\nmode = \"client\"\nconnect = [\"{endpoint}\"]\n\
             [field]\npatient_id = \"p\"\nfield_id = \"f\"\nversion = 1\n[device]\nrate_hz = 1000\n\
             [display]\nrefresh_hz = 0.2\n"
        ),
    )?;
    let loaded = leader_site::config::LoadedConfig::read(&config)?;
    let device = leader_site::open_device(&leader_site::device::DeviceChoice::Scripted, &loaded)?;
    let began = Instant::now();
    let summary = leader_site::session::run(
        &loaded,
        device,
        Some(Duration::from_secs_f64(seconds)),
        Arc::new(AtomicBool::new(false)),
    )?;
    states_stop.store(true, std::sync::atomic::Ordering::Relaxed);
    states.join().unwrap();
    let mut latency = latencies.lock().unwrap().clone();
    latency.sort_by(f64::total_cmp);
    let q = |v: &[f64], p: f64| v[((v.len() as f64 * p) as usize).min(v.len() - 1)] * 1e6;
    let intervals = summary.publish_intervals.expect("commands were published");
    println!("leader publish, 1 kHz, {:.1} s through a zenoh router on loopback", began.elapsed().as_secs_f64());
    println!(
        "  published {}  errors {}  intervals: median {:.1} us  p99 {:.1} us  max {:.1} us",
        summary.commands_published, summary.publish_errors, intervals.median_us, intervals.p99_us, intervals.max_us
    );
    println!(
        "  received {} ({:.2} % lost)  one-way latency: median {:.1} us  p99 {:.1} us  max {:.1} us",
        latency.len(),
        100.0 * (1.0 - latency.len() as f64 / summary.commands_published as f64),
        q(&latency, 0.5),
        q(&latency, 0.99),
        latency.last().copied().unwrap_or(0.0) * 1e6
    );
    Ok(())
}

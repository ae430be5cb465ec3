//! The emulator's shell: TCP and UDP relays that pass real traffic between two
//! endpoints through a [`Schedule`] per direction. Threads and blocking sockets, not an
//! async runtime: a relay is a few threads per connection, and sleeping until a
//! delivery time is what a thread does well.

use std::collections::BinaryHeap;
use std::io::{ErrorKind, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream, UdpSocket};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::sync::{Arc, Mutex, RwLock};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::profile::{LinkProfile, Partition, ProfileError};
use crate::schedule::{DirectionReport, Fate, Schedule, Transport, TCP_SEGMENT_BYTES};

/// How often blocked threads look at the stop flag.
const POLL: Duration = Duration::from_millis(50);

/// One relayed link: traffic to `listen` goes to `upstream` ("forward") and the replies
/// come back ("backward").
/// Why the emulator did not start: nothing is relayed then.
#[derive(Debug, thiserror::Error)]
pub enum EmulatorError {
    #[error("no [[link]] to relay")]
    NoLinks,
    #[error("link {link}: {source}")]
    Profile { link: String, source: ProfileError },
    #[error("link {link}: cannot listen on {addr}: {source}")]
    Socket { link: String, addr: SocketAddr, source: std::io::Error },
    #[error("cannot start the relay thread {name}: {source}")]
    Thread { name: String, source: std::io::Error },
    #[error("cannot read {}: {source}", path.display())]
    Read { path: std::path::PathBuf, source: std::io::Error },
    /// A config file (or text) that does not parse or validate, named.
    #[error("{file}: {detail}")]
    Config { file: String, detail: String },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkSpec {
    /// A name for logs and the report.
    pub name: String,
    pub transport: Transport,
    /// Where the relay listens (port 0: any free port, see [`Emulator::listen_addr`]).
    pub listen: SocketAddr,
    pub upstream: SocketAddr,
    #[serde(default)]
    pub forward: LinkProfile,
    #[serde(default)]
    pub backward: LinkProfile,
}

impl LinkSpec {
    pub fn validate(&self) -> Result<(), ProfileError> {
        self.forward.validate()?;
        self.backward.validate()
    }
}

/// What one link did, summed over its connections (TCP) or peers (UDP).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct LinkReport {
    pub name: String,
    pub listen: String,
    pub upstream: String,
    pub connections: u64,
    pub upstream_refused: u64,
    pub forward: DirectionReport,
    pub backward: DirectionReport,
}

/// What the emulator did.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Report {
    pub seed: u64,
    pub elapsed_s: f64,
    /// Partitions decided at run time (the profiles' own are in the configuration).
    pub runtime_partitions: Vec<Partition>,
    pub links: Vec<LinkReport>,
}

/// State every thread of the emulator shares.
struct Shared {
    started: Instant,
    stop: AtomicBool,
    partitions: RwLock<Vec<Partition>>,
}

impl Shared {
    fn now(&self) -> Duration {
        self.started.elapsed()
    }

    fn stopped(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }

    fn admit(&self, schedule: &Mutex<Schedule>, bytes: usize) -> Fate {
        let partitions = self.partitions.read().unwrap_or_else(|e| e.into_inner());
        schedule.lock().unwrap_or_else(|e| e.into_inner()).admit(self.now(), bytes, &partitions)
    }

    /// Sleeps until `at` (since start) unless stopped first; false if stopped.
    fn sleep_until(&self, at: Duration) -> bool {
        loop {
            if self.stopped() {
                return false;
            }
            let now = self.now();
            if now >= at {
                return true;
            }
            std::thread::sleep((at - now).min(POLL));
        }
    }
}

/// One connection's schedules, forward and backward, shared with its pump threads.
type SchedulePair = (Arc<Mutex<Schedule>>, Arc<Mutex<Schedule>>);

/// The schedules of one link's connections, for the report.
#[derive(Default)]
struct LinkState {
    connections: AtomicU64,
    upstream_refused: AtomicU64,
    schedules: Mutex<Vec<SchedulePair>>,
}

impl LinkState {
    /// New schedules for connection number `k` of link `link`, seeded apart.
    fn open(&self, spec: &LinkSpec, seed: u64, link: usize) -> SchedulePair {
        let k = self.connections.fetch_add(1, Ordering::Relaxed);
        let derive = |direction: u64| mix(seed ^ mix(link as u64 + 1) ^ mix((k + 1) << 8) ^ mix(direction + 7));
        let pair = (
            Arc::new(Mutex::new(Schedule::new(spec.forward.clone(), spec.transport, derive(0)))),
            Arc::new(Mutex::new(Schedule::new(spec.backward.clone(), spec.transport, derive(1)))),
        );
        self.schedules.lock().unwrap_or_else(|e| e.into_inner()).push(pair.clone());
        pair
    }

    fn report(&self, spec: &LinkSpec, listen: SocketAddr) -> LinkReport {
        let mut report = LinkReport {
            name: spec.name.clone(),
            listen: listen.to_string(),
            upstream: spec.upstream.to_string(),
            connections: self.connections.load(Ordering::Relaxed),
            upstream_refused: self.upstream_refused.load(Ordering::Relaxed),
            ..Default::default()
        };
        for (forward, backward) in self.schedules.lock().unwrap_or_else(|e| e.into_inner()).iter() {
            add(&mut report.forward, forward.lock().unwrap_or_else(|e| e.into_inner()).report());
            add(&mut report.backward, backward.lock().unwrap_or_else(|e| e.into_inner()).report());
        }
        report
    }
}

fn add(total: &mut DirectionReport, one: &DirectionReport) {
    let delivered = total.delivered + one.delivered;
    if delivered > 0 {
        total.delay_mean_ms = (total.delay_mean_ms * total.delivered as f64 + one.delay_mean_ms * one.delivered as f64)
            / delivered as f64;
    }
    total.packets += one.packets;
    total.bytes += one.bytes;
    total.delivered = delivered;
    total.lost += one.lost;
    total.retransmissions += one.retransmissions;
    total.partitioned += one.partitioned;
    total.held_by_partition += one.held_by_partition;
    total.delay_max_ms = total.delay_max_ms.max(one.delay_max_ms);
    if total.timeline.len() < one.timeline.len() {
        total.timeline.resize(one.timeline.len(), Default::default());
    }
    for (sum, second) in total.timeline.iter_mut().zip(&one.timeline) {
        sum.add(second);
    }
}

/// SplitMix64's finaliser: spreads seeds so neighbouring ones give unrelated streams.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

struct RunningLink {
    spec: LinkSpec,
    listen: SocketAddr,
    state: Arc<LinkState>,
}

/// A running emulator: its links relay until [`Emulator::stop`] (or drop).
pub struct Emulator {
    seed: u64,
    shared: Arc<Shared>,
    links: Vec<RunningLink>,
    threads: Arc<Mutex<Vec<JoinHandle<()>>>>,
}

impl Emulator {
    /// Binds every link's listening socket and starts relaying. Profiles are validated
    /// first; a bad one is named and nothing starts.
    pub fn start(specs: &[LinkSpec], seed: u64) -> Result<Self, EmulatorError> {
        for spec in specs {
            spec.validate().map_err(|source| EmulatorError::Profile { link: spec.name.clone(), source })?;
        }
        let shared =
            Arc::new(Shared { started: Instant::now(), stop: AtomicBool::new(false), partitions: RwLock::default() });
        let threads = Arc::new(Mutex::new(Vec::new()));
        let mut emulator = Self { seed, shared, links: Vec::new(), threads };
        for (index, spec) in specs.iter().enumerate() {
            let state = Arc::new(LinkState::default());
            let listen = match spec.transport {
                Transport::Tcp => emulator.start_tcp(spec, index, state.clone())?,
                Transport::Udp => emulator.start_udp(spec, index, state.clone())?,
            };
            tracing::info!(link = %spec.name, %listen, upstream = %spec.upstream, transport = ?spec.transport, "relaying");
            emulator.links.push(RunningLink { spec: spec.clone(), listen, state });
        }
        Ok(emulator)
    }

    /// Where link `index` listens (the bound port when the spec said 0).
    pub fn listen_addr(&self, index: usize) -> SocketAddr {
        self.links[index].listen
    }

    /// Cuts every link, both ways, from `after` from now for `duration`.
    pub fn partition(&self, after: Duration, duration: Duration) -> Partition {
        let cut = Partition { start_s: (self.shared.now() + after).as_secs_f64(), duration_s: duration.as_secs_f64() };
        self.shared.partitions.write().unwrap_or_else(|e| e.into_inner()).push(cut);
        tracing::info!(start_s = cut.start_s, duration_s = cut.duration_s, "partition scheduled");
        cut
    }

    /// Time since the emulator started (the clock partitions are counted on).
    pub fn elapsed(&self) -> Duration {
        self.shared.now()
    }

    pub fn report(&self) -> Report {
        Report {
            seed: self.seed,
            elapsed_s: self.shared.now().as_secs_f64(),
            runtime_partitions: self.shared.partitions.read().unwrap_or_else(|e| e.into_inner()).clone(),
            links: self.links.iter().map(|l| l.state.report(&l.spec, l.listen)).collect(),
        }
    }

    /// Stops relaying (open connections are closed) and reports.
    pub fn stop(self) -> Report {
        let report = self.report();
        drop(self);
        report
    }

    fn spawn(&self, name: &str, body: impl FnOnce() + Send + 'static) -> Result<(), EmulatorError> {
        let handle = std::thread::Builder::new()
            .name(name.into())
            .spawn(body)
            .map_err(|source| EmulatorError::Thread { name: name.into(), source })?;
        self.threads.lock().unwrap_or_else(|e| e.into_inner()).push(handle);
        Ok(())
    }

    fn start_tcp(&self, spec: &LinkSpec, index: usize, state: Arc<LinkState>) -> Result<SocketAddr, EmulatorError> {
        let socket_error = |source| EmulatorError::Socket { link: spec.name.clone(), addr: spec.listen, source };
        let listener = TcpListener::bind(spec.listen).map_err(socket_error)?;
        listener.set_nonblocking(true).map_err(socket_error)?;
        let listen = listener.local_addr().map_err(socket_error)?;
        let (shared, spec, seed, threads) = (self.shared.clone(), spec.clone(), self.seed, self.threads.clone());
        self.spawn(&format!("tcp-accept-{index}"), move || {
            while !shared.stopped() {
                let (client, peer) = match listener.accept() {
                    Ok(accepted) => accepted,
                    Err(e) if e.kind() == ErrorKind::WouldBlock => {
                        std::thread::sleep(Duration::from_millis(5));
                        continue;
                    }
                    Err(e) => {
                        tracing::warn!(link = %spec.name, "accept failed: {e}");
                        std::thread::sleep(POLL);
                        continue;
                    }
                };
                let upstream = match TcpStream::connect_timeout(&spec.upstream, Duration::from_secs(2)) {
                    Ok(s) => s,
                    Err(e) => {
                        state.upstream_refused.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!(link = %spec.name, %peer, upstream = %spec.upstream, "upstream refused: {e}");
                        continue;
                    }
                };
                let (forward, backward) = state.open(&spec, seed, index);
                tracing::debug!(link = %spec.name, %peer, "connection relayed");
                let _ = client.set_nonblocking(false);
                let _ = client.set_nodelay(true);
                let _ = upstream.set_nodelay(true);
                for (from, to, schedule, way) in [
                    (client.try_clone(), upstream.try_clone(), forward, "fwd"),
                    (upstream.try_clone(), client.try_clone(), backward, "back"),
                ] {
                    let (Ok(from), Ok(to)) = (from, to) else { continue };
                    let (shared, threads_for) = (shared.clone(), threads.clone());
                    let (tx, rx) = mpsc::channel();
                    let reader_shared = shared.clone();
                    let spawned = [
                        std::thread::Builder::new()
                            .name(format!("tcp-{way}-read"))
                            .spawn(move || tcp_read(&reader_shared, from, &schedule, &tx)),
                        std::thread::Builder::new()
                            .name(format!("tcp-{way}-write"))
                            .spawn(move || tcp_write(&shared, to, &rx)),
                    ];
                    let mut list = threads_for.lock().unwrap_or_else(|e| e.into_inner());
                    list.retain(|h| !h.is_finished());
                    list.extend(spawned.into_iter().flatten());
                }
            }
        })?;
        Ok(listen)
    }

    fn start_udp(&self, spec: &LinkSpec, index: usize, state: Arc<LinkState>) -> Result<SocketAddr, EmulatorError> {
        let socket_error = |source| EmulatorError::Socket { link: spec.name.clone(), addr: spec.listen, source };
        let socket = UdpSocket::bind(spec.listen).map_err(socket_error)?;
        socket.set_read_timeout(Some(POLL)).map_err(socket_error)?;
        let listen = socket.local_addr().map_err(socket_error)?;
        let socket = Arc::new(socket);
        let (deliver_tx, deliver_rx) = mpsc::channel::<Delivery>();
        let shared = self.shared.clone();
        self.spawn(&format!("udp-deliver-{index}"), move || udp_deliver(&shared, &deliver_rx))?;
        let (shared, spec, seed, threads) = (self.shared.clone(), spec.clone(), self.seed, self.threads.clone());
        self.spawn(&format!("udp-forward-{index}"), move || {
            let mut peers: Vec<(SocketAddr, Arc<UdpSocket>, Arc<Mutex<Schedule>>)> = Vec::new();
            let mut buf = vec![0u8; 65_536];
            while !shared.stopped() {
                let (n, peer) = match socket.recv_from(&mut buf) {
                    Ok(got) => got,
                    Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => continue,
                    Err(e) => {
                        tracing::warn!(link = %spec.name, "receive failed: {e}");
                        continue;
                    }
                };
                let known = peers.iter().position(|(addr, ..)| *addr == peer);
                let index_of_peer = match known {
                    Some(i) => i,
                    None => {
                        // One upstream socket per peer, as a NAT would, so replies find their way back.
                        let any: SocketAddr =
                            if spec.upstream.is_ipv6() { "[::]:0".parse() } else { "0.0.0.0:0".parse() }
                                .expect("literal addresses parse");
                        let Ok(up) = UdpSocket::bind(any).and_then(|s| s.connect(spec.upstream).map(|_| s)) else {
                            state.upstream_refused.fetch_add(1, Ordering::Relaxed);
                            continue;
                        };
                        let _ = up.set_read_timeout(Some(POLL));
                        let up = Arc::new(up);
                        let (forward, backward) = state.open(&spec, seed, index);
                        let (shared, up_reader, listen_socket, tx) =
                            (shared.clone(), up.clone(), socket.clone(), deliver_tx.clone());
                        if let Ok(handle) = std::thread::Builder::new().name("udp-back".into()).spawn(move || {
                            let mut buf = vec![0u8; 65_536];
                            while !shared.stopped() {
                                match up_reader.recv(&mut buf) {
                                    Ok(n) => {
                                        if let Fate::Deliver(at) = shared.admit(&backward, n) {
                                            let to = Target::Peer(listen_socket.clone(), peer);
                                            let _ = tx.send(Delivery { at, data: buf[..n].to_vec(), to });
                                        }
                                    }
                                    Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {}
                                    Err(_) => std::thread::sleep(POLL),
                                }
                            }
                        }) {
                            threads.lock().unwrap_or_else(|e| e.into_inner()).push(handle);
                        }
                        peers.push((peer, up, forward));
                        peers.len() - 1
                    }
                };
                let (_, up, forward) = &peers[index_of_peer];
                if let Fate::Deliver(at) = shared.admit(forward, n) {
                    let _ = deliver_tx.send(Delivery { at, data: buf[..n].to_vec(), to: Target::Upstream(up.clone()) });
                }
            }
        })?;
        Ok(listen)
    }
}

impl Drop for Emulator {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        let threads = std::mem::take(&mut *self.threads.lock().unwrap_or_else(|e| e.into_inner()));
        for handle in threads {
            let _ = handle.join();
        }
    }
}

/// Bytes of a TCP stream and when they may go out; `None` closes the far side.
type Chunk = Option<(Duration, Vec<u8>)>;

fn tcp_read(shared: &Shared, mut from: TcpStream, schedule: &Mutex<Schedule>, tx: &Sender<Chunk>) {
    let _ = from.set_read_timeout(Some(POLL));
    let mut buf = vec![0u8; 65_536];
    while !shared.stopped() {
        match from.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => {
                for segment in buf[..n].chunks(TCP_SEGMENT_BYTES) {
                    // TCP never drops: every fate is a delivery time.
                    if let Fate::Deliver(at) = shared.admit(schedule, segment.len()) {
                        if tx.send(Some((at, segment.to_vec()))).is_err() {
                            return;
                        }
                    }
                }
            }
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted) => {}
            Err(_) => break,
        }
    }
    let _ = tx.send(None);
}

fn tcp_write(shared: &Shared, mut to: TcpStream, rx: &Receiver<Chunk>) {
    loop {
        match rx.recv_timeout(POLL) {
            Ok(Some((at, data))) => {
                if !shared.sleep_until(at) || to.write_all(&data).is_err() {
                    break;
                }
            }
            Ok(None) => {
                // The sender closed: pass the close on once everything before it is out.
                let _ = to.shutdown(Shutdown::Write);
                return;
            }
            Err(RecvTimeoutError::Timeout) if !shared.stopped() => {}
            Err(_) => break,
        }
    }
    let _ = to.shutdown(Shutdown::Both);
}

enum Target {
    Upstream(Arc<UdpSocket>),
    Peer(Arc<UdpSocket>, SocketAddr),
}

struct Delivery {
    at: Duration,
    data: Vec<u8>,
    to: Target,
}

/// Heap order: the earliest delivery first.
struct Due(Duration, u64, Delivery);

impl PartialEq for Due {
    fn eq(&self, other: &Self) -> bool {
        (self.0, self.1) == (other.0, other.1)
    }
}
impl Eq for Due {}
impl PartialOrd for Due {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Due {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        (other.0, other.1).cmp(&(self.0, self.1))
    }
}

/// Sends UDP datagrams at their delivery times, in time order (jitter may reorder them).
fn udp_deliver(shared: &Shared, rx: &Receiver<Delivery>) {
    let mut heap = BinaryHeap::new();
    let mut count = 0u64;
    while !shared.stopped() {
        let wait = heap.peek().map_or(POLL, |Due(at, ..)| at.saturating_sub(shared.now()).min(POLL));
        match rx.recv_timeout(wait) {
            Ok(d) => {
                count += 1;
                heap.push(Due(d.at, count, d));
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) if heap.is_empty() => return,
            Err(RecvTimeoutError::Disconnected) => std::thread::sleep(wait),
        }
        let now = shared.now();
        while heap.peek().is_some_and(|Due(at, ..)| *at <= now) {
            let Some(Due(_, _, d)) = heap.pop() else { break };
            let _ = match &d.to {
                Target::Upstream(socket) => socket.send(&d.data),
                Target::Peer(socket, addr) => socket.send_to(&d.data, addr),
            };
        }
    }
}

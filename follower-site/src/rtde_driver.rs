//! The real UR5e over RTDE (TCP 30004, protocol version 2), as a [`RobotDriver`].
//!
//! An I/O thread owns the socket: it negotiates the version, reads the controller
//! version, greets the controller's log through the text-message channel, sets up the
//! output recipe (joints, TCP pose, robot and safety mode, runtime state, the program's
//! heartbeat echo) at 500 Hz and the input recipe in registers 24.. (see
//! [`crate::sim_ur5e`] for the register protocol `deploy/telefield.urscript` reads),
//! starts, and then forwards each state to the control thread and the newest setpoint
//! back. When the link drops it reconnects and sends the recipes again.
//!
//! The control thread never touches the socket: state and setpoints cross through
//! one-slot lock-free queues. A state older than the state timeout (default
//! [`DEFAULT_STATE_TIMEOUT`]), or a robot that is not running in normal safety mode, is
//! an error the control loop turns into a fault.

use std::io::{ErrorKind, Read, Write};
use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crossbeam_queue::ArrayQueue;

use crate::control_loop::RobotDriver;
use crate::kinematics::Joints;
use crate::rtde::{self, DataType, Direction, Package, Value};

/// The newest state may be this old before the driver reports the link lost (25
/// missed packages at 500 Hz; the controller program's own watchdog stops the arm after
/// 20 ms without setpoints whatever this side does).
pub const DEFAULT_STATE_TIMEOUT: Duration = Duration::from_millis(50);
const OUTPUTS: [&str; 8] = [
    "timestamp",
    "actual_q",
    "actual_TCP_pose",
    "robot_mode",
    "safety_mode",
    "runtime_state",
    "output_int_register_24",
    "output_int_register_25",
];
const INPUTS: [&str; 8] = [
    "input_int_register_24",
    "input_int_register_25",
    "input_double_register_24",
    "input_double_register_25",
    "input_double_register_26",
    "input_double_register_27",
    "input_double_register_28",
    "input_double_register_29",
];
const ROBOT_MODE_RUNNING: i32 = 7;
const SAFETY_MODE_NORMAL: i32 = 1;

/// One state the controller streamed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotState {
    pub received: Instant,
    pub controller_time_s: f64,
    pub q: Joints,
    /// `[x, y, z, rx, ry, rz]`, metres and rotation vector, in `base`.
    pub tcp_pose: [f64; 6],
    pub robot_mode: i32,
    pub safety_mode: i32,
    pub runtime_state: u32,
    /// The last heartbeat the controller program saw, and whether its watchdog holds.
    pub heartbeat_seen: i32,
    pub program_watchdog: bool,
}

#[derive(Debug, Clone, Copy)]
struct Setpoint {
    heartbeat: i32,
    follow: bool,
    qd: Joints,
}

/// The driver the control thread holds.
pub struct RtdeDriver {
    states: Arc<ArrayQueue<RobotState>>,
    setpoints: Arc<ArrayQueue<Setpoint>>,
    stop: Arc<AtomicBool>,
    /// Connections made so far (1 after the first, more after reconnections).
    pub connections: Arc<AtomicU64>,
    last: Option<RobotState>,
    heartbeat: i32,
    state_timeout: Duration,
    io: Option<std::thread::JoinHandle<()>>,
}

impl RtdeDriver {
    /// Starts the I/O thread for the controller at `address` and waits up to `timeout`
    /// for the first state.
    pub fn connect(address: &str, timeout: Duration, state_timeout: Duration) -> anyhow::Result<Self> {
        let addr: SocketAddr = address
            .to_socket_addrs()
            .map_err(|e| anyhow::anyhow!("RTDE address {address}: {e}"))?
            .next()
            .ok_or_else(|| anyhow::anyhow!("RTDE address {address} resolves to nothing"))?;
        let states = Arc::new(ArrayQueue::new(1));
        let setpoints = Arc::new(ArrayQueue::new(1));
        let stop = Arc::new(AtomicBool::new(false));
        let connections = Arc::new(AtomicU64::new(0));
        let io = {
            let (states, setpoints, stop, connections) =
                (states.clone(), setpoints.clone(), stop.clone(), connections.clone());
            std::thread::Builder::new()
                .name("rtde-io".into())
                .spawn(move || io_loop(addr, &states, &setpoints, &stop, &connections))?
        };
        let mut driver =
            Self { states, setpoints, stop, connections, last: None, heartbeat: 0, state_timeout, io: Some(io) };
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            if let Some(s) = driver.states.pop() {
                driver.last = Some(s);
                return Ok(driver);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        anyhow::bail!("no state from the RTDE controller at {address} within {timeout:?}")
    }

    /// The newest state received.
    pub fn state(&mut self) -> Option<RobotState> {
        if let Some(s) = self.states.pop() {
            self.last = Some(s);
        }
        self.last
    }
}

impl Drop for RtdeDriver {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(io) = self.io.take() {
            let _ = io.join();
        }
    }
}

impl RobotDriver for RtdeDriver {
    fn joints(&mut self) -> Result<Joints, String> {
        let s = self.state().ok_or("no state from the controller yet")?;
        let age = s.received.elapsed();
        if age > self.state_timeout {
            return Err(format!("no state from the controller for {} ms", age.as_millis()));
        }
        if s.robot_mode != ROBOT_MODE_RUNNING || s.safety_mode != SAFETY_MODE_NORMAL {
            return Err(format!(
                "robot mode {} and safety mode {} (needs running, normal)",
                s.robot_mode, s.safety_mode
            ));
        }
        Ok(s.q)
    }

    fn command(&mut self, qdot: &Joints, _period_s: f64) -> Result<(), String> {
        self.heartbeat = self.heartbeat.wrapping_add(1);
        let follow = qdot.iter().any(|v| *v != 0.0);
        let _ = self.setpoints.force_push(Setpoint { heartbeat: self.heartbeat, follow, qd: *qdot });
        Ok(())
    }
}

fn invalid(detail: impl std::fmt::Display) -> std::io::Error {
    std::io::Error::new(ErrorKind::InvalidData, detail.to_string())
}

/// Reads one whole package, waiting at most the socket's read timeout for its start.
fn read_package(stream: &mut TcpStream) -> std::io::Result<Vec<u8>> {
    let mut header = [0u8; 3];
    stream.read_exact(&mut header)?;
    let size = rtde::package_size([header[0], header[1]]).map_err(invalid)?;
    let mut bytes = vec![0u8; size];
    bytes[..3].copy_from_slice(&header);
    stream.read_exact(&mut bytes[3..])?;
    Ok(bytes)
}

/// Sends `request` and returns the first reply that is not a text message.
fn exchange(stream: &mut TcpStream, request: &Package) -> std::io::Result<Package> {
    stream.write_all(&request.encode())?;
    loop {
        match Package::decode(&read_package(stream)?, Direction::FromController).map_err(invalid)? {
            Package::TextMessage { message, source, level } => {
                tracing::info!(%source, level, "controller says: {message}");
            }
            reply => return Ok(reply),
        }
    }
}

/// The handshake and recipes; returns the output and input recipes.
fn set_up(stream: &mut TcpStream) -> std::io::Result<(u8, Vec<DataType>, u8, Vec<DataType>)> {
    match exchange(stream, &Package::RequestProtocolVersion { version: rtde::PROTOCOL_VERSION })? {
        Package::ProtocolVersionAccepted { accepted: true } => {}
        other => return Err(invalid(format!("protocol version 2 refused: {other:?}"))),
    }
    if let Package::UrControlVersion { major, minor, bugfix, build } = exchange(stream, &Package::GetUrControlVersion)?
    {
        tracing::info!("controller software {major}.{minor}.{bugfix}.{build}");
    }
    let hello =
        Package::TextMessage { message: "telefield follower connected".into(), source: "telefield".into(), level: 1 };
    stream.write_all(&hello.encode())?;
    let recipe = |reply: Package, what: &str| -> std::io::Result<(u8, Vec<DataType>)> {
        match reply {
            Package::SetupReply { recipe_id, types } if recipe_id != 0 => {
                let types = types.iter().map(|t| DataType::parse(t)).collect::<Result<Vec<_>, _>>().map_err(invalid)?;
                Ok((recipe_id, types))
            }
            Package::SetupReply { types, .. } => Err(invalid(format!("{what} recipe refused: {}", types.join(",")))),
            other => Err(invalid(format!("unexpected reply to the {what} setup: {other:?}"))),
        }
    };
    let outputs = OUTPUTS.iter().map(|s| s.to_string()).collect();
    let (out_id, out_types) =
        recipe(exchange(stream, &Package::SetupOutputs { frequency_hz: 500.0, variables: outputs })?, "output")?;
    let inputs = INPUTS.iter().map(|s| s.to_string()).collect();
    let (in_id, in_types) = recipe(exchange(stream, &Package::SetupInputs { variables: inputs })?, "input")?;
    match exchange(stream, &Package::Start)? {
        Package::Accepted { accepted: true } => Ok((out_id, out_types, in_id, in_types)),
        other => Err(invalid(format!("start refused: {other:?}"))),
    }
}

fn state_from(values: &[Value]) -> Option<RobotState> {
    let double = |v: &Value| if let Value::Double(x) = v { Some(*x) } else { None };
    let six = |v: &Value| if let Value::Vector6d(x) = v { Some(*x) } else { None };
    let int = |v: &Value| if let Value::Int32(x) = v { Some(*x) } else { None };
    Some(RobotState {
        received: Instant::now(),
        controller_time_s: double(values.first()?)?,
        q: six(values.get(1)?)?,
        tcp_pose: six(values.get(2)?)?,
        robot_mode: int(values.get(3)?)?,
        safety_mode: int(values.get(4)?)?,
        runtime_state: if let Value::Uint32(x) = values.get(5)? { *x } else { return None },
        heartbeat_seen: int(values.get(6)?)?,
        program_watchdog: int(values.get(7)?)? != 0,
    })
}

fn session(
    stream: &mut TcpStream,
    states: &ArrayQueue<RobotState>,
    setpoints: &ArrayQueue<Setpoint>,
    stop: &AtomicBool,
) -> std::io::Result<()> {
    stream.set_nodelay(true)?;
    stream.set_read_timeout(Some(Duration::from_secs(1)))?;
    let (out_id, out_types, in_id, in_types) = set_up(stream)?;
    let mut values = Vec::new();
    let mut payload = Vec::new();
    while !stop.load(Ordering::Relaxed) {
        let bytes = read_package(stream)?;
        match Package::decode(&bytes, Direction::FromController).map_err(invalid)? {
            Package::Data { recipe_id, payload: data } if recipe_id == out_id => {
                rtde::decode_values(&out_types, &data, &mut values).map_err(invalid)?;
                let state = state_from(&values).ok_or_else(|| invalid("output recipe types changed"))?;
                let _ = states.force_push(state);
            }
            Package::TextMessage { message, source, level } => {
                tracing::info!(%source, level, "controller says: {message}");
            }
            other => tracing::warn!(?other, "unexpected RTDE package"),
        }
        if let Some(s) = setpoints.pop() {
            let mut v = vec![Value::Int32(s.heartbeat), Value::Int32(s.follow as i32)];
            v.extend(s.qd.iter().map(|x| Value::Double(*x)));
            payload.clear();
            rtde::encode_values(&in_types, &v, &mut payload).map_err(invalid)?;
            stream.write_all(&Package::Data { recipe_id: in_id, payload: payload.clone() }.encode())?;
        }
    }
    let _ = stream.write_all(&Package::Pause.encode());
    Ok(())
}

fn io_loop(
    addr: SocketAddr,
    states: &ArrayQueue<RobotState>,
    setpoints: &ArrayQueue<Setpoint>,
    stop: &AtomicBool,
    connections: &AtomicU64,
) {
    let mut backoff = Duration::from_millis(50);
    while !stop.load(Ordering::Relaxed) {
        match TcpStream::connect_timeout(&addr, Duration::from_secs(1)) {
            Ok(mut stream) => {
                connections.fetch_add(1, Ordering::Relaxed);
                tracing::info!(%addr, "RTDE connected");
                backoff = Duration::from_millis(50);
                if let Err(e) = session(&mut stream, states, setpoints, stop) {
                    tracing::warn!(%addr, error = %e, "RTDE link lost; reconnecting");
                }
            }
            Err(e) => tracing::warn!(%addr, error = %e, "RTDE connect failed"),
        }
        std::thread::sleep(backoff);
        backoff = (backoff * 2).min(Duration::from_secs(1));
    }
}

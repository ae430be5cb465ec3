//! The real UR5e over RTDE (TCP 30004, protocol version 2), as a [`RobotDriver`].
//!
//! An I/O thread owns the socket: it negotiates the version, reads the controller
//! version, greets the controller's log through the text-message channel, sets up the
//! output recipe (joints, TCP pose, robot and safety mode, runtime state, the program's
//! heartbeat echo) at 500 Hz and the input recipe in registers 24.. (see
//! [`crate::simulator`] for the register protocol `deploy/telefield.urscript` reads),
//! starts, and then forwards each state to the control thread and the newest setpoint
//! back. When the link drops it reconnects and sends the recipes again.
//!
//! The control thread never touches the socket: state and setpoints cross through
//! one-slot lock-free queues. Every cycle the newest state is checked, and each way a
//! real controller stops being drivable is its own [`DriverError`], which the core turns
//! into a fault with that reason: a state older than the state timeout (default
//! [`DEFAULT_STATE_TIMEOUT`], the RTDE link lost), a protective or emergency stop or any
//! other safety mode than normal, a robot not running, a program not playing, a program
//! that has not echoed a setpoint's heartbeat for three control periods beyond the two
//! controller steps a running one takes (stopped or stuck, whatever the runtime state
//! says; measured in the controller's own time, so neither side's scheduling counts),
//! and a speed slider below 100 %.
//!
//! The output recipe streams at the control rate, and a rate the controller cannot give
//! (above [`MAX_RTDE_RATE_HZ`], the e-Series' 500 Hz) is refused at connect.

use std::io::{ErrorKind, Read, Write};
use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crossbeam_queue::ArrayQueue;
use follower_core::driver::{DriverError, RobotDriver};
use follower_core::kinematics::Joints;

use crate::rtde::{self, DataType, Direction, Package, Value};
use crate::rtde_vars::{
    ROBOT_MODE_RUNNING, RUNTIME_PLAYING, SAFETY_MODE_NORMAL, SAFETY_MODE_PROTECTIVE_STOP,
    SAFETY_MODE_ROBOT_EMERGENCY_STOP, SAFETY_MODE_SYSTEM_EMERGENCY_STOP,
};

/// The newest state may be this old before the driver reports the link lost (25
/// missed packages at 500 Hz; the controller program's own watchdog stops the arm after
/// 20 ms without setpoints whatever this side does).
pub const DEFAULT_STATE_TIMEOUT: Duration = Duration::from_millis(50);
/// How long, in the controller's time, a running program takes to echo a setpoint's
/// heartbeat at most: it reads it at its next 2 ms step and the state after that
/// carries the echo.
pub const ECHO_LATENCY_S: f64 = 0.004;
/// The fastest an e-Series controller streams RTDE outputs.
pub const MAX_RTDE_RATE_HZ: f64 = 500.0;
const OUTPUTS: [&str; 9] = [
    "timestamp",
    "actual_q",
    "actual_TCP_pose",
    "robot_mode",
    "safety_mode",
    "runtime_state",
    "output_int_register_24",
    "output_int_register_25",
    "speed_scaling",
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
    /// The speed slider, 0 to 1.
    pub speed_scaling: f64,
    /// Controller time since the oldest heartbeat the program has not echoed was sent,
    /// seconds; 0 while it has echoed every one.
    pub echo_wait_s: f64,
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
    /// The control period: the heartbeat echo may wait three of them past its latency.
    period_s: f64,
    io: Option<std::thread::JoinHandle<()>>,
}

/// Why the driver could not start.
#[derive(Debug, thiserror::Error)]
pub enum ConnectError {
    #[error("the UR5e streams RTDE at most at {MAX_RTDE_RATE_HZ} Hz; the control rate is {rate_hz} Hz")]
    Rate { rate_hz: f64 },
    #[error("RTDE address {address}: {source}")]
    Address { address: String, source: std::io::Error },
    #[error("RTDE address {address} resolves to nothing")]
    NoAddress { address: String },
    #[error("cannot start the RTDE I/O thread: {0}")]
    Thread(std::io::Error),
    #[error("no state from the RTDE controller at {address} within {timeout:?}")]
    NoState { address: String, timeout: Duration },
}

impl RtdeDriver {
    /// Starts the I/O thread for the controller at `address`, streaming its state at
    /// `rate_hz` (the control rate), and waits up to `timeout` for the first state.
    pub fn connect(
        address: &str,
        rate_hz: f64,
        timeout: Duration,
        state_timeout: Duration,
    ) -> Result<Self, ConnectError> {
        if !(rate_hz > 0.0 && rate_hz <= MAX_RTDE_RATE_HZ) {
            return Err(ConnectError::Rate { rate_hz });
        }
        let addr: SocketAddr = address
            .to_socket_addrs()
            .map_err(|source| ConnectError::Address { address: address.to_owned(), source })?
            .next()
            .ok_or_else(|| ConnectError::NoAddress { address: address.to_owned() })?;
        let states = Arc::new(ArrayQueue::new(1));
        let setpoints = Arc::new(ArrayQueue::new(1));
        let stop = Arc::new(AtomicBool::new(false));
        let connections = Arc::new(AtomicU64::new(0));
        let io = {
            let (states, setpoints, stop, connections) =
                (states.clone(), setpoints.clone(), stop.clone(), connections.clone());
            std::thread::Builder::new()
                .name("rtde-io".into())
                .spawn(move || io_loop(addr, rate_hz, &states, &setpoints, &stop, &connections))
                .map_err(ConnectError::Thread)?
        };
        let mut driver = Self {
            states,
            setpoints,
            stop,
            connections,
            last: None,
            heartbeat: 0,
            state_timeout,
            period_s: 1.0 / rate_hz,
            io: Some(io),
        };
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            if let Some(s) = driver.states.pop() {
                driver.last = Some(s);
                return Ok(driver);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        Err(ConnectError::NoState { address: address.to_owned(), timeout })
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

/// Whether the controller in state `s`, received `age` ago, can be driven at control
/// period `period_s`: the first reason it cannot, in order of how much it says (a lost
/// link first, then what the controller itself reports).
pub fn drivable(s: &RobotState, age: Duration, state_timeout: Duration, period_s: f64) -> Result<(), DriverError> {
    if age > state_timeout {
        return Err(DriverError::LinkLost { ms: age.as_millis() as u64 });
    }
    match s.safety_mode {
        SAFETY_MODE_NORMAL => {}
        SAFETY_MODE_PROTECTIVE_STOP => return Err(DriverError::ProtectiveStop),
        m @ (SAFETY_MODE_SYSTEM_EMERGENCY_STOP | SAFETY_MODE_ROBOT_EMERGENCY_STOP) => {
            return Err(DriverError::EmergencyStop { safety_mode: m })
        }
        m => return Err(DriverError::SafetyMode { safety_mode: m }),
    }
    if s.robot_mode != ROBOT_MODE_RUNNING {
        return Err(DriverError::RobotMode { robot_mode: s.robot_mode });
    }
    if s.runtime_state != RUNTIME_PLAYING {
        return Err(DriverError::ProgramNotRunning { runtime_state: s.runtime_state });
    }
    if s.echo_wait_s > ECHO_LATENCY_S + 3.0 * period_s {
        return Err(DriverError::HeartbeatLost { ms: (s.echo_wait_s * 1e3) as u64 });
    }
    if s.speed_scaling < 0.999 {
        return Err(DriverError::SpeedScaling { percent: s.speed_scaling * 100.0 });
    }
    Ok(())
}

impl RobotDriver for RtdeDriver {
    fn joints(&mut self) -> Result<Joints, DriverError> {
        let s = self.state().ok_or(DriverError::NoState)?;
        drivable(&s, s.received.elapsed(), self.state_timeout, self.period_s)?;
        Ok(s.q)
    }

    fn command(&mut self, qdot: &Joints, _period_s: f64) -> Result<(), DriverError> {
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
fn set_up(stream: &mut TcpStream, rate_hz: f64) -> std::io::Result<(u8, Vec<DataType>, u8, Vec<DataType>)> {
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
        recipe(exchange(stream, &Package::SetupOutputs { frequency_hz: rate_hz, variables: outputs })?, "output")?;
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
        speed_scaling: double(values.get(8)?)?,
        echo_wait_s: 0.0,
    })
}

fn session(
    stream: &mut TcpStream,
    rate_hz: f64,
    states: &ArrayQueue<RobotState>,
    setpoints: &ArrayQueue<Setpoint>,
    stop: &AtomicBool,
) -> std::io::Result<()> {
    stream.set_nodelay(true)?;
    stream.set_read_timeout(Some(Duration::from_secs(1)))?;
    let (out_id, out_types, in_id, in_types) = set_up(stream, rate_hz)?;
    let mut values = Vec::new();
    let mut payload = Vec::new();
    // The newest heartbeat sent, the controller time of the newest state, and since
    // when (controller time) a sent heartbeat has waited for its echo.
    let mut sent: Option<i32> = None;
    let mut controller_now = 0.0;
    let mut waiting_since: Option<f64> = None;
    let mut last_echo: Option<i32> = None;
    while !stop.load(Ordering::Relaxed) {
        let bytes = read_package(stream)?;
        match Package::decode(&bytes, Direction::FromController).map_err(invalid)? {
            Package::Data { recipe_id, payload: data } if recipe_id == out_id => {
                rtde::decode_values(&out_types, &data, &mut values).map_err(invalid)?;
                let mut state = state_from(&values).ok_or_else(|| invalid("output recipe types changed"))?;
                controller_now = state.controller_time_s;
                if sent == Some(state.heartbeat_seen) {
                    waiting_since = None;
                } else if last_echo != Some(state.heartbeat_seen) && waiting_since.is_some() {
                    // The echo moved on: the program reads setpoints; wait anew for the rest.
                    waiting_since = Some(controller_now);
                }
                last_echo = Some(state.heartbeat_seen);
                state.echo_wait_s = waiting_since.map_or(0.0, |since| (controller_now - since).max(0.0));
                let _ = states.force_push(state);
            }
            Package::TextMessage { message, source, level } => {
                tracing::info!(%source, level, "controller says: {message}");
            }
            other => tracing::warn!(?other, "unexpected RTDE package"),
        }
        if let Some(s) = setpoints.pop() {
            sent = Some(s.heartbeat);
            waiting_since.get_or_insert(controller_now);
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
    rate_hz: f64,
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
                if let Err(e) = session(&mut stream, rate_hz, states, setpoints, stop) {
                    tracing::warn!(%addr, error = %e, "RTDE link lost; reconnecting");
                }
            }
            Err(e) => tracing::warn!(%addr, error = %e, "RTDE connect failed"),
        }
        std::thread::sleep(backoff);
        backoff = (backoff * 2).min(Duration::from_secs(1));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state() -> RobotState {
        RobotState {
            received: Instant::now(),
            controller_time_s: 10.0,
            q: [0.0; 6],
            tcp_pose: [0.0; 6],
            robot_mode: ROBOT_MODE_RUNNING,
            safety_mode: SAFETY_MODE_NORMAL,
            runtime_state: RUNTIME_PLAYING,
            heartbeat_seen: 5,
            program_watchdog: false,
            speed_scaling: 1.0,
            echo_wait_s: 0.0,
        }
    }

    #[test]
    fn a_program_that_stops_echoing_is_lost_three_periods_past_its_latency() {
        let timeout = DEFAULT_STATE_TIMEOUT;
        let at = |wait_s: f64, period_s: f64| {
            drivable(&RobotState { echo_wait_s: wait_s, ..state() }, Duration::ZERO, timeout, period_s)
        };
        assert_eq!(at(0.0, 0.002), Ok(()));
        assert_eq!(at(0.0099, 0.002), Ok(()), "4 ms latency and three 2 ms periods");
        assert_eq!(at(0.0101, 0.002), Err(DriverError::HeartbeatLost { ms: 10 }));
        assert_eq!(at(0.0101, 0.004), Ok(()), "at 250 Hz, three periods are 12 ms");
    }

    #[test]
    fn a_lost_link_is_named_before_what_the_last_state_said() {
        let stale = RobotState { safety_mode: SAFETY_MODE_PROTECTIVE_STOP, ..state() };
        assert_eq!(
            drivable(&stale, Duration::from_millis(60), DEFAULT_STATE_TIMEOUT, 0.002),
            Err(DriverError::LinkLost { ms: 60 })
        );
        assert_eq!(drivable(&stale, Duration::ZERO, DEFAULT_STATE_TIMEOUT, 0.002), Err(DriverError::ProtectiveStop));
    }

    #[test]
    fn a_rate_the_controller_cannot_stream_is_refused_at_connect() {
        let refused = RtdeDriver::connect("127.0.0.1:9", 1000.0, Duration::from_millis(10), DEFAULT_STATE_TIMEOUT);
        let message = refused.err().expect("refused").to_string();
        assert!(message.contains("500") && message.contains("1000"), "{message}");
    }
}

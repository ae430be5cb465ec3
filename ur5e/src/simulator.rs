//! The simulated UR5e as an RTDE server (`follower-site sim-ur5e --rtde ADDR`): the
//! simulated arm behind a controller that speaks RTDE protocol version 2 on TCP, and
//! runs the equivalent of `deploy/telefield.urscript` on its setpoint registers.
//!
//! [`SimController`] is the pure part (registers in, motion and output variables out);
//! [`serve`] is the shell: a physics thread at 500 Hz and one thread per client that
//! negotiates, sets up recipes and streams data packages at the requested rate.
//!
//! The register protocol between the follower's driver and the controller program:
//! - `input_int_register_24`: heartbeat, changed by the driver with every setpoint.
//! - `input_int_register_25`: 1 to follow the speeds, 0 to stop.
//! - `input_double_register_24..=29`: joint speeds, rad/s.
//! - `output_int_register_24`: the last heartbeat the program saw;
//!   `output_int_register_25`: 1 while the program's watchdog holds the arm.
//!
//! The watchdog: when the heartbeat has not changed for [`WATCHDOG_S`], the program
//! stops the arm by itself, whatever the registers still say, until it changes again.
//!
//! Like the real controller, speeds change at most at `speedj`'s acceleration
//! ([`ACCELERATION`]) and every stop is `stopj`'s ramp ([`STOP_DECELERATION`]), not an
//! instant halt. The faults a real UR5e brings are produced on request
//! ([`SimController::inject`]): a protective stop, an emergency stop, the program paused
//! or stopped (its heartbeat echo stops), the speed slider below 100 %; a lost RTDE link
//! is the server going away.

use std::io::{ErrorKind, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use follower_core::kinematics::{forward, Joints, SimulatedArm};
use nalgebra::Vector3;

use crate::rtde::{self, DataType, Direction, Package, Value};
use crate::rtde_vars::{
    self, FIRST_RTDE_REGISTER, REGISTERS, ROBOT_MODE_RUNNING, RUNTIME_PAUSED, RUNTIME_PLAYING, RUNTIME_STOPPED,
    SAFETY_MODE_NORMAL, SAFETY_MODE_PROTECTIVE_STOP, SAFETY_MODE_ROBOT_EMERGENCY_STOP,
};

/// Heartbeat age after which the controller program stops the arm, seconds.
pub const WATCHDOG_S: f64 = 0.02;
/// `speedj`'s acceleration between setpoints, rad/s^2 (`deploy/telefield.urscript`).
pub const ACCELERATION: f64 = 20.0;
/// `stopj`'s deceleration, rad/s^2 (`deploy/telefield.urscript`), the one the
/// follower's range check allows for.
pub const STOP_DECELERATION: f64 = follower_core::kinematics::STOP_DECELERATION_RAD_S2;
/// The controller's own cycle, seconds (e-Series: 500 Hz).
pub const CONTROLLER_PERIOD_S: f64 = 0.002;
/// The controller version the simulator reports (an e-Series, so clients choose 500 Hz).
pub const CONTROLLER_VERSION: (u32, u32, u32, u32) = (5, 15, 0, 0);

/// A fault the simulated controller can be put in, as a real one gets into it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum InjectedFault {
    /// A protective stop (safety mode 3): the arm ramps to a stop; setpoints are ignored.
    ProtectiveStop,
    /// The emergency-stop button (safety mode 7, robot emergency stop).
    EmergencyStop,
    /// The program paused from the teach pendant (runtime state 4): it stops reading
    /// setpoints, so its heartbeat echo stops.
    ProgramPaused,
    /// The program stopped (runtime state 1), likewise.
    ProgramStopped,
    /// Another program plays (runtime state 2, as if all were well) that reads no
    /// setpoints: only the missing heartbeat echo shows it.
    OtherProgram,
    /// The speed slider at this fraction: the program's speeds are scaled by it.
    SpeedScaling(f64),
    /// Back to normal: safety mode normal, program playing, slider at 100 %.
    Clear,
}

/// The controller's state, pure.
#[derive(Debug, Clone)]
pub struct SimController {
    pub arm: SimulatedArm,
    /// Joint speeds applied in the last step.
    pub qd: Joints,
    pub time_s: f64,
    input_int: [i32; REGISTERS],
    input_double: [f64; REGISTERS],
    output_int: [i32; REGISTERS],
    last_heartbeat: i32,
    heartbeat_age_s: f64,
    pub watchdog_holding: bool,
    safety_mode: i32,
    runtime_state: u32,
    speed_scaling: f64,
    /// Whether the playing program is Telefield's (reads the setpoint registers).
    ours: bool,
}

/// The axis-angle (rotation vector) form UR uses for orientations.
pub fn rotation_vector(rotation: &nalgebra::Matrix3<f64>) -> Vector3<f64> {
    nalgebra::Rotation3::from_matrix_unchecked(*rotation).scaled_axis()
}

impl SimController {
    pub fn new(q: Joints) -> Self {
        Self {
            arm: SimulatedArm { q },
            qd: [0.0; 6],
            time_s: 0.0,
            input_int: [0; REGISTERS],
            input_double: [0.0; REGISTERS],
            output_int: [0; REGISTERS],
            last_heartbeat: 0,
            // Nothing has been heard yet: the program starts holding.
            heartbeat_age_s: f64::INFINITY,
            watchdog_holding: true,
            safety_mode: SAFETY_MODE_NORMAL,
            runtime_state: RUNTIME_PLAYING,
            speed_scaling: 1.0,
            ours: true,
        }
    }

    /// Puts the controller into `fault` (or out of every fault).
    pub fn inject(&mut self, fault: InjectedFault) {
        match fault {
            InjectedFault::ProtectiveStop => self.safety_mode = SAFETY_MODE_PROTECTIVE_STOP,
            InjectedFault::EmergencyStop => self.safety_mode = SAFETY_MODE_ROBOT_EMERGENCY_STOP,
            InjectedFault::ProgramPaused => self.runtime_state = RUNTIME_PAUSED,
            InjectedFault::ProgramStopped => self.runtime_state = RUNTIME_STOPPED,
            InjectedFault::OtherProgram => self.ours = false,
            InjectedFault::SpeedScaling(fraction) => self.speed_scaling = fraction.clamp(0.0, 1.0),
            InjectedFault::Clear => {
                self.safety_mode = SAFETY_MODE_NORMAL;
                self.runtime_state = RUNTIME_PLAYING;
                self.speed_scaling = 1.0;
                self.ours = true;
            }
        }
    }

    /// One controller cycle: the program (when playing) runs its watchdog and takes
    /// the commanded speeds, scaled by the slider; the speeds move toward them at
    /// `speedj`'s acceleration, or ramp down at `stopj`'s when the program stops the arm,
    /// is not playing, or the controller is in a safety stop.
    pub fn step(&mut self, dt_s: f64) {
        let r = FIRST_RTDE_REGISTER;
        let playing = self.runtime_state == RUNTIME_PLAYING && self.ours;
        if playing {
            let heartbeat = self.input_int[r];
            if heartbeat != self.last_heartbeat {
                self.last_heartbeat = heartbeat;
                self.heartbeat_age_s = 0.0;
            } else {
                self.heartbeat_age_s += dt_s;
            }
            self.watchdog_holding = self.heartbeat_age_s > WATCHDOG_S;
        }
        let follow =
            playing && self.safety_mode == SAFETY_MODE_NORMAL && self.input_int[r + 1] == 1 && !self.watchdog_holding;
        let (target, rate): (Joints, f64) = if follow {
            (std::array::from_fn(|i| self.input_double[r + i] * self.speed_scaling), ACCELERATION)
        } else {
            ([0.0; 6], STOP_DECELERATION)
        };
        let step = rate * dt_s;
        for (qd, target) in self.qd.iter_mut().zip(target) {
            *qd += (target - *qd).clamp(-step, step);
        }
        self.arm.apply(&self.qd, dt_s);
        self.time_s += dt_s;
        self.output_int[r] = self.last_heartbeat;
        self.output_int[r + 1] = self.watchdog_holding as i32;
    }

    /// Writes one input variable (from a client's data package).
    pub fn set_input(&mut self, name: &str, value: Value) {
        let index = |prefix: &str| name.strip_prefix(prefix).and_then(|i| i.parse::<usize>().ok());
        match value {
            Value::Int32(x) => {
                if let Some(i) = index("input_int_register_").filter(|i| *i < REGISTERS) {
                    self.input_int[i] = x;
                }
            }
            Value::Double(x) => {
                if let Some(i) = index("input_double_register_").filter(|i| *i < REGISTERS) {
                    self.input_double[i] = x;
                }
            }
            // Digital outputs, sliders and bit registers have no effect on the motion.
            _ => {}
        }
    }

    /// The current value of output variable `name` of type `t`.
    pub fn output(&self, name: &str, t: DataType) -> Value {
        let flange = forward(&self.arm.q);
        let tcp = || {
            let r = rotation_vector(&flange.rotation);
            let p = flange.translation;
            [p.x, p.y, p.z, r.x, r.y, r.z]
        };
        let index = |prefix: &str| name.strip_prefix(prefix).and_then(|i| i.parse::<usize>().ok());
        match name {
            "timestamp" => Value::Double(self.time_s),
            "actual_q" | "target_q" => Value::Vector6d(self.arm.q),
            "actual_qd" | "target_qd" => Value::Vector6d(self.qd),
            "actual_TCP_pose" | "target_TCP_pose" => Value::Vector6d(tcp()),
            "robot_mode" => Value::Int32(ROBOT_MODE_RUNNING),
            "safety_mode" | "safety_status" => Value::Int32(self.safety_mode),
            "runtime_state" => Value::Uint32(self.runtime_state),
            "joint_mode" => Value::Vector6Int32([253; 6]),
            "speed_scaling" | "target_speed_fraction" => Value::Double(self.speed_scaling),
            // Bit 0 power on, 1 program running; safety bit 0 normal mode.
            "robot_status_bits" => Value::Uint32(0b11),
            "safety_status_bits" => Value::Uint32(0b1),
            "actual_main_voltage" => Value::Double(48.0),
            "actual_robot_voltage" => Value::Double(48.0),
            "joint_temperatures" => Value::Vector6d([35.0; 6]),
            _ => {
                if let Some(i) = index("output_int_register_").filter(|i| *i < REGISTERS) {
                    return Value::Int32(self.output_int[i]);
                }
                if let Some(i) = index("input_int_register_").filter(|i| *i < REGISTERS) {
                    return Value::Int32(self.input_int[i]);
                }
                if let Some(i) = index("input_double_register_").filter(|i| *i < REGISTERS) {
                    return Value::Double(self.input_double[i]);
                }
                zero(t)
            }
        }
    }
}

fn zero(t: DataType) -> Value {
    match t {
        DataType::Bool => Value::Bool(false),
        DataType::Uint8 => Value::Uint8(0),
        DataType::Uint32 => Value::Uint32(0),
        DataType::Uint64 => Value::Uint64(0),
        DataType::Int32 => Value::Int32(0),
        DataType::Double => Value::Double(0.0),
        DataType::Vector3d => Value::Vector3d([0.0; 3]),
        DataType::Vector6d => Value::Vector6d([0.0; 6]),
        DataType::Vector6Int32 => Value::Vector6Int32([0; 6]),
        DataType::Vector6Uint32 => Value::Vector6Uint32([0; 6]),
    }
}

/// Serves RTDE on `listener` until `stop` is set, stepping the controller at 500 Hz.
pub fn serve(
    listener: TcpListener,
    controller: Arc<Mutex<SimController>>,
    stop: Arc<AtomicBool>,
) -> std::io::Result<()> {
    let physics = {
        let (controller, stop) = (controller.clone(), stop.clone());
        std::thread::Builder::new().name("sim-physics".into()).spawn(move || {
            let period = Duration::from_secs_f64(CONTROLLER_PERIOD_S);
            let mut next = Instant::now();
            while !stop.load(Ordering::Relaxed) {
                controller.lock().expect("controller").step(CONTROLLER_PERIOD_S);
                next += period;
                let now = Instant::now();
                if next > now {
                    std::thread::sleep(next - now);
                } else {
                    next = now;
                }
            }
        })?
    };
    listener.set_nonblocking(true)?;
    while !stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((stream, peer)) => {
                tracing::info!(%peer, "RTDE client connected");
                let (controller, stop) = (controller.clone(), stop.clone());
                std::thread::spawn(move || match client(stream, &controller, &stop) {
                    Ok(()) => tracing::info!(%peer, "RTDE client left"),
                    Err(e) => tracing::warn!(%peer, error = %e, "RTDE client dropped"),
                });
            }
            Err(e) if e.kind() == ErrorKind::WouldBlock => std::thread::sleep(Duration::from_millis(10)),
            Err(e) => return Err(e),
        }
    }
    let _ = physics.join();
    Ok(())
}

/// One output or input recipe as set up by a client.
struct Recipe {
    names: Vec<String>,
    types: Vec<DataType>,
}

/// Takes the first whole package off `buffer`, if one has arrived.
fn next_package(buffer: &mut Vec<u8>) -> std::io::Result<Option<Vec<u8>>> {
    if buffer.len() < 2 {
        return Ok(None);
    }
    let size = rtde::package_size([buffer[0], buffer[1]])
        .map_err(|e| std::io::Error::new(ErrorKind::InvalidData, e.to_string()))?;
    if buffer.len() < size {
        return Ok(None);
    }
    Ok(Some(buffer.drain(..size).collect()))
}

fn setup_reply(names: &[String], lookup: fn(&str) -> Option<DataType>, recipe_id: u8) -> (Package, Option<Recipe>) {
    let types: Vec<Option<DataType>> = names.iter().map(|n| lookup(n)).collect();
    let words = types.iter().map(|t| t.map_or("NOT_FOUND".to_string(), |t| t.name().to_string())).collect();
    let missing: Vec<&String> = names.iter().zip(&types).filter(|(_, t)| t.is_none()).map(|(n, _)| n).collect();
    if !missing.is_empty() {
        tracing::warn!(?missing, "recipe asks for variables this controller does not have");
    }
    if types.iter().all(Option::is_some) && !names.is_empty() {
        let recipe = Recipe { names: names.to_vec(), types: types.into_iter().flatten().collect() };
        (Package::SetupReply { recipe_id, types: words }, Some(recipe))
    } else {
        (Package::SetupReply { recipe_id: 0, types: words }, None)
    }
}

fn client(mut stream: TcpStream, controller: &Mutex<SimController>, stop: &AtomicBool) -> std::io::Result<()> {
    stream.set_nodelay(true)?;
    stream.set_read_timeout(Some(Duration::from_millis(1)))?;
    let mut buffer = Vec::new();
    let mut chunk = [0u8; 4096];
    let mut output: Option<(Recipe, f64)> = None;
    let mut inputs: Vec<Recipe> = Vec::new();
    let mut streaming = false;
    let mut next_data = Instant::now();
    let mut values = Vec::new();
    let mut payload = Vec::new();
    while !stop.load(Ordering::Relaxed) {
        match stream.read(&mut chunk) {
            Ok(0) => return Ok(()),
            Ok(n) => buffer.extend_from_slice(&chunk[..n]),
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {}
            Err(e) => return Err(e),
        }
        while let Some(bytes) = next_package(&mut buffer)? {
            let kind = bytes[2];
            let package = match Package::decode(&bytes, Direction::ToController) {
                Ok(p) => p,
                Err(e) => {
                    tracing::warn!(error = %e, "bad RTDE package");
                    continue;
                }
            };
            let reply = match package {
                Package::RequestProtocolVersion { version } => Some(
                    Package::ProtocolVersionAccepted { accepted: version == rtde::PROTOCOL_VERSION || version == 1 }
                        .encode(),
                ),
                Package::GetUrControlVersion => {
                    let (major, minor, bugfix, build) = CONTROLLER_VERSION;
                    Some(Package::UrControlVersion { major, minor, bugfix, build }.encode())
                }
                Package::SetupOutputs { frequency_hz, variables } => {
                    let (reply, recipe) = setup_reply(&variables, rtde_vars::output_type, 1);
                    if !(1.0..=500.0).contains(&frequency_hz) {
                        Some(Package::SetupReply { recipe_id: 0, types: vec![] }.encode_reply_to(kind))
                    } else {
                        tracing::info!(
                            variables = variables.len(),
                            frequency_hz,
                            accepted = recipe.is_some(),
                            "output recipe"
                        );
                        output = recipe.map(|r| (r, frequency_hz));
                        Some(reply.encode_reply_to(kind))
                    }
                }
                Package::SetupInputs { variables } => {
                    let id = (inputs.len() + 2).min(255) as u8;
                    let (reply, recipe) = setup_reply(&variables, rtde_vars::input_type, id);
                    inputs.extend(recipe);
                    Some(reply.encode_reply_to(kind))
                }
                Package::Start => {
                    streaming = output.is_some();
                    next_data = Instant::now();
                    Some(Package::Accepted { accepted: streaming }.encode_reply_to(kind))
                }
                Package::Pause => {
                    streaming = false;
                    Some(Package::Accepted { accepted: true }.encode_reply_to(kind))
                }
                Package::Data { recipe_id, payload } => {
                    let recipe = recipe_id.checked_sub(2).and_then(|i| inputs.get(i as usize));
                    match recipe {
                        Some(recipe) => {
                            if let Err(e) = rtde::decode_values(&recipe.types, &payload, &mut values) {
                                tracing::warn!(error = %e, "bad input data package");
                            } else {
                                let mut c = controller.lock().expect("controller");
                                for (name, value) in recipe.names.iter().zip(&values) {
                                    c.set_input(name, *value);
                                }
                            }
                        }
                        None => tracing::warn!(recipe_id, "data for an unknown input recipe"),
                    }
                    None
                }
                Package::TextMessage { message, source, level } => {
                    tracing::info!(%source, level, "client says: {message}");
                    None
                }
                other => {
                    tracing::warn!(?other, "unexpected RTDE package");
                    None
                }
            };
            if let Some(reply) = reply {
                stream.write_all(&reply)?;
            }
        }
        if let (true, Some((recipe, frequency_hz))) = (streaming, &output) {
            let now = Instant::now();
            if now >= next_data {
                next_data += Duration::from_secs_f64(1.0 / frequency_hz);
                if next_data < now {
                    next_data = now;
                }
                let c = controller.lock().expect("controller");
                let current: Vec<Value> =
                    recipe.names.iter().zip(&recipe.types).map(|(n, t)| c.output(n, *t)).collect();
                drop(c);
                payload.clear();
                rtde::encode_values(&recipe.types, &current, &mut payload)
                    .map_err(|e| std::io::Error::new(ErrorKind::InvalidData, e.to_string()))?;
                stream.write_all(&Package::Data { recipe_id: 1, payload: payload.clone() }.encode())?;
            }
        }
    }
    Ok(())
}

/// A fault asked for on the simulator's standard input, one per line:
/// `protective-stop`, `emergency-stop`, `pause`, `stop`, `other-program`,
/// `speed-scaling FRACTION` or `clear`.
pub fn parse_fault(line: &str) -> Result<InjectedFault, String> {
    let mut words = line.split_whitespace();
    let fault = match words.next() {
        Some("protective-stop") => InjectedFault::ProtectiveStop,
        Some("emergency-stop") => InjectedFault::EmergencyStop,
        Some("pause") => InjectedFault::ProgramPaused,
        Some("stop") => InjectedFault::ProgramStopped,
        Some("other-program") => InjectedFault::OtherProgram,
        Some("clear") => InjectedFault::Clear,
        Some("speed-scaling") => {
            let fraction = words.next().and_then(|w| w.parse::<f64>().ok()).filter(|f| (0.0..=1.0).contains(f));
            InjectedFault::SpeedScaling(fraction.ok_or("speed-scaling needs a fraction from 0 to 1")?)
        }
        other => return Err(format!("unknown fault {other:?}")),
    };
    match words.next() {
        None => Ok(fault),
        Some(extra) => Err(format!("unexpected {extra:?} after the fault")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn command(c: &mut SimController, heartbeat: i32, follow: bool, qd: [f64; 6]) {
        c.set_input("input_int_register_24", Value::Int32(heartbeat));
        c.set_input("input_int_register_25", Value::Int32(follow as i32));
        for (i, v) in qd.iter().enumerate() {
            c.set_input(&format!("input_double_register_{}", 24 + i), Value::Double(*v));
        }
    }

    #[test]
    fn the_program_follows_fresh_setpoints_and_its_watchdog_stops_stale_ones() {
        let q0 = [0.0, -1.3, 1.6, -1.9, -1.57, 0.0];
        let mut c = SimController::new(q0);
        c.step(CONTROLLER_PERIOD_S);
        assert!(c.watchdog_holding, "starts holding");
        for beat in 1..=50 {
            command(&mut c, beat, true, [0.1, 0.0, 0.0, 0.0, 0.0, 0.0]);
            c.step(CONTROLLER_PERIOD_S);
        }
        assert!(!c.watchdog_holding);
        // speedj's ramp: 0.1 rad/s is reached in 5 ms (at 20 rad/s^2), then held.
        assert_eq!(c.qd[0], 0.1);
        let ramp = 0.04 * CONTROLLER_PERIOD_S + 0.08 * CONTROLLER_PERIOD_S;
        assert!((c.arm.q[0] - (ramp + 0.1 * 48.0 * CONTROLLER_PERIOD_S)).abs() < 1e-12, "{}", c.arm.q[0]);
        assert_eq!(c.output("output_int_register_24", DataType::Int32), Value::Int32(50));
        // The driver goes silent: past the watchdog time the program holds the arm, and
        // stopj's ramp (10 rad/s^2) brings 0.1 rad/s to rest in 10 ms.
        let steps = (WATCHDOG_S / CONTROLLER_PERIOD_S).ceil() as usize + 1;
        for _ in 0..steps {
            c.step(CONTROLLER_PERIOD_S);
        }
        assert!(c.watchdog_holding);
        assert!(c.qd[0] > 0.0 && c.qd[0] < 0.1, "ramping down, not halted: {}", c.qd[0]);
        for _ in 0..5 {
            c.step(CONTROLLER_PERIOD_S);
        }
        assert_eq!(c.qd, [0.0; 6], "at rest after the ramp");
        let q = c.arm.q;
        c.step(CONTROLLER_PERIOD_S);
        assert_eq!(c.arm.q, q, "stopped");
        assert_eq!(c.output("output_int_register_25", DataType::Int32), Value::Int32(1));
        // Mode 0 stops even with a fresh heartbeat.
        command(&mut c, 51, false, [0.1; 6]);
        c.step(CONTROLLER_PERIOD_S);
        assert_eq!(c.arm.q, q);
    }

    #[test]
    fn each_injected_fault_shows_in_the_outputs_and_stops_the_arm_on_a_ramp() {
        let q0 = [0.0, -1.3, 1.6, -1.9, -1.57, 0.0];
        // Setpoints every cycle, each with a new heartbeat; returns the last one.
        let run = |c: &mut SimController, steps: usize| {
            for _ in 0..steps {
                let beat = c.input_int[FIRST_RTDE_REGISTER] + 1;
                command(c, beat, true, [0.2, 0.0, 0.0, 0.0, 0.0, 0.0]);
                c.step(CONTROLLER_PERIOD_S);
            }
            c.input_int[FIRST_RTDE_REGISTER]
        };
        let int = |c: &SimController, name| match c.output(name, DataType::Int32) {
            Value::Int32(v) => v,
            other => panic!("{other:?}"),
        };
        for (fault, safety, runtime) in [
            (InjectedFault::ProtectiveStop, 3, 2),
            (InjectedFault::EmergencyStop, 7, 2),
            (InjectedFault::ProgramPaused, 1, 4),
            (InjectedFault::ProgramStopped, 1, 1),
        ] {
            let mut c = SimController::new(q0);
            run(&mut c, 50);
            assert_eq!(c.qd[0], 0.2, "{fault:?}: following");
            c.inject(fault);
            run(&mut c, 1);
            assert_eq!(int(&c, "safety_mode"), safety, "{fault:?}");
            assert_eq!(c.output("runtime_state", DataType::Uint32), Value::Uint32(runtime), "{fault:?}");
            assert!(c.qd[0] > 0.0 && c.qd[0] < 0.2, "{fault:?}: a ramp, not a halt");
            let beat = run(&mut c, 20);
            assert_eq!(c.qd, [0.0; 6], "{fault:?}: stopped within 20 ms although setpoints flow");
            let echo = int(&c, "output_int_register_24");
            if runtime != 2 {
                assert!(beat - echo >= 20, "{fault:?}: a program not playing echoes no heartbeat");
            } else {
                assert_eq!(echo, beat, "{fault:?}: the program still runs");
            }
            c.inject(InjectedFault::Clear);
            run(&mut c, 20);
            assert_eq!(c.qd[0], 0.2, "{fault:?}: cleared, following again");
        }
        let mut c = SimController::new(q0);
        c.inject(InjectedFault::SpeedScaling(0.5));
        run(&mut c, 50);
        assert_eq!(c.output("speed_scaling", DataType::Double), Value::Double(0.5));
        assert!((c.qd[0] - 0.1).abs() < 1e-12, "the slider scales the speeds: {}", c.qd[0]);
    }

    #[test]
    fn the_stop_ramp_ends_no_further_than_the_followers_range_check_allows_for() {
        let q0 = [0.0, -1.3, 1.6, -1.9, -1.57, 0.0];
        let mut c = SimController::new(q0);
        for beat in 1..=100 {
            command(&mut c, beat, true, [0.5, 0.0, 0.0, 0.0, 0.0, 0.0]);
            c.step(CONTROLLER_PERIOD_S);
        }
        assert_eq!(c.qd[0], 0.5);
        // The follower holds: where the joint would rest by its model, and where it does.
        let held_at = c.arm.q[0];
        let modelled = follower_core::kinematics::rest_after(held_at, c.qd[0], 0.0);
        assert!((modelled - held_at - 0.0125).abs() < 1e-12, "0.5 rad/s at 10 rad/s^2 goes on for 12.5 mrad");
        command(&mut c, 101, false, [0.0; 6]);
        for _ in 0..100 {
            c.step(CONTROLLER_PERIOD_S);
        }
        assert_eq!(c.qd, [0.0; 6]);
        let rested = c.arm.q[0];
        assert!(rested <= modelled && rested >= modelled - 0.5 * CONTROLLER_PERIOD_S, "{rested} vs {modelled}");
    }

    #[test]
    fn faults_are_asked_for_by_name() {
        assert_eq!(parse_fault("protective-stop"), Ok(InjectedFault::ProtectiveStop));
        assert_eq!(parse_fault(" speed-scaling 0.3 "), Ok(InjectedFault::SpeedScaling(0.3)));
        assert!(parse_fault("speed-scaling 3").unwrap_err().contains("fraction"));
        assert!(parse_fault("explode").unwrap_err().contains("explode"));
        assert!(parse_fault("clear now").is_err());
    }

    #[test]
    fn the_tcp_pose_is_the_flange_pose_as_position_and_rotation_vector() {
        let c = SimController::new([0.0; 6]);
        let Value::Vector6d(p) = c.output("actual_TCP_pose", DataType::Vector6d) else { panic!() };
        let f = forward(&[0.0; 6]);
        assert!((Vector3::new(p[0], p[1], p[2]) - f.translation).norm() < 1e-12);
        let r = nalgebra::Rotation3::from_scaled_axis(Vector3::new(p[3], p[4], p[5]));
        assert!((r.matrix() - f.rotation).norm() < 1e-9);
    }
}

#[cfg(test)]
mod urscript {
    /// The shipped controller program and the simulator implement one register
    /// protocol, one watchdog time and one acceleration and stop ramp.
    #[test]
    fn the_shipped_urscript_uses_the_simulators_registers_and_watchdog() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/telefield.urscript");
        let script = std::fs::read_to_string(path).unwrap();
        assert!(script.contains(&format!("WATCHDOG_S = {}", super::WATCHDOG_S)));
        assert!(script.contains(&format!("ACCELERATION = {:.1}", super::ACCELERATION)));
        assert!(script.contains(&format!("STOP_DECELERATION = {:.1}", super::STOP_DECELERATION)));
        assert!(script.contains("read_input_integer_register(24)"));
        assert!(script.contains("read_input_integer_register(25) == 1"));
        for r in 24..30 {
            assert!(script.contains(&format!("read_input_float_register({r})")), "register {r}");
        }
        assert!(script.contains("write_output_integer_register(24, last)"));
        assert!(script.contains("write_output_integer_register(25, 1)"));
    }
}

//! The RTDE driver against the simulated UR5e's RTDE server, over real TCP on loopback:
//! it sets up its recipes, reads the simulator's joints and TCP pose, moves the arm with
//! joint speeds, the controller program's watchdog stops the arm (on stopj's ramp) when
//! setpoints stop, and the driver reconnects (re-sending its recipes) after the server
//! restarts; and each fault a real controller brings (protective and emergency stop,
//! the program paused, stopped or replaced, the speed slider down, the link lost) is a
//! driver error of its own, produced by the simulated UR5e on request.
//! Every wait is bounded.

use std::net::TcpListener;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use follower_core::driver::{DriverError, RobotDriver};
use follower_core::kinematics::forward;
use ur5e::rtde_driver::RtdeDriver;
use ur5e::simulator::{rotation_vector, serve, InjectedFault, SimController};

const Q0: [f64; 6] = [0.0, -1.3, 1.6, -1.9, -1.57, 0.0];

struct Server {
    controller: Arc<Mutex<SimController>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Server {
    fn start(listener: TcpListener, q: [f64; 6]) -> Self {
        let controller = Arc::new(Mutex::new(SimController::new(q)));
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (c, s) = (controller.clone(), stop.clone());
            std::thread::spawn(move || serve(listener, c, s).unwrap())
        };
        Self { controller, stop, thread: Some(thread) }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        let _ = self.thread.take().unwrap().join();
    }
}

/// Runs `f` every 2 ms until it returns true or 5 s pass.
fn within_5s(mut f: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + Duration::from_secs(5);
    while Instant::now() < deadline {
        if f() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    false
}

#[test]
fn the_driver_reads_moves_is_stopped_by_the_watchdog_and_reconnects() {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let address = listener.local_addr().unwrap().to_string();
    let server = Server::start(listener, Q0);
    let mut driver = RtdeDriver::connect(&address, 500.0, Duration::from_secs(5), Duration::from_millis(250)).unwrap();

    // The state matches the simulator's: joints, and the TCP pose as UR reports it.
    let state = driver.state().unwrap();
    assert_eq!(state.q, Q0);
    let flange = forward(&Q0);
    let r = rotation_vector(&flange.rotation);
    let expected = [flange.translation.x, flange.translation.y, flange.translation.z, r.x, r.y, r.z];
    assert!(state.tcp_pose.iter().zip(expected).all(|(a, b)| (a - b).abs() < 1e-12), "{:?}", state.tcp_pose);
    assert_eq!(driver.joints().unwrap(), Q0);

    // Joint speeds move the arm.
    let qd = [0.2, 0.0, 0.0, 0.0, 0.0, 0.0];
    assert!(within_5s(|| {
        driver.command(&qd, 0.002).unwrap();
        driver.joints().unwrap()[0] > 0.02
    }));
    // Setpoints stop: the program's watchdog stops the arm on its own, on stopj's ramp
    // (0.2 rad/s at 10 rad/s^2: 20 ms).
    assert!(within_5s(|| driver.state().unwrap().program_watchdog));
    assert!(within_5s(|| server.controller.lock().unwrap().qd == [0.0; 6]), "ramped to rest");
    let stopped = server.controller.lock().unwrap().arm.q;
    std::thread::sleep(Duration::from_millis(50));
    assert_eq!(server.controller.lock().unwrap().arm.q, stopped, "no motion after the watchdog");

    // The controller restarts on the same port: the driver reports the gap, then
    // reconnects and sets up again by itself.
    drop(server);
    let listener = {
        let mut bound = None;
        assert!(within_5s(|| {
            bound = TcpListener::bind(&address).ok();
            bound.is_some()
        }));
        bound.unwrap()
    };
    assert!(within_5s(|| driver.joints().is_err()), "a lost link is reported");
    let _server = Server::start(listener, stopped);
    assert!(within_5s(|| driver.joints().is_ok_and(|q| q == stopped)));
    assert!(driver.connections.load(Ordering::Relaxed) >= 2);
}

/// Whether a driver error is the one a fault should give.
type Expected = fn(&DriverError) -> bool;

#[test]
fn each_fault_of_the_controller_is_its_own_driver_error_and_clears_with_it() {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let address = listener.local_addr().unwrap().to_string();
    let server = Server::start(listener, Q0);
    let mut driver = RtdeDriver::connect(&address, 500.0, Duration::from_secs(5), Duration::from_millis(50)).unwrap();
    let qd = [0.05, 0.0, 0.0, 0.0, 0.0, 0.0];
    // Setpoints every cycle, as the control thread sends them; `joints` as it reads them.
    let cycle = |driver: &mut RtdeDriver| {
        driver.command(&qd, 0.002).unwrap();
        driver.joints()
    };
    assert!(within_5s(|| cycle(&mut driver).is_ok()), "drivable at first");
    let cases: [(InjectedFault, Expected); 6] = [
        (InjectedFault::ProtectiveStop, |e| *e == DriverError::ProtectiveStop),
        (InjectedFault::EmergencyStop, |e| *e == DriverError::EmergencyStop { safety_mode: 7 }),
        (InjectedFault::ProgramPaused, |e| *e == DriverError::ProgramNotRunning { runtime_state: 4 }),
        (InjectedFault::ProgramStopped, |e| *e == DriverError::ProgramNotRunning { runtime_state: 1 }),
        (InjectedFault::OtherProgram, |e| matches!(e, DriverError::HeartbeatLost { .. })),
        (InjectedFault::SpeedScaling(0.5), |e| matches!(e, DriverError::SpeedScaling { percent } if *percent == 50.0)),
    ];
    for (fault, expected) in cases {
        server.controller.lock().unwrap().inject(fault);
        let mut seen = None;
        assert!(
            within_5s(|| {
                seen = cycle(&mut driver).err();
                seen.as_ref().is_some_and(expected)
            }),
            "{fault:?}: last {seen:?}"
        );
        let reason = seen.unwrap().to_string();
        assert!(!reason.is_empty(), "{fault:?}: {reason}");
        server.controller.lock().unwrap().inject(InjectedFault::Clear);
        assert!(within_5s(|| cycle(&mut driver).is_ok()), "{fault:?}: cleared");
    }
    // The controller goes away: the link is lost, by name.
    drop(server);
    let mut seen = None;
    assert!(within_5s(|| {
        seen = cycle(&mut driver).err();
        matches!(seen, Some(DriverError::LinkLost { .. }))
    }));
}

//! `follower-site sim-ur5e`: the simulated UR5e's RTDE server as a process, for the
//! demo, the tests and ur_rtde's interoperability check.

use std::net::TcpListener;
use std::sync::{Arc, Mutex};

use follower_core::kinematics::Joints;
use ur5e::rtde::{DataType, Value};
use ur5e::simulator::{parse_fault, serve, SimController};

#[derive(Debug, Clone, clap::Args)]
pub struct SimArgs {
    /// Address to serve RTDE on (the controller's is port 30004).
    #[arg(long, default_value = "127.0.0.1:30004")]
    pub rtde: String,
    /// Joint positions at start, rad (six, comma-separated).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true, default_value = "0,-1.3,1.6,-1.9,-1.57,0")]
    pub initial_joints: Vec<f64>,
}

/// Why the simulator did not start, or stopped.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("--initial-joints {0}")]
    InitialJoints(String),
    #[error("cannot listen on {address}: {source}")]
    Listen { address: String, source: std::io::Error },
    #[error("cannot handle SIGINT and SIGTERM: {0}")]
    Signals(std::io::Error),
    #[error("the simulated UR5e: {0}")]
    Serve(std::io::Error),
}

/// `follower-site sim-ur5e`: prints one JSON line with the address and the starting
/// state, then serves until SIGINT / SIGTERM, taking faults to produce on its standard
/// input ([`parse_fault`]).
pub fn run(args: &SimArgs) -> Result<(), SimError> {
    let q: Joints = args
        .initial_joints
        .clone()
        .try_into()
        .map_err(|v: Vec<f64>| SimError::InitialJoints(format!("needs 6 values, got {}", v.len())))?;
    if !follower_core::kinematics::within_joint_limits(&q) {
        return Err(SimError::InitialJoints("outside +-2 pi".into()));
    }
    let listen_error = |source| SimError::Listen { address: args.rtde.clone(), source };
    let listener = TcpListener::bind(&args.rtde).map_err(listen_error)?;
    let address = listener.local_addr().map_err(listen_error)?;
    let controller = Arc::new(Mutex::new(SimController::new(q)));
    let tcp = match controller.lock().expect("controller").output("actual_TCP_pose", DataType::Vector6d) {
        Value::Vector6d(v) => v,
        _ => unreachable!("the TCP pose is a VECTOR6D"),
    };
    println!("{}", serde_json::json!({ "rtde": address.to_string(), "actual_q": q, "actual_TCP_pose": tcp }));
    let stop = site_common::shutdown_on_signals().map_err(SimError::Signals)?;
    {
        let controller = controller.clone();
        std::thread::spawn(move || {
            for line in std::io::stdin().lines().map_while(Result::ok) {
                match parse_fault(&line) {
                    Ok(fault) => {
                        tracing::info!(?fault, "fault produced on request");
                        controller.lock().expect("controller").inject(fault);
                    }
                    Err(e) => tracing::warn!("{e}"),
                }
            }
        });
    }
    serve(listener, controller, stop).map_err(SimError::Serve)
}

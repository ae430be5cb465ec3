//! The `scripted` device: the scripted operator of the source method's experiment
//! (crate `scripted-operator`), played by an [`AutomaticOperator`](crate::automatic::AutomaticOperator). Its route is given
//! in the device frame; only its motion relative to the route's start reaches the
//! robot, anchored at the robot's pose when the follower engages.

use scripted_operator::{Route, ScriptSettings, ScriptedOperator};

use crate::automatic::Trajectory;
use crate::device::DeviceReading;

pub struct ScriptedTrajectory {
    operator: ScriptedOperator,
    seed: u64,
}

impl ScriptedTrajectory {
    pub fn new(route: Route, settings: ScriptSettings) -> Result<Self, scripted_operator::ScriptError> {
        let seed = settings.seed;
        Ok(Self { operator: ScriptedOperator::new(route, settings)?, seed })
    }
}

impl Trajectory for ScriptedTrajectory {
    fn describe(&self) -> String {
        format!("scripted operator (seed {}, {:.1} s)", self.seed, self.operator.duration_s())
    }

    fn duration_s(&self) -> f64 {
        self.operator.duration_s()
    }

    fn sample(&self, t: f64) -> DeviceReading {
        let hand = self.operator.pose_at(t);
        DeviceReading {
            position: hand.position,
            orientation: hand.orientation,
            gripper_rad: 0.0,
            engage_button: false,
            clutch_pressed: true,
            dead_man: true,
            finished: false,
        }
    }
}

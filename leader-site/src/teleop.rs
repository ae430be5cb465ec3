//! Hand motion to tool targets, pure: clutch (indexing), uniform motion scaling and the
//! rotation from the device frame to the robot's `base` frame.
//!
//! The target is anchored: at the moment the mapping couples (the clutch is pressed
//! while the follower is engaged), the device pose and the target pose are remembered,
//! and from then on the target is the anchor target moved by the scaled, rotated device
//! displacement and turned by the device's rotation since the anchor (expressed in
//! `base`). While uncoupled the target stays put; coupling again re-anchors, so the
//! tool never jumps. While the follower is not engaged the target follows the robot's
//! measured pose, so engaging never asks it to move.

use nalgebra::{UnitQuaternion, Vector3};

use crate::device::DeviceReading;

/// A flange target in `base`: position (m) and orientation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Target {
    pub position: Vector3<f64>,
    pub orientation: UnitQuaternion<f64>,
}

/// The mapping's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MappingSettings {
    /// Tool displacement per device displacement (0.2 to 1.0 typical).
    pub scaling: f64,
    /// Rotation taking device-frame vectors into `base`.
    pub base_from_device: UnitQuaternion<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Anchor {
    device_position: Vector3<f64>,
    device_orientation: UnitQuaternion<f64>,
    target: Target,
}

/// The clutch-and-scale mapping's state.
#[derive(Debug, Clone, PartialEq)]
pub struct Teleop {
    settings: MappingSettings,
    anchor: Option<Anchor>,
    target: Option<Target>,
    /// Times the mapping was re-anchored (clutch presses while engaged, engages).
    pub reanchors: u64,
}

impl Teleop {
    pub fn new(settings: MappingSettings) -> Self {
        Self { settings, anchor: None, target: None, reanchors: 0 }
    }

    /// The current target, `None` until the robot's pose has been seen.
    pub fn target(&self) -> Option<Target> {
        self.target
    }

    /// Whether hand motion currently moves the target.
    pub fn coupled(&self) -> bool {
        self.anchor.is_some()
    }

    /// Advances the mapping with a device reading. `robot` is the robot's newest
    /// measured flange pose (`None` before any), `engaged` whether the follower follows.
    pub fn update(&mut self, reading: &DeviceReading, robot: Option<Target>, engaged: bool) -> Option<Target> {
        if !engaged {
            // Holding: the target rests on the robot, and nothing is anchored.
            self.anchor = None;
            if let Some(robot) = robot {
                self.target = Some(robot);
            }
            return self.target;
        }
        let couple = reading.clutch_pressed;
        match (couple, self.anchor) {
            (false, _) => self.anchor = None,
            (true, None) => {
                if let Some(target) = self.target.or(robot) {
                    self.anchor = Some(Anchor {
                        device_position: reading.position(),
                        device_orientation: reading.orientation(),
                        target,
                    });
                    self.reanchors += 1;
                }
            }
            (true, Some(anchor)) => {
                let r = self.settings.base_from_device;
                let displacement = r * (reading.position() - anchor.device_position) * self.settings.scaling;
                // The hand's rotation since the anchor, in the device frame, seen in base.
                let turn_device = reading.orientation() * anchor.device_orientation.inverse();
                let turn_base = r * turn_device * r.inverse();
                self.target = Some(Target {
                    position: anchor.target.position + displacement,
                    orientation: turn_base * anchor.target.orientation,
                });
            }
        }
        self.target
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn reading(p: [f64; 3], q: UnitQuaternion<f64>, clutch: bool) -> DeviceReading {
        let c = q.coords;
        DeviceReading {
            position: p,
            orientation: [c.x, c.y, c.z, c.w],
            gripper_rad: 0.0,
            engage_button: false,
            clutch_pressed: clutch,
            dead_man: true,
            finished: false,
        }
    }

    fn robot() -> Target {
        Target { position: Vector3::new(0.3, -0.2, 0.4), orientation: UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3) }
    }

    fn settings() -> MappingSettings {
        MappingSettings {
            scaling: 0.5,
            base_from_device: UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2),
        }
    }

    #[test]
    fn holding_rests_on_the_robot_and_engaging_starts_from_it() {
        let mut t = Teleop::new(settings());
        let id = UnitQuaternion::identity();
        assert_eq!(t.update(&reading([0.0; 3], id, true), None, false), None);
        assert_eq!(t.update(&reading([0.05, 0.0, 0.0], id, true), Some(robot()), false), Some(robot()));
        // First engaged cycle anchors: no jump although the hand is away from zero.
        assert_eq!(t.update(&reading([0.05, 0.0, 0.0], id, true), Some(robot()), true), Some(robot()));
        // 2 cm along device x, scaled by 0.5 and turned 90 degrees about z: 1 cm along base y.
        let moved = t.update(&reading([0.07, 0.0, 0.0], id, true), Some(robot()), true).unwrap();
        assert!((moved.position - (robot().position + Vector3::new(0.0, 0.01, 0.0))).norm() < 1e-12);
    }

    #[test]
    fn the_clutch_indexes_without_moving_the_target_and_re_anchors_without_a_jump() {
        let mut t = Teleop::new(settings());
        let id = UnitQuaternion::identity();
        t.update(&reading([0.0; 3], id, true), Some(robot()), true);
        let a = t.update(&reading([0.0, 0.02, 0.0], id, true), Some(robot()), true).unwrap();
        // Released: the hand goes back to the middle of the workspace, the target stays.
        let b = t.update(&reading([0.0, -0.05, 0.0], id, false), Some(robot()), true).unwrap();
        assert_eq!(a, b);
        assert!(!t.coupled());
        // Pressed again far from where it was released: still no jump.
        let c = t.update(&reading([0.0, -0.05, 0.0], id, true), Some(robot()), true).unwrap();
        assert_eq!(a, c);
        let d = t.update(&reading([0.0, -0.03, 0.0], id, true), Some(robot()), true).unwrap();
        assert!((d.position - a.position - Vector3::new(-0.01, 0.0, 0.0)).norm() < 1e-12);
        assert_eq!(t.reanchors, 2);
    }

    proptest! {
        #[test]
        fn rotations_map_through_the_frame_change(ax in -1.0f64..1.0, ay in -1.0f64..1.0, az in -1.0f64..1.0) {
            let mut t = Teleop::new(settings());
            let id = UnitQuaternion::identity();
            t.update(&reading([0.0; 3], id, true), Some(robot()), true);
            let turn = UnitQuaternion::from_scaled_axis(Vector3::new(ax, ay, az));
            let out = t.update(&reading([0.0; 3], turn, true), Some(robot()), true).unwrap();
            // The target turned by the same angle, about the device axis seen in base.
            let delta = out.orientation * robot().orientation.inverse();
            prop_assert!((delta.angle() - turn.angle()).abs() < 1e-9);
            if turn.angle() > 1e-6 {
                let expected = settings().base_from_device * turn.axis().unwrap().into_inner();
                prop_assert!((delta.axis().unwrap().into_inner() - expected).norm() < 1e-6);
            }
            prop_assert!((out.position - robot().position).norm() < 1e-12);
        }
    }
}

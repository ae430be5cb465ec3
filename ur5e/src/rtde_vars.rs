//! The RTDE variables a UR e-Series controller serves (Universal Robots' RTDE guide,
//! software 5.x), by name and type: what an output or input recipe may ask for. The
//! simulator answers every one of them (the ones a simulation has no physics for read
//! as zero, like a controller whose tool is unplugged), so clients written for the real
//! controller, `ur_rtde`'s `RTDEReceiveInterface` among them, set up unchanged.

use crate::rtde::DataType;

/// Registers 0..23 belong to fieldbuses (EtherNet/IP, PROFINET, Modbus); RTDE clients
/// use 24..47.
pub const FIRST_RTDE_REGISTER: usize = 24;
pub const REGISTERS: usize = 48;

/// The controller's `robot_mode`, `safety_mode` and `runtime_state` values the driver
/// checks and the simulator reports (the RTDE guide's tables).
pub const ROBOT_MODE_RUNNING: i32 = 7;
pub const SAFETY_MODE_NORMAL: i32 = 1;
pub const SAFETY_MODE_PROTECTIVE_STOP: i32 = 3;
pub const SAFETY_MODE_SYSTEM_EMERGENCY_STOP: i32 = 6;
pub const SAFETY_MODE_ROBOT_EMERGENCY_STOP: i32 = 7;
pub const RUNTIME_STOPPED: u32 = 1;
pub const RUNTIME_PLAYING: u32 = 2;
pub const RUNTIME_PAUSED: u32 = 4;

const OUTPUTS: &[(&str, DataType)] = {
    use DataType::*;
    &[
        ("timestamp", Double),
        ("target_q", Vector6d),
        ("target_qd", Vector6d),
        ("target_qdd", Vector6d),
        ("target_current", Vector6d),
        ("target_moment", Vector6d),
        ("actual_q", Vector6d),
        ("actual_qd", Vector6d),
        ("actual_current", Vector6d),
        ("actual_current_window", Vector6d),
        ("joint_control_output", Vector6d),
        ("actual_TCP_pose", Vector6d),
        ("actual_TCP_speed", Vector6d),
        ("actual_TCP_force", Vector6d),
        ("target_TCP_pose", Vector6d),
        ("target_TCP_speed", Vector6d),
        ("actual_digital_input_bits", Uint64),
        ("joint_temperatures", Vector6d),
        ("actual_execution_time", Double),
        ("robot_mode", Int32),
        ("joint_mode", Vector6Int32),
        ("safety_mode", Int32),
        ("safety_status", Int32),
        ("actual_tool_accelerometer", Vector3d),
        ("speed_scaling", Double),
        ("target_speed_fraction", Double),
        ("actual_momentum", Double),
        ("actual_main_voltage", Double),
        ("actual_robot_voltage", Double),
        ("actual_robot_current", Double),
        ("actual_joint_voltage", Vector6d),
        ("actual_digital_output_bits", Uint64),
        ("runtime_state", Uint32),
        ("elbow_position", Vector3d),
        ("elbow_velocity", Vector3d),
        ("robot_status_bits", Uint32),
        ("safety_status_bits", Uint32),
        ("analog_io_types", Uint32),
        ("standard_analog_input0", Double),
        ("standard_analog_input1", Double),
        ("standard_analog_output0", Double),
        ("standard_analog_output1", Double),
        ("io_current", Double),
        ("euromap67_input_bits", Uint32),
        ("euromap67_output_bits", Uint32),
        ("euromap67_24V_voltage", Double),
        ("euromap67_24V_current", Double),
        ("tool_mode", Uint32),
        ("tool_analog_input_types", Uint32),
        ("tool_analog_input0", Double),
        ("tool_analog_input1", Double),
        ("tool_output_voltage", Int32),
        ("tool_output_current", Double),
        ("tool_temperature", Double),
        ("tcp_force_scalar", Double),
        ("output_bit_registers0_to_31", Uint32),
        ("output_bit_registers32_to_63", Uint32),
        ("input_bit_registers0_to_31", Uint32),
        ("input_bit_registers32_to_63", Uint32),
        ("tool_output_mode", Uint8),
        ("tool_digital_output0_mode", Uint8),
        ("tool_digital_output1_mode", Uint8),
        ("payload", Double),
        ("payload_cog", Vector3d),
        ("payload_inertia", Vector6d),
        ("script_control_line", Uint32),
        ("ft_raw_wrench", Vector6d),
        ("joint_position_deviation_ratio", Double),
        ("collision_detection_ratio", Double),
        ("time_scale_source", Uint32),
        ("actual_robot_energy_consumed", Double),
        ("actual_robot_braking_energy_dissipated", Double),
    ]
};

const INPUTS: &[(&str, DataType)] = {
    use DataType::*;
    &[
        ("speed_slider_mask", Uint32),
        ("speed_slider_fraction", Double),
        ("standard_digital_output_mask", Uint8),
        ("standard_digital_output", Uint8),
        ("configurable_digital_output_mask", Uint8),
        ("configurable_digital_output", Uint8),
        ("tool_digital_output_mask", Uint8),
        ("tool_digital_output", Uint8),
        ("standard_analog_output_mask", Uint8),
        ("standard_analog_output_type", Uint8),
        ("standard_analog_output_0", Double),
        ("standard_analog_output_1", Double),
        ("input_bit_registers0_to_31", Uint32),
        ("input_bit_registers32_to_63", Uint32),
    ]
};

/// A numbered register name (`output_int_register_27`) split into kind and index.
fn register(name: &str, prefix: &str) -> Option<usize> {
    let index: usize = name.strip_prefix(prefix)?.parse().ok()?;
    (index < REGISTERS).then_some(index)
}

fn bit_register(name: &str, prefix: &str) -> bool {
    name.strip_prefix(prefix).and_then(|i| i.parse::<usize>().ok()).is_some_and(|i| (64..128).contains(&i))
}

/// The type of output variable `name`, `None` if a controller would answer `NOT_FOUND`.
pub fn output_type(name: &str) -> Option<DataType> {
    if let Some((_, t)) = OUTPUTS.iter().find(|(n, _)| *n == name) {
        return Some(*t);
    }
    for prefix in ["output_int_register_", "input_int_register_"] {
        if register(name, prefix).is_some() {
            return Some(DataType::Int32);
        }
    }
    for prefix in ["output_double_register_", "input_double_register_"] {
        if register(name, prefix).is_some() {
            return Some(DataType::Double);
        }
    }
    if bit_register(name, "output_bit_register_") || bit_register(name, "input_bit_register_") {
        return Some(DataType::Bool);
    }
    None
}

/// The type of input variable `name`, `None` if a controller would answer `NOT_FOUND`.
pub fn input_type(name: &str) -> Option<DataType> {
    if let Some((_, t)) = INPUTS.iter().find(|(n, _)| *n == name) {
        return Some(*t);
    }
    if register(name, "input_int_register_").is_some() {
        return Some(DataType::Int32);
    }
    if register(name, "input_double_register_").is_some() {
        return Some(DataType::Double);
    }
    bit_register(name, "input_bit_register_").then_some(DataType::Bool)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn registers_and_named_variables_have_their_types() {
        assert_eq!(output_type("actual_q"), Some(DataType::Vector6d));
        assert_eq!(output_type("robot_mode"), Some(DataType::Int32));
        assert_eq!(output_type("output_int_register_47"), Some(DataType::Int32));
        assert_eq!(output_type("output_int_register_48"), None);
        assert_eq!(output_type("output_double_register_12"), Some(DataType::Double));
        assert_eq!(output_type("output_bit_register_64"), Some(DataType::Bool));
        assert_eq!(output_type("output_bit_register_3"), None);
        assert_eq!(input_type("input_double_register_24"), Some(DataType::Double));
        assert_eq!(input_type("actual_q"), None, "outputs cannot be written");
        assert_eq!(output_type("no_such_thing"), None);
    }
}

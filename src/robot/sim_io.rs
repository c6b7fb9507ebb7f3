//! The controller variables the simulator serves: every output of the RTDE table
//! ([`crate::robot::rtde`]) from the kinematic arm's state, and the IO that clients write.
//!
//! This module owns [`output_value`] (name → value, for the RTDE server's backend) and
//! [`IoState`] (digital and analog outputs, the speed slider, bit registers, the external
//! force/torque input), so that a client such as `ur_rtde`'s `RTDEReceiveInterface`, whose default
//! recipe asks for 58 variables, gets every one of them.
//!
//! What a kinematic simulator can honestly give is computed; the rest are documented constants:
//!
//! | variables | value |
//! |---|---|
//! | `actual_q`, `target_q`, `actual_qd`, `target_qd`, `timestamp` | the arm's state (target = actual: the simulator tracks exactly) |
//! | `target_qdd` | `(qd − qd of the previous period) / period` |
//! | `actual_TCP_pose`, `target_TCP_pose` | FK of `actual_q` with the program's TCP offset |
//! | `actual_TCP_speed`, `target_TCP_speed` | `[v, ω]` of the TCP for `qd` (FK difference over 1 µs) |
//! | `actual_tool_accelerometer` | gravity in the flange frame, `Rᵀ·(0, 0, 9.81)` m/s² (an arm at rest; motion adds nothing) |
//! | `elbow_position`, `elbow_velocity` | origin of joint 3's frame (the elbow) and its velocity |
//! | `robot_mode`, `safety_mode`, `safety_status`, `runtime_state`, `joint_mode` | the arm's modes; `joint_mode` 253 RUNNING, 255 IDLE, 239 POWER_OFF |
//! | `robot_status_bits`, `safety_status_bits` | bit 0 power on, bit 1 program running · bit 0 normal, bit 2 protective stop, bit 10 stopped due to safety |
//! | `speed_scaling`, `target_speed_fraction` | the speed slider (1.0 until a client sets it) |
//! | `actual_digital_output_bits`, `standard_analog_output0/1`, `analog_io_types` | what clients wrote (standard bits 0–7, configurable 8–15, tool 16–17) |
//! | `input_*_register_*`, `input_bit_registers*`, `output_int_register_*` | the registers (the servo program writes `output_int_register_24`) |
//! | `output_double_register_*`, `output_bit_register*` | 0 (the servo program writes none) |
//! | currents, moments, `joint_control_output`, `actual_TCP_force`, `ft_raw_wrench`, `tcp_force_scalar`, `actual_momentum` | 0 (no dynamics) |
//! | `joint_temperatures`, `tool_temperature` | 30 °C |
//! | `actual_main_voltage`, `actual_robot_voltage`, `actual_joint_voltage` | 48 V while powered, else 0 (robot and joints) |
//! | `actual_robot_current`, `io_current`, `tool_output_current`, analog inputs, `actual_digital_input_bits`, euromap67 | 0 |
//! | `tool_output_voltage` | 24 V (the Robotiq gripper's supply) |
//! | `payload`, `payload_cog`, `payload_inertia` | 0 (no payload set) |
//! | `actual_execution_time` | 0 ms |
//! | `tool_mode`, `tool_analog_input_types`, `script_control_line` | 0 |
use nalgebra::{Isometry3, Vector3};

use crate::robot::arm_sim::{
    ArmSim, REGISTERS, ROBOT_MODE_IDLE, ROBOT_MODE_POWER_OFF, ROBOT_MODE_RUNNING,
    SAFETY_STATUS_NORMAL, SAFETY_STATUS_PROTECTIVE_STOP,
};
use crate::robot::rtde::{variable_type, Value};

/// Standard gravity (m/s²).
const G: f64 = 9.81;
/// Supply voltage of the e-Series arm while powered (V).
const ARM_VOLTAGE: f64 = 48.0;
/// Constant joint and tool temperature (°C).
const TEMPERATURE: f64 = 30.0;
/// Tool connector supply (V): the Robotiq gripper's 24 V.
const TOOL_VOLTAGE: i32 = 24;
/// Step of the finite differences of the FK (s).
const FK_STEP: f64 = 1e-6;

/// UR's joint modes.
const JOINT_MODE_POWER_OFF: i32 = 239;
const JOINT_MODE_RUNNING: i32 = 253;
const JOINT_MODE_IDLE: i32 = 255;

/// The IO the clients of one simulated controller have written.
#[derive(Debug, Clone, PartialEq)]
pub struct IoState {
    /// Standard (bits 0–7), configurable (8–15) and tool (16–17) digital outputs.
    pub digital_outputs: u64,
    /// `standard_analog_output_0/1` (current or voltage, as typed by `analog_io_types`).
    pub analog_outputs: [f64; 2],
    /// `analog_io_types` bits 2 and 3 (the outputs): 0 current, 1 voltage.
    pub analog_output_types: u8,
    /// The speed slider, `speed_scaling` and `target_speed_fraction`.
    pub speed_fraction: f64,
    /// `input_bit_registers0_to_31`, `…32_to_63` and `input_bit_register_64..=127`.
    pub input_bits: u128,
    /// `external_force_torque`.
    pub external_force_torque: [f64; 6],
    /// The masks of the current data package (they come before the values they mask).
    masks: Masks,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct Masks {
    standard: u8,
    configurable: u8,
    tool: u8,
    analog: u8,
    speed: u32,
}

impl Default for IoState {
    fn default() -> Self {
        Self {
            digital_outputs: 0,
            analog_outputs: [0.0; 2],
            analog_output_types: 0,
            speed_fraction: 1.0,
            input_bits: 0,
            external_force_torque: [0.0; 6],
            masks: Masks::default(),
        }
    }
}

impl IoState {
    /// Apply a client's write of input `name` (type already checked against the table). Masks
    /// apply to the values written after them, as in one RTDE data package, where a recipe
    /// lists each mask before its value. Returns `false` for a name this state does not hold
    /// (registers, which the arm holds).
    pub fn write(&mut self, name: &str, value: &Value) -> bool {
        let set_bits = |word: &mut u64, shift: u32, mask: u8, bits: u8| {
            let m = (mask as u64) << shift;
            *word = (*word & !m) | (((bits as u64) << shift) & m);
        };
        match (name, value) {
            ("standard_digital_output_mask", Value::U8(m)) => self.masks.standard = *m,
            ("configurable_digital_output_mask", Value::U8(m)) => self.masks.configurable = *m,
            ("tool_digital_output_mask", Value::U8(m)) => self.masks.tool = *m & 0b11,
            ("standard_digital_output", Value::U8(b)) => {
                set_bits(&mut self.digital_outputs, 0, self.masks.standard, *b)
            }
            ("configurable_digital_output", Value::U8(b)) => {
                set_bits(&mut self.digital_outputs, 8, self.masks.configurable, *b)
            }
            ("tool_digital_output", Value::U8(b)) => {
                set_bits(&mut self.digital_outputs, 16, self.masks.tool, *b)
            }
            ("speed_slider_mask", Value::U32(m)) => self.masks.speed = *m,
            ("speed_slider_fraction", Value::F64(f)) => {
                if self.masks.speed & 1 == 1 && f.is_finite() {
                    self.speed_fraction = f.clamp(0.0, 1.0);
                }
            }
            ("standard_analog_output_mask", Value::U8(m)) => self.masks.analog = *m & 0b11,
            ("standard_analog_output_type", Value::U8(t)) => {
                let m = self.masks.analog;
                self.analog_output_types = (self.analog_output_types & !m) | (*t & m);
            }
            ("standard_analog_output_0", Value::F64(v)) => {
                if self.masks.analog & 1 == 1 && v.is_finite() {
                    self.analog_outputs[0] = *v;
                }
            }
            ("standard_analog_output_1", Value::F64(v)) => {
                if self.masks.analog & 2 == 2 && v.is_finite() {
                    self.analog_outputs[1] = *v;
                }
            }
            ("input_bit_registers0_to_31", Value::U32(b)) => {
                self.input_bits = (self.input_bits & !0xffff_ffff) | *b as u128
            }
            ("input_bit_registers32_to_63", Value::U32(b)) => {
                self.input_bits =
                    (self.input_bits & !(0xffff_ffffu128 << 32)) | ((*b as u128) << 32)
            }
            ("external_force_torque", Value::V6(w)) => self.external_force_torque = *w,
            (_, Value::Bool(b)) => match register(name, "input_bit_register_") {
                Some(n @ 64..=127) => {
                    self.input_bits = (self.input_bits & !(1u128 << n)) | ((*b as u128) << n)
                }
                _ => return false,
            },
            _ => return false,
        }
        true
    }
}

/// The register number of `name` = `prefix` + decimal number.
pub fn register(name: &str, prefix: &str) -> Option<usize> {
    let digits = name.strip_prefix(prefix)?;
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

/// The value of output variable `name` of a controller whose arm is `arm` and IO `io`, in the
/// table's type; `None` for a name the controller does not have as an output.
pub fn output_value(name: &str, arm: &ArmSim, io: &IoState) -> Option<Value> {
    let powered = arm.robot_mode() >= ROBOT_MODE_IDLE;
    let volts = if powered { ARM_VOLTAGE } else { 0.0 };
    let v = match name {
        "timestamp" => Value::F64(arm.time()),
        "actual_q" | "target_q" => Value::V6(arm.q()),
        "actual_qd" | "target_qd" => Value::V6(arm.qd()),
        "target_qdd" => {
            let dt = arm.config().period;
            let (qd, prev) = (arm.qd(), arm.previous_qd());
            Value::V6(std::array::from_fn(|i| (qd[i] - prev[i]) / dt))
        }
        "actual_TCP_pose" | "target_TCP_pose" => Value::V6(arm.tcp_pose()),
        "actual_TCP_speed" | "target_TCP_speed" => {
            let (v, w) = frame_velocity(arm, |q| arm.arm().tcp_pose(q));
            Value::V6([v.x, v.y, v.z, w.x, w.y, w.z])
        }
        "elbow_position" => {
            let p = arm.arm().frame_poses(&arm.q())[2].translation.vector;
            Value::V3([p.x, p.y, p.z])
        }
        "elbow_velocity" => {
            let (v, _) = frame_velocity(arm, |q| arm.arm().frame_poses(q)[2]);
            Value::V3([v.x, v.y, v.z])
        }
        "actual_tool_accelerometer" => {
            let r = arm.arm().flange_pose(&arm.q()).rotation;
            let a = r.inverse() * Vector3::new(0.0, 0.0, G);
            Value::V3([a.x, a.y, a.z])
        }
        "robot_mode" => Value::I32(arm.robot_mode()),
        "safety_mode" | "safety_status" => Value::I32(arm.safety_status()),
        "runtime_state" => Value::U32(arm.runtime_state().max(0) as u32),
        "joint_mode" => Value::V6I32(
            [match arm.robot_mode() {
                ROBOT_MODE_RUNNING => JOINT_MODE_RUNNING,
                ROBOT_MODE_POWER_OFF => JOINT_MODE_POWER_OFF,
                _ => JOINT_MODE_IDLE,
            }; 6],
        ),
        "robot_status_bits" => Value::U32(powered as u32 | ((arm.program_running() as u32) << 1)),
        "safety_status_bits" => Value::U32(safety_bits(arm.safety_status())),
        "speed_scaling" | "target_speed_fraction" => Value::F64(io.speed_fraction),
        "actual_digital_output_bits" => Value::U64(io.digital_outputs),
        "actual_digital_input_bits" => Value::U64(0),
        "standard_analog_output0" => Value::F64(io.analog_outputs[0]),
        "standard_analog_output1" => Value::F64(io.analog_outputs[1]),
        "analog_io_types" => Value::U32((io.analog_output_types as u32) << 2),
        "input_bit_registers0_to_31" => Value::U32(io.input_bits as u32),
        "input_bit_registers32_to_63" => Value::U32((io.input_bits >> 32) as u32),
        "output_bit_registers0_to_31" | "output_bit_registers32_to_63" => Value::U32(0),
        "target_current"
        | "target_moment"
        | "actual_current"
        | "joint_control_output"
        | "actual_TCP_force"
        | "ft_raw_wrench" => Value::V6([0.0; 6]),
        "joint_temperatures" => Value::V6([TEMPERATURE; 6]),
        "tool_temperature" => Value::F64(TEMPERATURE),
        "actual_main_voltage" => Value::F64(ARM_VOLTAGE),
        "actual_robot_voltage" => Value::F64(volts),
        "actual_joint_voltage" => Value::V6([volts; 6]),
        "actual_momentum"
        | "actual_robot_current"
        | "io_current"
        | "tool_output_current"
        | "standard_analog_input0"
        | "standard_analog_input1"
        | "tool_analog_input0"
        | "tool_analog_input1"
        | "tcp_force_scalar"
        | "payload"
        | "actual_execution_time"
        | "euromap67_24V_voltage"
        | "euromap67_24V_current" => Value::F64(0.0),
        "tool_output_voltage" => Value::I32(TOOL_VOLTAGE),
        "payload_cog" => Value::V3([0.0; 3]),
        "payload_inertia" => Value::V6([0.0; 6]),
        "tool_mode"
        | "tool_analog_input_types"
        | "script_control_line"
        | "euromap67_input_bits"
        | "euromap67_output_bits" => Value::U32(0),
        _ => {
            if let Some(n) = register(name, "output_int_register_") {
                Value::I32(arm.output_int(n)?)
            } else if let Some(n) = register(name, "input_int_register_") {
                Value::I32(arm.input_int(n)?)
            } else if let Some(n) = register(name, "input_double_register_") {
                Value::F64(arm.input_double(n)?)
            } else if let Some(n) = register(name, "output_double_register_") {
                (n < REGISTERS).then_some(Value::F64(0.0))?
            } else if let Some(n @ 64..=127) = register(name, "input_bit_register_") {
                Value::Bool(io.input_bits >> n & 1 == 1)
            } else if let Some(64..=127) = register(name, "output_bit_register_") {
                Value::Bool(false)
            } else {
                return None;
            }
        }
    };
    // Only answer with the type the controller's table has.
    (variable_type(name) == Some(v.var_type())).then_some(v)
}

/// `safety_status_bits` for a `safety_status`.
fn safety_bits(status: i32) -> u32 {
    match status {
        SAFETY_STATUS_NORMAL => 1,
        SAFETY_STATUS_PROTECTIVE_STOP => (1 << 2) | (1 << 10),
        _ => 1 << 10,
    }
}

/// Linear and angular velocity (base frame) of the frame `pose(q)` moving with the arm's `qd`.
fn frame_velocity(
    arm: &ArmSim,
    pose: impl Fn(&[f64; 6]) -> Isometry3<f64>,
) -> (Vector3<f64>, Vector3<f64>) {
    let (q, qd) = (arm.q(), arm.qd());
    if qd.iter().all(|v| *v == 0.0) {
        return (Vector3::zeros(), Vector3::zeros());
    }
    let a = pose(&q);
    let b = pose(&std::array::from_fn(|i| q[i] + qd[i] * FK_STEP));
    let v = (b.translation.vector - a.translation.vector) / FK_STEP;
    let r = b.rotation * a.rotation.inverse();
    (v, r.scaled_axis() / FK_STEP)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::arm_sim::ArmSimConfig;
    use crate::robot::rtde::{is_input, VarType};

    fn arm() -> ArmSim {
        ArmSim::new([0.1, -1.6, 1.7, -1.7, -1.5, 0.2], ArmSimConfig::default()).unwrap()
    }

    /// ur_rtde 1.6.5's default RTDEReceiveInterface recipe (as it sent it to a server, in order).
    pub(crate) const UR_RTDE_DEFAULT: &str = "timestamp,target_q,target_qd,target_qdd,target_current,target_moment,actual_q,actual_qd,actual_current,joint_control_output,actual_TCP_pose,actual_TCP_speed,actual_TCP_force,target_TCP_pose,target_TCP_speed,actual_digital_input_bits,joint_temperatures,actual_execution_time,robot_mode,joint_mode,safety_mode,actual_tool_accelerometer,speed_scaling,target_speed_fraction,actual_momentum,actual_main_voltage,actual_robot_voltage,actual_robot_current,actual_joint_voltage,actual_digital_output_bits,runtime_state,standard_analog_input0,standard_analog_input1,standard_analog_output0,standard_analog_output1,robot_status_bits,safety_status_bits,ft_raw_wrench,payload,payload_cog,payload_inertia,output_int_register_2,output_int_register_12,output_int_register_13,output_int_register_14,output_int_register_15,output_int_register_16,output_int_register_17,output_int_register_18,output_int_register_19,output_double_register_12,output_double_register_13,output_double_register_14,output_double_register_15,output_double_register_16,output_double_register_17,output_double_register_18,output_double_register_19,";

    #[test]
    fn every_output_of_the_table_has_a_value_of_its_type() {
        let (a, io) = (arm(), IoState::default());
        for name in UR_RTDE_DEFAULT.split(',').filter(|n| !n.is_empty()) {
            let v = output_value(name, &a, &io).unwrap_or_else(|| panic!("{name}"));
            assert_eq!(Some(v.var_type()), variable_type(name), "{name}");
        }
        for name in crate::robot::rtde::output_names() {
            assert!(output_value(&name, &a, &io).is_some(), "{name}");
        }
        assert!(output_value("actual_q_typo", &a, &io).is_none());
        assert!(output_value("output_int_register_48", &a, &io).is_none());
        assert!(output_value("output_int_register_+1", &a, &io).is_none());
    }

    #[test]
    fn values_follow_the_arm() {
        let mut a = arm();
        let io = IoState::default();
        let get = |a: &ArmSim, n: &str| output_value(n, a, &io).unwrap();
        assert_eq!(get(&a, "safety_status_bits"), Value::U32(1));
        assert_eq!(get(&a, "robot_status_bits"), Value::U32(1));
        assert_eq!(get(&a, "joint_mode"), Value::V6I32([253; 6]));
        // Gravity in the flange frame has the length of g and points along +z of the base.
        let Value::V3(acc) = get(&a, "actual_tool_accelerometer") else {
            panic!()
        };
        let r = a.arm().flange_pose(&a.q()).rotation;
        let up = r * Vector3::new(acc[0], acc[1], acc[2]);
        assert!((up - Vector3::new(0.0, 0.0, G)).norm() < 1e-9, "{up}");
        a.protective_stop();
        assert_eq!(get(&a, "safety_status_bits"), Value::U32(0b100_0000_0100));
        assert_eq!(
            get(&a, "safety_mode"),
            Value::I32(SAFETY_STATUS_PROTECTIVE_STOP)
        );
        a.power_off();
        assert_eq!(get(&a, "robot_status_bits"), Value::U32(0));
        assert_eq!(get(&a, "actual_robot_voltage"), Value::F64(0.0));
        assert_eq!(get(&a, "joint_mode"), Value::V6I32([239; 6]));
    }

    #[test]
    fn tcp_speed_is_the_derivative_of_the_tcp_pose() {
        let a = arm();
        // A moving arm: qd through a copy whose speeds are set by servoing is hard to reach;
        // check the difference quotient against a coarser one on the FK directly.
        let qd = [0.3, -0.2, 0.1, 0.4, -0.5, 0.6];
        let q = a.q();
        let p = |q: &[f64; 6]| a.arm().tcp_pose(q).translation.vector;
        let h = 1e-4;
        let fine = (p(&std::array::from_fn(|i| q[i] + qd[i] * FK_STEP)) - p(&q)) / FK_STEP;
        let coarse = (p(&std::array::from_fn(|i| q[i] + qd[i] * h))
            - p(&std::array::from_fn(|i| q[i] - qd[i] * h)))
            / (2.0 * h);
        assert!((fine - coarse).norm() < 1e-5, "{fine} vs {coarse}");
        // At rest the speed is exactly zero.
        let v = output_value("actual_TCP_speed", &a, &IoState::default());
        assert_eq!(v, Some(Value::V6([0.0; 6])));
    }

    #[test]
    fn masked_writes() {
        let mut io = IoState::default();
        assert!(io.write("standard_digital_output_mask", &Value::U8(0b0000_0101)));
        assert!(io.write("standard_digital_output", &Value::U8(0xff)));
        assert_eq!(io.digital_outputs, 0b101);
        io.write("standard_digital_output_mask", &Value::U8(0b0000_0001));
        io.write("standard_digital_output", &Value::U8(0));
        assert_eq!(io.digital_outputs, 0b100);
        io.write("tool_digital_output_mask", &Value::U8(0xff));
        io.write("tool_digital_output", &Value::U8(0b10));
        assert_eq!(io.digital_outputs, 0b10 << 16 | 0b100);
        io.write("configurable_digital_output_mask", &Value::U8(0x80));
        io.write("configurable_digital_output", &Value::U8(0x80));
        assert_eq!(io.digital_outputs >> 8 & 0xff, 0x80);
        // The speed slider moves only with mask 1, and stays in [0, 1].
        io.write("speed_slider_mask", &Value::U32(0));
        io.write("speed_slider_fraction", &Value::F64(0.2));
        assert_eq!(io.speed_fraction, 1.0);
        io.write("speed_slider_mask", &Value::U32(1));
        io.write("speed_slider_fraction", &Value::F64(0.2));
        assert_eq!(io.speed_fraction, 0.2);
        io.write("speed_slider_fraction", &Value::F64(3.0));
        assert_eq!(io.speed_fraction, 1.0);
        io.write("standard_analog_output_mask", &Value::U8(0b10));
        io.write("standard_analog_output_0", &Value::F64(0.7));
        io.write("standard_analog_output_1", &Value::F64(0.4));
        assert_eq!(io.analog_outputs, [0.0, 0.4]);
        io.write("input_bit_register_100", &Value::Bool(true));
        io.write("input_bit_registers32_to_63", &Value::U32(1));
        assert_eq!(io.input_bits, 1u128 << 100 | 1u128 << 32);
        let a = arm();
        assert_eq!(
            output_value("input_bit_register_100", &a, &io),
            Some(Value::Bool(true))
        );
        assert!(!io.write("input_int_register_3", &Value::I32(1)));
        assert!(!io.write("input_bit_register_12", &Value::Bool(true)));
    }

    #[test]
    fn every_input_of_the_table_is_held_somewhere() {
        // Either here or in the arm's registers.
        let mut io = IoState::default();
        for name in crate::robot::rtde::input_names() {
            let t = variable_type(&name).unwrap();
            assert!(is_input(&name));
            let v = match t {
                VarType::Bool => Value::Bool(true),
                VarType::Uint8 => Value::U8(1),
                VarType::Uint32 => Value::U32(1),
                VarType::Int32 => Value::I32(1),
                VarType::Double => Value::F64(0.5),
                VarType::Vector6d => Value::V6([1.0; 6]),
                other => panic!("{name}: {other:?}"),
            };
            let in_arm = register(&name, "input_int_register_").is_some()
                || register(&name, "input_double_register_").is_some();
            assert!(io.write(&name, &v) || in_arm, "{name}");
        }
    }
}

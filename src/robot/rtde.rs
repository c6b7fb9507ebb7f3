//! The RTDE protocol (version 2) codec: packets, variable types, recipes and data packages.
//! No I/O here; [`super::RtdeClient`] and [`super::RtdeServer`] move the bytes.
//!
//! Every packet is `u16 size | u8 type | payload`, big-endian, where `size` counts the 3-byte
//! header too. The same type byte is a request when it travels to the controller and a reply
//! when it comes back, so [`decode`] takes the [`Direction`]; data packages carry only a recipe
//! id, so it also takes the [`RecipeBook`] of the recipes set up in that direction (output
//! recipes for packages from the controller, input recipes for packages to it).
//!
//! | type | byte | to the controller | from the controller |
//! |---|---|---|---|
//! | REQUEST_PROTOCOL_VERSION | `V` 86 | `u16` version | `u8` accepted |
//! | GET_URCONTROL_VERSION | `v` 118 | (empty) | `u32` major, minor, bugfix, build |
//! | TEXT_MESSAGE | `M` 77 | `u8` len, message, `u8` len, source, `u8` level | the same |
//! | DATA_PACKAGE | `U` 85 | `u8` input recipe id, values | `u8` output recipe id, values |
//! | CONTROL_PACKAGE_SETUP_OUTPUTS | `O` 79 | `f64` frequency, names `a,b,c` | `u8` recipe id, types |
//! | CONTROL_PACKAGE_SETUP_INPUTS | `I` 73 | names | `u8` recipe id, types |
//! | CONTROL_PACKAGE_START | `S` 83 | (empty) | `u8` accepted |
//! | CONTROL_PACKAGE_PAUSE | `P` 80 | (empty) | `u8` accepted |
//!
//! The decoder is strict (flags must be 0 or 1, text levels 0..=3, strings UTF-8, the payload
//! exactly as long as its content), so every packet it accepts re-encodes to the same bytes.
use std::collections::HashMap;
use std::fmt;
use std::time::Duration;

use thiserror::Error;

/// The protocol version this crate speaks.
pub const PROTOCOL_VERSION: u16 = 2;
/// Largest packet (the size field is a `u16` that includes the header).
pub const MAX_PACKET: usize = 65535;
/// `u16` size + `u8` type.
pub const HEADER_LEN: usize = 3;
/// The controller's limit on the comma-separated list of names in a setup request.
pub const MAX_NAMES_LEN: usize = 2048;
/// The controller's RTDE port.
pub const DEFAULT_PORT: u16 = 30004;

/// Everything that can go wrong in the codec, the client and the server.
#[derive(Debug, Error)]
pub enum RtdeError {
    // --- codec ---
    #[error("packet of {size} bytes is over the {max}-byte limit", max = MAX_PACKET)]
    TooLong { size: usize },
    #[error("declared packet size {size} is smaller than the 3-byte header")]
    BadSize { size: usize },
    #[error("unknown packet type {0} (0x{0:02x})")]
    UnknownType(u8),
    #[error("{packet}: payload of {got} bytes is too short (its content needs {needed})")]
    Truncated {
        packet: &'static str,
        needed: usize,
        got: usize,
    },
    #[error("{packet}: payload of {got} bytes is longer than its content ({expected} bytes)")]
    TrailingBytes {
        packet: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("{field} is {len} bytes, over the 255-byte limit of a text message")]
    TextTooLong { field: &'static str, len: usize },
    #[error("{field} is not valid UTF-8")]
    InvalidUtf8 { field: &'static str },
    #[error("output frequency {0} is not a finite, non-negative number")]
    InvalidFrequency(f64),
    #[error("invalid variable name {0:?} (empty, or contains a comma)")]
    InvalidName(String),
    #[error("the variable names take {0} bytes, over the controller's {max}-byte limit", max = MAX_NAMES_LEN)]
    NamesTooLong(usize),
    #[error("unknown variable type name {0:?}")]
    UnknownTypeName(String),
    #[error("data package for unknown recipe id {0}")]
    UnknownRecipe(u8),
    #[error("recipe {0} contains NOT_FOUND or IN_USE and carries no data")]
    UnusableRecipe(u8),
    #[error(
        "data package for recipe {recipe_id}: payload of {got} bytes, the recipe needs {expected}"
    )]
    DataSize {
        recipe_id: u8,
        expected: usize,
        got: usize,
    },
    #[error("{packet}: flag byte {value} is neither 0 nor 1")]
    InvalidFlag { packet: &'static str, value: u8 },
    #[error("BOOL value byte {0} is neither 0 nor 1")]
    InvalidBool(u8),
    #[error("text message level {0} is not 0..=3")]
    InvalidTextLevel(u8),
    #[error("{expected} values expected by the recipe, {got} given")]
    ValueCount { expected: usize, got: usize },
    #[error("value {index} is {got}, the recipe says {expected}")]
    ValueType {
        index: usize,
        expected: VarType,
        got: VarType,
    },

    // --- transport and session ---
    #[error("{what}: {source}")]
    Io {
        what: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("{what}: no answer within {after:?}")]
    Timeout { what: &'static str, after: Duration },
    #[error("{what}: the connection is closed")]
    Closed { what: &'static str },
    #[error("{what}: malformed packet: {detail}")]
    Malformed {
        what: &'static str,
        #[source]
        detail: Box<RtdeError>,
    },
    #[error("{what}: unexpected {got} packet")]
    Unexpected {
        what: &'static str,
        got: &'static str,
    },
    #[error("the controller refused RTDE protocol version {0}")]
    ProtocolRefused(u16),
    #[error("{recipe} recipe refused:{}{}", fmt_names(" not found: ", .not_found), fmt_names(" in use by another client: ", .in_use))]
    SetupRefused {
        recipe: &'static str,
        not_found: Vec<String>,
        in_use: Vec<String>,
    },
    #[error("{recipe} setup: {got} types returned for {sent} names")]
    SetupMismatch {
        recipe: &'static str,
        sent: usize,
        got: usize,
    },
    #[error("the controller refused to {0}")]
    Refused(&'static str),
    #[error("{0}: synchronization is not started")]
    NotStarted(&'static str),
    #[error("{0}")]
    Invalid(String),
}

fn fmt_names(prefix: &str, names: &[String]) -> String {
    if names.is_empty() {
        String::new()
    } else {
        format!("{prefix}{}", names.join(", "))
    }
}

/// The RTDE packet type byte.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum PacketType {
    RequestProtocolVersion = b'V',
    GetUrcontrolVersion = b'v',
    TextMessage = b'M',
    DataPackage = b'U',
    SetupOutputs = b'O',
    SetupInputs = b'I',
    Start = b'S',
    Pause = b'P',
}

impl PacketType {
    pub fn from_u8(b: u8) -> Option<Self> {
        Some(match b {
            b'V' => Self::RequestProtocolVersion,
            b'v' => Self::GetUrcontrolVersion,
            b'M' => Self::TextMessage,
            b'U' => Self::DataPackage,
            b'O' => Self::SetupOutputs,
            b'I' => Self::SetupInputs,
            b'S' => Self::Start,
            b'P' => Self::Pause,
            _ => return None,
        })
    }

    /// The name UR's documentation gives the type.
    pub fn name(self) -> &'static str {
        match self {
            Self::RequestProtocolVersion => "RTDE_REQUEST_PROTOCOL_VERSION",
            Self::GetUrcontrolVersion => "RTDE_GET_URCONTROL_VERSION",
            Self::TextMessage => "RTDE_TEXT_MESSAGE",
            Self::DataPackage => "RTDE_DATA_PACKAGE",
            Self::SetupOutputs => "RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS",
            Self::SetupInputs => "RTDE_CONTROL_PACKAGE_SETUP_INPUTS",
            Self::Start => "RTDE_CONTROL_PACKAGE_START",
            Self::Pause => "RTDE_CONTROL_PACKAGE_PAUSE",
        }
    }
}

/// Which way a packet travels; the same type byte means a request one way and a reply the other.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Direction {
    /// Client → controller (requests, input data packages).
    ToController,
    /// Controller → client (replies, output data packages).
    FromController,
}

/// A variable type as named in setup replies. `NotFound` and `InUse` are the controller's
/// answers for names it does not know and input registers another client owns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum VarType {
    Bool,
    Uint8,
    Uint32,
    Uint64,
    Int32,
    Double,
    Vector3d,
    Vector6d,
    Vector6Int32,
    Vector6Uint32,
    NotFound,
    InUse,
}

impl VarType {
    pub const ALL: [VarType; 12] = [
        VarType::Bool,
        VarType::Uint8,
        VarType::Uint32,
        VarType::Uint64,
        VarType::Int32,
        VarType::Double,
        VarType::Vector3d,
        VarType::Vector6d,
        VarType::Vector6Int32,
        VarType::Vector6Uint32,
        VarType::NotFound,
        VarType::InUse,
    ];

    /// The wire name (`"VECTOR6D"`, `"NOT_FOUND"`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Self::Bool => "BOOL",
            Self::Uint8 => "UINT8",
            Self::Uint32 => "UINT32",
            Self::Uint64 => "UINT64",
            Self::Int32 => "INT32",
            Self::Double => "DOUBLE",
            Self::Vector3d => "VECTOR3D",
            Self::Vector6d => "VECTOR6D",
            Self::Vector6Int32 => "VECTOR6INT32",
            Self::Vector6Uint32 => "VECTOR6UINT32",
            Self::NotFound => "NOT_FOUND",
            Self::InUse => "IN_USE",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|t| t.name() == name)
    }

    /// Bytes of one value on the wire; `None` for `NotFound` / `InUse`.
    pub fn wire_size(self) -> Option<usize> {
        Some(match self {
            Self::Bool | Self::Uint8 => 1,
            Self::Uint32 | Self::Int32 => 4,
            Self::Uint64 | Self::Double => 8,
            Self::Vector3d => 24,
            Self::Vector6d => 48,
            Self::Vector6Int32 | Self::Vector6Uint32 => 24,
            Self::NotFound | Self::InUse => return None,
        })
    }

    /// A type that carries data (not `NotFound` / `InUse`).
    pub fn is_data(self) -> bool {
        self.wire_size().is_some()
    }
}

impl fmt::Display for VarType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Bytes of one set of values of a recipe; `None` if a type carries no data.
pub fn wire_size(types: &[VarType]) -> Option<usize> {
    types.iter().map(|t| t.wire_size()).sum()
}

/// One value of a data package.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Value {
    Bool(bool),
    U8(u8),
    U32(u32),
    U64(u64),
    I32(i32),
    F64(f64),
    V3([f64; 3]),
    V6([f64; 6]),
    V6I32([i32; 6]),
    V6U32([u32; 6]),
}

impl Value {
    pub fn var_type(&self) -> VarType {
        match self {
            Self::Bool(_) => VarType::Bool,
            Self::U8(_) => VarType::Uint8,
            Self::U32(_) => VarType::Uint32,
            Self::U64(_) => VarType::Uint64,
            Self::I32(_) => VarType::Int32,
            Self::F64(_) => VarType::Double,
            Self::V3(_) => VarType::Vector3d,
            Self::V6(_) => VarType::Vector6d,
            Self::V6I32(_) => VarType::Vector6Int32,
            Self::V6U32(_) => VarType::Vector6Uint32,
        }
    }

    /// The zero (false, 0, 0.0, all-zero vector) value of a type.
    pub fn zero(ty: VarType) -> Option<Value> {
        Some(match ty {
            VarType::Bool => Self::Bool(false),
            VarType::Uint8 => Self::U8(0),
            VarType::Uint32 => Self::U32(0),
            VarType::Uint64 => Self::U64(0),
            VarType::Int32 => Self::I32(0),
            VarType::Double => Self::F64(0.0),
            VarType::Vector3d => Self::V3([0.0; 3]),
            VarType::Vector6d => Self::V6([0.0; 6]),
            VarType::Vector6Int32 => Self::V6I32([0; 6]),
            VarType::Vector6Uint32 => Self::V6U32([0; 6]),
            VarType::NotFound | VarType::InUse => return None,
        })
    }

    pub fn as_bool(&self) -> Option<bool> {
        match *self {
            Self::Bool(b) => Some(b),
            _ => None,
        }
    }
    pub fn as_f64(&self) -> Option<f64> {
        match *self {
            Self::F64(v) => Some(v),
            _ => None,
        }
    }
    pub fn as_i32(&self) -> Option<i32> {
        match *self {
            Self::I32(v) => Some(v),
            _ => None,
        }
    }
    pub fn as_u32(&self) -> Option<u32> {
        match *self {
            Self::U32(v) => Some(v),
            _ => None,
        }
    }
    pub fn as_u64(&self) -> Option<u64> {
        match *self {
            Self::U64(v) => Some(v),
            _ => None,
        }
    }
    pub fn as_v6(&self) -> Option<[f64; 6]> {
        match *self {
            Self::V6(v) => Some(v),
            _ => None,
        }
    }

    /// Appends the big-endian wire form.
    pub fn encode_into(&self, out: &mut Vec<u8>) {
        match self {
            Self::Bool(b) => out.push(u8::from(*b)),
            Self::U8(v) => out.push(*v),
            Self::U32(v) => out.extend_from_slice(&v.to_be_bytes()),
            Self::U64(v) => out.extend_from_slice(&v.to_be_bytes()),
            Self::I32(v) => out.extend_from_slice(&v.to_be_bytes()),
            Self::F64(v) => out.extend_from_slice(&v.to_be_bytes()),
            Self::V3(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            Self::V6(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            Self::V6I32(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            Self::V6U32(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
        }
    }
}

/// Checks values against a recipe's types (count and each type).
pub fn check_values(types: &[VarType], values: &[Value]) -> Result<(), RtdeError> {
    if types.len() != values.len() {
        return Err(RtdeError::ValueCount {
            expected: types.len(),
            got: values.len(),
        });
    }
    for (index, (t, v)) in types.iter().zip(values).enumerate() {
        if v.var_type() != *t {
            return Err(RtdeError::ValueType {
                index,
                expected: *t,
                got: v.var_type(),
            });
        }
    }
    Ok(())
}

/// Parses `prefix` + decimal index (no sign, no leading zeros) within `range`.
fn register_index(name: &str, prefix: &str, range: std::ops::RangeInclusive<u32>) -> bool {
    let Some(rest) = name.strip_prefix(prefix) else {
        return false;
    };
    if rest.is_empty()
        || rest.len() > 3
        || !rest.bytes().all(|b| b.is_ascii_digit())
        || (rest.len() > 1 && rest.starts_with('0'))
    {
        return false;
    }
    rest.parse::<u32>().is_ok_and(|i| range.contains(&i))
}

/// Register families: (prefix, index range, type, is an input).
const REGISTERS: [(&str, u32, u32, VarType, bool); 6] = [
    ("output_bit_register_", 64, 127, VarType::Bool, false),
    ("output_int_register_", 0, 47, VarType::Int32, false),
    ("output_double_register_", 0, 47, VarType::Double, false),
    ("input_bit_register_", 64, 127, VarType::Bool, true),
    ("input_int_register_", 0, 47, VarType::Int32, true),
    ("input_double_register_", 0, 47, VarType::Double, true),
];

/// The controller's named (non-register) variables: (name, type, is an input).
const NAMED: &[(&str, VarType, bool)] = {
    use VarType::*;
    &[
        // outputs
        ("timestamp", Double, false),
        ("target_q", Vector6d, false),
        ("target_qd", Vector6d, false),
        ("target_qdd", Vector6d, false),
        ("target_current", Vector6d, false),
        ("target_moment", Vector6d, false),
        ("actual_q", Vector6d, false),
        ("actual_qd", Vector6d, false),
        ("actual_current", Vector6d, false),
        ("joint_control_output", Vector6d, false),
        ("actual_TCP_pose", Vector6d, false),
        ("actual_TCP_speed", Vector6d, false),
        ("actual_TCP_force", Vector6d, false),
        ("target_TCP_pose", Vector6d, false),
        ("target_TCP_speed", Vector6d, false),
        ("actual_digital_input_bits", Uint64, false),
        ("joint_temperatures", Vector6d, false),
        ("actual_execution_time", Double, false),
        ("robot_mode", Int32, false),
        ("joint_mode", Vector6Int32, false),
        ("safety_mode", Int32, false),
        ("safety_status", Int32, false),
        ("actual_tool_accelerometer", Vector3d, false),
        ("speed_scaling", Double, false),
        ("target_speed_fraction", Double, false),
        ("actual_momentum", Double, false),
        ("actual_main_voltage", Double, false),
        ("actual_robot_voltage", Double, false),
        ("actual_robot_current", Double, false),
        ("actual_joint_voltage", Vector6d, false),
        ("actual_digital_output_bits", Uint64, false),
        ("runtime_state", Uint32, false),
        ("elbow_position", Vector3d, false),
        ("elbow_velocity", Vector3d, false),
        ("robot_status_bits", Uint32, false),
        ("safety_status_bits", Uint32, false),
        ("analog_io_types", Uint32, false),
        ("standard_analog_input0", Double, false),
        ("standard_analog_input1", Double, false),
        ("standard_analog_output0", Double, false),
        ("standard_analog_output1", Double, false),
        ("io_current", Double, false),
        ("euromap67_input_bits", Uint32, false),
        ("euromap67_output_bits", Uint32, false),
        ("euromap67_24V_voltage", Double, false),
        ("euromap67_24V_current", Double, false),
        ("tool_mode", Uint32, false),
        ("tool_analog_input_types", Uint32, false),
        ("tool_analog_input0", Double, false),
        ("tool_analog_input1", Double, false),
        ("tool_output_voltage", Int32, false),
        ("tool_output_current", Double, false),
        ("tool_temperature", Double, false),
        ("tcp_force_scalar", Double, false),
        ("output_bit_registers0_to_31", Uint32, false),
        ("output_bit_registers32_to_63", Uint32, false),
        ("payload", Double, false),
        ("payload_cog", Vector3d, false),
        ("payload_inertia", Vector6d, false),
        ("script_control_line", Uint32, false),
        ("ft_raw_wrench", Vector6d, false),
        // inputs
        ("speed_slider_mask", Uint32, true),
        ("speed_slider_fraction", Double, true),
        ("standard_digital_output_mask", Uint8, true),
        ("standard_digital_output", Uint8, true),
        ("configurable_digital_output_mask", Uint8, true),
        ("configurable_digital_output", Uint8, true),
        ("tool_digital_output_mask", Uint8, true),
        ("tool_digital_output", Uint8, true),
        ("standard_analog_output_mask", Uint8, true),
        ("standard_analog_output_type", Uint8, true),
        ("standard_analog_output_0", Double, true),
        ("standard_analog_output_1", Double, true),
        ("input_bit_registers0_to_31", Uint32, true),
        ("input_bit_registers32_to_63", Uint32, true),
        ("external_force_torque", Vector6d, true),
    ]
};

fn lookup(name: &str) -> Option<(VarType, bool)> {
    if let Some(&(_, t, input)) = NAMED.iter().find(|(n, _, _)| *n == name) {
        return Some((t, input));
    }
    REGISTERS
        .iter()
        .find(|(prefix, lo, hi, _, _)| register_index(name, prefix, *lo..=*hi))
        .map(|&(_, _, _, t, input)| (t, input))
}

/// Every variable name of the table that is not an input (named variables, then each register).
pub fn output_names() -> Vec<String> {
    table_names(false)
}

/// Every variable name a client may write in an input recipe.
pub fn input_names() -> Vec<String> {
    table_names(true)
}

fn table_names(inputs: bool) -> Vec<String> {
    let named = NAMED
        .iter()
        .filter(|(_, _, i)| *i == inputs)
        .map(|(n, _, _)| (*n).to_owned());
    let registers = REGISTERS
        .iter()
        .filter(|r| r.4 == inputs)
        .flat_map(|&(prefix, lo, hi, _, _)| (lo..=hi).map(move |i| format!("{prefix}{i}")));
    named.chain(registers).collect()
}

/// The controller's type of a variable (output or input), `None` if the controller does not
/// know the name.
pub fn variable_type(name: &str) -> Option<VarType> {
    lookup(name).map(|(t, _)| t)
}

/// Whether a client may write the variable in an input recipe.
pub fn is_input(name: &str) -> bool {
    lookup(name).is_some_and(|(_, input)| input)
}

/// Severity of a text message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u8)]
pub enum TextLevel {
    Exception = 0,
    Error = 1,
    Warning = 2,
    Info = 3,
}

impl TextLevel {
    pub fn from_u8(b: u8) -> Option<Self> {
        Some(match b {
            0 => Self::Exception,
            1 => Self::Error,
            2 => Self::Warning,
            3 => Self::Info,
            _ => return None,
        })
    }
}

/// The controller's software version.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ControllerVersion {
    pub major: u32,
    pub minor: u32,
    pub bugfix: u32,
    pub build: u32,
}

impl fmt::Display for ControllerVersion {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}.{}.{}.{}",
            self.major, self.minor, self.bugfix, self.build
        )
    }
}

/// Every RTDE v2 message, both directions.
#[derive(Debug, Clone, PartialEq)]
pub enum Packet {
    /// `V` to the controller.
    RequestProtocolVersion(u16),
    /// `V` from the controller: accepted.
    ProtocolVersionReply(bool),
    /// `v` to the controller.
    GetControllerVersion,
    /// `v` from the controller.
    ControllerVersion {
        major: u32,
        minor: u32,
        bugfix: u32,
        build: u32,
    },
    /// `M`, either direction (v2 layout).
    Text {
        message: String,
        source: String,
        level: TextLevel,
    },
    /// `O` to the controller.
    SetupOutputs { frequency: f64, names: Vec<String> },
    /// `O` from the controller.
    SetupOutputsReply { recipe_id: u8, types: Vec<VarType> },
    /// `I` to the controller.
    SetupInputs { names: Vec<String> },
    /// `I` from the controller.
    SetupInputsReply { recipe_id: u8, types: Vec<VarType> },
    /// `S` to the controller.
    Start,
    /// `S` from the controller: accepted.
    StartReply(bool),
    /// `P` to the controller.
    Pause,
    /// `P` from the controller: accepted.
    PauseReply(bool),
    /// `U`, either direction: input data to the controller, output data from it.
    Data { recipe_id: u8, values: Vec<Value> },
}

impl Packet {
    pub fn packet_type(&self) -> PacketType {
        match self {
            Self::RequestProtocolVersion(_) | Self::ProtocolVersionReply(_) => {
                PacketType::RequestProtocolVersion
            }
            Self::GetControllerVersion | Self::ControllerVersion { .. } => {
                PacketType::GetUrcontrolVersion
            }
            Self::Text { .. } => PacketType::TextMessage,
            Self::SetupOutputs { .. } | Self::SetupOutputsReply { .. } => PacketType::SetupOutputs,
            Self::SetupInputs { .. } | Self::SetupInputsReply { .. } => PacketType::SetupInputs,
            Self::Start | Self::StartReply(_) => PacketType::Start,
            Self::Pause | Self::PauseReply(_) => PacketType::Pause,
            Self::Data { .. } => PacketType::DataPackage,
        }
    }

    /// A short name for messages ("setup-outputs reply", ...).
    pub fn kind(&self) -> &'static str {
        match self {
            Self::RequestProtocolVersion(_) => "protocol-version request",
            Self::ProtocolVersionReply(_) => "protocol-version reply",
            Self::GetControllerVersion => "controller-version request",
            Self::ControllerVersion { .. } => "controller-version reply",
            Self::Text { .. } => "text message",
            Self::SetupOutputs { .. } => "setup-outputs request",
            Self::SetupOutputsReply { .. } => "setup-outputs reply",
            Self::SetupInputs { .. } => "setup-inputs request",
            Self::SetupInputsReply { .. } => "setup-inputs reply",
            Self::Start => "start request",
            Self::StartReply(_) => "start reply",
            Self::Pause => "pause request",
            Self::PauseReply(_) => "pause reply",
            Self::Data { .. } => "data package",
        }
    }

    /// The version a controller-version reply carries (`None` for any other packet).
    pub fn controller_version(&self) -> Option<ControllerVersion> {
        match *self {
            Self::ControllerVersion {
                major,
                minor,
                bugfix,
                build,
            } => Some(ControllerVersion {
                major,
                minor,
                bugfix,
                build,
            }),
            _ => None,
        }
    }
}

/// Recipe id → types, for decoding data packages of one direction.
#[derive(Debug, Clone, Default)]
pub struct RecipeBook {
    recipes: HashMap<u8, Vec<VarType>>,
}

impl RecipeBook {
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds (or replaces) a recipe; types must all carry data.
    pub fn insert(&mut self, recipe_id: u8, types: Vec<VarType>) -> Result<(), RtdeError> {
        if types.iter().any(|t| !t.is_data()) {
            return Err(RtdeError::UnusableRecipe(recipe_id));
        }
        self.recipes.insert(recipe_id, types);
        Ok(())
    }

    pub fn get(&self, recipe_id: u8) -> Option<&[VarType]> {
        self.recipes.get(&recipe_id).map(Vec::as_slice)
    }

    pub fn remove(&mut self, recipe_id: u8) -> Option<Vec<VarType>> {
        self.recipes.remove(&recipe_id)
    }

    pub fn len(&self) -> usize {
        self.recipes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.recipes.is_empty()
    }
}

fn push_names(out: &mut Vec<u8>, names: &[String]) -> Result<(), RtdeError> {
    let start = out.len();
    for (i, n) in names.iter().enumerate() {
        if n.is_empty() || n.contains(',') {
            return Err(RtdeError::InvalidName(n.clone()));
        }
        if i > 0 {
            out.push(b',');
        }
        out.extend_from_slice(n.as_bytes());
    }
    let len = out.len() - start;
    if len > MAX_NAMES_LEN {
        return Err(RtdeError::NamesTooLong(len));
    }
    Ok(())
}

fn push_types(out: &mut Vec<u8>, types: &[VarType]) {
    for (i, t) in types.iter().enumerate() {
        if i > 0 {
            out.push(b',');
        }
        out.extend_from_slice(t.name().as_bytes());
    }
}

fn push_short_str(out: &mut Vec<u8>, s: &str, field: &'static str) -> Result<(), RtdeError> {
    let len = u8::try_from(s.len()).map_err(|_| RtdeError::TextTooLong {
        field,
        len: s.len(),
    })?;
    out.push(len);
    out.extend_from_slice(s.as_bytes());
    Ok(())
}

fn check_frequency(f: f64) -> Result<(), RtdeError> {
    if f.is_finite() && f >= 0.0 {
        Ok(())
    } else {
        Err(RtdeError::InvalidFrequency(f))
    }
}

/// Encodes one packet, header included.
pub fn encode(p: &Packet) -> Result<Vec<u8>, RtdeError> {
    let mut out = vec![0, 0, p.packet_type() as u8];
    match p {
        Packet::RequestProtocolVersion(v) => out.extend_from_slice(&v.to_be_bytes()),
        Packet::ProtocolVersionReply(ok) | Packet::StartReply(ok) | Packet::PauseReply(ok) => {
            out.push(u8::from(*ok))
        }
        Packet::GetControllerVersion | Packet::Start | Packet::Pause => {}
        Packet::ControllerVersion {
            major,
            minor,
            bugfix,
            build,
        } => {
            for v in [major, minor, bugfix, build] {
                out.extend_from_slice(&v.to_be_bytes());
            }
        }
        Packet::Text {
            message,
            source,
            level,
        } => {
            push_short_str(&mut out, message, "message")?;
            push_short_str(&mut out, source, "source")?;
            out.push(*level as u8);
        }
        Packet::SetupOutputs { frequency, names } => {
            check_frequency(*frequency)?;
            out.extend_from_slice(&frequency.to_be_bytes());
            push_names(&mut out, names)?;
        }
        Packet::SetupInputs { names } => push_names(&mut out, names)?,
        Packet::SetupOutputsReply { recipe_id, types }
        | Packet::SetupInputsReply { recipe_id, types } => {
            out.push(*recipe_id);
            push_types(&mut out, types);
        }
        Packet::Data { recipe_id, values } => {
            out.push(*recipe_id);
            for v in values {
                v.encode_into(&mut out);
                if out.len() > MAX_PACKET {
                    break;
                }
            }
        }
    }
    if out.len() > MAX_PACKET {
        return Err(RtdeError::TooLong { size: out.len() });
    }
    let size = (out.len() as u16).to_be_bytes();
    out[..2].copy_from_slice(&size);
    Ok(out)
}

/// The header of a buffer: (declared size, type byte), if 3 bytes are there.
pub fn peek_header(buf: &[u8]) -> Option<(usize, u8)> {
    match buf {
        [a, b, t, ..] => Some((usize::from(u16::from_be_bytes([*a, *b])), *t)),
        _ => None,
    }
}

/// A cursor over a payload; every read is bounds-checked.
struct Cur<'a> {
    buf: &'a [u8],
    pos: usize,
    packet: &'static str,
}

impl<'a> Cur<'a> {
    fn new(buf: &'a [u8], packet: &'static str) -> Self {
        Self {
            buf,
            pos: 0,
            packet,
        }
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], RtdeError> {
        let end = self.pos.saturating_add(n);
        match self.buf.get(self.pos..end) {
            Some(s) => {
                self.pos = end;
                Ok(s)
            }
            None => Err(RtdeError::Truncated {
                packet: self.packet,
                needed: end,
                got: self.buf.len(),
            }),
        }
    }

    fn arr<const N: usize>(&mut self) -> Result<[u8; N], RtdeError> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }

    fn u8(&mut self) -> Result<u8, RtdeError> {
        Ok(self.arr::<1>()?[0])
    }
    fn u16(&mut self) -> Result<u16, RtdeError> {
        Ok(u16::from_be_bytes(self.arr()?))
    }
    fn u32(&mut self) -> Result<u32, RtdeError> {
        Ok(u32::from_be_bytes(self.arr()?))
    }
    fn u64(&mut self) -> Result<u64, RtdeError> {
        Ok(u64::from_be_bytes(self.arr()?))
    }
    fn i32(&mut self) -> Result<i32, RtdeError> {
        Ok(i32::from_be_bytes(self.arr()?))
    }
    fn f64(&mut self) -> Result<f64, RtdeError> {
        Ok(f64::from_be_bytes(self.arr()?))
    }

    fn flag(&mut self) -> Result<bool, RtdeError> {
        match self.u8()? {
            0 => Ok(false),
            1 => Ok(true),
            value => Err(RtdeError::InvalidFlag {
                packet: self.packet,
                value,
            }),
        }
    }

    fn rest(&mut self) -> &'a [u8] {
        let s = self.buf.get(self.pos..).unwrap_or(&[]);
        self.pos = self.buf.len();
        s
    }

    fn short_str(&mut self, field: &'static str) -> Result<String, RtdeError> {
        let n = usize::from(self.u8()?);
        let bytes = self.take(n)?;
        utf8(bytes, field).map(str::to_owned)
    }

    fn value(&mut self, t: VarType) -> Result<Value, RtdeError> {
        Ok(match t {
            VarType::Bool => match self.u8()? {
                0 => Value::Bool(false),
                1 => Value::Bool(true),
                b => return Err(RtdeError::InvalidBool(b)),
            },
            VarType::Uint8 => Value::U8(self.u8()?),
            VarType::Uint32 => Value::U32(self.u32()?),
            VarType::Uint64 => Value::U64(self.u64()?),
            VarType::Int32 => Value::I32(self.i32()?),
            VarType::Double => Value::F64(self.f64()?),
            VarType::Vector3d => Value::V3([self.f64()?, self.f64()?, self.f64()?]),
            VarType::Vector6d => {
                let mut v = [0.0; 6];
                for x in &mut v {
                    *x = self.f64()?;
                }
                Value::V6(v)
            }
            VarType::Vector6Int32 => {
                let mut v = [0; 6];
                for x in &mut v {
                    *x = self.i32()?;
                }
                Value::V6I32(v)
            }
            VarType::Vector6Uint32 => {
                let mut v = [0; 6];
                for x in &mut v {
                    *x = self.u32()?;
                }
                Value::V6U32(v)
            }
            // Recipes with these are refused by RecipeBook::insert; kept total.
            VarType::NotFound | VarType::InUse => {
                return Err(RtdeError::UnknownTypeName(t.name().to_owned()))
            }
        })
    }

    fn finish(&self) -> Result<(), RtdeError> {
        if self.pos == self.buf.len() {
            Ok(())
        } else {
            Err(RtdeError::TrailingBytes {
                packet: self.packet,
                expected: self.pos,
                got: self.buf.len(),
            })
        }
    }
}

fn utf8<'a>(bytes: &'a [u8], field: &'static str) -> Result<&'a str, RtdeError> {
    std::str::from_utf8(bytes).map_err(|_| RtdeError::InvalidUtf8 { field })
}

/// A recipe's comma-separated names, as a controller reads them: one trailing comma is
/// ignored (`ur_rtde` ends every recipe with one, and PolyScope accepts it); an empty name
/// between two commas is kept as `""`, which no variable has, so the server answers
/// `NOT_FOUND` for it instead of dropping the connection.
fn split_names(bytes: &[u8]) -> Result<Vec<String>, RtdeError> {
    if bytes.len() > MAX_NAMES_LEN {
        return Err(RtdeError::NamesTooLong(bytes.len()));
    }
    let s = utf8(bytes, "variable names")?;
    let s = s.strip_suffix(',').unwrap_or(s);
    if s.is_empty() {
        return Ok(Vec::new());
    }
    Ok(s.split(',').map(str::to_owned).collect())
}

/// A reply's comma-separated types (one trailing comma tolerated, as in [`split_names`]).
fn split_types(bytes: &[u8]) -> Result<Vec<VarType>, RtdeError> {
    let s = utf8(bytes, "variable types")?;
    let s = s.strip_suffix(',').unwrap_or(s);
    if s.is_empty() {
        return Ok(Vec::new());
    }
    s.split(',')
        .map(|n| VarType::from_name(n).ok_or_else(|| RtdeError::UnknownTypeName(n.to_owned())))
        .collect()
}

fn decode_payload(
    ty: PacketType,
    payload: &[u8],
    dir: Direction,
    recipes: &RecipeBook,
) -> Result<Packet, RtdeError> {
    use Direction::*;
    let name = ty.name();
    let mut c = Cur::new(payload, name);
    let p = match (ty, dir) {
        (PacketType::RequestProtocolVersion, ToController) => {
            Packet::RequestProtocolVersion(c.u16()?)
        }
        (PacketType::RequestProtocolVersion, FromController) => {
            Packet::ProtocolVersionReply(c.flag()?)
        }
        (PacketType::GetUrcontrolVersion, ToController) => Packet::GetControllerVersion,
        (PacketType::GetUrcontrolVersion, FromController) => Packet::ControllerVersion {
            major: c.u32()?,
            minor: c.u32()?,
            bugfix: c.u32()?,
            build: c.u32()?,
        },
        (PacketType::TextMessage, _) => {
            let message = c.short_str("text message")?;
            let source = c.short_str("text source")?;
            let b = c.u8()?;
            let level = TextLevel::from_u8(b).ok_or(RtdeError::InvalidTextLevel(b))?;
            Packet::Text {
                message,
                source,
                level,
            }
        }
        (PacketType::SetupOutputs, ToController) => {
            let frequency = c.f64()?;
            check_frequency(frequency)?;
            Packet::SetupOutputs {
                frequency,
                names: split_names(c.rest())?,
            }
        }
        (PacketType::SetupInputs, ToController) => Packet::SetupInputs {
            names: split_names(c.rest())?,
        },
        (PacketType::SetupOutputs, FromController) => Packet::SetupOutputsReply {
            recipe_id: c.u8()?,
            types: split_types(c.rest())?,
        },
        (PacketType::SetupInputs, FromController) => Packet::SetupInputsReply {
            recipe_id: c.u8()?,
            types: split_types(c.rest())?,
        },
        (PacketType::Start, ToController) => Packet::Start,
        (PacketType::Start, FromController) => Packet::StartReply(c.flag()?),
        (PacketType::Pause, ToController) => Packet::Pause,
        (PacketType::Pause, FromController) => Packet::PauseReply(c.flag()?),
        (PacketType::DataPackage, _) => {
            let recipe_id = c.u8()?;
            let types = recipes
                .get(recipe_id)
                .ok_or(RtdeError::UnknownRecipe(recipe_id))?;
            let expected = wire_size(types).ok_or(RtdeError::UnusableRecipe(recipe_id))? + 1;
            if payload.len() != expected {
                return Err(RtdeError::DataSize {
                    recipe_id,
                    expected,
                    got: payload.len(),
                });
            }
            let values = types
                .iter()
                .map(|t| c.value(*t))
                .collect::<Result<Vec<_>, _>>()?;
            Packet::Data { recipe_id, values }
        }
    };
    c.finish()?;
    Ok(p)
}

/// Decodes the first packet of `buf`.
///
/// `Ok(None)`: more bytes are needed (fewer than 3, or fewer than the declared size).
/// `Ok(Some((packet, n)))`: the packet took the first `n` bytes. Errors for a header that can
/// never become valid (size < 3, unknown type) come as soon as the header is there; errors in
/// the payload once the whole packet is. Never reads past the declared size.
pub fn decode(
    buf: &[u8],
    dir: Direction,
    recipes: &RecipeBook,
) -> Result<Option<(Packet, usize)>, RtdeError> {
    let Some((size, ty)) = peek_header(buf) else {
        return Ok(None);
    };
    if size < HEADER_LEN {
        return Err(RtdeError::BadSize { size });
    }
    let ty = PacketType::from_u8(ty).ok_or(RtdeError::UnknownType(ty))?;
    let Some(payload) = buf.get(HEADER_LEN..size) else {
        return Ok(None);
    };
    decode_payload(ty, payload, dir, recipes).map(|p| Some((p, size)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn book() -> RecipeBook {
        let mut b = RecipeBook::new();
        b.insert(1, vec![VarType::Double, VarType::Vector6d])
            .unwrap();
        b.insert(
            2,
            vec![
                VarType::Bool,
                VarType::Uint8,
                VarType::Uint32,
                VarType::Uint64,
                VarType::Int32,
                VarType::Vector3d,
                VarType::Vector6Int32,
                VarType::Vector6Uint32,
            ],
        )
        .unwrap();
        b.insert(3, vec![VarType::Int32]).unwrap();
        b
    }

    fn hex(s: &str) -> Vec<u8> {
        s.split_whitespace()
            .map(|h| u8::from_str_radix(h, 16).unwrap())
            .collect()
    }

    /// Encodes `p`, compares with `bytes`, decodes `bytes` back (also with trailing garbage).
    fn check(p: Packet, dir: Direction, bytes: &[u8]) {
        let b = book();
        assert_eq!(encode(&p).unwrap(), bytes, "encode {p:?}");
        assert_eq!(
            decode(bytes, dir, &b).unwrap(),
            Some((p.clone(), bytes.len()))
        );
        let mut more = bytes.to_vec();
        more.extend_from_slice(&[0xde, 0xad, 0xbe, 0xef]);
        assert_eq!(decode(&more, dir, &b).unwrap(), Some((p, bytes.len())));
        for k in 0..bytes.len() {
            assert_eq!(decode(&bytes[..k], dir, &b).unwrap(), None, "prefix {k}");
        }
    }

    #[test]
    fn request_protocol_version() {
        use Direction::*;
        check(
            Packet::RequestProtocolVersion(2),
            ToController,
            &hex("00 05 56 00 02"),
        );
        check(
            Packet::ProtocolVersionReply(true),
            FromController,
            &hex("00 04 56 01"),
        );
        check(
            Packet::ProtocolVersionReply(false),
            FromController,
            &hex("00 04 56 00"),
        );
    }

    /// The controller-version reply of 5.11.1.108.
    fn version_5_11_1_108() -> Packet {
        Packet::ControllerVersion {
            major: 5,
            minor: 11,
            bugfix: 1,
            build: 108,
        }
    }

    #[test]
    fn controller_version() {
        use Direction::*;
        check(Packet::GetControllerVersion, ToController, &hex("00 03 76"));
        // 5.11.1.108: 108 = 0x6c.
        check(
            version_5_11_1_108(),
            FromController,
            &hex("00 13 76 00 00 00 05 00 00 00 0b 00 00 00 01 00 00 00 6c"),
        );
    }

    #[test]
    fn text_message() {
        // "hi" from "RTDE", level WARNING, in both directions.
        let bytes = hex("00 0c 4d 02 68 69 04 52 54 44 45 02");
        let p = Packet::Text {
            message: "hi".into(),
            source: "RTDE".into(),
            level: TextLevel::Warning,
        };
        check(p.clone(), Direction::ToController, &bytes);
        check(p, Direction::FromController, &bytes);
        check(
            Packet::Text {
                message: String::new(),
                source: String::new(),
                level: TextLevel::Exception,
            },
            Direction::FromController,
            &hex("00 06 4d 00 00 00"),
        );
        let b = book();
        // level 4
        assert!(matches!(
            decode(&hex("00 06 4d 00 00 04"), Direction::FromController, &b),
            Err(RtdeError::InvalidTextLevel(4))
        ));
        // message length points past the payload
        assert!(matches!(
            decode(&hex("00 06 4d 05 00 00"), Direction::FromController, &b),
            Err(RtdeError::Truncated { .. })
        ));
        // invalid UTF-8
        assert!(matches!(
            decode(&hex("00 07 4d 01 ff 00 03"), Direction::FromController, &b),
            Err(RtdeError::InvalidUtf8 { .. })
        ));
        // level byte missing / one too many
        assert!(matches!(
            decode(&hex("00 05 4d 00 00"), Direction::FromController, &b),
            Err(RtdeError::Truncated { .. })
        ));
        assert!(matches!(
            decode(&hex("00 07 4d 00 00 03 00"), Direction::FromController, &b),
            Err(RtdeError::TrailingBytes { .. })
        ));
        let long = "x".repeat(256);
        assert!(matches!(
            encode(&Packet::Text {
                message: long.clone(),
                source: "s".into(),
                level: TextLevel::Info
            }),
            Err(RtdeError::TextTooLong {
                field: "message",
                len: 256
            })
        ));
        assert!(matches!(
            encode(&Packet::Text {
                message: "m".into(),
                source: long,
                level: TextLevel::Info
            }),
            Err(RtdeError::TextTooLong {
                field: "source",
                ..
            })
        ));
        assert!(encode(&Packet::Text {
            message: "x".repeat(255),
            source: "y".repeat(255),
            level: TextLevel::Info
        })
        .is_ok());
    }

    #[test]
    fn setup_outputs() {
        // "timestamp,actual_q" at 500 Hz: 3 + 8 + 18 = 29 = 0x1d bytes.
        let mut bytes = hex("00 1d 4f 40 7f 40 00 00 00 00 00");
        bytes.extend_from_slice(b"timestamp,actual_q");
        check(
            Packet::SetupOutputs {
                frequency: 500.0,
                names: vec!["timestamp".into(), "actual_q".into()],
            },
            Direction::ToController,
            &bytes,
        );
        // Reply: recipe 1, "DOUBLE,VECTOR6D" (15 bytes) = 3 + 1 + 15 = 19.
        let mut reply = hex("00 13 4f 01");
        reply.extend_from_slice(b"DOUBLE,VECTOR6D");
        check(
            Packet::SetupOutputsReply {
                recipe_id: 1,
                types: vec![VarType::Double, VarType::Vector6d],
            },
            Direction::FromController,
            &reply,
        );
        // NOT_FOUND in a reply.
        let mut nf = hex("00 1a 4f 00");
        nf.extend_from_slice(b"DOUBLE,NOT_FOUND,INT32");
        check(
            Packet::SetupOutputsReply {
                recipe_id: 0,
                types: vec![VarType::Double, VarType::NotFound, VarType::Int32],
            },
            Direction::FromController,
            &nf,
        );
        let b = book();
        // NaN frequency (7ff8...)
        let mut nan = hex("00 0c 4f 7f f8 00 00 00 00 00 00");
        nan.push(b'a');
        assert!(matches!(
            decode(&nan, Direction::ToController, &b),
            Err(RtdeError::InvalidFrequency(_))
        ));
        assert!(matches!(
            encode(&Packet::SetupOutputs {
                frequency: f64::NAN,
                names: vec!["a".into()]
            }),
            Err(RtdeError::InvalidFrequency(_))
        ));
        assert!(matches!(
            encode(&Packet::SetupOutputs {
                frequency: -1.0,
                names: vec!["a".into()]
            }),
            Err(RtdeError::InvalidFrequency(_))
        ));
        // frequency cut short
        assert!(matches!(
            decode(&hex("00 07 4f 40 7f 40 00"), Direction::ToController, &b),
            Err(RtdeError::Truncated { .. })
        ));
        // A trailing comma (ur_rtde's recipes) is ignored; an inner empty name is kept, for
        // the server to answer NOT_FOUND.
        let mut trailing = hex("00 0f 4f 40 7f 40 00 00 00 00 00");
        trailing.extend_from_slice(b"a,b,");
        assert_eq!(
            decode(&trailing, Direction::ToController, &b)
                .unwrap()
                .map(|(p, _)| p),
            Some(Packet::SetupOutputs {
                frequency: 500.0,
                names: vec!["a".into(), "b".into()]
            })
        );
        let mut inner = hex("00 0f 4f 40 7f 40 00 00 00 00 00");
        inner.extend_from_slice(b"a,,b");
        assert_eq!(
            decode(&inner, Direction::ToController, &b)
                .unwrap()
                .map(|(p, _)| p),
            Some(Packet::SetupOutputs {
                frequency: 500.0,
                names: vec!["a".into(), "".into(), "b".into()]
            })
        );
        let mut comma = hex("00 04 49");
        comma.extend_from_slice(b",");
        assert_eq!(
            decode(&comma, Direction::ToController, &b)
                .unwrap()
                .map(|(p, _)| p),
            Some(Packet::SetupInputs { names: vec![] })
        );
        // A reply's types with a trailing comma.
        let mut types = hex("00 0b 4f 01");
        types.extend_from_slice(b"DOUBLE,");
        assert_eq!(
            decode(&types, Direction::FromController, &b)
                .unwrap()
                .map(|(p, _)| p),
            Some(Packet::SetupOutputsReply {
                recipe_id: 1,
                types: vec![VarType::Double]
            })
        );
        // unknown type name in a reply
        let mut unk = hex("00 08 4f 01");
        unk.extend_from_slice(b"REAL");
        assert!(matches!(
            decode(&unk, Direction::FromController, &b),
            Err(RtdeError::UnknownTypeName(ref n)) if n == "REAL"
        ));
        for bad in ["", "a,b"] {
            assert!(matches!(
                encode(&Packet::SetupOutputs {
                    frequency: 1.0,
                    names: vec![bad.into()]
                }),
                Err(RtdeError::InvalidName(_))
            ));
        }
        let many: Vec<String> = (0..300)
            .map(|i| format!("output_int_register_{i}"))
            .collect();
        assert!(matches!(
            encode(&Packet::SetupOutputs {
                frequency: 1.0,
                names: many
            }),
            Err(RtdeError::NamesTooLong(_))
        ));
    }

    #[test]
    fn setup_inputs() {
        let names = "input_int_register_24,input_double_register_24";
        let mut bytes = vec![0, (3 + names.len()) as u8, b'I'];
        bytes.extend_from_slice(names.as_bytes());
        check(
            Packet::SetupInputs {
                names: vec![
                    "input_int_register_24".into(),
                    "input_double_register_24".into(),
                ],
            },
            Direction::ToController,
            &bytes,
        );
        let mut reply = hex("00 16 49 02");
        reply.extend_from_slice(b"INT32,IN_USE,UINT8");
        check(
            Packet::SetupInputsReply {
                recipe_id: 2,
                types: vec![VarType::Int32, VarType::InUse, VarType::Uint8],
            },
            Direction::FromController,
            &reply,
        );
    }

    #[test]
    fn start_pause() {
        use Direction::*;
        check(Packet::Start, ToController, &hex("00 03 53"));
        check(
            Packet::StartReply(true),
            FromController,
            &hex("00 04 53 01"),
        );
        check(
            Packet::StartReply(false),
            FromController,
            &hex("00 04 53 00"),
        );
        check(Packet::Pause, ToController, &hex("00 03 50"));
        check(
            Packet::PauseReply(true),
            FromController,
            &hex("00 04 50 01"),
        );
        let b = book();
        assert!(matches!(
            decode(&hex("00 04 53 02"), FromController, &b),
            Err(RtdeError::InvalidFlag { value: 2, .. })
        ));
        assert!(matches!(
            decode(&hex("00 03 53"), FromController, &b),
            Err(RtdeError::Truncated { .. })
        ));
        assert!(matches!(
            decode(&hex("00 04 53 01"), ToController, &b),
            Err(RtdeError::TrailingBytes { .. })
        ));
    }

    #[test]
    fn data_package() {
        // Recipe 1: DOUBLE 1.5 (3f f8 ...) and VECTOR6D [0, 1, -2, 0.5, 0, 1e300]: 3+1+8+48 = 60.
        let v6 = [0.0, 1.0, -2.0, 0.5, 0.0, 1e300];
        let mut bytes = hex("00 3c 55 01 3f f8 00 00 00 00 00 00");
        bytes.extend(hex("00 00 00 00 00 00 00 00"));
        bytes.extend(hex("3f f0 00 00 00 00 00 00"));
        bytes.extend(hex("c0 00 00 00 00 00 00 00"));
        bytes.extend(hex("3f e0 00 00 00 00 00 00"));
        bytes.extend(hex("00 00 00 00 00 00 00 00"));
        bytes.extend(1e300f64.to_be_bytes());
        let p = Packet::Data {
            recipe_id: 1,
            values: vec![Value::F64(1.5), Value::V6(v6)],
        };
        check(p.clone(), Direction::FromController, &bytes);
        check(p, Direction::ToController, &bytes);
        let b = book();
        // Unknown recipe.
        assert!(matches!(
            decode(
                &hex("00 08 55 09 00 00 00 00"),
                Direction::FromController,
                &b
            ),
            Err(RtdeError::UnknownRecipe(9))
        ));
        // One byte short / long for recipe 3 (INT32).
        assert!(matches!(
            decode(&hex("00 07 55 03 00 00 00"), Direction::FromController, &b),
            Err(RtdeError::DataSize {
                recipe_id: 3,
                expected: 5,
                got: 4
            })
        ));
        assert!(matches!(
            decode(
                &hex("00 09 55 03 00 00 00 00 00"),
                Direction::FromController,
                &b
            ),
            Err(RtdeError::DataSize { got: 6, .. })
        ));
        // Empty payload.
        assert!(matches!(
            decode(&hex("00 03 55"), Direction::FromController, &b),
            Err(RtdeError::Truncated { .. })
        ));
    }

    #[test]
    fn every_value_encoding() {
        // Recipe 2: BOOL, UINT8, UINT32, UINT64, INT32, VECTOR3D, VECTOR6INT32, VECTOR6UINT32.
        let values = vec![
            Value::Bool(true),
            Value::U8(0xab),
            Value::U32(0x0102_0304),
            Value::U64(0x0102_0304_0506_0708),
            Value::I32(-2),
            Value::V3([1.0, -1.0, 2.0]),
            Value::V6I32([-1, 0, 1, 2, i32::MIN, i32::MAX]),
            Value::V6U32([0, 1, 2, 3, 4, u32::MAX]),
        ];
        let mut payload = hex("02 01 ab 01 02 03 04 01 02 03 04 05 06 07 08 ff ff ff fe");
        payload.extend(hex("3f f0 00 00 00 00 00 00 bf f0 00 00 00 00 00 00"));
        payload.extend(hex("40 00 00 00 00 00 00 00"));
        payload.extend(hex("ff ff ff ff 00 00 00 00 00 00 00 01 00 00 00 02"));
        payload.extend(hex("80 00 00 00 7f ff ff ff"));
        payload.extend(hex("00 00 00 00 00 00 00 01 00 00 00 02 00 00 00 03"));
        payload.extend(hex("00 00 00 04 ff ff ff ff"));
        let mut bytes = vec![0, (payload.len() + 3) as u8, b'U'];
        bytes.extend(payload);
        check(
            Packet::Data {
                recipe_id: 2,
                values,
            },
            Direction::FromController,
            &bytes,
        );
        // Sizes and names of every type.
        for t in VarType::ALL {
            assert_eq!(VarType::from_name(t.name()), Some(t));
            if let Some(z) = Value::zero(t) {
                let mut out = Vec::new();
                z.encode_into(&mut out);
                assert_eq!(Some(out.len()), t.wire_size(), "{t}");
                assert_eq!(z.var_type(), t);
            } else {
                assert!(t.wire_size().is_none());
            }
        }
        assert_eq!(VarType::from_name("double"), None);
        // A BOOL byte of 2.
        let mut bb = RecipeBook::new();
        bb.insert(4, vec![VarType::Bool]).unwrap();
        assert!(matches!(
            decode(&hex("00 05 55 04 02"), Direction::FromController, &bb),
            Err(RtdeError::InvalidBool(2))
        ));
        assert!(bb.insert(5, vec![VarType::NotFound]).is_err());
    }

    #[test]
    fn header_errors() {
        let b = book();
        for dir in [Direction::ToController, Direction::FromController] {
            assert!(matches!(
                decode(&hex("00 02 56"), dir, &b),
                Err(RtdeError::BadSize { size: 2 })
            ));
            assert!(matches!(
                decode(&hex("00 00 56"), dir, &b),
                Err(RtdeError::BadSize { size: 0 })
            ));
            assert!(matches!(
                decode(&hex("00 03 52"), dir, &b),
                Err(RtdeError::UnknownType(b'R'))
            ));
            // A huge declared size needs more bytes, it is not an error.
            assert!(matches!(decode(&hex("ff ff 55 01"), dir, &b), Ok(None)));
            assert!(matches!(decode(&[], dir, &b), Ok(None)));
        }
        let data = Packet::Data {
            recipe_id: 1,
            values: vec![Value::V6([0.0; 6]); 1400],
        };
        assert!(matches!(encode(&data), Err(RtdeError::TooLong { .. })));
    }

    #[test]
    fn variable_table() {
        use VarType::*;
        let expect = [
            ("timestamp", Double),
            ("target_q", Vector6d),
            ("actual_q", Vector6d),
            ("actual_qd", Vector6d),
            ("target_TCP_pose", Vector6d),
            ("actual_TCP_pose", Vector6d),
            ("actual_TCP_speed", Vector6d),
            ("actual_TCP_force", Vector6d),
            ("robot_mode", Int32),
            ("joint_mode", Vector6Int32),
            ("safety_mode", Int32),
            ("safety_status", Int32),
            ("runtime_state", Uint32),
            ("speed_scaling", Double),
            ("target_speed_fraction", Double),
            ("actual_digital_input_bits", Uint64),
            ("actual_digital_output_bits", Uint64),
            ("output_int_register_0", Int32),
            ("output_int_register_47", Int32),
            ("output_double_register_24", Double),
            ("output_bit_register_64", Bool),
            ("output_bit_register_127", Bool),
            ("input_int_register_24", Int32),
            ("input_double_register_47", Double),
            ("input_bit_register_100", Bool),
            ("speed_slider_mask", Uint32),
            ("speed_slider_fraction", Double),
            ("standard_digital_output_mask", Uint8),
            ("standard_digital_output", Uint8),
            ("elbow_position", Vector3d),
        ];
        for (n, t) in expect {
            assert_eq!(variable_type(n), Some(t), "{n}");
        }
        for n in [
            "output_int_register_48",
            "output_bit_register_63",
            "output_bit_register_128",
            "input_int_register_024",
            "input_int_register_",
            "input_int_register_+1",
            "input_double_register_-0",
            "actual_tcp_pose",
            "",
            "nope",
        ] {
            assert_eq!(variable_type(n), None, "{n}");
        }
        assert!(is_input("input_int_register_24"));
        assert!(is_input("input_double_register_29"));
        assert!(is_input("speed_slider_fraction"));
        assert!(is_input("standard_digital_output"));
        assert!(!is_input("output_int_register_24"));
        assert!(!is_input("actual_q"));
        assert!(!is_input("nope"));
    }

    #[test]
    fn check_values_reports_count_and_type() {
        let t = [VarType::Double, VarType::Int32];
        assert!(check_values(&t, &[Value::F64(1.0), Value::I32(1)]).is_ok());
        assert!(matches!(
            check_values(&t, &[Value::F64(1.0)]),
            Err(RtdeError::ValueCount {
                expected: 2,
                got: 1
            })
        ));
        assert!(matches!(
            check_values(&t, &[Value::F64(1.0), Value::U32(1)]),
            Err(RtdeError::ValueType {
                index: 1,
                expected: VarType::Int32,
                got: VarType::Uint32
            })
        ));
    }

    use crate::util::rng::SplitMix64 as Rng;

    fn valid_packets() -> Vec<(Packet, Direction)> {
        use Direction::*;
        let text = |m: &str, s: &str, l| Packet::Text {
            message: m.into(),
            source: s.into(),
            level: l,
        };
        vec![
            (Packet::RequestProtocolVersion(2), ToController),
            (Packet::ProtocolVersionReply(true), FromController),
            (Packet::GetControllerVersion, ToController),
            (version_5_11_1_108(), FromController),
            (text("hello", "RTDE", TextLevel::Info), FromController),
            (text("é", "", TextLevel::Exception), ToController),
            (
                Packet::SetupOutputs {
                    frequency: 500.0,
                    names: vec!["timestamp".into(), "actual_q".into()],
                },
                ToController,
            ),
            (
                Packet::SetupOutputsReply {
                    recipe_id: 1,
                    types: vec![VarType::Double, VarType::Vector6d],
                },
                FromController,
            ),
            (
                Packet::SetupInputs {
                    names: vec!["input_int_register_24".into()],
                },
                ToController,
            ),
            (
                Packet::SetupInputsReply {
                    recipe_id: 1,
                    types: vec![VarType::InUse, VarType::NotFound],
                },
                FromController,
            ),
            (Packet::Start, ToController),
            (Packet::StartReply(false), FromController),
            (Packet::Pause, ToController),
            (Packet::PauseReply(true), FromController),
            (
                Packet::Data {
                    recipe_id: 1,
                    values: vec![Value::F64(0.25), Value::V6([1.0; 6])],
                },
                FromController,
            ),
            (
                Packet::Data {
                    recipe_id: 3,
                    values: vec![Value::I32(7)],
                },
                ToController,
            ),
            (
                Packet::Data {
                    recipe_id: 2,
                    values: vec![
                        Value::Bool(false),
                        Value::U8(1),
                        Value::U32(2),
                        Value::U64(3),
                        Value::I32(-4),
                        Value::V3([0.5; 3]),
                        Value::V6I32([-6; 6]),
                        Value::V6U32([6; 6]),
                    ],
                },
                FromController,
            ),
        ]
    }

    /// Checks the contract of `decode` on one buffer and direction.
    fn check_consistent(buf: &[u8], dir: Direction, b: &RecipeBook, rng: &mut Rng) {
        let r = decode(buf, dir, b);
        let header = peek_header(buf);
        match r {
            Ok(Some((p, n))) => {
                let (size, _) = header.unwrap();
                assert_eq!(n, size);
                assert!(n >= HEADER_LEN && n <= buf.len());
                // Canonical: the packet re-encodes to exactly the bytes it came from, except for
                // what decoding tolerates in a name or type list (a trailing comma; an empty
                // name, which cannot be encoded): then the re-encoding decodes to the packet.
                match encode(&p) {
                    Ok(bytes) if bytes == buf[..n] => {}
                    Ok(bytes) => {
                        assert!(buf[..n].ends_with(b","), "{p:?}");
                        let again = decode(&bytes, dir, b).unwrap().unwrap().0;
                        assert_eq!(format!("{again:?}"), format!("{p:?}"));
                    }
                    Err(RtdeError::InvalidName(name)) => assert!(name.is_empty(), "{p:?}"),
                    Err(e) => panic!("{p:?} does not re-encode: {e}"),
                }
                // Alone, and followed by anything, it decodes the same.
                let alone = decode(&buf[..n], dir, b).unwrap().unwrap();
                // (Debug, not ==: a data package may hold NaN.)
                assert_eq!(format!("{:?}", alone.0), format!("{p:?}"));
                let k = rng.below(n);
                assert!(matches!(decode(&buf[..k], dir, b), Ok(None)));
            }
            Ok(None) => {
                if let Some((size, ty)) = header {
                    assert!(size >= HEADER_LEN && size > buf.len());
                    assert!(PacketType::from_u8(ty).is_some());
                } else {
                    assert!(buf.len() < HEADER_LEN);
                }
                // Any prefix also needs more bytes.
                let k = rng.below(buf.len() + 1);
                assert!(matches!(decode(&buf[..k], dir, b), Ok(None)));
            }
            Err(_) => {
                let (size, _) = header.unwrap();
                // The error is a property of the bytes there: more bytes do not cure it.
                let mut more = buf.to_vec();
                let g = rng.below(8) + 1;
                more.extend(rng.bytes(g));
                assert!(decode(&more, dir, b).is_err());
                if size >= HEADER_LEN && size <= buf.len() {
                    assert!(decode(&buf[..size], dir, b).is_err());
                }
            }
        }
    }

    #[test]
    fn decode_never_panics_and_is_consistent() {
        let b = book();
        let mut rng = Rng::new(0x5eed_1234_abcd_0001);
        let valid: Vec<(Packet, Vec<u8>, Direction)> = valid_packets()
            .into_iter()
            .map(|(p, d)| {
                let e = encode(&p).unwrap();
                (p, e, d)
            })
            .collect();
        // A valid packet followed by garbage decodes the packet.
        for (p, e, d) in &valid {
            for _ in 0..20 {
                let mut buf = e.clone();
                let g = rng.below(40);
                buf.extend(rng.bytes(g));
                assert_eq!(
                    decode(&buf, *d, &b).unwrap(),
                    Some((p.clone(), e.len())),
                    "{p:?}"
                );
            }
        }
        let mut outcomes = [0usize; 3];
        for i in 0..20_000 {
            let (_, base, _) = &valid[rng.below(valid.len())];
            let mut buf = base.clone();
            match i % 8 {
                // truncation
                0 => buf.truncate(rng.below(buf.len() + 1)),
                // bit flips
                1 => {
                    for _ in 0..1 + rng.below(3) {
                        let at = rng.below(buf.len());
                        buf[at] ^= 1 << rng.below(8);
                    }
                }
                // wrong size field, small or large
                2 => {
                    let s = (base.len() as i64 + rng.below(9) as i64 - 4).max(0) as u16;
                    buf[..2].copy_from_slice(&s.to_be_bytes());
                }
                // huge size
                3 => {
                    let s = 0xff00 | rng.next_u64() as u16;
                    buf[..2].copy_from_slice(&s.to_be_bytes());
                    let extra = rng.below(300);
                    buf.extend(rng.bytes(extra));
                }
                // random bytes
                4 => {
                    let n = rng.below(80);
                    buf = rng.bytes(n);
                }
                // random payload behind a valid header
                5 => {
                    let n = rng.below(70);
                    buf = vec![0, (n + 3) as u8, b"VvMUOISP"[rng.below(8)]];
                    buf.extend(rng.bytes(n));
                }
                // two packets back to back, then garbage
                6 => {
                    let (_, other, _) = &valid[rng.below(valid.len())];
                    buf.extend_from_slice(other);
                    let g = rng.below(10);
                    buf.extend(rng.bytes(g));
                }
                // byte overwrites in the payload
                _ => {
                    for _ in 0..1 + rng.below(4) {
                        let at = rng.below(buf.len());
                        buf[at] = rng.next_u64() as u8;
                    }
                }
            }
            for dir in [Direction::ToController, Direction::FromController] {
                match decode(&buf, dir, &b) {
                    Ok(Some(_)) => outcomes[0] += 1,
                    Ok(None) => outcomes[1] += 1,
                    Err(_) => outcomes[2] += 1,
                }
                check_consistent(&buf, dir, &b, &mut rng);
            }
        }
        // The generator exercises all three outcomes.
        assert!(outcomes.iter().all(|&n| n > 1000), "{outcomes:?}");
    }
}

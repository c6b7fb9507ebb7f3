//! fram-deploy's robot stack: the policy on two UR e-Series arms (one controller per arm), and a
//! simulator of the controller side that speaks the same protocols on loopback.
//!
//! | module | owns |
//! |---|---|
//! | [`rtde`] | the RTDE protocol (v2) codec: packets, recipes, data packages |
//! | `rtde_client` | RTDE over TCP (port 30004): negotiation, recipes, streaming, input writes |
//! | `rtde_server` | the controller side of RTDE, for the simulator |
//! | `urscript` | the servo program sent over the secondary interface (port 30002) |
//! | `robotiq` | the Robotiq URCap gripper socket (port 63352): client and simulated server |
//! | `arm_sim` | kinematic simulation of one arm running the servo program |
//! | `camera` | V4L2/UVC capture and MCAP replay, with the training crop and resize |
//! | `control` | chunks → controller-rate targets, workspace/speed limits, watchdogs |
//! | `priority` | real-time servo threads, background inference threads |
//! | `record` | the session recording (MCAP, ROS 2 message types) |
//! | `session` | one deploy session: cameras, states, policy, command stream, supervisor |
//! | `sim_controller` | the UR controller simulator (RTDE + secondary interface + dashboard + Robotiq) |
//! | `sim_io` | the simulator's RTDE variable table values and the IO clients write |
//! | `dashboard` | the simulator's Dashboard Server (port 29999) |
//! | `deploy_config` | `configs/deploy_ur5e_dual.toml` |
//!
//! The submodules are private; what users need is re-exported here (`session::run` as
//! [`run_session`]). `rtde` stays a public namespace: the codec's names
//! (`rtde::{encode, decode, Packet, Value, VarType}`) are the protocol's and read better under it.
//!
//! ## The register contract between fram-deploy and the servo program
//! Per controller, fram-deploy writes an RTDE input recipe of
//! `input_double_register_24..=29` (target TCP pose `p[x, y, z, rx, ry, rz]`, base frame, m and
//! axis-angle rad), `input_int_register_24` (command word, [`Command`]) and
//! `input_int_register_25` (sequence number, incremented with every new target). The servo
//! program writes `output_int_register_24` ([`ProgramStatus`]). Registers 24–47 are the ones the
//! fieldbus interfaces cannot touch.
mod arm_sim;
mod camera;
mod control;
mod dashboard;
mod deploy_config;
mod priority;
mod record;
mod robotiq;
pub mod rtde;
mod rtde_client;
mod rtde_server;
mod session;
mod sim_controller;
mod sim_io;
mod urscript;

// The deploy session and its configuration (`fram-deploy`).
pub use control::{Limits, WatchdogConfig};
pub use deploy_config::{
    ArmConfig, CameraConfig, CameraInfoConfig, DeployConfig, DeployConfigError, ServoConfig,
};
pub use priority::background_compute_pool;
pub use session::{
    percentiles, run as run_session, DeployError, Endpoints, SessionOptions, SessionReport,
    SessionSetup, StopCause,
};
// Cameras: V4L2 capture and MCAP replay.
pub use camera::{CameraError, Frame, FrameSource, McapReplay, PixelFormat, V4l2Camera};
// The session recording.
pub use record::{RecordError, SessionRecorder, EVENTS_TOPIC};
// The Robotiq gripper: client and simulated server.
pub use robotiq::{
    closed_from_action, Gripper, GripperError, GripperStatus, ObjectStatus, RobotiqSim,
    RobotiqSimHandle,
};
// RTDE over TCP: the client and the controller side.
pub use rtde_client::{InputRecipe, OutputRecipe, Received, RtdeClient, RtdeReader, RtdeWriter};
pub use rtde_server::{
    ClientText, Faults, RtdeBackend, RtdeServer, ServerHandle, DEFAULT_MAX_FREQUENCY,
};
// The servo program (URScript) and its parameters.
pub use urscript::{ScriptError, ServoParams};
// The UR controller simulator and its simulated arm.
pub use arm_sim::{ArmSim, ArmSimConfig, ArmSimError};
pub use sim_controller::{ControllerSimError, SimController, SimControllerConfig};

/// First input double register of the target pose (six consecutive registers).
pub const TARGET_REGISTER: usize = 24;
/// Input int register of the command word.
pub const COMMAND_REGISTER: usize = 24;
/// Input int register of the target sequence number.
pub const SEQUENCE_REGISTER: usize = 25;
/// Output int register where the servo program reports its status.
pub const STATUS_REGISTER: usize = 24;

/// The command word (`input_int_register_24`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(i32)]
pub enum Command {
    /// Stay where the arm is (servo to the current pose); the target is ignored.
    Hold = 0,
    /// Servo toward the target pose.
    Servo = 1,
    /// Decelerate to a stop and end the program.
    Stop = 2,
}

/// The servo program's status (`output_int_register_24`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(i32)]
pub enum ProgramStatus {
    /// No servo program running (registers reset to 0).
    NotRunning = 0,
    Running = 1,
    /// Stopped because the command word said so.
    StoppedByCommand = 2,
    /// Stopped by the on-controller watchdog: the sequence number did not change in time.
    StoppedByWatchdog = 3,
}

impl ProgramStatus {
    pub fn from_i32(v: i32) -> Option<Self> {
        match v {
            0 => Some(Self::NotRunning),
            1 => Some(Self::Running),
            2 => Some(Self::StoppedByCommand),
            3 => Some(Self::StoppedByWatchdog),
            _ => None,
        }
    }
}

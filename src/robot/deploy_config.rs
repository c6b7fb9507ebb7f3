//! The deployment config (`configs/deploy_ur5e_dual.toml`): which recording layout the policy was
//! trained on (views, TCP offsets, topics for `--record`), where each arm's controller, gripper and
//! camera are, the servo program's settings, the motion limits and the watchdog. Strict: unknown
//! keys, wrong types and bad values are errors naming the file, the line and the key.
use std::net::{IpAddr, SocketAddr};
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::data::toml_file::{self, TomlFileError};
use crate::robot::control::{Limits, WatchdogConfig};
use crate::robot::urscript::ServoParams;

/// Errors of a deployment config (file and line, or file and key).
pub type DeployConfigError = TomlFileError;

/// Where an arm's camera frames come from.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// V4L2 device (`/dev/video0`; a GoPro in webcam mode is a UVC device).
    #[serde(default)]
    pub device: Option<PathBuf>,
    #[serde(default = "default_width")]
    pub width: u32,
    #[serde(default = "default_height")]
    pub height: u32,
    #[serde(default = "default_fps")]
    pub fps: u32,
    /// Instead of a device: play this arm's image topic (from the layout) of a recording.
    #[serde(default)]
    pub replay: Option<PathBuf>,
}

fn default_width() -> u32 {
    1920
}
fn default_height() -> u32 {
    1080
}
fn default_fps() -> u32 {
    30
}

/// The camera calibration written with `--record` (so `fram-label mcap` can read the session).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraInfoConfig {
    pub width: u32,
    pub height: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmConfig {
    /// The arm's view in the layout (`left_wrist`).
    pub view: String,
    /// The controller's address.
    pub host: IpAddr,
    #[serde(default = "default_rtde_port")]
    pub rtde_port: u16,
    #[serde(default = "default_script_port")]
    pub script_port: u16,
    #[serde(default = "default_gripper_port")]
    pub gripper_port: u16,
    pub camera: CameraConfig,
    #[serde(default)]
    pub camera_info: Option<CameraInfoConfig>,
    pub limits: Limits,
}

fn default_rtde_port() -> u16 {
    30004
}
fn default_script_port() -> u16 {
    30002
}
fn default_gripper_port() -> u16 {
    63352
}

/// The servo program's settings (see [`ServoParams`]; the TCP offset comes from the layout).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServoConfig {
    #[serde(default = "default_period")]
    pub period_s: f64,
    #[serde(default = "default_lookahead")]
    pub lookahead_time: f64,
    #[serde(default = "default_gain")]
    pub gain: f64,
    #[serde(default = "default_script_watchdog")]
    pub watchdog_s: f64,
    #[serde(default = "default_decel")]
    pub stop_deceleration: f64,
}

fn default_period() -> f64 {
    0.002
}
fn default_lookahead() -> f64 {
    0.1
}
fn default_gain() -> f64 {
    300.0
}
fn default_script_watchdog() -> f64 {
    0.1
}
fn default_decel() -> f64 {
    3.0
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeployConfig {
    /// The recording layout the training data came from (relative to this file's directory, or
    /// to the working directory).
    pub layout: PathBuf,
    /// The instruction (default: the layout's).
    #[serde(default)]
    pub instruction: Option<String>,
    /// Time of one action step (s): the data's frame period.
    #[serde(default = "default_step")]
    pub step_s: f64,
    /// Seed of the flow's starting noise (incremented per chunk).
    #[serde(default)]
    pub seed: u64,
    pub servo: ServoConfig,
    pub watchdog: WatchdogConfig,
    /// Arms in the policy's view order.
    pub arms: Vec<ArmConfig>,
}

fn default_step() -> f64 {
    1.0 / 30.0
}

impl DeployConfig {
    pub fn load(path: &Path) -> Result<Self, DeployConfigError> {
        Self::parse(&toml_file::read(path)?, path)
    }

    pub fn parse(text: &str, path: &Path) -> Result<Self, DeployConfigError> {
        let mut cfg: DeployConfig = toml_file::parse(text, path)?;
        let invalid = |key: String, message: String| TomlFileError::invalid(path, key, message);
        if cfg.arms.is_empty() {
            return Err(invalid("arms".into(), "at least one [[arms]] entry".into()));
        }
        if !(cfg.step_s.is_finite() && cfg.step_s > 0.0 && cfg.step_s < 1.0) {
            return Err(invalid("step_s".into(), "must be in (0, 1) s".into()));
        }
        let w = cfg.watchdog;
        if !(w.hold_after_s > 0.0 && w.stop_after_s > w.hold_after_s && w.stop_after_s < 10.0) {
            return Err(invalid(
                "watchdog".into(),
                "need 0 < hold_after_s < stop_after_s < 10".into(),
            ));
        }
        for (i, a) in cfg.arms.iter().enumerate() {
            a.limits
                .validate()
                .map_err(|e| invalid(format!("arms[{i}].limits"), e.message))?;
            match (&a.camera.device, &a.camera.replay) {
                (Some(_), None) | (None, Some(_)) => {}
                _ => {
                    return Err(invalid(
                        format!("arms[{i}].camera"),
                        "give exactly one of device and replay".into(),
                    ))
                }
            }
            if cfg.arms[..i].iter().any(|b| b.view == a.view) {
                return Err(invalid(
                    format!("arms[{i}].view"),
                    format!("{:?} appears twice", a.view),
                ));
            }
        }
        // Relative paths are relative to the config's directory when they exist there.
        let dir = path.parent().unwrap_or(Path::new("."));
        let resolve = |p: &Path| -> PathBuf {
            if p.is_relative() && !p.exists() && dir.join(p).exists() {
                dir.join(p)
            } else {
                p.to_path_buf()
            }
        };
        cfg.layout = resolve(&cfg.layout);
        for a in &mut cfg.arms {
            if let Some(r) = &a.camera.replay {
                a.camera.replay = Some(resolve(r));
            }
        }
        Ok(cfg)
    }

    /// The servo program's parameters for an arm with this TCP offset (UR pose vector).
    pub fn servo_params(&self, tcp_offset: [f64; 6]) -> ServoParams {
        ServoParams {
            tcp_offset,
            dt: self.servo.period_s,
            lookahead_time: self.servo.lookahead_time,
            gain: self.servo.gain,
            watchdog_s: self.servo.watchdog_s,
            stop_deceleration: self.servo.stop_deceleration,
        }
    }
}

impl ArmConfig {
    pub fn rtde_addr(&self) -> SocketAddr {
        SocketAddr::new(self.host, self.rtde_port)
    }
    pub fn script_addr(&self) -> SocketAddr {
        SocketAddr::new(self.host, self.script_port)
    }
    pub fn gripper_addr(&self) -> SocketAddr {
        SocketAddr::new(self.host, self.gripper_port)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("configs/deploy_ur5e_dual.toml")
    }

    #[test]
    fn the_shipped_config_parses_and_names_its_layout() {
        let c = DeployConfig::load(&shipped()).expect("config");
        assert_eq!(c.arms.len(), 2);
        assert_eq!(c.arms[0].view, "left_wrist");
        assert!(c.layout.ends_with("ur5e_dual.toml"));
        assert!(c
            .servo_params([0.0, 0.0, 0.16, 0.0, 0.0, 0.0])
            .validate()
            .is_ok());
    }

    #[test]
    fn errors_name_the_key_or_line() {
        let text = std::fs::read_to_string(shipped()).expect("text");
        let bad = text.replacen("max_speed = 0.25", "max_speed = 3.0", 1);
        let e = DeployConfig::parse(&bad, Path::new("d.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("arms[0].limits") && e.contains("max_speed"),
            "{e}"
        );
        let bad = format!("{text}\nbogus = 1\n");
        let e = DeployConfig::parse(&bad, Path::new("d.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("d.toml:") && e.contains("bogus"), "{e}");
    }
}

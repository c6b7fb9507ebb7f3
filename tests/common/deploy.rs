//! The shipped dual-arm deploy config (`configs/deploy_ur5e_dual.toml`) with its cameras replayed
//! and its arms at UR controller simulators on loopback, for the deploy tests and benchmark.
use std::path::Path;

use fram::robot::{SimController, SimControllerConfig};

/// A UR controller simulator on free loopback ports.
pub fn sim() -> SimController {
    SimController::spawn(&SimControllerConfig {
        rtde_port: 0,
        script_port: 0,
        gripper_port: 0,
        dashboard_port: 0,
        ..SimControllerConfig::default()
    })
    .expect("simulator")
}

/// The deploy config `text` with both wrist cameras replayed from the recording `replay`.
pub fn replay_cameras(mut text: String, replay: &Path) -> String {
    for dev in ["/dev/video0", "/dev/video2"] {
        text = text.replace(
            &format!("camera = {{ device = \"{dev}\", width = 1920, height = 1080, fps = 30 }}"),
            &format!("camera = {{ replay = \"{}\" }}", replay.display()),
        );
    }
    text
}

/// The deploy config `text` with its left and right arms at the simulators `sims`, in order.
pub fn at_sims<'a>(mut text: String, sims: impl IntoIterator<Item = &'a SimController>) -> String {
    for (host, sim) in ["192.168.1.101", "192.168.1.102"].iter().zip(sims) {
        let e = sim.endpoints();
        text = text.replace(
            &format!("host = \"{host}\""),
            &format!(
                "host = \"127.0.0.1\"\nrtde_port = {}\nscript_port = {}\ngripper_port = {}",
                e.rtde.port(),
                e.script.port(),
                e.gripper.port()
            ),
        );
    }
    text
}

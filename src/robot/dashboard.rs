//! The simulator's Dashboard Server (port 29999): the line protocol of UR's e-Series
//! dashboard, for the commands a kinematic simulator can honestly serve.
//!
//! This module owns [`DashboardServer`] and [`reply`] (one command line → one reply line).
//! Each connection is greeted with `Connected: Universal Robots Dashboard Server`, then every
//! line (`\n`-terminated, case-insensitive, surrounding whitespace ignored) gets one reply line:
//!
//! | command | reply |
//! |---|---|
//! | `robotmode`, `get robot mode` | `Robotmode: RUNNING` (or `IDLE`, `POWER_OFF`, …) |
//! | `safetystatus`, `safetymode` | `Safetystatus: NORMAL` / `Safetymode: PROTECTIVE_STOP`, … |
//! | `power on` | `Powering on` (POWER_OFF → IDLE) |
//! | `power off` | `Powering off` (the program is aborted) |
//! | `brake release` | `Brake releasing` (IDLE → RUNNING) |
//! | `unlock protective stop` | `Protective stop releasing`, or the controller's refusal when there is none |
//! | `close safety popup`, `close popup` | `closing safety popup` / `closing popup` |
//! | `play` | `Failed to execute: play` (the simulator has no `.urp` programs; the servo program comes over the secondary interface) |
//! | `stop` | `Stopped` (the running servo program is aborted) or `Failed to execute: stop` |
//! | `pause` | `Failed to execute: pause` |
//! | `running` | `Program running: true/false` |
//! | `programState` | `PLAYING <name>` / `STOPPED <name>` (`<unnamed>`: the program sent over the secondary interface; `null` when none) |
//! | `is in remote control` | `true` |
//! | `PolyscopeVersion` | `URSoftware 5.11.1.108 (simulated)` |
//! | `version` | `5.11.1.108` |
//! | `get robot model` | `UR5` |
//! | `get serial number` | `20000000000 (simulated)` |
//! | `get loaded program` | `No program loaded` |
//! | `load <file>` | `File not found: <file>` |
//! | `quit` | `Disconnected`, then the connection closes |
//! | anything else | `could not understand: '<line>'` |
use std::io::{self, BufRead, BufReader, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::{self, JoinHandle};
use std::time::Duration;

use crate::robot::arm_sim::{
    ArmSim, ROBOT_MODE_IDLE, ROBOT_MODE_POWER_OFF, ROBOT_MODE_RUNNING,
    SAFETY_STATUS_PROTECTIVE_STOP,
};

/// The greeting of every connection.
pub const GREETING: &str = "Connected: Universal Robots Dashboard Server";
/// The controller version the simulator reports (as RTDE's `get controller version`).
pub const VERSION: (u32, u32, u32, u32) = (5, 11, 1, 108);
/// The longest command line read (longer ones close the connection).
const MAX_LINE: usize = 4096;
/// How often blocked threads look at the stop flag.
const POLL: Duration = Duration::from_millis(50);

/// UR's robot mode names, indexed by mode + 1 (−1 is NO_CONTROLLER).
const ROBOT_MODES: [&str; 10] = [
    "NO_CONTROLLER",
    "DISCONNECTED",
    "CONFIRM_SAFETY",
    "BOOTING",
    "POWER_OFF",
    "POWER_ON",
    "IDLE",
    "BACKDRIVE",
    "RUNNING",
    "UPDATING_FIRMWARE",
];

/// UR's safety status names, indexed by status (1 NORMAL … 11).
const SAFETY: [&str; 12] = [
    "UNDEFINED_SAFETY_MODE",
    "NORMAL",
    "REDUCED",
    "PROTECTIVE_STOP",
    "RECOVERY",
    "SAFEGUARD_STOP",
    "SYSTEM_EMERGENCY_STOP",
    "ROBOT_EMERGENCY_STOP",
    "VIOLATION",
    "FAULT",
    "AUTOMATIC_MODE_SAFEGUARD_STOP",
    "SYSTEM_THREE_POSITION_ENABLING_STOP",
];

/// What one command line does to the arm, and the reply; `None` for `quit` (reply
/// `Disconnected`, then close).
pub fn reply(line: &str, arm: &mut ArmSim) -> Option<String> {
    let raw = line.trim();
    let cmd = raw.to_ascii_lowercase();
    let (major, minor, bugfix, build) = VERSION;
    let mode = |m: i32| {
        usize::try_from(m + 1)
            .ok()
            .and_then(|i| ROBOT_MODES.get(i))
            .copied()
            .unwrap_or("UNKNOWN")
    };
    let safety = |s: i32| {
        usize::try_from(s)
            .ok()
            .and_then(|i| SAFETY.get(i))
            .copied()
            .unwrap_or("UNDEFINED_SAFETY_MODE")
    };
    let r = match cmd.as_str() {
        "quit" => return None,
        "robotmode" | "get robot mode" => format!("Robotmode: {}", mode(arm.robot_mode())),
        "safetystatus" => format!("Safetystatus: {}", safety(arm.safety_status())),
        "safetymode" => format!("Safetymode: {}", safety(arm.safety_status())),
        "power on" => {
            if arm.robot_mode() == ROBOT_MODE_POWER_OFF {
                arm.set_robot_mode(ROBOT_MODE_IDLE);
            }
            "Powering on".into()
        }
        "power off" => {
            arm.power_off();
            "Powering off".into()
        }
        "brake release" => {
            if arm.robot_mode() == ROBOT_MODE_IDLE {
                arm.set_robot_mode(ROBOT_MODE_RUNNING);
            }
            "Brake releasing".into()
        }
        "unlock protective stop" => {
            if arm.safety_status() == SAFETY_STATUS_PROTECTIVE_STOP {
                arm.unlock_protective_stop();
                "Protective stop releasing".into()
            } else {
                "Cannot unlock protective stop: the robot is not protective stopped".into()
            }
        }
        "close safety popup" => "closing safety popup".into(),
        "close popup" => "closing popup".into(),
        "play" => "Failed to execute: play".into(),
        "pause" => "Failed to execute: pause".into(),
        "stop" => {
            if arm.program_running() {
                arm.abort();
                "Stopped".into()
            } else {
                "Failed to execute: stop".into()
            }
        }
        "running" => format!("Program running: {}", arm.program_running()),
        "programstate" => match (arm.program_running(), arm.program_params().is_some()) {
            (true, _) => "PLAYING <unnamed>".into(),
            (false, true) => "STOPPED <unnamed>".into(),
            (false, false) => "STOPPED null".into(),
        },
        "is in remote control" => "true".into(),
        "polyscopeversion" => {
            format!("URSoftware {major}.{minor}.{bugfix}.{build} (simulated)")
        }
        "version" => format!("{major}.{minor}.{bugfix}.{build}"),
        "get robot model" => "UR5".into(),
        "get serial number" => "20000000000 (simulated)".into(),
        "get loaded program" => "No program loaded".into(),
        _ => match raw.split_once(' ') {
            Some((load, file)) if load.eq_ignore_ascii_case("load") => {
                format!("File not found: {}", file.trim())
            }
            _ => format!("could not understand: '{raw}'"),
        },
    };
    Some(r)
}

/// A running dashboard server over a shared arm.
pub struct DashboardServer {
    addr: SocketAddr,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl DashboardServer {
    /// Listen on `addr` (port 0 picks a free one) and serve each client on its own thread.
    pub fn spawn(addr: SocketAddr, arm: Arc<Mutex<ArmSim>>) -> io::Result<Self> {
        let listener = TcpListener::bind(addr)?;
        let addr = listener.local_addr()?;
        listener.set_nonblocking(true)?;
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let thread = thread::spawn(move || {
            while !s.load(Ordering::SeqCst) {
                match listener.accept() {
                    Ok((stream, _)) => {
                        let (arm, s) = (arm.clone(), s.clone());
                        thread::spawn(move || {
                            let _ = serve(stream, &arm, &s);
                        });
                    }
                    Err(_) => thread::sleep(Duration::from_millis(10)),
                }
            }
        });
        Ok(Self {
            addr,
            stop,
            thread: Some(thread),
        })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    pub fn shutdown(mut self) {
        self.stop_now();
    }

    fn stop_now(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for DashboardServer {
    fn drop(&mut self) {
        self.stop_now();
    }
}

fn serve(stream: TcpStream, arm: &Mutex<ArmSim>, stop: &AtomicBool) -> io::Result<()> {
    stream.set_nonblocking(false)?;
    stream.set_read_timeout(Some(POLL))?;
    stream.set_write_timeout(Some(Duration::from_secs(1)))?;
    let mut out = stream.try_clone()?;
    writeln!(out, "{GREETING}")?;
    let mut reader = BufReader::new(stream);
    let mut line = Vec::new();
    while !stop.load(Ordering::SeqCst) {
        match reader.read_until(b'\n', &mut line) {
            Ok(0) => return Ok(()),
            Ok(_) if line.ends_with(b"\n") => {
                let text = String::from_utf8_lossy(&line).into_owned();
                line.clear();
                let r = reply(&text, &mut arm.lock().unwrap_or_else(|e| e.into_inner()));
                match r {
                    Some(r) => writeln!(out, "{r}")?,
                    None => {
                        writeln!(out, "Disconnected")?;
                        return Ok(());
                    }
                }
            }
            Ok(_) => {}
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                ) => {}
            Err(e) => return Err(e),
        }
        if line.len() > MAX_LINE {
            writeln!(
                out,
                "could not understand: line longer than {MAX_LINE} bytes"
            )?;
            return Ok(());
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::arm_sim::ArmSimConfig;

    fn arm() -> ArmSim {
        ArmSim::new([0.0, -1.6, 1.7, -1.7, -1.5, 0.0], ArmSimConfig::default()).unwrap()
    }

    #[test]
    fn power_cycle_and_protective_stop() {
        let mut a = arm();
        let r = |c: &str, a: &mut ArmSim| reply(c, a).unwrap();
        assert_eq!(r("robotmode", &mut a), "Robotmode: RUNNING");
        assert_eq!(r("  Get Robot Mode \r\n", &mut a), "Robotmode: RUNNING");
        assert_eq!(r("power off", &mut a), "Powering off");
        assert_eq!(r("robotmode", &mut a), "Robotmode: POWER_OFF");
        assert_eq!(r("brake release", &mut a), "Brake releasing");
        assert_eq!(r("robotmode", &mut a), "Robotmode: POWER_OFF");
        assert_eq!(r("power on", &mut a), "Powering on");
        assert_eq!(r("robotmode", &mut a), "Robotmode: IDLE");
        assert_eq!(r("brake release", &mut a), "Brake releasing");
        assert_eq!(r("robotmode", &mut a), "Robotmode: RUNNING");
        assert_eq!(r("safetystatus", &mut a), "Safetystatus: NORMAL");
        assert!(r("unlock protective stop", &mut a).starts_with("Cannot unlock"));
        a.protective_stop();
        assert_eq!(r("safetystatus", &mut a), "Safetystatus: PROTECTIVE_STOP");
        assert_eq!(r("safetymode", &mut a), "Safetymode: PROTECTIVE_STOP");
        assert_eq!(
            r("unlock protective stop", &mut a),
            "Protective stop releasing"
        );
        assert_eq!(r("safetystatus", &mut a), "Safetystatus: NORMAL");
        assert_eq!(r("running", &mut a), "Program running: false");
        assert_eq!(r("programState", &mut a), "STOPPED null");
        assert_eq!(r("stop", &mut a), "Failed to execute: stop");
        assert_eq!(r("play", &mut a), "Failed to execute: play");
        assert_eq!(r("is in remote control", &mut a), "true");
        assert_eq!(
            r("load /programs/x.urp", &mut a),
            "File not found: /programs/x.urp"
        );
        assert_eq!(
            r("frobnicate", &mut a),
            "could not understand: 'frobnicate'"
        );
        assert!(reply("quit", &mut a).is_none());
    }
}

//! The controller simulator against a UR client nobody here wrote: `ur_rtde` 1.6.5 from PyPI (the
//! `.venv-ur` of `scripts/setup-ur-rtde.sh`), driven by `scripts/ur/ur_rtde_check.py`.
//!
//! ur_rtde connects to the fixed ports 30004 (RTDE) and 29999 (dashboard), so every test serves
//! its simulator on a loopback address of its own (127.0.0.x), which Linux routes to `lo`.
use std::io::{BufRead, BufReader, Write};
use std::net::{IpAddr, Ipv4Addr};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Duration;

use fram::robot::{SimController, SimControllerConfig};

mod common;
use common::root;

/// The venv's interpreter; a missing venv fails the test with what to run.
fn python() -> PathBuf {
    common::venv_python("FRAM_UR_VENV", ".venv-ur", "scripts/setup-ur-rtde.sh")
}

/// A simulator on 127.0.0.`last` with the controller's standard ports.
fn sim(last: u8) -> (SimController, String) {
    let host = Ipv4Addr::new(127, 0, 0, last);
    let s = SimController::spawn(&SimControllerConfig {
        bind: IpAddr::V4(host),
        script_port: 0,
        gripper_port: 0,
        ..SimControllerConfig::default()
    })
    .expect("simulator on its own loopback address");
    (s, host.to_string())
}

fn check(mode: &str, host: &str) -> serde_json::Value {
    let o = Command::new(python())
        .arg(root().join("scripts/ur/ur_rtde_check.py"))
        .args([mode, host])
        .output()
        .expect("python runs");
    assert!(
        o.status.success(),
        "ur_rtde_check.py {mode} failed: {}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    let text = String::from_utf8_lossy(&o.stdout);
    let line = text
        .lines()
        .rev()
        .find(|l| l.starts_with('{'))
        .unwrap_or_else(|| panic!("no JSON from {mode}: {text}"));
    serde_json::from_str(line).expect("JSON")
}

fn f(v: &serde_json::Value, k: &str) -> f64 {
    v[k].as_f64().unwrap_or_else(|| panic!("{k} in {v}"))
}

fn vec6(v: &serde_json::Value, k: &str) -> Vec<f64> {
    v[k].as_array()
        .unwrap_or_else(|| panic!("{k} in {v}"))
        .iter()
        .map(|x| x.as_f64().expect("number"))
        .collect()
}

#[test]
fn receive_interface_streams_the_default_recipe_at_500_hz() {
    let (s, host) = sim(11);
    let r = check("receive", &host);
    // 500 Hz, measured as distinct controller timestamps over 2 s of polling.
    let rate = f(&r, "rate_hz");
    assert!((400.0..=520.0).contains(&rate), "rate {rate} Hz: {r}");
    // The TCP pose is the FK of the joints, by an FK written in the script from UR's DH table.
    assert!(f(&r, "fk_pos_err") < 1e-9, "{r}");
    assert!(f(&r, "fk_rot_err") < 1e-9, "{r}");
    let q = vec6(&r, "q");
    let sim_q = s.with_arm(|a| a.q());
    for (a, b) in q.iter().zip(sim_q) {
        assert!((a - b).abs() < 1e-12, "{q:?} vs {sim_q:?}");
    }
    assert_eq!(r["robot_mode"], 7, "{r}");
    assert_eq!(r["safety_mode"], 1, "{r}");
    assert_eq!(r["safety_bits"], 1, "{r}");
    assert_eq!(r["robot_status"], 1, "{r}");
    assert_eq!(r["protective"], false, "{r}");
    assert_eq!(
        r["joint_mode"],
        serde_json::json!([253, 253, 253, 253, 253, 253])
    );
    assert_eq!(vec6(&r, "temperatures"), vec![30.0; 6]);
    let g: f64 = vec6(&r, "accelerometer")
        .iter()
        .map(|x| x * x)
        .sum::<f64>()
        .sqrt();
    assert!((g - 9.81).abs() < 1e-9, "{r}");
    assert_eq!(f(&r, "speed_scaling"), 1.0);
    assert_eq!(vec6(&r, "tcp_speed"), vec![0.0; 6]);
    assert_eq!(vec6(&r, "target_q"), q);
    s.shutdown();
}

#[test]
fn io_interface_writes_arrive_in_the_simulator_next_to_a_receiver() {
    let (s, host) = sim(12);
    let r = check("io", &host);
    assert_eq!(r["ok"], serde_json::json!(vec![true; 7]), "{r}");
    let io = s.io();
    assert_eq!(io.digital_outputs & (1 << 3), 1 << 3, "{io:?}");
    assert_eq!(
        io.digital_outputs & (1 << 17),
        1 << 17,
        "tool output 1: {io:?}"
    );
    assert_eq!(
        io.digital_outputs & (1 << 10),
        1 << 10,
        "configurable 2: {io:?}"
    );
    assert!((io.speed_fraction - 0.4).abs() < 1e-12, "{io:?}");
    assert!((io.analog_outputs[1] - 0.25).abs() < 1e-12, "{io:?}");
    assert_eq!(s.with_arm(|a| a.input_int(18)), Some(42));
    assert_eq!(s.with_arm(|a| a.input_double(20)), Some(2.5));
    // And the receiver, another RTDE client of the same controller, saw them.
    assert_eq!(
        r["digital_out"].as_u64().map(|b| b & (1 << 3)),
        Some(1 << 3),
        "{r}"
    );
    assert_eq!(r["dout3"], true, "{r}");
    assert!((f(&r, "speed_scaling") - 0.4).abs() < 1e-12, "{r}");
    assert!((f(&r, "analog_out1") - 0.25).abs() < 1e-12, "{r}");
    s.shutdown();
}

#[test]
fn a_protective_stop_shows_in_is_protective_stopped() {
    let (s, host) = sim(13);
    let mut child = Command::new(python())
        .arg(root().join("scripts/ur/ur_rtde_check.py"))
        .args(["protective", &host])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("python runs");
    let mut lines = BufReader::new(child.stdout.take().expect("stdout")).lines();
    let mut next_json = || -> serde_json::Value {
        loop {
            let l = lines.next().expect("a line").expect("readable");
            if l.starts_with('{') {
                return serde_json::from_str(&l).expect("JSON");
            }
        }
    };
    let before = next_json();
    assert_eq!(before["protective"], false, "{before}");
    s.protective_stop();
    writeln!(child.stdin.as_mut().expect("stdin")).expect("go");
    let after = next_json();
    assert_eq!(after["protective"], true, "{after}");
    assert_eq!(after["safety_mode"], 3, "{after}");
    assert_eq!(
        after["safety_bits"].as_u64().map(|b| b & 0b100),
        Some(0b100)
    );
    assert!(child.wait().expect("exits").success());
    s.shutdown();
}

#[test]
fn dashboard_client_powers_and_releases() {
    let (s, host) = sim(14);
    let r = check("dashboard", &host);
    assert_eq!(r["connected"], true, "{r}");
    assert_eq!(r["remote"], true, "{r}");
    assert_eq!(r["mode_before"], "Robotmode: RUNNING", "{r}");
    assert_eq!(r["mode_off"], "Robotmode: POWER_OFF", "{r}");
    assert_eq!(r["mode_on"], "Robotmode: IDLE", "{r}");
    assert_eq!(r["mode_released"], "Robotmode: RUNNING", "{r}");
    assert_eq!(r["safety"], "Safetystatus: NORMAL", "{r}");
    assert_eq!(r["model"], "UR5", "{r}");
    assert!(
        r["version"].as_str().is_some_and(|v| v.contains("5.11.1")),
        "{r}"
    );
    assert_eq!(s.with_arm(|a| a.robot_mode()), 7);
    // The simulator's own dashboard address is the standard port on that host.
    assert_eq!(s.dashboard_addr().port(), 29999);
    std::thread::sleep(Duration::from_millis(10));
    s.shutdown();
}

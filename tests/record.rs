//! The session recording of fram-deploy: a short fake session of both arms of
//! `configs/ur5e_dual.toml`, recorded from two threads, reads back topic by topic with the
//! library's MCAP reader, and `fram-label mcap` turns it into training data like any
//! teleoperated demonstration.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;

use fram::data::LabelReader;
use fram::data::Recording;
use fram::data::{Arm, Layout};
use fram::geometry::{Ur5e, UR_JOINTS};
use fram::robot::{SessionRecorder, EVENTS_TOPIC};
use image::RgbImage;
use nalgebra::{Isometry3, UnitQuaternion, Vector3};

const FRAMES: usize = 60;
const FPS: f64 = 30.0;
const IMG_W: u32 = 320;
const IMG_H: u32 = 240;
const K: [f64; 9] = [210.0, 0.0, 161.0, 0.0, 208.0, 119.0, 0.0, 0.0, 1.0];
const D: [f64; 5] = [-0.08, 0.01, 0.001, -0.0005, 0.0];
const T0: i64 = 1_700_000_000_000_000_000;
const TRAJ_POINTS: usize = 16;

mod common;
use common::root;

fn shipped_arms() -> Vec<Arm> {
    Layout::load(&root().join("configs/ur5e_dual.toml"))
        .expect("layout")
        .1
}

/// Seconds → stamp.
fn ns(t: f64) -> i64 {
    T0 + (t * 1e9).round() as i64
}

/// The synthetic recordings' joint motion (shared with the other tests).
fn joints(arm: usize, t: f64) -> [f64; 6] {
    common::demo_joints(arm, t)
}

/// The gripper closes and opens again on the left, closes on the right.
fn closed(arm: usize, k: usize) -> bool {
    if arm == 0 {
        (20..45).contains(&k)
    } else {
        k >= 30
    }
}

/// Frame k of arm `arm`: red marks the arm, blue the frame.
fn frame(arm: usize, k: usize) -> RgbImage {
    let red = if arm == 0 { 50 } else { 200 };
    RgbImage::from_fn(IMG_W, IMG_H, |x, y| {
        image::Rgb([red, ((x + y) % 256) as u8, (2 * k + 20) as u8])
    })
}

/// A UR pose vector `[x, y, z, rx, ry, rz]`.
fn pose_vector(p: &Isometry3<f64>) -> [f64; 6] {
    let t = p.translation.vector;
    let r = p.rotation.scaled_axis();
    [t.x, t.y, t.z, r.x, r.y, r.z]
}

/// Measured TCP (forward kinematics) and commanded target (1 cm above) at time t.
fn tcp_and_target(arm: &Arm, a: usize, t: f64) -> ([f64; 6], [f64; 6]) {
    let robot = Ur5e::new(arm.tcp_offset);
    let tcp = robot.flange_pose(&joints(a, t)) * arm.tcp_offset;
    let target = Isometry3::translation(0.0, 0.0, 0.01) * tcp;
    (pose_vector(&tcp), pose_vector(&target))
}

fn trajectory(a: usize, k: usize) -> Vec<[f64; 3]> {
    (0..TRAJ_POINTS)
        .map(|i| {
            [
                0.4 + 0.01 * i as f64,
                if a == 0 { 0.1 } else { -0.1 },
                0.2 + 0.001 * k as f64,
            ]
        })
        .collect()
}

/// Record the fake session: each arm from its own thread (joints at 60 Hz, the rest at 30 Hz),
/// events from this one.
fn record_session(path: &Path, arms: &[Arm]) {
    let rec = Arc::new(SessionRecorder::create(path, arms).expect("create"));
    rec.event(T0, "start").expect("event");
    std::thread::scope(|s| {
        for (a, arm) in arms.iter().enumerate() {
            let rec = Arc::clone(&rec);
            s.spawn(move || {
                for k in 0..FRAMES {
                    let t = k as f64 / FPS;
                    let stamp = ns(t);
                    for half in [0.0, 0.5] {
                        let th = t + half / FPS;
                        rec.joint_state(a, ns(th), joints(a, th)).expect("joints");
                    }
                    rec.gripper(a, stamp, closed(a, k)).expect("gripper");
                    rec.image(a, stamp, &frame(a, k)).expect("image");
                    rec.camera_info(a, stamp, IMG_W, IMG_H, "plumb_bob", &D, K)
                        .expect("info");
                    let (tcp, target) = tcp_and_target(arm, a, t);
                    rec.target(a, stamp, target).expect("target");
                    rec.tcp(a, stamp, tcp).expect("tcp");
                    rec.trajectory(a, stamp, &trajectory(a, k))
                        .expect("trajectory");
                }
            });
        }
    });
    rec.event(ns(FRAMES as f64 / FPS), "stop").expect("event");
    rec.finish().expect("finish");
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-9
}

/// The frame index of a 30 Hz stamp, and whether it is one.
fn frame_of(stamp: i64) -> Option<usize> {
    let k = ((stamp - T0) as f64 * 1e-9 * FPS).round() as usize;
    (ns(k as f64 / FPS) == stamp).then_some(k)
}

#[test]
fn a_session_recording_reads_back_topic_by_topic() {
    let arms = shipped_arms();
    let tmp = tempfile::tempdir().expect("tmp");
    let path = tmp.path().join("session.mcap");
    record_session(&path, &arms);
    // A second recorder never overwrites it.
    assert!(SessionRecorder::create(&path, &arms).is_err());

    let rec = Recording::open(&path).expect("open");
    assert!(rec.is_closed());
    let n = FRAMES as u64;
    let mut expected: BTreeMap<String, (&str, u64)> = BTreeMap::new();
    for arm in &arms {
        let s = &arm.spec;
        let v = &s.view;
        let js = s.joint_state_topic.clone().expect("joint topic");
        expected.insert(js, ("sensor_msgs/msg/JointState", 2 * n));
        expected.insert(s.gripper.topic.clone(), ("std_msgs/msg/Float64", n));
        expected.insert(
            s.camera.image_topic.clone(),
            ("sensor_msgs/msg/CompressedImage", n),
        );
        expected.insert(
            s.camera.info_topic.clone(),
            ("sensor_msgs/msg/CameraInfo", n),
        );
        expected.insert(
            format!("/fram/{v}/target"),
            ("geometry_msgs/msg/PoseStamped", n),
        );
        expected.insert(
            format!("/fram/{v}/tcp"),
            ("geometry_msgs/msg/PoseStamped", n),
        );
        expected.insert(
            format!("/fram/{v}/trajectory"),
            ("geometry_msgs/msg/PoseArray", n),
        );
    }
    expected.insert(EVENTS_TOPIC.to_string(), ("std_msgs/msg/String", 2));
    assert_eq!(expected.len(), 15);
    let got: BTreeMap<String, (String, u64)> = rec
        .topics()
        .into_iter()
        .map(|t| {
            assert_eq!(
                (t.schema_encoding.as_str(), t.message_encoding.as_str()),
                ("ros2msg", "cdr"),
                "{}",
                t.topic
            );
            (t.topic, (t.type_name, t.message_count.expect("count")))
        })
        .collect();
    let want: BTreeMap<String, (String, u64)> = expected
        .iter()
        .map(|(t, (ty, c))| (t.clone(), (ty.to_string(), *c)))
        .collect();
    assert_eq!(got, want);

    // Every message, checked against what was recorded.
    let arm_of = |topic: &str| -> Option<usize> {
        arms.iter().position(|a| {
            let s = &a.spec;
            topic.starts_with(&format!("/fram/{}/", s.view))
                || s.joint_state_topic.as_deref() == Some(topic)
                || [
                    &s.gripper.topic,
                    &s.camera.image_topic,
                    &s.camera.info_topic,
                ]
                .iter()
                .any(|t| t.as_str() == topic)
        })
    };
    let topics: Vec<&str> = expected.keys().map(|s| s.as_str()).collect();
    let mut events = Vec::new();
    let mut last_image_stamp: BTreeMap<String, i64> = BTreeMap::new();
    let report = rec
        .read(&topics, &mut |m| {
            let t_ns = m.log_time_ns as i64;
            assert_eq!(m.publish_time_ns, m.log_time_ns);
            if m.type_name != "std_msgs/msg/String" && m.type_name != "std_msgs/msg/Float64" {
                assert_eq!(
                    m.value.time_ns_at("header.stamp").expect("stamp"),
                    t_ns,
                    "{}",
                    m.topic
                );
            }
            if m.topic == EVENTS_TOPIC {
                events.push((t_ns, m.value.str_at("data").expect("data").to_string()));
                return Ok(());
            }
            let a = arm_of(m.topic).expect("an arm's topic");
            let arm = &arms[a];
            let s = &arm.spec;
            let t = (t_ns - T0) as f64 * 1e-9;
            match m.type_name {
                "sensor_msgs/msg/JointState" => {
                    let names: Vec<String> = UR_JOINTS
                        .iter()
                        .map(|j| format!("{}{j}", s.joint_prefix))
                        .collect();
                    assert_eq!(m.value.strs_at("name").expect("name"), names);
                    let q = m.value.f64s_at("position").expect("position");
                    let want = joints(a, t);
                    assert!(
                        q.iter().zip(&want).all(|(x, y)| (x - y).abs() < 1e-6),
                        "{q:?} {want:?}"
                    );
                }
                "std_msgs/msg/Float64" => {
                    let k = frame_of(t_ns).expect("a frame time");
                    let v = m.value.f64_at("data").expect("data");
                    assert_eq!(s.gripper.closed(v), closed(a, k), "frame {k}");
                    assert!(v == 0.0 || v == 1.0);
                }
                "sensor_msgs/msg/CompressedImage" => {
                    let k = frame_of(t_ns).expect("a frame time");
                    assert!(m.value.str_at("format").expect("format").contains("jpeg"));
                    let img = fram::data::ros_image::decode_compressed(&m.value).expect("jpeg");
                    assert_eq!(img.dimensions(), (IMG_W, IMG_H));
                    let px = img.get_pixel(IMG_W / 2, IMG_H / 2).0;
                    let want = frame(a, k).get_pixel(IMG_W / 2, IMG_H / 2).0;
                    for c in 0..3 {
                        assert!(
                            (px[c] as i32 - want[c] as i32).abs() <= 6,
                            "{px:?} vs {want:?}"
                        );
                    }
                    if let Some(last) = last_image_stamp.insert(m.topic.to_string(), t_ns) {
                        assert!(t_ns > last);
                    }
                }
                "sensor_msgs/msg/CameraInfo" => {
                    let v = &m.value;
                    assert_eq!(v.u64_at("width").expect("w"), IMG_W as u64);
                    assert_eq!(v.u64_at("height").expect("h"), IMG_H as u64);
                    assert_eq!(v.str_at("distortion_model").expect("model"), "plumb_bob");
                    assert_eq!(v.f64s_at("d").expect("d").as_ref(), &D);
                    assert_eq!(v.f64s_at("k").expect("k").as_ref(), &K);
                }
                "geometry_msgs/msg/PoseStamped" => {
                    let (tcp, target) = tcp_and_target(arm, a, t);
                    let want = if m.topic.ends_with("/tcp") {
                        tcp
                    } else {
                        target
                    };
                    let f = |p: &str| m.value.f64_at(p).expect("pose field");
                    let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                        f("pose.orientation.w"),
                        f("pose.orientation.x"),
                        f("pose.orientation.y"),
                        f("pose.orientation.z"),
                    ));
                    let want_q =
                        UnitQuaternion::from_scaled_axis(Vector3::new(want[3], want[4], want[5]));
                    assert!(q.angle_to(&want_q) < 1e-9, "{}", m.topic);
                    assert!(close(f("pose.position.x"), want[0]));
                    assert!(close(f("pose.position.y"), want[1]));
                    assert!(close(f("pose.position.z"), want[2]));
                    assert_eq!(
                        m.value.str_at("header.frame_id").expect("frame"),
                        format!("{}base", s.joint_prefix)
                    );
                }
                "geometry_msgs/msg/PoseArray" => {
                    let k = frame_of(t_ns).expect("a frame time");
                    let poses = m.value.list_at("poses").expect("poses");
                    let want = trajectory(a, k);
                    assert_eq!(poses.len(), TRAJ_POINTS);
                    for (p, w) in poses.iter().zip(&want) {
                        for (i, c) in ["position.x", "position.y", "position.z"]
                            .iter()
                            .enumerate()
                        {
                            assert!(close(p.f64_at(c).expect("point"), w[i]));
                        }
                        assert_eq!(p.f64_at("orientation.w").expect("w"), 1.0);
                    }
                }
                other => panic!("unexpected type {other} on {}", m.topic),
            }
            Ok(())
        })
        .expect("read");
    assert!(report.truncated.is_none());
    assert_eq!(report.total(), want.values().map(|v| v.1).sum::<u64>());
    assert_eq!(
        events,
        vec![
            (T0, "start".to_string()),
            (ns(FRAMES as f64 / FPS), "stop".to_string())
        ]
    );
}

/// The shipped layout at 64 px training images (as `tests/mcap_label.rs` does).
fn write_layout(dir: &Path) -> PathBuf {
    let text = std::fs::read_to_string(root().join("configs/ur5e_dual.toml")).expect("layout");
    assert!(text.contains("image_size = 224"));
    let p = dir.join("layout.toml");
    std::fs::write(&p, text.replace("image_size = 224", "image_size = 64")).expect("write");
    p
}

#[test]
fn fram_label_reads_a_session_recording() {
    let arms = shipped_arms();
    let tmp = tempfile::tempdir().expect("tmp");
    let path = tmp.path().join("session.mcap");
    record_session(&path, &arms);
    let layout = write_layout(tmp.path());
    let out = tmp.path().join("out");
    let output = Command::new(env!("CARGO_BIN_EXE_fram-label"))
        .env("HDF5_USE_FILE_LOCKING", "FALSE")
        .arg("mcap")
        .arg(&path)
        .arg("--layout")
        .arg(&layout)
        .arg("--out")
        .arg(&out)
        .args(["--jobs", "2"])
        .output()
        .expect("fram-label runs");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    assert!(output.status.success(), "{text}");
    let labels = LabelReader::open(&out.join("session.labels.hdf5")).expect("labels");
    assert_eq!(labels.header().views, vec!["left_wrist", "right_wrist"]);
    let demos = labels.demo_names();
    assert!(!demos.is_empty(), "{text}");
    let frames: usize = demos
        .iter()
        .map(|d| labels.read_demo(d).expect("demo").frames)
        .sum();
    // Every frame has joints, gripper and both images on either side: all are kept.
    assert!(frames >= FRAMES - 2, "{frames} frames kept: {text}");
    assert!(out.join("session.hdf5").exists());
}

//! `fram-label mcap` end to end: a dual-arm UR5e recording written here with the `mcap` crate
//! (real ROS 2 message definitions, CDR payloads, JPEG `CompressedImage` frames, zstd chunks)
//! goes to training data and labels that agree with forward kinematics and the camera model,
//! `inspect` draws it, `fram-train` trains on it; damaged and inconsistent recordings fail with
//! errors naming what is wrong.
use std::path::{Path, PathBuf};

use fram::data::cdr::{self, Value};
use fram::data::mcap_testing::{ChunkCompression, RecordingWriter, WriterOptions};
use fram::data::ros_msg::{schemas, MsgRegistry};
use fram::data::DemoSource;
use fram::data::LabelReader;
use fram::data::RobotDemosFile;
use fram::geometry::{Camera, CameraModel, Lens, Ur5e};
use nalgebra::Point3;

const FPS: f64 = 30.0;
const FRAMES: usize = 90;
const IMG_W: u32 = 320;
const IMG_H: u32 = 240;
/// fx, fy, cx, cy and plumb_bob coefficients of both wrist cameras.
const K: [f64; 9] = [210.0, 0.0, 161.0, 0.0, 208.0, 119.0, 0.0, 0.0, 1.0];
const D: [f64; 5] = [-0.08, 0.01, 0.001, -0.0005, 0.0];
const INSTRUCTION: &str = "stack the three cups in order, blue on top";

mod common;
use common::norm;
use common::{bin, root, run};

/// What to get wrong in a recording.
#[derive(Default, Clone, Copy)]
struct Faults {
    /// Right joint states missing in this time range (s).
    right_joint_gap: Option<(f64, f64)>,
    /// The left image of this frame is stamped before the previous one.
    stamp_back_at: Option<usize>,
    /// The right arm recorded the other ways the layout allows: TCP poses
    /// (`geometry_msgs/msg/PoseStamped`), a `std_msgs/msg/Bool` gripper, raw `rgb8` images.
    right_alternatives: bool,
    /// The left gripper's schema names a type the file does not define.
    broken_gripper_schema: bool,
    /// The right image of this frame is not a JPEG (found in pass 2, while the reader runs on).
    bad_jpeg_at: Option<usize>,
}

/// The layout edit that matches `Faults::right_alternatives`.
fn right_alternatives_layout(t: String) -> String {
    let t = t
        .replace(
            "joint_state_topic = \"/right/joint_states\"\njoint_prefix = \"right_\"",
            "tcp_pose_topic = \"/right/tcp_pose\"",
        )
        .replace(
            "{ topic = \"/right/gripper/command\", type = \"std_msgs/msg/Float64\", closed_above = 0.5 }",
            "{ topic = \"/right/gripper/closed\", type = \"std_msgs/msg/Bool\" }",
        )
        .replace(
            "/right/wrist_camera/image/compressed",
            "/right/wrist_camera/image_raw",
        );
    assert!(t.contains("/right/tcp_pose") && t.contains("/right/gripper/closed"));
    t
}

/// The synthetic recordings' joint motion (shared with the other tests).
fn joints(arm: usize, t: f64) -> [f64; 6] {
    common::demo_joints(arm, t)
}

/// Gripper closed from this frame on, per arm.
const CLOSE_AT: [usize; 2] = [45, 30];

fn frame_time(k: usize) -> f64 {
    k as f64 / FPS
}

struct Enc {
    reg: MsgRegistry,
    ty: &'static str,
    text: &'static str,
}

impl Enc {
    fn new(ty: &'static str, text: &'static str) -> Self {
        Self {
            reg: MsgRegistry::from_schema(ty, text).expect("schema"),
            ty,
            text,
        }
    }
    fn value(&self) -> Value {
        cdr::default_value(&self.reg, self.ty).expect("default")
    }
}

fn ns(t: f64) -> u64 {
    1_700_000_000_000_000_000 + (t * 1e9).round() as u64
}

fn set_stamp(v: &mut Value, t_ns: u64) {
    v.set(
        "header.stamp.sec",
        Value::I64((t_ns / 1_000_000_000) as i64),
    )
    .expect("sec");
    v.set("header.stamp.nanosec", Value::U64(t_ns % 1_000_000_000))
        .expect("nanosec");
}

/// Frame k of arm `arm`: red marks the arm, blue the frame.
fn jpeg(arm: usize, k: usize) -> Vec<u8> {
    let red = if arm == 0 { 50 } else { 200 };
    let img = image::RgbImage::from_fn(IMG_W, IMG_H, |x, y| {
        image::Rgb([red, ((x + y) % 256) as u8, (2 * k + 20) as u8])
    });
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 95)
        .encode(img.as_raw(), IMG_W, IMG_H, image::ExtendedColorType::Rgb8)
        .expect("jpeg");
    out
}

fn write_recording(path: &Path, faults: Faults) {
    let opts = WriterOptions::new(ChunkCompression::Zstd).chunk_size(64 * 1024);
    let mut w = RecordingWriter::create(path, &opts).expect("writer");
    let js = Enc::new("sensor_msgs/msg/JointState", schemas::JOINT_STATE);
    let f64m = Enc::new("std_msgs/msg/Float64", schemas::FLOAT64);
    let img = Enc::new("sensor_msgs/msg/CompressedImage", schemas::COMPRESSED_IMAGE);
    let info = Enc::new("sensor_msgs/msg/CameraInfo", schemas::CAMERA_INFO);
    let pose = Enc::new("geometry_msgs/msg/PoseStamped", schemas::POSE_STAMPED);
    let boolm = Enc::new("std_msgs/msg/Bool", schemas::BOOL);
    let raw = Enc::new("sensor_msgs/msg/Image", schemas::IMAGE);
    let mut ch = Vec::new();
    for side in ["left", "right"] {
        let alt = side == "right" && faults.right_alternatives;
        let (arm_topic, arm) = if alt {
            ("/right/tcp_pose".to_string(), &pose)
        } else {
            (format!("/{side}/joint_states"), &js)
        };
        let (grip_topic, grip) = if alt {
            ("/right/gripper/closed".to_string(), &boolm)
        } else {
            (format!("/{side}/gripper/command"), &f64m)
        };
        let (img_topic, im) = if alt {
            ("/right/wrist_camera/image_raw".to_string(), &raw)
        } else {
            (format!("/{side}/wrist_camera/image/compressed"), &img)
        };
        let grip_channel = if side == "left" && faults.broken_gripper_schema {
            w.add_raw_channel(
                &grip_topic,
                grip.ty,
                "ros2msg",
                b"float64 data\nacme_msgs/Calibration calibration\n",
                "cdr",
            )
        } else {
            w.add_ros2_channel(&grip_topic, grip.ty, grip.text)
        };
        ch.push([
            w.add_ros2_channel(&arm_topic, arm.ty, arm.text)
                .expect("channel"),
            grip_channel.expect("channel"),
            w.add_ros2_channel(&img_topic, im.ty, im.text)
                .expect("channel"),
            w.add_ros2_channel(
                &format!("/{side}/wrist_camera/camera_info"),
                info.ty,
                schemas::CAMERA_INFO,
            )
            .expect("channel"),
        ]);
    }
    w.write_metadata("instruction", &[("instruction", INSTRUCTION)])
        .expect("metadata");
    // Events in time order: joints at 60 Hz, images, camera info and gripper at 30 Hz.
    let mut events: Vec<(u64, usize, usize, usize)> = Vec::new(); // (time, arm, kind, index)
    for j in 0..(2 * FRAMES) {
        for arm in 0..2 {
            let t = j as f64 / (2.0 * FPS);
            if arm == 1 {
                if let Some((a, b)) = faults.right_joint_gap {
                    if t >= a && t < b {
                        continue;
                    }
                }
            }
            events.push((ns(t), arm, 0, j));
        }
    }
    for k in 0..FRAMES {
        for arm in 0..2 {
            // The right camera runs 5 ms behind the left one.
            let t = frame_time(k) + 0.005 * arm as f64;
            events.push((ns(t) + 1, arm, 2, k));
            events.push((ns(t) + 2, arm, 3, k));
            events.push((ns(frame_time(k)), arm, 1, k));
        }
    }
    events.sort();
    for (t, arm, kind, i) in events {
        let side = if arm == 0 { "left" } else { "right" };
        match kind {
            0 if arm == 1 && faults.right_alternatives => {
                let mut v = pose.value();
                set_stamp(&mut v, t);
                let robot = Ur5e::new(tcp_offset());
                let q = joints(arm, i as f64 / (2.0 * FPS));
                let tcp = robot.flange_pose(&q) * tcp_offset();
                let r = tcp.rotation;
                for (k, x) in [
                    ("pose.position.x", tcp.translation.x),
                    ("pose.position.y", tcp.translation.y),
                    ("pose.position.z", tcp.translation.z),
                    ("pose.orientation.x", r.i),
                    ("pose.orientation.y", r.j),
                    ("pose.orientation.z", r.k),
                    ("pose.orientation.w", r.w),
                ] {
                    v.set(k, Value::F64(x)).expect("pose field");
                }
                w.write(ch[arm][0], t, &v).expect("write");
            }
            0 => {
                let mut v = js.value();
                set_stamp(&mut v, t);
                let q = joints(arm, i as f64 / (2.0 * FPS));
                let names = fram::geometry::UR_JOINTS
                    .iter()
                    .map(|n| Value::from(format!("{side}_{n}")))
                    .collect();
                v.set("name", Value::List(names)).expect("name");
                v.set("position", Value::F64s(q.to_vec())).expect("pos");
                w.write(ch[arm][0], t, &v).expect("write");
            }
            1 if arm == 1 && faults.right_alternatives => {
                let mut v = boolm.value();
                v.set("data", Value::Bool(i >= CLOSE_AT[arm]))
                    .expect("data");
                w.write(ch[arm][1], t, &v).expect("write");
            }
            1 => {
                let mut v = f64m.value();
                let closed = i >= CLOSE_AT[arm];
                v.set("data", Value::F64(if closed { 1.0 } else { 0.0 }))
                    .expect("data");
                if arm == 0 && faults.broken_gripper_schema {
                    let bytes = cdr::encode(&f64m.reg, f64m.ty, &v).expect("encode");
                    w.write_raw(ch[arm][1], t, t, &bytes).expect("write");
                } else {
                    w.write(ch[arm][1], t, &v).expect("write");
                }
            }
            2 if arm == 1 && faults.right_alternatives => {
                let mut v = raw.value();
                set_stamp(&mut v, t - 1);
                let rgb = image::load_from_memory(&jpeg(arm, i))
                    .expect("jpeg")
                    .to_rgb8();
                v.set("width", Value::U64(IMG_W.into())).expect("w");
                v.set("height", Value::U64(IMG_H.into())).expect("h");
                v.set("encoding", "rgb8".into()).expect("enc");
                v.set("step", Value::U64((IMG_W * 3).into())).expect("step");
                v.set("data", Value::Bytes(rgb.into_raw())).expect("data");
                w.write(ch[arm][2], t, &v).expect("write");
            }
            2 => {
                let mut v = img.value();
                let mut stamp = t - 1;
                if arm == 0 && faults.stamp_back_at == Some(i) {
                    stamp -= 50_000_000;
                }
                set_stamp(&mut v, stamp);
                v.set("format", "jpeg".into()).expect("format");
                let data = if arm == 1 && faults.bad_jpeg_at == Some(i) {
                    b"\xff\xd8 not a JPEG".to_vec()
                } else {
                    jpeg(arm, i)
                };
                v.set("data", Value::Bytes(data)).expect("data");
                w.write(ch[arm][2], t, &v).expect("write");
            }
            _ => {
                let mut v = info.value();
                set_stamp(&mut v, t);
                v.set("width", Value::U64(IMG_W.into())).expect("w");
                v.set("height", Value::U64(IMG_H.into())).expect("h");
                v.set("distortion_model", "plumb_bob".into())
                    .expect("model");
                v.set("d", Value::F64s(D.to_vec())).expect("d");
                v.set("k", Value::F64s(K.to_vec())).expect("k");
                w.write(ch[arm][3], t, &v).expect("write");
            }
        }
    }
    w.finish().expect("finish");
}

/// The TCP offset of `configs/ur5e_dual.toml`.
fn tcp_offset() -> nalgebra::Isometry3<f64> {
    nalgebra::Isometry3::translation(0.0, 0.0, 0.16)
}

/// The shipped layout at 64 px training images.
fn write_layout(dir: &Path, edit: impl Fn(String) -> String) -> PathBuf {
    let text = std::fs::read_to_string(root().join("configs/ur5e_dual.toml")).expect("layout");
    assert!(text.contains("image_size = 224"));
    let text = edit(text.replace("image_size = 224", "image_size = 64"));
    static N: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let p = dir.join(format!("layout{n}.toml"));
    std::fs::write(&p, text).expect("write layout");
    p
}

fn label(rec: &Path, layout: &Path, out: &Path) -> (bool, String) {
    run(bin("fram-label")
        .arg("mcap")
        .arg(rec)
        .arg("--layout")
        .arg(layout)
        .arg("--out")
        .arg(out)
        .args(["--jobs", "2"]))
}

fn files_in(dir: &Path) -> Vec<String> {
    common::files_in(dir)
}

/// A recording at `dir/{name}.mcap` whose right joint states pause from 1.0 to 1.4 s, labelled
/// with the shipped layout into `out`, which must succeed: the recording, the layout and the
/// output text.
fn label_with_gap(dir: &Path, name: &str, out: &Path) -> (PathBuf, PathBuf, String) {
    let rec = dir.join(format!("{name}.mcap"));
    write_recording(
        &rec,
        Faults {
            right_joint_gap: Some((1.0, 1.4)),
            ..Faults::default()
        },
    );
    let layout = write_layout(dir, |t| t);
    let (ok, text) = label(&rec, &layout, out);
    assert!(ok, "labelling {}: {text}", rec.display());
    (rec, layout, text)
}

/// Labels `rec` into `out`, which must fail and leave `out` empty: the output text.
fn label_fails(rec: &Path, layout: &Path, out: &Path) -> String {
    let (ok, text) = label(rec, layout, out);
    assert!(!ok, "labelling {} should fail: {text}", rec.display());
    assert!(
        files_in(out).is_empty(),
        "labelling {} failed but wrote {:?}",
        rec.display(),
        files_in(out)
    );
    text
}

/// A recording with `faults` at `dir/{name}.mcap`, labelled into `dir/out_{name}`, which must
/// fail and write nothing: the output text.
fn label_faulty(dir: &Path, name: &str, faults: Faults, layout: &Path) -> String {
    let rec = dir.join(format!("{name}.mcap"));
    write_recording(&rec, faults);
    label_fails(&rec, layout, &dir.join(format!("out_{name}")))
}

/// The timeline frame a stored stamp belongs to.
fn frame_of(stamp_ns: i64) -> usize {
    let t = (stamp_ns as u64 - ns(0.0)) as f64 * 1e-9;
    (t * FPS).round() as usize
}

/// Check the outputs `out/{stem}.hdf5` + `.labels.hdf5` against forward kinematics, the camera
/// model, the gripper schedule and the recorded pixels, independently composed here; returns the
/// frames kept and the valid points per view.
fn check_against_geometry(out: &Path, stem: &str, layout: &Path) -> (usize, [usize; 2]) {
    let labels = LabelReader::open(&out.join(format!("{stem}.labels.hdf5"))).expect("labels");
    let h = labels.header().clone();
    assert_eq!(h.views, vec!["left_wrist", "right_wrist"]);
    assert_eq!((h.k, h.h), (16, 16));
    assert_eq!(labels.demo_names(), vec!["demo_0", "demo_1"]);
    let src = RobotDemosFile::open(&out.join(format!("{stem}.hdf5"))).expect("demos");
    assert_eq!(
        src.format().expect("format").as_deref(),
        Some(fram::data::ROBOT_DEMOS_FORMAT)
    );
    assert_eq!(
        src.language_instruction().expect("instruction"),
        INSTRUCTION
    );

    let (layout_cfg, arms) = fram::data::Layout::load(layout).expect("layout parses");
    let lens = CameraModel::from_camera_info(IMG_W as usize, IMG_H as usize, "plumb_bob", &D, &K)
        .expect("camera")
        .centre_square(layout_cfg.image_size)
        .expect("crop");
    let mut total = 0;
    for name in labels.demo_names() {
        let l = labels.read_demo(&name).expect("demo");
        let stamps: Vec<i64> = hdf5::File::open(out.join(format!("{stem}.hdf5")))
            .and_then(|f| f.dataset(&format!("data/{name}/obs/timestamps_ns")))
            .and_then(|d| d.read_raw())
            .expect("timestamps");
        total += l.frames;
        assert_eq!(l.state.len(), l.frames * 20, "10-D state per arm");
        let (actions, cols) = src.read_matrix(&name, "actions").expect("actions");
        assert_eq!(cols, 14);
        for (t, stamp) in stamps.iter().enumerate().step_by(7) {
            let k = frame_of(*stamp);
            for (a, arm) in arms.iter().enumerate() {
                // Forward kinematics and the calibrated camera, composed here independently.
                let robot = Ur5e::new(arm.tcp_offset);
                let flange = arm.world_from_base * robot.flange_pose(&joints(a, frame_time(k)));
                let tcp = (flange * arm.tcp_offset).translation.vector;
                let cam = Camera::with_lens(Lens::Calibrated(lens), flange * arm.hand_eye);
                let p = cam.project(&tcp);
                let v = &l.views[a];
                let o = t * 16 * 9;
                assert!(
                    (v.points[o] as f64 - p.u).abs() < 1e-4
                        && (v.points[o + 1] as f64 - p.v).abs() < 1e-4
                        && (v.points[o + 2] as f64 - p.depth).abs() < 1e-4,
                    "{name} t={t} arm {a}: label {:?} vs projection {p:?}",
                    &v.points[o..o + 3]
                );
                // State: TCP in the arm's own base frame, then rot6d and the opening.
                let s = &l.state[(t * 2 + a) * 10..(t * 2 + a + 1) * 10];
                let in_base = arm
                    .world_from_base
                    .inverse_transform_point(&Point3::from(tcp));
                for i in 0..3 {
                    assert!((s[i] as f64 - in_base[i]).abs() < 1e-5, "state {s:?}");
                }
                let closed = k >= CLOSE_AT[a];
                assert_eq!(s[9] == 0.0, closed, "opening at frame {k}");
                assert_eq!(actions[t * 14 + a * 7 + 6], if closed { 1.0 } else { -1.0 });
                // The stored image is this frame's, of this arm's camera, cropped and resized.
                let img = src.read_frame(&name, &arm.spec.view, t).expect("frame");
                assert_eq!(img.dimensions(), (64, 64));
                let px = img.get_pixel(32, 32);
                let red = if a == 0 { 50 } else { 200 };
                assert!((px[0] as i32 - red).abs() <= 6, "red {px:?} arm {a}");
                assert!(
                    (px[2] as i32 - (2 * k + 20) as i32).abs() <= 6,
                    "blue {px:?}: frame {k} expected"
                );
            }
        }
    }
    let mut valid = [0usize; 2];
    for (v, n) in valid.iter_mut().enumerate() {
        *n = labels
            .demo_names()
            .iter()
            .map(|d| {
                labels.read_demo(d).expect("demo").views[v]
                    .valid
                    .iter()
                    .filter(|x| **x == 1)
                    .count()
            })
            .sum();
    }
    (total, valid)
}

#[test]
fn a_recording_becomes_labels_and_training_data_that_agree_with_the_geometry() {
    let tmp = tempfile::tempdir().expect("tmp");
    let out = tmp.path().join("out");
    let (rec, layout, text) = label_with_gap(tmp.path(), "stack_cups", &out);
    // The gap in the right arm's joint states splits the recording in two demos, reported.
    assert!(text.contains("2 demos"), "{text}");
    assert!(
        text.contains("dropped") && text.contains("right_wrist: no arm pose"),
        "{text}"
    );
    assert_eq!(
        files_in(&out),
        vec!["stack_cups.hdf5", "stack_cups.labels.hdf5"]
    );

    let (total, valid) = check_against_geometry(&out, "stack_cups", &layout);
    assert!((60..FRAMES).contains(&total), "{total} frames kept");
    for v in valid {
        assert!(
            v * 2 > total * 16,
            "{valid:?} valid points of {total} frames"
        );
    }
    let labels = LabelReader::open(&out.join("stack_cups.labels.hdf5")).expect("labels");
    assert_eq!(labels.demo_names(), vec!["demo_0", "demo_1"]);

    // inspect draws both wrist views side by side.
    let png = tmp.path().join("frame.png");
    let (ok, text) = run(bin("fram-label")
        .arg("inspect")
        .arg(out.join("stack_cups.labels.hdf5"))
        .args(["--demo", "1", "--frame", "3", "--out"])
        .arg(&png));
    assert!(ok, "{text}");
    let pic = image::open(&png).expect("png").to_rgb8();
    assert!(pic.width() >= 2 * 64, "{:?}", pic.dimensions());

    // A second run never overwrites.
    let before = std::fs::read(out.join("stack_cups.hdf5")).expect("read");
    let (ok, text) = label(&rec, &layout, &out);
    assert!(!ok && text.contains("already exists"), "{text}");
    assert_eq!(
        std::fs::read(out.join("stack_cups.hdf5")).expect("read"),
        before
    );
}

#[test]
fn tcp_poses_bool_grippers_and_raw_images_give_the_same_geometry() {
    let tmp = tempfile::tempdir().expect("tmp");
    let rec = tmp.path().join("alt.mcap");
    write_recording(
        &rec,
        Faults {
            right_joint_gap: Some((1.0, 1.4)),
            right_alternatives: true,
            ..Faults::default()
        },
    );
    let layout = write_layout(tmp.path(), right_alternatives_layout);
    let out = tmp.path().join("out");
    let (ok, text) = label(&rec, &layout, &out);
    assert!(ok, "{text}");
    let (total, valid) = check_against_geometry(&out, "alt", &layout);
    assert!((60..FRAMES).contains(&total), "{total} frames kept");
    assert!(valid.iter().all(|v| v * 2 > total * 16), "{valid:?}");
}

#[test]
fn a_truncated_recording_keeps_what_came_before_the_damage() {
    let tmp = tempfile::tempdir().expect("tmp");
    let full = tmp.path().join("full.mcap");
    write_recording(&full, Faults::default());
    let bytes = std::fs::read(&full).expect("read");
    // A recorder killed mid-write: no summary, no footer, a cut-off chunk.
    let rec = tmp.path().join("cut.mcap");
    std::fs::write(&rec, &bytes[..bytes.len() * 6 / 10]).expect("write");
    let layout = write_layout(tmp.path(), |t| t);
    let out = tmp.path().join("out");
    let (ok, text) = label(&rec, &layout, &out);
    assert!(ok, "{text}");
    assert!(text.contains("truncated recording"), "{text}");
    let labels = LabelReader::open(&out.join("cut.labels.hdf5")).expect("labels");
    let frames: usize = labels
        .demo_names()
        .iter()
        .map(|n| labels.read_demo(n).expect("demo").frames)
        .sum();
    assert!((20..FRAMES - 10).contains(&frames), "{frames} frames kept");
}

#[test]
fn damaged_or_inconsistent_recordings_fail_naming_the_problem_and_write_nothing() {
    let tmp = tempfile::tempdir().expect("tmp");
    let layout = write_layout(tmp.path(), |t| t);
    let good = tmp.path().join("good.mcap");
    write_recording(&good, Faults::default());
    let bytes = std::fs::read(&good).expect("read");

    // Damage in the middle, followed by valid data: an error, not a silent cut.
    let corrupt = tmp.path().join("corrupt.mcap");
    let mut b = bytes.clone();
    let mid = b.len() / 2;
    b[mid..mid + 64].iter_mut().for_each(|x| *x ^= 0x5a);
    std::fs::write(&corrupt, &b).expect("write");
    let text = label_fails(&corrupt, &layout, &tmp.path().join("out_corrupt"));
    assert!(text.contains("corrupt.mcap"), "{text}");

    // A topic the layout names but the recording lacks.
    let renamed = write_layout(tmp.path(), |t| {
        t.replace("/right/wrist_camera/camera_info", "/right/cam/info")
    });
    let text = label_fails(&good, &renamed, &tmp.path().join("out_missing"));
    assert!(text.contains("/right/cam/info"), "{text}");

    // A topic of the wrong type.
    let wrong = write_layout(tmp.path(), |t| {
        t.replace(
            "info_topic = \"/right/wrist_camera/camera_info\"",
            "info_topic = \"/right/joint_states\"",
        )
    });
    let (ok, text) = label(&good, &wrong, &tmp.path().join("out_type"));
    assert!(!ok, "{text}");
    assert!(
        text.contains("/right/joint_states") && text.contains("sensor_msgs/msg/CameraInfo"),
        "{text}"
    );

    // Joint names without the layout's prefix.
    let prefix = write_layout(tmp.path(), |t| {
        t.replace("joint_prefix = \"left_\"", "joint_prefix = \"l_\"")
    });
    let (ok, text) = label(&good, &prefix, &tmp.path().join("out_prefix"));
    assert!(!ok, "{text}");
    assert!(
        text.contains("/left/joint_states") && text.contains("l_shoulder_pan_joint"),
        "{text}"
    );

    // A schema that does not parse (a type the file does not define).
    let faults = Faults {
        broken_gripper_schema: true,
        ..Faults::default()
    };
    let text = label_faulty(tmp.path(), "schema", faults, &layout);
    assert!(
        text.contains("/left/gripper/command") && text.contains("acme_msgs/Calibration"),
        "{text}"
    );

    // An image stamped before the previous one: the topic and the time are named.
    let faults = Faults {
        stamp_back_at: Some(50),
        ..Faults::default()
    };
    let text = label_faulty(tmp.path(), "back", faults, &layout);
    assert!(
        text.contains("/left/wrist_camera/image/compressed") && text.contains("non-monotonic"),
        "{text}"
    );

    // An image that does not decode, early in pass 2: the decoder's error names the topic (not
    // the reader, which it stops), and nothing is left behind.
    let faults = Faults {
        bad_jpeg_at: Some(3),
        ..Faults::default()
    };
    let text = label_faulty(tmp.path(), "bad_jpeg", faults, &layout);
    assert!(
        text.contains("/right/wrist_camera/image/compressed")
            && text.contains("cannot decode")
            && !text.contains("writer stopped"),
        "{text}"
    );
}

#[test]
fn fram_train_trains_on_the_labelled_recording() {
    let tmp = tempfile::tempdir().expect("tmp");
    let data = tmp.path().join("data");
    label_with_gap(tmp.path(), "rec", &data);
    // The tiny model with the dual-arm shapes of configs/ur5e_dual_train.toml.
    let tiny = std::fs::read_to_string(root().join("configs/tiny.toml")).expect("tiny.toml");
    let base = common::dual_arm(tiny.split("\n[data]").next().expect("text"));
    assert!(
        base.contains("left_wrist")
            && base.contains("state_dim = 20")
            && base.contains("action_dim = 14")
    );
    let cfg = tmp.path().join("ur5e_tiny.toml");
    std::fs::write(
        &cfg,
        format!("{base}\n[data]\ndemos = [\"{}\"]\n", data.display()),
    )
    .expect("config");
    let run_dir = tmp.path().join("run");
    let (ok, text) = run(bin("fram-train")
        .arg("--config")
        .arg(&cfg)
        .arg("--run-dir")
        .arg(&run_dir)
        .args(["--steps", "10"]));
    assert!(ok, "{text}");
    let metrics = std::fs::read_to_string(run_dir.join("metrics.jsonl")).expect("metrics");
    let train: Vec<serde_json::Value> = metrics
        .lines()
        .map(|l| serde_json::from_str(l).expect("json"))
        .filter(|l: &serde_json::Value| l["split"] == "train")
        .collect();
    let last = train.last().expect("a train line");
    for key in ["total", "fm", "kp"] {
        let v = last[key].as_f64().expect(key);
        assert!(v.is_finite() && v > 0.0, "{key}: {last}");
    }

    // After normalisation every motion dimension of both arms is at unit scale (raw UR5e
    // actions are ≈ 1e-3 m or rad per frame); the grippers stay ±1.
    let views = vec!["left_wrist".to_string(), "right_wrist".to_string()];
    let ds = fram::data::Dataset::open(
        std::slice::from_ref(&data),
        None,
        &fram::data::Expect {
            k: 16,
            horizon: 16,
            views: &views,
            action_dim: 14,
            state_dim: 20,
        },
        1,
    )
    .expect("dataset");
    assert_eq!(ds.normalization().gripper_dims, vec![6, 13]);
    for (c, (sd, lo, hi)) in norm::normalized_action_stats(&ds).into_iter().enumerate() {
        if c == 6 || c == 13 {
            assert!(lo >= -1.0 && hi <= 1.0, "gripper dim {c}: [{lo}, {hi}]");
            continue;
        }
        assert!(hi - lo < 0.1, "dim {c}: raw range [{lo}, {hi}]");
        assert!((0.5..=2.0).contains(&sd), "dim {c}: normalised std {sd}");
    }

    // The same data refuses a model with LIBERO's shapes, naming both.
    let libero = tmp.path().join("libero_tiny.toml");
    std::fs::write(
        &libero,
        format!(
            "{}\n[data]\ndemos = [\"{}\"]\n",
            tiny.split("\n[data]").next().expect("text").replace(
                "views = [\"agentview\", \"eye_in_hand\"]",
                "views = [\"left_wrist\", \"right_wrist\"]"
            ),
            data.display()
        ),
    )
    .expect("config");
    let (ok, text) = run(bin("fram-train")
        .arg("--config")
        .arg(&libero)
        .arg("--run-dir")
        .arg(tmp.path().join("run2"))
        .args(["--steps", "1"]));
    assert!(!ok, "{text}");
    assert!(
        text.contains("not 7-D") && text.contains("14 columns"),
        "{text}"
    );
}

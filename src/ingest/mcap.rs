//! The `fram-label mcap` job: a dual-arm UR5e recording (MCAP, ROS 2 messages decoded from the
//! schemas stored in the file) and its recording layout in; out `DIR/<stem>.hdf5` (training data,
//! [`crate::data::robot_demos`]) and `DIR/<stem>.labels.hdf5` (the LIBERO path's label file).
//!
//! Pass 1 reads everything but pixels: joint states (or TCP poses), gripper commands, camera info
//! and image stamps. Frames are the timeline camera's images; at each, every arm's pose is
//! resampled (linear or nearest, within `max_gap_s`), its gripper command held, and its camera's
//! nearest image taken (within `max_gap_s`). Frames missing anything end a segment; each segment
//! of at least two frames is a demo, and what was dropped is reported. Each arm is labelled with
//! the shared generator on its own wrist camera (one view per arm, its own subtasks). Pass 2
//! decodes only the images the frames use, crops and resizes them, and writes them frame by frame.
//!
//! Stamps: messages with a `header` are placed at `header.stamp` (the sensor's time); gripper
//! commands without one (`Float64`, `Bool`) at their log time.
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use rayon::prelude::*;

use crate::data::cdr::Value;
use crate::data::files::{check_collisions_by, collect_files, combine_hashes, output_path};
use crate::data::labels_file::DemoLabels;
use crate::data::libero::DataError;
use crate::data::mcap_reader::{McapError, Message, ReadReport, Recording, Truncation};
use crate::data::recording_layout::{Arm, GripperType, Layout, Resample};
use crate::data::robot_demos::{
    self, compress_frame, CompressedFrame, FileInfo, RobotDemo, RobotDemosFile, RobotDemosWriter,
};
use crate::data::ros_image;
use crate::data::ros_msg::normalize_type_name;
use crate::geometry::camera::Lens;
use crate::geometry::distortion::CameraModel;
use crate::geometry::ur5e::UR_JOINTS;
use crate::geometry::Ur5e;
use crate::ingest::ur_track::{self, held, joints_at, nearest_at, pose_at, segments, Pick};
use crate::label::job::{label_header, write_label_file, JobError, LabelledFile};
use crate::label::{label_demo, LabelConfig, LabelError, Scene, ViewCamera, ViewMount};
use crate::util::PathIoError;

/// What can go wrong turning one recording into training data.
#[derive(Debug, thiserror::Error)]
pub enum McapJobError {
    #[error(transparent)]
    Mcap(#[from] McapError),
    #[error(transparent)]
    Data(#[from] DataError),
    #[error(transparent)]
    Job(#[from] JobError),
    #[error("{file}: topic {topic} has type {found}; the layout needs {expected}")]
    TopicType {
        file: String,
        topic: String,
        found: String,
        expected: String,
    },
    #[error("{file}: topic {topic}: {message}")]
    NoData {
        file: String,
        topic: String,
        message: String,
    },
    #[error("{file}: camera info on {topic}: {message}")]
    Camera {
        file: String,
        topic: String,
        message: String,
    },
    #[error("{file}: {demo} ({view}): {source}")]
    Label {
        file: String,
        demo: String,
        view: String,
        #[source]
        source: LabelError,
    },
    #[error("{file}: no stretch of two or more frames has every arm's data: {why}")]
    NoFrames { file: String, why: String },
    #[error("{0} already exists; choose another --out (fram-label mcap never overwrites)")]
    Exists(String),
    #[error(transparent)]
    Io(#[from] PathIoError),
}

/// Settings of a recording labelling run.
#[derive(Debug, Clone)]
pub struct McapSettings {
    pub cfg: LabelConfig,
    /// Preview pictures per recording.
    pub previews: usize,
}

/// Frames left out of the demos.
#[derive(Debug, Clone, PartialEq)]
pub struct Dropped {
    /// Seconds from the first timeline frame.
    pub start_s: f64,
    pub end_s: f64,
    pub frames: usize,
    pub reason: String,
}

/// Result of one recording.
#[derive(Debug, Clone)]
pub struct McapSummary {
    pub input: PathBuf,
    pub demos_file: PathBuf,
    pub instruction: String,
    /// Frames of the timeline camera.
    pub timeline_frames: usize,
    pub dropped: Vec<Dropped>,
    /// The damaged or cut-off tail that was left out, if any.
    pub truncated: Option<Truncation>,
    /// The label file (views in arm order).
    pub labels: LabelledFile,
    /// Temporaries of the demo file that killed runs had left, removed.
    pub removed_temporaries: Vec<PathBuf>,
}

/// Stage of the job, for progress bars: (stage, done, total).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// Messages read in pass 1.
    Scan,
    /// Images written in pass 2.
    Images,
}

/// `DIR/X.hdf5` and `DIR/X.labels.hdf5` for recording `X.mcap`.
pub fn output_paths(out_dir: &Path, input: &Path) -> (PathBuf, PathBuf) {
    let stem = input
        .file_stem()
        .and_then(|n| n.to_str())
        .unwrap_or("recording");
    let demos = out_dir.join(format!("{stem}.hdf5"));
    let labels = output_path(out_dir, &demos);
    (demos, labels)
}

/// The recordings among `paths` (`*.mcap`; directories searched recursively), refusing two that
/// would write the same outputs in `out_dir`.
pub fn collect_recordings(paths: &[PathBuf], out_dir: &Path) -> Result<Vec<PathBuf>, JobError> {
    let is_mcap = |p: &Path| p.extension().is_some_and(|x| x == "mcap");
    let inputs = collect_files(paths, &is_mcap, ".mcap recordings")?;
    check_collisions_by(&inputs, &|i| output_paths(out_dir, i).0)?;
    Ok(inputs)
}

/// One arm's pass-1 data.
#[derive(Default)]
struct ArmData {
    /// Flange poses in the base frame (from joints by FK, or from TCP poses).
    joints: Vec<(i64, [f64; 6])>,
    poses: Vec<(i64, Isometry3<f64>)>,
    gripper: Vec<(i64, bool)>,
    /// Image stamps with each image's ordinal on the image topic.
    images: Vec<(i64, usize)>,
    info: Option<(CameraModel, (usize, usize))>,
    /// Joint names seen on the joint topic (for the error when this arm's are missing).
    names_seen: Vec<String>,
}

fn stamp(msg: &Message) -> Result<i64, String> {
    let t = msg
        .value
        .time_ns_at("header.stamp")
        .map_err(|e| e.to_string())?;
    if t == 0 {
        return Err("header.stamp is zero (the driver did not stamp it)".into());
    }
    Ok(t)
}

fn push_increasing<T>(s: &mut Vec<(i64, T)>, t: i64, v: T, what: &str) -> Result<(), String> {
    if let Some((last, _)) = s.last() {
        if t <= *last {
            return Err(format!(
                "non-monotonic {what}: {} s after {} s",
                secs(t),
                secs(*last)
            ));
        }
    }
    s.push((t, v));
    Ok(())
}

fn secs(ns: i64) -> String {
    format!("{:.6}", ns as f64 * 1e-9)
}

/// This arm's UR joint vector from a `JointState`, `None` when the message does not name them.
fn ur_joints(msg: &Value, prefix: &str) -> Result<Option<[f64; 6]>, String> {
    let names = msg.strs_at("name").map_err(|e| e.to_string())?;
    let pos = msg.f64s_at("position").map_err(|e| e.to_string())?;
    let mut q = [0.0; 6];
    for (j, n) in UR_JOINTS.iter().enumerate() {
        let want = format!("{prefix}{n}");
        let Some(i) = names.iter().position(|x| *x == want) else {
            return Ok(None);
        };
        let v = *pos.get(i).ok_or_else(|| {
            format!(
                "joint {want} has no position ({} names, {} positions)",
                names.len(),
                pos.len()
            )
        })?;
        if !v.is_finite() {
            return Err(format!("joint {want} has position {v}"));
        }
        q[j] = v;
    }
    Ok(Some(q))
}

fn tcp_pose(msg: &Value) -> Result<Isometry3<f64>, String> {
    let f = |p: &str| msg.f64_at(p).map_err(|e| e.to_string());
    let (x, y, z) = (
        f("pose.position.x")?,
        f("pose.position.y")?,
        f("pose.position.z")?,
    );
    let (qx, qy, qz, qw) = (
        f("pose.orientation.x")?,
        f("pose.orientation.y")?,
        f("pose.orientation.z")?,
        f("pose.orientation.w")?,
    );
    let n = (qx * qx + qy * qy + qz * qz + qw * qw).sqrt();
    if ![x, y, z, n].iter().all(|v| v.is_finite()) || (n - 1.0).abs() > 1e-3 {
        return Err(format!(
            "TCP pose is not finite or its quaternion is not unit (norm {n:.4})"
        ));
    }
    Ok(Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_quaternion(Quaternion::new(qw, qx, qy, qz)),
    ))
}

fn gripper_value(msg: &Message, arm: &Arm) -> Result<(i64, f64), String> {
    let g = &arm.spec.gripper;
    match g.kind {
        GripperType::Float64 => {
            let v = msg.value.f64_at("data").map_err(|e| e.to_string())?;
            Ok((msg.log_time_ns as i64, v))
        }
        GripperType::Bool => {
            let v = msg.value.bool_at("data").map_err(|e| e.to_string())?;
            Ok((msg.log_time_ns as i64, if v { 1.0 } else { 0.0 }))
        }
        GripperType::JointState => {
            let names = msg.value.strs_at("name").map_err(|e| e.to_string())?;
            let pos = msg.value.f64s_at("position").map_err(|e| e.to_string())?;
            let i = match &g.joint {
                Some(j) => names.iter().position(|n| n == j).ok_or_else(|| {
                    format!("no gripper joint {j:?} (names: {})", names.join(", "))
                })?,
                None => 0,
            };
            let v = *pos
                .get(i)
                .ok_or_else(|| "gripper JointState has no position".to_string())?;
            Ok((stamp(msg)?, v))
        }
    }
}

fn camera_info(v: &Value) -> Result<(CameraModel, (usize, usize)), String> {
    let e = |x: crate::data::cdr::ValueError| x.to_string();
    let w = v.u64_at("width").map_err(e)? as usize;
    let h = v.u64_at("height").map_err(e)? as usize;
    let model = v.str_at("distortion_model").map_err(e)?.to_owned();
    let d = v.f64s_at("d").map_err(e)?.into_owned();
    let k = v.f64s_at("k").map_err(e)?;
    let k: [f64; 9] = k
        .as_ref()
        .try_into()
        .map_err(|_| format!("k has {} values, expected 9", k.len()))?;
    let cam = CameraModel::from_camera_info(w, h, &model, &d, &k).map_err(|e| e.to_string())?;
    Ok((cam, (w, h)))
}

fn expected_types(arm: &Arm) -> Vec<(String, Vec<&'static str>)> {
    let s = &arm.spec;
    let mut out = Vec::new();
    if let Some(t) = &s.joint_state_topic {
        out.push((t.clone(), vec!["sensor_msgs/msg/JointState"]));
    }
    if let Some(t) = &s.tcp_pose_topic {
        out.push((t.clone(), vec!["geometry_msgs/msg/PoseStamped"]));
    }
    let g = match s.gripper.kind {
        GripperType::Float64 => "std_msgs/msg/Float64",
        GripperType::Bool => "std_msgs/msg/Bool",
        GripperType::JointState => "sensor_msgs/msg/JointState",
    };
    out.push((s.gripper.topic.clone(), vec![g]));
    out.push((
        s.camera.image_topic.clone(),
        vec!["sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image"],
    ));
    out.push((
        s.camera.info_topic.clone(),
        vec!["sensor_msgs/msg/CameraInfo"],
    ));
    out
}

/// Check that every topic the layout names has the type it needs (missing topics are reported
/// by the reader, with the topics the file has).
fn check_types(rec: &Recording, arms: &[Arm]) -> Result<(), McapJobError> {
    let types: HashMap<String, String> = rec
        .topics()
        .into_iter()
        .map(|t| {
            let n = normalize_type_name(&t.type_name).unwrap_or(t.type_name.clone());
            (t.topic, n)
        })
        .collect();
    for arm in arms {
        for (topic, want) in expected_types(arm) {
            if let Some(found) = types.get(&topic) {
                if !want.contains(&found.as_str()) {
                    return Err(McapJobError::TopicType {
                        file: rec.path().display().to_string(),
                        topic,
                        found: found.clone(),
                        expected: want.join(" or "),
                    });
                }
            }
        }
    }
    Ok(())
}

/// Pass 1: everything but pixels.
fn scan(
    rec: &Recording,
    layout: &Layout,
    arms: &[Arm],
    progress: &(dyn Fn(Stage, u64, u64) + Sync),
) -> Result<(Vec<ArmData>, Option<Truncation>), McapJobError> {
    let topics = layout.topics();
    let refs: Vec<&str> = topics.iter().map(String::as_str).collect();
    let total: u64 = rec
        .topics()
        .iter()
        .filter(|t| topics.contains(&t.topic))
        .filter_map(|t| t.message_count)
        .sum();
    let mut data: Vec<ArmData> = arms.iter().map(|_| ArmData::default()).collect();
    let mut done = 0u64;
    let report = rec.read(&refs, &mut |msg| {
        done += 1;
        if done % 256 == 0 {
            progress(Stage::Scan, done, total);
        }
        for (arm, d) in arms.iter().zip(data.iter_mut()) {
            let s = &arm.spec;
            if s.joint_state_topic.as_deref() == Some(msg.topic) {
                match ur_joints(&msg.value, &s.joint_prefix)? {
                    Some(q) => push_increasing(&mut d.joints, stamp(msg)?, q, "header.stamp")?,
                    None => {
                        if d.names_seen.is_empty() {
                            let names = msg.value.strs_at("name").map_err(|e| e.to_string())?;
                            d.names_seen = names.iter().map(|n| n.to_string()).collect();
                        }
                    }
                }
            }
            if s.tcp_pose_topic.as_deref() == Some(msg.topic) {
                push_increasing(
                    &mut d.poses,
                    stamp(msg)?,
                    tcp_pose(&msg.value)?,
                    "header.stamp",
                )?;
            }
            if s.gripper.topic == msg.topic {
                let (t, v) = gripper_value(msg, arm)?;
                if !v.is_finite() {
                    return Err(format!("gripper value {v}"));
                }
                // Commands at one log time: the later one wins.
                if d.gripper.last().is_some_and(|(l, _)| *l == t) {
                    d.gripper.pop();
                }
                d.gripper.push((t, s.gripper.closed(v)));
            }
            if s.camera.image_topic == msg.topic {
                let ordinal = d.images.len();
                push_increasing(&mut d.images, stamp(msg)?, ordinal, "header.stamp")?;
            }
            if s.camera.info_topic == msg.topic && d.info.is_none() {
                d.info = Some(camera_info(&msg.value)?);
            }
        }
        Ok(())
    })?;
    progress(Stage::Scan, done, total.max(done));
    let file = rec.path().display().to_string();
    for (arm, d) in arms.iter().zip(&data) {
        let s = &arm.spec;
        let none = |topic: &str, message: String| McapJobError::NoData {
            file: file.clone(),
            topic: topic.to_owned(),
            message,
        };
        if let Some(t) = &s.joint_state_topic {
            if d.joints.is_empty() {
                let want: Vec<String> = UR_JOINTS
                    .iter()
                    .map(|n| format!("{}{n}", s.joint_prefix))
                    .collect();
                return Err(none(
                    t,
                    format!(
                        "no JointState names all of {} (names seen: {}); set arms.joint_prefix",
                        want.join(", "),
                        if d.names_seen.is_empty() {
                            "none, the topic has no messages".into()
                        } else {
                            d.names_seen.join(", ")
                        }
                    ),
                ));
            }
        }
        if let Some(t) = &s.tcp_pose_topic {
            if d.poses.is_empty() {
                return Err(none(t, "no TCP pose messages".into()));
            }
        }
        if d.gripper.is_empty() {
            return Err(none(&s.gripper.topic, "no gripper messages".into()));
        }
        if d.images.is_empty() {
            return Err(none(&s.camera.image_topic, "no image messages".into()));
        }
        if d.info.is_none() {
            return Err(none(&s.camera.info_topic, "no CameraInfo message".into()));
        }
    }
    Ok((data, report.truncated))
}

/// One frame of the timeline, per arm: flange pose (base frame), gripper closed, image ordinal.
#[derive(Clone)]
struct FrameArm {
    flange: Isometry3<f64>,
    joints: [f64; 6],
    closed: bool,
    image: usize,
}

/// Resample every arm at every timeline frame; `Err(reason)` where something is missing.
fn resample(
    layout: &Layout,
    arms: &[Arm],
    data: &[ArmData],
    timeline: &[i64],
) -> Vec<Result<Vec<FrameArm>, String>> {
    let gap = (layout.max_gap_s * 1e9).round() as i64;
    let pick = match layout.resample {
        Resample::Linear => Pick::Linear,
        Resample::Nearest => Pick::Nearest,
    };
    let robots: Vec<Ur5e> = arms.iter().map(|a| Ur5e::new(a.tcp_offset)).collect();
    timeline
        .par_iter()
        .map(|&t| {
            let mut out = Vec::with_capacity(arms.len());
            let mut why = Vec::new();
            for ((arm, d), robot) in arms.iter().zip(data).zip(&robots) {
                let view = &arm.spec.view;
                let pose = if arm.spec.joint_state_topic.is_some() {
                    joints_at(&d.joints, t, gap, pick).map(|q| (robot.flange_pose(&q), q))
                } else {
                    pose_at(&d.poses, t, gap, pick)
                        .map(|p| (p * arm.tcp_offset.inverse(), [0.0; 6]))
                };
                if pose.is_none() {
                    why.push(format!("{view}: no arm pose within {} s", layout.max_gap_s));
                }
                let closed = held(&d.gripper, t);
                if closed.is_none() {
                    why.push(format!("{view}: no gripper command yet"));
                }
                let image = nearest_at(&d.images, t, gap);
                if image.is_none() {
                    why.push(format!("{view}: no image within {} s", layout.max_gap_s));
                }
                if let (Some((flange, joints)), Some(closed), Some(image)) = (pose, closed, image) {
                    out.push(FrameArm {
                        flange,
                        joints,
                        closed,
                        image,
                    });
                }
            }
            if why.is_empty() {
                Ok(out)
            } else {
                Err(why.join("; "))
            }
        })
        .collect()
}

/// Runs of frames left out, with their reasons.
fn dropped_runs(
    frames: &[Result<Vec<FrameArm>, String>],
    kept: &[std::ops::Range<usize>],
    timeline: &[i64],
) -> Vec<Dropped> {
    let mut keep = vec![false; frames.len()];
    for r in kept {
        keep[r.clone()].iter_mut().for_each(|k| *k = true);
    }
    let mut out = Vec::new();
    let mut i = 0;
    while i < frames.len() {
        if keep[i] {
            i += 1;
            continue;
        }
        let start = i;
        let mut reasons: Vec<String> = Vec::new();
        while i < frames.len() && !keep[i] {
            let r = match &frames[i] {
                Err(r) => r.clone(),
                Ok(_) => "segment shorter than two frames".into(),
            };
            if !reasons.contains(&r) {
                reasons.push(r);
            }
            i += 1;
        }
        let t0 = timeline[0];
        out.push(Dropped {
            start_s: (timeline[start] - t0) as f64 * 1e-9,
            end_s: (timeline[i - 1] - t0) as f64 * 1e-9,
            frames: i - start,
            reason: reasons.join(" | "),
        });
    }
    out
}

/// A labelled demo: what goes into both files.
struct Built {
    demo: RobotDemo,
    labels: DemoLabels,
    /// (arm, image ordinal) of every frame, frame-major.
    images: Vec<Vec<usize>>,
}

fn build_demo(
    name: &str,
    frames: &[Vec<FrameArm>],
    stamps: &[i64],
    arms: &[Arm],
    lenses: &[CameraModel],
    cfg: &LabelConfig,
    file: &str,
) -> Result<Built, McapJobError> {
    let t_len = frames.len();
    let na = arms.len();
    let mut per_arm: Vec<DemoLabels> = Vec::with_capacity(na);
    let mut actions = vec![0.0; t_len * 7 * na];
    for (a, arm) in arms.iter().enumerate() {
        let flanges: Vec<Isometry3<f64>> = frames.iter().map(|f| f[a].flange).collect();
        let closed: Vec<bool> = frames.iter().map(|f| f[a].closed).collect();
        let track = ur_track::flange_track(
            &arm.world_from_base,
            &flanges,
            &arm.tcp_offset,
            &closed,
            arm.spec.gripper.open_width,
        );
        let scene = Scene {
            world_from_base: arm.world_from_base,
            hand_from_site: arm.tcp_offset,
            views: vec![ViewCamera {
                view: arm.spec.view.clone(),
                camera: arm.spec.camera.image_topic.clone(),
                lens: Lens::Calibrated(lenses[a]),
                mount: ViewMount::Wrist {
                    hand_from_cam: arm.hand_eye,
                },
            }],
        };
        let l = label_demo(name, &track, &scene, cfg).map_err(|source| McapJobError::Label {
            file: file.to_owned(),
            demo: name.to_owned(),
            view: arm.spec.view.clone(),
            source,
        })?;
        for (t, act) in ur_track::arm_actions(&track, &arm.world_from_base)
            .iter()
            .enumerate()
        {
            actions[(t * na + a) * 7..(t * na + a + 1) * 7].copy_from_slice(act);
        }
        per_arm.push(l);
    }
    // One label file demo: views in arm order, the state concatenated per frame.
    let sd = per_arm[0].state.len() / t_len;
    let mut state = Vec::with_capacity(t_len * sd * na);
    for t in 0..t_len {
        for l in &per_arm {
            state.extend_from_slice(&l.state[t * sd..(t + 1) * sd]);
        }
    }
    let interval_end = per_arm[0].interval_end.clone();
    let views = per_arm.into_iter().flat_map(|l| l.views).collect();
    let labels = DemoLabels {
        name: name.to_owned(),
        frames: t_len,
        views,
        state,
        interval_end,
    };
    let demo = RobotDemo {
        name: name.to_owned(),
        timestamps_ns: stamps.to_vec(),
        actions,
        joint_states: frames
            .iter()
            .flat_map(|f| f.iter().flat_map(|a| a.joints))
            .collect(),
        gripper_closed: frames
            .iter()
            .flat_map(|f| f.iter().map(|a| u8::from(a.closed)))
            .collect(),
    };
    let images = frames
        .iter()
        .map(|f| f.iter().map(|a| a.image).collect())
        .collect();
    Ok(Built {
        demo,
        labels,
        images,
    })
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> McapJobError + '_ {
    move |source| PathIoError::at(path)(source).into()
}

/// Each arm's camera model for the square crop of `image_size` the training data stores.
fn lens_models(
    arms: &[Arm],
    data: &[ArmData],
    image_size: usize,
    file: &str,
) -> Result<Vec<CameraModel>, McapJobError> {
    arms.iter()
        .zip(data)
        .map(|(arm, d)| {
            let (cam, _) = d.info.as_ref().expect("checked in scan");
            cam.centre_square(image_size)
                .map_err(|e| McapJobError::Camera {
                    file: file.to_string(),
                    topic: arm.spec.camera.info_topic.clone(),
                    message: e.to_string(),
                })
        })
        .collect()
}

/// The demo file's provenance: the instruction, the views, the recording and the layout file.
fn file_info(
    input: &Path,
    layout_path: &Path,
    image_size: usize,
    instruction: &str,
    views: &[String],
) -> Result<FileInfo, McapJobError> {
    let abs_input = std::fs::canonicalize(input).map_err(io(input))?;
    let layout_text = std::fs::read_to_string(layout_path).map_err(io(layout_path))?;
    Ok(FileInfo {
        instruction: instruction.to_string(),
        views: views.to_vec(),
        source: input
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
        source_path: abs_input.display().to_string(),
        layout: layout_text,
        image_size,
    })
}

/// Adds the demos to the writer: per arm, (image ordinal) → every (demo, frame) that shows it,
/// and the number of images to write.
#[allow(clippy::type_complexity)]
fn add_demos(
    w: &mut RobotDemosWriter,
    built: &[Built],
    arms: usize,
) -> Result<(Vec<HashMap<usize, Vec<(usize, usize)>>>, u64), McapJobError> {
    let mut targets: Vec<HashMap<usize, Vec<(usize, usize)>>> = vec![HashMap::new(); arms];
    let mut n_images = 0u64;
    for b in built {
        let di = w.add_demo(&b.demo)?;
        for (t, per) in b.images.iter().enumerate() {
            for (a, o) in per.iter().enumerate() {
                targets[a].entry(*o).or_default().push((di, t));
                n_images += 1;
            }
        }
    }
    Ok((targets, n_images))
}

/// Label one recording into `out_dir`.
pub fn label_recording(
    input: &Path,
    layout_path: &Path,
    layout: &Layout,
    arms: &[Arm],
    out_dir: &Path,
    s: &McapSettings,
    progress: &(dyn Fn(Stage, u64, u64) + Sync),
) -> Result<McapSummary, McapJobError> {
    s.cfg.validate().map_err(|source| McapJobError::Label {
        file: input.display().to_string(),
        demo: String::new(),
        view: String::new(),
        source,
    })?;
    let (demos_path, labels_path) = output_paths(out_dir, input);
    for p in [&demos_path, &labels_path] {
        if p.exists() {
            return Err(McapJobError::Exists(p.display().to_string()));
        }
    }
    let rec = Recording::open(input)?;
    let file = input.display().to_string();
    check_types(&rec, arms)?;
    let (data, truncated) = scan(&rec, layout, arms, progress)?;
    // The frames of the timeline camera (the layout's, else the first arm's) set the clock.
    let tl = layout
        .timeline
        .as_ref()
        .and_then(|v| arms.iter().position(|a| &a.spec.view == v))
        .unwrap_or(0);
    let timeline: Vec<i64> = data[tl].images.iter().map(|(t, _)| *t).collect();
    let lenses = lens_models(arms, &data, layout.image_size, &file)?;

    let frames = resample(layout, arms, &data, &timeline);
    let ok: Vec<bool> = frames.iter().map(Result::is_ok).collect();
    let kept = segments(&ok, 2);
    let dropped = dropped_runs(&frames, &kept, &timeline);
    if kept.is_empty() {
        let why = dropped.first().map_or_else(
            || "the timeline camera has no frames".to_string(),
            |d| d.reason.clone(),
        );
        return Err(McapJobError::NoFrames { file, why });
    }
    // The recording's own instruction (its `instruction` metadata), else the layout's.
    let instruction = rec
        .metadata("instruction")
        .and_then(|m| m.get("instruction").cloned())
        .filter(|s| !s.trim().is_empty())
        .unwrap_or_else(|| layout.instruction.clone());

    // One demo per kept segment, built in parallel.
    let built: Vec<Built> = kept
        .par_iter()
        .enumerate()
        .map(|(i, r)| {
            let f: Vec<Vec<FrameArm>> = frames[r.clone()]
                .iter()
                .map(|x| x.clone().unwrap_or_default())
                .collect();
            let name = format!("demo_{i}");
            build_demo(
                &name,
                &f,
                &timeline[r.clone()],
                arms,
                &lenses,
                &s.cfg,
                &file,
            )
        })
        .collect::<Result<_, _>>()?;

    std::fs::create_dir_all(out_dir).map_err(io(out_dir))?;
    let views: Vec<String> = arms.iter().map(|a| a.spec.view.clone()).collect();
    let info = file_info(input, layout_path, layout.image_size, &instruction, &views)?;
    let mut w = RobotDemosWriter::create(&demos_path, &info)?;
    let (targets, n_images) = add_demos(&mut w, &built, arms.len())?;
    write_images(
        &rec,
        arms,
        &data,
        &targets,
        layout.image_size,
        &mut w,
        n_images,
        progress,
    )?;
    let removed_temporaries = w.removed_temporaries().to_vec();
    let demos_path = w.finish()?;

    // The label file; if it cannot be written, the demo file goes too (it is useless alone).
    let labels = write_labels(&demos_path, &labels_path, &built, &views, s).inspect_err(|_| {
        let _ = std::fs::remove_file(&demos_path);
    })?;
    Ok(McapSummary {
        input: input.to_path_buf(),
        demos_file: demos_path,
        instruction,
        timeline_frames: timeline.len(),
        dropped,
        truncated,
        labels,
        removed_temporaries,
    })
}

fn write_labels(
    demos_path: &Path,
    labels_path: &Path,
    built: &[Built],
    views: &[String],
    s: &McapSettings,
) -> Result<LabelledFile, McapJobError> {
    let hashes: Vec<u64> = built
        .iter()
        .map(|b| robot_demos::demo_hash(&b.demo.actions, &b.demo.joint_states))
        .collect();
    let header = label_header(demos_path, &s.cfg, views, combine_hashes(&hashes))?;
    let src = RobotDemosFile::open(demos_path)?;
    let labelled: Vec<DemoLabels> = built.iter().map(|b| b.labels.clone()).collect();
    Ok(write_label_file(
        labels_path,
        &header,
        &labelled,
        &src,
        s.previews,
    )?)
}

/// Images decoded per parallel batch in pass 2.
const DECODE_BATCH: usize = 32;

/// Pass 2: decode the images the frames use, crop, resize and write them.
#[allow(clippy::too_many_arguments)]
fn write_images(
    rec: &Recording,
    arms: &[Arm],
    data: &[ArmData],
    targets: &[HashMap<usize, Vec<(usize, usize)>>],
    size: usize,
    w: &mut RobotDemosWriter,
    total: u64,
    progress: &(dyn Fn(Stage, u64, u64) + Sync),
) -> Result<(), McapJobError> {
    let mut topics: Vec<&str> = arms
        .iter()
        .map(|a| a.spec.camera.image_topic.as_str())
        .collect();
    topics.sort_unstable();
    topics.dedup();
    let mut batch: Vec<(usize, usize, Value, bool)> = Vec::with_capacity(DECODE_BATCH);
    let mut done = 0u64;
    // Decoding, cropping, resizing and compressing batch N+1 (on the rayon threads) overlaps
    // writing batch N (HDF5's direct chunk writes); `pending` holds the batch written next.
    let mut pending: Vec<(usize, usize, CompressedFrame)> = Vec::new();
    let decode = |batch: &[(usize, usize, Value, bool)]| -> Result<Vec<(usize, usize, CompressedFrame)>, String> {
        let decoded: Vec<Result<CompressedFrame, String>> = batch
            .par_iter()
            .map(|(a, _, v, compressed)| {
                let topic = &arms[*a].spec.camera.image_topic;
                let (_, (cw, ch)) = data[*a].info.as_ref().expect("checked in scan");
                let frame = |img: &image::RgbImage| {
                    if img.dimensions() != (*cw as u32, *ch as u32) {
                        return Err(format!(
                            "{topic}: image is {}×{} but {} says {cw}×{ch}",
                            img.width(),
                            img.height(),
                            arms[*a].spec.camera.info_topic
                        ));
                    }
                    Ok(compress_frame(&ros_image::centre_square(img, size as u32)))
                };
                if *compressed {
                    ros_image::decode_compressed_with(v, frame)
                } else {
                    ros_image::decode_raw(v).map(|img| frame(&img))
                }
                .map_err(|e| format!("{topic}: {e}"))?
            })
            .collect();
        // The first failure in message order.
        batch
            .iter()
            .zip(decoded)
            .map(|((a, o, _, _), img)| img.map(|img| (*a, *o, img)))
            .collect()
    };
    let write = |imgs: Vec<(usize, usize, CompressedFrame)>,
                 w: &mut RobotDemosWriter,
                 done: &mut u64|
     -> Result<(), String> {
        for (a, o, img) in imgs {
            for (demo, t) in &targets[a][&o] {
                w.write_frame(*demo, a, *t, &img)
                    .map_err(|e| e.to_string())?;
                *done += 1;
            }
        }
        Ok(())
    };
    let mut flush = |batch: &mut Vec<(usize, usize, Value, bool)>,
                     last: bool|
     -> Result<(), String> {
        let previous = std::mem::take(&mut pending);
        let (decoded, written) = rayon::join(|| decode(batch), || write(previous, w, &mut done));
        written?;
        pending = decoded?;
        batch.clear();
        if last {
            write(std::mem::take(&mut pending), w, &mut done)?;
        }
        progress(Stage::Images, done, total);
        Ok(())
    };
    // The recording is read (chunk decompression, CDR decoding) on a thread of its own, so that
    // it overlaps the decoding on the rayon threads instead of leaving them idle between batches.
    let (tx, rx) = std::sync::mpsc::sync_channel::<(usize, usize, Value, bool)>(2 * DECODE_BATCH);
    std::thread::scope(|scope| {
        let topics = &topics;
        let reader = scope.spawn(move || send_images(rec, topics, arms, targets, &tx));
        let mut written = Ok(());
        for item in rx.iter() {
            batch.push(item);
            if batch.len() >= DECODE_BATCH {
                written = flush(&mut batch, false);
                if written.is_err() {
                    break;
                }
            }
        }
        // Dropping the receiver stops a reader still sending (after a writer error).
        drop(rx);
        let read = reader
            .join()
            .unwrap_or_else(|p| std::panic::resume_unwind(p));
        let no_data = |message| McapJobError::NoData {
            file: rec.path().display().to_string(),
            topic: topics.join(", "),
            message,
        };
        written.map_err(no_data)?;
        read?;
        flush(&mut batch, true).map_err(no_data)
    })
}

/// The image messages that frames use, in message order, each as (arm, ordinal on its topic,
/// message, compressed?), sent to pass 2's writer; stops when the writer has hung up.
fn send_images(
    rec: &Recording,
    topics: &[&str],
    arms: &[Arm],
    targets: &[HashMap<usize, Vec<(usize, usize)>>],
    tx: &std::sync::mpsc::SyncSender<(usize, usize, Value, bool)>,
) -> Result<ReadReport, McapError> {
    let mut ordinal = vec![0usize; arms.len()];
    rec.read(topics, &mut |msg| {
        for (a, arm) in arms.iter().enumerate() {
            if arm.spec.camera.image_topic != msg.topic {
                continue;
            }
            let o = ordinal[a];
            ordinal[a] += 1;
            if targets[a].contains_key(&o) {
                let compressed = normalize_type_name(msg.type_name).as_deref()
                    == Some("sensor_msgs/msg/CompressedImage");
                // A closed channel: the writer stopped on an error, which it reports.
                tx.send((a, o, msg.value.clone(), compressed))
                    .map_err(|_| "the image writer stopped".to_string())?;
            }
        }
        Ok(())
    })
}

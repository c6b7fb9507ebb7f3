//! The session recording of fram-deploy: an MCAP file in ROS 2 message types, on the topics of the
//! recording layout (`configs/ur5e_dual.toml`), so that `fram-label mcap` reads a deploy session
//! exactly like a teleoperated demonstration, plus deploy-only topics under `/fram/`.
//!
//! | topic | type | method |
//! |---|---|---|
//! | arm `joint_state_topic` (or `/fram/{view}/joint_states` for an arm recorded by TCP poses) | `sensor_msgs/msg/JointState`, names `{joint_prefix}shoulder_pan_joint`, … | [`joint_state`](SessionRecorder::joint_state) |
//! | arm `gripper.topic` | the layout's type: `std_msgs/msg/Float64`, `std_msgs/msg/Bool` or `sensor_msgs/msg/JointState` | [`gripper`](SessionRecorder::gripper) |
//! | arm `camera.image_topic` | `sensor_msgs/msg/CompressedImage` (JPEG, quality 90) | [`image`](SessionRecorder::image) |
//! | arm `camera.info_topic` | `sensor_msgs/msg/CameraInfo` | [`camera_info`](SessionRecorder::camera_info) |
//! | arm `tcp_pose_topic` (where the layout has one) | `geometry_msgs/msg/PoseStamped` | [`tcp`](SessionRecorder::tcp) |
//! | `/fram/{view}/target` | `geometry_msgs/msg/PoseStamped`: the commanded TCP target | [`target`](SessionRecorder::target) |
//! | `/fram/{view}/tcp` | `geometry_msgs/msg/PoseStamped`: the measured TCP | [`tcp`](SessionRecorder::tcp) |
//! | `/fram/{view}/trajectory` | `geometry_msgs/msg/PoseArray`: the predicted trajectory points | [`trajectory`](SessionRecorder::trajectory) |
//! | `/fram/events` | `std_msgs/msg/String` | [`event`](SessionRecorder::event) |
//!
//! Poses and trajectories are in the arm's base frame (`frame_id` `{joint_prefix}base`), images
//! and camera info in `{view}_camera_optical_frame`. Every message has log time = publish time =
//! its stamp, and `header.stamp` = the stamp where the type has a header.
//!
//! ## Threads
//! The recorder holds its writer behind an internal mutex: every method takes `&self`, and
//! `SessionRecorder` is `Send + Sync`, so threads share it through an `Arc` (no outer `Mutex`
//! needed). Messages are encoded (JPEG, CDR) before the lock is taken; the lock covers only the
//! write. Within one topic stamps must not go backwards (the reader refuses such recordings):
//! a message stamped before the previous one of its topic is refused with
//! [`RecordError::NonMonotonic`] and not written. Where two arms share a topic, this holds across
//! both arms' calls.
//!
//! The file grows while the session runs, chunk by chunk (see [`crate::data::mcap_writer`]): if
//! the process dies, the file is readable up to the last chunk written.
//! [`finish`](SessionRecorder::finish) closes it; a recorder dropped without `finish` closes it too.
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Mutex, PoisonError};

use image::RgbImage;
use nalgebra::{UnitQuaternion, Vector3};

use crate::data::cdr::{self, CdrError, Value};
use crate::data::mcap_writer::{
    identity_pose, ChunkCompression, McapWriteError, McapWriter, WriterOptions,
};
use crate::data::recording_layout::{Arm, GripperSpec, GripperType};
use crate::data::ros_msg::{schemas, MsgRegistry};
use crate::geometry::ur5e::UR_JOINTS;

const JOINT_STATE: &str = "sensor_msgs/msg/JointState";
const FLOAT64: &str = "std_msgs/msg/Float64";
const BOOL: &str = "std_msgs/msg/Bool";
const COMPRESSED_IMAGE: &str = "sensor_msgs/msg/CompressedImage";
const CAMERA_INFO: &str = "sensor_msgs/msg/CameraInfo";
const POSE_STAMPED: &str = "geometry_msgs/msg/PoseStamped";
const POSE_ARRAY: &str = "geometry_msgs/msg/PoseArray";
const STRING: &str = "std_msgs/msg/String";

/// The `/fram/` topic of all events.
pub const EVENTS_TOPIC: &str = "/fram/events";
/// JPEG quality of recorded images.
pub const JPEG_QUALITY: u8 = 90;

fn schema_of(type_name: &str) -> &'static str {
    match type_name {
        JOINT_STATE => schemas::JOINT_STATE,
        FLOAT64 => schemas::FLOAT64,
        BOOL => schemas::BOOL,
        COMPRESSED_IMAGE => schemas::COMPRESSED_IMAGE,
        CAMERA_INFO => schemas::CAMERA_INFO,
        POSE_STAMPED => schemas::POSE_STAMPED,
        POSE_ARRAY => schemas::POSE_ARRAY,
        _ => schemas::STRING,
    }
}

/// Why the session cannot be recorded.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// Creating or writing the file (an existing file: [`McapWriteError::Exists`]).
    #[error(transparent)]
    Write(#[from] McapWriteError),
    #[error("{}: {message}", .path.display())]
    Arms { path: PathBuf, message: String },
    #[error("{}: no arm {arm} (the session records {arms} arms)", .path.display())]
    NoArm {
        path: PathBuf,
        arm: usize,
        arms: usize,
    },
    #[error(
        "{}: topic `{topic}`: stamp {stamp_ns} ns is outside builtin_interfaces/Time (0 to 2^31 s after 1970)",
        .path.display()
    )]
    Stamp {
        path: PathBuf,
        topic: String,
        stamp_ns: i64,
    },
    #[error(
        "{}: topic `{topic}`: stamp {stamp_ns} ns is before the previous message's {previous_ns} ns (stamps must not go backwards within a topic); not written",
        .path.display()
    )]
    NonMonotonic {
        path: PathBuf,
        topic: String,
        previous_ns: u64,
        stamp_ns: i64,
    },
    #[error("{}: topic `{topic}`: cannot encode the image as JPEG: {source}", .path.display())]
    Jpeg {
        path: PathBuf,
        topic: String,
        #[source]
        source: image::ImageError,
    },
    #[error("{}: topic `{topic}`: {source}", .path.display())]
    Encode {
        path: PathBuf,
        topic: String,
        #[source]
        source: Box<CdrError>,
    },
    #[error("{}: topic `{topic}`: field `{field}`: {message}", .path.display())]
    Field {
        path: PathBuf,
        topic: String,
        field: String,
        message: String,
    },
    #[error("{}: the recording is finished; nothing more can be written", .path.display())]
    Finished { path: PathBuf },
}

#[derive(Debug, Clone)]
struct Channel {
    id: u16,
    topic: String,
    type_name: &'static str,
}

#[derive(Debug, Clone)]
struct ArmTopics {
    joints: Channel,
    joint_names: Vec<Value>,
    gripper: Channel,
    gripper_spec: GripperSpec,
    gripper_joint: String,
    image: Channel,
    info: Channel,
    /// The layout's `tcp_pose_topic`, if the arm is recorded by TCP poses.
    tcp_layout: Option<Channel>,
    target: Channel,
    tcp: Channel,
    trajectory: Channel,
    base_frame: String,
    camera_frame: String,
}

struct Inner {
    writer: Option<McapWriter>,
    /// Last log time per channel.
    last: HashMap<u16, u64>,
}

/// A session being recorded (see the module docs; methods take `&self`, share it with `Arc`).
pub struct SessionRecorder {
    path: PathBuf,
    arms: Vec<ArmTopics>,
    events: Channel,
    registries: HashMap<&'static str, MsgRegistry>,
    inner: Mutex<Inner>,
}

impl std::fmt::Debug for SessionRecorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SessionRecorder")
            .field("path", &self.path)
            .field("arms", &self.arms.len())
            .finish_non_exhaustive()
    }
}

/// The gripper value meaning `closed` for a Float64/JointState gripper that is closed above
/// `threshold`: 1.0 / 0.0 where they fall on the right sides, else one past the threshold.
fn gripper_value(threshold: f64, closed: bool) -> f64 {
    match closed {
        true if threshold < 1.0 => 1.0,
        true => threshold + 1.0,
        false if threshold > 0.0 => 0.0,
        false => threshold - 1.0,
    }
}

/// An arm's joint-state topic: the layout's, or `/fram/<view>/joint_states`.
fn joints_topic(a: &Arm) -> String {
    a.spec
        .joint_state_topic
        .clone()
        .unwrap_or_else(|| format!("/fram/{}/joint_states", a.spec.view))
}

/// Every (topic, type) of a recording of `arms`, deduplicated by topic: arms may share a topic
/// of one type, never one topic of two types.
fn wanted_topics(
    arms: &[Arm],
    arms_err: &dyn Fn(String) -> RecordError,
) -> Result<Vec<(String, &'static str)>, RecordError> {
    // Every (topic, type), deduplicated by topic: arms may share a topic of one type.
    let mut wanted: Vec<(String, &'static str)> = Vec::new();
    let mut want = |topic: &str, ty: &'static str| -> Result<(), RecordError> {
        match wanted.iter().find(|(t, _)| t == topic) {
            Some((_, other)) if *other != ty => Err(arms_err(format!(
                "topic {topic} would hold both {other} and {ty}"
            ))),
            Some(_) => Ok(()),
            None => {
                wanted.push((topic.to_string(), ty));
                Ok(())
            }
        }
    };
    let gripper_type = |a: &Arm| match a.spec.gripper.kind {
        GripperType::Float64 => FLOAT64,
        GripperType::Bool => BOOL,
        GripperType::JointState => JOINT_STATE,
    };
    for a in arms {
        let v = &a.spec.view;
        want(&joints_topic(a), JOINT_STATE)?;
        want(&a.spec.gripper.topic, gripper_type(a))?;
        want(&a.spec.camera.image_topic, COMPRESSED_IMAGE)?;
        want(&a.spec.camera.info_topic, CAMERA_INFO)?;
        if let Some(t) = &a.spec.tcp_pose_topic {
            want(t, POSE_STAMPED)?;
        }
        want(&format!("/fram/{v}/target"), POSE_STAMPED)?;
        want(&format!("/fram/{v}/tcp"), POSE_STAMPED)?;
        want(&format!("/fram/{v}/trajectory"), POSE_ARRAY)?;
    }
    want(EVENTS_TOPIC, STRING)?;

    Ok(wanted)
}

impl SessionRecorder {
    /// Create the recording at `path` (an existing file is refused: [`McapWriteError::Exists`])
    /// with the topics of `arms` (see the module docs).
    pub fn create(path: &Path, arms: &[Arm]) -> Result<Self, RecordError> {
        let arms_err = |message: String| RecordError::Arms {
            path: path.to_path_buf(),
            message,
        };
        if arms.is_empty() {
            return Err(arms_err("no arms to record".into()));
        }
        for (i, a) in arms.iter().enumerate() {
            if arms[..i].iter().any(|b| b.spec.view == a.spec.view) {
                return Err(arms_err(format!(
                    "arms {i}: view {:?} appears twice",
                    a.spec.view
                )));
            }
        }
        let wanted = wanted_topics(arms, &arms_err)?;
        let options = WriterOptions::new(ChunkCompression::Zstd);
        let mut writer = McapWriter::create_new(path, &options)?;
        let mut registries = HashMap::new();
        let mut ids: HashMap<String, Channel> = HashMap::new();
        for (topic, ty) in &wanted {
            let schema = schema_of(ty);
            if !registries.contains_key(ty) {
                let reg = MsgRegistry::from_schema(ty, schema).map_err(|e| {
                    arms_err(format!("the built-in schema of {ty} does not parse: {e}"))
                })?;
                registries.insert(*ty, reg);
            }
            let id = writer.add_ros2_channel(topic, ty, schema)?;
            ids.insert(
                topic.clone(),
                Channel {
                    id,
                    topic: topic.clone(),
                    type_name: ty,
                },
            );
        }
        let ch = |t: &str| ids[t].clone();
        let topics = arms
            .iter()
            .map(|a| {
                let s = &a.spec;
                let v = &s.view;
                ArmTopics {
                    joints: ch(&joints_topic(a)),
                    joint_names: UR_JOINTS
                        .iter()
                        .map(|j| Value::from(format!("{}{j}", s.joint_prefix)))
                        .collect(),
                    gripper: ch(&s.gripper.topic),
                    gripper_spec: s.gripper.clone(),
                    gripper_joint: s
                        .gripper
                        .joint
                        .clone()
                        .unwrap_or_else(|| format!("{}finger_joint", s.joint_prefix)),
                    image: ch(&s.camera.image_topic),
                    info: ch(&s.camera.info_topic),
                    tcp_layout: s.tcp_pose_topic.as_deref().map(ch),
                    target: ch(&format!("/fram/{v}/target")),
                    tcp: ch(&format!("/fram/{v}/tcp")),
                    trajectory: ch(&format!("/fram/{v}/trajectory")),
                    base_frame: format!("{}base", s.joint_prefix),
                    camera_frame: format!("{v}_camera_optical_frame"),
                }
            })
            .collect();
        let views: Vec<&str> = arms.iter().map(|a| a.spec.view.as_str()).collect();
        writer.write_metadata(
            "fram_session",
            &[
                ("recorder", concat!("fram ", env!("CARGO_PKG_VERSION"))),
                ("views", &views.join(",")),
            ],
        )?;
        Ok(SessionRecorder {
            path: path.to_path_buf(),
            arms: topics,
            events: ch(EVENTS_TOPIC),
            registries,
            inner: Mutex::new(Inner {
                writer: Some(writer),
                last: HashMap::new(),
            }),
        })
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Every topic recorded, with its type, sorted by topic.
    pub fn topics(&self) -> Vec<(String, &'static str)> {
        let mut all: BTreeMap<String, &'static str> = BTreeMap::new();
        let mut add = |c: &Channel| {
            all.insert(c.topic.clone(), c.type_name);
        };
        for a in &self.arms {
            for c in [
                &a.joints,
                &a.gripper,
                &a.image,
                &a.info,
                &a.target,
                &a.tcp,
                &a.trajectory,
            ] {
                add(c);
            }
            if let Some(c) = &a.tcp_layout {
                add(c);
            }
        }
        add(&self.events);
        all.into_iter().collect()
    }

    fn arm(&self, arm: usize) -> Result<&ArmTopics, RecordError> {
        self.arms.get(arm).ok_or(RecordError::NoArm {
            path: self.path.clone(),
            arm,
            arms: self.arms.len(),
        })
    }

    /// A value of `channel`'s type with every field at its default, `header.stamp` set.
    fn message(&self, channel: &Channel, stamp_ns: i64) -> Result<Value, RecordError> {
        let reg = &self.registries[channel.type_name];
        let mut v =
            cdr::default_value(reg, channel.type_name).map_err(|e| self.encode_err(channel, e))?;
        if v.field("header").is_some() {
            self.check_stamp(channel, stamp_ns)?;
            self.set(
                channel,
                &mut v,
                "header.stamp.sec",
                Value::I64(stamp_ns / 1_000_000_000),
            )?;
            self.set(
                channel,
                &mut v,
                "header.stamp.nanosec",
                Value::U64((stamp_ns % 1_000_000_000) as u64),
            )?;
        }
        Ok(v)
    }

    fn check_stamp(&self, channel: &Channel, stamp_ns: i64) -> Result<(), RecordError> {
        if !(0..(1i64 << 31) * 1_000_000_000).contains(&stamp_ns) {
            return Err(RecordError::Stamp {
                path: self.path.clone(),
                topic: channel.topic.clone(),
                stamp_ns,
            });
        }
        Ok(())
    }

    fn encode_err(&self, channel: &Channel, e: CdrError) -> RecordError {
        RecordError::Encode {
            path: self.path.clone(),
            topic: channel.topic.clone(),
            source: Box::new(e),
        }
    }

    fn set(
        &self,
        channel: &Channel,
        v: &mut Value,
        field: &str,
        value: Value,
    ) -> Result<(), RecordError> {
        v.set(field, value).map_err(|e| RecordError::Field {
            path: self.path.clone(),
            topic: channel.topic.clone(),
            field: field.to_string(),
            message: e.to_string(),
        })
    }

    /// Encode `value` and write it at log time `stamp_ns`.
    fn write(&self, channel: &Channel, stamp_ns: i64, value: &Value) -> Result<(), RecordError> {
        self.check_stamp(channel, stamp_ns)?;
        let reg = &self.registries[channel.type_name];
        let bytes =
            cdr::encode(reg, channel.type_name, value).map_err(|e| self.encode_err(channel, e))?;
        let t = stamp_ns as u64;
        // A panic elsewhere while the lock was held leaves the writer usable (every write is one
        // call into it): keep recording.
        let mut inner = self.inner.lock().unwrap_or_else(PoisonError::into_inner);
        let Inner { writer, last } = &mut *inner;
        let Some(writer) = writer.as_mut() else {
            return Err(RecordError::Finished {
                path: self.path.clone(),
            });
        };
        if let Some(&previous_ns) = last.get(&channel.id) {
            if t < previous_ns {
                return Err(RecordError::NonMonotonic {
                    path: self.path.clone(),
                    topic: channel.topic.clone(),
                    previous_ns,
                    stamp_ns,
                });
            }
        }
        writer.write_raw(channel.id, t, t, &bytes)?;
        last.insert(channel.id, t);
        Ok(())
    }

    /// The six joint positions (rad) of arm `arm`, as a `JointState` named
    /// `{joint_prefix}shoulder_pan_joint`, …
    pub fn joint_state(&self, arm: usize, stamp_ns: i64, q: [f64; 6]) -> Result<(), RecordError> {
        let a = self.arm(arm)?;
        let mut v = self.message(&a.joints, stamp_ns)?;
        self.set(
            &a.joints,
            &mut v,
            "name",
            Value::List(a.joint_names.clone()),
        )?;
        self.set(&a.joints, &mut v, "position", Value::F64s(q.to_vec()))?;
        self.write(&a.joints, stamp_ns, &v)
    }

    /// The gripper command of arm `arm`, in the layout's type: Float64 1.0 / 0.0 (or values on
    /// either side of `closed_above` when 0.5 is not between them), Bool `closed_when` / its
    /// negation, JointState with the layout's `joint` (default `{joint_prefix}finger_joint`).
    pub fn gripper(&self, arm: usize, stamp_ns: i64, closed: bool) -> Result<(), RecordError> {
        let a = self.arm(arm)?;
        let g = &a.gripper_spec;
        let c = &a.gripper;
        let mut v = self.message(c, stamp_ns)?;
        let value = gripper_value(g.closed_above.unwrap_or(0.5), closed);
        match g.kind {
            GripperType::Float64 => self.set(c, &mut v, "data", Value::F64(value))?,
            GripperType::Bool => {
                let when = g.closed_when.unwrap_or(true);
                self.set(
                    c,
                    &mut v,
                    "data",
                    Value::Bool(if closed { when } else { !when }),
                )?
            }
            GripperType::JointState => {
                self.set(
                    c,
                    &mut v,
                    "name",
                    Value::List(vec![a.gripper_joint.clone().into()]),
                )?;
                self.set(c, &mut v, "position", Value::F64s(vec![value]))?;
            }
        }
        self.write(c, stamp_ns, &v)
    }

    /// A frame of arm `arm`'s wrist camera, JPEG-encoded (quality `JPEG_QUALITY`).
    pub fn image(&self, arm: usize, stamp_ns: i64, image: &RgbImage) -> Result<(), RecordError> {
        let a = self.arm(arm)?;
        let c = &a.image;
        let mut jpeg = Vec::with_capacity(image.as_raw().len() / 8);
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, JPEG_QUALITY)
            .encode_image(image)
            .map_err(|source| RecordError::Jpeg {
                path: self.path.clone(),
                topic: c.topic.clone(),
                source,
            })?;
        let mut v = self.message(c, stamp_ns)?;
        self.set(c, &mut v, "header.frame_id", a.camera_frame.as_str().into())?;
        // What compressed_image_transport writes for an rgb8 image.
        self.set(c, &mut v, "format", "rgb8; jpeg compressed bgr8".into())?;
        self.set(c, &mut v, "data", Value::Bytes(jpeg))?;
        self.write(c, stamp_ns, &v)
    }

    /// The calibration of arm `arm`'s wrist camera: image size, distortion model (`plumb_bob`,
    /// `equidistant`, …) with its coefficients `d`, and the row-major intrinsics `k`; `r` is the
    /// identity and `p` = `[k | 0]` (a monocular camera).
    #[allow(clippy::too_many_arguments)]
    pub fn camera_info(
        &self,
        arm: usize,
        stamp_ns: i64,
        width: u32,
        height: u32,
        model: &str,
        d: &[f64],
        k: [f64; 9],
    ) -> Result<(), RecordError> {
        let a = self.arm(arm)?;
        let c = &a.info;
        let mut v = self.message(c, stamp_ns)?;
        let p = vec![
            k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0,
        ];
        for (field, value) in [
            ("header.frame_id", a.camera_frame.as_str().into()),
            ("width", Value::U64(width.into())),
            ("height", Value::U64(height.into())),
            ("distortion_model", model.into()),
            ("d", Value::F64s(d.to_vec())),
            ("k", Value::F64s(k.to_vec())),
            (
                "r",
                Value::F64s(vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]),
            ),
            ("p", Value::F64s(p)),
        ] {
            self.set(c, &mut v, field, value)?;
        }
        self.write(c, stamp_ns, &v)
    }

    /// A `PoseStamped` from a UR pose vector `[x, y, z, rx, ry, rz]` (m, axis-angle rad).
    fn pose_message(
        &self,
        c: &Channel,
        a: &ArmTopics,
        stamp_ns: i64,
        pose: [f64; 6],
    ) -> Result<Value, RecordError> {
        let mut v = self.message(c, stamp_ns)?;
        let q = UnitQuaternion::from_scaled_axis(Vector3::new(pose[3], pose[4], pose[5]));
        for (field, x) in [
            ("pose.position.x", pose[0]),
            ("pose.position.y", pose[1]),
            ("pose.position.z", pose[2]),
            ("pose.orientation.x", q.i),
            ("pose.orientation.y", q.j),
            ("pose.orientation.z", q.k),
            ("pose.orientation.w", q.w),
        ] {
            self.set(c, &mut v, field, Value::F64(x))?;
        }
        self.set(c, &mut v, "header.frame_id", a.base_frame.as_str().into())?;
        Ok(v)
    }

    /// The commanded TCP target of arm `arm` (UR pose vector, base frame) on
    /// `/fram/{view}/target`.
    pub fn target(&self, arm: usize, stamp_ns: i64, pose: [f64; 6]) -> Result<(), RecordError> {
        let a = self.arm(arm)?;
        let v = self.pose_message(&a.target, a, stamp_ns, pose)?;
        self.write(&a.target, stamp_ns, &v)
    }

    /// The measured TCP of arm `arm` (UR pose vector, base frame) on `/fram/{view}/tcp`, and on
    /// the layout's `tcp_pose_topic` where the arm has one (the pose must then be the TCP of the
    /// layout's `tcp_offset`).
    pub fn tcp(&self, arm: usize, stamp_ns: i64, pose: [f64; 6]) -> Result<(), RecordError> {
        let a = self.arm(arm)?;
        let v = self.pose_message(&a.tcp, a, stamp_ns, pose)?;
        self.write(&a.tcp, stamp_ns, &v)?;
        if let Some(c) = &a.tcp_layout {
            self.write(c, stamp_ns, &v)?;
        }
        Ok(())
    }

    /// The trajectory the policy predicted for arm `arm`: points (m) in the arm's base frame, as
    /// a `PoseArray` with identity orientations.
    pub fn trajectory(
        &self,
        arm: usize,
        stamp_ns: i64,
        points: &[[f64; 3]],
    ) -> Result<(), RecordError> {
        let a = self.arm(arm)?;
        let c = &a.trajectory;
        let mut v = self.message(c, stamp_ns)?;
        let poses = points.iter().map(|p| identity_pose(*p)).collect();
        self.set(c, &mut v, "header.frame_id", a.base_frame.as_str().into())?;
        self.set(c, &mut v, "poses", Value::List(poses))?;
        self.write(c, stamp_ns, &v)
    }

    /// A line of text on [`EVENTS_TOPIC`] (start, stop, faults, operator notes).
    pub fn event(&self, stamp_ns: i64, text: &str) -> Result<(), RecordError> {
        let c = &self.events;
        let v = Value::structure([("data", Value::from(text))]);
        self.write(c, stamp_ns, &v)
    }

    /// A metadata record, e.g. `instruction` with key `instruction` (which `fram-label mcap`
    /// prefers to the layout's instruction).
    pub fn metadata(&self, name: &str, pairs: &[(&str, &str)]) -> Result<(), RecordError> {
        let mut inner = self.inner.lock().unwrap_or_else(PoisonError::into_inner);
        match inner.writer.as_mut() {
            Some(w) => Ok(w.write_metadata(name, pairs)?),
            None => Err(RecordError::Finished {
                path: self.path.clone(),
            }),
        }
    }

    /// Close the current chunk and hand everything written so far to the operating system.
    pub fn flush(&self) -> Result<(), RecordError> {
        let mut inner = self.inner.lock().unwrap_or_else(PoisonError::into_inner);
        match inner.writer.as_mut() {
            Some(w) => Ok(w.flush()?),
            None => Err(RecordError::Finished {
                path: self.path.clone(),
            }),
        }
    }

    /// Write the summary and close the file; later writes fail with [`RecordError::Finished`]
    /// (a second `finish` is a no-op).
    pub fn finish(&self) -> Result<(), RecordError> {
        let writer = self
            .inner
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .writer
            .take();
        if let Some(w) = writer {
            w.finish()?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::mcap_reader::Recording;
    use crate::data::recording_layout::Layout;

    fn arms(edit: impl Fn(String) -> String) -> Vec<Arm> {
        let text = std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/ur5e_dual.toml"),
        )
        .unwrap();
        Layout::parse(&edit(text), Path::new("ur5e_dual.toml"))
            .unwrap()
            .1
    }

    const T0: i64 = 1_700_000_000_000_000_000;

    #[test]
    fn the_recorder_is_send_and_sync() {
        fn both<T: Send + Sync>() {}
        both::<SessionRecorder>();
    }

    #[test]
    fn gripper_values_fall_on_the_right_side_of_the_threshold() {
        for th in [-2.0, 0.0, 0.5, 0.99, 1.0, 40.0] {
            assert!(gripper_value(th, true) > th, "{th}");
            assert!(gripper_value(th, false) <= th, "{th}");
        }
        assert_eq!(
            (gripper_value(0.5, true), gripper_value(0.5, false)),
            (1.0, 0.0)
        );
    }

    #[test]
    fn an_existing_file_is_refused_and_kept() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.mcap");
        std::fs::write(&path, b"keep").unwrap();
        let err = SessionRecorder::create(&path, &arms(|t| t)).unwrap_err();
        assert!(
            matches!(err, RecordError::Write(McapWriteError::Exists { .. })),
            "{err:?}"
        );
        assert!(err.to_string().contains("already exists"), "{err}");
        assert_eq!(std::fs::read(&path).unwrap(), b"keep");
        let err = SessionRecorder::create(&dir.path().join("e.mcap"), &[]).unwrap_err();
        assert!(err.to_string().contains("no arms"), "{err}");
    }

    #[test]
    fn bad_calls_are_errors_that_write_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.mcap");
        let rec = SessionRecorder::create(&path, &arms(|t| t)).unwrap();
        rec.joint_state(0, T0 + 10, [0.0; 6]).unwrap();
        let err = rec.joint_state(0, T0 + 5, [0.0; 6]).unwrap_err();
        assert!(matches!(err, RecordError::NonMonotonic { .. }), "{err:?}");
        assert!(err.to_string().contains("/left/joint_states"), "{err}");
        // Equal stamps are fine; other topics have their own order.
        rec.joint_state(0, T0 + 10, [0.0; 6]).unwrap();
        rec.joint_state(1, T0 + 5, [0.0; 6]).unwrap();
        let err = rec.gripper(2, T0, true).unwrap_err();
        assert!(
            matches!(
                err,
                RecordError::NoArm {
                    arm: 2,
                    arms: 2,
                    ..
                }
            ),
            "{err:?}"
        );
        let err = rec.event(-1, "before 1970").unwrap_err();
        assert!(matches!(err, RecordError::Stamp { .. }), "{err:?}");
        let err = rec.tcp(0, 1i64 << 62, [0.0; 6]).unwrap_err();
        assert!(err.to_string().contains("/fram/left_wrist/tcp"), "{err}");
        rec.finish().unwrap();
        rec.finish().unwrap();
        assert!(matches!(
            rec.event(T0 + 100, "late"),
            Err(RecordError::Finished { .. })
        ));
        let r = Recording::open(&path).unwrap();
        let counts: BTreeMap<String, u64> = r
            .topics()
            .into_iter()
            .map(|t| (t.topic, t.message_count.unwrap()))
            .collect();
        assert_eq!(counts["/left/joint_states"], 2);
        assert_eq!(counts["/right/joint_states"], 1);
        assert_eq!(counts[EVENTS_TOPIC], 0);
        assert_eq!(
            r.metadata("fram_session").unwrap()["views"],
            "left_wrist,right_wrist"
        );
    }

    #[test]
    fn other_layout_types_are_recorded_as_the_layout_says() {
        // Right arm: TCP poses instead of joints, a Bool gripper that is closed when false;
        // left arm: a JointState gripper on its own topic.
        let arms = arms(|t| {
            t.replace(
                "joint_state_topic = \"/right/joint_states\"\njoint_prefix = \"right_\"",
                "tcp_pose_topic = \"/right/tcp_pose\"",
            )
            .replace(
                "{ topic = \"/right/gripper/command\", type = \"std_msgs/msg/Float64\", closed_above = 0.5 }",
                "{ topic = \"/right/gripper/closed\", type = \"std_msgs/msg/Bool\", closed_when = false }",
            )
            .replace(
                "{ topic = \"/left/gripper/command\", type = \"std_msgs/msg/Float64\", closed_above = 0.5 }",
                "{ topic = \"/left/gripper/joint_states\", type = \"sensor_msgs/msg/JointState\", closed_above = 0.4, joint = \"left_finger\" }",
            )
        });
        assert!(arms[1].spec.tcp_pose_topic.is_some());
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("alt.mcap");
        let rec = SessionRecorder::create(&path, &arms).unwrap();
        let types: BTreeMap<String, &str> = rec.topics().into_iter().collect();
        assert_eq!(types["/right/tcp_pose"], POSE_STAMPED);
        assert_eq!(types["/fram/right_wrist/joint_states"], JOINT_STATE);
        assert_eq!(types["/right/gripper/closed"], BOOL);
        assert_eq!(types["/left/gripper/joint_states"], JOINT_STATE);
        for k in 0..4 {
            let t = T0 + k * 1_000_000;
            rec.gripper(0, t, k % 2 == 1).unwrap();
            rec.gripper(1, t, k % 2 == 1).unwrap();
            rec.tcp(1, t, [0.4, 0.1, 0.3, 0.0, 3.0, 0.0]).unwrap();
            rec.joint_state(1, t, [0.1; 6]).unwrap();
        }
        rec.finish().unwrap();
        let r = Recording::open(&path).unwrap();
        let mut seen = Vec::new();
        r.read(
            &[
                "/left/gripper/joint_states",
                "/right/gripper/closed",
                "/right/tcp_pose",
            ],
            &mut |m| {
                let closed = (m.log_time_ns as i64 - T0) / 1_000_000 % 2 == 1;
                match m.topic {
                    "/left/gripper/joint_states" => {
                        assert_eq!(m.value.strs_at("name").unwrap(), ["left_finger"]);
                        let p = m.value.f64s_at("position").unwrap()[0];
                        assert_eq!(arms[0].spec.gripper.closed(p), closed);
                        assert_eq!(
                            m.value.time_ns_at("header.stamp").unwrap(),
                            m.log_time_ns as i64
                        );
                    }
                    "/right/gripper/closed" => {
                        let b = m.value.bool_at("data").unwrap();
                        assert_eq!(b, !closed);
                        assert_eq!(
                            arms[1].spec.gripper.closed(if b { 1.0 } else { 0.0 }),
                            closed
                        );
                    }
                    _ => {
                        let w = m.value.f64_at("pose.orientation.w").unwrap();
                        let y = m.value.f64_at("pose.orientation.y").unwrap();
                        assert!(
                            (w - 1.5f64.cos()).abs() < 1e-12 && (y - 1.5f64.sin()).abs() < 1e-12
                        );
                        assert_eq!(m.value.str_at("header.frame_id").unwrap(), "base");
                    }
                }
                seen.push(m.topic.to_string());
                Ok(())
            },
        )
        .unwrap();
        assert_eq!(seen.len(), 12);
    }
}

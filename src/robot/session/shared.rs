//! What a session's threads share: the newest camera frame and controller state of every arm,
//! the plans in force, the stop and hold flags, the errors and the recorder; and the RTDE
//! recipes the servo loop speaks.
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use image::RgbImage;
use nalgebra::Isometry3;

use crate::robot::control::ArmPlan;
use crate::robot::record::SessionRecorder;
use crate::robot::rtde::Value;
use crate::robot::{Command, ProgramStatus, COMMAND_REGISTER, SEQUENCE_REGISTER};

/// The newest camera frame of an arm, already cropped and resized for the policy.
pub(super) struct LatestFrame {
    pub image: RgbImage,
    /// Session time of the capture (s).
    pub t: f64,
    pub captured: Instant,
    /// Counts the frames of this camera from 1.
    pub seq: u64,
}

/// What the servo loop knows and publishes about its arm.
#[derive(Clone)]
pub(super) struct ArmState {
    pub tcp: Option<Isometry3<f64>>,
    /// Session time of the state (s); −∞ before the first.
    pub t: f64,
    pub robot_mode: i32,
    pub safety_status: i32,
    pub program: Option<ProgramStatus>,
}

/// A plan in force: (chunk id, plan, capture instant of its frames).
pub(super) type PlanSlot = Option<(u64, ArmPlan, Instant)>;

pub(super) struct Shared {
    pub start: Instant,
    pub stop: AtomicBool,
    /// The supervisor's verdict: false run, true hold.
    pub hold: AtomicBool,
    pub states: Vec<Mutex<ArmState>>,
    pub frames: Vec<Mutex<Option<LatestFrame>>>,
    pub plans: Vec<Mutex<PlanSlot>>,
    /// Session time at which the newest plan runs out.
    pub policy_t: Mutex<Option<f64>>,
    pub errors: Mutex<Vec<String>>,
    pub recorder: Option<Mutex<SessionRecorder>>,
    pub chunks: AtomicU64,
}

impl Shared {
    /// `n` arms, holding, nothing known yet.
    pub fn new(n: usize, recorder: Option<SessionRecorder>) -> Self {
        Self {
            start: Instant::now(),
            stop: AtomicBool::new(false),
            hold: AtomicBool::new(true),
            states: (0..n)
                .map(|_| {
                    Mutex::new(ArmState {
                        tcp: None,
                        t: f64::NEG_INFINITY,
                        robot_mode: 0,
                        safety_status: 0,
                        program: None,
                    })
                })
                .collect(),
            frames: (0..n).map(|_| Mutex::new(None)).collect(),
            plans: (0..n).map(|_| Mutex::new(None)).collect(),
            policy_t: Mutex::new(None),
            errors: Mutex::new(Vec::new()),
            recorder: recorder.map(Mutex::new),
            chunks: AtomicU64::new(0),
        }
    }
    /// Session time (s).
    pub fn now(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }
    pub fn stopping(&self) -> bool {
        self.stop.load(Ordering::SeqCst)
    }
    pub fn holding(&self) -> bool {
        self.hold.load(Ordering::SeqCst)
    }
    /// Wall-clock stamp for the recording (ns since the Unix epoch).
    pub fn stamp_ns(&self) -> i64 {
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as i64)
            .unwrap_or(0)
    }
    /// A fault: remembered, and every loop stops.
    pub fn fail(&self, msg: String) {
        if let Ok(mut e) = self.errors.lock() {
            e.push(msg);
        }
        self.stop.store(true, Ordering::SeqCst);
    }
    /// Writes to the recording, if there is one; a failed write is a fault.
    pub fn record(&self, f: impl FnOnce(&mut SessionRecorder) -> Result<(), String>) {
        if let Some(r) = &self.recorder {
            if let Ok(mut r) = r.lock() {
                if let Err(e) = f(&mut r) {
                    drop(r);
                    self.fail(format!("recording: {e}"));
                }
            }
        }
    }
    /// Records a text event, stamped now.
    pub fn event(&self, text: &str) {
        let stamp = self.stamp_ns();
        self.record(|r| r.event(stamp, text).map_err(|e| e.to_string()));
    }
}

/// The mutex's value, also after a panic elsewhere (the session still has to stop the arms).
pub(super) fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// The RTDE output recipe, in the order [`decode_state`] matches.
pub(super) const OUTPUTS: [&str; 6] = [
    "timestamp",
    "actual_TCP_pose",
    "actual_q",
    "robot_mode",
    "safety_status",
    "output_int_register_24",
];

/// The RTDE input recipe, in the order [`command_values`] fills: target pose, command word,
/// sequence number.
pub(super) fn input_names() -> Vec<String> {
    let mut v: Vec<String> = (0..6)
        .map(|i| {
            format!(
                "input_double_register_{}",
                crate::robot::TARGET_REGISTER + i
            )
        })
        .collect();
    v.push(format!("input_int_register_{COMMAND_REGISTER}"));
    v.push(format!("input_int_register_{SEQUENCE_REGISTER}"));
    v
}

/// One data package of [`OUTPUTS`].
pub(super) struct StateSample {
    pub tcp: [f64; 6],
    pub q: [f64; 6],
    pub robot_mode: i32,
    pub safety_status: i32,
    /// `output_int_register_24`.
    pub program: i32,
}

pub(super) fn decode_state(v: &[Value]) -> Option<StateSample> {
    match v {
        [Value::F64(_), Value::V6(tcp), Value::V6(q), Value::I32(mode), Value::I32(safety), Value::I32(prog)] => {
            Some(StateSample {
                tcp: *tcp,
                q: *q,
                robot_mode: *mode,
                safety_status: *safety,
                program: *prog,
            })
        }
        _ => None,
    }
}

/// The input recipe's values: target pose, command word, sequence number.
pub(super) fn command_values(target: &[f64; 6], word: Command, seq: i32) -> Vec<Value> {
    let mut v: Vec<Value> = target.iter().map(|x| Value::F64(*x)).collect();
    v.push(Value::I32(word as i32));
    v.push(Value::I32(seq));
    v
}

//! One fram-deploy session: both wrist cameras and both arms' states in, the policy at chunk rate,
//! targets out at the controller rate, until Ctrl-C, the duration, or a fault stops it — and then
//! both arms stop before it returns.
//!
//! Threads (one set per arm, plus the policy and the supervisor):
//! - **servo**: reads the controller's RTDE stream (500 Hz on e-Series) and answers every state
//!   with a command: the current plan's target at this instant through the rate limiter, or hold.
//!   The command stream is clocked by the controller, and its period is what the jitter figures
//!   measure.
//! - **camera**: keeps the newest frame, already cropped and resized as in the training data.
//! - **gripper**: sends the plan's gripper command when it changes.
//! - **policy**: as soon as it has fresh frames, takes them with the arms' current poses, runs the
//!   policy and publishes one plan per arm, anchored at those poses. It starts on the next chunk
//!   right away, so while one chunk executes the next is being computed.
//! - **supervisor** (the calling thread): the watchdog (stale frames, states or policy output →
//!   hold, then stop), the controllers' modes (protective stop, emergency stop, mode changes,
//!   the servo program's own watchdog), Ctrl-C and the duration.
use std::net::{SocketAddr, TcpStream};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use image::RgbImage;
use nalgebra::{Isometry3, Point3};

use crate::data::recording_layout::Arm;
use crate::geometry::layout::state_vector;
use crate::geometry::ur5e::{from_ur_pose_vector, ur_pose_vector};
use crate::policy::{Policy, PolicyObservation};
use crate::robot::camera::{policy_image, FrameSource};
use crate::robot::control::{
    check_robot, plan_chunk, ArmPlan, Clamp, RateLimiter, Verdict, Watchdog, ACTION_PER_ARM,
};
use crate::robot::deploy_config::DeployConfig;
use crate::robot::record::SessionRecorder;
use crate::robot::robotiq::Gripper;
use crate::robot::rtde::Value;
use crate::robot::rtde_client::{Received, RtdeClient};
use crate::robot::urscript::servo_program;
use crate::robot::{Command, ProgramStatus, COMMAND_REGISTER, SEQUENCE_REGISTER, STATUS_REGISTER};

/// What ends a session before it starts, or a failure it cannot report as a stop.
#[derive(Debug, thiserror::Error)]
pub enum DeployError {
    #[error("{0}")]
    Setup(String),
    #[error("{arm}: {what}: {message}")]
    Arm {
        arm: String,
        what: &'static str,
        message: String,
    },
}

/// Where an arm's controller services are.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Endpoints {
    pub rtde: SocketAddr,
    pub script: SocketAddr,
    pub gripper: SocketAddr,
}

/// Options of a session.
#[derive(Debug, Clone, Default)]
pub struct SessionOptions {
    /// Everything but motion: no servo program, no register writes, no gripper commands.
    pub dry_run: bool,
    /// Write an MCAP of the session here.
    pub record: Option<PathBuf>,
    /// Stop after this many seconds.
    pub duration_s: Option<f64>,
}

/// Why the session ended.
#[derive(Debug, Clone, PartialEq)]
pub enum StopCause {
    /// The duration was reached.
    Finished,
    /// Ctrl-C / SIGTERM.
    Interrupted,
    /// A fault: the message names it.
    Fault(String),
}

/// Timing and safety figures of a session.
#[derive(Debug, Clone)]
pub struct SessionReport {
    pub cause: StopCause,
    pub chunks: usize,
    /// Policy inference per chunk (s).
    pub inference_s: Vec<f64>,
    /// Intervals between consecutive commands, per arm (s).
    pub command_intervals_s: Vec<Vec<f64>>,
    /// Camera frame → first command that used a chunk computed from it (s).
    pub latency_s: Vec<f64>,
    /// Steps the limits changed, per arm.
    pub clamps: Vec<usize>,
    /// Fastest commanded TCP speed per arm (m/s).
    pub max_commanded_speed: Vec<f64>,
    /// Time from the stop decision until both arms reported stopped (s), if they did.
    pub stop_time_s: Option<f64>,
    /// Whether every arm's program reported stopped (or never ran: dry run).
    pub arms_stopped: bool,
    /// Commanded targets outside the workspace box (must be 0).
    pub targets_outside_workspace: usize,
}

/// The newest camera frame of an arm.
struct LatestFrame {
    image: RgbImage,
    t: f64,
    captured: Instant,
    seq: u64,
}

/// What the servo thread knows and publishes about its arm.
#[derive(Clone)]
struct ArmState {
    tcp: Option<Isometry3<f64>>,
    t: f64,
    robot_mode: i32,
    safety_status: i32,
    program: Option<ProgramStatus>,
}

struct Shared {
    start: Instant,
    stop: AtomicBool,
    /// The supervisor's verdict: 0 run, 1 hold.
    hold: AtomicBool,
    states: Vec<Mutex<ArmState>>,
    frames: Vec<Mutex<Option<LatestFrame>>>,
    /// (chunk id, plan, capture instant of its frames).
    plans: Vec<Mutex<Option<(u64, ArmPlan, Instant)>>>,
    policy_t: Mutex<Option<f64>>,
    errors: Mutex<Vec<String>>,
    recorder: Option<Mutex<SessionRecorder>>,
    chunks: AtomicU64,
}

impl Shared {
    fn now(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }
    fn stamp_ns(&self) -> i64 {
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as i64)
            .unwrap_or(0)
    }
    fn fail(&self, msg: String) {
        if let Ok(mut e) = self.errors.lock() {
            e.push(msg);
        }
        self.stop.store(true, Ordering::SeqCst);
    }
    fn record(&self, f: impl FnOnce(&mut SessionRecorder) -> Result<(), String>) {
        if let Some(r) = &self.recorder {
            if let Ok(mut r) = r.lock() {
                if let Err(e) = f(&mut r) {
                    drop(r);
                    self.fail(format!("recording: {e}"));
                }
            }
        }
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

const OUTPUTS: [&str; 6] = [
    "timestamp",
    "actual_TCP_pose",
    "actual_q",
    "robot_mode",
    "safety_status",
    "output_int_register_24",
];

fn input_names() -> Vec<String> {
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

/// Send the servo program to the secondary interface.
pub fn send_program(addr: SocketAddr, program: &str) -> std::io::Result<()> {
    use std::io::Write;
    let mut s = TcpStream::connect_timeout(&addr, Duration::from_secs(3))?;
    s.set_write_timeout(Some(Duration::from_secs(3)))?;
    s.write_all(program.as_bytes())?;
    s.flush()?;
    s.shutdown(std::net::Shutdown::Write)
}

/// What a session runs: the config, the layout's arms in the policy's view order, and per arm
/// (same order) the controller's endpoints.
pub struct SessionSetup<'a> {
    pub cfg: &'a DeployConfig,
    pub arms: &'a [Arm],
    pub instruction: &'a str,
    /// Side of the square camera crop (the layout's `image_size`).
    pub image_size: u32,
    pub policy: &'a Policy,
    pub endpoints: &'a [Endpoints],
}

/// Per-arm figures the servo thread hands back.
#[derive(Default)]
struct ServoStats {
    intervals: Vec<f64>,
    max_speed: f64,
    outside: usize,
    latencies: Vec<f64>,
}

/// Run one session; `cameras` in the arms' order.
pub fn run(
    setup: &SessionSetup,
    cameras: Vec<Box<dyn FrameSource>>,
    opts: &SessionOptions,
    interrupt: Arc<AtomicBool>,
) -> Result<SessionReport, DeployError> {
    let SessionSetup {
        cfg,
        arms,
        instruction,
        image_size,
        policy,
        endpoints,
    } = *setup;
    let n = arms.len();
    let mc = policy.config();
    let views: Vec<String> = arms.iter().map(|a| a.spec.view.clone()).collect();
    if mc.views != views {
        return Err(DeployError::Setup(format!(
            "the checkpoint's views are {:?}; the layout's arms are {views:?}",
            mc.views
        )));
    }
    if mc.state_dim != 10 * n || mc.action_dim != ACTION_PER_ARM * n {
        return Err(DeployError::Setup(format!(
            "the checkpoint has state_dim {} and action_dim {}; {n} arm(s) need {} and {}",
            mc.state_dim,
            mc.action_dim,
            10 * n,
            ACTION_PER_ARM * n
        )));
    }
    if endpoints.len() != n || cameras.len() != n || cfg.arms.len() != n {
        return Err(DeployError::Setup(format!(
            "{n} arms need {n} endpoints, cameras and [[arms]] entries"
        )));
    }

    // Connect everything before anything moves.
    let mut clients = Vec::with_capacity(n);
    let mut grippers = Vec::with_capacity(n);
    let inputs = input_names();
    let input_refs: Vec<&str> = inputs.iter().map(String::as_str).collect();
    for (arm, ep) in arms.iter().zip(endpoints) {
        let name = arm.spec.view.clone();
        let err = |what: &'static str| {
            let name = name.clone();
            move |e: &dyn std::fmt::Display| DeployError::Arm {
                arm: name.clone(),
                what,
                message: e.to_string(),
            }
        };
        let mut c = RtdeClient::connect(ep.rtde, Duration::from_secs(3))
            .map_err(|e| err("RTDE connect")(&e))?;
        // The data packages are matched against OUTPUTS in `decode_state`.
        c.setup_outputs(&OUTPUTS, 1.0 / cfg.servo.period_s)
            .map_err(|e| err("RTDE outputs")(&e))?;
        let inp = c
            .setup_inputs(&input_refs)
            .map_err(|e| err("RTDE inputs")(&e))?;
        let mut g = Gripper::connect(ep.gripper, Duration::from_secs(3))
            .map_err(|e| err("gripper connect")(&e))?;
        if !opts.dry_run {
            g.activate(Duration::from_secs(5))
                .map_err(|e| err("gripper activation")(&e))?;
        }
        clients.push((c, inp));
        grippers.push(g);
    }
    let recorder = match &opts.record {
        Some(p) => Some(Mutex::new(SessionRecorder::create(p, arms).map_err(
            |e| DeployError::Setup(format!("--record {}: {e}", p.display())),
        )?)),
        None => None,
    };
    let shared = Shared {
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
        recorder,
        chunks: AtomicU64::new(0),
    };
    if let Some(ci) = cfg
        .arms
        .iter()
        .map(|a| a.camera_info.clone())
        .collect::<Option<Vec<_>>>()
    {
        let stamp = shared.stamp_ns();
        for (i, c) in ci.iter().enumerate() {
            shared.record(|r| {
                r.camera_info(i, stamp, c.width, c.height, &c.distortion_model, &c.d, c.k)
                    .map_err(|e| e.to_string())
            });
        }
    }

    let mut report = SessionReport {
        cause: StopCause::Finished,
        chunks: 0,
        inference_s: Vec::new(),
        command_intervals_s: vec![Vec::new(); n],
        latency_s: Vec::new(),
        clamps: vec![0; n],
        max_commanded_speed: vec![0.0; n],
        stop_time_s: None,
        arms_stopped: false,
        targets_outside_workspace: 0,
    };
    let stop_started: Mutex<Option<Instant>> = Mutex::new(None);
    let stopped_at: Vec<Mutex<Option<Instant>>> = (0..n).map(|_| Mutex::new(None)).collect();
    let servo_out: Vec<Mutex<ServoStats>> =
        (0..n).map(|_| Mutex::new(ServoStats::default())).collect();
    let policy_out: Mutex<(Vec<f64>, Vec<usize>)> = Mutex::new((Vec::new(), vec![0; n]));

    std::thread::scope(|s| {
        // Servo threads.
        for (i, (client, inp)) in clients.into_iter().enumerate() {
            let shared = &shared;
            let arm = &arms[i];
            let limits = cfg.arms[i].limits;
            let ep = endpoints[i];
            let program = servo_program(&cfg.servo_params(ur_pose_vector(&arm.tcp_offset)));
            let stop_started = &stop_started;
            let stopped_at = &stopped_at[i];
            let servo_out = &servo_out[i];
            let dry = opts.dry_run;
            s.spawn(move || {
                let name = &arm.spec.view;
                if let Err(e) = crate::robot::priority::make_realtime(crate::robot::priority::SERVO_RT_PRIORITY) {
                    let stamp = shared.stamp_ns();
                    shared.record(|r| r.event(stamp, &format!("{name}: servo thread without real-time priority ({e})")).map_err(|e| e.to_string()));
                }
                let mut client = client;
                let started_stream = client.start().and_then(|()| client.into_split());
                let (mut reader, mut writer) = match started_stream {
                    Ok(x) => x,
                    Err(e) => return shared.fail(format!("{name}: RTDE start: {e}")),
                };
                if !dry {
                    if let Err(e) = send_program(ep.script, &program) {
                        return shared.fail(format!("{name}: sending the servo program to {}: {e}", ep.script));
                    }
                }
                let mut limiter: Option<RateLimiter> = None;
                let mut seq: i32 = 0;
                let mut last_send: Option<Instant> = None;
                let mut last_plan: u64 = u64::MAX;
                let mut intervals = Vec::new();
                let mut latencies = Vec::new();
                let mut max_speed: f64 = 0.0;
                let mut outside = 0usize;
                let mut program_seen = dry;
                let started = Instant::now();
                loop {
                    // A state stream older than the hold age is stale: the session stops (the
                    // servo program's own watchdog stops the arm meanwhile).
                    let msg = match reader.recv(Duration::from_secs_f64(cfg.watchdog.hold_after_s)) {
                        Ok(m) => m,
                        Err(e) => {
                            shared.fail(format!("{name}: RTDE: {e}"));
                            break;
                        }
                    };
                    let values = match msg {
                        Received::Data { values, .. } => values,
                        Received::Text { message, .. } => {
                            let stamp = shared.stamp_ns();
                            shared.record(|r| r.event(stamp, &format!("{name}: controller: {message}")).map_err(|e| e.to_string()));
                            continue;
                        }
                    };
                    let now = shared.now();
                    let StateSample {
                        tcp,
                        q,
                        robot_mode: mode,
                        safety_status: safety,
                        program: prog,
                    } = match decode_state(&values) {
                        Some(x) => x,
                        None => {
                            shared.fail(format!("{name}: RTDE data package does not match the output recipe"));
                            break;
                        }
                    };
                    let Ok(tcp_iso) = from_ur_pose_vector(tcp) else {
                        shared.fail(format!("{name}: controller reported a non-finite TCP pose"));
                        break;
                    };
                    let status = ProgramStatus::from_i32(prog);
                    if status == Some(ProgramStatus::Running) {
                        program_seen = true;
                    }
                    {
                        let mut st = lock(&shared.states[i]);
                        st.tcp = Some(tcp_iso);
                        st.t = now;
                        st.robot_mode = mode;
                        st.safety_status = safety;
                        // A dry run sends no program: there is no program status to check.
                        st.program = if program_seen && !dry { status } else { None };
                    }
                    let stamp = shared.stamp_ns();
                    shared.record(|r| {
                        r.joint_state(i, stamp, q).map_err(|e| e.to_string())?;
                        r.tcp(i, stamp, tcp).map_err(|e| e.to_string())
                    });
                    if shared.stop.load(Ordering::SeqCst) {
                        // Stop: command word Stop until the program reports it stopped.
                        if dry || status != Some(ProgramStatus::Running) {
                            *lock(stopped_at) = Some(Instant::now());
                            break;
                        }
                        seq = seq.wrapping_add(1);
                        let _ = writer.send_inputs(&inp, &command_values(&tcp, Command::Stop, seq));
                        let since = lock(stop_started).map(|t| t.elapsed()).unwrap_or_default();
                        if since > Duration::from_secs(3) {
                            break;
                        }
                        continue;
                    }
                    if !program_seen && started.elapsed() > Duration::from_secs(5) {
                        shared.fail(format!("{name}: the servo program did not start within 5 s (output_int_register_{STATUS_REGISTER} stayed {prog})"));
                        continue;
                    }
                    let lim = limiter.get_or_insert_with(|| RateLimiter::new(tcp_iso));
                    let dt = last_send.map(|t| t.elapsed().as_secs_f64()).unwrap_or(cfg.servo.period_s);
                    let plan = lock(&shared.plans[i]).clone();
                    let hold = shared.hold.load(Ordering::SeqCst) || plan.is_none();
                    let (word, target) = match (&plan, hold) {
                        (Some((id, p, captured)), false) => {
                            let prev = *lim.last();
                            let cmd = lim.step(&p.target_at(now), dt.max(1e-4), &limits);
                            let v = (cmd.translation.vector - prev.translation.vector).norm() / dt.max(1e-4);
                            max_speed = max_speed.max(v);
                            if *id != last_plan {
                                last_plan = *id;
                                latencies.push(captured.elapsed().as_secs_f64());
                            }
                            (Command::Servo, cmd)
                        }
                        _ => {
                            lim.reset(tcp_iso);
                            (Command::Hold, tcp_iso)
                        }
                    };
                    if !limits.contains(&target.translation.vector) && word == Command::Servo {
                        outside += 1;
                    }
                    let target_v = ur_pose_vector(&target);
                    if !dry {
                        seq = seq.wrapping_add(1);
                        if let Err(e) = writer.send_inputs(&inp, &command_values(&target_v, word, seq)) {
                            shared.fail(format!("{name}: RTDE write: {e}"));
                            break;
                        }
                    }
                    if let Some(t) = last_send {
                        intervals.push(t.elapsed().as_secs_f64());
                    }
                    last_send = Some(Instant::now());
                    if word == Command::Servo {
                        shared.record(|r| r.target(i, stamp, target_v).map_err(|e| e.to_string()));
                    }
                }
                *lock(servo_out) = ServoStats {
                    intervals,
                    max_speed,
                    outside,
                    latencies,
                };
            });
        }

        // Camera threads.
        for (i, mut cam) in cameras.into_iter().enumerate() {
            let shared = &shared;
            let name = arms[i].spec.view.clone();
            s.spawn(move || {
                let mut seq = 0u64;
                while !shared.stop.load(Ordering::SeqCst) {
                    match cam.next_frame(Duration::from_millis(500)) {
                        Ok(f) => {
                            let captured = Instant::now();
                            let t = shared.now();
                            let img = policy_image(&f.image, image_size);
                            let stamp = shared.stamp_ns();
                            shared
                                .record(|r| r.image(i, stamp, &f.image).map_err(|e| e.to_string()));
                            seq += 1;
                            *lock(&shared.frames[i]) = Some(LatestFrame {
                                image: img,
                                t,
                                captured,
                                seq,
                            });
                        }
                        Err(e) => {
                            // The watchdog turns missing frames into hold, then stop; an error
                            // that will not go away (end of a replay, unplugged device) ends it.
                            if matches!(e, crate::robot::camera::CameraError::Timeout { .. }) {
                                continue;
                            }
                            let stamp = shared.stamp_ns();
                            shared.record(|r| {
                                r.event(stamp, &format!("{name} camera: {e}"))
                                    .map_err(|e| e.to_string())
                            });
                            break;
                        }
                    }
                }
            });
        }

        // Gripper threads.
        for (i, mut g) in grippers.into_iter().enumerate() {
            let shared = &shared;
            let dry = opts.dry_run;
            let step = cfg.step_s;
            let name = arms[i].spec.view.clone();
            s.spawn(move || {
                let mut last: Option<bool> = None;
                while !shared.stop.load(Ordering::SeqCst) {
                    std::thread::sleep(Duration::from_secs_f64(step / 2.0));
                    if shared.hold.load(Ordering::SeqCst) {
                        continue;
                    }
                    let want = lock(&shared.plans[i])
                        .as_ref()
                        .and_then(|(_, p, _)| p.closed_at(shared.now()));
                    if let Some(c) = want {
                        if last != Some(c) {
                            last = Some(c);
                            let stamp = shared.stamp_ns();
                            shared.record(|r| r.gripper(i, stamp, c).map_err(|e| e.to_string()));
                            if !dry {
                                if let Err(e) = g.command(c) {
                                    shared.fail(format!("{name}: gripper: {e}"));
                                }
                            }
                        }
                    }
                }
            });
        }

        // Policy thread.
        {
            let shared = &shared;
            let policy_out = &policy_out;
            s.spawn(move || {
                let mut used = vec![0u64; n];
                let mut chunk = 0u64;
                let mut inference = Vec::new();
                let mut clamps = vec![0usize; n];
                while !shared.stop.load(Ordering::SeqCst) {
                    // Fresh frames from every camera and a state from every arm.
                    let frames: Vec<Option<(RgbImage, f64, Instant, u64)>> = shared
                        .frames
                        .iter()
                        .map(|f| {
                            lock(f)
                                .as_ref()
                                .map(|l| (l.image.clone(), l.t, l.captured, l.seq))
                        })
                        .collect();
                    let states: Vec<ArmState> =
                        shared.states.iter().map(|s| lock(s).clone()).collect();
                    let ready = frames
                        .iter()
                        .zip(&used)
                        .all(|(f, u)| f.as_ref().is_some_and(|f| f.3 > *u))
                        && states.iter().all(|s| s.tcp.is_some());
                    if !ready {
                        std::thread::sleep(Duration::from_millis(2));
                        continue;
                    }
                    let frames: Vec<(RgbImage, f64, Instant, u64)> =
                        frames.into_iter().flatten().collect();
                    for (u, f) in used.iter_mut().zip(&frames) {
                        *u = f.3;
                    }
                    let t0 = shared.now();
                    let mut state = Vec::with_capacity(10 * n);
                    let mut starts = Vec::with_capacity(n);
                    for (i, (a, st)) in arms.iter().zip(&states).enumerate() {
                        let tcp = st.tcp.unwrap_or_else(Isometry3::identity);
                        let flange_rot = tcp.rotation * a.tcp_offset.rotation.inverse();
                        // The opening as in the data (0 closed, open_width open), from the
                        // gripper command in force.
                        let closed = lock(&shared.plans[i])
                            .as_ref()
                            .and_then(|(_, p, _)| p.closed_at(t0))
                            .unwrap_or(false);
                        let opening = if closed {
                            0.0
                        } else {
                            a.spec.gripper.open_width
                        };
                        state.extend_from_slice(&state_vector(
                            &Isometry3::identity(),
                            &tcp.translation.vector,
                            &flange_rot,
                            opening,
                        ));
                        starts.push(tcp);
                    }
                    let images: Vec<&RgbImage> = frames.iter().map(|f| &f.0).collect();
                    let captured = frames
                        .iter()
                        .map(|f| f.2)
                        .min()
                        .unwrap_or_else(Instant::now);
                    let obs = PolicyObservation {
                        images,
                        state: &state,
                        instruction,
                    };
                    let t_inf = Instant::now();
                    let out = match policy.act(&[obs], cfg.seed.wrapping_add(chunk)) {
                        Ok(mut o) => o.remove(0),
                        Err(e) => {
                            shared.fail(format!("policy: {e}"));
                            break;
                        }
                    };
                    inference.push(t_inf.elapsed().as_secs_f64());
                    chunk += 1;
                    for (i, a) in arms.iter().enumerate() {
                        let acts: Vec<f32> = out
                            .actions
                            .iter()
                            .flat_map(|step| {
                                step[i * ACTION_PER_ARM..(i + 1) * ACTION_PER_ARM]
                                    .iter()
                                    .copied()
                            })
                            .collect();
                        let (plan, c) = plan_chunk(
                            &starts[i],
                            t0,
                            cfg.step_s,
                            &acts,
                            &a.tcp_offset,
                            &cfg.arms[i].limits,
                        );
                        clamps[i] += c.len();
                        let stamp = shared.stamp_ns();
                        let points: Vec<[f64; 3]> = plan
                            .poses
                            .iter()
                            .map(|p| {
                                let w = Point3::from(p.translation.vector);
                                [w.x, w.y, w.z]
                            })
                            .collect();
                        shared
                            .record(|r| r.trajectory(i, stamp, &points).map_err(|e| e.to_string()));
                        if let Some(first) = c.first() {
                            let msg = match first {
                                Clamp::Step { step, wanted } => {
                                    format!("step {step} wanted {wanted:.3} m")
                                }
                                Clamp::StepRotation { step, wanted } => {
                                    format!("step {step} wanted {wanted:.3} rad")
                                }
                                Clamp::Workspace { step } => {
                                    format!("step {step} left the workspace box")
                                }
                            };
                            shared.record(|r| {
                                r.event(
                                    stamp,
                                    &format!(
                                        "{}: chunk {chunk}: {} limit(s) applied, first: {msg}",
                                        a.spec.view,
                                        c.len()
                                    ),
                                )
                                .map_err(|e| e.to_string())
                            });
                        }
                        *lock(&shared.plans[i]) = Some((chunk, plan, captured));
                    }
                    *lock(&shared.policy_t) = Some(t0 + cfg.step_s * mc.horizon as f64);
                    shared.chunks.store(chunk, Ordering::SeqCst);
                }
                *lock(policy_out) = (inference, clamps);
            });
        }

        // Supervisor.
        let mut wd = Watchdog::default();
        loop {
            std::thread::sleep(Duration::from_millis(5));
            let now = shared.now();
            if shared.stop.load(Ordering::SeqCst) {
                break;
            }
            if interrupt.load(Ordering::SeqCst) {
                report.cause = StopCause::Interrupted;
                break;
            }
            if opts.duration_s.is_some_and(|d| now >= d) {
                report.cause = StopCause::Finished;
                break;
            }
            let mut fault = None;
            for (i, a) in arms.iter().enumerate() {
                let st = lock(&shared.states[i]).clone();
                wd.feed(&format!("{} arm state", a.spec.view), st.t.max(0.0));
                // No frame yet counts from the start of the session.
                let ft = lock(&shared.frames[i]).as_ref().map_or(0.0, |f| f.t);
                wd.feed(&format!("{} camera frame", a.spec.view), ft);
                if st.tcp.is_some() {
                    if let Err(m) =
                        check_robot(&a.spec.view, st.robot_mode, st.safety_status, st.program)
                    {
                        fault = Some(m);
                    }
                }
            }
            // The policy is stale when its newest plan has run out: its age counts from the plan's
            // last step. Before the first chunk the arms hold (no plan), whatever the age.
            if let Some(t) = *lock(&shared.policy_t) {
                wd.feed("policy output", t);
            }
            if let Some(f) = fault {
                report.cause = StopCause::Fault(f);
                break;
            }
            match wd.assess(now, &cfg.watchdog) {
                Verdict::Run => shared.hold.store(false, Ordering::SeqCst),
                Verdict::Hold(_) => shared.hold.store(true, Ordering::SeqCst),
                Verdict::Stop(m) => {
                    report.cause = StopCause::Fault(format!("watchdog: {m}"));
                    break;
                }
            }
        }
        let first_error = lock(&shared.errors).first().cloned();
        if let Some(e) = first_error {
            report.cause = StopCause::Fault(e);
        }
        *lock(&stop_started) = Some(Instant::now());
        shared.hold.store(true, Ordering::SeqCst);
        shared.stop.store(true, Ordering::SeqCst);
        let stamp = shared.stamp_ns();
        let why = format!("stopping: {:?}", report.cause);
        shared.record(|r| r.event(stamp, &why).map_err(|e| e.to_string()));
    });

    let begun = lock(&stop_started).unwrap_or_else(Instant::now);
    let ends: Vec<Option<Instant>> = stopped_at.iter().map(|m| *lock(m)).collect();
    report.arms_stopped = ends.iter().all(Option::is_some);
    if report.arms_stopped {
        report.stop_time_s = ends
            .iter()
            .flatten()
            .map(|t| t.saturating_duration_since(begun).as_secs_f64())
            .fold(None, |a: Option<f64>, b| Some(a.map_or(b, |a| a.max(b))));
    }
    for (i, m) in servo_out.iter().enumerate() {
        let st = std::mem::take(&mut *lock(m));
        report.command_intervals_s[i] = st.intervals;
        report.max_commanded_speed[i] = st.max_speed;
        report.targets_outside_workspace += st.outside;
        report.latency_s.extend(st.latencies);
    }
    let (inference, clamps) = std::mem::take(&mut *lock(&policy_out));
    report.inference_s = inference;
    report.clamps = clamps;
    report.chunks = shared.chunks.load(Ordering::SeqCst) as usize;
    if let Some(r) = shared.recorder {
        let r = r.into_inner().unwrap_or_else(|e| e.into_inner());
        r.finish()
            .map_err(|e| DeployError::Setup(format!("finishing the recording: {e}")))?;
    }
    Ok(report)
}

/// One data package of [`OUTPUTS`].
struct StateSample {
    tcp: [f64; 6],
    q: [f64; 6],
    robot_mode: i32,
    safety_status: i32,
    /// `output_int_register_24`.
    program: i32,
}

fn decode_state(v: &[Value]) -> Option<StateSample> {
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
fn command_values(target: &[f64; 6], word: Command, seq: i32) -> Vec<Value> {
    let mut v: Vec<Value> = target.iter().map(|x| Value::F64(*x)).collect();
    v.push(Value::I32(word as i32));
    v.push(Value::I32(seq));
    v
}

/// p50 and p99 of a sample (s).
pub fn percentiles(xs: &[f64]) -> Option<(f64, f64)> {
    if xs.is_empty() {
        return None;
    }
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    Some((at(0.5), at(0.99)))
}

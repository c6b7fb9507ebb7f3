//! The servo loop of one arm: reads the controller's RTDE stream (500 Hz on e-Series) and
//! answers every state with a command — the current plan's target at this instant through the
//! rate limiter, or hold. The command stream is clocked by the controller, and its period is
//! what the jitter figures measure. When the session stops, it sends the command word Stop until
//! the servo program reports it stopped.
use std::net::SocketAddr;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use nalgebra::Isometry3;

use super::send_program;
use super::shared::{command_values, decode_state, lock, Shared, StateSample};
use crate::geometry::ur5e::{from_ur_pose_vector, ur_pose_vector};
use crate::robot::control::{Limits, RateLimiter};
use crate::robot::deploy_config::DeployConfig;
use crate::robot::priority::{make_realtime, SERVO_RT_PRIORITY};
use crate::robot::rtde_client::{InputRecipe, Received, RtdeClient, RtdeWriter};
use crate::robot::{Command, ProgramStatus, STATUS_REGISTER};

/// One arm's servo loop, as configured.
pub(super) struct ServoLoop<'a> {
    pub index: usize,
    /// The arm's view name, for messages.
    pub name: &'a str,
    pub cfg: &'a DeployConfig,
    pub limits: Limits,
    /// The controller's secondary interface, where the servo program goes.
    pub script: SocketAddr,
    pub program: String,
    /// No program, no register writes.
    pub dry: bool,
}

/// When the stop began (set by the supervisor) and when this arm reported stopped.
pub(super) struct StopClock<'a> {
    pub started: &'a Mutex<Option<Instant>>,
    pub stopped_at: &'a Mutex<Option<Instant>>,
}

/// Per-arm figures the servo loop hands back.
#[derive(Default)]
pub(super) struct ServoStats {
    /// Intervals between consecutive commands (s).
    pub intervals: Vec<f64>,
    /// Fastest commanded TCP speed (m/s).
    pub max_speed: f64,
    /// Servo targets outside the workspace box.
    pub outside: usize,
    /// Capture of a chunk's frames → its first command (s).
    pub latencies: Vec<f64>,
}

/// Whether the loop goes on after a package.
enum Flow {
    Next,
    End,
}

/// The loop's state between two controller packages.
struct Servo<'r> {
    writer: RtdeWriter,
    inputs: &'r InputRecipe,
    limiter: Option<RateLimiter>,
    seq: i32,
    last_send: Option<Instant>,
    last_plan: u64,
    program_seen: bool,
    started: Instant,
    stats: ServoStats,
}

impl Servo<'_> {
    /// Sends one command package (target pose, word, next sequence number).
    fn send(&mut self, target: &[f64; 6], word: Command) -> Result<(), String> {
        self.seq = self.seq.wrapping_add(1);
        let values = command_values(target, word, self.seq);
        self.writer
            .send_inputs(self.inputs, &values)
            .map_err(|e| e.to_string())
    }
}

impl ServoLoop<'_> {
    /// Starts the stream and the servo program, then serves the arm until the session stops:
    /// the loop's figures.
    pub fn run(
        &self,
        mut client: RtdeClient,
        inputs: &InputRecipe,
        shared: &Shared,
        clock: &StopClock,
    ) -> ServoStats {
        let name = self.name;
        if let Err(e) = make_realtime(SERVO_RT_PRIORITY) {
            shared.event(&format!(
                "{name}: servo thread without real-time priority ({e})"
            ));
        }
        let (mut reader, writer) = match client.start().and_then(|()| client.into_split()) {
            Ok(x) => x,
            Err(e) => {
                shared.fail(format!("{name}: RTDE start: {e}"));
                return ServoStats::default();
            }
        };
        if !self.dry {
            if let Err(e) = send_program(self.script, &self.program) {
                shared.fail(format!(
                    "{name}: sending the servo program to {}: {e}",
                    self.script
                ));
                return ServoStats::default();
            }
        }
        let mut st = Servo {
            writer,
            inputs,
            limiter: None,
            seq: 0,
            last_send: None,
            last_plan: u64::MAX,
            program_seen: self.dry,
            started: Instant::now(),
            stats: ServoStats::default(),
        };
        // A state stream older than the hold age is stale: the session stops (the servo
        // program's own watchdog stops the arm meanwhile).
        let timeout = Duration::from_secs_f64(self.cfg.watchdog.hold_after_s);
        loop {
            let values = match reader.recv(timeout) {
                Ok(Received::Data { values, .. }) => values,
                Ok(Received::Text { message, .. }) => {
                    shared.event(&format!("{name}: controller: {message}"));
                    continue;
                }
                Err(e) => {
                    shared.fail(format!("{name}: RTDE: {e}"));
                    break;
                }
            };
            if let Flow::End = self.on_state(&values, &mut st, shared, clock) {
                break;
            }
        }
        st.stats
    }

    /// One controller package: publish the arm's state, record it, answer with a command.
    fn on_state(
        &self,
        values: &[crate::robot::rtde::Value],
        st: &mut Servo,
        shared: &Shared,
        clock: &StopClock,
    ) -> Flow {
        let (name, i) = (self.name, self.index);
        let now = shared.now();
        let Some(StateSample {
            tcp,
            q,
            robot_mode,
            safety_status,
            program,
        }) = decode_state(values)
        else {
            shared.fail(format!(
                "{name}: RTDE data package does not match the output recipe"
            ));
            return Flow::End;
        };
        let Ok(tcp_iso) = from_ur_pose_vector(tcp) else {
            shared.fail(format!("{name}: controller reported a non-finite TCP pose"));
            return Flow::End;
        };
        let status = ProgramStatus::from_i32(program);
        if status == Some(ProgramStatus::Running) {
            st.program_seen = true;
        }
        {
            let mut s = lock(&shared.states[i]);
            s.tcp = Some(tcp_iso);
            s.t = now;
            s.robot_mode = robot_mode;
            s.safety_status = safety_status;
            // A dry run sends no program: there is no program status to check.
            s.program = if st.program_seen && !self.dry {
                status
            } else {
                None
            };
        }
        let stamp = shared.stamp_ns();
        shared.record(|r| {
            r.joint_state(i, stamp, q).map_err(|e| e.to_string())?;
            r.tcp(i, stamp, tcp).map_err(|e| e.to_string())
        });
        if shared.stopping() {
            return self.stopping(&tcp, status, st, clock);
        }
        if !st.program_seen && st.started.elapsed() > Duration::from_secs(5) {
            shared.fail(format!(
                "{name}: the servo program did not start within 5 s \
                 (output_int_register_{STATUS_REGISTER} stayed {program})"
            ));
            return Flow::Next;
        }
        let (word, target) = self.command(tcp_iso, now, st, shared);
        if !self.limits.contains(&target.translation.vector) && word == Command::Servo {
            st.stats.outside += 1;
        }
        let target_v = ur_pose_vector(&target);
        if !self.dry {
            if let Err(e) = st.send(&target_v, word) {
                shared.fail(format!("{name}: RTDE write: {e}"));
                return Flow::End;
            }
        }
        if let Some(t) = st.last_send {
            st.stats.intervals.push(t.elapsed().as_secs_f64());
        }
        st.last_send = Some(Instant::now());
        if word == Command::Servo {
            shared.record(|r| r.target(i, stamp, target_v).map_err(|e| e.to_string()));
        }
        Flow::Next
    }

    /// While the session stops: the command word Stop until the program reports it stopped
    /// (a dry run has none), for 3 s at the most.
    fn stopping(
        &self,
        tcp: &[f64; 6],
        status: Option<ProgramStatus>,
        st: &mut Servo,
        clock: &StopClock,
    ) -> Flow {
        if self.dry || status != Some(ProgramStatus::Running) {
            *lock(clock.stopped_at) = Some(Instant::now());
            return Flow::End;
        }
        // Best effort: the program's own watchdog stops the arm if these do not arrive.
        let _ = st.send(tcp, Command::Stop);
        let since = lock(clock.started).map(|t| t.elapsed()).unwrap_or_default();
        if since > Duration::from_secs(3) {
            Flow::End
        } else {
            Flow::Next
        }
    }

    /// The command for this state: the plan's target now through the rate limiter, or hold at
    /// the current pose (while the supervisor holds, or before the first plan).
    fn command(
        &self,
        tcp: Isometry3<f64>,
        now: f64,
        st: &mut Servo,
        shared: &Shared,
    ) -> (Command, Isometry3<f64>) {
        let lim = st.limiter.get_or_insert_with(|| RateLimiter::new(tcp));
        let dt = st
            .last_send
            .map(|t| t.elapsed().as_secs_f64())
            .unwrap_or(self.cfg.servo.period_s);
        let plan = lock(&shared.plans[self.index]).clone();
        match plan {
            Some((id, p, captured)) if !shared.holding() => {
                let prev = *lim.last();
                let cmd = lim.step(&p.target_at(now), dt.max(1e-4), &self.limits);
                let v = (cmd.translation.vector - prev.translation.vector).norm() / dt.max(1e-4);
                st.stats.max_speed = st.stats.max_speed.max(v);
                if id != st.last_plan {
                    st.last_plan = id;
                    st.stats.latencies.push(captured.elapsed().as_secs_f64());
                }
                (Command::Servo, cmd)
            }
            _ => {
                lim.reset(tcp);
                (Command::Hold, tcp)
            }
        }
    }
}

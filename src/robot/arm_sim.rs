//! Kinematic simulation of one UR5e controller running the servo program of
//! [`crate::robot::urscript`], stepped by the simulator glue once per control period.
//!
//! The model: joint positions and velocities, no dynamics. Per [`ArmSim::step`] the program's
//! semantics are executed exactly as [`servo_program`](crate::robot::urscript::servo_program)
//! writes them: the watchdog thread counts periods without a change of the sequence number, then
//! the command word selects Servo (inverse kinematics of the target pose near the current joints,
//! then `servoj` tracking), Stop (`stopj`) or Hold (anything else: `servoj` to the current joints).
//!
//! `servoj` tracking is modelled as a first-order filter toward the joint target with time
//! constant `τ = lookahead_time · 300 / gain` (URScript's defaults give 0.1 s; a higher gain or a
//! shorter lookahead reacts faster), limited by the joint speed, by the acceleration, and by the
//! speed from which the joint can still stop at the target. It is a model for testing
//! fram-deploy, not UR's controller.
//!
//! `get_inverse_kin` is a damped-least-squares solver on the nominal UR5e forward kinematics
//! ([`Ur5e`]) started from the current joints. Where the real controller raises a runtime error
//! for a target without a solution, the simulated program keeps the arm where it is (Hold) and
//! sets [`ArmSim::target_unreachable`], so a test can see it.
//!
//! Mode numbers are those of UR's RTDE outputs `robot_mode`, `safety_status` and
//! `runtime_state` (see the constants below).
use nalgebra::{Isometry3, Matrix6, Vector3, Vector6};

use crate::geometry::ur5e::{from_ur_pose_vector, ur_pose_vector, Ur5e};
use crate::robot::urscript::{parse_servo_program, ScriptError, ServoParams};
use crate::robot::{
    Command, ProgramStatus, COMMAND_REGISTER, SEQUENCE_REGISTER, STATUS_REGISTER, TARGET_REGISTER,
};

/// RTDE `robot_mode` (the values the simulated arm takes).
pub const ROBOT_MODE_POWER_OFF: i32 = 3;
pub const ROBOT_MODE_IDLE: i32 = 5;
pub const ROBOT_MODE_RUNNING: i32 = 7;

/// RTDE `safety_status` (the values the simulated arm takes).
pub const SAFETY_STATUS_NORMAL: i32 = 1;
pub const SAFETY_STATUS_REDUCED: i32 = 2;
pub const SAFETY_STATUS_PROTECTIVE_STOP: i32 = 3;

/// RTDE `runtime_state` (the values the simulated arm takes).
pub const RUNTIME_STATE_STOPPED: i32 = 1;
pub const RUNTIME_STATE_PLAYING: i32 = 2;

/// General-purpose registers of each kind (0…47).
pub const REGISTERS: usize = 48;

/// UR5e joint range (rad), every joint.
const JOINT_LIMIT: f64 = 2.0 * std::f64::consts::PI;
/// IK: iterations per solve, damping, convergence tolerances, largest joint step per iteration.
const IK_MAX_ITERS: usize = 40;
const IK_DAMPING_SQ: f64 = 1e-4;
const IK_TOL_POS: f64 = 1e-7;
const IK_TOL_ROT: f64 = 1e-6;
const IK_MAX_STEP: f64 = 0.3;
/// Velocities below this count as at rest (rad/s).
const AT_REST: f64 = 1e-9;

/// Motion limits and the control period.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmSimConfig {
    /// Largest joint speed (rad/s); UR5e joints reach π rad/s (180°/s).
    pub max_joint_speed: f64,
    /// Largest joint acceleration while servoing or holding (rad/s²).
    pub max_joint_accel: f64,
    /// Control period (s): 0.002 on e-Series.
    pub period: f64,
}

impl Default for ArmSimConfig {
    fn default() -> Self {
        Self {
            max_joint_speed: std::f64::consts::PI,
            max_joint_accel: 10.0,
            period: 0.002,
        }
    }
}

/// Errors of the simulator.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ArmSimError {
    #[error("arm simulator config: {field} = {value} must be a positive number")]
    InvalidConfig { field: &'static str, value: f64 },
    #[error("arm simulator: initial joint vector {0:?} has a non-finite entry")]
    NonFiniteJoints([f64; 6]),
    #[error("arm simulator: register {0} does not exist (0..=47)")]
    NoSuchRegister(usize),
    #[error("arm simulator: cannot start a program: {0}")]
    Program(#[from] ScriptError),
    #[error(
        "arm simulator: cannot start a program while safety_status is {0} (1 normal, 3 \
         protective stop)"
    )]
    SafetyStopped(i32),
    #[error("arm simulator: cannot start a program in robot_mode {0} (needs 7, RUNNING)")]
    NotRunning(i32),
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Running,
    /// `stopj` under way; the status the program writes when the arm is at rest.
    Stopping(ProgramStatus),
}

#[derive(Debug, Clone)]
struct Program {
    params: ServoParams,
    phase: Phase,
    /// The watchdog thread's last sequence number and the periods since it changed.
    last_seq: i32,
    idle_periods: u64,
}

/// One simulated UR5e and its controller.
#[derive(Debug, Clone)]
pub struct ArmSim {
    cfg: ArmSimConfig,
    arm: Ur5e,
    q: [f64; 6],
    qd: [f64; 6],
    /// `qd` before the last [`ArmSim::step`] (for `target_qdd`).
    previous_qd: [f64; 6],
    time: f64,
    robot_mode: i32,
    safety_status: i32,
    runtime_state: i32,
    input_int: [i32; REGISTERS],
    input_double: [f64; REGISTERS],
    output_int: [i32; REGISTERS],
    program: Option<Program>,
    last_params: Option<ServoParams>,
    unreachable: bool,
}

impl ArmSim {
    /// An arm at rest at `initial_q`, powered and brakes released (`robot_mode` RUNNING, safety
    /// normal), no program running, TCP = flange, registers 0.
    pub fn new(initial_q: [f64; 6], cfg: ArmSimConfig) -> Result<Self, ArmSimError> {
        for (field, value) in [
            ("max_joint_speed", cfg.max_joint_speed),
            ("max_joint_accel", cfg.max_joint_accel),
            ("period", cfg.period),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(ArmSimError::InvalidConfig { field, value });
            }
        }
        if !initial_q.iter().all(|v| v.is_finite()) {
            return Err(ArmSimError::NonFiniteJoints(initial_q));
        }
        Ok(Self {
            cfg,
            arm: Ur5e::default(),
            q: initial_q,
            qd: [0.0; 6],
            previous_qd: [0.0; 6],
            time: 0.0,
            robot_mode: ROBOT_MODE_RUNNING,
            safety_status: SAFETY_STATUS_NORMAL,
            runtime_state: RUNTIME_STATE_STOPPED,
            input_int: [0; REGISTERS],
            input_double: [0.0; REGISTERS],
            output_int: [0; REGISTERS],
            program: None,
            last_params: None,
            unreachable: false,
        })
    }

    pub fn config(&self) -> &ArmSimConfig {
        &self.cfg
    }

    /// Start the servo program with `params` (replacing a running one, as a program sent to
    /// port 30002 does): `set_tcp`, status register = Running, runtime_state PLAYING, watchdog
    /// reset to the current sequence number.
    pub fn load_program(&mut self, params: ServoParams) -> Result<(), ArmSimError> {
        params.validate()?;
        if self.safety_status != SAFETY_STATUS_NORMAL && self.safety_status != SAFETY_STATUS_REDUCED
        {
            return Err(ArmSimError::SafetyStopped(self.safety_status));
        }
        if self.robot_mode != ROBOT_MODE_RUNNING {
            return Err(ArmSimError::NotRunning(self.robot_mode));
        }
        let tcp =
            from_ur_pose_vector(params.tcp_offset).map_err(|_| ScriptError::InvalidParam {
                field: "tcp_offset".into(),
                value: f64::NAN,
                reason: "must be finite".into(),
            })?;
        self.arm = Ur5e::new(tcp);
        self.output_int[STATUS_REGISTER] = ProgramStatus::Running as i32;
        self.runtime_state = RUNTIME_STATE_PLAYING;
        self.unreachable = false;
        self.program = Some(Program {
            params,
            phase: Phase::Running,
            last_seq: self.input_int[SEQUENCE_REGISTER],
            idle_periods: 0,
        });
        self.last_params = Some(params);
        Ok(())
    }

    /// [`Self::load_program`] from the program text (as received on port 30002); a text that is
    /// not a fram servo program is refused with the parser's error.
    pub fn load_script(&mut self, text: &str) -> Result<(), ArmSimError> {
        let params = parse_servo_program(text)?;
        self.load_program(params)
    }

    /// Advance one control period.
    pub fn step(&mut self) {
        let dt = self.cfg.period;
        self.previous_qd = self.qd;
        self.time += dt;
        let Some(mut prog) = self.program.take() else {
            self.qd = [0.0; 6];
            return;
        };
        if prog.phase == Phase::Running {
            // The watchdog thread.
            let seq = self.input_int[SEQUENCE_REGISTER];
            if seq != prog.last_seq {
                prog.last_seq = seq;
                prog.idle_periods = 0;
            } else {
                prog.idle_periods += 1;
            }
            let idle = prog.idle_periods as f64 * dt;
            // The main loop.
            if idle >= prog.params.watchdog_s - 1e-9 {
                prog.phase = Phase::Stopping(ProgramStatus::StoppedByWatchdog);
            } else {
                match self.input_int[COMMAND_REGISTER] {
                    c if c == Command::Servo as i32 => self.servo(&prog.params),
                    c if c == Command::Stop as i32 => {
                        prog.phase = Phase::Stopping(ProgramStatus::StoppedByCommand)
                    }
                    _ => {
                        let here = self.q;
                        self.track(&here, &prog.params);
                    }
                }
            }
        }
        if let Phase::Stopping(status) = prog.phase {
            if self.stopj(prog.params.stop_deceleration) {
                self.output_int[STATUS_REGISTER] = status as i32;
                self.runtime_state = RUNTIME_STATE_STOPPED;
                return;
            }
        }
        self.program = Some(prog);
    }

    /// Servo: IK of the target pose near the current joints, then track it; an unreachable or
    /// malformed target holds.
    fn servo(&mut self, params: &ServoParams) {
        let target: [f64; 6] = std::array::from_fn(|i| self.input_double[TARGET_REGISTER + i]);
        let solution = from_ur_pose_vector(target)
            .ok()
            .map(|tcp| tcp * self.arm.tcp_offset().inverse())
            .and_then(|flange| self.inverse_kin(&flange, &self.q));
        match solution {
            Some(q) => {
                self.unreachable = false;
                self.track(&q, params);
            }
            None => {
                self.unreachable = true;
                let here = self.q;
                self.track(&here, params);
            }
        }
    }

    /// One period of `servoj` toward `q_des` (see the module doc).
    fn track(&mut self, q_des: &[f64; 6], params: &ServoParams) {
        let dt = self.cfg.period;
        let (vmax, amax) = (self.cfg.max_joint_speed, self.cfg.max_joint_accel);
        let tau = (params.lookahead_time * 300.0 / params.gain).max(dt);
        let err: [f64; 6] = std::array::from_fn(|i| q_des[i] - self.q[i]);
        let mut v: [f64; 6] = std::array::from_fn(|i| err[i] / tau);
        // Speed limits, scaled together so the joint-space direction is kept.
        let mut scale: f64 = 1.0;
        for i in 0..6 {
            let limit = vmax.min((2.0 * amax * err[i].abs()).sqrt());
            if v[i].abs() > limit {
                scale = scale.min(limit / v[i].abs());
            }
        }
        v.iter_mut().for_each(|x| *x *= scale);
        // Acceleration limit on the velocity change, scaled together as well.
        let mut dv: [f64; 6] = std::array::from_fn(|i| v[i] - self.qd[i]);
        let largest = dv.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        if largest > amax * dt {
            let s = amax * dt / largest;
            dv.iter_mut().for_each(|x| *x *= s);
        }
        for ((q, qd), dv) in self.q.iter_mut().zip(self.qd.iter_mut()).zip(dv) {
            *qd = (*qd + dv).clamp(-vmax, vmax);
            *q += *qd * dt;
        }
    }

    /// One period of `stopj(a)`: the leading joint decelerates at `a`, the others in proportion
    /// (linear in joint space). Returns `true` once at rest.
    fn stopj(&mut self, a: f64) -> bool {
        let dt = self.cfg.period;
        let lead = self.qd.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        if lead <= a * dt {
            self.qd = [0.0; 6];
            return true;
        }
        let s = (lead - a * dt) / lead;
        for i in 0..6 {
            self.qd[i] *= s;
            self.q[i] += self.qd[i] * dt;
        }
        false
    }

    /// Damped-least-squares IK of the flange pose `target`, started from `q_near`; `None` when it
    /// does not converge or leaves the joint range.
    pub fn inverse_kin(&self, target: &Isometry3<f64>, q_near: &[f64; 6]) -> Option<[f64; 6]> {
        if !q_near.iter().all(|v| v.is_finite()) {
            return None;
        }
        let dh = self.arm.dh();
        let mut q = *q_near;
        for _ in 0..IK_MAX_ITERS {
            let frames = dh.frame_poses(&q);
            let flange = frames[5];
            let p = flange.translation.vector;
            let e_p = target.translation.vector - p;
            let e_r = (target.rotation * flange.rotation.inverse()).scaled_axis();
            if !(e_p.iter().chain(e_r.iter()).all(|v| v.is_finite())) {
                return None;
            }
            if e_p.norm() < IK_TOL_POS && e_r.norm() < IK_TOL_ROT {
                return q.iter().all(|v| v.abs() <= JOINT_LIMIT).then_some(q);
            }
            // Geometric Jacobian: joint i turns about z of DH frame i − 1 (the base for i = 0).
            let mut jac = Matrix6::<f64>::zeros();
            for i in 0..6 {
                let (z, o) = if i == 0 {
                    (Vector3::z(), Vector3::zeros())
                } else {
                    (
                        frames[i - 1].rotation * Vector3::z(),
                        frames[i - 1].translation.vector,
                    )
                };
                let lin = z.cross(&(p - o));
                for r in 0..3 {
                    jac[(r, i)] = lin[r];
                    jac[(r + 3, i)] = z[r];
                }
            }
            let e = Vector6::new(e_p.x, e_p.y, e_p.z, e_r.x, e_r.y, e_r.z);
            let jjt = jac * jac.transpose() + Matrix6::identity() * IK_DAMPING_SQ;
            let y = jjt.cholesky()?.solve(&e);
            let mut dq = jac.transpose() * y;
            let largest = dq.amax();
            if largest > IK_MAX_STEP {
                dq *= IK_MAX_STEP / largest;
            }
            for i in 0..6 {
                q[i] += dq[i];
            }
        }
        None
    }

    /// Fault injection: a protective stop. Motion stops at once, the program is aborted
    /// (runtime_state STOPPED, status register NotRunning), safety_status PROTECTIVE_STOP until
    /// [`Self::unlock_protective_stop`].
    pub fn protective_stop(&mut self) {
        self.safety_status = SAFETY_STATUS_PROTECTIVE_STOP;
        self.abort_program();
    }

    /// Clear a protective stop (as the dashboard's `unlock protective stop`); `false` when there
    /// was none. The program stays stopped.
    pub fn unlock_protective_stop(&mut self) -> bool {
        if self.safety_status == SAFETY_STATUS_PROTECTIVE_STOP {
            self.safety_status = SAFETY_STATUS_NORMAL;
            true
        } else {
            false
        }
    }

    /// Fault injection: power off (robot_mode POWER_OFF; motion stops, program aborted).
    pub fn power_off(&mut self) {
        self.robot_mode = ROBOT_MODE_POWER_OFF;
        self.abort_program();
    }

    /// Set robot_mode (the dashboard's `power on`: IDLE, `brake release`: RUNNING). Any mode but
    /// RUNNING stops motion and aborts the program.
    pub fn set_robot_mode(&mut self, mode: i32) {
        self.robot_mode = mode;
        if mode != ROBOT_MODE_RUNNING {
            self.abort_program();
        }
    }

    /// Abort the running program, as the dashboard's `stop` (status register NotRunning,
    /// runtime_state STOPPED, motion stops at once).
    pub fn abort(&mut self) {
        self.abort_program();
    }

    /// Power on and release the brakes (robot_mode RUNNING).
    pub fn power_on(&mut self) {
        self.robot_mode = ROBOT_MODE_RUNNING;
    }

    fn abort_program(&mut self) {
        self.qd = [0.0; 6];
        if self.program.take().is_some() {
            self.output_int[STATUS_REGISTER] = ProgramStatus::NotRunning as i32;
        }
        self.runtime_state = RUNTIME_STATE_STOPPED;
    }

    /// TCP pose in the base frame as a UR pose vector (flange · TCP offset of the program).
    pub fn tcp_pose(&self) -> [f64; 6] {
        ur_pose_vector(&self.arm.tcp_pose(&self.q))
    }

    /// Base → TCP.
    pub fn tcp_isometry(&self) -> Isometry3<f64> {
        self.arm.tcp_pose(&self.q)
    }

    /// The arm model with the active TCP offset.
    pub fn arm(&self) -> &Ur5e {
        &self.arm
    }

    pub fn q(&self) -> [f64; 6] {
        self.q
    }

    pub fn qd(&self) -> [f64; 6] {
        self.qd
    }

    /// `qd` before the last [`Self::step`].
    pub fn previous_qd(&self) -> [f64; 6] {
        self.previous_qd
    }

    pub fn robot_mode(&self) -> i32 {
        self.robot_mode
    }

    pub fn safety_status(&self) -> i32 {
        self.safety_status
    }

    pub fn runtime_state(&self) -> i32 {
        self.runtime_state
    }

    /// Simulated seconds since [`Self::new`].
    pub fn time(&self) -> f64 {
        self.time
    }

    pub fn input_double(&self, n: usize) -> Option<f64> {
        self.input_double.get(n).copied()
    }

    pub fn set_input_double(&mut self, n: usize, v: f64) -> Result<(), ArmSimError> {
        let r = self
            .input_double
            .get_mut(n)
            .ok_or(ArmSimError::NoSuchRegister(n))?;
        *r = v;
        Ok(())
    }

    pub fn input_int(&self, n: usize) -> Option<i32> {
        self.input_int.get(n).copied()
    }

    pub fn set_input_int(&mut self, n: usize, v: i32) -> Result<(), ArmSimError> {
        let r = self
            .input_int
            .get_mut(n)
            .ok_or(ArmSimError::NoSuchRegister(n))?;
        *r = v;
        Ok(())
    }

    pub fn output_int(&self, n: usize) -> Option<i32> {
        self.output_int.get(n).copied()
    }

    /// The status register as a [`ProgramStatus`]; an undefined value reads as NotRunning.
    pub fn program_status(&self) -> ProgramStatus {
        ProgramStatus::from_i32(self.output_int[STATUS_REGISTER])
            .unwrap_or(ProgramStatus::NotRunning)
    }

    /// Whether a program is running (PLAYING, stopping included).
    pub fn program_running(&self) -> bool {
        self.program.is_some()
    }

    /// Parameters of the last program loaded.
    pub fn program_params(&self) -> Option<&ServoParams> {
        self.last_params.as_ref()
    }

    /// The last Servo target had no IK solution near the current joints (the arm held).
    pub fn target_unreachable(&self) -> bool {
        self.unreachable
    }

    pub fn is_moving(&self) -> bool {
        self.qd.iter().any(|v| v.abs() > AT_REST)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::ur5e::flange_pose;
    use std::f64::consts::FRAC_PI_2;

    /// Tool pointing down in front of the base, well away from singularities.
    const Q0: [f64; 6] = [0.3, -1.9, 1.8, -1.5, -FRAC_PI_2, 0.2];
    const TCP: [f64; 6] = [0.0, 0.0, 0.15, 0.0, 0.0, 0.4];

    fn params() -> ServoParams {
        ServoParams {
            tcp_offset: TCP,
            ..ServoParams::default()
        }
    }

    fn sim() -> ArmSim {
        let mut s = ArmSim::new(Q0, ArmSimConfig::default()).unwrap();
        s.load_program(params()).unwrap();
        s
    }

    fn set_target(s: &mut ArmSim, pose: [f64; 6]) {
        for (i, v) in pose.iter().enumerate() {
            s.set_input_double(TARGET_REGISTER + i, *v).unwrap();
        }
    }

    fn bump_seq(s: &mut ArmSim) {
        let n = s.input_int(SEQUENCE_REGISTER).unwrap();
        s.set_input_int(SEQUENCE_REGISTER, n.wrapping_add(1))
            .unwrap();
    }

    fn pose_error(a: &[f64; 6], b: &[f64; 6]) -> (f64, f64) {
        let pa = from_ur_pose_vector(*a).unwrap();
        let pb = from_ur_pose_vector(*b).unwrap();
        (
            (pa.translation.vector - pb.translation.vector).norm(),
            pa.rotation.angle_to(&pb.rotation),
        )
    }

    /// Servo toward a target `offset` (m) from the start for `steps` periods, bumping the
    /// sequence number every period; returns the target.
    fn servo_for(s: &mut ArmSim, offset: [f64; 3], steps: usize) -> [f64; 6] {
        let mut target = s.tcp_pose();
        for i in 0..3 {
            target[i] += offset[i];
        }
        set_target(s, target);
        s.set_input_int(COMMAND_REGISTER, Command::Servo as i32)
            .unwrap();
        for _ in 0..steps {
            bump_seq(s);
            s.step();
        }
        target
    }

    #[test]
    fn servo_converges_within_limits() {
        let mut s = sim();
        let cfg = *s.config();
        let mut target = s.tcp_pose();
        target[0] += 0.03;
        target[1] -= 0.03;
        target[2] += 0.0007f64.sqrt();
        let (d0, _) = pose_error(&target, &s.tcp_pose());
        assert!((d0 - 0.05).abs() < 1e-9, "{d0}");
        set_target(&mut s, target);
        s.set_input_int(COMMAND_REGISTER, Command::Servo as i32)
            .unwrap();
        let mut prev_qd = s.qd();
        for _ in 0..500 {
            bump_seq(&mut s);
            s.step();
            let qd = s.qd();
            for i in 0..6 {
                assert!(qd[i].abs() <= cfg.max_joint_speed + 1e-12, "{qd:?}");
                let acc = (qd[i] - prev_qd[i]).abs() / cfg.period;
                assert!(acc <= cfg.max_joint_accel * (1.0 + 1e-9), "{acc}");
            }
            prev_qd = qd;
            assert!(!s.target_unreachable());
        }
        assert!((s.time() - 1.0).abs() < 1e-9);
        let (dp, dr) = pose_error(&target, &s.tcp_pose());
        assert!(dp < 1e-3, "TCP error {dp} m after 1 s");
        assert!(dr < 1e-3, "orientation error {dr} rad");
        assert_eq!(s.program_status(), ProgramStatus::Running);
        assert_eq!(s.runtime_state(), RUNTIME_STATE_PLAYING);
        // A long move hits the speed limit and still respects it.
        let mut fast = ArmSim::new(
            Q0,
            ArmSimConfig {
                max_joint_speed: 0.5,
                ..ArmSimConfig::default()
            },
        )
        .unwrap();
        fast.load_program(params()).unwrap();
        let mut peak: f64 = 0.0;
        let mut target = fast.tcp_pose();
        target[2] += 0.2;
        set_target(&mut fast, target);
        fast.set_input_int(COMMAND_REGISTER, Command::Servo as i32)
            .unwrap();
        for _ in 0..1500 {
            bump_seq(&mut fast);
            fast.step();
            peak = fast.qd().iter().fold(peak, |m, v| m.max(v.abs()));
        }
        assert!(peak <= 0.5 + 1e-12 && peak > 0.45, "{peak}");
        assert!(pose_error(&target, &fast.tcp_pose()).0 < 1e-3);
    }

    #[test]
    fn hold_keeps_the_pose() {
        let mut s = sim();
        let start = s.tcp_pose();
        // A target is present but the command word says Hold.
        let mut target = start;
        target[0] += 0.1;
        set_target(&mut s, target);
        s.set_input_int(COMMAND_REGISTER, Command::Hold as i32)
            .unwrap();
        for _ in 0..500 {
            bump_seq(&mut s);
            s.step();
        }
        assert_eq!(s.q(), Q0);
        assert!(!s.is_moving());
        assert_eq!(s.program_status(), ProgramStatus::Running);
        // An undefined command word holds too.
        s.set_input_int(COMMAND_REGISTER, 77).unwrap();
        for _ in 0..50 {
            bump_seq(&mut s);
            s.step();
        }
        assert_eq!(s.q(), Q0);
        // Hold while moving decelerates within the acceleration limit.
        servo_for(&mut s, [0.0, 0.0, 0.1], 100);
        assert!(s.is_moving());
        s.set_input_int(COMMAND_REGISTER, Command::Hold as i32)
            .unwrap();
        let amax = s.config().max_joint_accel;
        let mut prev = s.qd();
        let mut steps = 0;
        while s.is_moving() && steps < 1000 {
            bump_seq(&mut s);
            s.step();
            for (now, before) in s.qd().iter().zip(prev) {
                assert!((now - before).abs() <= amax * 0.002 * (1.0 + 1e-9));
            }
            prev = s.qd();
            steps += 1;
        }
        assert!(!s.is_moving(), "held still after {steps} steps");
        let here = s.q();
        for _ in 0..10 {
            bump_seq(&mut s);
            s.step();
        }
        assert_eq!(s.q(), here);
    }

    #[test]
    fn watchdog_stops_the_arm() {
        let mut s = sim();
        let target = servo_for(&mut s, [0.0, 0.05, 0.0], 50);
        assert!(s.is_moving());
        let watchdog = params().watchdog_s;
        let dec = params().stop_deceleration;
        let mut lead: f64 = 0.0;
        // The sequence number stops changing.
        let mut steps = 0usize;
        while s.program_status() == ProgramStatus::Running && steps < 2000 {
            lead = s.qd().iter().fold(lead, |m, v| m.max(v.abs()));
            s.step();
            steps += 1;
            if (steps as f64) * 0.002 < watchdog - 1e-9 {
                assert_eq!(s.program_status(), ProgramStatus::Running, "{steps}");
                assert_eq!(s.runtime_state(), RUNTIME_STATE_PLAYING);
            }
        }
        assert_eq!(s.program_status(), ProgramStatus::StoppedByWatchdog);
        assert_eq!(s.output_int(STATUS_REGISTER), Some(3));
        assert_eq!(s.runtime_state(), RUNTIME_STATE_STOPPED);
        assert!(!s.is_moving());
        let min = (watchdog / 0.002).round() as usize;
        let max = min + (lead / (dec * 0.002)).ceil() as usize + 2;
        assert!(steps >= min && steps <= max, "{steps} not in {min}..={max}");
        // Stopped short of the target; nothing moves any more, even with new targets.
        assert!(pose_error(&target, &s.tcp_pose()).0 > 1e-3);
        let here = s.q();
        for _ in 0..100 {
            bump_seq(&mut s);
            s.step();
        }
        assert_eq!(s.q(), here);
        assert_eq!(s.program_status(), ProgramStatus::StoppedByWatchdog);
    }

    #[test]
    fn stop_command_decelerates_and_ends_the_program() {
        let mut s = sim();
        servo_for(&mut s, [0.05, 0.0, 0.0], 60);
        assert!(s.is_moving());
        let dec = params().stop_deceleration;
        s.set_input_int(COMMAND_REGISTER, Command::Stop as i32)
            .unwrap();
        let mut prev_lead = s.qd().iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let mut steps = 0;
        while s.runtime_state() == RUNTIME_STATE_PLAYING && steps < 2000 {
            bump_seq(&mut s);
            s.step();
            let lead = s.qd().iter().fold(0.0f64, |m, v| m.max(v.abs()));
            assert!(prev_lead - lead <= dec * 0.002 * (1.0 + 1e-9));
            if s.runtime_state() == RUNTIME_STATE_PLAYING {
                assert_eq!(s.program_status(), ProgramStatus::Running);
            }
            prev_lead = lead;
            steps += 1;
        }
        assert!(steps > 1, "decelerated over several periods");
        assert_eq!(s.program_status(), ProgramStatus::StoppedByCommand);
        assert_eq!(s.output_int(STATUS_REGISTER), Some(2));
        assert_eq!(s.runtime_state(), RUNTIME_STATE_STOPPED);
        assert!(!s.is_moving());
        assert!(!s.program_running());
        let here = s.q();
        s.step();
        assert_eq!(s.q(), here);
        // A new program starts again.
        s.load_program(params()).unwrap();
        assert_eq!(s.program_status(), ProgramStatus::Running);
    }

    #[test]
    fn protective_stop_halts_immediately() {
        let mut s = sim();
        servo_for(&mut s, [0.0, 0.0, 0.05], 60);
        assert!(s.is_moving());
        let here = s.q();
        s.protective_stop();
        assert!(!s.is_moving());
        assert_eq!(s.safety_status(), SAFETY_STATUS_PROTECTIVE_STOP);
        assert_eq!(s.runtime_state(), RUNTIME_STATE_STOPPED);
        assert_eq!(s.program_status(), ProgramStatus::NotRunning);
        for _ in 0..50 {
            bump_seq(&mut s);
            s.step();
        }
        assert_eq!(s.q(), here);
        assert_eq!(
            s.load_program(params()),
            Err(ArmSimError::SafetyStopped(SAFETY_STATUS_PROTECTIVE_STOP))
        );
        assert!(s.unlock_protective_stop());
        assert!(!s.unlock_protective_stop());
        s.load_program(params()).unwrap();
        assert_eq!(s.runtime_state(), RUNTIME_STATE_PLAYING);
        // Power off likewise.
        s.power_off();
        assert_eq!(s.robot_mode(), ROBOT_MODE_POWER_OFF);
        assert!(matches!(
            s.load_program(params()),
            Err(ArmSimError::NotRunning(3))
        ));
        s.power_on();
        s.load_program(params()).unwrap();
    }

    #[test]
    fn tcp_pose_matches_forward_kinematics() {
        let mut s = ArmSim::new(Q0, ArmSimConfig::default()).unwrap();
        // Before a program: TCP = flange.
        let flange = ur_pose_vector(&flange_pose(&Q0));
        assert_eq!(s.tcp_pose(), flange);
        s.load_program(params()).unwrap();
        let off = from_ur_pose_vector(TCP).unwrap();
        let want = ur_pose_vector(&(flange_pose(&Q0) * off));
        let (dp, dr) = pose_error(&want, &s.tcp_pose());
        assert!(dp < 1e-12 && dr < 1e-12);
        assert_eq!(
            s.tcp_pose(),
            ur_pose_vector(&Ur5e::new(off).tcp_pose(&s.q()))
        );
        // After motion too.
        servo_for(&mut s, [0.02, 0.0, 0.0], 100);
        let want = ur_pose_vector(&(flange_pose(&s.q()) * off));
        let (dp, dr) = pose_error(&want, &s.tcp_pose());
        assert!(dp < 1e-12 && dr < 1e-12);
    }

    #[test]
    fn inverse_kin_recovers_nearby_poses() {
        let s = ArmSim::new(Q0, ArmSimConfig::default()).unwrap();
        for k in 0..20 {
            let f = k as f64;
            let q_true: [f64; 6] =
                std::array::from_fn(|i| Q0[i] + 0.2 * (f * 0.7 + i as f64 * 1.3).sin());
            let target = flange_pose(&q_true);
            let q_near: [f64; 6] = std::array::from_fn(|i| q_true[i] + 0.05 * (f + i as f64).cos());
            let q = s.inverse_kin(&target, &q_near).expect("converges");
            let got = flange_pose(&q);
            assert!((got.translation.vector - target.translation.vector).norm() < 1e-6);
            assert!(got.rotation.angle_to(&target.rotation) < 1e-5);
            // The same branch as the one near which it started.
            for i in 0..6 {
                assert!((q[i] - q_true[i]).abs() < 1e-4, "{q:?} vs {q_true:?}");
            }
        }
        // Beyond reach.
        let far = Isometry3::translation(3.0, 0.0, 0.5);
        assert!(s.inverse_kin(&far, &Q0).is_none());
        assert!(s.inverse_kin(&far, &[f64::NAN; 6]).is_none());
    }

    #[test]
    fn unreachable_or_malformed_target_holds_and_flags() {
        let mut s = sim();
        let start = s.q();
        let mut far = s.tcp_pose();
        far[0] += 3.0;
        set_target(&mut s, far);
        s.set_input_int(COMMAND_REGISTER, Command::Servo as i32)
            .unwrap();
        for _ in 0..20 {
            bump_seq(&mut s);
            s.step();
        }
        assert!(s.target_unreachable());
        assert_eq!(s.q(), start);
        assert_eq!(s.program_status(), ProgramStatus::Running);
        s.set_input_double(TARGET_REGISTER, f64::NAN).unwrap();
        bump_seq(&mut s);
        s.step();
        assert!(s.target_unreachable());
        assert_eq!(s.q(), start);
        // A reachable target clears the flag.
        servo_for(&mut s, [0.01, 0.0, 0.0], 5);
        assert!(!s.target_unreachable());
    }

    #[test]
    fn registers_and_programs_from_text() {
        let mut s = ArmSim::new(Q0, ArmSimConfig::default()).unwrap();
        assert_eq!(s.program_status(), ProgramStatus::NotRunning);
        assert_eq!(s.runtime_state(), RUNTIME_STATE_STOPPED);
        assert_eq!(s.robot_mode(), ROBOT_MODE_RUNNING);
        assert_eq!(s.safety_status(), SAFETY_STATUS_NORMAL);
        s.set_input_double(47, 1.5).unwrap();
        assert_eq!(s.input_double(47), Some(1.5));
        assert_eq!(s.input_double(48), None);
        assert_eq!(
            s.set_input_double(48, 0.0),
            Err(ArmSimError::NoSuchRegister(48))
        );
        s.set_input_int(0, -3).unwrap();
        assert_eq!(s.input_int(0), Some(-3));
        assert!(s.set_input_int(usize::MAX, 1).is_err());
        assert_eq!(s.output_int(STATUS_REGISTER), Some(0));
        assert_eq!(s.output_int(100), None);
        // Without a program nothing moves.
        s.set_input_int(COMMAND_REGISTER, Command::Servo as i32)
            .unwrap();
        s.step();
        assert_eq!(s.q(), Q0);

        let text = crate::robot::urscript::servo_program(&params());
        s.load_script(&text).unwrap();
        assert_eq!(s.program_status(), ProgramStatus::Running);
        assert_eq!(s.program_params().map(|p| p.tcp_offset), Some(TCP));
        assert!(matches!(
            s.load_script("def other():\nend\n"),
            Err(ArmSimError::Program(ScriptError::NotServoProgram { .. }))
        ));
        let mut bad = params();
        bad.gain = 1.0;
        assert!(matches!(
            s.load_program(bad),
            Err(ArmSimError::Program(ScriptError::InvalidParam { .. }))
        ));
        // Bad configurations and joints are refused.
        let cfg = ArmSimConfig {
            period: 0.0,
            ..ArmSimConfig::default()
        };
        assert!(matches!(
            ArmSim::new(Q0, cfg),
            Err(ArmSimError::InvalidConfig {
                field: "period",
                ..
            })
        ));
        assert!(ArmSim::new([f64::NAN; 6], ArmSimConfig::default()).is_err());
    }
}

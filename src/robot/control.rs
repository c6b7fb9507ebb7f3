//! From policy chunks to a controller-rate target stream, and the safety rules around it.
//!
//! A chunk is H per-step actions per arm, each `[Δp (3), Δr (3), gripper]` in the arm's base frame
//! exactly as the training data defines them (`ingest::ur_track::arm_actions`): the TCP moves by
//! Δp and the flange orientation turns as R_{t+1} = exp(Δr) R_t, one step per data frame (30 Hz).
//! [`plan_chunk`] anchors the chunk at the TCP pose observed when its images were taken and
//! integrates it into absolute targets, clamping every step to the step limits and the workspace
//! box. [`ArmPlan::target_at`] interpolates the targets at any time (position linearly, rotation by
//! slerp), so the controller gets a smooth stream between policy steps. [`RateLimiter`] bounds
//! the commanded TCP speed at the controller rate across everything, chunk switches included.
//! [`Watchdog`] turns stale inputs into hold and then stop, and [`check_robot`] turns the
//! controller's reported modes into a stop with the cause.
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use crate::robot::ProgramStatus;
use crate::util::invalid::Invalid;

/// Action floats per arm: Δp (3), Δr (3), gripper.
pub const ACTION_PER_ARM: usize = 7;

/// Motion limits of one arm, in its base frame.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Limits {
    /// Workspace box corners (m): targets outside are clamped onto the box.
    pub workspace_min: [f64; 3],
    pub workspace_max: [f64; 3],
    /// Largest commanded TCP speed (m/s).
    pub max_speed: f64,
    /// Largest commanded rotation speed (rad/s).
    pub max_angular_speed: f64,
    /// Largest TCP translation per policy step (m).
    pub max_step: f64,
    /// Largest rotation per policy step (rad).
    pub max_step_rotation: f64,
}

impl Limits {
    /// Reject limits that cannot be honoured, naming the field.
    pub fn validate(&self) -> Result<(), Invalid> {
        for i in 0..3 {
            let (lo, hi) = (self.workspace_min[i], self.workspace_max[i]);
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Err(Invalid::new(
                    format!("workspace_min[{i}]"),
                    format!("workspace_min[{i}] = {lo} must be below workspace_max[{i}] = {hi}"),
                ));
            }
        }
        for (name, v) in [
            ("max_speed", self.max_speed),
            ("max_angular_speed", self.max_angular_speed),
            ("max_step", self.max_step),
            ("max_step_rotation", self.max_step_rotation),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(Invalid::new(
                    name,
                    format!("{name} must be a positive number (got {v})"),
                ));
            }
        }
        if self.max_speed > 1.0 {
            return Err(Invalid::new(
                "max_speed",
                format!(
                    "max_speed {} m/s is above 1 m/s, the limit fram-deploy accepts",
                    self.max_speed
                ),
            ));
        }
        Ok(())
    }

    /// `p` clamped onto the workspace box; `true` when it had to move.
    pub fn clamp_to_workspace(&self, p: &Vector3<f64>) -> (Vector3<f64>, bool) {
        let mut q = *p;
        for i in 0..3 {
            q[i] = q[i].clamp(self.workspace_min[i], self.workspace_max[i]);
        }
        (q, q != *p)
    }

    pub fn contains(&self, p: &Vector3<f64>) -> bool {
        (0..3).all(|i| p[i] >= self.workspace_min[i] - 1e-9 && p[i] <= self.workspace_max[i] + 1e-9)
    }
}

/// What a limit changed while planning.
#[derive(Debug, Clone, PartialEq)]
pub enum Clamp {
    Step { step: usize, wanted: f64 },
    StepRotation { step: usize, wanted: f64 },
    Workspace { step: usize },
}

/// One arm's targets for one chunk: TCP poses (base frame) at `t0 + (j + 1) · step_s`, anchored at
/// `start` (the TCP pose at `t0`, when the chunk's images were taken).
#[derive(Debug, Clone, PartialEq)]
pub struct ArmPlan {
    /// Seconds on the session clock.
    pub t0: f64,
    pub step_s: f64,
    pub start: Isometry3<f64>,
    pub poses: Vec<Isometry3<f64>>,
    /// Gripper closed at each step (the action's sign: + closed).
    pub closed: Vec<bool>,
}

/// Integrate one arm's H actions (`actions.len() == 7·H`) from the TCP pose `start`.
/// `tcp_offset` is flange → TCP: the rotation the actions turn is the flange's.
pub fn plan_chunk(
    start: &Isometry3<f64>,
    t0: f64,
    step_s: f64,
    actions: &[f32],
    tcp_offset: &Isometry3<f64>,
    limits: &Limits,
) -> (ArmPlan, Vec<Clamp>) {
    let mut clamps = Vec::new();
    let offset_rot = tcp_offset.rotation;
    let mut p = start.translation.vector;
    let mut flange_rot = start.rotation * offset_rot.inverse();
    let n = actions.len() / ACTION_PER_ARM;
    let mut poses = Vec::with_capacity(n);
    let mut closed = Vec::with_capacity(n);
    for (j, a) in actions.chunks_exact(ACTION_PER_ARM).enumerate() {
        let mut dp = Vector3::new(f64::from(a[0]), f64::from(a[1]), f64::from(a[2]));
        let mut dr = Vector3::new(f64::from(a[3]), f64::from(a[4]), f64::from(a[5]));
        if !dp.iter().chain(dr.iter()).all(|x| x.is_finite()) {
            dp = Vector3::zeros();
            dr = Vector3::zeros();
        }
        let len = dp.norm();
        if len > limits.max_step {
            clamps.push(Clamp::Step {
                step: j,
                wanted: len,
            });
            dp *= limits.max_step / len;
        }
        let ang = dr.norm();
        if ang > limits.max_step_rotation {
            clamps.push(Clamp::StepRotation {
                step: j,
                wanted: ang,
            });
            dr *= limits.max_step_rotation / ang;
        }
        let (q, moved) = limits.clamp_to_workspace(&(p + dp));
        if moved {
            clamps.push(Clamp::Workspace { step: j });
        }
        p = q;
        flange_rot = UnitQuaternion::from_scaled_axis(dr) * flange_rot;
        poses.push(Isometry3::from_parts(
            Translation3::from(p),
            flange_rot * offset_rot,
        ));
        closed.push(a[6] > 0.0);
    }
    (
        ArmPlan {
            t0,
            step_s,
            start: *start,
            poses,
            closed,
        },
        clamps,
    )
}

impl ArmPlan {
    /// The target at session time `t`: `start` before `t0`, interpolated between steps, the last
    /// pose after the end.
    pub fn target_at(&self, t: f64) -> Isometry3<f64> {
        let s = ((t - self.t0) / self.step_s).max(0.0);
        let i = s.floor() as usize;
        let w = s - i as f64;
        let at = |k: usize| -> Isometry3<f64> {
            if k == 0 {
                self.start
            } else {
                self.poses
                    .get(k - 1)
                    .or(self.poses.last())
                    .copied()
                    .unwrap_or(self.start)
            }
        };
        if i >= self.poses.len() {
            return at(self.poses.len());
        }
        at(i).lerp_slerp(&at(i + 1), w)
    }

    /// The gripper command in force at time `t` (the step being executed), if the plan has one.
    pub fn closed_at(&self, t: f64) -> Option<bool> {
        let s = ((t - self.t0) / self.step_s).max(0.0).floor() as usize;
        self.closed
            .get(s.min(self.closed.len().saturating_sub(1)))
            .copied()
    }

    /// Session time of the last step.
    #[cfg(test)]
    pub fn end(&self) -> f64 {
        self.t0 + self.poses.len() as f64 * self.step_s
    }
}

/// Bounds the commanded TCP speed at the controller rate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateLimiter {
    last: Isometry3<f64>,
}

impl RateLimiter {
    /// Starts at the arm's current pose.
    pub fn new(current: Isometry3<f64>) -> Self {
        Self { last: current }
    }

    pub fn last(&self) -> &Isometry3<f64> {
        &self.last
    }

    /// Restart from a measured pose (after a hold).
    pub fn reset(&mut self, current: Isometry3<f64>) {
        self.last = current;
    }

    /// The next command toward `target` after `dt` seconds: at most `max_speed · dt` of
    /// translation and `max_angular_speed · dt` of rotation from the last command, inside the
    /// workspace box.
    pub fn step(&mut self, target: &Isometry3<f64>, dt: f64, limits: &Limits) -> Isometry3<f64> {
        let (goal, _) = limits.clamp_to_workspace(&target.translation.vector);
        let from = self.last.translation.vector;
        let d = goal - from;
        let max = limits.max_speed * dt;
        let p = if d.norm() > max {
            from + d * (max / d.norm())
        } else {
            goal
        };
        let r0 = self.last.rotation;
        let angle = r0.angle_to(&target.rotation);
        let max_a = limits.max_angular_speed * dt;
        let r = if angle > max_a {
            r0.try_slerp(&target.rotation, max_a / angle, 1e-9)
                .unwrap_or(target.rotation)
        } else {
            target.rotation
        };
        self.last = Isometry3::from_parts(Translation3::from(p), r);
        self.last
    }
}

/// When stale inputs hold and when they stop the arms.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WatchdogConfig {
    /// Age (s) of the newest camera frame, arm state or policy output after which the arms hold.
    pub hold_after_s: f64,
    /// Age (s) after which the session stops.
    pub stop_after_s: f64,
}

/// What the watchdog says.
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    Run,
    Hold(String),
    Stop(String),
}

/// Ages of the inputs the arms depend on.
#[derive(Debug, Clone, Default)]
pub struct Watchdog {
    /// (what, session time of the newest sample).
    pub inputs: Vec<(String, f64)>,
}

impl Watchdog {
    pub fn feed(&mut self, what: &str, t: f64) {
        match self.inputs.iter_mut().find(|(w, _)| w == what) {
            Some(e) => e.1 = e.1.max(t),
            None => self.inputs.push((what.to_owned(), t)),
        }
    }

    /// The verdict at session time `now`: the oldest input decides.
    pub fn assess(&self, now: f64, cfg: &WatchdogConfig) -> Verdict {
        let Some((what, t)) = self
            .inputs
            .iter()
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .cloned()
        else {
            return Verdict::Hold("no inputs yet".into());
        };
        let age = now - t;
        if age > cfg.stop_after_s {
            Verdict::Stop(format!(
                "{what} is {age:.3} s old (stop after {} s)",
                cfg.stop_after_s
            ))
        } else if age > cfg.hold_after_s {
            Verdict::Hold(format!(
                "{what} is {age:.3} s old (hold after {} s)",
                cfg.hold_after_s
            ))
        } else {
            Verdict::Run
        }
    }
}

/// RTDE `robot_mode` RUNNING.
pub const ROBOT_MODE_RUNNING: i32 = 7;
/// RTDE `safety_status` NORMAL (e-Series numbering; 2 is REDUCED, also allowed).
pub const SAFETY_NORMAL: i32 = 1;
pub const SAFETY_REDUCED: i32 = 2;

/// The controller state that ends a session, as a message naming the cause.
pub fn check_robot(
    arm: &str,
    robot_mode: i32,
    safety_status: i32,
    program: Option<ProgramStatus>,
) -> Result<(), String> {
    if safety_status != SAFETY_NORMAL && safety_status != SAFETY_REDUCED {
        let what = match safety_status {
            3 => "protective stop",
            4 => "recovery mode",
            5 => "safeguard stop",
            6 => "system emergency stop",
            7 => "robot emergency stop",
            8 => "violation",
            9 => "fault",
            10 => "automatic-mode safeguard stop",
            11 => "system three-position enabling stop",
            _ => "an unknown safety state",
        };
        return Err(format!(
            "{arm}: the controller reports {what} (safety_status {safety_status})"
        ));
    }
    if robot_mode != ROBOT_MODE_RUNNING {
        return Err(format!(
            "{arm}: robot_mode changed to {robot_mode} (expected {ROBOT_MODE_RUNNING}, RUNNING)"
        ));
    }
    match program {
        Some(ProgramStatus::Running) | None => Ok(()),
        Some(ProgramStatus::StoppedByWatchdog) => Err(format!(
            "{arm}: the servo program's watchdog stopped the arm (targets stopped arriving)"
        )),
        Some(ProgramStatus::StoppedByCommand) => {
            Err(format!("{arm}: the servo program was stopped"))
        }
        Some(ProgramStatus::NotRunning) => Err(format!(
            "{arm}: the servo program is not running (stopped on the teach pendant?)"
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> Limits {
        Limits {
            workspace_min: [-0.8, -0.8, 0.0],
            workspace_max: [0.8, 0.8, 0.8],
            max_speed: 0.25,
            max_angular_speed: 1.0,
            max_step: 0.02,
            max_step_rotation: 0.1,
        }
    }

    fn start() -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(0.4, 0.1, 0.3),
            UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.3),
        )
    }

    #[test]
    fn chunks_integrate_the_training_action_convention() {
        // Actions made from a track by the labeller's own function integrate back to it.
        let offset = Isometry3::translation(0.0, 0.0, 0.16);
        let flanges: Vec<Isometry3<f64>> = (0..17)
            .map(|j| {
                let t = j as f64;
                Isometry3::from_parts(
                    Translation3::new(0.4 + 0.004 * t, 0.1 - 0.002 * t, 0.4 - 0.003 * t),
                    UnitQuaternion::from_euler_angles(
                        std::f64::consts::PI - 0.01 * t,
                        0.02 * t,
                        0.3,
                    ),
                )
            })
            .collect();
        let track = crate::ingest::ur_track::flange_track(
            &Isometry3::identity(),
            &flanges,
            &offset,
            &[false; 17],
            0.085,
        );
        let acts = crate::ingest::ur_track::arm_actions(&track, &Isometry3::identity());
        let flat: Vec<f32> = acts[..16].iter().flatten().map(|x| *x as f32).collect();
        let tcp0 = flanges[0] * offset;
        let (plan, clamps) = plan_chunk(&tcp0, 0.0, 1.0 / 30.0, &flat, &offset, &limits());
        assert!(clamps.is_empty(), "{clamps:?}");
        for (j, p) in plan.poses.iter().enumerate() {
            let want = flanges[j + 1] * offset;
            assert!((p.translation.vector - want.translation.vector).norm() < 1e-6);
            assert!(p.rotation.angle_to(&want.rotation) < 1e-6, "step {j}");
        }
        assert!(plan.closed.iter().all(|c| !c));
    }

    #[test]
    fn steps_and_workspace_are_clamped() {
        let mut acts = vec![0f32; 7 * 4];
        acts[0] = 0.5; // 50 cm in one step
        acts[7 + 5] = 1.0; // 1 rad in one step
        acts[14 + 2] = -0.019; // fine
        acts[21 + 2] = -0.019;
        let low = Isometry3::translation(0.4, 0.1, 0.02);
        let (plan, clamps) = plan_chunk(&low, 0.0, 0.1, &acts, &Isometry3::identity(), &limits());
        assert!(clamps.contains(&Clamp::Step {
            step: 0,
            wanted: 0.5f32 as f64
        }));
        assert!(matches!(clamps[1], Clamp::StepRotation { step: 1, .. }));
        assert!(clamps
            .iter()
            .any(|c| matches!(c, Clamp::Workspace { step: 3 })));
        assert!((plan.poses[0].translation.x - 0.42).abs() < 1e-9);
        assert!((plan.poses[1].rotation.angle() - 0.1).abs() < 1e-6);
        assert!(plan
            .poses
            .iter()
            .all(|p| limits().contains(&p.translation.vector)));
        assert_eq!(plan.poses[3].translation.z, 0.0);
        // Non-finite actions do not move the arm.
        let nan = vec![f32::NAN; 7];
        let (p, _) = plan_chunk(&low, 0.0, 0.1, &nan, &Isometry3::identity(), &limits());
        assert_eq!(p.poses[0].translation, low.translation);
    }

    #[test]
    fn targets_interpolate_between_steps_and_hold_after_the_end() {
        let acts: Vec<f32> = (0..3)
            .flat_map(|_| [0.01f32, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
            .collect();
        let (plan, _) = plan_chunk(
            &start(),
            10.0,
            0.1,
            &acts,
            &Isometry3::identity(),
            &limits(),
        );
        let x = |t: f64| plan.target_at(t).translation.x;
        assert!((x(9.0) - 0.4).abs() < 1e-12);
        assert!((x(10.05) - 0.405).abs() < 1e-9);
        assert!((x(10.25) - 0.425).abs() < 1e-9);
        assert!((x(11.0) - 0.43).abs() < 1e-9);
        assert_eq!(plan.closed_at(10.15), Some(true));
        assert!((plan.end() - 10.3).abs() < 1e-12);
    }

    #[test]
    fn the_rate_limiter_bounds_speed_across_a_jump() {
        let l = limits();
        let mut r = RateLimiter::new(start());
        let far =
            Isometry3::from_parts(Translation3::new(0.6, 0.1, 0.3), UnitQuaternion::identity());
        let dt = 0.002;
        let mut prev = start();
        for _ in 0..2000 {
            let c = r.step(&far, dt, &l);
            let v = (c.translation.vector - prev.translation.vector).norm() / dt;
            assert!(v <= l.max_speed + 1e-9, "{v}");
            assert!(prev.rotation.angle_to(&c.rotation) / dt <= l.max_angular_speed + 1e-6);
            prev = c;
        }
        assert!((prev.translation.vector - far.translation.vector).norm() < 1e-9);
        // Targets outside the box are clamped onto it.
        let out = Isometry3::translation(2.0, 0.0, -1.0);
        let mut r = RateLimiter::new(Isometry3::translation(0.79, 0.0, 0.01));
        let c = r.step(&out, 1.0, &l);
        assert_eq!(c.translation.vector, Vector3::new(0.8, 0.0, 0.0));
    }

    #[test]
    fn the_watchdog_holds_then_stops_on_the_oldest_input() {
        let cfg = WatchdogConfig {
            hold_after_s: 0.2,
            stop_after_s: 1.0,
        };
        let mut w = Watchdog::default();
        assert!(matches!(w.assess(0.0, &cfg), Verdict::Hold(_)));
        w.feed("left camera", 1.0);
        w.feed("right state", 1.0);
        assert_eq!(w.assess(1.1, &cfg), Verdict::Run);
        w.feed("left camera", 1.5);
        match w.assess(1.5, &cfg) {
            Verdict::Hold(m) => assert!(m.contains("right state"), "{m}"),
            v => panic!("{v:?}"),
        }
        match w.assess(2.1, &cfg) {
            Verdict::Stop(m) => assert!(m.contains("right state"), "{m}"),
            v => panic!("{v:?}"),
        }
    }

    #[test]
    fn controller_states_that_end_a_session_name_the_cause() {
        assert!(check_robot("left", 7, 1, Some(ProgramStatus::Running)).is_ok());
        let e = check_robot("left", 7, 3, Some(ProgramStatus::Running)).unwrap_err();
        assert!(
            e.contains("protective stop") && e.starts_with("left"),
            "{e}"
        );
        let e = check_robot("right", 5, 1, None).unwrap_err();
        assert!(e.contains("robot_mode"), "{e}");
        let e = check_robot("right", 7, 1, Some(ProgramStatus::StoppedByWatchdog)).unwrap_err();
        assert!(e.contains("watchdog"), "{e}");
    }

    #[test]
    fn limits_validate_names_the_field() {
        let mut l = limits();
        assert!(l.validate().is_ok());
        l.max_speed = 2.0;
        assert_eq!(l.validate().unwrap_err().setting, "max_speed");
        let mut l = limits();
        l.workspace_min[2] = 1.0;
        assert!(l
            .validate()
            .unwrap_err()
            .message
            .contains("workspace_min[2]"));
    }
}

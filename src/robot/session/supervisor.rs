//! The supervisor (the session's calling thread): the watchdog (stale frames, states or policy
//! output → hold, then stop), the controllers' modes (protective stop, emergency stop, mode
//! changes, the servo program's own watchdog), Ctrl-C and the duration. When it decides to stop,
//! it tells every loop.
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use super::shared::{lock, Shared};
use super::StopCause;
use crate::data::recording_layout::Arm;
use crate::robot::control::{check_robot, Verdict, Watchdog, WatchdogConfig};

pub(super) struct Supervisor<'a> {
    pub arms: &'a [Arm],
    pub watchdog: &'a WatchdogConfig,
    pub duration_s: Option<f64>,
    /// Ctrl-C / SIGTERM.
    pub interrupt: &'a AtomicBool,
}

impl Supervisor<'_> {
    /// Watches until something ends the session, then stops every loop (hold first) and notes
    /// when the stop began in `stop_started`: why the session ended. A loop's fault outranks
    /// what the supervisor saw.
    pub fn run(&self, shared: &Shared, stop_started: &Mutex<Option<Instant>>) -> StopCause {
        let watched = self.watch(shared);
        let first_error = lock(&shared.errors).first().cloned();
        let cause = first_error.map_or(watched, StopCause::Fault);
        *lock(stop_started) = Some(Instant::now());
        shared.hold.store(true, Ordering::SeqCst);
        shared.stop.store(true, Ordering::SeqCst);
        shared.event(&format!("stopping: {cause:?}"));
        cause
    }

    /// Every 5 ms: the stop conditions, the controllers' modes, the watchdog's verdict.
    fn watch(&self, shared: &Shared) -> StopCause {
        let mut wd = Watchdog::default();
        loop {
            std::thread::sleep(Duration::from_millis(5));
            let now = shared.now();
            if shared.stopping() {
                return StopCause::Finished; // a loop failed: its error is the cause
            }
            if self.interrupt.load(Ordering::SeqCst) {
                return StopCause::Interrupted;
            }
            if self.duration_s.is_some_and(|d| now >= d) {
                return StopCause::Finished;
            }
            let mut fault = None;
            for (i, a) in self.arms.iter().enumerate() {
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
            // The policy is stale when its newest plan has run out: its age counts from the
            // plan's last step. Before the first chunk the arms hold (no plan), whatever the age.
            if let Some(t) = *lock(&shared.policy_t) {
                wd.feed("policy output", t);
            }
            if let Some(f) = fault {
                return StopCause::Fault(f);
            }
            match wd.assess(now, self.watchdog) {
                Verdict::Run => shared.hold.store(false, Ordering::SeqCst),
                Verdict::Hold(_) => shared.hold.store(true, Ordering::SeqCst),
                Verdict::Stop(m) => return StopCause::Fault(format!("watchdog: {m}")),
            }
        }
    }
}

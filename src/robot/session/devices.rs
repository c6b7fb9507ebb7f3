//! The camera and gripper loops of one arm: the camera keeps the newest frame, already cropped
//! and resized as in the training data; the gripper sends the plan's command when it changes.
use std::time::{Duration, Instant};

use super::shared::{lock, LatestFrame, Shared};
use crate::robot::camera::{policy_image, CameraError, FrameSource};
use crate::robot::robotiq::Gripper;

/// One arm's camera loop.
pub(super) struct CameraLoop<'a> {
    pub index: usize,
    /// The arm's view name, for messages.
    pub name: &'a str,
    /// Side of the square crop the policy sees.
    pub image_size: u32,
    pub source: Box<dyn FrameSource>,
}

impl CameraLoop<'_> {
    /// Publishes (and records) frames until the session stops or the source ends.
    pub fn run(mut self, shared: &Shared) {
        let i = self.index;
        let mut seq = 0u64;
        while !shared.stopping() {
            match self.source.next_frame(Duration::from_millis(500)) {
                Ok(f) => {
                    let captured = Instant::now();
                    let t = shared.now();
                    let image = policy_image(&f.image, self.image_size);
                    let stamp = shared.stamp_ns();
                    shared.record(|r| r.image(i, stamp, &f.image).map_err(|e| e.to_string()));
                    seq += 1;
                    *lock(&shared.frames[i]) = Some(LatestFrame {
                        image,
                        t,
                        captured,
                        seq,
                    });
                }
                // The watchdog turns missing frames into hold, then stop.
                Err(CameraError::Timeout { .. }) => continue,
                // An error that will not go away (end of a replay, unplugged device) ends it.
                Err(e) => {
                    shared.event(&format!("{} camera: {e}", self.name));
                    break;
                }
            }
        }
    }
}

/// One arm's gripper loop.
pub(super) struct GripperLoop<'a> {
    pub index: usize,
    /// The arm's view name, for messages.
    pub name: &'a str,
    /// The policy step (s): the loop polls at twice its rate.
    pub step_s: f64,
    /// Record the commands, send none.
    pub dry: bool,
    pub gripper: Gripper,
}

impl GripperLoop<'_> {
    /// Sends the plan's gripper command whenever it changes, until the session stops.
    pub fn run(mut self, shared: &Shared) {
        let i = self.index;
        let mut last: Option<bool> = None;
        while !shared.stopping() {
            std::thread::sleep(Duration::from_secs_f64(self.step_s / 2.0));
            if shared.holding() {
                continue;
            }
            let want = lock(&shared.plans[i])
                .as_ref()
                .and_then(|(_, p, _)| p.closed_at(shared.now()));
            let Some(closed) = want else { continue };
            if last == Some(closed) {
                continue;
            }
            last = Some(closed);
            let stamp = shared.stamp_ns();
            shared.record(|r| r.gripper(i, stamp, closed).map_err(|e| e.to_string()));
            if !self.dry {
                if let Err(e) = self.gripper.command(closed) {
                    shared.fail(format!("{}: gripper: {e}", self.name));
                }
            }
        }
    }
}

//! From a dual-arm UR5e recording's time series to what the label generator and the trainer need,
//! on the camera timeline: resampling of joint states (linear or nearest, with a maximum gap),
//! gripper commands held until the next one, segmentation where data is missing, each arm's
//! EE track (forward kinematics in the common world frame), the 10-D per-arm state and the per-step
//! EE-delta actions with gripper commands.
use nalgebra::{Isometry3, UnitQuaternion, Vector3};

use crate::geometry::rotation::to_axis_angle;
use crate::label::EeTrack;

/// Samples of one signal: (time ns, value), in time order.
pub type Series<T> = [(i64, T)];

/// How a sample is picked at a time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pick {
    Nearest,
    Linear,
}

/// The joint vector at time `t`: `Nearest` takes the closest sample if it is within `max_gap`;
/// `Linear` interpolates between the samples around `t`, each within `max_gap` of it (a sample
/// exactly at `t` is used as is). `None` where the data does not cover `t`.
pub fn joints_at(s: &Series<[f64; 6]>, t: i64, max_gap: i64, pick: Pick) -> Option<[f64; 6]> {
    sample_at(s, t, max_gap, pick, |a, b, w| {
        std::array::from_fn(|j| a[j] + w * (b[j] - a[j]))
    })
}

/// The sample nearest `t`, if within `max_gap` (ties go to the earlier one).
pub fn nearest_at<T: Copy>(s: &Series<T>, t: i64, max_gap: i64) -> Option<T> {
    sample_at(s, t, max_gap, Pick::Nearest, |a, _, _| *a)
}

/// The sample of `s` at time `t` as [`joints_at`] picks it, with `lerp(a, b, w)` between the
/// samples around `t`.
fn sample_at<T: Copy>(
    s: &Series<T>,
    t: i64,
    max_gap: i64,
    pick: Pick,
    lerp: impl Fn(&T, &T, f64) -> T,
) -> Option<T> {
    let i = s.partition_point(|(ts, _)| *ts < t); // first sample at or after t
    let after = s.get(i);
    let before = i.checked_sub(1).and_then(|j| s.get(j));
    if let Some((ta, qa)) = after {
        if *ta == t {
            return Some(*qa);
        }
    }
    match pick {
        Pick::Nearest => {
            let best = match (before, after) {
                (Some(b), Some(a)) => {
                    if t - b.0 <= a.0 - t {
                        b
                    } else {
                        a
                    }
                }
                (Some(b), None) => b,
                (None, Some(a)) => a,
                (None, None) => return None,
            };
            ((best.0 - t).abs() <= max_gap).then_some(best.1)
        }
        Pick::Linear => {
            let (b, a) = (before?, after?);
            if t - b.0 > max_gap || a.0 - t > max_gap {
                return None;
            }
            let w = (t - b.0) as f64 / (a.0 - b.0) as f64;
            Some(lerp(&b.1, &a.1, w))
        }
    }
}

/// The last command at or before `t` (commands hold until the next one).
pub fn held<T: Copy>(s: &Series<T>, t: i64) -> Option<T> {
    let i = s.partition_point(|(ts, _)| *ts <= t);
    i.checked_sub(1).map(|j| s[j].1)
}

/// Maximal runs of consecutive `true` frames with at least `min_len` frames, as index ranges.
pub fn segments(ok: &[bool], min_len: usize) -> Vec<std::ops::Range<usize>> {
    let mut out = Vec::new();
    let mut start = None;
    for (i, &g) in ok.iter().chain(std::iter::once(&false)).enumerate() {
        match (g, start) {
            (true, None) => start = Some(i),
            (false, Some(s)) => {
                if i - s >= min_len.max(1) {
                    out.push(s..i);
                }
                start = None;
            }
            _ => {}
        }
    }
    out
}

/// One arm's track in the world frame: the TCP position (EE origin) and the flange orientation
/// (the frame the orientation labels and the state use), from joint vectors by forward
/// kinematics; the gripper command in ±1 (+1 closed) and the opening (m). (The job takes
/// [`flange_track`] directly; this is its joint-space form for the tests.)
#[cfg(test)]
pub fn arm_track(
    robot: &crate::geometry::Ur5e,
    world_from_base: &Isometry3<f64>,
    joints: &[[f64; 6]],
    closed: &[bool],
    open_width: f64,
) -> EeTrack {
    let flanges: Vec<Isometry3<f64>> = joints.iter().map(|q| robot.flange_pose(q)).collect();
    flange_track(
        world_from_base,
        &flanges,
        robot.tcp_offset(),
        closed,
        open_width,
    )
}

/// One arm's track in the world frame from flange poses in the arm's base frame (from joints or from recorded TCP
/// poses) and the flange → TCP offset.
pub fn flange_track(
    world_from_base: &Isometry3<f64>,
    base_from_flange: &[Isometry3<f64>],
    tcp_offset: &Isometry3<f64>,
    closed: &[bool],
    open_width: f64,
) -> EeTrack {
    let n = base_from_flange.len();
    let mut t = EeTrack {
        pos: Vec::with_capacity(n),
        rot: Vec::with_capacity(n),
        gripper_cmd: Vec::with_capacity(n),
        gripper_opening: Vec::with_capacity(n),
    };
    for (f, c) in base_from_flange.iter().zip(closed) {
        let flange = world_from_base * f;
        let tcp = flange * tcp_offset;
        t.pos.push(tcp.translation.vector);
        t.rot.push(flange.rotation);
        t.gripper_cmd.push(if *c { 1.0 } else { -1.0 });
        t.gripper_opening.push(if *c { 0.0 } else { open_width });
    }
    t
}

/// The pose at time `t` from time-stamped poses, picked as [`joints_at`] picks joints: `Linear`
/// interpolates the position and slerps the orientation.
pub fn pose_at(
    s: &Series<Isometry3<f64>>,
    t: i64,
    max_gap: i64,
    pick: Pick,
) -> Option<Isometry3<f64>> {
    sample_at(s, t, max_gap, pick, |a, b, w| a.lerp_slerp(b, w))
}

/// Per-step actions of one arm, 7 values per frame in the arm's base frame: the TCP translation
/// to the next frame (3), the rotation to the next frame as axis-angle of R_{t+1} R_tᵀ (3), and
/// the gripper command (±1) at t. The last frame has a zero motion.
pub fn arm_actions(track: &EeTrack, world_from_base: &Isometry3<f64>) -> Vec<[f64; 7]> {
    let base_rot: UnitQuaternion<f64> = world_from_base.rotation;
    let n = track.pos.len();
    (0..n)
        .map(|i| {
            let j = (i + 1).min(n - 1);
            let dp: Vector3<f64> = base_rot.inverse() * (track.pos[j] - track.pos[i]);
            let r_i = base_rot.inverse() * track.rot[i];
            let r_j = base_rot.inverse() * track.rot[j];
            let dr = to_axis_angle(&(r_j * r_i.inverse()).to_rotation_matrix());
            [dp.x, dp.y, dp.z, dr[0], dr[1], dr[2], track.gripper_cmd[i]]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Ur5e;

    const MS: i64 = 1_000_000;

    #[test]
    fn linear_resampling_interpolates_within_the_gap_and_refuses_beyond() {
        let s = [(0, [0.0; 6]), (10 * MS, [1.0; 6]), (100 * MS, [2.0; 6])];
        let q = joints_at(&s, 4 * MS, 20 * MS, Pick::Linear).expect("covered");
        assert!((q[0] - 0.4).abs() < 1e-12);
        assert_eq!(joints_at(&s, 10 * MS, 1, Pick::Linear), Some([1.0; 6]));
        // 50 ms from either neighbour with a 20 ms limit: a gap.
        assert_eq!(joints_at(&s, 55 * MS, 20 * MS, Pick::Linear), None);
        // Before the first / after the last sample.
        assert_eq!(joints_at(&s, -MS, 20 * MS, Pick::Linear), None);
        assert_eq!(joints_at(&s, 101 * MS, 20 * MS, Pick::Linear), None);
        // Nearest takes the closer sample, within the limit.
        assert_eq!(
            joints_at(&s, 6 * MS, 20 * MS, Pick::Nearest),
            Some([1.0; 6])
        );
        assert_eq!(
            joints_at(&s, 101 * MS, 20 * MS, Pick::Nearest),
            Some([2.0; 6])
        );
        assert_eq!(joints_at(&s, 55 * MS, 20 * MS, Pick::Nearest), None);
        assert_eq!(joints_at(&[], 0, 20 * MS, Pick::Nearest), None);
    }

    #[test]
    fn commands_hold_until_the_next_one() {
        let s = [(10, true), (20, false)];
        assert_eq!(held(&s, 5), None);
        assert_eq!(held(&s, 10), Some(true));
        assert_eq!(held(&s, 19), Some(true));
        assert_eq!(held(&s, 25), Some(false));
    }

    #[test]
    fn segments_split_at_missing_frames_and_drop_short_runs() {
        let ok = [true, true, false, true, false, true, true, true];
        assert_eq!(segments(&ok, 2), vec![0..2, 5..8]);
        assert_eq!(segments(&ok, 1), vec![0..2, 3..4, 5..8]);
        assert!(segments(&[false, false], 1).is_empty());
    }

    #[test]
    fn tracks_follow_forward_kinematics_in_the_world_frame() {
        let robot = Ur5e::new(Isometry3::translation(0.0, 0.0, 0.1));
        let base = Isometry3::translation(0.0, 0.5, 0.0);
        let q0 = [
            0.0,
            -std::f64::consts::FRAC_PI_2,
            0.0,
            -std::f64::consts::FRAC_PI_2,
            0.0,
            0.0,
        ];
        let mut q1 = q0;
        q1[0] = 0.1;
        let t = arm_track(&robot, &base, &[q0, q1], &[false, true], 0.085);
        let expect = (base * robot.flange_pose(&q0) * robot.tcp_offset())
            .translation
            .vector;
        assert!((t.pos[0] - expect).norm() < 1e-12);
        assert_eq!(t.gripper_cmd, vec![-1.0, 1.0]);
        assert_eq!(t.gripper_opening, vec![0.085, 0.0]);
        // Turning the base joint by 0.1 rad turns the EE about the base z by 0.1 rad.
        let a = arm_actions(&t, &base);
        assert_eq!(a.len(), 2);
        assert!(
            (a[0][5] - 0.1).abs() < 1e-9 && a[0][3].abs() < 1e-9,
            "{:?}",
            a[0]
        );
        let dp = Vector3::new(a[0][0], a[0][1], a[0][2]);
        assert!(
            (dp - (t.pos[1] - t.pos[0])).norm() < 1e-12,
            "pure translation of the base"
        );
        assert_eq!(&a[1][..6], &[0.0; 6]);
        assert_eq!(a[1][6], 1.0);
    }
}

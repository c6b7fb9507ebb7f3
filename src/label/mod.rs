//! The paper's trajectory-label generator (§III-C). For every frame t of a demonstration and
//! every view: split into subtasks at gripper switches, take the interval [t, e(t)], fit a
//! knot-constrained piecewise cubic B-spline to the EE positions in the base frame, sample K points
//! at equal arc length, interpolate the orientation at each sample's time, and project position and
//! EE axis tips with the camera *at time t*.
//!
//! Each label point is ẑ_{t,k} = [u, v, d, Δu_x, Δv_x, Δu_y, Δv_y, Δu_z, Δv_z]: normalised image
//! coordinates (upright image, `grid_sample(align_corners=False)`), depth (m), and the image-space
//! offsets of the projected tips of the EE x, y and z axes (`axis_length` from the origin).
//! A point is valid when its origin and its three axis tips are in front of the camera (d > d_min)
//! and within the off-axis limit; invalid points keep their computed values.
//!
//! The submodules are crate-private; what users need is re-exported here: the generator
//! ([`label_demo`], [`LabelConfig`], [`Scene`]), the `fram-label libero` job ([`label_file`]) and
//! the one label writer both jobs use ([`write_label_file`]), the previews, and e(t)'s gripper
//! switches.
pub(crate) mod job;
pub(crate) mod preview;
pub(crate) mod scene;
pub(crate) mod spline;
pub(crate) mod subtask;

use nalgebra::{Point3, UnitQuaternion, Vector3};
use rayon::prelude::*;

use crate::data::labels_file::{DemoLabels, ViewLabels};
use crate::geometry::rotation::interpolate_quaternions;
use crate::geometry::Validity;
pub use job::{
    count_demos, label_file, label_header, track_from_poses, write_label_file, FileSummary,
    JobError, JobSettings, LabelledFile,
};
pub use preview::{render_frame, write_previews};
pub use scene::{camera_for_view, RobotNames, Scene, ViewCamera, ViewMount};
use spline::PiecewiseCubic;
pub use spline::SplineError;
pub use subtask::{interval_ends, switch_frames};

use crate::geometry::layout::{state_vector, POINT_DIM, STATE_DIM};

/// Parameters of the label generator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LabelConfig {
    /// Points per trajectory, K.
    pub k: usize,
    /// Action chunk length H: the interval is never shorter than H frames.
    pub horizon: usize,
    /// Length (m) of the EE axes whose projected tips give the orientation offsets.
    pub axis_length: f64,
    /// Which projected points count in the loss.
    pub validity: Validity,
    /// Target spacing (frames) of the B-spline's interior knots.
    pub knot_spacing: f64,
    /// Weight of the control-point second-difference penalty of the spline fit.
    pub smoothing: f64,
    /// Path length (m) under which an interval counts as motionless (K copies of the current point).
    pub min_motion: f64,
}

impl Default for LabelConfig {
    fn default() -> Self {
        Self {
            k: 16,
            horizon: 16,
            axis_length: 0.05,
            validity: Validity::default(),
            knot_spacing: 8.0,
            smoothing: 1e-4,
            min_motion: 1e-6,
        }
    }
}

impl LabelConfig {
    /// Reject settings the generator cannot honour, naming the setting (as on the command line).
    pub fn validate(&self) -> Result<(), LabelError> {
        let bad = |m: String| Err(LabelError::BadConfig(m));
        let positive = |x: f64| x.is_finite() && x > 0.0;
        if self.k < 2 {
            return bad(format!("--k must be at least 2 (got {})", self.k));
        }
        if self.horizon < 1 {
            return bad("--horizon must be at least 1".into());
        }
        if !positive(self.axis_length) {
            return bad(format!(
                "--axis-length must be > 0 m (got {})",
                self.axis_length
            ));
        }
        if !positive(self.knot_spacing) {
            return bad(format!(
                "--knot-spacing must be > 0 frames (got {})",
                self.knot_spacing
            ));
        }
        if !(self.validity.d_min.is_finite() && self.validity.d_min >= 0.0) {
            return bad(format!(
                "--d-min must be ≥ 0 m (got {})",
                self.validity.d_min
            ));
        }
        let a = self.validity.max_off_axis_deg;
        if !(a.is_finite() && a > 0.0 && a < 90.0) {
            return bad(format!(
                "--max-off-axis must be in (0, 90) degrees (got {a})"
            ));
        }
        if !(positive(self.smoothing) && self.min_motion.is_finite() && self.min_motion >= 0.0) {
            return bad("smoothing must be > 0 and min_motion ≥ 0".into());
        }
        Ok(())
    }
}

/// Errors of the generator.
#[derive(Debug, thiserror::Error)]
pub enum LabelError {
    #[error("invalid label setting: {0}")]
    BadConfig(String),
    #[error("frame {frame}: spline fit failed: {source}")]
    Spline {
        frame: usize,
        #[source]
        source: SplineError,
    },
    #[error("the EE track has inconsistent lengths: {0}")]
    Lengths(String),
}

/// The end-effector track of one demonstration, in the world frame.
#[derive(Debug, Clone)]
pub struct EeTrack {
    /// EE origin (grip site) per frame.
    pub pos: Vec<Vector3<f64>>,
    /// EE (hand) orientation per frame.
    pub rot: Vec<UnitQuaternion<f64>>,
    /// Gripper command per frame (sign: + closed, − open).
    pub gripper_cmd: Vec<f64>,
    /// Gripper opening per frame (m).
    pub gripper_opening: Vec<f64>,
}

impl EeTrack {
    fn frames(&self) -> usize {
        self.pos.len()
    }
}

/// Label every frame of a demo. Frames are processed in parallel.
pub fn label_demo(
    name: &str,
    track: &EeTrack,
    scene: &Scene,
    cfg: &LabelConfig,
) -> Result<DemoLabels, LabelError> {
    cfg.validate()?;
    let t_len = track.frames();
    if track.rot.len() != t_len
        || track.gripper_cmd.len() != t_len
        || track.gripper_opening.len() != t_len
    {
        return Err(LabelError::Lengths(format!(
            "pos {}, rot {}, gripper_cmd {}, gripper_opening {}",
            t_len,
            track.rot.len(),
            track.gripper_cmd.len(),
            track.gripper_opening.len()
        )));
    }
    let base_from_world = scene.world_from_base.inverse();
    let pos_base: Vec<Vector3<f64>> = track
        .pos
        .iter()
        .map(|p| base_from_world.transform_point(&Point3::from(*p)).coords)
        .collect();
    let switches = subtask::switch_frames(&track.gripper_cmd);
    let ends = subtask::interval_ends(t_len, &switches, cfg.horizon);
    let nv = scene.views.len();
    let per_frame: Vec<Vec<ViewLabels>> = (0..t_len)
        .into_par_iter()
        .map(|t| label_frame(t, ends[t], &switches, track, &pos_base, scene, cfg))
        .collect::<Result<_, _>>()?;
    let mut views: Vec<ViewLabels> = (0..nv)
        .map(|_| ViewLabels {
            points: Vec::with_capacity(t_len * cfg.k * POINT_DIM),
            valid: Vec::with_capacity(t_len * cfg.k),
        })
        .collect();
    for frame in per_frame {
        for (all, one) in views.iter_mut().zip(frame) {
            all.points.extend(one.points);
            all.valid.extend(one.valid);
        }
    }
    let mut state = Vec::with_capacity(t_len * STATE_DIM);
    for ((p, q), opening) in track.pos.iter().zip(&track.rot).zip(&track.gripper_opening) {
        state.extend(state_vector(&scene.world_from_base, p, q, *opening));
    }
    Ok(DemoLabels {
        name: name.to_owned(),
        frames: t_len,
        views,
        state,
        interval_end: ends.iter().map(|e| *e as i32).collect(),
    })
}

/// Sample times and base-frame positions of the K label points of frame t.
pub fn sample_interval(
    t: usize,
    end: usize,
    switches: &[usize],
    pos_base: &[Vector3<f64>],
    cfg: &LabelConfig,
) -> Result<(Vec<f64>, Vec<Vector3<f64>>), LabelError> {
    let still = || (vec![t as f64; cfg.k], vec![pos_base[t]; cfg.k]);
    if end <= t {
        return Ok(still());
    }
    let times: Vec<f64> = (t..=end).map(|i| i as f64).collect();
    let anchors: Vec<usize> = std::iter::once(0)
        .chain(
            switches
                .iter()
                .filter(|&&s| s > t && s < end)
                .map(|s| s - t),
        )
        .chain(std::iter::once(end - t))
        .collect();
    let curve = PiecewiseCubic::fit(
        &times,
        &pos_base[t..=end],
        &anchors,
        cfg.knot_spacing,
        cfg.smoothing,
    )
    .map_err(|source| LabelError::Spline { frame: t, source })?;
    let arc = curve.resample_arc_length(cfg.k);
    if arc.length < cfg.min_motion {
        return Ok(still());
    }
    Ok((arc.taus, arc.points))
}

fn label_frame(
    t: usize,
    end: usize,
    switches: &[usize],
    track: &EeTrack,
    pos_base: &[Vector3<f64>],
    scene: &Scene,
    cfg: &LabelConfig,
) -> Result<Vec<ViewLabels>, LabelError> {
    let (taus, points) = sample_interval(t, end, switches, pos_base, cfg)?;
    let hand_t = scene.hand_pose(&track.pos[t], &track.rot[t]);
    let world: Vec<(Vector3<f64>, UnitQuaternion<f64>)> = taus
        .iter()
        .zip(&points)
        .map(|(tau, p)| {
            (
                scene
                    .world_from_base
                    .transform_point(&Point3::from(*p))
                    .coords,
                interpolate_quaternions(&track.rot, *tau),
            )
        })
        .collect();
    let mut out = Vec::with_capacity(scene.views.len());
    for v in 0..scene.views.len() {
        let cam = scene.camera_at(v, &hand_t);
        let mut pts = Vec::with_capacity(cfg.k * POINT_DIM);
        let mut valid = Vec::with_capacity(cfg.k);
        for (p, q) in &world {
            let o = cam.project(p);
            let mut ok = o.is_valid(&cfg.validity);
            pts.extend([o.u as f32, o.v as f32, o.depth as f32]);
            for axis in [Vector3::x(), Vector3::y(), Vector3::z()] {
                let tip = cam.project(&(p + q * (axis * cfg.axis_length)));
                ok &= tip.is_valid(&cfg.validity);
                pts.extend([(tip.u - o.u) as f32, (tip.v - o.v) as f32]);
            }
            valid.push(u8::from(ok));
        }
        out.push(ViewLabels { points: pts, valid });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Intrinsics;
    use nalgebra::{Isometry3, Translation3};

    /// A scene with one fixed camera at the origin looking along +x of the world (OpenCV axes:
    /// z_cam = +x_world, x_cam = −y_world, y_cam = −z_world) and the base at the world origin.
    fn scene() -> Scene {
        let r = nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::new(
            0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0,
        ));
        Scene {
            world_from_base: Isometry3::identity(),
            hand_from_site: Isometry3::identity(),
            views: vec![ViewCamera {
                view: "front".into(),
                camera: "front".into(),
                lens: crate::geometry::camera::Lens::Pinhole(Intrinsics::from_mujoco_fovy(
                    60.0, 128, 128,
                )),
                mount: ViewMount::Fixed {
                    world_from_cam: Isometry3::from_parts(
                        Translation3::identity(),
                        UnitQuaternion::from_rotation_matrix(&r),
                    ),
                },
            }],
        }
    }

    fn track(pos: Vec<Vector3<f64>>, cmd: Vec<f64>) -> EeTrack {
        let n = pos.len();
        EeTrack {
            pos,
            rot: vec![UnitQuaternion::identity(); n],
            gripper_cmd: cmd,
            gripper_opening: vec![0.04; n],
        }
    }

    fn point(l: &DemoLabels, t: usize, k: usize, kk: usize) -> [f32; POINT_DIM] {
        let o = (t * kk + k) * POINT_DIM;
        let mut p = [0.0; POINT_DIM];
        p.copy_from_slice(&l.views[0].points[o..o + POINT_DIM]);
        p
    }

    #[test]
    fn straight_line_gives_equally_spaced_collinear_points() {
        // Constant-depth line across the view with uneven speed: equal arc length, not equal time.
        let n = 40;
        let pos: Vec<_> = (0..n)
            .map(|i| {
                let s = (i as f64 / (n - 1) as f64).powi(2);
                Vector3::new(1.0, 0.3 - 0.6 * s, 0.1)
            })
            .collect();
        let cfg = LabelConfig::default();
        let l = label_demo("d", &track(pos, vec![-1.0; n]), &scene(), &cfg).expect("labels");
        let kk = cfg.k;
        // Frame 0: interval [0, 39] (no switch), 16 points from the start to the end.
        let pts: Vec<_> = (0..kk).map(|k| point(&l, 0, k, kk)).collect();
        let du: Vec<f32> = pts.windows(2).map(|w| w[1][0] - w[0][0]).collect();
        for d in &du {
            assert!((d - du[0]).abs() < 1e-4, "spacing {du:?}");
        }
        for p in &pts {
            assert!((p[1] - pts[0][1]).abs() < 1e-5, "not collinear: {p:?}");
            assert!((p[2] - 1.0).abs() < 1e-6, "depth {p:?}");
        }
        // The line moves toward −y_world = +x_cam, so u increases.
        assert!(du[0] > 0.0);
        assert!(l.views[0].valid[..kk].iter().all(|v| *v == 1));
        assert_eq!(l.interval_end[0], (n - 1) as i32);
    }

    #[test]
    fn interval_passes_through_gripper_switch() {
        // Down to a grasp at frame 20 (gripper closes), then sideways: a V with its tip at the switch.
        let n = 41;
        let pos: Vec<_> = (0..n)
            .map(|i| {
                let t = i as f64;
                if i <= 20 {
                    Vector3::new(1.0, 0.0, 0.2 - 0.01 * t)
                } else {
                    Vector3::new(1.0, -0.01 * (t - 20.0), 0.0)
                }
            })
            .collect();
        let cmd: Vec<f64> = (0..n).map(|i| if i < 20 { -1.0 } else { 1.0 }).collect();
        let cfg = LabelConfig {
            horizon: 30,
            ..LabelConfig::default()
        };
        let sc = scene();
        let l = label_demo("d", &track(pos.clone(), cmd), &sc, &cfg).expect("labels");
        // Frame 5: subtask ends at 20 < 5 + 30 = 35, so e = 35 and the switch at 20 is inside.
        assert_eq!(l.interval_end[5], 35);
        let cam = sc.camera_at(0, &Isometry3::identity());
        let tip = cam.project(&pos[20]);
        let kk = cfg.k;
        let best = (0..kk)
            .map(|k| {
                let p = point(&l, 5, k, kk);
                ((p[0] as f64 - tip.u).powi(2) + (p[1] as f64 - tip.v).powi(2)).sqrt()
            })
            .fold(f64::INFINITY, f64::min);
        // Equal arc-length samples need not land on the corner, but the curve passes through it
        // exactly: check that directly on the fitted interval.
        let (taus, _) = sample_interval(5, 35, &[20], &l_pos_base(&pos), &cfg).expect("samples");
        assert!(taus.iter().all(|t| (5.0..=35.0).contains(t)));
        let times: Vec<f64> = (5..=35).map(|i| i as f64).collect();
        let curve = PiecewiseCubic::fit(
            &times,
            &pos[5..=35],
            &[0, 15, 30],
            cfg.knot_spacing,
            cfg.smoothing,
        )
        .expect("fit");
        assert!((curve.eval(20.0) - pos[20]).norm() < 1e-12);
        // And the sampled polyline hugs the corner (within one sample spacing of ~0.025 m ⇒ small in u/v).
        assert!(
            best < 0.03,
            "closest label point is {best} from the switch position"
        );
        // First and last label points are the current and the interval-end positions.
        let first = point(&l, 5, 0, kk);
        let last = point(&l, 5, kk - 1, kk);
        let p5 = cam.project(&pos[5]);
        let p35 = cam.project(&pos[35]);
        assert!((first[0] as f64 - p5.u).abs() < 1e-6 && (first[1] as f64 - p5.v).abs() < 1e-6);
        assert!((last[0] as f64 - p35.u).abs() < 1e-6 && (last[1] as f64 - p35.v).abs() < 1e-6);
    }

    fn l_pos_base(pos: &[Vector3<f64>]) -> Vec<Vector3<f64>> {
        pos.to_vec()
    }

    #[test]
    fn points_behind_camera_are_invalid() {
        // From in front of the camera (x = 0.5) to behind it (x = −0.5).
        let n = 30;
        let pos: Vec<_> = (0..n)
            .map(|i| Vector3::new(0.5 - i as f64 / (n - 1) as f64, 0.05, 0.05))
            .collect();
        let cfg = LabelConfig::default();
        let l = label_demo("d", &track(pos, vec![-1.0; n]), &scene(), &cfg).expect("labels");
        let v = &l.views[0].valid[..cfg.k];
        assert_eq!(v[0], 1);
        assert_eq!(v[cfg.k - 1], 0);
        let last = point(&l, 0, cfg.k - 1, cfg.k);
        assert!(last[2] < 0.0, "depth of the last point {last:?}");
        assert!(last.iter().all(|x| x.is_finite()));
    }

    #[test]
    fn motionless_interval_repeats_the_current_point() {
        let n = 20;
        let pos = vec![Vector3::new(1.0, 0.1, -0.1); n];
        let cfg = LabelConfig::default();
        let l = label_demo("d", &track(pos, vec![-1.0; n]), &scene(), &cfg).expect("labels");
        assert!(l.views[0].points.iter().all(|x| x.is_finite()));
        let p0 = point(&l, 3, 0, cfg.k);
        for k in 1..cfg.k {
            assert_eq!(point(&l, 3, k, cfg.k), p0);
        }
        // The last frame has an empty interval: also K copies.
        let pl = point(&l, n - 1, 0, cfg.k);
        assert_eq!(point(&l, n - 1, cfg.k - 1, cfg.k), pl);
    }

    #[test]
    fn orientation_offsets_follow_the_axes() {
        // EE at 1 m in front of the camera, identity orientation: the world y axis points to −x_cam
        // (left in the image), the world z axis to −y_cam (up).
        let n = 20;
        let pos = vec![Vector3::new(1.0, 0.0, 0.0); n];
        let cfg = LabelConfig::default();
        let l = label_demo("d", &track(pos, vec![-1.0; n]), &scene(), &cfg).expect("labels");
        let p = point(&l, 0, 0, cfg.k);
        let f = 1.0 / (30f64.to_radians().tan()); // normalised focal length
        let len = cfg.axis_length;
        // x axis points along the optical axis: no image offset.
        assert!(p[3].abs() < 1e-6 && p[4].abs() < 1e-6);
        assert!((p[5] as f64 + f * len).abs() < 1e-6 && p[6].abs() < 1e-6);
        assert!(p[7].abs() < 1e-6 && (p[8] as f64 + f * len).abs() < 1e-6);
    }

    #[test]
    fn state_is_base_frame_pose_and_opening() {
        let n = 5;
        let pos: Vec<_> = (0..n)
            .map(|i| Vector3::new(1.0, 0.0, i as f64 * 0.01))
            .collect();
        let mut sc = scene();
        sc.world_from_base = Isometry3::translation(0.5, 0.0, 0.0);
        let cfg = LabelConfig::default();
        let l = label_demo("d", &track(pos, vec![-1.0; n]), &sc, &cfg).expect("labels");
        assert_eq!(l.state.len(), n * STATE_DIM);
        let s2 = &l.state[2 * STATE_DIM..3 * STATE_DIM];
        assert!((s2[0] - 0.5).abs() < 1e-6 && (s2[2] - 0.02).abs() < 1e-6);
        assert_eq!(&s2[3..9], &[1.0, 0.0, 0.0, 0.0, 1.0, 0.0]);
        assert!((s2[9] - 0.04).abs() < 1e-7);
    }
}

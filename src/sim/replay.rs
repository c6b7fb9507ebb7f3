//! `fram-eval replay`: drive the simulator with each demo's recorded actions from its first stored
//! state, report whether LIBERO's success check is reached, and optionally write the replayed demos
//! in the LIBERO schema with freshly rendered images (how the paper's 224×224 training data is made
//! from the official 128×128 files; also how a user checks a dataset).
//!
//! Frame t of a written demo is the observation of `states[t]`, before `actions[t]` is executed
//! (as the OpenVLA/LIBERO regeneration scripts record it); a demo ends at the step where the
//! success check first holds.
use std::path::{Path, PathBuf};

use super::worker::{Obs, Render, SimWorkerError, Worker, WorkerSetup, CAMERAS};
use crate::data::libero::{flip_rows, DataError, LiberoFile};
use crate::data::libero_writer::{DemoRecord, LiberoWriter, DATA_STR_ATTRS};

#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error(transparent)]
    Data(#[from] DataError),
    #[error(transparent)]
    Sim(#[from] SimWorkerError),
    #[error("{0}")]
    Invalid(String),
}

#[derive(Debug, Clone, Default)]
pub struct ReplayOptions {
    /// Write the replayed demos here.
    pub out: Option<PathBuf>,
    /// Camera size of the re-rendered images (default: the file's).
    pub render: Option<usize>,
    /// Skip no-op actions, and leave failed replays out of `out`.
    pub drop_noops: bool,
    /// Only these demos.
    pub only: Option<Vec<String>>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct DemoReplay {
    pub name: String,
    pub success: bool,
    /// Actions executed (up to and including the first successful step).
    pub steps: usize,
    /// Actions in the file.
    pub recorded_steps: usize,
    pub noops_dropped: usize,
}

#[derive(Debug, Clone, Default)]
pub struct ReplayReport {
    pub demos: Vec<DemoReplay>,
    pub written: Option<PathBuf>,
    pub written_demos: usize,
}

/// OpenVLA's no-op test for LIBERO demos: no translation/rotation command (norm < 1e-4) and the
/// same gripper command as the previous action. The first action is a no-op when it does not move.
pub fn is_noop(action: &[f64; 7], prev: Option<&[f64; 7]>) -> bool {
    let norm = action[..6].iter().map(|x| x * x).sum::<f64>().sqrt();
    match prev {
        None => norm < 1e-4,
        Some(p) => norm < 1e-4 && action[6] == p[6],
    }
}

/// The actions that remain after dropping no-ops (`drop`), and how many were dropped.
pub fn kept_actions(actions: &[[f64; 7]], drop: bool) -> (Vec<[f64; 7]>, usize) {
    if !drop {
        return (actions.to_vec(), 0);
    }
    let mut kept = Vec::with_capacity(actions.len());
    let mut prev: Option<&[f64; 7]> = None;
    for a in actions {
        if !is_noop(a, prev) {
            kept.push(*a);
        }
        prev = Some(a);
    }
    let dropped = actions.len() - kept.len();
    (kept, dropped)
}

/// Replays `file`; `progress(total, done, message)` is called as demos finish.
pub fn replay(
    file: &Path,
    opts: &ReplayOptions,
    setup: &WorkerSetup,
    progress: &dyn Fn(usize, usize, &str),
) -> Result<ReplayReport, ReplayError> {
    let src = LiberoFile::open(file)?;
    let mut demos = src.demo_names();
    if let Some(only) = &opts.only {
        if let Some(missing) = only.iter().find(|d| !demos.contains(d)) {
            return Err(ReplayError::Invalid(format!(
                "{}: no {missing} (demos: {})",
                file.display(),
                demos.join(", ")
            )));
        }
        demos.retain(|d| only.contains(d));
    }
    let first = demos
        .first()
        .ok_or_else(|| ReplayError::Invalid(format!("{}: no demos", file.display())))?;
    let size = match opts.render {
        Some(s) if (16..=2048).contains(&s) => s,
        Some(s) => {
            return Err(ReplayError::Invalid(format!(
                "--render {s}: expected 16..2048"
            )))
        }
        None => src.image_size(first, "agentview")?.0,
    };
    let flip = src.image_convention()? == "opengl";
    let mut writer = match &opts.out {
        Some(out) => {
            if std::fs::canonicalize(out).ok() == std::fs::canonicalize(file).ok() {
                return Err(ReplayError::Invalid(
                    "--out must differ from --demos".into(),
                ));
            }
            let mut attrs = Vec::new();
            for k in DATA_STR_ATTRS {
                let mut v = src.data_str_attr(k)?;
                if k == "env_args" {
                    v = with_camera_size(&v, size);
                }
                attrs.push((k.to_string(), v));
            }
            Some(LiberoWriter::create(out, &attrs)?)
        }
        None => None,
    };
    let mut worker = Worker::spawn(setup, 0)?;
    worker.open_demo_file(
        &std::fs::canonicalize(file).unwrap_or(file.to_path_buf()),
        size,
        0,
    )?;
    let mut report = ReplayReport::default();
    let total = demos.len();
    for (i, demo) in demos.iter().enumerate() {
        let poses = src.read_poses(demo)?;
        let (states, sdim) = src.read_states(demo)?;
        let (actions, dropped) = kept_actions(&poses.actions, opts.drop_noops);
        let write = writer.is_some();
        let reset = worker.reset_state(&states[..sdim], write)?;
        let acts: Vec<[f32; 7]> = actions
            .iter()
            .map(|a| std::array::from_fn(|j| a[j] as f32))
            .collect();
        let render = if write { Render::Every } else { Render::None };
        let obs = worker.step(&acts, render, true, write)?;
        let r = DemoReplay {
            name: demo.clone(),
            success: obs.success,
            steps: obs.steps,
            recorded_steps: poses.actions.len(),
            noops_dropped: dropped,
        };
        if let Some(w) = writer.as_mut() {
            if r.success || !opts.drop_noops {
                let record = replayed_record(
                    format!("demo_{}", report.written_demos),
                    src.demo_str_attr(demo, "model_file")?,
                    states[..sdim].to_vec(),
                    &actions,
                    &reset,
                    &obs,
                    size,
                    flip,
                )?;
                w.write_demo(&record)?;
                report.written_demos += 1;
            }
        }
        progress(
            total,
            i + 1,
            &format!(
                "{demo}: {} after {} steps",
                if r.success { "success" } else { "no success" },
                r.steps
            ),
        );
        report.demos.push(r);
    }
    worker.close();
    if let Some(w) = writer {
        report.written = Some(w.finish()?);
    }
    Ok(report)
}

/// One replayed demo in LIBERO's layout: frame t is the observation before `actions[t]` — the
/// RESET frame, then every executed step's but the last (`reset` and `obs` were requested with
/// images and sim states, `obs` with render every). `actions` is cut to the executed steps;
/// images go back to the file's convention (`flip`: stored bottom row first, as OpenGL).
#[allow(clippy::too_many_arguments)]
pub fn replayed_record(
    name: String,
    model_file: String,
    init_state: Vec<f64>,
    actions: &[[f64; 7]],
    reset: &Obs,
    obs: &Obs,
    size: usize,
    flip: bool,
) -> Result<DemoRecord, ReplayError> {
    let n = obs.steps;
    if n == 0 || n > actions.len() || obs.robot.len() < n || reset.robot.is_empty() {
        return Err(ReplayError::Invalid(format!(
            "replay returned {} steps ({} frames) for {} actions",
            n,
            obs.robot.len(),
            actions.len()
        )));
    }
    let mut robot = vec![reset.robot[0]];
    robot.extend_from_slice(&obs.robot[..n - 1]);
    let mut sim = vec![reset
        .sim_state
        .as_ref()
        .and_then(|s| s.first().cloned())
        .ok_or_else(|| ReplayError::Invalid("RESET returned no sim_state".into()))?];
    let stepped = obs
        .sim_state
        .as_ref()
        .ok_or_else(|| ReplayError::Invalid("STEP returned no sim_state".into()))?;
    if stepped.len() < n {
        return Err(ReplayError::Invalid(format!(
            "STEP returned {} sim states for {n} steps",
            stepped.len()
        )));
    }
    sim.extend(stepped[..n - 1].iter().cloned());
    let raw = |cam: usize| -> Result<Vec<u8>, ReplayError> {
        let first = reset
            .images
            .get(cam)
            .and_then(|v| v.first())
            .ok_or_else(|| {
                ReplayError::Invalid(format!("RESET returned no {} image", CAMERAS[cam]))
            })?;
        let rest = obs
            .images
            .get(cam)
            .filter(|v| v.len() >= n)
            .ok_or_else(|| {
                ReplayError::Invalid(format!("STEP returned no {} images", CAMERAS[cam]))
            })?;
        let mut out = Vec::with_capacity(n * size * size * 3);
        for img in std::iter::once(first).chain(rest[..n - 1].iter()) {
            if img.width() as usize != size || img.height() as usize != size {
                return Err(ReplayError::Invalid(format!(
                    "{} image is {}x{}, expected {size}x{size}",
                    CAMERAS[cam],
                    img.width(),
                    img.height()
                )));
            }
            // Back to the file's convention (the worker's images were made upright).
            if flip {
                out.extend(flip_rows(img.as_raw(), size));
            } else {
                out.extend_from_slice(img.as_raw());
            }
        }
        Ok(out)
    };
    Ok(DemoRecord {
        name,
        model_file,
        init_state,
        actions: actions[..n].to_vec(),
        state_dim: sim.first().map_or(0, Vec::len),
        states: sim.concat(),
        gripper_states: robot.iter().map(|f| f.gripper_qpos).collect(),
        joint_states: robot.iter().map(|f| f.joint_pos).collect(),
        ee_pos: robot.iter().map(|f| f.eef_pos).collect(),
        ee_ori: robot.iter().map(|f| f.ee_axis_angle()).collect(),
        ee_quat: robot.iter().map(|f| f.eef_quat).collect(),
        agentview: raw(0)?,
        eye_in_hand: raw(1)?,
        image_size: size,
    })
}

/// `env_args` JSON with the camera size set to `size` (`env_kwargs.camera_heights/widths`).
fn with_camera_size(env_args: &str, size: usize) -> String {
    let Ok(mut v) = serde_json::from_str::<serde_json::Value>(env_args) else {
        return env_args.to_owned();
    };
    if let Some(kw) = v.get_mut("env_kwargs").and_then(|k| k.as_object_mut()) {
        for key in ["camera_heights", "camera_widths"] {
            if kw.contains_key(key) {
                kw.insert(key.into(), serde_json::json!(size));
            }
        }
    }
    v.to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noops_are_motionless_actions_with_an_unchanged_gripper() {
        let still = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0];
        let close = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        let moving = [0.2, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0];
        assert!(is_noop(&still, None));
        assert!(is_noop(&still, Some(&moving)));
        assert!(
            !is_noop(&close, Some(&still)),
            "a gripper switch is not a no-op"
        );
        assert!(!is_noop(&moving, Some(&still)));
        // The repeated close command does not move and keeps the gripper: dropped too.
        let (kept, dropped) = kept_actions(&[still, moving, still, close, close], true);
        assert_eq!(dropped, 3);
        assert_eq!(kept, vec![moving, close]);
        let (all, none) = kept_actions(&[still, moving], false);
        assert_eq!((all.len(), none), (2, 0));
    }

    #[test]
    fn camera_size_is_rewritten_in_env_args() {
        let s = r#"{"type": 1, "env_kwargs": {"camera_heights": 128, "camera_widths": 128, "control_freq": 20}}"#;
        let v: serde_json::Value = serde_json::from_str(&with_camera_size(s, 224)).expect("json");
        assert_eq!(v["env_kwargs"]["camera_heights"], 224);
        assert_eq!(v["env_kwargs"]["camera_widths"], 224);
        assert_eq!(v["env_kwargs"]["control_freq"], 20);
        assert_eq!(with_camera_size("not json", 224), "not json");
    }
}

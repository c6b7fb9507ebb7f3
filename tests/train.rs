//! `fram-train` end to end on the LIBERO fixture with the tiny config: the loss falls, metrics and
//! checkpoints are written, the checkpoint serves through the inference API, a resumed run equals
//! an uninterrupted one, and a killed process never leaves a half-written `last` checkpoint.
use std::path::{Path, PathBuf};
use std::process::Command;

use fram::label::{label_file, JobSettings};
use fram::train::ConfigFile;

mod common;
use common::{fixture, root};

/// A temp dir with a copy of the fixture and its labels beside it, and a tiny config using it.
fn setup(extra: &str) -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::tempdir().expect("tmp");
    let data = tmp.path().join("data");
    std::fs::create_dir_all(&data).expect("mkdir");
    let demo = data.join("libero_spatial_task0_demo.hdf5");
    std::fs::copy(fixture(), &demo).expect("copy");
    label_file(&demo, &data, &JobSettings::default(), &|| {}).expect("labels");
    let base = std::fs::read_to_string(root().join("configs/tiny.toml")).expect("tiny.toml");
    // Drop the [data] section of tiny.toml and point at the copy.
    let base = base.split("\n[data]").next().expect("text").to_string();
    let cfg = format!("{base}\n[data]\ndemos = [\"{}\"]\n{extra}", data.display());
    let path = tmp.path().join("tiny.toml");
    std::fs::write(&path, cfg).expect("write config");
    (tmp, path)
}

/// `setup("")` with a metrics line every step.
fn setup_metrics_every_step() -> (tempfile::TempDir, PathBuf) {
    let (tmp, cfg) = setup("");
    let text = std::fs::read_to_string(&cfg).expect("cfg");
    std::fs::write(
        &cfg,
        text.replace("metrics_every = 10", "metrics_every = 1"),
    )
    .expect("w");
    (tmp, cfg)
}

fn fram_train() -> Command {
    common::bin("fram-train")
}

fn train(config: &Path, run: &Path, args: &[&str]) -> (bool, String) {
    common::run(
        fram_train()
            .arg("--config")
            .arg(config)
            .arg("--run-dir")
            .arg(run)
            .args(args),
    )
}

/// What TensorBoard's own loader (`EventAccumulator`, in `.venv-tb` of
/// `scripts/setup-tensorboard.sh`) reads from the run's event files: scalars as tag → [(step,
/// value)] and images as tag → [(step, width, height, decoded width, decoded height)].
fn tensorboard(run: &Path) -> serde_json::Value {
    let py = common::venv_python("FRAM_TB_VENV", ".venv-tb", "scripts/setup-tensorboard.sh");
    let out = Command::new(py)
        .arg(root().join("scripts/tensorboard/read_events.py"))
        .arg(run)
        .output()
        .expect("python");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("json")
}

/// Every number of every metrics line is the TensorBoard scalar `<split>/<key>` at its step
/// (as f32), and TensorBoard has no other scalar points.
fn assert_scalars_match_metrics(tb: &serde_json::Value, m: &[serde_json::Value]) {
    let mut expected = std::collections::BTreeMap::<String, Vec<(u64, f64)>>::new();
    for l in m {
        let step = l["step"].as_u64().expect("step");
        let split = l["split"].as_str().expect("split");
        for (k, v) in l.as_object().expect("object") {
            if let (true, Some(x)) = (k != "step", v.as_f64()) {
                expected
                    .entry(format!("{split}/{k}"))
                    .or_default()
                    .push((step, x));
            }
        }
    }
    let scalars = tb["scalars"].as_object().expect("scalars");
    let tags: Vec<&String> = scalars.keys().collect();
    assert_eq!(tags, expected.keys().collect::<Vec<_>>());
    for (tag, want) in &expected {
        let got: Vec<(u64, f64)> = scalars[tag]
            .as_array()
            .expect("points")
            .iter()
            .map(|p| (p[0].as_u64().expect("step"), p[1].as_f64().expect("value")))
            .collect();
        assert_eq!(got.len(), want.len(), "{tag}: {got:?} vs {want:?}");
        for ((gs, gv), (ws, wv)) in got.iter().zip(want) {
            assert_eq!(gs, ws, "{tag}");
            assert_eq!(*gv as f32, *wv as f32, "{tag} at step {ws}");
        }
    }
}

fn metrics(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .expect("metrics")
        .lines()
        .map(|l| serde_json::from_str(l).expect("json line"))
        .collect()
}

#[test]
fn tiny_run_learns_writes_metrics_and_checkpoints_that_serve() {
    let (tmp, cfg) = setup_metrics_every_step();
    let run = tmp.path().join("run");
    let (ok, text) = train(&cfg, &run, &["--steps", "40"]);
    assert!(ok, "{text}");
    let m = metrics(&run);
    let lines: Vec<&serde_json::Value> = m.iter().filter(|l| l["split"] == "train").collect();
    assert_eq!(lines.len(), 40, "{m:?}");
    let mean = |l: &[&serde_json::Value]| {
        l.iter()
            .map(|x| x["total"].as_f64().expect("total"))
            .sum::<f64>()
            / l.len() as f64
    };
    let (first, last) = (mean(&lines[..3]), mean(&lines[35..]));
    // Actions are normalised to unit scale, so L_FM starts near its noise floor (≈ 2) and the
    // drop in 40 steps comes mostly from the trajectory terms.
    assert!(last * 2.0 < first, "training loss {first} → {last}");
    for key in ["fm", "bc", "kp", "ori", "grad_norm", "lr", "samples_per_s"] {
        assert!(
            lines[0][key].is_number(),
            "metrics line lacks {key}: {}",
            lines[0]
        );
    }
    assert!(
        m.iter()
            .any(|l| l["split"] == "val" && l["traj_px"].is_number()),
        "no validation"
    );
    // TensorBoard reads the same numbers, and a trajectory picture at each validation: per
    // view (2 in tiny.toml) the label and the prediction side by side.
    let tb = tensorboard(&run);
    assert_scalars_match_metrics(&tb, &m);
    let val_steps: Vec<u64> = m
        .iter()
        .filter(|l| l["split"] == "val")
        .map(|l| l["step"].as_u64().expect("step"))
        .collect();
    let pictures = tb["images"]["val/trajectories"]
        .as_array()
        .expect("val/trajectories images");
    let steps: Vec<u64> = pictures
        .iter()
        .map(|p| p[0].as_u64().expect("step"))
        .collect();
    assert_eq!(steps, val_steps);
    for p in pictures {
        assert_eq!(
            (&p[1], &p[2]),
            (&p[3], &p[4]),
            "Summary.Image size vs PNG: {p}"
        );
        let (w, h) = (p[3].as_u64().expect("w"), p[4].as_u64().expect("h"));
        assert!(w > 2 * h && h > 100, "{w}×{h}: four panels side by side");
    }
    // Only what `last` and `best` point at is kept (no periodic checkpoints in tiny.toml).
    let steps: Vec<String> = std::fs::read_dir(run.join("checkpoints"))
        .expect("checkpoints")
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("step_"))
        .collect();
    assert!(!steps.is_empty() && steps.len() <= 2, "{steps:?}");
    let last_ckpt = run.join("checkpoints/last");
    assert!(last_ckpt.join("model.safetensors").is_file());
    assert!(last_ckpt.join("train.safetensors").is_file());
    let policy =
        fram::policy::Policy::from_checkpoint(&last_ckpt.join("model"), &candle_core::Device::Cpu)
            .expect("checkpoint loads in the inference API");
    assert_eq!(policy.config().k, 16);
    // Plot.
    let out = fram_train().arg("plot").arg(&run).output().expect("plot");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(run.join("curves.png").is_file());
    // A second run into the same directory without --resume is refused.
    let (ok, text) = train(&cfg, &run, &["--steps", "2"]);
    assert!(!ok && text.contains("--resume"), "{text}");
}

#[test]
fn resume_continues_exactly() {
    let (tmp, cfg) = setup_metrics_every_step();
    assert_eq!(ConfigFile::load(&cfg).expect("cfg").train.metrics_every, 1);
    let one = tmp.path().join("one");
    let two = tmp.path().join("two");
    let (ok, t) = train(&cfg, &one, &["--steps", "6"]);
    assert!(ok, "{t}");
    let (ok, t) = train(&cfg, &two, &["--steps", "3"]);
    assert!(ok, "{t}");
    // What a run killed while checkpointing leaves (its pid, above pid_max, no longer exists):
    // a half-written checkpoint directory and a half-made link. The resumed run removes both
    // and says so.
    let ckpts = two.join("checkpoints");
    let half = ckpts.join(".tmp-step_00000005-4194321");
    std::fs::create_dir_all(&half).expect("mkdir");
    std::fs::write(half.join("train.safetensors"), b"partial").expect("w");
    let link = ckpts.join(".last.tmp-4194321");
    std::os::unix::fs::symlink("step_00000005", &link).expect("symlink");
    let (ok, t) = train(&cfg, &two, &["--steps", "6", "--resume"]);
    assert!(ok, "{t}");
    assert!(!half.exists() && link.symlink_metadata().is_err(), "{t}");
    for p in [&half, &link] {
        let line = format!("removed {}, left by a killed run", p.display());
        assert!(t.contains(&line), "{line}\n{t}");
    }
    let strip = |v: Vec<serde_json::Value>| -> Vec<serde_json::Value> {
        v.into_iter()
            .map(|mut l| {
                if let Some(o) = l.as_object_mut() {
                    o.retain(|k, _| !k.starts_with("time_") && k != "samples_per_s");
                }
                l
            })
            .collect()
    };
    let a = strip(metrics(&one));
    let b = strip(metrics(&two));
    assert_eq!(a.len(), b.len(), "{a:#?}\n{b:#?}");
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x, y, "resumed run differs");
    }
    // Two event files, one per invocation; TensorBoard reads them as the one run that
    // metrics.jsonl holds (the resumed file's SessionLog.START drops nothing here: the first
    // invocation stopped at its checkpoint).
    let tb = tensorboard(&two);
    assert_scalars_match_metrics(&tb, &metrics(&two));
    // TensorBoard's own Event proto parses each file's head: the version, and in the resumed
    // file the SessionLog.START at the first step it writes (TensorBoard drops the events from
    // that step on of the files before: the orphans of a run killed after its checkpoint).
    let files = tb["files"].as_array().expect("files");
    assert_eq!(files.len(), 2, "{files:?}");
    assert_eq!(
        files[0][0],
        serde_json::json!([0, "file_version:brain.Event:2"])
    );
    assert_eq!(
        files[1][0],
        serde_json::json!([0, "file_version:brain.Event:2"])
    );
    assert_eq!(files[1][1], serde_json::json!([4, "session_log:START"]));
    let resumed = files[1].as_array().expect("events");
    assert!(resumed[2..].iter().all(|e| e[1] == "summary"), "{files:?}");
}

#[test]
fn a_killed_run_leaves_last_absent_or_complete() {
    let (tmp, cfg) = setup("");
    let text = std::fs::read_to_string(&cfg).expect("cfg");
    std::fs::write(&cfg, text.replace("last_every = 10", "last_every = 1")).expect("w");
    for (i, delay_ms) in [300u64, 900, 1500, 2500].iter().enumerate() {
        let run = tmp.path().join(format!("kill{i}"));
        let mut child = fram_train()
            .arg("--config")
            .arg(&cfg)
            .arg("--run-dir")
            .arg(&run)
            .args(["--steps", "1000"])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("spawn");
        std::thread::sleep(std::time::Duration::from_millis(*delay_ms));
        child.kill().expect("kill -9");
        child.wait().expect("wait");
        let last = run.join("checkpoints/last");
        if last.exists() {
            fram::policy::Policy::from_checkpoint(&last.join("model"), &candle_core::Device::Cpu)
                .unwrap_or_else(|e| panic!("kill after {delay_ms} ms: last does not load: {e}"));
            assert!(last.join("train.json").is_file() && last.join("train.safetensors").is_file());
        }
    }
}

#[test]
fn sigterm_checkpoints_and_exits_cleanly() {
    let (tmp, cfg) = setup("");
    let run = tmp.path().join("run");
    let child = fram_train()
        .arg("--config")
        .arg(&cfg)
        .arg("--run-dir")
        .arg(&run)
        .args(["--steps", "1000"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("spawn");
    std::thread::sleep(std::time::Duration::from_millis(4000));
    let status = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .expect("kill -TERM");
    assert!(status.success());
    let out = child.wait_with_output().expect("wait");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "{text}");
    assert!(text.contains("interrupted at step"), "{text}");
    let last = run.join("checkpoints/last");
    fram::policy::Policy::from_checkpoint(&last.join("model"), &candle_core::Device::Cpu)
        .expect("the interrupt checkpoint loads");
}

#[test]
fn a_diverging_run_stops_naming_the_step_and_term() {
    let (tmp, cfg) = setup("");
    let text = std::fs::read_to_string(&cfg).expect("cfg");
    std::fs::write(&cfg, text.replace("lr = 1e-3", "lr = 1e30")).expect("w");
    let run = tmp.path().join("run");
    let (ok, text) = train(&cfg, &run, &["--steps", "30"]);
    assert!(!ok, "{text}");
    assert!(
        text.contains("step ") && (text.contains("NaN") || text.contains("inf")),
        "{text}"
    );
    assert!(text.contains("last good checkpoint"), "{text}");
}

#[test]
fn stale_or_mismatched_labels_are_refused() {
    let (tmp, cfg) = setup("");
    // The demo file changes after labelling (same content, new mtime and size): stale.
    let demo = tmp.path().join("data/libero_spatial_task0_demo.hdf5");
    let mut bytes = std::fs::read(&demo).expect("read");
    bytes.extend_from_slice(&[0u8; 512]);
    std::fs::write(&demo, bytes).expect("rewrite");
    let (ok, text) = train(&cfg, &tmp.path().join("run"), &["--steps", "1"]);
    assert!(!ok, "{text}");
    assert!(text.contains("re-run `fram-label libero"), "{text}");
    // Labels made with another K.
    let (tmp, cfg) = setup("");
    let text = std::fs::read_to_string(&cfg).expect("cfg");
    std::fs::write(&cfg, text.replace("k = 16", "k = 12")).expect("w");
    let (ok, text) = train(&cfg, &tmp.path().join("run"), &["--steps", "1"]);
    assert!(
        !ok && text.contains("K=16") && text.contains("K=12"),
        "{text}"
    );
}

#[test]
fn init_writes_an_untrained_checkpoint_that_serves_and_is_never_overwritten() {
    // The tiny config on the labelled sample: init takes the data's statistics.
    let (tmp, cfg) = setup("");
    let name = tmp.path().join("ckpt/model");
    let init = || {
        fram_train()
            .arg("init")
            .arg("--config")
            .arg(&cfg)
            .arg("--out")
            .arg(&name)
            .output()
            .expect("fram-train init")
    };
    let out = init();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let policy =
        fram::policy::Policy::from_checkpoint(&name, &candle_core::Device::Cpu).expect("loads");
    assert_eq!(policy.config().image_size, 64);
    assert_eq!(policy.normalization().gripper_dims, vec![6]);
    assert_eq!(policy.training_image_size(), Some(128));
    let before = std::fs::read(tmp.path().join("ckpt/model.safetensors")).expect("weights");
    let again = init();
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("exists"));
    assert_eq!(
        std::fs::read(tmp.path().join("ckpt/model.safetensors")).expect("weights"),
        before
    );
}

#[test]
fn device_check_on_the_cpu_writes_a_passing_report_with_every_section() {
    let tmp = tempfile::tempdir().expect("tmp");
    let out = tmp.path().join("check");
    let run = fram_train()
        .current_dir(root())
        .args([
            "device-check",
            "--device",
            "cpu",
            "--config",
            "configs/tiny.toml",
        ])
        .args(["--steps", "10", "--batches", "4", "--latency-runs", "2"])
        .arg("--out")
        .arg(&out)
        .output()
        .expect("fram-train runs");
    let log = format!(
        "{}{}",
        String::from_utf8_lossy(&run.stdout),
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(run.status.success(), "{log}");
    let md = std::fs::read_to_string(out.join("device-check.md")).expect("report");
    assert!(md.contains("Result: pass"), "{md}");
    // Every comparison row in both dtypes, the training row, both latency rows.
    for what in ["L_FM", "L_ORI", "chunk A_1", "trajectories", "gradients ("] {
        assert_eq!(md.matches(what).count(), 2, "{what} in\n{md}");
    }
    assert!(md.contains("| 4 | F32 | 10 |"), "{md}");
    assert!(md.contains("| F16 |"), "{md}");
    // The labels it made for its training run stay in the work folder.
    assert!(out
        .join("work/labels/libero_spatial_task0_demo.labels.hdf5")
        .exists());
    // A bad request is refused before any work.
    let bad = fram_train()
        .current_dir(root())
        .args(["device-check", "--device", "cpu", "--steps", "3", "--out"])
        .arg(tmp.path().join("bad"))
        .output()
        .expect("fram-train runs");
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("at least 10"));
}

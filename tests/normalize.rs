//! Normalisation end to end on the bundled LIBERO sample: the trainer sees unit-scale actions
//! (the gripper stays ±1), checkpoints carry the statistics, a checkpoint without them is refused,
//! and the policy's actions come back in the data's units.
use std::path::{Path, PathBuf};
use std::process::Command;

use fram::data::{Dataset, Expect};
use fram::model::FramConfig;

mod common;
use common::norm;
use common::{bin, root};

fn ok(c: &mut Command) -> String {
    let o = c.output().expect("runs");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "{text}");
    text
}

fn labelled_fixture(dir: &Path) -> PathBuf {
    let labels = dir.join("labels");
    ok(bin("fram-label")
        .arg("libero")
        .arg(root().join("tests/fixtures/libero"))
        .arg("--out")
        .arg(&labels));
    labels
}

#[test]
fn libero_actions_train_at_unit_scale_and_come_back_in_robot_units() {
    let tmp = tempfile::tempdir().expect("tmp");
    let labels = labelled_fixture(tmp.path());
    let cfg = FramConfig::tiny(fram::model::Variant::Fram);
    let ds = Dataset::open(
        &[root().join("tests/fixtures/libero")],
        Some(&labels),
        &Expect::of(&cfg),
        1,
    )
    .expect("dataset");
    let n = ds.normalization();
    assert_eq!(n.gripper_dims, vec![6]);
    assert_eq!((n.action.mean[6], n.action.std[6]), (0.0, 1.0));
    let stats = norm::normalized_action_stats(&ds);
    for (c, (sd, lo, hi)) in stats.iter().enumerate() {
        if c == 6 {
            // The gripper command stays ±1.
            assert_eq!((*lo, *hi), (-1.0, 1.0));
            continue;
        }
        if lo == hi {
            // A dimension that never moves (the sample's scripted expert never rotates) stays 0
            // instead of being blown up by a tiny σ.
            assert_eq!(*sd, 0.0, "dim {c}");
            assert_eq!(n.action.std[c], fram::model::ACTION_STD_FLOOR);
            continue;
        }
        assert!((0.5..=2.0).contains(sd), "dim {c}: normalised std {sd}");
    }
    assert!(
        stats.iter().take(3).all(|(sd, _, _)| *sd > 0.5),
        "{stats:?}"
    );
    // The gripper opening state (q0 − q1, metres) is scaled too.
    assert!(n.state.std[9] >= fram::model::STATE_STD_FLOOR);

    // A short training run writes the statistics into the checkpoint; the policy's actions are
    // in the data's units.
    let tiny = std::fs::read_to_string(root().join("configs/tiny.toml")).expect("tiny");
    let base = tiny.split("\n[data]").next().expect("text");
    let cfg_path = tmp.path().join("tiny.toml");
    std::fs::write(
        &cfg_path,
        format!(
            "{base}\n[data]\ndemos = [\"{}\"]\nlabels = \"{}\"\n",
            root().join("tests/fixtures/libero").display(),
            labels.display()
        ),
    )
    .expect("config");
    let run = tmp.path().join("run");
    ok(bin("fram-train")
        .arg("--config")
        .arg(&cfg_path)
        .arg("--run-dir")
        .arg(&run)
        .args(["--steps", "4"]));
    let ckpt = run.join("checkpoints/last/model");
    let meta = fram::model::checkpoint::read_meta(&ckpt).expect("meta");
    // The statistics the trainer computed, as written (JSON keeps ~16 significant digits).
    let saved = meta
        .normalization
        .as_ref()
        .expect("statistics in the checkpoint");
    assert_eq!(
        (saved.frames, &saved.gripper_dims),
        (n.frames, &n.gripper_dims)
    );
    for (a, b) in [
        (&saved.action.mean, &n.action.mean),
        (&saved.action.std, &n.action.std),
        (&saved.state.mean, &n.state.mean),
        (&saved.state.std, &n.state.std),
    ] {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() <= 1e-12 * y.abs().max(1e-9), "{x} vs {y}");
        }
    }
    let img = meta.images.as_ref().expect("image provenance");
    assert_eq!((img.native_size, img.model_size), (Some(128), 64));

    let policy =
        fram::policy::Policy::from_checkpoint(&ckpt, &candle_core::Device::Cpu).expect("policy");
    let file = fram::data::LiberoFile::open(
        &root().join("tests/fixtures/libero/libero_spatial_task0_demo.hdf5"),
    )
    .expect("fixture");
    let frames: Vec<image::RgbImage> = ["agentview", "eye_in_hand"]
        .iter()
        .map(|v| file.read_frame("demo_0", v, 10).expect("frame"))
        .collect();
    let labels_file =
        fram::data::LabelReader::open(&labels.join("libero_spatial_task0_demo.labels.hdf5"))
            .expect("labels");
    let state = labels_file.read_demo("demo_0").expect("demo").state[100..110].to_vec();
    let out = policy
        .act(
            &[fram::policy::PolicyObservation {
                images: frames.iter().collect(),
                state: &state,
                instruction: "pick up the black bowl between the plate and the ramekin and place it on the plate",
            }],
            3,
        )
        .expect("act");
    for step in &out[0].raw_actions {
        for (c, x) in step.iter().enumerate().take(6) {
            let (_, lo, hi) = stats[c];
            // Margin: twice the data's span, or 10 σ for a dimension that never moves. A
            // normalised (unit-scale) output would be far outside either.
            let margin = (2.0 * (hi - lo)).max(10.0 * n.action.std[c]);
            let x = f64::from(*x);
            assert!(
                x >= lo - margin && x <= hi + margin,
                "dim {c}: {x} is outside the data's range [{lo}, {hi}] ± {margin}"
            );
        }
    }
    // Exactly what the checkpoint's statistics make of the model's normalised output.
    assert!(out[0].actions.iter().all(|s| s[6].abs() == 1.0));

    // A checkpoint without statistics is refused, naming the field.
    let mut bare = meta.clone();
    bare.normalization = None;
    let (_, json) = fram::model::checkpoint::paths(&ckpt);
    std::fs::write(&json, serde_json::to_string(&bare).expect("json")).expect("write");
    let err = fram::policy::Policy::from_checkpoint(&ckpt, &candle_core::Device::Cpu)
        .err()
        .expect("refused")
        .to_string();
    assert!(
        err.contains("no action/state statistics") && err.contains("normalization"),
        "{err}"
    );
}

#[test]
fn the_bundled_sample_is_recognised_as_observed_before_each_action() {
    let file = fram::data::LiberoFile::open(
        &root().join("tests/fixtures/libero/libero_spatial_task0_demo.hdf5"),
    )
    .expect("fixture");
    // The fixture renders obs[t] from states[t] (its README); official files are one step later.
    assert_eq!(
        file.obs_alignment("demo_0").expect("alignment"),
        fram::data::ObsAlignment::BeforeAction
    );
}

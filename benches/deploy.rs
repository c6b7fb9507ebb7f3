//! fram-deploy loop benchmark on the CPU: a session against two simulated UR e-Series controllers
//! (RTDE at 500 Hz, on loopback in this process), wrist cameras replayed from a recording of
//! 1920×1080 JPEG frames at 30 Hz (GoPro-like), the paper-size dual-arm model
//! (`configs/ur5e_dual_train.toml`, random weights: timing does not depend on their values) and the
//! tiny one. Reports inference time per chunk, the command stream's period against the 2 ms
//! controller period (p50/p99/max), and camera frame → first command using it.
//! Run with `cargo bench --bench deploy`; the report is also written to `target/bench/deploy.md`.
use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use fram::data::Layout;
use fram::policy::{build_from_file, Policy};
use fram::robot::{
    percentiles, run_session, DeployConfig, FrameSource, McapReplay, SessionOptions, SessionSetup,
    SimController,
};
use fram::train::ConfigFile;

#[path = "../tests/common/mod.rs"]
mod common;
use common::cameras::write_camera_recording;
use common::deploy::{at_sims, replay_cameras, sim};
use common::root;

const SECONDS: f64 = 12.0;

/// A policy of `config`'s model with random weights (no downloads).
fn policy(config: &Path) -> Policy {
    let text = std::fs::read_to_string(config).expect("config");
    let head = text.split("\n[weights]").next().expect("text");
    let tail = text
        .split("\n[train]")
        .nth(1)
        .map(|t| format!("\n[train]{t}"))
        .unwrap_or_default();
    let text = format!("{head}\n[weights]\ntext = {{ random_seed = 0 }}\n{tail}");
    let cfg = ConfigFile::from_toml(&text, &config.display().to_string()).expect("config parses");
    let dev = candle_core::Device::Cpu;
    let (model, varmap, enc) = build_from_file(&cfg.model, &cfg.weights, 0, &dev).expect("model");
    // Random weights: no data statistics to scale by.
    let norm = fram::model::Normalization::identity(cfg.model.action_dim, cfg.model.state_dim);
    Policy::new(model, varmap, enc, dev, norm).expect("policy")
}

fn deploy_config(replay: &Path, sims: &[SimController]) -> DeployConfig {
    let path = root().join("configs/deploy_ur5e_dual.toml");
    let text = std::fs::read_to_string(&path).expect("config");
    let text = at_sims(replay_cameras(text, replay), sims);
    DeployConfig::parse(&text, &path).expect("deploy config")
}

fn ms(x: f64) -> f64 {
    x * 1e3
}

fn run(label: &str, model_config: &Path, replay: &Path, out: &mut String) {
    let sims: Vec<SimController> = (0..2).map(|_| sim()).collect();
    let cfg = deploy_config(replay, &sims);
    let (layout, arms) = Layout::load(&cfg.layout).expect("layout");
    let policy = policy(model_config);
    let endpoints: Vec<_> = sims.iter().map(SimController::endpoints).collect();
    let cameras: Vec<Box<dyn FrameSource>> = arms
        .iter()
        .map(|a| {
            Box::new(McapReplay::open(replay, &a.spec.camera.image_topic, true).expect("replay"))
                as Box<dyn FrameSource>
        })
        .collect();
    let setup = SessionSetup {
        cfg: &cfg,
        arms: &arms,
        instruction: &layout.instruction,
        image_size: layout.image_size as u32,
        policy: &policy,
        endpoints: &endpoints,
    };
    let opts = SessionOptions {
        duration_s: Some(SECONDS - 1.0),
        ..SessionOptions::default()
    };
    let report =
        run_session(&setup, cameras, &opts, Arc::new(AtomicBool::new(false))).expect("session");
    for s in sims {
        s.shutdown();
    }
    let (i50, i99) = percentiles(&report.inference_s).unwrap_or((f64::NAN, f64::NAN));
    let (l50, l99) = percentiles(&report.latency_s).unwrap_or((f64::NAN, f64::NAN));
    out.push_str(&format!(
        "| {label} | {} | {:.0} / {:.0} ms | {:.0} / {:.0} ms |",
        report.chunks,
        ms(i50),
        ms(i99),
        ms(l50),
        ms(l99)
    ));
    for iv in &report.command_intervals_s {
        let (p50, p99) = percentiles(iv).unwrap_or((f64::NAN, f64::NAN));
        let max = iv.iter().copied().fold(0.0, f64::max);
        out.push_str(&format!(
            " {:.3} / {:.3} / {:.1} ms |",
            ms(p50),
            ms(p99),
            ms(max)
        ));
    }
    out.push_str(&format!(" {:?} |\n", report.cause));
}

fn main() {
    fram::robot::background_compute_pool().expect("thread pool");
    let dir = root().join("target/bench");
    std::fs::create_dir_all(&dir).expect("bench dir");
    let replay = dir.join("deploy_cameras.mcap");
    if !replay.exists() {
        eprintln!(
            "writing {SECONDS} s of two 1920×1080 JPEG streams to {}",
            replay.display()
        );
        write_camera_recording(&replay, SECONDS, 1920, 1080);
    }
    let mut out = format!(
        "# fram-deploy loop on the CPU ({} threads)\n\n{SECONDS} s sessions against two simulated controllers (500 Hz RTDE, this process), cameras replayed at 30 Hz from 1920×1080 JPEG.\n\n| model | chunks | inference p50 / p99 | frame → first command p50 / p99 | left command period p50 / p99 / max | right command period p50 / p99 / max | ended |\n|---|---|---|---|---|---|---|\n",
        rayon::current_num_threads()
    );
    let tiny = dir.join("deploy_tiny.toml");
    let t =
        common::dual_arm(&std::fs::read_to_string(root().join("configs/tiny.toml")).expect("tiny"));
    std::fs::write(&tiny, t).expect("tiny config");
    run("tiny (64 px)", &tiny, &replay, &mut out);
    run(
        "paper (224 px, f32)",
        &root().join("configs/ur5e_dual_train.toml"),
        &replay,
        &mut out,
    );
    println!("{out}");
    std::fs::write(dir.join("deploy.md"), &out).expect("report");
}

//! `fram-label mcap` benchmark: a generated dual-arm recording of realistic size (12 s; per arm
//! 640×480 JPEG wrist images at 30 Hz, joint states at 125 Hz, gripper and camera info at 30 Hz;
//! written by fram-deploy's `SessionRecorder` with the shipped layout `configs/ur5e_dual.toml`)
//! is labelled as `fram-label mcap` does (`ingest::label_recording`, labels + training
//! data + no previews), best of 3, and the report gives seconds, × real time and MB/s.
//!
//! Run with `cargo bench --bench mcap`; the report is printed and written to
//! `target/bench/mcap.md`. `FRAM_MCAP_BENCH_KEEP=DIR` keeps the recording in `DIR/bench.mcap`
//! (for the Python peer of `scripts/bench-mcap.sh`).
use std::path::{Path, PathBuf};
use std::time::Instant;

use fram::data::{Arm, Layout};
use fram::ingest::{label_recording, McapSettings};
use fram::label::LabelConfig;
use fram::robot::SessionRecorder;
use image::RgbImage;

/// Length of the recording (s).
const SECONDS: f64 = 12.0;
const FPS: f64 = 30.0;
const JOINT_HZ: f64 = 125.0;
const W: u32 = 640;
const H: u32 = 480;
const K: [f64; 9] = [420.0, 0.0, 322.0, 0.0, 418.0, 238.0, 0.0, 0.0, 1.0];
const D: [f64; 5] = [-0.08, 0.01, 0.001, -0.0005, 0.0];
const T0: i64 = 1_700_000_000_000_000_000;
const RUNS: usize = 3;

fn ns(t: f64) -> i64 {
    T0 + (t * 1e9).round() as i64
}

fn joints(arm: usize, t: f64) -> [f64; 6] {
    let s = if arm == 0 { 1.0 } else { -1.0 };
    [
        s * 0.05 * t,
        -1.6 + 0.15 * (0.8 * t).sin(),
        1.7 - 0.02 * t,
        -1.7 + 0.01 * t,
        -std::f64::consts::FRAC_PI_2,
        0.05 * t,
    ]
}

/// A camera-like frame: smooth shading, a moving bright object and a fixed-seed grain, so that
/// JPEG sizes are those of real images (tens of kB at quality 90), not of flat test patterns.
fn frame(arm: usize, k: usize) -> RgbImage {
    let (cx, cy) = (
        200.0 + 8.0 * k as f64,
        240.0 + 60.0 * (k as f64 * 0.1).sin(),
    );
    let mut seed = (arm as u64 + 1) * 0x9e37_79b9_7f4a_7c15;
    RgbImage::from_fn(W, H, |x, y| {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        let grain = (seed & 31) as f64;
        let (dx, dy) = (x as f64 - cx, y as f64 - cy);
        let obj = if dx * dx + dy * dy < 2500.0 {
            120.0
        } else {
            0.0
        };
        let base = 60.0 + 80.0 * (x as f64 / W as f64) + 40.0 * (y as f64 / H as f64);
        let v = |o: f64| (base + o + grain).clamp(0.0, 255.0) as u8;
        image::Rgb([v(obj), v(0.5 * obj + 10.0 * arm as f64), v(0.2 * obj)])
    })
}

fn record(path: &Path, arms: &[Arm]) -> usize {
    let rec = SessionRecorder::create(path, arms).expect("create");
    let frames = (SECONDS * FPS) as usize;
    let joint_samples = (SECONDS * JOINT_HZ) as usize;
    // Messages in time order per topic: joints at 125 Hz, the rest at 30 Hz.
    let (mut j, mut k) = (0usize, 0usize);
    while j < joint_samples || k < frames {
        let tj = j as f64 / JOINT_HZ;
        let tk = k as f64 / FPS;
        if j < joint_samples && (k >= frames || tj <= tk) {
            for a in 0..arms.len() {
                rec.joint_state(a, ns(tj), joints(a, tj)).expect("joints");
            }
            j += 1;
        } else {
            for a in 0..arms.len() {
                let stamp = ns(tk) + a as i64 * 5_000_000;
                rec.gripper(a, stamp, (150..250).contains(&k))
                    .expect("gripper");
                rec.image(a, stamp, &frame(a, k)).expect("image");
                rec.camera_info(a, stamp, W, H, "plumb_bob", &D, K)
                    .expect("info");
            }
            k += 1;
        }
    }
    rec.finish().expect("finish");
    frames
}

fn main() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let layout_path = root.join("configs/ur5e_dual.toml");
    let (layout, arms) = Layout::load(&layout_path).expect("layout");
    let keep = std::env::var_os("FRAM_MCAP_BENCH_KEEP").map(PathBuf::from);
    let tmp = std::env::temp_dir().join(format!("fram-mcap-bench-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).expect("tmp");
    let dir = keep.clone().unwrap_or_else(|| tmp.clone());
    std::fs::create_dir_all(&dir).expect("dir");
    let rec = dir.join("bench.mcap");
    eprintln!("writing a {SECONDS} s dual-arm recording …");
    let frames = record(&rec, &arms);
    let mb = std::fs::metadata(&rec).expect("size").len() as f64 / 1e6;
    let settings = McapSettings {
        cfg: LabelConfig::default(),
        previews: 0,
    };
    let mut times = Vec::new();
    for run in 0..RUNS {
        let out = tmp.join(format!("out{run}"));
        let t = Instant::now();
        let s = label_recording(
            &rec,
            &layout_path,
            &layout,
            &arms,
            &out,
            &settings,
            &|_, _, _| {},
        )
        .expect("labels");
        times.push(t.elapsed().as_secs_f64());
        assert_eq!(s.labels.demos, 1);
        let _ = std::fs::remove_dir_all(&out);
    }
    let best = times.iter().cloned().fold(f64::INFINITY, f64::min);
    let report = format!(
        "# fram-label mcap benchmark\n\n\
         Recording: {SECONDS} s, 2 arms, {W}×{H} JPEG (quality 90) at {FPS} Hz per arm, joint \
         states at {JOINT_HZ} Hz, {mb:.1} MB; {frames} frames per arm. {} threads.\n\n\
         | runs (s) | best s | × real time | MB/s | frames/s (both arms) |\n|---|---|---|---|---|\n\
         | {} | {best:.2} | {:.1} | {:.1} | {:.0} |\n",
        rayon::current_num_threads(),
        times
            .iter()
            .map(|t| format!("{t:.2}"))
            .collect::<Vec<_>>()
            .join(" / "),
        SECONDS / best,
        mb / best,
        2.0 * frames as f64 / best,
    );
    print!("{report}");
    let bench_dir = root.join("target/bench");
    let _ = std::fs::create_dir_all(&bench_dir);
    let _ = std::fs::write(bench_dir.join("mcap.md"), &report);
    let _ = std::fs::remove_dir_all(&tmp);
}

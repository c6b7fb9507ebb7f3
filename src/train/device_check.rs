//! `fram-train device-check`: is FRAM on this device the CPU's FRAM, and how fast is it?
//!
//! Owns the GPU proof of `scripts/gpu-check.sh` (it runs anywhere; on the CPU it checks the
//! plumbing against itself, with f16 in place of bf16, which candle's CPU matmul lacks):
//! - **parity**: one set of seeded weights and one random batch, on the CPU in f32 (the
//!   reference) and on the device in f32 and in the reduced dtype: the losses of Eq. 5, the
//!   sampled chunk (same noise A_0), the predicted trajectories ẑ, and the gradients of one
//!   training step, each as a relative L2 error against its tolerance;
//! - **training**: a short `fram-train` run of the config on demo files (labelled here first),
//!   per batch size, in the reduced dtype: the loss must stay finite and fall; samples/s after
//!   the warm-up steps;
//! - **latency**: the batch-1 action chunk (encode + flow steps, text cached), per dtype.
//!
//! The result is a [`Report`] (markdown via [`Report::markdown`]).
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

use crate::label::job::{self, JobSettings};
use crate::model::checkpoint::WeightSourceSpec;
use crate::model::init::seeded_var_builder;
use crate::model::{
    trainable_vars, Batch, FlowNoise, Fram, FramConfig, LossWeights, Observation, Targets,
};
use crate::train::config::{ConfigFile, Precision};
use crate::train::run::{run, RunOptions};
use crate::util::path_io::PathIoError;

/// What can stop the check (a failed comparison is a result, not an error).
#[derive(Debug, thiserror::Error)]
pub enum DeviceCheckError {
    #[error("{0}")]
    Candle(#[from] candle_core::Error),
    #[error("labelling {path}: {message}")]
    Label { path: String, message: String },
    #[error("training at batch {batch}: {message}")]
    Train { batch: usize, message: String },
    #[error(transparent)]
    Io(#[from] PathIoError),
}

/// What to check.
#[derive(Debug, Clone)]
pub struct CheckOptions {
    pub device: Device,
    /// The model and training settings (e.g. configs/paper.toml); its weights are replaced by
    /// random ones (no hub access) and its data by `demos`.
    pub config: ConfigFile,
    /// LIBERO demo files or directories for the training runs.
    pub demos: Vec<PathBuf>,
    /// Scratch space: labels and the training runs.
    pub work: PathBuf,
    /// Optimiser steps per training run (≥ 10).
    pub steps: u64,
    /// Batch sizes of the training runs.
    pub batches: Vec<usize>,
    /// Batch of the parity comparison.
    pub parity_batch: usize,
    /// Timed chunks per dtype (after 3 warm-ups).
    pub latency_runs: usize,
}

/// One device-vs-CPU comparison.
#[derive(Debug, Clone)]
pub struct Parity {
    pub what: String,
    pub dtype: DType,
    /// ‖device − cpu‖₂ / ‖cpu‖₂ (for gradients: over all trainable parameters at once).
    pub rel: f64,
    pub tol: f64,
    /// For gradients, the parameter with the largest relative error, and that error.
    pub worst: Option<(String, f64)>,
}

impl Parity {
    pub fn pass(&self) -> bool {
        self.rel.is_finite() && self.rel <= self.tol
    }
}

/// One short training run.
#[derive(Debug, Clone)]
pub struct TrainCheck {
    pub batch: usize,
    pub dtype: DType,
    pub steps: u64,
    /// Mean loss of the first and of the last five steps.
    pub first: f64,
    pub last: f64,
    pub all_finite: bool,
    /// Samples per second over the steps after the first five.
    pub samples_per_s: f64,
}

impl TrainCheck {
    pub fn pass(&self) -> bool {
        self.all_finite && self.last < self.first
    }
}

/// Batch-1 chunk latency.
#[derive(Debug, Clone)]
pub struct Latency {
    pub dtype: DType,
    pub median_ms: f64,
    pub p90_ms: f64,
    pub runs: usize,
}

/// Everything the check found.
#[derive(Debug, Clone)]
pub struct Report {
    pub device: String,
    /// Shared libraries of the CUDA stack this process loaded (from /proc/self/maps).
    pub libraries: Vec<String>,
    pub preset: String,
    pub image_size: usize,
    pub parity: Vec<Parity>,
    pub train: Vec<TrainCheck>,
    pub latency: Vec<Latency>,
    /// Sections that could not run, with the reason.
    pub errors: Vec<String>,
    pub seconds: f64,
}

impl Report {
    pub fn passed(&self) -> bool {
        self.errors.is_empty()
            && self.parity.iter().all(Parity::pass)
            && self.train.iter().all(TrainCheck::pass)
    }

    pub fn markdown(&self) -> String {
        let ok = |p: bool| if p { "pass" } else { "**FAIL**" };
        let mut s = format!(
            "# fram device check: {}\n\n{} ({} px). Result: {}. {:.0} s.\n\nLibraries loaded:\n",
            self.device,
            self.preset,
            self.image_size,
            if self.passed() { "pass" } else { "FAIL" },
            self.seconds
        );
        if self.libraries.is_empty() {
            s.push_str("- (none of the CUDA stack)\n");
        }
        for l in &self.libraries {
            s.push_str(&format!("- `{l}`\n"));
        }
        if !self.errors.is_empty() {
            s.push_str("\n## Sections that could not run\n\n");
            for e in &self.errors {
                s.push_str(&format!("- {e}\n"));
            }
        }
        s.push_str("\n## Parity with the CPU (f32 reference)\n\n| quantity | dtype | rel. L2 error | tolerance | worst parameter | |\n|---|---|---|---|---|---|\n");
        for p in &self.parity {
            let worst = p
                .worst
                .as_ref()
                .map_or(String::new(), |(n, e)| format!("`{n}` {e:.2e}"));
            s.push_str(&format!(
                "| {} | {:?} | {:.2e} | {:.0e} | {worst} | {} |\n",
                p.what,
                p.dtype,
                p.rel,
                p.tol,
                ok(p.pass())
            ));
        }
        s.push_str("\n## Training (loss must be finite and fall)\n\n| batch | dtype | steps | loss, first 5 → last 5 | samples/s | |\n|---|---|---|---|---|---|\n");
        for t in &self.train {
            s.push_str(&format!(
                "| {} | {:?} | {} | {:.4} → {:.4} | {:.1} | {} |\n",
                t.batch,
                t.dtype,
                t.steps,
                t.first,
                t.last,
                t.samples_per_s,
                ok(t.pass())
            ));
        }
        s.push_str("\n## Chunk latency (batch 1, text cached, encode + flow steps)\n\n| dtype | median ms | p90 ms | runs |\n|---|---|---|---|\n");
        for l in &self.latency {
            s.push_str(&format!(
                "| {:?} | {:.2} | {:.2} | {} |\n",
                l.dtype, l.median_ms, l.p90_ms, l.runs
            ));
        }
        s
    }
}

/// The reduced dtype of this device: bf16 on CUDA (the paper's), f16 on the CPU.
pub fn reduced_dtype(device: &Device) -> DType {
    if device.is_cpu() {
        DType::F16
    } else {
        DType::BF16
    }
}

/// Tolerances (relative L2): f32 differs by summation order only; the reduced dtypes by their
/// 8-bit (bf16) or 11-bit (f16) mantissas through ~30 layers.
fn tolerance(dtype: DType, gradient: bool) -> f64 {
    match (dtype, gradient) {
        (DType::F32, false) => 1e-3,
        (DType::F32, true) => 1e-2,
        (_, false) => 5e-2,
        (_, true) => 2e-1,
    }
}

/// Run every check; `say` gets a line per stage.
pub fn check(opts: &CheckOptions, say: &mut dyn FnMut(&str)) -> Result<Report, DeviceCheckError> {
    let t0 = Instant::now();
    let cfg = &opts.config.model;
    let reduced = reduced_dtype(&opts.device);
    // A section that cannot run (an op without a kernel for this device or dtype, say) is
    // recorded and the others still run: one GPU session should show everything at once.
    let mut errors = Vec::new();
    let mut parity_rows = Vec::new();
    for dtype in [DType::F32, reduced] {
        say(&format!(
            "parity: {} {dtype:?} vs CPU f32",
            device_name(&opts.device)
        ));
        match parity(cfg, &opts.device, opts.parity_batch, dtype) {
            Ok(rows) => parity_rows.extend(rows),
            Err(e) => errors.push(format!("parity in {dtype:?}: {e}")),
        }
    }
    let mut latency = Vec::new();
    for dtype in [DType::F32, reduced] {
        say(&format!("latency: {dtype:?}"));
        match chunk_latency(cfg, &opts.device, dtype, opts.latency_runs) {
            Ok(l) => latency.push(l),
            Err(e) => errors.push(format!("latency in {dtype:?}: {e}")),
        }
    }
    let labels = opts.work.join("labels");
    say(&format!("labelling into {}", labels.display()));
    let mut train = Vec::new();
    match label(&opts.demos, &labels) {
        Err(e) => errors.push(format!("training skipped: {e}")),
        Ok(()) => {
            for &batch in &opts.batches {
                say(&format!("training: batch {batch}, {} steps", opts.steps));
                match train_run(opts, &labels, batch, reduced) {
                    Ok(t) => train.push(t),
                    Err(e) => errors.push(e.to_string()),
                }
            }
        }
    }
    Ok(Report {
        device: device_name(&opts.device),
        libraries: cuda_libraries(),
        preset: format!("{:?} model", cfg.variant),
        image_size: cfg.image_size,
        parity: parity_rows,
        train,
        latency,
        errors,
        seconds: t0.elapsed().as_secs_f64(),
    })
}

/// The device in words.
pub fn device_name(device: &Device) -> String {
    match device {
        Device::Cpu => format!("CPU ({} threads)", candle_core::utils::get_num_threads()),
        #[cfg(feature = "cuda")]
        Device::Cuda(d) => {
            let ctx = d.cuda_stream().context().clone();
            let name = ctx.name().unwrap_or_else(|e| format!("CUDA device ({e})"));
            match ctx.compute_capability() {
                Ok((a, b)) => format!("{name} (compute capability {a}.{b})"),
                Err(_) => name,
            }
        }
        d => format!("{d:?}"),
    }
}

/// The CUDA stack's shared libraries mapped into this process.
pub fn cuda_libraries() -> Vec<String> {
    let maps = std::fs::read_to_string("/proc/self/maps").unwrap_or_default();
    let mut libs: Vec<String> = maps
        .lines()
        .filter_map(|l| l.split_whitespace().nth(5))
        .filter(|p| {
            let f = Path::new(p)
                .file_name()
                .and_then(|f| f.to_str())
                .unwrap_or("");
            [
                "libcuda.",
                "libcublas",
                "libcurand",
                "libnvrtc",
                "libcudart",
            ]
            .iter()
            .any(|k| f.starts_with(k))
        })
        .map(str::to_string)
        .collect();
    libs.sort();
    libs.dedup();
    libs
}

/// Random inputs of one batch (text cached), made on the CPU so that every device sees the same
/// numbers; also the inputs of `benches/model.rs`.
pub struct RandomBatch {
    pub batch: Batch,
    pub a0: Tensor,
    pub tau: Tensor,
}

impl RandomBatch {
    pub fn random(cfg: &FramConfig, b: usize) -> candle_core::Result<Self> {
        let dev = &Device::Cpu;
        let (v, s, k, h) = (cfg.views.len(), cfg.image_size, cfg.k, cfg.horizon);
        let td = cfg.text.hidden_size;
        let t = cfg.text.max_position_embeddings;
        Ok(Self {
            batch: Batch {
                images: Tensor::rand(0f32, 1.0, (b, v, 3, s, s), dev)?,
                state: Tensor::randn(0f32, 1.0, (b, cfg.state_dim), dev)?,
                text_tokens: Tensor::randn(0f32, 1.0, (b, t, td), dev)?,
                text_emb: Tensor::randn(0f32, 1.0, (b, td), dev)?,
                actions: Tensor::rand(-1f32, 1.0, (b, h, cfg.action_dim), dev)?,
                action_mask: Tensor::ones((b, h), DType::F32, dev)?,
                traj: Tensor::rand(-1f32, 1.0, (b, v, k, FramConfig::POINT_DIM), dev)?,
                traj_valid: Tensor::ones((b, v, k), DType::F32, dev)?,
            },
            a0: Tensor::randn(0f32, 1.0, (b, h, cfg.action_dim), dev)?,
            tau: Tensor::rand(0f32, 1.0, b, dev)?,
        })
    }

    pub fn to(&self, dev: &Device) -> candle_core::Result<Self> {
        Ok(Self {
            batch: self.batch.to_device(dev)?,
            a0: self.a0.to_device(dev)?,
            tau: self.tau.to_device(dev)?,
        })
    }

    pub fn obs(&self) -> Observation<'_> {
        self.batch.obs()
    }

    pub fn targets(&self) -> Targets<'_> {
        self.batch.targets()
    }

    pub fn noise(&self) -> FlowNoise<'_> {
        FlowNoise {
            a0: &self.a0,
            tau: &self.tau,
        }
    }
}

/// What one model computes on one batch, on the CPU, as f32.
struct Outputs {
    /// Total, L_FM, L_BC, L_KP, L_ORI.
    losses: Vec<f32>,
    chunk: Vec<f32>,
    traj: Vec<f32>,
    grads: Vec<(String, Vec<f32>)>,
}

fn host(t: &Tensor) -> candle_core::Result<Vec<f32>> {
    t.to_dtype(DType::F32)?
        .to_device(&Device::Cpu)?
        .flatten_all()?
        .to_vec1()
}

fn outputs(fram: &Fram, varmap: &VarMap, b: &RandomBatch) -> candle_core::Result<Outputs> {
    // The chunk first: inference reads the batch-norm statistics that the training-mode loss
    // below then updates.
    let (chunk, cond) = fram.sample(&b.obs(), &b.a0)?;
    let traj = match &cond.traj {
        Some(t) => host(t)?,
        None => Vec::new(),
    };
    let l = fram.loss(
        &b.obs(),
        &b.targets(),
        &b.noise(),
        &LossWeights::default(),
        true,
    )?;
    let losses = [&l.total, &l.fm, &l.bc, &l.kp, &l.ori]
        .iter()
        .map(|t| Ok(host(t)?[0]))
        .collect::<candle_core::Result<Vec<f32>>>()?;
    let g = l.total.backward()?;
    let mut grads = Vec::new();
    for (name, var) in trainable_vars(varmap) {
        if let Some(t) = g.get(var.as_tensor()) {
            grads.push((name, host(t)?));
        }
    }
    Ok(Outputs {
        losses,
        chunk: host(&chunk)?,
        traj,
        grads,
    })
}

/// ‖a − b‖₂ / ‖b‖₂ (0 when both are empty).
fn rel_l2(a: &[f32], b: &[f32]) -> f64 {
    if a.len() != b.len() {
        return f64::INFINITY;
    }
    let (mut d, mut n) = (0f64, 0f64);
    for (x, y) in a.iter().zip(b) {
        d += (*x as f64 - *y as f64).powi(2);
        n += (*y as f64).powi(2);
    }
    if n == 0.0 {
        if d == 0.0 {
            0.0
        } else {
            f64::INFINITY
        }
    } else {
        (d / n).sqrt()
    }
}

/// Every variable's value (weights and batch-norm statistics), copied.
fn snapshot(vm: &VarMap) -> candle_core::Result<Vec<(String, Tensor)>> {
    let data = vm.data().lock().unwrap_or_else(|e| e.into_inner());
    data.iter()
        .map(|(n, v)| Ok((n.clone(), v.as_tensor().copy()?)))
        .collect()
}

/// Set `vm`'s variables (on their device) to the values of `from`.
fn restore(vm: &VarMap, from: &[(String, Tensor)]) -> candle_core::Result<()> {
    let data = vm.data().lock().unwrap_or_else(|e| e.into_inner());
    if data.len() != from.len() {
        candle_core::bail!(
            "parity: {} variables on the device model, {} on the CPU's",
            data.len(),
            from.len()
        );
    }
    for (name, value) in from {
        let Some(var) = data.get(name) else {
            candle_core::bail!("parity: {name} exists on the CPU model only");
        };
        var.set(&value.to_device(var.device())?)?;
    }
    Ok(())
}

fn parity(
    cfg: &FramConfig,
    dev: &Device,
    batch: usize,
    dtype: DType,
) -> Result<Vec<Parity>, DeviceCheckError> {
    let cpu_vm = VarMap::new();
    let cpu = Fram::new(
        cfg,
        seeded_var_builder(&cpu_vm, 14, DType::F32, &Device::Cpu),
    )?;
    // The starting values: a training-mode forward pass moves the batch-norm statistics, so
    // the device starts from these too.
    let start = snapshot(&cpu_vm)?;
    let b = RandomBatch::random(cfg, batch)?;
    let reference = outputs(&cpu, &cpu_vm, &b)?;
    let dev_vm = VarMap::new();
    let fram = Fram::new(cfg, VarBuilder::from_varmap(&dev_vm, DType::F32, dev))?
        .with_compute_dtype(dtype)?;
    restore(&dev_vm, &start)?;
    let got = outputs(&fram, &dev_vm, &b.to(dev)?)?;
    let mut out = Vec::new();
    let names = ["loss (Eq. 5 total)", "L_FM", "L_BC", "L_KP", "L_ORI"];
    for (i, n) in names.iter().enumerate() {
        out.push(Parity {
            what: n.to_string(),
            dtype,
            rel: rel_l2(&got.losses[i..=i], &reference.losses[i..=i]),
            tol: tolerance(dtype, false),
            worst: None,
        });
    }
    out.push(Parity {
        what: "chunk A_1 (same A_0)".into(),
        dtype,
        rel: rel_l2(&got.chunk, &reference.chunk),
        tol: tolerance(dtype, false),
        worst: None,
    });
    out.push(Parity {
        what: "trajectories ẑ".into(),
        dtype,
        rel: rel_l2(&got.traj, &reference.traj),
        tol: tolerance(dtype, false),
        worst: None,
    });
    out.push(gradient_parity(&got.grads, &reference.grads, dtype));
    Ok(out)
}

fn gradient_parity(
    got: &[(String, Vec<f32>)],
    want: &[(String, Vec<f32>)],
    dtype: DType,
) -> Parity {
    let (mut all_got, mut all_want) = (Vec::new(), Vec::new());
    let mut worst: Option<(String, f64)> = None;
    let mut matched = got.len() == want.len();
    for (name, w) in want {
        let Some((_, g)) = got.iter().find(|(n, _)| n == name) else {
            matched = false;
            continue;
        };
        all_got.extend_from_slice(g);
        all_want.extend_from_slice(w);
        let r = rel_l2(g, w);
        if worst.as_ref().is_none_or(|(_, e)| r > *e) {
            worst = Some((name.clone(), r));
        }
    }
    Parity {
        what: format!("gradients ({} tensors)", want.len()),
        dtype,
        rel: if matched {
            rel_l2(&all_got, &all_want)
        } else {
            f64::INFINITY
        },
        tol: tolerance(dtype, true),
        worst,
    }
}

fn chunk_latency(
    cfg: &FramConfig,
    dev: &Device,
    dtype: DType,
    runs: usize,
) -> Result<Latency, DeviceCheckError> {
    let vm = VarMap::new();
    let fram =
        Fram::new(cfg, seeded_var_builder(&vm, 15, DType::F32, dev))?.with_compute_dtype(dtype)?;
    let b = RandomBatch::random(cfg, 1)?.to(dev)?;
    let mut times = Vec::new();
    for i in 0..runs + 3 {
        let t = Instant::now();
        let (chunk, _) = fram.sample(&b.obs(), &b.a0)?;
        // Reading the chunk back waits for the device.
        std::hint::black_box(host(&chunk)?);
        if i >= 3 {
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    times.sort_by(f64::total_cmp);
    let at = |q: f64| times[((times.len() - 1) as f64 * q).round() as usize];
    Ok(Latency {
        dtype,
        median_ms: at(0.5),
        p90_ms: at(0.9),
        runs: times.len(),
    })
}

fn label(demos: &[PathBuf], out: &Path) -> Result<(), DeviceCheckError> {
    let err = |path: &Path, message: String| DeviceCheckError::Label {
        path: path.display().to_string(),
        message,
    };
    let inputs = crate::data::files::collect_inputs(demos).map_err(|e| err(out, e.to_string()))?;
    std::fs::create_dir_all(out).map_err(PathIoError::at(out))?;
    let settings = JobSettings {
        previews: 0,
        ..JobSettings::default()
    };
    for input in &inputs {
        if crate::data::files::output_path(out, input).exists() {
            continue;
        }
        job::label_file(input, out, &settings, &|| {}).map_err(|e| err(input, e.to_string()))?;
    }
    Ok(())
}

fn train_run(
    opts: &CheckOptions,
    labels: &Path,
    batch: usize,
    dtype: DType,
) -> Result<TrainCheck, DeviceCheckError> {
    let mut cfg = opts.config.clone();
    cfg.weights.text = WeightSourceSpec::random(0);
    cfg.weights.resnet = None;
    cfg.data.demos = opts.demos.clone();
    cfg.data.labels = Some(labels.to_path_buf());
    let t = &mut cfg.train;
    t.batch_size = batch;
    t.mixed_precision = if dtype == DType::F32 || opts.device.is_cpu() {
        Precision::F32
    } else {
        Precision::Bf16
    };
    t.epochs = 100_000;
    // No validation runs; one demo per task is held out only because the split needs one (the
    // paper's 5 would leave the 3-demo fixture nothing to train on).
    t.val_episodes_per_task = 1;
    t.val_every = 0;
    t.checkpoint_every = 0;
    t.last_every = opts.steps as usize + 1;
    t.metrics_every = opts.steps as usize;
    let run_dir = opts.work.join(format!("train-b{batch}"));
    if run_dir.exists() {
        std::fs::remove_dir_all(&run_dir).map_err(PathIoError::at(&run_dir))?;
    }
    let ro = RunOptions {
        run_dir,
        resume: false,
        max_steps: Some(opts.steps),
        device: opts.device.clone(),
    };
    let mut losses: Vec<(f64, Instant)> = Vec::new();
    let stop = AtomicBool::new(false);
    run(&cfg, &ro, &stop, &mut |p| {
        losses.push((p.loss, Instant::now()))
    })
    .map_err(|e| DeviceCheckError::Train {
        batch,
        message: e.to_string(),
    })?;
    let n = losses.len();
    if n < 10 {
        return Err(DeviceCheckError::Train {
            batch,
            message: format!("only {n} steps ran; the check needs at least 10"),
        });
    }
    let mean = |s: &[(f64, Instant)]| s.iter().map(|x| x.0).sum::<f64>() / s.len() as f64;
    let timed = (losses[n - 1].1 - losses[4].1).as_secs_f64();
    Ok(TrainCheck {
        batch,
        dtype: if cfg.train.mixed_precision == Precision::Bf16 {
            DType::BF16
        } else {
            DType::F32
        },
        steps: n as u64,
        first: mean(&losses[..5]),
        last: mean(&losses[n - 5..]),
        all_finite: losses.iter().all(|x| x.0.is_finite()),
        samples_per_s: (batch * (n - 5)) as f64 / timed.max(1e-9),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relative_error_is_scale_free_and_flags_mismatches() {
        assert_eq!(rel_l2(&[1.0, 2.0], &[1.0, 2.0]), 0.0);
        let r = rel_l2(&[1.1, 2.2], &[1.0, 2.0]);
        assert!((r - 0.1).abs() < 1e-6, "{r}");
        assert_eq!(rel_l2(&[1.0], &[1.0, 2.0]), f64::INFINITY);
        assert_eq!(rel_l2(&[1.0], &[0.0]), f64::INFINITY);
        assert_eq!(rel_l2(&[], &[]), 0.0);
    }

    #[test]
    fn gradient_parity_names_the_worst_tensor_and_fails_on_a_missing_one() {
        let want = vec![
            ("a".to_string(), vec![1.0, 1.0]),
            ("b".to_string(), vec![2.0]),
        ];
        let got = vec![
            ("a".to_string(), vec![1.0, 1.0]),
            ("b".to_string(), vec![3.0]),
        ];
        let p = gradient_parity(&got, &want, DType::F32);
        assert_eq!(p.worst.as_ref().map(|w| w.0.as_str()), Some("b"));
        assert!(!p.pass());
        let p = gradient_parity(&got[..1], &want, DType::F32);
        assert!(p.rel.is_infinite());
        let p = gradient_parity(&want, &want, DType::F32);
        assert!(p.pass());
    }

    #[test]
    fn a_device_copy_computes_what_the_cpu_computes_and_f16_stays_within_tolerance() {
        let cfg = FramConfig::tiny(crate::model::Variant::Fram);
        let mut p = parity(&cfg, &Device::Cpu, 2, DType::F32).expect("parity");
        p.extend(parity(&cfg, &Device::Cpu, 2, DType::F16).expect("parity"));
        let f32_rows: Vec<_> = p.iter().filter(|p| p.dtype == DType::F32).collect();
        assert!(f32_rows.len() >= 8);
        for r in &f32_rows {
            // The same device: only identical results pass this bound.
            assert!(r.rel < 1e-6, "{} {:e}", r.what, r.rel);
        }
        for r in p.iter().filter(|p| p.dtype == DType::F16) {
            assert!(r.rel > 0.0, "f16 must differ from f32: {}", r.what);
            assert!(r.pass(), "{} {:e} > {:e}", r.what, r.rel, r.tol);
        }
    }

    #[test]
    fn a_section_that_cannot_run_is_reported_and_the_others_still_run() {
        let config = ConfigFile::load(Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/configs/tiny.toml"
        )))
        .expect("tiny.toml");
        let tmp = tempfile::tempdir().expect("tmp");
        let opts = CheckOptions {
            device: Device::Cpu,
            config,
            demos: vec![tmp.path().join("missing.hdf5")],
            work: tmp.path().join("work"),
            steps: 10,
            batches: vec![2],
            parity_batch: 1,
            latency_runs: 1,
        };
        let r = check(&opts, &mut |_| {}).expect("a report");
        assert!(!r.passed());
        assert_eq!(r.errors.len(), 1, "{:?}", r.errors);
        assert!(r.errors[0].contains("training skipped"), "{:?}", r.errors);
        assert!(r.errors[0].contains("missing.hdf5"), "{:?}", r.errors);
        assert!(r.markdown().contains("could not run"));
        assert!(r.markdown().contains("Result: FAIL"));
        assert_eq!(r.latency.len(), 2);
        assert!(r.train.is_empty());
        assert!(r.parity.len() >= 16 && r.parity.iter().all(Parity::pass));
    }
}

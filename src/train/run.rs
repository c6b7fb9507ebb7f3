//! The training loop of `fram-train`.
//!
//! Determinism: the data order of every epoch, each sample's augmentation and the flow noise of
//! every step are drawn from generators seeded by (`train.seed`, step), and the optimiser and EMA
//! state are checkpointed, so N steps, a stop, a resume and N more steps reproduce 2N steps in one
//! go on CPU.
//!
//! Run directory: `metrics.jsonl` (one JSON object per line: train lines every `metrics_every`
//! steps, `"split": "val"` lines at validations), `config.toml` (the resolved config), and
//! `checkpoints/step_NNNNNNNN/` with `model.safetensors` + `model.json` (EMA weights: what
//! evaluation loads, e.g. `fram-eval --checkpoint RUN/checkpoints/last/model`) and
//! `train.safetensors` + `train.json` (raw weights, optimiser and EMA state, step, seed, config),
//! and one TensorBoard event file per invocation ([`crate::train::tensorboard`]).
//! A checkpoint directory is written under a temporary name and renamed when complete; `last` and
//! `best` are symbolic links replaced atomically. A `kill -9` at any moment leaves `last` pointing
//! at a complete checkpoint.
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use crate::data::batch::BatchData;
use crate::data::dataset::{Dataset, DatasetError, Expect, SampleRef};
use crate::model::checkpoint::{self, CheckpointMeta};
use crate::model::siglip_text::TextEncoder;
use crate::model::{trainable_vars, Batch, FlowNoise, Fram, LossWeights};
use crate::policy::{build_from_file, PolicyError};
use crate::train::config::ConfigFile;
use crate::train::optim::{Adam, AdamConfig, Ema};
use crate::train::tensorboard::{trajectory_picture, EventWriter};
use crate::util::rng::SplitMix64;
use crate::util::PathIoError;

/// Why training stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(transparent)]
    Model(#[from] PolicyError),
    #[error("{0}")]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Io(#[from] PathIoError),
    #[error("{0}")]
    Invalid(String),
    #[error("step {step}: {term} is {value}; stopped, the last good checkpoint is kept")]
    NonFinite { step: u64, term: String, value: f64 },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| PathIoError::at(path)(source).into()
}

/// Options of one invocation.
#[derive(Debug, Clone)]
pub struct RunOptions {
    pub run_dir: PathBuf,
    pub resume: bool,
    /// Stop after this many optimiser steps in total (smoke runs, tests).
    pub max_steps: Option<u64>,
    pub device: Device,
}

/// Progress reported after every step.
#[derive(Debug, Clone)]
pub struct Progress {
    pub step: u64,
    pub total_steps: u64,
    pub epoch: u64,
    pub loss: f64,
}

/// How a run ended.
#[derive(Debug, Clone)]
pub struct RunSummary {
    pub steps: u64,
    pub total_steps: u64,
    pub interrupted: bool,
    pub last_checkpoint: Option<PathBuf>,
    pub first_loss: Option<f64>,
    pub last_loss: Option<f64>,
    /// Half-written checkpoints and links that killed runs had left in `checkpoints/`, removed.
    pub removed_temporaries: Vec<PathBuf>,
}

/// `train.json` of a checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainState {
    pub format: String,
    pub step: u64,
    pub epoch: u64,
    pub seed: u64,
    pub best_val: Option<f64>,
    pub config: ConfigFile,
}

const TRAIN_FORMAT: &str = "fram-train-state/1";

/// Stop flag set by SIGINT / SIGTERM.
pub fn install_signal_flag() -> Result<Arc<AtomicBool>, TrainError> {
    let flag = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&flag)).map_err(io(Path::new("signal")))?;
    }
    Ok(flag)
}

fn to_tensors(
    b: &BatchData,
    instr: &[&str],
    text: &TextEncoder,
    dev: &Device,
) -> Result<Batch, TrainError> {
    let n = b.batch;
    let t = |v: &[f32], s: &[usize]| Tensor::from_vec(v.to_vec(), s, dev);
    let (tokens, emb) = text
        .encode(instr)
        .map_err(|e| TrainError::Invalid(format!("text encoder: {e}")))?;
    Ok(Batch {
        images: t(&b.images, &[n, b.views, 3, b.size, b.size])?,
        state: t(&b.state, &[n, b.state.len() / n.max(1)])?,
        actions: t(&b.actions, &[n, b.horizon, b.action_dim])?,
        action_mask: t(&b.action_mask, &[n, b.horizon])?,
        traj: t(&b.traj, &[n, b.views, b.k, 9])?,
        traj_valid: t(&b.traj_valid, &[n, b.views, b.k])?,
        text_tokens: tokens,
        text_emb: emb,
    })
}

fn noise(
    seed: u64,
    step: u64,
    n: usize,
    h: usize,
    da: usize,
    dev: &Device,
) -> Result<(Tensor, Tensor), TrainError> {
    let mut r = SplitMix64::new(seed ^ step.wrapping_mul(0xA24B_AED4_963E_E407) ^ 0xF10);
    let a0 = Tensor::from_vec(r.normals(n * h * da), (n, h, da), dev)?;
    let tau: Vec<f32> = (0..n).map(|_| r.uniform() as f32).collect();
    Ok((a0, Tensor::from_vec(tau, n, dev)?))
}

/// Samples of step `step`: `batch` consecutive positions of the concatenated epoch orders.
fn step_samples(ds: &Dataset, seed: u64, step: u64, batch: usize) -> (Vec<SampleRef>, u64) {
    let n = ds.train_samples().len() as u64;
    let start = step * batch as u64;
    let mut out = Vec::with_capacity(batch);
    let mut epoch = start / n;
    let mut order = ds.epoch_order(seed, epoch);
    for c in start..start + batch as u64 {
        if c / n != epoch {
            epoch = c / n;
            order = ds.epoch_order(seed, epoch);
        }
        out.push(ds.train_samples()[order[(c % n) as usize] as usize]);
    }
    (out, start / n)
}

/// Every variable, sorted by name.
fn all_vars(varmap: &VarMap) -> Vec<(String, Var)> {
    let data = varmap.data().lock().unwrap_or_else(|e| e.into_inner());
    let mut v: Vec<(String, Var)> = data.iter().map(|(n, v)| (n.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

fn write_json(path: &Path, value: &impl Serialize) -> Result<(), TrainError> {
    let text = serde_json::to_string_pretty(value)
        .map_err(|e| TrainError::Invalid(format!("{}: {e}", path.display())))?;
    crate::util::fs::write_bytes(path, text.as_bytes()).map_err(io(path))
}

fn sync_file(path: &Path) -> Result<(), TrainError> {
    std::fs::File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(io(path))
}

/// The pid in the name of a temporary that [`save_checkpoint`] or [`flip_link`] makes in
/// `checkpoints/`: `.tmp-<step name>-<pid>` (a checkpoint being written) or `.<link>.tmp-<pid>`.
fn checkpoint_temp_pid(name: &str) -> Option<u32> {
    if let Some(rest) = name.strip_prefix(".tmp-") {
        return rest.rsplit_once('-')?.1.parse().ok();
    }
    let rest = name.strip_prefix('.')?;
    rest.split_once(".tmp-")?.1.parse().ok()
}

/// Point symlink `link` at `target` (a sibling name) atomically.
fn flip_link(dir: &Path, link: &str, target: &str) -> Result<(), TrainError> {
    let tmp = dir.join(format!(".{link}.tmp-{}", std::process::id()));
    let _ = std::fs::remove_file(&tmp);
    std::os::unix::fs::symlink(target, &tmp).map_err(io(&tmp))?;
    std::fs::rename(&tmp, dir.join(link)).map_err(io(&dir.join(link)))
}

struct Ckpt<'a> {
    cfg: &'a ConfigFile,
    varmap: &'a VarMap,
    opt: &'a Adam,
    ema: &'a mut Ema,
    norm: &'a crate::model::normalize::Normalization,
    native_size: Option<usize>,
}

/// Write checkpoint `step` and point `last` (and `best` when asked) at it.
fn save_checkpoint(
    run: &Path,
    c: &mut Ckpt,
    state: &TrainState,
    best: bool,
    keep: bool,
) -> Result<PathBuf, TrainError> {
    let dir = run.join("checkpoints");
    std::fs::create_dir_all(&dir).map_err(io(&dir))?;
    let name = format!("step_{:08}", state.step);
    let tmp = dir.join(format!(".tmp-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    // train.safetensors: raw weights and buffers, optimiser and EMA state.
    let mut t: HashMap<String, Tensor> = HashMap::new();
    for (n, v) in all_vars(c.varmap) {
        t.insert(format!("raw.{n}"), v.as_tensor().copy()?);
    }
    for (n, v) in c.opt.state()? {
        t.insert(format!("adam.{n}"), v);
    }
    for (n, v) in c.ema.tensors()? {
        t.insert(format!("ema.{n}"), v);
    }
    let tp = tmp.join("train.safetensors");
    candle_core::safetensors::save(&t, &tp)?;
    sync_file(&tp)?;
    write_json(&tmp.join("train.json"), state)?;
    // model.safetensors: EMA weights (+ current buffers), loadable for inference.
    let vars = trainable_vars(c.varmap);
    c.ema.swap(&vars)?;
    let meta = CheckpointMeta {
        format: checkpoint::FORMAT.into(),
        model: c.cfg.model.clone(),
        text_weights: c.cfg.weights.text.clone(),
        info: serde_json::Map::from_iter([
            ("step".to_string(), serde_json::json!(state.step)),
            ("weights".to_string(), serde_json::json!("ema")),
        ]),
        normalization: Some(c.norm.clone()),
        images: Some(checkpoint::ImageProvenance {
            native_size: c.native_size,
            model_size: c.cfg.model.image_size,
        }),
    };
    let saved = checkpoint::save(c.varmap, &meta, &tmp.join("model"));
    c.ema.swap(&vars)?;
    saved.map_err(|e| TrainError::Invalid(e.to_string()))?;
    if let Ok(d) = std::fs::File::open(&tmp) {
        let _ = d.sync_all();
    }
    let final_dir = dir.join(&name);
    let _ = std::fs::remove_dir_all(&final_dir);
    std::fs::rename(&tmp, &final_dir).map_err(io(&final_dir))?;
    flip_link(&dir, "last", &name)?;
    if best {
        flip_link(&dir, "best", &name)?;
    }
    if keep {
        let _ = std::fs::write(final_dir.join("KEEP"), b"periodic\n");
    }
    // Remove checkpoints that are neither `last`, `best` nor periodic (kept).
    let target = |link: &str| std::fs::read_link(dir.join(link)).ok();
    let (last_t, best_t) = (target("last"), target("best"));
    if let Ok(entries) = std::fs::read_dir(&dir) {
        for e in entries.flatten() {
            let n = PathBuf::from(e.file_name());
            let is_step = n.to_string_lossy().starts_with("step_");
            let linked = last_t.as_ref() == Some(&n) || best_t.as_ref() == Some(&n);
            if is_step && !linked && !e.path().join("KEEP").exists() {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
    }
    Ok(final_dir)
}

/// Restore raw weights, optimiser and EMA from `checkpoints/last`.
fn restore(
    run: &Path,
    varmap: &VarMap,
    opt: &mut Adam,
    ema: &mut Ema,
) -> Result<TrainState, TrainError> {
    let dir = run.join("checkpoints/last");
    let jp = dir.join("train.json");
    let text = std::fs::read_to_string(&jp).map_err(io(&jp))?;
    let state: TrainState = serde_json::from_str(&text)
        .map_err(|e| TrainError::Invalid(format!("{}: {e}", jp.display())))?;
    if state.format != TRAIN_FORMAT {
        return Err(TrainError::Invalid(format!(
            "{}: format {}",
            jp.display(),
            state.format
        )));
    }
    let tp = dir.join("train.safetensors");
    let t = candle_core::safetensors::load(&tp, &Device::Cpu)?;
    for (n, v) in all_vars(varmap) {
        let src = t
            .get(&format!("raw.{n}"))
            .ok_or_else(|| TrainError::Invalid(format!("{}: no raw.{n}", tp.display())))?;
        v.set(&src.to_device(v.device())?)?;
    }
    let strip = |prefix: &str| -> HashMap<String, Tensor> {
        t.iter()
            .filter_map(|(k, v)| k.strip_prefix(prefix).map(|s| (s.to_string(), v.clone())))
            .collect()
    };
    opt.load_state(&strip("adam."))?;
    ema.load(&strip("ema."))?;
    Ok(state)
}

/// Keep only metric lines of steps ≤ `step` (after a resume from an earlier checkpoint).
fn truncate_metrics(path: &Path, step: u64) -> Result<(), TrainError> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let kept: Vec<&str> = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v.get("step").and_then(|s| s.as_u64()))
                .is_some_and(|s| s <= step)
        })
        .collect();
    let text: String = kept.iter().map(|l| format!("{l}\n")).collect();
    crate::util::fs::write_bytes(path, text.as_bytes()).map_err(io(path))
}

fn scalar(t: &Tensor) -> Result<f64, TrainError> {
    Ok(f64::from(t.to_dtype(DType::F32)?.to_scalar::<f32>()?))
}

/// Train according to `cfg`. `stop` ends the run cleanly (checkpoint written) when set.
/// A batch from the loader thread: its step, its epoch, the data and the samples it holds.
type Loaded = Result<(u64, u64, BatchData, Vec<SampleRef>), DatasetError>;

/// Time and samples since the last metrics line.
struct Window {
    start: Instant,
    samples: usize,
    /// Seconds in data, forward, backward and optimiser.
    phases: [f64; 4],
}

impl Window {
    fn new() -> Self {
        Self {
            start: Instant::now(),
            samples: 0,
            phases: [0.0; 4],
        }
    }
}

/// What one optimisation step measured: the loss terms (total first) and the gradient norm.
struct StepReport {
    losses: Vec<(&'static str, f64)>,
    grad_norm: f64,
}

/// One training run between its set-up ([`Trainer::new`], which resumes when asked) and its last
/// checkpoint: [`Trainer::step`] (one optimisation step), [`Trainer::log`] (the metrics line),
/// [`Trainer::validate`] (the EMA weights on the validation split) and [`Trainer::checkpoint`].
struct Trainer<'a> {
    cfg: &'a ConfigFile,
    run_dir: &'a Path,
    dev: &'a Device,
    ds: Arc<Dataset>,
    model: Fram,
    varmap: VarMap,
    text: TextEncoder,
    vars: Vec<(String, Var)>,
    opt: Adam,
    ema: Ema,
    weights: LossWeights,
    norm: crate::model::normalize::Normalization,
    native_size: Option<usize>,
    metrics: std::fs::File,
    metrics_path: PathBuf,
    /// The TensorBoard event file of this invocation.
    events: EventWriter,
    batches: std::sync::mpsc::Receiver<Loaded>,
    loader: Option<std::thread::JoinHandle<()>>,
    /// Optimisation steps done (the next step's index).
    done: u64,
    epoch: u64,
    best_val: Option<f64>,
    /// Steps of the planned run (all epochs), and where this invocation stops (`--steps`).
    full: u64,
    total: u64,
    window: Window,
}

impl<'a> Trainer<'a> {
    /// Checks the run directory (a fresh run must not overwrite one, `--resume` needs a
    /// checkpoint), removes the temporaries of killed runs (returned), opens the data, builds
    /// the model, optimiser and EMA (restored on resume), and starts the loader thread.
    fn new(cfg: &'a ConfigFile, opts: &'a RunOptions) -> Result<(Self, Vec<PathBuf>), TrainError> {
        let run_dir = &opts.run_dir;
        let last = run_dir.join("checkpoints/last");
        if !opts.resume && last.exists() {
            return Err(TrainError::Invalid(format!(
                "{} already holds a run: pass --resume to continue it or choose another --run-dir",
                run_dir.display()
            )));
        }
        if opts.resume && !last.exists() {
            return Err(TrainError::Invalid(format!(
                "--resume: {} has no checkpoint to resume from",
                run_dir.display()
            )));
        }
        std::fs::create_dir_all(run_dir).map_err(io(run_dir))?;
        let ckpt_dir = run_dir.join("checkpoints");
        let removed = crate::util::fs::remove_stale_in(&ckpt_dir, checkpoint_temp_pid)
            .map_err(io(&ckpt_dir))?;
        let m = &cfg.model;
        let tc = &cfg.train;
        let dev = &opts.device;
        let ds = Dataset::open(
            &cfg.data.demos,
            cfg.data.labels.as_deref(),
            &Expect::of(m),
            tc.val_episodes_per_task,
        )?;
        let (model, varmap, text) = build_from_file(m, &cfg.weights, tc.seed, dev)?;
        // bf16 autocast on CUDA: f32 master weights, bf16 activations, f32 losses and gradients.
        let model = match (dev.is_cuda(), tc.mixed_precision) {
            (true, crate::train::config::Precision::Bf16) => {
                model.with_compute_dtype(DType::BF16)?
            }
            _ => model,
        };
        let vars = trainable_vars(&varmap);
        let mut opt = Adam::new(
            crate::train::optim::backbone_groups(&vars, tc.backbone_lr, tc.lr),
            AdamConfig::default(),
        )?;
        let mut ema = Ema::new(&vars, tc.ema_decay)?;
        let (mut done, mut best_val) = (0u64, None);
        if opts.resume {
            let st = restore(run_dir, &varmap, &mut opt, &mut ema)?;
            if st.config.model != cfg.model || st.config.train != cfg.train {
                return Err(TrainError::Invalid(format!(
                    "--resume: the config differs from the one the run was started with (see {})",
                    run_dir.join("config.toml").display()
                )));
            }
            done = st.step;
            best_val = st.best_val;
        }
        let metrics_path = run_dir.join("metrics.jsonl");
        if opts.resume {
            truncate_metrics(&metrics_path, done)?;
        }
        let resolved = toml::to_string(cfg).map_err(|e| TrainError::Invalid(e.to_string()))?;
        std::fs::write(run_dir.join("config.toml"), resolved).map_err(io(run_dir))?;
        let n_train = ds.train_samples().len() as u64;
        let per_epoch = n_train.div_ceil(tc.batch_size as u64).max(1);
        // The planned length of the run; `--steps` may stop it earlier (without the
        // end-of-training validation and metrics line, so that a capped run and its resumption
        // equal one long run).
        let full = per_epoch * tc.epochs as u64;
        let total = opts.max_steps.map_or(full, |s| s.min(full));
        let metrics = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&metrics_path)
            .map_err(io(&metrics_path))?;
        let events = EventWriter::create(run_dir, done, opts.resume)?;
        let norm = ds.normalization().clone();
        let native_size = ds.native_image_size();
        let ds = Arc::new(ds);
        let (batches, loader) = spawn_loader(&ds, cfg, done, total);
        let trainer = Trainer {
            cfg,
            run_dir,
            dev,
            ds,
            model,
            varmap,
            text,
            vars,
            opt,
            ema,
            weights: LossWeights {
                kp: tc.lambda_kp,
                ori: tc.lambda_ori,
            },
            norm,
            native_size,
            metrics,
            metrics_path,
            events,
            batches,
            loader: Some(loader),
            done,
            epoch: 0,
            best_val,
            full,
            total,
            window: Window::new(),
        };
        Ok((trainer, removed))
    }

    /// One optimisation step on the loader's next batch: loss (every term must be finite),
    /// backward, clipped Adam (the gradient norm must be finite), EMA.
    fn step(&mut self) -> Result<StepReport, TrainError> {
        let tc = &self.cfg.train;
        let t0 = Instant::now();
        let (s, epoch, b, samples) = self
            .batches
            .recv()
            .map_err(|_| TrainError::Invalid("data loader stopped".into()))??;
        debug_assert_eq!(s, self.done);
        self.epoch = epoch;
        let step = self.done;
        let instr: Vec<&str> = samples.iter().map(|x| self.ds.instruction(*x)).collect();
        let x = to_tensors(&b, &instr, &self.text, self.dev)?;
        let (a0, tau) = noise(tc.seed, step, b.batch, b.horizon, b.action_dim, self.dev)?;
        let t1 = Instant::now();
        let l = self.model.loss(
            &x.obs(),
            &x.targets(),
            &FlowNoise { a0: &a0, tau: &tau },
            &self.weights,
            true,
        )?;
        let terms = [
            ("total", &l.total),
            ("fm", &l.fm),
            ("bc", &l.bc),
            ("kp", &l.kp),
            ("ori", &l.ori),
        ];
        let mut losses = Vec::with_capacity(terms.len());
        for (name, t) in terms {
            let v = scalar(t)?;
            if !v.is_finite() {
                return Err(TrainError::NonFinite {
                    step,
                    term: format!("loss term L_{name}"),
                    value: v,
                });
            }
            losses.push((name, v));
        }
        let t2 = Instant::now();
        let grads = l.total.backward()?;
        let t3 = Instant::now();
        let stats =
            self.opt
                .step_with_ema(&grads, Some(tc.grad_clip), &mut self.ema, &self.vars)?;
        if !stats.grad_norm.is_finite() {
            return Err(TrainError::NonFinite {
                step,
                term: "the gradient norm".into(),
                value: stats.grad_norm,
            });
        }
        let t4 = Instant::now();
        for (acc, (a, b)) in
            self.window
                .phases
                .iter_mut()
                .zip([(t0, t1), (t1, t2), (t2, t3), (t3, t4)])
        {
            *acc += (b - a).as_secs_f64();
        }
        self.window.samples += b.batch;
        self.done += 1;
        Ok(StepReport {
            losses,
            grad_norm: stats.grad_norm,
        })
    }

    /// Writes the train metrics line when one is due (every `metrics_every` steps and at the
    /// end of the planned run), with the throughput and time shares since the last one.
    fn log(&mut self, r: &StepReport) -> Result<(), TrainError> {
        let tc = &self.cfg.train;
        if self.done % tc.metrics_every as u64 != 0 && self.done != self.full {
            return Ok(());
        }
        let w = &self.window;
        let secs = w.start.elapsed().as_secs_f64().max(1e-9);
        let mut line = serde_json::Map::new();
        line.insert("step".into(), self.done.into());
        line.insert("split".into(), "train".into());
        line.insert("epoch".into(), self.epoch.into());
        for (n, v) in &r.losses {
            line.insert((*n).into(), serde_json::json!(v));
        }
        line.insert("grad_norm".into(), serde_json::json!(r.grad_norm));
        line.insert("lr".into(), serde_json::json!(tc.lr));
        line.insert("backbone_lr".into(), serde_json::json!(tc.backbone_lr));
        line.insert(
            "samples_per_s".into(),
            serde_json::json!(w.samples as f64 / secs),
        );
        let wall = w.phases.iter().sum::<f64>().max(1e-9);
        let names = [
            "time_data",
            "time_forward",
            "time_backward",
            "time_optimizer",
        ];
        for (n, t) in names.iter().zip(w.phases) {
            line.insert((*n).into(), serde_json::json!(t / wall));
        }
        self.write_metrics(line)?;
        self.window = Window::new();
        Ok(())
    }

    /// Validates the EMA weights when a validation is due (every `val_every` steps and at the
    /// end of the planned run, when there is a validation split), writes the val metrics line
    /// and returns whether this is the best validation so far.
    fn validate(&mut self) -> Result<bool, TrainError> {
        let tc = &self.cfg.train;
        let due =
            tc.val_every > 0 && (self.done % tc.val_every as u64 == 0 || self.done == self.full);
        if !due || self.ds.val_samples().is_empty() {
            return Ok(false);
        }
        self.ema.swap(&self.vars)?;
        let v = validation(
            &self.model,
            &self.ds,
            self.cfg,
            &self.text,
            self.dev,
            &self.weights,
        );
        self.ema.swap(&self.vars)?;
        let (loss, mut line, picture) = v?;
        line.insert("step".into(), self.done.into());
        line.insert("split".into(), "val".into());
        self.write_metrics(line)?;
        if let Some(img) = picture {
            self.events.image(self.done, "val/trajectories", &img)?;
        }
        let best = self.best_val.is_none_or(|b| loss < b);
        if best {
            self.best_val = Some(loss);
        }
        Ok(best)
    }

    fn write_metrics(
        &mut self,
        line: serde_json::Map<String, serde_json::Value>,
    ) -> Result<(), TrainError> {
        let path = &self.metrics_path;
        // Every number of the line as a TensorBoard scalar `<split>/<key>`.
        let split = line
            .get("split")
            .and_then(|s| s.as_str())
            .unwrap_or("train");
        let scalars: Vec<(String, f64)> = line
            .iter()
            .filter(|(k, _)| *k != "step")
            .filter_map(|(k, v)| v.as_f64().map(|x| (format!("{split}/{k}"), x)))
            .collect();
        self.events.scalars(self.done, &scalars)?;
        writeln!(self.metrics, "{}", serde_json::Value::Object(line)).map_err(io(path))?;
        self.metrics.flush().map_err(io(path))
    }

    /// Whether a checkpoint is due after this step: every `last_every` and `checkpoint_every`
    /// steps, at a new best validation and at the last step of this invocation.
    fn checkpoint_due(&self, best: bool) -> bool {
        let tc = &self.cfg.train;
        let periodic = tc.checkpoint_every > 0 && self.done % tc.checkpoint_every as u64 == 0;
        self.done % tc.last_every as u64 == 0 || periodic || best || self.done == self.total
    }

    /// Writes the checkpoint of the steps done, points `last` (and `best` when `best`) at it,
    /// and keeps it past the next one when it is a `checkpoint_every` step.
    fn checkpoint(&mut self, best: bool) -> Result<PathBuf, TrainError> {
        let tc = &self.cfg.train;
        let keep = tc.checkpoint_every > 0 && self.done % tc.checkpoint_every as u64 == 0;
        save_checkpoint(
            self.run_dir,
            &mut Ckpt {
                cfg: self.cfg,
                varmap: &self.varmap,
                opt: &self.opt,
                ema: &mut self.ema,
                norm: &self.norm,
                native_size: self.native_size,
            },
            &TrainState {
                format: TRAIN_FORMAT.into(),
                step: self.done,
                epoch: self.epoch,
                seed: tc.seed,
                best_val: self.best_val,
                config: self.cfg.clone(),
            },
            best,
            keep,
        )
    }
}

impl Drop for Trainer<'_> {
    /// Ends the loader thread: with the receiver gone its next send fails and it returns.
    fn drop(&mut self) {
        let (_, closed) = std::sync::mpsc::sync_channel(1);
        drop(std::mem::replace(&mut self.batches, closed));
        if let Some(loader) = self.loader.take() {
            let _ = loader.join();
        }
    }
}

/// The loader thread: prepares the batches of steps `from..to` ahead of the model, in step
/// order, at most `prefetch_batches` ahead.
fn spawn_loader(
    ds: &Arc<Dataset>,
    cfg: &ConfigFile,
    from: u64,
    to: u64,
) -> (
    std::sync::mpsc::Receiver<Loaded>,
    std::thread::JoinHandle<()>,
) {
    let tc = &cfg.train;
    let (tx, rx) = std::sync::mpsc::sync_channel::<Loaded>(tc.prefetch_batches.max(1));
    let ds = Arc::clone(ds);
    let size = cfg.model.image_size;
    let augment = (tc.augment != crate::data::augment::AugmentConfig::none()).then_some(tc.augment);
    let (seed, batch) = (tc.seed, tc.batch_size);
    let handle = std::thread::spawn(move || {
        for s in from..to {
            let (samples, epoch) = step_samples(&ds, seed, s, batch);
            let draws = augment.as_ref().map(|a| (a, seed ^ s.wrapping_mul(31)));
            let r = ds.batch(&samples, size, draws, 0).map(|mut b| {
                ds.normalize_batch(&mut b);
                (s, epoch, b, samples)
            });
            if tx.send(r).is_err() {
                return;
            }
        }
    });
    (rx, handle)
}

/// Trains `cfg` into `opts.run_dir` until the planned run or `--steps` is done or `stop` is
/// set (then the steps done so far are checkpointed), reporting each step to `on_progress`.
pub fn run(
    cfg: &ConfigFile,
    opts: &RunOptions,
    stop: &AtomicBool,
    on_progress: &mut dyn FnMut(&Progress),
) -> Result<RunSummary, TrainError> {
    let (mut t, removed_temporaries) = Trainer::new(cfg, opts)?;
    let mut summary = RunSummary {
        steps: t.done,
        total_steps: t.total,
        interrupted: false,
        last_checkpoint: None,
        first_loss: None,
        last_loss: None,
        removed_temporaries,
    };
    while t.done < t.total {
        if stop.load(Ordering::SeqCst) {
            summary.interrupted = true;
            break;
        }
        let r = t.step()?;
        let loss = r.losses[0].1;
        summary.first_loss.get_or_insert(loss);
        summary.last_loss = Some(loss);
        summary.steps = t.done;
        on_progress(&Progress {
            step: t.done,
            total_steps: t.total,
            epoch: t.epoch,
            loss,
        });
        t.log(&r)?;
        let best = t.validate()?;
        if t.checkpoint_due(best) {
            summary.last_checkpoint = Some(t.checkpoint(best)?);
        }
    }
    let step_dir = format!("step_{:08}", t.done);
    if summary.interrupted
        && summary
            .last_checkpoint
            .as_ref()
            .is_none_or(|p| !p.ends_with(&step_dir))
    {
        summary.last_checkpoint = Some(t.checkpoint(false)?);
    }
    Ok(summary)
}

/// Validation with the current (EMA) weights: mean losses over `val_batches` fixed batches and
/// the trajectory error in pixels at the model resolution (valid points, u and v).
fn validation(
    model: &Fram,
    ds: &Dataset,
    cfg: &ConfigFile,
    text: &TextEncoder,
    dev: &Device,
    w: &LossWeights,
) -> Result<ValidationResult, TrainError> {
    let tc = &cfg.train;
    let val = ds.val_samples();
    let stride = (val.len() / (tc.val_batches * tc.batch_size).max(1)).max(1);
    let picked: Vec<SampleRef> = val
        .iter()
        .step_by(stride)
        .take(tc.val_batches * tc.batch_size)
        .copied()
        .collect();
    let (mut sums, mut n) = ([0f64; 5], 0usize);
    let (mut px, mut px_n) = (0f64, 0f64);
    let mut picture = None;
    for (bi, chunk) in picked.chunks(tc.batch_size).enumerate() {
        let mut b = ds.batch(chunk, cfg.model.image_size, None, 0)?;
        ds.normalize_batch(&mut b);
        let instr: Vec<&str> = chunk.iter().map(|x| ds.instruction(*x)).collect();
        let x = to_tensors(&b, &instr, text, dev)?;
        let (a0, tau) = noise(
            tc.seed ^ 0x7A1,
            bi as u64,
            b.batch,
            b.horizon,
            b.action_dim,
            dev,
        )?;
        let obs = x.obs();
        let l = model.loss(
            &obs,
            &x.targets(),
            &FlowNoise { a0: &a0, tau: &tau },
            w,
            false,
        )?;
        for (s, t) in sums.iter_mut().zip([&l.total, &l.fm, &l.bc, &l.kp, &l.ori]) {
            *s += scalar(t)? * chunk.len() as f64;
        }
        n += chunk.len();
        if let Some(z) = model.encode(&obs, false)?.traj {
            if bi == 0 {
                let pred = z.get(0)?.narrow(2, 0, 2)?.to_dtype(DType::F32)?;
                let pred = pred.flatten_all()?.to_vec1::<f32>()?;
                picture = Some(trajectory_picture(&b, 0, &cfg.model.views, &pred));
            }
            let half = cfg.model.image_size as f64 / 2.0;
            let d = (z.narrow(3, 0, 2)? - x.traj.narrow(3, 0, 2)?)?;
            let dist = d.sqr()?.sum_keepdim(3)?.sqrt()?.squeeze(3)?; // (B, V, K) normalised
            let m = &x.traj_valid;
            px += scalar(&(dist * m)?.sum_all()?)? * half;
            px_n += scalar(&m.sum_all()?)?;
        }
    }
    let n = n.max(1) as f64;
    let mut line = serde_json::Map::new();
    for (k, s) in ["total", "fm", "bc", "kp", "ori"].iter().zip(sums) {
        line.insert((*k).into(), serde_json::json!(s / n));
    }
    let action = (sums[1] + sums[2]) / n;
    line.insert("action".into(), serde_json::json!(action));
    if px_n > 0.0 {
        line.insert("traj_px".into(), serde_json::json!(px / px_n));
    }
    let picked = match tc.best_metric {
        crate::train::config::BestMetric::Action => action,
        crate::train::config::BestMetric::Total => sums[0] / n,
    };
    Ok((picked, line, picture))
}

/// What [`validation`] returns: the metric that picks the best checkpoint, the val metrics
/// line, and the trajectory picture of the first validation sample (models with a trajectory
/// head).
type ValidationResult = (
    f64,
    serde_json::Map<String, serde_json::Value>,
    Option<image::RgbImage>,
);

#[cfg(test)]
mod tests {
    use super::checkpoint_temp_pid;

    #[test]
    fn checkpoint_temporaries_are_recognised_by_name() {
        assert_eq!(checkpoint_temp_pid(".tmp-step_00000040-1234"), Some(1234));
        assert_eq!(checkpoint_temp_pid(".last.tmp-77"), Some(77));
        assert_eq!(checkpoint_temp_pid(".best.tmp-9"), Some(9));
        for name in [
            "step_00000040",
            "last",
            ".tmp-step_00000040",
            ".last.tmp-",
            "best",
        ] {
            assert_eq!(checkpoint_temp_pid(name), None, "{name}");
        }
    }
}

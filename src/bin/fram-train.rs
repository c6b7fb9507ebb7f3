//! `fram-train`: fit FRAM from a TOML config (§IV-A of the paper).
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use clap::{Args, Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};

use fram::model::{param_breakdown, Fram};
use fram::train::{install_signal_flag, run, ConfigFile, RunOptions};

#[derive(Parser)]
#[command(
    name = "fram-train",
    version,
    about = "Train the FRAM policy (candle) from a TOML config",
    args_conflicts_with_subcommands = true
)]
struct Cli {
    #[command(subcommand)]
    cmd: Option<Cmd>,
    #[command(flatten)]
    train: TrainArgs,
}

#[derive(Clone, Copy, ValueEnum)]
enum DeviceArg {
    Cpu,
    Cuda,
}

#[derive(Args)]
struct TrainArgs {
    /// Config file (configs/*.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Run directory (metrics, checkpoints). Default: runs/<config name>.
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Continue the run in --run-dir from its last checkpoint.
    #[arg(long)]
    resume: bool,
    /// Stop after N optimiser steps in total (smoke runs).
    #[arg(long)]
    steps: Option<u64>,
    /// Demo files/directories replacing the config's [data] demos (labels found beside them).
    #[arg(long, num_args = 1..)]
    data: Vec<PathBuf>,
    /// Compute device (cuda needs a build with --features cuda).
    #[arg(long, value_enum, default_value = "cpu")]
    device: DeviceArg,
}

#[derive(Subcommand)]
enum Cmd {
    /// Print the per-module parameter breakdown of a config's model, then `total N` and
    /// `trainable N`.
    Params {
        #[arg(long)]
        config: PathBuf,
    },
    /// Write an untrained checkpoint of a config's model (fresh weights from --seed, the
    /// config's text encoder and ResNet initialisation), e.g. to benchmark or smoke-test
    /// fram-eval before any training.
    Init {
        #[arg(long)]
        config: PathBuf,
        /// Checkpoint NAME (NAME.safetensors + NAME.json); never overwritten.
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Write identity action/state statistics (mean 0, std 1) instead of computing them from
        /// the config's [data]: for benchmarks and smoke tests of untrained checkpoints only (the
        /// actions are then in the model's unscaled output units).
        #[arg(long)]
        identity_normalization: bool,
    },
    /// Check a compute device against the CPU and measure it (what scripts/gpu-check.sh runs on
    /// a GPU machine): the losses, the sampled chunk, the trajectories and one step's gradients
    /// on the same random weights in f32 and bf16 (f16 on the CPU) against the CPU's f32, with
    /// tolerances; a short training run per --batches in bf16 (loss finite and falling,
    /// samples/s); the batch-1 chunk latency. Writes OUT/device-check.md; exits 1 when a
    /// comparison or a training run fails.
    DeviceCheck {
        /// Device to check.
        #[arg(long, value_enum, default_value = "cuda")]
        device: DeviceArg,
        /// Model and training settings (random weights replace its [weights]; --data its [data]).
        #[arg(long, default_value = "configs/paper.toml")]
        config: PathBuf,
        /// LIBERO demo files/directories to train on (labelled into OUT/work/labels first).
        #[arg(long, num_args = 1.., default_value = "tests/fixtures/libero")]
        data: Vec<PathBuf>,
        /// Report folder (device-check.md); scratch files go to OUT/work unless --work.
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        work: Option<PathBuf>,
        /// Optimiser steps per training run.
        #[arg(long, default_value_t = 50)]
        steps: u64,
        /// Batch sizes of the training runs, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "8,64")]
        batches: Vec<usize>,
        /// Batch of the CPU comparison.
        #[arg(long, default_value_t = 2)]
        parity_batch: usize,
        /// Timed chunks per dtype.
        #[arg(long, default_value_t = 30)]
        latency_runs: usize,
    },
    /// Draw the curves of a run's metrics.jsonl to RUN/curves.png (or --out).
    Plot {
        run: PathBuf,
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

fn main() -> ExitCode {
    // Before any thread starts (see data::startup).
    fram::data::prepare_process();
    let cli = Cli::parse();
    let r = match cli.cmd {
        Some(Cmd::Params { config }) => params(&config),
        Some(Cmd::Init {
            config,
            out,
            seed,
            identity_normalization,
        }) => init(&config, &out, seed, identity_normalization),
        Some(Cmd::Plot { run, out }) => plot(&run, out),
        Some(Cmd::DeviceCheck {
            device,
            config,
            data,
            out,
            work,
            steps,
            batches,
            parity_batch,
            latency_runs,
        }) => (|| {
            let work = work.unwrap_or_else(|| out.join("work"));
            let opts = fram::train::device_check::CheckOptions {
                device: make_device(device)?,
                config: ConfigFile::load(&config)?,
                demos: data,
                work,
                steps,
                batches,
                parity_batch,
                latency_runs,
            };
            device_check(&opts, &out)
        })(),
        None => train(cli.train),
    };
    match r {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn train(a: TrainArgs) -> Result<ExitCode> {
    let Some(config) = a.config else {
        bail!("--config is required (e.g. fram-train --config configs/tiny.toml)");
    };
    let mut cfg = ConfigFile::load(&config)?;
    if !a.data.is_empty() {
        cfg.data.demos = a.data.clone();
        cfg.data.labels = None;
    }
    if cfg.data.demos.is_empty() {
        bail!(
            "{}: [data] demos is empty and no --data given",
            config.display()
        );
    }
    let device = make_device(a.device)?;
    let run_dir = a
        .run_dir
        .unwrap_or_else(|| PathBuf::from("runs").join(config.file_stem().unwrap_or_default()));
    let stop = install_signal_flag()?;
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:30} step {pos}/{len} {msg} (ETA {eta})",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let opts = RunOptions {
        run_dir: run_dir.clone(),
        resume: a.resume,
        max_steps: a.steps,
        device,
    };
    let summary = run(&cfg, &opts, &stop, &mut |p| {
        bar.set_length(p.total_steps);
        bar.set_position(p.step);
        bar.set_message(format!("epoch {} loss {:.4}", p.epoch, p.loss));
    });
    bar.finish_and_clear();
    let s = summary?;
    println!(
        "{} at step {}/{}; loss {} → {}",
        if s.interrupted {
            "interrupted"
        } else {
            "stopped"
        },
        s.steps,
        s.total_steps,
        s.first_loss
            .map(|x| format!("{x:.4}"))
            .unwrap_or("-".into()),
        s.last_loss.map(|x| format!("{x:.4}")).unwrap_or("-".into()),
    );
    if let Some(c) = &s.last_checkpoint {
        println!("checkpoint {}", c.display());
    }
    for p in &s.removed_temporaries {
        println!("removed {}, left by a killed run", p.display());
    }
    println!("run {}", run_dir.display());
    Ok(ExitCode::SUCCESS)
}

fn make_device(d: DeviceArg) -> Result<Device> {
    Ok(match d {
        DeviceArg::Cpu => Device::Cpu,
        DeviceArg::Cuda => Device::new_cuda(0)
            .context("--device cuda: build with `--features cuda` on a machine with CUDA")?,
    })
}

fn device_check(opts: &fram::train::device_check::CheckOptions, out: &Path) -> Result<ExitCode> {
    if opts.steps < 10 {
        bail!(
            "--steps {}: the training check needs at least 10",
            opts.steps
        );
    }
    if opts.batches.is_empty() || opts.batches.contains(&0) {
        bail!("--batches: give one or more batch sizes above 0, e.g. 8,64");
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let report =
        fram::train::device_check::check(opts, &mut |line| eprintln!("device-check: {line}"))?;
    let path = out.join("device-check.md");
    let text = report.markdown();
    let tmp = path.with_extension("md.tmp");
    std::fs::write(&tmp, &text).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, &path).with_context(|| format!("writing {}", path.display()))?;
    print!("{text}");
    println!("\nwrote {}", path.display());
    Ok(if report.passed() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

fn plot(run: &Path, out: Option<PathBuf>) -> Result<ExitCode> {
    let out = out.unwrap_or_else(|| run.join("curves.png"));
    let s = fram::train::plot_metrics(&run.join("metrics.jsonl"), &out)?;
    if !s.skipped_lines.is_empty() {
        eprintln!("skipped malformed lines: {:?}", s.skipped_lines);
    }
    println!("wrote {}", out.display());
    Ok(ExitCode::SUCCESS)
}

fn init(config: &Path, out: &Path, seed: u64, identity: bool) -> Result<ExitCode> {
    let file = ConfigFile::load(config)?;
    let (weights, _) = fram::model::checkpoint::paths(out);
    if weights.exists() {
        bail!("{} exists; choose another --out", weights.display());
    }
    let m = &file.model;
    // The statistics come from the config's data, as training would compute them.
    let (norm, native_size) = if identity {
        (
            fram::model::Normalization::identity(m.action_dim, m.state_dim),
            None,
        )
    } else {
        let ds = fram::data::Dataset::open(
            &file.data.demos,
            file.data.labels.as_deref(),
            &fram::data::Expect {
                k: m.k,
                horizon: m.horizon,
                views: &m.views,
                action_dim: m.action_dim,
                state_dim: m.state_dim,
            },
            file.train.val_episodes_per_task,
        )
        .with_context(|| {
            format!(
                "{}: `init` computes the action/state statistics from the config's [data] (label it first, or pass --identity-normalization for an untrained smoke-test checkpoint)",
                config.display()
            )
        })?;
        (ds.normalization().clone(), ds.native_image_size())
    };
    let (_, varmap, _) = fram::policy::build_from_file(m, &file.weights, seed, &Device::Cpu)
        .context("building the model")?;
    let meta = fram::model::checkpoint::CheckpointMeta {
        format: fram::model::checkpoint::FORMAT.into(),
        model: m.clone(),
        text_weights: file.weights.text.clone(),
        info: Default::default(),
        normalization: Some(norm),
        images: Some(fram::model::checkpoint::ImageProvenance {
            native_size,
            model_size: m.image_size,
        }),
    };
    fram::model::checkpoint::save(&varmap, &meta, out)
        .with_context(|| format!("writing {}", out.display()))?;
    println!("untrained checkpoint: {}", weights.display());
    Ok(ExitCode::SUCCESS)
}

fn params(config: &Path) -> Result<ExitCode> {
    let file = ConfigFile::load(config)?;
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    Fram::new(&file.model, vb).context("building the model")?;
    let groups = param_breakdown(&varmap, 2);
    let trainable: usize = groups.iter().map(|(_, n)| n).sum();
    let text = file.model.text.num_params();
    let mut out = format!("{:<28} {:>12}\n", "module", "parameters");
    for (name, n) in &groups {
        out += &format!("{name:<28} {n:>12}\n");
    }
    out += &format!("{:<28} {:>12}  (frozen)\n", "text_model (SigLIP)", text);
    out += &format!("total {}\ntrainable {trainable}\n", trainable + text);
    // A closed pipe (`| head`) is not an error.
    match std::io::Write::write_all(&mut std::io::stdout(), out.as_bytes()) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(e.into()),
        _ => Ok(ExitCode::SUCCESS),
    }
}

//! Model benchmark (CPU, f32, random weights from a `VarMap`): the batch-1 latency of one action
//! chunk (encode + flow steps), one training step at batch 8 (forward / backward / fram-train's
//! optimiser: Adam with the paper's two learning rates, clipping at 1.0, the EMA update), and
//! the GFLOP/s achieved against an analytic FLOP estimate. Run with `cargo bench --bench model`;
//! the report is printed and written to `target/bench/model.md` (or `model.<tag>.md` when
//! `RAYON_NUM_THREADS` or the glibc `MALLOC_*` tunables are set, so that runs under a different
//! environment do not overwrite the default report).
//!
//! Positional arguments select cases by substring of their id (`paper/latency`,
//! `paper/train224`, `paper/train128`, `tiny/latency`, `tiny/train64`, `tiny/train128`), e.g.
//! `cargo bench --bench model -- train` runs only the training steps; no argument runs all.
//!
//! The bench keeps freed memory in the heap as the binaries do ([`fram::model::keep_freed_memory`]); setting
//! any glibc `MALLOC_*_` tunable or `GLIBC_TUNABLES` turns that off. Environment effects are measured by launching
//! the process twice (they must be set before the process starts), e.g.
//! `GLIBC_TUNABLES=glibc.malloc.check=0 cargo bench --bench model -- train` (glibc's own heap
//! settings) and
//! `RAYON_NUM_THREADS=1 cargo bench --bench model -- latency`.
use std::fmt::Write as _;
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use fram::model::{trainable_vars, Fram, FramConfig, LossWeights, Variant};
use fram::train::device_check::RandomBatch;
use fram::train::{backbone_groups, Adam, AdamConfig, Ema};

/// Batch of the training step.
const TRAIN_BATCH: usize = 8;

// ---------------------------------------------------------------------------------------------
// Analytic FLOP model (an estimate).
//
// Counts multiply–accumulates (MACs) of the convolutions and of every matrix product (Linear
// layers, attention QKᵀ and AV) from the config's widths and token counts, and reports
// FLOPs = 2·MACs. Not counted: batch/layer norms, GELU/ReLU, softmax, residual adds, FiLM
// scale/shift, max-pool, the bilinear neighbourhood sampler, the losses — all elementwise or
// gather work that is small in FLOPs (though not necessarily in time on a CPU). The backward
// pass is taken as 2× the forward FLOPs (gradients w.r.t. inputs and weights of every product;
// the input gradient of the first convolution, which candle also computes, is included).
// ---------------------------------------------------------------------------------------------

/// MACs of `rows` vectors through a Linear `din → dout`.
fn lin(rows: usize, din: usize, dout: usize) -> f64 {
    (rows * din * dout) as f64
}

/// MACs of an MLP `dims[0] → … → dims[n]` on `rows` vectors.
fn mlp(rows: usize, dims: &[usize]) -> f64 {
    dims.windows(2).map(|w| lin(rows, w[0], w[1])).sum()
}

/// MACs of one multi-head attention (as `layers::MultiHeadAttention`): q/out projections on the
/// `lq` queries (`dim → dim`), k/v projections on the `lk` keys (`kv_dim → dim`), and the score
/// and value products QKᵀ, AV (`lq·lk·dim` each, summed over heads).
fn attention(b: usize, lq: usize, lk: usize, dim: usize, kv_dim: usize) -> f64 {
    b as f64 * (2.0 * lin(lq, dim, dim) + 2.0 * lin(lk, kv_dim, dim) + 2.0 * (lq * lk * dim) as f64)
}

/// MACs of a k×k convolution `cin → cout` producing an `out`×`out` map, per image.
fn conv(cin: usize, cout: usize, k: usize, out: usize) -> f64 {
    (out * out * cout * cin * k * k) as f64
}

/// MACs of the ResNet-18 trunk to layer3 for one `s`×`s` image (`resnet::ResNet18Trunk`): conv1
/// 7×7/2 → s/2, max-pool → s/4, layer1 (2 blocks 64→64 at s/4), layer2 (128 at s/8, with a 1×1/2
/// downsample), layer3 (256 at s/16, likewise).
fn trunk_macs(s: usize) -> f64 {
    let mut m = conv(3, 64, 7, s / 2);
    let mut side = s / 4;
    for (cin, cout, stride) in [(64, 64, 1), (64, 128, 2), (128, 256, 2)] {
        side /= stride;
        // block 0: conv1 (cin→cout, maybe strided), conv2, optional 1×1 downsample.
        m += conv(cin, cout, 3, side) + conv(cout, cout, 3, side);
        if stride != 1 || cin != cout {
            m += conv(cin, cout, 1, side);
        }
        // block 1: two cout→cout 3×3 convolutions.
        m += 2.0 * conv(cout, cout, 3, side);
    }
    m
}

/// Forward MACs of one model call, by part.
#[derive(Debug, Clone, Copy, Default)]
struct Macs {
    /// ResNet trunk, all views.
    trunk: f64,
    /// The rest of `Fram::encode`: 1×1 projection, FiLM, state/global MLPs, trajectory decoders,
    /// trajectory embedding/tokens, local features.
    encode_rest: f64,
    /// One `Fram::velocity` call (the action expert).
    velocity: f64,
    /// The BC head (training loss only).
    bc: f64,
}

impl Macs {
    fn new(cfg: &FramConfig, b: usize) -> Self {
        let v = cfg.views.len();
        let n = b * v; // images
        let hw = (cfg.image_size / 16).pow(2); // feature tokens per view
        let td = cfg.text.hidden_size;
        let t = cfg.text.max_position_embeddings; // L_ℓ tokens
        let (k, h, p) = (cfg.k, cfg.horizon, FramConfig::POINT_DIM);
        let trunk = n as f64 * trunk_macs(cfg.image_size);

        // Vision: 1×1 projection of the trunk map to d_v, FiLM γ/β from e_ℓ.
        let mut rest = lin(n * hw, 256, cfg.d_v) + lin(n, td, 2 * cfg.d_v);
        rest += mlp(b, &[cfg.state_dim, cfg.state_width, cfg.state_width]);
        rest += mlp(
            b,
            &[
                v * cfg.d_v + cfg.state_width + td,
                cfg.global_width,
                cfg.global_width,
            ],
        );
        if cfg.variant.has_trajectory() {
            let w = cfg.traj_width;
            let mem = hw + t + 1; // image tokens, language tokens, state token
            let mut dec = lin(b * t, td, w) + lin(b, cfg.state_width, w);
            for _ in 0..cfg.traj_layers {
                dec += attention(b, k, k, w, w) // self-attention over the K queries
                    + attention(b, k, mem, w, w) // cross-attention to the memory
                    + mlp(b * k, &[w, cfg.traj_ffn, w]);
            }
            dec += mlp(b * k, &[w, w, p]);
            rest += v as f64 * dec;
            rest += mlp(b, &[v * k * p, cfg.traj_embed_width, cfg.traj_embed_width]);
            rest += lin(b * v * k, p, cfg.expert_width); // trajectory tokens
        }
        if cfg.variant.has_local() {
            let d = cfg.d_v;
            // f_target attends over the hw tokens; MLP on [f_traj; f_target; f_attn].
            let local = attention(b, 1, hw, d, d) + mlp(b, &[3 * d, cfg.local_hidden, d]);
            rest += v as f64 * local;
        }

        let w = cfg.expert_width;
        let mut vel = mlp(b, &[cfg.cond_dim(), w, w]) + mlp(b, &[w, w, w]) + mlp(b, &[td, w, w]);
        vel += lin(b * h, cfg.action_dim, w) + lin(b * h, w, cfg.action_dim);
        for _ in 0..cfg.expert_blocks {
            vel += lin(b, w, 2 * w) // FiLM γ/β
                + mlp(b * h, &[w, cfg.expert_ffn, w]) // FiLM'd residual MLP
                + attention(b, h, h, w, w) // self-attention over the H steps
                + mlp(b * h, &[w, cfg.expert_ffn, w]); // FFN
            if cfg.variant.has_trajectory() {
                vel += attention(b, h, v * k, w, w); // cross-attention to trajectory tokens
            }
        }
        let bc = mlp(
            b,
            &[
                cfg.cond_dim(),
                cfg.bc_width,
                cfg.bc_width,
                h * cfg.action_dim,
            ],
        );
        Self {
            trunk,
            encode_rest: rest,
            velocity: vel,
            bc,
        }
    }

    fn encode(&self) -> f64 {
        self.trunk + self.encode_rest
    }

    /// FLOPs (2·MACs) of the training forward: encode, one velocity call, the BC head.
    fn train_forward_flops(&self) -> f64 {
        2.0 * (self.encode() + self.velocity + self.bc)
    }
}

// ---------------------------------------------------------------------------------------------
// Measurement helpers.
// ---------------------------------------------------------------------------------------------

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Median and 90th percentile (nearest rank) of a sample.
fn median_p90(xs: &[f64]) -> (f64, f64) {
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    let med = if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    };
    let p90 = v[((0.9 * n as f64).ceil() as usize).clamp(1, n) - 1];
    (med, p90)
}

fn median(xs: &[f64]) -> f64 {
    median_p90(xs).0
}

/// CPU time (user + system, all threads) of this process in seconds, from `/proc/self/stat`
/// (clock ticks of 1/100 s). Divided by the wall time it tells how many cores the case really
/// got: on a shared machine other processes take the rest.
fn cpu_seconds() -> f64 {
    std::fs::read_to_string("/proc/self/stat")
        .ok()
        .and_then(|s| {
            let rest = s.rsplit_once(')')?.1;
            let f: Vec<&str> = rest.split_whitespace().collect();
            // Fields 14 and 15 of proc(5) (utime, stime); `rest` starts at field 3.
            let ticks = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
            Some(ticks / 100.0)
        })
        .unwrap_or(f64::NAN)
}

/// Cores used by the process between two (wall, CPU) readings.
fn cores_since(wall: Instant, cpu: f64) -> f64 {
    (cpu_seconds() - cpu) / wall.elapsed().as_secs_f64()
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "n/a".into())
}

fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_owned())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}

/// A freshly initialised model and its variables.
struct Model {
    fram: Fram,
    varmap: VarMap,
}

impl Model {
    fn new(cfg: &FramConfig, dev: &Device) -> Model {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, dev);
        let fram = Fram::new(cfg, vb).expect("build model");
        Model { fram, varmap }
    }

    /// Trainable variables (not the batch-norm running statistics), by name.
    fn trainable(&self) -> Vec<(String, Var)> {
        trainable_vars(&self.varmap)
    }

    fn trainable_params(&self) -> usize {
        self.trainable().iter().map(|(_, v)| v.elem_count()).sum()
    }
}

// ---------------------------------------------------------------------------------------------
// 1. Batch-1 latency of one action chunk.
// ---------------------------------------------------------------------------------------------

struct Latency {
    preset: &'static str,
    image: usize,
    steps: usize,
    runs: usize,
    encode: (f64, f64),
    flow: (f64, f64),
    total: (f64, f64),
    cores: f64,
    macs: Macs,
}

fn bench_latency(
    preset: &'static str,
    cfg: &FramConfig,
    warmup: usize,
    runs: usize,
) -> candle_core::Result<Latency> {
    let dev = Device::Cpu;
    let m = Model::new(cfg, &dev);
    let inp = RandomBatch::random(cfg, 1)?;
    let steps = cfg.flow_steps;
    let dt = 1.0 / steps as f64;
    let (mut enc, mut flow, mut total) = (Vec::new(), Vec::new(), Vec::new());
    let (wall, cpu) = (Instant::now(), cpu_seconds());
    for i in 0..warmup + runs {
        let t0 = Instant::now();
        let cond = m.fram.encode(&inp.obs(), false)?;
        let t_enc = ms(t0);
        // The Euler loop of `Fram::sample` (the condition's part of the expert computed once).
        let t1 = Instant::now();
        let cache = m.fram.prepare_expert(&cond)?;
        let mut a = inp.a0.clone();
        for s in 0..steps {
            let tau = Tensor::full((s as f64 * dt) as f32, 1, &dev)?;
            a = (&a + (m.fram.velocity_cached(&cache, &a, &tau)? * dt)?)?;
        }
        std::hint::black_box(a.to_vec3::<f32>()?);
        let t_flow = ms(t1);
        if i >= warmup {
            enc.push(t_enc);
            flow.push(t_flow);
            total.push(t_enc + t_flow);
        }
    }
    Ok(Latency {
        preset,
        image: cfg.image_size,
        steps,
        runs,
        encode: median_p90(&enc),
        flow: median_p90(&flow),
        total: median_p90(&total),
        cores: cores_since(wall, cpu),
        macs: Macs::new(cfg, 1),
    })
}

// ---------------------------------------------------------------------------------------------
// 2. One training step at batch 8.
// ---------------------------------------------------------------------------------------------

struct Train {
    preset: &'static str,
    image: usize,
    runs: usize,
    first: f64,
    forward: f64,
    backward: f64,
    optim: f64,
    total: f64,
    total_min: f64,
    cores: f64,
    macs: Macs,
}

fn bench_train(
    preset: &'static str,
    base: &FramConfig,
    image: usize,
    runs: usize,
) -> candle_core::Result<Train> {
    let dev = Device::Cpu;
    let cfg = FramConfig {
        image_size: image,
        ..base.clone()
    };
    let m = Model::new(&cfg, &dev);
    let inp = RandomBatch::random(&cfg, TRAIN_BATCH)?;
    // fram-train's optimiser: the paper's learning rates (backbone 2e-5, rest 4e-4), clipping
    // at 1.0, and the EMA update after each step.
    let vars = m.trainable();
    let mut opt = Adam::new(backbone_groups(&vars, 2e-5, 4e-4), AdamConfig::default())?;
    let mut ema = Ema::new(&vars, 0.995)?;
    let tg = inp.targets();
    let flow = inp.noise();
    let w = LossWeights::default();
    let (mut fw, mut bw, mut op) = (Vec::new(), Vec::new(), Vec::new());
    let mut first = 0.0;
    let (wall, cpu) = (Instant::now(), cpu_seconds());
    // One warm-up step (reported as the first step), then `runs` measured steps.
    for i in 0..=runs {
        let t0 = Instant::now();
        let losses = m.fram.loss(&inp.obs(), &tg, &flow, &w, true)?;
        let l = losses.total.to_scalar::<f32>()?;
        let t_fw = ms(t0);
        let t1 = Instant::now();
        let grads = losses.total.backward()?;
        let t_bw = ms(t1);
        let t2 = Instant::now();
        opt.step_with_ema(&grads, Some(1.0), &mut ema, &vars)?;
        let t_op = ms(t2);
        drop(grads);
        drop(losses);
        assert!(l.is_finite(), "loss is not finite: {l}");
        if i == 0 {
            first = t_fw + t_bw + t_op;
        } else {
            fw.push(t_fw);
            bw.push(t_bw);
            op.push(t_op);
        }
    }
    let total: Vec<f64> = (0..runs).map(|i| fw[i] + bw[i] + op[i]).collect();
    Ok(Train {
        preset,
        image,
        runs,
        first,
        forward: median(&fw),
        backward: median(&bw),
        optim: median(&op),
        total: median(&total),
        total_min: total.iter().copied().fold(f64::INFINITY, f64::min),
        cores: cores_since(wall, cpu),
        macs: Macs::new(&cfg, TRAIN_BATCH),
    })
}

// ---------------------------------------------------------------------------------------------
// Report.
// ---------------------------------------------------------------------------------------------

/// Machine-speed probe, the same as the PyTorch reference's `calib_gemm`: GFLOP/s of a
/// 1024³ f32 matmul (candle, this process's threads), median of 9 after 2 warm-ups.
fn calib_sgemm() -> f64 {
    let dev = Device::Cpu;
    let (a, b) = match (
        Tensor::randn(0f32, 1.0, (1024, 1024), &dev),
        Tensor::randn(0f32, 1.0, (1024, 1024), &dev),
    ) {
        (Ok(a), Ok(b)) => (a, b),
        _ => return f64::NAN,
    };
    let mut times = Vec::new();
    for i in 0..11 {
        let t = Instant::now();
        if a.matmul(&b).is_err() {
            return f64::NAN;
        }
        if i >= 2 {
            times.push(t.elapsed().as_secs_f64());
        }
    }
    times.sort_by(|x, y| x.total_cmp(y));
    2.0 * 1024f64.powi(3) / times[times.len() / 2] / 1e9
}

fn gflops(flops: f64, ms: f64) -> f64 {
    flops / (ms * 1e-3) / 1e9
}

fn main() {
    // As the binaries do (see fram::model::fix_thread_count): set before `RAYON_NUM_THREADS` is read.
    let rayon_env = std::env::var("RAYON_NUM_THREADS").ok();
    fram::model::fix_thread_count();
    let heap_kept = fram::model::keep_freed_memory();
    let filters: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with("--"))
        .collect();
    let selected = |id: &str| filters.is_empty() || filters.iter().any(|f| id.contains(f.as_str()));
    let paper = FramConfig::paper(Variant::Fram);
    let tiny = FramConfig::tiny(Variant::Fram);

    let malloc = !heap_kept;
    let load_start = loadavg();
    let sgemm_start = calib_sgemm();
    let wall = Instant::now();

    let mut lat = Vec::new();
    let mut train = Vec::new();
    // Repetition counts keep a full run under ~4 minutes on 2 cores.
    if selected("paper/latency") {
        eprintln!("paper/latency …");
        lat.push(bench_latency("paper", &paper, 3, 20).expect("paper latency"));
    }
    if selected("tiny/latency") {
        eprintln!("tiny/latency …");
        lat.push(bench_latency("tiny", &tiny, 5, 50).expect("tiny latency"));
    }
    for (id, preset, cfg, image, runs) in [
        ("paper/train224", "paper", &paper, 224, 3),
        ("paper/train128", "paper", &paper, 128, 5),
        ("tiny/train64", "tiny", &tiny, 64, 10),
        ("tiny/train128", "tiny", &tiny, 128, 5),
    ] {
        if selected(id) {
            eprintln!("{id} …");
            train.push(bench_train(preset, cfg, image, runs).expect(id));
        }
    }
    let load_end = loadavg();
    let sgemm_end = calib_sgemm();

    let threads = candle_core::utils::get_num_threads();
    let mut r = String::new();
    let _ = writeln!(r, "# FRAM model benchmark (CPU, f32, random weights)\n");
    let _ = writeln!(
        r,
        "{} · {} candle threads (rayon pool {}) · `RAYON_NUM_THREADS`={} · heap: {}  ",
        cpu_model(),
        threads,
        rayon::current_num_threads(),
        rayon_env
            .as_deref()
            .unwrap_or("unset (set to candle's count by fram::model::fix_thread_count)"),
        if heap_kept {
            "freed memory kept for reuse (fram::model::keep_freed_memory)"
        } else {
            "glibc's own settings (a `MALLOC_*_` tunable is set, or not glibc)"
        },
    );
    let _ = writeln!(
        r,
        "load average (1/5/15 min) at start {load_start}, at end {load_end}; bench wall time {:.0} s  ",
        wall.elapsed().as_secs_f64()
    );
    let _ = writeln!(
        r,
        "calibration: candle f32 1024³ matmul {sgemm_start:.1} GFLOP/s at start, {sgemm_end:.1} at end  "
    );
    let _ = writeln!(
        r,
        "trainable parameters (frozen text tower excluded): paper {:.2} M, tiny {:.3} M  \n\
         *cores used* = process CPU time / wall time over a case (candle's spin-waits count as \
         used; well below the thread count means other processes took the CPU and the times \
         are inflated).\n",
        Model::new(&paper, &Device::Cpu).trainable_params() as f64 / 1e6,
        Model::new(&tiny, &Device::Cpu).trainable_params() as f64 / 1e6,
    );

    if !lat.is_empty() {
        let _ = writeln!(
            r,
            "## Batch-1 latency of one action chunk\n\n\
             Two views, cached text (random L_ℓ, e_ℓ), `encode` = `Fram::encode(obs, false)` \
             (encoder + trajectory predictor + local features), flow = `flow_steps` × \
             `Fram::velocity_cached` after one `Fram::prepare_expert` (Euler, as `Fram::sample`). Median / p90 in ms over the runs after \
             warm-up; GFLOP/s from the medians.\n"
        );
        let _ = writeln!(
            r,
            "| preset | image | flow steps | runs | encode ms (med / p90) | flow ms (med / p90) | per step ms | chunk ms (med / p90) | chunks/s | GFLOP chunk | GFLOP/s encode | GFLOP/s flow | cores used |"
        );
        let _ = writeln!(r, "|---|---|---|---|---|---|---|---|---|---|---|---|---|");
        for l in &lat {
            let enc_f = 2.0 * l.macs.encode();
            let flow_f = 2.0 * l.macs.velocity * l.steps as f64;
            let _ = writeln!(
                r,
                "| {} | {} | {} | {} | {:.1} / {:.1} | {:.1} / {:.1} | {:.2} | {:.1} / {:.1} | {:.1} | {:.3} | {:.1} | {:.1} | {:.2} |",
                l.preset,
                l.image,
                l.steps,
                l.runs,
                l.encode.0,
                l.encode.1,
                l.flow.0,
                l.flow.1,
                l.flow.0 / l.steps as f64,
                l.total.0,
                l.total.1,
                1e3 / l.total.0,
                (enc_f + flow_f) / 1e9,
                gflops(enc_f, l.encode.0),
                gflops(flow_f, l.flow.0),
                l.cores,
            );
        }
        let _ = writeln!(r);
    }

    if !train.is_empty() {
        let _ = writeln!(
            r,
            "## Training step, batch {TRAIN_BATCH}\n\n\
             forward = `Fram::loss(…, train = true)` (batch-norm in training mode), backward = \
             `loss.total.backward()`, optimiser = fram-train's `Adam::step_with_ema` (two learning rates, clip 1.0, EMA). \
             Median ms over the measured steps; the first (cold) step is the warm-up, not in the \
             medians. GFLOP/s from the FLOP estimate (backward = 2 × forward).\n"
        );
        let _ = writeln!(
            r,
            "| preset | image | runs | forward ms | backward ms | optimiser ms | step ms (med / min) | samples/s | first step ms | GFLOP step | GFLOP/s fwd | GFLOP/s bwd | GFLOP/s step | cores used |"
        );
        let _ = writeln!(
            r,
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
        );
        for t in &train {
            let f = t.macs.train_forward_flops();
            let _ = writeln!(
                r,
                "| {} | {} | {} | {:.0} | {:.0} | {:.1} | {:.0} / {:.0} | {:.2} | {:.0} | {:.1} | {:.1} | {:.1} | {:.1} | {:.2} |",
                t.preset,
                t.image,
                t.runs,
                t.forward,
                t.backward,
                t.optim,
                t.total,
                t.total_min,
                TRAIN_BATCH as f64 * 1e3 / t.total,
                t.first,
                3.0 * f / 1e9,
                gflops(f, t.forward),
                gflops(2.0 * f, t.backward),
                gflops(3.0 * f, t.total),
                t.cores,
            );
        }
        let _ = writeln!(r);
    }

    let _ = writeln!(
        r,
        "## FLOP estimate (forward, 2·MACs of convolutions and matrix products)\n\n\
         Analytic, from the config's widths and token counts (see `Macs` in `benches/model.rs`); \
         norms, activations, softmax, the sampler and losses are not counted.\n"
    );
    let _ = writeln!(
        r,
        "| preset | image | batch | trunk GFLOP | rest of encode GFLOP | velocity GFLOP / call | BC head GFLOP | trunk share of training forward |"
    );
    let _ = writeln!(r, "|---|---|---|---|---|---|---|---|");
    let mut rows: Vec<(&str, &FramConfig, usize, usize)> = Vec::new();
    for l in &lat {
        rows.push((
            l.preset,
            if l.preset == "paper" { &paper } else { &tiny },
            l.image,
            1,
        ));
    }
    for t in &train {
        rows.push((
            t.preset,
            if t.preset == "paper" { &paper } else { &tiny },
            t.image,
            TRAIN_BATCH,
        ));
    }
    for (preset, cfg, image, b) in rows {
        let cfg = FramConfig {
            image_size: image,
            ..cfg.clone()
        };
        let m = Macs::new(&cfg, b);
        let _ = writeln!(
            r,
            "| {preset} | {image} | {b} | {:.3} | {:.4} | {:.5} | {:.5} | {:.1} % |",
            2.0 * m.trunk / 1e9,
            2.0 * m.encode_rest / 1e9,
            2.0 * m.velocity / 1e9,
            2.0 * m.bc / 1e9,
            100.0 * 2.0 * m.trunk / m.train_forward_flops(),
        );
    }

    println!("{r}");
    // Machine-readable figures for scripts/bench-vs-torch.sh.
    if let Ok(path) = std::env::var("FRAM_BENCH_JSON") {
        let json = serde_json::json!({
            "threads": threads,
            "load_start": load_start,
            "load_end": load_end,
            "sgemm_gflops_start": sgemm_start,
            "sgemm_gflops_end": sgemm_end,
            "latency": lat.iter().map(|l| serde_json::json!({
                "preset": l.preset, "image": l.image, "flow_steps": l.steps,
                "encode_ms": l.encode.0, "flow_ms": l.flow.0, "chunk_ms": l.total.0,
                "cores": l.cores,
            })).collect::<Vec<_>>(),
            "train": train.iter().map(|t| serde_json::json!({
                "preset": t.preset, "image": t.image, "batch": TRAIN_BATCH,
                "forward_ms": t.forward, "backward_ms": t.backward, "optimizer_ms": t.optim,
                "step_ms": t.total, "cores": t.cores,
            })).collect::<Vec<_>>(),
        });
        match std::fs::write(&path, json.to_string()) {
            Ok(()) => eprintln!("figures written to {path}"),
            Err(e) => eprintln!("could not write {path}: {e}"),
        }
    }
    let mut tags = Vec::new();
    if let Some(n) = &rayon_env {
        tags.push(format!("rayon{n}"));
    }
    if malloc {
        tags.push("malloc".to_owned());
    }
    // A partial run (case filter) does not overwrite the full report either.
    tags.extend(
        filters
            .iter()
            .map(|f| f.replace(|c: char| !c.is_ascii_alphanumeric(), "_")),
    );
    let name = if tags.is_empty() {
        "model.md".to_owned()
    } else {
        format!("model.{}.md", tags.join("-"))
    };
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/bench");
    if std::fs::create_dir_all(&dir).is_ok() {
        let path = dir.join(name);
        match std::fs::write(&path, &r) {
            Ok(()) => eprintln!("report written to {}", path.display()),
            Err(e) => eprintln!("could not write {}: {e}", path.display()),
        }
    }
}

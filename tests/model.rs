//! The FRAM model: gradients for every trainable parameter, the stop-gradient on the predicted
//! trajectory, the paper's parameter counts, checkpoints, and overfitting a fixture batch.
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

use fram::model::{
    checkpoint, euler_integrate, is_buffer, Batch, Fram, FramConfig, LossWeights, Variant,
};
use fram::train::device_check::RandomBatch;

mod common;

/// Random inputs of `b` samples: sample 0 padded after its last 3 steps, one invalid point.
fn inputs(cfg: &FramConfig, b: usize, dev: &Device) -> RandomBatch {
    let v = cfg.views.len();
    let s = cfg.image_size;
    let r = |shape: &[usize]| Tensor::randn(0f32, 1.0, shape, dev).expect("randn");
    let mut mask = vec![1f32; b * cfg.horizon];
    mask[cfg.horizon - 3..cfg.horizon].fill(0.0); // padding after the end of sample 0
    let mut valid = vec![1f32; b * v * cfg.k];
    valid[2] = 0.0;
    RandomBatch {
        batch: Batch {
            images: Tensor::rand(0f32, 1.0, (b, v, 3, s, s), dev).expect("rand"),
            state: r(&[b, cfg.state_dim]),
            text_tokens: r(&[b, 64, cfg.text.hidden_size]),
            text_emb: r(&[b, cfg.text.hidden_size]),
            actions: r(&[b, cfg.horizon, cfg.action_dim]),
            action_mask: Tensor::from_vec(mask, (b, cfg.horizon), dev).expect("mask"),
            traj: (r(&[b, v, cfg.k, 9]) * 0.5).expect("traj"),
            traj_valid: Tensor::from_vec(valid, (b, v, cfg.k), dev).expect("valid"),
        },
        a0: r(&[b, cfg.horizon, cfg.action_dim]),
        tau: Tensor::rand(0f32, 1.0, b, dev).expect("tau"),
    }
}

fn build(cfg: &FramConfig) -> (Fram, VarMap) {
    let vm = VarMap::new();
    let m = Fram::new(cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).expect("model");
    (m, vm)
}

fn grad_norms(vm: &VarMap, loss: &Tensor) -> Vec<(String, Option<f32>)> {
    let grads = loss.backward().expect("backward");
    let data = vm.data().lock().expect("varmap");
    let mut out: Vec<(String, Option<f32>)> = data
        .iter()
        .filter(|(n, _)| !is_buffer(n))
        .map(|(n, v)| {
            let g = grads.get(v).map(|g| {
                g.sqr()
                    .and_then(|x| x.sum_all())
                    .and_then(|x| x.to_scalar::<f32>())
                    .expect("norm")
            });
            (n.clone(), g)
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

#[test]
fn every_parameter_gets_a_gradient_and_the_predictor_none_from_actions() {
    for variant in [Variant::Fram, Variant::MinusFeat, Variant::MinusTraj] {
        let cfg = FramConfig::tiny(variant);
        let (m, vm) = build(&cfg);
        let i = inputs(&cfg, 2, &Device::Cpu);
        // The training-mode loss with the default weights, on a fresh graph each call.
        let loss = || {
            m.loss(
                &i.obs(),
                &i.targets(),
                &i.noise(),
                &LossWeights::default(),
                true,
            )
            .expect("loss")
        };
        let l = loss();
        for (name, g) in grad_norms(&vm, &l.total) {
            let g = g.unwrap_or_else(|| panic!("{variant:?}: {name} gets no gradient"));
            assert!(
                g.is_finite() && g > 0.0,
                "{variant:?}: {name} gradient norm² {g}"
            );
        }
        // Action losses alone: the trajectory predictor (traj.*) must receive nothing.
        let l = loss();
        let action = (&l.fm + &l.bc).expect("sum");
        let norms = grad_norms(&vm, &action);
        let mut predictor = 0;
        for (name, g) in &norms {
            if name.starts_with("traj.") {
                predictor += 1;
                assert!(
                    g.unwrap_or(0.0) == 0.0,
                    "{variant:?}: {name} receives {g:?} from L_FM + L_BC"
                );
            }
        }
        assert_eq!(predictor > 0, variant != Variant::MinusTraj);
        // …while the vision encoder does.
        let vis = norms
            .iter()
            .find(|(n, _)| n.starts_with("vision.proj"))
            .and_then(|(_, g)| *g)
            .unwrap_or(0.0);
        assert!(vis > 0.0);
    }
}

fn count(cfg: &FramConfig) -> usize {
    let (_, vm) = build(cfg);
    let data = vm.data().lock().expect("varmap");
    let trainable: usize = data
        .iter()
        .filter(|(n, _)| !is_buffer(n))
        .map(|(_, v)| v.elem_count())
        .sum();
    trainable + cfg.text.num_params()
}

#[test]
fn paper_parameter_counts() {
    for (variant, paper) in [
        (Variant::Fram, 138.7e6),
        (Variant::MinusFeat, 137e6),
        (Variant::MinusTraj, 129e6),
    ] {
        let n = count(&FramConfig::paper(variant)) as f64;
        let err = (n - paper).abs() / paper;
        assert!(
            err < 0.01,
            "{variant:?}: {n} parameters, paper {paper} ({:.2} %)",
            100.0 * err
        );
    }
}

#[test]
fn checkpoint_round_trip_gives_identical_outputs() {
    let cfg = FramConfig::tiny(Variant::Fram);
    let (m, vm) = build(&cfg);
    let i = inputs(&cfg, 2, &Device::Cpu);
    let (a, cond) = m.sample(&i.obs(), &i.a0).expect("sample");
    let dir = tempfile::tempdir().expect("tmp");
    let name = dir.path().join("ckpt/last");
    let meta = common::untrained_meta(
        &cfg,
        checkpoint::WeightSourceSpec::hub("google/siglip-base-patch16-224", "main"),
    );
    checkpoint::save(&vm, &meta, &name).expect("save");
    let (m2, _, meta2) = checkpoint::load(&name, &Device::Cpu).expect("load");
    assert_eq!(meta2, meta);
    let (b, cond2) = m2.sample(&i.obs(), &i.a0).expect("sample");
    let diff = (a - b)
        .expect("sub")
        .abs()
        .expect("abs")
        .max_all()
        .expect("max")
        .to_scalar::<f32>()
        .expect("scalar");
    assert_eq!(diff, 0.0);
    let traj = |t: Option<Tensor>| {
        t.expect("traj")
            .flatten_all()
            .expect("f")
            .to_vec1::<f32>()
            .expect("v")
    };
    let (t1, t2) = (traj(cond.traj), traj(cond2.traj));
    assert_eq!(t1, t2);
    // No temporary files are left behind.
    let left: Vec<_> = std::fs::read_dir(dir.path().join("ckpt"))
        .expect("dir")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(left.len(), 2, "{left:?}");
}

/// Flattened gradients of every trainable parameter (sorted by name; zeros where none).
fn flat_grads(vm: &VarMap, loss: &Tensor) -> (Vec<f32>, Vec<DType>) {
    let grads = loss.backward().expect("backward");
    let data = vm.data().lock().expect("varmap");
    let mut names: Vec<&String> = data.keys().filter(|n| !is_buffer(n)).collect();
    names.sort();
    let (mut flat, mut dtypes) = (Vec::new(), Vec::new());
    for n in names {
        let v = &data[n];
        match grads.get(v) {
            Some(g) => {
                dtypes.push(g.dtype());
                flat.extend(
                    g.to_dtype(DType::F32)
                        .and_then(|g| g.flatten_all())
                        .and_then(|g| g.to_vec1::<f32>())
                        .expect("grad"),
                );
            }
            None => flat.extend(std::iter::repeat_n(0.0, v.elem_count())),
        }
    }
    (flat, dtypes)
}

/// Mixed precision (the paper's bf16 on CUDA) is one code path for any half dtype: inputs cast
/// to the compute dtype, f32 parameters cast at use, f32 losses and gradients. candle's CPU
/// matmul has no bf16 kernel, so the CPU test runs the same path in f16.
#[test]
fn half_precision_compute_follows_f32_with_f32_master_weights() {
    let cfg = FramConfig::tiny(Variant::Fram);
    let vm = VarMap::new();
    let vb = || fram::model::seeded_var_builder(&vm, 3, DType::F32, &Device::Cpu);
    let m32 = Fram::new(&cfg, vb()).expect("model");
    let err = Fram::new(&cfg, vb())
        .expect("model")
        .with_compute_dtype(DType::BF16)
        .err()
        .expect("bf16 on the CPU is refused");
    assert!(err.to_string().contains("CUDA"), "{err}");
    // The same variables (the VarMap hands out the existing ones), computing in f16.
    let m16 = Fram::new(&cfg, vb())
        .expect("model")
        .with_compute_dtype(DType::F16)
        .expect("f16");
    assert_eq!(m16.compute_dtype(), DType::F16);
    let i = inputs(&cfg, 2, &Device::Cpu);
    let w = LossWeights::default();
    // Eval mode, so batch-norm statistics do not move between the two passes.
    let l32 = m32
        .loss(&i.obs(), &i.targets(), &i.noise(), &w, false)
        .expect("loss");
    let l16 = m16
        .loss(&i.obs(), &i.targets(), &i.noise(), &w, false)
        .expect("loss");
    let scalar = |t: &Tensor| t.to_scalar::<f32>().expect("scalar");
    assert_eq!(l16.total.dtype(), DType::F32, "losses are f32");
    let (a, b) = (scalar(&l32.total), scalar(&l16.total));
    assert_ne!(a, b, "half compute must actually differ from f32");
    assert!((a - b).abs() < 0.01 * a.abs(), "loss f32 {a} vs f16 {b}");

    let (g32, _) = flat_grads(&vm, &l32.total);
    let (g16, dtypes) = flat_grads(&vm, &l16.total);
    assert!(
        dtypes.iter().all(|d| *d == DType::F32),
        "gradients reach the f32 master weights in f32: {dtypes:?}"
    );
    let dot: f64 = g32
        .iter()
        .zip(&g16)
        .map(|(x, y)| *x as f64 * *y as f64)
        .sum();
    let n32: f64 = g32.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    let n16: f64 = g16.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    let cosine = dot / (n32 * n16);
    assert!(cosine > 0.99, "gradient cosine f32 vs f16 = {cosine}");
    assert!((n16 / n32 - 1.0).abs() < 0.05, "grad norm {n32} vs {n16}");

    // Inference in half precision returns f32 chunks and trajectories close to the f32 ones.
    let (a32, c32) = m32.sample(&i.obs(), &i.a0).expect("sample");
    let (a16, c16) = m16.sample(&i.obs(), &i.a0).expect("sample");
    assert_eq!(a16.dtype(), DType::F32);
    let max_diff = |x: &Tensor, y: &Tensor| {
        scalar(
            &(x - y)
                .expect("sub")
                .abs()
                .expect("abs")
                .max_all()
                .expect("max"),
        )
    };
    let (t32, t16) = (c32.traj.expect("traj"), c16.traj.expect("traj"));
    assert_eq!(t16.dtype(), DType::F32);
    assert!(max_diff(&t32, &t16) < 0.05, "trajectory f16 vs f32");
    let scale = scalar(&a32.abs().expect("abs").max_all().expect("max"));
    assert!(
        max_diff(&a32, &a16) < 0.05 * scale.max(1.0),
        "chunk f16 vs f32"
    );
}

#[test]
fn sampling_with_the_flow_step_cache_equals_euler_over_the_uncached_velocity() {
    for variant in [Variant::Fram, Variant::MinusTraj] {
        let cfg = FramConfig::tiny(variant);
        let (m, _) = build(&cfg);
        let i = inputs(&cfg, 2, &Device::Cpu);
        let (a, cond) = m.sample(&i.obs(), &i.a0).expect("sample");
        let b = euler_integrate(&i.a0, cfg.flow_steps, |x, tau| {
            let tau = Tensor::full(tau as f32, 2, &Device::Cpu)?;
            m.velocity(&cond, x, &tau)
        })
        .expect("euler");
        let bits = |t: &Tensor| -> Vec<u32> {
            let v = t
                .flatten_all()
                .expect("flat")
                .to_vec1::<f32>()
                .expect("vec");
            v.iter().map(|x| x.to_bits()).collect()
        };
        assert_eq!(bits(&a), bits(&b), "{variant:?}");
    }
}

//! The flow-matching convention of paper Eq. 4 and the parts of FRAM that are easy to get
//! silently wrong: A_0 ~ N(0, I) is noise, A_1 the data, A_τ = (1 − τ)A_0 + τA_1, the velocity
//! target A_1 − A_0, and inference integrates from τ = 0 to τ = 1 with fixed Euler steps. Also:
//! padding does not enter L_FM / L_BC, f_local reads at q̂, FiLM conditions F_t^v on e_ℓ, and the
//! backbone learning rate applies to the ResNet trunk and nothing else.
use std::collections::BTreeSet;

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::VarMap;

use fram::model::{
    euler_integrate, flow_interpolation, masked_mse, seeded_var_builder, trainable_vars, Batch,
    FlowNoise, Fram, FramConfig, LossWeights, ResNet18Trunk, Targets, Variant,
};
use fram::train::{backbone_groups, Adam, AdamConfig, BACKBONE_PREFIX};

const CPU: Device = Device::Cpu;

/// splitmix64 with Box–Muller normals: reproducible inputs, independent of candle's RNG.
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    fn normal(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }

    fn normal_t(&mut self, shape: &[usize]) -> Tensor {
        let n = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| self.normal() as f32).collect();
        Tensor::from_vec(v, shape, &CPU).expect("tensor")
    }

    fn uniform_t(&mut self, lo: f64, hi: f64, shape: &[usize]) -> Tensor {
        let n = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|_| (lo + (hi - lo) * self.uniform()) as f32)
            .collect();
        Tensor::from_vec(v, shape, &CPU).expect("tensor")
    }
}

fn scalar(t: &Tensor) -> f32 {
    t.to_scalar::<f32>().expect("scalar")
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    scalar(
        &(a - b)
            .expect("sub")
            .abs()
            .expect("abs")
            .max_all()
            .expect("max"),
    )
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all().expect("flatten").to_vec1().expect("vec")
}

/// Per-column mean and (population) standard deviation of an (N, C) tensor.
fn column_stats(x: &Tensor) -> (Vec<f64>, Vec<f64>) {
    let rows: Vec<Vec<f32>> = x.to_vec2().expect("vec2");
    let n = rows.len() as f64;
    let c = rows[0].len();
    let mean: Vec<f64> = (0..c)
        .map(|j| rows.iter().map(|r| r[j] as f64).sum::<f64>() / n)
        .collect();
    let std = (0..c)
        .map(|j| {
            (rows
                .iter()
                .map(|r| (r[j] as f64 - mean[j]).powi(2))
                .sum::<f64>()
                / n)
                .sqrt()
        })
        .collect();
    (mean, std)
}

/// (a* − A_τ)/(1 − τ): the exact velocity field of the flow towards the point mass a*.
fn point_mass_field(a_star: &Tensor, x: &Tensor, tau: f64) -> Result<Tensor> {
    a_star.broadcast_sub(x)? / (1.0 - tau)
}

// ---- 1. The sampler and the training pair against closed-form fields ----------------------

/// The exact field of a point mass carries every noise sample to a* in any number of Euler
/// steps (the Euler step from τ_i with v = (a* − A)/(1 − τ_i) lands on the straight line to a*,
/// and the last one, from τ = 1 − Δτ, lands on a*). Catches: integrating from τ = 1 to 0,
/// evaluating v at the end of a step (τ = 1 reached: division by zero), a flipped velocity sign,
/// a wrong Δτ or number of steps.
#[test]
fn euler_sampler_recovers_a_point_mass_with_its_exact_field() {
    let mut rng = Rng(1);
    let cfg = FramConfig::tiny(Variant::Fram);
    let (h, d) = (cfg.horizon, cfg.action_dim);
    let a_star = (rng.normal_t(&[1, h, d]) * 0.8).expect("a*");
    let a0 = rng.normal_t(&[64, h, d]);
    for steps in [1, 2, cfg.flow_steps, 10] {
        let mut taus = Vec::new();
        let a1 = euler_integrate(&a0, steps, |x, tau| {
            taus.push(tau);
            point_mass_field(&a_star, x, tau)
        })
        .expect("integrate");
        assert_eq!(taus.len(), steps);
        for (i, t) in taus.iter().enumerate() {
            let want = i as f64 / steps as f64;
            assert!(
                (t - want).abs() < 1e-12,
                "{steps} steps: τ {taus:?}, from 0 at step starts"
            );
        }
        let err = scalar(
            &a1.broadcast_sub(&a_star)
                .expect("sub")
                .abs()
                .expect("abs")
                .max_all()
                .expect("max"),
        );
        assert!(err < 1e-4, "{steps} steps: max |A_1 − a*| = {err}");
    }
}

/// Data N(μ, σ²) per coordinate, noise N(0, 1): the exact field of the linear interpolation is
/// v(x, τ) = E[A_1 − A_0 | A_τ = x] = μ + (τσ² − (1 − τ))/s²·(x − τμ), s² = (1 − τ)² + τ²σ².
/// Integrating it from noise gives samples with the data's mean and standard deviation.
/// Catches the same mutations as the point-mass test, on a non-degenerate distribution.
#[test]
fn euler_sampler_recovers_a_gaussian_with_its_exact_field() {
    let mu = [1.5f64, -0.5, 0.0];
    let sigma = [0.3f64, 0.8, 1.6];
    let mut rng = Rng(2);
    let n = 8192;
    let a0 = rng.normal_t(&[n, mu.len()]);
    let mu_t = Tensor::new(&[mu.map(|x| x as f32)], &CPU).expect("μ");
    let field = |x: &Tensor, tau: f64| -> Result<Tensor> {
        let coef: Vec<f32> = sigma
            .iter()
            .map(|s| {
                let s2 = (1.0 - tau).powi(2) + tau * tau * s * s;
                ((tau * s * s - (1.0 - tau)) / s2) as f32
            })
            .collect();
        let coef = Tensor::from_vec(coef, (1, mu.len()), &CPU)?;
        let centred = x.broadcast_sub(&(&mu_t * tau)?)?;
        centred.broadcast_mul(&coef)?.broadcast_add(&mu_t)
    };
    let a1 = euler_integrate(&a0, 50, field).expect("integrate");
    let (mean, std) = column_stats(&a1);
    for j in 0..mu.len() {
        assert!(
            (mean[j] - mu[j]).abs() < 0.05,
            "coordinate {j}: mean {} vs μ {}",
            mean[j],
            mu[j]
        );
        assert!(
            (std[j] - sigma[j]).abs() < 0.05 * sigma[j].max(1.0),
            "coordinate {j}: std {} vs σ {}",
            std[j],
            sigma[j]
        );
    }
}

/// The pair the loss regresses (A_τ, target) is the one the sampler integrates: with the exact
/// point-mass field, the masked MSE against the target is zero, at every τ. Also A_τ is the noise
/// at τ = 0 and the data at τ = 1. Catches: A_τ = τA_0 + (1 − τ)A_1 (flipped interpolation), a
/// target of A_0 − A_1 (flipped velocity).
#[test]
fn training_pair_matches_the_sampler_convention() {
    let mut rng = Rng(3);
    let (b, h, d) = (6, 16, 7);
    let a_star = rng.normal_t(&[b, h, d]);
    let a0 = rng.normal_t(&[b, h, d]);
    let taus = [0.0f32, 0.1, 0.3, 0.5, 0.8, 0.95];
    let tau = Tensor::new(&taus, &CPU).expect("τ");
    let (a_tau, target) = flow_interpolation(&a0, &a_star, &tau).expect("pair");
    let ones = Tensor::ones((b, h), DType::F32, &CPU).expect("mask");
    for (i, &t) in taus.iter().enumerate() {
        let row = |x: &Tensor| x.narrow(0, i, 1).expect("row");
        let v = point_mass_field(&row(&a_star), &row(&a_tau), t as f64).expect("v");
        let mse =
            scalar(&masked_mse(&v, &row(&target), &ones.narrow(0, i, 1).expect("m")).expect("mse"));
        assert!(
            mse < 1e-8,
            "τ = {t}: oracle field vs training target, MSE {mse}"
        );
    }
    let ends = Tensor::new(&[0f32, 1.0], &CPU).expect("τ");
    let two = |x: &Tensor| x.narrow(0, 0, 2).expect("two");
    let (at, _) = flow_interpolation(&two(&a0), &two(&a_star), &ends).expect("pair");
    let first = |x: &Tensor| x.narrow(0, 0, 1).expect("0");
    let second = |x: &Tensor| x.narrow(0, 1, 1).expect("1");
    assert!(
        max_abs_diff(&first(&at), &first(&a0)) < 1e-6,
        "A_τ at τ = 0 is the noise"
    );
    assert!(
        max_abs_diff(&second(&at), &second(&a_star)) < 1e-6,
        "A_τ at τ = 1 is the data"
    );
}

// ---- Model fixtures ---------------------------------------------------------------------------

/// A random batch of `b` samples for `cfg` (uniform images, normal state, text and actions, all
/// steps and label points valid).
fn random_inputs(cfg: &FramConfig, b: usize, rng: &mut Rng) -> Batch {
    let v = cfg.views.len();
    let s = cfg.image_size;
    Batch {
        images: rng.uniform_t(0.0, 1.0, &[b, v, 3, s, s]),
        state: rng.normal_t(&[b, cfg.state_dim]),
        text_tokens: rng.normal_t(&[b, 8, cfg.text.hidden_size]),
        text_emb: rng.normal_t(&[b, cfg.text.hidden_size]),
        actions: rng.normal_t(&[b, cfg.horizon, cfg.action_dim]),
        action_mask: Tensor::ones((b, cfg.horizon), DType::F32, &CPU).expect("mask"),
        traj: (rng.normal_t(&[b, v, cfg.k, 9]) * 0.5).expect("traj"),
        traj_valid: Tensor::ones((b, v, cfg.k), DType::F32, &CPU).expect("valid"),
    }
}

fn build(cfg: &FramConfig, seed: u64) -> (Fram, VarMap) {
    let vm = VarMap::new();
    let m = Fram::new(cfg, seeded_var_builder(&vm, seed, DType::F32, &CPU)).expect("model");
    (m, vm)
}

/// The model's L_FM is the MSE of its velocity at the library's A_τ against the library's target
/// (so the model trains on the convention the oracle tests pin down). Catches an interpolation or
/// target in `Fram::loss` that differs from `flow_interpolation`.
#[test]
fn model_flow_loss_uses_the_training_pair() {
    let cfg = FramConfig::tiny(Variant::Fram);
    let (m, _vm) = build(&cfg, 11);
    let mut rng = Rng(4);
    let i = random_inputs(&cfg, 3, &mut rng);
    let a0 = rng.normal_t(&[3, cfg.horizon, cfg.action_dim]);
    let tau = Tensor::new(&[0.2f32, 0.5, 0.9], &CPU).expect("τ");
    let flow = FlowNoise { a0: &a0, tau: &tau };
    let l = m
        .loss(
            &i.obs(),
            &i.targets(),
            &flow,
            &LossWeights::default(),
            false,
        )
        .expect("loss");
    let cond = m.encode(&i.obs(), false).expect("encode");
    let (a_tau, target) = flow_interpolation(&a0, &i.actions, &tau).expect("pair");
    let v = m.velocity(&cond, &a_tau, &tau).expect("v");
    let want = scalar(&masked_mse(&v, &target, &i.action_mask).expect("mse"));
    let got = scalar(&l.fm);
    assert!(
        (got - want).abs() <= 1e-6 * want.abs().max(1.0),
        "L_FM {got} vs {want}"
    );
}

// ---- 2. Overfitting: the sampled chunk reaches the targets ------------------------------------

/// Two fixed observations with two different, non-trivial target chunks: after training the
/// action expert on them (the library's A_τ / target pair, many (A_0, τ) draws per observation
/// and step, the training optimiser), `Fram::sample` from fresh noise (several seeds) reproduces
/// each target chunk to within 0.2 (max abs over the chunk; targets span ±0.9, and the untrained
/// model is off by ~4), and before training it does not. The encoder is frozen (c_t computed once,
/// detached) so that the test stays fast on a CPU: the ResNet is what costs, not the flow.
/// Catches any mismatch between the training convention and the sampler's (flipped
/// interpolation, flipped target, the sampler integrating from 1 to 0 or feeding 1 − τ to the
/// field, a wrong step count), and a velocity that ignores A_τ or τ.
#[test]
fn overfit_two_samples_sampled_chunks_match_targets() {
    let mut cfg = FramConfig::tiny(Variant::Fram);
    cfg.image_size = 32;
    cfg.horizon = 8;
    let (m, vm) = build(&cfg, 5);
    let mut rng = Rng(5);
    let (h, d) = (cfg.horizon, cfg.action_dim);
    let mut base = random_inputs(&cfg, 2, &mut rng);
    let targets: Vec<f32> = (0..2 * h * d)
        .map(|n| {
            let (b, t, j) = (n / (h * d), (n / d) % h, n % d);
            let phase = 0.35 * t as f64 + 1.3 * j as f64 + 2.0 * b as f64;
            (0.6 * phase.sin() + if b == 0 { 0.3 } else { -0.3 }) as f32
        })
        .collect();
    base.actions = Tensor::from_vec(targets, (2, h, d), &CPU).expect("targets");
    let span = scalar(&base.actions.abs().expect("abs").max_all().expect("max"));
    assert!(span > 0.5, "targets are non-trivial: max |a| = {span}");

    let sample_err = |seed: u64| -> f32 {
        let mut r = Rng(1000 + seed);
        let noise = r.normal_t(&[2, h, d]);
        let (a, _) = m.sample(&base.obs(), &noise).expect("sample");
        max_abs_diff(&a, &base.actions)
    };
    let before = sample_err(0);
    assert!(before > 0.3, "untrained model already matches: {before}");

    // c_t of the two observations (eval mode, as `sample` computes it), repeated `reps` times.
    let reps = 16;
    let n = 2 * reps;
    let cond = m.encode(&base.obs(), false).expect("encode");
    let idx: Vec<u32> = (0..n).map(|i| (i % 2) as u32).collect();
    let idx = Tensor::new(idx.as_slice(), &CPU).expect("idx");
    let rep = |t: &Tensor| t.detach().index_select(&idx, 0).expect("repeat");
    let batch_cond = fram::model::Condition {
        c: rep(&cond.c),
        e: rep(&cond.e),
        tokens: cond.tokens.as_ref().map(rep),
        traj: None,
    };
    let a1 = rep(&base.actions);
    let mask = Tensor::ones((n, h), DType::F32, &CPU).expect("mask");
    let vars: Vec<(String, Var)> = trainable_vars(&vm)
        .into_iter()
        .filter(|(name, _)| name.starts_with("expert."))
        .collect();
    let mut opt =
        Adam::new(backbone_groups(&vars, 3e-3, 3e-3), AdamConfig::default()).expect("adam");
    let steps = 800;
    let t0 = std::time::Instant::now();
    let mut last = f32::NAN;
    for step in 0..steps {
        if step == 3 * steps / 4 {
            opt.set_lr("rest", 3e-4).expect("lr");
        }
        let a0 = rng.normal_t(&[n, h, d]);
        let tau = rng.uniform_t(0.0, 1.0, &[n]);
        let (a_tau, target) = flow_interpolation(&a0, &a1, &tau).expect("pair");
        let v = m.velocity(&batch_cond, &a_tau, &tau).expect("v");
        let fm = masked_mse(&v, &target, &mask).expect("L_FM");
        last = scalar(&fm);
        let grads = fm.backward().expect("backward");
        opt.step(&grads, Some(1.0)).expect("step");
    }
    eprintln!(
        "overfit: {steps} steps in {:.1?}, last L_FM {last}",
        t0.elapsed()
    );
    let errs: Vec<f32> = (0..4).map(sample_err).collect();
    eprintln!("max |sampled − target| per seed: {errs:?} (before training {before})");
    assert!(
        errs.iter().all(|e| *e < 0.2),
        "max |sampled − target| per seed: {errs:?} (before training {before})"
    );
}

// ---- 3. Padding ------------------------------------------------------------------------------

/// Steps after the end of a demonstration (mask 0) do not enter L_FM or L_BC; a valid step does.
///
/// L_FM's velocity field sees the whole chunk A_τ (self-attention over the H steps), so a padded
/// target changed on its own also changes A_τ and, through attention, the prediction at valid
/// steps: that dependence is the model's input, not the loss. To test the loss, each change of a
/// target A_1 by δ at a step comes with A_0 − τδ/(1 − τ) there, which keeps A_τ (the network's
/// input) and changes only the regression target A_1 − A_0 of that step. Catches: the mask
/// ignored, applied to the wrong steps or inverted, or an average over all steps.
#[test]
fn padded_steps_do_not_change_the_action_losses() {
    let cfg = FramConfig::tiny(Variant::Fram);
    let (m, _vm) = build(&cfg, 13);
    let mut rng = Rng(6);
    let (b, h, d) = (2, cfg.horizon, cfg.action_dim);
    let mut i = random_inputs(&cfg, b, &mut rng);
    let pad_from = h - 5; // sample 0 ends 5 steps early
    let mut mask = vec![1f32; b * h];
    mask[pad_from..h].fill(0.0);
    i.action_mask = Tensor::from_vec(mask, (b, h), &CPU).expect("mask");
    let a0 = rng.normal_t(&[b, h, d]);
    let taus = [0.35f32, 0.7];
    let tau = Tensor::new(&taus, &CPU).expect("τ");
    let w = LossWeights::default();
    let losses = |a1: &Tensor, a0: &Tensor| -> (f32, f32) {
        let flow = FlowNoise { a0, tau: &tau };
        let l = m
            .loss(
                &i.obs(),
                &Targets {
                    actions: a1,
                    ..i.targets()
                },
                &flow,
                &w,
                false,
            )
            .expect("loss");
        (scalar(&l.fm), scalar(&l.bc))
    };
    // δ on the given (sample, step) cells of A_1, with A_0 compensated so A_τ stays the same.
    let perturb = |cells: &[(usize, usize)], delta: &dyn Fn(usize) -> f32| -> (Tensor, Tensor) {
        let (mut a1v, mut a0v) = (flat(&i.actions), flat(&a0));
        for &(s, t) in cells {
            let k = taus[s] / (1.0 - taus[s]);
            for j in 0..d {
                let n = (s * h + t) * d + j;
                let dl = delta(n);
                a1v[n] += dl;
                a0v[n] -= k * dl;
            }
        }
        (
            Tensor::from_vec(a1v, (b, h, d), &CPU).expect("a1"),
            Tensor::from_vec(a0v, (b, h, d), &CPU).expect("a0"),
        )
    };
    let (fm, bc) = losses(&i.actions, &a0);
    let close = |x: f32, y: f32| (x - y).abs() <= 1e-5 * y.abs().max(1e-3);

    // Arbitrary, large changes of every padded target.
    let padded: Vec<(usize, usize)> = (pad_from..h).map(|t| (0, t)).collect();
    let (a1p, a0p) = perturb(&padded, &|n| 50.0 * ((n as f32) * 0.77).sin() + 7.0);
    let a_tau = |a1: &Tensor, a0: &Tensor| flow_interpolation(a0, a1, &tau).expect("A_τ").0;
    assert!(
        max_abs_diff(&a_tau(&a1p, &a0p), &a_tau(&i.actions, &a0)) < 1e-4,
        "the compensation keeps A_τ"
    );
    let (fm_p, bc_p) = losses(&a1p, &a0p);
    assert!(
        close(fm_p, fm),
        "padded targets changed L_FM: {fm} → {fm_p}"
    );
    assert_eq!(bc_p, bc, "padded targets changed L_BC");
    // L_BC sees no A_τ: even the targets alone leave it unchanged.
    let (_, bc_only) = losses(&a1p, &a0);
    assert_eq!(bc_only, bc, "padded targets changed L_BC");

    // One valid step of the same sample, by a modest amount: both losses move.
    let (a1v, a0v) = perturb(&[(0, pad_from - 1)], &|_| 0.5);
    let (fm_v, bc_v) = losses(&a1v, &a0v);
    assert!(
        !close(fm_v, fm) && (fm_v - fm).abs() > 1e-4,
        "a valid step left L_FM at {fm}"
    );
    assert!((bc_v - bc).abs() > 1e-4, "a valid step left L_BC at {bc}");
}

// ---- 4. f_local reads at q̂ -------------------------------------------------------------------

/// f_local depends on the trajectory it reads at (two trajectories → different f_local, the same
/// one twice → the same), and the f_local inside c_t is the one read at the predicted q̂ (the first
/// two coordinates of ẑ). Catches: the sampler or f_local ignoring q, and `encode` reading at
/// anything other than q̂ (other coordinates of ẑ, another view's trajectory, the label).
#[test]
fn local_features_read_at_the_predicted_coordinates() {
    let cfg = FramConfig::tiny(Variant::Fram);
    let (m, _vm) = build(&cfg, 17);
    let mut rng = Rng(7);
    let b = 2;
    let i = random_inputs(&cfg, b, &mut rng);
    let (f, fh, fw) = m.feature_maps(&i.images, &i.text_emb, false).expect("F");
    let v = cfg.views.len();
    let f = f.reshape((b, v, fh * fw, cfg.d_v)).expect("views");
    let view = |k: usize| f.narrow(1, k, 1).expect("view").squeeze(1).expect("sq");
    let q1 = rng.uniform_t(-0.9, 0.9, &[b, cfg.k, 2]);
    let q2 = rng.uniform_t(-0.9, 0.9, &[b, cfg.k, 2]);
    let l1 = m.local_features(0, &view(0), fh, fw, &q1).expect("f_local");
    let l1b = m.local_features(0, &view(0), fh, fw, &q1).expect("f_local");
    let l2 = m.local_features(0, &view(0), fh, fw, &q2).expect("f_local");
    assert_eq!(l1.dims(), &[b, cfg.d_v]);
    assert_eq!(flat(&l1), flat(&l1b), "same q̂, same f_local");
    let diff = max_abs_diff(&l1, &l2);
    assert!(
        diff > 1e-3,
        "another q̂ gives the same f_local (max diff {diff})"
    );

    // c_t = [g_t; trajectory embedding; f_local^0; f_local^1]: its f_local parts are read at q̂.
    let cond = m.encode(&i.obs(), false).expect("encode");
    let z = cond.traj.as_ref().expect("ẑ");
    let off = cfg.global_width + cfg.traj_embed_width;
    for k in 0..v {
        let q_hat = z
            .narrow(1, k, 1)
            .and_then(|t| t.squeeze(1))
            .and_then(|t| t.narrow(2, 0, 2))
            .and_then(|t| t.contiguous())
            .expect("q̂");
        let want = m
            .local_features(k, &view(k), fh, fw, &q_hat)
            .expect("f_local");
        let got = cond.c.narrow(1, off + k * cfg.d_v, cfg.d_v).expect("slice");
        let err = max_abs_diff(&got, &want);
        assert!(
            err < 1e-5,
            "view {k}: f_local in c_t is not read at q̂ (max diff {err})"
        );
        let other = m.local_features(k, &view(k), fh, fw, &q1).expect("f_local");
        assert!(
            max_abs_diff(&got, &other) > 1e-3,
            "view {k}: c_t does not depend on q̂"
        );
    }
}

// ---- 5. FiLM -----------------------------------------------------------------------------------

/// F_t^v = (1 + γ(e_ℓ)) ⊙ φ(I) + β(e_ℓ): the same images with two language embeddings give
/// different feature maps; each sample's maps use its own e_ℓ (same result alone as in a batch);
/// with the FiLM generator zeroed (γ = β = 0) the embedding no longer matters, and the maps are
/// φ(I), not zero. Catches: FiLM not applied or not reading e_ℓ, e_ℓ repeated over the views in
/// the wrong order, a scale of γ instead of 1 + γ.
#[test]
fn film_conditions_the_feature_maps_on_the_language_embedding() {
    let cfg = FramConfig::tiny(Variant::Fram);
    let (m, vm) = build(&cfg, 19);
    let mut rng = Rng(8);
    let b = 2;
    let i = random_inputs(&cfg, b, &mut rng);
    let e2 = rng.normal_t(&[b, cfg.text.hidden_size]);
    let (f1, fh, fw) = m.feature_maps(&i.images, &i.text_emb, false).expect("F");
    let (f2, _, _) = m.feature_maps(&i.images, &e2, false).expect("F");
    let v = cfg.views.len();
    assert_eq!(f1.dims(), &[b * v, fh * fw, cfg.d_v]);
    let diff = max_abs_diff(&f1, &f2);
    assert!(diff > 1e-3, "e_ℓ does not change F_t^v (max diff {diff})");
    // Sample 1 alone, with its own e_ℓ, gives the rows of sample 1 in the batch (eval mode: the
    // batch norms use running statistics, so samples do not interact).
    let one = |t: &Tensor| t.narrow(0, 1, 1).expect("sample 1");
    let (alone, _, _) = m
        .feature_maps(&one(&i.images), &one(&i.text_emb), false)
        .expect("F");
    let in_batch = f1.narrow(0, v, v).expect("rows");
    // To f32 rounding relative to the maps' size: a single sample's few rows take the
    // dot-product kernel of `model::skinny`, the batch's the general matrix product.
    let scale = scalar(&in_batch.abs().expect("abs").max_all().expect("max"));
    let err = max_abs_diff(&alone, &in_batch);
    assert!(
        err < 1e-5 * scale.max(1.0),
        "e_ℓ reaches the wrong sample's views (max diff {err}, maps up to {scale})"
    );

    {
        let data = vm.data().lock().expect("varmap");
        let mut zeroed = 0;
        for (name, var) in data.iter().filter(|(n, _)| n.starts_with("vision.film.")) {
            var.set(&var.zeros_like().expect("zeros")).expect("set");
            zeroed += 1;
            assert!(name.ends_with("weight") || name.ends_with("bias"), "{name}");
        }
        assert_eq!(zeroed, 2, "the FiLM generator is one linear layer");
    }
    let (g1, _, _) = m.feature_maps(&i.images, &i.text_emb, false).expect("F");
    let (g2, _, _) = m.feature_maps(&i.images, &e2, false).expect("F");
    assert_eq!(flat(&g1), flat(&g2), "γ = β = 0: e_ℓ must not matter");
    let scale = scalar(&g1.abs().expect("abs").max_all().expect("max"));
    assert!(scale > 1e-3, "γ = β = 0 must leave φ(I), got all zeros");
}

// ---- 6. Learning-rate groups -------------------------------------------------------------------

/// The backbone group holds exactly the ResNet-18 trunk's parameters (torchvision names under
/// `vision.trunk.`, where the ImageNet weights are loaded) at the backbone rate, and the rest group
/// everything else at the main rate, for FRAM and −Traj. Catches: a prefix that takes in the
/// projection or FiLM (`vision.`), one that misses the stem (`vision.trunk.layer`), swapped rates,
/// a var in both groups or in neither.
#[test]
fn backbone_group_is_exactly_the_resnet_trunk() {
    assert_eq!(BACKBONE_PREFIX, "vision.trunk.");
    for variant in [Variant::Fram, Variant::MinusTraj] {
        let cfg = FramConfig::tiny(variant);
        let (_m, vm) = build(&cfg, 23);
        let vars = trainable_vars(&vm);
        let groups = backbone_groups(&vars, 2e-5, 4e-4);
        assert_eq!(groups.len(), 2);
        let names = |g: usize| -> BTreeSet<String> {
            groups[g].vars.iter().map(|(n, _)| n.clone()).collect()
        };
        let (bb, rest) = (names(0), names(1));
        assert_eq!((groups[0].name.as_str(), groups[0].lr), ("backbone", 2e-5));
        assert_eq!((groups[1].name.as_str(), groups[1].lr), ("rest", 4e-4));

        let shapes = ResNet18Trunk::param_shapes();
        let want: BTreeSet<String> = shapes
            .iter()
            .map(|(n, _)| format!("vision.trunk.{n}"))
            .collect();
        {
            let data = vm.data().lock().expect("varmap");
            for (n, s) in &shapes {
                let var = data
                    .get(&format!("vision.trunk.{n}"))
                    .unwrap_or_else(|| panic!("{variant:?}: trunk var {n} missing"));
                assert_eq!(var.dims(), s.as_slice(), "{variant:?}: {n}");
            }
        }
        assert_eq!(bb, want, "{variant:?}: backbone group ≠ ResNet trunk");
        let count: usize = groups[0].vars.iter().map(|(_, v)| v.elem_count()).sum();
        assert_eq!(count, ResNet18Trunk::num_params(), "{variant:?}");
        assert!(bb.is_disjoint(&rest), "{variant:?}: a var in both groups");
        let all: BTreeSet<String> = vars.iter().map(|(n, _)| n.clone()).collect();
        assert_eq!(&bb | &rest, all, "{variant:?}: a var in neither group");
        assert!(
            rest.iter().all(|n| !n.starts_with("vision.trunk")),
            "{variant:?}: trunk var outside the backbone group"
        );
        assert!(rest.contains("vision.proj.weight") && rest.contains("vision.film.weight"));

        let opt = Adam::new(groups, AdamConfig::default()).expect("adam");
        assert_eq!(opt.lr("backbone"), Some(2e-5));
        assert_eq!(opt.lr("rest"), Some(4e-4));
    }
}

//! The tiny model on real data: overfits a batch built from the LIBERO fixture and its labels,
//! and the trained weights run through the inference API after a checkpoint round trip.

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarMap};

use fram::data::LiberoFile;
use fram::data::{Dataset, Expect, SampleRef};
use fram::label::{label_file, JobSettings};
use fram::model::checkpoint::{self, WeightSourceSpec};
use fram::model::{
    is_buffer, seeded_var_builder, toy_text_encoder, FlowNoise, Fram, FramConfig, LossWeights,
    Observation, Targets, Variant,
};
use fram::policy::{Policy, PolicyObservation};
use fram::util::SplitMix64;

mod common;
use common::fixture;

#[test]
fn tiny_model_overfits_a_fixture_batch_and_serves_it() {
    let dev = Device::Cpu;
    let tmp = tempfile::tempdir().expect("tmp");
    label_file(&fixture(), tmp.path(), &JobSettings::default(), &|| {}).expect("labels");
    let src = LiberoFile::open(&fixture()).expect("fixture");
    let cfg = FramConfig::tiny(Variant::Fram);
    let ds = Dataset::open(&[fixture()], Some(tmp.path()), &Expect::of(&cfg), 0).expect("dataset");
    let samples: Vec<SampleRef> = [(0, 10), (0, 60), (1, 100), (2, 140)]
        .iter()
        .map(|&(demo, t)| SampleRef { source: 0, demo, t })
        .collect();
    let b = ds.batch(&samples, cfg.image_size, None, 0).expect("batch");
    let n = b.batch;
    let t = |v: &[f32], shape: &[usize]| Tensor::from_vec(v.to_vec(), shape, &dev).expect("tensor");
    let images = t(&b.images, &[n, 2, 3, b.size, b.size]);
    let state = t(&b.state, &[n, 10]);
    let actions = t(&b.actions, &[n, b.horizon, 7]);
    let mask = t(&b.action_mask, &[n, b.horizon]);
    let traj = t(&b.traj, &[n, 2, b.k, 9]);
    let valid = t(&b.traj_valid, &[n, 2, b.k]);
    // Training's instruction is the task language the evaluation will give (data::task).
    let instruction = fram::data::task::instruction(&src).expect("instruction");
    assert_eq!(ds.instruction(samples[0]), instruction);
    let text = toy_text_encoder(&cfg.text, 0, &dev).expect("text");
    let instr: Vec<&str> = vec![instruction.as_str(); n];
    let (tokens, emb) = text.encode(&instr).expect("encode");

    let varmap = VarMap::new();
    let model = Fram::new(&cfg, seeded_var_builder(&varmap, 5, DType::F32, &dev)).expect("model");
    let vars: Vec<Var> = {
        let data = varmap.data().lock().expect("vars");
        data.iter()
            .filter(|(k, _)| !is_buffer(k))
            .map(|(_, v)| v.clone())
            .collect()
    };
    let mut opt = AdamW::new(
        vars,
        ParamsAdamW {
            lr: 2e-3,
            weight_decay: 0.0,
            ..Default::default()
        },
    )
    .expect("adam");
    // A fixed batch with fixed flow noise and τ: memorising it must drive the loss down.
    let mut rng = SplitMix64::new(1);
    let a0 = t(&rng.normals(n * b.horizon * 7), &[n, b.horizon, 7]);
    let tau = t(
        &(0..n).map(|_| rng.uniform() as f32).collect::<Vec<_>>(),
        &[n],
    );
    let obs = Observation {
        images: &images,
        state: &state,
        text_tokens: &tokens,
        text_emb: &emb,
    };
    let tg = Targets {
        actions: &actions,
        action_mask: &mask,
        traj: &traj,
        traj_valid: &valid,
    };
    let flow = FlowNoise { a0: &a0, tau: &tau };
    let mut first = None;
    let mut last = f32::INFINITY;
    for step in 0..300 {
        let l = model
            .loss(&obs, &tg, &flow, &LossWeights::default(), true)
            .expect("loss");
        let v = l.total.to_scalar::<f32>().expect("scalar");
        assert!(v.is_finite(), "step {step}: loss {v}");
        first.get_or_insert(v);
        last = v;
        if step % 25 == 0 {
            eprintln!("step {step}: total {v:.4}");
        }
        if v < first.unwrap_or(v) / 20.0 {
            break;
        }
        opt.backward_step(&l.total).expect("step");
    }
    let first = first.expect("ran");
    assert!(
        last * 10.0 <= first,
        "total loss fell only from {first} to {last}"
    );

    // Save, load through the inference API, act on fixture frames.
    let name = tmp.path().join("ckpt/tiny");
    let meta = common::untrained_meta(&cfg, WeightSourceSpec::random(0));
    checkpoint::save(&varmap, &meta, &name).expect("save");
    let policy = Policy::from_checkpoint(&name, &dev).expect("policy");
    let agent = src.read_frame("demo_0", "agentview", 10).expect("frame");
    let wrist = src.read_frame("demo_0", "eye_in_hand", 10).expect("frame");
    let s0 = &b.state[..10];
    let o = PolicyObservation {
        images: vec![&agent, &wrist],
        state: s0,
        instruction: &instruction,
    };
    let out = policy.act(&[o], 3).expect("act");
    assert_eq!(out.len(), 1);
    let p = &out[0];
    assert_eq!(p.actions.len(), cfg.horizon);
    assert!(p
        .actions
        .iter()
        .all(|a| a.len() == 7 && (a[6] == 1.0 || a[6] == -1.0)));
    assert_eq!(p.trajectories.len(), 2);
    assert_eq!(p.trajectories[0].len(), cfg.k);
    assert_eq!(p.sample_points[1].len(), cfg.k * 9);
    // The same seed gives the same chunk.
    let again = policy
        .act(
            &[PolicyObservation {
                images: vec![&agent, &wrist],
                state: s0,
                instruction: &instruction,
            }],
            3,
        )
        .expect("act");
    assert_eq!(again[0], *p);
    // The policy preprocesses exactly as training did: sampling the trained model directly on the
    // training batch's first sample (the same frame, state and instruction) with the policy's
    // noise gives the same chunk and trajectory.
    let one = |x: &Tensor| x.narrow(0, 0, 1).expect("narrow");
    let (im1, st1, tk1, em1) = (one(&images), one(&state), one(&tokens), one(&emb));
    let noise = t(
        &SplitMix64::new(3).normals(cfg.horizon * 7),
        &[1, cfg.horizon, 7],
    );
    let (a, cond) = model
        .sample(
            &Observation {
                images: &im1,
                state: &st1,
                text_tokens: &tk1,
                text_emb: &em1,
            },
            &noise,
        )
        .expect("sample");
    let a: Vec<Vec<f32>> = a.squeeze(0).and_then(|x| x.to_vec2()).expect("actions");
    for (x, y) in a.iter().flatten().zip(p.raw_actions.iter().flatten()) {
        assert!((x - y).abs() < 1e-4, "policy {y} vs model {x}");
    }
    let z: Vec<f32> = cond
        .traj
        .expect("traj")
        .flatten_all()
        .and_then(|x| x.to_vec1())
        .expect("z");
    assert!((z[0] - p.trajectories[0][0][0]).abs() < 1e-4);
}

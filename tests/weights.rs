//! Pretrained weights reach the model through the same code path users take: a config whose
//! `[weights]` name local directories (laid out like the hub's snapshots) with a ResNet-18
//! `model.safetensors` in torchvision names and a SigLIP-layout text tower + tokenizer.
use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};

use fram::model::checkpoint::{self, WeightSourceSpec};
use fram::model::{
    tokenizer_json, FramConfig, ResNet18Trunk, SiglipTextModel, Variant, WeightSource, Weights,
};
use fram::policy::build_from_file;

mod common;

fn dir_spec(p: &std::path::Path) -> WeightSourceSpec {
    WeightSourceSpec {
        repo: None,
        revision: None,
        dir: Some(p.to_path_buf()),
        random_seed: None,
    }
}

#[test]
fn config_weights_load_into_the_model() {
    let dev = Device::Cpu;
    let tmp = tempfile::tempdir().expect("tmp");
    let cfg = FramConfig::tiny(Variant::Fram);

    // "ImageNet" ResNet-18: a random trunk saved with torchvision names plus an fc layer.
    let rdir = tmp.path().join("resnet");
    std::fs::create_dir_all(&rdir).expect("mkdir");
    let rvm = VarMap::new();
    let rvb = VarBuilder::from_varmap(&rvm, DType::F32, &dev);
    ResNet18Trunk::new(rvb.clone()).expect("trunk");
    rvb.get((1000, 512), "fc.weight").expect("fc"); // ignored by the trunk loader
    rvm.save(rdir.join("model.safetensors"))
        .expect("save resnet");

    // SigLIP-layout text tower for the tiny text config, with config.json and tokenizer.json.
    let tdir = tmp.path().join("siglip");
    std::fs::create_dir_all(&tdir).expect("mkdir");
    let tvm = VarMap::new();
    SiglipTextModel::new(&cfg.text, VarBuilder::from_varmap(&tvm, DType::F32, &dev))
        .expect("text model");
    tvm.save(tdir.join("model.safetensors")).expect("save text");
    let t = &cfg.text;
    let config = serde_json::json!({ "text_config": {
        "vocab_size": t.vocab_size, "hidden_size": t.hidden_size,
        "intermediate_size": t.intermediate_size, "num_hidden_layers": t.num_hidden_layers,
        "num_attention_heads": t.num_attention_heads,
        "max_position_embeddings": t.max_position_embeddings,
        "layer_norm_eps": t.layer_norm_eps, "hidden_act": "gelu_pytorch_tanh"
    }});
    std::fs::write(tdir.join("config.json"), config.to_string()).expect("config");
    std::fs::write(tdir.join("tokenizer.json"), tokenizer_json()).expect("tokenizer");

    let weights = Weights {
        text: dir_spec(&tdir),
        resnet: Some(dir_spec(&rdir)),
    };
    let (_model, varmap, text) = build_from_file(&cfg, &weights, 0, &dev).expect("build");
    // The trunk holds the file's weights…
    let data = varmap.data().lock().expect("vars").clone();
    let want = rvm.data().lock().expect("vars");
    for name in [
        "conv1.weight",
        "layer3.1.bn2.running_var",
        "layer2.0.downsample.0.weight",
    ] {
        let a = data[&format!("vision.trunk.{name}")]
            .flatten_all()
            .and_then(|x| x.to_vec1::<f32>())
            .expect("ours");
        let b = want[name]
            .flatten_all()
            .and_then(|x| x.to_vec1::<f32>())
            .expect("file");
        assert_eq!(a, b, "{name}");
    }
    // …and the text encoder the file's tower.
    let (_, e) = text.encode(&["pick up the black bowl"]).expect("encode");
    assert_eq!(e.dims(), &[1, cfg.text.hidden_size]);
    drop(want);

    // A checkpoint can carry its own copy of the text encoder and loads from it alone.
    let name = tmp.path().join("run/ckpt");
    let embedded =
        checkpoint::embed_text_weights(&name, &WeightSource::Dir(tdir.clone())).expect("embed");
    assert_eq!(
        embedded.dir.as_deref(),
        Some(std::path::Path::new("ckpt.text"))
    );
    let meta = common::untrained_meta(&cfg, embedded);
    checkpoint::save(&varmap, &meta, &name).expect("save");

    // A missing file is named…
    std::fs::remove_file(tdir.join("tokenizer.json")).expect("rm");
    let err = build_from_file(&cfg, &weights, 0, &dev)
        .err()
        .expect("must fail")
        .to_string();
    assert!(err.contains("tokenizer.json"), "{err}");
    // …while the checkpoint with its embedded copy still loads.
    let policy = fram::policy::Policy::from_checkpoint(&name, &dev).expect("policy");
    assert_eq!(policy.config(), &cfg);
}

//! A deterministic toy text encoder for tiny configs (tests and CPU smoke runs), where no
//! pretrained SigLIP exists: the SigLIP text tower with weights drawn from a seeded generator and a
//! character-level tokenizer (lower-case letters, digits, space). Selected explicitly by
//! `text = { random_seed = N }` in a config; never used as a fallback for missing weights.
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

use super::siglip_text::{SiglipTextConfig, SiglipTextModel, TextEncoder, TextError};
use crate::util::rng::SplitMix64;

/// Characters of the toy vocabulary; ids start after `<unk>` = 0 and `</s>` = 1.
const CHARS: &str = " abcdefghijklmnopqrstuvwxyz0123456789";

/// The character-level `tokenizer.json` of the toy encoder.
pub fn tokenizer_json() -> String {
    let mut vocab = serde_json::Map::new();
    vocab.insert("<unk>".into(), 0.into());
    vocab.insert("</s>".into(), 1.into());
    for (i, c) in CHARS.chars().enumerate() {
        vocab.insert(c.to_string(), (i + 2).into());
    }
    serde_json::json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": [
            {"id": 0, "content": "<unk>", "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true},
            {"id": 1, "content": "</s>", "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true}
        ],
        "normalizer": null,
        "pre_tokenizer": null,
        "post_processor": null,
        "decoder": null,
        "model": {
            "type": "BPE", "dropout": null, "unk_token": "<unk>", "continuing_subword_prefix": null,
            "end_of_word_suffix": null, "fuse_unk": false, "byte_fallback": false,
            "vocab": vocab, "merges": []
        }
    })
    .to_string()
}

/// The toy encoder for `cfg` (vocabulary ≥ 39), weights from `seed`.
pub fn toy_text_encoder(
    cfg: &SiglipTextConfig,
    seed: u64,
    device: &Device,
) -> Result<TextEncoder, TextError> {
    let candle = |e: candle_core::Error| TextError::Tokenizer(format!("toy text encoder: {e}"));
    if cfg.vocab_size < CHARS.len() + 2 {
        return Err(TextError::Tokenizer(format!(
            "toy text encoder needs vocab_size ≥ {}, config has {}",
            CHARS.len() + 2,
            cfg.vocab_size
        )));
    }
    let varmap = VarMap::new();
    let model = SiglipTextModel::new(cfg, VarBuilder::from_varmap(&varmap, DType::F32, device))
        .map_err(candle)?;
    let mut rng = SplitMix64::new(seed);
    let data = varmap
        .data()
        .lock()
        .map_err(|_| TextError::Tokenizer("VarMap lock poisoned".into()))?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let var = &data[name];
        let n = var.elem_count();
        let values: Vec<f32> = if name.contains("layer_norm") && name.ends_with("weight") {
            vec![1.0; n]
        } else if name.ends_with("bias") {
            vec![0.0; n]
        } else {
            rng.normals(n).into_iter().map(|x| 0.02 * x).collect()
        };
        var.set(&Tensor::from_vec(values, var.dims(), device).map_err(candle)?)
            .map_err(candle)?;
    }
    drop(data);
    let tokenizer: tokenizers::Tokenizer = tokenizer_json()
        .parse()
        .map_err(|e: tokenizers::Error| TextError::Tokenizer(e.to_string()))?;
    TextEncoder::new(model, tokenizer)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::config::{FramConfig, Variant};

    #[test]
    fn deterministic_and_instruction_dependent() {
        let cfg = FramConfig::tiny(Variant::Fram).text;
        let a = toy_text_encoder(&cfg, 7, &Device::Cpu).expect("encoder");
        let b = toy_text_encoder(&cfg, 7, &Device::Cpu).expect("encoder");
        let ids = a.tokenize("Pick up the bowl").expect("ids");
        assert_eq!(ids.len(), 64);
        assert_eq!(ids[0], 2 + CHARS.find('p').expect("p") as u32);
        let (_, e1) = a.encode(&["pick up the bowl"]).expect("encode");
        let (_, e2) = b.encode(&["pick up the bowl"]).expect("encode");
        let (_, e3) = a.encode(&["open the drawer"]).expect("encode");
        let v = |t: &Tensor| t.flatten_all().expect("f").to_vec1::<f32>().expect("v");
        assert_eq!(v(&e1), v(&e2));
        assert_ne!(v(&e1), v(&e3));
        let c = toy_text_encoder(&cfg, 8, &Device::Cpu).expect("encoder");
        let (_, e4) = c.encode(&["pick up the bowl"]).expect("encode");
        assert_ne!(v(&e1), v(&e4));
    }
}

//! The frozen SigLIP text tower (paper §III-B): token states L_ℓ and sentence embedding e_ℓ.
//!
//! [`SiglipTextModel`] is HF `SiglipTextModel` / `SiglipTextTransformer` written out, because
//! candle-transformers' `siglip` returns only the pooled vector. Parameter names are HF's, under
//! `text_model.` (`text_model.embeddings.token_embedding.weight`,
//! `text_model.encoder.layers.{i}.self_attn.q_proj.weight`, …, `text_model.head.bias`), so the
//! full `google/siglip-base-patch16-224` `model.safetensors` loads (its `vision_model.*`,
//! `logit_scale` and `logit_bias` are not read). The forward pass is HF's, eager attention:
//! token + position embeddings; per layer `x += attn(ln1(x))`, `x += fc2(gelu_tanh(fc1(ln2(x))))`
//! with softmax(QKᵀ/√d) and no attention mask (SigLIP is trained on `</s>`-padded, unmasked
//! sequences); `L = final_layer_norm(x)`; `pooled = head(L[:, -1])`.
//!
//! The tower is frozen, so it uses candle's fast kernels without backward (layer norm, softmax).
//!
//! [`TextEncoder`] adds the tokenizer and a per-instruction cache. Tokenisation reproduces what
//! HF's `SiglipProcessor` does with the (slow, sentencepiece) `SiglipTokenizer` and
//! `padding="max_length"`, which the SigLIP model card requires because the model was trained
//! that way (the processor's own default is no padding):
//!
//! 1. `do_lower_case=True` (the tokenizer's default): the text is lowercased;
//! 2. `canonicalize_text`: ASCII punctuation (`string.punctuation`) deleted, whitespace runs
//!    collapsed to one space, ends stripped;
//! 3. sentencepiece with a `▁` prefix (in `tokenizer.json`: the Metaspace pre-tokenizer and the
//!    Unigram model, used as they are);
//! 4. `</s>` (id 1) appended; with truncation the sequence is cut to 63 tokens + `</s>`;
//! 5. padded to `model_max_length` = 64 with the pad token, which is also `</s>`;
//! 6. no attention mask is given to the model.
//!
//! Steps 1, 2, 4 and 5 are done here in Rust ([`canonicalize_text`], [`TextEncoder::tokenize`])
//! rather than trusted to `tokenizer.json`, whose normaliser and post-processor may not encode
//! them; the tokenizer's own template, truncation and padding are not used.
use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use candle_core::{bail, DType, Device, IndexOp, Module, Result, Tensor};
use candle_nn::{embedding, layer_norm, linear, Embedding, LayerNorm, Linear, VarBuilder};
use serde::{Deserialize, Serialize};

use super::layers::Heads;

/// SigLIP text tower sizes; field names and defaults are HF `SiglipTextConfig`'s, so the
/// `text_config` block of an HF `config.json` deserialises into it (absent fields take HF's
/// defaults, i.e. the base model; other HF fields are ignored). The activation is always
/// `gelu_pytorch_tanh` and the head is hidden → hidden, as in every SigLIP (v1) checkpoint;
/// [`SiglipTextConfig::from_hf_config_json`] rejects configs that say otherwise.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SiglipTextConfig {
    #[serde(default = "defaults::vocab_size")]
    pub vocab_size: usize,
    #[serde(default = "defaults::hidden_size")]
    pub hidden_size: usize,
    #[serde(default = "defaults::intermediate_size")]
    pub intermediate_size: usize,
    #[serde(default = "defaults::num_hidden_layers")]
    pub num_hidden_layers: usize,
    #[serde(default = "defaults::num_attention_heads")]
    pub num_attention_heads: usize,
    /// Also the tokenised length: SigLIP pads / truncates every instruction to this (64).
    #[serde(default = "defaults::max_position_embeddings")]
    pub max_position_embeddings: usize,
    #[serde(default = "defaults::layer_norm_eps")]
    pub layer_norm_eps: f64,
}

mod defaults {
    pub fn vocab_size() -> usize {
        32000
    }
    pub fn hidden_size() -> usize {
        768
    }
    pub fn intermediate_size() -> usize {
        3072
    }
    pub fn num_hidden_layers() -> usize {
        12
    }
    pub fn num_attention_heads() -> usize {
        12
    }
    pub fn max_position_embeddings() -> usize {
        64
    }
    pub fn layer_norm_eps() -> f64 {
        1e-6
    }
}

impl Default for SiglipTextConfig {
    fn default() -> Self {
        Self::base()
    }
}

/// Errors of the text side: config parsing, tokenisation, the model.
#[derive(Debug, thiserror::Error)]
pub enum TextError {
    #[error("SigLIP text config: {0}")]
    Config(String),
    #[error("SigLIP text config is not valid JSON: {0}")]
    ConfigJson(#[from] serde_json::Error),
    #[error("tokenizer: {0}")]
    Tokenizer(String),
    #[error("tokenizer has no `{0}` token (SigLIP uses `</s>` as end-of-sequence and padding)")]
    MissingToken(&'static str),
    #[error("token id {id} is outside the text model's vocabulary of {vocab}")]
    TokenOutOfRange { id: u32, vocab: usize },
    #[error("text-embedding cache lock poisoned")]
    Poisoned,
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

impl SiglipTextConfig {
    /// `google/siglip-base-patch16-224` text tower: vocab 32000, width 768, FFN 3072, 12 layers,
    /// 12 heads, 64 positions, LayerNorm eps 1e-6, `gelu_pytorch_tanh`.
    pub fn base() -> Self {
        Self {
            vocab_size: defaults::vocab_size(),
            hidden_size: defaults::hidden_size(),
            intermediate_size: defaults::intermediate_size(),
            num_hidden_layers: defaults::num_hidden_layers(),
            num_attention_heads: defaults::num_attention_heads(),
            max_position_embeddings: defaults::max_position_embeddings(),
            layer_norm_eps: defaults::layer_norm_eps(),
        }
    }

    /// Reads an HF `config.json`: a `SiglipModel` config (`text_config` block used) or a
    /// `SiglipTextModel` config (the root is the text config).
    pub fn from_hf_config_json(json: &str) -> std::result::Result<Self, TextError> {
        let root: serde_json::Value = serde_json::from_str(json)?;
        let text = match root.get("text_config") {
            Some(t) if !t.is_null() => t,
            _ => &root,
        };
        let cfg: Self = serde_json::from_value(text.clone())?;
        if let Some(act) = text.get("hidden_act").and_then(|v| v.as_str()) {
            if act != "gelu_pytorch_tanh" {
                return Err(TextError::Config(format!(
                    "hidden_act {act:?} is not supported (only gelu_pytorch_tanh)"
                )));
            }
        }
        if let Some(p) = text.get("projection_size").and_then(|v| v.as_u64()) {
            if p as usize != cfg.hidden_size {
                return Err(TextError::Config(format!(
                    "projection_size {p} ≠ hidden_size {} is not supported",
                    cfg.hidden_size
                )));
            }
        }
        cfg.validate()?;
        Ok(cfg)
    }

    /// Rejects sizes the model cannot be built with.
    pub fn validate(&self) -> std::result::Result<(), TextError> {
        if self.num_attention_heads == 0 || self.hidden_size % self.num_attention_heads != 0 {
            return Err(TextError::Config(format!(
                "hidden_size {} is not divisible by num_attention_heads {}",
                self.hidden_size, self.num_attention_heads
            )));
        }
        if self.vocab_size == 0 || self.max_position_embeddings == 0 || self.num_hidden_layers == 0
        {
            return Err(TextError::Config(
                "vocab_size, max_position_embeddings and num_hidden_layers must be ≥ 1".into(),
            ));
        }
        Ok(())
    }

    /// Per-head width.
    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads.max(1)
    }

    /// Number of parameters, from the shapes (base: 110,271,744).
    pub fn num_params(&self) -> usize {
        let h = self.hidden_size;
        let f = self.intermediate_size;
        let linear = |i: usize, o: usize| i * o + o;
        let ln = 2 * h;
        let layer = 4 * linear(h, h) + linear(h, f) + linear(f, h) + 2 * ln;
        self.vocab_size * h
            + self.max_position_embeddings * h
            + self.num_hidden_layers * layer
            + ln
            + linear(h, h)
    }
}

#[derive(Debug, Clone)]
struct Attention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    out_proj: Linear,
    heads: Heads,
    scale: f64,
}

impl Attention {
    fn new(cfg: &SiglipTextConfig, vb: VarBuilder) -> Result<Self> {
        let h = cfg.hidden_size;
        let head_dim = cfg.head_dim();
        Ok(Self {
            q_proj: linear(h, h, vb.pp("q_proj"))?,
            k_proj: linear(h, h, vb.pp("k_proj"))?,
            v_proj: linear(h, h, vb.pp("v_proj"))?,
            out_proj: linear(h, h, vb.pp("out_proj"))?,
            heads: Heads {
                count: cfg.num_attention_heads,
                dim: head_dim,
            },
            scale: (head_dim as f64).powf(-0.5),
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, l, _) = x.dims3()?;
        let split = |t: Tensor| self.heads.split(t, b, l);
        let q = split(self.q_proj.forward(x)?)?;
        let k = split(self.k_proj.forward(x)?)?;
        let v = split(self.v_proj.forward(x)?)?;
        let dtype = q.dtype();
        // HF computes the softmax in f32.
        let w = (q.matmul(&k.t()?)? * self.scale)?.to_dtype(DType::F32)?;
        let w = candle_nn::ops::softmax_last_dim(&w)?.to_dtype(dtype)?;
        let o = w.matmul(&v)?.transpose(1, 2)?.reshape((b, l, ()))?;
        self.out_proj.forward(&o)
    }
}

#[derive(Debug, Clone)]
struct EncoderLayer {
    self_attn: Attention,
    layer_norm1: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    layer_norm2: LayerNorm,
}

impl EncoderLayer {
    fn new(cfg: &SiglipTextConfig, vb: VarBuilder) -> Result<Self> {
        let (h, f, eps) = (cfg.hidden_size, cfg.intermediate_size, cfg.layer_norm_eps);
        Ok(Self {
            self_attn: Attention::new(cfg, vb.pp("self_attn"))?,
            layer_norm1: layer_norm(h, eps, vb.pp("layer_norm1"))?,
            fc1: linear(h, f, vb.pp("mlp").pp("fc1"))?,
            fc2: linear(f, h, vb.pp("mlp").pp("fc2"))?,
            layer_norm2: layer_norm(h, eps, vb.pp("layer_norm2"))?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = (x + self.self_attn.forward(&self.layer_norm1.forward(x)?)?)?;
        // gelu_pytorch_tanh = candle's (tanh-approximation) gelu.
        let m = self
            .fc2
            .forward(&self.fc1.forward(&self.layer_norm2.forward(&x)?)?.gelu()?)?;
        x + m
    }
}

/// HF `SiglipTextModel` (text tower of SigLIP), returning the token states and the pooled output.
#[derive(Debug, Clone)]
pub struct SiglipTextModel {
    token_embedding: Embedding,
    position_embedding: Embedding,
    layers: Vec<EncoderLayer>,
    final_layer_norm: LayerNorm,
    head: Linear,
    cfg: SiglipTextConfig,
    device: Device,
}

impl SiglipTextModel {
    /// Builds the tower reading `text_model.*` under `vb` (the root of a SigLIP checkpoint).
    pub fn new(cfg: &SiglipTextConfig, vb: VarBuilder) -> Result<Self> {
        if let Err(e) = cfg.validate() {
            bail!("{e}");
        }
        let device = vb.device().clone();
        let vb = vb.pp("text_model");
        let emb = vb.pp("embeddings");
        let h = cfg.hidden_size;
        let enc = vb.pp("encoder").pp("layers");
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| EncoderLayer::new(cfg, enc.pp(i.to_string())))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            token_embedding: embedding(cfg.vocab_size, h, emb.pp("token_embedding"))?,
            position_embedding: embedding(
                cfg.max_position_embeddings,
                h,
                emb.pp("position_embedding"),
            )?,
            layers,
            final_layer_norm: layer_norm(h, cfg.layer_norm_eps, vb.pp("final_layer_norm"))?,
            head: linear(h, h, vb.pp("head"))?,
            cfg: cfg.clone(),
            device,
        })
    }

    pub fn config(&self) -> &SiglipTextConfig {
        &self.cfg
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// `input_ids` `(B, L)` (u32, L ≤ max_position_embeddings; SigLIP uses L = 64) →
    /// (`L_ℓ` = final_layer_norm(last hidden states) `(B, L, hidden)`,
    ///  `e_ℓ` = head(L_ℓ[:, L-1]) `(B, hidden)`), exactly HF's `last_hidden_state` and
    /// `pooler_output`.
    pub fn forward(&self, input_ids: &Tensor) -> Result<(Tensor, Tensor)> {
        let (_, l) = input_ids.dims2()?;
        if l == 0 || l > self.cfg.max_position_embeddings {
            bail!(
                "SigLIP text: sequence length {l} not in 1..={}",
                self.cfg.max_position_embeddings
            );
        }
        let positions = Tensor::arange(0u32, l as u32, input_ids.device())?;
        let pos = self.position_embedding.forward(&positions)?.unsqueeze(0)?;
        let mut x = self
            .token_embedding
            .forward(input_ids)?
            .broadcast_add(&pos)?;
        for layer in &self.layers {
            x = layer.forward(&x)?;
        }
        let tokens = self.final_layer_norm.forward(&x)?;
        let last = tokens.i((.., l - 1, ..))?.contiguous()?;
        let pooled = self.head.forward(&last)?;
        Ok((tokens, pooled))
    }
}

/// HF `SiglipTokenizer` text canonicalisation (big_vision's): lowercase (`do_lower_case=True`),
/// delete ASCII punctuation (Python `string.punctuation`), collapse whitespace runs to one space,
/// strip.
pub fn canonicalize_text(text: &str) -> String {
    let lowered = text.to_lowercase();
    let no_punct: String = lowered
        .chars()
        .filter(|c| !c.is_ascii_punctuation())
        .collect();
    no_punct.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// Cache counters of a [`TextEncoder`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CacheStats {
    /// Requested instructions served from the cache.
    pub hits: usize,
    /// Distinct instructions that had to be run through the model.
    pub misses: usize,
    /// Instructions in the cache.
    pub entries: usize,
}

/// Instructions run through the model at once on a cache miss.
const ENCODE_CHUNK: usize = 32;

/// The frozen SigLIP text tower + its tokenizer + a cache: each distinct instruction is encoded
/// once (the tower is frozen), later requests are served from memory.
pub struct TextEncoder {
    model: SiglipTextModel,
    tokenizer: tokenizers::Tokenizer,
    eos_id: u32,
    pad_id: u32,
    cache: Mutex<HashMap<String, (Tensor, Tensor)>>,
    hits: AtomicUsize,
    misses: AtomicUsize,
}

impl std::fmt::Debug for TextEncoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TextEncoder")
            .field("config", self.model.config())
            .field("eos_id", &self.eos_id)
            .field("pad_id", &self.pad_id)
            .field("stats", &self.cache_stats())
            .finish()
    }
}

impl TextEncoder {
    /// `tokenizer` must have a `</s>` token (end of sequence and padding, as HF SigLIP). Any
    /// padding / truncation configured in the tokenizer is turned off: [`Self::tokenize`] does
    /// both the HF way.
    pub fn new(
        model: SiglipTextModel,
        mut tokenizer: tokenizers::Tokenizer,
    ) -> std::result::Result<Self, TextError> {
        let eos_id = tokenizer
            .token_to_id("</s>")
            .ok_or(TextError::MissingToken("</s>"))?;
        let vocab = model.config().vocab_size;
        if eos_id as usize >= vocab {
            return Err(TextError::TokenOutOfRange { id: eos_id, vocab });
        }
        tokenizer.with_padding(None);
        tokenizer
            .with_truncation(None)
            .map_err(|e| TextError::Tokenizer(e.to_string()))?;
        Ok(Self {
            model,
            tokenizer,
            eos_id,
            pad_id: eos_id,
            cache: Mutex::new(HashMap::new()),
            hits: AtomicUsize::new(0),
            misses: AtomicUsize::new(0),
        })
    }

    pub fn model(&self) -> &SiglipTextModel {
        &self.model
    }

    pub fn config(&self) -> &SiglipTextConfig {
        self.model.config()
    }

    /// Sequence length of every tokenised instruction (max_position_embeddings, 64 for SigLIP).
    pub fn max_length(&self) -> usize {
        self.model.config().max_position_embeddings
    }

    /// Id used for end of sequence and padding (`</s>`, 1 in SigLIP's vocabulary).
    pub fn pad_id(&self) -> u32 {
        self.pad_id
    }

    /// Token ids exactly as HF `SiglipProcessor(text, padding="max_length", truncation=True)`:
    /// `canonicalize_text` (lowercase, no punctuation, single spaces), the tokenizer's own
    /// normaliser / pre-tokeniser / model without its special-token template, then `</s>`
    /// appended, truncated to `max_length` keeping `</s>` last, padded with `</s>` to
    /// `max_length`. No attention mask: SigLIP's text tower is used unmasked.
    pub fn tokenize(&self, instruction: &str) -> std::result::Result<Vec<u32>, TextError> {
        let max_len = self.max_length();
        let text = canonicalize_text(instruction);
        let enc = self
            .tokenizer
            .encode(text.as_str(), false)
            .map_err(|e| TextError::Tokenizer(e.to_string()))?;
        let mut ids: Vec<u32> = enc.get_ids().to_vec();
        if ids.last() == Some(&self.eos_id) {
            ids.pop();
        }
        ids.truncate(max_len - 1);
        ids.push(self.eos_id);
        ids.resize(max_len, self.pad_id);
        let vocab = self.model.config().vocab_size;
        if let Some(&id) = ids.iter().find(|&&id| id as usize >= vocab) {
            return Err(TextError::TokenOutOfRange { id, vocab });
        }
        Ok(ids)
    }

    /// (`L_ℓ` `(B, 64, hidden)`, `e_ℓ` `(B, hidden)`), f32 on the model's device, one row per
    /// instruction in order. Each distinct instruction string is run through the tower once and
    /// cached; the results carry no gradient.
    pub fn encode(
        &self,
        instructions: &[&str],
    ) -> std::result::Result<(Tensor, Tensor), TextError> {
        let (l, h) = (self.max_length(), self.model.config().hidden_size);
        if instructions.is_empty() {
            let dev = self.model.device();
            return Ok((
                Tensor::zeros((0, l, h), DType::F32, dev)?,
                Tensor::zeros((0, h), DType::F32, dev)?,
            ));
        }
        let mut todo: Vec<&str> = Vec::new();
        {
            let cache = self.cache.lock().map_err(|_| TextError::Poisoned)?;
            for &s in instructions {
                if !cache.contains_key(s) && !todo.contains(&s) {
                    todo.push(s);
                }
            }
        }
        let mut fresh: HashMap<&str, (Tensor, Tensor)> = HashMap::new();
        for chunk in todo.chunks(ENCODE_CHUNK) {
            let ids = chunk
                .iter()
                .map(|s| self.tokenize(s))
                .collect::<std::result::Result<Vec<_>, _>>()?;
            let ids = Tensor::new(ids, self.model.device())?;
            let (tokens, pooled) = self.model.forward(&ids)?;
            let tokens = tokens.detach().to_dtype(DType::F32)?;
            let pooled = pooled.detach().to_dtype(DType::F32)?;
            for (i, &s) in chunk.iter().enumerate() {
                fresh.insert(s, (tokens.get(i)?, pooled.get(i)?));
            }
        }
        self.misses.fetch_add(todo.len(), Ordering::Relaxed);
        self.hits
            .fetch_add(instructions.len() - todo.len(), Ordering::Relaxed);
        let mut cache = self.cache.lock().map_err(|_| TextError::Poisoned)?;
        for (s, v) in fresh {
            cache.entry(s.to_string()).or_insert(v);
        }
        let mut toks = Vec::with_capacity(instructions.len());
        let mut pools = Vec::with_capacity(instructions.len());
        for &s in instructions {
            let (t, p) = cache
                .get(s)
                .ok_or_else(|| TextError::Tokenizer(format!("cache lost {s:?}")))?;
            toks.push(t.clone());
            pools.push(p.clone());
        }
        Ok((Tensor::stack(&toks, 0)?, Tensor::stack(&pools, 0)?))
    }

    pub fn cache_stats(&self) -> CacheStats {
        CacheStats {
            hits: self.hits.load(Ordering::Relaxed),
            misses: self.misses.load(Ordering::Relaxed),
            entries: self.cache.lock().map(|c| c.len()).unwrap_or(0),
        }
    }

    /// Drops every cached embedding (counters are kept).
    pub fn clear_cache(&self) {
        if let Ok(mut c) = self.cache.lock() {
            c.clear();
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::testutil::values as v;
    use candle_nn::VarMap;

    pub(crate) fn tiny() -> SiglipTextConfig {
        SiglipTextConfig {
            vocab_size: 100,
            hidden_size: 32,
            intermediate_size: 48,
            num_hidden_layers: 2,
            num_attention_heads: 4,
            max_position_embeddings: 64,
            layer_norm_eps: 1e-6,
        }
    }

    /// A tiny model with random weights, including non-trivial layer-norm weights and biases.
    pub(crate) fn tiny_model(dtype: DType) -> (SiglipTextModel, VarMap) {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, dtype, &Device::Cpu);
        let m = SiglipTextModel::new(&tiny(), vb).unwrap();
        for (name, var) in vm.data().lock().unwrap().iter() {
            if name.contains("norm") {
                let base = if name.ends_with("weight") { 1.0 } else { 0.0 };
                let t = (Tensor::randn(0f32, 0.3, var.dims(), &Device::Cpu).unwrap() + base)
                    .unwrap()
                    .to_dtype(dtype)
                    .unwrap();
                var.set(&t).unwrap();
            }
        }
        (m, vm)
    }

    /// Plain-Rust reference of HF SiglipTextTransformer (f64 loops), independent of candle ops.
    fn reference(cfg: &SiglipTextConfig, vm: &VarMap, ids: &[u32]) -> (Vec<f64>, Vec<f64>) {
        let data = vm.data().lock().unwrap();
        let p = |n: &str| v(data[&format!("text_model.{n}")].as_tensor());
        let (h, f, l) = (cfg.hidden_size, cfg.intermediate_size, ids.len());
        let nh = cfg.num_attention_heads;
        let hd = h / nh;
        let lin = |x: &[f64], w: &[f64], b: &[f64], i: usize, o: usize| -> Vec<f64> {
            let rows = x.len() / i;
            let mut y = vec![0.0; rows * o];
            for r in 0..rows {
                for j in 0..o {
                    let mut s = b[j];
                    for k in 0..i {
                        s += x[r * i + k] * w[j * i + k];
                    }
                    y[r * o + j] = s;
                }
            }
            y
        };
        let ln = |x: &[f64], w: &[f64], b: &[f64]| -> Vec<f64> {
            let mut y = x.to_vec();
            for r in 0..x.len() / h {
                let row = &x[r * h..(r + 1) * h];
                let m = row.iter().sum::<f64>() / h as f64;
                let var = row.iter().map(|a| (a - m) * (a - m)).sum::<f64>() / h as f64;
                for j in 0..h {
                    y[r * h + j] = (row[j] - m) / (var + cfg.layer_norm_eps).sqrt() * w[j] + b[j];
                }
            }
            y
        };
        let tok = p("embeddings.token_embedding.weight");
        let pos = p("embeddings.position_embedding.weight");
        let mut x = vec![0.0; l * h];
        for (t, &id) in ids.iter().enumerate() {
            for j in 0..h {
                x[t * h + j] = tok[id as usize * h + j] + pos[t * h + j];
            }
        }
        for i in 0..cfg.num_hidden_layers {
            let q = |n: &str| p(&format!("encoder.layers.{i}.{n}"));
            let a = ln(&x, &q("layer_norm1.weight"), &q("layer_norm1.bias"));
            let qs = lin(
                &a,
                &q("self_attn.q_proj.weight"),
                &q("self_attn.q_proj.bias"),
                h,
                h,
            );
            let ks = lin(
                &a,
                &q("self_attn.k_proj.weight"),
                &q("self_attn.k_proj.bias"),
                h,
                h,
            );
            let vs = lin(
                &a,
                &q("self_attn.v_proj.weight"),
                &q("self_attn.v_proj.bias"),
                h,
                h,
            );
            let mut o = vec![0.0; l * h];
            for head in 0..nh {
                for t in 0..l {
                    let mut s: Vec<f64> = (0..l)
                        .map(|u| {
                            (0..hd)
                                .map(|d| qs[t * h + head * hd + d] * ks[u * h + head * hd + d])
                                .sum::<f64>()
                                / (hd as f64).sqrt()
                        })
                        .collect();
                    let mx = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    s.iter_mut().for_each(|e| *e = (*e - mx).exp());
                    let z: f64 = s.iter().sum();
                    for d in 0..hd {
                        o[t * h + head * hd + d] =
                            (0..l).map(|u| s[u] / z * vs[u * h + head * hd + d]).sum();
                    }
                }
            }
            let o = lin(
                &o,
                &q("self_attn.out_proj.weight"),
                &q("self_attn.out_proj.bias"),
                h,
                h,
            );
            x.iter_mut().zip(&o).for_each(|(a, b)| *a += b);
            let a = ln(&x, &q("layer_norm2.weight"), &q("layer_norm2.bias"));
            let mut m = lin(&a, &q("mlp.fc1.weight"), &q("mlp.fc1.bias"), h, f);
            let c = (2.0 / std::f64::consts::PI).sqrt();
            m.iter_mut()
                .for_each(|e| *e = 0.5 * *e * (1.0 + (c * (*e + 0.044715 * e.powi(3))).tanh()));
            let m = lin(&m, &q("mlp.fc2.weight"), &q("mlp.fc2.bias"), f, h);
            x.iter_mut().zip(&m).for_each(|(a, b)| *a += b);
        }
        let tokens = ln(
            &x,
            &p("final_layer_norm.weight"),
            &p("final_layer_norm.bias"),
        );
        let pooled = lin(
            &tokens[(l - 1) * h..],
            &p("head.weight"),
            &p("head.bias"),
            h,
            h,
        );
        (tokens, pooled)
    }

    #[test]
    fn tiny_forward_shapes_and_reference() {
        let cfg = tiny();
        let (m, vm) = tiny_model(DType::F32);
        let ids: Vec<u32> = (0..64u32).map(|i| (i * 37 + 5) % 100).collect();
        let ids2: Vec<u32> = (0..64u32).map(|i| (i * 11 + 1) % 100).collect();
        let input = Tensor::new(vec![ids.clone(), ids2], &Device::Cpu).unwrap();
        let (tokens, pooled) = m.forward(&input).unwrap();
        assert_eq!(tokens.dims(), &[2, 64, 32]);
        assert_eq!(pooled.dims(), &[2, 32]);
        let (rt, rp) = reference(&cfg, &vm, &ids);
        let (ct, cp) = (v(&tokens.get(0).unwrap()), v(&pooled.get(0).unwrap()));
        let err = |a: &[f64], b: &[f64]| {
            a.iter()
                .zip(b)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f64::max)
        };
        // f32 vs f64 agree to ~1e-6 here; erf-gelu instead of tanh-gelu alone gives ~1e-3.
        assert!(
            err(&ct, &rt) < 2e-5,
            "tokens differ from reference: {}",
            err(&ct, &rt)
        );
        assert!(
            err(&cp, &rp) < 2e-5,
            "pooled differs from reference: {}",
            err(&cp, &rp)
        );
    }

    #[test]
    fn pooled_is_head_of_last_token() {
        let (m, vm) = tiny_model(DType::F32);
        let ids: Vec<u32> = (0..64u32).map(|i| (i * 7 + 3) % 100).collect();
        let (tokens, pooled) = m
            .forward(&Tensor::new(vec![ids], &Device::Cpu).unwrap())
            .unwrap();
        let data = vm.data().lock().unwrap();
        let w = v(data["text_model.head.weight"].as_tensor());
        let b = v(data["text_model.head.bias"].as_tensor());
        let last = v(&tokens.get(0).unwrap().get(63).unwrap());
        let first = v(&tokens.get(0).unwrap().get(0).unwrap());
        let head = |x: &[f64]| -> Vec<f64> {
            (0..32)
                .map(|j| b[j] + (0..32).map(|k| w[j * 32 + k] * x[k]).sum::<f64>())
                .collect()
        };
        let got = v(&pooled.get(0).unwrap());
        let want = head(&last);
        for j in 0..32 {
            assert!(
                (got[j] - want[j]).abs() < 1e-4,
                "{j}: {} vs {}",
                got[j],
                want[j]
            );
        }
        // Not the first token.
        let wrong = head(&first);
        assert!(got.iter().zip(&wrong).any(|(a, b)| (a - b).abs() > 1e-3));
    }

    #[test]
    fn base_param_count() {
        let n = SiglipTextConfig::base().num_params();
        assert_eq!(n, 110_271_744);
        let target = 110_270_208f64;
        assert!(((n as f64 - target) / target).abs() < 0.005);
        // The formula agrees with what the model actually allocates.
        let (_, vm) = tiny_model(DType::F32);
        let real: usize = vm.all_vars().iter().map(|v| v.elem_count()).sum();
        assert_eq!(real, tiny().num_params());
        let names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
        for n in [
            "text_model.embeddings.token_embedding.weight",
            "text_model.embeddings.position_embedding.weight",
            "text_model.encoder.layers.1.self_attn.out_proj.bias",
            "text_model.encoder.layers.0.mlp.fc1.weight",
            "text_model.encoder.layers.0.layer_norm2.bias",
            "text_model.final_layer_norm.weight",
            "text_model.head.weight",
        ] {
            assert!(names.iter().any(|k| k == n), "missing {n}");
        }
        assert_eq!(names.len(), 2 + 2 * 16 + 2 + 2);
    }

    #[test]
    fn config_from_hf_json() {
        let json = r#"{"model_type":"siglip","projection_dim":512,
            "text_config":{"hidden_size":768,"intermediate_size":3072,"model_type":"siglip_text_model",
                           "num_attention_heads":12,"vocab_size":32000},
            "vision_config":{"hidden_size":768,"patch_size":16}}"#;
        let cfg = SiglipTextConfig::from_hf_config_json(json).unwrap();
        assert_eq!(cfg, SiglipTextConfig::base());
        let text_only = r#"{"vocab_size":100,"hidden_size":32,"intermediate_size":48,
            "num_hidden_layers":2,"num_attention_heads":4,"hidden_act":"gelu_pytorch_tanh"}"#;
        assert_eq!(
            SiglipTextConfig::from_hf_config_json(text_only).unwrap(),
            tiny()
        );
        let bad = r#"{"text_config":{"hidden_act":"relu"}}"#;
        assert!(matches!(
            SiglipTextConfig::from_hf_config_json(bad),
            Err(TextError::Config(_))
        ));
        let bad_heads = r#"{"text_config":{"hidden_size":30,"num_attention_heads":4}}"#;
        assert!(SiglipTextConfig::from_hf_config_json(bad_heads).is_err());
        // Round trip through serde.
        let s = serde_json::to_string(&tiny()).unwrap();
        assert_eq!(
            serde_json::from_str::<SiglipTextConfig>(&s).unwrap(),
            tiny()
        );
    }

    #[test]
    fn encoder_is_shareable_across_threads() {
        fn check<T: Send + Sync>() {}
        check::<TextEncoder>();
        check::<SiglipTextModel>();
    }

    #[test]
    fn canonicalisation_matches_hf() {
        assert_eq!(
            canonicalize_text("  Pick up the BLACK bowl,  and place it on the plate. "),
            "pick up the black bowl and place it on the plate"
        );
        assert_eq!(
            canonicalize_text("put the cream-cheese in\tthe bowl!"),
            "put the creamcheese in the bowl"
        );
        assert_eq!(
            canonicalize_text("turn on the stove's knob"),
            "turn on the stoves knob"
        );
    }
}

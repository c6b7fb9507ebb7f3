//! FRAM (§III): vision and language encoding with FiLM, global features g_t, the per-view
//! trajectory predictor, trajectory-guided local features f_local, the condition c_t, and the
//! flow-matching action expert with its BC head and losses.
//!
//! Shapes: B batch, V views, K trajectory points, H chunk steps, S image side, h×w feature map.
use candle_core::{DType, Device, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};

use super::bcast;
use super::config::FramConfig;
use super::layers::{
    cast_like, linear, sincos_2d, timestep_embedding, DecoderLayer, LayerNorm, Linear, Mlp,
    MultiHeadAttention,
};
use super::loss::{flow_interpolation, masked_mse, trajectory_losses};
use super::resnet::{imagenet_normalise, ResNet18Trunk, OUT_CHANNELS};
use super::sampler::neighbourhood_mean;

const P: usize = FramConfig::POINT_DIM;
const LN_EPS: f64 = 1e-5;

/// One observation batch. Images are upright RGB in [0, 1]; the text tensors come from the frozen
/// text encoder (cached per instruction).
pub struct Observation<'a> {
    /// (B, V, 3, S, S)
    pub images: &'a Tensor,
    /// s_t (B, state_dim)
    pub state: &'a Tensor,
    /// L_ℓ (B, T_text, text_dim)
    pub text_tokens: &'a Tensor,
    /// e_ℓ (B, text_dim)
    pub text_emb: &'a Tensor,
}

/// Supervision for one batch.
pub struct Targets<'a> {
    /// A_1 (B, H, action_dim)
    pub actions: &'a Tensor,
    /// (B, H): 1 for steps inside the demonstration, 0 for padding after its end.
    pub action_mask: &'a Tensor,
    /// Trajectory labels (B, V, K, 9).
    pub traj: &'a Tensor,
    /// (B, V, K): 1 = used in the loss.
    pub traj_valid: &'a Tensor,
}

/// An owned batch: the tensors that [`Observation`] and [`Targets`] borrow (shapes as there).
#[derive(Debug, Clone)]
pub struct Batch {
    pub images: Tensor,
    pub state: Tensor,
    pub text_tokens: Tensor,
    pub text_emb: Tensor,
    pub actions: Tensor,
    pub action_mask: Tensor,
    pub traj: Tensor,
    pub traj_valid: Tensor,
}

impl Batch {
    /// The same batch on `dev`.
    pub fn to_device(&self, dev: &Device) -> Result<Self> {
        Ok(Self {
            images: self.images.to_device(dev)?,
            state: self.state.to_device(dev)?,
            text_tokens: self.text_tokens.to_device(dev)?,
            text_emb: self.text_emb.to_device(dev)?,
            actions: self.actions.to_device(dev)?,
            action_mask: self.action_mask.to_device(dev)?,
            traj: self.traj.to_device(dev)?,
            traj_valid: self.traj_valid.to_device(dev)?,
        })
    }

    pub fn obs(&self) -> Observation<'_> {
        Observation {
            images: &self.images,
            state: &self.state,
            text_tokens: &self.text_tokens,
            text_emb: &self.text_emb,
        }
    }

    pub fn targets(&self) -> Targets<'_> {
        Targets {
            actions: &self.actions,
            action_mask: &self.action_mask,
            traj: &self.traj,
            traj_valid: &self.traj_valid,
        }
    }
}

/// The flow-matching noise of one batch: A_0 (B, H, d_a) ~ N(0, I) and τ (B,) ~ U(0, 1), passed
/// in so that runs are reproducible.
pub struct FlowNoise<'a> {
    pub a0: &'a Tensor,
    pub tau: &'a Tensor,
}

/// λ_KP and λ_ORI of Eq. 5.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LossWeights {
    pub kp: f64,
    pub ori: f64,
}

impl Default for LossWeights {
    /// The paper's λ_KP = 20, λ_ORI = 10.
    fn default() -> Self {
        Self {
            kp: 20.0,
            ori: 10.0,
        }
    }
}

/// The loss terms of Eq. 5 (scalars).
pub struct Losses {
    pub total: Tensor,
    pub fm: Tensor,
    pub bc: Tensor,
    pub kp: Tensor,
    pub ori: Tensor,
}

/// Everything the action expert is conditioned on, computed once per observation.
pub struct Condition {
    /// c_t (B, cond_dim)
    pub c: Tensor,
    /// e_ℓ (B, text_dim)
    pub e: Tensor,
    /// Trajectory tokens (B, V·K, expert_width), from the stop-gradient trajectory.
    pub tokens: Option<Tensor>,
    /// ẑ (B, V, K, 9) as predicted (with gradient, for L_KP / L_ORI).
    pub traj: Option<Tensor>,
}

/// Vision encoder: ResNet-18 to layer3 (weights shared by the views), 1×1 projection to d_v, and
/// FiLM from e_ℓ (Eq. 1): F_t^v = (1 + γ(e_ℓ)) ⊙ φ(I_t^v) + β(e_ℓ).
struct VisionEncoder {
    trunk: ResNet18Trunk,
    proj: Linear,
    film: Linear,
    d_v: usize,
}

impl VisionEncoder {
    fn new(cfg: &FramConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            trunk: ResNet18Trunk::new(vb.pp("trunk"))?,
            proj: linear(OUT_CHANNELS, cfg.d_v, vb.pp("proj"))?,
            film: linear(cfg.text.hidden_size, 2 * cfg.d_v, vb.pp("film"))?,
            d_v: cfg.d_v,
        })
    }

    /// images (N, 3, S, S), e (N, text_dim) → F tokens (N, h·w, d_v) and (h, w).
    fn forward_t(
        &self,
        images: &Tensor,
        e: &Tensor,
        train: bool,
    ) -> Result<(Tensor, usize, usize)> {
        let x = imagenet_normalise(images)?;
        let phi = self.trunk.forward_t(&x, train)?; // (N, 256, h, w)
        let (n, c, h, w) = phi.dims4()?;
        let tokens = phi.reshape((n, c, h * w))?.transpose(1, 2)?.contiguous()?;
        let tokens = self.proj.forward(&tokens)?; // φ(I_t^v) (N, hw, d_v)
        let gb = self.film.forward(e)?;
        let gamma = gb.narrow(1, 0, self.d_v)?.unsqueeze(1)?;
        let beta = gb.narrow(1, self.d_v, self.d_v)?.unsqueeze(1)?;
        let f = bcast::add(&bcast::mul(&tokens, &(gamma + 1.0)?)?, &beta)?; // F_t^v
        Ok((f, h, w))
    }
}

/// One view's trajectory predictor: K learnable queries cross-attend to [image tokens + 2-D
/// position embedding; language tokens L_ℓ; state token] and regress ẑ_{t,k} = [q̂, d̂, ô].
struct TrajectoryDecoder {
    queries: Tensor,
    lang: Linear,
    state: Linear,
    layers: Vec<DecoderLayer>,
    norm: LayerNorm,
    head: Mlp,
}

impl TrajectoryDecoder {
    fn new(cfg: &FramConfig, vb: VarBuilder) -> Result<Self> {
        let w = cfg.traj_width;
        let layers = (0..cfg.traj_layers)
            .map(|i| {
                DecoderLayer::new(
                    w,
                    cfg.traj_heads,
                    cfg.traj_ffn,
                    true,
                    vb.pp(format!("layers.{i}")),
                )
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            queries: vb.get_with_hints(
                (cfg.k, w),
                "queries",
                Init::Randn {
                    mean: 0.0,
                    stdev: 0.02,
                },
            )?,
            lang: linear(cfg.text.hidden_size, w, vb.pp("lang"))?,
            state: linear(cfg.state_width, w, vb.pp("state"))?,
            layers,
            norm: LayerNorm::new(w, LN_EPS, vb.pp("norm"))?,
            head: Mlp::new(&[w, w, P], vb.pp("head"))?,
        })
    }

    /// f (B, hw, d), pos (hw, d), L_ℓ (B, T, text_dim), state embedding (B, sw) → ẑ (B, K, 9).
    fn forward(&self, f: &Tensor, pos: &Tensor, lang: &Tensor, s: &Tensor) -> Result<Tensor> {
        let b = f.dim(0)?;
        let memory = Tensor::cat(
            &[
                &bcast::add(f, pos)?,
                &self.lang.forward(lang)?,
                &self.state.forward(s)?.unsqueeze(1)?,
            ],
            1,
        )?;
        let (k, w) = self.queries.dims2()?;
        let mut x = bcast::expand(&cast_like(&self.queries, f)?.unsqueeze(0)?, (b, k, w))?;
        for l in &self.layers {
            x = l.forward(&x, &memory, None)?;
        }
        self.head.forward(&self.norm.forward(&x)?)
    }
}

/// Trajectory-guided local features of one view (Eq. 3): h_{t,k} is the 3×3 neighbourhood mean of
/// F_t^v at the predicted q̂_{t,k}; f_traj = mean_k h, f_target = h_{K−1}, f_attn = attention from
/// f_target over all tokens of F_t^v; f_local = MLP([f_traj; f_target; f_attn]).
struct LocalFeatures {
    attn: MultiHeadAttention,
    mlp: Mlp,
    radius: usize,
}

impl LocalFeatures {
    fn new(cfg: &FramConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            attn: MultiHeadAttention::new(cfg.d_v, cfg.local_heads, cfg.d_v, vb.pp("attn"))?,
            mlp: Mlp::new(&[3 * cfg.d_v, cfg.local_hidden, cfg.d_v], vb.pp("mlp"))?,
            radius: cfg.sample_radius,
        })
    }

    /// f tokens (B, hw, d), (h, w), q̂ (B, K, 2) → f_local (B, d).
    fn forward(&self, f: &Tensor, h: usize, w: usize, q: &Tensor) -> Result<Tensor> {
        let (b, _, d) = f.dims3()?;
        let map = f.transpose(1, 2)?.contiguous()?.reshape((b, d, h, w))?;
        // Sampled in f32 whatever the compute dtype: bf16 would quantise q̂ to ~1/128.
        let hk =
            neighbourhood_mean(&map.to_dtype(DType::F32)?, q, self.radius)?.to_dtype(f.dtype())?; // h_{t,k} (B, K, d)
        let k = hk.dim(1)?;
        let f_traj = hk.mean(1)?;
        let f_target = hk.narrow(1, k - 1, 1)?; // (B, 1, d)
        let f_attn = self.attn.forward(&f_target, f, None)?;
        let cat = Tensor::cat(&[&f_traj, &f_target.squeeze(1)?, &f_attn.squeeze(1)?], 1)?;
        self.mlp.forward(&cat)
    }
}

/// One action-expert block: (i) a residual MLP with FiLM from the summed embeddings of c_t, τ and
/// e_ℓ; (ii) a pre-LN Transformer layer: self-attention over the H steps, cross-attention to the
/// trajectory tokens (absent in −Traj), FFN.
struct ExpertBlock {
    film: Linear,
    norm_film: LayerNorm,
    film_mlp: Mlp,
    norm_sa: LayerNorm,
    sa: MultiHeadAttention,
    cross: Option<(LayerNorm, MultiHeadAttention)>,
    norm_ffn: LayerNorm,
    ffn: Mlp,
}

impl ExpertBlock {
    fn new(cfg: &FramConfig, vb: VarBuilder) -> Result<Self> {
        let w = cfg.expert_width;
        let cross = if cfg.variant.has_trajectory() {
            Some((
                LayerNorm::new(w, LN_EPS, vb.pp("norm_ca"))?,
                MultiHeadAttention::new(w, cfg.expert_heads, w, vb.pp("cross_attn"))?,
            ))
        } else {
            None
        };
        Ok(Self {
            film: linear(w, 2 * w, vb.pp("film"))?,
            norm_film: LayerNorm::new(w, LN_EPS, vb.pp("norm_film"))?,
            film_mlp: Mlp::new(&[w, cfg.expert_ffn, w], vb.pp("film_mlp"))?,
            norm_sa: LayerNorm::new(w, LN_EPS, vb.pp("norm_sa"))?,
            sa: MultiHeadAttention::new(w, cfg.expert_heads, w, vb.pp("self_attn"))?,
            cross,
            norm_ffn: LayerNorm::new(w, LN_EPS, vb.pp("norm_ffn"))?,
            ffn: Mlp::new(&[w, cfg.expert_ffn, w], vb.pp("ffn"))?,
        })
    }

    /// The cross-attention keys and values of the trajectory tokens (reused across flow steps).
    fn token_kv(&self, tokens: Option<&Tensor>) -> Result<Option<(Tensor, Tensor)>> {
        match (&self.cross, tokens) {
            (Some((_, ca)), Some(t)) => Ok(Some(ca.key_values(t)?)),
            _ => Ok(None),
        }
    }

    fn forward(&self, x: &Tensor, cond: &Tensor, kv: Option<&(Tensor, Tensor)>) -> Result<Tensor> {
        let w = x.dim(D::Minus1)?;
        let gb = self.film.forward(cond)?;
        let gamma = gb.narrow(1, 0, w)?.unsqueeze(1)?;
        let beta = gb.narrow(1, w, w)?.unsqueeze(1)?;
        let y = bcast::add(
            &bcast::mul(&self.norm_film.forward(x)?, &(gamma + 1.0)?)?,
            &beta,
        )?;
        let mut x = (x + self.film_mlp.forward(&y)?)?;
        let n = self.norm_sa.forward(&x)?;
        x = (&x + self.sa.forward(&n, &n, None)?)?;
        if let (Some((norm, ca)), Some((k, v))) = (&self.cross, kv) {
            x = (&x + ca.forward_kv(&norm.forward(&x)?, k, v, None)?)?;
        }
        &x + self.ffn.forward(&self.norm_ffn.forward(&x)?)?
    }
}

/// The velocity field v_θ(A_τ, τ, c_t, e_ℓ, Ẑ_t): each chunk step is a token with a learned
/// temporal position embedding.
struct ActionExpert {
    act_in: Linear,
    pos: Tensor,
    cond_c: Mlp,
    cond_tau: Mlp,
    cond_e: Mlp,
    blocks: Vec<ExpertBlock>,
    norm_out: LayerNorm,
    act_out: Linear,
    width: usize,
}

impl ActionExpert {
    fn new(cfg: &FramConfig, vb: VarBuilder) -> Result<Self> {
        let w = cfg.expert_width;
        Ok(Self {
            act_in: linear(cfg.action_dim, w, vb.pp("act_in"))?,
            pos: vb.get_with_hints(
                (cfg.horizon, w),
                "pos",
                Init::Randn {
                    mean: 0.0,
                    stdev: 0.02,
                },
            )?,
            cond_c: Mlp::new(&[cfg.cond_dim(), w, w], vb.pp("cond_c"))?,
            cond_tau: Mlp::new(&[w, w, w], vb.pp("cond_tau"))?,
            cond_e: Mlp::new(&[cfg.text.hidden_size, w, w], vb.pp("cond_e"))?,
            blocks: (0..cfg.expert_blocks)
                .map(|i| ExpertBlock::new(cfg, vb.pp(format!("blocks.{i}"))))
                .collect::<Result<_>>()?,
            norm_out: LayerNorm::new(w, LN_EPS, vb.pp("norm_out"))?,
            act_out: linear(w, cfg.action_dim, vb.pp("act_out"))?,
            width: w,
        })
    }

    /// What does not depend on (A_τ, τ): the condition MLPs of c_t and e_ℓ and each block's
    /// cross-attention K/V of the trajectory tokens, computed once per chunk.
    fn prepare(&self, cond: &Condition) -> Result<ExpertCache> {
        Ok(ExpertCache {
            c: self.cond_c.forward(&cond.c)?,
            e: self.cond_e.forward(&cond.e)?,
            kv: self
                .blocks
                .iter()
                .map(|b| b.token_kv(cond.tokens.as_ref()))
                .collect::<Result<_>>()?,
        })
    }

    /// A_τ (B, H, d_a), τ (B,) → velocity (B, H, d_a).
    fn forward(&self, a_tau: &Tensor, tau: &Tensor, cache: &ExpertCache) -> Result<Tensor> {
        let emb_tau = timestep_embedding(tau, self.width, tau.device())?.to_dtype(a_tau.dtype())?;
        let c = ((&cache.c + self.cond_tau.forward(&emb_tau)?)? + &cache.e)?.gelu()?;
        let x = self.act_in.forward(a_tau)?;
        let mut x = bcast::add(&x, &cast_like(&self.pos, &x)?)?;
        for (b, kv) in self.blocks.iter().zip(&cache.kv) {
            x = b.forward(&x, &c, kv.as_ref())?;
        }
        self.act_out.forward(&self.norm_out.forward(&x)?)
    }
}

/// The part of the action expert's computation shared by all flow steps of one chunk
/// (see [`Fram::prepare_expert`]).
pub struct ExpertCache {
    /// The c_t condition MLP's output.
    c: Tensor,
    /// The e_ℓ condition MLP's output.
    e: Tensor,
    /// Per expert block, the cross-attention keys and values of the trajectory tokens Ẑ_t
    /// (`None` in −Traj).
    kv: Vec<Option<(Tensor, Tensor)>>,
}

/// The whole FRAM policy (trainable parts; the frozen text encoder lives outside).
pub struct Fram {
    cfg: FramConfig,
    vision: VisionEncoder,
    state_mlp: Mlp,
    global_mlp: Mlp,
    decoders: Vec<TrajectoryDecoder>,
    locals: Vec<LocalFeatures>,
    traj_embed: Option<Mlp>,
    traj_tokens: Option<(Linear, Tensor)>,
    expert: ActionExpert,
    bc: Mlp,
    compute_dtype: DType,
    device: Device,
}

impl Fram {
    /// Build the model; parameters are created in (or loaded from) `vb`.
    pub fn new(cfg: &FramConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let v = cfg.views.len();
        let has_traj = cfg.variant.has_trajectory();
        let decoders = if has_traj {
            (0..v)
                .map(|i| TrajectoryDecoder::new(cfg, vb.pp(format!("traj.{i}"))))
                .collect::<Result<_>>()?
        } else {
            Vec::new()
        };
        let locals = if cfg.variant.has_local() {
            (0..v)
                .map(|i| LocalFeatures::new(cfg, vb.pp(format!("local.{i}"))))
                .collect::<Result<_>>()?
        } else {
            Vec::new()
        };
        let (traj_embed, traj_tokens) = if has_traj {
            let tv = vb.pp("traj_tokens");
            (
                Some(Mlp::new(
                    &[v * cfg.k * P, cfg.traj_embed_width, cfg.traj_embed_width],
                    vb.pp("traj_embed"),
                )?),
                Some((
                    linear(P, cfg.expert_width, tv.pp("proj"))?,
                    tv.get_with_hints(
                        (v * cfg.k, cfg.expert_width),
                        "pos",
                        Init::Randn {
                            mean: 0.0,
                            stdev: 0.02,
                        },
                    )?,
                )),
            )
        } else {
            (None, None)
        };
        Ok(Self {
            vision: VisionEncoder::new(cfg, vb.pp("vision"))?,
            state_mlp: Mlp::new(
                &[cfg.state_dim, cfg.state_width, cfg.state_width],
                vb.pp("state_mlp"),
            )?,
            global_mlp: Mlp::new(
                &[
                    v * cfg.d_v + cfg.state_width + cfg.text.hidden_size,
                    cfg.global_width,
                    cfg.global_width,
                ],
                vb.pp("global_mlp"),
            )?,
            decoders,
            locals,
            traj_embed,
            traj_tokens,
            expert: ActionExpert::new(cfg, vb.pp("expert"))?,
            bc: Mlp::new(
                &[
                    cfg.cond_dim(),
                    cfg.bc_width,
                    cfg.bc_width,
                    cfg.horizon * cfg.action_dim,
                ],
                vb.pp("bc"),
            )?,
            cfg: cfg.clone(),
            compute_dtype: DType::F32,
            device: vb.device().clone(),
        })
    }

    pub fn config(&self) -> &FramConfig {
        &self.cfg
    }

    /// The dtype activations are computed in: f32 (default), or bf16 for mixed precision (the
    /// paper's CUDA setting; f16 works the same way). Parameters stay f32 either way (master
    /// weights) and receive f32 gradients through the casts; losses and outputs are f32.
    ///
    /// bf16 needs CUDA: candle's CPU matmul has no bf16 kernel, so it is refused on the CPU
    /// (f16 runs there, which is how the tests exercise this path).
    pub fn with_compute_dtype(mut self, dtype: DType) -> Result<Self> {
        if !matches!(dtype, DType::F32 | DType::BF16 | DType::F16) {
            candle_core::bail!("compute dtype must be f32, bf16 or f16, got {dtype:?}");
        }
        if dtype == DType::BF16 && self.device.is_cpu() {
            candle_core::bail!(
                "bf16 compute needs a CUDA device (candle's CPU matmul has no bf16 kernel); use f32 on the CPU"
            );
        }
        self.compute_dtype = dtype;
        Ok(self)
    }

    pub fn compute_dtype(&self) -> DType {
        self.compute_dtype
    }

    /// The language-conditioned feature maps F_t^v of Eq. 1 for every view: `images`
    /// (B, V, 3, S, S) in [0, 1] and e_ℓ `text_emb` (B, text_dim) → (tokens (B·V, h·w, d_v) in
    /// the compute dtype, row-major over the h×w map, view-major within each sample; h; w).
    /// `train` as in [`Fram::encode`] (batch-norm statistics). [`Fram::encode`] starts with it.
    pub fn feature_maps(
        &self,
        images: &Tensor,
        text_emb: &Tensor,
        train: bool,
    ) -> Result<(Tensor, usize, usize)> {
        let (b, v, c, s1, s2) = images.dims5()?;
        let e = &text_emb.to_dtype(self.compute_dtype)?;
        let td = e.dim(1)?;
        let e_rep = e
            .unsqueeze(1)?
            .broadcast_as((b, v, td))?
            .reshape((b * v, td))?;
        let images = images
            .to_dtype(self.compute_dtype)?
            .reshape((b * v, c, s1, s2))?;
        self.vision.forward_t(&images, &e_rep, train)
    }

    /// f_local^v (Eq. 3) of view `view`: one view's feature map `f` (B, h·w, d_v), as
    /// [`Fram::feature_maps`] gives it, read at the normalised image coordinates `q` (B, K, 2)
    /// (the q̂ of the predicted trajectory in [`Fram::encode`]) → (B, d_v). Errors where the
    /// variant has no f_local or `view` is out of range.
    pub fn local_features(
        &self,
        view: usize,
        f: &Tensor,
        h: usize,
        w: usize,
        q: &Tensor,
    ) -> Result<Tensor> {
        let local = self.locals.get(view).ok_or_else(|| {
            candle_core::Error::Msg(format!(
                "local_features: no f_local module for view {view} ({:?})",
                self.cfg.variant
            ))
        })?;
        local.forward(f, h, w, q)
    }

    /// Encode an observation into the condition of the action expert.
    pub fn encode(&self, obs: &Observation, train: bool) -> Result<Condition> {
        let (b, v, _, _, _) = obs.images.dims5()?;
        // Mixed precision: the inputs enter in the compute dtype, every layer casts its f32
        // parameters to it at use, and the outputs leave as f32.
        let dt = self.compute_dtype;
        let e = &obs.text_emb.to_dtype(dt)?;
        let state = &obs.state.to_dtype(dt)?;
        let text_tokens = &obs.text_tokens.to_dtype(dt)?;
        let (f, h, w) = self.feature_maps(obs.images, obs.text_emb, train)?; // (B·V, hw, d)
        let d = self.cfg.d_v;
        let global = f.mean(1)?.reshape((b, v * d))?;
        let s = self.state_mlp.forward(state)?;
        let g = self
            .global_mlp
            .forward(&Tensor::cat(&[&global, &s, e], 1)?)?; // g_t
        let mut parts = vec![g];
        let (mut tokens, mut traj) = (None, None);
        if self.cfg.variant.has_trajectory() {
            let f_views = f.reshape((b, v, h * w, d))?;
            let pos = sincos_2d(h, w, d, f.device())?.to_dtype(dt)?;
            let mut z = Vec::with_capacity(v);
            for (i, dec) in self.decoders.iter().enumerate() {
                let fv = f_views.narrow(1, i, 1)?.squeeze(1)?;
                z.push(dec.forward(&fv, &pos, text_tokens, &s)?);
            }
            let z = Tensor::stack(&z, 1)?; // Ẑ_t (B, V, K, 9)
                                           // Stop-gradient: the action losses must not train the trajectory predictor.
            let z_sg = z.detach();
            let embed = self.traj_embed.as_ref().ok_or_else(missing)?;
            parts.push(embed.forward(&z_sg.reshape((b, ()))?)?);
            for i in 0..self.locals.len() {
                let fv = f_views.narrow(1, i, 1)?.squeeze(1)?;
                let q = z_sg
                    .narrow(1, i, 1)?
                    .squeeze(1)?
                    .narrow(2, 0, 2)?
                    .contiguous()?;
                parts.push(self.local_features(i, &fv, h, w, &q)?); // f_local^v
            }
            let (proj, pos_emb) = self.traj_tokens.as_ref().ok_or_else(missing)?;
            let k = self.cfg.k;
            let t = bcast::add(
                &proj.forward(&z_sg.reshape((b, v * k, P))?)?,
                &cast_like(pos_emb, &z_sg)?,
            )?;
            tokens = Some(t);
            traj = Some(z.to_dtype(DType::F32)?);
        }
        let c_t = Tensor::cat(&parts, 1)?;
        Ok(Condition {
            c: c_t,
            e: e.clone(),
            tokens,
            traj,
        })
    }

    /// v_θ(A_τ, τ, c_t, e_ℓ, Ẑ_t).
    /// A_τ and the result are f32 (or whatever `a_tau` is); the expert runs in the compute
    /// dtype, τ's embedding is computed in τ's dtype (bf16 would alias its 4e-3 period).
    pub fn velocity(&self, cond: &Condition, a_tau: &Tensor, tau: &Tensor) -> Result<Tensor> {
        self.velocity_cached(&self.prepare_expert(cond)?, a_tau, tau)
    }

    /// What [`Fram::velocity`] computes from the condition alone, to reuse across the flow
    /// steps of one chunk with [`Fram::velocity_cached`].
    pub fn prepare_expert(&self, cond: &Condition) -> Result<ExpertCache> {
        self.expert.prepare(cond)
    }

    /// [`Fram::velocity`] from a [`Fram::prepare_expert`] cache: the same values.
    pub fn velocity_cached(
        &self,
        cache: &ExpertCache,
        a_tau: &Tensor,
        tau: &Tensor,
    ) -> Result<Tensor> {
        self.expert
            .forward(&a_tau.to_dtype(cache.c.dtype())?, tau, cache)?
            .to_dtype(a_tau.dtype())
    }

    /// BC head prediction of the chunk (B, H, d_a), f32.
    pub fn bc(&self, cond: &Condition) -> Result<Tensor> {
        let b = cond.c.dim(0)?;
        self.bc
            .forward(&cond.c)?
            .reshape((b, self.cfg.horizon, self.cfg.action_dim))?
            .to_dtype(DType::F32)
    }

    /// The total loss L = L_FM + L_BC + λ_KP L_KP + λ_ORI L_ORI (Eq. 5) with its terms.
    pub fn loss(
        &self,
        obs: &Observation,
        tg: &Targets,
        flow: &FlowNoise,
        w: &LossWeights,
        train: bool,
    ) -> Result<Losses> {
        let (noise, tau) = (flow.a0, flow.tau);
        let cond = self.encode(obs, train)?;
        let (a_tau, target) = flow_interpolation(noise, tg.actions, tau)?;
        let v = self.velocity(&cond, &a_tau, tau)?;
        let fm = masked_mse(&v, &target, tg.action_mask)?;
        let bc = masked_mse(&self.bc(&cond)?, tg.actions, tg.action_mask)?;
        let zero = Tensor::zeros((), DType::F32, noise.device())?;
        let (kp, ori) = match &cond.traj {
            Some(z) => trajectory_losses(z, tg.traj, tg.traj_valid, self.cfg.smooth_l1_beta)?,
            None => (zero.clone(), zero),
        };
        let total = (((&fm + &bc)? + (&kp * w.kp)?)? + (&ori * w.ori)?)?;
        Ok(Losses {
            total,
            fm,
            bc,
            kp,
            ori,
        })
    }

    /// Sample an action chunk by fixed-step Euler integration of the velocity field from `noise`
    /// A_0 (B, H, d_a); returns the chunk and the condition (with the predicted trajectory).
    pub fn sample(&self, obs: &Observation, noise: &Tensor) -> Result<(Tensor, Condition)> {
        let cond = self.encode(obs, false)?;
        let b = noise.dim(0)?;
        let cache = self.prepare_expert(&cond)?;
        let a = euler_integrate(noise, self.cfg.flow_steps, |a, tau| {
            let tau = Tensor::full(tau as f32, b, noise.device())?;
            self.velocity_cached(&cache, a, &tau)
        })?;
        Ok((a, cond))
    }
}

/// Fixed-step Euler integration of the flow ODE dA/dτ = v(A_τ, τ) (paper §III-D, "Inference")
/// from τ = 0 (`a0` = A_0, the noise) to τ = 1 (the chunk A_1) in `steps` equal steps of
/// Δτ = 1/steps: A ← A + Δτ·v(A, τ_i) with τ_i = i·Δτ, i = 0, …, steps − 1 (the start of each
/// step, so τ = 1 itself is never evaluated). [`Fram::sample`] calls it with the model's velocity
/// field; `v` may be any field, e.g. a closed-form one in tests.
pub fn euler_integrate(
    a0: &Tensor,
    steps: usize,
    mut v: impl FnMut(&Tensor, f64) -> Result<Tensor>,
) -> Result<Tensor> {
    if steps == 0 {
        candle_core::bail!("euler_integrate: at least one step");
    }
    let dt = 1.0 / steps as f64;
    let mut a = a0.clone();
    for i in 0..steps {
        a = (&a + (v(&a, i as f64 * dt)? * dt)?)?;
    }
    Ok(a)
}

fn missing() -> candle_core::Error {
    candle_core::Error::Msg("internal: trajectory module missing".into())
}

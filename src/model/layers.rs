//! Backward-capable building blocks: layer norm, softmax, linear/MLP, multi-head attention, a
//! pre-LN Transformer decoder layer and fixed sinusoidal embeddings.
//!
//! Several of candle's fused kernels (`candle_nn::LayerNorm`/`ops::layer_norm` on contiguous
//! input, `ops::rms_norm`, `ops::softmax_last_dim`, `ops::sdpa`) have no backward pass and
//! silently drop gradients. So on the CPU in f32 layer norm and softmax are this crate's own
//! fused ops with a closed-form backward ([`super::rowwise`]) and biases are added by
//! [`super::bcast`]; elsewhere (CUDA, half precision) they are composed from primitive tensor
//! ops whose backward candle implements (`broadcast_*`, `mean_keepdim`, `sum_keepdim`, `sqr`,
//! `sqrt`, `exp`, `matmul`, `gelu_erf`). The tests check the gradients numerically.
//!
//! Parameter names follow PyTorch (`weight`, `bias`), so a `VarMap` saved as safetensors has
//! the same keys as the equivalent `torch.nn` modules:
//!
//! * [`LayerNorm`]: `weight` (ones), `bias` (zeros), both `(dim,)`.
//! * [`linear`]: `weight` `(out, in)`, `bias` `(out,)`, both `U(−1/√in, 1/√in)` (PyTorch's
//!   default `nn.Linear` initialisation).
//! * [`Mlp`]: `layers.{i}.weight`, `layers.{i}.bias`.
//! * [`MultiHeadAttention`]: `q_proj`, `k_proj`, `v_proj`, `out_proj` (each a [`linear`]).
//! * [`DecoderLayer`]: `norm1`, `self_attn` (only with self-attention), `norm2`, `cross_attn`,
//!   `norm3`, `ffn.0`, `ffn.1`; e.g. `cross_attn.q_proj.weight`, `ffn.0.bias`.
//!
//! GELU is the exact (erf) form, as PyTorch's default `nn.GELU()`.

use candle_core::{bail, DType, Device, Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};

/// `param` in the dtype of the activations it meets (mixed precision: f32 master weights, bf16
/// compute). A no-op when the dtypes already agree; the cast is differentiable, so gradients
/// reach the f32 variable in f32.
pub fn cast_like(param: &Tensor, x: &Tensor) -> Result<Tensor> {
    param.to_dtype(x.dtype())
}

/// Upcasts half-precision inputs to f32 for numerically sensitive reductions.
fn to_compute(x: &Tensor) -> Result<Tensor> {
    match x.dtype() {
        DType::F16 | DType::BF16 => x.to_dtype(DType::F32),
        _ => Ok(x.clone()),
    }
}

/// Layer normalisation over the last dimension with learned affine parameters,
/// `y = (x − mean) / sqrt(var + eps) · weight + bias` (biased variance, as PyTorch).
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    /// Parameters `weight` (initialised to 1) and `bias` (0), both `(dim,)`.
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", Init::Const(1.0))?;
        let bias = vb.get_with_hints(dim, "bias", Init::Const(0.0))?;
        Ok(Self { weight, bias, eps })
    }

    /// CPU f32: one fused op ([`super::rowwise::layer_norm`]); otherwise
    /// [`layer_norm_composed`].
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if super::rowwise::is_supported(&[x, &self.weight, &self.bias]) {
            return super::rowwise::layer_norm(x, &self.weight, &self.bias, self.eps);
        }
        layer_norm_composed(x, &self.weight, &self.bias, self.eps)
    }
}

/// Layer norm from candle's primitive ops (half precision computed in f32 and cast back): the
/// path for CUDA and bf16/f16, and the reference of the fused CPU op's tests.
pub(crate) fn layer_norm_composed(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    eps: f64,
) -> Result<Tensor> {
    let dtype = x.dtype();
    let x = to_compute(x)?;
    let mean = x.mean_keepdim(D::Minus1)?;
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
    let y = xc.broadcast_div(&(var + eps)?.sqrt()?)?.to_dtype(dtype)?;
    let y = super::bcast::mul(&y, &cast_like(weight, &y)?)?;
    super::bcast::add(&y, &cast_like(bias, &y)?)
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        LayerNorm::forward(self, x)
    }
}

/// Softmax over the last dimension: subtract the (detached) row maximum, exponentiate,
/// divide by the row sum. Half-precision inputs are computed in f32 and cast back.
/// CPU f32: one fused op ([`super::rowwise::softmax_last_dim`]).
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if super::rowwise::is_supported(&[x]) {
        return super::rowwise::softmax_last_dim(x);
    }
    softmax_composed(x)
}

/// Softmax from candle's primitive ops (the CUDA / half-precision path and the tests' reference).
pub(crate) fn softmax_composed(x: &Tensor) -> Result<Tensor> {
    let dtype = x.dtype();
    let x = to_compute(x)?;
    let max = x.max_keepdim(D::Minus1)?.detach();
    let e = x.broadcast_sub(&max)?.exp()?;
    let s = e.sum_keepdim(D::Minus1)?;
    e.broadcast_div(&s)?.to_dtype(dtype)
}

/// `y = x Wᵀ + b` (candle_nn's `Linear` semantics) with the parameters cast to the input's dtype
/// at use, so one f32 model runs in f32 or in bf16 (see [`cast_like`]).
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self { weight, bias }
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // The bias is added by `bcast::add`, whose backward sums over the tokens fast.
        // Few rows (a batch-1 chunk's tokens, c_t): the dot-product kernel of `skinny`.
        let w = cast_like(&self.weight, x)?;
        let y = if super::skinny::applies(x, &w) {
            super::skinny::matmul_t(x, &w)?
        } else {
            candle_nn::Linear::new(w, None).forward(x)?
        };
        match &self.bias {
            Some(b) => super::bcast::add(&y, &cast_like(b, &y)?),
            None => Ok(y),
        }
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Linear::forward(self, x)
    }
}

/// A linear layer `y = x Wᵀ + b` with parameters `weight` `(out_dim, in_dim)` and `bias`
/// `(out_dim,)`, both initialised `U(−1/√in_dim, 1/√in_dim)` like PyTorch's `nn.Linear`.
pub fn linear(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    let bound = 1.0 / (in_dim.max(1) as f64).sqrt();
    let init = Init::Uniform {
        lo: -bound,
        up: bound,
    };
    let weight = vb.get_with_hints((out_dim, in_dim), "weight", init)?;
    let bias = vb.get_with_hints(out_dim, "bias", init)?;
    Ok(Linear::new(weight, Some(bias)))
}

/// [`linear`] without the bias.
pub fn linear_no_bias(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    let bound = 1.0 / (in_dim.max(1) as f64).sqrt();
    let init = Init::Uniform {
        lo: -bound,
        up: bound,
    };
    Ok(Linear::new(
        vb.get_with_hints((out_dim, in_dim), "weight", init)?,
        None,
    ))
}

/// A stack of [`linear`] layers `layers.{i}` (`dims[i] → dims[i+1]`) with exact (erf) GELU
/// between consecutive layers and no activation after the last one.
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    /// `dims = [in, hidden…, out]`; needs at least two entries.
    pub fn new(dims: &[usize], vb: VarBuilder) -> Result<Self> {
        if dims.len() < 2 {
            bail!("Mlp needs at least [in, out] dims, got {dims:?}");
        }
        let vb = vb.pp("layers");
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, w)| linear(w[0], w[1], vb.pp(i)))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { layers })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut x = x.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            if i > 0 {
                x = x.gelu_erf()?;
            }
            x = layer.forward(&x)?;
        }
        Ok(x)
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Mlp::forward(self, x)
    }
}

/// Multi-head scaled dot-product attention with separate query/key/value/output projections
/// (`q_proj: dim→dim`, `k_proj, v_proj: kv_dim→dim`, `out_proj: dim→dim`).
///
/// `k_proj` has no bias: a key bias adds the same constant to all scores of a query, which the
/// softmax ignores, so it could never receive a gradient (as in Whisper's attention).
#[derive(Debug, Clone)]
pub struct MultiHeadAttention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    out_proj: Linear,
    heads: Heads,
}

/// The head layout of a multi-head attention: `count` heads of `dim` values (shared with
/// [`super::siglip_text`]'s attention).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Heads {
    pub(crate) count: usize,
    pub(crate) dim: usize,
}

impl Heads {
    /// `t` `(B, L, count·dim)` as `(B, count, L, dim)`, contiguous.
    pub(crate) fn split(&self, t: Tensor, b: usize, l: usize) -> Result<Tensor> {
        t.reshape((b, l, self.count, self.dim))?
            .transpose(1, 2)?
            .contiguous()
    }
}

impl MultiHeadAttention {
    /// `dim` must be divisible by `heads`.
    pub fn new(dim: usize, heads: usize, kv_dim: usize, vb: VarBuilder) -> Result<Self> {
        if heads == 0 || dim % heads != 0 {
            bail!("MultiHeadAttention: dim {dim} not divisible by heads {heads}");
        }
        Ok(Self {
            q_proj: linear(dim, dim, vb.pp("q_proj"))?,
            k_proj: linear_no_bias(kv_dim, dim, vb.pp("k_proj"))?,
            v_proj: linear(kv_dim, dim, vb.pp("v_proj"))?,
            out_proj: linear(dim, dim, vb.pp("out_proj"))?,
            heads: Heads {
                count: heads,
                dim: dim / heads,
            },
        })
    }

    /// * `q`: `(B, Lq, dim)` queries; `kv`: `(B, Lk, kv_dim)` keys/values.
    /// * `key_mask`: optional `(B, Lk)` float mask, 1 = attend, 0 = ignore. Ignored keys get a
    ///   −1e9 score bias, so their attention weight is exactly 0 in f32 (if every key of a
    ///   row is masked the row attends uniformly rather than producing NaN).
    /// * returns `(B, Lq, dim)`.
    pub fn forward(&self, q: &Tensor, kv: &Tensor, key_mask: Option<&Tensor>) -> Result<Tensor> {
        let (kh, vh) = self.key_values(kv)?;
        self.forward_kv(q, &kh, &vh, key_mask)
    }

    /// The projected keys and values of `kv` (B, Lk, kv_dim), each `(B, H, Lk, hd)`: what
    /// [`MultiHeadAttention::forward_kv`] takes, to reuse across queries on the same memory.
    pub fn key_values(&self, kv: &Tensor) -> Result<(Tensor, Tensor)> {
        let (b, lk, _) = kv.dims3()?;
        let kh = self.heads.split(self.k_proj.forward(kv)?, b, lk)?;
        let vh = self.heads.split(self.v_proj.forward(kv)?, b, lk)?;
        Ok((kh, vh))
    }

    /// [`MultiHeadAttention::forward`] with the keys and values already projected by
    /// [`MultiHeadAttention::key_values`].
    pub fn forward_kv(
        &self,
        q: &Tensor,
        kh: &Tensor,
        vh: &Tensor,
        key_mask: Option<&Tensor>,
    ) -> Result<Tensor> {
        let (b, lq, _) = q.dims3()?;
        let (bk, _, lk, _) = kh.dims4()?;
        if bk != b {
            bail!("MultiHeadAttention: batch mismatch q {b} vs kv {bk}");
        }
        let (h, hd) = (self.heads.count, self.heads.dim);
        let scale = 1.0 / (hd as f64).sqrt();
        let qh = (self.heads.split(self.q_proj.forward(q)?, b, lq)? * scale)?; // (B, H, Lq, hd)
        let mut scores = qh.matmul(&kh.t()?)?; // (B, H, Lq, Lk)
        if let Some(mask) = key_mask {
            let (mb, ml) = mask.dims2()?;
            if (mb, ml) != (b, lk) {
                bail!(
                    "MultiHeadAttention: key_mask must be (B={b}, Lk={lk}), got {:?}",
                    mask.shape()
                );
            }
            let bias = ((mask.to_dtype(scores.dtype())? - 1.0)? * 1e9)?.reshape((b, 1, 1, lk))?;
            scores = scores.broadcast_add(&bias)?;
        }
        let attn = softmax_last_dim(&scores)?;
        let out = attn
            .matmul(vh)? // (B, H, Lq, hd)
            .transpose(1, 2)?
            .reshape((b, lq, h * hd))?;
        self.out_proj.forward(&out)
    }
}

/// Pre-LN Transformer decoder layer:
/// `x += SA(LN1(x))` (optional), `x += CA(LN2(x), memory)`, `x += FFN(LN3(x))`,
/// with `FFN = Linear(dim, ffn_dim) → GELU(erf) → Linear(ffn_dim, dim)`, layer-norm eps 1e-5.
///
/// Parameter prefixes: `norm1`, `self_attn` (present only when `self_attention`), `norm2`,
/// `cross_attn`, `norm3`, `ffn.0`, `ffn.1`. The memory has width `dim`.
#[derive(Debug, Clone)]
pub struct DecoderLayer {
    self_attn: Option<(LayerNorm, MultiHeadAttention)>,
    norm2: LayerNorm,
    cross_attn: MultiHeadAttention,
    norm3: LayerNorm,
    ffn0: Linear,
    ffn1: Linear,
}

impl DecoderLayer {
    pub fn new(
        dim: usize,
        heads: usize,
        ffn_dim: usize,
        self_attention: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        const EPS: f64 = 1e-5;
        let self_attn = if self_attention {
            Some((
                LayerNorm::new(dim, EPS, vb.pp("norm1"))?,
                MultiHeadAttention::new(dim, heads, dim, vb.pp("self_attn"))?,
            ))
        } else {
            None
        };
        Ok(Self {
            self_attn,
            norm2: LayerNorm::new(dim, EPS, vb.pp("norm2"))?,
            cross_attn: MultiHeadAttention::new(dim, heads, dim, vb.pp("cross_attn"))?,
            norm3: LayerNorm::new(dim, EPS, vb.pp("norm3"))?,
            ffn0: linear(dim, ffn_dim, vb.pp("ffn").pp(0))?,
            ffn1: linear(ffn_dim, dim, vb.pp("ffn").pp(1))?,
        })
    }

    /// * `x`: `(B, L, dim)`; `memory`: `(B, M, dim)`;
    /// * `memory_mask`: optional `(B, M)` float mask (1 = attend, 0 = ignore);
    /// * returns `(B, L, dim)`.
    pub fn forward(
        &self,
        x: &Tensor,
        memory: &Tensor,
        memory_mask: Option<&Tensor>,
    ) -> Result<Tensor> {
        let mut x = x.clone();
        if let Some((norm1, sa)) = &self.self_attn {
            let h = norm1.forward(&x)?;
            x = (&x + sa.forward(&h, &h, None)?)?;
        }
        let h = self.norm2.forward(&x)?;
        x = (&x + self.cross_attn.forward(&h, memory, memory_mask)?)?;
        let h = self.norm3.forward(&x)?;
        let h = self.ffn1.forward(&self.ffn0.forward(&h)?.gelu_erf()?)?;
        &x + h
    }
}

/// Fixed 2-D sine-cosine position embedding (MAE / ViT style), `(h·w, dim)` f32.
///
/// Row `y·w + x` (row-major over `(y, x)`, matching a `(B, C, H, W)` map flattened to
/// `(B, H·W, C)`) is `[e(y), e(x)]`, the first `dim/2` channels encoding the row `y` and the
/// last `dim/2` the column `x`, where for `D = dim/2`
/// `e(p) = [sin(p·ω_0), …, sin(p·ω_{D/2−1}), cos(p·ω_0), …, cos(p·ω_{D/2−1})]`,
/// `ω_i = 10000^(−i/(D/2))`, and `p` is the integer cell index. `dim` must be divisible by 4.
pub fn sincos_2d(h: usize, w: usize, dim: usize, device: &Device) -> Result<Tensor> {
    if dim == 0 || dim % 4 != 0 {
        bail!("sincos_2d: dim {dim} must be a positive multiple of 4");
    }
    let quarter = dim / 4;
    let omega: Vec<f64> = (0..quarter)
        .map(|i| 10000f64.powf(-(i as f64) / quarter as f64))
        .collect();
    let mut data = Vec::with_capacity(h * w * dim);
    for y in 0..h {
        for x in 0..w {
            for p in [y as f64, x as f64] {
                data.extend(omega.iter().map(|o| (p * o).sin() as f32));
                data.extend(omega.iter().map(|o| (p * o).cos() as f32));
            }
        }
    }
    Tensor::from_vec(data, (h * w, dim), device)
}

/// Sinusoidal embedding of a flow-matching time `tau ∈ [0, 1]`, `(B,)` → `(B, dim)`.
///
/// π0-style periods spanning `[4e-3, 4]` (suited to τ in the unit interval):
/// with `half = dim/2` and `f_i = i / (half − 1)`, `period_i = 4e-3 · 1000^{f_i}` and the
/// output is `[sin(2π τ / period_i)…, cos(2π τ / period_i)…]`. `dim` must be even. The result
/// has the dtype of `tau` and lives on `device`.
pub fn timestep_embedding(tau: &Tensor, dim: usize, device: &Device) -> Result<Tensor> {
    if dim == 0 || dim % 2 != 0 {
        bail!("timestep_embedding: dim {dim} must be a positive even number");
    }
    let b = tau.dims1()?;
    let half = dim / 2;
    const MIN_PERIOD: f64 = 4e-3;
    const MAX_PERIOD: f64 = 4.0;
    let freqs: Vec<f32> = (0..half)
        .map(|i| {
            let f = if half > 1 {
                i as f64 / (half - 1) as f64
            } else {
                0.0
            };
            let period = MIN_PERIOD * (MAX_PERIOD / MIN_PERIOD).powf(f);
            (2.0 * std::f64::consts::PI / period) as f32
        })
        .collect();
    let freqs = Tensor::from_vec(freqs, (1, half), device)?.to_dtype(tau.dtype())?;
    let args = tau
        .to_device(device)?
        .reshape((b, 1))?
        .broadcast_mul(&freqs)?; // (B, half)
    Tensor::cat(&[args.sin()?, args.cos()?], 1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{check_gradient, max_abs, max_abs_diff, values};
    use crate::util::rng::SplitMix64;
    use candle_nn::VarMap;

    /// `n` uniform values in `[lo, hi)` from the crate RNG seeded with `seed`.
    fn uniforms(seed: u64, n: usize, lo: f64, hi: f64) -> Vec<f64> {
        SplitMix64::new(seed).uniforms(n, lo, hi)
    }

    fn set_var(vm: &VarMap, name: &str, t: &Tensor) {
        let data = vm.data().lock().unwrap();
        data.get(name)
            .unwrap_or_else(|| panic!("no var {name}"))
            .set(t)
            .unwrap();
    }

    /// Central finite differences (f64, eps 1e-6, tolerance 1e-5) of `loss` at every element
    /// of `x` against `analytic`, not all of them zero.
    #[track_caller]
    fn check_fd(name: &str, x: &Tensor, analytic: &Tensor, loss: impl Fn(&Tensor) -> f64) {
        let numeric = check_gradient(name, x, analytic, 0..x.elem_count(), 1e-6, 1e-5, loss);
        assert!(
            numeric.iter().any(|v| v.abs() > 1e-4),
            "{name}: all gradients zero"
        );
    }

    #[test]
    fn layer_norm_value_and_gradients() {
        let dev = Device::Cpu;
        let (rows, dim) = (3usize, 5usize);
        let xv = uniforms(1, rows * dim, -2.0, 2.0);
        let wv = uniforms(2, dim, 0.5, 1.5);
        let bv = uniforms(3, dim, -0.5, 0.5);
        let rv = uniforms(4, rows * dim, -1.0, 1.0);
        let eps = 1e-5;
        let vm = VarMap::new();
        let ln = LayerNorm::new(dim, eps, VarBuilder::from_varmap(&vm, DType::F64, &dev)).unwrap();
        set_var(&vm, "weight", &Tensor::new(wv.as_slice(), &dev).unwrap());
        set_var(&vm, "bias", &Tensor::new(bv.as_slice(), &dev).unwrap());

        // Value against a manual computation.
        let manual = |xv: &[f64], wv: &[f64], bv: &[f64]| -> Vec<f64> {
            let mut out = Vec::new();
            for r in 0..rows {
                let row = &xv[r * dim..(r + 1) * dim];
                let mean = row.iter().sum::<f64>() / dim as f64;
                let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / dim as f64;
                for j in 0..dim {
                    out.push((row[j] - mean) / (var + eps).sqrt() * wv[j] + bv[j]);
                }
            }
            out
        };
        let x = candle_core::Var::from_tensor(
            &Tensor::from_vec(xv.clone(), (rows, dim), &dev).unwrap(),
        )
        .unwrap();
        let y = ln.forward(x.as_tensor()).unwrap();
        let got: Vec<f64> = y.flatten_all().unwrap().to_vec1().unwrap();
        for (g, w) in got.iter().zip(manual(&xv, &wv, &bv)) {
            assert!((g - w).abs() < 1e-10, "{g} vs {w}");
        }

        // Gradients of L = Σ y ⊙ R against finite differences of the manual computation.
        let r = Tensor::from_vec(rv.clone(), (rows, dim), &dev).unwrap();
        let grads = (y * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let get = |t: &Tensor| grads.get(t).expect("missing gradient");
        let loss = |xv: &[f64], wv: &[f64], bv: &[f64]| -> f64 {
            manual(xv, wv, bv)
                .iter()
                .zip(rv.iter())
                .map(|(a, b)| a * b)
                .sum()
        };
        let data = vm.data().lock().unwrap();
        let w_t = data["weight"].as_tensor().clone();
        let b_t = data["bias"].as_tensor().clone();
        drop(data);
        check_fd("dx", &x, get(&x), |p| loss(&values(p), &wv, &bv));
        check_fd("dweight", &w_t, get(&w_t), |p| loss(&xv, &values(p), &bv));
        check_fd("dbias", &b_t, get(&b_t), |p| loss(&xv, &wv, &values(p)));
    }

    #[test]
    fn softmax_matches_candle_and_has_gradients() {
        let dev = Device::Cpu;
        let xv = uniforms(5, 2 * 3 * 7, -4.0, 4.0);
        let x32 = Tensor::from_vec(xv.clone(), (2, 3, 7), &dev)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap();
        let ours = softmax_last_dim(&x32).unwrap();
        let reference = candle_nn::ops::softmax_last_dim(&x32).unwrap();
        assert!(max_abs_diff(&ours, &reference) < 1e-6);

        // Gradient against finite differences (f64).
        let rv = uniforms(6, 2 * 3 * 7, -1.0, 1.0);
        let r = Tensor::from_vec(rv, (2, 3, 7), &dev).unwrap();
        let loss = |t: &Tensor| -> f64 {
            (softmax_last_dim(t).unwrap() * &r)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        let x =
            candle_core::Var::from_tensor(&Tensor::from_vec(xv, (2, 3, 7), &dev).unwrap()).unwrap();
        let g = (softmax_last_dim(x.as_tensor()).unwrap() * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let gx = g.get(&x).expect("softmax dropped the gradient");
        check_fd("dsoftmax", &x, gx, loss);
    }

    #[test]
    fn mlp_shapes_names_and_gelu_gradient() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let mlp = Mlp::new(&[4, 6, 3], VarBuilder::from_varmap(&vm, DType::F64, &dev)).unwrap();
        let mut names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
        names.sort();
        assert_eq!(
            names,
            [
                "layers.0.bias",
                "layers.0.weight",
                "layers.1.bias",
                "layers.1.weight"
            ]
        );
        let xv = uniforms(8, 2 * 4, -2.0, 2.0);
        let x =
            candle_core::Var::from_tensor(&Tensor::from_vec(xv, (2, 4), &dev).unwrap()).unwrap();
        let y = mlp.forward(x.as_tensor()).unwrap();
        assert_eq!(y.dims(), &[2, 3]);
        let g = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let loss = |t: &Tensor| -> f64 {
            mlp.forward(t)
                .unwrap()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        check_fd("dmlp", &x, g.get(&x).unwrap(), loss);
    }

    #[test]
    fn attention_ignores_masked_keys() {
        let dev = Device::Cpu;
        let (b, lq, lk, dim, kv_dim, heads) = (2, 3, 5, 8, 6, 2);
        let vm = VarMap::new();
        let mha = MultiHeadAttention::new(
            dim,
            heads,
            kv_dim,
            VarBuilder::from_varmap(&vm, DType::F32, &dev),
        )
        .unwrap();
        let q = Tensor::randn(0f32, 1.0, (b, lq, dim), &dev).unwrap();
        let kv = Tensor::randn(0f32, 1.0, (b, lk, kv_dim), &dev).unwrap();
        // Batch 0 ignores keys 1 and 4, batch 1 ignores key 0.
        let mask = Tensor::new(&[[1f32, 0., 1., 1., 0.], [0., 1., 1., 1., 1.]], &dev).unwrap();
        let out = mha.forward(&q, &kv, Some(&mask)).unwrap();
        assert_eq!(out.dims(), &[b, lq, dim]);
        // Replace the masked keys/values with large different values.
        let m3 = mask
            .unsqueeze(2)
            .unwrap()
            .broadcast_as((b, lk, kv_dim))
            .unwrap();
        let noise = (Tensor::randn(0f32, 1.0, (b, lk, kv_dim), &dev).unwrap() * 100.0).unwrap();
        let kv2 = m3.ne(0f32).unwrap().where_cond(&kv, &noise).unwrap();
        assert!(max_abs_diff(&kv, &kv2) > 1.0);
        let out2 = mha.forward(&q, &kv2, Some(&mask)).unwrap();
        assert!(max_abs_diff(&out, &out2) < 1e-6, "masked keys leaked");
        // Without the mask the same change does matter.
        let a = mha.forward(&q, &kv, None).unwrap();
        let a2 = mha.forward(&q, &kv2, None).unwrap();
        assert!(max_abs_diff(&a, &a2) > 1e-3);
        // An all-ones mask equals no mask.
        let ones = Tensor::ones((b, lk), DType::F32, &dev).unwrap();
        let a3 = mha.forward(&q, &kv, Some(&ones)).unwrap();
        assert!(max_abs_diff(&a, &a3) < 1e-6);
    }

    #[test]
    fn decoder_layer_all_parameters_get_gradients() {
        let dev = Device::Cpu;
        let (b, l, m, dim, heads, ffn) = (2, 4, 6, 16, 4, 32);
        for self_attention in [true, false] {
            let vm = VarMap::new();
            let layer = DecoderLayer::new(
                dim,
                heads,
                ffn,
                self_attention,
                VarBuilder::from_varmap(&vm, DType::F32, &dev),
            )
            .unwrap();
            let x = Tensor::randn(0f32, 1.0, (b, l, dim), &dev).unwrap();
            let mem = Tensor::randn(0f32, 1.0, (b, m, dim), &dev).unwrap();
            let mask = Tensor::new(
                &[[1f32, 1., 1., 0., 1., 1.], [1., 1., 1., 1., 1., 0.]],
                &dev,
            )
            .unwrap();
            let y = layer.forward(&x, &mem, Some(&mask)).unwrap();
            assert_eq!(y.dims(), &[b, l, dim]);
            let grads = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
            let data = vm.data().lock().unwrap();
            let mut names: Vec<&String> = data.keys().collect();
            names.sort();
            for p in [
                "norm2.weight",
                "norm2.bias",
                "cross_attn.q_proj.weight",
                "cross_attn.out_proj.bias",
                "norm3.weight",
                "ffn.0.weight",
                "ffn.0.bias",
                "ffn.1.weight",
                "ffn.1.bias",
            ] {
                assert!(data.contains_key(p), "missing {p}");
            }
            assert_eq!(
                names.iter().any(|n| n.starts_with("self_attn.")),
                self_attention
            );
            assert_eq!(
                names.iter().any(|n| n.starts_with("norm1.")),
                self_attention
            );
            // No k_proj bias: 12 tensors per attention + 2 FFN layers + LayerNorms.
            assert_eq!(data.len(), if self_attention { 24 } else { 15 });
            for name in names {
                let var = &data[name];
                let g = grads
                    .get(var.as_tensor())
                    .unwrap_or_else(|| panic!("{name}: no gradient"));
                let gmax = max_abs(g);
                assert!(gmax.is_finite(), "{name}: non-finite gradient");
                assert!(gmax > 1e-6, "{name}: zero gradient");
            }
        }
    }

    #[test]
    fn sincos_2d_shape_values_and_distinct_positions() {
        let dev = Device::Cpu;
        let (h, w, dim) = (3, 4, 16);
        let pe = sincos_2d(h, w, dim, &dev).unwrap();
        assert_eq!(pe.dims(), &[h * w, dim]);
        let rows: Vec<Vec<f32>> = pe.to_vec2().unwrap();
        // Position (y=0, x=0): sin 0 = 0 and cos 0 = 1 in both halves.
        assert_eq!(&rows[0][0..4], &[0.0; 4]);
        assert_eq!(&rows[0][4..8], &[1.0; 4]);
        // Row-major: row 1 is (y=0, x=1): the y half equals row 0, the x half does not.
        assert_eq!(&rows[1][..8], &rows[0][..8]);
        assert!((rows[1][8] - 1f32.sin()).abs() < 1e-6);
        // Row w is (y=1, x=0): the x half equals row 0.
        assert_eq!(&rows[w][8..], &rows[0][8..]);
        assert!((rows[w][0] - 1f32.sin()).abs() < 1e-6);
        for i in 0..rows.len() {
            for j in 0..i {
                let d: f32 = rows[i]
                    .iter()
                    .zip(&rows[j])
                    .map(|(a, b)| (a - b).abs())
                    .sum();
                assert!(d > 1e-3, "positions {i} and {j} coincide");
            }
        }
        assert!(sincos_2d(2, 2, 6, &dev).is_err());
    }

    #[test]
    fn timestep_embedding_shape_and_values() {
        let dev = Device::Cpu;
        let tau = Tensor::new(&[0f32, 0.25, 1.0], &dev).unwrap();
        let e = timestep_embedding(&tau, 8, &dev).unwrap();
        assert_eq!(e.dims(), &[3, 8]);
        let rows: Vec<Vec<f32>> = e.to_vec2().unwrap();
        assert_eq!(&rows[0][..4], &[0.0; 4]);
        assert_eq!(&rows[0][4..], &[1.0; 4]);
        // Lowest frequency: period 4 → sin(2π·0.25/4).
        let want = (2.0 * std::f64::consts::PI * 0.25 / 4.0).sin() as f32;
        assert!((rows[1][3] - want).abs() < 1e-5);
        assert!((rows[1][0] - rows[2][0]).abs() > 1e-3 || (rows[1][1] - rows[2][1]).abs() > 1e-3);
    }
}

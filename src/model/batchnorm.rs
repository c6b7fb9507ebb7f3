//! Fused train-mode batch normalisation (CPU f32) as candle custom ops.
//!
//! This module owns [`batch_norm_train`] (and [`batch_norm_train_relu`]), the train-mode
//! forward of [`crate::model::resnet::BatchNorm2d`] for NCHW f32 tensors on the CPU:
//! `y = γ · (x − μ) / √(σ² + ε) + β` with the batch mean `μ` and the biased variance `σ²` of
//! each channel over `(B, H, W)`.
//!
//! * Statistics: one custom op ([`BatchStats`], no backward) computes `μ` and `σ²` per channel,
//!   two-pass (mean, then the mean squared deviation), with f32 partial sums over each
//!   `H·W` plane accumulated in f64. They are returned to the caller, which updates the running
//!   statistics exactly as the primitive path does (momentum, unbiased variance
//!   `σ²·n/(n − 1)`, `n = B·H·W`).
//! * Forward ([`BnTrainF32`], a [`CustomOp3`] over `(x, γ, β)`): one pass,
//!   `y = x · γ/σ + (β − μ · γ/σ)`, with `μ` and `1/σ` held by the op.
//! * Backward: the closed form `dx = γ/σ · (dy − mean(dy) − x̂ · mean(dy · x̂))`,
//!   `dγ = Σ dy · x̂`, `dβ = Σ dy` per channel (`x̂ = (x − μ)/σ`), by one more custom op
//!   ([`BnTrainBwd`]): one pass for the two sums, one for `dx`. A gradient that nothing needs
//!   (`x` of an untracked input, a frozen `γ` or `β`) is not computed. The gradients are
//!   returned detached (no second-order gradients through this op).
//!
//! * With a ReLU ([`batch_norm_train_relu`], the ResNet's `relu(bn(·))`): the forward clamps in
//!   the same pass, and the backward masks `dy` by `y > 0` inside both of its passes (it reads
//!   the forward's output for that), so the pair is one graph node and one pass each way.
//! * With a residual and a ReLU ([`batch_norm_train_add_relu`], a basic block's
//!   `relu(bn2(·) + identity)`): one op over `(x, [γ; β], skip)`; its backward masks `dy` once,
//!   which is also the residual's gradient. Three graph nodes (and their gradient
//!   accumulations in candle's backprop, a zeros tensor and an add each) become one.
//!
//! The planes of the batch are spread over the rayon threads (per channel for the sums, in runs
//! of planes for the element-wise passes).
//!
//! Other devices (CUDA), other dtypes (f64, bf16/f16 autocast) and eval mode are not handled
//! here: [`is_supported`] is false for them and `BatchNorm2d` keeps its primitive
//! implementation.
use candle_core::{bail, CpuStorage, CustomOp1, CustomOp3, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::conv::dims4;
use super::kernel_util::{cpu_fwd, Input};

/// Whether [`batch_norm_train`] applies: a rank-4 `x` and the affine parameters all f32 on the
/// CPU.
pub fn is_supported(x: &Tensor, weight: &Tensor, bias: &Tensor) -> bool {
    x.rank() == 4
        && [x, weight, bias]
            .iter()
            .all(|t| t.device().is_cpu() && t.dtype() == DType::F32)
}

/// Whether `skip` can be the residual of [`batch_norm_train_add_relu`] for `x`: CPU f32, of
/// `x`'s shape.
pub fn residual_is_supported(x: &Tensor, skip: &Tensor) -> bool {
    skip.dims() == x.dims() && skip.dtype() == DType::F32 && skip.device().is_cpu()
}

/// Result of [`batch_norm_train`].
#[derive(Debug, Clone)]
pub struct BatchNormTrain {
    /// Normalised output `(B, C, H, W)`, differentiable in `x`, `γ` and `β`.
    pub y: Tensor,
    /// Batch mean per channel `(C)`, detached.
    pub mean: Tensor,
    /// Biased batch variance per channel `(C)`, detached.
    pub var: Tensor,
}

/// Train-mode batch norm of `x` `(B, C, H, W)` with `weight` (`γ`) and `bias` (`β`) of shape
/// `(C)` and `eps`, for CPU f32 tensors (see [`is_supported`] and the module docs). Also returns
/// the batch mean and biased variance for the running-statistics update.
pub fn batch_norm_train(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    eps: f64,
) -> Result<BatchNormTrain> {
    batch_norm_train_tail(x, weight, bias, eps, Tail::None)
}

/// [`batch_norm_train`] followed by a ReLU in the same op: `y = max(0, BN(x))`, with the
/// backward masked by `y > 0` (torch's convention at 0, as [`super::pool::relu`]). One graph
/// node and one pass each way instead of two.
pub fn batch_norm_train_relu(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    eps: f64,
) -> Result<BatchNormTrain> {
    batch_norm_train_tail(x, weight, bias, eps, Tail::Relu)
}

/// `max(0, BN(x) + skip)`, the end of a ResNet basic block, as one op: [`batch_norm_train`]
/// of `x`, plus the residual `skip` (same shape), then a ReLU. The backward masks `dy` by
/// `y > 0` once; that is also the residual's gradient. Bit for bit `relu(bn(x) + skip)`.
pub fn batch_norm_train_add_relu(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    skip: &Tensor,
    eps: f64,
) -> Result<BatchNormTrain> {
    if !residual_is_supported(x, skip) {
        bail!(
            "fused batch-norm: residual {:?} {:?} on {:?} for input {:?}",
            skip.shape(),
            skip.dtype(),
            skip.device(),
            x.shape()
        );
    }
    batch_norm_train_tail(x, weight, bias, eps, Tail::AddRelu(skip))
}

/// What follows the normalisation inside the op.
enum Tail<'a> {
    None,
    Relu,
    AddRelu(&'a Tensor),
}

fn batch_norm_train_tail(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    eps: f64,
    tail: Tail,
) -> Result<BatchNormTrain> {
    if !is_supported(x, weight, bias) {
        bail!(
            "fused batch-norm: needs rank-4 CPU f32 tensors, got x {:?} {:?} on {:?}, γ {:?}, β {:?}",
            x.shape(),
            x.dtype(),
            x.device(),
            weight.dtype(),
            bias.dtype()
        );
    }
    let (b, c, h, w) = x.dims4()?;
    if b * h * w == 0 || c == 0 {
        bail!("fused batch-norm: empty input {:?}", x.shape());
    }
    for (t, name) in [(weight, "weight"), (bias, "bias")] {
        if t.dims() != [c] {
            bail!(
                "fused batch-norm: {name} has shape {:?}, expected ({c})",
                t.shape()
            );
        }
    }
    // Differentiable copies where needed; the ops below read contiguous storage.
    let x = x.contiguous()?;
    let weight = weight.contiguous()?;
    let bias = bias.contiguous()?;
    let stats = x.apply_op1_no_bwd(&BatchStats)?;
    let rows = stats.to_vec2::<f32>()?;
    let inv_std = rows[1]
        .iter()
        .map(|v| (1.0 / (*v as f64 + eps).sqrt()) as f32)
        .collect();
    let y = match tail {
        Tail::AddRelu(skip) => {
            let op = BnTrainAddRelu {
                mean: rows[0].clone(),
                inv_std,
            };
            x.apply_op3(&Tensor::cat(&[&weight, &bias], 0)?, &skip.contiguous()?, op)?
        }
        t => {
            let op = BnTrainF32 {
                mean: rows[0].clone(),
                inv_std,
                relu: matches!(t, Tail::Relu),
            };
            x.apply_op3(&weight, &bias, op)?
        }
    };
    Ok(BatchNormTrain {
        y,
        mean: stats.get(0)?,
        var: stats.get(1)?,
    })
}

/// Minimum elements of one rayon task in the element-wise passes.
const MIN_TASK: usize = 1 << 14;

/// The elements of a contiguous f32 CPU storage under `l` (shared by the CPU kernels of
/// `model::pool` and `train::fused`).
pub(crate) fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(v) => v.as_slice(),
        _ => bail!("{op}: expected an f32 tensor"),
    };
    match l.contiguous_offsets().and_then(|(a, b)| data.get(a..b)) {
        Some(d) => Ok(d),
        None => bail!("{op}: expected a contiguous in-bounds layout, got {l:?}"),
    }
}

/// [`f32_slice`], writable (for in-place ops).
pub(crate) fn f32_slice_mut<'a>(
    s: &'a mut CpuStorage,
    l: &Layout,
    op: &str,
) -> Result<&'a mut [f32]> {
    let data = match s {
        CpuStorage::F32(v) => v.as_mut_slice(),
        _ => bail!("{op}: expected an f32 tensor"),
    };
    match l.contiguous_offsets().and_then(|(a, b)| data.get_mut(a..b)) {
        Some(d) => Ok(d),
        None => bail!("{op}: expected a contiguous in-bounds layout, got {l:?}"),
    }
}

/// The `(b, c)` planes of `x` (`B·C` planes of `hw` values) that belong to channel `ci`.
fn planes(x: &[f32], c: usize, hw: usize, ci: usize) -> impl Iterator<Item = &[f32]> {
    x.chunks_exact(hw).skip(ci).step_by(c)
}

/// `Σ f(v)` over `xs`: f32 partial sums in 8 lanes, totalled in f64 (shared with
/// `train::fused::sum_squares`).
pub(crate) fn sum_map(xs: &[f32], f: impl Fn(f32) -> f32) -> f64 {
    let mut acc = [0f32; 8];
    let mut chunks = xs.chunks_exact(8);
    for ch in &mut chunks {
        for (a, v) in acc.iter_mut().zip(ch) {
            *a += f(*v);
        }
    }
    let tail: f64 = chunks.remainder().iter().map(|v| f(*v) as f64).sum();
    acc.iter().map(|a| *a as f64).sum::<f64>() + tail
}

/// `(Σ dy, Σ dy · (x − m))` over a plane, like [`sum_map`]; with `mask`, `dy` counts only where
/// `mask > 0`.
fn sum_dy_dyx(dy: &[f32], x: &[f32], mask: Option<&[f32]>, m: f32) -> (f64, f64) {
    let (mut a, mut q) = ([0f32; 8], [0f32; 8]);
    let mut dys = dy.chunks_exact(8);
    let mut xs = x.chunks_exact(8);
    let mut ms = mask.unwrap_or(x).chunks_exact(8);
    let on = mask.is_some();
    for ((d8, x8), m8) in (&mut dys).zip(&mut xs).zip(&mut ms) {
        for ((((a, q), d), v), y) in a.iter_mut().zip(q.iter_mut()).zip(d8).zip(x8).zip(m8) {
            let d = if on { masked(*d, *y) } else { *d };
            *a += d;
            *q += d * (*v - m);
        }
    }
    let mut sa: f64 = a.iter().map(|v| *v as f64).sum();
    let mut sq: f64 = q.iter().map(|v| *v as f64).sum();
    for ((d, v), y) in dys
        .remainder()
        .iter()
        .zip(xs.remainder())
        .zip(ms.remainder())
    {
        let d = if on { masked(*d, *y) } else { *d };
        sa += d as f64;
        sq += (d * (*v - m)) as f64;
    }
    (sa, sq)
}

/// `out[i] = a[ci] · u[i] + b[ci] · v[i] + k[ci]` where `ci` is the channel of element `i`
/// (`B·C` planes of `hw` values), the backward's `dx`; with `mask`, `u[i]` counts only where
/// `mask[i] > 0` (after a ReLU). Runs on the rayon threads in runs of whole planes.
fn per_channel_affine(
    out: &mut [f32],
    (c, hw): (usize, usize),
    u: &[f32],
    v: &[f32],
    mask: Option<&[f32]>,
    coef: &[[f32; 3]],
) {
    let per_task = MIN_TASK.div_ceil(hw).max(1);
    out.par_chunks_mut(per_task * hw)
        .enumerate()
        .for_each(|(t, chunk)| {
            for (j, o) in chunk.chunks_mut(hw).enumerate() {
                let p = t * per_task + j;
                let [a, b, k] = coef[p % c];
                let (us, vs) = (&u[p * hw..(p + 1) * hw], &v[p * hw..(p + 1) * hw]);
                match mask {
                    Some(m) => {
                        let ms = &m[p * hw..(p + 1) * hw];
                        for (((o, u), v), m) in o.iter_mut().zip(us).zip(vs).zip(ms) {
                            *o = a * masked(*u, *m) + b * *v + k;
                        }
                    }
                    None => {
                        for ((o, u), v) in o.iter_mut().zip(us).zip(vs) {
                            *o = a * *u + b * *v + k;
                        }
                    }
                }
            }
        });
}

/// `d` where `y > 0`, else 0, without a branch (a bit mask: activations of random sign would
/// make a branch mispredict half the time).
#[inline(always)]
pub(crate) fn masked(d: f32, y: f32) -> f32 {
    f32::from_bits(d.to_bits() & u32::from(y > 0.0).wrapping_neg())
}

/// Per-channel batch mean and biased variance of `x` `(B, C, H, W)` as a `(2, C)` tensor
/// (row 0 the means, row 1 the variances). No backward.
#[derive(Debug, Clone, Copy)]
struct BatchStats;

impl CustomOp1 for BatchStats {
    fn name(&self) -> &'static str {
        "fram-batch-norm-stats"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let op = self.name();
        let (b, c, h, w) = dims4(l, op)?;
        let hw = h * w;
        let n = (b * hw) as f64;
        if n == 0.0 || c == 0 {
            bail!("{op}: empty input {:?}", l.dims());
        }
        let x = f32_slice(s, l, op)?;
        let stats: Vec<(f32, f32)> = (0..c)
            .into_par_iter()
            .map(|ci| {
                let s: f64 = planes(x, c, hw, ci).map(|p| sum_map(p, |v| v)).sum();
                let m = (s / n) as f32;
                let q: f64 = planes(x, c, hw, ci)
                    .map(|p| {
                        sum_map(p, |v| {
                            let d = v - m;
                            d * d
                        })
                    })
                    .sum();
                (m, (q / n) as f32)
            })
            .collect();
        let mut out: Vec<f32> = stats.iter().map(|s| s.0).collect();
        out.extend(stats.iter().map(|s| s.1));
        Ok((CpuStorage::F32(out), Shape::from((2, c))))
    }
}

/// The per-channel `(γ/σ, β − μ·γ/σ)` of the train-mode forward, `1/σ` given.
fn scale_shift(g: &[f32], b: &[f32], mean: &[f32], inv_std: &[f32]) -> (Vec<f32>, Vec<f32>) {
    let scale: Vec<f32> = g.iter().zip(inv_std).map(|(g, is)| g * is).collect();
    let shift = b
        .iter()
        .zip(mean)
        .zip(&scale)
        .map(|((b, m), a)| b - m * a)
        .collect();
    (scale, shift)
}

/// The forward `(x, γ, β) → y` with the batch statistics computed beforehand by [`BatchStats`].
#[derive(Debug, Clone)]
struct BnTrainF32 {
    mean: Vec<f32>,
    inv_std: Vec<f32>,
    /// A ReLU after the normalisation ([`batch_norm_train_relu`]).
    relu: bool,
}

impl BnTrainF32 {
    fn check(&self, l: &Layout, op: &str) -> Result<(usize, usize, usize, usize)> {
        let d = dims4(l, op)?;
        if self.mean.len() != d.1 || self.inv_std.len() != d.1 {
            bail!(
                "{op}: statistics for {} channels, input {:?}",
                self.mean.len(),
                l.dims()
            );
        }
        Ok(d)
    }

    /// The CPU kernel behind `cpu_fwd` (see [`cpu_fwd!`]).
    fn fwd(&self, [(s1, l1), (s2, l2), (s3, l3)]: [Input; 3]) -> Result<(CpuStorage, Shape)> {
        let op = self.name();
        let (_, c, h, w) = self.check(l1, op)?;
        let x = f32_slice(s1, l1, op)?;
        let g = f32_slice(s2, l2, op)?;
        let be = f32_slice(s3, l3, op)?;
        if g.len() != c || be.len() != c {
            bail!(
                "{op}: γ/β have {}/{} values for {c} channels",
                g.len(),
                be.len()
            );
        }
        let (scale, shift) = scale_shift(g, be, &self.mean, &self.inv_std);
        let y = super::bn_eval::affine_act(x, h * w, &scale, &shift, None, self.relu);
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }
}

impl CustomOp3 for BnTrainF32 {
    fn name(&self) -> &'static str {
        "fram-batch-norm-train"
    }

    cpu_fwd!(3);

    fn bwd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (need_dx, need_dg, need_db) = (x.track_op(), weight.track_op(), bias.track_op());
        if !(need_dx || need_dg || need_db) {
            return Ok((None, None, None));
        }
        let dy = grad.contiguous()?;
        // The third input is the output `y` whose sign masks `dy` after a ReLU; without one it
        // is not read (`dy` stands in).
        let packed = x.apply_op3_no_bwd(
            &dy,
            if self.relu { res } else { &dy },
            &BnTrainBwd {
                mean: self.mean.clone(),
                inv_std: self.inv_std.clone(),
                gamma: weight.to_dtype(DType::F32)?.to_vec1::<f32>()?,
                dx: need_dx,
                relu: self.relu,
            },
        )?;
        let c = self.mean.len();
        let n = if need_dx { x.elem_count() } else { 0 };
        let dx = if need_dx {
            Some(packed.narrow(0, 0, n)?.reshape(x.shape())?)
        } else {
            None
        };
        let dg = if need_dg {
            Some(packed.narrow(0, n, c)?)
        } else {
            None
        };
        let db = if need_db {
            Some(packed.narrow(0, n + c, c)?)
        } else {
            None
        };
        Ok((dx, dg, db))
    }
}

/// The forward `(x, [γ; β], skip) → max(0, BN(x) + skip)` ([`batch_norm_train_add_relu`]),
/// with the batch statistics computed beforehand by [`BatchStats`].
#[derive(Debug, Clone)]
struct BnTrainAddRelu {
    mean: Vec<f32>,
    inv_std: Vec<f32>,
}

impl CustomOp3 for BnTrainAddRelu {
    fn name(&self) -> &'static str {
        "fram-batch-norm-train-add-relu"
    }

    cpu_fwd!(3);

    fn bwd(
        &self,
        x: &Tensor,
        gb: &Tensor,
        skip: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (need_dx, need_gb, need_skip) = (x.track_op(), gb.track_op(), skip.track_op());
        if !(need_dx || need_gb || need_skip) {
            return Ok((None, None, None));
        }
        // dy' = dy · [y > 0]: the residual's gradient, and the batch norm's upstream gradient.
        let dyp = super::pool::relu_backward(res, grad)?;
        let c = self.mean.len();
        let (dx, dgb) = if need_dx || need_gb {
            let packed = x.apply_op3_no_bwd(
                &dyp,
                &dyp,
                &BnTrainBwd {
                    mean: self.mean.clone(),
                    inv_std: self.inv_std.clone(),
                    gamma: gb.narrow(0, 0, c)?.to_vec1::<f32>()?,
                    dx: need_dx,
                    relu: false,
                },
            )?;
            let n = if need_dx { x.elem_count() } else { 0 };
            let dx = if need_dx {
                Some(packed.narrow(0, 0, n)?.reshape(x.shape())?)
            } else {
                None
            };
            (dx, need_gb.then(|| packed.narrow(0, n, 2 * c)).transpose()?)
        } else {
            (None, None)
        };
        Ok((dx, dgb, need_skip.then_some(dyp)))
    }
}

impl BnTrainAddRelu {
    /// The CPU kernel behind `cpu_fwd` (see [`cpu_fwd!`]).
    fn fwd(&self, [(s1, l1), (s2, l2), (s3, l3)]: [Input; 3]) -> Result<(CpuStorage, Shape)> {
        let op = self.name();
        let (_, c, h, w) = dims4(l1, op)?;
        let x = f32_slice(s1, l1, op)?;
        let gb = f32_slice(s2, l2, op)?;
        let skip = f32_slice(s3, l3, op)?;
        if gb.len() != 2 * c || self.mean.len() != c || skip.len() != x.len() {
            bail!(
                "{op}: {} affine values and statistics for {} channels, input {:?}, residual {:?}",
                gb.len(),
                self.mean.len(),
                l1.dims(),
                l3.dims()
            );
        }
        let (scale, shift) = scale_shift(&gb[..c], &gb[c..], &self.mean, &self.inv_std);
        let y = super::bn_eval::affine_act(x, h * w, &scale, &shift, Some(skip), true);
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }
}

/// The gradients `(x, dy, y) → [dx (B·C·H·W, when asked for), dγ (C), dβ (C)]`, flat, `y`
/// the forward's output (read only after a ReLU, to mask `dy`). Not differentiable.
#[derive(Debug, Clone)]
struct BnTrainBwd {
    mean: Vec<f32>,
    inv_std: Vec<f32>,
    /// γ per channel.
    gamma: Vec<f32>,
    /// Whether `dx` is computed (and leads the output).
    dx: bool,
    /// Whether the forward ended in a ReLU (`dy` counts only where `y > 0`).
    relu: bool,
}

impl CustomOp3 for BnTrainBwd {
    fn name(&self) -> &'static str {
        "fram-batch-norm-train-bwd"
    }

    cpu_fwd!(3);
}

impl BnTrainBwd {
    /// The CPU kernel behind `cpu_fwd` (see [`cpu_fwd!`]).
    fn fwd(&self, [(s1, l1), (s2, l2), (s3, l3)]: [Input; 3]) -> Result<(CpuStorage, Shape)> {
        let op = self.name();
        let (b, c, h, w) = dims4(l1, op)?;
        if l2.dims() != l1.dims() || self.mean.len() != c || self.inv_std.len() != c {
            bail!(
                "{op}: input {:?}, gradient {:?}, statistics for {} channels",
                l1.dims(),
                l2.dims(),
                self.mean.len()
            );
        }
        let x = f32_slice(s1, l1, op)?;
        let dy = f32_slice(s2, l2, op)?;
        let g = &self.gamma;
        if g.len() != c {
            bail!("{op}: γ has {} values for {c} channels", g.len());
        }
        let mask = if self.relu {
            if l3.dims() != l1.dims() {
                bail!("{op}: output {:?} for input {:?}", l3.dims(), l1.dims());
            }
            Some(f32_slice(s3, l3, op)?)
        } else {
            None
        };
        let hw = h * w;
        // Per channel (Σ dy, Σ dy · x̂).
        let sums: Vec<(f64, f64)> = (0..c)
            .into_par_iter()
            .map(|ci| {
                let m = self.mean[ci];
                let masks = mask.map(|y| planes(y, c, hw, ci));
                let (sa, sq) = planes(dy, c, hw, ci)
                    .zip(planes(x, c, hw, ci))
                    .zip(
                        masks
                            .into_iter()
                            .flatten()
                            .map(Some)
                            .chain(std::iter::repeat(None)),
                    )
                    .map(|((d, v), y)| sum_dy_dyx(d, v, y, m))
                    .fold((0.0, 0.0), |s, t| (s.0 + t.0, s.1 + t.1));
                (sa, sq * self.inv_std[ci] as f64)
            })
            .collect();
        let n = if self.dx { x.len() } else { 0 };
        let mut out = vec![0f32; n + 2 * c];
        if self.dx {
            // dx = k·(dy − mean(dy) − x̂·mean(dy·x̂)), k = γ/σ, written as a·dy + b·x + k0.
            let count = (b * hw) as f64;
            let coef: Vec<[f32; 3]> = (0..c)
                .map(|ci| {
                    let is = self.inv_std[ci] as f64;
                    let k = g[ci] as f64 * is;
                    let (mdy, mdyx) = (sums[ci].0 / count, sums[ci].1 / count);
                    let bx = -k * is * mdyx;
                    let k0 = -k * mdy - bx * self.mean[ci] as f64;
                    [k as f32, bx as f32, k0 as f32]
                })
                .collect();
            per_channel_affine(&mut out[..n], (c, hw), dy, x, mask, &coef);
        }
        for (ci, (sa, sq)) in sums.iter().enumerate() {
            out[n + ci] = *sq as f32;
            out[n + c + ci] = *sa as f32;
        }
        Ok((CpuStorage::F32(out), Shape::from(n + 2 * c)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::resnet::BatchNorm2d;
    use candle_core::{Device, Var};
    use candle_nn::{VarBuilder, VarMap};

    use crate::testutil::{check_gradient, dot, narrowed, randn, rel_err, values};

    /// A batch norm over `c` channels with the given γ, β and running statistics, and its
    /// variables (`weight`, `bias`, `running_mean`, `running_var`).
    fn batch_norm(init: &[Tensor; 4]) -> (BatchNorm2d, [Var; 4]) {
        let vm = VarMap::new();
        let c = init[0].elem_count();
        let bn =
            BatchNorm2d::new(c, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
        let data = vm.data().lock().unwrap();
        let vars = ["weight", "bias", "running_mean", "running_var"].map(|k| data[k].clone());
        for (v, t) in vars.iter().zip(init) {
            v.set(t).unwrap();
        }
        (bn, vars)
    }

    fn random_init(c: usize) -> [Tensor; 4] {
        [
            randn(&[c]).affine(0.5, 1.0).unwrap(),
            randn(&[c]),
            randn(&[c]),
            (randn(&[c]).abs().unwrap() + 0.5).unwrap(),
        ]
    }

    /// `x` as a non-contiguous view of the same values (spatial axes stored transposed).
    fn non_contiguous(x: &Tensor) -> Tensor {
        x.transpose(2, 3)
            .unwrap()
            .contiguous()
            .unwrap()
            .transpose(2, 3)
            .unwrap()
    }

    /// One train step of the fused and the primitive implementation from the same state: `y`,
    /// the running statistics afterwards and the gradients of `Σ y · r` in x, γ and β.
    /// The fused op (with its ReLU when `relu`) against the primitive batch norm (followed by
    /// `pool::relu`): values, running statistics, gradients, eval mode afterwards.
    fn check(shape: &[usize], contiguous: bool, relu: bool) {
        let tag = format!("x {shape:?} contiguous {contiguous} relu {relu}");
        let c = shape[1];
        let init = random_init(c);
        // Shift and scale the input so that the statistics are not ~(0, 1).
        let x0 = ((randn(shape) * 3.0).unwrap() + 2.0).unwrap();
        let r = randn(shape);
        let mut results = vec![];
        for fused in [true, false] {
            let (bn, vars) = batch_norm(&init);
            let xv = Var::from_tensor(&x0).unwrap();
            let x = if contiguous {
                xv.as_tensor().clone()
            } else {
                non_contiguous(xv.as_tensor())
            };
            assert_eq!(x.is_contiguous(), contiguous);
            let act = |y: Tensor| {
                if relu {
                    crate::model::pool::relu(&y).unwrap()
                } else {
                    y
                }
            };
            let y = if fused {
                assert!(is_supported(&x, vars[0].as_tensor(), vars[1].as_tensor()));
                if relu {
                    bn.forward_relu_t(&x, true).unwrap()
                } else {
                    bn.forward_t(&x, true).unwrap()
                }
            } else {
                act(bn.forward_t_primitive(&x, true).unwrap())
            };
            if relu {
                let neg = y.eq(0f32).unwrap().to_dtype(DType::F32).unwrap();
                let share = neg.mean_all().unwrap().to_scalar::<f32>().unwrap();
                assert!(share > 0.2, "{tag}: only {share} of the outputs clamped");
            }
            let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
            assert!(g.get(vars[2].as_tensor()).is_none(), "{tag}: running mean");
            assert!(g.get(vars[3].as_tensor()).is_none(), "{tag}: running var");
            let grad = |t: &Tensor| g.get(t).unwrap().clone();
            results.push([
                y,
                vars[2].as_tensor().copy().unwrap(),
                vars[3].as_tensor().copy().unwrap(),
                grad(xv.as_tensor()),
                grad(vars[0].as_tensor()),
                grad(vars[1].as_tensor()),
                // Eval mode after the step (running statistics in use).
                if relu && fused {
                    bn.forward_relu_t(&x, false).unwrap()
                } else {
                    act(bn.forward_t(&x, false).unwrap())
                },
            ]);
        }
        let names = [
            "y",
            "running_mean",
            "running_var",
            "dx",
            "dγ",
            "dβ",
            "eval y",
        ];
        for ((a, b), name) in results[0].iter().zip(&results[1]).zip(names) {
            let e = rel_err(a, b);
            assert!(e < 1e-4, "{tag}: {name} rel err {e}");
        }
    }

    #[test]
    fn matches_primitive_batch_norm() {
        for shape in [
            [1, 5, 5, 7],
            [3, 5, 5, 7],
            [3, 13, 1, 1],
            [1, 3, 1, 2],
            [3, 7, 9, 4],
            [2, 1, 3, 3],
            [1, 11, 37, 29],
            [3, 64, 8, 8],
        ] {
            check(&shape, true, false);
        }
    }

    #[test]
    fn fused_relu_matches_primitive_batch_norm_then_relu() {
        for shape in [
            [1, 5, 5, 7],
            [3, 13, 1, 1],
            [2, 1, 3, 3],
            [1, 11, 37, 29],
            [3, 64, 8, 8],
        ] {
            check(&shape, true, true);
        }
        check(&[3, 5, 5, 7], false, true);
    }

    #[test]
    fn fused_add_relu_matches_primitive_batch_norm_plus_residual_then_relu() {
        for shape in [[1, 5, 5, 7], [3, 13, 1, 1], [2, 3, 9, 4], [3, 64, 8, 8]] {
            let tag = format!("{shape:?}");
            let init = random_init(shape[1]);
            let x0 = ((randn(&shape) * 3.0).unwrap() + 2.0).unwrap();
            // A residual of the output's scale, so that about half the sums are clamped.
            let k0 = randn(&shape);
            let r = randn(&shape);
            let mut results = vec![];
            for fused in [true, false] {
                let (bn, vars) = batch_norm(&init);
                let (xv, kv) = (
                    Var::from_tensor(&x0).unwrap(),
                    Var::from_tensor(&k0).unwrap(),
                );
                let (x, k) = (xv.as_tensor(), kv.as_tensor());
                let y = if fused {
                    bn.forward_add_relu_t(x, k, true).unwrap()
                } else {
                    let s = (bn.forward_t_primitive(x, true).unwrap() + k).unwrap();
                    crate::model::pool::relu(&s).unwrap()
                };
                let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
                let grad = |t: &Tensor| g.get(t).unwrap().clone();
                results.push([
                    y.clone(),
                    vars[2].as_tensor().copy().unwrap(),
                    vars[3].as_tensor().copy().unwrap(),
                    grad(x),
                    grad(vars[0].as_tensor()),
                    grad(vars[1].as_tensor()),
                    grad(k),
                    bn.forward_add_relu_t(x, k, false).unwrap(),
                ]);
                let zero = y.eq(0f32).unwrap().to_dtype(DType::F32).unwrap();
                let share = zero.mean_all().unwrap().to_scalar::<f32>().unwrap();
                assert!(
                    share > 0.2 && share < 0.8,
                    "{tag}: {share} of the outputs clamped"
                );
            }
            let names = ["y", "mean", "var", "dx", "dγ", "dβ", "dskip", "eval"];
            for ((a, b), name) in results[0].iter().zip(&results[1]).zip(names) {
                let e = rel_err(a, b);
                assert!(e < 1e-4, "{tag}: {name} differs by {e}");
            }
        }
    }

    #[test]
    fn non_contiguous_input() {
        for shape in [[3, 5, 5, 7], [1, 6, 4, 9], [3, 3, 2, 3]] {
            check(&shape, false, false);
        }
        // A narrowed view (offset and gaps) of a bigger tensor.
        let big = randn(&[4, 9, 8, 7]);
        let init = random_init(5);
        let r = randn(&[3, 5, 8, 6]);
        let mut out = vec![];
        for fused in [true, false] {
            let (bn, vars) = batch_norm(&init);
            let bv = Var::from_tensor(&big).unwrap();
            let x = narrowed(bv.as_tensor(), &[(0, 1, 3), (1, 2, 5), (3, 1, 6)]);
            assert!(!x.is_contiguous());
            let y = if fused {
                bn.forward_t(&x, true).unwrap()
            } else {
                bn.forward_t_primitive(&x, true).unwrap()
            };
            let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
            out.push([
                y,
                g.get(bv.as_tensor()).unwrap().clone(),
                g.get(vars[0].as_tensor()).unwrap().clone(),
                vars[3].as_tensor().copy().unwrap(),
            ]);
        }
        for (a, b) in out[0].iter().zip(&out[1]) {
            assert!(rel_err(a, b) < 1e-4);
        }
    }

    #[test]
    fn statistics_are_returned_and_unbiased_variance_goes_to_running_var() {
        let x = ((randn(&[3, 4, 5, 7]) * 2.0).unwrap() + 1.0).unwrap();
        let g = Tensor::ones(4, DType::F32, &Device::Cpu).unwrap();
        let b = Tensor::zeros(4, DType::F32, &Device::Cpu).unwrap();
        let out = batch_norm_train(&x, &g, &b, 1e-5).unwrap();
        let mean = x.mean_keepdim((0, 2, 3)).unwrap().flatten_all().unwrap();
        let var = x
            .broadcast_sub(&x.mean_keepdim((0, 2, 3)).unwrap())
            .unwrap()
            .sqr()
            .unwrap()
            .mean_keepdim((0, 2, 3))
            .unwrap()
            .flatten_all()
            .unwrap();
        assert!(rel_err(&out.mean, &mean) < 1e-5);
        assert!(rel_err(&out.var, &var) < 1e-5);
        // Running statistics from the defaults (0, 1): r = 0.9 r + 0.1 s, s unbiased.
        let (bn, vars) = batch_norm(&[
            g.clone(),
            b.clone(),
            Tensor::zeros(4, DType::F32, &Device::Cpu).unwrap(),
            Tensor::ones(4, DType::F32, &Device::Cpu).unwrap(),
        ]);
        bn.forward_t(&x, true).unwrap();
        let n = 3.0 * 5.0 * 7.0;
        let want_mean = (&mean * 0.1).unwrap();
        let want_var = ((&var * (0.1 * n / (n - 1.0))).unwrap() + 0.9).unwrap();
        assert!(rel_err(vars[2].as_tensor(), &want_mean) < 1e-5);
        assert!(rel_err(vars[3].as_tensor(), &want_var) < 1e-5);
    }

    #[test]
    fn gradients_match_finite_differences() {
        let shape = [2, 3, 2, 3];
        let x = ((randn(&shape) * 2.0).unwrap() + 0.5).unwrap();
        let gamma = (randn(&[3]) + 1.0).unwrap();
        let beta = randn(&[3]);
        let r = values(&randn(&shape));
        let rt = Tensor::from_vec(
            r.iter().map(|v| *v as f32).collect::<Vec<_>>(),
            &shape,
            &Device::Cpu,
        )
        .unwrap();
        let loss = |ts: &[Tensor; 3]| -> f64 {
            dot(
                &batch_norm_train(&ts[0], &ts[1], &ts[2], 1e-5).unwrap().y,
                &r,
            )
        };
        let vars = [&x, &gamma, &beta].map(|t| Var::from_tensor(t).unwrap());
        let y = batch_norm_train(
            vars[0].as_tensor(),
            vars[1].as_tensor(),
            vars[2].as_tensor(),
            1e-5,
        )
        .unwrap()
        .y;
        let grads = (y * rt).unwrap().sum_all().unwrap().backward().unwrap();
        // f32 values, so a large step (1e-2) and a loose tolerance (2e-3).
        for (which, name) in ["dx", "dγ", "dβ"].into_iter().enumerate() {
            let v = &vars[which];
            let g = grads.get(v).unwrap();
            check_gradient(name, v, g, 0..v.elem_count(), 1e-2, 2e-3, |t| {
                let mut ts = [x.clone(), gamma.clone(), beta.clone()];
                ts[which] = t.clone();
                loss(&ts)
            });
        }
    }

    #[test]
    fn only_needed_gradients_are_computed() {
        let init = random_init(4);
        let x = randn(&[3, 4, 3, 5]);
        let r = randn(&[3, 4, 3, 5]);
        let mut out = vec![];
        for fused in [true, false] {
            let (bn, vars) = batch_norm(&init);
            let y = if fused {
                bn.forward_t(&x, true).unwrap()
            } else {
                bn.forward_t_primitive(&x, true).unwrap()
            };
            let g = (y * &r).unwrap().sum_all().unwrap().backward().unwrap();
            assert!(g.get(&x).is_none());
            out.push([
                g.get(vars[0].as_tensor()).unwrap().clone(),
                g.get(vars[1].as_tensor()).unwrap().clone(),
            ]);
        }
        for (a, b) in out[0].iter().zip(&out[1]) {
            assert!(rel_err(a, b) < 1e-4);
        }
        // Frozen affine parameters (plain tensors): only dx.
        let xv = Var::from_tensor(&x).unwrap();
        let y = batch_norm_train(xv.as_tensor(), &init[0], &init[1], 1e-5)
            .unwrap()
            .y;
        let g = (y * &r).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(g.get(xv.as_tensor()).is_some());
        assert!(g.get(&init[0]).is_none() && g.get(&init[1]).is_none());
    }

    #[test]
    fn other_dtypes_fall_back_and_bad_inputs_fail() {
        let init = random_init(3);
        let x = randn(&[2, 3, 4, 5]);
        let x64 = x.to_dtype(DType::F64).unwrap();
        let g64 = init[0].to_dtype(DType::F64).unwrap();
        let b64 = init[1].to_dtype(DType::F64).unwrap();
        assert!(is_supported(&x, &init[0], &init[1]));
        assert!(!is_supported(&x64, &init[0], &init[1]));
        assert!(!is_supported(&x, &g64, &b64));
        let xb = x.to_dtype(DType::BF16).unwrap();
        assert!(!is_supported(&xb, &init[0], &init[1]));
        assert!(!is_supported(
            &x.flatten_from(2).unwrap(),
            &init[0],
            &init[1]
        ));
        assert!(batch_norm_train(&x64, &g64, &b64, 1e-5).is_err());
        assert!(batch_norm_train(&x, &randn(&[4]), &init[1], 1e-5).is_err());
        // BatchNorm2d still runs f64 and bf16 (primitive path) and agrees with f32.
        let (bn, _) = batch_norm(&init);
        let y32 = bn.forward_t_primitive(&x, false).unwrap();
        let y64 = bn.forward_t(&x64, false).unwrap();
        assert_eq!(y64.dtype(), DType::F64);
        assert!(rel_err(&y64.to_dtype(DType::F32).unwrap(), &y32) < 1e-5);
        let yb = bn.forward_t(&xb, true).unwrap();
        assert_eq!(yb.dtype(), DType::BF16);
        // One value per channel is rejected in train mode, as by the primitive path.
        assert!(bn.forward_t(&randn(&[1, 3, 1, 1]), true).is_err());
        assert!(bn.forward_t_primitive(&randn(&[1, 3, 1, 1]), true).is_err());
    }
}

//! ImageNet ResNet-18 trunk up to `layer3` (paper §III-B), shared between the camera views.
//!
//! The module tree and parameter names are torchvision's (`conv1.weight`, `bn1.running_mean`,
//! `layer2.0.downsample.0.weight`, …), so `timm/resnet18.tv_in1k` `model.safetensors` loads as it
//! is; its `layer4.*`, `fc.*` and `*.num_batches_tracked` entries are simply not used.
//!
//! Everything here is written from ops that candle can differentiate, because the trunk is
//! fine-tuned:
//!
//! * the stem max-pool (3×3, stride 2, padding 1) and the ReLUs are the one-pass CPU kernels of
//!   [`super::pool`]; elsewhere the pool is [`max_pool2d_padded`]: `-inf` padding and a
//!   separable max over the shifted strided views (candle's `max_pool2d` has no padding and no
//!   backward when kernel ≠ stride);
//! * [`BatchNorm2d`] normalises with batch statistics in train mode (biased variance, like torch)
//!   and updates its running statistics with momentum 0.1 and the unbiased variance, like
//!   `torch.nn.BatchNorm2d`; in eval mode it uses the running statistics.
//!
//! Running statistics are [`Var`]s taken from the [`VarBuilder`] under their torchvision names.
//! With a `VarMap`-backed builder they *are* the `VarMap`'s entries, so `VarMap::save` checkpoints
//! them and [`crate::model::hub::init_varmap_from_safetensors`] loads them; they never receive a
//! gradient (optimisers such as candle's `AdamW` skip them), and [`is_bn_buffer`] tells them apart
//! for EMA or parameter counts.
//!
//! Convolutions run in the input dtype; use f32 on CPU (candle has no BF16 conv2d there).
use candle_core::{bail, DType, Result, Tensor, Var};
use candle_nn::{Conv2dConfig, Init, VarBuilder};

use super::pool::{max_pool2d, relu};

/// Channels of the `layer3` output.
pub const OUT_CHANNELS: usize = 256;
/// Spatial stride of the `layer3` output relative to the input.
pub const OUTPUT_STRIDE: usize = 16;
/// ImageNet channel means (RGB), as torchvision.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (RGB), as torchvision.
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];
/// torchvision BatchNorm2d epsilon.
pub const BN_EPS: f64 = 1e-5;
/// torchvision BatchNorm2d momentum (weight of the new batch statistic).
pub const BN_MOMENTUM: f64 = 0.1;

/// `(x - mean) / std` per RGB channel for images in [0, 1]; `x` is `(B, 3, H, W)` or `(3, H, W)`.
pub fn imagenet_normalise(x: &Tensor) -> Result<Tensor> {
    let rank = x.rank();
    if rank != 3 && rank != 4 {
        bail!(
            "imagenet_normalise: expected (B,3,H,W) or (3,H,W), got {:?}",
            x.shape()
        );
    }
    let c_dim = rank - 3;
    if x.dim(c_dim)? != 3 {
        bail!(
            "imagenet_normalise: expected 3 channels, got {:?}",
            x.shape()
        );
    }
    let mut shape = vec![1usize; rank];
    shape[c_dim] = 3;
    let mean = Tensor::new(&IMAGENET_MEAN, x.device())?
        .to_dtype(x.dtype())?
        .reshape(shape.as_slice())?;
    let std = Tensor::new(&IMAGENET_STD, x.device())?
        .to_dtype(x.dtype())?
        .reshape(shape.as_slice())?;
    x.broadcast_sub(&mean)?.broadcast_div(&std)
}

/// Max over `kernel`-long windows with `stride` along `dim`, with `padding` implicit `-inf` on both
/// sides (torch semantics, floor mode). Built from `cat`, `narrow`, `reshape` and `maximum` only.
fn window_max_1d(
    x: &Tensor,
    dim: usize,
    kernel: usize,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    let len = x.dim(dim)?;
    let padded = len + 2 * padding;
    if padded < kernel {
        bail!("max-pool: size {len} + 2·{padding} padding is smaller than the kernel {kernel}");
    }
    let out = (padded - kernel) / stride + 1;
    // View k takes the elements k, k + stride, …, k + (out - 1)·stride of the padded axis: narrow
    // to out·stride elements, split the axis into (out, stride) and keep column 0. That needs
    // k + out·stride ≤ total for every k < kernel; the extra right padding is never selected.
    let total = padded.max(kernel - 1 + out * stride);
    let right = total - len - padding;
    let neg_inf = |n: usize| -> Result<Tensor> {
        let mut dims = x.dims().to_vec();
        dims[dim] = n;
        Tensor::full(f32::NEG_INFINITY, dims.as_slice(), x.device())?.to_dtype(x.dtype())
    };
    let mut parts = Vec::with_capacity(3);
    if padding > 0 {
        parts.push(neg_inf(padding)?);
    }
    parts.push(x.clone());
    if right > 0 {
        parts.push(neg_inf(right)?);
    }
    let xp = if parts.len() == 1 {
        x.clone()
    } else {
        Tensor::cat(&parts, dim)?
    };
    let mut split = xp.dims().to_vec();
    split[dim] = out;
    split.insert(dim + 1, stride);
    let mut acc: Option<Tensor> = None;
    for k in 0..kernel {
        let view = xp.narrow(dim, k, out * stride)?;
        let view = if stride == 1 {
            view
        } else {
            view.reshape(split.as_slice())?
                .narrow(dim + 1, 0, 1)?
                .squeeze(dim + 1)?
        };
        acc = Some(match acc {
            None => view,
            Some(a) => a.maximum(&view)?,
        });
    }
    match acc {
        Some(a) => Ok(a),
        None => bail!("max-pool: kernel must be ≥ 1"),
    }
}

/// 2-D max-pool of a `(B, C, H, W)` tensor with a square `kernel`, `stride` and implicit `-inf`
/// `padding` (floor mode), equal to `torch.nn.MaxPool2d(kernel, stride, padding)`.
///
/// Differentiable in candle (separable max over strided views). Where several inputs tie for a
/// maximum, candle's `maximum` backward shares the gradient between them (torch gives it all to
/// one); after a ReLU the tied zeros get no gradient through the ReLU anyway.
pub fn max_pool2d_padded(
    x: &Tensor,
    kernel: usize,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    if x.rank() != 4 {
        bail!("max_pool2d_padded: expected (B,C,H,W), got {:?}", x.shape());
    }
    if kernel == 0 || stride == 0 || 2 * padding > kernel {
        bail!("max_pool2d_padded: need kernel ≥ 1, stride ≥ 1, padding ≤ kernel/2 (got {kernel}, {stride}, {padding})");
    }
    let x = window_max_1d(x, 3, kernel, stride, padding)?;
    window_max_1d(&x, 2, kernel, stride, padding)
}

/// `torch.nn.BatchNorm2d(affine=True, track_running_stats=True)`, eps 1e-5, momentum 0.1.
#[derive(Debug, Clone)]
pub struct BatchNorm2d {
    weight: Tensor,
    bias: Tensor,
    running_mean: Var,
    running_var: Var,
    num_features: usize,
    eps: f64,
    momentum: f64,
}

impl BatchNorm2d {
    /// Parameters `weight`, `bias` and buffers `running_mean`, `running_var` under `vb`.
    pub fn new(num_features: usize, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(num_features, "weight", Init::Const(1.))?;
        let bias = vb.get_with_hints(num_features, "bias", Init::Const(0.))?;
        // From a VarMap these tensors are the VarMap's own variables and `from_tensor` keeps the
        // same storage, so updates below land in the VarMap; from safetensors they are copied.
        let running_mean =
            Var::from_tensor(&vb.get_with_hints(num_features, "running_mean", Init::Const(0.))?)?;
        let running_var =
            Var::from_tensor(&vb.get_with_hints(num_features, "running_var", Init::Const(1.))?)?;
        Ok(Self {
            weight,
            bias,
            running_mean,
            running_var,
            num_features,
            eps: BN_EPS,
            momentum: BN_MOMENTUM,
        })
    }

    /// Running mean (buffer, no gradient).
    pub fn running_mean(&self) -> &Var {
        &self.running_mean
    }

    /// Running variance (buffer, no gradient).
    pub fn running_var(&self) -> &Var {
        &self.running_var
    }

    /// Train mode: normalise with the batch mean and biased variance over (B, H, W) and update
    /// the running statistics (`r ← 0.9 r + 0.1 s`, unbiased variance), like torch. Eval mode:
    /// normalise with the running statistics.
    ///
    /// On CPU f32 train mode runs the fused op of `super::batchnorm` and eval mode the one of
    /// `super::bn_eval`; everything else (CUDA, f64, bf16/f16) the primitive implementation.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if !train {
            if let Some(y) = self.eval_fused(x, None, false)? {
                return Ok(y);
            }
        }
        if train && super::batchnorm::is_supported(x, &self.weight, &self.bias) {
            return self.train_fused(x, super::batchnorm::batch_norm_train);
        }
        self.forward_t_primitive(x, train)
    }

    /// `relu(self.forward_t(x, train))`; in train mode on CPU f32 one fused op
    /// (`super::batchnorm::batch_norm_train_relu`: one graph node instead of two, so one
    /// gradient accumulation and one pass each way fewer).
    pub fn forward_relu_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if !train {
            if let Some(y) = self.eval_fused(x, None, true)? {
                return Ok(y);
            }
        }
        if train && super::batchnorm::is_supported(x, &self.weight, &self.bias) {
            return self.train_fused(x, super::batchnorm::batch_norm_train_relu);
        }
        relu(&self.forward_t(x, train)?)
    }

    /// `relu(self.forward_t(x, train) + skip)`, a residual block's end; on CPU f32 one fused op
    /// (`super::batchnorm::batch_norm_train_add_relu` in train mode, `super::bn_eval` in
    /// eval mode).
    pub fn forward_add_relu_t(&self, x: &Tensor, skip: &Tensor, train: bool) -> Result<Tensor> {
        if !train {
            if let Some(y) = self.eval_fused(x, Some(skip), true)? {
                return Ok(y);
            }
        } else if super::batchnorm::is_supported(x, &self.weight, &self.bias)
            && super::batchnorm::residual_is_supported(x, skip)
        {
            return self.train_fused(x, |x, w, b, eps| {
                super::batchnorm::batch_norm_train_add_relu(x, w, b, skip, eps)
            });
        }
        relu(&(self.forward_t(x, train)? + skip)?)
    }

    /// Train mode through one of [`super::batchnorm`]'s fused ops `op(x, γ, β, ε)`: the input
    /// checked, the running statistics updated from the batch statistics it returns.
    fn train_fused(
        &self,
        x: &Tensor,
        op: impl FnOnce(&Tensor, &Tensor, &Tensor, f64) -> Result<super::batchnorm::BatchNormTrain>,
    ) -> Result<Tensor> {
        let (b, _, h, w) = self.check_input(x, true)?;
        let out = op(x, &self.weight, &self.bias, self.eps)?;
        self.update_running_stats(&out.mean, &out.var, b * h * w)?;
        Ok(out.y)
    }

    /// Eval mode as one fused op (`None` where it does not apply: not CPU f32): the running
    /// statistics folded into one per-channel scale and shift, then
    /// [`super::bn_eval::scale_shift_act`].
    fn eval_fused(&self, x: &Tensor, skip: Option<&Tensor>, relu: bool) -> Result<Option<Tensor>> {
        let affine = [&self.weight, &self.bias];
        if !super::bn_eval::is_supported(x, &self.weight, skip)
            || affine
                .iter()
                .any(|t| t.dtype() != DType::F32 || !t.device().is_cpu())
            || self.running_var.dtype() != DType::F32
            || self.running_mean.dtype() != DType::F32
        {
            return Ok(None);
        }
        self.check_input(x, false)?;
        let var = self.running_var.as_detached_tensor();
        let mean = self.running_mean.as_detached_tensor();
        let scale = (&self.weight * (var + self.eps)?.sqrt()?.recip()?)?;
        let shift = (&self.bias - (mean * &scale)?)?;
        super::bn_eval::scale_shift_act(x, &scale, &shift, skip, relu).map(Some)
    }

    /// The dims of `x`, checked: `num_features` channels and, in train mode, more than one value
    /// per channel.
    fn check_input(&self, x: &Tensor, train: bool) -> Result<(usize, usize, usize, usize)> {
        let (b, c, h, w) = x.dims4()?;
        if c != self.num_features {
            bail!(
                "batch-norm: expected {} channels, got {:?}",
                self.num_features,
                x.shape()
            );
        }
        if train && b * h * w < 2 {
            bail!(
                "batch-norm in train mode needs more than one value per channel, got input {:?}",
                x.shape()
            );
        }
        Ok((b, c, h, w))
    }

    /// [`Self::forward_t`] from differentiable candle primitives (any device and dtype): the
    /// fallback of the fused op, and its reference in tests.
    pub(crate) fn forward_t_primitive(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let (b, c, h, w) = self.check_input(x, train)?;
        let in_dtype = x.dtype();
        let work = match in_dtype {
            DType::F16 | DType::BF16 => DType::F32,
            d => d,
        };
        let x = x.to_dtype(work)?;
        let bshape = (1, c, 1, 1);
        let weight = self.weight.to_dtype(work)?.reshape(bshape)?;
        let bias = self.bias.to_dtype(work)?.reshape(bshape)?;
        if !train {
            let stat = |v: &Var| v.as_detached_tensor().to_dtype(work)?.reshape(bshape);
            let (mean, var) = (stat(&self.running_mean)?, stat(&self.running_var)?);
            // One per-channel scale and shift: two passes over x instead of four.
            let scale = (weight * (var + self.eps)?.sqrt()?.recip()?)?;
            let shift = (bias - (mean * &scale)?)?;
            return x
                .broadcast_mul(&scale)?
                .broadcast_add(&shift)?
                .to_dtype(in_dtype);
        }
        let mean = x.mean_keepdim((0, 2, 3))?;
        let centred = x.broadcast_sub(&mean)?;
        let var = centred.sqr()?.mean_keepdim((0, 2, 3))?;
        let inv_std = (var.clone() + self.eps)?.sqrt()?.recip()?;
        self.update_running_stats(&mean, &var, b * h * w)?;
        centred
            .broadcast_mul(&inv_std)?
            .broadcast_mul(&weight)?
            .broadcast_add(&bias)?
            .to_dtype(in_dtype)
    }

    fn update_running_stats(&self, mean: &Tensor, biased_var: &Tensor, n: usize) -> Result<()> {
        let m = self.momentum;
        let dtype = self.running_mean.dtype();
        let mean = mean.detach().flatten_all()?.to_dtype(dtype)?;
        let unbiased = (biased_var.detach().flatten_all()? * (n as f64 / (n as f64 - 1.0)))?
            .to_dtype(dtype)?;
        let new_mean = ((self.running_mean.as_detached_tensor() * (1.0 - m))? + (mean * m)?)?;
        let new_var = ((self.running_var.as_detached_tensor() * (1.0 - m))? + (unbiased * m)?)?;
        self.running_mean.set(&new_mean)?;
        self.running_var.set(&new_var)
    }
}

/// A bias-free 2-D convolution (torchvision's `conv{1,2}`/`downsample.0`) whose f32 kernel is
/// cast to the input's dtype at use (mixed precision, see `layers::cast_like`).
#[derive(Debug, Clone)]
struct Conv2d {
    weight: Tensor,
    cfg: Conv2dConfig,
}

impl Conv2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let w = super::layers::cast_like(&self.weight, x)?;
        super::conv::conv2d_with_config(x, &w, &self.cfg)
    }
}

fn conv(
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    padding: usize,
    vb: VarBuilder,
) -> Result<Conv2d> {
    let cfg = Conv2dConfig {
        padding,
        stride,
        ..Default::default()
    };
    // candle_nn::conv2d_no_bias's initialisation (Kaiming-uniform-like, as torch's default).
    let c = candle_nn::conv2d_no_bias(cin, cout, k, cfg, vb)?;
    Ok(Conv2d {
        weight: c.weight().clone(),
        cfg,
    })
}

/// torchvision `BasicBlock` (expansion 1).
#[derive(Debug, Clone)]
struct BasicBlock {
    conv1: Conv2d,
    bn1: BatchNorm2d,
    conv2: Conv2d,
    bn2: BatchNorm2d,
    downsample: Option<(Conv2d, BatchNorm2d)>,
}

impl BasicBlock {
    fn new(cin: usize, cout: usize, stride: usize, vb: VarBuilder) -> Result<Self> {
        let downsample = if stride != 1 || cin != cout {
            let d = vb.pp("downsample");
            Some((
                conv(cin, cout, 1, stride, 0, d.pp("0"))?,
                BatchNorm2d::new(cout, d.pp("1"))?,
            ))
        } else {
            None
        };
        Ok(Self {
            conv1: conv(cin, cout, 3, stride, 1, vb.pp("conv1"))?,
            bn1: BatchNorm2d::new(cout, vb.pp("bn1"))?,
            conv2: conv(cout, cout, 3, 1, 1, vb.pp("conv2"))?,
            bn2: BatchNorm2d::new(cout, vb.pp("bn2"))?,
            downsample,
        })
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let y = self.conv1.forward(x)?;
        let y = self.bn1.forward_relu_t(&y, train)?;
        let y = self.conv2.forward(&y)?;
        let identity = match &self.downsample {
            Some((c, bn)) => bn.forward_t(&c.forward(x)?, train)?,
            None => x.clone(),
        };
        self.bn2.forward_add_relu_t(&y, &identity, train)
    }

    fn batch_norms<'a>(&'a self, prefix: &str, out: &mut Vec<(String, &'a BatchNorm2d)>) {
        out.push((format!("{prefix}.bn1"), &self.bn1));
        out.push((format!("{prefix}.bn2"), &self.bn2));
        if let Some((_, bn)) = &self.downsample {
            out.push((format!("{prefix}.downsample.1"), bn));
        }
    }
}

/// (in, out, stride of the first block) of layer1..layer3.
const STAGES: [(usize, usize, usize); 3] = [(64, 64, 1), (64, 128, 2), (128, 256, 2)];
const BLOCKS_PER_STAGE: usize = 2;

/// torchvision ResNet-18 stem + `layer1`..`layer3` (no `layer4`, no `fc`).
///
/// Input `(B, 3, H, W)`, already ImageNet-normalised (see `imagenet_normalise`); output
/// `(B, 256, ⌈H/16⌉, ⌈W/16⌉)` (exactly H/16 × W/16 for multiples of 16).
#[derive(Debug, Clone)]
pub struct ResNet18Trunk {
    conv1: Conv2d,
    bn1: BatchNorm2d,
    layers: Vec<Vec<BasicBlock>>,
}

impl ResNet18Trunk {
    /// Channels of the output feature map.
    pub const OUT_CHANNELS: usize = OUT_CHANNELS;

    /// Builds the trunk with torchvision names directly under `vb` (`vb.pp("conv1")`, …).
    pub fn new(vb: VarBuilder) -> Result<Self> {
        let conv1 = conv(3, 64, 7, 2, 3, vb.pp("conv1"))?;
        let bn1 = BatchNorm2d::new(64, vb.pp("bn1"))?;
        let mut layers = Vec::with_capacity(STAGES.len());
        for (i, &(cin, cout, stride)) in STAGES.iter().enumerate() {
            let lvb = vb.pp(format!("layer{}", i + 1));
            let mut blocks = Vec::with_capacity(BLOCKS_PER_STAGE);
            for j in 0..BLOCKS_PER_STAGE {
                let (bin, bstride) = if j == 0 { (cin, stride) } else { (cout, 1) };
                blocks.push(BasicBlock::new(bin, cout, bstride, lvb.pp(j.to_string()))?);
            }
            layers.push(blocks);
        }
        Ok(Self { conv1, bn1, layers })
    }

    /// `train = true`: batch statistics in every batch norm, and their running statistics are
    /// updated (torch `model.train()` semantics: each call updates them once). `train = false`:
    /// running statistics, nothing is updated.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let (_, c, _, _) = x.dims4()?;
        if c != 3 {
            bail!("ResNet18Trunk: expected (B,3,H,W), got {:?}", x.shape());
        }
        let x = self.conv1.forward(x)?;
        let x = self.bn1.forward_relu_t(&x, train)?;
        let mut x = max_pool2d(&x, 3, 2, 1)?;
        for blocks in &self.layers {
            for block in blocks {
                x = block.forward_t(&x, train)?;
            }
        }
        Ok(x)
    }

    /// Every batch norm with its torchvision module name (`bn1`, `layer1.0.bn1`, …,
    /// `layer2.0.downsample.1`, …), for inspecting or checkpointing running statistics.
    pub fn batch_norms(&self) -> Vec<(String, &BatchNorm2d)> {
        let mut out = vec![("bn1".to_string(), &self.bn1)];
        for (i, blocks) in self.layers.iter().enumerate() {
            for (j, block) in blocks.iter().enumerate() {
                block.batch_norms(&format!("layer{}.{j}", i + 1), &mut out);
            }
        }
        out
    }

    /// The running statistics as `(name, var)`, e.g. `("layer1.0.bn1.running_mean", …)`.
    pub fn running_stats(&self) -> Vec<(String, Var)> {
        self.batch_norms()
            .into_iter()
            .flat_map(|(name, bn)| {
                [
                    (format!("{name}.running_mean"), bn.running_mean.clone()),
                    (format!("{name}.running_var"), bn.running_var.clone()),
                ]
            })
            .collect()
    }

    /// Shapes of the trainable parameters (conv weights, bn weights and biases) by torchvision
    /// name, without building anything.
    pub fn param_shapes() -> Vec<(String, Vec<usize>)> {
        let mut out = vec![("conv1.weight".to_string(), vec![64, 3, 7, 7])];
        let bn = |out: &mut Vec<(String, Vec<usize>)>, name: &str, c: usize| {
            out.push((format!("{name}.weight"), vec![c]));
            out.push((format!("{name}.bias"), vec![c]));
        };
        bn(&mut out, "bn1", 64);
        for (i, &(cin, cout, stride)) in STAGES.iter().enumerate() {
            for j in 0..BLOCKS_PER_STAGE {
                let p = format!("layer{}.{j}", i + 1);
                let (bin, bstride) = if j == 0 { (cin, stride) } else { (cout, 1) };
                out.push((format!("{p}.conv1.weight"), vec![cout, bin, 3, 3]));
                bn(&mut out, &format!("{p}.bn1"), cout);
                out.push((format!("{p}.conv2.weight"), vec![cout, cout, 3, 3]));
                bn(&mut out, &format!("{p}.bn2"), cout);
                if bstride != 1 || bin != cout {
                    out.push((format!("{p}.downsample.0.weight"), vec![cout, bin, 1, 1]));
                    bn(&mut out, &format!("{p}.downsample.1"), cout);
                }
            }
        }
        out
    }

    /// Number of trainable parameters (2,782,784; running statistics excluded).
    pub fn num_params() -> usize {
        Self::param_shapes()
            .iter()
            .map(|(_, s)| s.iter().product::<usize>())
            .sum()
    }
}

/// True for batch-norm buffers (`running_mean`, `running_var`, `num_batches_tracked`), which are
/// not trainable parameters: leave them out of EMA, weight decay and parameter counts.
pub fn is_bn_buffer(name: &str) -> bool {
    let last = name.rsplit('.').next().unwrap_or(name);
    matches!(last, "running_mean" | "running_var" | "num_batches_tracked")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{check_gradient, max_abs_diff};
    use candle_core::Device;
    use candle_nn::VarMap;

    /// A trunk with seeded weights (`init::seeded_var_builder`: candle's CPU initialisers cannot
    /// be seeded, and a finite difference across a ReLU kink or a max-pool tie fails only for
    /// some weights).
    fn trunk(dtype: DType) -> (ResNet18Trunk, VarMap) {
        let vm = VarMap::new();
        let vb = crate::model::init::seeded_var_builder(&vm, 18, dtype, &Device::Cpu);
        let t = ResNet18Trunk::new(vb).unwrap();
        (t, vm)
    }

    /// Seeded (see `testutil::randn`).
    fn randn(shape: &[usize], dtype: DType) -> Tensor {
        crate::testutil::randn(shape).to_dtype(dtype).unwrap()
    }

    #[test]
    fn output_shapes() {
        let (t, _vm) = trunk(DType::F32);
        for (side, out) in [(224usize, 14usize), (128, 8)] {
            let x = randn(&[2, 3, side, side], DType::F32);
            for train in [false, true] {
                let y = t.forward_t(&x, train).unwrap();
                assert_eq!(
                    y.dims(),
                    &[2, OUT_CHANNELS, out, out],
                    "side {side} train {train}"
                );
            }
        }
    }

    #[test]
    fn param_count_and_names() {
        assert_eq!(ResNet18Trunk::num_params(), 2_782_784);
        let (_t, vm) = trunk(DType::F32);
        let data = vm.data().lock().unwrap();
        let counted: usize = data
            .iter()
            .filter(|(k, _)| !is_bn_buffer(k))
            .map(|(_, v)| v.elem_count())
            .sum();
        assert_eq!(counted, 2_782_784);
        // 1 conv + 1 bn (4 tensors) + 2·10 (layer1) + 2·(10 + 5 + 10) (layer2, layer3).
        assert_eq!(data.len(), 75);
        let expected: std::collections::BTreeMap<String, Vec<usize>> =
            ResNet18Trunk::param_shapes().into_iter().collect();
        for (name, var) in data.iter().filter(|(k, _)| !is_bn_buffer(k)) {
            assert_eq!(expected.get(name), Some(&var.dims().to_vec()), "{name}");
        }
        for name in [
            "conv1.weight",
            "bn1.weight",
            "bn1.bias",
            "bn1.running_mean",
            "bn1.running_var",
            "layer1.0.conv1.weight",
            "layer1.1.bn2.running_var",
            "layer2.0.downsample.0.weight",
            "layer2.0.downsample.1.running_mean",
            "layer3.0.downsample.1.bias",
            "layer3.1.conv2.weight",
        ] {
            assert!(data.contains_key(name), "missing {name}");
        }
        assert!(!data
            .keys()
            .any(|k| k.starts_with("layer4") || k.starts_with("fc")));
        assert_eq!(data["layer3.1.conv2.weight"].dims(), &[256, 256, 3, 3]);
        assert_eq!(
            data["layer2.0.downsample.0.weight"].dims(),
            &[128, 64, 1, 1]
        );
    }

    #[test]
    fn train_gradients_reach_every_parameter() {
        let (t, vm) = trunk(DType::F32);
        let x = randn(&[2, 3, 64, 64], DType::F32);
        let y = t.forward_t(&x, true).unwrap();
        let r = randn(y.dims(), DType::F32);
        let loss = (y * r).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let data = vm.data().lock().unwrap();
        let mut checked = 0;
        for (name, var) in data.iter() {
            if is_bn_buffer(name) {
                assert!(
                    grads.get(var).is_none(),
                    "{name} is a buffer but got a gradient"
                );
                continue;
            }
            let g = grads
                .get(var)
                .unwrap_or_else(|| panic!("no gradient for {name}"));
            assert_eq!(g.dims(), var.dims(), "{name}");
            let v: Vec<f32> = g.flatten_all().unwrap().to_vec1().unwrap();
            assert!(
                v.iter().all(|x| x.is_finite()),
                "{name}: non-finite gradient"
            );
            assert!(v.iter().any(|x| *x != 0.0), "{name}: all-zero gradient");
            checked += 1;
        }
        assert_eq!(checked, 75 - 2 * 15, "every conv/bn parameter checked");
    }

    /// Finite differences (f64) on a few parameters through the whole train-mode trunk: checks
    /// candle's conv (stride 2), batch-norm and max-pool backward, not just that gradients exist.
    #[test]
    fn train_gradients_match_finite_differences() {
        let (t, vm) = trunk(DType::F64);
        let x = randn(&[2, 3, 32, 32], DType::F64);
        let r = randn(&[2, OUT_CHANNELS, 2, 2], DType::F64);
        let loss = |t: &ResNet18Trunk| -> f64 {
            (t.forward_t(&x, true).unwrap() * &r)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        let l = (t.forward_t(&x, true).unwrap() * &r)
            .unwrap()
            .sum_all()
            .unwrap();
        let grads = l.backward().unwrap();
        let vars = vm.data().lock().unwrap().clone();
        for (name, index) in [
            ("conv1.weight", 100usize),
            ("bn1.weight", 5),
            ("bn1.bias", 7),
            ("layer1.0.conv2.weight", 321),
            ("layer2.0.downsample.0.weight", 17),
            ("layer2.0.downsample.1.weight", 3),
            ("layer3.1.bn2.bias", 11),
        ] {
            let var = &vars[name];
            let orig = var.as_tensor().copy().unwrap();
            let g = grads.get(var).unwrap();
            check_gradient(name, &orig, g, [index], 1e-6, 1e-4, |p| {
                var.set(p).unwrap();
                loss(&t)
            });
            var.set(&orig).unwrap();
        }
    }

    #[test]
    fn eval_and_train_modes_differ_and_stats_update() {
        let (t, vm) = trunk(DType::F32);
        let x = randn(&[4, 3, 64, 64], DType::F32).affine(2.0, 0.5).unwrap();
        let before: Vec<f32> = t.bn1.running_mean().to_vec1().unwrap();
        assert!(before.iter().all(|v| *v == 0.0));
        let eval0 = t.forward_t(&x, false).unwrap();
        // Eval does not touch the running statistics.
        assert_eq!(t.bn1.running_mean().to_vec1::<f32>().unwrap(), before);
        let train = t.forward_t(&x, true).unwrap();
        assert!(max_abs_diff(&eval0, &train) > 1e-3, "eval == train output");
        // One train step: running = 0.9·init + 0.1·batch stat (unbiased variance), checked by
        // hand on bn1's input.
        let z = t.conv1.forward(&x).unwrap();
        let n = (4 * 32 * 32) as f64;
        let mean = z.mean_keepdim((0, 2, 3)).unwrap().flatten_all().unwrap();
        let var = z
            .broadcast_sub(&z.mean_keepdim((0, 2, 3)).unwrap())
            .unwrap()
            .sqr()
            .unwrap()
            .sum_keepdim((0, 2, 3))
            .unwrap()
            .flatten_all()
            .unwrap()
            .affine(1.0 / (n - 1.0), 0.0)
            .unwrap();
        let exp_mean = (mean * 0.1).unwrap();
        let exp_var = ((var * 0.1).unwrap() + 0.9).unwrap();
        assert!(max_abs_diff(t.bn1.running_mean().as_tensor(), &exp_mean) < 1e-4);
        assert!(max_abs_diff(t.bn1.running_var().as_tensor(), &exp_var) < 1e-4);
        // The trunk's running stats are the VarMap's own variables.
        let vm_mean = vm.data().lock().unwrap()["bn1.running_mean"].clone();
        assert!(max_abs_diff(vm_mean.as_tensor(), &exp_mean) < 1e-6);
        assert_eq!(t.running_stats().len(), 2 * 15);
        // Eval now uses the updated statistics.
        let eval1 = t.forward_t(&x, false).unwrap();
        assert!(max_abs_diff(&eval0, &eval1) > 1e-3);
    }

    #[test]
    fn batch_norm_train_normalises_per_channel() {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let bn = BatchNorm2d::new(3, vb).unwrap();
        let x = randn(&[5, 3, 4, 6], DType::F32).affine(3.0, 2.0).unwrap();
        let y = bn.forward_t(&x, true).unwrap();
        let channel_means = |t: &Tensor| -> Vec<f32> {
            t.mean_keepdim((0, 2, 3))
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap()
        };
        let m = channel_means(&y);
        let v = channel_means(&y.sqr().unwrap());
        for c in 0..3 {
            assert!(m[c].abs() < 1e-5, "mean {}", m[c]);
            assert!((v[c] - 1.0).abs() < 1e-3, "var {}", v[c]);
        }
    }

    /// Naive reference: torch MaxPool2d(k, s, p) with -inf padding.
    fn naive_pool(x: &Tensor, k: usize, s: usize, p: usize) -> Tensor {
        let (b, c, h, w) = x.dims4().unwrap();
        let v: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
        let ho = (h + 2 * p - k) / s + 1;
        let wo = (w + 2 * p - k) / s + 1;
        let mut out = vec![f32::NEG_INFINITY; b * c * ho * wo];
        for bc in 0..b * c {
            for i in 0..ho {
                for j in 0..wo {
                    let o = &mut out[(bc * ho + i) * wo + j];
                    for di in 0..k {
                        for dj in 0..k {
                            let (y, x) = (
                                (i * s + di) as isize - p as isize,
                                (j * s + dj) as isize - p as isize,
                            );
                            if y >= 0 && x >= 0 && (y as usize) < h && (x as usize) < w {
                                *o = o.max(v[(bc * h + y as usize) * w + x as usize]);
                            }
                        }
                    }
                }
            }
        }
        Tensor::from_vec(out, (b, c, ho, wo), &Device::Cpu).unwrap()
    }

    #[test]
    fn stem_pool_matches_candle_max_pool2d() {
        for (h, w) in [(16usize, 16usize), (17, 12), (112, 112), (7, 9)] {
            let x = randn(&[2, 3, h, w], DType::F32);
            // No padding: equal to candle's own max_pool2d (forward).
            let ours = max_pool2d_padded(&x, 3, 2, 0).unwrap();
            let candle = x.max_pool2d_with_stride(3, 2).unwrap();
            assert_eq!(ours.dims(), candle.dims());
            assert_eq!(max_abs_diff(&ours, &candle), 0.0, "{h}x{w} pad 0");
            // Padding 1 (the stem): candle's max_pool2d on the -inf padded input, and a naive loop.
            let ours = max_pool2d_padded(&x, 3, 2, 1).unwrap();
            let ninf = |d: &[usize]| Tensor::full(f32::NEG_INFINITY, d, &Device::Cpu).unwrap();
            let xp =
                Tensor::cat(&[ninf(&[2, 3, h, 1]), x.clone(), ninf(&[2, 3, h, 1])], 3).unwrap();
            let xp =
                Tensor::cat(&[ninf(&[2, 3, 1, w + 2]), xp, ninf(&[2, 3, 1, w + 2])], 2).unwrap();
            let candle = xp.max_pool2d_with_stride(3, 2).unwrap();
            assert_eq!(ours.dims(), candle.dims());
            assert_eq!(ours.dims(), &[2, 3, (h - 1) / 2 + 1, (w - 1) / 2 + 1]);
            assert_eq!(max_abs_diff(&ours, &candle), 0.0, "{h}x{w} pad 1");
            assert_eq!(max_abs_diff(&ours, &naive_pool(&x, 3, 2, 1)), 0.0);
        }
    }

    #[test]
    fn stem_pool_backward_routes_gradient_to_maxima() {
        let x = Var::from_tensor(&randn(&[1, 2, 9, 8], DType::F32)).unwrap();
        let y = max_pool2d_padded(x.as_tensor(), 3, 2, 1).unwrap();
        let g = y.sum_all().unwrap().backward().unwrap();
        let gx = g.get(&x).unwrap();
        // Random input: no ties, so each output sends exactly 1 to its arg-max.
        let total = gx.sum_all().unwrap().to_scalar::<f32>().unwrap();
        assert!((total - y.elem_count() as f32).abs() < 1e-4);
        let gv: Vec<f32> = gx.flatten_all().unwrap().to_vec1().unwrap();
        let xv: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
        let maxima: std::collections::HashSet<u32> = y
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .map(|v| v.to_bits())
            .collect();
        for (g, v) in gv.iter().zip(&xv) {
            if *g != 0.0 {
                assert!(maxima.contains(&v.to_bits()));
            }
        }
    }

    #[test]
    fn normalise_and_buffers() {
        let x = Tensor::ones((1, 3, 2, 2), DType::F32, &Device::Cpu).unwrap();
        let y = imagenet_normalise(&x).unwrap();
        let v: Vec<f32> = y.mean((0, 2, 3)).unwrap().to_vec1().unwrap();
        for c in 0..3 {
            assert!((v[c] - (1.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c]).abs() < 1e-6);
        }
        let y3 = imagenet_normalise(&x.squeeze(0).unwrap()).unwrap();
        assert_eq!(y3.dims(), &[3, 2, 2]);
        assert!(
            imagenet_normalise(&Tensor::ones((1, 4, 2, 2), DType::F32, &Device::Cpu).unwrap())
                .is_err()
        );
        assert!(is_bn_buffer("backbone.layer1.0.bn1.running_var"));
        assert!(is_bn_buffer("bn1.num_batches_tracked"));
        assert!(!is_bn_buffer("bn1.weight"));
    }
}

//! CPU f32 2-D convolution with a fast backward, as candle custom ops.
//!
//! This module owns [`conv2d`], the convolution of [`crate::model::resnet`]: bias-free, NCHW
//! input, OIHW kernel, square stride and zero padding, dilation 1, groups 1 — what ResNet needs.
//!
//! On the CPU in f32 it runs as a candle [`CustomOp2`] over `(x, w)`:
//!
//! * forward: `im2col(x_b)` (`K = C·kh·kw` rows × `N = Ho·Wo` columns) and one gemm
//!   `y_b (O×N) = W (O×K) · col (K×N)`;
//! * input gradient, stride 1 and a square kernel: the forward path on `dy` with the flipped,
//!   transposed kernel and padding `k − 1 − p` (see [`input_grad_stride1`]); otherwise
//!   `dcol = Wᵀ · dy_b` and `col2im` (the adjoint of im2col) — no naive convolution-transpose;
//! * weight gradient: `dW = Σ_b dy_b · col(x_b)ᵀ`, accumulated by the gemm, one partial sum per
//!   thread.
//!
//! A gradient that nothing needs (the input images of the stem convolution, a frozen kernel) is
//! not computed.
//!
//! Images with small feature maps are put side by side (`K × g·N` column matrices, at least
//! `GEMM_COLS` = 512 columns, e.g. the 4×4 maps of `layer3` at 64 px) so that a gemm is not a few
//! columns wide. The groups of images run on the rayon threads with single-threaded gemms when
//! there are at least as many groups as threads; otherwise (batch 1) one after the other with a
//! multi-threaded gemm. A single 1×1 stride-1 unpadded image skips im2col (it is its own column
//! matrix). The gemms are the `gemm` crate's (the kernels of candle's CPU matmul).
//!
//! The two gradients are computed by two more custom ops ([`Conv2dBwdInput`],
//! [`Conv2dBwdWeight`]) and are returned detached: they are correct tensors but are **not**
//! differentiable again (no second-order gradients through this convolution; candle detaches
//! gradients by default anyway).
//!
//! On other devices (CUDA) or dtypes (f64, bf16/f16 autocast), and for dilation or groups ≠ 1,
//! [`conv2d_with_config`] is candle's own `Tensor::conv2d_with_algo`, unchanged.
use std::borrow::Cow;

use candle_core::{bail, CpuStorage, CustomOp2, DType, Layout, Result, Shape, Tensor};
use candle_nn::Conv2dConfig;
use gemm::Parallelism;
use rayon::prelude::*;

use super::kernel_util::{cpu_fwd, Input};

/// Bias-free 2-D convolution of `x` `(B, C, H, W)` with `w` `(O, C, kh, kw)`, `stride` and zero
/// `padding` on each side (dilation 1, groups 1); output `(B, O, Ho, Wo)`,
/// `Ho = (H + 2·padding − kh) / stride + 1`.
///
/// CPU f32: im2col + gemm custom op with an im2col/col2im backward (see the module docs);
/// anything else: candle's `Tensor::conv2d`. (The tests' shorthand for
/// [`conv2d_with_config`].)
#[cfg(test)]
pub fn conv2d(x: &Tensor, w: &Tensor, stride: usize, padding: usize) -> Result<Tensor> {
    let cfg = Conv2dConfig {
        padding,
        stride,
        ..Default::default()
    };
    conv2d_with_config(x, w, &cfg)
}

/// Bias-free 2-D convolution with a candle-nn [`Conv2dConfig`]: the custom op for CPU f32 with dilation 1 and
/// groups 1; otherwise exactly what `candle_nn::Conv2d` (no bias) does, `conv2d_with_algo` with
/// every field of `cfg`.
pub fn conv2d_with_config(x: &Tensor, w: &Tensor, cfg: &Conv2dConfig) -> Result<Tensor> {
    if x.device().is_cpu()
        && x.dtype() == DType::F32
        && w.dtype() == DType::F32
        && cfg.dilation == 1
        && cfg.groups == 1
    {
        x.apply_op2(
            w,
            Conv2dF32 {
                stride: cfg.stride,
                padding: cfg.padding,
            },
        )
    } else {
        x.conv2d_with_algo(
            w,
            cfg.padding,
            cfg.stride,
            cfg.dilation,
            cfg.groups,
            cfg.cudnn_fwd_algo,
        )
    }
}

/// Sizes of one convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Geom {
    b: usize,
    c: usize,
    h: usize,
    w: usize,
    o: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    pad: usize,
    ho: usize,
    wo: usize,
}

impl Geom {
    fn new(
        (b, c, h, w): (usize, usize, usize, usize),
        (o, c2, kh, kw): (usize, usize, usize, usize),
        stride: usize,
        pad: usize,
    ) -> Result<Self> {
        if c != c2 {
            bail!("conv2d: input has {c} channels but the kernel expects {c2}");
        }
        if stride == 0 {
            bail!("conv2d: stride must be ≥ 1");
        }
        if c == 0 || h == 0 || w == 0 || o == 0 || kh == 0 || kw == 0 {
            bail!("conv2d: empty input ({c}×{h}×{w}) or kernel ({o}×{c2}×{kh}×{kw})");
        }
        if h + 2 * pad < kh || w + 2 * pad < kw {
            bail!("conv2d: input {h}×{w} with padding {pad} is smaller than the kernel {kh}×{kw}");
        }
        Ok(Self {
            b,
            c,
            h,
            w,
            o,
            kh,
            kw,
            stride,
            pad,
            ho: (h + 2 * pad - kh) / stride + 1,
            wo: (w + 2 * pad - kw) / stride + 1,
        })
    }

    /// Rows of the column matrix (`C·kh·kw`).
    fn k(&self) -> usize {
        self.c * self.kh * self.kw
    }

    /// Output pixels per image (`Ho·Wo`), the columns of the column matrix.
    fn n(&self) -> usize {
        self.ho * self.wo
    }

    /// Elements of one input image.
    fn in_len(&self) -> usize {
        self.c * self.h * self.w
    }

    /// Elements of one output image.
    fn out_len(&self) -> usize {
        self.o * self.n()
    }

    /// A 1×1 stride-1 unpadded convolution: the image is its own column matrix.
    fn pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.stride == 1 && self.pad == 0
    }

    /// Output columns `ow0..ow1` whose input column `ow·stride + j − pad` lies in the image.
    fn valid_cols(&self, j: usize) -> (usize, usize) {
        Self::valid_range(j, self.stride, self.pad, self.w, self.wo)
    }

    /// Output rows whose input row `oh·stride + i − pad` lies in the image.
    fn valid_rows(&self, i: usize) -> (usize, usize) {
        Self::valid_range(i, self.stride, self.pad, self.h, self.ho)
    }

    fn valid_range(k: usize, s: usize, p: usize, len: usize, out: usize) -> (usize, usize) {
        // o·s + k ≥ p and o·s + k < len + p.
        let hi = if len + p > k {
            (len + p - k).div_ceil(s).min(out)
        } else {
            0
        };
        let lo = if p > k { (p - k).div_ceil(s) } else { 0 };
        (lo.min(hi), hi)
    }
}

/// The elements of an f32 CPU storage under `l`, contiguous (borrowed when they already are).
pub(crate) fn f32_data<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<Cow<'a, [f32]>> {
    let data = match s {
        CpuStorage::F32(v) => v.as_slice(),
        _ => bail!("{op}: expected an f32 tensor"),
    };
    if let Some((start, end)) = l.contiguous_offsets() {
        return match data.get(start..end) {
            Some(d) => Ok(Cow::Borrowed(d)),
            None => bail!("{op}: layout {l:?} is out of the storage's bounds"),
        };
    }
    let dims = l.dims();
    let strides = l.stride();
    let count = l.shape().elem_count();
    let mut out = Vec::with_capacity(count);
    let mut index = vec![0usize; dims.len()];
    let mut offset = l.start_offset();
    for _ in 0..count {
        match data.get(offset) {
            Some(v) => out.push(*v),
            None => bail!("{op}: layout {l:?} is out of the storage's bounds"),
        }
        for d in (0..dims.len()).rev() {
            index[d] += 1;
            offset += strides[d];
            if index[d] < dims[d] {
                break;
            }
            offset -= strides[d] * dims[d];
            index[d] = 0;
        }
    }
    Ok(Cow::Owned(out))
}

/// Writes the column matrix of one image `x` (`C×H×W`) for the output rows `rows` into `col`
/// (`K` rows of `rows.len()·Wo` columns, row `r` starting at `r·ld`): row `(c·kh + i)·kw + j`,
/// column `(oh − rows.start)·Wo + ow` holds `x[c, oh·s + i − p, ow·s + j − p]` (0 outside the
/// image).
fn im2col(g: &Geom, x: &[f32], col: &mut [f32], ld: usize, rows: (usize, usize)) {
    let (wo, s, p) = (g.wo, g.stride, g.pad);
    let (r0, r1) = rows;
    let nt = (r1 - r0) * wo;
    for c in 0..g.c {
        let xc = &x[c * g.h * g.w..(c + 1) * g.h * g.w];
        for i in 0..g.kh {
            let (oh0, oh1) = g.valid_rows(i);
            let (oh0, oh1) = (oh0.clamp(r0, r1), oh1.clamp(r0, r1));
            for j in 0..g.kw {
                let (ow0, ow1) = g.valid_cols(j);
                let r = (c * g.kh + i) * g.kw + j;
                let row = &mut col[r * ld..r * ld + nt];
                row[..(oh0 - r0) * wo].fill(0.0);
                row[(oh1.max(oh0) - r0) * wo..].fill(0.0);
                for oh in oh0..oh1 {
                    let dst = &mut row[(oh - r0) * wo..(oh - r0 + 1) * wo];
                    let ih = oh * s + i - p;
                    let src = &xc[ih * g.w..(ih + 1) * g.w];
                    dst[..ow0].fill(0.0);
                    dst[ow1..].fill(0.0);
                    if ow0 < ow1 {
                        let iw0 = ow0 * s + j - p;
                        if s == 1 {
                            dst[ow0..ow1].copy_from_slice(&src[iw0..iw0 + (ow1 - ow0)]);
                        } else {
                            for (d, v) in dst[ow0..ow1].iter_mut().zip(src[iw0..].iter().step_by(s))
                            {
                                *d = *v;
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Elements of a column-matrix tile that should stay in the L2 cache (512 KB of f32) while the
/// gemm packs it.
const TILE_ELEMS: usize = 128 * 1024;

/// Output rows per column tile of one image: the column matrix of a large image (`K × N` floats,
/// 7 MB for `layer1` at 224 px) is built and multiplied a few output rows at a time, so that
/// im2col writes it into the cache and the gemm reads it from there. At least 256 columns per
/// tile; one tile (all `Ho` rows) when that is nearly the whole image.
fn tile_rows(g: &Geom) -> usize {
    let cols = (TILE_ELEMS / g.k().max(1)).max(256);
    let rows = cols.div_ceil(g.wo.max(1)).max(1);
    if rows * 3 / 2 >= g.ho {
        g.ho
    } else {
        rows
    }
}

/// Tiles `(first row, end row)` of [`tile_rows`] rows covering `0..Ho`.
fn row_tiles(g: &Geom) -> impl Iterator<Item = (usize, usize)> {
    let (t, ho) = (tile_rows(g), g.ho);
    (0..ho.div_ceil(t)).map(move |i| (i * t, ((i + 1) * t).min(ho)))
}

/// The adjoint of [`im2col`]: adds every entry of `col` (same layout) to the input pixel it was
/// read from in `x` (`C×H×W`, accumulated, not cleared).
fn col2im(g: &Geom, col: &[f32], ld: usize, x: &mut [f32]) {
    let (wo, s, p) = (g.wo, g.stride, g.pad);
    for c in 0..g.c {
        let xc = &mut x[c * g.h * g.w..(c + 1) * g.h * g.w];
        for i in 0..g.kh {
            let (oh0, oh1) = g.valid_rows(i);
            for j in 0..g.kw {
                let (ow0, ow1) = g.valid_cols(j);
                if ow0 >= ow1 {
                    continue;
                }
                let r = (c * g.kh + i) * g.kw + j;
                let row = &col[r * ld..r * ld + g.n()];
                for oh in oh0..oh1 {
                    let src = &row[oh * wo + ow0..oh * wo + ow1];
                    let ih = oh * s + i - p;
                    let iw0 = ow0 * s + j - p;
                    let dst = &mut xc[ih * g.w..(ih + 1) * g.w];
                    if s == 1 {
                        for (d, v) in dst[iw0..iw0 + src.len()].iter_mut().zip(src) {
                            *d += *v;
                        }
                    } else {
                        for (d, v) in dst[iw0..].iter_mut().step_by(s).zip(src) {
                            *d += *v;
                        }
                    }
                }
            }
        }
    }
}

/// Copies `imgs` consecutive `rows × n` images side by side into `dst` (`rows × imgs·n`).
fn gather_group(src: &[f32], rows: usize, n: usize, imgs: usize, dst: &mut [f32]) {
    let ld = imgs * n;
    for t in 0..imgs {
        for r in 0..rows {
            let from = (t * rows + r) * n;
            dst[r * ld + t * n..r * ld + (t + 1) * n].copy_from_slice(&src[from..from + n]);
        }
    }
}

/// The inverse of [`gather_group`].
fn scatter_group(src: &[f32], rows: usize, n: usize, imgs: usize, dst: &mut [f32]) {
    let ld = imgs * n;
    for t in 0..imgs {
        for r in 0..rows {
            let to = (t * rows + r) * n;
            dst[to..to + n].copy_from_slice(&src[r * ld + t * n..r * ld + (t + 1) * n]);
        }
    }
}

/// A read-only strided matrix operand of [`gemm`].
#[derive(Clone, Copy)]
struct Mat<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    row_stride: usize,
    col_stride: usize,
}

impl<'a> Mat<'a> {
    /// Row-major `rows × cols`.
    fn rows(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            row_stride: cols,
            col_stride: 1,
        }
    }

    /// The transpose (same data).
    fn t(self) -> Self {
        Self {
            data: self.data,
            rows: self.cols,
            cols: self.rows,
            row_stride: self.col_stride,
            col_stride: self.row_stride,
        }
    }

    /// Whether every element lies inside `data`.
    fn in_bounds(&self) -> bool {
        self.rows == 0
            || self.cols == 0
            || (self.rows - 1) * self.row_stride + (self.cols - 1) * self.col_stride
                < self.data.len()
    }
}

/// `dst (m×n, row-major) = [dst +] lhs (m×k) · rhs (k×n)` with the `gemm` crate.
fn gemm(dst: &mut [f32], accumulate: bool, lhs: Mat, rhs: Mat, par: Parallelism) -> Result<()> {
    let n = rhs.cols;
    if dst.len() != lhs.rows * n {
        bail!(
            "conv2d gemm: {}×{n} result into {} elements",
            lhs.rows,
            dst.len()
        );
    }
    gemm_strided(dst, n, accumulate, lhs, rhs, par)
}

/// [`gemm`] into `m` rows of `dst` that start `dst_rs` elements apart.
fn gemm_strided(
    dst: &mut [f32],
    dst_rs: usize,
    accumulate: bool,
    lhs: Mat,
    rhs: Mat,
    par: Parallelism,
) -> Result<()> {
    let (m, k, n) = (lhs.rows, lhs.cols, rhs.cols);
    let dst_ok = m == 0 || n == 0 || (dst_rs >= n && (m - 1) * dst_rs + n <= dst.len());
    if rhs.rows != k || !dst_ok || !lhs.in_bounds() || !rhs.in_bounds() {
        bail!(
            "conv2d gemm: bad operands {m}×{k} · {}×{n} into {} elements",
            rhs.rows,
            dst.len()
        );
    }
    if m == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        if !accumulate {
            for r in 0..m {
                dst[r * dst_rs..r * dst_rs + n].fill(0.0);
            }
        }
        return Ok(());
    }
    // SAFETY: the shapes agree and every element addressed by the strides lies inside the
    // slices (checked above); `dst` is exclusively borrowed and does not alias the inputs.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.col_stride as isize,
            lhs.row_stride as isize,
            rhs.data.as_ptr(),
            rhs.col_stride as isize,
            rhs.row_stride as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        )
    }
    Ok(())
}

/// Columns a group of images should give the gemms at least (small feature maps are batched
/// together so that the matrices are not a few columns wide).
const GEMM_COLS: usize = 512;

/// How a batch is cut into groups of consecutive images, each group one gemm.
#[derive(Debug, Clone, Copy)]
struct Plan {
    /// Images per group (the last group may have fewer).
    group: usize,
    /// Number of groups.
    groups: usize,
    /// Groups run on the rayon threads with single-threaded gemms; otherwise one after the other
    /// with a multi-threaded gemm.
    parallel: bool,
}

impl Plan {
    fn new(b: usize, n: usize) -> Self {
        let threads = rayon::current_num_threads().max(1);
        let per_thread = b.div_ceil(threads).max(1);
        let group = GEMM_COLS.div_ceil(n.max(1)).clamp(1, per_thread);
        let groups = b.div_ceil(group);
        Self {
            group,
            groups,
            parallel: threads > 1 && groups >= threads,
        }
    }

    /// The gemm parallelism inside one group.
    fn gemm_parallelism(&self) -> Parallelism {
        match rayon::current_num_threads() {
            n if n > 1 && !self.parallel => Parallelism::Rayon(n),
            _ => Parallelism::None,
        }
    }
}

/// Per-thread work buffers.
#[derive(Default)]
struct Scratch {
    col: Vec<f32>,
    tmp: Vec<f32>,
}

thread_local! {
    /// Each thread's [`Scratch`], kept between convolutions: every op would otherwise zero (and
    /// page-fault in) megabytes of buffers that im2col and the gemm then overwrite.
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::default();
}

/// Runs `f` with this thread's scratch buffers, at least `(col, tmp)` elements long (a fresh
/// pair if they are in use further up this thread's stack).
fn with_scratch<R>((col, tmp): (usize, usize), f: impl FnOnce(&mut Scratch) -> R) -> R {
    let grow = |s: &mut Scratch| {
        if s.col.len() < col {
            s.col.resize(col, 0.0);
        }
        if s.tmp.len() < tmp {
            s.tmp.resize(tmp, 0.0);
        }
    };
    SCRATCH.with(|cell| match cell.try_borrow_mut() {
        Ok(mut s) => {
            grow(&mut s);
            f(&mut s)
        }
        Err(_) => {
            let mut s = Scratch::default();
            grow(&mut s);
            f(&mut s)
        }
    })
}

/// Runs `f(first_image, out_group, scratch, parallelism)` for every group of `plan`, `out`
/// being cut into groups of `plan.group` images of `img_len` elements.
fn for_each_group<F>(
    plan: &Plan,
    out: &mut [f32],
    img_len: usize,
    scratch: (usize, usize),
    f: F,
) -> Result<()>
where
    F: Fn(usize, &mut [f32], &mut Scratch, Parallelism) -> Result<()> + Sync,
{
    if out.is_empty() || img_len == 0 {
        return Ok(());
    }
    let chunk = plan.group * img_len;
    let par = plan.gemm_parallelism();
    if plan.parallel {
        out.par_chunks_mut(chunk)
            .enumerate()
            .try_for_each(|(i, o)| with_scratch(scratch, |s| f(i * plan.group, o, s, par)))
    } else {
        with_scratch(scratch, |s| {
            out.chunks_mut(chunk)
                .enumerate()
                .try_for_each(|(i, o)| f(i * plan.group, o, s, par))
        })
    }
}

/// Column-matrix scratch elements for `plan`: a tile of one image, or a whole group.
fn col_scratch(g: &Geom, plan: &Plan) -> usize {
    if plan.group == 1 {
        g.k() * tile_rows(g) * g.wo
    } else {
        g.k() * plan.group * g.n()
    }
}

/// The four dimensions of a rank-4 layout (shared with `model::batchnorm`'s ops).
pub(super) fn dims4(l: &Layout, op: &str) -> Result<(usize, usize, usize, usize)> {
    match l.dims() {
        &[a, b, c, d] => Ok((a, b, c, d)),
        d => bail!("{op}: expected a rank-4 tensor, got shape {d:?}"),
    }
}

/// `y = conv(x, w)` for the sizes `g`: im2col + one gemm per group of images (see the module
/// docs). `x` is `B×C×H×W`, `w` is `O×C×kh×kw`, both contiguous.
fn forward(g: &Geom, x: &[f32], w: &[f32]) -> Result<Vec<f32>> {
    let (k, n, o) = (g.k(), g.n(), g.o);
    let (in_len, out_len) = (g.in_len(), g.out_len());
    let wm = Mat::rows(w, o, k);
    let plan = Plan::new(g.b, n);
    let cols = plan.group * n;
    let scratch = (
        col_scratch(g, &plan),
        if plan.group > 1 { o * cols } else { 0 },
    );
    let mut y = vec![0f32; g.b * out_len];
    for_each_group(&plan, &mut y, out_len, scratch, |b0, yg, s, par| {
        let imgs = yg.len() / out_len;
        let xs = &x[b0 * in_len..(b0 + imgs) * in_len];
        if imgs == 1 && g.pointwise() {
            return gemm(yg, false, wm, Mat::rows(xs, k, n), par);
        }
        if imgs == 1 {
            for (r0, r1) in row_tiles(g) {
                let nt = (r1 - r0) * g.wo;
                let col = &mut s.col[..k * nt];
                im2col(g, xs, col, nt, (r0, r1));
                let dst = &mut yg[r0 * g.wo..];
                gemm_strided(dst, n, false, wm, Mat::rows(col, k, nt), par)?;
            }
            return Ok(());
        }
        let ld = imgs * n;
        let col = &mut s.col[..k * ld];
        for t in 0..imgs {
            im2col(
                g,
                &xs[t * in_len..(t + 1) * in_len],
                &mut col[t * n..],
                ld,
                (0, g.ho),
            );
        }
        let tmp = &mut s.tmp[..o * ld];
        gemm(tmp, false, wm, Mat::rows(col, k, ld), par)?;
        scatter_group(tmp, o, n, imgs, yg);
        Ok(())
    })?;
    Ok(y)
}

/// The forward convolution `(x, w) → y` (CPU f32); see [`conv2d`].
#[derive(Debug, Clone, Copy)]
struct Conv2dF32 {
    stride: usize,
    padding: usize,
}

impl CustomOp2 for Conv2dF32 {
    fn name(&self) -> &'static str {
        "fram-conv2d"
    }

    cpu_fwd!(2);

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (_, _, h, wd) = x.dims4()?;
        let (_, _, kh, kw) = w.dims4()?;
        // A side that needs no gradient (the input images, a frozen kernel) gets none computed.
        let dx = if x.track_op() {
            Some(grad.apply_op2_no_bwd(
                w,
                &Conv2dBwdInput {
                    stride: self.stride,
                    padding: self.padding,
                    h,
                    w: wd,
                },
            )?)
        } else {
            None
        };
        let dw = if w.track_op() {
            Some(x.apply_op2_no_bwd(
                grad,
                &Conv2dBwdWeight {
                    stride: self.stride,
                    padding: self.padding,
                    kh,
                    kw,
                },
            )?)
        } else {
            None
        };
        Ok((dx, dw))
    }
}

impl Conv2dF32 {
    /// The CPU kernel behind `cpu_fwd` (see [`cpu_fwd!`]).
    fn fwd(&self, [(s1, l1), (s2, l2)]: [Input; 2]) -> Result<(CpuStorage, Shape)> {
        let op = self.name();
        let g = Geom::new(dims4(l1, op)?, dims4(l2, op)?, self.stride, self.padding)?;
        let x = f32_data(s1, l1, op)?;
        let w = f32_data(s2, l2, op)?;
        let y = forward(&g, &x, &w)?;
        Ok((CpuStorage::F32(y), Shape::from((g.b, g.o, g.ho, g.wo))))
    }
}

/// Input gradient `(dy, w) → dx` of the convolution (CPU f32): `col2im(Wᵀ · dy_b)` per image.
/// Not differentiable.
#[derive(Debug, Clone, Copy)]
pub struct Conv2dBwdInput {
    stride: usize,
    padding: usize,
    /// Input height (not determined by the output height when the stride is > 1).
    h: usize,
    /// Input width.
    w: usize,
}

impl CustomOp2 for Conv2dBwdInput {
    fn name(&self) -> &'static str {
        "fram-conv2d-bwd-input"
    }

    cpu_fwd!(2);
}

impl Conv2dBwdInput {
    /// The CPU kernel behind `cpu_fwd` (see [`cpu_fwd!`]).
    fn fwd(&self, [(s1, l1), (s2, l2)]: [Input; 2]) -> Result<(CpuStorage, Shape)> {
        let op = self.name();
        let (b, o, ho, wo) = dims4(l1, op)?;
        let wdims = dims4(l2, op)?;
        if wdims.0 != o {
            bail!("{op}: gradient has {o} channels, kernel {wdims:?}");
        }
        let g = Geom::new(
            (b, wdims.1, self.h, self.w),
            wdims,
            self.stride,
            self.padding,
        )?;
        if (g.ho, g.wo) != (ho, wo) {
            bail!(
                "{op}: gradient is {ho}×{wo}, the convolution gives {}×{}",
                g.ho,
                g.wo
            );
        }
        let dy = f32_data(s1, l1, op)?;
        let w = f32_data(s2, l2, op)?;
        if g.stride == 1 && g.kh == g.kw && g.pad < g.kh {
            let dx = input_grad_stride1(&g, &dy, &w)?;
            return Ok((CpuStorage::F32(dx), Shape::from((g.b, g.c, g.h, g.w))));
        }
        let (k, n, o) = (g.k(), g.n(), g.o);
        let (in_len, out_len) = (g.in_len(), g.out_len());
        let wt = Mat::rows(&w, o, k).t();
        let plan = Plan::new(g.b, n);
        let cols = plan.group * n;
        let scratch = (k * cols, if plan.group > 1 { o * cols } else { 0 });
        let mut dx = vec![0f32; g.b * in_len];
        for_each_group(&plan, &mut dx, in_len, scratch, |b0, dxg, s, par| {
            let imgs = dxg.len() / in_len;
            let dys = &dy[b0 * out_len..(b0 + imgs) * out_len];
            let ld = imgs * n;
            let Scratch { col, tmp } = s;
            let dyg = if imgs == 1 {
                Mat::rows(dys, o, n)
            } else {
                let tmp = &mut tmp[..o * ld];
                gather_group(dys, o, n, imgs, tmp);
                Mat::rows(tmp, o, ld)
            };
            if imgs == 1 && g.pointwise() {
                return gemm(dxg, false, wt, dyg, par);
            }
            let dcol = &mut col[..k * ld];
            gemm(dcol, false, wt, dyg, par)?;
            for t in 0..imgs {
                col2im(
                    &g,
                    &dcol[t * n..],
                    ld,
                    &mut dxg[t * in_len..(t + 1) * in_len],
                );
            }
            Ok(())
        })?;
        Ok((CpuStorage::F32(dx), Shape::from((g.b, g.c, g.h, g.w))))
    }
}

/// The input gradient of a stride-1 convolution with a square kernel as a forward one:
/// `dx = conv(dy, w̃)` with the flipped, transposed kernel `w̃[c, o, i, j] = w[o, c, k−1−i, k−1−j]`
/// and padding `k − 1 − p`. Its gemm runs over `O·k²` (the forward's shape) instead of `O`, and
/// im2col replaces the scattered adds of col2im. For the 64-channel 3×3 convolutions of `layer1`
/// (batch 16 at 224 px) the input gradient took 1.7× the forward's time through col2im and
/// 0.9× this way (one training step, the ops timed in place).
fn input_grad_stride1(g: &Geom, dy: &[f32], w: &[f32]) -> Result<Vec<f32>> {
    let k = g.kh;
    let mut wt = vec![0f32; g.c * g.o * k * k];
    for o in 0..g.o {
        for c in 0..g.c {
            for i in 0..k {
                for j in 0..k {
                    wt[((c * g.o + o) * k + i) * k + j] =
                        w[((o * g.c + c) * k + (k - 1 - i)) * k + (k - 1 - j)];
                }
            }
        }
    }
    let gt = Geom::new((g.b, g.o, g.ho, g.wo), (g.c, g.o, k, k), 1, k - 1 - g.pad)?;
    if (gt.ho, gt.wo) != (g.h, g.w) {
        bail!(
            "conv2d input gradient: the transposed convolution gives {}×{}, the input is {}×{}",
            gt.ho,
            gt.wo,
            g.h,
            g.w
        );
    }
    forward(&gt, dy, &wt)
}

/// Weight gradient `(x, dy) → dw` of the convolution (CPU f32): `Σ_b dy_b · im2col(x_b)ᵀ`.
/// Not differentiable.
#[derive(Debug, Clone, Copy)]
pub struct Conv2dBwdWeight {
    stride: usize,
    padding: usize,
    kh: usize,
    kw: usize,
}

impl CustomOp2 for Conv2dBwdWeight {
    fn name(&self) -> &'static str {
        "fram-conv2d-bwd-weight"
    }

    cpu_fwd!(2);
}

impl Conv2dBwdWeight {
    /// The CPU kernel behind `cpu_fwd` (see [`cpu_fwd!`]).
    fn fwd(&self, [(s1, l1), (s2, l2)]: [Input; 2]) -> Result<(CpuStorage, Shape)> {
        let op = self.name();
        let xdims = dims4(l1, op)?;
        let (b, o, ho, wo) = dims4(l2, op)?;
        let g = Geom::new(
            xdims,
            (o, xdims.1, self.kh, self.kw),
            self.stride,
            self.padding,
        )?;
        if (b, g.ho, g.wo) != (g.b, ho, wo) {
            bail!(
                "{op}: gradient {:?} does not match input {xdims:?}",
                l2.dims()
            );
        }
        let x = f32_data(s1, l1, op)?;
        let dy = f32_data(s2, l2, op)?;
        let (k, n) = (g.k(), g.n());
        let (in_len, out_len) = (g.in_len(), g.out_len());
        let plan = Plan::new(g.b, n);
        let par = plan.gemm_parallelism();
        let cols = plan.group * n;
        // One partial sum per thread, over a run of consecutive groups.
        let chunks = if plan.parallel {
            rayon::current_num_threads().clamp(1, plan.groups)
        } else {
            1
        };
        let per_chunk = plan.groups.div_ceil(chunks).max(1);
        let partial_sum = |chunk: usize, dw: &mut [f32], s: &mut Scratch| -> Result<()> {
            let groups = chunk * per_chunk..((chunk + 1) * per_chunk).min(plan.groups);
            for (step, grp) in groups.enumerate() {
                let b0 = grp * plan.group;
                let imgs = plan.group.min(g.b - b0);
                let xs = &x[b0 * in_len..(b0 + imgs) * in_len];
                let dys = &dy[b0 * out_len..(b0 + imgs) * out_len];
                let ld = imgs * n;
                if imgs == 1 && !g.pointwise() {
                    // dW += dy[:, tile] · col(tile)ᵀ, one tile of output rows at a time.
                    for (ti, (r0, r1)) in row_tiles(&g).enumerate() {
                        let nt = (r1 - r0) * g.wo;
                        let col = &mut s.col[..k * nt];
                        im2col(&g, xs, col, nt, (r0, r1));
                        let dyt = Mat {
                            data: &dys[r0 * g.wo..],
                            rows: o,
                            cols: nt,
                            row_stride: n,
                            col_stride: 1,
                        };
                        gemm(dw, step > 0 || ti > 0, dyt, Mat::rows(col, k, nt).t(), par)?;
                    }
                    continue;
                }
                let colt = if imgs == 1 && g.pointwise() {
                    Mat::rows(xs, k, n).t()
                } else {
                    let col = &mut s.col[..k * ld];
                    for t in 0..imgs {
                        let x1 = &xs[t * in_len..(t + 1) * in_len];
                        im2col(&g, x1, &mut col[t * n..], ld, (0, g.ho));
                    }
                    Mat::rows(col, k, ld).t()
                };
                let dyg = if imgs == 1 {
                    Mat::rows(dys, o, n)
                } else {
                    let tmp = &mut s.tmp[..o * ld];
                    gather_group(dys, o, n, imgs, tmp);
                    Mat::rows(tmp, o, ld)
                };
                gemm(dw, step > 0, dyg, colt, par)?;
            }
            Ok(())
        };
        let partial = |chunk: usize| -> Result<Vec<f32>> {
            let mut dw = vec![0f32; o * k];
            let sizes = (
                col_scratch(&g, &plan),
                if plan.group > 1 { o * cols } else { 0 },
            );
            with_scratch(sizes, |s| partial_sum(chunk, &mut dw, s))?;
            Ok(dw)
        };
        let mut parts = (0..chunks)
            .into_par_iter()
            .map(partial)
            .collect::<Result<Vec<_>>>()?
            .into_iter();
        let mut dw = parts.next().unwrap_or_else(|| vec![0f32; o * k]);
        for p in parts {
            for (d, v) in dw.iter_mut().zip(&p) {
                *d += *v;
            }
        }
        Ok((CpuStorage::F32(dw), Shape::from((o, g.c, g.kh, g.kw))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    use crate::testutil::{check_gradient, dot, grads_of_sq, narrowed, randn, rel_err, values};

    /// Direct-loop (f64) gradients of `Σ conv2d(x, w) · r` with respect to `x` and `w`.
    fn naive_grads(x: &Tensor, w: &Tensor, r: &Tensor, s: usize, p: usize) -> (Tensor, Tensor) {
        let (b, c, h, wd) = x.dims4().unwrap();
        let (o, _, kh, kw) = w.dims4().unwrap();
        let (_, _, ho, wo) = r.dims4().unwrap();
        let (xv, wv, rv) = (values(x), values(w), values(r));
        let mut dx = vec![0f64; xv.len()];
        let mut dw = vec![0f64; wv.len()];
        for bi in 0..b {
            for oi in 0..o {
                for oh in 0..ho {
                    for ow in 0..wo {
                        let g = rv[((bi * o + oi) * ho + oh) * wo + ow];
                        for ci in 0..c {
                            for i in 0..kh {
                                for j in 0..kw {
                                    let (ih, iw) = (oh * s + i, ow * s + j);
                                    if ih < p || iw < p || ih - p >= h || iw - p >= wd {
                                        continue;
                                    }
                                    let xi = ((bi * c + ci) * h + ih - p) * wd + iw - p;
                                    let wi = ((oi * c + ci) * kh + i) * kw + j;
                                    dx[xi] += g * wv[wi];
                                    dw[wi] += g * xv[xi];
                                }
                            }
                        }
                    }
                }
            }
        }
        let t = |v: Vec<f64>, d: &[usize]| {
            Tensor::from_vec(v, d, &Device::Cpu)
                .unwrap()
                .to_dtype(DType::F32)
                .unwrap()
        };
        (t(dx, x.dims()), t(dw, w.dims()))
    }

    /// Values against candle's conv2d; both gradients against direct loops and, where candle's
    /// conv2d backward works, against it.
    fn check(x: &Tensor, w: &Tensor, stride: usize, padding: usize) {
        let tag = format!(
            "x {:?} w {:?} stride {stride} pad {padding} contiguous {}",
            x.dims(),
            w.dims(),
            x.is_contiguous()
        );
        let ours = conv2d(x, w, stride, padding).unwrap();
        let theirs = x.conv2d(w, padding, stride, 1, 1).unwrap();
        assert_eq!(ours.dims(), theirs.dims(), "{tag}");
        let e = rel_err(&ours, &theirs);
        assert!(e < 1e-4, "{tag}: forward rel err {e}");

        let xv = Var::from_tensor(&x.contiguous().unwrap()).unwrap();
        let wv = Var::from_tensor(w).unwrap();
        let r = randn(theirs.dims());
        // The same (possibly non-contiguous) view of the variable as the original input.
        let xin = if x.is_contiguous() {
            xv.as_tensor().clone()
        } else {
            // Rebuild the non-contiguity: transpose the spatial axes twice around a copy.
            xv.as_tensor()
                .transpose(2, 3)
                .unwrap()
                .contiguous()
                .unwrap()
                .transpose(2, 3)
                .unwrap()
        };
        let grads = |f: &dyn Fn(&Tensor, &Tensor) -> Result<Tensor>| -> Result<(Tensor, Tensor)> {
            let y = f(&xin, wv.as_tensor())?;
            let g = (y * &r)?.sum_all()?.backward()?;
            Ok((
                g.get(xv.as_tensor()).unwrap().clone(),
                g.get(wv.as_tensor()).unwrap().clone(),
            ))
        };
        let (dx1, dw1) = grads(&|x, w| conv2d(x, w, stride, padding)).unwrap();
        let (dx0, dw0) = naive_grads(x, w, &r, stride, padding);
        let e = rel_err(&dx1, &dx0);
        assert!(e < 1e-4, "{tag}: dx rel err {e} (direct loops)");
        let e = rel_err(&dw1, &dw0);
        assert!(e < 1e-4, "{tag}: dw rel err {e} (direct loops)");
        // candle 0.11's conv2d backward takes the conv-transpose output padding of the height for
        // both axes, so it fails when H and W differ in parity modulo the stride.
        if let Ok((dx0, dw0)) = grads(&|x, w| x.conv2d(w, padding, stride, 1, 1)) {
            let e = rel_err(&dx1, &dx0);
            assert!(e < 1e-4, "{tag}: dx rel err {e} (candle)");
            let e = rel_err(&dw1, &dw0);
            assert!(e < 1e-4, "{tag}: dw rel err {e} (candle)");
        }
    }

    #[test]
    fn large_images_are_convolved_in_row_tiles() {
        // (batch, c_in, c_out, h, w, k, stride, padding): K = 9 puts ~14.5k columns in a tile.
        for (b, c, o, h, w, k, s, p) in [(2, 1, 2, 360, 64, 3, 1, 1), (1, 1, 3, 400, 256, 3, 2, 1)]
        {
            let g = Geom::new((b, c, h, w), (o, c, k, k), s, p).unwrap();
            let tiles: Vec<_> = row_tiles(&g).collect();
            assert!(tiles.len() >= 2, "{tiles:?}");
            assert_eq!((tiles[0].0, tiles.last().unwrap().1), (0, g.ho));
            check(&randn(&[b, c, h, w]), &randn(&[o, c, k, k]), s, p);
        }
    }

    #[test]
    fn matches_candle_conv2d_values_and_gradients() {
        // (batch, c_in, c_out, h, w, k, stride, padding)
        let cases = [
            (1, 3, 5, 13, 11, 7, 2, 3),
            (3, 3, 4, 13, 11, 7, 2, 3),
            (3, 5, 7, 13, 11, 3, 1, 1),
            (1, 5, 7, 13, 11, 3, 2, 1),
            (3, 6, 9, 12, 9, 3, 2, 1),
            (3, 5, 3, 9, 10, 3, 1, 0),
            (1, 5, 3, 9, 10, 3, 2, 0),
            (3, 7, 10, 13, 11, 1, 1, 0),
            (1, 7, 10, 13, 11, 1, 2, 0),
            (3, 7, 10, 13, 11, 1, 1, 1),
            (3, 4, 6, 5, 6, 3, 1, 3),
            (1, 2, 3, 4, 3, 7, 1, 3),
            (3, 2, 3, 6, 7, 7, 2, 3),
            (3, 17, 9, 8, 8, 3, 1, 1),
        ];
        for (b, c, o, h, w, k, s, p) in cases {
            let x = randn(&[b, c, h, w]);
            let wt = randn(&[o, c, k, k]);
            check(&x, &wt, s, p);
        }
    }

    #[test]
    fn non_contiguous_inputs() {
        // A transposed view (spatial axes swapped back: shape (B, C, H, W), strides permuted).
        let x = randn(&[3, 5, 11, 13]).transpose(2, 3).unwrap();
        assert!(!x.is_contiguous());
        let w = randn(&[4, 5, 3, 3]);
        check(&x, &w, 1, 1);
        check(&x, &w, 2, 1);
        let w1 = randn(&[6, 5, 1, 1]);
        check(&x, &w1, 1, 0);

        // A narrowed input (offset and gaps), forward only against candle.
        let big = randn(&[4, 9, 15, 14]);
        let x = narrowed(&big, &[(0, 1, 3), (1, 2, 5), (3, 1, 11)]);
        assert!(!x.is_contiguous());
        for (w, s, p) in [(&w, 2, 1), (&w1, 1, 0)] {
            let ours = conv2d(&x, w, s, p).unwrap();
            let theirs = x.conv2d(w, p, s, 1, 1).unwrap();
            assert!(rel_err(&ours, &theirs) < 1e-4);
        }
        // Gradient through a narrow: candle's narrow backward pads dx back to `big`.
        let bv = Var::from_tensor(&big).unwrap();
        let wv = Var::from_tensor(&w).unwrap();
        let grads = |ours: bool| {
            let x = narrowed(bv.as_tensor(), &[(0, 1, 3), (1, 2, 5), (3, 1, 11)]);
            let y = if ours {
                conv2d(&x, wv.as_tensor(), 2, 1).unwrap()
            } else {
                x.conv2d(wv.as_tensor(), 1, 2, 1, 1).unwrap()
            };
            let g = grads_of_sq(&y);
            (
                g.get(bv.as_tensor()).unwrap().clone(),
                g.get(wv.as_tensor()).unwrap().clone(),
            )
        };
        let (dx0, dw0) = grads(false);
        let (dx1, dw1) = grads(true);
        assert!(rel_err(&dx1, &dx0) < 1e-4);
        assert!(rel_err(&dw1, &dw0) < 1e-4);

        // A non-contiguous kernel.
        let wt = randn(&[4, 5, 3, 3]).transpose(2, 3).unwrap();
        let x = randn(&[3, 5, 13, 11]);
        check(&x, &wt, 2, 1);
    }

    #[test]
    fn gradients_match_finite_differences() {
        // The convolution is linear in x and in w, so central differences are exact up to
        // rounding; the loss is accumulated in f64.
        let x = randn(&[2, 3, 5, 4]);
        let w = randn(&[2, 3, 3, 3]);
        let r = values(&randn(&[2, 2, 3, 2]));
        let (s, p) = (2, 1);
        let loss = |x: &Tensor, w: &Tensor| -> f64 { dot(&conv2d(x, w, s, p).unwrap(), &r) };
        let xv = Var::from_tensor(&x).unwrap();
        let wv = Var::from_tensor(&w).unwrap();
        let rt = Tensor::from_vec(
            r.iter().map(|v| *v as f32).collect::<Vec<_>>(),
            (2, 2, 3, 2),
            &Device::Cpu,
        )
        .unwrap();
        let y = conv2d(xv.as_tensor(), wv.as_tensor(), s, p).unwrap();
        assert_eq!(y.dims(), &[2, 2, 3, 2]);
        let g = (y * rt).unwrap().sum_all().unwrap().backward().unwrap();
        let (gx, gw) = (g.get(&xv).unwrap(), g.get(&wv).unwrap());
        check_gradient("dx", &xv, gx, 0..x.elem_count(), 0.5, 1e-4, |t| loss(t, &w));
        check_gradient("dw", &wv, gw, 0..w.elem_count(), 0.5, 1e-4, |t| loss(&x, t));
    }

    #[test]
    fn untracked_input_gets_no_gradient() {
        // The stem: plain images, a trainable kernel.
        let x = randn(&[3, 3, 13, 11]);
        let wv = Var::from_tensor(&randn(&[4, 3, 7, 7])).unwrap();
        let g = grads_of_sq(&conv2d(&x, wv.as_tensor(), 2, 3).unwrap());
        assert!(g.get(&x).is_none());
        let xv = Var::from_tensor(&x).unwrap();
        let g2 = grads_of_sq(&conv2d(xv.as_tensor(), wv.as_tensor(), 2, 3).unwrap());
        assert!(g2.get(xv.as_tensor()).is_some());
        let e = rel_err(
            g.get(wv.as_tensor()).unwrap(),
            g2.get(wv.as_tensor()).unwrap(),
        );
        assert!(e < 1e-6, "dw {e}");
    }

    #[test]
    fn shapes_are_checked_and_other_dtypes_fall_back() {
        let x = randn(&[1, 3, 8, 8]);
        assert!(conv2d(&x, &randn(&[4, 2, 3, 3]), 1, 1).is_err());
        assert!(conv2d(&x, &randn(&[4, 3, 11, 11]), 1, 1).is_err());
        assert!(conv2d(&x, &randn(&[4, 3, 3, 3]), 0, 1).is_err());
        // f64 goes through candle's conv2d (and stays differentiable there).
        let x64 = x.to_dtype(DType::F64).unwrap();
        let w = randn(&[4, 3, 3, 3]);
        let w64 = w.to_dtype(DType::F64).unwrap();
        let y64 = conv2d(&x64, &w64, 2, 1).unwrap();
        assert_eq!(y64.dtype(), DType::F64);
        let y = conv2d(&x, &w, 2, 1).unwrap();
        assert!(rel_err(&y64.to_dtype(DType::F32).unwrap(), &y) < 1e-5);
    }
}

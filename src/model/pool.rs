//! The ResNet trunk's ReLU and stem max-pool as CPU f32 candle custom ops with one-pass
//! backwards (candle's own backwards take 4–6 full-size passes each: a zeros tensor, a
//! comparison, a cast, a product; the separable max-pool also pads and narrows).
//!
//! * [`relu`]: `y = max(x, 0)`; `dx = dy · [y > 0]`, torch's convention (no gradient at 0;
//!   candle's `relu` passes it at exactly 0).
//! * [`max_pool2d`]: a k×k window with stride and implicit −∞ padding, floor mode, equal to
//!   `torch.nn.MaxPool2d(k, stride, padding)`, as column maxima over each output row's input
//!   rows and then window maxima; the backward gives each output's gradient to the first input
//!   of its window (row-major) equal to the pooled value, i.e. the first maximum (torch's choice
//!   on ties), and sums where windows overlap.
//!
//! The inner loops are branch-free (`max`, a bit mask): with activations of random sign a
//! compare-and-branch mispredicts half the time, and the ReLU backward ran 5× slower than its
//! forward that way.
//!
//! Planes (one image channel each) are spread over the rayon threads. Other devices and dtypes
//! use candle's ops ([`relu`]) or [`super::resnet::max_pool2d_padded`].
use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor,
};
use rayon::prelude::*;

use super::batchnorm::{f32_slice as slice, masked};
use super::conv::dims4;
use super::kernel_util::{cpu_fwd, Input};

/// Elements per rayon task of the element-wise ops.
const CHUNK: usize = 1 << 14;

fn fast(x: &Tensor) -> bool {
    x.device().is_cpu() && x.dtype() == DType::F32
}

/// ReLU; the fused op on CPU f32, candle's elsewhere.
pub fn relu(x: &Tensor) -> Result<Tensor> {
    if !fast(x) {
        return x.relu();
    }
    x.contiguous()?.apply_op1(Relu)
}

struct Relu;

impl CustomOp1 for Relu {
    fn name(&self) -> &'static str {
        "fram-relu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = slice(s, l, self.name())?;
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(CHUNK)
            .zip(x.par_chunks(CHUNK))
            .for_each(|(y, x)| {
                for (y, x) in y.iter_mut().zip(x) {
                    *y = x.max(0.0);
                }
            });
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        relu_backward(res, grad).map(Some)
    }
}

/// The ReLU's backward from its output: `dy · [y > 0]` (detached), for CPU f32 `y` and `dy` of
/// one shape; also the masked gradient of the fused ReLUs of [`super::batchnorm`] and
/// [`super::bn_eval`].
pub(crate) fn relu_backward(y: &Tensor, dy: &Tensor) -> Result<Tensor> {
    y.contiguous()?
        .apply_op2_no_bwd(&dy.contiguous()?, &ReluBwd)
}

/// `(y, dy) → dy · [y > 0]`.
struct ReluBwd;

impl CustomOp2 for ReluBwd {
    fn name(&self) -> &'static str {
        "fram-relu-bwd"
    }

    cpu_fwd!(2);
}

impl ReluBwd {
    /// The CPU kernel behind `cpu_fwd` (see [`cpu_fwd!`]).
    fn fwd(&self, [(s1, l1), (s2, l2)]: [Input; 2]) -> Result<(CpuStorage, Shape)> {
        let op = self.name();
        let (y, dy) = (slice(s1, l1, op)?, slice(s2, l2, op)?);
        if y.len() != dy.len() {
            bail!("{op}: {} values, gradient {}", y.len(), dy.len());
        }
        let mut dx = vec![0f32; y.len()];
        dx.par_chunks_mut(CHUNK)
            .zip(y.par_chunks(CHUNK).zip(dy.par_chunks(CHUNK)))
            .for_each(|(dx, (y, dy))| {
                // Branch-free (`masked`): with the signs of `y` at random, a branch here
                // mispredicts half the time and ran 5× slower than the forward.
                for ((dx, y), dy) in dx.iter_mut().zip(y).zip(dy) {
                    *dx = masked(*dy, *y);
                }
            });
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

/// Window geometry of one plane.
#[derive(Debug, Clone, Copy)]
struct Pool {
    kernel: usize,
    stride: usize,
    padding: usize,
}

impl Pool {
    fn out(&self, len: usize) -> Result<usize> {
        let padded = len + 2 * self.padding;
        if padded < self.kernel {
            bail!(
                "max-pool: size {len} + 2·{} padding is smaller than the kernel {}",
                self.padding,
                self.kernel
            );
        }
        Ok((padded - self.kernel) / self.stride + 1)
    }

    /// The input rows (or columns) of output index `o`, clipped to the plane.
    fn window(&self, o: usize, len: usize) -> std::ops::Range<usize> {
        let start = (o * self.stride).saturating_sub(self.padding);
        let end = (o * self.stride + self.kernel)
            .saturating_sub(self.padding)
            .min(len);
        start..end
    }

    /// Index (within the plane) and value of the first maximum of output (oy, ox)'s window.
    /// The input windows of every output position along one axis.
    fn windows(&self, out: usize, len: usize) -> Vec<std::ops::Range<usize>> {
        (0..out).map(|o| self.window(o, len)).collect()
    }

    /// Max-pools one `h×w` plane into `y` (`ho×wo`): the column maxima of each output row's
    /// input rows first (`vmax`, one pass over the plane), then the maxima of their windows.
    fn plane(&self, x: &[f32], w: usize, rows: &[Win], cols: &[Win], y: &mut [f32]) {
        let mut vmax = vec![f32::NEG_INFINITY; w];
        for (yrow, r) in y.chunks_exact_mut(cols.len()).zip(rows) {
            vmax.fill(f32::NEG_INFINITY);
            for iy in r.clone() {
                // `max`, not a comparison and a branch: branch-free, vectorised (NaNs are
                // skipped, as by the window scan of the primitive pool).
                for (m, v) in vmax.iter_mut().zip(&x[iy * w..(iy + 1) * w]) {
                    *m = m.max(*v);
                }
            }
            for (o, c) in yrow.iter_mut().zip(cols) {
                *o = vmax[c.clone()]
                    .iter()
                    .fold(f32::NEG_INFINITY, |a, &v| a.max(v));
            }
        }
    }

    /// Gives each output gradient of one plane to the first input (row-major) of its window that
    /// equals the output, summing where windows overlap. `dx` must be zero on entry.
    #[allow(clippy::too_many_arguments)]
    fn plane_bwd(
        &self,
        x: &[f32],
        w: usize,
        y: &[f32],
        dy: &[f32],
        rows: &[Win],
        cols: &[Win],
        dx: &mut [f32],
    ) {
        let wo = cols.len();
        for (oy, r) in rows.iter().enumerate() {
            for (ox, c) in cols.iter().enumerate() {
                let (m, g) = (y[oy * wo + ox], dy[oy * wo + ox]);
                let at = r.clone().find_map(|iy| {
                    x[iy * w + c.start..iy * w + c.end]
                        .iter()
                        .position(|&v| v == m)
                        .map(|ix| iy * w + c.start + ix)
                });
                // A window with no match (NaNs only) gives its gradient to its first input.
                dx[at.unwrap_or(r.start * w + c.start)] += g;
            }
        }
    }
}

/// An input window along one axis.
type Win = std::ops::Range<usize>;

/// `torch.nn.MaxPool2d(kernel, stride, padding)` on `(B, C, H, W)`; the fused op on CPU f32,
/// [`super::resnet::max_pool2d_padded`] elsewhere.
pub fn max_pool2d(x: &Tensor, kernel: usize, stride: usize, padding: usize) -> Result<Tensor> {
    if x.rank() != 4 || !fast(x) {
        return super::resnet::max_pool2d_padded(x, kernel, stride, padding);
    }
    if kernel == 0 || stride == 0 || 2 * padding > kernel {
        bail!("max_pool2d: need kernel ≥ 1, stride ≥ 1, padding ≤ kernel/2 (got {kernel}, {stride}, {padding})");
    }
    x.contiguous()?.apply_op1(MaxPool(Pool {
        kernel,
        stride,
        padding,
    }))
}

struct MaxPool(Pool);

impl CustomOp1 for MaxPool {
    fn name(&self) -> &'static str {
        "fram-max-pool"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let op = self.name();
        let (b, c, h, w) = dims4(l, op)?;
        let x = slice(s, l, op)?;
        let (ho, wo) = (self.0.out(h)?, self.0.out(w)?);
        let mut y = vec![0f32; b * c * ho * wo];
        if ho * wo > 0 {
            let (rows, cols) = (self.0.windows(ho, h), self.0.windows(wo, w));
            y.par_chunks_mut(ho * wo)
                .zip(x.par_chunks(h * w))
                .for_each(|(yp, xp)| self.0.plane(xp, w, &rows, &cols, yp));
        }
        Ok((CpuStorage::F32(y), Shape::from((b, c, ho, wo))))
    }

    fn bwd(&self, arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(arg.apply_op3_no_bwd(
            res,
            &grad.contiguous()?,
            &MaxPoolBwd(self.0),
        )?))
    }
}

/// `(x, dy) → dx`: each output's gradient added at its window's first maximum.
struct MaxPoolBwd(Pool);

impl CustomOp3 for MaxPoolBwd {
    fn name(&self) -> &'static str {
        "fram-max-pool-bwd"
    }

    cpu_fwd!(3);
}

impl MaxPoolBwd {
    /// `(x, y, dy) → dx`: the input, the pooled output (the maxima to look for) and its gradient.
    fn fwd(&self, [(s1, l1), (s2, l2), (s3, l3)]: [Input; 3]) -> Result<(CpuStorage, Shape)> {
        let op = self.name();
        let (b, c, h, w) = dims4(l1, op)?;
        let (ho, wo) = (self.0.out(h)?, self.0.out(w)?);
        if dims4(l2, op)? != (b, c, ho, wo) || dims4(l3, op)? != (b, c, ho, wo) {
            bail!(
                "{op}: output {:?} and gradient {:?} for input {:?}",
                l2.dims(),
                l3.dims(),
                l1.dims()
            );
        }
        let (x, y, dy) = (slice(s1, l1, op)?, slice(s2, l2, op)?, slice(s3, l3, op)?);
        let mut dx = vec![0f32; x.len()];
        if ho * wo > 0 {
            let (rows, cols) = (self.0.windows(ho, h), self.0.windows(wo, w));
            dx.par_chunks_mut(h * w)
                .zip(x.par_chunks(h * w))
                .zip(y.par_chunks(ho * wo).zip(dy.par_chunks(ho * wo)))
                .for_each(|((dxp, xp), (yp, dyp))| {
                    self.0.plane_bwd(xp, w, yp, dyp, &rows, &cols, dxp)
                });
        }
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::resnet::max_pool2d_padded;
    use crate::testutil::max_abs;
    use candle_core::{Device, Var};

    /// Distinct values (no ties), both signs.
    fn input(dims: (usize, usize, usize, usize), seed: u64) -> Var {
        let n = dims.0 * dims.1 * dims.2 * dims.3;
        let mut rng = crate::util::rng::SplitMix64::new(seed);
        let v: Vec<f32> = (0..n)
            .map(|i| rng.uniform_in(-0.5, 0.5) as f32 + i as f32 * 1e-7)
            .collect();
        Var::from_tensor(&Tensor::from_vec(v, dims, &Device::Cpu).expect("tensor")).expect("var")
    }

    /// Values and input gradients (under a non-uniform upstream gradient) of `f` at `x`.
    fn value_and_grad(x: &Var, f: impl Fn(&Tensor) -> Result<Tensor>) -> (Tensor, Tensor) {
        let y = f(x.as_tensor()).expect("forward");
        let weights = input(y.dims4().expect("dims"), 99);
        let loss = (&y * weights.as_tensor())
            .expect("mul")
            .sum_all()
            .expect("sum");
        let g = loss.backward().expect("backward");
        (y, g.get(x.as_tensor()).expect("grad").clone())
    }

    #[test]
    fn relu_matches_candle_in_values_and_gradients() {
        for dims in [(1, 1, 1, 1), (2, 3, 5, 7), (3, 4, 33, 65)] {
            let x = input(dims, 1);
            let (y, g) = value_and_grad(&x, relu);
            let (y_ref, g_ref) = value_and_grad(&x, |t| t.relu());
            assert_eq!(max_abs(&(y - y_ref).expect("sub")), 0.0, "{dims:?}");
            assert_eq!(max_abs(&(g - g_ref).expect("sub")), 0.0, "{dims:?}");
        }
        // A strided (transposed) input.
        let x = input((2, 3, 4, 5), 2);
        let f = |t: &Tensor| t.transpose(2, 3);
        let (y, g) = value_and_grad(&x, |t| relu(&f(t)?));
        let (y_ref, g_ref) = value_and_grad(&x, |t| f(t)?.relu());
        assert_eq!(max_abs(&(y - y_ref).expect("sub")), 0.0);
        assert_eq!(max_abs(&(g - g_ref).expect("sub")), 0.0);
    }

    #[test]
    fn relu_gives_no_gradient_at_zero_as_torch() {
        let x = Var::new(&[-1f32, 0.0, 2.0], &Device::Cpu).expect("var");
        let t = x.as_tensor().reshape((1, 1, 1, 3)).expect("reshape");
        let g = relu(&t)
            .expect("relu")
            .sum_all()
            .expect("sum")
            .backward()
            .expect("bwd");
        let g = g
            .get(x.as_tensor())
            .expect("grad")
            .to_vec1::<f32>()
            .expect("vec");
        assert_eq!(g, [0.0, 0.0, 1.0]);
    }

    #[test]
    fn max_pool_matches_the_primitive_pool_in_values_and_gradients() {
        // The stem's 3×3/2/1 at even and odd sizes, batch 1, and other windows.
        let cases = [
            ((1, 1, 8, 8), 3, 2, 1),
            ((2, 3, 9, 7), 3, 2, 1),
            ((1, 4, 112, 112), 3, 2, 1),
            ((2, 2, 6, 5), 2, 2, 0),
            ((1, 2, 7, 9), 3, 1, 1),
            ((1, 1, 5, 5), 1, 1, 0),
        ];
        for (dims, k, s, p) in cases {
            let x = input(dims, 3);
            let (y, g) = value_and_grad(&x, |t| max_pool2d(t, k, s, p));
            let (y_ref, g_ref) = value_and_grad(&x, |t| max_pool2d_padded(t, k, s, p));
            assert_eq!(y.dims(), y_ref.dims(), "{dims:?} k{k} s{s} p{p}");
            assert_eq!(
                max_abs(&(y - y_ref).expect("sub")),
                0.0,
                "{dims:?} k{k} s{s} p{p}"
            );
            let err = max_abs(&(g - g_ref).expect("sub"));
            assert!(err < 1e-6, "{dims:?} k{k} s{s} p{p}: gradient error {err}");
        }
    }

    #[test]
    fn max_pool_gives_a_tie_to_the_first_maximum() {
        let x = Var::new(&[1f32, 1.0, 1.0, 1.0], &Device::Cpu).expect("var");
        let t = x.as_tensor().reshape((1, 1, 2, 2)).expect("reshape");
        let y = max_pool2d(&t, 2, 2, 0).expect("pool");
        let g = y.sum_all().expect("sum").backward().expect("bwd");
        let g = g
            .get(x.as_tensor())
            .expect("grad")
            .to_vec1::<f32>()
            .expect("vec");
        assert_eq!(g, [1.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn max_pool_with_many_ties_matches_a_first_argmax_scan() {
        // Values from {0, 1, 2} make most windows tie; the stem's 3×3/2/1 windows overlap.
        // Reference: a scalar scan per output that keeps the first strict maximum (torch).
        let (b, c, h, w, k, s, p) = (2, 3, 11, 9, 3, 2, 1);
        let x: Vec<f32> = (0..b * c * h * w)
            .map(|i| ((i * 7 + i / 5) % 3) as f32)
            .collect();
        let xv = Var::from_tensor(
            &Tensor::from_vec(x.clone(), (b, c, h, w), &Device::Cpu).expect("tensor"),
        )
        .expect("var");
        let (ho, wo) = ((h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1);
        let dy: Vec<f32> = (0..b * c * ho * wo).map(|i| 1.0 + i as f32).collect();
        let dyt = Tensor::from_vec(dy.clone(), (b, c, ho, wo), &Device::Cpu).expect("dy");
        let y = max_pool2d(xv.as_tensor(), k, s, p).expect("pool");
        let g = (&y * &dyt)
            .expect("mul")
            .sum_all()
            .expect("sum")
            .backward()
            .expect("bwd");
        let got = g
            .get(xv.as_tensor())
            .expect("grad")
            .flatten_all()
            .expect("flat")
            .to_vec1::<f32>()
            .expect("vec");
        let yv = y
            .flatten_all()
            .expect("flat")
            .to_vec1::<f32>()
            .expect("vec");
        let mut want = vec![0f32; x.len()];
        for plane in 0..b * c {
            for oy in 0..ho {
                for ox in 0..wo {
                    let mut best: Option<(usize, f32)> = None;
                    for iy in (oy * s).saturating_sub(p)..(oy * s + k - p).min(h) {
                        for ix in (ox * s).saturating_sub(p)..(ox * s + k - p).min(w) {
                            let i = plane * h * w + iy * w + ix;
                            if best.is_none_or(|(_, v)| x[i] > v) {
                                best = Some((i, x[i]));
                            }
                        }
                    }
                    let (i, v) = best.expect("window");
                    let o = plane * ho * wo + oy * wo + ox;
                    assert_eq!(yv[o], v, "value at output {o}");
                    want[i] += dy[o];
                }
            }
        }
        assert_eq!(got, want);
    }
}

//! Layer norm and softmax over the last dimension, each one CPU f32 candle custom op with a
//! closed-form backward.
//!
//! This module owns [`layer_norm`] and [`softmax_last_dim`], which [`super::layers`] uses for
//! f32 on the CPU. Composed from candle's primitive ops, a layer norm is eight graph nodes
//! (mean, centring, square, mean, `+ε`, square root, division, scale, shift) and its backward
//! about twenty full-size passes, plus a slow strided reduce for the scale and shift gradients;
//! a softmax is five nodes. Here each is one node:
//!
//! * layer norm, per row of `D` values: `x̂ = (x − μ)·r`, `r = 1/√(σ² + ε)` (biased variance, as
//!   PyTorch), `y = x̂·w + b`; backward with `ĝ = dy·w`:
//!   `dx = r·(ĝ − mean(ĝ) − x̂·mean(ĝ·x̂))`, `dw = Σ_rows dy·x̂`, `db = Σ_rows dy`. The statistics
//!   are recomputed from `x` in the backward (one extra read of a row, no saved tensor).
//! * softmax: `y = exp(x − max) / Σ exp(x − max)`; backward `dx = y·(dy − Σ dy·y)`.
//!
//! Rows are processed in parallel on the rayon threads; the row statistics are accumulated in
//! f64. Gradients are returned detached. Other devices and dtypes keep the composed ops of
//! [`super::layers`].
use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor,
};
use rayon::prelude::*;

use super::conv::f32_data;
use super::kernel_util::{cpu_fwd, Input};

/// Minimum elements of one rayon task.
const MIN_TASK: usize = 1 << 14;

/// Whether the fused ops run: every tensor f32 on the CPU.
pub fn is_supported(ts: &[&Tensor]) -> bool {
    ts.iter()
        .all(|t| t.device().is_cpu() && t.dtype() == DType::F32)
}

/// Layer norm of `x` (`(…, D)`) over its last dimension with `weight`, `bias` of shape `(D)`.
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    let d = x.dim(candle_core::D::Minus1)?;
    for (t, name) in [(weight, "weight"), (bias, "bias")] {
        if t.dims() != [d] {
            bail!(
                "layer norm: {name} has shape {:?}, expected ({d})",
                t.shape()
            );
        }
    }
    if !is_supported(&[x, weight, bias]) {
        bail!("layer norm: the fused op needs f32 CPU tensors");
    }
    x.apply_op3(weight, bias, LayerNormOp { eps })
}

/// Softmax of `x` over its last dimension.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if !is_supported(&[x]) {
        bail!("softmax: the fused op needs an f32 CPU tensor");
    }
    x.apply_op1(SoftmaxOp)
}

/// Rows per rayon task for rows of `d` elements.
fn rows_per_task(d: usize) -> usize {
    MIN_TASK.div_ceil(d.max(1)).max(1)
}

/// Mean and `1/√(var + eps)` of one row (f64 accumulation).
fn stats(row: &[f32], eps: f64) -> (f32, f32) {
    let n = row.len() as f64;
    let mean = row.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = row
        .iter()
        .map(|&v| {
            let c = v as f64 - mean;
            c * c
        })
        .sum::<f64>()
        / n;
    (mean as f32, (1.0 / (var + eps).sqrt()) as f32)
}

#[derive(Debug, Clone, Copy)]
struct LayerNormOp {
    eps: f64,
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "fram-layer-norm"
    }

    cpu_fwd!(3);

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = grad.apply_op3_no_bwd(x, w, &LayerNormBwd { eps: self.eps })?;
        let d = w.elem_count();
        let n = g.elem_count();
        // `g` holds dx (laid out as x), then dw, then db.
        let nx = n - 2 * d;
        let dx = g.narrow(0, 0, nx)?.reshape(x.shape())?;
        let dw = g.narrow(0, nx, d)?.reshape(w.shape())?;
        let db = g.narrow(0, nx + d, d)?.reshape(b.shape())?;
        Ok((
            x.track_op().then_some(dx),
            w.track_op().then_some(dw),
            b.track_op().then_some(db),
        ))
    }
}

impl LayerNormOp {
    /// The CPU kernel behind `cpu_fwd` (see [`cpu_fwd!`]).
    fn fwd(&self, [(s1, l1), (s2, l2), (s3, l3)]: [Input; 3]) -> Result<(CpuStorage, Shape)> {
        let op = self.name();
        let x = f32_data(s1, l1, op)?;
        let w = f32_data(s2, l2, op)?;
        let b = f32_data(s3, l3, op)?;
        let d = w.len();
        if d == 0 || b.len() != d || x.len() % d != 0 {
            bail!("{op}: input {:?} with parameters of {d}", l1.shape());
        }
        let mut y = vec![0f32; x.len()];
        let rows = rows_per_task(d);
        y.par_chunks_mut(rows * d)
            .zip(x.par_chunks(rows * d))
            .for_each(|(yc, xc)| {
                for (yr, xr) in yc.chunks_exact_mut(d).zip(xc.chunks_exact(d)) {
                    let (mean, r) = stats(xr, self.eps);
                    for (((y, &x), &w), &b) in yr.iter_mut().zip(xr).zip(w.iter()).zip(b.iter()) {
                        *y = (x - mean) * r * w + b;
                    }
                }
            });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }
}

/// `(dy, x, w) → [dx | dw | db]` flattened into one vector.
#[derive(Debug, Clone, Copy)]
struct LayerNormBwd {
    eps: f64,
}

impl CustomOp3 for LayerNormBwd {
    fn name(&self) -> &'static str {
        "fram-layer-norm-bwd"
    }

    cpu_fwd!(3);
}

impl LayerNormBwd {
    /// The CPU kernel behind `cpu_fwd` (see [`cpu_fwd!`]).
    fn fwd(&self, [(s1, l1), (s2, l2), (s3, l3)]: [Input; 3]) -> Result<(CpuStorage, Shape)> {
        let op = self.name();
        let dy = f32_data(s1, l1, op)?;
        let x = f32_data(s2, l2, op)?;
        let w = f32_data(s3, l3, op)?;
        let d = w.len();
        if d == 0 || dy.len() != x.len() || x.len() % d != 0 {
            bail!("{op}: gradient {:?}, input {:?}", l1.shape(), l2.shape());
        }
        let mut out = vec![0f32; x.len() + 2 * d];
        let (dx, _) = out.split_at_mut(x.len());
        let rows = rows_per_task(d);
        // Per task: dx rows in place, partial (dw, db) in f64 returned and summed.
        let partials: Vec<Vec<f64>> = dx
            .par_chunks_mut(rows * d)
            .zip(x.par_chunks(rows * d))
            .zip(dy.par_chunks(rows * d))
            .map(|((dxc, xc), gc)| {
                let mut acc = vec![0f64; 2 * d];
                let mut xhat = vec![0f32; d];
                for ((dxr, xr), gr) in dxc
                    .chunks_exact_mut(d)
                    .zip(xc.chunks_exact(d))
                    .zip(gc.chunks_exact(d))
                {
                    let (mean, r) = stats(xr, self.eps);
                    let (mut s1, mut s2) = (0f64, 0f64);
                    for i in 0..d {
                        let xh = (xr[i] - mean) * r;
                        xhat[i] = xh;
                        let gw = gr[i] * w[i];
                        s1 += gw as f64;
                        s2 += (gw * xh) as f64;
                        acc[i] += (gr[i] * xh) as f64;
                        acc[d + i] += gr[i] as f64;
                    }
                    let (m1, m2) = ((s1 / d as f64) as f32, (s2 / d as f64) as f32);
                    for i in 0..d {
                        dxr[i] = r * (gr[i] * w[i] - m1 - xhat[i] * m2);
                    }
                }
                acc
            })
            .collect();
        let tail = &mut out[x.len()..];
        for i in 0..2 * d {
            tail[i] = partials.iter().map(|p| p[i]).sum::<f64>() as f32;
        }
        let n = out.len();
        Ok((CpuStorage::F32(out), Shape::from(n)))
    }
}

#[derive(Debug, Clone, Copy)]
struct SoftmaxOp;

impl CustomOp1 for SoftmaxOp {
    fn name(&self) -> &'static str {
        "fram-softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_data(s, l, self.name())?;
        let d = l.dims().last().copied().unwrap_or(1);
        let mut y = vec![0f32; x.len()];
        if d == 0 || x.is_empty() {
            return Ok((CpuStorage::F32(y), l.shape().clone()));
        }
        let rows = rows_per_task(d);
        y.par_chunks_mut(rows * d)
            .zip(x.par_chunks(rows * d))
            .for_each(|(yc, xc)| {
                for (yr, xr) in yc.chunks_exact_mut(d).zip(xc.chunks_exact(d)) {
                    let max = xr.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                    let mut sum = 0f32;
                    for (y, &x) in yr.iter_mut().zip(xr) {
                        *y = (x - max).exp();
                        sum += *y;
                    }
                    let inv = 1.0 / sum;
                    for y in yr.iter_mut() {
                        *y *= inv;
                    }
                }
            });
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.apply_op2_no_bwd(res, &SoftmaxBwd)?))
    }
}

/// `(dy, y) → y·(dy − Σ dy·y)` per row.
#[derive(Debug, Clone, Copy)]
struct SoftmaxBwd;

impl CustomOp2 for SoftmaxBwd {
    fn name(&self) -> &'static str {
        "fram-softmax-bwd"
    }

    cpu_fwd!(2);
}

impl SoftmaxBwd {
    /// The CPU kernel behind `cpu_fwd` (see [`cpu_fwd!`]).
    fn fwd(&self, [(s1, l1), (s2, l2)]: [Input; 2]) -> Result<(CpuStorage, Shape)> {
        let op = self.name();
        let dy = f32_data(s1, l1, op)?;
        let y = f32_data(s2, l2, op)?;
        if dy.len() != y.len() {
            bail!("{op}: gradient {:?}, output {:?}", l1.shape(), l2.shape());
        }
        let d = l2.dims().last().copied().unwrap_or(1);
        let mut dx = vec![0f32; y.len()];
        if d == 0 || y.is_empty() {
            return Ok((CpuStorage::F32(dx), l2.shape().clone()));
        }
        let rows = rows_per_task(d);
        dx.par_chunks_mut(rows * d)
            .zip(y.par_chunks(rows * d).zip(dy.par_chunks(rows * d)))
            .for_each(|(dc, (yc, gc))| {
                for (dr, (yr, gr)) in dc
                    .chunks_exact_mut(d)
                    .zip(yc.chunks_exact(d).zip(gc.chunks_exact(d)))
                {
                    let s: f32 = yr.iter().zip(gr).map(|(y, g)| y * g).sum();
                    for ((dx, &y), &g) in dr.iter_mut().zip(yr).zip(gr) {
                        *dx = y * (g - s);
                    }
                }
            });
        Ok((CpuStorage::F32(dx), l2.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::layers;
    use crate::testutil::{grads_of, max_abs, randn};
    use candle_core::{Device, Var};

    /// `max |a − b| ≤ tol · max(max |b|, 10⁻³)`.
    fn close(a: &Tensor, b: &Tensor, tol: f32) {
        assert_eq!(a.dims(), b.dims());
        let (err, scale) = (max_abs(&(a - b).unwrap()), max_abs(b).max(1e-3));
        assert!(err <= tol * scale, "max error {err}, scale {scale}");
    }

    /// A seeded normal tensor with the given mean and standard deviation.
    fn normal(shape: &[usize], mean: f64, std: f64) -> Tensor {
        randn(shape).affine(std, mean).unwrap()
    }

    #[test]
    fn layer_norm_matches_the_composed_op_in_values_and_gradients() {
        for shape in [&[3usize, 5, 7][..], &[1, 33], &[2, 3, 1, 64], &[4, 1]] {
            let d = *shape.last().unwrap();
            let x = Var::from_tensor(&normal(shape, 3.0, 2.0)).unwrap();
            let w = Var::from_tensor(&normal(&[d], 1.0, 0.5)).unwrap();
            let b = Var::from_tensor(&normal(&[d], 0.0, 0.5)).unwrap();
            let r = randn(shape);
            let ours = layer_norm(&x, &w, &b, 1e-5).unwrap();
            let theirs = layers::layer_norm_composed(&x, &w, &b, 1e-5).unwrap();
            close(&ours, &theirs, 1e-5);
            let g1 = grads_of(ours, &r);
            let g2 = grads_of(theirs, &r);
            for v in [&x, &w, &b] {
                close(g1.get(v).unwrap(), g2.get(v).unwrap(), 1e-4);
            }
        }
    }

    #[test]
    fn layer_norm_of_a_strided_input_and_frozen_parameters() {
        let base = Var::from_tensor(&randn(&[7, 4, 3])).unwrap();
        let x = base.transpose(0, 2).unwrap(); // (3, 4, 7), strided
        let w = normal(&[7], 1.0, 0.5);
        let b = normal(&[7], 0.0, 0.5);
        let r = randn(&[3, 4, 7]);
        let ours = layer_norm(&x, &w, &b, 1e-6).unwrap();
        let theirs = layers::layer_norm_composed(&x, &w, &b, 1e-6).unwrap();
        close(&ours, &theirs, 1e-5);
        let g1 = grads_of(ours, &r);
        let g2 = grads_of(theirs, &r);
        close(g1.get(&base).unwrap(), g2.get(&base).unwrap(), 1e-4);
        assert!(g1.get(&w).is_none());
    }

    #[test]
    fn softmax_matches_the_composed_op_in_values_and_gradients() {
        let dev = Device::Cpu;
        for shape in [&[3usize, 5, 7][..], &[2, 4, 16, 33], &[1, 1], &[5, 1]] {
            let x = Var::from_tensor(&normal(shape, 0.0, 3.0)).unwrap();
            let r = randn(shape);
            let ours = softmax_last_dim(&x).unwrap();
            let theirs = layers::softmax_composed(&x).unwrap();
            close(&ours, &theirs, 1e-6);
            let g1 = grads_of(ours, &r);
            let g2 = grads_of(theirs, &r);
            close(g1.get(&x).unwrap(), g2.get(&x).unwrap(), 1e-5);
        }
        // Masked keys (−1e9 added) get exactly zero weight and a finite gradient.
        let x = Tensor::new(&[[0.5f32, -1e9, 2.0]], &dev).unwrap();
        let y = softmax_last_dim(&x).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(y[0][1], 0.0);
        assert!((y[0].iter().sum::<f32>() - 1.0).abs() < 1e-6);
    }

    #[test]
    fn wrong_parameter_shapes_and_dtypes_are_errors() {
        let dev = Device::Cpu;
        let x = Tensor::zeros((2, 5), DType::F32, &dev).unwrap();
        let w = Tensor::ones(4, DType::F32, &dev).unwrap();
        assert!(layer_norm(&x, &w, &w, 1e-5).is_err());
        let xd = Tensor::zeros((2, 5), DType::F64, &dev).unwrap();
        let wd = Tensor::ones(5, DType::F64, &dev).unwrap();
        assert!(layer_norm(&xd, &wd, &wd, 1e-5).is_err());
        assert!(softmax_last_dim(&xd).is_err());
    }
}

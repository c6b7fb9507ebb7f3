//! Broadcast add, multiply and expand whose backward reduces fast, as CPU f32 candle custom ops.
//!
//! This module owns [`add`], [`mul`] and [`expand`], the broadcasts of a small *trainable*
//! tensor onto a large one that the model does everywhere: linear and layer-norm biases and
//! scales over `(B, T, D)` tokens, FiLM's `γ`, `β` over the tokens of one sample, position
//! embeddings over the batch, learned queries expanded to the batch.
//!
//! candle's backward of a broadcast sums the gradient with `sum_keepdim` over the broadcast
//! dimensions. Unless those are the trailing dimensions, its CPU reduce does two integer
//! divisions per element: a `(16, 196, 512)` gradient summed over `(0, 1)` takes 31 ms, against
//! 0.2 ms over the last dimension (2 threads, this project's CI-class machine). Here the
//! gradient is reduced by [`sum_to`] in contiguous runs (a row added to a row, or a run summed
//! into one value), and `mul`'s `Σ dy·x` is fused into the same pass.
//!
//! `b` broadcasts to `x` by numpy's rules restricted to the result having `x`'s shape: `b` has
//! at most `x`'s rank and each of its dimensions (aligned on the right) is 1 or `x`'s. Other
//! devices and dtypes keep candle's `broadcast_add` / `broadcast_mul` / `broadcast_as`.
//! Gradients are returned detached (not differentiable again).
use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::conv::f32_data as f32_slice;
use super::kernel_util::{cpu_fwd, Input};

/// Minimum elements of one rayon task of the element-wise passes.
const MIN_TASK: usize = 1 << 15;

/// `x + b`, `b` broadcast to `x`'s shape (see the module docs).
pub fn add(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    if !supported(x, b) {
        return x.broadcast_add(b);
    }
    x.apply_op2(b, BcastBinary { mul: false })
}

/// `x · b`, `b` broadcast to `x`'s shape (see the module docs).
pub fn mul(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    if !supported(x, b) {
        return x.broadcast_mul(b);
    }
    x.apply_op2(b, BcastBinary { mul: true })
}

/// `b.broadcast_as(shape)`, materialised (contiguous).
pub fn expand<S: Into<Shape>>(b: &Tensor, shape: S) -> Result<Tensor> {
    let shape: Shape = shape.into();
    if !(b.device().is_cpu() && b.dtype() == DType::F32) {
        return b.broadcast_as(shape)?.contiguous();
    }
    b.apply_op1(Expand { shape })
}

fn supported(x: &Tensor, b: &Tensor) -> bool {
    x.device().is_cpu() && b.device().is_cpu() && x.dtype() == DType::F32 && b.dtype() == DType::F32
}

/// How `b` (rank ≤ `x`'s) maps onto a contiguous `x`: merged blocks of dimensions, each either
/// *kept* (`b` has the same size there) or *broadcast* (`b` has 1); the innermost block is the
/// contiguous run every kernel works on.
#[derive(Debug, Clone)]
struct Runs {
    /// Outer blocks, outermost first: (length, stride in `b`; 0 for a broadcast block).
    outer: Vec<(usize, usize)>,
    /// Length of the innermost block.
    inner: usize,
    /// Whether `b` varies along the innermost block (else one `b` value per run).
    inner_kept: bool,
    /// Elements of `x`.
    x_len: usize,
    /// Elements of `b`.
    b_len: usize,
}

impl Runs {
    fn new(xd: &[usize], bd: &[usize]) -> Result<Self> {
        if bd.len() > xd.len() {
            bail!("broadcast: {bd:?} has more dimensions than {xd:?}");
        }
        let pad = xd.len() - bd.len();
        let mut blocks: Vec<(usize, bool)> = Vec::new();
        for (i, &n) in xd.iter().enumerate() {
            let m = if i < pad { 1 } else { bd[i - pad] };
            if m != n && m != 1 {
                bail!("broadcast: cannot broadcast {bd:?} to {xd:?}");
            }
            if n == 1 {
                continue;
            }
            let kept = m == n;
            match blocks.last_mut() {
                Some((len, k)) if *k == kept => *len *= n,
                _ => blocks.push((n, kept)),
            }
        }
        let x_len = xd.iter().product();
        let b_len = bd.iter().product();
        let (inner, inner_kept) = blocks.pop().unwrap_or((1, true));
        let mut outer = Vec::with_capacity(blocks.len());
        let mut stride = if inner_kept { inner } else { 1 };
        for &(len, kept) in blocks.iter().rev() {
            outer.push((len, if kept { stride } else { 0 }));
            if kept {
                stride *= len;
            }
        }
        outer.reverse();
        Ok(Self {
            outer,
            inner,
            inner_kept,
            x_len,
            b_len,
        })
    }

    /// Number of innermost runs.
    fn count(&self) -> usize {
        self.outer.iter().map(|&(l, _)| l).product()
    }

    /// Offset in `b` of run `r` (run `r` starts at `r · inner` in `x`).
    fn b_offset(&self, mut r: usize) -> usize {
        let mut off = 0;
        for &(len, stride) in self.outer.iter().rev() {
            off += (r % len) * stride;
            r /= len;
        }
        off
    }

    /// Calls `f(run, b_offset)` for runs `first..first + n` (offsets by an odometer, no division
    /// per run after the first).
    fn for_runs(&self, first: usize, n: usize, mut f: impl FnMut(usize, usize)) {
        let mut idx: Vec<usize> = {
            let mut r = first;
            let mut v = vec![0; self.outer.len()];
            for (d, &(len, _)) in self.outer.iter().enumerate().rev() {
                v[d] = r % len;
                r /= len;
            }
            v
        };
        let mut off = self.b_offset(first);
        for run in first..first + n {
            f(run, off);
            for d in (0..self.outer.len()).rev() {
                let (len, stride) = self.outer[d];
                idx[d] += 1;
                off += stride;
                if idx[d] < len {
                    break;
                }
                idx[d] = 0;
                off -= stride * len;
            }
        }
    }
}

/// `y = x ∘ b` over `runs`, `∘` + or ·, in parallel over groups of runs.
fn binary(runs: &Runs, x: &[f32], b: &[f32], mul: bool) -> Vec<f32> {
    let inner = runs.inner;
    let mut y = vec![0f32; runs.x_len];
    if runs.x_len == 0 {
        return y;
    }
    let per_task = MIN_TASK.div_ceil(inner).max(1);
    y.par_chunks_mut(per_task * inner)
        .enumerate()
        .for_each(|(t, yc)| {
            let first = t * per_task;
            let n = yc.len() / inner;
            runs.for_runs(first, n, |run, bo| {
                let o = (run - first) * inner;
                let (yr, xr) = (&mut yc[o..o + inner], &x[run * inner..(run + 1) * inner]);
                match (runs.inner_kept, mul) {
                    (true, false) => {
                        for ((y, x), b) in yr.iter_mut().zip(xr).zip(&b[bo..bo + inner]) {
                            *y = x + b;
                        }
                    }
                    (true, true) => {
                        for ((y, x), b) in yr.iter_mut().zip(xr).zip(&b[bo..bo + inner]) {
                            *y = x * b;
                        }
                    }
                    (false, false) => {
                        let s = b[bo];
                        for (y, x) in yr.iter_mut().zip(xr) {
                            *y = x + s;
                        }
                    }
                    (false, true) => {
                        let s = b[bo];
                        for (y, x) in yr.iter_mut().zip(xr) {
                            *y = x * s;
                        }
                    }
                }
            });
        });
    y
}

/// `Σ dy (· x)` over the broadcast dimensions of `runs`: the gradient of `b`, `b_len` elements.
/// Runs are summed in f32, each run's values first when `b` is constant along it.
fn sum_to(runs: &Runs, dy: &[f32], x: Option<&[f32]>) -> Vec<f32> {
    let inner = runs.inner;
    let mut db = vec![0f32; runs.b_len];
    runs.for_runs(0, runs.count(), |run, bo| {
        let g = &dy[run * inner..(run + 1) * inner];
        match (runs.inner_kept, x) {
            (true, None) => {
                for (d, g) in db[bo..bo + inner].iter_mut().zip(g) {
                    *d += g;
                }
            }
            (true, Some(x)) => {
                let xr = &x[run * inner..(run + 1) * inner];
                for ((d, g), x) in db[bo..bo + inner].iter_mut().zip(g).zip(xr) {
                    *d += g * x;
                }
            }
            (false, None) => db[bo] += sum(g),
            (false, Some(x)) => {
                db[bo] += dot(g, &x[run * inner..(run + 1) * inner]);
            }
        }
    });
    db
}

/// Sum with 8 independent accumulators (vectorisable).
fn sum(v: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let mut it = v.chunks_exact(8);
    for c in &mut it {
        for (a, x) in acc.iter_mut().zip(c) {
            *a += x;
        }
    }
    acc.iter().sum::<f32>() + it.remainder().iter().sum::<f32>()
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (mut ia, mut ib) = (a.chunks_exact(8), b.chunks_exact(8));
    for (ca, cb) in (&mut ia).zip(&mut ib) {
        for ((s, x), y) in acc.iter_mut().zip(ca).zip(cb) {
            *s += x * y;
        }
    }
    let tail: f32 = ia
        .remainder()
        .iter()
        .zip(ib.remainder())
        .map(|(x, y)| x * y)
        .sum();
    acc.iter().sum::<f32>() + tail
}

/// `x ∘ b` with `b` broadcast; backward `(dy or dy·b, Σ dy or Σ dy·x)`.
#[derive(Debug, Clone, Copy)]
struct BcastBinary {
    mul: bool,
}

impl CustomOp2 for BcastBinary {
    fn name(&self) -> &'static str {
        if self.mul {
            "fram-broadcast-mul"
        } else {
            "fram-broadcast-add"
        }
    }

    cpu_fwd!(2);

    fn bwd(
        &self,
        x: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dx = match (x.track_op(), self.mul) {
            (false, _) => None,
            (true, false) => Some(grad.clone()),
            (true, true) => Some(grad.apply_op2_no_bwd(b, &BcastBinary { mul: true })?),
        };
        let db = if b.track_op() {
            let bshape = b.shape().clone();
            Some(if self.mul {
                grad.apply_op2_no_bwd(x, &SumTo { shape: bshape })?
            } else {
                grad.apply_op1_no_bwd(&SumTo { shape: bshape })?
            })
        } else {
            None
        };
        Ok((dx, db))
    }
}

impl BcastBinary {
    /// The CPU kernel behind `cpu_fwd` (see [`cpu_fwd!`]).
    fn fwd(&self, [(s1, l1), (s2, l2)]: [Input; 2]) -> Result<(CpuStorage, Shape)> {
        let op = self.name();
        let runs = Runs::new(l1.dims(), l2.dims())?;
        let x = f32_slice(s1, l1, op)?;
        let b = f32_slice(s2, l2, op)?;
        let y = binary(&runs, &x, &b, self.mul);
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }
}

/// `dy → Σ dy` (op1) or `(dy, x) → Σ dy·x` (op2) over the dimensions `shape` broadcasts along.
#[derive(Debug, Clone)]
struct SumTo {
    shape: Shape,
}

impl CustomOp1 for SumTo {
    fn name(&self) -> &'static str {
        "fram-sum-to"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let runs = Runs::new(l.dims(), self.shape.dims())?;
        let dy = f32_slice(s, l, CustomOp1::name(self))?;
        Ok((
            CpuStorage::F32(sum_to(&runs, &dy, None)),
            self.shape.clone(),
        ))
    }
}

impl CustomOp2 for SumTo {
    fn name(&self) -> &'static str {
        "fram-mul-sum-to"
    }

    cpu_fwd!(2);
}

impl SumTo {
    /// The CPU kernel behind `cpu_fwd` (see [`cpu_fwd!`]).
    fn fwd(&self, [(s1, l1), (s2, l2)]: [Input; 2]) -> Result<(CpuStorage, Shape)> {
        let op = CustomOp2::name(self);
        if l1.dims() != l2.dims() {
            bail!("{op}: {:?} and {:?} differ", l1.shape(), l2.shape());
        }
        let runs = Runs::new(l1.dims(), self.shape.dims())?;
        let dy = f32_slice(s1, l1, op)?;
        let x = f32_slice(s2, l2, op)?;
        Ok((
            CpuStorage::F32(sum_to(&runs, &dy, Some(&x))),
            self.shape.clone(),
        ))
    }
}

/// `b → b.broadcast_as(shape)` materialised; backward `Σ dy`.
#[derive(Debug, Clone)]
struct Expand {
    shape: Shape,
}

impl CustomOp1 for Expand {
    fn name(&self) -> &'static str {
        "fram-expand"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let runs = Runs::new(self.shape.dims(), l.dims())?;
        let b = f32_slice(s, l, self.name())?;
        let inner = runs.inner;
        let mut y = vec![0f32; runs.x_len];
        runs.for_runs(0, runs.count(), |run, bo| {
            let yr = &mut y[run * inner..(run + 1) * inner];
            if runs.inner_kept {
                yr.copy_from_slice(&b[bo..bo + inner]);
            } else {
                yr.fill(b[bo]);
            }
        });
        Ok((CpuStorage::F32(y), self.shape.clone()))
    }

    fn bwd(&self, b: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.apply_op1_no_bwd(&SumTo {
            shape: b.shape().clone(),
        })?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{assert_close as close, grads_of, randn};
    use candle_core::backprop::GradStore;
    use candle_core::{Device, Var};

    const SHAPES: &[(&[usize], &[usize])] = &[
        (&[3, 5, 7], &[7]),
        (&[3, 5, 7], &[3, 1, 7]),
        (&[3, 5, 7], &[5, 7]),
        (&[3, 5, 7], &[3, 5, 1]),
        (&[3, 5, 7], &[1, 5, 1]),
        (&[3, 5, 7], &[3, 5, 7]),
        (&[3, 5, 7], &[1]),
        (&[2, 3, 4, 5], &[3, 1, 5]),
        (&[2, 1, 4, 9], &[2, 1, 1, 9]),
        (&[4, 33], &[33]),
        (&[1, 1], &[1]),
    ];

    #[test]
    fn add_and_mul_match_candle_in_values_and_gradients() {
        for &(xs, bs) in SHAPES {
            for mul in [false, true] {
                let x = Var::from_tensor(&randn(xs)).unwrap();
                let b = Var::from_tensor(&randn(bs)).unwrap();
                let r = randn(xs);
                let (g1, g2) = binary_grads(&x, &b, &r, mul);
                for v in [&x, &b] {
                    close(g1.get(v).unwrap(), g2.get(v).unwrap(), 1e-5);
                }
            }
        }
    }

    /// `x ∘ b` by [`add`] / [`mul`] and by candle's broadcast op: the values compared, then the
    /// gradients of `Σ (x ∘ b)·r` of each (ours first).
    fn binary_grads(x: &Tensor, b: &Tensor, r: &Tensor, mul: bool) -> (GradStore, GradStore) {
        let (ours, theirs) = if mul {
            (super::mul(x, b).unwrap(), x.broadcast_mul(b).unwrap())
        } else {
            (add(x, b).unwrap(), x.broadcast_add(b).unwrap())
        };
        close(&ours, &theirs, 1e-6);
        (grads_of(ours, r), grads_of(theirs, r))
    }

    #[test]
    fn expand_matches_broadcast_as_in_values_and_gradients() {
        for &(xs, bs) in SHAPES {
            let b = Var::from_tensor(&randn(bs)).unwrap();
            let r = randn(xs);
            let ours = expand(&b, xs).unwrap();
            let theirs = b.broadcast_as(xs).unwrap();
            close(&ours, &theirs, 0.0);
            let g1 = grads_of(ours, &r);
            let g2 = grads_of(theirs, &r);
            close(g1.get(&b).unwrap(), g2.get(&b).unwrap(), 1e-5);
        }
    }

    #[test]
    fn non_contiguous_operands_and_untracked_sides() {
        // x transposed (strided), b a narrowed view; only b is trainable.
        let x = randn(&[7, 5, 3]).transpose(0, 2).unwrap();
        let wide = Var::from_tensor(&randn(&[3, 1, 14])).unwrap();
        let b = wide.narrow(2, 2, 7).unwrap();
        let r = randn(&[3, 5, 7]);
        for mul in [false, true] {
            let (g1, g2) = binary_grads(&x, &b, &r, mul);
            close(g1.get(&wide).unwrap(), g2.get(&wide).unwrap(), 1e-5);
        }
    }

    #[test]
    fn shapes_that_do_not_broadcast_are_errors() {
        let dev = Device::Cpu;
        let x = Tensor::zeros((3, 5), DType::F32, &dev).unwrap();
        for bs in [&[4usize][..], &[2, 3, 5], &[3, 2]] {
            let b = Tensor::zeros(bs, DType::F32, &dev).unwrap();
            assert!(add(&x, &b).is_err(), "{bs:?}");
            assert!(mul(&x, &b).is_err(), "{bs:?}");
        }
        assert!(expand(&x, (3, 4)).is_err());
        // Other dtypes fall back to candle (and agree with it).
        let xd = Tensor::ones((3, 5), DType::F64, &dev).unwrap();
        let bd = Tensor::ones(5, DType::F64, &dev).unwrap();
        let y = add(&xd, &bd).unwrap();
        assert_eq!(y.dtype(), DType::F64);
        assert_eq!(y.sum_all().unwrap().to_scalar::<f64>().unwrap(), 30.0);
    }
}

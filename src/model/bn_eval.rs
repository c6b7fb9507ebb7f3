//! Eval-mode batch norm fused with what follows it in a ResNet block, as one CPU f32 candle
//! custom op: `y = act(x · scale[c] + shift[c] (+ skip))`, `act` the identity or a ReLU.
//!
//! This module owns [`scale_shift_act`], which [`super::resnet::BatchNorm2d`] uses in eval mode
//! (the chunk's encoder): `scale = γ/√(σ²_run + ε)` and `shift = β − μ_run · scale` come from
//! small candle ops (so gradients still reach γ and β), and the three or four full-size passes
//! of `broadcast_mul`, `broadcast_add`, the residual add and the ReLU become one.
//!
//! The backward (one pass for the per-channel sums, one for `dx`) masks `dy` by `y > 0` after a
//! ReLU, torch's convention at 0: `dx = dy'·scale`, `dscale = Σ dy'·x`, `dshift = Σ dy'`,
//! `dskip = dy'`. Gradients are returned detached. Other devices and dtypes keep candle's ops.
use candle_core::{bail, CpuStorage, CustomOp3, DType, Result, Shape, Tensor};
use rayon::prelude::*;

use super::batchnorm::f32_slice;
use super::conv::dims4;
use super::kernel_util::{cpu_fwd, Input};

/// Minimum elements of one rayon task.
const MIN_TASK: usize = 1 << 14;

/// Whether [`scale_shift_act`] runs as the fused op: everything CPU f32, `x` rank 4.
pub fn is_supported(x: &Tensor, scale: &Tensor, skip: Option<&Tensor>) -> bool {
    x.rank() == 4
        && [Some(x), Some(scale), skip]
            .iter()
            .flatten()
            .all(|t| t.device().is_cpu() && t.dtype() == DType::F32)
}

/// `act(x · scale + shift (+ skip))` per channel of `x` `(B, C, H, W)`; `scale` and `shift` of
/// shape `(C)`, `skip` of `x`'s shape, `relu` the activation. CPU f32 (see [`is_supported`]):
/// one fused op; otherwise candle's broadcast ops.
pub fn scale_shift_act(
    x: &Tensor,
    scale: &Tensor,
    shift: &Tensor,
    skip: Option<&Tensor>,
    relu: bool,
) -> Result<Tensor> {
    let (_, c, _, _) = x.dims4()?;
    for (t, name) in [(scale, "scale"), (shift, "shift")] {
        if t.dims() != [c] {
            bail!(
                "batch-norm (eval): {name} has shape {:?}, expected ({c})",
                t.shape()
            );
        }
    }
    if let Some(s) = skip {
        if s.dims() != x.dims() {
            bail!(
                "batch-norm (eval): residual {:?} for input {:?}",
                s.shape(),
                x.shape()
            );
        }
    }
    if !is_supported(x, scale, skip) {
        let b = (1, c, 1, 1);
        let mut y = x
            .broadcast_mul(&scale.reshape(b)?)?
            .broadcast_add(&shift.reshape(b)?)?;
        if let Some(s) = skip {
            y = (y + s)?;
        }
        return if relu { y.relu() } else { Ok(y) };
    }
    let x = x.contiguous()?;
    let ss = Tensor::cat(&[scale, shift], 0)?;
    let skip = match skip {
        Some(s) => Some(s.contiguous()?),
        None => None,
    };
    // Without a residual the third input is `x` again and is not read.
    x.apply_op3(
        &ss,
        skip.as_ref().unwrap_or(&x),
        ScaleShiftAct {
            relu,
            skip: skip.is_some(),
        },
    )
}

/// `act(x · scale[c] + shift[c] (+ skip))` over the `B·C` planes of `hw` values of `x`, `c` the
/// plane's channel, on the rayon threads in runs of whole planes: the forward of this op and of
/// the train-mode ops of [`super::batchnorm`] (same operations in the same order as candle's
/// `broadcast_mul`, `broadcast_add`, `+`, `relu`).
pub(super) fn affine_act(
    x: &[f32],
    hw: usize,
    scale: &[f32],
    shift: &[f32],
    skip: Option<&[f32]>,
    relu: bool,
) -> Vec<f32> {
    let c = scale.len();
    let mut y = vec![0f32; x.len()];
    if hw == 0 || c == 0 {
        return y;
    }
    let per_task = MIN_TASK.div_ceil(hw).max(1);
    let act = |v: f32| if relu { v.max(0.0) } else { v };
    y.par_chunks_mut(per_task * hw)
        .enumerate()
        .for_each(|(t, chunk)| {
            for (j, o) in chunk.chunks_mut(hw).enumerate() {
                let p = t * per_task + j;
                let (a, k) = (scale[p % c], shift[p % c]);
                let xs = &x[p * hw..(p + 1) * hw];
                match skip {
                    Some(s) => {
                        let ss = &s[p * hw..(p + 1) * hw];
                        for ((o, x), s) in o.iter_mut().zip(xs).zip(ss) {
                            *o = act(a * *x + k + *s);
                        }
                    }
                    None => {
                        for (o, x) in o.iter_mut().zip(xs) {
                            *o = act(a * *x + k);
                        }
                    }
                }
            }
        });
    y
}

/// The op over `(x, [scale; shift], skip)`.
#[derive(Debug, Clone, Copy)]
struct ScaleShiftAct {
    relu: bool,
    skip: bool,
}

impl CustomOp3 for ScaleShiftAct {
    fn name(&self) -> &'static str {
        "fram-batch-norm-eval"
    }

    cpu_fwd!(3);

    fn bwd(
        &self,
        x: &Tensor,
        ss: &Tensor,
        skip: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (need_x, need_ss) = (x.track_op(), ss.track_op());
        let need_skip = self.skip && skip.track_op();
        if !(need_x || need_ss || need_skip) {
            return Ok((None, None, None));
        }
        let dy = grad.contiguous()?;
        // dy' (masked after a ReLU), the gradient of the residual and the base of the others.
        let dyp = if self.relu {
            super::pool::relu_backward(res, &dy)?
        } else {
            dy
        };
        let (_, c, _, _) = x.dims4()?;
        let dx = if need_x {
            Some(dyp.broadcast_mul(&ss.narrow(0, 0, c)?.reshape((1, c, 1, 1))?)?)
        } else {
            None
        };
        let dss = if need_ss {
            let dscale = (&dyp * x)?.sum((0, 2, 3))?;
            let dshift = dyp.sum((0, 2, 3))?;
            Some(Tensor::cat(&[dscale, dshift], 0)?)
        } else {
            None
        };
        Ok((dx, dss, need_skip.then_some(dyp)))
    }
}

impl ScaleShiftAct {
    /// The CPU kernel behind `cpu_fwd` (see [`cpu_fwd!`]).
    fn fwd(&self, [(s1, l1), (s2, l2), (s3, l3)]: [Input; 3]) -> Result<(CpuStorage, Shape)> {
        let op = self.name();
        let (_, c, h, w) = dims4(l1, op)?;
        let (x, ss) = (f32_slice(s1, l1, op)?, f32_slice(s2, l2, op)?);
        let skip = if self.skip {
            Some(f32_slice(s3, l3, op)?)
        } else {
            None
        };
        if ss.len() != 2 * c || skip.is_some_and(|s| s.len() != x.len()) {
            bail!(
                "{op}: {} coefficients for {c} channels, input {:?}",
                ss.len(),
                l1.dims()
            );
        }
        let y = affine_act(x, h * w, &ss[..c], &ss[c..], skip, self.relu);
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{randn, rel_err};
    use candle_core::Var;

    /// Values and the gradients of x, scale, shift (and skip) of the fused op against candle's
    /// broadcast ops, under a random upstream gradient.
    fn check(shape: [usize; 4], skip: bool, relu: bool) {
        let tag = format!("{shape:?} skip {skip} relu {relu}");
        let c = shape[1];
        let xv = Var::from_tensor(&randn(&shape)).unwrap();
        let sv = Var::from_tensor(&(randn(&[c]) + 0.5).unwrap()).unwrap();
        let tv = Var::from_tensor(&randn(&[c])).unwrap();
        let kv = Var::from_tensor(&randn(&shape)).unwrap();
        let r = randn(&shape);
        let run = |fused: bool| {
            let k = skip.then(|| kv.as_tensor());
            let y = if fused {
                assert!(is_supported(xv.as_tensor(), sv.as_tensor(), k));
                scale_shift_act(xv.as_tensor(), sv.as_tensor(), tv.as_tensor(), k, relu).unwrap()
            } else {
                let b = (1, c, 1, 1);
                let mut y = xv
                    .as_tensor()
                    .broadcast_mul(&sv.as_tensor().reshape(b).unwrap())
                    .unwrap()
                    .broadcast_add(&tv.as_tensor().reshape(b).unwrap())
                    .unwrap();
                if let Some(k) = k {
                    y = (y + k).unwrap();
                }
                if relu {
                    crate::model::pool::relu(&y).unwrap()
                } else {
                    y
                }
            };
            let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let mut out = vec![y];
            for v in [&xv, &sv, &tv] {
                out.push(g.get(v.as_tensor()).unwrap().clone());
            }
            if skip {
                out.push(g.get(kv.as_tensor()).unwrap().clone());
            } else {
                assert!(g.get(kv.as_tensor()).is_none(), "{tag}: unused residual");
            }
            out
        };
        let (got, want) = (run(true), run(false));
        // The same f32 operations in the same order as candle's ops: equal bit for bit.
        let diff = (&got[0] - &want[0])
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap();
        assert_eq!(diff.to_scalar::<f32>().unwrap(), 0.0, "{tag}: values");
        for (i, (a, b)) in got.iter().zip(&want).enumerate().skip(1) {
            assert!(rel_err(a, b) < 1e-5, "{tag}: output {i}: {}", rel_err(a, b));
        }
    }

    #[test]
    fn matches_candle_ops_in_values_and_gradients() {
        for shape in [[1, 3, 5, 7], [2, 5, 1, 1], [3, 4, 9, 11], [1, 64, 14, 14]] {
            for (skip, relu) in [(false, false), (false, true), (true, true), (true, false)] {
                check(shape, skip, relu);
            }
        }
    }

    #[test]
    fn shapes_are_checked() {
        let x = randn(&[1, 3, 2, 2]);
        assert!(scale_shift_act(&x, &randn(&[2]), &randn(&[3]), None, true).is_err());
        assert!(scale_shift_act(
            &x,
            &randn(&[3]),
            &randn(&[3]),
            Some(&randn(&[1, 3, 2, 1])),
            true
        )
        .is_err());
    }
}

//! In-place CPU kernels for the optimiser's per-step updates: Adam's moments and weights, and
//! the EMA shadow weights, each one pass over flat f32 buffers with no allocation (candle
//! [`InplaceOp3`]s over contiguous storage).
//!
//! They compute exactly what [`super::optim`]'s tensor expressions compute — the same f32
//! operations in the same order, with the same f64 → f32 constants (candle's `affine(a, b)` is
//! `x·(a as f32) + (b as f32)`) — so the fused and the tensor path agree bit for bit; the
//! optimiser uses the tensor path on other devices and dtypes.
//!
//! Large buffers are split across the rayon threads in fixed chunks; every element's result
//! depends on that element only, so the split does not change any value.

use candle_core::{
    bail, CpuStorage, DType, Device, InplaceOp2, InplaceOp3, Layout, Result, Tensor,
};
use rayon::prelude::*;

/// Elements per rayon task (below this, one thread).
const CHUNK: usize = 1 << 15;

/// Whether the fused kernels apply: CPU, f32, contiguous.
pub fn applies(ts: &[&Tensor]) -> bool {
    ts.iter()
        .all(|t| matches!(t.device(), Device::Cpu) && t.dtype() == DType::F32 && t.is_contiguous())
}

fn slice<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [f32]> {
    let (CpuStorage::F32(v), Some((a, b))) = (s, l.contiguous_offsets()) else {
        bail!("{op}: expected a contiguous f32 tensor");
    };
    match v.get(a..b) {
        Some(d) => Ok(d),
        None => bail!("{op}: layout out of the storage's bounds"),
    }
}

fn slice_mut<'a>(s: &'a mut CpuStorage, l: &Layout, op: &str) -> Result<&'a mut [f32]> {
    let (CpuStorage::F32(v), Some((a, b))) = (s, l.contiguous_offsets()) else {
        bail!("{op}: expected a contiguous f32 tensor");
    };
    match v.get_mut(a..b) {
        Some(d) => Ok(d),
        None => bail!("{op}: layout out of the storage's bounds"),
    }
}

/// `dst[i] = f(dst[i], a[i], b[i])` over equal-length buffers, chunked across rayon.
fn zip3(
    dst: &mut [f32],
    a: &[f32],
    b: &[f32],
    op: &str,
    f: impl Fn(f32, f32, f32) -> f32 + Sync,
) -> Result<()> {
    if dst.len() != a.len() || dst.len() != b.len() {
        bail!(
            "{op}: buffer lengths {} / {} / {}",
            dst.len(),
            a.len(),
            b.len()
        );
    }
    let run = |(d, (a, b)): (&mut [f32], (&[f32], &[f32]))| {
        for ((d, a), b) in d.iter_mut().zip(a).zip(b) {
            *d = f(*d, *a, *b);
        }
    };
    if dst.len() <= CHUNK {
        run((dst, (a, b)));
    } else {
        dst.par_chunks_mut(CHUNK)
            .zip(a.par_chunks(CHUNK).zip(b.par_chunks(CHUNK)))
            .for_each(run);
    }
    Ok(())
}

/// The gradient as the optimiser uses it: g·clip (when clipped), plus wd·θ (L2 penalty).
#[derive(Clone, Copy)]
struct Grad {
    clip: Option<f32>,
    wd: Option<f32>,
}

impl Grad {
    #[inline]
    fn of(self, g: f32, theta: f32) -> f32 {
        let g = match self.clip {
            Some(c) => g * c + 0.0,
            None => g,
        };
        match self.wd {
            Some(wd) => g + (theta * wd + 0.0),
            None => g,
        }
    }
}

/// m ← m·β₁ + g·(1−β₁), in place on m; operands (grad, θ).
struct FirstMoment {
    grad: Grad,
    beta1: f32,
    one_minus: f32,
}

impl InplaceOp3 for FirstMoment {
    fn name(&self) -> &'static str {
        "fused-adam-m"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<()> {
        let op = self.name();
        let (g, th) = (slice(s2, l2, op)?, slice(s3, l3, op)?);
        let (grad, b1, omb) = (self.grad, self.beta1, self.one_minus);
        zip3(slice_mut(s1, l1, op)?, g, th, op, |m, g, th| {
            (m * b1 + 0.0) + (grad.of(g, th) * omb + 0.0)
        })
    }
}

/// v ← v·β₂ + g²·(1−β₂), in place on v; operands (grad, θ).
struct SecondMoment {
    grad: Grad,
    beta2: f32,
    one_minus: f32,
}

impl InplaceOp3 for SecondMoment {
    fn name(&self) -> &'static str {
        "fused-adam-v"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<()> {
        let op = self.name();
        let (g, th) = (slice(s2, l2, op)?, slice(s3, l3, op)?);
        let (grad, b2, omb) = (self.grad, self.beta2, self.one_minus);
        zip3(slice_mut(s1, l1, op)?, g, th, op, |v, g, th| {
            let g = grad.of(g, th);
            (v * b2 + 0.0) + (g * g * omb + 0.0)
        })
    }
}

/// θ ← θ − (m·lr/bc₁) / (√v·(1/√bc₂) + ε), in place on θ; operands (m, v).
struct Weights {
    step: f32,
    inv_sqrt_bc2: f32,
    eps: f32,
}

impl InplaceOp3 for Weights {
    fn name(&self) -> &'static str {
        "fused-adam-theta"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<()> {
        let op = self.name();
        let (m, v) = (slice(s2, l2, op)?, slice(s3, l3, op)?);
        let (step, ib, eps) = (self.step, self.inv_sqrt_bc2, self.eps);
        zip3(slice_mut(s1, l1, op)?, m, v, op, |th, m, v| {
            th - (m * step + 0.0) / (v.sqrt() * ib + eps)
        })
    }
}

/// One Adam update of a var in place, as `Adam::step`'s tensor path computes it: `theta` the
/// var's tensor, `m`/`v` its moments, `grad` its raw gradient; `clip` the clip factor when
/// clipped, `wd` the L2 penalty when non-zero; `step = lr / bc1`, `inv_sqrt_bc2 = 1/√bc2`.
#[allow(clippy::too_many_arguments)]
pub fn adam_update(
    theta: &Tensor,
    m: &Tensor,
    v: &Tensor,
    grad: &Tensor,
    clip: Option<f64>,
    wd: Option<f64>,
    (beta1, beta2, eps): (f64, f64, f64),
    (step, inv_sqrt_bc2): (f64, f64),
) -> Result<()> {
    let grad_fn = Grad {
        clip: clip.map(|c| c as f32),
        wd: wd.map(|w| w as f32),
    };
    m.inplace_op3(
        grad,
        theta,
        &FirstMoment {
            grad: grad_fn,
            beta1: beta1 as f32,
            one_minus: (1.0 - beta1) as f32,
        },
    )?;
    v.inplace_op3(
        grad,
        theta,
        &SecondMoment {
            grad: grad_fn,
            beta2: beta2 as f32,
            one_minus: (1.0 - beta2) as f32,
        },
    )?;
    theta.inplace_op3(
        m,
        v,
        &Weights {
            step: step as f32,
            inv_sqrt_bc2: inv_sqrt_bc2 as f32,
            eps: eps as f32,
        },
    )
}

/// shadow ← shadow·d + θ·(1−d), in place on the shadow; operand θ.
struct EmaStep {
    d: f32,
    one_minus: f32,
}

impl InplaceOp2 for EmaStep {
    fn name(&self) -> &'static str {
        "fused-ema"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        let op = self.name();
        let th = slice(s2, l2, op)?;
        let (d, omd) = (self.d, self.one_minus);
        zip3(slice_mut(s1, l1, op)?, th, th, op, |s, th, _| {
            (s * d + 0.0) + (th * omd + 0.0)
        })
    }
}

/// One EMA update of `shadow` from `theta` in place.
pub fn ema_update(shadow: &Tensor, theta: &Tensor, decay: f64) -> Result<()> {
    shadow.inplace_op2(
        theta,
        &EmaStep {
            d: decay as f32,
            one_minus: (1.0 - decay) as f32,
        },
    )
}

//! In-place CPU kernels for the optimiser's per-step updates: Adam's moments and weights and the
//! EMA shadow weights of a var in one pass over its flat f32 buffers ([`adam_update`], nested
//! candle in-place ops), the EMA alone ([`ema_update`]), and the gradient's
//! sum of squares for clipping ([`sum_squares`]); no allocation.
//!
//! They compute exactly what [`super::optim`]'s tensor expressions compute — the same f32
//! operations in the same order, with the same f64 → f32 constants (candle's `affine(a, b)` is
//! `x·(a as f32) + (b as f32)`) — so the fused and the tensor path agree bit for bit; the
//! optimiser uses the tensor path on other devices and dtypes.
//!
//! Large buffers are split across the rayon threads in fixed chunks; every element's result
//! depends on that element only, so the split does not change any value.

use candle_core::{bail, CpuStorage, DType, Device, InplaceOp1, Layout, Result, Storage, Tensor};
use rayon::prelude::*;

use crate::model::batchnorm::{f32_slice, f32_slice_mut, sum_map};

/// Elements per rayon task (below this, one thread).
const CHUNK: usize = 1 << 15;

/// Whether the fused kernels apply: CPU, f32, contiguous.
pub fn applies(ts: &[&Tensor]) -> bool {
    ts.iter()
        .all(|t| matches!(t.device(), Device::Cpu) && t.dtype() == DType::F32 && t.is_contiguous())
}

/// `Σ t²` of a contiguous CPU f32 tensor in one read-only pass, without the full-size `t²`
/// tensor of `sqr().sum_all()`: f32 partial sums in 8 lanes per run of `CHUNK` elements,
/// totalled in f64 in a fixed order (the same value on any thread count). `None` for other
/// tensors.
pub fn sum_squares(t: &Tensor) -> Option<f64> {
    if !applies(&[t]) {
        return None;
    }
    let (storage, layout) = t.storage_and_layout();
    let Storage::Cpu(CpuStorage::F32(data)) = &*storage else {
        return None;
    };
    let (a, b) = layout.contiguous_offsets()?;
    let xs = data.get(a..b)?;
    let parts: Vec<f64> = xs
        .par_chunks(CHUNK)
        .map(|p| sum_map(p, |v| v * v))
        .collect();
    Some(parts.iter().sum())
}

/// Runs `f` on the f32 contents of `t` (contiguous, CPU), writable. candle's in-place op hands
/// out one tensor's storage at a time (under its write lock); nesting calls on distinct tensors
/// gives several at once, which lets one pass update θ, m, v and the EMA shadow together.
fn with_mut(
    t: &Tensor,
    name: &'static str,
    f: impl FnOnce(&mut [f32]) -> Result<()>,
) -> Result<()> {
    struct WithMut<F> {
        name: &'static str,
        f: std::cell::RefCell<Option<F>>,
    }
    impl<F: FnOnce(&mut [f32]) -> Result<()>> InplaceOp1 for WithMut<F> {
        fn name(&self) -> &'static str {
            self.name
        }
        fn cpu_fwd(&self, s: &mut CpuStorage, l: &Layout) -> Result<()> {
            let dst = f32_slice_mut(s, l, self.name)?;
            match self.f.borrow_mut().take() {
                Some(f) => f(dst),
                None => bail!("{}: run twice", self.name),
            }
        }
    }
    t.inplace_op1(&WithMut {
        name,
        f: std::cell::RefCell::new(Some(f)),
    })
}

/// The f32 contents of `t` (contiguous, CPU), read-only, for the duration of `f`.
fn with_ref(t: &Tensor, name: &'static str, f: impl FnOnce(&[f32]) -> Result<()>) -> Result<()> {
    let (storage, layout) = t.storage_and_layout();
    let Storage::Cpu(cpu) = &*storage else {
        bail!("{name}: expected a CPU tensor");
    };
    f(f32_slice(cpu, layout, name)?)
}

/// One Adam update of a var in place, as `Adam::step`'s tensor path computes it, and, with
/// `ema = Some((shadow, d))`, the EMA update of its shadow from the new weights
/// (shadow ← shadow·d + θ·(1−d), as [`ema_update`]): one pass over the buffers instead of one
/// per updated buffer. `theta` the var's tensor, `m`/`v` its moments, `grad` its raw gradient;
/// `clip` the clip factor when clipped, `wd` the L2 penalty when non-zero;
/// `step = lr / bc1`, `inv_sqrt_bc2 = 1/√bc2`. The tensors must be distinct.
#[allow(clippy::too_many_arguments)]
pub fn adam_update(
    theta: &Tensor,
    m: &Tensor,
    v: &Tensor,
    grad: &Tensor,
    ema: Option<(&Tensor, f64)>,
    clip: Option<f64>,
    wd: Option<f64>,
    (beta1, beta2, eps): (f64, f64, f64),
    (step, inv_sqrt_bc2): (f64, f64),
) -> Result<()> {
    let (clip, wd) = (clip.map(|c| c as f32), wd.map(|w| w as f32));
    let (b1, omb1) = (beta1 as f32, (1.0 - beta1) as f32);
    let (b2, omb2) = (beta2 as f32, (1.0 - beta2) as f32);
    let (step, ib, eps) = (step as f32, inv_sqrt_bc2 as f32, eps as f32);
    let (d, omd) = ema.map_or((0.0, 0.0), |(_, d)| (d as f32, (1.0 - d) as f32));
    // Per element, the same f32 operations in the same order as the tensor path.
    let update = move |th: &mut f32, m: &mut f32, v: &mut f32, g: f32, s: Option<&mut f32>| {
        // The gradient as the optimiser uses it: g·clip (when clipped), plus wd·θ (L2 penalty).
        let g = match clip {
            Some(c) => g * c + 0.0,
            None => g,
        };
        let g = match wd {
            Some(wd) => g + (*th * wd + 0.0),
            None => g,
        };
        // m ← m·β₁ + g·(1−β₁); v ← v·β₂ + g²·(1−β₂)
        *m = (*m * b1 + 0.0) + (g * omb1 + 0.0);
        *v = (*v * b2 + 0.0) + (g * g * omb2 + 0.0);
        // θ ← θ − (m·lr/bc₁) / (√v·(1/√bc₂) + ε)
        *th -= (*m * step + 0.0) / (v.sqrt() * ib + eps);
        if let Some(s) = s {
            *s = (*s * d + 0.0) + (*th * omd + 0.0);
        }
    };
    let chunk =
        |th: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32], s: Option<&mut [f32]>| match s {
            Some(s) => {
                for ((((th, m), v), g), s) in th.iter_mut().zip(m).zip(v).zip(g).zip(s) {
                    update(th, m, v, *g, Some(s));
                }
            }
            None => {
                for (((th, m), v), g) in th.iter_mut().zip(m).zip(v).zip(g) {
                    update(th, m, v, *g, None);
                }
            }
        };
    let name = "fused-adam";
    with_ref(grad, name, |g| {
        with_mut(theta, name, |th| {
            with_mut(m, name, |m| {
                with_mut(v, name, |v| {
                    let n = th.len();
                    if m.len() != n || v.len() != n || g.len() != n {
                        bail!(
                            "{name}: buffer lengths {n} / {} / {} / {}",
                            m.len(),
                            v.len(),
                            g.len()
                        );
                    }
                    let mut body = |s: Option<&mut [f32]>| -> Result<()> {
                        if s.as_ref().is_some_and(|s| s.len() != n) {
                            bail!("{name}: the EMA shadow's length differs from the var's");
                        }
                        if n <= CHUNK {
                            chunk(th, m, v, g, s);
                            return Ok(());
                        }
                        let parts = th
                            .par_chunks_mut(CHUNK)
                            .zip(m.par_chunks_mut(CHUNK))
                            .zip(v.par_chunks_mut(CHUNK))
                            .zip(g.par_chunks(CHUNK));
                        match s {
                            Some(s) => parts
                                .zip(s.par_chunks_mut(CHUNK))
                                .for_each(|((((th, m), v), g), s)| chunk(th, m, v, g, Some(s))),
                            None => parts.for_each(|(((th, m), v), g)| chunk(th, m, v, g, None)),
                        }
                        Ok(())
                    };
                    match ema {
                        Some((shadow, _)) => with_mut(shadow, name, |s| body(Some(s))),
                        None => body(None),
                    }
                })
            })
        })
    })
}

/// One EMA update in place: shadow ← shadow·d + θ·(1−d).
pub fn ema_update(shadow: &Tensor, theta: &Tensor, decay: f64) -> Result<()> {
    let (d, omd) = (decay as f32, (1.0 - decay) as f32);
    let name = "fused-ema";
    with_ref(theta, name, |th| {
        with_mut(shadow, name, |s| {
            if s.len() != th.len() {
                bail!("{name}: buffer lengths {} / {}", s.len(), th.len());
            }
            let run = |(s, th): (&mut [f32], &[f32])| {
                for (s, th) in s.iter_mut().zip(th) {
                    *s = (*s * d + 0.0) + (*th * omd + 0.0);
                }
            };
            if s.len() <= CHUNK {
                run((s, th));
            } else {
                s.par_chunks_mut(CHUNK)
                    .zip(th.par_chunks(CHUNK))
                    .for_each(run);
            }
            Ok(())
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sum_squares_matches_candle_and_skips_what_it_cannot_read() {
        // Below and above CHUNK, and a length that is not a multiple of the 8 lanes.
        for n in [7usize, 40_000, 100_003] {
            let v: Vec<f32> = (0..n)
                .map(|i| ((i * 37 % 101) as f32 - 50.0) / 7.0)
                .collect();
            let t = Tensor::new(v.as_slice(), &Device::Cpu).expect("tensor");
            let want: f64 = v.iter().map(|x| f64::from(*x) * f64::from(*x)).sum();
            let candle = f64::from(
                t.sqr()
                    .and_then(|s| s.sum_all())
                    .and_then(|s| s.to_scalar::<f32>())
                    .expect("sum"),
            );
            let got = sum_squares(&t).expect("a contiguous CPU f32 tensor");
            assert!(
                (got - want).abs() <= 1e-6 * want,
                "{n}: {got} vs exact {want}"
            );
            assert!(
                (got - candle).abs() <= 1e-5 * want,
                "{n}: {got} vs candle {candle}"
            );
        }
        let m = Tensor::arange(0f32, 12.0, &Device::Cpu)
            .and_then(|t| t.reshape((3, 4)))
            .expect("matrix");
        assert!(sum_squares(&m.t().expect("transpose")).is_none());
        assert!(sum_squares(&m.to_dtype(DType::F64).expect("f64")).is_none());
        assert_eq!(
            sum_squares(&m),
            Some((0..12).map(|i| f64::from(i * i)).sum())
        );
    }
}

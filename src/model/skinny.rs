//! `y = x Wᵀ` for inputs of few rows (a batch-1 action chunk's tokens, c_t, e_ℓ), as one CPU
//! f32 candle custom op with a backward.
//!
//! This module owns [`matmul_t`], which [`super::layers::Linear`] uses when [`applies`]. A
//! general matrix product packs both operands into panels sized for large products; with a
//! handful of rows that packing and the padding of the row panel cost more than the product
//! itself (with gemm's AVX-512 kernels a 16-row flow step took 27 ms, against 16 ms with its
//! AVX2 kernels). Here every output is a dot product of a row of `x` with a row of `W`, both
//! contiguous: tiles of 2 rows of `x` × 4 rows of `W` are accumulated in AVX2 FMA registers, so
//! `W` is read once from memory and each row block of it stays in L1 while every row of `x`
//! passes. Blocks of `W` rows are split across the rayon threads.
//!
//! Backward (`dx = dy W`, `dW = dyᵀ x`, summed over every leading dimension) uses candle's own
//! matrix products, as its `matmul` backward does. The sums run in another order than gemm's,
//! so values agree with candle's product to f32 rounding, not bit for bit.
use candle_core::{bail, CpuStorage, CustomOp2, DType, Result, Shape, Tensor, D};
use rayon::prelude::*;

use super::batchnorm::f32_slice;
use super::kernel_util::{cpu_fwd, Input};

/// Rows of `x` (the product of its leading dimensions) up to which [`applies`] holds.
pub const MAX_ROWS: usize = 32;

/// Rows of `W` per rayon task.
const ROWS_PER_TASK: usize = 32;

/// Multiply-adds below which the product runs on the calling thread.
const SERIAL_MACS: usize = 1 << 16;

/// Whether [`matmul_t`] serves `x · wᵀ`: both f32, contiguous, on the CPU, `w` 2-D, at most
/// [`MAX_ROWS`] rows of `x`, and a CPU with AVX2 and FMA.
pub fn applies(x: &Tensor, w: &Tensor) -> bool {
    let rows = x
        .dims()
        .split_last()
        .map(|(_, lead)| lead.iter().product::<usize>());
    x.device().is_cpu()
        && w.device().is_cpu()
        && x.dtype() == DType::F32
        && w.dtype() == DType::F32
        && x.is_contiguous()
        && w.is_contiguous()
        && x.rank() >= 2
        && w.rank() == 2
        && rows.is_some_and(|r| (1..=MAX_ROWS).contains(&r))
        && has_avx2_fma()
}

fn has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// `x · wᵀ` for `x` (…, k) and `w` (n, k): (…, n). Errors where [`applies`] does not hold.
pub fn matmul_t(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    if !applies(x, w) {
        bail!(
            "skinny matmul: needs contiguous f32 CPU tensors, x with 1..={MAX_ROWS} rows, a 2-D \
             w and AVX2 + FMA (x {:?}, w {:?})",
            x.shape(),
            w.shape()
        );
    }
    x.apply_op2(w, SkinnyMatmul)
}

struct SkinnyMatmul;

impl CustomOp2 for SkinnyMatmul {
    fn name(&self) -> &'static str {
        "skinny-matmul"
    }

    cpu_fwd!(2);

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (k, n) = (x.dim(D::Minus1)?, w.dim(0)?);
        let dy = dy.reshape(((), n))?;
        let dx = dy.matmul(w)?.reshape(x.shape())?;
        let dw = dy.t()?.matmul(&x.reshape(((), k))?)?;
        Ok((Some(dx), Some(dw)))
    }
}

impl SkinnyMatmul {
    /// The CPU kernel behind `cpu_fwd` (see [`cpu_fwd!`]).
    fn fwd(&self, [(s1, l1), (s2, l2)]: [Input; 2]) -> Result<(CpuStorage, Shape)> {
        let name = self.name();
        let (x, w) = (f32_slice(s1, l1, name)?, f32_slice(s2, l2, name)?);
        let Some((&k, lead)) = l1.dims().split_last() else {
            bail!("{name}: x is a scalar");
        };
        let (n, kw) = l2.shape().dims2()?;
        if kw != k {
            bail!("{name}: x has {k} columns, w {kw}");
        }
        let m: usize = lead.iter().product();
        let mut dims = lead.to_vec();
        dims.push(n);
        Ok((CpuStorage::F32(product(x, w, m, n, k)), Shape::from(dims)))
    }
}

/// y (m × n, row-major) = x (m × k) · wᵀ (w: n × k).
fn product(x: &[f32], w: &[f32], m: usize, n: usize, k: usize) -> Vec<f32> {
    // yᵀ (n × m) is computed by blocks of W's rows (each block's outputs contiguous), then
    // transposed: m·n values, small next to the m·n·k multiply-adds.
    let mut yt = vec![0f32; n * m];
    if k > 0 && m > 0 {
        let block = |(bi, out): (usize, &mut [f32])| {
            let j0 = bi * ROWS_PER_TASK;
            let rows = out.len() / m;
            // SAFETY: `applies` checked AVX2 and FMA; the slices hold m·k, (j0 + rows)·k and
            // rows·m values, as `kernel::block` reads and writes.
            #[cfg(target_arch = "x86_64")]
            unsafe {
                kernel::block(x, &w[j0 * k..(j0 + rows) * k], out, m, k)
            }
        };
        if m * n * k <= SERIAL_MACS {
            yt.chunks_mut(ROWS_PER_TASK * m).enumerate().for_each(block);
        } else {
            yt.par_chunks_mut(ROWS_PER_TASK * m)
                .enumerate()
                .for_each(block);
        }
    }
    let mut y = vec![0f32; m * n];
    for (j, col) in yt.chunks_exact(m.max(1)).enumerate().take(n) {
        for (i, v) in col.iter().enumerate() {
            y[i * n + j] = *v;
        }
    }
    y
}

#[cfg(target_arch = "x86_64")]
mod kernel {
    use std::arch::x86_64::*;

    /// yt (rows × m) = w (rows × k) · xᵀ (x: m × k), by tiles of 2 rows of x × 4 rows of w.
    ///
    /// # Safety
    /// AVX2 and FMA must be available; `x` holds m·k values, `w` rows·k, `yt` rows·m.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn block(x: &[f32], w: &[f32], yt: &mut [f32], m: usize, k: usize) {
        let rows = yt.len() / m;
        debug_assert!(x.len() >= m * k && w.len() >= rows * k);
        let mut j = 0;
        while j < rows {
            let c = (rows - j).min(4);
            let mut i = 0;
            while i < m {
                let r = (m - i).min(2);
                macro_rules! run {
                    ($r:literal, $c:literal) => {
                        store::<$r, $c>(tile::<$r, $c>(x, w, i, j, k), yt, i, j, m)
                    };
                }
                match (r, c) {
                    (2, 4) => run!(2, 4),
                    (2, 3) => run!(2, 3),
                    (2, 2) => run!(2, 2),
                    (2, _) => run!(2, 1),
                    (_, 4) => run!(1, 4),
                    (_, 3) => run!(1, 3),
                    (_, 2) => run!(1, 2),
                    (_, _) => run!(1, 1),
                }
                i += r;
            }
            j += c;
        }
    }

    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn store<const R: usize, const C: usize>(
        t: [[f32; C]; R],
        yt: &mut [f32],
        i: usize,
        j: usize,
        m: usize,
    ) {
        for (r, row) in t.iter().enumerate() {
            for (c, v) in row.iter().enumerate() {
                yt[(j + c) * m + i + r] = *v;
            }
        }
    }

    /// The R × C dot products of x's rows i.. and w's rows j.. (k values each).
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn tile<const R: usize, const C: usize>(
        x: &[f32],
        w: &[f32],
        i: usize,
        j: usize,
        k: usize,
    ) -> [[f32; C]; R] {
        let xp: [*const f32; R] = std::array::from_fn(|r| x.as_ptr().add((i + r) * k));
        let wp: [*const f32; C] = std::array::from_fn(|c| w.as_ptr().add((j + c) * k));
        let mut acc = [[_mm256_setzero_ps(); C]; R];
        let k8 = k / 8 * 8;
        let mut p = 0;
        while p < k8 {
            let wv: [__m256; C] = std::array::from_fn(|c| _mm256_loadu_ps(wp[c].add(p)));
            for r in 0..R {
                let xv = _mm256_loadu_ps(xp[r].add(p));
                for c in 0..C {
                    acc[r][c] = _mm256_fmadd_ps(xv, wv[c], acc[r][c]);
                }
            }
            p += 8;
        }
        let mut out = [[0f32; C]; R];
        for r in 0..R {
            for c in 0..C {
                let mut s = hsum(acc[r][c]);
                for q in k8..k {
                    s += *xp[r].add(q) * *wp[c].add(q);
                }
                out[r][c] = s;
            }
        }
        out
    }

    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn hsum(v: __m256) -> f32 {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        _mm_cvtss_f32(_mm_add_ss(s, _mm_shuffle_ps(s, s, 0x55)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util::rng::SplitMix64;
    use candle_core::{Device, Var};

    fn rand(shape: &[usize], seed: u64) -> Tensor {
        let n = shape.iter().product();
        let v: Vec<f32> = SplitMix64::new(seed)
            .uniforms(n, -1.0, 1.0)
            .into_iter()
            .map(|v| v as f32)
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn max_rel(a: &Tensor, b: &Tensor) -> f32 {
        let a: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<f32> = b.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(a.len(), b.len());
        let scale = b.iter().fold(1e-6f32, |s, v| s.max(v.abs()));
        a.iter()
            .zip(&b)
            .fold(0f32, |m, (x, y)| m.max((x - y).abs() / scale))
    }

    #[test]
    fn matches_candles_matmul_in_values_and_gradients_at_odd_sizes() {
        if !has_avx2_fma() {
            eprintln!("no AVX2 + FMA: the kernel does not apply on this CPU");
            return;
        }
        // Rows 1..MAX_ROWS with 3-D inputs; k below, at and off the 8-lane width; n off the
        // 4-row tiles and above one rayon task; one product large enough to run in parallel.
        let cases: [(&[usize], usize); 7] = [
            (&[1, 1, 5], 3),
            (&[1, 16, 512], 517),
            (&[3, 7], 1),
            (&[2, 3, 9], 33),
            (&[32, 64], 64),
            (&[1, 1, 1024], 2048),
            (&[5, 8], 130),
        ];
        for (ci, (xs, n)) in cases.iter().enumerate() {
            let k = *xs.last().unwrap();
            let x = Var::from_tensor(&rand(xs, 10 + ci as u64)).unwrap();
            let w = Var::from_tensor(&rand(&[*n, k], 20 + ci as u64)).unwrap();
            assert!(applies(x.as_tensor(), w.as_tensor()), "case {ci}");
            let got = matmul_t(x.as_tensor(), w.as_tensor()).unwrap();
            let want = x
                .as_tensor()
                .broadcast_matmul(&w.as_tensor().t().unwrap())
                .unwrap();
            assert_eq!(got.dims(), want.dims(), "case {ci}");
            assert!(max_rel(&got, &want) < 1e-5, "case {ci}: values");
            // Gradients of a weighted sum, against candle's matmul backward.
            let g = rand(want.dims(), 30 + ci as u64);
            let ga = (&got * &g).unwrap().sum_all().unwrap().backward().unwrap();
            let gb = (&want * &g).unwrap().sum_all().unwrap().backward().unwrap();
            for v in [&x, &w] {
                let (a, b) = (ga.get(v).unwrap(), gb.get(v).unwrap());
                assert_eq!(a.dims(), b.dims(), "case {ci}");
                assert!(max_rel(a, b) < 1e-5, "case {ci}: gradient");
            }
        }
    }

    #[test]
    fn refuses_what_it_does_not_serve() {
        let w = rand(&[4, 8], 1);
        assert!(!applies(&rand(&[MAX_ROWS + 1, 8], 2), &w));
        assert!(!applies(&rand(&[8], 2), &w), "a 1-D x has no rows");
        let xt = rand(&[8, 3], 3).t().unwrap();
        assert!(!applies(&xt, &w), "non-contiguous x");
        assert!(!applies(
            &rand(&[2, 8], 2).to_dtype(DType::BF16).unwrap(),
            &w
        ));
        assert!(matmul_t(&rand(&[MAX_ROWS + 1, 8], 2), &w).is_err());
        if has_avx2_fma() {
            assert!(matmul_t(&rand(&[2, 7], 2), &w).is_err(), "k mismatch");
        }
    }
}

//! Helpers shared by the crate's unit tests: reproducible random tensors ([`randn`], drawn
//! from the crate's seeded RNG, `util::rng::SplitMix64`), comparisons of a kernel against a
//! reference (`rel_err`, `assert_close`, `max_abs_diff`, …), the usual test losses
//! (`grads_of`, `grads_of_sq`, `dot`) and the one finite-difference gradient checker,
//! [`check_gradient`].
use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor};

thread_local! {
    /// Calls of [`randn`] so far on this thread (libtest runs each test on its own thread).
    static DRAWS: std::cell::Cell<u64> = const { std::cell::Cell::new(0) };
}

/// A standard-normal f32 tensor on the CPU, reproducible: the n-th call of a test draws the
/// same values on every run (splitmix64 + Box–Muller, seeded by n), so a tolerance that fails
/// fails every time instead of once in a while.
pub fn randn(shape: &[usize]) -> Tensor {
    let n = DRAWS.with(|d| {
        let n = d.get();
        d.set(n + 1);
        n
    });
    let mut rng = crate::util::rng::SplitMix64::new(0x9E37_79B9_7F4A_7C15u64.wrapping_mul(n + 1));
    // In (0, 1], so that the logarithm below is finite.
    let mut next = || rng.uniform() + f64::EPSILON;
    let len: usize = shape.iter().product();
    let mut v = Vec::with_capacity(len);
    while v.len() < len {
        let (u1, u2) = (next(), next());
        let r = (-2.0 * u1.min(1.0).ln()).sqrt();
        let t = std::f64::consts::TAU * u2;
        v.push((r * t.cos()) as f32);
        v.push((r * t.sin()) as f32);
    }
    v.truncate(len);
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

/// max |t| of an f32 tensor.
pub fn max_abs(t: &Tensor) -> f32 {
    t.abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// max |a − b| / (1 + max |b|).
pub fn rel_err(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    max_abs(&(a - b).unwrap()) / (1.0 + max_abs(b))
}

/// The gradients of `Σ y·r` (a random projection of `y`), for comparing a kernel's backward with
/// a reference's on the same `r`.
pub fn grads_of(y: Tensor, r: &Tensor) -> GradStore {
    (y * r).unwrap().sum_all().unwrap().backward().unwrap()
}

/// `|a − b| ≤ tol·(1 + |b|)` element by element, naming the first element that is not.
pub fn assert_close(a: &Tensor, b: &Tensor, tol: f32) {
    assert_eq!(a.dims(), b.dims());
    let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        assert!(
            (x - y).abs() <= tol * (1.0 + y.abs()),
            "element {i}: {x} vs {y}"
        );
    }
}

/// The values of `t` (any float dtype) as f64, flattened.
pub fn values(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

/// `Σ t·r` in f64 over the values of `t` (row-major), in order.
pub fn dot(t: &Tensor, r: &[f64]) -> f64 {
    values(t).iter().zip(r).map(|(a, b)| a * b).sum()
}

/// max |a − b| (any float dtype, the difference taken in it) as f64.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f64>()
        .unwrap()
}

/// Σ |t| of an f32 tensor.
pub fn abs_sum(t: &Tensor) -> f32 {
    t.abs()
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// The gradients of `Σ y²`.
pub fn grads_of_sq(y: &Tensor) -> GradStore {
    y.sqr().unwrap().sum_all().unwrap().backward().unwrap()
}

/// `t` narrowed by each `(dim, start, len)` in turn: a view with an offset and gaps.
pub fn narrowed(t: &Tensor, ranges: &[(usize, usize, usize)]) -> Tensor {
    ranges.iter().fold(t.clone(), |t, &(dim, start, len)| {
        t.narrow(dim, start, len).unwrap()
    })
}

/// Checks `analytic` (the gradient of `loss` at `x`) against central differences at the flat
/// (row-major) indices `at`, and returns the numeric gradients there, in order.
///
/// Element `i` of `x` is moved by `±eps` in f64 and `loss` is evaluated on a fresh tensor of
/// `x`'s shape, dtype and device holding those values (rounded to `x`'s dtype: an f32 `x` moves
/// by `eps` up to f32 rounding, so it needs a large `eps`). The numeric gradient
/// `(L(x + eps) − L(x − eps)) / 2eps` must satisfy
/// `|numeric − analytic| < tol · (1 + max(|numeric|, |analytic|))`; the first index that does
/// not fails the test with its numeric and analytic values. `loss` may have side effects (set a
/// variable from its argument); restoring them afterwards is the caller's.
#[track_caller]
pub fn check_gradient(
    name: &str,
    x: &Tensor,
    analytic: &Tensor,
    at: impl IntoIterator<Item = usize>,
    eps: f64,
    tol: f64,
    loss: impl Fn(&Tensor) -> f64,
) -> Vec<f64> {
    assert_eq!(analytic.dims(), x.dims(), "{name}: gradient shape");
    let (xv, av) = (values(x), values(analytic));
    let loss_at = |i: usize, delta: f64| {
        let mut v = xv.clone();
        v[i] += delta;
        let t = Tensor::from_vec(v, x.dims(), x.device()).unwrap();
        loss(&t.to_dtype(x.dtype()).unwrap())
    };
    let mut numerics = Vec::new();
    for i in at {
        let numeric = (loss_at(i, eps) - loss_at(i, -eps)) / (2.0 * eps);
        let a = av[i];
        assert!(
            (numeric - a).abs() < tol * (1.0 + numeric.abs().max(a.abs())),
            "{name}[{i}]: numeric {numeric}, analytic {a} (eps {eps}, tol {tol})"
        );
        numerics.push(numeric);
    }
    numerics
}

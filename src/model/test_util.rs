//! Helpers shared by the model's unit tests (custom kernels against candle's own ops).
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

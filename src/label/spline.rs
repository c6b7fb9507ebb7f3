//! Knot-constrained piecewise cubic B-spline fitting and equal-arc-length resampling, used to
//! turn the end-effector positions of a label interval `[t, e(t)]` into the K trajectory points
//! of a FRAM label (paper §III-C). This module owns only the position curve: orientation
//! interpolation at the returned parameter values is done by the caller.
//!
//! # Method
//!
//! * **Anchors.** The caller names sample indices the curve must pass through exactly (the
//!   current position, the positions where the gripper switches); the first and last sample are
//!   always anchors. Between two consecutive anchors `a < b` the curve is an independent
//!   *clamped* (open-uniform) cubic B-spline over the parameter range `[times[a], times[b]]`, so
//!   the whole curve is C0 at anchors (the motion may reverse at a gripper switch) and C2 inside
//!   a segment.
//! * **Knots.** A segment spanning `T = times[b] - times[a]` uses `S = clamp(ceil(T / knot_spacing), 1, m)`
//!   uniform knot spans (`m = b - a`, so at most one span per sample interval), i.e.
//!   `n = S + 3` control points (`n >= 4`, `n <= m + 3`).
//! * **Fit.** The first and last control point are fixed to `points[a]` and `points[b]`; a
//!   clamped B-spline interpolates its end control points, so the anchors are hit exactly. The
//!   `n - 2` interior control points minimise
//!   `Σ_{i=a..=b} ||S(times[i]) - points[i]||² + smoothing · Σ_j ||δ²c_j||²`,
//!   where `δ²c_j` is the second *divided* difference of the control points over their Greville
//!   abscissae, scaled by the knot span (it equals the plain second difference
//!   `c_{j+2} - 2c_{j+1} + c_j` in the uniform interior of the knot vector, and differs only
//!   next to the clamped ends, whose Greville abscissae are not uniformly spaced). Using the
//!   divided form makes the penalty vanish exactly on straight lines traversed at constant speed,
//!   so such input is reproduced to rounding error whatever the smoothing weight, while still
//!   making every segment well posed for `smoothing > 0` (a segment without interior samples
//!   becomes the straight constant-speed line between its anchors). The small dense normal
//!   equations (`n - 2` unknowns, 3 right-hand sides) are solved by Cholesky, falling back to LU;
//!   a system that is still singular (only possible with `smoothing == 0`) is an error.
//! * **Evaluation.** Each knot span is converted once to a cubic polynomial in a local variable
//!   `x ∈ [0, 1]` and evaluated by Horner's rule. A span's polynomial is exact at `x = 0`, and a
//!   segment's first span starts at its anchor, so `eval(times[anchor])` returns the anchor point
//!   bit for bit (the curve end, `t_end`, is special-cased likewise).
//! * **Arc length.** The curve is evaluated densely (16 evaluations per unit of parameter, at
//!   least 256 over the whole curve), chord lengths are accumulated, and the parameters at
//!   `s_i = L·i/(K−1)` are found by linear interpolation between dense samples; points are then
//!   `eval(tau_i)`, except the first and last, which are the exact end anchors. A curve shorter
//!   than `1e-12` yields K copies of the start point at `t_start`.

use nalgebra::{DMatrix, Vector3};

/// Dense evaluations per unit of parameter when measuring arc length.
const DENSITY_PER_UNIT: f64 = 16.0;
/// Minimum number of dense evaluations over the whole curve.
const MIN_DENSE_SAMPLES: f64 = 256.0;
/// Curves shorter than this are treated as motionless.
const MIN_LENGTH: f64 = 1e-12;

/// Why a spline could not be fitted.
#[derive(Debug, thiserror::Error)]
pub enum SplineError {
    /// `times` and `points` differ in length.
    #[error("times has {times} entries but points has {points}")]
    LengthMismatch { times: usize, points: usize },
    /// Fewer than two samples.
    #[error("need at least 2 samples, got {got}")]
    TooFewSamples { got: usize },
    /// `times[index] <= times[index - 1]`.
    #[error("times must be strictly increasing (index {index})")]
    NonIncreasingTimes { index: usize },
    /// A time or a point coordinate at `index` is NaN or infinite.
    #[error("non-finite time or point at index {index}")]
    NonFinite { index: usize },
    /// An anchor index is out of range.
    #[error("anchor index {index} out of range for {len} samples")]
    BadAnchor { index: usize, len: usize },
    /// `knot_spacing` (must be finite and > 0) or `smoothing` (must be finite and >= 0) is invalid.
    #[error("invalid parameter {name} = {value}")]
    BadParameter { name: &'static str, value: f64 },
    /// The normal equations of the segment starting at sample `start` are singular
    /// (only possible with `smoothing == 0`).
    #[error("singular least-squares system for the segment starting at sample {start}")]
    Singular { start: usize },
}

/// One anchor-to-anchor segment: `n_spans` uniform knot spans of parameter length `h`.
#[derive(Debug, Clone)]
struct Segment {
    t0: f64,
    h: f64,
    first_span: usize,
    n_spans: usize,
}

/// A C0-at-anchors, C2-elsewhere piecewise cubic curve fitted by [`PiecewiseCubic::fit`].
#[derive(Debug, Clone)]
pub struct PiecewiseCubic {
    segments: Vec<Segment>,
    /// Segment start times (parallel to `segments`), for the span lookup.
    starts: Vec<f64>,
    /// Power-basis coefficients `[a, b, c, d]` of each span: `a + b x + c x² + d x³`, `x ∈ [0,1]`.
    spans: Vec<[Vector3<f64>; 4]>,
    t_start: f64,
    t_end: f64,
    start: Vector3<f64>,
    end: Vector3<f64>,
}

/// K points at equal arc length along a curve, see [`PiecewiseCubic::resample_arc_length`].
#[derive(Debug, Clone, PartialEq)]
pub struct ArcSamples {
    /// Curve parameter (time) of each point, non-decreasing.
    pub taus: Vec<f64>,
    /// The points themselves.
    pub points: Vec<Vector3<f64>>,
    /// Total arc length of the curve (dense chord approximation).
    pub length: f64,
}

impl PiecewiseCubic {
    /// Fit the curve.
    ///
    /// `times`: strictly increasing parameter values (frame indices as f64); `points`: same
    /// length (>= 2); `anchors`: indices into `times`/`points` the curve must pass through
    /// exactly (0 and n-1 are always anchors, added if missing; duplicates/unsorted accepted);
    /// `knot_spacing`: target parameter distance between interior B-spline knots (e.g. 8.0
    /// frames); `smoothing`: weight of the second-difference penalty (e.g. 1e-3; 0 is allowed but
    /// may make short segments singular).
    pub fn fit(
        times: &[f64],
        points: &[Vector3<f64>],
        anchors: &[usize],
        knot_spacing: f64,
        smoothing: f64,
    ) -> Result<Self, SplineError> {
        let n = times.len();
        if points.len() != n {
            return Err(SplineError::LengthMismatch {
                times: n,
                points: points.len(),
            });
        }
        if n < 2 {
            return Err(SplineError::TooFewSamples { got: n });
        }
        if !(knot_spacing.is_finite() && knot_spacing > 0.0) {
            return Err(SplineError::BadParameter {
                name: "knot_spacing",
                value: knot_spacing,
            });
        }
        if !(smoothing.is_finite() && smoothing >= 0.0) {
            return Err(SplineError::BadParameter {
                name: "smoothing",
                value: smoothing,
            });
        }
        for (i, (t, p)) in times.iter().zip(points).enumerate() {
            if !t.is_finite() || !p.iter().all(|c| c.is_finite()) {
                return Err(SplineError::NonFinite { index: i });
            }
            if i > 0 && *t <= times[i - 1] {
                return Err(SplineError::NonIncreasingTimes { index: i });
            }
        }
        let mut knots: Vec<usize> = Vec::with_capacity(anchors.len() + 2);
        knots.push(0);
        knots.push(n - 1);
        for &a in anchors {
            if a >= n {
                return Err(SplineError::BadAnchor { index: a, len: n });
            }
            knots.push(a);
        }
        knots.sort_unstable();
        knots.dedup();

        let mut curve = PiecewiseCubic {
            segments: Vec::with_capacity(knots.len() - 1),
            starts: Vec::with_capacity(knots.len() - 1),
            spans: Vec::new(),
            t_start: times[0],
            t_end: times[n - 1],
            start: points[0],
            end: points[n - 1],
        };
        for w in knots.windows(2) {
            fit_segment(
                &mut curve,
                times,
                points,
                w[0],
                w[1],
                knot_spacing,
                smoothing,
            )?;
        }
        Ok(curve)
    }

    /// Curve point at parameter `tau`, clamped into `[t_start, t_end]` (NaN maps to `t_start`).
    pub fn eval(&self, tau: f64) -> Vector3<f64> {
        if tau >= self.t_end {
            return self.end;
        }
        if tau.is_nan() || tau <= self.t_start {
            return self.start;
        }
        // Last segment whose start is <= tau (the first one starts at t_start < tau).
        let k = self.starts.partition_point(|&s| s <= tau).saturating_sub(1);
        let seg = &self.segments[k];
        let u = (tau - seg.t0) / seg.h;
        let s = locate(u, seg.n_spans);
        horner(&self.spans[seg.first_span + s], u - s as f64)
    }

    /// First parameter value (`times[0]`).
    #[cfg(test)]
    pub fn t_start(&self) -> f64 {
        self.t_start
    }

    /// Last parameter value (`times[n - 1]`).
    #[cfg(test)]
    pub fn t_end(&self) -> f64 {
        self.t_end
    }

    /// K points at equal arc length along the curve: `(taus[i], points[i])` for `i in 0..k`,
    /// first = `(t_start, exact start anchor point)`, last = `(t_end, exact end anchor point)`,
    /// plus the total length. `k == 0` gives empty vectors and `k == 1` only the start. A
    /// motionless curve (length < 1e-12) gives k copies of the start point, all at `t_start`.
    pub fn resample_arc_length(&self, k: usize) -> ArcSamples {
        let (dense_taus, cum) = self.dense_arc_table();
        let length = cum.last().copied().unwrap_or(0.0);
        if k == 0 {
            return ArcSamples {
                taus: Vec::new(),
                points: Vec::new(),
                length,
            };
        }
        if !length.is_finite() || length < MIN_LENGTH || k == 1 {
            return ArcSamples {
                taus: vec![self.t_start; k],
                points: vec![self.start; k],
                length,
            };
        }
        let mut taus = Vec::with_capacity(k);
        let mut points = Vec::with_capacity(k);
        taus.push(self.t_start);
        points.push(self.start);
        let last = cum.len() - 1;
        let mut j = 0usize;
        let denom = (k - 1) as f64;
        for i in 1..k - 1 {
            let s = length * (i as f64) / denom;
            while j + 1 < last && cum[j + 1] < s {
                j += 1;
            }
            let ds = cum[j + 1] - cum[j];
            let frac = if ds > 0.0 {
                ((s - cum[j]) / ds).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let tau = dense_taus[j] + frac * (dense_taus[j + 1] - dense_taus[j]);
            taus.push(tau);
            points.push(self.eval(tau));
        }
        taus.push(self.t_end);
        points.push(self.end);
        ArcSamples {
            taus,
            points,
            length,
        }
    }

    /// Dense `(tau, cumulative chord length)` table over the whole curve, walking the spans
    /// directly (no per-evaluation lookup). Always has at least two entries.
    fn dense_arc_table(&self) -> (Vec<f64>, Vec<f64>) {
        let total = self.t_end - self.t_start;
        let density = DENSITY_PER_UNIT.max(MIN_DENSE_SAMPLES / total);
        let estimate = (total * density) as usize + 2 * self.spans.len() + 2;
        let mut taus = Vec::with_capacity(estimate);
        let mut cum = Vec::with_capacity(estimate);
        let mut prev = self.start;
        let mut acc = 0.0;
        for seg in &self.segments {
            // Samples per span: the same for every span of a segment (uniform knots).
            let per_span = ((seg.h * density).ceil() as usize).max(1);
            let inv = 1.0 / per_span as f64;
            for s in 0..seg.n_spans {
                let coef = &self.spans[seg.first_span + s];
                let span_t0 = seg.t0 + seg.h * s as f64;
                for q in 0..per_span {
                    let x = q as f64 * inv;
                    let p = horner(coef, x);
                    acc += (p - prev).norm();
                    prev = p;
                    taus.push(span_t0 + seg.h * x);
                    cum.push(acc);
                }
            }
        }
        acc += (self.end - prev).norm();
        taus.push(self.t_end);
        cum.push(acc);
        (taus, cum)
    }
}

#[inline]
fn horner(c: &[Vector3<f64>; 4], x: f64) -> Vector3<f64> {
    c[0] + (c[1] + (c[2] + c[3] * x) * x) * x
}

/// Knot `idx` of the clamped uniform knot vector `[0,0,0,0,1,..,S-1,S,S,S,S]` (in span units).
#[inline]
fn knot(idx: usize, n_spans: usize) -> f64 {
    idx.saturating_sub(3).min(n_spans) as f64
}

/// The four non-zero cubic B-spline basis values at `u` in span `span` (they weight control
/// points `span..span + 4`), Cox–de Boor recursion (The NURBS Book, A2.2).
fn basis(u: f64, span: usize, n_spans: usize) -> [f64; 4] {
    let i = span + 3;
    let mut nb = [1.0, 0.0, 0.0, 0.0];
    let mut left = [0.0; 4];
    let mut right = [0.0; 4];
    for j in 1..=3 {
        left[j] = u - knot(i + 1 - j, n_spans);
        right[j] = knot(i + j, n_spans) - u;
        let mut saved = 0.0;
        for r in 0..j {
            let temp = nb[r] / (right[r + 1] + left[j - r]);
            nb[r] = saved + right[r + 1] * temp;
            saved = left[j - r] * temp;
        }
        nb[j] = saved;
    }
    nb
}

/// Index of the knot span containing `u ∈ [0, n_spans]` (`u == n_spans` is in the last span).
#[inline]
fn locate(u: f64, n_spans: usize) -> usize {
    if u <= 0.0 {
        0
    } else {
        (u as usize).min(n_spans - 1)
    }
}

/// Fit the segment between anchors `a < b` and append it (and its spans) to `curve`.
fn fit_segment(
    curve: &mut PiecewiseCubic,
    times: &[f64],
    points: &[Vector3<f64>],
    a: usize,
    b: usize,
    knot_spacing: f64,
    smoothing: f64,
) -> Result<(), SplineError> {
    let t0 = times[a];
    let length = times[b] - t0;
    let m = b - a;
    // ceil(T / spacing) clamped to [1, m]; computed in f64 first so huge ratios cannot overflow.
    let n_spans = (length / knot_spacing).ceil().clamp(1.0, m as f64) as usize;
    let n_ctrl = n_spans + 3;
    let h = length / n_spans as f64;

    // Full n×n Gram matrix and n×3 right-hand side of the unconstrained problem.
    let mut gram = DMatrix::<f64>::zeros(n_ctrl, n_ctrl);
    let mut rhs = DMatrix::<f64>::zeros(n_ctrl, 3);
    for i in a..=b {
        let u = ((times[i] - t0) / h).clamp(0.0, n_spans as f64);
        let s = locate(u, n_spans);
        let nb = basis(u, s, n_spans);
        for (r, &wr) in nb.iter().enumerate() {
            if wr == 0.0 {
                continue;
            }
            for (c, &wc) in nb.iter().enumerate() {
                gram[(s + r, s + c)] += wr * wc;
            }
            for d in 0..3 {
                rhs[(s + r, d)] += wr * points[i][d];
            }
        }
    }
    if smoothing > 0.0 {
        let greville =
            |j: usize| (knot(j + 1, n_spans) + knot(j + 2, n_spans) + knot(j + 3, n_spans)) / 3.0;
        for j in 0..n_ctrl - 2 {
            let g1 = 1.0 / (greville(j + 1) - greville(j));
            let g2 = 1.0 / (greville(j + 2) - greville(j + 1));
            let w = [g1, -(g1 + g2), g2];
            for r in 0..3 {
                for c in 0..3 {
                    gram[(j + r, j + c)] += smoothing * w[r] * w[c];
                }
            }
        }
    }

    // Eliminate the fixed end control points.
    let nf = n_ctrl - 2;
    let (pa, pb) = (points[a], points[b]);
    let sys = gram.view((1, 1), (nf, nf)).into_owned();
    let mut rf = DMatrix::<f64>::zeros(nf, 3);
    for r in 0..nf {
        let ga = gram[(r + 1, 0)];
        let gb = gram[(r + 1, n_ctrl - 1)];
        for d in 0..3 {
            rf[(r, d)] = rhs[(r + 1, d)] - ga * pa[d] - gb * pb[d];
        }
    }
    let solved = match sys.clone().cholesky() {
        Some(ch) => Some(ch.solve(&rf)),
        None => sys.lu().solve(&rf),
    };
    let free = match solved {
        Some(x) if x.iter().all(|v| v.is_finite()) => x,
        _ => return Err(SplineError::Singular { start: a }),
    };

    let mut ctrl = Vec::with_capacity(n_ctrl);
    ctrl.push(pa);
    for r in 0..nf {
        ctrl.push(Vector3::new(free[(r, 0)], free[(r, 1)], free[(r, 2)]));
    }
    ctrl.push(pb);

    // Convert each span to power basis from its values at x = 0, 1/3, 2/3, 1
    // (Newton forward differences with step 1/3).
    let first_span = curve.spans.len();
    for s in 0..n_spans {
        let value = |x: f64| {
            let nb = basis(s as f64 + x, s, n_spans);
            ctrl[s] * nb[0] + ctrl[s + 1] * nb[1] + ctrl[s + 2] * nb[2] + ctrl[s + 3] * nb[3]
        };
        // At x = 0 the value is taken straight from the basis so that a clamped segment start
        // is the anchor point bit for bit.
        let f0 = if s == 0 { pa } else { value(0.0) };
        let f1 = value(1.0 / 3.0);
        let f2 = value(2.0 / 3.0);
        let f3 = if s + 1 == n_spans { pb } else { value(1.0) };
        let d1 = f1 - f0;
        let d2 = f2 - f1 * 2.0 + f0;
        let d3 = f3 - f2 * 3.0 + f1 * 3.0 - f0;
        curve.spans.push([
            f0,
            (d1 - d2 * 0.5 + d3 / 3.0) * 3.0,
            (d2 * 0.5 - d3 * 0.5) * 9.0,
            d3 * (27.0 / 6.0),
        ]);
    }
    curve.segments.push(Segment {
        t0,
        h,
        first_span,
        n_spans,
    });
    curve.starts.push(t0);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v(x: f64, y: f64, z: f64) -> Vector3<f64> {
        Vector3::new(x, y, z)
    }

    fn frames(n: usize) -> Vec<f64> {
        (0..n).map(|i| i as f64).collect()
    }

    /// Max deviation of consecutive spacings from their mean, and the mean.
    fn spacing_spread(pts: &[Vector3<f64>]) -> (f64, f64) {
        let d: Vec<f64> = pts.windows(2).map(|w| (w[1] - w[0]).norm()).collect();
        let mean = d.iter().sum::<f64>() / d.len() as f64;
        let spread = d.iter().map(|x| (x - mean).abs()).fold(0.0, f64::max);
        (spread, mean)
    }

    /// Max deviation of the arc length between consecutive resampled parameters (measured
    /// independently with a fine uniform parameter grid) from `L / (K - 1)`, relative to `L`.
    fn arc_spacing_error(c: &PiecewiseCubic, r: &ArcSamples) -> f64 {
        let target = r.length / (r.taus.len() - 1) as f64;
        r.taus
            .windows(2)
            .map(|w| {
                let steps = 4000;
                let mut len = 0.0;
                let mut prev = c.eval(w[0]);
                for q in 1..=steps {
                    let p = c.eval(w[0] + (w[1] - w[0]) * q as f64 / steps as f64);
                    len += (p - prev).norm();
                    prev = p;
                }
                (len - target).abs() / r.length
            })
            .fold(0.0, f64::max)
    }

    /// Max distance of the points from the line through `p0` with direction `dir`.
    fn off_line(pts: &[Vector3<f64>], p0: Vector3<f64>, dir: Vector3<f64>) -> f64 {
        let u = dir.normalize();
        pts.iter()
            .map(|p| {
                let q = p - p0;
                (q - u * q.dot(&u)).norm()
            })
            .fold(0.0, f64::max)
    }

    #[test]
    fn straight_line_constant_speed_is_reproduced_and_equally_spaced() {
        let p0 = v(0.1, -0.2, 0.3);
        let vel = v(0.01, 0.005, -0.002);
        let n = 100;
        let t = frames(n);
        let pts: Vec<_> = t.iter().map(|&ti| p0 + vel * ti).collect();
        let c = PiecewiseCubic::fit(&t, &pts, &[37], 8.0, 1e-3).unwrap();
        // Reproduced to rounding error everywhere, including between samples.
        for q in 0..=990 {
            let tau = q as f64 * 0.1;
            assert!((c.eval(tau) - (p0 + vel * tau)).norm() < 1e-9, "tau {tau}");
        }
        let k = 16;
        let r = c.resample_arc_length(k);
        let true_len = vel.norm() * 99.0;
        assert_eq!(r.points.len(), k);
        assert!((r.length - true_len).abs() < 1e-9 * true_len);
        let (spread, mean) = spacing_spread(&r.points);
        assert!(spread < 1e-6 * r.length, "spread {spread}");
        assert!((mean - true_len / (k - 1) as f64).abs() < 1e-9);
        assert!(off_line(&r.points, p0, vel) < 1e-12);
        assert_eq!(r.taus[0], 0.0);
        assert_eq!(r.taus[k - 1], 99.0);
        for (tau, p) in r.taus.iter().zip(&r.points) {
            assert!((p - (p0 + vel * *tau)).norm() < 1e-9);
        }
    }

    #[test]
    fn straight_line_accelerating_is_equally_spaced_in_space() {
        // Position quadratic in time: speed grows from 0.
        let dir = v(0.3, -0.1, 0.2);
        let n = 60;
        let t = frames(n);
        let pts: Vec<_> = t
            .iter()
            .map(|&ti| dir * (ti / (n - 1) as f64).powi(2))
            .collect();
        let c = PiecewiseCubic::fit(&t, &pts, &[], 8.0, 1e-3).unwrap();
        let r = c.resample_arc_length(16);
        let (spread, _) = spacing_spread(&r.points);
        assert!(spread < 1e-4 * r.length, "spread {spread} / {}", r.length);
        assert!((r.length - dir.norm()).abs() < 1e-6 * dir.norm());
        assert!(off_line(&r.points, Vector3::zeros(), dir) < 1e-12);
        // Taus are not equally spaced (the motion accelerates).
        let dt_first = r.taus[1] - r.taus[0];
        let dt_last = r.taus[15] - r.taus[14];
        assert!(dt_first > 2.0 * dt_last);
    }

    #[test]
    fn straight_line_squared_times_is_equally_spaced_in_space() {
        // Equally spaced points at times i² (decelerating in parameter).
        let dir = v(0.0, 0.5, 0.1);
        let n = 25;
        let t: Vec<f64> = (0..n).map(|i| (i * i) as f64).collect();
        let pts: Vec<_> = (0..n).map(|i| dir * (i as f64 / (n - 1) as f64)).collect();
        let c = PiecewiseCubic::fit(&t, &pts, &[5], 8.0, 1e-3).unwrap();
        let r = c.resample_arc_length(12);
        let (spread, _) = spacing_spread(&r.points);
        assert!(spread < 1e-4 * r.length, "spread {spread} / {}", r.length);
        assert!(off_line(&r.points, Vector3::zeros(), dir) < 1e-12);
        assert_eq!(r.taus[11], 576.0);
    }

    #[test]
    fn noisy_zigzag_passes_anchors_exactly() {
        let n = 120;
        let t = frames(n);
        // Deterministic pseudo-noise.
        let mut rng = crate::util::rng::SplitMix64::new(0x1234_5678);
        let mut noise = || rng.uniform_in(-0.005, 0.005);
        let pts: Vec<_> = t
            .iter()
            .map(|&ti| {
                let zig = ((ti / 10.0).rem_euclid(2.0) - 1.0).abs();
                v(ti * 0.01 + noise(), zig * 0.2 + noise(), 0.5 + noise())
            })
            .collect();
        let anchors = [90, 17, 45, 17, 0, 46];
        let c = PiecewiseCubic::fit(&t, &pts, &anchors, 8.0, 1e-3).unwrap();
        let mut worst = 0.0f64;
        for &a in anchors.iter().chain(&[n - 1]) {
            worst = worst.max((c.eval(t[a]) - pts[a]).norm());
        }
        assert!(worst < 1e-12, "anchor error {worst}");
        // And the fit follows the data (noise 0.005, zig-zag corners smoothed).
        let rms = (t
            .iter()
            .zip(&pts)
            .map(|(&ti, p)| (c.eval(ti) - p).norm_squared())
            .sum::<f64>()
            / n as f64)
            .sqrt();
        assert!(rms < 0.02, "rms {rms}");
        let r = c.resample_arc_length(16);
        assert_eq!(r.points[0], pts[0]);
        assert_eq!(r.points[15], pts[n - 1]);
        assert!(r.points.iter().all(|p| p.iter().all(|x| x.is_finite())));
        let err = arc_spacing_error(&c, &r);
        assert!(err < 1e-4, "arc spacing error {err}");
    }

    #[test]
    fn v_shape_passes_through_bottom() {
        // Down for 20 frames, then back up: motion reverses at the anchor.
        let n = 41;
        let t = frames(n);
        let pts: Vec<_> = t
            .iter()
            .map(|&ti| v(0.3, 0.1, 0.5 - 0.01 * (20.0 - (ti - 20.0).abs())))
            .collect();
        let bottom = pts[20];
        assert!((bottom.z - 0.3).abs() < 1e-15);
        let c = PiecewiseCubic::fit(&t, &pts, &[20], 8.0, 1e-3).unwrap();
        assert_eq!(c.eval(20.0), bottom);
        // Without the anchor the smoothed curve would not reach the bottom exactly.
        let free = PiecewiseCubic::fit(&t, &pts, &[], 30.0, 1e-3).unwrap();
        assert!((free.eval(20.0) - bottom).norm() > 1e-4);
        // Curve never goes below the bottom and the arc length is the full down+up path.
        let r = c.resample_arc_length(21);
        assert!((r.length - 0.4).abs() < 1e-9, "length {}", r.length);
        assert!(r.points.iter().all(|p| p.z >= 0.3 - 1e-12));
        // Odd K with a symmetric path: the middle sample is the bottom.
        assert!((r.points[10] - bottom).norm() < 1e-6);
    }

    #[test]
    fn motionless_input_gives_copies() {
        let n = 50;
        let t = frames(n);
        let p = v(0.4, -0.1, 0.9);
        let pts = vec![p; n];
        let c = PiecewiseCubic::fit(&t, &pts, &[10, 30], 8.0, 1e-3).unwrap();
        let r = c.resample_arc_length(16);
        assert_eq!(r.points.len(), 16);
        assert_eq!(r.taus.len(), 16);
        assert!(r.length < 1e-12);
        for (tau, q) in r.taus.iter().zip(&r.points) {
            assert_eq!(*tau, 0.0);
            assert_eq!(*q, p);
        }
    }

    #[test]
    fn two_samples_give_straight_line() {
        let t = [3.0, 7.0];
        let pts = [v(0.0, 0.0, 0.0), v(1.0, 2.0, 2.0)];
        let c = PiecewiseCubic::fit(&t, &pts, &[], 8.0, 1e-3).unwrap();
        assert_eq!(c.t_start(), 3.0);
        assert_eq!(c.t_end(), 7.0);
        assert!((c.eval(5.0) - v(0.5, 1.0, 1.0)).norm() < 1e-12);
        // Clamping outside the range.
        assert_eq!(c.eval(-100.0), pts[0]);
        assert_eq!(c.eval(100.0), pts[1]);
        assert_eq!(c.eval(f64::NAN), pts[0]);
        let r = c.resample_arc_length(5);
        assert!((r.length - 3.0).abs() < 1e-12);
        for (i, (tau, p)) in r.taus.iter().zip(&r.points).enumerate() {
            assert!((tau - (3.0 + i as f64)).abs() < 1e-9);
            assert!((p - pts[1] * (i as f64 / 4.0)).norm() < 1e-9);
        }
        // Adjacent anchors (segments with no interior sample) are straight too.
        let t3 = [0.0, 1.0, 2.0];
        let p3 = [v(0.0, 0.0, 0.0), v(1.0, 0.0, 0.0), v(1.0, 1.0, 0.0)];
        let c3 = PiecewiseCubic::fit(&t3, &p3, &[1], 8.0, 1e-3).unwrap();
        assert!((c3.eval(0.5) - v(0.5, 0.0, 0.0)).norm() < 1e-12);
        assert!((c3.eval(1.5) - v(1.0, 0.5, 0.0)).norm() < 1e-12);
        assert!((c3.resample_arc_length(3).length - 2.0).abs() < 1e-12);
    }

    #[test]
    fn small_k() {
        let t = [0.0, 1.0];
        let pts = [v(0.0, 0.0, 0.0), v(1.0, 0.0, 0.0)];
        let c = PiecewiseCubic::fit(&t, &pts, &[], 8.0, 1e-3).unwrap();
        let r0 = c.resample_arc_length(0);
        assert!(r0.points.is_empty() && r0.taus.is_empty());
        let r1 = c.resample_arc_length(1);
        assert_eq!(r1.points, vec![pts[0]]);
        let r2 = c.resample_arc_length(2);
        assert_eq!(r2.points, pts.to_vec());
        assert_eq!(r2.taus, vec![0.0, 1.0]);
    }

    #[test]
    fn quarter_circle_length() {
        let n = 50;
        let radius = 0.3;
        let t = frames(n);
        let pts: Vec<_> = t
            .iter()
            .map(|&ti| {
                let a = std::f64::consts::FRAC_PI_2 * ti / (n - 1) as f64;
                v(radius * a.cos(), radius * a.sin(), 0.2)
            })
            .collect();
        let c = PiecewiseCubic::fit(&t, &pts, &[], 8.0, 1e-3).unwrap();
        let r = c.resample_arc_length(16);
        let truth = std::f64::consts::FRAC_PI_2 * radius;
        assert!(
            (r.length - truth).abs() < 0.005 * truth,
            "length {} vs {truth}",
            r.length
        );
        for p in &r.points {
            assert!((p.xy().norm() - radius).abs() < 1e-3 * radius);
        }
        let err = arc_spacing_error(&c, &r);
        assert!(err < 1e-5, "arc spacing error {err}");
    }

    #[test]
    fn rejects_bad_input() {
        let p = v(0.0, 0.0, 0.0);
        let ok_pts = [p, p, p];
        assert!(matches!(
            PiecewiseCubic::fit(&[0.0, 1.0, 1.0], &ok_pts, &[], 8.0, 1e-3),
            Err(SplineError::NonIncreasingTimes { index: 2 })
        ));
        assert!(matches!(
            PiecewiseCubic::fit(&[0.0, 2.0, 1.0], &ok_pts, &[], 8.0, 1e-3),
            Err(SplineError::NonIncreasingTimes { index: 2 })
        ));
        assert!(matches!(
            PiecewiseCubic::fit(&[0.0, f64::NAN, 2.0], &ok_pts, &[], 8.0, 1e-3),
            Err(SplineError::NonFinite { index: 1 })
        ));
        assert!(matches!(
            PiecewiseCubic::fit(
                &[0.0, 1.0, 2.0],
                &[p, v(0.0, f64::NAN, 0.0), p],
                &[],
                8.0,
                1e-3
            ),
            Err(SplineError::NonFinite { index: 1 })
        ));
        assert!(matches!(
            PiecewiseCubic::fit(
                &[0.0, 1.0, 2.0],
                &[p, p, v(f64::INFINITY, 0.0, 0.0)],
                &[],
                8.0,
                1e-3
            ),
            Err(SplineError::NonFinite { index: 2 })
        ));
        assert!(matches!(
            PiecewiseCubic::fit(&[0.0], &[p], &[], 8.0, 1e-3),
            Err(SplineError::TooFewSamples { got: 1 })
        ));
        assert!(matches!(
            PiecewiseCubic::fit(&[0.0, 1.0], &ok_pts, &[], 8.0, 1e-3),
            Err(SplineError::LengthMismatch { .. })
        ));
        assert!(matches!(
            PiecewiseCubic::fit(&[0.0, 1.0, 2.0], &ok_pts, &[3], 8.0, 1e-3),
            Err(SplineError::BadAnchor { index: 3, len: 3 })
        ));
        assert!(matches!(
            PiecewiseCubic::fit(&[0.0, 1.0, 2.0], &ok_pts, &[], 0.0, 1e-3),
            Err(SplineError::BadParameter { .. })
        ));
        assert!(matches!(
            PiecewiseCubic::fit(&[0.0, 1.0, 2.0], &ok_pts, &[], 8.0, f64::NAN),
            Err(SplineError::BadParameter { .. })
        ));
        // smoothing == 0 with a segment that has no interior sample is singular.
        assert!(matches!(
            PiecewiseCubic::fit(&[0.0, 1.0], &[p, v(1.0, 0.0, 0.0)], &[], 8.0, 0.0),
            Err(SplineError::Singular { start: 0 })
        ));
    }

    #[test]
    fn zero_smoothing_well_determined_fit_works() {
        let n = 40;
        let t = frames(n);
        let pts: Vec<_> = t
            .iter()
            .map(|&ti| v((ti * 0.2).sin(), (ti * 0.1).cos(), ti * 0.01))
            .collect();
        let c = PiecewiseCubic::fit(&t, &pts, &[13], 4.0, 0.0).unwrap();
        assert_eq!(c.eval(13.0), pts[13]);
        for (ti, p) in t.iter().zip(&pts) {
            assert!((c.eval(*ti) - p).norm() < 0.01);
        }
    }

    #[test]
    fn random_inputs_give_finite_output() {
        let mut rng = crate::util::rng::SplitMix64::new(0x9e37_79b9_7f4a_7c15);
        let mut rnd = move || rng.uniform();
        for case in 0..300 {
            let n = 2 + (rnd() * 150.0) as usize;
            let mut t = Vec::with_capacity(n);
            let mut acc = rnd() * 1e4;
            for _ in 0..n {
                t.push(acc);
                acc += if rnd() < 0.1 { 1e-6 } else { 0.1 + rnd() * 3.0 };
            }
            let pts: Vec<_> = (0..n).map(|_| v(rnd(), rnd(), rnd())).collect();
            let anchors: Vec<usize> = (0..(rnd() * 6.0) as usize)
                .map(|_| (rnd() * n as f64) as usize % n)
                .collect();
            let spacing = [1e-9, 0.5, 8.0, 1e9][case % 4];
            let c = PiecewiseCubic::fit(&t, &pts, &anchors, spacing, 1e-3).unwrap();
            for &a in anchors.iter().chain(&[0, n - 1]) {
                assert!((c.eval(t[a]) - pts[a]).norm() < 1e-12, "case {case}");
            }
            let k = 1 + case % 20;
            let r = c.resample_arc_length(k);
            assert_eq!(r.points.len(), k);
            assert!(r.length.is_finite() && r.length >= 0.0);
            assert!(r.taus.windows(2).all(|w| w[1] >= w[0]), "case {case}");
            assert!(r.points.iter().all(|p| p.iter().all(|x| x.is_finite())));
        }
    }
}

//! The differentiable bilinear feature sampler of the trajectory-guided feature extraction
//! (paper §III-D).
//!
//! candle has no `grid_sample`, so this module builds one from backward-capable primitives
//! (affine, `where_cond`, `index_select`, `broadcast_mul`, `sum`). [`bilinear_sample`]
//! reproduces PyTorch's `grid_sample(mode="bilinear", padding_mode="border",
//! align_corners=False)` for a set of points per batch element, values and gradients
//! (with respect to both the feature map and the point coordinates). [`neighbourhood_mean`]
//! is the paper's `h_{t,k}`: the uniform mean of bilinear samples on a `(2r+1)×(2r+1)` grid
//! centred on each predicted point, one feature cell apart.
//!
//! Coordinates follow the project convention (DESIGN.md): continuous pixel coordinates with
//! pixel `i` covering `[i, i+1)`, normalised as `u = 2x/W − 1`, `v = 2y/H − 1`, so `(−1, −1)`
//! is the top-left corner of the map and `(1, 1)` the bottom-right corner. Because normalised
//! coordinates are resolution-independent, the same points address an image and its
//! (lower-resolution) feature map.

use candle_core::{bail, DType, Result, Tensor};

/// Maps a normalised coordinate (any shape) to a pixel-centre coordinate on an axis of
/// `size` cells and clamps it to `[0, size − 1]` (border padding).
///
/// `x_c = ((u + 1)·size − 1) / 2`. Inside the open interval `(0, size − 1)` the gradient is
/// 1 (times `size/2` from the affine map); at or beyond the borders it is exactly 0, as in
/// PyTorch's `clip_coordinates_set_grad` (candle's `clamp` would give 0.5 exactly on the
/// border, hence the explicit `where_cond`).
fn unnormalize_border(coord: &Tensor, size: usize) -> Result<Tensor> {
    let s = size as f64;
    let hi = s - 1.0;
    let x = coord.affine(s / 2.0, (s - 1.0) / 2.0)?;
    let inside = x.gt(0.0)?.minimum(&x.lt(hi)?)?;
    let clipped = x.detach().clamp(0.0, hi)?;
    inside.where_cond(&x, &clipped)
}

/// Bilinear sampling of `features` at `points` with border padding.
///
/// * `features`: `(B, C, H, W)` float tensor.
/// * `points`: `(B, N, 2)` normalised `(u, v)` with `u = 2x/W − 1`, `v = 2y/H − 1` (x, y
///   continuous pixel coordinates, pixel `i` covering `[i, i+1)`); converted to the dtype of
///   `features`.
/// * returns `(B, N, C)`.
///
/// Exactly `torch.nn.functional.grid_sample(features, points[:, None], mode="bilinear",
/// padding_mode="border", align_corners=False)[:, :, 0].transpose(1, 2)`: the pixel-centre
/// coordinate `x_c = ((u+1)·W − 1)/2` is clamped to `[0, W−1]` (likewise `y`), the four
/// surrounding cells are gathered and weighted by the fractional parts. Gradients flow to the
/// features (through `index_select`) and to the points (through the bilinear weights; zero
/// where a coordinate is clamped). The integer corner indices are computed from detached
/// values.
pub fn bilinear_sample(features: &Tensor, points: &Tensor) -> Result<Tensor> {
    sample_group_means(features, points, 1)
}

/// Bilinear samples of `points` `(B, M, 2)` averaged over consecutive groups of `group`
/// points, `(B, M/group, C)`. The `4·group` corner weights of each output (divided by
/// `group`) and the gathered corner rows are combined by one batched `(1×4g)·(4g×C)` matmul,
/// which on CPU is much faster than a broadcast multiply followed by a strided reduction.
fn sample_group_means(features: &Tensor, points: &Tensor, group: usize) -> Result<Tensor> {
    let (b, c, h, w) = features.dims4()?;
    let (pb, n, two) = points.dims3()?;
    if pb != b || two != 2 {
        bail!(
            "bilinear_sample: points must be (B={b}, N, 2), got {:?}",
            points.shape()
        );
    }
    if h == 0 || w == 0 {
        bail!("bilinear_sample: empty feature map {:?}", features.shape());
    }
    if group == 0 || n % group != 0 {
        bail!("bilinear_sample: {n} points do not split into groups of {group}");
    }
    let groups = n / group;
    let dev = features.device();
    let points = points.to_dtype(features.dtype())?;

    // Pixel-centre coordinates, clamped to the border: (B, M).
    let x = unnormalize_border(&points.narrow(2, 0, 1)?.squeeze(2)?, w)?;
    let y = unnormalize_border(&points.narrow(2, 1, 1)?.squeeze(2)?, h)?;

    // Lower corners (detached), bilinear weights (differentiable w.r.t. x, y).
    let x0 = x.detach().floor()?;
    let y0 = y.detach().floor()?;
    let wx1 = (&x - &x0)?;
    let wy1 = (&y - &y0)?;
    let wx0 = (1.0 - &wx1)?;
    let wy0 = (1.0 - &wy1)?;
    // Upper corners; on the last cell the upper weight is exactly 0, so clamping the index
    // keeps it in range without changing the value (PyTorch skips that corner instead).
    let x1 = (&x0 + 1.0)?.minimum((w - 1) as f64)?;
    let y1 = (&y0 + 1.0)?.minimum((h - 1) as f64)?;

    // Row indices into the (B·H·W, C) table, computed in u32.
    let to_u32 = |t: &Tensor| t.to_dtype(DType::U32);
    let (x0, x1, y0, y1) = (to_u32(&x0)?, to_u32(&x1)?, to_u32(&y0)?, to_u32(&y1)?);
    let base = Tensor::arange(0u32, b as u32, dev)?
        .affine((h * w) as f64, 0.0)?
        .unsqueeze(1)?; // (B, 1)
    let row0 = y0.affine(w as f64, 0.0)?.broadcast_add(&base)?;
    let row1 = y1.affine(w as f64, 0.0)?.broadcast_add(&base)?;
    let idx = Tensor::stack(
        &[
            (&row0 + &x0)?,
            (&row0 + &x1)?,
            (&row1 + &x0)?,
            (&row1 + &x1)?,
        ],
        2,
    )? // (B, N, 4)
    .flatten_all()?;
    let weights = Tensor::stack(
        &[
            (&wy0 * &wx0)?,
            (&wy0 * &wx1)?,
            (&wy1 * &wx0)?,
            (&wy1 * &wx1)?,
        ],
        2,
    )? // (B, N, 4)
    .reshape((b * groups, 1, 4 * group))?;
    let weights = if group > 1 {
        (weights / group as f64)?
    } else {
        weights
    };

    // (B, C, H, W) -> (B·H·W, C): one row per cell, so the gather is a row copy and its
    // backward an `index_add` of rows.
    let table = features.permute((0, 2, 3, 1))?.reshape((b * h * w, c))?;
    let corners = table
        .index_select(&idx, 0)?
        .reshape((b * groups, 4 * group, c))?;
    weights.matmul(&corners)?.reshape((b, groups, c))
}

/// The (Δu, Δv) offsets of the (2r+1)² neighbourhood samples on an h×w feature map (one cell
/// apart: Δu = 2/w, Δv = 2/h), row-major over (dy, dx) — where [`neighbourhood_mean`] reads.
pub fn neighbourhood_offsets(h: usize, w: usize, radius: usize) -> Vec<[f64; 2]> {
    let side = 2 * radius + 1;
    let r = radius as f64;
    let mut offsets = Vec::with_capacity(side * side);
    for iy in 0..side {
        for ix in 0..side {
            offsets.push([
                (ix as f64 - r) * 2.0 / w as f64,
                (iy as f64 - r) * 2.0 / h as f64,
            ]);
        }
    }
    offsets
}

/// Mean of bilinear samples on a `(2·radius+1)²` grid centred on each point, spaced one
/// feature cell apart (`Δu = 2/W`, `Δv = 2/H`); every sample is border-clamped on its own
/// (so near an edge, clamped samples repeat the edge values). `radius = 1` is the paper's
/// 3×3 neighbourhood whose uniform average is `h_{t,k}`; `radius = 0` is [`bilinear_sample`].
///
/// * `features`: `(B, C, H, W)`; `points`: `(B, N, 2)` normalised `(u, v)`; returns `(B, N, C)`.
pub fn neighbourhood_mean(features: &Tensor, points: &Tensor, radius: usize) -> Result<Tensor> {
    if radius == 0 {
        return bilinear_sample(features, points);
    }
    let (_, _, h, w) = features.dims4()?;
    let (b, n, two) = points.dims3()?;
    if two != 2 {
        bail!(
            "neighbourhood_mean: points must be (B, N, 2), got {:?}",
            points.shape()
        );
    }
    let offsets: Vec<f64> = neighbourhood_offsets(h, w, radius)
        .into_iter()
        .flatten()
        .collect();
    let g = offsets.len() / 2;
    let dtype = features.dtype();
    let offsets = Tensor::from_vec(offsets, (1, 1, g, 2), points.device())?.to_dtype(dtype)?;
    let grid = points
        .to_dtype(dtype)?
        .unsqueeze(2)?
        .broadcast_add(&offsets)?
        .reshape((b, n * g, 2))?;
    sample_group_means(features, &grid, g)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{abs_sum, check_gradient, grads_of_sq, max_abs};
    use candle_core::{Device, Var};

    /// The 1×1×3×4 test map (non-linear, so a wrong corner pairing changes the value).
    const MAP: [[f32; 4]; 3] = [[1., 2., 4., 8.], [3., 5., 7., 11.], [0., 6., 2., 9.]];

    fn small_map() -> Tensor {
        let flat: Vec<f32> = MAP.iter().flatten().copied().collect();
        Tensor::from_vec(flat, (1, 1, 3, 4), &Device::Cpu).unwrap()
    }

    /// Normalised coordinate of pixel-centre coordinate `xc` on an axis of `size` cells.
    fn norm(xc: f64, size: usize) -> f64 {
        (2.0 * xc + 1.0) / size as f64 - 1.0
    }

    fn pts(list: &[(f64, f64)], dtype: DType) -> Tensor {
        let flat: Vec<f64> = list.iter().flat_map(|&(u, v)| [u, v]).collect();
        Tensor::from_vec(flat, (1, list.len(), 2), &Device::Cpu)
            .unwrap()
            .to_dtype(dtype)
            .unwrap()
    }

    use crate::util::rng::SplitMix64;

    #[test]
    fn hand_computed_values() {
        let f = small_map();
        // (x_c, y_c) pixel-centre coordinates and the hand-computed bilinear value.
        let cases: [(f64, f64, f32); 7] = [
            (1.0, 0.0, 2.0),  // exact centre of cell (y=0, x=1)
            (3.0, 2.0, 9.0),  // exact centre of the bottom-right cell
            (1.25, 0.0, 2.5), // 0.75·2 + 0.25·4
            (0.0, 0.5, 2.0),  // 0.5·1 + 0.5·3
            (2.5, 1.5, 7.25), // (7 + 11 + 2 + 9) / 4
            // x0=0, fx=0.3, y0=1, fy=0.8: 0.2·(0.7·3+0.3·5) + 0.8·(0.7·0+0.3·6)
            (0.3, 1.8, 2.16),
            (-0.3, 0.0, 1.0), // half-pixel border region: clamped to x_c = 0
        ];
        let list: Vec<(f64, f64)> = cases
            .iter()
            .map(|&(xc, yc, _)| (norm(xc, 4), norm(yc, 3)))
            .collect();
        let out = bilinear_sample(&f, &pts(&list, DType::F32)).unwrap();
        assert_eq!(out.dims(), &[1, cases.len(), 1]);
        let out: Vec<f32> = out.flatten_all().unwrap().to_vec1().unwrap();
        for (got, &(xc, yc, want)) in out.iter().zip(cases.iter()) {
            assert!(
                (got - want).abs() < 1e-5,
                "at (x_c={xc}, y_c={yc}): got {got}, want {want}"
            );
        }
    }

    #[test]
    fn identity_grid_returns_the_map() {
        let dev = Device::Cpu;
        let (b, c, h, w) = (2, 3, 5, 6);
        let f = Tensor::randn(0f32, 1.0, (b, c, h, w), &dev).unwrap();
        let mut list = Vec::new();
        for y in 0..h {
            for x in 0..w {
                list.push((norm(x as f64, w), norm(y as f64, h)));
            }
        }
        let p = pts(&list, DType::F32).repeat((b, 1, 1)).unwrap();
        let out = bilinear_sample(&f, &p).unwrap(); // (B, H·W, C)
        let want = f
            .flatten_from(2)
            .unwrap()
            .transpose(1, 2)
            .unwrap()
            .contiguous()
            .unwrap();
        let diff = max_abs(&(out - want).unwrap());
        assert!(diff < 1e-6, "max diff {diff}");
    }

    #[test]
    fn edge_clamping_values_and_zero_gradient() {
        let f = small_map();
        // Points beyond ±1 (and one beyond only in u).
        let list = [
            (1.7, -1.5),         // -> top-right cell (y=0, x=3) = 8
            (-3.0, 2.0),         // -> bottom-left (y=2, x=0) = 0
            (1.2, 1.05),         // -> bottom-right = 9
            (-1.01, -1.0001),    // -> top-left = 1
            (1.5, norm(0.5, 3)), // x clamped to 3, y_c = 0.5: 0.5·8 + 0.5·11 = 9.5
        ];
        let p = Var::from_tensor(&pts(&list, DType::F32)).unwrap();
        let out = bilinear_sample(&f, p.as_tensor()).unwrap();
        let vals: Vec<f32> = out.flatten_all().unwrap().to_vec1().unwrap();
        let want = [8.0f32, 0.0, 9.0, 1.0, 9.5];
        for (i, (g, w)) in vals.iter().zip(want.iter()).enumerate() {
            assert!((g - w).abs() < 1e-5, "point {i}: got {g}, want {w}");
        }
        let grads = out.sum_all().unwrap().backward().unwrap();
        let gp: Vec<Vec<f32>> = grads
            .get(p.as_tensor())
            .expect("no gradient for points")
            .squeeze(0)
            .unwrap()
            .to_vec2()
            .unwrap();
        for (i, g) in gp.iter().enumerate().take(4) {
            assert_eq!(g[0], 0.0, "point {i} du");
            assert_eq!(g[1], 0.0, "point {i} dv");
        }
        // Last point: u clamped -> 0; v inside -> d/dv = (11 − 8)·H/2 = 4.5.
        assert_eq!(gp[4][0], 0.0);
        assert!((gp[4][1] - 4.5).abs() < 1e-4, "dv = {}", gp[4][1]);
    }

    /// Central finite differences in f64 (eps 1e-6) against the analytic gradients of
    /// L = Σ out ⊙ R at every element; tolerance 1e-6 (`testutil::check_gradient`).
    #[test]
    fn gradients_match_finite_differences() {
        let dev = Device::Cpu;
        let (b, c, h, w, n) = (2usize, 3usize, 5usize, 6usize, 7usize);
        let mut rng = SplitMix64::new(42);
        let fv = rng.uniforms(b * c * h * w, -1.0, 1.0);
        // Points in (−1.1, 1.1), rejecting those within 1e-3 of a kink (integer pixel-centre
        // coordinate, i.e. a cell centre, or the clamp borders). Some are outside the map.
        let mut pv = Vec::new();
        while pv.len() < b * n * 2 {
            let size = if pv.len() % 2 == 0 { w } else { h };
            let u = -1.1 + 2.2 * rng.uniform();
            let xc = ((u + 1.0) * size as f64 - 1.0) / 2.0;
            if (xc - xc.round()).abs() > 1e-3 {
                pv.push(u);
            }
        }
        let rv = rng.uniforms(b * n * c, -1.0, 1.0);
        let r = Tensor::from_vec(rv, (b, n, c), &dev).unwrap();
        let loss = |f: &Tensor, p: &Tensor| -> f64 {
            (bilinear_sample(f, p).unwrap() * &r)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        let f = Var::from_tensor(&Tensor::from_vec(fv, (b, c, h, w), &dev).unwrap()).unwrap();
        let p = Var::from_tensor(&Tensor::from_vec(pv, (b, n, 2), &dev).unwrap()).unwrap();
        let grads = (bilinear_sample(&f, &p).unwrap() * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let gf = grads.get(&f).expect("no feature gradient");
        let gp = grads.get(&p).expect("no point gradient");
        let nf = check_gradient("d/dfeatures", &f, gf, 0..gf.elem_count(), 1e-6, 1e-6, |t| {
            loss(t, &p)
        });
        let np = check_gradient("d/dpoints", &p, gp, 0..gp.elem_count(), 1e-6, 1e-6, |t| {
            loss(&f, t)
        });
        for (name, numeric) in [("d/dfeatures", nf), ("d/dpoints", np)] {
            assert!(
                numeric.iter().any(|v| v.abs() > 1e-3),
                "{name}: all gradients zero"
            );
        }
    }

    #[test]
    fn neighbourhood_mean_is_mean_of_nine_samples() {
        let dev = Device::Cpu;
        let (b, c, h, w) = (2, 3, 5, 6);
        let f = Tensor::randn(0f32, 1.0, (b, c, h, w), &dev).unwrap();
        let mut rng = SplitMix64::new(7);
        // Includes points near and beyond the border so per-sample clamping matters.
        let mut pv = rng.uniforms(b * 4 * 2, -0.9, 0.9);
        pv[0] = 0.97;
        pv[1] = -1.2;
        let p = Tensor::from_vec(pv, (b, 4, 2), &dev)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap();
        let got = neighbourhood_mean(&f, &p, 1).unwrap();
        let mut acc = Tensor::zeros((b, 4, c), DType::F32, &dev).unwrap();
        for dy in [-1.0f64, 0.0, 1.0] {
            for dx in [-1.0f64, 0.0, 1.0] {
                let off = Tensor::new(
                    &[(dx * 2.0 / w as f64) as f32, (dy * 2.0 / h as f64) as f32],
                    &dev,
                )
                .unwrap();
                let q = p.broadcast_add(&off).unwrap();
                acc = (acc + bilinear_sample(&f, &q).unwrap()).unwrap();
            }
        }
        let want = (acc / 9.0).unwrap();
        let diff = max_abs(&(got - want).unwrap());
        assert!(diff < 1e-5, "max diff {diff}");
        // And it is not just the centre sample.
        let centre = bilinear_sample(&f, &p).unwrap();
        let got = neighbourhood_mean(&f, &p, 1).unwrap();
        let d = abs_sum(&(got - centre).unwrap());
        assert!(d > 1e-3);
        // Gradients reach both inputs.
        let fv = Var::from_tensor(&f).unwrap();
        let pv = Var::from_tensor(&p).unwrap();
        let g = grads_of_sq(&neighbourhood_mean(fv.as_tensor(), pv.as_tensor(), 1).unwrap());
        for t in [fv.as_tensor(), pv.as_tensor()] {
            let s = abs_sum(g.get(t).expect("missing gradient"));
            assert!(s > 1e-3 && s.is_finite());
        }
    }
}

//! Training-time image augmentation that keeps the trajectory labels
//! consistent with the pixels (paper §IV-A: "random translation of up to ±8
//! pixels and color jitter (brightness, contrast, and saturation) … the image
//! coordinates of the trajectory labels are shifted by the same amount").
//!
//! Conventions:
//! * An image is one view, CHW `f32` in `[0, 1]`, upright, square `S×S`
//!   (`image.len() == C·S·S`; colour jitter needs `C = 3`, RGB).
//! * A view's labels are `K` points × 9 floats
//!   `[u, v, d, du_x, dv_x, du_y, dv_y, du_z, dv_z]` in normalised
//!   coordinates `u = 2x/W − 1`, `v = 2y/H − 1` (`grid_sample`,
//!   `align_corners=False`; `x` right, `y` down; pixel `i` covers `[i, i+1)`,
//!   so its centre is `u = 2(i+0.5)/S − 1`).
//!
//! Usage per sample and view: [`draw`] the random parameters (a [`ViewAug`],
//! small and `Copy`, so it can be logged and replayed), then [`apply`] them
//! (= [`translate`] followed by [`color_jitter`]).

use serde::{Deserialize, Serialize};

/// Floats per label point: `[u, v, d, du_x, dv_x, du_y, dv_y, du_z, dv_z]`.
pub const LABEL_STRIDE: usize = 9;

/// Augmentation strengths.
///
/// The jitter strengths follow torchvision `ColorJitter` semantics: a
/// strength `s` draws the factor uniformly from `[max(0, 1−s), 1+s]`; 0 turns
/// that jitter off.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AugmentConfig {
    /// Largest translation in pixels, per axis, at the model input
    /// resolution (the paper: 8 at 224×224). Shifts are uniform integers in
    /// `[−max_shift_px, max_shift_px]`.
    pub max_shift_px: u32,
    /// Brightness jitter strength (multiplies the image).
    pub brightness: f32,
    /// Contrast jitter strength (blends with the mean grey level).
    pub contrast: f32,
    /// Saturation jitter strength (blends with the per-pixel grey).
    pub saturation: f32,
}

impl AugmentConfig {
    /// No augmentation: zero shift and all factors exactly 1.
    pub fn none() -> Self {
        Self {
            max_shift_px: 0,
            brightness: 0.0,
            contrast: 0.0,
            saturation: 0.0,
        }
    }

    /// The paper's setting: ±8 px translation (at 224×224) and colour jitter
    /// of brightness, contrast and saturation. The paper gives no jitter
    /// strengths; 0.2 each is our choice (a common torchvision setting).
    pub fn paper() -> Self {
        Self {
            max_shift_px: 8,
            brightness: 0.2,
            contrast: 0.2,
            saturation: 0.2,
        }
    }

    /// Checks that every jitter strength is finite and `>= 0` (torchvision
    /// rejects negative strengths too). `draw` treats an invalid strength
    /// as 0, so call this when a config is loaded.
    pub fn validate(&self) -> Result<(), InvalidAugmentConfig> {
        for (field, value) in [
            ("brightness", self.brightness),
            ("contrast", self.contrast),
            ("saturation", self.saturation),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(InvalidAugmentConfig { field, value });
            }
        }
        Ok(())
    }
}

/// A jitter strength that is negative or not finite.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("augmentation {field} strength must be finite and >= 0, got {value}")]
pub struct InvalidAugmentConfig {
    /// `"brightness"`, `"contrast"` or `"saturation"`.
    pub field: &'static str,
    pub value: f32,
}

/// Draws of one sample's augmentation, per view (so they can be
/// logged/replayed).
///
/// `dx`, `dy` are the pixel shifts (content moves right/down for positive
/// values); the three factors are multiplicative jitter factors, 1 = no
/// change.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewAug {
    pub dx: i32,
    pub dy: i32,
    pub brightness: f32,
    pub contrast: f32,
    pub saturation: f32,
}

#[cfg(test)]
impl ViewAug {
    /// The identity: no shift, unit factors.
    pub fn identity() -> Self {
        Self {
            dx: 0,
            dy: 0,
            brightness: 1.0,
            contrast: 1.0,
            saturation: 1.0,
        }
    }
}

/// Draws one view's augmentation from `cfg`.
///
/// `rng` returns uniform samples in `[0, 1)` (values outside are clamped).
/// It is called exactly 5 times, in the order `dx, dy, brightness, contrast,
/// saturation`, whatever the config (so a seeded stream stays aligned when
/// strengths change). `dx`, `dy` are uniform integers in
/// `[−max_shift_px, max_shift_px]`; factor `f` for strength `s` is uniform in
/// `[max(0, 1−s), 1+s]` (exactly 1 for `s = 0`; a negative or non-finite `s`
/// counts as 0, see [`AugmentConfig::validate`]).
pub fn draw(cfg: &AugmentConfig, rng: &mut impl FnMut() -> f64) -> ViewAug {
    // Keep 2·max+1 representable; no image is anywhere near this large.
    let max = i64::from(cfg.max_shift_px.min(1 << 20));
    let mut shift = || {
        let n = 2 * max + 1;
        let k = ((unit(rng()) * n as f64).floor() as i64).clamp(0, n - 1);
        (k - max) as i32
    };
    let dx = shift();
    let dy = shift();
    let mut factor = |s: f32| {
        let r = unit(rng());
        if !(s.is_finite() && s > 0.0) {
            return 1.0;
        }
        let s = f64::from(s);
        let lo = (1.0 - s).max(0.0);
        let hi = 1.0 + s;
        (lo + r * (hi - lo)) as f32
    };
    let brightness = factor(cfg.brightness);
    let contrast = factor(cfg.contrast);
    let saturation = factor(cfg.saturation);
    ViewAug {
        dx,
        dy,
        brightness,
        contrast,
        saturation,
    }
}

/// Clamps a supposedly uniform `[0, 1)` sample into `[0, 1)`; NaN → 0.
fn unit(r: f64) -> f64 {
    if r.is_nan() {
        0.0
    } else {
        r.clamp(0.0, 1.0 - f64::EPSILON)
    }
}

/// Shifts the image content by `(dx, dy)` pixels (content moves right/down
/// for positive values) and this view's label points by the same amount:
/// `u += 2·dx/S`, `v += 2·dy/S`; depth and the orientation offsets
/// (`du_*`, `dv_*`) are unchanged (they are differences, so
/// translation-invariant).
///
/// Pixels uncovered by the shift are filled by replicating the edge: output
/// pixel `(x, y)` takes input pixel `(clamp(x−dx), clamp(y−dy))`, clamped to
/// `[0, S−1]`. Points may leave `[−1, 1]²` after the shift; they keep
/// pointing where the content went (whether such points still count as
/// valid is the caller's business). Every channel is shifted alike.
///
/// # Panics
/// If `image.len()` is not a multiple of `size²` (or `size` is 0 with a
/// non-empty image), or `labels.len()` is not a multiple of
/// [`LABEL_STRIDE`].
pub fn translate(image: &mut [f32], size: usize, labels: &mut [f32], dx: i32, dy: i32) {
    let plane = check_image(image, size);
    assert!(
        labels.len() % LABEL_STRIDE == 0,
        "labels hold {} floats, not a multiple of {LABEL_STRIDE}",
        labels.len()
    );
    if (dx == 0 && dy == 0) || plane == 0 {
        return;
    }
    let mut src = vec![0.0f32; plane];
    for channel in image.chunks_exact_mut(plane) {
        src.copy_from_slice(channel);
        shift_plane(&src, channel, size, dx, dy);
    }
    let s = size as f32;
    let du = 2.0 * dx as f32 / s;
    let dv = 2.0 * dy as f32 / s;
    for point in labels.chunks_exact_mut(LABEL_STRIDE) {
        point[0] += du;
        point[1] += dv;
    }
}

/// `dst(x, y) = src(clamp(x−dx), clamp(y−dy))` for one `size×size` plane.
fn shift_plane(src: &[f32], dst: &mut [f32], size: usize, dx: i32, dy: i32) {
    let n = size as i64;
    let (dx, dy) = (i64::from(dx), i64::from(dy));
    // Output columns [x0, x1) read input columns [x0−dx, x1−dx); columns left
    // of x0 replicate input column 0, those from x1 on input column S−1.
    let x0 = dx.clamp(0, n) as usize;
    let x1 = (n + dx).clamp(0, n) as usize;
    for (y, row) in dst.chunks_exact_mut(size).enumerate() {
        let sy = (y as i64 - dy).clamp(0, n - 1) as usize;
        let srow = &src[sy * size..(sy + 1) * size];
        if x0 < x1 {
            let s0 = (x0 as i64 - dx) as usize;
            row[x0..x1].copy_from_slice(&srow[s0..s0 + (x1 - x0)]);
        }
        row[..x0].fill(srow[0]);
        row[x1..].fill(srow[size - 1]);
    }
}

/// Checks `image` is `C` planes of `size²`; returns the plane length.
fn check_image(image: &[f32], size: usize) -> usize {
    let plane = size * size;
    assert!(
        (plane == 0 && image.is_empty()) || (plane > 0 && image.len() % plane == 0),
        "image holds {} floats, not a whole number of {size}×{size} planes",
        image.len()
    );
    plane
}

/// Grey level of an RGB triple (ITU-R BT.601 luma, as torchvision's
/// `rgb_to_grayscale` up to rounding of the red weight).
#[inline]
fn grey(r: f32, g: f32, b: f32) -> f32 {
    0.299 * r + 0.587 * g + 0.114 * b
}

/// Colour jitter with the factors of `a` (its shift is ignored), applied in
/// the order brightness, contrast, saturation (torchvision's parameter
/// order; note torchvision's `ColorJitter` applies them in a random order per
/// call, here the order is fixed). Each step is clamped to `[0, 1]`, like
/// torchvision:
/// * brightness: `x ← b·x`;
/// * contrast: `x ← c·x + (1−c)·m`, with `m` the mean grey level of the whole
///   image (after the brightness step);
/// * saturation: `x ← s·x + (1−s)·g`, with `g` the pixel's grey level;
///
/// where grey `= 0.299 R + 0.587 G + 0.114 B`. A factor of exactly 1 skips its
/// step, so unit factors leave the image bit-for-bit unchanged.
///
/// # Panics
/// If `image.len() != 3·size²`.
pub fn color_jitter(image: &mut [f32], size: usize, a: &ViewAug) {
    let plane = size * size;
    assert_eq!(
        image.len(),
        3 * plane,
        "colour jitter needs a 3×{size}×{size} RGB image"
    );
    if plane == 0 {
        return;
    }
    let clamp01 = |x: f32| x.clamp(0.0, 1.0);

    if a.brightness != 1.0 {
        let b = a.brightness;
        for x in image.iter_mut() {
            *x = clamp01(b * *x);
        }
    }

    let (r, rest) = image.split_at_mut(plane);
    let (g, b) = rest.split_at_mut(plane);

    if a.contrast != 1.0 {
        let sum: f64 = r
            .iter()
            .zip(g.iter())
            .zip(b.iter())
            .map(|((&r, &g), &b)| f64::from(grey(r, g, b)))
            .sum();
        let mean = (sum / plane as f64) as f32;
        let c = a.contrast;
        let offset = (1.0 - c) * mean;
        for x in r.iter_mut().chain(g.iter_mut()).chain(b.iter_mut()) {
            *x = clamp01(c * *x + offset);
        }
    }

    if a.saturation != 1.0 {
        let s = a.saturation;
        for ((r, g), b) in r.iter_mut().zip(g.iter_mut()).zip(b.iter_mut()) {
            let offset = (1.0 - s) * grey(*r, *g, *b);
            *r = clamp01(s * *r + offset);
            *g = clamp01(s * *g + offset);
            *b = clamp01(s * *b + offset);
        }
    }
}

/// Applies all of `a` to one view: [`translate`] (image and labels), then
/// [`color_jitter`].
///
/// # Panics
/// As [`translate`] and [`color_jitter`].
pub fn apply(image: &mut [f32], size: usize, labels: &mut [f32], a: &ViewAug) {
    translate(image, size, labels, a.dx, a.dy);
    color_jitter(image, size, a);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Uniform [0, 1) draws of the crate's generator.
    fn rng(seed: u64) -> impl FnMut() -> f64 {
        let mut r = crate::util::rng::SplitMix64::new(seed);
        move || r.uniform()
    }

    fn random_image(size: usize, seed: u64) -> Vec<f32> {
        let mut r = rng(seed);
        (0..3 * size * size).map(|_| r() as f32).collect()
    }

    fn random_labels(k: usize, seed: u64) -> Vec<f32> {
        let mut r = rng(seed);
        (0..k * LABEL_STRIDE)
            .map(|_| (2.0 * r() - 1.0) as f32)
            .collect()
    }

    /// Index of (c, y, x) in a CHW image.
    fn at(size: usize, c: usize, y: usize, x: usize) -> usize {
        (c * size + y) * size + x
    }

    /// Pixel index containing normalised coordinate `u`.
    fn pixel_of(u: f32, size: usize) -> i64 {
        (((u + 1.0) / 2.0) * size as f32).floor() as i64
    }

    fn centre(i: usize, size: usize) -> f32 {
        2.0 * (i as f32 + 0.5) / size as f32 - 1.0
    }

    #[test]
    fn shift_moves_labels_by_exactly_two_s_over_w_and_nothing_else() {
        let size = 224;
        for (dx, dy) in [(8, 0), (0, 8), (-8, 0), (0, -5), (3, -7), (-1, 1)] {
            let mut image = random_image(size, 1);
            let orig = random_labels(16, 2);
            let mut labels = orig.clone();
            translate(&mut image, size, &mut labels, dx, dy);
            let du = 2.0 * dx as f32 / size as f32;
            let dv = 2.0 * dy as f32 / size as f32;
            for (p, q) in orig
                .chunks_exact(LABEL_STRIDE)
                .zip(labels.chunks_exact(LABEL_STRIDE))
            {
                assert_eq!(q[0], p[0] + du, "u for shift ({dx},{dy})");
                assert_eq!(q[1], p[1] + dv, "v for shift ({dx},{dy})");
                assert!(((q[0] - p[0]) - du).abs() < 1e-6);
                assert!(((q[1] - p[1]) - dv).abs() < 1e-6);
                // Depth and orientation offsets bit-identical.
                assert_eq!(&q[2..], &p[2..]);
            }
        }
    }

    /// (A bright pixel not on the border the shift uncovers; border pixels
    /// are replicated, see `edge_replication_fills_uncovered_pixels`.)
    #[test]
    fn bright_pixel_moves_by_the_shift() {
        let size = 32;
        for (x, y, dx, dy) in [
            (10, 12, 5, -3),
            (1, 1, 8, 8),
            (30, 30, -8, -8),
            (5, 20, 0, 7),
        ] {
            let mut image = vec![0.0f32; 3 * size * size];
            for c in 0..3 {
                image[at(size, c, y, x)] = 1.0;
            }
            translate(&mut image, size, &mut [], dx, dy);
            let nx = (x as i32 + dx) as usize;
            let ny = (y as i32 + dy) as usize;
            for c in 0..3 {
                for yy in 0..size {
                    for xx in 0..size {
                        let want = if (xx, yy) == (nx, ny) { 1.0 } else { 0.0 };
                        assert_eq!(
                            image[at(size, c, yy, xx)],
                            want,
                            "pixel ({xx},{yy}) ch {c} after moving ({x},{y}) by ({dx},{dy})"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn label_at_bright_pixel_still_points_at_it_after_shift() {
        for size in [224usize, 128, 17] {
            for (x, y, dx, dy) in [(100usize, 50usize, 8, -8), (3, 9, -3, 5), (16, 0, -8, 8)] {
                if x >= size || y >= size {
                    continue;
                }
                let mut image = vec![0.1f32; 3 * size * size];
                image[at(size, 1, y, x)] = 1.0;
                let mut labels = vec![0.0f32; LABEL_STRIDE];
                labels[0] = centre(x, size);
                labels[1] = centre(y, size);
                // Sanity: the pixel convention maps the centre back to (x, y).
                assert_eq!(pixel_of(labels[0], size), x as i64);
                assert_eq!(pixel_of(labels[1], size), y as i64);

                translate(&mut image, size, &mut labels, dx, dy);
                let (px, py) = (pixel_of(labels[0], size), pixel_of(labels[1], size));
                let nx = x as i64 + i64::from(dx);
                let ny = y as i64 + i64::from(dy);
                if (0..size as i64).contains(&nx) && (0..size as i64).contains(&ny) {
                    assert_eq!((px, py), (nx, ny));
                    assert_eq!(image[at(size, 1, py as usize, px as usize)], 1.0);
                    // The label is still at the pixel centre.
                    assert!((labels[0] - centre(nx as usize, size)).abs() < 1e-5);
                    assert!((labels[1] - centre(ny as usize, size)).abs() < 1e-5);
                } else {
                    // Shifted out of the frame: the label left [−1, 1] too.
                    assert!(labels[0].abs() > 1.0 || labels[1].abs() > 1.0);
                }
            }
        }
    }

    #[test]
    fn zero_shift_and_unit_factors_are_identity() {
        let size = 20;
        let image = random_image(size, 3);
        let labels = random_labels(4, 4);
        let mut im = image.clone();
        let mut lb = labels.clone();
        apply(&mut im, size, &mut lb, &ViewAug::identity());
        assert_eq!(im, image);
        assert_eq!(lb, labels);

        let mut im = image.clone();
        let mut lb = labels.clone();
        let a = draw(&AugmentConfig::none(), &mut rng(9));
        assert_eq!(a, ViewAug::identity());
        apply(&mut im, size, &mut lb, &a);
        assert_eq!(im, image);
        assert_eq!(lb, labels);
    }

    #[test]
    fn jitter_keeps_values_in_unit_range() {
        let size = 16;
        let mut r = rng(5);
        for f in [0.0f32, 0.3, 0.8, 1.2, 2.0, 5.0] {
            for which in 0..4 {
                let mut a = ViewAug::identity();
                match which {
                    0 => a.brightness = f,
                    1 => a.contrast = f,
                    2 => a.saturation = f,
                    _ => {
                        a.brightness = f;
                        a.contrast = 2.0 - f.min(2.0);
                        a.saturation = f + 0.5;
                    }
                }
                let mut image = random_image(size, (r() * 1e9) as u64);
                color_jitter(&mut image, size, &a);
                assert!(
                    image.iter().all(|x| (0.0..=1.0).contains(x)),
                    "out of [0,1] for {a:?}"
                );
            }
        }
        // Random draws from a strong config.
        let cfg = AugmentConfig {
            max_shift_px: 4,
            brightness: 0.9,
            contrast: 0.9,
            saturation: 0.9,
        };
        for i in 0..50 {
            let a = draw(&cfg, &mut r);
            let mut image = random_image(size, 100 + i);
            let mut labels = random_labels(2, i);
            apply(&mut image, size, &mut labels, &a);
            assert!(image.iter().all(|x| (0.0..=1.0).contains(x)));
        }
    }

    #[test]
    fn saturation_zero_gives_grey() {
        let size = 12;
        let orig = random_image(size, 6);
        let mut image = orig.clone();
        let a = ViewAug {
            saturation: 0.0,
            ..ViewAug::identity()
        };
        color_jitter(&mut image, size, &a);
        let plane = size * size;
        for i in 0..plane {
            let want = grey(orig[i], orig[plane + i], orig[2 * plane + i]);
            for c in 0..3 {
                assert!((image[c * plane + i] - want).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn brightness_multiplies_and_contrast_zero_gives_mean_grey() {
        let size = 10;
        let orig = random_image(size, 7);
        let mut image = orig.clone();
        let a = ViewAug {
            brightness: 0.5,
            ..ViewAug::identity()
        };
        color_jitter(&mut image, size, &a);
        for (x, o) in image.iter().zip(&orig) {
            assert_eq!(*x, 0.5 * o);
        }

        let plane = size * size;
        let mean: f32 = (0..plane)
            .map(|i| grey(orig[i], orig[plane + i], orig[2 * plane + i]))
            .sum::<f32>()
            / plane as f32;
        let mut image = orig.clone();
        let a = ViewAug {
            contrast: 0.0,
            ..ViewAug::identity()
        };
        color_jitter(&mut image, size, &a);
        assert!(image.iter().all(|x| (x - mean).abs() < 1e-5));
    }

    #[test]
    fn draw_respects_bounds() {
        let cfg = AugmentConfig::paper();
        let mut r = rng(11);
        let mut seen = std::collections::BTreeSet::new();
        for _ in 0..5000 {
            let a = draw(&cfg, &mut r);
            assert!(
                (-8..=8).contains(&a.dx) && (-8..=8).contains(&a.dy),
                "{a:?}"
            );
            for f in [a.brightness, a.contrast, a.saturation] {
                assert!((0.8..=1.2).contains(&f), "{a:?}");
            }
            seen.insert(a.dx);
            seen.insert(a.dy);
        }
        // Every integer shift, both extremes included, is drawn.
        assert_eq!(seen, (-8..=8).collect());

        // Extreme rng values stay in range; strength > 1 has lower bound 0.
        let strong = AugmentConfig {
            max_shift_px: 3,
            brightness: 1.5,
            contrast: 1.5,
            saturation: 1.5,
        };
        let lo = draw(&strong, &mut || 0.0);
        assert_eq!((lo.dx, lo.dy), (-3, -3));
        assert_eq!(lo.brightness, 0.0);
        let hi = draw(&strong, &mut || 1.0 - 1e-17);
        assert_eq!((hi.dx, hi.dy), (3, 3));
        assert!(hi.brightness <= 2.5 && hi.brightness > 2.49);
        let out = draw(&strong, &mut || 7.0);
        assert_eq!((out.dx, out.dy), (3, 3));
        let nan = draw(&strong, &mut || f64::NAN);
        assert_eq!((nan.dx, nan.dy), (-3, -3));

        // Exactly 5 rng calls per draw.
        let mut calls = 0;
        draw(&AugmentConfig::none(), &mut || {
            calls += 1;
            0.5
        });
        assert_eq!(calls, 5);

        // Invalid strengths count as 0 and fail validation.
        let bad = AugmentConfig {
            brightness: -0.5,
            contrast: f32::NAN,
            ..AugmentConfig::paper()
        };
        let a = draw(&bad, &mut rng(1));
        assert_eq!((a.brightness, a.contrast), (1.0, 1.0));
        assert_eq!(bad.validate().map_err(|e| e.field), Err("brightness"));
        assert!(AugmentConfig::paper().validate().is_ok());
        assert!(AugmentConfig::none().validate().is_ok());
    }

    #[test]
    fn edge_replication_fills_uncovered_pixels() {
        let size = 8;
        // Channel c, pixel (x, y) = (c·100 + y·10 + x) / 1000.
        let val = |c: usize, y: usize, x: usize| (c * 100 + y * 10 + x) as f32 / 1000.0;
        let mut orig = vec![0.0f32; 3 * size * size];
        for c in 0..3 {
            for y in 0..size {
                for x in 0..size {
                    orig[at(size, c, y, x)] = val(c, y, x);
                }
            }
        }
        for (dx, dy) in [(3i32, 2i32), (-2, -3), (8, 0), (0, -20), (5, -1)] {
            let mut image = orig.clone();
            translate(&mut image, size, &mut [], dx, dy);
            for c in 0..3 {
                for y in 0..size {
                    for x in 0..size {
                        let sx = (x as i32 - dx).clamp(0, size as i32 - 1) as usize;
                        let sy = (y as i32 - dy).clamp(0, size as i32 - 1) as usize;
                        assert_eq!(
                            image[at(size, c, y, x)],
                            val(c, sy, sx),
                            "({x},{y}) ch {c} shift ({dx},{dy})"
                        );
                    }
                }
            }
        }
        // Concretely: after a right shift by 3, columns 0..3 repeat column 0.
        let mut image = orig.clone();
        translate(&mut image, size, &mut [], 3, 0);
        for y in 0..size {
            for x in 0..3 {
                assert_eq!(image[at(size, 0, y, x)], val(0, y, 0));
            }
            assert_eq!(image[at(size, 0, y, 3)], val(0, y, 0));
            assert_eq!(image[at(size, 0, y, 7)], val(0, y, 4));
        }
    }

    #[test]
    fn apply_is_translate_then_jitter() {
        let size = 24;
        let a = draw(&AugmentConfig::paper(), &mut rng(21));
        let mut im1 = random_image(size, 22);
        let mut lb1 = random_labels(3, 23);
        let mut im2 = im1.clone();
        let mut lb2 = lb1.clone();
        apply(&mut im1, size, &mut lb1, &a);
        translate(&mut im2, size, &mut lb2, a.dx, a.dy);
        color_jitter(&mut im2, size, &a);
        assert_eq!(im1, im2);
        assert_eq!(lb1, lb2);
    }

    #[test]
    fn config_serde_round_trip_and_rejects_unknown_fields() {
        let cfg = AugmentConfig::paper();
        let json = serde_json::to_string(&cfg).expect("serialise");
        let back: AugmentConfig = serde_json::from_str(&json).expect("deserialise");
        assert_eq!(back, cfg);
        let bad =
            r#"{"max_shift_px":8,"brightness":0.2,"contrast":0.2,"saturation":0.2,"hue":0.1}"#;
        assert!(serde_json::from_str::<AugmentConfig>(bad).is_err());
    }

    #[test]
    #[should_panic(expected = "multiple of 9")]
    fn bad_label_length_panics() {
        let mut image = vec![0.0f32; 3 * 4 * 4];
        translate(&mut image, 4, &mut [0.0; 5], 1, 0);
    }
}

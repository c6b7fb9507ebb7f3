//! The centre-square crop and Triangle (bilinear) resize of training images, bit for bit
//! `image::imageops::resize(crop, size, size, FilterType::Triangle)`, without its per-pixel
//! overheads.
//!
//! This module owns [`crop_resize_triangle`]. `image`'s resize computes the same separable
//! filter (a vertical pass into f32, then a horizontal pass rounded to u8), but through generic
//! pixel accessors, a boxed kernel, four channels and a per-pixel `round` call; on 640×480 wrist
//! frames it was the largest cost of `fram-label mcap` (`perf`: 28 % of a run, more than the JPEG
//! decoding). Here the taps and weights of every output row and column are computed once, with the
//! same f32 operations in the same order, and the passes are plain loops over the RGB bytes of
//! the crop (no cropped copy). The results are identical (tested against `image` on random
//! images, down- and upscaling, odd sizes).
use image::RgbImage;

/// One output coordinate's input taps: the first input index and the normalised weights.
struct Taps {
    first: usize,
    weights: Vec<f32>,
}

/// `image`'s Triangle kernel.
fn triangle(x: f32) -> f32 {
    if x.abs() < 1.0 {
        1.0 - x.abs()
    } else {
        0.0
    }
}

/// The taps of `image`'s `vertical_sample` / `horizontal_sample` for `n_in` → `n_out` (support
/// 1 for the Triangle filter), with its arithmetic.
fn taps(n_in: u32, n_out: u32) -> Vec<Taps> {
    let ratio = n_in as f32 / n_out as f32;
    let sratio = if ratio < 1.0 { 1.0 } else { ratio };
    let support = sratio;
    (0..n_out)
        .map(|o| {
            let centre = (o as f32 + 0.5) * ratio;
            let left = ((centre - support).floor() as i64).clamp(0, i64::from(n_in) - 1);
            let right = ((centre + support).ceil() as i64).clamp(left + 1, i64::from(n_in));
            let centre = centre - 0.5;
            let mut weights: Vec<f32> = (left..right)
                .map(|i| triangle((i as f32 - centre) / sratio))
                .collect();
            let sum = weights.iter().fold(0.0f32, |s, w| s + w);
            for w in &mut weights {
                *w /= sum;
            }
            Taps {
                first: left as usize,
                weights,
            }
        })
        .collect()
}

/// `x.clamp(0, 255).round() as u8` (round half away from zero, as `image`), without the libm
/// `roundf` call that `f32::round` is on x86-64 without SSE4.1: for x in [0, 255] the
/// truncation and the fractional part `x − ⌊x⌋` are exact in f32.
fn round_u8(x: f32) -> u8 {
    let x = x.clamp(0.0, 255.0);
    let i = x as u32;
    (i + u32::from(x - i as f32 >= 0.5)) as u8
}

/// The `side`×`side` square of `img` at (`x0`, `y0`) resized to `size`×`size` with the Triangle
/// filter, equal to `image::imageops::resize(&crop, size, size, FilterType::Triangle)` of that
/// crop. The square must lie inside the image; `side` and `size` must be positive.
pub fn crop_resize_triangle(img: &RgbImage, x0: u32, y0: u32, side: u32, size: u32) -> RgbImage {
    let (w, h) = img.dimensions();
    assert!(
        side > 0 && size > 0 && x0 + side <= w && y0 + side <= h,
        "crop {side}² at ({x0}, {y0}) outside {w}×{h}, or an empty size"
    );
    let src = img.as_raw();
    let stride = w as usize * 3;
    let row_len = side as usize * 3;
    let col0 = x0 as usize * 3;
    // Vertical pass: `size` rows of the crop's width, in f32 (no rounding, as `image`).
    let vt = taps(side, size);
    let mut tmp = vec![0f32; size as usize * row_len];
    for (t, out) in vt.iter().zip(tmp.chunks_exact_mut(row_len)) {
        for (i, &wt) in t.weights.iter().enumerate() {
            let y = y0 as usize + t.first + i;
            let row = &src[y * stride + col0..y * stride + col0 + row_len];
            for (o, &v) in out.iter_mut().zip(row) {
                *o += f32::from(v) * wt;
            }
        }
    }
    // Horizontal pass, clamped to [0, 255] and rounded half away from zero. The rows are
    // transposed first, so that each output column's sums run along contiguous memory over all
    // rows at once (the per-element sum order is unchanged: tap by tap from 0).
    let n = size as usize;
    let mut cols = vec![0f32; row_len * n];
    const BLOCK: usize = 32;
    for yb in (0..n).step_by(BLOCK) {
        for xb in (0..row_len).step_by(BLOCK) {
            for y in yb..(yb + BLOCK).min(n) {
                for x in xb..(xb + BLOCK).min(row_len) {
                    cols[x * n + y] = tmp[y * row_len + x];
                }
            }
        }
    }
    let ht = taps(side, size);
    let mut out = vec![0u8; n * n * 3];
    let mut acc = vec![0f32; n];
    for (j, t) in ht.iter().enumerate() {
        for c in 0..3 {
            acc.fill(0.0);
            for (i, &wt) in t.weights.iter().enumerate() {
                let col = &cols[((t.first + i) * 3 + c) * n..][..n];
                for (a, &v) in acc.iter_mut().zip(col) {
                    *a += v * wt;
                }
            }
            for (y, &a) in acc.iter().enumerate() {
                out[(y * n + j) * 3 + c] = round_u8(a);
            }
        }
    }
    RgbImage::from_raw(size, size, out).expect("size·size·3 bytes")
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::imageops::FilterType;

    fn random_image(w: u32, h: u32, seed: u64) -> RgbImage {
        let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        RgbImage::from_fn(w, h, |x, y| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            // Mix smooth structure and noise so that sums land on every rounding case.
            let base = ((x * 7 + y * 3) % 256) as u8;
            image::Rgb([base, (s & 255) as u8, ((s >> 8) as u8) / 2 + base / 2])
        })
    }

    fn reference(img: &RgbImage, x0: u32, y0: u32, side: u32, size: u32) -> RgbImage {
        let crop = image::imageops::crop_imm(img, x0, y0, side, side).to_image();
        image::imageops::resize(&crop, size, size, FilterType::Triangle)
    }

    #[test]
    fn bit_for_bit_image_crate_resize() {
        for (i, &(w, h, size)) in [
            (640, 480, 224),
            (320, 240, 64),
            (1280, 720, 224),
            (101, 77, 224),
            (97, 131, 33),
            (15, 15, 7),
            (5, 9, 1),
            (3, 2, 9),
        ]
        .iter()
        .enumerate()
        {
            let img = random_image(w, h, i as u64 + 1);
            let side = w.min(h);
            let (x0, y0) = ((w - side) / 2, (h - side) / 2);
            let got = crop_resize_triangle(&img, x0, y0, side, size);
            let want = reference(&img, x0, y0, side, size);
            assert_eq!(got.dimensions(), want.dimensions());
            let diff = got
                .as_raw()
                .iter()
                .zip(want.as_raw())
                .filter(|(a, b)| a != b)
                .count();
            assert_eq!(diff, 0, "{w}×{h} → {size}: {diff} bytes differ");
        }
    }

    #[test]
    fn rounding_is_f32_round() {
        let mut x = -3.0f32;
        while x < 260.0 {
            assert_eq!(round_u8(x), x.clamp(0.0, 255.0).round() as u8, "{x}");
            x += 0.015_625 / 3.0;
        }
        for x in [0.5f32, 1.5, 254.5, 0.499_999_97, 2.499_999_8, f32::NAN] {
            assert_eq!(round_u8(x), x.clamp(0.0, 255.0).round() as u8, "{x}");
        }
    }

    #[test]
    fn off_centre_crops_read_the_right_pixels() {
        let img = random_image(50, 40, 9);
        for (x0, y0, side) in [(0, 0, 40), (10, 0, 40), (3, 5, 20), (49, 39, 1)] {
            assert_eq!(
                crop_resize_triangle(&img, x0, y0, side, 16),
                reference(&img, x0, y0, side, 16),
                "crop at ({x0}, {y0}) side {side}"
            );
        }
    }
}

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
//! the crop (no cropped copy): the vertical pass in fixed blocks of 16 bytes written transposed,
//! the horizontal pass down the columns of all rows at once, in AVX2 where the CPU has it (no FMA:
//! every product is rounded before its sum, as in `image`). The results are identical (tested
//! against `image` on random images, down- and upscaling, odd sizes). A 640×480 frame to 224²:
//! 0.79 ms against `image`'s 2.9 ms (the same minute, 2-core VM).
use image::RgbImage;

/// One output coordinate's input taps: the first input index and the normalised weights.
struct Taps {
    first: usize,
    weights: Vec<f32>,
}

/// `image`'s Triangle kernel.
#[inline(always)]
fn triangle(x: f32) -> f32 {
    if x.abs() < 1.0 {
        1.0 - x.abs()
    } else {
        0.0
    }
}

/// The taps of `image`'s `vertical_sample` / `horizontal_sample` for `n_in` → `n_out` (support
/// 1 for the Triangle filter), with its arithmetic.
#[inline(always)]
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
#[inline(always)]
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
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked just above). The same code with 8-wide vectors;
        // FMA is not enabled, so every product is rounded before its sum, as in `image`.
        return unsafe { crop_resize_avx2(img, x0, y0, side, size) };
    }
    crop_resize(img, x0, y0, side, size)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn crop_resize_avx2(img: &RgbImage, x0: u32, y0: u32, side: u32, size: u32) -> RgbImage {
    crop_resize(img, x0, y0, side, size)
}

/// [`crop_resize_triangle`]'s body, inlined into each instruction-set variant.
#[inline(always)]
fn crop_resize(img: &RgbImage, x0: u32, y0: u32, side: u32, size: u32) -> RgbImage {
    let w = img.width();
    let src = img.as_raw();
    let stride = w as usize * 3;
    let row_len = side as usize * 3;
    let col0 = x0 as usize * 3;
    let n = size as usize;
    // Vertical pass, in f32 (no rounding, as `image`), written transposed: `cols[x·n + y]` is
    // output row y at crop byte x, so that the horizontal pass below sums along contiguous
    // memory over all rows at once. The crop's bytes go in blocks of `BLOCK` columns, each block
    // over all output rows: its stores are `BLOCK` sequential streams and the source rows it
    // reads stay in cache for the next block.
    const BLOCK: usize = 16;
    let vt = taps(side, size);
    let mut cols = vec![0f32; row_len * n];
    for xb in (0..row_len).step_by(BLOCK) {
        let width = BLOCK.min(row_len - xb);
        for (y, t) in vt.iter().enumerate() {
            let mut acc = [0f32; BLOCK];
            for (i, &wt) in t.weights.iter().enumerate() {
                let start = (y0 as usize + t.first + i) * stride + col0 + xb;
                match <&[u8; BLOCK]>::try_from(&src[start..start + width]) {
                    // A whole block: fixed length, so the loop is unrolled into vector code.
                    Ok(px) => {
                        for k in 0..BLOCK {
                            acc[k] += f32::from(px[k]) * wt;
                        }
                    }
                    Err(_) => {
                        for (a, &v) in acc.iter_mut().zip(&src[start..start + width]) {
                            *a += f32::from(v) * wt;
                        }
                    }
                }
            }
            for (k, &a) in acc[..width].iter().enumerate() {
                cols[(xb + k) * n + y] = a;
            }
        }
    }
    // Horizontal pass, clamped to [0, 255] and rounded half away from zero; per output column
    // and channel the sums run over every row at once (the per-element order is unchanged: tap
    // by tap from 0).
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

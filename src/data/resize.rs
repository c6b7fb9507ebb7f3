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
//! the crop (no cropped copy), in strips of output rows whose intermediates stay in cache: the
//! vertical pass in register blocks of 32 bytes, a transpose (8×8 AVX tiles), the horizontal pass
//! down the columns of all the strip's rows at once, and a transpose back. The code is written so
//! that it vectorises (AVX2 where the CPU has it, without FMA: every product is rounded before its
//! sum, as in `image`). The results are identical (tested against `image` on random images, down-
//! and upscaling, odd sizes, with and without AVX2). A 640×480 frame to 224²: 0.29 ms against
//! `image`'s 2.3 ms (the same minute, 2-core AMD EPYC VM; the previous version of this module
//! took 0.96 ms).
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

/// [`round_whole`] as a byte.
#[cfg(test)]
fn round_u8(x: f32) -> u8 {
    round_whole(x) as u8
}

/// `x.clamp(0, 255).round()` (round half away from zero, as `image`; NaN to 0, as its cast to
/// u8), in operations that vectorise: for x in [0, 255] the truncation and the fractional part
/// `x − ⌊x⌋` are exact in f32, and the comparisons take NaN to 0.
#[inline(always)]
fn round_whole(x: f32) -> f32 {
    let x = if x > 0.0 { x } else { 0.0 };
    let x = if x < 255.0 { x } else { 255.0 };
    // SAFETY: x is in [0, 255] (NaN was taken to 0 above).
    let i: i32 = unsafe { x.to_int_unchecked() };
    (i + i32::from(x - i as f32 >= 0.5)) as f32
}

/// One output row of the vertical pass: `row[x] = Σ_i src[first + i·stride + x]·weights[i]`,
/// tap by tap from the first, in blocks of [`VBLOCK`] bytes whose sums stay in registers.
#[inline(always)]
fn vertical_row(src: &[u8], first: usize, stride: usize, weights: &[f32], row: &mut [f32]) {
    const VBLOCK: usize = 32;
    let len = row.len();
    let full = len / VBLOCK * VBLOCK;
    let Some((&w0, rest)) = weights.split_first() else {
        return;
    };
    let block = |start: usize| -> &[u8; VBLOCK] {
        src[start..start + VBLOCK]
            .try_into()
            .expect("a block of VBLOCK bytes")
    };
    for xb in (0..full).step_by(VBLOCK) {
        let px = block(first + xb);
        let mut a: [f32; VBLOCK] = std::array::from_fn(|k| f32::from(px[k]) * w0);
        for (i, &wt) in rest.iter().enumerate() {
            let px = block(first + (i + 1) * stride + xb);
            for k in 0..VBLOCK {
                a[k] += f32::from(px[k]) * wt;
            }
        }
        row[xb..xb + VBLOCK].copy_from_slice(&a);
    }
    let tail = &mut row[full..];
    for (i, &wt) in weights.iter().enumerate() {
        let start = first + i * stride + full;
        let px = &src[start..start + tail.len()];
        for (a, &v) in tail.iter_mut().zip(px) {
            *a = if i == 0 { 0.0 } else { *a } + f32::from(v) * wt;
        }
    }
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
    crop_resize::<false>(img, x0, y0, side, size)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn crop_resize_avx2(img: &RgbImage, x0: u32, y0: u32, side: u32, size: u32) -> RgbImage {
    crop_resize::<true>(img, x0, y0, side, size)
}

/// Output rows per strip of [`crop_resize`]: a strip's intermediates (about 4·`STRIP`·3·side
/// bytes each) stay in the L2 cache.
const STRIP: usize = 32;

/// [`crop_resize_triangle`]'s body, inlined into each instruction-set variant.
///
/// The output is made in strips of [`STRIP`] rows, four passes each over per-thread scratch
/// buffers (reused across frames):
/// 1. vertical, in f32 and row-major (`rows[y·row_len + x]`, x a crop byte): for each output
///    row, its taps' source rows are summed along contiguous memory;
/// 2. a transpose to `cols[x·STRIP + y]`, so that the horizontal pass also sums along
///    contiguous memory, over all the strip's rows at once;
/// 3. horizontal, rounded (to whole f32 values in [0, 255]), written transposed
///    (`out_t[(j·3 + c)·STRIP + y]`);
/// 4. a transpose of those back to rows, converted to the output's bytes.
///
/// `AVX` (only from [`crop_resize_avx2`]) takes the transposes' 8×8 AVX kernel.
///
/// Every output value is the same sum in the same order as `image`'s (tap by tap from the first,
/// each product rounded before it is added: no FMA); the first tap's `0 + p·w` is `p·w`.
#[inline(always)]
fn crop_resize<const AVX: bool>(
    img: &RgbImage,
    x0: u32,
    y0: u32,
    side: u32,
    size: u32,
) -> RgbImage {
    thread_local! {
        static SCRATCH: std::cell::RefCell<[Vec<f32>; 5]> = const {
            std::cell::RefCell::new([Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new()])
        };
    }
    let w = img.width();
    let src = img.as_raw();
    let stride = w as usize * 3;
    let row_len = side as usize * 3;
    let col0 = x0 as usize * 3;
    let n = size as usize;
    // The crop is square: the same taps serve both passes.
    let tp = taps(side, size);
    let mut out = vec![0u8; n * n * 3];
    // The buffers are taken out of the thread-local and put back afterwards: a closure passed
    // to `LocalKey::with` would be compiled without the caller's AVX2 target feature.
    let mut scratch = SCRATCH.with(|s| std::mem::take(&mut *s.borrow_mut()));
    let [rows, cols, acc, out_t, out_f] = &mut scratch;
    for (strip, out_rows) in tp.chunks(STRIP).zip(out.chunks_mut(STRIP * n * 3)) {
        let m = strip.len();
        rows.resize(m * row_len, 0.0);
        cols.resize(row_len * m, 0.0);
        acc.resize(m, 0.0);
        out_t.resize(3 * n * m, 0.0);
        out_f.resize(3 * n * m, 0.0);
        for (t, row) in strip.iter().zip(rows.chunks_exact_mut(row_len)) {
            vertical_row(
                src,
                (y0 as usize + t.first) * stride + col0,
                stride,
                &t.weights,
                row,
            );
        }
        transpose::<AVX>(rows, m, row_len, cols);
        for (j, t) in tp.iter().enumerate() {
            for c in 0..3 {
                for (i, &wt) in t.weights.iter().enumerate() {
                    let col = &cols[((t.first + i) * 3 + c) * m..][..m];
                    if i == 0 {
                        for (a, &v) in acc.iter_mut().zip(col) {
                            *a = v * wt;
                        }
                    } else {
                        for (a, &v) in acc.iter_mut().zip(col) {
                            *a += v * wt;
                        }
                    }
                }
                for (o, &a) in out_t[(j * 3 + c) * m..][..m].iter_mut().zip(acc.iter()) {
                    *o = round_whole(a);
                }
            }
        }
        transpose::<AVX>(out_t, 3 * n, m, out_f);
        for (o, &v) in out_rows.iter_mut().zip(out_f.iter()) {
            // SAFETY: `round_whole` gave whole values in [0, 255].
            *o = unsafe { v.to_int_unchecked::<i32>() } as u8;
        }
    }
    SCRATCH.with(|s| *s.borrow_mut() = scratch);
    RgbImage::from_raw(size, size, out).expect("size·size·3 bytes")
}

/// `dst[c·rows + r] = src[r·cols + c]` (a `rows`×`cols` row-major matrix to its transpose).
/// `AVX` must only be set where the CPU has AVX2 (see [`crop_resize`]).
#[inline(always)]
fn transpose<const AVX: bool>(src: &[f32], rows: usize, cols: usize, dst: &mut [f32]) {
    assert!(src.len() >= rows * cols && dst.len() >= rows * cols);
    let (r8, c8) = if AVX {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX is only set by `crop_resize_avx2`, which runs where the CPU has AVX2; the
        // lengths were checked just above.
        unsafe {
            transpose_tiles_avx2(src, rows, cols, dst)
        };
        (rows / 8 * 8, cols / 8 * 8)
    } else {
        (0, 0)
    };
    // What the 8×8 tiles left: the last rows (all columns) and the last columns.
    for r in 0..rows {
        let c_start = if r < r8 { c8 } else { 0 };
        for c in c_start..cols {
            dst[c * rows + r] = src[r * cols + c];
        }
    }
}

/// The whole 8×8 tiles of [`transpose`], eight rows loaded and stored as eight columns.
///
/// # Safety
/// The CPU must have AVX2, and `src`, `dst` must hold `rows·cols` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn transpose_tiles_avx2(src: &[f32], rows: usize, cols: usize, dst: &mut [f32]) {
    use std::arch::x86_64::*;
    let (s, d) = (src.as_ptr(), dst.as_mut_ptr());
    for r0 in (0..rows / 8 * 8).step_by(8) {
        for c0 in (0..cols / 8 * 8).step_by(8) {
            // SAFETY (all loads and stores): r0 + 8 ≤ rows and c0 + 8 ≤ cols, so each row
            // segment [r·cols + c0, +8) and column segment [c·rows + r0, +8) is in bounds.
            let r: [__m256; 8] =
                std::array::from_fn(|k| unsafe { _mm256_loadu_ps(s.add((r0 + k) * cols + c0)) });
            let t0 = _mm256_unpacklo_ps(r[0], r[1]);
            let t1 = _mm256_unpackhi_ps(r[0], r[1]);
            let t2 = _mm256_unpacklo_ps(r[2], r[3]);
            let t3 = _mm256_unpackhi_ps(r[2], r[3]);
            let t4 = _mm256_unpacklo_ps(r[4], r[5]);
            let t5 = _mm256_unpackhi_ps(r[4], r[5]);
            let t6 = _mm256_unpacklo_ps(r[6], r[7]);
            let t7 = _mm256_unpackhi_ps(r[6], r[7]);
            let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
            let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
            let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
            let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
            let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
            let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
            let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
            let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
            let o = [
                _mm256_permute2f128_ps::<0x20>(u0, u4),
                _mm256_permute2f128_ps::<0x20>(u1, u5),
                _mm256_permute2f128_ps::<0x20>(u2, u6),
                _mm256_permute2f128_ps::<0x20>(u3, u7),
                _mm256_permute2f128_ps::<0x31>(u0, u4),
                _mm256_permute2f128_ps::<0x31>(u1, u5),
                _mm256_permute2f128_ps::<0x31>(u2, u6),
                _mm256_permute2f128_ps::<0x31>(u3, u7),
            ];
            for (k, v) in o.into_iter().enumerate() {
                unsafe { _mm256_storeu_ps(d.add((c0 + k) * rows + r0), v) };
            }
        }
    }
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
            // The portable body (what a CPU without AVX2 runs) gives the same bytes.
            assert_eq!(
                crop_resize::<false>(&img, x0, y0, side, size),
                want,
                "{w}×{h} → {size}, portable"
            );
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

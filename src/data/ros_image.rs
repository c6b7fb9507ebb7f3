//! Camera frames of ROS recordings to training images: `sensor_msgs/msg/CompressedImage` (JPEG,
//! PNG) and `sensor_msgs/msg/Image` (rgb8, bgr8, rgba8, bgra8, mono8) decoded to RGB, then the
//! centre square crop and resize that `geometry::CameraModel::centre_square` folds into the
//! intrinsics (crop offset ⌊(W − side)/2⌋, edge-aligned resize), so labels and pixels agree.
use image::RgbImage;

use super::cdr::Value;

#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    #[error("{field}: {message}")]
    Field { field: String, message: String },
    #[error("cannot decode the {format} image: {source}")]
    Decode {
        format: String,
        #[source]
        source: image::ImageError,
    },
    #[error("unsupported raw image encoding {0:?} (expected rgb8, bgr8, rgba8, bgra8 or mono8)")]
    Encoding(String),
    #[error(
        "raw image of {width}×{height} {encoding} with step {step} needs {need} bytes, has {have}"
    )]
    Size {
        width: usize,
        height: usize,
        encoding: String,
        step: usize,
        need: usize,
        have: usize,
    },
}

fn field<T>(r: Result<T, super::cdr::ValueError>, name: &str) -> Result<T, ImageError> {
    r.map_err(|e| ImageError::Field {
        field: name.into(),
        message: e.to_string(),
    })
}

/// For `map_err`: a decoder error of an image in `format` (the message's field, which may be
/// empty).
fn decode_error(format: &str) -> impl Fn(image::ImageError) -> ImageError + '_ {
    move |source| ImageError::Decode {
        format: if format.is_empty() {
            "compressed".into()
        } else {
            format.to_owned()
        },
        source,
    }
}

/// A `CompressedImage` message to RGB.
pub fn decode_compressed(msg: &Value) -> Result<RgbImage, ImageError> {
    let format = field(msg.str_at("format"), "format")?;
    let data = field(msg.bytes_at("data"), "data")?;
    let img = image::load_from_memory(data).map_err(decode_error(format))?;
    // No copy when the decoder gave RGB already (JPEG does); a conversion otherwise.
    Ok(img.into_rgb8())
}

/// A `CompressedImage` message decoded to RGB and lent to `use_image`: [`decode_compressed`]
/// for pipelines that decode thousands of frames. A JPEG (what camera drivers publish) is decoded
/// into a per-thread buffer that is reused from frame to frame, so no frame pays for allocating
/// and clearing its ~1 MB of pixels; other formats are decoded as [`decode_compressed`] does.
pub fn decode_compressed_with<R>(
    msg: &Value,
    use_image: impl FnOnce(&RgbImage) -> R,
) -> Result<R, ImageError> {
    use image::ImageDecoder;
    thread_local! {
        static PIXELS: std::cell::RefCell<Vec<u8>> = const { std::cell::RefCell::new(Vec::new()) };
    }
    let format = field(msg.str_at("format"), "format")?;
    let data = field(msg.bytes_at("data"), "data")?;
    if image::guess_format(data).ok() != Some(image::ImageFormat::Jpeg) {
        return decode_compressed(msg).map(|img| use_image(&img));
    }
    let failed = decode_error(format);
    let decoder =
        image::codecs::jpeg::JpegDecoder::new(std::io::Cursor::new(data)).map_err(&failed)?;
    if decoder.color_type() != image::ColorType::Rgb8 {
        // Greyscale (or CMYK) JPEGs: the general path converts them.
        return decode_compressed(msg).map(|img| use_image(&img));
    }
    let (w, h) = decoder.dimensions();
    let mut pixels = PIXELS.with(|p| std::mem::take(&mut *p.borrow_mut()));
    // Every byte is written by the decoder: the buffer is resized, not cleared, between frames.
    pixels.resize(decoder.total_bytes() as usize, 0);
    let decoded = decoder.read_image(&mut pixels).map_err(failed);
    let img = RgbImage::from_raw(w, h, pixels).expect("w·h·3 bytes");
    let out = decoded.map(|()| use_image(&img));
    PIXELS.with(|p| *p.borrow_mut() = img.into_raw());
    out
}

/// A raw `Image` message to RGB.
pub fn decode_raw(msg: &Value) -> Result<RgbImage, ImageError> {
    let width = field(msg.u64_at("width"), "width")? as usize;
    let height = field(msg.u64_at("height"), "height")? as usize;
    let step = field(msg.u64_at("step"), "step")? as usize;
    let encoding = field(msg.str_at("encoding"), "encoding")?.to_owned();
    let data = field(msg.bytes_at("data"), "data")?;
    let (channels, order): (usize, [usize; 3]) = match encoding.as_str() {
        "rgb8" => (3, [0, 1, 2]),
        "bgr8" => (3, [2, 1, 0]),
        "rgba8" => (4, [0, 1, 2]),
        "bgra8" => (4, [2, 1, 0]),
        "mono8" => (1, [0, 0, 0]),
        other => return Err(ImageError::Encoding(other.into())),
    };
    let need = if height == 0 {
        0
    } else {
        step * (height - 1) + width * channels
    };
    if step < width * channels || data.len() < need || width == 0 || height == 0 {
        return Err(ImageError::Size {
            width,
            height,
            encoding,
            step,
            need,
            have: data.len(),
        });
    }
    let mut out = RgbImage::new(width as u32, height as u32);
    for (y, row) in out.rows_mut().enumerate() {
        let src = &data[y * step..y * step + width * channels];
        for (px, s) in row.zip(src.chunks_exact(channels)) {
            px.0 = [s[order[0]], s[order[1]], s[order[2]]];
        }
    }
    Ok(out)
}

/// The centre square of `img` resized to `size`×`size` (crop offset ⌊(W − side)/2⌋ as
/// `CameraModel::centre_square_crop`; bilinear, edge-aligned).
pub fn centre_square(img: &RgbImage, size: u32) -> RgbImage {
    let (w, h) = img.dimensions();
    let side = w.min(h);
    let (x0, y0) = ((w - side) / 2, (h - side) / 2);
    if side == size {
        image::imageops::crop_imm(img, x0, y0, side, side).to_image()
    } else {
        // = image::imageops::resize(&crop, size, size, FilterType::Triangle), bit for bit.
        super::resize::crop_resize_triangle(img, x0, y0, side, size)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn raw(encoding: &str, w: u64, h: u64, step: u64, data: Vec<u8>) -> Value {
        Value::structure([
            ("height", Value::U64(h)),
            ("width", Value::U64(w)),
            ("encoding", Value::Str(encoding.into())),
            ("is_bigendian", Value::U64(0)),
            ("step", Value::U64(step)),
            ("data", Value::Bytes(data)),
        ])
    }

    #[test]
    fn raw_encodings_decode_to_rgb_with_row_padding() {
        // 2×2 bgr8 with one padding byte per row.
        let img = decode_raw(&raw(
            "bgr8",
            2,
            2,
            7,
            vec![1, 2, 3, 4, 5, 6, 0, 7, 8, 9, 10, 11, 12, 0],
        ))
        .expect("bgr8");
        assert_eq!(img.get_pixel(0, 0).0, [3, 2, 1]);
        assert_eq!(img.get_pixel(1, 1).0, [12, 11, 10]);
        let mono = decode_raw(&raw("mono8", 2, 1, 2, vec![9, 200])).expect("mono8");
        assert_eq!(mono.get_pixel(1, 0).0, [200, 200, 200]);
        let err = decode_raw(&raw("rgb8", 2, 2, 6, vec![0; 11])).expect_err("short");
        assert!(err.to_string().contains("needs 12 bytes, has 11"), "{err}");
        assert!(matches!(
            decode_raw(&raw("yuv422", 2, 2, 4, vec![0; 8])),
            Err(ImageError::Encoding(_))
        ));
    }

    #[test]
    fn jpeg_frames_decode_and_crop_to_the_centre_square() {
        // A 64×32 frame: left quarter red, the centre half green, right quarter blue.
        let src = RgbImage::from_fn(64, 32, |x, _| match x {
            0..=15 => image::Rgb([255, 0, 0]),
            16..=47 => image::Rgb([0, 255, 0]),
            _ => image::Rgb([0, 0, 255]),
        });
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 95)
            .encode_image(&src)
            .expect("encode");
        let msg = Value::structure([
            ("format", Value::Str("jpeg".into())),
            ("data", Value::Bytes(jpeg)),
        ]);
        let img = decode_compressed(&msg).expect("jpeg");
        assert_eq!(img.dimensions(), (64, 32));
        // The reused-buffer path gives the same pixels, also after a larger frame used it.
        let big = image::RgbImage::from_pixel(128, 96, image::Rgb([9, 9, 9]));
        let mut big_jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut big_jpeg, 95)
            .encode_image(&big)
            .expect("encode");
        let big_msg = Value::structure([
            ("format", Value::Str("jpeg".into())),
            ("data", Value::Bytes(big_jpeg)),
        ]);
        let dims = decode_compressed_with(&big_msg, |i| i.dimensions()).expect("big");
        assert_eq!(dims, (128, 96));
        let lent = decode_compressed_with(&msg, |i| i.clone()).expect("lent");
        assert_eq!(lent, img);
        // The centre square is exactly the green part.
        let sq = centre_square(&img, 16);
        assert_eq!(sq.dimensions(), (16, 16));
        for p in sq.pixels() {
            assert!(p.0[1] > 200 && p.0[0] < 60 && p.0[2] < 60, "{p:?}");
        }
        let bad = Value::structure([
            ("format", Value::Str("jpeg".into())),
            ("data", Value::Bytes(vec![0xff, 0xd8, 0x00])),
        ]);
        assert!(decode_compressed(&bad)
            .expect_err("broken")
            .to_string()
            .contains("jpeg"));
        assert!(decode_compressed_with(&bad, |_| ())
            .expect_err("broken")
            .to_string()
            .contains("jpeg"));
    }
}

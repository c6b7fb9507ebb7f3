//! A recording of both wrist cameras' image topics (`configs/ur5e_dual.toml`): JPEG
//! `CompressedImage`s at 30 Hz with a moving test pattern, for camera replays in tests and
//! benchmarks.
use std::path::Path;

use fram::data::cdr::{self, Value};
use fram::data::ros_msg::{schemas, MsgRegistry};
use fram::data::{ChunkCompression, McapWriter, WriterOptions};

pub fn write_camera_recording(path: &Path, secs: f64, width: u32, height: u32) {
    let ty = "sensor_msgs/msg/CompressedImage";
    let reg = MsgRegistry::from_schema(ty, schemas::COMPRESSED_IMAGE).expect("schema");
    let mut w =
        McapWriter::create(path, &WriterOptions::new(ChunkCompression::Zstd)).expect("writer");
    let ch: Vec<u16> = ["left", "right"]
        .iter()
        .map(|s| {
            w.add_ros2_channel(
                &format!("/{s}/wrist_camera/image/compressed"),
                ty,
                schemas::COMPRESSED_IMAGE,
            )
            .expect("channel")
        })
        .collect();
    for k in 0..(secs * 30.0) as u64 {
        let t = 1_700_000_000_000_000_000 + k * 33_333_333;
        for (a, c) in ch.iter().enumerate() {
            let img = image::RgbImage::from_fn(width, height, |x, y| {
                image::Rgb([
                    (x * 255 / width) as u8,
                    ((y + 3 * k as u32) % 256) as u8,
                    90 * a as u8,
                ])
            });
            let mut jpeg = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 85)
                .encode(img.as_raw(), width, height, image::ExtendedColorType::Rgb8)
                .expect("jpeg");
            let mut v = cdr::default_value(&reg, ty).expect("default");
            v.set("header.stamp.sec", Value::I64((t / 1_000_000_000) as i64))
                .expect("sec");
            v.set("header.stamp.nanosec", Value::U64(t % 1_000_000_000))
                .expect("ns");
            v.set("format", "jpeg".into()).expect("format");
            v.set("data", Value::Bytes(jpeg)).expect("data");
            w.write(*c, t, &v).expect("write");
        }
    }
    w.finish().expect("finish");
}

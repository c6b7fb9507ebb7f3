//! Camera frames for fram-deploy: live V4L2/UVC capture ([`V4l2Camera`]) and replay of a
//! recording's image topic ([`McapReplay`]), both behind [`FrameSource`]; and [`policy_image`],
//! the training crop and resize, so that deploy and training preprocess frames identically.
//!
//! ## V4L2
//! [`V4l2Camera`] talks to `/dev/videoN` with raw ioctls (no libv4l): `VIDIOC_QUERYCAP` (the node
//! must have `V4L2_CAP_VIDEO_CAPTURE` and `V4L2_CAP_STREAMING`), `VIDIOC_S_FMT` (MJPEG preferred,
//! YUYV otherwise, at exactly the requested size), `VIDIOC_S_PARM` (frame rate), four mmap
//! buffers (`VIDIOC_REQBUFS`, `VIDIOC_QUERYBUF`, `mmap`, `VIDIOC_QBUF`) and `VIDIOC_STREAMON`;
//! each [`next_frame`](FrameSource::next_frame) waits with `poll` for a filled buffer, dequeues it
//! (`VIDIOC_DQBUF`), decodes it to RGB (MJPEG with `image`'s JPEG decoder, the standard Huffman
//! tables inserted when the camera leaves them out; YUYV by BT.601) and queues the buffer again.
//! Drop stops streaming, unmaps the buffers and closes the device.
//!
//! The structs and ioctl numbers are defined here to match `linux/videodev2.h` on 64-bit Linux
//! (x86_64, aarch64: `_IOC` numbering of asm-generic); compile-time checks pin their sizes and
//! numbers there.
//!
//! **Stamps** are `SystemTime::now()` (CLOCK_REALTIME, ns since the Unix epoch) taken when the
//! buffer is dequeued, not the driver's buffer timestamp: they are on the same clock as the rest
//! of the session recording, and late by the transfer and queueing delay (typically one frame
//! interval or less).
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use image::RgbImage;

use crate::data::cdr::Value;
use crate::data::mcap_reader::{McapError, Recording, Truncation};
use crate::data::ros_image::{self, ImageError};

/// One camera frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Capture time, ns since the Unix epoch (see the module docs for each source).
    pub stamp_ns: i64,
    /// Full resolution, upright.
    pub image: RgbImage,
}

/// Where frames come from.
pub trait FrameSource: Send {
    /// The next frame, waiting at most `timeout` for it.
    fn next_frame(&mut self, timeout: Duration) -> Result<Frame, CameraError>;
    /// The source, for logs and errors (device path and card name, or recording and topic).
    fn name(&self) -> &str;
}

/// The image the policy sees: the centre square of `frame` resized to `size`×`size`, exactly as
/// the training data was made ([`ros_image::centre_square`]).
pub fn policy_image(frame: &RgbImage, size: u32) -> RgbImage {
    ros_image::centre_square(frame, size)
}

/// Why a camera gives no frame.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    #[error("{}: cannot open the camera: {source}", .device.display())]
    Open {
        device: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: not a V4L2 capture device (VIDIOC_QUERYCAP: {source})", .device.display())]
    NotV4l2 {
        device: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: not a V4L2 capture device: {message}", .device.display())]
    NotCapture { device: PathBuf, message: String },
    #[error("{}: {ioctl}: {source}", .device.display())]
    Ioctl {
        device: PathBuf,
        ioctl: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: {message}", .device.display())]
    Format { device: PathBuf, message: String },
    #[error("{camera}: no frame within {timeout:?}")]
    Timeout { camera: String, timeout: Duration },
    #[error("{camera}: cannot decode the {format} frame: {message}")]
    Decode {
        camera: String,
        format: &'static str,
        message: String,
    },
    #[error("{camera}: end of the recording")]
    EndOfStream { camera: String },
    #[error(transparent)]
    Recording(#[from] McapError),
    #[error("{}: topic `{topic}`: {message}", .path.display())]
    Replay {
        path: PathBuf,
        topic: String,
        message: String,
    },
    #[error("{}: topic `{topic}`, frame {index} (stamp {stamp_ns} ns): {source}", .path.display())]
    ReplayImage {
        path: PathBuf,
        topic: String,
        index: usize,
        stamp_ns: i64,
        #[source]
        source: Box<ImageError>,
    },
}

fn now_ns() -> i64 {
    // A clock before 1970 or after 2262 is not something to recover from: use 0 / i64::MAX.
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| i64::try_from(d.as_nanos()).unwrap_or(i64::MAX))
        .unwrap_or(0)
}

// ---------------------------------------------------------------------------------------------
// Pixel conversions

/// BT.601 limited range ("studio swing", what UVC cameras send) YCbCr to RGB.
fn ycbcr601_to_rgb(y: u8, cb: u8, cr: u8) -> [u8; 3] {
    let c = 1.164_383_6 * (f32::from(y) - 16.0);
    let d = f32::from(cb) - 128.0;
    let e = f32::from(cr) - 128.0;
    let px = |v: f32| v.round().clamp(0.0, 255.0) as u8;
    [
        px(c + 1.596_026_8 * e),
        px(c - 0.391_762_3 * d - 0.812_967_6 * e),
        px(c + 2.017_232_1 * d),
    ]
}

/// A YUYV (YUY2: `Y0 U Y1 V` for each pair of pixels) frame to RGB by BT.601 (limited range);
/// rows are `stride` bytes apart. `None` when `data` is too short or the width is odd.
pub fn yuyv_to_rgb(data: &[u8], width: u32, height: u32, stride: usize) -> Option<RgbImage> {
    let (w, h) = (width as usize, height as usize);
    if w == 0 || h == 0 || w % 2 != 0 || stride < 2 * w {
        return None;
    }
    let need = stride.checked_mul(h - 1)?.checked_add(2 * w)?;
    if data.len() < need {
        return None;
    }
    let mut out = RgbImage::new(width, height);
    for (y, row) in out.as_mut().chunks_exact_mut(3 * w).enumerate() {
        let src = &data[y * stride..y * stride + 2 * w];
        for (px, s) in row.chunks_exact_mut(6).zip(src.chunks_exact(4)) {
            px[..3].copy_from_slice(&ycbcr601_to_rgb(s[0], s[1], s[3]));
            px[3..].copy_from_slice(&ycbcr601_to_rgb(s[2], s[1], s[3]));
        }
    }
    Some(out)
}

// The Huffman tables of JPEG Annex K.3 (what MJPEG streams without a DHT segment use).
const DC_LUMA_BITS: [u8; 16] = [0, 1, 5, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0];
const DC_CHROMA_BITS: [u8; 16] = [0, 3, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0];
const DC_VALUES: [u8; 12] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11];
const AC_LUMA_BITS: [u8; 16] = [0, 2, 1, 3, 3, 2, 4, 3, 5, 5, 4, 4, 0, 0, 1, 0x7d];
#[rustfmt::skip]
const AC_LUMA_VALUES: [u8; 162] = [
    0x01, 0x02, 0x03, 0x00, 0x04, 0x11, 0x05, 0x12, 0x21, 0x31, 0x41, 0x06, 0x13, 0x51, 0x61, 0x07,
    0x22, 0x71, 0x14, 0x32, 0x81, 0x91, 0xA1, 0x08, 0x23, 0x42, 0xB1, 0xC1, 0x15, 0x52, 0xD1, 0xF0,
    0x24, 0x33, 0x62, 0x72, 0x82, 0x09, 0x0A, 0x16, 0x17, 0x18, 0x19, 0x1A, 0x25, 0x26, 0x27, 0x28,
    0x29, 0x2A, 0x34, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3A, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48, 0x49,
    0x4A, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5A, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68, 0x69,
    0x6A, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7A, 0x83, 0x84, 0x85, 0x86, 0x87, 0x88, 0x89,
    0x8A, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9A, 0xA2, 0xA3, 0xA4, 0xA5, 0xA6, 0xA7,
    0xA8, 0xA9, 0xAA, 0xB2, 0xB3, 0xB4, 0xB5, 0xB6, 0xB7, 0xB8, 0xB9, 0xBA, 0xC2, 0xC3, 0xC4, 0xC5,
    0xC6, 0xC7, 0xC8, 0xC9, 0xCA, 0xD2, 0xD3, 0xD4, 0xD5, 0xD6, 0xD7, 0xD8, 0xD9, 0xDA, 0xE1, 0xE2,
    0xE3, 0xE4, 0xE5, 0xE6, 0xE7, 0xE8, 0xE9, 0xEA, 0xF1, 0xF2, 0xF3, 0xF4, 0xF5, 0xF6, 0xF7, 0xF8,
    0xF9, 0xFA,
];
const AC_CHROMA_BITS: [u8; 16] = [0, 2, 1, 2, 4, 4, 3, 4, 7, 5, 4, 4, 0, 1, 2, 0x77];
#[rustfmt::skip]
const AC_CHROMA_VALUES: [u8; 162] = [
    0x00, 0x01, 0x02, 0x03, 0x11, 0x04, 0x05, 0x21, 0x31, 0x06, 0x12, 0x41, 0x51, 0x07, 0x61, 0x71,
    0x13, 0x22, 0x32, 0x81, 0x08, 0x14, 0x42, 0x91, 0xA1, 0xB1, 0xC1, 0x09, 0x23, 0x33, 0x52, 0xF0,
    0x15, 0x62, 0x72, 0xD1, 0x0A, 0x16, 0x24, 0x34, 0xE1, 0x25, 0xF1, 0x17, 0x18, 0x19, 0x1A, 0x26,
    0x27, 0x28, 0x29, 0x2A, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3A, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48,
    0x49, 0x4A, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5A, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68,
    0x69, 0x6A, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7A, 0x82, 0x83, 0x84, 0x85, 0x86, 0x87,
    0x88, 0x89, 0x8A, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9A, 0xA2, 0xA3, 0xA4, 0xA5,
    0xA6, 0xA7, 0xA8, 0xA9, 0xAA, 0xB2, 0xB3, 0xB4, 0xB5, 0xB6, 0xB7, 0xB8, 0xB9, 0xBA, 0xC2, 0xC3,
    0xC4, 0xC5, 0xC6, 0xC7, 0xC8, 0xC9, 0xCA, 0xD2, 0xD3, 0xD4, 0xD5, 0xD6, 0xD7, 0xD8, 0xD9, 0xDA,
    0xE2, 0xE3, 0xE4, 0xE5, 0xE6, 0xE7, 0xE8, 0xE9, 0xEA, 0xF2, 0xF3, 0xF4, 0xF5, 0xF6, 0xF7, 0xF8,
    0xF9, 0xFA,
];

/// The DHT segment of the four standard tables.
fn standard_dht() -> Vec<u8> {
    let tables: [(u8, &[u8; 16], &[u8]); 4] = [
        (0x00, &DC_LUMA_BITS, &DC_VALUES),
        (0x10, &AC_LUMA_BITS, &AC_LUMA_VALUES),
        (0x01, &DC_CHROMA_BITS, &DC_VALUES),
        (0x11, &AC_CHROMA_BITS, &AC_CHROMA_VALUES),
    ];
    let len: usize = 2 + tables.iter().map(|t| 17 + t.2.len()).sum::<usize>();
    let mut out = vec![0xFF, 0xC4, (len >> 8) as u8, len as u8];
    for (class_id, bits, values) in tables {
        out.push(class_id);
        out.extend_from_slice(bits);
        out.extend_from_slice(values);
    }
    out
}

/// Where the standard Huffman tables must go in `jpeg`: the offset of the first SOS marker when
/// no DHT segment comes before it; `None` when the frame has its own tables (or cannot be
/// parsed, which the decoder then reports).
fn missing_dht_at(jpeg: &[u8]) -> Option<usize> {
    if !jpeg.starts_with(&[0xFF, 0xD8]) {
        return None;
    }
    let mut pos = 2;
    loop {
        if *jpeg.get(pos)? != 0xFF {
            return None;
        }
        // Fill bytes before a marker.
        let mut m = pos + 1;
        while *jpeg.get(m)? == 0xFF {
            m += 1;
        }
        match jpeg[m] {
            0xC4 => return None,
            0xDA => return Some(pos),
            0x01 | 0xD0..=0xD8 => pos = m + 1,
            _ => {
                let len = u16::from_be_bytes([*jpeg.get(m + 1)?, *jpeg.get(m + 2)?]) as usize;
                pos = m + 1 + len;
            }
        }
    }
}

/// An MJPEG frame to RGB (the standard Huffman tables inserted where the frame has none).
fn decode_mjpeg(data: &[u8]) -> Result<RgbImage, image::ImageError> {
    let with_tables;
    let jpeg = match missing_dht_at(data) {
        Some(at) => {
            let mut v = Vec::with_capacity(data.len() + 420);
            v.extend_from_slice(&data[..at]);
            v.extend_from_slice(&standard_dht());
            v.extend_from_slice(&data[at..]);
            with_tables = v;
            &with_tables[..]
        }
        None => data,
    };
    Ok(image::load_from_memory_with_format(jpeg, image::ImageFormat::Jpeg)?.to_rgb8())
}

// ---------------------------------------------------------------------------------------------
// linux/videodev2.h

#[allow(dead_code)] // every field of the kernel structs is declared, not all are read
mod sys {
    use std::mem::size_of;

    pub const BUF_TYPE_VIDEO_CAPTURE: u32 = 1;
    pub const MEMORY_MMAP: u32 = 1;
    pub const FIELD_ANY: u32 = 0;
    pub const CAP_VIDEO_CAPTURE: u32 = 0x0000_0001;
    pub const CAP_STREAMING: u32 = 0x0400_0000;
    pub const CAP_DEVICE_CAPS: u32 = 0x8000_0000;
    pub const CAP_TIMEPERFRAME: u32 = 0x1000;
    pub const BUF_FLAG_ERROR: u32 = 0x0040;

    pub const fn fourcc(c: &[u8; 4]) -> u32 {
        (c[0] as u32) | (c[1] as u32) << 8 | (c[2] as u32) << 16 | (c[3] as u32) << 24
    }
    pub const PIX_FMT_MJPEG: u32 = fourcc(b"MJPG");
    pub const PIX_FMT_YUYV: u32 = fourcc(b"YUYV");

    /// `struct v4l2_capability`.
    #[repr(C)]
    pub struct Capability {
        pub driver: [u8; 16],
        pub card: [u8; 32],
        pub bus_info: [u8; 32],
        pub version: u32,
        pub capabilities: u32,
        pub device_caps: u32,
        pub reserved: [u32; 3],
    }

    /// `struct v4l2_pix_format`.
    #[repr(C)]
    #[derive(Clone, Copy)]
    pub struct PixFormat {
        pub width: u32,
        pub height: u32,
        pub pixelformat: u32,
        pub field: u32,
        pub bytesperline: u32,
        pub sizeimage: u32,
        pub colorspace: u32,
        pub priv_: u32,
        pub flags: u32,
        pub ycbcr_enc: u32,
        pub quantization: u32,
        pub xfer_func: u32,
    }

    /// The `fmt` union of `struct v4l2_format`: 200 bytes, pointer-aligned (`struct v4l2_window`
    /// holds pointers).
    #[repr(C)]
    pub union FormatUnion {
        pub pix: PixFormat,
        pub raw_data: [u8; 200],
        pub align: [*mut libc::c_void; 200 / size_of::<*mut libc::c_void>()],
    }

    /// `struct v4l2_format`.
    #[repr(C)]
    pub struct Format {
        pub type_: u32,
        pub fmt: FormatUnion,
    }

    /// `struct v4l2_fract`.
    #[repr(C)]
    #[derive(Clone, Copy)]
    pub struct Fract {
        pub numerator: u32,
        pub denominator: u32,
    }

    /// `struct v4l2_captureparm`.
    #[repr(C)]
    #[derive(Clone, Copy)]
    pub struct CaptureParm {
        pub capability: u32,
        pub capturemode: u32,
        pub timeperframe: Fract,
        pub extendedmode: u32,
        pub readbuffers: u32,
        pub reserved: [u32; 4],
    }

    /// The `parm` union of `struct v4l2_streamparm`.
    #[repr(C)]
    pub union StreamParmUnion {
        pub capture: CaptureParm,
        pub raw_data: [u8; 200],
    }

    /// `struct v4l2_streamparm`.
    #[repr(C)]
    pub struct StreamParm {
        pub type_: u32,
        pub parm: StreamParmUnion,
    }

    /// `struct v4l2_requestbuffers`.
    #[repr(C)]
    pub struct RequestBuffers {
        pub count: u32,
        pub type_: u32,
        pub memory: u32,
        pub capabilities: u32,
        pub flags: u8,
        pub reserved: [u8; 3],
    }

    /// `struct v4l2_timecode`.
    #[repr(C)]
    #[derive(Clone, Copy)]
    pub struct Timecode {
        pub type_: u32,
        pub flags: u32,
        pub frames: u8,
        pub seconds: u8,
        pub minutes: u8,
        pub hours: u8,
        pub userbits: [u8; 4],
    }

    /// The `m` union of `struct v4l2_buffer`.
    #[repr(C)]
    #[derive(Clone, Copy)]
    pub union BufferM {
        pub offset: u32,
        pub userptr: libc::c_ulong,
        pub planes: *mut libc::c_void,
        pub fd: i32,
    }

    /// `struct v4l2_buffer`.
    #[repr(C)]
    pub struct Buffer {
        pub index: u32,
        pub type_: u32,
        pub bytesused: u32,
        pub flags: u32,
        pub field: u32,
        pub timestamp: libc::timeval,
        pub timecode: Timecode,
        pub sequence: u32,
        pub memory: u32,
        pub m: BufferM,
        pub length: u32,
        pub reserved2: u32,
        pub request_fd: i32,
    }

    // `_IOC` of asm-generic/ioctl.h (x86_64, aarch64, riscv64): nr 8 bits, type 8 bits, size
    // 14 bits, direction 2 bits (write 1, read 2).
    const IOC_WRITE: u32 = 1;
    const IOC_READ: u32 = 2;

    const fn ioc(dir: u32, nr: u32, size: usize) -> u32 {
        assert!(size < (1 << 14));
        (dir << 30) | ((size as u32) << 16) | ((b'V' as u32) << 8) | nr
    }

    pub const VIDIOC_QUERYCAP: u32 = ioc(IOC_READ, 0, size_of::<Capability>());
    pub const VIDIOC_S_FMT: u32 = ioc(IOC_READ | IOC_WRITE, 5, size_of::<Format>());
    pub const VIDIOC_REQBUFS: u32 = ioc(IOC_READ | IOC_WRITE, 8, size_of::<RequestBuffers>());
    pub const VIDIOC_QUERYBUF: u32 = ioc(IOC_READ | IOC_WRITE, 9, size_of::<Buffer>());
    pub const VIDIOC_QBUF: u32 = ioc(IOC_READ | IOC_WRITE, 15, size_of::<Buffer>());
    pub const VIDIOC_DQBUF: u32 = ioc(IOC_READ | IOC_WRITE, 17, size_of::<Buffer>());
    pub const VIDIOC_STREAMON: u32 = ioc(IOC_WRITE, 18, size_of::<libc::c_int>());
    pub const VIDIOC_STREAMOFF: u32 = ioc(IOC_WRITE, 19, size_of::<libc::c_int>());
    pub const VIDIOC_S_PARM: u32 = ioc(IOC_READ | IOC_WRITE, 22, size_of::<StreamParm>());

    // The sizes and numbers of linux/videodev2.h on 64-bit Linux.
    const _: () = assert!(size_of::<Capability>() == 104);
    const _: () = assert!(size_of::<PixFormat>() == 48);
    const _: () = assert!(size_of::<RequestBuffers>() == 20);
    const _: () = assert!(size_of::<CaptureParm>() == 40);
    const _: () = assert!(size_of::<StreamParm>() == 204);
    const _: () = assert!(size_of::<Timecode>() == 16);
    #[cfg(all(target_os = "linux", target_pointer_width = "64"))]
    mod checks {
        use super::*;
        const _: () = assert!(size_of::<Format>() == 208);
        const _: () = assert!(size_of::<Buffer>() == 88);
        const _: () = assert!(VIDIOC_QUERYCAP == 0x8068_5600);
        const _: () = assert!(VIDIOC_S_FMT == 0xc0d0_5605);
        const _: () = assert!(VIDIOC_REQBUFS == 0xc014_5608);
        const _: () = assert!(VIDIOC_QUERYBUF == 0xc058_5609);
        const _: () = assert!(VIDIOC_QBUF == 0xc058_560f);
        const _: () = assert!(VIDIOC_DQBUF == 0xc058_5611);
        const _: () = assert!(VIDIOC_STREAMON == 0x4004_5612);
        const _: () = assert!(VIDIOC_STREAMOFF == 0x4004_5613);
        const _: () = assert!(VIDIOC_S_PARM == 0xc0cc_5616);
    }
}

/// `ioctl(fd, request, arg)`, retried on EINTR.
///
/// # Safety
/// `T` must be the struct the kernel expects for `request` (its size is encoded in `request`).
unsafe fn ioctl<T>(fd: libc::c_int, request: u32, arg: &mut T) -> std::io::Result<()> {
    loop {
        // SAFETY: the caller guarantees `arg` is the argument struct of `request`; it is a live
        // exclusive reference for the duration of the call.
        let r = unsafe { libc::ioctl(fd, request as _, arg as *mut T) };
        if r != -1 {
            return Ok(());
        }
        let e = std::io::Error::last_os_error();
        if e.kind() != std::io::ErrorKind::Interrupted {
            return Err(e);
        }
    }
}

/// A zeroed kernel argument struct.
fn zeroed<T>() -> T {
    // SAFETY: only used for the `#[repr(C)]` plain-data structs of `sys` (integers, arrays,
    // unions of them and raw pointers), for which all-zero bytes are a valid value.
    unsafe { std::mem::zeroed() }
}

fn fourcc_name(f: u32) -> String {
    let b = f.to_le_bytes();
    if b.iter().all(|c| c.is_ascii_graphic() || *c == b' ') {
        String::from_utf8_lossy(&b).trim_end().to_string()
    } else {
        format!("0x{f:08x}")
    }
}

fn c_string(bytes: &[u8]) -> String {
    let end = bytes.iter().position(|b| *b == 0).unwrap_or(bytes.len());
    String::from_utf8_lossy(&bytes[..end]).into_owned()
}

/// One mmap'ed capture buffer; unmapped on drop.
struct MappedBuffer {
    ptr: *mut libc::c_void,
    len: usize,
}

impl Drop for MappedBuffer {
    fn drop(&mut self) {
        // SAFETY: `ptr`/`len` are exactly what mmap returned, unmapped only here.
        unsafe {
            libc::munmap(self.ptr, self.len);
        }
    }
}

/// The pixel format the device delivers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelFormat {
    Mjpeg,
    Yuyv,
}

/// A V4L2 (UVC) camera streaming into mmap buffers (see the module docs).
pub struct V4l2Camera {
    device: PathBuf,
    name: String,
    format: PixelFormat,
    width: u32,
    height: u32,
    bytes_per_line: usize,
    fps: Option<f64>,
    streaming: bool,
    // Dropped before `fd` (fields drop in declaration order): unmap, then close.
    buffers: Vec<MappedBuffer>,
    fd: std::os::fd::OwnedFd,
}

// SAFETY: the mapped buffers are owned by this struct alone (nothing else holds their pointers)
// and the kernel only writes a buffer while it is queued, when this struct does not read it; the
// file descriptor may be used from any thread.
unsafe impl Send for V4l2Camera {}

impl std::fmt::Debug for V4l2Camera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("V4l2Camera")
            .field("name", &self.name)
            .field("format", &self.format)
            .field("width", &self.width)
            .field("height", &self.height)
            .field("fps", &self.fps)
            .field("buffers", &self.buffers.len())
            .finish()
    }
}

const BUFFERS: u32 = 4;

fn format_error(device: &Path, message: String) -> CameraError {
    CameraError::Format {
        device: device.to_path_buf(),
        message,
    }
}

fn ioctl_error(device: &Path, ioctl: &'static str) -> impl FnOnce(std::io::Error) -> CameraError {
    let device = device.to_path_buf();
    move |source| CameraError::Ioctl {
        device,
        ioctl,
        source,
    }
}

/// The device node, opened read-write, non-blocking, close-on-exec.
fn open_device(device: &Path) -> Result<std::os::fd::OwnedFd, CameraError> {
    use std::os::fd::{FromRawFd, OwnedFd};
    use std::os::unix::ffi::OsStrExt;
    let open_error = |source| CameraError::Open {
        device: device.to_path_buf(),
        source,
    };
    let c_path = std::ffi::CString::new(device.as_os_str().as_bytes()).map_err(|_| {
        open_error(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "the path contains a NUL byte",
        ))
    })?;
    // SAFETY: a valid NUL-terminated path; the returned descriptor is owned below.
    let raw = unsafe {
        libc::open(
            c_path.as_ptr(),
            libc::O_RDWR | libc::O_NONBLOCK | libc::O_CLOEXEC,
        )
    };
    if raw < 0 {
        return Err(open_error(std::io::Error::last_os_error()));
    }
    // SAFETY: `raw` is a freshly opened descriptor nothing else owns.
    Ok(unsafe { OwnedFd::from_raw_fd(raw) })
}

/// The card's name, once the node is known to be a V4L2 video capture node with streaming I/O.
fn query_capture(device: &Path, fdn: libc::c_int) -> Result<String, CameraError> {
    let mut cap: sys::Capability = zeroed();
    // SAFETY: VIDIOC_QUERYCAP takes a `struct v4l2_capability`.
    if let Err(source) = unsafe { ioctl(fdn, sys::VIDIOC_QUERYCAP, &mut cap) } {
        return Err(match source.raw_os_error() {
            Some(libc::ENOTTY) | Some(libc::EINVAL) => CameraError::NotV4l2 {
                device: device.to_path_buf(),
                source,
            },
            _ => ioctl_error(device, "VIDIOC_QUERYCAP")(source),
        });
    }
    let card = c_string(&cap.card);
    let caps = if cap.capabilities & sys::CAP_DEVICE_CAPS != 0 {
        cap.device_caps
    } else {
        cap.capabilities
    };
    if caps & sys::CAP_VIDEO_CAPTURE == 0 {
        return Err(CameraError::NotCapture {
            device: device.to_path_buf(),
            message: format!(
                "{card} ({}): this node has no video capture (V4L2_CAP_VIDEO_CAPTURE, capabilities 0x{caps:08x}); a UVC camera's second node is its metadata node, try the other /dev/video*",
                c_string(&cap.driver)
            ),
        });
    }
    if caps & sys::CAP_STREAMING == 0 {
        return Err(CameraError::NotCapture {
            device: device.to_path_buf(),
            message: format!(
                "{card}: no streaming I/O (V4L2_CAP_STREAMING, capabilities 0x{caps:08x})"
            ),
        });
    }
    Ok(card)
}

/// Sets the format: MJPEG preferred, YUYV otherwise, at exactly the requested size.
fn choose_format(
    device: &Path,
    fdn: libc::c_int,
    card: &str,
    width: u32,
    height: u32,
) -> Result<(PixelFormat, sys::PixFormat), CameraError> {
    let mut offered = Vec::new();
    for (fourcc, kind) in [
        (sys::PIX_FMT_MJPEG, PixelFormat::Mjpeg),
        (sys::PIX_FMT_YUYV, PixelFormat::Yuyv),
    ] {
        let mut f: sys::Format = zeroed();
        f.type_ = sys::BUF_TYPE_VIDEO_CAPTURE;
        f.fmt.pix = sys::PixFormat {
            width,
            height,
            pixelformat: fourcc,
            field: sys::FIELD_ANY,
            ..zeroed()
        };
        // SAFETY: VIDIOC_S_FMT takes a `struct v4l2_format`.
        match unsafe { ioctl(fdn, sys::VIDIOC_S_FMT, &mut f) } {
            Ok(()) => {}
            Err(e) if e.raw_os_error() == Some(libc::EINVAL) => continue,
            Err(e) => return Err(ioctl_error(device, "VIDIOC_S_FMT")(e)),
        }
        // SAFETY: the driver filled in the `pix` member for a video capture format.
        let pix = unsafe { f.fmt.pix };
        if pix.pixelformat != fourcc {
            offered.push(fourcc_name(pix.pixelformat));
            continue;
        }
        if (pix.width, pix.height) != (width, height) {
            offered.push(format!(
                "{} at {}×{}",
                fourcc_name(fourcc),
                pix.width,
                pix.height
            ));
            continue;
        }
        return Ok((kind, pix));
    }
    Err(format_error(
        device,
        format!(
            "{card} offers neither MJPEG nor YUYV at {width}×{height} (VIDIOC_S_FMT gave: {})",
            if offered.is_empty() {
                "nothing".to_string()
            } else {
                offered.join(", ")
            }
        ),
    ))
}

/// Asks for `fps`: the rate the driver set, or `None` for a driver without rate control (it
/// streams at its own rate).
fn set_frame_rate(device: &Path, fdn: libc::c_int, fps: u32) -> Result<Option<f64>, CameraError> {
    let mut parm: sys::StreamParm = zeroed();
    parm.type_ = sys::BUF_TYPE_VIDEO_CAPTURE;
    parm.parm.capture = sys::CaptureParm {
        timeperframe: sys::Fract {
            numerator: 1,
            denominator: fps,
        },
        ..zeroed()
    };
    // SAFETY: VIDIOC_S_PARM takes a `struct v4l2_streamparm`.
    match unsafe { ioctl(fdn, sys::VIDIOC_S_PARM, &mut parm) } {
        Ok(()) => {
            // SAFETY: the driver filled in the `capture` member for a capture stream.
            let capture = unsafe { parm.parm.capture };
            Ok((capture.capability & sys::CAP_TIMEPERFRAME != 0
                && capture.timeperframe.numerator > 0)
                .then(|| {
                    f64::from(capture.timeperframe.denominator)
                        / f64::from(capture.timeperframe.numerator)
                }))
        }
        Err(e) if matches!(e.raw_os_error(), Some(libc::ENOTTY) | Some(libc::EINVAL)) => Ok(None),
        Err(e) => Err(ioctl_error(device, "VIDIOC_S_PARM")(e)),
    }
}

impl V4l2Camera {
    /// Open `device` (e.g. `/dev/video0`) for capture at exactly `width`×`height`, MJPEG if the
    /// camera offers it at that size, YUYV otherwise, at `fps` frames per second (the driver may
    /// pick the nearest rate it supports, or have no rate control: see [`fps`](Self::fps)), and
    /// start streaming.
    pub fn open(device: &Path, width: u32, height: u32, fps: u32) -> Result<Self, CameraError> {
        use std::os::fd::AsRawFd;
        if width == 0 || height == 0 || fps == 0 {
            return Err(format_error(
                device,
                format!("{width}×{height} at {fps} fps: width, height and fps must be positive"),
            ));
        }
        let fd = open_device(device)?;
        let fdn = fd.as_raw_fd();
        let card = query_capture(device, fdn)?;
        let (format, pix) = choose_format(device, fdn, &card, width, height)?;
        let bytes_per_line = match pix.bytesperline as usize {
            0 => 2 * width as usize,
            n => n,
        };
        let actual_fps = set_frame_rate(device, fdn, fps)?;
        let mut req = sys::RequestBuffers {
            count: BUFFERS,
            type_: sys::BUF_TYPE_VIDEO_CAPTURE,
            memory: sys::MEMORY_MMAP,
            ..zeroed()
        };
        // SAFETY: VIDIOC_REQBUFS takes a `struct v4l2_requestbuffers`.
        unsafe { ioctl(fdn, sys::VIDIOC_REQBUFS, &mut req) }
            .map_err(ioctl_error(device, "VIDIOC_REQBUFS"))?;
        if req.count < 2 {
            return Err(format_error(
                device,
                format!(
                    "VIDIOC_REQBUFS: the driver gave {} mmap buffers, at least 2 are needed",
                    req.count
                ),
            ));
        }
        let mut cam = V4l2Camera {
            name: format!("{} ({card})", device.display()),
            device: device.to_path_buf(),
            format,
            width,
            height,
            bytes_per_line,
            fps: actual_fps,
            streaming: false,
            buffers: Vec::with_capacity(req.count as usize),
            fd,
        };
        cam.map_buffers(req.count)?;
        for index in 0..req.count {
            cam.queue(index)?;
        }
        let mut kind = sys::BUF_TYPE_VIDEO_CAPTURE as libc::c_int;
        // SAFETY: VIDIOC_STREAMON takes an `int` buffer type.
        unsafe { ioctl(fdn, sys::VIDIOC_STREAMON, &mut kind) }
            .map_err(ioctl_error(device, "VIDIOC_STREAMON"))?;
        cam.streaming = true;
        Ok(cam)
    }

    /// Maps the driver's `count` capture buffers into [`Self::buffers`].
    fn map_buffers(&mut self, count: u32) -> Result<(), CameraError> {
        use std::os::fd::AsRawFd;
        let fdn = self.fd.as_raw_fd();
        for index in 0..count {
            let mut b = self.buffer_arg(index);
            // SAFETY: VIDIOC_QUERYBUF takes a `struct v4l2_buffer`.
            unsafe { ioctl(fdn, sys::VIDIOC_QUERYBUF, &mut b) }
                .map_err(ioctl_error(&self.device, "VIDIOC_QUERYBUF"))?;
            let len = b.length as usize;
            // SAFETY: the driver filled in `m.offset` for an mmap buffer.
            let offset = unsafe { b.m.offset };
            // SAFETY: maps the driver's buffer `index` at the offset it gave; checked below.
            let ptr = unsafe {
                libc::mmap(
                    std::ptr::null_mut(),
                    len,
                    libc::PROT_READ | libc::PROT_WRITE,
                    libc::MAP_SHARED,
                    fdn,
                    offset as libc::off_t,
                )
            };
            if ptr == libc::MAP_FAILED {
                return Err(ioctl_error(&self.device, "mmap")(
                    std::io::Error::last_os_error(),
                ));
            }
            self.buffers.push(MappedBuffer { ptr, len });
        }
        Ok(())
    }

    fn buffer_arg(&self, index: u32) -> sys::Buffer {
        sys::Buffer {
            index,
            type_: sys::BUF_TYPE_VIDEO_CAPTURE,
            memory: sys::MEMORY_MMAP,
            ..zeroed()
        }
    }

    fn queue(&self, index: u32) -> Result<(), CameraError> {
        use std::os::fd::AsRawFd;
        let mut b = self.buffer_arg(index);
        // SAFETY: VIDIOC_QBUF takes a `struct v4l2_buffer`.
        unsafe { ioctl(self.fd.as_raw_fd(), sys::VIDIOC_QBUF, &mut b) }.map_err(|source| {
            CameraError::Ioctl {
                device: self.device.clone(),
                ioctl: "VIDIOC_QBUF",
                source,
            }
        })
    }

    /// The pixel format the camera streams.
    pub fn pixel_format(&self) -> PixelFormat {
        self.format
    }

    /// Frame size (exactly what was asked for).
    pub fn size(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    /// The frame rate the driver set, where it reports one (`None` also for a driver without
    /// frame rate control, which streams at its own rate).
    pub fn fps(&self) -> Option<f64> {
        self.fps
    }

    fn decode(&self, data: &[u8]) -> Result<RgbImage, CameraError> {
        let decode_err = |format, message| CameraError::Decode {
            camera: self.name.clone(),
            format,
            message,
        };
        let image = match self.format {
            PixelFormat::Mjpeg => {
                decode_mjpeg(data).map_err(|e| decode_err("MJPEG", e.to_string()))?
            }
            PixelFormat::Yuyv => yuyv_to_rgb(data, self.width, self.height, self.bytes_per_line)
                .ok_or_else(|| {
                    decode_err(
                        "YUYV",
                        format!(
                            "{} bytes, a {}×{} frame with {} bytes per line needs {}",
                            data.len(),
                            self.width,
                            self.height,
                            self.bytes_per_line,
                            self.bytes_per_line * (self.height as usize - 1)
                                + 2 * self.width as usize
                        ),
                    )
                })?,
        };
        if image.dimensions() != (self.width, self.height) {
            return Err(decode_err(
                "MJPEG",
                format!(
                    "the frame is {}×{}, the stream {}×{}",
                    image.width(),
                    image.height(),
                    self.width,
                    self.height
                ),
            ));
        }
        Ok(image)
    }
}

impl FrameSource for V4l2Camera {
    fn next_frame(&mut self, timeout: Duration) -> Result<Frame, CameraError> {
        use std::os::fd::AsRawFd;
        let fdn = self.fd.as_raw_fd();
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let ms = left
                .as_nanos()
                .div_ceil(1_000_000)
                .min(libc::c_int::MAX as u128) as libc::c_int;
            let mut pfd = libc::pollfd {
                fd: fdn,
                events: libc::POLLIN,
                revents: 0,
            };
            // SAFETY: one valid pollfd.
            let r = unsafe { libc::poll(&mut pfd, 1, ms) };
            if r < 0 {
                let e = std::io::Error::last_os_error();
                if e.kind() == std::io::ErrorKind::Interrupted {
                    continue;
                }
                return Err(CameraError::Ioctl {
                    device: self.device.clone(),
                    ioctl: "poll",
                    source: e,
                });
            }
            if r == 0 {
                if Instant::now() >= deadline {
                    return Err(CameraError::Timeout {
                        camera: self.name.clone(),
                        timeout,
                    });
                }
                continue;
            }
            if pfd.revents & libc::POLLIN == 0 {
                return Err(CameraError::Ioctl {
                    device: self.device.clone(),
                    ioctl: "poll",
                    source: std::io::Error::other(format!(
                        "the device reports an error (revents 0x{:x}): unplugged, or streaming stopped",
                        pfd.revents
                    )),
                });
            }
            let mut b = self.buffer_arg(0);
            // SAFETY: VIDIOC_DQBUF takes a `struct v4l2_buffer`.
            match unsafe { ioctl(fdn, sys::VIDIOC_DQBUF, &mut b) } {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => continue,
                Err(source) => {
                    return Err(CameraError::Ioctl {
                        device: self.device.clone(),
                        ioctl: "VIDIOC_DQBUF",
                        source,
                    })
                }
            }
            let stamp_ns = now_ns();
            let index = b.index;
            let Some(buf) = self.buffers.get(index as usize) else {
                return Err(CameraError::Format {
                    device: self.device.clone(),
                    message: format!(
                        "VIDIOC_DQBUF returned buffer {index} of {}",
                        self.buffers.len()
                    ),
                });
            };
            let used = (b.bytesused as usize).min(buf.len);
            let decoded = if b.flags & sys::BUF_FLAG_ERROR != 0 || used == 0 {
                None // a damaged or empty frame: skip it
            } else {
                // SAFETY: the buffer is dequeued, so the driver does not write it until it is
                // queued again below; `used` is within the mapping.
                let data = unsafe { std::slice::from_raw_parts(buf.ptr as *const u8, used) };
                Some(self.decode(data))
            };
            self.queue(index)?;
            if let Some(image) = decoded {
                return image.map(|image| Frame { stamp_ns, image });
            }
        }
    }

    fn name(&self) -> &str {
        &self.name
    }
}

impl Drop for V4l2Camera {
    fn drop(&mut self) {
        use std::os::fd::AsRawFd;
        if self.streaming {
            let mut kind = sys::BUF_TYPE_VIDEO_CAPTURE as libc::c_int;
            // SAFETY: VIDIOC_STREAMOFF takes an `int` buffer type. Nothing to do on failure.
            let _ = unsafe { ioctl(self.fd.as_raw_fd(), sys::VIDIOC_STREAMOFF, &mut kind) };
        }
        // Then `buffers` unmap and `fd` closes (field order).
    }
}

// ---------------------------------------------------------------------------------------------
// Replay

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ImageKind {
    Compressed,
    Raw,
}

/// The image topic of a recording played as a camera: frames in recording order, stamped with
/// their `header.stamp`; with `realtime`, paced by the stamp differences (the first frame at
/// once). All messages of the topic are read into memory at open (JPEG bytes for compressed
/// images) and decoded one by one.
pub struct McapReplay {
    name: String,
    path: PathBuf,
    topic: String,
    kind: ImageKind,
    frames: VecDeque<(i64, Value)>,
    index: usize,
    total: usize,
    realtime: bool,
    /// Wall clock and stamp of the first frame handed out (realtime pacing).
    clock: Option<(Instant, i64)>,
    truncation: Option<Truncation>,
}

impl std::fmt::Debug for McapReplay {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("McapReplay")
            .field("name", &self.name)
            .field("frames", &self.total)
            .field("next", &self.index)
            .field("realtime", &self.realtime)
            .finish()
    }
}

impl McapReplay {
    /// Read the `sensor_msgs/msg/CompressedImage` or `sensor_msgs/msg/Image` messages of
    /// `image_topic` in the recording at `path`.
    pub fn open(path: &Path, image_topic: &str, realtime: bool) -> Result<Self, CameraError> {
        let rec = Recording::open(path)?;
        let replay_err = |message: String| CameraError::Replay {
            path: path.to_path_buf(),
            topic: image_topic.to_string(),
            message,
        };
        let mut kind = None;
        for t in rec.topics().into_iter().filter(|t| t.topic == image_topic) {
            let k = match t.type_name.as_str() {
                "sensor_msgs/msg/CompressedImage" | "sensor_msgs/CompressedImage" => {
                    ImageKind::Compressed
                }
                "sensor_msgs/msg/Image" | "sensor_msgs/Image" => ImageKind::Raw,
                other => {
                    return Err(replay_err(format!(
                        "type {other} is not an image (sensor_msgs/msg/CompressedImage or sensor_msgs/msg/Image)"
                    )))
                }
            };
            if kind.is_some_and(|x| x != k) {
                return Err(replay_err(
                    "the topic holds both compressed and raw images".to_string(),
                ));
            }
            kind = Some(k);
        }
        let mut frames = VecDeque::new();
        // A missing topic is reported by `read`, with the topics the recording has.
        let report = rec.read(&[image_topic], &mut |m| {
            let stamp = m
                .value
                .time_ns_at("header.stamp")
                .map_err(|e| e.to_string())?;
            frames.push_back((stamp, m.value.clone()));
            Ok(())
        })?;
        let Some(kind) = kind else {
            return Err(replay_err("the topic is not in the recording".to_string()));
        };
        Ok(McapReplay {
            name: format!("{}:{image_topic}", path.display()),
            path: path.to_path_buf(),
            topic: image_topic.to_string(),
            kind,
            total: frames.len(),
            frames,
            index: 0,
            realtime,
            clock: None,
            truncation: report.truncated,
        })
    }

    /// Frames in the topic.
    pub fn len(&self) -> usize {
        self.total
    }

    /// Whether the topic has no frames.
    pub fn is_empty(&self) -> bool {
        self.total == 0
    }

    /// Frames not handed out yet.
    pub fn remaining(&self) -> usize {
        self.frames.len()
    }

    /// Where the recording's damaged tail starts, if it has one (the frames before it play).
    pub fn truncation(&self) -> Option<&Truncation> {
        self.truncation.as_ref()
    }
}

impl FrameSource for McapReplay {
    fn next_frame(&mut self, timeout: Duration) -> Result<Frame, CameraError> {
        let Some(&(stamp_ns, _)) = self.frames.front() else {
            return Err(CameraError::EndOfStream {
                camera: self.name.clone(),
            });
        };
        if self.realtime {
            let (wall0, stamp0) = *self.clock.get_or_insert((Instant::now(), stamp_ns));
            let due = wall0 + Duration::from_nanos(u64::try_from(stamp_ns - stamp0).unwrap_or(0));
            let wait = due.saturating_duration_since(Instant::now());
            if wait > timeout {
                std::thread::sleep(timeout);
                return Err(CameraError::Timeout {
                    camera: self.name.clone(),
                    timeout,
                });
            }
            std::thread::sleep(wait);
        }
        let index = self.index;
        self.index += 1;
        let Some((_, value)) = self.frames.pop_front() else {
            return Err(CameraError::EndOfStream {
                camera: self.name.clone(),
            });
        };
        let image = match self.kind {
            ImageKind::Compressed => ros_image::decode_compressed(&value),
            ImageKind::Raw => ros_image::decode_raw(&value),
        }
        .map_err(|source| CameraError::ReplayImage {
            path: self.path.clone(),
            topic: self.topic.clone(),
            index,
            stamp_ns,
            source: Box::new(source),
        })?;
        Ok(Frame { stamp_ns, image })
    }

    fn name(&self) -> &str {
        &self.name
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::cdr;
    use crate::data::mcap_writer::{McapWriter, WriterOptions};
    use crate::data::ros_msg::{schemas, MsgRegistry};

    #[test]
    fn a_missing_device_is_an_error_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let dev = dir.path().join("video7");
        let err = V4l2Camera::open(&dev, 640, 480, 30).unwrap_err();
        assert!(matches!(err, CameraError::Open { .. }), "{err:?}");
        let text = err.to_string();
        assert!(text.contains(&dev.display().to_string()), "{text}");
    }

    #[test]
    fn a_file_that_is_no_camera_is_not_a_v4l2_capture_device() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("notes.txt");
        std::fs::write(&file, "hello").unwrap();
        for dev in [Path::new("/dev/null"), file.as_path()] {
            if !dev.exists() {
                continue;
            }
            let err = V4l2Camera::open(dev, 640, 480, 30).unwrap_err();
            assert!(matches!(err, CameraError::NotV4l2 { .. }), "{err:?}");
            let text = err.to_string();
            assert!(
                text.contains("not a V4L2 capture device")
                    && text.contains(&dev.display().to_string()),
                "{text}"
            );
        }
        let err = V4l2Camera::open(Path::new("/dev/null"), 0, 480, 30).unwrap_err();
        assert!(err.to_string().contains("must be positive"), "{err}");
    }

    #[test]
    fn yuyv_to_rgb_by_bt601() {
        // (Y, Cb, Cr) → RGB, limited range: black, white, grey, red, green, blue.
        let cases: [([u8; 3], [u8; 3]); 6] = [
            ([16, 128, 128], [0, 0, 0]),
            ([235, 128, 128], [255, 255, 255]),
            ([126, 128, 128], [128, 128, 128]),
            ([81, 90, 240], [254, 0, 0]),
            ([145, 54, 34], [0, 255, 1]),
            ([41, 240, 110], [0, 0, 255]),
        ];
        for ([y, u, v], rgb) in cases {
            assert_eq!(ycbcr601_to_rgb(y, u, v), rgb, "{y} {u} {v}");
        }
        // Two pixels share U and V; rows are `stride` bytes apart (4 bytes of padding here).
        let row0 = [16, 128, 235, 128, 81, 90, 81, 240];
        let row1 = [145, 54, 41, 34, 126, 128, 126, 128];
        let mut data = Vec::new();
        data.extend_from_slice(&row0);
        data.extend_from_slice(&[9, 9, 9, 9]);
        data.extend_from_slice(&row1);
        let img = yuyv_to_rgb(&data, 4, 2, 12).unwrap();
        assert_eq!(img.dimensions(), (4, 2));
        assert_eq!(img.get_pixel(0, 0).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(1, 0).0, [255, 255, 255]);
        assert_eq!(img.get_pixel(2, 0).0, [254, 0, 0]);
        assert_eq!(img.get_pixel(3, 0).0, [254, 0, 0]);
        assert_eq!(img.get_pixel(0, 1).0, [0, 255, 1]);
        assert_eq!(img.get_pixel(1, 1).0, ycbcr601_to_rgb(41, 54, 34));
        assert_eq!(img.get_pixel(2, 1).0, [128, 128, 128]);
        // Too short, odd width, stride below the row.
        assert!(yuyv_to_rgb(&data[..data.len() - 1], 4, 2, 12).is_none());
        assert!(yuyv_to_rgb(&data, 3, 2, 12).is_none());
        assert!(yuyv_to_rgb(&data, 4, 2, 6).is_none());
    }

    fn jpeg_bytes(img: &RgbImage, quality: u8) -> Vec<u8> {
        let mut out = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality)
            .encode_image(img)
            .unwrap();
        out
    }

    /// Remove every DHT segment (before the scan) of a JPEG.
    fn strip_dht(jpeg: &[u8]) -> Vec<u8> {
        let mut out = jpeg[..2].to_vec();
        let mut pos = 2;
        loop {
            let m = jpeg[pos + 1];
            if m == 0xDA {
                out.extend_from_slice(&jpeg[pos..]);
                return out;
            }
            let len = u16::from_be_bytes([jpeg[pos + 2], jpeg[pos + 3]]) as usize;
            if m != 0xC4 {
                out.extend_from_slice(&jpeg[pos..pos + 2 + len]);
            }
            pos += 2 + len;
        }
    }

    #[test]
    fn mjpeg_frames_without_huffman_tables_decode_with_the_standard_ones() {
        let img = RgbImage::from_fn(48, 32, |x, y| {
            image::Rgb([(x * 5) as u8, (y * 7) as u8, ((x + y) * 3) as u8])
        });
        let full = jpeg_bytes(&img, 85);
        assert_eq!(missing_dht_at(&full), None);
        let reference = decode_mjpeg(&full).unwrap();
        let bare = strip_dht(&full);
        assert!(bare.len() < full.len());
        let at = missing_dht_at(&bare).unwrap();
        assert_eq!(&bare[at..at + 2], &[0xFF, 0xDA]);
        assert_eq!(standard_dht().len(), 420);
        assert_eq!(decode_mjpeg(&bare).unwrap(), reference);
        // Garbage is a decode error, not a panic.
        for junk in [
            &[][..],
            &[0xFF, 0xD8],
            &[0xFF, 0xD8, 0xFF, 0xE0, 0xFF],
            &full[..100],
        ] {
            let _ = missing_dht_at(junk);
            assert!(decode_mjpeg(junk).is_err());
        }
    }

    #[test]
    fn the_policy_image_is_the_training_crop() {
        let img = RgbImage::from_fn(320, 240, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let p = policy_image(&img, 64);
        assert_eq!(p.dimensions(), (64, 64));
        assert_eq!(p, ros_image::centre_square(&img, 64));
        // The centre square: columns 40..280.
        assert_eq!(policy_image(&img, 240).get_pixel(0, 0).0, [40, 0, 7]);
    }

    const T0: i64 = 1_700_000_000_000_000_000;
    const DT: i64 = 40_000_000;

    fn frame_image(k: usize) -> RgbImage {
        RgbImage::from_fn(64, 48, |x, _| {
            image::Rgb([(k * 40) as u8, (x * 4) as u8, 90])
        })
    }

    /// A recording with `n` JPEG frames on `/cam/image/compressed`, raw ones on `/cam/image_raw`
    /// and a joint state topic.
    fn recording(path: &Path, n: usize) {
        let mut w = McapWriter::create_new(path, &WriterOptions::default()).unwrap();
        let ci = "sensor_msgs/msg/CompressedImage";
        let ri = "sensor_msgs/msg/Image";
        let js = "sensor_msgs/msg/JointState";
        let c = w
            .add_ros2_channel("/cam/image/compressed", ci, schemas::COMPRESSED_IMAGE)
            .unwrap();
        let r = w
            .add_ros2_channel("/cam/image_raw", ri, schemas::IMAGE)
            .unwrap();
        let j = w
            .add_ros2_channel("/joint_states", js, schemas::JOINT_STATE)
            .unwrap();
        let creg = MsgRegistry::from_schema(ci, schemas::COMPRESSED_IMAGE).unwrap();
        let rreg = MsgRegistry::from_schema(ri, schemas::IMAGE).unwrap();
        let jreg = MsgRegistry::from_schema(js, schemas::JOINT_STATE).unwrap();
        for k in 0..n {
            let t = T0 + k as i64 * DT;
            let stamp = |v: &mut Value| {
                v.set("header.stamp.sec", Value::I64(t / 1_000_000_000))
                    .unwrap();
                v.set(
                    "header.stamp.nanosec",
                    Value::U64((t % 1_000_000_000) as u64),
                )
                .unwrap();
            };
            let img = frame_image(k);
            let mut v = cdr::default_value(&creg, ci).unwrap();
            stamp(&mut v);
            v.set("format", "rgb8; jpeg compressed bgr8".into())
                .unwrap();
            v.set("data", Value::Bytes(jpeg_bytes(&img, 95))).unwrap();
            // Logged 3 ms after the stamp.
            w.write(c, t as u64 + 3_000_000, &v).unwrap();
            let mut v = cdr::default_value(&rreg, ri).unwrap();
            stamp(&mut v);
            v.set("width", Value::U64(64)).unwrap();
            v.set("height", Value::U64(48)).unwrap();
            v.set("encoding", "rgb8".into()).unwrap();
            v.set("step", Value::U64(64 * 3)).unwrap();
            v.set("data", Value::Bytes(img.into_raw())).unwrap();
            w.write(r, t as u64 + 3_000_000, &v).unwrap();
            let mut v = cdr::default_value(&jreg, js).unwrap();
            stamp(&mut v);
            w.write(j, t as u64, &v).unwrap();
        }
        w.finish().unwrap();
    }

    #[test]
    fn replay_plays_the_frames_of_a_recording_then_ends() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("session.mcap");
        recording(&path, 5);
        for topic in ["/cam/image/compressed", "/cam/image_raw"] {
            let mut cam = McapReplay::open(&path, topic, false).unwrap();
            assert_eq!((cam.len(), cam.remaining()), (5, 5));
            assert!(cam.name().contains(topic) && cam.name().contains("session.mcap"));
            for k in 0..5 {
                let f = cam.next_frame(Duration::from_millis(1)).unwrap();
                assert_eq!(f.stamp_ns, T0 + k as i64 * DT);
                assert_eq!(f.image.dimensions(), (64, 48));
                let px = f.image.get_pixel(20, 10).0;
                let want = frame_image(k).get_pixel(20, 10).0;
                for c in 0..3 {
                    assert!(
                        (px[c] as i32 - want[c] as i32).abs() <= 4,
                        "{px:?} {want:?}"
                    );
                }
            }
            for _ in 0..2 {
                let err = cam.next_frame(Duration::from_millis(1)).unwrap_err();
                assert!(matches!(err, CameraError::EndOfStream { .. }), "{err:?}");
                assert!(err.to_string().contains("end of the recording"));
            }
        }
    }

    #[test]
    fn realtime_replay_is_paced_by_the_stamps() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("paced.mcap");
        recording(&path, 4);
        let mut cam = McapReplay::open(&path, "/cam/image/compressed", true).unwrap();
        let start = Instant::now();
        cam.next_frame(Duration::from_secs(1)).unwrap();
        // The next frame is due 40 ms after the first: a 5 ms timeout runs out first.
        match cam.next_frame(Duration::from_millis(5)) {
            Err(CameraError::Timeout { timeout, .. }) => {
                assert_eq!(timeout, Duration::from_millis(5))
            }
            other => panic!("{other:?}"),
        }
        for k in 1..4 {
            let f = cam.next_frame(Duration::from_secs(1)).unwrap();
            assert_eq!(f.stamp_ns, T0 + k * DT);
        }
        let elapsed = start.elapsed();
        assert!(elapsed >= Duration::from_millis(120), "{elapsed:?}");
        assert!(elapsed < Duration::from_millis(2000), "{elapsed:?}");
        assert!(matches!(
            cam.next_frame(Duration::from_secs(1)),
            Err(CameraError::EndOfStream { .. })
        ));
    }

    #[test]
    fn replay_errors_name_the_recording_and_topic() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("r.mcap");
        recording(&path, 2);
        let err = McapReplay::open(&path, "/joint_states", false).unwrap_err();
        let text = err.to_string();
        assert!(
            text.contains("r.mcap")
                && text.contains("/joint_states")
                && text.contains("not an image"),
            "{text}"
        );
        let err = McapReplay::open(&path, "/cam/nope", false).unwrap_err();
        let text = err.to_string();
        assert!(
            text.contains("/cam/nope") && text.contains("/cam/image/compressed"),
            "{text}"
        );
        let err = McapReplay::open(&dir.path().join("none.mcap"), "/x", false).unwrap_err();
        assert!(err.to_string().contains("none.mcap"), "{err}");
        // A frame that does not decode: named, and the replay goes on.
        let bad = dir.path().join("bad.mcap");
        let mut w = McapWriter::create_new(&bad, &WriterOptions::default()).unwrap();
        let ci = "sensor_msgs/msg/CompressedImage";
        let c = w
            .add_ros2_channel("/img", ci, schemas::COMPRESSED_IMAGE)
            .unwrap();
        let reg = MsgRegistry::from_schema(ci, schemas::COMPRESSED_IMAGE).unwrap();
        let mut v = cdr::default_value(&reg, ci).unwrap();
        v.set("format", "jpeg".into()).unwrap();
        v.set("data", Value::Bytes(vec![1, 2, 3])).unwrap();
        w.write(c, 1, &v).unwrap();
        v.set("data", Value::Bytes(jpeg_bytes(&frame_image(1), 90)))
            .unwrap();
        w.write(c, 2, &v).unwrap();
        w.finish().unwrap();
        let mut cam = McapReplay::open(&bad, "/img", false).unwrap();
        let err = cam.next_frame(Duration::ZERO).unwrap_err();
        assert!(
            matches!(err, CameraError::ReplayImage { index: 0, .. }),
            "{err:?}"
        );
        assert!(err.to_string().contains("/img"), "{err}");
        assert_eq!(
            cam.next_frame(Duration::ZERO).unwrap().image.dimensions(),
            (64, 48)
        );
    }

    #[test]
    fn sources_are_send() {
        fn send<T: Send>() {}
        send::<V4l2Camera>();
        send::<McapReplay>();
        send::<Box<dyn FrameSource>>();
    }
}

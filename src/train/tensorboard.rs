//! TensorBoard event files of a training run: `RUN/events.out.tfevents.<secs>.<host>.<pid>`
//! beside `metrics.jsonl`, one per `fram-train` invocation, holding every number of every
//! metrics line as a scalar (`train/<key>`, `val/<key>`) and the validation pictures as PNG
//! images (`val/trajectories`).
//!
//! The format is TensorFlow's record file of `tensorflow.Event` protobufs: per record the
//! length (u64 LE), its masked CRC-32C, the bytes and their masked CRC-32C. The few fields of
//! `Event`, `Summary`, `Summary.Value`, `Summary.Image` and `SessionLog` written here are encoded
//! by hand (field numbers from TensorFlow's `event.proto` and `summary.proto`). Every record is
//! flushed, so TensorBoard shows a run as it trains and a killed run loses nothing written.
//!
//! A run resumed from step N starts its file with `SessionLog.START` at step N + 1, the first
//! it logs: TensorBoard's loader then drops the earlier files' events from that step on (those
//! written after the checkpoint it resumed from, which the resumed run writes again), as
//! `metrics.jsonl` is truncated to step N.
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use image::RgbImage;

use crate::data::batch::BatchData;
use crate::geometry::layout::POINT_DIM;
use crate::util::path_io::PathIoError;
use crate::viz::{render_panel, side_by_side, Panel, Style, TrajPoint};

/// An open event file.
#[derive(Debug)]
pub struct EventWriter {
    out: BufWriter<File>,
    path: PathBuf,
}

impl EventWriter {
    /// Creates a new event file in `dir` (never an existing one): the `file_version` record, and
    /// when the run `resumed` after `done` steps, a `SessionLog.START` at step `done + 1`.
    pub fn create(dir: &Path, done: u64, resumed: bool) -> Result<Self, PathIoError> {
        // Readers order a run's files by name: a later invocation's file must sort after the
        // earlier ones even within the same second.
        let secs = (wall_time().floor() as u64).max(newest_file_secs(dir).map_or(0, |s| s + 1));
        let name = format!(
            "events.out.tfevents.{secs}.{}.{}",
            hostname(),
            std::process::id()
        );
        let path = dir.join(name);
        let file = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&path)
            .map_err(PathIoError::doing(
                &path,
                "create the TensorBoard event file",
            ))?;
        let mut w = Self {
            out: BufWriter::new(file),
            path,
        };
        let mut e = Proto::default();
        e.double(1, wall_time())
            .int64(2, 0)
            .string(3, "brain.Event:2");
        w.record(&e)?;
        if resumed {
            let mut log = Proto::default();
            log.int64(1, SESSION_START);
            let mut e = event(done + 1);
            e.message(7, &log);
            w.record(&e)?;
        }
        Ok(w)
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// One event at `step` with a scalar per `(tag, value)`.
    pub fn scalars(&mut self, step: u64, values: &[(String, f64)]) -> Result<(), PathIoError> {
        if values.is_empty() {
            return Ok(());
        }
        let mut summary = Proto::default();
        for (tag, v) in values {
            let mut value = Proto::default();
            value.string(1, tag).float(2, *v as f32);
            summary.message(1, &value);
        }
        let mut e = event(step);
        e.message(5, &summary);
        self.record(&e)
    }

    /// One event at `step` with `img` (PNG-encoded) under `tag`.
    pub fn image(&mut self, step: u64, tag: &str, img: &RgbImage) -> Result<(), PathIoError> {
        let mut png = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .map_err(|e| {
                PathIoError::doing(&self.path, "encode a PNG for")(std::io::Error::other(e))
            })?;
        let mut im = Proto::default();
        im.int64(1, u64::from(img.height()))
            .int64(2, u64::from(img.width()))
            .int64(3, 3)
            .bytes(4, &png);
        let mut value = Proto::default();
        value.string(1, tag).message(4, &im);
        let mut summary = Proto::default();
        summary.message(1, &value);
        let mut e = event(step);
        e.message(5, &summary);
        self.record(&e)
    }

    /// Writes one record and flushes it.
    fn record(&mut self, e: &Proto) -> Result<(), PathIoError> {
        let data = &e.0;
        let len = (data.len() as u64).to_le_bytes();
        let at = PathIoError::doing(&self.path, "write the TensorBoard event file");
        let mut rec = Vec::with_capacity(data.len() + 16);
        rec.extend_from_slice(&len);
        rec.extend_from_slice(&masked_crc32c(&len).to_le_bytes());
        rec.extend_from_slice(data);
        rec.extend_from_slice(&masked_crc32c(data).to_le_bytes());
        self.out
            .write_all(&rec)
            .and_then(|()| self.out.flush())
            .map_err(at)
    }
}

/// The validation picture of sample `i` of batch `b`: per view (of `views`), the frame with the
/// label trajectory z_{t,k} (its valid points) beside the same frame with the predicted ẑ_{t,k}
/// (`pred`: that sample's `(V, K, 2)` normalised points, row-major).
pub fn trajectory_picture(b: &BatchData, i: usize, views: &[String], pred: &[f32]) -> RgbImage {
    let (s, k) = (b.size, b.k);
    let style = Style {
        scale: (448 / s.max(1)).clamp(1, 4) as u32,
        label_every: 5,
    };
    let mut panels = Vec::with_capacity(2 * b.views);
    for v in 0..b.views {
        let chw = &b.images[(i * b.views + v) * 3 * s * s..][..3 * s * s];
        let frame = RgbImage::from_fn(s as u32, s as u32, |x, y| {
            let at = y as usize * s + x as usize;
            let c = |ch: usize| (chw[ch * s * s + at].clamp(0.0, 1.0) * 255.0).round() as u8;
            image::Rgb([c(0), c(1), c(2)])
        });
        let label = &b.traj[(i * b.views + v) * k * POINT_DIM..][..k * POINT_DIM];
        let valid = &b.traj_valid[(i * b.views + v) * k..][..k];
        let points = (0..k)
            .map(|j| TrajPoint {
                u: label[j * POINT_DIM],
                v: label[j * POINT_DIM + 1],
                valid: valid[j] > 0.5,
            })
            .collect();
        let name = views.get(v).map_or("?", String::as_str);
        panels.push(render_panel(
            &Panel {
                image: &frame,
                title: format!("{name} label"),
                points,
                axes: None,
            },
            &style,
        ));
        let p = &pred[v * k * 2..][..k * 2];
        let points = (0..k)
            .map(|j| TrajPoint::valid(p[2 * j], p[2 * j + 1]))
            .collect();
        panels.push(render_panel(
            &Panel {
                image: &frame,
                title: format!("{name} predicted"),
                points,
                axes: None,
            },
            &style,
        ));
    }
    side_by_side(&panels, 8, image::Rgb([24, 24, 24]))
}

/// `SessionLog.SessionStatus.START`.
const SESSION_START: u64 = 1;

/// An `Event` at `step`, now.
fn event(step: u64) -> Proto {
    let mut e = Proto::default();
    e.double(1, wall_time()).int64(2, step);
    e
}

fn wall_time() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// The largest `<secs>` of the event files already in `dir`.
fn newest_file_secs(dir: &Path) -> Option<u64> {
    std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let rest = name.strip_prefix("events.out.tfevents.")?;
            rest.split('.').next()?.parse::<u64>().ok()
        })
        .max()
}

/// This machine's name for the file name (as TensorFlow's writers put it there), `localhost`
/// where it cannot be read; characters other than `[A-Za-z0-9.-]` become `_`.
fn hostname() -> String {
    let h = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .or_else(|_| std::fs::read_to_string("/etc/hostname"))
        .unwrap_or_default();
    let h: String = h
        .trim()
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '.' || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect();
    if h.is_empty() {
        "localhost".into()
    } else {
        h
    }
}

/// A protobuf message being encoded (fields appended in the order written).
#[derive(Debug, Default)]
struct Proto(Vec<u8>);

impl Proto {
    fn varint(&mut self, mut v: u64) {
        while v >= 0x80 {
            self.0.push((v as u8) | 0x80);
            v >>= 7;
        }
        self.0.push(v as u8);
    }

    fn key(&mut self, field: u32, wire: u8) {
        self.varint(u64::from(field) << 3 | u64::from(wire));
    }

    /// A varint field (int32, int64, enum); negative values are not needed here.
    fn int64(&mut self, field: u32, v: u64) -> &mut Self {
        self.key(field, 0);
        self.varint(v);
        self
    }

    fn double(&mut self, field: u32, v: f64) -> &mut Self {
        self.key(field, 1);
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }

    fn float(&mut self, field: u32, v: f32) -> &mut Self {
        self.key(field, 5);
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }

    fn bytes(&mut self, field: u32, v: &[u8]) -> &mut Self {
        self.key(field, 2);
        self.varint(v.len() as u64);
        self.0.extend_from_slice(v);
        self
    }

    fn string(&mut self, field: u32, v: &str) -> &mut Self {
        self.bytes(field, v.as_bytes())
    }

    fn message(&mut self, field: u32, m: &Proto) -> &mut Self {
        self.bytes(field, &m.0)
    }
}

/// CRC-32C (Castagnoli, reflected polynomial 0x82F63B78) of `data`.
fn crc32c(data: &[u8]) -> u32 {
    const TABLE: [u32; 256] = {
        let mut t = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = i as u32;
            let mut k = 0;
            while k < 8 {
                c = if c & 1 != 0 {
                    (c >> 1) ^ 0x82F6_3B78
                } else {
                    c >> 1
                };
                k += 1;
            }
            t[i] = c;
            i += 1;
        }
        t
    };
    let mut c = !0u32;
    for b in data {
        c = TABLE[((c ^ u32::from(*b)) & 0xFF) as usize] ^ (c >> 8);
    }
    !c
}

/// The record file's checksum: CRC-32C rotated right by 15 bits plus a constant.
fn masked_crc32c(data: &[u8]) -> u32 {
    let c = crc32c(data);
    (c.rotate_right(15)).wrapping_add(0xA282_EAD8)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_matches_the_published_check_values() {
        // RFC 3720 B.4 and the CRC catalogue's check value.
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(&[0u8; 32]), 0x8A91_36AA);
        assert_eq!(crc32c(&[0xFFu8; 32]), 0x62A8_AB43);
    }

    #[test]
    fn varints_and_fields_encode_as_protobuf_does() {
        let mut p = Proto::default();
        p.int64(1, 150);
        assert_eq!(p.0, [0x08, 0x96, 0x01]);
        let mut p = Proto::default();
        p.string(2, "testing");
        assert_eq!(p.0, [0x12, 0x07, b't', b'e', b's', b't', b'i', b'n', b'g']);
        let mut p = Proto::default();
        p.float(2, 1.0);
        assert_eq!(p.0, [0x15, 0, 0, 0x80, 0x3F]);
    }

    #[test]
    fn records_are_framed_with_masked_checksums_and_never_overwrite() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(dir.path(), 0, false).unwrap();
        w.scalars(3, &[("train/total".into(), 0.5)]).unwrap();
        let path = w.path().to_path_buf();
        drop(w);
        let bytes = std::fs::read(&path).unwrap();
        let mut at = 0;
        let mut records = 0;
        while at < bytes.len() {
            let len = u64::from_le_bytes(bytes[at..at + 8].try_into().unwrap()) as usize;
            let crc = u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap());
            assert_eq!(crc, masked_crc32c(&bytes[at..at + 8]));
            let data = &bytes[at + 12..at + 12 + len];
            let crc = u32::from_le_bytes(bytes[at + 12 + len..at + 16 + len].try_into().unwrap());
            assert_eq!(crc, masked_crc32c(data));
            at += 16 + len;
            records += 1;
        }
        assert_eq!((at, records), (bytes.len(), 2));
        // A second invocation's file sorts after the first, even within the same second.
        let again = EventWriter::create(dir.path(), 3, true).unwrap();
        assert!(again.path() > path.as_path());
        assert!(path
            .file_name()
            .unwrap()
            .to_string_lossy()
            .starts_with("events.out.tfevents."));
    }
}

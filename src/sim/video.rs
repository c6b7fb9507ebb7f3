//! Episode videos for `fram-eval --video N`.
//!
//! Owns the video frame picture ([`render_frame`]: every camera view with the policy's predicted
//! trajectory — dots coloured along k, the end point starred, the orientation axes of k = 0 — and
//! the local-feature sampling positions, under a caption bar) and the video file
//! ([`VideoWriter`]: MP4 through an `ffmpeg` executable on PATH, else an animated GIF through the
//! image crate). Drawing reuses [`crate::viz`]; points follow its conventions (normalised
//! `grid_sample(align_corners=False)` coordinates on upright frames).
//!
//! Files appear complete or not at all: frames go to the temporary `NAME.EXT.tmp-<pid>`
//! ([`crate::util::fs::temp_path`]), committed to `NAME.EXT` by [`VideoWriter::finish`]; a writer
//! dropped unfinished, or a failed finish, removes it, and creating a writer removes the
//! temporaries of killed runs for the same file.

use std::borrow::Cow;
use std::ffi::OsStr;
use std::fs::File;
use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use image::codecs::gif::{GifEncoder, Repeat};
use image::{Delay, Rgb, RgbImage, Rgba, RgbaImage};

use crate::util::path_io::PathIoError;
use crate::viz::{
    draw_text, font, render_panel, side_by_side, text_height, Panel, Style, TrajPoint, TITLE_BG,
    TITLE_FG,
};

/// Colour of the local-feature sampling positions.
pub const SAMPLE_COLOR: Rgb<u8> = Rgb([255, 0, 255]);
/// Background between and around panels.
pub const BACKGROUND: Rgb<u8> = Rgb([24, 24, 24]);
/// Horizontal gap between views, pixels.
pub const GAP: u32 = 8;
/// NeuQuant speed of the GIF encoder (1 best and slowest … 30 fastest).
const GIF_SPEED: i32 = 10;
/// Bytes of ffmpeg's stderr kept for error messages.
const STDERR_TAIL: usize = 4000;

/// What the policy predicted for one frame.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Overlay {
    /// Per view: K points `[u, v, d, Δu_x, Δv_x, Δu_y, Δv_y, Δu_z, Δv_z]` (as
    /// `PolicyOutput::trajectories`), normalised like [`crate::viz`].
    pub trajectories: Vec<Vec<[f32; 9]>>,
    /// Per view: the normalised (u, v) positions the local features were sampled at.
    pub sample_points: Vec<Vec<[f32; 2]>>,
}

/// One video frame before drawing.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct VideoFrame {
    /// Upright camera frames at the model's resolution, in view order.
    pub views: Vec<RgbImage>,
    /// The prediction in force at this step, if any.
    pub overlay: Option<Overlay>,
}

/// Errors from writing videos; each names the video file (the final name).
#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    #[error(transparent)]
    Io(#[from] PathIoError),
    #[error("{}: cannot encode GIF frame: {source}", path.display())]
    Encode {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    #[error("{}: {} {reason}", path.display(), program.display())]
    Ffmpeg {
        path: PathBuf,
        program: PathBuf,
        reason: String,
    },
    #[error("{}: MP4 asked for, but no ffmpeg executable is on PATH", path.display())]
    NoFfmpeg { path: PathBuf },
    #[error("{}: no frames were written", path.display())]
    NoFrames { path: PathBuf },
    #[error("{}: a {w}x{h} frame {reason}", path.display())]
    FrameSize {
        path: PathBuf,
        w: u32,
        h: u32,
        reason: &'static str,
    },
    #[error("{}: the frame rate must be at least 1 fps", path.display())]
    Fps { path: PathBuf },
}

type Result<T, E = VideoError> = std::result::Result<T, E>;

// ---------------------------------------------------------------------------
// Frames
// ---------------------------------------------------------------------------

/// Draws the sampling positions at the frame's own resolution (one pixel each), so that after
/// [`render_panel`]'s nearest-neighbour upscale they are `scale`-sized squares underneath the
/// trajectory markers. Points off the frame or non-finite are skipped.
fn mark_samples(img: &mut RgbImage, points: &[[f32; 2]]) {
    let (w, h) = img.dimensions();
    for p in points {
        let x = (p[0] as f64 + 1.0) / 2.0 * w as f64;
        let y = (p[1] as f64 + 1.0) / 2.0 * h as f64;
        if x.is_finite() && y.is_finite() && x >= 0.0 && y >= 0.0 {
            let (xi, yi) = (x.floor() as u64, y.floor() as u64);
            if xi < w as u64 && yi < h as u64 {
                img.put_pixel(xi as u32, yi as u32, SAMPLE_COLOR);
            }
        }
    }
}

/// Greedy word wrap to at most `max_chars` characters per line (long words are split).
fn wrap(text: &str, max_chars: usize) -> Vec<String> {
    let max_chars = max_chars.max(1);
    let mut lines = Vec::new();
    for para in text.split('\n') {
        let mut line: Vec<char> = Vec::new();
        for word in para.split_whitespace() {
            let mut word: Vec<char> = word.chars().collect();
            if !line.is_empty() && line.len() + 1 + word.len() <= max_chars {
                line.push(' ');
                line.append(&mut word);
                continue;
            }
            if !line.is_empty() {
                lines.push(line.drain(..).collect());
            }
            while word.len() > max_chars {
                let rest = word.split_off(max_chars);
                lines.push(word.into_iter().collect());
                word = rest;
            }
            line = word;
        }
        lines.push(line.into_iter().collect());
    }
    lines
}

/// The caption bar: `caption` wrapped to `width`, white on the title background, text at the
/// panels' title size for `scale`.
fn caption_bar(caption: &str, width: u32, scale: u32) -> RgbImage {
    let ts = (scale.max(1) / 2).max(1);
    let pad = 3 * ts;
    let advance = font::ADVANCE * ts;
    let max_chars =
        ((width.saturating_sub(2 * pad) + (font::ADVANCE - font::GLYPH_W) * ts) / advance) as usize;
    let text = wrap(caption, max_chars).join("\n");
    let height = 2 * pad + text_height(&text, ts);
    let mut bar = RgbImage::from_pixel(width, height, TITLE_BG);
    draw_text(&mut bar, pad as i32, pad as i32, &text, TITLE_FG, ts);
    bar
}

/// One video frame: the views side by side, each upscaled by `scale` under a title bar with its
/// name (`view_names[i]`, else "view i"), with the overlay's trajectory for that view (all points
/// valid, k = 0 and K−1 labelled, the k = 0 orientation axes) and its sampling positions
/// ([`SAMPLE_COLOR`] squares under the trajectory); above them a caption bar with `caption`
/// (`'\n'` starts a line; long lines wrap). Keep the caption's line count constant over an
/// episode (e.g. "task name\nstep 120  success 3/5") so that every frame has the same size.
pub fn render_frame(
    frame: &VideoFrame,
    view_names: &[String],
    caption: &str,
    scale: u32,
) -> RgbImage {
    let style = Style {
        scale,
        label_every: 0,
    };
    let overlay = frame.overlay.as_ref();
    let panels: Vec<RgbImage> = frame
        .views
        .iter()
        .enumerate()
        .map(|(i, view)| {
            let samples = overlay.and_then(|o| o.sample_points.get(i));
            let image = match samples {
                Some(s) if !s.is_empty() => {
                    let mut img = view.clone();
                    mark_samples(&mut img, s);
                    Cow::Owned(img)
                }
                _ => Cow::Borrowed(view),
            };
            let traj = overlay
                .and_then(|o| o.trajectories.get(i))
                .map(Vec::as_slice)
                .unwrap_or_default();
            let panel = Panel {
                image: &image,
                title: view_names
                    .get(i)
                    .cloned()
                    .unwrap_or_else(|| format!("view {i}")),
                points: traj.iter().map(|p| TrajPoint::valid(p[0], p[1])).collect(),
                axes: traj
                    .first()
                    .map(|p| [[p[3], p[4]], [p[5], p[6]], [p[7], p[8]]]),
            };
            render_panel(&panel, &style)
        })
        .collect();
    let body = side_by_side(&panels, GAP, BACKGROUND);
    let width = if body.width() > 0 {
        body.width()
    } else {
        // No views: a caption-only frame of a reasonable width.
        128 * scale.max(1)
    };
    let bar = caption_bar(caption, width, scale);
    let mut out = RgbImage::from_pixel(width, bar.height() + body.height(), BACKGROUND);
    for (x, y, px) in bar.enumerate_pixels() {
        out.put_pixel(x, y, *px);
    }
    for (x, y, px) in body.enumerate_pixels() {
        out.put_pixel(x, bar.height() + y, *px);
    }
    out
}

// ---------------------------------------------------------------------------
// Writer
// ---------------------------------------------------------------------------

/// Container of a video.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// H.264 (or ffmpeg's default MP4 codec) through an `ffmpeg` process.
    Mp4,
    /// Animated GIF (256 colours per frame, at most 50 fps).
    Gif,
}

/// `name` in the directories of `path_var` (a `PATH`-style list), if it is an executable file.
fn find_in_path(name: &str, path_var: &OsStr) -> Option<PathBuf> {
    std::env::split_paths(path_var)
        .map(|dir| dir.join(name))
        .find(|p| is_executable(p))
}

#[cfg(unix)]
fn is_executable(p: &Path) -> bool {
    use std::os::unix::fs::PermissionsExt;
    std::fs::metadata(p).is_ok_and(|m| m.is_file() && m.permissions().mode() & 0o111 != 0)
}

#[cfg(not(unix))]
fn is_executable(p: &Path) -> bool {
    p.is_file()
}

/// The `ffmpeg` executable on `PATH`, if any.
pub fn find_ffmpeg() -> Option<PathBuf> {
    let name = if cfg!(windows) {
        "ffmpeg.exe"
    } else {
        "ffmpeg"
    };
    std::env::var_os("PATH").and_then(|p| find_in_path(name, &p))
}

/// A `Write` handle shared between the GIF encoder and the writer, so that the writer can flush
/// and fsync the file after the encoder (which has no `into_inner`) wrote the trailer on drop.
#[derive(Clone)]
struct SharedFile(Arc<Mutex<BufWriter<File>>>);

impl SharedFile {
    fn with<T>(
        &self,
        f: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<T>,
    ) -> std::io::Result<T> {
        let mut guard = self
            .0
            .lock()
            .map_err(|_| std::io::Error::other("GIF writer poisoned by a panic"))?;
        f(&mut guard)
    }
}

impl Write for SharedFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.with(|w| w.write(buf))
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.with(|w| w.flush())
    }
}

struct Ffmpeg {
    child: Child,
    stdin: Option<ChildStdin>,
    stderr: Option<JoinHandle<String>>,
}

impl Ffmpeg {
    /// Closes stdin, waits for the process and returns (exit status, stderr tail).
    fn wait(&mut self) -> (std::io::Result<std::process::ExitStatus>, String) {
        drop(self.stdin.take());
        let status = self.child.wait();
        let stderr = self
            .stderr
            .take()
            .and_then(|h| h.join().ok())
            .unwrap_or_default();
        (status, stderr)
    }
}

enum Backend {
    Gif {
        encoder: Option<GifEncoder<SharedFile>>,
        file: SharedFile,
        delay: Delay,
    },
    Mp4 {
        program: PathBuf,
        process: Option<Ffmpeg>,
    },
}

/// Writes one video, frame by frame. The size is fixed by the first frame: later frames of
/// another size are cropped or padded (with [`BACKGROUND`]) at the bottom and right. An error
/// from [`VideoWriter::push`] leaves the writer unusable: drop it (that removes the temporary
/// file).
pub struct VideoWriter {
    path: PathBuf,
    tmp: PathBuf,
    fps: u32,
    size: Option<(u32, u32)>,
    frames: usize,
    backend: Backend,
    finished: bool,
}

impl std::fmt::Debug for VideoWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VideoWriter")
            .field("path", &self.path)
            .field("format", &self.format())
            .field("fps", &self.fps)
            .field("size", &self.size)
            .field("frames", &self.frames)
            .finish()
    }
}

/// `base` with `.ext` appended (not replacing anything after a dot in `base`).
fn with_ext(base: &Path, ext: &str) -> PathBuf {
    let mut s = base.as_os_str().to_owned();
    s.push(".");
    s.push(ext);
    PathBuf::from(s)
}

/// The temporary to write `path` through, after removing those of killed runs.
fn temp_for(path: &Path) -> Result<PathBuf> {
    let io = |source| {
        VideoError::Io(PathIoError::doing(path, "prepare the temporary file")(
            source,
        ))
    };
    crate::util::fs::remove_stale_temporaries(path).map_err(io)?;
    crate::util::fs::temp_path(path).map_err(io)
}

impl VideoWriter {
    /// A video at `path_without_ext` + `.mp4` when an `ffmpeg` executable is on PATH, else
    /// + `.gif`.
    pub fn create(path_without_ext: &Path, fps: u32) -> Result<Self> {
        match find_ffmpeg() {
            Some(ffmpeg) => Self::create_mp4(path_without_ext, fps, &ffmpeg),
            None => Self::create_with(path_without_ext, fps, Format::Gif),
        }
    }

    /// A video in the given format (MP4 needs `ffmpeg` on PATH).
    pub fn create_with(path_without_ext: &Path, fps: u32, format: Format) -> Result<Self> {
        match format {
            Format::Mp4 => {
                let ffmpeg = find_ffmpeg().ok_or_else(|| VideoError::NoFfmpeg {
                    path: with_ext(path_without_ext, "mp4"),
                })?;
                Self::create_mp4(path_without_ext, fps, &ffmpeg)
            }
            Format::Gif => {
                let (path, tmp) = Self::prepare(path_without_ext, "gif", fps)?;
                let file = File::create(&tmp)
                    .map_err(PathIoError::doing(&path, "create the video file"))?;
                let file = SharedFile(Arc::new(Mutex::new(BufWriter::new(file))));
                // GIF delays are in 1/100 s, and players slow anything under 2/100 s down.
                let cs = ((100.0 / fps as f64).round() as u32).max(2);
                let backend = Backend::Gif {
                    encoder: None,
                    file,
                    delay: Delay::from_numer_denom_ms(cs * 10, 1),
                };
                Ok(Self::start(path, tmp, fps, backend))
            }
        }
    }

    /// An MP4 video written by the given `ffmpeg` executable, started at the first frame.
    pub fn create_mp4(path_without_ext: &Path, fps: u32, ffmpeg: &Path) -> Result<Self> {
        let (path, tmp) = Self::prepare(path_without_ext, "mp4", fps)?;
        let backend = Backend::Mp4 {
            program: ffmpeg.to_path_buf(),
            process: None,
        };
        Ok(Self::start(path, tmp, fps, backend))
    }

    /// `(final path, temporary)` of a video with extension `ext`; refuses 0 fps.
    fn prepare(path_without_ext: &Path, ext: &str, fps: u32) -> Result<(PathBuf, PathBuf)> {
        let path = with_ext(path_without_ext, ext);
        if fps == 0 {
            return Err(VideoError::Fps { path });
        }
        let tmp = temp_for(&path)?;
        Ok((path, tmp))
    }

    /// A writer of no frames yet.
    fn start(path: PathBuf, tmp: PathBuf, fps: u32, backend: Backend) -> Self {
        VideoWriter {
            path,
            tmp,
            fps,
            size: None,
            frames: 0,
            backend,
            finished: false,
        }
    }

    /// The container being written.
    pub fn format(&self) -> Format {
        match self.backend {
            Backend::Gif { .. } => Format::Gif,
            Backend::Mp4 { .. } => Format::Mp4,
        }
    }

    /// Frames pushed so far.
    #[cfg(test)]
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Frame size, fixed by the first frame.
    #[cfg(test)]
    pub fn size(&self) -> Option<(u32, u32)> {
        self.size
    }

    fn io(&self, what: &'static str) -> impl FnOnce(std::io::Error) -> VideoError {
        let err = PathIoError::doing(&self.path, what);
        move |source| VideoError::Io(err(source))
    }

    fn ffmpeg_error(path: &Path, program: &Path, process: &mut Ffmpeg, what: &str) -> VideoError {
        let (status, stderr) = process.wait();
        let status = match status {
            Ok(s) => s.to_string(),
            Err(e) => format!("unknown status ({e})"),
        };
        let stderr = stderr.trim();
        VideoError::Ffmpeg {
            path: path.to_path_buf(),
            program: program.to_path_buf(),
            reason: if stderr.is_empty() {
                format!("{what}: {status}")
            } else {
                format!("{what}: {status}: {stderr}")
            },
        }
    }

    fn spawn_ffmpeg(&self, program: &Path, w: u32, h: u32) -> Result<Ffmpeg> {
        let mut child = Command::new(program)
            .args(["-hide_banner", "-loglevel", "error", "-y"])
            .args(["-f", "rawvideo", "-pix_fmt", "rgb24"])
            .arg("-s")
            .arg(format!("{w}x{h}"))
            .arg("-r")
            .arg(self.fps.to_string())
            .args(["-i", "-"])
            .args([
                "-vf",
                "pad=ceil(iw/2)*2:ceil(ih/2)*2",
                "-pix_fmt",
                "yuv420p",
            ])
            .args(["-f", "mp4"])
            .arg(&self.tmp)
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| VideoError::Ffmpeg {
                path: self.path.clone(),
                program: program.to_path_buf(),
                reason: format!("cannot be started: {e}"),
            })?;
        let stdin = child.stdin.take();
        let stderr = child.stderr.take().map(|mut s| {
            std::thread::spawn(move || {
                let mut buf = Vec::new();
                let _ = s.read_to_end(&mut buf);
                let cut = buf.len().saturating_sub(STDERR_TAIL);
                String::from_utf8_lossy(&buf[cut..]).into_owned()
            })
        });
        Ok(Ffmpeg {
            child,
            stdin,
            stderr,
        })
    }

    /// Appends one frame.
    pub fn push(&mut self, frame: &RgbImage) -> Result<()> {
        let (w, h) = match self.size {
            Some(s) => s,
            None => {
                let (w, h) = frame.dimensions();
                let bad = |reason| VideoError::FrameSize {
                    path: self.path.clone(),
                    w,
                    h,
                    reason,
                };
                if w == 0 || h == 0 {
                    return Err(bad("is empty"));
                }
                if self.format() == Format::Gif && (w > u16::MAX as u32 || h > u16::MAX as u32) {
                    return Err(bad("is too large for a GIF (at most 65535 pixels a side)"));
                }
                self.size = Some((w, h));
                (w, h)
            }
        };
        let frame = conform(frame, w, h);
        match &mut self.backend {
            Backend::Gif {
                encoder,
                file,
                delay,
            } => {
                if encoder.is_none() {
                    let mut enc = GifEncoder::new_with_speed(file.clone(), GIF_SPEED);
                    enc.set_repeat(Repeat::Infinite)
                        .map_err(|source| VideoError::Encode {
                            path: self.path.clone(),
                            source,
                        })?;
                    *encoder = Some(enc);
                }
                let rgba = RgbaImage::from_fn(w, h, |x, y| {
                    let p = frame.get_pixel(x, y).0;
                    Rgba([p[0], p[1], p[2], 255])
                });
                if let Some(enc) = encoder.as_mut() {
                    enc.encode_frame(image::Frame::from_parts(rgba, 0, 0, *delay))
                        .map_err(|source| VideoError::Encode {
                            path: self.path.clone(),
                            source,
                        })?;
                }
            }
            Backend::Mp4 { program, process } => {
                if process.is_none() {
                    let program = program.clone();
                    let p = self.spawn_ffmpeg(&program, w, h)?;
                    if let Backend::Mp4 { process, .. } = &mut self.backend {
                        *process = Some(p);
                    }
                }
                if let Backend::Mp4 {
                    program,
                    process: Some(p),
                } = &mut self.backend
                {
                    let written = match p.stdin.as_mut() {
                        Some(stdin) => stdin.write_all(frame.as_raw()),
                        None => Err(std::io::Error::other("stdin closed")),
                    };
                    if let Err(e) = written {
                        return Err(Self::ffmpeg_error(
                            &self.path,
                            program,
                            p,
                            &format!("stopped taking frames ({e})"),
                        ));
                    }
                }
            }
        }
        self.frames += 1;
        Ok(())
    }

    /// Completes the file and renames it into place; returns its path.
    pub fn finish(mut self) -> Result<PathBuf> {
        if self.frames == 0 {
            return Err(VideoError::NoFrames {
                path: self.path.clone(),
            });
        }
        match &mut self.backend {
            Backend::Gif { encoder, file, .. } => {
                // Dropping the encoder writes the GIF trailer into the shared file.
                drop(encoder.take());
                file.with(|w| {
                    w.flush()?;
                    w.get_ref().sync_all()
                })
                .map_err(self.io("write the video file"))?;
            }
            Backend::Mp4 { program, process } => {
                let Some(p) = process.as_mut() else {
                    return Err(VideoError::NoFrames {
                        path: self.path.clone(),
                    });
                };
                let (status, stderr) = p.wait();
                let ok = status.as_ref().is_ok_and(|s| s.success());
                if !ok {
                    let status = match status {
                        Ok(s) => s.to_string(),
                        Err(e) => format!("unknown status ({e})"),
                    };
                    let stderr = stderr.trim();
                    return Err(VideoError::Ffmpeg {
                        path: self.path.clone(),
                        program: program.clone(),
                        reason: if stderr.is_empty() {
                            format!("failed: {status}")
                        } else {
                            format!("failed: {status}: {stderr}")
                        },
                    });
                }
                *process = None;
                File::open(&self.tmp)
                    .and_then(|f| f.sync_all())
                    .map_err(self.io("read back the video ffmpeg wrote"))?;
            }
        }
        crate::util::fs::commit(&self.tmp, &self.path)
            .map_err(self.io("move the video into place"))?;
        self.finished = true;
        Ok(self.path.clone())
    }
}

impl Drop for VideoWriter {
    fn drop(&mut self) {
        if self.finished {
            return;
        }
        match &mut self.backend {
            Backend::Gif { encoder, .. } => drop(encoder.take()),
            Backend::Mp4 { process, .. } => {
                if let Some(mut p) = process.take() {
                    drop(p.stdin.take());
                    let _ = p.child.kill();
                    let _ = p.wait();
                }
            }
        }
        let _ = std::fs::remove_file(&self.tmp);
    }
}

/// `img` as a `w`×`h` frame: as is when it already has that size, else cropped / padded with
/// [`BACKGROUND`] at the right and bottom.
fn conform(img: &RgbImage, w: u32, h: u32) -> Cow<'_, RgbImage> {
    if img.dimensions() == (w, h) {
        return Cow::Borrowed(img);
    }
    let mut out = RgbImage::from_pixel(w, h, BACKGROUND);
    for y in 0..h.min(img.height()) {
        for x in 0..w.min(img.width()) {
            out.put_pixel(x, y, *img.get_pixel(x, y));
        }
    }
    Cow::Owned(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::viz::{gradient_color, title_bar_height};
    use image::AnimationDecoder;

    const GREY: Rgb<u8> = Rgb([90, 90, 90]);
    const K: usize = 4;

    fn view(w: u32, h: u32) -> RgbImage {
        RgbImage::from_pixel(w, h, GREY)
    }

    /// Trajectory for a view: k=0 at (u0, v0), the rest in the bottom-left, with some axes.
    fn traj(u0: f32, v0: f32) -> Vec<[f32; 9]> {
        (0..K)
            .map(|k| {
                let (u, v) = if k == 0 {
                    (u0, v0)
                } else {
                    (-0.8 + 0.1 * k as f32, 0.8)
                };
                [u, v, 0.5, 0.2, 0.0, 0.0, 0.2, -0.1, -0.1]
            })
            .collect()
    }

    fn names() -> Vec<String> {
        vec!["agentview".into(), "eye_in_hand".into()]
    }

    fn frame_with_overlay() -> VideoFrame {
        VideoFrame {
            views: vec![view(16, 16), view(16, 16)],
            overlay: Some(Overlay {
                trajectories: vec![traj(0.0, 0.0), traj(-0.5, 0.0)],
                // view 0: native pixel (12, 4); view 1: native pixel (2, 1) and one off-frame
                sample_points: vec![vec![[0.5, -0.5]], vec![[-0.7, -0.8], [1.5, 0.0]]],
            }),
        }
    }

    /// Row where the frames of the panels start in a frame rendered by `render_frame`.
    fn frame_top(caption: &str, width: u32, name: &str, img: &RgbImage, scale: u32) -> u32 {
        let t = traj(0.0, 0.0);
        let panel = Panel {
            image: img,
            title: name.to_string(),
            points: t.iter().map(|p| TrajPoint::valid(p[0], p[1])).collect(),
            axes: Some([[0.0; 2]; 3]),
        };
        let style = Style {
            scale,
            label_every: 0,
        };
        caption_bar(caption, width, scale).height() + title_bar_height(&panel, &style)
    }

    #[test]
    fn render_frame_draws_trajectories_and_samples_where_they_belong() {
        let scale = 4;
        let f = frame_with_overlay();
        let caption = "put the bowl on the plate\nstep 40  success 1/2";
        let out = render_frame(&f, &names(), caption, scale);
        let panel_w = 16 * scale;
        assert_eq!(out.width(), 2 * panel_w + GAP);
        let top = frame_top(caption, out.width(), "agentview", &f.views[0], scale);
        assert_eq!(out.height(), top + 16 * scale);

        // Sample of view 0 at native pixel (12, 4): a scale×scale magenta block.
        for dy in 0..scale {
            for dx in 0..scale {
                let (x, y) = (12 * scale + dx, top + 4 * scale + dy);
                assert_eq!(*out.get_pixel(x, y), SAMPLE_COLOR, "({x},{y})");
            }
        }
        // Sample of view 1 at native pixel (2, 1), shifted by the first panel and the gap.
        let x1 = panel_w + GAP;
        assert_eq!(
            *out.get_pixel(x1 + 2 * scale + 1, top + scale + 1),
            SAMPLE_COLOR
        );
        // Nothing else is magenta: 2 in-frame samples, the off-frame one is skipped.
        let magenta = out.pixels().filter(|p| **p == SAMPLE_COLOR).count() as u32;
        assert_eq!(magenta, 2 * scale * scale);

        // k = 0 discs: view 0 at the centre, view 1 at u = −0.5.
        let c0 = gradient_color(0, K);
        assert_eq!(*out.get_pixel(8 * scale, top + 8 * scale), c0);
        assert_eq!(*out.get_pixel(x1 + 4 * scale, top + 8 * scale), c0);
        // Away from every marker the frame is the upscaled view.
        assert_eq!(*out.get_pixel(14 * scale, top + 2 * scale), GREY);
        // The caption is written in the caption bar.
        let bar = caption_bar(caption, out.width(), scale);
        assert!(
            (0..bar.height()).any(|y| (0..out.width()).any(|x| *out.get_pixel(x, y) == TITLE_FG))
        );
    }

    #[test]
    fn render_frame_without_overlay_draws_no_markers() {
        let scale = 2;
        let f = VideoFrame {
            views: vec![view(16, 16)],
            overlay: None,
        };
        let out = render_frame(&f, &[], "caption", scale);
        assert_eq!(out.width(), 16 * scale);
        assert!(!out.pixels().any(|p| *p == SAMPLE_COLOR));
        // The frame area below the title bar is untouched grey in its centre.
        let bottom = out.height() - 16 * scale;
        assert_eq!(*out.get_pixel(16, bottom + 16), GREY);
        // No views at all still gives a (caption-only) frame.
        let empty = render_frame(&VideoFrame::default(), &[], "x", scale);
        assert!(empty.width() > 0 && empty.height() > 0);
    }

    #[test]
    fn wrap_keeps_words_and_splits_long_ones() {
        assert_eq!(wrap("ab cd ef", 5), ["ab cd", "ef"]);
        assert_eq!(wrap("abcdefgh", 3), ["abc", "def", "gh"]);
        assert_eq!(wrap("a\n\nb", 10), ["a", "", "b"]);
    }

    fn decode_gif(path: &Path) -> Vec<image::Frame> {
        let file = std::io::BufReader::new(File::open(path).unwrap());
        image::codecs::gif::GifDecoder::new(file)
            .unwrap()
            .into_frames()
            .collect_frames()
            .unwrap()
    }

    fn dir_names(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn gif_round_trip_keeps_frames_size_and_markers() {
        let dir = tempfile::tempdir().unwrap();
        let base = dir.path().join("task3.ep0");
        let mut w = VideoWriter::create_with(&base, 10, Format::Gif).unwrap();
        assert_eq!(w.format(), Format::Gif);
        let f = frame_with_overlay();
        let frames: Vec<RgbImage> = (0..3)
            .map(|i| render_frame(&f, &names(), &format!("task 3\nstep {}", 10 * i), 2))
            .collect();
        for fr in &frames {
            w.push(fr).unwrap();
        }
        assert_eq!(w.frames(), 3);
        let path = w.finish().unwrap();
        assert_eq!(path, dir.path().join("task3.ep0.gif"));
        assert_eq!(dir_names(dir.path()), ["task3.ep0.gif"]);

        let back = decode_gif(&path);
        assert_eq!(back.len(), 3);
        for (got, want) in back.iter().zip(&frames) {
            assert_eq!(got.buffer().dimensions(), want.dimensions());
            assert_eq!(got.delay().numer_denom_ms(), (100, 1));
            // Few colours: the GIF palette is exact, so the markers survive unchanged.
            let magenta = got
                .buffer()
                .pixels()
                .filter(|p| p.0 == [255, 0, 255, 255])
                .count();
            assert_eq!(magenta, 2 * 2 * 2, "sample markers");
            let c0 = gradient_color(0, K).0;
            assert!(got
                .buffer()
                .pixels()
                .any(|p| p.0 == [c0[0], c0[1], c0[2], 255]));
        }
        // The captions differ, so the frames do too.
        assert_ne!(back[0].buffer(), back[2].buffer());
    }

    #[test]
    fn frames_of_another_size_are_cropped_or_padded() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = VideoWriter::create_with(&dir.path().join("v"), 25, Format::Gif).unwrap();
        let red = Rgb([255, 0, 0]);
        w.push(&RgbImage::from_pixel(20, 10, red)).unwrap();
        w.push(&RgbImage::from_pixel(30, 5, red)).unwrap();
        w.push(&RgbImage::from_pixel(10, 12, red)).unwrap();
        assert_eq!(w.size(), Some((20, 10)));
        let back = decode_gif(&w.finish().unwrap());
        assert_eq!(back.len(), 3);
        let px = |i: usize, x: u32, y: u32| back[i].buffer().get_pixel(x, y).0;
        for f in &back {
            assert_eq!(f.buffer().dimensions(), (20, 10));
        }
        let bg = [BACKGROUND[0], BACKGROUND[1], BACKGROUND[2], 255];
        assert_eq!(px(1, 19, 4), [255, 0, 0, 255]);
        assert_eq!(px(1, 19, 5), bg); // padded below the 5-row frame
        assert_eq!(px(2, 9, 9), [255, 0, 0, 255]);
        assert_eq!(px(2, 10, 0), bg); // padded right of the 10-column frame
        assert_eq!(back[0].delay().numer_denom_ms(), (40, 1));
    }

    #[test]
    fn a_new_writer_removes_the_temporary_of_a_killed_run() {
        let dir = tempfile::tempdir().unwrap();
        // A pid above the kernel's pid_max: no such process.
        let stale = dir.path().join("k.gif.tmp-4194321");
        std::fs::write(&stale, b"GIF89a half").unwrap();
        let mut w = VideoWriter::create_with(&dir.path().join("k"), 10, Format::Gif).unwrap();
        if cfg!(target_os = "linux") {
            assert!(!stale.exists());
        }
        w.push(&view(4, 4)).unwrap();
        assert_eq!(w.finish().unwrap(), dir.path().join("k.gif"));
        assert_eq!(dir_names(dir.path()), ["k.gif"]);
    }

    #[test]
    fn unfinished_or_empty_videos_leave_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let w = VideoWriter::create_with(&dir.path().join("a"), 10, Format::Gif).unwrap();
        let err = w.finish().unwrap_err();
        assert!(matches!(err, VideoError::NoFrames { .. }), "{err:?}");
        assert!(err.to_string().contains("a.gif"), "{err}");

        let mut w = VideoWriter::create_with(&dir.path().join("b"), 10, Format::Gif).unwrap();
        w.push(&view(4, 4)).unwrap();
        assert_eq!(
            dir_names(dir.path()),
            [format!("b.gif.tmp-{}", std::process::id())]
        );
        drop(w);

        let mut w = VideoWriter::create_with(&dir.path().join("c"), 10, Format::Gif).unwrap();
        let err = w.push(&RgbImage::new(0, 3)).unwrap_err();
        assert!(matches!(err, VideoError::FrameSize { .. }), "{err:?}");
        drop(w);
        assert!(
            dir_names(dir.path()).is_empty(),
            "{:?}",
            dir_names(dir.path())
        );

        let err = VideoWriter::create_with(&dir.path().join("d"), 0, Format::Gif).unwrap_err();
        assert!(matches!(err, VideoError::Fps { .. }), "{err:?}");
        let missing = dir.path().join("no").join("such").join("e");
        let err = VideoWriter::create_with(&missing, 10, Format::Gif).unwrap_err();
        assert!(err.to_string().contains("e.gif"), "{err}");
    }

    /// Writes an executable script from a child shell, so this process never holds the file
    /// open for writing (which would make a concurrent exec fail with ETXTBSY).
    fn script(path: &Path, body: &str) {
        let ok = Command::new("sh")
            .arg("-c")
            .arg("printf '%s' \"$1\" > \"$0\" && chmod +x \"$0\"")
            .arg(path)
            .arg(format!("#!/bin/sh\n{body}\n"))
            .status()
            .unwrap()
            .success();
        assert!(ok);
    }

    #[test]
    fn mp4_path_pipes_raw_frames_to_the_program_and_checks_its_exit() {
        // A stand-in for ffmpeg that records its arguments and copies stdin to the output file
        // (its last argument): it checks our process handling, not ffmpeg.
        let bin = tempfile::tempdir().unwrap();
        let fake = bin.path().join("ffmpeg");
        script(
            &fake,
            "for a in \"$@\"; do out=\"$a\"; done\nprintf '%s\\n' \"$*\" > \"$out.args\"\ncat > \"$out\"",
        );
        let failing = bin.path().join("failing");
        script(&failing, "cat > \"$(for a in \"$@\"; do o=\"$a\"; done; echo \"$o\")\"\necho 'boom: bad filter' >&2\nexit 3");
        assert_eq!(
            find_in_path("ffmpeg", bin.path().as_os_str()),
            Some(fake.clone())
        );

        let dir = tempfile::tempdir().unwrap();
        let mut w = VideoWriter::create_mp4(&dir.path().join("ep"), 20, &fake).unwrap();
        assert_eq!(w.format(), Format::Mp4);
        let frames: Vec<RgbImage> = (0..3u8)
            .map(|i| RgbImage::from_fn(21, 11, |x, y| Rgb([i, x as u8, y as u8])))
            .collect();
        for f in &frames {
            w.push(f).unwrap();
        }
        let path = w.finish().unwrap();
        assert_eq!(path, dir.path().join("ep.mp4"));
        let raw = std::fs::read(&path).unwrap();
        let want: Vec<u8> = frames.iter().flat_map(|f| f.as_raw().clone()).collect();
        assert_eq!(raw, want);
        let args = std::fs::read_to_string(
            dir.path()
                .join(format!("ep.mp4.tmp-{}.args", std::process::id())),
        )
        .unwrap();
        for a in [
            "-f rawvideo -pix_fmt rgb24 -s 21x11 -r 20 -i -",
            "-pix_fmt yuv420p",
            "-f mp4",
        ] {
            assert!(args.contains(a), "{a:?} not in {args}");
        }
        assert!(args.contains("pad=ceil(iw/2)*2:ceil(ih/2)*2"), "{args}");

        // A failing program: the error carries its exit status and stderr, and its partial
        // output is removed.
        let dir = tempfile::tempdir().unwrap();
        let mut w = VideoWriter::create_mp4(&dir.path().join("ep"), 20, &failing).unwrap();
        let result = frames
            .iter()
            .try_for_each(|f| w.push(f))
            .and_then(|()| w.finish().map(|_| ()));
        let msg = result.unwrap_err().to_string();
        assert!(
            msg.contains("boom: bad filter") && msg.contains('3'),
            "{msg}"
        );
        assert!(
            dir_names(dir.path()).is_empty(),
            "{:?}",
            dir_names(dir.path())
        );

        // A program that cannot be started.
        let mut w =
            VideoWriter::create_mp4(&dir.path().join("x"), 20, &bin.path().join("nope")).unwrap();
        let err = w.push(&frames[0]).unwrap_err();
        assert!(err.to_string().contains("cannot be started"), "{err}");
    }

    #[test]
    fn find_in_path_wants_an_executable_file() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("ffmpeg"), "not executable").unwrap();
        std::fs::create_dir(dir.path().join("sub")).unwrap();
        std::fs::create_dir(dir.path().join("sub").join("ffmpeg")).unwrap();
        let path =
            std::env::join_paths([dir.path().to_path_buf(), dir.path().join("sub")]).unwrap();
        assert_eq!(find_in_path("ffmpeg", &path), None);
    }
}

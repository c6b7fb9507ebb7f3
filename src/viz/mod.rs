//! Label-preview rendering: draws trajectory label points onto camera frames
//! so that a person can check them (label previews now, eval videos later).
//!
//! Conventions:
//! * Frames are upright RGB ([`image::RgbImage`]).
//! * Points are normalised like `grid_sample(align_corners=False)`: pixel
//!   `x = (u+1)/2·W`, `y = (v+1)/2·H`, pixel `i` covers `[i, i+1)`, so
//!   `(−1,−1)` is the top-left corner of the frame and `(0,0)` its centre.
//! * Point `k` of `K` is coloured along a green (k=0) → yellow → red (k=K−1)
//!   hue gradient ([`gradient_color`]). Valid points are filled discs, invalid
//!   points grey crosses, the last point additionally gets a star. Points
//!   outside `[−1,1]²` are drawn as a triangle on the frame border pointing
//!   outward (towards where the point is). Consecutive points are joined by a
//!   polyline (dashed grey where a segment touches an invalid point).
//!   Points with non-finite coordinates are not drawn at all.
//! * Everything drawn over the frame has a dark outline so it reads on any
//!   background; drawing is clipped to the frame, never into the title bar.
//!
//! [`render_panel`] returns the frame upscaled (nearest neighbour) by
//! [`Style::scale`] with a title bar above it (title text plus a legend);
//! [`side_by_side`] joins several panels (e.g. camera views) horizontally;
//! [`save_png`] writes atomically.

// The bitmap font behind `draw_text` (crate-private: `sim::video` measures with it).
pub(crate) mod font;

use std::path::{Path, PathBuf};

use image::{Rgb, RgbImage};

/// One trajectory label point in normalised image coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajPoint {
    pub u: f32,
    pub v: f32,
    pub valid: bool,
}

impl TrajPoint {
    /// A valid point at `(u, v)`.
    pub fn valid(u: f32, v: f32) -> Self {
        Self { u, v, valid: true }
    }

    /// An invalid point at `(u, v)` (drawn as a grey cross).
    pub fn invalid(u: f32, v: f32) -> Self {
        Self { u, v, valid: false }
    }

    /// Whether the point lies inside the frame, i.e. in `[−1,1]²`.
    pub fn in_view(&self) -> bool {
        (-1.0..=1.0).contains(&self.u) && (-1.0..=1.0).contains(&self.v)
    }
}

/// One camera view to render: a frame, a title and its trajectory points
/// (index = k).
#[derive(Debug, Clone)]
pub struct Panel<'a> {
    pub image: &'a RgbImage,
    pub title: String,
    pub points: Vec<TrajPoint>,
    /// optional orientation offsets at k=0: (du,dv) of the projected x,y,z axis tips relative to the origin, normalised
    pub axes: Option<[[f32; 2]; 3]>,
}

/// Rendering parameters. Marker, line and text sizes follow from `scale`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Style {
    /// Nearest-neighbour upscale of the frame, e.g. 4 for 128 px frames
    /// (0 is treated as 1).
    pub scale: u32,
    /// Write k next to every n-th point; the first and last are always
    /// labelled (0 means only those two).
    pub label_every: usize,
}

impl Default for Style {
    fn default() -> Self {
        Self {
            scale: 4,
            label_every: 5,
        }
    }
}

/// Errors from writing pictures; each names the file concerned.
#[derive(Debug, thiserror::Error)]
pub enum VizError {
    #[error("cannot write PNG {}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot encode PNG {}: {source}", path.display())]
    Encode {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
}

impl VizError {
    /// The file the error is about (the final path, not its temporary).
    pub fn path(&self) -> &Path {
        match self {
            VizError::Io { path, .. } | VizError::Encode { path, .. } => path,
        }
    }
}

/// Outline colour drawn around markers, lines and text.
pub const OUTLINE: Rgb<u8> = Rgb([0, 0, 0]);
/// Colour of invalid points and of segments touching them.
pub const INVALID: Rgb<u8> = Rgb([175, 175, 175]);
/// Colour of the k labels.
pub const LABEL: Rgb<u8> = Rgb([255, 255, 255]);
/// Background of the title bar.
pub const TITLE_BG: Rgb<u8> = Rgb([30, 30, 30]);
/// Title text colour.
pub const TITLE_FG: Rgb<u8> = Rgb([255, 255, 255]);
/// Legend text colour.
pub const LEGEND_FG: Rgb<u8> = Rgb([200, 200, 200]);
/// Orientation axis colours: x, y, z.
pub const AXIS_COLORS: [Rgb<u8>; 3] = [Rgb([255, 45, 45]), Rgb([40, 230, 40]), Rgb([70, 140, 255])];

/// Colour of point `k` of `n`: hue from green (k=0) through yellow to red
/// (k=n−1). `n <= 1` gives green.
pub fn gradient_color(k: usize, n: usize) -> Rgb<u8> {
    let t = if n <= 1 {
        0.0
    } else {
        (k.min(n - 1) as f32) / ((n - 1) as f32)
    };
    gradient_at(t)
}

/// The gradient at `t ∈ [0,1]` (clamped): green → yellow → red.
fn gradient_at(t: f32) -> Rgb<u8> {
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    // Hue 120° (green) down to 0° (red) at full saturation and value.
    let h = 120.0 * (1.0 - t);
    if h >= 60.0 {
        let r = ((120.0 - h) / 60.0 * 255.0).round() as u8;
        Rgb([r, 255, 0])
    } else {
        let g = (h / 60.0 * 255.0).round() as u8;
        Rgb([255, g, 0])
    }
}

/// Width in pixels of `text` drawn by [`draw_text`] at `scale` (longest line).
pub fn text_width(text: &str, scale: u32) -> u32 {
    let scale = scale.max(1);
    let n = text
        .split('\n')
        .map(|l| l.chars().count())
        .max()
        .unwrap_or(0) as u32;
    if n == 0 {
        0
    } else {
        (n * font::ADVANCE - (font::ADVANCE - font::GLYPH_W)) * scale
    }
}

/// Height in pixels of `text` drawn by [`draw_text`] at `scale`.
pub fn text_height(text: &str, scale: u32) -> u32 {
    let lines = text.split('\n').count() as u32;
    ((lines - 1) * font::LINE_HEIGHT + font::GLYPH_H) * scale.max(1)
}

/// Draws `text` with the built-in 5×7 bitmap font, top-left at `(x, y)`,
/// each font pixel a `scale`×`scale` block (0 is treated as 1). `'\n'`
/// starts a new line. Anything outside the image is clipped.
pub fn draw_text(img: &mut RgbImage, x: i32, y: i32, text: &str, color: Rgb<u8>, scale: u32) {
    let clip = Rect::of(img);
    text_clipped(img, clip, x as i64, y as i64, text, color, scale);
}

/// Renders one panel: the frame upscaled by `style.scale` with the
/// trajectory drawn on it, below a title bar holding the title and a legend.
///
/// The output is `W·scale` wide and `title_bar + H·scale` high; the frame
/// starts at row [`title_bar_height`].
pub fn render_panel(panel: &Panel, style: &Style) -> RgbImage {
    let sz = Sizes::new(style.scale);
    let (w, h) = panel.image.dimensions();
    let fw = w.saturating_mul(sz.s);
    let fh = h.saturating_mul(sz.s);
    let bar = TitleBar::layout(panel, &sz, fw);

    let mut out = RgbImage::from_pixel(fw, bar.height + fh, TITLE_BG);
    // Nearest-neighbour upscale.
    for (x, y, px) in panel.image.enumerate_pixels() {
        for dy in 0..sz.s {
            for dx in 0..sz.s {
                out.put_pixel(x * sz.s + dx, bar.height + y * sz.s + dy, *px);
            }
        }
    }
    bar.draw(&mut out, &sz);

    let frame = Frame {
        clip: Rect {
            x0: 0,
            y0: bar.height as i64,
            x1: fw as i64,
            y1: (bar.height + fh) as i64,
        },
        w: fw as f64,
        h: fh as f64,
        oy: bar.height as f64,
    };
    draw_trajectory(&mut out, &frame, panel, style, &sz);
    out
}

/// Height of the title bar [`render_panel`] puts above the frame.
pub fn title_bar_height(panel: &Panel, style: &Style) -> u32 {
    let sz = Sizes::new(style.scale);
    TitleBar::layout(panel, &sz, panel.image.width().saturating_mul(sz.s)).height
}

/// Places panels left to right, top-aligned, `gap` pixels apart, on
/// `background`. The result is as high as the highest panel. No panels
/// give a 0×0 image.
pub fn side_by_side(panels: &[RgbImage], gap: u32, background: Rgb<u8>) -> RgbImage {
    if panels.is_empty() {
        return RgbImage::new(0, 0);
    }
    let width = panels.iter().map(|p| p.width()).sum::<u32>() + gap * (panels.len() as u32 - 1);
    let height = panels.iter().map(|p| p.height()).max().unwrap_or(0);
    let mut out = RgbImage::from_pixel(width, height, background);
    let mut x0 = 0;
    for p in panels {
        for (x, y, px) in p.enumerate_pixels() {
            out.put_pixel(x0 + x, y, *px);
        }
        x0 += p.width() + gap;
    }
    out
}

/// Writes `img` as PNG to `path` atomically (`crate::util::fs::write_with`): `path` never
/// holds a partial file, and on failure no temporary is left. Errors name `path`.
pub fn save_png(img: &RgbImage, path: &Path) -> Result<(), VizError> {
    use image::ImageEncoder;

    crate::util::fs::write_with(
        path,
        |writer| {
            image::codecs::png::PngEncoder::new(writer)
                .write_image(
                    img.as_raw(),
                    img.width(),
                    img.height(),
                    image::ExtendedColorType::Rgb8,
                )
                .map_err(|source| VizError::Encode {
                    path: path.to_path_buf(),
                    source,
                })
        },
        |source| VizError::Io {
            path: path.to_path_buf(),
            source,
        },
    )
}

// ---------------------------------------------------------------------------
// Sizes and layout
// ---------------------------------------------------------------------------

/// Pixel sizes derived from the upscale factor.
#[derive(Debug, Clone, Copy)]
struct Sizes {
    /// Frame upscale.
    s: u32,
    /// Text scale.
    ts: u32,
    /// Disc radius.
    r: f64,
    /// Polyline / axis / cross stroke width.
    lw: f64,
    /// Outline width.
    ow: f64,
    /// Outer radius of the end-point star.
    star_r: f64,
    /// Half size of the invalid cross.
    cross_h: f64,
    /// Length and half base width of the out-of-view arrow.
    arrow_len: f64,
    arrow_hw: f64,
}

impl Sizes {
    fn new(scale: u32) -> Self {
        let s = scale.max(1);
        let sf = s as f64;
        let r = (0.9 * sf + 1.0).max(2.0);
        Sizes {
            s,
            ts: (s / 2).max(1),
            r,
            lw: (sf / 2.0).max(1.0),
            ow: (sf / 4.0).round().max(1.0),
            star_r: 2.1 * r,
            cross_h: r,
            arrow_len: 2.8 * r,
            arrow_hw: 1.5 * r,
        }
    }

    fn text_h(&self) -> u32 {
        font::GLYPH_H * self.ts
    }
}

/// One element of a legend entry.
enum LegendEl {
    Text(String, Rgb<u8>),
    Gradient,
    Disc,
    Cross,
    Star,
    Arrow,
}

struct TitleBar {
    height: u32,
    title_lines: Vec<String>,
    /// (x, y, element) with y the top of its row.
    legend: Vec<(i64, i64, LegendEl)>,
    row_h: u32,
}

impl TitleBar {
    fn layout(panel: &Panel, sz: &Sizes, width: u32) -> TitleBar {
        let ts = sz.ts;
        let pad = 3 * ts;
        let th = sz.text_h();
        let gap = 3 * ts;
        let max_chars = ((width.saturating_sub(2 * pad) + (font::ADVANCE - font::GLYPH_W) * ts)
            / (font::ADVANCE * ts))
            .max(1) as usize;
        let title_lines = wrap(&panel.title, max_chars);

        let n = panel.points.len();
        let mut entries: Vec<Vec<LegendEl>> = Vec::new();
        if n > 0 {
            entries.push(vec![
                LegendEl::Text("k=0".into(), LEGEND_FG),
                LegendEl::Gradient,
                LegendEl::Text(format!("{}", n - 1), LEGEND_FG),
            ]);
        } else {
            entries.push(vec![LegendEl::Text("no points".into(), LEGEND_FG)]);
        }
        entries.push(vec![
            LegendEl::Disc,
            LegendEl::Text("valid".into(), LEGEND_FG),
        ]);
        entries.push(vec![
            LegendEl::Cross,
            LegendEl::Text("invalid".into(), LEGEND_FG),
        ]);
        entries.push(vec![
            LegendEl::Star,
            LegendEl::Text("end".into(), LEGEND_FG),
        ]);
        entries.push(vec![
            LegendEl::Arrow,
            LegendEl::Text("off-view".into(), LEGEND_FG),
        ]);
        if panel.axes.is_some() {
            entries.push(vec![
                LegendEl::Text("axes".into(), LEGEND_FG),
                LegendEl::Text(" X".into(), AXIS_COLORS[0]),
                LegendEl::Text(" Y".into(), AXIS_COLORS[1]),
                LegendEl::Text(" Z".into(), AXIS_COLORS[2]),
            ]);
        }

        let icon = ((sz.star_r + sz.ow) * 2.0).ceil() as u32;
        let row_h = th.max(icon);
        let el_gap = 2 * ts;
        let entry_gap = 4 * font::ADVANCE * ts / 2;
        let el_width = |el: &LegendEl| -> u32 {
            match el {
                LegendEl::Text(t, _) => text_width(t, ts),
                LegendEl::Gradient => 16 * ts,
                LegendEl::Disc => (2.0 * (sz.r + sz.ow)).ceil() as u32,
                LegendEl::Cross => (2.0 * sz.cross_h + sz.lw + 2.0 * sz.ow).ceil() as u32,
                LegendEl::Star => icon,
                LegendEl::Arrow => (sz.arrow_len + 2.0 * sz.ow).ceil() as u32,
            }
        };

        let mut y = pad + title_lines.len() as u32 * (th + gap);
        let mut x = pad;
        let mut legend = Vec::new();
        let mut rows = 1;
        for entry in entries {
            let ew: u32 = entry.iter().map(el_width).sum::<u32>()
                + el_gap * (entry.len() as u32).saturating_sub(1);
            if x > pad && x + ew + pad > width {
                x = pad;
                y += row_h + gap;
                rows += 1;
            }
            for el in entry {
                let w = el_width(&el);
                legend.push((x as i64, y as i64, el));
                x += w + el_gap;
            }
            x += entry_gap - el_gap;
        }
        let height = pad + title_lines.len() as u32 * (th + gap) + rows * (row_h + gap) - gap + pad;
        TitleBar {
            height,
            title_lines,
            legend,
            row_h,
        }
    }

    fn draw(&self, img: &mut RgbImage, sz: &Sizes) {
        let clip = Rect {
            x0: 0,
            y0: 0,
            x1: img.width() as i64,
            y1: self.height as i64,
        };
        let ts = sz.ts;
        let pad = (3 * ts) as i64;
        let th = sz.text_h() as i64;
        for (i, line) in self.title_lines.iter().enumerate() {
            let y = pad + i as i64 * (th + 3 * ts as i64);
            text_clipped(img, clip, pad, y, line, TITLE_FG, ts);
        }
        let row_h = self.row_h as i64;
        for (x, y, el) in &self.legend {
            let cy = *y as f64 + row_h as f64 / 2.0;
            let ty = y + (row_h - th) / 2;
            match el {
                LegendEl::Text(t, c) => text_clipped(img, clip, *x, ty, t, *c, ts),
                LegendEl::Gradient => {
                    let w = 16 * ts as i64;
                    fill_rect(img, clip, *x - 1, ty - 1, w + 2, th + 2, OUTLINE);
                    for i in 0..w {
                        let c = gradient_at(i as f32 / (w - 1).max(1) as f32);
                        fill_rect(img, clip, *x + i, ty, 1, th, c);
                    }
                }
                LegendEl::Disc => {
                    let cx = *x as f64 + sz.r + sz.ow;
                    disc_marker(img, clip, (cx, cy), gradient_at(0.0), sz);
                }
                LegendEl::Cross => {
                    let cx = *x as f64 + sz.cross_h + sz.lw / 2.0 + sz.ow;
                    cross_marker(img, clip, (cx, cy), sz);
                }
                LegendEl::Star => {
                    let cx = *x as f64 + sz.star_r + sz.ow;
                    star_marker(img, clip, (cx, cy), gradient_at(1.0), sz);
                    disc_marker(img, clip, (cx, cy), gradient_at(1.0), sz);
                }
                LegendEl::Arrow => {
                    let tip = (*x as f64 + sz.arrow_len + sz.ow, cy);
                    arrow_marker(img, clip, tip, (1.0, 0.0), gradient_at(0.5), sz);
                }
            }
        }
    }
}

/// Greedy word wrap to at most `max_chars` characters per line; words longer
/// than a line are split.
fn wrap(text: &str, max_chars: usize) -> Vec<String> {
    let mut lines = Vec::new();
    for para in text.split('\n') {
        let mut line = String::new();
        let mut len = 0usize;
        for word in para.split_whitespace() {
            let mut word: Vec<char> = word.chars().collect();
            if len > 0 && len + 1 + word.len() <= max_chars {
                line.push(' ');
                line.extend(word.iter());
                len += 1 + word.len();
                continue;
            }
            if len > 0 {
                lines.push(std::mem::take(&mut line));
            }
            while word.len() > max_chars {
                let rest = word.split_off(max_chars);
                lines.push(word.into_iter().collect());
                word = rest;
            }
            len = word.len();
            line = word.into_iter().collect();
        }
        if len > 0 {
            lines.push(line);
        }
    }
    lines
}

// ---------------------------------------------------------------------------
// Trajectory drawing
// ---------------------------------------------------------------------------

/// Where the frame sits in the output image.
struct Frame {
    clip: Rect,
    /// Frame size in output pixels.
    w: f64,
    h: f64,
    /// Row of the frame's top edge.
    oy: f64,
}

impl Frame {
    /// Output pixel position of a normalised point (may be off-frame).
    fn to_px(&self, u: f32, v: f32) -> (f64, f64) {
        (
            (u as f64 + 1.0) / 2.0 * self.w,
            self.oy + (v as f64 + 1.0) / 2.0 * self.h,
        )
    }
}

fn finite(p: &TrajPoint) -> bool {
    p.u.is_finite() && p.v.is_finite()
}

fn draw_trajectory(img: &mut RgbImage, fr: &Frame, panel: &Panel, style: &Style, sz: &Sizes) {
    let pts = &panel.points;
    if pts.is_empty() || fr.clip.is_empty() {
        return;
    }
    let pos: Vec<(f64, f64)> = pts.iter().map(|p| fr.to_px(p.u, p.v)).collect();
    draw_polyline(img, fr.clip, pts, &pos, sz);
    let axis_labels = match (panel.axes, finite(&pts[0])) {
        (Some(axes), true) => draw_axes(img, fr, pos[0], &axes, sz),
        _ => Vec::new(),
    };
    let label_at = draw_markers(img, fr, pts, &pos, style, sz);
    // Labels on top of everything.
    for (k, anchor) in label_at {
        let text = k.to_string();
        let (x, y) = label_origin(fr.clip, &anchor, &text, sz);
        text_outlined(img, fr.clip, x, y, &text, LABEL, sz);
    }
    for ((x, y), name, color) in axis_labels {
        text_outlined(
            img,
            fr.clip,
            x.round() as i64,
            y.round() as i64,
            name,
            color,
            sz,
        );
    }
}

/// The polyline through the points: outlines first, then colours, so crossings stay readable;
/// segments touching an invalid point dashed.
fn draw_polyline(
    img: &mut RgbImage,
    clip: Rect,
    pts: &[TrajPoint],
    pos: &[(f64, f64)],
    sz: &Sizes,
) {
    let n = pts.len();
    let dash = Dash {
        period: 4.0 * sz.lw + 4.0,
        on: 2.0 * sz.lw + 2.0,
    };
    for pass in 0..2 {
        for k in 1..n {
            if !finite(&pts[k - 1]) || !finite(&pts[k]) {
                continue;
            }
            let both_valid = pts[k - 1].valid && pts[k].valid;
            let (color, width, pad) = if pass == 0 {
                (OUTLINE, sz.lw + 2.0 * sz.ow, sz.ow)
            } else if both_valid {
                let t = (k as f32 - 0.5) / (n - 1) as f32;
                (gradient_at(t), sz.lw, 0.0)
            } else {
                (INVALID, sz.lw, 0.0)
            };
            let dash = (!both_valid).then_some((dash, pad));
            thick_line(img, clip, pos[k - 1], pos[k], width, color, dash);
        }
    }
}

/// The orientation axes from the k=0 point at `o`: the letters to draw at their tips (top-left
/// corner, text, colour), drawn last.
fn draw_axes(
    img: &mut RgbImage,
    fr: &Frame,
    o: (f64, f64),
    axes: &[[f32; 2]; 3],
    sz: &Sizes,
) -> Vec<((f64, f64), &'static str, Rgb<u8>)> {
    let clip = fr.clip;
    let axis_w = sz.lw * 1.5;
    let tips: Vec<Option<(f64, f64)>> = axes
        .iter()
        .map(|a| {
            let (du, dv) = (a[0] as f64, a[1] as f64);
            (du.is_finite() && dv.is_finite())
                .then(|| (o.0 + du / 2.0 * fr.w, o.1 + dv / 2.0 * fr.h))
        })
        .collect();
    for tip in tips.iter().flatten() {
        thick_line(img, clip, o, *tip, axis_w + 2.0 * sz.ow, OUTLINE, None);
    }
    let mut labels = Vec::new();
    for ((tip, color), name) in tips.iter().zip(AXIS_COLORS).zip(["X", "Y", "Z"]) {
        let Some(tip) = tip else { continue };
        thick_line(img, clip, o, *tip, axis_w, color, None);
        // Letter just beyond the tip, along the axis direction.
        let (dx, dy) = (tip.0 - o.0, tip.1 - o.1);
        let l = (dx * dx + dy * dy).sqrt();
        let (ux, uy) = if l > 1e-9 {
            (dx / l, dy / l)
        } else {
            (0.0, -1.0)
        };
        let th = sz.text_h() as f64;
        let tw = text_width(name, sz.ts) as f64;
        let d = 2.0 + sz.ow + th / 2.0;
        let c = (tip.0 + ux * d, tip.1 + uy * d);
        labels.push(((c.0 - tw / 2.0, c.1 - th / 2.0), name, color));
    }
    labels
}

/// The point markers (the end star underneath, off-view points as arrows on the border): where
/// the index labels go.
fn draw_markers(
    img: &mut RgbImage,
    fr: &Frame,
    pts: &[TrajPoint],
    pos: &[(f64, f64)],
    style: &Style,
    sz: &Sizes,
) -> Vec<(usize, LabelAnchor)> {
    let (clip, n) = (fr.clip, pts.len());
    let last = n - 1;
    let mut label_at = Vec::new();
    let wants_label =
        |k: usize| k == 0 || k == last || (style.label_every > 0 && k % style.label_every == 0);
    if finite(&pts[last]) && pts[last].in_view() {
        let c = if pts[last].valid {
            gradient_color(last, n)
        } else {
            INVALID
        };
        star_marker(img, clip, pos[last], c, sz);
    }
    for (k, p) in pts.iter().enumerate() {
        if !finite(p) {
            continue;
        }
        let color = if p.valid {
            gradient_color(k, n)
        } else {
            INVALID
        };
        let anchor = if p.in_view() {
            if p.valid {
                disc_marker(img, clip, pos[k], color, sz);
            } else {
                cross_marker(img, clip, pos[k], sz);
            }
            let radius = if k == last { sz.star_r } else { sz.r };
            LabelAnchor::Beside {
                center: pos[k],
                radius: radius + sz.ow,
            }
        } else {
            let (tip, dir) = border_arrow(fr, pos[k], sz);
            arrow_marker(img, clip, tip, dir, color, sz);
            LabelAnchor::Inward { tip, dir }
        };
        if wants_label(k) {
            label_at.push((k, anchor));
        }
    }
    label_at
}

/// Top-left pixel of `text` at `anchor`: beside the marker (left of it near the right edge) or
/// behind an arrow's base, kept inside the frame.
fn label_origin(clip: Rect, anchor: &LabelAnchor, text: &str, sz: &Sizes) -> (i64, i64) {
    let tw = text_width(text, sz.ts) as f64;
    let th = sz.text_h() as f64;
    let space = 1.0 + sz.ow;
    let (x, y) = match *anchor {
        LabelAnchor::Beside { center, radius } => {
            let mut x = center.0 + radius + space;
            if x + tw + sz.ow > clip.x1 as f64 {
                x = center.0 - radius - space - tw;
            }
            (x, center.1 - th / 2.0)
        }
        LabelAnchor::Inward { tip, dir } => {
            // Centre of the label box just behind the arrow's base.
            let half = (tw.abs() * dir.0.abs() + th * dir.1.abs()) / 2.0;
            let d = sz.arrow_len + space + half;
            (tip.0 - dir.0 * d - tw / 2.0, tip.1 - dir.1 * d - th / 2.0)
        }
    };
    let (x0, y0) = (clip.x0 as f64 + sz.ow, clip.y0 as f64 + sz.ow);
    let (x1, y1) = (clip.x1 as f64 - sz.ow - tw, clip.y1 as f64 - sz.ow - th);
    (
        x.min(x1).max(x0).round() as i64,
        y.min(y1).max(y0).round() as i64,
    )
}

enum LabelAnchor {
    Beside { center: (f64, f64), radius: f64 },
    Inward { tip: (f64, f64), dir: (f64, f64) },
}

/// For an off-view point at output position `p`: the arrow tip on the frame
/// border (inset so the outline stays visible) and the outward unit
/// direction from the border towards the point.
fn border_arrow(fr: &Frame, p: (f64, f64), sz: &Sizes) -> ((f64, f64), (f64, f64)) {
    let (x0, y0, x1, y1) = (0.0, fr.oy, fr.w, fr.oy + fr.h);
    let bx = p.0.clamp(x0, x1);
    let by = p.1.clamp(y0, y1);
    let (dx, dy) = (p.0 - bx, p.1 - by);
    let len = (dx * dx + dy * dy).sqrt();
    let dir = if len > 0.0 && len.is_finite() {
        (dx / len, dy / len)
    } else {
        // Infinite or degenerate: fall back to the sign of the offset.
        let sx = if p.0 > x1 {
            1.0
        } else if p.0 < x0 {
            -1.0
        } else {
            0.0
        };
        let sy = if p.1 > y1 {
            1.0
        } else if p.1 < y0 {
            -1.0
        } else {
            0.0
        };
        let l = f64::sqrt(sx * sx + sy * sy).max(1.0);
        (sx / l, sy / l)
    };
    let inset = sz.ow + 0.5;
    let tip = (
        bx.clamp(x0 + inset, (x1 - inset).max(x0 + inset)),
        by.clamp(y0 + inset, (y1 - inset).max(y0 + inset)),
    );
    (tip, dir)
}

// ---------------------------------------------------------------------------
// Markers
// ---------------------------------------------------------------------------

fn disc_marker(img: &mut RgbImage, clip: Rect, c: (f64, f64), color: Rgb<u8>, sz: &Sizes) {
    fill_disc(img, clip, c, sz.r + sz.ow, OUTLINE);
    fill_disc(img, clip, c, sz.r, color);
}

fn cross_marker(img: &mut RgbImage, clip: Rect, c: (f64, f64), sz: &Sizes) {
    let h = sz.cross_h;
    let a = [
        ((c.0 - h, c.1 - h), (c.0 + h, c.1 + h)),
        ((c.0 - h, c.1 + h), (c.0 + h, c.1 - h)),
    ];
    for (p, q) in a {
        thick_line(img, clip, p, q, sz.lw + 1.0 + 2.0 * sz.ow, OUTLINE, None);
    }
    for (p, q) in a {
        thick_line(img, clip, p, q, sz.lw + 1.0, INVALID, None);
    }
}

fn star_marker(img: &mut RgbImage, clip: Rect, c: (f64, f64), color: Rgb<u8>, sz: &Sizes) {
    let outer = sz.star_r;
    let inner = outer * 0.45;
    let pts: Vec<(f64, f64)> = (0..10)
        .map(|i| {
            let a = -std::f64::consts::FRAC_PI_2 + i as f64 * std::f64::consts::PI / 5.0;
            let r = if i % 2 == 0 { outer } else { inner };
            (c.0 + r * a.cos(), c.1 + r * a.sin())
        })
        .collect();
    fill_polygon(img, clip, &pts, color, Some((OUTLINE, sz.ow)));
}

/// A triangle whose tip is at `tip`, pointing along the unit vector `dir`.
fn arrow_marker(
    img: &mut RgbImage,
    clip: Rect,
    tip: (f64, f64),
    dir: (f64, f64),
    color: Rgb<u8>,
    sz: &Sizes,
) {
    let base = (tip.0 - dir.0 * sz.arrow_len, tip.1 - dir.1 * sz.arrow_len);
    let perp = (-dir.1 * sz.arrow_hw, dir.0 * sz.arrow_hw);
    let pts = [
        tip,
        (base.0 + perp.0, base.1 + perp.1),
        (base.0 - perp.0, base.1 - perp.1),
    ];
    fill_polygon(img, clip, &pts, color, Some((OUTLINE, sz.ow)));
}

fn text_outlined(
    img: &mut RgbImage,
    clip: Rect,
    x: i64,
    y: i64,
    text: &str,
    color: Rgb<u8>,
    sz: &Sizes,
) {
    let o = sz.ow.round().max(1.0) as i64;
    for dy in -o..=o {
        for dx in -o..=o {
            if dx != 0 || dy != 0 {
                text_clipped(img, clip, x + dx, y + dy, text, OUTLINE, sz.ts);
            }
        }
    }
    text_clipped(img, clip, x, y, text, color, sz.ts);
}

// ---------------------------------------------------------------------------
// Raster primitives (all clipped to a rectangle)
// ---------------------------------------------------------------------------

/// Half-open pixel rectangle `[x0,x1) × [y0,y1)`; also the raster primitive of the training
/// curves (`crate::train::plot`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Rect {
    pub(crate) x0: i64,
    pub(crate) y0: i64,
    pub(crate) x1: i64,
    pub(crate) y1: i64,
}

impl Rect {
    pub(crate) fn new(x0: i32, y0: i32, x1: i32, y1: i32) -> Self {
        Self::new_i64(x0.into(), y0.into(), x1.into(), y1.into())
    }

    pub(crate) fn new_i64(x0: i64, y0: i64, x1: i64, y1: i64) -> Self {
        Self { x0, y0, x1, y1 }
    }

    /// The one-pixel-high row `[x0, x1) × {y}`.
    pub(crate) fn hline(x0: i64, x1: i64, y: i64) -> Self {
        Self::new_i64(x0, y, x1, y + 1)
    }

    /// The one-pixel-wide column `{x} × [y0, y1)`.
    pub(crate) fn vline(x: i64, y0: i64, y1: i64) -> Self {
        Self::new_i64(x, y0, x + 1, y1)
    }

    /// Shrunk by `d` on every side (grown for negative `d`).
    pub(crate) fn inset(self, d: i64) -> Self {
        Self::new_i64(self.x0 + d, self.y0 + d, self.x1 - d, self.y1 - d)
    }

    /// The intersection with `r`.
    pub(crate) fn clip(self, r: Rect) -> Self {
        Self::new_i64(
            r.x0.max(self.x0),
            r.y0.max(self.y0),
            r.x1.min(self.x1),
            r.y1.min(self.y1),
        )
    }

    pub(crate) fn contains(&self, x: i64, y: i64) -> bool {
        x >= self.x0 && x < self.x1 && y >= self.y0 && y < self.y1
    }

    /// The whole of `img`.
    pub(crate) fn of(img: &RgbImage) -> Rect {
        Rect {
            x0: 0,
            y0: 0,
            x1: img.width() as i64,
            y1: img.height() as i64,
        }
    }

    fn is_empty(&self) -> bool {
        self.x0 >= self.x1 || self.y0 >= self.y1
    }

    /// Pixel index range covering `[lo, hi]` in x, clipped (`f64 as i64`
    /// saturates, so huge values are safe).
    fn xs(&self, lo: f64, hi: f64) -> std::ops::Range<i64> {
        (lo.floor() as i64).max(self.x0)..((hi.ceil() as i64).saturating_add(1)).min(self.x1)
    }

    fn ys(&self, lo: f64, hi: f64) -> std::ops::Range<i64> {
        (lo.floor() as i64).max(self.y0)..((hi.ceil() as i64).saturating_add(1)).min(self.y1)
    }
}

fn fill_rect(img: &mut RgbImage, clip: Rect, x: i64, y: i64, w: i64, h: i64, c: Rgb<u8>) {
    let xs = x.max(clip.x0)..x.saturating_add(w).min(clip.x1);
    for yy in y.max(clip.y0)..y.saturating_add(h).min(clip.y1) {
        for xx in xs.clone() {
            img.put_pixel(xx as u32, yy as u32, c);
        }
    }
}

fn text_clipped(
    img: &mut RgbImage,
    clip: Rect,
    x: i64,
    y: i64,
    text: &str,
    c: Rgb<u8>,
    scale: u32,
) {
    let s = scale.max(1) as i64;
    for (line_no, line) in text.split('\n').enumerate() {
        let gy = y.saturating_add(line_no as i64 * font::LINE_HEIGHT as i64 * s);
        if gy >= clip.y1 {
            break;
        }
        for (i, ch) in line.chars().enumerate() {
            let gx = x.saturating_add(i as i64 * font::ADVANCE as i64 * s);
            if gx >= clip.x1 {
                break;
            }
            if gx.saturating_add(font::GLYPH_W as i64 * s) <= clip.x0
                || gy.saturating_add((font::GLYPH_H + font::DESCENT) as i64 * s) <= clip.y0
            {
                continue;
            }
            let g = font::glyph(ch);
            for (row, bits) in g.iter().enumerate() {
                for col in 0..font::GLYPH_W {
                    if bits & (1 << (font::GLYPH_W - 1 - col)) != 0 {
                        fill_rect(img, clip, gx + col as i64 * s, gy + row as i64 * s, s, s, c);
                    }
                }
            }
        }
    }
}

/// Pixels whose centre lies within `r` of `c`.
fn fill_disc(img: &mut RgbImage, clip: Rect, c: (f64, f64), r: f64, color: Rgb<u8>) {
    if !(c.0.is_finite() && c.1.is_finite() && r.is_finite()) {
        return;
    }
    for y in clip.ys(c.1 - r, c.1 + r) {
        let dy = y as f64 + 0.5 - c.1;
        for x in clip.xs(c.0 - r, c.0 + r) {
            let dx = x as f64 + 0.5 - c.0;
            if dx * dx + dy * dy <= r * r {
                img.put_pixel(x as u32, y as u32, color);
            }
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct Dash {
    period: f64,
    on: f64,
}

/// Clips segment `a→b` to `[x0,x1]×[y0,y1]` (Liang–Barsky). Returns the
/// parameter range `(t0, t1)` of the visible part.
fn clip_segment(
    a: (f64, f64),
    b: (f64, f64),
    x0: f64,
    y0: f64,
    x1: f64,
    y1: f64,
) -> Option<(f64, f64)> {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let mut t0 = 0.0f64;
    let mut t1 = 1.0f64;
    for (p, q) in [
        (-dx, a.0 - x0),
        (dx, x1 - a.0),
        (-dy, a.1 - y0),
        (dy, y1 - a.1),
    ] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let t = q / p;
            if p < 0.0 {
                t0 = t0.max(t);
            } else {
                t1 = t1.min(t);
            }
        }
    }
    (t0 <= t1).then_some((t0, t1))
}

/// Pixels whose centre lies within `width/2` of segment `a→b` (round caps).
/// With `dash = Some((pattern, pad))` only the pixels whose position along
/// the segment falls into an "on" stretch (extended by `pad` at both ends)
/// are drawn.
fn thick_line(
    img: &mut RgbImage,
    clip: Rect,
    a: (f64, f64),
    b: (f64, f64),
    width: f64,
    color: Rgb<u8>,
    dash: Option<(Dash, f64)>,
) {
    if clip.is_empty() || ![a.0, a.1, b.0, b.1, width].iter().all(|v| v.is_finite()) {
        return;
    }
    let hw = width / 2.0;
    let m = width + 1.0;
    let Some((t0, t1)) = clip_segment(
        a,
        b,
        clip.x0 as f64 - m,
        clip.y0 as f64 - m,
        clip.x1 as f64 + m,
        clip.y1 as f64 + m,
    ) else {
        return;
    };
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let p = (a.0 + t0 * dx, a.1 + t0 * dy);
    let q = (a.0 + t1 * dx, a.1 + t1 * dy);
    let len2 = dx * dx + dy * dy;
    let len = len2.sqrt();
    for y in clip.ys(p.1.min(q.1) - hw, p.1.max(q.1) + hw) {
        let cy = y as f64 + 0.5;
        for x in clip.xs(p.0.min(q.0) - hw, p.0.max(q.0) + hw) {
            let cx = x as f64 + 0.5;
            // Parameter of the closest point on the full segment.
            let t = if len2 > 0.0 {
                (((cx - a.0) * dx + (cy - a.1) * dy) / len2).clamp(t0, t1)
            } else {
                0.0
            };
            let (nx, ny) = (a.0 + t * dx - cx, a.1 + t * dy - cy);
            if nx * nx + ny * ny > hw * hw {
                continue;
            }
            if let Some((d, pad)) = dash {
                let s = (t * len + pad).rem_euclid(d.period);
                if s > d.on + 2.0 * pad {
                    continue;
                }
            }
            img.put_pixel(x as u32, y as u32, color);
        }
    }
}

/// Fills the polygon (even–odd rule on pixel centres); with
/// `outline = Some((colour, w))` pixels outside but within `w` of an edge get
/// the outline colour.
fn fill_polygon(
    img: &mut RgbImage,
    clip: Rect,
    pts: &[(f64, f64)],
    color: Rgb<u8>,
    outline: Option<(Rgb<u8>, f64)>,
) {
    if pts.len() < 3 || !pts.iter().all(|p| p.0.is_finite() && p.1.is_finite()) {
        return;
    }
    let ow = outline.map_or(0.0, |o| o.1);
    let (mut lx, mut ly, mut hx, mut hy) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
    for p in pts {
        lx = lx.min(p.0);
        ly = ly.min(p.1);
        hx = hx.max(p.0);
        hy = hy.max(p.1);
    }
    let edges: Vec<((f64, f64), (f64, f64))> = (0..pts.len())
        .map(|i| (pts[i], pts[(i + 1) % pts.len()]))
        .collect();
    for y in clip.ys(ly - ow, hy + ow) {
        let cy = y as f64 + 0.5;
        for x in clip.xs(lx - ow, hx + ow) {
            let cx = x as f64 + 0.5;
            let mut inside = false;
            for (p, q) in &edges {
                if (p.1 > cy) != (q.1 > cy) && cx < p.0 + (cy - p.1) / (q.1 - p.1) * (q.0 - p.0) {
                    inside = !inside;
                }
            }
            if inside {
                img.put_pixel(x as u32, y as u32, color);
            } else if let Some((oc, w)) = outline {
                let near = edges
                    .iter()
                    .any(|(p, q)| seg_dist2((cx, cy), *p, *q) <= w * w);
                if near {
                    img.put_pixel(x as u32, y as u32, oc);
                }
            }
        }
    }
}

fn seg_dist2(c: (f64, f64), a: (f64, f64), b: (f64, f64)) -> f64 {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let len2 = dx * dx + dy * dy;
    let t = if len2 > 0.0 {
        (((c.0 - a.0) * dx + (c.1 - a.1) * dy) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let (nx, ny) = (a.0 + t * dx - c.0, a.1 + t * dy - c.1);
    nx * nx + ny * ny
}

#[cfg(test)]
mod tests {
    use super::*;

    const BG: Rgb<u8> = Rgb([0, 0, 200]);

    fn frame() -> RgbImage {
        RgbImage::from_pixel(128, 128, BG)
    }

    fn panel(image: &RgbImage, points: Vec<TrajPoint>) -> Panel<'_> {
        Panel {
            image,
            title: "test panel".into(),
            points,
            axes: None,
        }
    }

    /// Renders and returns (image, title bar height).
    fn render(p: &Panel) -> (RgbImage, u32) {
        let style = Style::default();
        let out = render_panel(p, &style);
        let off = title_bar_height(p, &style);
        assert_eq!(out.width(), 512);
        assert_eq!(out.height(), 512 + off);
        (out, off)
    }

    fn unique_dir(tag: &str) -> PathBuf {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_nanos();
        let dir = std::env::temp_dir().join(format!("viz-{tag}-{}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn gradient_runs_green_to_red() {
        assert_eq!(gradient_color(0, 16), Rgb([0, 255, 0]));
        assert_eq!(gradient_color(15, 16), Rgb([255, 0, 0]));
        let mid = gradient_color(7, 15);
        assert_eq!(mid, Rgb([255, 255, 0]));
        assert_eq!(gradient_color(0, 1), Rgb([0, 255, 0]));
        assert_eq!(gradient_color(99, 16), Rgb([255, 0, 0]));
    }

    #[test]
    fn default_style() {
        assert_eq!(
            Style::default(),
            Style {
                scale: 4,
                label_every: 5
            }
        );
    }

    #[test]
    fn centre_point_lands_at_frame_centre() {
        let img = frame();
        let p = panel(
            &img,
            vec![
                TrajPoint::valid(0.0, 0.0),
                TrajPoint::valid(0.5, 0.5),
                TrajPoint::valid(0.6, 0.6),
            ],
        );
        let (out, off) = render(&p);
        assert!(off > 0, "title bar expected");
        let green = gradient_color(0, 3);
        for dy in -2i32..=1 {
            for dx in -2i32..=1 {
                let (x, y) = ((256 + dx) as u32, (256 + dy) as u32 + off);
                assert_eq!(*out.get_pixel(x, y), green, "pixel ({x},{y})");
            }
        }
        // Untouched frame well above the point, and the frame copied 1:1.
        assert_eq!(*out.get_pixel(256, 236 + off), BG);
        assert_eq!(*out.get_pixel(10, 10 + off), BG);
        // Nothing of the frame leaks into the title bar.
        assert_eq!(*out.get_pixel(256, off - 1), TITLE_BG);
    }

    #[test]
    fn top_left_point_lands_at_top_left_corner() {
        let img = frame();
        let p = panel(
            &img,
            vec![TrajPoint::valid(-1.0, -1.0), TrajPoint::valid(0.5, 0.5)],
        );
        let (out, off) = render(&p);
        let green = gradient_color(0, 2);
        for (x, y) in [(0, 0), (1, 1), (2, 0), (0, 2), (2, 2)] {
            assert_eq!(*out.get_pixel(x, y + off), green, "pixel ({x},{y})");
        }
        // Clipped to the frame: the title bar above stays clear.
        assert_eq!(*out.get_pixel(0, off - 1), TITLE_BG);
        assert_eq!(*out.get_pixel(1, off - 1), TITLE_BG);
        // Far from the corner: frame.
        assert_eq!(*out.get_pixel(40, 5 + off), BG);
    }

    #[test]
    fn point_right_of_image_gives_border_arrow() {
        let img = frame();
        let p = panel(
            &img,
            vec![TrajPoint::valid(0.0, 0.0), TrajPoint::valid(3.0, 0.0)],
        );
        let (out, off) = render(&p);
        let red = gradient_color(1, 2);
        let reds: Vec<(u32, u32)> = out
            .enumerate_pixels()
            .filter(|(_, y, px)| *y >= off && **px == red)
            .map(|(x, y, _)| (x, y))
            .collect();
        assert!(!reds.is_empty(), "no marker for the off-image point");
        for &(x, y) in &reds {
            assert!(
                x >= 512 - 20,
                "marker pixel ({x},{y}) not at the right border"
            );
            assert!(
                (y as i64 - (256 + off) as i64).abs() < 12,
                "marker at wrong height"
            );
        }
        // It points outward: wider at the base (left) than at the tip (right).
        let count_col = |x: u32| reds.iter().filter(|p| p.0 == x).count();
        let xs: Vec<u32> = reds.iter().map(|p| p.0).collect();
        let (xmin, xmax) = (*xs.iter().min().unwrap(), *xs.iter().max().unwrap());
        assert!(count_col(xmin + 1) > count_col(xmax), "arrow points inward");
    }

    #[test]
    fn extreme_points_do_not_panic_and_stay_on_the_border() {
        let img = frame();
        let pts = vec![
            TrajPoint::valid(-5.0, -5.0),
            TrajPoint::valid(1e30, -1e30),
            TrajPoint::valid(f32::INFINITY, 0.0),
            TrajPoint::valid(f32::NAN, 0.3),
            TrajPoint::invalid(f32::NEG_INFINITY, f32::NAN),
            TrajPoint::invalid(0.5, 7.0),
            TrajPoint::valid(-1e-30, 1.000_001),
            TrajPoint::valid(f32::MAX, f32::MIN),
        ];
        let n = pts.len();
        let mut p = panel(&img, pts);
        p.axes = Some([[1e30, f32::NAN], [f32::INFINITY, 0.0], [-3.0, 2.0]]);
        let (out, off) = render(&p);
        // k=0 at (−5,−5): arrow in the top-left corner.
        let c0 = gradient_color(0, n);
        let corner = (0..24)
            .flat_map(|y| (0..24).map(move |x| (x, y)))
            .any(|(x, y)| *out.get_pixel(x, y + off) == c0);
        assert!(corner, "no marker in the top-left corner");
        // k=5 invalid below the image: grey arrow at the bottom border.
        let bottom = (370..400).any(|x| *out.get_pixel(x, out.height() - 6) == INVALID);
        assert!(bottom, "no grey marker at the bottom border");

        // Zero-sized frame and no points.
        let empty = RgbImage::new(0, 0);
        let _ = render_panel(
            &panel(&empty, vec![TrajPoint::valid(0.0, 0.0)]),
            &Style::default(),
        );
        let _ = render_panel(
            &panel(&img, vec![]),
            &Style {
                scale: 0,
                label_every: 0,
            },
        );
    }

    #[test]
    fn invalid_point_is_drawn_differently() {
        let img = frame();
        let (valid, off_a) = render(&panel(&img, vec![TrajPoint::valid(0.0, 0.0)]));
        let (invalid, off_b) = render(&panel(&img, vec![TrajPoint::invalid(0.0, 0.0)]));
        let centre_valid = *valid.get_pixel(256, 256 + off_a);
        let centre_invalid = *invalid.get_pixel(256, 256 + off_b);
        assert_eq!(centre_valid, gradient_color(0, 1));
        assert_eq!(centre_invalid, INVALID);
        let [r, g, b] = centre_invalid.0;
        assert!(r == g && g == b, "invalid marker should be grey");
        // Inside the disc but off the cross's diagonals: filled for valid,
        // not filled with the point colour for invalid.
        assert_eq!(*valid.get_pixel(259, 256 + off_a), gradient_color(0, 1));
        assert_ne!(*invalid.get_pixel(259, 256 + off_b), gradient_color(0, 1));
        assert_ne!(*invalid.get_pixel(259, 256 + off_b), INVALID);
    }

    #[test]
    fn last_point_gets_a_star() {
        let img = frame();
        let pts = vec![TrajPoint::valid(0.0, 0.0), TrajPoint::valid(0.5, 0.5)];
        // Same geometry, but the point at the centre is last in one and first
        // in the other.
        let (first, off_a) = render(&panel(&img, pts.clone()));
        let (last, off_b) = render(&panel(&img, pts.into_iter().rev().collect()));
        let sz = Sizes::new(4);
        // Just inside the star's upper tip, outside the disc.
        let y = 256.0 - sz.star_r + 2.5;
        assert!(256.0 - y > sz.r + sz.ow + 1.0);
        let y = y as u32;
        assert_eq!(*last.get_pixel(256, y + off_b), gradient_color(1, 2));
        assert_eq!(*first.get_pixel(256, y + off_a), BG);
    }

    #[test]
    fn axes_are_drawn_in_their_colours() {
        let img = frame();
        let mut p = panel(&img, vec![TrajPoint::valid(0.0, 0.0)]);
        p.axes = Some([[0.3, 0.0], [0.0, 0.3], [-0.3, 0.0]]);
        let (out, off) = render(&p);
        // 0.3 normalised = 76.8 px; sample half way along each axis.
        assert_eq!(*out.get_pixel(256 + 40, 256 + off), AXIS_COLORS[0]);
        assert_eq!(*out.get_pixel(256, 256 + 40 + off), AXIS_COLORS[1]);
        assert_eq!(*out.get_pixel(256 - 40, 256 + off), AXIS_COLORS[2]);
        // No axes without `axes`.
        let (plain, off) = render(&panel(&img, vec![TrajPoint::valid(0.0, 0.0)]));
        assert_eq!(*plain.get_pixel(256 + 40, 256 + off), BG);
    }

    #[test]
    fn side_by_side_dimensions_and_placement() {
        let a = RgbImage::from_pixel(10, 20, Rgb([255, 0, 0]));
        let b = RgbImage::from_pixel(30, 5, Rgb([0, 255, 0]));
        let bg = Rgb([9, 9, 9]);
        let out = side_by_side(&[a, b], 4, bg);
        assert_eq!(out.dimensions(), (44, 20));
        assert_eq!(*out.get_pixel(9, 19), Rgb([255, 0, 0]));
        assert_eq!(*out.get_pixel(12, 0), bg); // gap
        assert_eq!(*out.get_pixel(14, 0), Rgb([0, 255, 0]));
        assert_eq!(*out.get_pixel(43, 4), Rgb([0, 255, 0]));
        assert_eq!(*out.get_pixel(20, 10), bg); // below the short panel
        assert_eq!(side_by_side(&[], 4, bg).dimensions(), (0, 0));
        let one = side_by_side(&[RgbImage::new(3, 2)], 100, bg);
        assert_eq!(one.dimensions(), (3, 2));
    }

    #[test]
    fn draw_text_draws_glyphs() {
        let white = Rgb([255, 255, 255]);
        let mut img = RgbImage::new(12, 10);
        draw_text(&mut img, 0, 0, "8", white, 1);
        // '8' row 0 is .###.
        assert_eq!(*img.get_pixel(0, 0), Rgb([0, 0, 0]));
        assert_eq!(*img.get_pixel(1, 0), white);
        assert_eq!(*img.get_pixel(3, 0), white);
        assert_eq!(*img.get_pixel(4, 0), Rgb([0, 0, 0]));
        // Partly off the left edge: the visible columns are still drawn.
        let mut img = RgbImage::new(12, 10);
        draw_text(&mut img, -2, 0, "8", white, 1);
        assert_eq!(*img.get_pixel(1, 0), white);
        assert_eq!(*img.get_pixel(2, 0), Rgb([0, 0, 0]));
        // Unknown characters render as a box.
        let mut img = RgbImage::new(12, 10);
        draw_text(&mut img, 0, 0, "\u{20ac}", white, 1);
        assert_eq!(*img.get_pixel(0, 0), white);
        assert_eq!(*img.get_pixel(4, 6), white);
        assert_eq!(*img.get_pixel(2, 3), Rgb([0, 0, 0]));
        assert_eq!(text_width("ab", 2), 22);
        assert_eq!(text_width("", 2), 0);
    }

    #[test]
    fn draw_text_clips_without_panicking() {
        let white = Rgb([255, 255, 255]);
        let mut img = RgbImage::new(20, 10);
        for (x, y) in [
            (-1000, -1000),
            (-3, -3),
            (15, 5),
            (19, 9),
            (20, 10),
            (i32::MIN, i32::MIN),
            (i32::MAX, i32::MAX),
            (i32::MIN, 0),
            (0, i32::MAX),
        ] {
            for scale in [0, 1, 3, 1000] {
                draw_text(
                    &mut img,
                    x,
                    y,
                    "Hello, k=15 (x) 100%\nline 2 #",
                    white,
                    scale,
                );
            }
        }
        // Something visible was drawn by the (15,5) and (-3,-3) calls.
        assert!(img.pixels().any(|p| *p == white));
        let mut empty = RgbImage::new(0, 0);
        draw_text(&mut empty, 0, 0, "x", white, 1);
    }

    #[test]
    fn labels_follow_label_every() {
        let img = RgbImage::from_pixel(128, 128, Rgb([0, 0, 0]));
        // Points on a horizontal line, far apart, labels to the right.
        let pts: Vec<TrajPoint> = (0..7)
            .map(|k| TrajPoint::valid(-0.9 + 0.25 * k as f32, 0.0))
            .collect();
        let labelled = |every: usize| -> Vec<bool> {
            let p = panel(&img, pts.clone());
            let style = Style {
                scale: 4,
                label_every: every,
            };
            let out = render_panel(&p, &style);
            let off = title_bar_height(&p, &style);
            (0..7)
                .map(|k| {
                    // Label box: right of the marker, text rows around y.
                    let cx = ((-0.9 + 0.25 * k as f32 + 1.0) / 2.0 * 512.0) as u32;
                    let x0 = cx + 7;
                    (x0..x0 + 10)
                        .any(|x| (250..262).any(|y| x < 512 && *out.get_pixel(x, y + off) == LABEL))
                })
                .collect()
        };
        assert_eq!(labelled(3), [true, false, false, true, false, false, true]);
        assert_eq!(labelled(0), [true, false, false, false, false, false, true]);
        assert_eq!(labelled(1), [true; 7]);
    }

    #[test]
    fn wrap_splits_titles() {
        assert_eq!(wrap("ab cd ef", 5), ["ab cd", "ef"]);
        assert_eq!(wrap("abcdefgh", 3), ["abc", "def", "gh"]);
        assert_eq!(wrap("", 3), Vec::<String>::new());
        assert_eq!(wrap("a\nb", 10), ["a", "b"]);
    }

    #[test]
    fn save_png_round_trip_leaves_no_tmp() {
        let dir = unique_dir("ok");
        let path = dir.join("frame.png");
        let img = RgbImage::from_fn(3, 2, |x, y| Rgb([x as u8 * 80, y as u8 * 100, 7]));
        save_png(&img, &path).unwrap();
        let back = image::open(&path).unwrap().to_rgb8();
        assert_eq!(back, img);
        assert!(!crate::util::fs::temp_path(&path).unwrap().exists());
        let names: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, ["frame.png"]);
        // Overwriting works too.
        save_png(&RgbImage::new(1, 1), &path).unwrap();
        assert_eq!(image::open(&path).unwrap().width(), 1);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn save_png_into_missing_directory_names_the_path() {
        let dir = unique_dir("missing");
        let path = dir.join("no").join("such").join("dir").join("x.png");
        let err = save_png(&RgbImage::new(2, 2), &path).unwrap_err();
        assert!(matches!(err, VizError::Io { .. }), "{err:?}");
        assert_eq!(err.path(), path.as_path());
        let msg = err.to_string();
        assert!(msg.contains(&path.display().to_string()), "{msg}");
        assert!(!path.exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn save_png_encode_failure_leaves_nothing() {
        // A 0×0 image cannot be encoded as PNG.
        let dir = unique_dir("enc");
        let path = dir.join("empty.png");
        let err = save_png(&RgbImage::new(0, 0), &path).unwrap_err();
        assert!(err.to_string().contains(&path.display().to_string()));
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

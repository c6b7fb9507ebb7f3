//! Training-curve plots from a JSON-lines metrics log.
//!
//! Input: one JSON object per line with an integer `"step"`, an optional
//! string `"split"` (default `"train"`; validation lines use `"val"`) and any
//! number of numeric fields, e.g.
//! `{"step": 10, "split": "train", "total": 1.2, "fm": 0.5, "lr": 0.0004}`.
//! Every numeric field except `"step"` is a quantity and gets its own panel
//! (`"total"` first, the others in order of first appearance in the file);
//! other value types (strings,
//! booleans, `null`, arrays, objects) are ignored. Lines that are not such an
//! object (bad JSON, no integer step, non-string split — typically a
//! truncated last line of a log still being written) are skipped and
//! reported by 1-based line number; blank lines are ignored silently.
//!
//! Output ([`render_metrics`]): a [`PLOT_WIDTH`]-wide PNG, [`PLOT_HEIGHT`]
//! high (taller only when there are so many quantities that a row would be
//! lower than [`MIN_PANEL_HEIGHT`]), a header with the file name, the
//! legend and the skipped lines, and a grid of panels: x = step, y = value,
//! one colour per split ([`split_color`]: train blue, val orange). A panel
//! uses a log y axis when all its values are `> 0` and span at least a
//! factor [`LOG_MIN_RATIO`] (a decaying loss), a linear one otherwise; the
//! title says `(log)` or `(linear)`. Each series is drawn in step order; a
//! series denser than the panel is wide is drawn faint with its per-pixel
//! column mean on top in full colour, and sparse series (e.g. validation)
//! get a marker at every point.

use std::fmt;
use std::path::{Path, PathBuf};

use image::{Rgb, RgbImage};
use serde::de::{Deserializer, MapAccess, Visitor};
use serde::Deserialize;

use crate::viz::{draw_text, save_png, text_height, text_width, Rect, VizError};

/// Width of the plot image.
pub const PLOT_WIDTH: u32 = 1200;
/// Height of the plot image (unless more rows are needed, see
/// [`MIN_PANEL_HEIGHT`]).
pub const PLOT_HEIGHT: u32 = 800;
/// Smallest panel height; the image grows taller rather than go below it.
pub const MIN_PANEL_HEIGHT: u32 = 170;
/// A panel is drawn on a log axis when all values are `> 0` and
/// `max / min >= LOG_MIN_RATIO`.
pub const LOG_MIN_RATIO: f64 = 10.0;
/// Image background.
pub const BACKGROUND: Rgb<u8> = Rgb([255, 255, 255]);

const HEADER_H: u32 = 34;
const TEXT: Rgb<u8> = Rgb([20, 20, 20]);
const MUTED: Rgb<u8> = Rgb([90, 90, 90]);
const WARN: Rgb<u8> = Rgb([190, 30, 30]);
const FRAME: Rgb<u8> = Rgb([120, 120, 120]);
const GRID: Rgb<u8> = Rgb([228, 228, 228]);
const PANEL_BG: Rgb<u8> = Rgb([246, 246, 246]);
const TITLE_SCALE: u32 = 2;
const TICK_SCALE: u32 = 1;

/// What [`plot_metrics`] plotted.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PlotSummary {
    /// Number of (step, value) points drawn, over all quantities and splits.
    pub points: usize,
    /// The quantities plotted, one panel each, in panel order (`"total"`
    /// first, then first appearance in the file).
    pub series: Vec<String>,
    /// 1-based numbers of the malformed lines that were skipped.
    pub skipped_lines: Vec<usize>,
}

/// Errors from [`plot_metrics`]; each names the file concerned.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("cannot read metrics file {}: {source}", path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "metrics file {} holds no data points{}",
        path.display(),
        skipped_note(skipped_lines)
    )]
    Empty {
        path: PathBuf,
        /// Malformed lines, 1-based (empty when the file is empty).
        skipped_lines: Vec<usize>,
    },
    #[error(transparent)]
    Write(#[from] VizError),
}

impl PlotError {
    /// The file the error is about (the metrics file, or the PNG for
    /// [`PlotError::Write`]).
    pub fn path(&self) -> &Path {
        match self {
            PlotError::Read { path, .. } | PlotError::Empty { path, .. } => path,
            PlotError::Write(e) => e.path(),
        }
    }
}

fn skipped_note(lines: &[usize]) -> String {
    if lines.is_empty() {
        String::new()
    } else {
        format!(
            " ({} malformed line{} skipped: {})",
            lines.len(),
            if lines.len() == 1 { "" } else { "s" },
            list_lines(lines, 10)
        )
    }
}

/// `"3, 7, 9"`, or the first `max` numbers followed by `", ..."`.
fn list_lines(lines: &[usize], max: usize) -> String {
    let mut s = lines
        .iter()
        .take(max)
        .map(|n| n.to_string())
        .collect::<Vec<_>>()
        .join(", ");
    if lines.len() > max {
        s.push_str(", ...");
    }
    s
}

/// One split's points of one quantity, sorted by step (stable, so repeated
/// steps keep file order).
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    pub split: String,
    pub points: Vec<(i64, f64)>,
}

/// One quantity (one panel): its series, `"train"` first, `"val"` second,
/// other splits in order of first appearance.
#[derive(Debug, Clone, PartialEq)]
pub struct Quantity {
    pub name: String,
    pub series: Vec<Series>,
}

impl Quantity {
    fn values(&self) -> impl Iterator<Item = f64> + '_ {
        self.series
            .iter()
            .flat_map(|s| s.points.iter().map(|p| p.1))
    }

    /// Whether this quantity is drawn on a log axis (see [`LOG_MIN_RATIO`]).
    pub fn log_scale(&self) -> bool {
        let mut min = f64::INFINITY;
        let mut max = f64::NEG_INFINITY;
        for v in self.values() {
            if v <= 0.0 {
                return false;
            }
            min = min.min(v);
            max = max.max(v);
        }
        min.is_finite() && max.is_finite() && max / min >= LOG_MIN_RATIO
    }
}

/// A parsed metrics log.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Metrics {
    /// `"total"` first, then in order of first appearance.
    pub quantities: Vec<Quantity>,
    /// 1-based numbers of the malformed lines.
    pub skipped_lines: Vec<usize>,
}

impl Metrics {
    /// Total number of points over all quantities and splits.
    pub fn points(&self) -> usize {
        self.quantities
            .iter()
            .flat_map(|q| &q.series)
            .map(|s| s.points.len())
            .sum()
    }

    /// Parses JSON-lines text (see the module docs); never fails, malformed
    /// lines land in [`Metrics::skipped_lines`].
    pub fn parse(text: &str) -> Self {
        let mut m = Metrics::default();
        for (i, line) in text.split('\n').enumerate() {
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            match parse_line(line) {
                Some((step, split, fields)) => {
                    for (name, value) in fields {
                        m.push(name, &split, step, value);
                    }
                }
                None => m.skipped_lines.push(i + 1),
            }
        }
        // The headline loss leads (writers often sort keys alphabetically).
        m.quantities.sort_by_key(|q| q.name != "total");
        for q in &mut m.quantities {
            q.series.sort_by_key(|s| match s.split.as_str() {
                "train" => 0,
                "val" => 1,
                _ => 2,
            });
            for s in &mut q.series {
                s.points.sort_by_key(|p| p.0);
            }
        }
        m
    }

    fn push(&mut self, name: String, split: &str, step: i64, value: f64) {
        let qi = match self.quantities.iter().position(|q| q.name == name) {
            Some(i) => i,
            None => {
                self.quantities.push(Quantity {
                    name,
                    series: Vec::new(),
                });
                self.quantities.len() - 1
            }
        };
        let q = &mut self.quantities[qi];
        let si = match q.series.iter().position(|s| s.split == split) {
            Some(i) => i,
            None => {
                q.series.push(Series {
                    split: split.to_string(),
                    points: Vec::new(),
                });
                q.series.len() - 1
            }
        };
        q.series[si].points.push((step, value));
    }
}

/// A JSON object with its keys in file order (serde_json's `Map` sorts them).
struct OrderedObject(Vec<(String, serde_json::Value)>);

impl<'de> Deserialize<'de> for OrderedObject {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = OrderedObject;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a JSON object")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<OrderedObject, A::Error> {
                let mut fields = Vec::new();
                while let Some(entry) = map.next_entry::<String, serde_json::Value>()? {
                    fields.push(entry);
                }
                Ok(OrderedObject(fields))
            }
        }
        d.deserialize_map(V)
    }
}

/// `(step, split, numeric fields)` of one line, or `None` if malformed.
type Record = (i64, String, Vec<(String, f64)>);

fn parse_line(line: &str) -> Option<Record> {
    let OrderedObject(fields) = serde_json::from_str(line).ok()?;
    let mut step = None;
    let mut split = None;
    let mut values = Vec::new();
    for (key, value) in fields {
        match key.as_str() {
            "step" => step = Some(as_step(&value)?),
            "split" => match value {
                serde_json::Value::String(s) => split = Some(s),
                serde_json::Value::Null => {}
                _ => return None,
            },
            _ => {
                if let Some(v) = value.as_f64().filter(|v| v.is_finite()) {
                    values.push((key, v));
                }
            }
        }
    }
    Some((step?, split.unwrap_or_else(|| "train".to_string()), values))
}

/// An integer step (also accepts integral floats like `10.0`).
fn as_step(v: &serde_json::Value) -> Option<i64> {
    if let Some(i) = v.as_i64() {
        return Some(i);
    }
    let f = v.as_f64()?;
    (f.is_finite() && f.fract() == 0.0 && f.abs() < 9.0e15).then_some(f as i64)
}

/// Reads and parses a metrics file. A missing or unreadable file, or one
/// without a single data point, is an error naming the path.
pub fn read_metrics(path: &Path) -> Result<Metrics, PlotError> {
    let bytes = std::fs::read(path).map_err(|source| PlotError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    // Invalid UTF-8 only spoils its own line(s).
    let text = String::from_utf8_lossy(&bytes);
    let m = Metrics::parse(&text);
    if m.points() == 0 {
        return Err(PlotError::Empty {
            path: path.to_path_buf(),
            skipped_lines: m.skipped_lines,
        });
    }
    Ok(m)
}

/// Reads `metrics_jsonl` (JSON lines, see the module docs) and writes a
/// plot of every quantity to `out_png` (atomically, via
/// [`crate::viz::save_png`]).
///
/// Malformed lines are skipped and listed in
/// [`PlotSummary::skipped_lines`] (and in the picture's header). A missing,
/// unreadable or empty file (no data points) is an error naming the path.
pub fn plot_metrics(metrics_jsonl: &Path, out_png: &Path) -> Result<PlotSummary, PlotError> {
    let m = read_metrics(metrics_jsonl)?;
    let name = metrics_jsonl
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| metrics_jsonl.display().to_string());
    let img = render_metrics(&m, &name);
    save_png(&img, out_png)?;
    Ok(PlotSummary {
        points: m.points(),
        series: m.quantities.iter().map(|q| q.name.clone()).collect(),
        skipped_lines: m.skipped_lines,
    })
}

/// Colour of a split: train blue, val orange, further splits from a
/// fixed palette (by `index`, their position in the panel's series list).
pub fn split_color(split: &str, index: usize) -> Rgb<u8> {
    const OTHERS: [Rgb<u8>; 6] = [
        Rgb([44, 160, 44]),
        Rgb([148, 103, 189]),
        Rgb([214, 39, 40]),
        Rgb([140, 86, 75]),
        Rgb([227, 119, 194]),
        Rgb([23, 190, 207]),
    ];
    match split {
        "train" => Rgb([31, 119, 180]),
        "val" => Rgb([255, 127, 14]),
        _ => OTHERS[index % OTHERS.len()],
    }
}

/// Renders the plot (see the module docs for the layout); `title` goes into
/// the header (e.g. the file name).
pub fn render_metrics(m: &Metrics, title: &str) -> RgbImage {
    let n = m.quantities.len().max(1) as u32;
    let (cols, rows) = grid(n, PLOT_WIDTH, PLOT_HEIGHT - HEADER_H);
    let height = PLOT_HEIGHT.max(HEADER_H + rows * MIN_PANEL_HEIGHT);
    let mut img = RgbImage::from_pixel(PLOT_WIDTH, height, BACKGROUND);

    draw_header(&mut img, m, title);

    let pw = PLOT_WIDTH / cols;
    let ph = (height - HEADER_H) / rows;
    for (i, q) in m.quantities.iter().enumerate() {
        let (c, r) = (i as u32 % cols, i as u32 / cols);
        let rect = Rect {
            x0: (c * pw) as i64,
            y0: (HEADER_H + r * ph) as i64,
            x1: ((c + 1) * pw) as i64,
            y1: (HEADER_H + (r + 1) * ph) as i64,
        };
        draw_panel(&mut img, rect.inset(4), q);
    }
    img
}

/// Columns and rows for `n` panels in `w × h`, making the panels as large
/// as possible at an aspect ratio of about 2 : 1 (time series read best
/// wide).
fn grid(n: u32, w: u32, h: u32) -> (u32, u32) {
    let mut best = (1, n);
    let mut best_score = 0.0f64;
    for cols in 1..=n {
        let rows = n.div_ceil(cols);
        let (pw, ph) = (f64::from(w / cols), f64::from(h / rows));
        let score = (pw / 2.0).min(ph);
        if score > best_score {
            best_score = score;
            best = (cols, rows);
        }
    }
    best
}

fn draw_header(img: &mut RgbImage, m: &Metrics, title: &str) {
    let y = ((HEADER_H - text_height("A", 2)) / 2) as i32;
    let head = format!("{title}   x: step");
    draw_text(img, 10, y, &head, TEXT, 2);
    let mut x = 10 + text_width(&head, 2) as i32 + 30;

    // Legend: every split present, in first-seen panel order.
    let mut splits: Vec<&str> = Vec::new();
    for q in &m.quantities {
        for s in &q.series {
            if !splits.contains(&s.split.as_str()) {
                splits.push(&s.split);
            }
        }
    }
    splits.sort_by_key(|s| match *s {
        "train" => 0,
        "val" => 1,
        _ => 2,
    });
    for (i, s) in splits.iter().enumerate() {
        let color = split_color(s, i);
        fill(img, Rect::new(x, y + 3, x + 24, y + 11), color);
        x += 30;
        draw_text(img, x, y, s, TEXT, 2);
        x += text_width(s, 2) as i32 + 24;
    }

    if !m.skipped_lines.is_empty() {
        let note = format!(
            "skipped {} malformed line{}: {}",
            m.skipped_lines.len(),
            if m.skipped_lines.len() == 1 { "" } else { "s" },
            list_lines(&m.skipped_lines, 6)
        );
        let right = img.width() as i32 - 10;
        let (scale, dy) = if x + text_width(&note, 2) as i32 <= right {
            (2, 0)
        } else {
            (1, 4)
        };
        let nx = (right - text_width(&note, scale) as i32).max(x);
        draw_text(img, nx, y + dy, &note, WARN, scale);
    }
    let line_y = HEADER_H as i64 - 2;
    fill(
        img,
        Rect {
            x0: 0,
            y0: line_y,
            x1: img.width() as i64,
            y1: line_y + 1,
        },
        GRID,
    );
}

// ---------------------------------------------------------------------------
// Panels
// ---------------------------------------------------------------------------

/// An axis mapping data (already in axis space: log10 for log axes) to
/// pixels.
#[derive(Debug, Clone, Copy)]
struct Axis {
    lo: f64,
    hi: f64,
    p_lo: f64,
    p_hi: f64,
}

impl Axis {
    fn px(&self, t: f64) -> f64 {
        self.p_lo + (t - self.lo) / (self.hi - self.lo) * (self.p_hi - self.p_lo)
    }
}

/// A tick: position in axis space and its label.
struct Tick {
    t: f64,
    label: String,
}

fn draw_panel(img: &mut RgbImage, rect: Rect, q: &Quantity) {
    fill(img, rect, PANEL_BG);
    let log = q.log_scale();

    // Title (shrunk, then truncated, to fit).
    let title = format!("{}  ({})", q.name, if log { "log" } else { "linear" });
    let avail = (rect.x1 - rect.x0 - 12).max(0) as u32;
    let (title, scale) = fit_text(&title, avail);
    let tx = rect.x0 + ((rect.x1 - rect.x0) - text_width(&title, scale) as i64) / 2;
    draw_text(img, tx as i32, rect.y0 as i32 + 6, &title, TEXT, scale);

    // Data ranges.
    let ys: Vec<f64> = q
        .values()
        .map(|v| if log { v.log10() } else { v })
        .collect();
    let (ylo, yhi) = padded_range(&ys, 0.06);
    let xs: Vec<f64> = q
        .series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.0 as f64))
        .collect();
    let (xlo, xhi) = padded_range(&xs, 0.02);

    let top = rect.y0 + 6 + text_height("A", TITLE_SCALE) as i64 + 8;
    let bottom = rect.y1 - text_height("0", TICK_SCALE) as i64 - 10;
    let plot_h = (bottom - top).max(1) as f64;
    let y_ticks = if log {
        log_ticks(ylo, yhi, plot_h)
    } else {
        linear_ticks(ylo, yhi, (plot_h / 35.0).clamp(3.0, 10.0), false)
    };
    let label_w = y_ticks
        .iter()
        .map(|t| text_width(&t.label, TICK_SCALE))
        .max()
        .unwrap_or(0) as i64;
    let area = Rect {
        x0: rect.x0 + 8 + label_w + 5,
        y0: top,
        x1: rect.x1 - 14,
        y1: bottom,
    };
    if area.x1 - area.x0 < 10 || area.y1 - area.y0 < 10 {
        return;
    }
    let xa = Axis {
        lo: xlo,
        hi: xhi,
        p_lo: area.x0 as f64,
        p_hi: (area.x1 - 1) as f64,
    };
    let ya = Axis {
        lo: ylo,
        hi: yhi,
        p_lo: (area.y1 - 1) as f64,
        p_hi: area.y0 as f64,
    };
    let x_ticks = fitting_x_ticks(xlo, xhi, (area.x1 - area.x0) as f64);

    fill(img, area, BACKGROUND);
    draw_grid(img, rect, area, (&xa, &x_ticks), (&ya, &y_ticks));
    frame(img, area.inset(-1), FRAME);

    for (i, series) in q.series.iter().enumerate() {
        draw_series(
            img,
            area,
            series,
            split_color(&series.split, i),
            log,
            &xa,
            &ya,
        );
    }
}

/// Grid lines, ticks and their labels of both axes (x labels kept inside `rect`).
fn draw_grid(
    img: &mut RgbImage,
    rect: Rect,
    area: Rect,
    (xa, x_ticks): (&Axis, &[Tick]),
    (ya, y_ticks): (&Axis, &[Tick]),
) {
    // Grid and tick labels.
    let th = text_height("0", TICK_SCALE) as i64;
    for t in y_ticks {
        let y = ya.px(t.t).round() as i64;
        if y < area.y0 || y >= area.y1 {
            continue;
        }
        fill(img, Rect::hline(area.x0, area.x1, y), GRID);
        fill(img, Rect::hline(area.x0 - 4, area.x0, y), FRAME);
        let w = text_width(&t.label, TICK_SCALE) as i64;
        let ly = (y - th / 2).clamp(area.y0 - th / 2, area.y1 - th);
        draw_text(
            img,
            (area.x0 - 6 - w) as i32,
            ly as i32,
            &t.label,
            MUTED,
            TICK_SCALE,
        );
    }
    for t in x_ticks {
        let x = xa.px(t.t).round() as i64;
        if x < area.x0 || x >= area.x1 {
            continue;
        }
        fill(img, Rect::vline(x, area.y0, area.y1), GRID);
        fill(img, Rect::vline(x, area.y1, area.y1 + 4), FRAME);
        let w = text_width(&t.label, TICK_SCALE) as i64;
        let lx = (x - w / 2).clamp(rect.x0 + 2, rect.x1 - 2 - w);
        draw_text(
            img,
            lx as i32,
            (area.y1 + 6) as i32,
            &t.label,
            MUTED,
            TICK_SCALE,
        );
    }
}

/// One series in `area`: a line, with markers when sparse; when denser than the pixels, a faint
/// raw line under the column means.
fn draw_series(
    img: &mut RgbImage,
    area: Rect,
    s: &Series,
    color: Rgb<u8>,
    log: bool,
    xa: &Axis,
    ya: &Axis,
) {
    let plot_w = (area.x1 - area.x0) as usize;
    let pts: Vec<(f64, f64)> = s
        .points
        .iter()
        .map(|&(x, v)| {
            let t = if log { v.log10() } else { v };
            (xa.px(x as f64), ya.px(t))
        })
        .collect();
    if pts.len() > plot_w {
        polyline(img, area, &pts, tint(color, 0.3), 1);
        polyline(img, area, &column_means(&pts), color, 2);
        return;
    }
    polyline(img, area, &pts, color, 2);
    if pts.len() <= plot_w / 8 {
        let r = if pts.len() <= plot_w / 20 { 3 } else { 2 };
        for &(x, y) in &pts {
            let (x, y) = (x.round() as i64, y.round() as i64);
            fill(
                img,
                area.clip(Rect::new_i64(x - r, y - r, x + r + 1, y + r + 1)),
                color,
            );
        }
    }
}

/// Text and scale fitting `avail` pixels: title scale, else tick scale,
/// else truncated with `~`.
fn fit_text(text: &str, avail: u32) -> (String, u32) {
    if text_width(text, TITLE_SCALE) <= avail {
        return (text.to_string(), TITLE_SCALE);
    }
    if text_width(text, TICK_SCALE) <= avail {
        return (text.to_string(), TICK_SCALE);
    }
    let mut s: String = text.to_string();
    while !s.is_empty() && text_width(&format!("{s}~"), TICK_SCALE) > avail {
        s.pop();
    }
    (format!("{s}~"), TICK_SCALE)
}

/// `[min, max]` of `v` widened by `frac` of the span on each side; a
/// degenerate span is widened to `±10 %` of the value (or `±1` around 0).
fn padded_range(v: &[f64], frac: f64) -> (f64, f64) {
    let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if !(lo.is_finite() && hi.is_finite()) {
        return (0.0, 1.0);
    }
    let span = hi - lo;
    if !(span.is_finite()) {
        return (lo, hi);
    }
    if span <= 1e-12 * lo.abs().max(hi.abs()) || span == 0.0 {
        let d = if lo == 0.0 { 1.0 } else { 0.1 * lo.abs() };
        return (lo - d, hi + d);
    }
    (lo - frac * span, hi + frac * span)
}

/// A "nice" step (1, 2 or 5 × 10^k) near `raw`.
fn nice_step(raw: f64) -> f64 {
    let e = raw.log10().floor();
    let base = 10f64.powf(e);
    let m = raw / base;
    let nice = if m < 1.5 {
        1.0
    } else if m < 3.5 {
        2.0
    } else if m < 7.5 {
        5.0
    } else {
        10.0
    };
    nice * base
}

/// The next nice step above `step`.
fn next_step(step: f64) -> f64 {
    let base = 10f64.powf((step.log10() + 1e-9).floor());
    let m = step / base;
    let next = if m < 1.5 {
        2.0
    } else if m < 3.5 {
        5.0
    } else {
        10.0
    };
    next * base
}

/// Linear ticks in `[lo, hi]`, about `target` of them.
fn linear_ticks(lo: f64, hi: f64, target: f64, steps: bool) -> Vec<Tick> {
    let span = hi - lo;
    if !(span.is_finite() && span > 0.0) {
        return Vec::new();
    }
    let mut step = nice_step(span / target.max(1.0));
    if steps {
        step = step.max(1.0);
    }
    ticks_with_step(lo, hi, step, steps)
}

fn ticks_with_step(lo: f64, hi: f64, step: f64, steps: bool) -> Vec<Tick> {
    let first = (lo / step).ceil();
    let last = (hi / step).floor();
    if !(first.is_finite() && last.is_finite()) || last - first > 200.0 {
        return Vec::new();
    }
    let mut out = Vec::new();
    let mut k = first;
    while k <= last {
        // (No "-0" labels.)
        let t = if k == 0.0 { 0.0 } else { k * step };
        let label = if steps {
            format_step(t, step)
        } else {
            format_value(t, step)
        };
        out.push(Tick { t, label });
        k += 1.0;
    }
    out
}

/// X ticks whose labels do not overlap over `width` pixels.
fn fitting_x_ticks(lo: f64, hi: f64, width: f64) -> Vec<Tick> {
    let span = hi - lo;
    if !(span.is_finite() && span > 0.0) {
        return Vec::new();
    }
    let mut step = nice_step(span / (width / 70.0).max(1.0)).max(1.0);
    for _ in 0..40 {
        let ticks = ticks_with_step(lo, hi, step, true);
        let widest = ticks
            .iter()
            .map(|t| text_width(&t.label, TICK_SCALE))
            .max()
            .unwrap_or(0) as f64;
        if step / span * width >= widest + 14.0 {
            return ticks;
        }
        step = next_step(step);
    }
    Vec::new()
}

/// Log-axis ticks for `[lo, hi]` in log10 space: decades (every n-th when
/// there are many), plus 2× and 5× when the range is narrow.
fn log_ticks(lo: f64, hi: f64, plot_h: f64) -> Vec<Tick> {
    if !(lo.is_finite() && hi.is_finite() && hi > lo) {
        return Vec::new();
    }
    let first = lo.ceil() as i64;
    let last = hi.floor() as i64;
    let decades = (last - first + 1).max(0);
    let max_ticks = (plot_h / 22.0).max(2.0) as i64;
    let mut out = Vec::new();
    if decades * 3 <= max_ticks {
        for e in (first - 1)..=last {
            for m in [1.0, 2.0, 5.0] {
                let v = m * 10f64.powi(e as i32);
                let t = v.log10();
                if t >= lo && t <= hi {
                    out.push(Tick {
                        t,
                        label: format_value(v, 10f64.powi(e as i32)),
                    });
                }
            }
        }
    } else {
        let every = (decades + max_ticks - 1) / max_ticks.max(1);
        let every = every.max(1);
        let mut e = first;
        while e <= last {
            let v = 10f64.powi(e as i32);
            out.push(Tick {
                t: e as f64,
                label: format_value(v, v),
            });
            e += every;
        }
    }
    out
}

/// Formats tick value `v` on a grid of `step`: plain decimals with as many
/// places as the step needs, scientific (`2.5e-5`) outside `[1e-3, 1e5)`.
fn format_value(v: f64, step: f64) -> String {
    if v == 0.0 || v.abs() < step * 1e-9 {
        return "0".to_string();
    }
    let a = v.abs();
    if !(1e-3..1e5).contains(&a) {
        // Significant digits the grid needs.
        let digits = ((a.log10() + 1e-9).floor() - (step.log10() + 1e-9).floor() + 1.0)
            .clamp(1.0, 6.0) as usize;
        let s = format!("{:.*e}", digits - 1, v);
        return trim_mantissa(&s);
    }
    let places = decimal_places(step);
    format!("{v:.places$}")
}

/// Fewest decimal places that show multiples of `step` exactly (at most 12).
fn decimal_places(step: f64) -> usize {
    (0..12)
        .find(|&p| {
            let scaled = step * 10f64.powi(p as i32);
            (scaled - scaled.round()).abs() <= 1e-6 * scaled.abs().max(1.0)
        })
        .unwrap_or(12)
}

/// `"2.50e-5"` → `"2.5e-5"`, `"1.0e6"` → `"1e6"`.
fn trim_mantissa(s: &str) -> String {
    match s.split_once('e') {
        Some((m, e)) if m.contains('.') => {
            let m = m.trim_end_matches('0').trim_end_matches('.');
            format!("{m}e{e}")
        }
        _ => s.to_string(),
    }
}

/// Formats a step tick: integers, `12.5k` style from 10 000 on, `1.5M`
/// from a million on.
fn format_step(v: f64, step: f64) -> String {
    if v == 0.0 {
        return "0".to_string();
    }
    let a = v.abs();
    let (div, suffix) = if a >= 1e6 {
        (1e6, "M")
    } else if a >= 1e4 {
        (1e3, "k")
    } else {
        (1.0, "")
    };
    let s = v / div;
    let st = step / div;
    let places = decimal_places(st);
    let mut out = format!("{s:.places$}");
    if out.contains('.') {
        out = out.trim_end_matches('0').trim_end_matches('.').to_string();
    }
    out + suffix
}

/// Mean y per pixel column of pixel-space points (sorted by x).
fn column_means(pts: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < pts.len() {
        let col = pts[i].0.round();
        let mut sum = 0.0;
        let mut n = 0.0;
        while i < pts.len() && pts[i].0.round() == col {
            sum += pts[i].1;
            n += 1.0;
            i += 1;
        }
        out.push((col, sum / n));
    }
    out
}

/// `c` blended towards white: `amount` of the colour remains.
fn tint(c: Rgb<u8>, amount: f32) -> Rgb<u8> {
    let f = |x: u8| (255.0 - (255.0 - f32::from(x)) * amount).round() as u8;
    Rgb([f(c[0]), f(c[1]), f(c[2])])
}

// ---------------------------------------------------------------------------
// Raster primitives
// ---------------------------------------------------------------------------

fn fill(img: &mut RgbImage, r: Rect, color: Rgb<u8>) {
    let r = Rect::of(img).clip(r);
    for y in r.y0..r.y1 {
        for x in r.x0..r.x1 {
            img.put_pixel(x as u32, y as u32, color);
        }
    }
}

fn frame(img: &mut RgbImage, r: Rect, color: Rgb<u8>) {
    fill(img, Rect::hline(r.x0, r.x1, r.y0), color);
    fill(img, Rect::hline(r.x0, r.x1, r.y1 - 1), color);
    fill(img, Rect::vline(r.x0, r.y0, r.y1), color);
    fill(img, Rect::vline(r.x1 - 1, r.y0, r.y1), color);
}

/// Line through pixel-space points, `width` pixels thick, clipped to `clip`.
fn polyline(img: &mut RgbImage, clip: Rect, pts: &[(f64, f64)], color: Rgb<u8>, width: i64) {
    let clip = Rect::of(img).clip(clip);
    let mut plot = |x: i64, y: i64| {
        for oy in 0..width {
            for ox in 0..width {
                let (px, py) = (x + ox - width / 2, y + oy - width / 2);
                if clip.contains(px, py) {
                    img.put_pixel(px as u32, py as u32, color);
                }
            }
        }
    };
    if let [only] = pts {
        plot(only.0.round() as i64, only.1.round() as i64);
        return;
    }
    for w in pts.windows(2) {
        let (x0, y0) = (w[0].0.round() as i64, w[0].1.round() as i64);
        let (x1, y1) = (w[1].0.round() as i64, w[1].1.round() as i64);
        // Bresenham.
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        // Bounded: points lie within the axes' pixel range.
        for _ in 0..=(dx - dy + 1).min(1 << 16) {
            plot(x, y);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    /// A synthetic training log: decaying losses, a warm-up/cosine lr,
    /// noisy throughput, validation every 500 steps.
    fn synthetic_log(steps: i64, every: i64) -> String {
        let mut s = String::new();
        let mut noise = 0x1234_5678u64;
        let mut rnd = || {
            noise ^= noise << 13;
            noise ^= noise >> 7;
            noise ^= noise << 17;
            (noise >> 11) as f64 / (1u64 << 53) as f64
        };
        for step in (0..=steps).step_by(every as usize) {
            let t = step as f64 / steps as f64;
            let decay = (-4.0 * t).exp();
            let n = 1.0 + 0.3 * (rnd() - 0.5);
            let lr = if step < 500 {
                4e-4 * (step as f64 + 1.0) / 500.0
            } else {
                4e-4 * 0.5 * (1.0 + (std::f64::consts::PI * t).cos()) + 1e-6
            };
            s.push_str(&format!(
                "{{\"step\": {step}, \"split\": \"train\", \"total\": {}, \"fm\": {}, \"bc\": {}, \"kp\": {}, \"ori\": {}, \"grad_norm\": {}, \"lr\": {lr}, \"samples_per_s\": {}}}\n",
                1.2 * decay * n + 0.02,
                0.5 * decay * n + 0.01,
                0.3 * decay * n + 0.005,
                0.01 * decay * n + 0.0005,
                0.02 * decay * n + 0.001,
                2.1 * n,
                55.0 + 5.0 * rnd(),
            ));
            if step % 500 == 0 && step > 0 {
                s.push_str(&format!(
                    "{{\"step\": {step}, \"split\": \"val\", \"total\": {}, \"fm\": {}, \"kp\": {}, \"traj_px\": {}}}\n",
                    1.3 * decay + 0.03,
                    0.55 * decay + 0.012,
                    0.012 * decay + 0.0006,
                    12.0 * decay + 1.5,
                ));
            }
        }
        s
    }

    fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
        let p = dir.join(name);
        let mut f = std::fs::File::create(&p).expect("create");
        f.write_all(text.as_bytes()).expect("write");
        p
    }

    #[test]
    fn synthetic_file_gives_png_of_expected_size_with_content() {
        let dir = tempfile::tempdir().expect("tempdir");
        let log = write(dir.path(), "metrics.jsonl", &synthetic_log(20_000, 10));
        let out = dir.path().join("metrics.png");
        let summary = plot_metrics(&log, &out).expect("plot");
        assert_eq!(
            summary.series,
            [
                "total",
                "fm",
                "bc",
                "kp",
                "ori",
                "grad_norm",
                "lr",
                "samples_per_s",
                "traj_px"
            ]
        );
        assert!(summary.skipped_lines.is_empty());
        // 2001 train lines × 8 + 40 val lines × 4.
        assert_eq!(summary.points, 2001 * 8 + 40 * 4);

        let img = image::open(&out).expect("open png").to_rgb8();
        assert_eq!(img.dimensions(), (PLOT_WIDTH, PLOT_HEIGHT));
        let non_bg = img.pixels().filter(|p| **p != BACKGROUND).count();
        assert!(non_bg > 10_000, "only {non_bg} non-background pixels");
        // Both split colours appear.
        for split in ["train", "val"] {
            let c = split_color(split, 0);
            assert!(img.pixels().any(|p| *p == c), "no {split} pixels");
        }
        // No temp file left behind.
        assert!(!crate::util::fs::temp_path(&out).unwrap().exists());
        if let Ok(keep) = std::env::var("FRAM_PLOT_KEEP") {
            let _ = std::fs::copy(&out, keep);
        }
    }

    #[test]
    fn malformed_lines_are_skipped_and_reported_by_number() {
        let dir = tempfile::tempdir().expect("tempdir");
        let text = concat!(
            "{\"step\": 0, \"total\": 2.0, \"lr\": 0.0}\n",
            "{\"step\": 10, \"total\": 1.5\n",      // 2: truncated
            "\n",                                   // 3: blank, ignored
            "[1, 2, 3]\n",                          // 4: not an object
            "{\"total\": 1.0}\n",                   // 5: no step
            "{\"step\": \"20\", \"total\": 1.0}\n", // 6: string step
            "{\"step\": 20, \"split\": 3, \"total\": 1.0}\n", // 7: bad split
            "{\"step\": 30, \"split\": \"val\", \"total\": 1.1, \"note\": \"x\"}\n",
            "{\"step\": 40, \"total\": 0.9, \"lr\": 1e-4}\n",
            "{\"step\": 50, \"total\": NaN}", // 10: NaN is not JSON
        );
        let log = write(dir.path(), "m.jsonl", text);
        let out = dir.path().join("m.png");
        let summary = plot_metrics(&log, &out).expect("plot");
        assert_eq!(summary.skipped_lines, vec![2, 4, 5, 6, 7, 10]);
        assert_eq!(summary.series, ["total", "lr"]);
        assert_eq!(summary.points, 5);
        assert!(out.exists());
        if let Ok(keep) = std::env::var("FRAM_PLOT_KEEP_SMALL") {
            let _ = std::fs::copy(&out, keep);
        }
    }

    #[test]
    fn split_defaults_to_train_and_series_are_sorted() {
        let m = Metrics::parse(concat!(
            "{\"split\": \"val\", \"step\": 20, \"x\": 3}\n",
            "{\"step\": 10, \"x\": 2}\n",
            "{\"step\": 5, \"x\": 1, \"split\": null}\n",
            "{\"step\": 7.0, \"x\": 4, \"split\": \"test\"}\n",
        ));
        assert!(m.skipped_lines.is_empty());
        let q = &m.quantities[0];
        let splits: Vec<&str> = q.series.iter().map(|s| s.split.as_str()).collect();
        assert_eq!(splits, ["train", "val", "test"]);
        assert_eq!(q.series[0].points, vec![(5, 1.0), (10, 2.0)]);
        assert_eq!(q.series[2].points, vec![(7, 4.0)]);

        let m = Metrics::parse("{\"step\": 1, \"b\": 1, \"total\": 2, \"a\": 3}\n");
        let names: Vec<&str> = m.quantities.iter().map(|q| q.name.as_str()).collect();
        assert_eq!(names, ["total", "b", "a"]);
    }

    #[test]
    fn missing_file_error_names_the_path() {
        let dir = tempfile::tempdir().expect("tempdir");
        let missing = dir.path().join("no_such_metrics.jsonl");
        let err = plot_metrics(&missing, &dir.path().join("x.png")).expect_err("must fail");
        assert!(matches!(err, PlotError::Read { .. }));
        assert_eq!(err.path(), missing);
        assert!(err.to_string().contains("no_such_metrics.jsonl"), "{err}");
        assert!(!dir.path().join("x.png").exists());
    }

    #[test]
    fn empty_file_is_an_error_naming_the_path() {
        let dir = tempfile::tempdir().expect("tempdir");
        for (name, text) in [
            ("empty.jsonl", ""),
            ("blank.jsonl", "\n\n"),
            ("junk.jsonl", "not json\n{\"step\": 1}\n"),
        ] {
            let log = write(dir.path(), name, text);
            let err = plot_metrics(&log, &dir.path().join("x.png")).expect_err("must fail");
            assert!(matches!(err, PlotError::Empty { .. }), "{err}");
            assert!(err.to_string().contains(name), "{err}");
            assert_eq!(err.path(), log);
        }
        let log = dir.path().join("junk.jsonl");
        match plot_metrics(&log, &dir.path().join("x.png")) {
            Err(PlotError::Empty { skipped_lines, .. }) => assert_eq!(skipped_lines, vec![1]),
            other => panic!("unexpected {other:?}"),
        }
    }

    #[test]
    fn unwritable_output_error_names_the_png() {
        let dir = tempfile::tempdir().expect("tempdir");
        let log = write(dir.path(), "m.jsonl", "{\"step\": 1, \"a\": 1}\n");
        let out = dir.path().join("no_dir").join("m.png");
        let err = plot_metrics(&log, &out).expect_err("must fail");
        assert!(matches!(err, PlotError::Write(_)));
        assert_eq!(err.path(), out);
    }

    #[test]
    fn log_scale_only_for_positive_wide_ranges() {
        let q = |vals: &[f64]| Quantity {
            name: "q".into(),
            series: vec![Series {
                split: "train".into(),
                points: vals
                    .iter()
                    .enumerate()
                    .map(|(i, &v)| (i as i64, v))
                    .collect(),
            }],
        };
        assert!(q(&[2.0, 0.1]).log_scale());
        assert!(!q(&[2.0, 0.5]).log_scale());
        assert!(!q(&[2.0, 0.0]).log_scale());
        assert!(!q(&[2.0, -0.1, 0.01]).log_scale());
    }

    #[test]
    fn tick_labels() {
        assert_eq!(format_value(0.5, 0.1), "0.5");
        assert_eq!(format_value(0.25, 0.05), "0.25");
        assert_eq!(format_value(3.0, 1.0), "3");
        assert_eq!(format_value(0.0004, 0.0001), "4e-4");
        assert_eq!(format_value(2.5e-5, 5e-6), "2.5e-5");
        assert_eq!(format_value(1e6, 1e6), "1e6");
        assert_eq!(format_value(0.30000000000000004, 0.1), "0.3");
        assert_eq!(format_value(1e-17, 0.1), "0");
        assert_eq!(format_step(15_000.0, 5_000.0), "15k");
        assert_eq!(format_step(12_500.0, 500.0), "12.5k");
        assert_eq!(format_step(12_500.0, 2_500.0), "12.5k");
        assert_eq!(format_value(1.25, 0.25), "1.25");
        assert_eq!(format_step(500.0, 100.0), "500");
        assert_eq!(format_step(2e7, 1e7), "20M");
        assert_eq!(format_step(1.5e6, 5e5), "1.5M");
        assert_eq!(format_step(-0.0, 5.0), "0");
        let t = linear_ticks(0.0, 1.0, 5.0, false);
        let labels: Vec<&str> = t.iter().map(|t| t.label.as_str()).collect();
        assert_eq!(labels, ["0", "0.2", "0.4", "0.6", "0.8", "1.0"]);
        assert_eq!(next_step(1.0), 2.0);
        assert_eq!(next_step(2.0), 5.0);
        assert_eq!(next_step(5.0), 10.0);
        assert_eq!(nice_step(2.26), 2.0);
        assert_eq!(nice_step(0.04), 0.05);
    }

    #[test]
    fn single_point_and_constant_series_render() {
        let dir = tempfile::tempdir().expect("tempdir");
        let log = write(
            dir.path(),
            "m.jsonl",
            "{\"step\": 3, \"a\": 1.0, \"b\": 0.0}\n{\"step\": 3, \"split\": \"val\", \"a\": 1.0}\n",
        );
        let out = dir.path().join("m.png");
        let s = plot_metrics(&log, &out).expect("plot");
        assert_eq!(s.points, 3);
        let img = image::open(&out).expect("open").to_rgb8();
        assert!(img.pixels().any(|p| *p == split_color("val", 1)));
    }
}

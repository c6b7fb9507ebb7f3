//! Label preview pictures: the label points of one frame drawn on the upright frame of every
//! view, side by side (used by `fram-label --preview` and `fram-label inspect`).
use std::path::{Path, PathBuf};

use image::{Rgb, RgbImage};

use crate::data::labels_file::{DemoLabels, LabelHeader};
use crate::data::DemoSource;
use crate::geometry::layout::POINT_DIM;
use crate::label::job::JobError;
use crate::util::PathIoError;
use crate::viz::{render_panel, side_by_side, Panel, Style, TrajPoint};

/// Render frame `t` of a labelled demo: one panel per view, side by side.
pub fn render_frame(
    src: &dyn DemoSource,
    labels: &DemoLabels,
    header: &LabelHeader,
    t: usize,
) -> Result<RgbImage, JobError> {
    let k = header.k;
    let mut panels = Vec::with_capacity(header.views.len());
    for (v, view) in header.views.iter().enumerate() {
        let image = src.read_frame(&labels.name, view, t)?;
        let pts = &labels.views[v].points[t * k * POINT_DIM..(t + 1) * k * POINT_DIM];
        let valid = &labels.views[v].valid[t * k..(t + 1) * k];
        let points = (0..k)
            .map(|i| TrajPoint {
                u: pts[i * POINT_DIM],
                v: pts[i * POINT_DIM + 1],
                valid: valid[i] == 1,
            })
            .collect();
        let axes = Some([[pts[3], pts[4]], [pts[5], pts[6]], [pts[7], pts[8]]]);
        let title = format!(
            "{view}  {}  t={t}  e={}  d0={:.3}m",
            labels.name,
            labels.interval_end.get(t).copied().unwrap_or(-1),
            pts[2]
        );
        panels.push(render_panel(
            &Panel {
                image: &image,
                title,
                points,
                axes,
            },
            &Style::default(),
        ));
    }
    Ok(side_by_side(&panels, 8, Rgb([24, 24, 24])))
}

/// Frames (demo index, t) for `n` previews spread evenly over all frames of all demos.
pub fn preview_frames(labelled: &[DemoLabels], n: usize) -> Vec<(usize, usize)> {
    let total: usize = labelled.iter().map(|d| d.frames).sum();
    if n == 0 || total == 0 {
        return Vec::new();
    }
    let mut out: Vec<(usize, usize)> = (0..n.min(total))
        .map(|i| {
            let mut g = (2 * i + 1) * total / (2 * n.min(total));
            let mut d = 0;
            while g >= labelled[d].frames {
                g -= labelled[d].frames;
                d += 1;
            }
            (d, g)
        })
        .collect();
    out.dedup();
    out
}

/// Write `n` preview pictures of a labelled file to `out_dir/previews/<stem>/`. On failure the
/// pictures already written for this file are removed.
pub fn write_previews(
    src: &dyn DemoSource,
    labelled: &[DemoLabels],
    header: &LabelHeader,
    out_dir: &Path,
    n: usize,
) -> Result<Vec<PathBuf>, JobError> {
    let frames = preview_frames(labelled, n);
    if frames.is_empty() {
        return Ok(Vec::new());
    }
    let stem = header
        .source
        .strip_suffix(".hdf5")
        .unwrap_or(&header.source)
        .to_owned();
    let dir = out_dir.join("previews").join(stem);
    std::fs::create_dir_all(&dir).map_err(|e| JobError::from(PathIoError::at(&dir)(e)))?;
    let mut written = Vec::new();
    for (d, t) in frames {
        let demo = &labelled[d];
        let path = dir.join(format!("{}_t{t:04}.png", demo.name));
        let r = render_frame(src, demo, header, t)
            .and_then(|img| crate::viz::save_png(&img, &path).map_err(JobError::from));
        if let Err(e) = r {
            for p in &written {
                let _ = std::fs::remove_file(p);
            }
            return Err(e);
        }
        written.push(path);
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn demo(frames: usize) -> DemoLabels {
        DemoLabels {
            name: "d".into(),
            frames,
            views: vec![],
            state: vec![],
            interval_end: vec![],
        }
    }

    #[test]
    fn preview_frames_spread_over_demos() {
        let l = vec![demo(10), demo(10)];
        assert_eq!(preview_frames(&l, 2), vec![(0, 5), (1, 5)]);
        assert_eq!(preview_frames(&l, 0), vec![]);
        let f = preview_frames(&l, 100);
        assert_eq!(f.len(), 20);
        assert!(f.iter().all(|(d, t)| *d < 2 && *t < 10));
    }
}

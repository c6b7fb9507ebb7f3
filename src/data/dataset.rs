//! The training dataset: demo files with their `.labels.hdf5`, indexed by (file, demo, t); a
//! train/validation split by episode per task (per demo file); a seeded epoch order; and batches
//! assembled in parallel with augmentation. Two kinds of demo file are read: LIBERO's own (no
//! `data@format`; 7-D actions, the instruction from the task's BDDL name) and real-robot files of
//! `fram-label mcap` ([`crate::data::robot_demos::FORMAT`]; `[T, 7A]` actions, the stored
//! `language_instruction`). The state (10 per arm) comes from the label file in both cases, and
//! both are read through [`DemoSource`].
//! Actions and labels are held in memory (~1.3 kB a frame for LIBERO); pixels are read on demand,
//! one frame at a time, so the data need not fit in memory.
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use crate::data::augment::{self, AugmentConfig};
use crate::data::batch::{action_chunk, image_to_chw, BatchData};
use crate::data::demo_source::{open_demo_file, DemoActions, DemoSource};
use crate::data::files::{combine_hashes, output_path};
use crate::data::labels_file::{staleness, DemoLabels, LabelReader};
use crate::data::libero::DataError;
use crate::geometry::layout::POINT_DIM;
use crate::model::normalize::Normalization;
use crate::util::rng::SplitMix64;

/// Why a dataset cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error(transparent)]
    Data(#[from] DataError),
    /// The label file does not match its demo file (or the model); `rerun` says how to remake it.
    #[error("{labels}: {reason}; re-run {rerun}")]
    Stale {
        labels: String,
        reason: String,
        rerun: String,
    },
    #[error("{0}")]
    Invalid(String),
}

/// One demo file with its label file (in `labels_dir`, else beside it), every check of
/// [`Dataset::open`] applied.
fn open_source(
    path: &Path,
    labels_dir: Option<&Path>,
    expect: &Expect,
    val_per_task: usize,
) -> Result<Source, DatasetError> {
    let file = open_demo_file(path).map_err(|e| match e {
        DataError::UnknownFormat { .. } => DatasetError::Invalid(e.to_string()),
        e => e.into(),
    })?;
    let dir = labels_dir
        .map(Path::to_path_buf)
        .unwrap_or_else(|| path.parent().unwrap_or(Path::new(".")).to_path_buf());
    let lpath = output_path(&dir, path);
    let rerun = file.relabel_hint(&dir);
    let stale = |reason: String| DatasetError::Stale {
        labels: lpath.display().to_string(),
        reason,
        rerun: rerun.clone(),
    };
    if !lpath.is_file() {
        return Err(stale("label file not found".into()));
    }
    let reader = LabelReader::open(&lpath)?;
    let h = reader.header().clone();
    if h.k != expect.k || h.h != expect.horizon {
        return Err(stale(format!(
            "labels have K={}, H={}; the model needs K={}, H={}",
            h.k, h.h, expect.k, expect.horizon
        )));
    }
    if h.views != expect.views {
        return Err(stale(format!(
            "labels are for views {:?}; the model has {:?}",
            h.views, expect.views
        )));
    }
    let names = file.demo_names();
    if names.len() <= val_per_task {
        return Err(DatasetError::Invalid(format!(
            "{}: {} demos cannot give {val_per_task} validation demos and still train (lower train.val_episodes_per_task)",
            path.display(),
            names.len()
        )));
    }
    let mut demos = Vec::with_capacity(names.len());
    let mut hashes = Vec::with_capacity(names.len());
    for n in &names {
        let DemoActions {
            actions,
            width: cols,
            pose_hash: hash,
            offset: action_offset,
        } = file.actions(n)?;
        let frames = actions.len() / cols;
        if cols != expect.action_dim || frames == 0 {
            return Err(DatasetError::Invalid(format!(
                "{}: data/{n}/actions are not {}-D (found {cols} columns; the model's action_dim is {})",
                path.display(),
                expect.action_dim,
                expect.action_dim
            )));
        }
        let labels = reader.read_demo(n)?;
        if labels.frames != frames {
            return Err(stale(format!(
                "{n} has {} labelled frames but {frames} in the demo file",
                labels.frames
            )));
        }
        let width = labels.state.len() / labels.frames.max(1);
        if width != expect.state_dim {
            return Err(DatasetError::Invalid(format!(
                "{}: data/{n}: labels carry a {width}-D state; the model expects {} (state_dim)",
                lpath.display(),
                expect.state_dim
            )));
        }
        hashes.push(hash);
        demos.push(Demo {
            name: n.clone(),
            frames,
            actions,
            action_dim: cols,
            action_offset,
            labels,
        });
    }
    if let Some(reason) = staleness(&h, path, Some(combine_hashes(&hashes)))? {
        return Err(stale(reason));
    }
    Ok(Source {
        instruction: file.instruction()?,
        file,
        demos,
    })
}

/// What a batch needs of one demo.
struct Demo {
    name: String,
    frames: usize,
    /// Flat `[T, action_dim]`, row-major.
    actions: Vec<f64>,
    action_dim: usize,
    /// 1 when `obs[t]` was recorded after `actions[t]` (official LIBERO files): frame t's chunk
    /// starts at `actions[t + 1]` and the last frame is not a sample.
    action_offset: usize,
    labels: DemoLabels,
}

struct Source {
    file: Box<dyn DemoSource>,
    instruction: String,
    demos: Vec<Demo>,
}

/// One assembled sample's arrays (see [`BatchData`] for the layouts).
struct SampleArrays {
    images: Vec<f32>,
    state: Vec<f32>,
    actions: Vec<f32>,
    mask: Vec<f32>,
    traj: Vec<f32>,
    valid: Vec<f32>,
}

/// One sample: source file, demo, frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SampleRef {
    pub source: u32,
    pub demo: u32,
    pub t: u32,
}

/// What the model needs to know to check the data against its config.
pub struct Expect<'a> {
    pub k: usize,
    pub horizon: usize,
    pub views: &'a [String],
    pub action_dim: usize,
    pub state_dim: usize,
}

impl<'a> Expect<'a> {
    /// What a model of `cfg` needs of its data.
    pub fn of(cfg: &'a crate::model::FramConfig) -> Self {
        Self {
            k: cfg.k,
            horizon: cfg.horizon,
            views: &cfg.views,
            action_dim: cfg.action_dim,
            state_dim: cfg.state_dim,
        }
    }
}

/// Demo files, their labels and the train/validation split.
pub struct Dataset {
    sources: Vec<Source>,
    train: Vec<SampleRef>,
    val: Vec<SampleRef>,
    k: usize,
    horizon: usize,
    views: usize,
    view_names: Vec<String>,
    state_dim: usize,
    action_dim: usize,
    norm: Normalization,
    native_size: Option<usize>,
}

/// Expand files and directories into demo files (as `fram-label` does).
pub fn demo_files(paths: &[PathBuf]) -> Result<Vec<PathBuf>, DatasetError> {
    crate::data::files::collect_inputs(paths).map_err(|e| DatasetError::Invalid(e.to_string()))
}

impl Dataset {
    /// Open every demo file with its label file (in `labels_dir`, else beside the demo file),
    /// refusing stale labels, labels made with another K, H, view list or state width, and actions
    /// of another width than the model's; hold out the last `val_per_task` demos of every file
    /// for validation.
    pub fn open(
        demos: &[PathBuf],
        labels_dir: Option<&Path>,
        expect: &Expect,
        val_per_task: usize,
    ) -> Result<Self, DatasetError> {
        let files = demo_files(demos)?;
        let mut sources = Vec::with_capacity(files.len());
        let (mut train, mut val) = (Vec::new(), Vec::new());
        for (si, path) in files.iter().enumerate() {
            let source = open_source(path, labels_dir, expect, val_per_task)?;
            let n_train = source.demos.len() - val_per_task;
            for (di, d) in source.demos.iter().enumerate() {
                let dest = if di < n_train { &mut train } else { &mut val };
                for t in 0..d.frames.saturating_sub(d.action_offset) {
                    dest.push(SampleRef {
                        source: si as u32,
                        demo: di as u32,
                        t: t as u32,
                    });
                }
            }
            sources.push(source);
        }
        let norm = normalization_of(&sources, &train, expect);
        let native_size = native_image_size(&sources, expect.views)?;
        Ok(Self {
            sources,
            train,
            val,
            norm,
            native_size,
            k: expect.k,
            horizon: expect.horizon,
            views: expect.views.len(),
            view_names: expect.views.to_vec(),
            state_dim: expect.state_dim,
            action_dim: expect.action_dim,
        })
    }

    /// Per-dimension action and state statistics of the training split (see
    /// [`crate::model::Normalization`]).
    pub fn normalization(&self) -> &Normalization {
        &self.norm
    }

    /// The side of the stored images, when every file and view has the same square size
    /// (`None` for mixed sizes).
    pub fn native_image_size(&self) -> Option<usize> {
        self.native_size
    }

    /// Normalises a [`Dataset::batch`] in place by [`Dataset::normalization`]: the state and the
    /// valid action steps (padded steps stay 0). What the model trains on.
    pub fn normalize_batch(&self, b: &mut BatchData) {
        self.norm.state.normalize(&mut b.state);
        let da = b.action_dim;
        for (row, m) in b.actions.chunks_mut(da).zip(&b.action_mask) {
            if *m > 0.0 {
                self.norm.action.normalize(row);
            }
        }
    }

    pub fn train_samples(&self) -> &[SampleRef] {
        &self.train
    }

    pub fn val_samples(&self) -> &[SampleRef] {
        &self.val
    }

    /// The instruction of a sample (its task's language).
    pub fn instruction(&self, s: SampleRef) -> &str {
        &self.sources[s.source as usize].instruction
    }

    /// Training sample order of an epoch: a seeded permutation (Fisher–Yates).
    pub fn epoch_order(&self, seed: u64, epoch: u64) -> Vec<u32> {
        let n = self.train.len();
        let mut order: Vec<u32> = (0..n as u32).collect();
        let mut rng = SplitMix64::new(seed ^ epoch.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0x5EED);
        for i in (1..n).rev() {
            let j = (rng.next_u64() % (i as u64 + 1)) as usize;
            order.swap(i, j);
        }
        order
    }

    /// Assemble a batch at `size` px. With `augment`, each sample's draws come from a generator
    /// seeded by (`seed`, the sample's position `salt + i`), so a batch is reproducible.
    pub fn batch(
        &self,
        samples: &[SampleRef],
        size: usize,
        augment: Option<(&AugmentConfig, u64)>,
        salt: u64,
    ) -> Result<BatchData, DatasetError> {
        let (k, hz, nv, sd) = (self.k, self.horizon, self.views, self.state_dim);
        let per: Vec<SampleArrays> = samples
            .par_iter()
            .enumerate()
            .map(|(i, s)| -> Result<_, DatasetError> {
                let src = &self.sources[s.source as usize];
                let d = &src.demos[s.demo as usize];
                let t = s.t as usize;
                let name = &d.name;
                let mut images = Vec::with_capacity(nv * 3 * size * size);
                let mut traj = Vec::with_capacity(nv * k * POINT_DIM);
                let mut valid = Vec::with_capacity(nv * k);
                let mut rng = augment.map(|(_, seed)| {
                    SplitMix64::new(seed ^ (salt + i as u64).wrapping_mul(0xD1B5_4A32_D192_ED03))
                });
                for (v, view) in self.view_names.iter().enumerate() {
                    let mut img = image_to_chw(&src.file.read_frame(name, view, t)?, size);
                    let mut pts = d.labels.views[v].points
                        [t * k * POINT_DIM..(t + 1) * k * POINT_DIM]
                        .to_vec();
                    if let (Some((cfg, _)), Some(r)) = (augment, rng.as_mut()) {
                        let a = augment::draw(cfg, &mut || r.uniform());
                        augment::apply(&mut img, size, &mut pts, &a);
                    }
                    images.extend(img);
                    traj.extend(pts);
                    valid.extend(
                        d.labels.views[v].valid[t * k..(t + 1) * k]
                            .iter()
                            .map(|m| f32::from(*m)),
                    );
                }
                let state = d.labels.state[t * sd..(t + 1) * sd].to_vec();
                let (actions, mask) =
                    action_chunk(&d.actions, d.action_dim, t + d.action_offset, hz);
                Ok(SampleArrays {
                    images,
                    state,
                    actions,
                    mask,
                    traj,
                    valid,
                })
            })
            .collect::<Result<_, _>>()?;
        let mut b = BatchData::with_sizes(samples.len(), nv, size, hz, k, self.action_dim);
        for s in per {
            b.images.extend(s.images);
            b.state.extend(s.state);
            b.actions.extend(s.actions);
            b.action_mask.extend(s.mask);
            b.traj.extend(s.traj);
            b.traj_valid.extend(s.valid);
        }
        Ok(b)
    }
}

/// Statistics over the frames of the training split.
fn normalization_of(sources: &[Source], train: &[SampleRef], expect: &Expect) -> Normalization {
    let (da, sd) = (expect.action_dim, expect.state_dim);
    let mut states: Vec<f64> = Vec::with_capacity(train.len() * sd);
    let mut actions: Vec<&[f64]> = Vec::with_capacity(train.len());
    for s in train {
        let d = &sources[s.source as usize].demos[s.demo as usize];
        let t = s.t as usize;
        let ta = t + d.action_offset;
        actions.push(&d.actions[ta * da..(ta + 1) * da]);
        states.extend(
            d.labels.state[t * sd..(t + 1) * sd]
                .iter()
                .map(|x| f64::from(*x)),
        );
    }
    Normalization::from_data(actions.into_iter(), da, states.chunks(sd.max(1)), sd)
}

/// The common square image side of every file's first demo and view, if there is one.
fn native_image_size(sources: &[Source], views: &[String]) -> Result<Option<usize>, DatasetError> {
    let mut size = None;
    for src in sources {
        let Some(d) = src.demos.first() else { continue };
        for v in views {
            let (h, w) = src.file.image_size(&d.name, v)?;
            if h != w || size.is_some_and(|s| s != h) {
                return Ok(None);
            }
            size = Some(h);
        }
    }
    Ok(size)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::labels_file::{source_stats, LabelHeader, LabelWriter, ViewLabels, FORMAT};
    use crate::data::robot_demos::{FileInfo, RobotDemo, RobotDemosWriter};

    const VIEWS: [&str; 2] = ["left_wrist", "right_wrist"];
    const K: usize = 3;
    const H: usize = 4;
    const S: usize = 8;

    /// Action (row `t`, column `c`) of robot demo `d`.
    fn action(d: usize, t: usize, c: usize) -> f64 {
        (1000 * d + 100 * t + c) as f64 / 8.0
    }

    /// State (row `t`, column `c`) of robot demo `d`.
    fn state(d: usize, t: usize, c: usize) -> f32 {
        (1000 * d + 100 * t + c) as f32 / -4.0
    }

    /// A dual-arm robot demo file `dir/rec.hdf5` of 3 demos (3, 4 and 5 frames), 8×8 images whose
    /// red channel is the frame index and green the view index.
    fn robot_file(dir: &Path) -> PathBuf {
        let path = dir.join("rec.hdf5");
        let info = FileInfo {
            instruction: "stack the three cups in order".into(),
            views: VIEWS.iter().map(|v| v.to_string()).collect(),
            source: "rec.mcap".into(),
            source_path: "/recordings/rec.mcap".into(),
            layout: String::new(),
            image_size: S,
        };
        let mut w = RobotDemosWriter::create(&path, &info).unwrap();
        for (d, t) in [3usize, 4, 5].into_iter().enumerate() {
            let demo = RobotDemo {
                name: format!("demo_{d}"),
                timestamps_ns: (0..t as i64).map(|i| i * 33_000_000).collect(),
                actions: (0..t)
                    .flat_map(|i| (0..14).map(move |c| action(d, i, c)))
                    .collect(),
                joint_states: (0..t * 12).map(|i| i as f64 * 0.01 + d as f64).collect(),
                gripper_closed: (0..t * 2).map(|i| (i % 2) as u8).collect(),
            };
            let di = w.add_demo(&demo).unwrap();
            for v in 0..2 {
                for i in 0..t {
                    let img = image::RgbImage::from_pixel(
                        S as u32,
                        S as u32,
                        image::Rgb([i as u8, v as u8, 7]),
                    );
                    w.write_image(di, v, i, &img).unwrap();
                }
            }
        }
        w.finish().unwrap();
        path
    }

    /// Labels of `demos` (`out/rec.labels.hdf5`) with a `width`-D state and the given pose hash
    /// (the demo file's own where `None`).
    fn robot_labels(demos: &Path, out: &Path, width: usize, hash: Option<u64>) {
        let file = crate::data::robot_demos::RobotDemosFile::open(demos).unwrap();
        let names = file.demo_names();
        let hash = hash.unwrap_or_else(|| {
            let hashes: Vec<u64> = names
                .iter()
                .map(|n| file.actions(n).unwrap().pose_hash)
                .collect();
            combine_hashes(&hashes)
        });
        let (bytes, mtime) = source_stats(demos).unwrap();
        let header = LabelHeader {
            format: FORMAT.into(),
            k: K,
            h: H,
            axis_length: 0.05,
            views: VIEWS.iter().map(|v| v.to_string()).collect(),
            image_convention: "upright".into(),
            source: "rec.hdf5".into(),
            source_path: demos.display().to_string(),
            source_bytes: bytes,
            source_mtime: mtime,
            source_pose_hash: format!("{hash:016x}"),
            d_min: 0.02,
            max_off_axis_deg: 80.0,
            knot_spacing: 4.0,
            generator: "test".into(),
        };
        let mut w = LabelWriter::create(&output_path(out, demos), &header).unwrap();
        for (d, n) in names.iter().enumerate() {
            let t = file.actions(n).unwrap().actions.len() / 14;
            let view = |v: usize| ViewLabels {
                points: (0..t * K * 9)
                    .map(|i| (i + 100 * v) as f32 * 0.01)
                    .collect(),
                valid: (0..t * K).map(|i| (i % 2) as u8).collect(),
            };
            w.write_demo(&DemoLabels {
                name: n.clone(),
                frames: t,
                views: vec![view(0), view(1)],
                state: (0..t)
                    .flat_map(|i| (0..width).map(move |c| state(d, i, c)))
                    .collect(),
                interval_end: (0..t as i32).map(|i| (i + 2).min(t as i32 - 1)).collect(),
            })
            .unwrap();
        }
        w.finish().unwrap();
    }

    fn open(
        demos: &Path,
        labels: &Path,
        action_dim: usize,
        state_dim: usize,
    ) -> Result<Dataset, DatasetError> {
        let views: Vec<String> = VIEWS.iter().map(|v| v.to_string()).collect();
        Dataset::open(
            &[demos.to_path_buf()],
            Some(labels),
            &Expect {
                k: K,
                horizon: H,
                views: &views,
                action_dim,
                state_dim,
            },
            1,
        )
    }

    #[test]
    fn robot_demo_files_train_with_any_width() {
        let dir = tempfile::tempdir().unwrap();
        let demos = robot_file(dir.path());
        let labels = dir.path().join("labels");
        std::fs::create_dir(&labels).unwrap();
        robot_labels(&demos, &labels, 20, None);

        let ds = open(&demos, &labels, 14, 20).unwrap();
        // Demos of 3 and 4 frames train, the last (5 frames) validates.
        assert_eq!(ds.train_samples().len(), 7);
        assert_eq!(ds.val_samples().len(), 5);
        assert_eq!(
            ds.val_samples()[0],
            SampleRef {
                source: 0,
                demo: 2,
                t: 0
            }
        );
        let s0 = SampleRef {
            source: 0,
            demo: 0,
            t: 2,
        };
        let s1 = SampleRef {
            source: 0,
            demo: 1,
            t: 0,
        };
        assert_eq!(ds.instruction(s0), "stack the three cups in order");

        let b = ds.batch(&[s0, s1], S, None, 0).unwrap();
        assert_eq!((b.batch, b.views, b.horizon, b.k), (2, 2, H, K));
        assert_eq!(b.action_dim, 14);
        assert_eq!(b.images.len(), 2 * 2 * 3 * S * S);
        assert_eq!(b.state.len(), 2 * 20);
        assert_eq!(b.actions.len(), 2 * H * 14);
        assert_eq!(b.action_mask, [1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0]);
        assert_eq!(b.traj.len(), 2 * 2 * K * 9);
        assert_eq!(b.traj_valid.len(), 2 * 2 * K);
        let want_state: Vec<f32> = [(0, 2), (1, 0)]
            .iter()
            .flat_map(|&(d, t)| (0..20).map(move |c| state(d, t, c)))
            .collect();
        assert_eq!(b.state, want_state);
        // Sample 0: frame 2 of demo 0, then three padded steps.
        let a0: Vec<f32> = (0..14).map(|c| action(0, 2, c) as f32).collect();
        assert_eq!(b.actions[..14], a0[..]);
        assert!(b.actions[14..H * 14].iter().all(|x| *x == 0.0));
        // Sample 1: frames 0..4 of demo 1.
        let a1: Vec<f32> = (0..H)
            .flat_map(|t| (0..14).map(move |c| action(1, t, c) as f32))
            .collect();
        assert_eq!(b.actions[H * 14..], a1[..]);
        // Images: (B, V, 3, S, S); red = frame index / 255, green = view index / 255.
        let px = |bi: usize, v: usize, c: usize| b.images[((bi * 2 + v) * 3 + c) * S * S];
        assert_eq!(px(0, 0, 0), 2.0 / 255.0);
        assert_eq!(px(0, 1, 1), 1.0 / 255.0);
        assert_eq!(px(1, 0, 0), 0.0);

        // The model's widths must match the data's.
        let err = open(&demos, &labels, 14, 10).err().unwrap().to_string();
        let lpath = output_path(&labels, &demos);
        assert_eq!(
            err,
            format!(
                "{}: data/demo_0: labels carry a 20-D state; the model expects 10 (state_dim)",
                lpath.display()
            )
        );
        let err = open(&demos, &labels, 7, 20).err().unwrap().to_string();
        assert!(err.contains("data/demo_0/actions are not 7-D"), "{err}");
        assert!(err.contains("found 14 columns"), "{err}");
    }

    #[test]
    fn stale_robot_labels_name_fram_label_mcap() {
        let dir = tempfile::tempdir().unwrap();
        let demos = robot_file(dir.path());
        robot_labels(&demos, dir.path(), 20, Some(0x1234));
        let err = open(&demos, dir.path(), 14, 20).err().unwrap();
        assert!(matches!(err, DatasetError::Stale { .. }));
        let err = err.to_string();
        assert!(err.contains("pose data changed"), "{err}");
        assert!(
            err.ends_with("; re-run `fram-label mcap` on the recording it came from"),
            "{err}"
        );
        std::fs::remove_file(output_path(dir.path(), &demos)).unwrap();
        let err = open(&demos, dir.path(), 14, 20).err().unwrap().to_string();
        assert!(
            err.contains("label file not found; re-run `fram-label mcap`"),
            "{err}"
        );
    }

    #[test]
    fn unknown_demo_file_formats_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("odd.hdf5");
        {
            let f = hdf5::File::create(&path).unwrap();
            let data = f.create_group("data").unwrap();
            crate::data::labels_file::put_str(
                &data,
                &crate::data::libero::Ctx::new(&path),
                "format",
                "other-demos/2",
            )
            .unwrap();
        }
        let err = open(&path, dir.path(), 14, 20).err().unwrap();
        assert!(matches!(err, DatasetError::Invalid(_)));
        let err = err.to_string();
        assert!(
            err.starts_with(&format!(
                "{}: unknown demo file format \"other-demos/2\"",
                path.display()
            )),
            "{err}"
        );
    }
}

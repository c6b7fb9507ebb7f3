//! Training data of real-robot recordings (`fram-label mcap`): an HDF5 file in LIBERO's layout,
//! written by [`RobotDemosWriter`] and read by [`RobotDemosFile`], the
//! [`DemoSource`](super::demo_source::DemoSource) that the trainer, the label previews and
//! `fram-label inspect` take it through. One demo per continuous segment of a recording; A arms, each with
//! its own wrist view.
//!
//! Layout (`format = "fram-robot-demos/1"`):
//! - `data` attrs: `format`, `macros_image_convention = "opencv"` (images stored upright, row 0 at
//!   the top), `problem_info` (JSON with `language_instruction`), `views` (JSON list, arm order),
//!   `source` / `source_path` (the recording), `layout` (the recording layout TOML),
//!   `generator`, `num_demos`, `total`.
//! - `data/demo_N` attrs: `num_samples`, `start_time_ns`, `end_time_ns` (recording clock).
//! - `data/demo_N/actions` f64 `[T, 7A]`: per arm the TCP translation to the next frame (3, base
//!   frame), the rotation to the next frame as axis-angle (3) and the gripper command ±1.
//! - `data/demo_N/obs/joint_states` f64 `[T, 6A]`, `obs/gripper_closed` u8 `[T, A]`,
//!   `obs/timestamps_ns` i64 `[T]`, `obs/<view>_rgb` u8 `[T, S, S, 3]` (one chunk per frame).
//!
//! The 10-D-per-arm state s_t lives in the label file, as for LIBERO. The file is built under a
//! temporary name and renamed into place by [`RobotDemosWriter::finish`]; an existing file is
//! never overwritten, and a writer dropped unfinished leaves nothing behind.
use std::path::{Path, PathBuf};

use hdf5::{Dataset, Group};

use super::demo_source::{DemoActions, DemoSource};
use super::labels_file::{put_attr, put_dataset, put_str, TempH5File};
use super::libero::{Ctx, DataError, LiberoFile};

/// Value of the `data` attribute `format`.
pub const FORMAT: &str = "fram-robot-demos/1";
/// Action floats per arm.
pub const ACTION_PER_ARM: usize = 7;
/// Joints per arm.
pub const JOINTS_PER_ARM: usize = 6;

/// One S×S RGB frame as its stored HDF5 chunk: the zlib stream of HDF5's deflate filter.
#[derive(Debug, Clone)]
pub struct CompressedFrame {
    /// (width, height) of the frame.
    dims: (u32, u32),
    zlib: Vec<u8>,
}

/// Compresses a square RGB frame into its stored chunk, at the level of the image datasets
/// (deflate 1). Pure, so frames can be compressed in parallel; [`RobotDemosWriter::write_frame`]
/// stores the result.
pub fn compress_frame(img: &image::RgbImage) -> CompressedFrame {
    thread_local! {
        /// Each thread's compressor, reset between frames: a fresh one allocates and clears
        /// its window and hash tables (about 300 KB) for every 150 KB frame.
        static ZLIB: std::cell::RefCell<flate2::Compress> =
            std::cell::RefCell::new(flate2::Compress::new(flate2::Compression::new(DEFLATE_LEVEL), true));
    }
    let raw = img.as_raw();
    let mut zlib = Vec::with_capacity(raw.len() / 2 + 64);
    ZLIB.with(|z| {
        let mut z = z.borrow_mut();
        z.reset();
        loop {
            let before = z.total_in() as usize;
            let status = z
                .compress_vec(&raw[before..], &mut zlib, flate2::FlushCompress::Finish)
                .expect("compressing into memory cannot fail");
            if status == flate2::Status::StreamEnd {
                break;
            }
            zlib.reserve(zlib.capacity().max(4096));
        }
    });
    CompressedFrame {
        dims: img.dimensions(),
        zlib,
    }
}

/// The deflate level of the image datasets.
const DEFLATE_LEVEL: u32 = 1;

/// FNV-1a 64 over the little-endian bytes of `actions` then `joint_states` (both row-major): the
/// per-demo hash whose combination (by [`crate::data::files::combine_hashes`], as for LIBERO files)
/// is a robot label file's `source_pose_hash`.
pub fn demo_hash(actions: &[f64], joint_states: &[f64]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for x in actions.iter().chain(joint_states) {
        for b in x.to_le_bytes() {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    }
    h
}

/// A robot demo file opened for reading.
#[derive(Debug)]
pub struct RobotDemosFile {
    /// The HDF5 reader of LIBERO's layout, which this file shares.
    file: LiberoFile,
}

impl RobotDemosFile {
    /// Opens robot demo file `path` read-only; a file of another `data@format` (or none: a
    /// LIBERO file) is refused.
    pub fn open(path: &Path) -> Result<Self, DataError> {
        let file = LiberoFile::open_any(path)?;
        match file.format()? {
            Some(f) if f == FORMAT => Ok(Self { file }),
            other => Err(DataError::OtherKind {
                file: path.display().to_string(),
                format: other.unwrap_or_else(|| "LIBERO".into()),
                expected: "a robot demo file (fram-robot-demos/1)",
                hint: "`fram-label mcap` writes robot demo files from recordings",
            }),
        }
    }

    /// A file [`LiberoFile::open_any`] opened and whose format was checked.
    pub(crate) fn from_opened(file: LiberoFile) -> Self {
        Self { file }
    }

    /// `data@format`, as stored.
    pub fn format(&self) -> Result<Option<String>, DataError> {
        self.file.format()
    }

    /// `language_instruction` of `data@problem_info`.
    pub fn language_instruction(&self) -> Result<String, DataError> {
        self.file.language_instruction()
    }

    /// A 2-D float dataset `data/<demo>/<name>` (`actions`, `obs/joint_states`, …) as f64,
    /// row-major, with its column count.
    pub fn read_matrix(&self, demo: &str, name: &str) -> Result<(Vec<f64>, usize), DataError> {
        self.file.read_matrix(demo, name)
    }
}

impl DemoSource for RobotDemosFile {
    fn path(&self) -> &Path {
        self.file.path()
    }

    fn demo_names(&self) -> Vec<String> {
        self.file.demo_names()
    }

    /// `language_instruction` of `data@problem_info`.
    fn instruction(&self) -> Result<String, DataError> {
        self.language_instruction()
    }

    /// `actions` (`7A` wide) and the per-demo hash (`demo_hash` of `actions` and
    /// `obs/joint_states`); each dataset is read once. Observations precede their actions.
    fn actions(&self, demo: &str) -> Result<DemoActions, DataError> {
        let (actions, width) = self.file.read_matrix(demo, "actions")?;
        let (j, _) = self.file.read_matrix(demo, "obs/joint_states")?;
        Ok(DemoActions {
            pose_hash: demo_hash(&actions, &j),
            actions,
            width,
            offset: 0,
        })
    }

    fn image_size(&self, demo: &str, view: &str) -> Result<(usize, usize), DataError> {
        self.file.image_size(demo, view)
    }

    fn read_frame(&self, demo: &str, view: &str, t: usize) -> Result<image::RgbImage, DataError> {
        self.file.read_frame(demo, view, t)
    }

    fn relabel_hint(&self, _labels_dir: &Path) -> String {
        "`fram-label mcap` on the recording it came from".to_string()
    }
}

/// The file-level `data` attributes.
#[derive(Debug, Clone, PartialEq)]
pub struct FileInfo {
    pub instruction: String,
    /// View names in arm order.
    pub views: Vec<String>,
    pub source: String,
    pub source_path: String,
    pub layout: String,
    /// Side S of the square images.
    pub image_size: usize,
}

/// One demo's non-image data.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotDemo {
    pub name: String,
    /// `[T]`, recording clock (ns).
    pub timestamps_ns: Vec<i64>,
    /// `[T, 7A]` row-major.
    pub actions: Vec<f64>,
    /// `[T, 6A]` row-major.
    pub joint_states: Vec<f64>,
    /// `[T, A]` row-major, 1 = closed.
    pub gripper_closed: Vec<u8>,
}

impl RobotDemo {
    pub fn frames(&self) -> usize {
        self.timestamps_ns.len()
    }
}

struct OpenDemo {
    name: String,
    frames: usize,
    /// One image dataset per view.
    images: Vec<Dataset>,
    /// Frames written per view.
    written: Vec<Vec<bool>>,
}

/// Builds a robot demo file under a temporary name next to the final path.
pub struct RobotDemosWriter {
    info: FileInfo,
    demos: Vec<OpenDemo>,
    total: usize,
    /// Last: dropped after the image datasets that live in it.
    h5: TempH5File,
}

impl RobotDemosWriter {
    /// Starts a new file. Refuses an existing path.
    pub fn create(final_path: &Path, info: &FileInfo) -> Result<Self, DataError> {
        let ctx = Ctx::new(final_path);
        if final_path.exists() {
            return Err(ctx.invalid(
                "/",
                "already exists; choose another --out (fram-label never overwrites demo files)",
            ));
        }
        if info.views.is_empty() || info.image_size == 0 {
            return Err(ctx.invalid("/", "a robot demo file needs at least one view and S > 0"));
        }
        let w = Self {
            h5: TempH5File::create(final_path)?,
            info: info.clone(),
            demos: Vec::new(),
            total: 0,
        };
        let data =
            w.h5.file()?
                .create_group("data")
                .map_err(|e| w.h5.ctx().h5("data", e))?;
        let problem = serde_json::json!({ "language_instruction": info.instruction }).to_string();
        let views = serde_json::Value::from(info.views.clone()).to_string();
        for (k, v) in [
            ("format", FORMAT),
            ("macros_image_convention", "opencv"),
            ("problem_info", problem.as_str()),
            ("views", views.as_str()),
            ("source", info.source.as_str()),
            ("source_path", info.source_path.as_str()),
            ("layout", info.layout.as_str()),
            ("generator", concat!("fram ", env!("CARGO_PKG_VERSION"))),
        ] {
            put_str(&data, w.h5.ctx(), k, v)?;
        }
        Ok(w)
    }

    /// Appends a demo's non-image data and creates its (empty) image datasets; returns the demo's
    /// index for [`Self::write_image`].
    pub fn add_demo(&mut self, d: &RobotDemo) -> Result<usize, DataError> {
        let ctx = self.h5.ctx();
        let t = d.frames();
        let arms = self.info.views.len();
        let path = format!("data/{}", d.name);
        let bad = |what: &str, got: usize, want: usize| {
            Err(ctx.invalid(
                &path,
                format!("{what} has {got} values, expected {want} for {t} frames and {arms} arms"),
            ))
        };
        if t < 2 {
            return Err(ctx.invalid(&path, "a demo needs at least two frames"));
        }
        if d.actions.len() != t * ACTION_PER_ARM * arms {
            return bad("actions", d.actions.len(), t * ACTION_PER_ARM * arms);
        }
        if d.joint_states.len() != t * JOINTS_PER_ARM * arms {
            return bad(
                "joint_states",
                d.joint_states.len(),
                t * JOINTS_PER_ARM * arms,
            );
        }
        if d.gripper_closed.len() != t * arms {
            return bad("gripper_closed", d.gripper_closed.len(), t * arms);
        }
        if self.demos.iter().any(|o| o.name == d.name) {
            return Err(ctx.invalid(&path, "written twice"));
        }
        let file = self.h5.file()?;
        let g: Group = file.create_group(&path).map_err(|e| ctx.h5(&path, e))?;
        put_attr(&g, ctx, "num_samples", &(t as i64))?;
        put_attr(&g, ctx, "start_time_ns", &d.timestamps_ns[0])?;
        put_attr(&g, ctx, "end_time_ns", &d.timestamps_ns[t - 1])?;
        put_dataset(
            &g,
            ctx,
            &path,
            "actions",
            &[t, ACTION_PER_ARM * arms],
            &d.actions,
        )?;
        let obs_path = format!("{path}/obs");
        let obs = g.create_group("obs").map_err(|e| ctx.h5(&obs_path, e))?;
        put_dataset(
            &obs,
            ctx,
            &obs_path,
            "joint_states",
            &[t, JOINTS_PER_ARM * arms],
            &d.joint_states,
        )?;
        put_dataset(
            &obs,
            ctx,
            &obs_path,
            "gripper_closed",
            &[t, arms],
            &d.gripper_closed,
        )?;
        put_dataset(
            &obs,
            ctx,
            &obs_path,
            "timestamps_ns",
            &[t],
            &d.timestamps_ns,
        )?;
        let s = self.info.image_size;
        let mut images = Vec::with_capacity(arms);
        for v in &self.info.views {
            let name = format!("{v}_rgb");
            let ds = obs
                .new_dataset::<u8>()
                .shape([t, s, s, 3])
                .chunk([1, s, s, 3])
                .deflate(DEFLATE_LEVEL as u8)
                .create(name.as_str())
                .map_err(|e| ctx.h5(&format!("{obs_path}/{name}"), e))?;
            images.push(ds);
        }
        self.demos.push(OpenDemo {
            name: d.name.clone(),
            frames: t,
            images,
            written: vec![vec![false; t]; arms],
        });
        self.total += t;
        Ok(self.demos.len() - 1)
    }

    /// Writes frame `t` of view `view` (arm order) of demo `demo`: an upright S×S RGB image.
    /// Compresses it here; `compress_frame` + [`Self::write_frame`] do the same in two steps,
    /// so that callers can compress frames in parallel.
    pub fn write_image(
        &mut self,
        demo: usize,
        view: usize,
        t: usize,
        img: &image::RgbImage,
    ) -> Result<(), DataError> {
        self.write_frame(demo, view, t, &compress_frame(img))
    }

    /// Writes a frame that `compress_frame` made: the stored chunk as it is (HDF5's direct
    /// chunk write; readers see a deflate-filtered dataset as with [`Self::write_image`]).
    pub fn write_frame(
        &mut self,
        demo: usize,
        view: usize,
        t: usize,
        frame: &CompressedFrame,
    ) -> Result<(), DataError> {
        let s = self.info.image_size;
        let path = self.image_path(demo, view);
        let ctx = self.h5.ctx();
        let d = self
            .demos
            .get_mut(demo)
            .ok_or_else(|| ctx.invalid("data", format!("no demo with index {demo}")))?;
        if view >= d.images.len() || t >= d.frames {
            return Err(ctx.invalid(&path, format!("frame {t} of view {view} is out of range")));
        }
        if frame.dims != (s as u32, s as u32) {
            return Err(ctx.invalid(
                &path,
                format!("frame is {:?}, expected {s}×{s}", frame.dims),
            ));
        }
        let offset: [hdf5_sys::h5::hsize_t; 4] = [t as u64, 0, 0, 0];
        let id = d.images[view].id();
        // SAFETY: `id` is an open dataset of this file with chunks [1, S, S, 3] and the deflate
        // filter; `offset` names one chunk of it; `frame.zlib` is that chunk's filtered bytes.
        let rc = hdf5::sync::sync(|| unsafe {
            hdf5_sys::h5d::H5Dwrite_chunk(
                id,
                hdf5_sys::h5p::H5P_DEFAULT,
                0,
                offset.as_ptr(),
                frame.zlib.len(),
                frame.zlib.as_ptr().cast(),
            )
        });
        if rc < 0 {
            return Err(ctx.invalid(
                &path,
                format!("HDF5 could not write the chunk of frame {t} (H5Dwrite_chunk)"),
            ));
        }
        d.written[view][t] = true;
        Ok(())
    }

    fn image_path(&self, demo: usize, view: usize) -> String {
        format!(
            "data/{}/obs/{}_rgb",
            self.demos.get(demo).map_or("?", |d| d.name.as_str()),
            self.info.views.get(view).map_or("?", String::as_str)
        )
    }

    /// Temporaries of this output left by killed runs, removed when the writer was created.
    pub fn removed_temporaries(&self) -> &[PathBuf] {
        self.h5.removed_temporaries()
    }

    /// Writes `num_demos`/`total`, closes and renames the file into place. Refuses a file with an
    /// image frame never written.
    pub fn finish(mut self) -> Result<PathBuf, DataError> {
        for d in &self.demos {
            for (v, w) in d.written.iter().enumerate() {
                if let Some(t) = w.iter().position(|x| !x) {
                    return Err(self.h5.ctx().invalid(
                        &format!("data/{}/obs/{}_rgb", d.name, self.info.views[v]),
                        format!("frame {t} was never written"),
                    ));
                }
            }
        }
        // The image datasets must be closed before the file is.
        let n_demos = self.demos.len();
        self.demos.clear();
        super::libero_writer::commit_with_counts(self.h5, n_demos, self.total)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Read as _;

    fn inflate(z: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        flate2::read::ZlibDecoder::new(z)
            .read_to_end(&mut out)
            .expect("a valid zlib stream");
        out
    }

    #[test]
    fn frames_compressed_one_after_another_on_a_thread_each_inflate_to_their_pixels() {
        // A smooth frame, a noisy one (incompressible: the output outgrows its first capacity)
        // and the smooth one again: the reused compressor must start each stream afresh.
        let smooth = image::RgbImage::from_fn(64, 64, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let mut s = 0x9e37_79b9_7f4a_7c15u64;
        let noisy = image::RgbImage::from_fn(64, 64, |_, _| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            image::Rgb([s as u8, (s >> 8) as u8, (s >> 16) as u8])
        });
        for img in [&smooth, &noisy, &smooth] {
            let f = compress_frame(img);
            assert_eq!(f.dims, (64, 64));
            assert_eq!(inflate(&f.zlib), img.as_raw().as_slice());
        }
    }
}

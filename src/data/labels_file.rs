//! The `.labels.hdf5` file written by `fram-label` (format `fram-labels/1`): layout, atomic writer,
//! reader, and staleness checks against the source demo file.
//!
//! Layout (see README "Label file format"):
//! - root attrs: `format`, `K`, `H`, `axis_length`, `views`, `image_convention`, `source`,
//!   `source_path`, `source_bytes`, `source_mtime`, `source_pose_hash`, generator parameters.
//! - `data/<demo>/labels/<view>`: f32 `[T, K, 9]`; `data/<demo>/labels/<view>_valid`: u8 `[T, K]`;
//!   `data/<demo>/state`: f32 `[T, S]` (S = 10 per arm: 10 for LIBERO, 20 for a dual-arm
//!   recording); `data/<demo>/interval_end`: i32 `[T]`.

//!
//! Integer attributes are stored as i64 (`source_bytes` as u64), floats as f64, strings as
//! variable-length UTF-8 scalars. The writer builds the file under `<final>.tmp-<pid>` in the
//! same directory and renames it onto the final path in [`LabelWriter::finish`], so a reader never
//! sees a half-written label file.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::UNIX_EPOCH;

use hdf5::types::VarLenUnicode;
use hdf5::{Group, Location};

use super::libero::{
    child_groups, ensure_float, ensure_integer, ensure_readable, join, open_dataset, open_group,
    open_h5, read_f64_attr, read_int_attr, read_str_attr, Ctx, DataError,
};

/// Everything stored in the root attributes of a label file.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelHeader {
    /// Always [`FORMAT`].
    pub format: String,
    /// Points per trajectory, K.
    pub k: usize,
    /// Action chunk length H (minimum prediction interval).
    pub h: usize,
    /// Length (m) of the EE axes whose projected tips give the orientation offsets.
    pub axis_length: f64,
    /// View names in label order, e.g. `["agentview", "eye_in_hand"]`.
    pub views: Vec<String>,
    /// Always `"upright"`.
    pub image_convention: String,
    /// Source demo file name (no directories).
    pub source: String,
    /// Source path as given on the command line, made absolute.
    pub source_path: String,
    /// Source file size in bytes.
    pub source_bytes: u64,
    /// Source file modification time, seconds since the Unix epoch.
    pub source_mtime: i64,
    /// FNV-1a 64 hash (hex) of the pose datasets the labels were computed from.
    pub source_pose_hash: String,
    /// Minimum depth (m) for a valid point.
    pub d_min: f64,
    /// Maximum angle (degrees) between a point's ray and the optical axis for a valid point.
    pub max_off_axis_deg: f64,
    /// B-spline knot spacing (frames).
    pub knot_spacing: f64,
    /// Version of the generator that wrote the file (crate version).
    pub generator: String,
}

/// One view's labels of one demo.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewLabels {
    /// Flat `[T, K, 9]`: u, v (normalised, upright), d (m), Δu/Δv of the x, y, z axis tips.
    pub points: Vec<f32>,
    /// Flat `[T, K]`: 1 = used in the loss.
    pub valid: Vec<u8>,
}

/// All labels of one demo, views in header order.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoLabels {
    /// Demo group name, e.g. `demo_0`.
    pub name: String,
    /// Number of frames T.
    pub frames: usize,
    /// One entry per header view, same order.
    pub views: Vec<ViewLabels>,
    /// Flat `[T, S]`: 10 per arm: EE position (base frame), rot6d, gripper opening.
    pub state: Vec<f32>,
    /// `[T]`: e(t), the last frame of the prediction interval.
    pub interval_end: Vec<i32>,
}

/// Value of the `format` attribute.
pub const FORMAT: &str = "fram-labels/1";

/// Rows per chunk are chosen so that one chunk holds about this many bytes.
const CHUNK_BYTES: usize = 1 << 20;
/// gzip level of the label datasets.
const DEFLATE_LEVEL: u8 = 4;

/// Checks the header fields that the file layout depends on.
fn validate_header(header: &LabelHeader, ctx: &Ctx) -> Result<(), DataError> {
    if header.format != FORMAT {
        return Err(ctx.invalid(
            "/@format",
            format!("expected {FORMAT:?}, found {:?}", header.format),
        ));
    }
    if header.k == 0 {
        return Err(ctx.invalid("/@K", "expected K ≥ 1, found 0"));
    }
    if header.h == 0 {
        return Err(ctx.invalid("/@H", "expected H ≥ 1, found 0"));
    }
    if header.views.is_empty() {
        return Err(ctx.invalid("/@views", "expected at least one view, found none"));
    }
    let mut seen = HashSet::new();
    for v in &header.views {
        if v.is_empty() || v.contains([',', '/', '\0']) || v == "." || v == ".." {
            return Err(ctx.invalid(
                "/@views",
                format!("invalid view name {v:?} (must be non-empty, without ',' or '/')"),
            ));
        }
        if !seen.insert(v.as_str()) {
            return Err(ctx.invalid("/@views", format!("view {v:?} is listed twice")));
        }
    }
    for v in &header.views {
        if seen.contains(format!("{v}_valid").as_str()) {
            return Err(ctx.invalid(
                "/@views",
                format!("view {v:?}_valid would collide with the validity mask of view {v:?}"),
            ));
        }
    }
    Ok(())
}

/// Writes a scalar attribute.
pub(crate) fn put_attr<T: hdf5::H5Type>(
    loc: &Location,
    ctx: &Ctx,
    name: &str,
    value: &T,
) -> Result<(), DataError> {
    loc.new_attr::<T>()
        .create(name)
        .and_then(|a| a.write_scalar(value))
        .map_err(|e| ctx.h5(&format!("/@{name}"), e))
}

/// Writes a scalar variable-length UTF-8 string attribute.
pub(crate) fn put_str(loc: &Location, ctx: &Ctx, name: &str, value: &str) -> Result<(), DataError> {
    let v = VarLenUnicode::from_str(value).map_err(|e| {
        ctx.invalid(
            &format!("/@{name}"),
            format!("cannot store {value:?} as a string attribute: {e}"),
        )
    })?;
    put_attr(loc, ctx, name, &v)
}

/// Creates a chunked, shuffled, gzip-compressed dataset of `shape` holding `values` (row-major).
pub(crate) fn put_dataset<T: hdf5::H5Type>(
    group: &Group,
    ctx: &Ctx,
    path: &str,
    name: &str,
    shape: &[usize],
    values: &[T],
) -> Result<(), DataError> {
    let row: usize = shape[1..].iter().product::<usize>().max(1) * std::mem::size_of::<T>().max(1);
    let mut chunk = shape.to_vec();
    chunk[0] = shape[0].min((CHUNK_BYTES / row).max(1)).max(1);
    group
        .new_dataset::<T>()
        .shape(shape.to_vec())
        .chunk(chunk)
        .shuffle()
        .deflate(DEFLATE_LEVEL)
        .create(name)
        .and_then(|ds| ds.write_raw(values))
        .map_err(|e| ctx.h5(&join(path, name), e))
}

/// Checks that a flat buffer has the length of `shape`.
fn check_len(
    ctx: &Ctx,
    path: &str,
    what: &str,
    len: usize,
    shape: &str,
    expected: usize,
) -> Result<(), DataError> {
    if len != expected {
        return Err(ctx.invalid(
            path,
            format!("{what}: expected {shape} = {expected} values, found {len}"),
        ));
    }
    Ok(())
}

/// The state width S of a demo of `t` frames whose flat state has `len` values: `len / t`, which
/// must divide exactly and be ≥ 1.
fn state_width(ctx: &Ctx, gpath: &str, t: usize, len: usize) -> Result<usize, DataError> {
    if t == 0 || len == 0 || len % t != 0 {
        return Err(ctx.invalid(
            &join(gpath, "state"),
            format!("state: expected T·S values with S ≥ 1 (T = {t}), found {len}"),
        ));
    }
    Ok(len / t)
}

/// Makes a closed temporary file final ([`crate::util::fs::commit`]), errors naming the file.
pub(crate) fn commit_file(ctx: &Ctx, tmp_path: &Path, final_path: &Path) -> Result<(), DataError> {
    crate::util::fs::commit(tmp_path, final_path).map_err(|e| {
        ctx.io(
            format!("commit {} onto it (fsync, rename)", tmp_path.display()),
            e,
        )
    })
}

/// An HDF5 file built under `<final>.tmp-<pid>` beside its final path and renamed into place by
/// [`TempH5File::commit`]; dropped uncommitted, it is closed and deleted. Creating it first
/// removes the temporaries of the same final path that a killed run left
/// ([`crate::util::fs::remove_stale_temporaries`]; see [`TempH5File::removed_temporaries`]).
/// The writers of label, LIBERO and robot demo files are built on it.
#[derive(Debug)]
pub(crate) struct TempH5File {
    final_path: PathBuf,
    tmp_path: PathBuf,
    ctx: Ctx,
    file: Option<hdf5::File>,
    committed: bool,
    removed: Vec<PathBuf>,
}

impl TempH5File {
    /// Creates the temporary file (closing it closes every object still open in it).
    pub(crate) fn create(final_path: &Path) -> Result<Self, DataError> {
        let ctx = Ctx::new(final_path);
        if final_path.file_name().is_none() {
            return Err(ctx.invalid("/", "the path has no file name"));
        }
        let removed = crate::util::fs::remove_stale_temporaries(final_path)
            .map_err(|e| ctx.io("remove the temporaries a killed run left beside it", e))?;
        let tmp_path = crate::util::fs::temp_path(final_path)
            .map_err(|e| ctx.io("name its temporary file", e))?;
        let file = hdf5::File::with_options()
            .with_fapl(|p| p.fclose_degree(hdf5::file::FileCloseDegree::Strong))
            .create(&tmp_path)
            .map_err(|e| {
                ctx.h5(
                    &format!("/ (creating temporary file {})", tmp_path.display()),
                    e,
                )
            })?;
        Ok(Self {
            final_path: final_path.to_path_buf(),
            tmp_path,
            ctx,
            file: Some(file),
            committed: false,
            removed,
        })
    }

    /// The temporaries of killed runs that [`TempH5File::create`] removed.
    pub(crate) fn removed_temporaries(&self) -> &[PathBuf] {
        &self.removed
    }

    /// Errors name the final path.
    pub(crate) fn ctx(&self) -> &Ctx {
        &self.ctx
    }

    pub(crate) fn file(&self) -> Result<&hdf5::File, DataError> {
        self.file
            .as_ref()
            .ok_or_else(|| self.ctx.invalid("/", "the writer is already closed"))
    }

    /// Flushes and closes the file, fsyncs it, renames it onto the final path (replacing an
    /// existing file) and fsyncs the directory; on failure the temporary file is removed.
    pub(crate) fn commit(mut self) -> Result<PathBuf, DataError> {
        let file = self
            .file
            .take()
            .ok_or_else(|| self.ctx.invalid("/", "the writer is already closed"))?;
        file.flush().map_err(|e| self.ctx.h5("/ (flush)", e))?;
        file.close().map_err(|e| self.ctx.h5("/ (close)", e))?;
        let r = commit_file(&self.ctx, &self.tmp_path, &self.final_path);
        self.committed = true;
        if r.is_err() {
            let _ = std::fs::remove_file(&self.tmp_path);
        }
        r.map(|()| self.final_path.clone())
    }
}

impl Drop for TempH5File {
    fn drop(&mut self) {
        if !self.committed {
            if let Some(file) = self.file.take() {
                let _ = file.close();
            }
            let _ = std::fs::remove_file(&self.tmp_path);
        }
    }
}

/// Atomic writer of a label file: everything goes to `<final>.tmp-<pid>` in the same directory,
/// which [`LabelWriter::finish`] renames onto the final path. Dropping an unfinished writer
/// deletes the temporary file.
#[derive(Debug)]
pub struct LabelWriter {
    h5: TempH5File,
    header: LabelHeader,
    written: HashSet<String>,
    /// An HDF5 write failed half-way: the temporary file must not become the label file.
    failed: bool,
}

impl LabelWriter {
    /// Validates `header`, creates the temporary file next to `final_path` and writes the root
    /// attributes and the empty `data` group.
    pub fn create(final_path: &Path, header: &LabelHeader) -> Result<Self, DataError> {
        validate_header(header, &Ctx::new(final_path))?;
        let writer = Self {
            h5: TempH5File::create(final_path)?,
            header: header.clone(),
            written: HashSet::new(),
            failed: false,
        };
        // On error `writer` is dropped here, which deletes the temporary file.
        writer.write_header()?;
        Ok(writer)
    }

    fn write_header(&self) -> Result<(), DataError> {
        let (h, ctx, file) = (&self.header, self.h5.ctx(), self.h5.file()?);
        let k = i64::try_from(h.k).map_err(|_| ctx.invalid("/@K", "too large"))?;
        let hh = i64::try_from(h.h).map_err(|_| ctx.invalid("/@H", "too large"))?;
        put_str(file, ctx, "format", &h.format)?;
        put_attr(file, ctx, "K", &k)?;
        put_attr(file, ctx, "H", &hh)?;
        put_attr(file, ctx, "axis_length", &h.axis_length)?;
        put_str(file, ctx, "views", &h.views.join(","))?;
        put_str(file, ctx, "image_convention", &h.image_convention)?;
        put_str(file, ctx, "source", &h.source)?;
        put_str(file, ctx, "source_path", &h.source_path)?;
        put_attr(file, ctx, "source_bytes", &h.source_bytes)?;
        put_attr(file, ctx, "source_mtime", &h.source_mtime)?;
        put_str(file, ctx, "source_pose_hash", &h.source_pose_hash)?;
        put_attr(file, ctx, "d_min", &h.d_min)?;
        put_attr(file, ctx, "max_off_axis_deg", &h.max_off_axis_deg)?;
        put_attr(file, ctx, "knot_spacing", &h.knot_spacing)?;
        put_str(file, ctx, "generator", &h.generator)?;
        file.create_group("data").map_err(|e| ctx.h5("data", e))?;
        Ok(())
    }

    /// Writes one demo under `data/<demo.name>/`. Checks first (writing nothing on failure) that
    /// the name is new and usable, T ≥ 1, there is one [`ViewLabels`] per header view, and every
    /// buffer has the length its shape (`[T, K, 9]`, `[T, K]`, `[T, S]` with S ≥ 1, `[T]`)
    /// requires.
    pub fn write_demo(&mut self, demo: &DemoLabels) -> Result<(), DataError> {
        let ctx = self.h5.ctx();
        let (t, k) = (demo.frames, self.header.k);
        let gpath = join("data", &demo.name);
        if demo.name.is_empty()
            || demo.name.contains(['/', '\0'])
            || demo.name == "."
            || demo.name == ".."
        {
            return Err(ctx.invalid(&gpath, format!("invalid demo name {:?}", demo.name)));
        }
        if self.written.contains(&demo.name) {
            return Err(ctx.invalid(&gpath, "demo written twice"));
        }
        if self.failed {
            return Err(ctx.invalid(
                &gpath,
                "an earlier write_demo failed; this label file cannot be finished",
            ));
        }
        if t == 0 {
            return Err(ctx.invalid(&gpath, "expected at least 1 frame, found 0"));
        }
        if demo.views.len() != self.header.views.len() {
            return Err(ctx.invalid(
                &gpath,
                format!(
                    "expected {} views ({}), found {}",
                    self.header.views.len(),
                    self.header.views.join(", "),
                    demo.views.len()
                ),
            ));
        }
        let tk = t
            .checked_mul(k)
            .ok_or_else(|| ctx.invalid(&gpath, "T·K overflows"))?;
        for (name, v) in self.header.views.iter().zip(&demo.views) {
            let p = join(&gpath, &format!("labels/{name}"));
            check_len(
                ctx,
                &p,
                "points",
                v.points.len(),
                &format!("T·K·9 = {t}·{k}·9"),
                tk.saturating_mul(9),
            )?;
            check_len(
                ctx,
                &p,
                "valid",
                v.valid.len(),
                &format!("T·K = {t}·{k}"),
                tk,
            )?;
        }
        state_width(ctx, &gpath, t, demo.state.len())?;
        check_len(
            ctx,
            &join(&gpath, "interval_end"),
            "interval_end",
            demo.interval_end.len(),
            &format!("T = {t}"),
            t,
        )?;

        let result = self.write_demo_unchecked(demo);
        if result.is_err() {
            self.failed = true;
        } else {
            self.written.insert(demo.name.clone());
        }
        result
    }

    fn write_demo_unchecked(&self, demo: &DemoLabels) -> Result<(), DataError> {
        let (ctx, file) = (self.h5.ctx(), self.h5.file()?);
        let (t, k) = (demo.frames, self.header.k);
        let data = file.group("data").map_err(|e| ctx.h5("data", e))?;
        let gpath = join("data", &demo.name);
        let group = data
            .create_group(&demo.name)
            .map_err(|e| ctx.h5(&gpath, e))?;
        let lpath = join(&gpath, "labels");
        let labels = group
            .create_group("labels")
            .map_err(|e| ctx.h5(&lpath, e))?;
        for (name, v) in self.header.views.iter().zip(&demo.views) {
            put_dataset(&labels, ctx, &lpath, name, &[t, k, 9], &v.points)?;
            put_dataset(
                &labels,
                ctx,
                &lpath,
                &format!("{name}_valid"),
                &[t, k],
                &v.valid,
            )?;
        }
        let s = state_width(ctx, &gpath, t, demo.state.len())?;
        put_dataset(&group, ctx, &gpath, "state", &[t, s], &demo.state)?;
        put_dataset(
            &group,
            ctx,
            &gpath,
            "interval_end",
            &[t],
            &demo.interval_end,
        )?;
        Ok(())
    }

    /// Temporaries of this output left by killed runs, removed when the writer was created.
    pub fn removed_temporaries(&self) -> &[PathBuf] {
        self.h5.removed_temporaries()
    }

    /// Closes the file, fsyncs it, renames it onto the final path (replacing an existing file)
    /// and fsyncs the directory. Returns the final path.
    pub fn finish(self) -> Result<PathBuf, DataError> {
        if self.failed {
            return Err(self.h5.ctx().invalid(
                "/",
                "an earlier write_demo failed; the label file was not written",
            ));
        }
        self.h5.commit()
    }
}

/// Reader of a label file.
#[derive(Debug)]
pub struct LabelReader {
    path: PathBuf,
    ctx: Ctx,
    data: Group,
    header: LabelHeader,
    demos: Vec<String>,
}

impl LabelReader {
    /// Opens a label file; checks its `format` attribute is [`FORMAT`] and reads the header.
    pub fn open(path: &Path) -> Result<Self, DataError> {
        let ctx = Ctx::new(path);
        let file = open_h5(path, &ctx, &mut hdf5::File::with_options())?;
        let names = file.attr_names().map_err(|e| ctx.h5("/", e))?;
        if !names.iter().any(|n| n == "format") {
            return Err(DataError::WrongFormat {
                file: ctx.file.clone(),
                expected: FORMAT.to_string(),
                found: "no `format` attribute".to_string(),
            });
        }
        let format = read_str_attr(&file, &ctx, "", "format")?;
        if format != FORMAT {
            return Err(DataError::WrongFormat {
                file: ctx.file.clone(),
                expected: FORMAT.to_string(),
                found: format!("format {format:?}"),
            });
        }
        let count = |name: &str| -> Result<usize, DataError> {
            let v = read_int_attr(&file, &ctx, "", name)?;
            usize::try_from(v).ok().filter(|&n| n > 0).ok_or_else(|| {
                ctx.invalid(
                    &format!("/@{name}"),
                    format!("expected a positive integer, found {v}"),
                )
            })
        };
        let s = |name: &str| read_str_attr(&file, &ctx, "", name);
        let f = |name: &str| read_f64_attr(&file, &ctx, "", name);
        let views_attr = s("views")?;
        let views: Vec<String> = views_attr.split(',').map(str::to_string).collect();
        if views.iter().any(String::is_empty) {
            return Err(ctx.invalid(
                "/@views",
                format!("expected comma-separated view names, found {views_attr:?}"),
            ));
        }
        let bytes = read_int_attr(&file, &ctx, "", "source_bytes")?;
        let mtime = read_int_attr(&file, &ctx, "", "source_mtime")?;
        let header = LabelHeader {
            format,
            k: count("K")?,
            h: count("H")?,
            axis_length: f("axis_length")?,
            views,
            image_convention: s("image_convention")?,
            source: s("source")?,
            source_path: s("source_path")?,
            source_bytes: u64::try_from(bytes).map_err(|_| {
                ctx.invalid(
                    "/@source_bytes",
                    format!("expected a byte count, found {bytes}"),
                )
            })?,
            source_mtime: i64::try_from(mtime)
                .map_err(|_| ctx.invalid("/@source_mtime", format!("out of range: {mtime}")))?,
            source_pose_hash: s("source_pose_hash")?,
            d_min: f("d_min")?,
            max_off_axis_deg: f("max_off_axis_deg")?,
            knot_spacing: f("knot_spacing")?,
            generator: s("generator")?,
        };
        let data = open_group(&file, &ctx, "", "data")?;
        let demos = child_groups(&data, &ctx, "data", |_| true)?;
        Ok(Self {
            path: path.to_path_buf(),
            ctx,
            data,
            header,
            demos,
        })
    }

    /// The path the file was opened with.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The root attributes.
    pub fn header(&self) -> &LabelHeader {
        &self.header
    }

    /// Demo groups under `data`, sorted numerically (`demo_2` before `demo_10`).
    pub fn demo_names(&self) -> Vec<String> {
        self.demos.clone()
    }

    /// Reads all labels of `demo`, checking every dataset's shape against T and the header's K.
    pub fn read_demo(&self, demo: &str) -> Result<DemoLabels, DataError> {
        let ctx = &self.ctx;
        if !self.demos.iter().any(|d| d == demo) {
            return Err(ctx.missing("data", "group", demo));
        }
        let group = open_group(&self.data, ctx, "data", demo)?;
        let gpath = join("data", demo);
        let k = self.header.k;

        let path = join(&gpath, "interval_end");
        let ds = open_dataset(&group, ctx, &gpath, "interval_end")?;
        ensure_integer(&ds, ctx, &path)?;
        let shape = ds.get_shape().map_err(|e| ctx.h5(&path, e))?;
        if shape.len() != 1 || shape[0] == 0 {
            return Err(ctx.shape(&path, "[T] with T ≥ 1", &shape));
        }
        ensure_readable(ctx, &path, &shape)?;
        let t = shape[0];
        let interval_end = ds.read_raw::<i32>().map_err(|e| ctx.h5(&path, e))?;

        let read = |name: &str,
                    expected: &[usize],
                    float: bool|
         -> Result<hdf5::Dataset, DataError> {
            let path = join(&gpath, name);
            let ds = open_dataset(&group, ctx, &gpath, name)?;
            if float {
                ensure_float(&ds, ctx, &path)?;
            } else {
                ensure_integer(&ds, ctx, &path)?;
            }
            let shape = ds.get_shape().map_err(|e| ctx.h5(&path, e))?;
            if shape != expected {
                return Err(ctx.shape(&path, format!("{expected:?} (T = {t}, K = {k})"), &shape));
            }
            ensure_readable(ctx, &path, &shape)?;
            Ok(ds)
        };
        let path = join(&gpath, "state");
        let ds = open_dataset(&group, ctx, &gpath, "state")?;
        ensure_float(&ds, ctx, &path)?;
        let shape = ds.get_shape().map_err(|e| ctx.h5(&path, e))?;
        if shape.len() != 2 || shape[0] != t || shape[1] == 0 {
            return Err(ctx.shape(&path, format!("[{t}, S] with S ≥ 1 (T = {t})"), &shape));
        }
        ensure_readable(ctx, &path, &shape)?;
        let state = ds.read_raw::<f32>().map_err(|e| ctx.h5(&path, e))?;
        let mut views = Vec::with_capacity(self.header.views.len());
        for view in &self.header.views {
            let name = format!("labels/{view}");
            let points = read(&name, &[t, k, 9], true)?
                .read_raw::<f32>()
                .map_err(|e| ctx.h5(&join(&gpath, &name), e))?;
            let name = format!("labels/{view}_valid");
            let valid = read(&name, &[t, k], false)?
                .read_raw::<u8>()
                .map_err(|e| ctx.h5(&join(&gpath, &name), e))?;
            views.push(ViewLabels { points, valid });
        }
        Ok(DemoLabels {
            name: demo.to_string(),
            frames: t,
            views,
            state,
            interval_end,
        })
    }
}

/// Size (bytes) and modification time (whole seconds since the Unix epoch, rounded down) of a
/// source file, as stored in `source_bytes` / `source_mtime` and compared by [`staleness`].
pub fn source_stats(source: &Path) -> Result<(u64, i64), DataError> {
    let ctx = Ctx::new(source);
    let meta = std::fs::metadata(source).map_err(|e| ctx.io("cannot read file metadata", e))?;
    let modified = meta
        .modified()
        .map_err(|e| ctx.io("cannot read modification time", e))?;
    let mtime = match modified.duration_since(UNIX_EPOCH) {
        Ok(d) => i64::try_from(d.as_secs()).unwrap_or(i64::MAX),
        Err(e) => {
            let d = e.duration();
            let secs = i64::try_from(d.as_secs()).unwrap_or(i64::MAX);
            -secs - i64::from(d.subsec_nanos() > 0)
        }
    };
    Ok((meta.len(), mtime))
}

/// Is this label file current for this source? Compares size, mtime and (if given) the pose hash
/// with the header. `Ok(None)` when current, `Ok(Some(reason))` when stale; an error when the
/// source cannot be read.
pub fn staleness(
    header: &LabelHeader,
    source: &Path,
    pose_hash: Option<u64>,
) -> Result<Option<String>, DataError> {
    let (bytes, mtime) = source_stats(source)?;
    let mut reasons = Vec::new();
    if bytes != header.source_bytes {
        reasons.push(format!(
            "size changed: labels were made from {} bytes, file now has {bytes}",
            header.source_bytes
        ));
    }
    if mtime != header.source_mtime {
        reasons.push(format!(
            "modification time changed: labels recorded {}, file now has {mtime} (seconds since the epoch)",
            header.source_mtime
        ));
    }
    if let Some(hash) = pose_hash {
        let recorded = header.source_pose_hash.trim();
        let recorded_hex = recorded.strip_prefix("0x").unwrap_or(recorded);
        match u64::from_str_radix(recorded_hex, 16) {
            Ok(r) if r == hash => {}
            Ok(_) => reasons.push(format!(
                "pose data changed: labels were made from pose hash {recorded}, file now hashes to {hash:016x}"
            )),
            Err(_) => reasons.push(format!("recorded pose hash {recorded:?} is not a hex number")),
        }
    }
    if reasons.is_empty() {
        Ok(None)
    } else {
        Ok(Some(format!(
            "{}: {}",
            source.display(),
            reasons.join("; ")
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(source_bytes: u64, source_mtime: i64) -> LabelHeader {
        LabelHeader {
            format: FORMAT.to_string(),
            k: 4,
            h: 16,
            axis_length: 0.05,
            views: vec!["agentview".into(), "eye_in_hand".into()],
            image_convention: "upright".into(),
            source: "demo.hdf5".into(),
            source_path: "/data/libero/demo.hdf5".into(),
            source_bytes,
            source_mtime,
            source_pose_hash: "0123456789abcdef".into(),
            d_min: 0.02,
            max_off_axis_deg: 80.0,
            knot_spacing: 4.0,
            generator: "fram 0.1.0".into(),
        }
    }

    fn demo(name: &str, t: usize, k: usize, seed: f32) -> DemoLabels {
        let view = |s: f32| ViewLabels {
            points: (0..t * k * 9).map(|i| s + i as f32 * 0.125 - 3.0).collect(),
            valid: (0..t * k).map(|i| (i % 3 != 0) as u8).collect(),
        };
        DemoLabels {
            name: name.to_string(),
            frames: t,
            views: vec![view(seed), view(seed + 100.0)],
            state: (0..t * 10).map(|i| seed - i as f32 / 7.0).collect(),
            interval_end: (0..t as i32).map(|i| (i + 16).min(t as i32 - 1)).collect(),
        }
    }

    fn files_in(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn round_trip_is_exact() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("demo.labels.hdf5");
        let h = header(14_119_478, -5);
        let demos = [
            demo("demo_10", 7, 4, 1.5),
            demo("demo_2", 3, 4, -2.0),
            demo("demo_0", 1, 4, 0.0),
        ];
        let mut w = LabelWriter::create(&path, &h).unwrap();
        for d in &demos {
            w.write_demo(d).unwrap();
        }
        assert_eq!(w.finish().unwrap(), path);
        assert_eq!(files_in(dir.path()), ["demo.labels.hdf5"]);

        let r = LabelReader::open(&path).unwrap();
        assert_eq!(r.path(), path);
        assert_eq!(r.header(), &h);
        assert_eq!(r.demo_names(), ["demo_0", "demo_2", "demo_10"]);
        for d in &demos {
            assert_eq!(&r.read_demo(&d.name).unwrap(), d);
        }
        let err = r.read_demo("demo_3").unwrap_err().to_string();
        assert!(err.ends_with("data: missing group demo_3"), "{err}");
    }

    #[test]
    fn dropping_unfinished_writer_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.labels.hdf5");
        {
            let mut w = LabelWriter::create(&path, &header(1, 2)).unwrap();
            w.write_demo(&demo("demo_0", 2, 4, 0.0)).unwrap();
            assert_eq!(
                files_in(dir.path()),
                [format!("x.labels.hdf5.tmp-{}", std::process::id())]
            );
        }
        assert!(files_in(dir.path()).is_empty());
    }

    #[test]
    fn finish_replaces_existing_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.labels.hdf5");
        std::fs::write(&path, "stale junk").unwrap();
        let mut w = LabelWriter::create(&path, &header(1, 2)).unwrap();
        w.write_demo(&demo("demo_0", 2, 4, 0.0)).unwrap();
        w.finish().unwrap();
        assert_eq!(LabelReader::open(&path).unwrap().demo_names(), ["demo_0"]);

        let mut h = header(1, 2);
        h.generator = "fram 0.2.0".into();
        let mut w = LabelWriter::create(&path, &h).unwrap();
        w.write_demo(&demo("demo_5", 3, 4, 0.0)).unwrap();
        w.finish().unwrap();
        let r = LabelReader::open(&path).unwrap();
        assert_eq!(r.header().generator, "fram 0.2.0");
        assert_eq!(r.demo_names(), ["demo_5"]);
        assert_eq!(files_in(dir.path()), ["x.labels.hdf5"]);
    }

    #[test]
    fn write_demo_validates_against_header() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v.labels.hdf5");
        let mut w = LabelWriter::create(&path, &header(1, 2)).unwrap();
        let mut d = demo("demo_0", 3, 4, 0.0);
        d.views.pop();
        let err = w.write_demo(&d).unwrap_err().to_string();
        assert!(
            err.contains("data/demo_0: expected 2 views (agentview, eye_in_hand), found 1"),
            "{err}"
        );
        let d = demo("demo_0", 3, 5, 0.0);
        let err = w.write_demo(&d).unwrap_err().to_string();
        assert!(err.contains("data/demo_0/labels/agentview: points: expected T·K·9 = 3·4·9 = 108 values, found 135"), "{err}");
        let mut d = demo("demo_0", 3, 4, 0.0);
        d.interval_end.push(0);
        assert!(w
            .write_demo(&d)
            .unwrap_err()
            .to_string()
            .contains("interval_end: expected T = 3"));
        let mut d = demo("demo_0", 3, 4, 0.0);
        d.state.pop();
        let err = w.write_demo(&d).unwrap_err().to_string();
        assert!(
            err.ends_with(
                "data/demo_0/state: state: expected T·S values with S ≥ 1 (T = 3), found 29"
            ),
            "{err}"
        );
        let mut d = demo("demo_0", 3, 4, 0.0);
        d.state.clear();
        assert!(w
            .write_demo(&d)
            .unwrap_err()
            .to_string()
            .contains("state: expected T·S values"));
        // Rejected demos wrote nothing; the writer still works.
        w.write_demo(&demo("demo_0", 3, 4, 0.0)).unwrap();
        let err = w
            .write_demo(&demo("demo_0", 3, 4, 0.0))
            .unwrap_err()
            .to_string();
        assert!(err.ends_with("data/demo_0: demo written twice"), "{err}");
        w.finish().unwrap();
        assert_eq!(LabelReader::open(&path).unwrap().demo_names(), ["demo_0"]);

        let mut h = header(1, 2);
        h.views.push("a,b".into());
        let err = LabelWriter::create(&path, &h).unwrap_err().to_string();
        assert!(err.contains("/@views: invalid view name \"a,b\""), "{err}");
        let mut h = header(1, 2);
        h.format = "fram-labels/0".into();
        assert!(LabelWriter::create(&path, &h).is_err());
        assert_eq!(files_in(dir.path()), ["v.labels.hdf5"]);
    }

    #[test]
    fn reader_rejects_other_formats() {
        let dir = tempfile::tempdir().unwrap();
        let other = dir.path().join("other.hdf5");
        {
            let f = hdf5::File::create(&other).unwrap();
            let v = VarLenUnicode::from_str("fram-labels/0").unwrap();
            f.new_attr::<VarLenUnicode>()
                .create("format")
                .unwrap()
                .write_scalar(&v)
                .unwrap();
        }
        let err = LabelReader::open(&other).unwrap_err();
        assert!(matches!(err, DataError::WrongFormat { .. }));
        assert_eq!(
            err.to_string(),
            format!(
                "{}: not a label file of format \"fram-labels/1\": found format \"fram-labels/0\"",
                other.display()
            )
        );
        let bare = dir.path().join("bare.hdf5");
        hdf5::File::create(&bare).unwrap();
        let err = LabelReader::open(&bare).unwrap_err().to_string();
        assert!(err.ends_with("found no `format` attribute"), "{err}");
    }

    #[test]
    fn reader_checks_shapes() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.labels.hdf5");
        let mut w = LabelWriter::create(&path, &header(1, 2)).unwrap();
        w.write_demo(&demo("demo_0", 3, 4, 0.0)).unwrap();
        w.finish().unwrap();
        {
            let f = hdf5::File::open_rw(&path).unwrap();
            let g = f.group("data/demo_0").unwrap();
            g.unlink("state").unwrap();
            g.new_dataset::<f32>()
                .shape([2, 10])
                .create("state")
                .unwrap();
        }
        let err = LabelReader::open(&path)
            .unwrap()
            .read_demo("demo_0")
            .unwrap_err()
            .to_string();
        assert!(
            err.ends_with(
                "data/demo_0/state: expected shape [3, S] with S ≥ 1 (T = 3), found [2, 10]"
            ),
            "{err}"
        );
        {
            let f = hdf5::File::open_rw(&path).unwrap();
            let g = f.group("data/demo_0").unwrap();
            g.unlink("state").unwrap();
            g.new_dataset::<f32>().shape([3]).create("state").unwrap();
        }
        let err = LabelReader::open(&path)
            .unwrap()
            .read_demo("demo_0")
            .unwrap_err()
            .to_string();
        assert!(err.ends_with("found [3]"), "{err}");
        {
            let f = hdf5::File::open_rw(&path).unwrap();
            let g = f.group("data/demo_0").unwrap();
            g.unlink("state").unwrap();
            g.new_dataset::<f32>()
                .shape([3, 9])
                .create("state")
                .unwrap();
        }
        // Any width S ≥ 1 is accepted.
        let d = LabelReader::open(&path)
            .unwrap()
            .read_demo("demo_0")
            .unwrap();
        assert_eq!(d.state.len(), 27);
    }

    #[test]
    fn twenty_wide_state_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("dual.labels.hdf5");
        let mut d = demo("demo_0", 5, 4, 0.5);
        d.state = (0..5 * 20).map(|i| i as f32 * 0.25 - 7.0).collect();
        let mut w = LabelWriter::create(&path, &header(1, 2)).unwrap();
        w.write_demo(&d).unwrap();
        w.finish().unwrap();
        {
            let f = hdf5::File::open(&path).unwrap();
            let shape = f.dataset("data/demo_0/state").unwrap().shape();
            assert_eq!(shape, [5, 20]);
        }
        let r = LabelReader::open(&path).unwrap();
        assert_eq!(r.read_demo("demo_0").unwrap(), d);
    }

    #[test]
    fn staleness_detects_changes() {
        let dir = tempfile::tempdir().unwrap();
        let src = dir.path().join("demo.hdf5");
        std::fs::write(&src, b"0123456789").unwrap();
        let (bytes, mtime) = source_stats(&src).unwrap();
        assert_eq!(bytes, 10);
        let mut h = header(bytes, mtime);
        assert_eq!(staleness(&h, &src, None).unwrap(), None);
        assert_eq!(
            staleness(&h, &src, Some(0x0123_4567_89ab_cdef)).unwrap(),
            None
        );
        let reason = staleness(&h, &src, Some(7)).unwrap().unwrap();
        assert!(reason.contains("pose data changed"), "{reason}");

        let f = std::fs::OpenOptions::new().append(true).open(&src).unwrap();
        f.set_len(11).unwrap();
        f.set_modified(UNIX_EPOCH + std::time::Duration::from_secs(u64::try_from(mtime).unwrap()))
            .unwrap();
        drop(f);
        let reason = staleness(&h, &src, None).unwrap().unwrap();
        assert!(
            reason.contains("size changed: labels were made from 10 bytes, file now has 11"),
            "{reason}"
        );
        assert!(!reason.contains("modification time"), "{reason}");

        h.source_bytes = 11;
        h.source_mtime = mtime - 60;
        let reason = staleness(&h, &src, None).unwrap().unwrap();
        assert!(reason.contains("modification time changed"), "{reason}");
        assert!(staleness(&h, &dir.path().join("gone.hdf5"), None).is_err());
    }
}

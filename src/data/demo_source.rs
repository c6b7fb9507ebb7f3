//! The demo files that the trainer, the label previews and `fram-label inspect` read, behind one
//! trait: LIBERO's own files ([`LiberoFile`]) and the robot demo files that `fram-label mcap`
//! writes ([`RobotDemosFile`]). [`open_demo_file`] tells the two apart by `data@format`, so no
//! caller branches on the kind of file.
use std::path::Path;

use image::RgbImage;

use super::libero::{DataError, LiberoFile, ObsAlignment};
use super::robot_demos::{self, RobotDemosFile};
use super::task;

/// One demo's actions as the trainer takes them.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoActions {
    /// `[T, width]`, row-major.
    pub actions: Vec<f64>,
    pub width: usize,
    /// The demo's pose hash: what a label file's `source_pose_hash` combines (in demo order, by
    /// `crate::data::files::combine_hashes`) to tell whether its labels are still this file's.
    pub pose_hash: u64,
    /// 1 when `obs[t]` was recorded after `actions[t]` (official LIBERO files): frame t's chunk
    /// starts at `actions[t + 1]` and the last frame is not a sample. 0 otherwise.
    pub offset: usize,
}

/// A demo file: `data/demo_*` groups with actions, upright-able image views and one language
/// instruction.
pub trait DemoSource: Send + Sync {
    /// The path the file was opened with.
    fn path(&self) -> &Path;
    /// `demo_*` groups of `data`, sorted numerically.
    fn demo_names(&self) -> Vec<String>;
    /// The file's language instruction.
    fn instruction(&self) -> Result<String, DataError>;
    /// Demo `demo`'s actions, their width, its pose hash and its observation offset.
    fn actions(&self, demo: &str) -> Result<DemoActions, DataError>;
    /// `(H, W)` of view `view` in `demo`.
    fn image_size(&self, demo: &str, view: &str) -> Result<(usize, usize), DataError>;
    /// Frame `t` of view `view` in `demo`, upright (row 0 at the top).
    fn read_frame(&self, demo: &str, view: &str, t: usize) -> Result<RgbImage, DataError>;
    /// The command that makes this file's labels afresh into `labels_dir`, for messages.
    fn relabel_hint(&self, labels_dir: &Path) -> String;
}

/// Opens a demo file of either kind, by its `data@format`: none for LIBERO files,
/// [`robot_demos::FORMAT`] for robot demo files.
pub fn open_demo_file(path: &Path) -> Result<Box<dyn DemoSource>, DataError> {
    let file = LiberoFile::open_any(path)?;
    match file.format()? {
        None => Ok(Box::new(file)),
        Some(f) if f == robot_demos::FORMAT => Ok(Box::new(RobotDemosFile::from_opened(file))),
        Some(format) => Err(DataError::UnknownFormat {
            file: path.display().to_string(),
            format,
            known: format!(
                "LIBERO files have none and `fram-label mcap` writes {:?}",
                robot_demos::FORMAT
            ),
        }),
    }
}

impl DemoSource for LiberoFile {
    fn path(&self) -> &Path {
        LiberoFile::path(self)
    }

    fn demo_names(&self) -> Vec<String> {
        LiberoFile::demo_names(self)
    }

    /// From the task name of `data@bddl_file_name` (as LIBERO's benchmark does).
    fn instruction(&self) -> Result<String, DataError> {
        task::instruction(self)
    }

    /// `actions` (7 wide), the hash of the pose datasets, and the offset of `data@obs_alignment`.
    fn actions(&self, demo: &str) -> Result<DemoActions, DataError> {
        let poses = self.read_poses(demo)?;
        let offset = match self.obs_alignment(demo)? {
            ObsAlignment::BeforeAction => 0,
            ObsAlignment::AfterAction => 1,
        };
        Ok(DemoActions {
            actions: poses.actions.iter().flatten().copied().collect(),
            width: 7,
            pose_hash: poses.pose_hash(),
            offset,
        })
    }

    fn image_size(&self, demo: &str, view: &str) -> Result<(usize, usize), DataError> {
        LiberoFile::image_size(self, demo, view)
    }

    fn read_frame(&self, demo: &str, view: &str, t: usize) -> Result<RgbImage, DataError> {
        LiberoFile::read_frame(self, demo, view, t)
    }

    fn relabel_hint(&self, labels_dir: &Path) -> String {
        format!(
            "`fram-label libero {} --out {}`",
            self.path().display(),
            labels_dir.display()
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn files_of_each_kind_open_as_their_kind_and_refuse_the_other_reader() {
        let dir = tempfile::tempdir().unwrap();
        let libero = dir.path().join("libero.hdf5");
        let robot = dir.path().join("robot.hdf5");
        for (path, format) in [(&libero, None), (&robot, Some(robot_demos::FORMAT))] {
            let f = hdf5::File::create(path).unwrap();
            let data = f.create_group("data").unwrap();
            data.create_group("demo_0").unwrap();
            if let Some(format) = format {
                crate::data::labels_file::put_str(
                    &data,
                    &crate::data::libero::Ctx::new(path),
                    "format",
                    format,
                )
                .unwrap();
            }
        }
        let out = dir.path().join("labels");
        let l = open_demo_file(&libero).unwrap();
        assert!(l.relabel_hint(&out).starts_with("`fram-label libero "));
        let r = open_demo_file(&robot).unwrap();
        assert!(r.relabel_hint(&out).contains("fram-label mcap"));
        assert_eq!(r.demo_names(), vec!["demo_0".to_string()]);

        let err = LiberoFile::open(&robot).unwrap_err().to_string();
        assert!(
            err.contains("a fram-robot-demos/1 file, not a LIBERO demo file"),
            "{err}"
        );
        let err = RobotDemosFile::open(&libero).unwrap_err().to_string();
        assert!(
            err.contains("a LIBERO file, not a robot demo file"),
            "{err}"
        );
    }
}

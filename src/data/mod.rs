//! Readers and writers for demonstration data and the label file.
pub mod augment;
pub mod batch;
pub mod cdr;
pub mod dataset;
pub mod demo_source;
pub mod files;
pub mod labels_file;
pub mod libero;
pub mod libero_writer;
pub mod mcap_reader;
pub mod mcap_writer;
pub mod recording_layout;
pub mod resize;
pub mod robot_demos;
pub mod ros_image;
pub mod ros_msg;
pub mod startup;
pub mod task;
pub(crate) mod toml_file;

pub use demo_source::{open_demo_file, DemoActions, DemoSource};

/// Turn off HDF5's advisory file locking for this process (unless the user set
/// `HDF5_USE_FILE_LOCKING` already). Our writers never expose partial files (temporary name +
/// rename), so readers need no lock; and HDF5 opens files without close-on-exec, so a child process
/// started while a file is open (a test runner, simulator workers) inherits its lock and makes
/// later opens of that file fail with "unable to lock file". Call at the start of `main`, before
/// any thread is started and before the first HDF5 call.
pub fn disable_hdf5_file_locking() {
    if std::env::var_os("HDF5_USE_FILE_LOCKING").is_none() {
        std::env::set_var("HDF5_USE_FILE_LOCKING", "FALSE");
    }
}

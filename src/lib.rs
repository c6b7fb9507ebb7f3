//! fram: FRAM (Future Representation Action Model) — trajectory labels, model, training,
//! evaluation and deployment.
//!
//! | module | owns |
//! |---|---|
//! | [`geometry`] | rotations, cameras and projection, MJCF frame chains |
//! | [`label`] | the §III-C label generator and the `fram-label` job |
//! | [`data`] | LIBERO HDF5 reader, the label file |
//! | [`model`] | the FRAM network, checkpoints, weights |
//! | [`policy`] | inference runtime shared by fram-eval and fram-deploy |
//! | [`robot`] | fram-deploy: RTDE, the servo program, grippers, cameras, the controller simulator |
//! | [`train`] | fram-train: config, optimiser, loop |
//! | [`sim`] | fram-eval: LIBERO simulator bridge, evaluation, replay |
//! | [`viz`] | pictures of labels and predictions |
//! | [`util`] | atomic file replacement and the temporaries of killed runs |
pub mod data;
pub mod geometry;
pub mod label;
pub mod model;
pub mod policy;
pub mod robot;
pub mod sim;
pub mod train;
pub mod util;
pub mod viz;

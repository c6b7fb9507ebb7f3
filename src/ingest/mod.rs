//! Recordings in, training data out: turns what a robot logged (today a dual-arm UR5e MCAP
//! recording, [`mcap`]) into fram's robot demo files and label files. [`ur_track`] resamples the
//! recorded time series onto the camera timeline and derives each arm's EE track, state and
//! actions; the labels themselves come from the shared §III-C generator ([`crate::label`]).
//!
//! Dependencies point one way: `ingest` uses `label`, `data` and `geometry`; nothing below it
//! uses `ingest`.
pub mod mcap;
pub mod ur_track;

//! Training (§IV-A): the config file, Adam with parameter groups and EMA, the training loop with
//! metrics, validation, atomic checkpoints and exact resume, and the curves plot.
pub mod config;
pub mod device_check;
mod fused;
pub mod optim;
pub mod plot;
pub mod run;
pub mod tensorboard;

//! Training (§IV-A): the config file, Adam with parameter groups and EMA, the training loop with
//! metrics, validation, atomic checkpoints and exact resume, and the curves plot.
//!
//! The submodules are private; what users need is re-exported here. `device_check` stays a
//! public namespace: `device_check::{check, CheckOptions, Report, Parity, Latency}` reads better
//! than those names at the top of `train`.
mod config;
pub mod device_check;
mod fused;
mod optim;
mod plot;
mod run;
mod tensorboard;

// The config file (`configs/*.toml`).
pub use config::{
    BestMetric, ConfigError, ConfigFile, DataConfig, Optimizer, Precision, Schedule, TrainConfig,
};
// Adam with parameter groups, and the EMA of the weights.
pub use optim::{backbone_groups, Adam, AdamConfig, Ema, ParamGroup, StepStats, BACKBONE_PREFIX};
// The curves plot of a run's `metrics.jsonl`.
pub use plot::{plot_metrics, PlotError, PlotSummary};
// TensorBoard event files of a run (fram-train writes them beside metrics.jsonl).
pub use tensorboard::{trajectory_picture, EventWriter};
// The training loop.
pub use run::{install_signal_flag, run, Progress, RunOptions, RunSummary, TrainError, TrainState};

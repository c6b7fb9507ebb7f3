//! The `configs/*.toml` file: `[model]` and `[weights]` (the model issue), `[train]` (§IV-A of the
//! paper: every value it gives is a setting here with the paper's value as the default) and
//! `[data]`. Parsing is strict: an unknown key or a wrong type is an error naming the file, the
//! line and the key.
use crate::util::invalid::Invalid;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::data::augment::AugmentConfig;
use crate::model::config::{FramConfig, Weights};

/// Optimiser (the paper uses Adam).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Optimizer {
    Adam,
}

/// Learning-rate schedule (the paper: constant).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Schedule {
    Constant,
}

/// Arithmetic precision of the forward/backward pass on CUDA (CPU always computes in f32).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    Bf16,
    F32,
}

/// The validation loss that picks the `best` checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BestMetric {
    /// L_FM + L_BC: how well the actions are predicted (the default).
    Action,
    /// The total loss of Eq. 5, which the λ-weighted trajectory terms dominate.
    Total,
}

fn d<T: Default>() -> T {
    T::default()
}

/// `[train]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub optimizer: Optimizer,
    /// Samples per optimiser step.
    pub batch_size: usize,
    /// Learning rate of everything but the pretrained ResNet backbone.
    pub lr: f64,
    /// Learning rate of the pretrained ResNet backbone (`vision.trunk`).
    pub backbone_lr: f64,
    pub schedule: Schedule,
    /// Global-norm gradient clipping threshold.
    pub grad_clip: f64,
    /// Mixed precision on CUDA (CPU always computes in f32). `bf16` is the paper's setting:
    /// activations in bf16, f32 master weights, f32 losses, gradients and optimiser state.
    pub mixed_precision: Precision,
    /// EMA decay, updated every step; the EMA weights are evaluated and checkpointed.
    pub ema_decay: f64,
    /// λ_KP and λ_ORI of Eq. 5.
    pub lambda_kp: f64,
    pub lambda_ori: f64,
    /// Passes over the training split (paper: 1000; 500 for LIBERO-Long).
    pub epochs: usize,
    /// Demos per task (per demo file) held out for validation (paper: 5 of 50).
    pub val_episodes_per_task: usize,
    /// Data augmentation at the model resolution.
    pub augment: AugmentConfig,
    /// Seed of data order, augmentation and flow noise.
    pub seed: u64,
    /// Write metrics every N steps.
    pub metrics_every: usize,
    /// Validate every N steps (0 = never).
    pub val_every: usize,
    /// Validation batches per validation.
    pub val_batches: usize,
    /// Which validation loss picks `best`: `action` (L_FM + L_BC) or `total`.
    pub best_metric: BestMetric,
    /// Keep a periodic checkpoint every N steps (besides `last` and `best`; 0 = none).
    pub checkpoint_every: usize,
    /// Update `last` every N steps.
    pub last_every: usize,
    /// Batches prepared ahead of the model by the loader thread.
    pub prefetch_batches: usize,
}

impl Default for TrainConfig {
    /// The paper's settings (§IV-A).
    fn default() -> Self {
        Self {
            optimizer: Optimizer::Adam,
            batch_size: 256,
            lr: 4e-4,
            backbone_lr: 2e-5,
            schedule: Schedule::Constant,
            grad_clip: 1.0,
            mixed_precision: Precision::Bf16,
            ema_decay: 0.995,
            lambda_kp: 20.0,
            lambda_ori: 10.0,
            epochs: 1000,
            val_episodes_per_task: 5,
            augment: AugmentConfig::paper(),
            seed: 0,
            metrics_every: 50,
            val_every: 2000,
            val_batches: 8,
            best_metric: BestMetric::Action,
            checkpoint_every: 10_000,
            last_every: 500,
            prefetch_batches: 2,
        }
    }
}

/// `[data]`: demo files or directories (relative paths are relative to the working directory);
/// label files are looked up in `labels` or, when absent, beside each demo file.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    #[serde(default = "d")]
    pub demos: Vec<PathBuf>,
    #[serde(default)]
    pub labels: Option<PathBuf>,
}

/// A whole config file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConfigFile {
    pub model: FramConfig,
    pub weights: Weights,
    #[serde(default)]
    pub train: TrainConfig,
    #[serde(default)]
    pub data: DataConfig,
}

/// A config file that could not be read, with the file, line and key when known.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}:{line}: {message}")]
    Parse {
        path: String,
        line: usize,
        message: String,
    },
    #[error("{path}: {message}")]
    Invalid { path: String, message: String },
}

impl ConfigFile {
    /// Parse TOML text strictly (unknown keys and wrong types are errors with their line).
    pub fn from_toml(text: &str, path: &str) -> Result<Self, ConfigError> {
        let f: ConfigFile = toml::from_str(text).map_err(|e| {
            let line = e
                .span()
                .map(|s| {
                    text.as_bytes()[..s.start.min(text.len())]
                        .iter()
                        .filter(|b| **b == b'\n')
                        .count()
                        + 1
                })
                .unwrap_or(0);
            ConfigError::Parse {
                path: path.into(),
                line,
                message: e.message().to_owned(),
            }
        })?;
        let invalid = |message: String| ConfigError::Invalid {
            path: path.into(),
            message,
        };
        f.model.validate().map_err(|e| invalid(e.to_string()))?;
        f.train.validate().map_err(|e| invalid(e.message))?;
        Ok(f)
    }

    /// Read a config file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml(&text, &path.display().to_string())
    }
}

impl TrainConfig {
    /// Reject values that cannot work, naming the key.
    pub fn validate(&self) -> Result<(), Invalid> {
        let pos = |x: f64| x.is_finite() && x > 0.0;
        if self.batch_size == 0 {
            return Err(Invalid::new(
                "train.batch_size",
                "train.batch_size must be ≥ 1",
            ));
        }
        for (k, v) in [
            ("train.lr", self.lr),
            ("train.backbone_lr", self.backbone_lr),
            ("train.grad_clip", self.grad_clip),
        ] {
            if !pos(v) {
                return Err(Invalid::new(k, format!("{k} must be > 0 (got {v})")));
            }
        }
        if !(self.ema_decay.is_finite() && (0.0..1.0).contains(&self.ema_decay)) {
            return Err(Invalid::new(
                "train.ema_decay",
                format!("train.ema_decay must be in [0, 1) (got {})", self.ema_decay),
            ));
        }
        if !(self.lambda_kp >= 0.0 && self.lambda_ori >= 0.0) {
            return Err(Invalid::new(
                "train.lambda_kp",
                "train.lambda_kp and train.lambda_ori must be ≥ 0",
            ));
        }
        if self.epochs == 0 || self.metrics_every == 0 || self.last_every == 0 {
            return Err(Invalid::new(
                "train.epochs",
                "train.epochs, train.metrics_every and train.last_every must be ≥ 1",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::config::Variant;

    fn configs() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("configs")
    }

    fn load(name: &str) -> ConfigFile {
        ConfigFile::load(&configs().join(name)).unwrap_or_else(|e| panic!("{e}"))
    }

    #[test]
    fn config_files_are_the_presets() {
        assert_eq!(load("paper.toml").model, FramConfig::paper(Variant::Fram));
        assert_eq!(
            load("paper-minus-feat.toml").model,
            FramConfig::paper(Variant::MinusFeat)
        );
        assert_eq!(
            load("paper-minus-traj.toml").model,
            FramConfig::paper(Variant::MinusTraj)
        );
        assert_eq!(load("tiny.toml").model, FramConfig::tiny(Variant::Fram));
        assert_eq!(load("paper.toml").weights, Weights::default());
        assert_eq!(load("paper.toml").train, TrainConfig::default());
        for suite in [
            "libero_spatial",
            "libero_object",
            "libero_goal",
            "libero_10",
        ] {
            let c = load(&format!("{suite}.toml"));
            assert_eq!(c.model, FramConfig::paper(Variant::Fram), "{suite}");
            let want = TrainConfig {
                epochs: if suite == "libero_10" { 500 } else { 1000 },
                ..TrainConfig::default()
            };
            assert_eq!(c.train, want, "{suite}");
            assert_eq!(c.data.demos, vec![PathBuf::from(format!("data/{suite}"))]);
        }
        let tiny = load("tiny.toml");
        assert_eq!(tiny.train.val_episodes_per_task, 1);
        assert!(!tiny.data.demos.is_empty());
    }

    #[test]
    fn unknown_keys_and_bad_values_name_the_line() {
        let text = std::fs::read_to_string(configs().join("tiny.toml")).expect("read");
        let bad = text.replace("d_v = 32", "d_v = 32\nd_w = 3");
        let line = bad
            .lines()
            .position(|l| l.starts_with("d_w"))
            .expect("line")
            + 1;
        let e = ConfigFile::from_toml(&bad, "tiny.toml")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains(&format!("tiny.toml:{line}")) && e.contains("d_w"),
            "{e}"
        );
        let bad = text.replace("k = 16", "k = \"sixteen\"");
        let line = bad
            .lines()
            .position(|l| l.starts_with("k = "))
            .expect("line")
            + 1;
        let e = ConfigFile::from_toml(&bad, "t.toml")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains(&format!("t.toml:{line}")) && e.contains("sixteen"),
            "{e}"
        );
        let bad = text.replace("traj_heads = 4", "traj_heads = 5");
        let e = ConfigFile::from_toml(&bad, "t.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("traj_width/traj_heads"), "{e}");
        let bad = text.replace("[train]\n", "[train]\nlearning_rate = 1.0\n");
        let e = ConfigFile::from_toml(&bad, "t.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("learning_rate"), "{e}");
        let bad = text.replace("[train]\n", "[train]\nema_decay = 1.5\n");
        let e = ConfigFile::from_toml(&bad, "t.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("train.ema_decay"), "{e}");
    }
}

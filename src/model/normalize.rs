//! Per-dimension normalisation of actions and states (what the model sees), computed once from the
//! training split when the dataset is opened, stored in every checkpoint, and undone by
//! `Policy::act`, so `fram-eval` and `fram-deploy` get actions in robot units with no code of
//! their own.
//!
//! Method: mean/std (z-score) per dimension, `x̃ = (x − μ) / σ`.
//! - Flow matching draws A_0 from N(0, I): with unit variance per action dimension every
//!   dimension gets the same signal-to-noise ratio. (q01/q99 bounds mapped to [−1, 1] leave a
//!   Gaussian-like dimension at std ≈ 0.43 and let a few outliers set the scale of the rest.)
//! - The gripper command of every arm (action dimension 6 of each 7) stays ±1: μ = 0, σ = 1, so
//!   its sign still decides open/close.
//! - σ has a floor per kind ([`ACTION_STD_FLOOR`], [`STATE_STD_FLOOR`]). A dimension that barely
//!   moves in the data (the orientation of a scripted top-down grasp) is not blown up into noise
//!   that makes every evaluation state look out of distribution.
use serde::{Deserialize, Serialize};

use crate::util::invalid::Invalid;

/// Floor of σ for action dimensions (robot units per step; UR5e moves ≈ 1e-3 m per 30 Hz frame).
pub const ACTION_STD_FLOOR: f64 = 1e-4;
/// Floor of σ for state dimensions (metres, unitless rot6d, metres of gripper opening).
pub const STATE_STD_FLOOR: f64 = 0.05;
/// Value of [`Normalization::method`].
pub const METHOD: &str = "mean_std";

/// Mean and standard deviation of each dimension.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DimStats {
    pub mean: Vec<f64>,
    /// σ after the floor (never 0).
    pub std: Vec<f64>,
}

impl DimStats {
    /// Statistics of flat row-major rows of width `dim`; dimensions in `keep` get μ = 0, σ = 1.
    pub fn from_rows<'a>(
        rows: impl Iterator<Item = &'a [f64]>,
        dim: usize,
        keep: &[usize],
        floor: f64,
    ) -> Self {
        let (mut n, mut sum, mut sq) = (0f64, vec![0f64; dim], vec![0f64; dim]);
        for r in rows {
            for (c, x) in r.iter().take(dim).enumerate() {
                sum[c] += x;
                sq[c] += x * x;
            }
            n += 1.0;
        }
        let n = n.max(1.0);
        let mut mean = Vec::with_capacity(dim);
        let mut std = Vec::with_capacity(dim);
        for c in 0..dim {
            if keep.contains(&c) {
                mean.push(0.0);
                std.push(1.0);
                continue;
            }
            let m = sum[c] / n;
            let var = (sq[c] / n - m * m).max(0.0);
            mean.push(m);
            std.push(var.sqrt().max(floor));
        }
        Self { mean, std }
    }

    /// μ = 0, σ = 1 everywhere.
    pub fn identity(dim: usize) -> Self {
        Self {
            mean: vec![0.0; dim],
            std: vec![1.0; dim],
        }
    }

    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Normalise flat rows of width [`Self::dim`] in place.
    pub fn normalize(&self, x: &mut [f32]) {
        let d = self.dim().max(1);
        for (i, v) in x.iter_mut().enumerate() {
            let c = i % d;
            *v = ((f64::from(*v) - self.mean[c]) / self.std[c]) as f32;
        }
    }

    /// Undo [`Self::normalize`] in place.
    pub fn denormalize(&self, x: &mut [f32]) {
        let d = self.dim().max(1);
        for (i, v) in x.iter_mut().enumerate() {
            let c = i % d;
            *v = (f64::from(*v) * self.std[c] + self.mean[c]) as f32;
        }
    }
}

/// The statistics a checkpoint carries.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalization {
    /// `METHOD` (`"mean_std"`).
    pub method: String,
    pub action: DimStats,
    pub state: DimStats,
    /// Action dimensions kept as they are (the gripper command of each arm).
    pub gripper_dims: Vec<usize>,
    /// Training frames the statistics were computed from.
    pub frames: usize,
}

/// The gripper-command dimensions of `action_dim` actions: dimension 6 of every 7 (one per arm);
/// the last one if the width is not a multiple of 7.
pub fn gripper_dims(action_dim: usize) -> Vec<usize> {
    if action_dim > 0 && action_dim % 7 == 0 {
        (0..action_dim / 7).map(|a| a * 7 + 6).collect()
    } else {
        action_dim.checked_sub(1).into_iter().collect()
    }
}

impl Normalization {
    /// Statistics of action rows (width `action_dim`) and state rows (width `state_dim`).
    pub fn from_data<'a>(
        actions: impl Iterator<Item = &'a [f64]>,
        action_dim: usize,
        states: impl Iterator<Item = &'a [f64]>,
        state_dim: usize,
    ) -> Self {
        let grip = gripper_dims(action_dim);
        let mut frames = 0;
        let action = DimStats::from_rows(
            actions.inspect(|_| frames += 1),
            action_dim,
            &grip,
            ACTION_STD_FLOOR,
        );
        let state = DimStats::from_rows(states, state_dim, &[], STATE_STD_FLOOR);
        Self {
            method: METHOD.into(),
            action,
            state,
            gripper_dims: grip,
            frames,
        }
    }

    /// No scaling at all (tests and benchmarks of untrained models only; say so where used).
    pub fn identity(action_dim: usize, state_dim: usize) -> Self {
        Self {
            method: METHOD.into(),
            action: DimStats::identity(action_dim),
            state: DimStats::identity(state_dim),
            gripper_dims: gripper_dims(action_dim),
            frames: 0,
        }
    }

    /// A message when these statistics cannot serve a model of these widths.
    pub fn check(&self, action_dim: usize, state_dim: usize) -> Result<(), Invalid> {
        if self.method != METHOD {
            return Err(Invalid::new(
                "method",
                format!("normalization method {:?} is not {METHOD:?}", self.method),
            ));
        }
        let ok = |s: &DimStats, d: usize| {
            s.mean.len() == d
                && s.std.len() == d
                && s.std.iter().all(|x| x.is_finite() && *x > 0.0)
                && s.mean.iter().all(|x| x.is_finite())
        };
        if !ok(&self.action, action_dim) {
            return Err(Invalid::new(
                "action",
                format!("action statistics are not {action_dim} finite (mean, std > 0) pairs"),
            ));
        }
        if !ok(&self.state, state_dim) {
            return Err(Invalid::new(
                "state",
                format!("state statistics are not {state_dim} finite (mean, std > 0) pairs"),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_std_keeps_the_gripper_and_floors_sigma() {
        // 3 frames of 7-D actions: dims 0..2 vary, 3 is constant, 6 is the gripper.
        let rows: Vec<[f64; 7]> = vec![
            [0.001, 0.1, -2.0, 0.5, 0.0, 0.0, -1.0],
            [0.002, 0.3, -4.0, 0.5, 0.0, 0.0, 1.0],
            [0.003, 0.5, -6.0, 0.5, 0.0, 0.0, 1.0],
        ];
        let s = DimStats::from_rows(rows.iter().map(|r| &r[..]), 7, &[6], 1e-4);
        assert!((s.mean[0] - 0.002).abs() < 1e-12);
        assert!((s.std[2] - (8.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!(s.std[3], 1e-4);
        assert_eq!((s.mean[6], s.std[6]), (0.0, 1.0));
        let mut x: Vec<f32> = rows.iter().flatten().map(|v| *v as f32).collect();
        let orig = x.clone();
        s.normalize(&mut x);
        // The gripper keeps its sign and value; the constant dim maps to 0.
        assert_eq!(x[6], -1.0);
        assert_eq!(x[13], 1.0);
        assert!(x[3].abs() < 1e-3);
        // Varying dims have unit std.
        let col: Vec<f64> = (0..3).map(|r| f64::from(x[r * 7 + 1])).collect();
        let m = col.iter().sum::<f64>() / 3.0;
        let sd = (col.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / 3.0).sqrt();
        assert!((sd - 1.0).abs() < 1e-5, "{sd}");
        s.denormalize(&mut x);
        for (a, b) in x.iter().zip(&orig) {
            assert!((a - b).abs() < 1e-5 * b.abs().max(1e-3), "{a} {b}");
        }
    }

    #[test]
    fn gripper_dims_per_arm() {
        assert_eq!(gripper_dims(7), vec![6]);
        assert_eq!(gripper_dims(14), vec![6, 13]);
        assert_eq!(gripper_dims(4), vec![3]);
        assert!(gripper_dims(0).is_empty());
    }

    #[test]
    fn check_names_what_is_wrong() {
        let n = Normalization::identity(7, 10);
        assert!(n.check(7, 10).is_ok());
        let e = n.check(14, 10).unwrap_err();
        assert_eq!(e.setting, "action");
        assert!(e.message.contains("action statistics"));
        let e = n.check(7, 20).unwrap_err();
        assert_eq!(e.setting, "state");
        assert!(e.to_string().contains("state statistics"));
        let mut bad = n.clone();
        bad.state.std[2] = 0.0;
        assert!(bad.check(7, 10).is_err());
    }
}

//! The model configuration: every width of FRAM, the ablation variant, and the paper's presets.
//!
//! Widths follow `DESIGN.md` ("Widths and choices the paper leaves open"), which reproduce the
//! paper's parameter counts (FRAM 138.7 M, −Feat 137 M, −Traj 129 M, frozen SigLIP text tower
//! included).
use serde::{Deserialize, Serialize};

use super::siglip_text::SiglipTextConfig;

/// Which parts of FRAM are present (paper §IV, ablations).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    /// The full model.
    Fram,
    /// −Feat: no trajectory-guided local features f_local.
    MinusFeat,
    /// −Traj: no trajectory predictor, no f_local, no trajectory tokens.
    MinusTraj,
}

impl Variant {
    /// Has the trajectory predictor (and its losses, the trajectory embedding and tokens).
    pub fn has_trajectory(self) -> bool {
        self != Variant::MinusTraj
    }
    /// Has f_local.
    pub fn has_local(self) -> bool {
        self == Variant::Fram
    }
}

/// FRAM widths and sizes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FramConfig {
    pub variant: Variant,
    /// Camera views, in label order (LIBERO: agentview, eye_in_hand).
    pub views: Vec<String>,
    /// State size (LIBERO 10, dual UR5e 20).
    pub state_dim: usize,
    /// Action size d_a (LIBERO 7, dual UR5e 14).
    pub action_dim: usize,
    /// Trajectory points per view, K.
    pub k: usize,
    /// Action chunk length H.
    pub horizon: usize,
    /// Input image side (pixels).
    pub image_size: usize,
    /// SigLIP text tower.
    pub text: SiglipTextConfig,
    /// Visual feature width d_v after the 1×1 projection.
    pub d_v: usize,
    /// State MLP width.
    pub state_width: usize,
    /// g_t MLP width.
    pub global_width: usize,
    /// Trajectory decoder: width, heads, FFN width, layers.
    pub traj_width: usize,
    pub traj_heads: usize,
    pub traj_ffn: usize,
    pub traj_layers: usize,
    /// Local features: attention heads and MLP hidden width.
    pub local_heads: usize,
    pub local_hidden: usize,
    /// Trajectory embedding MLP width.
    pub traj_embed_width: usize,
    /// Action expert: width, blocks, heads, FFN / FiLM-MLP width.
    pub expert_width: usize,
    pub expert_blocks: usize,
    pub expert_heads: usize,
    pub expert_ffn: usize,
    /// BC head hidden width.
    pub bc_width: usize,
    /// Flow-matching Euler steps at inference.
    pub flow_steps: usize,
    /// Neighbourhood radius of the local sampler (1 = 3×3).
    pub sample_radius: usize,
    /// Smooth-L1 β of L_KP and L_ORI.
    pub smooth_l1_beta: f64,
}

impl FramConfig {
    /// The paper's LIBERO model (`configs/paper.toml`).
    pub fn paper(variant: Variant) -> Self {
        Self {
            variant,
            views: vec!["agentview".into(), "eye_in_hand".into()],
            state_dim: 10,
            action_dim: 7,
            k: 16,
            horizon: 16,
            image_size: 224,
            text: SiglipTextConfig::base(),
            d_v: 256,
            state_width: 256,
            global_width: 512,
            traj_width: 256,
            traj_heads: 8,
            traj_ffn: 1024,
            traj_layers: 2,
            local_heads: 8,
            local_hidden: 384,
            traj_embed_width: 256,
            expert_width: 384,
            expert_blocks: 4,
            expert_heads: 6,
            expert_ffn: 1536,
            bc_width: 512,
            flow_steps: 10,
            sample_radius: 1,
            smooth_l1_beta: 1.0,
        }
    }

    /// A small model for tests and CPU work (`configs/tiny.toml`): same structure, narrow widths,
    /// a tiny text tower, 64-px images.
    pub fn tiny(variant: Variant) -> Self {
        Self {
            image_size: 64,
            text: SiglipTextConfig {
                vocab_size: 128,
                hidden_size: 32,
                intermediate_size: 64,
                num_hidden_layers: 1,
                num_attention_heads: 2,
                max_position_embeddings: 64,
                layer_norm_eps: 1e-6,
            },
            d_v: 32,
            state_width: 32,
            global_width: 64,
            traj_width: 32,
            traj_heads: 4,
            traj_ffn: 64,
            traj_layers: 1,
            local_heads: 4,
            local_hidden: 48,
            traj_embed_width: 32,
            expert_width: 48,
            expert_blocks: 2,
            expert_heads: 4,
            expert_ffn: 96,
            bc_width: 64,
            flow_steps: 4,
            ..Self::paper(variant)
        }
    }

    /// Width of the condition vector c_t = [g_t; trajectory embedding; f_local per view].
    pub fn cond_dim(&self) -> usize {
        let mut d = self.global_width;
        if self.variant.has_trajectory() {
            d += self.traj_embed_width;
        }
        if self.variant.has_local() {
            d += self.views.len() * self.d_v;
        }
        d
    }

    /// Floats per trajectory point (u, v, d, 6-D orientation offset).
    pub const POINT_DIM: usize = crate::geometry::layout::POINT_DIM;

    /// Reject inconsistent widths, naming the setting.
    pub fn validate(&self) -> Result<(), InvalidConfig> {
        let bad = |setting: &'static str, reason: String| Err(InvalidConfig { setting, reason });
        let div = |a: usize, b: usize, setting: &'static str| {
            if b == 0 || a % b != 0 {
                bad(setting, format!("width {a} is not divisible by {b} heads"))
            } else {
                Ok(())
            }
        };
        div(self.traj_width, self.traj_heads, "traj_width/traj_heads")?;
        div(self.d_v, self.local_heads, "d_v/local_heads")?;
        div(
            self.expert_width,
            self.expert_heads,
            "expert_width/expert_heads",
        )?;
        div(
            self.text.hidden_size,
            self.text.num_attention_heads,
            "text.hidden_size/num_attention_heads",
        )?;
        if self.d_v != self.traj_width {
            return bad(
                "traj_width",
                format!(
                    "{} must equal d_v ({}): image tokens enter the trajectory decoder as they are",
                    self.traj_width, self.d_v
                ),
            );
        }
        if self.views.is_empty() {
            return bad("views", "at least one view".into());
        }
        if self.k < 3 {
            return bad(
                "k",
                "at least 3 points (L_KP uses second differences)".into(),
            );
        }
        if self.image_size < 32 || self.image_size % 16 != 0 {
            return bad(
                "image_size",
                format!(
                    "{} must be a multiple of 16 and ≥ 32 (ResNet stride 16)",
                    self.image_size
                ),
            );
        }
        if self.horizon == 0 || self.flow_steps == 0 || self.state_dim == 0 || self.action_dim == 0
        {
            return bad(
                "horizon/flow_steps/state_dim/action_dim",
                "each must be ≥ 1".into(),
            );
        }
        Ok(())
    }
}

/// A [`FramConfig`] whose settings contradict each other: the setting (as named in the
/// `[model]` table of a config file) and why.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{setting}: {reason}")]
pub struct InvalidConfig {
    pub setting: &'static str,
    pub reason: String,
}

/// Where pretrained weights come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Weights {
    /// SigLIP (text tower + tokenizer).
    pub text: super::checkpoint::WeightSourceSpec,
    /// ImageNet ResNet-18 (torchvision layout), or absent for random initialisation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub resnet: Option<super::checkpoint::WeightSourceSpec>,
}

impl Default for Weights {
    fn default() -> Self {
        Self {
            text: super::checkpoint::WeightSourceSpec::hub(
                "google/siglip-base-patch16-224",
                "main",
            ),
            resnet: Some(super::checkpoint::WeightSourceSpec::hub(
                "timm/resnet18.tv_in1k",
                "main",
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid_and_contradictions_name_their_setting() {
        for v in [Variant::Fram, Variant::MinusFeat, Variant::MinusTraj] {
            assert_eq!(FramConfig::tiny(v).validate(), Ok(()));
            assert_eq!(FramConfig::paper(v).validate(), Ok(()));
        }
        let mut c = FramConfig::tiny(Variant::Fram);
        c.traj_heads += 1;
        assert_eq!(c.validate().unwrap_err().setting, "traj_width/traj_heads");
        let mut c = FramConfig::tiny(Variant::Fram);
        c.k = 2;
        let e = c.validate().unwrap_err();
        assert_eq!(e.setting, "k");
        assert!(e.to_string().starts_with("k: at least 3"), "{e}");
        let mut c = FramConfig::tiny(Variant::Fram);
        c.image_size = 40;
        assert_eq!(c.validate().unwrap_err().setting, "image_size");
    }
}

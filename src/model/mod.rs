//! FRAM in candle (§III B–D of the paper): encoders, FiLM, trajectory decoders, the
//! trajectory-guided sampler, the flow-matching action expert, losses, ablations, parameter
//! accounting and checkpoints.
//!
//! The submodules are private or crate-private (the rest of the crate reaches in through
//! `crate::model::<submodule>` paths); what users need is re-exported here. `checkpoint` stays
//! a public namespace: `checkpoint::{save, load, read_meta, paths, FORMAT}` reads better than
//! those names at the top of `model`.
pub(crate) mod batchnorm;
mod bcast;
mod bn_eval;
pub mod checkpoint;
pub(crate) mod config;
mod conv;
mod fram;
pub(crate) mod heap;
pub(crate) mod hub;
pub(crate) mod init;
mod kernel_util;
mod layers;
mod loss;
pub(crate) mod normalize;
mod pool;
pub(crate) mod resnet;
mod rowwise;
pub(crate) mod sampler;
pub(crate) mod siglip_text;
mod skinny;
pub(crate) mod threads;
pub(crate) mod toy_text;

// The network, its configuration and its inputs and outputs.
pub use config::{FramConfig, InvalidConfig, Variant, Weights};
pub use fram::{
    euler_integrate, Batch, Condition, ExpertCache, FlowNoise, Fram, LossWeights, Losses,
    Observation, Targets,
};
pub use init::seeded_var_builder;
pub use loss::{flow_interpolation, masked_mse};
pub use resnet::{BatchNorm2d, ResNet18Trunk};
// The normalisation a checkpoint carries.
pub use normalize::{DimStats, Normalization, ACTION_STD_FLOOR, STATE_STD_FLOOR};
// Pretrained and toy weights.
pub use hub::{HubError, LoadError, WeightSource};
pub use siglip_text::{CacheStats, SiglipTextConfig, SiglipTextModel, TextEncoder, TextError};
pub use toy_text::{tokenizer_json, toy_text_encoder};
// Process set-up the binaries and benches do first.
pub use heap::keep_freed_memory;
pub use threads::fix_thread_count;

use candle_core::Var;
use candle_nn::VarMap;

pub use resnet::is_bn_buffer as is_buffer;

/// The trainable variables of `varmap` (everything but the batch-norm buffers), sorted by name:
/// what the optimiser, the EMA and the parameter counts take.
pub fn trainable_vars(varmap: &VarMap) -> Vec<(String, Var)> {
    let data = varmap.data().lock().unwrap_or_else(|e| e.into_inner());
    let mut v: Vec<(String, Var)> = data
        .iter()
        .filter(|(n, _)| !is_buffer(n))
        .map(|(n, v)| (n.clone(), v.clone()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// Trainable parameters per module group (name prefix up to `depth` components), sorted by name,
/// excluding buffers.
pub fn param_breakdown(varmap: &VarMap, depth: usize) -> Vec<(String, usize)> {
    let mut groups = std::collections::BTreeMap::<String, usize>::new();
    let data = varmap.data().lock().unwrap_or_else(|e| e.into_inner());
    for (name, var) in data.iter() {
        if is_buffer(name) {
            continue;
        }
        let parts: Vec<&str> = name.split('.').collect();
        // Leaf tensors and generic containers (`layers`) report under their parent module.
        let mut n = depth.min(parts.len()).max(1);
        while n > 1 && matches!(parts[n - 1], "layers" | "weight" | "bias") {
            n -= 1;
        }
        *groups.entry(parts[..n].join(".")).or_default() += var.elem_count();
    }
    groups.into_iter().collect()
}

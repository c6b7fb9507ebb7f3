//! FRAM in candle (§III B–D of the paper): encoders, FiLM, trajectory decoders, the
//! trajectory-guided sampler, the flow-matching action expert, losses, ablations, parameter
//! accounting and checkpoints.
pub(crate) mod batchnorm;
pub(crate) mod bcast;
pub(crate) mod bn_eval;
pub mod checkpoint;
pub mod config;
pub(crate) mod conv;
pub mod fram;
pub mod heap;
pub mod hub;
pub mod init;
mod kernel_util;
pub mod layers;
pub mod loss;
pub mod normalize;
pub(crate) mod pool;
pub mod resnet;
pub(crate) mod rowwise;
pub mod sampler;
pub mod siglip_text;
pub(crate) mod skinny;
pub mod threads;
pub mod toy_text;

pub use config::{FramConfig, Variant};
pub use fram::{
    euler_integrate, Batch, Condition, ExpertCache, FlowNoise, Fram, LossWeights, Losses,
    Observation, Targets,
};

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

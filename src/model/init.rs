//! Seeded parameter initialisation: a [`VarBuilder`] that creates the model's variables in a
//! [`VarMap`] exactly as `VarBuilder::from_varmap` does (same `Init` hints), but draws the random
//! values from a generator seeded by (seed, variable name), so a training run starts from the same
//! weights every time and does not depend on the order modules are built in.
use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::init::{FanInOut, NormalOrUniform};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};

use crate::util::rng::SplitMix64;

struct Seeded {
    varmap: VarMap,
    seed: u64,
}

fn name_hash(name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

fn sample(init: Init, shape: &Shape, rng: &mut SplitMix64) -> Vec<f32> {
    let n = shape.elem_count();
    let uniform = |lo: f64, up: f64, rng: &mut SplitMix64| -> Vec<f32> {
        (0..n)
            .map(|_| (lo + (up - lo) * rng.uniform()) as f32)
            .collect()
    };
    let normal = |mean: f64, std: f64, rng: &mut SplitMix64| -> Vec<f32> {
        (0..n).map(|_| (mean + std * rng.normal()) as f32).collect()
    };
    match init {
        Init::Const(c) => vec![c as f32; n],
        Init::Uniform { lo, up } => uniform(lo, up, rng),
        Init::Randn { mean, stdev } => normal(mean, stdev, rng),
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            let fan: FanInOut = fan;
            let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
            match dist {
                NormalOrUniform::Uniform => {
                    let b = 3f64.sqrt() * std;
                    uniform(-b, b, rng)
                }
                NormalOrUniform::Normal => normal(0.0, std, rng),
            }
        }
    }
}

impl SimpleBackend for Seeded {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let mut data = self
            .varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?;
        if let Some(v) = data.get(name) {
            if v.shape() != &s {
                candle_core::bail!("{name}: shape {:?} requested, {:?} exists", s, v.shape());
            }
            return Ok(v.as_tensor().clone());
        }
        let mut rng = SplitMix64::new(self.seed ^ name_hash(name));
        let values = sample(h, &s, &mut rng);
        let t = Tensor::from_vec(values, s, dev)?.to_dtype(dtype)?;
        let var = Var::from_tensor(&t)?;
        data.insert(name.to_owned(), var.clone());
        Ok(var.as_tensor().clone())
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        let data = self
            .varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?;
        match data.get(name) {
            Some(v) => Ok(v.as_tensor().clone()),
            None => candle_core::bail!("{name}: no such variable"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap
            .data()
            .lock()
            .map(|d| d.contains_key(name))
            .unwrap_or(false)
    }
}

/// A builder whose new variables land in `varmap`, initialised from `seed`.
pub fn seeded_var_builder(
    varmap: &VarMap,
    seed: u64,
    dtype: DType,
    device: &Device,
) -> VarBuilder<'static> {
    VarBuilder::from_backend(
        Box::new(Seeded {
            varmap: varmap.clone(),
            seed,
        }),
        dtype,
        device.clone(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{Fram, FramConfig, Variant};

    fn build(seed: u64) -> VarMap {
        let vm = VarMap::new();
        Fram::new(
            &FramConfig::tiny(Variant::Fram),
            seeded_var_builder(&vm, seed, DType::F32, &Device::Cpu),
        )
        .expect("model");
        vm
    }

    fn values(vm: &VarMap, name: &str) -> Vec<f32> {
        vm.data().lock().expect("lock")[name]
            .flatten_all()
            .and_then(|t| t.to_vec1())
            .expect("values")
    }

    #[test]
    fn same_seed_same_weights_other_seed_other_weights() {
        let (a, b, c) = (build(3), build(3), build(4));
        let names: Vec<String> = a.data().lock().expect("lock").keys().cloned().collect();
        assert!(names.len() > 50);
        for n in &names {
            assert_eq!(values(&a, n), values(&b, n), "{n}");
        }
        let w = "expert.blocks.0.ffn.layers.0.weight";
        assert_ne!(values(&a, w), values(&c, w));
        // Hints are honoured: LayerNorm weights are ones, linear weights within ±1/√in.
        assert!(values(&a, "expert.norm_out.weight")
            .iter()
            .all(|x| *x == 1.0));
        let bound = 1.0 / (48f32).sqrt();
        assert!(values(&a, w).iter().all(|x| x.abs() <= bound));
    }
}

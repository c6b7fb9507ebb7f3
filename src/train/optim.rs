//! Optimiser state for `fram-train`: Adam with parameter groups, global-norm gradient
//! clipping, and an exponential moving average (EMA) of the weights.
//!
//! Paper §IV-A ("Training"): Adam, learning rate 4×10⁻⁴ (2×10⁻⁵ for the pretrained
//! vision backbone), a constant schedule, gradient clipping with a maximum global norm
//! of 1.0, and an EMA of the parameters (decay 0.995) updated every step and used for
//! evaluation and checkpoints.
//!
//! `candle_nn::AdamW` is not used because its moment estimates are private: they cannot
//! be written to a checkpoint, and training must resume *exactly* — N steps, save, load,
//! N more steps gives bit-for-bit the same weights (on CPU) as 2N steps in one run.
//! [`Adam::state`] / [`Adam::load_state`] and [`Ema::tensors`] / [`Ema::load`] expose
//! everything needed for that as named tensors that round-trip through safetensors.
//!
//! Numerics: every update is computed with plain, detached tensor ops in `f32` (the
//! moments and the EMA shadow weights are always stored in `f32`, whatever the dtype of
//! the vars; keep the trainable vars themselves in `f32` as master weights, since an
//! update computed in `f32` and cast back to `bf16` mostly rounds away). No autograd
//! graph is built and the result is deterministic for a given device. Scalars such as
//! the bias corrections are computed in `f64` on the host and enter the kernels as
//! `affine` coefficients.

use std::collections::{HashMap, HashSet};

use candle_core::{backprop::GradStore, bail, DType, Device, Result, Tensor, Var};

use super::fused;

/// A set of trainable variables sharing one learning rate, e.g. `"backbone"` at
/// 2×10⁻⁵ and `"rest"` at 4×10⁻⁴ (paper §IV-A).
pub struct ParamGroup {
    /// Group name, used by [`Adam::set_lr`]; unique within one [`Adam`].
    pub name: String,
    /// Learning rate η of this group.
    pub lr: f64,
    /// The group's variables with their (globally unique) names; the names key the
    /// checkpoint tensors `m.<name>`, `v.<name>`, `t.<name>`.
    pub vars: Vec<(String, Var)>,
}

/// Name prefix of the pretrained ResNet-18 trunk's variables in a FRAM `VarMap`
/// (`Fram::new` builds the trunk under `vision.trunk`, where `init_resnet18` loads the
/// ImageNet weights): the vars the backbone learning rate applies to.
pub const BACKBONE_PREFIX: &str = "vision.trunk.";

/// The two learning-rate groups of paper §IV-A: `"backbone"` at `backbone_lr` with every var
/// whose name starts with [`BACKBONE_PREFIX`], and `"rest"` at `lr` with all the others (the
/// order of `vars` is kept within each group). Pass trainable vars only (no batch-norm
/// buffers).
pub fn backbone_groups(vars: &[(String, Var)], backbone_lr: f64, lr: f64) -> Vec<ParamGroup> {
    let (backbone, rest): (Vec<_>, Vec<_>) = vars
        .iter()
        .cloned()
        .partition(|(n, _)| n.starts_with(BACKBONE_PREFIX));
    vec![
        ParamGroup {
            name: "backbone".into(),
            lr: backbone_lr,
            vars: backbone,
        },
        ParamGroup {
            name: "rest".into(),
            lr,
            vars: rest,
        },
    ]
}

/// Hyper-parameters of Adam shared by all groups (the learning rate is per group).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamConfig {
    /// β₁, decay of the first-moment estimate m.
    pub beta1: f64,
    /// β₂, decay of the second-moment estimate v.
    pub beta2: f64,
    /// ε added to √v̂ in the denominator.
    pub eps: f64,
    /// L2 penalty λ added to the gradient (g ← g + λθ) before the moment updates, as
    /// `torch.optim.Adam` does (not decoupled AdamW decay). Applied after clipping.
    pub weight_decay: f64,
}

impl Default for AdamConfig {
    /// PyTorch's `torch.optim.Adam` defaults: β₁ = 0.9, β₂ = 0.999, ε = 1e-8, λ = 0.
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
        }
    }
}

/// What one [`Adam::step`] saw.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepStats {
    /// Global L2 norm ‖g‖₂ over the gradients of all vars that have one, before
    /// clipping. Not finite (NaN/∞) means the step was skipped and nothing changed.
    pub grad_norm: f64,
    /// Factor the gradients were multiplied by: c / (‖g‖₂ + 1e-6) when clipped, 1.0 when
    /// not clipped (and 1.0 for a skipped, non-finite step).
    pub clip_scale: f64,
}

/// Per-variable optimiser state.
struct Slot {
    /// Var name, globally unique.
    name: String,
    /// The trainable variable θ.
    var: Var,
    /// First moment m (f32, on the var's device).
    m: Tensor,
    /// Second moment v (f32, on the var's device).
    v: Tensor,
    /// Number of updates this var received (torch's per-parameter `step`); bias
    /// corrections use it, so a var that missed a gradient is corrected like torch does.
    t: u64,
}

/// One group of slots with its learning rate.
struct Group {
    name: String,
    lr: f64,
    slots: Vec<Slot>,
}

/// Adam (Kingma & Ba), numerically the update of `torch.optim.Adam` (non-fused,
/// `amsgrad=False`), with per-group learning rates and global-norm clipping.
///
/// Per var with gradient g, at its step t:
/// m ← β₁m + (1−β₁)g; v ← β₂v + (1−β₂)g²; m̂ = m/(1−β₁ᵗ); v̂ = v/(1−β₂ᵗ);
/// θ ← θ − η·m̂/(√v̂ + ε).
pub struct Adam {
    groups: Vec<Group>,
    cfg: AdamConfig,
    /// Number of applied (not skipped) calls of [`Adam::step`].
    steps: u64,
    /// Whether the in-place kernels of `fused` may be used (tests compare both paths).
    fused: bool,
}

/// Name of the global step counter in [`Adam::state`].
const STEP_KEY: &str = "step";

/// Builds an i64 scalar tensor on the CPU holding a step counter.
fn counter_tensor(n: u64, what: &str) -> Result<Tensor> {
    let Ok(n) = i64::try_from(n) else {
        bail!("optim: counter {what} = {n} does not fit in i64");
    };
    Tensor::new(n, &Device::Cpu)
}

/// Reads a counter written by [`counter_tensor`]: a one-element i64 tensor, ≥ 0.
fn read_counter(t: &Tensor, key: &str) -> Result<u64> {
    if t.dtype() != DType::I64 {
        bail!(
            "optim: state tensor {key:?} has dtype {:?}, expected I64",
            t.dtype()
        );
    }
    let vals = t.flatten_all()?.to_vec1::<i64>()?;
    match vals.as_slice() {
        [n] => match u64::try_from(*n) {
            Ok(n) => Ok(n),
            Err(_) => bail!("optim: state tensor {key:?} is negative ({n})"),
        },
        _ => bail!(
            "optim: state tensor {key:?} has {} elements, expected 1",
            vals.len()
        ),
    }
}

/// Looks up `key` and checks it is an f32 tensor of `shape`; returns a private copy on
/// `device` (so the caller's tensor is never aliased).
fn take_f32(
    state: &HashMap<String, Tensor>,
    key: &str,
    shape: &candle_core::Shape,
    device: &Device,
) -> Result<Tensor> {
    let Some(t) = state.get(key) else {
        bail!("optim: state tensor {key:?} is missing");
    };
    if t.dtype() != DType::F32 {
        bail!(
            "optim: state tensor {key:?} has dtype {:?}, expected F32",
            t.dtype()
        );
    }
    if t.shape() != shape {
        bail!(
            "optim: state tensor {key:?} has shape {:?}, expected {:?}",
            t.shape(),
            shape
        );
    }
    let t = t.detach();
    if t.device().same_device(device) {
        t.copy()
    } else {
        t.to_device(device)
    }
}

impl Adam {
    /// Creates the optimiser with zero moments for every var.
    ///
    /// Errors on duplicate group names, duplicate var names (across all groups), the
    /// same var appearing twice, a non-float var, or a non-finite / negative learning
    /// rate.
    pub fn new(groups: Vec<ParamGroup>, cfg: AdamConfig) -> Result<Self> {
        let mut group_names = HashSet::new();
        let mut var_names = HashSet::new();
        let mut var_ids = HashSet::new();
        let mut out = Vec::with_capacity(groups.len());
        for g in groups {
            if !group_names.insert(g.name.clone()) {
                bail!("optim: duplicate parameter group name {:?}", g.name);
            }
            check_lr(&g.name, g.lr)?;
            let mut slots = Vec::with_capacity(g.vars.len());
            for (name, var) in g.vars {
                if !var_names.insert(name.clone()) {
                    bail!("optim: duplicate var name {name:?}");
                }
                if !var_ids.insert(var.as_tensor().id()) {
                    bail!("optim: var {name:?} appears more than once");
                }
                if !var.dtype().is_float() {
                    bail!("optim: var {name:?} has non-float dtype {:?}", var.dtype());
                }
                let m = Tensor::zeros(var.shape(), DType::F32, var.device())?;
                let v = Tensor::zeros(var.shape(), DType::F32, var.device())?;
                slots.push(Slot {
                    name,
                    var,
                    m,
                    v,
                    t: 0,
                });
            }
            out.push(Group {
                name: g.name,
                lr: g.lr,
                slots,
            });
        }
        Ok(Self {
            groups: out,
            cfg,
            steps: 0,
            fused: true,
        })
    }

    /// The configuration this optimiser was built with.
    pub fn config(&self) -> AdamConfig {
        self.cfg
    }

    /// One optimiser step from the gradients in `grads`.
    ///
    /// Computes the global L2 norm over all grads of all groups; if `clip` is `Some(c)`
    /// and the norm exceeds c, scales all grads by c/(norm + 1e-6) (as
    /// `torch.nn.utils.clip_grad_norm_`). If the norm is not finite, returns `Ok(stats)`
    /// **without** updating any var, moment or counter (the caller should stop the run).
    /// Vars without a gradient in `grads` are skipped: their values, moments and
    /// per-var step count are untouched (as torch skips params whose `.grad` is None).
    pub fn step(&mut self, grads: &GradStore, clip: Option<f64>) -> Result<StepStats> {
        self.step_inner(grads, clip, None).map(|(stats, _)| stats)
    }

    /// [`Adam::step`] followed by [`Ema::update`] of `vars`, with the same values bit for bit;
    /// where the fused CPU kernels apply, each var's weights, moments and EMA shadow are
    /// updated in one pass over its buffers. A skipped (non-finite) step updates nothing.
    pub fn step_with_ema(
        &mut self,
        grads: &GradStore,
        clip: Option<f64>,
        ema: &mut Ema,
        vars: &[(String, Var)],
    ) -> Result<StepStats> {
        if ema.is_swapped() {
            bail!("optim: EMA update while the EMA weights are swapped in");
        }
        // Checked before the step, so that a mismatch changes nothing; the indices serve the
        // update of the vars the fused step did not reach.
        let idx = ema.match_vars(vars)?;
        let (stats, done) = self.step_inner(grads, clip, Some(ema))?;
        if stats.grad_norm.is_finite() {
            ema.update_except(vars, idx, &done)?;
        }
        Ok(stats)
    }

    /// The vars' gradients as (group, slot, f32 gradient), in a fixed order, and their global
    /// L2 norm. The per-var sums of squares are taken on the CPU in f32 by one read-only pass
    /// each (`fused::sum_squares`, on both paths, so that they clip alike), elsewhere as tensors
    /// reduced on their device.
    #[allow(clippy::type_complexity)]
    fn gradients(&self, grads: &GradStore) -> Result<(Vec<(usize, usize, Tensor)>, f64)> {
        let mut present: Vec<(usize, usize, Tensor)> = Vec::new();
        let mut host_sumsq: Vec<f64> = Vec::new();
        let mut sumsq: Vec<Tensor> = Vec::new();
        for (gi, g) in self.groups.iter().enumerate() {
            for (si, s) in g.slots.iter().enumerate() {
                if let Some(grad) = grads.get(s.var.as_tensor()) {
                    if grad.shape() != s.var.shape() {
                        bail!(
                            "optim: gradient of {:?} has shape {:?}, var has {:?}",
                            s.name,
                            grad.shape(),
                            s.var.shape()
                        );
                    }
                    let grad = grad.detach().to_dtype(DType::F32)?;
                    match fused::sum_squares(&grad) {
                        Some(q) => host_sumsq.push(q),
                        None => sumsq.push(grad.sqr()?.sum_all()?),
                    }
                    present.push((gi, si, grad));
                }
            }
        }
        // One host transfer when all vars share a device; the cross-var sum is done in
        // f64 on the host in a fixed order.
        let per_var: Vec<f32> = match sumsq.first() {
            None => Vec::new(),
            Some(first) if sumsq.iter().all(|t| t.device().same_device(first.device())) => {
                Tensor::stack(&sumsq, 0)?.to_vec1::<f32>()?
            }
            Some(_) => sumsq
                .iter()
                .map(|t| t.to_scalar::<f32>())
                .collect::<Result<_>>()?,
        };
        let grad_norm = (host_sumsq.iter().sum::<f64>()
            + per_var.iter().map(|&x| f64::from(x)).sum::<f64>())
        .sqrt();
        Ok((present, grad_norm))
    }

    /// The step; with `ema`, the vars whose EMA shadow was updated with them (by name).
    fn step_inner(
        &mut self,
        grads: &GradStore,
        clip: Option<f64>,
        ema: Option<&Ema>,
    ) -> Result<(StepStats, HashSet<String>)> {
        let mut ema_done = HashSet::new();
        let (present, grad_norm) = self.gradients(grads)?;
        if !grad_norm.is_finite() {
            let stats = StepStats {
                grad_norm,
                clip_scale: 1.0,
            };
            return Ok((stats, ema_done));
        }
        let clip_scale = match clip {
            Some(c) if grad_norm > c => c / (grad_norm + 1e-6),
            _ => 1.0,
        };
        let AdamConfig {
            beta1,
            beta2,
            eps,
            weight_decay,
        } = self.cfg;
        for (gi, si, grad) in present {
            let group = &mut self.groups[gi];
            let lr = group.lr;
            let s = &mut group.slots[si];
            let t = s.t + 1;
            // Bias corrections in f64 on the host (torch uses Python floats likewise);
            // exponent saturates harmlessly (β^t → 0) for huge t.
            let texp = i32::try_from(t).unwrap_or(i32::MAX);
            let bc1 = 1.0 - beta1.powi(texp);
            let bc2 = 1.0 - beta2.powi(texp);
            let theta_raw = s.var.as_tensor();
            if self.fused && fused::applies(&[theta_raw, &s.m, &s.v, &grad]) {
                // The same update in one in-place pass (bit for bit, see `fused`), with the EMA
                // shadow's when it can be updated alike.
                let shadow = ema.and_then(|e| e.fused_shadow(&s.name, theta_raw));
                fused::adam_update(
                    theta_raw,
                    &s.m,
                    &s.v,
                    &grad,
                    shadow.map(|sh| (sh, ema.map_or(0.0, |e| e.decay))),
                    (clip_scale != 1.0).then_some(clip_scale),
                    (weight_decay != 0.0).then_some(weight_decay),
                    (beta1, beta2, eps),
                    (lr / bc1, 1.0 / bc2.sqrt()),
                )?;
                if shadow.is_some() {
                    ema_done.insert(s.name.clone());
                }
                s.t = t;
                continue;
            }
            let theta_raw = s.var.as_detached_tensor();
            let theta = theta_raw.to_dtype(DType::F32)?;
            let mut g = if clip_scale != 1.0 {
                grad.affine(clip_scale, 0.0)?
            } else {
                grad
            };
            if weight_decay != 0.0 {
                g = (g + theta.affine(weight_decay, 0.0)?)?;
            }
            let m = (s.m.affine(beta1, 0.0)? + g.affine(1.0 - beta1, 0.0)?)?;
            let v = (s.v.affine(beta2, 0.0)? + g.sqr()?.affine(1.0 - beta2, 0.0)?)?;
            // m̂/(√v̂ + ε) = (m/bc1) / (√v/√bc2 + ε)
            let denom = v.sqrt()?.affine(1.0 / bc2.sqrt(), eps)?;
            let update = m.affine(lr / bc1, 0.0)?.div(&denom)?;
            let new_theta = (theta - update)?.to_dtype(s.var.dtype())?;
            s.var.set(&new_theta)?;
            s.m = m;
            s.v = v;
            s.t = t;
        }
        self.steps += 1;
        let stats = StepStats {
            grad_norm,
            clip_scale,
        };
        Ok((stats, ema_done))
    }

    /// Number of applied steps (calls of [`Adam::step`] that were not skipped for a
    /// non-finite gradient norm). Restored by [`Adam::load_state`].
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Current learning rate of group `group`, if it exists.
    pub fn lr(&self, group: &str) -> Option<f64> {
        self.groups.iter().find(|g| g.name == group).map(|g| g.lr)
    }

    /// Sets the learning rate η of group `group`; errors if there is no such group or
    /// the rate is negative / not finite. (The paper's schedule is constant; this is for
    /// experiments.)
    pub fn set_lr(&mut self, group: &str, lr: f64) -> Result<()> {
        check_lr(group, lr)?;
        match self.groups.iter_mut().find(|g| g.name == group) {
            Some(g) => {
                g.lr = lr;
                Ok(())
            }
            None => bail!("optim: no parameter group named {group:?}"),
        }
    }

    /// The optimiser state as named tensors for a checkpoint:
    /// `"m.<var name>"` and `"v.<var name>"` (f32, var shape, on the var's device),
    /// `"t.<var name>"` (i64 scalar on the CPU: that var's own update count, torch's
    /// per-parameter `step`), and `"step"` (i64 scalar on the CPU: [`Adam::steps`]).
    /// I64 round-trips exactly through candle's safetensors. Learning rates and the
    /// config are not included (they come from the training config).
    pub fn state(&self) -> Result<Vec<(String, Tensor)>> {
        let mut out = Vec::new();
        for g in &self.groups {
            for s in &g.slots {
                // Copies: the moments are updated in place by later steps.
                out.push((format!("m.{}", s.name), s.m.copy()?));
                out.push((format!("v.{}", s.name), s.v.copy()?));
                out.push((
                    format!("t.{}", s.name),
                    counter_tensor(s.t, &format!("t.{}", s.name))?,
                ));
            }
        }
        out.push((STEP_KEY.to_string(), counter_tensor(self.steps, STEP_KEY)?));
        Ok(out)
    }

    /// Restores the state written by [`Adam::state`], matched by name; tensors are moved
    /// to each var's device. Errors, naming the tensor, if one is missing or has the
    /// wrong dtype/shape, or if the map holds an `m.`/`v.`/`t.` entry for a var this
    /// optimiser does not know (the checkpoint is for a different parameter set). Other
    /// keys are ignored. On error nothing is changed.
    pub fn load_state(&mut self, state: &HashMap<String, Tensor>) -> Result<()> {
        let known: HashSet<&str> = self
            .groups
            .iter()
            .flat_map(|g| g.slots.iter().map(|s| s.name.as_str()))
            .collect();
        let mut unknown: Vec<&str> = state
            .keys()
            .filter(|k| {
                ["m.", "v.", "t."]
                    .iter()
                    .any(|p| k.strip_prefix(p).is_some_and(|name| !known.contains(name)))
            })
            .map(String::as_str)
            .collect();
        if !unknown.is_empty() {
            unknown.sort_unstable();
            bail!("optim: state has entries for unknown vars: {unknown:?}");
        }
        let Some(step) = state.get(STEP_KEY) else {
            bail!("optim: state tensor {STEP_KEY:?} is missing");
        };
        let steps = read_counter(step, STEP_KEY)?;
        // Validate and stage everything first, then commit.
        let mut staged = Vec::new();
        for g in &self.groups {
            for s in &g.slots {
                let shape = s.var.shape();
                let dev = s.var.device();
                let m = take_f32(state, &format!("m.{}", s.name), shape, dev)?;
                let v = take_f32(state, &format!("v.{}", s.name), shape, dev)?;
                let tkey = format!("t.{}", s.name);
                let Some(t) = state.get(&tkey) else {
                    bail!("optim: state tensor {tkey:?} is missing");
                };
                staged.push((m, v, read_counter(t, &tkey)?));
            }
        }
        let mut staged = staged.into_iter();
        for g in &mut self.groups {
            for s in &mut g.slots {
                if let Some((m, v, t)) = staged.next() {
                    s.m = m;
                    s.v = v;
                    s.t = t;
                }
            }
        }
        self.steps = steps;
        Ok(())
    }
}

/// Rejects negative or non-finite learning rates.
fn check_lr(group: &str, lr: f64) -> Result<()> {
    if !(lr.is_finite() && lr >= 0.0) {
        bail!("optim: invalid learning rate {lr} for group {group:?}");
    }
    Ok(())
}

/// Exponential moving average of the trainable weights (paper §IV-A: decay 0.995,
/// updated after every optimiser step, used for evaluation and checkpoints).
///
/// Shadow weights are stored in f32 on the vars' devices. Pass only trainable vars
/// (not batch-norm running statistics). [`Ema::swap`] exchanges the EMA weights and the
/// raw weights in the vars; calling it a second time restores the raw weights exactly.
pub struct Ema {
    /// Decay d.
    decay: f64,
    /// (name, shadow) in construction order.
    shadow: Vec<(String, Tensor)>,
    /// name → index in `shadow`.
    index: HashMap<String, usize>,
    /// Raw var values saved by the first [`Ema::swap`], `Some` while swapped.
    backup: Option<Vec<Tensor>>,
    /// Whether the in-place kernel of `fused` may be used (tests compare both paths).
    fused: bool,
}

impl Ema {
    /// Creates the EMA with shadow = a copy of the current values of `vars`.
    /// Errors on duplicate names, non-float vars, or a decay outside [0, 1].
    pub fn new(vars: &[(String, Var)], decay: f64) -> Result<Self> {
        if !(0.0..=1.0).contains(&decay) {
            bail!("optim: EMA decay {decay} is outside [0, 1]");
        }
        let mut shadow = Vec::with_capacity(vars.len());
        let mut index = HashMap::with_capacity(vars.len());
        for (name, var) in vars {
            if index.insert(name.clone(), shadow.len()).is_some() {
                bail!("optim: duplicate EMA var name {name:?}");
            }
            if !var.dtype().is_float() {
                bail!(
                    "optim: EMA var {name:?} has non-float dtype {:?}",
                    var.dtype()
                );
            }
            // to_dtype is a no-op for f32 vars, so copy to own the storage.
            let s = var.as_detached_tensor().to_dtype(DType::F32)?.copy()?;
            shadow.push((name.clone(), s));
        }
        Ok(Self {
            decay,
            shadow,
            index,
            backup: None,
            fused: true,
        })
    }

    /// The decay d.
    pub fn decay(&self) -> f64 {
        self.decay
    }

    /// Whether the EMA weights are currently swapped into the vars.
    pub fn is_swapped(&self) -> bool {
        self.backup.is_some()
    }

    /// The shadow of var `name` when the fused kernels may update it together with `theta`
    /// (the var's new value): CPU, f32, contiguous, same shape, not swapped.
    fn fused_shadow(&self, name: &str, theta: &Tensor) -> Option<&Tensor> {
        let s = &self.shadow[*self.index.get(name)?].1;
        let ok = self.fused
            && !self.is_swapped()
            && s.shape() == theta.shape()
            && fused::applies(&[s, theta]);
        ok.then_some(s)
    }

    /// Maps `vars` onto shadow indices: every shadow name exactly once, shapes equal.
    fn match_vars(&self, vars: &[(String, Var)]) -> Result<Vec<usize>> {
        if vars.len() != self.shadow.len() {
            bail!(
                "optim: EMA holds {} vars but {} were passed",
                self.shadow.len(),
                vars.len()
            );
        }
        let mut seen = vec![false; self.shadow.len()];
        let mut idx = Vec::with_capacity(vars.len());
        for (name, var) in vars {
            let Some(&i) = self.index.get(name) else {
                bail!("optim: var {name:?} is not tracked by the EMA");
            };
            if std::mem::replace(&mut seen[i], true) {
                bail!("optim: var {name:?} passed twice to the EMA");
            }
            if var.shape() != self.shadow[i].1.shape() {
                bail!(
                    "optim: var {name:?} has shape {:?}, EMA shadow has {:?}",
                    var.shape(),
                    self.shadow[i].1.shape()
                );
            }
            if !var.as_tensor().is_contiguous() {
                bail!("optim: var {name:?} is not contiguous (Var::set would fail)");
            }
            idx.push(i);
        }
        Ok(idx)
    }

    /// shadow ← d·shadow + (1−d)·θ for every var (matched by name; the same set of
    /// names as at construction). Errors while swapped.
    pub fn update(&mut self, vars: &[(String, Var)]) -> Result<()> {
        let idx = self.match_vars(vars)?;
        self.update_except(vars, idx, &HashSet::new())
    }

    /// [`Ema::update`] of the vars not named in `done` (whose shadows the optimiser's fused
    /// step already updated); `idx` is [`Ema::match_vars`] of `vars`, which checks them in full.
    fn update_except(
        &mut self,
        vars: &[(String, Var)],
        idx: Vec<usize>,
        done: &HashSet<String>,
    ) -> Result<()> {
        if self.is_swapped() {
            bail!("optim: EMA update while the EMA weights are swapped in");
        }
        let d = self.decay;
        for ((name, var), i) in vars.iter().zip(idx) {
            if done.contains(name) {
                continue;
            }
            let s = &self.shadow[i].1;
            if self.fused && fused::applies(&[s, var.as_tensor()]) {
                fused::ema_update(s, var.as_tensor(), d)?;
                continue;
            }
            let theta = var.as_detached_tensor().to_dtype(DType::F32)?;
            let new = (s.affine(d, 0.0)? + theta.affine(1.0 - d, 0.0)?)?;
            self.shadow[i].1 = new;
        }
        Ok(())
    }

    /// A copy of the EMA weights (f32) by var name, in construction order (the shadow is
    /// updated in place by later steps). Always the EMA weights, also while swapped.
    pub fn tensors(&self) -> Result<Vec<(String, Tensor)>> {
        self.shadow
            .iter()
            .map(|(n, t)| Ok((n.clone(), t.copy()?)))
            .collect()
    }

    /// Restores shadow weights written by [`Ema::tensors`], by name (other keys are
    /// ignored); each must be f32 with the var's shape, and is moved to the shadow's
    /// device. Errors, naming the tensor, on a missing/mismatched entry, or while
    /// swapped. On error nothing is changed.
    pub fn load(&mut self, t: &HashMap<String, Tensor>) -> Result<()> {
        if self.is_swapped() {
            bail!("optim: EMA load while the EMA weights are swapped in");
        }
        let staged = self
            .shadow
            .iter()
            .map(|(name, s)| take_f32(t, name, s.shape(), s.device()))
            .collect::<Result<Vec<_>>>()?;
        for ((_, s), new) in self.shadow.iter_mut().zip(staged) {
            *s = new;
        }
        Ok(())
    }

    /// Swaps the EMA weights into `vars` (first call: saves a copy of the raw values,
    /// writes the EMA weights cast to each var's dtype) or back (second call: writes the
    /// saved raw values, bit for bit). Use around validation and saving:
    /// `ema.swap(&vars)?; evaluate(); ema.swap(&vars)?;`. `vars` must be the same named
    /// set as at construction. Everything is validated before any var is written.
    pub fn swap(&mut self, vars: &[(String, Var)]) -> Result<()> {
        let idx = self.match_vars(vars)?;
        match self.backup.take() {
            None => {
                let mut backup = vec![None; self.shadow.len()];
                let mut writes = Vec::with_capacity(vars.len());
                for ((_, var), &i) in vars.iter().zip(&idx) {
                    backup[i] = Some(var.as_detached_tensor().copy()?);
                    writes.push(self.shadow[i].1.to_dtype(var.dtype())?);
                }
                for ((_, var), w) in vars.iter().zip(&writes) {
                    var.set(w)?;
                }
                // match_vars guarantees every index was filled exactly once.
                self.backup = Some(backup.into_iter().flatten().collect());
            }
            Some(backup) => {
                for ((_, var), &i) in vars.iter().zip(&idx) {
                    if let Err(e) = var.set(&backup[i]) {
                        self.backup = Some(backup);
                        return Err(e);
                    }
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cpu() -> Device {
        Device::Cpu
    }

    fn var(vals: &[f32]) -> Var {
        Var::new(vals, &cpu()).unwrap()
    }

    fn vals(v: &Var) -> Vec<f32> {
        v.as_tensor().to_vec1::<f32>().unwrap()
    }

    fn bits(t: &Tensor) -> Vec<u32> {
        t.flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .map(|x| x.to_bits())
            .collect()
    }

    fn grads_of(pairs: &[(&Var, &[f32])]) -> GradStore {
        let mut g = GradStore::default();
        for (v, vals) in pairs {
            g.insert(v.as_tensor(), Tensor::new(*vals, &cpu()).unwrap());
        }
        g
    }

    /// Deterministic pseudo-random values in [-1, 1).
    fn noise(n: usize, seed: u64) -> Vec<f32> {
        let mut rng = crate::util::rng::SplitMix64::new(seed);
        (0..n).map(|_| rng.uniform_in(-1.0, 1.0) as f32).collect()
    }

    #[test]
    fn fused_kernels_match_the_tensor_path_bit_for_bit() {
        // Sizes below and above fused::CHUNK (the rayon split), an odd one; clipping and
        // weight decay on; a var that misses its gradient in one step. `together`: the
        // optimiser and the EMA in one `step_with_ema` (one pass per var when fused).
        let sizes = [7usize, 40_000, 100_003];
        let run = |fused: bool, together: bool| {
            let vars: Vec<(String, Var)> = sizes
                .iter()
                .enumerate()
                .map(|(i, &n)| {
                    let prefix = if i == 0 { BACKBONE_PREFIX } else { "" };
                    (
                        format!("{prefix}w{i}"),
                        Var::new(noise(n, i as u64), &cpu()).unwrap(),
                    )
                })
                .collect();
            let cfg = AdamConfig {
                weight_decay: 0.01,
                ..Default::default()
            };
            let mut adam = Adam::new(backbone_groups(&vars, 2e-5, 4e-4), cfg).unwrap();
            adam.fused = fused;
            let mut ema = Ema::new(&vars, 0.995).unwrap();
            ema.fused = fused;
            let mut norms = Vec::new();
            for step in 0..4u64 {
                let mut g = GradStore::default();
                for (i, (_, v)) in vars.iter().enumerate() {
                    if step == 2 && i == 1 {
                        continue;
                    }
                    let vals = noise(sizes[i], 100 + step * 10 + i as u64);
                    g.insert(v.as_tensor(), Tensor::new(vals, &cpu()).unwrap());
                }
                let clip = if step % 2 == 0 { Some(0.5) } else { None };
                if together {
                    norms.push(adam.step_with_ema(&g, clip, &mut ema, &vars).unwrap());
                } else {
                    norms.push(adam.step(&g, clip).unwrap());
                    ema.update(&vars).unwrap();
                }
            }
            let mut out: Vec<Vec<u32>> = vars.iter().map(|(_, v)| bits(v.as_tensor())).collect();
            out.extend(
                adam.state()
                    .unwrap()
                    .iter()
                    .filter(|(n, _)| !n.starts_with('t') && n != "step")
                    .map(|(_, t)| bits(t)),
            );
            out.extend(ema.tensors().unwrap().iter().map(|(_, t)| bits(t)));
            (out, norms)
        };
        let (plain, plain_norms) = run(false, false);
        assert!(plain_norms.iter().any(|s| s.clip_scale != 1.0));
        for (fused, together) in [(true, false), (true, true), (false, true)] {
            let (got, norms) = run(fused, together);
            assert_eq!(norms, plain_norms);
            assert_eq!(got.len(), plain.len());
            for (i, (a, b)) in got.iter().zip(&plain).enumerate() {
                assert!(
                    a == b,
                    "tensor {i} differs (fused {fused}, together {together})"
                );
            }
        }
    }

    #[test]
    fn state_and_ema_tensors_are_snapshots() {
        let w = var(&[1.0, 2.0]);
        let vars = vec![("w".to_string(), w.clone())];
        let mut adam = Adam::new(
            vec![one_group("rest", 0.1, &[("w", &w)])],
            Default::default(),
        )
        .unwrap();
        let mut ema = Ema::new(&vars, 0.5).unwrap();
        adam.step(&grads_of(&[(&w, &[1.0, -1.0])]), None).unwrap();
        ema.update(&vars).unwrap();
        let (state, shadow) = (state_map(&adam), ema.tensors().unwrap());
        let (m, e) = (bits(&state["m.w"]), bits(&shadow[0].1));
        adam.step(&grads_of(&[(&w, &[1.0, -1.0])]), None).unwrap();
        ema.update(&vars).unwrap();
        assert_eq!(bits(&state["m.w"]), m);
        assert_eq!(bits(&shadow[0].1), e);
        assert_ne!(bits(&state_map(&adam)["m.w"]), m);
    }

    fn state_map(a: &Adam) -> HashMap<String, Tensor> {
        a.state().unwrap().into_iter().collect()
    }

    fn one_group(name: &str, lr: f64, vars: &[(&str, &Var)]) -> ParamGroup {
        ParamGroup {
            name: name.into(),
            lr,
            vars: vars
                .iter()
                .map(|(n, v)| (n.to_string(), (*v).clone()))
                .collect(),
        }
    }

    fn assert_close(got: &[f32], want: &[f64], tol: f64) {
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(want) {
            let err = (f64::from(*g) - w).abs();
            assert!(
                err <= tol * (1.0 + w.abs()),
                "got {got:?}, want {want:?} (err {err})"
            );
        }
    }

    /// (1) Three steps on L = Σ aᵢwᵢ² (via candle autograd) against torch's Adam
    /// formula evaluated independently in f64.
    #[test]
    fn matches_torch_adam_trajectory() {
        let a = [0.5f64, 3.0];
        let w0 = [1.0f64, -2.0];
        let lr = 0.1;
        let w = var(&[w0[0] as f32, w0[1] as f32]);
        let coef = Tensor::new(&[a[0] as f32, a[1] as f32], &cpu()).unwrap();
        let mut opt = Adam::new(
            vec![one_group("rest", lr, &[("w", &w)])],
            AdamConfig::default(),
        )
        .unwrap();
        let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-8f64);
        let mut ew = w0;
        let mut em = [0.0f64; 2];
        let mut ev = [0.0f64; 2];
        for t in 1..=3 {
            let loss = (w.as_tensor().sqr().unwrap() * &coef)
                .unwrap()
                .sum_all()
                .unwrap();
            let grads = loss.backward().unwrap();
            let st = opt.step(&grads, None).unwrap();
            for i in 0..2 {
                let g = 2.0 * a[i] * ew[i];
                em[i] = b1 * em[i] + (1.0 - b1) * g;
                ev[i] = b2 * ev[i] + (1.0 - b2) * g * g;
                let mh = em[i] / (1.0 - b1.powi(t));
                let vh = ev[i] / (1.0 - b2.powi(t));
                ew[i] -= lr * mh / (vh.sqrt() + eps);
            }
            assert_close(&vals(&w), &ew, 1e-6);
            assert_eq!(st.clip_scale, 1.0);
            assert_eq!(opt.steps(), t as u64);
        }
        let s = state_map(&opt);
        assert_close(&s["m.w"].to_vec1::<f32>().unwrap(), &em, 1e-6);
        assert_close(&s["v.w"].to_vec1::<f32>().unwrap(), &ev, 1e-6);
        assert_eq!(s["step"].to_scalar::<i64>().unwrap(), 3);
        assert_eq!(s["t.w"].to_scalar::<i64>().unwrap(), 3);
        // Sanity: the trajectory moved (the comparison above is not vacuous).
        assert!((ew[0] - w0[0]).abs() > 0.2);
    }

    /// (2) Each group uses its own learning rate.
    #[test]
    fn param_groups_use_their_own_lr() {
        let bb = var(&[1.0, 1.0]);
        let rest = var(&[1.0, 1.0]);
        let mut opt = Adam::new(
            vec![
                one_group("backbone", 2e-5, &[("bb", &bb)]),
                one_group("rest", 4e-4, &[("rest", &rest)]),
            ],
            AdamConfig::default(),
        )
        .unwrap();
        let g: &[f32] = &[0.3, -0.7];
        opt.step(&grads_of(&[(&bb, g), (&rest, g)]), None).unwrap();
        let d_bb: Vec<f64> = vals(&bb).iter().map(|x| f64::from(1.0 - x)).collect();
        let d_rest: Vec<f64> = vals(&rest).iter().map(|x| f64::from(1.0 - x)).collect();
        for i in 0..2 {
            let ratio = d_rest[i] / d_bb[i];
            assert!((ratio - 20.0).abs() < 0.05, "ratio {ratio}");
        }
        assert_eq!(opt.lr("backbone"), Some(2e-5));
        opt.set_lr("backbone", 4e-4).unwrap();
        assert_eq!(opt.lr("backbone"), Some(4e-4));
        assert!(opt.set_lr("nope", 1.0).is_err());
        assert!(opt.set_lr("rest", f64::NAN).is_err());
    }

    /// (3) Global-norm clipping: norm 10, clip 1 ⇒ moments of the grads scaled by
    /// 1/(10+1e-6), update equal to that of the pre-scaled grads.
    #[test]
    fn clipping_scales_to_max_norm() {
        // Two vars so the norm is global: ‖(6, 0) ∪ (0, 8)‖ = 10.
        let a = var(&[0.5, -0.5]);
        let b = var(&[2.0, 1.0]);
        let mut opt = Adam::new(
            vec![one_group("rest", 0.01, &[("a", &a), ("b", &b)])],
            AdamConfig::default(),
        )
        .unwrap();
        let st = opt
            .step(
                &grads_of(&[(&a, &[6.0, 0.0]), (&b, &[0.0, 8.0])]),
                Some(1.0),
            )
            .unwrap();
        assert!((st.grad_norm - 10.0).abs() < 1e-5, "{st:?}");
        let scale = 1.0 / (10.0 + 1e-6);
        assert!((st.clip_scale - scale).abs() < 1e-12);
        let s = state_map(&opt);
        assert_close(
            &s["m.a"].to_vec1::<f32>().unwrap(),
            &[0.1 * 6.0 * scale, 0.0],
            1e-6,
        );
        assert_close(
            &s["v.b"].to_vec1::<f32>().unwrap(),
            &[0.0, 0.001 * (8.0 * scale).powi(2)],
            1e-6,
        );

        // Reference run fed the already-scaled grads without clipping.
        let a2 = var(&[0.5, -0.5]);
        let b2 = var(&[2.0, 1.0]);
        let mut reference = Adam::new(
            vec![one_group("rest", 0.01, &[("a", &a2), ("b", &b2)])],
            AdamConfig::default(),
        )
        .unwrap();
        let (sa, sb) = ((6.0 * scale) as f32, (8.0 * scale) as f32);
        let st2 = reference
            .step(
                &grads_of(&[(&a2, &[sa, 0.0]), (&b2, &[0.0, sb])]),
                Some(1.0),
            )
            .unwrap();
        assert_eq!(st2.clip_scale, 1.0);
        let s2 = state_map(&reference);
        assert_close(
            &s["m.a"].to_vec1::<f32>().unwrap(),
            &s2["m.a"]
                .to_vec1::<f32>()
                .unwrap()
                .iter()
                .map(|&x| f64::from(x))
                .collect::<Vec<_>>(),
            1e-6,
        );
        let want: Vec<f64> = vals(&a2).iter().map(|&x| f64::from(x)).collect();
        assert_close(&vals(&a), &want, 1e-6);
        let want: Vec<f64> = vals(&b2).iter().map(|&x| f64::from(x)).collect();
        assert_close(&vals(&b), &want, 1e-6);

        // Below the threshold nothing is scaled.
        let st3 = opt
            .step(
                &grads_of(&[(&a, &[0.3, 0.0]), (&b, &[0.0, 0.4])]),
                Some(1.0),
            )
            .unwrap();
        assert!((st3.grad_norm - 0.5).abs() < 1e-6);
        assert_eq!(st3.clip_scale, 1.0);
    }

    /// (4) A NaN gradient anywhere leaves every var, moment and counter unchanged.
    #[test]
    fn nan_gradient_skips_the_step() {
        let a = var(&[1.0, 2.0]);
        let b = var(&[3.0, 4.0]);
        let mut opt = Adam::new(
            vec![
                one_group("backbone", 1e-3, &[("a", &a)]),
                one_group("rest", 1e-2, &[("b", &b)]),
            ],
            AdamConfig::default(),
        )
        .unwrap();
        opt.step(
            &grads_of(&[(&a, &[0.1, 0.2]), (&b, &[0.3, 0.4])]),
            Some(1.0),
        )
        .unwrap();
        let before_a = bits(a.as_tensor());
        let before_b = bits(b.as_tensor());
        let before_state = state_map(&opt);
        let st = opt
            .step(
                &grads_of(&[(&a, &[0.1, 0.2]), (&b, &[f32::NAN, 0.4])]),
                Some(1.0),
            )
            .unwrap();
        assert!(!st.grad_norm.is_finite());
        assert_eq!(bits(a.as_tensor()), before_a);
        assert_eq!(bits(b.as_tensor()), before_b);
        assert_eq!(opt.steps(), 1);
        let after_state = state_map(&opt);
        for (k, t) in &before_state {
            if t.dtype() == DType::F32 {
                assert_eq!(bits(t), bits(&after_state[k]), "{k}");
            } else {
                assert_eq!(
                    t.to_scalar::<i64>().unwrap(),
                    after_state[k].to_scalar::<i64>().unwrap()
                );
            }
        }
        // An infinite gradient is skipped too.
        let st = opt
            .step(&grads_of(&[(&a, &[f32::INFINITY, 0.0])]), None)
            .unwrap();
        assert!(!st.grad_norm.is_finite());
        assert_eq!(bits(a.as_tensor()), before_a);
    }

    /// Deterministic per-step gradients for the resume test (var `c` gets none on odd
    /// steps, exercising the per-var step counters).
    fn resume_grads(step: usize, a: &Var, b: &Var, c: &Var) -> GradStore {
        let s = step as f32;
        let target = Tensor::new(&[0.3f32, -1.0, 2.0], &cpu()).unwrap();
        let mut loss = ((a.as_tensor() - &target).unwrap().sqr().unwrap() * (1.0 + s as f64))
            .unwrap()
            .sum_all()
            .unwrap();
        loss = (loss
            + (b.as_tensor().sqr().unwrap() * 40.0)
                .unwrap()
                .sum_all()
                .unwrap())
        .unwrap();
        if step % 2 == 0 {
            loss = (loss + (c.as_tensor() * 0.5).unwrap().sum_all().unwrap()).unwrap();
        }
        loss.backward().unwrap()
    }

    fn resume_setup(init: &[Vec<f32>; 3]) -> (Vec<(String, Var)>, Adam, Ema) {
        let vars: Vec<(String, Var)> = ["a", "b", "c"]
            .iter()
            .zip(init)
            .map(|(n, v)| (n.to_string(), var(v)))
            .collect();
        let cfg = AdamConfig {
            weight_decay: 0.01,
            ..AdamConfig::default()
        };
        let opt = Adam::new(
            vec![
                ParamGroup {
                    name: "backbone".into(),
                    lr: 2e-2,
                    vars: vec![vars[0].clone()],
                },
                ParamGroup {
                    name: "rest".into(),
                    lr: 4e-2,
                    vars: vec![vars[1].clone(), vars[2].clone()],
                },
            ],
            cfg,
        )
        .unwrap();
        let ema = Ema::new(&vars, 0.9).unwrap();
        (vars, opt, ema)
    }

    fn run_steps(
        range: std::ops::Range<usize>,
        vars: &[(String, Var)],
        opt: &mut Adam,
        ema: &mut Ema,
    ) {
        for step in range {
            let g = resume_grads(step, &vars[0].1, &vars[1].1, &vars[2].1);
            opt.step(&g, Some(1.0)).unwrap();
            ema.update(vars).unwrap();
        }
    }

    /// (5) Save after 3 steps (params, Adam state, EMA through a safetensors file),
    /// restore into fresh vars/optimiser/EMA, 3 more steps == 6 uninterrupted steps, bit
    /// for bit.
    #[test]
    fn resume_is_bit_exact() {
        let init = [
            vec![1.0f32, 2.0, -3.0],
            vec![0.5f32, -0.25],
            vec![0.1f32, 0.2, 0.3, 0.4],
        ];
        let (vars_full, mut opt_full, mut ema_full) = resume_setup(&init);
        run_steps(0..6, &vars_full, &mut opt_full, &mut ema_full);

        let (vars1, mut opt1, mut ema1) = resume_setup(&init);
        run_steps(0..3, &vars1, &mut opt1, &mut ema1);
        let mut ckpt: HashMap<String, Tensor> = HashMap::new();
        for (n, v) in &vars1 {
            ckpt.insert(format!("model.{n}"), v.as_tensor().clone());
        }
        for (n, t) in opt1.state().unwrap() {
            ckpt.insert(format!("optim.{n}"), t);
        }
        for (n, t) in ema1.tensors().unwrap() {
            ckpt.insert(format!("ema.{n}"), t);
        }
        let path = std::env::temp_dir().join(format!(
            "fram-optim-resume-{}-{:?}.safetensors",
            std::process::id(),
            std::thread::current().id()
        ));
        candle_core::safetensors::save(&ckpt, &path).unwrap();
        let loaded = candle_core::safetensors::load(&path, &cpu()).unwrap();
        std::fs::remove_file(&path).unwrap();
        drop((vars1, opt1, ema1));

        let section = |prefix: &str| -> HashMap<String, Tensor> {
            loaded
                .iter()
                .filter_map(|(k, t)| k.strip_prefix(prefix).map(|n| (n.to_string(), t.clone())))
                .collect()
        };
        let model = section("model.");
        let restored: [Vec<f32>; 3] = ["a", "b", "c"].map(|n| model[n].to_vec1::<f32>().unwrap());
        // Fresh vars (different init, overwritten by the checkpoint via Var::set).
        let (vars2, mut opt2, mut ema2) = resume_setup(&[vec![0.0; 3], vec![0.0; 2], vec![0.0; 4]]);
        for ((_, v), r) in vars2.iter().zip(&restored) {
            v.set(&Tensor::new(r.as_slice(), &cpu()).unwrap()).unwrap();
        }
        opt2.load_state(&section("optim.")).unwrap();
        ema2.load(&section("ema.")).unwrap();
        assert_eq!(opt2.steps(), 3);
        run_steps(3..6, &vars2, &mut opt2, &mut ema2);

        assert_eq!(opt2.steps(), 6);
        for ((n, vf), (_, v2)) in vars_full.iter().zip(&vars2) {
            assert_eq!(bits(vf.as_tensor()), bits(v2.as_tensor()), "param {n}");
        }
        let (sf, s2) = (state_map(&opt_full), state_map(&opt2));
        assert_eq!(sf.len(), s2.len());
        for (k, t) in &sf {
            if t.dtype() == DType::F32 {
                assert_eq!(bits(t), bits(&s2[k]), "state {k}");
            } else {
                assert_eq!(
                    t.to_scalar::<i64>().unwrap(),
                    s2[k].to_scalar::<i64>().unwrap(),
                    "state {k}"
                );
            }
        }
        assert_eq!(sf["t.c"].to_scalar::<i64>().unwrap(), 3);
        for ((n, ef), (_, e2)) in ema_full
            .tensors()
            .unwrap()
            .iter()
            .zip(&ema2.tensors().unwrap())
        {
            assert_eq!(bits(ef), bits(e2), "ema {n}");
        }
        // The run really moved: the resumed weights differ from the 3-step ones.
        assert_ne!(bits(vars2[0].1.as_tensor()), bits(&model["a"]));
    }

    /// (6) EMA after two updates equals the formula; swap twice restores exactly.
    #[test]
    fn ema_formula_and_swap() {
        let d = 0.995f64;
        let w = var(&[1.0, -2.0, 0.5]);
        let vars = vec![("w".to_string(), w.clone())];
        let mut ema = Ema::new(&vars, d).unwrap();
        let th0 = [1.0f64, -2.0, 0.5];
        let th1 = [2.0f64, 0.0, -1.0];
        let th2 = [-3.0f64, 4.0, 0.25];
        let set = |t: &[f64; 3]| {
            let v: Vec<f32> = t.iter().map(|&x| x as f32).collect();
            w.set(&Tensor::new(v.as_slice(), &cpu()).unwrap()).unwrap();
        };
        set(&th1);
        ema.update(&vars).unwrap();
        set(&th2);
        ema.update(&vars).unwrap();
        let want: Vec<f64> = (0..3)
            .map(|i| d * (d * th0[i] + (1.0 - d) * th1[i]) + (1.0 - d) * th2[i])
            .collect();
        let shadow = ema.tensors().unwrap()[0].1.to_vec1::<f32>().unwrap();
        assert_close(&shadow, &want, 1e-6);
        // Not vacuous: the shadow differs from both θ₀ and θ₂.
        assert!((f64::from(shadow[0]) - th0[0]).abs() > 1e-3);

        let raw = bits(w.as_tensor());
        ema.swap(&vars).unwrap();
        assert!(ema.is_swapped());
        assert_eq!(bits(w.as_tensor()), bits(&ema.tensors().unwrap()[0].1));
        assert!(ema.update(&vars).is_err());
        ema.swap(&vars).unwrap();
        assert!(!ema.is_swapped());
        assert_eq!(bits(w.as_tensor()), raw);
        // The shadow survived the round trip.
        assert_eq!(
            ema.tensors().unwrap()[0].1.to_vec1::<f32>().unwrap(),
            shadow
        );
    }

    /// (7) Vars without a gradient keep their values and moments.
    #[test]
    fn vars_without_grads_are_untouched() {
        let used = var(&[1.0, 2.0]);
        let unused = var(&[5.0, 6.0]);
        let mut opt = Adam::new(
            vec![one_group(
                "rest",
                0.1,
                &[("used", &used), ("unused", &unused)],
            )],
            AdamConfig {
                weight_decay: 0.1,
                ..AdamConfig::default()
            },
        )
        .unwrap();
        // Only `used` is in the graph, so backward yields no grad for `unused`.
        let loss = used.as_tensor().sqr().unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        assert!(grads.get(unused.as_tensor()).is_none());
        opt.step(&grads, Some(1.0)).unwrap();
        assert_eq!(vals(&unused), vec![5.0, 6.0]);
        assert_ne!(vals(&used), vec![1.0, 2.0]);
        let s = state_map(&opt);
        assert_eq!(s["m.unused"].to_vec1::<f32>().unwrap(), vec![0.0, 0.0]);
        assert_eq!(s["v.unused"].to_vec1::<f32>().unwrap(), vec![0.0, 0.0]);
        assert_eq!(s["t.unused"].to_scalar::<i64>().unwrap(), 0);
        assert_eq!(s["t.used"].to_scalar::<i64>().unwrap(), 1);

        // Once it has moments, a step without its grad leaves them alone too.
        opt.step(&grads_of(&[(&unused, &[1.0, 1.0])]), None)
            .unwrap();
        let vals_u = bits(unused.as_tensor());
        let s1 = state_map(&opt);
        opt.step(&grads, None).unwrap();
        let s2 = state_map(&opt);
        assert_eq!(bits(unused.as_tensor()), vals_u);
        assert_eq!(bits(&s1["m.unused"]), bits(&s2["m.unused"]));
        assert_eq!(bits(&s1["v.unused"]), bits(&s2["v.unused"]));
        assert_eq!(opt.steps(), 3);
    }

    /// Construction and loading report bad input by name.
    #[test]
    fn errors_name_the_culprit() {
        let a = var(&[1.0]);
        let b = var(&[2.0]);
        let dup = Adam::new(
            vec![
                one_group("backbone", 1e-3, &[("x", &a)]),
                one_group("rest", 1e-3, &[("x", &b)]),
            ],
            AdamConfig::default(),
        );
        assert!(dup.err().unwrap().to_string().contains("\"x\""));
        let same_var = Adam::new(
            vec![one_group("rest", 1e-3, &[("x", &a), ("y", &a)])],
            AdamConfig::default(),
        );
        assert!(same_var.is_err());
        let dup_group = Adam::new(
            vec![
                one_group("g", 1e-3, &[("x", &a)]),
                one_group("g", 1e-3, &[]),
            ],
            AdamConfig::default(),
        );
        assert!(dup_group.is_err());

        let mut opt = Adam::new(
            vec![one_group("rest", 1e-3, &[("x", &a), ("y", &b)])],
            AdamConfig::default(),
        )
        .unwrap();
        opt.step(&grads_of(&[(&a, &[1.0]), (&b, &[1.0])]), None)
            .unwrap();
        let good = state_map(&opt);
        let before = bits(&good["m.y"]);

        let mut missing = good.clone();
        missing.remove("v.y");
        let e = opt.load_state(&missing).unwrap_err().to_string();
        assert!(e.contains("v.y"), "{e}");

        let mut wrong_shape = good.clone();
        wrong_shape.insert("m.x".into(), Tensor::zeros(2, DType::F32, &cpu()).unwrap());
        let e = opt.load_state(&wrong_shape).unwrap_err().to_string();
        assert!(e.contains("m.x"), "{e}");

        let mut extra = good.clone();
        extra.insert("m.z".into(), Tensor::zeros(1, DType::F32, &cpu()).unwrap());
        let e = opt.load_state(&extra).unwrap_err().to_string();
        assert!(e.contains("m.z"), "{e}");

        let mut bad_step = good.clone();
        bad_step.insert("step".into(), Tensor::new(3f32, &cpu()).unwrap());
        assert!(opt.load_state(&bad_step).is_err());
        assert_eq!(bits(&state_map(&opt)["m.y"]), before);

        let mut ema = Ema::new(&[("x".into(), a.clone())], 0.9).unwrap();
        let e = ema.load(&HashMap::new()).unwrap_err().to_string();
        assert!(e.contains("\"x\""), "{e}");
        assert!(ema.update(&[("y".into(), b.clone())]).is_err());
        assert!(Ema::new(&[("x".into(), a.clone()), ("x".into(), b)], 0.9).is_err());
    }
}

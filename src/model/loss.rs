//! The training losses of §III-E: the masked flow-matching and BC MSEs, and the smooth-L1
//! trajectory losses L_KP (u, v, d and their second differences) and L_ORI (orientation offsets),
//! all averaged over valid elements only. Every op here is backward-capable.
use candle_core::{Result, Tensor, D};

/// Mean of `values` over the elements selected by `mask`; `mask` has the shape of `values` without
/// its last dimension (which is averaged too). A fully masked batch gives 0, not NaN.
pub fn masked_mean(values: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let channels = values.dim(D::Minus1)? as f64;
    let m = mask.unsqueeze(D::Minus1)?;
    let num = values.broadcast_mul(&m)?.sum_all()?;
    let den = (mask.sum_all()? * channels)?.maximum(1.0)?;
    num.div(&den)
}

/// ‖pred − target‖²_valid: MSE over the valid steps (`mask` (B, H), 1 = valid).
pub fn masked_mse(pred: &Tensor, target: &Tensor, mask: &Tensor) -> Result<Tensor> {
    masked_mean(&(pred - target)?.sqr()?, mask)
}

/// The flow-matching pair of Eq. 4 for noise `a0` = A_0 and data `a1` = A_1 (B, H, d_a) at times
/// `tau` (B,): the interpolant A_τ = (1 − τ)·A_0 + τ·A_1 and the regression target of the velocity,
/// A_1 − A_0. τ = 0 is noise and τ = 1 data, the direction [`crate::model::fram::euler_integrate`]
/// integrates in. Used by [`crate::model::Fram::loss`].
pub fn flow_interpolation(a0: &Tensor, a1: &Tensor, tau: &Tensor) -> Result<(Tensor, Tensor)> {
    let t = tau.reshape(((), 1, 1))?;
    let a_tau = (a0.broadcast_mul(&(1.0 - &t)?)? + a1.broadcast_mul(&t)?)?;
    Ok((a_tau, (a1 - a0)?))
}

/// Elementwise smooth-L1 (Huber with threshold β, as PyTorch): 0.5 x²/β for |x| < β, |x| − β/2
/// otherwise, written as 0.5·m²/β + (|x| − m) with m = min(|x|, β).
pub fn smooth_l1(x: &Tensor, beta: f64) -> Result<Tensor> {
    let a = x.abs()?;
    let m = a.minimum(beta)?;
    (m.sqr()? * (0.5 / beta))? + (a - m)?
}

/// Second differences z[k+2] − 2 z[k+1] + z[k] along dim 2 of (B, V, K, C).
fn second_diff(z: &Tensor) -> Result<Tensor> {
    let k = z.dim(2)?;
    let a = z.narrow(2, 0, k - 2)?;
    let b = z.narrow(2, 1, k - 2)?;
    let c = z.narrow(2, 2, k - 2)?;
    (c - (b * 2.0)?)? + a
}

/// (L_KP, L_ORI) for predicted and label trajectories (B, V, K, 9) with validity (B, V, K).
/// L_KP = smooth-L1 on (u, v, d) + smooth-L1 on their second differences over three adjacent
/// points (counted where all three are valid); L_ORI = smooth-L1 on the 6-D orientation offset.
pub fn trajectory_losses(
    pred: &Tensor,
    label: &Tensor,
    valid: &Tensor,
    beta: f64,
) -> Result<(Tensor, Tensor)> {
    let uvd_p = pred.narrow(D::Minus1, 0, 3)?;
    let uvd_l = label.narrow(D::Minus1, 0, 3)?;
    let pos = masked_mean(&smooth_l1(&(&uvd_p - &uvd_l)?, beta)?, valid)?;
    let k = valid.dim(2)?;
    let valid3 = valid
        .narrow(2, 0, k - 2)?
        .mul(&valid.narrow(2, 1, k - 2)?)?
        .mul(&valid.narrow(2, 2, k - 2)?)?;
    let shape = masked_mean(
        &smooth_l1(&(second_diff(&uvd_p)? - second_diff(&uvd_l)?)?, beta)?,
        &valid3,
    )?;
    let o_p = pred.narrow(D::Minus1, 3, 6)?;
    let o_l = label.narrow(D::Minus1, 3, 6)?;
    let ori = masked_mean(&smooth_l1(&(o_p - o_l)?, beta)?, valid)?;
    Ok(((pos + shape)?, ori))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn scalar(t: &Tensor) -> f32 {
        t.to_scalar::<f32>().expect("scalar")
    }

    #[test]
    fn masked_mse_ignores_padding() {
        let d = Device::Cpu;
        let p = Tensor::new(&[[[1f32, 1.0], [5.0, 5.0]]], &d).expect("t");
        let t = Tensor::zeros((1, 2, 2), candle_core::DType::F32, &d).expect("t");
        let m = Tensor::new(&[[1f32, 0.0]], &d).expect("t");
        assert!((scalar(&masked_mse(&p, &t, &m).expect("mse")) - 1.0).abs() < 1e-6);
        let none = Tensor::zeros((1, 2), candle_core::DType::F32, &d).expect("t");
        assert_eq!(scalar(&masked_mse(&p, &t, &none).expect("mse")), 0.0);
    }

    #[test]
    fn smooth_l1_matches_definition_and_has_gradient() {
        let d = Device::Cpu;
        let x = Var::new(&[-3f32, -0.5, 0.0, 0.25, 2.0], &d).expect("var");
        let y = smooth_l1(x.as_tensor(), 1.0).expect("sl1");
        let got: Vec<f32> = y.to_vec1().expect("vec");
        let want = [2.5f32, 0.125, 0.0, 0.03125, 1.5];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "{got:?}");
        }
        let grads = y.sum_all().expect("sum").backward().expect("backward");
        let g: Vec<f32> = grads.get(&x).expect("grad").to_vec1().expect("vec");
        let want = [-1f32, -0.5, 0.0, 0.25, 1.0];
        for (a, b) in g.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{g:?}");
        }
    }

    #[test]
    fn trajectory_losses_zero_on_labels_and_masked() {
        let d = Device::Cpu;
        let label = Tensor::randn(0f32, 1.0, (2, 2, 5, 9), &d).expect("t");
        let valid = Tensor::ones((2, 2, 5), candle_core::DType::F32, &d).expect("t");
        let (kp, ori) = trajectory_losses(&label, &label, &valid, 1.0).expect("loss");
        assert!(scalar(&kp).abs() < 1e-7 && scalar(&ori).abs() < 1e-7);
        let off = (label.clone() + 1.0).expect("t");
        let (kp, ori) = trajectory_losses(&off, &label, &valid, 1.0).expect("loss");
        // Constant offset: position term 0.5 (per element, below β), second differences 0.
        assert!((scalar(&kp) - 0.5).abs() < 1e-5, "{}", scalar(&kp));
        assert!((scalar(&ori) - 0.5).abs() < 1e-5);
        let invalid = Tensor::zeros((2, 2, 5), candle_core::DType::F32, &d).expect("t");
        let (kp, _) = trajectory_losses(&off, &label, &invalid, 1.0).expect("loss");
        assert_eq!(scalar(&kp), 0.0);
    }
}

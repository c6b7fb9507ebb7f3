//! Rotation representations: axis-angle (LIBERO's `ee_ori`), quaternions (MuJoCo's `w x y z`
//! order and robosuite's `x y z w` order), the continuous 6-D representation of Zhou et al.
//! (first two columns of R), and orientation interpolation.
#[cfg(test)]
use nalgebra::Matrix3;
use nalgebra::{Quaternion, Rotation3, Unit, UnitQuaternion, Vector3};

/// Rotation from an axis-angle vector (axis · angle in radians), as robosuite's `quat2axisangle`
/// produces it. Any angle is accepted; the zero vector is the identity.
pub fn from_axis_angle(v: [f64; 3]) -> Rotation3<f64> {
    Rotation3::new(Vector3::from(v))
}

/// Axis-angle vector of a rotation, angle in [0, π]. Goes through the quaternion
/// (angle = 2·atan2(‖v‖, w) with w ≥ 0), which stays accurate near π, where
/// `Rotation3::scaled_axis` is not (LIBERO's top-down grasps sit right there).
pub fn to_axis_angle(r: &Rotation3<f64>) -> [f64; 3] {
    let q = UnitQuaternion::from_rotation_matrix(r);
    let (w, v) = if q.w < 0.0 {
        (-q.w, -q.imag())
    } else {
        (q.w, q.imag())
    };
    let s = v.norm();
    if s < 1e-300 {
        return [0.0; 3];
    }
    (v * (2.0 * s.atan2(w) / s)).into()
}

/// Unit quaternion from MuJoCo's `w x y z` order. Returns `None` for a zero or non-finite input.
pub fn quat_wxyz(q: [f64; 4]) -> Option<UnitQuaternion<f64>> {
    let raw = Quaternion::new(q[0], q[1], q[2], q[3]);
    let n = raw.norm();
    if !n.is_finite() || n < 1e-12 {
        return None;
    }
    Some(UnitQuaternion::new_normalize(raw))
}

/// Unit quaternion from robosuite's `x y z w` order. Returns `None` for a zero or non-finite input.
#[cfg(test)]
pub fn quat_xyzw(q: [f64; 4]) -> Option<UnitQuaternion<f64>> {
    quat_wxyz([q[3], q[0], q[1], q[2]])
}

/// The 6-D rotation representation: the first two columns of R, column-major
/// `[r00, r10, r20, r01, r11, r21]` (Zhou et al., CVPR 2019).
pub fn to_rot6d(r: &Rotation3<f64>) -> [f64; 6] {
    let m = r.matrix();
    [
        m[(0, 0)],
        m[(1, 0)],
        m[(2, 0)],
        m[(0, 1)],
        m[(1, 1)],
        m[(2, 1)],
    ]
}

/// Rotation from a 6-D representation by Gram–Schmidt. Returns `None` when the two columns are
/// (nearly) parallel or zero.
#[cfg(test)]
pub fn from_rot6d(x: [f64; 6]) -> Option<Rotation3<f64>> {
    let a = Vector3::new(x[0], x[1], x[2]);
    let b = Vector3::new(x[3], x[4], x[5]);
    let c0 = a.try_normalize(1e-12)?;
    let c1 = (b - c0 * c0.dot(&b)).try_normalize(1e-12)?;
    let c2 = c0.cross(&c1);
    Some(Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[
        c0, c1, c2,
    ])))
}

/// Spherical interpolation between two orientations, `s` in [0, 1], along the shorter arc.
#[cfg(test)]
pub fn slerp(a: &Rotation3<f64>, b: &Rotation3<f64>, s: f64) -> Rotation3<f64> {
    let qa = UnitQuaternion::from_rotation_matrix(a);
    let qb = UnitQuaternion::from_rotation_matrix(b);
    // `try_slerp` fails only for exactly opposite quaternions, which `slerp` picks the short arc for.
    let q = qa
        .try_slerp(&qb, s, 1e-12)
        .unwrap_or_else(|| qa.slerp(&qb, s));
    q.to_rotation_matrix()
}

/// Orientation of a sequence of frame orientations at a continuous time `tau` (frame index),
/// slerping between the two neighbouring frames. `tau` is clamped into the sequence.
#[cfg(test)]
pub fn interpolate_sequence(seq: &[Rotation3<f64>], tau: f64) -> Rotation3<f64> {
    interpolate(seq, tau, Rotation3::identity(), slerp)
}

/// Orientation of a sequence of unit quaternions (the label generator's EE track) at a
/// continuous time `tau` (frame index), slerping between the two neighbouring frames. `tau` is
/// clamped into the sequence.
pub fn interpolate_quaternions(seq: &[UnitQuaternion<f64>], tau: f64) -> UnitQuaternion<f64> {
    interpolate(seq, tau, UnitQuaternion::identity(), |a, b, s| {
        a.try_slerp(b, s, 1e-12).unwrap_or(*a)
    })
}

/// The value of `seq` at continuous index `tau` (clamped into the sequence): an element at an
/// integer index, else `between` of its two neighbours; `empty` for an empty sequence.
fn interpolate<T: Copy>(seq: &[T], tau: f64, empty: T, between: impl Fn(&T, &T, f64) -> T) -> T {
    match seq.len() {
        0 => empty,
        1 => seq[0],
        n => {
            let tau = tau.clamp(0.0, (n - 1) as f64);
            let i = (tau.floor() as usize).min(n - 2);
            let s = tau - i as f64;
            if s <= 0.0 {
                seq[i]
            } else if s >= 1.0 {
                seq[i + 1]
            } else {
                between(&seq[i], &seq[i + 1], s)
            }
        }
    }
}

/// Rotation from a unit axis and an angle in radians. Returns `None` for a zero axis.
pub fn from_axis_and_angle(axis: Vector3<f64>, angle: f64) -> Option<Rotation3<f64>> {
    let axis = Unit::try_new(axis, 1e-12)?;
    Some(Rotation3::from_axis_angle(&axis, angle))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &Rotation3<f64>, b: &Rotation3<f64>) -> f64 {
        (a.matrix() - b.matrix()).abs().max()
    }

    fn samples() -> Vec<Rotation3<f64>> {
        let mut v = Vec::new();
        for i in 0..40 {
            let f = i as f64;
            let axis = Vector3::new((f * 0.7).sin(), (f * 1.3).cos(), 0.3 + (f * 0.4).sin());
            // Angles cover (0, π] including values near π, where axis-angle is delicate.
            let angle = std::f64::consts::PI * ((i + 1) as f64 / 40.0);
            v.push(from_axis_and_angle(axis, angle).expect("non-zero axis"));
        }
        v
    }

    #[test]
    fn axis_angle_round_trip() {
        for r in samples() {
            let back = from_axis_angle(to_axis_angle(&r));
            assert!(close(&r, &back) < 1e-9, "{r:?} vs {back:?}");
        }
        assert!(close(&from_axis_angle([0.0; 3]), &Rotation3::identity()) < 1e-15);
    }

    #[test]
    fn axis_angle_matches_libero_frame0() {
        // demo_0 frame 0 of the LIBERO fixture: ee_ori and robosuite's hand rotation.
        let r = from_axis_angle([3.14272294, -0.01987222, -0.0827745]);
        let want = Matrix3::new(
            0.998534, -0.0126973, -0.0526238, -0.0125771, -0.999917, 0.00261499, -0.0526527,
            -0.0019493, -0.998611,
        );
        assert!((r.matrix() - want).abs().max() < 2e-5);
    }

    #[test]
    fn quaternion_orders_agree() {
        for r in samples() {
            let q = UnitQuaternion::from_rotation_matrix(&r);
            let wxyz = [q.w, q.i, q.j, q.k];
            let xyzw = [q.i, q.j, q.k, q.w];
            let a = quat_wxyz(wxyz).expect("unit").to_rotation_matrix();
            let b = quat_xyzw(xyzw).expect("unit").to_rotation_matrix();
            assert!(close(&a, &r) < 1e-12 && close(&b, &r) < 1e-12);
        }
        assert!(quat_wxyz([0.0; 4]).is_none());
        assert!(quat_wxyz([f64::NAN, 0.0, 0.0, 1.0]).is_none());
        // MuJoCo quaternions need not be normalised.
        let q = quat_wxyz([2.0, 0.0, 0.0, 0.0]).expect("scaled identity");
        assert!(close(&q.to_rotation_matrix(), &Rotation3::identity()) < 1e-15);
    }

    #[test]
    fn rot6d_round_trip_and_layout() {
        for r in samples() {
            let x = to_rot6d(&r);
            let back = from_rot6d(x).expect("orthonormal columns");
            assert!(close(&r, &back) < 1e-12);
            assert_eq!(x[0], r.matrix()[(0, 0)]);
            assert_eq!(x[3], r.matrix()[(0, 1)]);
        }
        assert!(from_rot6d([1.0, 0.0, 0.0, 2.0, 0.0, 0.0]).is_none());
        // Non-orthonormal input is orthonormalised.
        let r = from_rot6d([2.0, 0.0, 0.0, 1.0, 3.0, 0.0]).expect("independent");
        assert!(close(&r, &Rotation3::identity()) < 1e-12);
    }

    #[test]
    fn slerp_halfway_and_sequence() {
        let a = Rotation3::identity();
        let b = from_axis_angle([0.0, 0.0, 1.0]);
        let mid = slerp(&a, &b, 0.5);
        assert!(close(&mid, &from_axis_angle([0.0, 0.0, 0.5])) < 1e-12);
        let seq = vec![a, b, from_axis_angle([0.0, 0.0, 2.0])];
        let at = interpolate_sequence(&seq, 1.25);
        assert!(close(&at, &from_axis_angle([0.0, 0.0, 1.25])) < 1e-12);
        assert!(close(&interpolate_sequence(&seq, 7.0), &seq[2]) < 1e-15);
        assert!(close(&interpolate_sequence(&seq, -1.0), &seq[0]) < 1e-15);
    }
}

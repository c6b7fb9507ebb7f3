//! UR5e forward kinematics from Universal Robots' DH table, the optional TCP offset, and UR's
//! `[x, y, z, rx, ry, rz]` pose vectors (position + rotation vector, as RTDE's `actual_TCP_pose`
//! and the teach pendant report them).
//!
//! Frames:
//! - **base**: the controller's *Base* frame, which is the DH frame 0 (z up along joint 1). In ROS
//!   `ur_description` this is the frame `base` (= `base_link_inertia`); ROS's REP-103 `base_link`
//!   is rotated π about z from it (`base_link → base = Rz(π)`), so in `base_link` the x and y of
//!   every position below change sign.
//! - **flange**: DH frame 6, z along the joint-6 axis pointing out of the tool flange. This is the
//!   controller's TCP with an all-zeros TCP offset, and ROS's `tool0` (in `ur_description`,
//!   `wrist_3_link` is DH frame 6 and `flange → tool0` composes with `wrist_3 → flange` to the
//!   identity rotation). Not ROS's `flange` frame, which has x out of the flange.
//! - **TCP**: `flange · tcp_offset`, the offset in the flange frame (UR's TCP setting is a pose
//!   vector in that frame: use [`from_ur_pose_vector`]).
//!
//! Standard DH: `T_i = Rz(θ_i + θ_offset_i) · Tz(d_i) · Tx(a_i) · Rx(α_i)`, base → flange =
//! `T_1 · … · T_6`. Joint angles are radians in the controller's order (shoulder pan, shoulder
//! lift, elbow, wrist 1, wrist 2, wrist 3).
use std::f64::consts::FRAC_PI_2;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

/// The six UR joint names, base to wrist (after an arm's prefix), in the order of `actual_q`
/// and of the DH table.
pub const UR_JOINTS: [&str; 6] = [
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
];

/// Errors of this module.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Ur5eError {
    #[error("UR pose vector {0:?} has a non-finite entry")]
    NonFinitePose([f64; 6]),
    #[error("joint vector {0:?} has a non-finite entry")]
    NonFiniteJoints([f64; 6]),
}

/// A 6-joint standard-DH table (metres, radians). `theta_offset` is zero for the nominal table;
/// a robot's calibration (`delta_theta`, `delta_a`, `delta_d`, `delta_alpha` from its
/// `calibration.conf`) can be added to the nominal values.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DhTable {
    pub d: [f64; 6],
    pub a: [f64; 6],
    pub alpha: [f64; 6],
    pub theta_offset: [f64; 6],
}

impl DhTable {
    /// Universal Robots' nominal UR5e table.
    pub const UR5E: DhTable = DhTable {
        d: [0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996],
        a: [0.0, -0.425, -0.3922, 0.0, 0.0, 0.0],
        alpha: [FRAC_PI_2, 0.0, 0.0, FRAC_PI_2, -FRAC_PI_2, 0.0],
        theta_offset: [0.0; 6],
    };

    /// The six link transforms `T_i` (frame i−1 → frame i) at joint angles `q`.
    pub fn joint_transforms(&self, q: &[f64; 6]) -> [Isometry3<f64>; 6] {
        std::array::from_fn(|i| {
            dh_transform(
                q[i] + self.theta_offset[i],
                self.d[i],
                self.a[i],
                self.alpha[i],
            )
        })
    }

    /// Poses of DH frames 1…6 in the base frame (`T_1`, `T_1 T_2`, …); the last is the flange.
    pub fn frame_poses(&self, q: &[f64; 6]) -> [Isometry3<f64>; 6] {
        let t = self.joint_transforms(q);
        let mut acc = Isometry3::identity();
        std::array::from_fn(|i| {
            acc *= t[i];
            acc
        })
    }

    /// Base → flange (DH frame 6).
    pub fn flange_pose(&self, q: &[f64; 6]) -> Isometry3<f64> {
        self.joint_transforms(q)
            .iter()
            .fold(Isometry3::identity(), |acc, t| acc * t)
    }
}

/// One standard-DH link transform `Rz(θ) · Tz(d) · Tx(a) · Rx(α)`: translation
/// `(a cos θ, a sin θ, d)`, rotation `Rz(θ) Rx(α)`.
pub fn dh_transform(theta: f64, d: f64, a: f64, alpha: f64) -> Isometry3<f64> {
    let (s, c) = theta.sin_cos();
    let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), theta)
        * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), alpha);
    Isometry3::from_parts(Translation3::new(a * c, a * s, d), rot)
}

/// Base → flange of a nominal UR5e (the controller's TCP pose with a zero TCP offset).
/// Non-finite joint angles give a non-finite pose; see [`Ur5e::try_tcp_pose`] for a checked form.
pub fn flange_pose(q: &[f64; 6]) -> Isometry3<f64> {
    DhTable::UR5E.flange_pose(q)
}

/// A UR5e (or any UR arm, given its table) with a TCP offset.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ur5e {
    dh: DhTable,
    tcp: Isometry3<f64>,
}

impl Default for Ur5e {
    /// Nominal table, zero TCP offset (TCP = flange).
    fn default() -> Self {
        Self::new(Isometry3::identity())
    }
}

impl Ur5e {
    /// Nominal UR5e with `tcp_offset` = flange → TCP.
    pub fn new(tcp_offset: Isometry3<f64>) -> Self {
        Self::with_dh(DhTable::UR5E, tcp_offset)
    }

    /// A calibrated (or other UR model's) table with `tcp_offset` = flange → TCP.
    pub fn with_dh(dh: DhTable, tcp_offset: Isometry3<f64>) -> Self {
        Self {
            dh,
            tcp: tcp_offset,
        }
    }

    pub fn dh(&self) -> &DhTable {
        &self.dh
    }

    /// Flange → TCP.
    pub fn tcp_offset(&self) -> &Isometry3<f64> {
        &self.tcp
    }

    /// Base → flange.
    pub fn flange_pose(&self, q: &[f64; 6]) -> Isometry3<f64> {
        self.dh.flange_pose(q)
    }

    /// Base → TCP = `flange_pose(q) · tcp_offset`.
    pub fn tcp_pose(&self, q: &[f64; 6]) -> Isometry3<f64> {
        self.dh.flange_pose(q) * self.tcp
    }

    /// [`Self::tcp_pose`], refusing non-finite joint angles (e.g. from a corrupt JointState).
    pub fn try_tcp_pose(&self, q: &[f64; 6]) -> Result<Isometry3<f64>, Ur5eError> {
        if q.iter().all(|v| v.is_finite()) {
            Ok(self.tcp_pose(q))
        } else {
            Err(Ur5eError::NonFiniteJoints(*q))
        }
    }

    /// Poses of DH frames 1…6 in the base frame.
    pub fn frame_poses(&self, q: &[f64; 6]) -> [Isometry3<f64>; 6] {
        self.dh.frame_poses(q)
    }
}

/// Rotation vector (axis · angle, angle in [0, π]) of a unit quaternion. Goes through
/// `angle = 2·atan2(‖v‖, w)` with `w ≥ 0`, which stays accurate near π (where extracting the
/// angle from a rotation matrix's trace loses half the digits) and near 0. At exactly π the axis
/// sign is arbitrary: both vectors are the same rotation, and UR's controller may report either.
fn rotation_vector(q: &UnitQuaternion<f64>) -> Vector3<f64> {
    let (w, v) = if q.w < 0.0 {
        (-q.w, -q.imag())
    } else {
        (q.w, q.imag())
    };
    let s = v.norm();
    if s == 0.0 {
        return Vector3::zeros();
    }
    v * (2.0 * s.atan2(w) / s)
}

/// UR pose vector `[x, y, z, rx, ry, rz]` of a pose (metres; rotation vector in radians with
/// angle in [0, π]).
pub fn ur_pose_vector(p: &Isometry3<f64>) -> [f64; 6] {
    let t = p.translation.vector;
    let r = rotation_vector(&p.rotation);
    [t.x, t.y, t.z, r.x, r.y, r.z]
}

/// Pose from a UR pose vector `[x, y, z, rx, ry, rz]`. Any rotation-vector length is accepted
/// (angles beyond π wrap); the zero vector is the identity rotation.
pub fn from_ur_pose_vector(v: [f64; 6]) -> Result<Isometry3<f64>, Ur5eError> {
    if !v.iter().all(|x| x.is_finite()) {
        return Err(Ur5eError::NonFinitePose(v));
    }
    Ok(Isometry3::from_parts(
        Translation3::new(v[0], v[1], v[2]),
        UnitQuaternion::from_scaled_axis(Vector3::new(v[3], v[4], v[5])),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, Matrix4, Point3};
    use std::f64::consts::PI;

    const D1: f64 = 0.1625;
    const A2: f64 = -0.425;
    const A3: f64 = -0.3922;
    const D4: f64 = 0.1333;
    const D5: f64 = 0.0997;
    const D6: f64 = 0.0996;

    fn assert_pose(p: &Isometry3<f64>, pos: [f64; 3], rot: Matrix3<f64>, tol: f64) {
        let t = p.translation.vector;
        let dp = (t - Vector3::from(pos)).norm();
        assert!(dp < tol, "position {t:?} vs {pos:?}");
        let dr = (p.rotation.to_rotation_matrix().into_inner() - rot)
            .abs()
            .max();
        assert!(
            dr < tol,
            "rotation {:?} vs {rot:?}",
            p.rotation.to_rotation_matrix()
        );
    }

    /// Deterministic pseudo-random joint vectors in (−2π, 2π).
    fn random_qs(n: usize) -> Vec<[f64; 6]> {
        let mut s: u64 = 0x2545_f491_4f6c_dd1d;
        let mut next = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        (0..n)
            .map(|_| std::array::from_fn(|_| (next() * 2.0 - 1.0) * 2.0 * PI))
            .collect()
    }

    /// The textbook DH matrix, written out element by element (independent of `dh_transform`).
    fn dh_matrix(theta: f64, d: f64, a: f64, alpha: f64) -> Matrix4<f64> {
        let (st, ct) = theta.sin_cos();
        let (sa, ca) = alpha.sin_cos();
        #[rustfmt::skip]
        let m = Matrix4::new(
            ct, -st * ca,  st * sa, a * ct,
            st,  ct * ca, -ct * sa, a * st,
            0.0,      sa,       ca,      d,
            0.0,     0.0,      0.0,    1.0,
        );
        m
    }

    #[test]
    fn zero_pose_matches_hand_derivation() {
        // With every θ = 0, T_i = Tz(d_i) Tx(a_i) Rx(α_i). Follow the frames:
        // T1 = Tz(d1) Rx(π/2): origin (0, 0, d1); axes x1 = X, y1 = Z, z1 = −Y.
        // T2 = Tx(a2):          origin (a2, 0, d1), axes unchanged.
        // T3 = Tx(a3):          origin (a2 + a3, 0, d1).
        // T4 = Tz(d4) Rx(π/2):  move d4 along z3 = −Y → (a2 + a3, −d4, d1); R = Rx(π/2)Rx(π/2)
        //                       = Rx(π): x4 = X, y4 = −Y, z4 = −Z.
        // T5 = Tz(d5) Rx(−π/2): move d5 along z4 = −Z → (a2 + a3, −d4, d1 − d5); R = Rx(π/2):
        //                       z5 = −Y.
        // T6 = Tz(d6):          move d6 along z5 = −Y → (a2 + a3, −d4 − d6, d1 − d5).
        // Flange: (−0.8172, −0.2329, 0.0628), R = Rx(π/2) = [[1,0,0],[0,0,−1],[0,1,0]]: the tool
        // points along −Y (the arm lies stretched along −X), rotation vector (π/2, 0, 0).
        let p = flange_pose(&[0.0; 6]);
        let rx90 = Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0);
        assert_pose(&p, [A2 + A3, -(D4 + D6), D1 - D5], rx90, 1e-12);
        assert_pose(&p, [-0.8172, -0.2329, 0.0628], rx90, 1e-12);
        let v = ur_pose_vector(&p);
        let want = [-0.8172, -0.2329, 0.0628, FRAC_PI_2, 0.0, 0.0];
        for (a, b) in v.iter().zip(want) {
            assert!((a - b).abs() < 1e-12, "{v:?}");
        }
    }

    #[test]
    fn upright_home_pose_matches_hand_derivation() {
        // q = (0, −π/2, 0, −π/2, 0, 0), UR's upright "home".
        // T1 = Tz(d1) Rx(π/2): origin (0,0,d1); x1 = X, y1 = Z, z1 = −Y.
        // T2 = Rz(−π/2) Tx(a2): Rz(−π/2) about z1 gives x = −y1 = −Z, y = x1 = X, z = −Y; then
        //      a2 along −Z: origin (0, 0, d1 − a2) = (0, 0, 0.5875).
        // T3 = Tx(a3): a3 along x3 = −Z → (0, 0, d1 − a2 − a3) = (0, 0, 0.9797).
        // T4 = Rz(−π/2) Tz(d4) Rx(π/2): Rz(−π/2) about z3 = −Y gives x = −y3 = −X, y = x3 = −Z,
        //      z = −Y; d4 along −Y → (0, −d4, 0.9797); Rx(π/2): x4 = −X, y4 = z = −Y,
        //      z4 = −y = Z.
        // T5 = Tz(d5) Rx(−π/2): d5 along z4 = Z → (0, −d4, 1.0794); Rx(−π/2): x5 = −X,
        //      y5 = −z4 = −Z, z5 = y4 = −Y.
        // T6 = Tz(d6): d6 along −Y → (0, −d4 − d6, d1 − a2 − a3 + d5) = (0, −0.2329, 1.0794).
        // R = [x6 y6 z6] = [−X, −Z, −Y] = [[−1,0,0],[0,0,−1],[0,−1,0]], a half turn about
        // (0, 1, −1)/√2: rotation vector ±(0, π/√2, −π/√2) = ±(0, 2.2214, −2.2214).
        let q = [0.0, -FRAC_PI_2, 0.0, -FRAC_PI_2, 0.0, 0.0];
        let p = flange_pose(&q);
        let r = Matrix3::new(-1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, -1.0, 0.0);
        assert_pose(&p, [0.0, -(D4 + D6), D1 - A2 - A3 + D5], r, 1e-12);
        assert_pose(&p, [0.0, -0.2329, 1.0794], r, 1e-12);
        let v = ur_pose_vector(&p);
        let angle = Vector3::new(v[3], v[4], v[5]).norm();
        assert!((angle - PI).abs() < 1e-9, "{v:?}");
        let k = PI / 2f64.sqrt();
        assert!((v[3].abs()) < 1e-9 && (v[4].abs() - k).abs() < 1e-9 && (v[4] + v[5]).abs() < 1e-9);
        // The vector rebuilds the same rotation whichever sign it came with.
        let back = from_ur_pose_vector(v).unwrap();
        assert!(back.rotation.angle_to(&p.rotation) < 1e-9);
    }

    #[test]
    fn random_q_consistency() {
        let dh = DhTable::UR5E;
        for q in random_qs(50) {
            let p = flange_pose(&q);
            // Product of per-joint transforms, and of the independent textbook matrices.
            let t = dh.joint_transforms(&q);
            let prod = t.iter().fold(Isometry3::identity(), |a, b| a * b);
            assert!((prod.to_homogeneous() - p.to_homogeneous()).abs().max() < 1e-12);
            let mut m = Matrix4::identity();
            for (i, &qi) in q.iter().enumerate() {
                m *= dh_matrix(qi, dh.d[i], dh.a[i], dh.alpha[i]);
            }
            assert!((m - p.to_homogeneous()).abs().max() < 1e-12, "{q:?}");
            // Frame poses end at the flange; each is the running product.
            let f = dh.frame_poses(&q);
            assert!((f[5].to_homogeneous() - m).abs().max() < 1e-12);
            assert!(
                (f[1].to_homogeneous() - (t[0] * t[1]).to_homogeneous())
                    .abs()
                    .max()
                    < 1e-12
            );
            // Rotation orthonormal with det +1.
            let r = p.rotation.to_rotation_matrix().into_inner();
            assert!((r.transpose() * r - Matrix3::identity()).abs().max() < 1e-12);
            assert!((r.determinant() - 1.0).abs() < 1e-12);
            // The flange never leaves the reach sphere around the shoulder.
            let shoulder = Vector3::new(0.0, 0.0, D1);
            let reach = -A2 - A3 + D4 + D5 + D6;
            assert!((p.translation.vector - shoulder).norm() <= reach);
        }
    }

    #[test]
    fn joint_1_turns_about_base_z_and_joint_6_only_spins_the_flange() {
        for q in random_qs(10) {
            let p = flange_pose(&q);
            let mut q1 = q;
            q1[0] += 0.7;
            let rz = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.7);
            let want = Isometry3::from_parts(Translation3::identity(), rz) * p;
            assert!(
                (flange_pose(&q1).to_homogeneous() - want.to_homogeneous())
                    .abs()
                    .max()
                    < 1e-12
            );
            let mut q6 = q;
            q6[5] -= 1.3;
            let p6 = flange_pose(&q6);
            assert!((p6.translation.vector - p.translation.vector).norm() < 1e-12);
            let z = |p: &Isometry3<f64>| p.rotation * Vector3::z();
            assert!((z(&p6) - z(&p)).norm() < 1e-12);
            let rel = p.rotation.inverse() * p6.rotation;
            assert!((rel.angle() - 1.3).abs() < 1e-12);
            assert!((rel.axis().unwrap().into_inner() + Vector3::z()).norm() < 1e-9);
        }
    }

    #[test]
    fn tcp_offset_composes_in_the_flange_frame() {
        // 15 cm along the flange z, which at the zero pose points along −Y (see above).
        let arm = Ur5e::new(Isometry3::translation(0.0, 0.0, 0.15));
        let p = arm.tcp_pose(&[0.0; 6]);
        let rx90 = Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0);
        assert_pose(&p, [-0.8172, -0.2329 - 0.15, 0.0628], rx90, 1e-12);
        // A rotated offset from a UR TCP setting; TCP = flange · offset for any q.
        let off = from_ur_pose_vector([0.01, -0.02, 0.2, 0.0, 0.0, FRAC_PI_2]).unwrap();
        let arm = Ur5e::new(off);
        for q in random_qs(5) {
            let flange = arm.flange_pose(&q);
            let tcp = arm.tcp_pose(&q);
            let expect = flange * Point3::new(0.01, -0.02, 0.2);
            assert!((tcp.translation.vector - expect.coords).norm() < 1e-12);
            // TCP x axis = flange y axis (a quarter turn about flange z).
            let tx = tcp.rotation * Vector3::x();
            let fy = flange.rotation * Vector3::y();
            assert!((tx - fy).norm() < 1e-12);
        }
        assert_eq!(Ur5e::default().tcp_pose(&[0.1; 6]), flange_pose(&[0.1; 6]));
    }

    #[test]
    fn non_finite_inputs_are_refused() {
        let q = [0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0];
        assert!(matches!(
            Ur5e::default().try_tcp_pose(&q),
            Err(Ur5eError::NonFiniteJoints(_))
        ));
        assert!(Ur5e::default().try_tcp_pose(&[0.3; 6]).is_ok());
        let e = from_ur_pose_vector([0.0, 0.0, f64::INFINITY, 0.0, 0.0, 0.0]).unwrap_err();
        assert!(matches!(e, Ur5eError::NonFinitePose(_)));
        assert!(e.to_string().contains("non-finite"));
    }

    #[test]
    fn pose_vector_round_trips_including_near_pi_and_zero() {
        let axes = [
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(0.0, 1.0, -1.0).normalize(),
            Vector3::new(0.3, -0.5, 0.8).normalize(),
        ];
        let angles = [0.0, 1e-12, 1e-6, 0.5, 2.0, PI - 1e-3, PI - 1e-7, PI - 1e-10];
        for axis in axes {
            for angle in angles {
                let v = [
                    0.1,
                    -0.2,
                    0.3,
                    axis.x * angle,
                    axis.y * angle,
                    axis.z * angle,
                ];
                let p = from_ur_pose_vector(v).unwrap();
                let w = ur_pose_vector(&p);
                for i in 0..6 {
                    // Below π the vector itself round-trips to near machine precision.
                    assert!((w[i] - v[i]).abs() < 1e-12, "{angle}: {w:?} vs {v:?}");
                }
            }
            // Exactly π: either sign is the same rotation.
            let v = [0.0, 0.0, 0.0, axis.x * PI, axis.y * PI, axis.z * PI];
            let p = from_ur_pose_vector(v).unwrap();
            let w = ur_pose_vector(&p);
            let wv = Vector3::new(w[3], w[4], w[5]);
            assert!((wv.norm() - PI).abs() < 1e-12);
            assert!((wv.normalize().dot(&axis).abs() - 1.0).abs() < 1e-12);
            // Beyond π: wraps to 2π − θ about −axis, same rotation.
            let big = 3.5;
            let v = [0.0, 0.0, 0.0, axis.x * big, axis.y * big, axis.z * big];
            let w = ur_pose_vector(&from_ur_pose_vector(v).unwrap());
            let wv = Vector3::new(w[3], w[4], w[5]);
            assert!((wv - axis * (big - 2.0 * PI)).norm() < 1e-12);
        }
        // Poses from FK round-trip through the vector (rotation and translation).
        for q in random_qs(20) {
            let p = flange_pose(&q);
            let back = from_ur_pose_vector(ur_pose_vector(&p)).unwrap();
            assert!(back.rotation.angle_to(&p.rotation) < 1e-12);
            assert!((back.translation.vector - p.translation.vector).norm() < 1e-15);
        }
    }
}

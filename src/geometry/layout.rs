//! The layouts `DESIGN.md` fixes for every file and tensor that carries them: a label point
//! (what `traj/*/points` stores per point, and the model's ẑ_{t,k}) and the state s_t (what the
//! label files store as `state`, and what the policy sees at run time, from the simulator or
//! the arms).
//!
//! | layout | floats | order |
//! |---|---|---|
//! | label point | [`POINT_DIM`] = 9 | u, v (normalised image coordinates), d (depth, m), rot6d offset (6) |
//! | state s_t, per arm | [`STATE_DIM`] = 10 | base-frame position (3), base-frame rot6d (6), gripper opening ([`STATE_GRIPPER`]) |
use nalgebra::{Isometry3, Point3, Rotation3, UnitQuaternion, Vector3};

use super::rotation::to_rot6d;

/// Floats per label point.
pub const POINT_DIM: usize = 9;
/// Floats of the state s_t of one arm.
pub const STATE_DIM: usize = 10;
/// Index of the gripper opening in s_t.
pub const STATE_GRIPPER: usize = 9;

/// The state s_t the policy sees: EE position in the robot base frame (3), EE orientation in the
/// base frame as rot6d (6), gripper opening (LIBERO: finger qpos[0] − qpos[1]; UR5e: the
/// gripper's width). The label files store it; `fram-eval` computes it from the live simulator
/// and `fram-deploy` from the arms' TCP poses with this same function.
pub fn state_vector(
    world_from_base: &Isometry3<f64>,
    ee_pos_world: &Vector3<f64>,
    ee_rot_world: &UnitQuaternion<f64>,
    gripper_opening: f64,
) -> [f32; STATE_DIM] {
    let p = world_from_base.inverse_transform_point(&Point3::from(*ee_pos_world));
    let r: Rotation3<f64> =
        (world_from_base.rotation.inverse() * ee_rot_world).to_rotation_matrix();
    let mut s = [0f32; STATE_DIM];
    for (o, x) in s.iter_mut().zip(p.iter().chain(to_rot6d(&r).iter())) {
        *o = *x as f32;
    }
    s[STATE_GRIPPER] = gripper_opening as f32;
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn state_is_position_rot6d_and_opening_in_the_base_frame() {
        // Base 1 m along world x and turned 90° about z; EE at world (1, 2, 0.5), unrotated.
        let base = Isometry3::new(
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::z() * std::f64::consts::FRAC_PI_2,
        );
        let s = state_vector(
            &base,
            &Vector3::new(1.0, 2.0, 0.5),
            &UnitQuaternion::identity(),
            0.04,
        );
        // In the base frame the EE is 2 m along the base's x, and turned −90° about z.
        for (got, want) in s[..3].iter().zip([2.0, 0.0, 0.5]) {
            assert!((got - want).abs() < 1e-6, "{s:?}");
        }
        let r = Rotation3::from_axis_angle(&Vector3::z_axis(), -std::f64::consts::FRAC_PI_2);
        for (got, want) in s[3..9].iter().zip(to_rot6d(&r)) {
            assert!((*got as f64 - want).abs() < 1e-6, "{s:?}");
        }
        assert_eq!(s[STATE_GRIPPER], 0.04);
    }
}

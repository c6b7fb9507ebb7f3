//! Geometry shared by every part of fram: rotations (quaternions, axis-angle, rot6d), rigid
//! transforms, pinhole cameras and projection into normalised image coordinates, MJCF frame
//! chains, UR5e forward kinematics and ROS camera models with lens distortion. Conventions are those of `DESIGN.md`: OpenCV camera axes (x right, y down, z forward),
//! normalised coordinates in the `grid_sample(align_corners=False)` convention on the *upright* image.
//!
//! The submodules are crate-private (the rest of the crate reaches in through
//! `crate::geometry::<submodule>` paths); what users need is re-exported here.
pub(crate) mod camera;
pub(crate) mod distortion;
pub(crate) mod layout;
pub(crate) mod mjcf;
pub(crate) mod rotation;
pub(crate) mod ur5e;

// Cameras: pinhole projection and ROS camera models with distortion.
pub use camera::{Camera, Intrinsics, Lens, Projection, Validity};
pub use distortion::{CameraModel, CameraModelError, Distortion, Invalid, Projected};
// The label-point and state layouts.
pub use layout::{POINT_DIM, STATE_DIM, STATE_GRIPPER};
pub use mjcf::{CameraMount, CameraSpec, Mjcf, MjcfError};
pub use nalgebra::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
// UR5e kinematics and the UR pose-vector convention.
pub use ur5e::{
    flange_pose, from_ur_pose_vector, ur_pose_vector, DhTable, Ur5e, Ur5eError, UR_JOINTS,
};

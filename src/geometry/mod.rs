//! Geometry shared by every part of fram: rotations (quaternions, axis-angle, rot6d), rigid
//! transforms, pinhole cameras and projection into normalised image coordinates, MJCF frame
//! chains, UR5e forward kinematics and ROS camera models with lens distortion. Conventions are those of `DESIGN.md`: OpenCV camera axes (x right, y down, z forward),
//! normalised coordinates in the `grid_sample(align_corners=False)` convention on the *upright* image.
pub mod camera;
pub mod distortion;
pub mod layout;
pub mod mjcf;
pub mod rotation;
pub mod ur5e;

pub use camera::{Camera, Intrinsics, Projection, Validity};
pub use distortion::{CameraModel, CameraModelError, Distortion, Invalid, Projected};
pub use mjcf::{Mjcf, MjcfError};
pub use nalgebra::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
pub use ur5e::{flange_pose, from_ur_pose_vector, ur_pose_vector, DhTable, Ur5e, Ur5eError};

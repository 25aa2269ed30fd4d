//! Domain types and numerics shared by every part of e3pose.
//!
//! Conventions (fixed here, used everywhere):
//! - Units are millimetres, radians and seconds. Degrees appear only at
//!   user-facing edges, through the `*_deg` helpers.
//! - The world frame is scanner patient coordinates in **LPS** (+x towards the
//!   patient's left, +y posterior, +z superior), as DICOM, Siemens and MRD use.
//!   NIfTI files are RAS; [`nifti`] converts at the file boundary and nowhere else.
//! - A [`Volume`] is voxels indexed `[i, j, k]` plus a 4×4 voxel→world affine in mm.
//! - The head frame has its origin at the brain centre of mass, with
//!   e_x = left→right, e_y = posterior→anterior, e_z = inferior→superior of the fetus.
//! - A head [`Pose`] maps head-frame coordinates to world: x_w = R x_h + t, so the
//!   columns of R are e_x, e_y, e_z in world coordinates.
//! - A slice [`Plane`] is an SE(3) frame: origin = slice centre, columns read, phase, normal.

pub mod axes;
pub mod coverage;
pub mod geometry;
pub mod mask;
pub mod metrics;
pub mod nifti;
pub mod resample;
pub mod volume;

pub use axes::{AxisError, AxisEstimate, RotationRule, rotation_by_rule, rotation_from_axes};
pub use geometry::{Orientation, Plane, Pose, PoseError, StackPlan, StackPlanError};
pub use mask::{BoundingBox, Connectivity, Mask};
pub use volume::{Grid, Volume, VolumeError};

/// Re-exported so that downstream crates use the same linear algebra types.
pub use nalgebra;
pub use ndarray;

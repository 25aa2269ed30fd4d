//! Between the wire (e3pose.v1) and the domain (core): every check on what a
//! client sends happens here, and each failure names the offending field.

use e3pose_core::geometry::{Orientation, Plane, Pose, StackPlan, rotation_from_matrix};
use e3pose_core::nalgebra::{Matrix3, Matrix4, Point3, Vector3};
use e3pose_core::{Volume, VolumeError};
use e3pose_proto::v1;
use ndarray::{Array3, ShapeBuilder};
use thiserror::Error;

use crate::pipeline::MAX_AXIS_SKEW;

/// A request field that cannot be used, and why.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum InputError {
    #[error("missing field {0}")]
    Missing(&'static str),
    #[error("dims must have 3 entries (i, j, k), got {0}")]
    DimsRank(usize),
    #[error("dims {0:?}: every dimension must be at least 2")]
    DimsTooSmall([u32; 3]),
    #[error("dims {dims:?} hold {voxels} voxels, above the limit of {limit}")]
    TooManyVoxels {
        dims: [u32; 3],
        voxels: u64,
        limit: u64,
    },
    #[error("voxel_type is unspecified or unknown ({0})")]
    VoxelType(i32),
    #[error("voxels has {got} bytes, dims × voxel size need {expected}")]
    PayloadSize { expected: u64, got: usize },
    #[error("voxel {index} is not finite")]
    NonFiniteVoxel { index: usize },
    #[error("affine must have 16 values (row-major 4×4), got {0}")]
    AffineLength(usize),
    #[error("affine: {0}")]
    Affine(String),
    #[error("affine voxel axes are not orthogonal (skew {0:.2e})")]
    SkewedAffine(f64),
    #[error("{field}: {reason}")]
    Geometry { field: &'static str, reason: String },
    #[error("stack plan: {0}")]
    Plan(String),
}

/// Largest navigator accepted by default: 256³ voxels.
pub const DEFAULT_MAX_VOXELS: u64 = 256 * 256 * 256;

/// Decodes and validates a navigator's volume.
pub fn navigator_volume(nav: &v1::Navigator, max_voxels: u64) -> Result<Volume, InputError> {
    if nav.dims.len() != 3 {
        return Err(InputError::DimsRank(nav.dims.len()));
    }
    let dims = [nav.dims[0], nav.dims[1], nav.dims[2]];
    if dims.iter().any(|&d| d < 2) {
        return Err(InputError::DimsTooSmall(dims));
    }
    // u32³ can overflow u64; count in u128.
    let voxels = dims.iter().map(|&d| d as u128).product::<u128>();
    if voxels > max_voxels as u128 {
        let voxels = u64::try_from(voxels).unwrap_or(u64::MAX);
        return Err(InputError::TooManyVoxels {
            dims,
            voxels,
            limit: max_voxels,
        });
    }
    let voxels = voxels as u64;
    let voxel_type = v1::VoxelType::try_from(nav.voxel_type)
        .ok()
        .filter(|t| *t != v1::VoxelType::Unspecified)
        .ok_or(InputError::VoxelType(nav.voxel_type))?;
    let size = match voxel_type {
        v1::VoxelType::Int16 | v1::VoxelType::Uint16 => 2,
        _ => 4,
    };
    let expected = voxels * size;
    if nav.voxels.len() as u64 != expected {
        return Err(InputError::PayloadSize {
            expected,
            got: nav.voxels.len(),
        });
    }
    let affine = affine_from_wire(&nav.affine)?;
    let mut values = Vec::with_capacity(voxels as usize);
    match voxel_type {
        v1::VoxelType::Int16 => values.extend(
            nav.voxels
                .chunks_exact(2)
                .map(|b| i16::from_le_bytes([b[0], b[1]]) as f32),
        ),
        v1::VoxelType::Uint16 => values.extend(
            nav.voxels
                .chunks_exact(2)
                .map(|b| u16::from_le_bytes([b[0], b[1]]) as f32),
        ),
        _ => {
            for (index, b) in nav.voxels.chunks_exact(4).enumerate() {
                let v = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                if !v.is_finite() {
                    return Err(InputError::NonFiniteVoxel { index });
                }
                values.push(v);
            }
        }
    }
    let [nx, ny, nz] = dims.map(|d| d as usize);
    let data =
        Array3::from_shape_vec((nx, ny, nz).f(), values).map_err(|_| InputError::PayloadSize {
            expected,
            got: nav.voxels.len(),
        })?;
    let volume =
        Volume::new(data.as_standard_layout().to_owned(), affine).map_err(|e| match e {
            VolumeError::NonFiniteVoxel(_) => InputError::NonFiniteVoxel { index: 0 },
            other => InputError::Affine(other.to_string()),
        })?;
    let skew = volume.grid().axis_skew();
    if skew > MAX_AXIS_SKEW {
        return Err(InputError::SkewedAffine(skew));
    }
    Ok(volume)
}

/// Encodes a volume for the wire (float32, i fastest): the simulated
/// scanner's encoder, shared so client and server tests write the same bytes.
pub use e3pose_client_sim::wire::navigator_from_volume;

pub fn affine_from_wire(values: &[f64]) -> Result<Matrix4<f64>, InputError> {
    if values.len() != 16 {
        return Err(InputError::AffineLength(values.len()));
    }
    if values.iter().any(|v| !v.is_finite()) {
        return Err(InputError::Affine("has a non-finite entry".into()));
    }
    let m = Matrix4::from_row_slice(values);
    if [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]] != [0.0, 0.0, 0.0, 1.0] {
        return Err(InputError::Affine("last row must be 0 0 0 1".into()));
    }
    let det = m.fixed_view::<3, 3>(0, 0).determinant();
    if det.abs() < 1e-6 {
        return Err(InputError::Affine(format!("is singular (det {det:.3e})")));
    }
    Ok(m)
}

pub use e3pose_client_sim::wire::affine_to_wire;

pub fn vec3(v: &Vector3<f64>) -> v1::Vec3 {
    v1::Vec3 {
        x: v.x,
        y: v.y,
        z: v.z,
    }
}

pub fn point3(p: &Point3<f64>) -> v1::Vec3 {
    vec3(&p.coords)
}

fn vector(v: &Option<v1::Vec3>, field: &'static str) -> Result<Vector3<f64>, InputError> {
    let v = v.as_ref().ok_or(InputError::Missing(field))?;
    let out = Vector3::new(v.x, v.y, v.z);
    if out.iter().any(|c| !c.is_finite()) {
        return Err(InputError::Geometry {
            field,
            reason: "non-finite component".into(),
        });
    }
    Ok(out)
}

pub fn pose_to_wire(p: &Pose) -> v1::Pose {
    let r = p.rotation.matrix();
    v1::Pose {
        rotation: (0..3)
            .flat_map(|i| (0..3).map(move |j| r[(i, j)]))
            .collect(),
        translation: Some(vec3(&p.translation)),
    }
}

pub fn pose_from_wire(p: &v1::Pose) -> Result<Pose, InputError> {
    if p.rotation.len() != 9 {
        return Err(InputError::Geometry {
            field: "pose.rotation",
            reason: format!("needs 9 values, got {}", p.rotation.len()),
        });
    }
    let r = Matrix3::from_row_slice(&p.rotation);
    let rotation = rotation_from_matrix(&r).map_err(|e| InputError::Geometry {
        field: "pose.rotation",
        reason: e.to_string(),
    })?;
    Ok(Pose::new(
        rotation,
        vector(&p.translation, "pose.translation")?,
    ))
}

pub fn plane_to_wire(p: &Plane) -> v1::Plane {
    v1::Plane {
        origin: Some(point3(&p.origin())),
        read: Some(vec3(&p.read())),
        phase: Some(vec3(&p.phase())),
        normal: Some(vec3(&p.normal())),
    }
}

/// A plane from origin, read and phase (the normal is recomputed as read × phase).
pub fn plane_from_wire(p: &v1::Plane, field: &'static str) -> Result<Plane, InputError> {
    let origin = vector(&p.origin, field)?;
    let read = vector(&p.read, field)?;
    let phase = vector(&p.phase, field)?;
    let (rn, pn) = (read.norm(), phase.norm());
    if rn < 1e-9 || pn < 1e-9 {
        return Err(InputError::Geometry {
            field,
            reason: "read and phase must be non-zero".into(),
        });
    }
    Plane::from_directions(Point3::from(origin), read / rn, phase / pn).map_err(|e| {
        InputError::Geometry {
            field,
            reason: format!("read and phase must be orthogonal unit vectors ({e})"),
        }
    })
}

pub fn stack_plan_from_wire(plan: &v1::StackPlan) -> Result<StackPlan, InputError> {
    let plan_err = |e: e3pose_core::StackPlanError| InputError::Plan(e.to_string());
    match &plan.kind {
        Some(v1::stack_plan::Kind::Parallel(p)) => {
            let orientation = match v1::SliceOrientation::try_from(p.orientation) {
                Ok(v1::SliceOrientation::Sagittal) => Orientation::Sagittal,
                Ok(v1::SliceOrientation::Coronal) => Orientation::Coronal,
                Ok(v1::SliceOrientation::Axial) => Orientation::Axial,
                _ => {
                    return Err(InputError::Plan(format!(
                        "unknown orientation {}",
                        p.orientation
                    )));
                }
            };
            StackPlan::parallel(
                orientation,
                p.slices as usize,
                plan.thickness_mm,
                plan.spacing_mm,
            )
            .map_err(plan_err)
        }
        Some(v1::stack_plan::Kind::Explicit(e)) => {
            let planes = e
                .planes
                .iter()
                .map(|p| plane_from_wire(p, "plan.explicit.planes"))
                .collect::<Result<Vec<_>, _>>()?;
            StackPlan::explicit(planes, plan.thickness_mm, plan.spacing_mm).map_err(plan_err)
        }
        None => Err(InputError::Missing("plan.kind (parallel or explicit)")),
    }
}

/// A session's tracking option from the wire (`None`: unspecified or
/// unknown, so the server's configuration decides).
pub fn tracking_mode_from_wire(value: i32) -> Option<crate::session::TrackingMode> {
    use crate::session::TrackingMode;
    match v1::Tracking::try_from(value).ok()? {
        v1::Tracking::Unspecified => None,
        v1::Tracking::Raw => Some(TrackingMode::Raw),
        v1::Tracking::Tracked => Some(TrackingMode::Tracked),
        v1::Tracking::Predicted => Some(TrackingMode::Predicted),
    }
}

pub fn tracking_mode_to_wire(mode: crate::session::TrackingMode) -> v1::Tracking {
    use crate::session::TrackingMode;
    match mode {
        TrackingMode::Raw => v1::Tracking::Raw,
        TrackingMode::Tracked => v1::Tracking::Tracked,
        TrackingMode::Predicted => v1::Tracking::Predicted,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use e3pose_core::Grid;

    fn sample() -> Volume {
        let g = Grid::centred(
            [4, 3, 2],
            &Matrix3::identity(),
            [2.0; 3],
            Point3::new(1.0, 2.0, 3.0),
        )
        .expect("grid");
        Volume::new(
            Array3::from_shape_fn((4, 3, 2), |(i, j, k)| (i * 100 + j * 10 + k) as f32),
            *g.affine(),
        )
        .expect("volume")
    }

    #[test]
    fn navigator_round_trip() {
        let v = sample();
        let nav = navigator_from_volume("s", 3, 1.5, &v);
        let back = navigator_volume(&nav, DEFAULT_MAX_VOXELS).expect("valid");
        assert_eq!(back.data(), v.data());
        assert_eq!(back.affine(), v.affine());
    }

    #[test]
    fn each_bad_field_is_named() {
        let good = navigator_from_volume("s", 0, 0.0, &sample());
        let mut n = good.clone();
        n.dims = vec![4, 3];
        assert_eq!(
            navigator_volume(&n, DEFAULT_MAX_VOXELS),
            Err(InputError::DimsRank(2))
        );
        let mut n = good.clone();
        n.voxels.pop();
        assert!(matches!(
            navigator_volume(&n, DEFAULT_MAX_VOXELS),
            Err(InputError::PayloadSize { .. })
        ));
        let mut n = good.clone();
        n.voxel_type = 42;
        assert_eq!(
            navigator_volume(&n, DEFAULT_MAX_VOXELS),
            Err(InputError::VoxelType(42))
        );
        let mut n = good.clone();
        n.voxels[4..8].copy_from_slice(&f32::NAN.to_le_bytes());
        assert_eq!(
            navigator_volume(&n, DEFAULT_MAX_VOXELS),
            Err(InputError::NonFiniteVoxel { index: 1 })
        );
        let mut n = good.clone();
        n.affine = vec![0.0; 16];
        assert!(matches!(
            navigator_volume(&n, DEFAULT_MAX_VOXELS),
            Err(InputError::Affine(_))
        ));
        let mut n = good.clone();
        n.affine[1] = 1.0; // shear
        assert!(matches!(
            navigator_volume(&n, DEFAULT_MAX_VOXELS),
            Err(InputError::SkewedAffine(_))
        ));
        let mut n = good.clone();
        n.affine.truncate(12);
        assert_eq!(
            navigator_volume(&n, DEFAULT_MAX_VOXELS),
            Err(InputError::AffineLength(12))
        );
        assert!(matches!(
            navigator_volume(&good, 10),
            Err(InputError::TooManyVoxels { .. })
        ));
        let mut n = good;
        n.dims = vec![u32::MAX, u32::MAX, u32::MAX];
        assert!(matches!(
            navigator_volume(&n, DEFAULT_MAX_VOXELS),
            Err(InputError::TooManyVoxels { .. })
        ));
    }
}

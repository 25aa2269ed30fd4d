//! Between the wire (`e3pose.v1`) and the domain (`e3pose-core`), in both
//! directions, for the server and the clients alike: the one copy of every
//! encoder and of every check on what arrives. Each failure names the
//! offending field.

use crate::v1;
use e3pose_core::geometry::{Orientation, Plane, Pose, StackPlan, rotation_from_matrix};
use e3pose_core::nalgebra::{Matrix3, Matrix4, Point3, Vector3};
use e3pose_core::{Volume, VolumeError};
use ndarray::{Array3, ShapeBuilder};
use thiserror::Error;

/// A message field that cannot be used, and why.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum WireError {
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
    Invalid { field: &'static str, reason: String },
    #[error("stack plan: {0}")]
    Plan(String),
}

/// Largest navigator accepted by default: 256³ voxels.
pub const DEFAULT_MAX_VOXELS: u64 = 256 * 256 * 256;

/// What a decoded navigator may be.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NavigatorLimits {
    /// Most voxels (i × j × k).
    pub max_voxels: u64,
    /// Largest skew of the affine's voxel axes (|cos| between two of them)
    /// that the receiver can use.
    pub max_axis_skew: f64,
}

impl NavigatorLimits {
    /// No size or skew limit: for a client reading back volumes it encoded.
    pub const UNBOUNDED: NavigatorLimits = NavigatorLimits {
        max_voxels: u64::MAX,
        max_axis_skew: f64::INFINITY,
    };
}

/// Decodes and validates a navigator's volume.
pub fn navigator_volume(nav: &v1::Navigator, limits: NavigatorLimits) -> Result<Volume, WireError> {
    let max_voxels = limits.max_voxels;
    if nav.dims.len() != 3 {
        return Err(WireError::DimsRank(nav.dims.len()));
    }
    let dims = [nav.dims[0], nav.dims[1], nav.dims[2]];
    if dims.iter().any(|&d| d < 2) {
        return Err(WireError::DimsTooSmall(dims));
    }
    // u32³ can overflow u64; count in u128.
    let voxels = dims.iter().map(|&d| d as u128).product::<u128>();
    if voxels > max_voxels as u128 {
        let voxels = u64::try_from(voxels).unwrap_or(u64::MAX);
        return Err(WireError::TooManyVoxels {
            dims,
            voxels,
            limit: max_voxels,
        });
    }
    let voxels = voxels as u64;
    let voxel_type = v1::VoxelType::try_from(nav.voxel_type)
        .ok()
        .filter(|t| *t != v1::VoxelType::Unspecified)
        .ok_or(WireError::VoxelType(nav.voxel_type))?;
    let size = match voxel_type {
        v1::VoxelType::Int16 | v1::VoxelType::Uint16 => 2,
        _ => 4,
    };
    let expected = voxels * size;
    if nav.voxels.len() as u64 != expected {
        return Err(WireError::PayloadSize {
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
                    return Err(WireError::NonFiniteVoxel { index });
                }
                values.push(v);
            }
        }
    }
    let [nx, ny, nz] = dims.map(|d| d as usize);
    let data =
        Array3::from_shape_vec((nx, ny, nz).f(), values).map_err(|_| WireError::PayloadSize {
            expected,
            got: nav.voxels.len(),
        })?;
    let volume =
        Volume::new(data.as_standard_layout().to_owned(), affine).map_err(|e| match e {
            VolumeError::NonFiniteVoxel(_) => WireError::NonFiniteVoxel { index: 0 },
            other => WireError::Affine(other.to_string()),
        })?;
    let skew = volume.grid().axis_skew();
    if skew > limits.max_axis_skew {
        return Err(WireError::SkewedAffine(skew));
    }
    Ok(volume)
}

/// Encodes a volume as a navigator (float32, i fastest, row-major affine).
pub fn navigator_from_volume(
    session_id: &str,
    index: u32,
    time_s: f64,
    volume: &Volume,
) -> v1::Navigator {
    let d = volume.dims();
    let mut voxels = Vec::with_capacity(4 * volume.data().len());
    for k in 0..d[2] {
        for j in 0..d[1] {
            for i in 0..d[0] {
                voxels.extend_from_slice(&volume.data()[[i, j, k]].to_le_bytes());
            }
        }
    }
    v1::Navigator {
        session_id: session_id.to_string(),
        index,
        acquisition_time_s: time_s,
        dims: d.iter().map(|&x| x as u32).collect(),
        voxel_type: v1::VoxelType::Float32 as i32,
        voxels,
        affine: affine_to_wire(volume.affine()),
        previous_slice: None,
    }
}

pub fn affine_from_wire(values: &[f64]) -> Result<Matrix4<f64>, WireError> {
    if values.len() != 16 {
        return Err(WireError::AffineLength(values.len()));
    }
    if values.iter().any(|v| !v.is_finite()) {
        return Err(WireError::Affine("has a non-finite entry".into()));
    }
    let m = Matrix4::from_row_slice(values);
    if [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]] != [0.0, 0.0, 0.0, 1.0] {
        return Err(WireError::Affine("last row must be 0 0 0 1".into()));
    }
    let det = m.fixed_view::<3, 3>(0, 0).determinant();
    if det.abs() < 1e-6 {
        return Err(WireError::Affine(format!("is singular (det {det:.3e})")));
    }
    Ok(m)
}

/// Row-major 4×4, as the wire carries it.
pub fn affine_to_wire(m: &Matrix4<f64>) -> Vec<f64> {
    (0..4)
        .flat_map(|r| (0..4).map(move |c| m[(r, c)]))
        .collect()
}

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

fn vector(v: &Option<v1::Vec3>, field: &'static str) -> Result<Vector3<f64>, WireError> {
    let v = v.as_ref().ok_or(WireError::Missing(field))?;
    let out = Vector3::new(v.x, v.y, v.z);
    if out.iter().any(|c| !c.is_finite()) {
        return Err(WireError::Invalid {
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

/// A pose: a 3×3 row-major rotation and a translation. `field` names the
/// message field in errors.
pub fn pose_from_wire(p: &v1::Pose, field: &'static str) -> Result<Pose, WireError> {
    if p.rotation.len() != 9 || p.rotation.iter().any(|v| !v.is_finite()) {
        return Err(WireError::Invalid {
            field,
            reason: format!(
                "rotation needs 9 finite values, got {} values",
                p.rotation.len()
            ),
        });
    }
    let r = Matrix3::from_row_slice(&p.rotation);
    let rotation = rotation_from_matrix(&r).map_err(|e| WireError::Invalid {
        field,
        reason: format!("rotation: {e}"),
    })?;
    Ok(Pose::new(rotation, vector(&p.translation, field)?))
}

/// A point (a `Vec3` field that must be present and finite).
pub fn point_from_wire(
    v: &Option<v1::Vec3>,
    field: &'static str,
) -> Result<Point3<f64>, WireError> {
    vector(v, field).map(Point3::from)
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
pub fn plane_from_wire(p: &v1::Plane, field: &'static str) -> Result<Plane, WireError> {
    let origin = vector(&p.origin, field)?;
    let read = vector(&p.read, field)?;
    let phase = vector(&p.phase, field)?;
    let (rn, pn) = (read.norm(), phase.norm());
    if rn < 1e-9 || pn < 1e-9 {
        return Err(WireError::Invalid {
            field,
            reason: "read and phase must be non-zero".into(),
        });
    }
    Plane::from_directions(Point3::from(origin), read / rn, phase / pn).map_err(|e| {
        WireError::Invalid {
            field,
            reason: format!("read and phase must be orthogonal unit vectors ({e})"),
        }
    })
}

pub fn stack_plan_from_wire(plan: &v1::StackPlan) -> Result<StackPlan, WireError> {
    let plan_err = |e: e3pose_core::StackPlanError| WireError::Plan(e.to_string());
    match &plan.kind {
        Some(v1::stack_plan::Kind::Parallel(p)) => {
            let orientation = match v1::SliceOrientation::try_from(p.orientation) {
                Ok(v1::SliceOrientation::Sagittal) => Orientation::Sagittal,
                Ok(v1::SliceOrientation::Coronal) => Orientation::Coronal,
                Ok(v1::SliceOrientation::Axial) => Orientation::Axial,
                _ => {
                    return Err(WireError::Plan(format!(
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
        None => Err(WireError::Missing("plan.kind (parallel or explicit)")),
    }
}

/// A reply status as reports and logs name it ("OK", "LOW_CONFIDENCE",
/// "FALLBACK", "ERROR"): the wire enum's name without its prefix, and
/// "UNSPECIFIED" for a value this build does not know.
pub fn status_name(status: i32) -> &'static str {
    v1::Status::try_from(status).map_or("UNSPECIFIED", |s| {
        s.as_str_name().trim_start_matches("STATUS_")
    })
}

/// A reply's pose and plane, when it carries them (ERROR replies do not).
pub fn prescription_geometry(p: &v1::Prescription) -> Result<Option<(Pose, Plane)>, WireError> {
    match (&p.pose, &p.next_plane) {
        (Some(pose), Some(plane)) => Ok(Some((
            pose_from_wire(pose, "pose")?,
            plane_from_wire(plane, "next_plane")?,
        ))),
        (None, None) => Ok(None),
        (None, Some(_)) => Err(WireError::Missing("pose")),
        (Some(_), None) => Err(WireError::Missing("next_plane")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use e3pose_core::Grid;
    use e3pose_core::nalgebra::Rotation3;

    const LIMITS: NavigatorLimits = NavigatorLimits {
        max_voxels: DEFAULT_MAX_VOXELS,
        max_axis_skew: 1e-3,
    };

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
        let back = navigator_volume(&nav, LIMITS).expect("valid");
        assert_eq!(back.data(), v.data());
        assert_eq!(back.affine(), v.affine());
    }

    #[test]
    fn each_bad_field_is_named() {
        let good = navigator_from_volume("s", 0, 0.0, &sample());
        let mut n = good.clone();
        n.dims = vec![4, 3];
        assert_eq!(navigator_volume(&n, LIMITS), Err(WireError::DimsRank(2)));
        let mut n = good.clone();
        n.voxels.pop();
        assert!(matches!(
            navigator_volume(&n, LIMITS),
            Err(WireError::PayloadSize { .. })
        ));
        let mut n = good.clone();
        n.voxel_type = 42;
        assert_eq!(navigator_volume(&n, LIMITS), Err(WireError::VoxelType(42)));
        let mut n = good.clone();
        n.voxels[4..8].copy_from_slice(&f32::NAN.to_le_bytes());
        assert_eq!(
            navigator_volume(&n, LIMITS),
            Err(WireError::NonFiniteVoxel { index: 1 })
        );
        let mut n = good.clone();
        n.affine = vec![0.0; 16];
        assert!(matches!(
            navigator_volume(&n, LIMITS),
            Err(WireError::Affine(_))
        ));
        let mut n = good.clone();
        n.affine[1] = 1.0; // shear
        assert!(matches!(
            navigator_volume(&n, LIMITS),
            Err(WireError::SkewedAffine(_))
        ));
        let mut n = good.clone();
        n.affine.truncate(12);
        assert_eq!(
            navigator_volume(&n, LIMITS),
            Err(WireError::AffineLength(12))
        );
        assert!(matches!(
            navigator_volume(
                &good,
                NavigatorLimits {
                    max_voxels: 10,
                    ..LIMITS
                }
            ),
            Err(WireError::TooManyVoxels { .. })
        ));
        let mut n = good;
        n.dims = vec![u32::MAX, u32::MAX, u32::MAX];
        assert!(matches!(
            navigator_volume(&n, LIMITS),
            Err(WireError::TooManyVoxels { .. })
        ));
    }

    #[test]
    fn planes_and_poses_round_trip() {
        let pose = Pose::new(
            Rotation3::from_euler_angles(0.3, -0.2, 1.1),
            Vector3::new(1.0, -2.0, 3.5),
        );
        let back = pose_from_wire(&pose_to_wire(&pose), "pose").expect("pose");
        assert!((back.rotation.matrix() - pose.rotation.matrix()).norm() < 1e-12);
        assert!((back.translation - pose.translation).norm() < 1e-12);
        let plane = Plane::new(pose);
        let back = plane_from_wire(&plane_to_wire(&plane), "p").expect("plane");
        assert!((back.frame.rotation.matrix() - pose.rotation.matrix()).norm() < 1e-12);
        assert!((back.origin() - plane.origin()).norm() < 1e-12);
        let mut wire = plane_to_wire(&plane);
        wire.read = None;
        assert_eq!(plane_from_wire(&wire, "p"), Err(WireError::Missing("p")));
        let bad = v1::Pose {
            rotation: vec![1.0; 9],
            translation: Some(vec3(&Vector3::zeros())),
        };
        assert!(matches!(
            pose_from_wire(&bad, "pose"),
            Err(WireError::Invalid { field: "pose", .. })
        ));
        let mut nan = pose_to_wire(&pose);
        nan.rotation[4] = f64::NAN;
        assert!(matches!(
            pose_from_wire(&nan, "pose"),
            Err(WireError::Invalid { field: "pose", .. })
        ));
    }

    #[test]
    fn a_reply_carries_both_pose_and_plane_or_neither() {
        let pose = Pose::new(Rotation3::identity(), Vector3::new(1.0, 2.0, 3.0));
        let mut p = v1::Prescription {
            pose: Some(pose_to_wire(&pose)),
            next_plane: Some(plane_to_wire(&Plane::new(pose))),
            ..Default::default()
        };
        assert!(matches!(prescription_geometry(&p), Ok(Some(_))));
        p.next_plane = None;
        assert_eq!(
            prescription_geometry(&p),
            Err(WireError::Missing("next_plane"))
        );
        p.pose = None;
        assert_eq!(prescription_geometry(&p), Ok(None));
    }
}

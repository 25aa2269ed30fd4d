//! The simulated scanner's side of the wire: volumes, planes and fields of
//! view encoded as `e3pose.v1` messages, and the server's replies read back
//! into core types. The server validates what it receives in its own
//! `convert` module; here a reply that cannot be read is a [`WireError`].

use e3pose_core::geometry::rotation_from_matrix;
use e3pose_core::{Plane, Pose, Volume};
use e3pose_proto::v1;
use nalgebra::{Matrix3, Matrix4, Point3, Vector3};
use thiserror::Error;

/// A reply field the client cannot use.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum WireError {
    #[error("reply field {0} is missing")]
    Missing(&'static str),
    #[error("reply field {field}: {reason}")]
    Invalid { field: &'static str, reason: String },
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

/// The inverse of [`navigator_from_volume`]: a float32 navigator back into a
/// volume, for links whose wire format is not `e3pose.v1` (the bridges).
pub fn volume_from_navigator(nav: &v1::Navigator) -> Result<Volume, WireError> {
    let bad = |field, reason: String| WireError::Invalid { field, reason };
    if nav.voxel_type != v1::VoxelType::Float32 as i32 {
        return Err(bad(
            "voxel_type",
            "only float32 navigators are re-encoded".into(),
        ));
    }
    let [n0, n1, n2] = match nav.dims[..] {
        [a, b, c] => [a as usize, b as usize, c as usize],
        _ => return Err(bad("dims", format!("need 3, got {}", nav.dims.len()))),
    };
    if nav.voxels.len() != 4 * n0 * n1 * n2 {
        return Err(bad(
            "voxels",
            format!("{} bytes for {n0}×{n1}×{n2} float32", nav.voxels.len()),
        ));
    }
    if nav.affine.len() != 16 {
        return Err(bad(
            "affine",
            format!("need 16 numbers, got {}", nav.affine.len()),
        ));
    }
    let affine = Matrix4::from_row_slice(&nav.affine);
    // i runs fastest on the wire (Fortran order).
    let at = |i: usize, j: usize, k: usize| 4 * (i + n0 * (j + n1 * k));
    let data = ndarray::Array3::from_shape_fn((n0, n1, n2), |(i, j, k)| {
        let o = at(i, j, k);
        f32::from_le_bytes([
            nav.voxels[o],
            nav.voxels[o + 1],
            nav.voxels[o + 2],
            nav.voxels[o + 3],
        ])
    });
    Volume::new(data, affine).map_err(|e| bad("navigator", e.to_string()))
}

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

pub fn plane_to_wire(p: &Plane) -> v1::Plane {
    v1::Plane {
        origin: Some(vec3(&p.origin().coords)),
        read: Some(vec3(&p.read())),
        phase: Some(vec3(&p.phase())),
        normal: Some(vec3(&p.normal())),
    }
}

fn vector(v: &Option<v1::Vec3>, field: &'static str) -> Result<Vector3<f64>, WireError> {
    let v = v.as_ref().ok_or(WireError::Missing(field))?;
    let out = Vector3::new(v.x, v.y, v.z);
    if out.iter().all(|c| c.is_finite()) {
        Ok(out)
    } else {
        Err(WireError::Invalid {
            field,
            reason: "non-finite component".into(),
        })
    }
}

pub fn point_from_wire(
    v: &Option<v1::Vec3>,
    field: &'static str,
) -> Result<Point3<f64>, WireError> {
    vector(v, field).map(Point3::from)
}

pub fn pose_from_wire(p: &v1::Pose, field: &'static str) -> Result<Pose, WireError> {
    if p.rotation.len() != 9 || p.rotation.iter().any(|v| !v.is_finite()) {
        return Err(WireError::Invalid {
            field,
            reason: format!("rotation needs 9 finite values, got {}", p.rotation.len()),
        });
    }
    let rotation = rotation_from_matrix(&Matrix3::from_row_slice(&p.rotation)).map_err(|e| {
        WireError::Invalid {
            field,
            reason: e.to_string(),
        }
    })?;
    Ok(Pose::new(rotation, vector(&p.translation, field)?))
}

pub fn plane_from_wire(p: &v1::Plane, field: &'static str) -> Result<Plane, WireError> {
    let origin = vector(&p.origin, field)?;
    let read = vector(&p.read, field)?;
    let phase = vector(&p.phase, field)?;
    let bad = |reason: String| WireError::Invalid { field, reason };
    let (rn, pn) = (read.norm(), phase.norm());
    if rn < 1e-9 || pn < 1e-9 {
        return Err(bad("read and phase must be non-zero".into()));
    }
    Plane::from_directions(Point3::from(origin), read / rn, phase / pn)
        .map_err(|e| bad(format!("read and phase are not orthogonal ({e})")))
}

/// The reply's pose and plane, when it carries them (ERROR replies do not).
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
    use nalgebra::Rotation3;

    #[test]
    fn planes_and_poses_round_trip() {
        let pose = Pose::new(
            Rotation3::from_euler_angles(0.3, -0.2, 1.1),
            Vector3::new(1.0, -2.0, 3.5),
        );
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
            Err(WireError::Invalid { .. })
        ));
    }

    #[test]
    fn navigators_decode_back_to_their_volume() {
        let data = ndarray::Array3::from_shape_fn((3, 4, 5), |(i, j, k)| {
            (i as f32) + 10.0 * j as f32 + 100.0 * k as f32
        });
        let mut affine = Matrix4::identity();
        affine[(0, 3)] = -7.5;
        affine[(1, 1)] = 2.0;
        let v = Volume::new(data, affine).expect("volume");
        let nav = navigator_from_volume("s", 0, 0.0, &v);
        let back = volume_from_navigator(&nav).expect("decodes");
        assert_eq!(back.data(), v.data());
        assert_eq!(back.affine(), v.affine());
        let mut short = nav.clone();
        short.voxels.pop();
        assert!(volume_from_navigator(&short).is_err());
    }
}

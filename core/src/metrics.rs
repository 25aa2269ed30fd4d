//! Accuracy metrics: rotation and translation error, AAD, slice obliqueness.

use nalgebra::{Point3, Rotation3};

use crate::geometry::{Plane, Pose};
use crate::mask::Mask;
use crate::volume::Grid;

/// Geodesic distance between two rotations, the angle of R_a R_bᵀ, in radians (0..π).
pub fn rotation_error(a: &Rotation3<f64>, b: &Rotation3<f64>) -> f64 {
    // atan2 of the skew part against the trace: arccos((tr − 1)/2) loses
    // about 1e-8 rad near 0 (a pose compared with itself reads 1e-6°), and
    // replay compares prescriptions at that scale.
    let e = (a * b.inverse()).into_inner();
    let cos = (e.trace() - 1.0) / 2.0;
    let skew = nalgebra::Vector3::new(
        e[(2, 1)] - e[(1, 2)],
        e[(0, 2)] - e[(2, 0)],
        e[(1, 0)] - e[(0, 1)],
    );
    (skew.norm() / 2.0).atan2(cos)
}

/// Distance between the translations, in mm.
pub fn translation_error(a: &Pose, b: &Pose) -> f64 {
    (a.translation - b.translation).norm()
}

/// World coordinates of a mask's surface voxels.
pub fn surface_points_world(mask: &Mask, grid: &Grid) -> Vec<Point3<f64>> {
    mask.surface_voxels()
        .into_iter()
        .map(|[i, j, k]| grid.voxel_to_world(Point3::new(i as f64, j as f64, k as f64)))
        .collect()
}

/// Average absolute distance (mm) between surface points carried by the true
/// and by the estimated head pose: each world point is taken into the head
/// frame by the true pose and back out by the estimate. `None` with no points.
pub fn average_absolute_distance(
    truth: &Pose,
    estimate: &Pose,
    surface_world: &[Point3<f64>],
) -> Option<f64> {
    if surface_world.is_empty() {
        return None;
    }
    let delta = estimate.compose(&truth.inverse());
    let sum: f64 = surface_world
        .iter()
        .map(|p| (delta.apply_point(p) - p).norm())
        .sum();
    Some(sum / surface_world.len() as f64)
}

/// Angle between two slice normals, ignoring their sign (0..π/2): a slice
/// whose normal is flipped is the same slice.
pub fn normal_angle(a: &Plane, b: &Plane) -> f64 {
    a.normal().dot(&b.normal()).abs().clamp(0.0, 1.0).acos()
}

/// Full rotation between two slice frames (read, phase and normal), 0..π.
pub fn obliqueness(a: &Plane, b: &Plane) -> f64 {
    rotation_error(&a.frame.rotation, &b.frame.rotation)
}

/// Distance between slice centres in mm.
pub fn slice_offset(a: &Plane, b: &Plane) -> f64 {
    (a.origin() - b.origin()).norm()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Unit, Vector3};
    use ndarray::Array3;

    #[test]
    fn rotation_error_is_the_angle() {
        let axis = Unit::new_normalize(Vector3::new(1.0, 2.0, -0.5));
        for deg in [0.0f64, 1.0, 45.0, 90.0, 179.0] {
            let r = Rotation3::from_axis_angle(&axis, deg.to_radians());
            let base = Rotation3::from_euler_angles(0.3, 0.2, 0.1);
            let err = rotation_error(&(r * base), &base).to_degrees();
            assert!((err - deg).abs() < 1e-6, "{err} vs {deg}");
        }
    }

    #[test]
    fn rotation_error_is_accurate_at_tiny_angles() {
        let axis = Unit::new_normalize(Vector3::new(-0.3, 1.0, 0.7));
        for (i, deg) in [0.0f64, 1e-9, 1e-6, 1e-3, 179.999].into_iter().enumerate() {
            let base = Rotation3::from_euler_angles(0.3 * i as f64, -1.1, 2.0);
            let r = Rotation3::from_axis_angle(&axis, deg.to_radians()) * base;
            let err = rotation_error(&r, &base).to_degrees();
            // arccos of the trace would read ~1e-6° for the identical pair
            assert!((err - deg).abs() < 1e-9 * deg.max(1.0), "{err} vs {deg}");
        }
    }

    #[test]
    fn aad_of_a_pure_translation_is_its_length() {
        let mut bits = Array3::from_elem((6, 6, 6), false);
        bits.slice_mut(ndarray::s![1..5, 1..5, 1..5]).fill(true);
        let grid = Grid::new([6, 6, 6], nalgebra::Matrix4::identity()).expect("grid");
        let pts = surface_points_world(&Mask::new(bits), &grid);
        let truth = Pose::new(
            Rotation3::from_euler_angles(0.1, 0.2, 0.3),
            Vector3::new(1.0, 2.0, 3.0),
        );
        let est = Pose::new(
            truth.rotation,
            truth.translation + Vector3::new(0.0, 3.0, 4.0),
        );
        let aad = average_absolute_distance(&truth, &est, &pts).expect("points");
        assert!((aad - 5.0).abs() < 1e-9);
        assert!(average_absolute_distance(&truth, &truth, &pts).expect("points") < 1e-12);
        assert_eq!(average_absolute_distance(&truth, &est, &[]), None);
    }

    #[test]
    fn obliqueness_and_offset() {
        let a = Plane::new(Pose::identity());
        let r = Rotation3::from_axis_angle(&Vector3::x_axis(), 0.3);
        let b = Plane::new(Pose::new(r, Vector3::new(0.0, 0.0, 2.0)));
        assert!((normal_angle(&a, &b) - 0.3).abs() < 1e-12);
        assert!((obliqueness(&a, &b) - 0.3).abs() < 1e-12);
        assert!((slice_offset(&a, &b) - 2.0).abs() < 1e-12);
        let flipped = Plane::new(Pose::new(
            Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
            Vector3::zeros(),
        ));
        assert!(normal_angle(&a, &flipped) < 1e-7);
    }
}

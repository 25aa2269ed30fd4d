//! The E(3)-Pose annotation rule: a head frame from brain and eye labels.
//!
//! - e_x (L→R): from the left-eye centre of mass to the right-eye centre of mass;
//! - e_y (P→A): from the brain centre of mass to the eyes' midpoint, made
//!   orthogonal to e_x, then rotated 25° about e_x towards superior
//!   (right-handed: the eyes sit below the brain centre);
//! - e_z (I→S) = e_x × e_y; the origin is the brain centre of mass.
//!
//! A label map with a single "eyes" class does not say which eye is the left
//! one, and swapping them yields another valid-looking frame (e_y tilted by
//! 50°, e_z pointing posterior-inferior). [`annotate_labels`] resolves this
//! with the brain's shape: e_y must run along the brain's long (antero-
//! posterior) principal axis rather than e_z. [`annotate_labels_with_hint`]
//! takes the side from a known left→right direction instead.

use e3pose_core::{Grid, Mask, Pose};
use nalgebra::{Matrix3, Point3, Rotation3, SymmetricEigen, Vector3};
use ndarray::Array3;
use thiserror::Error;

use crate::phantom::{EYE_DEPRESSION_DEG, LABEL_BRAIN, LABEL_EYES};

#[derive(Debug, Error, Clone, PartialEq)]
pub enum AnnotationError {
    #[error("label map has no brain voxels")]
    NoBrain,
    #[error("expected two separate eyes, found {0} eye component(s)")]
    Eyes(usize),
    #[error("label map shape {labels:?} does not match the grid {grid:?}")]
    Shape {
        labels: [usize; 3],
        grid: [usize; 3],
    },
    #[error("landmarks are degenerate: {0}")]
    Degenerate(&'static str),
}

/// A head frame measured from labels, with the landmarks it came from (world).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeadAnnotation {
    pub pose: Pose,
    pub brain_com: Point3<f64>,
    pub left_eye: Point3<f64>,
    pub right_eye: Point3<f64>,
}

/// The rule itself, from three points in any common frame.
pub fn head_frame_from_landmarks(
    brain_com: &Point3<f64>,
    left_eye: &Point3<f64>,
    right_eye: &Point3<f64>,
) -> Result<Pose, AnnotationError> {
    let lr = right_eye - left_eye;
    let ex = lr
        .try_normalize(1e-9)
        .ok_or(AnnotationError::Degenerate("eyes coincide"))?;
    let mid = Point3::from((left_eye.coords + right_eye.coords) / 2.0);
    let v = mid - brain_com;
    let u = (v - ex * v.dot(&ex))
        .try_normalize(1e-9)
        .ok_or(AnnotationError::Degenerate(
            "eye midpoint lies on the left-right line through the brain centre",
        ))?;
    let (s, c) = EYE_DEPRESSION_DEG.to_radians().sin_cos();
    let ey = u * c + ex.cross(&u) * s;
    let ez = ex.cross(&ey);
    let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[ex, ey, ez]));
    Ok(Pose::new(r, brain_com.coords))
}

fn world_points(mask: &Mask, grid: &Grid) -> Vec<Point3<f64>> {
    mask.bits()
        .indexed_iter()
        .filter(|(_, b)| **b)
        .map(|((i, j, k), _)| grid.voxel_to_world(Point3::new(i as f64, j as f64, k as f64)))
        .collect()
}

struct Landmarks {
    brain: Point3<f64>,
    eyes: [Point3<f64>; 2],
    major_axis: Vector3<f64>,
}

fn landmarks(labels: &Array3<u8>, grid: &Grid) -> Result<Landmarks, AnnotationError> {
    let d = labels.dim();
    if [d.0, d.1, d.2] != grid.dims() {
        return Err(AnnotationError::Shape {
            labels: [d.0, d.1, d.2],
            grid: grid.dims(),
        });
    }
    let brain = Mask::from_labels(labels, LABEL_BRAIN);
    let pts = world_points(&brain, grid);
    if pts.is_empty() {
        return Err(AnnotationError::NoBrain);
    }
    let n = pts.len() as f64;
    let com = Point3::from(pts.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / n);
    let mut cov = Matrix3::zeros();
    for p in &pts {
        let v = p - com;
        cov += v * v.transpose();
    }
    let eig = SymmetricEigen::new(cov / n);
    let imax = eig.eigenvalues.imax();
    let major_axis = eig.eigenvectors.column(imax).into_owned();

    let eyes = Mask::from_labels(labels, LABEL_EYES);
    let first = eyes.largest_component();
    if first.is_empty() {
        return Err(AnnotationError::Eyes(0));
    }
    let rest = Mask::new(
        ndarray::Zip::from(eyes.bits())
            .and(first.bits())
            .map_collect(|&a, &b| a && !b),
    );
    let second = rest.largest_component();
    if second.is_empty() {
        return Err(AnnotationError::Eyes(1));
    }
    let c1 = first
        .centre_of_mass_world(grid)
        .ok_or(AnnotationError::Eyes(0))?;
    let c2 = second
        .centre_of_mass_world(grid)
        .ok_or(AnnotationError::Eyes(1))?;
    Ok(Landmarks {
        brain: com,
        eyes: [c1, c2],
        major_axis,
    })
}

fn annotation(l: &Landmarks, left: usize) -> Result<HeadAnnotation, AnnotationError> {
    let (le, re) = (l.eyes[left], l.eyes[1 - left]);
    Ok(HeadAnnotation {
        pose: head_frame_from_landmarks(&l.brain, &le, &re)?,
        brain_com: l.brain,
        left_eye: le,
        right_eye: re,
    })
}

/// Annotates a label map (0 background, 1 brain, 2 eyes) on `grid`; the
/// eyes are the two largest 6-connected components of label 2 and their
/// sides are chosen from the brain's shape (see the module docs).
pub fn annotate_labels(
    labels: &Array3<u8>,
    grid: &Grid,
) -> Result<HeadAnnotation, AnnotationError> {
    let l = landmarks(labels, grid)?;
    let score = |a: &HeadAnnotation| {
        let m = a.pose.rotation.matrix();
        m.column(1).dot(&l.major_axis).abs() - m.column(2).dot(&l.major_axis).abs()
    };
    let a0 = annotation(&l, 0)?;
    let a1 = annotation(&l, 1)?;
    Ok(if score(&a0) >= score(&a1) { a0 } else { a1 })
}

/// As [`annotate_labels`], with the left eye being the one further towards
/// −`left_to_right` (only the sign of the projection is used).
pub fn annotate_labels_with_hint(
    labels: &Array3<u8>,
    grid: &Grid,
    left_to_right: &Vector3<f64>,
) -> Result<HeadAnnotation, AnnotationError> {
    let l = landmarks(labels, grid)?;
    let left = if (l.eyes[1] - l.eyes[0]).dot(left_to_right) >= 0.0 {
        0
    } else {
        1
    };
    annotation(&l, left)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rule_on_exact_landmarks() {
        // Head frame = world frame: eyes 25° below e_y, symmetric about x = 0.
        let a = 25f64.to_radians();
        let mid = Point3::new(0.0, 40.0 * a.cos(), -40.0 * a.sin());
        let l = mid - Vector3::new(15.0, 0.0, 0.0);
        let r = mid + Vector3::new(15.0, 0.0, 0.0);
        let p = head_frame_from_landmarks(&Point3::origin(), &l, &r).expect("well posed");
        assert!(p.rotation.angle() < 1e-12);
        // Swapping the eyes gives the mirrored frame, 180° about the rotated axis.
        let q = head_frame_from_landmarks(&Point3::origin(), &r, &l).expect("well posed");
        assert!(
            (e3pose_core::metrics::rotation_error(&p.rotation, &q.rotation).to_degrees() - 180.0)
                .abs()
                < 1e-6
        );
        assert!(head_frame_from_landmarks(&Point3::origin(), &l, &l).is_err());
        let on_line = Point3::new(-15.0, 0.0, 0.0);
        assert!(
            head_frame_from_landmarks(&Point3::origin(), &on_line, &Point3::new(15.0, 0.0, 0.0))
                .is_err()
        );
    }
}

//! The landmark baseline, in the spirit of Fetal-Align: the head frame from
//! the brain's centre of mass and the two eye centroids, with exactly the
//! ground truth's definition (`e3pose_client_sim::head_frame_from_landmarks`:
//! e_x left→right eye, e_y brain centre → eye midpoint made orthogonal and
//! turned 25° about e_x towards superior, e_z = e_x × e_y).
//!
//! Three steps, from a brain mask and an eye mask on any grid:
//! 1. the brain's centre of mass and second moments (world mm);
//! 2. the eye voxels (those within [`MAX_EYE_DISTANCE_MM`] of the brain
//!    centre) split into two clusters by 2-means, seeded at the two ends of
//!    the eye voxels' principal axis: this separates two touching eyes (one
//!    connected blob at low resolution) as well as two separate ones;
//! 3. which cluster is the *left* eye. Nothing in the three points says it:
//!    swapping the eyes turns the frame by 180° about the brain → eye-midpoint
//!    axis, and both frames put the eyes 25° below e_y. The cue used is the
//!    brain's shape: a fetal brain is longer antero-posteriorly (OFD) than it
//!    is high (in the simulator the cerebrum's height is 0.8 OFD; in real
//!    fetuses the cephalic height is also below the OFD). In the right
//!    frame e_y runs along that long axis and e_z across it; the swap takes
//!    e_y 50° away from it and e_z to within 40° of it. So the assignment
//!    with the larger `e_yᵀ C e_y − e_zᵀ C e_z` (C the brain's covariance)
//!    wins. For a brain with principal variances a² (L–R), b² (A–P), c² (I–S)
//!    the right frame scores b² − c² and the swapped one cos 100°·(b² − c²),
//!    so the cue holds whenever the brain is longer than it is high; the
//!    margin (`lr_margin`, mm²) says how clearly it held.
//!
//! The ground truth is never consulted.

use e3pose_client_sim::{AnnotationError, head_frame_from_landmarks};
use e3pose_core::nalgebra::{Matrix3, Point3, Vector3};
use e3pose_core::{Grid, Mask, Pose};
use thiserror::Error;

/// Eye voxels further than this from the brain centre are not eyes (the
/// eyes of a term fetus sit about 40–50 mm from it).
pub const MAX_EYE_DISTANCE_MM: f64 = 90.0;

/// Iterations of the 2-means split (it converges in a few).
const KMEANS_ITERATIONS: usize = 25;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum LandmarkError {
    #[error("no brain voxels")]
    NoBrain,
    #[error("{0} eye voxel(s) near the brain; two eyes need at least two")]
    TooFewEyeVoxels(usize),
    #[error("the eye voxels do not split into two clusters")]
    OneEyeCluster,
    #[error("mask shape {mask:?} does not match the grid {grid:?}")]
    Shape { mask: [usize; 3], grid: [usize; 3] },
    #[error("landmarks are degenerate: {0}")]
    Degenerate(#[from] AnnotationError),
}

/// The landmark estimate and what it was built from (world mm).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LandmarkFrame {
    pub pose: Pose,
    pub brain_com: Point3<f64>,
    pub left_eye: Point3<f64>,
    pub right_eye: Point3<f64>,
    /// Score of the chosen side assignment minus the other's (mm², ≥ 0).
    pub lr_margin: f64,
}

fn world_points(mask: &Mask, grid: &Grid) -> Result<Vec<Point3<f64>>, LandmarkError> {
    if mask.dims() != grid.dims() {
        return Err(LandmarkError::Shape {
            mask: mask.dims(),
            grid: grid.dims(),
        });
    }
    Ok(mask
        .bits()
        .indexed_iter()
        .filter(|(_, b)| **b)
        .map(|((i, j, k), _)| grid.voxel_to_world(Point3::new(i as f64, j as f64, k as f64)))
        .collect())
}

fn mean_and_covariance(pts: &[Point3<f64>]) -> Option<(Point3<f64>, Matrix3<f64>)> {
    if pts.is_empty() {
        return None;
    }
    let n = pts.len() as f64;
    let mean = Point3::from(pts.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / n);
    let cov = pts.iter().fold(Matrix3::zeros(), |s, p| {
        let v = p - mean;
        s + v * v.transpose()
    }) / n;
    Some((mean, cov))
}

/// Splits points into two clusters (2-means, seeded at the extremes along
/// the principal axis) and returns their centroids.
pub fn split_two_clusters(pts: &[Point3<f64>]) -> Result<[Point3<f64>; 2], LandmarkError> {
    if pts.len() < 2 {
        return Err(LandmarkError::TooFewEyeVoxels(pts.len()));
    }
    let (mean, cov) = mean_and_covariance(pts).ok_or(LandmarkError::TooFewEyeVoxels(0))?;
    let eig = e3pose_core::nalgebra::SymmetricEigen::new(cov);
    let axis: Vector3<f64> = eig.eigenvectors.column(eig.eigenvalues.imax()).into_owned();
    let proj = |p: &Point3<f64>| (p - mean).dot(&axis);
    let lo = pts.iter().min_by(|a, b| proj(a).total_cmp(&proj(b)));
    let hi = pts.iter().max_by(|a, b| proj(a).total_cmp(&proj(b)));
    let (Some(lo), Some(hi)) = (lo, hi) else {
        return Err(LandmarkError::TooFewEyeVoxels(pts.len()));
    };
    let mut c = [*lo, *hi];
    if (c[1] - c[0]).norm() < 1e-9 {
        return Err(LandmarkError::OneEyeCluster);
    }
    for _ in 0..KMEANS_ITERATIONS {
        let mut sum = [Vector3::zeros(); 2];
        let mut n = [0usize; 2];
        for p in pts {
            let k = usize::from((p - c[1]).norm_squared() < (p - c[0]).norm_squared());
            sum[k] += p.coords;
            n[k] += 1;
        }
        if n[0] == 0 || n[1] == 0 {
            return Err(LandmarkError::OneEyeCluster);
        }
        let next = [
            Point3::from(sum[0] / n[0] as f64),
            Point3::from(sum[1] / n[1] as f64),
        ];
        let moved = (next[0] - c[0]).norm() + (next[1] - c[1]).norm();
        c = next;
        if moved < 1e-9 {
            break;
        }
    }
    Ok(c)
}

/// The side cue of the module docs: e_yᵀ C e_y − e_zᵀ C e_z for a frame.
fn shape_score(pose: &Pose, cov: &Matrix3<f64>) -> f64 {
    let m = pose.rotation.matrix();
    let ey: Vector3<f64> = m.column(1).into_owned();
    let ez: Vector3<f64> = m.column(2).into_owned();
    (ey.transpose() * cov * ey)[0] - (ez.transpose() * cov * ez)[0]
}

/// The frame from a brain centre, its covariance and two eye centroids in
/// either order, the side chosen by the brain-shape cue.
pub fn frame_from_landmarks(
    brain_com: &Point3<f64>,
    brain_cov: &Matrix3<f64>,
    eyes: [Point3<f64>; 2],
) -> Result<LandmarkFrame, LandmarkError> {
    let a = head_frame_from_landmarks(brain_com, &eyes[0], &eyes[1])?;
    let b = head_frame_from_landmarks(brain_com, &eyes[1], &eyes[0])?;
    let (sa, sb) = (shape_score(&a, brain_cov), shape_score(&b, brain_cov));
    let (pose, left, right) = if sa >= sb {
        (a, eyes[0], eyes[1])
    } else {
        (b, eyes[1], eyes[0])
    };
    Ok(LandmarkFrame {
        pose,
        brain_com: *brain_com,
        left_eye: left,
        right_eye: right,
        lr_margin: (sa - sb).abs(),
    })
}

/// The whole baseline on a brain mask and an eye mask on `grid`.
pub fn landmark_pose(
    brain: &Mask,
    eyes: &Mask,
    grid: &Grid,
) -> Result<LandmarkFrame, LandmarkError> {
    landmark_pose_on_grids(brain, grid, eyes, grid)
}

/// The baseline with the brain and the eyes segmented on different grids
/// (the eyes by a finer second stage, [`e3pose_engine::eye_stage`]).
pub fn landmark_pose_on_grids(
    brain: &Mask,
    brain_grid: &Grid,
    eyes: &Mask,
    eye_grid: &Grid,
) -> Result<LandmarkFrame, LandmarkError> {
    let brain_pts = world_points(brain, brain_grid)?;
    let (com, cov) = mean_and_covariance(&brain_pts).ok_or(LandmarkError::NoBrain)?;
    let eye_pts: Vec<Point3<f64>> = world_points(eyes, eye_grid)?
        .into_iter()
        .filter(|p| (p - com).norm() <= MAX_EYE_DISTANCE_MM)
        .collect();
    let centroids = split_two_clusters(&eye_pts)?;
    frame_from_landmarks(&com, &cov, centroids)
}

#[cfg(test)]
mod tests {
    use super::*;
    use e3pose_client_sim::phantom::EYE_DEPRESSION_DEG;
    use e3pose_core::metrics::rotation_error;
    use e3pose_core::nalgebra::{Rotation3, Unit};
    use ndarray::Array3;

    /// An ellipsoidal brain (semi-axes L–R 30, A–P 40, I–S 32 mm) and two
    /// spherical eyes at the rule's place, in a head at `pose`, voxelised on a
    /// 2 mm grid.
    fn head_masks(pose: &Pose) -> (Mask, Mask, Grid) {
        let grid = Grid::centred(
            [80, 80, 80],
            &Matrix3::identity(),
            [2.0; 3],
            Point3::from(pose.translation),
        )
        .expect("grid");
        let a = EYE_DEPRESSION_DEG.to_radians();
        let mid = Vector3::new(0.0, 45.0 * a.cos(), -45.0 * a.sin());
        let eyes_head = [
            mid - Vector3::new(16.0, 0.0, 0.0),
            mid + Vector3::new(16.0, 0.0, 0.0),
        ];
        let inv = pose.inverse();
        let mut brain = Array3::from_elem((80, 80, 80), false);
        let mut eyes = brain.clone();
        for ((i, j, k), b) in brain.indexed_iter_mut() {
            let w = grid.voxel_to_world(Point3::new(i as f64, j as f64, k as f64));
            let h = inv.apply_point(&w).coords;
            let e = (h.x / 30.0).powi(2) + (h.y / 40.0).powi(2) + (h.z / 32.0).powi(2);
            *b = e <= 1.0;
            eyes[[i, j, k]] = eyes_head.iter().any(|c| (h - c).norm() <= 6.0);
        }
        (Mask::new(brain), Mask::new(eyes), grid)
    }

    #[test]
    fn exact_landmarks_give_the_rule_and_the_side_cue_picks_the_left_eye() {
        // Head frame = world: a brain long along y, eyes 25° below e_y.
        let a = EYE_DEPRESSION_DEG.to_radians();
        let mid = Point3::new(0.0, 40.0 * a.cos(), -40.0 * a.sin());
        let (l, r) = (
            mid - Vector3::new(15.0, 0.0, 0.0),
            mid + Vector3::new(15.0, 0.0, 0.0),
        );
        let cov = Matrix3::from_diagonal(&Vector3::new(
            30.0f64.powi(2),
            40.0f64.powi(2),
            32.0f64.powi(2),
        ));
        for eyes in [[l, r], [r, l]] {
            let f = frame_from_landmarks(&Point3::origin(), &cov, eyes).expect("well posed");
            assert!(
                f.pose.rotation.angle() < 1e-9,
                "angle {}",
                f.pose.rotation.angle()
            );
            assert_eq!(f.left_eye, l);
            assert!(f.lr_margin > 0.0);
        }
        // A brain taller than it is long breaks the cue: the swapped frame wins.
        let tall = Matrix3::from_diagonal(&Vector3::new(900.0, 900.0, 1600.0));
        let f = frame_from_landmarks(&Point3::origin(), &tall, [l, r]).expect("well posed");
        assert!((f.pose.rotation.angle().to_degrees() - 180.0).abs() < 1e-6);
        assert_eq!(f.left_eye, r);
    }

    #[test]
    fn masks_of_a_rotated_head_recover_its_rotation_and_side_under_a_mirror() {
        let poses = [
            Pose::new(Rotation3::identity(), Vector3::new(1.0, 2.0, 3.0)),
            Pose::new(
                Rotation3::from_axis_angle(&Unit::new_normalize(Vector3::new(1.0, -2.0, 0.5)), 2.3),
                Vector3::new(-10.0, 5.0, 40.0),
            ),
            Pose::new(
                Rotation3::from_axis_angle(&Vector3::y_axis(), std::f64::consts::PI),
                Vector3::zeros(),
            ),
        ];
        for pose in poses {
            let (brain, eyes, grid) = head_masks(&pose);
            let f = landmark_pose(&brain, &eyes, &grid).expect("two eyes");
            let err = rotation_error(&f.pose.rotation, &pose.rotation).to_degrees();
            assert!(err < 2.0, "error {err}°");
            assert!((f.brain_com.coords - pose.translation).norm() < 0.5);
            // Mirror the head through its mid-sagittal plane: the (symmetric)
            // brain is unchanged, the eyes trade places; the side cue must
            // still give the same frame.
            let mirror = pose.rotation.matrix()
                * Matrix3::from_diagonal(&Vector3::new(-1.0, 1.0, 1.0))
                * pose.rotation.matrix().transpose();
            let c = Point3::from(pose.translation);
            let mirrored_eyes = [f.left_eye, f.right_eye].map(|p| c + mirror * (p - c));
            let (_, cov) =
                mean_and_covariance(&world_points(&brain, &grid).expect("shape")).expect("brain");
            let g = frame_from_landmarks(&f.brain_com, &cov, mirrored_eyes).expect("well posed");
            let err = rotation_error(&g.pose.rotation, &pose.rotation).to_degrees();
            assert!(err < 2.0, "mirrored: error {err}°");
        }
    }

    #[test]
    fn two_means_splits_touching_and_separate_eyes_and_refuses_one_point() {
        let blob = |c: Vector3<f64>| {
            (-2..=2).flat_map(move |i| {
                (-2..=2).map(move |j| Point3::from(c + Vector3::new(i as f64, j as f64, 0.0)))
            })
        };
        let pts: Vec<_> = blob(Vector3::new(-7.0, 0.0, 0.0))
            .chain(blob(Vector3::new(7.0, 0.0, 0.0)))
            .collect();
        let mut c = split_two_clusters(&pts).expect("two");
        c.sort_by(|a, b| a.x.total_cmp(&b.x));
        assert!((c[0].x + 7.0).abs() < 1e-9 && (c[1].x - 7.0).abs() < 1e-9);
        // one elongated blob (eyes merged at low resolution) splits in halves
        let bar: Vec<_> = (0..20).map(|i| Point3::new(i as f64, 0.0, 0.0)).collect();
        let mut c = split_two_clusters(&bar).expect("two");
        c.sort_by(|a, b| a.x.total_cmp(&b.x));
        assert!((c[0].x - 4.5).abs() < 1e-9 && (c[1].x - 14.5).abs() < 1e-9);
        assert_eq!(
            split_two_clusters(&[Point3::origin()]),
            Err(LandmarkError::TooFewEyeVoxels(1))
        );
        assert_eq!(
            split_two_clusters(&[Point3::origin(), Point3::origin()]),
            Err(LandmarkError::OneEyeCluster)
        );
    }

    #[test]
    fn empty_and_mismatched_masks_are_errors() {
        let grid = Grid::centred([4, 4, 4], &Matrix3::identity(), [1.0; 3], Point3::origin())
            .expect("grid");
        let none = Mask::new(Array3::from_elem((4, 4, 4), false));
        assert_eq!(
            landmark_pose(&none, &none, &grid),
            Err(LandmarkError::NoBrain)
        );
        let small = Mask::new(Array3::from_elem((2, 2, 2), true));
        assert!(matches!(
            landmark_pose(&small, &none, &grid),
            Err(LandmarkError::Shape { .. })
        ));
        let mut b = Array3::from_elem((4, 4, 4), false);
        b[[1, 1, 1]] = true;
        assert_eq!(
            landmark_pose(&Mask::new(b), &none, &grid),
            Err(LandmarkError::TooFewEyeVoxels(0))
        );
    }
}

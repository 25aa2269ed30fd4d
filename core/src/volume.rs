//! Volumes: voxel data plus the voxel→world (LPS, mm) affine, and sampling grids.

use nalgebra::{Matrix3, Matrix4, Point3, Vector3};
use ndarray::Array3;
use thiserror::Error;

/// Why a volume or grid could not be built.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum VolumeError {
    #[error("volume has a zero dimension: {0:?}")]
    ZeroDim([usize; 3]),
    #[error("affine has a non-finite entry")]
    NonFiniteAffine,
    #[error("affine bottom row must be [0, 0, 0, 1], got {0:?}")]
    NotAffine([f64; 4]),
    #[error("affine is singular or nearly so (|det| = {0:e}); voxel axes must span 3D")]
    SingularAffine(f64),
    #[error("voxel data holds a non-finite value at voxel {0:?}")]
    NonFiniteVoxel([usize; 3]),
    #[error("data has {got} voxels but the grid needs {expected}")]
    SizeMismatch { expected: usize, got: usize },
}

/// A sampling grid: dimensions and the voxel→world affine (LPS mm), without data.
#[derive(Debug, Clone, PartialEq)]
pub struct Grid {
    dims: [usize; 3],
    affine: Matrix4<f64>,
    inverse: Matrix4<f64>,
}

/// The smallest |det| of the linear part accepted: 1e-6 mm³ per voxel.
const MIN_VOXEL_VOLUME: f64 = 1e-6;

impl Grid {
    pub fn new(dims: [usize; 3], affine: Matrix4<f64>) -> Result<Self, VolumeError> {
        if dims.contains(&0) {
            return Err(VolumeError::ZeroDim(dims));
        }
        if affine.iter().any(|v| !v.is_finite()) {
            return Err(VolumeError::NonFiniteAffine);
        }
        let bottom = [
            affine[(3, 0)],
            affine[(3, 1)],
            affine[(3, 2)],
            affine[(3, 3)],
        ];
        if bottom != [0.0, 0.0, 0.0, 1.0] {
            return Err(VolumeError::NotAffine(bottom));
        }
        let det = affine.fixed_view::<3, 3>(0, 0).determinant();
        if det.abs() < MIN_VOXEL_VOLUME {
            return Err(VolumeError::SingularAffine(det));
        }
        let inverse = affine
            .try_inverse()
            .ok_or(VolumeError::SingularAffine(det))?;
        Ok(Self {
            dims,
            affine,
            inverse,
        })
    }

    /// An axis-aligned grid (LPS axes) with the given isotropic spacing whose
    /// voxel centres are centred on `centre`.
    pub fn centred(
        dims: [usize; 3],
        direction: &Matrix3<f64>,
        spacing: [f64; 3],
        centre: Point3<f64>,
    ) -> Result<Self, VolumeError> {
        let mut linear = *direction;
        for (c, s) in spacing.iter().enumerate() {
            linear.set_column(c, &(direction.column(c) * *s));
        }
        let half = Vector3::new(
            (dims[0] as f64 - 1.0) / 2.0,
            (dims[1] as f64 - 1.0) / 2.0,
            (dims[2] as f64 - 1.0) / 2.0,
        );
        let origin = centre.coords - linear * half;
        let mut affine = Matrix4::identity();
        affine.fixed_view_mut::<3, 3>(0, 0).copy_from(&linear);
        affine.fixed_view_mut::<3, 1>(0, 3).copy_from(&origin);
        Self::new(dims, affine)
    }

    pub fn dims(&self) -> [usize; 3] {
        self.dims
    }

    pub fn len(&self) -> usize {
        self.dims.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Voxel→world (LPS mm).
    pub fn affine(&self) -> &Matrix4<f64> {
        &self.affine
    }

    /// World (LPS mm)→voxel.
    pub fn inverse_affine(&self) -> &Matrix4<f64> {
        &self.inverse
    }

    /// Length in mm of each voxel axis (the column norms of the linear part).
    pub fn spacing(&self) -> [f64; 3] {
        let l = self.affine.fixed_view::<3, 3>(0, 0);
        [l.column(0).norm(), l.column(1).norm(), l.column(2).norm()]
    }

    /// Unit direction of each voxel axis in world coordinates, as columns.
    pub fn direction(&self) -> Matrix3<f64> {
        let l: Matrix3<f64> = self.affine.fixed_view::<3, 3>(0, 0).into();
        let s = self.spacing();
        let mut d = l;
        for (c, len) in s.iter().enumerate() {
            d.set_column(c, &(l.column(c) / *len));
        }
        d
    }

    pub fn voxel_to_world(&self, ijk: Point3<f64>) -> Point3<f64> {
        self.affine.transform_point(&ijk)
    }

    pub fn world_to_voxel(&self, world: Point3<f64>) -> Point3<f64> {
        self.inverse.transform_point(&world)
    }

    /// ‖DᵀD − I‖ of the direction cosines: 0 for orthogonal voxel axes, larger with shear.
    pub fn axis_skew(&self) -> f64 {
        let d = self.direction();
        (d.transpose() * d - Matrix3::identity()).norm()
    }

    /// World position of the grid's central point ((dims − 1)/2 in voxels).
    pub fn centre(&self) -> Point3<f64> {
        self.voxel_to_world(Point3::new(
            (self.dims[0] as f64 - 1.0) / 2.0,
            (self.dims[1] as f64 - 1.0) / 2.0,
            (self.dims[2] as f64 - 1.0) / 2.0,
        ))
    }

    /// Field of view in mm along each voxel axis (dims × spacing).
    pub fn extent(&self) -> [f64; 3] {
        let s = self.spacing();
        [
            self.dims[0] as f64 * s[0],
            self.dims[1] as f64 * s[1],
            self.dims[2] as f64 * s[2],
        ]
    }
}

/// Voxel intensities on a grid.
#[derive(Debug, Clone, PartialEq)]
pub struct Volume {
    data: Array3<f32>,
    grid: Grid,
}

impl Volume {
    /// Builds a volume, rejecting non-finite voxels and degenerate affines.
    pub fn new(data: Array3<f32>, affine: Matrix4<f64>) -> Result<Self, VolumeError> {
        let d = data.dim();
        let grid = Grid::new([d.0, d.1, d.2], affine)?;
        if let Some((idx, _)) = data.indexed_iter().find(|(_, v)| !v.is_finite()) {
            return Err(VolumeError::NonFiniteVoxel([idx.0, idx.1, idx.2]));
        }
        let data = if data.is_standard_layout() {
            data
        } else {
            data.as_standard_layout().to_owned()
        };
        Ok(Self { data, grid })
    }

    /// Builds a volume on an existing grid from voxels in `[i, j, k]`, k fastest.
    pub fn from_grid(grid: Grid, voxels: Vec<f32>) -> Result<Self, VolumeError> {
        let d = grid.dims();
        if voxels.len() != grid.len() {
            return Err(VolumeError::SizeMismatch {
                expected: grid.len(),
                got: voxels.len(),
            });
        }
        let data = Array3::from_shape_vec((d[0], d[1], d[2]), voxels).map_err(|_| {
            VolumeError::SizeMismatch {
                expected: grid.len(),
                got: 0,
            }
        })?;
        Self::new(data, *grid.affine())
    }

    /// A volume of zeros on `grid`.
    pub fn zeros(grid: Grid) -> Self {
        let d = grid.dims();
        Self {
            data: Array3::zeros((d[0], d[1], d[2])),
            grid,
        }
    }

    pub fn data(&self) -> &Array3<f32> {
        &self.data
    }

    /// Mutable voxels. Callers must keep them finite; every constructor checks this.
    pub fn data_mut(&mut self) -> &mut Array3<f32> {
        &mut self.data
    }

    pub fn into_data(self) -> Array3<f32> {
        self.data
    }

    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    pub fn dims(&self) -> [usize; 3] {
        self.grid.dims()
    }

    pub fn affine(&self) -> &Matrix4<f64> {
        self.grid.affine()
    }

    pub fn spacing(&self) -> [f64; 3] {
        self.grid.spacing()
    }

    pub fn direction(&self) -> Matrix3<f64> {
        self.grid.direction()
    }

    pub fn voxel_to_world(&self, ijk: Point3<f64>) -> Point3<f64> {
        self.grid.voxel_to_world(ijk)
    }

    pub fn world_to_voxel(&self, world: Point3<f64>) -> Point3<f64> {
        self.grid.world_to_voxel(world)
    }

    /// Minimum and maximum voxel value.
    pub fn min_max(&self) -> (f32, f32) {
        self.data
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
                (lo.min(v), hi.max(v))
            })
    }

    /// Linearly maps intensities to [0, 1]. A constant volume becomes all zeros.
    pub fn rescale_unit(&mut self) {
        let (lo, hi) = self.min_max();
        let range = hi - lo;
        if range > 0.0 && range.is_finite() {
            let inv = 1.0 / range;
            self.data.mapv_inplace(|v| ((v - lo) * inv).clamp(0.0, 1.0));
        } else {
            self.data.fill(0.0);
        }
    }

    /// Replaces the voxel data, keeping the grid. Shape must match.
    pub fn with_data(&self, data: Array3<f32>) -> Result<Self, VolumeError> {
        Self::new(data, *self.affine())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_degenerate_affines() {
        let data = Array3::<f32>::zeros((2, 2, 2));
        let mut a = Matrix4::identity();
        a[(0, 0)] = 0.0;
        assert!(matches!(
            Volume::new(data.clone(), a),
            Err(VolumeError::SingularAffine(_))
        ));
        let mut a = Matrix4::identity();
        a[(1, 2)] = f64::NAN;
        assert_eq!(
            Volume::new(data.clone(), a),
            Err(VolumeError::NonFiniteAffine)
        );
        let mut a = Matrix4::identity();
        a[(3, 0)] = 1.0;
        assert!(matches!(
            Volume::new(data.clone(), a),
            Err(VolumeError::NotAffine(_))
        ));
        assert!(matches!(
            Volume::new(Array3::zeros((0, 2, 2)), Matrix4::identity()),
            Err(VolumeError::ZeroDim(_))
        ));
        let mut bad = data;
        bad[[1, 0, 1]] = f32::INFINITY;
        assert_eq!(
            Volume::new(bad, Matrix4::identity()),
            Err(VolumeError::NonFiniteVoxel([1, 0, 1]))
        );
    }

    #[test]
    fn spacing_direction_and_world_maps() {
        let dir = nalgebra::Rotation3::from_euler_angles(0.3, -0.2, 1.1).into_inner();
        let g = Grid::centred(
            [10, 12, 8],
            &dir,
            [2.0, 3.0, 4.0],
            Point3::new(5.0, -7.0, 9.0),
        )
        .expect("valid grid");
        let s = g.spacing();
        assert!((s[0] - 2.0).abs() < 1e-12 && (s[1] - 3.0).abs() < 1e-12);
        assert!((g.direction() - dir).norm() < 1e-12);
        assert!((g.centre() - Point3::new(5.0, -7.0, 9.0)).norm() < 1e-12);
        let p = Point3::new(1.5, 2.25, -3.0);
        assert!((g.voxel_to_world(g.world_to_voxel(p)) - p).norm() < 1e-12);
        assert_eq!(g.extent(), [20.0, 36.0, 32.0]);
    }

    #[test]
    fn rescale_handles_constant_volume() {
        let mut v = Volume::new(Array3::from_elem((3, 3, 3), 7.0), Matrix4::identity())
            .expect("valid volume");
        v.rescale_unit();
        assert!(v.data().iter().all(|&x| x == 0.0));
        let mut w = Volume::new(
            Array3::from_shape_fn((3, 3, 3), |(i, j, k)| (i + j + k) as f32 - 2.0),
            Matrix4::identity(),
        )
        .expect("valid volume");
        w.rescale_unit();
        assert_eq!(w.min_max(), (0.0, 1.0));
    }
}

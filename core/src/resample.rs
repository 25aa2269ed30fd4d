//! Resampling, cropping and padding of volumes, with affines kept exact.

use nalgebra::{Matrix4, Point3, Vector3};
use ndarray::Array3;
use rayon::prelude::*;

use crate::volume::{Grid, Volume, VolumeError};

/// Sample positions this close to a voxel centre snap onto it, so that
/// resampling onto a permuted or shifted copy of a grid reproduces voxels exactly.
const SNAP: f64 = 1e-7;

/// How far (in voxels) outside the hull of the voxel centres a sample may lie
/// and still take the edge value. NIfTI stores its affine in float32, so a
/// 6 mm voxel's spacing reads back as 5.9999998 mm: stepping an exact 6 mm
/// grid across it lands the outermost slices a few 1e-7 voxel outside, and
/// without this slack whole edge slices of a navigator read as `fill`.
pub const EDGE_TOLERANCE: f64 = 1e-3;

fn snap(x: f64) -> f64 {
    let r = x.round();
    if (x - r).abs() < SNAP { r } else { x }
}

/// `x` moved onto `[0, n - 1]` when it lies within [`EDGE_TOLERANCE`] of it;
/// `None` outside (and for NaN).
fn inside_axis(x: f64, n: usize) -> Option<f64> {
    let hi = (n - 1) as f64;
    if x >= -EDGE_TOLERANCE && x <= hi + EDGE_TOLERANCE {
        Some(snap(x).clamp(0.0, hi))
    } else {
        None
    }
}

/// Trilinear interpolation at continuous voxel coordinates; `fill` outside.
/// A point is inside when it lies within the convex hull of the voxel centres
/// (give or take [`EDGE_TOLERANCE`]).
pub fn trilinear(data: &Array3<f32>, p: [f64; 3], fill: f32) -> f32 {
    let (nx, ny, nz) = data.dim();
    let (Some(x), Some(y), Some(z)) = (
        inside_axis(p[0], nx),
        inside_axis(p[1], ny),
        inside_axis(p[2], nz),
    ) else {
        return fill;
    };
    let (x0, y0, z0) = (x.floor() as usize, y.floor() as usize, z.floor() as usize);
    let (fx, fy, fz) = (
        (x - x0 as f64) as f32,
        (y - y0 as f64) as f32,
        (z - z0 as f64) as f32,
    );
    let x1 = (x0 + 1).min(nx - 1);
    let y1 = (y0 + 1).min(ny - 1);
    let z1 = (z0 + 1).min(nz - 1);
    let lerp = |a: f32, b: f32, t: f32| if t == 0.0 { a } else { a + (b - a) * t };
    let c00 = lerp(data[[x0, y0, z0]], data[[x1, y0, z0]], fx);
    let c10 = lerp(data[[x0, y1, z0]], data[[x1, y1, z0]], fx);
    let c01 = lerp(data[[x0, y0, z1]], data[[x1, y0, z1]], fx);
    let c11 = lerp(data[[x0, y1, z1]], data[[x1, y1, z1]], fx);
    let c0 = lerp(c00, c10, fy);
    let c1 = lerp(c01, c11, fy);
    lerp(c0, c1, fz)
}

impl Volume {
    /// Trilinear resampling onto `target`; points outside the source get `fill`.
    pub fn resample_to(&self, target: &Grid, fill: f32) -> Volume {
        // Target voxel → source voxel is affine, so step it incrementally.
        let m: Matrix4<f64> = self.grid().inverse_affine() * target.affine();
        let d = target.dims();
        let col = |c: usize| Vector3::new(m[(0, c)], m[(1, c)], m[(2, c)]);
        let (di, dj, dk, o) = (col(0), col(1), col(2), col(3));
        let src = self.data();
        // Planes of the target in parallel: every voxel is computed on its
        // own, so the result does not depend on the thread count.
        let plane = d[1] * d[2];
        let mut out = Array3::<f32>::zeros((d[0], d[1], d[2]));
        out.as_slice_mut()
            .expect("a freshly made array is contiguous")
            .par_chunks_mut(plane.max(1))
            .enumerate()
            .for_each(|(i, dst)| {
                for j in 0..d[1] {
                    let row = o + di * i as f64 + dj * j as f64;
                    for (k, v) in dst[j * d[2]..(j + 1) * d[2]].iter_mut().enumerate() {
                        let p = row + dk * k as f64;
                        *v = trilinear(src, [p.x, p.y, p.z], fill);
                    }
                }
            });
        Volume::from_parts(out, target.clone())
    }

    /// Resamples to isotropic `spacing` mm with the same direction cosines and the
    /// same field-of-view centre; the grid grows to cover the original extent.
    pub fn resample_isotropic(&self, spacing: f64, fill: f32) -> Result<Volume, VolumeError> {
        let ext = self.grid().extent();
        let dims = ext.map(|e| ((e / spacing).round() as usize).max(1));
        let grid = Grid::centred(dims, &self.direction(), [spacing; 3], self.grid().centre())?;
        Ok(self.resample_to(&grid, fill))
    }

    /// Crops or pads (with `fill`) symmetrically about the centre to `dims`.
    /// When the size difference is odd, the extra voxel is cut from (or added at) the end.
    pub fn crop_or_pad(&self, dims: [usize; 3], fill: f32) -> Result<Volume, VolumeError> {
        let old = self.dims();
        let start: [i64; 3] =
            std::array::from_fn(|a| (old[a] as i64 - dims[a] as i64).div_euclid(2));
        self.extract_box(start, dims, fill)
    }

    /// The voxels `start .. start + dims` (which may reach outside, filled with
    /// `fill`) as a new volume whose affine places them where they were.
    pub fn extract_box(
        &self,
        start: [i64; 3],
        dims: [usize; 3],
        fill: f32,
    ) -> Result<Volume, VolumeError> {
        if dims.contains(&0) {
            return Err(VolumeError::ZeroDim(dims));
        }
        let old = self.dims();
        let src = self.data();
        let out = Array3::from_shape_fn((dims[0], dims[1], dims[2]), |(i, j, k)| {
            let s = [
                start[0] + i as i64,
                start[1] + j as i64,
                start[2] + k as i64,
            ];
            if (0..3).all(|a| s[a] >= 0 && (s[a] as usize) < old[a]) {
                src[[s[0] as usize, s[1] as usize, s[2] as usize]]
            } else {
                fill
            }
        });
        let mut affine = *self.affine();
        let shift = self.voxel_to_world(Point3::new(
            start[0] as f64,
            start[1] as f64,
            start[2] as f64,
        ));
        affine[(0, 3)] = shift.x;
        affine[(1, 3)] = shift.y;
        affine[(2, 3)] = shift.z;
        Ok(Volume::from_parts(out, Grid::new(dims, affine)?))
    }

    /// Crops to a box aligned with the volume's own axes, centred on the world
    /// point `centre`, `size_mm` long along each voxel axis. Outside is `fill`.
    pub fn crop_world(
        &self,
        centre: Point3<f64>,
        size_mm: [f64; 3],
        fill: f32,
    ) -> Result<Volume, VolumeError> {
        let c = self.world_to_voxel(centre);
        let s = self.spacing();
        let dims: [usize; 3] =
            std::array::from_fn(|a| ((size_mm[a] / s[a]).round() as usize).max(1));
        let start: [i64; 3] =
            std::array::from_fn(|a| (c[a] - (dims[a] as f64 - 1.0) / 2.0).round() as i64);
        self.extract_box(start, dims, fill)
    }

    pub(crate) fn from_parts(data: Array3<f32>, grid: Grid) -> Volume {
        debug_assert_eq!(
            {
                let d = data.dim();
                [d.0, d.1, d.2]
            },
            grid.dims()
        );
        let mut v = Volume::zeros(grid);
        *v.data_mut() = data;
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, Rotation3};
    use proptest::prelude::*;

    fn test_volume(dims: [usize; 3], seed: u64) -> Volume {
        let mut state = seed.wrapping_mul(6364136223846793005).wrapping_add(1);
        let data = Array3::from_shape_fn((dims[0], dims[1], dims[2]), |_| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 33) as f32) / (1u64 << 31) as f32
        });
        let dir = Rotation3::from_euler_angles(0.4, 0.1, -0.7).into_inner();
        let grid = Grid::centred(dims, &dir, [1.5, 2.0, 2.5], Point3::new(3.0, -4.0, 10.0))
            .expect("valid grid");
        Volume::new(data, *grid.affine()).expect("valid volume")
    }

    /// A signed permutation of voxel axes: target axis a reads source axis perm[a], maybe flipped.
    fn permuted_grid(src: &Grid, perm: [usize; 3], flip: [bool; 3]) -> (Grid, Matrix4<f64>) {
        let d = src.dims();
        let mut p = Matrix4::zeros();
        p[(3, 3)] = 1.0;
        for a in 0..3 {
            let s = perm[a];
            if flip[a] {
                p[(s, a)] = -1.0;
                p[(s, 3)] = (d[s] - 1) as f64;
            } else {
                p[(s, a)] = 1.0;
            }
        }
        let dims = [d[perm[0]], d[perm[1]], d[perm[2]]];
        (Grid::new(dims, src.affine() * p).expect("valid"), p)
    }

    proptest! {
        #[test]
        fn resampling_onto_a_90_degree_permuted_grid_is_exact(
            perm_idx in 0usize..6, flips in proptest::array::uniform3(any::<bool>()), seed in any::<u64>()
        ) {
            const PERMS: [[usize; 3]; 6] = [[0,1,2],[0,2,1],[1,0,2],[1,2,0],[2,0,1],[2,1,0]];
            let perm = PERMS[perm_idx];
            let v = test_volume([5, 6, 7], seed);
            let (grid, p) = permuted_grid(v.grid(), perm, flips);
            let r = v.resample_to(&grid, -1.0);
            let rd = r.dims();
            for i in 0..rd[0] { for j in 0..rd[1] { for k in 0..rd[2] {
                let s = p.transform_point(&Point3::new(i as f64, j as f64, k as f64));
                let src = [s.x as usize, s.y as usize, s.z as usize];
                prop_assert_eq!(r.data()[[i, j, k]], v.data()[src]);
            }}}
            // Same world points: the voxel centres coincide.
            let c = Point3::new(1.0, 2.0, 3.0);
            let w = r.voxel_to_world(c);
            prop_assert!((v.voxel_to_world(p.transform_point(&c)) - w).norm() < 1e-9);
        }
    }

    #[test]
    fn isotropic_resampling_keeps_centre_and_direction() {
        let v = test_volume([8, 6, 4], 3);
        let r = v.resample_isotropic(1.0, 0.0).expect("resample");
        assert_eq!(r.dims(), [12, 12, 10]);
        assert!((r.grid().centre() - v.grid().centre()).norm() < 1e-9);
        assert!((r.direction() - v.direction()).norm() < 1e-12);
        assert_eq!(r.spacing().map(|s| (s * 1e9).round() / 1e9), [1.0; 3]);
    }

    #[test]
    fn trilinear_reproduces_linear_fields() {
        let data = Array3::from_shape_fn((4, 5, 6), |(i, j, k)| (2 * i + 3 * j) as f32 - k as f32);
        let v = trilinear(&data, [1.25, 2.5, 3.75], f32::NAN);
        assert!((v - (2.5 + 7.5 - 3.75)).abs() < 1e-5);
        assert_eq!(trilinear(&data, [3.0, 4.0, 5.0], 0.0), 6.0 + 12.0 - 5.0);
        assert_eq!(trilinear(&data, [3.01, 0.0, 0.0], -9.0), -9.0);
        assert_eq!(trilinear(&data, [-0.01, 0.0, 0.0], -9.0), -9.0);
        assert_eq!(trilinear(&data, [f64::NAN, 0.0, 0.0], -9.0), -9.0);
        // float32-affine slack: a hair outside reads the edge voxel
        assert_eq!(trilinear(&data, [3.0 + 4e-7, 0.0, 5.0], -9.0), 6.0 - 5.0);
        assert_eq!(trilinear(&data, [-4e-7, 4.0, -2e-4], -9.0), 12.0);
    }

    /// A navigator whose stored spacing is 6 mm rounded through float32
    /// (5.9999998 mm), resampled onto an exact 6 mm grid about its centre,
    /// keeps its first and last slices (they were lost to `fill` once).
    #[test]
    fn float32_rounded_spacing_keeps_edge_slices() {
        let spacing = [6.0, 6.0, 6.0 * (1.0 - 3.5e-8)];
        let src = Grid::centred([6, 6, 20], &Matrix3::identity(), spacing, Point3::origin())
            .expect("grid");
        let data = Array3::from_elem((6, 6, 20), 1.0f32);
        let v = Volume::new(data, *src.affine()).expect("volume");
        let target = Grid::centred([8, 8, 32], &Matrix3::identity(), [6.0; 3], Point3::origin())
            .expect("grid");
        let r = v.resample_to(&target, 0.0);
        // target k ↔ source k − 6: slices 6 and 25 are the source's 0 and 19
        assert_eq!(r.data()[[3, 3, 6]], 1.0);
        assert_eq!(r.data()[[3, 3, 25]], 1.0);
        assert_eq!(r.data()[[3, 3, 5]], 0.0);
        assert_eq!(r.data()[[3, 3, 26]], 0.0);
    }

    #[test]
    fn crop_and_pad_keep_world_positions() {
        let v = test_volume([6, 7, 8], 11);
        let c = v.crop_or_pad([4, 9, 8], -1.0).expect("crop");
        assert_eq!(c.dims(), [4, 9, 8]);
        // voxel (0,1,0) of the result is source voxel (1,0,0)
        assert_eq!(c.data()[[0, 1, 0]], v.data()[[1, 0, 0]]);
        assert_eq!(c.data()[[0, 0, 0]], -1.0);
        let w = c.voxel_to_world(Point3::new(0.0, 1.0, 0.0));
        assert!((w - v.voxel_to_world(Point3::new(1.0, 0.0, 0.0))).norm() < 1e-9);
        let back = c.resample_to(v.grid(), -1.0);
        assert_eq!(back.data()[[1, 0, 0]], v.data()[[1, 0, 0]]);
    }

    #[test]
    fn crop_world_centres_the_box() {
        let g = Grid::centred(
            [20, 20, 20],
            &Matrix3::identity(),
            [2.0; 3],
            Point3::origin(),
        )
        .expect("grid");
        let v = Volume::zeros(g);
        let c = v
            .crop_world(Point3::new(4.0, 0.0, -4.0), [10.0, 10.0, 10.0], 0.0)
            .expect("crop");
        assert_eq!(c.dims(), [5, 5, 5]);
        let off = c.grid().centre() - Point3::new(4.0, 0.0, -4.0);
        assert!(
            off.iter().all(|d| d.abs() <= 1.0 + 1e-9),
            "centre off by {off:?}"
        );
    }
}

/// Separable Gaussian smoothing with per-axis σ in voxels (edges clamp).
pub fn gaussian_smooth_voxels(data: &Array3<f32>, sigma_vox: [f64; 3]) -> Array3<f32> {
    let mut out = data.clone();
    for (axis, &sigma) in sigma_vox.iter().enumerate() {
        if sigma < 0.05 {
            continue;
        }
        let radius = (3.0 * sigma).ceil() as i64;
        let taps: Vec<f32> = (-radius..=radius)
            .map(|x| (-(x * x) as f64 / (2.0 * sigma * sigma)).exp() as f32)
            .collect();
        let norm: f32 = taps.iter().sum();
        let taps: Vec<f32> = taps.iter().map(|t| t / norm).collect();
        let src = out.clone();
        let n = src.len_of(ndarray::Axis(axis)) as i64;
        for (mut dst_lane, src_lane) in out
            .lanes_mut(ndarray::Axis(axis))
            .into_iter()
            .zip(src.lanes(ndarray::Axis(axis)))
        {
            for i in 0..n {
                let mut acc = 0.0f32;
                for (t, w) in taps.iter().enumerate() {
                    let j = (i + t as i64 - radius).clamp(0, n - 1);
                    acc += w * src_lane[j as usize];
                }
                dst_lane[i as usize] = acc;
            }
        }
    }
    out
}

impl Volume {
    /// Resamples onto `target` after a Gaussian prefilter wherever the target
    /// is coarser than the source, so downsampling does not alias: along each
    /// source axis σ = √(t² − s²)/2.355 mm takes the resolution from s to t.
    pub fn resample_antialiased(&self, target: &Grid, fill: f32) -> Volume {
        let t = target.spacing().iter().cloned().fold(0.0, f64::max);
        let s = self.spacing();
        let sigma_vox: [f64; 3] =
            std::array::from_fn(|a| ((t * t - s[a] * s[a]).max(0.0)).sqrt() / 2.355 / s[a]);
        if sigma_vox.iter().all(|&x| x < 0.05) {
            return self.resample_to(target, fill);
        }
        let smoothed = Volume::from_parts(
            gaussian_smooth_voxels(self.data(), sigma_vox),
            self.grid().clone(),
        );
        smoothed.resample_to(target, fill)
    }
}

#[cfg(test)]
mod smoothing_tests {
    use super::*;

    #[test]
    fn smoothing_preserves_constants_and_mass() {
        let c = Array3::from_elem((6, 7, 8), 2.5f32);
        let s = gaussian_smooth_voxels(&c, [1.0, 2.0, 0.5]);
        assert!(s.iter().all(|&v| (v - 2.5).abs() < 1e-5));
        let mut d = Array3::<f32>::zeros((21, 21, 21));
        d[[10, 10, 10]] = 1.0;
        let s = gaussian_smooth_voxels(&d, [1.5, 1.5, 1.5]);
        assert!((s.sum() - 1.0).abs() < 1e-4);
        assert!(s[[10, 10, 10]] < 0.1 && s[[10, 10, 10]] > s[[11, 10, 10]]);
    }
}

//! Brain coverage by a set of slices: the one definition the simulation
//! study scores with and the server estimates live.
//!
//! - Slice PSF: a Gaussian along the slice normal with FWHM = the slice
//!   thickness, set to 0 where it is below [`PSF_FLOOR`] of its peak (at
//!   |d| > σ·√(2 ln 1000) ≈ 1.58 × FWHM, 4.7 mm for 3 mm slices), and 0
//!   outside the slice's square in-plane FOV.
//! - Coverage gap: the fraction of brain voxels (a regular grid in the head
//!   frame over the brain's bounding box) where the summed slice PSFs are
//!   exactly 0.
//! - Coverage irregularity: KL(p_C ‖ U) in nats, where p_C(v) = C(v) / Σ C
//!   over brain voxels v, C the summed PSF, and U uniform over the brain
//!   voxels; voxels with C = 0 contribute 0 (0 ln 0 = 0), so gaps raise it by
//!   concentrating the mass; undefined (None) when C is 0 everywhere.

use nalgebra::{Point3, Vector3};
use serde::Serialize;

use crate::Plane;

/// The PSF is cut where it falls below this fraction of its peak.
pub const PSF_FLOOR: f64 = 1e-3;

/// Which voxels of a regular head-frame grid are brain.
#[derive(Debug, Clone, PartialEq)]
pub struct BrainGrid {
    /// Head-frame position (mm) of voxel [0, 0, 0].
    pub origin: [f64; 3],
    /// Voxel spacing (mm), the same along every axis.
    pub spacing_mm: f64,
    pub dims: [usize; 3],
    /// Row-major [i][j][k] (k fastest): inside the brain.
    pub inside: Vec<bool>,
}

impl BrainGrid {
    /// A grid whose voxel v is inside when `inside(position of v)`.
    pub fn from_fn(
        origin: [f64; 3],
        spacing_mm: f64,
        dims: [usize; 3],
        mut inside: impl FnMut(Point3<f64>) -> bool,
    ) -> BrainGrid {
        let mut grid = BrainGrid {
            origin,
            spacing_mm,
            dims,
            inside: Vec::with_capacity(dims[0] * dims[1] * dims[2]),
        };
        for i in 0..dims[0] {
            for j in 0..dims[1] {
                for k in 0..dims[2] {
                    let p = grid.position(i, j, k);
                    grid.inside.push(inside(p));
                }
            }
        }
        grid
    }

    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        (i * self.dims[1] + j) * self.dims[2] + k
    }

    /// Head-frame position of voxel [i, j, k].
    pub fn position(&self, i: usize, j: usize, k: usize) -> Point3<f64> {
        let s = self.spacing_mm;
        Point3::new(
            self.origin[0] + i as f64 * s,
            self.origin[1] + j as f64 * s,
            self.origin[2] + k as f64 * s,
        )
    }

    /// The grid cut to the bounding box of its inside voxels; `None` if none.
    pub fn cropped(&self) -> Option<BrainGrid> {
        let mut lo = [usize::MAX; 3];
        let mut hi = [0usize; 3];
        for i in 0..self.dims[0] {
            for j in 0..self.dims[1] {
                for k in 0..self.dims[2] {
                    if self.inside[self.index(i, j, k)] {
                        for (a, v) in [i, j, k].into_iter().enumerate() {
                            lo[a] = lo[a].min(v);
                            hi[a] = hi[a].max(v);
                        }
                    }
                }
            }
        }
        if lo[0] == usize::MAX {
            return None;
        }
        let dims = [0, 1, 2].map(|a| hi[a] - lo[a] + 1);
        let origin = self.position(lo[0], lo[1], lo[2]);
        let mut inside = Vec::with_capacity(dims[0] * dims[1] * dims[2]);
        for i in lo[0]..=hi[0] {
            for j in lo[1]..=hi[1] {
                for k in lo[2]..=hi[2] {
                    inside.push(self.inside[self.index(i, j, k)]);
                }
            }
        }
        Some(BrainGrid {
            origin: [origin.x, origin.y, origin.z],
            spacing_mm: self.spacing_mm,
            dims,
            inside,
        })
    }

    pub fn brain_voxels(&self) -> usize {
        self.inside.iter().filter(|b| **b).count()
    }

    /// Head-frame positions of the brain voxels, in grid order.
    pub fn brain_points(&self) -> impl Iterator<Item = (usize, Point3<f64>)> + '_ {
        (0..self.dims[0]).flat_map(move |i| {
            (0..self.dims[1]).flat_map(move |j| {
                (0..self.dims[2]).filter_map(move |k| {
                    let idx = self.index(i, j, k);
                    self.inside[idx].then(|| (idx, self.position(i, j, k)))
                })
            })
        })
    }

    /// Extent (mm) of the brain along a unit direction, voxel widths included.
    pub fn extent_along(&self, dir: &Vector3<f64>) -> f64 {
        let (lo, hi) = self
            .brain_points()
            .map(|(_, p)| p.coords.dot(dir))
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
                (a.min(v), b.max(v))
            });
        if lo.is_finite() {
            hi - lo + self.spacing_mm
        } else {
            0.0
        }
    }
}

/// The through-plane and in-plane profile of one slice.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlicePsf {
    pub fwhm_mm: f64,
    /// Side of the square in-plane FOV.
    pub fov_mm: f64,
}

impl SlicePsf {
    fn sigma(&self) -> f64 {
        self.fwhm_mm / (8.0 * std::f64::consts::LN_2).sqrt()
    }

    /// Distance from the slice plane beyond which the PSF is cut to 0.
    pub fn cutoff_mm(&self) -> f64 {
        self.sigma() * (-2.0 * PSF_FLOOR.ln()).sqrt()
    }

    /// The PSF (peak 1) at a point, for a slice plane in the same frame.
    pub fn weight(&self, plane: &Plane, p: &Point3<f64>) -> f64 {
        let rel = p - plane.origin();
        let d = rel.dot(&plane.normal());
        let half = 0.5 * self.fov_mm;
        if d.abs() > self.cutoff_mm()
            || rel.dot(&plane.read()).abs() > half
            || rel.dot(&plane.phase()).abs() > half
        {
            return 0.0;
        }
        let s = self.sigma();
        (-d * d / (2.0 * s * s)).exp()
    }
}

/// The summed PSF of `slices` (head frame) at every grid voxel (0 outside the brain).
pub fn summed_psf(grid: &BrainGrid, slices: &[Plane], psf: &SlicePsf) -> Vec<f64> {
    let mut sum = vec![0.0; grid.inside.len()];
    for s in slices {
        add_slice(grid, &mut sum, s, psf);
    }
    sum
}

/// Adds one slice's PSF to a summed PSF of `grid`.
pub fn add_slice(grid: &BrainGrid, sum: &mut [f64], slice: &Plane, psf: &SlicePsf) {
    for (idx, p) in grid.brain_points() {
        sum[idx] += psf.weight(slice, &p);
    }
}

/// Coverage gap and irregularity of a summed PSF over the brain.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Coverage {
    /// Fraction of brain voxels with summed PSF 0.
    pub gap: f64,
    /// KL(p_C ‖ uniform) in nats; None when nothing is covered.
    pub irregularity_kl: Option<f64>,
}

/// See the module header for the definitions.
pub fn coverage(grid: &BrainGrid, summed: &[f64]) -> Coverage {
    let values: Vec<f64> = grid
        .inside
        .iter()
        .zip(summed)
        .filter(|(b, _)| **b)
        .map(|(_, v)| *v)
        .collect();
    let n = values.len();
    if n == 0 {
        return Coverage {
            gap: 0.0,
            irregularity_kl: None,
        };
    }
    let zeros = values.iter().filter(|v| **v <= 0.0).count();
    let total: f64 = values.iter().sum();
    let kl = (total > 0.0).then(|| {
        values
            .iter()
            .filter(|v| **v > 0.0)
            .map(|v| {
                let p = v / total;
                p * (p * n as f64).ln()
            })
            .sum::<f64>()
            .max(0.0)
    });
    Coverage {
        gap: zeros as f64 / n as f64,
        irregularity_kl: kl,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Pose;
    use crate::geometry::{Orientation, StackPlan};

    fn sphere(radius: f64) -> BrainGrid {
        let r = radius.ceil() + 1.0;
        let side = (2.0 * r) as usize + 1;
        BrainGrid::from_fn([-r; 3], 1.0, [side; 3], |p| p.coords.norm() <= radius)
            .cropped()
            .expect("sphere")
    }

    fn psf() -> SlicePsf {
        SlicePsf {
            fwhm_mm: 3.0,
            fov_mm: 256.0,
        }
    }

    #[test]
    fn a_dense_stack_covers_a_sphere() {
        let grid = sphere(20.0);
        let plan = StackPlan::parallel(Orientation::Axial, 15, 3.0, 3.0).expect("plan");
        let sum = summed_psf(&grid, &plan.slices, &psf());
        let c = coverage(&grid, &sum);
        assert_eq!(c.gap, 0.0);
        assert!(c.irregularity_kl.expect("covered") > 0.0);
    }

    #[test]
    fn a_missing_slice_leaves_a_gap() {
        let grid = sphere(20.0);
        let plan = StackPlan::parallel(Orientation::Axial, 15, 3.0, 3.0).expect("plan");
        // Drop the middle three slices: the neighbours' planes are 12 mm
        // apart and each PSF reaches 4.7 mm, so a 2.5 mm slab at z ≈ 0 gets
        // no PSF.
        let mut slices = plan.slices.clone();
        slices.drain(6..9);
        let sum = summed_psf(&grid, &slices, &psf());
        let c = coverage(&grid, &sum);
        assert!(c.gap > 0.02, "{}", c.gap);
        let dense = coverage(&grid, &summed_psf(&grid, &plan.slices, &psf()));
        assert!(c.irregularity_kl > dense.irregularity_kl);
        // The gap is the voxels with |z| beyond the cutoff from every plane.
        let cut = psf().cutoff_mm();
        let sigma = 3.0 / (8.0 * std::f64::consts::LN_2).sqrt();
        assert!((cut - sigma * (2.0 * 1000f64.ln()).sqrt()).abs() < 1e-9);
    }

    #[test]
    fn kl_is_zero_for_uniform_coverage() {
        let grid = sphere(5.0);
        let flat = vec![2.5; grid.inside.len()];
        let c = coverage(&grid, &flat);
        assert_eq!(c.gap, 0.0);
        assert!(c.irregularity_kl.expect("covered").abs() < 1e-12);
        let none = coverage(&grid, &vec![0.0; grid.inside.len()]);
        assert_eq!((none.gap, none.irregularity_kl), (1.0, None));
    }

    #[test]
    fn the_psf_respects_the_in_plane_fov_and_the_floor() {
        let plane = Plane::new(Pose::identity());
        let p = SlicePsf {
            fwhm_mm: 3.0,
            fov_mm: 10.0,
        };
        assert_eq!(p.weight(&plane, &Point3::origin()), 1.0);
        assert!((p.weight(&plane, &Point3::new(0.0, 0.0, 1.5)) - 0.5).abs() < 1e-12);
        assert_eq!(p.weight(&plane, &Point3::new(6.0, 0.0, 0.0)), 0.0);
        let edge = p.cutoff_mm();
        assert!(p.weight(&plane, &Point3::new(0.0, 0.0, edge * 0.999)) >= PSF_FLOOR * 0.99);
        assert_eq!(p.weight(&plane, &Point3::new(0.0, 0.0, edge * 1.001)), 0.0);
    }
}

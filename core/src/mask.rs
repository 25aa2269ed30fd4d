//! Binary masks: centre of mass, bounding box, connected components, Dice, surfaces.

use nalgebra::Point3;
use ndarray::Array3;

use crate::volume::Grid;

/// A binary mask over voxel indices `[i, j, k]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mask {
    bits: Array3<bool>,
}

/// Inclusive voxel-index bounds of a mask's true voxels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BoundingBox {
    pub min: [usize; 3],
    pub max: [usize; 3],
}

impl BoundingBox {
    /// Number of voxels along each axis (max − min + 1).
    pub fn extent(&self) -> [usize; 3] {
        std::array::from_fn(|a| self.max[a] - self.min[a] + 1)
    }

    pub fn centre(&self) -> Point3<f64> {
        Point3::new(
            (self.min[0] + self.max[0]) as f64 / 2.0,
            (self.min[1] + self.max[1]) as f64 / 2.0,
            (self.min[2] + self.max[2]) as f64 / 2.0,
        )
    }
}

/// Which voxels count as touching when finding connected components.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Connectivity {
    /// Shared faces only.
    Six,
    /// Faces, edges and corners.
    TwentySix,
}

impl Connectivity {
    pub fn from_count(n: u32) -> Option<Self> {
        match n {
            6 => Some(Self::Six),
            26 => Some(Self::TwentySix),
            _ => None,
        }
    }

    fn offsets(self) -> Vec<[i64; 3]> {
        match self {
            Self::Six => NEIGHBOURS.to_vec(),
            Self::TwentySix => (-1..=1)
                .flat_map(|a| (-1..=1).flat_map(move |b| (-1..=1).map(move |c| [a, b, c])))
                .filter(|o| *o != [0, 0, 0])
                .collect(),
        }
    }
}

const NEIGHBOURS: [[i64; 3]; 6] = [
    [1, 0, 0],
    [-1, 0, 0],
    [0, 1, 0],
    [0, -1, 0],
    [0, 0, 1],
    [0, 0, -1],
];

impl Mask {
    pub fn new(bits: Array3<bool>) -> Self {
        Self { bits }
    }

    /// Voxels where `values >= threshold`.
    pub fn threshold(values: &Array3<f32>, threshold: f32) -> Self {
        Self::new(values.mapv(|v| v >= threshold))
    }

    /// Voxels whose label equals `label`.
    pub fn from_labels<T: PartialEq + Copy>(labels: &Array3<T>, label: T) -> Self {
        Self::new(labels.mapv(|v| v == label))
    }

    pub fn bits(&self) -> &Array3<bool> {
        &self.bits
    }

    pub fn dims(&self) -> [usize; 3] {
        let d = self.bits.dim();
        [d.0, d.1, d.2]
    }

    pub fn count(&self) -> usize {
        self.bits.iter().filter(|&&b| b).count()
    }

    pub fn is_empty(&self) -> bool {
        !self.bits.iter().any(|&b| b)
    }

    /// Mean voxel index of the true voxels, or `None` for an empty mask.
    pub fn centre_of_mass(&self) -> Option<Point3<f64>> {
        let mut sum = [0f64; 3];
        let mut n = 0usize;
        for ((i, j, k), &b) in self.bits.indexed_iter() {
            if b {
                sum[0] += i as f64;
                sum[1] += j as f64;
                sum[2] += k as f64;
                n += 1;
            }
        }
        (n > 0).then(|| Point3::new(sum[0] / n as f64, sum[1] / n as f64, sum[2] / n as f64))
    }

    /// Centre of mass mapped through the grid's affine to world mm.
    pub fn centre_of_mass_world(&self, grid: &Grid) -> Option<Point3<f64>> {
        self.centre_of_mass().map(|c| grid.voxel_to_world(c))
    }

    pub fn bounding_box(&self) -> Option<BoundingBox> {
        let mut min = [usize::MAX; 3];
        let mut max = [0usize; 3];
        let mut any = false;
        for ((i, j, k), &b) in self.bits.indexed_iter() {
            if b {
                any = true;
                for (a, v) in [i, j, k].into_iter().enumerate() {
                    min[a] = min[a].min(v);
                    max[a] = max[a].max(v);
                }
            }
        }
        any.then_some(BoundingBox { min, max })
    }

    /// The largest 6-connected component (ties go to the one met first in
    /// index order). An empty mask stays empty.
    pub fn largest_component(&self) -> Mask {
        self.largest_component_with(Connectivity::Six)
    }

    /// The largest connected component under the given connectivity.
    pub fn largest_component_with(&self, connectivity: Connectivity) -> Mask {
        // Flat indices over a standard-layout copy: this runs on every
        // navigator, so no per-neighbour ndarray bounds checks.
        let offsets = connectivity.offsets();
        let (nx, ny, nz) = self.bits.dim();
        let bits = self.bits.as_standard_layout();
        let bits = bits.as_slice().unwrap_or(&[]);
        let flat = |i: usize, j: usize, k: usize| (i * ny + j) * nz + k;
        let mut label = vec![0u32; bits.len()];
        let mut stack: Vec<[usize; 3]> = Vec::new();
        let mut best = (0u32, 0usize);
        let mut next = 0u32;
        for i in 0..nx {
            for j in 0..ny {
                for k in 0..nz {
                    let start = flat(i, j, k);
                    if !bits[start] || label[start] != 0 {
                        continue;
                    }
                    next += 1;
                    let mut size = 0usize;
                    label[start] = next;
                    stack.push([i, j, k]);
                    while let Some([a, b, c]) = stack.pop() {
                        size += 1;
                        for n in &offsets {
                            // A negative step wraps past the bound and is skipped.
                            let qa = a.wrapping_add(n[0] as usize);
                            let qb = b.wrapping_add(n[1] as usize);
                            let qc = c.wrapping_add(n[2] as usize);
                            if qa >= nx || qb >= ny || qc >= nz {
                                continue;
                            }
                            let q = flat(qa, qb, qc);
                            if bits[q] && label[q] == 0 {
                                label[q] = next;
                                stack.push([qa, qb, qc]);
                            }
                        }
                    }
                    if size > best.1 {
                        best = (next, size);
                    }
                }
            }
        }
        let keep = best.0;
        let kept: Vec<bool> = label.iter().map(|&l| keep != 0 && l == keep).collect();
        Mask::new(
            Array3::from_shape_vec((nx, ny, nz), kept)
                .unwrap_or_else(|_| Array3::from_elem((nx, ny, nz), false)),
        )
    }

    /// True voxels with at least one 6-neighbour that is false or outside the grid.
    pub fn surface_voxels(&self) -> Vec<[usize; 3]> {
        let (nx, ny, nz) = self.bits.dim();
        let dims = [nx as i64, ny as i64, nz as i64];
        let mut out = Vec::new();
        for ((i, j, k), &b) in self.bits.indexed_iter() {
            if !b {
                continue;
            }
            let on_surface = NEIGHBOURS.iter().any(|n| {
                let q = [i as i64 + n[0], j as i64 + n[1], k as i64 + n[2]];
                (0..3).any(|a| q[a] < 0 || q[a] >= dims[a])
                    || !self.bits[[q[0] as usize, q[1] as usize, q[2] as usize]]
            });
            if on_surface {
                out.push([i, j, k]);
            }
        }
        out
    }
}

/// Dice overlap 2|A∩B| / (|A| + |B|); two empty masks agree perfectly (1.0).
/// Returns `None` when the shapes differ.
pub fn dice(a: &Mask, b: &Mask) -> Option<f64> {
    if a.dims() != b.dims() {
        return None;
    }
    let (mut inter, mut na, mut nb) = (0usize, 0usize, 0usize);
    for (&x, &y) in a.bits.iter().zip(b.bits.iter()) {
        na += x as usize;
        nb += y as usize;
        inter += (x && y) as usize;
    }
    Some(if na + nb == 0 {
        1.0
    } else {
        2.0 * inter as f64 / (na + nb) as f64
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mask_from(points: &[[usize; 3]], dims: [usize; 3]) -> Mask {
        let mut bits = Array3::from_elem((dims[0], dims[1], dims[2]), false);
        for p in points {
            bits[*p] = true;
        }
        Mask::new(bits)
    }

    #[test]
    fn largest_component_uses_six_connectivity() {
        // A 3-voxel line, and 4 voxels touching only diagonally (not 6-connected).
        let m = mask_from(
            &[
                [0, 0, 0],
                [1, 0, 0],
                [2, 0, 0],
                [4, 4, 4],
                [5, 5, 4],
                [4, 5, 5],
                [5, 4, 5],
            ],
            [6, 6, 6],
        );
        let l = m.largest_component();
        assert_eq!(l.count(), 3);
        assert!(l.bits()[[1, 0, 0]]);
        assert!(
            Mask::new(Array3::from_elem((2, 2, 2), false))
                .largest_component()
                .is_empty()
        );
    }

    /// Size of the largest component by a plain BFS over coordinate sets.
    fn naive_largest(points: &std::collections::BTreeSet<[i64; 3]>, conn: Connectivity) -> usize {
        let mut seen = std::collections::BTreeSet::new();
        let mut best = 0;
        for &p in points {
            if !seen.insert(p) {
                continue;
            }
            let mut queue = vec![p];
            let mut size = 0;
            while let Some(q) = queue.pop() {
                size += 1;
                for o in conn.offsets() {
                    let r = [q[0] + o[0], q[1] + o[1], q[2] + o[2]];
                    if points.contains(&r) && seen.insert(r) {
                        queue.push(r);
                    }
                }
            }
            best = best.max(size);
        }
        best
    }

    #[test]
    fn largest_component_matches_a_naive_search() {
        let mut state = 12345u64;
        for trial in 0..40 {
            let dims = [5 + trial % 4, 6, 4 + trial % 3];
            let mut bits = Array3::from_elem((dims[0], dims[1], dims[2]), false);
            let mut points = std::collections::BTreeSet::new();
            for ((i, j, k), b) in bits.indexed_iter_mut() {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                if (state >> 33) % 100 < 45 {
                    *b = true;
                    points.insert([i as i64, j as i64, k as i64]);
                }
            }
            let m = Mask::new(bits);
            for conn in [Connectivity::Six, Connectivity::TwentySix] {
                let kept = m.largest_component_with(conn);
                assert_eq!(
                    kept.count(),
                    naive_largest(&points, conn),
                    "trial {trial} {conn:?}"
                );
                assert!(
                    kept.bits()
                        .iter()
                        .zip(m.bits().iter())
                        .all(|(&k, &b)| !k || b)
                );
            }
        }
    }

    #[test]
    fn centre_of_mass_and_bbox() {
        let m = mask_from(&[[1, 2, 3], [3, 2, 1]], [5, 5, 5]);
        assert_eq!(m.centre_of_mass(), Some(Point3::new(2.0, 2.0, 2.0)));
        let b = m.bounding_box().expect("non-empty");
        assert_eq!(b.min, [1, 2, 1]);
        assert_eq!(b.max, [3, 2, 3]);
        assert_eq!(b.extent(), [3, 1, 3]);
        assert_eq!(mask_from(&[], [2, 2, 2]).centre_of_mass(), None);
    }

    #[test]
    fn dice_values() {
        let a = mask_from(&[[0, 0, 0], [1, 0, 0]], [2, 2, 2]);
        let b = mask_from(&[[1, 0, 0], [1, 1, 0]], [2, 2, 2]);
        assert_eq!(dice(&a, &b), Some(0.5));
        assert_eq!(dice(&a, &a), Some(1.0));
        assert_eq!(dice(&a, &mask_from(&[], [2, 2, 3])), None);
    }

    #[test]
    fn surface_of_a_cube_excludes_the_core() {
        let mut bits = Array3::from_elem((5, 5, 5), false);
        bits.slice_mut(ndarray::s![1..4, 1..4, 1..4]).fill(true);
        let s = Mask::new(bits).surface_voxels();
        assert_eq!(s.len(), 27 - 1);
        assert!(!s.contains(&[2, 2, 2]));
    }
}

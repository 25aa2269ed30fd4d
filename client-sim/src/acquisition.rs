//! Field-of-view boxes and PSF-integrated rendering of a phantom.
//!
//! A voxel's value is the integral of the phantom against the point-spread
//! function centred on the voxel, estimated by a fixed lattice of sub-samples
//! (box or Gaussian weights): 3×3×3 near the fetal head, 2×2×2 elsewhere by
//! default. Voxels whose centre is farther from every tissue interface than
//! the PSF reaches are homogeneous and are evaluated once, and sub-samples
//! within an evaluated point's interface distance reuse its tissue, which
//! makes low-resolution navigators cheap. Texture (smooth, 8–20 mm) is
//! evaluated once per voxel. The spin-history band is integrated within the
//! PSF too (see [`SpinHistory::factor`]).

use e3pose_core::{Grid, Pose, Volume};
use nalgebra::{Matrix3, Point3, Rotation3, Vector3};
use ndarray::Array3;
use rayon::prelude::*;

use crate::SimError;
use crate::artifacts::{ArtifactSpec, FWHM_PER_SIGMA, SpinHistory, add_rician_noise};
use crate::phantom::{LABEL_BRAIN, Phantom, TextureCache};
use crate::rng::derive_seed;

/// What the renderer needs of a phantom family: the tissue at a world point
/// (with a lower bound of the distance to the nearest interface), its label
/// class, its signal, and a cheap distance to the fetal head. Both families
/// ([`Phantom`] and [`crate::harmonic::HarmonicPhantom`]) implement it, so
/// they share the PSF integration and every artefact.
pub trait Scene: Sync {
    type Tissue: Copy + PartialEq + Send;
    /// Per-voxel state of [`Scene::signal_of`] (e.g. texture evaluated once).
    type Cache: Default;
    fn tissue_at(&self, world: &Point3<f64>, head_from_world: &Pose) -> (Self::Tissue, f64);
    /// 0 background, 1 brain, 2 eyes.
    fn label_of(&self, tissue: Self::Tissue) -> u8;
    fn signal_of(
        &self,
        tissue: Self::Tissue,
        centre: &Point3<f64>,
        head_from_world: &Pose,
        cache: &mut Self::Cache,
    ) -> f64;
    /// Signed distance (mm) to a sphere enclosing the fetal head.
    fn head_distance(&self, world: &Point3<f64>, head_from_world: &Pose) -> f64;
}

impl Scene for Phantom {
    type Tissue = crate::phantom::Tissue;
    type Cache = TextureCache;

    #[inline]
    fn tissue_at(&self, world: &Point3<f64>, head_from_world: &Pose) -> (Self::Tissue, f64) {
        let c = self.classify(world, head_from_world);
        (c.tissue, c.margin_mm)
    }

    #[inline]
    fn label_of(&self, tissue: Self::Tissue) -> u8 {
        tissue.label()
    }

    #[inline]
    fn signal_of(
        &self,
        tissue: Self::Tissue,
        centre: &Point3<f64>,
        head_from_world: &Pose,
        cache: &mut TextureCache,
    ) -> f64 {
        self.signal_cached(tissue, centre, head_from_world, cache)
    }

    #[inline]
    fn head_distance(&self, world: &Point3<f64>, head_from_world: &Pose) -> f64 {
        self.head_sphere_distance(world, head_from_world)
    }
}

/// Default navigator field of view (mm) along its voxel axes i, j, k.
pub const NAVIGATOR_FOV_MM: [f64; 3] = [324.0, 324.0, 120.0];
/// Default navigator voxel size (mm).
pub const NAVIGATOR_VOXEL_MM: f64 = 6.0;

/// A world-space field of view: a box with isotropic voxels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NavigatorSpec {
    /// Centre of the box (world LPS mm); the grid's central voxel position.
    pub centre: Point3<f64>,
    /// Columns: directions of the voxel axes i, j, k in world coordinates.
    pub orientation: Rotation3<f64>,
    /// Extent along i, j, k (mm); the voxel count is the nearest integer.
    pub size_mm: [f64; 3],
    pub voxel_mm: f64,
}

impl NavigatorSpec {
    /// The default navigator (324×324×120 mm, 6 mm, axes along LPS) at `centre`.
    pub fn new(centre: Point3<f64>) -> Self {
        Self {
            centre,
            orientation: Rotation3::identity(),
            size_mm: NAVIGATOR_FOV_MM,
            voxel_mm: NAVIGATOR_VOXEL_MM,
        }
    }

    pub fn with_voxel_mm(mut self, v: f64) -> Self {
        self.voxel_mm = v;
        self
    }

    pub fn with_orientation(mut self, r: Rotation3<f64>) -> Self {
        self.orientation = r;
        self
    }

    pub fn with_size_mm(mut self, s: [f64; 3]) -> Self {
        self.size_mm = s;
        self
    }

    pub fn validate(&self) -> Result<(), SimError> {
        crate::check_range("voxel size (mm)", self.voxel_mm, 0.25, 20.0)?;
        for s in self.size_mm {
            crate::check_range("field of view (mm)", s, self.voxel_mm, 2000.0)?;
        }
        if self.centre.coords.iter().any(|c| !c.is_finite()) {
            return Err(SimError::param("FOV centre", "not finite"));
        }
        let m = self.orientation.matrix();
        if m.iter().any(|v| !v.is_finite())
            || (m.transpose() * m - Matrix3::identity()).norm() > 1e-6
        {
            return Err(SimError::param("FOV orientation", "not a rotation"));
        }
        if self.dims().iter().product::<usize>() > 1 << 27 {
            return Err(SimError::param("field of view", "more than 2^27 voxels"));
        }
        Ok(())
    }

    pub fn dims(&self) -> [usize; 3] {
        self.size_mm
            .map(|s| ((s / self.voxel_mm).round() as usize).max(1))
    }

    /// The sampling grid: voxel centres centred on `centre`, axes `orientation`.
    pub fn grid(&self) -> Result<Grid, SimError> {
        self.validate()?;
        Ok(Grid::centred(
            self.dims(),
            self.orientation.matrix(),
            [self.voxel_mm; 3],
            self.centre,
        )?)
    }
}

/// The point-spread function used to integrate the phantom over a voxel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Psf {
    /// Nearest-point sampling at the voxel centre (for comparison only).
    Point,
    /// The voxel box, `samples` per axis (stratified).
    Box { samples: usize },
    /// A Gaussian of `fwhm_voxels` FWHM, sampled by `samples` per axis over ±FWHM.
    Gaussian { fwhm_voxels: f64, samples: usize },
}

impl Default for Psf {
    fn default() -> Self {
        Psf::Box { samples: 3 }
    }
}

/// How [`render`] integrates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderOptions {
    /// The PSF near the fetal head (within [`RenderOptions::head_margin_mm`]).
    pub psf: Psf,
    /// The PSF elsewhere (maternal tissue, uterus, fetal body), whose large
    /// smooth structures need fewer sub-samples. `None`: `psf` everywhere.
    pub far_psf: Option<Psf>,
    /// Distance beyond the fetal head's bounding sphere where `far_psf` starts.
    pub head_margin_mm: f64,
    /// Use the phantom's interface distances: a voxel whose centre is farther
    /// from every interface than the PSF reaches is evaluated once, and a
    /// sub-sample closer to an evaluated point than that point's margin takes
    /// its tissue without being classified. `false`: brute force.
    pub adaptive: bool,
}

impl Default for RenderOptions {
    /// Box PSF with 3×3×3 sub-samples around the head, 2×2×2 elsewhere, adaptive.
    fn default() -> Self {
        Self {
            psf: Psf::default(),
            far_psf: Some(Psf::Box { samples: 2 }),
            head_margin_mm: 10.0,
            adaptive: true,
        }
    }
}

impl RenderOptions {
    /// The same PSF everywhere.
    pub fn uniform(psf: Psf) -> Self {
        Self {
            psf,
            far_psf: None,
            ..Self::default()
        }
    }
}

/// A PSF lattice in world offsets, ready for one grid.
struct Lattice {
    offsets: Vec<Vector3<f64>>,
    weights: Vec<f64>,
    /// Spin-history variance along the normal of one sub-sample cell and of the whole PSF (mm²).
    sub_var: f64,
    full_var: f64,
    /// Below this centre margin (mm) the voxel is integrated sample by sample.
    threshold: f64,
    /// Distances (mm) of each sub-sample from the centre, and between sub-samples (row-major).
    from_centre: Vec<f64>,
    pairwise: Vec<f64>,
    /// The smallest distance between two sub-samples.
    min_pair: f64,
}

impl Lattice {
    fn new(psf: Psf, grid: &Grid, spin: Option<&SpinHistory>) -> Result<Lattice, SimError> {
        let (offsets, weights, cell_var, whole_var) = psf_lattice(psf)?;
        let lin: Matrix3<f64> = grid.affine().fixed_view::<3, 3>(0, 0).into();
        let spacing = grid.spacing();
        let dirs = grid.direction();
        let normal_var = |var_vox: f64| -> f64 {
            spin.map_or(0.0, |s| {
                let n = s.normal();
                (0..3)
                    .map(|a| (n.dot(&dirs.column(a).into_owned()) * spacing[a]).powi(2) * var_vox)
                    .sum()
            })
        };
        let per_axis = (offsets.len() as f64).cbrt().round().max(1.0);
        let half_cell = 0.5 / per_axis;
        let reach = offsets
            .iter()
            .map(|o| {
                (lin * Vector3::new(
                    o[0].abs() + half_cell,
                    o[1].abs() + half_cell,
                    o[2].abs() + half_cell,
                ))
                .norm()
            })
            .fold(0.0, f64::max);
        let world: Vec<Vector3<f64>> = offsets
            .iter()
            .map(|o| lin * Vector3::new(o[0], o[1], o[2]))
            .collect();
        let n = world.len();
        let pairwise: Vec<f64> = (0..n * n)
            .map(|ab| (world[ab / n] - world[ab % n]).norm())
            .collect();
        let min_pair = (0..n * n)
            .filter(|ab| ab / n != ab % n)
            .map(|ab| pairwise[ab])
            .fold(f64::INFINITY, f64::min);
        Ok(Lattice {
            from_centre: world.iter().map(|w| w.norm()).collect(),
            pairwise,
            min_pair,
            offsets: world,
            weights,
            sub_var: normal_var(cell_var),
            full_var: normal_var(whole_var),
            threshold: 1.15 * reach + 0.25,
        })
    }
}

/// Offsets (voxel units), weights, and the per-axis variances (voxel²) of one cell and of the whole PSF.
type LatticeParts = (Vec<[f64; 3]>, Vec<f64>, f64, f64);

fn psf_lattice(psf: Psf) -> Result<LatticeParts, SimError> {
    let (axis, cell_var, whole_var): (Vec<(f64, f64)>, f64, f64) = match psf {
        Psf::Point => (vec![(0.0, 1.0)], 0.0, 0.0),
        Psf::Box { samples } => {
            if !(1..=8).contains(&samples) {
                return Err(SimError::param(
                    "PSF samples",
                    format!("{samples} not in 1..=8"),
                ));
            }
            let n = samples as f64;
            let a = (0..samples)
                .map(|m| ((m as f64 + 0.5) / n - 0.5, 1.0))
                .collect();
            (a, 1.0 / (12.0 * n * n), 1.0 / 12.0)
        }
        Psf::Gaussian {
            fwhm_voxels,
            samples,
        } => {
            if !(2..=8).contains(&samples) {
                return Err(SimError::param(
                    "PSF samples",
                    format!("{samples} not in 2..=8"),
                ));
            }
            crate::check_range("PSF FWHM (voxels)", fwhm_voxels, 0.1, 4.0)?;
            let sigma = fwhm_voxels / FWHM_PER_SIGMA;
            let step = 2.0 * fwhm_voxels / samples as f64;
            let a = (0..samples)
                .map(|m| {
                    let o = -fwhm_voxels + (m as f64 + 0.5) * step;
                    (o, (-o * o / (2.0 * sigma * sigma)).exp())
                })
                .collect();
            (a, step * step / 12.0, sigma * sigma)
        }
    };
    let mut offsets = Vec::new();
    let mut weights = Vec::new();
    for &(x, wx) in &axis {
        for &(y, wy) in &axis {
            for &(z, wz) in &axis {
                offsets.push([x, y, z]);
                weights.push(wx * wy * wz);
            }
        }
    }
    let total: f64 = weights.iter().sum();
    for w in &mut weights {
        *w /= total;
    }
    Ok((offsets, weights, cell_var, whole_var))
}

/// A noise-free rendering: signal (relative units, amniotic fluid ≈ 1) and labels.
#[derive(Debug, Clone, PartialEq)]
pub struct Rendered {
    pub volume: Volume,
    pub labels: Array3<u8>,
    /// Fraction of voxels that needed the full PSF lattice.
    pub supersampled_fraction: f64,
}

/// Renders `phantom` with the head at `pose` onto `grid`: PSF-integrated
/// signal (with the spin-history band if given) and the PSF-weighted
/// majority label of each voxel.
pub fn render(
    phantom: &Phantom,
    pose: &Pose,
    grid: &Grid,
    options: &RenderOptions,
    spin: Option<&SpinHistory>,
) -> Result<Rendered, SimError> {
    render_scene(phantom, pose, grid, options, spin)
}

/// [`render`] for any phantom family.
pub fn render_scene<S: Scene>(
    phantom: &S,
    pose: &Pose,
    grid: &Grid,
    options: &RenderOptions,
    spin: Option<&SpinHistory>,
) -> Result<Rendered, SimError> {
    crate::check_range("head margin (mm)", options.head_margin_mm, 0.0, 1e4)?;
    let near = Lattice::new(options.psf, grid, spin)?;
    let far = match options.far_psf {
        Some(p) => Lattice::new(p, grid, spin)?,
        None => Lattice::new(options.psf, grid, spin)?,
    };
    let inv = pose.inverse();
    let affine = grid.affine();
    let single = near.offsets.len() == 1 && far.offsets.len() == 1;

    let d = grid.dims();
    let slab = d[1] * d[2];
    let mut data = vec![0f32; d[0] * slab];
    let mut labels = vec![0u8; d[0] * slab];
    let supersampled: usize = data
        .par_chunks_mut(slab)
        .zip(labels.par_chunks_mut(slab))
        .enumerate()
        .map(|(i, (drow, lrow))| {
            let mut count = 0usize;
            let mut known: Vec<Option<S::Tissue>> = Vec::new();
            for j in 0..d[1] {
                for k in 0..d[2] {
                    let centre = affine.transform_point(&Point3::new(i as f64, j as f64, k as f64));
                    let (c_tissue, c_margin) = phantom.tissue_at(&centre, &inv);
                    let mut tex = S::Cache::default();
                    let idx = j * d[2] + k;
                    let lat = if phantom.head_distance(&centre, &inv)
                        < near.threshold + options.head_margin_mm
                    {
                        &near
                    } else {
                        &far
                    };
                    if single || (options.adaptive && c_margin > lat.threshold) {
                        let mut s = phantom.signal_of(c_tissue, &centre, &inv, &mut tex);
                        if let Some(sh) = spin {
                            s *= sh.factor(&centre, lat.full_var);
                        }
                        drow[idx] = s as f32;
                        lrow[idx] = phantom.label_of(c_tissue);
                        continue;
                    }
                    count += 1;
                    // Sub-samples closer to an evaluated point than its margin
                    // share its tissue: only the others are classified.
                    let n = lat.offsets.len();
                    known.clear();
                    known.extend(
                        lat.from_centre
                            .iter()
                            .map(|&r| (options.adaptive && r < c_margin).then_some(c_tissue)),
                    );
                    let mut acc = 0.0;
                    let mut votes = [0.0f64; 3];
                    for a in 0..n {
                        let p = centre + lat.offsets[a];
                        let t = match known[a] {
                            Some(t) => t,
                            None => {
                                let (e_tissue, e_margin) = phantom.tissue_at(&p, &inv);
                                if options.adaptive && e_margin > lat.min_pair {
                                    let row = &lat.pairwise[a * n..(a + 1) * n];
                                    for (k, d) in known.iter_mut().zip(row).skip(a + 1) {
                                        if k.is_none() && *d < e_margin {
                                            *k = Some(e_tissue);
                                        }
                                    }
                                }
                                e_tissue
                            }
                        };
                        let mut s = phantom.signal_of(t, &centre, &inv, &mut tex);
                        if let Some(sh) = spin {
                            s *= sh.factor(&p, lat.sub_var);
                        }
                        acc += lat.weights[a] * s;
                        votes[phantom.label_of(t) as usize] += lat.weights[a];
                    }
                    drow[idx] = acc as f32;
                    let best = (0..3).fold(0, |b, l| if votes[l] > votes[b] { l } else { b });
                    lrow[idx] = best as u8;
                }
            }
            count
        })
        .sum();
    let volume = Volume::from_grid(grid.clone(), data)?;
    let labels = Array3::from_shape_vec((d[0], d[1], d[2]), labels)
        .map_err(|e| SimError::param("label map", e.to_string()))?;
    Ok(Rendered {
        volume,
        labels,
        supersampled_fraction: supersampled as f64 / grid.len().max(1) as f64,
    })
}

/// One simulated acquisition.
#[derive(Debug, Clone, PartialEq)]
pub struct Acquisition {
    /// Magnitude image (LPS affine) after all artifacts, in scanner-like units.
    pub volume: Volume,
    /// 0 background, 1 brain, 2 eyes, on the same grid.
    pub labels: Array3<u8>,
    /// The true head pose (head frame → world).
    pub pose: Pose,
    /// Noise σ in output units (0 without noise).
    pub noise_sigma: f64,
    /// Mean noise-free brain signal in output units (the SNR reference).
    pub reference_signal: f64,
}

/// Renders and corrupts one volume of `phantom` on `grid`. `seed` drives the
/// noise; the result is the same for the same inputs on any thread count.
pub fn acquire(
    phantom: &Phantom,
    pose: &Pose,
    grid: &Grid,
    artifacts: &ArtifactSpec,
    options: &RenderOptions,
    seed: u64,
) -> Result<Acquisition, SimError> {
    acquire_scene(phantom, pose, grid, artifacts, options, seed)
}

/// [`acquire`] for any phantom family.
pub fn acquire_scene<S: Scene>(
    phantom: &S,
    pose: &Pose,
    grid: &Grid,
    artifacts: &ArtifactSpec,
    options: &RenderOptions,
    seed: u64,
) -> Result<Acquisition, SimError> {
    artifacts.validate()?;
    let rendered = render_scene(
        phantom,
        pose,
        grid,
        options,
        artifacts.spin_history.as_ref(),
    )?;
    let mut volume = rendered.volume;
    let labels = rendered.labels;
    if let Some(b) = &artifacts.bias {
        let d = grid.dims();
        let affine = *grid.affine();
        let slab = d[1] * d[2];
        if let Some(s) = volume.data_mut().as_slice_mut() {
            s.par_chunks_mut(slab).enumerate().for_each(|(i, row)| {
                for j in 0..d[1] {
                    for k in 0..d[2] {
                        let p = affine.transform_point(&Point3::new(i as f64, j as f64, k as f64));
                        row[j * d[2] + k] *= b.at(&p) as f32;
                    }
                }
            });
        }
    }
    let gain = artifacts.gain as f32;
    volume.data_mut().mapv_inplace(|v| v * gain);
    let reference = reference_signal(volume.data(), &labels);
    let sigma = artifacts.snr.map_or(0.0, |snr| reference / snr);
    add_rician_noise(volume.data_mut(), sigma, derive_seed(seed, 0, 0x4e41_5649));
    Ok(Acquisition {
        volume,
        labels,
        pose: *pose,
        noise_sigma: sigma,
        reference_signal: reference,
    })
}

/// Mean signal over brain voxels, or over the brighter tenth of the volume's
/// range when no brain is in view.
fn reference_signal(data: &Array3<f32>, labels: &Array3<u8>) -> f64 {
    let (mut s, mut n) = (0.0f64, 0usize);
    for (&v, &l) in data.iter().zip(labels.iter()) {
        if l == LABEL_BRAIN {
            s += v as f64;
            n += 1;
        }
    }
    if n > 0 {
        return s / n as f64;
    }
    let max = data.iter().fold(0f32, |m, &v| m.max(v));
    let (mut s, mut n) = (0.0f64, 0usize);
    for &v in data.iter() {
        if v > 0.1 * max {
            s += v as f64;
            n += 1;
        }
    }
    if n > 0 { s / n as f64 } else { 1.0 }
}

/// A navigator: the phantom seen through `spec` with `artifacts`.
pub fn acquire_navigator(
    phantom: &Phantom,
    pose: &Pose,
    spec: &NavigatorSpec,
    artifacts: &ArtifactSpec,
    seed: u64,
) -> Result<Acquisition, SimError> {
    acquire(
        phantom,
        pose,
        &spec.grid()?,
        artifacts,
        &RenderOptions::default(),
        seed,
    )
}

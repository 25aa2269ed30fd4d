//! Reproducible training-set export.
//!
//! `N` samples, each a fresh phantom (its own fetus, uterus and mother) seen
//! once, either as a whole-uterus *research* volume (3 mm, high SNR, mild
//! bias) or as a *navigator* (4–6 mm, low SNR, bias, spin-history band of a
//! previous slice). Sample `i` depends only on (seed, i), so the set is the
//! same whatever the thread count, and any sample can be regenerated alone.
//!
//! Layout of the output directory:
//! - `images/<frame_id>.nii.gz` (float32) and `labels/<frame_id>.nii.gz`
//!   (uint8: 0 background, 1 brain, 2 eyes), via `e3pose_core::nifti` (RAS on
//!   disk, converted from LPS);
//! - `poses.csv` (all samples) and `train.csv`, `val.csv`, `test.csv` (the
//!   same columns, one split each), columns in [`CSV_HEADER`]:
//!   - `frame_id`: the file name without extension;
//!   - `rot_x, rot_y, rot_z`: Euler angles in degrees of the rotation from
//!     the volume to the canonical (head) frame, as the E(3)-Pose reference
//!     implementation reads them: `M = Rz(rot_z)·Ry(rot_y)·Rx(rot_x)`, i.e.
//!     *extrinsic* rotations about the fixed x, then y, then z axes (SciPy
//!     `Rotation.from_euler("xyz", [rot_x, rot_y, rot_z], degrees=True)`).
//!     `M = Dᵀ·R`, where D holds the directions of the voxel axes (i, j, k) in
//!     world coordinates and R the head axes (e_x, e_y, e_z) in world
//!     coordinates; so the columns of M are e_x, e_y, e_z expressed along the
//!     voxel axes of the stored array, and x_voxel_axes = M · x_head. M does
//!     not depend on LPS vs RAS (both D and R flip alike);
//!   - `t_lps_x, t_lps_y, t_lps_z`: head origin (brain centre of mass) in
//!     world LPS mm; `t_vox_i, t_vox_j, t_vox_k`: the same point in
//!     (fractional) voxel indices of the stored array;
//!   - `ga_weeks`, `voxel_mm`, `kind` (`research`/`navigator`), `snr`,
//!     `split` (`train`/`val`/`test`), `seed` (the phantom's seed),
//!     `contrast` (`t2star` or `random`; `harmonic` for the harmonic
//!     family's own contrast model), `lesion_mm` (0: no lesion);
//! - `dataset.json`: the generation parameters (the phantom `family`
//!   included) and these conventions.
//!
//! [`DatasetSpec::family`] picks the phantom family: [`Family::Procedural`]
//! (the training family, [`crate::phantom`]) or [`Family::Harmonic`] (the
//! independently built test family, [`crate::harmonic`]); the layout is the same.

use std::io::Write;
use std::path::Path;

use e3pose_core::{Grid, Orientation, Plane, Pose, nifti};
use nalgebra::{Matrix3, Point3, Rotation3, Vector3};
use rayon::prelude::*;

use crate::SimError;
use crate::acquisition::{Acquisition, NavigatorSpec, RenderOptions, acquire};
use crate::artifacts::{ArtifactSpec, BiasField, SpinHistory};
use crate::phantom::{
    AnatomyRange, ContrastMode, GA_MAX, GA_MIN, LesionKind, LesionSpec, Phantom, PhantomOptions,
};
use crate::rng::{SimRng, derive_seed, mix64, normal, random_tilt, rng_from_seed, uniform};

/// Which phantom family a dataset is drawn from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Family {
    /// [`crate::phantom`]: the family the models are trained on.
    #[default]
    Procedural,
    /// [`crate::harmonic`]: star-shaped spherical-harmonic anatomy, its own
    /// contrast and mother; never used for training.
    Harmonic,
}

impl Family {
    pub const ALL: [Family; 2] = [Family::Procedural, Family::Harmonic];

    pub fn name(self) -> &'static str {
        match self {
            Family::Procedural => "procedural",
            Family::Harmonic => crate::harmonic::FAMILY_NAME,
        }
    }
}

impl std::str::FromStr for Family {
    type Err = SimError;

    fn from_str(s: &str) -> Result<Family, SimError> {
        Family::ALL
            .into_iter()
            .find(|f| f.name() == s)
            .ok_or_else(|| SimError::param("family", format!("{s:?}: use procedural or harmonic")))
    }
}

pub const CSV_HEADER: &str = "frame_id,rot_x,rot_y,rot_z,t_lps_x,t_lps_y,t_lps_z,t_vox_i,t_vox_j,t_vox_k,ga_weeks,voxel_mm,kind,snr,split,seed,contrast,lesion_mm";

/// What to generate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DatasetSpec {
    pub n: usize,
    pub seed: u64,
    /// Fraction of whole-uterus research volumes (the rest are navigators).
    pub research_fraction: f64,
    pub val_fraction: f64,
    pub test_fraction: f64,
    pub ga_range: (f64, f64),
    pub navigator_voxel_mm: (f64, f64),
    pub research_voxel_mm: f64,
    /// Fraction of phantoms with fully random tissue intensities.
    pub random_contrast_fraction: f64,
    /// Fraction of phantoms with an asymmetric lesion (5–20 mm).
    pub lesion_fraction: f64,
    /// How widely anatomy varies. [`AnatomyRange::Randomised`] also widens
    /// every navigator artefact's range (SNR, bias, spin-history band).
    pub anatomy: AnatomyRange,
    /// The phantom family. [`Family::Harmonic`] has its own anatomy and
    /// contrast models and no lesions: `random_contrast_fraction`,
    /// `lesion_fraction` and `anatomy` do not apply to it.
    pub family: Family,
}

impl Default for DatasetSpec {
    fn default() -> Self {
        Self {
            n: 100,
            seed: 0,
            research_fraction: 0.3,
            val_fraction: 0.1,
            test_fraction: 0.1,
            ga_range: (GA_MIN, GA_MAX),
            navigator_voxel_mm: (4.0, 6.0),
            research_voxel_mm: 3.0,
            random_contrast_fraction: 0.1,
            lesion_fraction: 0.0,
            anatomy: AnatomyRange::Typical,
            family: Family::Procedural,
        }
    }
}

impl DatasetSpec {
    pub fn validate(&self) -> Result<(), SimError> {
        use crate::check_range as r;
        if self.n == 0 || self.n > 10_000_000 {
            return Err(SimError::param("n", format!("{} not in 1..=10^7", self.n)));
        }
        r("research fraction", self.research_fraction, 0.0, 1.0)?;
        r("val fraction", self.val_fraction, 0.0, 1.0)?;
        r(
            "test fraction",
            self.test_fraction,
            0.0,
            1.0 - self.val_fraction,
        )?;
        r("GA min", self.ga_range.0, GA_MIN, GA_MAX)?;
        r("GA max", self.ga_range.1, self.ga_range.0, GA_MAX)?;
        r(
            "navigator voxel min (mm)",
            self.navigator_voxel_mm.0,
            1.0,
            10.0,
        )?;
        r(
            "navigator voxel max (mm)",
            self.navigator_voxel_mm.1,
            self.navigator_voxel_mm.0,
            10.0,
        )?;
        r("research voxel (mm)", self.research_voxel_mm, 1.0, 10.0)?;
        r(
            "random contrast fraction",
            self.random_contrast_fraction,
            0.0,
            1.0,
        )?;
        r("lesion fraction", self.lesion_fraction, 0.0, 1.0)?;
        if self.family == Family::Harmonic && self.lesion_fraction > 0.0 {
            return Err(SimError::param(
                "lesion fraction",
                "the harmonic family has no lesions",
            ));
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VolumeKind {
    Research,
    Navigator,
}

impl VolumeKind {
    pub fn name(self) -> &'static str {
        match self {
            VolumeKind::Research => "research",
            VolumeKind::Navigator => "navigator",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Split {
    Train,
    Val,
    Test,
}

impl Split {
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }
}

/// The split of every index: a seeded shuffle, the first ⌊n·test⌉ go to
/// test, the next ⌊n·val⌉ to val, the rest to train.
pub fn splits(spec: &DatasetSpec) -> Vec<Split> {
    let n = spec.n;
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by_key(|&i| mix64(spec.seed ^ mix64(i as u64 ^ 0x5350_4c49)));
    let n_test = (n as f64 * spec.test_fraction).round() as usize;
    let n_val = ((n as f64 * spec.val_fraction).round() as usize).min(n - n_test);
    let mut out = vec![Split::Train; n];
    for (rank, &i) in order.iter().enumerate() {
        out[i] = if rank < n_test {
            Split::Test
        } else if rank < n_test + n_val {
            Split::Val
        } else {
            Split::Train
        };
    }
    out
}

/// The rotation M = Dᵀ·R from the volume to the canonical frame (see the module docs).
pub fn volume_to_canonical(pose: &Pose, grid: &Grid) -> Rotation3<f64> {
    let d: Matrix3<f64> = grid.direction();
    Rotation3::from_matrix_unchecked(d.transpose() * pose.rotation.matrix())
}

/// Extrinsic x-y-z Euler angles (degrees) with M = Rz·Ry·Rx.
pub fn euler_xyz_deg(m: &Rotation3<f64>) -> [f64; 3] {
    let (x, y, z) = m.euler_angles();
    [x.to_degrees(), y.to_degrees(), z.to_degrees()]
}

/// The inverse of [`euler_xyz_deg`].
pub fn rotation_from_euler_xyz_deg(a: [f64; 3]) -> Rotation3<f64> {
    Rotation3::from_euler_angles(a[0].to_radians(), a[1].to_radians(), a[2].to_radians())
}

/// One row of `poses.csv`.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleRecord {
    pub index: usize,
    pub frame_id: String,
    pub kind: VolumeKind,
    pub ga_weeks: f64,
    pub voxel_mm: f64,
    pub snr: f64,
    pub split: Split,
    pub phantom_seed: u64,
    pub pose: Pose,
    pub euler_deg: [f64; 3],
    pub t_voxel: Point3<f64>,
    pub contrast: ContrastMode,
    pub lesion_mm: f64,
    pub family: Family,
}

impl SampleRecord {
    pub fn csv_row(&self) -> String {
        let t = &self.pose.translation;
        let v = &self.t_voxel;
        format!(
            "{},{:.6},{:.6},{:.6},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.3},{:.4},{},{:.3},{},{},{},{:.2}",
            self.frame_id,
            self.euler_deg[0],
            self.euler_deg[1],
            self.euler_deg[2],
            t.x,
            t.y,
            t.z,
            v.x,
            v.y,
            v.z,
            self.ga_weeks,
            self.voxel_mm,
            self.kind.name(),
            self.snr,
            self.split.name(),
            self.phantom_seed,
            match (self.family, self.contrast) {
                (Family::Harmonic, _) => crate::harmonic::FAMILY_NAME,
                (_, ContrastMode::T2Star) => "t2star",
                (_, ContrastMode::Randomized) => "random",
            },
            self.lesion_mm
        )
    }
}

pub fn frame_id(index: usize) -> String {
    format!("sim{index:06}")
}

/// The previous-slice plane of a navigator: a standard orientation of the
/// head frame tilted by up to 15°, offset up to ±0.4 of the head half-width.
fn random_previous_slice(phantom: &Phantom, pose: &Pose, rng: &mut SimRng) -> Plane {
    let o = [
        Orientation::Sagittal,
        Orientation::Coronal,
        Orientation::Axial,
    ][(uniform(rng, 0.0, 3.0) as usize).min(2)];
    let tilt = random_tilt(rng, 15.0);
    let r = pose.rotation * tilt * o.rotation();
    let n: Vector3<f64> = r.matrix().column(2).into();
    let off = uniform(rng, -0.4, 0.4) * phantom.biometry.bpd_mm / 2.0;
    Plane::new(Pose::new(r, pose.translation + n * off))
}

/// Generates sample `index` of `spec` (no file I/O).
pub fn generate_sample(
    spec: &DatasetSpec,
    index: usize,
    split: Split,
) -> Result<(Acquisition, SampleRecord), SimError> {
    if spec.family == Family::Harmonic {
        return crate::harmonic::export::generate_sample(spec, index, split);
    }
    let mut rng = rng_from_seed(derive_seed(spec.seed, index as u64, 0));
    let ga = uniform(&mut rng, spec.ga_range.0, spec.ga_range.1);
    let options = PhantomOptions {
        contrast: if uniform(&mut rng, 0.0, 1.0) < spec.random_contrast_fraction {
            ContrastMode::Randomized
        } else {
            ContrastMode::T2Star
        },
        lesion: (uniform(&mut rng, 0.0, 1.0) < spec.lesion_fraction).then(|| LesionSpec {
            diameter_mm: uniform(&mut rng, 5.0, 20.0),
            kind: if uniform(&mut rng, 0.0, 1.0) < 0.5 {
                LesionKind::Cyst
            } else {
                LesionKind::Hemorrhage
            },
            side: None,
            beyond_hemisphere: false,
        }),
        sulci: true,
        anatomy: spec.anatomy,
    };
    let phantom_seed = derive_seed(spec.seed, index as u64, 1);
    let phantom = Phantom::sample_with(ga, phantom_seed, &options)?;
    // Rendered at the construction frame, labelled as the annotation rule
    // reads the rendered head (they differ only for randomised anatomy).
    let rendered_pose = phantom.random_pose(&mut rng);
    let pose = phantom.annotated_pose(&rendered_pose)?;
    let kind = if uniform(&mut rng, 0.0, 1.0) < spec.research_fraction {
        VolumeKind::Research
    } else {
        VolumeKind::Navigator
    };
    let (grid, artifacts, snr) = match kind {
        VolumeKind::Research => {
            let (axes, semi) = phantom.uterus_frame();
            let half: [f64; 3] = std::array::from_fn(|row| {
                (0..3)
                    .map(|c| (axes[(row, c)] * semi[c]).powi(2))
                    .sum::<f64>()
                    .sqrt()
            });
            let size = half.map(|h| (2.0 * h + 50.0).clamp(200.0, 400.0));
            let jitter = Vector3::new(normal(&mut rng), normal(&mut rng), normal(&mut rng)) * 10.0;
            let spec_fov = NavigatorSpec::new(phantom.uterus_centre() + jitter)
                .with_size_mm(size)
                .with_voxel_mm(spec.research_voxel_mm)
                .with_orientation(random_tilt(&mut rng, 15.0));
            let grid = spec_fov.grid()?;
            let snr = uniform(&mut rng, 20.0, 60.0);
            let magnitude = uniform(&mut rng, 0.0, 0.3);
            let bias = BiasField::random_for_grid(&mut rng, &grid, magnitude)?;
            (
                grid,
                ArtifactSpec {
                    snr: Some(snr),
                    bias: Some(bias),
                    ..ArtifactSpec::none()
                },
                snr,
            )
        }
        VolumeKind::Navigator => {
            let jitter = Vector3::new(normal(&mut rng), normal(&mut rng), normal(&mut rng)) * 8.0;
            let voxel = uniform(
                &mut rng,
                spec.navigator_voxel_mm.0,
                spec.navigator_voxel_mm.1,
            );
            let spec_fov = NavigatorSpec::new(Point3::from(pose.translation + jitter))
                .with_voxel_mm(voxel)
                .with_orientation(random_tilt(&mut rng, 20.0));
            let grid = spec_fov.grid()?;
            // Randomised anatomy comes with every artefact drawn over a wider range.
            let wide = spec.anatomy.is_randomised();
            let pick = |typical: (f64, f64), randomised: (f64, f64)| {
                if wide { randomised } else { typical }
            };
            let (lo, hi) = pick((6.0, 30.0), (4.0, 40.0));
            let snr = uniform(&mut rng, lo, hi);
            let (lo, hi) = pick((0.0, 0.5), (0.0, 0.8));
            let magnitude = uniform(&mut rng, lo, hi);
            let bias = BiasField::random_for_grid(&mut rng, &grid, magnitude)?;
            let spin = if uniform(&mut rng, 0.0, 1.0) < 0.8 {
                let plane = random_previous_slice(&phantom, &rendered_pose, &mut rng);
                let (lo, hi) = pick((2.5, 4.5), (2.0, 6.0));
                let thickness = uniform(&mut rng, lo, hi);
                let (lo, hi) = pick((0.3, 3.0), (0.15, 4.0));
                let dt = uniform(&mut rng, lo, hi);
                let (lo, hi) = pick((3.0, 5.0), (2.0, 5.0));
                let t1 = uniform(&mut rng, lo, hi);
                Some(SpinHistory::new(plane, thickness, dt, t1)?)
            } else {
                None
            };
            (
                grid,
                ArtifactSpec {
                    snr: Some(snr),
                    bias: Some(bias),
                    spin_history: spin,
                    ..ArtifactSpec::none()
                },
                snr,
            )
        }
    };
    let acq = acquire(
        &phantom,
        &rendered_pose,
        &grid,
        &artifacts,
        &RenderOptions::default(),
        derive_seed(spec.seed, index as u64, 2),
    )?;
    let m = volume_to_canonical(&pose, &grid);
    let record = SampleRecord {
        index,
        frame_id: frame_id(index),
        kind,
        ga_weeks: ga,
        voxel_mm: grid.spacing()[0],
        snr,
        split,
        phantom_seed,
        pose,
        euler_deg: euler_xyz_deg(&m),
        t_voxel: grid.world_to_voxel(Point3::from(pose.translation)),
        contrast: options.contrast,
        lesion_mm: options.lesion.map_or(0.0, |l| l.diameter_mm),
        family: Family::Procedural,
    };
    Ok((acq, record))
}

fn write_text(path: &Path, text: &str) -> Result<(), SimError> {
    let mut f = std::fs::File::create(path).map_err(|e| SimError::io(path, e))?;
    f.write_all(text.as_bytes())
        .map_err(|e| SimError::io(path, e))
}

/// Generates the whole dataset under `out` (in parallel on the rayon pool),
/// calling `progress` after each sample. Returns the records in index order.
pub fn write_dataset(
    spec: &DatasetSpec,
    out: &Path,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<SampleRecord>, SimError> {
    spec.validate()?;
    let images = out.join("images");
    let labels = out.join("labels");
    for d in [&images, &labels] {
        std::fs::create_dir_all(d).map_err(|e| SimError::io(d, e))?;
    }
    let split = splits(spec);
    let records: Vec<SampleRecord> = (0..spec.n)
        .into_par_iter()
        .map(|i| {
            let (acq, rec) = generate_sample(spec, i, split[i])?;
            nifti::write_volume(images.join(format!("{}.nii.gz", rec.frame_id)), &acq.volume)?;
            nifti::write_labels(
                labels.join(format!("{}.nii.gz", rec.frame_id)),
                &acq.labels,
                acq.volume.affine(),
            )?;
            progress();
            Ok(rec)
        })
        .collect::<Result<_, SimError>>()?;
    let table = |filter: Option<Split>| {
        let mut s = String::from(CSV_HEADER);
        s.push('\n');
        for r in records
            .iter()
            .filter(|r| filter.is_none_or(|f| r.split == f))
        {
            s.push_str(&r.csv_row());
            s.push('\n');
        }
        s
    };
    write_text(&out.join("poses.csv"), &table(None))?;
    for sp in [Split::Train, Split::Val, Split::Test] {
        write_text(&out.join(format!("{}.csv", sp.name())), &table(Some(sp)))?;
    }
    let procedural = spec.family == Family::Procedural;
    let manifest = serde_json::json!({
        "generator": concat!("e3pose-sim ", env!("CARGO_PKG_VERSION")),
        "family": spec.family.name(),
        "n": spec.n,
        "seed": spec.seed,
        "research_fraction": spec.research_fraction,
        "val_fraction": spec.val_fraction,
        "test_fraction": spec.test_fraction,
        "ga_range_weeks": [spec.ga_range.0, spec.ga_range.1],
        "navigator_voxel_mm": [spec.navigator_voxel_mm.0, spec.navigator_voxel_mm.1],
        "research_voxel_mm": spec.research_voxel_mm,
        "random_contrast_fraction": procedural.then_some(spec.random_contrast_fraction),
        "lesion_fraction": procedural.then_some(spec.lesion_fraction),
        "anatomy": procedural.then_some(match spec.anatomy {
            AnatomyRange::Typical => "typical",
            AnatomyRange::Randomised => "randomised",
            AnatomyRange::RandomisedRigidNeck => "randomised-rigid-neck",
        }),
        "labels": {"0": "background", "1": "brain", "2": "eyes"},
        "csv_columns": CSV_HEADER,
        "rotation": "rot_x, rot_y, rot_z: degrees, M = Rz(rot_z) Ry(rot_y) Rx(rot_x) (extrinsic xyz, scipy Rotation.from_euler('xyz', ..., degrees=True)); M = D^T R: columns = head axes e_x (L->R), e_y (P->A), e_z (I->S) along the stored array's voxel axes i, j, k",
        "translation": "t_lps_*: brain centre of mass in world LPS mm (NIfTI files are RAS on disk: x_ras = -x_lps, y_ras = -y_lps); t_vox_*: the same point in voxel indices",
    });
    write_text(
        &out.join("dataset.json"),
        &serde_json::to_string_pretty(&manifest).unwrap_or_default(),
    )?;
    Ok(records)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Unit;

    #[test]
    fn euler_convention_is_extrinsic_xyz() {
        let (a, b, c) = (25.0f64, -40.0f64, 110.0f64);
        let rx = Rotation3::from_axis_angle(&Vector3::x_axis(), a.to_radians());
        let ry = Rotation3::from_axis_angle(&Vector3::y_axis(), b.to_radians());
        let rz = Rotation3::from_axis_angle(&Vector3::z_axis(), c.to_radians());
        let m = rotation_from_euler_xyz_deg([a, b, c]);
        assert!((m.matrix() - (rz * ry * rx).matrix()).norm() < 1e-12);
        let back = euler_xyz_deg(&m);
        assert!(
            (back[0] - a).abs() < 1e-9 && (back[1] - b).abs() < 1e-9 && (back[2] - c).abs() < 1e-9
        );
        let r = Rotation3::from_axis_angle(&Unit::new_normalize(Vector3::new(1.0, -2.0, 0.5)), 2.5);
        assert!(
            (rotation_from_euler_xyz_deg(euler_xyz_deg(&r)).matrix() - r.matrix()).norm() < 1e-9
        );
    }

    #[test]
    fn splits_have_exact_sizes() {
        let spec = DatasetSpec {
            n: 50,
            seed: 3,
            ..DatasetSpec::default()
        };
        let s = splits(&spec);
        assert_eq!(s.iter().filter(|x| **x == Split::Test).count(), 5);
        assert_eq!(s.iter().filter(|x| **x == Split::Val).count(), 5);
        assert_eq!(s.iter().filter(|x| **x == Split::Train).count(), 40);
        assert_eq!(s, splits(&spec));
        assert!(
            DatasetSpec {
                n: 0,
                ..DatasetSpec::default()
            }
            .validate()
            .is_err()
        );
        assert!(
            DatasetSpec {
                val_fraction: 0.6,
                test_fraction: 0.6,
                ..DatasetSpec::default()
            }
            .validate()
            .is_err()
        );
    }
}

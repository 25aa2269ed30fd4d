//! Dataset samples of the harmonic family, in the layout of [`crate::dataset`].
//!
//! Sample `i` depends only on (seed, i), as for the first family, but through
//! its own seed streams (a family salt), so the two families never share a
//! random draw. Navigators: a 324×324×120 mm box centred within 12 mm of the
//! head origin and tilted up to 20°, Rician noise at an SNR log-uniform in
//! 6–30, a cubic bias field (coefficients up to 0.05–0.5), and in 80 % of them
//! the spin-history band of a previous slice (a sagittal, coronal or axial
//! plane of the head tilted up to 20° and offset up to 0.4 of the half BPD;
//! 2.5–4.5 mm thick, 0.3–3 s before, T1 3–5 s). A navigator whose label map
//! has no eye voxel (at 6 mm a 20-week globe, 9 mm across, can be split
//! between voxels so that no voxel is mostly eye) or no brain voxel is drawn
//! again with a new field of view and artefacts, up to 8 times, so that every
//! exported navigator has both. Research volumes: the whole uterus at the
//! research voxel size, SNR 20–60, bias up to 0.3.

use e3pose_core::{Grid, Orientation, Plane, Pose};
use nalgebra::{Point3, Vector3};

use super::{HarmonicPhantom, LABEL_BRAIN, LABEL_EYES};
use crate::SimError;
use crate::acquisition::{Acquisition, NavigatorSpec, RenderOptions, acquire_scene};
use crate::artifacts::{ArtifactSpec, BiasField, SpinHistory};
use crate::dataset::{
    DatasetSpec, Family, SampleRecord, Split, VolumeKind, euler_xyz_deg, frame_id,
    volume_to_canonical,
};
use crate::phantom::ContrastMode;
use crate::rng::{SimRng, derive_seed, normal, random_tilt, rng_from_seed, uniform, unit_vector};

/// Mixed into the dataset seed so that this family's streams are its own.
const FAMILY_SALT: u64 = 0x4841_524d_4f4e_4943;

fn previous_slice(phantom: &HarmonicPhantom, pose: &Pose, rng: &mut SimRng) -> Plane {
    let o = [
        Orientation::Sagittal,
        Orientation::Coronal,
        Orientation::Axial,
    ][(uniform(rng, 0.0, 3.0) as usize).min(2)];
    let r = pose.rotation * random_tilt(rng, 20.0) * o.rotation();
    let n: Vector3<f64> = r.matrix().column(2).into();
    let off = uniform(rng, -0.4, 0.4) * phantom.growth.width_mm / 2.0;
    Plane::new(Pose::new(r, pose.translation + n * off))
}

/// The field of view and artefacts of one volume.
fn draw_acquisition(
    spec: &DatasetSpec,
    phantom: &HarmonicPhantom,
    pose: &Pose,
    kind: VolumeKind,
    rng: &mut SimRng,
) -> Result<(Grid, ArtifactSpec, f64), SimError> {
    Ok(match kind {
        VolumeKind::Research => {
            let half = phantom.uterus_half_extent();
            let size = [0, 1, 2].map(|a| (2.0 * half[a] + 40.0).clamp(200.0, 400.0));
            let jitter = Vector3::new(normal(rng), normal(rng), normal(rng)) * 8.0;
            let grid = NavigatorSpec::new(phantom.uterus_centre() + jitter)
                .with_size_mm(size)
                .with_voxel_mm(spec.research_voxel_mm)
                .with_orientation(random_tilt(rng, 15.0))
                .grid()?;
            let snr = uniform(rng, 20.0, 60.0);
            let magnitude = uniform(rng, 0.0, 0.3);
            let bias = BiasField::random_for_grid(rng, &grid, magnitude)?;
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
            let jitter = unit_vector(rng) * (12.0 * uniform(rng, 0.0, 1.0).cbrt());
            let voxel = uniform(rng, spec.navigator_voxel_mm.0, spec.navigator_voxel_mm.1);
            let grid = NavigatorSpec::new(Point3::from(pose.translation + jitter))
                .with_voxel_mm(voxel)
                .with_orientation(random_tilt(rng, 20.0))
                .grid()?;
            let snr = uniform(rng, 6f64.ln(), 30f64.ln()).exp();
            let magnitude = uniform(rng, 0.05, 0.5);
            let bias = BiasField::random_for_grid(rng, &grid, magnitude)?;
            let spin = if uniform(rng, 0.0, 1.0) < 0.8 {
                let plane = previous_slice(phantom, pose, rng);
                let thickness = uniform(rng, 2.5, 4.5);
                let dt = uniform(rng, 0.3, 3.0);
                let t1 = uniform(rng, 3.0, 5.0);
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
    })
}

/// Sample `index` of `spec` from the harmonic family (no file I/O).
pub fn generate_sample(
    spec: &DatasetSpec,
    index: usize,
    split: Split,
) -> Result<(Acquisition, SampleRecord), SimError> {
    let seed = spec.seed ^ FAMILY_SALT;
    let mut rng = rng_from_seed(derive_seed(seed, index as u64, 0));
    let ga = uniform(&mut rng, spec.ga_range.0, spec.ga_range.1);
    let phantom_seed = derive_seed(seed, index as u64, 1);
    let phantom = HarmonicPhantom::sample(ga, phantom_seed)?;
    let pose = phantom.random_pose(&mut rng);
    let kind = if uniform(&mut rng, 0.0, 1.0) < spec.research_fraction {
        VolumeKind::Research
    } else {
        VolumeKind::Navigator
    };
    // A navigator whose label map lost an eye (a small globe split across
    // 6 mm voxels) or the brain gets a new field of view, up to 8 times.
    let mut attempt = 0;
    let (acq, grid, snr) = loop {
        let (grid, artifacts, snr) = draw_acquisition(spec, &phantom, &pose, kind, &mut rng)?;
        let acq = acquire_scene(
            &phantom,
            &pose,
            &grid,
            &artifacts,
            &RenderOptions::default(),
            derive_seed(seed, index as u64, 2),
        )?;
        attempt += 1;
        let has = |l: u8| acq.labels.iter().any(|&v| v == l);
        if kind == VolumeKind::Research || attempt >= 8 || (has(LABEL_BRAIN) && has(LABEL_EYES)) {
            break (acq, grid, snr);
        }
    };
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
        contrast: ContrastMode::T2Star,
        lesion_mm: 0.0,
        family: Family::Harmonic,
    };
    Ok((acq, record))
}

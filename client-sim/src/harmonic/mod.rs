//! The *harmonic* phantom family: a second, independently built fetal head
//! in a uterus, kept out of training and used as the cross-family test set.
//!
//! Nothing here is shared with [`crate::phantom`] (the procedural family):
//! the shape model, biometry, contrast, maternal background and texture are
//! all this module's own.
//!
//! - Shapes: every organ is a star-shaped surface, its radius
//!   r(u) = r_ell(u)·(1 + Σ c·Y) plus offsets and smooth bumps, with Y the
//!   real spherical harmonics of degrees 1–3 (`shape.rs`), tested by the
//!   sign of |q|/r(u) − 1 with a rigorous distance bound. No signed-distance
//!   primitives, no domain warp.
//! - Anatomy (`fetus.rs`): layered cranium (inner table, outer table, scalp)
//!   dented at the orbits; brain envelope inside a CSF layer of varying
//!   thickness with Sylvian clefts; two mirror-image hemispheres split by the
//!   interhemispheric fissure above and around the corpus callosum; lateral
//!   and third ventricles, thalami and basal ganglia; cerebellum below a
//!   tentorial CSF gap; brainstem through the foramen magnum; two globes
//!   with lenses and orbital fat in a crude facial mass (no nose, no mouth);
//!   neck, trunk (lungs, liver, stomach, spine) and limbs at a random neck
//!   flexion (±35°) and lateral bend (±25°).
//! - Sizes ([`growth`]): INTERGROWTH-21st head circumference and BPD.
//! - Uterus and mother (`womb.rs`): star-shaped cavity, myometrium and a cos²
//!   placental cap; an elliptic maternal trunk with fat and muscle layers,
//!   spine and viscera thresholded from a random plane-wave field.
//! - Contrast ([`contrast`]): per-tissue intensity ranges drawn per volume,
//!   then one random gamma; multiplicative plane-wave texture (`field.rs`).
//!
//! The head frame follows the project's conventions: origin at the brain
//! centre of mass (measured numerically on the final labels), e_x left→right,
//! e_y posterior→anterior, e_z inferior→superior, and the eyes' midpoint on
//! the mid-sagittal plane 25° below e_y, so that the E(3)-Pose annotation
//! rule applied to the label map gives back the pose. Labels are 0
//! background, 1 brain, 2 eyes. Rendering goes through
//! [`crate::acquisition::render_scene`] (the same PSF integration, noise,
//! bias and spin-history code as the first family).

pub mod contrast;
pub mod export;
mod fetus;
mod field;
pub mod growth;
pub mod preview;
mod shape;
mod womb;

pub use contrast::{Contrast, LABEL_BACKGROUND, LABEL_BRAIN, LABEL_EYES, Tissue};
pub use fetus::EYE_DEPRESSION_DEG;
pub use growth::Growth;

use e3pose_core::Pose;
use nalgebra::{Point3, Vector3};

use crate::SimError;
use crate::acquisition::Scene;
use crate::rng::{SimRng, derive_seed, normal, rng_from_seed, uniform, uniform_rotation};
use field::Waves;

/// The family's name on the command line and in dataset manifests.
pub const FAMILY_NAME: &str = "harmonic";

/// One fetus of the harmonic family in its uterus.
#[derive(Debug, Clone)]
pub struct HarmonicPhantom {
    pub growth: Growth,
    pub contrast: Contrast,
    pub seed: u64,
    fetus: fetus::Fetus,
    womb: womb::Womb,
    tex_fetal: Waves,
    tex_mother: Waves,
    rest_pose: Pose,
}

/// Per-voxel texture values, evaluated lazily by the renderer.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct HarmonicCache {
    fetal: Option<f64>,
    mother: Option<f64>,
}

impl HarmonicPhantom {
    /// A random phantom at gestational age `ga_weeks` (18–38), fully determined by `seed`.
    pub fn sample(ga_weeks: f64, seed: u64) -> Result<HarmonicPhantom, SimError> {
        let mut rng = rng_from_seed(derive_seed(seed, 0, 0x4841_524d));
        let growth = Growth::sample(ga_weeks, &mut rng)?;
        let fetus = fetus::Fetus::build(growth, &mut rng);
        let womb = womb::Womb::build(ga_weeks, &mut rng);
        let contrast = Contrast::sample(&mut rng);
        let tex_fetal = Waves::new(&mut rng, 10, (8.0, 25.0), 0.45);
        let tex_mother = Waves::new(&mut rng, 10, (10.0, 40.0), 0.45);
        let mut p = HarmonicPhantom {
            growth,
            contrast,
            seed,
            fetus,
            womb,
            tex_fetal,
            tex_mother,
            rest_pose: Pose::identity(),
        };
        p.rest_pose = p.random_pose(&mut rng);
        Ok(p)
    }

    /// The pose drawn with the phantom.
    pub fn rest_pose(&self) -> Pose {
        self.rest_pose
    }

    /// A random head pose: orientation uniform on SO(3); the head placed
    /// inside the amniotic cavity on the side away from where the trunk points,
    /// so that the trunk lies towards the cavity's centre.
    pub fn random_pose(&self, rng: &mut SimRng) -> Pose {
        let r = uniform_rotation(rng);
        let b = r * self.fetus.body_direction_head();
        let room = self.womb.cavity_radius_towards(&(-b)) - (0.55 * self.growth.length_mm + 6.0);
        let lambda = uniform(rng, 0.2, 0.85) * room.max(0.0);
        let side = Vector3::new(normal(rng), normal(rng), normal(rng)) * 6.0;
        let side = side - b * side.dot(&b);
        let t = self.womb.centre() - b * lambda + side;
        Pose::new(r, t)
    }

    /// The tissue at a world point for a head at a pose given as its inverse
    /// (world→head), with a lower bound (mm) of the distance to the nearest
    /// interface.
    #[inline]
    pub fn classify(&self, world: &Point3<f64>, head_from_world: &Pose) -> (Tissue, f64) {
        let mut m = f64::INFINITY;
        let c = head_from_world.apply_point(world).coords + self.fetus.com;
        if let Some(t) = self.fetus.head_tissue(&c, &mut m) {
            return (t, m);
        }
        let t = match self.womb.region(&world.coords, &mut m) {
            womb::Region::Fluid => self
                .fetus
                .body_tissue(&c, &mut m)
                .unwrap_or(Tissue::Amniotic),
            womb::Region::Tissue(t) => t,
        };
        (t, m)
    }

    /// The tissue at a head-frame point of the fetus alone (no mother).
    pub fn fetal_tissue(&self, head: &Point3<f64>) -> Option<Tissue> {
        let mut m = f64::INFINITY;
        let c = head.coords + self.fetus.com;
        self.fetus
            .head_tissue(&c, &mut m)
            .or_else(|| self.fetus.body_tissue(&c, &mut m))
    }

    /// Noise-free signal of a tissue at a point.
    pub fn signal(&self, tissue: Tissue, world: &Point3<f64>, head_from_world: &Pose) -> f64 {
        self.signal_cached(
            tissue,
            world,
            head_from_world,
            &mut HarmonicCache::default(),
        )
    }

    #[inline]
    fn signal_cached(
        &self,
        tissue: Tissue,
        centre: &Point3<f64>,
        head_from_world: &Pose,
        cache: &mut HarmonicCache,
    ) -> f64 {
        if tissue == Tissue::Air {
            return 0.0;
        }
        let f = if tissue.is_fetal() {
            *cache.fetal.get_or_insert_with(|| {
                self.tex_fetal
                    .at(&head_from_world.apply_point(centre).coords)
            })
        } else {
            *cache
                .mother
                .get_or_insert_with(|| self.tex_mother.at(&centre.coords))
        };
        self.contrast.signal(tissue, f)
    }

    /// Eye centres in the head frame, [left, right].
    pub fn eye_centres(&self) -> [Point3<f64>; 2] {
        let e = self.fetus.eye_centres_head();
        [Point3::from(e[0]), Point3::from(e[1])]
    }

    pub fn eye_radius_mm(&self) -> f64 {
        self.fetus.eye_radius()
    }

    /// Cerebellum centre in the head frame.
    pub fn cerebellum_centre(&self) -> Point3<f64> {
        Point3::from(self.fetus.cerebellum_centre_head())
    }

    /// Radius of a sphere about the head origin that contains the head.
    pub fn head_radius_mm(&self) -> f64 {
        self.fetus.head_radius()
    }

    /// Unit direction (head frame) from the head origin to the trunk.
    pub fn body_direction(&self) -> Vector3<f64> {
        self.fetus.body_direction_head()
    }

    /// Centre of the uterine cavity (world).
    pub fn uterus_centre(&self) -> Point3<f64> {
        Point3::from(self.womb.centre())
    }

    /// World-axis half extent of the uterus (mm).
    pub fn uterus_half_extent(&self) -> Vector3<f64> {
        self.womb.half_extent()
    }
}

impl Scene for HarmonicPhantom {
    type Tissue = Tissue;
    type Cache = HarmonicCache;

    #[inline]
    fn tissue_at(&self, world: &Point3<f64>, head_from_world: &Pose) -> (Tissue, f64) {
        self.classify(world, head_from_world)
    }

    #[inline]
    fn label_of(&self, tissue: Tissue) -> u8 {
        tissue.label()
    }

    #[inline]
    fn signal_of(
        &self,
        tissue: Tissue,
        centre: &Point3<f64>,
        head_from_world: &Pose,
        cache: &mut HarmonicCache,
    ) -> f64 {
        self.signal_cached(tissue, centre, head_from_world, cache)
    }

    #[inline]
    fn head_distance(&self, world: &Point3<f64>, head_from_world: &Pose) -> f64 {
        self.fetus
            .head_sphere_distance(&head_from_world.apply_point(world).coords)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acquisition::{NavigatorSpec, RenderOptions, Rendered, render_scene};
    use crate::annotation::annotate_labels;
    use e3pose_core::metrics::rotation_error;
    use e3pose_core::{Grid, Mask};

    fn render_labels(p: &HarmonicPhantom, pose: &Pose, voxel: f64) -> (Rendered, Grid) {
        let size = 2.0 * p.head_radius_mm() + 10.0;
        let tilt = crate::rng::random_tilt(&mut rng_from_seed(p.seed), 30.0);
        let grid = NavigatorSpec::new(Point3::from(pose.translation))
            .with_size_mm([size; 3])
            .with_voxel_mm(voxel)
            .with_orientation(tilt)
            .grid()
            .expect("grid");
        let r = render_scene(p, pose, &grid, &RenderOptions::default(), None).expect("render");
        (r, grid)
    }

    #[test]
    fn head_frame_follows_the_conventions() {
        for (ga, seed) in [(20.0, 1u64), (37.5, 3)] {
            let p = HarmonicPhantom::sample(ga, seed).expect("phantom");
            let pose = p.rest_pose();
            let (r, grid) = render_labels(&p, &pose, 2.0);
            let brain = Mask::from_labels(&r.labels, LABEL_BRAIN);
            let com = brain.centre_of_mass_world(&grid).expect("brain");
            let dt = (com.coords - pose.translation).norm();
            assert!(
                dt < 2.0,
                "GA {ga}: brain CoM {dt:.2} mm from the head origin"
            );
            let a = annotate_labels(&r.labels, &grid).expect("annotates");
            let err = rotation_error(&a.pose.rotation, &pose.rotation).to_degrees();
            assert!(err < 4.0, "GA {ga}: annotation rule {err:.2}° off");
            // the eyes: on either side of the mid-sagittal plane, 25° below e_y
            let [l, rr] = p.eye_centres();
            let mid = (l.coords + rr.coords) / 2.0;
            // (the brain is a little asymmetric: its centre of mass is off the midline by a fraction of a mm)
            assert!(
                mid.x.abs() < 1.0 && l.x < 0.0 && rr.x > 0.0,
                "eyes {l} {rr}"
            );
            assert!(((rr - l) - Vector3::x() * (rr.x - l.x)).norm() < 1e-9);
            let dep = (-mid.z).atan2(mid.y).to_degrees();
            assert!((dep - EYE_DEPRESSION_DEG).abs() < 1e-6, "depression {dep}");
            assert!(mid.y > 0.25 * p.growth.length_mm);
        }
    }

    #[test]
    fn anatomy_sits_where_it_belongs() {
        for (ga, seed) in [(21.0, 11u64), (34.0, 12)] {
            let p = HarmonicPhantom::sample(ga, seed).expect("phantom");
            let t = |x: f64, y: f64, z: f64| p.fetal_tissue(&Point3::new(x, y, z));
            // the head origin is in the brain, the eye centres in the globes
            assert_eq!(t(0.0, 0.0, 0.0).map(Tissue::label), Some(LABEL_BRAIN));
            let [l, r] = p.eye_centres();
            assert_eq!(p.fetal_tissue(&l), Some(Tissue::Vitreous));
            assert_eq!(p.fetal_tissue(&r), Some(Tissue::Vitreous));
            assert!(l.y > 0.0 && l.z < 0.0, "eyes anterior and below: {l}");
            // cerebellum behind and below the origin
            let c = p.cerebellum_centre();
            assert!(c.y < 0.0 && c.z < 0.0, "cerebellum at {c}");
            assert_eq!(p.fetal_tissue(&c), Some(Tissue::Cerebellum));
            // going up beside the midline (the sagittal suture has no bone):
            // brain, CSF, skull, scalp, outside
            let x = 0.12 * p.growth.width_mm;
            let mut seen = Vec::new();
            for k in 0..1200 {
                let tissue = t(x, 0.0, k as f64 * 0.1);
                if seen.last() != Some(&tissue) {
                    seen.push(tissue);
                }
            }
            let skull = seen.iter().position(|x| *x == Some(Tissue::Skull));
            let csf = seen.iter().position(|x| *x == Some(Tissue::Csf));
            let skin = seen.iter().rposition(|x| *x == Some(Tissue::Skin));
            assert!(csf < skull && skull < skin, "{seen:?}");
            assert_eq!(seen.last(), Some(&None));
            // the trunk hangs below the head
            assert!(p.body_direction().z < 0.0, "body {}", p.body_direction());
            assert!(p.head_radius_mm() > 0.5 * p.growth.length_mm);
        }
    }

    #[test]
    fn phantoms_are_determined_by_their_seed() {
        let a = HarmonicPhantom::sample(27.0, 42).expect("phantom");
        let b = HarmonicPhantom::sample(27.0, 42).expect("phantom");
        let c = HarmonicPhantom::sample(27.0, 43).expect("phantom");
        assert_eq!(a.rest_pose(), b.rest_pose());
        assert_ne!(a.rest_pose(), c.rest_pose());
        let inv = a.rest_pose().inverse();
        let mut rng = rng_from_seed(1);
        let o = a.rest_pose().translation;
        let mut differ = 0;
        for _ in 0..400 {
            let w =
                Point3::from(o + crate::rng::unit_vector(&mut rng) * uniform(&mut rng, 0.0, 120.0));
            let (ta, ma) = a.classify(&w, &inv);
            let (tb, mb) = b.classify(&w, &inv);
            assert_eq!((ta, ma), (tb, mb));
            assert_eq!(a.signal(ta, &w, &inv), b.signal(tb, &w, &inv));
            differ += usize::from(c.classify(&w, &inv).0 != ta);
        }
        assert!(
            differ > 20,
            "another seed, another phantom ({differ} of 400 points differ)"
        );
    }

    #[test]
    fn every_navigator_has_brain_and_eyes() {
        use crate::dataset::{DatasetSpec, Family, Split, generate_sample};
        let spec = DatasetSpec {
            n: 6,
            seed: 17,
            research_fraction: 0.0,
            ga_range: (20.0, 38.0),
            navigator_voxel_mm: (6.0, 6.0),
            family: Family::Harmonic,
            ..DatasetSpec::default()
        };
        for i in 0..spec.n {
            let (acq, rec) = generate_sample(&spec, i, Split::Test).expect("sample");
            let count = |l: u8| acq.labels.iter().filter(|&&v| v == l).count();
            assert!(
                count(LABEL_BRAIN) > 50,
                "{}: brain {}",
                rec.frame_id,
                count(LABEL_BRAIN)
            );
            assert!(count(LABEL_EYES) > 0, "{}: no eye voxels", rec.frame_id);
            assert_eq!(acq.volume.dims(), [54, 54, 20]);
            assert!(acq.noise_sigma > 0.0);
            // the record's pose is the acquisition's, and its origin lies in the box
            assert_eq!(rec.pose, acq.pose);
            assert!(
                (0..3)
                    .all(|a| rec.t_voxel[a] > 0.0 && rec.t_voxel[a] < acq.volume.dims()[a] as f64)
            );
        }
    }
}

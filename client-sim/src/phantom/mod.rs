//! A procedural fetal head in a uterus, described analytically.
//!
//! [`Phantom::sample`] draws one fetus (biometry from gestational age plus
//! random shape variation), a placenta, uterus and mother, and per-tissue
//! intensities. Nothing is voxelised: [`Phantom::classify`] answers "which
//! tissue is at this world point for this head pose", so the phantom can be
//! sampled at any resolution and any pose without resampling artifacts.
//!
//! The fetus (brain, CSF, skull, scalp, eyes, face, neck, body and limbs)
//! moves rigidly with the head pose; the mother, uterus, placenta and
//! amniotic fluid stay fixed in the world. Where the fetal head and the
//! uterus overlap the head wins, so labels always match the head pose; the
//! fetal body is clipped to the amniotic cavity.

mod biometry;
mod contrast;
mod fetus;
mod mother;

pub use biometry::{Biometry, GA_MAX, GA_MIN, mean_bpd_mm, mean_tcd_mm};
pub use contrast::{
    ALL_TISSUES, Contrast, ContrastMode, LABEL_BACKGROUND, LABEL_BRAIN, LABEL_EYES, N_TISSUES,
    Tissue,
};
pub use fetus::EYE_DEPRESSION_DEG;
use fetus::Variation;

use e3pose_core::Pose;
use nalgebra::{Matrix3, Point3, Rotation3, Unit, Vector3};

use crate::SimError;
use crate::rng::{SimRng, derive_seed, rng_from_seed, uniform, unit_vector};
use crate::sdf::fbm2;

/// Which hemisphere a lesion is placed in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    Left,
    Right,
}

/// The appearance of a lesion.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LesionKind {
    /// Fluid-filled (bright, like CSF).
    #[default]
    Cyst,
    /// Haemorrhage (dark on T2*).
    Hemorrhage,
}

/// An asymmetric brain lesion, for sensitivity studies. It lies in the
/// cerebral white matter of one hemisphere, changes intensities only (it stays
/// labelled brain, so the brain centre of mass and the pose are unchanged).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LesionSpec {
    pub diameter_mm: f64,
    pub kind: LesionKind,
    /// `None`: either side at random.
    pub side: Option<Side>,
    /// `false` (the training data's rule): the radius is capped at 0.4 of the
    /// cerebrum's half-width, so the lesion stays inside one hemisphere.
    /// `true`: capped at 0.9 of the cerebrum's antero-posterior semi-axis
    /// instead, so a large lesion (sensitivity studies go to 70 mm) keeps
    /// its size and crosses the midline; its centre stays in one hemisphere.
    pub beyond_hemisphere: bool,
}

/// Options of [`Phantom::sample_with`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhantomOptions {
    pub contrast: ContrastMode,
    pub lesion: Option<LesionSpec>,
    /// Cortical folding (sulci), which deepens from 22 weeks on.
    pub sulci: bool,
    pub anatomy: AnatomyRange,
}

/// How widely a phantom's anatomy varies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AnatomyRange {
    /// The typical fetus: biometry from gestational age, modest shape jitter,
    /// a face, the body flexed forward within −10°…35°.
    #[default]
    Typical,
    /// Domain randomisation: brain aspect and frontal/occipital shape,
    /// cerebellum size and position, skull, scalp and CSF thickness, eye
    /// separation, depression (25° ± 8°) and distance, face present or not,
    /// cortex folded or smooth; an articulated neck (flexion/extension ±60°,
    /// rotation ±45°, lateral bend ±30°); sometimes a hand on the head or the
    /// cord looped past it; a random smooth deformation of the whole scene.
    Randomised,
    /// [`AnatomyRange::Randomised`] with the typical fetus's neck (flexed
    /// forward −10°…35°, no rotation or bend): the neck ablation of the
    /// randomisation. Every other draw is the same as `Randomised`'s.
    RandomisedRigidNeck,
}

impl AnatomyRange {
    /// Whether anatomy (and every artefact range) is domain-randomised.
    pub fn is_randomised(self) -> bool {
        !matches!(self, AnatomyRange::Typical)
    }
}

impl Default for PhantomOptions {
    fn default() -> Self {
        Self {
            contrast: ContrastMode::T2Star,
            lesion: None,
            sulci: true,
            anatomy: AnatomyRange::Typical,
        }
    }
}

/// What the phantom holds at one point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointSample {
    pub tissue: Tissue,
    /// A conservative estimate (mm) of the distance to the nearest tissue
    /// interface: the tissue is the same within this radius.
    pub margin_mm: f64,
}

/// Texture values (about −1..1) at a point: fetal (head-frame), maternal
/// (world) and the maternal bowel pattern.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Texture {
    pub fetal: f64,
    pub maternal: f64,
    pub bowel: f64,
}

/// Lazily evaluated [`Texture`] fields of one voxel.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TextureCache {
    pub fetal: Option<f64>,
    pub maternal: Option<f64>,
    pub bowel: Option<f64>,
}

/// One simulated fetus in its uterus.
#[derive(Debug, Clone)]
pub struct Phantom {
    pub biometry: Biometry,
    pub options: PhantomOptions,
    pub contrast: Contrast,
    pub seed: u64,
    fetus: fetus::Fetus,
    mother: mother::Mother,
    rest_pose: Pose,
    tex_seed: u32,
    /// Random orientation of the texture lattice (no axis-aligned pattern).
    tex_rot: Rotation3<f64>,
    deformation: Option<Deformation>,
}

/// A smooth random deformation of the fetus (head frame), a few millimetres
/// over several centimetres: a sum of plane waves, less its value and its
/// rotation at the head origin, so the head frame (brain centre of mass and
/// axes) stays where the pose says it is, to first order.
#[derive(Debug, Clone)]
struct Deformation {
    waves: Vec<(Vector3<f64>, Vector3<f64>, f64)>,
    offset: Vector3<f64>,
    rotation: Matrix3<f64>,
    /// Upper bound of the displacement's Lipschitz constant.
    lipschitz: f64,
}

impl Deformation {
    fn draw(rng: &mut SimRng) -> Deformation {
        let waves: Vec<_> = (0..3)
            .map(|_| {
                // Long waves: over the brain the field is nearly affine, so less
                // its rotation it stretches the head without moving its axes.
                let wavelength = uniform(rng, 100.0, 200.0);
                let k = unit_vector(rng) * (std::f64::consts::TAU / wavelength);
                let a = unit_vector(rng) * uniform(rng, 0.5, 2.0);
                (a, k, uniform(rng, 0.0, std::f64::consts::TAU))
            })
            .collect();
        let offset = waves.iter().map(|(a, _, ph)| a * ph.sin()).sum();
        let jacobian: Matrix3<f64> = waves
            .iter()
            .map(|(a, k, ph)| a * k.transpose() * ph.cos())
            .sum();
        let rotation = (jacobian - jacobian.transpose()) / 2.0;
        let lipschitz = waves
            .iter()
            .map(|(a, k, _)| a.norm() * k.norm())
            .sum::<f64>()
            + rotation.norm();
        Deformation {
            waves,
            offset,
            rotation,
            lipschitz,
        }
    }

    #[inline]
    fn apply(&self, h: &Vector3<f64>) -> Vector3<f64> {
        let mut d = -self.offset - self.rotation * h;
        for (a, k, ph) in &self.waves {
            d += a * (k.dot(h) + ph).sin();
        }
        h + d
    }
}

impl Phantom {
    /// A random phantom at gestational age `ga_weeks` (18–38), fully
    /// determined by `seed`, with default options.
    pub fn sample(ga_weeks: f64, seed: u64) -> Result<Phantom, SimError> {
        Self::sample_with(ga_weeks, seed, &PhantomOptions::default())
    }

    pub fn sample_with(
        ga_weeks: f64,
        seed: u64,
        options: &PhantomOptions,
    ) -> Result<Phantom, SimError> {
        if let Some(l) = &options.lesion {
            crate::check_range("lesion diameter (mm)", l.diameter_mm, 0.5, 80.0)?;
        }
        let mut rng = rng_from_seed(derive_seed(seed, 0, 0x5048_414e));
        let biometry = Biometry::sample(ga_weeks, &mut rng)?;
        let variation = options.anatomy.is_randomised().then(|| {
            let mut v = Variation::draw(&mut rng_from_seed(derive_seed(seed, 0, 0x5641_5259)));
            v.articulated_neck = options.anatomy != AnatomyRange::RandomisedRigidNeck;
            v
        });
        let fetus = fetus::Fetus::build(
            biometry,
            options.lesion.as_ref(),
            options.sulci,
            variation.as_ref(),
            &mut rng,
        );
        let mother = mother::Mother::build(ga_weeks, &mut rng);
        let mut contrast = Contrast::sample(options.contrast, &mut rng);
        if let (Some(l), ContrastMode::T2Star) = (&options.lesion, options.contrast) {
            contrast.set(Tissue::Lesion, fetus::lesion_intensity(l.kind));
        }
        if let Some(v) = &variation {
            contrast.set_cord(v.cord_signal);
        }
        let tex_seed = rand::RngExt::random(&mut rng);
        let tex_rot = crate::rng::uniform_rotation(&mut rng);
        let deformation = options
            .anatomy
            .is_randomised()
            .then(|| Deformation::draw(&mut rng_from_seed(derive_seed(seed, 0, 0x4445_464f))));
        let mut p = Phantom {
            biometry,
            options: *options,
            contrast,
            seed,
            fetus,
            mother,
            rest_pose: Pose::identity(),
            tex_seed,
            tex_rot,
            deformation,
        };
        p.rest_pose = p.random_pose(&mut rng);
        Ok(p)
    }

    /// A plausible head pose drawn with the phantom: the head inside the
    /// amniotic cavity, the body towards the cavity centre, roll uniform.
    pub fn rest_pose(&self) -> Pose {
        self.rest_pose
    }

    /// A random head pose inside the cavity. The head position is uniform in
    /// direction from the cavity centre, so orientations cover SO(3) evenly.
    pub fn random_pose(&self, rng: &mut SimRng) -> Pose {
        let clearance = 0.55 * self.biometry.ofd_mm + 5.0;
        let dir = unit_vector(rng);
        let s = uniform(rng, 0.0, 1.0).cbrt() * uniform(rng, 0.5, 1.0);
        let t = self.mother.point_in_cavity(&dir, s, clearance);
        // body towards the centre, perturbed
        let to_centre = self.mother.uterus_c - t.coords;
        let w = if to_centre.norm() > 10.0 {
            (to_centre.normalize() + unit_vector(rng) * 0.5).normalize()
        } else {
            unit_vector(rng)
        };
        let b = self.fetus.body_direction_head();
        let align = Rotation3::rotation_between(&b, &w).unwrap_or_else(|| {
            // b and w opposite: half-turn about any axis orthogonal to b
            let ortho = b
                .cross(&Vector3::x())
                .try_normalize(1e-9)
                .unwrap_or_else(|| b.cross(&Vector3::y()).normalize());
            Rotation3::from_axis_angle(&Unit::new_normalize(ortho), std::f64::consts::PI)
        });
        let roll = Rotation3::from_axis_angle(
            &Unit::new_normalize(w),
            uniform(rng, 0.0, std::f64::consts::TAU),
        );
        Pose::new(roll * align, t.coords)
    }

    /// The tissue at a world point for a head at `pose`, given as its inverse
    /// (world→head), which callers compute once per volume.
    #[inline]
    pub fn classify(&self, world: &Point3<f64>, head_from_world: &Pose) -> PointSample {
        let mut margin = f64::INFINITY;
        let h = self.deformed(&head_from_world.apply_point(world).coords);
        // Distances in the undeformed fetus shrink by at most 1 + L in the world.
        let shrink = self.deformation.as_ref().map_or(1.0, |d| 1.0 + d.lipschitz);
        if let Some(t) = self.fetus.head_tissue(&h, &mut margin) {
            return PointSample {
                tissue: t,
                margin_mm: margin / shrink,
            };
        }
        margin /= shrink;
        let (cav, local) = self.mother.cavity_sdf(&world.coords);
        margin = margin.min(cav.abs());
        let tissue = if cav < 0.0 {
            match self.fetus.body_tissue(&h, &mut margin) {
                Some(t) => t,
                None => self.mother.intrauterine(&local, cav, &mut margin),
            }
        } else {
            self.mother.extrauterine(&world.coords, cav, &mut margin)
        };
        PointSample {
            tissue,
            margin_mm: margin,
        }
    }

    /// Signed distance (mm) from a world point to a sphere enclosing the fetal
    /// head (negative inside): cheap, for choosing where to sample finely.
    #[inline]
    pub fn head_sphere_distance(&self, world: &Point3<f64>, head_from_world: &Pose) -> f64 {
        self.fetus
            .head_sphere_distance(&head_from_world.apply_point(world).coords)
    }

    /// The tissue at a head-frame point of the fetus alone (no mother):
    /// `None` outside the fetus. For anatomy checks.
    pub fn fetal_tissue(&self, head: &Point3<f64>) -> Option<Tissue> {
        let mut m = f64::INFINITY;
        let h = self.deformed(&head.coords);
        self.fetus
            .head_tissue(&h, &mut m)
            .or_else(|| self.fetus.body_tissue(&h, &mut m))
    }

    /// Where a head-frame point of the deformed fetus lies in the undeformed one.
    #[inline]
    fn deformed(&self, h: &Vector3<f64>) -> Vector3<f64> {
        match &self.deformation {
            Some(d) => d.apply(h),
            None => *h,
        }
    }

    /// Noise-free signal of `tissue` at a point (texture moves with the fetus
    /// for fetal tissues, with the world otherwise).
    #[inline]
    pub fn signal(&self, tissue: Tissue, world: &Point3<f64>, head_from_world: &Pose) -> f64 {
        self.signal_textured(tissue, &self.texture(world, head_from_world))
    }

    /// The smooth intra-tissue texture fields at a point. They vary over
    /// 8–20 mm, so renderers evaluate them once per voxel.
    #[inline]
    pub fn texture(&self, world: &Point3<f64>, head_from_world: &Pose) -> Texture {
        let scale = self.contrast.texture_scale_mm;
        let h = head_from_world.apply_point(world).coords;
        Texture {
            fetal: self.tex(&h, scale, self.tex_seed),
            maternal: self.tex(&world.coords, scale, self.tex_seed ^ 0x3C3C),
            bowel: self.tex(&world.coords, 16.0, self.tex_seed ^ 0x0B0E),
        }
    }

    /// Signal of `tissue` at a point using (and filling) a per-voxel texture
    /// cache: each texture field is evaluated at most once, at `centre`.
    #[inline]
    pub fn signal_cached(
        &self,
        tissue: Tissue,
        centre: &Point3<f64>,
        head_from_world: &Pose,
        cache: &mut TextureCache,
    ) -> f64 {
        let scale = self.contrast.texture_scale_mm;
        match tissue {
            Tissue::Air => 0.0,
            Tissue::MaternalBowel => {
                let v = *cache
                    .bowel
                    .get_or_insert_with(|| self.tex(&centre.coords, 16.0, self.tex_seed ^ 0x0B0E));
                self.contrast.signal(tissue, 0.0, v)
            }
            t if t.is_fetal() => {
                let v = *cache.fetal.get_or_insert_with(|| {
                    self.tex(
                        &head_from_world.apply_point(centre).coords,
                        scale,
                        self.tex_seed,
                    )
                });
                self.contrast.signal(t, v, 0.0)
            }
            t => {
                let v = *cache
                    .maternal
                    .get_or_insert_with(|| self.tex(&centre.coords, scale, self.tex_seed ^ 0x3C3C));
                self.contrast.signal(t, v, 0.0)
            }
        }
    }

    /// Signal of `tissue` under given texture values.
    #[inline]
    pub fn signal_textured(&self, tissue: Tissue, tex: &Texture) -> f64 {
        match tissue {
            Tissue::Air => 0.0,
            Tissue::MaternalBowel => self.contrast.signal(tissue, 0.0, tex.bowel),
            t if t.is_fetal() => self.contrast.signal(t, tex.fetal, 0.0),
            t => self.contrast.signal(t, tex.maternal, 0.0),
        }
    }

    #[inline]
    fn tex(&self, p: &Vector3<f64>, scale: f64, seed: u32) -> f64 {
        fbm2(&(self.tex_rot * p), scale, seed)
    }

    /// Eye centres in the head frame, [left, right].
    pub fn eye_centres(&self) -> [Point3<f64>; 2] {
        let e = self.fetus.eye_centres_head();
        [Point3::from(e[0]), Point3::from(e[1])]
    }

    /// Eye centres of the fetus as rendered (after the random deformation),
    /// in the head frame, [left, right]. Without a deformation these are
    /// [`Phantom::eye_centres`].
    pub fn rendered_eye_centres(&self) -> [Point3<f64>; 2] {
        self.eye_centres().map(|e| match &self.deformation {
            // `deformed` maps a rendered point to the undeformed anatomy;
            // its displacement is a contraction, so the fixed point converges.
            Some(d) => {
                let mut h = e.coords;
                for _ in 0..32 {
                    h = e.coords - (d.apply(&h) - h);
                }
                Point3::from(h)
            }
            None => e,
        })
    }

    /// The head frame that the E(3)-Pose annotation rule measures on this
    /// phantom (brain centre of mass, eye centres), as a rotation of the
    /// construction frame: a head rendered at `pose` is annotated at
    /// `pose.rotation * annotation_offset()`.
    ///
    /// Typical anatomy puts the eyes exactly 25° below e_y and is not
    /// deformed, so the offset is the identity. Randomised anatomy moves the
    /// eyes (depression 25° ± 8°) and deforms the head; an annotator's frame
    /// then follows the eyes, and so must a training label, or the network is
    /// asked for a direction that nothing in the image shows.
    pub fn annotation_offset(&self) -> Result<Rotation3<f64>, SimError> {
        // Only randomised anatomy moves the eyes or deforms the head.
        if !self.options.anatomy.is_randomised() {
            return Ok(Rotation3::identity());
        }
        let [left, right] = self.rendered_eye_centres();
        crate::annotation::head_frame_from_landmarks(&Point3::origin(), &left, &right)
            .map(|frame| frame.rotation)
            .map_err(|e| SimError::param("anatomy", format!("the annotation rule failed: {e}")))
    }

    /// `pose` (the construction frame, as rendered) as the annotation rule
    /// labels it: the same origin, the rotation of [`Phantom::annotation_offset`].
    pub fn annotated_pose(&self, pose: &Pose) -> Result<Pose, SimError> {
        Ok(Pose::new(
            pose.rotation * self.annotation_offset()?,
            pose.translation,
        ))
    }

    /// Unit direction from the head origin to the trunk, in the head frame.
    pub fn body_direction(&self) -> Vector3<f64> {
        self.fetus.body_direction_head()
    }

    pub fn eye_radius_mm(&self) -> f64 {
        self.fetus.eye_radius()
    }

    /// Approximate cerebellum centre in the head frame.
    pub fn cerebellum_centre(&self) -> Point3<f64> {
        Point3::from(self.fetus.cerebellum_centre_head())
    }

    /// Lesion centre (head frame) and radius, if the phantom has one.
    pub fn lesion(&self) -> Option<(Point3<f64>, f64)> {
        self.fetus.lesion_head().map(|(c, r)| (Point3::from(c), r))
    }

    /// Radius (mm) of a sphere about the head origin that contains the head.
    pub fn head_radius_mm(&self) -> f64 {
        self.fetus.head_radius()
    }

    /// Centre of the amniotic cavity (world).
    pub fn uterus_centre(&self) -> Point3<f64> {
        Point3::from(self.mother.uterus_c)
    }

    /// Uterus orientation (columns: transverse, antero-posterior, long axis in
    /// world) and cavity semi-axes (mm).
    pub fn uterus_frame(&self) -> (Matrix3<f64>, Vector3<f64>) {
        (*self.mother.uterus_rot.matrix(), self.mother.cavity_r)
    }
}

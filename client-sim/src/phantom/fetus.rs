//! The fetus as implicit surfaces in its own frame.
//!
//! Anatomy is built in a *construction* frame whose origin is the centre of
//! the cranium and whose axes are those of the head frame (x left→right,
//! y posterior→anterior, z inferior→superior). The brain centre of mass is
//! then measured numerically and becomes the head-frame origin:
//! p_construction = p_head + com. The eyes are placed from that centre of mass
//! so that the E(3)-Pose annotation rule recovers the head frame: the eye
//! midpoint lies on the mid-sagittal plane, 25° below e_y.
//!
//! The cranium and brain are evaluated through a smooth, left–right symmetric
//! domain warp (random low-order shape variation); everything else is not
//! warped. Every shape except an optional lesion is mirror symmetric about x = 0.

use nalgebra::{Rotation3, Unit, Vector3};

use super::biometry::Biometry;
use super::contrast::Tissue;
use super::{LesionKind, LesionSpec, Side};
use crate::rng::{SimRng, uniform};
use crate::sdf::{
    V3, boxed, capsule, ellipsoid, ellipsoid_at, smax, smin, smoothstep, sphere, tube, v3,
    value_noise,
};

/// Angle between e_y and the direction from the brain centre of mass to the
/// eye midpoint (the eyes sit below), as in the E(3)-Pose annotation rule.
pub const EYE_DEPRESSION_DEG: f64 = 25.0;

/// Beyond this distance (mm) from their bounding spheres the cerebellum and
/// brainstem report the bounding distance instead of their own: far enough
/// that no smooth blend or tissue decision can tell the difference.
const FAR: f64 = 20.0;

/// Distances shared by the cavity and the brain.
struct Parts {
    cavity: f64,
    cerebellum: f64,
    brainstem: f64,
    orbit: f64,
}

#[derive(Debug, Clone)]
struct Lesion {
    centre: V3,
    radius: f64,
}

#[derive(Debug, Clone)]
struct Limb {
    a: V3,
    b: V3,
    ra: f64,
    rb: f64,
}

/// Body (neck, torso, organs, spine, limbs), rigidly attached to the head.
#[derive(Debug, Clone)]
struct Body {
    neck_a: V3,
    neck_b: V3,
    neck_r: f64,
    torso_c: V3,
    /// Rows: torso local axes (lateral, anterior, caudal) in construction coordinates.
    torso_axes: Rotation3<f64>,
    torso_r: V3,
    lungs: [(V3, V3); 2],
    heart: (V3, V3),
    liver: (V3, V3),
    stomach: (V3, V3),
    bladder: (V3, V3),
    spine: Vec<V3>,
    spine_r: Vec<f64>,
    canal_r: f64,
    vertebra_t: f64,
    limbs: Vec<Limb>,
    hands: Vec<(V3, f64)>,
    /// The umbilical cord (points, radii), where it passes near the head.
    cord: Option<(Vec<V3>, Vec<f64>)>,
    bound_c: V3,
    bound_r: f64,
}

/// All fetal shape parameters (construction frame, mm).
#[derive(Debug, Clone)]
pub(crate) struct Fetus {
    pub bio: Biometry,
    t_skull: f64,
    t_scalp: f64,
    t_csf: f64,
    t_cortex: f64,
    cav: V3,
    cer: V3,
    base: [f64; 3],
    warp: [f64; 5],
    egg: f64,
    cbl_c: V3,
    cbl_r: V3,
    cbl_hemi_dx: f64,
    cbl_hemi_r: V3,
    cbl_bound: (V3, f64),
    /// Radius about `cbl_bound.0` containing the posterior fossa and cisterna magna.
    fossa_r: f64,
    /// Sphere containing the face, eyelids and nose.
    face_bound: (V3, f64),
    stem_bound: (V3, f64),
    cisterna_c: V3,
    cisterna_r: V3,
    stem: [V3; 3],
    stem_r: [f64; 3],
    pons_c: V3,
    pons_r: f64,
    v4_c: V3,
    v4_r: V3,
    thal_c: V3,
    thal_r: V3,
    bg_c: V3,
    bg_r: V3,
    v3_c: V3,
    v3_h: V3,
    lv_pts: [V3; 4],
    lv_r: [f64; 4],
    th_pts: [V3; 3],
    th_r: [f64; 3],
    /// Bounding box (centre, half sizes; mirrored in x) of ventricles and deep grey matter.
    deep_box: (V3, V3),
    fissure_w: f64,
    cc_y: (f64, f64),
    cc_z: f64,
    sulcus_depth: f64,
    sulcus_width: f64,
    sulcus_scale: f64,
    seed: u32,
    lesion: Option<Lesion>,
    /// Orbit positions used to carve the cranium and frontal lobes.
    orbit_cut: [V3; 2],
    /// Eye centres [left, right].
    eyes: [V3; 2],
    eye_r: f64,
    lens: [V3; 2],
    lens_r: f64,
    orbit_fat: f64,
    face_c: V3,
    face_r: V3,
    nose_c: V3,
    nose_r: V3,
    mouth_c: V3,
    mouth_r: V3,
    jaw_c: V3,
    jaw_r: V3,
    lid: f64,
    skull_base_c: V3,
    skull_base_r: V3,
    /// Angle of the eye midpoint below e_y, degrees.
    eye_depression_deg: f64,
    /// `false`: no mid-face, nose, mouth or jaw (the eyes keep their lids).
    has_face: bool,
    head_bound_r: f64,
    body: Body,
    /// Brain centre of mass in construction coordinates: the head-frame origin.
    pub com: V3,
}

fn jitter(rng: &mut SimRng, rel: f64) -> f64 {
    uniform(rng, 1.0 - rel, 1.0 + rel)
}

/// Anatomy drawn well beyond the typical ranges, for domain randomisation:
/// a network trained on it cannot lean on any one shape, on the face or on
/// the body's direction, only on what every fetal head carries (the brain's
/// shape, the cerebellum behind and below, the eyes in front).
///
/// It is drawn from its own stream, so a typical phantom of the same seed
/// keeps every one of its draws.
#[derive(Debug, Clone)]
pub(crate) struct Variation {
    /// Per-axis scale of the cranial cavity (x, y, z).
    aspect: V3,
    /// Factors on the skull, scalp and extra-axial CSF thicknesses.
    skull: f64,
    scalp: f64,
    csf: f64,
    /// Standard deviation and limit of the cranial shape warp (typical: 0.025, 0.06).
    warp_sd: f64,
    /// Frontal (> 0) or occipital (< 0) narrowing.
    egg: f64,
    /// Cerebellum size factor and its shift (relative y, z).
    cerebellum_scale: f64,
    cerebellum_shift: (f64, f64),
    /// Angle of the eye midpoint below e_y (typical: 25°).
    eye_depression_deg: f64,
    eye_separation: f64,
    /// Distance of the eye midpoint in front of the brain centre, in OFD/2.
    eye_forward: f64,
    /// Whether the mid-face, nose, mouth and jaw exist.
    face: bool,
    /// Neck flexion (+) / extension (−), rotation and lateral bend, degrees.
    neck_flexion_deg: f64,
    neck_rotation_deg: f64,
    neck_bend_deg: f64,
    /// `false`: the three neck angles above are ignored and the neck is the
    /// typical fetus's (the neck ablation).
    pub(crate) articulated_neck: bool,
    /// A hand brought to the head: the head-frame direction it touches.
    hand_to_head: Option<V3>,
    /// The umbilical cord looped past the head: the direction it passes.
    cord_past_head: Option<V3>,
    /// Whether the cerebral cortex is folded.
    sulci: bool,
    /// A uniform draw for the cord's signal ([`super::Contrast::set_cord`]).
    pub cord_signal: f64,
}

impl Variation {
    pub(crate) fn draw(rng: &mut SimRng) -> Variation {
        use crate::rng::{normal, unit_vector};
        let coin = |rng: &mut SimRng, p: f64| uniform(rng, 0.0, 1.0) < p;
        Variation {
            aspect: v3(
                uniform(rng, 0.88, 1.12),
                uniform(rng, 0.9, 1.1),
                uniform(rng, 0.85, 1.15),
            ),
            skull: uniform(rng, 0.5, 1.8),
            scalp: uniform(rng, 0.4, 2.2),
            csf: uniform(rng, 0.5, 1.9),
            warp_sd: 0.05,
            egg: uniform(rng, -0.06, 0.16),
            cerebellum_scale: uniform(rng, 0.8, 1.25),
            cerebellum_shift: (uniform(rng, -0.1, 0.1), uniform(rng, -0.12, 0.12)),
            eye_depression_deg: (EYE_DEPRESSION_DEG + 8.0 * normal(rng)).clamp(5.0, 45.0),
            eye_separation: uniform(rng, 0.82, 1.18),
            eye_forward: uniform(rng, 0.68, 0.86),
            face: coin(rng, 0.6),
            neck_flexion_deg: uniform(rng, -60.0, 60.0),
            neck_rotation_deg: uniform(rng, -45.0, 45.0),
            neck_bend_deg: uniform(rng, -30.0, 30.0),
            articulated_neck: true,
            hand_to_head: coin(rng, 0.4).then(|| unit_vector(rng)),
            cord_past_head: coin(rng, 0.4).then(|| unit_vector(rng)),
            sulci: coin(rng, 0.8),
            cord_signal: uniform(rng, 0.0, 1.0),
        }
    }
}

impl Fetus {
    /// `variation`: anatomy beyond the typical ranges (see [`Variation`]);
    /// `None` draws the typical fetus, with exactly the draws it always had.
    pub fn build(
        bio: Biometry,
        lesion: Option<&LesionSpec>,
        sulci: bool,
        variation: Option<&Variation>,
        rng: &mut SimRng,
    ) -> Fetus {
        let mut bio = bio;
        if let Some(v) = variation {
            bio.eye_separation_mm *= v.eye_separation;
        }
        let sulci = sulci && variation.is_none_or(|v| v.sulci);
        let factor = |f: fn(&Variation) -> f64| variation.map_or(1.0, f);
        let g = ((bio.ga_weeks - 18.0) / 20.0).clamp(0.0, 1.0);
        let t_skull = (1.0 + 1.5 * g) * jitter(rng, 0.15) * factor(|v| v.skull);
        let t_scalp = (1.5 + 2.0 * g) * jitter(rng, 0.2) * factor(|v| v.scalp);
        let t_csf = (3.2 - 1.2 * g) * jitter(rng, 0.2) * factor(|v| v.csf);
        let t_cortex = (1.2 + 0.8 * g) * jitter(rng, 0.1);
        let half_h = 0.8 * bio.ofd_mm / 2.0 * jitter(rng, 0.05);
        let aspect = variation.map_or(v3(1.0, 1.0, 1.0), |v| v.aspect);
        let cav = v3(
            bio.bpd_mm / 2.0 * aspect.x - t_skull,
            bio.ofd_mm / 2.0 * aspect.y - t_skull,
            half_h * aspect.z - t_skull,
        );
        let cer = cav - v3(t_csf, t_csf, t_csf);
        let base = [
            uniform(rng, 0.5, 0.6),
            uniform(rng, 0.12, 0.22),
            uniform(rng, 0.06, 0.14),
        ];
        let (warp_sd, warp_max) = variation.map_or((0.025, 0.06), |v| (v.warp_sd, 0.12));
        let mut warp = [0.0; 5];
        for w in &mut warp {
            *w = (warp_sd * crate::rng::normal(rng)).clamp(-warp_max, warp_max);
        }
        let egg = uniform(rng, 0.02, 0.1);
        let egg = variation.map_or(egg, |v| v.egg);

        // Cerebellum: transverse diameter from biometry, in the posterior fossa.
        let tcd2 = bio.tcd_mm / 2.0 * factor(|v| v.cerebellum_scale);
        let (shift_y, shift_z) = variation.map_or((0.0, 0.0), |v| v.cerebellum_shift);
        let cbl_c = v3(
            0.0,
            -0.6 * cer.y * jitter(rng, 0.04) * (1.0 + shift_y),
            -0.58 * cer.z * jitter(rng, 0.05) * (1.0 + shift_z),
        );
        let cbl_r = v3(0.3 * tcd2, 0.2 * cer.y, 0.26 * cer.z * jitter(rng, 0.08));
        let cbl_hemi_dx = 0.45 * tcd2;
        let cbl_hemi_r = v3(
            0.55 * tcd2,
            0.22 * cer.y * jitter(rng, 0.08),
            0.25 * cer.z * jitter(rng, 0.08),
        );
        let cisterna_c = cbl_c + v3(0.0, -0.75 * cbl_hemi_r.y, -0.55 * cbl_hemi_r.z);
        let cisterna_r = v3(
            0.45 * tcd2,
            0.65 * cbl_hemi_r.y * jitter(rng, 0.3),
            0.6 * cbl_hemi_r.z,
        );

        // Brainstem: midbrain, pons, medulla down to the foramen magnum.
        let stem = [
            v3(0.0, -0.1 * cer.y, -0.12 * cer.z),
            v3(0.0, -0.17 * cer.y, -0.5 * cer.z),
            v3(0.0, -0.27 * cer.y, -0.93 * cer.z),
        ];
        let sr = jitter(rng, 0.08);
        let stem_r = [0.17 * cer.x * sr, 0.16 * cer.x * sr, 0.12 * cer.x * sr];
        let pons_r = 0.19 * cer.x * sr;
        let pons_c = stem[1] + v3(0.0, 0.4 * pons_r, 0.0);
        let v4_c = v3(
            0.0,
            0.5 * (stem[1].y - stem_r[1] + cbl_c.y + cbl_r.y),
            -0.52 * cer.z,
        );
        let v4_r = v3(0.1 * tcd2, 0.035 * cer.y + 0.4, 0.09 * cer.z);

        // Deep grey matter (right side; mirrored).
        let thal_c = v3(0.14 * cer.x, -0.12 * cer.y, -0.02 * cer.z);
        let thal_r = v3(0.14 * cer.x, 0.18 * cer.y, 0.14 * cer.z) * jitter(rng, 0.08);
        let bg_c = v3(0.3 * cer.x, 0.1 * cer.y, 0.0);
        let bg_r = v3(0.11 * cer.x, 0.2 * cer.y, 0.16 * cer.z) * jitter(rng, 0.08);
        let v3_c = v3(0.0, -0.08 * cer.y, -0.05 * cer.z);
        let v3_h = v3(0.7, 0.13 * cer.y, 0.12 * cer.z);

        // Lateral ventricles (right side; mirrored): absolute calibre, the atrium ~7 mm wide.
        let vm = uniform(rng, 0.8, 1.15);
        let lv_pts = [
            v3(0.14 * cer.x, 0.5 * cer.y, 0.1 * cer.z),
            v3(0.2 * cer.x, 0.05 * cer.y, 0.25 * cer.z),
            v3(0.3 * cer.x, -0.4 * cer.y, 0.14 * cer.z),
            v3(0.22 * cer.x, -0.64 * cer.y, 0.1 * cer.z),
        ];
        let lv_r = [2.0 * vm, 2.4 * vm, 3.5 * vm, 2.2 * vm];
        let th_pts = [
            lv_pts[2],
            v3(0.44 * cer.x, -0.28 * cer.y, -0.2 * cer.z),
            v3(0.47 * cer.x, 0.06 * cer.y, -0.4 * cer.z),
        ];
        let th_r = [3.2 * vm, 1.8 * vm, 1.3 * vm];

        let fissure_w = (1.0 + 0.5 * (1.0 - g)) * jitter(rng, 0.2);
        let deep_box = {
            let mut lo = v3(0.0, f64::INFINITY, f64::INFINITY);
            let mut hi = v3(f64::NEG_INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY);
            let mut grow = |c: &V3, r: &V3| {
                lo = lo.inf(&(c - r));
                hi = hi.sup(&(c + r));
            };
            for (p, r) in lv_pts.iter().zip(&lv_r).chain(th_pts.iter().zip(&th_r)) {
                grow(p, &v3(*r, *r, *r));
            }
            grow(&thal_c, &thal_r);
            grow(&bg_c, &bg_r);
            grow(&v3_c, &v3_h);
            lo.x = 0.0;
            let pad = v3(1.0, 1.0, 1.0);
            ((lo + hi) / 2.0, (hi - lo) / 2.0 + pad)
        };
        let cc_y = (-0.42 * cer.y, 0.38 * cer.y);
        let cc_z = 0.2 * cer.z;

        let gs = smoothstep(22.0, 36.0, bio.ga_weeks);
        let sulcus_depth = if sulci {
            gs * uniform(rng, 0.08, 0.12) * cer.x
        } else {
            0.0
        };
        let sulcus_width = 0.1;
        let sulcus_scale = uniform(rng, 6.0, 9.0);
        let seed: u32 = rand::RngExt::random(rng);

        // The lesion has its own stream, so that adding one leaves the rest of the phantom unchanged.
        let mut lrng = crate::rng::rng_from_seed(rand::RngExt::random(rng));
        let rng_main = rng;
        let rng = &mut lrng;
        let lesion = lesion.map(|spec| {
            let s = match spec.side {
                Some(Side::Left) => -1.0,
                Some(Side::Right) => 1.0,
                None => {
                    if uniform(rng, 0.0, 1.0) < 0.5 {
                        -1.0
                    } else {
                        1.0
                    }
                }
            };
            let cap = if spec.beyond_hemisphere {
                0.9 * cer.y
            } else {
                0.4 * cer.x
            };
            let radius = (spec.diameter_mm / 2.0).min(cap);
            Lesion {
                centre: v3(
                    s * uniform(rng, 0.32, 0.55) * cer.x,
                    uniform(rng, -0.35, 0.35) * cer.y,
                    uniform(rng, 0.05, 0.4) * cer.z,
                ),
                radius,
            }
        });

        let rng = rng_main;
        // Eyes and face: sizes from biometry; positions fixed after the CoM.
        let eye_r = bio.ocular_diameter_mm / 2.0;
        let eye_fwd = uniform(rng, 0.74, 0.82) * bio.ofd_mm / 2.0;
        let eye_fwd = variation.map_or(eye_fwd, |v| v.eye_forward * bio.ofd_mm / 2.0);
        let orbit_fat = 1.0 + 0.02 * bio.bpd_mm;

        let mut f = Fetus {
            bio,
            t_skull,
            t_scalp,
            t_csf,
            t_cortex,
            cav,
            cer,
            base,
            warp,
            egg,
            cbl_c,
            cbl_r,
            cbl_hemi_dx,
            cbl_hemi_r,
            fossa_r: 0.0,
            face_bound: (V3::zeros(), 0.0),
            cbl_bound: (
                cbl_c + v3(0.5 * cbl_hemi_dx, 0.0, 0.0),
                0.5 * cbl_hemi_dx + cbl_hemi_r.max().max(cbl_r.max()) + 0.1 * cbl_hemi_r.y + 2.0,
            ),
            stem_bound: {
                let c = (stem[0] + stem[2]) / 2.0;
                let r = stem
                    .iter()
                    .zip(&stem_r)
                    .map(|(p, r)| (p - c).norm() + r)
                    .fold((pons_c - c).norm() + pons_r, f64::max);
                (c, r + 3.0)
            },
            cisterna_c,
            cisterna_r,
            stem,
            stem_r,
            pons_c,
            pons_r,
            v4_c,
            v4_r,
            thal_c,
            thal_r,
            bg_c,
            bg_r,
            v3_c,
            v3_h,
            lv_pts,
            lv_r,
            th_pts,
            th_r,
            deep_box,
            fissure_w,
            cc_y,
            cc_z,
            sulcus_depth,
            sulcus_width,
            sulcus_scale,
            seed,
            lesion,
            orbit_cut: [V3::zeros(); 2],
            eyes: [V3::zeros(); 2],
            eye_r,
            lens: [V3::zeros(); 2],
            lens_r: 0.32 * eye_r,
            orbit_fat,
            face_c: V3::zeros(),
            face_r: V3::zeros(),
            nose_c: V3::zeros(),
            nose_r: V3::zeros(),
            mouth_c: V3::zeros(),
            mouth_r: V3::zeros(),
            jaw_c: V3::zeros(),
            jaw_r: V3::zeros(),
            lid: 0.0,
            skull_base_c: V3::zeros(),
            skull_base_r: V3::zeros(),
            eye_depression_deg: variation.map_or(EYE_DEPRESSION_DEG, |v| v.eye_depression_deg),
            has_face: variation.is_none_or(|v| v.face),
            head_bound_r: 0.0,
            body: Body::placeholder(),
            com: V3::zeros(),
        };
        // Centre of mass: guess, carve the orbits there, measure, carve again, measure finely.
        let guess = v3(0.0, -0.03 * cer.y, -0.1 * cer.z);
        f.place_eyes(guess, eye_fwd);
        f.orbit_cut = f.eyes;
        let com0 = f.brain_centre_of_mass(2.5);
        f.place_eyes(com0, eye_fwd);
        f.orbit_cut = f.eyes;
        let com = f.brain_centre_of_mass(1.25);
        f.com = com;
        f.place_eyes(com, eye_fwd);
        f.place_face(rng);
        f.body = Body::build(&f, variation, rng);
        f
    }

    /// Eyes from the centre of mass: the midpoint at distance `fwd` anterior
    /// and fwd·tan 25° inferior, on x = 0; the two globes at ± half the separation.
    fn place_eyes(&mut self, com: V3, fwd: f64) {
        let drop = fwd * self.eye_depression_deg.to_radians().tan();
        let mid = com + v3(-com.x, fwd, -drop);
        let half = self.bio.eye_separation_mm / 2.0;
        self.eyes = [mid - v3(half, 0.0, 0.0), mid + v3(half, 0.0, 0.0)];
        for (s, i) in [(-1.0, 0), (1.0, 1)] {
            let dir = v3(0.25 * s, 1.0, 0.0).normalize();
            self.lens[i] = self.eyes[i] + dir * (0.62 * self.eye_r);
        }
    }

    fn place_face(&mut self, rng: &mut SimRng) {
        let r = self.eye_r;
        let mid = (self.eyes[0] + self.eyes[1]) / 2.0;
        let half = self.bio.eye_separation_mm / 2.0;
        self.face_c = mid + v3(0.0, -1.3 * r, -1.2 * r);
        self.face_r = v3(half + 1.6 * r, 2.5 * r, 2.4 * r) * jitter(rng, 0.05);
        self.jaw_c = mid + v3(0.0, -r, -3.2 * r);
        self.jaw_r = v3(half + 0.5 * r, 2.3 * r, 1.6 * r) * jitter(rng, 0.06);
        self.lid = 1.0 + 0.015 * self.bio.bpd_mm;
        self.nose_c = mid + v3(0.0, 0.95 * r, -1.2 * r);
        self.nose_r = v3(0.55 * r, 0.75 * r, 0.95 * r) * jitter(rng, 0.1);
        self.mouth_c = mid + v3(0.0, 0.2 * r, -3.0 * r);
        self.mouth_r = v3(1.2 * r, 0.8 * r, 0.3 * r) * jitter(rng, 0.2);
        let cav = self.cav;
        self.skull_base_c = v3(0.0, 0.12 * cav.y, -cav.z * (self.base[0] + 0.1));
        self.skull_base_r = v3(0.6 * cav.x, 0.6 * cav.y, 0.14 * cav.z);
        let fc = self.face_c;
        let mut fr: f64 = self.face_r.max();
        fr = fr.max((self.jaw_c - fc).norm() + self.jaw_r.max());
        fr = fr.max((self.nose_c - fc).norm() + self.nose_r.max());
        for e in &self.eyes {
            fr = fr.max((e - fc).norm() + r + self.lid + 0.1 * r);
        }
        self.face_bound = (fc, fr + 3.0);
        self.fossa_r = (self.cbl_bound.1 + 1.2 * self.t_csf)
            .max((self.cisterna_c - self.cbl_bound.0).norm() + self.cisterna_r.max())
            + 1.0;
        let cranium = cav.max() * 1.15 + self.t_skull + self.t_scalp + 4.0;
        let face = (self.face_c.norm() + self.face_r.max())
            .max(self.jaw_c.norm() + self.jaw_r.max())
            + 6.0;
        let eyes = self.eyes[0].norm() + r + self.lid + 6.0;
        let nose = self.nose_c.norm() + self.nose_r.max() + 4.0;
        self.head_bound_r = cranium.max(face).max(nose).max(eyes);
    }

    /// Soft tissue of the face: mid-face, eyelids over the globes, jaw and nose.
    #[inline]
    fn face(&self, c: &V3) -> f64 {
        let b = (c - self.face_bound.0).norm() - self.face_bound.1;
        if b > 10.0 {
            return b;
        }
        let mut d = if self.has_face {
            smin(
                ellipsoid_at(c, &self.face_c, &self.face_r),
                ellipsoid_at(c, &self.jaw_c, &self.jaw_r),
                6.0,
            )
        } else {
            f64::INFINITY
        };
        for e in &self.eyes {
            d = smin(
                d,
                sphere(
                    c,
                    &(e + v3(0.0, 0.1 * self.eye_r, 0.0)),
                    self.eye_r + self.lid,
                ),
                4.0,
            );
        }
        if self.has_face {
            smin(d, ellipsoid_at(c, &self.nose_c, &self.nose_r), 2.0)
        } else {
            d
        }
    }

    /// Symmetric smooth domain warp applied to the cranium and brain.
    #[inline]
    fn warp(&self, c: &V3) -> V3 {
        let r = c.norm();
        let mut q = *c;
        if r > 1e-9 {
            let u = c / r;
            let w = &self.warp;
            let s = 1.0
                + w[0] * u.y
                + w[1] * u.z
                + w[2] * u.y * u.z
                + w[3] * (u.x * u.x - 1.0 / 3.0)
                + w[4] * (u.y * u.y - u.z * u.z);
            q /= s;
        }
        q.x /= 1.0 - self.egg * (q.y / self.cer.y).clamp(-1.5, 1.5);
        q
    }

    #[inline]
    fn base_z(&self, q: &V3, semi: &V3) -> f64 {
        let b = &self.base;
        -semi.z * (b[0] - b[1] * q.y / semi.y + b[2] * (q.x / semi.x).powi(2))
    }

    #[inline]
    fn cerebellum(&self, qm: &V3) -> f64 {
        // Far away a bounding-sphere distance (a lower bound) is enough; see `FAR`.
        let b = (qm - self.cbl_bound.0).norm() - self.cbl_bound.1;
        if b > FAR {
            return b;
        }
        let vermis = ellipsoid_at(qm, &self.cbl_c, &self.cbl_r);
        let hemi = ellipsoid_at(
            qm,
            &(self.cbl_c + v3(self.cbl_hemi_dx, -0.1 * self.cbl_hemi_r.y, 0.0)),
            &self.cbl_hemi_r,
        );
        smin(vermis, hemi, 2.0)
    }

    #[inline]
    fn brainstem(&self, q: &V3) -> f64 {
        let b = (q - self.stem_bound.0).norm() - self.stem_bound.1;
        if b > FAR {
            return b;
        }
        let s = tube(q, &self.stem, &self.stem_r);
        smin(s, sphere(q, &self.pons_c, self.pons_r), 3.0)
    }

    fn orbit_distance(&self, c: &V3) -> f64 {
        (c - self.orbit_cut[0])
            .norm()
            .min((c - self.orbit_cut[1]).norm())
            - self.eye_r
    }

    /// The intracranial cavity (inner skull surface), negative inside.
    #[inline]
    fn cavity(&self, q: &V3, qm: &V3, c: &V3) -> Parts {
        let e = ellipsoid(q, &self.cav);
        let base = self.base_z(q, &self.cav) - q.z;
        let mut d = smax(e, base, 4.0);
        let cb = self.cerebellum(qm);
        let bs = self.brainstem(q);
        let orbit = self.orbit_distance(c);
        let fossa = smin(
            cb - 1.2 * self.t_csf,
            ellipsoid_at(qm, &self.cisterna_c, &self.cisterna_r),
            4.0,
        );
        d = smin(d, fossa, 5.0);
        d = smin(d, bs - 1.5, 3.0);
        Parts {
            cavity: smax(d, -(orbit - self.orbit_fat - self.t_skull), 2.0),
            cerebellum: cb,
            brainstem: bs,
            orbit,
        }
    }

    #[inline]
    fn cerebrum(&self, q: &V3, parts: &Parts) -> f64 {
        let e = ellipsoid(q, &self.cer);
        let base = self.base_z(q, &self.cav) + self.t_csf - q.z;
        let mut d = smax(e, base, 5.0);
        d = smax(d, -(parts.cerebellum - 1.5), 1.5);
        smax(
            d,
            -(parts.orbit - self.orbit_fat - self.t_skull - self.t_csf),
            2.5,
        )
    }

    /// Brain and CSF inside the cavity; `margin` is lowered to the distance of
    /// the nearest interface met.
    fn intracranial(&self, q: &V3, parts: &Parts, margin: &mut f64) -> Tissue {
        let qm = v3(q.x.abs(), q.y, q.z);
        let mut m = *margin;
        let brain = 'brain: {
            // Ventricles (skipped outside their bounding box)
            let bb = &self.deep_box;
            let outside = v3(
                (qm.x - bb.0.x).abs() - bb.1.x,
                (qm.y - bb.0.y).abs() - bb.1.y,
                (qm.z - bb.0.z).abs() - bb.1.z,
            )
            .max();
            let deep = outside < 0.0;
            if !deep {
                m = m.min(outside);
            }
            let lv = if deep {
                tube(&qm, &self.lv_pts, &self.lv_r).min(tube(&qm, &self.th_pts, &self.th_r))
            } else {
                f64::INFINITY
            };
            if deep {
                m = m.min(lv.abs());
            }
            if lv < 0.0 {
                break 'brain Some(Tissue::Ventricle);
            }
            let v4 = ellipsoid_at(q, &self.v4_c, &self.v4_r);
            m = m.min(v4.abs());
            if v4 < 0.0 {
                break 'brain Some(Tissue::Ventricle);
            }
            // Brainstem (brain above the foramen magnum, cord below)
            let bs = parts.brainstem;
            m = m.min(bs.abs());
            if bs < 0.0 {
                let fz = self.stem[2].z;
                m = m.min((q.z - fz).abs());
                break 'brain Some(if q.z > fz {
                    Tissue::Brainstem
                } else {
                    Tissue::SpinalCord
                });
            }
            let cb = parts.cerebellum;
            m = m.min(cb.abs());
            if cb < 0.0 {
                break 'brain Some(Tissue::Cerebellum);
            }
            let cr = self.cerebrum(q, parts);
            m = m.min(cr.abs());
            if cr >= 0.0 {
                break 'brain None;
            }
            // Interhemispheric fissure: down to the arched corpus callosum within
            // its span, through to the base in front of and behind it.
            let t = (q.y - 0.5 * (self.cc_y.0 + self.cc_y.1)) / (0.5 * (self.cc_y.1 - self.cc_y.0));
            let floor = if t.abs() < 1.0 {
                self.cc_z * (0.35 + 0.65 * (1.0 - t * t).sqrt())
            } else {
                -1.5 * self.cer.z
            };
            let fw = self.fissure_w * (1.0 + 0.6 * smoothstep(-6.0, 0.0, cr));
            let fx = qm.x - fw;
            let fz = floor - q.z;
            let fissure = fx.max(fz);
            m = m.min(fissure.abs());
            if fissure < 0.0 {
                break 'brain None;
            }
            // Sulci in the cortical band
            if cr > -self.sulcus_depth {
                let n = value_noise(&(qm / self.sulcus_scale), self.seed);
                let s = (n.abs() - self.sulcus_width) * self.sulcus_scale / 2.0;
                m = m.min(s.abs());
                if s < 0.0 {
                    break 'brain None;
                }
            }
            if deep {
                let v3 = boxed(&(q - self.v3_c), &self.v3_h);
                m = m.min(v3.abs());
                if v3 < 0.0 {
                    break 'brain Some(Tissue::Ventricle);
                }
                let dg = ellipsoid_at(&qm, &self.thal_c, &self.thal_r)
                    .min(ellipsoid_at(&qm, &self.bg_c, &self.bg_r));
                m = m.min(dg.abs());
                if dg < 0.0 {
                    break 'brain Some(Tissue::DeepGrey);
                }
            }
            m = m.min((cr + self.t_cortex).abs());
            Some(if cr > -self.t_cortex {
                Tissue::Cortex
            } else {
                Tissue::WhiteMatter
            })
        };
        let t = match brain {
            Some(t) => {
                if let Some(l) = &self.lesion {
                    let d = sphere(q, &l.centre, l.radius);
                    m = m.min(d.abs());
                    if d < 0.0 && t != Tissue::SpinalCord {
                        *margin = m;
                        return Tissue::Lesion;
                    }
                }
                t
            }
            None => Tissue::Csf,
        };
        *margin = m;
        t
    }

    /// Whether a construction-frame point is labelled brain (for the CoM).
    fn is_brain(&self, c: &V3) -> bool {
        let q = self.warp(c);
        let qm = v3(q.x.abs(), q.y, q.z);
        let parts = self.cavity(&q, &qm, c);
        if parts.cavity >= 0.0 {
            return false;
        }
        let mut m = f64::INFINITY;
        self.intracranial(&q, &parts, &mut m).label() == super::contrast::LABEL_BRAIN
    }

    /// Brain centre of mass on a grid of spacing `h` mm (construction frame).
    fn brain_centre_of_mass(&self, h: f64) -> V3 {
        use rayon::prelude::*;
        let ext = self.cav * 1.2 + v3(2.0, 2.0, 2.0);
        let n: [i64; 3] = std::array::from_fn(|a| (ext[a] / h).ceil() as i64);
        // Per-slab partial sums collected in order, then added sequentially:
        // the result does not depend on how rayon splits the work.
        let partial: Vec<(V3, usize)> = (-n[0]..=n[0])
            .into_par_iter()
            .map(|i| {
                let mut s = V3::zeros();
                let mut k = 0usize;
                for j in -n[1]..=n[1] {
                    for l in -n[2]..=n[2] {
                        // offset by half a cell so that the lattice is symmetric about x = 0
                        let c = v3((i as f64) * h, (j as f64 + 0.5) * h, (l as f64 + 0.5) * h);
                        if self.is_brain(&c) {
                            s += c;
                            k += 1;
                        }
                    }
                }
                (s, k)
            })
            .collect();
        let (sum, count) = partial
            .iter()
            .fold((V3::zeros(), 0usize), |a, b| (a.0 + b.0, a.1 + b.1));
        if count == 0 {
            V3::zeros()
        } else {
            sum / count as f64
        }
    }

    /// Tissue of a head-frame point if it lies in the fetal head (cranium,
    /// face, eyes); `None` outside it. Lowers `margin` to the nearest interface.
    pub fn head_tissue(&self, p_head: &V3, margin: &mut f64) -> Option<Tissue> {
        let c = p_head + self.com;
        let r = c.norm();
        if r > self.head_bound_r {
            *margin = margin.min(r - self.head_bound_r);
            return None;
        }
        let q = self.warp(&c);
        let qm = v3(q.x.abs(), q.y, q.z);
        // A lower bound of the cavity distance: its parts' bounding shapes
        // less the smooth blends. Far outside (no blend, skull or scalp can
        // reach the point) it replaces the full evaluation.
        let lb = ellipsoid(&q, &self.cav)
            .min((qm - self.cbl_bound.0).norm() - self.fossa_r)
            .min((q - self.stem_bound.0).norm() - self.stem_bound.1 - 1.5)
            - 3.5;
        let cav = if lb > self.t_skull + self.t_scalp + 16.0 {
            lb
        } else {
            let parts = self.cavity(&q, &qm, &c);
            if parts.cavity < 0.0 {
                *margin = margin.min(-parts.cavity);
                return Some(self.intracranial(&q, &parts, margin));
            }
            parts.cavity
        };
        *margin = margin.min(cav.abs());
        *margin = margin.min((cav - self.t_skull).abs());
        if cav < self.t_skull {
            return Some(Tissue::FetalBone);
        }
        // Eyes
        for i in 0..2 {
            let e = sphere(&c, &self.eyes[i], self.eye_r);
            *margin = margin.min(e.abs()).min((e - self.orbit_fat).abs());
            if e < 0.0 {
                let l = sphere(&c, &self.lens[i], self.lens_r);
                *margin = margin.min(l.abs());
                return Some(if l < 0.0 {
                    Tissue::Lens
                } else {
                    Tissue::Vitreous
                });
            }
            if e < self.orbit_fat && (c.y - self.eyes[i].y) < 0.2 * self.eye_r {
                return Some(Tissue::OrbitFat);
            }
        }
        let sb = ellipsoid_at(&c, &self.skull_base_c, &self.skull_base_r);
        *margin = margin.min(sb.abs());
        if sb < 0.0 {
            return Some(Tissue::FetalBone);
        }
        if self.has_face {
            let mouth = ellipsoid_at(&c, &self.mouth_c, &self.mouth_r);
            *margin = margin.min(mouth.abs());
            if mouth < 0.0 {
                return Some(Tissue::FetalFluid);
            }
        }
        let outer = smin(cav - self.t_skull - self.t_scalp, self.face(&c), 8.0);
        *margin = margin.min(outer.abs());
        if outer < 0.0 {
            Some(Tissue::FetalSoft)
        } else {
            None
        }
    }

    /// Tissue of a head-frame point in the fetal body (neck, torso, limbs).
    pub fn body_tissue(&self, p_head: &V3, margin: &mut f64) -> Option<Tissue> {
        let b = &self.body;
        let c = p_head + self.com;
        let r = (c - b.bound_c).norm();
        if r > b.bound_r {
            *margin = margin.min(r - b.bound_r);
            return None;
        }
        if let Some((pts, radii)) = &b.cord {
            let d = tube(&c, pts, radii);
            *margin = margin.min(d.abs());
            if d < 0.0 {
                return Some(Tissue::Cord);
            }
        }
        // Spinal canal and vertebrae (inside the neck and torso)
        let sp = tube(&c, &b.spine, &b.spine_r);
        *margin = margin
            .min(sp.abs())
            .min((sp - b.vertebra_t).abs())
            .min((sp + 0.45 * b.canal_r).abs());
        if sp < -0.45 * b.canal_r {
            return Some(Tissue::SpinalCord);
        }
        if sp < 0.0 {
            return Some(Tissue::Csf);
        }
        if sp < b.vertebra_t {
            return Some(Tissue::FetalBone);
        }
        let local = b.torso_axes.transpose() * (c - b.torso_c);
        let torso = ellipsoid(&local, &b.torso_r);
        *margin = margin.min(torso.abs());
        if torso < 0.0 {
            let organs: [(&(V3, V3), Tissue); 6] = [
                (&b.heart, Tissue::FetalHeart),
                (&b.lungs[0], Tissue::FetalLung),
                (&b.lungs[1], Tissue::FetalLung),
                (&b.stomach, Tissue::FetalFluid),
                (&b.bladder, Tissue::FetalFluid),
                (&b.liver, Tissue::FetalLiver),
            ];
            for ((oc, or), t) in organs {
                let d = ellipsoid_at(&local, oc, or);
                *margin = margin.min(d.abs());
                if d < 0.0 {
                    return Some(t);
                }
            }
            return Some(Tissue::FetalSoft);
        }
        let mut d = smin(
            torso,
            capsule(&c, &b.neck_a, &b.neck_b, b.neck_r, 1.1 * b.neck_r),
            10.0,
        );
        for l in &b.limbs {
            let ld = capsule(&c, &l.a, &l.b, l.ra, l.rb);
            let bone = ld + 0.6 * l.ra.min(l.rb);
            if ld < 0.0 {
                *margin = margin.min(bone.abs());
            }
            if bone < 0.0 {
                return Some(Tissue::FetalBone);
            }
            d = smin(d, ld, 4.0);
        }
        for (hc, hr) in &b.hands {
            d = smin(d, sphere(&c, hc, *hr), 3.0);
        }
        *margin = margin.min(d.abs());
        if d < 0.0 {
            Some(Tissue::FetalSoft)
        } else {
            None
        }
    }

    pub fn head_sphere_distance(&self, p_head: &V3) -> f64 {
        (p_head + self.com).norm() - self.head_bound_r
    }

    /// Eye centres in the head frame [left, right].
    pub fn eye_centres_head(&self) -> [V3; 2] {
        [self.eyes[0] - self.com, self.eyes[1] - self.com]
    }

    pub fn eye_radius(&self) -> f64 {
        self.eye_r
    }

    /// Lesion centre (head frame, unwarped approximation) and radius.
    pub fn lesion_head(&self) -> Option<(V3, f64)> {
        self.lesion
            .as_ref()
            .map(|l| (l.centre - self.com, l.radius))
    }

    /// Radius of a sphere about the head origin containing the head.
    pub fn head_radius(&self) -> f64 {
        self.head_bound_r + self.com.norm()
    }

    /// Cerebellum centre in the head frame (unwarped approximation).
    pub fn cerebellum_centre_head(&self) -> V3 {
        self.cbl_c - self.com
    }

    /// Direction of the body (neck) in the head frame.
    pub fn body_direction_head(&self) -> V3 {
        (self.body.torso_c - self.com).normalize()
    }
}

impl Body {
    fn placeholder() -> Body {
        Body {
            neck_a: V3::zeros(),
            neck_b: V3::zeros(),
            neck_r: 0.0,
            torso_c: V3::zeros(),
            torso_axes: Rotation3::identity(),
            torso_r: v3(1.0, 1.0, 1.0),
            lungs: [(V3::zeros(), v3(1.0, 1.0, 1.0)); 2],
            heart: (V3::zeros(), v3(1.0, 1.0, 1.0)),
            liver: (V3::zeros(), v3(1.0, 1.0, 1.0)),
            stomach: (V3::zeros(), v3(1.0, 1.0, 1.0)),
            bladder: (V3::zeros(), v3(1.0, 1.0, 1.0)),
            spine: vec![V3::zeros(), V3::zeros()],
            spine_r: vec![0.0, 0.0],
            canal_r: 0.0,
            vertebra_t: 0.0,
            limbs: Vec::new(),
            hands: Vec::new(),
            cord: None,
            bound_c: V3::zeros(),
            bound_r: 0.0,
        }
    }

    fn build(f: &Fetus, variation: Option<&Variation>, rng: &mut SimRng) -> Body {
        let ofd = f.bio.ofd_mm;
        let bpd = f.bio.bpd_mm;
        let flex = uniform(rng, -10.0, 35.0);
        let neck = variation.filter(|v| v.articulated_neck);
        let flex = neck.map_or(flex, |v| v.neck_flexion_deg).to_radians();
        // Lateral bend tilts the neck towards a shoulder (about e_y), rotation
        // turns the trunk about the neck; both are zero for a typical fetus.
        let bend = neck.map_or(0.0, |v| v.neck_bend_deg).to_radians();
        let twist = neck.map_or(0.0, |v| v.neck_rotation_deg).to_radians();
        let neck_dir = Rotation3::from_axis_angle(&Vector3::y_axis(), bend)
            * Rotation3::from_axis_angle(&Vector3::x_axis(), flex)
            * v3(0.0, -0.3, -1.0).normalize();
        let foramen = f.stem[2];
        let l_neck = 0.3 * ofd * jitter(rng, 0.1);
        let c7 = foramen + neck_dir * l_neck;
        let ant = (Vector3::y() - neck_dir * Vector3::y().dot(&neck_dir)).normalize();
        let ant = Rotation3::from_axis_angle(&Unit::new_normalize(neck_dir), twist) * ant;
        let lat = ant.cross(&neck_dir); // completes (lat, ant, caudal) right-handed
        let torso_r = v3(0.42 * ofd, 0.36 * ofd, 0.72 * ofd) * jitter(rng, 0.08);
        let torso_c = c7 + neck_dir * (torso_r.z * 0.95) + ant * (0.62 * torso_r.y);
        let torso_axes = Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_columns(&[
            lat, ant, neck_dir,
        ]));
        let tr = torso_r;
        let e = |x: f64, y: f64, z: f64| v3(x * tr.x, y * tr.y, z * tr.z);
        let lungs = [
            (e(-0.42, 0.0, -0.5), e(0.33, 0.55, 0.3)),
            (e(0.42, 0.0, -0.5), e(0.33, 0.55, 0.3)),
        ];
        // Local x is `lat` = ant × caudal; the fetal left is −x in the head frame.
        let left = if lat.x < 0.0 { 1.0 } else { -1.0 };
        let heart = (e(0.12 * left, 0.3, -0.45), e(0.3, 0.36, 0.2));
        let liver = (e(-0.2 * left, 0.1, -0.05), e(0.7, 0.7, 0.2));
        let stomach = (
            e(0.42 * left, 0.25, -0.05),
            e(0.2, 0.25, 0.12) * jitter(rng, 0.3),
        );
        let bladder = (e(0.0, 0.35, 0.72), e(0.18, 0.24, 0.12) * jitter(rng, 0.4));
        let canal_r = 0.06 * bpd;
        let vertebra_t = 0.07 * bpd;
        let spine = vec![
            foramen + v3(0.0, 0.0, 0.5 * canal_r),
            c7,
            c7 + neck_dir * (0.9 * tr.z) + ant * (0.08 * tr.y),
            c7 + neck_dir * (1.75 * tr.z) + ant * (0.3 * tr.y),
        ];
        let neck_a = v3(0.0, foramen.y + 0.15 * f.cer.y, foramen.z + 0.05 * f.cav.z);
        let neck_b = c7 + ant * (0.45 * tr.y);
        let neck_r = 0.27 * bpd * jitter(rng, 0.08);

        let mut limbs = Vec::new();
        let mut hands = Vec::new();
        let arm_r = 0.085 * ofd;
        for s in [-1.0, 1.0] {
            let shoulder =
                c7 + neck_dir * (0.15 * tr.z) + ant * (0.35 * tr.y) + lat * (s * 0.85 * tr.x);
            let d1 = (neck_dir * uniform(rng, 0.2, 1.0)
                + ant * uniform(rng, 0.0, 1.0)
                + lat * (s * uniform(rng, 0.0, 0.5)))
            .normalize();
            let elbow = shoulder + d1 * (0.5 * ofd);
            let d2 = (-neck_dir * uniform(rng, 0.0, 1.0) + ant * uniform(rng, 0.2, 1.0)
                - lat * (s * uniform(rng, 0.0, 0.6)))
            .normalize();
            let wrist = elbow + d2 * (0.45 * ofd);
            limbs.push(Limb {
                a: shoulder,
                b: elbow,
                ra: arm_r,
                rb: 0.8 * arm_r,
            });
            limbs.push(Limb {
                a: elbow,
                b: wrist,
                ra: 0.8 * arm_r,
                rb: 0.6 * arm_r,
            });
            hands.push((wrist + d2 * (0.5 * arm_r), 1.1 * arm_r));
            let hip = c7 + neck_dir * (1.65 * tr.z) + ant * (0.55 * tr.y) + lat * (s * 0.45 * tr.x);
            let d3 = (-neck_dir * uniform(rng, 0.3, 1.0)
                + ant * uniform(rng, 0.5, 1.0)
                + lat * (s * uniform(rng, 0.0, 0.4)))
            .normalize();
            let knee = hip + d3 * (0.6 * ofd);
            let d4 = (neck_dir * uniform(rng, 0.3, 1.0)
                + ant * uniform(rng, -0.2, 0.4)
                + lat * (s * uniform(rng, -0.2, 0.3)))
            .normalize();
            let ankle = knee + d4 * (0.55 * ofd);
            limbs.push(Limb {
                a: hip,
                b: knee,
                ra: 1.5 * arm_r,
                rb: 1.1 * arm_r,
            });
            limbs.push(Limb {
                a: knee,
                b: ankle,
                ra: 1.1 * arm_r,
                rb: 0.8 * arm_r,
            });
            hands.push((ankle + d4 * arm_r, 1.0 * arm_r));
        }
        if let Some(dir) = variation.and_then(|v| v.hand_to_head) {
            // The left or right arm (by the side the hand goes to) reaches the head surface.
            let s = if dir.x < 0.0 { -1.0 } else { 1.0 };
            let shoulder =
                c7 + neck_dir * (0.15 * tr.z) + ant * (0.35 * tr.y) + lat * (s * 0.85 * tr.x);
            let touch = f.com + dir * (0.5 * ofd + f.t_scalp + arm_r);
            let mid = (shoulder + touch) / 2.0;
            let reach = (touch - shoulder).norm();
            let out = (mid - f.com).normalize();
            let elbow = mid + out * (0.25 * reach).min(0.3 * ofd);
            let i = if s < 0.0 { 0 } else { 4 };
            limbs[i] = Limb {
                a: shoulder,
                b: elbow,
                ra: arm_r,
                rb: 0.8 * arm_r,
            };
            limbs[i + 1] = Limb {
                a: elbow,
                b: touch,
                ra: 0.8 * arm_r,
                rb: 0.6 * arm_r,
            };
            hands[i / 2] = (touch, 1.1 * arm_r);
        }
        let cord = variation.and_then(|v| v.cord_past_head).map(|dir| {
            // From the fetal abdomen, past the head surface, on towards the placenta.
            let navel = torso_c + ant * (0.95 * tr.y) + neck_dir * (0.3 * tr.z);
            let past = f.com + dir * (0.5 * ofd + f.t_scalp + 0.06 * bpd + 3.0);
            let beyond = past + (past - navel).normalize() * (0.6 * ofd) + dir * (0.3 * ofd);
            let mid = (navel + past) / 2.0 + dir * (0.3 * ofd);
            let r = (0.03 + 0.05 * (f.bio.ga_weeks - 18.0) / 20.0) * bpd;
            (vec![navel, mid, past, beyond], vec![r; 4])
        });
        let mut bound_r: f64 = torso_r.max() + 4.0;
        let bound_c = torso_c;
        let mut grow = |p: &V3, r: f64| bound_r = bound_r.max((p - bound_c).norm() + r + 6.0);
        grow(&neck_a, neck_r * 1.1);
        grow(&neck_b, neck_r * 1.1);
        for l in &limbs {
            grow(&l.a, l.ra);
            grow(&l.b, l.rb);
        }
        for (h, r) in &hands {
            grow(h, *r);
        }
        for s in &spine {
            grow(s, canal_r + vertebra_t);
        }
        if let Some((pts, r)) = &cord {
            for (p, r) in pts.iter().zip(r) {
                grow(p, *r);
            }
        }
        let spine_r = vec![canal_r; spine.len()];
        Body {
            neck_a,
            neck_b,
            neck_r,
            torso_c,
            torso_axes,
            torso_r,
            lungs,
            heart,
            liver,
            stomach,
            bladder,
            spine,
            spine_r,
            canal_r,
            vertebra_t,
            limbs,
            hands,
            cord,
            bound_c,
            bound_r,
        }
    }
}

/// Lesion intensity (relative to amniotic fluid) for each kind.
pub fn lesion_intensity(kind: LesionKind) -> f64 {
    match kind {
        LesionKind::Cyst => 0.9,
        LesionKind::Hemorrhage => 0.1,
    }
}

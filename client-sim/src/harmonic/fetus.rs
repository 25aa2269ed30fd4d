//! The fetus of the harmonic family: every organ is a star-shaped surface.
//!
//! Built in a *construction* frame centred on the cranium with the head
//! frame's axes (x left→right, y posterior→anterior, z inferior→superior).
//! The cranium is three nested surfaces sharing one radial function (inner
//! table, outer table, scalp: the same r(u) plus per-layer thicknesses),
//! dented where the orbits are so that the eyes sit outside the cranial
//! cavity, below the frontal lobes. The brain envelope is the cavity minus a
//! CSF layer of varying thickness; each hemisphere is its own star shape
//! (mirror images of one another, plus a small petalia), cut by the midline
//! fissure above and around the corpus callosum; the cerebellum sits in the
//! posterior fossa below a CSF gap (the tentorium); the brainstem runs from
//! the midbrain through the foramen magnum into the neck (brain inside the
//! cranial cavity, cord below). Two globes in front, a crude facial mass
//! around them, no nose or mouth. The neck and trunk hang off the skull base
//! at a random flexion and lateral bend; arms and legs at random.
//!
//! The brain centre of mass is measured on the final label geometry (a
//! 1.25 mm lattice) and becomes the head origin; the eyes are placed from it
//! by the annotation rule of E(3)-Pose (their midpoint on the mid-sagittal
//! plane, 25° below e_y).

use nalgebra::{Matrix3, Rotation3, Vector3};

use super::contrast::{LABEL_BRAIN, Tissue};
use super::growth::Growth;
use super::shape::{
    Bump, EVEN_IN_X, N_SH, Radial, StarShape, V3, limit_coeffs, sphere_directions, v3,
};
use crate::rng::{SimRng, uniform, unit_vector};

/// Angle between e_y and the direction from the brain centre of mass to the
/// eye midpoint (the eyes below), as the annotation rule assumes.
pub const EYE_DEPRESSION_DEG: f64 = 25.0;

fn jitter(rng: &mut SimRng, rel: f64) -> f64 {
    uniform(rng, 1.0 - rel, 1.0 + rel)
}

/// Random harmonic coefficients: symmetric terms within ±`sym`, the others within ±`asym`.
fn coeffs(rng: &mut SimRng, sym: f64, asym: f64) -> [f64; N_SH] {
    let mut c = [0.0; N_SH];
    for (i, v) in c.iter_mut().enumerate() {
        let a = if EVEN_IN_X[i] { sym } else { asym };
        *v = uniform(rng, -a, a);
    }
    c
}

/// A rotation whose local z is `axis` and local x is as close to `x` as possible,
/// as a local-from-parent matrix (rows: local axes).
fn frame_along(axis: &V3, x: &V3) -> Matrix3<f64> {
    let z = axis.normalize();
    let mut xx = x - z * x.dot(&z);
    if xx.norm() < 1e-6 {
        xx = z.cross(&V3::y());
    }
    let xx = xx.normalize();
    let y = z.cross(&xx);
    Matrix3::from_rows(&[xx.transpose(), y.transpose(), z.transpose()])
}

fn mirror(s: f64) -> Matrix3<f64> {
    Matrix3::from_diagonal(&v3(s, 1.0, 1.0))
}

#[derive(Debug, Clone)]
struct Limb {
    shape: StarShape,
}

#[derive(Debug, Clone)]
struct Body {
    neck: StarShape,
    torso: StarShape,
    spine: StarShape,
    lungs: [StarShape; 2],
    liver: StarShape,
    stomach: StarShape,
    limbs: Vec<Limb>,
    bound_c: V3,
    bound_r: f64,
    torso_c: V3,
}

/// The cranium's shared radial function and layer thicknesses.
#[derive(Debug, Clone)]
struct Cranium {
    radial: Radial,
    t_skull: f64,
    d_skull: [f64; N_SH],
    t_scalp: f64,
    d_scalp: [f64; N_SH],
    t_csf: f64,
    d_csf: [f64; N_SH],
    t_cortex: f64,
    sylvian: [Bump; 2],
}

#[derive(Debug, Clone)]
pub(crate) struct Fetus {
    pub growth: Growth,
    cranium: Cranium,
    orbit_dents: Vec<Bump>,
    cavity: StarShape,
    skull_out: StarShape,
    scalp_out: StarShape,
    brain_env: StarShape,
    cortex_env: StarShape,
    hemis: [StarShape; 2],
    hemi_core: [StarShape; 2],
    fis_half: f64,
    cc_y: (f64, f64),
    cc_top: f64,
    cerebellum: StarShape,
    tentorium: StarShape,
    tent_core: StarShape,
    stem: StarShape,
    ventricles: Vec<StarShape>,
    deep: Vec<StarShape>,
    font_dir: V3,
    font_angle: f64,
    suture_half: f64,
    eye_r: f64,
    eye_dist: f64,
    globes: [StarShape; 2],
    lenses: [StarShape; 2],
    eyes: [V3; 2],
    gaze: [V3; 2],
    fat_r: f64,
    lid: f64,
    face: StarShape,
    bound_r: f64,
    body: Body,
    /// Brain centre of mass (construction frame): the head origin.
    pub com: V3,
}

impl Fetus {
    pub fn build(growth: Growth, rng: &mut SimRng) -> Fetus {
        let g = ((growth.ga_weeks - 18.0) / 20.0).clamp(0.0, 1.0);
        let t_skull = growth.skull_mm;
        let t_scalp = (1.2 + 2.3 * g) * jitter(rng, 0.25);
        let t_csf = (2.4 + 1.6 * (1.0 - g)) * jitter(rng, 0.25);
        let t_cortex = (1.0 + 1.0 * g) * jitter(rng, 0.15);
        let (a, b) = (growth.width_mm / 2.0, growth.length_mm / 2.0);
        let h = uniform(rng, 0.74, 0.84) * b;
        let cav = v3(a - t_skull, b - t_skull, h - t_skull);

        // The cranial cavity: ellipsoid, low-order harmonics, the shape of the base.
        let mut c = coeffs(rng, 0.015, 0.006);
        c[1] += uniform(rng, -0.03, 0.03); // frontal vs occipital fullness
        c[2] += uniform(rng, 0.0, 0.04); // higher vertex than base
        c[4] += uniform(rng, -0.04, 0.02); // sloping forehead
        c[5] += uniform(rng, -0.04, 0.02);
        c[7] += uniform(rng, -0.02, 0.02);
        limit_coeffs(&mut c, 0.1);
        let mut radial = Radial::ellipsoid(cav)
            .with_coeffs(c)
            // flat anterior cranial base (above the orbits and the face)
            .with_bump(Bump::Gauss {
                dir: v3(0.0, 0.45, -0.9).normalize(),
                kappa: 4.0,
                amp: -0.1 * cav.z * jitter(rng, 0.3),
            })
            // deep posterior fossa
            .with_bump(Bump::Gauss {
                dir: v3(0.0, -0.55, -0.83).normalize(),
                kappa: 7.0,
                amp: 0.03 * cav.z * jitter(rng, 0.5),
            });
        let temporal = 0.03 * cav.z * jitter(rng, 0.5);
        for s in [-1.0, 1.0] {
            radial = radial.with_bump(Bump::Gauss {
                dir: v3(0.7 * s, 0.2, -0.68).normalize(),
                kappa: 8.0,
                amp: temporal,
            });
        }
        let sylv = -(1.0 + 3.0 * g) * jitter(rng, 0.3);
        let sylv_k = uniform(rng, 20.0, 35.0);
        let sylvian = [-1.0, 1.0].map(|s| Bump::Gauss {
            dir: v3(s, 0.15, -0.05).normalize(),
            kappa: sylv_k,
            amp: sylv,
        });
        let cranium = Cranium {
            radial,
            t_skull,
            d_skull: {
                let mut d = coeffs(rng, 0.1, 0.03);
                limit_coeffs(&mut d, 0.25);
                d
            },
            t_scalp,
            d_scalp: {
                let mut d = coeffs(rng, 0.15, 0.05);
                limit_coeffs(&mut d, 0.25);
                d
            },
            t_csf,
            d_csf: {
                let mut d = coeffs(rng, 0.25, 0.05);
                limit_coeffs(&mut d, 0.6);
                d
            },
            t_cortex,
            sylvian,
        };

        // Hemispheres: mirror images about x = 0, lateral = local +x.
        let hemi_c = v3(0.4 * cav.x, -0.02 * cav.y * jitter(rng, 1.0), 0.06 * cav.z);
        let hemi_semi = v3(0.64 * cav.x, 1.0 * cav.y, 0.95 * cav.z) * jitter(rng, 0.03);
        let mut hc = coeffs(rng, 0.03, 0.03);
        limit_coeffs(&mut hc, 0.08);
        let petalia = uniform(rng, 0.0, 0.012);
        let temporal_pole = 0.05 * cav.z * jitter(rng, 0.4);
        let hemis: [StarShape; 2] = [-1.0, 1.0].map(|s| {
            let mut c = hc;
            c[1] += s * petalia; // the right frontal pole a little fuller
            let r = Radial::ellipsoid(hemi_semi)
                .with_coeffs(c)
                .with_bump(Bump::Gauss {
                    dir: v3(0.55, 0.5, -0.67).normalize(),
                    kappa: 6.0,
                    amp: temporal_pole,
                });
            StarShape::new(v3(s * hemi_c.x, hemi_c.y, hemi_c.z), mirror(s), r)
        });
        let hemi_core = [0, 1].map(|i| {
            let h = &hemis[i];
            StarShape::new(
                h.centre,
                h.frame,
                h.radial.offset_by(-t_cortex, [0.0; N_SH]),
            )
        });
        let fis_half = (0.6 + 0.6 * (1.0 - g)) * jitter(rng, 0.2);
        let cc_y = (
            -0.4 * cav.y * jitter(rng, 0.08),
            0.36 * cav.y * jitter(rng, 0.08),
        );
        let cc_top = 0.2 * cav.z * jitter(rng, 0.1);

        // Cerebellum in the posterior fossa, a CSF gap (tentorium) around it.
        let cbl_c = v3(
            0.0,
            -0.6 * cav.y * jitter(rng, 0.04),
            -0.52 * cav.z * jitter(rng, 0.05),
        );
        let cbl_semi = v3(
            growth.tcd_mm / 2.0,
            0.2 * cav.y * jitter(rng, 0.08),
            0.22 * cav.z * jitter(rng, 0.08),
        );
        let mut cc = coeffs(rng, 0.03, 0.0);
        limit_coeffs(&mut cc, 0.08);
        let cbl_r = Radial::ellipsoid(cbl_semi)
            .with_coeffs(cc)
            .with_bump(Bump::Gauss {
                dir: v3(0.0, -1.0, -0.3).normalize(),
                kappa: 40.0,
                amp: -1.5,
            });
        let gap = (1.2 + 0.6 * g) * jitter(rng, 0.2);
        let cerebellum = StarShape::at(cbl_c, cbl_r.clone());
        let tentorium = StarShape::at(cbl_c, cbl_r.offset_by(gap, [0.0; N_SH]));
        let tent_core = StarShape::at(cbl_c, cbl_r.offset_by(gap + t_cortex, [0.0; N_SH]));

        // Brainstem: midbrain to below the foramen magnum, with a pontine bulge.
        let top = v3(0.0, -0.1 * cav.y, -0.12 * cav.z);
        let bottom = v3(0.0, -0.32 * cav.y * jitter(rng, 0.2), -1.15 * cav.z);
        let axis = top - bottom;
        let sr = jitter(rng, 0.1);
        let stem_r = Radial::ellipsoid(v3(0.15 * cav.x * sr, 0.14 * cav.x * sr, axis.norm() / 2.0))
            .with_bump(Bump::Gauss {
                dir: v3(0.0, 1.0, 0.35).normalize(),
                kappa: 10.0,
                amp: 0.3 * 0.14 * cav.x * sr,
            });
        let stem = StarShape::new((top + bottom) / 2.0, frame_along(&axis, &V3::x()), stem_r);

        // Ventricles (right side mirrored) and the third ventricle.
        let vm = uniform(rng, 0.8, 1.2) * (1.0 + 0.4 * (1.0 - g));
        let mut ventricles = Vec::new();
        for s in [-1.0, 1.0] {
            let mut bend = [0.0; N_SH];
            bend[4] = -0.12;
            bend[1] = -0.05;
            let body =
                Radial::ellipsoid(v3(2.0 * vm, 0.48 * cav.y, 0.09 * cav.z + 1.0)).with_coeffs(bend);
            ventricles.push(StarShape::new(
                v3(s * 0.2 * cav.x, -0.02 * cav.y, 0.15 * cav.z),
                mirror(s),
                body,
            ));
            let atrium = Radial::ellipsoid(v3(3.2 * vm, 0.15 * cav.y, 3.0 * vm));
            ventricles.push(StarShape::new(
                v3(s * 0.27 * cav.x, -0.42 * cav.y, 0.1 * cav.z),
                mirror(s),
                atrium,
            ));
            let horn = Radial::ellipsoid(v3(1.4 * vm, 0.2 * cav.y, 1.4 * vm));
            ventricles.push(StarShape::new(
                v3(s * 0.42 * cav.x, -0.02 * cav.y, -0.3 * cav.z),
                mirror(s),
                horn,
            ));
        }
        ventricles.push(StarShape::at(
            v3(0.0, -0.08 * cav.y, -0.05 * cav.z),
            Radial::ellipsoid(v3(0.9, 0.15 * cav.y, 0.12 * cav.z)),
        ));
        let mut deep = Vec::new();
        for s in [-1.0, 1.0] {
            deep.push(StarShape::at(
                v3(s * 0.13 * cav.x, -0.14 * cav.y, -0.02 * cav.z),
                Radial::ellipsoid(v3(0.12 * cav.x, 0.16 * cav.y, 0.13 * cav.z) * jitter(rng, 0.08)),
            ));
            deep.push(StarShape::at(
                v3(s * 0.3 * cav.x, 0.08 * cav.y, 0.02 * cav.z),
                Radial::ellipsoid(v3(0.09 * cav.x, 0.18 * cav.y, 0.15 * cav.z) * jitter(rng, 0.08)),
            ));
        }

        let eye_r = growth.ocular_mm / 2.0;
        let eye_dist = uniform(rng, 0.36, 0.42) * growth.length_mm;
        let fat_r = eye_r + 1.0 + 0.02 * growth.bpd_mm;
        let lid = 1.0 + 0.012 * growth.bpd_mm;
        let placeholder = StarShape::at(V3::zeros(), Radial::ellipsoid(v3(1.0, 1.0, 1.0)));
        let mut f = Fetus {
            growth,
            cavity: placeholder.clone(),
            skull_out: placeholder.clone(),
            scalp_out: placeholder.clone(),
            brain_env: placeholder.clone(),
            cortex_env: placeholder.clone(),
            cranium,
            orbit_dents: Vec::new(),
            hemis,
            hemi_core,
            fis_half,
            cc_y,
            cc_top,
            cerebellum,
            tentorium,
            tent_core,
            stem,
            ventricles,
            deep,
            font_dir: v3(0.0, 0.35, 0.94).normalize(),
            font_angle: (0.18 - 0.08 * g) * jitter(rng, 0.2),
            suture_half: 0.4 + 0.3 * (1.0 - g),
            eye_r,
            eye_dist,
            globes: [placeholder.clone(), placeholder.clone()],
            lenses: [placeholder.clone(), placeholder.clone()],
            eyes: [V3::zeros(); 2],
            gaze: [V3::y(); 2],
            fat_r,
            lid,
            face: placeholder.clone(),
            bound_r: 0.0,
            body: Body {
                neck: placeholder.clone(),
                torso: placeholder.clone(),
                spine: placeholder.clone(),
                lungs: [placeholder.clone(), placeholder.clone()],
                liver: placeholder.clone(),
                stomach: placeholder.clone(),
                limbs: Vec::new(),
                bound_c: V3::zeros(),
                bound_r: 0.0,
                torso_c: v3(0.0, 0.0, -1.0),
            },
            com: V3::zeros(),
        };
        // Centre of mass: guess, dent the orbits there, measure coarsely, dent
        // again, measure finely; then place the eyes from the final measure.
        let guess = v3(0.0, -0.03 * cav.y, -0.05 * cav.z);
        f.place_eyes(guess);
        f.fit_orbits();
        f.update_bound();
        let com1 = f.brain_centre_of_mass(2.5);
        f.place_eyes(com1);
        f.fit_orbits();
        f.update_bound();
        let com2 = f.brain_centre_of_mass(1.25);
        f.place_eyes(com2);
        f.build_face(rng);
        f.update_bound();
        // The eyes moved by |com2 − com1| at most: measure once more on the final geometry.
        let com = f.brain_centre_of_mass(1.25);
        f.com = com;
        f.place_eyes(com);
        f.body = Body::build(&f, rng);
        f
    }

    /// The eyes from a brain centre of mass: the midpoint `eye_dist` away,
    /// 25° below e_y on x = 0, the globes ± half the separation along x.
    fn place_eyes(&mut self, com: V3) {
        let (s, c) = EYE_DEPRESSION_DEG.to_radians().sin_cos();
        let mid = v3(0.0, com.y + self.eye_dist * c, com.z - self.eye_dist * s);
        let half = self.growth.eye_separation_mm / 2.0;
        let r = self.eye_r;
        for (i, side) in [(0usize, -1.0), (1, 1.0)] {
            let e = mid + v3(side * half, 0.0, 0.0);
            self.eyes[i] = e;
            // globes look forward and a little outward
            let gaze = v3(0.2 * side, 1.0, 0.0).normalize();
            self.gaze[i] = gaze;
            self.globes[i] = StarShape::at(e, Radial::ellipsoid(v3(r, r, r)));
            self.lenses[i] = StarShape::new(
                e + gaze * (0.68 * r),
                frame_along(&gaze, &V3::x()),
                Radial::ellipsoid(v3(0.32 * r, 0.32 * r, 0.17 * r)),
            );
        }
    }

    /// The layered cranium from its radial function (with its current dents).
    fn build_cranium(&mut self) {
        let k = &self.cranium;
        let o = V3::zeros();
        let id = Matrix3::identity();
        let mut radial = k.radial.clone();
        radial.bumps.extend(self.orbit_dents.iter().copied());
        self.cavity = StarShape::new(o, id, radial.clone());
        self.skull_out = StarShape::new(o, id, radial.offset_by(k.t_skull, k.d_skull));
        let mut scalp = radial.offset_by(k.t_skull + k.t_scalp, [0.0; N_SH]);
        // thickness t_skull·(1 + d_skull·Y) + t_scalp·(1 + d_scalp·Y)
        let tt = k.t_skull + k.t_scalp;
        for i in 0..N_SH {
            scalp.offset_coeffs[i] = (k.t_skull * k.d_skull[i] + k.t_scalp * k.d_scalp[i]) / tt;
        }
        self.scalp_out = StarShape::new(o, id, scalp);
        let mut env = radial.offset_by(-k.t_csf, k.d_csf);
        env.bumps.extend(k.sylvian);
        self.brain_env = StarShape::new(o, id, env.clone());
        let tc = k.t_csf + k.t_cortex;
        let mut core = env;
        core.offset = -tc;
        for i in 0..N_SH {
            core.offset_coeffs[i] = k.d_csf[i] * k.t_csf / tc;
        }
        self.cortex_env = StarShape::new(o, id, core);
    }

    /// Dents the cranium (all layers) so that each globe, with its orbital
    /// fat and a millimetre to spare, lies outside the scalp surface.
    fn fit_orbits(&mut self) {
        let clear = self.fat_r + 1.0;
        let probe = sphere_directions(240);
        let scalp_t = self.cranium.t_skull + self.cranium.t_scalp;
        let base = &self.cranium.radial;
        let mut dents = [(V3::zeros(), 0.0, 0.0); 2];
        for (i, e) in self.eyes.iter().enumerate() {
            let d = e.norm();
            let dir = e / d;
            let r0 = base.at(&dir) + scalp_t;
            let amp = (r0 - (d - clear)).max(0.0) + 0.5;
            let sigma = (clear / d).min(0.95).asin();
            dents[i] = (dir, 1.0 / (sigma * sigma), amp);
        }
        let dented = |dents: &[(V3, f64, f64); 2]| {
            let mut r = base.clone();
            for &(dir, kappa, amp) in dents {
                r.bumps.push(Bump::Gauss {
                    dir,
                    kappa,
                    amp: -amp,
                });
            }
            r
        };
        for _ in 0..80 {
            let radial = dented(&dents);
            // the scalp's thickness is at most 1.25 × nominal (limited coefficients)
            let in_scalp = |p: &V3| {
                let r = p.norm();
                r < radial.at(&(p / r)) + scalp_t * 1.3
            };
            let mut ok = true;
            for (i, e) in self.eyes.iter().enumerate() {
                if probe.iter().any(|u| in_scalp(&(e + u * clear))) {
                    ok = false;
                    dents[i].2 += 0.5 + 0.1 * dents[i].2;
                    dents[i].1 *= 0.93;
                }
            }
            if ok {
                break;
            }
        }
        self.orbit_dents = dented(&dents).bumps.split_off(base.bumps.len());
        self.build_cranium();
    }

    /// The facial mass: around and behind the globes, grown until it covers
    /// each globe with its lid and fills the gap to the cranium.
    fn build_face(&mut self, rng: &mut SimRng) {
        let r = self.eye_r;
        let mid = (self.eyes[0] + self.eyes[1]) / 2.0;
        let half = self.growth.eye_separation_mm / 2.0;
        let centre = mid + v3(0.0, -r, -1.2 * r);
        let mut semi = v3(half + 1.6 * r, 2.3 * r, 2.1 * r) * jitter(rng, 0.05);
        let mut c = coeffs(rng, 0.04, 0.0);
        limit_coeffs(&mut c, 0.08);
        let cover = r + self.lid.max(self.fat_r - r) + 0.5;
        let probe = sphere_directions(240);
        let mut face = StarShape::at(centre, Radial::ellipsoid(semi).with_coeffs(c));
        for _ in 0..40 {
            let covered = self.eyes.iter().all(|e| {
                probe.iter().all(|u| {
                    let p = e + u * cover;
                    face.contains(&p) || self.scalp_out.contains(&p)
                })
            });
            if covered {
                break;
            }
            semi *= 1.04;
            face = StarShape::at(centre, Radial::ellipsoid(semi).with_coeffs(c));
        }
        self.face = face;
    }

    fn update_bound(&mut self) {
        let mut b = self.scalp_out.bound();
        b = b.max(self.face.centre.norm() + self.face.bound());
        b = b.max(self.stem.centre.norm() + self.stem.bound());
        for e in &self.eyes {
            b = b.max(e.norm() + self.fat_r);
        }
        self.bound_r = b + 1.0;
    }

    /// Midline fissure (widened by `extra`): between the hemispheres above
    /// the corpus callosum, and all the way down in front of and behind it.
    #[inline]
    fn in_fissure(&self, c: &V3, m: &mut f64, extra: f64) -> bool {
        let hw = self.fis_half + extra;
        let ax = c.x.abs();
        *m = m.min((ax - hw).abs());
        if ax >= hw {
            return false;
        }
        let top = self.cc_top - extra;
        *m = m.min((c.z - top).abs());
        if c.z > top {
            return true;
        }
        let (y0, y1) = (self.cc_y.0 - extra, self.cc_y.1 + extra);
        *m = m.min((c.y - y0).abs()).min((c.y - y1).abs());
        c.y < y0 || c.y > y1
    }

    /// Anterior fontanelle (a cone about `font_dir`) and sagittal suture: membrane, not bone.
    #[inline]
    fn in_suture(&self, c: &V3, m: &mut f64) -> bool {
        let r = c.norm().max(1e-9);
        let theta = (c.dot(&self.font_dir) / r).clamp(-1.0, 1.0).acos();
        let dt = (theta - self.font_angle).abs();
        *m = m.min(if dt < std::f64::consts::FRAC_PI_2 {
            r * dt.sin()
        } else {
            r
        });
        if theta < self.font_angle {
            return true;
        }
        *m = m.min(c.z.abs());
        if c.z <= 0.0 {
            return false;
        }
        *m = m.min((c.x.abs() - self.suture_half).abs());
        c.x.abs() < self.suture_half
    }

    fn intracranial(&self, c: &V3, m: &mut f64) -> Tissue {
        if !self.brain_env.inside(c, m) {
            return Tissue::Csf;
        }
        if self.cerebellum.inside(c, m) {
            return Tissue::Cerebellum;
        }
        if self.tentorium.inside(c, m) || self.in_fissure(c, m, 0.0) {
            return Tissue::Csf;
        }
        let h0 = self.hemis[0].inside(c, m);
        let h1 = self.hemis[1].inside(c, m);
        if !(h0 || h1) {
            return Tissue::Csf;
        }
        for v in &self.ventricles {
            if v.inside(c, m) {
                return Tissue::Ventricle;
            }
        }
        for d in &self.deep {
            if d.inside(c, m) {
                return Tissue::DeepGrey;
            }
        }
        let core = self.cortex_env.inside(c, m)
            && ((h0 && self.hemi_core[0].inside(c, m)) || (h1 && self.hemi_core[1].inside(c, m)))
            && !self.tent_core.inside(c, m)
            && !self.in_fissure(c, m, self.cranium.t_cortex);
        if core {
            Tissue::WhiteMatter
        } else {
            Tissue::Cortex
        }
    }

    /// The tissue of the fetal head at a construction-frame point; `None`
    /// outside the head (cranium, eyes, orbits, face). Lowers `m` to a lower
    /// bound of the distance to the nearest interface.
    pub fn head_tissue(&self, c: &V3, m: &mut f64) -> Option<Tissue> {
        let r = c.norm();
        if r > self.bound_r {
            *m = m.min(r - self.bound_r);
            return None;
        }
        for i in 0..2 {
            if self.globes[i].inside(c, m) {
                return Some(if self.lenses[i].inside(c, m) {
                    Tissue::Lens
                } else {
                    Tissue::Vitreous
                });
            }
        }
        if self.stem.inside(c, m) {
            return Some(if self.cavity.inside(c, m) {
                Tissue::Brainstem
            } else {
                Tissue::Cord
            });
        }
        if self.scalp_out.inside(c, m) {
            if !self.skull_out.inside(c, m) {
                return Some(Tissue::Skin);
            }
            if !self.cavity.inside(c, m) {
                return Some(if self.in_suture(c, m) {
                    Tissue::Skin
                } else {
                    Tissue::Skull
                });
            }
            return Some(self.intracranial(c, m));
        }
        for i in 0..2 {
            let d = c - self.eyes[i];
            let dist = d.norm();
            *m = m.min((dist - self.fat_r).abs());
            if dist < self.fat_r {
                let front = d.dot(&self.gaze[i]) - 0.2 * self.eye_r;
                *m = m.min(front.abs());
                if front < 0.0 {
                    return Some(Tissue::OrbitFat);
                }
            }
        }
        if self.face.inside(c, m) {
            return Some(Tissue::Skin);
        }
        None
    }

    /// Neck, trunk and limbs at a construction-frame point (the caller
    /// clips them to the amniotic cavity).
    pub fn body_tissue(&self, c: &V3, m: &mut f64) -> Option<Tissue> {
        let b = &self.body;
        let d = (c - b.bound_c).norm() - b.bound_r;
        if d > 0.0 {
            *m = m.min(d);
            return None;
        }
        if b.torso.inside(c, m) {
            if b.spine.inside(c, m) {
                return Some(Tissue::Spine);
            }
            if b.lungs.iter().any(|l| l.inside(c, m)) {
                return Some(Tissue::Lung);
            }
            if b.liver.inside(c, m) {
                return Some(Tissue::Liver);
            }
            if b.stomach.inside(c, m) {
                return Some(Tissue::Stomach);
            }
            return Some(Tissue::Body);
        }
        if b.neck.inside(c, m) {
            return Some(if b.spine.inside(c, m) {
                Tissue::Spine
            } else {
                Tissue::Body
            });
        }
        for l in &b.limbs {
            if l.shape.inside(c, m) {
                return Some(Tissue::Limb);
            }
        }
        None
    }

    fn is_brain(&self, c: &V3) -> bool {
        let mut m = f64::INFINITY;
        self.head_tissue(c, &mut m)
            .is_some_and(|t| t.label() == LABEL_BRAIN)
    }

    /// Brain centre of mass on a lattice of spacing `h` (symmetric about x = 0).
    fn brain_centre_of_mass(&self, h: f64) -> V3 {
        use rayon::prelude::*;
        let ext = self
            .brain_env
            .bound()
            .max(self.stem.centre.norm() + self.stem.bound())
            + 2.0;
        let n = (ext / h).ceil() as i64;
        // Per-slab sums collected in order and added sequentially: the result
        // does not depend on how rayon splits the work.
        let partial: Vec<(V3, usize)> = (-n..=n)
            .into_par_iter()
            .map(|i| {
                let mut s = V3::zeros();
                let mut k = 0usize;
                for j in -n..=n {
                    for l in -n..=n {
                        let c = v3(i as f64 * h, (j as f64 + 0.5) * h, (l as f64 + 0.5) * h);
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

    /// Eye centres in the head frame, [left, right].
    pub fn eye_centres_head(&self) -> [V3; 2] {
        [self.eyes[0] - self.com, self.eyes[1] - self.com]
    }

    pub fn eye_radius(&self) -> f64 {
        self.eye_r
    }

    /// Radius of a sphere about the head origin containing the head.
    pub fn head_radius(&self) -> f64 {
        self.com.norm() + self.bound_r
    }

    /// Signed distance from a head-frame point to the head's bounding sphere.
    #[inline]
    pub fn head_sphere_distance(&self, p_head: &V3) -> f64 {
        (p_head + self.com).norm() - self.bound_r
    }

    /// Unit direction (head frame) from the head origin to the trunk's centre.
    pub fn body_direction_head(&self) -> V3 {
        (self.body.torso_c - self.com).normalize()
    }

    pub fn cerebellum_centre_head(&self) -> V3 {
        self.cerebellum.centre - self.com
    }
}

impl Body {
    fn build(f: &Fetus, rng: &mut SimRng) -> Body {
        let bpd = f.growth.bpd_mm;
        let cav = f.cavity.radial.semi;
        let n0 = v3(0.0, -0.25 * cav.y, -0.85 * cav.z);
        // neutral neck: down and a little back; then flexion (+: chin to chest) and lateral bend
        let r0 = Rotation3::from_axis_angle(&Vector3::x_axis(), (-0.3f64).atan());
        let flex =
            Rotation3::from_axis_angle(&Vector3::x_axis(), uniform(rng, -35.0, 35.0).to_radians());
        let bend =
            Rotation3::from_axis_angle(&Vector3::y_axis(), uniform(rng, -25.0, 25.0).to_radians());
        let rb = bend * flex * r0;
        let lat: V3 = rb * V3::x();
        let ant: V3 = rb * V3::y();
        let cran: V3 = rb * V3::z();
        let down = -cran;
        let frame: Matrix3<f64> = rb.matrix().transpose();
        let ln = 0.3 * bpd * jitter(rng, 0.15);
        let neck = StarShape::new(
            n0 + down * (0.5 * ln),
            frame,
            Radial::ellipsoid(v3(0.3 * bpd, 0.27 * bpd, 0.5 * ln + 0.22 * bpd)),
        );
        let t = 1.8 * bpd * jitter(rng, 0.08);
        let torso_c = n0 + down * (ln + 0.5 * t);
        let mut tc = coeffs(rng, 0.04, 0.01);
        limit_coeffs(&mut tc, 0.1);
        let torso = StarShape::new(
            torso_c,
            frame,
            Radial::ellipsoid(v3(0.5 * bpd, 0.42 * bpd, 0.5 * t) * jitter(rng, 0.08))
                .with_coeffs(tc),
        );
        let spine = StarShape::new(
            torso_c - ant * (0.3 * bpd) + cran * (0.08 * t),
            frame,
            Radial::ellipsoid(v3(0.05 * bpd, 0.05 * bpd, 0.5 * t + 0.3 * ln)),
        );
        let lungs = [-1.0, 1.0].map(|s| {
            StarShape::new(
                torso_c + lat * (s * 0.2 * bpd) + cran * (0.22 * t) + ant * (0.02 * bpd),
                frame,
                Radial::ellipsoid(v3(0.17 * bpd, 0.25 * bpd, 0.2 * t)),
            )
        });
        let liver = StarShape::new(
            torso_c + lat * (0.1 * bpd) + ant * (0.05 * bpd) - cran * (0.02 * t),
            frame,
            Radial::ellipsoid(v3(0.35 * bpd, 0.3 * bpd, 0.13 * t)),
        );
        let stomach = StarShape::new(
            torso_c - lat * (0.2 * bpd) + ant * (0.1 * bpd) - cran * (0.03 * t),
            frame,
            Radial::ellipsoid(v3(0.1 * bpd, 0.08 * bpd, 0.1 * t) * jitter(rng, 0.3)),
        );
        let mut limbs = Vec::new();
        for (s, arm) in [(-1.0, true), (1.0, true), (-1.0, false), (1.0, false)] {
            if uniform(rng, 0.0, 1.0) > 0.85 {
                continue;
            }
            let (root, len, rad, w) = if arm {
                (
                    torso_c + lat * (s * 0.48 * bpd) + cran * (0.36 * t),
                    0.9 * bpd,
                    0.08 * bpd,
                    lat * (0.3 * s) + ant * 0.8 + cran * uniform(rng, -0.5, 0.9),
                )
            } else {
                (
                    torso_c + lat * (s * 0.25 * bpd) - cran * (0.45 * t),
                    1.1 * bpd,
                    0.1 * bpd,
                    lat * (0.2 * s) + ant * 0.8 + cran * uniform(rng, -0.2, 0.8),
                )
            };
            let w = (w + unit_vector(rng) * 0.5).normalize();
            let len = len * jitter(rng, 0.1);
            limbs.push(Limb {
                shape: StarShape::new(
                    root + w * (0.5 * len),
                    frame_along(&w, &lat),
                    Radial::ellipsoid(v3(rad, rad, 0.5 * len)),
                ),
            });
        }
        let mut parts: Vec<&StarShape> = vec![&neck, &torso];
        parts.extend(limbs.iter().map(|l| &l.shape));
        let bound_c = torso_c;
        let bound_r = parts
            .iter()
            .map(|p| (p.centre - bound_c).norm() + p.bound())
            .fold(0.0, f64::max)
            + 1.0;
        Body {
            neck,
            torso,
            spine,
            lungs,
            liver,
            stomach,
            limbs,
            bound_c,
            bound_r,
            torso_c,
        }
    }
}

//! Uterus, placenta, amniotic fluid and the mother of the harmonic family,
//! fixed in the world (LPS: the mother's anterior is −y, superior +z).
//!
//! The uterine cavity is a star shape (tilted up to 25°); the myometrium is
//! the same surface grown by a varying thickness; the placenta is a cos²
//! cap taken out of the cavity's radius over a patch of the wall. The mother
//! is an elliptic cylinder-like star shape (her long axis along z) with a fat
//! and a muscle layer under the skin, a vertebral column with its canal,
//! paraspinal muscles, and viscera made by thresholding one smooth random
//! field into gas, organ, fat and fluid.

use nalgebra::Matrix3;

use super::contrast::Tissue;
use super::field::Waves;
use super::shape::{Bump, N_SH, Radial, StarShape, V3, limit_coeffs, sphere_directions, v3};
use crate::rng::{SimRng, random_axis_rotation, uniform, unit_vector};

/// What lies at a world point outside the fetus.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Region {
    /// Inside the amniotic fluid: the fetal body, if there, wins.
    Fluid,
    Tissue(Tissue),
}

#[derive(Debug, Clone)]
pub(crate) struct Womb {
    cavity: StarShape,
    fluid: StarShape,
    wall: StarShape,
    mother: StarShape,
    fat_in: StarShape,
    muscle_in: StarShape,
    spine: StarShape,
    canal: StarShape,
    paraspinal: [StarShape; 2],
    viscera: Waves,
    levels: [f64; 3],
}

fn random_coeffs(rng: &mut SimRng, a: f64, limit: f64) -> [f64; N_SH] {
    let mut c = [0.0; N_SH];
    for v in &mut c {
        *v = uniform(rng, -a, a);
    }
    limit_coeffs(&mut c, limit);
    c
}

impl Womb {
    pub fn build(ga: f64, rng: &mut SimRng) -> Womb {
        let long = (3.6 * ga + 18.0) * uniform(rng, 0.92, 1.08);
        let semi = v3(
            long * uniform(rng, 0.7, 0.82),
            long * uniform(rng, 0.6, 0.72),
            long,
        );
        let angle = uniform(rng, 0.0, 25f64.to_radians());
        let tilt = random_axis_rotation(rng, angle);
        let frame: Matrix3<f64> = tilt.matrix().transpose();
        let centre = v3(
            uniform(rng, -20.0, 20.0),
            uniform(rng, -20.0, 20.0),
            uniform(rng, -25.0, 25.0),
        );
        let cav_r = Radial::ellipsoid(semi).with_coeffs(random_coeffs(rng, 0.05, 0.1));
        let cavity = StarShape::new(centre, frame, cav_r.clone());
        // placenta: mostly on the anterior or posterior wall, sometimes fundal or lateral
        let pdir = loop {
            let u = unit_vector(rng);
            if u.z.abs() < 0.85 {
                break u;
            }
        };
        let depth = (12.0 + 0.6 * (ga - 18.0)) * uniform(rng, 0.8, 1.2);
        let fluid = StarShape::new(
            centre,
            frame,
            cav_r.clone().with_bump(Bump::Cap {
                dir: pdir,
                half_angle: uniform(rng, 0.45, 0.75),
                amp: -depth,
            }),
        );
        let t_myo = uniform(rng, 5.0, 11.0);
        let wall = StarShape::new(
            centre,
            frame,
            cav_r.offset_by(t_myo, random_coeffs(rng, 0.1, 0.3)),
        );

        // The mother around the uterus: skin, fat, muscle; her back towards +y.
        let pts: Vec<V3> = sphere_directions(1500)
            .iter()
            .map(|u| wall.surface_point(u))
            .collect();
        let lo = pts.iter().fold(V3::repeat(f64::INFINITY), |a, p| a.inf(p));
        let hi = pts
            .iter()
            .fold(V3::repeat(f64::NEG_INFINITY), |a, p| a.sup(p));
        let t_fat = uniform(rng, 8.0, 30.0);
        let t_muscle = uniform(rng, 5.0, 12.0);
        let front = lo.y - (t_fat + t_muscle + uniform(rng, 0.0, 6.0));
        let back = hi.y + uniform(rng, 55.0, 95.0);
        let mut ry = (back - front) / 2.0;
        let mut rx = ((hi.x - lo.x) / 2.0 + uniform(rng, 25.0, 70.0)).max(1.08 * ry);
        let mc = v3(
            (lo.x + hi.x) / 2.0 + uniform(rng, -10.0, 10.0),
            (front + back) / 2.0,
            centre.z + uniform(rng, -50.0, 50.0),
        );
        let mut mcoef = [0.0; N_SH];
        mcoef[1] = uniform(rng, -0.05, 0.0); // the belly fuller in front (−y)
        mcoef[7] = uniform(rng, -0.03, 0.03);
        let d_fat = random_coeffs(rng, 0.2, 0.5);
        let layers = |rx: f64, ry: f64| {
            let outline = Radial::ellipsoid(v3(rx, ry, 600.0)).with_coeffs(mcoef);
            let mother = StarShape::at(mc, outline.clone());
            let fat_in = StarShape::at(mc, outline.offset_by(-t_fat, d_fat));
            let tm = t_fat + t_muscle;
            let mut d = d_fat;
            for v in &mut d {
                *v *= t_fat / tm;
            }
            let muscle_in = StarShape::at(mc, outline.offset_by(-tm, d));
            (mother, fat_in, muscle_in)
        };
        let (mut mother, mut fat_in, mut muscle_in) = layers(rx, ry);
        for _ in 0..30 {
            if pts.iter().all(|p| muscle_in.contains(p)) {
                break;
            }
            rx *= 1.03;
            ry *= 1.03;
            (mother, fat_in, muscle_in) = layers(rx, ry);
        }
        let back = mc.y + ry * (1.0 + mcoef[1]);
        let sc = v3(mc.x, back - uniform(rng, 40.0, 55.0), mc.z);
        let spine = StarShape::at(sc, Radial::ellipsoid(v3(16.0, 14.0, 600.0)));
        let canal = StarShape::at(
            sc + v3(0.0, 6.0, 0.0),
            Radial::ellipsoid(v3(6.0, 5.0, 600.0)),
        );
        let paraspinal = [-1.0, 1.0].map(|s| {
            StarShape::at(
                sc + v3(s * 34.0, 10.0, 0.0),
                Radial::ellipsoid(v3(20.0, 26.0, 600.0) * uniform(rng, 0.85, 1.15)),
            )
        });
        let viscera = Waves::new(rng, 14, (25.0, 80.0), 0.5);
        let levels = [
            uniform(rng, -0.75, -0.5),
            uniform(rng, 0.1, 0.3),
            uniform(rng, 0.45, 0.65),
        ];
        Womb {
            cavity,
            fluid,
            wall,
            mother,
            fat_in,
            muscle_in,
            spine,
            canal,
            paraspinal,
            viscera,
            levels,
        }
    }

    pub fn region(&self, w: &V3, m: &mut f64) -> Region {
        if self.wall.inside(w, m) {
            if !self.cavity.inside(w, m) {
                return Region::Tissue(Tissue::Myometrium);
            }
            if !self.fluid.inside(w, m) {
                return Region::Tissue(Tissue::Placenta);
            }
            return Region::Fluid;
        }
        if !self.mother.inside(w, m) {
            return Region::Tissue(Tissue::Air);
        }
        if !self.fat_in.inside(w, m) {
            return Region::Tissue(Tissue::MotherFat);
        }
        if !self.muscle_in.inside(w, m) {
            return Region::Tissue(Tissue::MotherMuscle);
        }
        if self.spine.inside(w, m) {
            return Region::Tissue(if self.canal.inside(w, m) {
                Tissue::MotherFluid
            } else {
                Tissue::MotherBone
            });
        }
        if self.paraspinal.iter().any(|p| p.inside(w, m)) {
            return Region::Tissue(Tissue::MotherMuscle);
        }
        let f = self.viscera.at(w);
        let gb = self.viscera.grad_bound();
        let nearest = self
            .levels
            .iter()
            .map(|l| (f - l).abs())
            .fold(f64::INFINITY, f64::min);
        *m = m.min(nearest / gb);
        Region::Tissue(if f < self.levels[0] {
            Tissue::MotherGas
        } else if f < self.levels[1] {
            Tissue::MotherViscera
        } else if f < self.levels[2] {
            Tissue::MotherFat
        } else {
            Tissue::MotherFluid
        })
    }

    pub fn centre(&self) -> V3 {
        self.cavity.centre
    }

    /// Radius of the amniotic cavity from its centre towards a world direction.
    pub fn cavity_radius_towards(&self, dir: &V3) -> f64 {
        self.fluid.radius_towards(dir)
    }

    /// Axis-aligned half extent of the uterus (myometrium included) in world.
    pub fn half_extent(&self) -> V3 {
        let mut h = V3::zeros();
        for u in sphere_directions(600) {
            let p = self.wall.surface_point(&u) - self.wall.centre;
            h = h.sup(&p.abs());
        }
        h
    }
}

//! The mother, uterus, placenta and amniotic fluid, fixed in the world (LPS).
//!
//! The mother lies in the scanner with her long axis along z (superior = +z),
//! her back towards +y (posterior). The uterus sits against the anterior
//! abdominal wall; its size grows with gestational age.

use nalgebra::{Point3, Rotation3, Vector3};

use super::contrast::Tissue;
use crate::rng::{SimRng, random_axis_rotation, uniform, unit_vector};
use crate::sdf::{V3, ellipsoid, ellipsoid_at, v3, value_noise};

#[derive(Debug, Clone)]
pub(crate) struct Mother {
    abd_c: (f64, f64),
    abd_r: (f64, f64),
    t_fat: f64,
    t_muscle: f64,
    vert_c: (f64, f64),
    vert_r: f64,
    canal_c: (f64, f64),
    canal_r: f64,
    paraspinal: [(f64, f64, f64, f64); 2],
    kidneys: [(V3, V3); 2],
    bladder: (V3, V3),
    /// Uterine cavity centre (world) and local→world rotation.
    pub uterus_c: V3,
    pub uterus_rot: Rotation3<f64>,
    /// Cavity semi-axes in the uterus frame (transverse, antero-posterior, long).
    pub cavity_r: V3,
    t_myo: f64,
    placenta_dir: V3,
    placenta_cos: f64,
    placenta_angle: f64,
    placenta_t: f64,
    wobble: f64,
    seed: u32,
}

fn ellipse2(x: f64, y: f64, rx: f64, ry: f64) -> f64 {
    let (qx, qy) = (x / rx, y / ry);
    let k0 = (qx * qx + qy * qy).sqrt();
    let (sx, sy) = (qx / rx, qy / ry);
    let k1 = (sx * sx + sy * sy).sqrt();
    if k1 < 1e-12 {
        -rx.min(ry)
    } else {
        k0 * (k0 - 1.0) / k1
    }
}

impl Mother {
    pub fn build(ga_weeks: f64, rng: &mut SimRng) -> Mother {
        // Uterine cavity: long semi-axis ≈ 4 mm per week (fundal height ≈ GA in cm).
        let long = 4.0 * ga_weeks * uniform(rng, 0.9, 1.08);
        let cavity_r = v3(
            long * uniform(rng, 0.68, 0.8),
            long * uniform(rng, 0.58, 0.7),
            long,
        );
        let t_myo = uniform(rng, 6.0, 12.0);
        let t_fat = uniform(rng, 8.0, 28.0);
        let t_muscle = uniform(rng, 6.0, 11.0);
        // Tilt of the uterus: about 20° at most from the mother's long axis.
        let tilt_angle = uniform(rng, 0.0, 20f64.to_radians());
        let tilt = random_axis_rotation(rng, tilt_angle);
        let uterus_rot = tilt;
        // Extent of the uterus along world x and y (bounding box of the rotated ellipsoid).
        let m = uterus_rot.matrix();
        let half = |row: usize| {
            ((m[(row, 0)] * cavity_r.x).powi(2)
                + (m[(row, 1)] * cavity_r.y).powi(2)
                + (m[(row, 2)] * cavity_r.z).powi(2))
            .sqrt()
                + t_myo
        };
        let (ux, uy) = (half(0), half(1));
        let front = -uy - t_fat - t_muscle - uniform(rng, 0.0, 8.0);
        let abd_ry = (uy * 2.0 + t_fat + t_muscle + uniform(rng, 70.0, 110.0)) / 2.0;
        let abd_rx = (ux + t_fat + t_muscle + uniform(rng, 25.0, 70.0)).max(abd_ry * 1.05);
        let uterus_c = v3(
            uniform(rng, -15.0, 15.0),
            uniform(rng, -25.0, -5.0),
            uniform(rng, -20.0, 20.0),
        );
        let abd_c = (uterus_c.x * 0.3, uterus_c.y + front + abd_ry);
        let back = abd_c.1 + abd_ry;
        let vert_c = (abd_c.0, back - t_fat - 55.0);
        let vert_r = uniform(rng, 17.0, 22.0);
        let canal_c = (vert_c.0, vert_c.1 + vert_r + 8.0);
        let paraspinal = [
            (vert_c.0 - 40.0, vert_c.1 + 25.0, 25.0, 20.0),
            (vert_c.0 + 40.0, vert_c.1 + 25.0, 25.0, 20.0),
        ];
        let kz = uterus_c.z + uniform(rng, 20.0, 80.0);
        let kidneys = [
            (
                v3(vert_c.0 - 70.0, vert_c.1 - 10.0, kz),
                v3(28.0, 22.0, 50.0),
            ),
            (
                v3(vert_c.0 + 70.0, vert_c.1 - 10.0, kz + 15.0),
                v3(28.0, 22.0, 50.0),
            ),
        ];
        let bladder = (
            v3(
                uterus_c.x,
                uterus_c.y - 0.3 * cavity_r.y,
                uterus_c.z - cavity_r.z - 45.0,
            ),
            v3(45.0, 32.0, 30.0) * uniform(rng, 0.6, 1.2),
        );
        // Placenta: a cap on the wall, anywhere except over the cervix (inferior pole).
        let placenta_dir = loop {
            let d = unit_vector(rng);
            if d.z > -0.6 {
                break d;
            }
        };
        let placenta_angle = uniform(rng, 45.0, 65.0).to_radians();
        let placenta_t = (15.0 + 0.8 * (ga_weeks - 18.0)) * uniform(rng, 0.8, 1.2);
        Mother {
            abd_c,
            abd_r: (abd_rx, abd_ry),
            t_fat,
            t_muscle,
            vert_c,
            vert_r,
            canal_c,
            canal_r: 6.0,
            paraspinal,
            kidneys,
            bladder,
            uterus_c,
            uterus_rot,
            cavity_r,
            t_myo,
            placenta_dir,
            placenta_cos: placenta_angle.cos(),
            placenta_angle,
            placenta_t,
            wobble: uniform(rng, 2.0, 6.0),
            seed: rand::RngExt::random(rng),
        }
    }

    /// Signed distance to the amniotic cavity (world point).
    #[inline]
    pub fn cavity_sdf(&self, p: &V3) -> (f64, V3) {
        let local = self
            .uterus_rot
            .inverse_transform_vector(&(p - self.uterus_c));
        let e = ellipsoid(&local, &self.cavity_r);
        // The wall's wobble only matters near the wall, the myometrium and the
        // placenta; elsewhere return the bound closest to zero (conservative).
        let w = self.wobble;
        let d = if e > self.t_myo + w + 0.5 {
            e - w
        } else if e < -(self.placenta_t + w + 0.5) {
            e + w
        } else {
            e + w * value_noise(&(p / 70.0), self.seed)
        };
        (d, local)
    }

    /// Inside the cavity: placenta or amniotic fluid.
    pub fn intrauterine(&self, local: &V3, cav: f64, margin: &mut f64) -> Tissue {
        let u = v3(
            local.x / self.cavity_r.x,
            local.y / self.cavity_r.y,
            local.z / self.cavity_r.z,
        );
        let n = u.norm();
        if n > 1e-9 {
            let cosang = u.dot(&self.placenta_dir) / n;
            if cosang > self.placenta_cos - 0.05 {
                let ang = cosang.clamp(-1.0, 1.0).acos() / self.placenta_angle;
                let thick = self.placenta_t * (1.0 - ang * ang).max(0.0);
                let d = -cav - thick;
                *margin = margin.min(d.abs());
                if d < 0.0 {
                    return Tissue::Placenta;
                }
            }
        }
        Tissue::AmnioticFluid
    }

    /// Outside the cavity: uterine wall, maternal tissues or air.
    pub fn extrauterine(&self, p: &V3, cav: f64, margin: &mut f64) -> Tissue {
        *margin = margin.min((cav - self.t_myo).abs());
        if cav < self.t_myo {
            return Tissue::Myometrium;
        }
        let (x, y) = (p.x - self.abd_c.0, p.y - self.abd_c.1);
        let a0 = ellipse2(x, y, self.abd_r.0, self.abd_r.1);
        const ABD_WOBBLE: f64 = 3.0;
        let a = if a0 > ABD_WOBBLE + 0.5 {
            a0 - ABD_WOBBLE
        } else if a0 < -(self.t_fat + self.t_muscle + ABD_WOBBLE + 0.5) {
            a0 + ABD_WOBBLE
        } else {
            a0 + ABD_WOBBLE * value_noise(&(p / 90.0), self.seed ^ 7)
        };
        *margin = margin.min(a.abs());
        if a > 0.0 {
            return Tissue::Air;
        }
        *margin = margin.min((a + self.t_fat).abs());
        if a > -self.t_fat {
            return Tissue::MaternalFat;
        }
        let d = ellipse2(
            p.x - self.vert_c.0,
            p.y - self.vert_c.1,
            self.vert_r,
            self.vert_r * 0.85,
        );
        *margin = margin.min(d.abs());
        if d < 0.0 {
            return Tissue::MaternalBone;
        }
        let d = ellipse2(
            p.x - self.canal_c.0,
            p.y - self.canal_c.1,
            self.canal_r,
            self.canal_r,
        );
        *margin = margin.min(d.abs());
        if d < 0.0 {
            return Tissue::MaternalFluid;
        }
        // abdominal wall muscle: the layer just inside the fat
        let mut muscle = (a + self.t_fat + 0.5 * self.t_muscle).abs() - 0.5 * self.t_muscle;
        for (cx, cy, rx, ry) in &self.paraspinal {
            muscle = muscle.min(ellipse2(p.x - cx, p.y - cy, *rx, *ry));
        }
        *margin = margin.min(muscle.abs());
        if muscle < 0.0 {
            return Tissue::MaternalMuscle;
        }
        for (kc, kr) in &self.kidneys {
            let d = ellipsoid_at(p, kc, kr);
            *margin = margin.min(d.abs());
            if d < 0.0 {
                return Tissue::MaternalOrgan;
            }
        }
        let d = ellipsoid_at(p, &self.bladder.0, &self.bladder.1);
        *margin = margin.min(d.abs());
        if d < 0.0 {
            return Tissue::MaternalFluid;
        }
        // Bowel: a smooth pattern (see `Contrast::signal`), treated like texture.
        Tissue::MaternalBowel
    }

    /// A world point inside the cavity at fraction `s` (0..1) of the way from
    /// the centre towards the wall along local direction `dir`, keeping
    /// `clearance` mm from the wall.
    pub fn point_in_cavity(&self, dir: &Vector3<f64>, s: f64, clearance: f64) -> Point3<f64> {
        let shrunk = self.cavity_r.map(|r| (r - clearance).max(0.0));
        let d = dir.normalize();
        // distance to the shrunk ellipsoid along d
        let k = v3(
            d.x / shrunk.x.max(1e-6),
            d.y / shrunk.y.max(1e-6),
            d.z / shrunk.z.max(1e-6),
        )
        .norm();
        let reach = if k > 0.0 { 1.0 / k } else { 0.0 };
        Point3::from(self.uterus_c + self.uterus_rot * (d * (reach * s)))
    }
}

//! Star-shaped surfaces: a radius for every direction about a centre.
//!
//! A [`StarShape`] is the set of points p with |q| < r(q/|q|), q the point in
//! the shape's local frame (an orthogonal map of p − centre, reflections
//! allowed). The radial function is
//!
//! r(u) = r_ell(u)·(1 + Σ c_i Y_i(u)) + t·(1 + Σ d_i Y_i(u)) + Σ bumps(u),
//!
//! with r_ell the radius of an ellipsoid (the base shape), Y_i the 15 real
//! spherical harmonics of degrees 1–3 in Cartesian form, t an additive offset
//! (a shell of thickness t laid on the same surface) and bumps smooth local
//! dents or bulges (von Mises–Fisher profiles, or cos² caps of finite extent).
//!
//! Distances. f(p) = |q|/r(u) − 1 is negative inside. Its gradient
//! g·û + ∇_S g (g = 1/r, ∇_S the gradient on the unit sphere) does not depend
//! on |q|, so G = max_u √(g² + |∇_S g|²) bounds |∇f| everywhere and |f|/G is
//! a lower bound of the Euclidean distance to the surface. G is measured on a
//! dense set of directions when the shape is built, with a safety factor.

use nalgebra::{Matrix3, Vector3};

pub(crate) type V3 = Vector3<f64>;

pub(crate) fn v3(x: f64, y: f64, z: f64) -> V3 {
    V3::new(x, y, z)
}

/// Number of real spherical harmonics of degrees 1..=3.
pub(crate) const N_SH: usize = 15;

/// Which harmonics are even in x (left–right symmetric shapes use only these).
pub(crate) const EVEN_IN_X: [bool; N_SH] = [
    false, true, true, // x, y, z
    false, true, true, false, true, // xy, yz, 3z²−1, xz, x²−y²
    true, false, true, true, false, true, false, // l = 3
];

/// The real harmonics of degrees 1–3 at a unit vector, scaled so that each
/// peaks at about 1 on the sphere.
#[inline]
pub(crate) fn harmonics(u: &V3) -> [f64; N_SH] {
    let (x, y, z) = (u.x, u.y, u.z);
    let (x2, y2, z2) = (x * x, y * y, z * z);
    [
        x,
        y,
        z,
        2.0 * x * y,
        2.0 * y * z,
        0.5 * (3.0 * z2 - 1.0),
        2.0 * x * z,
        x2 - y2,
        y * (3.0 * x2 - y2),
        5.196 * x * y * z,
        0.726 * y * (5.0 * z2 - 1.0),
        0.5 * z * (5.0 * z2 - 3.0),
        0.726 * x * (5.0 * z2 - 1.0),
        2.6 * z * (x2 - y2),
        x * (x2 - 3.0 * y2),
    ]
}

/// A smooth local change of the radius (mm) about a local direction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Bump {
    /// amplitude · exp(κ (u·dir − 1)): a Gaussian-like bump of angular σ ≈ 1/√κ.
    Gauss { dir: V3, kappa: f64, amp: f64 },
    /// amplitude · cos²(π θ / 2α) for θ < α (θ the angle to dir), else 0.
    Cap { dir: V3, half_angle: f64, amp: f64 },
}

impl Bump {
    #[inline]
    fn at(&self, u: &V3) -> f64 {
        match *self {
            Bump::Gauss { dir, kappa, amp } => amp * (kappa * (u.dot(&dir) - 1.0)).exp(),
            Bump::Cap {
                dir,
                half_angle,
                amp,
            } => {
                let c = u.dot(&dir).clamp(-1.0, 1.0);
                if c <= half_angle.cos() {
                    0.0
                } else {
                    let t = c.acos() / half_angle * std::f64::consts::FRAC_PI_2;
                    amp * t.cos().powi(2)
                }
            }
        }
    }
}

/// The radial function of a star shape (local frame).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Radial {
    pub semi: V3,
    pub coeffs: [f64; N_SH],
    pub offset: f64,
    pub offset_coeffs: [f64; N_SH],
    pub bumps: Vec<Bump>,
}

impl Radial {
    /// An ellipsoid of semi-axes `semi`.
    pub fn ellipsoid(semi: V3) -> Self {
        Self {
            semi,
            coeffs: [0.0; N_SH],
            offset: 0.0,
            offset_coeffs: [0.0; N_SH],
            bumps: Vec::new(),
        }
    }

    pub fn with_coeffs(mut self, c: [f64; N_SH]) -> Self {
        self.coeffs = c;
        self
    }

    pub fn with_bump(mut self, b: Bump) -> Self {
        self.bumps.push(b);
        self
    }

    /// The same surface moved outwards by `t` (mm) times (1 + Σ d_i Y_i).
    pub fn offset_by(&self, t: f64, d: [f64; N_SH]) -> Self {
        let mut r = self.clone();
        r.offset = t;
        r.offset_coeffs = d;
        r
    }

    /// The radius (mm) in unit direction `u`.
    #[inline]
    pub fn at(&self, u: &V3) -> f64 {
        let s = &self.semi;
        let q = (u.x / s.x).powi(2) + (u.y / s.y).powi(2) + (u.z / s.z).powi(2);
        let base = 1.0 / q.sqrt();
        let y = harmonics(u);
        let mut p = 1.0;
        let mut o = 1.0;
        for ((c, d), yi) in self.coeffs.iter().zip(&self.offset_coeffs).zip(&y) {
            p += c * yi;
            o += d * yi;
        }
        let mut r = base * p + self.offset * o;
        for b in &self.bumps {
            r += b.at(u);
        }
        r
    }
}

/// `n` directions spread evenly over the sphere (Fibonacci lattice).
pub(crate) fn sphere_directions(n: usize) -> Vec<V3> {
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|i| {
            let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
            let r = (1.0 - z * z).max(0.0).sqrt();
            let phi = golden * i as f64;
            v3(r * phi.cos(), r * phi.sin(), z)
        })
        .collect()
}

/// Scales the harmonic coefficients down so that |Σ c_i Y_i| ≤ `max` on the sphere.
pub(crate) fn limit_coeffs(c: &mut [f64; N_SH], max: f64) {
    let worst = sphere_directions(800)
        .iter()
        .map(|u| {
            let y = harmonics(u);
            (0..N_SH).map(|i| c[i] * y[i]).sum::<f64>().abs()
        })
        .fold(0.0, f64::max);
    if worst > max {
        let s = max / worst;
        for v in c.iter_mut() {
            *v *= s;
        }
    }
}

/// The outcome of one inside test: the side and a lower bound (mm) of the
/// distance to the surface.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Side {
    pub inside: bool,
    pub margin: f64,
}

/// A star-shaped region, ready to test points.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct StarShape {
    pub centre: V3,
    /// Local coordinates: q = frame · (p − centre); any orthogonal matrix.
    pub frame: Matrix3<f64>,
    pub radial: Radial,
    /// Bound of |∇f| (1/mm), see the module docs.
    lip: f64,
    r_min: f64,
    r_max: f64,
}

impl StarShape {
    /// Builds the shape and measures its radius range and gradient bound.
    pub fn new(centre: V3, frame: Matrix3<f64>, radial: Radial) -> StarShape {
        let dirs = sphere_directions(3000);
        let (mut r_min, mut r_max, mut g_max) = (f64::INFINITY, 0.0f64, 0.0f64);
        let h = 1e-4;
        for u in &dirs {
            let r = radial.at(u).max(1e-3);
            r_min = r_min.min(r);
            r_max = r_max.max(r);
            // two tangent directions
            let a = if u.x.abs() < 0.9 { V3::x() } else { V3::y() };
            let t1 = u.cross(&a).normalize();
            let t2 = u.cross(&t1);
            let d1 = (radial.at(&(u + t1 * h).normalize()) - radial.at(&(u - t1 * h).normalize()))
                / (2.0 * h);
            let d2 = (radial.at(&(u + t2 * h).normalize()) - radial.at(&(u - t2 * h).normalize()))
                / (2.0 * h);
            let grad_r = (d1 * d1 + d2 * d2).sqrt();
            // g = 1/r: |∇_S g| = |∇_S r| / r²
            let g = (1.0 / (r * r) + (grad_r / (r * r)).powi(2)).sqrt();
            g_max = g_max.max(g);
        }
        // Safety for what the direction set misses between its points.
        StarShape {
            centre,
            frame,
            radial,
            lip: 1.3 * g_max,
            r_min: 0.95 * r_min,
            r_max: 1.05 * r_max + 0.5,
        }
    }

    /// An unrotated shape.
    pub fn at(centre: V3, radial: Radial) -> StarShape {
        StarShape::new(centre, Matrix3::identity(), radial)
    }

    /// Radius of a sphere about the centre that contains the shape.
    pub fn bound(&self) -> f64 {
        self.r_max
    }

    #[inline]
    pub fn local(&self, p: &V3) -> V3 {
        self.frame * (p - self.centre)
    }

    /// Which side of the surface `p` lies on, and how far it is at least.
    #[inline]
    pub fn test(&self, p: &V3) -> Side {
        let q = self.local(p);
        let rho = q.norm();
        if rho >= self.r_max {
            return Side {
                inside: false,
                margin: rho - self.r_max,
            };
        }
        if rho <= self.r_min {
            return Side {
                inside: true,
                margin: self.r_min - rho,
            };
        }
        let r = self.radial.at(&(q / rho)).max(1e-3);
        let f = rho / r - 1.0;
        Side {
            inside: f < 0.0,
            margin: f.abs() / self.lip,
        }
    }

    /// [`StarShape::test`], lowering `margin` to the result's.
    #[inline]
    pub fn inside(&self, p: &V3, margin: &mut f64) -> bool {
        let s = self.test(p);
        *margin = margin.min(s.margin);
        s.inside
    }

    /// Whether `p` is inside (no distance bookkeeping).
    #[inline]
    pub fn contains(&self, p: &V3) -> bool {
        self.test(p).inside
    }

    /// The surface point in local unit direction `u`, in parent coordinates.
    pub fn surface_point(&self, u: &V3) -> V3 {
        self.centre + self.frame.transpose() * (u * self.radial.at(u))
    }

    /// The radius in a parent-frame direction.
    pub fn radius_towards(&self, dir: &V3) -> f64 {
        let u = (self.frame * dir).normalize();
        self.radial.at(&u)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{rng_from_seed, uniform};

    fn random_shape(seed: u64) -> StarShape {
        let mut rng = rng_from_seed(seed);
        let mut c = [0.0; N_SH];
        for v in &mut c {
            *v = uniform(&mut rng, -0.08, 0.08);
        }
        limit_coeffs(&mut c, 0.3);
        let radial = Radial::ellipsoid(v3(40.0, 55.0, 35.0))
            .with_coeffs(c)
            .with_bump(Bump::Gauss {
                dir: v3(0.0, 0.8, -0.6),
                kappa: 25.0,
                amp: -6.0,
            })
            .with_bump(Bump::Cap {
                dir: v3(0.0, 0.0, 1.0),
                half_angle: 0.5,
                amp: -5.0,
            });
        let frame = *nalgebra::Rotation3::from_euler_angles(0.3, -0.2, 1.0).matrix();
        StarShape::new(v3(3.0, -2.0, 1.0), frame, radial)
    }

    #[test]
    fn harmonics_peak_near_one() {
        let peaks = sphere_directions(20_000)
            .iter()
            .fold([0.0f64; N_SH], |mut m, u| {
                for (a, b) in m.iter_mut().zip(harmonics(u)) {
                    *a = a.max(b.abs());
                }
                m
            });
        for (i, p) in peaks.iter().enumerate() {
            assert!((0.9..1.1).contains(p), "Y{i} peaks at {p}");
        }
        // the x-parity table matches the functions
        let u = v3(0.3, -0.5, 0.81).normalize();
        let m = v3(-u.x, u.y, u.z);
        for (i, even) in EVEN_IN_X.iter().enumerate() {
            let (a, b) = (harmonics(&u)[i], harmonics(&m)[i]);
            assert!((a - b).abs() < 1e-12 || !even, "Y{i} should be even");
            assert!((a + b).abs() < 1e-12 || *even, "Y{i} should be odd");
        }
    }

    #[test]
    fn margins_are_lower_bounds_of_the_distance() {
        let s = random_shape(5);
        // distance to the surface, measured against a dense surface sampling
        let surface: Vec<V3> = sphere_directions(40_000)
            .iter()
            .map(|u| s.surface_point(u))
            .collect();
        let mut rng = rng_from_seed(9);
        for _ in 0..300 {
            let p = s.centre
                + v3(
                    uniform(&mut rng, -70.0, 70.0),
                    uniform(&mut rng, -70.0, 70.0),
                    uniform(&mut rng, -70.0, 70.0),
                );
            let t = s.test(&p);
            let d = surface
                .iter()
                .map(|q| (q - p).norm())
                .fold(f64::INFINITY, f64::min);
            // the sampled surface overestimates the distance by < 0.6 mm
            assert!(t.margin <= d + 0.6, "margin {} > distance {d}", t.margin);
            assert!(t.margin >= 0.0);
        }
        // inside/outside agree with the radial function
        let u = v3(0.2, 0.9, -0.1).normalize();
        let q = s.surface_point(&u) - s.centre;
        assert!(s.contains(&(s.centre + q * 0.98)));
        assert!(!s.contains(&(s.centre + q * 1.02)));
    }

    #[test]
    fn offsets_grow_the_surface() {
        let r = Radial::ellipsoid(v3(30.0, 30.0, 30.0));
        let g = r.offset_by(2.0, [0.0; N_SH]);
        let u = v3(0.0, 1.0, 0.0);
        assert!((r.at(&u) - 30.0).abs() < 1e-9);
        assert!((g.at(&u) - 32.0).abs() < 1e-9);
        let mut c = [0.3; N_SH];
        limit_coeffs(&mut c, 0.2);
        let worst = sphere_directions(800)
            .iter()
            .map(|u| {
                let y = harmonics(u);
                (0..N_SH).map(|i| c[i] * y[i]).sum::<f64>().abs()
            })
            .fold(0.0, f64::max);
        assert!(worst <= 0.2 + 1e-9);
    }
}

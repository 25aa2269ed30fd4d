//! Implicit-surface building blocks: (approximate) signed distances, smooth
//! Boolean operators and a seeded value-noise field.
//!
//! Distances are in mm, negative inside. The ellipsoid and tapered-capsule
//! distances are the usual first-order approximations: exact on the surface
//! and accurate to a few percent near it, which is what partial-volume
//! decisions need.

use nalgebra::Vector3;

pub(crate) type V3 = Vector3<f64>;

#[inline]
pub(crate) fn v3(x: f64, y: f64, z: f64) -> V3 {
    Vector3::new(x, y, z)
}

/// Approximate distance to an axis-aligned ellipsoid of semi-axes `r` centred at the origin.
#[inline]
pub(crate) fn ellipsoid(p: &V3, r: &V3) -> f64 {
    let inv = v3(1.0 / r.x, 1.0 / r.y, 1.0 / r.z);
    let q0 = v3(p.x * inv.x, p.y * inv.y, p.z * inv.z);
    let k0 = q0.norm();
    let k1 = v3(q0.x * inv.x, q0.y * inv.y, q0.z * inv.z).norm();
    if k1 < 1e-12 {
        -r.x.min(r.y).min(r.z)
    } else {
        k0 * (k0 - 1.0) / k1
    }
}

/// Ellipsoid centred at `c`.
#[inline]
pub(crate) fn ellipsoid_at(p: &V3, c: &V3, r: &V3) -> f64 {
    ellipsoid(&(p - c), r)
}

#[inline]
pub(crate) fn sphere(p: &V3, c: &V3, r: f64) -> f64 {
    (p - c).norm() - r
}

/// A capsule from `a` to `b` whose radius goes linearly from `ra` to `rb`.
#[inline]
pub(crate) fn capsule(p: &V3, a: &V3, b: &V3, ra: f64, rb: f64) -> f64 {
    let ab = b - a;
    let l2 = ab.norm_squared();
    let t = if l2 > 0.0 {
        ((p - a).dot(&ab) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (p - (a + ab * t)).norm() - (ra + (rb - ra) * t)
}

/// A chain of tapered capsules through `pts` with radii `radii` (same length).
pub(crate) fn tube(p: &V3, pts: &[V3], radii: &[f64]) -> f64 {
    let mut d = f64::INFINITY;
    for s in 0..pts.len().saturating_sub(1) {
        d = d.min(capsule(p, &pts[s], &pts[s + 1], radii[s], radii[s + 1]));
    }
    d
}

/// Axis-aligned box of half-sizes `h` centred at the origin.
#[inline]
pub(crate) fn boxed(p: &V3, h: &V3) -> f64 {
    let q = v3(p.x.abs() - h.x, p.y.abs() - h.y, p.z.abs() - h.z);
    let outside = v3(q.x.max(0.0), q.y.max(0.0), q.z.max(0.0)).norm();
    outside + q.x.max(q.y).max(q.z).min(0.0)
}

/// Polynomial smooth minimum (union) with blend radius `k` mm.
#[inline]
pub(crate) fn smin(a: f64, b: f64, k: f64) -> f64 {
    if k <= 0.0 {
        return a.min(b);
    }
    // h²/(4k) with h = max(k − |a − b|, 0); 0.25/k folds to a constant for literal k
    let h = (k - (a - b).abs()).max(0.0);
    a.min(b) - h * h * (0.25 / k)
}

/// Smooth maximum (intersection) with blend radius `k` mm.
#[inline]
pub(crate) fn smax(a: f64, b: f64, k: f64) -> f64 {
    -smin(-a, -b, k)
}

/// Hermite smoothstep of `x` between `e0` and `e1`.
#[inline]
pub(crate) fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

#[inline]
fn hash3(i: i32, j: i32, k: i32, seed: u32) -> u32 {
    let mut h = seed ^ 0x9E37_79B9;
    h ^= (i as u32).wrapping_mul(0x85EB_CA6B);
    h = h.rotate_left(13).wrapping_mul(0xC2B2_AE35);
    h ^= (j as u32).wrapping_mul(0x27D4_EB2F);
    h = h.rotate_left(15).wrapping_mul(0x1656_67B1);
    h ^= (k as u32).wrapping_mul(0x9E37_79B1);
    h ^= h >> 16;
    h = h.wrapping_mul(0x7FEB_352D);
    h ^= h >> 15;
    h = h.wrapping_mul(0x846C_A68B);
    h ^ (h >> 16)
}

#[inline]
fn lattice(i: i32, j: i32, k: i32, seed: u32) -> f64 {
    hash3(i, j, k, seed) as f64 * (2.0 / u32::MAX as f64) - 1.0
}

#[inline]
fn fade(t: f64) -> f64 {
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

/// Smooth value noise in about [-1, 1] with unit lattice spacing.
pub(crate) fn value_noise(p: &V3, seed: u32) -> f64 {
    let (fx, fy, fz) = (p.x.floor(), p.y.floor(), p.z.floor());
    let (i, j, k) = (fx as i32, fy as i32, fz as i32);
    let (tx, ty, tz) = (fade(p.x - fx), fade(p.y - fy), fade(p.z - fz));
    let lerp = |a: f64, b: f64, t: f64| a + (b - a) * t;
    let c = |di: i32, dj: i32, dk: i32| lattice(i + di, j + dj, k + dk, seed);
    let x00 = lerp(c(0, 0, 0), c(1, 0, 0), tx);
    let x10 = lerp(c(0, 1, 0), c(1, 1, 0), tx);
    let x01 = lerp(c(0, 0, 1), c(1, 0, 1), tx);
    let x11 = lerp(c(0, 1, 1), c(1, 1, 1), tx);
    lerp(lerp(x00, x10, ty), lerp(x01, x11, ty), tz)
}

/// Two octaves of value noise, `p` in mm and `scale` the feature size in mm.
pub(crate) fn fbm2(p: &V3, scale: f64, seed: u32) -> f64 {
    let q = p / scale;
    0.67 * value_noise(&q, seed)
        + 0.33 * value_noise(&(q * 2.03 + v3(17.1, -3.7, 5.3)), seed ^ 0xA5A5)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ellipsoid_distance_is_exact_on_axes_and_signed() {
        let r = v3(10.0, 20.0, 5.0);
        assert!(ellipsoid(&v3(10.0, 0.0, 0.0), &r).abs() < 1e-12);
        assert!((ellipsoid(&v3(12.0, 0.0, 0.0), &r) - 2.0).abs() < 0.05);
        assert!((ellipsoid(&v3(0.0, 0.0, 6.0), &r) - 1.0).abs() < 0.05);
        assert!(ellipsoid(&v3(0.0, 0.0, 0.0), &r) < 0.0);
        assert!(ellipsoid(&v3(9.0, 0.0, 0.0), &r) < 0.0);
    }

    #[test]
    fn capsule_and_box() {
        let a = v3(0.0, 0.0, 0.0);
        let b = v3(10.0, 0.0, 0.0);
        assert!((capsule(&v3(5.0, 3.0, 0.0), &a, &b, 1.0, 1.0) - 2.0).abs() < 1e-12);
        assert!((capsule(&v3(-2.0, 0.0, 0.0), &a, &b, 1.0, 3.0) - 1.0).abs() < 1e-12);
        assert!((boxed(&v3(3.0, 0.0, 0.0), &v3(1.0, 1.0, 1.0)) - 2.0).abs() < 1e-12);
        assert!((boxed(&v3(0.0, 0.0, 0.0), &v3(1.0, 2.0, 3.0)) + 1.0).abs() < 1e-12);
    }

    #[test]
    fn smooth_operators_bound_hard_ones() {
        for (a, b) in [(1.0, 2.0), (-1.0, 0.5), (3.0, 3.0)] {
            assert!(smin(a, b, 2.0) <= a.min(b));
            assert!(smax(a, b, 2.0) >= a.max(b));
            assert_eq!(smin(a, b, 0.0), a.min(b));
        }
        assert_eq!(smin(0.0, 10.0, 2.0), 0.0);
    }

    #[test]
    fn noise_is_bounded_deterministic_and_continuous() {
        let mut lo: f64 = 0.0;
        let mut hi: f64 = 0.0;
        for n in 0..2000 {
            let p = v3(n as f64 * 0.37, n as f64 * -0.11, (n % 17) as f64 * 0.53);
            let v = value_noise(&p, 3);
            assert_eq!(v, value_noise(&p, 3));
            lo = lo.min(v);
            hi = hi.max(v);
            let w = value_noise(&(p + v3(1e-6, 0.0, 0.0)), 3);
            assert!((v - w).abs() < 1e-4);
        }
        assert!(lo >= -1.0 && hi <= 1.0 && hi - lo > 1.0);
        assert_ne!(
            value_noise(&v3(0.5, 0.5, 0.5), 3),
            value_noise(&v3(0.5, 0.5, 0.5), 4)
        );
    }
}

//! Seeded randomness: every random draw of the simulator comes from a
//! [`SimRng`] built from a 64-bit seed, and per-item seeds are derived from
//! (seed, index, stream) so that parallel generation is deterministic.

use nalgebra::{Rotation3, Unit, UnitQuaternion, Vector3};
use rand::{RngExt, SeedableRng};

/// The generator used everywhere: ChaCha8, portable and reproducible.
pub type SimRng = rand::rngs::ChaCha8Rng;

/// SplitMix64 finaliser: a bijective 64-bit mix.
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A seed for item `index` of stream `stream` under a master `seed`.
/// Distinct (seed, index, stream) triples give unrelated seeds.
pub fn derive_seed(seed: u64, index: u64, stream: u64) -> u64 {
    mix64(mix64(mix64(seed) ^ index.wrapping_mul(0xD6E8_FEB8_6659_FD93)) ^ stream)
}

/// A generator seeded from a 64-bit seed.
pub fn rng_from_seed(seed: u64) -> SimRng {
    SimRng::seed_from_u64(seed)
}

/// Uniform in `[lo, hi)` (returns `lo` when the range is empty).
pub fn uniform(rng: &mut SimRng, lo: f64, hi: f64) -> f64 {
    if hi > lo {
        lo + (hi - lo) * rng.random::<f64>()
    } else {
        lo
    }
}

/// A standard normal draw (Box–Muller).
pub fn normal(rng: &mut SimRng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>(); // (0, 1]
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// A normal draw with mean `m`, standard deviation `s`, clipped to m ± 2.5 s.
pub fn normal_clipped(rng: &mut SimRng, m: f64, s: f64) -> f64 {
    m + s * normal(rng).clamp(-2.5, 2.5)
}

/// A point uniform on the unit sphere.
pub fn unit_vector(rng: &mut SimRng) -> Vector3<f64> {
    loop {
        let v = Vector3::new(normal(rng), normal(rng), normal(rng));
        let n = v.norm();
        if n > 1e-9 {
            return v / n;
        }
    }
}

/// A rotation uniform (Haar) on SO(3), from a uniformly random unit quaternion.
pub fn uniform_rotation(rng: &mut SimRng) -> Rotation3<f64> {
    loop {
        let q = nalgebra::Quaternion::new(normal(rng), normal(rng), normal(rng), normal(rng));
        if q.norm() > 1e-9 {
            return UnitQuaternion::from_quaternion(q).to_rotation_matrix();
        }
    }
}

/// A rotation by `angle` (radians) about a uniformly random axis.
pub fn random_axis_rotation(rng: &mut SimRng, angle: f64) -> Rotation3<f64> {
    let axis = Unit::new_normalize(unit_vector(rng));
    Rotation3::from_axis_angle(&axis, angle)
}

/// A rotation by an angle uniform in [0, max_deg] degrees about a uniformly random axis.
pub fn random_tilt(rng: &mut SimRng, max_deg: f64) -> Rotation3<f64> {
    let angle = uniform(rng, 0.0, max_deg.to_radians());
    random_axis_rotation(rng, angle)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn derived_seeds_are_distinct_and_stable() {
        let a = derive_seed(7, 0, 0);
        assert_eq!(a, derive_seed(7, 0, 0));
        assert_ne!(a, derive_seed(7, 1, 0));
        assert_ne!(a, derive_seed(7, 0, 1));
        assert_ne!(a, derive_seed(8, 0, 0));
        let mut r1 = rng_from_seed(a);
        let mut r2 = rng_from_seed(a);
        assert_eq!(r1.random::<u64>(), r2.random::<u64>());
    }

    #[test]
    fn normal_has_unit_variance() {
        let mut rng = rng_from_seed(1);
        let n = 20_000;
        let xs: Vec<f64> = (0..n).map(|_| normal(&mut rng)).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!((var - 1.0).abs() < 0.05, "var {var}");
    }
}

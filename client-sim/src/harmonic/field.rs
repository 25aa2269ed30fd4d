//! Smooth random fields as sums of plane waves (random Fourier features).
//!
//! F(p) = Σ a_i cos(k_i·p + φ_i) with directions uniform on the sphere,
//! wavelengths log-uniform in a band and equal amplitudes scaled so that the
//! standard deviation of F is `std`. The gradient is bounded by Σ a_i |k_i|,
//! which turns a level-set test F ≷ c into a distance bound |F − c| / that sum.

use super::shape::V3;
use crate::rng::{SimRng, uniform, unit_vector};

#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Waves {
    k: Vec<V3>,
    phase: Vec<f64>,
    amp: f64,
    grad_bound: f64,
}

impl Waves {
    /// `n` waves with wavelengths in [λ_min, λ_max] mm and standard deviation `std`.
    pub fn new(rng: &mut SimRng, n: usize, lambda_mm: (f64, f64), std: f64) -> Waves {
        let n = n.max(1);
        let (lo, hi) = (lambda_mm.0.ln(), lambda_mm.1.ln());
        let mut k = Vec::with_capacity(n);
        let mut phase = Vec::with_capacity(n);
        for _ in 0..n {
            let lambda = uniform(rng, lo, hi).exp();
            k.push(unit_vector(rng) * (std::f64::consts::TAU / lambda));
            phase.push(uniform(rng, 0.0, std::f64::consts::TAU));
        }
        // each cosine with a random phase has variance a²/2
        let amp = std * (2.0 / n as f64).sqrt();
        let grad_bound = k.iter().map(|v| amp * v.norm()).sum();
        Waves {
            k,
            phase,
            amp,
            grad_bound,
        }
    }

    #[inline]
    pub fn at(&self, p: &V3) -> f64 {
        let mut s = 0.0;
        for (k, ph) in self.k.iter().zip(&self.phase) {
            s += (k.dot(p) + ph).cos();
        }
        self.amp * s
    }

    /// Bound of |∇F| (1/mm).
    pub fn grad_bound(&self) -> f64 {
        self.grad_bound
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::rng_from_seed;

    #[test]
    fn waves_have_the_asked_spread_and_bounded_slope() {
        let mut rng = rng_from_seed(4);
        let w = Waves::new(&mut rng, 16, (10.0, 40.0), 0.5);
        let mut r2 = rng_from_seed(5);
        let pts: Vec<V3> = (0..4000)
            .map(|_| unit_vector(&mut r2) * 300.0 * uniform(&mut r2, 0.0, 1.0))
            .collect();
        let vals: Vec<f64> = pts.iter().map(|p| w.at(p)).collect();
        let m = vals.iter().sum::<f64>() / vals.len() as f64;
        let sd = (vals.iter().map(|v| (v - m).powi(2)).sum::<f64>() / vals.len() as f64).sqrt();
        assert!((sd - 0.5).abs() < 0.12, "sd {sd}");
        for p in pts.iter().take(200) {
            let d = unit_vector(&mut r2) * 0.01;
            let slope = (w.at(&(p + d)) - w.at(p)).abs() / 0.01;
            assert!(slope <= w.grad_bound() + 1e-6);
        }
    }
}

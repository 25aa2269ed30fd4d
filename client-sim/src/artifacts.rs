//! MRI artifacts of fast EPI navigators: Rician noise, a smooth receive-bias
//! field and the spin-history saturation band of a previously excited slice.

use e3pose_core::{Grid, Plane};
use nalgebra::{Point3, Vector3};
use ndarray::Array3;
use rayon::prelude::*;

use crate::SimError;
use crate::rng::{SimRng, derive_seed, normal, rng_from_seed, uniform};

/// FWHM / σ of a Gaussian: 2·sqrt(2·ln 2).
pub const FWHM_PER_SIGMA: f64 = 2.354_820_045_030_949;

/// A multiplicative bias field exp(Σ c_abc u^a v^b w^c), a + b + c ≤ order,
/// with (u, v, w) = (x − centre) / half_extent in world mm: smooth, positive,
/// fixed in the scanner (so consecutive navigators of a session share it).
#[derive(Debug, Clone, PartialEq)]
pub struct BiasField {
    pub centre: Point3<f64>,
    pub half_extent_mm: f64,
    pub order: usize,
    /// Coefficients in the order of [`BiasField::monomials`].
    pub coefficients: Vec<f64>,
}

impl BiasField {
    /// Exponents (a, b, c) with a + b + c ≤ order, by total degree then lexicographic.
    pub fn monomials(order: usize) -> Vec<[u32; 3]> {
        let mut out = Vec::new();
        for deg in 0..=order as u32 {
            for a in (0..=deg).rev() {
                for b in (0..=deg - a).rev() {
                    out.push([a, b, deg - a - b]);
                }
            }
        }
        out
    }

    pub fn new(
        centre: Point3<f64>,
        half_extent_mm: f64,
        order: usize,
        coefficients: Vec<f64>,
    ) -> Result<Self, SimError> {
        crate::check_range("bias half extent (mm)", half_extent_mm, 1.0, 1e4)?;
        if order > 6 {
            return Err(SimError::param("bias order", format!("{order} > 6")));
        }
        let n = Self::monomials(order).len();
        if coefficients.len() != n {
            return Err(SimError::param(
                "bias coefficients",
                format!("{} given, order {order} needs {n}", coefficients.len()),
            ));
        }
        if coefficients.iter().any(|c| !c.is_finite() || c.abs() > 5.0) {
            return Err(SimError::param(
                "bias coefficients",
                "must be finite and within ±5",
            ));
        }
        Ok(Self {
            centre,
            half_extent_mm,
            order,
            coefficients,
        })
    }

    /// TorchIO-style random field: every coefficient except the constant
    /// uniform in [−max, max].
    pub fn random(
        rng: &mut SimRng,
        order: usize,
        max_coefficient: f64,
        centre: Point3<f64>,
        half_extent_mm: f64,
    ) -> Result<Self, SimError> {
        crate::check_range("bias coefficient magnitude", max_coefficient, 0.0, 5.0)?;
        let n = Self::monomials(order.min(6)).len();
        let mut c: Vec<f64> = (0..n)
            .map(|_| uniform(rng, -max_coefficient, max_coefficient))
            .collect();
        c[0] = 0.0;
        Self::new(centre, half_extent_mm, order, c)
    }

    /// A random order-3 field spanning a grid.
    pub fn random_for_grid(
        rng: &mut SimRng,
        grid: &Grid,
        max_coefficient: f64,
    ) -> Result<Self, SimError> {
        let e = grid.extent();
        Self::random(
            rng,
            3,
            max_coefficient,
            grid.centre(),
            e[0].max(e[1]).max(e[2]) / 2.0,
        )
    }

    pub fn at(&self, p: &Point3<f64>) -> f64 {
        let u = (p - self.centre) / self.half_extent_mm;
        // powers 0..=order of each coordinate, then the monomials in order
        let mut pw = [[1.0f64; 7]; 3];
        for (a, row) in pw.iter_mut().enumerate() {
            for k in 1..=self.order.min(6) {
                row[k] = row[k - 1] * u[a];
            }
        }
        let mut s = 0.0;
        let mut i = 0;
        for deg in 0..=self.order.min(6) {
            for a in (0..=deg).rev() {
                for b in (0..=deg - a).rev() {
                    s += self.coefficients[i] * pw[0][a] * pw[1][b] * pw[2][deg - a - b];
                    i += 1;
                }
            }
        }
        s.exp()
    }
}

/// Saturation left by a slice excited Δt before the navigator:
/// f̃(x) = f(x)·(1 − α·exp(−((x − c)·n)² / (2σ²))), σ = thickness / (2√(2 ln 2))
/// (the slice profile's FWHM is its thickness) and α = exp(−Δt / T1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpinHistory {
    /// The previous slice (world): its origin is c, its normal n.
    pub plane: Plane,
    pub thickness_mm: f64,
    pub alpha: f64,
}

impl SpinHistory {
    /// From the recovery time: α = exp(−Δt/T1) (fetal brain T1 ≈ 3–5 s at 3 T).
    pub fn new(plane: Plane, thickness_mm: f64, dt_s: f64, t1_s: f64) -> Result<Self, SimError> {
        crate::check_range("spin-history Δt (s)", dt_s, 0.0, 1e4)?;
        crate::check_range("T1 (s)", t1_s, 0.01, 100.0)?;
        Self::with_alpha(plane, thickness_mm, (-dt_s / t1_s).exp())
    }

    pub fn with_alpha(plane: Plane, thickness_mm: f64, alpha: f64) -> Result<Self, SimError> {
        crate::check_range("slice thickness (mm)", thickness_mm, 0.1, 50.0)?;
        crate::check_range("spin-history α", alpha, 0.0, 1.0)?;
        Ok(Self {
            plane,
            thickness_mm,
            alpha,
        })
    }

    pub fn sigma_mm(&self) -> f64 {
        self.thickness_mm / FWHM_PER_SIGMA
    }

    /// The factor at `p`, averaged over a neighbourhood whose extent along the
    /// normal has variance `extra_var` mm² (a PSF sample's cell): the band is
    /// convolved with that spread, so sparse samples do not alias a thin band.
    #[inline]
    pub fn factor(&self, p: &Point3<f64>, extra_var: f64) -> f64 {
        let s2 = self.sigma_mm().powi(2);
        let v = s2 + extra_var.max(0.0);
        let d = self.plane.signed_distance(p);
        1.0 - self.alpha * (s2 / v).sqrt() * (-d * d / (2.0 * v)).exp()
    }

    /// The slice normal.
    pub fn normal(&self) -> Vector3<f64> {
        self.plane.normal()
    }
}

/// Artifacts applied by [`crate::acquire`], in physical order: spin history
/// (within the PSF), bias, noise, then a global gain.
#[derive(Debug, Clone, PartialEq)]
pub struct ArtifactSpec {
    /// Signal-to-noise ratio: mean noise-free brain signal / noise σ
    /// (per channel of the complex signal). `None`: no noise.
    pub snr: Option<f64>,
    pub bias: Option<BiasField>,
    pub spin_history: Option<SpinHistory>,
    /// Output scale (scanner-like units; amniotic fluid ≈ gain).
    pub gain: f64,
}

impl Default for ArtifactSpec {
    fn default() -> Self {
        Self::none()
    }
}

impl ArtifactSpec {
    /// A clean acquisition (no noise, bias or spin history; gain 1000).
    pub fn none() -> Self {
        Self {
            snr: None,
            bias: None,
            spin_history: None,
            gain: 1000.0,
        }
    }

    pub fn validate(&self) -> Result<(), SimError> {
        if let Some(s) = self.snr {
            crate::check_range("SNR", s, 0.1, 1e6)?;
        }
        crate::check_range("gain", self.gain, 1e-6, 1e9)?;
        Ok(())
    }
}

/// Replaces each voxel s by |s + σ(n₁ + i n₂)| (Rician magnitude noise),
/// deterministic for a given `seed` whatever the thread count.
pub fn add_rician_noise(data: &mut Array3<f32>, sigma: f64, seed: u64) {
    if sigma <= 0.0 {
        return;
    }
    let (_, ny, nz) = data.dim();
    let slab = (ny * nz).max(1);
    if let Some(slice) = data.as_slice_mut() {
        slice
            .par_chunks_mut(slab)
            .enumerate()
            .for_each(|(i, chunk)| {
                let mut rng = rng_from_seed(derive_seed(seed, i as u64, 0x4e4f_4953));
                for v in chunk {
                    let re = *v as f64 + sigma * normal(&mut rng);
                    let im = sigma * normal(&mut rng);
                    *v = re.hypot(im) as f32;
                }
            });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use e3pose_core::Pose;
    use nalgebra::Rotation3;

    #[test]
    fn monomials_of_order_three() {
        let m = BiasField::monomials(3);
        assert_eq!(m.len(), 20);
        assert_eq!(m[0], [0, 0, 0]);
        assert!(m.iter().all(|e| e.iter().sum::<u32>() <= 3));
        // `at` evaluates exactly these monomials, in this order
        let mut rng = rng_from_seed(4);
        let b =
            BiasField::random(&mut rng, 3, 0.5, Point3::new(1.0, 2.0, 3.0), 50.0).expect("valid");
        let p = Point3::new(20.0, -11.0, 37.0);
        let u = (p - b.centre) / b.half_extent_mm;
        let direct: f64 = m
            .iter()
            .zip(&b.coefficients)
            .map(|(e, c)| c * u.x.powi(e[0] as i32) * u.y.powi(e[1] as i32) * u.z.powi(e[2] as i32))
            .sum();
        assert!((b.at(&p) - direct.exp()).abs() < 1e-12);
    }

    #[test]
    fn bias_is_positive_smooth_and_validated() {
        let mut rng = rng_from_seed(3);
        let b = BiasField::random(&mut rng, 3, 0.5, Point3::origin(), 100.0).expect("valid");
        assert!((b.at(&Point3::origin()) - 1.0).abs() < 1e-12);
        let p = Point3::new(40.0, -30.0, 20.0);
        let q = p + Vector3::new(1.0, 0.0, 0.0);
        assert!(b.at(&p) > 0.0);
        assert!((b.at(&p) - b.at(&q)).abs() < 0.05 * b.at(&p));
        assert!(BiasField::new(Point3::origin(), 100.0, 3, vec![0.0; 4]).is_err());
        assert!(BiasField::random(&mut rng, 3, f64::NAN, Point3::origin(), 100.0).is_err());
    }

    #[test]
    fn spin_history_band() {
        let plane = Plane::new(Pose::new(
            Rotation3::identity(),
            Vector3::new(0.0, 0.0, 10.0),
        ));
        let sh = SpinHistory::new(plane, 3.0, 1.0, 4.0).expect("valid");
        assert!((sh.alpha - (-0.25f64).exp()).abs() < 1e-12);
        assert!((sh.sigma_mm() * FWHM_PER_SIGMA - 3.0).abs() < 1e-12);
        // Full saturation α at the plane, none far away, half depth at ±FWHM/2.
        assert!((sh.factor(&Point3::new(5.0, 7.0, 10.0), 0.0) - (1.0 - sh.alpha)).abs() < 1e-12);
        assert!((sh.factor(&Point3::new(0.0, 0.0, 40.0), 0.0) - 1.0).abs() < 1e-9);
        assert!(
            (sh.factor(&Point3::new(0.0, 0.0, 11.5), 0.0) - (1.0 - sh.alpha / 2.0)).abs() < 1e-9
        );
        // Blurring keeps the integral of the dip along the normal.
        let integral = |var: f64| {
            (-2000..=2000)
                .map(|k| 1.0 - sh.factor(&Point3::new(0.0, 0.0, 10.0 + k as f64 * 0.01), var))
                .sum::<f64>()
                * 0.01
        };
        assert!((integral(0.0) - integral(3.0)).abs() < 1e-6);
        assert!(SpinHistory::new(plane, -1.0, 1.0, 4.0).is_err());
        assert!(SpinHistory::with_alpha(plane, 3.0, 1.5).is_err());
    }

    #[test]
    fn rician_noise_statistics_and_determinism() {
        let mut a = Array3::<f32>::zeros((8, 50, 50));
        add_rician_noise(&mut a, 2.0, 9);
        // Rayleigh mean σ·sqrt(π/2) on zero signal
        let mean = a.iter().map(|&v| v as f64).sum::<f64>() / a.len() as f64;
        assert!(
            (mean - 2.0 * (std::f64::consts::PI / 2.0).sqrt()).abs() < 0.05,
            "{mean}"
        );
        let mut b = Array3::<f32>::zeros((8, 50, 50));
        add_rician_noise(&mut b, 2.0, 9);
        assert_eq!(a, b);
        let mut s = Array3::<f32>::from_elem((4, 50, 50), 100.0);
        add_rician_noise(&mut s, 2.0, 1);
        let m = s.iter().map(|&v| v as f64).sum::<f64>() / s.len() as f64;
        assert!((m - 100.0).abs() < 0.2, "{m}");
    }
}

//! Head sizes of the harmonic family, from the INTERGROWTH-21st fetal growth
//! standards (Papageorghiou et al., "International standards for fetal
//! growth based on serial ultrasound measurements", Lancet 384:869–879, 2014):
//!
//! - head circumference HC = −28.2849 + 1.69267·GA² − 0.397485·GA²·ln GA (mm);
//! - biparietal diameter (outer–inner) BPD = 5.60878 + 0.158369·GA² − 0.00256379·GA³ (mm);
//!
//! with GA in weeks. The occipitofrontal diameter is the long axis of the
//! ellipse of perimeter HC whose short axis is the outer skull width
//! (BPD plus one skull thickness), solved numerically (Ramanujan's perimeter).
//! Eye and cerebellum sizes are linear rules of thumb of this family
//! (ocular diameter ≈ 0.42·GA + 0.3 mm, inner interocular distance
//! ≈ 0.45·GA + 3 mm, transverse cerebellar diameter ≈ GA mm at 20 weeks and
//! 1.45 mm per week after, slightly convex). The first family's biometry is
//! not used.

use crate::SimError;
use crate::rng::{SimRng, normal_clipped};

/// Gestational ages the family is built for (weeks).
pub const GA_MIN: f64 = 18.0;
pub const GA_MAX: f64 = 38.0;

pub fn intergrowth_hc_mm(ga: f64) -> f64 {
    -28.2849 + 1.69267 * ga * ga - 0.397485 * ga * ga * ga.ln()
}

pub fn intergrowth_bpd_mm(ga: f64) -> f64 {
    5.60878 + 0.158369 * ga * ga - 0.00256379 * ga * ga * ga
}

/// Perimeter of an ellipse of semi-axes a, b (Ramanujan's first approximation).
pub fn ellipse_perimeter(a: f64, b: f64) -> f64 {
    std::f64::consts::PI * (3.0 * (a + b) - ((3.0 * a + b) * (a + 3.0 * b)).sqrt())
}

/// The semi-axis b ≥ a·0.9 giving perimeter `p` with semi-axis `a`.
fn solve_semi_axis(a: f64, p: f64) -> f64 {
    let (mut lo, mut hi) = (0.9 * a, 3.0 * a);
    for _ in 0..80 {
        let m = 0.5 * (lo + hi);
        if ellipse_perimeter(a, m) < p {
            lo = m;
        } else {
            hi = m;
        }
    }
    0.5 * (lo + hi)
}

/// The head measurements of one fetus (mm).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Growth {
    pub ga_weeks: f64,
    pub hc_mm: f64,
    /// Biparietal diameter, outer–inner (as measured on ultrasound).
    pub bpd_mm: f64,
    pub skull_mm: f64,
    /// Outer skull width and length.
    pub width_mm: f64,
    pub length_mm: f64,
    pub ocular_mm: f64,
    /// Centre-to-centre distance of the two globes.
    pub eye_separation_mm: f64,
    pub tcd_mm: f64,
}

impl Growth {
    /// A random fetus: HC and BPD ± 3.5 % (1 SD, independently, so the
    /// cephalic index varies), eyes and cerebellum ± 6 %, skull thickness ± 20 %.
    pub fn sample(ga: f64, rng: &mut SimRng) -> Result<Growth, SimError> {
        crate::check_range("gestational age (weeks)", ga, GA_MIN, GA_MAX)?;
        let g = ((ga - GA_MIN) / (GA_MAX - GA_MIN)).clamp(0.0, 1.0);
        let hc = intergrowth_hc_mm(ga) * normal_clipped(rng, 1.0, 0.035);
        let bpd = intergrowth_bpd_mm(ga) * normal_clipped(rng, 1.0, 0.035);
        let skull = (0.9 + 1.6 * g) * normal_clipped(rng, 1.0, 0.2);
        let width = bpd + skull;
        let a = width / 2.0;
        // keep the cephalic index (width / length) in 0.68–0.92
        let b = solve_semi_axis(a, hc).clamp(a / 0.92, a / 0.68);
        let eyes = normal_clipped(rng, 1.0, 0.06);
        let ocular = (0.42 * ga + 0.3) * eyes;
        let inner = (0.45 * ga + 3.0) * normal_clipped(rng, 1.0, 0.06);
        let d = ga - 20.0;
        let tcd = (20.0 + 1.45 * d + 0.005 * d * d) * normal_clipped(rng, 1.0, 0.06);
        Ok(Growth {
            ga_weeks: ga,
            hc_mm: hc,
            bpd_mm: bpd,
            skull_mm: skull,
            width_mm: width,
            length_mm: 2.0 * b,
            ocular_mm: ocular,
            eye_separation_mm: inner + ocular,
            tcd_mm: tcd,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::rng_from_seed;

    #[test]
    fn intergrowth_values() {
        // published 50th centiles: HC ≈ 175 / 280 / 330 mm, BPD ≈ 48 / 79 / 93 mm at 20 / 30 / 38 weeks
        for (ga, hc, bpd) in [
            (20.0, 173.0, 48.0),
            (30.0, 278.0, 79.0),
            (38.0, 328.0, 93.0),
        ] {
            assert!((intergrowth_hc_mm(ga) - hc).abs() < 6.0, "HC {ga}");
            assert!((intergrowth_bpd_mm(ga) - bpd).abs() < 3.0, "BPD {ga}");
        }
        let p = ellipse_perimeter(30.0, 40.0);
        assert!((solve_semi_axis(30.0, p) - 40.0).abs() < 1e-6);
        let mut rng = rng_from_seed(3);
        let g = Growth::sample(30.0, &mut rng).expect("valid GA");
        let ci = g.width_mm / g.length_mm;
        assert!((0.68..=0.92).contains(&ci), "CI {ci}");
        assert!(g.eye_separation_mm > g.ocular_mm);
        assert!(Growth::sample(17.0, &mut rng).is_err());
    }
}

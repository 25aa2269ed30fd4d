//! Fetal head size from gestational age.
//!
//! Sources (growth curves used as published formulas or ratios):
//! - Biparietal diameter: the inverse of Hadlock's regression of menstrual
//!   age on BPD, GA = 9.54 + 1.482·BPD + 0.1676·BPD² (GA in weeks, BPD in cm;
//!   Hadlock, Deter, Harrist, Park, "Estimating fetal age: computer-assisted
//!   analysis of multiple fetal growth parameters", Radiology 152:497–501, 1984).
//!   It gives 47 mm at 20 weeks and 93 mm at 38 weeks.
//! - Occipitofrontal diameter through the cephalic index CI = BPD/OFD, mean
//!   0.783 with ±1 SD ≈ 0.74–0.83 in utero, 14–40 weeks (Hadlock, Deter,
//!   Carpenter, Park, "Estimating fetal age: effect of head shape on BPD",
//!   AJR 137:83–85, 1981).
//! - Transverse cerebellar diameter: ≈ GA in mm up to about 22 weeks
//!   (Goldstein et al., Am J Obstet Gynecol 156:1065–1069, 1987), then about
//!   1.75 mm per week to ≈ 50 mm at 38 weeks.
//! - Eyes: ocular diameter ≈ 0.17·BPD and binocular (outer–outer) distance
//!   ≈ 0.6·BPD, ratios read off published fetal orbital biometry (e.g. Jeanty
//!   et al., "The binocular distance", J Ultrasound Med 3:241–243, 1984);
//!   they are proportions, not fitted curves.
//!
//! BPD is treated as the outer width of the skull and OFD as its outer length.

use crate::SimError;
use crate::rng::{SimRng, normal_clipped};

/// Youngest and oldest gestational ages the phantom supports (weeks).
pub const GA_MIN: f64 = 18.0;
pub const GA_MAX: f64 = 38.0;

pub const CEPHALIC_INDEX_MEAN: f64 = 0.783;
pub const CEPHALIC_INDEX_SD: f64 = 0.044;

/// Mean biparietal diameter (mm) at `ga_weeks`, from Hadlock 1984.
pub fn mean_bpd_mm(ga_weeks: f64) -> f64 {
    let (a, b, c) = (0.1676, 1.482, 9.54 - ga_weeks);
    let bpd_cm = (-b + (b * b - 4.0 * a * c).max(0.0).sqrt()) / (2.0 * a);
    bpd_cm * 10.0
}

/// Mean transverse cerebellar diameter (mm).
pub fn mean_tcd_mm(ga_weeks: f64) -> f64 {
    if ga_weeks <= 22.0 {
        ga_weeks
    } else {
        22.0 + 1.75 * (ga_weeks - 22.0)
    }
}

/// Head measurements of one fetus.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Biometry {
    pub ga_weeks: f64,
    pub bpd_mm: f64,
    pub ofd_mm: f64,
    pub ocular_diameter_mm: f64,
    /// Centre-to-centre distance of the two eyes.
    pub eye_separation_mm: f64,
    pub tcd_mm: f64,
}

impl Biometry {
    fn check_ga(ga_weeks: f64) -> Result<f64, SimError> {
        crate::check_range("gestational age (weeks)", ga_weeks, GA_MIN, GA_MAX)
    }

    /// The population mean at `ga_weeks` (18–38).
    pub fn mean(ga_weeks: f64) -> Result<Self, SimError> {
        let ga = Self::check_ga(ga_weeks)?;
        Ok(Self::from_bpd(
            ga,
            mean_bpd_mm(ga),
            CEPHALIC_INDEX_MEAN,
            1.0,
            1.0,
        ))
    }

    /// A random fetus at `ga_weeks`: BPD ± 4.5 % (1 SD), cephalic index from
    /// Hadlock's distribution, eye and cerebellum sizes ± 5 %; all clipped at 2.5 SD.
    pub fn sample(ga_weeks: f64, rng: &mut SimRng) -> Result<Self, SimError> {
        let ga = Self::check_ga(ga_weeks)?;
        let bpd = mean_bpd_mm(ga) * normal_clipped(rng, 1.0, 0.045);
        let ci = normal_clipped(rng, CEPHALIC_INDEX_MEAN, CEPHALIC_INDEX_SD);
        let eyes = normal_clipped(rng, 1.0, 0.05);
        let tcd = normal_clipped(rng, 1.0, 0.05);
        Ok(Self::from_bpd(ga, bpd, ci, eyes, tcd))
    }

    fn from_bpd(ga: f64, bpd: f64, ci: f64, eye_scale: f64, tcd_scale: f64) -> Self {
        let od = 0.17 * bpd * eye_scale;
        Self {
            ga_weeks: ga,
            bpd_mm: bpd,
            ofd_mm: bpd / ci,
            ocular_diameter_mm: od,
            eye_separation_mm: 0.6 * bpd * eye_scale.sqrt() - od,
            tcd_mm: mean_tcd_mm(ga) * tcd_scale * (bpd / mean_bpd_mm(ga)),
        }
    }

    /// Head circumference of the skull ellipse (Ramanujan's approximation).
    pub fn head_circumference_mm(&self) -> f64 {
        let (a, b) = (self.bpd_mm / 2.0, self.ofd_mm / 2.0);
        let h = ((a - b) / (a + b)).powi(2);
        std::f64::consts::PI * (a + b) * (1.0 + 3.0 * h / (10.0 + (4.0 - 3.0 * h).sqrt()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hadlock_values() {
        assert!(
            (mean_bpd_mm(20.0) - 47.0).abs() < 1.5,
            "{}",
            mean_bpd_mm(20.0)
        );
        assert!(
            (mean_bpd_mm(38.0) - 93.0).abs() < 1.5,
            "{}",
            mean_bpd_mm(38.0)
        );
        // the inverse really inverts Hadlock's formula
        let b = mean_bpd_mm(30.0) / 10.0;
        assert!((9.54 + 1.482 * b + 0.1676 * b * b - 30.0).abs() < 1e-9);
        let m = Biometry::mean(30.0).expect("valid GA");
        // HC at 30 weeks is about 27–28 cm (Hadlock)
        let hc = m.head_circumference_mm();
        assert!((260.0..295.0).contains(&hc), "HC {hc}");
        assert!(Biometry::mean(17.0).is_err());
        assert!(Biometry::mean(f64::NAN).is_err());
    }
}

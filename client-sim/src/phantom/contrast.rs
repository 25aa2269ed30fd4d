//! Tissue classes and their EPI T2*-weighted intensities.

use crate::rng::{SimRng, normal, uniform};

/// Every tissue class the phantom distinguishes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Tissue {
    Air = 0,
    MaternalFat,
    MaternalMuscle,
    MaternalOrgan,
    MaternalBowel,
    MaternalBone,
    MaternalFluid,
    Myometrium,
    Placenta,
    AmnioticFluid,
    FetalSoft,
    FetalBone,
    FetalLung,
    FetalLiver,
    FetalHeart,
    FetalFluid,
    SpinalCord,
    Csf,
    Ventricle,
    Cortex,
    WhiteMatter,
    DeepGrey,
    Cerebellum,
    Brainstem,
    Lesion,
    OrbitFat,
    Vitreous,
    Lens,
    /// Umbilical cord (Wharton's jelly about the vessels).
    Cord,
}

/// Number of tissue classes.
pub const N_TISSUES: usize = Tissue::Cord as usize + 1;

/// All tissues in discriminant order.
pub const ALL_TISSUES: [Tissue; N_TISSUES] = [
    Tissue::Air,
    Tissue::MaternalFat,
    Tissue::MaternalMuscle,
    Tissue::MaternalOrgan,
    Tissue::MaternalBowel,
    Tissue::MaternalBone,
    Tissue::MaternalFluid,
    Tissue::Myometrium,
    Tissue::Placenta,
    Tissue::AmnioticFluid,
    Tissue::FetalSoft,
    Tissue::FetalBone,
    Tissue::FetalLung,
    Tissue::FetalLiver,
    Tissue::FetalHeart,
    Tissue::FetalFluid,
    Tissue::SpinalCord,
    Tissue::Csf,
    Tissue::Ventricle,
    Tissue::Cortex,
    Tissue::WhiteMatter,
    Tissue::DeepGrey,
    Tissue::Cerebellum,
    Tissue::Brainstem,
    Tissue::Lesion,
    Tissue::OrbitFat,
    Tissue::Vitreous,
    Tissue::Lens,
    Tissue::Cord,
];

/// Label values of the label maps.
pub const LABEL_BACKGROUND: u8 = 0;
pub const LABEL_BRAIN: u8 = 1;
pub const LABEL_EYES: u8 = 2;

impl Tissue {
    /// The label-map class: 1 brain (parenchyma, ventricles, cerebellum,
    /// brainstem above the foramen magnum, lesions), 2 eyes (globe and lens),
    /// 0 everything else (extra-axial CSF and the interhemispheric fissure included).
    pub fn label(self) -> u8 {
        match self {
            Tissue::Ventricle
            | Tissue::Cortex
            | Tissue::WhiteMatter
            | Tissue::DeepGrey
            | Tissue::Cerebellum
            | Tissue::Brainstem
            | Tissue::Lesion => LABEL_BRAIN,
            Tissue::Vitreous | Tissue::Lens => LABEL_EYES,
            _ => LABEL_BACKGROUND,
        }
    }

    /// Whether the tissue belongs to the fetus (its texture moves with the head).
    pub fn is_fetal(self) -> bool {
        (self as u8) >= Tissue::FetalSoft as u8
    }

    /// Typical EPI T2*-weighted signal relative to amniotic fluid (1.0):
    /// fluids bright, fetal white matter (high water content) brighter than
    /// cortex and deep grey matter, bone, fat-suppressed fat, blood and liver dark.
    pub fn nominal_intensity(self) -> f64 {
        match self {
            Tissue::Air => 0.0,
            Tissue::MaternalFat => 0.14,
            Tissue::MaternalMuscle => 0.22,
            Tissue::MaternalOrgan => 0.34,
            Tissue::MaternalBowel => 0.32,
            Tissue::MaternalBone => 0.08,
            Tissue::MaternalFluid => 0.9,
            Tissue::Myometrium => 0.38,
            Tissue::Placenta => 0.52,
            Tissue::AmnioticFluid => 1.0,
            Tissue::FetalSoft => 0.30,
            Tissue::FetalBone => 0.10,
            Tissue::FetalLung => 0.58,
            Tissue::FetalLiver => 0.18,
            Tissue::FetalHeart => 0.16,
            Tissue::FetalFluid => 0.9,
            Tissue::SpinalCord => 0.40,
            Tissue::Csf => 0.95,
            Tissue::Ventricle => 0.93,
            Tissue::Cortex => 0.36,
            Tissue::WhiteMatter => 0.56,
            Tissue::DeepGrey => 0.38,
            Tissue::Cerebellum => 0.40,
            Tissue::Brainstem => 0.37,
            Tissue::Lesion => 0.9,
            Tissue::OrbitFat => 0.16,
            Tissue::Vitreous => 0.92,
            Tissue::Lens => 0.12,
            Tissue::Cord => 0.5,
        }
    }

    /// Relative amplitude of the smooth intra-tissue texture.
    fn texture_amplitude(self) -> f64 {
        match self {
            Tissue::Air => 0.0,
            Tissue::AmnioticFluid | Tissue::Csf | Tissue::Ventricle | Tissue::Vitreous => 0.03,
            Tissue::MaternalFluid | Tissue::FetalFluid => 0.05,
            Tissue::Placenta => 0.18,
            Tissue::MaternalOrgan | Tissue::MaternalMuscle | Tissue::MaternalFat => 0.2,
            Tissue::MaternalBowel => 0.0, // has its own pattern
            Tissue::Myometrium => 0.15,
            _ => 0.08,
        }
    }
}

/// How tissue intensities are drawn for a phantom.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ContrastMode {
    /// EPI T2*-like: each tissue's nominal intensity times a random factor
    /// (log-normal, ~15 %), so fluids stay bright and the ordering mostly holds.
    #[default]
    T2Star,
    /// Every tissue uniform in [0.05, 1]: a domain-randomisation mode that
    /// forces a network onto shape cues.
    Randomized,
}

/// The intensities of one phantom.
#[derive(Debug, Clone, PartialEq)]
pub struct Contrast {
    pub mode: ContrastMode,
    intensity: [f64; N_TISSUES],
    texture: [f64; N_TISSUES],
    /// Feature size of the texture (mm).
    pub texture_scale_mm: f64,
    /// Dark (gas, content) and bright (fluid) ends of maternal bowel.
    bowel: (f64, f64),
}

impl Contrast {
    pub fn sample(mode: ContrastMode, rng: &mut SimRng) -> Self {
        let mut intensity = [0.0; N_TISSUES];
        let mut texture = [0.0; N_TISSUES];
        for t in ALL_TISSUES {
            if t == Tissue::Cord {
                // Only randomised anatomy has a cord, and it draws the cord's
                // signal from its own stream (`set_cord`): drawing it here would
                // shift every later draw of a typical phantom.
                intensity[t as usize] = t.nominal_intensity();
                texture[t as usize] = t.texture_amplitude();
                continue;
            }
            intensity[t as usize] = match (t, mode) {
                (Tissue::Air, _) => 0.0,
                (_, ContrastMode::T2Star) => {
                    t.nominal_intensity() * (0.15 * normal(rng)).clamp(-0.4, 0.4).exp()
                }
                (_, ContrastMode::Randomized) => uniform(rng, 0.05, 1.0),
            };
            texture[t as usize] = t.texture_amplitude() * uniform(rng, 0.5, 1.5);
        }
        // Keep fluids the brightest in the T2* mode, as on a real EPI.
        if mode == ContrastMode::T2Star {
            let fluid = intensity[Tissue::AmnioticFluid as usize];
            for t in ALL_TISSUES {
                if !matches!(
                    t,
                    Tissue::AmnioticFluid
                        | Tissue::Csf
                        | Tissue::Ventricle
                        | Tissue::Vitreous
                        | Tissue::MaternalFluid
                        | Tissue::FetalFluid
                        | Tissue::Lesion
                ) {
                    let v = &mut intensity[t as usize];
                    *v = v.min(0.8 * fluid);
                }
            }
        }
        let bowel = match mode {
            ContrastMode::T2Star => (uniform(rng, 0.05, 0.2), uniform(rng, 0.5, 0.85)),
            ContrastMode::Randomized => (uniform(rng, 0.0, 0.5), uniform(rng, 0.5, 1.0)),
        };
        Self {
            mode,
            intensity,
            texture,
            texture_scale_mm: uniform(rng, 8.0, 20.0),
            bowel,
        }
    }

    pub fn intensity(&self, t: Tissue) -> f64 {
        self.intensity[t as usize]
    }

    pub(crate) fn set(&mut self, t: Tissue, v: f64) {
        self.intensity[t as usize] = v;
    }

    /// The cord's signal from a uniform draw `u` in [0, 1): the contrast
    /// mode's own rule (near nominal under T2*, anything when randomised).
    pub(crate) fn set_cord(&mut self, u: f64) {
        let v = match self.mode {
            ContrastMode::T2Star => Tissue::Cord.nominal_intensity() * (0.7 + 0.6 * u),
            ContrastMode::Randomized => 0.05 + 0.95 * u,
        };
        self.set(Tissue::Cord, v);
    }

    /// Signal of tissue `t` given texture noise values in [-1, 1].
    #[inline]
    pub fn signal(&self, t: Tissue, tex: f64, tex_fine: f64) -> f64 {
        if t == Tissue::MaternalBowel {
            let w = (0.5 + 0.75 * tex_fine).clamp(0.0, 1.0);
            return self.bowel.0 + (self.bowel.1 - self.bowel.0) * w;
        }
        let i = t as usize;
        (self.intensity[i] * (1.0 + self.texture[i] * tex)).max(0.0)
    }
}

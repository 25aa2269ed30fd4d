//! Tissues of the harmonic family and its own EPI-like contrast model.
//!
//! Every volume draws each tissue's intensity uniformly from that tissue's
//! range (relative to amniotic fluid ≈ 1; fluids bright, fetal white matter
//! brighter than cortex, bone and fat dark), then applies one random gamma
//! (0.8–1.25) to the whole table. Texture is multiplicative:
//! s = I·(1 + a·F), F a smooth field of about unit spread.

use crate::rng::{SimRng, uniform};

/// Every tissue of the harmonic family.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Tissue {
    Air = 0,
    MotherFat,
    MotherMuscle,
    MotherViscera,
    MotherGas,
    MotherFluid,
    MotherBone,
    Myometrium,
    Placenta,
    Amniotic,
    // fetal tissues from here on
    Skin,
    Skull,
    Csf,
    Cortex,
    WhiteMatter,
    DeepGrey,
    Ventricle,
    Cerebellum,
    Brainstem,
    Cord,
    Vitreous,
    Lens,
    OrbitFat,
    Body,
    Lung,
    Liver,
    Stomach,
    Spine,
    Limb,
}

pub const N_TISSUES: usize = Tissue::Limb as usize + 1;

/// All tissues in discriminant order.
pub const ALL: [Tissue; N_TISSUES] = [
    Tissue::Air,
    Tissue::MotherFat,
    Tissue::MotherMuscle,
    Tissue::MotherViscera,
    Tissue::MotherGas,
    Tissue::MotherFluid,
    Tissue::MotherBone,
    Tissue::Myometrium,
    Tissue::Placenta,
    Tissue::Amniotic,
    Tissue::Skin,
    Tissue::Skull,
    Tissue::Csf,
    Tissue::Cortex,
    Tissue::WhiteMatter,
    Tissue::DeepGrey,
    Tissue::Ventricle,
    Tissue::Cerebellum,
    Tissue::Brainstem,
    Tissue::Cord,
    Tissue::Vitreous,
    Tissue::Lens,
    Tissue::OrbitFat,
    Tissue::Body,
    Tissue::Lung,
    Tissue::Liver,
    Tissue::Stomach,
    Tissue::Spine,
    Tissue::Limb,
];

/// Label classes (the same as the first family's and the pipeline's).
pub const LABEL_BACKGROUND: u8 = 0;
pub const LABEL_BRAIN: u8 = 1;
pub const LABEL_EYES: u8 = 2;

impl Tissue {
    /// 1 brain (parenchyma, ventricles, cerebellum, brainstem inside the
    /// cranium), 2 eyes (globe and lens), 0 everything else.
    pub fn label(self) -> u8 {
        match self {
            Tissue::Cortex
            | Tissue::WhiteMatter
            | Tissue::DeepGrey
            | Tissue::Ventricle
            | Tissue::Cerebellum
            | Tissue::Brainstem => LABEL_BRAIN,
            Tissue::Vitreous | Tissue::Lens => LABEL_EYES,
            _ => LABEL_BACKGROUND,
        }
    }

    pub fn is_fetal(self) -> bool {
        (self as u8) >= Tissue::Skin as u8
    }

    /// The range each volume draws the intensity from.
    pub fn range(self) -> (f64, f64) {
        match self {
            Tissue::Air => (0.0, 0.0),
            Tissue::MotherFat => (0.05, 0.28),
            Tissue::MotherMuscle => (0.14, 0.3),
            Tissue::MotherViscera => (0.22, 0.45),
            Tissue::MotherGas => (0.02, 0.12),
            Tissue::MotherFluid => (0.65, 0.95),
            Tissue::MotherBone => (0.03, 0.12),
            Tissue::Myometrium => (0.25, 0.5),
            Tissue::Placenta => (0.35, 0.65),
            Tissue::Amniotic => (0.85, 1.0),
            Tissue::Skin => (0.2, 0.42),
            Tissue::Skull => (0.04, 0.18),
            Tissue::Csf => (0.8, 1.0),
            Tissue::Cortex => (0.25, 0.45),
            Tissue::WhiteMatter => (0.45, 0.7),
            Tissue::DeepGrey => (0.25, 0.45),
            Tissue::Ventricle => (0.75, 0.98),
            Tissue::Cerebellum => (0.28, 0.5),
            Tissue::Brainstem => (0.25, 0.45),
            Tissue::Cord => (0.3, 0.5),
            Tissue::Vitreous => (0.7, 0.95),
            Tissue::Lens => (0.05, 0.25),
            Tissue::OrbitFat => (0.1, 0.3),
            Tissue::Body => (0.2, 0.4),
            Tissue::Lung => (0.45, 0.7),
            Tissue::Liver => (0.1, 0.25),
            Tissue::Stomach => (0.7, 0.95),
            Tissue::Spine => (0.05, 0.2),
            Tissue::Limb => (0.2, 0.42),
        }
    }

    /// Typical texture amplitude (relative).
    fn texture(self) -> f64 {
        match self {
            Tissue::Air => 0.0,
            Tissue::Amniotic
            | Tissue::Csf
            | Tissue::Ventricle
            | Tissue::Vitreous
            | Tissue::Stomach
            | Tissue::MotherFluid => 0.03,
            Tissue::Placenta | Tissue::MotherViscera | Tissue::MotherMuscle => 0.15,
            Tissue::Myometrium | Tissue::MotherFat => 0.12,
            Tissue::Cortex | Tissue::WhiteMatter | Tissue::DeepGrey => 0.06,
            _ => 0.08,
        }
    }
}

/// The intensities of one volume.
#[derive(Debug, Clone, PartialEq)]
pub struct Contrast {
    intensity: [f64; N_TISSUES],
    texture: [f64; N_TISSUES],
    pub gamma: f64,
}

impl Contrast {
    pub fn sample(rng: &mut SimRng) -> Contrast {
        let gamma = uniform(rng, 0.8, 1.25);
        let mut intensity = [0.0; N_TISSUES];
        let mut texture = [0.0; N_TISSUES];
        for t in ALL {
            let (lo, hi) = t.range();
            intensity[t as usize] = uniform(rng, lo, hi).powf(gamma);
            texture[t as usize] = t.texture() * uniform(rng, 0.5, 1.5);
        }
        Contrast {
            intensity,
            texture,
            gamma,
        }
    }

    pub fn intensity(&self, t: Tissue) -> f64 {
        self.intensity[t as usize]
    }

    /// Signal of `t` under texture value `f` (about −1..1).
    #[inline]
    pub fn signal(&self, t: Tissue, f: f64) -> f64 {
        let i = t as usize;
        (self.intensity[i] * (1.0 + self.texture[i] * f)).max(0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::rng_from_seed;

    #[test]
    fn table_is_complete_and_ordered_like_an_epi() {
        for (i, t) in ALL.iter().enumerate() {
            assert_eq!(*t as usize, i);
        }
        let mut rng = rng_from_seed(1);
        for _ in 0..50 {
            let c = Contrast::sample(&mut rng);
            assert!(c.intensity(Tissue::Csf) > c.intensity(Tissue::WhiteMatter));
            assert!(c.intensity(Tissue::Amniotic) > c.intensity(Tissue::Placenta));
            assert!(c.intensity(Tissue::WhiteMatter) >= c.intensity(Tissue::Skull));
            assert_eq!(c.intensity(Tissue::Air), 0.0);
        }
        assert_eq!(Tissue::Vitreous.label(), LABEL_EYES);
        assert_eq!(Tissue::Csf.label(), LABEL_BACKGROUND);
        assert_eq!(Tissue::Cerebellum.label(), LABEL_BRAIN);
        assert!(Tissue::Skin.is_fetal() && !Tissue::Amniotic.is_fetal());
    }
}

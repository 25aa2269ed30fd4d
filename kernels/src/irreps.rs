//! e3nn-style irreps strings and their channel layout (`train/BUNDLE.md` §5.1).

use std::fmt;

/// One irreducible representation of O(3): degree `l`, parity `p` (+1 even `e`, −1 odd `o`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Irrep {
    pub l: u32,
    pub p: i8,
}

impl Irrep {
    pub const fn new(l: u32, p: i8) -> Self {
        Self { l, p }
    }

    /// Number of components, `2l + 1`.
    pub fn dim(self) -> usize {
        2 * self.l as usize + 1
    }

    /// `0e`: the only irrep that instance norm centres and that carries a bias.
    pub fn is_scalar(self) -> bool {
        self.l == 0 && self.p == 1
    }

    /// Parity of the spherical harmonic of the same degree, `(-1)^l`.
    pub fn sh_parity(self) -> i8 {
        if self.l.is_multiple_of(2) { 1 } else { -1 }
    }
}

impl fmt::Display for Irrep {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}{}", self.l, if self.p == 1 { 'e' } else { 'o' })
    }
}

/// A block of `mul` copies of one irrep, at channel `offset` (mul-major).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct IrrepBlock {
    pub mul: usize,
    pub ir: Irrep,
    pub offset: usize,
}

impl IrrepBlock {
    pub fn dim(&self) -> usize {
        self.mul * self.ir.dim()
    }
}

/// An ordered (not sorted) list of irrep blocks.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Irreps {
    blocks: Vec<IrrepBlock>,
}

/// Why an irreps string did not parse.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("irreps string {text:?} does not parse: {reason}")]
pub struct IrrepsParseError {
    pub text: String,
    pub reason: String,
}

impl Irreps {
    /// Parses `"8x0e+8x0o + 4x1e"`; a missing multiplicity means 1; `""` is empty.
    pub fn parse(text: &str) -> Result<Self, IrrepsParseError> {
        let err = |reason: String| IrrepsParseError {
            text: text.to_owned(),
            reason,
        };
        let mut blocks = Vec::new();
        let mut offset = 0usize;
        let trimmed = text.trim();
        if trimmed.is_empty() {
            return Ok(Self { blocks });
        }
        for part in trimmed.split('+') {
            let part = part.trim();
            let (mul, ir) = match part.split_once('x') {
                Some((m, ir)) => (
                    m.trim()
                        .parse::<usize>()
                        .map_err(|_| err(format!("bad multiplicity in {part:?}")))?,
                    ir.trim(),
                ),
                None => (1, part),
            };
            let (ldigits, parity) = ir.split_at(ir.len().saturating_sub(1));
            let p = match parity {
                "e" => 1,
                "o" => -1,
                _ => return Err(err(format!("bad parity in {part:?}"))),
            };
            let l = ldigits
                .parse::<u32>()
                .map_err(|_| err(format!("bad degree in {part:?}")))?;
            if l > 16 {
                return Err(err(format!("degree {l} is out of range")));
            }
            if mul > 1 << 20 {
                return Err(err(format!("multiplicity {mul} is out of range")));
            }
            let ir = Irrep::new(l, p);
            blocks.push(IrrepBlock { mul, ir, offset });
            offset += mul * ir.dim();
        }
        Ok(Self { blocks })
    }

    pub fn blocks(&self) -> &[IrrepBlock] {
        &self.blocks
    }

    /// Total number of channels, Σ mul·(2l+1).
    pub fn dim(&self) -> usize {
        self.blocks.iter().map(IrrepBlock::dim).sum()
    }

    /// Number of irrep copies, Σ mul.
    pub fn num_irreps(&self) -> usize {
        self.blocks.iter().map(|b| b.mul).sum()
    }

    /// Number of `0e` copies.
    pub fn num_scalars(&self) -> usize {
        self.blocks
            .iter()
            .filter(|b| b.ir.is_scalar())
            .map(|b| b.mul)
            .sum()
    }

    /// The block index and irrep of every channel.
    pub fn channel_blocks(&self) -> Vec<usize> {
        let mut out = Vec::with_capacity(self.dim());
        for (j, b) in self.blocks.iter().enumerate() {
            out.extend(std::iter::repeat_n(j, b.dim()));
        }
        out
    }

    /// Every irrep copy in order: (channel offset, irrep).
    pub fn copies(&self) -> impl Iterator<Item = (usize, Irrep)> + '_ {
        self.blocks
            .iter()
            .flat_map(|b| (0..b.mul).map(move |u| (b.offset + u * b.ir.dim(), b.ir)))
    }
}

impl fmt::Display for Irreps {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (j, b) in self.blocks.iter().enumerate() {
            if j > 0 {
                f.write_str("+")?;
            }
            write!(f, "{}x{}", b.mul, b.ir)?;
        }
        Ok(())
    }
}

/// Whether a convolution kernel built from spherical harmonics up to `sh_lmax`
/// (parity `(-1)^l`) may connect `input` to `output` (tensor-product selection
/// rule: triangle inequality and parity).
pub fn conv_path_allowed(input: Irrep, output: Irrep, sh_lmax: u32) -> bool {
    let lo = input.l.abs_diff(output.l);
    let hi = (input.l + output.l).min(sh_lmax);
    (lo..=hi).any(|l_sh| {
        let p_sh = if l_sh.is_multiple_of(2) { 1 } else { -1 };
        input.p * p_sh == output.p
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_lays_out() {
        let ir = Irreps::parse("8x0e+8x0o + 4x1e+4x1o+2x2e+2x2o").expect("parses");
        assert_eq!(ir.dim(), 60);
        assert_eq!(ir.num_irreps(), 28);
        assert_eq!(ir.num_scalars(), 8);
        assert_eq!(ir.blocks()[2].offset, 16);
        assert_eq!(ir.to_string(), "8x0e+8x0o+4x1e+4x1o+2x2e+2x2o");
        assert_eq!(Irreps::parse("1x1e+2x1o").expect("parses").dim(), 9);
        assert_eq!(Irreps::parse("0e").expect("parses").dim(), 1);
        assert!(Irreps::parse("3x1q").is_err());
        assert!(Irreps::parse("ax1e").is_err());
        assert!(Irreps::parse("3x").is_err());
    }

    #[test]
    fn selection_rule() {
        let (e0, o0, e1, o1, e2) = (
            Irrep::new(0, 1),
            Irrep::new(0, -1),
            Irrep::new(1, 1),
            Irrep::new(1, -1),
            Irrep::new(2, 1),
        );
        assert!(conv_path_allowed(e0, e0, 4));
        assert!(!conv_path_allowed(e0, o0, 4));
        assert!(conv_path_allowed(e0, o1, 4));
        assert!(!conv_path_allowed(e0, e1, 4));
        assert!(conv_path_allowed(o1, e0, 4));
        assert!(conv_path_allowed(e1, o1, 4));
        assert!(conv_path_allowed(e1, e1, 4));
        assert!(conv_path_allowed(e0, e2, 4));
        assert!(!conv_path_allowed(e0, e2, 1));
    }
}

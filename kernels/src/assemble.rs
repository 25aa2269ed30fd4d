//! Dense e3conv kernels from the compact encoding of format version 2
//! (`train/BUNDLE.md` §5.5), assembled once when a bundle is loaded so that
//! the engine's runtime is the same for both versions.
//!
//! Per instruction `n` = (`i_in`, `l_sh`, `i_out`, `path_weight`) with its
//! `mul_in × mul_out` slice of the radial weights starting at column `off_n`:
//!
//! ```text
//! ρ[t]  = path_weight · Σ_r W[r, off_n + u·mul_out + w] · E[r, t]
//! K[out_off + w·d_out + m_out, in_off + u·d_in + m_in, t] += ρ[t] · A_n[m_out, m_in, t]
//! ```
//!
//! accumulated in f64 (the basis is f64) and rounded once to f32. Block
//! pairs no instruction names stay exactly zero, which is what lets the conv
//! packing skip them.

use rayon::prelude::*;

use crate::irreps::Irreps;
use crate::manifest::TpInstruction;

/// The validated parts of one compact kernel (shapes checked by the loader).
#[derive(Debug)]
pub struct CompactParts<'a> {
    pub irreps_in: &'a Irreps,
    pub irreps_out: &'a Irreps,
    /// Kernel side; `taps = k³`.
    pub k: usize,
    pub instructions: &'a [TpInstruction],
    /// `[num_radial, weight_numel]`, row-major.
    pub radial_weights: &'a [f32],
    pub num_radial: usize,
    /// `[num_radial, taps]`.
    pub radial_basis: &'a [f64],
    /// Per instruction, `[d_out, d_in, taps]`.
    pub angular: Vec<&'a [f64]>,
}

/// The dense kernel `[C_out, C_in, k, k, k]`.
pub fn assemble_kernel(p: &CompactParts<'_>) -> Vec<f32> {
    let taps = p.k * p.k * p.k;
    let (ci, co) = (p.irreps_in.dim(), p.irreps_out.dim());
    let (bin, bout) = (p.irreps_in.blocks(), p.irreps_out.blocks());
    let numel = p.radial_weights.len() / p.num_radial.max(1);
    let mut offsets = Vec::with_capacity(p.instructions.len());
    let mut off = 0;
    for ins in p.instructions {
        offsets.push(off);
        off += bin[ins.i_in].mul * bout[ins.i_out].mul;
    }
    let mut kernel = vec![0.0f32; co * ci * taps];
    // One task per output irrep copy (d_out rows): disjoint rows, so the
    // tasks write without sharing, and no f64 copy of the whole kernel exists.
    let mut rows: Vec<(usize, usize, &mut [f32])> = Vec::new();
    let mut rest = kernel.as_mut_slice();
    for (jo, bo) in bout.iter().enumerate() {
        for w in 0..bo.mul {
            let (head, tail) = rest.split_at_mut(bo.ir.dim() * ci * taps);
            rows.push((jo, w, head));
            rest = tail;
        }
    }
    rows.into_par_iter().for_each(|(jo, w, out)| {
        let bo = bout[jo];
        let d_out = bo.ir.dim();
        let mut rho = vec![0.0f64; taps];
        let mut acc = Vec::new();
        for (ji, bi) in bin.iter().enumerate() {
            let d_in = bi.ir.dim();
            let mine: Vec<usize> = (0..p.instructions.len())
                .filter(|&n| p.instructions[n].i_in == ji && p.instructions[n].i_out == jo)
                .collect();
            if mine.is_empty() {
                continue;
            }
            for u in 0..bi.mul {
                acc.clear();
                acc.resize(d_out * d_in * taps, 0.0f64);
                for &n in &mine {
                    let col = offsets[n] + u * bo.mul + w;
                    let pw = p.instructions[n].path_weight;
                    rho.fill(0.0);
                    for r in 0..p.num_radial {
                        let c = pw * f64::from(p.radial_weights[r * numel + col]);
                        let e = &p.radial_basis[r * taps..(r + 1) * taps];
                        for (x, &b) in rho.iter_mut().zip(e) {
                            *x += c * b;
                        }
                    }
                    for (a, chunk) in p.angular[n]
                        .chunks_exact(taps)
                        .zip(acc.chunks_exact_mut(taps))
                    {
                        for ((x, &ang), &rt) in chunk.iter_mut().zip(a).zip(&rho) {
                            *x += rt * ang;
                        }
                    }
                }
                for m_out in 0..d_out {
                    for m_in in 0..d_in {
                        let src = &acc[(m_out * d_in + m_in) * taps..][..taps];
                        let dst =
                            &mut out[(m_out * ci + bi.offset + u * d_in + m_in) * taps..][..taps];
                        for (d, &s) in dst.iter_mut().zip(src) {
                            *d = s as f32;
                        }
                    }
                }
            }
        }
    });
    kernel
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A hand-computable case: 2x0e -> 1x0e+1x1o with one radial function.
    #[test]
    fn assembles_the_documented_formula() {
        let ir_in = Irreps::parse("2x0e").expect("irreps");
        let ir_out = Irreps::parse("1x0e+1x1o").expect("irreps");
        let k = 1;
        let instructions = [
            TpInstruction {
                i_in: 0,
                l_sh: 0,
                i_out: 0,
                path_weight: 0.5,
            },
            TpInstruction {
                i_in: 0,
                l_sh: 1,
                i_out: 1,
                path_weight: 2.0,
            },
        ];
        // columns: instr 0 (u=0,1 x w=0), instr 1 (u=0,1 x w=0)
        let radial_weights = [1.0f32, 3.0, 5.0, 7.0];
        let radial_basis = [0.25f64];
        let a0 = [1.0f64];
        let a1 = [0.1f64, 0.2, 0.3];
        let parts = CompactParts {
            irreps_in: &ir_in,
            irreps_out: &ir_out,
            k,
            instructions: &instructions,
            radial_weights: &radial_weights,
            num_radial: 1,
            radial_basis: &radial_basis,
            angular: vec![&a0, &a1],
        };
        let kern = assemble_kernel(&parts);
        // [C_out = 4, C_in = 2, 1]
        let want = [
            0.5 * 1.0 * 0.25,
            0.5 * 3.0 * 0.25,
            2.0 * 5.0 * 0.25 * 0.1,
            2.0 * 7.0 * 0.25 * 0.1,
            2.0 * 5.0 * 0.25 * 0.2,
            2.0 * 7.0 * 0.25 * 0.2,
            2.0 * 5.0 * 0.25 * 0.3,
            2.0 * 7.0 * 0.25 * 0.3,
        ];
        for (g, w) in kern.iter().zip(want) {
            assert!((f64::from(*g) - w).abs() < 1e-7, "{kern:?}");
        }
    }
}

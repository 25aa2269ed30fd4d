//! What the two Winograd paths share: the Toom-Cook transforms of F(2, r)
//! ([`Transforms`]: the points 0, 1, −1, ½, −2, ∞ for r = 5, 0, ±1, ∞ for
//! r = 3; this set was 4× more accurate than 0, ±1, ±2 or 0, ±1, ±½ in
//! tests), built in f64 at load time, and the transformed kernels of the
//! class-aligned row groups ([`transformed_groups`]), so the per-point
//! products run on the same register tiles as the strip path and the
//! blocks zeroed by the selection rules stay skipped. [`super::Winograd2d`]
//! and [`super::Winograd3d`] are described at their definitions.

// Index loops over small fixed matrices read closer to the maths here.
#![allow(clippy::needless_range_loop)]

use ndarray::ArrayViewMut2;

use super::ConvSpec;
use super::microkernel::{Isa, RowGroup, RowPlan, check_io, pad_into, par_planes};

/// Output tile side.
pub(crate) const M: usize = 2;

/// Inverts a small square matrix (Gauss-Jordan, partial pivoting).
fn invert(a: &[Vec<f64>]) -> Vec<Vec<f64>> {
    let n = a.len();
    let mut m: Vec<Vec<f64>> = a
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let mut row = r.clone();
            row.extend((0..n).map(|j| if i == j { 1.0 } else { 0.0 }));
            row
        })
        .collect();
    for c in 0..n {
        let p = (c..n)
            .max_by(|&x, &y| m[x][c].abs().total_cmp(&m[y][c].abs()))
            .unwrap_or(c);
        m.swap(c, p);
        let d = m[c][c];
        for v in &mut m[c] {
            *v /= d;
        }
        for r in 0..n {
            if r != c {
                let f = m[r][c];
                if f != 0.0 {
                    let pivot = m[c].clone();
                    for (v, pv) in m[r].iter_mut().zip(&pivot) {
                        *v -= f * pv;
                    }
                }
            }
        }
    }
    m.into_iter().map(|r| r[n..].to_vec()).collect()
}

/// The 1D transforms of F(2, r): `y = Aᵀ[(G g) ⊙ (Bᵀ d)]` computes the
/// correlation `y_i = Σ_k g_k d_{i+k}` of a length-α input segment.
#[derive(Debug, Clone)]
pub struct Transforms {
    pub alpha: usize,
    pub bt: Vec<Vec<f64>>,
    pub g: Vec<Vec<f64>>,
    pub at: Vec<Vec<f64>>,
}

impl Transforms {
    pub fn new(r: usize) -> Self {
        let alpha = M + r - 1;
        let finite: &[f64] = match alpha {
            4 => &[0.0, 1.0, -1.0],
            _ => &[0.0, 1.0, -1.0, 0.5, -2.0],
        };
        // Evaluation rows (last one is the point at infinity: the leading coefficient).
        let eval = |cols: usize| -> Vec<Vec<f64>> {
            let mut rows: Vec<Vec<f64>> = finite
                .iter()
                .map(|&x| (0..cols).map(|j| x.powi(j as i32)).collect())
                .collect();
            rows.push(
                (0..cols)
                    .map(|j| if j + 1 == cols { 1.0 } else { 0.0 })
                    .collect(),
            );
            rows
        };
        let v = eval(alpha);
        let c = invert(&v);
        let bt = (0..alpha)
            .map(|i| (0..alpha).map(|j| c[j][i]).collect())
            .collect();
        let g = eval(r);
        let em = eval(M);
        let at = (0..M)
            .map(|i| (0..alpha).map(|j| em[j][i]).collect())
            .collect();
        Self { alpha, bt, g, at }
    }
}

/// One row group with its transformed kernel: `[point][ci1 - ci0][per][mr]`,
/// `per` kernel entries per input channel and point (1 for the 3D
/// transform; the r z-taps for the 2D one).
#[derive(Debug, Clone)]
pub(crate) struct WGroup {
    pub rows: RowGroup,
    pub u: Vec<f32>,
}

/// The row groups of `plan` with every kernel slice `g` (`[r, r, r]`, f64,
/// its centre added in f64) transformed by `transform(g, block)` into
/// `block` (`[points][per]`), stored as f32.
pub(crate) fn transformed_groups(
    spec: &ConvSpec<'_>,
    plan: &RowPlan,
    points: usize,
    per: usize,
    mut transform: impl FnMut(&[f64], &mut [f64]),
) -> Vec<WGroup> {
    let ConvSpec {
        weight,
        centre,
        c_in,
        k: r,
        ..
    } = *spec;
    let taps = r * r * r;
    let ctap = spec.centre_tap();
    let mut g = vec![0.0f64; taps];
    let mut block = vec![0.0f64; points * per];
    plan.groups
        .iter()
        .map(|rows| {
            let (ci0, ci1, mr) = (rows.ci0, rows.ci1, rows.mr);
            let klen = (ci1 - ci0) * per;
            let mut u = vec![0.0f32; points * klen * mr];
            for (ri, &o) in rows.chans.iter().enumerate() {
                for pos in ci0..ci1 {
                    let i = plan.in_order[pos];
                    for (tp, gv) in g.iter_mut().enumerate() {
                        let mut v = f64::from(weight[(o * c_in + i) * taps + tp]);
                        if tp == ctap
                            && let Some(c) = centre
                        {
                            v += f64::from(c[o * c_in + i]);
                        }
                        *gv = v;
                    }
                    transform(&g, &mut block);
                    for xi in 0..points {
                        for e in 0..per {
                            let k = (pos - ci0) * per + e;
                            u[(xi * klen + k) * mr + ri] = block[xi * per + e] as f32;
                        }
                    }
                }
            }
            WGroup {
                rows: rows.clone(),
                u,
            }
        })
        .collect()
}

/// What both Winograd convolutions hold besides their transform matrices.
#[derive(Debug, Clone)]
pub(crate) struct WinogradCore {
    pub c_in: usize,
    pub c_out: usize,
    pub r: usize,
    pub alpha: usize,
    pub in_order: Vec<usize>,
    pub groups: Vec<WGroup>,
    pub tile_rows: usize,
    pub bias: Vec<f32>,
    pub isa: Isa,
}

/// Scratch memory of a Winograd convolution: the padded input and one
/// `T` per worker thread.
#[derive(Debug, Clone)]
pub(crate) struct WinogradScratch<T> {
    xpad: Vec<f32>,
    threads: Vec<T>,
}

impl<T> Default for WinogradScratch<T> {
    fn default() -> Self {
        Self {
            xpad: Vec::new(),
            threads: Vec::new(),
        }
    }
}

impl WinogradCore {
    pub fn new(spec: &ConvSpec<'_>, plan: &RowPlan, alpha: usize, groups: Vec<WGroup>) -> Self {
        Self {
            c_in: spec.c_in,
            c_out: spec.c_out,
            r: spec.k,
            alpha,
            in_order: plan.in_order.clone(),
            groups,
            tile_rows: plan.tile_rows,
            bias: spec.bias_or_zero(),
            isa: Isa::detect(),
        }
    }

    /// Checks the sizes, pads `parts` (the channel concatenation of the
    /// input) into the scratch, and runs `f(t0, t1, xpad, part, thread)` on
    /// every thread, each owning the x tile planes `t0..t1` and their
    /// columns `part` of `out`.
    pub fn run<T: Default + Send>(
        &self,
        parts: &[&[f32]],
        dims: [usize; 3],
        out: &mut [f32],
        scratch: &mut WinogradScratch<T>,
        f: impl Fn(usize, usize, &[f32], ArrayViewMut2<'_, f32>, &mut T) + Sync + Send,
    ) {
        let n: usize = dims.iter().product();
        check_io(parts, out, n, self.c_in, self.c_out);
        pad_into(parts, dims, self.r / 2, &mut scratch.xpad);
        let xpad = &scratch.xpad[..];
        par_planes(
            out,
            self.c_out,
            dims[0] / M,
            M * dims[1] * dims[2],
            &mut scratch.threads,
            |t0, t1, part, ts| f(t0, t1, xpad, part, ts),
        );
    }
}

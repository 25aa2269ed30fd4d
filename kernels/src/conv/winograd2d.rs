//! Winograd F(2×2, r×r) in the (x, y) plane, direct along z: the default
//! for the E3CNN's 5-tap convs on planes of 16² and up (see
//! [`Winograd2d`]). Transforms and row groups are shared with the 3D path
//! ([`super::winograd`]); the 1D convolutions along z run on the strip
//! path's register tiles ([`super::microkernel`]).

// Index loops over small fixed matrices read closer to the maths here.
#![allow(clippy::needless_range_loop)]

use ndarray::ArrayViewMut2;

use super::ConvSpec;
use super::microkernel::{Isa, NR, RowPlan, isa_dispatch, tile_direct, with_mr};
use super::winograd::{M, Transforms, WinogradCore, WinogradScratch, transformed_groups};

/// Winograd F(2×2, r×r) in the (x, y) plane, direct along z: each 2×2
/// column of outputs comes from α² = (r+1)² transformed input rows, and each
/// transformed point is a 1D convolution along z (r taps) run by the direct
/// register tile. For r = 5: 36·5/4 = 45 multiply-adds per output voxel and
/// channel pair instead of 125, with the working set of one tile row (α²
/// rows of Z + r − 1 per channel, batched to ~1 MiB) in L2. Needs even X, Y.
#[derive(Debug, Clone)]
pub struct Winograd2d {
    core: WinogradCore,
    bt: Vec<Vec<f32>>,
    at: Vec<Vec<f32>>,
}

#[derive(Debug, Default, Clone)]
struct W2Scratch {
    v: Vec<f32>,
    m: Vec<f32>,
    t: Vec<f32>,
    s: Vec<f32>,
    koff: Vec<usize>,
    strips: Vec<usize>,
}

/// Scratch memory for [`Winograd2d`], owned by a network.
#[derive(Debug, Default, Clone)]
pub struct Winograd2dScratch(WinogradScratch<W2Scratch>);

/// `dst += w · src` over equal-length slices.
#[inline(always)]
fn axpy(dst: &mut [f32], w: f32, src: &[f32]) {
    for (d, &s) in dst.iter_mut().zip(src) {
        *d += w * s;
    }
}

impl Winograd2d {
    /// The spec's convolution (`k` = r, 3 or 5) with the (x, y) kernel of
    /// every z tap transformed.
    pub fn new(spec: &ConvSpec<'_>) -> Self {
        Self::from_plan(spec, &RowPlan::new(spec))
    }

    /// Along an already made [`RowPlan`] of the spec.
    pub(crate) fn from_plan(spec: &ConvSpec<'_>, plan: &RowPlan) -> Self {
        let r = spec.k;
        assert!(
            r == 3 || r == 5,
            "Winograd F(2, r) needs r = 3 or 5, is {r}"
        );
        let t = Transforms::new(r);
        let alpha = t.alpha;
        let groups = transformed_groups(spec, plan, alpha * alpha, r, |g, u| {
            for e in 0..r {
                // The (x, y) kernel of z tap e, transformed: G g Gᵀ.
                for xa in 0..alpha {
                    for xb in 0..alpha {
                        let mut s = 0.0f64;
                        for a in 0..r {
                            for b in 0..r {
                                s += t.g[xa][a] * t.g[xb][b] * g[(a * r + b) * r + e];
                            }
                        }
                        u[(xa * alpha + xb) * r + e] = s;
                    }
                }
            }
        });
        let f = |m: &Vec<Vec<f64>>| {
            m.iter()
                .map(|r| r.iter().map(|&v| v as f32).collect())
                .collect()
        };
        Self {
            core: WinogradCore::new(spec, plan, alpha, groups),
            bt: f(&t.bt),
            at: f(&t.at),
        }
    }

    pub fn with_isa(mut self, isa: Isa) -> Self {
        self.core.isa = isa;
        self
    }

    /// Even X and Y (any Z).
    pub fn supports(dims: [usize; 3]) -> bool {
        dims[0] > 0
            && dims[1] > 0
            && dims[2] > 0
            && dims[0].is_multiple_of(2)
            && dims[1].is_multiple_of(2)
    }

    pub fn forward(
        &self,
        x: &[f32],
        dims: [usize; 3],
        out: &mut [f32],
        scratch: &mut Winograd2dScratch,
    ) {
        self.forward_parts(&[x], dims, out, scratch);
    }

    /// [`Self::forward`] on the channel concatenation of `parts`.
    pub fn forward_parts(
        &self,
        parts: &[&[f32]],
        dims: [usize; 3],
        out: &mut [f32],
        scratch: &mut Winograd2dScratch,
    ) {
        assert!(
            Self::supports(dims),
            "winograd-2d needs even X, Y and Z a multiple of {NR}"
        );
        // Each thread owns a contiguous range of x tile planes.
        self.core.run(
            parts,
            dims,
            out,
            &mut scratch.0,
            |t0, t1, xpad, part, ws| run_part(self, t0, t1, dims, xpad, part, ws),
        );
    }
}

isa_dispatch!(
    fn run_part(
        cv: &Winograd2d,
        t0: usize,
        t1: usize,
        dims: [usize; 3],
        xpad: &[f32],
        part: ArrayViewMut2<'_, f32>,
        ws: &mut W2Scratch,
    ) isa cv.core.isa => run2d_body
);

#[inline(always)]
fn run2d_body<const ISA: u8>(
    cv: &Winograd2d,
    t0: usize,
    t1: usize,
    dims: [usize; 3],
    xpad: &[f32],
    mut part: ArrayViewMut2<'_, f32>,
    ws: &mut W2Scratch,
) {
    let (alpha, r) = (cv.core.alpha, cv.core.r);
    let a2 = alpha * alpha;
    let p = r / 2;
    let pd = dims.map(|d| d + 2 * p);
    let vp = pd[0] * pd[1] * pd[2];
    let (zn, zp) = (dims[2], pd[2]);
    let cin = cv.core.c_in;
    let rows = cv.core.tile_rows;
    let ny = dims[1] / M;
    // Batches of nb tile rows of one x tile plane at a time, laid end to end
    // zp apart in V ([ξ][k][q]) and M ([ξ][row][q]); nb keeps V near 1 MiB
    // (L2). Strips of NR columns follow the rows when Z is a multiple of NR
    // (no waste), else run over the whole batch, padding included.
    let nb_max = ((1usize << 20) / (a2 * cin * zp * 4)).max(1);
    let nb = ny.div_ceil(ny.div_ceil(nb_max));
    let row_strips = zn.is_multiple_of(NR);
    let len = (nb * zp).div_ceil(NR) * NR;
    let vstride = len + 2 * NR;
    if ws.v.len() < a2 * cin * vstride {
        ws.v.resize(a2 * cin * vstride, 0.0);
    }
    if ws.m.len() < a2 * rows * len {
        ws.m.resize(a2 * rows * len, 0.0);
    }
    if ws.t.len() < alpha * alpha * zp {
        ws.t.resize(alpha * alpha * zp, 0.0);
    }
    if ws.s.len() < alpha * M * zn {
        ws.s.resize(alpha * M * zn, 0.0);
    }
    ws.koff.clear();
    for pos in 0..cin {
        for e in 0..r {
            ws.koff.push(pos * vstride + e);
        }
    }
    let W2Scratch {
        v: vbuf,
        m: mbuf,
        t: tbuf,
        s: sbuf,
        koff,
        strips,
    } = ws;
    for (txi, ty0) in (t0..t1).flat_map(|t| (0..ny).step_by(nb).map(move |y| (t, y))) {
        let nbb = nb.min(ny - ty0);
        let span = nbb * zp;
        strips.clear();
        if row_strips {
            strips.extend((0..nbb).flat_map(|ty| (0..zn).step_by(NR).map(move |z0| ty * zp + z0)));
        } else {
            strips.extend((0..span.div_ceil(NR) * NR).step_by(NR));
        }
        // 1. Input transform of the α×α input rows of every channel and tile row.
        for (k, &ch) in cv.core.in_order.iter().enumerate() {
            let src = &xpad[ch * vp..(ch + 1) * vp];
            for xi in 0..a2 {
                let base = (xi * cin + k) * vstride;
                vbuf[base + span..base + vstride].fill(0.0);
            }
            for tyi in 0..nbb {
                let row = |a: usize, b: usize| {
                    let o = ((M * txi + a) * pd[1] + (M * (ty0 + tyi) + b)) * zp;
                    &src[o..o + zp]
                };
                tbuf[..alpha * alpha * zp].fill(0.0);
                for a in 0..alpha {
                    for xb in 0..alpha {
                        let dst = &mut tbuf[(a * alpha + xb) * zp..(a * alpha + xb + 1) * zp];
                        for b in 0..alpha {
                            let w = cv.bt[xb][b];
                            if w != 0.0 {
                                axpy(dst, w, row(a, b));
                            }
                        }
                    }
                }
                for xa in 0..alpha {
                    for xb in 0..alpha {
                        let xi = xa * alpha + xb;
                        let o = (xi * cin + k) * vstride + tyi * zp;
                        let dst = &mut vbuf[o..o + zp];
                        dst.fill(0.0);
                        for a in 0..alpha {
                            let w = cv.bt[xa][a];
                            if w != 0.0 {
                                axpy(
                                    dst,
                                    w,
                                    &tbuf[(a * alpha + xb) * zp..(a * alpha + xb + 1) * zp],
                                );
                            }
                        }
                    }
                }
            }
        }
        // 2. Per point: a 1D convolution along q by the register tiles.
        for xi in 0..a2 {
            let src = &vbuf[xi * cin * vstride..(xi + 1) * cin * vstride];
            for grp in &cv.core.groups {
                let klen = (grp.rows.ci1 - grp.rows.ci0) * r;
                let a = &grp.u[xi * klen * grp.rows.mr..(xi + 1) * klen * grp.rows.mr];
                let ko = &koff[grp.rows.ci0 * r..grp.rows.ci1 * r];
                for &q0 in strips.iter() {
                    let mut tile = [[0.0f32; NR]; 12];
                    if klen > 0 {
                        with_mr!(grp.rows.mr, MR => {
                            let mut acc = [[0.0f32; NR]; MR];
                            tile_direct::<ISA, MR>(a, src, ko, q0, &mut acc);
                            tile[..MR].copy_from_slice(&acc);
                        });
                    }
                    for (rr, t) in tile.iter().enumerate().take(grp.rows.mr) {
                        let o = (xi * rows + grp.rows.row0 + rr) * len + q0;
                        mbuf[o..o + NR].copy_from_slice(t);
                    }
                }
            }
        }
        // 3. Output transform: α×α points → 2×2 rows of outputs per tile row.
        for grp in &cv.core.groups {
            for (ri, &o) in grp.rows.chans.iter().enumerate() {
                let rowi = grp.rows.row0 + ri;
                let bias = cv.core.bias[o];
                let mut orow = part.row_mut(o);
                let Some(orow) = orow.as_slice_mut() else {
                    continue;
                };
                for tyi in 0..nbb {
                    let mq = tyi * zp;
                    sbuf[..alpha * M * zn].fill(0.0);
                    for xa in 0..alpha {
                        for j in 0..M {
                            let dst = &mut sbuf[(xa * M + j) * zn..(xa * M + j + 1) * zn];
                            for xb in 0..alpha {
                                let w = cv.at[j][xb];
                                if w != 0.0 {
                                    let xi = xa * alpha + xb;
                                    let m0 = (xi * rows + rowi) * len + mq;
                                    axpy(dst, w, &mbuf[m0..m0 + zn]);
                                }
                            }
                        }
                    }
                    for i in 0..M {
                        for j in 0..M {
                            let pos = ((M * (txi - t0) + i) * dims[1] + M * (ty0 + tyi) + j) * zn;
                            let dst = &mut orow[pos..pos + zn];
                            dst.fill(bias);
                            for xa in 0..alpha {
                                let w = cv.at[i][xa];
                                if w != 0.0 {
                                    axpy(dst, w, &sbuf[(xa * M + j) * zn..(xa * M + j + 1) * zn]);
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

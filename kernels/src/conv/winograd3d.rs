//! The full 3D Winograd F(2×2×2, r×r×r) (r = 3 or 5; opt-in, memory-bound
//! on 2 cores): each 2×2×2 output tile is computed from an α³ input tile
//! (α = r + 1) with α³ per-point channel products instead of 8·r³ taps (27
//! vs 125 multiply-adds per output voxel and channel pair for r = 5). The
//! per-point products are small GEMMs on the register tiles of
//! [`super::microkernel`]; transforms and row groups are shared with the
//! 2D path ([`super::winograd`]).

// Index loops over small fixed matrices read closer to the maths here.
#![allow(clippy::needless_range_loop)]

use ndarray::ArrayViewMut2;

use super::ConvSpec;
use super::microkernel::{Isa, NR, RowPlan, fma_lanes, isa_dispatch, tile_packed, with_mr};
use super::winograd::{M, Transforms, WinogradCore, WinogradScratch, transformed_groups};

/// Largest α supported (r = 5).
const AMAX: usize = 6;
/// Tiles per lane vector of the transforms.
const L: usize = 16;
/// Strips (of `NR` tiles) per chunk.
const CHUNK_STRIPS: usize = 4;

/// A convolution prepared for the 3D Winograd algorithm.
#[derive(Debug, Clone)]
pub struct Winograd3d {
    core: WinogradCore,
    bt: [[f32; AMAX]; AMAX],
    at: [[f32; AMAX]; M],
}

/// Per-thread scratch.
#[derive(Debug, Default, Clone)]
struct WScratch {
    v: Vec<f32>,
    m: Vec<f32>,
    segs: Vec<Segment>,
}

/// Scratch memory for [`Winograd3d`], owned by a network.
#[derive(Debug, Default, Clone)]
pub struct Winograd3dScratch(WinogradScratch<WScratch>);

impl Winograd3d {
    /// The spec's convolution (`k` = r, 3 or 5) with its kernel transformed.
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
        let a3 = alpha * alpha * alpha;
        let mut tmp1 = vec![0.0f64; alpha * r * r];
        let mut tmp2 = vec![0.0f64; alpha * alpha * r];
        let groups = transformed_groups(spec, plan, a3, 1, |gk, uo| {
            // U = G g Gᵀ along each axis.
            for a in 0..alpha {
                for j in 0..r * r {
                    tmp1[a * r * r + j] = (0..r).map(|x| t.g[a][x] * gk[x * r * r + j]).sum();
                }
            }
            for a in 0..alpha {
                for b in 0..alpha {
                    for z in 0..r {
                        tmp2[(a * alpha + b) * r + z] = (0..r)
                            .map(|y| t.g[b][y] * tmp1[a * r * r + y * r + z])
                            .sum();
                    }
                }
            }
            for ab in 0..alpha * alpha {
                for c in 0..alpha {
                    uo[ab * alpha + c] = (0..r).map(|z| t.g[c][z] * tmp2[ab * r + z]).sum();
                }
            }
        });
        let mut bt = [[0.0f32; AMAX]; AMAX];
        for (i, row) in t.bt.iter().enumerate() {
            for (j, &v) in row.iter().enumerate() {
                bt[i][j] = v as f32;
            }
        }
        let mut at = [[0.0f32; AMAX]; M];
        for (i, row) in t.at.iter().enumerate() {
            for (j, &v) in row.iter().enumerate() {
                at[i][j] = v as f32;
            }
        }
        Self {
            core: WinogradCore::new(spec, plan, alpha, groups),
            bt,
            at,
        }
    }

    pub fn with_isa(mut self, isa: Isa) -> Self {
        self.core.isa = isa;
        self
    }

    /// Whether `dims` can run (even sides).
    pub fn supports(dims: [usize; 3]) -> bool {
        dims.iter().all(|d| d.is_multiple_of(2) && *d > 0)
    }

    pub fn forward(
        &self,
        x: &[f32],
        dims: [usize; 3],
        out: &mut [f32],
        scratch: &mut Winograd3dScratch,
    ) {
        self.forward_parts(&[x], dims, out, scratch);
    }

    /// [`Self::forward`] on the channel concatenation of `parts`.
    pub fn forward_parts(
        &self,
        parts: &[&[f32]],
        dims: [usize; 3],
        out: &mut [f32],
        scratch: &mut Winograd3dScratch,
    ) {
        assert!(Self::supports(dims), "winograd needs even sizes");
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
        cv: &Winograd3d,
        t0: usize,
        t1: usize,
        dims: [usize; 3],
        xpad: &[f32],
        part: ArrayViewMut2<'_, f32>,
        ws: &mut WScratch,
    ) isa cv.core.isa => run_body
);

/// `out[r][j] = Σ_k a[k][r] · b[k][j]` over a strip (fresh accumulators).
#[inline(always)]
fn gemm_strip<const ISA: u8, const MR: usize>(a: &[f32], b: &[f32], out: &mut [f32]) {
    let mut c = [[0.0f32; NR]; MR];
    tile_packed::<ISA, MR>(a, b, &mut c);
    for (row, o) in c.iter().zip(out.chunks_exact_mut(NR)) {
        if let Ok(o) = <&mut [f32; NR]>::try_from(o) {
            *o = *row;
        }
    }
}

/// A run of up to `L` consecutive tiles along z inside one (tx, ty) tile row.
#[derive(Debug, Clone, Copy)]
struct Segment {
    /// Index of the first tile within the chunk.
    at: usize,
    tx: usize,
    ty: usize,
    tz: usize,
    len: usize,
}

#[inline(always)]
fn run_body<const ISA: u8>(
    cv: &Winograd3d,
    t0: usize,
    t1: usize,
    dims: [usize; 3],
    xpad: &[f32],
    part: ArrayViewMut2<'_, f32>,
    ws: &mut WScratch,
) {
    if cv.core.alpha == 4 {
        run_alpha::<ISA, 4, 64>(cv, t0, t1, dims, xpad, part, ws);
    } else {
        run_alpha::<ISA, 6, 216>(cv, t0, t1, dims, xpad, part, ws);
    }
}

/// Copies lane vector `v` (`nl` lanes) to tiles `at..at+nl` of the strip-blocked
/// buffer `buf[strip][row][NR]` at `row`.
#[inline(always)]
fn store_lanes(buf: &mut [f32], rows: usize, row: usize, at: usize, nl: usize, v: &[f32; L]) {
    let (s, l) = (at / NR, at % NR);
    if l + nl <= NR {
        let base = (s * rows + row) * NR + l;
        buf[base..base + nl].copy_from_slice(&v[..nl]);
    } else {
        for (j, &x) in v.iter().enumerate().take(nl) {
            let t = at + j;
            buf[((t / NR) * rows + row) * NR + t % NR] = x;
        }
    }
}

#[inline(always)]
fn run_alpha<const ISA: u8, const A: usize, const A3: usize>(
    cv: &Winograd3d,
    t0: usize,
    t1: usize,
    dims: [usize; 3],
    xpad: &[f32],
    mut part: ArrayViewMut2<'_, f32>,
    ws: &mut WScratch,
) {
    let mut bt = [[0.0f32; A]; A];
    for i in 0..A {
        for j in 0..A {
            bt[i][j] = cv.bt[i][j];
        }
    }
    let mut at = [[0.0f32; A]; M];
    for i in 0..M {
        for j in 0..A {
            at[i][j] = cv.at[i][j];
        }
    }
    let p = cv.core.r / 2;
    let pd = dims.map(|d| d + 2 * p);
    let vp = pd[0] * pd[1] * pd[2];
    let td = dims.map(|d| d / M);
    let chunk = CHUNK_STRIPS * NR;
    let cin = cv.core.c_in;
    let rows = cv.core.tile_rows;
    // V: [ξ][strip][k][NR]; M: [ξ][strip][row][NR] (strip-blocked per point).
    let vstride = CHUNK_STRIPS * cin * NR;
    let mstride = CHUNK_STRIPS * rows * NR;
    if ws.v.len() < A3 * vstride {
        ws.v.resize(A3 * vstride, 0.0);
    }
    if ws.m.len() < A3 * mstride {
        ws.m.resize(A3 * mstride, 0.0);
    }
    let WScratch {
        v: vbuf,
        m: mbuf,
        segs,
    } = ws;
    let total = (t1 - t0) * td[1] * td[2];
    let yz_tiles = td[1] * td[2];
    let mut d = [[0.0f32; L]; A3];
    let mut tv = [[0.0f32; L]; A];
    let mut start = 0;
    while start < total {
        let nt = chunk.min(total - start);
        let ns = nt.div_ceil(NR);
        segs.clear();
        let mut i = 0;
        while i < nt {
            let g = start + i;
            let (tx, ty, tz) = (t0 + g / yz_tiles, (g / td[2]) % td[1], g % td[2]);
            let len = (td[2] - tz).min(nt - i).min(L);
            segs.push(Segment {
                at: i,
                tx,
                ty,
                tz,
                len,
            });
            i += len;
        }
        if !nt.is_multiple_of(NR) {
            // Lanes past the last tile must read as zeros in the GEMM.
            for xi in 0..A3 {
                for k in 0..cin {
                    let base = xi * vstride + ((ns - 1) * cin + k) * NR;
                    vbuf[base + nt % NR..base + NR].fill(0.0);
                }
            }
        }
        // 1. Input transform.
        for (k, &ch) in cv.core.in_order.iter().enumerate() {
            let src = &xpad[ch * vp..(ch + 1) * vp + 2 * NR];
            for sg in segs.iter() {
                let bz = M * sg.tz;
                for a in 0..A {
                    for b in 0..A {
                        let row = ((M * sg.tx + a) * pd[1] + (M * sg.ty + b)) * pd[2] + bz;
                        // Even and odd samples of the row: lane j, offset e reads row[2j + e].
                        let mut even = [0.0f32; L + 3];
                        let mut odd = [0.0f32; L + 3];
                        let seg = &src[row..row + 2 * (L + 3)];
                        for j in 0..L + 3 {
                            even[j] = seg[2 * j];
                            odd[j] = seg[2 * j + 1];
                        }
                        for e in 0..A {
                            let from = if e.is_multiple_of(2) { &even } else { &odd };
                            if let Ok(v) = <&[f32; L]>::try_from(&from[e / 2..e / 2 + L]) {
                                d[(a * A + b) * A + e] = *v;
                            }
                        }
                    }
                }
                // (Bᵀ ⊗ Bᵀ ⊗ Bᵀ) along e, then b, then a.
                for stride in [1, A, A * A] {
                    for base in 0..A3 {
                        if (base / stride) % A != 0 {
                            continue;
                        }
                        for xi in 0..A {
                            let mut acc = [0.0f32; L];
                            for e in 0..A {
                                fma_lanes::<ISA, L>(&mut acc, bt[xi][e], &d[base + e * stride]);
                            }
                            tv[xi] = acc;
                        }
                        for xi in 0..A {
                            d[base + xi * stride] = tv[xi];
                        }
                    }
                }
                for (xi, dv) in d.iter().enumerate() {
                    store_lanes(
                        &mut vbuf[xi * vstride..(xi + 1) * vstride],
                        cin,
                        k,
                        sg.at,
                        sg.len,
                        dv,
                    );
                }
            }
        }
        // 2. One GEMM per point.
        for xi in 0..A3 {
            let vb = &vbuf[xi * vstride..(xi + 1) * vstride];
            let mb = &mut mbuf[xi * mstride..(xi + 1) * mstride];
            for grp in &cv.core.groups {
                let len = grp.rows.ci1 - grp.rows.ci0;
                let a = &grp.u[xi * len * grp.rows.mr..(xi + 1) * len * grp.rows.mr];
                for s in 0..ns {
                    let o = &mut mb[(s * rows + grp.rows.row0) * NR
                        ..(s * rows + grp.rows.row0 + grp.rows.mr) * NR];
                    if len == 0 {
                        o.fill(0.0);
                        continue;
                    }
                    let b = &vb[(s * cin + grp.rows.ci0) * NR..(s * cin + grp.rows.ci1) * NR];
                    with_mr!(grp.rows.mr, MR => gemm_strip::<ISA, MR>(a, b, o));
                }
            }
        }
        // 3. Output transform and scatter, one lane vector (a segment) at a time.
        for grp in &cv.core.groups {
            for (ri, &o) in grp.rows.chans.iter().enumerate() {
                let row = grp.rows.row0 + ri;
                let bias = cv.core.bias[o];
                let mut orow = part.row_mut(o);
                let Some(orow) = orow.as_slice_mut() else {
                    continue;
                };
                for sg in segs.iter() {
                    for (xi, dv) in d.iter_mut().enumerate() {
                        let mb = &mbuf[xi * mstride..(xi + 1) * mstride];
                        let (s, l) = (sg.at / NR, sg.at % NR);
                        if l + L <= NR {
                            let base = (s * rows + row) * NR + l;
                            if let Ok(v) = <&[f32; L]>::try_from(&mb[base..base + L]) {
                                *dv = *v;
                            }
                        } else {
                            for j in 0..sg.len {
                                let t = sg.at + j;
                                dv[j] = mb[((t / NR) * rows + row) * NR + t % NR];
                            }
                        }
                    }
                    // Along c (z), b (y), a (x): α³ → α²·2 → α·4 → 8.
                    let mut s1 = [[0.0f32; L]; 72];
                    for ab in 0..A * A {
                        for kk in 0..M {
                            let mut acc = [0.0f32; L];
                            for c in 0..A {
                                fma_lanes::<ISA, L>(&mut acc, at[kk][c], &d[ab * A + c]);
                            }
                            s1[ab * M + kk] = acc;
                        }
                    }
                    let mut s2 = [[0.0f32; L]; 24];
                    for a in 0..A {
                        for j in 0..M {
                            for kk in 0..M {
                                let mut acc = [0.0f32; L];
                                for b in 0..A {
                                    fma_lanes::<ISA, L>(
                                        &mut acc,
                                        at[j][b],
                                        &s1[(a * A + b) * M + kk],
                                    );
                                }
                                s2[(a * M + j) * M + kk] = acc;
                            }
                        }
                    }
                    let base_x = M * (sg.tx - t0);
                    for i in 0..M {
                        for j in 0..M {
                            let mut y = [[0.0f32; L]; M];
                            for (kk, yk) in y.iter_mut().enumerate() {
                                for a in 0..A {
                                    fma_lanes::<ISA, L>(yk, at[i][a], &s2[(a * M + j) * M + kk]);
                                }
                            }
                            let pos =
                                ((base_x + i) * dims[1] + M * sg.ty + j) * dims[2] + M * sg.tz;
                            let out = &mut orow[pos..pos + M * sg.len];
                            for (q, ov) in out.iter_mut().enumerate() {
                                *ov = y[q % M][q / M] + bias;
                            }
                        }
                    }
                }
            }
        }
        start += nt;
    }
}

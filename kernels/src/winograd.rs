//! Winograd convolutions. [`Winograd2d`] (the default for the E3CNN's 5-tap
//! convs on large planes) is described at its definition; [`WinogradConv`]
//! is the full 3D F(2×2×2, r×r×r) (r = 3 or 5, opt-in): each 2×2×2 output
//! tile is computed from an α³ input tile (α = r + 1) with α³ per-point
//! channel products instead of 8·r³ taps (27 vs 125 multiply-adds per output
//! voxel and channel pair for r = 5). The transforms come from Toom-Cook
//! interpolation at the points 0, 1, −1, ½, −2, ∞ (0, ±1, ∞ for r = 3; this
//! set was 4× more accurate than 0, ±1, ±2 or 0, ±1, ±½ in tests), built in
//! f64 at load time. The per-point products are small GEMMs run by the same
//! register tiles as the direct convolution, over the same class-aligned row
//! groups, so blocks zeroed by the selection rules stay skipped.

// Index loops over small fixed matrices read closer to the maths here.
#![allow(clippy::needless_range_loop)]

use ndarray::{ArrayViewMut2, Axis};
use rayon::prelude::*;

use crate::conv::{Isa, NR};

/// Output tile side.
const M: usize = 2;
/// Largest α supported (r = 5).
const AMAX: usize = 6;
/// Tiles per lane vector of the transforms.
const L: usize = 16;
/// Strips (of `NR` tiles) per chunk.
const CHUNK_STRIPS: usize = 4;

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

#[derive(Debug, Clone)]
struct WGroup {
    ci0: usize,
    ci1: usize,
    mr: usize,
    row0: usize,
    chans: Vec<usize>,
    /// `[α³][ci1 - ci0][mr]`: the transformed kernel of every point.
    u: Vec<f32>,
}

/// A convolution prepared for the Winograd algorithm.
#[derive(Debug, Clone)]
pub struct WinogradConv {
    c_in: usize,
    c_out: usize,
    r: usize,
    alpha: usize,
    in_order: Vec<usize>,
    groups: Vec<WGroup>,
    tile_rows: usize,
    bt: [[f32; AMAX]; AMAX],
    at: [[f32; AMAX]; M],
    bias: Vec<f32>,
    isa: Isa,
}

/// Per-thread scratch.
#[derive(Debug, Default, Clone)]
struct WScratch {
    v: Vec<f32>,
    m: Vec<f32>,
    segs: Vec<Segment>,
}

/// Scratch memory for Winograd convolutions, owned by a network.
#[derive(Debug, Default, Clone)]
pub struct WinogradScratch {
    xpad: Vec<f32>,
    threads: Vec<WScratch>,
}

/// The row groups of a conv, as laid out by [`crate::conv`]: `(ci0, ci1, mr, row0, chans)`.
pub type GroupPlan = Vec<(usize, usize, usize, usize, Vec<usize>)>;

impl WinogradConv {
    /// `weight` `[c_out, c_in, r, r, r]` with `centre` added to the centre tap;
    /// `in_order` and `groups` as planned by the direct convolution.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        weight: &[f32],
        centre: Option<&[f32]>,
        bias: Option<&[f32]>,
        c_out: usize,
        c_in: usize,
        r: usize,
        in_order: Vec<usize>,
        plan: &GroupPlan,
    ) -> Self {
        let t = Transforms::new(r);
        let alpha = t.alpha;
        let a3 = alpha * alpha * alpha;
        let taps = r * r * r;
        let ctap = (r / 2) * r * r + (r / 2) * r + r / 2;
        let mut groups = Vec::with_capacity(plan.len());
        let mut tile_rows = 0;
        let mut gk = vec![0.0f64; taps];
        let mut tmp1 = vec![0.0f64; alpha * r * r];
        let mut tmp2 = vec![0.0f64; alpha * alpha * r];
        let mut uo = vec![0.0f64; a3];
        for (ci0, ci1, mr, row0, chans) in plan {
            let len = ci1 - ci0;
            let mut u = vec![0.0f32; a3 * len * mr];
            for (ri, &o) in chans.iter().enumerate() {
                for pos in *ci0..*ci1 {
                    let i = in_order[pos];
                    for (tp, gv) in gk.iter_mut().enumerate() {
                        let mut v = f64::from(weight[(o * c_in + i) * taps + tp]);
                        if tp == ctap
                            && let Some(c) = centre
                        {
                            v += f64::from(c[o * c_in + i]);
                        }
                        *gv = v;
                    }
                    // U = G g Gᵀ along each axis.
                    for a in 0..alpha {
                        for j in 0..r * r {
                            tmp1[a * r * r + j] =
                                (0..r).map(|x| t.g[a][x] * gk[x * r * r + j]).sum();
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
                    for (xi, &v) in uo.iter().enumerate() {
                        u[(xi * len + (pos - ci0)) * mr + ri] = v as f32;
                    }
                }
            }
            groups.push(WGroup {
                ci0: *ci0,
                ci1: *ci1,
                mr: *mr,
                row0: *row0,
                chans: chans.clone(),
                u,
            });
            tile_rows = tile_rows.max(row0 + mr);
        }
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
            c_in,
            c_out,
            r,
            alpha,
            in_order,
            groups,
            tile_rows,
            bt,
            at,
            bias: bias.map_or_else(|| vec![0.0; c_out], <[f32]>::to_vec),
            isa: Isa::detect(),
        }
    }

    pub fn with_isa(mut self, isa: Isa) -> Self {
        self.isa = isa;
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
        scratch: &mut WinogradScratch,
    ) {
        self.forward_parts(&[x], dims, out, scratch);
    }

    /// [`Self::forward`] on the channel concatenation of `parts`.
    pub fn forward_parts(
        &self,
        parts: &[&[f32]],
        dims: [usize; 3],
        out: &mut [f32],
        scratch: &mut WinogradScratch,
    ) {
        let n: usize = dims.iter().product();
        crate::conv::check_io(parts, out, n, self.c_in, self.c_out);
        assert!(Self::supports(dims), "winograd needs even sizes");
        let p = self.r / 2;
        crate::conv::pad_into(parts, dims, p, &mut scratch.xpad);
        let td = dims.map(|d| d / M);
        let n_threads = rayon::current_num_threads().clamp(1, td[0]);
        if scratch.threads.len() < n_threads {
            scratch.threads.resize_with(n_threads, WScratch::default);
        }
        let plane = dims[1] * dims[2];
        let mut parts = Vec::with_capacity(n_threads);
        let mut view =
            ArrayViewMut2::from_shape((self.c_out, n), out).expect("output shape checked above");
        let mut t0 = 0;
        for t in 0..n_threads {
            let t1 = td[0] * (t + 1) / n_threads;
            let (head, tail) = view.split_at(Axis(1), (t1 - t0) * M * plane);
            parts.push((t0, t1, head));
            view = tail;
            t0 = t1;
        }
        let xpad = &scratch.xpad[..];
        parts
            .into_par_iter()
            .zip(scratch.threads.par_iter_mut())
            .for_each(|((t0, t1, part), ws)| self.run_part(t0, t1, dims, xpad, part, ws));
    }

    #[allow(unsafe_code)]
    fn run_part(
        &self,
        t0: usize,
        t1: usize,
        dims: [usize; 3],
        xpad: &[f32],
        part: ArrayViewMut2<'_, f32>,
        ws: &mut WScratch,
    ) {
        match self.isa {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: entered only after runtime detection of avx512f and fma.
            Isa::Avx512
                if std::is_x86_feature_detected!("avx512f")
                    && std::is_x86_feature_detected!("fma") =>
            unsafe { run_avx512(self, t0, t1, dims, xpad, part, ws) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: entered only after runtime detection of avx2 and fma.
            Isa::Avx2
                if std::is_x86_feature_detected!("avx2")
                    && std::is_x86_feature_detected!("fma") =>
            unsafe { run_avx2(self, t0, t1, dims, xpad, part, ws) },
            _ => run_body::<false>(self, t0, t1, dims, xpad, part, ws),
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
fn run_avx512(
    c: &WinogradConv,
    t0: usize,
    t1: usize,
    dims: [usize; 3],
    xpad: &[f32],
    part: ArrayViewMut2<'_, f32>,
    ws: &mut WScratch,
) {
    run_body::<true>(c, t0, t1, dims, xpad, part, ws);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn run_avx2(
    c: &WinogradConv,
    t0: usize,
    t1: usize,
    dims: [usize; 3],
    xpad: &[f32],
    part: ArrayViewMut2<'_, f32>,
    ws: &mut WScratch,
) {
    run_body::<true>(c, t0, t1, dims, xpad, part, ws);
}

#[inline(always)]
fn mac<const FMA: bool>(acc: &mut [f32; L], w: f32, v: &[f32; L]) {
    for j in 0..L {
        acc[j] = if FMA {
            w.mul_add(v[j], acc[j])
        } else {
            acc[j] + w * v[j]
        };
    }
}

/// `out[r][j] = Σ_k a[k][r] · b[k][j]` over a strip (fresh accumulators).
#[inline(always)]
fn gemm_strip<const FMA: bool, const MR: usize>(a: &[f32], b: &[f32], out: &mut [f32]) {
    let mut c = [[0.0f32; NR]; MR];
    crate::conv::microkernel_packed::<FMA, MR>(a, b, &mut c);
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
fn run_body<const FMA: bool>(
    cv: &WinogradConv,
    t0: usize,
    t1: usize,
    dims: [usize; 3],
    xpad: &[f32],
    part: ArrayViewMut2<'_, f32>,
    ws: &mut WScratch,
) {
    if cv.alpha == 4 {
        run_alpha::<FMA, 4, 64>(cv, t0, t1, dims, xpad, part, ws);
    } else {
        run_alpha::<FMA, 6, 216>(cv, t0, t1, dims, xpad, part, ws);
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
#[allow(clippy::too_many_lines)]
fn run_alpha<const FMA: bool, const A: usize, const A3: usize>(
    cv: &WinogradConv,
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
    let p = cv.r / 2;
    let pd = dims.map(|d| d + 2 * p);
    let vp = pd[0] * pd[1] * pd[2];
    let td = dims.map(|d| d / M);
    let chunk = CHUNK_STRIPS * NR;
    let cin = cv.c_in;
    let rows = cv.tile_rows;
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
        for (k, &ch) in cv.in_order.iter().enumerate() {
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
                                mac::<FMA>(&mut acc, bt[xi][e], &d[base + e * stride]);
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
            for grp in &cv.groups {
                let len = grp.ci1 - grp.ci0;
                let a = &grp.u[xi * len * grp.mr..(xi + 1) * len * grp.mr];
                for s in 0..ns {
                    let o =
                        &mut mb[(s * rows + grp.row0) * NR..(s * rows + grp.row0 + grp.mr) * NR];
                    if len == 0 {
                        o.fill(0.0);
                        continue;
                    }
                    let b = &vb[(s * cin + grp.ci0) * NR..(s * cin + grp.ci1) * NR];
                    if grp.mr == 4 {
                        gemm_strip::<FMA, 4>(a, b, o);
                    } else if grp.mr == 8 {
                        gemm_strip::<FMA, 8>(a, b, o);
                    } else {
                        gemm_strip::<FMA, 12>(a, b, o);
                    }
                }
            }
        }
        // 3. Output transform and scatter, one lane vector (a segment) at a time.
        for grp in &cv.groups {
            for (ri, &o) in grp.chans.iter().enumerate() {
                let row = grp.row0 + ri;
                let bias = cv.bias[o];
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
                                mac::<FMA>(&mut acc, at[kk][c], &d[ab * A + c]);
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
                                    mac::<FMA>(&mut acc, at[j][b], &s1[(a * A + b) * M + kk]);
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
                                    mac::<FMA>(yk, at[i][a], &s2[(a * M + j) * M + kk]);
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

/// Grids with every side at most this run 5-tap convs tap by tap by default:
/// on 4³, 66% of the (tap, position) pairs fall in the padding, and the light
/// E3CNN's 4³ convs ran 1.8–2.0× faster tap by tap (minima, alternated). On
/// 8³ (39% padding) it issued fewer MACs but ran no faster than the packed
/// strips (light l2.conv1 7.8 vs 6.4 ms, l2.conv2 12.1 vs 12.1: more and
/// shorter register-tile calls eat the saving), so it stops at 4.
pub const TAPWISE_MAX_SIDE: usize = 4;

/// Which algorithm a [`ConvOp`] runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Algorithm {
    /// [`crate::conv::PackedConv`]: every tap.
    Direct,
    /// [`Winograd2d`]: F(2×2, r×r) in (x, y), direct along z (default where it fits).
    Winograd2d,
    /// [`WinogradConv`]: F(2×2×2, r³) (opt-in; memory-bound here).
    Winograd3d,
    /// [`crate::tapwise::TapConv`]: one GEMM per tap over the positions it
    /// reaches (default on small grids, where most taps read padding).
    Tapwise,
}

impl Algorithm {
    /// The family name reports and tests use: "direct", "winograd", "tapwise".
    pub fn family(self) -> &'static str {
        match self {
            Algorithm::Direct => "direct",
            Algorithm::Winograd2d | Algorithm::Winograd3d => "winograd",
            Algorithm::Tapwise => "tapwise",
        }
    }
}

/// A convolution with its algorithm fixed at build time for the input size
/// it will see.
#[derive(Debug, Clone)]
pub struct ConvOp {
    direct: crate::conv::PackedConv,
    wino: Option<WinogradConv>,
    wino2: Option<Winograd2d>,
    tap: Option<crate::tapwise::TapConv>,
    dims: [usize; 3],
}

/// Scratch memory of every convolution algorithm.
#[derive(Debug, Default, Clone)]
pub struct ConvOpScratch {
    pub direct: crate::conv::ConvScratch,
    pub wino: WinogradScratch,
    pub wino2: Winograd2dScratch,
    pub tap: crate::tapwise::TapScratch,
}

impl ConvOp {
    /// The default algorithm for a k-tap conv with `c_in` inputs on `dims`:
    /// Winograd-2D for the 5-tap E3CNN kernels on planes of at least 16×16
    /// with 8+ input channels (measured 1.2–1.9× faster than direct there),
    /// else direct/packed. The 3-tap U-Net convs stay direct: with 8–64
    /// channels the transforms eat the gain; so do 8³ and 4³ planes. (Timed
    /// op by op, the light E3CNN's 30→36 conv on 32³ looked faster direct;
    /// in the whole network Winograd-2D there was 4–6 ms faster.)
    pub fn default_algorithm(k: usize, c_in: usize, dims: [usize; 3]) -> Algorithm {
        if k == 5 && c_in >= 8 && dims[1] >= 16 && dims[2] >= 16 && Winograd2d::supports(dims) {
            Algorithm::Winograd2d
        } else if k == 5 && dims.iter().all(|&d| d <= TAPWISE_MAX_SIDE) {
            Algorithm::Tapwise
        } else {
            Algorithm::Direct
        }
    }

    /// `weight`/`centre`/`bias` as for [`crate::conv::PackedConv::new`]; `dims`
    /// is the input size the op will see; `algorithm` overrides the default
    /// (falling back to direct where the size does not allow it).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        weight: &[f32],
        centre: Option<&[f32]>,
        bias: Option<&[f32]>,
        c_out: usize,
        c_in: usize,
        k: usize,
        classes: Option<(&[u8], &[u8])>,
        dims: [usize; 3],
        algorithm: Option<Algorithm>,
    ) -> Self {
        let direct = crate::conv::PackedConv::new(weight, centre, bias, c_out, c_in, k, classes);
        let algo = algorithm.unwrap_or_else(|| Self::default_algorithm(k, c_in, dims));
        let winograd_k = k == 3 || k == 5;
        let wino = (algo == Algorithm::Winograd3d && winograd_k && WinogradConv::supports(dims))
            .then(|| {
                WinogradConv::new(
                    weight,
                    centre,
                    bias,
                    c_out,
                    c_in,
                    k,
                    direct.in_order().to_vec(),
                    &direct.group_plan(),
                )
            });
        let wino2 = (algo == Algorithm::Winograd2d && winograd_k && Winograd2d::supports(dims))
            .then(|| {
                Winograd2d::new(
                    weight,
                    centre,
                    bias,
                    c_out,
                    c_in,
                    k,
                    direct.in_order().to_vec(),
                    &direct.group_plan(),
                )
            });
        let tap = (algo == Algorithm::Tapwise)
            .then(|| {
                crate::tapwise::TapConv::new(
                    weight,
                    centre,
                    bias,
                    c_out,
                    c_in,
                    k,
                    classes,
                    dims,
                    direct.in_order().to_vec(),
                )
            })
            // By default only where it saves work: with few output channels
            // (the 9-channel output conv) its dead lanes cost more than the
            // padding taps it skips.
            .filter(|t| {
                let n: usize = dims.iter().product();
                algorithm.is_some()
                    || (t.macs() as f64) < 0.75 * (direct.macs_per_voxel() * n) as f64
            });
        Self {
            direct,
            wino,
            wino2,
            tap,
            dims,
        }
    }

    pub fn algorithm(&self) -> Algorithm {
        match (&self.wino, &self.wino2, &self.tap) {
            (Some(_), _, _) => Algorithm::Winograd3d,
            (_, Some(_), _) => Algorithm::Winograd2d,
            (_, _, Some(_)) => Algorithm::Tapwise,
            _ => Algorithm::Direct,
        }
    }

    pub fn is_winograd(&self) -> bool {
        matches!(
            self.algorithm(),
            Algorithm::Winograd2d | Algorithm::Winograd3d
        )
    }

    /// Multiply-adds issued per forward on the planned size (per-point
    /// products only for Winograd).
    pub fn macs(&self) -> f64 {
        let n = (self.dims[0] * self.dims[1] * self.dims[2]) as f64;
        let k = self.direct.kernel_size() as f64;
        // Winograd transforms the whole cube, zero corner taps included.
        let per = self.direct.macs_per_voxel() as f64;
        let per_all = per * k.powi(3) / self.direct.live_taps() as f64;
        let a = k + 1.0;
        match self.algorithm() {
            Algorithm::Winograd3d => per_all / k.powi(3) * a.powi(3) / 8.0 * n,
            Algorithm::Winograd2d => per_all / k.powi(3) * a.powi(2) * k / 4.0 * n,
            Algorithm::Tapwise => self.tap.as_ref().map_or(per * n, |t| t.macs() as f64),
            Algorithm::Direct => per * n,
        }
    }

    /// Multiply-adds of the dense direct convolution on the planned size.
    pub fn dense_macs(&self) -> f64 {
        let k = self.direct.kernel_size();
        (self.direct.c_in() * self.direct.c_out() * k * k * k) as f64
            * (self.dims[0] * self.dims[1] * self.dims[2]) as f64
    }

    pub fn direct(&self) -> &crate::conv::PackedConv {
        &self.direct
    }

    pub fn forward(
        &self,
        x: &[f32],
        dims: [usize; 3],
        out: &mut [f32],
        scratch: &mut ConvOpScratch,
    ) {
        self.forward_elu(x, dims, out, scratch, None);
    }

    /// The convolution followed by an ELU with `alpha` when given.
    pub fn forward_elu(
        &self,
        x: &[f32],
        dims: [usize; 3],
        out: &mut [f32],
        scratch: &mut ConvOpScratch,
        elu: Option<f32>,
    ) {
        let epi = crate::conv::Epilogue { elu, affine: None };
        self.forward_parts(&[x], dims, out, scratch, epi);
    }

    /// [`Self::forward_elu`] on the channel concatenation of `parts` (a
    /// U-Net skip and its upsampled partner), never materialised.
    pub fn forward_parts(
        &self,
        parts: &[&[f32]],
        dims: [usize; 3],
        out: &mut [f32],
        scratch: &mut ConvOpScratch,
        epi: crate::conv::Epilogue<'_>,
    ) {
        if let Some(t) = &self.tap
            && dims == t.dims()
        {
            t.forward_parts(parts, out, &mut scratch.tap, epi);
            return;
        }
        let done = match (&self.wino, &self.wino2) {
            (Some(w), _) if dims == self.dims => {
                w.forward_parts(parts, dims, out, &mut scratch.wino);
                true
            }
            (_, Some(w)) if dims == self.dims => {
                w.forward_parts(parts, dims, out, &mut scratch.wino2);
                true
            }
            _ => false,
        };
        if !done {
            self.direct
                .forward_parts(parts, dims, out, &mut scratch.direct, epi);
        } else if epi.elu.is_some() || epi.affine.is_some() {
            let n: usize = dims.iter().product();
            for (o, ch) in out.chunks_mut(n.max(1)).enumerate() {
                for v in ch.iter_mut() {
                    *v = epi.apply(o, *v);
                }
            }
        }
    }
}

/// Winograd F(2×2, r×r) in the (x, y) plane, direct along z: each 2×2
/// column of outputs comes from α² = (r+1)² transformed input rows, and each
/// transformed point is a 1D convolution along z (r taps) run by the direct
/// register tile. For r = 5: 36·5/4 = 45 multiply-adds per output voxel and
/// channel pair instead of 125, with the working set of one tile row (α²
/// rows of Z + r − 1 per channel, batched to ~1 MiB) in L2. Needs even X, Y.
#[derive(Debug, Clone)]
pub struct Winograd2d {
    c_in: usize,
    c_out: usize,
    r: usize,
    alpha: usize,
    in_order: Vec<usize>,
    groups: Vec<WGroup>,
    tile_rows: usize,
    bt: Vec<Vec<f32>>,
    at: Vec<Vec<f32>>,
    bias: Vec<f32>,
    isa: Isa,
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
pub struct Winograd2dScratch {
    xpad: Vec<f32>,
    threads: Vec<W2Scratch>,
}

/// `dst += w · src` over equal-length slices.
#[inline(always)]
fn axpy(dst: &mut [f32], w: f32, src: &[f32]) {
    for (d, &s) in dst.iter_mut().zip(src) {
        *d += w * s;
    }
}

impl Winograd2d {
    /// As [`WinogradConv::new`].
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        weight: &[f32],
        centre: Option<&[f32]>,
        bias: Option<&[f32]>,
        c_out: usize,
        c_in: usize,
        r: usize,
        in_order: Vec<usize>,
        plan: &GroupPlan,
    ) -> Self {
        let t = Transforms::new(r);
        let alpha = t.alpha;
        let a2 = alpha * alpha;
        let taps = r * r * r;
        let ctap = (r / 2) * r * r + (r / 2) * r + r / 2;
        let mut groups = Vec::with_capacity(plan.len());
        let mut tile_rows = 0;
        for (ci0, ci1, mr, row0, chans) in plan {
            let klen = (ci1 - ci0) * r;
            let mut u = vec![0.0f32; a2 * klen * mr];
            for (ri, &o) in chans.iter().enumerate() {
                for pos in *ci0..*ci1 {
                    let i = in_order[pos];
                    for e in 0..r {
                        // The (x, y) kernel of z tap e, transformed: G g Gᵀ.
                        let g = |a: usize, b: usize| {
                            let tp = (a * r + b) * r + e;
                            let mut v = f64::from(weight[(o * c_in + i) * taps + tp]);
                            if tp == ctap
                                && let Some(c) = centre
                            {
                                v += f64::from(c[o * c_in + i]);
                            }
                            v
                        };
                        for xa in 0..alpha {
                            for xb in 0..alpha {
                                let mut s = 0.0f64;
                                for a in 0..r {
                                    for b in 0..r {
                                        s += t.g[xa][a] * t.g[xb][b] * g(a, b);
                                    }
                                }
                                let k = (pos - ci0) * r + e;
                                u[((xa * alpha + xb) * klen + k) * mr + ri] = s as f32;
                            }
                        }
                    }
                }
            }
            groups.push(WGroup {
                ci0: *ci0,
                ci1: *ci1,
                mr: *mr,
                row0: *row0,
                chans: chans.clone(),
                u,
            });
            tile_rows = tile_rows.max(row0 + mr);
        }
        let f = |m: &Vec<Vec<f64>>| {
            m.iter()
                .map(|r| r.iter().map(|&v| v as f32).collect())
                .collect()
        };
        Self {
            c_in,
            c_out,
            r,
            alpha,
            in_order,
            groups,
            tile_rows,
            bt: f(&t.bt),
            at: f(&t.at),
            bias: bias.map_or_else(|| vec![0.0; c_out], <[f32]>::to_vec),
            isa: Isa::detect(),
        }
    }

    pub fn with_isa(mut self, isa: Isa) -> Self {
        self.isa = isa;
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
        let n: usize = dims.iter().product();
        crate::conv::check_io(parts, out, n, self.c_in, self.c_out);
        assert!(
            Self::supports(dims),
            "winograd-2d needs even X, Y and Z a multiple of {NR}"
        );
        let p = self.r / 2;
        crate::conv::pad_into(parts, dims, p, &mut scratch.xpad);
        let tx = dims[0] / M;
        let n_threads = rayon::current_num_threads().clamp(1, tx);
        if scratch.threads.len() < n_threads {
            scratch.threads.resize_with(n_threads, W2Scratch::default);
        }
        let plane = dims[1] * dims[2];
        let mut parts = Vec::with_capacity(n_threads);
        let mut view =
            ArrayViewMut2::from_shape((self.c_out, n), out).expect("output shape checked above");
        let mut t0 = 0;
        for t in 0..n_threads {
            let t1 = tx * (t + 1) / n_threads;
            let (head, tail) = view.split_at(Axis(1), (t1 - t0) * M * plane);
            parts.push((t0, t1, head));
            view = tail;
            t0 = t1;
        }
        let xpad = &scratch.xpad[..];
        parts
            .into_par_iter()
            .zip(scratch.threads.par_iter_mut())
            .for_each(|((t0, t1, part), ws)| self.run_part(t0, t1, dims, xpad, part, ws));
    }

    #[allow(unsafe_code)]
    fn run_part(
        &self,
        t0: usize,
        t1: usize,
        dims: [usize; 3],
        xpad: &[f32],
        part: ArrayViewMut2<'_, f32>,
        ws: &mut W2Scratch,
    ) {
        match self.isa {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: entered only after runtime detection of avx512f and fma.
            Isa::Avx512
                if std::is_x86_feature_detected!("avx512f")
                    && std::is_x86_feature_detected!("fma") =>
            unsafe { run2d_avx512(self, t0, t1, dims, xpad, part, ws) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: entered only after runtime detection of avx2 and fma.
            Isa::Avx2
                if std::is_x86_feature_detected!("avx2")
                    && std::is_x86_feature_detected!("fma") =>
            unsafe { run2d_avx2(self, t0, t1, dims, xpad, part, ws) },
            _ => run2d_body::<false>(self, t0, t1, dims, xpad, part, ws),
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
fn run2d_avx512(
    c: &Winograd2d,
    t0: usize,
    t1: usize,
    dims: [usize; 3],
    xpad: &[f32],
    part: ArrayViewMut2<'_, f32>,
    ws: &mut W2Scratch,
) {
    run2d_body::<true>(c, t0, t1, dims, xpad, part, ws);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn run2d_avx2(
    c: &Winograd2d,
    t0: usize,
    t1: usize,
    dims: [usize; 3],
    xpad: &[f32],
    part: ArrayViewMut2<'_, f32>,
    ws: &mut W2Scratch,
) {
    run2d_body::<true>(c, t0, t1, dims, xpad, part, ws);
}

#[inline(always)]
#[allow(clippy::too_many_lines)]
fn run2d_body<const FMA: bool>(
    cv: &Winograd2d,
    t0: usize,
    t1: usize,
    dims: [usize; 3],
    xpad: &[f32],
    mut part: ArrayViewMut2<'_, f32>,
    ws: &mut W2Scratch,
) {
    let (alpha, r) = (cv.alpha, cv.r);
    let a2 = alpha * alpha;
    let p = r / 2;
    let pd = dims.map(|d| d + 2 * p);
    let vp = pd[0] * pd[1] * pd[2];
    let (zn, zp) = (dims[2], pd[2]);
    let cin = cv.c_in;
    let rows = cv.tile_rows;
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
        for (k, &ch) in cv.in_order.iter().enumerate() {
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
            for grp in &cv.groups {
                let klen = (grp.ci1 - grp.ci0) * r;
                let a = &grp.u[xi * klen * grp.mr..(xi + 1) * klen * grp.mr];
                let ko = &koff[grp.ci0 * r..grp.ci1 * r];
                for &q0 in strips.iter() {
                    let mut tile = [[0.0f32; NR]; 12];
                    if klen > 0 {
                        match grp.mr {
                            4 => {
                                let mut acc = [[0.0f32; NR]; 4];
                                crate::conv::microkernel_direct_pub::<FMA, 4>(
                                    a, src, ko, q0, &mut acc,
                                );
                                tile[..4].copy_from_slice(&acc);
                            }
                            8 => {
                                let mut acc = [[0.0f32; NR]; 8];
                                crate::conv::microkernel8_pub::<FMA>(
                                    a,
                                    |k| ko.get(k).and_then(|&o| src.get(o + q0..o + q0 + NR)),
                                    &mut acc[..],
                                );
                                tile[..8].copy_from_slice(&acc);
                            }
                            _ => {
                                let mut acc = [[0.0f32; NR]; 12];
                                crate::conv::microkernel_direct_pub::<FMA, 12>(
                                    a, src, ko, q0, &mut acc,
                                );
                                tile = acc;
                            }
                        }
                    }
                    for (rr, t) in tile.iter().enumerate().take(grp.mr) {
                        let o = (xi * rows + grp.row0 + rr) * len + q0;
                        mbuf[o..o + NR].copy_from_slice(t);
                    }
                }
            }
        }
        // 3. Output transform: α×α points → 2×2 rows of outputs per tile row.
        for grp in &cv.groups {
            for (ri, &o) in grp.chans.iter().enumerate() {
                let rowi = grp.row0 + ri;
                let bias = cv.bias[o];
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

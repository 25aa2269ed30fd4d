//! 3D "same" convolution as a blocked GEMM over (C_out × C_in·k³), with the
//! im2col done strip by strip into a small packed buffer (never the whole
//! matrix), weights packed once at build time, zero (o, i) channel pairs
//! skipped, and both cores used by splitting the output positions.
//!
//! Layout: activations `[C, X, Y, Z]` (Z fastest). For the microkernel the
//! input channels are visited in a build-time order (`in_order`) and output
//! channels grouped `MR` at a time (`out_order`): with equivariant kernels
//! the orders come from the irreps' parity classes, so every group of output
//! channels reads one contiguous range of input channels and the blocks that
//! the selection rules zero are never multiplied.

use ndarray::{ArrayViewMut2, Axis};
use rayon::prelude::*;

/// Rows (output channels) of the register tile.
pub const MR: usize = 12;
/// Columns (output positions) of the register tile.
pub const NR: usize = 32;

/// Which instruction set the microkernel was compiled for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    Avx512,
    Avx2,
    Generic,
}

impl Isa {
    pub fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("fma") {
                return Isa::Avx512;
            }
            if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                return Isa::Avx2;
            }
        }
        Isa::Generic
    }
}

#[derive(Debug, Clone)]
struct Group {
    /// Range of input channels, in `in_order` positions, with a non-zero weight.
    ci0: usize,
    ci1: usize,
    /// Packed weights: `[(ci1 - ci0) * taps][MR]`.
    a: Vec<f32>,
}

/// A convolution with its weights packed for the microkernel.
#[derive(Debug, Clone)]
pub struct PackedConv {
    c_in: usize,
    c_out: usize,
    k: usize,
    taps: usize,
    in_order: Vec<usize>,
    /// Output channel of each packed row (`groups.len() * MR` rows); `None` for padding rows.
    row_chan: Vec<Option<usize>>,
    groups: Vec<Group>,
    bias: Vec<f32>,
    chunk_ch: usize,
    isa: Isa,
    /// Multiply-adds per output voxel actually issued, and the dense count.
    macs_issued: usize,
    macs_dense: usize,
}

/// Scratch memory of one worker thread.
#[derive(Debug, Default, Clone)]
struct ThreadScratch {
    bpack: Vec<f32>,
    ctile: Vec<f32>,
    runs: Vec<Run>,
}

/// Scratch memory for convolutions, owned by a network and reused.
#[derive(Debug, Default, Clone)]
pub struct ConvScratch {
    xpad: Vec<f32>,
    threads: Vec<ThreadScratch>,
    tap_off: Vec<usize>,
}

#[derive(Debug, Clone, Copy, Default)]
struct Run {
    dst: usize,
    src: usize,
    len: usize,
}

/// Stable order of indices `0..keys.len()` by key.
fn order_by(keys: &[u8]) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..keys.len()).collect();
    idx.sort_by_key(|&i| keys[i]);
    idx
}

impl PackedConv {
    /// Packs `weight` `[c_out, c_in, k, k, k]` (plus `centre`, `[c_out, c_in]`,
    /// added to the centre tap, e.g. a self-connection). `classes` optionally
    /// gives a sort key per input and per output channel (channels with equal
    /// keys stay in order); any order gives the same result, a good one makes
    /// the zero blocks contiguous.
    pub fn new(
        weight: &[f32],
        centre: Option<&[f32]>,
        bias: Option<&[f32]>,
        c_out: usize,
        c_in: usize,
        k: usize,
        classes: Option<(&[u8], &[u8])>,
    ) -> Self {
        let taps = k * k * k;
        assert_eq!(weight.len(), c_out * c_in * taps, "weight size");
        let centre_tap = (k / 2) * k * k + (k / 2) * k + k / 2;
        let w = |o: usize, i: usize, t: usize| {
            let mut v = weight[(o * c_in + i) * taps + t];
            if t == centre_tap
                && let Some(c) = centre
            {
                v += c[o * c_in + i];
            }
            v
        };
        let (in_order, out_order) = match classes {
            Some((ki, ko)) => (order_by(ki), order_by(ko)),
            None => ((0..c_in).collect(), (0..c_out).collect()),
        };
        let n_groups = c_out.div_ceil(MR);
        let mut row_chan = vec![None; n_groups * MR];
        let mut groups = Vec::with_capacity(n_groups);
        let mut macs_issued = 0;
        for g in 0..n_groups {
            let rows: Vec<usize> = out_order[g * MR..((g + 1) * MR).min(c_out)].to_vec();
            for (r, &o) in rows.iter().enumerate() {
                row_chan[g * MR + r] = Some(o);
            }
            let nonzero = |pos: usize| {
                let i = in_order[pos];
                rows.iter().any(|&o| (0..taps).any(|t| w(o, i, t) != 0.0))
            };
            let ci0 = (0..c_in).find(|&p| nonzero(p)).unwrap_or(0);
            let ci1 = (0..c_in).rev().find(|&p| nonzero(p)).map_or(0, |p| p + 1);
            let ci1 = ci1.max(ci0);
            let mut a = vec![0.0f32; (ci1 - ci0) * taps * MR];
            for pos in ci0..ci1 {
                let i = in_order[pos];
                for t in 0..taps {
                    for (r, &o) in rows.iter().enumerate() {
                        a[((pos - ci0) * taps + t) * MR + r] = w(o, i, t);
                    }
                }
            }
            macs_issued += (ci1 - ci0) * taps * rows.len();
            groups.push(Group { ci0, ci1, a });
        }
        let bias = bias.map_or_else(|| vec![0.0; c_out], <[f32]>::to_vec);
        Self {
            c_in,
            c_out,
            k,
            taps,
            in_order,
            row_chan,
            groups,
            bias,
            chunk_ch: (256 / taps).max(1),
            isa: Isa::detect(),
            macs_issued,
            macs_dense: c_out * c_in * taps,
        }
    }

    pub fn c_in(&self) -> usize {
        self.c_in
    }

    pub fn c_out(&self) -> usize {
        self.c_out
    }

    /// Fraction of the dense multiply-adds the kernel issues (zero blocks skipped).
    pub fn density(&self) -> f64 {
        self.macs_issued as f64 / self.macs_dense as f64
    }

    /// Multiply-adds issued per output voxel.
    pub fn macs_per_voxel(&self) -> usize {
        self.macs_issued
    }

    /// Forces an instruction set (tests compare them).
    pub fn with_isa(mut self, isa: Isa) -> Self {
        self.isa = isa;
        self
    }

    /// `out[o, p] = bias[o] + Σ_i Σ_tap W[o, i, tap] · x[i, p + tap − k/2]`, zero padding.
    pub fn forward(&self, x: &[f32], dims: [usize; 3], out: &mut [f32], scratch: &mut ConvScratch) {
        let n: usize = dims.iter().product();
        assert_eq!(x.len(), self.c_in * n, "conv input size");
        assert_eq!(out.len(), self.c_out * n, "conv output size");
        let p = self.k / 2;
        let pd = dims.map(|d| d + 2 * p);
        let vp = pd[0] * pd[1] * pd[2];
        pad_into(x, self.c_in, dims, p, &mut scratch.xpad);
        scratch.tap_off.clear();
        for a in 0..self.k {
            for c in 0..self.k {
                for e in 0..self.k {
                    scratch.tap_off.push((a * pd[1] + c) * pd[2] + e);
                }
            }
        }
        let n_strips = n.div_ceil(NR);
        let n_threads = rayon::current_num_threads().clamp(1, n_strips.max(1));
        if scratch.threads.len() < n_threads {
            scratch
                .threads
                .resize_with(n_threads, ThreadScratch::default);
        }
        // Split the strips evenly; each thread owns a contiguous position range.
        let mut parts = Vec::with_capacity(n_threads);
        let mut view =
            ArrayViewMut2::from_shape((self.c_out, n), out).expect("output shape checked above");
        let mut start = 0;
        for t in 0..n_threads {
            let s1 = n_strips * (t + 1) / n_threads;
            let end = (s1 * NR).min(n);
            let (head, tail) = view.split_at(Axis(1), end - start);
            parts.push((start, head));
            view = tail;
            start = end;
        }
        let xpad = &scratch.xpad[..self.c_in * vp];
        let tap_off = &scratch.tap_off[..];
        parts
            .into_par_iter()
            .zip(scratch.threads.par_iter_mut())
            .for_each(|((p0, part), ts)| {
                self.run_part(p0, part, dims, pd, xpad, tap_off, ts);
            });
    }

    #[allow(unsafe_code, clippy::too_many_arguments)]
    fn run_part(
        &self,
        p0: usize,
        part: ArrayViewMut2<'_, f32>,
        dims: [usize; 3],
        pd: [usize; 3],
        xpad: &[f32],
        tap_off: &[usize],
        ts: &mut ThreadScratch,
    ) {
        match self.isa {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Isa::Avx512` is only chosen after runtime detection of
            // avx512f and fma on this CPU (`Isa::detect`, or a test that
            // checked the same); the function is otherwise safe code.
            Isa::Avx512 if std::is_x86_feature_detected!("avx512f") => unsafe {
                run_part_avx512(self, p0, part, dims, pd, xpad, tap_off, ts)
            },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as above, for avx2 and fma.
            Isa::Avx2
                if std::is_x86_feature_detected!("avx2")
                    && std::is_x86_feature_detected!("fma") =>
            unsafe { run_part_avx2(self, p0, part, dims, pd, xpad, tap_off, ts) },
            _ => run_part_body::<false>(self, p0, part, dims, pd, xpad, tap_off, ts),
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
#[allow(clippy::too_many_arguments)]
fn run_part_avx512(
    c: &PackedConv,
    p0: usize,
    part: ArrayViewMut2<'_, f32>,
    dims: [usize; 3],
    pd: [usize; 3],
    xpad: &[f32],
    tap_off: &[usize],
    ts: &mut ThreadScratch,
) {
    run_part_body::<true>(c, p0, part, dims, pd, xpad, tap_off, ts);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
fn run_part_avx2(
    c: &PackedConv,
    p0: usize,
    part: ArrayViewMut2<'_, f32>,
    dims: [usize; 3],
    pd: [usize; 3],
    xpad: &[f32],
    tap_off: &[usize],
    ts: &mut ThreadScratch,
) {
    run_part_body::<true>(c, p0, part, dims, pd, xpad, tap_off, ts);
}

/// The register-tile kernel: `acc[r][j] += Σ_k a[k][r] · b[k][j]`.
#[inline(always)]
fn microkernel<const FMA: bool>(a: &[f32], b: &[f32], acc: &mut [[f32; NR]; MR]) {
    let mut c = *acc;
    for (ak, bk) in a.chunks_exact(MR).zip(b.chunks_exact(NR)) {
        let Ok(bk) = <&[f32; NR]>::try_from(bk) else {
            continue;
        };
        for r in 0..MR {
            let av = ak[r];
            for j in 0..NR {
                c[r][j] = if FMA {
                    av.mul_add(bk[j], c[r][j])
                } else {
                    c[r][j] + av * bk[j]
                };
            }
        }
    }
    *acc = c;
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn run_part_body<const FMA: bool>(
    cv: &PackedConv,
    p0: usize,
    mut part: ArrayViewMut2<'_, f32>,
    dims: [usize; 3],
    pd: [usize; 3],
    xpad: &[f32],
    tap_off: &[usize],
    ts: &mut ThreadScratch,
) {
    let np = part.ncols();
    if np == 0 {
        return;
    }
    let taps = cv.taps;
    let vp = pd[0] * pd[1] * pd[2];
    let kc = cv.chunk_ch * taps;
    if ts.bpack.len() < kc * NR {
        ts.bpack.resize(kc * NR, 0.0);
    }
    let ng = cv.groups.len();
    if ts.ctile.len() < ng * MR * NR {
        ts.ctile.resize(ng * MR * NR, 0.0);
    }
    let yz = dims[1] * dims[2];
    let mut s = 0;
    while s < np {
        let nr = NR.min(np - s);
        // Runs of consecutive z within one (x, y) row.
        ts.runs.clear();
        let mut j = 0;
        while j < nr {
            let p = p0 + s + j;
            let (x, y, z) = (p / yz, (p / dims[2]) % dims[1], p % dims[2]);
            let len = (dims[2] - z).min(nr - j);
            ts.runs.push(Run {
                dst: j,
                src: (x * pd[1] + y) * pd[2] + z,
                len,
            });
            j += len;
        }
        let full = ts.runs.len() == 1 && nr == NR;
        ts.ctile[..ng * MR * NR].fill(0.0);
        let mut cb0 = 0;
        while cb0 < cv.c_in {
            let cb1 = (cb0 + cv.chunk_ch).min(cv.c_in);
            // Skip chunks no group reads.
            if !cv.groups.iter().any(|g| g.ci0 < cb1 && g.ci1 > cb0) {
                cb0 = cb1;
                continue;
            }
            // Pack B: rows (channel, tap), NR positions each.
            for cpos in cb0..cb1 {
                let ch = cv.in_order[cpos];
                let src = &xpad[ch * vp..(ch + 1) * vp];
                for (t, &off) in tap_off.iter().enumerate() {
                    let row = &mut ts.bpack[((cpos - cb0) * taps + t) * NR..][..NR];
                    if full {
                        let from = off + ts.runs[0].src;
                        if let (Ok(dst), Ok(srcv)) = (
                            <&mut [f32; NR]>::try_from(row),
                            <&[f32; NR]>::try_from(&src[from..from + NR]),
                        ) {
                            *dst = *srcv;
                        }
                    } else {
                        for r in &ts.runs {
                            let from = off + r.src;
                            row[r.dst..r.dst + r.len].copy_from_slice(&src[from..from + r.len]);
                        }
                    }
                }
            }
            for (g, grp) in cv.groups.iter().enumerate() {
                let lo = grp.ci0.max(cb0);
                let hi = grp.ci1.min(cb1);
                if lo >= hi {
                    continue;
                }
                let a = &grp.a[(lo - grp.ci0) * taps * MR..(hi - grp.ci0) * taps * MR];
                let b = &ts.bpack[(lo - cb0) * taps * NR..(hi - cb0) * taps * NR];
                let tile = &mut ts.ctile[g * MR * NR..(g + 1) * MR * NR];
                let mut acc = [[0.0f32; NR]; MR];
                for (r, row) in acc.iter_mut().enumerate() {
                    row.copy_from_slice(&tile[r * NR..(r + 1) * NR]);
                }
                microkernel::<FMA>(a, b, &mut acc);
                for (r, row) in acc.iter().enumerate() {
                    tile[r * NR..(r + 1) * NR].copy_from_slice(row);
                }
            }
            cb0 = cb1;
        }
        for (rr, chan) in cv.row_chan.iter().enumerate() {
            let Some(o) = *chan else { continue };
            let bias = cv.bias[o];
            let tile = &ts.ctile[rr * NR..rr * NR + nr];
            let mut row = part.row_mut(o);
            for (j, &v) in tile.iter().enumerate() {
                row[s + j] = v + bias;
            }
        }
        s += nr;
    }
}

/// Copies `x` `[c, X, Y, Z]` into `dst` `[c, X+2p, Y+2p, Z+2p]` with a zero border.
pub fn pad_into(x: &[f32], c: usize, dims: [usize; 3], p: usize, dst: &mut Vec<f32>) {
    let pd = dims.map(|d| d + 2 * p);
    let vp = pd[0] * pd[1] * pd[2];
    let n = dims[0] * dims[1] * dims[2];
    if dst.len() < c * vp {
        dst.resize(c * vp, 0.0);
    }
    dst[..c * vp]
        .par_chunks_mut(vp)
        .zip(x.par_chunks(n))
        .for_each(|(d, s)| {
            for xp in 0..pd[0] {
                for yp in 0..pd[1] {
                    let row = &mut d[(xp * pd[1] + yp) * pd[2]..][..pd[2]];
                    let inside = xp >= p && xp < p + dims[0] && yp >= p && yp < p + dims[1];
                    if inside {
                        row[..p].fill(0.0);
                        row[p + dims[2]..].fill(0.0);
                        let from = ((xp - p) * dims[1] + (yp - p)) * dims[2];
                        row[p..p + dims[2]].copy_from_slice(&s[from..from + dims[2]]);
                    } else {
                        row.fill(0.0);
                    }
                }
            }
        });
}

//! Tap-by-tap convolution for small grids (the E3CNN's 4³ level; see
//! [`crate::winograd::TAPWISE_MAX_SIDE`] for where it is the default).
//!
//! On a 4³ grid a 5³ kernel reads the zero padding in 66% of its (tap,
//! position) pairs, on 8³ in 39%, and the strip-based paths of
//! [`crate::conv`] multiply those zeros: a strip of 32 positions almost
//! always holds one position that needs every tap. Here the GEMM runs once
//! per tap over only the output positions whose input lies inside the grid:
//!
//! `out[o, p] += Σ_i W[o, i, t] · x[i, p + d_t]` for `p ∈ P_t`,
//!
//! with M = the positions of `P_t` (tiles of 12/8/4 rows), N = output
//! channels (lanes of [`NR`], grouped within the irreps' parity classes so
//! the zero blocks are skipped as in [`crate::conv`]), K = the group's input
//! channel range. The accumulators live channels-last (`[position][lane]`),
//! so a tile's rows are contiguous vectors; every pair issued is a real one.

use rayon::prelude::*;

use crate::conv::{Epilogue, Isa, NR, microkernel_packed, microkernel8_pub, tile_heights};

/// Up to `NR` output channels of one parity class, computed together.
#[derive(Debug, Clone)]
struct LaneGroup {
    /// Input range (positions in `in_order`) with a non-zero weight.
    ci0: usize,
    ci1: usize,
    /// Output channel of each real lane.
    chans: Vec<usize>,
    /// Per live tap: whether any weight of the group is non-zero there.
    tap_live: Vec<bool>,
    /// Packed weights `[tap][ci1 - ci0][NR]` (dead lanes zero).
    w: Vec<f32>,
}

/// The output positions one tap reaches, and the input each reads.
#[derive(Debug, Clone, Default)]
struct TapRows {
    out: Vec<usize>,
    src: Vec<usize>,
    /// `(first row, tile height)`, covering `out` (the last tile may overhang).
    tiles: Vec<(usize, usize)>,
}

/// A convolution planned tap by tap for one input size.
#[derive(Debug, Clone)]
pub struct TapConv {
    c_in: usize,
    c_out: usize,
    dims: [usize; 3],
    in_order: Vec<usize>,
    groups: Vec<LaneGroup>,
    taps: Vec<TapRows>,
    bias: Vec<f32>,
    isa: Isa,
    macs_issued: usize,
}

/// Scratch of one worker thread: the packed A tile and the accumulators of
/// the thread's lane groups.
#[derive(Debug, Default, Clone)]
struct TapThread {
    apack: Vec<f32>,
    acc: Vec<f32>,
}

/// Scratch memory for [`TapConv`], owned by a network and reused.
#[derive(Debug, Default, Clone)]
pub struct TapScratch {
    /// The input channels in `in_order`, concatenated: `[C_in][N]`.
    xcat: Vec<f32>,
    threads: Vec<TapThread>,
    /// Per output channel: (thread, lane column in that thread's accumulators).
    lane_of: Vec<(usize, usize)>,
    /// Thread `t` runs lane groups `bounds[t]..bounds[t + 1]`.
    bounds: Vec<usize>,
}

impl TapConv {
    /// Same arguments as [`crate::conv::PackedConv::new`], plus the grid the
    /// op will run on and the channel order of the input (`in_order`, as the
    /// direct path chose it).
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
        in_order: Vec<usize>,
    ) -> Self {
        let all_taps = k * k * k;
        assert_eq!(weight.len(), c_out * c_in * all_taps, "weight size");
        assert_eq!(in_order.len(), c_in, "input order size");
        let centre_tap = (k / 2) * k * k + (k / 2) * k + k / 2;
        let w = |o: usize, i: usize, t: usize| {
            let mut v = weight[(o * c_in + i) * all_taps + t];
            if t == centre_tap
                && let Some(c) = centre
            {
                v += c[o * c_in + i];
            }
            v
        };
        // Taps that reach at least one position, with a non-zero weight
        // (one pass in storage order: a scan per tap strides through memory).
        let mut nonzero_tap = vec![false; all_taps];
        for pair in 0..c_out * c_in {
            for (t, nz) in nonzero_tap.iter_mut().enumerate() {
                *nz |= w(pair / c_in, pair % c_in, t) != 0.0;
            }
        }
        let p = (k / 2) as isize;
        let mut live = Vec::new();
        let mut taps = Vec::new();
        for t in (0..all_taps).filter(|&t| nonzero_tap[t]) {
            let d = [t / (k * k), (t / k) % k, t % k].map(|a| a as isize - p);
            let rows = tap_rows(dims, d);
            if !rows.out.is_empty() {
                live.push(t);
                taps.push(rows);
            }
        }
        let mut out_order: Vec<usize> = (0..c_out).collect();
        let out_key = |o: usize| classes.map_or(0, |(_, ko)| ko[o]);
        out_order.sort_by_key(|&o| out_key(o));
        // Which (output, input) channel pairs have a non-zero weight at a live tap.
        let pair_live: Vec<bool> = (0..c_out * c_in)
            .map(|j| live.iter().any(|&t| w(j / c_in, j % c_in, t) != 0.0))
            .collect();
        let range_of = |chans: &[usize]| lane_range(chans, &in_order, &pair_live);
        // Two ways to fill the lanes: within one parity class (the zero
        // blocks stay out of every group's K range, but a class of 40
        // channels leaves 24 lanes dead), or straight across the classes (no
        // dead lanes, wider K ranges). The one issuing fewer MACs wins.
        let mut within = Vec::new();
        let mut start = 0;
        while start < c_out {
            let mut end = start;
            while end < c_out
                && end - start < NR
                && out_key(out_order[end]) == out_key(out_order[start])
            {
                end += 1;
            }
            within.push(out_order[start..end].to_vec());
            start = end;
        }
        let across: Vec<Vec<usize>> = out_order.chunks(NR).map(<[usize]>::to_vec).collect();
        let k_extent = |sets: &[Vec<usize>]| -> usize {
            sets.iter()
                .map(|c| {
                    let (a, b) = range_of(c);
                    b - a
                })
                .sum()
        };
        let lane_sets = if k_extent(&across) < k_extent(&within) {
            across
        } else {
            within
        };
        let groups: Vec<LaneGroup> = lane_sets
            .into_iter()
            .map(|chans| {
                let range = range_of(&chans);
                lane_group(chans, range, &live, &in_order, &w)
            })
            .collect();
        let macs_issued = groups
            .iter()
            .map(|g| {
                taps.iter()
                    .zip(&g.tap_live)
                    .filter(|(_, l)| **l)
                    .map(|(r, _)| r.tiles.iter().map(|t| t.1).sum::<usize>())
                    .sum::<usize>()
                    * (g.ci1 - g.ci0)
                    * NR
            })
            .sum();
        Self {
            c_in,
            c_out,
            dims,
            in_order,
            groups,
            taps,
            bias: bias.map_or_else(|| vec![0.0; c_out], <[f32]>::to_vec),
            isa: Isa::detect(),
            macs_issued,
        }
    }

    /// Forces an instruction set (tests compare them).
    pub fn with_isa(mut self, isa: Isa) -> Self {
        self.isa = isa;
        self
    }

    /// The grid this op was planned for.
    pub fn dims(&self) -> [usize; 3] {
        self.dims
    }

    /// Multiply-adds issued per forward (dead lanes and overhanging tile
    /// rows included).
    pub fn macs(&self) -> usize {
        self.macs_issued
    }

    /// `out[o, p] = epi(bias[o] + Σ_i Σ_tap W[o, i, tap] · x[i, p + tap − k/2])`,
    /// zero padding, on the channel concatenation of `parts`.
    pub fn forward_parts(
        &self,
        parts: &[&[f32]],
        out: &mut [f32],
        scratch: &mut TapScratch,
        epi: Epilogue<'_>,
    ) {
        let n: usize = self.dims.iter().product();
        let x_len: usize = parts.iter().map(|x| x.len()).sum();
        assert_eq!(x_len, self.c_in * n, "conv input size");
        assert!(
            n == 0 || parts.iter().all(|x| x.len() % n == 0),
            "conv input parts must hold whole channels"
        );
        assert_eq!(out.len(), self.c_out * n, "conv output size");
        if n == 0 {
            return;
        }
        // The input, gathered once in the packing order.
        scratch.xcat.resize(self.c_in * n, 0.0);
        for (pos, &ch) in self.in_order.iter().enumerate() {
            let mut c = ch;
            for x in parts {
                let here = x.len() / n;
                if c < here {
                    scratch.xcat[pos * n..(pos + 1) * n].copy_from_slice(&x[c * n..(c + 1) * n]);
                    break;
                }
                c -= here;
            }
        }
        // Contiguous runs of lane groups per thread, balanced by K extent.
        let n_threads = rayon::current_num_threads().clamp(1, self.groups.len().max(1));
        if scratch.threads.len() < n_threads {
            scratch.threads.resize_with(n_threads, TapThread::default);
        }
        let work: usize = self.groups.iter().map(|g| g.ci1 - g.ci0 + 1).sum();
        let bounds = &mut scratch.bounds;
        bounds.clear();
        bounds.resize(n_threads + 1, 0);
        let mut acc_work = 0;
        let mut t = 1;
        for (gi, g) in self.groups.iter().enumerate() {
            acc_work += g.ci1 - g.ci0 + 1;
            while t < n_threads && acc_work * n_threads >= work * t {
                bounds[t] = gi + 1;
                t += 1;
            }
        }
        bounds[n_threads] = self.groups.len();
        for t in 1..n_threads {
            bounds[t] = bounds[t].max(bounds[t - 1]);
        }
        scratch.lane_of.clear();
        scratch.lane_of.resize(self.c_out, (0, 0));
        for t in 0..n_threads {
            for (gl, g) in self.groups[bounds[t]..bounds[t + 1]].iter().enumerate() {
                for (l, &o) in g.chans.iter().enumerate() {
                    scratch.lane_of[o] = (t, gl * NR + l);
                }
            }
        }
        let bounds = &scratch.bounds[..];
        let xcat = &scratch.xcat[..];
        scratch.threads[..n_threads]
            .par_iter_mut()
            .enumerate()
            .for_each(|(t, ts)| {
                let groups = &self.groups[bounds[t]..bounds[t + 1]];
                self.run_thread(groups, xcat, n, ts);
            });
        let threads = &scratch.threads[..];
        let lane_of = &scratch.lane_of[..];
        out.par_chunks_mut(n).enumerate().for_each(|(o, row)| {
            let (t, col) = lane_of[o];
            let ts = &threads[t];
            let lanes = ts.acc.len() / n;
            let bias = self.bias[o];
            for (p, d) in row.iter_mut().enumerate() {
                *d = epi.apply(o, ts.acc[p * lanes + col] + bias);
            }
        });
    }

    #[allow(unsafe_code)]
    fn run_thread(&self, groups: &[LaneGroup], xcat: &[f32], n: usize, ts: &mut TapThread) {
        match self.isa {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: entered only after runtime detection of avx512f and
            // fma on this CPU; the function is otherwise safe code.
            Isa::Avx512
                if std::is_x86_feature_detected!("avx512f")
                    && std::is_x86_feature_detected!("fma") =>
            unsafe { run_thread_avx512(self, groups, xcat, n, ts) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as above, for avx2 and fma.
            Isa::Avx2
                if std::is_x86_feature_detected!("avx2")
                    && std::is_x86_feature_detected!("fma") =>
            unsafe { run_thread_avx2(self, groups, xcat, n, ts) },
            _ => run_thread_body::<false>(self, groups, xcat, n, ts),
        }
    }
}

/// The input range (positions in `in_order`) that output channels `chans` read.
fn lane_range(chans: &[usize], in_order: &[usize], pair_live: &[bool]) -> (usize, usize) {
    let c_in = in_order.len();
    let nonzero = |pos: usize| {
        let i = in_order[pos];
        chans.iter().any(|&o| pair_live[o * c_in + i])
    };
    let ci0 = (0..c_in).find(|&q| nonzero(q)).unwrap_or(0);
    let ci1 = (0..c_in)
        .rev()
        .find(|&q| nonzero(q))
        .map_or(ci0, |q| q + 1)
        .max(ci0);
    (ci0, ci1)
}

/// Packs the weights of output channels `chans` (at most [`NR`]) for every
/// live tap, over the input range `(ci0, ci1)` they read.
fn lane_group(
    chans: Vec<usize>,
    (ci0, ci1): (usize, usize),
    live: &[usize],
    in_order: &[usize],
    w: &impl Fn(usize, usize, usize) -> f32,
) -> LaneGroup {
    let kk = ci1 - ci0;
    let mut packed = vec![0.0f32; live.len() * kk * NR];
    let mut tap_live = vec![false; live.len()];
    // Per input channel, the group's [tap][lane] block is gathered with the
    // taps innermost (storage order [o][i][tap]) and written out as whole
    // lane rows: element-wise scattered writes made the paper model's
    // build seconds slower.
    let mut block = vec![[0.0f32; NR]; live.len()];
    for pos in ci0..ci1 {
        let i = in_order[pos];
        for (l, &o) in chans.iter().enumerate() {
            for (row, &t) in block.iter_mut().zip(live) {
                row[l] = w(o, i, t);
            }
        }
        for (ti, row) in block.iter().enumerate() {
            packed[(ti * kk + pos - ci0) * NR..][..NR].copy_from_slice(row);
            tap_live[ti] |= row.iter().any(|&v| v != 0.0);
        }
    }
    LaneGroup {
        ci0,
        ci1,
        chans,
        tap_live,
        w: packed,
    }
}

/// The output positions whose input `p + d` lies inside `dims`, row-major,
/// split into register tiles.
fn tap_rows(dims: [usize; 3], d: [isize; 3]) -> TapRows {
    let range = |a: usize| {
        let n = dims[a] as isize;
        let lo = (-d[a]).max(0);
        let hi = (n - d[a]).min(n);
        lo..hi.max(lo)
    };
    let mut rows = TapRows::default();
    for x in range(0) {
        for y in range(1) {
            for z in range(2) {
                let at = |a: isize, b: isize, c: isize| {
                    (a as usize * dims[1] + b as usize) * dims[2] + c as usize
                };
                rows.out.push(at(x, y, z));
                rows.src.push(at(x + d[0], y + d[1], z + d[2]));
            }
        }
    }
    let mut at = 0;
    for mr in tile_heights(rows.out.len()) {
        rows.tiles.push((at, mr));
        at += mr;
    }
    rows
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
fn run_thread_avx512(
    c: &TapConv,
    groups: &[LaneGroup],
    xcat: &[f32],
    n: usize,
    ts: &mut TapThread,
) {
    run_thread_body::<true>(c, groups, xcat, n, ts);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn run_thread_avx2(c: &TapConv, groups: &[LaneGroup], xcat: &[f32], n: usize, ts: &mut TapThread) {
    run_thread_body::<true>(c, groups, xcat, n, ts);
}

#[inline(always)]
fn run_thread_body<const FMA: bool>(
    c: &TapConv,
    groups: &[LaneGroup],
    xcat: &[f32],
    n: usize,
    ts: &mut TapThread,
) {
    let lanes = groups.len() * NR;
    ts.acc.clear();
    ts.acc.resize(n * lanes, 0.0);
    if groups.is_empty() {
        return;
    }
    // The input range any of this thread's groups reads.
    let lo = groups.iter().map(|g| g.ci0).min().unwrap_or(0);
    let hi = groups.iter().map(|g| g.ci1).max().unwrap_or(0);
    let kr = hi - lo;
    for (ti, rows) in c.taps.iter().enumerate() {
        // A for every tile of this tap, then group by group over the tiles:
        // a group's weights for the tap (K × NR) stay in L1 across its
        // tiles, and the packed A (tiles × K × MR) streams from L2.
        let rows_padded: usize = rows.tiles.iter().map(|t| t.1).sum();
        if ts.apack.len() < rows_padded * kr {
            ts.apack.resize(rows_padded * kr, 0.0);
        }
        let mut at = 0;
        for &(r0, mr) in &rows.tiles {
            let real = mr.min(rows.out.len() - r0);
            let a = &mut ts.apack[at..at + kr * mr];
            for (pos, ak) in (lo..hi).zip(a.chunks_exact_mut(mr)) {
                let ch = &xcat[pos * n..(pos + 1) * n];
                for (r, v) in ak.iter_mut().enumerate() {
                    *v = if r < real { ch[rows.src[r0 + r]] } else { 0.0 };
                }
            }
            at += kr * mr;
        }
        for (gl, g) in groups.iter().enumerate() {
            if !g.tap_live[ti] || g.ci1 == g.ci0 {
                continue;
            }
            let kk = g.ci1 - g.ci0;
            let b = &g.w[ti * kk * NR..(ti + 1) * kk * NR];
            let col = gl * NR;
            let mut at = 0;
            for &(r0, mr) in &rows.tiles {
                let real = mr.min(rows.out.len() - r0);
                let out_rows = &rows.out[r0..r0 + real];
                let a = &ts.apack[at + (g.ci0 - lo) * mr..at + (g.ci1 - lo) * mr];
                match mr {
                    4 => tile::<FMA, 4>(a, b, &mut ts.acc, out_rows, lanes, col),
                    8 => tile::<FMA, 8>(a, b, &mut ts.acc, out_rows, lanes, col),
                    _ => tile::<FMA, 12>(a, b, &mut ts.acc, out_rows, lanes, col),
                }
                at += kr * mr;
            }
        }
    }
}

/// One register tile: rows `out_rows` (≤ MR) of the accumulators, lanes
/// `col..col + NR`, plus `a · b`.
#[inline(always)]
fn tile<const FMA: bool, const MR: usize>(
    a: &[f32],
    b: &[f32],
    acc_buf: &mut [f32],
    out_rows: &[usize],
    lanes: usize,
    col: usize,
) {
    let mut acc = [[0.0f32; NR]; MR];
    for (row, &p) in acc.iter_mut().zip(out_rows) {
        if let Some(Ok(src)) = acc_buf
            .get(p * lanes + col..p * lanes + col + NR)
            .map(<&[f32; NR]>::try_from)
        {
            *row = *src;
        }
    }
    if MR == 8 {
        microkernel8_pub::<FMA>(a, |k| b.get(k * NR..(k + 1) * NR), &mut acc[..]);
    } else {
        microkernel_packed::<FMA, MR>(a, b, &mut acc);
    }
    for (row, &p) in acc.iter().zip(out_rows) {
        if let Some(Ok(dst)) = acc_buf
            .get_mut(p * lanes + col..p * lanes + col + NR)
            .map(<&mut [f32; NR]>::try_from)
        {
            *dst = *row;
        }
    }
}

//! Tap-by-tap convolution for small grids (the E3CNN's 4³ level; see
//! [`super::TAPWISE_MAX_SIDE`] for where it is the default).
//!
//! On a 4³ grid a 5³ kernel reads the zero padding in 66% of its (tap,
//! position) pairs, on 8³ in 39%, and the strip-based paths of
//! [`super::PackedConv`] multiply those zeros: a strip of 32 positions almost
//! always holds one position that needs every tap. Here the GEMM runs once
//! per tap over only the output positions whose input lies inside the grid:
//!
//! `out[o, p] += Σ_i W[o, i, t] · x[i, p + d_t]` for `p ∈ P_t`,
//!
//! with M = the positions of `P_t` (tiles of 12/8/4 rows), N = output
//! channels (lanes of [`NR`], grouped within the irreps' parity classes so
//! the zero blocks are skipped as in the strip path), K = the group's input
//! channel range. The accumulators live channels-last (`[position][lane]`),
//! so a tile's rows are contiguous vectors; every pair issued is a real one.

use rayon::prelude::*;

use super::ConvSpec;
use super::microkernel::{
    Epilogue, Isa, NR, check_io, isa_dispatch, order_by, tile_heights, tile_packed, weight_at,
    with_mr,
};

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
    /// `x_start[x]`: the first row whose output lies on plane `x` or later
    /// (rows are in row-major order), `dims[0] + 1` entries.
    x_start: Vec<usize>,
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
    /// `tiles[m]`: the register-tile heights that cover `m` rows.
    tiles: Vec<Vec<usize>>,
    /// Per output channel, its lane column in the accumulators.
    lane_of: Vec<usize>,
    bias: Vec<f32>,
    isa: Isa,
    macs_issued: usize,
}

/// Scratch of one worker thread: the packed A tiles of one tap and the
/// accumulators (`[position][lane]`) of the thread's output planes.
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
}

impl TapConv {
    /// The spec's convolution planned for inputs of `dims`; the input
    /// channels are visited in the strip path's order (by input class).
    pub fn new(spec: &ConvSpec<'_>, dims: [usize; 3]) -> Self {
        let ConvSpec {
            c_out,
            c_in,
            k,
            classes,
            ..
        } = *spec;
        let all_taps = k * k * k;
        assert_eq!(spec.weight.len(), c_out * c_in * all_taps, "weight size");
        let in_order: Vec<usize> =
            classes.map_or_else(|| (0..c_in).collect(), |(ki, _)| order_by(ki));
        let w = weight_at(spec);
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
        let n: usize = dims.iter().product();
        let tiles: Vec<Vec<usize>> = (0..=n).map(tile_heights).collect();
        let mut lane_of = vec![0; c_out];
        for (gi, g) in groups.iter().enumerate() {
            for (l, &o) in g.chans.iter().enumerate() {
                lane_of[o] = gi * NR + l;
            }
        }
        let macs_issued = groups
            .iter()
            .map(|g| {
                taps.iter()
                    .zip(&g.tap_live)
                    .filter(|(_, l)| **l)
                    .map(|(r, _)| tiles[r.out.len()].iter().sum::<usize>())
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
            lane_of,
            groups,
            taps,
            tiles,
            bias: spec.bias_or_zero(),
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
        check_io(parts, out, n, self.c_in, self.c_out);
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
        // Each thread owns a contiguous range of output planes (as the
        // strip path splits): equal work, and each packs only its own rows.
        let n_threads = rayon::current_num_threads().clamp(1, self.dims[0]);
        if scratch.threads.len() < n_threads {
            scratch.threads.resize_with(n_threads, TapThread::default);
        }
        let x_n = self.dims[0];
        let xcat = &scratch.xcat[..];
        scratch.threads[..n_threads]
            .par_iter_mut()
            .enumerate()
            .for_each(|(t, ts)| {
                let planes = (x_n * t / n_threads, x_n * (t + 1) / n_threads);
                run_thread(self, planes, xcat, n, ts);
            });
        let threads = &scratch.threads[..n_threads];
        let plane = n / x_n;
        let lanes = self.groups.len() * NR;
        out.par_chunks_mut(n).enumerate().for_each(|(o, row)| {
            let bias = self.bias[o];
            let col = self.lane_of[o];
            for (t, ts) in threads.iter().enumerate() {
                let p0 = x_n * t / n_threads * plane;
                let p1 = x_n * (t + 1) / n_threads * plane;
                for (p, d) in row[p0..p1].iter_mut().enumerate() {
                    *d = epi.apply(o, ts.acc[p * lanes + col] + bias);
                }
            }
        });
    }
}

isa_dispatch!(
    fn run_thread(
        c: &TapConv,
        planes: (usize, usize),
        xcat: &[f32],
        n: usize,
        ts: &mut TapThread,
    ) isa c.isa => run_thread_body
);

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

/// The output positions whose input `p + d` lies inside `dims`, row-major.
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
    let plane = dims[1] * dims[2];
    rows.x_start = (0..=dims[0])
        .map(|x| rows.out.partition_point(|&p| p < x * plane))
        .collect();
    rows
}

#[inline(always)]
fn run_thread_body<const ISA: u8>(
    c: &TapConv,
    (x0, x1): (usize, usize),
    xcat: &[f32],
    n: usize,
    ts: &mut TapThread,
) {
    let groups = &c.groups[..];
    let lanes = groups.len() * NR;
    let plane = n / c.dims[0];
    let p0 = x0 * plane;
    ts.acc.clear();
    ts.acc.resize((x1 - x0) * plane * lanes, 0.0);
    if groups.is_empty() || x1 <= x0 {
        return;
    }
    // The input range any group reads.
    let lo = groups.iter().map(|g| g.ci0).min().unwrap_or(0);
    let hi = groups.iter().map(|g| g.ci1).max().unwrap_or(0);
    let kr = hi - lo;
    for (ti, rows) in c.taps.iter().enumerate() {
        // This thread's rows of the tap: those on its planes.
        let (ra, rb) = (rows.x_start[x0], rows.x_start[x1]);
        let tiles = &c.tiles[rb - ra];
        // A for every tile of this tap, then group by group over the tiles:
        // a group's weights for the tap (K × NR) stay in L1 across its
        // tiles, and the packed A (tiles × K × MR) streams from L2.
        let rows_padded: usize = tiles.iter().sum();
        if ts.apack.len() < rows_padded * kr {
            ts.apack.resize(rows_padded * kr, 0.0);
        }
        let mut at = 0;
        let mut r0 = ra;
        for &mr in tiles {
            let real = mr.min(rb - r0);
            let a = &mut ts.apack[at..at + kr * mr];
            for (pos, ak) in (lo..hi).zip(a.chunks_exact_mut(mr)) {
                let ch = &xcat[pos * n..(pos + 1) * n];
                for (r, v) in ak.iter_mut().enumerate() {
                    *v = if r < real { ch[rows.src[r0 + r]] } else { 0.0 };
                }
            }
            at += kr * mr;
            r0 += real;
        }
        for (gl, g) in groups.iter().enumerate() {
            if !g.tap_live[ti] || g.ci1 == g.ci0 {
                continue;
            }
            let kk = g.ci1 - g.ci0;
            let b = &g.w[ti * kk * NR..(ti + 1) * kk * NR];
            let col = gl * NR;
            let mut at = 0;
            let mut r0 = ra;
            for &mr in tiles {
                let real = mr.min(rb - r0);
                let out_rows = &rows.out[r0..r0 + real];
                let a = &ts.apack[at + (g.ci0 - lo) * mr..at + (g.ci1 - lo) * mr];
                let acc = &mut ts.acc[..];
                with_mr!(mr, MR => tile::<ISA, MR>(a, b, acc, out_rows, p0, lanes, col));
                at += kr * mr;
                r0 += real;
            }
        }
    }
}

/// One register tile: output positions `out_rows` (≤ MR; accumulator row
/// `p - p0`), lanes `col..col + NR`, plus `a · b`.
#[inline(always)]
fn tile<const ISA: u8, const MR: usize>(
    a: &[f32],
    b: &[f32],
    acc_buf: &mut [f32],
    out_rows: &[usize],
    p0: usize,
    lanes: usize,
    col: usize,
) {
    let mut acc = [[0.0f32; NR]; MR];
    for (row, &p) in acc.iter_mut().zip(out_rows) {
        let p = p - p0;
        if let Some(Ok(src)) = acc_buf
            .get(p * lanes + col..p * lanes + col + NR)
            .map(<&[f32; NR]>::try_from)
        {
            *row = *src;
        }
    }
    tile_packed::<ISA, MR>(a, b, &mut acc);
    for (row, &p) in acc.iter().zip(out_rows) {
        let p = p - p0;
        if let Some(Ok(dst)) = acc_buf
            .get_mut(p * lanes + col..p * lanes + col + NR)
            .map(<&mut [f32; NR]>::try_from)
        {
            *dst = *row;
        }
    }
}

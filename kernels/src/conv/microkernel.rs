//! What every CPU convolution algorithm shares: the instruction-set choice
//! and its one dispatch ([`isa_dispatch!`]), the register tiles (`MR` rows
//! of output channels × [`NR`] lanes, fed from packed or strided rows of B),
//! the epilogue, the class-aligned row groups that map output channels onto
//! tiles ([`RowPlan`]), the zero-padded input copy, and the split of the
//! output planes between threads.
//!
//! The tile's memory layout is the same on every instruction set; how it is
//! walked is not. AVX-512 holds a whole 12 × 32 tile in its 32 zmm
//! registers. AVX2 has 16 ymm registers, a quarter of the bits, so it walks
//! the same tile as sub-tiles of 6 × 16 (12 accumulators, 2 B vectors and a
//! broadcast) or 4 × 16: the whole tile in registers would spill on every
//! step of k.

use ndarray::{ArrayViewMut2, Axis};
use rayon::prelude::*;

use super::ConvSpec;

/// Columns (output positions) of the register tile.
pub const NR: usize = 32;
/// Extra zeros after the padded input, so the last strips may read past it.
pub(crate) const SLACK: usize = 2 * NR;

/// The microkernels' `const ISA: u8` parameter: which instruction set a
/// body was compiled for ([`isa_dispatch!`] picks it).
pub(crate) const ISA_GENERIC: u8 = 0;
pub(crate) const ISA_AVX2: u8 = 1;
pub(crate) const ISA_AVX512: u8 = 2;

/// Which instruction set the microkernel was compiled for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    Avx512,
    Avx2,
    Generic,
}

impl Isa {
    /// The widest instruction set this CPU runs, capped by the environment
    /// variable `E3POSE_CPU_ISA` (`avx2` or `generic`), so that the paths
    /// of a laptop without AVX-512 can be measured and tested on one with it.
    /// A cap above what the CPU has, or any other value, changes nothing.
    pub fn detect() -> Self {
        let best = Self::supported();
        match std::env::var("E3POSE_CPU_ISA").as_deref() {
            Ok("generic") => Isa::Generic,
            Ok("avx2") if best == Isa::Avx512 => Isa::Avx2,
            _ => best,
        }
    }

    /// The widest instruction set this CPU runs.
    pub fn supported() -> Self {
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

/// Defines `fn $name(args…)` that runs `$body::<ISA_AVX512>(args…)` or
/// `$body::<ISA_AVX2>(args…)`, compiled for that instruction set (with FMA),
/// when the instruction set `$isa` asks for it and this CPU has it, and the
/// portable `$body::<ISA_GENERIC>(args…)` (no fused multiply-add) otherwise.
/// `$body` should be `#[inline(always)]`, so that
/// it is compiled into each wrapper with the wrapper's target features.
/// The one place the CPU backend uses `unsafe`.
macro_rules! isa_dispatch {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?)
        isa $isa:expr => $body:ident) => {
        $(#[$meta])*
        #[allow(unsafe_code)]
        $vis fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f,avx2,fma")]
            fn avx512($($arg: $ty),*) {
                $body::<{ $crate::conv::microkernel::ISA_AVX512 }>($($arg),*)
            }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            fn avx2($($arg: $ty),*) {
                $body::<{ $crate::conv::microkernel::ISA_AVX2 }>($($arg),*)
            }
            match $isa {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: `avx512` is only entered after runtime detection
                // of avx512f and fma on this CPU; it is otherwise safe code.
                $crate::conv::Isa::Avx512
                    if std::is_x86_feature_detected!("avx512f")
                        && std::is_x86_feature_detected!("fma") =>
                unsafe { avx512($($arg),*) },
                #[cfg(target_arch = "x86_64")]
                // SAFETY: as above, for avx2 and fma.
                $crate::conv::Isa::Avx2
                    if std::is_x86_feature_detected!("avx2")
                        && std::is_x86_feature_detected!("fma") =>
                unsafe { avx2($($arg),*) },
                _ => $body::<{ $crate::conv::microkernel::ISA_GENERIC }>($($arg),*),
            }
        }
    };
}
pub(crate) use isa_dispatch;

/// Runs `$e` with the const `$MR` set to a row group's tile height `$mr`
/// (4, 8, or 12 for anything else), so the register tile is sized at
/// compile time.
macro_rules! with_mr {
    ($mr:expr, $MR:ident => $e:expr) => {
        match $mr {
            4 => {
                const $MR: usize = 4;
                $e
            }
            8 => {
                const $MR: usize = 8;
                $e
            }
            _ => {
                const $MR: usize = 12;
                $e
            }
        }
    };
}
pub(crate) use with_mr;

/// What happens to a conv's results as they leave the register tile:
/// `y = (act(conv + bias))·scale[o] + shift[o]`, with `act` an ELU of
/// `alpha` when given and the per-channel affine (a U-Net block's folded
/// BatchNorm) when given. One pass over memory instead of three.
#[derive(Debug, Clone, Copy, Default)]
pub struct Epilogue<'a> {
    pub elu: Option<f32>,
    pub affine: Option<(&'a [f32], &'a [f32])>,
}

impl Epilogue<'_> {
    /// The epilogue applied to an already-biased value of channel `o`.
    #[inline(always)]
    pub fn apply(&self, o: usize, v: f32) -> f32 {
        let v = match self.elu {
            Some(a) if v <= 0.0 => a * (crate::ops::fast_exp(v) - 1.0),
            _ => v,
        };
        match self.affine {
            Some((scale, shift)) => v * scale[o] + shift[o],
            None => v,
        }
    }

    /// Whether it changes anything.
    pub fn is_identity(&self) -> bool {
        self.elu.is_none() && self.affine.is_none()
    }
}

/// `c[j] += a · b[j]` over one lane vector, fused unless the body is the
/// portable one.
#[inline(always)]
pub(crate) fn fma_lanes<const ISA: u8, const N: usize>(c: &mut [f32; N], a: f32, b: &[f32; N]) {
    for j in 0..N {
        c[j] = if ISA != ISA_GENERIC {
            a.mul_add(b[j], c[j])
        } else {
            c[j] + a * b[j]
        };
    }
}

/// Register tile over packed B: `acc[r][j] += Σ_k a[k][r] · b[k][j]`.
#[inline(always)]
fn microkernel_packed<const ISA: u8, const MR: usize>(
    a: &[f32],
    b: &[f32],
    acc: &mut [[f32; NR]; MR],
) {
    let mut c = *acc;
    for (ak, bk) in a.chunks_exact(MR).zip(b.chunks_exact(NR)) {
        let Ok(bk) = <&[f32; NR]>::try_from(bk) else {
            continue;
        };
        for r in 0..MR {
            fma_lanes::<ISA, NR>(&mut c[r], ak[r], bk);
        }
    }
    *acc = c;
}

/// Register tile straight from a strided source: row `k` of B is
/// `src[koff[k] + q0 ..][..NR]`.
#[inline(always)]
fn microkernel_direct<const ISA: u8, const MR: usize>(
    a: &[f32],
    src: &[f32],
    koff: &[usize],
    q0: usize,
    acc: &mut [[f32; NR]; MR],
) {
    let mut c = *acc;
    for (ak, &off) in a.chunks_exact(MR).zip(koff) {
        let s = off + q0;
        let Some(Ok(bk)) = src.get(s..s + NR).map(<&[f32; NR]>::try_from) else {
            continue;
        };
        for r in 0..MR {
            fma_lanes::<ISA, NR>(&mut c[r], ak[r], bk);
        }
    }
    *acc = c;
}

/// The 8-row tile, written as two 4-row halves: LLVM keeps that in
/// registers (16 zmm accumulators), while a plain 8-row array it spills.
/// `row(k)` gives row `k` of B.
#[inline(always)]
fn microkernel8<'b, const ISA: u8>(
    a: &[f32],
    row: impl Fn(usize) -> Option<&'b [f32]>,
    acc: &mut [[f32; NR]],
) {
    let (lo, hi) = acc.split_at_mut(4);
    let (Ok(lo), Ok(hi)) = (
        <&mut [[f32; NR]; 4]>::try_from(lo),
        <&mut [[f32; NR]; 4]>::try_from(hi),
    ) else {
        return;
    };
    let mut c0 = *lo;
    let mut c1 = *hi;
    for (k, ak) in a.chunks_exact(8).enumerate() {
        let Some(Ok(bk)) = row(k).map(<&[f32; NR]>::try_from) else {
            continue;
        };
        for r in 0..4 {
            fma_lanes::<ISA, NR>(&mut c0[r], ak[r], bk);
        }
        for r in 0..4 {
            fma_lanes::<ISA, NR>(&mut c1[r], ak[4 + r], bk);
        }
    }
    *lo = c0;
    *hi = c1;
}

/// Lanes of an AVX2 sub-tile: two ymm vectors.
const NR_AVX2: usize = 16;

/// `acc[R0 + r][L0 ..][..16] += Σ_k a[k][R0 + r] · row(k)[L0 ..][..16]` for
/// `R` rows: one AVX2 sub-tile, its `2R` accumulators in registers for the
/// whole walk along k. The offsets are constants so that every index into
/// `acc` is one: with a run-time offset LLVM works on `acc` in memory, a
/// load and a store around every multiply-add.
#[inline(always)]
fn subtile_avx2<'b, const MR: usize, const R: usize, const R0: usize, const L0: usize>(
    a: &[f32],
    row: &impl Fn(usize) -> Option<&'b [f32]>,
    acc: &mut [[f32; NR]; MR],
) {
    let mut c = [[0.0f32; NR_AVX2]; R];
    for r in 0..R {
        c[r].copy_from_slice(&acc[R0 + r][L0..L0 + NR_AVX2]);
    }
    for (k, ak) in a.chunks_exact(MR).enumerate() {
        let Some(Ok(bk)) = row(k)
            .and_then(|b| b.get(L0..L0 + NR_AVX2))
            .map(<&[f32; NR_AVX2]>::try_from)
        else {
            continue;
        };
        for r in 0..R {
            fma_lanes::<ISA_AVX2, NR_AVX2>(&mut c[r], ak[R0 + r], bk);
        }
    }
    for r in 0..R {
        acc[R0 + r][L0..L0 + NR_AVX2].copy_from_slice(&c[r]);
    }
}

/// An `MR`-row tile on AVX2, walked as 6 × 16 sub-tiles (12 rows) or
/// 4 × 16 ones (8 and 4 rows).
#[inline(always)]
fn subtiles_avx2<'b, const MR: usize>(
    a: &[f32],
    row: impl Fn(usize) -> Option<&'b [f32]>,
    acc: &mut [[f32; NR]; MR],
) {
    const H: usize = NR_AVX2;
    // Tile heights come from `with_mr!` (4, 8, 12); any other would leave
    // rows unwalked, so it does not compile.
    const { assert!(MR == 4 || MR == 8 || MR == 12) };
    // The caller's tile is an array LLVM would otherwise split into 2·MR
    // values kept live across all four walks, more than 16 registers hold
    // (it then spills inside the k loop). Behind the barrier it stays in
    // memory, read and written once per sub-tile, outside the k loop.
    let acc = std::hint::black_box(acc);
    match MR {
        12 => {
            subtile_avx2::<MR, 6, 0, 0>(a, &row, acc);
            subtile_avx2::<MR, 6, 6, 0>(a, &row, acc);
            subtile_avx2::<MR, 6, 0, H>(a, &row, acc);
            subtile_avx2::<MR, 6, 6, H>(a, &row, acc);
        }
        8 => {
            subtile_avx2::<MR, 4, 0, 0>(a, &row, acc);
            subtile_avx2::<MR, 4, 4, 0>(a, &row, acc);
            subtile_avx2::<MR, 4, 0, H>(a, &row, acc);
            subtile_avx2::<MR, 4, 4, H>(a, &row, acc);
        }
        _ => {
            subtile_avx2::<MR, 4, 0, 0>(a, &row, acc);
            subtile_avx2::<MR, 4, 0, H>(a, &row, acc);
        }
    }
}

/// `acc += a · B` for an `MR`-row tile, B packed (`b[k][NR]`).
#[inline(always)]
pub(crate) fn tile_packed<const ISA: u8, const MR: usize>(
    a: &[f32],
    b: &[f32],
    acc: &mut [[f32; NR]; MR],
) {
    if ISA == ISA_AVX2 {
        subtiles_avx2::<MR>(a, |k| b.get(k * NR..(k + 1) * NR), acc);
    } else if MR == 8 {
        microkernel8::<ISA>(a, |k| b.get(k * NR..(k + 1) * NR), &mut acc[..]);
    } else {
        microkernel_packed::<ISA, MR>(a, b, acc);
    }
}

/// `acc += a · B` for an `MR`-row tile, row `k` of B at `src[koff[k] + q0..]`.
#[inline(always)]
pub(crate) fn tile_direct<const ISA: u8, const MR: usize>(
    a: &[f32],
    src: &[f32],
    koff: &[usize],
    q0: usize,
    acc: &mut [[f32; NR]; MR],
) {
    let row = |k: usize| koff.get(k).and_then(|&o| src.get(o + q0..o + q0 + NR));
    if ISA == ISA_AVX2 {
        subtiles_avx2::<MR>(a, row, acc);
    } else if MR == 8 {
        microkernel8::<ISA>(a, row, &mut acc[..]);
    } else {
        microkernel_direct::<ISA, MR>(a, src, koff, q0, acc);
    }
}

/// Splits `n` rows of one class into tiles of 12, 8 and 4 rows, the
/// cheapest way counting padding rows: relative cost per row 1.0 (12-row
/// tile), 1.05 (8), 1.2 (4: B is loaded once per 4 rows).
pub(crate) fn tile_heights(n: usize) -> Vec<usize> {
    const TILES: [(usize, f64); 3] = [(12, 1.0), (8, 1.05), (4, 1.2)];
    // best[m]: cheapest cost to cover m rows, and the tile that starts it.
    let mut best = vec![(0.0f64, 0usize); n + 1];
    for m in 1..=n {
        best[m] = TILES
            .iter()
            .map(|&(h, c)| (h as f64 * c + best[m.saturating_sub(h)].0, h))
            .min_by(|x, y| x.0.total_cmp(&y.0))
            .unwrap_or((0.0, 12));
    }
    let mut out = Vec::new();
    let mut m = n;
    while m > 0 {
        let h = best[m].1;
        out.push(h);
        m = m.saturating_sub(h);
    }
    out
}

/// Panics unless `parts` hold `c_in` whole channels of `n` voxels and `out`
/// holds `c_out` (a network wiring bug, never input data: shapes are checked
/// at bundle load).
pub(crate) fn check_io(parts: &[&[f32]], out: &[f32], n: usize, c_in: usize, c_out: usize) {
    let x_len: usize = parts.iter().map(|x| x.len()).sum();
    assert_eq!(x_len, c_in * n, "conv input size");
    assert!(
        n == 0 || parts.iter().all(|x| x.len() % n == 0),
        "conv input parts must hold whole channels"
    );
    assert_eq!(out.len(), c_out * n, "conv output size");
}

/// `W[o, i, t]` of the spec's kernel with its `centre` added to the centre
/// tap (in f32).
pub(crate) fn weight_at<'a>(spec: &ConvSpec<'a>) -> impl Fn(usize, usize, usize) -> f32 + 'a {
    let ConvSpec {
        weight,
        centre,
        c_in,
        k,
        ..
    } = *spec;
    let all_taps = k * k * k;
    let centre_tap = spec.centre_tap();
    move |o, i, t| {
        let v = weight[(o * c_in + i) * all_taps + t];
        match centre {
            Some(c) if t == centre_tap => v + c[o * c_in + i],
            _ => v,
        }
    }
}

/// Stable order of indices `0..keys.len()` by key.
pub(crate) fn order_by(keys: &[u8]) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..keys.len()).collect();
    idx.sort_by_key(|&i| keys[i]);
    idx
}

/// One group of output channels computed by one register tile.
#[derive(Debug, Clone)]
pub(crate) struct RowGroup {
    /// Range of input channels, in `in_order` positions, with a non-zero weight.
    pub ci0: usize,
    pub ci1: usize,
    /// Tile height (4, 8 or 12) and first row of the group in the C tile.
    pub mr: usize,
    pub row0: usize,
    /// Output channel of each real row (at most `mr`).
    pub chans: Vec<usize>,
}

/// How a conv's output channels map onto register tiles, shared by the
/// strip and Winograd paths: input channels visited in `in_order` (by
/// class), output channels grouped within a class into tiles of 12/8/4 rows,
/// each group reading only the input range where its weights are non-zero.
#[derive(Debug, Clone)]
pub(crate) struct RowPlan {
    /// Taps with a non-zero weight for some channel pair (an e3nn kernel's
    /// radial basis vanishes at the corners of the cube).
    pub live_taps: Vec<usize>,
    pub in_order: Vec<usize>,
    pub groups: Vec<RowGroup>,
    /// Rows of the C tile of one strip (Σ group heights).
    pub tile_rows: usize,
    /// Multiply-adds per output voxel the strip path issues.
    pub macs_issued: usize,
}

impl RowPlan {
    pub fn new(spec: &ConvSpec<'_>) -> Self {
        let ConvSpec {
            c_out,
            c_in,
            k,
            classes,
            ..
        } = *spec;
        let all_taps = k * k * k;
        assert_eq!(spec.weight.len(), c_out * c_in * all_taps, "weight size");
        let w = weight_at(spec);
        let mut live_taps: Vec<usize> = (0..all_taps)
            .filter(|&t| (0..c_out).any(|o| (0..c_in).any(|i| w(o, i, t) != 0.0)))
            .collect();
        if live_taps.is_empty() {
            live_taps.push(spec.centre_tap());
        }
        let taps = live_taps.len();
        let (in_order, out_order) = match classes {
            Some((ki, ko)) => (order_by(ki), order_by(ko)),
            None => ((0..c_in).collect(), (0..c_out).collect()),
        };
        // Groups never straddle two classes (their input ranges differ);
        // within a class, tiles of 12 rows plus 4-row tiles for the rest.
        let out_keys: Vec<u8> = match classes {
            Some((_, ko)) => out_order.iter().map(|&o| ko[o]).collect(),
            None => vec![0; c_out],
        };
        let mut groups = Vec::new();
        let mut macs_issued = 0;
        let mut tile_rows = 0;
        let mut start = 0;
        while start < c_out {
            let mut end = start;
            while end < c_out && out_keys[end] == out_keys[start] {
                end += 1;
            }
            let mut at = start;
            for mr in tile_heights(end - start) {
                let rows: Vec<usize> = out_order[at..(at + mr).min(end)].to_vec();
                at += rows.len();
                let nonzero = |pos: usize| {
                    let i = in_order[pos];
                    rows.iter()
                        .any(|&o| live_taps.iter().any(|&t| w(o, i, t) != 0.0))
                };
                let ci0 = (0..c_in).find(|&p| nonzero(p)).unwrap_or(0);
                let ci1 = (0..c_in).rev().find(|&p| nonzero(p)).map_or(0, |p| p + 1);
                let ci1 = ci1.max(ci0);
                macs_issued += (ci1 - ci0) * taps * rows.len();
                groups.push(RowGroup {
                    ci0,
                    ci1,
                    mr,
                    row0: tile_rows,
                    chans: rows,
                });
                tile_rows += mr;
            }
            start = end;
        }
        Self {
            live_taps,
            in_order,
            groups,
            tile_rows,
            macs_issued,
        }
    }
}

/// Copies the channels of `parts` (one tensor, or the operands of a
/// channel concatenation, in order) into `dst` with `p` zeros on every side
/// of each channel's grid, plus the zeroed slack the strips may read.
pub fn pad_into(parts: &[&[f32]], dims: [usize; 3], p: usize, dst: &mut Vec<f32>) {
    let pd = dims.map(|d| d + 2 * p);
    let vp = pd[0] * pd[1] * pd[2];
    let n = dims[0] * dims[1] * dims[2];
    if n == 0 {
        return;
    }
    let c: usize = parts.iter().map(|x| x.len() / n).sum();
    if dst.len() < c * vp + SLACK {
        dst.resize(c * vp + SLACK, 0.0);
    }
    // Only the slack is cleared here: the buffer is sized for the network's
    // largest conv, and clearing all of it on every call was a full-buffer
    // memset on one thread even for the smallest conv.
    dst[c * vp..c * vp + SLACK].fill(0.0);
    let mut rest = &mut dst[..c * vp];
    for x in parts {
        let (mine, tail) = rest.split_at_mut(x.len() / n * vp);
        rest = tail;
        mine.par_chunks_mut(vp)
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
}

/// Runs `f(u0, u1, part, scratch)` on every thread, each owning the
/// contiguous units `u0..u1` of `units` along x (planes, or tile rows of
/// `unit_len` outputs each) and their columns `part` of `out`
/// (`[c_out][n]`), with a per-thread scratch from `threads`.
pub(crate) fn par_planes<T: Default + Send>(
    out: &mut [f32],
    c_out: usize,
    units: usize,
    unit_len: usize,
    threads: &mut Vec<T>,
    f: impl Fn(usize, usize, ArrayViewMut2<'_, f32>, &mut T) + Sync + Send,
) {
    let n = units * unit_len;
    let n_threads = rayon::current_num_threads().clamp(1, units.max(1));
    if threads.len() < n_threads {
        threads.resize_with(n_threads, T::default);
    }
    let mut parts = Vec::with_capacity(n_threads);
    let mut view =
        ArrayViewMut2::from_shape((c_out, n), out).expect("output shape checked by check_io");
    let mut u0 = 0;
    for t in 0..n_threads {
        let u1 = units * (t + 1) / n_threads;
        let (head, tail) = view.split_at(Axis(1), (u1 - u0) * unit_len);
        parts.push((u0, u1, head));
        view = tail;
        u0 = u1;
    }
    parts
        .into_par_iter()
        .zip(threads.par_iter_mut())
        .for_each(|((u0, u1, part), ts)| f(u0, u1, part, ts));
}

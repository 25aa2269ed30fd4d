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

/// Columns (output positions) of the register tile.
pub const NR: usize = 32;
/// Strips (of `NR` positions) that share one pass over the weights.
const BLOCK: usize = 8;
/// Extra zeros after the padded input, so the last strips may read past it.
const SLACK: usize = 2 * NR;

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

/// How the microkernel reads the input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Straight from the zero-padded input: a strip is `NR` consecutive
    /// positions of the padded grid (some fall in the padding and are
    /// dropped). No copy; best for large planes.
    Direct,
    /// Through a packed im2col strip of `NR` real output positions; best for
    /// small planes, where the padding would waste too much.
    Packed,
}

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
}

#[derive(Debug, Clone)]
struct Group {
    /// Range of input channels, in `in_order` positions, with a non-zero weight.
    ci0: usize,
    ci1: usize,
    /// Tile height (4 or 12) and first row of the group in the C tile.
    mr: usize,
    row0: usize,
    /// Output channel of each real row (at most `mr`).
    chans: Vec<usize>,
    /// Packed weights: `[(ci1 - ci0) * taps][mr]`.
    a: Vec<f32>,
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

/// A convolution with its weights packed for the microkernel.
#[derive(Debug, Clone)]
pub struct PackedConv {
    c_in: usize,
    c_out: usize,
    k: usize,
    /// Taps with a non-zero weight for some channel pair (an e3nn kernel's
    /// radial basis vanishes at the corners of the cube); only these are run.
    live_taps: Vec<usize>,
    /// `live_taps.len()`: the K extent of one input channel.
    taps: usize,
    in_order: Vec<usize>,
    groups: Vec<Group>,
    /// Rows of the C tile of one strip (Σ group heights).
    tile_rows: usize,
    bias: Vec<f32>,
    chunk_ch: usize,
    isa: Isa,
    mode: Option<Mode>,
    /// Multiply-adds per output voxel actually issued, and the dense count.
    macs_issued: usize,
    macs_dense: usize,
}

/// One strip: `NR` columns starting at `q0` (padded-grid index in direct
/// mode, padded base of column 0 unused in packed mode), written out by `runs`.
#[derive(Debug, Clone, Copy, Default)]
struct Strip {
    q0: usize,
    run0: usize,
    run1: usize,
}

/// Columns `j..j+len` of a strip go to output positions `out..out+len`
/// (relative to the thread's part); `src` is the padded-grid base of column `j`.
#[derive(Debug, Clone, Copy, Default)]
struct Run {
    j: usize,
    out: usize,
    src: usize,
    len: usize,
}

/// Scratch memory of one worker thread.
#[derive(Debug, Default, Clone)]
struct ThreadScratch {
    bpack: Vec<f32>,
    ctile: Vec<f32>,
    strips: Vec<Strip>,
    runs: Vec<Run>,
}

/// Scratch memory for convolutions, owned by a network and reused.
#[derive(Debug, Default, Clone)]
pub struct ConvScratch {
    xpad: Vec<f32>,
    threads: Vec<ThreadScratch>,
    tap_off: Vec<usize>,
    koff: Vec<usize>,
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

/// `W[o, i, t]` of a `[c_out, c_in, k³]` kernel with `centre` (`[c_out, c_in]`,
/// e.g. a self-connection) added to the centre tap.
pub(crate) fn weight_at<'a>(
    weight: &'a [f32],
    centre: Option<&'a [f32]>,
    c_in: usize,
    k: usize,
) -> impl Fn(usize, usize, usize) -> f32 + 'a {
    let all_taps = k * k * k;
    let centre_tap = (k / 2) * k * k + (k / 2) * k + k / 2;
    move |o, i, t| {
        let v = weight[(o * c_in + i) * all_taps + t];
        match centre {
            Some(c) if t == centre_tap => v + c[o * c_in + i],
            _ => v,
        }
    }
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
        let all_taps = k * k * k;
        assert_eq!(weight.len(), c_out * c_in * all_taps, "weight size");
        let centre_tap = (k / 2) * k * k + (k / 2) * k + k / 2;
        let w = weight_at(weight, centre, c_in, k);
        let mut live_taps: Vec<usize> = (0..all_taps)
            .filter(|&t| (0..c_out).any(|o| (0..c_in).any(|i| w(o, i, t) != 0.0)))
            .collect();
        if live_taps.is_empty() {
            live_taps.push(centre_tap);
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
                let mut a = vec![0.0f32; (ci1 - ci0) * taps * mr];
                for pos in ci0..ci1 {
                    let i = in_order[pos];
                    for (ti, &t) in live_taps.iter().enumerate() {
                        for (r, &o) in rows.iter().enumerate() {
                            a[((pos - ci0) * taps + ti) * mr + r] = w(o, i, t);
                        }
                    }
                }
                macs_issued += (ci1 - ci0) * taps * rows.len();
                groups.push(Group {
                    ci0,
                    ci1,
                    mr,
                    row0: tile_rows,
                    chans: rows,
                    a,
                });
                tile_rows += mr;
            }
            start = end;
        }
        let bias = bias.map_or_else(|| vec![0.0; c_out], <[f32]>::to_vec);
        Self {
            c_in,
            c_out,
            k,
            live_taps,
            taps,
            in_order,
            groups,
            tile_rows,
            bias,
            chunk_ch: (512 / taps).max(1),
            isa: Isa::detect(),
            mode: None,
            macs_issued,
            macs_dense: c_out * c_in * all_taps,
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

    /// Taps the direct path runs (those with a non-zero weight), of `k³`.
    pub fn live_taps(&self) -> usize {
        self.taps
    }

    /// The input channel visited at each K position.
    pub fn in_order(&self) -> &[usize] {
        &self.in_order
    }

    /// The row groups: `(ci0, ci1, tile height, first tile row, output channels)`.
    pub fn group_plan(&self) -> crate::winograd::GroupPlan {
        self.groups
            .iter()
            .map(|g| (g.ci0, g.ci1, g.mr, g.row0, g.chans.clone()))
            .collect()
    }

    /// Kernel side.
    pub fn kernel_size(&self) -> usize {
        self.k
    }

    /// Forces an instruction set (tests compare them).
    pub fn with_isa(mut self, isa: Isa) -> Self {
        self.isa = isa;
        self
    }

    /// Forces a mode (tests compare them); by default it is chosen per call.
    pub fn with_mode(mut self, mode: Mode) -> Self {
        self.mode = Some(mode);
        self
    }

    /// The mode a call on `dims` uses: direct unless the padded plane wastes
    /// more than packing costs.
    pub fn mode_for(&self, dims: [usize; 3]) -> Mode {
        if let Some(m) = self.mode {
            return m;
        }
        let (y, z) = (dims[1], dims[2]);
        let zp = z + 2 * (self.k / 2);
        let plane = (y - 1) * zp + z;
        let direct = if z.is_multiple_of(NR) {
            1.0
        } else {
            (plane.div_ceil(NR) * NR) as f64 / (y * z) as f64
        };
        // Measured on the E3CNN and U-Net shapes: packing costs ~40% whatever
        // the row count (the copy, and B leaving L1 between groups).
        let packed = 1.4;
        if direct <= packed {
            Mode::Direct
        } else {
            Mode::Packed
        }
    }

    /// `out[o, p] = bias[o] + Σ_i Σ_tap W[o, i, tap] · x[i, p + tap − k/2]`, zero padding.
    pub fn forward(&self, x: &[f32], dims: [usize; 3], out: &mut [f32], scratch: &mut ConvScratch) {
        self.forward_elu(x, dims, out, scratch, None);
    }

    /// [`Self::forward`] followed by an ELU with `alpha` when given, applied
    /// as the results leave the register tile (one pass over memory saved).
    pub fn forward_elu(
        &self,
        x: &[f32],
        dims: [usize; 3],
        out: &mut [f32],
        scratch: &mut ConvScratch,
        elu: Option<f32>,
    ) {
        self.forward_parts(&[x], dims, out, scratch, Epilogue { elu, affine: None });
    }

    /// [`Self::forward_elu`] on the channel concatenation of `parts`, which
    /// is never materialised: the parts are padded straight into the scratch.
    pub fn forward_parts(
        &self,
        parts: &[&[f32]],
        dims: [usize; 3],
        out: &mut [f32],
        scratch: &mut ConvScratch,
        epi: Epilogue<'_>,
    ) {
        let n: usize = dims.iter().product();
        check_io(parts, out, n, self.c_in, self.c_out);
        if n == 0 {
            return;
        }
        let mode = self.mode_for(dims);
        let p = self.k / 2;
        let pd = dims.map(|d| d + 2 * p);
        let vp = pd[0] * pd[1] * pd[2];
        pad_into(parts, dims, p, &mut scratch.xpad);
        scratch.tap_off.clear();
        let k = self.k;
        for &t in &self.live_taps {
            let (a, c, e) = (t / (k * k), (t / k) % k, t % k);
            scratch.tap_off.push((a * pd[1] + c) * pd[2] + e);
        }
        scratch.koff.clear();
        for &ch in &self.in_order {
            for &t in &scratch.tap_off {
                scratch.koff.push(ch * vp + t);
            }
        }
        // Each thread owns a contiguous range of x planes.
        let n_threads = rayon::current_num_threads().clamp(1, dims[0]);
        if scratch.threads.len() < n_threads {
            scratch
                .threads
                .resize_with(n_threads, ThreadScratch::default);
        }
        let plane = dims[1] * dims[2];
        let mut parts = Vec::with_capacity(n_threads);
        let mut view =
            ArrayViewMut2::from_shape((self.c_out, n), out).expect("output shape checked above");
        let mut x0 = 0;
        for t in 0..n_threads {
            let x1 = dims[0] * (t + 1) / n_threads;
            let (head, tail) = view.split_at(Axis(1), (x1 - x0) * plane);
            parts.push((x0, x1, head));
            view = tail;
            x0 = x1;
        }
        let xpad = &scratch.xpad[..];
        let koff = &scratch.koff[..];
        parts
            .into_par_iter()
            .zip(scratch.threads.par_iter_mut())
            .for_each(|((x0, x1, part), ts)| {
                ts.plan(mode, x0, x1, dims, pd);
                self.run_part(mode, part, xpad, koff, ts, epi);
            });
    }

    #[allow(unsafe_code)]
    fn run_part(
        &self,
        mode: Mode,
        part: ArrayViewMut2<'_, f32>,
        xpad: &[f32],
        koff: &[usize],
        ts: &mut ThreadScratch,
        epi: Epilogue<'_>,
    ) {
        match self.isa {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the avx512 function is only entered after runtime
            // detection of avx512f and fma on this CPU; it is otherwise safe code.
            Isa::Avx512
                if std::is_x86_feature_detected!("avx512f")
                    && std::is_x86_feature_detected!("fma") =>
            unsafe { run_part_avx512(self, mode, part, xpad, koff, ts, epi) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as above, for avx2 and fma.
            Isa::Avx2
                if std::is_x86_feature_detected!("avx2")
                    && std::is_x86_feature_detected!("fma") =>
            unsafe { run_part_avx2(self, mode, part, xpad, koff, ts, epi) },
            _ => run_part_body::<false>(self, mode, part, xpad, koff, ts, epi),
        }
    }
}

impl ThreadScratch {
    /// Lays out the strips of planes `x0..x1`.
    fn plan(&mut self, mode: Mode, x0: usize, x1: usize, dims: [usize; 3], pd: [usize; 3]) {
        self.strips.clear();
        self.runs.clear();
        let (y_n, z_n) = (dims[1], dims[2]);
        let (yp, zp) = (pd[1], pd[2]);
        match mode {
            Mode::Direct if z_n.is_multiple_of(NR) => {
                // Rows of whole strips: no strip reaches into the padding.
                for x in x0..x1 {
                    for y in 0..y_n {
                        let row = (x * yp + y) * zp;
                        for z0 in (0..z_n).step_by(NR) {
                            let run0 = self.runs.len();
                            self.runs.push(Run {
                                j: 0,
                                out: ((x - x0) * y_n + y) * z_n + z0,
                                src: row + z0,
                                len: NR,
                            });
                            self.strips.push(Strip {
                                q0: row + z0,
                                run0,
                                run1: self.runs.len(),
                            });
                        }
                    }
                }
            }
            Mode::Direct => {
                for x in x0..x1 {
                    let qs = x * yp * zp;
                    let qe = qs + (y_n - 1) * zp + z_n;
                    let mut q0 = qs;
                    while q0 < qe {
                        let q1 = (q0 + NR).min(qe);
                        let run0 = self.runs.len();
                        let mut y = (q0 - qs) / zp;
                        while y < y_n && qs + y * zp < q1 {
                            let row = qs + y * zp;
                            let (a, b) = (row.max(q0), (row + z_n).min(q1));
                            if a < b {
                                self.runs.push(Run {
                                    j: a - q0,
                                    out: ((x - x0) * y_n + y) * z_n + (a - row),
                                    src: a,
                                    len: b - a,
                                });
                            }
                            y += 1;
                        }
                        self.strips.push(Strip {
                            q0,
                            run0,
                            run1: self.runs.len(),
                        });
                        q0 = q1;
                    }
                }
            }
            Mode::Packed => {
                let np = (x1 - x0) * y_n * z_n;
                let mut s = 0;
                while s < np {
                    let nr = NR.min(np - s);
                    let run0 = self.runs.len();
                    let mut j = 0;
                    while j < nr {
                        let pl = s + j;
                        let (x, y, z) = (x0 + pl / (y_n * z_n), (pl / z_n) % y_n, pl % z_n);
                        let len = (z_n - z).min(nr - j);
                        self.runs.push(Run {
                            j,
                            out: pl,
                            src: (x * yp + y) * zp + z,
                            len,
                        });
                        j += len;
                    }
                    self.strips.push(Strip {
                        q0: 0,
                        run0,
                        run1: self.runs.len(),
                    });
                    s += nr;
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
fn run_part_avx512(
    c: &PackedConv,
    mode: Mode,
    part: ArrayViewMut2<'_, f32>,
    xpad: &[f32],
    koff: &[usize],
    ts: &mut ThreadScratch,
    epi: Epilogue<'_>,
) {
    run_part_body::<true>(c, mode, part, xpad, koff, ts, epi);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn run_part_avx2(
    c: &PackedConv,
    mode: Mode,
    part: ArrayViewMut2<'_, f32>,
    xpad: &[f32],
    koff: &[usize],
    ts: &mut ThreadScratch,
    epi: Epilogue<'_>,
) {
    run_part_body::<true>(c, mode, part, xpad, koff, ts, epi);
}

#[inline(always)]
fn fma_row<const FMA: bool>(c: &mut [f32; NR], av: f32, bk: &[f32; NR]) {
    for j in 0..NR {
        c[j] = if FMA {
            av.mul_add(bk[j], c[j])
        } else {
            c[j] + av * bk[j]
        };
    }
}

/// Register tile over packed B: `acc[r][j] += Σ_k a[k][r] · b[k][j]`.
#[inline(always)]
pub(crate) fn microkernel_packed<const FMA: bool, const MR: usize>(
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
            fma_row::<FMA>(&mut c[r], ak[r], bk);
        }
    }
    *acc = c;
}

/// Register tile straight from the padded input: row `k` of B is
/// `src[koff[k] + q0 ..][..NR]`.
#[inline(always)]
fn microkernel_direct<const FMA: bool, const MR: usize>(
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
            fma_row::<FMA>(&mut c[r], ak[r], bk);
        }
    }
    *acc = c;
}

/// [`microkernel_direct`] for the Winograd-2D pass (`koff` offsets into `src`).
#[inline(always)]
pub(crate) fn microkernel_direct_pub<const FMA: bool, const MR: usize>(
    a: &[f32],
    src: &[f32],
    koff: &[usize],
    q0: usize,
    acc: &mut [[f32; NR]; MR],
) {
    microkernel_direct::<FMA, MR>(a, src, koff, q0, acc);
}

/// [`microkernel8`] for the Winograd-2D pass.
#[inline(always)]
pub(crate) fn microkernel8_pub<'b, const FMA: bool>(
    a: &[f32],
    row: impl Fn(usize) -> Option<&'b [f32]>,
    acc: &mut [[f32; NR]],
) {
    microkernel8::<FMA>(a, row, acc);
}

/// The 8-row tile, written as two 4-row halves: LLVM keeps that in
/// registers (16 zmm accumulators), while a plain 8-row array it spills.
/// `row(k)` gives row `k` of B.
#[inline(always)]
fn microkernel8<'b, const FMA: bool>(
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
            fma_row::<FMA>(&mut c0[r], ak[r], bk);
        }
        for r in 0..4 {
            fma_row::<FMA>(&mut c1[r], ak[4 + r], bk);
        }
    }
    *lo = c0;
    *hi = c1;
}

/// One group's pass over a block of strips for input channels `lo..hi`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn group_pass<const FMA: bool, const MR: usize>(
    grp: &Group,
    lo: usize,
    hi: usize,
    cb0: usize,
    taps: usize,
    block: &[Strip],
    mode: Mode,
    bpack: &[f32],
    kc: usize,
    xpad: &[f32],
    koff: &[usize],
    ctile: &mut [f32],
    strip_len: usize,
) {
    let a = &grp.a[(lo - grp.ci0) * taps * MR..(hi - grp.ci0) * taps * MR];
    for (si, st) in block.iter().enumerate() {
        let tile = &mut ctile[si * strip_len + grp.row0 * NR..][..MR * NR];
        let mut acc = [[0.0f32; NR]; MR];
        for (row, t) in acc.iter_mut().zip(tile.chunks_exact(NR)) {
            if let Ok(t) = <&[f32; NR]>::try_from(t) {
                *row = *t;
            }
        }
        match mode {
            Mode::Packed => {
                let base = si * kc * NR;
                let b = &bpack[base + (lo - cb0) * taps * NR..base + (hi - cb0) * taps * NR];
                if MR == 8 {
                    microkernel8::<FMA>(a, |k| b.get(k * NR..(k + 1) * NR), &mut acc[..]);
                } else {
                    microkernel_packed::<FMA, MR>(a, b, &mut acc);
                }
            }
            Mode::Direct => {
                let koff = &koff[lo * taps..hi * taps];
                if MR == 8 {
                    let q0 = st.q0;
                    microkernel8::<FMA>(
                        a,
                        |k| koff.get(k).and_then(|&o| xpad.get(o + q0..o + q0 + NR)),
                        &mut acc[..],
                    );
                } else {
                    microkernel_direct::<FMA, MR>(a, xpad, koff, st.q0, &mut acc);
                }
            }
        }
        for (row, t) in acc.iter().zip(tile.chunks_exact_mut(NR)) {
            if let Ok(t) = <&mut [f32; NR]>::try_from(t) {
                *t = *row;
            }
        }
    }
}

#[inline(always)]
fn run_part_body<const FMA: bool>(
    cv: &PackedConv,
    mode: Mode,
    mut part: ArrayViewMut2<'_, f32>,
    xpad: &[f32],
    koff: &[usize],
    ts: &mut ThreadScratch,
    epi: Epilogue<'_>,
) {
    let taps = cv.taps;
    let kc = cv.chunk_ch * taps;
    let strip_len = cv.tile_rows * NR;
    if mode == Mode::Packed && ts.bpack.len() < BLOCK * kc * NR {
        ts.bpack.resize(BLOCK * kc * NR, 0.0);
    }
    if ts.ctile.len() < BLOCK * strip_len {
        ts.ctile.resize(BLOCK * strip_len, 0.0);
    }
    let ThreadScratch {
        bpack,
        ctile,
        strips,
        runs,
    } = ts;
    for block in strips.chunks(BLOCK) {
        let nb = block.len();
        ctile[..nb * strip_len].fill(0.0);
        let mut cb0 = 0;
        while cb0 < cv.c_in {
            let cb1 = (cb0 + cv.chunk_ch).min(cv.c_in);
            if !cv.groups.iter().any(|g| g.ci0 < cb1 && g.ci1 > cb0) {
                cb0 = cb1;
                continue;
            }
            if mode == Mode::Packed {
                for (si, st) in block.iter().enumerate() {
                    let bp = &mut bpack[si * kc * NR..(si + 1) * kc * NR];
                    let srun = &runs[st.run0..st.run1];
                    let full = srun.len() == 1 && srun[0].len == NR;
                    for kk in 0..(cb1 - cb0) * taps {
                        let off = koff[cb0 * taps + kk];
                        let row = &mut bp[kk * NR..(kk + 1) * NR];
                        if full {
                            let from = off + srun[0].src;
                            if let (Ok(dst), Some(Ok(sv))) = (
                                <&mut [f32; NR]>::try_from(row),
                                xpad.get(from..from + NR).map(<&[f32; NR]>::try_from),
                            ) {
                                *dst = *sv;
                            }
                        } else {
                            for r in srun {
                                let from = off + r.src;
                                row[r.j..r.j + r.len].copy_from_slice(&xpad[from..from + r.len]);
                            }
                        }
                    }
                }
            }
            for grp in &cv.groups {
                let lo = grp.ci0.max(cb0);
                let hi = grp.ci1.min(cb1);
                if lo >= hi {
                    continue;
                }
                if grp.mr == 4 {
                    group_pass::<FMA, 4>(
                        grp, lo, hi, cb0, taps, block, mode, bpack, kc, xpad, koff, ctile,
                        strip_len,
                    );
                } else if grp.mr == 8 {
                    group_pass::<FMA, 8>(
                        grp, lo, hi, cb0, taps, block, mode, bpack, kc, xpad, koff, ctile,
                        strip_len,
                    );
                } else {
                    group_pass::<FMA, 12>(
                        grp, lo, hi, cb0, taps, block, mode, bpack, kc, xpad, koff, ctile,
                        strip_len,
                    );
                }
            }
            cb0 = cb1;
        }
        for (si, st) in block.iter().enumerate() {
            for grp in &cv.groups {
                for (r, &o) in grp.chans.iter().enumerate() {
                    let bias = cv.bias[o];
                    let tile = &ctile[si * strip_len + (grp.row0 + r) * NR..][..NR];
                    let mut row = part.row_mut(o);
                    let Some(row) = row.as_slice_mut() else {
                        continue;
                    };
                    for run in &runs[st.run0..st.run1] {
                        let dst = row[run.out..run.out + run.len]
                            .iter_mut()
                            .zip(&tile[run.j..run.j + run.len]);
                        // One loop per case, each free of branches so it vectorises.
                        let elu = |a: f32, v: f32| {
                            if v > 0.0 {
                                v
                            } else {
                                a * (crate::ops::fast_exp(v) - 1.0)
                            }
                        };
                        match (epi.elu, epi.affine) {
                            (None, None) => dst.for_each(|(d, &v)| *d = v + bias),
                            (Some(a), None) => dst.for_each(|(d, &v)| *d = elu(a, v + bias)),
                            (Some(a), Some((sc, sh))) => {
                                let (s, t) = (sc[o], sh[o]);
                                dst.for_each(|(d, &v)| *d = elu(a, v + bias) * s + t);
                            }
                            (None, Some((sc, sh))) => {
                                let (s, t) = (sc[o], sh[o]);
                                dst.for_each(|(d, &v)| *d = (v + bias) * s + t);
                            }
                        }
                    }
                }
            }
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

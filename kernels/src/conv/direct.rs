//! The strip path: a 3D "same" convolution as a blocked GEMM over
//! (C_out × C_in·k³), with the im2col done strip by strip into a small
//! packed buffer (never the whole matrix), weights packed once at build
//! time, zero (o, i) channel pairs skipped, and both cores used by
//! splitting the output positions.
//!
//! Layout: activations `[C, X, Y, Z]` (Z fastest). For the microkernel the
//! input channels are visited in a build-time order (`in_order`) and output
//! channels grouped `MR` at a time (the [`RowPlan`]): with equivariant
//! kernels the orders come from the irreps' parity classes, so every group
//! of output channels reads one contiguous range of input channels and the
//! blocks that the selection rules zero are never multiplied.

use ndarray::ArrayViewMut2;

use super::ConvSpec;
use super::microkernel::{
    Epilogue, Isa, NR, RowGroup, RowPlan, check_io, isa_dispatch, pad_into, par_planes,
    tile_direct, tile_packed, weight_at, with_mr,
};

/// Strips (of `NR` positions) that share one pass over the weights.
const BLOCK: usize = 8;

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

/// One row group with its packed weights: `[(ci1 - ci0) * taps][mr]`.
#[derive(Debug, Clone)]
struct Group {
    rows: RowGroup,
    a: Vec<f32>,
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

impl PackedConv {
    /// Packs the spec's kernel (its `centre` added to the centre tap). The
    /// spec's `classes` give the channel orders (channels with equal keys
    /// stay in order); any order gives the same result, a good one makes
    /// the zero blocks contiguous.
    pub fn new(spec: &ConvSpec<'_>) -> Self {
        Self::from_plan(spec, RowPlan::new(spec))
    }

    /// Packs the spec's kernel along an already made [`RowPlan`] of it.
    pub(crate) fn from_plan(spec: &ConvSpec<'_>, plan: RowPlan) -> Self {
        let ConvSpec { c_out, c_in, k, .. } = *spec;
        let w = weight_at(spec);
        let RowPlan {
            live_taps,
            in_order,
            groups,
            tile_rows,
            macs_issued,
        } = plan;
        let taps = live_taps.len();
        let groups = groups
            .into_iter()
            .map(|rows| {
                let (ci0, ci1, mr) = (rows.ci0, rows.ci1, rows.mr);
                let mut a = vec![0.0f32; (ci1 - ci0) * taps * mr];
                for pos in ci0..ci1 {
                    let i = in_order[pos];
                    for (ti, &t) in live_taps.iter().enumerate() {
                        for (r, &o) in rows.chans.iter().enumerate() {
                            a[((pos - ci0) * taps + ti) * mr + r] = w(o, i, t);
                        }
                    }
                }
                Group { rows, a }
            })
            .collect();
        Self {
            c_in,
            c_out,
            k,
            live_taps,
            taps,
            in_order,
            groups,
            tile_rows,
            bias: spec.bias_or_zero(),
            chunk_ch: (512 / taps).max(1),
            isa: Isa::detect(),
            mode: None,
            macs_issued,
            macs_dense: c_out * c_in * k * k * k,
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
        let (xpad, koff) = (&scratch.xpad[..], &scratch.koff[..]);
        let plane = dims[1] * dims[2];
        par_planes(
            out,
            self.c_out,
            dims[0],
            plane,
            &mut scratch.threads,
            |x0, x1, part, ts| {
                ts.plan(mode, x0, x1, dims, pd);
                run_part(self, mode, part, xpad, koff, ts, epi);
            },
        );
    }
}

isa_dispatch!(
    fn run_part(
        cv: &PackedConv,
        mode: Mode,
        part: ArrayViewMut2<'_, f32>,
        xpad: &[f32],
        koff: &[usize],
        ts: &mut ThreadScratch,
        epi: Epilogue<'_>,
    ) isa cv.isa => run_part_body
);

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

/// One group's pass over a block of strips for input channels `lo..hi`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn group_pass<const ISA: u8, const MR: usize>(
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
    let ci0 = grp.rows.ci0;
    let a = &grp.a[(lo - ci0) * taps * MR..(hi - ci0) * taps * MR];
    for (si, st) in block.iter().enumerate() {
        let tile = &mut ctile[si * strip_len + grp.rows.row0 * NR..][..MR * NR];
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
                tile_packed::<ISA, MR>(a, b, &mut acc);
            }
            Mode::Direct => {
                let koff = &koff[lo * taps..hi * taps];
                tile_direct::<ISA, MR>(a, xpad, koff, st.q0, &mut acc);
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
fn run_part_body<const ISA: u8>(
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
            if !cv
                .groups
                .iter()
                .any(|g| g.rows.ci0 < cb1 && g.rows.ci1 > cb0)
            {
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
                let lo = grp.rows.ci0.max(cb0);
                let hi = grp.rows.ci1.min(cb1);
                if lo >= hi {
                    continue;
                }
                with_mr!(grp.rows.mr, MR => group_pass::<ISA, MR>(
                    grp, lo, hi, cb0, taps, block, mode, bpack, kc, xpad, koff, ctile, strip_len,
                ));
            }
            cb0 = cb1;
        }
        for (si, st) in block.iter().enumerate() {
            for grp in &cv.groups {
                for (r, &o) in grp.rows.chans.iter().enumerate() {
                    let bias = cv.bias[o];
                    let tile = &ctile[si * strip_len + (grp.rows.row0 + r) * NR..][..NR];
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

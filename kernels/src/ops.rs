//! The non-convolution ops of both networks, on `[C, X, Y, Z]` f32 slices
//! (batch 1, Z fastest). Formulas: `train/BUNDLE.md` §4.1 and §5.2.

use rayon::prelude::*;

use crate::manifest::HeadPool;

/// Elements below which an op runs on one thread.
const PAR_MIN: usize = 1 << 15;

fn plane_len(dims: [usize; 3]) -> usize {
    dims[0] * dims[1] * dims[2]
}

/// `e^x` for f32, branch-free so loops over it vectorise: `x = n·ln2 + r`,
/// `e^r` by a degree-6 polynomial on |r| ≤ ln2/2, `2^n` built in the exponent
/// bits. Relative error below 2e-7 on [−87, 88]; inputs are clamped there.
#[inline(always)]
pub fn fast_exp(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0; // 1.5·2^23: adding it rounds to an integer
    let x = x.clamp(-87.0, 88.0);
    let n = (x * std::f32::consts::LOG2_E + MAGIC) - MAGIC;
    // ln2 split in two for an exact-enough reduction.
    let r = x - n * 0.693_145_75 - n * 1.428_606_8e-6;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    let scale = f32::from_bits(((n as i32 + 127) as u32) << 23);
    p * scale
}

/// Runs `f` over `(out, in)` pairs, on both cores when the tensor is large.
fn map_into(x: &[f32], y: &mut [f32], f: impl Fn(f32) -> f32 + Sync) {
    const CHUNK: usize = 1 << 14;
    let run = |(yo, xi): (&mut [f32], &[f32])| {
        for (o, &v) in yo.iter_mut().zip(xi) {
            *o = f(v);
        }
    };
    if x.len() >= PAR_MIN {
        y.par_chunks_mut(CHUNK)
            .zip(x.par_chunks(CHUNK))
            .for_each(run);
    } else {
        run((y, x));
    }
}

/// `y = x` if `x > 0` else `alpha·(exp(x) − 1)`.
pub fn elu(x: &[f32], alpha: f32, y: &mut [f32]) {
    map_into(x, y, |v| {
        if v > 0.0 {
            v
        } else {
            alpha * (fast_exp(v) - 1.0)
        }
    });
}

/// `y[c,·] = x[c,·]·scale[c] + shift[c]`.
pub fn channel_affine(x: &[f32], n: usize, scale: &[f32], shift: &[f32], y: &mut [f32]) {
    y.par_chunks_mut(n)
        .zip(x.par_chunks(n))
        .enumerate()
        .for_each(|(c, (yo, xi))| {
            let (s, t) = (scale[c], shift[c]);
            for (o, &v) in yo.iter_mut().zip(xi) {
                *o = v * s + t;
            }
        });
}

/// Plain max-pool 2 (stride 2) of every channel.
pub fn maxpool2(x: &[f32], dims: [usize; 3], y: &mut [f32]) {
    let n = plane_len(dims);
    let od = dims.map(|d| d / 2);
    let on = plane_len(od);
    y.par_chunks_mut(on)
        .zip(x.par_chunks(n))
        .for_each(|(yo, xi)| {
            for qx in 0..od[0] {
                for qy in 0..od[1] {
                    for qz in 0..od[2] {
                        let mut m = f32::NEG_INFINITY;
                        for dx in 0..2 {
                            for dy in 0..2 {
                                let base =
                                    ((2 * qx + dx) * dims[1] + 2 * qy + dy) * dims[2] + 2 * qz;
                                m = m.max(xi[base]).max(xi[base + 1]);
                            }
                        }
                        yo[(qx * od[1] + qy) * od[2] + qz] = m;
                    }
                }
            }
        });
}

/// The 1D taps of trilinear ×2 upsampling with `align_corners = false`:
/// output `t` reads `(1 − λ)·x[i0] + λ·x[i1]`.
pub fn upsample_taps(n: usize) -> Vec<(usize, usize, f32)> {
    (0..2 * n)
        .map(|t| {
            let s = ((t as f32 + 0.5) / 2.0 - 0.5).max(0.0);
            let i0 = (s.floor() as usize).min(n - 1);
            let i1 = (i0 + 1).min(n - 1);
            (i0, i1, s - i0 as f32)
        })
        .collect()
}

/// Trilinear ×2 upsampling (PyTorch `align_corners=False`) of every channel.
///
/// Separable: z is upsampled first into `scratch` (`[C, X, Y, 2Z]`), then each
/// output row is a blend of four such rows (x and y taps), so every inner loop
/// runs over contiguous memory. `scratch` is grown once and reused.
pub fn upsample2(x: &[f32], dims: [usize; 3], y: &mut [f32], scratch: &mut Vec<f32>) {
    let n = plane_len(dims);
    if n == 0 {
        return;
    }
    let channels = x.len() / n;
    let od = dims.map(|d| 2 * d);
    let on = plane_len(od);
    let zn = n * 2; // one channel after the z pass
    if scratch.len() < channels * zn {
        scratch.resize(channels * zn, 0.0);
    }
    let tx = upsample_taps(dims[0]);
    let ty = upsample_taps(dims[1]);
    let tz = upsample_taps(dims[2]);
    let rows = dims[0] * dims[1];
    scratch[..channels * zn]
        .par_chunks_mut(zn)
        .zip(y.par_chunks_mut(on))
        .zip(x.par_chunks(n))
        .for_each(|((zs, yo), xi)| {
            for (zrow, xrow) in zs.chunks_exact_mut(od[2]).zip(xi.chunks_exact(dims[2])) {
                for (o, &(z0, z1, lz)) in zrow.iter_mut().zip(&tz) {
                    *o = (1.0 - lz) * xrow[z0] + lz * xrow[z1];
                }
            }
            debug_assert_eq!(zs.len(), rows * od[2]);
            for (ox, &(x0, x1, lx)) in tx.iter().enumerate() {
                for (oy, &(y0, y1, ly)) in ty.iter().enumerate() {
                    let r00 = &zs[(x0 * dims[1] + y0) * od[2]..][..od[2]];
                    let r01 = &zs[(x0 * dims[1] + y1) * od[2]..][..od[2]];
                    let r10 = &zs[(x1 * dims[1] + y0) * od[2]..][..od[2]];
                    let r11 = &zs[(x1 * dims[1] + y1) * od[2]..][..od[2]];
                    let w00 = (1.0 - lx) * (1.0 - ly);
                    let w01 = (1.0 - lx) * ly;
                    let w10 = lx * (1.0 - ly);
                    let w11 = lx * ly;
                    let out = &mut yo[(ox * od[1] + oy) * od[2]..][..od[2]];
                    for ((((o, &a), &b), &c), &d) in
                        out.iter_mut().zip(r00).zip(r01).zip(r10).zip(r11)
                    {
                        *o = w00 * a + w01 * b + w10 * c + w11 * d;
                    }
                }
            }
        });
}

/// Softmax over channels at every voxel, on runs of voxels so that the
/// max, `exp` and the normalisation each sweep contiguous memory.
pub fn softmax_channels(x: &[f32], c: usize, n: usize, y: &mut [f32]) {
    const RUN: usize = 256;
    let mut m = [0.0f32; RUN];
    let mut s = [0.0f32; RUN];
    let mut p0 = 0;
    while p0 < n && c > 0 {
        let len = RUN.min(n - p0);
        let (m, s) = (&mut m[..len], &mut s[..len]);
        m.copy_from_slice(&x[p0..p0 + len]);
        for k in 1..c {
            for (mi, &v) in m.iter_mut().zip(&x[k * n + p0..][..len]) {
                *mi = mi.max(v);
            }
        }
        s.fill(0.0);
        for k in 0..c {
            let xs = &x[k * n + p0..][..len];
            let ys = &mut y[k * n + p0..][..len];
            for (((o, &v), &mi), si) in ys.iter_mut().zip(xs).zip(m.iter()).zip(s.iter_mut()) {
                let e = fast_exp(v - mi);
                *o = e;
                *si += e;
            }
        }
        for si in s.iter_mut() {
            *si = 1.0 / *si;
        }
        for k in 0..c {
            for (o, &inv) in y[k * n + p0..][..len].iter_mut().zip(s.iter()) {
                *o *= inv;
            }
        }
        p0 += len;
    }
}

/// One irrep copy for the norm and the pool: first channel, components, is it `0e`.
#[derive(Debug, Clone, Copy)]
pub struct IrrepCopy {
    pub offset: usize,
    pub dim: usize,
    pub scalar: bool,
}

/// The per-copy parameters of an e3nn instance norm.
#[derive(Debug, Clone, Copy)]
pub struct NormCopy {
    pub copy: IrrepCopy,
    pub weight: f32,
    /// `Some` only for `0e` copies.
    pub bias: Option<f32>,
}

/// e3nn `BatchNorm(instance=True, normalization="component", reduce="mean")`:
/// `0e` copies centred; every copy scaled by `weight / sqrt(mean_p mean_m x̃² + eps)`;
/// `0e` copies get the bias.
pub fn e3norm(x: &[f32], n: usize, copies: &[NormCopy], eps: f32, y: &mut [f32]) {
    let mut affine = vec![(1.0, 0.0); copies.iter().map(|c| c.copy.dim).sum()];
    e3norm_affine(x, n, copies, eps, &mut affine);
    y.par_chunks_mut(n)
        .zip(x.par_chunks(n))
        .zip(affine.par_iter())
        .for_each(|((out, xs), &(a, b))| {
            for (o, &v) in out.iter_mut().zip(xs) {
                *o = v * a + b;
            }
        });
}

/// The instance norm of [`e3norm`] as a per-channel map `x ↦ a·x + b`
/// (`affine[c] = (a, b)`), so that the next op can apply it on the fly.
/// `b` is exactly 0 on `l > 0` channels, which keeps the map equivariant.
pub fn e3norm_affine(
    x: &[f32],
    n: usize,
    copies: &[NormCopy],
    eps: f32,
    affine: &mut [(f32, f32)],
) {
    let mut rest: &mut [(f32, f32)] = affine;
    let mut parts = Vec::with_capacity(copies.len());
    for nc in copies {
        let (head, tail) = rest.split_at_mut(nc.copy.dim);
        parts.push((nc, head));
        rest = tail;
    }
    parts.into_par_iter().for_each(|(nc, out)| {
        let c = nc.copy;
        let xs = &x[c.offset * n..(c.offset + c.dim) * n];
        // f32 partial sums over short blocks (they vectorise), f64 across blocks.
        const B: usize = 256;
        let mean = if c.scalar {
            xs.chunks(B)
                .map(|b| f64::from(b.iter().sum::<f32>()))
                .sum::<f64>()
                / n as f64
        } else {
            0.0
        };
        let m32 = mean as f32;
        let sq: f64 = xs
            .chunks(B)
            .map(|b| f64::from(b.iter().map(|&v| (v - m32) * (v - m32)).sum::<f32>()))
            .sum();
        let var = sq / (n * c.dim) as f64;
        let scale = f64::from(nc.weight) / (var + f64::from(eps)).sqrt();
        let shift = match nc.bias {
            Some(bias) => (f64::from(bias) - mean * scale) as f32,
            None => 0.0,
        };
        out.fill((scale as f32, shift));
    });
}

/// How one output channel of a gate is made.
#[derive(Debug, Clone, Copy)]
pub enum GateChan {
    Relu { src: usize },
    Tanh { src: usize },
    Gated { src: usize, gate: usize },
}

/// `tanh` from [`fast_exp`], exactly odd (`tanh(−v) = −tanh(v)` bit for bit,
/// which the reflection equivariance of `0o` scalars relies on). Absolute
/// error below 3e-7.
#[inline(always)]
pub fn fast_tanh(v: f32) -> f32 {
    let e = fast_exp(-2.0 * v.abs());
    ((1.0 - e) / (1.0 + e)).copysign(v)
}

/// e3nn `Gate`: normalised ReLU/tanh on scalars, sigmoid gates on the rest.
/// `consts` are `[relu, tanh, sigmoid]` second-moment constants. The output
/// channels gated by one gate channel (the components of one irrep copy) run
/// together, so each sigmoid is computed once per voxel, on runs of voxels.
pub fn gate(x: &[f32], n: usize, chans: &[GateChan], consts: [f32; 3], y: &mut [f32]) {
    gate_after(x, n, None, chans, consts, y);
}

/// [`gate`] of `a·x + b` per input channel (`pre[c] = (a, b)`, an instance
/// norm from [`e3norm_affine`]) when `pre` is given: the normalised tensor
/// is never written.
pub fn gate_after(
    x: &[f32],
    n: usize,
    pre: Option<&[(f32, f32)]>,
    chans: &[GateChan],
    consts: [f32; 3],
    y: &mut [f32],
) {
    let [cr, ct, cs] = consts;
    let map = |c: usize| pre.map_or((1.0, 0.0), |p| p[c]);
    let mut groups = Vec::with_capacity(chans.len());
    let mut rest: &mut [f32] = y;
    let mut c0 = 0;
    while c0 < chans.len() {
        let mut len = 1;
        if let GateChan::Gated { gate, .. } = chans[c0] {
            while chans
                .get(c0 + len)
                .is_some_and(|c| matches!(*c, GateChan::Gated { gate: g, .. } if g == gate))
            {
                len += 1;
            }
        }
        let (head, tail) = rest.split_at_mut(len * n);
        groups.push((&chans[c0..c0 + len], head));
        rest = tail;
        c0 += len;
    }
    groups
        .into_par_iter()
        .for_each(|(group, out)| match group[0] {
            GateChan::Relu { src } => {
                let (a, b) = map(src);
                for (o, &v) in out.iter_mut().zip(&x[src * n..(src + 1) * n]) {
                    *o = cr * (v * a + b).max(0.0);
                }
            }
            GateChan::Tanh { src } => {
                let (a, b) = map(src);
                for (o, &v) in out.iter_mut().zip(&x[src * n..(src + 1) * n]) {
                    *o = ct * fast_tanh(v * a + b);
                }
            }
            GateChan::Gated { gate, .. } => {
                const RUN: usize = 256;
                let mut sig = [0.0f32; RUN];
                let g = &x[gate * n..(gate + 1) * n];
                let (ga, gb) = map(gate);
                let mut p0 = 0;
                while p0 < n {
                    let len = RUN.min(n - p0);
                    for (s, &gv) in sig[..len].iter_mut().zip(&g[p0..p0 + len]) {
                        *s = cs / (1.0 + fast_exp(-(gv * ga + gb)));
                    }
                    for (k, ch) in group.iter().enumerate() {
                        let GateChan::Gated { src, .. } = *ch else {
                            continue;
                        };
                        let (a, b) = map(src);
                        let xs = &x[src * n + p0..][..len];
                        for ((o, &v), &s) in
                            out[k * n + p0..][..len].iter_mut().zip(xs).zip(&sig[..len])
                        {
                            *o = (v * a + b) * s;
                        }
                    }
                    p0 += len;
                }
            }
        });
}

/// Equivariant max-pool 2: `0e` by value; every other copy (`0o` included)
/// taken whole from the first window voxel of largest squared norm.
pub fn e3pool(x: &[f32], dims: [usize; 3], copies: &[IrrepCopy], y: &mut [f32]) {
    let n = plane_len(dims);
    let od = dims.map(|d| d / 2);
    let on = plane_len(od);
    let mut rest: &mut [f32] = y;
    let mut parts = Vec::with_capacity(copies.len());
    for c in copies {
        let (head, tail) = rest.split_at_mut(c.dim * on);
        parts.push((c, head));
        rest = tail;
    }
    let window = |qx: usize, qy: usize, qz: usize| {
        let mut idx = [0usize; 8];
        let mut k = 0;
        for dx in 0..2 {
            for dy in 0..2 {
                for dz in 0..2 {
                    idx[k] = ((2 * qx + dx) * dims[1] + 2 * qy + dy) * dims[2] + 2 * qz + dz;
                    k += 1;
                }
            }
        }
        idx
    };
    parts.into_par_iter().for_each(|(c, out)| {
        let xs = &x[c.offset * n..(c.offset + c.dim) * n];
        for qx in 0..od[0] {
            for qy in 0..od[1] {
                for qz in 0..od[2] {
                    let q = (qx * od[1] + qy) * od[2] + qz;
                    let win = window(qx, qy, qz);
                    if c.scalar {
                        out[q] = win.iter().map(|&p| xs[p]).fold(f32::NEG_INFINITY, f32::max);
                    } else {
                        let mut best = win[0];
                        let mut best_n = f32::NEG_INFINITY;
                        for &p in &win {
                            let s: f32 = (0..c.dim).map(|m| xs[m * n + p] * xs[m * n + p]).sum();
                            if s > best_n {
                                best_n = s;
                                best = p;
                            }
                        }
                        for m in 0..c.dim {
                            out[m * on + q] = xs[m * n + best];
                        }
                    }
                }
            }
        }
    });
}

/// The output heads: row `r` pools channels `3r..3r+3` of `x` `[9, N]`.
pub fn output_heads(x: &[f32], n: usize, pools: [HeadPool; 3], eps: f32) -> [[f32; 3]; 3] {
    let mut out = [[0.0f32; 3]; 3];
    for (r, pool) in pools.iter().enumerate() {
        let v = |k: usize, p: usize| x[(3 * r + k) * n + p];
        match pool {
            HeadPool::NormMax => {
                let mut best = 0;
                let mut best_n = f32::NEG_INFINITY;
                for p in 0..n {
                    let s = v(0, p) * v(0, p) + v(1, p) * v(1, p) + v(2, p) * v(2, p);
                    if s > best_n {
                        best_n = s;
                        best = p;
                    }
                }
                out[r] = [v(0, best), v(1, best), v(2, best)];
            }
            HeadPool::MeanUnit => {
                let mut acc = [0.0f64; 3];
                for p in 0..n {
                    let norm = (v(0, p) * v(0, p) + v(1, p) * v(1, p) + v(2, p) * v(2, p)).sqrt();
                    let d = norm.max(eps);
                    for (k, a) in acc.iter_mut().enumerate() {
                        *a += f64::from(v(k, p) / d);
                    }
                }
                out[r] = acc.map(|a| (a / n as f64) as f32);
            }
        }
    }
    out
}

//! Every CPU op against a naive reference written plainly here.

#![allow(clippy::needless_range_loop)]

use e3pose_kernels::conv::{
    ConvScratch, ConvSpec, Epilogue, Isa, Mode, PackedConv, TapConv, TapScratch, Winograd2d,
    Winograd2dScratch, Winograd3d, Winograd3dScratch,
};
use e3pose_kernels::manifest::HeadPool;
use e3pose_kernels::ops::{self, GateChan, IrrepCopy, NormCopy};

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
    fn vec(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.next()).collect()
    }
}

fn max_rel(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let num = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    let den = b.iter().map(|y| y.abs()).fold(1e-30f32, f32::max);
    num / den
}

#[allow(clippy::too_many_arguments)]
fn naive_conv(
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    ci: usize,
    co: usize,
    k: usize,
    d: [usize; 3],
) -> Vec<f32> {
    let n = d[0] * d[1] * d[2];
    let p = (k / 2) as isize;
    let mut out = vec![0.0f32; co * n];
    for o in 0..co {
        for x0 in 0..d[0] {
            for x1 in 0..d[1] {
                for x2 in 0..d[2] {
                    let mut acc = bias.map_or(0.0, |b| f64::from(b[o]));
                    for i in 0..ci {
                        for a in 0..k {
                            for c in 0..k {
                                for e in 0..k {
                                    let (y0, y1, y2) = (
                                        x0 as isize + a as isize - p,
                                        x1 as isize + c as isize - p,
                                        x2 as isize + e as isize - p,
                                    );
                                    if y0 < 0
                                        || y1 < 0
                                        || y2 < 0
                                        || y0 >= d[0] as isize
                                        || y1 >= d[1] as isize
                                        || y2 >= d[2] as isize
                                    {
                                        continue;
                                    }
                                    let xv = x[i * n
                                        + (y0 as usize * d[1] + y1 as usize) * d[2]
                                        + y2 as usize];
                                    let wv = w[(((o * ci + i) * k + a) * k + c) * k + e];
                                    acc += f64::from(xv) * f64::from(wv);
                                }
                            }
                        }
                    }
                    out[o * n + (x0 * d[1] + x1) * d[2] + x2] = acc as f32;
                }
            }
        }
    }
    out
}

fn check_conv(
    ci: usize,
    co: usize,
    k: usize,
    d: [usize; 3],
    bias: bool,
    zero_blocks: bool,
    seed: u64,
) {
    let mut rng = Rng(seed);
    let taps = k * k * k;
    let mut w = rng.vec(co * ci * taps);
    let centre = rng.vec(co * ci);
    // Channel classes as in the E3CNN ([0e | natural l>0 | unnatural l>0 | 0o]):
    // zero every (o, i) pair whose classes are more than one apart.
    let ki: Vec<u8> = (0..ci).map(|i| ((i * 7) % 4) as u8).collect();
    let ko: Vec<u8> = (0..co).map(|o| ((o * 5) % 4) as u8).collect();
    let mut wfull = w.clone();
    if zero_blocks {
        for o in 0..co {
            for i in 0..ci {
                if ki[i].abs_diff(ko[o]) > 1 {
                    for t in 0..taps {
                        w[(o * ci + i) * taps + t] = 0.0;
                    }
                }
            }
        }
    }
    let ctap = (k / 2) * k * k + (k / 2) * k + k / 2;
    for o in 0..co {
        for i in 0..ci {
            for t in 0..taps {
                wfull[(o * ci + i) * taps + t] = w[(o * ci + i) * taps + t]
                    + if t == ctap && !(zero_blocks && ki[i].abs_diff(ko[o]) > 1) {
                        centre[o * ci + i]
                    } else {
                        0.0
                    };
            }
        }
    }
    let centre_z: Vec<f32> = (0..co * ci)
        .map(|j| {
            if zero_blocks && ki[j % ci].abs_diff(ko[j / ci]) > 1 {
                0.0
            } else {
                centre[j]
            }
        })
        .collect();
    let b = rng.vec(co);
    let n = d[0] * d[1] * d[2];
    let x = rng.vec(ci * n);
    let want = naive_conv(&x, &wfull, bias.then_some(&b[..]), ci, co, k, d);
    // Isa::Avx512 and Isa::Avx2 fall back to the generic code where the CPU lacks them.
    let cases = [Isa::Avx512, Isa::Avx2, Isa::Generic]
        .into_iter()
        .flat_map(|i| [(i, Mode::Direct), (i, Mode::Packed)]);
    let spec = ConvSpec {
        weight: &w,
        centre: Some(&centre_z),
        bias: bias.then_some(&b[..]),
        c_out: co,
        c_in: ci,
        k,
        classes: Some((&ki, &ko)),
    };
    for (isa, mode) in cases {
        let conv = PackedConv::new(&spec).with_isa(isa).with_mode(mode);
        if zero_blocks && co >= 48 {
            // Groups of 12 rows align with the classes: only allowed pairs are issued.
            assert!(
                conv.density() < 0.7,
                "zero blocks not skipped: density {}",
                conv.density()
            );
        }
        let mut out = vec![f32::NAN; co * n];
        let mut sc = ConvScratch::default();
        conv.forward(&x, d, &mut out, &mut sc);
        let e = max_rel(&out, &want);
        assert!(
            e < 1e-5,
            "conv {ci}->{co} k{k} {d:?} {isa:?} {mode:?}: rel err {e:.2e}"
        );
        if mode == Mode::Direct && d.iter().all(|v| v % 2 == 0) && (k == 3 || k == 5) {
            let wino = Winograd3d::new(&spec).with_isa(isa);
            let mut wout = vec![f32::NAN; co * n];
            let mut ws = Winograd3dScratch::default();
            wino.forward(&x, d, &mut wout, &mut ws);
            let e = max_rel(&wout, &want);
            eprintln!("winograd {ci}->{co} k{k} {d:?} {isa:?}: rel err {e:.2e}");
            assert!(
                e < 2e-5,
                "winograd {ci}->{co} k{k} {d:?} {isa:?}: rel err {e:.2e}"
            );
        }
        if mode == Mode::Direct && Winograd2d::supports(d) && (k == 3 || k == 5) {
            let w2 = Winograd2d::new(&spec).with_isa(isa);
            let mut wout = vec![f32::NAN; co * n];
            let mut ws = Winograd2dScratch::default();
            w2.forward(&x, d, &mut wout, &mut ws);
            let e = max_rel(&wout, &want);
            eprintln!("winograd-2d {ci}->{co} k{k} {d:?} {isa:?}: rel err {e:.2e}");
            assert!(
                e < 2e-5,
                "winograd-2d {ci}->{co} k{k} {d:?} {isa:?}: rel err {e:.2e}"
            );
        }
        if mode == Mode::Direct {
            let tap = TapConv::new(&spec, d).with_isa(isa);
            let mut ts = TapScratch::default();
            // Split as a U-Net concat would be: the parts are read in place.
            let cut = (ci / 2) * n;
            for parts in [vec![&x[..]], vec![&x[..cut], &x[cut..]]] {
                let mut tout = vec![f32::NAN; co * n];
                tap.forward_parts(&parts, &mut tout, &mut ts, Epilogue::default());
                let e = max_rel(&tout, &want);
                assert!(
                    e < 1e-5,
                    "tap-wise {ci}->{co} k{k} {d:?} {isa:?} ({} parts): rel err {e:.2e}",
                    parts.len()
                );
            }
        }
        // A second call reuses the scratch and gives the same answer.
        let mut again = vec![0.0; co * n];
        conv.forward(&x, d, &mut again, &mut sc);
        assert_eq!(out, again);
    }
}

#[test]
fn conv_k5_matches_naive_with_zero_blocks() {
    check_conv(7, 13, 5, [6, 5, 7], false, true, 1);
    check_conv(3, 30, 5, [4, 4, 4], false, true, 2);
    check_conv(24, 48, 3, [3, 4, 5], false, true, 13);
    check_conv(20, 40, 5, [6, 4, 40], false, true, 14);
    check_conv(9, 7, 5, [2, 8, 4], false, true, 15);
    // Rows of whole strips (Z a multiple of 32).
    check_conv(10, 14, 5, [3, 4, 32], false, true, 17);
    check_conv(13, 30, 5, [4, 2, 64], false, true, 19);
    // Winograd-2D batches of tile rows: 2 + 1 (91 channels x 40 padded z).
    check_conv(91, 6, 5, [2, 6, 36], false, true, 21);
    check_conv(4, 6, 3, [2, 3, 64], true, false, 18);
    check_conv(5, 20, 3, [2, 4, 32], true, false, 20);
}

#[test]
fn tapwise_conv_issues_only_taps_that_reach_the_grid() {
    // 32 -> 32 channels, one class: on 4³ a 5³ kernel reaches 14³ = 2744
    // of the 8000 (tap, position) pairs (34.3%); the tap-wise path issues
    // those plus the overhang of its 12/8/4-row tiles, the strip paths 100%.
    let (ci, co, k, d) = (32, 32, 5, [4, 4, 4]);
    let mut rng = Rng(41);
    let w = rng.vec(co * ci * k * k * k);
    let x = rng.vec(ci * 64);
    let tap = TapConv::new(&ConvSpec::new(&w, co, ci, k), d);
    let dense = co * ci * 125 * 64;
    let ratio = tap.macs() as f64 / dense as f64;
    assert!((0.343..0.36).contains(&ratio), "issued {ratio:.3} of dense");
    let mut out = vec![f32::NAN; co * 64];
    tap.forward_parts(
        &[&x],
        &mut out,
        &mut TapScratch::default(),
        Epilogue::default(),
    );
    let want = naive_conv(&x, &w, None, ci, co, k, d);
    assert!(max_rel(&out, &want) < 1e-5);
    // Epilogue: ELU then a per-channel affine, as the direct path applies it.
    let (scale, shift) = (rng.vec(co), rng.vec(co));
    let epi = Epilogue {
        elu: Some(1.0),
        affine: Some((&scale, &shift)),
    };
    tap.forward_parts(&[&x], &mut out, &mut TapScratch::default(), epi);
    let want: Vec<f32> = want
        .iter()
        .enumerate()
        .map(|(j, &v)| epi.apply(j / 64, v))
        .collect();
    assert!(max_rel(&out, &want) < 1e-5);
}

#[test]
fn conv_k3_matches_naive_with_bias() {
    check_conv(5, 9, 3, [8, 3, 35], true, false, 3);
    check_conv(1, 16, 3, [5, 6, 4], true, false, 4);
    check_conv(6, 16, 3, [4, 6, 36], true, false, 16);
}

#[test]
fn conv_k1_matches_naive() {
    check_conv(16, 3, 1, [4, 4, 4], true, false, 5);
    check_conv(40, 25, 1, [3, 2, 33], false, true, 6);
}

#[test]
fn elu_affine_softmax() {
    let mut rng = Rng(7);
    let x: Vec<f32> = rng.vec(3 * 10).iter().map(|v| v * 4.0).collect();
    let mut y = vec![0.0; 30];
    ops::elu(&x, 0.7, &mut y);
    for (a, b) in y.iter().zip(&x) {
        let want = if *b > 0.0 { *b } else { 0.7 * (b.exp() - 1.0) };
        assert!((a - want).abs() < 1e-6);
    }
    let (s, t) = ([2.0, -1.0, 0.5], [0.1, 0.2, 0.3]);
    ops::channel_affine(&x, 10, &s, &t, &mut y);
    for c in 0..3 {
        for p in 0..10 {
            assert!((y[c * 10 + p] - (x[c * 10 + p] * s[c] + t[c])).abs() < 1e-6);
        }
    }
    ops::softmax_channels(&x, 3, 10, &mut y);
    for p in 0..10 {
        let e: Vec<f64> = (0..3).map(|c| f64::from(x[c * 10 + p]).exp()).collect();
        let sum: f64 = e.iter().sum();
        for c in 0..3 {
            assert!((f64::from(y[c * 10 + p]) - e[c] / sum).abs() < 1e-6);
        }
    }
}

#[test]
fn maxpool_and_upsample() {
    let mut rng = Rng(8);
    let d = [4, 6, 2];
    let x = rng.vec(2 * 48);
    let mut y = vec![0.0; 2 * 6];
    ops::maxpool2(&x, d, &mut y);
    for c in 0..2 {
        for q in 0..6 {
            let (qx, qy) = (q / 3, q % 3);
            let mut m = f32::MIN;
            for dx in 0..2 {
                for dy in 0..2 {
                    for dz in 0..2 {
                        m = m.max(x[c * 48 + ((2 * qx + dx) * 6 + 2 * qy + dy) * 2 + dz]);
                    }
                }
            }
            assert_eq!(y[c * 6 + q], m);
        }
    }
    // Upsample against PyTorch's align_corners=False rule, written per axis.
    let d = [3, 2, 4];
    let n = 24;
    let x = rng.vec(2 * n);
    let mut y = vec![0.0; 2 * 8 * n];
    ops::upsample2(&x, d, &mut y, &mut Vec::new());
    let src = |t: usize, len: usize| {
        let s = ((t as f64 + 0.5) / 2.0 - 0.5).max(0.0);
        let i0 = s.floor() as usize;
        let i1 = (i0 + 1).min(len - 1);
        (i0, i1, s - i0 as f64)
    };
    for c in 0..2 {
        for t0 in 0..6 {
            for t1 in 0..4 {
                for t2 in 0..8 {
                    let (a0, a1, l0) = src(t0, 3);
                    let (b0, b1, l1) = src(t1, 2);
                    let (c0, c1, l2) = src(t2, 4);
                    let mut want = 0.0f64;
                    for (i, wi) in [(a0, 1.0 - l0), (a1, l0)] {
                        for (j, wj) in [(b0, 1.0 - l1), (b1, l1)] {
                            for (k, wk) in [(c0, 1.0 - l2), (c1, l2)] {
                                want += wi * wj * wk * f64::from(x[c * n + (i * 2 + j) * 4 + k]);
                            }
                        }
                    }
                    let got = y[c * 8 * n + (t0 * 4 + t1) * 8 + t2];
                    assert!(
                        (f64::from(got) - want).abs() < 1e-6,
                        "upsample at {t0},{t1},{t2}"
                    );
                }
            }
        }
    }
}

/// Layout used below: 2x0e + 1x0o + 1x1o + 1x2e = 2 + 1 + 3 + 5 = 11 channels.
fn copies() -> Vec<IrrepCopy> {
    vec![
        IrrepCopy {
            offset: 0,
            dim: 1,
            scalar: true,
        },
        IrrepCopy {
            offset: 1,
            dim: 1,
            scalar: true,
        },
        IrrepCopy {
            offset: 2,
            dim: 1,
            scalar: false,
        },
        IrrepCopy {
            offset: 3,
            dim: 3,
            scalar: false,
        },
        IrrepCopy {
            offset: 6,
            dim: 5,
            scalar: false,
        },
    ]
}

#[test]
fn e3norm_matches_e3nn_formula() {
    let mut rng = Rng(9);
    let n = 50;
    let x: Vec<f32> = rng.vec(11 * n).iter().map(|v| v * 3.0 + 0.5).collect();
    let w = [1.5, -0.5, 2.0, 0.7, 1.1];
    let b = [0.3, -0.2];
    let mut bi = 0;
    let nc: Vec<NormCopy> = copies()
        .into_iter()
        .enumerate()
        .map(|(u, c)| NormCopy {
            copy: c,
            weight: w[u],
            bias: c.scalar.then(|| {
                bi += 1;
                b[bi - 1]
            }),
        })
        .collect();
    let eps = 1e-5;
    let mut y = vec![0.0; 11 * n];
    ops::e3norm(&x, n, &nc, eps, &mut y);
    let mut bi = 0;
    for (u, c) in copies().iter().enumerate() {
        let chans: Vec<usize> = (c.offset..c.offset + c.dim).collect();
        let mean = if c.scalar {
            chans
                .iter()
                .map(|&ch| (0..n).map(|p| f64::from(x[ch * n + p])).sum::<f64>())
                .sum::<f64>()
                / n as f64
        } else {
            0.0
        };
        let mut var = 0.0;
        for p in 0..n {
            var += chans
                .iter()
                .map(|&ch| (f64::from(x[ch * n + p]) - mean).powi(2))
                .sum::<f64>()
                / c.dim as f64;
        }
        var /= n as f64;
        let bias = if c.scalar {
            bi += 1;
            f64::from(b[bi - 1])
        } else {
            0.0
        };
        for &ch in &chans {
            for p in 0..n {
                let want = (f64::from(x[ch * n + p]) - mean) * f64::from(w[u])
                    / (var + f64::from(eps)).sqrt()
                    + bias;
                assert!(
                    (f64::from(y[ch * n + p]) - want).abs() < 1e-5,
                    "copy {u} channel {ch}"
                );
            }
        }
    }
}

#[test]
fn gate_matches_formula() {
    let mut rng = Rng(10);
    // More voxels than one run of the gate's sigmoid buffer, not a multiple of it.
    let n = 600;
    // in: [0o, 0e, gate0e, gate0e, 1o(3), 2e(5)] -> out: [0e, 0o, 1o, 2e]
    let x = rng.vec(12 * n);
    let chans: Vec<GateChan> = [GateChan::Relu { src: 1 }, GateChan::Tanh { src: 0 }]
        .into_iter()
        .chain((0..3).map(|m| GateChan::Gated {
            src: 4 + m,
            gate: 2,
        }))
        .chain((0..5).map(|m| GateChan::Gated {
            src: 7 + m,
            gate: 3,
        }))
        .collect();
    let consts = [1.4, 1.6, 1.8];
    let mut y = vec![0.0; 10 * n];
    ops::gate(&x, n, &chans, consts, &mut y);
    for p in 0..n {
        let v = |c: usize| x[c * n + p];
        let sig = |t: f32| 1.8 / (1.0 + (-t).exp());
        let want = [1.4 * v(1).max(0.0), 1.6 * v(0).tanh()]
            .into_iter()
            .chain((0..3).map(|m| v(4 + m) * sig(v(2))))
            .chain((0..5).map(|m| v(7 + m) * sig(v(3))));
        for (o, w) in want.enumerate() {
            assert!((y[o * n + p] - w).abs() < 1e-6, "gate out {o}");
        }
    }
}

#[test]
fn e3pool_takes_whole_irreps_by_norm() {
    let mut rng = Rng(11);
    let d = [4, 2, 6];
    let n = 48;
    let x = rng.vec(11 * n);
    let od = [2, 1, 3];
    let on = 6;
    let mut y = vec![0.0; 11 * on];
    ops::e3pool(&x, d, &copies(), &mut y);
    for c in copies() {
        for q in 0..on {
            let (qx, qz) = (q / 3, q % 3);
            let _ = od;
            let mut win = Vec::new();
            for dx in 0..2 {
                for dy in 0..2 {
                    for dz in 0..2 {
                        win.push(((2 * qx + dx) * 2 + dy) * 6 + 2 * qz + dz);
                    }
                }
            }
            if c.scalar {
                let m = win
                    .iter()
                    .map(|&p| x[c.offset * n + p])
                    .fold(f32::MIN, f32::max);
                assert_eq!(y[c.offset * on + q], m);
            } else {
                let norm = |p: usize| {
                    (0..c.dim)
                        .map(|m| x[(c.offset + m) * n + p].powi(2))
                        .sum::<f32>()
                };
                let best = *win
                    .iter()
                    .max_by(|&&a, &&b| norm(a).total_cmp(&norm(b)))
                    .expect("window");
                for m in 0..c.dim {
                    assert_eq!(y[(c.offset + m) * on + q], x[(c.offset + m) * n + best]);
                }
            }
        }
    }
    // A pseudoscalar is pooled by |value|: a large negative beats a small positive.
    let mut x = vec![0.0f32; 8];
    x[3] = -5.0;
    x[5] = 1.0;
    let mut y = [0.0f32];
    ops::e3pool(
        &x,
        [2, 2, 2],
        &[IrrepCopy {
            offset: 0,
            dim: 1,
            scalar: false,
        }],
        &mut y,
    );
    assert_eq!(y[0], -5.0);
}

#[test]
fn output_heads_pool_as_specified() {
    let mut rng = Rng(12);
    let n = 30;
    let x = rng.vec(9 * n);
    let out = ops::output_heads(
        &x,
        n,
        [HeadPool::NormMax, HeadPool::MeanUnit, HeadPool::MeanUnit],
        1e-12,
    );
    let v = |r: usize, k: usize, p: usize| x[(3 * r + k) * n + p];
    let norm = |r: usize, p: usize| (0..3).map(|k| v(r, k, p).powi(2)).sum::<f32>();
    let best = (0..n)
        .max_by(|&a, &b| norm(0, a).total_cmp(&norm(0, b)))
        .expect("voxels");
    assert_eq!(out[0], [v(0, 0, best), v(0, 1, best), v(0, 2, best)]);
    for r in 1..3 {
        for k in 0..3 {
            let want = (0..n).map(|p| v(r, k, p) / norm(r, p).sqrt()).sum::<f32>() / n as f32;
            assert!((out[r][k] - want).abs() < 1e-5);
        }
    }
}

#[test]
fn fast_exp_is_accurate() {
    let mut worst = 0.0f64;
    let mut x = -87.0f32;
    while x < 88.0 {
        let got = f64::from(ops::fast_exp(x));
        let want = f64::from(x).exp();
        worst = worst.max(((got - want) / want).abs());
        x += 0.0137;
    }
    assert!(worst < 5e-7, "fast_exp relative error {worst:.2e}");
    assert!(ops::fast_exp(-1000.0) >= 0.0 && ops::fast_exp(-1000.0) < 1e-37);
    assert!(ops::fast_exp(1000.0).is_finite());
}

#[test]
fn fast_tanh_is_accurate_and_exactly_odd() {
    let mut worst = 0.0f64;
    let mut x = -20.0f32;
    while x < 20.0 {
        let got = ops::fast_tanh(x);
        let want = f64::from(x).tanh();
        worst = worst.max((f64::from(got) - want).abs());
        assert_eq!(
            ops::fast_tanh(-x).to_bits(),
            (-got).to_bits(),
            "tanh(-{x}) is not -tanh({x})"
        );
        x += 0.00731;
    }
    assert!(worst < 3e-7, "fast_tanh absolute error {worst:.2e}");
    assert_eq!(ops::fast_tanh(0.0), 0.0);
    assert_eq!(ops::fast_tanh(1e4), 1.0);
    assert_eq!(ops::fast_tanh(-1e4), -1.0);
}

/// Taps zero for every channel pair (an e3nn kernel's corners, where its
/// radial basis vanishes) are not run; the result must not change, in
/// either mode and on every instruction set.
#[test]
fn conv_skips_taps_that_are_zero_for_every_channel_pair() {
    let (ci, co, k, d) = (6, 10, 5, [5, 4, 36]);
    let taps = k * k * k;
    let mut rng = Rng(31);
    let mut w = rng.vec(co * ci * taps);
    let dead: Vec<usize> = (0..taps)
        .filter(|&t| {
            let (a, b, c) = (t / 25, (t / 5) % 5, t % 5);
            let corner = [a, b, c].iter().all(|&v| v == 0 || v == 4);
            corner || t % 17 == 3
        })
        .collect();
    for o in 0..co {
        for i in 0..ci {
            for &t in &dead {
                w[(o * ci + i) * taps + t] = 0.0;
            }
        }
    }
    let n = d[0] * d[1] * d[2];
    let x = rng.vec(ci * n);
    let b = rng.vec(co);
    let want = naive_conv(&x, &w, Some(&b), ci, co, k, d);
    for isa in [Isa::Avx512, Isa::Avx2, Isa::Generic] {
        for mode in [Mode::Direct, Mode::Packed] {
            let spec = ConvSpec {
                bias: Some(&b),
                ..ConvSpec::new(&w, co, ci, k)
            };
            let conv = PackedConv::new(&spec).with_mode(mode).with_isa(isa);
            assert_eq!(conv.live_taps(), taps - dead.len());
            let mut out = vec![0.0; co * n];
            conv.forward(&x, d, &mut out, &mut ConvScratch::default());
            let e = max_rel(&out, &want);
            assert!(e < 1e-5, "{isa:?} {mode:?}: max rel error {e:.2e}");
        }
    }
}

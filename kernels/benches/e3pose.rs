//! Latency of the CPU networks, beside the machine's sgemm speed.
//!
//! ```sh
//! python kernels/scripts/export_bench_bundles.py /tmp/bench-bundles
//! cargo bench -p e3pose-kernels --bench e3pose -- /tmp/bench-bundles/light /tmp/bench-bundles/paper
//! ```
//! Options: `--rounds N` (default 7), `--e3-only`, `--profile`,
//! `--unet-algorithm A`, `--e3-algorithm A` (force every conv of that network
//! to A = direct|winograd2d|winograd3d). Every round runs the GEMM
//! probes and every network once (interleaved), so a slow minute on a shared
//! machine hits all of them alike; min and median over rounds are printed.

#![allow(clippy::print_stdout, clippy::unwrap_used)]

use std::time::Instant;

use e3pose_kernels::conv::{
    Algorithm, ConvOp, ConvOpScratch, ConvScratch, ConvSpec, Isa, Mode, PackedConv,
};
use e3pose_kernels::{Bundle, E3Cnn, UNet};

fn rand_vec(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 24) as f32
        })
        .collect()
}

struct Series {
    name: String,
    flops: f64,
    times: Vec<f64>,
}

impl Series {
    fn new(name: impl Into<String>, flops: f64) -> Self {
        Self {
            name: name.into(),
            flops,
            times: Vec::new(),
        }
    }
    fn report(&self) {
        let mut t = self.times.clone();
        t.sort_by(f64::total_cmp);
        let (min, med) = (t[0], t[t.len() / 2]);
        println!(
            "{:<34} min {:>9.2} ms  median {:>9.2} ms  {:>7.1} GFLOP/s at median ({:.2} GFLOP)",
            self.name,
            min * 1e3,
            med * 1e3,
            self.flops / med / 1e9,
            self.flops / 1e9
        );
    }
}

fn algorithm_arg(name: Option<String>) -> Algorithm {
    match name.as_deref() {
        Some("direct") => Algorithm::Direct,
        Some("winograd2d") => Algorithm::Winograd2d,
        Some("winograd3d") => Algorithm::Winograd3d,
        other => panic!("an algorithm is direct|winograd2d|winograd3d, not {other:?}"),
    }
}

fn time<R>(f: impl FnOnce() -> R) -> f64 {
    let t = Instant::now();
    std::hint::black_box(f());
    t.elapsed().as_secs_f64()
}

fn main() {
    let mut rounds = 7usize;
    let mut e3_only = false;
    let mut profile = false;
    let mut unet_algorithm = None;
    let mut e3_algorithm = None;
    let mut dirs = Vec::new();
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--rounds" => {
                rounds = args
                    .next()
                    .and_then(|v| v.parse().ok())
                    .expect("--rounds N")
            }
            "--e3-only" => e3_only = true,
            "--profile" => profile = true,
            "--unet-algorithm" => unet_algorithm = Some(algorithm_arg(args.next())),
            "--e3-algorithm" => e3_algorithm = Some(algorithm_arg(args.next())),
            "--convs" => {
                conv_modes(rounds);
                return;
            }
            "--bench" => {}
            _ => dirs.push(a),
        }
    }
    if dirs.is_empty() {
        dirs = vec![
            "/tmp/bench-bundles/light".into(),
            "/tmp/bench-bundles/paper".into(),
        ];
    }
    println!(
        "threads: {}, rounds: {rounds}",
        rayon::current_num_threads()
    );

    // GEMM probes: matrixmultiply sgemm (threaded) and our packed conv as a 1x1 GEMM.
    let g = 1024;
    let (a, b) = (rand_vec(g * g, 1), rand_vec(g * g, 2));
    let mut c = vec![0.0f32; g * g];
    let mut sgemm = Series::new(
        format!("probe: matrixmultiply sgemm {g}^3"),
        2.0 * (g * g * g) as f64,
    );
    let (ci, co, d, pk) = (60, 72, [16, 16, 16], 5);
    let w = rand_vec(ci * co * pk * pk * pk, 3);
    let x = rand_vec(ci * d.iter().product::<usize>(), 4);
    let mut y = vec![0.0f32; co * d.iter().product::<usize>()];
    let probe = PackedConv::new(&ConvSpec::new(&w, co, ci, pk));
    let mut sc = ConvScratch::default();
    let mut ours = Series::new(
        "probe: our kernel, dense conv 60->72 k5 16^3".to_string(),
        2.0 * (ci * co * pk * pk * pk * d.iter().product::<usize>()) as f64,
    );

    struct Net {
        unet: Option<UNet>,
        e3: E3Cnn,
        ux: Vec<f32>,
        ex: Vec<f32>,
        s_unet: Series,
        s_e3: Series,
        s_both: Series,
    }
    let mut nets: Vec<Net> = dirs
        .iter()
        .map(|dir| {
            let t = Instant::now();
            let bundle = Bundle::load(dir).unwrap_or_else(|e| panic!("{dir}: {e}"));
            let load = t.elapsed().as_secs_f64();
            let t = Instant::now();
            let unet = (!e3_only).then(|| UNet::with_algorithm(&bundle, unet_algorithm));
            let e3 = E3Cnn::with_algorithm(&bundle, e3_algorithm);
            let build = t.elapsed().as_secs_f64();
            let id = &bundle.manifest().model_id;
            let (macs_e3, dense_e3) = e3.macs();
            let macs_u = unet.as_ref().map_or(0.0, UNet::macs);
            println!(
                "{id}: load {load:.2} s, build {build:.2} s; U-Net {:?} {:.2} GMAC; E3CNN {}^3 {:.2} GMAC issued of {:.2} dense ({:.0}%)",
                bundle.unet_input_dims(),
                macs_u / 1e9,
                e3.input_size(),
                macs_e3 / 1e9,
                dense_e3 / 1e9,
                100.0 * macs_e3 / dense_e3
            );
            let algos: Vec<String> = unet
                .iter()
                .flat_map(UNet::conv_algorithms)
                .chain(e3.conv_algorithms())
                .filter(|(_, a)| *a == "winograd")
                .map(|(n, _)| n)
                .collect();
            println!("  winograd: {}", algos.join(" "));
            let ud = bundle.unet_input_dims();
            let s = e3.input_size();
            Net {
                ux: rand_vec(ud.iter().product(), 5),
                ex: rand_vec(s * s * s, 6),
                s_unet: Series::new(format!("{id} U-Net {}^3", ud[0]), 2.0 * macs_u),
                s_e3: Series::new(format!("{id} E3CNN {s}^3 (dense-equiv.)"), 2.0 * dense_e3),
                s_both: Series::new(format!("{id} U-Net + E3CNN"), 2.0 * (macs_u + dense_e3)),
                unet,
                e3,
            }
        })
        .collect();
    // Warm-up (first-touch of buffers).
    for n in &mut nets {
        if let Some(u) = n.unet.as_mut() {
            u.forward(&n.ux, None);
        }
        n.e3.forward(&n.ex, None);
    }
    if profile {
        for n in &mut nets {
            let mut rows: Vec<(String, f64)> = Vec::new();
            let mut last = Instant::now();
            let mut obs = |v: &e3pose_kernels::graph::ValueInfo, _: &[f32]| {
                rows.push((
                    format!("{} {}x{:?}", v.name, v.channels, v.dims),
                    last.elapsed().as_secs_f64(),
                ));
                last = Instant::now();
            };
            if let Some(u) = n.unet.as_mut() {
                u.forward(&n.ux, Some(&mut obs));
            }
            n.e3.forward(&n.ex, Some(&mut obs));
            for (name, t) in rows {
                println!("  {:>8.2} ms  {name}", t * 1e3);
            }
        }
    }
    for _ in 0..rounds {
        sgemm.times.push(time(|| sgemm_probe(g, &a, &b, &mut c)));
        ours.times
            .push(time(|| probe.forward(&x, d, &mut y, &mut sc)));
        for n in &mut nets {
            let tu = n
                .unet
                .as_mut()
                .map_or(0.0, |u| time(|| u.forward(&n.ux, None).len()));
            let te = time(|| n.e3.forward(&n.ex, None));
            if n.unet.is_some() {
                n.s_unet.times.push(tu);
                n.s_both.times.push(tu + te);
            }
            n.s_e3.times.push(te);
        }
    }
    sgemm.report();
    ours.report();
    for n in &nets {
        if n.unet.is_some() {
            n.s_unet.report();
        }
        n.s_e3.report();
        if n.unet.is_some() {
            n.s_both.report();
        }
    }
}

#[allow(unsafe_code)]
fn sgemm_probe(g: usize, a: &[f32], b: &[f32], c: &mut [f32]) {
    let gi = g as isize;
    // SAFETY: a, b, c are g×g row-major buffers of exactly g*g elements.
    unsafe {
        matrixmultiply::sgemm(
            g,
            g,
            g,
            1.0,
            a.as_ptr(),
            gi,
            1,
            b.as_ptr(),
            gi,
            1,
            0.0,
            c.as_mut_ptr(),
            gi,
            1,
        );
    }
}

/// Direct vs packed mode on the shapes that dominate the networks.
fn conv_modes(rounds: usize) {
    let shapes: [(usize, usize, usize, usize); 8] = [
        (120, 144, 5, 8),
        (240, 288, 5, 4),
        (60, 72, 5, 64),
        (30, 36, 5, 32),
        (60, 72, 5, 16),
        (8, 8, 3, 64),
        (24, 8, 3, 64),
        (256, 256, 1, 32),
    ];
    for (ci, co, k, d) in shapes {
        let dims = [d, d, d];
        let n = d * d * d;
        let w = rand_vec(co * ci * k * k * k, 7);
        let x = rand_vec(ci * n, 8);
        let mut y = vec![0.0f32; co * n];
        let mut sc = ConvScratch::default();
        let fl = 2.0 * (co * ci * k * k * k * n) as f64;
        let convs: Vec<(String, PackedConv)> = [
            ("Direct", Mode::Direct, Isa::detect()),
            ("Packed", Mode::Packed, Isa::detect()),
            ("Direct, AVX2 code", Mode::Direct, Isa::Avx2),
        ]
        .into_iter()
        .map(|(name, m, isa)| {
            (
                name.to_string(),
                PackedConv::new(&ConvSpec::new(&w, co, ci, k))
                    .with_mode(m)
                    .with_isa(isa),
            )
        })
        .collect();
        let mut series: Vec<Series> = convs
            .iter()
            .map(|(m, _)| Series::new(format!("conv {ci}->{co} k{k} {d}^3 {m}"), fl))
            .collect();
        let spec = ConvSpec::new(&w, co, ci, k);
        let wino = ConvOp::new(&spec, dims, Some(Algorithm::Winograd3d));
        let wino2 = ConvOp::new(&spec, dims, Some(Algorithm::Winograd2d));
        let mut ws2 = Series::new(
            format!("conv {ci}->{co} k{k} {d}^3 Winograd-2D F(2x2,{k}x{k})"),
            fl,
        );
        let mut wsc = ConvOpScratch::default();
        let mut ws = Series::new(format!("conv {ci}->{co} k{k} {d}^3 Winograd F(2,{k})"), fl);
        for _ in 0..rounds {
            for ((_, c), s) in convs.iter().zip(series.iter_mut()) {
                s.times.push(time(|| c.forward(&x, dims, &mut y, &mut sc)));
            }
            if wino.is_winograd() {
                ws.times
                    .push(time(|| wino.forward(&x, dims, &mut y, &mut wsc)));
            }
            if wino2.is_winograd() {
                ws2.times
                    .push(time(|| wino2.forward(&x, dims, &mut y, &mut wsc)));
            }
        }
        if wino.is_winograd() {
            series.push(ws);
        }
        if wino2.is_winograd() {
            series.push(ws2);
        }
        for s in &series {
            s.report();
        }
    }
}

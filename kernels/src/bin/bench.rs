#![allow(clippy::print_stdout)]
use e3pose_kernels::conv::{ConvScratch, PackedConv};
use std::time::Instant;

fn main() {
    let (ci, co, k, d) = (60usize, 72usize, 5usize, 64usize);
    let mut s = 1u32;
    let mut rnd = || {
        s ^= s << 13;
        s ^= s >> 17;
        s ^= s << 5;
        (s as f32 / u32::MAX as f32) - 0.5
    };
    let w: Vec<f32> = (0..co * ci * k * k * k).map(|_| rnd()).collect();
    let n = d * d * d;
    let x: Vec<f32> = (0..ci * n).map(|_| rnd()).collect();
    let mut out = vec![0.0; co * n];
    let conv = PackedConv::new(&w, None, None, co, ci, k, None);
    let mut sc = ConvScratch::default();
    for _ in 0..3 {
        let t = Instant::now();
        conv.forward(&x, [d, d, d], &mut out, &mut sc);
        let dt = t.elapsed().as_secs_f64();
        let fl = 2.0 * (co * ci * k * k * k * n) as f64;
        println!("{dt:.3} s {:.1} GFLOP/s", fl / dt / 1e9);
    }
}

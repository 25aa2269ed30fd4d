//! Both backends on the same bundles in one run: per-network latency and
//! GFLOP/s (dense-equivalent FLOPs, so the CPU's and GPU's numbers compare;
//! the GPU's issued share after skipping zero blocks is printed too).
//!
//! ```sh
//! python kernels/scripts/export_bench_bundles.py /tmp/bench-bundles
//! cargo bench -p e3pose-kernels --bench backends -- --rounds 5 /tmp/bench-bundles/light
//! ```
//! Options: `--rounds N` (default 5), `--backends cpu,gpu` (default both),
//! `--adapter any|hardware` (default any: lavapipe counts). Rounds interleave
//! the backends, so a slow minute on a shared machine hits both alike. The
//! first run of each network is a warm-up (pipeline compilation, first touch)
//! and is reported separately.

#![allow(clippy::print_stdout, clippy::unwrap_used, clippy::expect_used)]

use std::time::Instant;

use e3pose_kernels::gpu::list_adapters;
use e3pose_kernels::{AdapterPolicy, Backend, Bundle, CpuBackend, GpuBackend};
use ndarray::Array3;

fn rand_cube(s: [usize; 3], seed: u64) -> Array3<f32> {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    Array3::from_shape_fn((s[0], s[1], s[2]), |_| {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x >> 40) as f32 / (1u64 << 24) as f32
    })
}

struct Series {
    name: String,
    flops: f64,
    first: f64,
    times: Vec<f64>,
}

impl Series {
    fn report(&self) {
        let mut t = self.times.clone();
        t.sort_by(f64::total_cmp);
        if t.is_empty() {
            return;
        }
        let (min, med) = (t[0], t[t.len() / 2]);
        println!(
            "{:<44} first {:>9.1} ms  min {:>9.2} ms  median {:>9.2} ms  {:>8.1} GFLOP/s at median",
            self.name,
            self.first * 1e3,
            min * 1e3,
            med * 1e3,
            self.flops / med / 1e9,
        );
    }
}

fn secs(f: impl FnOnce()) -> f64 {
    let t = Instant::now();
    f();
    t.elapsed().as_secs_f64()
}

struct Runner {
    label: String,
    backend: Box<dyn Backend>,
    unet: Series,
    e3: Series,
}

fn main() {
    let mut rounds = 5usize;
    let mut backends = vec!["cpu".to_string(), "gpu".to_string()];
    let mut policy = AdapterPolicy::Any;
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
            "--backends" => {
                backends = args
                    .next()
                    .expect("--backends cpu,gpu")
                    .split(',')
                    .map(str::to_owned)
                    .collect();
            }
            "--adapter" => {
                policy = match args.next().as_deref() {
                    Some("hardware") => AdapterPolicy::HardwareOnly,
                    _ => AdapterPolicy::Any,
                }
            }
            "--bench" => {}
            _ => dirs.push(a),
        }
    }
    if dirs.is_empty() {
        dirs.push("/tmp/bench-bundles/light".into());
    }
    println!("Vulkan adapters (best first):");
    for a in list_adapters() {
        println!("  {a}{}", if a.software { "  [software]" } else { "" });
    }
    for dir in &dirs {
        let bundle = Bundle::load(dir).unwrap_or_else(|e| panic!("{dir}: {e}"));
        let (dense_u, dense_e) = bundle.dense_macs();
        let id = bundle.manifest().model_id.clone();
        let ud = bundle.unet_input_dims();
        let s = bundle.e3cnn_input_size();
        println!(
            "{id}: U-Net {ud:?} {:.2} GFLOP, E3CNN {s}^3 {:.2} GFLOP (dense)",
            2.0 * dense_u / 1e9,
            2.0 * dense_e / 1e9
        );
        let mut runners: Vec<Runner> = Vec::new();
        for b in &backends {
            let t = Instant::now();
            let backend: Box<dyn Backend> = match b.as_str() {
                "cpu" => Box::new(CpuBackend::new(&bundle)),
                "gpu" => match GpuBackend::new(&bundle, policy) {
                    Ok(g) => {
                        let (mu, me) = g.macs();
                        println!(
                            "  gpu issues {:.0}% of the dense U-Net and {:.0}% of the dense E3CNN multiply-adds",
                            100.0 * mu / dense_u,
                            100.0 * me / dense_e
                        );
                        Box::new(g)
                    }
                    Err(e) => {
                        println!("  gpu: not available: {e}");
                        continue;
                    }
                },
                other => panic!("unknown backend {other:?} (cpu, gpu)"),
            };
            let label = format!("{id} {b}");
            println!(
                "  {label}: {} (built in {:.2} s)",
                backend.describe(),
                t.elapsed().as_secs_f64()
            );
            runners.push(Runner {
                unet: Series {
                    name: format!("{label} U-Net {}^3", ud[0]),
                    flops: 2.0 * dense_u,
                    first: 0.0,
                    times: Vec::new(),
                },
                e3: Series {
                    name: format!("{label} E3CNN {s}^3"),
                    flops: 2.0 * dense_e,
                    first: 0.0,
                    times: Vec::new(),
                },
                label,
                backend,
            });
        }
        let xu = rand_cube(ud, 1);
        let xe = rand_cube([s; 3], 2);
        for r in &mut runners {
            r.unet.first = secs(|| {
                r.backend.segment(&xu).expect("U-Net runs");
            });
            r.e3.first = secs(|| {
                r.backend.rotation_axes(&xe).expect("E3CNN runs");
            });
        }
        for round in 0..rounds {
            for r in &mut runners {
                let tu = secs(|| {
                    r.backend.segment(&xu).expect("U-Net runs");
                });
                let te = secs(|| {
                    r.backend.rotation_axes(&xe).expect("E3CNN runs");
                });
                r.unet.times.push(tu);
                r.e3.times.push(te);
                eprintln!(
                    "round {}/{rounds} {}: U-Net {:.1} ms, E3CNN {:.1} ms",
                    round + 1,
                    r.label,
                    tu * 1e3,
                    te * 1e3
                );
            }
        }
        for r in &runners {
            r.unet.report();
            r.e3.report();
        }
    }
}

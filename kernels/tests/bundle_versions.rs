//! Format versions 1 and 2 of the same weights (`tiny-v1/`, `tiny/`): the
//! kernels the loader assembles from the compact encoding equal the dense
//! kernels the exporter wrote (both are the float64 e3nn kernel rounded once
//! to f32), every other tensor is the same, and so is the forward pass.

use std::path::PathBuf;

use e3pose_kernels::irreps::Irreps;
use e3pose_kernels::manifest::E3OpKind;
use e3pose_kernels::{Bundle, E3Cnn};

fn load(name: &str) -> Bundle {
    let root = std::env::var_os("E3POSE_GOLDEN_DIR").map_or_else(
        || PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../train/fixtures/golden"),
        PathBuf::from,
    );
    Bundle::load(root.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// (output, kernel name, self-connection name, irreps in, irreps out) per e3conv.
fn convs(b: &Bundle) -> Vec<(String, String, String, Irreps, Irreps)> {
    b.manifest()
        .e3cnn
        .ops
        .iter()
        .filter_map(|op| match &op.kind {
            E3OpKind::E3conv {
                kernel,
                self_connection,
                irreps_in,
                irreps_out,
                ..
            } => Some((
                op.output.clone(),
                kernel
                    .clone()
                    .unwrap_or_else(|| format!("e3cnn.{}.kernel", op.output)),
                self_connection.clone(),
                Irreps::parse(irreps_in).expect("irreps"),
                Irreps::parse(irreps_out).expect("irreps"),
            )),
            _ => None,
        })
        .collect()
}

#[test]
fn assembled_kernels_equal_the_dense_export() {
    let (v1, v2) = (load("tiny-v1"), load("tiny"));
    assert_eq!((v1.version(), v2.version()), (1, 2));
    let (c1, c2) = (convs(&v1), convs(&v2));
    assert_eq!(c1.len(), 5);
    assert_eq!(c1.len(), c2.len());
    let mut differing = 0usize;
    let mut total = 0usize;
    for ((out, k1, s1, ir_in, ir_out), (out2, k2, s2, ..)) in c1.iter().zip(&c2) {
        assert_eq!(out, out2);
        let (a, b) = (
            v1.tensor(k1).expect("v1 kernel"),
            v2.tensor(k2).expect("assembled"),
        );
        assert_eq!(a.shape, b.shape, "{out}");
        let max = a.data.iter().fold(0.0f32, |m, x| m.max(x.abs()));
        for (i, (x, y)) in a.data.iter().zip(&b.data).enumerate() {
            // one f32 rounding apart; entries at float64 noise level aside
            let tol = x.abs() * f32::EPSILON + 1e-14 * max;
            assert!(
                (x - y).abs() <= tol,
                "{out}[{i}]: dense {x:e}, assembled {y:e}"
            );
            differing += usize::from(x != y);
        }
        total += a.data.len();
        // the same blocks are exactly zero (the conv packing skips them)
        let taps = a.shape[2] * a.shape[3] * a.shape[4];
        let ci = ir_in.dim();
        for bo in ir_out.blocks() {
            for bi in ir_in.blocks() {
                let zero = |d: &[f32]| {
                    (bo.offset..bo.offset + bo.dim()).all(|o| {
                        d[(o * ci + bi.offset) * taps..(o * ci + bi.offset + bi.dim()) * taps]
                            .iter()
                            .all(|&v| v == 0.0)
                    })
                };
                assert_eq!(
                    zero(&a.data),
                    zero(&b.data),
                    "{out}: {} -> {}",
                    bi.ir,
                    bo.ir
                );
            }
        }
        assert_eq!(
            v1.tensor(s1).expect("sc"),
            v2.tensor(s2).expect("sc"),
            "{out}"
        );
    }
    eprintln!("{differing} of {total} kernel entries differ by one rounding");
    assert!(differing * 100 < total, "{differing} of {total} differ");
}

#[test]
fn same_forward_from_both_versions() {
    let (v1, v2) = (load("tiny-v1"), load("tiny"));
    let n = v1.e3cnn_input_size();
    let input: Vec<f32> = (0..n * n * n)
        .map(|i| ((i * 7919) % 1009) as f32 / 1009.0)
        .collect();
    let a = E3Cnn::new(&v1).forward(&input, None);
    let b = E3Cnn::new(&v2).forward(&input, None);
    for (ra, rb) in a.iter().zip(&b) {
        for (x, y) in ra.iter().zip(rb) {
            assert!((x - y).abs() <= 1e-5 * (1.0 + x.abs()), "{a:?} vs {b:?}");
        }
    }
}
